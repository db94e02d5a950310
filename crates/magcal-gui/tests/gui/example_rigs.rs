//! Rigs that are not ours (SPEC §3.1, §7.1): the workbench on the flat 4 × 4 patch of `assets/rigs/`: a simulated
//! session opens, its health check runs and draws the patch face-on with no two sensors on one
//! spot, and Start refuses the built-in protocol, which is out of the patch's reach.

use std::path::{Path, PathBuf};
use std::time::Duration;

use super::support::{harness, logged, overlaps, persisted_in, step_until};
use egui_kittest::kittest::Queryable;
use magcal_core::calibration::Method;
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::{Session, SessionMeta};
use magcal_core::simulator::{SimConfig, simulate_session};
use magcal_gui::command::Command;
use magcal_gui::settings::NewSessionForm;
use magcal_gui::settings::View;

fn asset(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../assets")
        .join(path)
}

fn patch_session(parent: &Path) -> PathBuf {
    example_session(
        parent,
        "rigs/patch-4x4-ut.toml",
        "protocols/patch-20-60mm.toml",
        0,
    )
}

/// A simulated session of an example rig with its protocol (5 frames a step), and
/// `test_poses` random held-out poses after the protocol's own.
fn example_session(parent: &Path, rig: &str, protocol: &str, test_poses: usize) -> PathBuf {
    let rig = Rig::load(&asset(rig)).unwrap();
    let protocol = Protocol::load(&asset(protocol)).unwrap();
    let config = SimConfig {
        frames_per_step: Some(5),
        test_poses,
        ..SimConfig::default()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    let dir = parent.join(&rig.name);
    let meta = SessionMeta {
        name: rig.name.clone(),
        ..SessionMeta::default()
    };
    let mut session = Session::create(&dir, meta, &rig, &protocol).unwrap();
    simulated.append_to(&mut session).unwrap();
    dir
}

#[test]
fn a_patch_session_opens_and_its_health_view_draws_the_patch_face_on() {
    let home = tempfile::tempdir().unwrap();
    let dir = patch_session(home.path());
    let mut h = harness(persisted_in(home.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::OpenSession(dir.clone()));
    h.state_mut().apply(&ctx, Command::Navigate(View::Health));
    h.run_steps(2);
    assert_eq!(
        h.state()
            .state
            .session
            .as_ref()
            .map(|a| a.session.rig.name.clone()),
        Some("patch-4x4-ut".to_string())
    );
    h.get_by_label("Check health (captures only; fit for gain, axes and residual checks)")
        .click();
    assert!(
        step_until(&mut h, Duration::from_secs(60), |wb| wb
            .state
            .results()
            .is_some_and(|r| r.health.is_some())),
        "{:?}",
        h.state().state.messages.log
    );
    h.run_steps(2);
    // The patch lies in x–z: seen from +y it is face-on, and every sensor has its own spot.
    h.get_by_label("Top view (from +y)");
    h.get_by_label("Side view (from +z)");
    // Face-on and edge-on (where four sensors share each spot and fan out across the line),
    // no two sensors' dots on one another.
    for view in ["top", "side"] {
        let dots: Vec<(String, egui::Rect)> = (1..=16)
            .map(|id| {
                let name = format!("Sensor {id} ({view} view)");
                let rect = h.get_by_label(&name).rect();
                (name, rect)
            })
            .collect();
        let parts: Vec<(&str, egui::Rect)> = dots.iter().map(|(n, r)| (n.as_str(), *r)).collect();
        assert_eq!(overlaps(&parts), Vec::<String>::new(), "{view} view");
    }
    assert!(h.query_by_label("Side view, unrolled").is_none());
}

#[test]
fn start_refuses_a_protocol_out_of_the_patchs_reach() {
    let home = tempfile::tempdir().unwrap();
    let form = NewSessionForm {
        name: "too far".into(),
        rig_path: asset("rigs/patch-4x4-ut.toml").display().to_string(),
        protocol_path: String::new(),
        ..NewSessionForm::default()
    };
    let err = magcal_gui::app::create_session(home.path(), &form)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("out of the reach of rig patch-4x4-ut")
            && err.contains("150 mm from the nearest sensor"),
        "{err}"
    );
    // The patch's own protocol is within reach.
    let form = NewSessionForm {
        protocol_path: asset("protocols/patch-20-60mm.toml").display().to_string(),
        ..form
    };
    magcal_gui::app::create_session(home.path(), &form).unwrap();
}

/// The workbench's whole workflow on each example rig: open a simulated session, fit, and the
/// evaluation that follows the fit locates the held-out poses over the rig's own volume, far
/// better after calibration than before; the error maps screen draws it.
#[test]
fn each_example_rig_fits_and_evaluates_in_the_workbench() {
    for (rig, protocol) in [
        ("rigs/patch-4x4-ut.toml", "protocols/patch-20-60mm.toml"),
        ("rigs/board-8x8.toml", "protocols/board-50-160mm.toml"),
    ] {
        let home = tempfile::tempdir().unwrap();
        let dir = example_session(home.path(), rig, protocol, 4);
        let mut h = harness(persisted_in(home.path()));
        h.run_steps(2);
        let ctx = h.ctx.clone();
        h.state_mut().apply(&ctx, Command::OpenSession(dir.clone()));
        // The joint method: the bundle method's fit of the board is minutes in a debug build.
        h.state_mut().apply(
            &ctx,
            Command::SetFitOptions {
                method: Method::Joint,
                iterations: 50,
            },
        );
        h.state_mut().apply(&ctx, Command::Navigate(View::Fit));
        h.state_mut().apply(&ctx, Command::StartFit);
        assert!(
            step_until(&mut h, Duration::from_secs(300), |wb| wb
                .state
                .results()
                .is_some_and(|r| r.current_evaluation().is_some())),
            "{rig}: {:?}",
            h.state().state.messages.log
        );
        let evaluations = h
            .state()
            .state
            .results()
            .unwrap()
            .current_evaluation()
            .unwrap()
            .clone();
        let e = evaluations.headline().expect("an evaluation");
        let (before, after) = (&e.before.summary, &e.after.summary);
        println!(
            "{rig}: {} held out, before {:.2} mm / {:.2}°, after {:.2} mm / {:.2}° (3-D mean)",
            after.points,
            before.mean_position_3d_mm,
            before.mean_direction_deg,
            after.mean_position_3d_mm,
            after.mean_direction_deg
        );
        assert!(
            after.points > 0 && e.after.failures.is_empty(),
            "{rig}: {:?}",
            e.after.failures
        );
        assert!(
            after.mean_position_3d_mm < 0.5 * before.mean_position_3d_mm,
            "{rig}: {} vs {}",
            after.mean_position_3d_mm,
            before.mean_position_3d_mm
        );
        assert!(
            h.state().state.messages.last_error().is_none(),
            "{rig}: {:?}",
            h.state().state.messages.log
        );
        // Both rigs' links send µT: the fit is said in µT, on the log and on the screens.
        assert!(
            logged(h.state(), "µT rms") && !logged(h.state(), "counts rms"),
            "{rig}: {:?}",
            h.state().state.messages.log
        );
        h.state_mut()
            .apply(&ctx, Command::Navigate(View::ErrorMaps));
        h.run_steps(3);
        h.get_by_label_contains("µT rms");
        assert!(h.query_by_label_contains("counts rms").is_none(), "{rig}");
        // The paper's figures are of its own array: not beside this rig's as if comparable.
        assert!(h.query_by_label_contains("paper (§4.2)").is_none(), "{rig}");
        h.get_by_label_contains("do not compare with this rig's");
    }
}

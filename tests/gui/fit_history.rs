//! Issue 12 item 3, which calibration: every fit of the session is listed on the Fit screen
//! (method, time, rms, held-out error once evaluated), a new fit becoming active is said on
//! screen, the operator chooses the active one, and Error maps and Export name the fit they
//! show; Export lets the operator choose the fit it exports.

use std::time::Duration;

use super::support::{harness, step_until};
use egui_kittest::kittest::Queryable;
use magcal::calibration::Method;
use magcal::gui::command::Command;
use magcal::gui::screenshots::fitted_demo;
use magcal::gui::state::{Persisted, View};
use magcal::protocol::Protocol;
use magcal::rig::Rig;
use magcal::session::{Session, SessionMeta};
use magcal::simulator::{SimConfig, simulate_session};

/// A simulated session with every protocol step and a few held-out test captures.
fn session_with_held_out_poses(dir: &std::path::Path) -> Persisted {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        seed: 5,
        frames_per_step: Some(10),
        test_poses: 8,
        ..SimConfig::default()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    let meta = SessionMeta {
        name: "history".into(),
        operator: String::new(),
        notes: String::new(),
        created: String::new(),
        source: "simulator".into(),
    };
    let session_dir = dir.join("history");
    let mut session = Session::create(&session_dir, meta, &rig, &protocol).unwrap();
    simulated.append_to(&mut session).unwrap();
    let mut persisted = Persisted::default();
    persisted.settings.sessions_dir = dir.to_path_buf();
    persisted.settings.fit_method = Method::Joint;
    persisted.last_session = Some(session_dir);
    persisted
}

fn settled(wb: &magcal::gui::app::Workbench) -> bool {
    wb.state.session.as_ref().is_some_and(|a| {
        !a.tasks.is_busy() && a.results.evaluation.is_some() && a.results.cramer_rao.is_some()
    })
}

#[test]
fn two_fits_are_listed_and_the_chosen_one_is_named_everywhere() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(session_with_held_out_poses(dir.path()));
    fitted_demo(&mut h).unwrap();
    // The first fit (joint) was evaluated on the held-out test captures.
    let first = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .fits()
        .fits[0]
        .clone();
    assert_eq!((first.id, first.method.as_str()), (1, "joint"));
    let held_out = first.held_out_error_mm.expect("held-out error recorded");

    // A second fit, by the paper's method.
    h.state_mut().push(Command::SetFitOptions {
        method: Method::Paper,
        iterations: 5,
    });
    h.state_mut().push(Command::Navigate(View::Fit));
    h.state_mut().push(Command::StartFit);
    assert!(step_until(&mut h, Duration::from_secs(300), |wb| settled(
        wb
    ) && wb
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .fits()
        .fits
        .len()
        == 2));
    h.run_steps(2);
    // Said on screen: the new fit is the active one now.
    h.get_by_label_contains("Fit 2 (paper) is now the active fit");
    // Both listed, newest first, the first with its held-out error; one "Make active".
    let fits = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .fits()
        .clone();
    let second = fits.fits[1].clone();
    h.get_by_label(&first.summary());
    assert!(
        first
            .summary()
            .contains(&format!("held-out {held_out:.3} mm"))
    );
    h.get_by_label_contains(&format!("fit 2 · paper · {}", &second.created[..10]));
    h.get_by_label("● active");
    for view in [View::ErrorMaps, View::Export] {
        h.state_mut().push(Command::Navigate(view));
        h.run_steps(2);
        h.get_by_label_contains("Showing fit 2 · paper");
    }

    // The operator makes the first active again.
    h.state_mut().push(Command::Navigate(View::Fit));
    h.run_steps(2);
    h.get_by_label("Make active").click();
    assert!(step_until(&mut h, Duration::from_secs(120), settled));
    h.run_steps(2);
    assert_eq!(
        h.state()
            .state
            .session
            .as_ref()
            .unwrap()
            .session
            .fits()
            .active,
        Some(1)
    );
    h.get_by_label_contains("Fit 1 is the active fit again");
    for view in [View::ErrorMaps, View::Export] {
        h.state_mut().push(Command::Navigate(view));
        h.run_steps(2);
        h.get_by_label_contains("Showing fit 1 · joint");
        assert!(h.query_by_label_contains("Showing fit 2").is_none());
    }

    // Export chooses the fit it exports (the active one by default): picking fit 2 there
    // makes it active.
    h.get_by_label("Fit to export").click();
    h.run_steps(2);
    h.get_by_label(&second.summary()).click();
    assert!(step_until(&mut h, Duration::from_secs(120), settled));
    h.run_steps(2);
    assert_eq!(
        h.state()
            .state
            .session
            .as_ref()
            .unwrap()
            .session
            .fits()
            .active,
        Some(2)
    );
    h.get_by_label_contains("Showing fit 2 · paper");
}

/// The Fit screen's pose tolerance is where the placement estimate starts, unless the
/// operator turns the estimate off: then the values are the prior, as set.
#[test]
fn the_pose_tolerance_is_estimated_unless_the_operator_sets_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = super::support::harness(super::support::persisted_in(dir.path()));
    h.run_steps(2);
    h.get_by_label("Create session").click();
    h.run_steps(3);
    h.state_mut().state.view = magcal::gui::state::View::Fit;
    h.run_steps(2);
    let options = |h: &egui_kittest::Harness<'_, magcal::gui::app::Workbench>| {
        h.state().state.persisted.settings.fit_options().bundle
    };
    assert!(options(&h).estimate_placement);
    h.get_by_label("estimate from the poses").click();
    h.run_steps(2);
    assert!(!options(&h).estimate_placement);
    h.get_by_label("estimate from the poses").click();
    h.run_steps(2);
    assert!(options(&h).estimate_placement);
}

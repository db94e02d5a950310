//! A fixture whose mounts differ (SPEC §6.1.2): the y mount holds the
//! magnet rolled a quarter turn, so its magnetisation offset points elsewhere than the other
//! mounts'. The shared model reports a wrong offset and the held-out direction error grows;
//! a tilt per orientation, or the roll declared, recovers both. Figures:
//! `cargo test -p magcal-core --release --test core mounts_differ -- --nocapture`.

use std::ops::ControlFlow;

use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::{
    CalibrationInput, CalibrationResult, FitOptions, HolderPlan, calibrate,
};
use magcal_core::evaluation::{self, EvaluateOptions};
use magcal_core::holder::world_from_mount;
use magcal_core::physics::MagnetPose;
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::simulator::{MountRoll, SimConfig, SimulatedSession, simulate_session};
use nalgebra::Vector3;

const ROLL_DEG: f64 = 90.0;

fn session() -> (Rig, SimConfig, SimulatedSession) {
    let rig = Rig::default_rig();
    let mut config = SimConfig {
        seed: 11,
        ..SimConfig::default()
    };
    config.magnet_axis_tilt_rad = [1.6f64.to_radians(), -1.2f64.to_radians()];
    config.mount_rolls = vec![MountRoll {
        direction: [0.0, 1.0, 0.0],
        roll_deg: ROLL_DEG,
    }];
    let mut s = simulate_session(&rig, &Protocol::default_protocol(), &config);
    // Every fourth pose is held out: at the protocol's own mounts, as a check of the fixture
    // would be.
    let mut k = 0;
    for c in &mut s.captures.captures {
        if c.kind == StepKind::Pose {
            if k % 4 == 3 {
                c.kind = StepKind::Test;
            }
            k += 1;
        }
    }
    (rig, config, s)
}

fn fit(input: &CalibrationInput, per_orientation: bool) -> CalibrationResult {
    let mut options = FitOptions::default();
    options.bundle.per_orientation_axis = per_orientation;
    calibrate(input, &options, &mut |_| ControlFlow::Continue(())).expect("fit")
}

/// Mean angle (degrees) between each held-out fix's direction and the direction `expected`
/// gives for its nominal pose.
fn held_out_direction_deg(
    result: &CalibrationResult,
    s: &SimulatedSession,
    expected: &dyn Fn(&MagnetPose) -> Vector3<f64>,
) -> f64 {
    let (_, indices) = evaluation::select_captures(&s.captures);
    let e = evaluation::evaluate_model(
        "after",
        &result.array_model(),
        &s.captures,
        &indices,
        &EvaluateOptions::default(),
    )
    .expect("evaluate");
    let angles: Vec<f64> = e
        .points
        .iter()
        .map(|p| {
            // The holder's geometric pose as captured (`p.nominal` is already turned by the
            // model's shared axis).
            let holder = s.captures.captures[p.capture_index].pose.expect("pose");
            let want = expected(&holder);
            p.fix
                .pose
                .direction
                .dot(&want)
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees()
        })
        .collect();
    angles.iter().sum::<f64>() / angles.len() as f64
}

#[test]
fn a_rolled_mount_is_recovered_per_orientation_or_by_declaring_its_roll() {
    let (rig, config, s) = session();
    let truth_axis = config.magnet_axis();
    let truth_deg = truth_axis.offset_rad().to_degrees();
    let input = CalibrationInput::from_captures(&rig, &s.captures).unwrap();

    // Shared: one tilt for every mount.
    let shared = fit(&input, false);
    let found = shared.magnet_axis();
    let axis_error_deg = (found.in_holder() - truth_axis.in_holder())
        .norm()
        .to_degrees();
    let sd_deg = shared
        .robust
        .as_ref()
        .and_then(|r| r.magnet_axis)
        .and_then(|a| a.std_rad)
        .map_or(0.0, |s| s.norm().to_degrees());
    let shared_err = held_out_direction_deg(&shared, &s, &|n| found.direction(&n.direction));
    println!(
        "shared: offset {:.2}° (truth {truth_deg:.2}°), axis {axis_error_deg:.2}° off ± {sd_deg:.2}°, \
         held-out direction {shared_err:.3}°",
        found.offset_rad().to_degrees()
    );
    for line in magcal_core::health::estimates::calibration_notes(&shared) {
        println!("  health: {line}");
    }
    // Confidently wrong: off by several of its own σ (measured: 0.73° ± 0.18°).
    assert!(
        axis_error_deg > 3.0 * sd_deg,
        "{axis_error_deg} vs {sd_deg}"
    );
    assert!(
        magcal_core::health::estimates::calibration_notes(&shared)
            .iter()
            .any(|n| n.contains("disagree") && n.contains("per-orientation")),
        "health must see the mounts disagree"
    );

    // Per orientation.
    let own = fit(&input, true);
    assert!(own.per_orientation_rounds > 0);
    let tilts = own.orientation_tilts.clone();
    let own_err = held_out_direction_deg(&own, &s, &|n| {
        tilts
            .iter()
            .find(|t| (t.nominal_direction - n.direction).norm() < 1e-6)
            .map_or(n.direction, |t| t.frame() * Vector3::z())
    });
    for t in &tilts {
        let want = config.held_direction(&t.nominal_direction);
        let got = t.frame() * Vector3::z();
        let off = want.dot(&got).clamp(-1.0, 1.0).acos().to_degrees();
        println!(
            "per orientation: ({:.0}, {:.0}, {:.0}) off the truth by {off:.3}° (± {:.3}°)",
            t.nominal_direction.x,
            t.nominal_direction.y,
            t.nominal_direction.z,
            t.std_rad.unwrap().norm().to_degrees()
        );
        // Within 3 of its stated σ (measured: 0.13–0.16° at σ 0.07°).
        assert!(off < 3.0 * t.std_rad.unwrap().norm().to_degrees(), "{off}");
    }
    println!("per orientation: held-out direction {own_err:.3}°");
    for line in magcal_core::health::estimates::calibration_notes(&own) {
        println!("  health: {line}");
    }

    // Declared in the protocol.
    let mut declared_input = input.clone();
    declared_input.holder =
        HolderPlan::with_rolls(&declared_input.poses, |d| config.mount_roll_rad(d));
    let declared = fit(&declared_input, false);
    let axis = declared.magnet_axis();
    let declared_axis_error = (axis.in_holder() - truth_axis.in_holder())
        .norm()
        .to_degrees();
    let declared_err = held_out_direction_deg(&declared, &s, &|n| {
        axis.direction_in(&world_from_mount(
            &n.direction,
            config.mount_roll_rad(&n.direction),
        ))
    });
    println!(
        "declared roll: offset {:.2}°, axis {declared_axis_error:.3}° off, held-out direction \
         {declared_err:.3}°",
        axis.offset_rad().to_degrees()
    );
    assert!(declared_axis_error < 0.1, "{declared_axis_error}");
    assert!(
        !magcal_core::health::estimates::calibration_notes(&declared)
            .iter()
            .any(|n| n.contains("disagree")),
    );
    // evaluate (and with it the error maps and health) expects what each fit modelled, from
    // its bundle: its own direction errors are the ones scored above.
    for (name, result, input, err) in [
        ("shared", &shared, &input, shared_err),
        ("per orientation", &own, &input, own_err),
        ("declared", &declared, &declared_input, declared_err),
    ] {
        let bundle = CalibrationBundle::from_result(result, input).expect("bundle");
        let back = CalibrationBundle::from_toml_str(&bundle.to_toml_string(), "bundle").unwrap();
        assert_eq!(back.to_array_model().mounts, result.mounts(), "{name}");
        let (_, indices) = evaluation::select_captures(&s.captures);
        let e = evaluation::evaluate_model(
            "after",
            &back.to_array_model(),
            &s.captures,
            &indices,
            &EvaluateOptions::default(),
        )
        .expect("evaluate");
        let evaluated =
            e.points.iter().map(|p| p.direction_error_deg).sum::<f64>() / e.points.len() as f64;
        println!("{name}: evaluate's held-out direction {evaluated:.3}°");
        assert!(
            (evaluated - err).abs() < 1e-6,
            "{name}: {evaluated} vs {err}"
        );
    }

    // Both recover the held-out direction error the shared model loses.
    assert!(shared_err > 1.5 * own_err, "{shared_err} vs {own_err}");
    assert!(
        shared_err > 1.5 * declared_err,
        "{shared_err} vs {declared_err}"
    );
}

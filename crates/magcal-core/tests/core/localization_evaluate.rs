//! Evaluation (SPEC §8) on simulated sessions: before/after tables, offsets, cross-validation
//! by height and the Cramér–Rao map.

use std::ops::ControlFlow;

use magcal_core::calibration::{self, CalibrationInput, FitOptions};
use magcal_core::captures::CaptureSet;
use magcal_core::evaluation::*;
use magcal_core::localization::{self, LocateOptions};
use magcal_core::model::ArrayModel;
use magcal_core::physics::MagnetPose;
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, SimulatedSession, simulate_session};
use nalgebra::Vector3;

fn session(seed: u64, test_poses: usize) -> SimulatedSession {
    let config = SimConfig {
        seed,
        test_poses,
        ..SimConfig::default()
    };
    simulate_session(&Rig::default_rig(), &Protocol::default_protocol(), &config)
}

fn nominal() -> ArrayModel {
    ArrayModel::nominal(&Rig::default_rig())
}

fn joint_fit(captures: &CaptureSet) -> ArrayModel {
    let input = CalibrationInput::from_captures(&Rig::default_rig(), captures).unwrap();
    calibration::calibrate(&input, &FitOptions::default(), &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap()
    .array_model()
}

#[test]
fn nominal_is_millimetres_off_and_the_true_model_is_at_noise_level() {
    let s = session(3, 40);
    let e = evaluate(
        &nominal(),
        &s.truth.array_model(),
        &s.captures,
        &EvaluateOptions::default(),
    )
    .unwrap();
    println!("{}", format_table(&e));
    assert_eq!(e.set, EvaluationSet::HeldOut);
    assert_eq!(e.before.summary.points, 40);
    assert_eq!(e.before.offsets, OffsetSource::FileBaseline);
    // The paper's "before" column is 3.3–4.3 mm per axis; the default simulator is built to match.
    let before = e.before.summary.mean_abs_position_mm;
    assert!(before.min() > 1.5 && before.max() < 8.0, "{before:?}");
    // Test rows carry the true pose and are means of 100 frames: only noise remains.
    let after = e.after.summary;
    assert_eq!(after.converged, 40);
    assert!(
        after.mean_abs_position_mm.max() < 0.03,
        "{:?}",
        after.mean_abs_position_mm
    );
    assert!(
        after.mean_abs_direction_deg.max() < 0.03,
        "{:?}",
        after.mean_abs_direction_deg
    );
    assert!(after.mean_direction_deg < 0.05);
    assert!(e.after.failures.is_empty());
}

#[test]
fn joint_fit_meets_the_held_out_target() {
    let s = session(5, 50);
    let calibrated = joint_fit(&s.captures);
    let e = evaluate(
        &nominal(),
        &calibrated,
        &s.captures,
        &EvaluateOptions::default(),
    )
    .unwrap();
    println!("{}", format_table(&e));
    assert_eq!(e.set, EvaluationSet::HeldOut);
    assert_eq!(e.after.summary.converged, 50);
    // Issue 2: ≤ 0.3 mm and ≤ 0.3° mean absolute error per axis on held-out poses.
    assert!(
        e.after.summary.mean_abs_position_mm.max() <= 0.3,
        "{:?}",
        e.after.summary
    );
    assert!(
        e.after.summary.mean_abs_direction_deg.max() <= 0.3,
        "{:?}",
        e.after.summary
    );
    assert!(e.before.summary.mean_position_3d_mm > 5.0 * e.after.summary.mean_position_3d_mm);
}

#[test]
fn without_test_rows_the_calibration_poses_are_used() {
    let s = session(7, 0);
    let e = evaluate(
        &nominal(),
        &s.truth.array_model(),
        &s.captures,
        &EvaluateOptions::default(),
    )
    .unwrap();
    assert_eq!(e.set, EvaluationSet::CalibrationPoses);
    assert_eq!(e.after.summary.points, 99);
    assert!(format_table(&e).contains("calibration poses"));
    // Pose rows carry the nominal pose, the magnet sat 0.5 mm / 0.5° (σ) off it: with the true
    // array the error is the platform's, E|N(0, 0.5 mm)| ≈ 0.4 mm per axis.
    let p = e.after.summary.mean_abs_position_mm;
    assert!(p.min() > 0.25 && p.max() < 0.6, "{p:?}");
    let d = e.after.summary.mean_direction_deg;
    assert!(d > 0.3 && d < 1.0, "{d}");
}

#[test]
fn offset_policy_decides_what_is_subtracted() {
    let s = session(9, 10);
    let truth = s.truth.array_model();
    let model_offsets = EvaluateOptions {
        offsets: OffsetPolicy::ModelOffsets,
        ..Default::default()
    };
    let file = evaluate(&nominal(), &truth, &s.captures, &EvaluateOptions::default()).unwrap();
    let model = evaluate(&nominal(), &truth, &s.captures, &model_offsets).unwrap();
    assert_eq!(model.after.offsets, OffsetSource::Model);
    // The true model's offsets are the true baseline: same answer within noise.
    assert!(
        (model.after.summary.mean_position_3d_mm - file.after.summary.mean_position_3d_mm).abs()
            < 0.02
    );
    // Nominal offsets leave the Earth's field (≈ 3000 counts) in the signal.
    assert!(
        model.before.summary.mean_position_3d_mm > 3.0 * file.before.summary.mean_position_3d_mm
    );

    // A file without baseline rows falls back to the model's offsets.
    let mut no_baseline = s.captures.clone();
    no_baseline
        .captures
        .retain(|c| c.kind != StepKind::Baseline);
    let e = evaluate(
        &nominal(),
        &truth,
        &no_baseline,
        &EvaluateOptions::default(),
    )
    .unwrap();
    assert_eq!(e.after.offsets, OffsetSource::Model);
    assert_eq!(e.before.offsets, OffsetSource::Model);

    let (offsets, source) =
        offsets_for(&truth, &s.captures, OffsetPolicy::FileBaselineWhenPresent).unwrap();
    assert_eq!(source, OffsetSource::FileBaseline);
    // At a baseline its own counts; between baselines, between them.
    let first = &s.captures.captures[0];
    assert_eq!(first.kind, StepKind::Baseline);
    assert_eq!(*offsets.for_capture(0), first.mean_counts[..]);
    let offsets = offsets.for_capture(1).to_vec();
    assert!(signal_counts(&offsets[..10], &offsets).is_err());
}

#[test]
fn bad_inputs_are_errors_or_listed_failures() {
    let s = session(11, 4);
    let truth = s.truth.array_model();
    let mut small = truth.clone();
    small.sensors.truncate(10);
    let err = evaluate(&nominal(), &small, &s.captures, &EvaluateOptions::default()).unwrap_err();
    assert!(
        err.to_string().contains("after model has 10 sensors"),
        "{err}"
    );

    let mut only_baseline = s.captures.clone();
    only_baseline
        .captures
        .retain(|c| c.kind == StepKind::Baseline);
    assert!(matches!(
        evaluate(
            &nominal(),
            &truth,
            &only_baseline,
            &EvaluateOptions::default()
        ),
        Err(EvaluationError::NoPoses)
    ));

    // A capture with a NaN is reported, the others are still evaluated.
    let mut broken = s.captures.clone();
    let test_index = broken
        .captures
        .iter()
        .position(|c| c.kind == StepKind::Test)
        .unwrap();
    broken.captures[test_index].mean_counts[4] = f64::NAN;
    let e = evaluate(&nominal(), &truth, &broken, &EvaluateOptions::default()).unwrap();
    assert_eq!(e.after.failures.len(), 1);
    assert_eq!(e.after.failures[0].capture_index, test_index);
    assert!(
        e.after.failures[0].message.contains("s02_y"),
        "{}",
        e.after.failures[0].message
    );
    assert_eq!(e.after.summary.points, 3);
    assert!(format_table(&e).contains("1 not located"));
}

#[test]
fn per_axis_direction_error_is_the_component_difference_as_an_angle() {
    let nominal = MagnetPose::new(Vector3::new(0.0, 0.1, 0.0), Vector3::x());
    let tilt = 2f64.to_radians();
    let mut fix = localization::locate(
        &self::nominal(),
        &self::nominal().predict_signal_counts(&nominal),
        None,
        &LocateOptions::default(),
    )
    .unwrap();
    fix.pose = MagnetPose::new(
        nominal.position_m + Vector3::new(0.001, 0.0, -0.002),
        Vector3::new(tilt.cos(), 0.0, tilt.sin()),
    );
    let p = PointError::new(0, nominal, fix);
    assert!((p.position_error_mm - Vector3::new(1.0, 0.0, -2.0)).norm() < 1e-9);
    assert!((p.direction_error_deg - 2.0).abs() < 1e-9);
    assert!((p.direction_axis_error_deg.z - 2.0).abs() < 1e-9);
    assert!(p.direction_axis_error_deg.y.abs() < 1e-12);
    assert!(p.direction_axis_error_deg.x < 0.1);
}

#[test]
fn leave_one_height_out_cross_validation() {
    let s = session(13, 0);
    assert_eq!(calibration_heights(&s.captures), vec![0.10, 0.18, 0.25]);
    let cv = cross_validate_by_height(
        &Rig::default_rig(),
        &s.captures,
        &FitOptions::default(),
        &EvaluateOptions::default(),
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap();
    println!("{}", format_cross_validation(&cv));
    assert_eq!(cv.folds.len(), 3);
    for f in &cv.folds {
        assert_eq!(f.poses_fitted, 66);
        assert_eq!(f.evaluation.summary.points, 33);
        // Every held-out point is at the fold's height.
        assert!(
            f.evaluation
                .points
                .iter()
                .all(|p| (p.nominal.position_m.y - f.height_m).abs() < 1e-9)
        );
        assert_eq!(f.evaluation.summary.converged, 33);
    }
    assert_eq!(cv.summary.points, 99);
    // Held-out heights are extrapolated, so worse than the platform's 0.5 mm, but far better
    // than the uncalibrated array's millimetres.
    let e = evaluate(
        &nominal(),
        &nominal(),
        &s.captures,
        &EvaluateOptions::default(),
    )
    .unwrap();
    assert!(
        cv.summary.mean_position_3d_mm < 0.5 * e.before.summary.mean_position_3d_mm,
        "{:?}",
        cv.summary
    );

    let mut cancel = |_: &calibration::FitProgress| ControlFlow::Break(());
    assert!(
        cross_validate_by_height(
            &Rig::default_rig(),
            &s.captures,
            &FitOptions::default(),
            &EvaluateOptions::default(),
            &mut cancel
        )
        .is_err()
    );
}

#[test]
fn cramer_rao_map_scales_with_noise_and_matches_the_point_bound() {
    let model = nominal();
    let map = cramer_rao_map(&model, None, 0.04, 0.02, 1.5).unwrap();
    let doubled = cramer_rao_map(&model, None, 0.04, 0.02, 3.0).unwrap();
    assert!(map.points.len() > 100);
    for (a, b) in map.points.iter().zip(&doubled.points) {
        assert!(a.sigma_position_3d_m.is_finite() && a.sigma_position_3d_m > 0.0);
        assert!((b.sigma_position_3d_m / a.sigma_position_3d_m - 2.0).abs() < 1e-9);
        assert!((b.sigma_direction_rad / a.sigma_direction_rad - 2.0).abs() < 1e-9);
    }
    let p = map.points[map.points.len() / 2];
    let mut var = Vector3::zeros();
    for d in [Vector3::x(), Vector3::y(), Vector3::z()] {
        let (s, _) =
            localization::cramer_rao(&model, &MagnetPose::new(p.position_m, d), 1.5).unwrap();
        var += s.component_mul(&s) / 3.0;
    }
    assert!((var.map(f64::sqrt) - p.sigma_position_m).norm() < 1e-12);
    let text = format_cramer_rao(&map);
    println!("{text}");
    assert!(text.contains("all"));
    assert!(cramer_rao_map(&model, None, 0.0, 0.02, 1.5).is_err());
    assert!(cramer_rao_map(&model, None, 0.04, 0.02, -1.0).is_err());

    // The cancellable form gives the same map, or nothing once told to stop.
    let never = || false;
    assert_eq!(
        cramer_rao_map_until(&model, None, 0.04, 0.02, 1.5, &never).unwrap(),
        Some(map.clone())
    );
    let checks = std::cell::Cell::new(0);
    let after_ten = || {
        checks.set(checks.get() + 1);
        checks.get() > 10
    };
    assert_eq!(
        cramer_rao_map_until(&model, None, 0.04, 0.02, 1.5, &after_ten).unwrap(),
        None
    );
    assert_eq!(
        checks.get(),
        11,
        "it stops at the first node after the flag"
    );
}

#[test]
fn measured_noise_comes_from_the_recorded_spread() {
    let s = session(15, 0);
    let noise = measured_noise_counts(&s.captures).unwrap();
    // 1.5 counts of noise plus quantisation (1/12 count²).
    assert!(
        (noise - (1.5f64.powi(2) + 1.0 / 12.0).sqrt()).abs() < 0.1,
        "{noise}"
    );
    let mut no_std = s.captures.clone();
    for c in &mut no_std.captures {
        c.std_counts = None;
    }
    assert_eq!(measured_noise_counts(&no_std), None);
}

/// Whether a session can be cross-validated is one rule (the workbench's button and `magcal
/// evaluate` ask it): the captured calibration poses' heights, whatever the protocol lists, and
/// never for a freehand protocol, whose anchors fix a frame rather than make a height to hold out.
#[test]
fn cross_validation_heights_follow_the_captures_and_refuse_a_freehand_protocol() {
    let s = session(13, 0);
    let platform = Protocol::default_protocol();
    assert_eq!(
        cross_validation_heights(&platform, &s.captures).unwrap(),
        vec![0.10, 0.18, 0.25]
    );
    // A protocol that lists its poses one by one (no `heights_m`) still has heights to leave out.
    let listed = Protocol::from_toml_str(
        "name = \"listed\"\nframes_per_pose = 5\nbaseline_frames = 5\n\
         [[poses]]\nposition_m = [0.0, 0.10, 0.0]\ndirection = [1.0, 0.0, 0.0]\n\
         [[poses]]\nposition_m = [0.0, 0.18, 0.0]\ndirection = [1.0, 0.0, 0.0]\n",
        "test",
    )
    .unwrap();
    assert!(listed.heights_m.is_empty());
    assert_eq!(
        cross_validation_heights(&listed, &s.captures)
            .unwrap()
            .len(),
        3
    );
    let freehand = Protocol::freehand(magcal_core::protocol::FreehandSettings::default()).unwrap();
    assert!(freehand.is_freehand() && !platform.is_freehand());
    assert!(matches!(
        cross_validation_heights(&freehand, &s.captures),
        Err(EvaluationError::Freehand)
    ));
    let mut one_height = s.captures.clone();
    one_height
        .captures
        .retain(|c| c.pose.is_none_or(|p| (p.position_m.y - 0.10).abs() < 1e-9));
    assert!(matches!(
        cross_validation_heights(&platform, &one_height),
        Err(EvaluationError::TooFewHeights(1))
    ));
}

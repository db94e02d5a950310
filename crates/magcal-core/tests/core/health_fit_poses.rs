//! Health after a fit takes the residuals at the fit's own poses (SPEC §6.2: a freehand fit
//! is checked like any other), names a fit one way, and counts what it did not check.

use std::ops::ControlFlow;

use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::freehand::{FreehandOptions, calibrate_freehand};
use magcal_core::calibration::{CalibrationInput, FitOptions, calibrate};
use magcal_core::captures::CaptureSet;
use magcal_core::freehand_path::{FreehandPath, HAND_FREQUENCY_HZ, simulate_freehand};
use magcal_core::health::{self, Fit, HealthReport, Metric, Thresholds};
use magcal_core::protocol::{FreehandSettings, Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, simulate_session};
use magcal_core::stats::median;

fn median_sensor_residual(report: &HealthReport) -> f64 {
    let mut r: Vec<f64> = report
        .sensors
        .iter()
        .filter_map(|s| s.metric(Metric::ResidualRmsCounts))
        .collect();
    median(&mut r).unwrap()
}

fn freehand_recording(rig: &Rig, seed: u64, seconds: f64) -> CaptureSet {
    let config = SimConfig {
        seed,
        test_poses: 0,
        ..SimConfig::default()
    };
    let settings = FreehandSettings {
        duration_s: seconds,
        ..FreehandSettings::default()
    };
    let path = FreehandPath::random(&rig.working_volume(&[]).0, seed + 100, HAND_FREQUENCY_HZ);
    simulate_freehand(rig, &config, &settings, 50, &path, None)
        .unwrap()
        .captures
}

#[test]
fn a_platform_bundle_fit_is_checked_at_its_refined_poses_and_a_bundle_file_at_the_nominal_ones() {
    let rig = Rig::default_rig();
    let sim = simulate_session(
        &rig,
        &Protocol::default_protocol(),
        &SimConfig {
            seed: 5,
            frames_per_step: Some(20),
            ..SimConfig::default()
        },
    );
    let captures = sim.captures;
    let input = CalibrationInput::from_captures(&rig, &captures).unwrap();
    let result = calibrate(&input, &FitOptions::default(), &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap();
    assert!(!result.refined_poses.is_empty());
    let t = Thresholds::default();
    let fit = Fit::from_calibration(&result, &input, &captures, None, "the fit");
    let calibration_poses = captures
        .poses()
        .filter(|c| c.kind == StepKind::Pose)
        .count();
    assert_eq!(
        fit.poses.iter().flatten().count(),
        calibration_poses,
        "every calibration pose has the fit's estimate"
    );
    let at_fit = health::assess(&rig, &captures, Some(&fit), &t).unwrap();
    // The same fit from its bundle file has no poses: the nominal poses, and it says so.
    let bundle = CalibrationBundle::from_result(&result, &input).unwrap();
    let from_file = Fit::from_bundle(&bundle, "the fit");
    assert!(from_file.poses.is_empty());
    let at_nominal = health::assess(&rig, &captures, Some(&from_file), &t).unwrap();
    // The platform's scatter is in the pose at the fit's estimate, not in the residual.
    let (fitted, nominal) = (
        median_sensor_residual(&at_fit),
        median_sensor_residual(&at_nominal),
    );
    eprintln!(
        "median sensor residual: {fitted:.2} counts at the fit's poses, {nominal:.2} at the \
         nominal poses"
    );
    assert!(
        fitted < 0.7 * nominal,
        "median sensor residual at the fit's poses {fitted} counts, at the nominal ones {nominal}"
    );
    assert!(
        at_fit.notes.iter().any(|n| n.contains(&format!(
            "at the fit's own estimate of the pose for {calibration_poses}"
        ))),
        "{:?}",
        at_fit.notes
    );
    assert!(
        at_nominal
            .notes
            .iter()
            .any(|n| n.contains("at the nominal pose for")
                && n.contains("the fit carries no poses of its own")),
        "{:?}",
        at_nominal.notes
    );
    // A platform fit has no frame to name: both ways name it alike.
    assert_eq!(fit.source, from_file.source);
}

#[test]
fn a_freehand_fit_is_checked_at_its_own_poses_and_named_by_its_frame_either_way() {
    let rig = Rig::default_rig();
    let captures = freehand_recording(&rig, 7, 12.0);
    let frames = captures
        .captures
        .iter()
        .filter(|c| c.kind == StepKind::Freehand)
        .count();
    let freehand = calibrate_freehand(&rig, &captures, &FreehandOptions::default()).unwrap();
    let t = Thresholds::default();
    let fit = Fit::from_freehand(&freehand, &captures, "fit 1 (bundle)");
    // One name whether the fit comes from the result or its bundle.
    let bundle = CalibrationBundle::from_freehand_fit(&freehand, &rig, &captures).unwrap();
    let from_file = Fit::from_bundle(&bundle, "fit 1 (bundle)");
    assert_eq!(
        fit.source,
        "fit 1 (bundle) (freehand, frame: nominal layout)"
    );
    assert_eq!(fit.source, from_file.source);
    assert_eq!(fit.poses.iter().flatten().count(), freehand.poses_used);

    let report = health::assess(&rig, &captures, Some(&fit), &t).unwrap();
    // The residual column is filled from the freehand frames.
    let fitted = report
        .sensors
        .iter()
        .filter(|s| s.fit.is_some_and(|f| f.fitted))
        .count();
    let with_residual = report
        .sensors
        .iter()
        .filter(|s| s.metric(Metric::ResidualRmsCounts).is_some())
        .count();
    assert!(fitted > 0);
    assert_eq!(with_residual, fitted, "every fitted sensor has a residual");
    let checked = report.poses.iter().filter(|p| p.value.is_some()).count();
    assert!(
        checked >= freehand.poses_used,
        "{checked} of {frames} frames checked, {} in the fit",
        freehand.poses_used
    );
    // A freehand frame has no nominal pose to be misplaced from, and cannot be recaptured.
    assert!(
        report
            .poses
            .iter()
            .all(|p| p.apparent_shift_mm.is_none() && !p.recapture)
    );
    let (_, poses) = report.counts();
    assert_eq!(poses.unchecked, frames - checked);
    assert_eq!(poses.ok + poses.warn + poses.fail, checked);
    // The residual at the fit's poses is the noise's order (1.5 counts per reading).
    let residual = median_sensor_residual(&report);
    eprintln!(
        "freehand: median sensor residual {residual:.2} counts at the fit's poses, {checked} of \
         {frames} frames checked"
    );
    assert!(residual < 5.0, "median sensor residual {residual} counts");
    assert!(
        report
            .notes
            .iter()
            .any(|n| n.contains("at the fit's own estimate of the pose")),
        "{:?}",
        report.notes
    );

    // Its bundle loaded from a file carries no poses: the fit's model locates each frame.
    let located = health::assess(&rig, &captures, Some(&from_file), &t).unwrap();
    let checked = located.poses.iter().filter(|p| p.value.is_some()).count();
    assert!(
        checked * 10 >= frames * 9,
        "{checked} of {frames} frames located"
    );
    assert!(
        located
            .sensors
            .iter()
            .filter(|s| s.metric(Metric::ResidualRmsCounts).is_some())
            .count()
            == fitted
    );
    assert!(
        located.notes.iter().any(|n| n.contains(&format!(
            "where the fit's model locates the magnet for {checked} freehand frames"
        ))),
        "{:?}",
        located.notes
    );
}

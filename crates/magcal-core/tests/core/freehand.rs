//! Freehand recordings on the simulator (SPEC §5.2, §5.3, §6.2): the fit with unknown poses and
//! the change check, small versions (the figures: `cargo run --release -p magcal-core
//! --example freehand_figures`).

use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::freehand::{
    FrameChoice, FrameFix, FreehandOptions, calibrate_freehand,
};
use magcal_core::calibration::{CalibrationInput, FitOptions, calibrate};
use magcal_core::captures::{Capture, CaptureSet};
use magcal_core::change_check::{ArrayVerdict, CheckOptions, Verdict, check_against_bundle};
use magcal_core::evaluation::{EvaluateOptions, EvaluationSet, evaluate_model, set_captures};
use magcal_core::freehand_path::{FreehandPath, HAND_FREQUENCY_HZ, simulate_freehand};
use magcal_core::model::ArrayModel;
use magcal_core::protocol::{FreehandSettings, Protocol, StepKind};
use magcal_core::rig::{DEFAULT_RIG_TOML, Rig};
use magcal_core::simulator::{SimConfig, Truth, simulate_session};
use nalgebra::Vector3;
use std::ops::ControlFlow;

/// The built-in ring with its magnet as what it is: the 6 × 10 mm cylinder (SPEC §3.1).
fn cylinder_rig() -> Rig {
    let text = DEFAULT_RIG_TOML.replacen(
        "moment_am2 = 0.297",
        "shape = \"cylinder\"\ndiameter_m = 0.006\nlength_m = 0.010\nmoment_am2 = 0.297",
        1,
    );
    assert_ne!(text, DEFAULT_RIG_TOML);
    Rig::from_toml_str(&text, "cylinder ring").unwrap()
}

fn recording(
    rig: &Rig,
    seed: u64,
    seconds: f64,
    tests: usize,
    change: Option<&dyn Fn(&mut Truth)>,
) -> CaptureSet {
    let config = SimConfig {
        seed,
        test_poses: tests,
        ..SimConfig::default()
    };
    let settings = FreehandSettings {
        duration_s: seconds,
        ..FreehandSettings::default()
    };
    let path = FreehandPath::random(&rig.working_volume(&[]).0, seed + 100, HAND_FREQUENCY_HZ);
    simulate_freehand(rig, &config, &settings, 50, &path, change)
        .unwrap()
        .captures
}

fn held_out_mm(rig: &Rig, model: &ArrayModel, captures: &CaptureSet) -> f64 {
    let tests = set_captures(captures, EvaluationSet::HeldOut);
    evaluate_model(
        "after",
        model,
        captures,
        &tests,
        &EvaluateOptions::for_rig(rig),
    )
    .unwrap()
    .summary
    .mean_position_3d_mm
}

fn position_error_rms_mm(model: &ArrayModel, truth: &ArrayModel) -> f64 {
    let n = model.sensors.len() as f64;
    (model
        .sensors
        .iter()
        .zip(&truth.sensors)
        .map(|(a, b)| (a.position_m - b.position_m).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt()
        * 1e3
}

#[test]
fn a_freehand_recording_calibrates_in_the_nominal_frame_and_by_anchors() {
    let rig = cylinder_rig();
    let seed = 3;
    let captures = recording(&rig, seed, 25.0, 15, None);
    let freehand = captures
        .captures
        .iter()
        .filter(|c| c.kind == StepKind::Freehand)
        .count();
    assert!(freehand >= 240, "{freehand} frames kept");
    let truth = magcal_core::simulator::VirtualRig::new(
        rig.clone(),
        SimConfig {
            seed,
            ..SimConfig::default()
        },
    )
    .truth()
    .array_model();
    let fit = calibrate_freehand(&rig, &captures, &FreehandOptions::default()).unwrap();
    assert!(
        fit.poses_used * 10 >= freehand * 9,
        "{}",
        fit.summary_lines().join("\n")
    );
    assert_eq!(fit.frame, FrameChoice::NominalLayout);
    assert!(fit.frame_description().contains("nominal layout"));
    let model = fit.result.array_model();
    let nominal = {
        let mut m = ArrayModel::nominal(&rig);
        let b = captures.baseline_counts().unwrap();
        for (i, s) in m.sensors.iter_mut().enumerate() {
            s.offset_counts = Vector3::new(b[3 * i], b[3 * i + 1], b[3 * i + 2]);
        }
        m
    };
    // Every sensor's uncertainty is reported.
    assert!(fit.result.sensors.iter().all(|s| s.std.is_some()));
    let before = held_out_mm(&rig, &nominal, &captures);
    let after = held_out_mm(&rig, &model, &captures);
    assert!(
        after < before / 3.0,
        "held out: nominal {before} mm, freehand {after} mm"
    );
    // The sensors are put where the nominal layout says on average: nearer the truth than the
    // drawing (the truth is the drawing plus scatter, so the frame is the drawing's).
    let fitted = position_error_rms_mm(&model, &truth);
    let drawn = position_error_rms_mm(&nominal, &truth);
    assert!(
        fitted < drawn,
        "sensors {fitted} mm from the truth, the drawing {drawn} mm"
    );

    // Three anchors placed on the platform fix the frame instead.
    let mut with_anchors = captures.clone();
    let anchors = [
        Vector3::new(-0.06, 0.12, 0.0),
        Vector3::new(0.06, 0.12, 0.03),
        Vector3::new(0.0, 0.2, -0.05),
    ];
    let mut vr = magcal_core::simulator::VirtualRig::new(
        rig.clone(),
        SimConfig {
            seed,
            ..SimConfig::default()
        },
    );
    for (i, p) in anchors.iter().enumerate() {
        let pose = magcal_core::physics::MagnetPose::new(
            *p,
            [Vector3::x(), Vector3::y(), Vector3::z()][i],
        );
        vr.place_magnet(Some(pose));
        let c: Capture = vr.capture(StepKind::Pose, Some(pose), 20);
        with_anchors.captures.insert(1, c);
    }
    let by_anchors = calibrate_freehand(
        &rig,
        &with_anchors,
        &FreehandOptions {
            frame: FrameChoice::Anchors,
            ..FreehandOptions::default()
        },
    )
    .unwrap();
    assert_eq!(by_anchors.anchors, 3);
    assert!(by_anchors.frame_description().contains("3 anchor poses"));
    let anchored = held_out_mm(&rig, &by_anchors.result.array_model(), &captures);
    assert!(anchored < before / 3.0, "held out by anchors {anchored} mm");
    // Anchors are required for that frame.
    let err = calibrate_freehand(
        &rig,
        &captures,
        &FreehandOptions {
            frame: FrameChoice::Anchors,
            ..FreehandOptions::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("anchor poses") && err.contains("got 0"),
        "{err}"
    );
}

/// The bundle of a platform calibration of the array with `seed` (the default method).
fn platform_bundle(rig: &Rig, seed: u64) -> CalibrationBundle {
    let protocol = Protocol::default_protocol();
    let sim = simulate_session(
        rig,
        &protocol,
        &SimConfig {
            seed,
            test_poses: 0,
            frames_per_step: Some(10),
            ..SimConfig::default()
        },
    );
    let input = CalibrationInput::from_captures(rig, &sim.captures).unwrap();
    let result = calibrate(&input, &FitOptions::default(), &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap();
    CalibrationBundle::from_result(&result, &input).unwrap()
}

#[test]
fn the_change_check_names_a_moved_sensor_and_a_changed_gain_and_passes_an_unchanged_array() {
    let rig = cylinder_rig();
    let seed = 5;
    let bundle = platform_bundle(&rig, seed);
    let options = CheckOptions::default();
    let unchanged = recording(&rig, seed, 60.0, 0, None);
    let report = check_against_bundle(&rig, &bundle, &unchanged, &options).unwrap();
    let all: Vec<String> = report.sensors.iter().map(|s| s.describe()).collect();
    assert_eq!(
        report.verdict,
        ArrayVerdict::StillTracks,
        "{}\n{}",
        report.headline(),
        all.join("\n")
    );
    assert!(report.changed_ids().is_empty());

    let moved = |t: &mut Truth| t.sensors[6].position_m[0] += 0.003;
    let captures = recording(&rig, seed, 60.0, 0, Some(&moved));
    let report = check_against_bundle(&rig, &bundle, &captures, &options).unwrap();
    assert_eq!(report.verdict, ArrayVerdict::NeedsRecalibration);
    assert_eq!(
        report.changed_ids(),
        [rig.sensors[6].id],
        "{}",
        report.headline()
    );
    let s = &report.sensors[6];
    assert_eq!(s.position.verdict, Verdict::Changed);
    assert!(
        (s.position.value - 0.003).abs() < 0.5e-3,
        "{}",
        s.describe()
    );
    assert!(
        report.headline().contains("changed: sensor 7"),
        "{}",
        report.headline()
    );

    let gain = |t: &mut Truth| {
        for v in &mut t.sensors[11].gain_counts_per_tesla[1] {
            *v *= 1.05;
        }
    };
    let captures = recording(&rig, seed, 60.0, 0, Some(&gain));
    let report = check_against_bundle(&rig, &bundle, &captures, &options).unwrap();
    assert_eq!(
        report.changed_ids(),
        [rig.sensors[11].id],
        "{}",
        report.headline()
    );
    let g = &report.sensors[11].gain[1];
    assert_eq!(g.verdict, Verdict::Changed);
    assert!(
        (g.value - 0.05).abs() < 0.01,
        "{}",
        report.sensors[11].describe()
    );
}

/// Anchors logged where they really are hold the frame inside the fit: the sensors come out
/// where the truth has them with no transform after the fit, and the fit says it was held so.
#[test]
fn anchors_hold_the_frame_inside_the_fit() {
    let rig = cylinder_rig();
    let seed = 4;
    let config = SimConfig {
        seed,
        ..SimConfig::default()
    };
    let mut captures = recording(&rig, seed, 25.0, 0, None);
    let mut vr = magcal_core::simulator::VirtualRig::new(rig.clone(), config.clone());
    for (p, d) in [
        (Vector3::new(-0.06, 0.10, 0.0), Vector3::x()),
        (Vector3::new(0.06, 0.18, 0.06), Vector3::y()),
        (Vector3::new(0.0, 0.25, -0.06), Vector3::z()),
    ] {
        let placed = magcal_core::physics::MagnetPose::new(p, d);
        let actual = vr.place_magnet(Some(placed)).unwrap();
        let c = vr.capture(StepKind::Pose, Some(placed), 50);
        captures
            .captures
            .insert(1, magcal_core::freehand_path::with_true_pose(&c, actual));
    }
    let truth = vr.truth().array_model();
    let fit = calibrate_freehand(
        &rig,
        &captures,
        &FreehandOptions {
            frame: FrameChoice::Anchors,
            ..FreehandOptions::default()
        },
    )
    .unwrap();
    let description = fit.frame_description();
    assert!(
        matches!(fit.fix, FrameFix::InFit { points: 3, .. }),
        "{description}"
    );
    assert!(description.contains("held in the fit"), "{description}");
    let error = position_error_rms_mm(&fit.result.array_model(), &truth);
    assert!(
        error < 0.3,
        "sensors {error} mm rms from the truth; {description}"
    );
    // The same anchors loose (the nominal layout's frame) leave the sensors millimetres off.
    let loose = calibrate_freehand(&rig, &captures, &FreehandOptions::default()).unwrap();
    let loose_error = position_error_rms_mm(&loose.result.array_model(), &truth);
    assert!(
        loose_error > 3.0 * error,
        "{loose_error} mm by the nominal layout"
    );
}

/// A freehand fit's per-sensor σ is how well each sensor is known in the frame the fit fixed
/// (the nominal layout), not the frame's own freedom: a bundle made by it checks a new,
/// unchanged recording of the same array (another path) as unchanged for most sensors, and
/// names a sensor moved 3 mm.
#[test]
fn a_freehand_bundle_checks_a_new_recording_sensor_by_sensor() {
    let rig = cylinder_rig();
    let seed = 6;
    let config = SimConfig {
        seed,
        ..SimConfig::default()
    };
    let record = |path_seed: u64, change: Option<&dyn Fn(&mut Truth)>| {
        let settings = FreehandSettings {
            duration_s: 60.0,
            ..FreehandSettings::default()
        };
        let path = FreehandPath::random(&rig.working_volume(&[]).0, path_seed, HAND_FREQUENCY_HZ);
        simulate_freehand(&rig, &config, &settings, 50, &path, change)
            .unwrap()
            .captures
    };
    let calibration = record(1, None);
    let fit = calibrate_freehand(&rig, &calibration, &FreehandOptions::default()).unwrap();
    assert!(matches!(fit.fix, FrameFix::Transform(_)));
    // Each σ is the joint covariance's diagonal, in the fixed frame.
    let cov = fit.result.sensor_covariance.as_ref().unwrap();
    for (b, &i) in cov.sensors.iter().enumerate() {
        let std = fit.result.sensors[i].std.unwrap();
        for a in 0..3 {
            let want = cov.matrix[(12 * b + a, 12 * b + a)].sqrt();
            assert!((std.position_m[a] - want).abs() <= 1e-12 + 1e-9 * want);
        }
    }
    // 3 σ under the check's position tolerance (1.5 mm): the frame's freedom (the array
    // shifted, turned or scaled as a whole, millimetres) is not in it.
    let worst_mm = fit
        .sensor_uncertainties()
        .iter()
        .filter_map(|(_, u)| u.map(|(p, _)| p.max()))
        .fold(0.0, f64::max);
    assert!(
        3.0 * worst_mm < CheckOptions::default().position_tolerance_m * 1e3,
        "largest position σ {worst_mm} mm\n{}",
        fit.summary_lines().join("\n")
    );
    assert!(
        fit.summary_lines()
            .iter()
            .any(|l| l.contains("relative to the frame as fixed")),
        "{}",
        fit.summary_lines().join("\n")
    );
    let bundle = CalibrationBundle::from_freehand_fit(&fit, &rig, &calibration).unwrap();
    // The bundle keeps the fit's own words for its frame and uncertainty, the summary's lines.
    let kept = bundle.freehand.as_ref().unwrap();
    let lines = fit.summary_lines();
    assert!(
        lines.contains(&format!("frame: {}", kept.frame_fix)),
        "{lines:?}"
    );
    assert!(
        lines.contains(&format!("uncertainty: {}", kept.uncertainty)),
        "{lines:?}"
    );
    assert!(
        kept.uncertainty.contains("32 sensors, position"),
        "{}",
        kept.uncertainty
    );
    let options = CheckOptions::default();

    let unchanged = record(2, None);
    let report = check_against_bundle(&rig, &bundle, &unchanged, &options).unwrap();
    let all: Vec<String> = report.sensors.iter().map(|s| s.describe()).collect();
    let unchanged_count = report
        .sensors
        .iter()
        .filter(|s| s.checked && s.verdict == Verdict::Unchanged)
        .count();
    assert!(
        unchanged_count * 10 >= rig.sensor_count() * 9,
        "{unchanged_count} unchanged: {}\n{}",
        report.headline(),
        all.join("\n")
    );
    assert!(report.changed_ids().is_empty(), "{}", report.headline());

    let moved = |t: &mut Truth| t.sensors[9].position_m[2] += 0.003;
    let report = check_against_bundle(&rig, &bundle, &record(3, Some(&moved)), &options).unwrap();
    assert_eq!(
        report.changed_ids(),
        [rig.sensors[9].id],
        "{}\n{}",
        report.headline(),
        report
            .sensors
            .iter()
            .map(|s| s.describe())
            .collect::<Vec<_>>()
            .join("\n")
    );
}

/// A pose's own tolerance must be a positive number; the error names which pose.
#[test]
fn a_pose_tolerance_that_is_not_positive_is_refused() {
    let rig = cylinder_rig();
    let sim = simulate_session(
        &rig,
        &Protocol::default_protocol(),
        &SimConfig {
            frames_per_step: Some(5),
            ..SimConfig::default()
        },
    );
    let mut input = CalibrationInput::from_captures(&rig, &sim.captures).unwrap();
    input.pose_tolerances = vec![None; input.poses.len()];
    input.pose_tolerances[7] = Some(magcal_core::calibration::PoseTolerance {
        position_m: 0.0,
        angle_rad: 0.1,
    });
    let err = calibrate(&input, &FitOptions::default(), &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap_err()
    .to_string();
    assert!(err.contains("pose_tolerances[7]"), "{err}");
}

/// A freehand fit reports its bundle adjustments' steps and stops when told to (the
/// workbench's Cancel): an error that says so, not a result.
#[test]
fn a_freehand_fit_reports_its_steps_and_stops_when_told() {
    use magcal_core::calibration::CalibrationError;
    use magcal_core::calibration::freehand::{FreehandFitError, calibrate_freehand_with};
    let rig = Rig::default_rig();
    let captures = recording(&rig, 3, 20.0, 0, None);
    let mut steps = 0;
    let fit = calibrate_freehand_with(&rig, &captures, &FreehandOptions::default(), &mut |p| {
        assert!(p.rms_counts.is_finite());
        steps += 1;
        ControlFlow::Continue(())
    })
    .unwrap();
    assert!(steps >= 2, "{steps} progress reports");
    assert!(fit.poses_used > 0);
    let mut asked = 0;
    let stopped =
        calibrate_freehand_with(&rig, &captures, &FreehandOptions::default(), &mut |_| {
            asked += 1;
            ControlFlow::Break(())
        });
    assert_eq!(asked, 1, "it stops at the first step it is told to");
    assert!(
        matches!(
            stopped,
            Err(FreehandFitError::Calibration(CalibrationError::Cancelled))
        ),
        "{:?}",
        stopped.map(|f| f.poses_used)
    );
}

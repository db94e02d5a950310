//! End to end on the simulator: calibrate the virtual rig, then locate held-out `test` poses
//! (true poses, random in the working volume) from a cold start with the calibrated model
//! (the accuracy figures SPEC §6 and §8 hold a calibration to).

use std::ops::ControlFlow;

use magcal_core::calibration::{
    CalibrationInput, CalibrationResult, FitOptions, Method, calibrate,
};
use magcal_core::evaluation::{self, EvaluateOptions};
use magcal_core::exclusions::ExclusionTarget;
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, SimulatedSession, simulate_session};

use crate::held_out::held_out;

fn session(seed: u64, faults: bool) -> (Rig, SimulatedSession) {
    let rig = Rig::default_rig();
    let mut config = SimConfig {
        seed,
        test_poses: 60,
        ..SimConfig::default()
    };
    if faults {
        config = config.with_standard_faults();
    }
    let s = simulate_session(&rig, &Protocol::default_protocol(), &config);
    (rig, s)
}

fn fit(rig: &Rig, s: &SimulatedSession, method: Method) -> CalibrationResult {
    let input = CalibrationInput::from_captures(rig, &s.captures).expect("valid input");
    calibrate(&input, &FitOptions::with_method(method), &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("fit")
}

#[test]
fn joint_and_paper_meet_issue_2_figures() {
    let (rig, s) = session(1, false);
    let joint = held_out("joint", &fit(&rig, &s, Method::Joint).array_model(), &s);
    assert!(joint.mean_abs_position_mm.max() <= 0.3);
    assert!(joint.mean_abs_direction_deg.max() <= 0.3);
    let paper = held_out("paper", &fit(&rig, &s, Method::Paper).array_model(), &s);
    assert!(paper.mean_abs_position_mm.max() <= 1.2 * joint.mean_abs_position_mm.max());
}

#[test]
fn bundle_meets_issue_6_figures_and_beats_joint() {
    for seed in [1, 2] {
        let (rig, s) = session(seed, false);
        let joint = held_out(
            &format!("seed {seed} joint"),
            &fit(&rig, &s, Method::Joint).array_model(),
            &s,
        );
        let bundle = held_out(
            &format!("seed {seed} bundle"),
            &fit(&rig, &s, Method::Bundle).array_model(),
            &s,
        );
        assert!(bundle.mean_abs_position_mm.max() <= 0.12);
        assert!(bundle.mean_abs_direction_deg.max() <= 0.12);
        assert!(bundle.mean_position_3d_mm < joint.mean_position_3d_mm);
        assert!(bundle.mean_direction_deg < joint.mean_direction_deg);
    }
}

#[test]
fn bundle_with_faults_meets_issue_6_figures_and_reports_them() {
    // The figure is a mean over seeds: one session's held-out error moves by a factor of ten
    // from seed to seed (0.03 to 0.28 mm on one axis over seeds 1 to 6).
    let seeds = [1, 2, 3, 4];
    let mut position_mm = nalgebra::Vector3::zeros();
    let mut direction_deg = nalgebra::Vector3::zeros();
    for seed in seeds {
        let (rig, s) = session(seed, true);
        let result = fit(&rig, &s, Method::Bundle);
        let e = held_out(
            &format!("seed {seed} faults bundle"),
            &result.array_model(),
            &s,
        );
        position_mm += e.mean_abs_position_mm / seeds.len() as f64;
        direction_deg += e.mean_abs_direction_deg / seeds.len() as f64;
        // The standard faults: sensor 5's y axis dead, sensor 12 noisy, sensor 20 saturating,
        // pose 40 misplaced by 2 cm.
        let dead = 3 * 4 + 1;
        assert!(
            result
                .exclusions
                .iter()
                .any(|x| x.item == ExclusionTarget::Channel { index: dead }
                    && x.reason.contains("dead")),
            "{:?}",
            result.exclusions
        );
        assert!(result.excluded_channels.contains(&dead));
        let report = result.robust.as_ref().expect("bundle reports");
        // Sensor 12's channels count for next to nothing (12 counts of noise against 1.5); a
        // healthy channel may at most be mildly down-weighted.
        let noisy: Vec<usize> = report
            .downweighted_channels
            .iter()
            .filter(|c| c.1 < 0.1)
            .map(|c| c.0)
            .collect();
        assert_eq!(
            noisy,
            vec![33, 34, 35],
            "{:?}",
            report.downweighted_channels
        );
        let poses: Vec<usize> = report.downweighted_poses.iter().map(|p| p.0).collect();
        assert_eq!(poses, vec![40]);
        assert!(
            report
                .clipped_readings
                .iter()
                .all(|(c, _)| (57..60).contains(c))
        );
        assert!(!report.clipped_readings.is_empty());
        let moved = result
            .refined_poses
            .iter()
            .find(|p| p.index == 40)
            .expect("pose 40");
        assert!(
            (moved.shift_m - 0.02).abs() < 0.002,
            "pose 40 moved {} m",
            moved.shift_m
        );
        // The summary the CLI prints and the GUI lists names each of them.
        let lines = result.robustness_lines();
        let has = |needle: &str| lines.iter().any(|l| l.contains(needle));
        assert!(has("excluded channel s05_y: dead"), "{lines:#?}");
        for channel in ["s12_x", "s12_y", "s12_z"] {
            assert!(
                has(&format!("down-weighted channel {channel} to")),
                "{lines:#?}"
            );
        }
        assert!(has("down-weighted pose 40 (nominal"), "{lines:#?}");
        assert!(has("clipped reading") && has(" of s20_"), "{lines:#?}");
        assert!(has("poses refined"), "{lines:#?}");
    }
    println!("mean over seeds: position {position_mm:.3?} mm, direction {direction_deg:.3?}°");
    assert!(position_mm.max() <= 0.2, "{position_mm:?}");
    assert!(direction_deg.max() <= 0.2, "{direction_deg:?}");
}

#[test]
fn cauchy_loss_also_handles_the_faults() {
    let (rig, s) = session(1, true);
    let input = CalibrationInput::from_captures(&rig, &s.captures).expect("valid input");
    let mut options = FitOptions::with_method(Method::Bundle);
    options.bundle.loss = magcal_core::calibration::RobustLoss::Cauchy { c: 2.385 };
    let result = calibrate(&input, &options, &mut |_| ControlFlow::Continue(())).expect("fit");
    assert_eq!(
        result.robust.as_ref().map(|r| r.loss),
        Some(options.bundle.loss)
    );
    let e = held_out("seed 1 faults bundle cauchy", &result.array_model(), &s);
    assert!(e.mean_abs_position_mm.max() <= 0.2);
    assert!(e.mean_abs_direction_deg.max() <= 0.2);
}

#[test]
fn moment_estimate_splits_the_scale_by_the_nominal_chain() {
    // The true magnet is 5 % stronger than the rig says; the gains are the sensors' own.
    let rig = Rig::default_rig();
    let config = SimConfig {
        seed: 3,
        moment_am2: Some(rig.magnet.moment_am2 * 1.05),
        ..SimConfig::default()
    };
    let s = simulate_session(&rig, &Protocol::default_protocol(), &config);
    let input = CalibrationInput::from_captures(&rig, &s.captures).expect("valid input");
    let mut options = FitOptions::with_method(Method::Bundle);
    let fixed = calibrate(&input, &options, &mut |_| ControlFlow::Continue(())).expect("fit");
    options.bundle.estimate_moment = true;
    let estimated = calibrate(&input, &options, &mut |_| ControlFlow::Continue(())).expect("fit");
    let ratio = estimated.moment_am2 / rig.magnet.moment_am2;
    println!("estimated moment ratio {ratio:.4}");
    // The sensitivities scatter by 10 % per axis, so their mean over 96 axes is ~1 % off.
    assert!((ratio - 1.05).abs() < 0.03, "ratio {ratio}");
    assert_eq!(fixed.moment_am2, rig.magnet.moment_am2);
    // Both describe the same readings.
    let pose = input.poses[10].pose;
    let a = fixed.array_model().predict_signal_counts(&pose);
    let b = estimated.array_model().predict_signal_counts(&pose);
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-6 * x.abs().max(1.0), "{x} vs {y}");
    }
    // ... so the misfit and the robust weights are the same (SPEC §3.1: they were
    // computed with the rescaled gains and the nominal moment, 5 % off on every reading).
    let (f, e) = (fixed.rms_counts(), estimated.rms_counts());
    println!("misfit fixed {f:.3} counts rms, estimated {e:.3}");
    assert!(
        e < 1.05 * f,
        "misfit {e} with the moment estimated, {f} without"
    );
    let robust = estimated.robust.as_ref().expect("bundle report");
    assert!(
        robust.downweighted_channels.is_empty() && robust.downweighted_poses.is_empty(),
        "clean data down-weighted: {robust:?}"
    );
    // The summary (`magcal fit`, the GUI's Fit screen) says what the moment came out as.
    let said = |r: &CalibrationResult| {
        r.robustness_lines()
            .into_iter()
            .find(|l| l.contains("moment was estimated"))
    };
    let line = said(&estimated).expect("the estimated moment is listed");
    assert!(line.contains(&format!("{:.1} %", ratio * 100.0)), "{line}");
    assert_eq!(said(&fixed), None);
}

#[test]
fn bundle_uncertainties_match_the_actual_errors() {
    let (rig, s) = session(1, false);
    let result = fit(&rig, &s, Method::Bundle);
    let truth = s.truth.array_model();
    let mut z2 = 0.0;
    let mut n = 0.0;
    for (c, t) in result.sensors.iter().zip(&truth.sensors) {
        let sd = c.std.expect("bundle reports standard deviations");
        let z = (c.position_m - t.position_m).component_div(&sd.position_m);
        z2 += z.norm_squared();
        n += 3.0;
    }
    let z_rms = (z2 / n).sqrt();
    println!("normalised sensor position error RMS {z_rms:.2}");
    assert!(z_rms > 0.3 && z_rms < 3.0, "{z_rms}");
}

/// Held-out captures in which the saturating sensor 20 clips (seed 1, 20 frames a capture, 100
/// random test poses, a few of which come close enough to sensor 20): fitted as measurements,
/// the clipped readings pull that fix by millimetres; left out, it is as good as the rest.
#[test]
fn clipped_readings_in_held_out_captures_are_left_out() {
    let rig = Rig::default_rig();
    let config = SimConfig {
        seed: 1,
        test_poses: 100,
        frames_per_step: Some(20),
        ..SimConfig::default()
    }
    .with_standard_faults();
    let s = simulate_session(&rig, &Protocol::default_protocol(), &config);
    let model = fit(&rig, &s, Method::Bundle).array_model();
    let (_, indices) = evaluation::select_captures(&s.captures);
    let evaluate = |options: &EvaluateOptions| {
        evaluation::evaluate_model("after", &model, &s.captures, &indices, options)
            .expect("evaluate")
    };
    let aware = evaluate(&EvaluateOptions::for_rig(&rig));
    let blind = evaluate(&EvaluateOptions::default());
    let clipped: Vec<_> = aware
        .points
        .iter()
        .filter(|p| !p.clipped_channels.is_empty())
        .collect();
    assert!(!clipped.is_empty(), "no held-out capture clips");
    for p in &clipped {
        assert!(
            p.clipped_channels.iter().all(|c| (57..60).contains(c)),
            "{:?}",
            p.clipped_channels
        );
        let blind_point = blind
            .points
            .iter()
            .find(|b| b.capture_index == p.capture_index)
            .expect("same capture");
        println!(
            "capture {}: clipped {:?}, 3-D error {:.3} mm left out, {:.3} mm fitted",
            p.capture_index,
            p.clipped_channels,
            p.position_error_3d_mm,
            blind_point.position_error_3d_mm
        );
    }
    let worst = |e: &evaluation::ModelEvaluation| {
        e.points
            .iter()
            .map(|p| p.position_error_3d_mm)
            .fold(0.0, f64::max)
    };
    println!(
        "worst 3-D error: {:.3} mm left out, {:.3} mm fitted; mean |error| {:.3?} mm vs {:.3?} mm",
        worst(&aware),
        worst(&blind),
        aware.summary.mean_abs_position_mm.as_slice(),
        blind.summary.mean_abs_position_mm.as_slice()
    );
    // Fitted as measurements the clipped readings pull a fix by more than a millimetre, many
    // times its error with them left out.
    assert!(
        worst(&blind) > 1.0 && worst(&blind) > 5.0 * worst(&aware),
        "the clipped capture should matter"
    );
    assert!(worst(&aware) < 0.6, "worst {:.3} mm", worst(&aware));
    assert!(aware.summary.mean_abs_position_mm.max() <= 0.2);
    assert!(aware.summary.mean_abs_direction_deg.max() <= 0.2);
    let table = evaluation::format_table(&evaluation::Evaluation {
        set: evaluation::EvaluationSet::HeldOut,
        before: aware.clone(),
        after: aware.clone(),
    });
    assert!(table.contains("left out clipped s20_"), "{table}");
}

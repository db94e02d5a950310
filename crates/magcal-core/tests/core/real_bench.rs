//! The simulator's real-bench effects (issue 13): offsets that drift, a magnet magnetised off
//! its geometric axis, a cruder fixture. Each is recovered by the fit, and with all of them on
//! the held-out poses are still located within 0.10 mm per axis and 0.10°.

use std::ops::ControlFlow;

use magcal_core::calibration::{
    CalibrationInput, CalibrationResult, FitOptions, Method, calibrate,
};
use magcal_core::drift::TimeSource;
use magcal_core::evaluation::{self, ErrorSummary, EvaluateOptions};
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, SimulatedSession, simulate_session};

fn session(config: SimConfig) -> (Rig, SimulatedSession) {
    let rig = Rig::default_rig();
    let s = simulate_session(&rig, &height_baselines(), &config);
    (rig, s)
}

/// The built-in protocol: it takes a baseline before each new height (as a real bench needs).
fn height_baselines() -> Protocol {
    Protocol::default_protocol()
}

fn fit(rig: &Rig, s: &SimulatedSession) -> (CalibrationInput, CalibrationResult) {
    let input = CalibrationInput::from_captures(rig, &s.captures).expect("valid input");
    let result = calibrate(
        &input,
        &FitOptions::with_method(Method::Bundle),
        &mut |_| ControlFlow::Continue(()),
    )
    .expect("fit");
    (input, result)
}

fn held_out(label: &str, result: &CalibrationResult, s: &SimulatedSession) -> ErrorSummary {
    let (set, indices) = evaluation::select_captures(&s.captures);
    assert_eq!(set, evaluation::EvaluationSet::HeldOut);
    let e = evaluation::evaluate_model(
        "after",
        &result.array_model(),
        &s.captures,
        &indices,
        &EvaluateOptions::default(),
    )
    .expect("evaluate")
    .summary;
    println!(
        "{label}: position {:.3?} mm, direction {:.3?} deg (mean angle {:.3}°), {}/{} converged",
        e.mean_abs_position_mm.as_slice(),
        e.mean_abs_direction_deg.as_slice(),
        e.mean_direction_deg,
        e.converged,
        e.points
    );
    assert_eq!(e.converged, e.points);
    e
}

/// RMS over channels of (estimated − true) drift from the first baseline to the last, relative
/// to the RMS of the true drift.
fn drift_error(input: &CalibrationInput, s: &SimulatedSession) -> f64 {
    let drift = input.drift.as_ref().expect("drift reported");
    assert_eq!(drift.time_source, TimeSource::CaptureTimes);
    let times: Vec<f64> = s
        .captures
        .captures
        .iter()
        .filter(|c| c.kind == StepKind::Baseline)
        .map(|c| c.t_s.expect("timed"))
        .collect();
    let first = s.truth.offset_drift_counts(times[0]);
    let last = s.truth.offset_drift_counts(times[times.len() - 1]);
    let (mut err_sq, mut true_sq) = (0.0, 0.0);
    for sensor in &drift.sensors {
        for a in 0..3 {
            let c = 3 * sensor.index + a;
            let truth = last[c] - first[c];
            err_sq += (sensor.drift_counts[a] - truth).powi(2);
            true_sq += truth * truth;
        }
    }
    (err_sq / true_sq).sqrt()
}

/// The mean of the calibration poses' placement errors (nominal − true, m): the fixture defines
/// the world frame only through them, so a fit's frame is off the truth by about this much (σ
/// of one placement / √poses: 0.1 mm per axis for 1 mm and 99 poses) whatever the estimator.
fn fixture_frame_offset_m(s: &SimulatedSession) -> nalgebra::Vector3<f64> {
    let offsets: Vec<_> = s
        .captures
        .captures
        .iter()
        .zip(&s.true_poses)
        .filter(|(c, _)| c.kind == StepKind::Pose)
        .map(|(c, t)| c.pose.expect("pose").position_m - t.expect("placed").position_m)
        .collect();
    offsets.iter().sum::<nalgebra::Vector3<f64>>() / offsets.len() as f64
}

#[test]
fn with_every_real_bench_effect_each_is_recovered_and_the_held_out_poses_are_located() {
    let seeds = 1..=4u64;
    let mut position_mm = nalgebra::Vector3::zeros();
    let mut direction_deg = nalgebra::Vector3::zeros();
    let mut frame_mm = nalgebra::Vector3::zeros();
    for seed in seeds.clone() {
        let config = SimConfig {
            seed,
            test_poses: 40,
            ..SimConfig::default().real_bench()
        };
        let (rig, s) = session(config.clone());
        let (input, result) = fit(&rig, &s);
        let e = held_out(&format!("real bench, seed {seed}"), &result, &s);
        let drift_rel = drift_error(&input, &s);
        let robust = result.robust.as_ref().expect("bundle report");
        let placement = robust.placement;
        let axis = robust.magnet_axis.expect("axis estimated").axis;
        let true_axis = config.magnet_axis();
        let frame = fixture_frame_offset_m(&s) * 1e3;
        println!(
            "  drift error {:.1} % of the true drift; placement {:.3} mm / {:.3}° (truth {:.3} \
             mm / {:.3}°); magnet axis {:.3}° (truth {:.3}°), tilt error {:.3}°; the \
             fixture's frame is off by {:.3?} mm",
            100.0 * drift_rel,
            placement.position_m * 1e3,
            placement.angle_rad.to_degrees(),
            config.placement_sigma_m * 1e3,
            config.placement_per_component_rad().to_degrees(),
            axis.offset_rad().to_degrees(),
            true_axis.offset_rad().to_degrees(),
            (axis.tilt - true_axis.tilt).norm().to_degrees(),
            frame.as_slice(),
        );
        // Each effect recovered: the drift within 10 %, the fixture's scatter within 30 %, the
        // magnetisation axis within 0.2°.
        assert!(drift_rel <= 0.10, "seed {seed}: drift error {drift_rel}");
        let within_30 = |est: f64, truth: f64| (est / truth - 1.0).abs() <= 0.30;
        assert!(within_30(placement.position_m, config.placement_sigma_m));
        assert!(within_30(
            placement.angle_rad,
            config.placement_per_component_rad()
        ));
        assert!((axis.tilt - true_axis.tilt).norm() < 0.2f64.to_radians());
        let n = seeds.clone().count() as f64;
        position_mm += e.mean_abs_position_mm / n;
        direction_deg += e.mean_abs_direction_deg / n;
        frame_mm += frame.abs() / n;
    }
    println!(
        "mean over seeds: position {:.3?} mm, direction {:.3?}°, fixture frame offset {:.3?} mm",
        position_mm.as_slice(),
        direction_deg.as_slice(),
        frame_mm.as_slice()
    );
    // The paper's per-axis direction error within 0.10°; the position within 0.10 mm of the
    // offset of the frame that the fixture's scatter leaves (which no fit can see).
    assert!(direction_deg.max() <= 0.10, "{direction_deg:?}");
    for a in 0..3 {
        assert!(
            position_mm[a] <= 0.10 + frame_mm[a],
            "axis {a}: {position_mm:?} vs frame {frame_mm:?}"
        );
    }
}

/// The magnet as a calibrated object: a magnet 6 % weaker than the rig says, magnetised 2° off
/// its axis, is found as such (the moment by the chain's nominal sensitivity on average, which
/// the simulator's ±10 % gains meet to about 1 %), and the bundle records it.
#[test]
fn the_magnet_is_calibrated_and_the_bundle_records_it() {
    let rig = Rig::default_rig();
    let true_moment_am2 = 0.94 * rig.magnet.moment_am2;
    let config = SimConfig {
        seed: 5,
        moment_am2: Some(true_moment_am2),
        frames_per_step: Some(20),
        ..SimConfig::default().real_bench()
    };
    let (rig, s) = session(config.clone());
    let input = CalibrationInput::from_captures(&rig, &s.captures).expect("valid input");
    let mut options = FitOptions::with_method(Method::Bundle);
    options.bundle.estimate_moment = true;
    let result = calibrate(&input, &options, &mut |_| ControlFlow::Continue(())).expect("fit");
    let ratio = result.moment_am2 / true_moment_am2;
    println!(
        "moment {:.4} A·m² for {true_moment_am2:.4} (ratio {ratio:.4})",
        result.moment_am2
    );
    assert!((ratio - 1.0).abs() < 0.02, "{ratio}");
    let bundle = magcal_core::bundle::CalibrationBundle::from_result(&result, &input).unwrap();
    assert_eq!(bundle.moment_source, magcal_core::bundle::MOMENT_CALIBRATED);
    let back =
        magcal_core::bundle::CalibrationBundle::from_toml_str(&bundle.to_toml_string(), "mem")
            .expect("loads back");
    let axis = back.magnet_axis.expect("recorded");
    assert!((axis.tilt - config.magnet_axis().tilt).norm() < 0.2f64.to_radians());
    assert_eq!(back.to_array_model().magnet_axis, axis);
    assert_eq!(back.moment_am2, result.moment_am2);
}

//! The simulator's real-bench effects (SPEC §6.1, §12.3): offsets that drift, a magnet magnetised off
//! its geometric axis, a cruder fixture. Each is recovered by the fit, and with all of them on
//! the held-out poses are still located within 0.10 mm per axis and 0.10° in the frame the
//! fixture realised.

use std::ops::ControlFlow;

use magcal_core::calibration::{
    CalibrationInput, CalibrationResult, FitOptions, Method, calibrate,
};
use magcal_core::drift::TimeSource;
use magcal_core::evaluation::ErrorSummary;
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, SimulatedSession, simulate_session};
use nalgebra::Vector3;

use crate::held_out::{FixtureFrame, held_out_points, in_fixture_frame, print_summary};

fn session(config: SimConfig) -> (Rig, SimulatedSession) {
    let rig = Rig::default_rig();
    // The built-in protocol: a baseline at the start, before each new height and at the end.
    let protocol = Protocol::default_protocol();
    assert_eq!(
        protocol
            .steps
            .iter()
            .filter(|s| s.kind == StepKind::Baseline)
            .count(),
        4
    );
    let s = simulate_session(&rig, &protocol, &config);
    (rig, s)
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

/// Held-out figures over several seeds (means of each seed's mean absolute error per axis).
#[derive(Default)]
struct Figures {
    /// Against the true poses in the ideal world frame (mm, °).
    position_mm: Vector3<f64>,
    direction_deg: Vector3<f64>,
    /// With the truth carried into the frame the fixture realised (mm, °).
    fixture_position_mm: Vector3<f64>,
    fixture_direction_deg: Vector3<f64>,
    /// What a perfect calibration in the fixture's frame would show in the ideal frame: how far
    /// that frame moves the held-out poses (mm).
    frame_only_position_mm: Vector3<f64>,
}

/// Simulates, fits and evaluates a real-bench session for each seed, checking that each
/// effect is recovered: the drift within 10 %, the fixture's scatter within 30 %, the
/// magnetisation axis within 0.2°.
fn real_bench_figures(seeds: std::ops::RangeInclusive<u64>) -> Figures {
    let n = seeds.clone().count() as f64;
    let mut f = Figures::default();
    for seed in seeds {
        let config = SimConfig {
            seed,
            test_poses: 40,
            ..SimConfig::default().real_bench()
        };
        let (rig, s) = session(config.clone());
        let (input, result) = fit(&rig, &s);
        let points = held_out_points(&result.array_model(), &s);
        let e = ErrorSummary::of(&points);
        print_summary(&format!("real bench, seed {seed}"), &e);
        let frame = FixtureFrame::of(&s, &config);
        let in_frame = in_fixture_frame(&points, &frame);
        print_summary("  in the fixture's frame", &in_frame);
        let frame_only = points
            .iter()
            .map(|p| (frame.apply(&p.nominal).position_m - p.nominal.position_m).abs() * 1e3)
            .sum::<Vector3<f64>>()
            / points.len() as f64;
        let drift_rel = drift_error(&input, &s);
        let robust = result.robust.as_ref().expect("bundle report");
        let placement = robust.placement;
        let axis = robust.magnet_axis.expect("axis estimated").axis;
        let true_axis = config.magnet_axis();
        println!(
            "  drift error {:.1} % of the true drift; placement {:.3} mm / {:.3}° (truth {:.3} \
             mm / {:.3}°); magnet axis {:.3}° (truth {:.3}°), tilt error {:.3}°; the fixture's \
             frame: translation {:.3?} mm, rotation {:.4}°, scale 1{:+.1e}, moves the held-out \
             poses {:.3?} mm",
            100.0 * drift_rel,
            placement.position_m * 1e3,
            placement.angle_rad.to_degrees(),
            config.placement_sigma_m * 1e3,
            config.placement_per_component_rad().to_degrees(),
            axis.offset_rad().to_degrees(),
            true_axis.offset_rad().to_degrees(),
            (axis.tilt - true_axis.tilt).norm().to_degrees(),
            (frame.translation_m * 1e3).as_slice(),
            frame.angle_rad().to_degrees(),
            frame.scale - 1.0,
            frame_only.as_slice(),
        );
        assert!(drift_rel <= 0.10, "seed {seed}: drift error {drift_rel}");
        let within_30 = |est: f64, truth: f64| (est / truth - 1.0).abs() <= 0.30;
        assert!(within_30(placement.position_m, config.placement_sigma_m));
        assert!(within_30(
            placement.angle_rad,
            config.placement_per_component_rad()
        ));
        assert!((axis.tilt - true_axis.tilt).norm() < 0.2f64.to_radians());
        f.position_mm += e.mean_abs_position_mm / n;
        f.direction_deg += e.mean_abs_direction_deg / n;
        f.fixture_position_mm += in_frame.mean_abs_position_mm / n;
        f.fixture_direction_deg += in_frame.mean_abs_direction_deg / n;
        f.frame_only_position_mm += frame_only / n;
    }
    println!(
        "mean over seeds: position {:.3?} mm, direction {:.3?}°; in the fixture's frame {:.3?} \
         mm, {:.3?}°; a perfect calibration in the fixture's frame {:.3?} mm",
        f.position_mm.as_slice(),
        f.direction_deg.as_slice(),
        f.fixture_position_mm.as_slice(),
        f.fixture_direction_deg.as_slice(),
        f.frame_only_position_mm.as_slice(),
    );
    f
}

/// The real-bench figures: 0.10 mm per axis and 0.10°. Measured against the frame the fixture
/// realised, since the fixture's nominal poses are all a calibration knows of the world frame;
/// in the ideal frame the direction still meets 0.10°, and the position is at most 0.05 mm per
/// axis worse than a perfect calibration in the fixture's frame would be (that frame itself
/// moves the held-out poses by about 0.1 mm at 1 mm placement scatter and 99 poses).
fn assert_issue_13_figures(f: &Figures) {
    assert!(
        f.fixture_position_mm.max() <= 0.10,
        "{:?}",
        f.fixture_position_mm
    );
    assert!(
        f.fixture_direction_deg.max() <= 0.10,
        "{:?}",
        f.fixture_direction_deg
    );
    assert!(f.direction_deg.max() <= 0.10, "{:?}", f.direction_deg);
    for a in 0..3 {
        assert!(
            f.position_mm[a] <= f.frame_only_position_mm[a] + 0.05,
            "axis {a}: {:?} vs the fixture's frame alone {:?}",
            f.position_mm,
            f.frame_only_position_mm
        );
    }
}

#[test]
fn with_every_real_bench_effect_each_is_recovered_and_the_held_out_poses_are_located() {
    assert_issue_13_figures(&real_bench_figures(1..=4));
}

/// The same over 16 seeds (about a minute on two cores), for the figures in the notes:
/// `cargo test -p magcal-core --test core real_bench -- --ignored --nocapture`.
#[test]
#[ignore]
fn real_bench_figures_over_16_seeds() {
    assert_issue_13_figures(&real_bench_figures(1..=16));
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

//! A rig of digital sensors that report µT (no ADC chain) end to end: simulate a session on it
//! (the simulator makes fixed-point counts through the rig's readout), fit it, check it against
//! the same session on the counts rig, run health and localization, save and load the bundle.

use std::ops::ControlFlow;

use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::{self, CalibrationInput, FitOptions};
use magcal_core::evaluation::{self, EvaluateOptions};
use magcal_core::health::{self, Severity, Thresholds};
use magcal_core::protocol::Protocol;
use magcal_core::rig::{Readout, Rig};
use magcal_core::simulator::{SimConfig, simulate_session};

fn asset(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../assets/rigs")
        .join(name)
}

/// Mean 3-D position error (mm) and direction error (°) on the held-out poses, before and after.
fn session_errors(rig: &Rig, config: &SimConfig) -> ((f64, f64), (f64, f64), CalibrationBundle) {
    let protocol = Protocol::default_protocol();
    let sim = simulate_session(rig, &protocol, config);
    let input = CalibrationInput::from_captures(rig, &sim.captures).expect("fit input");
    let result = calibration::calibrate(&input, &FitOptions::default(), &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("the fit");
    let bundle = CalibrationBundle::from_result(&result, &input).expect("a valid bundle");
    let e = evaluation::evaluate(
        &magcal_core::model::ArrayModel::nominal(rig),
        &bundle.to_array_model(),
        &sim.captures,
        &EvaluateOptions::for_rig(rig),
    )
    .expect("localization of the held-out poses");
    let pair = |m: &evaluation::ModelEvaluation| {
        assert!(m.failures.is_empty(), "{:?}", m.failures);
        (m.summary.mean_position_3d_mm, m.summary.mean_direction_deg)
    };
    (pair(&e.before), pair(&e.after), bundle)
}

#[test]
fn a_microtesla_rig_calibrates_end_to_end_like_the_counts_rig() {
    let ut_rig = Rig::load(&asset("mmc5983-32.toml")).expect("µT rig");
    assert!(matches!(ut_rig.readout, Readout::Microtesla { .. }));
    // Digital sensors: about 0.1 µT rms noise, i.e. 2 counts at the rig's 0.05 µT per count.
    let config = SimConfig {
        seed: 7,
        test_poses: 20,
        frames_per_step: Some(30),
        noise_counts: 2.0,
        ..SimConfig::default()
    };
    let (before, after, bundle) = session_errors(&ut_rig, &config);
    // Uncalibrated: millimetres off; calibrated: a fraction of one, as on the counts rig.
    assert!(before.0 > 1.5, "before {before:?}");
    assert!(after.0 < 0.5 && after.1 < 0.5, "after {after:?}");
    let counts_rig = Rig::default_rig();
    // The same field resolution on the counts rig: 60.8 counts/µT × 0.1 µT ≈ 6 counts.
    let counts_config = SimConfig {
        noise_counts: 6.1,
        ..config.clone()
    };
    let (_, counts_after, _) = session_errors(&counts_rig, &counts_config);
    assert!(
        after.0 <= 2.0 * counts_after.0 + 0.1,
        "µT rig {:.3} mm vs counts rig {:.3} mm",
        after.0,
        counts_after.0
    );

    // Health on the µT session: a healthy array fails nothing.
    let sim = simulate_session(&ut_rig, &Protocol::default_protocol(), &config);
    let assessment = health::assess_with_default_fit(
        &ut_rig,
        &sim.captures,
        &Thresholds::default(),
        &FitOptions::default(),
        &mut |_| ControlFlow::Continue(()),
    )
    .expect("health check");
    assert!(
        assessment.report.status() < Severity::Fail,
        "{:?}",
        assessment.report.strict_failures()
    );

    // The bundle saves, loads and belongs to the µT rig.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bundle.toml");
    bundle.save(&path).expect("save");
    let loaded = CalibrationBundle::load(&path).expect("load");
    loaded.check_rig(&ut_rig, "bundle.toml").expect("same rig");
    assert_eq!(loaded.sensor_ids(), ut_rig.sensor_ids());
}

#[test]
fn the_example_text_rigs_load() {
    let text = Rig::load(&asset("wearable32-text.toml")).expect("text-link counts rig");
    assert!(matches!(text.readout, Readout::Adc(_)));
    assert_eq!(text.sensors, Rig::default_rig().sensors);
    let ut = Rig::load(&asset("mmc5983-32.toml")).expect("µT rig");
    assert_eq!(ut.sensors, Rig::default_rig().sensors);
    // 0.05 µT per count: 20 counts per µT, zero field at 32768.
    assert!((ut.readout.counts_per_tesla() * 1e-6 - 20.0).abs() < 1e-9);
    assert_eq!(ut.readout.zero_field_counts(), 32768.0);
}

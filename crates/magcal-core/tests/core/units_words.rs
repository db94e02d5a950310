//! Units and words that fit any rig (SPEC §11.1): a µT rig's health is
//! judged and worded in µT, a counts rig's as before; the protocol's fixture gives the words
//! for a misplaced magnet; captures without a spread get a noise estimated from the fit's
//! residuals, and health says so.

use std::ops::ControlFlow;

use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::{self, CalibrationInput, FitOptions};
use magcal_core::display_unit::DisplayUnit;
use magcal_core::health::{self, FindingKind, Thresholds};
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::simulator::{Fault, SimConfig, simulate_session};

fn asset(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../assets/rigs")
        .join(name)
}

/// The µT rig of the assets at 0.02 µT per count (50 counts per µT).
fn microtesla_rig() -> Rig {
    let text = std::fs::read_to_string(asset("mmc5983-32.toml")).unwrap();
    let text = text.replace("ut_per_count = 0.05", "ut_per_count = 0.02");
    assert!(text.contains("ut_per_count = 0.02"));
    Rig::from_toml_str(&text, "mmc5983 at 0.02").unwrap()
}

fn noisy_findings(report: &health::HealthReport) -> Vec<(u32, String)> {
    report
        .sensors
        .iter()
        .flat_map(|s| s.findings.iter().map(move |f| (s.id, f)))
        .filter(|(_, f)| f.kind == FindingKind::Noisy)
        .map(|(id, f)| (id, f.message.clone()))
        .collect()
}

fn health_of(rig: &Rig, config: &SimConfig) -> health::HealthReport {
    let sim = simulate_session(rig, &Protocol::default_protocol(), config);
    health::assess_with_default_fit(
        rig,
        &sim.captures,
        &Thresholds::default(),
        &FitOptions::default(),
        &mut |_| ControlFlow::Continue(()),
    )
    .expect("health")
    .report
}

#[test]
fn a_microtesla_rig_is_judged_and_worded_in_microtesla() {
    let rig = microtesla_rig();
    assert_eq!(
        DisplayUnit::of_rig(&rig),
        DisplayUnit::Microtesla { ut_per_count: 0.02 }
    );
    // 0.1 µT rms is 5 counts here: above the counts rig's 3-count warning, healthy in µT.
    // Sensor 9 at 1.5 µT (75 counts) is noisy.
    let config = SimConfig {
        seed: 3,
        test_poses: 0,
        frames_per_step: Some(20),
        noise_counts: 5.0,
        faults: vec![Fault::NoisySensor {
            sensor_id: 9,
            noise_counts: 75.0,
        }],
        ..SimConfig::default()
    };
    let report = health_of(&rig, &config);
    let noisy = noisy_findings(&report);
    assert_eq!(noisy.len(), 1, "{noisy:?}");
    let (id, message) = &noisy[0];
    assert_eq!(*id, 9);
    assert!(
        message.contains("µT rms at rest") && message.contains("under 1.000 µT"),
        "{message}"
    );
    assert!(!message.contains("counts"), "{message}");
    // The value shown is the noise in µT: 75 counts × 0.02 ≈ 1.5.
    let shown: f64 = message
        .split(" µT rms")
        .next()
        .and_then(|head| head.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(f64::NAN);
    assert!((1.2..1.8).contains(&shown), "{message}");
}

#[test]
fn a_counts_rig_is_judged_and_worded_as_before() {
    let rig = Rig::default_rig();
    let config = SimConfig {
        seed: 3,
        test_poses: 0,
        frames_per_step: Some(20),
        faults: vec![Fault::NoisySensor {
            sensor_id: 9,
            noise_counts: 8.0,
        }],
        ..SimConfig::default()
    };
    let report = health_of(&rig, &config);
    let noisy = noisy_findings(&report);
    assert_eq!(noisy.len(), 1, "{noisy:?}");
    assert!(
        noisy[0]
            .1
            .contains("counts rms at rest where a healthy sensor shows 1–2."),
        "{}",
        noisy[0].1
    );
    // The same 5 counts that are healthy on the µT rig above warn here.
    let limits = Thresholds::default().noise_limits_counts(DisplayUnit::of_rig(&rig));
    assert_eq!(limits, (3.0, 6.0));
}

#[test]
fn captures_without_a_spread_get_a_noise_from_the_residuals_and_health_says_so() {
    let rig = Rig::default_rig();
    // A robot logger: one reading per pose, no n_frames, no _std columns.
    let config = SimConfig {
        seed: 5,
        test_poses: 0,
        frames_per_step: Some(1),
        placement_sigma_m: 0.0,
        placement_sigma_rad: 0.0,
        faults: vec![Fault::NoisySensor {
            sensor_id: 4,
            noise_counts: 12.0,
        }],
        ..SimConfig::default()
    };
    let mut sim = simulate_session(&rig, &Protocol::default_protocol(), &config);
    for c in &mut sim.captures.captures {
        c.std_counts = None;
        c.n_frames = 1;
    }
    assert!(!sim.captures.has_std());
    let input = CalibrationInput::from_captures(&rig, &sim.captures).unwrap();
    let result = calibration::calibrate(&input, &FitOptions::default(), &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap();
    let bundle = CalibrationBundle::from_result(&result, &input).unwrap();
    // The bundle carries the estimate where a measured noise would be (weights, χ²).
    let noise = bundle.channel_noise_counts().expect("estimated noise");
    let sensor4 = noise[9..12].iter().sum::<f64>() / 3.0;
    let others: f64 = noise[..9].iter().sum::<f64>() / 9.0;
    assert!(
        sensor4 > 3.0 * others,
        "sensor 4 {sensor4}, others {others}"
    );
    assert!(
        (1.0..4.0).contains(&others),
        "healthy channels {others} counts"
    );

    let fit = health::Fit::from_calibration(&result, &input, &sim.captures, None, "the fit");
    let report = health::assess(&rig, &sim.captures, Some(&fit), &Thresholds::default()).unwrap();
    assert!(
        report
            .notes
            .iter()
            .any(|n| n.contains("the noise was estimated from the fit's residuals")),
        "{:?}",
        report.notes
    );
    let noisy = noisy_findings(&report);
    assert!(
        noisy
            .iter()
            .any(|(id, m)| *id == 4 && m.contains("estimated from the fit's residuals")),
        "{noisy:?}"
    );
    // Without a fit nothing is estimated, and the noise check says it was skipped.
    let bare = health::assess(&rig, &sim.captures, None, &Thresholds::default()).unwrap();
    assert!(
        bare.notes.iter().any(|n| n.contains("the noise check")),
        "{:?}",
        bare.notes
    );
    assert!(noisy_findings(&bare).is_empty());
}

#[test]
fn the_fixture_gives_the_words_for_a_misplaced_magnet() {
    // Neutral words assume no platform.
    for word in ["hole", "rod", "platform", "ring"] {
        assert!(!health::NEUTRAL_MISPLACEMENT_HINT.contains(word));
    }
    // The built-in protocol describes its own fixture, and a session's copy keeps it.
    let paper = Protocol::default_protocol();
    let hint = paper
        .fixture
        .misplacement_hint
        .clone()
        .expect("paper fixture");
    assert!(hint.contains("wrong hole"), "{hint}");
    let copy = Protocol::from_toml_str(&paper.to_toml_string(), "copy").unwrap();
    assert_eq!(copy.fixture, paper.fixture);
    // A protocol without [fixture] loads as before, with none.
    let text = "name = \"p\"\nframes_per_pose = 5\n\n[[poses]]\nposition_m = [0.0, 0.1, 0.0]\ndirection = [0.0, 1.0, 0.0]\n";
    let plain = Protocol::from_toml_str(text, "p").unwrap();
    assert_eq!(plain.fixture.misplacement_hint, None);
    let bad = format!(
        "{text}\n[fixture]\nmisplacement_hint = \"{}\"\n",
        "x".repeat(300)
    );
    let e = Protocol::from_toml_str(&bad, "p").unwrap_err().to_string();
    assert!(e.contains("fixture.misplacement_hint"), "{e}");
}

//! Any text given as a calibration bundle (`bundle.toml`, what tracking software loads) either
//! loads into a bundle that satisfies what the loader promises to check, or gives an error
//! naming the file; a loaded bundle written with `to_toml_string` loads again to an equal one.
#![no_main]

use libfuzzer_sys::fuzz_target;
use magcal_core::bundle::CalibrationBundle;
use magcal_core::exclusions::ExclusionTarget;
use magcal_core::rig::Rig;
use magcal_fuzz::check_error_message;

const ORIGIN: &str = "fuzz-bundle.toml";

fn check_bundle(b: &CalibrationBundle) {
    assert!(!b.rig_name.trim().is_empty());
    assert!(b.moment_am2.is_finite() && b.moment_am2 > 0.0);
    assert!(!b.sensors.is_empty());
    let channels = 3 * b.sensors.len();
    let mut ids: Vec<u32> = b.sensors.iter().map(|s| s.id).collect();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), b.sensors.len(), "duplicate sensor ids accepted");
    for (i, s) in b.sensors.iter().enumerate() {
        let finite = s
            .position_m
            .iter()
            .chain(s.k.iter())
            .chain(s.m.iter())
            .chain(s.gain_counts_per_tesla.iter())
            .chain(s.offset_counts.iter())
            .all(|v| v.is_finite());
        assert!(finite, "sensor {i}: non-finite number accepted");
        assert!(s.residual_rms_counts.is_finite() && s.residual_rms_counts >= 0.0);
        if s.fitted {
            let g = &s.gain_counts_per_tesla;
            assert!(g.norm() > 0.0, "sensor {i}: zero gain accepted");
        }
        if let Some(std) = &s.std {
            assert!(std.position_m.iter().all(|v| v.is_finite()));
            assert!(std.gain_counts_per_tesla.iter().all(|v| v.is_finite()));
        }
    }
    for e in &b.excluded {
        match e.item {
            ExclusionTarget::Sensor { id } => assert!(ids.binary_search(&id).is_ok()),
            ExclusionTarget::Channel { index } => assert!(index < channels),
            ExclusionTarget::Pose { .. } => {}
        }
    }
    for d in &b.downweighted {
        assert!((0.0..=1.0).contains(&d.weight), "weight {}", d.weight);
    }
    // What localization takes from a bundle.
    let model = b.to_array_model();
    assert_eq!(model.sensors.len(), b.sensors.len());
    let excluded = b.excluded_channels();
    assert!(excluded.iter().all(|&c| c < channels), "{excluded:?}");
    assert!(excluded.windows(2).all(|w| w[0] < w[1]));
    assert_eq!(model.excluded_channels, excluded);
    // Checking it against a rig answers, whatever the bundle says.
    let _ = b.check_rig(&Rig::default_rig(), ORIGIN);
}

fuzz_target!(|data: &[u8]| {
    // CalibrationBundle::load reads the file as UTF-8 text first.
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let bundle = match CalibrationBundle::from_toml_str(text, ORIGIN) {
        Ok(b) => b,
        Err(e) => {
            check_error_message(&e.to_string(), ORIGIN);
            return;
        }
    };
    check_bundle(&bundle);

    let written = bundle.to_toml_string();
    assert!(!written.is_empty(), "to_toml_string failed (empty)");
    let back = match CalibrationBundle::from_toml_str(&written, "rewritten.toml") {
        Ok(back) => back,
        Err(e) => panic!("a loaded bundle written out does not load again: {e}\n{written}"),
    };
    assert_eq!(back, bundle, "bundle changed by a write and load");
    assert_eq!(
        back.to_toml_string(),
        written,
        "writing is not a fixed point"
    );
});

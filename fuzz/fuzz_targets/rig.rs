//! Any text given as a rig file (`assets/rigs/*.toml`) either loads into a rig that satisfies
//! what `Rig::from_toml_str` promises to check, or gives an error naming the file; a loaded rig
//! written with `to_toml_string` loads again to an equal rig.
#![no_main]

use libfuzzer_sys::fuzz_target;
use magcal_core::rig::{MIN_SENSORS, Rig};
use magcal_fuzz::check_error_message;

const ORIGIN: &str = "fuzz-rig.toml";

/// Whether to assert that the signal chain of an accepted rig gives a finite, positive gain
/// (`counts_per_tesla`). The validation checks each factor, not their product, so factors
/// near `f64::MAX` overflow (see fuzz/README.md, "Findings"). Off so the target explores
/// past that finding; turn it on when the loader bounds the product.
const CHECK_FINITE_GAIN: bool = true;

fn check_rig(rig: &Rig) {
    assert!(rig.sensor_count() >= MIN_SENSORS);
    assert_eq!(rig.channel_count(), 3 * rig.sensor_count());
    let m = rig.magnet.moment_am2;
    assert!(m.is_finite() && m > 0.0, "moment {m}");
    let readout = rig.readout;
    if let Some(adc) = readout.adc() {
        assert!((1..=24).contains(&adc.bits), "bits {}", adc.bits);
        for v in [
            adc.vref_v,
            adc.zero_v,
            adc.gain,
            adc.bridge_v,
            adc.sensitivity_mv_per_v_per_gauss,
        ] {
            assert!(v.is_finite() && v > 0.0, "adc value {v}");
        }
        assert!(adc.zero_v < adc.vref_v);
    }
    let adc = readout;
    let zero = adc.zero_field_counts();
    assert!(
        zero.is_finite() && zero >= 0.0 && zero <= adc.max_counts(),
        "zero-field counts {zero} outside 0..={}",
        adc.max_counts()
    );
    let gain = adc.counts_per_tesla();
    if CHECK_FINITE_GAIN {
        assert!(
            gain.is_finite() && gain > 0.0,
            "accepted rig has counts_per_tesla {gain}: {adc:?}"
        );
    }
    let mut ids: Vec<u32> = rig.sensors.iter().map(|s| s.id).collect();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(
        ids.len(),
        rig.sensor_count(),
        "duplicate sensor ids accepted"
    );
    for (i, s) in rig.sensors.iter().enumerate() {
        assert_eq!(rig.sensor_index(s.id), Some(i));
        assert!(s.position_m.iter().all(|v| v.is_finite()));
        assert!(s.axes.iter().all(|v| v.is_finite()));
        for r in 0..3 {
            let n = s.axes.row(r).norm();
            assert!(
                (n - 1.0).abs() <= 1e-3,
                "sensor {i} axis row {r} length {n}"
            );
        }
        let det = s.sensor_from_world().determinant();
        assert!(det > 0.0, "sensor {i} axes determinant {det}");
        if CHECK_FINITE_GAIN {
            let g = rig.nominal_gain_counts_per_tesla(i);
            assert!(g.iter().all(|v| v.is_finite()));
        }
    }
    let ys = rig.layer_y_values();
    assert!(!ys.is_empty() && ys.len() <= rig.sensor_count());
    assert!(
        ys.windows(2).all(|w| w[0] < w[1]),
        "layers not ascending: {ys:?}"
    );
}

fuzz_target!(|data: &[u8]| {
    // Rig::load reads the file as UTF-8 text first.
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let rig = match Rig::from_toml_str(text, ORIGIN) {
        Ok(rig) => rig,
        Err(e) => {
            check_error_message(&e.to_string(), ORIGIN);
            return;
        }
    };
    check_rig(&rig);

    let written = rig.to_toml_string();
    assert!(
        !written.is_empty(),
        "to_toml_string failed (empty) for {rig:?}"
    );
    let back = match Rig::from_toml_str(&written, "rewritten.toml") {
        Ok(back) => back,
        Err(e) => panic!("a loaded rig written out does not load again: {e}\n{written}"),
    };
    assert_eq!(back, rig, "rig changed by a write and load");
    assert_eq!(
        back.to_toml_string(),
        written,
        "writing is not a fixed point"
    );
});

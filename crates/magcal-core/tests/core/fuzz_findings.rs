//! The parsers' fuzz findings (`fuzz/artifacts/*/*.repro`, see `fuzz/README.md`), each kept as
//! a regression test on the very input the fuzzer or its reader found.

use std::path::PathBuf;

use magcal_core::bundle::CalibrationBundle;
use magcal_core::captures::CaptureSet;
use magcal_core::exclusions::SuggestedExclusions;
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;

fn repro(target: &str, name: &str) -> String {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fuzz/artifacts")
        .join(target)
        .join(name);
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    String::from_utf8_lossy(&bytes).into_owned()
}

/// An error message quotes at most ~200 characters of its input, however long the input.
fn short<E: std::fmt::Display>(e: E) -> String {
    let m = e.to_string();
    assert!(m.len() < 2000, "{} bytes: {}", m.len(), &m[..300]);
    m
}

#[test]
fn long_inputs_give_short_messages() {
    for (target, name) in [
        ("rig", "long-line-message.repro"),
        ("protocol", "long-message.repro"),
        ("bundle", "long-message.repro"),
        ("bundle", "long-created-message.repro"),
        ("exclusions", "long-message.repro"),
        ("captures_csv", "long-cell-message.repro"),
    ] {
        let text = repro(target, name);
        match target {
            "rig" => short(Rig::from_toml_str(&text, "r.toml").unwrap_err()),
            "protocol" => short(Protocol::from_toml_str(&text, "p.toml").unwrap_err()),
            "bundle" => short(CalibrationBundle::from_toml_str(&text, "b.toml").unwrap_err()),
            "exclusions" => short(SuggestedExclusions::from_toml_str(&text, "e.toml").unwrap_err()),
            _ => short(CaptureSet::read_csv(text.as_bytes(), "c.csv").unwrap_err()),
        };
    }
}

#[test]
fn a_captures_direction_survives_write_and_read_exactly() {
    let text = repro("captures_csv", "direction-renormalised.repro");
    let set = CaptureSet::read_csv(text.as_bytes(), "c.csv").unwrap();
    let mut written = Vec::new();
    set.write_csv(&mut written).unwrap();
    let again = CaptureSet::read_csv(written.as_slice(), "again.csv").unwrap();
    let poses = |s: &CaptureSet| s.captures.iter().map(|c| c.pose).collect::<Vec<_>>();
    assert_eq!(poses(&again), poses(&set));
}

#[test]
fn directions_too_long_to_normalise_are_refused() {
    let text = repro("captures_csv", "huge-direction.repro");
    assert!(CaptureSet::read_csv(text.as_bytes(), "c.csv").is_err());
    let text = repro("protocol", "huge-direction.repro");
    let e = short(Protocol::from_toml_str(&text, "p.toml").unwrap_err());
    assert!(e.contains("direction"), "{e}");
}

#[test]
fn a_protocol_name_with_any_character_survives_the_sessions_copy() {
    for name in ["name-escape.repro", "name-nfd.repro"] {
        let p = Protocol::from_toml_str(&repro("protocol", name), "p.toml").unwrap();
        let back = Protocol::from_toml_str(&p.to_toml_string(), "copy").unwrap();
        assert_eq!(back.name, p.name, "{name}");
        assert_eq!(back.steps, p.steps, "{name}");
    }
}

#[test]
fn protocols_that_cannot_be_run_are_refused() {
    for (name, expect) in [
        ("grid-memory.repro", "at most"),
        ("repeated-heights.repro", "listed twice"),
        ("zero-frames.repro", "frames"),
    ] {
        let e = short(Protocol::from_toml_str(&repro("protocol", name), "p.toml").unwrap_err());
        assert!(e.contains(expect), "{name}: {e}");
    }
}

#[test]
fn an_adc_chain_whose_gain_overflows_is_refused() {
    let e =
        short(Rig::from_toml_str(&repro("rig", "overflowing-gain.repro"), "r.toml").unwrap_err());
    assert!(e.contains("adc"), "{e}");
}

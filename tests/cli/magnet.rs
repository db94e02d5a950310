//! Finite magnets (SPEC §3.1) on the command line: a rig that names a cylinder magnet simulates its exact
//! field, `magcal fit` says which model it fitted with and the bundle carries it; a bad
//! `[magnet]` key is one line naming the rig file and the key.

use crate::support::magcal;

/// The built-in rig with its 6 × 10 mm N45 magnet described as what it is.
fn cylinder_rig(dir: &std::path::Path, magnet: &str) -> std::path::PathBuf {
    let text = magcal_core::rig::DEFAULT_RIG_TOML.replacen("moment_am2 = 0.297", magnet, 1);
    let path = dir.join("rig.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_cylinder_rig_simulates_fits_and_says_so_in_the_bundle() {
    let tmp = tempfile::tempdir().unwrap();
    let rig = cylinder_rig(
        tmp.path(),
        "shape = \"cylinder\"\ndiameter_m = 0.006\nlength_m = 0.010\nremanence_t = 1.3",
    );
    let session = tmp.path().join("s1");
    let (ok, _, err) = magcal(&[
        "simulate",
        "--rig",
        rig.to_str().unwrap(),
        "--frames",
        "5",
        "--out",
        session.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let bundle = tmp.path().join("b.toml");
    let (ok, out, err) = magcal(&[
        "fit",
        session.to_str().unwrap(),
        "--out",
        bundle.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("magnet      cylinder Ø6 × 10 mm"), "{out}");
    let text = std::fs::read_to_string(&bundle).unwrap();
    assert!(
        text.contains("[magnet]") && text.contains("shape = \"cylinder\""),
        "{text}"
    );
}

#[test]
fn a_bad_magnet_key_is_one_line_naming_the_rig_and_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let rig = cylinder_rig(
        tmp.path(),
        "shape = \"cylinder\"\ndiameter_m = 0.006\nremanence_t = 1.3",
    );
    let (ok, _, err) = magcal(&[
        "simulate",
        "--rig",
        rig.to_str().unwrap(),
        "--out",
        tmp.path().join("s").to_str().unwrap(),
    ]);
    assert!(!ok);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("rig.toml") && err.contains("magnet.length_m") && err.contains("missing"),
        "{err}"
    );
}

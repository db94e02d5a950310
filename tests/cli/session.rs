//! The command line honours what the session means, as the workbench does: the operator's
//! exclusions apply to `fit` (and say so), `--ignore-exclusions` overrides them, a damaged
//! exclusions file is named and refused, and every fit is kept in the session, the newest
//! active.

use std::path::Path;

use super::support::{SMALL, magcal, simulate};

fn fit(session: &Path, out: &Path, extra: &[&str]) -> (String, String) {
    let mut args = vec![
        "fit",
        session.to_str().unwrap(),
        "--method",
        "joint",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let (ok, stdout, stderr) = magcal(&args);
    assert!(ok, "{stderr}");
    (stdout, stderr)
}

const SENSOR_7: &str = "# by the operator\n[[items]]\nreason = \"cracked solder joint\"\n\n[items.target]\ntype = \"sensor\"\nid = 7\n";

#[test]
fn fit_applies_the_sessions_exclusions_and_keeps_every_fit() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("s");
    simulate(&s, SMALL);
    let plain = tmp.path().join("plain.toml");
    let (stdout, _) = fit(&s, &plain, &[]);
    assert!(stdout.contains("32 sensors fitted of 32"), "{stdout}");
    assert!(stdout.contains("kept as fit 1"), "{stdout}");

    std::fs::write(s.join("exclusions.toml"), SENSOR_7).unwrap();
    let excluded = tmp.path().join("excluded.toml");
    let (stdout, stderr) = fit(&s, &excluded, &[]);
    assert!(stdout.contains("31 sensors fitted of 32"), "{stdout}");
    assert!(
        stderr.contains("sensor 7 (cracked solder joint)") && stderr.contains("exclusions.toml"),
        "{stderr}"
    );
    let bundle = std::fs::read_to_string(&excluded).unwrap();
    assert_ne!(bundle, std::fs::read_to_string(&plain).unwrap());
    assert!(
        bundle.contains("cracked solder joint"),
        "the bundle says why"
    );

    let ignored = tmp.path().join("ignored.toml");
    let (stdout, stderr) = fit(&s, &ignored, &["--ignore-exclusions"]);
    assert!(stdout.contains("32 sensors fitted of 32"), "{stdout}");
    assert!(stderr.contains("--ignore-exclusions"), "{stderr}");

    // Three fits kept in the session, the newest active; each is the bundle written to --out.
    let index = std::fs::read_to_string(s.join("fits/index.toml")).unwrap();
    assert!(index.contains("active = 3"), "{index}");
    for (id, out) in [(1, &plain), (2, &excluded), (3, &ignored)] {
        let kept = s.join(format!("fits/fit-{id:03}-joint.toml"));
        assert_eq!(
            std::fs::read_to_string(kept).unwrap(),
            std::fs::read_to_string(out).unwrap()
        );
    }

    // health checks against the session's active fit and names the exclusions.
    let (_, stdout, stderr) = magcal(&["health", s.to_str().unwrap()]);
    assert!(stderr.contains("active fit: fit 3"), "{stderr}");
    assert!(stdout.contains("operator excluded 1 item"), "{stdout}");
}

#[test]
fn a_damaged_exclusions_file_is_named_and_nothing_is_fitted_unless_ignored() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("s");
    simulate(&s, SMALL);
    std::fs::write(s.join("exclusions.toml"), "[[items]\nreason = ").unwrap();
    let out = tmp.path().join("b.toml");
    let (ok, _, stderr) = magcal(&[
        "fit",
        s.to_str().unwrap(),
        "--method",
        "joint",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok, "a damaged exclusions file was fitted as none");
    assert!(
        stderr.contains("exclusions.toml: line 1, column ")
            && stderr.contains("--ignore-exclusions"),
        "{stderr}"
    );
    assert!(!out.exists());
    let (stdout, stderr) = fit(&s, &out, &["--ignore-exclusions"]);
    assert!(
        stderr.contains("going on without the exclusions"),
        "{stderr}"
    );
    assert!(stdout.contains("32 sensors fitted of 32"), "{stdout}");
}

#[test]
fn evaluate_leaves_the_excluded_sensors_out_of_localization() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("s");
    simulate(&s, SMALL);
    std::fs::write(s.join("exclusions.toml"), SENSOR_7).unwrap();
    let b = tmp.path().join("b.toml");
    fit(&s, &b, &[]);
    let (ok, stdout, stderr) = magcal(&[
        "evaluate",
        "--bundle",
        b.to_str().unwrap(),
        s.to_str().unwrap(),
        "--no-cramer-rao",
    ]);
    assert!(ok, "{stderr}");
    assert!(stderr.contains("apply to localization"), "{stderr}");
    assert!(stdout.contains("mm"), "{stdout}");
}

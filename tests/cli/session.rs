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

/// `magcal repair` mends a session headlessly as the workbench's Repair does: a torn last line
/// is cut (the original kept as a backup), renumbered capture checks left waiting by a repair
/// cut short are put in place, and a session with nothing to mend is left untouched.
#[test]
fn repair_mends_a_session_from_the_command_line() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("s");
    simulate(&s, SMALL);
    let captures = s.join("captures.csv");
    let good = std::fs::read(&captures).unwrap();
    let mut torn = good.clone();
    torn.extend_from_slice(b"pose,0.01,0.1");
    std::fs::write(&captures, &torn).unwrap();
    let checks = "row,step,time,message\n3,3,2026-12-25T12:00:00+00:00,renumbered\n";
    std::fs::write(s.join("capture_checks.csv"), "row,step,time,message\n").unwrap();
    std::fs::write(s.join("capture_checks.csv.repair"), checks).unwrap();

    // A reading command says what is wrong and writes nothing.
    let (ok, _, err) = magcal(&["health", s.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(err.contains("cut short"), "{err}");
    assert_eq!(std::fs::read(&captures).unwrap(), torn);

    let (ok, out, err) = magcal(&["repair", s.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("repaired"), "{out}");
    assert_eq!(std::fs::read(&captures).unwrap(), good);
    assert_eq!(
        std::fs::read_to_string(s.join("capture_checks.csv")).unwrap(),
        checks
    );
    assert!(!s.join("capture_checks.csv.repair").exists());
    let backups: Vec<String> = out
        .lines()
        .filter_map(|l| l.strip_prefix("backup      "))
        .map(str::to_string)
        .collect();
    assert_eq!(backups.len(), 2, "{out}");
    let captures_backup = backups
        .iter()
        .find(|b| b.contains("captures.csv.bak-"))
        .unwrap();
    assert_eq!(std::fs::read(captures_backup).unwrap(), torn);

    let listing = |dir: &Path| {
        let mut names: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        names.sort();
        names
    };
    let before = listing(&s);
    let (ok, out, err) = magcal(&["repair", s.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("nothing to repair"), "{out}");
    assert_eq!(listing(&s), before);
    let (ok, _, err) = magcal(&["repair", tmp.path().join("none").to_str().unwrap()]);
    assert!(!ok && err.contains("cannot open session"), "{err}");
}

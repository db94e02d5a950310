//! A damaged file never silently changes the result, and results that
//! cannot be used are not "ok". Each command on a session whose exclusions file is damaged or
//! whose protocol is shorter than its journal refuses naming the file; a bundle is named as a
//! kept fit only when it is that fit's file byte for byte; a bundle too thin to locate with,
//! or with numbers out of any physical range, is refused; track refuses another array's frames.

use std::path::{Path, PathBuf};

use super::support::{SMALL, magcal, simulate};

/// `magcal fit S --method joint --out OUT EXTRA…`: (exit 0, stdout, stderr).
fn fit(session: &Path, out: &Path, extra: &[&str]) -> (bool, String, String) {
    let mut args = vec![
        "fit",
        session.to_str().unwrap(),
        "--method",
        "joint",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    magcal(&args)
}

/// A simulated session fitted once (joint, fit 1 active) and its bundle, in a new folder.
fn fitted() -> (tempfile::TempDir, PathBuf, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("s");
    simulate(&s, SMALL);
    let b = tmp.path().join("b.toml");
    let (ok, _, err) = fit(&s, &b, &[]);
    assert!(ok, "{err}");
    (tmp, s, b)
}

const TYPO: &str =
    "[[items]]\nreason = \"cracked solder joint\"\n\n[items.target]\ntype = \"sensr\"\nid = 7\n";
const NO_REASON: &str = "[[items]]\n\n[items.target]\ntype = \"sensor\"\nid = 7\n";

#[test]
fn a_damaged_exclusions_file_stops_every_command_on_the_session() {
    let (tmp, s, b) = fitted();
    let index_before = std::fs::read(s.join("fits/index.toml")).unwrap();
    let binary: &[u8] = b"[[items]]\nreason = \"x\xff\xfe\"\n";
    let cases: [(&str, &[u8], &str); 3] = [
        ("typo", TYPO.as_bytes(), "line 5, column "),
        ("no reason", NO_REASON.as_bytes(), "missing field `reason`"),
        ("binary", binary, "line 2, column 12: not UTF-8"),
    ];
    let s_arg = s.to_str().unwrap();
    for (name, content, expected) in cases {
        std::fs::write(s.join("exclusions.toml"), content).unwrap();
        let out = tmp.path().join(format!("{name}.toml"));
        let (ok, stdout, stderr) = fit(&s, &out, &[]);
        assert!(!ok, "{name}: fit exit 0: {stdout}");
        assert!(
            stderr.contains("exclusions.toml") && stderr.contains(expected),
            "{name}: {stderr}"
        );
        assert!(!out.exists(), "{name}: a bundle was written");
        let html = tmp.path().join("r.html");
        let b_arg = b.to_str().unwrap();
        for args in [
            vec!["health", s_arg, "--strict"],
            vec!["health", s_arg, "--bundle", b_arg],
            vec![
                "report",
                s_arg,
                "--out",
                html.to_str().unwrap(),
                "--no-cross-validation",
                "--no-cramer-rao",
            ],
            vec![
                "evaluate",
                "--bundle",
                b_arg,
                s_arg,
                "--no-cross-validation",
                "--no-cramer-rao",
            ],
        ] {
            let (ok, _, stderr) = magcal(&args);
            assert!(!ok, "{name}: {args:?} exit 0");
            assert!(
                stderr.contains("exclusions.toml") && stderr.contains(expected),
                "{name}: {args:?}: {stderr}"
            );
        }
        assert!(!html.exists(), "{name}: a report was written");
    }
    // Nothing was kept as a fit of the session.
    assert_eq!(
        std::fs::read(s.join("fits/index.toml")).unwrap(),
        index_before
    );

    // --ignore-exclusions goes on without them, and says so.
    let out = tmp.path().join("ignored.toml");
    let (ok, stdout, stderr) = fit(&s, &out, &["--ignore-exclusions"]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("32 sensors fitted of 32"), "{stdout}");
    assert!(
        stderr.contains("--ignore-exclusions: going on without the exclusions")
            && stderr.contains("exclusions.toml"),
        "{stderr}"
    );
    for args in [
        vec!["health", s_arg, "--ignore-exclusions"],
        vec![
            "evaluate",
            "--bundle",
            b.to_str().unwrap(),
            s_arg,
            "--no-cross-validation",
            "--no-cramer-rao",
            "--ignore-exclusions",
        ],
    ] {
        let (ok, _, stderr) = magcal(&args);
        assert!(ok, "{args:?}: {stderr}");
        assert!(
            stderr.contains("going on without the exclusions"),
            "{stderr}"
        );
    }
}

/// The session's `protocol.toml` cut after its `keep`-th pose.
fn shorten_protocol(session: &Path, keep: usize) {
    let path = session.join("protocol.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let cut = text.match_indices("[[poses]]").nth(keep).unwrap().0;
    std::fs::write(&path, &text[..cut]).unwrap();
}

#[test]
fn a_protocol_shorter_than_the_journal_is_refused_naming_both_counts() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("s");
    simulate(&s, SMALL);
    shorten_protocol(&s, 50);
    let out = tmp.path().join("b.toml");
    let (ok, stdout, stderr) = fit(&s, &out, &[]);
    assert!(!ok, "fit exit 0: {stdout}");
    assert!(
        stderr.contains("protocol.toml has ")
            && stderr.contains(" steps but ")
            && stderr.contains("journal.csv files captures under steps up to "),
        "{stderr}"
    );
    assert!(!out.exists());
    // Not even without the exclusions: the captures would be left out all the same.
    let (ok, _, stderr) = fit(&s, &out, &["--ignore-exclusions"]);
    assert!(!ok && stderr.contains("protocol.toml has "), "{stderr}");
    let (ok, _, stderr) = magcal(&["health", s.to_str().unwrap()]);
    assert!(!ok && stderr.contains("protocol.toml has "), "{stderr}");
}

#[test]
fn a_bundle_is_a_kept_fit_only_when_byte_identical() {
    let (tmp, s, b) = fitted();
    let report = |bundle: &Path| -> String {
        let html = tmp.path().join("r.html");
        let (ok, _, err) = magcal(&[
            "report",
            s.to_str().unwrap(),
            "--bundle",
            bundle.to_str().unwrap(),
            "--out",
            html.to_str().unwrap(),
            "--no-cross-validation",
            "--no-cramer-rao",
        ]);
        assert!(ok, "{err}");
        std::fs::read_to_string(&html).unwrap()
    };
    // --out wrote the same bytes as the kept fit: it is fit 1.
    let html = report(&b);
    assert!(
        html.contains("fit 1 of the session, active"),
        "not labelled"
    );
    // An edited copy (one residual changed, the created time and digest kept) is not.
    let text = std::fs::read_to_string(&b).unwrap();
    let sensors = text.find("\n[[sensors]]\n").unwrap();
    let at = sensors
        + text[sensors..].find("residual_rms_counts = ").unwrap()
        + "residual_rms_counts = ".len();
    let edited_text = format!("{}9{}", &text[..at], &text[at..]);
    let edited = tmp.path().join("edited.toml");
    std::fs::write(&edited, edited_text).unwrap();
    let html = report(&edited);
    assert!(
        !html.contains("fit 1 of the session"),
        "an edited copy is labelled as the kept fit"
    );
    assert!(html.contains("outside bundle"), "no outside label");
    assert!(html.contains("edited.toml"), "the path is not named");
}

/// The bundle at `path` with `fitted = false` on every sensor after the first `keep`.
fn unfit_all_but(path: &Path, keep: usize, out: &Path) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut parts: Vec<String> = text.split("\n[[sensors]]\n").map(str::to_string).collect();
    for part in parts.iter_mut().skip(1 + keep) {
        *part = part.replace("fitted = true", "fitted = false");
    }
    std::fs::write(out, parts.join("\n[[sensors]]\n")).unwrap();
}

#[test]
fn health_strict_fails_a_bundle_with_too_few_calibrated_sensors() {
    let (tmp, s, b) = fitted();
    let s_arg = s.to_str().unwrap();
    let thin = tmp.path().join("thin.toml");
    unfit_all_but(&b, 4, &thin);
    let (ok, stdout, stderr) = magcal(&[
        "health",
        s_arg,
        "--bundle",
        thin.to_str().unwrap(),
        "--strict",
    ]);
    assert!(!ok, "--strict passed: {stdout}");
    assert!(!stdout.contains("Overall: ok"), "{stdout}");
    assert!(stdout.contains("Overall: fail"), "{stdout}");
    assert!(stdout.contains("uncalibrated"), "{stdout}");
    assert!(
        stdout.contains("4 of 32 sensors are calibrated"),
        "{stdout}"
    );
    assert!(stderr.contains("--strict"), "{stderr}");
    // One unfitted sensor of 32: a warning, not a failure.
    let one = tmp.path().join("one.toml");
    let text = std::fs::read_to_string(&b).unwrap();
    std::fs::write(&one, text.replacen("fitted = true", "fitted = false", 1)).unwrap();
    let (_, stdout, _) = magcal(&["health", s_arg, "--bundle", one.to_str().unwrap()]);
    let line = stdout
        .lines()
        .find(|l| l.contains("uncalibrated"))
        .unwrap_or_else(|| panic!("no finding: {stdout}"));
    assert!(line.trim_start().starts_with("WARN"), "{line}");
}

#[test]
fn a_fit_that_would_leave_fewer_sensors_than_localization_needs_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("s");
    simulate(&s, SMALL);
    let mut text = String::new();
    for id in 5..=32 {
        text.push_str(&format!(
            "[[items]]\nreason = \"out\"\n\n[items.target]\ntype = \"sensor\"\nid = {id}\n\n"
        ));
    }
    std::fs::write(s.join("exclusions.toml"), text).unwrap();
    let out = tmp.path().join("b.toml");
    let (ok, stdout, stderr) = fit(&s, &out, &[]);
    assert!(!ok, "fit exit 0: {stdout}");
    assert!(
        stderr.contains("only 4 of 32 sensors are left to fit")
            && stderr.contains("localization needs at least 5"),
        "{stderr}"
    );
    assert!(!out.exists() && !s.join("fits").join("index.toml").exists());
}

#[test]
fn report_refuses_a_bundle_with_every_sensor_excluded() {
    let (tmp, s, b) = fitted();
    let text = std::fs::read_to_string(&b).unwrap();
    let mut excluded = String::new();
    for id in 1..=32 {
        excluded.push_str(&format!("\n[[excluded]]\nwhat = \"sensor\"\nid = {id}\n"));
    }
    let at = text.find("\n[[sensors]]\n").unwrap();
    let all_out = tmp.path().join("all-out.toml");
    std::fs::write(
        &all_out,
        format!("{}{excluded}\n{}", &text[..at], &text[at..]),
    )
    .unwrap();
    let html = tmp.path().join("r.html");
    let (ok, _, stderr) = magcal(&[
        "report",
        s.to_str().unwrap(),
        "--bundle",
        all_out.to_str().unwrap(),
        "--out",
        html.to_str().unwrap(),
        "--no-cross-validation",
        "--no-cramer-rao",
    ]);
    assert!(!ok, "report exit 0");
    assert!(
        stderr.contains("only 0 of 32 sensors are fitted and not excluded"),
        "{stderr}"
    );
    assert!(!html.exists());
}

#[test]
fn a_bundle_number_out_of_any_physical_range_is_refused_naming_key_and_sensor() {
    let (tmp, s, b) = fitted();
    let text = std::fs::read_to_string(&b).unwrap();
    // The first offset of sensor 1 made 1e300.
    let key = "offset_counts = [";
    let at = text.find(key).unwrap() + key.len();
    let rest = &text[at..];
    let start = rest.find(|c: char| c.is_ascii_digit() || c == '-').unwrap();
    let end = start
        + rest[start..]
            .find(|c: char| c == ',' || c == ']' || c.is_whitespace())
            .unwrap();
    let huge = tmp.path().join("huge.toml");
    std::fs::write(
        &huge,
        format!("{}{}1e300{}", &text[..at], &rest[..start], &rest[end..]),
    )
    .unwrap();
    for args in [
        vec![
            "locate",
            "--bundle",
            huge.to_str().unwrap(),
            "--frames",
            s.join("captures.csv").to_str().unwrap(),
            "--out",
            tmp.path().join("fixes.csv").to_str().unwrap(),
        ],
        vec![
            "health",
            s.to_str().unwrap(),
            "--bundle",
            huge.to_str().unwrap(),
        ],
    ] {
        let (ok, _, stderr) = magcal(&args);
        assert!(!ok, "{args:?} exit 0");
        assert!(
            stderr.contains("sensors[0] (id 1).offset_counts") && stderr.contains("1e300"),
            "{args:?}: {stderr}"
        );
    }
}

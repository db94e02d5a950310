//! The command line end to end: simulate → fit → locate → evaluate on a small session, and every
//! malformed input makes it exit non-zero with a message that names the file and the row or
//! field, never a panic.

use std::path::{Path, PathBuf};

use super::support::magcal;

/// A small simulated session (few frames) and its bundle, shared by the tests in this file.
fn fixture() -> &'static (tempfile::TempDir, PathBuf, PathBuf) {
    static FIXTURE: std::sync::OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> =
        std::sync::OnceLock::new();
    FIXTURE.get_or_init(|| {
        let tmp = tempfile::tempdir().expect("tempdir");
        let session = tmp.path().join("s");
        let (ok, _, err) = magcal(&[
            "simulate",
            "--frames",
            "10",
            "--test-poses",
            "3",
            "--out",
            session.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        let bundle = tmp.path().join("b.toml");
        let (ok, _, err) = magcal(&[
            "fit",
            session.to_str().unwrap(),
            "--out",
            bundle.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        (tmp, session, bundle)
    })
}

fn captures_text() -> String {
    std::fs::read_to_string(fixture().1.join("captures.csv")).unwrap()
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// Runs `fit` and `locate` on a captures file with one damaged row: `fit` must fail cleanly,
/// naming the file and the row's line; `locate` goes on, writes that row as not converged and
/// names its line on stderr.
fn assert_rejected(name: &str, text: &str, expect: &[&str]) {
    let tmp = tempfile::tempdir().unwrap();
    let path = write(tmp.path(), name, text);
    let p = path.to_str().unwrap();
    let out = tmp.path().join("out.toml");
    let bundle = fixture().2.to_str().unwrap();
    let check_message = |args: &[&str], err: &str| {
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
        assert!(
            err.contains(name),
            "{args:?}: message does not name the file: {err}"
        );
        for e in expect {
            assert!(err.contains(e), "{args:?}: message lacks `{e}`: {err}");
        }
    };
    let args = ["fit", p, "--out", out.to_str().unwrap()];
    let (ok, _, err) = magcal(&args);
    assert!(!ok, "{args:?} accepted {name}");
    check_message(&args, &err);
    assert!(!out.exists(), "fit wrote a bundle from {name}");

    let fixes = tmp.path().join("fixes.csv");
    let args = [
        "locate",
        "--bundle",
        bundle,
        "--frames",
        p,
        "--out",
        fixes.to_str().unwrap(),
    ];
    let (ok, _, err) = magcal(&args);
    assert!(ok, "{args:?} stopped at the bad row: {err}");
    check_message(&args, &err);
    assert!(err.contains("written as not converged"), "{err}");
    let written = std::fs::read_to_string(&fixes).unwrap();
    let rows: Vec<&str> = written.lines().skip(1).collect();
    let poses = text
        .lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty() && !l.starts_with("baseline"))
        .count();
    assert_eq!(rows.len(), poses, "one output row per input row");
    assert_eq!(
        rows.iter().filter(|r| **r == ",,,,,,,false,,,,").count(),
        1,
        "{written}"
    );
    assert!(
        rows.iter().filter(|r| r.contains(",true,")).count() >= poses - 1,
        "{written}"
    );
}

#[test]
fn truncated_file_names_the_row() {
    let text = captures_text();
    let cut = &text[..text.len() / 2];
    assert_rejected("truncated.csv", cut, &["line", "cells"]);
}

#[test]
fn non_numeric_cell_names_row_and_column() {
    let text = captures_text();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let column = lines[0].split(',').position(|c| c == "s01_z").unwrap();
    let mut cells: Vec<String> = lines[3].split(',').map(String::from).collect();
    cells[column] = "abc".into();
    lines[3] = cells.join(",");
    assert_rejected(
        "nonnumeric.csv",
        &lines.join("\n"),
        &["line 4", "s01_z", "abc"],
    );
}

#[test]
fn wrong_column_count_names_the_row() {
    let text = captures_text();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[5].push_str(",1.0");
    assert_rejected("columns.csv", &lines.join("\n"), &["line 6", "cells"]);
}

#[test]
fn nan_and_infinite_numbers_are_rejected() {
    for bad in ["NaN", "inf", "-inf"] {
        let text = captures_text();
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        let mut cells: Vec<String> = lines[2].split(',').map(String::from).collect();
        cells[20] = bad.into();
        lines[2] = cells.join(",");
        assert_rejected("nan.csv", &lines.join("\n"), &["line 3", "not finite"]);
    }
}

#[test]
fn missing_baseline_is_named_by_fit_when_baselines_are_asked_for() {
    let text = captures_text();
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| !l.starts_with("baseline"))
        .collect();
    let tmp = tempfile::tempdir().unwrap();
    let path = write(tmp.path(), "nobaseline.csv", &kept.join("\n"));
    let out = tmp.path().join("b.toml");
    let (ok, _, err) = magcal(&[
        "fit",
        path.to_str().unwrap(),
        "--offsets",
        "baselines",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(
        err.contains("nobaseline.csv") && err.contains("baseline"),
        "{err}"
    );
    assert!(!err.contains("panicked"));
}

/// A robot logger's file: no baseline, a `run` column. The fit estimates the offsets and a
/// background per run, says so, and the bundle records it; evaluate and locate use the
/// fitted offsets.
#[test]
fn without_a_baseline_fit_estimates_the_offsets_and_evaluate_uses_them() {
    let text = captures_text();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    let mut kept = vec![format!("{header},run")];
    let mut pose = 0;
    for l in lines.filter(|l| !l.starts_with("baseline")) {
        // Two runs, no background between them (the simulator's field is the same).
        let run = if l.starts_with("pose") {
            pose += 1;
            if pose <= 50 { "a" } else { "b" }
        } else {
            "a"
        };
        kept.push(format!("{l},{run}"));
    }
    let tmp = tempfile::tempdir().unwrap();
    let path = write(tmp.path(), "robot.csv", &kept.join("\n"));
    let out = tmp.path().join("b.toml");
    let (ok, stdout, err) = magcal(&[
        "fit",
        path.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(
        stdout.contains("offsets estimated from the poses: no baseline"),
        "{stdout}"
    );
    assert!(stdout.contains("run b: background"), "{stdout}");
    let bundle = std::fs::read_to_string(&out).unwrap();
    assert!(
        bundle.contains("offsets_source = \"estimated\""),
        "{bundle}"
    );
    assert!(bundle.contains("[[run_backgrounds]]") && bundle.contains("offset_std_counts"));
    let (ok, stdout, err) = magcal(&[
        "evaluate",
        "--bundle",
        out.to_str().unwrap(),
        path.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("3 held-out test poses"), "{stdout}");
    // A paper fit cannot estimate them: refused in one line.
    let (ok, _, err) = magcal(&[
        "fit",
        path.to_str().unwrap(),
        "--method",
        "paper",
        "--out",
        tmp.path().join("p.toml").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("paper's method"), "{err}");
}

#[test]
fn missing_files_are_named() {
    let (ok, _, err) = magcal(&["fit", "/nonexistent/caps.csv", "--out", "/tmp/x.toml"]);
    assert!(!ok && err.contains("/nonexistent/caps.csv"), "{err}");
    let (ok, _, err) = magcal(&[
        "locate",
        "--bundle",
        "/nonexistent/b.toml",
        "--frames",
        "/nonexistent/f.csv",
    ]);
    assert!(!ok && err.contains("/nonexistent/b.toml"), "{err}");
    let (ok, _, err) = magcal(&[
        "fit",
        "x.csv",
        "--rig",
        "/nonexistent/rig.toml",
        "--out",
        "y",
    ]);
    assert!(!ok && !err.contains("panicked"), "{err}");
}

#[test]
fn corrupt_bundles_name_file_and_field() {
    let bundle_text = std::fs::read_to_string(&fixture().2).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let frames = fixture().1.join("captures.csv");
    let cases: Vec<(&str, String)> = vec![
        (
            "truncated.toml",
            bundle_text[..bundle_text.len() / 3].to_string(),
        ),
        ("garbage.toml", "this is = = not toml".to_string()),
        (
            "schema.toml",
            bundle_text.replacen("schema_version = 1", "schema_version = 99", 1),
        ),
        ("empty.toml", String::new()),
    ];
    for (name, text) in cases {
        let path = write(tmp.path(), name, &text);
        let (ok, _, err) = magcal(&[
            "locate",
            "--bundle",
            path.to_str().unwrap(),
            "--frames",
            frames.to_str().unwrap(),
        ]);
        assert!(!ok, "{name} accepted");
        assert!(err.contains(name), "{name}: {err}");
        assert!(!err.contains("panicked"), "{name}: {err}");
    }
}

#[test]
fn bad_method_and_arguments_are_explained() {
    let (ok, _, err) = magcal(&[
        "fit",
        fixture().1.to_str().unwrap(),
        "--method",
        "magic",
        "--out",
        "/tmp/never.toml",
    ]);
    assert!(!ok && err.contains("magic"), "{err}");
}

#[test]
fn evaluate_prints_the_held_out_table_cross_validation_and_bound() {
    let (_, session, bundle) = fixture();
    let (ok, out, err) = magcal(&[
        "evaluate",
        "--bundle",
        bundle.to_str().unwrap(),
        session.to_str().unwrap(),
        "--map-spacing-m",
        "0.06",
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("3 held-out test poses"), "{out}");
    assert!(out.contains("position after"), "{out}");
    // The held-out table comes first; the calibration poses' follows, labelled optimistic.
    let held_out = out.find("Evaluation on 3 held-out test poses");
    let poses = out.find(
        "Evaluation on 99 calibration poses (optimistic, the fit has seen them; the fixture's",
    );
    assert!(
        matches!((held_out, poses), (Some(h), Some(p)) if h < p),
        "{out}"
    );
    assert_eq!(out.matches("position after").count(), 2, "{out}");
    assert!(out.contains("cross-validation"), "{out}");
    assert!(out.contains("Cramér–Rao"), "{out}");
}

#[test]
fn locate_writes_one_row_per_non_baseline_row_in_order() {
    let (tmp, session, bundle) = fixture();
    let out = tmp.path().join("fixes.csv");
    let captures = session.join("captures.csv");
    let (ok, _, err) = magcal(&[
        "locate",
        "--bundle",
        bundle.to_str().unwrap(),
        "--frames",
        captures.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    assert!(
        lines
            .next()
            .unwrap()
            .starts_with("x_m,y_m,z_m,hx,hy,hz,residual_rms_counts,converged")
    );
    let fixes: Vec<Vec<String>> = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    let input = std::fs::read_to_string(&captures).unwrap();
    let poses: Vec<Vec<String>> = input
        .lines()
        .skip(1)
        .filter(|l| !l.starts_with("baseline"))
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    assert_eq!(fixes.len(), poses.len());
    // Every fix lands within a few millimetres of its row's nominal pose, in order.
    for (fix, pose) in fixes.iter().zip(&poses) {
        for k in 0..3 {
            let a: f64 = fix[k].parse().unwrap();
            let b: f64 = pose[1 + k].parse().unwrap();
            assert!((a - b).abs() < 0.005, "{a} vs {b}");
        }
        assert_eq!(fix[7], "true");
    }
}

#[test]
fn every_method_writes_a_bundle_and_bad_options_are_named() {
    let (tmp, session, _) = fixture();
    for (method, extra) in [("joint", vec![]), ("paper", vec!["--iterations", "20"])] {
        let out = tmp.path().join(format!("{method}.toml"));
        let mut args = vec!["fit", session.to_str().unwrap(), "--method", method];
        args.extend(extra);
        args.extend(["--out", out.to_str().unwrap()]);
        let (ok, stdout, err) = magcal(&args);
        assert!(ok, "{method}: {err}");
        assert!(
            stdout.contains(&format!("method      {method}")),
            "{stdout}"
        );
        let text = std::fs::read_to_string(&out).unwrap();
        assert!(text.contains(&format!("method = \"{method}\"")), "{text}");
    }
    let (ok, _, err) = magcal(&[
        "fit",
        session.to_str().unwrap(),
        "--loss",
        "bogus",
        "--out",
        "/tmp/never.toml",
    ]);
    assert!(
        !ok && err.contains("bogus") && err.contains("--loss"),
        "{err}"
    );
    let (ok, _, err) = magcal(&[
        "fit",
        session.to_str().unwrap(),
        "--prior-position-mm=-1",
        "--out",
        "/tmp/never.toml",
    ]);
    assert!(!ok && err.contains("--prior-position-mm"), "{err}");
}

#[cfg(feature = "gui")]
#[test]
fn gui_refuses_a_folder_that_is_not_a_session() {
    let tmp = tempfile::tempdir().unwrap();
    let (ok, _, err) = magcal(&["gui", tmp.path().to_str().unwrap()]);
    assert!(!ok);
    assert!(
        err.contains("is not a session folder") && err.contains(&*tmp.path().to_string_lossy()),
        "{err}"
    );
}

/// A build without the `gui` feature (`cargo build --no-default-features`) is the command line
/// alone: `magcal gui` and `magcal` without a subcommand say so and fail.
#[cfg(not(feature = "gui"))]
#[test]
fn without_the_gui_feature_there_is_no_workbench() {
    for args in [&["gui", "sessions/demo", "--view", "fit"][..], &[][..]] {
        let (ok, _, err) = magcal(args);
        assert!(!ok, "{args:?}");
        assert!(
            err.contains("this build of magcal has no workbench window")
                && err.contains("`gui` feature"),
            "{args:?}: {err}"
        );
    }
}

/// A row whose sensor 7 is pinned at the ADC rails is still located near its pose: `locate`
/// leaves the clipped readings out and counts the row.
#[test]
fn locate_leaves_clipped_readings_out() {
    let (tmp, _, bundle) = fixture();
    let text = captures_text();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let header: Vec<&str> = lines[0].split(',').collect();
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let clipped = [
        (column("s07_x"), "65535"),
        (column("s07_y"), "65535"),
        (column("s07_z"), "0"),
    ];
    let row = lines
        .iter()
        .position(|l| l.starts_with("pose,"))
        .expect("a pose row");
    let mut cells: Vec<String> = lines[row].split(',').map(String::from).collect();
    for (c, v) in clipped {
        cells[c] = v.to_string();
    }
    let nominal: Vec<f64> = (1..4).map(|k| cells[k].parse().unwrap()).collect();
    lines[row] = cells.join(",");
    let damaged = write(tmp.path(), "clipped.csv", &(lines.join("\n") + "\n"));
    let out = tmp.path().join("clipped-fixes.csv");
    let (ok, _, err) = magcal(&[
        "locate",
        "--bundle",
        bundle.to_str().unwrap(),
        "--frames",
        damaged.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(err.contains("1 with clipped readings left out"), "{err}");
    let fixes = std::fs::read_to_string(&out).unwrap();
    // Rows in file order without the baseline: the damaged row is the first pose row.
    let baselines_before = lines[1..row]
        .iter()
        .filter(|l| l.starts_with("baseline"))
        .count();
    let fix: Vec<f64> = fixes
        .lines()
        .nth(row - baselines_before)
        .unwrap()
        .split(',')
        .take(3)
        .map(|v| v.parse().unwrap())
        .collect();
    for k in 0..3 {
        assert!(
            (fix[k] - nominal[k]).abs() < 0.005,
            "{fix:?} vs {nominal:?}"
        );
    }
}

/// The bundle fit estimates the fixture's placement scatter from the poses and says so; the
/// prior flags are overrides, and the fit then says the prior was set, not estimated.
#[test]
fn fit_estimates_the_placement_tolerance_unless_it_is_given() {
    let (_, session, _) = fixture();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("b.toml");
    let session = session.to_str().unwrap();
    let (ok, stdout, err) = magcal(&["fit", session, "--out", out.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(
        stdout.contains("the fixture placed the magnet within")
            && stdout.contains("estimated from the poses"),
        "{stdout}"
    );
    let (ok, stdout, err) = magcal(&[
        "fit",
        session,
        "--prior-position-mm",
        "0.8",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(
        stdout.contains("within 0.80 mm and 0.50°") && stdout.contains("as set, not estimated"),
        "{stdout}"
    );
}

/// `--exact` writes the same fixes in full: each number reads back within the rounding of
/// the default output, and the positions carry more than micrometres.
#[test]
fn exact_fixes_are_the_rounded_ones_in_full() {
    let (_, session, bundle) = fixture();
    let frames = session.join("captures.csv");
    let locate = |extra: &[&str]| {
        let mut args = vec![
            "locate",
            "--bundle",
            bundle.to_str().unwrap(),
            "--frames",
            frames.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let (ok, out, err) = magcal(&args);
        assert!(ok, "{err}");
        out
    };
    let rounded = locate(&[]);
    let exact = locate(&["--exact"]);
    let numbers = |line: &str| -> Vec<f64> {
        line.split(',')
            .filter(|c| *c != "true" && *c != "false")
            .map(|c| c.parse().unwrap())
            .collect()
    };
    let (rounded, exact): (Vec<&str>, Vec<&str>) =
        (rounded.lines().collect(), exact.lines().collect());
    assert_eq!(rounded.len(), exact.len());
    assert_eq!(rounded[0], exact[0], "the same header");
    let mut finer = false;
    for (r, e) in rounded[1..].iter().zip(&exact[1..]) {
        let (r, e) = (numbers(r), numbers(e));
        assert_eq!(r.len(), e.len());
        // x..hz at 6 decimals, the residual at 4, the σ at 4 significant digits.
        for (i, (r, e)) in r.iter().zip(&e).enumerate() {
            let tolerance = match i {
                0..=5 => 5e-7,
                6 => 5e-5,
                _ => 5e-4 * e.abs(),
            };
            assert!((r - e).abs() <= tolerance, "column {i}: {r} vs {e}");
        }
        finer |= e[..3]
            .iter()
            .any(|v| (v * 1e6 - (v * 1e6).round()).abs() > 1e-3);
    }
    assert!(finer, "--exact wrote no digit beyond micrometres");
}

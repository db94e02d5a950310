//! Results and inputs: unusable results exit non-zero, sensors matched by id, bounded arguments, short messages.
//!
//! Nothing lost, nothing silently wrong: every reproduction of a reported failure as a
//! command, with the exit status and the message it must give now.

use std::path::{Path, PathBuf};
use std::process::Command;

struct Run {
    ok: bool,
    stdout: String,
    stderr: String,
}

fn magcal(args: &[&str]) -> Run {
    let out = Command::new(env!("CARGO_BIN_EXE_magcal"))
        .args(args)
        .output()
        .expect("run magcal");
    Run {
        ok: out.status.success(),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// A small simulated session (3 held-out poses) and its default bundle, shared by the tests.
fn fixture() -> &'static (tempfile::TempDir, PathBuf, PathBuf) {
    static FIXTURE: std::sync::OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> =
        std::sync::OnceLock::new();
    FIXTURE.get_or_init(|| {
        let tmp = tempfile::tempdir().expect("tempdir");
        let session = tmp.path().join("s");
        let s = session.to_str().unwrap();
        let r = magcal(&[
            "simulate",
            "--frames",
            "20",
            "--test-poses",
            "3",
            "--out",
            s,
        ]);
        assert!(r.ok, "{}", r.stderr);
        let bundle = tmp.path().join("b.toml");
        let r = magcal(&["fit", s, "--out", bundle.to_str().unwrap()]);
        assert!(r.ok, "{}", r.stderr);
        (tmp, session, bundle)
    })
}

fn captures_lines() -> Vec<String> {
    std::fs::read_to_string(fixture().1.join("captures.csv"))
        .unwrap()
        .lines()
        .map(String::from)
        .collect()
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// The captures with `edit` applied to the cells of every data row.
fn edited_captures(edit: impl Fn(usize, &mut Vec<String>)) -> String {
    let lines = captures_lines();
    let mut out = vec![lines[0].clone()];
    for (i, l) in lines.iter().enumerate().skip(1) {
        let mut cells: Vec<String> = l.split(',').map(String::from).collect();
        edit(i, &mut cells);
        out.push(cells.join(","));
    }
    out.join("\n") + "\n"
}

fn assert_fit_refused(csv: &Path, expect: &[&str]) -> String {
    let out = csv.with_extension("toml");
    let r = magcal(&["fit", csv.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!r.ok, "fit accepted {}: {}", csv.display(), r.stdout);
    assert!(!r.stderr.contains("panicked"), "{}", r.stderr);
    for e in expect {
        assert!(r.stderr.contains(e), "lacks `{e}`: {}", r.stderr);
    }
    assert!(!out.exists(), "a bundle was written from {}", csv.display());
    r.stderr
}

#[test]
fn an_absurd_pose_is_refused_naming_its_line_and_no_bundle_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let text = edited_captures(|i, c| {
        if i == 5 {
            c[1] = "1e308".into();
        }
    });
    let csv = write(tmp.path(), "big.csv", &text);
    assert_fit_refused(&csv, &["big.csv", "line 6", "x_m", "1e308", "10 m"]);
}

#[test]
fn all_counts_zero_is_refused_before_fitting() {
    let tmp = tempfile::tempdir().unwrap();
    let text = edited_captures(|_, c| {
        for cell in c.iter_mut().skip(8) {
            *cell = "0".into();
        }
    });
    let csv = write(tmp.path(), "zero.csv", &text);
    assert_fit_refused(&csv, &["zero.csv", "no usable readings", "ADC rail"]);

    // health --strict does not call that "ok": the fit-based checks could not run.
    let r = magcal(&["health", csv.to_str().unwrap(), "--strict"]);
    assert!(!r.ok, "{}", r.stdout);
    assert!(r.stderr.contains("--strict"), "{}", r.stderr);
    assert!(r.stderr.contains("no fit"), "{}", r.stderr);
}

#[test]
fn poses_at_one_position_or_too_few_distinct_poses_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let text = edited_captures(|_, c| {
        if c[0] == "pose" {
            c[1] = "0.01".into();
            c[2] = "0.1".into();
            c[3] = "0.02".into();
        }
    });
    let csv = write(tmp.path(), "onepos.csv", &text);
    assert_fit_refused(
        &csv,
        &["onepos.csv", "one position", "x 10.0, y 100.0, z 20.0 mm"],
    );

    // Every pose repeats one of the first four (two positions): 99 rows, 4 distinct poses.
    let lines = captures_lines();
    let poses: Vec<&String> = lines.iter().filter(|l| l.starts_with("pose")).collect();
    let text = edited_captures(|i, c| {
        if c[0] == "pose" {
            let source: Vec<&str> = poses[i % 4].split(',').collect();
            c[1..7]
                .iter_mut()
                .zip(&source[1..7])
                .for_each(|(a, b)| *a = b.to_string());
        }
    });
    let csv = write(tmp.path(), "three.csv", &text);
    assert_fit_refused(&csv, &["three.csv", "only 4 distinct poses"]);
}

#[test]
fn bundles_with_nothing_fitted_or_nan_are_refused_on_load() {
    let (tmp, session, bundle) = fixture();
    let text = std::fs::read_to_string(bundle).unwrap();
    let s = session.to_str().unwrap();

    let none_fitted = write(
        tmp.path(),
        "none-fitted.toml",
        &text.replace("fitted = true", "fitted = false"),
    );
    for args in [
        vec!["health", s, "--strict", "--bundle"],
        vec!["locate", "--frames", "x.csv", "--bundle"],
        vec!["evaluate", s, "--bundle"],
    ] {
        let mut args = args;
        args.push(none_fitted.to_str().unwrap());
        let r = magcal(&args);
        assert!(!r.ok, "{args:?}: {}", r.stdout);
        assert!(
            r.stderr.contains("none-fitted.toml") && r.stderr.contains("no sensor is fitted"),
            "{args:?}: {}",
            r.stderr
        );
    }

    // A NaN residual in a sensor (not in the units table).
    let at = text.find("\n[[sensors]]\n").unwrap();
    let (head, tail) = text.split_at(at);
    let start = tail.find("residual_rms_counts = ").unwrap();
    let end = start + tail[start..].find('\n').unwrap();
    let nan = format!(
        "{head}{}residual_rms_counts = nan{}",
        &tail[..start],
        &tail[end..]
    );
    let nan_path = write(tmp.path(), "nan.toml", &nan);
    let r = magcal(&[
        "health",
        s,
        "--strict",
        "--bundle",
        nan_path.to_str().unwrap(),
    ]);
    assert!(!r.ok, "{}", r.stdout);
    assert!(
        r.stderr.contains("nan.toml") && r.stderr.contains("sensors[0].residual_rms_counts"),
        "{}",
        r.stderr
    );
}

#[test]
fn evaluate_says_no_pose_located_and_fails_when_nothing_was() {
    let (tmp, _, bundle) = fixture();
    // The baseline is fine; every pose reads 0 counts (all clipped): nothing can be located.
    let text = edited_captures(|_, c| {
        if c[0] != "baseline" {
            for cell in c.iter_mut().skip(8) {
                *cell = "0".into();
            }
        }
    });
    let csv = write(tmp.path(), "dead.csv", &text);
    let r = magcal(&[
        "evaluate",
        "--bundle",
        bundle.to_str().unwrap(),
        csv.to_str().unwrap(),
        "--no-cross-validation",
        "--no-cramer-rao",
    ]);
    assert!(!r.ok, "{}", r.stdout);
    assert!(!r.stdout.contains("0.000"), "{}", r.stdout);
    assert!(r.stderr.contains("no pose located"), "{}", r.stderr);
}

/// The built-in rig with its `[[sensors]]` blocks in reverse order (ids 32 … 1), each sensor
/// keeping its own id and geometry.
fn reversed_rig(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/assets/rigs/wearable32.toml"
    ))
    .unwrap();
    let mut parts = text.split("[[sensors]]");
    let head = parts.next().unwrap().to_string();
    let blocks: Vec<&str> = parts.collect();
    let mut out = head;
    for b in blocks.iter().rev() {
        out.push_str("[[sensors]]");
        out.push_str(b.trim_end());
        out.push_str("\n\n");
    }
    write(dir, "reversed.toml", &out)
}

fn positions_line(stdout: &str) -> String {
    stdout
        .lines()
        .find(|l| l.starts_with("positions"))
        .unwrap_or_else(|| panic!("{stdout}"))
        .to_string()
}

#[test]
fn a_rig_listing_its_sensors_in_another_order_fits_the_same() {
    let (tmp, session, _) = fixture();
    let csv = session.join("captures.csv");
    let c = csv.to_str().unwrap();
    let rig = reversed_rig(tmp.path());
    let plain = tmp.path().join("plain.toml");
    let reversed = tmp.path().join("reversed-bundle.toml");
    let a = magcal(&[
        "fit",
        c,
        "--method",
        "joint",
        "--out",
        plain.to_str().unwrap(),
    ]);
    assert!(a.ok, "{}", a.stderr);
    let b = magcal(&[
        "fit",
        c,
        "--method",
        "joint",
        "--rig",
        rig.to_str().unwrap(),
        "--out",
        reversed.to_str().unwrap(),
    ]);
    assert!(b.ok, "{}", b.stderr);
    // Columns are looked up by id: the same sensors move the same few millimetres (before,
    // s01's counts went to sensor 32 and "moved" it 288 mm).
    assert_eq!(positions_line(&a.stdout), positions_line(&b.stdout));
    let text = std::fs::read_to_string(&reversed).unwrap();
    let first_id = text
        .lines()
        .find(|l| l.starts_with("id = "))
        .unwrap()
        .to_string();
    assert_eq!(first_id, "id = 32", "the bundle keeps the rig's order");

    // A rig with a sensor id the captures have no columns for is refused, naming it.
    let rig_text = std::fs::read_to_string(&rig).unwrap();
    let rig99 = write(
        tmp.path(),
        "rig99.toml",
        &rig_text.replacen("id = 32\n", "id = 99\n", 1),
    );
    let r = magcal(&[
        "fit",
        c,
        "--rig",
        rig99.to_str().unwrap(),
        "--out",
        "/tmp/never.toml",
    ]);
    assert!(!r.ok);
    assert!(
        r.stderr.contains("sensor id 99 has no columns") && r.stderr.contains("32"),
        "{}",
        r.stderr
    );
}

#[test]
fn locate_refuses_a_bundle_whose_ids_do_not_match() {
    let (tmp, session, bundle) = fixture();
    let text = std::fs::read_to_string(bundle).unwrap();
    let frames = session.join("captures.csv");
    let f = frames.to_str().unwrap();

    // Ids reversed (the sensors' numbers no longer match their place).
    let mut next = 33;
    let reversed: String = text
        .lines()
        .map(|l| {
            if l.starts_with("id = ") {
                next -= 1;
                format!("id = {next}\n")
            } else {
                format!("{l}\n")
            }
        })
        .collect();
    let path = write(tmp.path(), "reversed-ids.toml", &reversed);
    let r = magcal(&["locate", "--bundle", path.to_str().unwrap(), "--frames", f]);
    assert!(!r.ok, "{}", r.stdout);
    assert!(
        r.stderr.contains("reversed-ids.toml")
            && r.stderr.contains("another order")
            && r.stderr.contains("id 32 in the bundle but 1 in the rig"),
        "{}",
        r.stderr
    );

    // Id 99 instead of 32: against the built-in rig the bundle names …
    let id99 = text.replace("id = 32\n", "id = 99\n");
    let path = write(tmp.path(), "id99.toml", &id99);
    let r = magcal(&["locate", "--bundle", path.to_str().unwrap(), "--frames", f]);
    assert!(!r.ok, "{}", r.stdout);
    assert!(
        r.stderr
            .contains("sensor id 99 is in the bundle but not in the rig")
            && r.stderr
                .contains("sensor id 32 is in the rig but not in the bundle"),
        "{}",
        r.stderr
    );
    // With --rig the bundle is checked against that rig (here: another order) …
    let rig = reversed_rig(tmp.path());
    let b = bundle.to_str().unwrap();
    let r = magcal(&[
        "locate",
        "--bundle",
        b,
        "--rig",
        rig.to_str().unwrap(),
        "--frames",
        f,
    ]);
    assert!(!r.ok, "{}", r.stdout);
    assert!(
        r.stderr.contains("id 1 in the bundle but 32 in the rig"),
        "{}",
        r.stderr
    );
    let r = magcal(&["locate", "--bundle", b, "--rig", "default", "--frames", f]);
    assert!(r.ok, "{}", r.stderr);
    // … and against the frames when the bundle's rig is not known.
    let other = id99.replace("rig = \"wearable-32\"", "rig = \"other\"");
    let path = write(tmp.path(), "id99-other.toml", &other);
    let r = magcal(&["locate", "--bundle", path.to_str().unwrap(), "--frames", f]);
    assert!(!r.ok, "{}", r.stdout);
    assert!(
        r.stderr.contains("captures.csv") && r.stderr.contains("sensor id 99 has no columns"),
        "{}",
        r.stderr
    );
}

#[test]
fn a_session_of_a_1000_sensor_rig_can_be_reopened() {
    let tmp = tempfile::tempdir().unwrap();
    // 1000 sensors on ten rings around the built-in rig's volume.
    let mut rig = String::from(
        "name = \"ring-1000\"\n\n[magnet]\nmoment_am2 = 0.297\n\n[adc]\nbits = 16\nvref_v = 3.3\n\
         zero_v = 1.8\ngain = 51.0\nbridge_v = 6.0\nsensitivity_mv_per_v_per_gauss = 1.0\n\n",
    );
    for i in 0..1000 {
        let phi = (i % 100) as f64 / 100.0 * std::f64::consts::TAU;
        let y = 0.03 + 0.03 * (i / 100) as f64;
        let (c, s) = (phi.cos(), phi.sin());
        rig.push_str(&format!(
            "[[sensors]]\nid = {}\nposition_m = [{}, {y}, {}]\naxes = [[{}, 0.0, {}], [0.0, 1.0, 0.0], [{}, 0.0, {}]]\n\n",
            i + 1,
            0.22 * c,
            0.17 * s,
            -s,
            c,
            -c,
            -s
        ));
    }
    let rig = write(tmp.path(), "ring.toml", &rig);
    let session = tmp.path().join("s");
    let r = magcal(&[
        "simulate",
        "--rig",
        rig.to_str().unwrap(),
        "--frames",
        "2",
        "--test-poses",
        "0",
        "--out",
        session.to_str().unwrap(),
    ]);
    assert!(r.ok, "{}", r.stderr);
    let header = captures_header(&session);
    assert!(
        header.ends_with("s1000_z_std"),
        "{}",
        &header[header.len() - 40..]
    );
    // The session reopens (it failed with "unknown column `s1000_x`") and fits.
    let bundle = tmp.path().join("ring-bundle.toml");
    let r = magcal(&[
        "fit",
        session.to_str().unwrap(),
        "--method",
        "paper",
        "--iterations",
        "1",
        "--out",
        bundle.to_str().unwrap(),
    ]);
    assert!(!r.stderr.contains("unknown column"), "{}", r.stderr);
    assert!(r.ok, "{}", r.stderr);
    assert!(
        r.stdout.contains("1000 sensors fitted of 1000"),
        "{}",
        r.stdout
    );
    let text = std::fs::read_to_string(&bundle).unwrap();
    assert!(text.contains("id = 1000\n"));
}

fn captures_header(session: &Path) -> String {
    let text = std::fs::read_to_string(session.join("captures.csv")).unwrap();
    text.lines().next().unwrap().to_string()
}

#[test]
fn numeric_arguments_are_bounded_at_parse_time() {
    let (_, session, bundle) = fixture();
    let s = session.to_str().unwrap();
    let b = bundle.to_str().unwrap();
    let cases: Vec<(Vec<&str>, &[&str])> = vec![
        (
            vec!["fit", s, "--method", "paper", "--iterations", "1000000000"],
            &["--iterations", "1..=100000"],
        ),
        (
            vec!["fit", s, "--iterations", "0"],
            &["--iterations", "1..=100000"],
        ),
        (
            vec!["fit", s, "--prior-angle-deg", "1000"],
            &["--prior-angle-deg", "90"],
        ),
        (
            vec!["fit", s, "--prior-position-mm", "NaN"],
            &["--prior-position-mm", "100"],
        ),
        (
            vec!["fit", s, "--method", "magic"],
            &["magic", "bundle", "joint", "paper"],
        ),
        (
            vec!["fit", s, "--loss", "bogus"],
            &["bogus", "huber", "cauchy", "squared"],
        ),
        (
            vec!["evaluate", s, "--bundle", b, "--map-spacing-m", "0.0001"],
            &["--map-spacing-m", "0.01", "0.1"],
        ),
    ];
    for (mut args, expect) in cases {
        if args[0] == "fit" {
            args.extend(["--out", "/tmp/never-written.toml"]);
        }
        let started = std::time::Instant::now();
        let r = magcal(&args);
        assert!(!r.ok, "{args:?} accepted");
        assert!(started.elapsed().as_secs() < 10, "{args:?} ran");
        for e in expect {
            assert!(r.stderr.contains(e), "{args:?}: lacks `{e}`: {}", r.stderr);
        }
    }
}

#[test]
fn toml_errors_quote_little_and_say_where() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, session, _) = fixture();
    let csv = session.join("captures.csv");
    // One 2 MB line: the message quotes at most ~200 characters of it.
    let mut long = String::from("name = \"x\"\nsensors = [");
    long.push_str(&"1, ".repeat(700_000));
    long.push_str("oops]\n");
    let rig = write(tmp.path(), "long.toml", &long);
    let r = magcal(&[
        "fit",
        csv.to_str().unwrap(),
        "--rig",
        rig.to_str().unwrap(),
        "--out",
        "/tmp/never.toml",
    ]);
    assert!(!r.ok);
    assert!(r.stderr.len() < 600, "{} bytes of stderr", r.stderr.len());
    assert!(
        r.stderr.contains("long.toml") && r.stderr.contains("line 2"),
        "{}",
        r.stderr
    );

    // A missing field is just that, without "line 1, column 1".
    let rig = write(tmp.path(), "short.toml", "name = \"x\"\n");
    let r = magcal(&[
        "fit",
        csv.to_str().unwrap(),
        "--rig",
        rig.to_str().unwrap(),
        "--out",
        "/tmp/never.toml",
    ]);
    assert!(!r.ok);
    assert!(r.stderr.contains("missing field `magnet`"), "{}", r.stderr);
    assert!(!r.stderr.contains("line 1, column 1"), "{}", r.stderr);
}

#[test]
fn csv_errors_quote_little_and_number_lines_as_the_file_does() {
    let tmp = tempfile::tempdir().unwrap();
    let mut lines = captures_lines();
    // A blank line after the header shifts every row by one; the message counts it.
    lines.insert(1, String::new());
    let mut cells: Vec<String> = lines[4].split(',').map(String::from).collect();
    cells[12] = "x".repeat(1_000_000);
    lines[4] = cells.join(",");
    let csv = write(tmp.path(), "long.csv", &lines.join("\n"));
    let r = magcal(&["fit", csv.to_str().unwrap(), "--out", "/tmp/never.toml"]);
    assert!(!r.ok);
    assert!(r.stderr.len() < 600, "{} bytes of stderr", r.stderr.len());
    assert!(
        r.stderr.contains("long.csv: line 5"),
        "{}",
        &r.stderr[..300.min(r.stderr.len())]
    );
}

#[test]
fn locate_goes_on_past_an_unusable_row_naming_its_file_line() {
    let (tmp, _, bundle) = fixture();
    let mut lines = captures_lines();
    lines.insert(3, String::new());
    // File line 6 has a cell that is not a number.
    let mut cells: Vec<String> = lines[5].split(',').map(String::from).collect();
    cells[9] = "oops".into();
    lines[5] = cells.join(",");
    let csv = write(tmp.path(), "one-bad.csv", &(lines.join("\n") + "\n"));
    let out = tmp.path().join("fixes-one-bad.csv");
    let r = magcal(&[
        "locate",
        "--bundle",
        bundle.to_str().unwrap(),
        "--frames",
        csv.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(r.ok, "{}", r.stderr);
    assert!(
        r.stderr.contains("one-bad.csv: line 6") && r.stderr.contains("oops"),
        "{}",
        r.stderr
    );
    let fixes = std::fs::read_to_string(&out).unwrap();
    let rows: Vec<&str> = fixes.lines().skip(1).collect();
    let poses = lines
        .iter()
        .skip(1)
        .filter(|l| !l.is_empty() && !l.starts_with("baseline"))
        .count();
    assert_eq!(rows.len(), poses);
    // Line 6 is the third row to locate (lines 3 and 5 are poses, line 4 is blank).
    assert_eq!(rows[2], ",,,,,,,false,,,,");
    assert!(
        rows.iter()
            .enumerate()
            .all(|(i, r)| i == 2 || r.contains(",true,"))
    );
}

/// The working volume (SPEC §7.1) of the fixture's bundle with every sensor moved to z = 0
/// (a flat array in the x–y plane): the working volume derived from it has no width in z and no grid node.
/// `evaluate` refuses it, and says why once (the cause was in the message and in the chain).
#[test]
fn the_working_volume_error_is_said_once() {
    let (tmp, session, bundle) = fixture();
    let mut left = 0;
    let flat: Vec<String> = std::fs::read_to_string(bundle)
        .unwrap()
        .lines()
        .map(|line| {
            if line == "position_m = [" {
                left = 3;
                return line.to_string();
            }
            if left > 0 {
                left -= 1;
                if left == 0 {
                    return "    0.0,".to_string();
                }
            }
            line.to_string()
        })
        .collect();
    // Its recorded volume would still have nodes: make it a sliver around sensor 1, which no
    // node 2 cm from every sensor fits in.
    let mut in_volume = false;
    let mut flat: Vec<String> = flat
        .into_iter()
        .filter(|line| {
            if line.starts_with('[') {
                in_volume = line == "[volume]";
            }
            !in_volume
        })
        .collect();
    flat.push("[volume]\nshape = \"box\"\ncentre_m = [0.203253497152, 0.04, 0.0]\nsize_m = [0.01, 0.01, 0.01]".into());
    let flat = write(tmp.path(), "flat.toml", &(flat.join("\n") + "\n"));
    let r = magcal(&[
        "evaluate",
        "--bundle",
        flat.to_str().unwrap(),
        session.to_str().unwrap(),
        "--no-cross-validation",
        "--no-cramer-rao",
    ]);
    assert!(!r.ok, "{}", r.stdout);
    assert_eq!(
        r.stderr.matches("has no grid node").count(),
        1,
        "{}",
        r.stderr
    );
}

/// SPEC §3.1: `fit --estimate-moment` on clean data fits as well as the fixed moment
/// (nothing down-weighted), says the moment it estimated, and the bundle's `[units]` says it
/// was estimated.
#[test]
fn fit_estimate_moment_says_the_moment_and_down_weights_nothing() {
    let (tmp, session, _) = fixture();
    let out = tmp.path().join("moment.toml");
    // The CSV, not the session: the fit is not kept in the session the other tests share.
    let csv = session.join("captures.csv");
    let r = magcal(&[
        "fit",
        csv.to_str().unwrap(),
        "--estimate-moment",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(r.ok, "{}", r.stderr);
    assert!(!r.stdout.contains("down-weighted"), "{}", r.stdout);
    assert!(
        r.stdout.contains("the magnet's moment was estimated at")
            && r.stdout.contains("% of the rig's nominal 0.297 A·m²"),
        "{}",
        r.stdout
    );
    let text = std::fs::read_to_string(&out).unwrap();
    assert!(text.contains("moment_source = \"calibrated\""), "{text}");
    assert!(
        text.contains("(estimated by the fit, see moment_source)"),
        "{text}"
    );
    assert!(!text.contains("held fixed"), "{text}");
}

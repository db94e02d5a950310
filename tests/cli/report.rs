//! `magcal report`: one self-contained HTML file with every section, inline SVG figures and the
//! workbench's units; the operator's text escaped; a clean error without a fit; outputs over
//! the session's files refused; the session left byte-identical.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::support::{SMALL, magcal, simulate};

fn fit(session: &Path, bundle: &Path) {
    let (ok, _, err) = magcal(&[
        "fit",
        session.to_str().unwrap(),
        "--method",
        "joint",
        "--out",
        bundle.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
}

/// Every file under `dir` (relative path → contents).
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(root, &path, out);
            } else {
                let rel = path.strip_prefix(root).unwrap().to_path_buf();
                out.insert(rel, std::fs::read(&path).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

struct Fixture {
    _tmp: tempfile::TempDir,
    session: PathBuf,
    bundle: PathBuf,
    report: String,
    before: BTreeMap<PathBuf, Vec<u8>>,
    after: BTreeMap<PathBuf, Vec<u8>>,
    stdout: String,
}

/// A small simulated session fitted with `joint`, and its report (active fit, with
/// cross-validation), with snapshots of the session folder before and after the report.
fn fixture() -> &'static Fixture {
    static FIXTURE: std::sync::OnceLock<Fixture> = std::sync::OnceLock::new();
    FIXTURE.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let session = tmp.path().join("S");
        let bundle = tmp.path().join("B.toml");
        simulate(&session, SMALL);
        fit(&session, &bundle);
        let before = snapshot(&session);
        let out = tmp.path().join("R.html");
        let (ok, stdout, err) = magcal(&[
            "report",
            session.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        let after = snapshot(&session);
        let report = std::fs::read_to_string(&out).unwrap();
        Fixture {
            _tmp: tmp,
            session,
            bundle,
            report,
            before,
            after,
            stdout,
        }
    })
}

#[test]
fn the_report_is_one_file_with_every_section_and_inline_figures() {
    let fx = fixture();
    let html = &fx.report;
    assert!(fx.stdout.contains("R.html"), "{}", fx.stdout);
    assert!(html.starts_with("<!DOCTYPE html>"));
    assert!(html.trim_end().ends_with("</html>"));
    // The rig section names the magnet model the bundle was fitted with (SPEC §3.1).
    assert!(
        html.contains("<th>Magnet model</th><td>point dipole"),
        "no magnet model"
    );
    for heading in [
        "Session",
        "Rig",
        "Fit method and settings",
        "Left out or down-weighted",
        "Localization before and after calibration",
        "Error maps per height",
        "Cross-validation (leave one height out)",
        "Cramér–Rao map",
        "Per-sensor results",
        "Convergence",
    ] {
        assert!(
            html.contains(&format!("<h2>{heading}</h2>")),
            "no section `{heading}`"
        );
    }
    // Error maps: 3 calibration heights + the held-out poses, before and after; the
    // Cramér–Rao map has one figure per layer of the grid.
    let figures = html
        .matches("<svg xmlns=\"http://www.w3.org/2000/svg\"")
        .count();
    assert!(figures >= 8 + 3, "{figures} figures");
    assert_eq!(html.matches("<svg").count(), html.matches("</svg>").count());
    assert!(html.contains("held-out test poses — after"));
    assert!(html.contains("y = 180 mm — before"));
    assert!(html.contains("Cramér–Rao σ3-D at y ="));
    assert!(html.contains("<g class=\"legend\">"));
    // Self-contained: nothing loaded, no script; links only within the page.
    assert!(!html.contains("src="), "external source in the report");
    assert!(!html.contains("<script"), "script in the report");
    assert!(!html.contains("url("), "external style resource");
    for part in html.split("href=\"").skip(1) {
        assert!(
            part.starts_with('#'),
            "link out of the page: {}",
            &part[..40]
        );
    }
    assert!(!html.contains("NaN"), "NaN written into the report");
    // Printing: sections start on a new page, figures are kept whole.
    assert!(html.contains("@media print") && html.contains("break-before: page"));
    assert!(html.contains("break-inside: avoid"));
}

#[test]
fn the_report_uses_the_workbench_units_and_the_evaluate_numbers() {
    let fx = fixture();
    let html = &fx.report;
    for unit in [
        "counts/µT",
        "shift x mm",
        "residual counts rms",
        "position (mm)",
        "direction (°)",
        "3-D error, mm",
    ] {
        assert!(html.contains(unit), "no `{unit}`");
    }
    // The session and the fit.
    assert!(html.contains("<td>magcal simulate</td>"));
    assert!(html.contains("<b>joint</b>"));
    assert!(html.contains("fit 1 of the session, active"));
    assert!(html.contains("made on the session's current captures and exclusions"));
    // Held-out first, calibration poses labelled optimistic.
    let held_out = html.find("Held-out test captures<span class=\"badge honest\">");
    let poses = html.find("Calibration poses<span class=\"badge optimistic\">optimistic");
    assert!(
        matches!((held_out, poses), (Some(h), Some(p)) if h < p),
        "set order"
    );
    // The same numbers as `magcal evaluate`: its held-out table's "after" position row.
    let (ok, text, err) = magcal(&[
        "evaluate",
        "--bundle",
        fx.bundle.to_str().unwrap(),
        fx.session.to_str().unwrap(),
        "--no-cross-validation",
        "--no-cramer-rao",
    ]);
    assert!(ok, "{err}");
    let row = text
        .lines()
        .find(|l| l.starts_with("position after"))
        .expect("an after row");
    let numbers: Vec<&str> = row.split_whitespace().skip(3).collect();
    assert_eq!(numbers.len(), 5, "{row}");
    let cells: String = numbers.iter().map(|n| format!("<td>{n}</td>")).collect();
    assert!(html.contains(&cells), "{row} not in the report");
    // Every sensor has its row, with its shift and k.
    let table = &html[html.find("<h2>Per-sensor results</h2>").unwrap()..];
    assert_eq!(
        table[..table.find("</table>").unwrap()]
            .matches("<td>yes</td>")
            .count(),
        32
    );
    // Cross-validation ran: three folds and the total.
    assert!(html.contains("<td class=\"l\">y = 100 mm</td><td>33</td><td>66</td>"));
    assert!(html.contains("<td class=\"l\">all heights</td><td>99</td>"));
}

#[test]
fn the_report_leaves_the_session_byte_identical() {
    let fx = fixture();
    assert!(fx.before.keys().any(|p| p.starts_with("fits")));
    assert_eq!(
        fx.before.keys().collect::<Vec<_>>(),
        fx.after.keys().collect::<Vec<_>>()
    );
    for (path, bytes) in &fx.before {
        assert!(
            fx.after.get(path) == Some(bytes),
            "{} changed",
            path.display()
        );
    }
}

#[test]
fn the_operators_text_is_escaped() {
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("S");
    simulate(&session, SMALL);
    let toml_path = session.join("session.toml");
    let text = std::fs::read_to_string(&toml_path).unwrap();
    let notes_line = text.lines().find(|l| l.starts_with("notes")).unwrap();
    let text = text.replace(
        notes_line,
        r#"notes = "<script>alert('x')</script> & <b>bold</b>""#,
    );
    let text = text.replace(
        "operator = \"magcal simulate\"",
        "operator = \"A <img src=x onerror=alert(1)>\"",
    );
    std::fs::write(&toml_path, text).unwrap();
    let bundle = tmp.path().join("B.toml");
    fit(&session, &bundle);
    let out = tmp.path().join("R.html");
    let html = super::support::quick_report(&session, Some(&bundle), &out);
    assert!(!html.contains("<script"), "script not escaped");
    assert!(!html.contains("<img"), "tag not escaped");
    assert!(!html.contains("<b>bold</b>"));
    assert!(html.contains("&lt;script&gt;alert('x')&lt;/script&gt; &amp; &lt;b&gt;bold&lt;/b&gt;"));
    assert!(html.contains("A &lt;img src=x onerror=alert(1)&gt;"));
    // What was not computed says so.
    assert!(html.contains("Skipped: not run for this report (--no-cross-validation)."));
    assert!(html.contains("Skipped: not computed for this report."));
}

#[test]
fn a_session_without_a_fit_is_a_clean_error() {
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("S");
    simulate(&session, SMALL);
    let out = tmp.path().join("R.html");
    let (ok, _, err) = magcal(&[
        "report",
        session.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.contains("the session has no fit yet"), "{err}");
    assert!(err.contains("magcal fit"), "{err}");
    assert!(!out.exists());

    // Not a session at all.
    let (ok, _, err) = magcal(&[
        "report",
        tmp.path().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(err.contains("not a session folder"), "{err}");
}

#[test]
fn outputs_over_the_inputs_are_refused() {
    let fx = fixture();
    let captures = fx.session.join("captures.csv");
    let active = fx.session.join("fits").join("fit-001-joint.toml");
    for (out, bundle) in [
        (captures.clone(), None),
        (fx.session.join("session.toml"), None),
        (active.clone(), None),
        (fx.bundle.clone(), Some(fx.bundle.clone())),
    ] {
        let before = std::fs::read(&out).unwrap();
        let mut args = vec![
            "report".to_string(),
            fx.session.display().to_string(),
            "--out".into(),
            out.display().to_string(),
            "--no-cross-validation".into(),
        ];
        if let Some(b) = &bundle {
            args.extend(["--bundle".into(), b.display().to_string()]);
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let (ok, _, err) = magcal(&args);
        assert!(!ok, "{} accepted", out.display());
        assert!(
            err.contains("refusing to write an output over one of the inputs"),
            "{err}"
        );
        assert_eq!(std::fs::read(&out).unwrap(), before);
    }
}

#[test]
fn convergence_is_drawn_from_a_refit_when_asked() {
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("S");
    simulate(&session, SMALL);
    let bundle = tmp.path().join("P.toml");
    let (ok, _, err) = magcal(&[
        "fit",
        session.to_str().unwrap(),
        "--method",
        "paper",
        "--iterations",
        "200",
        "--out",
        bundle.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let report = |extra: &[&str]| {
        let out = tmp.path().join("R.html");
        let mut args = vec![
            "report",
            session.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--no-cross-validation",
            "--no-cramer-rao",
        ];
        args.extend_from_slice(extra);
        let (ok, _, err) = magcal(&args);
        assert!(ok, "{err}");
        let html = std::fs::read_to_string(&out).unwrap();
        html[html.find("<h2>Convergence</h2>").unwrap()..].to_string()
    };
    let without = report(&[]);
    assert!(without.contains("No iteration history"), "{without}");
    assert!(!without.contains("<svg"));
    let with = report(&["--convergence"]);
    assert!(with.contains("a refit of the session's fit input with the bundle's method (paper, default settings); the input is the bundle's"), "{with}");
    assert_eq!(with.matches("<svg").count(), 3);
    for title in [
        "Total cost",
        "Mean sensitivity k per sensor",
        "Position shift from nominal per sensor",
    ] {
        assert!(with.contains(&format!("<title>{title}</title>")), "{title}");
    }
    assert!(with.contains("counts/µT") && with.contains("log₁₀ counts²"));
    // Iteration 0 (the nominal start) and the 200 iterations.
    assert!(with.contains("201 iterations recorded"), "{with}");
    assert!(!with.contains("NaN"));
}

#[test]
fn a_torn_session_is_reported_and_left_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("S");
    simulate(&session, SMALL);
    fit(&session, &tmp.path().join("B.toml"));
    let captures = session.join("captures.csv");
    let mut text = std::fs::read(&captures).unwrap();
    text.extend_from_slice(b"pose,0.1,0.2");
    std::fs::write(&captures, &text).unwrap();
    let before = snapshot(&session);
    let out = tmp.path().join("R.html");
    let (ok, _, err) = magcal(&[
        "report",
        session.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    // Opening never writes: the torn line is left out, named on stderr and in the report.
    assert!(ok, "{err}");
    assert!(
        err.contains("captures.csv") && err.contains("incomplete last line"),
        "{err}"
    );
    assert_eq!(snapshot(&session), before);
    let html = std::fs::read_to_string(&out).unwrap();
    assert!(
        html.contains("incomplete last line"),
        "the report lists the warning"
    );
}

#[test]
fn what_the_fit_left_out_is_listed_with_its_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("S");
    simulate(&session, SMALL);
    std::fs::write(
        session.join("exclusions.toml"),
        "[[items]]\nreason = \"cracked <solder> joint\"\n\n[items.target]\ntype = \"sensor\"\nid = 7\n",
    )
    .unwrap();
    fit(&session, &tmp.path().join("B.toml"));
    let out = tmp.path().join("R.html");
    let (ok, _, err) = magcal(&[
        "report",
        session.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-cross-validation",
        "--no-cramer-rao",
    ]);
    assert!(ok, "{err}");
    let html = std::fs::read_to_string(&out).unwrap();
    let left_out = &html[html.find("<h2>Left out or down-weighted</h2>").unwrap()..];
    let left_out = &left_out[..left_out.find("</section>").unwrap()];
    assert!(left_out.contains("<h3>Excluded (1)</h3>"), "{left_out}");
    assert!(
        left_out.contains(
            "<td class=\"l\">sensor 7</td><td class=\"l\">cracked &lt;solder&gt; joint</td>"
        ),
        "{left_out}"
    );
    assert!(left_out.contains("(3 channels) are also left out of localization"));
    // Sensor 7 is not fitted: it keeps its nominal values, no residual.
    assert!(html.contains(
        "<tr><td>7</td><td class=\"no\">no</td><td>0.00</td><td>0.00</td><td>0.00</td><td>0.00</td>"
    ));
    assert!(html.contains("<td>31 of 32</td>"));
}

/// The report on a freehand fit says what that fit has (its frame, the poses it used, their
/// spread, the anchors, the sensors' uncertainty), not the platform protocol's items (a pose
/// prior, the protocol's heights, leave-one-height-out).
#[test]
fn a_report_on_a_freehand_fit_describes_the_freehand_fit_not_the_platforms() {
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("hand");
    simulate(
        &session,
        &[
            "--freehand",
            "15",
            "--seed",
            "4",
            "--anchors",
            "3",
            "--test-poses",
            "3",
        ],
    );
    let (ok, summary, err) = magcal(&[
        "fit",
        session.to_str().unwrap(),
        "--out",
        tmp.path().join("hand.toml").to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let uncertainty = summary
        .lines()
        .find_map(|l| l.strip_prefix("uncertainty "))
        .unwrap_or_else(|| panic!("{summary}"))
        .to_string();
    let before = snapshot(&session);
    let out = tmp.path().join("report.html");
    // With the cross-validation asked for: a freehand fit has no heights to leave out.
    let (ok, _, err) = magcal(&[
        "report",
        session.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-cramer-rao",
    ]);
    assert!(ok, "{err}");
    let html = std::fs::read_to_string(&out).unwrap();
    for text in [
        "Fit method and frame",
        "<b>freehand</b>",
        "<th>Frame</th><td>3 anchor poses (held in the fit at the platform",
        "freehand frames located with the nominal model and used, 3 anchor poses placed on the platform",
        "<th>Spread</th>",
        "x, y, z, 1 σ of the poses",
        uncertainty.as_str(),
        "freehand frames, 3 anchor poses, 3 held-out test captures",
        "not run for a freehand fit",
    ] {
        assert!(html.contains(text), "{text:?} missing");
    }
    for platform in [
        "Pose prior",
        "Protocol heights",
        "Robust loss",
        "leave one height out",
        "calibration poses,",
        "not recorded in the bundle",
        "Error maps per height",
    ] {
        assert!(
            !html.contains(platform),
            "{platform:?} in a freehand report"
        );
    }
    // A freehand bundle made before its poses were kept: said so, still no platform items.
    let mut old =
        magcal_core::bundle::CalibrationBundle::load(&tmp.path().join("hand.toml")).unwrap();
    old.freehand = None;
    let old_path = tmp.path().join("old.toml");
    old.save(&old_path).unwrap();
    let html = super::support::quick_report(&session, Some(&old_path), &out);
    assert!(
        html.contains("<th>Frame</th><td>3 anchor poses</td>"),
        "frame not named"
    );
    assert!(html.contains("not recorded in this bundle (made before freehand bundles kept them)"));
    assert!(!html.contains("Pose prior"));
    // A report reads, never writes.
    assert_eq!(snapshot(&session), before);
}

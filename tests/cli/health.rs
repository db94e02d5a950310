//! `magcal health` end to end: a simulated session written by `magcal simulate`, checked with
//! `--json` (the schema `check_schema` below spells out) and as a table, from the session folder and from its CSV.

use std::path::Path;
use std::process::Command;

use serde_json::Value;

use super::support::simulate;

fn magcal(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_magcal"))
        .args(args)
        .output()
        .expect("the magcal binary runs")
}

/// A small session for `magcal health`: 20 frames a capture, no held-out test pose.
const FEW: &[&str] = &["--frames", "20", "--test-poses", "0"];

fn health_json(args: &[&str]) -> Value {
    let o = magcal(args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8(o.stdout).unwrap();
    // Exactly one JSON document on stdout.
    serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}: {stdout}"))
}

const STATUSES: [&str; 3] = ["ok", "warn", "fail"];
const KINDS: [&str; 11] = [
    "dead",
    "stuck",
    "noisy",
    "saturated",
    "offset",
    "gain",
    "axes",
    "residual",
    "moved",
    "drift",
    // A sensor the fit does not calibrate (excluded or not fitted).
    "uncalibrated",
];

/// Checks the document against `magcal health --json`'s schema and returns (sensor id, kind,
/// axis, severity) of every finding.
fn check_schema(doc: &Value, poses: usize) -> Vec<(u64, String, Option<String>, String)> {
    let sensors = doc["sensors"].as_array().expect("sensors array");
    assert_eq!(sensors.len(), 32);
    let mut found = Vec::new();
    for (i, s) in sensors.iter().enumerate() {
        let id = s["id"].as_u64().expect("numeric id");
        assert_eq!(id, i as u64 + 1);
        let status = s["status"].as_str().unwrap();
        assert!(STATUSES.contains(&status), "{status}");
        let mut worst = "ok";
        for f in s["findings"].as_array().expect("findings array") {
            let kind = f["kind"].as_str().unwrap();
            assert!(KINDS.contains(&kind), "{kind}");
            let axis = match &f["axis"] {
                Value::Null => None,
                Value::String(a) => {
                    assert!(["x", "y", "z"].contains(&a.as_str()), "{a}");
                    Some(a.clone())
                }
                other => panic!("axis {other}"),
            };
            let severity = f["severity"].as_str().unwrap();
            assert!(STATUSES.contains(&severity));
            assert!(f["value"].is_number() || f["value"].is_null());
            assert!(!f["message"].as_str().unwrap().is_empty());
            if STATUSES.iter().position(|s| *s == severity)
                > STATUSES.iter().position(|s| *s == worst)
            {
                worst = severity;
            }
            found.push((id, kind.to_string(), axis, severity.to_string()));
        }
        assert_eq!(status, worst, "sensor {id}: status is the worst finding");
    }
    let list = doc["poses"].as_array().expect("poses array");
    assert_eq!(list.len(), poses);
    for (i, p) in list.iter().enumerate() {
        assert_eq!(p["index"].as_u64(), Some(i as u64));
        assert!(STATUSES.contains(&p["status"].as_str().unwrap()));
        assert_eq!(p["kind"], "outlier");
        assert!(p["value"].is_number(), "pose {i} was checked");
        assert!(p["message"].is_string());
    }
    found
}

#[test]
fn json_report_follows_the_schema_and_finds_the_standard_faults() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("faulty");
    simulate(&dir, &[FEW, &["--faults"]].concat());
    let doc = health_json(&["health", dir.to_str().unwrap(), "--json"]);
    // 99 calibration poses; the two baselines are not counted.
    let found = check_schema(&doc, 99);
    let has = |id: u64, kind: &str, axis: Option<&str>| {
        found
            .iter()
            .any(|f| f.0 == id && f.1 == kind && f.2.as_deref() == axis && f.3 == "fail")
    };
    assert!(has(5, "dead", Some("y")));
    assert!(has(12, "noisy", None));
    assert!(
        found
            .iter()
            .any(|f| f.0 == 20 && f.1 == "saturated" && f.3 == "fail")
    );
    let failing: Vec<u64> = doc["sensors"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["status"] == "fail")
        .map(|s| s["id"].as_u64().unwrap())
        .collect();
    assert_eq!(failing, vec![5, 12, 20]);
    let failed_poses: Vec<u64> = doc["poses"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["status"] == "fail")
        .map(|p| p["index"].as_u64().unwrap())
        .collect();
    assert_eq!(failed_poses, vec![40]);
    assert_eq!(doc["poses"][40]["recapture"], true);
    assert_eq!(doc["status"], "fail");
    assert!(
        doc["fit"]["source"]
            .as_str()
            .unwrap()
            .contains("default fit")
    );
    let targets: Vec<String> = doc["exclusions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["target"]["type"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(targets, ["channel", "sensor", "sensor", "pose"]);

    // The same captures as a CSV, with the rig given: the same findings.
    let csv = dir.join("captures.csv");
    let rig = dir.join("rig.toml");
    let from_csv = health_json(&[
        "health",
        csv.to_str().unwrap(),
        "--rig",
        rig.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(check_schema(&from_csv, 99), found);

    // --strict turns the failures into a failing exit status for scripts, naming them.
    let o = magcal(&["health", dir.to_str().unwrap(), "--strict"]);
    assert!(!o.status.success());
    let err = String::from_utf8(o.stderr).unwrap();
    assert!(
        err.contains("sensors [5, 12, 20]") && err.contains("poses [40]"),
        "{err}"
    );
    assert!(!o.stdout.is_empty(), "the report is still printed");
}

#[test]
fn healthy_session_table_and_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("healthy");
    simulate(&dir, FEW);
    let doc = health_json(&["health", dir.to_str().unwrap(), "--json"]);
    let found = check_schema(&doc, 99);
    assert!(found.iter().all(|f| f.3 != "fail"), "{found:?}");
    assert_ne!(doc["status"], "fail");

    let o = magcal(&["health", dir.to_str().unwrap(), "--strict"]);
    assert!(o.status.success(), "a healthy session passes --strict");
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(text.contains(" 0 fail. Poses: "), "{text}");
    assert!(
        text.contains("Sensor findings:") && text.contains("Pose findings:"),
        "{text}"
    );
    assert!(text.contains("default fit"), "{text}");
    assert_eq!(
        text.lines()
            .filter(|l| l.trim_start().starts_with("32 "))
            .count(),
        1
    );

    let missing = tmp.path().join("nowhere");
    let o = magcal(&["health", missing.to_str().unwrap(), "--json"]);
    assert!(!o.status.success());
    assert!(o.stdout.is_empty());
    let err = String::from_utf8(o.stderr).unwrap();
    assert!(err.contains("nowhere"), "{err}");
}

#[test]
fn bundle_records_the_health_exclusions_and_health_reads_it_back() {
    use magcal_core::bundle::CalibrationBundle;
    use magcal_core::calibration::FitOptions;
    use magcal_core::exclusions::ExclusionTarget;
    use magcal_core::health::{self, Thresholds};
    use magcal_core::session::Session;

    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("faulty");
    simulate(&dir, &[FEW, &["--faults"]].concat());
    let session = Session::open(&dir).unwrap();
    let captures = session.effective_captures();
    // Report pose 40 is the 41st pose step of the protocol, at its second height: after the
    // opening baseline (step 0) and the baseline before that height (step 34).
    let steps = session.pose_steps();
    assert_eq!(steps.len(), 99);
    assert_eq!(steps[40], Some(42));
    assert_eq!(
        session.protocol.steps[42].pose,
        captures.poses().nth(40).unwrap().pose
    );
    let a = health::assess_with_default_fit(
        &session.rig,
        &captures,
        &Thresholds::default(),
        &FitOptions::default(),
        &mut |_| std::ops::ControlFlow::Continue(()),
    )
    .unwrap();
    let bundle = CalibrationBundle::from_result(&a.calibration, &a.input).unwrap();
    let path = tmp.path().join("bundle.toml");
    bundle.save(&path).unwrap();
    let back = CalibrationBundle::load(&path).unwrap();
    let items: Vec<ExclusionTarget> = back.excluded.iter().map(|e| e.item).collect();
    for expected in [
        ExclusionTarget::Sensor { id: 12 },
        ExclusionTarget::Sensor { id: 20 },
        ExclusionTarget::Channel { index: 13 },
        ExclusionTarget::Pose { index: 40 },
    ] {
        assert!(items.contains(&expected), "{expected:?} in {items:?}");
    }
    let reasons: Vec<&str> = back.excluded.iter().map(|e| e.reason.as_str()).collect();
    assert!(
        reasons.iter().any(|r| r.contains("Sensor 12 is noisy")),
        "{reasons:?}"
    );
    assert!(
        reasons.iter().any(|r| r.starts_with("Pose 40 ")),
        "{reasons:?}"
    );

    let doc = health_json(&[
        "health",
        dir.to_str().unwrap(),
        "--bundle",
        path.to_str().unwrap(),
        "--json",
    ]);
    let found = check_schema(&doc, 99);
    assert!(
        doc["fit"]["source"]
            .as_str()
            .unwrap()
            .starts_with("bundle ")
    );
    assert!(
        found
            .iter()
            .any(|f| f.0 == 12 && f.1 == "noisy" && f.3 == "fail")
    );
    assert_eq!(doc["poses"][40]["status"], "fail");
    // The bundle's excluded sensors were not fitted: no fit metrics to compare.
    assert_eq!(doc["sensors"][11]["fit"]["fitted"], false);

    // A bundle for another rig is refused with a message naming it.
    let text = std::fs::read_to_string(&path).unwrap();
    let other = tmp.path().join("other.toml");
    std::fs::write(&other, text.replacen("id = 32", "id = 33", 1)).unwrap();
    let o = magcal(&[
        "health",
        dir.to_str().unwrap(),
        "--bundle",
        other.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8(o.stderr).unwrap();
    assert!(err.contains("other.toml"), "{err}");
}

#[test]
fn the_mounting_tolerance_is_an_option_and_a_moved_sensor_a_finding() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("healthy");
    simulate(&dir, FEW);
    let session = dir.to_str().unwrap();
    let moved = |doc: &Value| -> Vec<(u64, f64, String)> {
        doc["sensors"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|s| {
                let id = s["id"].as_u64().unwrap();
                s["findings"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .filter(|f| f["kind"] == "moved")
                    .map(move |f| {
                        (
                            id,
                            f["value"].as_f64().unwrap(),
                            f["message"].as_str().unwrap().to_string(),
                        )
                    })
            })
            .collect()
    };
    let shift = |doc: &Value, id: u64| {
        doc["sensors"][id as usize - 1]["fit"]["position_shift_mm"]
            .as_f64()
            .unwrap()
    };
    // The default tolerance (20 mm) against a tighter one: every sensor fitted farther than
    // 8 mm from nominal is named with its distance and the tolerance, no other.
    let default = health_json(&["health", session, "--json"]);
    let tight = health_json(&["health", session, "--json", "--mount-tolerance-mm", "8"]);
    let found = moved(&tight);
    assert!(!found.is_empty(), "the simulator mounts sensors ~10 mm off");
    assert_eq!(tight["mount_tolerance_mm"], 8.0);
    assert_eq!(default["mount_tolerance_mm"], 20.0);
    assert_eq!(
        default["residual_definition"],
        magcal_core::health::RESIDUAL_DEFINITION
    );
    for (id, value, message) in &found {
        assert!(*value > 8.0, "sensor {id}: {value}");
        assert!((shift(&tight, *id) - value).abs() < 1e-9);
        assert!(
            message.contains(&format!("Sensor {id} sits {value:.1} mm"))
                && message.contains("tolerance of 8 mm"),
            "{message}"
        );
    }
    let beyond_8: Vec<u64> = (1..=32).filter(|&id| shift(&tight, id) > 8.0).collect();
    assert_eq!(found.iter().map(|f| f.0).collect::<Vec<_>>(), beyond_8);
    for (id, value, _) in moved(&default) {
        assert!(value > 20.0, "sensor {id} flagged at {value} mm");
    }
    assert!(moved(&default).len() < found.len());

    // The table states the definitions and the tolerance it used.
    let o = magcal(&[
        "health",
        session,
        "--mount-tolerance-mm",
        "8",
        "--mount-tolerance-deg",
        "5",
    ]);
    assert!(o.status.success());
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(
        text.contains(magcal_core::health::RESIDUAL_DEFINITION),
        "{text}"
    );
    assert!(
        text.contains(magcal_core::health::GAIN_DEFINITION),
        "{text}"
    );
    assert!(text.contains("Mounting tolerance: 8 mm, 5°."), "{text}");
    assert!(
        text.contains("moved mm") && text.contains("gain ×nom"),
        "{text}"
    );
    assert!(!text.contains("response"), "{text}");

    // Out-of-range tolerances are refused while parsing, naming the limit.
    for (flag, bad, limit) in [
        ("--mount-tolerance-mm", "0", "200"),
        ("--mount-tolerance-mm", "1e9", "200"),
        ("--mount-tolerance-mm", "nan", "200"),
        ("--mount-tolerance-deg", "45", "30"),
        ("--mount-tolerance-deg", "-1", "30"),
    ] {
        let o = magcal(&["health", session, &format!("{flag}={bad}")]);
        assert!(!o.status.success(), "{flag} {bad}");
        let err = String::from_utf8(o.stderr).unwrap();
        assert!(
            err.contains(flag) && err.contains(limit),
            "{flag} {bad}: {err}"
        );
    }
    // --help states what the residual and the gain are.
    let o = magcal(&["health", "--help"]);
    let help = String::from_utf8(o.stdout).unwrap();
    assert!(
        help.contains(magcal_core::health::RESIDUAL_DEFINITION),
        "{help}"
    );
    assert!(
        help.contains("--mount-tolerance-mm") && help.contains("[default: 20]"),
        "{help}"
    );
}

#[test]
fn the_report_shows_the_residual_magcal_health_shows() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    simulate(&dir, FEW);
    let bundle = tmp.path().join("b.toml");
    let o = magcal(&[
        "fit",
        dir.to_str().unwrap(),
        "--method",
        "bundle",
        "--out",
        bundle.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = tmp.path().join("r.html");
    let o = magcal(&[
        "report",
        dir.to_str().unwrap(),
        "--bundle",
        bundle.to_str().unwrap(),
        "--no-cross-validation",
        "--no-cramer-rao",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let html = std::fs::read_to_string(&out).unwrap();
    let doc = health_json(&[
        "health",
        dir.to_str().unwrap(),
        "--bundle",
        bundle.to_str().unwrap(),
        "--json",
    ]);
    let section = &html[html.find("<h2>Per-sensor results</h2>").unwrap()..];
    // The same sentence (it holds none of the characters HTML escapes: `&`, `<`, `>`, `"`).
    let definition = magcal_core::health::RESIDUAL_DEFINITION;
    assert!(!definition.contains(['&', '<', '>', '"']));
    assert!(section.contains(definition), "{section}");
    let text = std::fs::read_to_string(&bundle).unwrap();
    let back = magcal_core::bundle::CalibrationBundle::load(&bundle).unwrap();
    assert!(text.contains("method = \"bundle\""));
    for (i, s) in doc["sensors"].as_array().unwrap().iter().enumerate() {
        let id = i + 1;
        let residual = s["fit"]["residual_rms_counts"].as_f64().unwrap();
        let misfit = back.sensors[i].residual_rms_counts;
        // Row: id, fitted, 4 shifts, 3 k, residual, solver misfit.
        let row = format!("<tr><td>{id}</td><td>yes</td>");
        let start = section.find(&row).unwrap_or_else(|| panic!("row {id}"));
        let cells: Vec<&str> = section[start..]
            .split("<td>")
            .skip(1)
            .take(11)
            .map(|c| c.split("</td>").next().unwrap())
            .collect();
        assert_eq!(cells[9], format!("{residual:.3}"), "sensor {id}");
        assert_eq!(cells[10], format!("{misfit:.3}"), "sensor {id}");
        // Bundle adjustment refines the poses, so its own misfit is not the residual.
        assert!(misfit < residual, "sensor {id}: {misfit} vs {residual}");
    }
}

/// The captures of the simulated session `dir` with a drift added as a ramp over the rows
/// (the simulator's offsets hold): `counts[sensor index]` on every axis at the last row.
/// Returns the part of the ramp between the first and the last baseline (what a drift is).
fn drifted_csv(dir: &Path, counts: &[f64], out: &Path) -> f64 {
    use magcal_core::captures::CaptureSet;
    let mut set = CaptureSet::load_csv(&dir.join("captures.csv")).unwrap();
    let last = (set.captures.len() - 1) as f64;
    for (i, c) in set.captures.iter_mut().enumerate() {
        // Ten seconds a capture, as a session at the bench would stamp them.
        c.t_s = Some(10.0 * i as f64);
        for (s, d) in counts.iter().enumerate() {
            for a in 0..3 {
                c.mean_counts[3 * s + a] += d * i as f64 / last;
            }
        }
    }
    set.save_csv(out).unwrap();
    let baselines: Vec<usize> = (0..set.captures.len())
        .filter(|&i| set.captures[i].kind == magcal_core::protocol::StepKind::Baseline)
        .collect();
    (baselines[baselines.len() - 1] - baselines[0]) as f64 / last
}

#[test]
fn every_sensors_drift_is_in_the_json_and_the_one_that_stands_out_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("drift");
    simulate(&dir, FEW);
    // Every sensor drifts 12 counts per axis (0.34 µT), sensor 9 ten times as much.
    let mut counts = vec![12.0; 32];
    counts[8] = 120.0;
    let csv = tmp.path().join("drifted.csv");
    let seen = drifted_csv(&dir, &counts, &csv);
    let rig = dir.join("rig.toml");
    let (csv, rig) = (csv.to_str().unwrap(), rig.to_str().unwrap());
    let doc = health_json(&["health", csv, "--rig", rig, "--json"]);
    let found = check_schema(&doc, 99);
    let drifts: Vec<_> = found.iter().filter(|f| f.1 == "drift").collect();
    assert_eq!(drifts.len(), 1, "{found:?}");
    assert_eq!((drifts[0].0, drifts[0].2.as_deref()), (9, None));
    assert_eq!(drifts[0].3, "fail");
    let per_ut = magcal_core::rig::Rig::default_rig()
        .readout
        .counts_per_tesla()
        * 1e-6;
    for s in doc["sensors"].as_array().unwrap() {
        let ut = s["drift"]["magnitude_ut"]
            .as_f64()
            .expect("every sensor's drift");
        let expected = seen * if s["id"] == 9 { 120.0 } else { 12.0 } * 3f64.sqrt() / per_ut;
        assert!(
            (ut - expected).abs() < 0.02 * expected + 0.02,
            "{seen} {expected} {s}"
        );
    }
    let median = doc["drift"]["median_ut"].as_f64().unwrap();
    assert!(
        (median - seen * 12.0 * 3f64.sqrt() / per_ut).abs() < 0.02,
        "{}",
        doc["drift"]
    );
    let sensor9 = &doc["sensors"][8];
    let message = sensor9["findings"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["kind"] == "drift")
        .unwrap()["message"]
        .as_str()
        .unwrap()
        .to_string();
    let sensor9_ut = sensor9["drift"]["magnitude_ut"].as_f64().unwrap();
    assert!(
        message.starts_with(&format!("Sensor 9's offset drifted {sensor9_ut:.2} µT")),
        "{message}"
    );
    assert!(
        message.contains(&format!("peers' median is {median:.2} µT")),
        "{message}"
    );
    assert!(
        doc["drift_definition"]
            .as_str()
            .unwrap()
            .starts_with("Drift:")
    );

    // The table: the drift column and the check's line.
    let o = magcal(&["health", csv, "--rig", rig]);
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(text.contains("drift µT"), "{text}");
    assert!(text.contains("A sensor's drift is flagged above"), "{text}");
    assert!(
        text.contains("drift     Sensor 9's offset drifted"),
        "{text}"
    );

    // `magcal fit` says how the offsets drifted, after the fit.
    let bundle = tmp.path().join("b.toml");
    let o = magcal(&["fit", csv, "--rig", rig, "--out", bundle.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    let line = text
        .lines()
        .find(|l| l.starts_with("drift       "))
        .unwrap_or_else(|| panic!("no drift line in {text}"));
    assert!(
        line.contains(&format!("offsets drifted {median:.3} µT"))
            && line.contains(&format!(
                "(median over 32 sensors, largest {sensor9_ut:.3} µT"
            ))
            && line.contains("at sensor 9) over ")
            // Start, before heights 2 and 3, end.
            && line.contains("between 4 baselines"),
        "{line}"
    );
    let misfit = text.lines().position(|l| l.starts_with("misfit")).unwrap();
    let drift = text.lines().position(|l| l.starts_with("drift")).unwrap();
    assert!(
        misfit < drift,
        "the drift line comes after the fit's: {text}"
    );

    // The simulated session itself holds its offsets: checked, nothing flagged.
    let doc = health_json(&["health", dir.to_str().unwrap(), "--json"]);
    assert!(doc["drift"]["skipped"].is_null());
    assert!(check_schema(&doc, 99).iter().all(|f| f.1 != "drift"));
}

#[test]
fn with_one_baseline_the_drift_check_says_it_was_skipped() {
    use magcal_core::captures::CaptureSet;
    use magcal_core::protocol::StepKind;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("one");
    simulate(&dir, FEW);
    let mut set = CaptureSet::load_csv(&dir.join("captures.csv")).unwrap();
    // Only the opening baseline is kept.
    let first_baseline = set
        .captures
        .iter()
        .position(|c| c.kind == StepKind::Baseline)
        .unwrap();
    let mut index = 0;
    set.captures.retain(|c| {
        index += 1;
        c.kind != StepKind::Baseline || index - 1 == first_baseline
    });
    let csv = tmp.path().join("one.csv");
    set.save_csv(&csv).unwrap();
    let rig = dir.join("rig.toml");
    let doc = health_json(&[
        "health",
        csv.to_str().unwrap(),
        "--rig",
        rig.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(doc["drift"]["baselines"], 1);
    assert!(
        doc["drift"]["skipped"]
            .as_str()
            .unwrap()
            .starts_with("one baseline"),
        "{}",
        doc["drift"]
    );
    assert!(doc["sensors"][0]["drift"].is_null());
    // No drift information: `magcal fit` prints no drift line.
    let bundle = tmp.path().join("b.toml");
    let o = magcal(&[
        "fit",
        csv.to_str().unwrap(),
        "--rig",
        rig.to_str().unwrap(),
        "--out",
        bundle.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(text.contains("misfit"), "{text}");
    assert!(!text.lines().any(|l| l.starts_with("drift")), "{text}");
    assert!(
        doc["notes"].as_array().unwrap().iter().any(|n| n
            .as_str()
            .unwrap()
            .starts_with("The drift check was skipped")),
        "{}",
        doc["notes"]
    );
}

#[test]
fn a_freehand_session_gets_a_residual_column_from_its_fit_and_unchecked_frames_are_not_ok() {
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("hand");
    let session_arg = session.to_str().unwrap();
    let o = magcal(&[
        "simulate",
        "--freehand",
        "12",
        "--seed",
        "4",
        "--test-poses",
        "0",
        "--out",
        session_arg,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Before any fit the frames are not checked, and are counted so, never as "ok".
    let o = magcal(&["health", session_arg]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(
        text.contains("Poses: 0 ok, 0 warn, 0 fail, ") && text.contains(" not checked."),
        "{text}"
    );
    let bundle = tmp.path().join("hand.toml");
    let o = magcal(&["fit", session_arg, "--out", bundle.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Checked against the session's freehand fit: every fitted sensor has a residual, taken
    // where the fit's model locates each frame (the bundle carries no poses), and says so.
    let doc = health_json(&["health", session_arg, "--json"]);
    let sensors = doc["sensors"].as_array().unwrap();
    let fitted: Vec<&Value> = sensors
        .iter()
        .filter(|s| s["fit"]["fitted"] == true)
        .collect();
    assert!(!fitted.is_empty());
    for s in &fitted {
        let r = s["fit"]["residual_rms_counts"].as_f64();
        assert!(
            r.is_some_and(|r| r > 0.0 && r < 10.0),
            "sensor {}: {r:?}",
            s["id"]
        );
    }
    let poses = doc["poses"].as_array().unwrap();
    let checked = poses.iter().filter(|p| p["value"].is_number()).count();
    assert!(
        checked * 10 >= poses.len() * 9,
        "{checked} of {} frames checked",
        poses.len()
    );
    assert!(poses.iter().all(|p| p["capture"] == "freehand"));
    let notes: Vec<&str> = doc["notes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert!(
        notes.iter().any(|n| n.contains(&format!(
            "where the fit's model locates the magnet for {checked} freehand frames"
        )) && n.contains("the fit carries no poses of its own")),
        "{notes:?}"
    );
    // The table shows the residual column filled in, the fit named with its frame.
    let o = magcal(&["health", session_arg]);
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(
        text.contains(
            "Checked against: the session's fit 1 (bundle) (freehand, frame: nominal layout)"
        ),
        "{text}"
    );
    let header = text.lines().find(|l| l.contains("residual")).unwrap();
    let column = header.find("  residual").unwrap();
    let row = text
        .lines()
        .find(|l| l.trim_start().starts_with("1  "))
        .unwrap();
    let cell = row[column..column + 12].trim();
    assert!(cell.parse::<f64>().is_ok(), "residual cell {cell:?}: {row}");
}

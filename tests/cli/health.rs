//! `magcal health` end to end: a simulated session written by `magcal simulate`, checked with
//! `--json` (the schema of issue 5) and as a table, from the session folder and from its CSV.

use std::path::Path;
use std::process::Command;

use serde_json::Value;

fn magcal(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_magcal"))
        .args(args)
        .output()
        .expect("the magcal binary runs")
}

fn simulate(dir: &Path, faults: bool) {
    let out = dir.to_str().unwrap();
    let mut args = vec![
        "simulate",
        "--frames",
        "20",
        "--test-poses",
        "0",
        "--out",
        out,
    ];
    if faults {
        args.push("--faults");
    }
    let o = magcal(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn health_json(args: &[&str]) -> Value {
    let o = magcal(args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8(o.stdout).unwrap();
    // Exactly one JSON document on stdout.
    serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}: {stdout}"))
}

const STATUSES: [&str; 3] = ["ok", "warn", "fail"];
const KINDS: [&str; 8] = [
    "dead",
    "stuck",
    "noisy",
    "saturated",
    "offset",
    "gain",
    "axes",
    "residual",
];

/// Checks the document against issue 5's schema and returns (sensor id, kind, axis, severity)
/// of every finding.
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
    simulate(&dir, true);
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
    simulate(&dir, false);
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
    use magcal::bundle::CalibrationBundle;
    use magcal::calibration::{ExcludedItem, FitOptions};
    use magcal::health::{self, Thresholds};
    use magcal::session::Session;

    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("faulty");
    simulate(&dir, true);
    let session = Session::open(&dir).unwrap();
    let captures = session.effective_captures();
    // Report pose 40 is the 41st pose step of the protocol (step 0 is the baseline).
    let steps = health::pose_steps(&session);
    assert_eq!(steps.len(), 99);
    assert_eq!(steps[40], Some(41));
    assert_eq!(
        session.protocol.steps[41].pose,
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
    let items: Vec<ExcludedItem> = back.excluded.iter().map(|e| e.item).collect();
    for expected in [
        ExcludedItem::Sensor { id: 12 },
        ExcludedItem::Sensor { id: 20 },
        ExcludedItem::Channel { index: 13 },
        ExcludedItem::Pose { index: 40 },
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

//! SPEC §5.1: `magcal record --session DIR --step N` files the recorded frames as step
//! N's capture only when the capture check (the workbench's rule) says they are that step's;
//! `--accept-mismatch` files them anyway and the session notes it.
#![cfg(unix)]

use std::path::Path;
use std::process::{Command, Output};

use super::support::start_device;
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::{Session, SessionMeta};

const BIN: &str = env!("CARGO_BIN_EXE_magcal");

/// Records 100 frames of a virtual device (seed 3) holding the magnet at `pose` (`None`:
/// removed) into step `step` of `session`.
fn record(session: &Path, step: u32, pose: Option<&str>, extra: &[&str]) -> Output {
    let mut args = vec!["--rate", "500", "--seconds", "30", "--seed", "3"];
    if let Some(pose) = pose {
        args.extend(["--pose", pose]);
    }
    let (mut device, port) = start_device(&args);
    let csv = session
        .parent()
        .unwrap()
        .join(format!("frames-{step}-{}.csv", extra.len()));
    let out = Command::new(BIN)
        .args(["record", "--port", &port, "--frames", "100", "--step"])
        .arg(step.to_string())
        .arg("--session")
        .arg(session)
        .arg("--out")
        .arg(&csv)
        .args(extra)
        .output()
        .unwrap();
    let _ = device.kill();
    let _ = device.wait();
    out
}

fn text(out: &Output) -> String {
    format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

#[test]
fn record_into_a_session_files_a_step_only_when_the_frames_are_the_steps() {
    let dir = tempfile::tempdir().unwrap();
    let session = dir.path().join("s");
    let protocol = Protocol::default_protocol();
    Session::create(
        &session,
        SessionMeta::default(),
        &Rig::default_rig(),
        &protocol,
    )
    .unwrap();
    let first_pose = protocol.steps[1].pose.unwrap();
    assert!(first_pose.direction.x > 0.99, "step 2 is h1 p01 +x");
    let at = |p: &magcal_core::physics::MagnetPose, d: [f64; 3]| {
        format!(
            "{},{},{},{},{},{}",
            p.position_m.x, p.position_m.y, p.position_m.z, d[0], d[1], d[2]
        )
    };

    // Step 1, the baseline, with the magnet away: filed.
    let out = record(&session, 1, None, &[]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(text(&out).contains("under step 1"), "{}", text(&out));

    // Step 2 with the magnet at the far end of the pattern: refused, naming where it is.
    let far = protocol
        .steps
        .iter()
        .filter_map(|s| s.pose)
        .max_by(|a, b| {
            let d = |p: &magcal_core::physics::MagnetPose| {
                (p.position_m - first_pose.position_m).norm()
            };
            d(a).total_cmp(&d(b))
        })
        .unwrap();
    let far_text = at(&far, [1.0, 0.0, 0.0]);
    let out = record(&session, 2, Some(&far_text), &[]);
    assert!(!out.status.success(), "{}", text(&out));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("not filed under step 2")
            && stderr.contains("this looks like the magnet at (")
            && stderr.contains("--accept-mismatch"),
        "{stderr}"
    );
    assert!(
        !stderr.contains("Mismatch") && stderr.lines().count() == 1,
        "one line, no Debug dump: {stderr}"
    );
    let s = Session::open(&session).unwrap();
    assert_eq!(s.all_rows().captures.len(), 1, "nothing filed");

    // The same with --accept-mismatch: filed, and noted in the session.
    let out = record(&session, 2, Some(&far_text), &["--accept-mismatch"]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("against the capture check"),
        "{}",
        text(&out)
    );
    let s = Session::open(&session).unwrap();
    assert_eq!(s.all_rows().captures.len(), 2);
    let overrides = s.capture_overrides();
    assert_eq!(overrides.len(), 1, "{overrides:?}");
    assert_eq!((overrides[0].row, overrides[0].step), (1, 1));

    // Step 3 (h1 p01 +y) with the magnet there: filed, no note.
    let out = record(&session, 3, Some(&at(&first_pose, [0.0, 1.0, 0.0])), &[]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("capture check: the magnet is"),
        "{}",
        text(&out)
    );
    let s = Session::open(&session).unwrap();
    assert_eq!(s.all_rows().captures.len(), 3);
    assert_eq!(s.capture_overrides().len(), 1);
}

#[test]
fn record_refuses_a_step_the_session_does_not_have_before_the_port_opens() {
    let dir = tempfile::tempdir().unwrap();
    let session = dir.path().join("s");
    Session::create(
        &session,
        SessionMeta::default(),
        &Rig::default_rig(),
        &Protocol::default_protocol(),
    )
    .unwrap();
    let out = Command::new(BIN)
        .args(["record", "--port", "/dev/does-not-exist", "--frames", "5"])
        .args(["--step", "999", "--session"])
        .arg(&session)
        .arg("--out")
        .arg(dir.path().join("x.csv"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--step 999") && stderr.contains("103 steps"),
        "{stderr}"
    );
}

//! `magcal track` end to end: `magcal device --pty` streams the simulated array at 100 frames/s
//! and `magcal track` locates every frame with a bundle fitted on the same virtual rig.
#![cfg(unix)]

use std::net::UdpSocket;
use std::path::PathBuf;
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

use nalgebra::Vector3;

use super::support::{magcal, start_device};

const BIN: &str = env!("CARGO_BIN_EXE_magcal");
/// The device's seed: the bundle is fitted on a session simulated with the same one.
const SEED: &str = "5";
const POSE: &str = "0.02,0.14,-0.03,0,0.6,0.8";

/// A bundle fitted on a simulated session of seed [`SEED`].
fn bundle() -> &'static PathBuf {
    static FIXTURE: std::sync::OnceLock<(tempfile::TempDir, PathBuf)> = std::sync::OnceLock::new();
    &FIXTURE
        .get_or_init(|| {
            let tmp = tempfile::tempdir().expect("tempdir");
            let session = tmp.path().join("s");
            let session = session.to_str().unwrap();
            let (ok, _, err) = magcal(&[
                "simulate",
                "--seed",
                SEED,
                "--frames",
                "40",
                "--test-poses",
                "0",
                "--out",
                session,
            ]);
            assert!(ok, "{err}");
            let bundle = tmp.path().join("b.toml");
            let (ok, _, err) = magcal(&["fit", session, "--out", bundle.to_str().unwrap()]);
            assert!(ok, "{err}");
            (tmp, bundle)
        })
        .1
}

/// Starts `magcal device --pty` at 100 frames/s; returns it and the port's path.
fn device(seconds: f64, pose: Option<&str>) -> (Child, String) {
    let mut extra = vec!["--seconds".to_string(), seconds.to_string()];
    if let Some(p) = pose {
        extra.extend(["--pose".to_string(), p.to_string()]);
    }
    device_with(&extra)
}

/// [`device`] with any further arguments.
fn device_with(extra: &[String]) -> (Child, String) {
    let mut args = vec!["--rate", "100", "--seed", SEED];
    args.extend(extra.iter().map(String::as_str));
    start_device(&args)
}

fn track(port: &str, extra: &[&str]) -> Output {
    Command::new(BIN)
        .args(["track", "--port", port, "--bundle"])
        .arg(bundle())
        .args(extra)
        .output()
        .unwrap()
}

/// The count after `label` in the summary ("dropped 0 (…", "lost 0 (…").
fn summary_count(stderr: &str, label: &str) -> u64 {
    let at = stderr
        .find(&format!("{label} "))
        .unwrap_or_else(|| panic!("no {label} in {stderr}"));
    stderr[at + label.len() + 1..]
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count after {label} in {stderr}"))
}

/// How long the run took, from the summary ("… frames in 10.0 s: …").
fn summary_seconds(stderr: &str) -> f64 {
    let at = stderr
        .find(" frames in ")
        .unwrap_or_else(|| panic!("no run length in {stderr}"));
    stderr[at + " frames in ".len()..]
        .split(' ')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no seconds after `frames in` in {stderr}"))
}

/// Every frame of `seconds` at 100 frames/s gives one fix, in sequence, near the truth.
fn one_fix_per_frame(seconds: f64) {
    bundle();
    // The device outlives the run however slowly `magcal track` starts on a loaded machine
    // (it is killed at the end).
    let launched = Instant::now();
    let (mut dev, port) = device(seconds + 120.0, Some(POSE));
    let out = track(&port, &["--seconds", &seconds.to_string()]);
    let device_s = launched.elapsed().as_secs_f64();
    let _ = dev.kill();
    let _ = dev.wait();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let truth = Vector3::new(0.02, 0.14, -0.03);
    let mut seqs = Vec::new();
    for line in stdout.lines() {
        let fix: serde_json::Value =
            serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"));
        assert_eq!(fix["state"], "fix", "{line}");
        assert_eq!(fix["converged"], true, "{line}");
        let p: Vec<f64> = fix["position_m"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        // Placement error of the simulated platform (≈ 0.5 mm) plus the calibration's.
        let error_m = (Vector3::new(p[0], p[1], p[2]) - truth).norm();
        assert!(error_m < 3e-3, "{error_m} m off: {line}");
        seqs.push(fix["seq"].as_u64().unwrap());
    }
    // Every frame of the run located: at least the run's 100 frames/s. Frames the device sent
    // before `magcal track` opened the port wait in the pseudo-terminal and come on top, so
    // the upper bounds are what the device sent at all and the run's own length.
    let expected = (seconds * 100.0) as usize;
    assert!(
        seqs.len() + 10 >= expected,
        "{} fixes in {seconds} s at 100 frames/s; {stderr}",
        seqs.len()
    );
    let sent_at_most = (device_s * 100.0).ceil() as u64 + 1;
    assert!(
        seqs.last().is_some_and(|&last| last < sent_at_most),
        "fixes up to seq {:?}, but the device sent at most {sent_at_most} frames in {device_s:.1} s",
        seqs.last()
    );
    let ran_s = summary_seconds(&stderr);
    assert!(
        ran_s >= seconds && ran_s < seconds + 1.0,
        "ran {ran_s} s for --seconds {seconds}; {stderr}"
    );
    // One fix per frame: consecutive sequence numbers, nothing dropped or lost.
    let gaps: Vec<(u64, u64)> = seqs
        .windows(2)
        .filter(|w| w[1] != w[0] + 1)
        .map(|w| (w[0], w[1]))
        .collect();
    assert!(gaps.is_empty(), "gaps {gaps:?}; {stderr}");
    assert_eq!(summary_count(&stderr, "dropped"), 0, "{stderr}");
    assert_eq!(summary_count(&stderr, "lost"), 0, "{stderr}");
    assert_eq!(
        summary_count(&stderr, "magcal track:"),
        seqs.len() as u64,
        "{stderr}"
    );
    assert!(stderr.contains("latency arrival→fix p50"), "{stderr}");
}

#[test]
fn track_emits_one_fix_per_frame_for_10_s_at_100_frames_per_s() {
    one_fix_per_frame(10.0);
}

#[test]
#[ignore = "60 s: the acceptance run; cargo test --test cli track -- --ignored"]
fn track_emits_one_fix_per_frame_for_60_s_at_100_frames_per_s() {
    one_fix_per_frame(60.0);
}

#[test]
fn track_sends_one_datagram_per_fix() {
    bundle();
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    socket
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let addr = socket.local_addr().unwrap().to_string();
    let launched = Instant::now();
    let (mut dev, port) = device(120.0, Some(POSE));
    let receiver = std::thread::Builder::new()
        .name("udp-receiver".into())
        .spawn(move || {
            let mut got = Vec::new();
            let mut buf = [0u8; 2048];
            let start = Instant::now();
            let mut last = Instant::now();
            while start.elapsed() < Duration::from_secs(20) {
                match socket.recv(&mut buf) {
                    Ok(n) => {
                        got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
                        last = Instant::now();
                    }
                    Err(_) if !got.is_empty() && last.elapsed() > Duration::from_secs(1) => break,
                    Err(_) => {}
                }
            }
            got
        })
        .unwrap();
    let out = track(&port, &["--seconds", "3", "--udp", &addr]);
    let device_s = launched.elapsed().as_secs_f64();
    let _ = dev.kill();
    let _ = dev.wait();
    let datagrams = receiver.join().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(out.stdout.is_empty(), "fixes went to stdout too");
    // As in `one_fix_per_frame`: frames waiting in the pseudo-terminal from before the run
    // come on top of the run's 100 frames/s.
    assert!(
        datagrams.len() >= 280 && (datagrams.len() as f64) <= device_s * 100.0 + 1.0,
        "{} datagrams in 3 s, the device ran {device_s:.1} s; {stderr}",
        datagrams.len()
    );
    let ran_s = summary_seconds(&stderr);
    assert!((3.0..4.0).contains(&ran_s), "ran {ran_s} s; {stderr}");
    for d in &datagrams {
        let fix: serde_json::Value = serde_json::from_str(d).unwrap_or_else(|e| panic!("{e}: {d}"));
        assert_eq!(fix["state"], "fix", "{d}");
    }
    assert_eq!(
        datagrams.len() as u64,
        summary_count(&stderr, "magcal track:"),
        "{stderr}"
    );
}

#[test]
fn without_a_magnet_track_says_no_magnet_in_csv() {
    bundle();
    let (mut dev, port) = device(6.0, None);
    let out = track(&port, &["--seconds", "2", "--format", "csv"]);
    let _ = dev.kill();
    let _ = dev.wait();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let mut lines = stdout.lines();
    assert_eq!(lines.next(), Some(magcal_core::tracking::CSV_HEADER));
    let rows: Vec<&str> = lines.collect();
    assert!(rows.len() >= 150, "{} rows; {stderr}", rows.len());
    for row in &rows {
        let cells: Vec<&str> = row.split(',').collect();
        assert_eq!(
            cells.len(),
            magcal_core::tracking::CSV_HEADER.split(',').count()
        );
        assert_eq!(cells[2], "no_magnet", "{row}");
        assert_eq!(cells[3], "", "a position without a magnet: {row}");
    }
}

#[test]
fn track_from_a_missing_port_fails_naming_it() {
    let out = track("/dev/magcal-missing", &["--seconds", "2"]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("/dev/magcal-missing: no such port"),
        "{stderr}"
    );
}

#[test]
fn a_port_that_vanishes_is_an_error() {
    bundle();
    let (mut dev, port) = device(2.0, Some(POSE));
    let out = track(&port, &["--seconds", "30", "--timeout", "1"]);
    let _ = dev.kill();
    let _ = dev.wait();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("no frame for 1 s after"), "{stderr}");
}

/// With `--rig`, `magcal track` reads the port as the rig's `[link]` says: a firmware that
/// prints text lines (with garbage every 50th line) is tracked frame by frame, and the
/// garbage lines are not frames.
#[test]
fn track_reads_the_rigs_text_link() {
    bundle();
    let rig = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/assets/rigs/wearable32-text.toml"
    );
    let extra = [
        "--rig",
        rig,
        "--bad-lines",
        "50",
        "--seconds",
        "8",
        "--pose",
        POSE,
    ];
    let (mut child, port) = device_with(&extra.map(String::from));
    let out = track(&port, &["--rig", rig, "--seconds", "3"]);
    let _ = child.kill();
    let _ = child.wait();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let fixes: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    // 3 s at 100 lines/s, less the damaged ones.
    assert!(fixes.len() > 250, "{} fixes; {stderr}", fixes.len());
    let truth = Vector3::new(0.02, 0.14, -0.03);
    for fix in &fixes {
        assert_eq!(fix["converged"], true, "{fix}");
        let p: Vec<f64> = fix["position_m"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert!(
            (Vector3::new(p[0], p[1], p[2]) - truth).norm() < 3e-3,
            "{fix}"
        );
    }
    assert_eq!(summary_count(&stderr, "dropped"), 0, "{stderr}");
}

/// Frames of another array (16 sensors against a 32-sensor bundle) are refused by
/// name, with both counts and the port, and the run fails; none is located.
#[test]
fn frames_of_another_array_are_refused_naming_the_port_and_both_counts() {
    bundle();
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/assets/rigs/wearable32.toml"
    ))
    .unwrap();
    let cut = text.match_indices("[[sensors]]").nth(16).unwrap().0;
    let rig16 = tmp.path().join("rig16.toml");
    std::fs::write(
        &rig16,
        text[..cut].replacen("name = \"wearable-32\"", "name = \"half-16\"", 1),
    )
    .unwrap();
    let extra = [
        "--rig".to_string(),
        rig16.display().to_string(),
        "--seconds".to_string(),
        "6".to_string(),
        "--pose".to_string(),
        POSE.to_string(),
    ];
    let (mut child, port) = device_with(&extra);
    let out = track(&port, &["--seconds", "2"]);
    let _ = child.kill();
    let _ = child.wait();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "exit 0: {stdout}");
    assert!(stdout.trim().is_empty(), "fixes of another array: {stdout}");
    assert!(
        stderr.contains(&format!("from {port} has 16 sensors (48 channels)"))
            && stderr.contains("the calibrated array has 32 (96 channels)"),
        "{stderr}"
    );
}

#[test]
fn track_takes_a_baseline_at_the_start_and_says_what_it_did() {
    bundle();
    let (mut dev, port) = device(6.0, None);
    let out = track(
        &port,
        &[
            "--seconds",
            "2",
            "--baseline-seconds",
            "0.5",
            "--follow-no-magnet",
            "--estimate-background",
        ],
    );
    let _ = dev.kill();
    let _ = dev.wait();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let states: Vec<String> = stdout
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v["state"].as_str().unwrap().to_string()
        })
        .collect();
    // The first half second is the baseline, then the array (magnet away) has no magnet.
    let baseline = states.iter().take_while(|s| *s == "baseline").count();
    assert!(
        (30..=80).contains(&baseline),
        "{baseline} baseline frames; {stderr}"
    );
    assert!(states[baseline..].len() >= 50, "{states:?}");
    assert!(
        states[baseline..].iter().all(|s| s == "no_magnet"),
        "{states:?}"
    );
    assert!(stderr.contains("baseline of"), "{stderr}");
    assert!(stderr.contains("moved the offsets by"), "{stderr}");
}

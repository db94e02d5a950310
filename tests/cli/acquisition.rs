//! `magcal device --pty` and `magcal record` end to end, as separate processes.
#![cfg(unix)]

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use magcal::acquisition::replay::read_raw_log;

const BIN: &str = env!("CARGO_BIN_EXE_magcal");

#[test]
fn record_from_a_virtual_device_writes_csv_raw_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let mut device = Command::new(BIN)
        .args([
            "device",
            "--pty",
            "--rate",
            "200",
            "--seconds",
            "20",
            "--seed",
            "3",
        ])
        .args(["--pose", "0.02,0.12,-0.03,0,0,1"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut first_line = String::new();
    BufReader::new(device.stdout.take().unwrap())
        .read_line(&mut first_line)
        .unwrap();
    let path = first_line
        .split_whitespace()
        .find(|w| w.starts_with("/dev/"))
        .unwrap_or_else(|| panic!("no port in {first_line:?}"))
        .to_string();

    let csv = dir.path().join("frames.csv");
    let raw = dir.path().join("frames.raw");
    let out = Command::new(BIN)
        .args(["record", "--port", &path, "--frames", "150", "--json"])
        .arg("--out")
        .arg(&csv)
        .arg("--raw")
        .arg(&raw)
        .output()
        .unwrap();
    let _ = device.kill();
    let _ = device.wait();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let last = stdout.lines().last().unwrap();
    let json: serde_json::Value = serde_json::from_str(last).unwrap();
    let keys: Vec<&str> = json
        .as_object()
        .unwrap()
        .keys()
        .map(|k| k.as_str())
        .collect();
    assert_eq!(keys.len(), 5);
    for k in ["frames", "crc_errors", "lost", "resyncs", "discarded_bytes"] {
        assert!(keys.contains(&k), "{k} in {last}");
    }
    assert_eq!(json["frames"], 150);
    assert_eq!(json["crc_errors"], 0);

    let text = std::fs::read_to_string(&csv).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 151);
    let header: Vec<&str> = lines[0].split(',').collect();
    assert_eq!(&header[..3], ["seq", "t_us", "s01_x"]);
    assert_eq!(header.len(), 2 + 96);
    assert_eq!(header[97], "s32_z");
    let row: Vec<u64> = lines[1].split(',').map(|v| v.parse().unwrap()).collect();
    assert_eq!(row.len(), 98);
    assert!(row[2..].iter().all(|&c| c <= 65535));

    // The raw log holds at least every recorded frame; its first frames are the CSV's.
    let (frames, _) = read_raw_log(&raw).unwrap();
    assert!(frames.len() >= 150);
    assert_eq!(u64::from(frames[0].seq), row[0]);
    assert_eq!(
        frames[0]
            .counts
            .iter()
            .map(|&c| u64::from(c))
            .collect::<Vec<_>>(),
        row[2..]
    );
}

#[test]
fn record_from_a_missing_port_fails_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(BIN)
        .args([
            "record",
            "--port",
            "/dev/magcal-missing",
            "--seconds",
            "5",
            "--timeout",
            "0.5",
        ])
        .arg("--out")
        .arg(dir.path().join("x.csv"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("/dev/magcal-missing: no such port"),
        "{stderr}"
    );
}

#[test]
fn device_refuses_bad_arguments() {
    let out = Command::new(BIN)
        .args(["device", "--pty", "--pose", "1,2,3"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected 6"));
    let out = Command::new(BIN)
        .args(["device", "--pty", "--corrupt", "2"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--corrupt"));
    // One of --pty / --port is required.
    let out = Command::new(BIN).args(["device"]).output().unwrap();
    assert!(!out.status.success());
}

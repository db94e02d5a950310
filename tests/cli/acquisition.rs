//! `magcal device --pty` and `magcal record` end to end, as separate processes.
#![cfg(unix)]

use std::process::{Command, Stdio};

use super::support::start_device;

use magcal_core::acquisition::replay::read_raw_log;

const BIN: &str = env!("CARGO_BIN_EXE_magcal");

#[test]
fn record_from_a_virtual_device_writes_csv_raw_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let (mut device, path) = start_device(&[
        "--rate",
        "200",
        "--seconds",
        "20",
        "--seed",
        "3",
        "--pose",
        "0.02,0.12,-0.03,0,0,1",
    ]);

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

fn stop(mut device: std::process::Child) {
    let _ = device.kill();
    let _ = device.wait();
}

/// The `--json` line of a record run (the last line of stdout).
fn json_of(out: &std::process::Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout.lines().last().unwrap_or_default();
    serde_json::from_str(last).unwrap_or_else(|e| panic!("{e}: {stdout:?}"))
}

/// Names in `dir` (to see that no partial file was left behind).
fn names(dir: &std::path::Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn record_keeps_existing_files_and_touches_nothing_before_the_port_opens() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("keep.csv");
    let raw = dir.path().join("keep.raw");
    std::fs::write(&csv, "old csv\n").unwrap();
    std::fs::write(&raw, "old raw").unwrap();
    let run = |extra: &[&str]| {
        Command::new(BIN)
            .args(["record", "--port", "/dev/does-not-exist", "--seconds", "10"])
            .args(["--json", "--out"])
            .arg(&csv)
            .arg("--raw")
            .arg(&raw)
            .args(extra)
            .output()
            .unwrap()
    };
    let out = run(&[]);
    assert!(!out.status.success());
    let json = json_of(&out);
    assert_eq!(json["frames"], 0);
    let error = json["error"].as_str().unwrap();
    assert!(
        error.contains("keep.csv: already exists") && error.contains("--force"),
        "{error}"
    );
    // With --force the port is still opened first: it is missing, nothing is replaced.
    let out = run(&["--force"]);
    assert!(!out.status.success());
    let error = json_of(&out)["error"].as_str().unwrap().to_string();
    assert!(
        error.contains("/dev/does-not-exist: no such port"),
        "{error}"
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stderr.matches("no such port").count(), 1, "{stderr}");
    assert_eq!(std::fs::read_to_string(&csv).unwrap(), "old csv\n");
    assert_eq!(std::fs::read_to_string(&raw).unwrap(), "old raw");
    assert_eq!(names(dir.path()), ["keep.csv", "keep.raw"]);

    let out = Command::new(BIN)
        .args([
            "record",
            "--port",
            "/dev/does-not-exist",
            "--frames",
            "5",
            "--out",
        ])
        .arg(dir.path().join("new.csv"))
        .arg("--raw")
        .arg(dir.path().join(".").join("new.csv"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--out and --raw are the same file"),
        "{stderr}"
    );

    // Not over a session's own files, --force or not.
    let session = dir.path().join("s");
    std::fs::create_dir(&session).unwrap();
    for name in ["session.toml", "captures.csv"] {
        std::fs::write(session.join(name), "keep").unwrap();
    }
    let out = Command::new(BIN)
        .args([
            "record",
            "--port",
            "/dev/does-not-exist",
            "--frames",
            "5",
            "--force",
        ])
        .arg("--out")
        .arg(session.join("captures.csv"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("a file of the session there"), "{stderr}");
    assert_eq!(
        std::fs::read_to_string(session.join("captures.csv")).unwrap(),
        "keep"
    );
}

#[test]
fn record_into_a_missing_folder_names_it_and_prints_the_os_error_once() {
    let dir = tempfile::tempdir().unwrap();
    let (device, path) = start_device(&["--seconds", "10"]);
    let out = Command::new(BIN)
        .args([
            "record", "--port", &path, "--frames", "5", "--json", "--out",
        ])
        .arg(dir.path().join("no-such-folder/x.csv"))
        .output()
        .unwrap();
    stop(device);
    assert!(!out.status.success());
    let error = json_of(&out)["error"].as_str().unwrap().to_string();
    assert!(error.contains("no-such-folder/x.csv:"), "{error}");
    assert_eq!(error.matches("os error").count(), 1, "{error}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stderr.matches("os error").count(), 1, "{stderr}");
    assert!(names(dir.path()).is_empty());
}

#[test]
fn record_from_something_that_is_not_a_port_fails_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let regular = dir.path().join("regular-file");
    std::fs::write(&regular, "not a port").unwrap();
    let folder = dir.path().join("a-folder");
    std::fs::create_dir(&folder).unwrap();
    let out_csv = dir.path().join("x.csv");
    for (port, expect) in [
        ("/dev/null", "/dev/null: not a serial port"),
        (
            regular.to_str().unwrap(),
            "regular-file: a regular file, not a serial port",
        ),
        (
            folder.to_str().unwrap(),
            "a-folder: a folder, not a serial port",
        ),
    ] {
        let started = std::time::Instant::now();
        // --seconds shorter than --timeout: it used to wait out the seconds and exit 0.
        let out = Command::new(BIN)
            .args([
                "record",
                "--port",
                port,
                "--seconds",
                "1",
                "--timeout",
                "5",
                "--json",
            ])
            .arg("--out")
            .arg(&out_csv)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{port}");
        assert!(
            started.elapsed().as_secs_f64() < 1.0,
            "{port}: took {:?}",
            started.elapsed()
        );
        let json = json_of(&out);
        assert_eq!(json["frames"], 0);
        let error = json["error"].as_str().unwrap();
        assert!(error.contains(expect), "{port}: {error}");
        assert!(String::from_utf8_lossy(&out.stderr).contains(expect));
        assert!(!out_csv.exists(), "{port}: created the CSV");
    }
    assert_eq!(names(dir.path()), ["a-folder", "regular-file"]);
}

#[test]
fn record_from_a_busy_port_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let (device, path) = start_device(&["--seconds", "10"]);
    // Held open (exclusively) by someone else.
    let held = magcal_core::acquisition::serial::open_port(&path, 921_600).unwrap();
    let out = Command::new(BIN)
        .args([
            "record",
            "--port",
            &path,
            "--seconds",
            "1",
            "--json",
            "--out",
        ])
        .arg(dir.path().join("x.csv"))
        .output()
        .unwrap();
    drop(held);
    stop(device);
    assert!(!out.status.success());
    let error = json_of(&out)["error"].as_str().unwrap().to_string();
    assert!(error.contains("busy"), "{error}");
    assert!(names(dir.path()).is_empty());
}

#[test]
fn record_on_a_corrupt_link_says_what_it_saw_and_keeps_the_raw_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (device, path) = start_device(&["--rate", "400", "--seconds", "10", "--corrupt", "0.5"]);
    let csv = dir.path().join("x.csv");
    let raw = dir.path().join("x.raw");
    let out = Command::new(BIN)
        .args([
            "record",
            "--port",
            &path,
            "--seconds",
            "0.7",
            "--json",
            "--out",
        ])
        .arg(&csv)
        .arg("--raw")
        .arg(&raw)
        .output()
        .unwrap();
    stop(device);
    assert!(!out.status.success());
    let json = json_of(&out);
    assert_eq!(json["frames"], 0);
    let error = json["error"].as_str().unwrap();
    assert!(
        error.contains("bytes received but no valid frame"),
        "{error}"
    );
    assert!(error.contains("checksum failures"), "{error}");
    assert!(!error.contains("baud"), "blames the baud rate: {error}");
    // No frame, so no CSV; the raw bytes are the evidence and are kept.
    assert!(!csv.exists());
    assert!(std::fs::metadata(&raw).unwrap().len() > 0);
    assert_eq!(names(dir.path()), ["x.raw"]);
}

#[test]
fn record_interrupted_mid_way_keeps_what_it_recorded_and_fails() {
    let dir = tempfile::tempdir().unwrap();
    // The device sends 60 frames and goes away.
    let (device, path) = start_device(&["--rate", "200", "--frames", "60"]);
    let csv = dir.path().join("part.csv");
    let out = Command::new(BIN)
        .args([
            "record",
            "--port",
            &path,
            "--seconds",
            "20",
            "--timeout",
            "0.8",
        ])
        .args(["--json", "--out"])
        .arg(&csv)
        .output()
        .unwrap();
    stop(device);
    assert!(!out.status.success());
    let json = json_of(&out);
    let frames = json["frames"].as_u64().unwrap();
    assert!(frames > 0 && frames <= 60, "{json}");
    let error = json["error"].as_str().unwrap();
    assert!(error.contains("no frame for 0.8 s"), "{error}");
    assert!(error.contains("kept what was recorded"), "{error}");
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count() as u64, frames + 1);
    assert_eq!(names(dir.path()), ["part.csv"]);
}

#[test]
fn record_skips_frames_of_another_size_and_goes_on() {
    use magcal_core::acquisition::codec::encode_frame;
    use magcal_core::acquisition::frame::Frame;
    use serialport::SerialPort;
    use std::io::Write;

    let dir = tempfile::tempdir().unwrap();
    let (mut master, slave) = serialport::TTYPort::pair().unwrap();
    let path = slave.name().unwrap();
    let writer = std::thread::Builder::new()
        .name("frame-writer".into())
        .spawn(move || {
            let mut bytes = Vec::new();
            for seq in 0..400u32 {
                // Every fifth frame has 3 sensors instead of 2.
                let sensors = if seq % 5 == 4 { 3 } else { 2 };
                let frame = Frame {
                    seq,
                    device_time_us: seq * 1000,
                    counts: (0..3 * sensors as u16).collect(),
                };
                bytes.clear();
                encode_frame(&frame, &mut bytes).unwrap();
                if master.write_all(&bytes).is_err() {
                    break;
                }
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
            drop(slave);
        })
        .unwrap();
    let csv = dir.path().join("mixed.csv");
    let out = Command::new(BIN)
        .args([
            "record", "--port", &path, "--frames", "40", "--json", "--out",
        ])
        .arg(&csv)
        .output()
        .unwrap();
    let _ = writer.join();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json = json_of(&out);
    assert_eq!(json["frames"], 40);
    assert!(json["other_size"].as_u64().unwrap() >= 9, "{json}");
    assert!(stdout.contains("with 3 sensors"), "{stdout}");
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count(), 41);
    assert!(text.lines().all(|l| l.split(',').count() == 2 + 6));
}

#[test]
fn record_and_device_bound_their_numbers_at_parse_time() {
    for args in [
        &[
            "record",
            "--port",
            "/dev/null",
            "--seconds",
            "1e300",
            "--out",
            "x.csv",
        ][..],
        &[
            "record",
            "--port",
            "/dev/null",
            "--seconds",
            "1",
            "--timeout",
            "1e300",
            "--out",
            "x.csv",
        ],
        &[
            "record",
            "--port",
            "/dev/null",
            "--frames",
            "0",
            "--out",
            "x.csv",
        ],
        &[
            "record",
            "--port",
            "/dev/null",
            "--seconds",
            "1",
            "--baud",
            "0",
            "--out",
            "x.csv",
        ],
        &["device", "--pty", "--seconds", "1e300"],
        &["device", "--pty", "--rate", "1e-300"],
        &["device", "--pty", "--corrupt", "1.5"],
    ] {
        let out = Command::new(BIN)
            .current_dir(std::env::temp_dir())
            .args(args)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
        assert!(
            ["604800", "0.1 … 10000", "1..=", "50..=", "between 0 and 1"]
                .iter()
                .any(|limit| stderr.contains(limit)),
            "{args:?}: the limit is named: {stderr}"
        );
    }
}

#[test]
fn record_stopped_by_ctrl_c_keeps_what_it_recorded_and_fails() {
    let dir = tempfile::tempdir().unwrap();
    let (device, path) = start_device(&["--rate", "200", "--seconds", "20"]);
    let csv = dir.path().join("stopped.csv");
    let raw = dir.path().join("stopped.raw");
    let record = Command::new(BIN)
        .args([
            "record",
            "--port",
            &path,
            "--seconds",
            "20",
            "--json",
            "--out",
        ])
        .arg(&csv)
        .arg("--raw")
        .arg(&raw)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(800));
    let pid = libc::pid_t::try_from(record.id()).unwrap();
    // SAFETY: kill takes no pointers; the pid is our own child.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGINT) }, 0);
    let out = record.wait_with_output().unwrap();
    stop(device);
    assert!(!out.status.success());
    let json = json_of(&out);
    let frames = json["frames"].as_u64().unwrap();
    assert!(frames > 0, "{json}");
    let error = json["error"].as_str().unwrap();
    assert!(error.contains("interrupted after"), "{error}");
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count() as u64, frames + 1);
    assert!(std::fs::metadata(&raw).unwrap().len() >= frames * 206);
    assert_eq!(names(dir.path()), ["stopped.csv", "stopped.raw"]);
}

/// A text-link rig's device and recorder: the recording holds exactly the lines that are
/// good by the rig's [link], in order, and the discarded ones are counted in `--json`.
#[test]
fn record_from_a_text_link_keeps_exactly_the_good_lines_and_counts_the_rest() {
    let rig = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/assets/rigs/wearable32-text.toml"
    );
    let (device, path) = start_device(&[
        "--rig",
        rig,
        "--rate",
        "200",
        "--seconds",
        "30",
        "--bad-lines",
        "7",
    ]);
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("frames.csv");
    let raw = dir.path().join("frames.raw");
    let out = Command::new(BIN)
        .args(["record", "--port", &path, "--rig", rig, "--frames", "120"])
        .args(["--json", "--out"])
        .arg(&csv)
        .arg("--raw")
        .arg(&raw)
        .output()
        .unwrap();
    stop(device);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json = json_of(&out);
    assert_eq!(json["frames"], 120, "{json}");
    assert!(stdout.contains("lines:"), "{stdout}");

    // The test's own reading of the raw bytes: a good line is "Raw: " and 96 counts.
    let bytes = std::fs::read(&raw).unwrap();
    let mut good: Vec<Vec<u16>> = Vec::new();
    let mut bad_before_last_good = 0u64;
    let mut bad_total = 0u64;
    let complete = bytes.split(|&b| b == b'\n').collect::<Vec<_>>();
    for line in &complete[..complete.len() - 1] {
        let parsed = std::str::from_utf8(line).ok().and_then(|l| {
            let values: Vec<u16> = l
                .trim_end_matches('\r')
                .strip_prefix("Raw: ")?
                .split(',')
                .map(|v| v.parse().ok())
                .collect::<Option<_>>()?;
            (values.len() == 96).then_some(values)
        });
        match parsed {
            Some(values) => good.push(values),
            None => {
                bad_total += 1;
                if good.len() < 120 {
                    bad_before_last_good += 1;
                }
            }
        }
    }
    let recorded: Vec<Vec<u16>> = std::fs::read_to_string(&csv)
        .unwrap()
        .lines()
        .skip(1)
        .map(|row| row.split(',').skip(2).map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(recorded.len(), 120);
    assert_eq!(recorded[..], good[..120]);
    // Every seventh line is spoiled, so 120 good lines come with at least 15 bad ones.
    let discarded = json["discarded_lines"].as_u64().unwrap();
    assert!(bad_before_last_good >= 15, "{bad_before_last_good}");
    assert!(
        (bad_before_last_good..=bad_total).contains(&discarded),
        "{discarded} discarded; {bad_before_last_good} bad lines before the 120th good one, \
         {bad_total} in all"
    );
}

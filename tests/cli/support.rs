//! What the CLI tests share.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

/// Runs the `magcal` binary: (exit 0, stdout, stderr).
pub fn magcal(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_magcal"))
        .args(args)
        .output()
        .expect("run magcal");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Starts `magcal device --pty` with `args` and returns it with the port path it printed.
pub fn start_device(args: &[&str]) -> (std::process::Child, String) {
    let mut device = Command::new(env!("CARGO_BIN_EXE_magcal"))
        .args(["device", "--pty"])
        .args(args)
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
    (device, path)
}

/// The arguments of a small simulated session: 8 frames a capture, 3 held-out test poses.
pub const SMALL: &[&str] = &["--frames", "8", "--test-poses", "3"];

/// Runs `magcal simulate ARGS --out DIR`, which must succeed.
pub fn simulate(dir: &Path, args: &[&str]) {
    let out = dir.to_str().unwrap();
    let (ok, _, err) = magcal(&[&["simulate"], args, &["--out", out]].concat());
    assert!(ok, "{err}");
}

/// `magcal report SESSION [--bundle B] --out OUT` without the slow parts (cross-validation,
/// the Cramér–Rao map), which must succeed; the page written.
pub fn quick_report(session: &Path, bundle: Option<&Path>, out: &Path) -> String {
    let mut args = vec!["report", session.to_str().unwrap()];
    if let Some(b) = bundle {
        args.extend(["--bundle", b.to_str().unwrap()]);
    }
    args.extend([
        "--out",
        out.to_str().unwrap(),
        "--no-cross-validation",
        "--no-cramer-rao",
    ]);
    let (ok, _, err) = magcal(&args);
    assert!(ok, "{err}");
    std::fs::read_to_string(out).unwrap()
}

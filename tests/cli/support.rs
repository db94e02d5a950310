//! What the CLI tests share.

use std::io::{BufRead, BufReader};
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

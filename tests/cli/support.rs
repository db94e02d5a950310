//! What the CLI tests share.

use std::process::Command;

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

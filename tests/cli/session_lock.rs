//! One session, one writer at a time (SPEC §13), with real processes on one session
//! folder: fits started together each keep their own bundle, listed; a fit while a window
//! holds the session is refused naming the holder and writes nothing; a fit waits for another
//! command's brief hold; a lock file left by a dead process does not block.

use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};

use magcal_core::fit_history::FitHistory;
use magcal_core::session_lock::{Hold, LOCK_FILE, SessionLock};

use super::support::{magcal, simulate};

fn fit_command(session: &Path, out: &Path, iterations: u32) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_magcal"));
    c.args([
        "fit",
        session.to_str().unwrap(),
        "--method",
        "paper",
        "--iterations",
        &iterations.to_string(),
        "--out",
        out.to_str().unwrap(),
    ]);
    c
}

fn kept(session: &Path) -> FitHistory {
    let mut warnings = Vec::new();
    let h = FitHistory::load(session, &mut warnings);
    assert!(warnings.is_empty(), "{warnings:?}");
    h
}

/// Bundle files in `fits/` (not the index, nor the histories kept beside them).
fn bundle_files(session: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(session.join("fits"))
        .map(|d| {
            d.map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .filter(|n| n != "index.toml" && n.ends_with(".toml"))
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

#[test]
fn five_fits_started_together_each_keep_their_own_bundle_listed() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("s");
    simulate(&s, &["--frames", "8"]);
    // Different iteration counts: five different bundles, so an overwritten one shows.
    let outs: Vec<_> = (1..=5u32)
        .map(|k| (k, tmp.path().join(format!("out-{k}.toml"))))
        .collect();
    let children: Vec<_> = outs
        .iter()
        .map(|(k, out)| {
            fit_command(&s, out, *k)
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for child in children {
        let out = child.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let history = kept(&s);
    assert_eq!(history.fits.len(), 5, "{history:?}");
    let files = bundle_files(&s);
    assert_eq!(files.len(), 5, "{files:?}");
    let mut listed: Vec<String> = history
        .fits
        .iter()
        .map(|f| f.file.trim_start_matches("fits/").to_string())
        .collect();
    listed.sort();
    assert_eq!(listed, files, "every bundle is listed, once");
    // Each command's --out is byte for byte one of the kept bundles, a different one each.
    let kept_texts: Vec<String> = files
        .iter()
        .map(|f| std::fs::read_to_string(s.join("fits").join(f)).unwrap())
        .collect();
    let mut matched: Vec<usize> = outs
        .iter()
        .map(|(_, out)| {
            let text = std::fs::read_to_string(out).unwrap();
            kept_texts
                .iter()
                .position(|k| *k == text)
                .unwrap_or_else(|| panic!("{} is not kept in the session", out.display()))
        })
        .collect();
    matched.sort();
    matched.dedup();
    assert_eq!(matched.len(), 5, "two commands' bundles are one file");
}

#[test]
fn a_fit_while_a_window_holds_the_session_is_refused_naming_it_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("s");
    simulate(&s, &["--frames", "8"]);
    let out = tmp.path().join("b.toml");
    // This test process plays the window: it holds the lock for as long as it has the
    // session open.
    let window = SessionLock::acquire(&s, "magcal gui", Hold::Session, &mut |_| {}).unwrap();
    let (ok, _, stderr) = magcal(&[
        "fit",
        s.to_str().unwrap(),
        "--method",
        "joint",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok, "{stderr}");
    assert!(
        stderr.contains(&format!("held by magcal gui, pid {}", std::process::id())),
        "{stderr}"
    );
    assert!(stderr.contains("since "), "{stderr}");
    assert!(!out.exists(), "--out written");
    assert!(bundle_files(&s).is_empty() && !s.join("fits/index.toml").exists());

    drop(window);
    let (ok, stdout, stderr) = magcal(&[
        "fit",
        s.to_str().unwrap(),
        "--method",
        "joint",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("kept as fit 1"), "{stdout}");
}

#[test]
fn a_fit_waits_for_another_commands_brief_hold() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("s");
    simulate(&s, &["--frames", "8"]);
    let out = tmp.path().join("b.toml");
    let brief = SessionLock::acquire(&s, "magcal fit", Hold::Write, &mut |_| {}).unwrap();
    let mut child = fit_command(&s, &out, 2)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Read until it says it waits, the whole line (then let go), or to its end (then it did
    // not wait).
    let mut stderr = child.stderr.take().unwrap();
    let mut seen = Vec::new();
    let mut buf = [0u8; 256];
    let said_it_waits = |seen: &[u8]| {
        let text = String::from_utf8_lossy(seen);
        text.find("waiting for")
            .is_some_and(|at| text[at..].contains('\n'))
    };
    while !said_it_waits(&seen) {
        let n = stderr.read(&mut buf).unwrap();
        if n == 0 {
            break;
        }
        seen.extend_from_slice(&buf[..n]);
    }
    let text = String::from_utf8_lossy(&seen).into_owned();
    assert!(
        text.contains("waiting for") && text.contains(LOCK_FILE),
        "{text}"
    );
    assert!(
        text.contains(&format!("magcal fit, pid {}", std::process::id())),
        "{text}"
    );
    drop(brief);
    let mut rest = String::new();
    stderr.read_to_string(&mut rest).unwrap();
    assert!(child.wait().unwrap().success(), "{text}{rest}");
    assert_eq!(kept(&s).fits.len(), 1);
    assert!(out.is_file());
}

#[test]
fn a_lock_file_left_by_a_dead_process_does_not_block() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("s");
    simulate(&s, &["--frames", "8"]);
    // A window that died: its process is gone, its record stays.
    let mut gone = Command::new("true").spawn().unwrap();
    let pid = gone.id();
    gone.wait().unwrap();
    std::fs::write(
        s.join(LOCK_FILE),
        format!(
            "program = \"magcal gui\"\npid = {pid}\nhost = \"\"\nsince = \"2026-12-21T21:40:00+00:00\"\nhold = \"session\"\n"
        ),
    )
    .unwrap();
    let out = tmp.path().join("b.toml");
    let (ok, stdout, stderr) = magcal(&[
        "fit",
        s.to_str().unwrap(),
        "--method",
        "joint",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("kept as fit 1"), "{stdout}");
    assert_eq!(
        std::fs::read(s.join(LOCK_FILE)).unwrap(),
        b"",
        "emptied when let go"
    );
}

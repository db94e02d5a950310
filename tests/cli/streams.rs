//! Streams: outputs that are not regular files (a character device, a FIFO, `-` for standard
//! output) are written through and never replaced; a closed or full standard output ends a
//! command cleanly instead of panicking.

use std::io::Read;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::FileTypeExt;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use magcal_core::bundle::CalibrationBundle;

const BIN: &str = env!("CARGO_BIN_EXE_magcal");

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A small simulated session with an active fit, shared by the tests here.
fn session() -> &'static (tempfile::TempDir, PathBuf, PathBuf) {
    static FIXTURE: std::sync::OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> =
        std::sync::OnceLock::new();
    FIXTURE.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let session = tmp.path().join("s1");
        let o = Command::new(BIN)
            .args(["simulate", "--frames", "5", "--test-poses", "3", "--out"])
            .arg(&session)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", text(&o.stderr));
        let bundle = tmp.path().join("b.toml");
        let o = Command::new(BIN)
            .args(["fit", s(&session), "--out", s(&bundle)])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", text(&o.stderr));
        (tmp, session, bundle)
    })
}

fn names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

fn c_path(p: &Path) -> std::ffi::CString {
    std::ffi::CString::new(p.as_os_str().as_bytes()).unwrap()
}

/// A character device node with /dev/null's numbers (1, 3) in `dir`, or `None` when not root
/// (mknod needs it). The real /dev/null is never a target in these tests.
fn null_node(dir: &Path) -> Option<PathBuf> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped the device-node part: mknod needs root");
        return None;
    }
    let node = dir.join("null");
    // SAFETY: a valid NUL-terminated path.
    let made = unsafe {
        libc::mknod(
            c_path(&node).as_ptr(),
            libc::S_IFCHR | 0o666,
            libc::makedev(1, 3),
        )
    };
    assert_eq!(made, 0, "mknod: {}", std::io::Error::last_os_error());
    Some(node)
}

fn is_char_device(p: &Path) -> bool {
    std::fs::symlink_metadata(p).is_ok_and(|m| m.file_type().is_char_device())
}

#[test]
fn fit_out_to_a_device_node_keeps_the_device_and_still_keeps_the_fit() {
    let (_keep, session, bundle) = session();
    let tmp = tempfile::tempdir().unwrap();
    let Some(node) = null_node(tmp.path()) else {
        return;
    };
    let o = Command::new(BIN)
        .args(["fit", s(session), "--out", s(&node)])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(is_char_device(&node), "{node:?} is no longer a device");
    assert_eq!(names(tmp.path()), ["null"]);
    // `locate --out` and `report --out` take the same path.
    let o = Command::new(BIN)
        .args(["locate", "--bundle", s(bundle), "--frames"])
        .arg(session.join("captures.csv"))
        .args(["--out", s(&node)])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(is_char_device(&node));
    assert_eq!(names(tmp.path()), ["null"]);
}

#[test]
fn fit_out_dash_writes_the_bundle_to_stdout_and_the_summary_to_stderr() {
    let (_keep, session, _) = session();
    let cwd = tempfile::tempdir().unwrap();
    let o = Command::new(BIN)
        .current_dir(cwd.path())
        .args(["fit", s(session), "--out", "-"])
        .output()
        .unwrap();
    let stderr = text(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    let bundle = CalibrationBundle::from_toml_str(&text(&o.stdout), "stdout").unwrap();
    assert_eq!(bundle.sensors.len(), 32);
    assert!(stderr.contains("bundle      standard output"), "{stderr}");
    assert!(names(cwd.path()).is_empty(), "{:?}", names(cwd.path()));
}

#[test]
fn locate_out_to_a_fifo_writes_through_it() {
    let (_keep, session, bundle) = session();
    let tmp = tempfile::tempdir().unwrap();
    let fifo = tmp.path().join("fixes");
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c_path(&fifo).as_ptr(), 0o600) }, 0);
    let reader_path = fifo.clone();
    let reader = std::thread::Builder::new()
        .name("fifo-reader".into())
        .spawn(move || {
            let mut text = String::new();
            std::fs::File::open(&reader_path)
                .unwrap()
                .read_to_string(&mut text)
                .unwrap();
            text
        })
        .unwrap();
    let o = Command::new(BIN)
        .args(["locate", "--bundle", s(bundle), "--frames"])
        .arg(session.join("captures.csv"))
        .args(["--out", s(&fifo)])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o.stderr));
    // Checked before joining: a FIFO renamed over would leave the reader waiting.
    let t = std::fs::symlink_metadata(&fifo).unwrap().file_type();
    assert!(t.is_fifo(), "{t:?}");
    let got = reader.join().unwrap();
    assert!(got.starts_with("x_m,y_m,z_m"), "{got}");
    assert_eq!(names(tmp.path()), ["fixes"]);
}

#[test]
fn an_output_that_is_a_folder_is_refused_by_name() {
    let (_keep, session, _) = session();
    let tmp = tempfile::tempdir().unwrap();
    let folder = tmp.path().join("out");
    std::fs::create_dir(&folder).unwrap();
    let o = Command::new(BIN)
        .args(["fit", s(session), "--out", s(&folder)])
        .output()
        .unwrap();
    let stderr = text(&o.stderr);
    assert!(!o.status.success());
    assert!(
        stderr.contains("out: is a folder, not a regular file"),
        "{stderr}"
    );
    assert!(folder.is_dir());
}

/// Runs `args` with a standard output whose reader is already gone.
fn with_closed_stdout(args: &[&str]) -> Output {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    Command::new(BIN)
        .args(args)
        .stdout(Stdio::from(writer))
        .stderr(Stdio::piped())
        .output()
        .unwrap()
}

/// Killed by SIGPIPE, as a broken pipe ends a command (a shell reports 141).
fn ended_as_broken_pipe(o: &Output) -> bool {
    o.status.signal() == Some(libc::SIGPIPE) || o.status.code() == Some(141)
}

#[test]
fn a_closed_stdout_ends_the_commands_quietly_as_a_broken_pipe() {
    let (_keep, session, bundle) = session();
    let captures = session.join("captures.csv");
    let runs: [Vec<&str>; 4] = [
        vec!["health", s(session), "--json"],
        vec!["health", s(session)],
        vec![
            "evaluate",
            "--bundle",
            s(bundle),
            s(session),
            "--no-cross-validation",
            "--no-cramer-rao",
        ],
        vec!["locate", "--bundle", s(bundle), "--frames", s(&captures)],
    ];
    for args in runs {
        let o = with_closed_stdout(&args);
        let stderr = text(&o.stderr);
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
        assert!(
            ended_as_broken_pipe(&o),
            "{args:?}: {:?} {stderr}",
            o.status
        );
        assert!(!stderr.contains("error"), "{args:?}: {stderr}");
    }
}

#[test]
fn a_full_stdout_is_an_error_not_a_panic() {
    let full = Path::new("/dev/full");
    if !is_char_device(full) {
        eprintln!("skipped: no /dev/full");
        return;
    }
    let (_keep, session, _) = session();
    let tmp = tempfile::tempdir().unwrap();
    let runs: [Vec<&str>; 3] = [
        vec!["health", s(session)],
        vec!["health", s(session), "--json"],
        vec![
            "record",
            "--port",
            "/dev/magcal-missing",
            "--seconds",
            "1",
            "--json",
            "--out",
            "x.csv",
        ],
    ];
    for args in runs {
        let out = std::fs::OpenOptions::new().write(true).open(full).unwrap();
        let o = Command::new(BIN)
            .current_dir(tmp.path())
            .args(&args)
            .stdout(Stdio::from(out))
            .output()
            .unwrap();
        let stderr = text(&o.stderr);
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
        assert_eq!(o.status.code(), Some(1), "{args:?}: {stderr}");
        assert!(
            stderr.contains("cannot write to standard output: No space left on device"),
            "{args:?}: {stderr}"
        );
    }
    assert!(is_char_device(full));
}

#[test]
fn device_prints_its_summary_when_interrupted() {
    use std::io::{BufRead, BufReader};
    let mut device = Command::new(BIN)
        .args(["device", "--pty", "--rate", "100"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The first line comes once the device streams (its Ctrl-C handler is in place by then).
    let mut first = String::new();
    BufReader::new(device.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    assert!(first.contains("streaming on"), "{first}");
    // SAFETY: signalling our own child by its pid.
    assert_eq!(
        unsafe { libc::kill(device.id() as libc::pid_t, libc::SIGINT) },
        0
    );
    let o = device.wait_with_output().unwrap();
    let stderr = text(&o.stderr);
    assert!(o.status.success(), "{:?}: {stderr}", o.status);
    assert!(stderr.contains("magcal device: sent "), "{stderr}");
    assert!(stderr.contains("stopped by a signal"), "{stderr}");
}

#[test]
fn frames_of_another_sensor_count_are_named_as_such() {
    let tmp = tempfile::tempdir().unwrap();
    let mut rig = magcal_core::rig::Rig::default_rig();
    rig.sensors.truncate(30);
    let rig30 = tmp.path().join("rig30.toml");
    std::fs::write(&rig30, rig.to_toml_string()).unwrap();
    let rig32 = tmp.path().join("rig32.toml");
    std::fs::write(
        &rig32,
        magcal_core::rig::Rig::default_rig().to_toml_string(),
    )
    .unwrap();
    let (mut device, port) = super::support::start_device(&["--rate", "100", "--rig", s(&rig30)]);
    let o = Command::new(BIN)
        .args([
            "record",
            "--port",
            &port,
            "--rig",
            s(&rig32),
            "--seconds",
            "2",
        ])
        .arg("--out")
        .arg(tmp.path().join("x.csv"))
        .output()
        .unwrap();
    let _ = device.kill();
    let _ = device.wait();
    let stderr = text(&o.stderr);
    assert!(!o.status.success());
    assert!(
        stderr.contains("frames carry 30 sensors, the rig has 32"),
        "{stderr}"
    );
    assert!(!stderr.contains("damaged"), "{stderr}");
}

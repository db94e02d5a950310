//! Files: what magcal writes goes through the atomic path, reading never writes, outputs never clobber inputs.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use magcal_core::bundle::CalibrationBundle;

const BIN: &str = env!("CARGO_BIN_EXE_magcal");

fn magcal(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().expect("run magcal")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A small simulated session and its bundle, shared by the tests in this file.
fn fixture() -> &'static (tempfile::TempDir, PathBuf, PathBuf) {
    static FIXTURE: std::sync::OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> =
        std::sync::OnceLock::new();
    FIXTURE.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let session = tmp.path().join("s1");
        let o = magcal(&[
            "simulate",
            "--frames",
            "5",
            "--test-poses",
            "3",
            "--out",
            s(&session),
        ]);
        assert!(o.status.success(), "{}", text(&o.stderr));
        let bundle = tmp.path().join("b.toml");
        let o = magcal(&["fit", s(&session), "--out", s(&bundle)]);
        assert!(o.status.success(), "{}", text(&o.stderr));
        (tmp, session, bundle)
    })
}

/// Every file of a folder, by name (not its sub-folders: `fits/` is where `magcal fit`
/// keeps each fit of a session, by design; nor the session's lock file, which a writer like
/// `fit` takes and which may hold the record of a writer that was killed).
fn snapshot(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap())
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .filter(|e| e.file_name() != magcal_core::session_lock::LOCK_FILE)
        .map(|e| {
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect()
}

fn copy_session(to: &Path) {
    std::fs::create_dir(to).unwrap();
    for (name, bytes) in snapshot(&fixture().1) {
        std::fs::write(to.join(name), bytes).unwrap();
    }
}

/// Runs fit, health and evaluate on `session`; each must succeed and leave every file in it
/// byte for byte as it was (`fit` adds its fit to `fits/`, nothing else). Returns their stderr.
fn read_only_commands(session: &Path, out_dir: &Path) -> Vec<String> {
    let before = snapshot(session);
    let bundle = out_dir.join("refit.toml");
    let runs: [Vec<&str>; 3] = [
        vec!["fit", s(session), "--out", s(&bundle)],
        vec!["health", s(session), "--bundle", s(&fixture().2)],
        vec![
            "evaluate",
            "--bundle",
            s(&fixture().2),
            s(session),
            "--no-cross-validation",
            "--no-cramer-rao",
        ],
    ];
    let mut stderrs = Vec::new();
    for args in runs {
        let o = magcal(&args);
        let err = text(&o.stderr);
        assert!(o.status.success(), "{args:?}: {err}");
        assert!(snapshot(session) == before, "{args:?} changed {session:?}");
        stderrs.push(err);
    }
    stderrs
}

#[test]
fn a_last_row_without_its_newline_is_read_and_the_file_left_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path().join("t");
    copy_session(&t);
    // truncate -s -1 t/captures.csv: a complete row that only lacks its newline.
    let captures = t.join("captures.csv");
    let mut bytes = std::fs::read(&captures).unwrap();
    assert_eq!(bytes.pop(), Some(b'\n'));
    std::fs::write(&captures, &bytes).unwrap();
    for err in read_only_commands(&t, tmp.path()) {
        assert!(!err.contains("warning"), "{err}");
    }
    // The row was used: the fit saw the captures of the untouched session.
    let refit = CalibrationBundle::load(&tmp.path().join("refit.toml")).unwrap();
    let original = CalibrationBundle::load(&fixture().2).unwrap();
    assert_eq!(refit.input_digest, original.input_digest);
    assert!(refit.sensors == original.sensors, "the same fit");
}

#[test]
fn a_torn_last_line_is_reported_with_file_and_line_and_the_file_left_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path().join("t");
    copy_session(&t);
    let captures = t.join("captures.csv");
    let lines = std::fs::read_to_string(&captures).unwrap().lines().count();
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(&captures)
        .unwrap();
    f.write_all(b"pose,0.01,0.12,-0.03,0,0,1,5,3501").unwrap();
    drop(f);
    let journal = t.join("journal.csv");
    let journal_lines = std::fs::read_to_string(&journal).unwrap().lines().count();
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(&journal)
        .unwrap();
    f.write_all(b"104,5,capt").unwrap();
    drop(f);
    let want_captures = format!("captures.csv: line {}: incomplete last line", lines + 1);
    let want_journal = format!(
        "journal.csv: line {}: incomplete last line",
        journal_lines + 1
    );
    for err in read_only_commands(&t, tmp.path()) {
        assert!(err.contains(&want_captures), "{err}");
        assert!(err.contains(&want_journal), "{err}");
        assert!(err.contains("not changed"), "{err}");
        assert!(!err.contains("dropped"), "{err}");
    }
}

#[test]
fn a_bundle_write_cut_by_a_file_size_limit_keeps_the_previous_bundle() {
    let tmp = tempfile::tempdir().unwrap();
    let good = tmp.path().join("good.toml");
    std::fs::copy(&fixture().2, &good).unwrap();
    let before = std::fs::read(&good).unwrap();
    assert!(before.len() > 20 * 1024, "the bundle must exceed the limit");
    let o = Command::new("bash")
        .arg("-c")
        .arg(format!(
            "ulimit -f 20; exec {BIN} fit {} --out {}",
            s(&fixture().1),
            s(&good)
        ))
        .output()
        .unwrap();
    assert!(!o.status.success(), "{}", text(&o.stderr));
    assert_eq!(std::fs::read(&good).unwrap(), before);
    CalibrationBundle::load(&good).unwrap();
}

#[test]
fn simulate_refuses_a_folder_holding_session_files() {
    let tmp = tempfile::tempdir().unwrap();
    for files in [
        &["captures.csv", "journal.csv"][..],
        &["journal.csv"],
        &["truth.toml"],
        &["rig.toml"],
    ] {
        let dir = tmp.path().join(files[0]).with_extension("d");
        std::fs::create_dir(&dir).unwrap();
        for f in files {
            std::fs::write(dir.join(f), "keep me\n").unwrap();
        }
        let before = snapshot(&dir);
        let o = magcal(&[
            "simulate",
            "--frames",
            "2",
            "--test-poses",
            "0",
            "--out",
            s(&dir),
        ]);
        assert!(!o.status.success());
        let err = text(&o.stderr);
        assert!(
            err.contains(files[0]) && err.contains("already exists"),
            "{err}"
        );
        assert!(snapshot(&dir) == before, "{files:?}: the folder changed");
    }
}

#[test]
fn simulate_bounds_its_counts_at_parse_time() {
    for (flag, value, limit) in [
        ("--test-poses", "10001", "0..=10000"),
        ("--frames", "0", "1..=100000"),
    ] {
        let o = magcal(&["simulate", flag, value, "--out", "/nonexistent/x"]);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}");
        let err = text(&o.stderr);
        assert!(err.contains(limit), "{flag}: {err}");
    }
}

#[test]
fn write_errors_name_the_file_and_print_the_os_error_once() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    // A folder inside a regular file cannot be created.
    let o = magcal(&["simulate", "--frames", "2", "--out", s(&file.join("s"))]);
    assert!(!o.status.success());
    let err = text(&o.stderr);
    assert!(err.contains("a-file"), "{err}");
    assert_eq!(err.matches("os error").count(), 1, "{err}");
}

#[test]
fn an_output_that_names_an_input_is_refused_and_the_input_kept() {
    let (_tmp, session, bundle) = fixture();
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path().join("t");
    copy_session(&t);
    let before = snapshot(&t);
    let o = magcal(&["fit", s(&t), "--out", s(&t.join("captures.csv"))]);
    assert!(!o.status.success());
    assert!(text(&o.stderr).contains("refusing to write an output over one of the inputs"));
    assert!(snapshot(&t) == before, "captures.csv kept");
    // locate --out over its own frames or bundle.
    let frames = t.join("captures.csv");
    for out in [&frames, bundle] {
        let o = magcal(&[
            "locate",
            "--bundle",
            s(bundle),
            "--frames",
            s(&frames),
            "--out",
            s(out),
        ]);
        assert!(!o.status.success(), "locate --out {out:?}");
        assert!(text(&o.stderr).contains("refusing"), "{}", text(&o.stderr));
    }
    assert!(snapshot(&t) == before);
    assert!(CalibrationBundle::load(bundle).is_ok());
    let _ = session;
}

#[test]
fn locate_writes_its_output_whole_or_not_at_all() {
    let (_tmp, session, bundle) = fixture();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("fixes.csv");
    std::fs::write(&out, "previous\n").unwrap();
    // Nothing locatable (every row unusable): the previous file stays.
    let bad = tmp.path().join("bad.csv");
    let header = std::fs::read_to_string(session.join("captures.csv"))
        .unwrap()
        .lines()
        .next()
        .unwrap()
        .to_string();
    let cells = header.split(',').count();
    let row = format!("pose,0.0,0.1,0.0,0,1,0,5{}", ",nan".repeat(cells - 8));
    std::fs::write(&bad, format!("{header}\n{row}\n")).unwrap();
    let o = magcal(&[
        "locate",
        "--bundle",
        s(bundle),
        "--frames",
        s(&bad),
        "--out",
        s(&out),
    ]);
    assert!(!o.status.success(), "{}", text(&o.stderr));
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "previous\n");
    // A good run replaces it whole.
    let o = magcal(&[
        "locate",
        "--bundle",
        s(bundle),
        "--frames",
        s(&session.join("captures.csv")),
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let written = std::fs::read_to_string(&out).unwrap();
    assert!(written.starts_with("x_m,y_m,z_m"), "{written}");
    let names: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.contains(".tmp")), "{names:?}");
}

//! A full disk never tears a file in the middle (a failed append is undone, the
//! next one is a clean row), a damaged line is named with what to do, and `magcal simulate`
//! leaves no half session when killed and never mixes the rows of two runs on one folder.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::{Session, SessionMeta};
use magcal_core::simulator::{SimConfig, SimulatedSession, simulate_session};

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

fn simulated() -> (Rig, Protocol, SimulatedSession) {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        frames_per_step: Some(5),
        test_poses: 0,
        ..SimConfig::default()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    (rig, protocol, simulated)
}

/// Set in the child process of the full-disk test: `LIMIT_BYTES SESSION_DIR`.
const FULL_DISK_CHILD: &str = "MAGCAL_TEST_FULL_DISK_CHILD";
/// Captures written before the child runs out of room.
const BEFORE_FULL: usize = 10;

/// A real process under a file-size limit (RLIMIT_FSIZE, SIGXFSZ ignored: write() fails with
/// EFBIG once a file would grow past it, after writing what fits, as a full disk does).
#[test]
fn a_full_disk_leaves_whole_rows_and_the_next_capture_is_a_clean_row() {
    if let Ok(spec) = std::env::var(FULL_DISK_CHILD) {
        full_disk_child(&spec);
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("full");
    let (rig, protocol, simulated) = simulated();
    let mut session = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
    let captures = dir.join("captures.csv");
    let header_bytes = std::fs::metadata(&captures).unwrap().len();
    for (capture, step) in simulated.captures.captures.iter().zip(&simulated.steps) {
        if session.all_rows().captures.len() == BEFORE_FULL {
            break;
        }
        session.append_capture(*step, capture.clone()).unwrap();
    }
    drop(session);
    let full_bytes = std::fs::metadata(&captures).unwrap().len();
    let row_bytes = (full_bytes - header_bytes) / BEFORE_FULL as u64;
    // One more row fits; the next one is cut off in its middle.
    let limit = full_bytes + row_bytes * 3 / 2;
    let child = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "disk::a_full_disk_leaves_whole_rows_and_the_next_capture_is_a_clean_row",
            "--nocapture",
            "--test-threads",
            "1",
        ])
        .env(FULL_DISK_CHILD, format!("{limit} {}", dir.display()))
        .output()
        .unwrap();
    let child_out = format!("{}{}", text(&child.stdout), text(&child.stderr));
    assert!(child.status.success(), "{child_out}");
    assert!(
        child_out.contains("not saved after 1: ") && child_out.contains("disk full"),
        "{child_out}"
    );

    // The file ends in its last complete row: the failed appends were taken back.
    let bytes = std::fs::read(&captures).unwrap();
    assert!(bytes.len() as u64 <= limit);
    assert_eq!(bytes.last(), Some(&b'\n'), "a fragment was left at the end");
    let mut session = Session::open(&dir).unwrap();
    assert!(session.warnings.is_empty(), "{:?}", session.warnings);
    assert_eq!(session.all_rows().captures.len(), BEFORE_FULL + 1);
    assert_eq!(session.journal().len(), BEFORE_FULL + 1);

    // Room again: the rest are clean rows, and the session fits.
    for (capture, step) in simulated
        .captures
        .captures
        .iter()
        .zip(&simulated.steps)
        .skip(BEFORE_FULL + 1)
    {
        session.append_capture(*step, capture.clone()).unwrap();
    }
    let session = Session::open(&dir).unwrap();
    assert!(session.warnings.is_empty(), "{:?}", session.warnings);
    assert_eq!(session.next_missing_step(), None);
    let bundle = tmp.path().join("b.toml");
    let o = magcal(&["fit", s(&dir), "--out", s(&bundle)]);
    assert!(o.status.success(), "{}", text(&o.stderr));
}

/// The child: under the limit, appends the captures after the first `BEFORE_FULL` until one
/// fails, then tries that one again (still no room).
fn full_disk_child(spec: &str) {
    let (limit, dir) = spec.split_once(' ').unwrap();
    let limit: libc::rlim_t = limit.parse().unwrap();
    // SAFETY: plain system calls on this process's own signal disposition and limits.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
        let rlimit = libc::rlimit {
            rlim_cur: limit,
            rlim_max: limit,
        };
        assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &rlimit), 0);
    }
    let (_, _, simulated) = simulated();
    let mut session = Session::open(Path::new(dir)).unwrap();
    let mut saved = 0;
    for (capture, step) in simulated
        .captures
        .captures
        .iter()
        .zip(&simulated.steps)
        .skip(BEFORE_FULL)
    {
        match session.append_capture(*step, capture.clone()) {
            Ok(_) => saved += 1,
            Err(e) => {
                println!("not saved after {saved}: {e}");
                assert!(e.is_disk_full(), "{e}");
                let again = session.append_capture(*step, capture.clone()).unwrap_err();
                assert!(again.is_disk_full(), "{again}");
                return;
            }
        }
    }
    panic!("every append fit under a {limit}-byte limit");
}

#[test]
fn fit_names_a_damaged_line_and_says_to_repair() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    let o = magcal(&[
        "simulate",
        "--frames",
        "2",
        "--test-poses",
        "0",
        "--out",
        s(&dir),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let captures = dir.join("captures.csv");
    let damaged: String = std::fs::read_to_string(&captures)
        .unwrap()
        .lines()
        .enumerate()
        .map(|(i, l)| format!("{}\n", if i == 9 { "pose,0.01,0.1" } else { l }))
        .collect();
    std::fs::write(&captures, &damaged).unwrap();
    let bundle = tmp.path().join("b.toml");
    let o = magcal(&["fit", s(&dir), "--out", s(&bundle)]);
    assert!(!o.status.success());
    let err = text(&o.stderr);
    assert!(
        err.contains("captures.csv: line 10") && err.contains("repair the session"),
        "{err}"
    );
    assert!(!bundle.exists());
    assert_eq!(std::fs::read_to_string(&captures).unwrap(), damaged);
}

/// Every file under `dir` whose name marks it as temporary or partial.
fn leftovers(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name.contains(".tmp-") || name.contains(".partial-") {
            out.push(path.clone());
        }
        if path.is_dir() {
            out.extend(leftovers(&path));
        }
    }
    out
}

fn simulate_args<'a>(seed: &'a str, test_poses: &'a str, out: &'a Path) -> Vec<&'a str> {
    vec![
        "simulate",
        "--frames",
        "1",
        "--seed",
        seed,
        "--test-poses",
        test_poses,
        "--out",
        s(out),
    ]
}

#[test]
fn simulates_started_together_on_one_folder_never_mix_their_rows() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("x");
    let seeds = ["1", "2", "3"];
    let children: Vec<_> = seeds
        .iter()
        .map(|seed| {
            Command::new(BIN)
                .args(simulate_args(seed, "300", &out))
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let results: Vec<Output> = children
        .into_iter()
        .map(|c| c.wait_with_output().unwrap())
        .collect();
    let winners: Vec<&str> = seeds
        .iter()
        .zip(&results)
        .filter(|(_, o)| o.status.success())
        .map(|(seed, _)| *seed)
        .collect();
    assert_eq!(winners.len(), 1, "{winners:?}");
    for o in results.iter().filter(|o| !o.status.success()) {
        let err = text(&o.stderr);
        assert!(err.contains("already exists"), "{err}");
    }
    // The folder holds the winner's session as it writes it alone: no row of another run.
    let alone = tmp.path().join("alone");
    let o = magcal(&simulate_args(winners[0], "300", &alone));
    assert!(o.status.success(), "{}", text(&o.stderr));
    let captures = std::fs::read(out.join("captures.csv")).unwrap();
    assert!(
        captures == std::fs::read(alone.join("captures.csv")).unwrap(),
        "the rows of several runs"
    );
    let session = Session::open(&out).unwrap();
    assert!(session.warnings.is_empty(), "{:?}", session.warnings);
    assert_eq!(
        session.journal().len(),
        Session::open(&alone).unwrap().journal().len()
    );
    assert!(
        leftovers(tmp.path()).is_empty(),
        "{:?}",
        leftovers(tmp.path())
    );
}

/// Newlines in `path` (0 when it does not exist).
fn lines_in(path: &Path) -> usize {
    std::fs::read(path).map_or(0, |b| b.iter().filter(|&&c| c == b'\n').count())
}

#[test]
fn a_simulate_killed_mid_run_leaves_no_half_session() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("k");
    let test_poses = 10_000;
    let mut child = Command::new(BIN)
        .args(simulate_args("1", &test_poses.to_string(), &out))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Wherever it writes its rows, kill it once it has written some.
    let partial = tmp.path().join(format!(".k.partial-{}", child.id()));
    let watched = [partial.join("captures.csv"), out.join("captures.csv")];
    let mut killed = false;
    while child.try_wait().unwrap().is_none() {
        if watched.iter().any(|p| lines_in(p) > 50) {
            child.kill().unwrap();
            killed = true;
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    child.wait().unwrap();
    let expected_rows = Protocol::default_protocol().steps.len() + test_poses;
    if out.exists() {
        // It finished before the kill: the whole session.
        let session = Session::open(&out).unwrap();
        assert_eq!(
            session.all_rows().captures.len(),
            expected_rows,
            "half a session"
        );
        return;
    }
    assert!(killed);
    // The next run on the same folder cleans up after the killed one.
    let o = magcal(&simulate_args("1", "0", &out));
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(Session::open(&out).unwrap().warnings.is_empty());
    assert!(
        leftovers(tmp.path()).is_empty(),
        "{:?}",
        leftovers(tmp.path())
    );
}

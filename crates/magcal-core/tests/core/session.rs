//! The session folder on disk (SPEC §13): captures and journal persist and resume, torn and
//! unterminated lines are repaired, I/O errors name their file. Captured with the simulator,
//! which sits above the session (it writes sessions), so these live outside the session module.

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};

use magcal_core::captures::{self, Capture};
use magcal_core::exclusions::SuggestedExclusions;
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::session::*;
use magcal_core::simulator::{SimConfig, VirtualRig};

fn setup() -> (tempfile::TempDir, Rig, Protocol, VirtualRig) {
    let dir = tempfile::tempdir().unwrap();
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let vr = VirtualRig::new(rig.clone(), SimConfig::default());
    (dir, rig, protocol, vr)
}

#[test]
fn captures_persist_and_resume_at_first_missing_step() {
    let (tmp, rig, protocol, mut vr) = setup();
    let dir = tmp.path().join("s1");
    let meta = SessionMeta {
        name: "s1".into(),
        operator: "op".into(),
        ..Default::default()
    };
    let mut s = Session::create(&dir, meta, &rig, &protocol).unwrap();
    assert!(Session::create(&dir, SessionMeta::default(), &rig, &protocol).is_err());
    for step in 0..4 {
        let st = &protocol.steps[step];
        vr.place_magnet(st.pose);
        s.append_capture(Some(step), vr.capture(st.kind, st.pose, 3))
            .unwrap();
    }
    s.skip_step(4).unwrap();
    // Redo step 2: the newer row wins.
    let st = &protocol.steps[2];
    let redo = vr.capture(st.kind, st.pose, 3);
    s.append_capture(Some(2), redo.clone()).unwrap();
    drop(s);

    let s = Session::open(&dir).unwrap();
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    assert_eq!(s.meta.operator, "op");
    assert_eq!(s.all_rows().captures.len(), 5);
    assert_eq!(s.next_missing_step(), Some(5));
    let states = s.step_states();
    assert_eq!(states[2], StepState::Captured { row: 4 });
    assert_eq!(states[4], StepState::Skipped);
    let eff = s.effective_captures();
    assert_eq!(eff.captures.len(), 4);
    // Loads back exactly what was written (4-decimal CSV precision).
    for (a, b) in eff.captures[2].mean_counts.iter().zip(&redo.mean_counts) {
        assert!((a - b).abs() < 1e-4);
    }
}

#[test]
fn a_freehand_step_keeps_every_frame_filed_under_it() {
    let (tmp, rig, _, mut vr) = setup();
    let protocol = Protocol::freehand(magcal_core::protocol::FreehandSettings::default()).unwrap();
    let dir = tmp.path().join("hand");
    let mut s = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
    vr.place_magnet(None);
    s.append_capture(Some(0), vr.capture(StepKind::Baseline, None, 3))
        .unwrap();
    let mut frames = Vec::new();
    for i in 0..5 {
        vr.set_true_pose(Some(magcal_core::physics::MagnetPose::new(
            nalgebra::Vector3::new(0.01 * i as f64, 0.15, 0.0),
            nalgebra::Vector3::x(),
        )));
        let mut c = vr.capture(StepKind::Freehand, None, 1);
        c.std_counts = None;
        frames.push(c.clone());
        // Filed as it is kept: a crash loses at most the frame in progress.
        s.append_capture(Some(1), c).unwrap();
    }
    drop(s);
    let s = Session::open(&dir).unwrap();
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    assert_eq!(s.next_missing_step(), Some(2));
    let eff = s.effective_captures();
    let kinds: Vec<StepKind> = eff.captures.iter().map(|c| c.kind).collect();
    assert_eq!(kinds[0], StepKind::Baseline);
    assert_eq!(kinds[1..], [StepKind::Freehand; 5]);
    for (a, b) in eff.captures[1..].iter().zip(&frames) {
        assert!(a.pose.is_none());
        assert!((a.mean_counts[0] - b.mean_counts[0]).abs() < 1e-4);
    }
}

/// SPEC §13.1, digest: the handle that captured (means as measured, unrounded), a reopen and
/// another process's open all build the same fit input, so they agree on its digest.
#[test]
fn the_input_digest_is_the_files_whoever_computes_it() {
    let (tmp, rig, protocol, _) = setup();
    let dir = tmp.path().join("digest");
    let config = SimConfig {
        seed: 4,
        // Means of 7 frames of whole counts: sevenths, which 4 decimals round.
        frames_per_step: Some(7),
        test_poses: 2,
        ..SimConfig::default()
    };
    let simulated = magcal_core::simulator::simulate_session(&rig, &protocol, &config);
    let mut s = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
    simulated.append_to(&mut s).unwrap();
    // Means of frames are not what 4 decimals hold: the file rounds them.
    let measured = &simulated.captures.captures[0].mean_counts;
    assert!(
        measured
            .iter()
            .any(|v| format!("{v:.4}").parse::<f64>().unwrap() != *v),
        "the test needs means the file rounds"
    );
    let mut exclusions = SuggestedExclusions::default();
    exclusions
        .items
        .push(magcal_core::exclusions::SuggestedExclusion {
            target: magcal_core::exclusions::ExclusionTarget::Sensor {
                id: rig.sensors[3].id,
            },
            reason: "moved".into(),
        });
    s.set_exclusions(exclusions).unwrap();
    let here = s.input_digest().unwrap();
    let reopened = Session::open(&dir).unwrap();
    assert_eq!(reopened.input_digest().unwrap(), here);
    assert_eq!(
        reopened.fit_input(true).unwrap().input.digest_hex(),
        here,
        "the one digest is the fit input's"
    );
    assert_eq!(
        s.effective_captures().captures,
        reopened.effective_captures().captures,
        "kept as written"
    );
}

#[test]
fn captures_are_stamped_with_their_time_unless_the_file_predates_it() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, protocol, mut vr) = one_capture(&tmp, "timed");
    let text = std::fs::read_to_string(dir.join(CAPTURES_FILE)).unwrap();
    assert!(text.lines().next().unwrap().contains(",t_s,"));
    let mut s = Session::open(&dir).unwrap();
    let first = s.all_rows().captures[0].t_s.expect("stamped");
    assert!((0.0..60.0).contains(&first), "{first}");
    // A time the capture brings (the simulator's clock) is kept.
    let st = &protocol.steps[1];
    let mut c = vr.capture(st.kind, st.pose, 2);
    c.t_s = Some(1234.5);
    s.append_capture(Some(1), c).unwrap();
    let s = Session::open(&dir).unwrap();
    assert_eq!(s.all_rows().captures[1].t_s, Some(1234.5));

    // A session written before `t_s`: its header has no such column, and appends match it.
    let old = tmp.path().join("old");
    let (_, rig, protocol, mut vr) = setup();
    drop(Session::create(&old, SessionMeta::default(), &rig, &protocol).unwrap());
    let header = captures::header_for(
        rig.sensor_count(),
        captures::Columns {
            std: true,
            time: false,
        },
    );
    std::fs::write(old.join(CAPTURES_FILE), format!("{header}\n")).unwrap();
    let mut s = Session::open(&old).unwrap();
    s.append_capture(Some(0), vr.capture(StepKind::Baseline, None, 2))
        .unwrap();
    let s = Session::open(&old).unwrap();
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    assert_eq!(s.all_rows().captures.len(), 1);
    assert_eq!(s.all_rows().captures[0].t_s, None);
}

fn append_bytes(path: &Path, bytes: &[u8]) {
    let mut f = OpenOptions::new().append(true).open(path).unwrap();
    f.write_all(bytes).unwrap();
}

/// A session with one baseline capture (step 0), closed.
fn one_capture(tmp: &tempfile::TempDir, name: &str) -> (PathBuf, Protocol, VirtualRig) {
    let (_, rig, protocol, mut vr) = setup();
    let dir = tmp.path().join(name);
    let mut s = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
    s.append_capture(Some(0), vr.capture(StepKind::Baseline, None, 2))
        .unwrap();
    (dir, protocol, vr)
}

#[test]
fn torn_last_line_is_left_in_the_file_and_appends_wait_for_a_repair() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, protocol, mut vr) = one_capture(&tmp, "torn");
    let captures = dir.join(CAPTURES_FILE);
    append_bytes(&captures, b"pose,0.1,0.2,0.3,1,0,0,5,35000.1,3500");
    let before = std::fs::read(&captures).unwrap();

    let mut s = Session::open(&dir).unwrap();
    assert_eq!(std::fs::read(&captures).unwrap(), before, "open wrote");
    assert_eq!(s.all_rows().captures.len(), 1);
    assert_eq!(s.torn.len(), 1, "{:?}", s.torn);
    let torn = &s.torn[0];
    assert_eq!((torn.path.as_path(), torn.line), (captures.as_path(), 3));
    assert_eq!(torn.bytes, 37);
    assert_eq!(torn.offset as usize + torn.bytes, before.len());
    assert_eq!(s.warnings.len(), 1, "{:?}", s.warnings);
    assert!(
        s.warnings[0].contains("captures.csv: line 3"),
        "{}",
        s.warnings[0]
    );

    let st = &protocol.steps[1];
    vr.place_magnet(st.pose);
    let capture = vr.capture(st.kind, st.pose, 2);
    let err = s.append_capture(Some(1), capture.clone()).unwrap_err();
    assert!(
        matches!(err, SessionError::TornLine { line: 3, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("repair"), "{err}");
    assert!(s.skip_step(1).is_ok(), "the journal is not torn");
    assert_eq!(std::fs::read(&captures).unwrap(), before);

    let backups = s.repair().unwrap();
    assert_eq!(backups.len(), 1);
    let backup_name = backups[0]
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    assert!(
        backup_name.starts_with("captures.csv.bak-"),
        "{backup_name}"
    );
    assert_eq!(std::fs::read(&backups[0]).unwrap(), before);
    assert_eq!(
        std::fs::read(&captures).unwrap(),
        &before[..torn_offset(&before)]
    );
    assert!(s.torn.is_empty() && s.warnings.is_empty());
    assert!(s.repair().unwrap().is_empty(), "nothing left to repair");
    s.append_capture(Some(1), capture).unwrap();
    let s = Session::open(&dir).unwrap();
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    assert_eq!(s.all_rows().captures.len(), 2);
    assert_eq!(s.next_missing_step(), Some(2));
}

fn torn_offset(bytes: &[u8]) -> usize {
    bytes.iter().rposition(|&b| b == b'\n').unwrap() + 1
}

#[test]
fn complete_last_lines_without_newline_are_kept_and_the_next_append_ends_them() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, protocol, mut vr) = one_capture(&tmp, "unterminated");
    let mut originals = Vec::new();
    for name in [CAPTURES_FILE, JOURNAL_FILE] {
        let path = dir.join(name);
        let mut bytes = std::fs::read(&path).unwrap();
        assert_eq!(bytes.pop(), Some(b'\n'));
        std::fs::write(&path, &bytes).unwrap();
        originals.push((path, bytes));
    }
    let mut s = Session::open(&dir).unwrap();
    for (path, bytes) in &originals {
        assert_eq!(&std::fs::read(path).unwrap(), bytes, "open wrote {path:?}");
    }
    assert!(
        s.warnings.is_empty() && s.torn.is_empty(),
        "{:?}",
        s.warnings
    );
    assert_eq!(s.all_rows().captures.len(), 1);
    assert_eq!(s.journal().len(), 1);
    assert_eq!(s.next_missing_step(), Some(1));

    let st = &protocol.steps[1];
    vr.place_magnet(st.pose);
    s.append_capture(Some(1), vr.capture(st.kind, st.pose, 2))
        .unwrap();
    for (path, bytes) in &originals {
        let now = std::fs::read(path).unwrap();
        assert_eq!(&now[..bytes.len()], &bytes[..]);
        assert_eq!(now[bytes.len()], b'\n', "{path:?}: newline written first");
        assert!(now.ends_with(b"\n"));
    }
    let s = Session::open(&dir).unwrap();
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    assert_eq!(s.all_rows().captures.len(), 2);
    assert_eq!(s.journal().len(), 2);
    assert_eq!(s.next_missing_step(), Some(2));
}

#[test]
fn torn_journal_entry_is_reported_and_repaired() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, _, mut vr) = one_capture(&tmp, "journal");
    let journal = dir.join(JOURNAL_FILE);
    // Cut inside the time: the entry's fields parse but its time does not.
    append_bytes(&journal, b"0,0,capture,2026-12-16T08:21:33.1");
    let before = std::fs::read(&journal).unwrap();
    let mut s = Session::open(&dir).unwrap();
    assert_eq!(std::fs::read(&journal).unwrap(), before);
    assert_eq!(s.torn.len(), 1);
    assert_eq!(s.torn[0].line, 3);
    assert!(
        s.warnings[0].contains("journal.csv: line 3"),
        "{:?}",
        s.warnings
    );
    assert_eq!(s.journal().len(), 1);
    let capture = vr.capture(StepKind::Baseline, None, 2);
    let err = s.append_capture(None, capture.clone()).unwrap_err();
    assert!(err.to_string().contains("journal.csv: line 3"), "{err}");
    // The file changed since: the repair refuses rather than cut someone else's line.
    append_bytes(&journal, b"\n");
    assert!(matches!(s.repair(), Err(SessionError::Changed { .. })));
    std::fs::write(&journal, &before).unwrap();
    s.repair().unwrap();
    s.append_capture(None, capture).unwrap();
    let s = Session::open(&dir).unwrap();
    assert!(
        s.warnings.is_empty() && s.torn.is_empty(),
        "{:?}",
        s.warnings
    );
    assert_eq!(s.all_rows().captures.len(), 2);
}

#[test]
fn a_torn_journal_header_is_repaired_to_the_header() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, _, mut vr) = one_capture(&tmp, "header");
    let journal = dir.join(JOURNAL_FILE);
    std::fs::write(&journal, "row,st").unwrap();
    let mut s = Session::open(&dir).unwrap();
    assert_eq!(s.torn.len(), 1);
    assert_eq!((s.torn[0].line, s.torn[0].offset), (1, 0));
    s.repair().unwrap();
    // The journal's header line as written to a new session.
    assert_eq!(
        std::fs::read_to_string(&journal).unwrap(),
        "row,step,action,time\n"
    );
    s.append_capture(Some(0), vr.capture(StepKind::Baseline, None, 2))
        .unwrap();
    let s = Session::open(&dir).unwrap();
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    assert_eq!(s.journal().len(), 1);
    assert_eq!(s.step_states()[0], StepState::Captured { row: 1 });
}

#[test]
fn create_refuses_a_folder_holding_session_files() {
    let (tmp, rig, protocol, _) = setup();
    for name in [CAPTURES_FILE, JOURNAL_FILE, "truth.toml", "raw"] {
        let dir = tmp.path().join(format!("with-{name}"));
        std::fs::create_dir(&dir).unwrap();
        std::fs::write(dir.join(name), "keep me").unwrap();
        let err = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap_err();
        assert!(matches!(err, SessionError::WouldOverwrite { .. }), "{err}");
        assert!(err.to_string().contains(name), "{err}");
        assert_eq!(std::fs::read_to_string(dir.join(name)).unwrap(), "keep me");
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "{name}");
    }
    // Unrelated files are fine.
    let dir = tmp.path().join("notes");
    std::fs::create_dir(&dir).unwrap();
    std::fs::write(dir.join("README.txt"), "x").unwrap();
    Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
}

#[test]
fn rows_without_journal_are_matched_by_pose() {
    let (tmp, rig, protocol, mut vr) = setup();
    let dir = tmp.path().join("nojournal");
    let mut s = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
    for step in 0..3 {
        let st = &protocol.steps[step];
        s.append_capture(None, vr.capture(st.kind, st.pose, 2))
            .unwrap();
    }
    let s = Session::open(&dir).unwrap();
    assert_eq!(s.next_missing_step(), Some(3));
}

#[test]
fn io_errors_name_the_file_and_carry_the_os_text_once() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, _, _) = one_capture(&tmp, "missing");
    std::fs::remove_file(dir.join(CAPTURES_FILE)).unwrap();
    let err = Session::open(&dir).unwrap_err();
    assert!(std::error::Error::source(&err).is_none(), "{err:?}");
    let text = err.to_string();
    assert!(text.contains("captures.csv"), "{text}");
    assert_eq!(text.matches("os error").count(), 1, "{text}");
}

#[test]
fn opening_a_non_session_names_the_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let err = Session::open(tmp.path()).unwrap_err().to_string();
    assert!(err.contains("not a session folder"), "{err}");
}

/// Points `path` at /dev/full (writes fail with ENOSPC, as on a full disk) and returns its
/// bytes, to put back with [`restore`].
fn make_full(path: &Path) -> Vec<u8> {
    let bytes = std::fs::read(path).unwrap();
    std::fs::remove_file(path).unwrap();
    std::os::unix::fs::symlink("/dev/full", path).unwrap();
    bytes
}

fn restore(path: &Path, bytes: &[u8]) {
    std::fs::remove_file(path).unwrap();
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn a_full_disk_saves_nothing_and_keeps_both_files_consistent() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, protocol, mut vr) = one_capture(&tmp, "full");
    let captures = dir.join(CAPTURES_FILE);
    let journal = dir.join(JOURNAL_FILE);
    let captures_before = std::fs::read(&captures).unwrap();
    let mut s = Session::open(&dir).unwrap();
    let st = &protocol.steps[1];
    vr.place_magnet(st.pose);
    let capture = vr.capture(st.kind, st.pose, 2);

    // The captures file is full.
    let saved = make_full(&captures);
    let err = s.append_capture(Some(1), capture.clone()).unwrap_err();
    restore(&captures, &saved);
    assert!(err.is_disk_full(), "{err}");
    assert!(matches!(err, SessionError::AppendFailed { .. }), "{err}");
    assert!(err.to_string().contains("disk full"), "{err}");
    assert_eq!(s.all_rows().captures.len(), 1);

    // The row is written, its journal entry is not: the row is taken back.
    let journal_before = make_full(&journal);
    let err = s.append_capture(Some(1), capture.clone()).unwrap_err();
    restore(&journal, &journal_before);
    assert!(err.is_disk_full(), "{err}");
    assert!(err.to_string().contains("journal.csv"), "{err}");
    assert_eq!(std::fs::read(&captures).unwrap(), captures_before);
    assert_eq!(s.all_rows().captures.len(), 1);
    assert_eq!(s.journal().len(), 1);

    // Room again: the same capture is saved as the next row, under its step.
    assert_eq!(s.append_capture(Some(1), capture).unwrap(), 1);
    let s = Session::open(&dir).unwrap();
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    assert_eq!(s.all_rows().captures.len(), 2);
    assert_eq!(s.journal().len(), 2);
    assert_eq!(s.step_states()[1], StepState::Captured { row: 1 });
}

/// A session with steps 0–4 captured and step 1 redone (rows 0–5; step 1's latest is row 5).
fn six_rows(tmp: &tempfile::TempDir) -> (PathBuf, Session) {
    let (dir, protocol, mut vr) = one_capture(tmp, "six");
    let mut s = Session::open(&dir).unwrap();
    for step in [1, 2, 3, 4, 1] {
        let st = &protocol.steps[step];
        vr.place_magnet(st.pose);
        s.append_capture(Some(step), vr.capture(st.kind, st.pose, 2))
            .unwrap();
    }
    (dir, s)
}

/// `text` with line `line` (1-based) replaced by `with`.
fn replace_line(text: &str, line: usize, with: &str) -> String {
    text.lines()
        .enumerate()
        .map(|(i, l)| format!("{}\n", if i + 1 == line { with } else { l }))
        .collect()
}

#[test]
fn a_damaged_middle_row_is_left_out_and_the_repair_keeps_the_journal_pointing_right() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, before) = six_rows(&tmp);
    let captures = dir.join(CAPTURES_FILE);
    let journal = dir.join(JOURNAL_FILE);
    let text = std::fs::read_to_string(&captures).unwrap();
    // Row 2 (step 2, line 4): a fragment with the next row glued on, as a full disk left it.
    let row2 = text.lines().nth(3).unwrap();
    let glued = format!("{}{}", &row2[..20], text.lines().nth(4).unwrap());
    let damaged_text = replace_line(&text, 4, &glued);
    std::fs::write(&captures, &damaged_text).unwrap();
    let journal_before = std::fs::read(&journal).unwrap();

    let mut s = Session::open(&dir).unwrap();
    assert_eq!(std::fs::read_to_string(&captures).unwrap(), damaged_text);
    assert_eq!(s.damaged.len(), 1, "{:?}", s.damaged);
    assert_eq!(s.damaged[0].line, 4);
    assert!(s.needs_repair() && s.torn.is_empty());
    assert!(
        s.warnings
            .iter()
            .any(|w| w.contains("captures.csv: line 4: damaged")),
        "{:?}",
        s.warnings
    );
    assert_eq!(s.all_rows().captures.len(), 5);
    // The journal still points at the right rows: step 3 is file row 3, now row 2; step 1's
    // redo is file row 5, now row 4; step 2's row is the damaged one: pending.
    let states = s.step_states();
    assert_eq!(states[2], StepState::Pending);
    assert_eq!(states[3], StepState::Captured { row: 2 });
    assert_eq!(states[1], StepState::Captured { row: 4 });
    let same = |a: &Capture, b: &Capture| {
        a.mean_counts
            .iter()
            .zip(&b.mean_counts)
            .all(|(x, y)| (x - y).abs() < 1e-9)
    };
    assert!(same(
        &s.all_rows().captures[2],
        &before.all_rows().captures[3]
    ));
    assert!(same(
        &s.all_rows().captures[4],
        &before.all_rows().captures[5]
    ));
    // Nothing is appended, and nothing fitted, until the repair.
    let capture = before.all_rows().captures[2].clone();
    let err = s.append_capture(Some(2), capture.clone()).unwrap_err();
    assert!(
        matches!(err, SessionError::Damaged { line: 4, .. }),
        "{err}"
    );
    let err = s.fit_input(true).unwrap_err().to_string();
    assert!(
        err.contains("captures.csv: line 4") && err.contains("repair"),
        "{err}"
    );

    // Temporary files of atomic writes: one of a process that is gone (killed mid-write),
    // cleaned by the repair, and one in use by this process, left alone.
    // Named as today (`-RANDOM` after the process id) and as an older version did.
    let stale = dir.join(format!(".exclusions.toml.tmp-{}-Ab3xYz", i32::MAX));
    let stale_old = dir.join(format!(".journal.csv.tmp-{}", i32::MAX));
    let in_use = dir.join(format!(
        ".exclusions.toml.tmp-{}-Qw9rTy",
        std::process::id()
    ));
    std::fs::write(&stale, "x").unwrap();
    std::fs::write(&stale_old, "x").unwrap();
    std::fs::write(&in_use, "x").unwrap();
    let backups = s.repair().unwrap();
    assert!(!stale.exists() && !stale_old.exists() && in_use.exists());
    assert_eq!(backups.len(), 2, "{backups:?}");
    assert_eq!(std::fs::read_to_string(&backups[0]).unwrap(), damaged_text);
    assert_eq!(std::fs::read(&backups[1]).unwrap(), journal_before);
    let kept: String = text
        .lines()
        .enumerate()
        .filter(|(i, _)| *i != 3)
        .map(|(_, l)| format!("{l}\n"))
        .collect();
    assert_eq!(std::fs::read_to_string(&captures).unwrap(), kept);
    assert!(
        !s.needs_repair() && s.warnings.is_empty(),
        "{:?}",
        s.warnings
    );
    assert!(!dir.join(JOURNAL_REPAIR_FILE).exists());

    let reopened = Session::open(&dir).unwrap();
    assert!(reopened.warnings.is_empty(), "{:?}", reopened.warnings);
    assert_eq!(reopened.step_states(), states);
    assert_eq!(reopened.journal(), s.journal());
    // Step 2 again, as the next row.
    assert_eq!(s.append_capture(Some(2), capture).unwrap(), 5);
    let reopened = Session::open(&dir).unwrap();
    assert!(reopened.warnings.is_empty(), "{:?}", reopened.warnings);
    assert_eq!(reopened.step_states()[2], StepState::Captured { row: 5 });
    assert_eq!(reopened.step_states()[3], StepState::Captured { row: 2 });
    assert_eq!(reopened.next_missing_step(), Some(5));
}

#[test]
fn a_repair_cut_short_leaves_files_that_agree() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, _) = six_rows(&tmp);
    let captures = dir.join(CAPTURES_FILE);
    let journal = dir.join(JOURNAL_FILE);
    let text = std::fs::read_to_string(&captures).unwrap();
    std::fs::write(&captures, replace_line(&text, 3, "pose,not,a,row")).unwrap();
    let damaged = std::fs::read(&captures).unwrap();
    let old_journal = std::fs::read(&journal).unwrap();
    let mut s = Session::open(&dir).unwrap();
    let states = s.step_states();
    s.repair().unwrap();
    let (new_captures, new_journal) = (
        std::fs::read(&captures).unwrap(),
        std::fs::read(&journal).unwrap(),
    );
    let pending = dir.join(JOURNAL_REPAIR_FILE);

    // Cut after the pending journal: the captures are still damaged, the old journal goes
    // with them; the pending one is ignored.
    std::fs::write(&captures, &damaged).unwrap();
    std::fs::write(&journal, &old_journal).unwrap();
    std::fs::write(&pending, &new_journal).unwrap();
    let s = Session::open(&dir).unwrap();
    assert_eq!(s.step_states(), states);
    assert_eq!(s.damaged.len(), 1);

    // Cut after the captures: the pending journal goes with them.
    std::fs::write(&captures, &new_captures).unwrap();
    let mut s = Session::open(&dir).unwrap();
    assert_eq!(s.step_states(), states);
    assert!(s.needs_repair(), "the repair is to be finished");
    assert!(
        s.warnings.iter().any(|w| w.contains("cut short")),
        "{:?}",
        s.warnings
    );
    let err = s.skip_step(9).unwrap_err().to_string();
    assert!(err.contains("repair"), "{err}");
    s.repair().unwrap();
    assert_eq!(std::fs::read(&journal).unwrap(), new_journal);
    assert!(!pending.exists());
    let s = Session::open(&dir).unwrap();
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    assert_eq!(s.step_states(), states);
}

#[test]
fn a_damaged_journal_line_is_set_aside_by_the_repair() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, _) = six_rows(&tmp);
    let journal = dir.join(JOURNAL_FILE);
    let text = std::fs::read_to_string(&journal).unwrap();
    std::fs::write(&journal, replace_line(&text, 3, "\u{0}\u{0}\u{0}garbage")).unwrap();
    let mut s = Session::open(&dir).unwrap();
    assert_eq!(s.damaged.len(), 1);
    assert!(
        s.warnings[0].contains("journal.csv: line 3: damaged"),
        "{:?}",
        s.warnings
    );
    // Line 3 was step 1's first capture (row 1): row 1 is unjournaled and matched by pose.
    assert!(s.skip_step(9).is_err());
    let backups = s.repair().unwrap();
    assert_eq!(backups.len(), 1);
    assert_eq!(
        std::fs::read_to_string(&journal).unwrap(),
        text.lines()
            .enumerate()
            .filter(|(i, _)| *i != 2)
            .map(|(_, l)| format!("{l}\n"))
            .collect::<String>()
    );
    s.skip_step(9).unwrap();
    let s = Session::open(&dir).unwrap();
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
}

#[test]
fn a_whole_session_appears_complete_or_not_at_all() {
    let (tmp, rig, protocol, mut vr) = setup();
    let dir = tmp.path().join("whole");
    // A fill that fails: no session, no partial folder.
    let failed = Session::create_whole(&dir, SessionMeta::default(), &rig, &protocol, |s| {
        s.append_capture(Some(0), vr.capture(StepKind::Baseline, None, 2))?;
        Err::<(), _>(SessionError::Invalid {
            path: s.dir().to_path_buf(),
            message: "stop".into(),
        })
    });
    assert!(failed.is_err());
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0);
    // A partial folder of a process that is gone is cleaned up by the next run.
    let stale = tmp.path().join(format!(".whole.partial-{}", i32::MAX));
    std::fs::create_dir(&stale).unwrap();
    std::fs::write(stale.join(CAPTURES_FILE), "kind\n").unwrap();
    let s = Session::create_whole(&dir, SessionMeta::default(), &rig, &protocol, |s| {
        s.append_capture(Some(0), vr.capture(StepKind::Baseline, None, 2))?;
        Ok::<(), SessionError>(())
    })
    .unwrap();
    assert_eq!(s.dir(), dir);
    let names: Vec<String> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["whole"]);
    assert_eq!(Session::open(&dir).unwrap().all_rows().captures.len(), 1);
    // A second one on the same folder is refused, and the first is left alone.
    let err = Session::create_whole(&dir, SessionMeta::default(), &rig, &protocol, |_| {
        Ok::<(), SessionError>(())
    })
    .unwrap_err();
    assert!(err.to_string().contains("already exists"), "{err}");
    assert_eq!(Session::open(&dir).unwrap().all_rows().captures.len(), 1);
}

#[test]
fn a_capture_against_the_check_is_noted_beside_the_journal_and_read_back() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, _, _) = one_capture(&tmp, "noted");
    let journal = std::fs::read(dir.join(JOURNAL_FILE)).unwrap();
    let mut s = Session::open(&dir).unwrap();
    assert!(s.capture_overrides().is_empty(), "no file, no note");
    s.note_capture_override(0, 0, "the field is 340 counts rms above, the magnet\nnear")
        .unwrap();
    // A line cut off by a crash gets its newline first; it is left out when read.
    append_bytes(&dir.join(CAPTURE_CHECKS_FILE), b"3,7,2026");
    s.note_capture_override(0, 0, "again").unwrap();
    let notes = Session::open(&dir).unwrap().capture_overrides();
    assert_eq!(notes.len(), 2, "{notes:?}");
    assert_eq!((notes[0].row, notes[0].step), (0, 0));
    assert_eq!(
        notes[0].message,
        "the field is 340 counts rms above, the magnet near"
    );
    assert_eq!(notes[1].message, "again");
    // The journal and the captures keep their format.
    assert_eq!(std::fs::read(dir.join(JOURNAL_FILE)).unwrap(), journal);
    assert_eq!(
        Session::open(&dir).unwrap().step_states()[0],
        StepState::Captured { row: 0 }
    );
}

/// The capture checks number captures.csv's rows as the journal does: a repair that sets a
/// damaged row aside renumbers them with it (the damaged row's line kept in the backup), and a
/// repair cut short after the captures reads and finishes the renumbered checks.
#[test]
fn a_repair_renumbers_the_capture_checks_with_the_journal() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, mut before) = six_rows(&tmp);
    for (row, step, words) in [(2, 2, "row two"), (3, 3, "row three"), (5, 1, "row five")] {
        before.note_capture_override(row, step, words).unwrap();
    }
    let checks = dir.join(CAPTURE_CHECKS_FILE);
    let checks_before = std::fs::read(&checks).unwrap();
    let captures = dir.join(CAPTURES_FILE);
    let journal = dir.join(JOURNAL_FILE);
    let text = std::fs::read_to_string(&captures).unwrap();
    // Row 2 (line 4) damaged.
    let damaged = replace_line(&text, 4, "pose,not,a,row");
    std::fs::write(&captures, &damaged).unwrap();
    let old_journal = std::fs::read(&journal).unwrap();
    let mut s = Session::open(&dir).unwrap();
    let backups = s.repair().unwrap();
    let renumbered = |s: &Session| -> Vec<(usize, usize, String)> {
        s.capture_overrides()
            .into_iter()
            .map(|o| (o.row, o.step, o.message))
            .collect()
    };
    let expected = vec![
        (2, 3, "row three".to_string()),
        (4, 1, "row five".to_string()),
    ];
    assert_eq!(renumbered(&s), expected);
    // Each still names the row its step has.
    let states = s.step_states();
    assert_eq!(states[3], StepState::Captured { row: 2 });
    assert_eq!(states[1], StepState::Captured { row: 4 });
    let checks_backup = backups
        .iter()
        .find(|b| b.to_string_lossy().contains("capture_checks"))
        .unwrap_or_else(|| panic!("no backup of the checks: {backups:?}"));
    assert_eq!(std::fs::read(checks_backup).unwrap(), checks_before);
    assert_eq!(renumbered(&Session::open(&dir).unwrap()), expected);
    let (new_captures, new_journal, new_checks) = (
        std::fs::read(&captures).unwrap(),
        std::fs::read(&journal).unwrap(),
        std::fs::read(&checks).unwrap(),
    );

    // Cut short after the captures were rewritten: both renumbered files wait.
    std::fs::write(&journal, &old_journal).unwrap();
    std::fs::write(&checks, &checks_before).unwrap();
    std::fs::write(dir.join(JOURNAL_REPAIR_FILE), &new_journal).unwrap();
    std::fs::write(dir.join(CAPTURE_CHECKS_REPAIR_FILE), &new_checks).unwrap();
    assert_eq!(std::fs::read(&captures).unwrap(), new_captures);
    let mut s = Session::open(&dir).unwrap();
    assert!(s.needs_repair());
    assert_eq!(renumbered(&s), expected);
    s.repair().unwrap();
    assert_eq!(std::fs::read(&checks).unwrap(), new_checks);
    assert!(!dir.join(CAPTURE_CHECKS_REPAIR_FILE).exists());
    assert_eq!(renumbered(&Session::open(&dir).unwrap()), expected);
}

/// A session whose repair (row 2 damaged, with capture checks on rows 2, 3 and 5) was cut short
/// after rewriting the captures: captures.csv is repaired, journal.csv and capture_checks.csv
/// are as before, and the renumbered journal and checks wait beside them.
struct CutRepair {
    dir: PathBuf,
    new_journal: Vec<u8>,
    new_checks: Vec<u8>,
    /// The renumbered checks, as (row, step, message).
    expected: Vec<(usize, usize, String)>,
}

fn overrides(s: &Session) -> Vec<(usize, usize, String)> {
    s.capture_overrides()
        .into_iter()
        .map(|o| (o.row, o.step, o.message))
        .collect()
}

fn cut_repair(tmp: &tempfile::TempDir) -> CutRepair {
    let (dir, mut before) = six_rows(tmp);
    for (row, step, words) in [(2, 2, "row two"), (3, 3, "row three"), (5, 1, "row five")] {
        before.note_capture_override(row, step, words).unwrap();
    }
    let (captures, journal, checks) = (
        dir.join(CAPTURES_FILE),
        dir.join(JOURNAL_FILE),
        dir.join(CAPTURE_CHECKS_FILE),
    );
    let (old_journal, old_checks) = (
        std::fs::read(&journal).unwrap(),
        std::fs::read(&checks).unwrap(),
    );
    let text = std::fs::read_to_string(&captures).unwrap();
    std::fs::write(&captures, replace_line(&text, 4, "pose,not,a,row")).unwrap();
    Session::open(&dir).unwrap().repair().unwrap();
    let (new_journal, new_checks) = (
        std::fs::read(&journal).unwrap(),
        std::fs::read(&checks).unwrap(),
    );
    assert_ne!(new_checks, old_checks);
    std::fs::write(&journal, &old_journal).unwrap();
    std::fs::write(&checks, &old_checks).unwrap();
    std::fs::write(dir.join(JOURNAL_REPAIR_FILE), &new_journal).unwrap();
    std::fs::write(dir.join(CAPTURE_CHECKS_REPAIR_FILE), &new_checks).unwrap();
    let expected = vec![
        (2, 3, "row three".to_string()),
        (4, 1, "row five".to_string()),
    ];
    CutRepair {
        dir,
        new_journal,
        new_checks,
        expected,
    }
}

/// After a repair the files agree, nothing waits, and the session takes appends again (a
/// skip lands in journal.csv and survives reopening).
fn assert_finished(cut: &CutRepair, journal: &[u8]) {
    let dir = &cut.dir;
    assert_eq!(std::fs::read(dir.join(JOURNAL_FILE)).unwrap(), journal);
    assert_eq!(
        std::fs::read(dir.join(CAPTURE_CHECKS_FILE)).unwrap(),
        cut.new_checks
    );
    assert!(!dir.join(JOURNAL_REPAIR_FILE).exists());
    assert!(!dir.join(CAPTURE_CHECKS_REPAIR_FILE).exists());
    let mut s = Session::open(dir).unwrap();
    assert!(!s.needs_repair(), "{:?}", s.warnings);
    assert_eq!(overrides(&s), cut.expected);
    s.skip_step(9).unwrap();
    let reopened = Session::open(dir).unwrap();
    assert_eq!(reopened.journal().len(), s.journal().len());
    assert_eq!(reopened.step_states()[9], StepState::Skipped);
}

/// The journal left waiting is itself torn (its last line cut off): the repair cleans it and
/// still puts the waiting checks in place, not deleting them as stale.
#[test]
fn finishing_a_cut_repair_whose_pending_journal_is_torn_keeps_the_renumbered_checks() {
    let tmp = tempfile::tempdir().unwrap();
    tear_then_finish(&cut_repair(&tmp), JOURNAL_REPAIR_FILE, b"4,2,capt");
}

/// `file` of `cut` gains a torn last line (`fragment`, no newline) while the repair waits: the
/// session still reads the waiting files, and one repair cuts the fragment and finishes.
fn tear_then_finish(cut: &CutRepair, file: &str, fragment: &[u8]) {
    let mut f = OpenOptions::new()
        .append(true)
        .open(cut.dir.join(file))
        .unwrap();
    f.write_all(fragment).unwrap();
    drop(f);
    let mut s = Session::open(&cut.dir).unwrap();
    assert_eq!(s.torn.len(), 1, "{:?}", s.warnings);
    assert_eq!(overrides(&s), cut.expected);
    s.repair().unwrap();
    assert_finished(cut, &cut.new_journal);
}

/// The captures themselves gained a torn last line while the repair waited: rewriting them
/// must still put the waiting journal in place (else a later append goes to the old journal and
/// is lost under the pending one when the session is next opened).
#[test]
fn finishing_a_cut_repair_with_torn_captures_puts_the_waiting_journal_in_place() {
    let tmp = tempfile::tempdir().unwrap();
    tear_then_finish(&cut_repair(&tmp), CAPTURES_FILE, b"1,2,3");
}

/// A session without a journal (only the checks number its rows): the renumbered checks wait
/// beside the old ones until the captures are rewritten, so a repair cut short between the two
/// never leaves the old numbering over the new captures.
#[test]
fn a_repair_without_a_journal_renumbers_the_checks_only_after_the_captures() {
    let tmp = tempfile::tempdir().unwrap();
    let cut = cut_repair(&tmp);
    let dir = &cut.dir;
    std::fs::remove_file(dir.join(JOURNAL_FILE)).unwrap();
    std::fs::remove_file(dir.join(JOURNAL_REPAIR_FILE)).unwrap();
    let mut s = Session::open(dir).unwrap();
    assert!(
        s.needs_repair(),
        "the waiting checks are to be put in place"
    );
    assert!(
        s.warnings.iter().any(|w| w.contains("cut short")),
        "{:?}",
        s.warnings
    );
    assert_eq!(overrides(&s), cut.expected);
    let err = s
        .note_capture_override(1, 1, "late")
        .unwrap_err()
        .to_string();
    assert!(err.contains("repair"), "{err}");
    let backups = s.repair().unwrap();
    assert!(
        backups
            .iter()
            .any(|b| b.to_string_lossy().contains("capture_checks")),
        "{backups:?}"
    );
    assert_eq!(
        std::fs::read(dir.join(CAPTURE_CHECKS_FILE)).unwrap(),
        cut.new_checks
    );
    assert!(!dir.join(CAPTURE_CHECKS_REPAIR_FILE).exists());
    let s = Session::open(dir).unwrap();
    assert!(!s.needs_repair(), "{:?}", s.warnings);
    assert_eq!(overrides(&s), cut.expected);
}

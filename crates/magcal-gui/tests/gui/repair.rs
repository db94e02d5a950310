//! Opening a session never writes: a torn last line (a crash mid-write) is shown with a Repair
//! button, capturing waits for it, and the repair keeps a backup of the original file.

use std::io::Write;

use super::support::{harness, persisted_in};
use egui_kittest::kittest::Queryable;
use magcal_core::session::Session;
use magcal_gui::command::Command;

#[test]
fn a_torn_session_is_shown_left_alone_and_repaired_on_request() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = super::support::session_with_captures(&tmp.path().join("torn"), 5);
    let captures = dir.join("captures.csv");
    let good = std::fs::read(&captures).unwrap();
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(&captures)
        .unwrap();
    f.write_all(b"pose,0.01,0.1").unwrap();
    drop(f);
    let torn = std::fs::read(&captures).unwrap();

    let mut h = harness(persisted_in(tmp.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::OpenSession(dir.clone()));
    h.run_steps(3);
    // Shown, not repaired behind the operator's back.
    assert_eq!(
        std::fs::read(&captures).unwrap(),
        torn,
        "opening wrote the file"
    );
    h.get_by_label_contains("ends in an incomplete line");
    assert_eq!(
        h.state().state.session.as_ref().map(|a| a.captured_count()),
        Some(5)
    );

    h.get_by_label("Repair (keeps a backup)").click();
    h.run_steps(3);
    assert_eq!(
        std::fs::read(&captures).unwrap(),
        good,
        "the torn line is gone"
    );
    let backups: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().contains("captures.csv.bak-"))
        .collect();
    assert_eq!(backups.len(), 1, "one backup");
    assert_eq!(
        std::fs::read(&backups[0]).unwrap(),
        torn,
        "the backup is the original"
    );
    assert!(
        h.query_by_label("Repair (keeps a backup)").is_none(),
        "the prompt is gone"
    );
    // And the session takes appends again.
    let reopened = Session::open(&dir).unwrap();
    assert!(reopened.torn.is_empty());
}

/// A capture whose save fails on a full disk stays in memory, the operator is
/// told so, and Retry saves it once there is room; the file is never left with a fragment.
#[test]
fn a_capture_not_saved_on_a_full_disk_is_kept_and_saved_on_retry() {
    let tmp = tempfile::tempdir().unwrap();
    let (mut h, tx) = super::quiet::protocol_with_scripted_source(tmp.path());
    let dir = h
        .state()
        .state
        .session
        .as_ref()
        .map(|a| a.session.dir().to_path_buf())
        .unwrap();
    let captures = dir.join("captures.csv");
    let header = std::fs::read(&captures).unwrap();
    // Writes to /dev/full fail with ENOSPC, as on a full disk.
    std::fs::remove_file(&captures).unwrap();
    std::os::unix::fs::symlink("/dev/full", &captures).unwrap();

    h.state_mut().push(Command::StartCapture);
    // Frames count once the settling time after the (simulated) magnet last moved is past:
    // sent earlier, they would all be dropped as settling and the capture would never end.
    assert!(super::support::step_until(
        &mut h,
        std::time::Duration::from_secs(10),
        |wb| wb.state.capture_progress().is_some_and(|p| !p.settling)
    ));
    for seq in 20..1020 {
        super::quiet::send(&tx, seq);
    }
    let unsaved = |wb: &magcal_gui::app::Workbench| {
        wb.state
            .session
            .as_ref()
            .is_some_and(|a| a.unsaved.is_some())
    };
    // Frames arrive through the source's thread: step until the capture has finished.
    super::support::step_until(&mut h, std::time::Duration::from_secs(60), unsaved);
    h.run_steps(2);
    assert!(unsaved(h.state()), "{:?}", h.state().state.messages.log);
    h.get_by_label_contains("disk full: capture kept, not yet saved");
    assert_eq!(
        h.state().state.session.as_ref().map(|a| a.captured_count()),
        Some(0)
    );

    // Room again: Retry saves the kept capture as the first row.
    std::fs::remove_file(&captures).unwrap();
    std::fs::write(&captures, &header).unwrap();
    h.get_by_label("Retry saving").click();
    h.run_steps(3);
    assert!(!unsaved(h.state()), "{:?}", h.state().state.messages.log);
    assert!(h.query_by_label("Retry saving").is_none());
    assert_eq!(
        h.state().state.session.as_ref().map(|a| a.captured_count()),
        Some(1)
    );
    let reopened = Session::open(&dir).unwrap();
    assert!(reopened.warnings.is_empty(), "{:?}", reopened.warnings);
    assert_eq!(reopened.all_rows().captures.len(), 1);
    assert_eq!(reopened.journal().len(), 1);
}

/// A damaged line in the middle of captures.csv gets the same strip; the repair
/// sets it aside in a backup and keeps every other row.
#[test]
fn a_damaged_middle_line_is_shown_and_set_aside_on_request() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = super::support::session_with_captures(&tmp.path().join("damaged"), 5);
    let captures = dir.join("captures.csv");
    let good = std::fs::read_to_string(&captures).unwrap();
    let lines: Vec<&str> = good.lines().collect();
    let damaged: String = lines
        .iter()
        .enumerate()
        .map(|(i, l)| format!("{}\n", if i == 2 { "pose,0.01,0.1" } else { l }))
        .collect();
    std::fs::write(&captures, &damaged).unwrap();

    let mut h = harness(persisted_in(tmp.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::OpenSession(dir.clone()));
    h.run_steps(3);
    assert_eq!(std::fs::read_to_string(&captures).unwrap(), damaged);
    h.get_by_label_contains("damaged lines that do not parse: captures.csv line 3");
    assert_eq!(
        h.state().state.session.as_ref().map(|a| a.captured_count()),
        Some(4)
    );

    h.get_by_label("Repair (keeps a backup)").click();
    h.run_steps(3);
    let kept: String = lines
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != 2)
        .map(|(_, l)| format!("{l}\n"))
        .collect();
    assert_eq!(std::fs::read_to_string(&captures).unwrap(), kept);
    assert!(h.query_by_label("Repair (keeps a backup)").is_none());
    let reopened = Session::open(&dir).unwrap();
    assert!(reopened.warnings.is_empty(), "{:?}", reopened.warnings);
    assert_eq!(reopened.all_rows().captures.len(), 4);
    // Step 1's row was the damaged one: it is pending again, the others kept their rows.
    assert_eq!(reopened.next_missing_step(), Some(1));
}

/// A repair cut short left renumbered capture checks waiting (capture_checks.csv.repair): the
/// window says so once, naming the file by its path (not the folder twice), offers the repair,
/// and the repair puts the waiting file in place with a backup of the old one.
#[test]
fn waiting_capture_checks_are_shown_and_put_in_place_on_request() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = super::support::session_with_captures(&tmp.path().join("waiting"), 5);
    let header = "row,step,time,message\n";
    let renumbered = format!("{header}3,3,2026-12-25T12:00:00+00:00,renumbered\n");
    std::fs::write(dir.join("capture_checks.csv"), header).unwrap();
    std::fs::write(dir.join("capture_checks.csv.repair"), &renumbered).unwrap();

    let mut h = harness(persisted_in(tmp.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::OpenSession(dir.clone()));
    h.run_steps(3);
    let pending = dir.join("capture_checks.csv.repair").display().to_string();
    let said: Vec<&String> = h
        .state()
        .state
        .messages
        .log
        .iter()
        .map(|m| &m.message)
        .filter(|t| t.contains("cut short"))
        .collect();
    assert_eq!(said.len(), 1, "{said:?}");
    assert!(said[0].starts_with(&format!("{pending}: ")), "{said:?}");
    h.get_by_label("Repair (keeps a backup)").click();
    h.run_steps(3);
    assert_eq!(
        std::fs::read_to_string(dir.join("capture_checks.csv")).unwrap(),
        renumbered
    );
    assert!(!dir.join("capture_checks.csv.repair").exists());
    assert!(
        std::fs::read_dir(&dir).unwrap().any(|e| e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .starts_with("capture_checks.csv.bak-")),
        "a backup of the old checks"
    );
    assert!(h.query_by_label("Repair (keeps a backup)").is_none());
}

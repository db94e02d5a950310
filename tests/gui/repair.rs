//! Opening a session never writes: a torn last line (a crash mid-write) is shown with a Repair
//! button, capturing waits for it, and the repair keeps a backup of the original file.

use std::io::Write;

use super::support::{harness, persisted_in};
use egui_kittest::kittest::Queryable;
use magcal::gui::command::Command;
use magcal::protocol::Protocol;
use magcal::rig::Rig;
use magcal::session::{Session, SessionMeta};
use magcal::simulator::{SimConfig, simulate_session};

#[test]
fn a_torn_session_is_shown_left_alone_and_repaired_on_request() {
    let tmp = tempfile::tempdir().unwrap();
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        frames_per_step: Some(5),
        test_poses: 0,
        ..SimConfig::default()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    let dir = tmp.path().join("torn");
    let mut session = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
    for (i, capture) in simulated.captures.captures.into_iter().take(5).enumerate() {
        session.append_capture(Some(i), capture).unwrap();
    }
    drop(session);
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

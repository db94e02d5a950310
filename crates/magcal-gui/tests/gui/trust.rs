//! In the workbench, a session whose `exclusions.toml` is damaged is not
//! fitted as if it had none (the Fit screen says why, naming the line), and a session whose
//! protocol is shorter than its journal says so instead of "n of n steps captured".

use std::time::Duration;

use super::support::{harness, logged, step_until};
use egui_kittest::kittest::Queryable;
use magcal_core::calibration::Method;
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::{Session, SessionMeta};
use magcal_core::simulator::{SimConfig, simulate_session};
use magcal_gui::command::Command;
use magcal_gui::settings::{Persisted, View};

/// A complete simulated session in `dir/s`, opened by the workbench at start.
fn simulated(dir: &std::path::Path) -> (Persisted, std::path::PathBuf) {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        frames_per_step: Some(5),
        test_poses: 0,
        ..SimConfig::default()
    };
    let sim = simulate_session(&rig, &protocol, &config);
    let session_dir = dir.join("s");
    let mut session =
        Session::create(&session_dir, SessionMeta::default(), &rig, &protocol).unwrap();
    sim.append_to(&mut session).unwrap();
    let mut persisted = Persisted::default();
    persisted.settings.sessions_dir = dir.to_path_buf();
    persisted.settings.fit_method = Method::Joint;
    persisted.last_session = Some(session_dir.clone());
    (persisted, session_dir)
}

#[test]
fn a_damaged_exclusions_file_is_shown_on_the_fit_screen_and_nothing_is_fitted() {
    let dir = tempfile::tempdir().unwrap();
    let (persisted, session_dir) = simulated(dir.path());
    std::fs::write(
        session_dir.join("exclusions.toml"),
        "[[items]]\nreason = \"r\"\n\n[items.target]\ntype = \"sensr\"\nid = 7\n",
    )
    .unwrap();
    let mut h = harness(persisted);
    h.state_mut().push(Command::Navigate(View::Fit));
    h.state_mut().push(Command::StartFit);
    assert!(step_until(&mut h, Duration::from_secs(30), |wb| logged(
        wb,
        "cannot fit"
    )));
    // Let a fit that started anyway finish: none may be kept.
    h.run_steps(20);
    let active = h.state().state.session.as_ref().unwrap();
    assert!(!active.tasks.is_busy(), "a fit is running");
    assert!(active.session.fits().fits.is_empty(), "a fit was kept");
    let summary = active.results.fit_summary.clone().unwrap_or_default();
    assert!(
        summary.contains("exclusions.toml: line 5, column "),
        "{summary}"
    );
    h.run_steps(3);
    // On the Fit screen (its status) and in the log.
    assert!(
        h.query_all_by_label_contains("exclusions.toml: line 5, column ")
            .count()
            >= 2
    );
}

#[test]
fn a_protocol_shorter_than_the_journal_is_said_instead_of_a_complete_count() {
    let dir = tempfile::tempdir().unwrap();
    let (persisted, session_dir) = simulated(dir.path());
    let path = session_dir.join("protocol.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let cut = text.match_indices("[[poses]]").nth(50).unwrap().0;
    std::fs::write(&path, &text[..cut]).unwrap();
    let mut h = harness(persisted);
    h.state_mut().push(Command::Navigate(View::Fit));
    h.run_steps(3);
    let active = h.state().state.session.as_ref().unwrap();
    let steps = active.step_count();
    assert!(
        h.query_by_label_contains(&format!("{steps} of {steps} steps captured"))
            .is_none(),
        "the short protocol's count is shown as complete"
    );
    assert!(
        h.query_all_by_label_contains("protocol.toml has ")
            .next()
            .is_some()
    );
    h.state_mut().push(Command::StartFit);
    h.run_steps(3);
    let active = h.state().state.session.as_ref().unwrap();
    assert!(active.session.fits().fits.is_empty());
    assert!(logged(
        h.state(),
        "journal.csv files captures under steps up to"
    ));
}

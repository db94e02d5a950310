//! A demo session on the simulator, fitted on a kittest harness: what the `screenshots`
//! example renders and the GUI's tests and `gui_frame` bench start from.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use egui_kittest::Harness;

use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::{Session, SessionMeta};
use magcal_core::simulator::{SimConfig, simulate_session};
use magcal_gui::app::Workbench;
use magcal_gui::command::Command;
use magcal_gui::settings::Persisted;

/// Window size of the screenshots (the smallest the layout is designed for).
pub const SCREEN_SIZE: [f32; 2] = magcal_gui::MIN_WINDOW_SIZE;

/// Writes a complete simulated session (every step captured, `frames` frames each) into
/// `dir` and returns the persisted state that reopens it.
pub fn demo_session(dir: &Path, frames: u32) -> anyhow::Result<Persisted> {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        seed: 1,
        frames_per_step: Some(frames),
        ..SimConfig::default()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    let session_dir = dir.join("demo-session");
    let meta = SessionMeta {
        name: "demo-session".into(),
        operator: "demo".into(),
        notes: "simulated with seed 1".into(),
        created: "2026-01-01T00:00:00+00:00".into(),
        source: "simulator (seed 1)".into(),
    };
    let mut session = Session::create(&session_dir, meta, &rig, &protocol)?;
    simulated.append_to(&mut session)?;
    let mut persisted = Persisted::default();
    // Shown on the start screen (absolute, as every path there is); a fixed name keeps
    // screenshots and snapshots stable wherever they are made.
    persisted.settings.sessions_dir = PathBuf::from("/sessions");
    persisted.last_session = Some(session_dir.clone());
    persisted.recent_sessions = vec![session_dir];
    persisted.new_session.name = "session-demo".into();
    persisted.new_session.operator = "demo".into();
    persisted.settings.fit_method = magcal_core::calibration::Method::Joint;
    Ok(persisted)
}

/// Steps `harness` in real time until `done` or `timeout`.
pub fn step_until(
    harness: &mut Harness<'_, Workbench>,
    timeout: Duration,
    mut done: impl FnMut(&Workbench) -> bool,
) -> bool {
    let start = Instant::now();
    while start.elapsed() < timeout {
        harness.step();
        if done(harness.state()) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    false
}

/// Opens the demo session, fits it and waits for the evaluation and the Cramér–Rao map.
pub fn fitted_demo(harness: &mut Harness<'_, Workbench>) -> anyhow::Result<()> {
    harness.run_steps(3);
    if harness.state().state.session.is_none() {
        anyhow::bail!(
            "the demo session did not open: {:?}",
            harness.state().state.messages.log
        );
    }
    harness.state_mut().push(Command::StartFit);
    if !step_until(harness, Duration::from_secs(300), |wb| {
        wb.state.session.as_ref().is_some_and(|a| {
            a.results.evaluation.is_some() && a.results.cramer_rao.is_some() && !a.tasks.is_busy()
        }) || wb.state.messages.last_error().is_some()
    }) {
        anyhow::bail!("the demo fit did not finish in time");
    }
    if let Some(e) = harness.state().state.messages.last_error() {
        anyhow::bail!("demo fit: {}", e.message);
    }
    harness.state_mut().push(Command::DismissBanner);
    // "done in 1.1 s" varies from run to run; the rest of the screen does not.
    if let Some(active) = &mut harness.state_mut().state.session {
        active.results.fit_summary = None;
    }
    harness.run_steps(2);
    Ok(())
}

//! `magcal screenshots`: a demo session on the simulator, then every main screen rendered
//! offscreen to PNG. The same demo backs the GUI's image-snapshot tests.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use egui_kittest::Harness;

use crate::gui::app::Workbench;
use crate::gui::command::Command;
use crate::gui::dialog::DialogProvider;
use crate::gui::offscreen;
use crate::gui::state::{Persisted, SourceChoice, View};
use crate::gui::views::error_maps::ErrorMapsTab;
use crate::protocol::Protocol;
use crate::rig::Rig;
use crate::session::{Session, SessionMeta};
use crate::simulator::{SimConfig, simulate_session};

/// Window size of the screenshots (the smallest the layout is designed for).
pub const SCREEN_SIZE: [f32; 2] = crate::gui::MIN_WINDOW_SIZE;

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
    persisted.settings.fit_method = crate::calibration::Method::Joint;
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

/// Renders every main screen of a demo session into `out_dir`; returns the files written.
pub fn save_all(out_dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let work = std::env::temp_dir().join(format!("magcal-screenshots-{}", std::process::id()));
    if work.exists() {
        std::fs::remove_dir_all(&work)
            .with_context(|| format!("cannot clear {}", work.display()))?;
    }
    std::fs::create_dir_all(&work).with_context(|| format!("cannot create {}", work.display()))?;
    let result = render_screens(&work, out_dir);
    // The demo session is scratch; failing to remove it must not hide the real outcome.
    let _ = std::fs::remove_dir_all(&work);
    result
}

fn render_screens(work: &Path, out_dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let persisted = demo_session(work, 20)?;
    let wb = Workbench::new(persisted, DialogProvider::stub());
    let mut h = offscreen::harness(SCREEN_SIZE, wb, |ui, wb: &mut Workbench| wb.frame(ui))?;
    fitted_demo(&mut h)?;
    let mut written = Vec::new();
    let mut shoot = |h: &mut Harness<'_, Workbench>, name: &str| -> anyhow::Result<()> {
        h.run_steps(3);
        let path = out_dir.join(format!("{name}.png"));
        offscreen::save_png(h, &path)?;
        written.push(path);
        Ok(())
    };

    h.state_mut().push(Command::Navigate(View::Fit));
    shoot(&mut h, "fit")?;
    h.state_mut().push(Command::Navigate(View::ErrorMaps));
    shoot(&mut h, "error_maps")?;
    h.state_mut().views.error_maps.tab = ErrorMapsTab::CrossValidation;
    h.state_mut().push(Command::RunCrossValidation);
    step_until(&mut h, Duration::from_secs(300), |wb| {
        wb.state.session.as_ref().is_some_and(|a| {
            a.tasks.cross_validation.is_none() && a.results.cross_validation.is_some()
        }) || wb.state.messages.last_error().is_some()
    });
    shoot(&mut h, "error_maps_cross_validation")?;
    h.state_mut().views.error_maps.tab = ErrorMapsTab::CramerRao;
    shoot(&mut h, "error_maps_cramer_rao")?;
    h.state_mut().views.error_maps.tab = ErrorMapsTab::BeforeAfter;
    h.state_mut().push(Command::Navigate(View::Export));
    shoot(&mut h, "export")?;
    h.state_mut().push(Command::Navigate(View::Health));
    h.state_mut().push(Command::RunHealthCheck);
    step_until(&mut h, Duration::from_secs(30), |wb| {
        wb.state
            .session
            .as_ref()
            .is_some_and(|a| a.results.health.is_some() && a.tasks.health.is_none())
    });
    shoot(&mut h, "health")?;

    // Live screens: connect the simulator and let a few seconds of frames arrive.
    h.state_mut()
        .push(Command::Connect(SourceChoice::Simulator {
            seed: 1,
            rate_hz: 100.0,
            real_bench: false,
        }));
    h.state_mut().push(Command::GotoStep(12));
    h.state_mut().push(Command::Navigate(View::Protocol));
    step_until(&mut h, Duration::from_secs(2), |_| false);
    shoot(&mut h, "protocol")?;
    h.state_mut().push(Command::Navigate(View::Live));
    step_until(&mut h, Duration::from_secs(3), |_| false);
    shoot(&mut h, "live")?;
    h.state_mut().push(Command::TrackWithCalibration);
    step_until(&mut h, Duration::from_secs(1), |_| false);
    h.state_mut().push(Command::GotoStep(40));
    step_until(&mut h, Duration::from_secs(2), |_| false);
    shoot(&mut h, "track")?;
    h.state_mut().push(Command::StopTracking);
    h.state_mut().push(Command::Disconnect);
    h.state_mut().push(Command::Navigate(View::Start));
    h.state_mut().push(Command::ToggleHelp);
    shoot(&mut h, "start_help")?;
    h.state_mut().push(Command::ToggleHelp);
    shoot(&mut h, "start")?;
    Ok(written)
}

//! The workbench's main screens of a simulated demo session, rendered offscreen to PNG (the
//! README's screenshots):
//!
//! ```sh
//! cargo run --release -p magcal-gui --example screenshots -- docs/screenshots
//! ```
//!
//! `OUT` (default `docs/screenshots`) is created if missing; each file written is printed. Needs
//! a GPU or a software renderer: on Linux without one, Mesa's llvmpipe (`WGPU_BACKEND=gl`, set
//! by the repository's `.cargo/config.toml`).

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context as _;
use egui_kittest::Harness;
use magcal_gui::app::Workbench;
use magcal_gui::command::Command;
use magcal_gui::dialog::DialogProvider;
use magcal_gui::settings::{SourceChoice, View};
use magcal_gui::views::error_maps::ErrorMapsTab;

#[path = "../tests/shared/mod.rs"]
mod shared;

use shared::demo::{SCREEN_SIZE, demo_session, fitted_demo, step_until};
use shared::offscreen;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args_os().skip(1);
    let out_dir = args
        .next()
        .map_or_else(|| PathBuf::from("docs/screenshots"), PathBuf::from);
    if let Some(extra) = args.next() {
        anyhow::bail!(
            "one argument, the output folder; got another: {}",
            extra.to_string_lossy()
        );
    }
    // The demo session is scratch, removed when `work` drops.
    let work =
        tempfile::tempdir().context("cannot create a scratch folder for the demo session")?;
    let written = render_screens(work.path(), &out_dir)?;
    let mut stdout = std::io::stdout().lock();
    for path in written {
        writeln!(stdout, "{}", path.display())?;
    }
    Ok(())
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

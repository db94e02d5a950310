//! The workbench GUI (egui/eframe). A thin layer over the core: views read the state and push
//! commands; `app/` applies them; long work runs as tasks (`tasks/`) whose results go stale by
//! stage (`results.rs`). See `docs/ARCHITECTURE.md`.

pub mod acquire;
pub mod app;
pub mod capture_check;
pub mod command;
pub mod command_button;
pub mod dialog;
pub mod frame_rate;
pub mod freehand;
pub mod geometry;
pub mod heap;
pub mod priority;
pub mod repaint;
pub mod results;
pub mod settings;
pub mod sources;
pub mod state;
pub mod tasks;
pub mod tracker;
pub mod ui_command;
pub mod validation;
pub mod views;
pub mod widgets;

/// Smallest window the layout is designed for.
pub const MIN_WINDOW_SIZE: [f32; 2] = [1280.0, 800.0];

/// Fonts and style every host (window, tests, screenshots) installs before the first frame:
/// the bundled monospace font (Hack) as a fallback of the proportional one, for the arrows and
/// geometric symbols the views use, so nothing depends on system fonts.
pub fn setup_context(ctx: &egui::Context) {
    let mut fonts = egui::FontDefinitions::default();
    if let Some(family) = fonts.families.get_mut(&egui::FontFamily::Proportional) {
        family.push("Hack".to_owned());
    }
    ctx.set_fonts(fonts);
}

/// The window's renderer: OpenGL through glow unless `MAGCAL_RENDERER=wgpu`. On a display
/// without a GPU (a VM, remote desktop, Mesa's llvmpipe) glow drew the fit screen during a fit
/// at 27–29 frames/s where wgpu's GL path managed 5–7 (measured under Xvfb on 2 cores, before
/// the heap and curve changes that brought glow to 41–51).
fn renderer() -> eframe::Renderer {
    match std::env::var("MAGCAL_RENDERER").as_deref() {
        Ok("wgpu") => eframe::Renderer::Wgpu,
        _ => eframe::Renderer::Glow,
    }
}

/// Opens the workbench window and runs until it is closed; `session` (a session folder) is
/// opened instead of the last one.
pub fn run(session: Option<std::path::PathBuf>) -> anyhow::Result<()> {
    run_with(app::Startup {
        session,
        ..Default::default()
    })
}

/// [`run`] with the start-up options of `magcal gui` (a source, a screen, a fit).
pub fn run_with(startup: app::Startup) -> anyhow::Result<()> {
    heap::keep_freed_memory();
    let options = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_title("magcal — magnetometer array calibration")
            .with_inner_size(MIN_WINDOW_SIZE)
            .with_min_inner_size([960.0, 640.0]),
        persist_window: true,
        renderer: renderer(),
        ..Default::default()
    };
    eframe::run_native(
        "magcal",
        options,
        Box::new(|cc| Ok(Box::new(app::MagcalApp::new(cc, startup)))),
    )
    .map_err(|e| anyhow::anyhow!("cannot open the workbench window: {e}"))
}

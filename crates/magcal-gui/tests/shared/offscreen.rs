//! Renders egui content to an image without a window: kittest's harness with a wgpu device
//! (a software rasteriser such as Mesa's llvmpipe, `WGPU_BACKEND=gl`, works). Used by the
//! image-snapshot tests and the `screenshots` example.

use std::path::Path;

use anyhow::Context as _;
use eframe::egui_wgpu;
use egui_kittest::Harness;
use egui_kittest::wgpu::WgpuTestRenderer;

/// The Debian/Ubuntu packages that give wgpu a software renderer (Mesa's llvmpipe, reached
/// through GL: `WGPU_BACKEND=gl`, which the repository's `.cargo/config.toml` sets). `.ci/run`
/// installs this same list (a GUI test checks that they agree).
pub const MESA_PACKAGES: &str = "libgl1-mesa-dri libegl1 libegl-mesa0 libgles2 libxkbcommon0";

/// Set to `1`, the rendering tests skip instead of failing on a machine without any renderer.
pub const SKIP_RENDER_TESTS: &str = "MAGCAL_SKIP_RENDER_TESTS";

/// Why nothing can be drawn offscreen, with the one line that installs a software renderer.
pub fn no_renderer(cause: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!(
        "no GPU or software renderer for offscreen drawing ({cause}); on Debian or Ubuntu \
         install Mesa's with: sudo apt-get install -y {MESA_PACKAGES}"
    )
}

/// A wgpu renderer, or an error saying why no adapter could be used.
pub fn renderer() -> anyhow::Result<WgpuTestRenderer> {
    let setup = egui_kittest::wgpu::default_wgpu_setup();
    let instance = pollster::block_on(setup.new_instance());
    let state = pollster::block_on(egui_wgpu::RenderState::create(
        &egui_wgpu::WgpuConfiguration {
            wgpu_setup: setup,
            ..Default::default()
        },
        &instance,
        None,
        egui_wgpu::RendererOptions::PREDICTABLE,
    ))
    .map_err(no_renderer)?;
    Ok(WgpuTestRenderer::from_render_state(state))
}

/// A harness that draws `draw(ui, state)` at `size` logical pixels.
pub fn harness<'a, S>(
    size: [f32; 2],
    state: S,
    draw: impl FnMut(&mut egui::Ui, &mut S) + 'a,
) -> anyhow::Result<Harness<'a, S>> {
    Ok(Harness::builder()
        .with_size(egui::vec2(size[0], size[1]))
        .with_pixels_per_point(1.0)
        .with_max_steps(100_000)
        // The screenshots must not panic on a missing glyph; the kittest tests that check for
        // missing glyphs in the views build their harness without this.
        .allow_missing_glyphs()
        .with_context_setup(magcal_gui::setup_context)
        .renderer(renderer()?)
        .build_ui_state(draw, state))
}

/// The harness of a rendering test: without a renderer the test fails saying what to install,
/// or, with `MAGCAL_SKIP_RENDER_TESTS=1`, is skipped (`None`, said on stderr).
pub fn test_harness<'a, S>(
    size: [f32; 2],
    state: S,
    draw: impl FnMut(&mut egui::Ui, &mut S) + 'a,
) -> Option<Harness<'a, S>> {
    let skip = std::env::var(SKIP_RENDER_TESTS).is_ok_and(|v| v == "1");
    or_skip(harness(size, state, draw), skip)
}

/// What a rendering test does with its harness, or the error of making it.
pub fn or_skip<T>(made: anyhow::Result<T>, skip: bool) -> Option<T> {
    match made {
        Ok(made) => Some(made),
        Err(e) if skip => {
            eprintln!("skipped ({SKIP_RENDER_TESTS}=1): {e:#}");
            None
        }
        Err(e) => panic!("{e:#}; or set {SKIP_RENDER_TESTS}=1 to skip the rendering tests"),
    }
}

/// Renders the harness's last frame and writes it as PNG.
pub fn save_png<S>(harness: &mut Harness<'_, S>, path: &Path) -> anyhow::Result<()> {
    let image = harness
        .render()
        .map_err(|e| anyhow::anyhow!("rendering failed: {e}"))?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    image
        .save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}

//! How long one frame of the workbench takes (egui pass plus tessellation, on the CPU) on the
//! fit screen, while a fit runs on its worker thread and after a long fit, to show the UI keeps
//! drawing at ≥ 30 frames/s (`cargo bench --bench gui_frame`). GPU upload and rasterisation are
//! not included: on a real display they run on the graphics card.

use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use egui_kittest::Harness;
use magcal_gui::app::Workbench;
use magcal_gui::command::Command;
use magcal_gui::dialog::DialogProvider;
use magcal_gui::settings::View;

#[path = "../tests/shared/mod.rs"]
mod shared;

use shared::demo::{SCREEN_SIZE, demo_session, fitted_demo, step_until};

/// The most iterations the fit screen offers for the paper's method.
const MAX_ITERATIONS: usize = 5000;

fn workbench(dir: &std::path::Path) -> Harness<'static, Workbench> {
    let persisted = demo_session(dir, 20).expect("write the demo session");
    let wb = Workbench::new(persisted, DialogProvider::stub());
    let mut h = Harness::builder()
        .with_size(egui::vec2(SCREEN_SIZE[0], SCREEN_SIZE[1]))
        .with_pixels_per_point(1.0)
        .with_max_steps(1_000_000)
        .with_context_setup(magcal_gui::setup_context)
        .build_ui_state(|ui, wb: &mut Workbench| wb.frame(ui), wb);
    fitted_demo(&mut h).expect("fit the demo session");
    let settings = &mut h.state_mut().state.persisted.settings;
    settings.fit_method = magcal_core::calibration::Method::Paper;
    settings.fit_iterations = MAX_ITERATIONS;
    h.state_mut().push(Command::Navigate(View::Fit));
    h.run_steps(3);
    h
}

/// One frame as the app draws it: the egui pass, then tessellation of its shapes.
fn frame(h: &mut Harness<'_, Workbench>) {
    h.step();
    let shapes = h.output().shapes.clone();
    let primitives = h.ctx.tessellate(shapes, 1.0);
    std::hint::black_box(primitives);
}

fn bench_frames(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut h = workbench(dir.path());
    let mut group = c.benchmark_group("fit_screen_frame");
    group.sample_size(20);
    group.measurement_time(Duration::from_secs(6));

    // Every measured frame has a paper fit running (restarted when one ends), so the worker
    // competes for the CPU and the live curves grow up to MAX_ITERATIONS records.
    group.bench_function("paper_fit_running", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                if h.state().state.tasks().is_none_or(|t| t.fit.is_none()) {
                    h.state_mut().push(Command::StartFit);
                    h.step();
                }
                let start = Instant::now();
                frame(&mut h);
                total += start.elapsed();
            }
            total
        })
    });

    // The result of a full MAX_ITERATIONS paper fit: the longest curves the screen draws.
    if h.state().state.tasks().is_none_or(|t| t.fit.is_none()) {
        h.state_mut().push(Command::StartFit);
    }
    let finished = step_until(&mut h, Duration::from_secs(600), |wb| {
        wb.state.tasks().is_none_or(|t| t.fit.is_none())
            && wb
                .state
                .calibration()
                .is_some_and(|c| c.history.len() > MAX_ITERATIONS)
    });
    assert!(
        finished,
        "the {MAX_ITERATIONS}-iteration paper fit finished"
    );
    group.bench_function("after_5000_iteration_paper_fit", |b| {
        b.iter(|| frame(&mut h))
    });
    group.finish();
}

criterion_group!(benches, bench_frames);
criterion_main!(benches);

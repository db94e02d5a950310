//! Image snapshots of every screen of the view list, rendered on the CPU (wgpu on Mesa;
//! `WGPU_BACKEND=gl`). A demo session with every step captured is fitted; no live source is
//! connected, so every pixel is deterministic. Update with
//! `UPDATE_SNAPSHOTS=1 cargo test -p magcal-gui --test gui snapshots`.

use crate::shared::demo::{SCREEN_SIZE, demo_session, fitted_demo};
use egui_kittest::SnapshotOptions;
use magcal_gui::app::Workbench;
use magcal_gui::command::Command;
use magcal_gui::dialog::DialogProvider;
use magcal_gui::settings::View;

#[test]
fn main_screens_match_their_snapshots() {
    let dir = tempfile::tempdir().unwrap();
    let persisted = demo_session(dir.path(), 10).unwrap();
    let wb = Workbench::new(persisted, DialogProvider::stub());
    let mut h =
        crate::shared::offscreen::harness(SCREEN_SIZE, wb, |ui, wb: &mut Workbench| wb.frame(ui))
            .expect("a wgpu adapter (install Mesa: libgl1-mesa-dri libegl1; WGPU_BACKEND=gl)");
    fitted_demo(&mut h).unwrap();
    // Small differences between software rasterisers are tolerated, layout changes are not.
    let options = SnapshotOptions::new().threshold(1.0).max_failed_pixels(200);
    // Every screen of the view list, named after its title ("Error maps" → error_maps.png).
    for view in View::ALL {
        let name = view.title().to_lowercase().replace(' ', "_");
        h.state_mut().push(Command::Navigate(view));
        h.run_steps(4);
        mask_fit_times(&mut h);
        h.snapshot_options(&name, &options);
    }
}

/// Covers the text that names a fit by its time (the fit history, the "Showing fit …" lines,
/// the export picker): the fit is made when the test runs, so its minute changes.
fn mask_fit_times(h: &mut egui_kittest::Harness<'_, Workbench>) {
    use egui_kittest::kittest::Queryable;
    let times: Vec<String> = h
        .state()
        .state
        .session
        .as_ref()
        .map(|a| {
            a.session
                .fits()
                .fits
                .iter()
                .map(|f| f.created.get(..16).unwrap_or(&f.created).replace('T', " "))
                .collect()
        })
        .unwrap_or_default();
    let rects: Vec<egui::Rect> = times
        .iter()
        .flat_map(|t| {
            h.query_all_by(|node| {
                [node.label(), node.value()]
                    .into_iter()
                    .flatten()
                    .any(|text| text.contains(t.as_str()))
            })
            .map(|n| n.rect())
            .collect::<Vec<_>>()
        })
        .collect();
    for rect in rects {
        h.mask(rect);
    }
}

//! Image snapshots of every screen of the view list, rendered on the CPU (wgpu on Mesa;
//! `WGPU_BACKEND=gl` from the repository's `.cargo/config.toml`). Without a renderer they fail
//! naming the packages to install, or skip with `MAGCAL_SKIP_RENDER_TESTS=1`.
//! A demo session with every step captured is fitted; no live source is connected, so every
//! pixel is deterministic. Update with
//! `UPDATE_SNAPSHOTS=1 cargo test -p magcal-gui --test gui snapshots`.

use crate::shared::demo::{SCREEN_SIZE, demo_session, fitted_demo};
use crate::shared::offscreen::{self, MESA_PACKAGES, SKIP_RENDER_TESTS};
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
    let Some(mut h) =
        offscreen::test_harness(SCREEN_SIZE, wb, |ui, wb: &mut Workbench| wb.frame(ui))
    else {
        return;
    };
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

/// On a machine without a renderer (here: wgpu told to use a backend this platform lacks) the
/// rendering test fails with the line that installs one, and skips only when told to.
#[cfg(target_os = "linux")]
#[test]
fn without_a_renderer_the_rendering_test_says_what_to_install() {
    let run = |skip: bool| {
        let mut child = std::process::Command::new(std::env::current_exe().unwrap());
        child
            .args([
                "snapshots::main_screens_match_their_snapshots",
                "--exact",
                "--nocapture",
            ])
            .env("WGPU_BACKEND", "metal")
            .env_remove(SKIP_RENDER_TESTS);
        if skip {
            child.env(SKIP_RENDER_TESTS, "1");
        }
        child.output().unwrap()
    };
    let failed = run(false);
    let text = String::from_utf8_lossy(&failed.stdout).into_owned()
        + &String::from_utf8_lossy(&failed.stderr);
    assert!(!failed.status.success(), "{text}");
    assert!(
        text.contains(&format!("sudo apt-get install -y {MESA_PACKAGES}"))
            && text.contains("MAGCAL_SKIP_RENDER_TESTS=1 to skip"),
        "{text}"
    );
    let skipped = run(true);
    let text = String::from_utf8_lossy(&skipped.stderr);
    assert!(skipped.status.success(), "{text}");
    assert!(
        text.contains("skipped (MAGCAL_SKIP_RENDER_TESTS=1)"),
        "{text}"
    );
}

/// The failure names the packages `.ci/run` installs, so the two cannot drift apart.
#[test]
fn the_renderer_packages_are_the_ones_ci_installs() {
    let ci =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../.ci/run")).unwrap();
    assert!(
        ci.contains(&format!("for pkg in {MESA_PACKAGES}; do")),
        "{ci}"
    );
}

#[test]
fn a_missing_renderer_skips_only_when_told_to() {
    assert!(offscreen::or_skip::<()>(Err(offscreen::no_renderer("no adapter")), true).is_none());
    assert_eq!(offscreen::or_skip(Ok(3), false), Some(3));
    let told = std::panic::catch_unwind(|| {
        offscreen::or_skip::<()>(Err(offscreen::no_renderer("no adapter")), false)
    })
    .unwrap_err();
    let message = told.downcast_ref::<String>().unwrap();
    assert!(
        message.contains("(no adapter)")
            && message.contains("sudo apt-get install -y libgl1-mesa-dri"),
        "{message}"
    );
}

/// `cargo test` hands the tests the repository's `WGPU_BACKEND` (`.cargo/config.toml`, `gl`)
/// unless the environment sets its own: a fresh machine needs no variable exported.
#[test]
fn cargo_gives_the_tests_a_wgpu_backend() {
    let backend = std::env::var("WGPU_BACKEND").unwrap_or_default();
    assert!(!backend.is_empty(), "WGPU_BACKEND is not set");
}

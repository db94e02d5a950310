//! Shared pieces of the GUI tests: a kittest harness around the workbench.

#![allow(dead_code)]

use std::path::Path;

use egui_kittest::Harness;
use magcal_gui::app::Workbench;
use magcal_gui::dialog::DialogProvider;
use magcal_gui::settings::{Persisted, SourceChoice};

pub const SIZE: [f32; 2] = [1280.0, 800.0];

/// A workbench with stub dialogs whose sessions go to `sessions_dir`, driven by kittest.
pub fn harness(persisted: Persisted) -> Harness<'static, Workbench> {
    let wb = Workbench::new(persisted, DialogProvider::stub());
    Harness::builder()
        .with_size(egui::vec2(SIZE[0], SIZE[1]))
        .with_max_steps(10_000)
        .with_context_setup(magcal_gui::setup_context)
        .build_ui_state(|ui, wb: &mut Workbench| wb.frame(ui), wb)
}

/// Settings for tests: sessions under `dir`, a fast simulator.
pub fn persisted_in(dir: &Path) -> Persisted {
    let mut p = Persisted::default();
    p.settings.sessions_dir = dir.to_path_buf();
    p.new_session.source = SourceChoice::Simulator {
        seed: 7,
        rate_hz: 1000.0,
        real_bench: false,
    };
    p
}

/// Steps the UI in real time until a condition holds (shared with the `screenshots` example).
pub use crate::shared::demo::step_until;

/// A protocol like the paper's but with few frames per step, so a session runs in seconds.
pub fn write_fast_protocol(dir: &Path, frames: u32) -> std::path::PathBuf {
    let text = magcal_core::protocol::DEFAULT_PROTOCOL_TOML
        .replace(
            "frames_per_pose = 100",
            &format!("frames_per_pose = {frames}"),
        )
        .replace(
            "baseline_frames = 200",
            &format!("baseline_frames = {}", frames * 2),
        );
    let path = dir.join("fast-protocol.toml");
    std::fs::write(&path, text).expect("write the test protocol");
    path
}

/// Whether any log entry so far contains `needle`.
pub fn logged(wb: &Workbench, needle: &str) -> bool {
    wb.state
        .messages
        .log
        .iter()
        .any(|e| e.message.contains(needle))
}

/// Pairs of the named rectangles that overlap by more than a hairline (for layout tests).
pub fn overlaps(parts: &[(&str, egui::Rect)]) -> Vec<String> {
    let mut out = Vec::new();
    for (i, (a, ra)) in parts.iter().enumerate() {
        for (b, rb) in &parts[i + 1..] {
            let both = ra.intersect(*rb);
            if both.is_positive() && both.width() > 1.0 && both.height() > 1.0 {
                out.push(format!("{a} {ra:?} and {b} {rb:?}"));
            }
        }
    }
    out
}

/// A session in `dir` with the default rig and protocol and its first `steps` steps captured
/// from the simulator (5 frames a step); returns `dir`.
pub fn session_with_captures(dir: &std::path::Path, steps: usize) -> std::path::PathBuf {
    use magcal_core::protocol::Protocol;
    use magcal_core::rig::Rig;
    use magcal_core::session::{Session, SessionMeta};
    use magcal_core::simulator::{SimConfig, simulate_session};
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        frames_per_step: Some(5),
        test_poses: 0,
        ..SimConfig::default()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    let mut session = Session::create(dir, SessionMeta::default(), &rig, &protocol).unwrap();
    for (i, capture) in simulated
        .captures
        .captures
        .into_iter()
        .take(steps)
        .enumerate()
    {
        session.append_capture(Some(i), capture).unwrap();
    }
    dir.to_path_buf()
}

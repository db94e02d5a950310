//! Help side panel: what each screen is for and every keyboard shortcut.

use egui::{RichText, Ui};

use crate::gui::state::View;

/// Every shortcut the workbench handles (`app.rs` reads the same keys).
pub const SHORTCUTS: &[(&str, &str)] = &[
    ("F1", "Show or hide this help"),
    (
        "Ctrl+1 … Ctrl+7",
        "Switch screen (Start, Protocol, Live, Fit, Error maps, Track, Export, Health)",
    ),
    ("Ctrl+N", "New session (Start screen)"),
    ("Ctrl+O", "Open a session folder"),
    ("Ctrl+L", "Show or hide the log"),
    ("Space", "Protocol: capture the current step"),
    (
        "Esc",
        "Protocol: cancel a running capture; otherwise dismiss the banner",
    ),
    ("→ / N", "Protocol: next step (skip)"),
    ("← / B", "Protocol: previous step"),
    ("R", "Protocol: redo the current step"),
    ("A", "Protocol: toggle auto-capture"),
];

pub fn show(ui: &mut Ui) {
    ui.heading("Help");
    ui.add_space(4.0);
    ui.label(RichText::new("Keyboard shortcuts").strong());
    egui::Grid::new("shortcut-grid")
        .num_columns(2)
        .striped(true)
        .spacing([10.0, 4.0])
        .show(ui, |ui| {
            for (keys, what) in SHORTCUTS {
                ui.label(RichText::new(*keys).monospace());
                ui.label(*what);
                ui.end_row();
            }
        });
    ui.add_space(8.0);
    ui.label(RichText::new("Screens").strong());
    for view in View::ALL {
        ui.label(format!("{} — {}", view.title(), view.tooltip()));
    }
    ui.add_space(8.0);
    ui.label(RichText::new("A calibration, step by step").strong());
    for line in [
        "1. Start: create a session (the simulator needs no hardware).",
        "2. Protocol: remove the magnet and capture the baseline, then place the magnet at each pose and capture it. Every capture is saved at once.",
        "3. Fit: run the calibration; watch k, position and M converge.",
        "4. Error maps: compare localization error before and after.",
        "5. Export: save the bundle and a report; Track: check it live.",
    ] {
        ui.label(line);
    }
}

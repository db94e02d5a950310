//! Help side panel: what each screen is for and every keyboard shortcut, read from the one
//! command table the key handling also uses ([`UiCommand::with_keys`]).

use egui::{RichText, Ui};

use crate::settings::View;
use crate::ui_command::UiCommand;

pub fn show(ui: &mut Ui) {
    ui.heading("Help");
    ui.add_space(4.0);
    ui.label(RichText::new("Keyboard shortcuts").strong());
    egui::Grid::new("shortcut-grid")
        .num_columns(2)
        .striped(true)
        .spacing([10.0, 4.0])
        .show(ui, |ui| {
            for command in UiCommand::with_keys() {
                ui.label(RichText::new(command.keys_text()).monospace());
                // Wrapped, so a long line does not widen the panel over the screen it helps with.
                ui.add(egui::Label::new(command.label()).wrap());
                ui.end_row();
            }
        });
    ui.add_space(8.0);
    ui.label(RichText::new("Screens").strong());
    for view in View::ALL {
        ui.add(egui::Label::new(format!("{} — {}", view.title(), view.tooltip())).wrap());
    }
    ui.add_space(8.0);
    ui.label(RichText::new("A calibration, step by step").strong());
    for line in [
        "1. Start: create a session (the simulator needs no hardware).",
        "2. Protocol: remove the magnet and capture the baseline, then place the magnet at each pose and capture it; remove it again for the baselines between the heights and at the end (they measure the offsets' drift). Every capture is saved at once.",
        "3. Fit: run the calibration; watch k, position and M converge.",
        "4. Error maps: compare localization error before and after.",
        "5. Export: save the bundle and a report; Track: check it live.",
        "Results made before the latest captures or fit are marked stale until rerun.",
    ] {
        ui.add(egui::Label::new(line).wrap());
    }
}

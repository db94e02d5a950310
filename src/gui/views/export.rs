//! Export: save the calibration bundle and write the report; list what was written where.

use egui::{RichText, Ui};

use crate::gui::command::{Command, Commands};
use crate::gui::dialog::{DialogAnswer, DialogPurpose, DialogRequest};
use crate::gui::state::AppState;
use crate::gui::widgets::{self, colors};

pub fn show(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    let session_dir = state
        .session
        .as_ref()
        .map(|a| a.session.dir().to_path_buf());
    widgets::section_heading(ui, "Calibration bundle");
    match &state.calibration {
        Some(c) => {
            ui.label(format!(
                "{} fit of {} sensors, rms residual {:.2} counts",
                c.method,
                c.sensors.iter().filter(|s| s.fitted).count(),
                c.rms_counts()
            ));
        }
        None => {
            ui.label(RichText::new("No calibration yet: run the fit first.").color(colors::MUTED));
        }
    }
    ui.horizontal(|ui| {
        if ui
            .add_enabled(
                state.calibration.is_some(),
                egui::Button::new("Save bundle…").min_size(egui::vec2(140.0, 28.0)),
            )
            .on_hover_text("Write the calibrated array (TOML) that localization and tracking load")
            .on_disabled_hover_text("Run the fit first")
            .clicked()
        {
            commands.push(Command::OpenDialog(DialogRequest {
                purpose: DialogPurpose::SaveBundle,
                directory: session_dir.clone(),
                file_name: Some("bundle.toml".into()),
            }));
        }
        // No dialog needed (and works where no file dialog can open, e.g. a bare X server).
        if let Some(dir) = &session_dir
            && ui
                .add_enabled(
                    state.calibration.is_some(),
                    egui::Button::new("Save into the session folder"),
                )
                .on_hover_text(
                    "Write bundle.toml into the session folder (a timestamped name if one exists)",
                )
                .on_disabled_hover_text("Run the fit first")
                .clicked()
        {
            commands.push(Command::DialogAnswered(DialogAnswer {
                purpose: DialogPurpose::SaveBundle,
                path: Some(free_name(dir, "bundle", ".toml")),
            }));
        }
    });

    ui.add_space(12.0);
    widgets::section_heading(ui, "Report");
    ui.label(
        "The summary table (text and CSV), every point's error (CSV), per-sensor results and the \
         convergence history (CSV), error maps per height and convergence plots per sensor (PNG).",
    );
    ui.horizontal(|ui| {
        if ui
            .add_enabled(
                state.calibration.is_some() && state.report_job.is_none(),
                egui::Button::new("Write report…").min_size(egui::vec2(140.0, 28.0)),
            )
            .on_hover_text("Choose a folder; the files are written on a worker thread")
            .on_disabled_hover_text(if state.report_job.is_some() {
                "A report is being written"
            } else {
                "Run the fit first"
            })
            .clicked()
        {
            commands.push(Command::OpenDialog(DialogRequest {
                purpose: DialogPurpose::ReportDir,
                directory: session_dir.clone(),
                file_name: Some("report".into()),
            }));
        }
        if let Some(dir) = &session_dir
            && ui
                .add_enabled(
                    state.calibration.is_some() && state.report_job.is_none(),
                    egui::Button::new("Write into the session folder"),
                )
                .on_hover_text(
                    "Write the report into report/ in the session folder (a timestamped name if it exists)",
                )
                .on_disabled_hover_text("Run the fit first")
                .clicked()
        {
            commands.push(Command::DialogAnswered(DialogAnswer {
                purpose: DialogPurpose::ReportDir,
                path: Some(free_name(dir, "report", "")),
            }));
        }
        if let Some(job) = &state.report_job {
            ui.spinner();
            ui.label(format!(
                "writing… {:.1} s",
                job.started.elapsed().as_secs_f64()
            ));
        }
    });

    ui.add_space(12.0);
    widgets::section_heading(ui, "Written");
    if state.exported.is_empty() {
        ui.label(RichText::new("Nothing yet.").color(colors::MUTED));
    }
    egui::ScrollArea::vertical()
        .auto_shrink([false, false])
        .show(ui, |ui| {
            egui::Grid::new("exported-grid")
                .num_columns(2)
                .striped(true)
                .spacing([12.0, 4.0])
                .show(ui, |ui| {
                    for (what, path) in &state.exported {
                        ui.label(what);
                        ui.label(RichText::new(path.display().to_string()).monospace());
                        ui.end_row();
                    }
                });
        });
}

/// `dir/{stem}{ext}`, or with a timestamp when that exists, so nothing earlier is overwritten.
fn free_name(dir: &std::path::Path, stem: &str, ext: &str) -> std::path::PathBuf {
    let plain = dir.join(format!("{stem}{ext}"));
    if !plain.exists() {
        return plain;
    }
    let stamp = chrono::Local::now().format("%Y%m%d-%H%M%S");
    dir.join(format!("{stem}-{stamp}{ext}"))
}

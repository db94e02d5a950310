//! Export: save the calibration bundle and write the report; list what was written where.

use egui::{RichText, Ui};

use crate::command::{Command, Commands};
use crate::results::Stage;
use crate::ui_command::UiCommand;
use crate::views::ScreenContext;
use crate::widgets::{self, colors};

pub fn show(ui: &mut Ui, cx: &mut ScreenContext<'_>) {
    let (state, commands) = (cx.state, &mut *cx.commands);
    let session_dir = state
        .session
        .as_ref()
        .map(|a| a.session.dir().to_path_buf());
    let report_task = state.tasks().and_then(|t| t.report.as_ref());
    widgets::section_heading(ui, "Calibration bundle");
    if let Some(active) = &state.session {
        widgets::active_fit_line(ui, active);
        fit_to_export(
            ui,
            active,
            state.tasks().is_some_and(|t| t.fit.is_some()),
            commands,
        );
    }
    widgets::stale_note(ui, state.results(), Stage::Fit);
    match state.calibration() {
        Some(c) => {
            ui.label(format!(
                "{} fit of {} sensors, solver misfit {} rms",
                c.method,
                c.sensors.iter().filter(|s| s.fitted).count(),
                state
                    .session
                    .as_ref()
                    .map_or(magcal_core::display_unit::DisplayUnit::Counts, |a| a
                        .display_unit(),)
                    .format(c.rms_counts(), 2)
            ));
        }
        None => match state.results().and_then(|r| r.fit.as_ref()) {
            // Restored from the session: its bundle, without the convergence history.
            Some(fit) => {
                ui.label(&fit.value.summary);
            }
            None => {
                ui.label(
                    RichText::new("No calibration yet: run the fit first.").color(colors::MUTED),
                );
            }
        },
    }
    ui.horizontal(|ui| {
        UiCommand::SaveBundle
            .styled()
            .min_size(egui::vec2(140.0, 28.0))
            .show(ui, state, commands);
        // No dialog needed (and works where no file dialog can open, e.g. a bare X server).
        if session_dir.is_some() {
            UiCommand::SaveBundleInSession.button(ui, state, commands);
        }
    });

    ui.add_space(12.0);
    widgets::section_heading(ui, "Report");
    ui.label(
        "One self-contained HTML file (report.html: tables and figures inline, printable to PDF): \
         the session, rig, fit and its settings, what was left out, before/after tables, error \
         maps per height, cross-validation, the Cramér–Rao map, per-sensor results, convergence. \
         Written for the active fit, as `magcal report` writes it.",
    );
    ui.horizontal(|ui| {
        UiCommand::WriteReport
            .styled()
            .min_size(egui::vec2(140.0, 28.0))
            .show(ui, state, commands);
        if session_dir.is_some() {
            UiCommand::WriteReportInSession.button(ui, state, commands);
        }
        if let Some(job) = report_task {
            crate::repaint::busy_indicator(ui);
            ui.label(format!("writing… {:.1} s", job.task.seconds()));
        }
    });

    ui.add_space(12.0);
    widgets::section_heading(ui, "Written");
    let exported = state.results().map_or(&[][..], |r| r.exported.as_slice());
    widgets::stale_note(ui, state.results(), Stage::Export);
    if exported.is_empty() {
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
                    for (what, path) in exported.iter().map(|e| &e.value) {
                        ui.label(what);
                        ui.label(RichText::new(path.display().to_string()).monospace());
                        ui.end_row();
                    }
                });
        });
}

/// Which of the session's fits the bundle and report are written for: the active one unless
/// the operator picks another, which then becomes the active fit (one active fit, so the
/// report's tables, the error maps and the exported bundle are always of the same fit).
fn fit_to_export(
    ui: &mut Ui,
    active: &crate::state::ActiveSession,
    fitting: bool,
    commands: &mut Commands,
) {
    let history = active.session.fits();
    if history.fits.is_empty() {
        return;
    }
    ui.horizontal(|ui| {
        let l = ui.label("Fit to export");
        let shown = history.active().map_or_else(
            || "none active".to_string(),
            |f| f.summary_in(active.display_unit()),
        );
        egui::ComboBox::from_id_salt("export-fit")
            .selected_text(shown)
            .width(520.0)
            .show_ui(ui, |ui| {
                for fit in history.fits.iter().rev() {
                    let is_active = history.active == Some(fit.id);
                    let activate = Command::ActivateFit(fit.id);
                    let refusal = activate.refusal_in(active.read_only.as_deref());
                    if ui
                        .add_enabled(
                            !fitting && refusal.is_none(),
                            egui::Button::selectable(
                                is_active,
                                fit.summary_in(active.display_unit()),
                            ),
                        )
                        .on_disabled_hover_text(refusal.unwrap_or_default())
                        .clicked()
                        && !is_active
                    {
                        commands.push(activate);
                    }
                }
            })
            .response
            .labelled_by(l.id)
            .on_hover_text(
                "The active fit is exported. Choosing another makes it the active fit (Error \
                 maps, Track and Health switch to it too)",
            );
    });
}

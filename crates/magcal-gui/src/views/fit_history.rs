//! What the Fit screens (platform and freehand) share: the session's fits with Make active,
//! and what the screen says before there is a calibration.

use egui::{RichText, Ui};

use crate::command::{Command, Commands};
use crate::state::AppState;
use crate::ui_command::UiCommand;
use crate::widgets::colors;

/// What the Fit screen says with no calibration: how far the protocol is, and what to do.
pub fn empty_state_text(state: &AppState) -> String {
    let Some(active) = &state.session else {
        return "No session is open: create or open one on the Start screen.".into();
    };
    // A session whose files disagree is refused, and says why, before any step count.
    if let Err(e) = active.session.check_fit_files(true) {
        return format!("This session cannot be fitted: {e}");
    }
    let (captured, total) = (active.captured_count(), active.step_count());
    if active.protocol_complete() {
        format!(
            "The protocol is complete ({captured} of {total} steps captured{}). No calibration \
             yet: run the fit ({}, above).",
            match total - captured {
                0 => String::new(),
                skipped => format!(", {skipped} skipped"),
            },
            UiCommand::StartFit.text(state)
        )
    } else {
        format!(
            "No calibration yet. Capture the protocol ({captured} of {total} steps captured so \
             far), then run the fit."
        )
    }
}

/// Every fit of the session (its `fits/`, also those of earlier runs), newest first: method,
/// time, rms, held-out error once evaluated; the active one marked, any other made active by
/// the operator.
pub(crate) fn fit_history(ui: &mut Ui, state: &AppState, running: bool, commands: &mut Commands) {
    let Some(active) = &state.session else {
        return;
    };
    let history = active.session.fits();
    if history.fits.is_empty() {
        return;
    }
    egui::CollapsingHeader::new(format!("Fits of this session ({})", history.fits.len()))
        .id_salt("fit-history")
        .default_open(true)
        .show(ui, |ui| {
            egui::ScrollArea::vertical()
                .id_salt("fit-history-scroll")
                .max_height(110.0)
                .show(ui, |ui| {
                    for fit in history.fits.iter().rev() {
                        let is_active = history.active == Some(fit.id);
                        ui.horizontal(|ui| {
                            let activate = Command::ActivateFit(fit.id);
                            // Off while a fit runs, and in a window that may not write the
                            // session's choice of fit.
                            let refusal = activate
                                .refusal_in(active.read_only.as_deref())
                                .or_else(|| running.then(|| "A fit is running".to_string()));
                            if is_active {
                                ui.label(RichText::new("● active").strong().color(colors::OK));
                            } else if ui
                                .add_enabled(refusal.is_none(), egui::Button::new("Make active"))
                                .on_hover_text(format!(
                                    "Make fit {} the active fit: Error maps, Track, Health and \
                                     Export then use it; what was made from the current one \
                                     goes stale",
                                    fit.id
                                ))
                                .on_disabled_hover_text(refusal.unwrap_or_default())
                                .clicked()
                            {
                                commands.push(activate);
                            }
                            // Method, time, misfit, held-out error, what was excluded, the
                            // input's digest and, for a fit kept but not made active, why.
                            let mut line = fit.summary_in(active.display_unit());
                            if fit.held_out_error_mm.is_none() {
                                line.push_str(" · held-out: not evaluated");
                            }
                            line.push_str(&format!(" · input {}", fit.short_digest()));
                            // Truncated to the window (the whole line on hover): a line
                            // wider than the window widened the screen and cut the plots.
                            ui.add(egui::Label::new(RichText::new(&line).monospace()).truncate())
                                .on_hover_text(&line);
                        });
                        if let Some(why) = &fit.not_made_active {
                            ui.indent(("fit-not-active", fit.id), |ui| {
                                ui.add(
                                    egui::Label::new(RichText::new(why).color(colors::WARN)).wrap(),
                                );
                            });
                        }
                    }
                });
        });
}

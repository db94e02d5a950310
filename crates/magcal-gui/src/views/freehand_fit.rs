//! The Fit screen of a freehand session (SPEC §6.2): the freehand fit, every pose estimated
//! with the sensors, in the frame the operator chooses (the rig's nominal layout, anchor poses,
//! or the sensors of the active bundle); it runs as a background task and becomes a fit of the
//! session like any other.

use egui::{RichText, Ui};

use crate::command::{Command, Commands};
use crate::freehand::{FrameKind, FreehandCommand};
use crate::state::AppState;
use crate::ui_command::UiCommand;
use crate::widgets::colors;

/// Draws the freehand fit's controls when the open session is a freehand one; false otherwise
/// (the platform fit's screen is drawn instead).
pub fn show(ui: &mut Ui, state: &AppState, commands: &mut Commands) -> bool {
    let Some(active) = &state.session else {
        return false;
    };
    if !active.session.protocol.is_freehand() {
        return false;
    }
    let fh = &active.freehand;
    let running = fh.fit.is_some();
    ui.label(RichText::new("Freehand fit: every pose estimated with the sensors").size(18.0));
    ui.label(
        RichText::new(
            "The data cannot see where the whole array sits nor its scale (the sensors' \
             gains trade with it, whatever the magnet's moment): both are fixed by the \
             reference chosen here.",
        )
        .color(colors::MUTED),
    );
    let coverage = fh
        .coverage
        .as_ref()
        .and_then(|w| w.latest.as_ref())
        .map(|s| format!("; {}", s.coverage.describe()))
        .unwrap_or_default();
    ui.label(format!(
        "{} freehand captures filed{coverage}",
        crate::freehand::filed_count(&active.session)
    ));
    ui.horizontal(|ui| {
        ui.label("Frame by");
        let has_bundle = active.results.fit.is_some();
        egui::ComboBox::from_id_salt("freehand-frame")
            .selected_text(fh.frame.label())
            .show_ui(ui, |ui| {
                for kind in FrameKind::ALL {
                    let enabled = kind != FrameKind::ActiveBundle || has_bundle;
                    if ui
                        .add_enabled(
                            enabled,
                            egui::Button::selectable(fh.frame == kind, kind.label()),
                        )
                        .on_disabled_hover_text("There is no active bundle yet")
                        .clicked()
                    {
                        commands.push(Command::Freehand(FreehandCommand::SetFrame(kind)));
                    }
                }
            });
        // The table's StartFit: for a freehand session it runs the freehand fit.
        UiCommand::StartFit
            .styled()
            .strong()
            .min_size(egui::vec2(110.0, 30.0))
            .show(ui, state, commands);
        if running {
            UiCommand::CancelFit
                .styled()
                .min_size(egui::vec2(100.0, 30.0))
                .show(ui, state, commands);
            crate::repaint::busy_indicator(ui);
            ui.label("fitting…");
        }
    });
    for line in &fh.fit_summary {
        ui.label(line);
    }
    if state.has_fit() {
        crate::widgets::active_fit_line(ui, active);
    } else {
        // What the platform screen says without a fit ("run the fit (Fit freehand, above)"),
        // not the other screens' "run a fit on the Fit screen".
        ui.label(
            RichText::new(crate::views::fit_history::empty_state_text(state)).color(colors::MUTED),
        );
    }
    // The session's fits, as on a platform session's screen (the core's history and choice).
    crate::views::fit_history::fit_history(ui, state, running, commands);
    true
}

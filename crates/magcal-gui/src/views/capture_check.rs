//! The capture check's row in the capture panel (Protocol and Live screens): what the check of
//! the current step says, "Capture anyway" when it holds the capture, and the pose tolerance
//! (a persisted setting).

use egui::{RichText, Ui};

use crate::capture_check::describe;
use crate::command::{Command, Commands};
use crate::state::{ActiveSession, AppState};
use crate::ui_command::UiCommand;
use crate::widgets::colors;

/// The check row of step `step`; nothing without a frame source (nothing to check).
pub fn show(
    ui: &mut Ui,
    active: &ActiveSession,
    state: &AppState,
    step: usize,
    commands: &mut Commands,
) {
    if state.source.is_none() {
        return;
    }
    let check = &active.capture_check;
    if let Some(why) = &check.unavailable {
        ui.label(RichText::new(why).color(colors::MUTED));
        return;
    }
    if check.is_accepted(step) {
        ui.label(
            RichText::new(format!(
                "Capturing step {} against the check; the session notes it.",
                step + 1
            ))
            .color(colors::WARN),
        );
    } else if let Some(c) = check.for_step(step) {
        let (text, holds) = describe(c, active.auto_capture.on);
        if holds {
            ui.horizontal_wrapped(|ui| {
                ui.label(RichText::new(text).color(colors::WARN));
                UiCommand::CaptureAnyway.button(ui, state, commands);
            });
        } else {
            ui.label(RichText::new(text).color(colors::MUTED));
        }
    }
    tolerance_row(ui, state, commands);
}

/// The pose tolerance the check holds a pose to.
fn tolerance_row(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    let tolerance = state.persisted.settings.pose_tolerance();
    let (mut mm, mut deg) = (tolerance.position_mm, tolerance.angle_deg);
    ui.horizontal(|ui| {
        ui.label(RichText::new("Pose tolerance").color(colors::MUTED));
        let a = ui
            .add(
                egui::DragValue::new(&mut mm)
                    .range(0.5..=1000.0)
                    .speed(0.5)
                    .suffix(" mm"),
            )
            .on_hover_text(
                "A magnet located farther than this from the step's pose holds the capture back",
            );
        let b = ui
            .add(
                egui::DragValue::new(&mut deg)
                    .range(0.5..=180.0)
                    .speed(0.5)
                    .suffix("°"),
            )
            .on_hover_text(
                "A magnet pointing farther than this from the step's direction holds the capture \
                 back",
            );
        if a.changed() || b.changed() {
            commands.push(Command::SetPoseTolerance {
                position_mm: mm,
                angle_deg: deg,
            });
        }
    });
}

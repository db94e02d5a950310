//! The Health screen: runs the sensor health check off the UI thread and shows
//! [`super::health`]'s view over its report, turning the view's actions into commands.

use egui::RichText;

use crate::results::Stage;
use crate::state::ActiveSession;
use crate::ui_command::UiCommand;
use crate::views::ScreenContext;
use crate::views::health::{self, HealthExtras};
use crate::widgets::colors;
use magcal_core::exclusions::ExclusionTarget;

/// Says so when the report was checked against another fit than the active one (or none).
pub fn checked_fit_note(
    record: &crate::results::HealthRecord,
    active: &ActiveSession,
) -> Option<String> {
    let report = &record.report;
    let current = crate::views::health::fit_name(active);
    match (&report.fit, current) {
        // By the window's names of the fits: the report's source may carry more words (a
        // freehand bundle's frame) than the name it was checked under.
        (Some(checked), Some(current)) if record.fit_name.as_deref() != Some(current.as_str()) => {
            Some(format!(
                "This report was checked against {}, an earlier fit, not the active {current}: \
                 check again for findings of the active fit.",
                checked.source
            ))
        }
        (Some(checked), None) => Some(format!(
            "This report was checked against {}, which is no longer active.",
            checked.source
        )),
        (None, Some(current)) => Some(format!(
            "This report has the capture checks only: it was made before {current}. Check \
             again for the gain, axes, residual and moved checks."
        )),
        _ => None,
    }
}

pub fn show(ui: &mut egui::Ui, cx: &mut ScreenContext<'_>) {
    let (state, view_state, commands) = (cx.state, &mut cx.views.health, &mut *cx.commands);
    let Some(active) = &state.session else {
        ui.label("Open or create a session first: the health check reads its captures.");
        return;
    };
    if health::check::tabs(ui) == health::check::HealthTab::Check {
        health::check::show(ui, state, commands);
        return;
    }
    ui.horizontal(|ui| {
        let running = active.tasks.health.is_some();
        UiCommand::RunHealthCheck.button(ui, state, commands);
        if running {
            // Not egui's spinner: it asks for a frame every frame (see repaint.rs).
            crate::repaint::busy_indicator(ui);
            ui.label("checking…");
        }
        if !active.session.exclusions().is_empty() {
            ui.separator();
            ui.label(format!(
                "{} exclusion(s) will apply to the next fit",
                active.session.exclusions().items.len()
            ));
            UiCommand::ClearExclusions.button(ui, state, commands);
        }
    });
    crate::widgets::active_fit_line(ui, active);
    ui.separator();
    let Some(record) = active.results.health.as_ref().map(|h| &h.value) else {
        // The button's label names the fit it checks against; point at it, not at a name.
        ui.label("No health report yet: press the Check button above.");
        return;
    };
    // A report of an earlier fit or captures stays readable, marked; it is drawn with the fit
    // it was checked against, never with a later one.
    crate::widgets::stale_note(ui, Some(&active.results), Stage::Health);
    let report = &record.report;
    if let Some(note) = checked_fit_note(record, active) {
        ui.add(egui::Label::new(RichText::new(note).strong().color(colors::WARN)).wrap());
    }
    let excluded: Vec<ExclusionTarget> = active
        .session
        .exclusions()
        .items
        .iter()
        .map(|e| e.target)
        .collect();
    let captures = active.session.effective_captures();
    let extras = HealthExtras {
        captures: Some(&captures),
        calibration: record.calibration.as_deref(),
        excluded: &excluded,
        exclusions: Some(active.session.exclusions()),
        recapture_unavailable: None,
    };
    health::show(
        ui,
        view_state,
        report,
        &active.session.rig,
        &extras,
        active.read_only.as_deref(),
        commands,
    );
}

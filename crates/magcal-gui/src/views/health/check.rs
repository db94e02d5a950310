//! The Check tab of Health (SPEC §5.3): has anything changed since calibration? The session's
//! freehand frames checked against the active bundle by the core
//! ([`magcal_core::change_check`]) in a background task: per sensor the change in position,
//! gains and axes with its uncertainty and verdict, the changed sensors named, the array's
//! verdict.

use egui::{RichText, Ui};

use crate::command::{Command, Commands};
use crate::freehand::FreehandCommand;
use crate::state::AppState;
use crate::widgets::colors;
use magcal_core::change_check::{ArrayVerdict, Change, Verdict};

/// Which tab of Health is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HealthTab {
    #[default]
    Sensors,
    Check,
}

/// The tab strip; the tab chosen is kept in egui's memory (per window).
pub fn tabs(ui: &mut Ui) -> HealthTab {
    let id = egui::Id::unique("health-tab");
    let mut tab: HealthTab = ui.data(|d| d.get_temp(id)).unwrap_or_default();
    ui.horizontal(|ui| {
        ui.selectable_value(&mut tab, HealthTab::Sensors, "Sensor health");
        ui.selectable_value(&mut tab, HealthTab::Check, "Check: has anything changed?");
    });
    ui.data_mut(|d| d.insert_temp(id, tab));
    ui.separator();
    tab
}

fn verdict_color(v: Verdict) -> egui::Color32 {
    match v {
        Verdict::Unchanged => colors::OK,
        Verdict::Changed => colors::FAIL,
        Verdict::CannotTell => colors::WARN,
    }
}

fn change_text(c: &Change, scale: f64, unit: &str, digits: usize) -> RichText {
    RichText::new(change_words(c, scale, unit, digits)).color(verdict_color(c.verdict))
}

/// "0.00 ± 5.64 mm": a change that rounds to zero reads as 0.00, not "-0.00" (a sign that
/// says nothing).
fn change_words(c: &Change, scale: f64, unit: &str, digits: usize) -> String {
    let p = 10f64.powi(digits as i32);
    // Adding 0.0 turns a rounded −0.0 into +0.0.
    let value = (c.value * scale * p).round() / p + 0.0;
    format!("{value:.digits$} ± {:.digits$} {unit}", c.std * scale)
}

pub fn show(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    let Some(active) = &state.session else {
        ui.label("Open a session with a freehand recording first.");
        return;
    };
    let fh = &active.freehand;
    let running = fh.check.is_some();
    ui.label(
        "A minute of freehand frames (the magnet moved through the volume) checked against the \
         active bundle: each sensor's change in position, gains and axes since it, with its \
         uncertainty.",
    );
    ui.horizontal(|ui| {
        let label = match crate::views::health::fit_name(active) {
            Some(name) => format!("Check against {name}"),
            None => "Check (needs an active bundle)".into(),
        };
        if ui
            .add_enabled(
                !running && active.results.fit.is_some(),
                egui::Button::new(label),
            )
            .on_hover_text(
                "Fit the freehand frames with the bundle's sensors held as the frame and compare",
            )
            .on_disabled_hover_text("Fit first: the check compares with the active bundle")
            .clicked()
        {
            commands.push(Command::Freehand(FreehandCommand::RunCheck));
        }
        if running {
            crate::repaint::busy_indicator(ui);
            ui.label("checking…");
        }
    });
    // What counts as a change (the command line's --…-tolerance options).
    ui.horizontal(|ui| {
        let o = &fh.check_options;
        let (p, g, a) = crate::freehand::TOLERANCE_RANGES;
        let mut position_mm = o.position_tolerance_m * 1e3;
        let mut gain_percent = o.gain_tolerance * 100.0;
        let mut axis_deg = o.axis_tolerance_rad.to_degrees();
        let mut changed = false;
        ui.label("Changed beyond: moved");
        changed |= ui
            .add(
                egui::DragValue::new(&mut position_mm)
                    .range(p.0..=p.1)
                    .speed(0.05)
                    .suffix(" mm"),
            )
            .changed();
        ui.label("gain");
        changed |= ui
            .add(
                egui::DragValue::new(&mut gain_percent)
                    .range(g.0..=g.1)
                    .speed(0.05)
                    .suffix(" %"),
            )
            .changed();
        ui.label("axis");
        changed |= ui
            .add(
                egui::DragValue::new(&mut axis_deg)
                    .range(a.0..=a.1)
                    .speed(0.05)
                    .suffix("°"),
            )
            .changed();
        ui.label(format!("and {} σ", o.sigmas));
        if changed {
            commands.push(Command::Freehand(FreehandCommand::SetCheckTolerances {
                position_mm,
                gain_percent,
                axis_deg,
            }));
        }
    });
    // An earlier calibration's bundle (a session made only to check has no fit of its own).
    ui.horizontal(|ui| {
        let id = egui::Id::unique("check-bundle-path");
        let mut path: String = ui.data(|d| d.get_temp(id)).unwrap_or_default();
        let l = ui.label("or against the bundle file");
        ui.add(
            egui::TextEdit::singleline(&mut path)
                .hint_text("fits/fit-001-bundle.toml of an earlier session")
                .desired_width(420.0),
        )
        .labelled_by(l.id);
        if ui
            .add_enabled(
                !running && !path.trim().is_empty(),
                egui::Button::new("Check against the file"),
            )
            .clicked()
        {
            commands.push(Command::Freehand(FreehandCommand::RunCheckAgainstFile(
                path.trim().into(),
            )));
        }
        ui.data_mut(|d| d.insert_temp(id, path));
    });
    if let Some(e) = &fh.check_error {
        ui.label(RichText::new(e).color(colors::FAIL));
    }
    let Some(record) = &fh.check_result else {
        ui.label("No check yet.");
        return;
    };
    let report = &record.report;
    let color = match report.verdict {
        ArrayVerdict::StillTracks => colors::OK,
        ArrayVerdict::NeedsRecalibration => colors::FAIL,
        ArrayVerdict::CannotTell => colors::WARN,
    };
    ui.label(
        RichText::new(format!("Array: {}", report.verdict.as_str()))
            .size(20.0)
            .strong()
            .color(color),
    );
    ui.label(report.headline());
    let changed = report.changed_ids();
    if !changed.is_empty() {
        let names: Vec<String> = changed.iter().map(|id| format!("sensor {id}")).collect();
        ui.label(
            RichText::new(format!("Changed: {}", names.join(", ")))
                .strong()
                .color(colors::FAIL),
        );
    }
    ui.label(
        RichText::new(format!(
            "against {} ({:.1} s); changed beyond the tolerance (moved {:.1} mm, gain {:.1} %, \
             axis {:.1}°) and {} σ",
            record.against,
            record.seconds,
            report.options.position_tolerance_m * 1e3,
            report.options.gain_tolerance * 100.0,
            report.options.axis_tolerance_rad.to_degrees(),
            report.options.sigmas
        ))
        .color(colors::MUTED),
    );
    ui.add_space(4.0);
    egui::ScrollArea::vertical()
        .auto_shrink([false, false])
        .show(ui, |ui| {
            egui::Grid::new("change-check")
                .striped(true)
                .num_columns(9)
                .show(ui, |ui| {
                    for h in [
                        "sensor", "verdict", "moved", "gain x", "gain y", "gain z", "axis x",
                        "axis y", "axis z",
                    ] {
                        ui.label(RichText::new(h).strong());
                    }
                    ui.end_row();
                    for s in &report.sensors {
                        ui.label(format!("sensor {}", s.id));
                        if !s.checked {
                            ui.label(RichText::new("not checked").color(colors::MUTED));
                            ui.end_row();
                            continue;
                        }
                        ui.label(
                            RichText::new(s.verdict.as_str())
                                .strong()
                                .color(verdict_color(s.verdict)),
                        );
                        ui.label(change_text(&s.position, 1e3, "mm", 2));
                        for g in &s.gain {
                            ui.label(change_text(g, 100.0, "%", 2));
                        }
                        for a in &s.axis {
                            ui.label(change_text(a, 180.0 / std::f64::consts::PI, "°", 2));
                        }
                        ui.end_row();
                    }
                });
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_change_that_rounds_to_zero_has_no_sign() {
        let change = |value: f64| Change {
            value,
            std: 0.0591,
            verdict: Verdict::CannotTell,
        };
        assert_eq!(change_words(&change(-4e-5), 100.0, "%", 2), "0.00 ± 5.91 %");
        assert_eq!(
            change_words(&change(-4e-4), 100.0, "%", 2),
            "-0.04 ± 5.91 %"
        );
        assert_eq!(change_words(&change(3e-3), 1e3, "mm", 2), "3.00 ± 59.10 mm");
    }
}

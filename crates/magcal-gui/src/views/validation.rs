//! The cross-validation tab of the error maps: leave-one-height-out refits of the kept
//! calibration, the per-fold table and the overall figures next to the after-calibration ones.

use egui::{RichText, Ui};
use egui_plot::{Bar, BarChart, Plot};

use crate::command::Commands;
use crate::geometry::MM_PER_M;
use crate::results::Stage;
use crate::state::AppState;
use crate::ui_command::UiCommand;
use crate::validation::CrossValidationOutcome;
use crate::widgets::{self, colors};
use magcal_core::evaluation::{ErrorSummary, EvaluationSet};

/// Row label of a fold, "y = 100 mm".
pub fn fold_label(height_m: f64) -> String {
    format!("y = {:.0} mm", height_m * MM_PER_M)
}

/// Row label of the kept calibration's figures on one evaluation set, "after calibration
/// (calibration poses)".
pub fn after_row_label(set: EvaluationSet) -> String {
    format!("after calibration ({})", set.heading().0.to_lowercase())
}

/// How the table prints a millimetre or degree figure (tests compare against it).
pub fn figure(v: f64) -> String {
    format!("{v:.3}")
}

pub fn show(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    widgets::section_heading(ui, "Leave-one-height-out cross-validation");
    // How many folds, or why there are none (the core's rule, the button's reason too).
    let plan = match crate::ui_command::cross_validation_folds(state) {
        Some(Ok(n)) => format!(" {n} heights: {n} fits with the kept fit's method and exclusions."),
        Some(Err(why)) => format!(" Not available for this session: {why}."),
        None => String::new(),
    };
    ui.label(
        RichText::new(format!(
            "Each fold refits the calibration without the poses of one height and locates \
             that height's poses with the fold's fit: the error to expect at poses the calibration \
             has not seen.{plan}"
        ))
        .color(colors::MUTED),
    );
    ui.add_space(4.0);
    ui.horizontal(|ui| {
        let running = state.tasks().and_then(|t| t.cross_validation.as_ref());
        UiCommand::RunCrossValidation.button(ui, state, commands);
        if let Some(run) = running {
            crate::repaint::busy_indicator(ui);
            let (fraction, text) = match &run.progress {
                Some(p) => (
                    p.fraction() as f32,
                    format!(
                        "fold {}/{}: without {} — {} {}/{}",
                        p.fold + 1,
                        p.folds,
                        fold_label(p.height_m),
                        p.fit.method,
                        p.fit.iteration,
                        p.fit.total
                    ),
                ),
                None => (0.0, "starting…".into()),
            };
            ui.add(
                egui::ProgressBar::new(fraction)
                    .desired_width(360.0)
                    .text(text),
            );
            ui.label(format!("{:.1} s", run.run.task.seconds()));
            UiCommand::CancelCrossValidation.button(ui, state, commands);
        }
    });

    widgets::stale_note(ui, state.results(), Stage::CrossValidation);
    let Some(cv) = state
        .results()
        .and_then(|r| r.cross_validation.as_ref())
        .map(|c| &c.value)
    else {
        ui.add_space(12.0);
        ui.label(if state.has_fit() {
            "Not run yet for this calibration."
        } else {
            "No calibration yet: fit the session first."
        });
        return;
    };
    ui.label(
        RichText::new(format!(
            "{} method, {} folds, {}",
            cv.method,
            cv.result.folds.len(),
            if cv.seconds < 1.0 {
                format!("{:.0} ms", cv.seconds * 1e3)
            } else {
                format!("{:.1} s", cv.seconds)
            }
        ))
        .color(colors::MUTED),
    );
    if cv.data_changed {
        ui.label(
            RichText::new(
                "The session's captures or exclusions changed after the kept fit: the folds used \
                 the current ones.",
            )
            .color(colors::WARN),
        );
    }
    ui.add_space(4.0);
    egui::Grid::new("cross-validation-folds")
        .num_columns(10)
        .striped(true)
        .spacing([18.0, 4.0])
        .show(ui, |ui| {
            for h in [
                "held-out height",
                "poses fitted",
                "located",
                "|x| mm",
                "|y| mm",
                "|z| mm",
                "3-D mean mm",
                "3-D max mm",
                "direction °",
                "direction max °",
            ] {
                ui.label(RichText::new(h).strong());
            }
            ui.end_row();
            for f in &cv.result.folds {
                summary_row(
                    ui,
                    &fold_label(f.height_m),
                    &f.poses_fitted.to_string(),
                    &f.evaluation.summary,
                    false,
                );
            }
            summary_row(ui, "all heights", "", &cv.result.summary, false);
            // Next to them, the kept calibration on the poses it was fitted on and, when the
            // session has them, on the held-out test captures.
            let results = state.results();
            let fitted = results
                .and_then(|r| r.fit.as_ref())
                .and_then(|f| f.value.input.as_ref())
                .map(|i| i.used_pose_indices().len().to_string())
                .unwrap_or_default();
            let evaluation = results.and_then(|r| r.current_evaluation());
            for e in evaluation.iter().flat_map(|all| all.iter()) {
                summary_row(ui, &after_row_label(e.set), &fitted, &e.after.summary, true);
            }
        });
    let failures: usize = cv
        .result
        .folds
        .iter()
        .map(|f| f.evaluation.failures.len())
        .sum();
    let s = &cv.result.summary;
    let mut note = format!(
        "{}/{} held-out points converged from a cold start",
        s.converged, s.points
    );
    if failures > 0 {
        note.push_str(&format!(", {failures} could not be located"));
    }
    note.push_str(
        ". Errors are against the nominal poses; an outer height is extrapolated by its fold, so \
         expect it to be the worst.",
    );
    ui.label(RichText::new(note).color(colors::MUTED));
    ui.add_space(6.0);
    per_height_chart(ui, state, cv, (ui.available_height() - 10.0).max(200.0));
}

/// Mean 3-D error per height: each fold on its left-out height against the kept calibration
/// on the same poses (which it was fitted on: the calibration-pose evaluation, also when the
/// session has held-out test captures).
fn per_height_chart(ui: &mut Ui, state: &AppState, cv: &CrossValidationOutcome, height: f32) {
    let fitted_evaluation = state
        .results()
        .and_then(|r| r.current_evaluation())
        .and_then(|all| all.calibration_poses.as_ref());
    ui.label(
        RichText::new("Mean 3-D position error per height (mm): left out of the fit vs fitted")
            .strong(),
    );
    let mut held_out = Vec::new();
    let mut fitted = Vec::new();
    for (k, f) in cv.result.folds.iter().enumerate() {
        let x = k as f64 + 1.0;
        held_out.push(
            Bar::new(x - 0.2, f.evaluation.summary.mean_position_3d_mm)
                .width(0.38)
                .name(format!("{} left out", fold_label(f.height_m))),
        );
        if let Some(e) = fitted_evaluation {
            let at_height: Vec<_> = e
                .after
                .points
                .iter()
                .filter(|p| (p.nominal.position_m.y - f.height_m).abs() < 1e-3)
                .cloned()
                .collect();
            if !at_height.is_empty() {
                fitted.push(
                    Bar::new(x + 0.2, ErrorSummary::of(&at_height).mean_position_3d_mm)
                        .width(0.38)
                        .name(format!("{} fitted", fold_label(f.height_m))),
                );
            }
        }
    }
    let labels: Vec<String> = cv
        .result
        .folds
        .iter()
        .map(|f| fold_label(f.height_m))
        .collect();
    // The legend above the plot: inside, it sat over the bars.
    widgets::legend_row(
        ui,
        &[
            ("left out (cross-validated)", colors::ACCENT),
            ("fitted (after calibration)", colors::MUTED),
        ],
    );
    let plot = Plot::new("cross-validation-bars")
        .height(height - 24.0)
        .y_axis_label("mm")
        .include_y(0.0)
        .allow_scroll(false)
        .allow_drag(false)
        .allow_zoom(false)
        .x_grid_spacer(egui_plot::uniform_grid_spacer(|_| [1.0, 1.0, 1.0]))
        .x_axis_formatter(move |mark, _| {
            let k = mark.value.round();
            if (mark.value - k).abs() < 1e-6 && k >= 1.0 {
                labels.get(k as usize - 1).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .show(ui, |plot| {
            plot.bar_chart(
                BarChart::new("left out (cross-validated)", held_out).color(colors::ACCENT),
            );
            plot.bar_chart(
                BarChart::new("fitted (after calibration)", fitted).color(colors::MUTED),
            );
        });
    widgets::name_plot(&plot.response, "cross-validation bars plot");
}

fn summary_row(ui: &mut Ui, label: &str, fitted: &str, s: &ErrorSummary, muted: bool) {
    let text = |t: String| {
        let t = RichText::new(t).monospace();
        if muted { t.color(colors::MUTED) } else { t }
    };
    ui.label(text(label.to_string()));
    ui.label(text(fitted.to_string()));
    ui.label(text(s.points.to_string()));
    let p = s.mean_abs_position_mm;
    for v in [
        p.x,
        p.y,
        p.z,
        s.mean_position_3d_mm,
        s.max_position_3d_mm,
        s.mean_direction_deg,
        s.max_direction_deg,
    ] {
        ui.label(text(figure(v)));
    }
    ui.end_row();
}

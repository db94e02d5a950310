//! Error maps: localization error before and after calibration at each evaluated point, per
//! height — a top view coloured by error with the error vectors, bars per point, and the
//! paper's summary table. A session with `test` captures has two evaluations, picked with the
//! "Evaluation set" selector: the calibration poses (per height; optimistic, the fit has seen
//! them) and the held-out test captures, each with its own table. Two more tabs validate the calibration: leave-one-height-out
//! cross-validation ([`super::validation`]) and the Cramér–Rao map ([`super::cramer_rao`]).

use egui::{RichText, Ui};
use egui_plot::{Arrows, Bar, BarChart, MarkerShape, Plot, PlotPoints, Points};

use crate::command::Commands;
use crate::geometry::{self, MM_PER_M, Projection};
use crate::results::Stage;
use crate::state::AppState;
use crate::ui_command::UiCommand;
use crate::views::ScreenContext;
use crate::widgets::{self, colors};
use magcal_core::evaluation::{
    ErrorSummary, Evaluation, EvaluationSet, Evaluations, ModelEvaluation, PointError,
};

/// The published paper's figures (SPEC §8, from the paper's §4.2 and figs. 17–20): mean
/// absolute error per axis over its 33 evaluation points, on its own 32-sensor array. They are
/// the paper's measurements, not this session's: shown only beside a rig like the paper's.
pub const PAPER_POSITION_BEFORE_MM: [f64; 3] = [4.14, 3.31, 4.29];
pub const PAPER_POSITION_AFTER_MM: [f64; 3] = [1.76, 1.42, 1.52];
pub const PAPER_DIRECTION_BEFORE_DEG: [f64; 3] = [2.99, 2.73, 3.18];
pub const PAPER_DIRECTION_AFTER_DEG: [f64; 3] = [1.74, 1.48, 1.89];

/// Where the paper rows come from, said beside them.
pub const PAPER_SOURCE: &str = "Hu, Ren et al., \"A Calibration Method for the Magnetic Target \
     Tracking System\", §4.2 and figs. 17–20 (restated in SPEC §8)";

/// A sensor of a rig like the paper's sits this close to one of the built-in (paper's) rig's
/// nominal positions.
pub const PAPER_RIG_TOLERANCE_M: f64 = 0.01;

/// Whether `rig` is laid out like the paper's array (the built-in rig, SPEC §4): as many
/// sensors, each within [`PAPER_RIG_TOLERANCE_M`] of one of the built-in rig's. Only then do the
/// paper's figures compare with this session's; for any other rig they are left out.
pub fn rig_like_papers(rig: &magcal_core::rig::Rig) -> bool {
    let paper = magcal_core::rig::Rig::built_in();
    rig.sensor_count() == paper.sensor_count()
        && rig.sensors.iter().all(|s| {
            paper
                .sensors
                .iter()
                .any(|p| (p.position_m - s.position_m).norm() <= PAPER_RIG_TOLERANCE_M)
        })
}

/// The tabs of the error-maps screen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ErrorMapsTab {
    /// The paper's before/after maps and table.
    #[default]
    BeforeAfter,
    /// Leave-one-height-out cross-validation.
    CrossValidation,
    /// The Cramér–Rao map of the working volume.
    CramerRao,
}

impl ErrorMapsTab {
    pub const ALL: [ErrorMapsTab; 3] = [
        ErrorMapsTab::BeforeAfter,
        ErrorMapsTab::CrossValidation,
        ErrorMapsTab::CramerRao,
    ];

    pub fn title(self) -> &'static str {
        match self {
            ErrorMapsTab::BeforeAfter => "Before / after",
            ErrorMapsTab::CrossValidation => "Cross-validation",
            ErrorMapsTab::CramerRao => "Cramér–Rao map",
        }
    }

    pub fn tooltip(self) -> &'static str {
        match self {
            ErrorMapsTab::BeforeAfter => {
                "Localization error at each evaluated point with the nominal and the calibrated parameters"
            }
            ErrorMapsTab::CrossValidation => {
                "Leave-one-height-out: refit without one height and locate that height's poses"
            }
            ErrorMapsTab::CramerRao => {
                "Expected 1-σ localization error over the working volume for the calibrated array at the measured noise"
            }
        }
    }
}

#[derive(Debug, Clone)]
pub struct ErrorMapsViewState {
    pub tab: ErrorMapsTab,
    /// Which evaluation to show when the session has both (else the one it has).
    pub set: EvaluationSet,
    /// Show the calibrated model's errors (else the nominal's).
    pub after: bool,
    /// Which group of points (a height, or all test poses).
    pub group: usize,
    /// Error vectors are drawn this many times their length.
    pub arrow_scale: f64,
    pub cramer_rao: super::cramer_rao::CramerRaoViewState,
}

impl Default for ErrorMapsViewState {
    fn default() -> Self {
        Self {
            tab: ErrorMapsTab::default(),
            cramer_rao: super::cramer_rao::CramerRaoViewState::default(),
            set: EvaluationSet::HeldOut,
            after: true,
            group: 0,
            arrow_scale: 5.0,
        }
    }
}

/// Points that share a platform height (within 1 mm), in evaluation order.
pub struct PointGroup {
    pub title: String,
    /// Indices into `ModelEvaluation::points` (the same in before and after when both located
    /// the same captures).
    pub capture_indices: Vec<usize>,
}

/// Groups the evaluated points by protocol height; `test` captures (held out from the fit) are
/// titled as such.
pub fn point_groups(e: &Evaluation, heights_m: &[f64]) -> Vec<PointGroup> {
    let held_out = e.set == EvaluationSet::HeldOut;
    let mut groups: Vec<PointGroup> = heights_m
        .iter()
        .map(|h| PointGroup {
            title: if held_out {
                format!("held-out test, y = {:.0} mm", h * MM_PER_M)
            } else {
                format!("y = {:.0} mm", h * MM_PER_M)
            },
            capture_indices: Vec::new(),
        })
        .collect();
    let mut other = PointGroup {
        title: if held_out {
            "held-out test, other heights".into()
        } else {
            "other heights".into()
        },
        capture_indices: Vec::new(),
    };
    let mut seen = std::collections::BTreeSet::new();
    for p in e.after.points.iter().chain(&e.before.points) {
        if !seen.insert(p.capture_index) {
            continue;
        }
        let y = p.nominal.position_m.y;
        match heights_m.iter().position(|h| (h - y).abs() < 1e-3) {
            Some(g) => groups[g].capture_indices.push(p.capture_index),
            None => other.capture_indices.push(p.capture_index),
        }
    }
    groups.retain(|g| !g.capture_indices.is_empty());
    if !other.capture_indices.is_empty() {
        if groups.is_empty() {
            other.title = if held_out {
                "held-out test poses".into()
            } else {
                "all evaluated points".into()
            };
        }
        groups.push(other);
    }
    groups
}

fn point(m: &ModelEvaluation, capture_index: usize) -> Option<&PointError> {
    m.points.iter().find(|p| p.capture_index == capture_index)
}

pub fn show(ui: &mut Ui, cx: &mut ScreenContext<'_>) {
    let (state, view, commands) = (cx.state, &mut cx.views.error_maps, &mut *cx.commands);
    ui.horizontal(|ui| {
        for tab in ErrorMapsTab::ALL {
            ui.selectable_value(&mut view.tab, tab, RichText::new(tab.title()).size(15.0))
                .on_hover_text(tab.tooltip());
        }
    });
    if let Some(active) = &state.session {
        widgets::active_fit_line(ui, active);
    }
    ui.separator();
    match view.tab {
        // Scrolled: at 1024 × 700 the table leaves the maps less than their least height.
        ErrorMapsTab::BeforeAfter => {
            egui::ScrollArea::vertical()
                .id_salt("before-after")
                .auto_shrink([false, false])
                .show(ui, |ui| before_after(ui, state, view, commands));
        }
        ErrorMapsTab::CrossValidation => super::validation::show(ui, state, commands),
        ErrorMapsTab::CramerRao => {
            super::cramer_rao::show(ui, state, &mut view.cramer_rao, commands)
        }
    }
}

/// The evaluation the before/after tab shows: the chosen set when it was evaluated, else the
/// headline one.
pub fn shown_evaluation(all: &Evaluations, chosen: EvaluationSet) -> Option<&Evaluation> {
    all.get(chosen).or_else(|| all.headline())
}

fn before_after(
    ui: &mut Ui,
    state: &AppState,
    view: &mut ErrorMapsViewState,
    commands: &mut Commands,
) {
    ui.horizontal(|ui| {
        let task = state.tasks().and_then(|t| t.evaluation.as_ref());
        UiCommand::Evaluate.button(ui, state, commands);
        if let Some(job) = task {
            crate::repaint::busy_indicator(ui);
            ui.label(format!("locating… {:.1} s", job.task.seconds()));
        }
    });
    let evaluation = state
        .results()
        .and_then(|r| r.evaluation.as_ref())
        .map(|e| &e.value);
    widgets::stale_note(ui, state.results(), Stage::Evaluation);
    let Some(e) = evaluation.and_then(|all| shown_evaluation(all, view.set)) else {
        ui.add_space(20.0);
        ui.label("No evaluation yet: fit the session; the evaluation runs after each fit.");
        return;
    };
    if let Some(all) = evaluation
        && all.iter().count() > 1
    {
        ui.horizontal(|ui| {
            ui.label("Evaluation set");
            for set in all.iter() {
                let (title, detail) = set.set.heading();
                let r = ui
                    .selectable_label(e.set == set.set, title)
                    .on_hover_text(format!("{} points: {detail}", set.after.summary.points));
                if r.clicked() && view.set != set.set {
                    view.set = set.set;
                    view.group = 0;
                }
            }
        });
    }
    let (title, detail) = e.set.heading();
    // Wrapped: the calibration poses' caveat is longer than a narrow window.
    ui.horizontal_wrapped(|ui| {
        let color = match e.set {
            EvaluationSet::HeldOut => colors::OK,
            EvaluationSet::CalibrationPoses => colors::WARN,
        };
        ui.label(
            RichText::new(format!("Evaluated on: {title}"))
                .strong()
                .color(color),
        );
        ui.label(RichText::new(format!("— {detail}")).color(colors::MUTED));
    });
    // Cross-validated rows only when they are of the same fit as the table.
    let cv = state
        .results()
        .filter(|r| !r.is_stale(Stage::Evaluation))
        .and_then(|r| r.current_cross_validation())
        .map(|c| &c.result.summary);
    let paper = state
        .session
        .as_ref()
        .is_some_and(|a| rig_like_papers(&a.session.rig));
    summary_table(ui, e, cv, paper);
    for (label, m) in [("before", &e.before), ("after", &e.after)] {
        let text = magcal_report::evaluation_text::fixes_line(label, m);
        ui.label(RichText::new(text).color(colors::MUTED));
    }
    ui.add_space(4.0);

    let heights = state
        .session
        .as_ref()
        .map(|a| a.session.protocol.heights_m.clone())
        .unwrap_or_default();
    let groups = point_groups(e, &heights);
    if groups.is_empty() {
        ui.label("No point was located.");
        return;
    }
    view.group = view.group.min(groups.len() - 1);
    // Wrapped: at 1024 points the heights and the slider run past the window's edge.
    ui.horizontal_wrapped(|ui| {
        ui.label("Show");
        ui.selectable_value(&mut view.after, false, "Before (nominal)")
            .on_hover_text("Errors with the technician's nominal parameters");
        ui.selectable_value(&mut view.after, true, "After (calibrated)")
            .on_hover_text("Errors with the calibrated parameters");
        ui.separator();
        ui.label("Height");
        for (i, g) in groups.iter().enumerate() {
            ui.selectable_value(&mut view.group, i, &g.title)
                .on_hover_text(format!("{} points", g.capture_indices.len()));
        }
        ui.separator();
        let l = ui.label("Vector scale");
        ui.add(
            egui::Slider::new(&mut view.arrow_scale, 1.0..=50.0)
                .logarithmic(true)
                .suffix("×"),
        )
        .labelled_by(l.id)
        .on_hover_text("Error vectors are drawn this many times longer than they are");
    });

    let Some(active) = &state.session else {
        return;
    };
    // Room for the maps' titles and colour legend above them.
    let height = (ui.available_height() - 56.0).max(220.0);
    draw_group(
        ui,
        &active.session.rig,
        e,
        &groups[view.group],
        view.after,
        view.arrow_scale,
        height,
    );
}

/// The colour scale of one map: 0 to the largest 3-D error among the points it shows. Each map
/// (before, after) has its own scale, named in its legend: on a shared scale the calibrated
/// errors (tenths of a millimetre) would all be the same green next to nominal ones of
/// millimetres.
pub fn map_scale_mm(model: &ModelEvaluation, group: &PointGroup) -> f64 {
    group
        .capture_indices
        .iter()
        .filter_map(|&i| point(model, i))
        .map(|p| p.position_error_3d_mm)
        .filter(|e| e.is_finite())
        .fold(0.0, f64::max)
        .max(0.01)
}

/// The legend of a map's colour scale: a gradient bar from 0 to `max_mm`.
fn color_legend(ui: &mut Ui, max_mm: f64) {
    ui.horizontal(|ui| {
        ui.label("3-D error  0 mm");
        let (rect, _) = ui.allocate_exact_size(egui::vec2(160.0, 12.0), egui::Sense::hover());
        let steps = 32;
        for k in 0..steps {
            let x0 = rect.left() + rect.width() * k as f32 / steps as f32;
            let x1 = rect.left() + rect.width() * (k + 1) as f32 / steps as f32;
            let color = widgets::error_color(max_mm * (k as f64 + 0.5) / steps as f64, max_mm);
            ui.painter().rect_filled(
                egui::Rect::from_min_max(egui::pos2(x0, rect.top()), egui::pos2(x1, rect.bottom())),
                0.0,
                color,
            );
        }
        ui.label(format!("{max_mm:.2} mm (this map's largest)"));
    })
    .response
    .on_hover_text("Each map has its own colour scale, from 0 to its largest error");
}

/// The top view and the bars of one group of points.
pub fn draw_group(
    ui: &mut Ui,
    rig: &magcal_core::rig::Rig,
    e: &Evaluation,
    group: &PointGroup,
    after: bool,
    arrow_scale: f64,
    height: f32,
) {
    let model = if after { &e.after } else { &e.before };
    let max_mm = map_scale_mm(model, group);
    ui.columns(2, |cols| {
        cols[0].label(
            RichText::new(format!(
                "Top view, {} {} — vectors ×{:.0}",
                group.title,
                if after { "after" } else { "before" },
                arrow_scale
            ))
            .strong(),
        );
        color_legend(&mut cols[0], max_mm);
        geometry::rig_view(
            &mut cols[0],
            "error-map-top",
            rig,
            Projection::Top,
            height,
            |plot| {
                let mut origins = Vec::new();
                let mut tips = Vec::new();
                for &i in &group.capture_indices {
                    let Some(p) = point(model, i) else {
                        continue;
                    };
                    let at = Projection::Top.project(&p.nominal.position_m);
                    plot.points(
                        Points::new(format!("capture {}", i + 1), PlotPoints::new(vec![at]))
                            .radius(6.0)
                            .shape(MarkerShape::Circle)
                            .color(widgets::error_color(p.position_error_3d_mm, max_mm)),
                    );
                    let d = p.position_error_mm;
                    origins.push(at);
                    tips.push([at[0] + d.x * arrow_scale, at[1] + d.z * arrow_scale]);
                }
                plot.arrows(
                    Arrows::new(
                        "error vectors",
                        PlotPoints::new(origins),
                        PlotPoints::new(tips),
                    )
                    .color(colors::ACCENT)
                    .tip_length(6.0),
                );
            },
        );
        cols[1].label(RichText::new("3-D position error per point (mm)").strong());
        let mut before_bars = Vec::new();
        let mut after_bars = Vec::new();
        for (k, &i) in group.capture_indices.iter().enumerate() {
            let x = k as f64 + 1.0;
            if let Some(p) = point(&e.before, i) {
                before_bars.push(
                    Bar::new(x - 0.2, p.position_error_3d_mm)
                        .width(0.38)
                        .name(format!("capture {} before", i + 1)),
                );
            }
            if let Some(p) = point(&e.after, i) {
                after_bars.push(
                    Bar::new(x + 0.2, p.position_error_3d_mm)
                        .width(0.38)
                        .name(format!("capture {} after", i + 1)),
                );
            }
        }
        // The legend above the plot: inside, it sat over the first bars.
        widgets::legend_row(
            &mut cols[1],
            &[
                ("before (nominal)", colors::MUTED),
                ("after (calibrated)", colors::ACCENT),
            ],
        );
        let plot = Plot::new("error-bars")
            .height(height - 24.0)
            .custom_x_axes(vec![widgets::whole_number_x_axis(
                "point",
                group.capture_indices.len(),
            )])
            .x_grid_spacer(widgets::whole_number_marks)
            .y_grid_spacer(widgets::nice_marks_y)
            .y_axis_formatter(widgets::step_label)
            .y_axis_label("mm")
            .include_y(0.0)
            .allow_scroll(false)
            .show(&mut cols[1], |plot| {
                plot.bar_chart(BarChart::new("before", before_bars).color(colors::MUTED));
                plot.bar_chart(BarChart::new("after", after_bars).color(colors::ACCENT));
            });
        widgets::name_plot(&plot.response, "error bars plot");
    });
}

/// The paper's table: mean absolute error per axis, before and after, with 3-D mean and max;
/// with `cv`, the cross-validation's figures (held-out heights) under the "after" rows; with
/// `paper` (a rig like the paper's), the published paper's figures under them, named as such
/// and with their source. For another rig a line says why they are not shown.
pub fn summary_table(ui: &mut Ui, e: &Evaluation, cv: Option<&ErrorSummary>, paper: bool) {
    widgets::section_heading(ui, "Mean absolute error");
    egui::Grid::new("error-summary")
        .num_columns(6)
        .striped(true)
        .spacing([18.0, 4.0])
        .show(ui, |ui| {
            for h in ["", "x", "y", "z", "3-D mean", "3-D max"] {
                ui.label(RichText::new(h).strong());
            }
            ui.end_row();
            let row = |ui: &mut Ui,
                       label: &str,
                       v: [f64; 3],
                       mean: Option<f64>,
                       max: Option<f64>,
                       muted: bool| {
                let text = |s: String| {
                    let t = RichText::new(s).monospace();
                    if muted { t.color(colors::MUTED) } else { t }
                };
                ui.label(text(label.to_string()));
                for x in v {
                    ui.label(text(format!("{x:.2}")));
                }
                ui.label(text(mean.map(|m| format!("{m:.2}")).unwrap_or_default()));
                ui.label(text(max.map(|m| format!("{m:.2}")).unwrap_or_default()));
                ui.end_row();
            };
            let b = &e.before.summary;
            let a = &e.after.summary;
            let (after_position, after_direction) = match e.set {
                EvaluationSet::HeldOut => (
                    "position after, mm (held out)",
                    "direction after, ° (held out)",
                ),
                EvaluationSet::CalibrationPoses => ("position after, mm", "direction after, °"),
            };
            row(
                ui,
                "position before, mm",
                b.mean_abs_position_mm.into(),
                Some(b.mean_position_3d_mm),
                Some(b.max_position_3d_mm),
                false,
            );
            row(
                ui,
                after_position,
                a.mean_abs_position_mm.into(),
                Some(a.mean_position_3d_mm),
                Some(a.max_position_3d_mm),
                false,
            );
            if let Some(c) = cv {
                row(
                    ui,
                    "position, cross-validated, mm",
                    c.mean_abs_position_mm.into(),
                    Some(c.mean_position_3d_mm),
                    Some(c.max_position_3d_mm),
                    false,
                );
            }
            row(
                ui,
                "direction before, °",
                b.mean_abs_direction_deg.into(),
                Some(b.mean_direction_deg),
                Some(b.max_direction_deg),
                false,
            );
            row(
                ui,
                after_direction,
                a.mean_abs_direction_deg.into(),
                Some(a.mean_direction_deg),
                Some(a.max_direction_deg),
                false,
            );
            if let Some(c) = cv {
                row(
                    ui,
                    "direction, cross-validated, °",
                    c.mean_abs_direction_deg.into(),
                    Some(c.mean_direction_deg),
                    Some(c.max_direction_deg),
                    false,
                );
            }
            if paper {
                for (label, values) in [
                    (
                        "paper (§4.2): position before, mm",
                        PAPER_POSITION_BEFORE_MM,
                    ),
                    ("paper (§4.2): position after, mm", PAPER_POSITION_AFTER_MM),
                    (
                        "paper (§4.2): direction before, °",
                        PAPER_DIRECTION_BEFORE_DEG,
                    ),
                    (
                        "paper (§4.2): direction after, °",
                        PAPER_DIRECTION_AFTER_DEG,
                    ),
                ] {
                    row(ui, label, values, None, None, true);
                }
            }
        });
    ui.add(
        egui::Label::new(
            RichText::new(paper_note(paper))
                .small()
                .color(colors::MUTED),
        )
        .wrap(),
    );
}

/// The line under the summary table about the paper's figures: where the "paper:" rows come
/// from, or why there are none.
pub fn paper_note(shown: bool) -> String {
    if shown {
        format!(
            "paper (§4.2): the published paper's figures, not this session's: {PAPER_SOURCE}; mean \
             absolute error over its 33 points on its own array"
        )
    } else {
        format!(
            "The published paper's figures ({PAPER_SOURCE}) are not shown: they were measured \
             on its 32-sensor wearable array and do not compare with this rig's."
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use magcal_core::rig::Rig;

    fn asset(path: &str) -> Rig {
        Rig::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../..")
                .join(path),
        )
        .unwrap()
    }

    /// The paper's rows go beside the built-in rig and its text-link twin (the paper's
    /// frame), not beside the patch or the board, nor a frame with a sensor moved 5 cm.
    #[test]
    fn only_a_rig_like_the_papers_is_compared_with_the_paper() {
        assert!(rig_like_papers(Rig::built_in()));
        assert!(rig_like_papers(&asset("assets/rigs/wearable32-text.toml")));
        assert!(!rig_like_papers(&asset("assets/rigs/patch-4x4-ut.toml")));
        assert!(!rig_like_papers(&asset("assets/rigs/board-8x8.toml")));
        let mut moved = Rig::default_rig();
        moved.sensors[3].position_m.z += 0.05;
        assert!(!rig_like_papers(&moved));
        assert!(paper_note(true).contains(PAPER_SOURCE));
        assert!(paper_note(false).contains("not shown"));
    }
}

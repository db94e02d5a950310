//! Small shared widgets: labelled inputs (labelled for accessibility, so tests find them by
//! label), status chips and colours.

use egui::{Color32, RichText, Ui};

/// Buckets a long plotted curve is reduced to (about two points per pixel of a plot) by
/// [`magcal_report::curve::decimate`], the rule the report's figures use too.
pub const PLOT_BUCKETS: usize = 400;

/// Colours with a meaning, readable on both themes.
pub mod colors {
    use egui::Color32;
    use magcal_report::color_ramp::{FAIL_RGB, OK_RGB, WARN_RGB};
    /// The three error colours are the ends and middle of the report's ramp
    /// ([`magcal_report::color_ramp`]), so the window and the report agree.
    pub const OK: Color32 = Color32::from_rgb(OK_RGB[0], OK_RGB[1], OK_RGB[2]);
    pub const WARN: Color32 = Color32::from_rgb(WARN_RGB[0], WARN_RGB[1], WARN_RGB[2]);
    pub const FAIL: Color32 = Color32::from_rgb(FAIL_RGB[0], FAIL_RGB[1], FAIL_RGB[2]);
    pub const ACCENT: Color32 = Color32::from_rgb(0x3d, 0x8b, 0xd9);
    pub const MUTED: Color32 = Color32::from_rgb(0x8a, 0x8f, 0x98);
    /// x, y, z axis colours for plots.
    pub const AXES: [Color32; 3] = [
        Color32::from_rgb(0xe0, 0x55, 0x4b),
        Color32::from_rgb(0x4c, 0xb0, 0x5a),
        Color32::from_rgb(0x4a, 0x86, 0xe0),
    ];
}

/// Green at 0, through yellow at half the scale, to red at `max_mm` and above: the report's
/// ramp ([`magcal_report::color_ramp::ramp_rgb`]).
pub fn error_color(error_mm: f64, max_mm: f64) -> Color32 {
    let [r, g, b] = magcal_report::color_ramp::ramp_rgb(error_mm / max_mm.max(1e-6));
    Color32::from_rgb(r, g, b)
}

/// A single-line text input with a label on its left; returns whether it changed.
pub fn labelled_text(
    ui: &mut Ui,
    label: &str,
    value: &mut String,
    hint: &str,
    tooltip: &str,
) -> bool {
    let label_response = ui.label(label);
    let response = ui
        .add(
            egui::TextEdit::singleline(value)
                .hint_text(hint)
                .desired_width(320.0),
        )
        .labelled_by(label_response.id)
        .on_hover_text(tooltip);
    response.changed()
}

/// A multi-line text input with a label on its left; returns whether it changed.
pub fn labelled_multiline(
    ui: &mut Ui,
    label: &str,
    value: &mut String,
    hint: &str,
    tooltip: &str,
) -> bool {
    let label_response = ui.label(label);
    let response = ui
        .add(
            egui::TextEdit::multiline(value)
                .hint_text(hint)
                .desired_rows(3)
                .desired_width(320.0),
        )
        .labelled_by(label_response.id)
        .on_hover_text(tooltip);
    response.changed()
}

/// A coloured status dot followed by text.
pub fn status_chip(ui: &mut Ui, color: Color32, text: impl Into<String>) {
    ui.horizontal(|ui| {
        let (rect, _) = ui.allocate_exact_size(egui::vec2(10.0, 10.0), egui::Sense::hover());
        ui.painter().circle_filled(rect.center(), 4.5, color);
        ui.label(text.into());
    });
}

/// A large section heading.
/// "stale: made before the latest fit — rerun" in the warning colour, when `stage`'s result
/// is stale; returns whether it was.
pub fn stale_note(
    ui: &mut Ui,
    results: Option<&crate::results::Results>,
    stage: crate::results::Stage,
) -> bool {
    match results.and_then(|r| r.staleness_text(stage)) {
        Some(reason) => {
            ui.label(
                RichText::new(format!("▲ {reason}"))
                    .strong()
                    .color(colors::WARN),
            );
            true
        }
        None => false,
    }
}

/// The one line every result screen (Error maps, Track, Health, Export) shows about which
/// calibration it uses: the session's active fit from its history, or "no fit yet".
pub fn active_fit_text(active: &crate::state::ActiveSession) -> String {
    let Some(fit) = active.results.fit.as_ref() else {
        return "No calibration yet: run a fit on the Fit screen.".into();
    };
    let record = fit.value.id.and_then(|id| active.session.fits().get(id));
    match record {
        Some(record) => format!("Showing {}", record.summary_in(active.display_unit())),
        None => format!(
            "Showing the {} fit of this window (not saved)",
            fit.value.method_name()
        ),
    }
}

/// [`active_fit_text`] as a label, with a hint that the Fit screen chooses the active fit.
pub fn active_fit_line(ui: &mut Ui, active: &crate::state::ActiveSession) {
    ui.label(RichText::new(active_fit_text(active)).weak())
        .on_hover_text("The session's active fit. Choose another in the Fit screen's history.");
}

/// A plot's legend as a row of coloured swatches above it: egui_plot's own legend sits inside
/// the plot, over the bars it names.
pub fn legend_row(ui: &mut Ui, entries: &[(&str, Color32)]) {
    ui.horizontal_wrapped(|ui| {
        for (name, color) in entries {
            let (rect, _) = ui.allocate_exact_size(egui::vec2(12.0, 12.0), egui::Sense::hover());
            ui.painter().rect_filled(rect, 2.0, *color);
            ui.label(*name);
            ui.add_space(8.0);
        }
    });
}

/// Grid marks at whole numbers for a plot whose x is a count (a point, a sensor): every
/// number, with every 5th and 10th marked stronger, so egui_plot labels each one when there
/// is room and thins them (keeping 5, 10…) when there is not. Its default log-10 grid labels
/// only 0, 10, 20… on a chart of a dozen bars.
pub fn whole_number_marks(input: egui_plot::GridInput) -> Vec<egui_plot::GridMark> {
    let (lo, hi) = input.bounds;
    if !(lo.is_finite() && hi.is_finite()) || hi < lo {
        return Vec::new();
    }
    // Coarser numbers only when every whole number would be more marks than pixels.
    let first = lo.ceil() as i64;
    let last = hi.floor() as i64;
    let every = if last - first > 4000 { 10 } else { 1 };
    (first..=last)
        .filter(|v| v % every == 0)
        .map(|v| egui_plot::GridMark {
            value: v as f64,
            step_size: if v % 10 == 0 {
                10.0
            } else if v % 5 == 0 {
                5.0
            } else {
                1.0
            },
        })
        .collect()
}

/// The x axis of a plot whose x counts 1 … `last` (points, sensors), labelled `label`:
/// whole-number ticks ([`whole_number_marks`]) printed as integers wherever one fits, none
/// outside 1 … `last` (no point 0 or 34 on a chart of 33).
pub fn whole_number_x_axis(label: &str, last: usize) -> egui_plot::AxisHints<'static> {
    egui_plot::AxisHints::new_x()
        .label(label.to_string())
        .label_spacing(16.0..=24.0)
        .formatter(move |mark, _| {
            let k = mark.value.round();
            if k >= 1.0 && k <= last as f64 {
                format!("{k}")
            } else {
                String::new()
            }
        })
}

/// Grid marks for an x axis at a 1-2-5 step that puts three to six labelled lines across
/// it: the default log-10 grid labels only the powers of ten that fit, so an axis spanning
/// 500 mm in a narrow view showed a lone "0".
pub fn nice_marks_x(input: egui_plot::GridInput) -> Vec<egui_plot::GridMark> {
    nice_marks(input, X_LABEL_ROOM_STEPS, 0.0)
}

/// [`nice_marks_x`] for a y axis (its labels need less room than an x axis's).
pub fn nice_marks_y(input: egui_plot::GridInput) -> Vec<egui_plot::GridMark> {
    nice_marks(input, Y_LABEL_ROOM_STEPS, 0.0)
}

/// [`nice_marks_x`] for an axis of whole numbers (iterations): steps of at least 1.
pub fn nice_whole_marks(input: egui_plot::GridInput) -> Vec<egui_plot::GridMark> {
    nice_marks(input, X_LABEL_ROOM_STEPS, 1.0)
}

/// Marks `room` of egui_plot's smallest grid steps apart at least, and at least `min_step`.
fn nice_marks(input: egui_plot::GridInput, room: f64, min_step: f64) -> Vec<egui_plot::GridMark> {
    let (lo, hi) = input.bounds;
    let range = hi - lo;
    if !(lo.is_finite() && hi.is_finite()) || range <= 0.0 {
        return Vec::new();
    }
    let step = nice_step((range / 6.0).max(room * input.base_step_size)).max(min_step);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last)
        .map(|k| egui_plot::GridMark {
            value: k as f64 * step,
            step_size: step,
        })
        .collect()
}

/// x marks are at least this many of egui_plot's smallest grid steps (8 points each) apart:
/// 64 points, over the 60 it needs to print an x tick label (else a narrow view had none).
const X_LABEL_ROOM_STEPS: f64 = 8.0;
/// y marks: 24 points, over the 20 a y tick label needs.
const Y_LABEL_ROOM_STEPS: f64 = 3.0;

/// The smallest 1, 2 or 5 × 10ⁿ at least `v` (positive).
pub fn nice_step(v: f64) -> f64 {
    if !(v.is_finite() && v > 0.0) {
        return 1.0;
    }
    let e = 10f64.powf(v.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * e)
        .find(|s| *s >= v * (1.0 - 1e-12))
        .unwrap_or(10.0 * e)
}

/// A tick label with as many decimals as its step needs (0.5 → "0.5", 2 → "2").
pub fn step_label(mark: egui_plot::GridMark, _range: &std::ops::RangeInclusive<f64>) -> String {
    let decimals = (-(mark.step_size.log10().floor())).clamp(0.0, 9.0) as usize;
    // -0.0 prints as "-0".
    let value = if mark.value.abs() < mark.step_size * 1e-9 {
        0.0
    } else {
        mark.value
    };
    format!("{value:.decimals$}")
}

/// Names a plot for screen readers and tests (egui_plot leaves its area unlabelled).
pub fn name_plot(response: &egui::Response, name: &str) {
    let name = name.to_string();
    response.widget_info(|| egui::WidgetInfo::labeled(egui::Role::Image, true, &name));
}

pub fn section_heading(ui: &mut Ui, text: &str) {
    ui.add_space(4.0);
    ui.label(RichText::new(text).size(18.0).strong());
    ui.add_space(2.0);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A chart of 11 points gets a mark at every point (the default grid's were 0 and 10),
    /// the 5th and 10th stronger; bounds with fractions and reversed or infinite ones work.
    #[test]
    fn a_count_axis_has_a_mark_at_every_whole_number() {
        let marks = whole_number_marks(egui_plot::GridInput {
            bounds: (0.3, 11.6),
            base_step_size: 0.05,
        });
        let values: Vec<f64> = marks.iter().map(|m| m.value).collect();
        assert_eq!(values, (1..=11).map(f64::from).collect::<Vec<_>>());
        let step = |v: f64| marks.iter().find(|m| m.value == v).map(|m| m.step_size);
        assert_eq!(step(3.0), Some(1.0));
        assert_eq!(step(5.0), Some(5.0));
        assert_eq!(step(10.0), Some(10.0));
        assert!(
            whole_number_marks(egui_plot::GridInput {
                bounds: (f64::NEG_INFINITY, 2.0),
                base_step_size: 1.0
            })
            .is_empty()
        );
        let wide = whole_number_marks(egui_plot::GridInput {
            bounds: (0.0, 100_000.0),
            base_step_size: 100.0,
        });
        assert!(wide.len() <= 10_001, "{}", wide.len());
    }

    /// An axis from −9.7 to 2.1 mm gets lines every 2 mm, labelled "-8" … "2" (the default
    /// grid labelled only "0"); half steps keep their decimal, and zero is never "-0".
    #[test]
    fn a_value_axis_gets_about_five_labelled_lines() {
        let marks = nice_marks_y(egui_plot::GridInput {
            bounds: (-9.7, 2.1),
            base_step_size: 0.01,
        });
        let labels: Vec<String> = marks.iter().map(|m| step_label(*m, &(0.0..=1.0))).collect();
        assert_eq!(labels, ["-8", "-6", "-4", "-2", "0", "2"]);
        let half = nice_marks_y(egui_plot::GridInput {
            bounds: (-1.2, 1.3),
            base_step_size: 0.001,
        });
        let labels: Vec<String> = half.iter().map(|m| step_label(*m, &(0.0..=1.0))).collect();
        assert_eq!(labels, ["-1.0", "-0.5", "0.0", "0.5", "1.0"]);
        assert_eq!(nice_step(0.3), 0.5);
        assert_eq!(nice_step(7.0), 10.0);
        assert!(
            nice_marks_x(egui_plot::GridInput {
                bounds: (1.0, 1.0),
                base_step_size: 0.1
            })
            .is_empty()
        );
    }

    /// Iterations 0 … 7 get a label every 2 (the default grid labelled only 0), never at
    /// fractions of an iteration.
    #[test]
    fn an_iteration_axis_is_labelled_in_whole_steps() {
        let marks = nice_whole_marks(egui_plot::GridInput {
            bounds: (-0.3, 7.3),
            base_step_size: 0.01,
        });
        let values: Vec<f64> = marks.iter().map(|m| m.value).collect();
        assert_eq!(values, [0.0, 2.0, 4.0, 6.0]);
        let short = nice_whole_marks(egui_plot::GridInput {
            bounds: (0.0, 2.0),
            base_step_size: 0.01,
        });
        assert!(
            short
                .iter()
                .all(|m| m.value.fract() == 0.0 && m.step_size >= 1.0)
        );
    }
}

//! Sensor health: the array from above and unrolled from the side with every sensor
//! coloured by its status, the selected sensor's metrics, findings, raw signal across poses and
//! convergence, a table of all sensors sortable by any metric, and the flagged poses and the
//! suggested exclusions with one-click actions.
//!
//! Self-contained: [`show`] reads a [`HealthReport`] (and whatever [`HealthExtras`] it gets),
//! keeps its widget state in [`HealthViewState`], and pushes what it asks the app to do as
//! [`Command`]s, like every screen; it never changes the session itself. The parts: `array` (top and side
//! views), `detail` (the selected sensor: metrics, signal, convergence), `table` (the sensor
//! table, flagged poses, exclusions).

mod array;
pub mod check;
mod detail;
mod table;

use egui::{Color32, Rect, Response, RichText, Role, Ui};

use crate::command::{Command, Commands};
use crate::command_button::refusable_button;
use crate::geometry::{self, MM_PER_M, Projection};
use crate::widgets::{self, colors};
use array::*;
pub use detail::signal_series;
use detail::*;
use magcal_core::calibration::CalibrationResult;
use magcal_core::captures::CaptureSet;
use magcal_core::exclusions::ExclusionTarget;
use magcal_core::health::{
    self, Axis, FindingKind, HealthReport, Metric, PoseHealth, SensorHealth, Severity,
};
use magcal_core::physics;
use magcal_core::rig::Rig;
pub use table::table_order;
use table::*;

/// What the sensor table is sorted by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SortKey {
    Id,
    Metric(Metric),
}

impl SortKey {
    /// The direction a first click sorts in: worst first (small is bad for the span ratio and
    /// the headroom, large for the rest, the gain by its distance from 1); ids ascend.
    pub fn worst_first_descending(self) -> bool {
        !matches!(
            self,
            SortKey::Id | SortKey::Metric(Metric::SpanRatio | Metric::HeadroomCounts)
        )
    }

    pub fn label(self) -> &'static str {
        match self {
            SortKey::Id => "sensor",
            SortKey::Metric(m) => m.label(),
        }
    }
}

/// The health view's own widget state (not persisted).
#[derive(Debug, Clone, PartialEq)]
pub struct HealthViewState {
    /// The sensor whose details are shown.
    pub selected: Option<u32>,
    pub sort: SortKey,
    pub descending: bool,
    /// Whitespace-separated words; a sensor is listed when every word is its id, its status or
    /// part of one of its finding kinds ("12", "fail", "dead").
    pub filter: String,
    /// List only sensors with a warning or a failure.
    pub flagged_only: bool,
    /// Where the parts were drawn in the last frame.
    pub layout: HealthLayout,
}

impl Default for HealthViewState {
    fn default() -> Self {
        Self {
            selected: None,
            sort: SortKey::Metric(Metric::Status),
            descending: true,
            filter: String::new(),
            flagged_only: false,
            layout: HealthLayout::default(),
        }
    }
}

impl HealthViewState {
    /// Sorts by `key`: a new column sorts worst first, the current one reverses.
    pub fn sort_by(&mut self, key: SortKey) {
        if self.sort == key {
            self.descending = !self.descending;
        } else {
            self.sort = key;
            self.descending = key.worst_first_descending();
        }
    }
}

/// Optional data that makes the view richer; [`HealthExtras::default`] shows the report alone.
#[derive(Debug, Clone, Copy, Default)]
pub struct HealthExtras<'a> {
    /// The captures the report was made from: the selected sensor's per-pose means, baseline
    /// subtracted, are drawn per axis (pose `i` of the plot is the report's pose `i`).
    pub captures: Option<&'a CaptureSet>,
    /// The fit behind the report's fit-based findings: its prediction is drawn over the signal
    /// and its history gives the convergence of the selected sensor.
    pub calibration: Option<&'a CalibrationResult>,
    /// What is already excluded (shown as such instead of offering to exclude it again).
    pub excluded: &'a [ExclusionTarget],
    /// The session's exclusions with their reasons: an excluded sensor is shown with what it
    /// was excluded for ([`magcal_core::health::excluded_sensor_line`]).
    pub exclusions: Option<&'a magcal_core::exclusions::SuggestedExclusions>,
    /// When set, the Recapture buttons are disabled and this says why ("connect a source").
    pub recapture_unavailable: Option<&'a str>,
}

impl HealthExtras<'_> {
    fn is_sensor_excluded(&self, id: u32) -> bool {
        self.excluded.contains(&ExclusionTarget::Sensor { id })
    }

    /// "excluded: moved 4.1 mm beyond … (findings before exclusion: …)" for an excluded
    /// sensor (the core's words); "excluded" when the reasons are not at hand.
    fn excluded_line(&self, id: u32) -> Option<String> {
        if !self.is_sensor_excluded(id) {
            return None;
        }
        Some(
            self.exclusions
                .and_then(|e| magcal_core::health::excluded_sensor_line(id, e))
                .unwrap_or_else(|| "excluded".into()),
        )
    }

    fn is_excluded(&self, target: &ExclusionTarget, rig: &Rig) -> bool {
        match *target {
            ExclusionTarget::Sensor { id } => self.is_sensor_excluded(id),
            ExclusionTarget::Channel { index } => {
                self.excluded.contains(target)
                    || rig
                        .sensors
                        .get(index / 3)
                        .is_some_and(|s| self.is_sensor_excluded(s.id))
            }
            ExclusionTarget::Pose { .. } => self.excluded.contains(target),
        }
    }
}

/// Where the parts of the view were drawn in the last frame (screen points), for tests and for
/// whoever needs to know; `Rect::NOTHING` for a part not drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HealthLayout {
    pub arrangement: Arrangement,
    pub top_view: Rect,
    pub side_view: Rect,
    pub details: Rect,
    /// The flagged poses and the suggested exclusions.
    pub actions: Rect,
    pub table: Rect,
}

impl Default for HealthLayout {
    fn default() -> Self {
        Self {
            arrangement: Arrangement::Wide,
            top_view: Rect::NOTHING,
            side_view: Rect::NOTHING,
            details: Rect::NOTHING,
            actions: Rect::NOTHING,
            table: Rect::NOTHING,
        }
    }
}

/// How the view arranges its parts for the width it gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arrangement {
    /// Details on the right; the two array views above the table and the flagged poses.
    Wide,
    /// Details on the right; everything else stacked in one scrolling column.
    Column,
    /// Everything stacked in one scrolling column, details after the views.
    Stacked,
}

/// Below this width the parts no longer fit side by side (the table needs ~560 points, the
/// flagged poses ~260, the details ~340).
pub const WIDE_MIN_WIDTH: f32 = 1180.0;
/// Below this the details no longer fit beside a readable array view.
pub const COLUMN_MIN_WIDTH: f32 = 640.0;
/// The smallest width and height an array view is drawn at.
pub const MIN_VIEW_SIZE: [f32; 2] = [240.0, 180.0];
const GAP: f32 = 8.0;

/// Draws the view; what the user asks for is pushed onto `commands`, as every screen does.
/// `read_only` (who holds the session, when this window has it read-only) turns off, with
/// that reason, the buttons that would change the session's exclusions.
pub fn show(
    ui: &mut Ui,
    state: &mut HealthViewState,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    read_only: Option<&str>,
    commands: &mut Commands,
) {
    if state.selected.is_some_and(|id| report.sensor(id).is_none()) {
        state.selected = None;
    }
    summary(ui, report);
    ui.add_space(2.0);
    let full = ui.available_rect_before_wrap();
    let arrangement = if full.width() >= WIDE_MIN_WIDTH && full.height() >= 460.0 {
        Arrangement::Wide
    } else if full.width() >= COLUMN_MIN_WIDTH {
        Arrangement::Column
    } else {
        Arrangement::Stacked
    };
    let mut layout = HealthLayout {
        arrangement,
        ..HealthLayout::default()
    };
    // Every part gets its own rectangle, so none can draw over another whatever the window.
    let details_w = (full.width() * 0.36).clamp(320.0, 520.0);
    let (main, details) = match arrangement {
        Arrangement::Stacked => (full, None),
        _ => {
            let details =
                Rect::from_min_max(egui::pos2(full.right() - details_w, full.top()), full.max);
            let main =
                Rect::from_min_max(full.min, egui::pos2(details.left() - GAP, full.bottom()));
            (main, Some(details))
        }
    };
    if let Some(rect) = details {
        in_rect(ui, rect, |ui| {
            let out = egui::ScrollArea::vertical()
                .id_salt("health-details-scroll")
                .auto_shrink(false)
                .show(ui, |ui| {
                    sensor_details(ui, state, report, rig, extras, read_only, commands);
                });
            layout.details = out.inner_rect;
        });
        separator_line(ui, rect.left() - GAP / 2.0, rect.y_range());
    }
    match arrangement {
        Arrangement::Wide => {
            let views_h = (main.height() * 0.45).clamp(MIN_VIEW_SIZE[1], 380.0) + 22.0;
            let half = (main.width() - GAP) / 2.0;
            let top = Rect::from_min_size(main.min, egui::vec2(half, views_h));
            let side = Rect::from_min_size(
                egui::pos2(main.left() + half + GAP, main.top()),
                egui::vec2(half, views_h),
            );
            in_rect(ui, top, |ui| {
                layout.top_view = top_view_titled(ui, state, report, rig, extras, views_h - 22.0);
            });
            in_rect(ui, side, |ui| {
                layout.side_view = side_view_titled(ui, state, report, rig, extras, views_h - 22.0);
            });
            let bottom = Rect::from_min_max(egui::pos2(main.left(), top.bottom() + GAP), main.max);
            let actions_w = (bottom.width() * 0.36).clamp(260.0, 380.0);
            let poses = Rect::from_min_max(
                egui::pos2(bottom.right() - actions_w, bottom.top()),
                bottom.max,
            );
            let table =
                Rect::from_min_max(bottom.min, egui::pos2(poses.left() - GAP, bottom.bottom()));
            in_rect(ui, poses, |ui| {
                let out = egui::ScrollArea::vertical()
                    .id_salt("health-actions-scroll")
                    .auto_shrink(false)
                    .show(ui, |ui| {
                        flagged_poses(ui, report, extras, read_only, commands);
                        ui.add_space(8.0);
                        exclusions(ui, report, rig, extras, read_only, commands);
                    });
                layout.actions = out.inner_rect;
            });
            separator_line(ui, poses.left() - GAP / 2.0, poses.y_range());
            in_rect(ui, table, |ui| {
                layout.table = sensor_table(ui, state, report, extras, true);
            });
        }
        Arrangement::Column | Arrangement::Stacked => {
            in_rect(ui, main, |ui| {
                egui::ScrollArea::vertical()
                    .id_salt("health-column-scroll")
                    .auto_shrink(false)
                    .show(ui, |ui| {
                        let height = 240.0;
                        layout.top_view = top_view_titled(ui, state, report, rig, extras, height);
                        ui.add_space(GAP);
                        layout.side_view = side_view_titled(ui, state, report, rig, extras, height);
                        ui.add_space(GAP);
                        if arrangement == Arrangement::Stacked {
                            let top = ui.cursor().top();
                            sensor_details(ui, state, report, rig, extras, read_only, commands);
                            layout.details = Rect::from_min_max(
                                egui::pos2(main.left(), top),
                                egui::pos2(main.right(), ui.min_rect().bottom()),
                            );
                            ui.add_space(GAP);
                        }
                        let top = ui.cursor().top();
                        flagged_poses(ui, report, extras, read_only, commands);
                        ui.add_space(8.0);
                        exclusions(ui, report, rig, extras, read_only, commands);
                        layout.actions = Rect::from_min_max(
                            egui::pos2(ui.min_rect().left(), top),
                            egui::pos2(ui.min_rect().right(), ui.min_rect().bottom()),
                        );
                        ui.add_space(GAP);
                        layout.table = sensor_table(ui, state, report, extras, false);
                    });
            });
        }
    }
    ui.allocate_rect(full, egui::Sense::hover());
    state.layout = layout;
}

/// Runs `add` in a child ui confined (and clipped) to `rect`.
fn in_rect<R>(ui: &mut Ui, rect: Rect, add: impl FnOnce(&mut Ui) -> R) -> R {
    ui.scope_builder(egui::UiBuilder::new().max_rect(rect), |ui| {
        ui.set_clip_rect(rect.intersect(ui.clip_rect()));
        add(ui)
    })
    .inner
}

fn separator_line(ui: &Ui, x: f32, y: egui::Rangef) {
    ui.painter()
        .vline(x, y, ui.visuals().widgets.noninteractive.bg_stroke);
}

#[allow(clippy::too_many_arguments)]
fn top_view_titled(
    ui: &mut Ui,
    state: &mut HealthViewState,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    height: f32,
) -> Rect {
    let projection = geometry::views_for(rig)[0];
    if geometry::is_ring(rig) {
        ui.label(RichText::new("Top view").strong())
            .on_hover_text("Seen from above (x–z, mm). Sensors stacked in layers are fanned out along the radius: the top layer on the spot, lower layers stepping inwards.");
    } else {
        ui.label(RichText::new(projection.title()).strong())
            .on_hover_text("The array face-on (mm). Sensors that share a spot are fanned out towards the middle.");
    }
    top_view(ui, state, report, rig, extras, height)
}

#[allow(clippy::too_many_arguments)]
fn side_view_titled(
    ui: &mut Ui,
    state: &mut HealthViewState,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    height: f32,
) -> Rect {
    if geometry::is_ring(rig) {
        ui.label(RichText::new("Side view, unrolled").strong())
            .on_hover_text("The frame cut open and laid flat: the angle around the frame's vertical axis (degrees, −180° to 180°) against height, so every sensor shows.");
    } else {
        let projection = geometry::views_for(rig)[1];
        ui.label(RichText::new(projection.title()).strong())
            .on_hover_text("The array from the side (mm). Sensors that share a spot are fanned out towards the middle.");
    }
    side_view(ui, state, report, rig, extras, height)
}

pub fn severity_color(s: Severity) -> Color32 {
    match s {
        Severity::Ok => colors::OK,
        Severity::Warn => colors::WARN,
        Severity::Fail => colors::FAIL,
    }
}

/// Gives a widget the accessible label `label` (screen readers, tests) in place of its text.
fn accessible(response: Response, label: &str, selected: Option<bool>) -> Response {
    let enabled = response.enabled();
    response.widget_info(|| match selected {
        Some(s) => egui::WidgetInfo::selected(Role::Button, enabled, s, label),
        None => egui::WidgetInfo::labeled(Role::Button, enabled, label),
    });
    response
}

fn summary(ui: &mut Ui, report: &HealthReport) {
    let (sensor_counts, pose_counts) = report.counts();
    ui.horizontal_wrapped(|ui| {
        let status = report.status();
        widgets::status_chip(
            ui,
            severity_color(status),
            format!("Health: {}", status.as_str()),
        );
        ui.separator();
        ui.label(format!("Sensors: {}", sensor_counts.describe()));
        ui.separator();
        ui.label(format!("Poses: {}", pose_counts.describe()));
        ui.separator();
        match &report.fit {
            Some(f) => ui
                .label(RichText::new(format!("Checked against {}", f.source)).color(colors::MUTED))
                .on_hover_text(match f.median_residual_rms_counts {
                    Some(m) => format!(
                        "Median sensor residual {m:.2} counts rms.\n{}",
                        health::RESIDUAL_DEFINITION
                    ),
                    None => "No sensor residual".into(),
                }),
            None => ui
                .label(RichText::new("No fit: capture checks only").color(colors::MUTED))
                .on_hover_text("Gain, axes, residual and pose checks need a fitted array"),
        };
        // A fit whose poses entered no residual (every channel left out, say) has an empty
        // residual column: said here rather than left as a column of dashes.
        if report
            .fit
            .as_ref()
            .is_some_and(|f| f.median_residual_rms_counts.is_none())
        {
            ui.separator();
            ui.label(RichText::new("no sensor residual").color(colors::MUTED))
                .on_hover_text(health::RESIDUAL_DEFINITION);
        }
    });
    // The drift check's one line: the session's drift and what a sensor's is compared with.
    ui.add(egui::Label::new(RichText::new(report.drift.describe()).color(colors::MUTED)).wrap())
        .on_hover_text(health::DRIFT_DEFINITION);
    if !report.notes.is_empty() {
        egui::CollapsingHeader::new(format!("Notes ({})", report.notes.len()))
            .id_salt("health-notes")
            .show(ui, |ui| {
                for n in &report.notes {
                    ui.add(egui::Label::new(n.as_str()).wrap());
                }
            });
    }
}

/// The name a health report gives the active fit it was checked against ("fit 3 (joint)",
/// "fit 2 (bundle) (freehand, frame: nominal layout)"): the core's one naming rule
/// ([`magcal_core::health::Fit::source_name`]) over [`fit_base_name`].
pub fn fit_name(active: &crate::state::ActiveSession) -> Option<String> {
    let fit = active.results.fit.as_ref()?;
    let base = fit_base_name(active)?;
    Some(magcal_core::health::Fit::source_name(
        &base,
        fit.value.bundle.frame.as_deref(),
    ))
}

/// The active fit's name before its frame: what the health check is given as the source.
pub fn fit_base_name(active: &crate::state::ActiveSession) -> Option<String> {
    let fit = active.results.fit.as_ref()?;
    Some(
        match fit.value.id.and_then(|id| active.session.fits().get(id)) {
            Some(record) => format!("fit {} ({})", record.id, record.method),
            None => format!(
                "the {} fit of this window (not saved)",
                fit.value.method_name()
            ),
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use magcal_core::health::{ChannelMetrics, Finding, Thresholds};

    fn sensor(id: u32, noise: f64, status: Severity) -> SensorHealth {
        let c = ChannelMetrics {
            noise_counts: Some(noise),
            ..ChannelMetrics::default()
        };
        SensorHealth {
            id,
            index: id as usize - 1,
            status,
            findings: if status > Severity::Ok {
                vec![Finding {
                    kind: FindingKind::Noisy,
                    axis: None,
                    severity: status,
                    value: Some(noise),
                    message: format!("Sensor {id} is noisy."),
                }]
            } else {
                Vec::new()
            },
            channels: [c; 3],
            fit: None,
            drift: None,
        }
    }

    fn report() -> HealthReport {
        HealthReport {
            sensors: vec![
                sensor(1, 1.5, Severity::Ok),
                sensor(2, 12.0, Severity::Fail),
                sensor(3, 4.0, Severity::Warn),
                sensor(4, 1.0, Severity::Ok),
            ],
            poses: Vec::new(),
            fit: None,
            notes: Vec::new(),
            drift: magcal_core::health::DriftSummary::default(),
            thresholds: Thresholds::default(),
        }
    }

    fn ids(report: &HealthReport, state: &HealthViewState) -> Vec<u32> {
        table_order(report, state)
            .into_iter()
            .map(|i| report.sensors[i].id)
            .collect()
    }

    #[test]
    fn table_sorts_worst_first_and_reverses() {
        let r = report();
        let mut state = HealthViewState::default();
        assert_eq!(ids(&r, &state), [2, 3, 1, 4]);
        state.sort_by(SortKey::Metric(Metric::NoiseCounts));
        assert!(state.descending);
        assert_eq!(ids(&r, &state), [2, 3, 1, 4]);
        state.sort_by(SortKey::Metric(Metric::NoiseCounts));
        assert_eq!(ids(&r, &state), [4, 1, 3, 2]);
        state.sort_by(SortKey::Id);
        assert_eq!(ids(&r, &state), [1, 2, 3, 4]);
        // No fit: the residual is missing everywhere, so the id order stays.
        state.sort_by(SortKey::Metric(Metric::ResidualRatio));
        assert_eq!(ids(&r, &state), [1, 2, 3, 4]);
    }

    #[test]
    fn gain_sorts_by_its_distance_from_nominal() {
        let mut r = report();
        for (s, g) in r.sensors.iter_mut().zip([1.02, 0.7, 1.2, 0.95]) {
            s.channels = [ChannelMetrics {
                gain_ratio: Some(g),
                ..ChannelMetrics::default()
            }; 3];
        }
        let mut state = HealthViewState::default();
        state.sort_by(SortKey::Metric(Metric::GainRatio));
        assert!(state.descending);
        assert_eq!(ids(&r, &state), [2, 3, 4, 1]);
    }

    #[test]
    fn filter_matches_id_status_and_finding() {
        let r = report();
        let mut state = HealthViewState {
            filter: "noisy".into(),
            ..HealthViewState::default()
        };
        assert_eq!(ids(&r, &state), [2, 3]);
        state.filter = "fail".into();
        assert_eq!(ids(&r, &state), [2]);
        state.filter = "4".into();
        assert_eq!(ids(&r, &state), [4]);
        state.filter.clear();
        state.flagged_only = true;
        assert_eq!(ids(&r, &state), [2, 3]);
    }

    #[test]
    fn stacked_sensors_share_a_top_view_spot() {
        let rig = Rig::default_rig();
        let projected: Vec<[f64; 2]> = rig
            .sensors
            .iter()
            .map(|s| Projection::Top.project(&s.position_m))
            .collect();
        let stacks = stacks(&rig, &projected);
        assert_eq!(stacks.len(), 8);
        for (_, members) in &stacks {
            assert_eq!(members.len(), 4);
            let ys: Vec<f64> = members
                .iter()
                .map(|&i| rig.sensors[i].position_m.y)
                .collect();
            assert!(ys.windows(2).all(|w| w[0] < w[1]), "{ys:?}");
        }
    }
}

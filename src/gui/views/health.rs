//! Sensor health (issue 5): the array from above and unrolled from the side with every sensor
//! coloured by its status, the selected sensor's metrics, findings, raw signal across poses and
//! convergence, a table of all sensors sortable by any metric, and the flagged poses and the
//! suggested exclusions with one-click actions.
//!
//! Self-contained: [`show`] reads a [`HealthReport`] (and whatever [`HealthExtras`] it gets),
//! keeps its widget state in [`HealthViewState`], and returns what it asks the app to do as
//! [`HealthAction`]s; it never changes the session itself.

use egui::{Align2, Color32, FontId, Rect, Response, RichText, Role, Sense, Stroke, Ui, Vec2};
use egui_plot::{Legend, Line, LineStyle, Plot, PlotPoint, PlotPoints, PlotTransform, VLine};
use nalgebra::Vector3;

use crate::calibration::CalibrationResult;
use crate::captures::CaptureSet;
use crate::gui::geometry::{self, MM_PER_M, Projection};
use crate::gui::widgets::{self, colors};
use crate::health::{
    self, Axis, ExclusionTarget, FindingKind, HealthReport, Metric, PoseHealth, SensorHealth,
    Severity,
};
use crate::physics;
use crate::rig::Rig;

/// What the sensor table is sorted by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SortKey {
    Id,
    Metric(Metric),
}

impl SortKey {
    /// The direction a first click sorts in: worst first (small is bad for the response and
    /// the headroom, large for the rest); ids ascend.
    pub fn worst_first_descending(self) -> bool {
        !matches!(
            self,
            SortKey::Id | SortKey::Metric(Metric::ResponseRatio | Metric::HeadroomCounts)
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
}

impl Default for HealthViewState {
    fn default() -> Self {
        Self {
            selected: None,
            sort: SortKey::Metric(Metric::Status),
            descending: true,
            filter: String::new(),
            flagged_only: false,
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

/// What the view asks the app to do. Pose indices are the report's (non-baseline captures in
/// file order, see [`PoseHealth::index`]; [`PoseHealth::capture_index`] maps to the captures).
#[derive(Debug, Clone, PartialEq)]
pub enum HealthAction {
    /// The user picked a sensor (the view already shows it; other views may follow).
    SelectSensor(u32),
    /// Capture this pose again.
    Recapture { pose_index: usize },
    /// Show this pose's step in the protocol.
    ShowPose { pose_index: usize },
    /// Leave the sensor out of the fit and of localization.
    ExcludeSensor { id: u32, reason: String },
    /// Leave the channel (3 · sensor index + axis) out of the fit and of localization.
    ExcludeChannel { channel: usize, reason: String },
    /// Leave the pose out of the fit.
    ExcludePose { pose_index: usize, reason: String },
    /// Apply every item of [`HealthReport::suggested_exclusions`].
    ApplySuggestedExclusions,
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
    /// When set, the Recapture buttons are disabled and this says why ("connect a source").
    pub recapture_unavailable: Option<&'a str>,
}

impl HealthExtras<'_> {
    fn is_sensor_excluded(&self, id: u32) -> bool {
        self.excluded.contains(&ExclusionTarget::Sensor { id })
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

/// Draws the view; returns what the user asked for this frame.
pub fn show(
    ui: &mut Ui,
    state: &mut HealthViewState,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
) -> Vec<HealthAction> {
    let mut actions = Vec::new();
    if state.selected.is_some_and(|id| report.sensor(id).is_none()) {
        state.selected = None;
    }
    summary(ui, report);
    ui.add_space(2.0);
    egui::Panel::right("health-details")
        .resizable(true)
        .default_size(440.0)
        .size_range(320.0..=760.0)
        .show(ui, |ui| {
            egui::ScrollArea::vertical()
                .id_salt("health-details-scroll")
                .auto_shrink(false)
                .show(ui, |ui| {
                    sensor_details(ui, state, report, rig, extras, &mut actions);
                });
        });
    let rig_height = (ui.available_height() * 0.45).clamp(180.0, 380.0);
    ui.columns(2, |cols| {
        cols[0].label(RichText::new("Top view").strong())
            .on_hover_text("Seen from above (x–z). Sensors stacked in layers are fanned out along the radius: the top layer on the spot, lower layers stepping inwards.");
        top_view(&mut cols[0], state, report, rig, extras, rig_height, &mut actions);
        cols[1].label(RichText::new("Side view, unrolled").strong())
            .on_hover_text("The frame cut open and laid flat: angle around the frame against height, so every sensor shows.");
        side_view(&mut cols[1], state, report, rig, extras, rig_height, &mut actions);
    });
    ui.add_space(4.0);
    egui::Panel::right("health-actions")
        .resizable(true)
        .default_size(330.0)
        .size_range(240.0..=600.0)
        .show(ui, |ui| {
            egui::ScrollArea::vertical()
                .id_salt("health-actions-scroll")
                .auto_shrink(false)
                .show(ui, |ui| {
                    flagged_poses(ui, report, extras, &mut actions);
                    ui.add_space(8.0);
                    exclusions(ui, report, rig, extras, &mut actions);
                });
        });
    sensor_table(ui, state, report, extras, &mut actions);
    actions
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
    let ((s_ok, s_warn, s_fail), (p_ok, p_warn, p_fail)) = report.counts();
    ui.horizontal_wrapped(|ui| {
        let status = report.status();
        widgets::status_chip(
            ui,
            severity_color(status),
            format!("Health: {}", status.as_str()),
        );
        ui.separator();
        ui.label(format!("Sensors: {s_ok} ok, {s_warn} warn, {s_fail} fail"));
        ui.separator();
        ui.label(format!("Poses: {p_ok} ok, {p_warn} warn, {p_fail} fail"));
        ui.separator();
        match &report.fit {
            Some(f) => ui
                .label(RichText::new(format!("Fit: {}", f.source)).color(colors::MUTED))
                .on_hover_text(match f.median_residual_rms_counts {
                    Some(m) => format!("Median sensor residual {m:.2} counts rms"),
                    None => "No sensor residual".into(),
                }),
            None => ui
                .label(RichText::new("No fit: capture checks only").color(colors::MUTED))
                .on_hover_text("Gain, axes, residual and pose checks need a fitted array"),
        };
    });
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

// ---------------------------------------------------------------------------------------------
// Rig views

const DOT_RADIUS: f32 = 5.0;
/// Screen distance between the dots of sensors stacked at one spot of the top view.
const FAN_SPACING: f32 = 15.0;

fn select(state: &mut HealthViewState, id: u32, actions: &mut Vec<HealthAction>) {
    state.selected = Some(id);
    actions.push(HealthAction::SelectSensor(id));
}

/// One sensor's dot: clickable, with a tooltip and the accessible label
/// "Sensor 5 (top view)".
#[allow(clippy::too_many_arguments)]
fn sensor_dot(
    ui: &mut Ui,
    clip: Rect,
    view: &str,
    pos: egui::Pos2,
    label_dir: Vec2,
    sensor: &SensorHealth,
    state: &mut HealthViewState,
    excluded: bool,
    actions: &mut Vec<HealthAction>,
) {
    if !clip.contains(pos) {
        return;
    }
    let id = ui.scope_id().with(("health-dot", view, sensor.id));
    let hit = Rect::from_center_size(pos, Vec2::splat(2.0 * DOT_RADIUS + 5.0));
    let response = ui.interact(hit, id, Sense::click());
    let response = accessible(
        response,
        &format!("Sensor {} ({view} view)", sensor.id),
        None,
    )
    .on_hover_text(dot_tooltip(sensor, excluded));
    if response.clicked() {
        select(state, sensor.id, actions);
    }
    let painter = ui.painter().with_clip_rect(clip);
    let color = severity_color(sensor.status);
    let r = if response.hovered() {
        DOT_RADIUS + 1.5
    } else {
        DOT_RADIUS
    };
    if excluded {
        painter.circle(
            pos,
            r,
            colors::MUTED.gamma_multiply(0.4),
            Stroke::new(2.0, color),
        );
    } else {
        painter.circle_filled(pos, r, color);
    }
    if state.selected == Some(sensor.id) {
        painter.circle_stroke(
            pos,
            r + 3.0,
            Stroke::new(2.0, ui.visuals().strong_text_color()),
        );
    }
    let anchor = if label_dir.x >= 0.0 {
        Align2::LEFT_CENTER
    } else {
        Align2::RIGHT_CENTER
    };
    painter.text(
        pos + label_dir * (r + 6.0),
        anchor,
        sensor.id.to_string(),
        FontId::proportional(11.0),
        ui.visuals().text_color(),
    );
}

fn dot_tooltip(sensor: &SensorHealth, excluded: bool) -> String {
    let mut text = format!("Sensor {}: {}", sensor.id, sensor.status.as_str());
    if excluded {
        text.push_str(" (excluded)");
    }
    for f in sensor.findings.iter().filter(|f| f.severity > Severity::Ok) {
        text.push_str(&format!("\n• {}", finding_title(f.kind, f.axis)));
    }
    text.push_str("\nClick for its metrics, findings and signal.");
    text
}

fn finding_title(kind: FindingKind, axis: Option<Axis>) -> String {
    match axis {
        Some(a) => format!("{} ({})", kind.as_str(), a.as_str()),
        None => kind.as_str().to_string(),
    }
}

fn top_view(
    ui: &mut Ui,
    state: &mut HealthViewState,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    height: f32,
    actions: &mut Vec<HealthAction>,
) {
    let response = geometry::rig_view(ui, "health-top", rig, Projection::Top, height, |_| {});
    let transform = response.transform;
    let clip = transform.frame().intersect(ui.clip_rect());
    let projected: Vec<[f64; 2]> = rig
        .sensors
        .iter()
        .map(|s| Projection::Top.project(&s.position_m))
        .collect();
    let n = projected.len().max(1) as f64;
    let centre = [
        projected.iter().map(|p| p[0]).sum::<f64>() / n,
        projected.iter().map(|p| p[1]).sum::<f64>() / n,
    ];
    let centre_px = to_screen(&transform, centre);
    for (stack_pos, members) in stacks(rig, &projected) {
        let at = to_screen(&transform, stack_pos);
        let radial = (at - centre_px).normalized();
        let radial = if radial.is_finite() && radial.length() > 0.5 {
            radial
        } else {
            Vec2::X
        };
        let tangent = Vec2::new(-radial.y, radial.x);
        let tangent = if tangent.x < 0.0 { -tangent } else { tangent };
        // The top layer sits on the spot, lower ones step inwards (so none leaves the plot).
        let top = members.len() as f32 - 1.0;
        for (k, &index) in members.iter().enumerate() {
            let Some(sensor) = report.sensors.iter().find(|s| s.index == index) else {
                continue;
            };
            let pos = at - radial * ((top - k as f32) * FAN_SPACING);
            let excluded = extras.is_sensor_excluded(sensor.id);
            sensor_dot(
                ui, clip, "top", pos, tangent, sensor, state, excluded, actions,
            );
        }
    }
}

/// Sensors that share a spot of the top view (within 1 mm), each list ordered by height.
fn stacks(rig: &Rig, projected: &[[f64; 2]]) -> Vec<([f64; 2], Vec<usize>)> {
    let mut out: Vec<([f64; 2], Vec<usize>)> = Vec::new();
    for (i, p) in projected.iter().enumerate() {
        match out
            .iter_mut()
            .find(|(q, _)| (q[0] - p[0]).abs() < 1.0 && (q[1] - p[1]).abs() < 1.0)
        {
            Some((_, members)) => members.push(i),
            None => out.push((*p, vec![i])),
        }
    }
    for (_, members) in &mut out {
        members.sort_by(|&a, &b| {
            rig.sensors[a]
                .position_m
                .y
                .total_cmp(&rig.sensors[b].position_m.y)
        });
    }
    out
}

fn to_screen(transform: &PlotTransform, p: [f64; 2]) -> egui::Pos2 {
    transform.position_from_point(&PlotPoint::new(p[0], p[1]))
}

/// Angle around the frame of a point, degrees from +x towards +z.
fn azimuth_deg(p: &Vector3<f64>) -> f64 {
    p.z.atan2(p.x).to_degrees()
}

fn side_view(
    ui: &mut Ui,
    state: &mut HealthViewState,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    height: f32,
    actions: &mut Vec<HealthAction>,
) {
    let layers: Vec<f64> = rig.layer_y_values().iter().map(|y| y * MM_PER_M).collect();
    let (y_min, y_max) = layers
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &y| {
            (lo.min(y), hi.max(y))
        });
    let (y_min, y_max) = if y_min.is_finite() {
        (y_min, y_max)
    } else {
        (0.0, 100.0)
    };
    let response = Plot::new("health-side")
        .height(height)
        .x_axis_label("angle around the frame (°, from +x towards +z)")
        .y_axis_label("y (mm)")
        .include_x(-190.0)
        .include_x(190.0)
        .include_y(y_min - 20.0)
        .include_y(y_max + 20.0)
        .allow_scroll(false)
        .show_x(false)
        .show_y(false)
        .show(ui, |plot_ui| {
            for (i, y) in layers.iter().enumerate() {
                plot_ui.line(
                    Line::new(
                        format!("layer {i}"),
                        PlotPoints::new(vec![[-180.0, *y], [180.0, *y]]),
                    )
                    .color(colors::MUTED.gamma_multiply(0.6))
                    .width(1.0)
                    .allow_hover(false),
                );
            }
        });
    let transform = response.transform;
    let clip = transform.frame().intersect(ui.clip_rect());
    for sensor in &report.sensors {
        let Some(nominal) = rig.sensors.get(sensor.index) else {
            continue;
        };
        let p = [
            azimuth_deg(&nominal.position_m),
            nominal.position_m.y * MM_PER_M,
        ];
        let pos = to_screen(&transform, p);
        let excluded = extras.is_sensor_excluded(sensor.id);
        sensor_dot(
            ui,
            clip,
            "side",
            pos,
            Vec2::new(0.7, -0.7),
            sensor,
            state,
            excluded,
            actions,
        );
    }
}

// ---------------------------------------------------------------------------------------------
// The selected sensor

fn sensor_details(
    ui: &mut Ui,
    state: &mut HealthViewState,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    actions: &mut Vec<HealthAction>,
) {
    let Some(sensor) = state.selected.and_then(|id| report.sensor(id)) else {
        widgets::section_heading(ui, "Sensor details");
        ui.label("Click a sensor in the rig views or the table for its metrics, findings, raw signal and convergence.");
        return;
    };
    let excluded = extras.is_sensor_excluded(sensor.id);
    ui.horizontal(|ui| {
        ui.label(
            RichText::new(format!("Sensor {} · {}", sensor.id, sensor.status.as_str()))
                .size(18.0)
                .strong()
                .color(severity_color(sensor.status)),
        );
        if excluded {
            ui.label(RichText::new("excluded").color(colors::MUTED))
                .on_hover_text("Left out of the fit and of localization");
        }
    });
    if let Some(nominal) = rig.sensors.get(sensor.index) {
        let p = nominal.position_m * MM_PER_M;
        ui.label(
            RichText::new(format!(
                "Nominal position ({:.0}, {:.0}, {:.0}) mm · channels {}–{}",
                p.x,
                p.y,
                p.z,
                3 * sensor.index,
                3 * sensor.index + 2
            ))
            .color(colors::MUTED),
        );
    }
    exclusion_buttons(ui, sensor, rig, extras, excluded, actions);

    ui.add_space(4.0);
    ui.label(RichText::new("Findings").strong());
    if sensor.findings.is_empty() {
        ui.label("No findings: this sensor looks healthy.");
    }
    for f in &sensor.findings {
        ui.horizontal(|ui| {
            widgets::status_chip(
                ui,
                severity_color(f.severity),
                format!(
                    "{} · {}",
                    f.severity.as_str(),
                    finding_title(f.kind, f.axis)
                ),
            );
        });
        ui.add(egui::Label::new(f.message.as_str()).wrap());
    }

    ui.add_space(4.0);
    ui.label(RichText::new("Metrics").strong());
    metrics_grid(ui, sensor);

    ui.add_space(6.0);
    ui.label(RichText::new("Signal across poses (counts, baseline subtracted)").strong())
        .on_hover_text("Mean of each capture minus the baseline, per axis; dashed: what the fit predicts; vertical lines: flagged poses");
    signal_plot(ui, sensor, report, rig, extras);

    ui.add_space(6.0);
    ui.label(RichText::new("Convergence").strong())
        .on_hover_text("The fit's estimate of this sensor at each iteration");
    convergence(ui, sensor, rig, extras);
}

fn exclusion_buttons(
    ui: &mut Ui,
    sensor: &SensorHealth,
    rig: &Rig,
    extras: &HealthExtras,
    excluded: bool,
    actions: &mut Vec<HealthAction>,
) {
    if excluded {
        return;
    }
    ui.horizontal_wrapped(|ui| {
        let reason = sensor_reason(sensor);
        if ui
            .button(format!("Exclude sensor {}", sensor.id))
            .on_hover_text(
                "Leave this sensor out of the fit and of localization; the bundle records why",
            )
            .clicked()
        {
            actions.push(HealthAction::ExcludeSensor {
                id: sensor.id,
                reason,
            });
        }
        for axis in Axis::ALL {
            let fails: Vec<&str> = sensor
                .axis_findings(axis)
                .filter(|f| f.severity == Severity::Fail)
                .map(|f| f.message.as_str())
                .collect();
            let channel = 3 * sensor.index + axis.index();
            if fails.is_empty()
                || extras.is_excluded(&ExclusionTarget::Channel { index: channel }, rig)
            {
                continue;
            }
            if ui
                .button(format!("Exclude {} {}", sensor.id, axis.as_str()))
                .on_hover_text(
                    "Leave only this axis out of the fit and of localization; the other two stay",
                )
                .clicked()
            {
                actions.push(HealthAction::ExcludeChannel {
                    channel,
                    reason: fails.join(" "),
                });
            }
        }
    });
}

/// Why a sensor is excluded by hand: its flagged findings, or that it was a choice.
fn sensor_reason(sensor: &SensorHealth) -> String {
    let flagged: Vec<&str> = sensor
        .findings
        .iter()
        .filter(|f| f.severity > Severity::Ok)
        .map(|f| f.message.as_str())
        .collect();
    if flagged.is_empty() {
        format!("Sensor {} excluded by hand in the health view.", sensor.id)
    } else {
        flagged.join(" ")
    }
}

fn fmt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{v:.digits$}"),
        _ => "–".into(),
    }
}

fn metrics_grid(ui: &mut Ui, sensor: &SensorHealth) {
    type Row = (
        &'static str,
        usize,
        fn(&health::ChannelMetrics) -> Option<f64>,
        &'static str,
    );
    let rows: [Row; 9] = [
        (
            "noise (counts rms)",
            2,
            |c| c.noise_counts,
            "Spread over frames at rest; a healthy channel shows 1–2 counts",
        ),
        (
            "baseline (counts)",
            0,
            |c| c.baseline_counts,
            "Mean reading without the magnet",
        ),
        (
            "offset (counts)",
            0,
            |c| c.offset_counts,
            "Baseline minus the nominal zero-field counts",
        ),
        (
            "signal range (counts)",
            0,
            |c| c.signal_range_counts,
            "Max − min of the capture means over the magnet poses",
        ),
        (
            "response (× nominal)",
            2,
            |c| c.response_ratio,
            "Measured over predicted signal range; 1 responds as designed",
        ),
        (
            "headroom (counts)",
            0,
            |c| c.headroom_counts,
            "Smallest distance of a capture mean to an ADC rail",
        ),
        (
            "clipped captures",
            0,
            |c| Some(c.clipped_captures as f64),
            "Captures whose reading touches a rail",
        ),
        (
            "gain (× nominal)",
            3,
            |c| c.gain_ratio,
            "Fitted gain along this axis over the nominal counts per tesla",
        ),
        (
            "axis error (°)",
            1,
            |c| c.axis_error_deg,
            "Angle between the fitted and the nominal axis",
        ),
    ];
    egui::Grid::new(("health-metrics", sensor.id))
        .striped(true)
        .num_columns(4)
        .min_col_width(60.0)
        .show(ui, |ui| {
            ui.label("");
            for a in Axis::ALL {
                ui.label(
                    RichText::new(a.as_str())
                        .strong()
                        .color(colors::AXES[a.index()]),
                );
            }
            ui.end_row();
            for (name, digits, get, tip) in rows {
                ui.label(name).on_hover_text(tip);
                for c in &sensor.channels {
                    ui.label(fmt(get(c), digits));
                }
                ui.end_row();
            }
        });
    match sensor.fit {
        Some(fit) if fit.fitted => {
            ui.label(format!(
                "Residual {} counts rms ({} × the array median) · moved {} mm from nominal",
                fmt(fit.residual_rms_counts, 2),
                fmt(fit.residual_ratio, 2),
                fmt(fit.position_shift_mm, 1)
            ));
        }
        Some(_) => {
            ui.label("Not fitted (left out of the fit): nominal values kept.");
        }
        None => {
            ui.label(
                RichText::new("No fit: gain, axis and residual need a fitted array.")
                    .color(colors::MUTED),
            );
        }
    }
}

/// Per-axis (pose index, counts) of the sensor's baseline-subtracted capture means, and the
/// fit's prediction at the nominal poses when a calibration is given. `None` when the captures
/// do not match the sensor.
#[allow(clippy::type_complexity)]
pub fn signal_series(
    sensor_index: usize,
    rig: &Rig,
    captures: &CaptureSet,
    calibration: Option<&CalibrationResult>,
) -> Option<([Vec<[f64; 2]>; 3], Option<[Vec<[f64; 2]>; 3]>)> {
    if captures.sensor_count != rig.sensor_count() || sensor_index >= rig.sensor_count() {
        return None;
    }
    let base = 3 * sensor_index;
    let baseline: [f64; 3] = match captures.baseline_counts() {
        Some(b) => [*b.get(base)?, *b.get(base + 1)?, *b.get(base + 2)?],
        None => [rig.adc.zero_field_counts(); 3],
    };
    let mut measured: [Vec<[f64; 2]>; 3] = Default::default();
    for (i, c) in captures.poses().enumerate() {
        for (a, series) in measured.iter_mut().enumerate() {
            if let Some(v) = c.mean_counts.get(base + a) {
                series.push([i as f64, v - baseline[a]]);
            }
        }
    }
    let predicted = calibration.and_then(|cal| {
        let s = cal.sensors.get(sensor_index)?;
        if cal.sensors.len() != rig.sensor_count() || s.id != rig.sensors[sensor_index].id {
            return None;
        }
        let strength = physics::dipole_strength_tm3(cal.moment_am2);
        let mut out: [Vec<[f64; 2]>; 3] = Default::default();
        for (i, c) in captures.poses().enumerate() {
            let Some(pose) = &c.pose else { continue };
            let counts = s.gain_counts_per_tesla * physics::field_t(strength, pose, &s.position_m);
            for (a, series) in out.iter_mut().enumerate() {
                series.push([i as f64, counts[a]]);
            }
        }
        Some(out)
    });
    Some((measured, predicted))
}

fn signal_plot(
    ui: &mut Ui,
    sensor: &SensorHealth,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
) {
    let Some(captures) = extras.captures else {
        ui.label(RichText::new("Not shown: the view was given no captures.").color(colors::MUTED));
        return;
    };
    let Some((measured, predicted)) =
        signal_series(sensor.index, rig, captures, extras.calibration)
    else {
        ui.label(
            RichText::new("Not shown: the captures do not match this rig.").color(colors::MUTED),
        );
        return;
    };
    if captures.baseline_counts().is_none() {
        ui.label(
            RichText::new("No baseline captured: the nominal zero-field counts are subtracted.")
                .color(colors::MUTED),
        );
    }
    let flagged: Vec<&PoseHealth> = report
        .poses
        .iter()
        .filter(|p| p.status > Severity::Ok)
        .collect();
    Plot::new(("health-signal", sensor.id))
        .height(180.0)
        .legend(Legend::default())
        .x_axis_label("pose")
        .y_axis_label("counts")
        .allow_scroll(false)
        .show(ui, |plot_ui| {
            for p in &flagged {
                plot_ui.vline(
                    VLine::new("", p.index as f64)
                        .color(severity_color(p.status).gamma_multiply(0.6))
                        .width(1.0),
                );
            }
            for (a, series) in measured.into_iter().enumerate() {
                plot_ui.line(
                    Line::new(Axis::ALL[a].as_str(), PlotPoints::new(series))
                        .color(colors::AXES[a])
                        .width(1.5),
                );
            }
            if let Some(predicted) = predicted {
                for (a, series) in predicted.into_iter().enumerate() {
                    // Named like the measured line so one legend entry toggles both.
                    plot_ui.line(
                        Line::new(Axis::ALL[a].as_str(), PlotPoints::new(series))
                            .color(colors::AXES[a])
                            .style(LineStyle::dashed_dense())
                            .width(1.0),
                    );
                }
            }
        });
}

fn convergence(ui: &mut Ui, sensor: &SensorHealth, rig: &Rig, extras: &HealthExtras) {
    let Some(cal) = extras.calibration else {
        ui.label(RichText::new("Not shown: the view was given no fit.").color(colors::MUTED));
        return;
    };
    let Some(cal_sensor) = cal
        .sensors
        .get(sensor.index)
        .filter(|s| s.id == sensor.id && cal.sensors.len() == rig.sensor_count())
    else {
        ui.label(RichText::new("Not shown: the fit does not match this rig.").color(colors::MUTED));
        return;
    };
    if !cal_sensor.fitted {
        ui.label("Not fitted (left out of the fit).");
        return;
    }
    let nominal = rig.sensors[sensor.index].position_m;
    let iterates = crate::gui::views::fit::sensor_iterates(&cal.history, sensor.index);
    let series = |f: &dyn Fn(&crate::calibration::SensorParams) -> f64| {
        crate::gui::views::fit::curve(&iterates, f)
    };
    if cal.history.len() < 2 {
        ui.label(RichText::new("The fit recorded no iterations.").color(colors::MUTED));
        return;
    }
    ui.columns(2, |cols| {
        cols[0].label("k (counts/µT)");
        Plot::new(("health-k", sensor.id))
            .height(150.0)
            .legend(Legend::default())
            .x_axis_label("iteration")
            .allow_scroll(false)
            .show(&mut cols[0], |plot_ui| {
                for a in Axis::ALL {
                    let i = a.index();
                    plot_ui.line(
                        Line::new(
                            format!("k{}", a.as_str()),
                            PlotPoints::new(series(&|p| p.k[i] * 1e-6)),
                        )
                        .color(colors::AXES[i]),
                    );
                }
            });
        cols[1].label("position − nominal (mm)");
        Plot::new(("health-position", sensor.id))
            .height(150.0)
            .legend(Legend::default())
            .x_axis_label("iteration")
            .allow_scroll(false)
            .show(&mut cols[1], |plot_ui| {
                for a in Axis::ALL {
                    let i = a.index();
                    plot_ui.line(
                        Line::new(
                            a.as_str(),
                            PlotPoints::new(series(&|p| (p.position_m[i] - nominal[i]) * MM_PER_M)),
                        )
                        .color(colors::AXES[i]),
                    );
                }
            });
    });
}

// ---------------------------------------------------------------------------------------------
// The sensor table

/// The finding kinds a metric column stands for (to colour its cells).
fn metric_kinds(metric: Metric) -> &'static [FindingKind] {
    match metric {
        Metric::Status | Metric::PositionShiftMm => &[],
        Metric::NoiseCounts => &[FindingKind::Noisy],
        Metric::OffsetCounts => &[FindingKind::Offset],
        Metric::ResponseRatio => &[FindingKind::Dead, FindingKind::Stuck],
        Metric::HeadroomCounts => &[FindingKind::Saturated],
        Metric::GainErrorPercent => &[FindingKind::Gain],
        Metric::AxisErrorDeg => &[FindingKind::Axes],
        Metric::ResidualRmsCounts | Metric::ResidualRatio => &[FindingKind::Residual],
    }
}

fn metric_digits(metric: Metric) -> usize {
    match metric {
        Metric::Status => 0,
        Metric::OffsetCounts | Metric::HeadroomCounts => 0,
        Metric::ResponseRatio | Metric::ResidualRatio => 2,
        _ => 1,
    }
}

fn matches_filter(sensor: &SensorHealth, state: &HealthViewState) -> bool {
    if state.flagged_only && sensor.status == Severity::Ok {
        return false;
    }
    state.filter.split_whitespace().all(|word| {
        let word = word.to_lowercase();
        word == sensor.id.to_string()
            || word == sensor.status.as_str()
            || sensor
                .findings
                .iter()
                .filter(|f| f.severity > Severity::Ok)
                .any(|f| f.kind.as_str().contains(&word))
    })
}

/// The rows of the table: indices into `report.sensors`, filtered and sorted as `state` says.
/// Sensors without the metric come last in either direction; ties keep the id order.
pub fn table_order(report: &HealthReport, state: &HealthViewState) -> Vec<usize> {
    let mut rows: Vec<usize> = (0..report.sensors.len())
        .filter(|&i| matches_filter(&report.sensors[i], state))
        .collect();
    let key = |i: usize| -> Option<f64> {
        let s = &report.sensors[i];
        match state.sort {
            SortKey::Id => Some(f64::from(s.id)),
            SortKey::Metric(m) => s.metric(m).filter(|v| v.is_finite()),
        }
    };
    rows.sort_by(|&a, &b| {
        let ord = match (key(a), key(b)) {
            (Some(x), Some(y)) => {
                if state.descending {
                    y.total_cmp(&x)
                } else {
                    x.total_cmp(&y)
                }
            }
            (Some(_), None) => std::cmp::Ordering::Less,
            (None, Some(_)) => std::cmp::Ordering::Greater,
            (None, None) => std::cmp::Ordering::Equal,
        };
        ord.then(report.sensors[a].id.cmp(&report.sensors[b].id))
    });
    rows
}

fn sensor_table(
    ui: &mut Ui,
    state: &mut HealthViewState,
    report: &HealthReport,
    extras: &HealthExtras,
    actions: &mut Vec<HealthAction>,
) {
    let rows = table_order(report, state);
    ui.horizontal(|ui| {
        ui.label(RichText::new("Sensors").strong());
        let l = ui.label("Filter");
        ui.add(
            egui::TextEdit::singleline(&mut state.filter)
                .hint_text("id, status or finding")
                .desired_width(150.0),
        )
        .labelled_by(l.id)
        .on_hover_text("Words a listed sensor must match: its id (12), status (fail) or a finding (dead, noisy)");
        ui.checkbox(&mut state.flagged_only, "Flagged only")
            .on_hover_text("List only sensors with a warning or a failure");
        ui.label(
            RichText::new(format!("{} of {} shown", rows.len(), report.sensors.len()))
                .color(colors::MUTED),
        );
    });
    let columns: Vec<SortKey> = std::iter::once(SortKey::Id)
        .chain(Metric::ALL.iter().map(|&m| SortKey::Metric(m)))
        .collect();
    egui::ScrollArea::both()
        .id_salt("health-table-scroll")
        .auto_shrink(false)
        .show(ui, |ui| {
            egui::Grid::new("health-table")
                .striped(true)
                .num_columns(columns.len() + 1)
                .min_col_width(40.0)
                .show(ui, |ui| {
                    for &key in &columns {
                        let sorted = state.sort == key;
                        let arrow = match (sorted, state.descending) {
                            (false, _) => "",
                            (true, true) => " ▼",
                            (true, false) => " ▲",
                        };
                        let response =
                            ui.selectable_label(sorted, format!("{}{arrow}", key.label()));
                        let response =
                            accessible(response, &format!("Sort by {}", key.label()), Some(sorted))
                                .on_hover_text(
                                    "Sort by this column (worst first); click again to reverse",
                                );
                        if response.clicked() {
                            state.sort_by(key);
                        }
                    }
                    ui.label(RichText::new("findings").strong());
                    ui.end_row();
                    for &i in &rows {
                        let s = &report.sensors[i];
                        let selected = state.selected == Some(s.id);
                        let response = ui.selectable_label(selected, s.id.to_string());
                        let response =
                            accessible(response, &format!("Sensor {}", s.id), Some(selected))
                                .on_hover_text("Show this sensor's metrics, findings and signal");
                        if response.clicked() {
                            select(state, s.id, actions);
                        }
                        for &m in &Metric::ALL {
                            if m == Metric::Status {
                                let text = if extras.is_sensor_excluded(s.id) {
                                    format!("{} (excl.)", s.status.as_str())
                                } else {
                                    s.status.as_str().to_string()
                                };
                                ui.label(RichText::new(text).color(severity_color(s.status)));
                                continue;
                            }
                            let worst = metric_kinds(m)
                                .iter()
                                .filter_map(|&k| s.worst(k))
                                .max()
                                .unwrap_or(Severity::Ok);
                            let text = RichText::new(fmt(s.metric(m), metric_digits(m)));
                            ui.label(if worst > Severity::Ok {
                                text.color(severity_color(worst)).strong()
                            } else {
                                text
                            });
                        }
                        let flagged: Vec<&health::Finding> = s
                            .findings
                            .iter()
                            .filter(|f| f.severity > Severity::Ok)
                            .collect();
                        let summary = flagged
                            .iter()
                            .map(|f| finding_title(f.kind, f.axis))
                            .collect::<Vec<_>>()
                            .join(", ");
                        let response = ui.label(if summary.is_empty() {
                            "–".to_string()
                        } else {
                            summary
                        });
                        if !flagged.is_empty() {
                            let messages = flagged
                                .iter()
                                .map(|f| f.message.as_str())
                                .collect::<Vec<_>>()
                                .join("\n");
                            response.on_hover_text(messages);
                        }
                        ui.end_row();
                    }
                });
        });
}

// ---------------------------------------------------------------------------------------------
// Poses and exclusions

fn flagged_poses(
    ui: &mut Ui,
    report: &HealthReport,
    extras: &HealthExtras,
    actions: &mut Vec<HealthAction>,
) {
    widgets::section_heading(ui, "Flagged poses");
    let checked = report.poses.iter().filter(|p| p.value.is_some()).count();
    let flagged: Vec<&PoseHealth> = report
        .poses
        .iter()
        .filter(|p| p.status > Severity::Ok)
        .collect();
    if flagged.is_empty() {
        if checked == 0 {
            ui.label("Poses not checked: the pose check needs a fitted array.");
        } else {
            ui.label(format!(
                "No pose stands out ({checked} of {} checked).",
                report.poses.len()
            ));
        }
        return;
    }
    for p in flagged {
        ui.horizontal_wrapped(|ui| {
            widgets::status_chip(
                ui,
                severity_color(p.status),
                format!("Pose {} ({})", p.index, p.capture_kind.as_str()),
            );
            let button = egui::Button::new(if p.recapture {
                RichText::new("Recapture").strong()
            } else {
                RichText::new("Recapture")
            });
            let response = ui.add_enabled(extras.recapture_unavailable.is_none(), button);
            let response = accessible(response, &format!("Recapture pose {}", p.index), None)
                .on_hover_text("Go to this pose's step and capture it again (the magnet was probably misplaced)")
                .on_disabled_hover_text(extras.recapture_unavailable.unwrap_or(""));
            if response.clicked() {
                actions.push(HealthAction::Recapture {
                    pose_index: p.index,
                });
            }
            let response = ui.button("Show");
            if accessible(response, &format!("Show pose {}", p.index), None)
                .on_hover_text("Show this pose's step in the protocol")
                .clicked()
            {
                actions.push(HealthAction::ShowPose {
                    pose_index: p.index,
                });
            }
            let target = ExclusionTarget::Pose { index: p.index };
            if extras.excluded.contains(&target) {
                ui.label(RichText::new("excluded").color(colors::MUTED));
            } else {
                let response = ui.button("Exclude");
                if accessible(response, &format!("Exclude pose {}", p.index), None)
                    .on_hover_text("Leave this pose out of the fit; the bundle records why")
                    .clicked()
                {
                    actions.push(HealthAction::ExcludePose {
                        pose_index: p.index,
                        reason: p.message.clone(),
                    });
                }
            }
        });
        ui.add(egui::Label::new(p.message.as_str()).wrap());
        let mut numbers = Vec::new();
        if let Some(v) = p.apparent_shift_mm {
            numbers.push(format!("apparent shift {v:.1} mm"));
        }
        if let Some(v) = p.apparent_tilt_deg {
            numbers.push(format!("tilt {v:.1}°"));
        }
        if let Some(v) = p.residual_rms_counts {
            numbers.push(format!("residual {v:.1} counts rms"));
        }
        if let Some(v) = p.value {
            numbers.push(format!("{v:.1} × the median"));
        }
        if !numbers.is_empty() {
            ui.label(RichText::new(numbers.join(" · ")).color(colors::MUTED));
        }
        ui.add_space(4.0);
    }
}

fn exclusions(
    ui: &mut Ui,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    actions: &mut Vec<HealthAction>,
) {
    widgets::section_heading(ui, "Suggested exclusions");
    let suggested = report.suggested_exclusions();
    if suggested.is_empty() {
        ui.label("None: no check failed.");
        return;
    }
    let pending = suggested
        .items
        .iter()
        .filter(|e| !extras.is_excluded(&e.target, rig))
        .count();
    if ui
        .add_enabled(pending > 0, egui::Button::new(RichText::new("Apply all").strong()))
        .on_hover_text("Leave all of these out of the fit and of localization; the bundle records each with its reason")
        .on_disabled_hover_text("All of them are excluded already")
        .clicked()
    {
        actions.push(HealthAction::ApplySuggestedExclusions);
    }
    for e in &suggested.items {
        let name = health::describe_target(&e.target, rig);
        ui.horizontal(|ui| {
            ui.label(RichText::new(&name).strong());
            if extras.is_excluded(&e.target, rig) {
                ui.label(RichText::new("excluded").color(colors::MUTED));
            } else {
                let response = ui.button("Apply");
                if accessible(response, &format!("Apply exclusion of {name}"), None)
                    .on_hover_text("Leave this out of the fit and of localization")
                    .clicked()
                {
                    let reason = e.reason.clone();
                    actions.push(match e.target {
                        ExclusionTarget::Sensor { id } => {
                            HealthAction::ExcludeSensor { id, reason }
                        }
                        ExclusionTarget::Channel { index } => HealthAction::ExcludeChannel {
                            channel: index,
                            reason,
                        },
                        ExclusionTarget::Pose { index } => HealthAction::ExcludePose {
                            pose_index: index,
                            reason,
                        },
                    });
                }
            }
        });
        ui.add(egui::Label::new(RichText::new(&e.reason).color(colors::MUTED)).wrap());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::health::{ChannelMetrics, Finding, Thresholds};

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

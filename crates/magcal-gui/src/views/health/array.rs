//! The array as the health view draws it: from above and unrolled from the side, every sensor
//! a dot in its status colour.

use egui::{Align2, FontId, Rect, Sense, Stroke, Ui, Vec2};
use egui_plot::{Line, Plot, PlotPoint, PlotPoints, PlotTransform};
use nalgebra::Vector3;

use super::*;
// ---------------------------------------------------------------------------------------------
// Rig views

pub(super) const DOT_RADIUS: f32 = 5.0;
/// Screen distance between the dots of sensors stacked at one spot of the top view.
pub(super) const FAN_SPACING: f32 = 15.0;

pub(super) fn select(state: &mut HealthViewState, id: u32) {
    state.selected = Some(id);
}

/// One sensor's dot: clickable, with a tooltip and the accessible label
/// "Sensor 5 (top view)".
#[allow(clippy::too_many_arguments)]
pub(super) fn sensor_dot(
    ui: &mut Ui,
    clip: Rect,
    view: &str,
    pos: egui::Pos2,
    label_dir: Vec2,
    sensor: &SensorHealth,
    state: &mut HealthViewState,
    excluded: bool,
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
        select(state, sensor.id);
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

pub(super) fn dot_tooltip(sensor: &SensorHealth, excluded: bool) -> String {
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

pub(super) fn finding_title(kind: FindingKind, axis: Option<Axis>) -> String {
    match axis {
        Some(a) => format!("{} ({})", kind.as_str(), a.as_str()),
        None => kind.as_str().to_string(),
    }
}

pub(super) fn top_view(
    ui: &mut Ui,
    state: &mut HealthViewState,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    height: f32,
) -> Rect {
    let projection = geometry::views_for(rig)[0];
    projected_view(
        ui,
        "health-top",
        "top",
        projection,
        state,
        report,
        rig,
        extras,
        height,
    )
}

/// The array in `projection` with every sensor a dot; sensors that share a spot are fanned
/// out towards the middle. `view` names the dots ("Sensor 5 (top view)").
#[allow(clippy::too_many_arguments)]
pub(super) fn projected_view(
    ui: &mut Ui,
    id: &str,
    view: &str,
    projection: Projection,
    state: &mut HealthViewState,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    height: f32,
) -> Rect {
    let response = geometry::rig_view(ui, id, rig, projection, height, |_| {});
    let drawn = response.response.rect;
    let transform = response.transform;
    let clip = transform.frame().intersect(ui.clip_rect());
    let projected: Vec<[f64; 2]> = rig
        .sensors
        .iter()
        .map(|s| projection.project(&s.position_m))
        .collect();
    let n = projected.len().max(1) as f64;
    let centre = [
        projected.iter().map(|p| p[0]).sum::<f64>() / n,
        projected.iter().map(|p| p[1]).sum::<f64>() / n,
    ];
    let centre_px = to_screen(&transform, centre);
    // A layout seen edge-on is a line: fan its stacks across the line, not along it (where
    // they would land on their neighbours).
    let spread = |k: usize| {
        let (lo, hi) = projected
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p[k]), hi.max(p[k]))
            });
        hi - lo
    };
    let across = if spread(1) < 1.0 {
        Some(Vec2::Y)
    } else if spread(0) < 1.0 {
        Some(-Vec2::X)
    } else {
        None
    };
    for (stack_pos, members) in stacks(rig, &projected) {
        let at = to_screen(&transform, stack_pos);
        let radial = across.unwrap_or_else(|| (at - centre_px).normalized());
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
            sensor_dot(ui, clip, view, pos, tangent, sensor, state, excluded);
        }
    }
    drawn
}

/// Sensors that share a spot of the top view (within 1 mm), each list ordered by height.
pub(super) fn stacks(rig: &Rig, projected: &[[f64; 2]]) -> Vec<([f64; 2], Vec<usize>)> {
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

pub(super) fn to_screen(transform: &PlotTransform, p: [f64; 2]) -> egui::Pos2 {
    transform.position_from_point(&PlotPoint::new(p[0], p[1]))
}

/// Angle around the frame of a point, degrees from +x towards +z.
pub(super) fn azimuth_deg(p: &Vector3<f64>) -> f64 {
    p.z.atan2(p.x).to_degrees()
}

pub(super) fn side_view(
    ui: &mut Ui,
    state: &mut HealthViewState,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    height: f32,
) -> Rect {
    // Unrolled around the frame only for a ring; any other layout in its second projection.
    if !geometry::is_ring(rig) {
        let projection = geometry::views_for(rig)[1];
        return projected_view(
            ui,
            "health-side",
            "side",
            projection,
            state,
            report,
            rig,
            extras,
            height,
        );
    }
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
    // The angle runs once round the frame, −180° … 180°, marked every 45°.
    let response = Plot::new("health-side")
        .height(height)
        .x_axis_label("angle around the frame (°; 0° = +x, 90° = +z)")
        .y_axis_label("height y (mm)")
        .default_x_bounds(-180.0, 180.0)
        .x_grid_spacer(egui_plot::uniform_grid_spacer(|_| [15.0, 45.0, 90.0]))
        .x_axis_formatter(|mark, _| format!("{:.0}°", mark.value))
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
        // Labels point inwards near the ends, so the plot's edge does not cut them.
        let label_dir = if p[0] > 120.0 {
            Vec2::new(-0.7, -0.7)
        } else {
            Vec2::new(0.7, -0.7)
        };
        sensor_dot(ui, clip, "side", pos, label_dir, sensor, state, excluded);
    }
    response.response.rect
}

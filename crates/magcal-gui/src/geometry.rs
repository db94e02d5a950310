//! Top (x–z, seen from above), side (x–y, seen from +z) and end (z–y, seen from +x) views of
//! the rig in millimetres, shared by the protocol, error-map, health and track screens.
//! Callers add their own plot items. [`views_for`] picks the views that show a layout: a
//! ring from above and from the side, a plane face-on (then edge-on), a cloud in all three.

use egui::{Color32, Ui};
use egui_plot::{Arrows, Line, MarkerShape, Plot, PlotPoints, PlotUi, Points};
use nalgebra::Vector3;

use crate::widgets::colors;
use magcal_core::rig::Rig;

pub const MM_PER_M: f64 = 1000.0;

/// Which projection a view shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Projection {
    /// Looking down from +y: x to the right, +z towards the bottom of the screen.
    Top,
    /// Looking from +z: x to the right, y up.
    Side,
    /// Looking from +x: z to the right, y up.
    End,
}

/// The views that show `rig`'s layout ([`magcal_core::volume::classify_layout`]): a ring from above
/// and from the side; a plane face-on first, then edge-on; a cloud in all three projections.
pub fn views_for(rig: &Rig) -> Vec<Projection> {
    let placements = rig.sensor_placements();
    match magcal_core::volume::classify_layout(&placements) {
        magcal_core::volume::Layout::Ring => vec![Projection::Top, Projection::Side],
        magcal_core::volume::Layout::Cloud => {
            vec![Projection::Top, Projection::Side, Projection::End]
        }
        magcal_core::volume::Layout::Plane => {
            let (volume, _) = magcal_core::volume::from_layout(&placements, None);
            let n = volume.world_from_volume.column(2).abs();
            // Face-on: the view whose line of sight is closest to the normal.
            if n.y >= n.x && n.y >= n.z {
                vec![Projection::Top, Projection::Side]
            } else if n.z >= n.x {
                vec![Projection::Side, Projection::Top]
            } else {
                vec![Projection::End, Projection::Top]
            }
        }
    }
}

/// A direction in world words: "+x", "+y (up)", "−z" when it lies within `tolerance` (the
/// length of the difference of unit vectors) of a world axis (y is up, SPEC §2), otherwise
/// its components "(0.87, 0.00, −0.50)".
pub fn world_direction_name(d: &Vector3<f64>, tolerance: f64) -> String {
    let d = d.normalize();
    for (v, name) in [
        (Vector3::x(), "+x"),
        (Vector3::y(), "+y (up)"),
        (Vector3::z(), "+z"),
        (-Vector3::x(), "−x"),
        (-Vector3::y(), "−y (down)"),
        (-Vector3::z(), "−z"),
    ] {
        if (d - v).norm() < tolerance {
            return name.to_string();
        }
    }
    let c = |v: f64| {
        // No "−0.00": a component that rounds to zero reads as 0.
        let v = if v.abs() < 0.005 { 0.0 } else { v };
        format!("{v:.2}").replace('-', "−")
    };
    format!("({}, {}, {})", c(d.x), c(d.y), c(d.z))
}

/// The rig's sensors form a ring (the views then draw its frame).
pub fn is_ring(rig: &Rig) -> bool {
    magcal_core::volume::classify_layout(&rig.sensor_placements())
        == magcal_core::volume::Layout::Ring
}

/// A length for direction arrows that suits the rig's size: a fifth of its largest extent,
/// 5 … 40 mm.
pub fn marker_length_mm(rig: &Rig) -> f64 {
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for s in &rig.sensors {
        lo = lo.inf(&s.position_m);
        hi = hi.sup(&s.position_m);
    }
    let extent_mm = (hi - lo).max() * MM_PER_M;
    if extent_mm.is_finite() {
        (0.2 * extent_mm).clamp(5.0, 40.0)
    } else {
        40.0
    }
}

impl Projection {
    /// Plot coordinates (mm) of a world point (m).
    pub fn project(self, p_m: &Vector3<f64>) -> [f64; 2] {
        match self {
            Projection::Top => [p_m.x * MM_PER_M, p_m.z * MM_PER_M],
            Projection::Side => [p_m.x * MM_PER_M, p_m.y * MM_PER_M],
            Projection::End => [p_m.z * MM_PER_M, p_m.y * MM_PER_M],
        }
    }

    /// A direction projected on the view plane (unit-free).
    pub fn project_direction(self, d: &Vector3<f64>) -> [f64; 2] {
        match self {
            Projection::Top => [d.x, d.z],
            Projection::Side => [d.x, d.y],
            Projection::End => [d.z, d.y],
        }
    }

    /// The view's name for titles.
    pub fn title(self) -> &'static str {
        match self {
            Projection::Top => "Top view (from +y)",
            Projection::Side => "Side view (from +z)",
            Projection::End => "End view (from +x)",
        }
    }

    pub fn axis_labels(self) -> (&'static str, &'static str) {
        match self {
            Projection::Top => ("x (mm)", "z (mm)"),
            Projection::Side => ("x (mm)", "y (mm)"),
            Projection::End => ("z (mm)", "y (mm)"),
        }
    }
}

/// Shows a rig view: frame outline and sensors, then whatever `add` draws.
pub fn rig_view(
    ui: &mut Ui,
    id: &str,
    rig: &Rig,
    projection: Projection,
    height: f32,
    add: impl FnOnce(&mut PlotUi<'_>),
) -> egui_plot::PlotResponse<()> {
    let (x_label, y_label) = projection.axis_labels();
    let sensors: Vec<[f64; 2]> = rig
        .sensors
        .iter()
        .map(|s| projection.project(&s.position_m))
        .collect();
    let outline = frame_outline(rig, projection);
    let (min, max) = extent(&sensors);
    // Room around the sensors in proportion to the array (a 2 cm patch is not lost in it).
    let pad = (0.15 * (max[0] - min[0]).max(max[1] - min[1])).clamp(3.0, 20.0);
    Plot::new(id)
        .height(height)
        .data_aspect(1.0)
        .invert_y(projection == Projection::Top)
        .x_axis_label(x_label)
        .y_axis_label(y_label)
        // 1-2-5 steps: the default log-10 grid labelled a 500 mm axis with a lone "0" when the
        // view is narrow.
        .x_grid_spacer(crate::widgets::nice_marks_x)
        .y_grid_spacer(crate::widgets::nice_marks_y)
        .x_axis_formatter(crate::widgets::step_label)
        .y_axis_formatter(crate::widgets::step_label)
        .include_x(min[0] - pad)
        .include_x(max[0] + pad)
        .include_y(min[1] - pad)
        .include_y(max[1] + pad)
        .allow_scroll(false)
        .show(ui, |plot_ui| {
            for (i, line) in outline.into_iter().enumerate() {
                plot_ui.line(
                    Line::new(format!("frame {i}"), PlotPoints::new(line))
                        .color(colors::MUTED.gamma_multiply(0.6))
                        .width(1.0)
                        .allow_hover(false),
                );
            }
            plot_ui.points(
                Points::new("sensors", PlotPoints::new(sensors))
                    .shape(MarkerShape::Square)
                    .radius(3.0)
                    .color(colors::MUTED),
            );
            add(plot_ui);
        })
}

/// The frame's outline: for a ring, in the top view the ellipse through the sensors and in the
/// side view one horizontal line per layer; for any other layout the sensors' bounding
/// rectangle in the view (the board's edge), when it has an area.
fn frame_outline(rig: &Rig, projection: Projection) -> Vec<Vec<[f64; 2]>> {
    let pts: Vec<[f64; 2]> = rig
        .sensors
        .iter()
        .map(|s| projection.project(&s.position_m))
        .collect();
    let (min, max) = extent(&pts);
    if !is_ring(rig) || projection == Projection::End {
        if max[0] - min[0] < 1e-3 || max[1] - min[1] < 1e-3 {
            return Vec::new();
        }
        return vec![vec![
            [min[0], min[1]],
            [max[0], min[1]],
            [max[0], max[1]],
            [min[0], max[1]],
            [min[0], min[1]],
        ]];
    }
    match projection {
        Projection::Top => {
            // The nominal frame is an ellipse; fit its semi-axes from the sensors' extent
            // (the sensors sit at ±22.5° off the axes, so scale up by 1/cos 22.5°).
            let a_mm = rig
                .sensors
                .iter()
                .map(|s| (s.position_m.x * MM_PER_M).abs())
                .fold(0.0, f64::max);
            let b_mm = rig
                .sensors
                .iter()
                .map(|s| (s.position_m.z * MM_PER_M).abs())
                .fold(0.0, f64::max);
            let cx = 0.5 * (min[0] + max[0]);
            let cz = 0.5 * (min[1] + max[1]);
            let (a, b) = ellipse_axes_through(&pts, cx, cz, a_mm, b_mm);
            vec![
                (0..=96)
                    .map(|i| {
                        let t = i as f64 / 96.0 * std::f64::consts::TAU;
                        [cx + a * t.cos(), cz + b * t.sin()]
                    })
                    .collect(),
            ]
        }
        Projection::Side | Projection::End => rig
            .layer_y_values()
            .iter()
            .map(|y| vec![[min[0], y * MM_PER_M], [max[0], y * MM_PER_M]])
            .collect(),
    }
}

/// Semi-axes of an axis-aligned ellipse centred at (cx, cz) through the points, found by a
/// least-squares fit of 1/a² and 1/b²; falls back to the extents when it is degenerate.
fn ellipse_axes_through(pts: &[[f64; 2]], cx: f64, cz: f64, a0: f64, b0: f64) -> (f64, f64) {
    // Solve [Σu² Σuv; Σuv Σv²] [p q]ᵀ = [Σu Σv]ᵀ with u = dx², v = dz², p = 1/a², q = 1/b².
    let (mut suu, mut suv, mut svv, mut su, mut sv) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for p in pts {
        let u = (p[0] - cx).powi(2);
        let v = (p[1] - cz).powi(2);
        suu += u * u;
        suv += u * v;
        svv += v * v;
        su += u;
        sv += v;
    }
    let det = suu * svv - suv * suv;
    if det.abs() > 1e-9 {
        let p = (su * svv - sv * suv) / det;
        let q = (suu * sv - suv * su) / det;
        if p > 0.0 && q > 0.0 {
            return (1.0 / p.sqrt(), 1.0 / q.sqrt());
        }
    }
    (a0.max(1.0), b0.max(1.0))
}

fn extent(pts: &[[f64; 2]]) -> ([f64; 2], [f64; 2]) {
    let mut min = [f64::INFINITY; 2];
    let mut max = [f64::NEG_INFINITY; 2];
    for p in pts {
        for k in 0..2 {
            min[k] = min[k].min(p[k]);
            max[k] = max[k].max(p[k]);
        }
    }
    if !min[0].is_finite() {
        return ([-100.0, -100.0], [100.0, 100.0]);
    }
    (min, max)
}

/// An arrow for a magnet direction at `origin_mm`, `length_mm` long in the view plane; a
/// direction along the view axis draws a ring instead (it points at or away from the viewer).
pub fn direction_marker(
    plot_ui: &mut PlotUi<'_>,
    name: &str,
    projection: Projection,
    origin_mm: [f64; 2],
    direction: &Vector3<f64>,
    length_mm: f64,
    color: Color32,
) {
    let d = projection.project_direction(direction);
    let in_plane = (d[0] * d[0] + d[1] * d[1]).sqrt();
    if in_plane > 0.2 {
        let tip = [
            origin_mm[0] + d[0] * length_mm,
            origin_mm[1] + d[1] * length_mm,
        ];
        plot_ui.arrows(
            Arrows::new(
                name,
                PlotPoints::new(vec![origin_mm]),
                PlotPoints::new(vec![tip]),
            )
            .color(color)
            .tip_length(12.0),
        );
    }
    if in_plane < 0.9 {
        plot_ui.points(
            Points::new(
                format!("{name} (out of plane)"),
                PlotPoints::new(vec![origin_mm]),
            )
            .shape(MarkerShape::Circle)
            .filled(false)
            .radius(10.0)
            .color(color),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ellipse_fit_recovers_the_default_frame() {
        let rig = Rig::default_rig();
        let pts: Vec<[f64; 2]> = rig
            .sensors
            .iter()
            .map(|s| Projection::Top.project(&s.position_m))
            .collect();
        let (a, b) = ellipse_axes_through(&pts, 0.0, 0.0, 1.0, 1.0);
        assert!(
            (a - 220.0).abs() < 0.5 && (b - 170.0).abs() < 0.5,
            "{a} {b}"
        );
    }

    #[test]
    fn world_directions_are_named_by_axis_or_components() {
        assert_eq!(world_direction_name(&Vector3::y(), 1e-6), "+y (up)");
        assert_eq!(world_direction_name(&-Vector3::z(), 1e-6), "−z");
        let tilted = Vector3::new(30f64.to_radians().sin(), 0.0, 30f64.to_radians().cos());
        assert_eq!(world_direction_name(&tilted, 1e-3), "(0.50, 0.00, 0.87)");
        assert_eq!(world_direction_name(&-tilted, 1e-3), "(−0.50, 0.00, −0.87)");
    }

    #[test]
    fn projections_follow_the_world_axes() {
        let p = Vector3::new(0.01, 0.02, 0.03);
        assert_eq!(Projection::Top.project(&p), [10.0, 30.0]);
        assert_eq!(Projection::Side.project(&p), [10.0, 20.0]);
    }
}

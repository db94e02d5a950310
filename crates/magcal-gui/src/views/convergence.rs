//! The convergence plots of one sensor over a fit's history (paper figs. 12–16), shared by the
//! Fit screen (all four: k, position, M, total cost) and the Health screen's sensor detail
//! (k and the position's offset from nominal, smaller).

use egui::{RichText, Ui};
use egui_plot::{Legend, Line, Plot, PlotPoints};
use nalgebra::Vector3;

use crate::geometry::MM_PER_M;
use crate::widgets::{self, colors};
use magcal_core::calibration::{IterationRecord, SensorParams};

/// One sensor's parameters at every record of a fit's history, with the iteration (looked up
/// once, then shared by all the curves drawn from them).
pub fn sensor_iterates(
    history: &[IterationRecord],
    sensor_index: usize,
) -> Vec<(f64, &SensorParams)> {
    history
        .iter()
        .filter_map(|r| r.params_of(sensor_index).map(|p| (r.iteration as f64, p)))
        .collect()
}

/// One plotted curve of `f` over the iterates, decimated to plot resolution.
pub fn curve(iterates: &[(f64, &SensorParams)], f: &dyn Fn(&SensorParams) -> f64) -> Vec<[f64; 2]> {
    let points = iterates.iter().map(|&(x, p)| [x, f(p)]).collect();
    magcal_report::curve::decimate(points, widgets::PLOT_BUCKETS)
}

/// Which plots, how large, and how they are titled.
pub struct ConvergenceStyle<'a> {
    /// Distinguishes the plots' egui ids (`"fit"`, `"health"`…).
    pub id: &'a str,
    /// Another id part (the sensor's, when several details can be open).
    pub id_part: u32,
    pub plot_height: f32,
    /// Draw the position relative to this (nominal) position instead of absolutely.
    pub position_from: Option<Vector3<f64>>,
    /// Also the direction matrix M and the total cost.
    pub full: bool,
    /// Titles in bold (the Fit screen) or plain (a detail panel).
    pub strong_titles: bool,
    pub allow_scroll: bool,
}

/// The unit a position change of at most `largest_m` is plotted in, and its size per metre:
/// mm from a millimetre up, else µm, else nm (tick labels of a few digits then say something).
pub fn position_change_unit(largest_m: f64) -> (&'static str, f64) {
    if largest_m >= 1e-3 {
        ("mm", 1e3)
    } else if largest_m >= 1e-6 || largest_m == 0.0 {
        ("µm", 1e6)
    } else {
        ("nm", 1e9)
    }
}

fn title(ui: &mut Ui, text: &str, strong: bool) {
    if strong {
        ui.label(RichText::new(text).strong());
    } else {
        ui.label(text);
    }
}

/// k and position (and with `full`, M and total cost) against the iteration for the sensor at
/// array index `sensor_index`.
pub fn convergence_plots(
    ui: &mut Ui,
    history: &[IterationRecord],
    sensor_index: usize,
    style: &ConvergenceStyle<'_>,
) {
    let params = sensor_iterates(history, sensor_index);
    let series = |f: &dyn Fn(&SensorParams) -> f64| curve(&params, f);
    let axis_names = ["x", "y", "z"];
    let plot = |name: &str| {
        Plot::new((style.id, name, style.id_part))
            .height(style.plot_height)
            .x_axis_label("iteration")
            // Whole 1-2-5 steps: the default grid labelled 8 iterations with a lone "0".
            .x_grid_spacer(widgets::nice_whole_marks)
            .x_axis_formatter(widgets::step_label)
            .allow_scroll(style.allow_scroll)
    };
    ui.columns(2, |cols| {
        let k_title = if style.full {
            "Sensitivity k (counts/µT)"
        } else {
            "k (counts/µT)"
        };
        title(&mut cols[0], k_title, style.strong_titles);
        plot("k")
            .legend(Legend::default())
            .show(&mut cols[0], |plot_ui| {
                for (a, name) in axis_names.iter().enumerate() {
                    plot_ui.line(
                        Line::new(
                            format!("k{name}"),
                            PlotPoints::new(series(&|p| p.k[a] * 1e-6)),
                        )
                        .color(colors::AXES[a]),
                    );
                }
            });
        // Relative per axis: x sits near 200 mm and y, z near 30–70 mm, so on one absolute
        // axis the changes of a few millimetres would be flat lines.
        let start = params.first().map(|(_, p)| p.position_m);
        let origin = style.position_from.or(start).unwrap_or_else(Vector3::zeros);
        // In a unit the changes read in: a fit that starts near its answer moves a sensor by
        // micrometres, which on a millimetre axis print as a row of "0".
        let largest_m = params
            .iter()
            .flat_map(|(_, p)| (0..3).map(move |a| (p.position_m[a] - origin[a]).abs()))
            .filter(|d| d.is_finite())
            .fold(0.0, f64::max);
        let (unit, per_m) = position_change_unit(largest_m);
        let position_title = match (style.position_from, start) {
            (Some(_), _) => format!("position − nominal ({unit})"),
            (None, Some(start)) => format!(
                "Position change from the start ({unit}; start x {:.1}, y {:.1}, z {:.1} mm)",
                start.x * MM_PER_M,
                start.y * MM_PER_M,
                start.z * MM_PER_M
            ),
            (None, None) => format!("Position change from the start ({unit})"),
        };
        title(&mut cols[1], &position_title, style.strong_titles);
        let position_plot = plot("position")
            .legend(Legend::default())
            .y_axis_label(unit)
            .y_grid_spacer(widgets::nice_marks_y)
            .y_axis_formatter(widgets::step_label)
            .show(&mut cols[1], |plot_ui| {
                for (a, name) in axis_names.iter().enumerate() {
                    plot_ui.line(
                        Line::new(
                            match style.position_from {
                                Some(_) => name.to_string(),
                                None => format!("Δ{name}"),
                            },
                            PlotPoints::new(series(&|p| (p.position_m[a] - origin[a]) * per_m)),
                        )
                        .color(colors::AXES[a]),
                    );
                }
            });
        widgets::name_plot(&position_plot.response, "position change plot");
        if !style.full {
            return;
        }
        title(&mut cols[0], "Direction matrix M", style.strong_titles);
        plot("m")
            .legend(Legend::default())
            .show(&mut cols[0], |plot_ui| {
                for r in 0..3 {
                    for c in 0..3 {
                        let shade = 1.0 - 0.3 * c as f32;
                        plot_ui.line(
                            Line::new(
                                format!("M{}{}", r + 1, c + 1),
                                PlotPoints::new(series(&|p| p.m[(r, c)])),
                            )
                            .color(colors::AXES[r].gamma_multiply(shade)),
                        );
                    }
                }
            });
        title(
            &mut cols[1],
            "Total cost (log₁₀ counts²)",
            style.strong_titles,
        );
        let cost: Vec<[f64; 2]> = history
            .iter()
            .filter(|r| r.total_cost > 0.0)
            .map(|r| [r.iteration as f64, r.total_cost.log10()])
            .collect();
        let cost = magcal_report::curve::decimate(cost, widgets::PLOT_BUCKETS);
        plot("cost").show(&mut cols[1], |plot_ui| {
            plot_ui.line(Line::new("total cost", PlotPoints::new(cost)).color(colors::ACCENT));
        });
    });
}

#[cfg(test)]
mod tests {
    use super::position_change_unit;

    /// Changes of a few micrometres are plotted in µm (in mm their ticks all read "0"), a
    /// few millimetres in mm, less than a micrometre in nm.
    #[test]
    fn a_position_change_is_plotted_in_a_unit_it_reads_in() {
        assert_eq!(position_change_unit(3.2e-3), ("mm", 1e3));
        assert_eq!(position_change_unit(1e-3), ("mm", 1e3));
        assert_eq!(position_change_unit(4e-6), ("µm", 1e6));
        assert_eq!(position_change_unit(0.0), ("µm", 1e6));
        assert_eq!(position_change_unit(2e-8), ("nm", 1e9));
        // 4 µm in µm has ticks of whole units: 4 digits at most.
        let (_, per_m) = position_change_unit(4e-6);
        assert!((4e-6 * per_m - 4.0).abs() < 1e-9);
    }
}

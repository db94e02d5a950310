//! The Cramér–Rao tab of the error maps: the expected 1-σ localization error of one frame over
//! the working volume for the calibrated array at the measured noise, one top view per grid
//! height, coloured by σ3D on a log scale shared by every layer.

use egui::{Color32, RichText, Ui};
use egui_plot::{MarkerShape, PlotPoints, Points};

use crate::command::{Command, Commands};
use crate::geometry::{self, MM_PER_M, Projection};
use crate::results::Stage;
use crate::state::AppState;
use crate::validation::{self, MAP_SPACINGS_M};
use crate::widgets::{self, colors};

#[derive(Debug, Clone, Default)]
pub struct CramerRaoViewState {
    /// The layer shown in the top view; `None` picks the middle one.
    pub layer: Option<usize>,
}

/// How σ figures are printed, in mm (tests compare against it).
pub fn sigma_mm(sigma_m: f64) -> String {
    format!("{:.4}", sigma_m * MM_PER_M)
}

/// The colour of `value` on a log scale from `low` (green) to `high` (red).
pub fn log_scale_color(value: f64, low: f64, high: f64) -> Color32 {
    let t = if high > low && low > 0.0 && value > 0.0 {
        (value / low).ln() / (high / low).ln()
    } else {
        0.0
    };
    widgets::error_color(t.clamp(0.0, 1.0), 1.0)
}

pub fn show(ui: &mut Ui, state: &AppState, view: &mut CramerRaoViewState, commands: &mut Commands) {
    widgets::section_heading(ui, "Cramér–Rao bound of the calibrated array");
    ui.label(
        RichText::new(
            "The smallest 1-σ error any unbiased localization of one frame can reach at each node \
             of the working volume, for the calibrated parameters at the captures' noise (RMS over \
             the magnet pointing along x, y and z). Averaging n frames divides it by √n.",
        )
        .color(colors::MUTED),
    );
    ui.add_space(4.0);
    let outcome = state
        .results()
        .and_then(|r| r.cramer_rao.as_ref())
        .map(|c| &c.value);
    let task = state.tasks().and_then(|t| t.cramer_rao.as_ref());
    let current_spacing = outcome.map(|c| c.map.spacing_m);
    ui.horizontal(|ui| {
        let can = state.has_fit() && task.is_none();
        ui.label("Grid spacing");
        for spacing_m in MAP_SPACINGS_M {
            let selected = current_spacing.is_some_and(|s| (s - spacing_m).abs() < 1e-9);
            if ui
                .add_enabled(
                    can,
                    egui::Button::selectable(selected, format!("{:.0} mm", spacing_m * MM_PER_M)),
                )
                .on_hover_text("Recompute the map on a lattice with this spacing")
                .clicked()
            {
                commands.push(Command::ComputeCramerRao { spacing_m });
            }
        }
        if task.is_some() {
            crate::repaint::busy_indicator(ui);
            ui.label("computing…");
        }
    });
    widgets::stale_note(ui, state.results(), Stage::CramerRao);
    let Some(out) = outcome else {
        ui.add_space(12.0);
        ui.label(if state.has_fit() {
            "No map yet: choose a grid spacing to compute it."
        } else {
            "No calibration yet: fit the session first (the map is computed after each fit)."
        });
        return;
    };
    let map = &out.map;
    let ((median_m, max_m), (median_dir_rad, max_dir_rad)) = map.median_and_max();
    // Wrapped: four figures in large type are wider than a 1024-point window.
    ui.horizontal_wrapped(|ui| {
        for text in [
            format!("median σ3D {} mm", sigma_mm(median_m)),
            format!("max σ3D {} mm", sigma_mm(max_m)),
            format!("median σdir {:.4}°", median_dir_rad.to_degrees()),
            format!("max σdir {:.4}°", max_dir_rad.to_degrees()),
        ] {
            ui.label(RichText::new(text).size(16.0).strong());
            ui.add_space(12.0);
        }
    });
    ui.label(
        RichText::new(format!(
            "{}: noise {:.2} counts per channel, {}; {} nodes at {:.0} mm spacing, {:.0} mm clear of \
             the frame and sensors; computed in {:.0} ms",
            out.model_label,
            map.noise_counts,
            out.noise.describe(),
            map.points.len(),
            map.spacing_m * MM_PER_M,
            magcal_report::map_noise::MAP_CLEARANCE_M * MM_PER_M,
            out.seconds * 1e3
        ))
        .color(colors::MUTED),
    );
    let layers = validation::map_layers(map);
    if layers.is_empty() {
        ui.label("The working volume has no node at this spacing.");
        return;
    }
    let selected = view.layer.unwrap_or(layers.len() / 2).min(layers.len() - 1);
    let low = map
        .points
        .iter()
        .map(|p| p.sigma_position_3d_m)
        .fold(f64::INFINITY, f64::min);
    let high = max_m;
    let height = (ui.available_height() - 70.0).max(240.0);
    ui.columns(2, |cols| {
        cols[0].label(RichText::new("Per height (click a row to show it)").strong());
        egui::Grid::new("cramer-rao-layers")
            .num_columns(5)
            .striped(true)
            .spacing([14.0, 4.0])
            .show(&mut cols[0], |ui| {
                for h in [
                    "height",
                    "nodes",
                    "σ3D median mm",
                    "σ3D max mm",
                    "σdir median °",
                ] {
                    ui.label(RichText::new(h).strong());
                }
                ui.end_row();
                for (i, layer) in layers.iter().enumerate() {
                    if ui
                        .selectable_label(
                            i == selected,
                            RichText::new(format!("y = {:.0} mm", layer.height_m * MM_PER_M))
                                .monospace(),
                        )
                        .on_hover_text("Show this layer in the top view")
                        .clicked()
                    {
                        view.layer = Some(i);
                    }
                    for text in [
                        layer.points.len().to_string(),
                        sigma_mm(layer.median_sigma_3d_m),
                        sigma_mm(layer.max_sigma_3d_m),
                        format!("{:.4}", layer.median_sigma_direction_rad.to_degrees()),
                    ] {
                        ui.label(RichText::new(text).monospace());
                    }
                    ui.end_row();
                }
            });

        let layer = &layers[selected];
        let Some(active) = &state.session else {
            return;
        };
        cols[1].label(
            RichText::new(format!(
                "Top view at y = {:.0} mm — colour: σ3D (log scale, same for every height)",
                layer.height_m * MM_PER_M
            ))
            .strong(),
        );
        color_scale(&mut cols[1], low, high);
        geometry::rig_view(
            &mut cols[1],
            "cramer-rao-top",
            &active.session.rig,
            Projection::Top,
            height,
            |plot| {
                for &i in &layer.points {
                    let p = &map.points[i];
                    plot.points(
                        Points::new(
                            format!("σ3D {} mm", sigma_mm(p.sigma_position_3d_m)),
                            PlotPoints::new(vec![Projection::Top.project(&p.position_m)]),
                        )
                        .radius(7.0)
                        .shape(MarkerShape::Square)
                        .color(log_scale_color(
                            p.sigma_position_3d_m,
                            low,
                            high,
                        )),
                    );
                }
            },
        );
    });
}

/// A horizontal colour bar from `low` to `high` (m) with its end and middle values in mm.
fn color_scale(ui: &mut Ui, low: f64, high: f64) {
    let width = 320.0;
    let (rect, _) = ui.allocate_exact_size(egui::vec2(width, 14.0), egui::Sense::hover());
    let steps = 48;
    for k in 0..steps {
        let t0 = k as f32 / steps as f32;
        let t1 = (k + 1) as f32 / steps as f32;
        let r = egui::Rect::from_min_max(
            egui::pos2(rect.left() + t0 * width, rect.top()),
            egui::pos2(rect.left() + t1 * width + 0.5, rect.bottom()),
        );
        let value = low * (high / low.max(1e-12)).powf(f64::from(t0));
        ui.painter()
            .rect_filled(r, 0.0, log_scale_color(value, low, high));
    }
    let middle = (low * high).max(0.0).sqrt();
    ui.allocate_ui_with_layout(
        egui::vec2(width, 16.0),
        egui::Layout::left_to_right(egui::Align::Center),
        |ui| {
            ui.set_width(width);
            ui.label(RichText::new(format!("{} mm", sigma_mm(low))).small());
            ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
                ui.label(RichText::new(format!("{} mm", sigma_mm(high))).small());
                ui.centered_and_justified(|ui| {
                    ui.label(RichText::new(format!("{} mm", sigma_mm(middle))).small());
                });
            });
        },
    );
}

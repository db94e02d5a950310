//! Track: live localization of every frame with the calibrated model — position (top and side
//! views with its uncertainty), direction, fix rate and residual.

use egui::{RichText, Ui};
use egui_plot::{Line, MarkerShape, PlotPoints, Points, Polygon};

use crate::gui::command::{Command, Commands};
use crate::gui::dialog::{DialogPurpose, DialogRequest};
use crate::gui::geometry::{self, MM_PER_M, Projection};
use crate::gui::state::{AppState, SourceChoice};
use crate::gui::widgets::{self, colors};

pub fn show(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    // The session's fit, when it predates the latest captures (a bundle's tracker is its own).
    widgets::stale_note(ui, state.results(), crate::gui::results::Stage::Fit);
    ui.horizontal(|ui| {
        let tracking = state.tracker.is_some();
        if !tracking {
            if ui
                .add_enabled(
                    state.has_fit(),
                    egui::Button::new("Track with this calibration"),
                )
                .on_hover_text("Localize every frame with the session's latest fit")
                .on_disabled_hover_text("Fit the session first, or load a bundle")
                .clicked()
            {
                commands.push(Command::TrackWithCalibration);
            }
            if ui
                .button("Load bundle…")
                .on_hover_text("Track with a saved calibration bundle")
                .clicked()
            {
                commands.push(Command::OpenDialog(DialogRequest {
                    purpose: DialogPurpose::OpenBundle,
                    directory: state
                        .session
                        .as_ref()
                        .map(|a| a.session.dir().to_path_buf()),
                    file_name: None,
                }));
            }
        } else if ui
            .button("Stop tracking")
            .on_hover_text("Stop the tracker thread")
            .clicked()
        {
            commands.push(Command::StopTracking);
        }
        if state.source.is_none()
            && ui
                .button("Connect")
                .on_hover_text("Open the source chosen on the Start screen")
                .clicked()
        {
            commands.push(Command::Connect(state.persisted.new_session.source.clone()));
        }
        if let (Some(acq), Some(active)) = (&state.source, &state.session)
            && matches!(acq.choice, SourceChoice::Simulator { .. })
            && ui
                .button("Move the virtual magnet")
                .on_hover_text(
                    "Simulator: put the magnet at the next protocol pose (with placement error)",
                )
                .clicked()
        {
            let next = next_pose_step(active, active.current_step);
            commands.push(Command::GotoStep(next));
        }
    });
    let Some(tracker) = &state.tracker else {
        ui.add_space(20.0);
        ui.label("Not tracking. Start with this session's calibration or load a bundle; frames come from the connected source.");
        return;
    };
    ui.label(RichText::new(format!("Model: {}", tracker.label)).color(colors::MUTED));

    let fix = tracker.latest.as_ref();
    ui.horizontal_wrapped(|ui| match fix {
        Some(f) => {
            let p = f.pose.position_m * MM_PER_M;
            let s = f.sigma_position_m * MM_PER_M;
            let d = f.pose.direction;
            widgets::status_chip(
                ui,
                if f.converged {
                    colors::OK
                } else {
                    colors::WARN
                },
                if f.converged {
                    "converged"
                } else {
                    "not converged"
                },
            );
            ui.label(
                RichText::new(format!(
                    "position ({:+.1}, {:+.1}, {:+.1}) mm  ± ({:.2}, {:.2}, {:.2})",
                    p.x, p.y, p.z, s.x, s.y, s.z
                ))
                .monospace()
                .size(16.0),
            );
            ui.label(
                RichText::new(format!(
                    "direction ({:+.3}, {:+.3}, {:+.3}) ± {:.2}°",
                    d.x,
                    d.y,
                    d.z,
                    f.sigma_direction_rad.to_degrees()
                ))
                .monospace()
                .size(16.0),
            );
        }
        None => {
            ui.label("Waiting for the first fix…");
        }
    });
    ui.horizontal_wrapped(|ui| {
        ui.label(format!("{:.0} fixes/s", tracker.fix_rate_hz()));
        ui.separator();
        ui.label(format!("{} fixes, {} frames skipped while busy", tracker.fixes, tracker.skipped_frames));
        ui.separator();
        ui.label(format!("{:.1} ms per fix", tracker.last_compute_s * 1e3));
        if let Some(f) = fix {
            ui.separator();
            ui.label(format!(
                "residual {:.2} counts rms ({:.1} % of the signal), {} channels",
                f.residual_rms_counts,
                100.0 * f.relative_residual(),
                f.channels_used
            ))
            .on_hover_text("Model − measured over the used channels; far above the noise means the model does not explain the frame");
        }
    });
    if let Some(e) = &tracker.last_error {
        ui.label(RichText::new(format!("▲ {e}")).color(colors::WARN));
    }
    if !tracker.clipped_channels.is_empty() {
        ui.label(
            RichText::new(format!(
                "▲ clipped, left out of the fix: {} (the magnet is too close to a sensor)",
                crate::captures::channel_list(&tracker.clipped_channels, 8)
            ))
            .color(colors::WARN),
        );
    }

    let Some(rig) = state
        .session
        .as_ref()
        .map(|a| a.session.rig.clone())
        .or_else(|| Some(crate::rig::Rig::default_rig()))
    else {
        return;
    };
    let nominal = state.session.as_ref().and_then(|a| {
        a.session
            .protocol
            .steps
            .get(a.current_step)
            .and_then(|s| s.pose)
    });
    let height = (ui.available_height() - 30.0).max(240.0);
    ui.columns(2, |cols| {
        for (col, projection, title) in [
            (0usize, Projection::Top, "Top view"),
            (1usize, Projection::Side, "Side view"),
        ] {
            cols[col].label(RichText::new(title).strong());
            let id = format!("track-{col}");
            geometry::rig_view(&mut cols[col], &id, &rig, projection, height, |plot| {
                let trail: Vec<[f64; 2]> = tracker
                    .trail
                    .iter()
                    .map(|p| projection.project(&p.position_m))
                    .collect();
                plot.line(
                    Line::new("trail", PlotPoints::new(trail))
                        .color(colors::MUTED)
                        .width(1.0),
                );
                if let Some(n) = &nominal {
                    plot.points(
                        Points::new(
                            "placed (nominal)",
                            PlotPoints::new(vec![projection.project(&n.position_m)]),
                        )
                        .shape(MarkerShape::Cross)
                        .radius(8.0)
                        .color(colors::MUTED),
                    );
                }
                if let Some(f) = fix {
                    let at = projection.project(&f.pose.position_m);
                    let s = f.sigma_position_m * MM_PER_M;
                    let (sa, sb) = match projection {
                        Projection::Top => (s.x, s.z),
                        Projection::Side => (s.x, s.y),
                    };
                    // 2-σ ellipse, at least 1 mm so it stays visible.
                    let (ra, rb) = ((2.0 * sa).max(1.0), (2.0 * sb).max(1.0));
                    let ellipse: Vec<[f64; 2]> = (0..48)
                        .map(|i| {
                            let t = i as f64 / 48.0 * std::f64::consts::TAU;
                            [at[0] + ra * t.cos(), at[1] + rb * t.sin()]
                        })
                        .collect();
                    plot.polygon(
                        Polygon::new("2σ", PlotPoints::new(ellipse))
                            .fill_color(colors::ACCENT.gamma_multiply(0.25))
                            .stroke(egui::Stroke::new(1.0, colors::ACCENT)),
                    );
                    plot.points(
                        Points::new("magnet", PlotPoints::new(vec![at]))
                            .radius(6.0)
                            .color(colors::ACCENT),
                    );
                    geometry::direction_marker(
                        plot,
                        "direction",
                        projection,
                        at,
                        &f.pose.direction,
                        40.0,
                        colors::ACCENT,
                    );
                }
            });
        }
    });
}

/// The next pose step after `i` (wrapping), for moving the virtual magnet around.
fn next_pose_step(active: &crate::gui::state::ActiveSession, i: usize) -> usize {
    let steps = &active.session.protocol.steps;
    let n = steps.len().max(1);
    (1..=n)
        .map(|k| (i + k) % n)
        .find(|&j| steps.get(j).is_some_and(|s| s.pose.is_some()))
        .unwrap_or(i)
}

//! Track: live localization of every frame with the calibrated model — position (top and side
//! views with its uncertainty), direction, fix rate and residual; "no magnet" when the signal
//! is at the noise level; only converged fixes drawn, on axes that stay on the array; the
//! fixes published as UDP datagrams on request.

use egui::{RichText, Ui};
use egui_plot::{Line, MarkerShape, PlotPoints, Points, Polygon};

use crate::command::{Command, Commands};
use crate::geometry::{self, MM_PER_M, Projection};
use crate::settings::SourceChoice;
use crate::state::AppState;
use crate::tracker::Tracker;
use crate::ui_command::UiCommand;
use crate::views::ScreenContext;
use crate::widgets::{self, colors};
use magcal_core::localization::Fix;
use magcal_core::tracking::{FixState, LiveFix, NO_MAGNET_REDUCED_CHI2};

/// The Publish address the operator typed (kept in egui's memory, not persisted).
fn publish_address_id() -> egui::Id {
    egui::Id::unique("track-publish-address")
}

/// Default address a fix stream is published to.
const DEFAULT_PUBLISH_ADDRESS: &str = "127.0.0.1:9870";

pub fn show(ui: &mut Ui, cx: &mut ScreenContext<'_>) {
    let (state, commands) = (cx.state, &mut *cx.commands);
    // The session's fit, when it predates the latest captures (a bundle's tracker is its own).
    widgets::stale_note(ui, state.results(), crate::results::Stage::Fit);
    if let Some(active) = &state.session {
        widgets::active_fit_line(ui, active);
    }
    controls_row(ui, state, commands);
    let Some(tracker) = &state.tracker else {
        ui.add_space(20.0);
        ui.label("Not tracking. Start with this session's calibration or load a bundle; frames come from the connected source.");
        return;
    };
    ui.label(RichText::new(format!("Model: {}", tracker.label)).color(colors::MUTED));
    publish_row(ui, tracker, commands);
    rezero_row(ui, tracker, commands);

    let live = tracker.latest_live.as_ref();
    // Only a converged fix is drawn and given as a position.
    let fix = live.and_then(|l| l.fix.as_ref().filter(|_| l.converged()));
    fix_line(ui, live, fix);
    rates_line(ui, state, tracker, live);
    warnings(ui, tracker);
    fix_views(ui, state, tracker, fix);
}

/// Track with the session's fit or a bundle, or stop; connect; move the simulator's magnet.
fn controls_row(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    ui.horizontal(|ui| {
        let tracking = state.tracker.is_some();
        if !tracking {
            UiCommand::TrackWithCalibration.button(ui, state, commands);
            UiCommand::LoadBundle.button(ui, state, commands);
        } else {
            UiCommand::StopTracking.button(ui, state, commands);
        }
        if state.source.is_none() {
            UiCommand::Connect.button(ui, state, commands);
        }
        if let (Some(acq), Some(active)) = (&state.source, &state.session)
            && matches!(acq.choice, SourceChoice::Simulator { .. })
        {
            let steps = &active.session.protocol.steps;
            let next = next_pose_step(active, active.current_step);
            let to = steps.get(next).map_or(String::new(), |s| s.label.clone());
            if ui
                .button("Move the virtual magnet")
                .on_hover_text(format!(
                    "Simulator: steps the magnet through the protocol's poses, one per click \
                     (with placement error); next: step {} of {}, {to}",
                    next + 1,
                    steps.len()
                ))
                .clicked()
            {
                commands.push(Command::GotoStep(next));
            }
            ui.label(
                RichText::new(format!(
                    "steps through the protocol poses (next: step {} of {})",
                    next + 1,
                    steps.len()
                ))
                .color(colors::MUTED),
            );
        }
    });
}

/// What the latest frame gave: the converged fix's position and direction, or why there is
/// none.
fn fix_line(ui: &mut Ui, live: Option<&LiveFix>, fix: Option<&Fix>) {
    ui.horizontal_wrapped(|ui| match live {
        Some(l) if l.state == FixState::NoMagnet => {
            widgets::status_chip(ui, colors::MUTED, "no magnet");
            // The core's rule (tracking.rs): at the noise level, or above it but far below
            // anything the magnet gives in the working volume (offsets that drifted).
            let text = if l.reduced_chi2 < NO_MAGNET_REDUCED_CHI2 {
                format!(
                    "the signal is at the noise level (χ²/n = {:.1}; no magnet in the working \
                     volume below {:.0}): place the magnet in the array",
                    l.reduced_chi2, l.no_magnet_threshold
                )
            } else {
                format!(
                    "the signal is above the noise but far below any magnet in the working \
                     volume (χ²/n = {:.1}; no magnet below {:.0}): the offsets have drifted \
                     since calibration. Re-zero, or Follow when no magnet",
                    l.reduced_chi2, l.no_magnet_threshold
                )
            };
            ui.label(RichText::new(text).size(16.0));
        }
        Some(l) if l.state == FixState::Baseline => {
            widgets::status_chip(ui, colors::MUTED, "re-zeroing");
            ui.label(
                RichText::new("taking a baseline: keep the magnet away from the array").size(16.0),
            );
        }
        Some(l) if l.state == FixState::NotConverged => {
            widgets::status_chip(ui, colors::WARN, "not converged");
            ui.label(
                RichText::new(
                    "the model does not explain this frame; the fix is not drawn \
                     (magnet outside the working volume, moving fast, or another array?)",
                )
                .size(16.0),
            );
        }
        Some(_) => {
            if let Some(f) = fix {
                widgets::status_chip(ui, colors::OK, "converged");
                let p = f.pose.position_m * MM_PER_M;
                let s = f.sigma_position_m * MM_PER_M;
                let d = f.pose.direction;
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
        }
        None => {
            ui.label("Waiting for the first frame…");
        }
    });
}

/// How fast the tracker keeps up, and the latest fix's residual in the rig's unit.
fn rates_line(ui: &mut Ui, state: &AppState, tracker: &Tracker, live: Option<&LiveFix>) {
    ui.horizontal_wrapped(|ui| {
        ui.label(format!(
            "{:.0} fixes/s of {:.0} frames/s",
            tracker.fix_rate_hz(),
            tracker.frame_rate_hz()
        ));
        ui.separator();
        ui.label(format!(
            "{} frames located ({} no magnet, {} not converged), {} skipped",
            tracker.fixes, tracker.no_magnet, tracker.not_converged, tracker.skipped_frames
        ));
        ui.separator();
        ui.label(format!(
            "{:.2} ms per fix (slowest {:.2} ms)",
            tracker.last_compute_s * 1e3,
            tracker.slowest_compute_s * 1e3
        ));
        if let Some(f) = live.and_then(|l| l.fix.as_ref()) {
            ui.separator();
            // In the rig's unit: µT for a link that sends µT (SPEC §11.1).
            let unit = state.session.as_ref().map_or(
                magcal_core::display_unit::DisplayUnit::Counts,
                |a| magcal_core::display_unit::DisplayUnit::of_rig(&a.session.rig),
            );
            ui.label(format!(
                "residual {} rms ({:.1} % of the signal), {} channels",
                unit.format(f.residual_rms_counts, 2),
                100.0 * f.relative_residual(),
                f.channels_used
            ))
            .on_hover_text("Model − measured over the used channels, weighted by each channel's noise; far above the noise means the model does not explain the frame");
        }
    });
}

/// The tracker falling behind, its last error, the channels left out as clipped.
fn warnings(ui: &mut Ui, tracker: &Tracker) {
    if let Some(why) = tracker.falling_behind() {
        ui.label(RichText::new(format!("▲ {why}")).color(colors::WARN));
    }
    if let Some(e) = &tracker.last_error {
        ui.label(RichText::new(format!("▲ {e}")).color(colors::WARN));
    }
    if !tracker.clipped_channels.is_empty() {
        ui.label(
            RichText::new(format!(
                "▲ clipped, left out of the fix: {} (the magnet is too close to a sensor)",
                magcal_core::captures::channel_list(&tracker.clipped_channels, 8)
            ))
            .color(colors::WARN),
        );
    }
}

/// The rig's views with the trail, the placed pose and the fix with its 2-σ ellipse.
fn fix_views(ui: &mut Ui, state: &AppState, tracker: &Tracker, fix: Option<&Fix>) {
    let rig = state
        .session
        .as_ref()
        .map_or_else(|| magcal_core::rig::Rig::built_in(), |a| &a.session.rig);
    let nominal = state.session.as_ref().and_then(|a| {
        a.session
            .protocol
            .steps
            .get(a.current_step)
            .and_then(|s| s.pose)
    });
    // Only positions in the working volume (widened a little) are drawn, so the axes stay on
    // the array however wrong a frame is.
    let volume = tracker.working_volume;
    let shown = |p: &nalgebra::Vector3<f64>| volume.distance_outside_m(p) <= DRAW_MARGIN_M;
    let height = (ui.available_height() - 30.0).max(240.0);
    // The views that show this layout: a ring from above and the side, a plane face-on.
    let views = geometry::views_for(rig);
    ui.columns(2, |cols| {
        for (col, &projection) in views.iter().take(2).enumerate() {
            cols[col].label(RichText::new(projection.title()).strong());
            let id = format!("track-{col}");
            geometry::rig_view(&mut cols[col], &id, rig, projection, height, |plot| {
                let trail: Vec<[f64; 2]> = tracker
                    .trail
                    .iter()
                    .filter(|p| shown(&p.position_m))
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
                if let Some(f) = fix.filter(|f| shown(&f.pose.position_m)) {
                    let at = projection.project(&f.pose.position_m);
                    let s = f.sigma_position_m * MM_PER_M;
                    let (sa, sb) = match projection {
                        Projection::Top => (s.x, s.z),
                        Projection::Side => (s.x, s.y),
                        Projection::End => (s.z, s.y),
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
                        geometry::marker_length_mm(rig),
                        colors::ACCENT,
                    );
                }
            });
        }
    });
}

/// How far outside the working volume a position is still drawn.
const DRAW_MARGIN_M: f64 = 0.02;

/// "Publish" toggle and its address: every fix as a JSON-line UDP datagram (what `magcal
/// track --udp` sends).
/// The Re-zero seconds the operator set (kept in egui's memory, not persisted).
fn baseline_seconds_id() -> egui::Id {
    egui::Id::unique("track-baseline-seconds")
}

/// Default length of a Re-zero baseline: 100 frames at the firmware's rate.
const DEFAULT_BASELINE_S: f64 = 1.0;

/// Re-zero (SPEC §12.3): a baseline now (with its progress), and whether the tracker follows
/// the background during no-magnet stretches and with every fix.
fn rezero_row(ui: &mut Ui, tracker: &crate::tracker::Tracker, commands: &mut Commands) {
    ui.horizontal_wrapped(|ui| {
        let id = baseline_seconds_id();
        let mut seconds = ui
            .data(|d| d.get_temp::<f64>(id))
            .unwrap_or(DEFAULT_BASELINE_S);
        match tracker.baseline_progress {
            Some(p) => {
                ui.add(
                    egui::ProgressBar::new(p as f32)
                        .desired_width(160.0)
                        .text(format!("baseline {:.0} %", 100.0 * p)),
                );
            }
            None => {
                if ui
                    .button("Re-zero")
                    .on_hover_text(
                        "Take the next seconds of frames, with the magnet away from the array, as the offsets: for a background or offsets that changed since calibration (the array moved or turned, another room, warm-up)",
                    )
                    .clicked()
                {
                    commands.push(Command::TrackBaseline(seconds));
                }
                let drag = ui.add(
                    egui::DragValue::new(&mut seconds)
                        .range(0.1..=60.0)
                        .speed(0.1)
                        .suffix(" s"),
                );
                if drag.changed() {
                    ui.data_mut(|d| d.insert_temp(id, seconds));
                }
            }
        }
        let mut options = tracker.rezero;
        let follow = ui
            .checkbox(&mut options.follow_no_magnet, "Follow when no magnet")
            .on_hover_text(format!(
                "The frames without a magnet keep updating the offsets (a slow average, {:.0} s time constant; the last {:.1} s before a magnet is seen are dropped)",
                options.time_constant_s, options.guard_s
            ))
            .changed();
        let background = ui
            .checkbox(&mut options.estimate_background, "Estimate background")
            .on_hover_text(
                "Fit a uniform background field with every fix (3 more unknowns): for an array that turns in the Earth's field while the magnet is in it",
            )
            .changed();
        if follow || background {
            commands.push(Command::TrackReZero(options));
        }
        if let Some(b) = &tracker.last_baseline {
            ui.label(
                RichText::new(format!(
                    "last baseline: {} frames, offsets moved {:.1} counts rms",
                    b.frames, b.offset_change_rms_counts
                ))
                .color(colors::MUTED),
            );
        }
        if let Some(f) = tracker.latest.as_ref().and_then(|f| f.background_t) {
            let b = f * 1e6;
            ui.label(
                RichText::new(format!(
                    "background ({:+.1}, {:+.1}, {:+.1}) µT",
                    b.x, b.y, b.z
                ))
                .monospace(),
            );
        }
        if let Some(e) = &tracker.rezero_error {
            ui.label(RichText::new(format!("▲ {e}")).color(colors::WARN));
        }
    });
}

fn publish_row(ui: &mut Ui, tracker: &crate::tracker::Tracker, commands: &mut Commands) {
    ui.horizontal(|ui| {
        let id = publish_address_id();
        let mut address = ui.data(|d| d.get_temp::<String>(id)).unwrap_or_default();
        let mut on = tracker.publishing.is_some();
        if ui
            .checkbox(&mut on, "Publish")
            .on_hover_text(
                "Send every fix as one UDP datagram (a JSON line, as `magcal track --udp`) to \
                 the address",
            )
            .changed()
        {
            let to = if address.trim().is_empty() {
                DEFAULT_PUBLISH_ADDRESS.to_string()
            } else {
                address.clone()
            };
            commands.push(Command::PublishFixes(on.then_some(to)));
        }
        let label = ui.label("to");
        let edit = ui
            .add_enabled(
                !on,
                egui::TextEdit::singleline(&mut address)
                    .desired_width(160.0)
                    .hint_text(DEFAULT_PUBLISH_ADDRESS),
            )
            .labelled_by(label.id);
        if edit.changed() {
            ui.data_mut(|d| d.insert_temp(id, address.clone()));
        }
        edit.on_hover_text("IP address and UDP port to send the fixes to");
        if let Some(to) = tracker.publishing {
            ui.label(format!("{} fixes sent to {to}", tracker.published));
        }
        if let Some(e) = &tracker.publish_error {
            ui.label(RichText::new(format!("▲ {e}")).color(colors::WARN));
        }
    });
}

/// The next pose step after `i` (wrapping), for moving the virtual magnet around.
fn next_pose_step(active: &crate::state::ActiveSession, i: usize) -> usize {
    let steps = &active.session.protocol.steps;
    let n = steps.len().max(1);
    (1..=n)
        .map(|k| (i + k) % n)
        .find(|&j| steps.get(j).is_some_and(|s| s.pose.is_some()))
        .unwrap_or(i)
}

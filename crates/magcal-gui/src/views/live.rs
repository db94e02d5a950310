//! Live view: all channels as bars (µT, baseline-subtracted), a strip chart of chosen sensors,
//! the link's rate, state and counters, and warnings for saturation and stalls.

use std::collections::BTreeSet;
use std::time::Instant;

use egui::{RichText, Ui};
use egui_plot::{Bar, BarChart, Legend, Line, Plot, PlotPoint, PlotPoints, Text, VLine};

use crate::acquire::Acquisition;
use crate::command::{Command, Commands};
use crate::state::AppState;
use crate::ui_command::UiCommand;
use crate::views::ScreenContext;
use crate::widgets::{self, colors};
use magcal_core::acquisition::source::LinkState;

/// The live view's own widget state.
#[derive(Debug, Clone)]
pub struct LiveViewState {
    /// Sensor indices (0-based) drawn in the strip chart.
    pub chosen: BTreeSet<usize>,
}

impl Default for LiveViewState {
    fn default() -> Self {
        Self {
            chosen: BTreeSet::from([0]),
        }
    }
}

const AXIS_NAMES: [&str; 3] = ["x", "y", "z"];

pub fn show(ui: &mut Ui, cx: &mut ScreenContext<'_>) {
    let (state, view, commands) = (cx.state, &mut cx.views.live, &mut *cx.commands);
    let now = Instant::now();
    connection_row(ui, state, commands);
    let Some(acq) = &state.source else {
        ui.add_space(20.0);
        ui.label("No frame source is connected. Choose one above or on the Start screen.");
        return;
    };
    ui.add_space(4.0);
    status_row(ui, acq, now);
    // The capture check of the session's current step (SPEC §5.1), as on the Protocol screen.
    if let Some(active) = &state.session {
        crate::views::capture_check::show(ui, active, state, active.current_step, commands);
    }
    let banner = state.messages.banner.as_ref().map(|b| b.message.as_str());
    warnings(ui, acq, banner, now);
    ui.add_space(4.0);
    let baseline_text = if acq.baseline_counts.is_some() {
        "baseline: the session's captured baseline"
    } else {
        "baseline: nominal zero-field counts (capture the baseline step for a true zero)"
    };
    ui.label(RichText::new(baseline_text).color(colors::MUTED));
    if state.session.is_some() {
        let mut keep = state.persisted.settings.keep_all_raw_frames;
        if ui
            .checkbox(&mut keep, "Log every raw frame")
            .on_hover_text(
                "The session's raw/ log keeps the bytes of each capture and the few seconds \
                 before it; on, it keeps every byte while connected (about 20 KB/s)",
            )
            .changed()
        {
            commands.push(Command::SetKeepAllRawFrames(keep));
        }
    }

    let sensor_count = acq.sensor_count();
    let full = ui.available_height();
    widgets::section_heading(ui, "All channels (µT, sensor axes)");
    channel_bars(ui, acq, sensor_count, (full * 0.42).max(180.0));
    ui.horizontal(|ui| {
        widgets::section_heading(ui, "Strip chart");
        ui.label("Sensors:");
        // Sensors by their rig id (index + 1 when no session's rig is known).
        let id_of = |i: usize| {
            state
                .session
                .as_ref()
                .and_then(|a| a.session.rig.sensors.get(i))
                .map_or(i as u32 + 1, |s| s.id)
        };
        let mut label = view
            .chosen
            .iter()
            .map(|&i| id_of(i).to_string())
            .collect::<Vec<_>>()
            .join(", ");
        if label.is_empty() {
            label = "none".into();
        }
        egui::ComboBox::from_id_salt("strip-sensors")
            .selected_text(label)
            .show_ui(ui, |ui| {
                for i in 0..sensor_count {
                    let mut on = view.chosen.contains(&i);
                    if ui
                        .checkbox(&mut on, format!("Sensor {}", id_of(i)))
                        .changed()
                    {
                        if on {
                            view.chosen.insert(i);
                        } else {
                            view.chosen.remove(&i);
                        }
                    }
                }
            })
            .response
            .on_hover_text("Choose which sensors the strip chart draws");
        if ui
            .small_button("◀")
            .on_hover_text("Previous sensor")
            .clicked()
        {
            let first = view.chosen.iter().next().copied().unwrap_or(0);
            view.chosen = BTreeSet::from([(first + sensor_count.max(1) - 1) % sensor_count.max(1)]);
        }
        if ui.small_button("▶").on_hover_text("Next sensor").clicked() {
            let first = view.chosen.iter().next().copied().unwrap_or(0);
            view.chosen = BTreeSet::from([(first + 1) % sensor_count.max(1)]);
        }
    });
    let baseline_name = state.session.as_ref().and_then(latest_baseline_label);
    strip_chart(ui, acq, &view.chosen, baseline_name.as_deref());
}

/// The label of the session's latest captured baseline step (the one the live view subtracts
/// once it lands), e.g. "Baseline before height 2 (drift)".
pub fn latest_baseline_label(active: &crate::state::ActiveSession) -> Option<String> {
    let steps = &active.session.protocol.steps;
    active
        .step_states
        .iter()
        .enumerate()
        .filter_map(|(i, state)| match state {
            magcal_core::session::StepState::Captured { row }
                if steps
                    .get(i)
                    .is_some_and(|s| s.kind == magcal_core::protocol::StepKind::Baseline) =>
            {
                Some((*row, i))
            }
            _ => None,
        })
        .max()
        .and_then(|(_, i)| steps.get(i))
        .map(|s| s.label.clone())
}

/// What the strip chart says where a new baseline began to be subtracted `ago_s` seconds
/// ago: the lines step there by the change of each channel's offset, not of the field.
pub fn baseline_step_note(name: Option<&str>, ago_s: f64) -> String {
    format!(
        "▲ {ago_s:.1} s ago the baseline {} was applied: from there each line is shown against \
         it, so it steps by the change of that channel's offset (not of the field).",
        name.map_or_else(|| "just captured".to_string(), |n| format!("\"{n}\""))
    )
}

fn connection_row(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    ui.horizontal(|ui| {
        let choice = &state.persisted.new_session.source;
        match &state.source {
            Some(acq) => {
                ui.label(RichText::new(acq.choice.describe()).strong());
                UiCommand::Disconnect.button(ui, state, commands);
                UiCommand::Reconnect.button(ui, state, commands);
            }
            None => {
                ui.label(format!("Source: {}", choice.describe()));
                UiCommand::Connect.button(ui, state, commands);
                if ui
                    .button("Change…")
                    .on_hover_text("Choose the source on the Start screen")
                    .clicked()
                {
                    commands.push(Command::Navigate(crate::settings::View::Start));
                }
            }
        }
    });
}

pub fn link_color(state: &LinkState) -> egui::Color32 {
    match state {
        LinkState::Streaming => colors::OK,
        LinkState::Connecting | LinkState::Finished => colors::ACCENT,
        LinkState::Stalled => colors::WARN,
        LinkState::Disconnected | LinkState::Error(_) => colors::FAIL,
    }
}

pub fn link_text(state: &LinkState) -> String {
    match state {
        LinkState::Streaming => "streaming".into(),
        LinkState::Connecting => "connecting".into(),
        LinkState::Stalled => "stalled".into(),
        LinkState::Disconnected => "disconnected".into(),
        // The message itself is said once, in the banner (or Live's warning when dismissed).
        LinkState::Error(_) => "error".into(),
        LinkState::Finished => "replay finished".into(),
    }
}

fn status_row(ui: &mut Ui, acq: &Acquisition, now: Instant) {
    let link = acq.link_state(now);
    let stats = &acq.status.stats;
    ui.horizontal_wrapped(|ui| {
        widgets::status_chip(ui, link_color(&link), link_text(&link));
        ui.separator();
        ui.label(RichText::new(format!("{:.1} frames/s", stats.frame_rate_hz)).strong())
            .on_hover_text("Frames per second over the last second");
        ui.separator();
        for (name, value, tip) in [
            ("frames", stats.frames, "Frames decoded by the source"),
            (
                "shown",
                acq.live.frames_received,
                "Frames received by this window",
            ),
            (
                "dropped",
                stats.dropped_frames,
                "Frames dropped because the window fell behind",
            ),
            (
                "lost",
                stats.lost_frames,
                "Frames missing from the sequence numbers",
            ),
            (
                "CRC errors",
                stats.crc_errors,
                "Frames whose checksum did not match",
            ),
            (
                "resyncs",
                stats.resyncs,
                "Times the decoder searched for the sync bytes again",
            ),
            (
                "discarded bytes",
                stats.discarded_bytes,
                "Bytes skipped while resynchronising",
            ),
            (
                "reconnects",
                stats.reconnects,
                "Times the port was reopened",
            ),
        ] {
            let warn = matches!(name, "dropped" | "lost" | "CRC errors") && value > 0;
            let text = RichText::new(format!("{name} {value}"));
            ui.label(if warn { text.color(colors::WARN) } else { text })
                .on_hover_text(tip);
        }
    });
}

fn warnings(ui: &mut Ui, acq: &Acquisition, banner: Option<&str>, now: Instant) {
    let link = acq.link_state(now);
    if link == LinkState::Stalled {
        let since = acq
            .live
            .last_frame_at
            .map(|t| format!(" for {:.1} s", now.duration_since(t).as_secs_f64()))
            .unwrap_or_default();
        warning_box(
            ui,
            &format!(
                "▲ The link has stalled: no frames{since}. Check the cable and the array's power."
            ),
        );
    }
    // Said once: here only when the banner does not already say it (it was dismissed).
    if let LinkState::Error(e) = &link
        && !banner.is_some_and(|b| b.contains(e.as_str()))
    {
        warning_box(ui, &format!("▲ Source error: {e}"));
    }
    if !acq.live.saturated_channels.is_empty() {
        warning_box(
            ui,
            &format!(
                "▲ Saturated: {} at the ADC rail. The field there is outside the sensor's range (magnet too close?).",
                magcal_core::captures::channel_list(&acq.live.saturated_channels, 8)
            ),
        );
    }
}

fn warning_box(ui: &mut Ui, text: &str) {
    egui::Frame::new()
        .fill(colors::WARN.gamma_multiply(0.25))
        .stroke(egui::Stroke::new(1.0, colors::WARN))
        .inner_margin(6.0)
        .corner_radius(4.0)
        .show(ui, |ui| {
            ui.label(RichText::new(text).strong());
        });
}

fn channel_bars(ui: &mut Ui, acq: &Acquisition, sensor_count: usize, height: f32) {
    let Some(field) = acq.live.latest_field_ut() else {
        ui.label("Waiting for the first frame…");
        return;
    };
    let saturated: BTreeSet<usize> = acq.live.saturated_channels.iter().copied().collect();
    let charts: Vec<BarChart> = (0..3)
        .map(|axis| {
            let bars: Vec<Bar> = (0..sensor_count)
                .filter_map(|s| {
                    let c = 3 * s + axis;
                    let v = f64::from(*field.get(c)?);
                    let mut bar = Bar::new(s as f64 + 1.0 + (axis as f64 - 1.0) * 0.27, v)
                        .width(0.25)
                        .name(format!("sensor {} {}", s + 1, AXIS_NAMES[axis]));
                    if saturated.contains(&c) {
                        bar = bar.fill(colors::FAIL);
                    }
                    Some(bar)
                })
                .collect();
            BarChart::new(format!("{} axis", AXIS_NAMES[axis]), bars).color(colors::AXES[axis])
        })
        .collect();
    // The legend above the plot: inside, it sat over the first sensors' bars.
    widgets::legend_row(
        ui,
        &[
            ("x axis", colors::AXES[0]),
            ("y axis", colors::AXES[1]),
            ("z axis", colors::AXES[2]),
        ],
    );
    let plot = Plot::new("live-bars")
        .height(height - 24.0)
        .custom_x_axes(vec![widgets::whole_number_x_axis("sensor", sensor_count)])
        .x_grid_spacer(widgets::whole_number_marks)
        .y_grid_spacer(widgets::nice_marks_y)
        .y_axis_formatter(widgets::step_label)
        .y_axis_label("µT")
        .include_y(-5.0)
        .include_y(5.0)
        .allow_scroll(false)
        .allow_drag(false)
        .show(ui, |plot_ui| {
            for chart in charts {
                plot_ui.bar_chart(chart);
            }
        });
    widgets::name_plot(&plot.response, "channel bars plot");
}

fn strip_chart(
    ui: &mut Ui,
    acq: &Acquisition,
    chosen: &BTreeSet<usize>,
    baseline_name: Option<&str>,
) {
    let t_now = acq.latest_time_s();
    let baseline_steps: Vec<f64> = acq
        .live
        .baseline_applied_s
        .iter()
        .map(|t| t - t_now)
        .collect();
    if let Some(latest) = baseline_steps.last() {
        ui.label(RichText::new(baseline_step_note(baseline_name, -latest)).color(colors::ACCENT));
    }
    let history = &acq.live.history;
    // Draw at most ~1500 points per line so a long window stays cheap.
    let stride = (history.len() / 1500).max(1);
    let mut lines = Vec::new();
    // The highest point drawn: the marker's label goes there (a label at the plot's top edge
    // would widen the bounds it is placed by, frame after frame).
    let mut y_top = f64::NEG_INFINITY;
    for &s in chosen {
        for (axis, axis_name) in AXIS_NAMES.iter().enumerate() {
            let c = 3 * s + axis;
            let pts: Vec<[f64; 2]> = history
                .iter()
                .step_by(stride)
                .filter_map(|(t, v)| Some([t - t_now, f64::from(*v.get(c)?)]))
                .collect();
            y_top = pts.iter().map(|p| p[1]).fold(y_top, f64::max);
            let color = if chosen.len() == 1 {
                colors::AXES[axis]
            } else {
                // Several sensors: vary the shade per sensor, keep the axis hue.
                colors::AXES[axis].gamma_multiply(1.0 - 0.5 * (s % 4) as f32 / 4.0)
            };
            lines.push(
                Line::new(format!("s{:02} {axis_name}", s + 1), PlotPoints::new(pts))
                    .color(color)
                    .width(1.5),
            );
        }
    }
    Plot::new("live-strip")
        .height(ui.available_height().max(160.0))
        .legend(Legend::default())
        .x_axis_label("seconds")
        .y_axis_label("µT")
        .y_grid_spacer(widgets::nice_marks_y)
        .y_axis_formatter(widgets::step_label)
        .include_x(-acq.history_seconds)
        .include_x(0.0)
        .allow_scroll(false)
        .show(ui, |plot_ui| {
            for line in lines {
                plot_ui.line(line);
            }
            let y_top = if y_top.is_finite() { y_top } else { 0.0 };
            for &x in &baseline_steps {
                plot_ui.vline(
                    VLine::new("baseline applied", x)
                        .color(colors::ACCENT)
                        .style(egui_plot::LineStyle::dashed_loose())
                        .width(1.5),
                );
                plot_ui.text(
                    Text::new(
                        "baseline applied",
                        PlotPoint::new(x, y_top),
                        RichText::new(" baseline applied").color(colors::ACCENT),
                    )
                    .anchor(egui::Align2::LEFT_TOP),
                );
            }
        });
}

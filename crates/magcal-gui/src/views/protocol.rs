//! Guided capture: the step list grouped by height, the current step in large type with top
//! and side views of the platform, and the capture controls.

use egui::{Color32, RichText, Ui};
use egui_plot::{MarkerShape, PlotPoints, Points};
use magcal_core::acquisition::source::LinkState;

use crate::command::{Command, Commands};
use crate::geometry::{self, MM_PER_M, Projection};
use crate::state::{ActiveSession, AppState};
use crate::ui_command::UiCommand;
use crate::views::ScreenContext;
use crate::widgets::{self, colors};
use magcal_core::protocol::{BaselineReason, Step, StepKind};
use magcal_core::session::StepState;

/// What the list shows for a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepDisplay {
    Pending,
    Captured,
    Flagged,
    Skipped,
}

impl StepDisplay {
    pub fn of(active: &ActiveSession, step: usize) -> StepDisplay {
        match active.step_states.get(step) {
            Some(StepState::Captured { .. }) => {
                if active.flags.get(step).is_some_and(|f| !f.is_empty()) {
                    StepDisplay::Flagged
                } else {
                    StepDisplay::Captured
                }
            }
            Some(StepState::Skipped) => StepDisplay::Skipped,
            _ => StepDisplay::Pending,
        }
    }

    fn icon(self) -> (&'static str, Color32) {
        match self {
            StepDisplay::Pending => ("○", colors::MUTED),
            StepDisplay::Captured => ("●", colors::OK),
            StepDisplay::Flagged => ("▲", colors::WARN),
            StepDisplay::Skipped => ("⊘", colors::MUTED),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            StepDisplay::Pending => "pending",
            StepDisplay::Captured => "captured",
            StepDisplay::Flagged => "flagged",
            StepDisplay::Skipped => "skipped",
        }
    }
}

pub fn show(ui: &mut Ui, cx: &mut ScreenContext<'_>) {
    let (state, commands) = (cx.state, &mut *cx.commands);
    let Some(active) = &state.session else {
        ui.vertical_centered(|ui| {
            ui.add_space(40.0);
            ui.label(RichText::new("No session is open.").size(18.0));
            UiCommand::NewSession.button(ui, state, commands);
        });
        return;
    };
    let width = step_list_width(ui, &active.session.protocol.steps);
    // The current step keeps the room its controls and views need (a small window, or Help
    // open beside it): the list gives way, else the side view ran under the Help panel.
    let max_list = (ui.available_width() - STEP_PANEL_MIN_WIDTH).max(STEP_LIST_MIN_WIDTH);
    egui::Panel::left("step-list")
        .resizable(true)
        .default_size(width.min(max_list))
        .max_size(max_list)
        .show(ui, |ui| step_list(ui, active, state, commands));
    egui::CentralPanel::default().show(ui, |ui| {
        egui::ScrollArea::vertical()
            .auto_shrink([false, false])
            .show(ui, |ui| current_step(ui, active, state, commands));
    });
}

/// The current step's panel is at least this wide while the step list can give way.
const STEP_PANEL_MIN_WIDTH: f32 = 520.0;
/// The step list is never narrower than this.
const STEP_LIST_MIN_WIDTH: f32 = 160.0;
/// Narrower than twice this, the top and side views are stacked instead of side by side.
const VIEW_MIN_WIDTH: f32 = 220.0;

/// The width the step list needs: its widest row (a status icon, then the step's number and
/// label on a button, under a group's indent) and a scroll bar. The panel opens at it, instead
/// of growing under the operator's pointer when the first long row comes into view.
fn step_list_width(ui: &Ui, steps: &[Step]) -> f32 {
    let painter = ui.painter();
    let width_of = |text: String, style: egui::TextStyle| {
        painter
            .layout_no_wrap(text, style.resolve(ui.style()), Color32::WHITE)
            .size()
            .x
    };
    let widest_label = steps
        .iter()
        .enumerate()
        .map(|(i, s)| {
            width_of(
                format!("{:>3}  {}", i + 1, s.label),
                egui::TextStyle::Monospace,
            )
        })
        .fold(0.0, f32::max);
    let icon = width_of("●".into(), egui::TextStyle::Body);
    let spacing = ui.spacing();
    let scroll_bar = if spacing.scroll.floating {
        spacing.scroll.floating_allocated_width
    } else {
        spacing.scroll.bar_width + spacing.scroll.bar_inner_margin + spacing.scroll.bar_outer_margin
    };
    let row = icon
        + widest_label
        + spacing.indent
        + 2.0 * spacing.button_padding.x
        + 2.0 * spacing.item_spacing.x
        + scroll_bar;
    // The panel's own margins.
    (row + 16.0).max(300.0)
}

fn step_list(ui: &mut Ui, active: &ActiveSession, state: &AppState, commands: &mut Commands) {
    let protocol = &active.session.protocol;
    ui.label(
        RichText::new(format!(
            "{} — {} steps",
            protocol.name,
            protocol.steps.len()
        ))
        .strong(),
    );
    let done = active.captured_count();
    ui.add(
        egui::ProgressBar::new(done as f32 / protocol.steps.len().max(1) as f32)
            .text(format!("{done} / {} captured", protocol.steps.len())),
    );
    ui.add_space(4.0);
    let busy = state.source.as_ref().is_some_and(|a| a.run.is_some());
    egui::ScrollArea::vertical()
        .auto_shrink([false, false])
        .show(ui, |ui| {
            for group in step_groups(&protocol.steps, &protocol.heights_m) {
                let captured = group
                    .steps
                    .iter()
                    .filter(|&&i| StepDisplay::of(active, i) != StepDisplay::Pending)
                    .count();
                let title = format!("{} ({captured}/{})", group.title, group.steps.len());
                let open = group.steps.contains(&active.current_step);
                egui::CollapsingHeader::new(title)
                    .id_salt(&group.title)
                    .open(open.then_some(true))
                    .default_open(open)
                    .show(ui, |ui| {
                        for &i in &group.steps {
                            let display = StepDisplay::of(active, i);
                            let (icon, color) = display.icon();
                            ui.horizontal(|ui| {
                                ui.label(RichText::new(icon).color(color));
                                let selected = i == active.current_step;
                                let text = format!("{:>3}  {}", i + 1, protocol.steps[i].label);
                                let r = ui
                                    .add_enabled(
                                        !busy,
                                        egui::Button::selectable(
                                            selected,
                                            RichText::new(text).monospace(),
                                        ),
                                    )
                                    .on_hover_text(step_tooltip(active, i, display));
                                if selected && state.scroll_to_current {
                                    r.scroll_to_me(Some(egui::Align::Center));
                                }
                                if r.clicked() {
                                    commands.push(Command::GotoStep(i));
                                }
                            });
                        }
                    });
            }
        });
}

fn step_tooltip(active: &ActiveSession, step: usize, display: StepDisplay) -> String {
    let mut text = format!("Step {} is {}", step + 1, display.name());
    if let Some(flags) = active.flags.get(step) {
        for f in flags {
            text.push_str(&format!("\n▲ {}", f.message()));
        }
    }
    text
}

/// Steps grouped for the list: baselines, then one group per height, then others.
pub struct StepGroup {
    pub title: String,
    pub steps: Vec<usize>,
}

pub fn step_groups(steps: &[Step], heights_m: &[f64]) -> Vec<StepGroup> {
    let mut baselines = Vec::new();
    let mut by_height: Vec<Vec<usize>> = vec![Vec::new(); heights_m.len()];
    let mut others = Vec::new();
    let mut tests = Vec::new();
    let mut freehand = Vec::new();
    for (i, s) in steps.iter().enumerate() {
        match (s.kind, s.height_index) {
            (StepKind::Baseline, _) => baselines.push(i),
            (StepKind::Freehand, _) => freehand.push(i),
            // The held-out pass is its own group even at the platform's heights.
            (StepKind::Test, _) => tests.push(i),
            (_, Some(h)) if h < by_height.len() => by_height[h].push(i),
            _ => others.push(i),
        }
    }
    let mut groups = Vec::new();
    if !baselines.is_empty() {
        groups.push(StepGroup {
            title: "Baseline".into(),
            steps: baselines,
        });
    }
    for (h, steps) in by_height.into_iter().enumerate() {
        if !steps.is_empty() {
            groups.push(StepGroup {
                title: format!("Height {} — y = {:.0} mm", h + 1, heights_m[h] * MM_PER_M),
                steps,
            });
        }
    }
    for (title, steps) in [
        ("Freehand recording", freehand),
        ("Other poses", others),
        ("Test poses", tests),
    ] {
        if !steps.is_empty() {
            groups.push(StepGroup {
                title: title.into(),
                steps,
            });
        }
    }
    groups
}

/// What the operator is told on a baseline step: take the magnet away, and why this baseline
/// is there (the reason comes from the protocol); `None` for a pose.
pub fn baseline_instruction(step: &Step, heights_m: &[f64]) -> Option<String> {
    let reason = step.baseline_reason?;
    let what = match reason {
        BaselineReason::Start => {
            "Take the magnet (and anything magnetic) well away from the array.".to_string()
        }
        BaselineReason::HeightChange {
            next_height_index,
            test,
        } => {
            let at = heights_m
                .get(next_height_index)
                .map(|y| format!(" (y = {:.0} mm)", y * MM_PER_M))
                .unwrap_or_default();
            format!(
                "Take the magnet away from the array before {} height {}{at}.",
                if test {
                    "the test poses at"
                } else {
                    "moving on to"
                },
                next_height_index + 1
            )
        }
        BaselineReason::End => "Take the magnet well away from the array once more.".to_string(),
    };
    Some(format!("{what} {}", reason.explanation()))
}

fn direction_name(d: &nalgebra::Vector3<f64>) -> String {
    // A protocol's directions are exact: only an exact world axis is named by it.
    crate::geometry::world_direction_name(d, 1e-6)
}

/// Shown once no step is pending: the protocol is done, and what to do next.
fn completion_banner(
    ui: &mut Ui,
    active: &ActiveSession,
    state: &AppState,
    commands: &mut Commands,
) {
    use crate::settings::View;
    // Captures filed under steps this protocol does not have: "n of n" would be false.
    if let Some(problem) = active.session.protocol_problem() {
        ui.add(egui::Label::new(RichText::new(problem).strong().color(colors::FAIL)).wrap());
        return;
    }
    let (captured, total) = (active.captured_count(), active.step_count());
    let fitted = state
        .results()
        .is_some_and(|r| r.has_fit() && !r.is_stale(crate::results::Stage::Fit));
    let (next, view) = if fitted {
        ("check the error maps", View::ErrorMaps)
    } else {
        ("run the fit", View::Fit)
    };
    egui::Frame::new()
        .fill(colors::OK.gamma_multiply(0.25))
        .stroke(egui::Stroke::new(1.0, colors::OK))
        .inner_margin(8.0)
        .corner_radius(4.0)
        .show(ui, |ui| {
            ui.set_width(ui.available_width());
            ui.horizontal(|ui| {
                let skipped = total - captured;
                ui.label(
                    RichText::new(format!(
                        "Protocol complete: {captured} of {total} steps captured{}. Next: {next}.",
                        if skipped > 0 {
                            format!(", {skipped} skipped")
                        } else {
                            String::new()
                        }
                    ))
                    .size(16.0)
                    .strong(),
                );
                UiCommand::Show(view)
                    .styled()
                    .strong()
                    .show(ui, state, commands);
            });
        });
    ui.add_space(6.0);
}

fn current_step(ui: &mut Ui, active: &ActiveSession, state: &AppState, commands: &mut Commands) {
    let protocol = &active.session.protocol;
    let i = active
        .current_step
        .min(protocol.steps.len().saturating_sub(1));
    let Some(step) = protocol.steps.get(i) else {
        ui.label("This protocol has no steps.");
        return;
    };
    let display = StepDisplay::of(active, i);

    ui.horizontal(|ui| {
        ui.label(
            RichText::new(format!("Step {} of {}", i + 1, protocol.steps.len()))
                .size(16.0)
                .color(colors::MUTED),
        );
        let (icon, color) = display.icon();
        ui.label(
            RichText::new(format!("{icon} {}", display.name()))
                .size(16.0)
                .color(color),
        );
    });
    if step.kind == StepKind::Freehand {
        crate::views::coverage::freehand_step(ui, active, state, step, commands);
        return;
    }
    let headline = match (&step.pose, step.kind) {
        (None, _) => "Remove the magnet — baseline".to_string(),
        (Some(p), kind) => format!(
            "{}x {:+.0}  z {:+.0}  at height {:.0} mm, pointing {}",
            if kind == StepKind::Test {
                "Test pose: "
            } else {
                ""
            },
            p.position_m.x * MM_PER_M,
            p.position_m.z * MM_PER_M,
            p.position_m.y * MM_PER_M,
            direction_name(&p.direction)
        ),
    };
    ui.label(RichText::new(headline).size(26.0).strong());
    ui.label(RichText::new(&step.label).color(colors::MUTED));
    if let Some(text) = baseline_instruction(step, &protocol.heights_m) {
        ui.label(RichText::new(text).size(15.0));
    }
    if let Some(flags) = active.flags.get(i) {
        for f in flags {
            ui.label(
                RichText::new(format!(
                    "▲ {} — redo this step ({}) if it was not intended.",
                    f.message(),
                    UiCommand::RedoStep.keys_text()
                ))
                .color(colors::WARN),
            );
        }
    }
    ui.add_space(6.0);

    capture_controls(ui, active, state, i, commands);
    ui.add_space(8.0);
    // Below the controls, so its arrival after the last capture moves nothing under the
    // pointer.
    if active.protocol_complete() {
        completion_banner(ui, active, state, commands);
    }

    // Top view of this height's points and side view of the heights; captured points filled.
    // A baseline between heights shows the height that comes next.
    let shown_height = step.height_index.or(match step.baseline_reason {
        Some(BaselineReason::HeightChange {
            next_height_index, ..
        }) => Some(next_height_index),
        _ => None,
    });
    let marks = |projection: Projection, same_height_only: bool| {
        point_marks(active, projection, |s: &Step| {
            !same_height_only || (s.height_index.is_some() && s.height_index == shown_height)
        })
    };
    let (top_captured, top_pending) = marks(Projection::Top, true);
    let (side_captured, side_pending) = marks(Projection::Side, false);
    let rig = &active.session.rig;
    let available = ui.available_width();
    let stacked = available < 2.0 * VIEW_MIN_WIDTH;
    let view_height = if stacked {
        320.0f32.min(available * 0.9)
    } else {
        320.0f32.min(available * 0.45)
    };
    let columns = if stacked { 1 } else { 2 };
    ui.columns(columns, |cols| {
        // One column: the side view goes under the top view.
        let side_column = cols.len() - 1;
        cols[0].label(RichText::new("Top view (from above)").strong());
        let top = geometry::rig_view(
            &mut cols[0],
            "protocol-top",
            rig,
            Projection::Top,
            view_height,
            |plot| {
                point_series(plot, top_captured, top_pending);
                if let Some(p) = &step.pose {
                    let at = Projection::Top.project(&p.position_m);
                    plot.points(
                        Points::new("magnet", PlotPoints::new(vec![at]))
                            .radius(7.0)
                            .color(colors::ACCENT),
                    );
                    geometry::direction_marker(
                        plot,
                        "direction",
                        Projection::Top,
                        at,
                        &p.direction,
                        geometry::marker_length_mm(rig),
                        colors::ACCENT,
                    );
                }
            },
        );
        widgets::name_plot(&top.response, "protocol top view");
        cols[side_column].label(RichText::new("Side view (height)").strong());
        let side = geometry::rig_view(
            &mut cols[side_column],
            "protocol-side",
            rig,
            Projection::Side,
            view_height,
            |plot| {
                // Each height as a segment across the rig, not an HLine: those run on through
                // the axis and over its tick labels.
                let (x_min, x_max) = rig
                    .sensors
                    .iter()
                    .map(|s| Projection::Side.project(&s.position_m)[0])
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
                        (lo.min(x), hi.max(x))
                    });
                let (x_min, x_max) = if x_min.is_finite() {
                    (x_min, x_max)
                } else {
                    (-100.0, 100.0)
                };
                for (h, y) in protocol.heights_m.iter().enumerate() {
                    let current = shown_height == Some(h);
                    let y_mm = y * MM_PER_M;
                    plot.line(
                        egui_plot::Line::new(
                            format!("height {}", h + 1),
                            PlotPoints::new(vec![[x_min, y_mm], [x_max, y_mm]]),
                        )
                        .color(if current {
                            colors::ACCENT
                        } else {
                            colors::MUTED.gamma_multiply(0.5)
                        })
                        .width(if current { 2.0 } else { 1.0 }),
                    );
                }
                point_series(plot, side_captured, side_pending);
                if let Some(p) = &step.pose {
                    let at = Projection::Side.project(&p.position_m);
                    plot.points(
                        Points::new("magnet", PlotPoints::new(vec![at]))
                            .radius(7.0)
                            .color(colors::ACCENT),
                    );
                    geometry::direction_marker(
                        plot,
                        "direction",
                        Projection::Side,
                        at,
                        &p.direction,
                        geometry::marker_length_mm(rig),
                        colors::ACCENT,
                    );
                }
            },
        );
        widgets::name_plot(&side.response, "protocol side view");
    });
}

/// The protocol's magnet positions among the steps `keep` selects, projected: those whose
/// every step there is captured, and the rest (a point holds one step per orientation).
pub fn point_marks(
    active: &ActiveSession,
    projection: Projection,
    keep: impl Fn(&Step) -> bool,
) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
    let mut points: Vec<([f64; 2], bool)> = Vec::new();
    for (i, s) in active.session.protocol.steps.iter().enumerate() {
        let Some(pose) = s.pose.as_ref().filter(|_| keep(s)) else {
            continue;
        };
        let at = projection.project(&pose.position_m);
        let captured = matches!(active.step_states.get(i), Some(StepState::Captured { .. }));
        match points
            .iter_mut()
            .find(|(p, _)| (p[0] - at[0]).abs() < 1e-6 && (p[1] - at[1]).abs() < 1e-6)
        {
            Some((_, all)) => *all &= captured,
            None => points.push((at, captured)),
        }
    }
    let (captured, pending): (Vec<_>, Vec<_>) = points.into_iter().partition(|(_, c)| *c);
    (
        captured.into_iter().map(|(p, _)| p).collect(),
        pending.into_iter().map(|(p, _)| p).collect(),
    )
}

/// Captured points filled green, pending ones as open circles.
fn point_series(plot: &mut egui_plot::PlotUi<'_>, captured: Vec<[f64; 2]>, pending: Vec<[f64; 2]>) {
    plot.points(
        Points::new("pending points", PlotPoints::new(pending))
            .shape(MarkerShape::Circle)
            .filled(false)
            .radius(4.0)
            .color(colors::MUTED),
    );
    plot.points(
        Points::new("captured points", PlotPoints::new(captured))
            .shape(MarkerShape::Circle)
            .filled(true)
            .radius(4.0)
            .color(colors::OK),
    );
}

fn capture_controls(
    ui: &mut Ui,
    active: &ActiveSession,
    state: &AppState,
    i: usize,
    commands: &mut Commands,
) {
    // Capturing needs frames arriving, not just a source object: a stalled or unplugged link
    // shows its state here instead of a stale "still".
    let link = state
        .source
        .as_ref()
        .map(|a| a.link_state(std::time::Instant::now()));
    let connected = link.as_ref().is_some_and(LinkState::can_capture);
    ui.horizontal(|ui| {
        UiCommand::Capture
            .styled()
            .text_size(20.0)
            .strong()
            .min_size(egui::vec2(180.0, 44.0))
            .show(ui, state, commands);
        // Always there (disabled when idle) so nothing moves under the pointer when a
        // capture starts: a click meant for the checkbox must not land on Cancel.
        UiCommand::CancelOrDismiss
            .styled()
            .min_size(egui::vec2(80.0, 44.0))
            .show(ui, state, commands);
        ui.add_space(12.0);
        ui.vertical(|ui| {
            ui.horizontal(|ui| {
                UiCommand::PreviousStep.button(ui, state, commands);
                UiCommand::SkipStep.button(ui, state, commands);
                UiCommand::RedoStep.button(ui, state, commands);
            });
            UiCommand::ToggleAutoCapture
                .styled()
                .checkbox()
                .show(ui, state, commands);
        });
    });
    // One fixed-height row for the progress bar or the stability chip, so what is below does
    // not jump when a capture starts or ends.
    ui.allocate_ui_with_layout(
        egui::vec2(ui.available_width(), STATUS_ROW_HEIGHT),
        egui::Layout::left_to_right(egui::Align::Center),
        |ui| {
            ui.set_min_height(STATUS_ROW_HEIGHT);
            capture_status(ui, state, link.as_ref(), connected);
        },
    );
    // Whether the frames are the step's (SPEC §5.1), with "Capture anyway" when they are not.
    crate::views::capture_check::show(ui, active, state, i, commands);
}

/// Height of the row under the capture buttons (progress bar or stability).
const STATUS_ROW_HEIGHT: f32 = 24.0;

fn capture_status(ui: &mut Ui, state: &AppState, link: Option<&LinkState>, connected: bool) {
    match state.capture_progress() {
        Some(progress) => {
            let text = if progress.settling {
                "waiting for the signal to settle…".to_string()
            } else {
                format!(
                    "averaging {} / {} frames",
                    progress.frames_done, progress.frames_needed
                )
            };
            ui.add(
                egui::ProgressBar::new(progress.fraction())
                    .text(text)
                    .desired_width(480.0),
            );
        }
        None => {
            let (color, text) = match (state.stability(), connected) {
                (_, false) => match link {
                    Some(l) => (
                        crate::views::live::link_color(l),
                        format!(
                            "Link {}: no frames to capture",
                            crate::views::live::link_text(l)
                        ),
                    ),
                    None => (colors::MUTED, "No frame source connected".to_string()),
                },
                (Some(s), true) if s.still => (
                    colors::OK,
                    format!("Magnet still (spread {:.1}× noise)", s.spread_ratio),
                ),
                (Some(s), true) if s.window_full => (
                    colors::WARN,
                    format!(
                        "Signal moving (spread {:.0}× noise{})",
                        s.spread_ratio,
                        s.worst_channel
                            .map(|c| format!(" on {}", magcal_core::captures::channel_name(c)))
                            .unwrap_or_default()
                    ),
                ),
                _ => (colors::MUTED, "Waiting for frames".to_string()),
            };
            widgets::status_chip(ui, color, text);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use magcal_core::protocol::Protocol;

    #[test]
    fn paper_protocol_groups_by_height() {
        let p = Protocol::default_protocol();
        let groups = step_groups(&p.steps, &p.heights_m);
        let sizes: Vec<usize> = groups.iter().map(|g| g.steps.len()).collect();
        let baselines = p
            .steps
            .iter()
            .filter(|s| s.kind == StepKind::Baseline)
            .count();
        assert_eq!(sizes[0], baselines);
        assert_eq!(&sizes[1..4], &[33, 33, 33]);
        assert_eq!(sizes.iter().sum::<usize>(), p.steps.len());
        assert!(groups[1].title.contains("100 mm"), "{}", groups[1].title);
        // Every baseline, the ones between the heights included, is in the first group.
        assert_eq!(groups[0].steps, [0, 34, 68, 102]);
    }

    #[test]
    fn each_baseline_says_to_remove_the_magnet_and_why() {
        let p = Protocol::default_protocol();
        let text = |i: usize| baseline_instruction(&p.steps[i], &p.heights_m).unwrap();
        assert!(text(0).contains("away from the array"), "{}", text(0));
        assert!(text(0).contains("every pose is measured against it"));
        let between = text(34);
        assert!(
            between.contains("away from the array before moving on to height 2 (y = 180 mm)")
                && between.contains("drift")
                && between.contains("warm up"),
            "{between}"
        );
        assert!(text(68).contains("height 3 (y = 250 mm)"), "{}", text(68));
        assert!(
            text(102).contains("how far the offsets drifted"),
            "{}",
            text(102)
        );
        assert_eq!(baseline_instruction(&p.steps[1], &p.heights_m), None);
        let t = Protocol::load_or_default(Some(std::path::Path::new("paper-with-test"))).unwrap();
        let test_pass = baseline_instruction(&t.steps[102], &t.heights_m).unwrap();
        assert!(
            test_pass.contains("before the test poses at height 1 (y = 100 mm)"),
            "{test_pass}"
        );
    }
}

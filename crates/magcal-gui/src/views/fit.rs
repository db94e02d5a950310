//! Fit: method and iterations, a worker-thread run with progress and Cancel, and convergence
//! plots per sensor (k, position, M, total cost against the iteration, paper figs. 12–16).

use egui::{RichText, Ui};
use egui_plot::{Line, Plot, PlotPoints};

use crate::command::{Command, Commands};
use crate::geometry::MM_PER_M;
use crate::results::Stage;
use crate::state::AppState;
use crate::tasks::FitRun;
use crate::ui_command::UiCommand;
use crate::views::ScreenContext;
use crate::views::convergence::{ConvergenceStyle, convergence_plots};
use crate::widgets::{self, colors};
use magcal_core::calibration::{CalibrationResult, IterationRecord, Method, RobustLoss};

/// The plots of the Fit screen: all four, bold titles.
pub fn fit_style(plot_height: f32) -> ConvergenceStyle<'static> {
    ConvergenceStyle {
        id: "fit",
        id_part: 0,
        plot_height,
        position_from: None,
        full: true,
        strong_titles: true,
        allow_scroll: true,
    }
}

/// The fit view's own widget state.
#[derive(Debug, Clone, Default)]
pub struct FitViewState {
    /// Array index of the sensor whose convergence is drawn.
    pub sensor: usize,
}

pub fn show(ui: &mut Ui, cx: &mut ScreenContext<'_>) {
    let (state, view, commands) = (cx.state, &mut cx.views.fit, &mut *cx.commands);
    // A freehand session is fitted with the freehand fit (its own controls).
    if crate::views::freehand_fit::show(ui, state, commands) {
        return;
    }
    let settings = &state.persisted.settings;
    let fit_run = state.tasks().and_then(|t| t.fit.as_ref());
    let running = fit_run.is_some();
    ui.horizontal(|ui| {
        let mut method = settings.fit_method;
        ui.label("Method");
        egui::ComboBox::from_id_salt("fit-method")
            .selected_text(method_title(method))
            .show_ui(ui, |ui| {
                for m in [Method::Joint, Method::Paper, Method::Bundle] {
                    if ui
                        .selectable_value(&mut method, m, method_title(m))
                        .on_hover_text(method_tooltip(m))
                        .clicked()
                    {
                        commands.push(Command::SetFitOptions {
                            method: m,
                            iterations: settings.fit_iterations,
                        });
                    }
                }
            })
            .response
            .on_hover_text(method_tooltip(method));
        let l = ui.label("Iterations");
        let mut iterations = settings.fit_iterations;
        if ui
            .add_enabled(
                method == Method::Paper,
                egui::DragValue::new(&mut iterations).range(1..=5000),
            )
            .labelled_by(l.id)
            .on_hover_text("Alternations of the paper's scheme (the paper uses 200)")
            .on_disabled_hover_text("The joint method converges by itself")
            .changed()
        {
            commands.push(Command::SetFitOptions { method, iterations });
        }
        ui.separator();
        UiCommand::StartFit
            .styled()
            .strong()
            .min_size(egui::vec2(110.0, 30.0))
            .show(ui, state, commands);
        if running {
            UiCommand::CancelFit
                .styled()
                .min_size(egui::vec2(100.0, 30.0))
                .show(ui, state, commands);
        }
    });

    if settings.fit_method == Method::Bundle {
        bundle_options(ui, settings, running, commands);
    }

    if let Some(job) = fit_run {
        let (fraction, text) = match job.latest() {
            Some(p) => (
                p.fraction() as f32,
                format!(
                    "{} {}/{} — cost {:.4e} counts², rms {:.2} counts — {:.1} s{}",
                    p.method,
                    p.iteration,
                    p.total,
                    p.cost,
                    p.rms_counts,
                    job.task.seconds(),
                    state
                        .frame_rate
                        .per_second()
                        .map_or(String::new(), |fps| format!(" — UI {fps:.0} frames/s"))
                ),
            ),
            None => (0.0, "starting…".to_string()),
        };
        let text = if job.task.is_cancelling() {
            format!("cancelling… {text}")
        } else {
            text
        };
        // Not animated: an animated bar asks for every frame; the screen redraws at the fit
        // pace anyway (repaint.rs).
        ui.add(egui::ProgressBar::new(fraction).text(text));
    }

    if let Some(summary) = state.results().and_then(|r| r.fit_summary.as_ref()) {
        ui.label(RichText::new(summary).strong());
    }
    widgets::stale_note(ui, state.results(), Stage::Fit);
    crate::views::fit_history::fit_history(ui, state, running, commands);
    ui.add_space(4.0);

    // While a fit runs its live history is drawn (not the previous result's).
    match (fit_run, state.calibration()) {
        (Some(job), _) if !job.history.is_empty() => {
            let sensors = job.history[job.history.len() - 1].sensor_indices.clone();
            ui.label(
                RichText::new(format!(
                    "{} fit running: {} iterations recorded so far",
                    job.options.method,
                    job.history.len()
                ))
                .strong(),
            );
            convergence_view(ui, state, &job.history, &sensors, view, None);
        }
        (Some(job), _) => live_cost(ui, job),
        (None, Some(result)) => result_view(ui, state, result, view),
        (None, None)
            if state
                .results()
                .and_then(|r| r.convergence_history())
                .is_some() =>
        {
            // A fit restored from the session with its kept history: its curves again.
            let history = state
                .results()
                .and_then(|r| r.convergence_history())
                .unwrap_or_default();
            let sensors = history
                .last()
                .map(|r| r.sensor_indices.clone())
                .unwrap_or_default();
            ui.label(
                RichText::new(format!(
                    "Convergence of the active fit, as kept in the session ({} iterations \
                     shown)",
                    history.len()
                ))
                .strong(),
            );
            convergence_view(ui, state, history, &sensors, view, None);
        }
        (None, None) if state.has_fit() => {
            ui.add_space(20.0);
            ui.label(
                "The active fit was restored from the session as its bundle: its convergence \
                 history is not kept. Run the fit again to see it.",
            );
        }
        (None, None) => {
            ui.add_space(20.0);
            ui.label(crate::views::fit_history::empty_state_text(state));
        }
    }
}

/// The bundle method's robust loss and the platform tolerance its pose prior uses.
fn bundle_options(
    ui: &mut Ui,
    settings: &crate::settings::Settings,
    running: bool,
    commands: &mut Commands,
) {
    let mut loss = settings.robust_loss;
    let mut position_mm = settings.prior_position_mm;
    let mut angle_deg = settings.prior_angle_deg;
    let mut estimate_placement = settings.estimate_placement;
    let mut estimate_offsets = settings.estimate_offsets;
    let mut per_orientation_axis = settings.per_orientation_axis;
    let mut changed = false;
    ui.add_enabled_ui(!running, |ui| {
        ui.horizontal(|ui| {
            ui.label("Robust loss");
            egui::ComboBox::from_id_salt("fit-loss")
                .selected_text(loss.name())
                .show_ui(ui, |ui| {
                    for (name, tip) in [
                        ("huber", "Quadratic near zero, linear beyond 1.345 σ: a bad channel or pose weighs in linearly"),
                        ("cauchy", "Gross outliers lose almost all influence (c = 2.385 σ)"),
                        ("none", "Plain least squares: every reading counts fully"),
                    ] {
                        let choice = RobustLoss::parse(name).unwrap_or_default();
                        changed |= ui
                            .selectable_value(&mut loss, choice, name)
                            .on_hover_text(tip)
                            .changed();
                    }
                })
                .response
                .on_hover_text("How readings that do not fit (bad channels, a misplaced pose) are down-weighted");
            ui.separator();
            let l = ui.label("Pose tolerance ±");
            changed |= ui
                .add(
                    egui::DragValue::new(&mut position_mm)
                        .range(0.01..=50.0)
                        .speed(0.05)
                        .suffix(" mm"),
                )
                .labelled_by(l.id)
                .on_hover_text("1 σ of the fixture's placement per coordinate: how far the bundle may move a pose")
                .changed();
            changed |= ui
                .add(
                    egui::DragValue::new(&mut angle_deg)
                        .range(0.01..=20.0)
                        .speed(0.05)
                        .suffix(" °"),
                )
                .on_hover_text("1 σ of the fixture's placement in direction")
                .changed();
            changed |= ui
                .checkbox(&mut estimate_placement, "estimate from the poses")
                .on_hover_text(
                    "On: the fit estimates the fixture's placement scatter from the poses and \
                     uses it as the prior (the values beside it are where it starts; the fit \
                     reports what it found). Off: the values are used as set.",
                )
                .changed();
        });
        ui.horizontal(|ui| {
            changed |= ui
                .checkbox(&mut estimate_offsets, "estimate the offsets")
                .on_hover_text(
                    "On: the fit estimates every channel's offset with the sensors even when \
                     the session has baselines. Off: the baselines are used, and the offsets \
                     are estimated only when there is none.",
                )
                .changed();
            changed |= ui
                .checkbox(&mut per_orientation_axis, "magnet tilt per orientation")
                .on_hover_text(
                    "On: the magnetisation's offset from the holder's axis is estimated for \
                     each orientation of the protocol (a fixture whose mounts differ). Off: one \
                     offset shared by every mount.",
                )
                .changed();
        });
    });
    if changed {
        commands.push(Command::SetBundleOptions {
            loss,
            prior_position_mm: position_mm,
            prior_angle_deg: angle_deg,
            estimate_placement,
            estimate_offsets,
            per_orientation_axis,
        });
    }
}

fn method_title(m: Method) -> &'static str {
    match m {
        Method::Joint => "Joint (LM on position + gain)",
        Method::Paper => "Paper (alternating k / position / M)",
        Method::Bundle => "Bundle (sensors + poses, robust)",
    }
}

fn method_tooltip(m: Method) -> &'static str {
    match m {
        Method::Joint => {
            "Per sensor one Levenberg–Marquardt fit over position and the full gain matrix; reaches the optimum directly"
        }
        Method::Paper => {
            "The paper's alternating scheme: sensitivities in closed form, position by LM, M by least squares"
        }
        Method::Bundle => {
            "Bundle adjustment: sensors and the 99 magnet poses refined together under the fixture's placement tolerance, with a robust loss"
        }
    }
}

fn live_cost(ui: &mut Ui, job: &FitRun) {
    let pts: Vec<[f64; 2]> = job
        .progress
        .iter()
        .filter(|p| p.cost > 0.0)
        .map(|p| [p.iteration as f64, p.cost.log10()])
        .collect();
    let pts = magcal_report::curve::decimate(pts, widgets::PLOT_BUCKETS);
    widgets::section_heading(ui, "Total cost so far");
    Plot::new("fit-live-cost")
        .height(ui.available_height().max(200.0))
        .x_axis_label("iteration")
        .y_axis_label("log₁₀ cost (counts²)")
        .show(ui, |plot_ui| {
            plot_ui.line(Line::new("cost", PlotPoints::new(pts)).color(colors::ACCENT));
        });
}

fn result_view(ui: &mut Ui, state: &AppState, result: &CalibrationResult, view: &mut FitViewState) {
    let unit = state
        .session
        .as_ref()
        .map_or(magcal_core::display_unit::DisplayUnit::Counts, |a| {
            a.display_unit()
        });
    let fitted: Vec<usize> = result
        .sensors
        .iter()
        .enumerate()
        .filter(|(_, s)| s.fitted)
        .map(|(i, _)| i)
        .collect();
    ui.label(
        RichText::new(format!(
            "{} fit: {} sensors, solver misfit {} rms over {} readings",
            result.method,
            fitted.len(),
            unit.format(result.rms_counts(), 2),
            result.residual_count
        ))
        .strong(),
    );
    // The offsets' drift over the session (the same line as `magcal fit`), when the captures
    // had more than one baseline.
    let drift = state
        .results()
        .and_then(|r| r.fit.as_ref())
        .and_then(|f| f.value.input.as_ref())
        .and_then(|i| i.drift.as_ref());
    if let (Some(drift), Some(active)) = (drift, &state.session) {
        ui.add(egui::Label::new(drift.describe(&active.session.rig.sensor_ids())).wrap());
    }
    let robustness = result.robustness_lines();
    if !robustness.is_empty() {
        egui::CollapsingHeader::new(format!(
            "What the fit estimated, left out or down-weighted ({})",
            robustness.len()
        ))
        .id_salt("fit-robustness")
        .show(ui, |ui| {
            for line in &robustness {
                ui.label(line);
            }
        })
        .header_response
        .on_hover_text(
            "How far the bundle moved the poses, the fixture's placement scatter and the magnet's \
             axis it estimated; dead channels excluded, noisy channels and outlying poses \
             down-weighted by the robust loss, clipped readings left out",
        );
    }
    convergence_view(ui, state, &result.history, &fitted, view, Some(result));
}

/// The sensor picker and the four convergence plots over `history`; `sensors` are the array
/// indices that can be picked.
fn convergence_view(
    ui: &mut Ui,
    state: &AppState,
    history: &[IterationRecord],
    sensors: &[usize],
    view: &mut FitViewState,
    result: Option<&CalibrationResult>,
) {
    if sensors.is_empty() {
        ui.label("No sensor was fitted.");
        return;
    }
    let rig = state.session.as_ref().map(|a| &a.session.rig);
    // In the rig's unit: µT for a link that sends µT (SPEC §11.1).
    let unit = rig.map_or(
        magcal_core::display_unit::DisplayUnit::Counts,
        magcal_core::display_unit::DisplayUnit::of_rig,
    );
    let id_of = |i: usize| {
        rig.and_then(|r| r.sensors.get(i))
            .map_or(i as u32, |s| s.id)
    };
    // Keep the chosen sensor if it can be picked, else the nearest that can.
    let pos = sensors
        .iter()
        .position(|&i| i >= view.sensor)
        .unwrap_or(sensors.len() - 1);
    view.sensor = sensors[pos];
    ui.horizontal(|ui| {
        ui.label("Sensor");
        if ui.button("◀ Previous").on_hover_text("Previous fitted sensor").clicked() {
            view.sensor = sensors[(pos + sensors.len() - 1) % sensors.len()];
        }
        egui::ComboBox::from_id_salt("fit-sensor")
            .selected_text(format!("Sensor {}", id_of(view.sensor)))
            .show_ui(ui, |ui| {
                for &i in sensors {
                    ui.selectable_value(&mut view.sensor, i, format!("Sensor {}", id_of(i)));
                }
            })
            .response
            .on_hover_text("Which sensor's convergence to draw");
        if ui.button("Next ▶").on_hover_text("Next fitted sensor").clicked() {
            view.sensor = sensors[(pos + 1) % sensors.len()];
        }
        if let Some(sensor) = result.and_then(|r| r.sensors.get(view.sensor)) {
            ui.separator();
            let moved = rig
                .and_then(|r| r.sensors.get(view.sensor))
                .map(|n| (sensor.position_m - n.position_m).norm() * MM_PER_M)
                .unwrap_or(0.0);
            ui.label(format!(
                "solver misfit {} rms · moved {:.1} mm from nominal · k = ({:.3}, {:.3}, {:.3}) counts/µT",
                unit.format(sensor.residual_rms_counts, 2),
                moved,
                sensor.k.x * 1e-6,
                sensor.k.y * 1e-6,
                sensor.k.z * 1e-6
            ));
        }
    });

    let plot_height = ((ui.available_height() - 40.0) / 2.0).max(160.0);
    convergence_plots(ui, history, view.sensor, &fit_style(plot_height));
}

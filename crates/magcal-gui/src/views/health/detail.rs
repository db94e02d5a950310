//! The selected sensor: its metrics, findings and exclusion buttons, its signal across poses
//! and its convergence (the shared plots of [`crate::views::convergence`]).

use egui::{RichText, Ui};
use egui_plot::{Legend, Line, LineStyle, Plot, PlotPoints, VLine};

use super::*;
// ---------------------------------------------------------------------------------------------
// The selected sensor

pub(super) fn sensor_details(
    ui: &mut Ui,
    state: &mut HealthViewState,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    read_only: Option<&str>,
    commands: &mut Commands,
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
    // Why it is out, and what it was found to be before (a fit without it finds nothing).
    if let Some(line) = extras.excluded_line(sensor.id) {
        ui.add(egui::Label::new(RichText::new(line).strong().color(colors::WARN)).wrap());
    }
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
    exclusion_buttons(ui, sensor, report, rig, extras, read_only, commands);

    ui.add_space(4.0);
    ui.label(RichText::new("Findings").strong());
    if sensor.findings.is_empty() {
        ui.label(if excluded {
            "No findings now: the fit left it out, so none of its fit checks ran (its findings \
             before the exclusion are above)."
        } else {
            "No findings: this sensor looks healthy."
        });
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
    metrics_grid(ui, sensor, report);

    ui.add_space(6.0);
    ui.label(RichText::new("Signal across poses (counts, baseline subtracted)").strong())
        .on_hover_text("Mean of each capture minus its offsets (interpolated between the baselines around it), per axis; dashed: what the fit predicts; vertical lines: flagged poses");
    signal_plot(ui, sensor, report, rig, extras);

    ui.add_space(6.0);
    ui.label(RichText::new("Convergence").strong())
        .on_hover_text("The fit's estimate of this sensor at each iteration");
    convergence(ui, sensor, rig, extras);
}

pub(super) fn exclusion_buttons(
    ui: &mut Ui,
    sensor: &SensorHealth,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    read_only: Option<&str>,
    commands: &mut Commands,
) {
    if extras.is_sensor_excluded(sensor.id) {
        return;
    }
    ui.horizontal_wrapped(|ui| {
        let exclude = Command::Exclude {
            target: ExclusionTarget::Sensor { id: sensor.id },
            reason: magcal_core::health::exclusion_reason(sensor, &report.thresholds),
        };
        if refusable_button(
            ui,
            format!("Exclude sensor {}", sensor.id),
            &exclude,
            read_only,
        )
        .on_hover_text(
            "Leave this sensor out of the fit and of localization; the bundle records why",
        )
        .clicked()
        {
            commands.push(exclude);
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
            let exclude = Command::Exclude {
                target: ExclusionTarget::Channel { index: channel },
                reason: fails.join(" "),
            };
            let text = format!("Exclude {} {}", sensor.id, axis.as_str());
            if refusable_button(ui, text, &exclude, read_only)
                .on_hover_text(
                    "Leave only this axis out of the fit and of localization; the other two stay",
                )
                .clicked()
            {
                commands.push(exclude);
            }
        }
    });
}

pub(super) fn fmt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{v:.digits$}"),
        _ => "–".into(),
    }
}

/// The sensor's drift against its peers', or why there is none.
fn drift_line(ui: &mut Ui, sensor: &SensorHealth, check: &health::DriftSummary) {
    let text = match (sensor.drift, check.median_ut) {
        (Some(d), Some(median)) => format!(
            "Drift {:.3} µT ({:.0} counts) over the session; peers' median {median:.3} µT{}",
            d.magnitude_ut,
            d.magnitude_counts,
            match d.robust_sigmas {
                Some(k) => format!(", {k:+.1} robust σ from it"),
                None => String::new(),
            }
        ),
        _ => match &check.skipped {
            Some(why) => format!("Drift not checked: {why}."),
            None => "Drift not measured for this sensor.".into(),
        },
    };
    ui.add(egui::Label::new(text).wrap()).on_hover_text(format!(
        "{}\n{}",
        health::DRIFT_DEFINITION,
        check.describe()
    ));
}

pub(super) fn metrics_grid(ui: &mut Ui, sensor: &SensorHealth, report: &HealthReport) {
    let thresholds = &report.thresholds;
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
            "signal span ratio",
            2,
            |c| c.span_ratio,
            Metric::SpanRatio.description(),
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
            health::GAIN_DEFINITION,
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
            ui.label("drift (µT)")
                .on_hover_text(health::DRIFT_DEFINITION);
            for a in Axis::ALL {
                ui.label(fmt(sensor.drift.map(|d| d.drift_ut[a.index()]), 3));
            }
            ui.end_row();
            ui.label("drift (counts)").on_hover_text(
                "The same drift in counts: the offset at the last baseline minus at the first",
            );
            for a in Axis::ALL {
                ui.label(fmt(sensor.drift.map(|d| d.drift_counts[a.index()]), 1));
            }
            ui.end_row();
        });
    drift_line(ui, sensor, &report.drift);
    match sensor.fit {
        Some(fit) if fit.fitted => {
            ui.add(
                egui::Label::new(format!(
                    "Residual {} counts rms ({} × the array median)",
                    fmt(fit.residual_rms_counts, 2),
                    fmt(fit.residual_ratio, 2),
                ))
                .wrap(),
            )
            .on_hover_text(format!(
                "{}\n{}",
                health::RESIDUAL_DEFINITION,
                Metric::ResidualRatio.description()
            ));
            ui.add(
                egui::Label::new(format!(
                    "Moved {} mm from nominal (mounting tolerance {} mm)",
                    fmt(fit.position_shift_mm, 1),
                    thresholds.mount_tolerance_mm
                ))
                .wrap(),
            )
            .on_hover_text(Metric::PositionShiftMm.description());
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
    // Each capture's own offsets, interpolated between the baselines around it (the rule the
    // fits and the checks use); the nominal zero-field counts without a baseline.
    let track = magcal_core::drift::OffsetTrack::from_captures(captures);
    let zero = [rig.readout.zero_field_counts(); 3];
    let mut measured: [Vec<[f64; 2]>; 3] = Default::default();
    let poses = captures
        .captures
        .iter()
        .enumerate()
        .filter(|(_, c)| c.kind != magcal_core::protocol::StepKind::Baseline);
    for (i, (row, c)) in poses.enumerate() {
        let baseline: [f64; 3] = match &track {
            Some(t) => {
                let offsets = t.offsets_for_capture(row);
                [
                    *offsets.get(base)?,
                    *offsets.get(base + 1)?,
                    *offsets.get(base + 2)?,
                ]
            }
            None => zero,
        };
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
            let counts =
                s.gain_counts_per_tesla * cal.magnet.field_t(strength, pose, &s.position_m);
            for (a, series) in out.iter_mut().enumerate() {
                series.push([i as f64, counts[a]]);
            }
        }
        Some(out)
    });
    Some((measured, predicted))
}

pub(super) fn signal_plot(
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

pub(super) fn convergence(ui: &mut Ui, sensor: &SensorHealth, rig: &Rig, extras: &HealthExtras) {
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
    if cal.history.len() < 2 {
        ui.label(RichText::new("The fit recorded no iterations.").color(colors::MUTED));
        return;
    }
    let style = crate::views::convergence::ConvergenceStyle {
        id: "health",
        id_part: sensor.id,
        plot_height: 150.0,
        position_from: Some(rig.sensors[sensor.index].position_m),
        full: false,
        strong_titles: false,
        allow_scroll: false,
    };
    crate::views::convergence::convergence_plots(ui, &cal.history, sensor.index, &style);
}

//! The sensor table (sortable by any metric, filtered), the flagged poses and the suggested
//! exclusions.

use egui::{RichText, Ui};

use super::*;
// ---------------------------------------------------------------------------------------------
// The sensor table

/// The finding kinds a metric column stands for (to colour its cells).
pub(super) fn metric_kinds(metric: Metric) -> &'static [FindingKind] {
    match metric {
        Metric::Status => &[],
        Metric::PositionShiftMm => &[FindingKind::Moved],
        Metric::NoiseCounts => &[FindingKind::Noisy],
        Metric::OffsetCounts => &[FindingKind::Offset],
        Metric::SpanRatio => &[FindingKind::Dead, FindingKind::Stuck],
        Metric::HeadroomCounts => &[FindingKind::Saturated],
        Metric::GainRatio => &[FindingKind::Gain],
        Metric::AxisErrorDeg => &[FindingKind::Axes],
        Metric::ResidualRmsCounts | Metric::ResidualRatio => &[FindingKind::Residual],
        Metric::DriftUt => &[FindingKind::Drift],
    }
}

pub(super) fn metric_digits(metric: Metric) -> usize {
    match metric {
        Metric::Status => 0,
        Metric::OffsetCounts | Metric::HeadroomCounts => 0,
        Metric::SpanRatio | Metric::ResidualRatio => 2,
        Metric::GainRatio | Metric::DriftUt => 3,
        _ => 1,
    }
}

pub(super) fn matches_filter(sensor: &SensorHealth, state: &HealthViewState) -> bool {
    if state.flagged_only && sensor.status == Severity::Ok {
        return false;
    }
    state.filter.split_whitespace().all(|word| {
        let word = word.to_lowercase();
        word == sensor.id.to_string()
            || word == sensor.status.as_str()
            || sensor
                .findings
                .iter()
                .filter(|f| f.severity > Severity::Ok)
                .any(|f| f.kind.as_str().contains(&word))
    })
}

/// The rows of the table: indices into `report.sensors`, filtered and sorted as `state` says.
/// Sensors without the metric come last in either direction; ties keep the id order.
pub fn table_order(report: &HealthReport, state: &HealthViewState) -> Vec<usize> {
    let mut rows: Vec<usize> = (0..report.sensors.len())
        .filter(|&i| matches_filter(&report.sensors[i], state))
        .collect();
    let key = |i: usize| -> Option<f64> {
        let s = &report.sensors[i];
        match state.sort {
            SortKey::Id => Some(f64::from(s.id)),
            // A gain is as bad below nominal as above it.
            SortKey::Metric(Metric::GainRatio) => s
                .metric(Metric::GainRatio)
                .filter(|v| v.is_finite())
                .map(|g| (g - 1.0).abs()),
            SortKey::Metric(m) => s.metric(m).filter(|v| v.is_finite()),
        }
    };
    rows.sort_by(|&a, &b| {
        let ord = match (key(a), key(b)) {
            (Some(x), Some(y)) => {
                if state.descending {
                    y.total_cmp(&x)
                } else {
                    x.total_cmp(&y)
                }
            }
            (Some(_), None) => std::cmp::Ordering::Less,
            (None, Some(_)) => std::cmp::Ordering::Greater,
            (None, None) => std::cmp::Ordering::Equal,
        };
        ord.then(report.sensors[a].id.cmp(&report.sensors[b].id))
    });
    rows
}

pub(super) fn sensor_table(
    ui: &mut Ui,
    state: &mut HealthViewState,
    report: &HealthReport,
    extras: &HealthExtras,
    scroll_vertically: bool,
) -> egui::Rect {
    let rows = table_order(report, state);
    let top = ui.cursor().top();
    ui.horizontal_wrapped(|ui| {
        ui.label(RichText::new("Sensors").strong());
        let l = ui.label("Filter");
        ui.add(
            egui::TextEdit::singleline(&mut state.filter)
                .hint_text("id, status or finding")
                .desired_width(150.0),
        )
        .labelled_by(l.id)
        .on_hover_text("Words a listed sensor must match: its id (12), status (fail) or a finding (dead, noisy)");
        ui.checkbox(&mut state.flagged_only, "Flagged only")
            .on_hover_text("List only sensors with a warning or a failure");
        ui.label(
            RichText::new(format!("{} of {} shown", rows.len(), report.sensors.len()))
                .color(colors::MUTED),
        );
    });
    let columns: Vec<SortKey> = std::iter::once(SortKey::Id)
        .chain(Metric::ALL.iter().map(|&m| SortKey::Metric(m)))
        .collect();
    // In a scrolling column the table scrolls only sideways; the column scrolls it down.
    let out = egui::ScrollArea::new([true, scroll_vertically])
        .id_salt("health-table-scroll")
        .auto_shrink(false)
        .show(ui, |ui| {
            egui::Grid::new("health-table")
                .striped(true)
                .num_columns(columns.len() + 1)
                .min_col_width(40.0)
                .show(ui, |ui| {
                    for &key in &columns {
                        let sorted = state.sort == key;
                        let arrow = match (sorted, state.descending) {
                            (false, _) => "",
                            (true, true) => " ▼",
                            (true, false) => " ▲",
                        };
                        let response =
                            ui.selectable_label(sorted, format!("{}{arrow}", key.label()));
                        let response =
                            accessible(response, &format!("Sort by {}", key.label()), Some(sorted))
                                .on_hover_text(match key {
                                    SortKey::Id => "Sort by sensor id".to_string(),
                                    SortKey::Metric(m) => format!(
                                        "{}\nClick to sort by it (worst first); again to reverse.",
                                        m.description()
                                    ),
                                });
                        if response.clicked() {
                            state.sort_by(key);
                        }
                    }
                    ui.label(RichText::new("findings").strong());
                    ui.end_row();
                    for &i in &rows {
                        let s = &report.sensors[i];
                        let selected = state.selected == Some(s.id);
                        let response = ui.selectable_label(selected, s.id.to_string());
                        let response =
                            accessible(response, &format!("Sensor {}", s.id), Some(selected))
                                .on_hover_text("Show this sensor's metrics, findings and signal");
                        if response.clicked() {
                            select(state, s.id);
                        }
                        for &m in &Metric::ALL {
                            if m == Metric::Status {
                                // An excluded sensor is "excluded", with why on hover, never
                                // "ok": the fit without it found nothing to say.
                                match extras.excluded_line(s.id) {
                                    Some(line) => {
                                        ui.label(RichText::new("excluded").color(colors::WARN))
                                            .on_hover_text(line);
                                    }
                                    None => {
                                        ui.label(
                                            RichText::new(s.status.as_str())
                                                .color(severity_color(s.status)),
                                        );
                                    }
                                }
                                continue;
                            }
                            let worst = metric_kinds(m)
                                .iter()
                                .filter_map(|&k| s.worst(k))
                                .max()
                                .unwrap_or(Severity::Ok);
                            let text = RichText::new(fmt(s.metric(m), metric_digits(m)));
                            ui.label(if worst > Severity::Ok {
                                text.color(severity_color(worst)).strong()
                            } else {
                                text
                            });
                        }
                        let flagged: Vec<&health::Finding> = s
                            .findings
                            .iter()
                            .filter(|f| f.severity > Severity::Ok)
                            .collect();
                        let summary = flagged
                            .iter()
                            .map(|f| finding_title(f.kind, f.axis))
                            .collect::<Vec<_>>()
                            .join(", ");
                        let response = ui.label(if summary.is_empty() {
                            "–".to_string()
                        } else {
                            summary
                        });
                        if !flagged.is_empty() {
                            let messages = flagged
                                .iter()
                                .map(|f| f.message.as_str())
                                .collect::<Vec<_>>()
                                .join("\n");
                            response.on_hover_text(messages);
                        }
                        ui.end_row();
                    }
                });
        });
    egui::Rect::from_min_max(egui::pos2(out.inner_rect.left(), top), out.inner_rect.max)
}

// ---------------------------------------------------------------------------------------------
// Poses and exclusions

pub(super) fn flagged_poses(
    ui: &mut Ui,
    report: &HealthReport,
    extras: &HealthExtras,
    read_only: Option<&str>,
    commands: &mut Commands,
) {
    widgets::section_heading(ui, "Flagged poses");
    let checked = report.poses.iter().filter(|p| p.value.is_some()).count();
    let flagged: Vec<&PoseHealth> = report
        .poses
        .iter()
        .filter(|p| p.status > Severity::Ok)
        .collect();
    if flagged.is_empty() {
        if checked == 0 {
            ui.label("Poses not checked: the pose check needs a fitted array.");
        } else {
            ui.label(format!(
                "No pose stands out ({checked} of {} checked).",
                report.poses.len()
            ));
        }
        return;
    }
    for p in flagged {
        ui.horizontal_wrapped(|ui| {
            widgets::status_chip(
                ui,
                severity_color(p.status),
                format!("Pose {} ({})", p.index, p.capture_kind.as_str()),
            );
            let button = egui::Button::new(if p.recapture {
                RichText::new("Recapture").strong()
            } else {
                RichText::new("Recapture")
            });
            let response = ui.add_enabled(extras.recapture_unavailable.is_none(), button);
            let response = accessible(response, &format!("Recapture pose {}", p.index), None)
                .on_hover_text("Go to this pose's step and capture it again (the magnet was probably misplaced)")
                .on_disabled_hover_text(extras.recapture_unavailable.unwrap_or(""));
            if response.clicked() {
                commands.push(Command::RecapturePose(p.index));
            }
            let response = ui.button("Show");
            if accessible(response, &format!("Show pose {}", p.index), None)
                .on_hover_text("Show this pose's step in the protocol")
                .clicked()
            {
                // The pose's step in the protocol: what recapturing starts with.
                commands.push(Command::RecapturePose(p.index));
            }
            let target = ExclusionTarget::Pose { index: p.index };
            if extras.excluded.contains(&target) {
                ui.label(RichText::new("excluded").color(colors::MUTED));
            } else {
                let exclude = Command::Exclude {
                    target,
                    reason: p.message.clone(),
                };
                let response = refusable_button(ui, "Exclude", &exclude, read_only);
                if accessible(response, &format!("Exclude pose {}", p.index), None)
                    .on_hover_text("Leave this pose out of the fit; the bundle records why")
                    .clicked()
                {
                    commands.push(exclude);
                }
            }
        });
        ui.add(egui::Label::new(p.message.as_str()).wrap());
        let mut numbers = Vec::new();
        if let Some(v) = p.apparent_shift_mm {
            numbers.push(format!("apparent shift {v:.1} mm"));
        }
        if let Some(v) = p.apparent_tilt_deg {
            numbers.push(format!("tilt {v:.1}°"));
        }
        if let Some(v) = p.residual_rms_counts {
            numbers.push(format!(
                "pose residual {v:.1} counts rms (all its used channels)"
            ));
        }
        if let Some(v) = p.value {
            numbers.push(format!("{v:.1} × the median"));
        }
        if !numbers.is_empty() {
            ui.label(RichText::new(numbers.join(" · ")).color(colors::MUTED));
        }
        ui.add_space(4.0);
    }
}

pub(super) fn exclusions(
    ui: &mut Ui,
    report: &HealthReport,
    rig: &Rig,
    extras: &HealthExtras,
    read_only: Option<&str>,
    commands: &mut Commands,
) {
    widgets::section_heading(ui, "Suggested exclusions");
    let suggested = report.suggested_exclusions();
    if suggested.is_empty() {
        ui.label("None: no check failed.");
        return;
    }
    let pending = suggested
        .items
        .iter()
        .filter(|e| !extras.is_excluded(&e.target, rig))
        .count();
    let apply = |item: &magcal_core::exclusions::SuggestedExclusion| Command::Exclude {
        target: item.target,
        reason: item.reason.clone(),
    };
    // Every item is the same kind of change: the first one's refusal is all of theirs.
    let refusal = suggested
        .items
        .first()
        .and_then(|item| apply(item).refusal_in(read_only));
    let all_excluded = (pending == 0).then(|| "All of them are excluded already".to_string());
    let off = refusal.or(all_excluded);
    if ui
        .add_enabled(off.is_none(), egui::Button::new(RichText::new("Apply all").strong()))
        .on_hover_text("Leave all of these out of the fit and of localization; the bundle records each with its reason")
        .on_disabled_hover_text(off.unwrap_or_default())
        .clicked()
    {
        for item in &suggested.items {
            commands.push(apply(item));
        }
    }
    for e in &suggested.items {
        let name = magcal_core::exclusions::describe_target(&e.target, rig);
        ui.horizontal(|ui| {
            ui.label(RichText::new(&name).strong());
            if extras.is_excluded(&e.target, rig) {
                ui.label(RichText::new("excluded").color(colors::MUTED));
            } else {
                let exclude = apply(e);
                let response = refusable_button(ui, "Apply", &exclude, read_only);
                if accessible(response, &format!("Apply exclusion of {name}"), None)
                    .on_hover_text("Leave this out of the fit and of localization")
                    .clicked()
                {
                    commands.push(exclude);
                }
            }
        });
        ui.add(egui::Label::new(RichText::new(&e.reason).color(colors::MUTED)).wrap());
    }
}

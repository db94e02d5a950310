//! Checks that need only the captures and the nominal rig: noise, stuck, dead, saturation,
//! offset.

use super::{
    Axis, ChannelMetrics, Finding, FindingKind, HealthReport, PoseHealth, SensorHealth, Severity,
    Thresholds, channel_label,
};
use crate::captures::{Capture, CaptureSet};
use crate::model::ArrayModel;
use crate::rig::Rig;
use crate::stats::median;

/// Per-channel statistics over the captures, gathered once.
struct ChannelStats {
    noise_counts: Option<f64>,
    /// Spreads were recorded (over more than one frame) and every one is exactly zero.
    zero_spread: bool,
    /// At least three captures and every mean is the same.
    identical_means: bool,
    first_mean: f64,
    baseline_counts: Option<f64>,
    signal_range_counts: Option<f64>,
    predicted_range_counts: Option<f64>,
    headroom_counts: Option<f64>,
    clipped_captures: usize,
}

fn is_clipped(mean: f64, std: Option<f64>, max_counts: f64, margin: f64) -> bool {
    let m = margin.max(3.0 * std.unwrap_or(0.0));
    mean <= m || mean >= max_counts - m
}

fn channel_stats(
    channel: usize,
    captures: &CaptureSet,
    baseline: Option<&[f64]>,
    predicted: &[Option<Vec<f64>>],
    max_counts: f64,
    thresholds: &Thresholds,
) -> ChannelStats {
    let all = &captures.captures;
    let std_of = |c: &Capture| c.std_counts.as_ref().map(|s| s[channel]);
    let baseline_std: Vec<f64> = captures.baselines().filter_map(std_of).collect();
    let noise_counts = if baseline_std.is_empty() {
        let mut stds: Vec<f64> = all.iter().filter_map(std_of).collect();
        median(&mut stds)
    } else {
        Some(baseline_std.iter().sum::<f64>() / baseline_std.len() as f64)
    };
    let spreads: Vec<f64> = all
        .iter()
        .filter(|c| c.n_frames > 1)
        .filter_map(std_of)
        .collect();
    let zero_spread = !spreads.is_empty() && spreads.iter().all(|&s| s <= 1e-9);
    let means = all.iter().map(|c| c.mean_counts[channel]);
    let lo = means.clone().fold(f64::INFINITY, f64::min);
    let hi = means.clone().fold(f64::NEG_INFINITY, f64::max);
    let identical_means = all.len() >= 3 && hi - lo <= 1e-9;

    // Response: range over the captures with a magnet pose, measured and nominal.
    let mut measured = (f64::INFINITY, f64::NEG_INFINITY);
    let mut nominal = (f64::INFINITY, f64::NEG_INFINITY);
    let mut n_posed = 0usize;
    for (c, p) in all.iter().zip(predicted) {
        if let Some(p) = p {
            let m = c.mean_counts[channel];
            measured = (measured.0.min(m), measured.1.max(m));
            nominal = (nominal.0.min(p[channel]), nominal.1.max(p[channel]));
            n_posed += 1;
        }
    }
    let (signal_range_counts, predicted_range_counts) = if n_posed >= 2 {
        (Some(measured.1 - measured.0), Some(nominal.1 - nominal.0))
    } else {
        (None, None)
    };
    let headroom_counts = all
        .iter()
        .map(|c| {
            let m = c.mean_counts[channel];
            m.min(max_counts - m)
        })
        .reduce(f64::min);
    let clipped_captures = all
        .iter()
        .filter(|c| {
            is_clipped(
                c.mean_counts[channel],
                std_of(c),
                max_counts,
                thresholds.rail_margin_counts,
            )
        })
        .count();
    ChannelStats {
        noise_counts,
        zero_spread,
        identical_means,
        first_mean: all.first().map(|c| c.mean_counts[channel]).unwrap_or(0.0),
        baseline_counts: baseline.map(|b| b[channel]),
        signal_range_counts,
        predicted_range_counts,
        headroom_counts,
        clipped_captures,
    }
}

fn grade(value: f64, warn: f64, fail: f64) -> Severity {
    if value > fail {
        Severity::Fail
    } else if value > warn {
        Severity::Warn
    } else {
        Severity::Ok
    }
}

/// The capture-based part of the report (poses are listed but not yet checked), with a noise
/// per channel estimated from a fit's residuals ([`crate::estimated_noise`]) for captures that
/// carry no spread: the noise check runs on it and says that it was estimated.
pub(super) fn capture_report_with_noise(
    rig: &Rig,
    captures: &CaptureSet,
    thresholds: &Thresholds,
    estimated_noise_counts: Option<&[f64]>,
) -> HealthReport {
    let checks = CaptureChecks::new(rig, captures, thresholds, estimated_noise_counts);
    let sensors = rig
        .sensors
        .iter()
        .enumerate()
        .map(|(i, sensor)| checks.sensor(i, sensor.id))
        .collect();
    HealthReport {
        sensors,
        poses: unchecked_poses(captures),
        fit: None,
        notes: checks.notes(),
        drift: super::DriftSummary::default(),
        thresholds: *thresholds,
    }
}

/// What the capture checks of one report share: the rig's readout, the nominal model's
/// predicted signal per capture, the baseline and the noise estimated from a fit.
struct CaptureChecks<'a> {
    rig: &'a Rig,
    captures: &'a CaptureSet,
    t: &'a Thresholds,
    unit: crate::display_unit::DisplayUnit,
    estimated_noise_counts: Option<&'a [f64]>,
    /// Said wherever a noise comes from the fit's residuals rather than the captures' spread.
    estimated_note: &'static str,
    max_counts: f64,
    zero: f64,
    predicted: Vec<Option<Vec<f64>>>,
    baseline: Option<Vec<f64>>,
}

impl<'a> CaptureChecks<'a> {
    fn new(
        rig: &'a Rig,
        captures: &'a CaptureSet,
        t: &'a Thresholds,
        estimated_noise_counts: Option<&'a [f64]>,
    ) -> CaptureChecks<'a> {
        let estimated_noise_counts = estimated_noise_counts
            .filter(|n| !captures.has_std() && n.len() == 3 * rig.sensor_count());
        let estimated_note = if estimated_noise_counts.is_some() {
            " (estimated from the fit's residuals: the captures carry no spread)"
        } else {
            ""
        };
        let nominal = ArrayModel::nominal(rig);
        let predicted = captures
            .captures
            .iter()
            .map(|c| {
                c.pose
                    .filter(|_| c.kind != crate::protocol::StepKind::Baseline)
                    .map(|p| nominal.predict_signal_counts(&p))
            })
            .collect();
        CaptureChecks {
            rig,
            captures,
            t,
            unit: crate::display_unit::DisplayUnit::of_rig(rig),
            estimated_noise_counts,
            estimated_note,
            max_counts: rig.readout.max_counts(),
            zero: rig.readout.zero_field_counts(),
            predicted,
            baseline: captures.baseline_counts(),
        }
    }

    /// The checks skipped and why, and where the noise came from.
    fn notes(&self) -> Vec<String> {
        let mut notes = Vec::new();
        if self.baseline.is_none() {
            notes.push(
                "No baseline capture: the offset check was skipped, and a fit needs one."
                    .to_string(),
            );
        }
        if let Some(noise) = self.estimated_noise_counts {
            let mut sorted = noise.to_vec();
            sorted.sort_by(f64::total_cmp);
            notes.push(format!(
                "The captures carry no per-channel spread (sNN_a_std columns): the noise was \
                 estimated from the fit's residuals (residual rms × √(n / (n − {})), median {} \
                 per reading), an upper bound since the residuals also hold placement scatter; \
                 the zero-spread part of the stuck check was skipped.",
                crate::estimated_noise::PARAMETERS_PER_CHANNEL,
                self.unit.format(sorted[sorted.len() / 2], 2)
            ));
        } else if !self.captures.has_std() {
            notes.push(
                "The captures carry no per-channel spread (sNN_a_std columns): the noise check \
                 and the zero-spread part of the stuck check were skipped."
                    .to_string(),
            );
        }
        if self.predicted.iter().filter(|p| p.is_some()).count() < 2 {
            notes.push(
                "Fewer than two captures with a magnet pose: the dead-channel check was skipped."
                    .to_string(),
            );
        }
        notes
    }

    /// Sensor `i` (id `id`): its three channels checked, a noise on every axis said once.
    fn sensor(&self, i: usize, id: u32) -> SensorHealth {
        let mut findings = Vec::new();
        let mut channels = [ChannelMetrics::default(); 3];
        let mut noise_findings: Vec<Finding> = Vec::new();
        for axis in Axis::ALL {
            channels[axis.index()] = self.channel(i, id, axis, &mut findings, &mut noise_findings);
        }
        findings.extend(self.merged_noise(id, noise_findings));
        SensorHealth {
            id,
            index: i,
            status: Severity::Ok,
            findings,
            channels,
            fit: None,
            drift: None,
        }
    }

    /// One channel's metrics; its stuck, dead, saturation and offset findings go to
    /// `findings`, a noise finding to `noise_findings` (merged per sensor).
    fn channel(
        &self,
        i: usize,
        id: u32,
        axis: Axis,
        findings: &mut Vec<Finding>,
        noise_findings: &mut Vec<Finding>,
    ) -> ChannelMetrics {
        let a = axis.index();
        let t = self.t;
        let mut st = channel_stats(
            3 * i + a,
            self.captures,
            self.baseline.as_deref(),
            &self.predicted,
            self.max_counts,
            t,
        );
        if st.noise_counts.is_none() {
            st.noise_counts = self.estimated_noise_counts.map(|n| n[3 * i + a]);
        }
        let name = channel_label(id, axis);
        let response_ratio = match (st.signal_range_counts, st.predicted_range_counts) {
            (Some(m), Some(p)) if p >= t.min_predicted_range_counts => Some(m / p),
            _ => None,
        };
        let stuck = st.zero_spread || st.identical_means;
        if stuck {
            findings.push(stuck_finding(&name, axis, &st));
        } else {
            noise_findings.extend(self.noise_finding(&name, axis, &st));
            findings.extend(self.dead_finding(&name, axis, &st, response_ratio));
        }
        findings.extend(self.saturation_finding(&name, axis, &st));
        findings.extend(self.offset_finding(&name, axis, &st));
        ChannelMetrics {
            noise_counts: st.noise_counts,
            baseline_counts: st.baseline_counts,
            offset_counts: st.baseline_counts.map(|b| b - self.zero),
            signal_range_counts: st.signal_range_counts,
            predicted_range_counts: st.predicted_range_counts,
            span_ratio: response_ratio,
            headroom_counts: st.headroom_counts,
            clipped_captures: st.clipped_captures,
            gain_ratio: None,
            axis_error_deg: None,
        }
    }

    fn noise_finding(&self, name: &str, axis: Axis, st: &ChannelStats) -> Option<Finding> {
        let (t, unit) = (self.t, self.unit);
        let noise = st.noise_counts?;
        let (warn, fail) = t.noise_limits_counts(unit);
        let severity = grade(noise, warn, fail);
        if severity == Severity::Ok {
            return None;
        }
        let what = if severity == Severity::Fail {
            "Check its cable, connector and solder joints; exclude it until fixed."
        } else {
            "Watch it; check the cable and the supply if it grows."
        };
        Some(Finding {
            kind: FindingKind::Noisy,
            axis: Some(axis),
            severity,
            value: Some(noise),
            message: format!(
                "{name} is noisy: {} rms at rest{} where a healthy channel shows {}. {what}",
                unit.format(noise, 1),
                self.estimated_note,
                t.healthy_noise_text(unit)
            ),
        })
    }

    fn dead_finding(
        &self,
        name: &str,
        axis: Axis,
        st: &ChannelStats,
        response_ratio: Option<f64>,
    ) -> Option<Finding> {
        let t = self.t;
        let (ratio, range, expected) = (
            response_ratio?,
            st.signal_range_counts?,
            st.predicted_range_counts?,
        );
        let severity = if ratio < t.response_fail_ratio {
            Severity::Fail
        } else if ratio < t.response_warn_ratio {
            Severity::Warn
        } else {
            return None;
        };
        let (what, todo) = if severity == Severity::Fail {
            (
                "does not respond to the magnet",
                "The axis is dead (bridge, set/reset or amplifier); exclude it.",
            )
        } else {
            (
                "responds much less than expected",
                "Check the bridge supply and the amplifier gain of this axis.",
            )
        };
        Some(Finding {
            kind: FindingKind::Dead,
            axis: Some(axis),
            severity,
            value: Some(ratio),
            message: format!(
                "{name} {what}: its reading spans {range:.0} counts across the poses where the \
                 nominal model expects {expected:.0}. {todo}"
            ),
        })
    }

    fn saturation_finding(&self, name: &str, axis: Axis, st: &ChannelStats) -> Option<Finding> {
        let headroom = st.headroom_counts?;
        let (n, zero) = (self.captures.captures.len(), self.zero);
        // A sensor that rests well inside its range but clips while the magnet passes close (a
        // freehand path, a low platform pose) is working: those readings are left out of every
        // fit and fix. Only a bad resting point (its offset, or near a rail without the magnet),
        // or most captures clipped, needs a repair; a close magnet alone is not a warning.
        let max_counts = self.rig.readout.max_counts();
        let rests_well = st.baseline_counts.is_some_and(|base| {
            grade(
                (base - zero).abs(),
                self.t.offset_warn_counts,
                self.t.offset_fail_counts,
            ) != Severity::Fail
                && base.min(max_counts - base) >= self.t.headroom_warn_counts
        });
        let clipped = st.clipped_captures;
        let (severity, message) = if clipped > 0 && rests_well && 2 * clipped <= n {
            (
                Severity::Warn,
                format!(
                    "{name} reaches an ADC rail in {clipped} of {n} captures with the magnet \
                     close; it rests within range, so only those readings are lost (left out of \
                     the fit and of every fix). Keep the magnet farther from it if it recurs."
                ),
            )
        } else if clipped > 0 {
            (
                Severity::Fail,
                format!(
                    "{name} reaches an ADC rail in {clipped} of {n} captures, so those readings \
                     are clipped. Fix its offset (it should sit near {zero:.0} counts) or exclude \
                     it."
                ),
            )
        } else if headroom < self.t.headroom_warn_counts && !rests_well {
            (
                Severity::Warn,
                format!(
                    "{name} comes within {headroom:.0} counts of an ADC rail: a magnet close by \
                     will clip it. Check its offset."
                ),
            )
        } else {
            return None;
        };
        Some(Finding {
            kind: FindingKind::Saturated,
            axis: Some(axis),
            severity,
            value: Some(headroom),
            message,
        })
    }

    fn offset_finding(&self, name: &str, axis: Axis, st: &ChannelStats) -> Option<Finding> {
        let (t, zero) = (self.t, self.zero);
        let base = st.baseline_counts?;
        let offset = base - zero;
        let severity = grade(offset.abs(), t.offset_warn_counts, t.offset_fail_counts);
        if severity == Severity::Ok {
            return None;
        }
        let micro_tesla = offset / self.rig.readout.counts_per_tesla() * 1e6;
        let todo = if severity == Severity::Fail {
            "more than any background field explains: check its reference voltage and \
             amplifier, and exclude it until fixed."
        } else {
            "more than the Earth's field explains: look for magnetised steel nearby or a \
             drifting reference."
        };
        Some(Finding {
            kind: FindingKind::Offset,
            axis: Some(axis),
            severity,
            value: Some(offset),
            message: format!(
                "{name} rests at {base:.0} counts, {offset:+.0} from the zero-field {zero:.0} \
                 (≈ {micro_tesla:+.0} µT), {todo}"
            ),
        })
    }

    /// A noisy sensor is one finding, not three: the channels' noise findings, or one for the
    /// sensor when all three are noisy alike.
    fn merged_noise(&self, id: u32, noise_findings: Vec<Finding>) -> Vec<Finding> {
        let (t, unit) = (self.t, self.unit);
        let same = noise_findings.len() == 3
            && noise_findings
                .iter()
                .all(|f| f.severity == noise_findings[0].severity);
        if !same {
            return noise_findings;
        }
        let severity = noise_findings[0].severity;
        let values: Vec<f64> = noise_findings.iter().filter_map(|f| f.value).collect();
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        let what = if severity == Severity::Fail {
            "Check its cable, connector and supply; exclude it until fixed."
        } else {
            "Watch it; check the cable and the supply if it grows."
        };
        vec![Finding {
            kind: FindingKind::Noisy,
            axis: None,
            severity,
            value: Some(mean),
            message: format!(
                "Sensor {id} is noisy on every axis: {} rms at rest{} where a healthy sensor \
                 shows {}. {what}",
                unit.format(mean, 1),
                self.estimated_note,
                t.healthy_noise_text(unit)
            ),
        }]
    }
}

fn stuck_finding(name: &str, axis: Axis, st: &ChannelStats) -> Finding {
    let why = match (st.zero_spread, st.identical_means) {
        (true, true) => "with no spread in any capture",
        (true, false) => "with no frame-to-frame spread at all",
        _ => "identically in every capture",
    };
    Finding {
        kind: FindingKind::Stuck,
        axis: Some(axis),
        severity: Severity::Fail,
        value: Some(st.first_mean),
        message: format!(
            "{name} reads {:.0} counts {why}: the channel is stuck (a multiplexer, ADC input or \
             wiring fault). Exclude it and check its connection.",
            st.first_mean
        ),
    }
}

/// Every non-baseline capture as a pose of the report, not yet checked.
fn unchecked_poses(captures: &CaptureSet) -> Vec<PoseHealth> {
    captures
        .captures
        .iter()
        .enumerate()
        .filter(|(_, c)| c.kind != crate::protocol::StepKind::Baseline)
        .enumerate()
        .map(|(index, (capture_index, c))| {
            PoseHealth::unchecked(index, capture_index, c.kind, c.pose, String::new())
        })
        .collect()
}

/// Whether the reading of `channel` in `capture` is clipped (used by the fit checks to leave
/// clipped readings out of residuals).
pub(super) fn reading_clipped(
    capture: &Capture,
    channel: usize,
    max_counts: f64,
    thresholds: &Thresholds,
) -> bool {
    is_clipped(
        capture.mean_counts[channel],
        capture.std_counts.as_ref().map(|s| s[channel]),
        max_counts,
        thresholds.rail_margin_counts,
    )
}

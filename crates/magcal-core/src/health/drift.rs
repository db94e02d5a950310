//! The drift check: a sensor whose offset moved over the session much more than its peers'
//! did. The drift itself is [`crate::drift`]'s (first baseline to last, through the nominal
//! sensitivity); this only decides which drift stands out.
//!
//! A sensor stands out when its drift magnitude is above the array's median by more than
//! [`Thresholds::drift_warn_sigmas`] robust σ (1.4826 × the median absolute deviation of the
//! magnitudes) and by more than [`Thresholds::drift_warn_floor_ut`]; likewise for a failure. The
//! median and the MAD follow the array: a common warm-up of every board moves the median, not
//! the flags; the floor keeps a quiet array (every drift a few hundredths of a µT, MAD near 0)
//! from flagging the noise of its baselines. And the drift must stand out of its own
//! measurement noise ([`Thresholds::drift_noise_sigmas`]), so a noisy channel's baselines are
//! not read as drift (the noise check speaks for it).

use serde::Serialize;

use super::{Finding, FindingKind, HealthReport, Severity, Thresholds};
use crate::captures::CaptureSet;
use crate::drift::{DriftReport, OffsetTrack, TimeSource};
use crate::rig::Rig;
use crate::stats::median;

/// MAD × this = σ for normally distributed values.
const MAD_TO_SIGMA: f64 = 1.4826;

/// One sensor's offset drift over the session, from the first baseline to the last (shown for
/// every sensor, flagged or not).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SensorDriftMetrics {
    /// Length of the drift vector, µT (through the nominal sensitivity): the number checked.
    pub magnitude_ut: f64,
    /// The same in counts.
    pub magnitude_counts: f64,
    /// Offset at the last baseline minus at the first, per axis x, y, z (µT).
    pub drift_ut: [f64; 3],
    /// The same in counts.
    pub drift_counts: [f64; 3],
    /// Largest excursion of any axis from the first baseline over every baseline (counts): a
    /// drift that went and came back shows here, not in the drift.
    pub excursion_counts: f64,
    /// (magnitude − the array's median) / the array's robust σ; `None` when σ is 0.
    pub robust_sigmas: Option<f64>,
    /// 1 σ of the drift's measurement per axis, counts (the noisiest axis's spread at rest ×
    /// √(2 / frames of the shortest baseline)); `None` when the captures carry no spreads.
    pub noise_sigma_counts: Option<f64>,
}

/// The array-wide part of the drift check: whether it ran, and what it compared against.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DriftSummary {
    /// Baselines at distinct times in the captures.
    pub baselines: usize,
    /// Why the check did not run; `None` when it ran.
    pub skipped: Option<String>,
    /// From the first baseline to the last, in `span_unit`.
    pub span: Option<f64>,
    /// `"s"` (capture times) or `"captures"` (no `t_s`: the order stands for time).
    pub span_unit: Option<&'static str>,
    /// Median drift magnitude over the sensors, µT.
    pub median_ut: Option<f64>,
    /// 1.4826 × the median absolute deviation of the drift magnitudes, µT.
    pub robust_sigma_ut: Option<f64>,
    /// A drift magnitude above this is a warning, above `fail_above_ut` a failure (µT).
    pub warn_above_ut: Option<f64>,
    pub fail_above_ut: Option<f64>,
    /// [`DriftReport::describe`]'s sentence (the line `magcal fit` and the Fit screen show).
    pub description: Option<String>,
}

impl Default for DriftSummary {
    /// Not (yet) checked.
    fn default() -> Self {
        DriftSummary::skipped(0, "not checked".into())
    }
}

impl DriftSummary {
    fn skipped(baselines: usize, why: String) -> DriftSummary {
        DriftSummary {
            baselines,
            skipped: Some(why),
            span: None,
            span_unit: None,
            median_ut: None,
            robust_sigma_ut: None,
            warn_above_ut: None,
            fail_above_ut: None,
            description: None,
        }
    }

    /// Whether the check ran.
    pub fn checked(&self) -> bool {
        self.skipped.is_none()
    }

    /// The check in one sentence, as `magcal health`, the Health screen and the report say it:
    /// the drift, and what a sensor's was compared against; or why it was skipped.
    pub fn describe(&self) -> String {
        match (
            &self.skipped,
            self.median_ut,
            self.warn_above_ut,
            self.fail_above_ut,
        ) {
            (Some(why), ..) => format!("Drift check skipped: {why}."),
            (None, Some(median), Some(warn), Some(fail)) => format!(
                "Drift: {}. A sensor's drift is flagged above {warn:.3} µT and fails above \
                 {fail:.3} µT (the median {median:.3} µT plus the larger of k robust σ and a \
                 floor).",
                self.description.as_deref().unwrap_or("measured")
            ),
            _ => "Drift: not checked.".into(),
        }
    }
}

/// What the drift number is, in one line (the column's tooltip, `magcal health`, the report).
pub const DRIFT_DEFINITION: &str = "Drift: how far the sensor's offset moved from the first \
     baseline to the last, µT through the nominal sensitivity (length of the x, y, z change); \
     the offsets of the captures between are interpolated linearly, so a drift is corrected, \
     but one far above its peers' is a warming or failing channel.";

/// Fills the report's drift summary, each sensor's drift and the drift findings; with fewer
/// than two baselines (at distinct times), says why the check was skipped.
pub(super) fn add_drift_findings(
    report: &mut HealthReport,
    rig: &Rig,
    captures: &CaptureSet,
    thresholds: &Thresholds,
) {
    let track = OffsetTrack::from_captures(captures);
    let baselines = track.as_ref().map_or(0, OffsetTrack::baseline_count);
    if baselines < 2 {
        let rows = captures.baselines().count();
        let why = match (baselines, rows) {
            (0, _) => "no baseline".to_string(),
            (_, 0 | 1) => "one baseline".to_string(),
            (_, n) => format!("{n} baselines, all at the same time"),
        };
        let why = format!(
            "{why}: the drift check needs two (at the start and at the end) to see how the \
             offsets moved over the session"
        );
        report
            .notes
            .push(format!("The drift check was skipped: {why}."));
        report.drift = DriftSummary::skipped(baselines, why);
        return;
    }
    let Some(track) = track else { return };
    let drift = track.report(&rig.readout);
    let ids = rig.sensor_ids();
    // The baselines' frames set how well each drift is measured.
    let frames = captures
        .baselines()
        .map(|c| c.n_frames)
        .min()
        .unwrap_or(1)
        .max(1);
    report.drift = assess_drift(report, &drift, &ids, frames, thresholds);
}

fn assess_drift(
    report: &mut HealthReport,
    drift: &DriftReport,
    ids: &[u32],
    baseline_frames: u32,
    t: &Thresholds,
) -> DriftSummary {
    let mut magnitudes: Vec<f64> = drift.sensors.iter().map(|s| s.magnitude_ut()).collect();
    let median_ut = median(&mut magnitudes).unwrap_or(0.0);
    let mut deviations: Vec<f64> = magnitudes.iter().map(|m| (m - median_ut).abs()).collect();
    let sigma_ut = MAD_TO_SIGMA * median(&mut deviations).unwrap_or(0.0);
    let warn_above = median_ut + (t.drift_warn_sigmas * sigma_ut).max(t.drift_warn_floor_ut);
    let fail_above = median_ut + (t.drift_fail_sigmas * sigma_ut).max(t.drift_fail_floor_ut);
    let span_text = drift.describe_span();
    let span_unit = match drift.time_source {
        TimeSource::CaptureTimes => "s",
        TimeSource::CaptureOrder => "captures",
    };
    for d in &drift.sensors {
        let Some(sensor) = report.sensors.get_mut(d.index) else {
            continue;
        };
        let magnitude_ut = d.magnitude_ut();
        let robust_sigmas = (sigma_ut > 0.0).then(|| (magnitude_ut - median_ut) / sigma_ut);
        let noise_sigma_counts = sensor
            .channels
            .iter()
            .filter_map(|c| c.noise_counts)
            .reduce(f64::max)
            .map(|n| n * (2.0 / f64::from(baseline_frames)).sqrt());
        let above_noise =
            noise_sigma_counts.is_none_or(|n| d.magnitude_counts() > t.drift_noise_sigmas * n);
        sensor.drift = Some(SensorDriftMetrics {
            magnitude_ut,
            magnitude_counts: d.magnitude_counts(),
            drift_ut: d.drift_ut,
            drift_counts: d.drift_counts,
            excursion_counts: d.excursion_counts,
            robust_sigmas,
            noise_sigma_counts,
        });
        let severity = if !above_noise {
            continue;
        } else if magnitude_ut > fail_above {
            Severity::Fail
        } else if magnitude_ut > warn_above {
            Severity::Warn
        } else {
            continue;
        };
        let id = ids.get(d.index).copied().unwrap_or(sensor.id);
        let sigmas = match robust_sigmas {
            Some(k) => format!(", {k:.0} robust σ above it"),
            None => String::new(),
        };
        let [x, y, z] = d.drift_counts;
        let todo = if severity == Severity::Fail {
            "its offsets are interpolated within the session, but after it (tracking) its \
             offset will not hold: check its supply, bridge and amplifier, and exclude it \
             until fixed."
        } else {
            "its offsets are interpolated, but check it."
        };
        sensor.findings.push(Finding {
            kind: FindingKind::Drift,
            axis: None,
            severity,
            value: Some(magnitude_ut),
            message: format!(
                "Sensor {id}'s offset drifted {magnitude_ut:.2} µT ({:.0} counts: x {x:+.0}, \
                 y {y:+.0}, z {z:+.0}) over {span_text} where its peers' median is \
                 {median_ut:.2} µT{sigmas}: its offset moved while the others held, a warming \
                 or failing channel; {todo}",
                d.magnitude_counts()
            ),
        });
    }
    DriftSummary {
        baselines: drift.baselines,
        skipped: None,
        span: Some(drift.span),
        span_unit: Some(span_unit),
        median_ut: Some(median_ut),
        robust_sigma_ut: Some(sigma_ut),
        warn_above_ut: Some(warn_above),
        fail_above_ut: Some(fail_above),
        description: Some(drift.describe(ids)),
    }
}

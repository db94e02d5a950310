//! "Has anything changed since calibration?" (SPEC §5.3): a freehand recording checked against
//! the active bundle, sensor by sensor.
//!
//! The recording is fitted as a freehand calibration (SPEC §6.2, every pose estimated with the
//! sensors), its frames first located with the bundle and its frame the bundle's sensors: the
//! similarity onto them is taken again from the sensors within the position tolerance, so a
//! moved sensor does not pull the others, and each sensor's uncertainty is taken relative to
//! that frame. Every sensor is then compared with the bundle: the change in position, in each
//! axis's gain and in each axis's direction, each with its 1 σ (the fit's and the bundle's in
//! quadrature). A change is **changed** beyond its tolerance and
//! beyond `sigmas` × its σ; **cannot tell** when the data cannot resolve the tolerance
//! (`sigmas` × σ at or above it); else **unchanged**.

use nalgebra::{Matrix3, Vector3};

use crate::bundle::CalibrationBundle;
use crate::calibration::ParameterStd;
use crate::calibration::freehand::{
    FrameChoice, FreehandFit, FreehandFitError, FreehandOptions, apply_frame, calibrate_freehand,
    fix_frame_uncertainty, similarity,
};
use crate::captures::{Capture, CaptureSet};
use crate::protocol::StepKind;
use crate::rig::Rig;

#[derive(Debug, thiserror::Error)]
pub enum CheckError {
    #[error("change check: no freehand frames in the recording")]
    NoFrames,
    #[error(
        "change check: {located} of {frames} freehand frames located with the bundle; at least \
         {needed} are needed"
    )]
    TooFewLocated {
        frames: usize,
        located: usize,
        needed: usize,
    },
    #[error("change check: the bundle has {bundle} sensors, the recording {captures}")]
    Sensors { bundle: usize, captures: usize },
    #[error("change check: {0}")]
    Fit(#[from] FreehandFitError),
}

/// What counts as a change that matters for tracking.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckOptions {
    pub position_tolerance_m: f64,
    /// Relative change of an axis's gain.
    pub gain_tolerance: f64,
    pub axis_tolerance_rad: f64,
    /// How many σ a change must be beyond zero to be called changed.
    pub sigmas: f64,
    /// Frames whose fix explains less than this share of the signal are not used.
    pub max_relative_residual: f64,
}

/// The ranges an operator may set the tolerances in, inclusive: moved (mm), gain change (%),
/// axis turn (°); `magcal check`'s options and the workbench's Check tab both take them.
pub const POSITION_TOLERANCE_RANGE_MM: (f64, f64) = (0.001, 1000.0);
pub const GAIN_TOLERANCE_RANGE_PERCENT: (f64, f64) = (0.001, 100.0);
pub const AXIS_TOLERANCE_RANGE_DEG: (f64, f64) = (0.001, 90.0);

impl Default for CheckOptions {
    fn default() -> Self {
        CheckOptions {
            position_tolerance_m: 1.5e-3,
            gain_tolerance: 0.025,
            axis_tolerance_rad: 2f64.to_radians(),
            sigmas: 3.0,
            max_relative_residual: 0.5,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Unchanged,
    Changed,
    CannotTell,
}

impl Verdict {
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Unchanged => "unchanged",
            Verdict::Changed => "changed",
            Verdict::CannotTell => "cannot tell",
        }
    }

    /// The verdict of a change `value` ≥ 0 with 1 σ `std` against `tolerance`.
    pub fn of(value: f64, std: f64, tolerance: f64, sigmas: f64) -> Verdict {
        if value > tolerance && value > sigmas * std {
            Verdict::Changed
        } else if sigmas * std >= tolerance || !value.is_finite() || !std.is_finite() {
            Verdict::CannotTell
        } else {
            Verdict::Unchanged
        }
    }

    /// The worst of several: changed over cannot tell over unchanged.
    pub fn worst(verdicts: impl IntoIterator<Item = Verdict>) -> Verdict {
        let mut out = Verdict::Unchanged;
        for v in verdicts {
            out = match (out, v) {
                (Verdict::Changed, _) | (_, Verdict::Changed) => Verdict::Changed,
                (Verdict::CannotTell, _) | (_, Verdict::CannotTell) => Verdict::CannotTell,
                _ => Verdict::Unchanged,
            };
        }
        out
    }
}

/// One quantity's change with its 1 σ and verdict.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Change {
    pub value: f64,
    pub std: f64,
    pub verdict: Verdict,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SensorCheck {
    pub id: u32,
    /// Now minus the bundle's (m).
    pub position_change_m: Vector3<f64>,
    /// |Δ position| (m).
    pub position: Change,
    /// Per axis: relative change of the gain row's length.
    pub gain: [Change; 3],
    /// Per axis: angle between the gain row now and in the bundle (rad).
    pub axis: [Change; 3],
    pub verdict: Verdict,
    /// Left out of the bundle or of the fit (not checked).
    pub checked: bool,
}

impl SensorCheck {
    /// "sensor 12 changed: moved 3.1 ± 0.1 mm; gain y +5.2 ± 0.3 %".
    pub fn describe(&self) -> String {
        if !self.checked {
            return format!("sensor {}: not checked (not fitted in the bundle)", self.id);
        }
        let mut parts = Vec::new();
        if self.position.verdict != Verdict::Unchanged {
            parts.push(format!(
                "position {} {:.2} ± {:.2} mm",
                self.position.verdict.as_str(),
                self.position.value * 1e3,
                self.position.std * 1e3
            ));
        }
        for (a, name) in ["x", "y", "z"].iter().enumerate() {
            let g = &self.gain[a];
            if g.verdict != Verdict::Unchanged {
                parts.push(format!(
                    "gain {name} {} {:+.2} ± {:.2} %",
                    g.verdict.as_str(),
                    g.value * 100.0,
                    g.std * 100.0
                ));
            }
            let d = &self.axis[a];
            if d.verdict != Verdict::Unchanged {
                parts.push(format!(
                    "axis {name} {} {:.2} ± {:.2}°",
                    d.verdict.as_str(),
                    d.value.to_degrees(),
                    d.std.to_degrees()
                ));
            }
        }
        if parts.is_empty() {
            format!(
                "sensor {}: unchanged (moved {:.2} ± {:.2} mm)",
                self.id,
                self.position.value * 1e3,
                self.position.std * 1e3
            )
        } else {
            format!(
                "sensor {}: {}: {}",
                self.id,
                self.verdict.as_str(),
                parts.join("; ")
            )
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArrayVerdict {
    /// No sensor changed: the bundle still tracks.
    StillTracks,
    /// Some sensor changed: calibrate again.
    NeedsRecalibration,
    /// None changed, but some could not be told.
    CannotTell,
}

impl ArrayVerdict {
    pub fn as_str(self) -> &'static str {
        match self {
            ArrayVerdict::StillTracks => "still tracks with the bundle",
            ArrayVerdict::NeedsRecalibration => "needs a new calibration",
            ArrayVerdict::CannotTell => "cannot tell",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct CheckReport {
    pub sensors: Vec<SensorCheck>,
    pub frames: usize,
    pub frames_used: usize,
    pub verdict: ArrayVerdict,
    pub options: CheckOptions,
}

impl CheckReport {
    pub fn changed_ids(&self) -> Vec<u32> {
        self.ids(Verdict::Changed)
    }

    pub fn cannot_tell_ids(&self) -> Vec<u32> {
        self.ids(Verdict::CannotTell)
    }

    fn ids(&self, v: Verdict) -> Vec<u32> {
        self.sensors
            .iter()
            .filter(|s| s.checked && s.verdict == v)
            .map(|s| s.id)
            .collect()
    }

    /// "the array needs a new calibration: sensor 12 changed (3 of 32 …)".
    pub fn headline(&self) -> String {
        let changed = self.changed_ids();
        let unsure = self.cannot_tell_ids();
        let list = |ids: &[u32]| {
            ids.iter()
                .map(u32::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        };
        let mut line = format!(
            "array: {} ({} of {} frames used)",
            self.verdict.as_str(),
            self.frames_used,
            self.frames
        );
        if !changed.is_empty() {
            line.push_str(&format!("; changed: sensor {}", list(&changed)));
        }
        if !unsure.is_empty() {
            line.push_str(&format!("; cannot tell: sensor {}", list(&unsure)));
        }
        line
    }
}

/// Checks the freehand frames of `captures` (offsets: its baselines' mean when it has one,
/// else the bundle's) against `bundle` on `rig`.
pub fn check_against_bundle(
    rig: &Rig,
    bundle: &CalibrationBundle,
    captures: &CaptureSet,
    options: &CheckOptions,
) -> Result<CheckReport, CheckError> {
    if bundle.sensors.len() != captures.sensor_count {
        return Err(CheckError::Sensors {
            bundle: bundle.sensors.len(),
            captures: captures.sensor_count,
        });
    }
    let frames = captures
        .captures
        .iter()
        .filter(|c| c.kind == StepKind::Freehand)
        .count();
    if frames == 0 {
        return Err(CheckError::NoFrames);
    }
    let mut recording = captures.clone();
    // Only the frames and the baselines: the check fixes its frame by the bundle's sensors.
    recording
        .captures
        .retain(|c| matches!(c.kind, StepKind::Freehand | StepKind::Baseline));
    if recording.baseline_counts().is_none() {
        // The bundle's offsets stand for the baseline.
        recording.captures.insert(
            0,
            Capture {
                kind: StepKind::Baseline,
                pose: None,
                n_frames: 1,
                mean_counts: bundle
                    .sensors
                    .iter()
                    .flat_map(|s| s.offset_counts.iter().copied().collect::<Vec<_>>())
                    .collect(),
                std_counts: None,
                t_s: None,
            },
        );
    }
    let held: Vec<Vector3<f64>> = bundle.sensors.iter().map(|s| s.position_m).collect();
    let fit_options = FreehandOptions {
        frame: FrameChoice::HeldSensors {
            positions_m: held.clone(),
            name: "the bundle".into(),
        },
        // The bundle locates the frames to a fraction of a millimetre: a prior of a few
        // millimetres leaves the poses to the data and keeps the frame near the bundle's.
        prior_position_m: 2e-3,
        prior_angle_rad: 2f64.to_radians(),
        max_relative_residual: options.max_relative_residual,
        initial_model: Some(bundle.to_array_model()),
        ..FreehandOptions::default()
    };
    let mut fit = match calibrate_freehand(rig, &recording, &fit_options) {
        Err(FreehandFitError::TooFewLocated {
            frames,
            located,
            needed,
        }) => {
            return Err(CheckError::TooFewLocated {
                frames,
                located,
                needed,
            });
        }
        other => other?,
    };
    // The frame again from the sensors that kept their place: one moved sensor must not
    // pull the others (twice: the first pass names the moved ones).
    for _ in 0..2 {
        let reference: Vec<bool> = fit
            .result
            .sensors
            .iter()
            .zip(&held)
            .zip(&bundle.sensors)
            .map(|((s, h), b)| {
                s.fitted && b.fitted && (s.position_m - *h).norm() <= options.position_tolerance_m
            })
            .collect();
        let (from, to): (Vec<Vector3<f64>>, Vec<Vector3<f64>>) = fit
            .result
            .sensors
            .iter()
            .zip(&held)
            .zip(&reference)
            .filter(|(_, r)| **r)
            .map(|((s, h), _)| (s.position_m, *h))
            .unzip();
        if from.len() < 3 {
            break;
        }
        let t = similarity(&from, &to);
        apply_frame(&mut fit.result, rig, &t);
        // Each sensor's σ relative to this frame (the sensors that kept their place).
        fix_frame_uncertainty(&mut fit.result, &reference, true);
    }
    Ok(compare(bundle, &fit, frames, options))
}

fn compare(
    bundle: &CalibrationBundle,
    fit: &FreehandFit,
    frames: usize,
    options: &CheckOptions,
) -> CheckReport {
    let excluded = bundle.excluded_channels();
    let zero = Change {
        value: 0.0,
        std: 0.0,
        verdict: Verdict::Unchanged,
    };
    let no_std = ParameterStd {
        position_m: Vector3::zeros(),
        gain_counts_per_tesla: Matrix3::zeros(),
    };
    let mut sensors = Vec::with_capacity(bundle.sensors.len());
    for (i, (b, now)) in bundle.sensors.iter().zip(&fit.result.sensors).enumerate() {
        let checked = b.fitted && now.fitted && now.std.is_some();
        if !checked {
            sensors.push(SensorCheck {
                id: b.id,
                position_change_m: Vector3::zeros(),
                position: zero,
                gain: [zero; 3],
                axis: [zero; 3],
                verdict: Verdict::Unchanged,
                checked: false,
            });
            continue;
        }
        let std_now = now.std.unwrap_or(no_std);
        let std_b = b.std.unwrap_or(no_std);
        let delta = now.position_m - b.position_m;
        let pos_var = std_now.position_m.map(|v| v * v) + std_b.position_m.map(|v| v * v);
        let norm = delta.norm();
        // σ of |Δ| along Δ; with Δ = 0 the largest component's.
        let pos_std = if norm > 0.0 {
            (delta.map(|v| v * v).dot(&pos_var) / (norm * norm)).sqrt()
        } else {
            pos_var.max().sqrt()
        };
        let position = Change {
            value: norm,
            std: pos_std,
            verdict: Verdict::of(norm, pos_std, options.position_tolerance_m, options.sigmas),
        };
        let mut gain = [zero; 3];
        let mut axis = [zero; 3];
        for a in 0..3 {
            let g_b = b.gain_counts_per_tesla.row(a).transpose();
            let g_n = now.gain_counts_per_tesla.row(a).transpose();
            let var = Vector3::from_fn(|j, _| {
                std_now.gain_counts_per_tesla[(a, j)].powi(2)
                    + std_b.gain_counts_per_tesla[(a, j)].powi(2)
            });
            let len_b = g_b.norm();
            if excluded.contains(&(3 * i + a)) || len_b <= 0.0 {
                continue;
            }
            let unit = g_b / len_b;
            let rel = g_n.norm() / len_b - 1.0;
            let rel_std = unit.map(|v| v * v).dot(&var).sqrt() / len_b;
            gain[a] = Change {
                value: rel,
                std: rel_std,
                verdict: Verdict::of(rel.abs(), rel_std, options.gain_tolerance, options.sigmas),
            };
            let angle = g_n.angle(&g_b);
            // The spread across the row's direction: the variance left off its length.
            let across = (var.sum() - unit.map(|v| v * v).dot(&var)).max(0.0) / 2.0;
            let angle_std = across.sqrt() / len_b;
            axis[a] = Change {
                value: angle,
                std: angle_std,
                verdict: Verdict::of(angle, angle_std, options.axis_tolerance_rad, options.sigmas),
            };
        }
        let verdict = Verdict::worst(
            std::iter::once(position.verdict)
                .chain(gain.iter().map(|c| c.verdict))
                .chain(axis.iter().map(|c| c.verdict)),
        );
        sensors.push(SensorCheck {
            id: b.id,
            position_change_m: delta,
            position,
            gain,
            axis,
            verdict,
            checked: true,
        });
    }
    let verdict = match Verdict::worst(sensors.iter().filter(|s| s.checked).map(|s| s.verdict)) {
        Verdict::Changed => ArrayVerdict::NeedsRecalibration,
        Verdict::CannotTell => ArrayVerdict::CannotTell,
        Verdict::Unchanged => ArrayVerdict::StillTracks,
    };
    CheckReport {
        sensors,
        frames,
        frames_used: fit.poses_used,
        verdict,
        options: *options,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn verdicts_weigh_the_change_against_tolerance_and_uncertainty() {
        // Beyond the tolerance and 3 σ: changed.
        assert_eq!(Verdict::of(3.0, 0.1, 1.0, 3.0), Verdict::Changed);
        // Beyond the tolerance but within 3 σ, and 3 σ above the tolerance: cannot tell.
        assert_eq!(Verdict::of(1.5, 0.6, 1.0, 3.0), Verdict::CannotTell);
        // Well within: unchanged.
        assert_eq!(Verdict::of(0.2, 0.1, 1.0, 3.0), Verdict::Unchanged);
        assert_eq!(Verdict::of(f64::NAN, 0.1, 1.0, 3.0), Verdict::CannotTell);
        assert_eq!(
            Verdict::worst([Verdict::Unchanged, Verdict::CannotTell]),
            Verdict::CannotTell
        );
        assert_eq!(
            Verdict::worst([Verdict::CannotTell, Verdict::Changed, Verdict::Unchanged]),
            Verdict::Changed
        );
        assert_eq!(Verdict::worst([]), Verdict::Unchanged);
    }
}

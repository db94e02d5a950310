//! Checks that need a fitted array: gain, axes, calibration residual, pose outliers.

use super::checks::reading_clipped;
use super::{
    Axis, Finding, FindingKind, Fit, FitSummary, HealthReport, SensorHealth, Severity, Thresholds,
    channel_label,
};
use crate::captures::{Capture, CaptureSet};
use crate::localization::{LocateOptions, Locator};
use crate::model::ArrayModel;
use crate::physics::{self, MagnetPose};
use crate::protocol::StepKind;
use crate::rig::Rig;
use crate::stats::median;

/// How a failed pose's magnet was misplaced, in words that fit any fixture; a protocol's
/// `[fixture] misplacement_hint` replaces it ([`HealthReport::use_fixture_words`]).
pub const NEUTRAL_MISPLACEMENT_HINT: &str =
    "not where the protocol puts it (another position, mount or orientation)";

/// Which readings may enter residuals: channels the model uses, of fitted sensors, without a
/// failed capture finding.
fn usable_channels(report: &HealthReport, fit: &Fit) -> Vec<bool> {
    let mut usable = vec![true; 3 * report.sensors.len()];
    for s in &report.sensors {
        let unfitted = fit.unfitted_sensors.contains(&s.id);
        for axis in Axis::ALL {
            let c = 3 * s.index + axis.index();
            let failed = s.findings.iter().any(|f| {
                f.severity == Severity::Fail
                    && !f.kind.is_fit_based()
                    && (f.axis.is_none() || f.axis == Some(axis))
            });
            usable[c] = !unfitted && !failed && fit.model.is_channel_used(c);
        }
    }
    usable
}

/// Baseline-subtracted measured signal of every channel.
fn signal(capture: &Capture, baseline: &[f64]) -> Vec<f64> {
    capture
        .mean_counts
        .iter()
        .zip(baseline)
        .map(|(m, b)| m - b)
        .collect()
}

/// Expected variance of each channel's residual at `pose` when only noise and the platform
/// tolerance are at work: noise of the capture and of the baseline, plus the signal change of a
/// placement error of σ in position and angle.
fn expected_variance(
    model: &ArrayModel,
    pose: &MagnetPose,
    noise_counts: &[f64],
    frames: f64,
    baseline_frames: Option<f64>,
    thresholds: &Thresholds,
) -> Vec<f64> {
    let strength = model.strength_tm3();
    let (e1, e2) = physics::tangent_basis(&pose.direction);
    let mut out = Vec::with_capacity(model.channel_count());
    for (i, s) in model.sensors.iter().enumerate() {
        let j = model.field_with_jacobians(strength, pose, &s.position_m);
        let d_pos = s.gain_counts_per_tesla * j.d_field_d_magnet_position();
        let d_dir = s.gain_counts_per_tesla * j.d_field_d_direction;
        for a in 0..3 {
            let noise = noise_counts[3 * i + a];
            let noise_var =
                noise * noise * (1.0 / frames + baseline_frames.map(|b| 1.0 / b).unwrap_or(0.0));
            let row_pos = d_pos.row(a);
            let row_dir = d_dir.row(a);
            let pos_var = thresholds.placement_sigma_m.powi(2) * row_pos.norm_squared();
            // A tilt of RMS angle σ splits evenly over the two directions across the axis.
            let dir_var = 0.5
                * thresholds.placement_sigma_rad.powi(2)
                * (row_dir.dot(&e1.transpose()).powi(2) + row_dir.dot(&e2.transpose()).powi(2));
            out.push(noise_var + pos_var + dir_var);
        }
    }
    out
}

/// Sum of squared residuals (model − measured) over the usable channels.
fn cost(model: &ArrayModel, pose: &MagnetPose, measured: &[f64], usable: &[bool]) -> f64 {
    model
        .predict_signal_counts(pose)
        .iter()
        .zip(measured)
        .zip(usable)
        .filter(|(_, u)| **u)
        .map(|((p, m), _)| (p - m).powi(2))
        .sum()
}

/// Where the magnet best explains a pose's reading: the core [`Locator`]'s warm start from
/// the nominal pose (no cold start: the question is how far the magnet sat from where it was
/// meant to be), over the channels the pose can use. One locator per set of unusable
/// channels (usually one: those the fit left out), built on first use.
struct Relocator<'a> {
    model: &'a ArrayModel,
    locators: Vec<(Vec<usize>, Option<Locator>)>,
}

impl<'a> Relocator<'a> {
    fn new(model: &'a ArrayModel) -> Relocator<'a> {
        Relocator {
            model,
            locators: Vec::new(),
        }
    }

    /// The apparent pose; `start` itself when the locator cannot be built or refuses the
    /// reading (too few usable sensors).
    fn relocate(&mut self, start: &MagnetPose, measured: &[f64], usable: &[bool]) -> MagnetPose {
        let unusable: Vec<usize> = (0..usable.len()).filter(|&c| !usable[c]).collect();
        let index = match self.locators.iter().position(|(u, _)| *u == unusable) {
            Some(i) => i,
            None => {
                let mut model = self.model.clone();
                model.excluded_channels.extend(&unusable);
                model.excluded_channels.sort_unstable();
                model.excluded_channels.dedup();
                let options = LocateOptions {
                    fallback_to_cold: false,
                    ..LocateOptions::default()
                };
                self.locators
                    .push((unusable, Locator::new(&model, &options).ok()));
                self.locators.len() - 1
            }
        };
        match &self.locators[index].1 {
            Some(locator) => locator
                .locate(measured, Some(start))
                .map_or(*start, |fix| fix.pose),
            None => *start,
        }
    }
}

pub(super) fn add_fit_findings(
    report: &mut HealthReport,
    rig: &Rig,
    captures: &CaptureSet,
    fit: &Fit,
    thresholds: &Thresholds,
) {
    let t = thresholds;
    let unit = crate::display_unit::DisplayUnit::of_rig(rig);
    // Gain and axes, per fitted axis.
    for s in &mut report.sensors {
        check_sensor_fit(s, rig, fit, t);
    }
    let pose_residuals = pose_residuals(report, captures, fit, t, rig.readout.max_counts());
    grade_poses(report, &pose_residuals, t);
    let median_rms = check_sensor_residuals(report, &pose_residuals, t, unit);
    report.fit = Some(FitSummary {
        source: fit.source.clone(),
        median_residual_rms_counts: median_rms,
    });
}

/// The fit's metrics of sensor `s` and its moved, gain and axes findings.
fn check_sensor_fit(s: &mut SensorHealth, rig: &Rig, fit: &Fit, t: &Thresholds) {
    let model = &fit.model;
    let counts_per_tesla = rig.readout.counts_per_tesla();
    let i = s.index;
    let fitted = !fit.unfitted_sensors.contains(&s.id);
    let nominal = &rig.sensors[i];
    let sm = &model.sensors[i];
    s.fit = Some(super::SensorFitMetrics {
        fitted,
        residual_rms_counts: None,
        residual_ratio: None,
        position_shift_mm: fitted.then(|| (sm.position_m - nominal.position_m).norm() * 1e3),
    });
    if !fitted {
        return;
    }
    let moved_mm = (sm.position_m - nominal.position_m).norm() * 1e3;
    let severity = grade(
        moved_mm,
        t.mount_tolerance_mm,
        super::MOVED_FAIL_FACTOR * t.mount_tolerance_mm,
    );
    if severity > Severity::Ok {
        let todo = if severity == Severity::Fail {
            "It is not where the rig file says (wrong slot, swapped id or a board that came \
             loose): check it against the rig file; exclude it until then."
        } else {
            "The mount has moved or is loose: check it. The calibration uses the fitted \
             position, so tracking stays right only while the sensor stays there."
        };
        s.findings.push(Finding {
            kind: FindingKind::Moved,
            axis: None,
            severity,
            value: Some(moved_mm),
            message: format!(
                "Sensor {} sits {moved_mm:.1} mm from its nominal position, beyond the \
                 mounting tolerance of {} mm. {todo}",
                s.id, t.mount_tolerance_mm
            ),
        });
    }
    let mut axes_findings = Vec::new();
    for axis in Axis::ALL {
        let a = axis.index();
        if !model.is_channel_used(3 * i + a) {
            continue;
        }
        let g = sm.gain_counts_per_tesla.row(a).transpose();
        let ratio = g.norm() / counts_per_tesla;
        let nominal_axis = nominal.axes.row(a).transpose();
        let name = channel_label(s.id, axis);
        s.channels[a].gain_ratio = Some(ratio);
        let deviation = (ratio - 1.0).abs();
        let severity = if deviation > t.gain_fail_fraction {
            Severity::Fail
        } else if deviation > t.gain_warn_fraction {
            Severity::Warn
        } else {
            Severity::Ok
        };
        if severity > Severity::Ok {
            let direction = if ratio < 1.0 { "below" } else { "above" };
            let todo = if severity == Severity::Fail {
                "The bridge or its amplifier is faulty; exclude the axis and repair it."
            } else {
                "Check the bridge supply and the amplifier gain of this axis."
            };
            s.findings.push(Finding {
                kind: FindingKind::Gain,
                axis: Some(axis),
                severity,
                value: Some(ratio),
                message: format!(
                    "{name}'s fitted gain is {:.0} % {direction} nominal ({ratio:.2} × {:.1} \
                     counts/µT). {todo}",
                    100.0 * deviation,
                    counts_per_tesla * 1e-6
                ),
            });
        }
        // The direction of a near-zero gain row is noise, not a mounting error.
        if ratio < 1.0 - t.gain_fail_fraction {
            continue;
        }
        let angle_deg = physics::angle_between(&g, &nominal_axis).to_degrees();
        s.channels[a].axis_error_deg = Some(angle_deg);
        let severity = grade(angle_deg, t.mount_tolerance_deg, t.axis_fail_deg);
        if severity > Severity::Ok {
            axes_findings.push((axis, angle_deg, severity));
        }
    }
    let reversed: Vec<Axis> = axes_findings
        .iter()
        .filter(|(_, angle, _)| *angle > 150.0)
        .map(|(axis, _, _)| *axis)
        .collect();
    let backwards = reversed == [Axis::X, Axis::Z];
    for (axis, angle_deg, severity) in axes_findings {
        let name = channel_label(s.id, axis);
        let meaning = if backwards && reversed.contains(&axis) {
            "its x and z axes are both reversed, so the sensor is mounted turned 180° about \
             the vertical. Turn it round or correct the rig file; exclude it until then."
        } else if angle_deg > 150.0 {
            "the axis is reversed (sensor mounted the wrong way or its bridge wired \
             backwards). Fix the mount or the rig file; exclude it until then."
        } else if severity == Severity::Fail {
            "the sensor is mounted wrongly (axes swapped or turned). Check the mount against \
             the rig file; exclude it until then."
        } else {
            "the mount is bent or tilted. Check it; the calibration corrects it, the nominal \
             rig file does not."
        };
        s.findings.push(Finding {
            kind: FindingKind::Axes,
            axis: Some(axis),
            severity,
            value: Some(angle_deg),
            message: format!(
                "{name}'s fitted axis is {angle_deg:.0}° from nominal (mounting tolerance \
                 {}°): {meaning}",
                t.mount_tolerance_deg
            ),
        });
    }
}

/// A pose's residual, normalised by what noise and the platform tolerance explain.
struct PoseResidual {
    z: f64,
    rms: f64,
    offset: crate::capture_check::PoseOffset,
    tolerance: crate::capture_check::PoseTolerance,
    /// Per channel (model − measured)² / expected variance; `None` for unusable channels.
    normalised_sq: Vec<Option<f64>>,
    residual_sq: Vec<Option<f64>>,
}

/// Per pose, its residual normalised by what noise and the platform tolerance explain, and
/// where the magnet appears to have been; `None` for a pose without a magnet pose or with too
/// few usable channels.
fn pose_residuals(
    report: &HealthReport,
    captures: &CaptureSet,
    fit: &Fit,
    t: &Thresholds,
    max_counts: f64,
) -> Vec<Option<PoseResidual>> {
    let model = &fit.model;
    let usable_channel = usable_channels(report, fit);
    let baseline = captures.baseline_counts().unwrap_or_else(|| {
        model
            .sensors
            .iter()
            .flat_map(|s| s.offset_counts.iter().copied())
            .collect()
    });
    let track = crate::drift::OffsetTrack::from_captures(captures);
    let baseline_frames = {
        let frames: u32 = captures.baselines().map(|b| b.n_frames).sum();
        (frames > 0).then_some(frames as f64)
    };
    let noise: Vec<f64> = report
        .sensors
        .iter()
        .flat_map(|s| {
            s.channels
                .iter()
                .map(|c| c.noise_counts.filter(|n| *n > 0.0).unwrap_or(1.5))
        })
        .collect();

    let mut pose_residuals: Vec<Option<PoseResidual>> = Vec::with_capacity(report.poses.len());
    let mut relocator = Relocator::new(model);
    for p in &report.poses {
        let capture = &captures.captures[p.capture_index];
        let Some(holder) = p.pose else {
            pose_residuals.push(None);
            continue;
        };
        // Where the magnet's moment points for that holder pose (the calibrated magnet axis).
        let pose = model.expected_pose(&holder);
        let usable: Vec<bool> = (0..usable_channel.len())
            .map(|c| usable_channel[c] && !reading_clipped(capture, c, max_counts, t))
            .collect();
        // The offsets when this pose was captured (drift between baselines, one rule).
        let measured = match &track {
            Some(track) => signal(capture, &track.offsets_for_capture(p.capture_index)),
            None => signal(capture, &baseline),
        };
        let predicted = model.predict_signal_counts(&pose);
        let var = expected_variance(
            model,
            &pose,
            &noise,
            capture.n_frames.max(1) as f64,
            baseline_frames,
            t,
        );
        let residual_sq: Vec<Option<f64>> = (0..usable.len())
            .map(|c| usable[c].then(|| (predicted[c] - measured[c]).powi(2)))
            .collect();
        let normalised_sq: Vec<Option<f64>> = residual_sq
            .iter()
            .zip(&var)
            .map(|(r, v)| r.map(|r| r / v))
            .collect();
        let n = residual_sq.iter().flatten().count();
        if n < 6 {
            pose_residuals.push(None);
            continue;
        }
        let apparent = relocator.relocate(&pose, &measured, &usable);
        // What the model leaves unexplained at the apparent pose: how far it can tell a magnet
        // from its pose at all (the capture check's rule, `PoseTolerance::resolvable`).
        let signal_sq: f64 = (0..usable.len())
            .filter(|&c| usable[c])
            .map(|c| measured[c] * measured[c])
            .sum();
        let relative_residual = (cost(model, &apparent, &measured, &usable) / signal_sq).sqrt();
        pose_residuals.push(Some(PoseResidual {
            z: (normalised_sq.iter().flatten().sum::<f64>() / n as f64).sqrt(),
            rms: (residual_sq.iter().flatten().sum::<f64>() / n as f64).sqrt(),
            // The one offset definition the capture check holds a capture to before the fact.
            offset: crate::capture_check::pose_offset(&apparent, &pose),
            tolerance: t.pose_tolerance.resolvable(
                relative_residual,
                crate::capture_check::nearest_sensor_m(model, &apparent.position_m),
                0.0,
                0.0,
            ),
            normalised_sq,
            residual_sq,
        }));
    }
    pose_residuals
}

/// Each pose graded against the median pose, and against the capture check's tolerance.
fn grade_poses(report: &mut HealthReport, pose_residuals: &[Option<PoseResidual>], t: &Thresholds) {
    // The median over calibration poses (held-out `test` rows may carry reference poses and so
    // sit lower); over all poses when there is no calibration pose.
    let mut zs: Vec<f64> = report
        .poses
        .iter()
        .zip(pose_residuals)
        .filter(|(p, _)| p.capture_kind == StepKind::Pose)
        .filter_map(|(_, r)| r.as_ref().map(|r| r.z))
        .collect();
    if zs.is_empty() {
        zs = pose_residuals.iter().flatten().map(|r| r.z).collect();
    }
    let median_z = median(&mut zs).filter(|m| *m > 0.0);
    for (p, r) in report.poses.iter_mut().zip(pose_residuals) {
        let (Some(r), Some(median_z)) = (r, median_z) else {
            p.message = if p.pose.is_none() {
                "Not checked: the capture has no magnet pose.".into()
            } else {
                "Not checked: too few usable channels.".into()
            };
            continue;
        };
        let ratio = r.z / median_z;
        p.value = Some(ratio);
        p.residual_rms_counts = Some(r.rms);
        p.apparent_shift_mm = Some(r.offset.shift_mm);
        p.apparent_tilt_deg = Some(r.offset.tilt_deg);
        // Beyond the capture check's tolerance the magnet was not at the pose, however well
        // the fit absorbed it (the same rule the workbench holds a capture to before the fact).
        let misplaced = r.tolerance.is_exceeded_by(&r.offset);
        p.status = grade(ratio, t.pose_warn_ratio, t.pose_fail_ratio);
        if misplaced {
            p.status = Severity::Fail;
        }
        p.recapture = p.status > Severity::Ok;
        let what = format!(
            "Pose {} ({}) fits {ratio:.1}× worse than the median pose; the readings match the \
             magnet {:.1} mm and {:.1}° away from the nominal pose{}",
            p.index,
            p.capture_kind.as_str(),
            r.offset.shift_mm,
            r.offset.tilt_deg,
            if misplaced {
                format!(", beyond the pose tolerance of {}", r.tolerance.describe())
            } else {
                String::new()
            }
        );
        p.message = match p.status {
            Severity::Ok => format!("Pose {} fits as well as the others.", p.index),
            Severity::Warn => format!(
                "{what}. The magnet may have been disturbed; consider recapturing this pose."
            ),
            Severity::Fail => format!(
                "{what}. The magnet was {NEUTRAL_MISPLACEMENT_HINT}: recapture this pose, or \
                 exclude it."
            ),
        };
    }
}

/// Each sensor's residual over the calibration poses that are not outliers, graded against
/// the array's median; returns that median residual rms (counts).
fn check_sensor_residuals(
    report: &mut HealthReport,
    pose_residuals: &[Option<PoseResidual>],
    t: &Thresholds,
    unit: crate::display_unit::DisplayUnit,
) -> Option<f64> {
    // Per sensor, over the calibration poses that are not outliers: the residual rms, and the
    // residual normalised like the poses' (so sensors close to the poses, which see the
    // platform tolerance most, are not penalised for it).
    let n_sensors = report.sensors.len();
    let mut sums = vec![(0.0f64, 0.0f64, 0usize); n_sensors];
    for (p, r) in report.poses.iter().zip(pose_residuals) {
        let Some(r) = r else { continue };
        if p.capture_kind != StepKind::Pose || p.status == Severity::Fail {
            continue;
        }
        for (c, (sq, z)) in r.residual_sq.iter().zip(&r.normalised_sq).enumerate() {
            if let (Some(sq), Some(z)) = (sq, z) {
                let sum = &mut sums[c / 3];
                sum.0 += sq;
                sum.1 += z;
                sum.2 += 1;
            }
        }
    }
    let per_sensor: Vec<Option<(f64, f64)>> = sums
        .iter()
        .map(|&(sq, z, n)| (n > 0).then(|| ((sq / n as f64).sqrt(), (z / n as f64).sqrt())))
        .collect();
    let mut all_rms: Vec<f64> = per_sensor.iter().flatten().map(|r| r.0).collect();
    let median_rms = median(&mut all_rms).filter(|m| *m > 0.0);
    let mut all_z: Vec<f64> = per_sensor.iter().flatten().map(|r| r.1).collect();
    let median_sensor_z = median(&mut all_z).filter(|m| *m > 0.0);
    for (s, r) in report.sensors.iter_mut().zip(&per_sensor) {
        let (Some((rms, z)), Some(median_rms), Some(median_z), Some(metrics)) =
            (*r, median_rms, median_sensor_z, s.fit.as_mut())
        else {
            continue;
        };
        let ratio = z / median_z;
        metrics.residual_rms_counts = Some(rms);
        metrics.residual_ratio = Some(ratio);
        let severity = grade(ratio, t.residual_warn_ratio, t.residual_fail_ratio);
        if severity > Severity::Ok {
            let todo = if severity == Severity::Fail {
                "The model does not describe this sensor (loose mount, intermittent channel, a \
                 fault the other checks missed): inspect it and exclude it until fixed."
            } else {
                "The sensor fits worse than the others: check its mount and cable."
            };
            s.findings.push(Finding {
                kind: FindingKind::Residual,
                axis: None,
                severity,
                value: Some(ratio),
                message: format!(
                    "Sensor {}'s calibration residual is {} rms, {ratio:.1}× the array median \
                     once the placement tolerance is allowed for (median sensor: {} rms). \
                     {todo}",
                    s.id,
                    unit.format(rms, 1),
                    unit.format(median_rms, 1)
                ),
            });
        }
    }
    median_rms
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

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

/// Where the magnet best explains a reading, with the core [`Locator`] over the channels the
/// reading can use. For a placed pose: a warm start from the nominal pose and no cold start
/// (the question is how far the magnet sat from where it was meant to be). For a freehand
/// frame the fit did not estimate: warm from the previous frame, cold when that fails. One
/// locator per set of unusable channels (usually one: those the fit left out), built on
/// first use.
struct Relocator<'a> {
    model: &'a ArrayModel,
    options: LocateOptions,
    locators: Vec<(Vec<usize>, Option<Locator>)>,
}

impl<'a> Relocator<'a> {
    fn new(model: &'a ArrayModel, options: LocateOptions) -> Relocator<'a> {
        Relocator {
            model,
            options,
            locators: Vec::new(),
        }
    }

    /// The fix; `None` when the locator cannot be built or refuses the reading (too few
    /// usable sensors).
    fn locate(
        &mut self,
        start: Option<&MagnetPose>,
        measured: &[f64],
        usable: &[bool],
    ) -> Option<crate::localization::Fix> {
        let unusable: Vec<usize> = (0..usable.len()).filter(|&c| !usable[c]).collect();
        let index = match self.locators.iter().position(|(u, _)| *u == unusable) {
            Some(i) => i,
            None => {
                let mut model = self.model.clone();
                model.excluded_channels.extend(&unusable);
                model.excluded_channels.sort_unstable();
                model.excluded_channels.dedup();
                self.locators
                    .push((unusable, Locator::new(&model, &self.options).ok()));
                self.locators.len() - 1
            }
        };
        let locator = self.locators[index].1.as_ref()?;
        locator.locate(measured, start).ok()
    }

    /// The apparent pose of a placed pose; `start` itself when the locator cannot tell.
    fn relocate(&mut self, start: &MagnetPose, measured: &[f64], usable: &[bool]) -> MagnetPose {
        self.locate(Some(start), measured, usable)
            .map_or(*start, |fix| fix.pose)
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
    let pose_residuals = pose_residuals(report, rig, captures, fit, t);
    grade_poses(report, &pose_residuals, t);
    let median_rms = check_sensor_residuals(report, &pose_residuals, t, unit);
    report.notes.extend(pose_source_note(fit, &pose_residuals));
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
    /// Where the readings put the magnet against its nominal pose, and how far the capture
    /// check lets it sit from there; `None` for a freehand frame (no nominal pose).
    placement: Option<(
        crate::capture_check::PoseOffset,
        crate::capture_check::PoseTolerance,
    )>,
    /// Per channel (model − measured)² / expected variance; `None` for unusable channels.
    normalised_sq: Vec<Option<f64>>,
    residual_sq: Vec<Option<f64>>,
}

/// Where a capture's residual is taken (SPEC §6.2: health treats a freehand fit like any).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PoseSource {
    /// The fit's own estimate of the pose ([`Fit::poses`]).
    Fit,
    /// The nominal pose (the fit did not estimate this one, or carries no poses).
    Nominal,
    /// A freehand frame the fit did not estimate: where the fit's model locates it.
    Located,
}

/// The captures that enter a fit: calibration poses and freehand frames (not `test` rows).
pub(super) fn enters_fit(kind: StepKind) -> bool {
    matches!(kind, StepKind::Pose | StepKind::Freehand)
}

/// Per pose, its residual normalised by what noise (and, at a nominal pose, the platform
/// tolerance) explain, where it was taken, and where the magnet appears to have been against
/// its nominal pose; `Err(why)` for a pose that could not be checked.
fn pose_residuals(
    report: &HealthReport,
    rig: &Rig,
    captures: &CaptureSet,
    fit: &Fit,
    t: &Thresholds,
) -> Vec<Result<(PoseResidual, PoseSource), &'static str>> {
    let model = &fit.model;
    let max_counts = rig.readout.max_counts();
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
    // At a pose the fit estimated, the placement error is in the pose, not in the residual.
    let at_estimate = Thresholds {
        placement_sigma_m: 0.0,
        placement_sigma_rad: 0.0,
        ..*t
    };

    let mut pose_residuals = Vec::with_capacity(report.poses.len());
    let mut relocator = Relocator::new(
        model,
        LocateOptions {
            fallback_to_cold: false,
            ..LocateOptions::default()
        },
    );
    let mut frame_locator = Relocator::new(
        model,
        LocateOptions {
            working_volume: Some(rig.working_volume(&[]).0),
            ..LocateOptions::default()
        },
    );
    let mut last_frame: Option<MagnetPose> = None;
    for p in &report.poses {
        let capture = &captures.captures[p.capture_index];
        // Where the magnet's moment points for that holder pose (the calibrated magnet axis).
        let nominal = p.pose.map(|holder| model.expected_pose(&holder));
        let usable: Vec<bool> = (0..usable_channel.len())
            .map(|c| usable_channel[c] && !reading_clipped(capture, c, max_counts, t))
            .collect();
        // The offsets when this pose was captured (drift between baselines, one rule).
        let measured = match &track {
            Some(track) => signal(capture, &track.offsets_for_capture(p.capture_index)),
            None => signal(capture, &baseline),
        };
        let estimated = fit.poses.get(p.capture_index).copied().flatten();
        let (pose, source) = match (estimated, nominal) {
            (Some(pose), _) => (pose, PoseSource::Fit),
            (None, Some(pose)) => (pose, PoseSource::Nominal),
            (None, None) if p.capture_kind == StepKind::Freehand => {
                match frame_locator
                    .locate(last_frame.as_ref(), &measured, &usable)
                    .filter(|fix| fix.converged)
                {
                    Some(fix) => (fix.pose, PoseSource::Located),
                    None => {
                        pose_residuals.push(Err(
                            "Not checked: the fit's model could not locate the magnet in this \
                             frame.",
                        ));
                        continue;
                    }
                }
            }
            (None, None) => {
                pose_residuals.push(Err("Not checked: the capture has no magnet pose."));
                continue;
            }
        };
        if p.capture_kind == StepKind::Freehand {
            last_frame = Some(pose);
        }
        let predicted = model.predict_signal_counts(&pose);
        let var = expected_variance(
            model,
            &pose,
            &noise,
            capture.n_frames.max(1) as f64,
            baseline_frames,
            if source == PoseSource::Nominal {
                t
            } else {
                &at_estimate
            },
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
            pose_residuals.push(Err("Not checked: too few usable channels."));
            continue;
        }
        // The misplacement check compares the nominal pose with where the readings put the
        // magnet, whatever pose the residual is taken at: a fit that moved a misplaced pose
        // to the data explains it, but the magnet was still not where it was meant to be.
        let placement = nominal.map(|nominal| {
            let apparent = relocator.relocate(&nominal, &measured, &usable);
            // What the model leaves unexplained at the apparent pose: how far it can tell a
            // magnet from its pose at all (the capture check's rule,
            // `PoseTolerance::resolvable`).
            let signal_sq: f64 = (0..usable.len())
                .filter(|&c| usable[c])
                .map(|c| measured[c] * measured[c])
                .sum();
            let relative_residual = (cost(model, &apparent, &measured, &usable) / signal_sq).sqrt();
            (
                // The one offset definition the capture check holds a capture to before the
                // fact.
                crate::capture_check::pose_offset(&apparent, &nominal),
                t.pose_tolerance.resolvable(
                    relative_residual,
                    crate::capture_check::nearest_sensor_m(model, &apparent.position_m),
                    0.0,
                    0.0,
                ),
            )
        });
        pose_residuals.push(Ok((
            PoseResidual {
                z: (normalised_sq.iter().flatten().sum::<f64>() / n as f64).sqrt(),
                rms: (residual_sq.iter().flatten().sum::<f64>() / n as f64).sqrt(),
                placement,
                normalised_sq,
                residual_sq,
            },
            source,
        )));
    }
    pose_residuals
}

/// What the residuals were taken at, in one sentence for the report's notes.
fn pose_source_note(
    fit: &Fit,
    residuals: &[Result<(PoseResidual, PoseSource), &'static str>],
) -> Option<String> {
    let count = |source| {
        residuals
            .iter()
            .filter(|r| matches!(r, Ok((_, s)) if *s == source))
            .count()
    };
    let (at_fit, at_nominal, located) = (
        count(PoseSource::Fit),
        count(PoseSource::Nominal),
        count(PoseSource::Located),
    );
    if at_fit + at_nominal + located == 0 {
        return None;
    }
    let mut parts = Vec::new();
    if at_fit > 0 {
        parts.push(format!(
            "at the fit's own estimate of the pose for {at_fit}"
        ));
    }
    if at_nominal > 0 {
        parts.push(format!("at the nominal pose for {at_nominal}"));
    }
    if located > 0 {
        parts.push(format!(
            "where the fit's model locates the magnet for {located} freehand frames"
        ));
    }
    let why = if fit.poses.is_empty() {
        " (the fit carries no poses of its own, as a bundle loaded from a file)"
    } else if at_nominal > 0 {
        " (the poses the fit did not estimate: held out or left out)"
    } else {
        ""
    };
    Some(format!("Residuals are taken {}{why}.", parts.join(", ")))
}

/// Each pose graded against the median pose, and against the capture check's tolerance.
fn grade_poses(
    report: &mut HealthReport,
    pose_residuals: &[Result<(PoseResidual, PoseSource), &'static str>],
    t: &Thresholds,
) {
    // The median over the poses of the fit (held-out `test` rows may carry reference poses
    // and so sit lower); over all poses when the fit has none.
    let mut zs: Vec<f64> = report
        .poses
        .iter()
        .zip(pose_residuals)
        .filter(|(p, _)| enters_fit(p.capture_kind))
        .filter_map(|(_, r)| r.as_ref().ok().map(|(r, _)| r.z))
        .collect();
    if zs.is_empty() {
        zs = pose_residuals.iter().flatten().map(|(r, _)| r.z).collect();
    }
    let median_z = median(&mut zs).filter(|m| *m > 0.0);
    for (p, r) in report.poses.iter_mut().zip(pose_residuals) {
        let (r, median_z) = match (r, median_z) {
            (Ok((r, _)), Some(median_z)) => (r, median_z),
            (Err(why), _) => {
                p.message = (*why).into();
                continue;
            }
            (Ok(_), None) => {
                p.message = "Not checked: no pose has a residual to compare with.".into();
                continue;
            }
        };
        let ratio = r.z / median_z;
        p.value = Some(ratio);
        p.residual_rms_counts = Some(r.rms);
        p.apparent_shift_mm = r.placement.as_ref().map(|(o, _)| o.shift_mm);
        p.apparent_tilt_deg = r.placement.as_ref().map(|(o, _)| o.tilt_deg);
        // Beyond the capture check's tolerance the magnet was not at the pose, however well
        // the fit absorbed it (the same rule the workbench holds a capture to before the fact).
        let misplaced = r
            .placement
            .as_ref()
            .filter(|(offset, tolerance)| tolerance.is_exceeded_by(offset));
        p.status = grade(ratio, t.pose_warn_ratio, t.pose_fail_ratio);
        if misplaced.is_some() {
            p.status = Severity::Fail;
        }
        // A freehand frame cannot be placed again: it is left out, not recaptured.
        p.recapture = p.status > Severity::Ok && r.placement.is_some();
        let Some((offset, _)) = &r.placement else {
            p.message = match p.status {
                Severity::Ok => format!("Pose {} fits as well as the others.", p.index),
                Severity::Warn => format!(
                    "Pose {} ({}) fits {ratio:.1}× worse than the median pose. The magnet may \
                     have moved during the frame.",
                    p.index,
                    p.capture_kind.as_str()
                ),
                Severity::Fail => format!(
                    "Pose {} ({}) fits {ratio:.1}× worse than the median pose: the magnet moved \
                     during the frame or something disturbed it; exclude it.",
                    p.index,
                    p.capture_kind.as_str()
                ),
            };
            continue;
        };
        let what = format!(
            "Pose {} ({}) fits {ratio:.1}× worse than the median pose; the readings match the \
             magnet {:.1} mm and {:.1}° away from the nominal pose{}",
            p.index,
            p.capture_kind.as_str(),
            offset.shift_mm,
            offset.tilt_deg,
            match misplaced {
                Some((_, tolerance)) => {
                    format!(", beyond the pose tolerance of {}", tolerance.describe())
                }
                None => String::new(),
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
    pose_residuals: &[Result<(PoseResidual, PoseSource), &'static str>],
    t: &Thresholds,
    unit: crate::display_unit::DisplayUnit,
) -> Option<f64> {
    // Per sensor, over the calibration poses that are not outliers: the residual rms, and the
    // residual normalised like the poses' (so sensors close to the poses, which see the
    // platform tolerance most, are not penalised for it).
    let n_sensors = report.sensors.len();
    let mut sums = vec![(0.0f64, 0.0f64, 0usize); n_sensors];
    for (p, r) in report.poses.iter().zip(pose_residuals) {
        let Ok((r, _)) = r else { continue };
        if !enters_fit(p.capture_kind) || p.status == Severity::Fail {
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

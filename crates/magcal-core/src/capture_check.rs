//! Whether a capture is what the step it is filed under says (SPEC §5.1): a baseline (magnet
//! removed) must not carry a magnet's field, and a pose's magnet must be where the step puts
//! it. The one rule the workbench's capture (before and while it captures), `magcal record
//! --session` and `magcal health`'s misplaced-pose finding (after the fact) share
//! ([`pose_offset`], [`PoseTolerance`]).
//!
//! - **Baseline.** The change since the last baseline, rms over the used channels, is compared
//!   with the field the rig's magnet gives at the working volume's edge
//!   ([`volume_edge_signal_rms_counts`]: the weakest place of the volume's boundary and centre,
//!   averaged over orientations) and with what the noise of the two means explains. Above half
//!   the edge field (and above the noise) the magnet is still near the array. The first
//!   baseline has nothing to compare with and is not checked; the poses after it are (a
//!   baseline taken with the magnet near makes them unlocatable).
//! - **Pose.** The magnet is located from the frames (the core [`RawLocator`], warm from the
//!   step's pose and cold over the working volume; the better fix wins) with the nominal
//!   model or the active fit, and its position and direction are compared with the step's
//!   expected pose. Beyond [`PoseTolerance`] (default 10 mm or 10°) the capture does not match.

use nalgebra::Vector3;

use crate::captures::Capture;
use crate::display_unit::DisplayUnit;
use crate::localization::{Fix, LocateError, LocateOptions, RawLocator};
use crate::model::ArrayModel;
use crate::physics::{self, MagnetPose};
use crate::protocol::{Step, StepKind};
use crate::rig::Rig;
use crate::volume::{VolumeShape, WorkingVolume};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CaptureCheckError {
    #[error("pose tolerance: {0}")]
    Tolerance(String),
    #[error("capture check for rig {rig}: {error}")]
    Locate { rig: String, error: LocateError },
}

/// How far a magnet may be from the step's pose and still be taken as placed there.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PoseTolerance {
    pub position_mm: f64,
    pub angle_deg: f64,
}

impl Default for PoseTolerance {
    /// 10 mm or 10° (SPEC §5.1): twenty times the platform tolerance (SPEC §5, 0.5 mm and
    /// 0.5°) and more than the nominal model's own localization error, yet less than one hole
    /// of any fixture's pattern or a wrong orientation (90°).
    fn default() -> Self {
        PoseTolerance {
            position_mm: 10.0,
            angle_deg: 10.0,
        }
    }
}

impl PoseTolerance {
    /// A tolerance from the operator's numbers: both finite and positive.
    pub fn new(position_mm: f64, angle_deg: f64) -> Result<PoseTolerance, CaptureCheckError> {
        if !(position_mm.is_finite() && position_mm > 0.0) {
            return Err(CaptureCheckError::Tolerance(format!(
                "position {position_mm} mm must be a positive number"
            )));
        }
        if !(angle_deg.is_finite() && angle_deg > 0.0 && angle_deg <= 180.0) {
            return Err(CaptureCheckError::Tolerance(format!(
                "angle {angle_deg}° must be a positive number of at most 180"
            )));
        }
        Ok(PoseTolerance {
            position_mm,
            angle_deg,
        })
    }

    /// Whether a magnet `offset` from the expected pose is beyond this tolerance (in position
    /// or in direction).
    pub fn is_exceeded_by(&self, offset: &PoseOffset) -> bool {
        !(offset.shift_mm <= self.position_mm && offset.tilt_deg <= self.angle_deg)
    }

    /// This tolerance, widened to what a model that leaves `relative_residual` of the signal
    /// unexplained can tell at all, [`MODEL_ERROR_FACTOR`] times the larger of two measures of
    /// its own error: a relative field error ε moves a fix by about ε · d in position
    /// (`nearest_sensor_m` = d; the field falls as 1/d³) and ε rad in direction; and the fix's
    /// 3 σ with the residuals taken as noise (`sigma_position_m`, `sigma_direction_rad`, 0 when
    /// unknown), which carries the geometry (a magnet beside a small patch has a poorly held
    /// direction). A fitted model (ε ≈ 1 %) keeps the tolerance; the nominal model of an array
    /// with millimetres of mounting scatter (ε ≈ 20 %) tells one hole of the pattern or a wrong
    /// orientation, not 10 mm. The one rule the capture check and health's misplaced-pose
    /// finding apply.
    pub fn resolvable(
        &self,
        relative_residual: f64,
        nearest_sensor_m: f64,
        sigma_position_m: f64,
        sigma_direction_rad: f64,
    ) -> PoseTolerance {
        let eps = if relative_residual.is_finite() {
            relative_residual.clamp(0.0, 1.0)
        } else {
            1.0
        };
        let d = if nearest_sensor_m.is_finite() {
            nearest_sensor_m.max(0.0)
        } else {
            0.0
        };
        let finite = |v: f64| if v.is_finite() { v.max(0.0) } else { 0.0 };
        // The residual σ of a position is no guide: the model's errors are correlated over
        // the sensors near the magnet, and ε · d already measures them.
        let _ = sigma_position_m;
        let position_m = eps * d;
        let angle_rad = eps.max(3.0 * finite(sigma_direction_rad));
        PoseTolerance {
            position_mm: self.position_mm.max(MODEL_ERROR_FACTOR * position_m * 1e3),
            angle_deg: self
                .angle_deg
                .max((MODEL_ERROR_FACTOR * angle_rad).to_degrees()),
        }
    }

    /// "10 mm or 10°".
    pub fn describe(&self) -> String {
        format!("{} mm or {}°", trim(self.position_mm), trim(self.angle_deg))
    }
}

/// How many times its own error ([`PoseTolerance::resolvable`]) a model may place a magnet
/// off. Measured with the nominal model on the simulator's arrays: on the 32-sensor ring (paper
/// protocol; 6 mm and 4° of mounting scatter, 10 % gains) fixes stay within 1.3 ε d and 1.6 ε;
/// on the 4 × 4 patch (1.5 mm, 4°, 10 %; a cylinder magnet at 20–60 mm) within 2.4 ε d and
/// 1.6 × 3 σ in direction. So the nominal model of the ring tells a magnet one hole (60 mm)
/// away only near the sensors; a fit tells 10 mm everywhere.
pub const MODEL_ERROR_FACTOR: f64 = 3.0;

/// The distance from `point_m` to the nearest sensor of `model` with a used channel.
pub fn nearest_sensor_m(model: &ArrayModel, point_m: &Vector3<f64>) -> f64 {
    model
        .sensors
        .iter()
        .enumerate()
        .filter(|(i, _)| (0..3).any(|a| model.is_channel_used(3 * i + a)))
        .map(|(_, s)| (s.position_m - point_m).norm())
        .fold(f64::INFINITY, f64::min)
}

fn trim(v: f64) -> String {
    let s = format!("{v:.2}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// How far a located magnet is from where it was expected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseOffset {
    pub shift_mm: f64,
    pub tilt_deg: f64,
}

/// The offset of `located` from `expected` (the expected moment's pose,
/// [`ArrayModel::expected_pose`]): distance in mm and angle between the directions in degrees.
/// The one definition the capture check and health's misplaced-pose finding use.
pub fn pose_offset(located: &MagnetPose, expected: &MagnetPose) -> PoseOffset {
    PoseOffset {
        shift_mm: (located.position_m - expected.position_m).norm() * 1e3,
        tilt_deg: physics::angle_between(&located.direction, &expected.direction).to_degrees(),
    }
}

/// "(12.0, 100.0, -60.0) mm".
pub fn format_position_mm(p: &Vector3<f64>) -> String {
    let r = |v: f64| v * 1e3 + 0.0;
    format!("({:.1}, {:.1}, {:.1}) mm", r(p.x), r(p.y), r(p.z))
}

/// "(0.00, 1.00, 0.00)".
pub fn format_direction(d: &Vector3<f64>) -> String {
    let r = |v: f64| (v * 100.0).round() / 100.0 + 0.0;
    format!("({:.2}, {:.2}, {:.2})", r(d.x), r(d.y), r(d.z))
}

/// What the check says about a capture.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// The frames are what the step says; the message gives the figures.
    Matches(String),
    /// They are not: the capture waits (the workbench) or is refused (`magcal record`) unless
    /// the operator captures anyway.
    Mismatch(String),
    /// The check cannot tell (no baseline yet, a step without a pose); the capture goes on.
    NotChecked(String),
}

impl Verdict {
    pub fn message(&self) -> &str {
        match self {
            Verdict::Matches(m) | Verdict::Mismatch(m) | Verdict::NotChecked(m) => m,
        }
    }

    pub fn is_mismatch(&self) -> bool {
        matches!(self, Verdict::Mismatch(_))
    }
}

/// Where the frames put the magnet (pose steps).
#[derive(Debug, Clone, PartialEq)]
pub struct Located {
    pub pose: MagnetPose,
    pub offset: PoseOffset,
    /// The localization explained the signal (SPEC §7's convergence test).
    pub converged: bool,
    /// Residual rms / signal rms of the fix.
    pub relative_residual: f64,
}

/// The figures of a baseline check (counts).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaselineFigures {
    /// Rms over the used channels of this baseline minus the last one.
    pub change_rms_counts: f64,
    /// The rig's magnet at the working volume's edge ([`volume_edge_signal_rms_counts`]).
    pub edge_signal_rms_counts: f64,
    /// What the noise of the two means gives at most ([`NOISE_SIGMAS`] of its rms).
    pub noise_limit_counts: f64,
    /// Above this the baseline does not match: the larger of half the edge signal and the
    /// noise limit.
    pub limit_counts: f64,
}

/// The outcome of one check.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckResult {
    pub verdict: Verdict,
    pub located: Option<Located>,
    pub baseline: Option<BaselineFigures>,
}

impl CheckResult {
    fn not_checked(reason: impl Into<String>) -> CheckResult {
        CheckResult {
            verdict: Verdict::NotChecked(reason.into()),
            located: None,
            baseline: None,
        }
    }
}

/// A change this many times the rms noise of a difference of two means is not noise.
pub const NOISE_SIGMAS: f64 = 6.0;

/// A baseline is refused above this fraction of the magnet's field at the volume's edge: the
/// edge figure is averaged over orientations, and a magnet in its weakest orientation there
/// gives less.
pub const EDGE_SIGNAL_FRACTION: f64 = 0.5;

/// Frames being checked: the mean of some frames and, when known, each channel's spread.
#[derive(Debug, Clone, Copy)]
pub struct Reading<'a> {
    pub mean_counts: &'a [f64],
    /// Per-channel standard deviation of one frame (counts).
    pub std_counts: Option<&'a [f64]>,
    /// Frames averaged into `mean_counts`.
    pub frames: u32,
}

impl<'a> Reading<'a> {
    pub fn of_capture(capture: &'a Capture) -> Reading<'a> {
        Reading {
            mean_counts: &capture.mean_counts,
            std_counts: capture.std_counts.as_deref(),
            frames: capture.n_frames,
        }
    }
}

/// The rms over `model`'s used channels of the signal the rig's magnet gives at the weakest
/// place of the working volume's boundary (or its centre), averaged over orientations: the
/// least a magnet left in the volume shows. The boundary is sampled along the 26 directions of
/// the volume's own axes, their diagonals and face diagonals.
pub fn volume_edge_signal_rms_counts(model: &ArrayModel, volume: &WorkingVolume) -> f64 {
    let h = volume.half_extents_m;
    let mut points = vec![volume.centre_m];
    for ix in -1i32..=1 {
        for iy in -1i32..=1 {
            for iz in -1i32..=1 {
                if ix == 0 && iy == 0 && iz == 0 {
                    continue;
                }
                let u = Vector3::new(f64::from(ix), f64::from(iy), f64::from(iz));
                // Where the ray along u (in half-extent units) leaves the shape.
                let t = match volume.shape {
                    VolumeShape::Box => 1.0,
                    VolumeShape::Cylinder => {
                        let radial = u.x.hypot(u.y);
                        let a = if radial > 0.0 {
                            1.0 / radial
                        } else {
                            f64::INFINITY
                        };
                        let b = if u.z != 0.0 {
                            1.0 / u.z.abs()
                        } else {
                            f64::INFINITY
                        };
                        a.min(b)
                    }
                    VolumeShape::Ellipsoid => 1.0 / u.norm(),
                };
                let local = (t * u).component_mul(&h);
                points.push(volume.centre_m + volume.world_from_volume * local);
            }
        }
    }
    let used: Vec<usize> = (0..model.channel_count())
        .filter(|&c| model.is_channel_used(c))
        .collect();
    if used.is_empty() {
        return 0.0;
    }
    let axes: [Vector3<f64>; 3] = [0, 1, 2].map(|i| volume.world_from_volume.column(i).into());
    points
        .iter()
        .filter_map(|p| {
            // Σ over three orthogonal moments of |signal|² does not depend on which three.
            let mut sum_sq = 0.0;
            for axis in &axes {
                let signal = model.predict_signal_counts(&MagnetPose::new(*p, *axis));
                sum_sq += used.iter().map(|&c| signal[c] * signal[c]).sum::<f64>();
            }
            let rms = (sum_sq / (3.0 * used.len() as f64)).sqrt();
            rms.is_finite().then_some(rms)
        })
        .min_by(f64::total_cmp)
        .unwrap_or(0.0)
}

/// The check prepared for one rig and model (its locator's grid is built once).
#[derive(Debug, Clone)]
pub struct CaptureChecker {
    model: ArrayModel,
    rig: Rig,
    unit: DisplayUnit,
    locator: RawLocator,
    edge_signal_rms_counts: f64,
    tolerance: PoseTolerance,
    /// "the nominal model" or "fit 3": which model located the magnet (for the messages).
    model_name: String,
}

impl CaptureChecker {
    /// A check with `model` (the rig's nominal one, [`ArrayModel::nominal`], or the active
    /// fit's, in the rig's sensor order) over `volume` ([`crate::volume::resolve`]'s).
    pub fn new(
        rig: &Rig,
        model: &ArrayModel,
        volume: &WorkingVolume,
        tolerance: PoseTolerance,
        model_name: &str,
    ) -> Result<CaptureChecker, CaptureCheckError> {
        let options = LocateOptions {
            working_volume: Some(*volume),
            ..LocateOptions::default()
        };
        let locator = RawLocator::new(model, &options, Some(rig.readout)).map_err(|error| {
            CaptureCheckError::Locate {
                rig: rig.name.clone(),
                error,
            }
        })?;
        Ok(CaptureChecker {
            model: model.clone(),
            rig: rig.clone(),
            unit: DisplayUnit::of_rig(rig),
            locator,
            edge_signal_rms_counts: volume_edge_signal_rms_counts(model, volume),
            tolerance,
            model_name: model_name.to_string(),
        })
    }

    /// The check a session's steps get: the nominal model of `rig` over its working volume
    /// (its `[volume]`, or the one derived from its layout and the protocol's poses), or the
    /// active fit's model when `fit` gives one whose sensors are the rig's, in its order.
    pub fn for_rig(
        rig: &Rig,
        steps: &[Step],
        fit: Option<(&crate::bundle::CalibrationBundle, &str)>,
        tolerance: PoseTolerance,
    ) -> Result<CaptureChecker, CaptureCheckError> {
        let poses: Vec<Vector3<f64>> = steps
            .iter()
            .filter(|s| s.kind == StepKind::Pose)
            .filter_map(|s| s.pose.map(|p| p.position_m))
            .collect();
        if let Some((bundle, name)) = fit
            && bundle.sensor_ids() == rig.sensor_ids()
        {
            let (volume, _) = bundle.working_volume(Some(rig));
            return CaptureChecker::new(rig, &bundle.to_array_model(), &volume, tolerance, name);
        }
        let (volume, _) = rig.working_volume(&poses);
        CaptureChecker::new(
            rig,
            &ArrayModel::nominal(rig),
            &volume,
            tolerance,
            "the nominal model",
        )
    }

    pub fn tolerance(&self) -> PoseTolerance {
        self.tolerance
    }

    pub fn set_tolerance(&mut self, tolerance: PoseTolerance) {
        self.tolerance = tolerance;
    }

    pub fn edge_signal_rms_counts(&self) -> f64 {
        self.edge_signal_rms_counts
    }

    /// Checks `reading` against `step` (number `step_index`, from 0), with the latest
    /// baseline captured before it (`None`: none yet).
    pub fn check_step(
        &mut self,
        step: &Step,
        step_index: usize,
        reading: &Reading,
        last_baseline: Option<&Capture>,
    ) -> CheckResult {
        let name = format!("step {} ({})", step_index + 1, step.label);
        match (step.kind, step.pose) {
            (StepKind::Baseline, _) => self.check_baseline(&name, reading, last_baseline),
            (_, Some(pose)) => match last_baseline {
                Some(b) => self.check_pose(&name, &pose, reading, &b.mean_counts),
                None => CheckResult::not_checked(format!(
                    "{name} not checked: no baseline yet to take the magnet's field from"
                )),
            },
            (_, None) => CheckResult::not_checked(format!("{name} has no pose to check")),
        }
    }

    /// The used channels whose reading is not at a rail.
    fn usable(&self, counts: &[f64], c: usize) -> bool {
        self.model.is_channel_used(c)
            && counts
                .get(c)
                .is_some_and(|v| v.is_finite() && !self.rig.readout.is_at_rail(*v))
    }

    /// A baseline against the last one (see the module docs).
    pub fn check_baseline(
        &self,
        name: &str,
        reading: &Reading,
        last: Option<&Capture>,
    ) -> CheckResult {
        let n = self.model.channel_count();
        let Some(last) = last.filter(|l| l.mean_counts.len() == n) else {
            return CheckResult::not_checked(format!(
                "{name} not checked: no earlier baseline to compare it with"
            ));
        };
        if reading.mean_counts.len() != n {
            return CheckResult::not_checked(format!(
                "{name} not checked: {} channels, the rig has {n}",
                reading.mean_counts.len()
            ));
        }
        let channels: Vec<usize> = (0..n)
            .filter(|&c| self.usable(reading.mean_counts, c) && self.usable(&last.mean_counts, c))
            .collect();
        if channels.is_empty() {
            return CheckResult::not_checked(format!("{name} not checked: no usable channel"));
        }
        let rms = |f: &dyn Fn(usize) -> f64| {
            (channels.iter().map(|&c| f(c).powi(2)).sum::<f64>() / channels.len() as f64).sqrt()
        };
        let change = rms(&|c| reading.mean_counts[c] - last.mean_counts[c]);
        // One frame's noise per channel: this reading's spread, else the last baseline's.
        let spread = |c: usize| {
            let own = reading.std_counts.and_then(|s| s.get(c)).copied();
            let before = last.std_counts.as_ref().and_then(|s| s.get(c)).copied();
            own.or(before).filter(|s| s.is_finite()).unwrap_or(0.0)
        };
        let means = 1.0 / f64::from(reading.frames.max(1)) + 1.0 / f64::from(last.n_frames.max(1));
        let noise_limit = NOISE_SIGMAS * rms(&spread) * means.sqrt();
        let edge = self.edge_signal_rms_counts;
        let limit = (EDGE_SIGNAL_FRACTION * edge).max(noise_limit);
        let figures = BaselineFigures {
            change_rms_counts: change,
            edge_signal_rms_counts: edge,
            noise_limit_counts: noise_limit,
            limit_counts: limit,
        };
        let f = |v: f64| self.unit.format(v, 1);
        let verdict = if change > limit {
            Verdict::Mismatch(format!(
                "{name}: the field is {} rms above the last baseline; the magnet at the working \
                 volume's edge would give {} (refused above {}, the noise alone gives up to {}): \
                 is the magnet still near the array?",
                f(change),
                f(edge),
                f(limit),
                f(noise_limit)
            ))
        } else {
            Verdict::Matches(format!(
                "{name}: the field is {} rms from the last baseline (limit {}): no magnet seen",
                f(change),
                f(limit)
            ))
        };
        CheckResult {
            verdict,
            located: None,
            baseline: Some(figures),
        }
    }

    /// A pose: locate the magnet in `reading` minus `offsets_counts` and compare it with the
    /// step's `holder` pose (see the module docs).
    pub fn check_pose(
        &mut self,
        name: &str,
        holder: &MagnetPose,
        reading: &Reading,
        offsets_counts: &[f64],
    ) -> CheckResult {
        let expected = self.model.expected_pose(holder);
        let warm = self
            .locator
            .locate(reading.mean_counts, offsets_counts, Some(&expected));
        let warm_fix = match warm {
            Ok(f) => f.fix,
            Err(e) => {
                return CheckResult::not_checked(format!("{name} not checked: {e}"));
            }
        };
        let early_accept = self
            .locator
            .locator()
            .options()
            .early_accept_relative_residual;
        let operator_tolerance = self.tolerance;
        let good_enough = |fix: &Fix| {
            fix.converged
                && fix.relative_residual() <= early_accept
                && !operator_tolerance.is_exceeded_by(&pose_offset(&fix.pose, &expected))
        };
        let fix = if good_enough(&warm_fix) {
            warm_fix
        } else {
            // The warm start may have settled near the step's pose while the magnet is
            // elsewhere: a cold start over the whole volume decides.
            match self
                .locator
                .locate(reading.mean_counts, offsets_counts, None)
            {
                Ok(cold) if better(&cold.fix, &warm_fix) => cold.fix,
                _ => warm_fix,
            }
        };
        let offset = pose_offset(&fix.pose, &expected);
        let tolerance = self.tolerance.resolvable(
            fix.relative_residual(),
            nearest_sensor_m(&self.model, &fix.pose.position_m),
            fix.sigma_position_m.norm(),
            fix.sigma_direction_rad,
        );
        // Said when the model cannot hold the magnet to the operator's tolerance.
        let widened = if tolerance == self.tolerance {
            String::new()
        } else {
            format!(
                "; {} leaves {:.0} % of the signal unexplained and tells only {} here: a fit \
                 checks closer",
                self.model_name,
                100.0 * fix.relative_residual(),
                tolerance.describe()
            )
        };
        let located = Located {
            pose: fix.pose,
            offset,
            converged: fix.converged,
            relative_residual: fix.relative_residual(),
        };
        let step_at = format!(
            "{name}: {}, direction {}",
            format_position_mm(&expected.position_m),
            format_direction(&expected.direction)
        );
        let verdict = if !fix.converged || !fix.relative_residual().is_finite() {
            Verdict::Mismatch(format!(
                "the frames do not look like the magnet anywhere in the working volume \
                 ({} explains only {:.0} % of the signal of {} rms), not like {step_at}: is the \
                 magnet in place, and was the last baseline taken with it away?",
                self.model_name,
                (100.0 * (1.0 - fix.relative_residual())).clamp(0.0, 100.0),
                self.unit.format(fix.signal_rms_counts, 1),
            ))
        } else if tolerance.is_exceeded_by(&offset) {
            Verdict::Mismatch(format!(
                "this looks like the magnet at {}, direction {}, not at {step_at} ({:.1} mm and \
                 {:.1}° away, beyond the tolerance of {}; located with {}{widened})",
                format_position_mm(&fix.pose.position_m),
                format_direction(&fix.pose.direction),
                offset.shift_mm,
                offset.tilt_deg,
                self.tolerance.describe(),
                self.model_name
            ))
        } else {
            Verdict::Matches(format!(
                "the magnet is {:.1} mm and {:.1}° from {name}'s pose (tolerance {}; located with \
                 {}{widened})",
                offset.shift_mm,
                offset.tilt_deg,
                self.tolerance.describe(),
                self.model_name
            ))
        };
        CheckResult {
            verdict,
            located: Some(located),
            baseline: None,
        }
    }
}

impl CaptureChecker {
    /// The check for `session`'s steps ([`CaptureChecker::for_rig`]): with its active fit
    /// ("fit N") when it has one, else the nominal model. The workbench and `magcal record`
    /// build it here.
    pub fn for_session(
        session: &crate::session::Session,
        tolerance: PoseTolerance,
    ) -> Result<CaptureChecker, CaptureCheckError> {
        // A fit that cannot be read leaves the nominal model: the check still runs.
        let active = session.active_fit().ok().flatten();
        let name = active.as_ref().map(|(r, _)| format!("fit {}", r.id));
        let fit = active
            .as_ref()
            .zip(name.as_deref())
            .map(|((_, bundle), name)| (bundle, name));
        CaptureChecker::for_rig(&session.rig, &session.protocol.steps, fit, tolerance)
    }

    /// `reading` checked against step `step` (from 0) of `session`, with the session's latest
    /// baseline ([`session_last_baseline`]).
    pub fn check_session_step(
        &mut self,
        session: &crate::session::Session,
        step: usize,
        reading: &Reading,
    ) -> CheckResult {
        let Some(s) = session.protocol.steps.get(step) else {
            return CheckResult::not_checked(format!(
                "step {} not checked: the protocol has {} steps",
                step + 1,
                session.protocol.steps.len()
            ));
        };
        let baseline = session_last_baseline(session);
        self.check_step(s, step, reading, baseline.as_ref())
    }
}

/// The baseline a new capture of `session` is compared with: its latest effective baseline
/// (by capture time; in file order without times).
pub fn session_last_baseline(session: &crate::session::Session) -> Option<Capture> {
    let captures = session.effective_captures();
    let baselines: Vec<&Capture> = captures.baselines().collect();
    if baselines.iter().all(|c| c.t_s.is_some()) {
        baselines
            .into_iter()
            .max_by(|a, b| a.t_s.unwrap_or(0.0).total_cmp(&b.t_s.unwrap_or(0.0)))
            .cloned()
    } else {
        baselines.last().copied().cloned()
    }
}

/// Whether fix `a` is the better explanation: converged over not, then the lower residual.
fn better(a: &Fix, b: &Fix) -> bool {
    match (a.converged, b.converged) {
        (true, false) => true,
        (false, true) => false,
        _ => a.residual_rms_counts < b.residual_rms_counts,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::Protocol;
    use crate::simulator::{SimConfig, VirtualRig};

    fn load_rig(name: &str) -> Rig {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../assets/rigs")
            .join(name);
        Rig::load_or_default(Some(&path)).unwrap()
    }

    fn load_protocol(name: &str) -> Protocol {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../assets/protocols")
            .join(name);
        Protocol::load(&path).unwrap()
    }

    /// A rig, its protocol and a virtual rig of it; the first baseline captured.
    struct Bench {
        rig: Rig,
        protocol: Protocol,
        sim: VirtualRig,
        checker: CaptureChecker,
        baseline: Capture,
    }

    fn bench(rig: Rig, protocol: Protocol, config: SimConfig) -> Bench {
        let mut sim = VirtualRig::new(rig.clone(), config);
        sim.place_magnet(None);
        let frames = protocol.baseline_frames;
        let baseline = sim.capture(StepKind::Baseline, None, frames);
        let checker =
            CaptureChecker::for_rig(&rig, &protocol.steps, None, PoseTolerance::default()).unwrap();
        Bench {
            rig,
            protocol,
            sim,
            checker,
            baseline,
        }
    }

    fn first(protocol: &Protocol, kind: StepKind) -> usize {
        protocol.steps.iter().position(|s| s.kind == kind).unwrap()
    }

    /// A second baseline step (after the first one), or the first when there is only one.
    fn later_baseline(protocol: &Protocol) -> usize {
        protocol
            .steps
            .iter()
            .enumerate()
            .filter(|(_, s)| s.kind == StepKind::Baseline)
            .map(|(i, _)| i)
            .nth(1)
            .unwrap_or(0)
    }

    fn baseline_checks(mut b: Bench) {
        let i = later_baseline(&b.protocol);
        let step = b.protocol.steps[i].clone();
        // The magnet away: a real baseline matches.
        let again = b.sim.capture(StepKind::Baseline, None, step.frames);
        let r = b
            .checker
            .check_step(&step, i, &Reading::of_capture(&again), Some(&b.baseline));
        assert!(matches!(r.verdict, Verdict::Matches(_)), "{:?}", r.verdict);
        let fig = r.baseline.unwrap();
        assert!(fig.change_rms_counts < fig.limit_counts, "{fig:?}");
        // The magnet left at the farthest calibration pose from the sensors: refused, with the
        // figures in the message.
        let far = b
            .protocol
            .steps
            .iter()
            .filter_map(|s| s.pose)
            .max_by(|p, q| {
                let d = |p: &MagnetPose| {
                    b.rig
                        .sensors
                        .iter()
                        .map(|s| (s.position_m - p.position_m).norm())
                        .fold(f64::INFINITY, f64::min)
                };
                d(p).total_cmp(&d(q))
            })
            .unwrap();
        b.sim.place_magnet(Some(far));
        let near = b.sim.capture(StepKind::Baseline, None, step.frames);
        let r = b
            .checker
            .check_step(&step, i, &Reading::of_capture(&near), Some(&b.baseline));
        let Verdict::Mismatch(message) = &r.verdict else {
            panic!("{:?}", r.verdict);
        };
        let fig = r.baseline.unwrap();
        assert!(fig.change_rms_counts > fig.limit_counts, "{fig:?}");
        assert!(fig.edge_signal_rms_counts > 0.0, "{fig:?}");
        assert!(
            message.contains("above the last baseline")
                && message.contains("working volume's edge")
                && message.contains("still near the array"),
            "{message}"
        );
        // The first baseline has nothing to compare with.
        let r = b
            .checker
            .check_step(&step, i, &Reading::of_capture(&near), None);
        assert!(
            matches!(r.verdict, Verdict::NotChecked(_)),
            "{:?}",
            r.verdict
        );
    }

    fn pose_checks(mut b: Bench) {
        // Every pose of the protocol at its place (with the platform's scatter) matches, with
        // the nominal model (no fit yet).
        for (k, step) in b.protocol.steps.clone().iter().enumerate() {
            let Some(pose) = step.pose else { continue };
            b.sim.place_magnet(Some(pose));
            let at = b.sim.capture(step.kind, Some(pose), step.frames);
            let r = b
                .checker
                .check_step(step, k, &Reading::of_capture(&at), Some(&b.baseline));
            assert!(matches!(r.verdict, Verdict::Matches(_)), "{:?}", r.verdict);
        }
        let i = first(&b.protocol, StepKind::Pose);
        let step = b.protocol.steps[i].clone();
        let pose = step.pose.unwrap();
        b.sim.place_magnet(Some(pose));
        let at = b.sim.capture(StepKind::Pose, Some(pose), step.frames);
        // At the protocol's pose farthest from the step's (the nominal model cannot hold a
        // magnet to 10 mm everywhere, see `MODEL_ERROR_FACTOR`): refused, naming where it is.
        let other = b
            .protocol
            .steps
            .iter()
            .filter_map(|s| s.pose)
            .max_by(|p, q| {
                let d = |x: &MagnetPose| (x.position_m - pose.position_m).norm();
                d(p).total_cmp(&d(q))
            })
            .unwrap();
        b.sim.place_magnet(Some(other));
        let elsewhere = b.sim.capture(StepKind::Pose, Some(pose), step.frames);
        let r = b.checker.check_step(
            &step,
            i,
            &Reading::of_capture(&elsewhere),
            Some(&b.baseline),
        );
        let Verdict::Mismatch(message) = &r.verdict else {
            panic!("{:?}", r.verdict);
        };
        let located = r.located.unwrap();
        // Located where the magnet is (to the nominal model's error), far from the step's pose.
        assert!(
            (located.pose.position_m - other.position_m).norm()
                < 0.2 * (other.position_m - pose.position_m).norm(),
            "located at {:?}, the magnet is at {:?}",
            located.pose.position_m,
            other.position_m
        );
        assert!(
            message.starts_with("this looks like the magnet at ("),
            "{message}"
        );
        assert!(
            message.contains(&format_position_mm(&located.pose.position_m))
                && message.contains(&format!("not at step {} ({})", i + 1, step.label)),
            "{message}"
        );
        // The right place, the orientation turned by 90°: refused too.
        let turned = b
            .protocol
            .steps
            .iter()
            .filter_map(|s| s.pose)
            .find(|p| {
                (p.position_m - pose.position_m).norm() < 1e-9
                    && physics::angle_between(&p.direction, &pose.direction) > 1.0
            })
            .unwrap();
        b.sim.place_magnet(Some(turned));
        let wrong_way = b.sim.capture(StepKind::Pose, Some(pose), step.frames);
        let r = b.checker.check_step(
            &step,
            i,
            &Reading::of_capture(&wrong_way),
            Some(&b.baseline),
        );
        assert!(r.verdict.is_mismatch(), "{:?}", r.verdict);
        assert!(r.located.unwrap().offset.tilt_deg > 45.0);
        // The magnet removed at a pose step: refused (nothing to locate).
        b.sim.place_magnet(None);
        let empty = b.sim.capture(StepKind::Pose, Some(pose), step.frames);
        let r = b
            .checker
            .check_step(&step, i, &Reading::of_capture(&empty), Some(&b.baseline));
        assert!(r.verdict.is_mismatch(), "{:?}", r.verdict);
        // No baseline yet: not checked.
        let r = b
            .checker
            .check_step(&step, i, &Reading::of_capture(&at), None);
        assert!(
            matches!(r.verdict, Verdict::NotChecked(_)),
            "{:?}",
            r.verdict
        );
    }

    #[test]
    fn a_baseline_with_the_magnet_near_is_refused_on_the_ring() {
        baseline_checks(ring());
    }

    #[test]
    fn a_baseline_with_the_magnet_near_is_refused_on_the_patch() {
        baseline_checks(patch());
    }

    #[test]
    fn a_pose_is_checked_against_its_step_on_the_ring() {
        pose_checks(ring());
    }

    #[test]
    fn a_pose_is_checked_against_its_step_on_the_patch() {
        pose_checks(patch());
    }

    /// The built-in 32-sensor ring with the paper protocol, the simulator's default scatter.
    fn ring() -> Bench {
        bench(
            Rig::default_rig(),
            Protocol::default_protocol(),
            SimConfig::default(),
        )
    }

    /// The 4 × 4 µT patch (a plane, a cylinder magnet at 20–60 mm) with its protocol; its chips
    /// are placed by a PCB, 1.5 mm per axis as the cylinder test has them.
    fn patch() -> Bench {
        bench(
            load_rig("patch-4x4-ut.toml"),
            load_protocol("patch-20-60mm.toml"),
            SimConfig {
                position_sigma_m: 0.0015,
                ..SimConfig::default()
            },
        )
    }

    #[test]
    fn the_tolerance_is_the_one_rule_for_position_and_angle() {
        let t = PoseTolerance::default();
        assert_eq!(t.describe(), "10 mm or 10°");
        let ok = PoseOffset {
            shift_mm: 9.9,
            tilt_deg: 9.9,
        };
        assert!(!t.is_exceeded_by(&ok));
        assert!(t.is_exceeded_by(&PoseOffset {
            shift_mm: 10.1,
            ..ok
        }));
        assert!(t.is_exceeded_by(&PoseOffset {
            tilt_deg: 10.1,
            ..ok
        }));
        assert!(t.is_exceeded_by(&PoseOffset {
            shift_mm: f64::NAN,
            ..ok
        }));
        assert!(PoseTolerance::new(0.0, 10.0).is_err());
        assert!(PoseTolerance::new(5.0, f64::NAN).is_err());
        assert_eq!(
            PoseTolerance::new(2.5, 3.0).unwrap().describe(),
            "2.5 mm or 3°"
        );
        let a = MagnetPose::new(Vector3::new(0.0, 0.1, 0.0), Vector3::x());
        let b = MagnetPose::new(Vector3::new(0.003, 0.1, 0.004), Vector3::y());
        let o = pose_offset(&a, &b);
        assert!((o.shift_mm - 5.0).abs() < 1e-9 && (o.tilt_deg - 90.0).abs() < 1e-9);
    }
}

//! Evaluation of a calibration (SPEC §8): locate captured poses from a cold start with the
//! nominal parameters (before) and the calibrated ones (after) and compare with the nominal
//! poses; leave-one-height-out cross-validation; a Cramér–Rao map of the working volume.
//!
//! - **Which captures.** Two sets ([`EvaluationSet`]): the `test` rows (held-out poses, the
//!   honest test) and the calibration `pose` rows (optimistic: the fit has seen them).
//!   [`evaluate_set`] evaluates one, [`evaluate_sets`] every set the file has, and [`evaluate`]
//!   the headline set: held out when the file has `test` rows, else the calibration poses.
//!   Rows without a nominal pose are skipped. [`Evaluation::set`] says which.
//! - **Offsets.** [`OffsetPolicy::FileBaselineWhenPresent`] (the `locate` semantics) subtracts
//!   the file's baselines when it has any (interpolated in time between them for each
//!   capture, [`crate::drift`]), else the model's own offsets; [`OffsetPolicy::ModelOffsets`]
//!   always uses the model's.
//! - **Errors.** Position error = fix − nominal, per axis in mm. Direction error = the angle
//!   between the fitted and nominal directions (the nominal direction of the magnet's moment:
//!   the row's holder axis turned by the model's calibrated magnet axis, SPEC §6.1); the per-axis direction error on axis k is
//!   asin(|ĥₖ − hₖ|) in degrees (the component difference of the two unit vectors read as an
//!   angle: for a small tilt it is the tilt's share seen along that axis, and it is defined for
//!   every direction, unlike the angle of a projection).
//! - **Summary.** Mean absolute error per axis (the paper's table), mean and max 3-D error, over
//!   every located point; points whose fix did not converge are included and counted.

use std::ops::ControlFlow;

use nalgebra::Vector3;

use crate::calibration::{self, CalibrationError, CalibrationInput, FitOptions, FitProgress};
use crate::captures::{Capture, CaptureSet};
use crate::drift::OffsetTrack;
use crate::localization::{self, Fix, LocateError, LocateOptions, RawLocator, WorkingVolume};
use crate::model::ArrayModel;
use crate::physics::{MagnetPose, angle_between};
use crate::protocol::StepKind;
use crate::rig::{Readout, Rig};

#[derive(Debug, thiserror::Error)]
pub enum EvaluationError {
    #[error("the {which} model has {model} sensors but the captures have {captures}")]
    SensorCountMismatch {
        which: String,
        model: usize,
        captures: usize,
    },
    #[error("no test or pose capture with a nominal magnet pose to evaluate on")]
    NoPoses,
    #[error("no {0} with a nominal magnet pose to evaluate on")]
    EmptySet(EvaluationSet),
    #[error("the file's baseline has {got} values, expected {expected}")]
    BaselineLength { expected: usize, got: usize },
    // The cause is in the message, so it is not also a `source` (a field named so would be):
    // `{:#}` would print it twice.
    #[error("{which} model: {error}")]
    Locate { which: String, error: LocateError },
    #[error(
        "no pose located: none of the {captures} captures could be located with either model \
         (first: capture {first_capture}: {first_message})"
    )]
    NothingLocated {
        captures: usize,
        /// 1-based index into `CaptureSet::captures`.
        first_capture: usize,
        first_message: String,
    },
    #[error(
        "aligned error: {points} located poses, at least 3 not on one line are needed to find \
         the rigid motion that aligns them"
    )]
    TooFewToAlign { points: usize },
    #[error("cross-validation: at least 2 calibration heights are needed, found {0}")]
    TooFewHeights(usize),
    #[error(
        "cross-validation: a freehand recording has no heights to leave out (its held-out test \
         captures are the check)"
    )]
    Freehand,
    #[error(
        "cross-validation: the calibration input has {input} poses but the captures have {captures} pose rows"
    )]
    InputMismatch { input: usize, captures: usize },
    #[error("cross-validation, fold without height {height_m} m: {error}")]
    Calibration {
        height_m: f64,
        error: CalibrationError,
    },
}

/// Which captures were evaluated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EvaluationSet {
    /// The calibration `pose` rows: optimistic, the fit has seen them.
    CalibrationPoses,
    /// The `test` rows: poses the calibration has not seen.
    HeldOut,
}

impl EvaluationSet {
    pub const ALL: [EvaluationSet; 2] = [EvaluationSet::CalibrationPoses, EvaluationSet::HeldOut];

    /// The capture kind the set is made of.
    pub fn kind(self) -> StepKind {
        match self {
            EvaluationSet::CalibrationPoses => StepKind::Pose,
            EvaluationSet::HeldOut => StepKind::Test,
        }
    }

    /// The set with its caveat, as the table's heading says it.
    pub fn describe(self) -> &'static str {
        match self {
            EvaluationSet::HeldOut => "held-out test poses",
            EvaluationSet::CalibrationPoses => {
                "calibration poses (optimistic, the fit has seen them; the fixture's placement \
                 scatter is in the error)"
            }
        }
    }

    /// The set's title and what to make of its figures, as the error maps and the report head
    /// its table. Calibration poses are measured against their nominal places, so with a
    /// fixture good to 1 mm their errors stay near 1 mm however good the calibration is.
    pub fn heading(self) -> (&'static str, &'static str) {
        match self {
            EvaluationSet::HeldOut => (
                "Held-out test captures",
                "test poses captured in a second pass; the fit has not seen them",
            ),
            EvaluationSet::CalibrationPoses => (
                "Calibration poses",
                "optimistic, the fit has seen these poses; measured against their nominal \
                 places, so the fixture's own placement scatter is in the error",
            ),
        }
    }
}

impl std::fmt::Display for EvaluationSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            EvaluationSet::CalibrationPoses => "calibration pose",
            EvaluationSet::HeldOut => "held-out test capture",
        })
    }
}

/// Where the offsets subtracted from raw counts come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OffsetPolicy {
    /// The file's baseline when it has one, else the model's offsets (`magcal locate`).
    #[default]
    FileBaselineWhenPresent,
    /// Always the model's offsets.
    ModelOffsets,
}

/// The offsets actually used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OffsetSource {
    FileBaseline,
    Model,
}

impl OffsetSource {
    pub fn describe(self) -> &'static str {
        match self {
            OffsetSource::FileBaseline => "offsets from the file's baselines",
            OffsetSource::Model => "offsets from the model",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EvaluateOptions {
    pub offsets: OffsetPolicy,
    pub locate: LocateOptions,
    /// The captures' ADC: readings at its rails are left out of each fix (see
    /// [`RawLocator`]); `None` uses every reading.
    pub readout: Option<Readout>,
}

impl EvaluationError {
    /// Names `rig` in a working-volume error ([`LocateError::for_rig`]).
    pub fn for_rig(self, rig: &str) -> EvaluationError {
        match self {
            EvaluationError::Locate { which, error } => EvaluationError::Locate {
                which,
                error: error.for_rig(rig),
            },
            other => other,
        }
    }
}

impl EvaluateOptions {
    /// The defaults, with the rails of `rig`'s ADC.
    pub fn for_rig(rig: &Rig) -> EvaluateOptions {
        EvaluateOptions {
            readout: Some(rig.readout),
            ..EvaluateOptions::default()
        }
    }

    /// [`EvaluateOptions::for_rig`] searching `bundle`'s working volume
    /// ([`CalibrationBundle::working_volume`]: recorded, the rig's, or derived), so every
    /// model evaluated with it (before and after) is located over the same region.
    pub fn for_bundle(rig: &Rig, bundle: &crate::bundle::CalibrationBundle) -> EvaluateOptions {
        EvaluateOptions::for_rig(rig).with_volume(bundle.working_volume(Some(rig)).0)
    }

    /// These options with the cold start over `volume`.
    pub fn with_volume(mut self, volume: WorkingVolume) -> EvaluateOptions {
        self.locate.working_volume = Some(volume);
        self
    }
}

/// The offsets subtracted from each capture's raw counts.
#[derive(Debug, Clone, PartialEq)]
pub enum CaptureOffsets {
    /// The file's baselines, interpolated in time for each capture ([`OffsetTrack`]).
    Baselines(OffsetTrack),
    /// The same offsets for every capture (the model's).
    Fixed(Vec<f64>),
}

impl CaptureOffsets {
    /// The offsets of capture `index` of the set they were made for.
    pub fn for_capture(&self, index: usize) -> std::borrow::Cow<'_, [f64]> {
        match self {
            CaptureOffsets::Baselines(track) => track.offsets_for_capture(index).into(),
            CaptureOffsets::Fixed(offsets) => offsets.as_slice().into(),
        }
    }
}

/// The offsets to subtract from raw counts of `captures` for `model` under `policy`.
pub fn offsets_for(
    model: &ArrayModel,
    captures: &CaptureSet,
    policy: OffsetPolicy,
) -> Result<(CaptureOffsets, OffsetSource), EvaluationError> {
    let expected = model.channel_count();
    if policy == OffsetPolicy::FileBaselineWhenPresent
        && let Some(baseline) = captures.baseline_counts()
    {
        if baseline.len() != expected {
            return Err(EvaluationError::BaselineLength {
                expected,
                got: baseline.len(),
            });
        }
        if let Some(track) = OffsetTrack::from_captures(captures) {
            return Ok((CaptureOffsets::Baselines(track), OffsetSource::FileBaseline));
        }
    }
    let offsets = model
        .sensors
        .iter()
        .flat_map(|s| s.offset_counts.iter().copied())
        .collect();
    Ok((CaptureOffsets::Fixed(offsets), OffsetSource::Model))
}

pub use crate::localization::signal_counts;

/// The captures of `set` that carry a nominal pose: indices into `captures.captures`, in file
/// order.
pub fn set_captures(captures: &CaptureSet, set: EvaluationSet) -> Vec<usize> {
    captures
        .captures
        .iter()
        .enumerate()
        .filter(|(_, c)| c.kind == set.kind() && c.pose.is_some())
        .map(|(i, _)| i)
        .collect()
}

/// The headline set and its captures: the `test` rows when the file has any, else the
/// calibration `pose` rows.
pub fn select_captures(captures: &CaptureSet) -> (EvaluationSet, Vec<usize>) {
    let test = set_captures(captures, EvaluationSet::HeldOut);
    if test.is_empty() {
        (
            EvaluationSet::CalibrationPoses,
            set_captures(captures, EvaluationSet::CalibrationPoses),
        )
    } else {
        (EvaluationSet::HeldOut, test)
    }
}

/// One located capture compared with its nominal pose.
#[derive(Debug, Clone, PartialEq)]
pub struct PointError {
    /// Index into `CaptureSet::captures`.
    pub capture_index: usize,
    pub nominal: MagnetPose,
    pub fix: Fix,
    /// Fix − nominal, mm.
    pub position_error_mm: Vector3<f64>,
    pub position_error_3d_mm: f64,
    /// Angle between fitted and nominal direction, degrees.
    pub direction_error_deg: f64,
    /// asin(|ĥₖ − hₖ|) per world axis, degrees.
    pub direction_axis_error_deg: Vector3<f64>,
    /// Channels left out of the fix because their reading was clipped at an ADC rail.
    pub clipped_channels: Vec<usize>,
}

impl PointError {
    pub fn new(capture_index: usize, nominal: MagnetPose, fix: Fix) -> PointError {
        let position_error_mm = (fix.pose.position_m - nominal.position_m) * 1e3;
        let d = fix.pose.direction - nominal.direction;
        PointError {
            capture_index,
            nominal,
            position_error_3d_mm: position_error_mm.norm(),
            position_error_mm,
            direction_error_deg: angle_between(&fix.pose.direction, &nominal.direction)
                .to_degrees(),
            direction_axis_error_deg: d.map(|v| v.abs().min(1.0).asin().to_degrees()),
            fix,
            clipped_channels: Vec::new(),
        }
    }
}

/// A capture that could not be located at all (bad numbers in it).
#[derive(Debug, Clone, PartialEq)]
pub struct PointFailure {
    pub capture_index: usize,
    pub message: String,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorSummary {
    pub points: usize,
    pub converged: usize,
    pub mean_abs_position_mm: Vector3<f64>,
    pub mean_position_3d_mm: f64,
    pub max_position_3d_mm: f64,
    pub mean_abs_direction_deg: Vector3<f64>,
    pub mean_direction_deg: f64,
    pub max_direction_deg: f64,
}

impl ErrorSummary {
    pub fn of(points: &[PointError]) -> ErrorSummary {
        let n = points.len().max(1) as f64;
        let mut s = ErrorSummary {
            points: points.len(),
            converged: points.iter().filter(|p| p.fix.converged).count(),
            mean_abs_position_mm: Vector3::zeros(),
            mean_position_3d_mm: 0.0,
            max_position_3d_mm: 0.0,
            mean_abs_direction_deg: Vector3::zeros(),
            mean_direction_deg: 0.0,
            max_direction_deg: 0.0,
        };
        for p in points {
            s.mean_abs_position_mm += p.position_error_mm.abs() / n;
            s.mean_position_3d_mm += p.position_error_3d_mm / n;
            s.max_position_3d_mm = s.max_position_3d_mm.max(p.position_error_3d_mm);
            s.mean_abs_direction_deg += p.direction_axis_error_deg / n;
            s.mean_direction_deg += p.direction_error_deg / n;
            s.max_direction_deg = s.max_direction_deg.max(p.direction_error_deg);
        }
        s
    }
}

/// One model's results on the selected captures.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelEvaluation {
    pub offsets: OffsetSource,
    pub points: Vec<PointError>,
    pub failures: Vec<PointFailure>,
    pub summary: ErrorSummary,
}

/// A model's errors after the one rigid motion that best aligns its fixes with the nominal
/// poses (SPEC §8, "aligned error"): the trajectory error after alignment of the SLAM
/// literature (Horn 1987, Umeyama 1991), without scale, since the magnet's moment and the
/// model's gains together set the scale a tracker reports. What is left is the model's own
/// error, apart from where its frame sits.
#[derive(Debug, Clone, PartialEq)]
pub struct AlignedEvaluation {
    /// The rigid motion (or similarity) nearest (least squares over the positions) to taking
    /// the fixes onto the nominal poses: how far the model's frame sits from the poses' frame.
    pub nominal_from_fix: crate::calibration::freehand::FrameTransform,
    /// Every point with its fix moved by `nominal_from_fix` (position moved, direction turned).
    pub points: Vec<PointError>,
    pub summary: ErrorSummary,
}

impl ModelEvaluation {
    /// The errors after aligning every fix by the one rigid motion nearest to putting the
    /// fixes on the nominal poses ([`AlignedEvaluation`]). Fewer than 3 points, or all on one
    /// line (the turn about it is unknown), is an error.
    pub fn aligned(&self) -> Result<AlignedEvaluation, EvaluationError> {
        self.aligned_by(false)
    }

    /// [`ModelEvaluation::aligned`] by a similarity (the scale free too): the figure for a
    /// model whose scale nothing in its data fixed (a freehand fit with free gains, SPEC §6.2),
    /// the monocular SLAM literature's Sim(3) alignment.
    pub fn aligned_with_scale(&self) -> Result<AlignedEvaluation, EvaluationError> {
        self.aligned_by(true)
    }

    fn aligned_by(&self, with_scale: bool) -> Result<AlignedEvaluation, EvaluationError> {
        let from: Vec<Vector3<f64>> = self.points.iter().map(|p| p.fix.pose.position_m).collect();
        let to: Vec<Vector3<f64>> = self.points.iter().map(|p| p.nominal.position_m).collect();
        let too_few = EvaluationError::TooFewToAlign {
            points: self.points.len(),
        };
        if from.len() < 3 || !spans_a_plane(&to) {
            return Err(too_few);
        }
        let t = if with_scale {
            crate::calibration::freehand::similarity(&from, &to)
        } else {
            crate::calibration::freehand::rigid(&from, &to)
        };
        let points: Vec<PointError> = self
            .points
            .iter()
            .map(|p| {
                let mut fix = p.fix.clone();
                fix.pose = MagnetPose::new(
                    t.apply(&fix.pose.position_m),
                    t.rotation * fix.pose.direction,
                );
                PointError {
                    clipped_channels: p.clipped_channels.clone(),
                    ..PointError::new(p.capture_index, p.nominal, fix)
                }
            })
            .collect();
        Ok(AlignedEvaluation {
            nominal_from_fix: t,
            summary: ErrorSummary::of(&points),
            points,
        })
    }
}

/// Whether `points` span at least a plane (their scatter's second largest spread is not
/// negligible against the largest): on a line, a turn about it is not determined.
fn spans_a_plane(points: &[Vector3<f64>]) -> bool {
    let n = points.len().max(1) as f64;
    let mean = points.iter().sum::<Vector3<f64>>() / n;
    let scatter = points
        .iter()
        .map(|p| (p - mean) * (p - mean).transpose())
        .sum::<nalgebra::Matrix3<f64>>()
        / n;
    let mut eig: Vec<f64> = scatter.symmetric_eigenvalues().iter().copied().collect();
    eig.sort_by(|a, b| b.total_cmp(a));
    eig[0] > 0.0 && eig[1] > 1e-9 * eig[0]
}

/// The paper's table: the same captures located before and after calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    pub set: EvaluationSet,
    pub before: ModelEvaluation,
    pub after: ModelEvaluation,
}

fn check_sensor_count(
    which: &str,
    model: &ArrayModel,
    captures: &CaptureSet,
) -> Result<(), EvaluationError> {
    if model.sensors.len() != captures.sensor_count {
        return Err(EvaluationError::SensorCountMismatch {
            which: which.to_string(),
            model: model.sensors.len(),
            captures: captures.sensor_count,
        });
    }
    Ok(())
}

/// Locates the captures at `indices` with `model` from a cold start. `which` names the model
/// in errors ("before", "after", …).
pub fn evaluate_model(
    which: &str,
    model: &ArrayModel,
    captures: &CaptureSet,
    indices: &[usize],
    options: &EvaluateOptions,
) -> Result<ModelEvaluation, EvaluationError> {
    let never = || false;
    let (evaluation, _) = build_model_evaluation(which, model, captures, indices, options, &never)?;
    Ok(evaluation)
}

/// [`evaluate_model`] that checks `stop` before every capture and gives up (`None`) when it
/// returns true, so a background job can be cancelled.
pub fn evaluate_model_until(
    which: &str,
    model: &ArrayModel,
    captures: &CaptureSet,
    indices: &[usize],
    options: &EvaluateOptions,
    stop: &dyn Fn() -> bool,
) -> Result<Option<ModelEvaluation>, EvaluationError> {
    let (evaluation, complete) =
        build_model_evaluation(which, model, captures, indices, options, stop)?;
    Ok(complete.then_some(evaluation))
}

/// The evaluation and whether every capture was located (false when `stop` cut it short).
fn build_model_evaluation(
    which: &str,
    model: &ArrayModel,
    captures: &CaptureSet,
    indices: &[usize],
    options: &EvaluateOptions,
    stop: &dyn Fn() -> bool,
) -> Result<(ModelEvaluation, bool), EvaluationError> {
    check_sensor_count(which, model, captures)?;
    let mut locator =
        RawLocator::new(model, &options.locate, options.readout).map_err(|error| {
            EvaluationError::Locate {
                which: which.to_string(),
                error,
            }
        })?;
    let (offsets, source) = offsets_for(model, captures, options.offsets)?;
    let mut points = Vec::with_capacity(indices.len());
    let mut failures = Vec::new();
    let mut complete = true;
    for &index in indices {
        if stop() {
            complete = false;
            break;
        }
        let Some(capture) = captures.captures.get(index) else {
            continue;
        };
        let Some(holder) = capture.pose else {
            continue;
        };
        // The row's pose is the holder's; the fix finds the moment, turned off the holder's
        // axis by the model's magnet axis (aligned for the nominal model).
        let nominal = model.expected_pose(&holder);
        match locator.locate(&capture.mean_counts, &offsets.for_capture(index), None) {
            Ok(raw) => points.push(PointError {
                clipped_channels: raw.clipped_channels,
                ..PointError::new(index, nominal, raw.fix)
            }),
            Err(e) => failures.push(PointFailure {
                capture_index: index,
                message: e.to_string(),
            }),
        }
    }
    let summary = ErrorSummary::of(&points);
    Ok((
        ModelEvaluation {
            offsets: source,
            points,
            failures,
            summary,
        },
        complete,
    ))
}

/// The paper's evaluation on the headline set ([`select_captures`]): every capture located
/// with `before` and with `after`.
pub fn evaluate(
    before: &ArrayModel,
    after: &ArrayModel,
    captures: &CaptureSet,
    options: &EvaluateOptions,
) -> Result<Evaluation, EvaluationError> {
    check_sensor_count("before", before, captures)?;
    check_sensor_count("after", after, captures)?;
    let (set, indices) = select_captures(captures);
    if indices.is_empty() {
        return Err(EvaluationError::NoPoses);
    }
    let never = || false;
    let evaluation = evaluate_indices(before, after, captures, set, &indices, options, &never)?
        .ok_or(EvaluationError::NoPoses)?;
    check_something_located([&evaluation])?;
    Ok(evaluation)
}

/// [`EvaluationError::NothingLocated`] when neither model located a single capture of any of
/// `evaluations`: a table of zeros would read as a perfect result.
fn check_something_located<'a>(
    evaluations: impl IntoIterator<Item = &'a Evaluation>,
) -> Result<(), EvaluationError> {
    let mut captures = 0;
    let mut first: Option<&PointFailure> = None;
    for e in evaluations {
        for m in [&e.before, &e.after] {
            if !m.points.is_empty() {
                return Ok(());
            }
            captures = captures.max(m.failures.len());
            if first.is_none() {
                first = m.failures.first();
            }
        }
    }
    Err(EvaluationError::NothingLocated {
        captures,
        first_capture: first.map_or(0, |f| f.capture_index + 1),
        first_message: first.map_or_else(|| "no capture".to_string(), |f| f.message.clone()),
    })
}

/// The paper's evaluation on one chosen set; [`EvaluationError::EmptySet`] when the file has
/// no capture of that set with a nominal pose.
pub fn evaluate_set(
    before: &ArrayModel,
    after: &ArrayModel,
    captures: &CaptureSet,
    set: EvaluationSet,
    options: &EvaluateOptions,
) -> Result<Evaluation, EvaluationError> {
    let never = || false;
    evaluate_set_until(before, after, captures, set, options, &never)?
        .ok_or(EvaluationError::EmptySet(set))
}

/// [`evaluate_set`] that checks `stop` before every capture and gives up (`Ok(None)`) when it
/// returns true.
pub fn evaluate_set_until(
    before: &ArrayModel,
    after: &ArrayModel,
    captures: &CaptureSet,
    set: EvaluationSet,
    options: &EvaluateOptions,
    stop: &dyn Fn() -> bool,
) -> Result<Option<Evaluation>, EvaluationError> {
    check_sensor_count("before", before, captures)?;
    check_sensor_count("after", after, captures)?;
    let indices = set_captures(captures, set);
    if indices.is_empty() {
        return Err(EvaluationError::EmptySet(set));
    }
    evaluate_indices(before, after, captures, set, &indices, options, stop)
}

fn evaluate_indices(
    before: &ArrayModel,
    after: &ArrayModel,
    captures: &CaptureSet,
    set: EvaluationSet,
    indices: &[usize],
    options: &EvaluateOptions,
    stop: &dyn Fn() -> bool,
) -> Result<Option<Evaluation>, EvaluationError> {
    let Some(before) = evaluate_model_until("before", before, captures, indices, options, stop)?
    else {
        return Ok(None);
    };
    let Some(after) = evaluate_model_until("after", after, captures, indices, options, stop)?
    else {
        return Ok(None);
    };
    Ok(Some(Evaluation { set, before, after }))
}

/// Every set a file has, evaluated separately: the calibration poses (optimistic) and the
/// held-out test captures.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluations {
    /// The calibration `pose` rows, when the file has any with a nominal pose.
    pub calibration_poses: Option<Evaluation>,
    /// The `test` rows, when the file has any with a nominal pose.
    pub held_out: Option<Evaluation>,
}

impl Evaluations {
    pub fn get(&self, set: EvaluationSet) -> Option<&Evaluation> {
        match set {
            EvaluationSet::CalibrationPoses => self.calibration_poses.as_ref(),
            EvaluationSet::HeldOut => self.held_out.as_ref(),
        }
    }

    /// The honest figure: the held-out evaluation when there is one, else the calibration
    /// poses' (what [`evaluate`] returns).
    pub fn headline(&self) -> Option<&Evaluation> {
        self.held_out.as_ref().or(self.calibration_poses.as_ref())
    }

    /// The evaluated sets, calibration poses first.
    pub fn iter(&self) -> impl Iterator<Item = &Evaluation> {
        self.calibration_poses.iter().chain(self.held_out.iter())
    }
}

/// [`evaluate_set`] on every set the file has; [`EvaluationError::NoPoses`] when it has none.
/// `stop` is checked before every capture; `Ok(None)` when it cut the work short.
pub fn evaluate_sets_until(
    before: &ArrayModel,
    after: &ArrayModel,
    captures: &CaptureSet,
    options: &EvaluateOptions,
    stop: &dyn Fn() -> bool,
) -> Result<Option<Evaluations>, EvaluationError> {
    check_sensor_count("before", before, captures)?;
    check_sensor_count("after", after, captures)?;
    let mut out = Evaluations {
        calibration_poses: None,
        held_out: None,
    };
    for set in EvaluationSet::ALL {
        let indices = set_captures(captures, set);
        if indices.is_empty() {
            continue;
        }
        let Some(e) = evaluate_indices(before, after, captures, set, &indices, options, stop)?
        else {
            return Ok(None);
        };
        match set {
            EvaluationSet::CalibrationPoses => out.calibration_poses = Some(e),
            EvaluationSet::HeldOut => out.held_out = Some(e),
        }
    }
    if out.headline().is_none() {
        return Err(EvaluationError::NoPoses);
    }
    check_something_located(out.iter())?;
    Ok(Some(out))
}

/// [`evaluate_sets_until`] without a stop.
pub fn evaluate_sets(
    before: &ArrayModel,
    after: &ArrayModel,
    captures: &CaptureSet,
    options: &EvaluateOptions,
) -> Result<Evaluations, EvaluationError> {
    let never = || false;
    evaluate_sets_until(before, after, captures, options, &never)?.ok_or(EvaluationError::NoPoses)
}

fn table_rows(out: &mut String, label: &str, e: &ModelEvaluation) {
    let s = &e.summary;
    if s.points == 0 {
        // Means over nothing are not errors of 0.000.
        out.push_str(&format!(
            "position {label:<6} mm  no pose located
"
        ));
        out.push_str(&format!(
            "direction {label:<6} °  no pose located
"
        ));
        return;
    }
    let p = s.mean_abs_position_mm;
    let d = s.mean_abs_direction_deg;
    out.push_str(&format!(
        "position {label:<6} mm  {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3}\n",
        p.x, p.y, p.z, s.mean_position_3d_mm, s.max_position_3d_mm
    ));
    out.push_str(&format!(
        "direction {label:<6} °  {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3}\n",
        d.x, d.y, d.z, s.mean_direction_deg, s.max_direction_deg
    ));
}

fn table_notes(out: &mut String, label: &str, e: &ModelEvaluation) {
    out.push_str(&format!(
        "{label}: {}/{} converged, {}",
        e.summary.converged,
        e.summary.points,
        e.offsets.describe()
    ));
    if !e.failures.is_empty() {
        out.push_str(&format!(", {} not located", e.failures.len()));
    }
    out.push('\n');
    for p in e.points.iter().filter(|p| !p.clipped_channels.is_empty()) {
        out.push_str(&format!(
            "  capture {}: left out clipped {}\n",
            p.capture_index + 1,
            crate::captures::channel_list(&p.clipped_channels, p.clipped_channels.len())
        ));
    }
    for f in &e.failures {
        out.push_str(&format!(
            "  capture {}: {}\n",
            f.capture_index + 1,
            f.message
        ));
    }
}

/// The paper's table (SPEC §8): mean absolute error per axis before and after, plus the mean
/// and maximum 3-D error (mm) and angle (°).
pub fn format_table(e: &Evaluation) -> String {
    let mut out = format!(
        "Evaluation on {} {}, cold start, errors against the nominal poses\n",
        e.before.summary.points.max(e.after.summary.points),
        e.set.describe()
    );
    out.push_str("mean absolute error          x        y        z   3-D mean  3-D max\n");
    table_rows(&mut out, "before", &e.before);
    table_rows(&mut out, "after", &e.after);
    out.push_str("(direction per axis: asin |Δh|; 3-D: angle between directions)\n");
    table_notes(&mut out, "before", &e.before);
    table_notes(&mut out, "after", &e.after);
    out
}

/// One fold of the leave-one-height-out cross-validation.
#[derive(Debug, Clone, PartialEq)]
pub struct HeightFold {
    pub height_m: f64,
    /// Calibration poses used by the fold's fit.
    pub poses_fitted: usize,
    /// The held-out height's poses located with the fold's calibration.
    pub evaluation: ModelEvaluation,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CrossValidation {
    pub folds: Vec<HeightFold>,
    /// Over the points of every fold together.
    pub summary: ErrorSummary,
}

/// Heights (nominal y, to the millimetre) of the calibration poses, ascending.
pub fn calibration_heights(captures: &CaptureSet) -> Vec<f64> {
    let mut keys: Vec<i64> = captures
        .captures
        .iter()
        .filter(|c| c.kind == StepKind::Pose)
        .filter_map(|c| c.pose.map(|p| height_key(p.position_m.y)))
        .collect();
    keys.sort_unstable();
    keys.dedup();
    keys.into_iter().map(|k| k as f64 * 1e-3).collect()
}

/// The heights a leave-one-height-out cross-validation of a session with `protocol` and
/// `captures` leaves out, a fold each, or why it cannot run: the one rule the workbench's
/// button, `magcal evaluate` and the report follow. A freehand protocol has no heights (its
/// anchors fix the frame, they are not a height to hold out), and fewer than two calibration
/// heights leave nothing to fit on.
pub fn cross_validation_heights(
    protocol: &crate::protocol::Protocol,
    captures: &CaptureSet,
) -> Result<Vec<f64>, EvaluationError> {
    if protocol.is_freehand() {
        return Err(EvaluationError::Freehand);
    }
    let heights = calibration_heights(captures);
    if heights.len() < 2 {
        return Err(EvaluationError::TooFewHeights(heights.len()));
    }
    Ok(heights)
}

fn height_key(y_m: f64) -> i64 {
    (y_m * 1e3).round() as i64
}

/// Where a cross-validation is: which fold, and that fold's fit progress.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FoldProgress {
    /// 0-based index of the fold being fitted.
    pub fold: usize,
    pub folds: usize,
    /// The height this fold leaves out.
    pub height_m: f64,
    pub fit: FitProgress<'static>,
}

impl FoldProgress {
    /// Fraction of the whole cross-validation done, 0 … 1.
    pub fn fraction(&self) -> f64 {
        let within = self.fit.iteration as f64 / self.fit.total.max(1) as f64;
        ((self.fold as f64 + within.clamp(0.0, 1.0)) / self.folds.max(1) as f64).clamp(0.0, 1.0)
    }
}

/// Leave-one-height-out: for every calibration height, fit on the other heights' poses and
/// locate the held-out height's poses with that fit. `progress` is forwarded to every fit
/// (returning `Break` cancels).
pub fn cross_validate_by_height(
    rig: &Rig,
    captures: &CaptureSet,
    fit: &FitOptions,
    options: &EvaluateOptions,
    progress: &mut dyn FnMut(&FitProgress) -> ControlFlow<()>,
) -> Result<CrossValidation, EvaluationError> {
    let heights = calibration_heights(captures);
    if heights.len() < 2 {
        return Err(EvaluationError::TooFewHeights(heights.len()));
    }
    let full = CalibrationInput::from_captures(rig, captures).map_err(|error| {
        EvaluationError::Calibration {
            height_m: heights[0],
            error,
        }
    })?;
    cross_validate_input(&full, captures, fit, options, &mut |p| progress(&p.fit))
}

/// [`cross_validate_by_height`] on a prepared input, so a caller's exclusions (sensors,
/// channels, poses) apply to every fold. `full.poses` must be the `pose` rows of `captures` in
/// file order, as [`CalibrationInput::from_captures`] builds them. Poses `full` already
/// excludes are neither fitted nor evaluated.
pub fn cross_validate_input(
    full: &CalibrationInput,
    captures: &CaptureSet,
    fit: &FitOptions,
    options: &EvaluateOptions,
    progress: &mut dyn FnMut(&FoldProgress) -> ControlFlow<()>,
) -> Result<CrossValidation, EvaluationError> {
    let heights = calibration_heights(captures);
    if heights.len() < 2 {
        return Err(EvaluationError::TooFewHeights(heights.len()));
    }
    // `full.poses` are the pose rows in file order; map them back to capture indices.
    let pose_rows: Vec<usize> = captures
        .captures
        .iter()
        .enumerate()
        .filter(|(_, c)| c.kind == StepKind::Pose)
        .map(|(i, _)| i)
        .collect();
    if pose_rows.len() != full.poses.len() {
        return Err(EvaluationError::InputMismatch {
            input: full.poses.len(),
            captures: pose_rows.len(),
        });
    }
    // Every fold searches the volume of the whole calibration, unless the caller gave one.
    let options = &match options.locate.working_volume {
        Some(_) => *options,
        None => options.with_volume(full.working_volume().0),
    };
    let folds_total = heights.len();
    let mut folds = Vec::with_capacity(folds_total);
    for (fold, &height_m) in heights.iter().enumerate() {
        let key = height_key(height_m);
        let held_out: Vec<usize> = (0..full.poses.len())
            .filter(|&p| height_key(full.poses[p].pose.position_m.y) == key)
            .collect();
        let mut input = full.clone();
        input.excluded_poses.extend(held_out.iter().copied());
        input.excluded_poses.sort_unstable();
        input.excluded_poses.dedup();
        let mut on_fit = |p: &FitProgress| {
            progress(&FoldProgress {
                fold,
                folds: folds_total,
                height_m,
                fit: p.summary(),
            })
        };
        let result = calibration::calibrate(&input, fit, &mut on_fit)
            .map_err(|error| EvaluationError::Calibration { height_m, error })?;
        let model = result.array_model();
        let indices: Vec<usize> = held_out
            .iter()
            .filter(|p| !full.excluded_poses.contains(p))
            .filter_map(|&p| pose_rows.get(p).copied())
            .collect();
        let evaluation = evaluate_model(
            &format!("fold without {height_m} m"),
            &model,
            captures,
            &indices,
            options,
        )?;
        folds.push(HeightFold {
            height_m,
            poses_fitted: input.used_pose_indices().len(),
            evaluation,
        });
    }
    let all: Vec<PointError> = folds
        .iter()
        .flat_map(|f| f.evaluation.points.iter().cloned())
        .collect();
    Ok(CrossValidation {
        summary: ErrorSummary::of(&all),
        folds,
    })
}

pub fn format_cross_validation(cv: &CrossValidation) -> String {
    let mut out = String::from(
        "Leave-one-height-out cross-validation (fit without one height, locate that height)\n",
    );
    out.push_str("held-out height   poses  fitted   pos x    pos y    pos z  mm   dir x    dir y    dir z  °\n");
    let line = |out: &mut String,
                label: String,
                points: usize,
                fitted: String,
                s: &ErrorSummary| {
        let p = s.mean_abs_position_mm;
        let d = s.mean_abs_direction_deg;
        out.push_str(&format!(
            "{label:<16} {points:>6} {fitted:>7} {:>8.3} {:>8.3} {:>8.3}    {:>8.3} {:>8.3} {:>8.3}\n",
            p.x, p.y, p.z, d.x, d.y, d.z
        ));
    };
    for f in &cv.folds {
        line(
            &mut out,
            format!("y = {:.3} m", f.height_m),
            f.evaluation.summary.points,
            f.poses_fitted.to_string(),
            &f.evaluation.summary,
        );
    }
    line(
        &mut out,
        "all".into(),
        cv.summary.points,
        String::new(),
        &cv.summary,
    );
    out
}

/// Per-channel noise of single frames measured in the captures: the RMS of the recorded
/// per-channel standard deviations (baseline rows when they have them, else every row).
pub fn measured_noise_counts(captures: &CaptureSet) -> Option<f64> {
    let rms = |rows: &mut dyn Iterator<Item = &Capture>| -> Option<f64> {
        let (mut sum, mut n) = (0.0, 0usize);
        for c in rows {
            if let Some(s) = &c.std_counts {
                for v in s.iter().filter(|v| v.is_finite()) {
                    sum += v * v;
                    n += 1;
                }
            }
        }
        (n > 0 && sum > 0.0).then(|| (sum / n as f64).sqrt())
    };
    rms(&mut captures.baselines()).or_else(|| rms(&mut captures.captures.iter()))
}

/// Expected 1-σ localization error at one point of the working volume.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CramerRaoPoint {
    pub position_m: Vector3<f64>,
    /// Per axis, RMS over the magnet pointing along x, y and z.
    pub sigma_position_m: Vector3<f64>,
    /// √(σx² + σy² + σz²).
    pub sigma_position_3d_m: f64,
    /// Angular 1-σ, RMS over the three directions.
    pub sigma_direction_rad: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CramerRaoMap {
    pub noise_counts: f64,
    pub spacing_m: f64,
    pub points: Vec<CramerRaoPoint>,
}

impl CramerRaoMap {
    /// Median and maximum of the 3-D position σ (m) and of the direction σ (rad).
    pub fn median_and_max(&self) -> ((f64, f64), (f64, f64)) {
        let stats = |mut v: Vec<f64>| -> (f64, f64) {
            if v.is_empty() {
                return (f64::NAN, f64::NAN);
            }
            v.sort_unstable_by(f64::total_cmp);
            (v[v.len() / 2], v[v.len() - 1])
        };
        (
            stats(self.points.iter().map(|p| p.sigma_position_3d_m).collect()),
            stats(self.points.iter().map(|p| p.sigma_direction_rad).collect()),
        )
    }
}

/// The Cramér–Rao bound over a grid of the working volume for one frame at `noise_counts`
/// per channel. `volume` `None` derives it from the model; nodes keep `clearance_m` from the
/// frame and the sensors.
pub fn cramer_rao_map(
    model: &ArrayModel,
    volume: Option<&WorkingVolume>,
    spacing_m: f64,
    clearance_m: f64,
    noise_counts: f64,
) -> Result<CramerRaoMap, LocateError> {
    let never = || false;
    Ok(build_cramer_rao_map(model, volume, spacing_m, clearance_m, noise_counts, &never)?.0)
}

/// [`cramer_rao_map`] that checks `stop` at every node and gives up (`None`) when it returns
/// true, so a background job can be cancelled.
pub fn cramer_rao_map_until(
    model: &ArrayModel,
    volume: Option<&WorkingVolume>,
    spacing_m: f64,
    clearance_m: f64,
    noise_counts: f64,
    stop: &dyn Fn() -> bool,
) -> Result<Option<CramerRaoMap>, LocateError> {
    let (map, complete) =
        build_cramer_rao_map(model, volume, spacing_m, clearance_m, noise_counts, stop)?;
    Ok(complete.then_some(map))
}

/// The map and whether every node was computed (false when `stop` cut it short).
fn build_cramer_rao_map(
    model: &ArrayModel,
    volume: Option<&WorkingVolume>,
    spacing_m: f64,
    clearance_m: f64,
    noise_counts: f64,
    stop: &dyn Fn() -> bool,
) -> Result<(CramerRaoMap, bool), LocateError> {
    if !(spacing_m.is_finite() && spacing_m >= 0.005) {
        return Err(LocateError::InvalidOptions(format!(
            "map spacing {spacing_m} m must be at least 0.005 m"
        )));
    }
    let volume = volume.copied().unwrap_or_else(|| model.working_volume());
    // A small volume (a patch's) gets a finer map than asked, so it has nodes across it.
    let spacing_m = volume.coarse_spacing_m(spacing_m);
    if !localization::lattice_fits(volume.lattice_size(spacing_m)) {
        return Err(LocateError::InvalidOptions(format!(
            "map spacing {spacing_m} m over the working volume ({}) needs more than {} lattice nodes",
            volume.describe(),
            localization::MAX_LATTICE_NODES
        )));
    }
    let sensors: Vec<Vector3<f64>> = model.sensors.iter().map(|s| s.position_m).collect();
    let nodes = volume.lattice(spacing_m, clearance_m, &sensors);
    if nodes.is_empty() {
        return Err(LocateError::EmptyVolume {
            volume: volume.describe(),
            clearance_m,
            rig: None,
        });
    }
    let mut points = Vec::with_capacity(nodes.len());
    let mut complete = true;
    for p in nodes {
        if stop() {
            complete = false;
            break;
        }
        let mut var_position = Vector3::zeros();
        let mut var_direction = 0.0;
        for direction in [Vector3::x(), Vector3::y(), Vector3::z()] {
            let (sp, sd) =
                localization::cramer_rao(model, &MagnetPose::new(p, direction), noise_counts)?;
            var_position += sp.component_mul(&sp) / 3.0;
            var_direction += sd * sd / 3.0;
        }
        let sigma_position_m = var_position.map(f64::sqrt);
        points.push(CramerRaoPoint {
            position_m: p,
            sigma_position_m,
            sigma_position_3d_m: sigma_position_m.norm(),
            sigma_direction_rad: var_direction.sqrt(),
        });
    }
    Ok((
        CramerRaoMap {
            noise_counts,
            spacing_m,
            points,
        },
        complete,
    ))
}

/// A per-height summary of the map: median and max σ per layer of nodes.
pub fn format_cramer_rao(map: &CramerRaoMap) -> String {
    let mut out = format!(
        "Cramér–Rao bound, one frame at {:.2} counts noise, {} points at {:.0} mm spacing\n",
        map.noise_counts,
        map.points.len(),
        map.spacing_m * 1e3
    );
    out.push_str("height m   points   σ3D median mm   σ3D max mm   σdir median °   σdir max °\n");
    let mut keys: Vec<i64> = map
        .points
        .iter()
        .map(|p| height_key(p.position_m.y))
        .collect();
    keys.sort_unstable();
    keys.dedup();
    for key in keys {
        let layer = CramerRaoMap {
            noise_counts: map.noise_counts,
            spacing_m: map.spacing_m,
            points: map
                .points
                .iter()
                .filter(|p| height_key(p.position_m.y) == key)
                .copied()
                .collect(),
        };
        let ((pm, px), (dm, dx)) = layer.median_and_max();
        out.push_str(&format!(
            "{:>8.3} {:>8} {:>15.4} {:>12.4} {:>15.4} {:>12.4}\n",
            key as f64 * 1e-3,
            layer.points.len(),
            pm * 1e3,
            px * 1e3,
            dm.to_degrees(),
            dx.to_degrees()
        ));
    }
    let ((pm, px), (dm, dx)) = map.median_and_max();
    out.push_str(&format!(
        "{:>8} {:>8} {:>15.4} {:>12.4} {:>15.4} {:>12.4}\n",
        "all",
        map.points.len(),
        pm * 1e3,
        px * 1e3,
        dm.to_degrees(),
        dx.to_degrees()
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::Method;
    use crate::protocol::Protocol;
    use crate::simulator::{SimConfig, simulate_session};

    /// A short file: the baselines, every 12th pose row and 4 test rows.
    fn short_session(test_poses: usize) -> (CaptureSet, ArrayModel, ArrayModel) {
        let rig = Rig::default_rig();
        let config = SimConfig {
            seed: 8,
            frames_per_step: Some(10),
            test_poses,
            ..SimConfig::default()
        };
        let s = simulate_session(&rig, &Protocol::default_protocol(), &config);
        let mut captures = s.captures.clone();
        let mut pose = 0;
        captures.captures.retain(|c| match c.kind {
            StepKind::Pose => {
                pose += 1;
                pose % 12 == 1
            }
            _ => true,
        });
        (captures, ArrayModel::nominal(&rig), s.truth.array_model())
    }

    #[test]
    fn each_set_is_evaluated_on_its_own_rows() {
        let (captures, before, after) = short_session(4);
        let options = EvaluateOptions::default();
        let kind_of = |i: usize| captures.captures[i].kind;
        let poses = set_captures(&captures, EvaluationSet::CalibrationPoses);
        let tests = set_captures(&captures, EvaluationSet::HeldOut);
        assert_eq!((poses.len(), tests.len()), (9, 4));
        assert!(poses.iter().all(|&i| kind_of(i) == StepKind::Pose));
        assert!(tests.iter().all(|&i| kind_of(i) == StepKind::Test));

        let all = evaluate_sets(&before, &after, &captures, &options).unwrap();
        for set in EvaluationSet::ALL {
            let one = evaluate_set(&before, &after, &captures, set, &options).unwrap();
            assert_eq!(one.set, set);
            assert_eq!(all.get(set), Some(&one));
            let located: Vec<usize> = one.after.points.iter().map(|p| p.capture_index).collect();
            assert_eq!(located, set_captures(&captures, set), "{set:?}");
        }
        // The headline is the held-out set, as `evaluate` (and `magcal evaluate`) reports it.
        let headline = evaluate(&before, &after, &captures, &options).unwrap();
        assert_eq!(headline.set, EvaluationSet::HeldOut);
        assert_eq!(all.headline(), Some(&headline));
        let order: Vec<EvaluationSet> = all.iter().map(|e| e.set).collect();
        assert_eq!(order, EvaluationSet::ALL.to_vec());

        // Without test rows only the calibration poses are there, and asking for the held-out
        // set says so.
        let (no_tests, before, after) = short_session(0);
        let all = evaluate_sets(&before, &after, &no_tests, &options).unwrap();
        assert!(all.held_out.is_none());
        assert_eq!(
            all.headline().map(|e| e.set),
            Some(EvaluationSet::CalibrationPoses)
        );
        let err =
            evaluate_set(&before, &after, &no_tests, EvaluationSet::HeldOut, &options).unwrap_err();
        assert!(matches!(
            err,
            EvaluationError::EmptySet(EvaluationSet::HeldOut)
        ));
        assert_eq!(
            err.to_string(),
            "no held-out test capture with a nominal magnet pose to evaluate on"
        );
    }

    /// The model moved by a known rigid motion: its fixes are the unmoved model's moved by
    /// it, so the error is that motion's; aligned, the error is the unmoved model's aligned
    /// one, and the alignment found is the motion undone.
    #[test]
    fn the_aligned_error_takes_out_a_known_rigid_motion_and_nothing_else() {
        let (captures, _, truth) = short_session(12);
        let rig = Rig::default_rig();
        let options = EvaluateOptions::for_rig(&rig);
        let tests = set_captures(&captures, EvaluationSet::HeldOut);
        let unmoved = evaluate_model("truth", &truth, &captures, &tests, &options).unwrap();
        let rotation = *nalgebra::Rotation3::from_euler_angles(0.004, -0.01, 0.007).matrix();
        let motion = crate::calibration::freehand::FrameTransform {
            rotation,
            translation_m: Vector3::new(1.0e-3, -2.0e-3, 0.5e-3),
            scale: 1.0,
            residual_rms_m: 0.0,
            points: 0,
        };
        let mut moved_model = truth.clone();
        for s in &mut moved_model.sensors {
            s.position_m = motion.apply(&s.position_m);
            s.gain_counts_per_tesla *= rotation.transpose();
        }
        let moved = evaluate_model("moved", &moved_model, &captures, &tests, &options).unwrap();
        assert_eq!(moved.points.len(), 12);
        // Unaligned: the motion's own error at each pose.
        let motion_error_mm = unmoved
            .points
            .iter()
            .map(|p| (motion.apply(&p.fix.pose.position_m) - p.nominal.position_m).norm() * 1e3)
            .sum::<f64>()
            / 12.0;
        assert!(
            (moved.summary.mean_position_3d_mm - motion_error_mm).abs() < 1e-3,
            "moved {} mm, the motion's {motion_error_mm} mm",
            moved.summary.mean_position_3d_mm
        );
        assert!(
            moved.summary.mean_position_3d_mm > 1.5,
            "{:?}",
            moved.summary
        );
        // Aligned: the unmoved model's error (its own aligned figure; both well under the
        // motion's), and the motion undone.
        let (a_moved, a_unmoved) = (moved.aligned().unwrap(), unmoved.aligned().unwrap());
        assert!(
            (a_moved.summary.mean_position_3d_mm - a_unmoved.summary.mean_position_3d_mm).abs()
                < 1e-3,
            "{:?} vs {:?}",
            a_moved.summary,
            a_unmoved.summary
        );
        assert!(
            a_moved.summary.mean_position_3d_mm < 1.2 * unmoved.summary.mean_position_3d_mm,
            "aligned {:?}, unmoved {:?}",
            a_moved.summary,
            unmoved.summary
        );
        assert!(
            (a_moved.summary.mean_direction_deg - a_unmoved.summary.mean_direction_deg).abs()
                < 1e-3
        );
        let undone = a_moved.nominal_from_fix.rotation * rotation;
        let unmoved_turn = a_unmoved.nominal_from_fix.rotation;
        assert!(
            (undone - unmoved_turn).norm() < 1e-6,
            "{undone} vs {unmoved_turn}"
        );
        // Moved by a similarity (scale 1.01 too): rigidly aligned the scale's error is left,
        // aligned with the scale it is the unmoved model's similarity-aligned error.
        let scaled = crate::calibration::freehand::FrameTransform {
            scale: 1.01,
            ..motion
        };
        let mut scaled_model = truth.clone();
        for s in &mut scaled_model.sensors {
            s.position_m = scaled.apply(&s.position_m);
            s.gain_counts_per_tesla *= 1.01f64.powi(3) * rotation.transpose();
        }
        let scaled_eval =
            evaluate_model("scaled", &scaled_model, &captures, &tests, &options).unwrap();
        let rigidly = scaled_eval.aligned().unwrap().summary.mean_position_3d_mm;
        let with_scale = scaled_eval.aligned_with_scale().unwrap();
        let unmoved_with_scale = unmoved.aligned_with_scale().unwrap();
        assert!(rigidly > 0.3, "{rigidly} mm");
        assert!(
            (with_scale.summary.mean_position_3d_mm
                - unmoved_with_scale.summary.mean_position_3d_mm)
                .abs()
                < 1e-3,
            "{:?} vs {:?}",
            with_scale.summary,
            unmoved_with_scale.summary
        );
        assert!(
            (with_scale.nominal_from_fix.scale * 1.01 - unmoved_with_scale.nominal_from_fix.scale)
                .abs()
                < 1e-6
        );
        // Too few points to align is said.
        let mut two = unmoved.clone();
        two.points.truncate(2);
        assert!(matches!(
            two.aligned(),
            Err(EvaluationError::TooFewToAlign { points: 2 })
        ));
    }

    #[test]
    fn nothing_located_is_an_error_and_no_table_of_zeros() {
        let (mut captures, before, after) = short_session(4);
        for c in captures.captures.iter_mut() {
            if c.kind != StepKind::Baseline {
                c.mean_counts.iter_mut().for_each(|v| *v = 0.0);
            }
        }
        let options = EvaluateOptions::for_rig(&Rig::default_rig());
        let err = evaluate_sets(&before, &after, &captures, &options).unwrap_err();
        assert!(
            matches!(err, EvaluationError::NothingLocated { .. }),
            "{err}"
        );
        assert!(err.to_string().starts_with("no pose located"), "{err}");
        // One model locating nothing: its rows say so instead of 0.000.
        let mut e = evaluate_set(
            &before,
            &after,
            &short_session(4).0,
            EvaluationSet::HeldOut,
            &options,
        )
        .unwrap();
        e.before.points.clear();
        e.before.summary = ErrorSummary::of(&[]);
        let table = format_table(&e);
        assert!(
            table.contains("position before mm  no pose located"),
            "{table}"
        );
        assert!(table.contains("position after"), "{table}");
    }

    #[test]
    fn a_stop_ends_the_evaluation_between_captures() {
        let (captures, before, after) = short_session(4);
        let options = EvaluateOptions::default();
        let checks = std::cell::Cell::new(0usize);
        // Stop after three captures have been located.
        let stop = || {
            checks.set(checks.get() + 1);
            checks.get() > 3
        };
        assert_eq!(
            evaluate_sets_until(&before, &after, &captures, &options, &stop).unwrap(),
            None
        );
        assert_eq!(checks.get(), 4);
        let never = || false;
        assert_eq!(
            evaluate_sets_until(&before, &after, &captures, &options, &never).unwrap(),
            Some(evaluate_sets(&before, &after, &captures, &options).unwrap())
        );
    }

    #[test]
    fn cross_validation_on_an_input_keeps_its_exclusions_and_reports_folds() {
        let rig = Rig::default_rig();
        let config = SimConfig {
            seed: 5,
            frames_per_step: Some(10),
            ..SimConfig::default()
        };
        let captures = simulate_session(&rig, &Protocol::default_protocol(), &config).captures;
        let mut input = CalibrationInput::from_captures(&rig, &captures).unwrap();
        // Leave out the first pose (at the first height) as an operator exclusion would.
        input.excluded_poses = vec![0];
        let fit = FitOptions::with_method(Method::Joint);
        let mut seen_folds = Vec::new();
        let cv = cross_validate_input(
            &input,
            &captures,
            &fit,
            &EvaluateOptions::default(),
            &mut |p| {
                assert!((0.0..=1.0).contains(&p.fraction()));
                if seen_folds.last() != Some(&p.fold) {
                    seen_folds.push(p.fold);
                }
                ControlFlow::Continue(())
            },
        )
        .unwrap();
        assert_eq!(seen_folds, vec![0, 1, 2]);
        assert_eq!(cv.folds.len(), 3);
        let excluded_row = captures
            .captures
            .iter()
            .position(|c| c.kind == StepKind::Pose)
            .unwrap();
        // The excluded pose is neither evaluated in its own fold nor fitted in the others.
        assert_eq!(cv.folds[0].evaluation.summary.points, 32);
        assert!(
            cv.folds[0]
                .evaluation
                .points
                .iter()
                .all(|p| p.capture_index != excluded_row)
        );
        assert_eq!(cv.folds[0].poses_fitted, 66);
        assert_eq!(cv.folds[1].poses_fitted, 65);
        assert_eq!(cv.folds[2].poses_fitted, 65);
        assert_eq!(cv.summary.points, 98);

        let mut short = input.clone();
        short.poses.pop();
        short.excluded_poses.clear();
        assert!(matches!(
            cross_validate_input(
                &short,
                &captures,
                &fit,
                &EvaluateOptions::default(),
                &mut |_| { ControlFlow::Continue(()) }
            ),
            Err(EvaluationError::InputMismatch {
                input: 98,
                captures: 99
            })
        ));
    }
}

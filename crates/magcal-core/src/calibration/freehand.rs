//! The fit with unknown poses (SPEC §6.2): a freehand recording calibrates the array without
//! the platform.
//!
//! Every kept frame is first located with the rig's nominal model (the initial pose); the
//! bundle adjustment then estimates every pose (5 unknowns) with the sensors, under a weak
//! prior about the initial poses. The data cannot see where the whole picture sits: turning,
//! shifting or (for a point dipole, whose field falls as 1/R³, with the gains free) scaling
//! every sensor and pose together explains the readings as well. That frame is fixed
//! explicitly, and said:
//!
//! - by anchor poses, the magnet placed on the platform at a few known poses: inside the fit,
//!   each anchor held to its placed pose by the platform's tolerance exactly as a platform
//!   pose is, the freehand poses free; nothing is transformed afterwards;
//! - by the rig's nominal layout: after the fit, the rigid motion that puts the fitted sensors'
//!   positions nearest the nominal ones (their mean place and turn), the shape left as fitted;
//! - by an earlier bundle's sensors (held): after the fit, the similarity onto them.
use std::ops::ControlFlow;

use nalgebra::{Matrix3, Vector3};

use crate::calibration::{
    BundleOptions, CalibrationError, CalibrationInput, CalibrationResult, FitOptions, Method,
    ParameterStd, PoseTolerance, SensorParams, calibrate,
};
use crate::captures::{Capture, CaptureSet};
use crate::exclusions::SuggestedExclusions;
use crate::localization::{LocateOptions, RawLocator};
use crate::model::ArrayModel;
use crate::physics::MagnetPose;
use crate::protocol::StepKind;
use crate::rig::Rig;

#[derive(Debug, thiserror::Error)]
pub enum FreehandFitError {
    #[error("freehand fit: no baseline capture (the frames are located against it)")]
    NoBaseline,
    #[error(
        "freehand fit: {located} of {frames} freehand frames located with the nominal model; \
         at least {needed} are needed"
    )]
    TooFewLocated {
        frames: usize,
        located: usize,
        needed: usize,
    },
    #[error("freehand fit: the frame by {frame} needs {needed}, got {got}")]
    Frame {
        frame: &'static str,
        needed: &'static str,
        got: usize,
    },
    #[error("freehand fit: the reference has {reference} sensors, the rig {rig}")]
    ReferenceSensors { reference: usize, rig: usize },
    #[error("freehand fit: locating with the nominal model: {0}")]
    Locate(#[from] crate::localization::LocateError),
    #[error("freehand fit: {0}")]
    Calibration(#[from] CalibrationError),
}

/// How the frame the data cannot see is fixed.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameChoice {
    /// The sensors' fitted positions put as near as a rigid motion can to the rig's nominal
    /// ones (the technician's drawing, its scatter averaged over the array: the frame carries
    /// the mean of the mounting errors).
    NominalLayout,
    /// The `pose` rows of the captures (the magnet placed on the platform at known poses, at
    /// least 3 not on one line) held in the fit at their placed poses by the platform's
    /// tolerance ([`FreehandOptions::anchor_tolerance`]).
    Anchors,
    /// The sensors put as near as a similarity can to these (an earlier bundle's), rig order.
    HeldSensors {
        positions_m: Vec<Vector3<f64>>,
        name: String,
    },
}

impl FrameChoice {
    /// What the bundle records and the summary says: "nominal layout", "3 anchor poses", ….
    pub fn describe(&self, anchors: usize) -> String {
        match self {
            FrameChoice::NominalLayout => "nominal layout".into(),
            FrameChoice::Anchors => format!("{anchors} anchor poses"),
            FrameChoice::HeldSensors { name, .. } => format!("sensors of {name}"),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct FreehandOptions {
    pub frame: FrameChoice,
    /// Prior σ of each coordinate of a pose about where the nominal model located it: weak,
    /// the nominal model is off by millimetres and the data see the pose far better.
    pub prior_position_m: f64,
    /// Prior σ of a pose's direction about the located one.
    pub prior_angle_rad: f64,
    /// Prior σ of an anchor about its placed pose: the platform's tolerance, as a platform
    /// pose has in the bundle adjustment (its default, [`BundleOptions`]).
    pub anchor_tolerance: PoseTolerance,
    /// Frames whose nominal fix leaves more than this share of the signal unexplained are not
    /// used (a blur the recorder let through, a second magnet).
    pub max_relative_residual: f64,
    /// LM iterations of the bundle stage.
    pub max_iterations: usize,
    /// The model the frames are first located with (its offsets are replaced by the
    /// recording's baselines); `None`: the rig's nominal model.
    pub initial_model: Option<ArrayModel>,
    /// The operator's exclusions (SPEC §6.2, §13.1; a session gives them,
    /// `Session::freehand_options`): excluded sensors and channels are left out of locating
    /// and of the fit; an excluded `freehand` or `pose` row is not used at all.
    pub exclusions: SuggestedExclusions,
}

impl Default for FreehandOptions {
    fn default() -> Self {
        FreehandOptions {
            frame: FrameChoice::NominalLayout,
            prior_position_m: 0.05,
            prior_angle_rad: 30f64.to_radians(),
            anchor_tolerance: PoseTolerance {
                position_m: BundleOptions::default().prior_position_m,
                angle_rad: BundleOptions::default().prior_angle_rad,
            },
            max_relative_residual: 0.5,
            max_iterations: 50,
            initial_model: None,
            exclusions: SuggestedExclusions::default(),
        }
    }
}

/// The similarity x ↦ s R x + t (s = 1: a rigid motion) that fixed the frame after the fit,
/// and how well the reference fitted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTransform {
    pub rotation: Matrix3<f64>,
    pub translation_m: Vector3<f64>,
    pub scale: f64,
    /// RMS distance of the reference points from the transformed fitted ones.
    pub residual_rms_m: f64,
    pub points: usize,
}

impl FrameTransform {
    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.scale * self.rotation * x + self.translation_m
    }

    /// The rotation's angle (rad).
    pub fn angle_rad(&self) -> f64 {
        ((self.rotation.trace() - 1.0) / 2.0)
            .clamp(-1.0, 1.0)
            .acos()
    }
}

/// How the used poses are spread.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSpread {
    /// Standard deviation of the poses' positions per world axis.
    pub position_std_m: Vector3<f64>,
    /// Length of the mean direction (0: directions all round, 1: all alike).
    pub direction_mean_length: f64,
}

/// How the frame was fixed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FrameFix {
    /// Inside the fit, by the anchors' priors; how far the fitted anchors sit from where they
    /// were placed (the check that they agree with the rest of the data).
    InFit { residual_rms_m: f64, points: usize },
    /// After the fit, by this transform.
    Transform(FrameTransform),
}

/// A sensor's 1 σ: per position axis (mm), and its largest gain row's relative to the row.
pub type SensorUncertainty = (Vector3<f64>, f64);

#[derive(Debug, Clone)]
pub struct FreehandFit {
    /// The fit in the chosen frame (sensors, refined poses: freehand frames then anchors).
    pub result: CalibrationResult,
    /// The input the bundle adjustment ran on (the located poses as its nominal poses).
    pub input: CalibrationInput,
    pub frames: usize,
    /// Frames located with the nominal model and used.
    pub poses_used: usize,
    pub anchors: usize,
    pub spread: PoseSpread,
    pub frame: FrameChoice,
    pub fix: FrameFix,
    /// The operator's exclusions the fit applied (its options').
    pub applied: SuggestedExclusions,
}

impl FreehandFit {
    /// How the frame was fixed, in the words the summary and the bundle's `[freehand]
    /// frame_fix` use: "nominal layout (rigid motion 0.42°, 1.3 mm; its 32 points 10.4 mm rms
    /// from the fit)" or "3 anchor poses (held in the fit at the platform's tolerance; they sit
    /// 0.31 mm rms from where they were placed)".
    pub fn frame_fix(&self) -> String {
        let name = self.frame.describe(self.anchors);
        match &self.fix {
            FrameFix::InFit {
                residual_rms_m,
                points,
            } => format!(
                "{name} (held in the fit at the platform's tolerance; the {points} sit \
                 {:.2} mm rms from where they were placed)",
                residual_rms_m * 1e3
            ),
            FrameFix::Transform(t) => format!(
                "{name} ({} {:.2}°, {:.1} mm{}; its {} points {:.2} mm rms from the fit)",
                if t.scale == 1.0 {
                    "rigid motion"
                } else {
                    "similarity"
                },
                t.angle_rad().to_degrees(),
                t.translation_m.norm() * 1e3,
                if t.scale == 1.0 {
                    String::new()
                } else {
                    format!(", scale {:.4}", t.scale)
                },
                t.points,
                t.residual_rms_m * 1e3
            ),
        }
    }

    /// [`FreehandFit::frame_fix`] as the summary says it, "frame: …".
    pub fn frame_description(&self) -> String {
        format!("frame: {}", self.frame_fix())
    }

    /// Each fitted sensor's 1 σ, from the bundle adjustment's covariance (the poses'
    /// uncertainty included; with anchors the frame's own too, with a frame fixed after the
    /// fit relative to that frame, [`fix_frame_uncertainty`]): (id, position σ per axis in
    /// mm, the largest gain row's σ relative to the row). `None` for a sensor not fitted or
    /// without one.
    pub fn sensor_uncertainties(&self) -> Vec<(u32, Option<SensorUncertainty>)> {
        self.result
            .sensors
            .iter()
            .map(|s| {
                let std = s.std.filter(|_| s.fitted).map(|d| {
                    let gain = (0..3)
                        .map(|a| {
                            let row = s.gain_counts_per_tesla.row(a).norm();
                            if row > 0.0 {
                                d.gain_counts_per_tesla.row(a).norm() / row
                            } else {
                                0.0
                            }
                        })
                        .fold(0.0, f64::max);
                    (d.position_m * 1e3, gain)
                });
                (s.id, std)
            })
            .collect()
    }

    /// "sensor 3: position ±0.021, ±0.018, ±0.030 mm; gain ±0.08 %", one per sensor.
    pub fn sensor_uncertainty_lines(&self) -> Vec<String> {
        self.sensor_uncertainties()
            .into_iter()
            .map(|(id, std)| match std {
                Some((p, g)) => format!(
                    "sensor {id}: position ±{:.3}, ±{:.3}, ±{:.3} mm; gain ±{:.2} % (1 σ)",
                    p.x,
                    p.y,
                    p.z,
                    g * 100.0
                ),
                None => format!("sensor {id}: no uncertainty (not fitted)"),
            })
            .collect()
    }

    /// The sensors' 1 σ in one line, the words the summary and the bundle's `[freehand]
    /// uncertainty` use ("32 sensors, position 0.027–0.124 mm, gain 0.05–0.19 % (1 σ, …)", or
    /// "none computed").
    pub fn uncertainty_summary(&self) -> String {
        let known: Vec<SensorUncertainty> = self
            .sensor_uncertainties()
            .into_iter()
            .filter_map(|(_, std)| std)
            .collect();
        if known.is_empty() {
            "none computed".to_string()
        } else {
            let position_mm: Vec<f64> = known.iter().map(|(p, _)| p.norm()).collect();
            let gain: Vec<f64> = known.iter().map(|(_, g)| *g * 100.0).collect();
            let range = |v: &[f64]| {
                (
                    v.iter().cloned().fold(f64::INFINITY, f64::min),
                    v.iter().cloned().fold(0.0, f64::max),
                )
            };
            let (p_lo, p_hi) = range(&position_mm);
            let (g_lo, g_hi) = range(&gain);
            format!(
                "{} sensors, position {p_lo:.3}–{p_hi:.3} mm, gain {g_lo:.2}–{g_hi:.2} % \
                 (1 σ, each sensor's below; {})",
                known.len(),
                match self.fix {
                    FrameFix::InFit { .. } => "the frame's own uncertainty included",
                    // The frame's freedom is taken out ([`fix_frame_uncertainty`]) when the
                    // fit gave the sensors' joint covariance; without it, it is in them.
                    FrameFix::Transform(_) if self.result.sensor_covariance.is_some() => {
                        "relative to the frame as fixed, its own freedom taken out"
                    }
                    FrameFix::Transform(_) => {
                        "with the frame free, as the fit had it before the transform fixed it"
                    }
                }
            )
        }
    }

    /// One line per finding for the summary: poses, spread, the sensors' uncertainty, frame.
    pub fn summary_lines(&self) -> Vec<String> {
        let s = self.spread.position_std_m * 1e3;
        let uncertainty = format!("uncertainty: {}", self.uncertainty_summary());
        vec![
            format!(
                "poses: {} of {} freehand frames used{}",
                self.poses_used,
                self.frames,
                if self.anchors > 0 {
                    format!(", {} anchor poses", self.anchors)
                } else {
                    String::new()
                }
            ),
            format!(
                "spread: ±{:.0}, ±{:.0}, ±{:.0} mm (x, y, z, 1 σ); directions' mean length {:.2} \
                 (0: all round)",
                s.x, s.y, s.z, self.spread.direction_mean_length
            ),
            uncertainty,
            self.frame_description(),
        ]
    }
}

/// The frame a freehand fit of `captures` takes unless asked (SPEC §6.2): its anchors when it
/// has at least 3 `pose` rows, else the rig's nominal layout.
pub fn default_frame(captures: &CaptureSet) -> FrameChoice {
    let anchors = captures
        .captures
        .iter()
        .filter(|c| c.kind == StepKind::Pose && c.pose.is_some())
        .count();
    if anchors >= 3 {
        FrameChoice::Anchors
    } else {
        FrameChoice::NominalLayout
    }
}

/// SHA-256 (hex) of what a freehand fit depends on: the rig (name, sensors, moment, magnet)
/// and every capture (kind, pose when logged, counts), in order. The located poses are not in
/// it: they follow from these.
pub fn recording_digest_hex(rig: &Rig, captures: &CaptureSet) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(b"magcal-freehand-input-v1");
    h.update(rig.name.as_bytes());
    for s in &rig.sensors {
        h.update(s.id.to_le_bytes());
        for v in s.position_m.iter().chain(s.axes.iter()) {
            h.update(v.to_le_bytes());
        }
    }
    h.update(rig.magnet.moment_am2.to_le_bytes());
    let shape = &rig.magnet.shape;
    if !shape.is_dipole() {
        h.update(shape.name().as_bytes());
        for (_, v) in shape.sizes_m() {
            h.update(v.to_le_bytes());
        }
    }
    for c in &captures.captures {
        h.update(c.kind.as_str().as_bytes());
        if let Some(p) = &c.pose {
            for v in p.position_m.iter().chain(p.direction.iter()) {
                h.update(v.to_le_bytes());
            }
        }
        for v in &c.mean_counts {
            h.update(v.to_le_bytes());
        }
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The input digest of a freehand fit of `captures` with the operator's `exclusions` applied
/// (SPEC §13.1): the recording's ([`recording_digest_hex`]) with the exclusions over it
/// ([`SuggestedExclusions::digest_over`]; none: the recording's). A freehand fit's bundle
/// carries it and a session's staleness rule computes it.
pub fn input_digest_hex(
    rig: &Rig,
    captures: &CaptureSet,
    exclusions: &SuggestedExclusions,
) -> String {
    exclusions.digest_over(&recording_digest_hex(rig, captures))
}

/// Fewest located frames a freehand fit runs on.
pub const MIN_FREEHAND_POSES: usize = 20;

/// Locates each freehand capture of `captures` with `model` (offsets: `offsets_counts`), warm
/// from the previous fix; `None` where it did not converge or explains too little.
pub fn locate_frames(
    rig: &Rig,
    model: &ArrayModel,
    offsets_counts: &[f64],
    frames: &[&Capture],
    max_relative_residual: f64,
) -> Result<Vec<Option<MagnetPose>>, crate::localization::LocateError> {
    let options = LocateOptions {
        working_volume: Some(rig.working_volume(&[]).0),
        ..LocateOptions::default()
    };
    let mut locator = RawLocator::new(model, &options, Some(rig.readout))?;
    let mut guess: Option<MagnetPose> = None;
    let mut poses = Vec::with_capacity(frames.len());
    for c in frames {
        let pose = match locator.locate(&c.mean_counts, offsets_counts, guess.as_ref()) {
            Ok(f) if f.fix.converged && f.fix.relative_residual() <= max_relative_residual => {
                Some(f.fix.pose)
            }
            _ => None,
        };
        if pose.is_some() {
            guess = pose;
        }
        poses.push(pose);
    }
    Ok(poses)
}

/// The freehand fit of `captures` (baselines, `freehand` rows, and for [`FrameChoice::Anchors`]
/// `pose` rows at known poses) on `rig`.
pub fn calibrate_freehand(
    rig: &Rig,
    captures: &CaptureSet,
    options: &FreehandOptions,
) -> Result<FreehandFit, FreehandFitError> {
    calibrate_freehand_with(rig, captures, options, &mut |_| ControlFlow::Continue(()))
}

/// [`calibrate_freehand`] reporting each step of its bundle adjustments to `progress`;
/// `ControlFlow::Break(())` stops it with [`CalibrationError::Cancelled`] (a workbench's
/// Cancel, a dropped task).
pub fn calibrate_freehand_with(
    rig: &Rig,
    captures: &CaptureSet,
    options: &FreehandOptions,
    progress: &mut dyn FnMut(&crate::calibration::FitProgress<'_>) -> ControlFlow<()>,
) -> Result<FreehandFit, FreehandFitError> {
    let baseline = captures
        .baseline_counts()
        .ok_or(FreehandFitError::NoBaseline)?;
    let mut nominal = options
        .initial_model
        .clone()
        .unwrap_or_else(|| ArrayModel::nominal(rig));
    for (i, s) in nominal.sensors.iter_mut().enumerate() {
        s.offset_counts = Vector3::new(baseline[3 * i], baseline[3 * i + 1], baseline[3 * i + 2]);
    }
    // The operator's exclusions: their channels are not located with, their rows not used.
    nominal
        .excluded_channels
        .extend(options.exclusions.all_channels(rig));
    nominal.excluded_channels.sort_unstable();
    nominal.excluded_channels.dedup();
    let excluded_rows = options.exclusions.excluded_rows(captures);
    let kept = |row: &(usize, &Capture)| !excluded_rows.get(row.0).copied().unwrap_or(false);
    let frames: Vec<&Capture> = captures
        .captures
        .iter()
        .enumerate()
        .filter(kept)
        .map(|(_, c)| c)
        .filter(|c| c.kind == StepKind::Freehand)
        .collect();
    let placed = captures
        .captures
        .iter()
        .enumerate()
        .filter(kept)
        .filter(|(_, c)| c.kind == StepKind::Pose && c.pose.is_some())
        .count();
    if options.frame == FrameChoice::Anchors && placed < 3 {
        return Err(FreehandFitError::Frame {
            frame: "anchor poses",
            needed: "at least 3 pose rows",
            got: placed,
        });
    }
    let located = locate_frames(
        rig,
        &nominal,
        &baseline,
        &frames,
        options.max_relative_residual,
    )?;
    let poses_used = located.iter().flatten().count();
    if poses_used < MIN_FREEHAND_POSES {
        return Err(FreehandFitError::TooFewLocated {
            frames: frames.len(),
            located: poses_used,
            needed: MIN_FREEHAND_POSES,
        });
    }
    // The fit's input: the located frames as poses, then the anchors (`pose` rows), the
    // baselines as they are; `test` rows are not used by a fit.
    let mut rows = Vec::with_capacity(captures.captures.len());
    let mut located_iter = located.iter();
    let mut anchors = Vec::new();
    // Per pose of the fit's input (its `pose` rows in order): whether it is an anchor.
    let mut is_anchor = Vec::new();
    for (_, c) in captures.captures.iter().enumerate().filter(kept) {
        match c.kind {
            StepKind::Freehand => {
                if let Some(Some(pose)) = located_iter.next() {
                    rows.push(Capture {
                        kind: StepKind::Pose,
                        pose: Some(*pose),
                        ..c.clone()
                    });
                    is_anchor.push(false);
                }
            }
            StepKind::Pose => {
                if let Some(p) = c.pose {
                    anchors.push(p);
                    is_anchor.push(true);
                }
                rows.push(c.clone());
            }
            StepKind::Baseline | StepKind::Test => rows.push(c.clone()),
        }
    }
    let set = CaptureSet {
        sensor_count: captures.sensor_count,
        captures: rows,
    };
    // Reference points of the frame, checked before the fit runs.
    match &options.frame {
        FrameChoice::Anchors if anchors.len() < 3 => {
            return Err(FreehandFitError::Frame {
                frame: "anchor poses",
                needed: "at least 3 pose rows",
                got: anchors.len(),
            });
        }
        FrameChoice::HeldSensors { positions_m, .. } if positions_m.len() != rig.sensor_count() => {
            return Err(FreehandFitError::ReferenceSensors {
                reference: positions_m.len(),
                rig: rig.sensor_count(),
            });
        }
        _ => {}
    }
    let mut input = CalibrationInput::from_captures(rig, &set)?;
    // Their rows are gone from `set`; the sensors and channels are left out as in any fit.
    input.apply_exclusions(&options.exclusions.without_poses(), &set);
    // The freehand poses' own loose prior about where the nominal model located them; the
    // anchors keep the bundle options' prior, the platform's tolerance.
    let loose = PoseTolerance {
        position_m: options.prior_position_m,
        angle_rad: options.prior_angle_rad,
    };
    let anchored = options.frame == FrameChoice::Anchors;
    input.pose_tolerances = vec![Some(loose); is_anchor.len()];
    let fit_options = FitOptions {
        method: Method::Bundle,
        bundle: BundleOptions {
            prior_position_m: options.anchor_tolerance.position_m,
            prior_angle_rad: options.anchor_tolerance.angle_rad,
            // A few anchors cannot tell the platform's scatter; its tolerance is given.
            estimate_placement: false,
            estimate_magnet_axis: false,
            max_iterations: options.max_iterations,
            // The frame's freedom is taken out of the sensors' uncertainty after the fit.
            joint_sensor_covariance: true,
            ..BundleOptions::default()
        },
        ..FitOptions::default()
    };
    // An anchored fit runs twice and keeps only the second: the first needs no joint
    // covariance (the (12 n)² product over every pose row).
    let mut first_options = fit_options.clone();
    first_options.bundle.joint_sensor_covariance = !anchored;
    let mut result = calibrate(&input, &first_options, progress)?;
    if anchored {
        // The fit with every pose free settles the shape; the similarity that takes its
        // anchors onto where they were placed brings its poses near the anchors' frame, and
        // the fit runs again from there with the anchors held at the platform's tolerance
        // (the frame's slow gauge modes are not left for the iterations to walk).
        let (from, to): (Vec<Vector3<f64>>, Vec<Vector3<f64>>) = result
            .refined_poses
            .iter()
            .filter(|p| is_anchor.get(p.index).copied().unwrap_or(false))
            .map(|p| (p.pose.position_m, p.nominal.position_m))
            .unzip();
        if from.len() < 3 {
            return Err(FreehandFitError::Frame {
                frame: "anchor poses",
                needed: "at least 3 used in the fit",
                got: from.len(),
            });
        }
        let start = similarity(&from, &to);
        for p in &result.refined_poses {
            if !is_anchor.get(p.index).copied().unwrap_or(false)
                && let Some(obs) = input.poses.get_mut(p.index)
            {
                obs.pose = MagnetPose::new(
                    start.apply(&p.pose.position_m),
                    start.rotation * p.pose.direction,
                );
            }
        }
        input.pose_tolerances = is_anchor
            .iter()
            .map(|&anchor| (!anchor).then_some(loose))
            .collect();
        result = calibrate(&input, &fit_options, progress)?;
    }
    let anchor_pairs = || -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
        result
            .refined_poses
            .iter()
            .filter(|p| is_anchor.get(p.index).copied().unwrap_or(false))
            .map(|p| (p.pose.position_m, p.nominal.position_m))
            .unzip()
    };
    let (from, to, with_scale): (Vec<Vector3<f64>>, Vec<Vector3<f64>>, bool) = match &options.frame
    {
        FrameChoice::NominalLayout => {
            let (from, to) = result
                .sensors
                .iter()
                .zip(&rig.sensors)
                .filter(|(s, _)| s.fitted)
                .map(|(s, n)| (s.position_m, n.position_m))
                .unzip();
            (from, to, true)
        }
        FrameChoice::HeldSensors { positions_m, .. } => {
            let (from, to) = result
                .sensors
                .iter()
                .zip(positions_m)
                .filter(|(s, _)| s.fitted)
                .map(|(s, p)| (s.position_m, *p))
                .unzip();
            (from, to, true)
        }
        FrameChoice::Anchors => {
            let (from, to) = anchor_pairs();
            (from, to, false)
        }
    };
    if from.len() < 3 {
        return Err(FreehandFitError::Frame {
            frame: "reference points",
            needed: "at least 3",
            got: from.len(),
        });
    }
    let fix = if options.frame == FrameChoice::Anchors {
        let n = from.len() as f64;
        let rms = (from
            .iter()
            .zip(&to)
            .map(|(a, b)| (a - b).norm_squared())
            .sum::<f64>()
            / n)
            .sqrt();
        FrameFix::InFit {
            residual_rms_m: rms,
            points: from.len(),
        }
    } else {
        let transform = if with_scale {
            similarity(&from, &to)
        } else {
            rigid(&from, &to)
        };
        apply_frame(&mut result, rig, &transform);
        let reference: Vec<bool> = result.sensors.iter().map(|s| s.fitted).collect();
        fix_frame_uncertainty(&mut result, &reference, with_scale);
        FrameFix::Transform(transform)
    };
    let used: Vec<MagnetPose> = located.iter().flatten().copied().collect();
    Ok(FreehandFit {
        spread: spread_of(&used),
        result,
        input,
        frames: frames.len(),
        poses_used,
        anchors: anchors.len(),
        frame: options.frame.clone(),
        fix,
        applied: options.exclusions.clone(),
    })
}

/// The rigid motion R x + t nearest (least squares) to taking `from` onto `to`.
pub fn rigid(from: &[Vector3<f64>], to: &[Vector3<f64>]) -> FrameTransform {
    umeyama(from, to, false)
}

/// The similarity s R x + t nearest (least squares) to taking `from` onto `to` (Umeyama 1991).
pub fn similarity(from: &[Vector3<f64>], to: &[Vector3<f64>]) -> FrameTransform {
    umeyama(from, to, true)
}

fn umeyama(from: &[Vector3<f64>], to: &[Vector3<f64>], with_scale: bool) -> FrameTransform {
    let n = from.len().max(1) as f64;
    let mx = from.iter().sum::<Vector3<f64>>() / n;
    let my = to.iter().sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    let mut var_x = 0.0;
    for (x, y) in from.iter().zip(to) {
        cov += (y - my) * (x - mx).transpose();
        var_x += (x - mx).norm_squared();
    }
    cov /= n;
    var_x /= n;
    let svd = cov.svd(true, true);
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => (Matrix3::identity(), Matrix3::identity()),
    };
    let d = (u.determinant() * v_t.determinant()).signum();
    let s_mat = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
    let rotation = u * s_mat * v_t;
    let trace = (Matrix3::from_diagonal(&svd.singular_values) * s_mat).trace();
    let scale = if with_scale && var_x > 0.0 {
        trace / var_x
    } else {
        1.0
    };
    let translation_m = my - scale * rotation * mx;
    let mut t = FrameTransform {
        rotation,
        translation_m,
        scale,
        residual_rms_m: 0.0,
        points: from.len(),
    };
    t.residual_rms_m = (from
        .iter()
        .zip(to)
        .map(|(x, y)| (t.apply(x) - y).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt();
    t
}

/// Puts a fit into the frame of `t`: positions x ↦ s R x + t, directions turned by R, gains
/// G ↦ s³ G Rᵀ (the field at the moved sensor of the moved magnet is R B / s³), the
/// uncertainties turned with them: the joint covariance when the fit has it (exactly, and each
/// sensor's σ from it), else each σ with its covariance taken as diagonal.
pub fn apply_frame(result: &mut CalibrationResult, rig: &Rig, t: &FrameTransform) {
    let r = t.rotation;
    let s3 = t.scale.powi(3);
    let r2 = r.map(|v| v * v);
    for (s, nominal) in result.sensors.iter_mut().zip(&rig.sensors) {
        if !s.fitted {
            continue;
        }
        s.position_m = t.apply(&s.position_m);
        s.gain_counts_per_tesla = s3 * s.gain_counts_per_tesla * r.transpose();
        let params = SensorParams::from_gain(&nominal.axes, s.position_m, &s.gain_counts_per_tesla);
        s.k = params.k;
        s.m = params.m;
        if let Some(std) = &mut s.std {
            let pos_var = std.position_m.map(|v| v * v);
            let gain_var = std.gain_counts_per_tesla.map(|v| v * v);
            *std = ParameterStd {
                position_m: (t.scale * t.scale * r2 * pos_var).map(f64::sqrt),
                gain_counts_per_tesla: (s3 * s3 * gain_var * r2.transpose()).map(f64::sqrt),
            };
        }
    }
    for p in &mut result.refined_poses {
        p.pose = MagnetPose::new(t.apply(&p.pose.position_m), r * p.pose.direction);
    }
    if let Some(cov) = &mut result.sensor_covariance {
        // Per sensor the parameters map by J = diag(s R, s³ R, s³ R, s³ R) (a gain row g ↦
        // s³ R g); the covariance by J C Jᵀ.
        // J is block diagonal in 3 × 3 blocks f R: each 3 × 3 block of C becomes f_i f_j R C Rᵀ.
        let blocks = cov.matrix.nrows() / 3;
        let factor = |i: usize| if i.is_multiple_of(4) { t.scale } else { s3 };
        for i in 0..blocks {
            for j in 0..blocks {
                let block = Matrix3::from(cov.matrix.fixed_view::<3, 3>(3 * i, 3 * j));
                let turned = factor(i) * factor(j) * r * block * r.transpose();
                cov.matrix
                    .fixed_view_mut::<3, 3>(3 * i, 3 * j)
                    .copy_from(&turned);
            }
        }
        stds_from_covariance(result);
    }
}

/// Each sensor's σ from the fit's joint covariance (the square roots of its diagonal).
fn stds_from_covariance(result: &mut CalibrationResult) {
    let Some(cov) = &result.sensor_covariance else {
        return;
    };
    for (b, &index) in cov.sensors.iter().enumerate() {
        let Some(sensor) = result.sensors.get_mut(index) else {
            continue;
        };
        if let Some(std) = &mut sensor.std {
            let sd = |i: usize| cov.matrix[(12 * b + i, 12 * b + i)].max(0.0).sqrt();
            std.position_m = Vector3::from_fn(|i, _| sd(i));
            std.gain_counts_per_tesla = Matrix3::from_fn(|r, c| sd(3 + 3 * r + c));
        }
    }
}

/// Takes the frame's freedom out of a fit's uncertainty (SPEC §6.2): after a fit whose frame
/// was fixed by a similarity (`with_scale`; else a rigid motion) putting the sensors with
/// `reference` true as near as it can to reference positions, each sensor's covariance is
/// expressed relative to that frame. A change δp of the parameters moves the frame by
/// δθ = −K δp (the least-squares similarity that refits the reference sensors), so the
/// parameters in the fixed frame change by P δp with P = I − G K (G: the similarity's motion
/// of every parameter, K: its fit from the reference positions), and their covariance is
/// P C Pᵀ: the directions that move the whole array are gone, what is left is how well each
/// sensor is known in this frame. P G = 0 and the projections compose (K G = I), so fixing
/// the frame again from other references replaces the first. Nothing happens without the
/// joint covariance or with fewer than 3 reference sensors.
pub fn fix_frame_uncertainty(result: &mut CalibrationResult, reference: &[bool], with_scale: bool) {
    let Some(cov) = &result.sensor_covariance else {
        return;
    };
    let blocks = cov.sensors.len();
    let n = 12 * blocks;
    let k = if with_scale { 7 } else { 6 };
    // G: per sensor, its parameters' motion under each generator (3 shifts, 3 turns, scale).
    let mut g = nalgebra::DMatrix::<f64>::zeros(n, k);
    let mut m = nalgebra::DMatrix::<f64>::zeros(k, k);
    let mut used = 0;
    for (b, &index) in cov.sensors.iter().enumerate() {
        let Some(sensor) = result.sensors.get(index) else {
            return;
        };
        let x = sensor.position_m;
        let gain = sensor.gain_counts_per_tesla;
        for axis in 0..3 {
            let e = Vector3::ith(axis, 1.0);
            g.fixed_view_mut::<3, 1>(12 * b, axis).copy_from(&e);
            g.fixed_view_mut::<3, 1>(12 * b, 3 + axis)
                .copy_from(&e.cross(&x));
            for row in 0..3 {
                let gr = gain.row(row).transpose();
                g.fixed_view_mut::<3, 1>(12 * b + 3 + 3 * row, 3 + axis)
                    .copy_from(&e.cross(&gr));
            }
        }
        if with_scale {
            g.fixed_view_mut::<3, 1>(12 * b, 6).copy_from(&x);
            for row in 0..3 {
                let gr = gain.row(row).transpose();
                g.fixed_view_mut::<3, 1>(12 * b + 3 + 3 * row, 6)
                    .copy_from(&(3.0 * gr));
            }
        }
        if reference.get(index).copied().unwrap_or(false) {
            let a = g.view((12 * b, 0), (3, k));
            m += a.transpose() * a;
            used += 1;
        }
    }
    if used < 3 {
        return;
    }
    let Some(m_inv) = m.try_inverse() else {
        return;
    };
    // K = M⁻¹ Σ_reference A_bᵀ S_b (S_b: block b's position rows).
    let mut kmat = nalgebra::DMatrix::<f64>::zeros(k, n);
    for (b, &index) in cov.sensors.iter().enumerate() {
        if reference.get(index).copied().unwrap_or(false) {
            let a = g.view((12 * b, 0), (3, k)).into_owned();
            kmat.view_mut((0, 12 * b), (k, 3))
                .copy_from(&(&m_inv * a.transpose()));
        }
    }
    // P C Pᵀ with P = I − G K, by its rank-k parts (no n × n product):
    // C − G (K C) − (K C)ᵀ Gᵀ + G (K C Kᵀ) Gᵀ.
    let kc = &kmat * &cov.matrix;
    let kckt = &kc * kmat.transpose();
    let g_kc = &g * &kc;
    let projected = &cov.matrix - &g_kc - g_kc.transpose() + &g * kckt * g.transpose();
    if let Some(cov) = &mut result.sensor_covariance {
        cov.matrix = projected;
    }
    stds_from_covariance(result);
}

fn spread_of(poses: &[MagnetPose]) -> PoseSpread {
    let n = poses.len().max(1) as f64;
    let mean = poses.iter().map(|p| p.position_m).sum::<Vector3<f64>>() / n;
    let var = poses
        .iter()
        .map(|p| (p.position_m - mean).map(|v| v * v))
        .sum::<Vector3<f64>>()
        / n;
    let mean_direction = poses.iter().map(|p| p.direction).sum::<Vector3<f64>>() / n;
    PoseSpread {
        position_std_m: var.map(f64::sqrt),
        direction_mean_length: mean_direction.norm(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, Rotation3};

    /// A result of 6 sensors with `covariance` (12 per sensor) and unit σ placeholders.
    fn result_with(covariance: DMatrix<f64>) -> CalibrationResult {
        let sensors = (0..6)
            .map(|i| {
                let f = i as f64;
                let gain = Matrix3::new(
                    1.0 + 0.1 * f,
                    0.02,
                    -0.01 * f,
                    0.03,
                    0.9,
                    0.05,
                    0.01 * f,
                    -0.04,
                    1.1,
                ) * 1e7;
                crate::calibration::SensorCalibration {
                    id: i + 1,
                    position_m: Vector3::new(
                        0.1 * (f * 1.3).cos(),
                        0.1 * (f * 1.3).sin(),
                        0.02 * f,
                    ),
                    k: Vector3::zeros(),
                    m: Matrix3::identity(),
                    gain_counts_per_tesla: gain,
                    offset_counts: Vector3::zeros(),
                    residual_rms_counts: 1.0,
                    fitted: true,
                    std: Some(ParameterStd {
                        position_m: Vector3::repeat(1.0),
                        gain_counts_per_tesla: Matrix3::repeat(1.0),
                    }),
                }
            })
            .collect();
        CalibrationResult {
            method: Method::Bundle,
            moment_am2: 0.3,
            sensors,
            excluded_channels: Vec::new(),
            exclusions: Vec::new(),
            history: Vec::new(),
            total_cost: 0.0,
            residual_count: 0,
            refined_poses: Vec::new(),
            robust: None,
            magnet: crate::magnet::MagnetShape::default(),
            offsets: None,
            orientation_tilts: Vec::new(),
            per_orientation_rounds: 0,
            sensor_covariance: Some(crate::calibration::SensorCovariance {
                sensors: (0..6).collect(),
                matrix: covariance,
            }),
        }
    }

    /// The similarity's motion of every parameter of `result` (72 × 7).
    fn generators(result: &CalibrationResult) -> DMatrix<f64> {
        let mut g = DMatrix::<f64>::zeros(72, 7);
        for (b, s) in result.sensors.iter().enumerate() {
            for axis in 0..3 {
                let e = Vector3::ith(axis, 1.0);
                g.fixed_view_mut::<3, 1>(12 * b, axis).copy_from(&e);
                g.fixed_view_mut::<3, 1>(12 * b, 3 + axis)
                    .copy_from(&e.cross(&s.position_m));
                for row in 0..3 {
                    let gr = s.gain_counts_per_tesla.row(row).transpose();
                    g.fixed_view_mut::<3, 1>(12 * b + 3 + 3 * row, 3 + axis)
                        .copy_from(&e.cross(&gr));
                }
            }
            g.fixed_view_mut::<3, 1>(12 * b, 6).copy_from(&s.position_m);
            for row in 0..3 {
                let gr = s.gain_counts_per_tesla.row(row).transpose();
                g.fixed_view_mut::<3, 1>(12 * b + 3 + 3 * row, 6)
                    .copy_from(&(3.0 * gr));
            }
        }
        g
    }

    /// A similarity turns the joint covariance as J C Jᵀ, J = diag(s R, s³ R, s³ R, s³ R) per
    /// sensor, and each σ is then its diagonal's root.
    #[test]
    fn a_frame_turns_the_joint_covariance() {
        let a = DMatrix::from_fn(72, 72, |i, j| ((i * 7 + j * 3) % 11) as f64 - 5.0);
        let c = &a * a.transpose();
        let mut result = result_with(c.clone());
        let t = FrameTransform {
            rotation: *Rotation3::from_euler_angles(0.3, -0.2, 0.5).matrix(),
            translation_m: Vector3::new(0.01, 0.02, -0.03),
            scale: 1.1,
            residual_rms_m: 0.0,
            points: 6,
        };
        apply_frame(&mut result, &Rig::default_rig(), &t);
        let mut j = DMatrix::<f64>::zeros(72, 72);
        for b in 0..6 {
            for k in 0..4 {
                let f = if k == 0 { 1.1 } else { 1.1f64.powi(3) };
                j.fixed_view_mut::<3, 3>(12 * b + 3 * k, 12 * b + 3 * k)
                    .copy_from(&(f * t.rotation));
            }
        }
        let want = &j * c * j.transpose();
        let got = &result.sensor_covariance.as_ref().unwrap().matrix;
        assert!((got - &want).norm() < 1e-9 * want.norm());
        let std = result.sensors[4].std.unwrap();
        assert!((std.position_m.y - want[(49, 49)].sqrt()).abs() < 1e-9 * std.position_m.y);
        assert!(
            (std.gain_counts_per_tesla[(2, 1)] - want[(48 + 3 + 7, 48 + 3 + 7)].sqrt()).abs()
                < 1e-9 * std.gain_counts_per_tesla[(2, 1)]
        );
    }

    /// However loosely the fit held its frame (the whole array's motions with any variance),
    /// the σ after fixing the frame are the same; fixing it again from some sensors is the same
    /// as fixing it from them at once; a rigid fix leaves the scale's freedom in.
    #[test]
    fn fixing_the_frame_takes_out_its_freedom_and_nothing_else() {
        // A well-determined part: 1e-5 of each parameter's own size, correlated a little.
        let base = result_with(DMatrix::zeros(72, 72));
        let size: Vec<f64> = (0..72)
            .map(|a| if a % 12 < 3 { 1e-4 } else { 1e4 })
            .collect();
        let shape = DMatrix::from_fn(72, 72, |a, b| {
            let c = if a == b {
                1.0
            } else if a / 12 == b / 12 {
                0.3
            } else {
                0.0
            };
            c * size[a] * size[b]
        });
        let g = generators(&base);
        let mut gauge_var = DMatrix::<f64>::zeros(7, 7);
        for (i, v) in [4e-6, 1e-6, 9e-6, 1e-4, 4e-4, 1e-4, 1e-4]
            .iter()
            .enumerate()
        {
            gauge_var[(i, i)] = *v;
        }
        let loose = &shape + &g * gauge_var * g.transpose();
        let all = vec![true; 6];
        let fixed = |cov: &DMatrix<f64>, reference: &[bool], with_scale: bool| {
            let mut r = result_with(cov.clone());
            fix_frame_uncertainty(&mut r, reference, with_scale);
            r
        };
        let (tight, free) = (fixed(&shape, &all, true), fixed(&loose, &all, true));
        let tight_cov = &tight.sensor_covariance.as_ref().unwrap().matrix;
        let free_cov = &free.sensor_covariance.as_ref().unwrap().matrix;
        let scale = tight_cov.norm();
        assert!((tight_cov - free_cov).norm() < 1e-6 * scale);
        // The σ come from it: millimetre-free (the gauge part alone is ~2 mm per axis).
        for (a, b) in tight.sensors.iter().zip(&free.sensors) {
            let (a, b) = (a.std.unwrap(), b.std.unwrap());
            assert!((a.position_m - b.position_m).norm() < 1e-9);
            assert!(b.position_m.max() < 2e-4, "{}", b.position_m);
        }
        // Unfixed, the gauge part is there.
        let loose_std = (0..3).map(|a| loose[(a, a)].sqrt()).fold(0.0, f64::max);
        assert!(loose_std > 1e-3, "{loose_std}");
        // Fixing again from four sensors replaces the first fix.
        let some = [true, true, false, true, true, false];
        let again = fixed(free_cov, &some, true);
        let once = fixed(&loose, &some, true);
        let (again, once) = (
            &again.sensor_covariance.as_ref().unwrap().matrix,
            &once.sensor_covariance.as_ref().unwrap().matrix,
        );
        assert!((again - once).norm() < 1e-6 * once.norm());
        // A rigid fix leaves the scale's share of the loose fit in.
        let rigid_fix = fixed(&loose, &all, false);
        let rigid_cov = &rigid_fix.sensor_covariance.as_ref().unwrap().matrix;
        assert!((rigid_cov - tight_cov).norm() > 1e-3 * scale);
        // Fewer than 3 reference sensors: nothing is changed.
        let two = fixed(&loose, &[true, true, false, false, false, false], true);
        assert_eq!(&two.sensor_covariance.unwrap().matrix, &loose);
    }

    #[test]
    fn similarity_recovers_a_known_transform() {
        let from: Vec<Vector3<f64>> = (0..6)
            .map(|i| Vector3::new(i as f64 * 0.1, (i * i) as f64 * 0.01, (i % 3) as f64 * 0.05))
            .collect();
        let rotation = *Rotation3::from_euler_angles(0.1, -0.2, 0.3).matrix();
        let truth = FrameTransform {
            rotation,
            translation_m: Vector3::new(0.01, -0.02, 0.03),
            scale: 1.05,
            residual_rms_m: 0.0,
            points: 6,
        };
        let to: Vec<Vector3<f64>> = from.iter().map(|x| truth.apply(x)).collect();
        let t = similarity(&from, &to);
        assert!((t.rotation - rotation).norm() < 1e-12);
        assert!((t.scale - 1.05).abs() < 1e-12);
        assert!((t.translation_m - truth.translation_m).norm() < 1e-12);
        assert!(t.residual_rms_m < 1e-12);
        assert!((t.angle_rad() - truth.angle_rad()).abs() < 1e-12);
    }
}

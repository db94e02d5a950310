//! Calibration of the array from baseline-subtracted captures at known magnet poses.
//!
//! # Model
//!
//! Per sensor, raw counts (sensor axes) = `offset + G · B_world(position)`, with `G` the
//! effective gain matrix in counts per tesla and `offset` the baseline capture (ADC offset plus
//! the Earth's field). The magnet's moment is fixed to the rig's (`moment_am2`): the data only
//! fix the product of the moment and the gains, so a different moment would just rescale `G`.
//!
//! # Normalisation (k and M)
//!
//! The paper writes `B = M · diag(1/k) · V` with `V` the counts rotated into world axes by the
//! nominal axes `A` (rows: sensor axes in world), i.e. `V = Aᵀ · V'`. Hence the world-frame gain
//! `W = Aᵀ · G = diag(k) · M⁻¹`. That product has 9 degrees of freedom, not 12, so we fix the
//! rows of `M⁻¹` to unit length: `k_i = |row_i(W)|` and `M = (diag(1/k) · W)⁻¹`. The nominal rig
//! gives `k = counts_per_tesla` on every axis and `M = I`. `G` is the unambiguous quantity;
//! `k` and `M` are reported for comparison with the paper's figures 12–16.
//!
//! # Methods
//!
//! - [`Method::Joint`]: per sensor, one Levenberg–Marquardt fit over position (3) and the full
//!   `G` (9), started at the nominal values ([`joint`]).
//! - [`Method::Paper`]: the alternating scheme of SPEC §6 — `k` in closed form, position by LM,
//!   `M` by linear least squares — for a fixed number of iterations ([`paper`]).
//! - [`Method::Bundle`] (default): the sensors and the magnet poses refined together under a
//!   prior from the platform's tolerance, with a robust loss ([`bundle_adjustment`]). It starts
//!   from the joint fit. It beats `Joint` on held-out poses because the joint fit takes the
//!   platform's placement error (0.5 mm, 0.5°) as exact.
//!
//! Excluded sensors are not fitted (they keep their nominal values and all three channels are
//! marked excluded in the resulting [`ArrayModel`]); excluded channels are left out of every
//! residual; excluded poses are not used. Readings within [`SATURATION_MARGIN_COUNTS`] of an
//! ADC rail (in the pose or in the baseline) are clipped and also left out.
//!
//! Costs are sums of squared residuals in counts², residual = model − measured signal.

pub mod bundle_adjustment;
pub mod freehand;
pub mod joint;
pub mod mounts;
pub mod offsets;
pub mod paper;
pub mod robust;

pub use bundle_adjustment::{
    BundleOptions, MagnetAxisEstimate, MomentEstimate, PlacementTolerance, RefinedPose,
    RobustReport,
};
pub use offsets::{EstimateReason, OffsetEstimate, OffsetsMode, OffsetsPlan, RunBackground};
pub use robust::RobustLoss;

use std::ops::ControlFlow;

use nalgebra::{Matrix3, Vector3};
use sha2::{Digest, Sha256};

use crate::captures::{CaptureSet, MAX_POSITION_M};
use crate::model::{ArrayModel, SensorModel};
use crate::physics::{self, MagnetPose};
use crate::protocol::StepKind;
use crate::rig::Rig;

/// Readings this close to an ADC rail (0 or full scale) are clipped and left out.
pub const SATURATION_MARGIN_COUNTS: f64 = crate::rig::RAIL_MARGIN_COUNTS;

/// Fewest usable poses for a fit (12 unknowns per sensor, 3 residuals per pose).
pub const MIN_POSES: usize = 5;

/// Most iterations of the paper's scheme a fit accepts ([`FitOptions::iterations`]).
pub const MAX_ITERATIONS: usize = 100_000;

/// Fewest distinct magnet positions among the used poses: at one position, the field at the
/// sensors changes only with the direction, which cannot fix where a sensor is.
pub const MIN_POSITIONS: usize = 2;

/// Poses closer than this (metres, and in direction) count as one.
const SAME_POSE_TOLERANCE: f64 = 1e-9;

#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("no baseline capture (a capture with the magnet removed is required)")]
    NoBaseline,
    #[error("the captures have {captures} sensors but the rig {rig_name} has {rig}")]
    SensorCountMismatch {
        rig_name: String,
        rig: usize,
        captures: usize,
    },
    #[error("pose capture {index} (0-based among pose rows) has no magnet pose")]
    PoseMissing { index: usize },
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    #[error("only {got} usable calibration poses; at least {needed} are needed")]
    NotEnoughPoses { got: usize, needed: usize },
    #[error("excluded sensor id {0} is not in the rig")]
    UnknownSensor(u32),
    /// Fewer sensors left to fit than a localization needs ([`crate::rig::MIN_SENSORS`]):
    /// such a calibration could never locate the magnet, so it is not made.
    #[error(
        "only {left} of {total} sensors are left to fit once the exclusions are applied \
         ({excluded} excluded); localization needs at least {needed}, so the fit is not run"
    )]
    TooFewSensors {
        left: usize,
        total: usize,
        excluded: usize,
        needed: usize,
    },
    /// A capture that cannot enter a fit; `row` counts the captures from 1, baselines included
    /// (in a captures CSV without blank lines, file line `row + 1`).
    #[error("capture row {row} ({kind}): {message}")]
    CaptureRow {
        row: usize,
        kind: &'static str,
        message: String,
    },
    #[error(
        "the poses cannot determine a calibration: {message} (a fit needs at least {MIN_POSES} \
         distinct poses at {MIN_POSITIONS} or more positions)"
    )]
    Degenerate { message: String },
    #[error(
        "no usable readings: every reading of the {poses} used poses is at an ADC rail (within \
         {SATURATION_MARGIN_COUNTS} counts of 0 or full scale) in the pose or in the baseline"
    )]
    NoUsableReadings { poses: usize },
    #[error("the fit is unusable: {0}")]
    Unusable(String),
    #[error("calibration cancelled")]
    Cancelled,
    /// The fit would need more memory than the limit ([`crate::memory`]); refused before
    /// anything is allocated.
    #[error(transparent)]
    Memory(#[from] crate::memory::MemoryError),
}

/// One calibration pose: the nominal magnet pose and the raw mean counts captured there.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseObservation {
    pub pose: MagnetPose,
    /// Raw mean counts, 3 per sensor in SPEC order (not baseline-subtracted).
    pub raw_counts: Vec<f64>,
    /// Per-channel standard deviation over the captured frames, when recorded.
    pub std_counts: Option<Vec<f64>>,
    /// The channels' offsets when this pose was captured, interpolated between the baselines
    /// around it ([`crate::drift`]); `None` uses the input's `baseline_counts`.
    pub offset_counts: Option<Vec<f64>>,
}

/// Everything a calibration needs, independent of where it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationInput {
    pub nominal: Rig,
    pub moment_am2: f64,
    /// Raw counts with the magnet removed, 3 per sensor: the mean of the baselines (the
    /// bundle's offsets).
    pub baseline_counts: Vec<f64>,
    /// How the offsets drifted between the baselines, when the captures had more than one.
    pub drift: Option<crate::drift::DriftReport>,
    /// Noise per channel over the baseline frames (RMS of the baselines' `_std` columns), when
    /// the captures recorded it; the bundle carries it for localization's weights.
    pub baseline_noise_counts: Option<Vec<f64>>,
    pub poses: Vec<PoseObservation>,
    /// Channels (3 · sensor index + axis) to leave out of every residual.
    pub excluded_channels: Vec<usize>,
    /// Sensor ids not to fit.
    pub excluded_sensors: Vec<u32>,
    /// Indices into `poses` not to use.
    pub excluded_poses: Vec<usize>,
    /// Whether the fit estimates the offsets (and per-run backgrounds) instead of taking them
    /// from the baselines ([`offsets`]); the default takes the baselines, as before.
    pub offsets: OffsetsPlan,
    /// How each pose's holder sits (declared mount rolls); the default: every mount alike.
    pub holder: HolderPlan,
    /// Each pose's own prior tolerance about its nominal pose, index as `poses`; empty, or
    /// `None` for a pose: the fixture's placement tolerance (the bundle options'). A pose not
    /// placed on the platform (a freehand frame, its nominal pose only where the nominal model
    /// located it) has its own, loose one (SPEC §6.2).
    pub pose_tolerances: Vec<Option<PoseTolerance>>,
}

/// A prior σ about a pose's nominal place: per position coordinate and per direction
/// component.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseTolerance {
    pub position_m: f64,
    pub angle_rad: f64,
}

/// How the magnet sits in each pose's holder (SPEC §6.1, "Mounts that differ").
#[derive(Debug, Clone, PartialEq, Default)]
pub struct HolderPlan {
    /// Each pose's holder frame, index as `CalibrationInput::poses`; empty, or `None` for a
    /// pose: the shortest rotation onto its nominal direction ([`crate::holder`]).
    pub pose_frames: Vec<Option<nalgebra::Rotation3<f64>>>,
    /// Each pose's declared mount roll (rad), as `pose_frames`; empty: none.
    pub pose_rolls_rad: Vec<f64>,
}

impl HolderPlan {
    /// The plan for mounts that sit rolled by `roll_of(nominal direction)` (rad, 0: as today).
    pub fn with_rolls(poses: &[PoseObservation], roll_of: impl Fn(&Vector3<f64>) -> f64) -> Self {
        let pose_rolls_rad: Vec<f64> = poses.iter().map(|p| roll_of(&p.pose.direction)).collect();
        HolderPlan {
            pose_frames: poses
                .iter()
                .zip(&pose_rolls_rad)
                .map(|(p, &r)| {
                    (r != 0.0).then(|| crate::holder::world_from_mount(&p.pose.direction, r))
                })
                .collect(),
            pose_rolls_rad,
        }
    }

    /// The declared roll of pose `index` (rad).
    pub fn roll_rad(&self, index: usize) -> f64 {
        self.pose_rolls_rad.get(index).copied().unwrap_or(0.0)
    }
}

impl CalibrationInput {
    /// Adds a session's exclusions to this input built from `captures`: what they leave out
    /// is decided by [`crate::exclusions::SuggestedExclusions::fit_lists`]; each list stays
    /// sorted, once.
    pub fn apply_exclusions(
        &mut self,
        exclusions: &crate::exclusions::SuggestedExclusions,
        captures: &crate::captures::CaptureSet,
    ) {
        let lists = exclusions.fit_lists(&self.nominal, captures);
        self.excluded_sensors.extend(lists.sensors);
        self.excluded_channels.extend(lists.channels);
        self.excluded_poses.extend(lists.poses);
        for list in [&mut self.excluded_channels, &mut self.excluded_poses] {
            list.sort_unstable();
            list.dedup();
        }
        self.excluded_sensors.sort_unstable();
        self.excluded_sensors.dedup();
    }

    /// The working volume of this calibration: the rig's `[volume]`, or one derived from the
    /// poses (or the sensors' layout) by [`crate::volume::resolve`]; the bundle records it.
    pub fn working_volume(&self) -> (crate::volume::WorkingVolume, crate::volume::VolumeSource) {
        let poses: Vec<nalgebra::Vector3<f64>> =
            self.poses.iter().map(|p| p.pose.position_m).collect();
        self.nominal.working_volume(&poses)
    }

    /// Builds the input from a capture set: the mean baseline, and the `pose` rows (the `test`
    /// rows are held out for evaluation and ignored here). The counts must be in the rig's
    /// sensor order: a captures CSV read from another tool is put there by sensor id with
    /// [`CaptureSet::for_sensor_ids`]. Rows that cannot enter a fit (non-finite counts, a pose
    /// off the platform) are refused naming the row, and so are poses that cannot determine
    /// a calibration ([`MIN_POSES`] distinct poses at [`MIN_POSITIONS`] positions).
    pub fn from_captures(rig: &Rig, captures: &CaptureSet) -> Result<Self, CalibrationError> {
        Self::from_captures_with(rig, captures, OffsetsMode::Baselines)
    }

    /// [`Self::from_captures`] with the offsets taken as `mode` says: one rule for every
    /// caller ([`OffsetsMode::Auto`]: the baselines when there are some, else estimated). An
    /// input that estimates starts from the baselines' mean when there is one, else from the
    /// chain's zero-field counts, and uses no drift.
    pub fn from_captures_with(
        rig: &Rig,
        captures: &CaptureSet,
        mode: OffsetsMode,
    ) -> Result<Self, CalibrationError> {
        let has_baseline = captures.baseline_counts().is_some();
        let estimate = match mode {
            OffsetsMode::Baselines => None,
            OffsetsMode::Auto if has_baseline => None,
            OffsetsMode::Auto => Some(EstimateReason::NoBaseline),
            OffsetsMode::Estimate if has_baseline => Some(EstimateReason::Asked),
            OffsetsMode::Estimate => Some(EstimateReason::NoBaseline),
        };
        if captures.sensor_count != rig.sensor_count() {
            return Err(CalibrationError::SensorCountMismatch {
                rig_name: rig.name.clone(),
                rig: rig.sensor_count(),
                captures: captures.sensor_count,
            });
        }
        let baseline_counts = match (captures.baseline_counts(), estimate) {
            (Some(b), _) => b,
            (None, Some(_)) => vec![rig.readout.zero_field_counts(); rig.channel_count()],
            (None, None) => return Err(CalibrationError::NoBaseline),
        };
        let n = rig.channel_count();
        for (i, c) in captures.captures.iter().enumerate() {
            if c.kind == StepKind::Test {
                continue;
            }
            let row_err = |message: String| CalibrationError::CaptureRow {
                row: i + 1,
                kind: c.kind.as_str(),
                message,
            };
            check_counts("counts", &c.mean_counts, n).map_err(|e| row_err(e.to_string()))?;
            if let Some(p) = &c.pose
                && let Err(message) = check_pose(p)
            {
                return Err(row_err(message));
            }
        }
        // The offsets of each pose from the baselines around it in time (one rule, in
        // `drift`); a single baseline is the same offset for every pose.
        let track = crate::drift::OffsetTrack::from_captures(captures);
        let drifting = track
            .as_ref()
            .filter(|t| t.baseline_count() > 1 && estimate.is_none());
        let mut poses = Vec::new();
        for (index, (row, c)) in captures
            .captures
            .iter()
            .enumerate()
            .filter(|(_, c)| c.kind == StepKind::Pose)
            .enumerate()
        {
            let pose = c.pose.ok_or(CalibrationError::PoseMissing { index })?;
            poses.push(PoseObservation {
                pose,
                raw_counts: c.mean_counts.clone(),
                std_counts: c.std_counts.clone(),
                offset_counts: drifting.map(|t| t.offsets_for_capture(row)),
            });
        }
        // Pooled over the baselines that recorded a spread (a frame's noise, not the mean's).
        let baseline_noise_counts = captures.baseline_noise_counts();
        let input = CalibrationInput {
            nominal: rig.clone(),
            moment_am2: rig.magnet.moment_am2,
            baseline_counts,
            drift: drifting.map(|t| t.report(&rig.readout)),
            baseline_noise_counts,
            poses,
            excluded_channels: Vec::new(),
            excluded_sensors: Vec::new(),
            excluded_poses: Vec::new(),
            offsets: OffsetsPlan {
                estimate,
                ..OffsetsPlan::default()
            },
            holder: HolderPlan::default(),
            pose_tolerances: Vec::new(),
        };
        input.validate()?;
        Ok(input)
    }

    pub fn channel_count(&self) -> usize {
        self.nominal.channel_count()
    }

    /// Checks shapes, finiteness and the exclusion lists.
    pub fn validate(&self) -> Result<(), CalibrationError> {
        let n = self.channel_count();
        let invalid = |field: String, message: String| CalibrationError::Invalid { field, message };
        if !self.moment_am2.is_finite() || self.moment_am2 <= 0.0 {
            return Err(invalid(
                "moment_am2".into(),
                format!("must be a positive number, got {}", self.moment_am2),
            ));
        }
        check_counts("baseline_counts", &self.baseline_counts, n)?;
        for (i, p) in self.poses.iter().enumerate() {
            check_counts(&format!("poses[{i}].raw_counts"), &p.raw_counts, n)?;
            if let Some(o) = &p.offset_counts {
                check_counts(&format!("poses[{i}].offset_counts"), o, n)?;
            }
            if let Some(s) = &p.std_counts {
                check_counts(&format!("poses[{i}].std_counts"), s, n)?;
            }
            if let Err(message) = check_pose(&p.pose) {
                return Err(invalid(format!("poses[{i}].pose"), message));
            }
        }
        if let Some(&c) = self.excluded_channels.iter().find(|&&c| c >= n) {
            return Err(invalid(
                "excluded_channels".into(),
                format!("channel {c} is out of range (the rig has {n} channels)"),
            ));
        }
        if let Some(&p) = self.excluded_poses.iter().find(|&&p| p >= self.poses.len()) {
            return Err(invalid(
                "excluded_poses".into(),
                format!("pose {p} is out of range ({} poses)", self.poses.len()),
            ));
        }
        for &id in &self.excluded_sensors {
            if self.nominal.sensor_index(id).is_none() {
                return Err(CalibrationError::UnknownSensor(id));
            }
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        for (i, t) in self.pose_tolerances.iter().enumerate() {
            if let Some(t) = t
                && !(positive(t.position_m) && positive(t.angle_rad))
            {
                return Err(invalid(
                    format!("pose_tolerances[{i}]"),
                    format!(
                        "must be positive numbers, got {} m and {} rad",
                        t.position_m, t.angle_rad
                    ),
                ));
            }
        }
        self.offsets.check(self.poses.len())?;
        let used = self.used_pose_indices();
        if used.len() < MIN_POSES {
            return Err(CalibrationError::NotEnoughPoses {
                got: used.len(),
                needed: MIN_POSES,
            });
        }
        self.check_pose_spread(&used)
    }

    /// Refuses used poses that cannot determine a calibration: fewer than [`MIN_POSES`]
    /// distinct poses, or all at fewer than [`MIN_POSITIONS`] positions.
    fn check_pose_spread(&self, used: &[usize]) -> Result<(), CalibrationError> {
        let same = |a: &Vector3<f64>, b: &Vector3<f64>| (a - b).norm() <= SAME_POSE_TOLERANCE;
        let mut positions: Vec<Vector3<f64>> = Vec::new();
        let mut distinct: Vec<MagnetPose> = Vec::new();
        for &i in used {
            let p = &self.poses[i].pose;
            if !positions.iter().any(|q| same(q, &p.position_m)) {
                positions.push(p.position_m);
            }
            if !distinct
                .iter()
                .any(|q| same(&q.position_m, &p.position_m) && same(&q.direction, &p.direction))
            {
                distinct.push(*p);
            }
            // Enough is enough: the lists would otherwise grow with the poses, and the
            // search over them with the square of the poses.
            if positions.len() >= MIN_POSITIONS && distinct.len() >= MIN_POSES {
                return Ok(());
            }
        }
        if positions.len() < MIN_POSITIONS {
            let at = positions.first().map(|p| p * 1e3).unwrap_or_default();
            return Err(CalibrationError::Degenerate {
                message: format!(
                    "all {} used poses are at one position (x {:.1}, y {:.1}, z {:.1} mm)",
                    used.len(),
                    at.x,
                    at.y,
                    at.z
                ),
            });
        }
        if distinct.len() < MIN_POSES {
            return Err(CalibrationError::Degenerate {
                message: format!(
                    "the {} used poses are only {} distinct poses",
                    used.len(),
                    distinct.len()
                ),
            });
        }
        Ok(())
    }

    /// The offsets subtracted from pose `index`'s raw counts: its own (drift) or the mean
    /// baseline.
    pub fn pose_offsets(&self, index: usize) -> &[f64] {
        self.poses[index]
            .offset_counts
            .as_deref()
            .unwrap_or(&self.baseline_counts)
    }

    /// Indices of the poses the fit uses.
    pub fn used_pose_indices(&self) -> Vec<usize> {
        // A mask, not `excluded_poses.contains` per pose: that is poses × exclusions.
        let mut used = vec![true; self.poses.len()];
        for &p in &self.excluded_poses {
            if let Some(u) = used.get_mut(p) {
                *u = false;
            }
        }
        (0..self.poses.len()).filter(|&i| used[i]).collect()
    }

    pub fn is_sensor_excluded(&self, index: usize) -> bool {
        self.excluded_sensors
            .contains(&self.nominal.sensors[index].id)
    }

    /// SHA-256 (hex) of the data a fit depends on: moment, baseline, poses, counts, exclusions.
    pub fn digest_hex(&self) -> String {
        let mut h = Sha256::new();
        h.update(b"magcal-calibration-input-v1");
        h.update(self.nominal.name.as_bytes());
        for s in &self.nominal.sensors {
            h.update(s.id.to_le_bytes());
            for v in s.position_m.iter().chain(s.axes.iter()) {
                h.update(v.to_le_bytes());
            }
        }
        h.update(self.moment_am2.to_le_bytes());
        // A finite magnet changes the model (a dipole adds nothing: old digests stay).
        let shape = &self.nominal.magnet.shape;
        if !shape.is_dipole() {
            h.update(shape.name().as_bytes());
            for (_, v) in shape.sizes_m() {
                h.update(v.to_le_bytes());
            }
        }
        for v in &self.baseline_counts {
            h.update(v.to_le_bytes());
        }
        for p in &self.poses {
            for v in p.pose.position_m.iter().chain(p.pose.direction.iter()) {
                h.update(v.to_le_bytes());
            }
            for v in &p.raw_counts {
                h.update(v.to_le_bytes());
            }
            // Only when present, so digests of inputs without drift stay as they were.
            if let Some(offsets) = &p.offset_counts {
                h.update(b"offsets");
                for v in offsets {
                    h.update(v.to_le_bytes());
                }
            }
        }
        for c in &self.excluded_channels {
            h.update((*c as u64).to_le_bytes());
        }
        for s in &self.excluded_sensors {
            h.update(s.to_le_bytes());
        }
        for p in &self.excluded_poses {
            h.update((*p as u64).to_le_bytes());
        }
        // Only when estimating, so digests of inputs that take the baselines stay as they were.
        if self.offsets.estimate.is_some() {
            h.update(b"estimated offsets");
            for r in &self.offsets.pose_runs {
                h.update((*r as u64).to_le_bytes());
            }
            for l in &self.offsets.run_labels {
                h.update(l.as_bytes());
                h.update([0]);
            }
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }

    /// The per-sensor data the solvers work on (excluded sensors left out).
    pub(crate) fn sensor_problems(&self) -> Vec<SensorProblem> {
        let used_poses = self.used_pose_indices();
        let at_rail = |raw: f64| self.nominal.readout.is_at_rail(raw);
        let poses: Vec<MagnetPose> = used_poses.iter().map(|&p| self.poses[p].pose).collect();
        self.nominal
            .sensors
            .iter()
            .enumerate()
            .filter(|(i, _)| !self.is_sensor_excluded(*i))
            .map(|(i, s)| {
                let used = [0, 1, 2].map(|a| !self.excluded_channels.contains(&(3 * i + a)));
                let signal_counts = used_poses
                    .iter()
                    .map(|&p| {
                        let raw = &self.poses[p].raw_counts;
                        let offsets = self.pose_offsets(p);
                        Vector3::from_fn(|a, _| raw[3 * i + a] - offsets[3 * i + a])
                    })
                    .collect();
                let baseline_at_rail = [0, 1, 2].map(|a| at_rail(self.baseline_counts[3 * i + a]));
                let valid = used_poses
                    .iter()
                    .map(|&p| {
                        let raw = &self.poses[p].raw_counts;
                        [0, 1, 2]
                            .map(|a| used[a] && !baseline_at_rail[a] && !at_rail(raw[3 * i + a]))
                    })
                    .collect();
                SensorProblem {
                    index: i,
                    id: s.id,
                    nominal_position_m: s.position_m,
                    axes: s.axes,
                    used,
                    poses: poses.clone(),
                    signal_counts,
                    valid,
                    magnet: self.nominal.magnet.shape,
                }
            })
            .collect()
    }
}

/// A magnet pose a fit can use: finite, within [`MAX_POSITION_M`] of the origin on every
/// axis, with a unit direction.
fn check_pose(pose: &MagnetPose) -> Result<(), String> {
    let p = &pose.position_m;
    if p.iter().any(|v| !v.is_finite()) || pose.direction.iter().any(|v| !v.is_finite()) {
        return Err(format!(
            "the magnet pose is not finite (position {:?}, direction {:?})",
            p.as_slice(),
            pose.direction.as_slice()
        ));
    }
    if let Some((axis, v)) = ["x", "y", "z"]
        .iter()
        .zip(p.iter())
        .find(|(_, v)| v.abs() > MAX_POSITION_M)
    {
        return Err(format!(
            "magnet position {axis} = {v} m is beyond ±{MAX_POSITION_M} m"
        ));
    }
    if (pose.direction.norm() - 1.0).abs() > 1e-6 {
        return Err("the magnet direction is not a unit vector".into());
    }
    Ok(())
}

fn check_counts(field: &str, values: &[f64], n: usize) -> Result<(), CalibrationError> {
    if values.len() != n {
        return Err(CalibrationError::Invalid {
            field: field.to_string(),
            message: format!("has {} values, expected {n}", values.len()),
        });
    }
    if let Some(c) = values.iter().position(|v| !v.is_finite()) {
        return Err(CalibrationError::Invalid {
            field: field.to_string(),
            message: format!("channel {} is not finite", crate::captures::channel_name(c)),
        });
    }
    Ok(())
}

/// One sensor's share of the data: its signal at every used pose.
#[derive(Debug, Clone)]
pub(crate) struct SensorProblem {
    /// Index of the sensor in the rig.
    pub index: usize,
    pub id: u32,
    pub nominal_position_m: Vector3<f64>,
    /// Nominal axes (rows: sensor axes in world).
    pub axes: Matrix3<f64>,
    /// Which of the three channels enter the residuals.
    pub used: [bool; 3],
    pub poses: Vec<MagnetPose>,
    /// Baseline-subtracted counts (sensor axes), one per entry of `poses`.
    pub signal_counts: Vec<Vector3<f64>>,
    /// Which readings enter the residuals: used channels, not clipped at an ADC rail.
    pub valid: Vec<[bool; 3]>,
    /// The magnet the rig names (SPEC §3.1).
    pub magnet: crate::magnet::MagnetShape,
}

impl SensorProblem {
    /// The field of the rig's magnet ([`crate::magnet::MagnetShape::field_t`]).
    pub fn field_t(
        &self,
        strength_tm3: f64,
        pose: &MagnetPose,
        point_m: &Vector3<f64>,
    ) -> Vector3<f64> {
        self.magnet.field_t(strength_tm3, pose, point_m)
    }

    /// The field of the rig's magnet and its Jacobians.
    pub fn field_with_jacobians(
        &self,
        strength_tm3: f64,
        pose: &MagnetPose,
        point_m: &Vector3<f64>,
    ) -> crate::physics::FieldJacobians {
        self.magnet
            .field_with_jacobians(strength_tm3, pose, point_m)
    }

    pub fn residual_count(&self) -> usize {
        self.valid.iter().flatten().filter(|&&v| v).count()
    }

    /// Sum of squared residuals (counts²) over the used channels.
    pub fn cost(&self, strength_tm3: f64, position_m: &Vector3<f64>, gain: &Matrix3<f64>) -> f64 {
        self.poses
            .iter()
            .zip(&self.signal_counts)
            .map(|(pose, v)| {
                let r = gain * self.field_t(strength_tm3, pose, position_m) - v;
                (0..3)
                    .filter(|&a| self.used[a])
                    .map(|a| r[a] * r[a])
                    .sum::<f64>()
            })
            .sum()
    }
}

/// Which solver to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// Per sensor one LM over position and the full gain matrix.
    Joint,
    /// The paper's alternating scheme (SPEC §6).
    Paper,
    /// Sensors and magnet poses refined together, robustly (see [`bundle_adjustment`]). The
    /// default: it beats `Joint` on held-out poses (tests/calibration_simulated.rs).
    #[default]
    Bundle,
}

impl Method {
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Joint => "joint",
            Method::Paper => "paper",
            Method::Bundle => "bundle",
        }
    }

    pub fn parse(s: &str) -> Option<Method> {
        match s {
            "joint" => Some(Method::Joint),
            "paper" => Some(Method::Paper),
            "bundle" => Some(Method::Bundle),
            _ => None,
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    pub method: Method,
    /// Iterations of the paper's scheme.
    pub iterations: usize,
    /// Settings of [`Method::Bundle`].
    pub bundle: BundleOptions,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            method: Method::default(),
            iterations: 200,
            bundle: BundleOptions::default(),
        }
    }
}

impl FitOptions {
    pub fn with_method(method: Method) -> Self {
        Self {
            method,
            ..Self::default()
        }
    }

    /// Checks the settings a user can set: iterations in 1 ..= [`MAX_ITERATIONS`], the bundle
    /// method's priors positive and finite.
    pub fn validate(&self) -> Result<(), CalibrationError> {
        let invalid = |field: &str, message: String| CalibrationError::Invalid {
            field: field.to_string(),
            message,
        };
        if !(1..=MAX_ITERATIONS).contains(&self.iterations) {
            return Err(invalid(
                "iterations",
                format!("{} is not in 1 … {MAX_ITERATIONS}", self.iterations),
            ));
        }
        for (field, v) in [
            ("bundle.prior_position_m", self.bundle.prior_position_m),
            ("bundle.prior_angle_rad", self.bundle.prior_angle_rad),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(
                    field,
                    format!("must be a positive number, got {v}"),
                ));
            }
        }
        if !(1..=MAX_ITERATIONS).contains(&self.bundle.max_iterations) {
            return Err(invalid(
                "bundle.max_iterations",
                format!(
                    "{} is not in 1 … {MAX_ITERATIONS}",
                    self.bundle.max_iterations
                ),
            ));
        }
        Ok(())
    }
}

/// A progress report; `Copy` so a worker can forward it cheaply. `new_records` borrows the
/// solver's history, so a GUI can draw the convergence curves while the fit runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitProgress<'a> {
    pub method: Method,
    /// Steps done so far (paper: iterations; joint: sensors fitted; bundle: LM iterations, after
    /// the joint start has reported as `Method::Joint`).
    pub iteration: usize,
    /// Steps in all.
    pub total: usize,
    /// Total cost (counts²) of the current estimate over the sensors fitted so far.
    pub cost: f64,
    /// RMS residual (counts) matching `cost`.
    pub rms_counts: f64,
    /// History records completed since the previous report (paper and bundle: one per step;
    /// joint: all of them with its last report, since its per-sensor iterates are aligned only
    /// once every sensor is done).
    pub new_records: &'a [IterationRecord],
}

impl FitProgress<'_> {
    /// The report without its records, to keep beyond the callback.
    pub fn summary(&self) -> FitProgress<'static> {
        FitProgress {
            method: self.method,
            iteration: self.iteration,
            total: self.total,
            cost: self.cost,
            rms_counts: self.rms_counts,
            new_records: &[],
        }
    }

    pub fn fraction(&self) -> f64 {
        if self.total == 0 {
            1.0
        } else {
            self.iteration as f64 / self.total as f64
        }
    }
}

/// The paper's parameters of one sensor at one point of the fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorParams {
    /// Sensitivities along the corrected world axes, counts per tesla.
    pub k: Vector3<f64>,
    pub position_m: Vector3<f64>,
    /// Direction/misalignment matrix (paper eq. 9).
    pub m: Matrix3<f64>,
}

impl SensorParams {
    /// Decomposes a gain matrix under the module's normalisation.
    pub fn from_gain(axes: &Matrix3<f64>, position_m: Vector3<f64>, gain: &Matrix3<f64>) -> Self {
        let (k, m) = decompose_gain(axes, gain);
        SensorParams { k, position_m, m }
    }
}

/// One snapshot of the fit (the data behind the paper's figs. 12–16).
#[derive(Debug, Clone, PartialEq)]
pub struct IterationRecord {
    pub iteration: usize,
    /// Total cost (counts²) over all fitted sensors.
    pub total_cost: f64,
    /// One entry per fitted sensor, in the order of [`CalibrationResult::sensors`] that have
    /// `fitted == true`.
    pub sensors: Vec<SensorParams>,
    /// The array index (into the rig's sensors) of each entry of `sensors`.
    pub sensor_indices: Vec<usize>,
}

impl IterationRecord {
    /// The parameters of the sensor at array index `sensor_index`, if it was fitted.
    pub fn params_of(&self, sensor_index: usize) -> Option<&SensorParams> {
        let k = self
            .sensor_indices
            .iter()
            .position(|&i| i == sensor_index)?;
        self.sensors.get(k)
    }
}

/// The calibrated parameters of one sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorCalibration {
    pub id: u32,
    pub position_m: Vector3<f64>,
    /// Sensitivities (counts per tesla) under the module's normalisation.
    pub k: Vector3<f64>,
    pub m: Matrix3<f64>,
    /// counts = offset + G · B_world (rows: sensor axes).
    pub gain_counts_per_tesla: Matrix3<f64>,
    pub offset_counts: Vector3<f64>,
    /// RMS of the used residuals at the solution (counts); 0 when not fitted.
    pub residual_rms_counts: f64,
    /// False for excluded sensors, which keep their nominal values.
    pub fitted: bool,
    /// 1-σ parameter uncertainties from the fit's covariance, when the method gives them.
    pub std: Option<ParameterStd>,
}

/// 1-σ standard deviations of a sensor's parameters (from `σ² (JᵀJ)⁻¹`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParameterStd {
    pub position_m: Vector3<f64>,
    /// Entry-wise, rows as in `gain_counts_per_tesla`; 0 for rows of excluded channels.
    pub gain_counts_per_tesla: Matrix3<f64>,
}

use crate::exclusions::{Exclusion, ExclusionTarget};

#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationResult {
    pub method: Method,
    pub moment_am2: f64,
    /// Every sensor of the rig, in rig order.
    pub sensors: Vec<SensorCalibration>,
    /// Channels the model must ignore (input exclusions and all channels of excluded sensors).
    pub excluded_channels: Vec<usize>,
    /// What was left out and why.
    pub exclusions: Vec<Exclusion>,
    pub history: Vec<IterationRecord>,
    /// Final total cost (counts²).
    pub total_cost: f64,
    /// Number of residuals behind `total_cost`.
    pub residual_count: usize,
    /// The calibration poses as refined by the bundle adjustment (empty for other methods).
    pub refined_poses: Vec<RefinedPose>,
    /// What the robust bundle adjustment trusted less (`None` for other methods).
    pub robust: Option<RobustReport>,
    /// The magnet model the fit used (the rig's, SPEC §3.1).
    pub magnet: crate::magnet::MagnetShape,
    /// The offsets the fit estimated, when it did ([`offsets`]); `None`: from the baselines.
    pub offsets: Option<OffsetEstimate>,
    /// The magnetisation's tilt per orientation, from the refined poses (bundle method;
    /// empty for the others): health compares them ([`mounts`]).
    pub orientation_tilts: Vec<crate::holder::OrientationTilt>,
    /// Refits of the per-orientation model ([`BundleOptions::per_orientation_axis`]); 0: the
    /// tilt was shared by every mount.
    pub per_orientation_rounds: usize,
    /// The fitted sensors' joint covariance, when the bundle adjustment was asked for it
    /// ([`BundleOptions::joint_sensor_covariance`]).
    pub sensor_covariance: Option<SensorCovariance>,
}

/// The fitted sensors' joint covariance, the poses marginalised (the bundle adjustment's, in
/// the frame it fitted in).
#[derive(Debug, Clone, PartialEq)]
pub struct SensorCovariance {
    /// Rig index of each block's sensor, in block order.
    pub sensors: Vec<usize>,
    /// 12 rows and columns per sensor: its position x, y, z (m), then its gain matrix row by
    /// row (counts per tesla).
    pub matrix: nalgebra::DMatrix<f64>,
}

impl CalibrationResult {
    /// RMS over all used residuals (counts).
    /// What the fit left out or trusted less, one line each: exclusions with their reasons,
    /// how far the poses were refined, down-weighted channels and poses, clipped readings. The
    /// CLI prints these, the GUI lists them, the report includes them.
    pub fn robustness_lines(&self) -> Vec<String> {
        let mut lines = Vec::new();
        for e in &self.exclusions {
            let what = match e.item {
                ExclusionTarget::Sensor { id } => format!("sensor {id}"),
                ExclusionTarget::Channel { index } => {
                    format!("channel {}", crate::captures::channel_name(index))
                }
                ExclusionTarget::Pose { index } => format!("pose {index}"),
            };
            lines.push(format!("excluded {what}: {}", e.reason));
        }
        if !self.refined_poses.is_empty() {
            let n = self.refined_poses.len() as f64;
            let mean_mm = self.refined_poses.iter().map(|p| p.shift_m).sum::<f64>() / n * 1e3;
            let mut line = format!("poses refined {mean_mm:.2} mm from nominal on average");
            if let Some(w) = self
                .refined_poses
                .iter()
                .max_by(|a, b| a.shift_m.total_cmp(&b.shift_m))
            {
                line.push_str(&format!(
                    ", pose {} moved most ({:.2} mm, {:.2}°)",
                    w.index,
                    w.shift_m * 1e3,
                    w.angle_rad.to_degrees()
                ));
            }
            lines.push(line);
        }
        if let Some(robust) = &self.robust {
            lines.push(robust.placement.describe());
            if let Some(axis) = &robust.magnet_axis {
                lines.push(axis.describe());
            }
            if let Some(moment) = &robust.moment {
                lines.push(moment.describe());
            }
            for (channel, weight) in &robust.downweighted_channels {
                lines.push(format!(
                    "down-weighted channel {} to {weight:.2}",
                    crate::captures::channel_name(*channel)
                ));
            }
            for (pose, weight) in &robust.downweighted_poses {
                let at = self
                    .refined_poses
                    .iter()
                    .find(|p| p.index == *pose)
                    .map(|p| {
                        let n = p.nominal.position_m * 1e3;
                        format!(
                            " (nominal x {:+.0}, y {:.0}, z {:+.0} mm; refined {:.1} mm away)",
                            n.x,
                            n.y,
                            n.z,
                            p.shift_m * 1e3
                        )
                    })
                    .unwrap_or_default();
                lines.push(format!("down-weighted pose {pose}{at} to {weight:.2}"));
            }
            for (channel, readings) in &robust.clipped_readings {
                lines.push(format!(
                    "left out {readings} clipped reading{} of {}",
                    if *readings == 1 { "" } else { "s" },
                    crate::captures::channel_name(*channel)
                ));
            }
        }
        // Estimated offsets (SPEC §6.1.1) and the mounts (§6.1.2).
        if let Some(offsets) = &self.offsets {
            lines.push(offsets.describe());
            lines.extend(offsets.background_lines());
        }
        lines.extend(mounts::summary_lines(self));
        lines
    }

    pub fn rms_counts(&self) -> f64 {
        rms(self.total_cost, self.residual_count)
    }

    /// Fails unless the result can be used: at least [`crate::rig::MIN_SENSORS`] sensors
    /// fitted (what a localization needs), and every number of
    /// every fitted sensor (and the moment and total cost) finite. [`calibrate`] checks this
    /// before returning, so a result from it is usable.
    pub fn check_usable(&self) -> Result<(), CalibrationError> {
        let unusable = |m: String| Err(CalibrationError::Unusable(m));
        let fitted = self.sensors.iter().filter(|s| s.fitted).count();
        // Fewer than a localization needs is no calibration either (`rig::MIN_SENSORS`).
        if fitted < crate::rig::MIN_SENSORS {
            let excluded = self
                .exclusions
                .iter()
                .filter(|e| matches!(e.item, ExclusionTarget::Sensor { .. }))
                .count();
            return unusable(format!(
                "only {fitted} of {} sensors were fitted ({excluded} excluded, the others had \
                 no usable readings); localization needs at least {}",
                self.sensors.len(),
                crate::rig::MIN_SENSORS
            ));
        }
        if !self.moment_am2.is_finite() || self.moment_am2 <= 0.0 {
            return unusable(format!("the magnet moment is {} A·m²", self.moment_am2));
        }
        if !self.total_cost.is_finite() {
            return unusable(format!("the total cost is {}", self.total_cost));
        }
        for s in self.sensors.iter().filter(|s| s.fitted) {
            let mut fields: Vec<(&str, Vec<f64>)> = vec![
                ("position_m", s.position_m.iter().copied().collect()),
                ("k", s.k.iter().copied().collect()),
                ("m", s.m.iter().copied().collect()),
                (
                    "gain_counts_per_tesla",
                    s.gain_counts_per_tesla.iter().copied().collect(),
                ),
                ("offset_counts", s.offset_counts.iter().copied().collect()),
                ("residual_rms_counts", vec![s.residual_rms_counts]),
            ];
            if let Some(std) = &s.std {
                fields.push(("position_std_m", std.position_m.iter().copied().collect()));
                fields.push((
                    "gain_std_counts_per_tesla",
                    std.gain_counts_per_tesla.iter().copied().collect(),
                ));
            }
            for (name, values) in fields {
                if let Some(v) = values.iter().find(|v| !v.is_finite()) {
                    return unusable(format!("sensor {}: {name} is not finite ({v})", s.id));
                }
            }
        }
        Ok(())
    }

    /// The calibrated array as the localization and the simulator consume it.
    pub fn array_model(&self) -> ArrayModel {
        let sensors = self
            .sensors
            .iter()
            .map(|s| SensorModel {
                id: s.id,
                position_m: s.position_m,
                gain_counts_per_tesla: s.gain_counts_per_tesla,
                offset_counts: s.offset_counts,
            })
            .collect();
        ArrayModel::new(sensors, self.moment_am2, self.magnet)
            .excluding(self.excluded_channels.clone())
            .with_holder(self.magnet_axis(), self.mounts())
    }

    /// How the magnet sat in each mount, as the fit modelled it (SPEC §6.1.2): the
    /// per-orientation tilts when it estimated them, the declared mount rolls with the shared
    /// axis, or nothing (every mount alike). The bundle records the same
    /// ([`crate::bundle::CalibrationBundle::orientation_tilts`]).
    pub fn mounts(&self) -> crate::holder::MountModel {
        let per_orientation = self.per_orientation_rounds > 0;
        let rolled = self.orientation_tilts.iter().any(|t| t.roll_rad != 0.0);
        crate::holder::MountModel {
            tilts: if per_orientation || rolled {
                self.orientation_tilts.clone()
            } else {
                Vec::new()
            },
            per_orientation,
        }
    }

    /// The magnet's axis in its holder as the fit found it (aligned when not estimated).
    pub fn magnet_axis(&self) -> crate::holder::MagnetAxis {
        self.robust
            .as_ref()
            .and_then(|r| r.magnet_axis)
            .map(|e| e.axis)
            .unwrap_or_default()
    }
}

pub(crate) fn rms(cost: f64, count: usize) -> f64 {
    if count == 0 {
        0.0
    } else {
        (cost / count as f64).sqrt()
    }
}

/// `(k, M)` from a gain matrix `G` and the nominal axes `A`: `W = Aᵀ G = diag(k) M⁻¹`, rows of
/// `M⁻¹` unit length. A singular `W` (a dead sensor) gives `M = I`.
pub fn decompose_gain(axes: &Matrix3<f64>, gain: &Matrix3<f64>) -> (Vector3<f64>, Matrix3<f64>) {
    let w = axes.transpose() * gain;
    let k = Vector3::from_fn(|i, _| w.row(i).norm());
    let mut n = w;
    for i in 0..3 {
        if k[i] > 0.0 {
            let row = w.row(i) / k[i];
            n.set_row(i, &row);
        }
    }
    let m = n.try_inverse().unwrap_or_else(Matrix3::identity);
    (k, m)
}

/// `G = A · diag(k) · M⁻¹`, the inverse of [`decompose_gain`].
pub fn compose_gain(axes: &Matrix3<f64>, k: &Vector3<f64>, m: &Matrix3<f64>) -> Matrix3<f64> {
    let n = m.try_inverse().unwrap_or_else(Matrix3::identity);
    axes * Matrix3::from_diagonal(k) * n
}

/// What a solver returns per fitted sensor.
#[derive(Debug, Clone)]
pub(crate) struct SensorFit {
    pub index: usize,
    pub position_m: Vector3<f64>,
    pub gain: Matrix3<f64>,
    pub cost: f64,
    pub residual_count: usize,
    pub std: Option<ParameterStd>,
}

/// Runs the chosen method. `progress` is called after every step; returning
/// `ControlFlow::Break(())` cancels the fit with [`CalibrationError::Cancelled`].
pub fn calibrate(
    input: &CalibrationInput,
    options: &FitOptions,
    progress: &mut dyn FnMut(&FitProgress<'_>) -> ControlFlow<()>,
) -> Result<CalibrationResult, CalibrationError> {
    options.validate()?;
    input.validate()?;
    check_memory(input, options, crate::memory::limit_bytes()?)?;
    let problems = input.sensor_problems();
    // The localization rule (`ArrayModel::usable_sensor_count` against `MIN_SENSORS`): a
    // sensor counts when one of its channels is left in.
    let left = problems
        .iter()
        .filter(|p| p.used.iter().any(|&u| u))
        .count();
    if left < crate::rig::MIN_SENSORS {
        let total = input.nominal.sensor_count();
        return Err(CalibrationError::TooFewSensors {
            left,
            total,
            excluded: total - left,
            needed: crate::rig::MIN_SENSORS,
        });
    }
    if problems.iter().all(|p| p.residual_count() == 0) {
        return Err(CalibrationError::NoUsableReadings {
            poses: input.used_pose_indices().len(),
        });
    }
    let result = fit_problems(input, &problems, options, progress)?;
    result.check_usable()?;
    Ok(result)
}

/// Bytes a fit's own data take per reading (one sensor at one pose) in every method: the
/// per-sensor problems' signal (24), validity (3) and pose (48), with room to spare.
const PROBLEM_BYTES_PER_READING: f64 = 80.0;
/// Bytes of one sensor's entry in one history record ([`IterationRecord`]).
const RECORD_BYTES_PER_SENSOR: f64 = 136.0;

/// About how much memory (bytes) a fit of `sensors` fitted sensors at `poses` used poses
/// allocates with `options`, beyond its input: an upper estimate, checked against the peak
/// measured in the tests (crates/magcal-core/tests/fit_memory.rs). The bundle method's
/// dominates: it grows with sensors × poses and with the square of the smaller of the two
/// ([`bundle_adjustment`]); the joint fit and the paper's scheme grow with sensors × poses.
pub fn working_memory_bytes(options: &FitOptions, sensors: usize, poses: usize) -> u64 {
    let (s, p) = (sensors as f64, poses as f64);
    let problems = s * p * PROBLEM_BYTES_PER_READING;
    let history = |records: f64| records * s * RECORD_BYTES_PER_SENSOR;
    // One sensor's residuals and Jacobian at a time (the paper's position LM: 3 + 9 per pose).
    let per_sensor = 12.0 * 8.0 * p;
    let bytes = match options.method {
        Method::Joint => problems + per_sensor + history(joint::MAX_ITERATIONS as f64 + 1.0),
        Method::Paper => problems + per_sensor + history(options.iterations as f64 + 1.0),
        Method::Bundle => {
            // The bundle's own problems are a copy (dead channels left out).
            2.0 * problems
                + history(joint::MAX_ITERATIONS as f64 + 1.0)
                + history(bundle_adjustment::max_history(&options.bundle) as f64)
                + bundle_adjustment::working_memory_bytes(sensors, poses) as f64
        }
    };
    crate::memory::product_bytes(&[bytes])
}

/// Refuses a fit whose [`working_memory_bytes`] exceed `limit_bytes`.
fn check_memory(
    input: &CalibrationInput,
    options: &FitOptions,
    limit_bytes: u64,
) -> Result<(), CalibrationError> {
    let sensors = (0..input.nominal.sensor_count())
        .filter(|&i| !input.is_sensor_excluded(i))
        .count();
    let poses = input.used_pose_indices().len();
    let needed = working_memory_bytes(options, sensors, poses);
    crate::memory::check(
        || {
            format!(
                "this {} fit for {poses} poses × {sensors} sensors",
                options.method
            )
        },
        needed,
        limit_bytes,
    )?;
    Ok(())
}

fn fit_problems(
    input: &CalibrationInput,
    problems: &[SensorProblem],
    options: &FitOptions,
    progress: &mut dyn FnMut(&FitProgress<'_>) -> ControlFlow<()>,
) -> Result<CalibrationResult, CalibrationError> {
    if input.offsets.estimate.is_some() {
        return offsets::fit(input, problems, options, progress);
    }
    let strength = physics::dipole_strength_tm3(input.moment_am2);
    let counts_per_tesla = input.nominal.readout.counts_per_tesla();
    let (fits, history) = match options.method {
        Method::Joint => joint::fit(problems, strength, counts_per_tesla, progress)?,
        Method::Paper => paper::fit(
            problems,
            strength,
            counts_per_tesla,
            options.iterations,
            progress,
        )?,
        Method::Bundle if options.bundle.per_orientation_axis => {
            return mounts::fit(input, options, progress);
        }
        Method::Bundle => {
            let outcome = bundle_adjustment::fit(
                input,
                problems,
                strength,
                counts_per_tesla,
                &options.bundle,
                progress,
            )?;
            let mut result = assemble(
                input,
                Method::Bundle,
                &outcome.fits,
                outcome.history,
                outcome.exclusions,
            );
            result.moment_am2 = outcome.moment_am2;
            result.sensor_covariance = outcome.sensor_covariance.map(|matrix| SensorCovariance {
                sensors: outcome.fits.iter().map(|f| f.index).collect(),
                matrix,
            });
            result.refined_poses = outcome.poses;
            result.robust = Some(outcome.report);
            result.orientation_tilts = mounts::tilts_of(input, &result);
            return Ok(result);
        }
    };
    Ok(assemble(input, options.method, &fits, history, Vec::new()))
}

/// Builds the result; `found` are exclusions the method made itself (e.g. dead channels).
pub(crate) fn assemble(
    input: &CalibrationInput,
    method: Method,
    fits: &[SensorFit],
    history: Vec<IterationRecord>,
    found: Vec<Exclusion>,
) -> CalibrationResult {
    let rig = &input.nominal;
    let mut excluded_channels = input.excluded_channels.clone();
    excluded_channels.extend(found.iter().filter_map(|e| match e.item {
        ExclusionTarget::Channel { index } => Some(index),
        _ => None,
    }));
    let sensors = rig
        .sensors
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let offset_counts = Vector3::from_fn(|a, _| input.baseline_counts[3 * i + a]);
            let fit = fits.iter().find(|f| f.index == i);
            let (position_m, gain, rms_counts) = match fit {
                Some(f) => (f.position_m, f.gain, rms(f.cost, f.residual_count)),
                None => {
                    excluded_channels.extend(3 * i..3 * i + 3);
                    (s.position_m, rig.nominal_gain_counts_per_tesla(i), 0.0)
                }
            };
            let (k, m) = decompose_gain(&s.axes, &gain);
            SensorCalibration {
                id: s.id,
                position_m,
                k,
                m,
                gain_counts_per_tesla: gain,
                offset_counts,
                residual_rms_counts: rms_counts,
                fitted: fit.is_some(),
                std: fit.and_then(|f| f.std),
            }
        })
        .collect();
    excluded_channels.sort_unstable();
    excluded_channels.dedup();
    let given = |item| Exclusion {
        item,
        reason: "excluded in the input".to_string(),
    };
    let exclusions = input
        .excluded_sensors
        .iter()
        .map(|&id| given(ExclusionTarget::Sensor { id }))
        .chain(
            input
                .excluded_channels
                .iter()
                .map(|&index| given(ExclusionTarget::Channel { index })),
        )
        .chain(
            input
                .excluded_poses
                .iter()
                .map(|&index| given(ExclusionTarget::Pose { index })),
        )
        .chain(found)
        .collect();
    CalibrationResult {
        method,
        moment_am2: input.moment_am2,
        sensors,
        excluded_channels,
        exclusions,
        history,
        total_cost: fits.iter().map(|f| f.cost).sum(),
        residual_count: fits.iter().map(|f| f.residual_count).sum(),
        refined_poses: Vec::new(),
        robust: None,
        magnet: input.nominal.magnet.shape,
        offsets: None,
        orientation_tilts: Vec::new(),
        per_orientation_rounds: 0,
        sensor_covariance: None,
    }
}

/// Synthetic truth and captures for tests, here and in the workbench crate's tests; shipped
/// only with the `testing` feature.
#[cfg(any(test, feature = "testing"))]
#[doc(hidden)]
pub mod test_support;

#[cfg(test)]
mod tests {
    use super::test_support::*;
    use super::*;

    #[test]
    fn decomposition_of_nominal_gain_is_k_c_and_identity() {
        let rig = Rig::default_rig();
        let c = rig.readout.counts_per_tesla();
        for i in 0..rig.sensor_count() {
            let (k, m) =
                decompose_gain(&rig.sensors[i].axes, &rig.nominal_gain_counts_per_tesla(i));
            assert!((k - Vector3::repeat(c)).norm() < 1e-6 * c);
            assert!((m - Matrix3::identity()).norm() < 1e-12);
        }
    }

    #[test]
    fn compose_inverts_decompose() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 3);
        for (s, t) in rig.sensors.iter().zip(&truth.sensors) {
            let (k, m) = decompose_gain(&s.axes, &t.gain_counts_per_tesla);
            let back = compose_gain(&s.axes, &k, &m);
            assert!((back - t.gain_counts_per_tesla).norm() < 1e-9 * back.norm());
            let minv = m.try_inverse().unwrap();
            for r in 0..3 {
                assert!((minv.row(r).norm() - 1.0).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn from_captures_requires_baseline_and_matching_sensor_count() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 1);
        let mut set = synthetic_captures(&rig, &truth, 1.5, 0.0, 7);
        let input = CalibrationInput::from_captures(&rig, &set).unwrap();
        assert_eq!(input.poses.len(), 99);
        assert_eq!(input.baseline_counts.len(), 96);

        let mut wrong = set.clone();
        wrong.sensor_count = 31;
        let err = CalibrationInput::from_captures(&rig, &wrong).unwrap_err();
        assert!(err.to_string().contains("31"), "{err}");

        set.captures.retain(|c| c.kind != StepKind::Baseline);
        let err = CalibrationInput::from_captures(&rig, &set).unwrap_err();
        assert_eq!(
            err.to_string(),
            "no baseline capture (a capture with the magnet removed is required)"
        );
    }

    #[test]
    fn from_captures_ignores_test_rows_and_needs_poses() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 1);
        let mut set = synthetic_captures(&rig, &truth, 1.5, 0.0, 7);
        for c in set.captures.iter_mut().skip(1).take(9) {
            c.kind = StepKind::Test;
        }
        let input = CalibrationInput::from_captures(&rig, &set).unwrap();
        assert_eq!(input.poses.len(), 90);

        set.captures[20].pose = None;
        let err = CalibrationInput::from_captures(&rig, &set).unwrap_err();
        assert!(
            matches!(err, CalibrationError::PoseMissing { index: 10 }),
            "{err}"
        );
    }

    #[test]
    fn validation_names_the_field() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 1);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 7);
        let mut input = CalibrationInput::from_captures(&rig, &set).unwrap();
        input.poses[4].raw_counts[5] = f64::NAN;
        let err = input.validate().unwrap_err().to_string();
        assert!(
            err.contains("poses[4].raw_counts") && err.contains("s02_z"),
            "{err}"
        );

        let mut input = CalibrationInput::from_captures(&rig, &set).unwrap();
        input.excluded_sensors.push(77);
        assert!(input.validate().unwrap_err().to_string().contains("77"));

        let mut input = CalibrationInput::from_captures(&rig, &set).unwrap();
        input.excluded_poses = (0..96).collect();
        assert!(matches!(
            input.validate().unwrap_err(),
            CalibrationError::NotEnoughPoses { got: 3, .. }
        ));
    }

    #[test]
    fn inputs_that_cannot_determine_a_calibration_are_refused_naming_the_row() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 1);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 7);

        let mut far = set.clone();
        if let Some(p) = far.captures[5].pose.as_mut() {
            p.position_m.x = 1e308;
        }
        let err = CalibrationInput::from_captures(&rig, &far).unwrap_err();
        assert!(
            matches!(err, CalibrationError::CaptureRow { row: 6, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("beyond ±10 m"), "{err}");

        let mut nan = set.clone();
        nan.captures[7].mean_counts[4] = f64::NAN;
        let err = CalibrationInput::from_captures(&rig, &nan)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("capture row 8") && err.contains("s02_y"),
            "{err}"
        );

        let mut one_place = set.clone();
        for c in &mut one_place.captures {
            if let Some(p) = c.pose.as_mut() {
                p.position_m = Vector3::new(0.0, 0.1, 0.0);
            }
        }
        let err = CalibrationInput::from_captures(&rig, &one_place).unwrap_err();
        assert!(matches!(err, CalibrationError::Degenerate { .. }), "{err}");
        assert!(err.to_string().contains("one position"), "{err}");

        let mut repeated = set.clone();
        let first: Vec<MagnetPose> = set.poses().take(3).filter_map(|c| c.pose).collect();
        let shifted = MagnetPose::new(first[0].position_m + Vector3::x() * 0.01, Vector3::x());
        for (i, c) in repeated.captures.iter_mut().skip(1).enumerate() {
            if c.pose.is_some() {
                c.pose = Some(if i % 4 == 3 { shifted } else { first[i % 4] });
            }
        }
        let err = CalibrationInput::from_captures(&rig, &repeated)
            .unwrap_err()
            .to_string();
        assert!(err.contains("only 4 distinct poses"), "{err}");
    }

    #[test]
    fn a_fit_without_usable_readings_or_with_a_non_finite_result_fails() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 1);
        let mut set = synthetic_captures(&rig, &truth, 1.5, 0.0, 7);
        for c in &mut set.captures {
            c.mean_counts.iter_mut().for_each(|v| *v = 0.0);
        }
        let input = CalibrationInput::from_captures(&rig, &set).unwrap();
        let err = calibrate(&input, &FitOptions::default(), &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap_err();
        assert!(
            matches!(err, CalibrationError::NoUsableReadings { poses: 99 }),
            "{err}"
        );

        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 7);
        let input = CalibrationInput::from_captures(&rig, &set).unwrap();
        let good = calibrate(&input, &FitOptions::with_method(Method::Joint), &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap();
        good.check_usable().unwrap();
        let mut all_out = input.clone();
        all_out.excluded_sensors = rig.sensor_ids();
        let err = calibrate(&all_out, &FitOptions::default(), &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("only 0 of 32 sensors are left to fit"),
            "{err}"
        );
        // 28 excluded leaves 4: fewer than a localization needs, refused before fitting.
        let mut four_left = input.clone();
        four_left.excluded_sensors = rig.sensor_ids()[4..].to_vec();
        let err = calibrate(&four_left, &FitOptions::default(), &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap_err();
        assert!(
            matches!(
                err,
                CalibrationError::TooFewSensors {
                    left: 4,
                    total: 32,
                    excluded: 28,
                    needed: crate::rig::MIN_SENSORS
                }
            ),
            "{err}"
        );
        // A sensor whose three channels are all excluded does not count either.
        let mut channels_out = input.clone();
        channels_out.excluded_sensors = rig.sensor_ids()[5..].to_vec();
        channels_out.excluded_channels = vec![0, 1, 2];
        assert!(matches!(
            calibrate(&channels_out, &FitOptions::default(), &mut |_| {
                ControlFlow::Continue(())
            }),
            Err(CalibrationError::TooFewSensors { left: 4, .. })
        ));
        let mut bad = good.clone();
        bad.sensors[4].residual_rms_counts = f64::NAN;
        let err = bad.check_usable().unwrap_err().to_string();
        assert!(err.contains("sensor 5: residual_rms_counts"), "{err}");
        let mut none = good.clone();
        none.sensors.iter_mut().for_each(|s| s.fitted = false);
        let err = none.check_usable().unwrap_err().to_string();
        assert!(err.contains("only 0 of 32 sensors were fitted"), "{err}");
        let mut four = good.clone();
        four.sensors
            .iter_mut()
            .skip(4)
            .for_each(|s| s.fitted = false);
        let err = four.check_usable().unwrap_err().to_string();
        assert!(
            err.contains("only 4 of 32 sensors were fitted") && err.contains("at least 5"),
            "{err}"
        );
    }

    #[test]
    fn digest_changes_with_the_data() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 1);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 7);
        let a = CalibrationInput::from_captures(&rig, &set).unwrap();
        let mut b = a.clone();
        assert_eq!(a.digest_hex(), b.digest_hex());
        assert_eq!(a.digest_hex().len(), 64);
        b.poses[3].raw_counts[0] += 0.001;
        assert_ne!(a.digest_hex(), b.digest_hex());
    }
}

//! Bundle adjustment: the sensors (position and full gain, 12 each) and the magnet poses
//! (position and direction, 5 each) refined together.
//!
//! The poses are held near their nominal values by a prior from the platform's tolerance
//! (default σ 0.5 mm per axis and 0.5°), which also fixes the global frame (a rigid motion or a
//! common scaling of the whole array and all poses leaves the readings unchanged). Every
//! residual touches one sensor and one pose, so the Gauss–Newton system is solved by the Schur
//! complement: the 12×12 sensor blocks are eliminated (given the poses the sensors are
//! independent), leaving a dense `5·n_poses` system whose size does not grow with the array:
//! the cost is linear in the number of sensors.
//!
//! Robustness, all reported in [`RobustReport`]:
//! - readings clipped at an ADC rail are left out (see `SATURATION_MARGIN_COUNTS`);
//! - a channel whose signal hardly varies across the poses while the nominal model predicts a
//!   large one is dead or stuck and is excluded;
//! - each sensor's noise scale is estimated from its residuals (median absolute deviation), so
//!   a noisy sensor counts for less;
//! - a robust loss (Huber by default, or Cauchy) on the normalised readings and on the prior
//!   bounds the pull of a bad reading or of a pose far off its nominal place. It is applied by
//!   iteratively reweighted least squares: noise scales and weights are re-estimated after each
//!   of the first few accepted steps, then held so that the last steps converge quadratically.
//!
//! The fit starts from the joint fit at the nominal poses (whose progress it reports first).
//! Parameter standard deviations are the sensor marginals of the inverse normal matrix (the
//! poses' uncertainty included), computed per sensor from the reduced system's factor.
//!
//! The data fix only the product of the magnet's moment and the gains. With
//! `estimate_moment`, the common scale is split by assuming the chain's nominal sensitivity is
//! right on average: the geometric mean of all `k` is set to the nominal counts per tesla and
//! the moment takes the rest. The readings predicted are the same either way.

// Block-matrix code reads best with explicit sensor and pose indices.
#![allow(clippy::needless_range_loop)]

mod dense;

use std::ops::ControlFlow;

use nalgebra::{DMatrix, DVector, Matrix3, Matrix3x2, SMatrix, SVector, Vector3};

use super::robust::{RobustLoss, mad_scale};
use super::{
    CalibrationError, CalibrationInput, FitProgress, IterationRecord, Method, ParameterStd,
    SensorFit, SensorParams, SensorProblem, joint, rms,
};
use crate::exclusions::{Exclusion, ExclusionTarget};
use crate::holder::MagnetAxis;
use crate::physics::{self, MagnetPose};

type V12 = SVector<f64, 12>;
type M12 = SMatrix<f64, 12, 12>;
type V5 = SVector<f64, 5>;
type M5 = SMatrix<f64, 5, 5>;
type M12x5 = SMatrix<f64, 12, 5>;
type V2 = nalgebra::Vector2<f64>;
type M2 = nalgebra::Matrix2<f64>;
type M5x2 = SMatrix<f64, 5, 2>;

/// A channel whose measured signal RMS is below this fraction of the nominal model's is dead.
const DEAD_SIGNAL_RATIO: f64 = 0.05;
/// Accepted steps during which the sensors' noise scales are re-estimated.
const RESCALE_STEPS: usize = 3;
/// Floor of a sensor's noise scale (counts), so a perfect sensor does not dominate.
const MIN_NOISE_COUNTS: f64 = 0.01;
/// A channel or pose is reported as down-weighted below this mean weight of its readings.
const REPORT_WEIGHT: f64 = 0.5;
/// A pose is reported as off its nominal place when a prior term's weight falls below this
/// (Huber: beyond about 5 σ of the tolerance; normal placement error rarely gets there).
const REPORT_PRIOR_WEIGHT: f64 = 0.25;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BundleOptions {
    /// Prior σ of each coordinate of a placed magnet about its nominal position (m).
    pub prior_position_m: f64,
    /// Prior σ of a placed magnet's direction about its nominal one (rad).
    pub prior_angle_rad: f64,
    pub loss: RobustLoss,
    /// Split the moment × gain scale by the chain's nominal sensitivity (see module docs).
    pub estimate_moment: bool,
    /// Cap on LM iterations of the bundle stage.
    pub max_iterations: usize,
    /// Compute per-sensor parameter standard deviations (one extra dense inverse).
    pub covariance: bool,
    /// With `covariance`, also the sensors' joint covariance, every pair of sensors
    /// ([`super::SensorCovariance`], (12 · sensors)² numbers): what a fit whose frame is fixed
    /// after it needs to say how well each sensor is known in that frame (SPEC §6.2).
    pub joint_sensor_covariance: bool,
    /// Estimate the fixture's placement scatter from the poses themselves and use it as the
    /// prior (the two `prior_*` values are then only the starting point); off, the `prior_*`
    /// values are used as given (an operator's override).
    pub estimate_placement: bool,
    /// Estimate how far the magnet's magnetisation is off its geometric axis in the holder
    /// ([`crate::holder`]), a rotation common to every pose; off, it is taken as aligned.
    pub estimate_magnet_axis: bool,
    /// Estimate the magnetisation's tilt per orientation of the protocol (2 unknowns each)
    /// instead of one shared by every mount (SPEC §6.1, "Mounts that differ"); off: shared.
    pub per_orientation_axis: bool,
}

impl Default for BundleOptions {
    fn default() -> Self {
        Self {
            prior_position_m: 0.5e-3,
            prior_angle_rad: 0.5f64.to_radians(),
            loss: RobustLoss::default(),
            estimate_moment: false,
            max_iterations: 30,
            covariance: true,
            joint_sensor_covariance: false,
            estimate_placement: true,
            estimate_magnet_axis: true,
            per_orientation_axis: false,
        }
    }
}

/// One calibration pose after the fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefinedPose {
    /// Index into [`CalibrationInput::poses`].
    pub index: usize,
    pub nominal: MagnetPose,
    pub pose: MagnetPose,
    /// Distance from the nominal position (m).
    pub shift_m: f64,
    /// Angle from the nominal direction (rad).
    pub angle_rad: f64,
    /// Smallest robust weight of the pose's prior terms (below 1: far outside the tolerance).
    pub prior_weight: f64,
    /// Mean robust weight of the pose's readings.
    pub data_weight: f64,
}

/// What the robust fit trusted less, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct RobustReport {
    pub loss: RobustLoss,
    /// (sensor id, estimated noise of its capture means, counts) for every fitted sensor.
    pub sensor_noise_counts: Vec<(u32, f64)>,
    /// (channel, weight 0…1): a noisy sensor's channels (weight relative to the median
    /// sensor's) or channels whose readings the loss down-weighted on average.
    pub downweighted_channels: Vec<(usize, f64)>,
    /// (pose index, weight 0…1): poses whose readings or prior the loss down-weighted.
    pub downweighted_poses: Vec<(usize, f64)>,
    /// (channel, readings left out as clipped at an ADC rail).
    pub clipped_readings: Vec<(usize, usize)>,
    /// The placement prior the fit ended with: estimated from the poses, or as given.
    pub placement: PlacementTolerance,
    /// The magnet's magnetisation axis in its holder, when estimated.
    pub magnet_axis: Option<MagnetAxisEstimate>,
    /// The magnet's moment, when estimated (`estimate_moment`).
    pub moment: Option<MomentEstimate>,
}

/// The moment the fit estimated, beside the rig's nominal one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MomentEstimate {
    pub moment_am2: f64,
    pub nominal_am2: f64,
}

impl MomentEstimate {
    /// "the magnet's moment was estimated at 0.3119 A·m², 105.0 % of the rig's nominal 0.297 A·m²".
    pub fn describe(&self) -> String {
        format!(
            "the magnet's moment was estimated at {:.4} A·m², {:.1} % of the rig's nominal {} A·m²",
            self.moment_am2,
            self.moment_am2 / self.nominal_am2 * 100.0,
            self.nominal_am2
        )
    }
}

/// The magnetisation axis found by the fit, with its 1-σ uncertainty per tilt component.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagnetAxisEstimate {
    pub axis: MagnetAxis,
    pub std_rad: Option<nalgebra::Vector2<f64>>,
}

impl MagnetAxisEstimate {
    /// "the magnet's magnetisation is 2.03° off its geometric axis (± 0.04°)".
    pub fn describe(&self) -> String {
        let mut line = format!(
            "the magnet's magnetisation is {:.2}° off its geometric axis in the holder",
            self.axis.offset_rad().to_degrees()
        );
        if let Some(sd) = self.std_rad {
            line.push_str(&format!(" (± {:.2}°, 1 σ)", sd.norm().to_degrees()));
        }
        line
    }
}

/// How far the fixture places the magnet from its nominal pose, 1 σ: per position coordinate
/// and per direction component.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlacementTolerance {
    pub position_m: f64,
    pub angle_rad: f64,
    /// Estimated from the data (empirical Bayes on the pose priors), else the option's value.
    pub estimated: bool,
    /// Re-estimation rounds run (0 when not estimated).
    pub rounds: usize,
}

impl PlacementTolerance {
    /// "the fixture placed the magnet within 0.91 mm and 1.07°, 1 σ (estimated from the poses)".
    pub fn describe(&self) -> String {
        format!(
            "the fixture placed the magnet within {:.2} mm and {:.2}°, 1 σ ({})",
            self.position_m * 1e3,
            self.angle_rad.to_degrees(),
            if self.estimated {
                "estimated from the poses and used as the prior"
            } else {
                "as set, not estimated"
            }
        )
    }
}

/// Re-estimation rounds of the placement prior at most; each refits from the last point.
const MAX_PLACEMENT_ROUNDS: usize = 12;
/// The placement estimate has converged when neither σ moves by more than this fraction.
const PLACEMENT_TOLERANCE_CHANGE: f64 = 0.01;
/// Bounds of an estimated placement σ: a prior this tight or loose says more about the model
/// than about the fixture.
const PLACEMENT_POSITION_RANGE_M: (f64, f64) = (1e-6, 0.02);
const PLACEMENT_ANGLE_RANGE_RAD: (f64, f64) = (1e-5, 0.35);

/// What the bundle stage hands back to `calibrate`.
pub(crate) struct BundleOutcome {
    pub fits: Vec<SensorFit>,
    /// The fitted sensors' joint covariance, in the order of `fits` (when asked).
    pub sensor_covariance: Option<DMatrix<f64>>,
    pub history: Vec<IterationRecord>,
    pub poses: Vec<RefinedPose>,
    pub report: RobustReport,
    pub exclusions: Vec<Exclusion>,
    pub moment_am2: f64,
}

#[derive(Debug, Clone, Copy)]
struct SensorState {
    position_m: Vector3<f64>,
    gain: Matrix3<f64>,
    /// Noise scale of the sensor's readings (counts).
    sigma: f64,
}

#[derive(Debug, Clone, Copy)]
struct PoseState {
    position_m: Vector3<f64>,
    direction: Vector3<f64>,
}

/// Two unit vectors spanning the plane orthogonal to `h`: [`crate::physics::tangent_basis`]
/// as the columns of a matrix.
fn tangent_basis(h: &Vector3<f64>) -> Matrix3x2<f64> {
    let (t1, t2) = crate::physics::tangent_basis(h);
    Matrix3x2::from_columns(&[t1, t2])
}

struct Problem<'a> {
    problems: &'a [SensorProblem],
    nominal: Vec<MagnetPose>,
    nominal_tangent: Vec<Matrix3x2<f64>>,
    /// Each pose's holder frame when the input gives one (a mount's roll, an orientation's
    /// own tilt: [`super::HolderPlan`]); empty or `None`: the shortest rotation, as before.
    frames: Vec<Option<nalgebra::Rotation3<f64>>>,
    /// Each pose's own prior tolerance when the input gives one ([`super::PoseTolerance`]);
    /// empty or `None`: the options' placement tolerance.
    tolerances: Vec<Option<super::PoseTolerance>>,
    strength_tm3: f64,
    options: BundleOptions,
    /// Which unknowns every solve eliminates; `None`: by size ([`Elimination::for_size`]).
    elimination: Option<Elimination>,
}

/// Normal equations at one point, in blocks.
struct Linearization {
    u: Vec<M12>,
    g_s: Vec<V12>,
    v: Vec<M5>,
    g_p: Vec<V5>,
    /// Sensor–pose coupling, index `s * n_poses + p`.
    w: Vec<M12x5>,
    /// The magnet axis's blocks, when it is estimated (it couples to the poses' priors only).
    axis: Option<AxisBlocks>,
}

struct AxisBlocks {
    v: M2,
    g: V2,
    /// Pose–axis coupling, per pose.
    w: Vec<M5x2>,
}

/// IRLS weights, held fixed between re-weightings so that LM sees one objective.
struct Weights {
    /// Per reading, index `s * n_poses + p`; 0 for readings left out.
    data: Vec<[f64; 3]>,
    prior: Vec<[f64; 5]>,
}

struct Step {
    sensors: Vec<V12>,
    poses: Vec<V5>,
    axis: V2,
}

/// Marginal covariance blocks of the undamped system, in the Jacobi-scaled parameters.
struct Covariance {
    sensors: Vec<M12>,
    /// Every sensor pair's block, 12 per sensor (when [`Marginals::joint_sensors`]).
    joint_sensors: Option<DMatrix<f64>>,
    poses: Vec<M5>,
    /// The magnet axis's tilt, when estimated.
    axis: Option<M2>,
}

impl Problem<'_> {
    fn n_poses(&self) -> usize {
        self.nominal.len()
    }

    /// The direction pose `p` is expected along: the magnetisation axis turned with its holder.
    fn expected_direction(&self, p: usize, axis: &MagnetAxis) -> Vector3<f64> {
        match self.frames.get(p).copied().flatten() {
            Some(frame) => axis.direction_in(&frame),
            None => axis.direction(&self.nominal[p].direction),
        }
    }

    fn expected_direction_jacobian(&self, p: usize, axis: &MagnetAxis) -> Matrix3x2<f64> {
        match self.frames.get(p).copied().flatten() {
            Some(frame) => axis.direction_jacobian_in(&frame),
            None => axis.direction_jacobian(&self.nominal[p].direction),
        }
    }

    fn pose(&self, p: &PoseState) -> MagnetPose {
        MagnetPose {
            position_m: p.position_m,
            direction: p.direction,
        }
    }

    /// Pose `p`'s prior σ: its own tolerance, else the placement tolerance (position, angle).
    fn prior_sigmas(&self, p: usize) -> (f64, f64) {
        match self.tolerances.get(p).copied().flatten() {
            Some(t) => (t.position_m, t.angle_rad),
            None => (self.options.prior_position_m, self.options.prior_angle_rad),
        }
    }

    /// Whether pose `p` was placed on the fixture (its prior is the placement tolerance).
    fn placed(&self, p: usize) -> bool {
        self.tolerances.get(p).copied().flatten().is_none()
    }

    /// Prior residuals of one pose, already divided by their σ: position (3), direction (2).
    /// The direction is expected along the magnetisation axis `axis` turned with the holder.
    fn prior_residuals(&self, p: usize, pose: &PoseState, axis: &MagnetAxis) -> [f64; 5] {
        let (sp, sa) = self.prior_sigmas(p);
        let dp = (pose.position_m - self.nominal[p].position_m) / sp;
        let expected = self.expected_direction(p, axis);
        let dh = self.nominal_tangent[p].transpose() * (pose.direction - expected) / sa;
        [dp.x, dp.y, dp.z, dh.x, dh.y]
    }

    /// IRLS weights at the current point: robust weight / σ² per reading, robust weight per
    /// prior term.
    fn weights(&self, sensors: &[SensorState], poses: &[PoseState], axis: &MagnetAxis) -> Weights {
        let loss = self.options.loss;
        let np = poses.len();
        let mut data = vec![[0.0; 3]; sensors.len() * np];
        for (si, (problem, s)) in self.problems.iter().zip(sensors).enumerate() {
            let inv_sigma2 = 1.0 / (s.sigma * s.sigma);
            for (p, pose) in poses.iter().enumerate() {
                let b = problem.field_t(self.strength_tm3, &self.pose(pose), &s.position_m);
                let r = s.gain * b - problem.signal_counts[p];
                for a in (0..3).filter(|&a| problem.valid[p][a]) {
                    data[si * np + p][a] = loss.weight(r[a] * r[a] * inv_sigma2) * inv_sigma2;
                }
            }
        }
        let prior = poses
            .iter()
            .enumerate()
            .map(|(p, pose)| {
                self.prior_residuals(p, pose, axis)
                    .map(|z| loss.weight(z * z))
            })
            .collect();
        Weights { data, prior }
    }

    /// Weighted sum of squares with the weights held fixed (data plus prior).
    fn cost(
        &self,
        sensors: &[SensorState],
        poses: &[PoseState],
        axis: &MagnetAxis,
        weights: &Weights,
    ) -> f64 {
        let np = poses.len();
        let mut cost = 0.0;
        for (si, (problem, s)) in self.problems.iter().zip(sensors).enumerate() {
            for (p, pose) in poses.iter().enumerate() {
                let b = problem.field_t(self.strength_tm3, &self.pose(pose), &s.position_m);
                let r = s.gain * b - problem.signal_counts[p];
                let w = &weights.data[si * np + p];
                for a in 0..3 {
                    cost += w[a] * r[a] * r[a];
                }
            }
        }
        for (p, pose) in poses.iter().enumerate() {
            for (z, w) in self
                .prior_residuals(p, pose, axis)
                .iter()
                .zip(&weights.prior[p])
            {
                cost += w * z * z;
            }
        }
        cost
    }

    /// Plain sums of squared residuals (counts²) per sensor.
    fn sensor_sse(&self, sensors: &[SensorState], poses: &[PoseState]) -> Vec<f64> {
        let posed: Vec<MagnetPose> = poses.iter().map(|p| self.pose(p)).collect();
        self.problems
            .iter()
            .zip(sensors)
            .map(|(problem, s)| {
                let mut sse = 0.0;
                for (p, pose) in posed.iter().enumerate() {
                    let r = s.gain * problem.field_t(self.strength_tm3, pose, &s.position_m)
                        - problem.signal_counts[p];
                    for a in (0..3).filter(|&a| problem.valid[p][a]) {
                        sse += r[a] * r[a];
                    }
                }
                sse
            })
            .collect()
    }

    /// Robust noise scale of each sensor from its current residuals.
    fn noise_scales(&self, sensors: &[SensorState], poses: &[PoseState]) -> Vec<f64> {
        let posed: Vec<MagnetPose> = poses.iter().map(|p| self.pose(p)).collect();
        self.problems
            .iter()
            .zip(sensors)
            .map(|(problem, s)| {
                let mut residuals = Vec::with_capacity(3 * posed.len());
                for (p, pose) in posed.iter().enumerate() {
                    let r = s.gain * problem.field_t(self.strength_tm3, pose, &s.position_m)
                        - problem.signal_counts[p];
                    residuals.extend((0..3).filter(|&a| problem.valid[p][a]).map(|a| r[a]));
                }
                mad_scale(&mut residuals).map_or(1.0, |v| v.max(MIN_NOISE_COUNTS))
            })
            .collect()
    }

    fn linearize(
        &self,
        sensors: &[SensorState],
        poses: &[PoseState],
        axis: &MagnetAxis,
        weights: &Weights,
    ) -> Linearization {
        let mut lin = Linearization {
            u: Vec::new(),
            g_s: Vec::new(),
            v: Vec::new(),
            g_p: Vec::new(),
            w: Vec::new(),
            axis: None,
        };
        self.linearize_into(&mut lin, sensors, poses, axis, weights);
        lin
    }

    /// [`Problem::linearize`] into `lin`, reusing its storage: the sensor–pose blocks are
    /// the fit's largest allocation (480 bytes per reading), held once.
    fn linearize_into(
        &self,
        lin: &mut Linearization,
        sensors: &[SensorState],
        poses: &[PoseState],
        axis: &MagnetAxis,
        weights: &Weights,
    ) {
        let np = self.n_poses();
        let ns = sensors.len();
        fn reset<T: Clone>(v: &mut Vec<T>, n: usize, zero: T) {
            v.clear();
            v.resize(n, zero);
        }
        reset(&mut lin.u, ns, M12::zeros());
        reset(&mut lin.g_s, ns, V12::zeros());
        reset(&mut lin.v, np, M5::zeros());
        reset(&mut lin.g_p, np, V5::zeros());
        reset(&mut lin.w, ns * np, M12x5::zeros());
        let axis_w = lin.axis.take().map(|a| a.w).unwrap_or_default();
        lin.axis = self.options.estimate_magnet_axis.then(|| {
            let mut w = axis_w;
            reset(&mut w, np, M5x2::zeros());
            AxisBlocks {
                v: M2::zeros(),
                g: V2::zeros(),
                w,
            }
        });
        let tangents: Vec<Matrix3x2<f64>> =
            poses.iter().map(|p| tangent_basis(&p.direction)).collect();
        for (si, (problem, s)) in self.problems.iter().zip(sensors).enumerate() {
            for (p, pose) in poses.iter().enumerate() {
                let valid = problem.valid[p];
                if !valid.contains(&true) {
                    continue;
                }
                let fj = problem.field_with_jacobians(
                    self.strength_tm3,
                    &self.pose(pose),
                    &s.position_m,
                );
                let g_dp = s.gain * fj.d_field_d_point;
                let g_dh = s.gain * fj.d_field_d_direction * tangents[p];
                let r = s.gain * fj.field_t - problem.signal_counts[p];
                let mut u = M12::zeros();
                let mut vv = M5::zeros();
                let mut w = M12x5::zeros();
                let mut gs = V12::zeros();
                let mut gp = V5::zeros();
                for a in (0..3).filter(|&a| valid[a]) {
                    let weight = weights.data[si * np + p][a];
                    let mut js = V12::zeros();
                    let mut jp = V5::zeros();
                    for k in 0..3 {
                        js[k] = g_dp[(a, k)];
                        js[3 + 3 * a + k] = fj.field_t[k];
                        jp[k] = -g_dp[(a, k)];
                    }
                    jp[3] = g_dh[(a, 0)];
                    jp[4] = g_dh[(a, 1)];
                    u.syger(weight, &js, &js, 1.0);
                    vv.syger(weight, &jp, &jp, 1.0);
                    w.ger(weight, &js, &jp, 1.0);
                    gs.axpy(weight * r[a], &js, 1.0);
                    gp.axpy(weight * r[a], &jp, 1.0);
                }
                lin.u[si] += u;
                lin.v[p] += vv;
                lin.w[si * np + p] = w;
                lin.g_s[si] += gs;
                lin.g_p[p] += gp;
            }
        }
        for u in &mut lin.u {
            u.fill_upper_triangle_with_lower_triangle();
        }
        for v in &mut lin.v {
            v.fill_upper_triangle_with_lower_triangle();
        }
        // The prior.
        for (p, pose) in poses.iter().enumerate() {
            let (sp, sa) = self.prior_sigmas(p);
            let z = self.prior_residuals(p, pose, axis);
            let d_dir = self.nominal_tangent[p].transpose() * tangents[p] / sa;
            // The expected direction moves with the magnet axis: d residual / d tilt.
            let d_axis = -self.nominal_tangent[p].transpose()
                * self.expected_direction_jacobian(p, axis)
                / sa;
            for (c, &zc) in z.iter().enumerate() {
                let weight = weights.prior[p][c];
                let mut j = V5::zeros();
                if c < 3 {
                    j[c] = 1.0 / sp;
                } else {
                    j[3] = d_dir[(c - 3, 0)];
                    j[4] = d_dir[(c - 3, 1)];
                    if let Some(blocks) = &mut lin.axis {
                        let jg = V2::new(d_axis[(c - 3, 0)], d_axis[(c - 3, 1)]);
                        blocks.v += weight * jg * jg.transpose();
                        blocks.g += weight * zc * jg;
                        blocks.w[p] += weight * j * jg.transpose();
                    }
                }
                lin.v[p] += weight * j * j.transpose();
                lin.g_p[p] += weight * zc * j;
            }
        }
    }

    /// Jacobi scales: 1/√diag, 0 for parameters without data (rows of excluded channels).
    fn scales(lin: &Linearization) -> (Vec<V12>, Vec<V5>) {
        let inv_sqrt = |v: f64| if v > 0.0 { 1.0 / v.sqrt() } else { 0.0 };
        (
            lin.u
                .iter()
                .map(|u| V12::from_fn(|i, _| inv_sqrt(u[(i, i)])))
                .collect(),
            lin.v
                .iter()
                .map(|v| V5::from_fn(|i, _| inv_sqrt(v[(i, i)])))
                .collect(),
        )
    }

    /// The LM step for damping `lambda` (Marquardt: relative to the diagonal) by a Schur
    /// complement, eliminating whichever of the sensors and the poses leaves the smaller
    /// reduced system ([`Elimination::for_size`]). With `lambda == 0` it also returns each
    /// sensor's and each pose's marginal covariance block (the other unknowns' uncertainty
    /// included), in the Jacobi-scaled parameters. Both ways give the same step up to rounding.
    fn solve(
        &self,
        lin: &Linearization,
        lambda: f64,
        ws: &mut Workspace,
    ) -> Option<(Step, Option<Covariance>)> {
        self.solve_for(lin, lambda, Marginals::ALL, ws)
    }

    /// [`Problem::solve`] computing only the `wanted` marginal blocks when `lambda == 0`
    /// (the others are left empty): the placement estimate needs the poses', the final
    /// uncertainties the sensors'. The axis's block is always there.
    fn solve_for(
        &self,
        lin: &Linearization,
        lambda: f64,
        wanted: Marginals,
        ws: &mut Workspace,
    ) -> Option<(Step, Option<Covariance>)> {
        let by_size = || Elimination::for_size(lin.u.len(), self.n_poses());
        match self.elimination.unwrap_or_else(by_size) {
            Elimination::Sensors => self.solve_eliminating_sensors_for(lin, lambda, wanted, ws),
            Elimination::Poses => self.solve_eliminating_poses_for(lin, lambda, wanted, ws),
        }
    }

    /// The magnet axis's Jacobi scales, when it is estimated.
    fn axis_scales(lin: &Linearization) -> Option<V2> {
        lin.axis.as_ref().map(|a| {
            V2::from_fn(|i, _| {
                if a.v[(i, i)] > 0.0 {
                    1.0 / a.v[(i, i)].sqrt()
                } else {
                    0.0
                }
            })
        })
    }

    /// The Schur complement onto the poses: given the poses the sensors are independent, so
    /// each sensor's 12×12 block is eliminated on its own and the reduced system is the dense
    /// `5·n_poses` pose system. Its cost grows linearly with the number of sensors (the dense
    /// solve depends on the poses only), as in Ceres' Schur solvers for bundle adjustment;
    /// its memory with the square of the poses, so it is used only for fewer poses than
    /// sensors (in parameters).
    #[cfg(test)]
    fn solve_eliminating_sensors(
        &self,
        lin: &Linearization,
        lambda: f64,
    ) -> Option<(Step, Option<Covariance>)> {
        self.solve_eliminating_sensors_for(lin, lambda, Marginals::ALL, &mut Workspace::new())
    }

    fn solve_eliminating_sensors_for(
        &self,
        lin: &Linearization,
        lambda: f64,
        wanted: Marginals,
        ws: &mut Workspace,
    ) -> Option<(Step, Option<Covariance>)> {
        let ns = lin.u.len();
        let np = self.n_poses();
        let (ds, dp) = Self::scales(lin);
        // The reduced unknowns: the poses, then the magnet axis's tilt when it is estimated.
        let n_axis = if lin.axis.is_some() { 2 } else { 0 };
        let n_reduced = 5 * np + n_axis;
        let at_axis = 5 * np;
        // The reduced system starts as the scaled, damped pose (and axis) blocks.
        let mut reduced = std::mem::replace(&mut ws.reduced, DMatrix::zeros(0, 0));
        dense::zeroed(&mut reduced, n_reduced, n_reduced);
        let mut rhs = DVector::<f64>::zeros(n_reduced);
        for p in 0..np {
            for r in 0..5 {
                for c in 0..5 {
                    reduced[(5 * p + r, 5 * p + c)] = lin.v[p][(r, c)] * dp[p][r] * dp[p][c];
                }
                reduced[(5 * p + r, 5 * p + r)] += lambda;
                rhs[5 * p + r] = -lin.g_p[p][r] * dp[p][r];
            }
        }
        let da = Self::axis_scales(lin);
        if let (Some(blocks), Some(da)) = (&lin.axis, &da) {
            for r in 0..2 {
                for c in 0..2 {
                    reduced[(at_axis + r, at_axis + c)] = blocks.v[(r, c)] * da[r] * da[c];
                }
                reduced[(at_axis + r, at_axis + r)] += if da[r] > 0.0 { lambda } else { 1.0 };
                rhs[at_axis + r] = -blocks.g[r] * da[r];
                for p in 0..np {
                    for k in 0..5 {
                        let coupling = blocks.w[p][(k, r)] * dp[p][k] * da[r];
                        reduced[(5 * p + k, at_axis + r)] = coupling;
                        reduced[(at_axis + r, 5 * p + k)] = coupling;
                    }
                }
            }
        }
        // Per sensor: U_s = L Lᵀ, Z_s = L⁻¹ W̃_s (12 × 5np), y_s = L⁻¹ g̃_s; then
        // S −= Σ Z_sᵀ Z_s and rhs += Σ Z_sᵀ y_s (from δs = U⁻¹(−g_s − W δp)). The Z_s are
        // stacked so that the sum is one matrix product (far faster than ns thin ones).
        // Stored transposed, Z_sᵀ in columns 12s.., so that each sensor's block is contiguous
        // and the sum is a product with a transposed view of the same storage.
        let mut sensor_factors = Vec::with_capacity(ns);
        // Every entry is written before it is read (each sensor's 12 columns below).
        let mut zt = std::mem::replace(&mut ws.chunk_t, DMatrix::zeros(0, 0));
        dense::sized(&mut zt, n_reduced, 12 * ns);
        let mut zs = nalgebra::OMatrix::<f64, nalgebra::U12, nalgebra::Dyn>::zeros(n_reduced);
        let mut y = DVector::<f64>::zeros(12 * ns);
        for s in 0..ns {
            let mut u = M12::from_fn(|r, c| lin.u[s][(r, c)] * ds[s][r] * ds[s][c]);
            for i in 0..12 {
                // Parameters without data: pin them with a unit diagonal.
                u[(i, i)] += if ds[s][i] > 0.0 { lambda } else { 1.0 };
            }
            let chol = u.cholesky()?;
            let l = chol.l();
            for p in 0..np {
                let w = &lin.w[s * np + p];
                for r in 0..12 {
                    for c in 0..5 {
                        zs[(r, 5 * p + c)] = w[(r, c)] * ds[s][r] * dp[p][c];
                    }
                }
            }
            if !dense::solve_lower_fixed(&l, &mut zs) {
                return None;
            }
            zs.transpose_to(&mut zt.columns_mut(12 * s, 12));
            let gs = V12::from_fn(|r, _| lin.g_s[s][r] * ds[s][r]);
            y.rows_mut(12 * s, 12)
                .copy_from(&l.solve_lower_triangular(&gs)?);
            sensor_factors.push(chol);
        }
        dense::sub_lower_gram(&mut reduced, zt.as_slice(), 12 * ns);
        rhs.gemv(1.0, &zt, &y, 1.0);
        // `reduced` becomes its lower Cholesky factor.
        if !dense::cholesky_in_place(&mut reduced) {
            return None;
        }
        let delta_p = dense::cholesky_solve(&reduced, &rhs)?;
        let poses = (0..np)
            .map(|p| V5::from_fn(|r, _| delta_p[5 * p + r] * dp[p][r]))
            .collect();
        let axis = da.map_or_else(V2::zeros, |da| {
            V2::from_fn(|r, _| delta_p[at_axis + r] * da[r])
        });
        let mut sensors = Vec::with_capacity(ns);
        for s in 0..ns {
            // δs̃ = L⁻ᵀ (−y_s − Z_s δp̃).
            let zd = zt.columns(12 * s, 12).tr_mul(&delta_p);
            let t = V12::from_fn(|r, _| -y[12 * s + r] - zd[r]);
            let delta = sensor_factors[s].l().tr_solve_lower_triangular(&t)?;
            sensors.push(V12::from_fn(|r, _| delta[r] * ds[s][r]));
        }
        let covariance = if lambda == 0.0 {
            // Marginal block of sensor s in the full inverse (Woodbury):
            // U⁻¹ + U⁻¹ W S⁻¹ Wᵀ U⁻¹ = L⁻ᵀ (I + Z S⁻¹ Zᵀ) L⁻¹, with Q = L_S⁻¹ Zᵀ. A pose's
            // block is the one of S⁻¹ = L_S⁻ᵀ L_S⁻¹.
            if !dense::lower_inverse_into(&reduced, &mut ws.l_inv) {
                return None;
            }
            let l_reduced_inv = &ws.l_inv;
            let mut sensor_blocks = Vec::with_capacity(ns);
            if wanted.sensors {
                dense::lower_times_into(l_reduced_inv, zt.as_view(), &mut ws.product);
            }
            let q_all = &ws.product;
            let mut factor_inverses = Vec::with_capacity(ns);
            for s in (0..ns).filter(|_| wanted.sensors) {
                let q = q_all.columns(12 * s, 12);
                let inner = M12::identity() + M12::from_fn(|r, c| q.column(r).dot(&q.column(c)));
                let l_inv = sensor_factors[s].l().try_inverse()?;
                sensor_blocks.push(l_inv.transpose() * inner * l_inv);
                factor_inverses.push(l_inv);
            }
            // Every pair (s, t): L_s⁻ᵀ (δ_st I + Q_sᵀ Q_t) L_t⁻¹.
            let joint_sensors = (wanted.sensors && wanted.joint_sensors).then(|| {
                let mut joint = q_all.tr_mul(q_all);
                for i in 0..12 * ns {
                    joint[(i, i)] += 1.0;
                }
                for s in 0..ns {
                    for t in 0..ns {
                        let block = factor_inverses[s].transpose()
                            * M12::from(joint.fixed_view::<12, 12>(12 * s, 12 * t))
                            * factor_inverses[t];
                        joint
                            .fixed_view_mut::<12, 12>(12 * s, 12 * t)
                            .copy_from(&block);
                    }
                }
                joint
            });
            let pose_blocks = (0..np)
                .map(|p| {
                    M5::from(dense::inverse_block(l_reduced_inv, 5 * p, 5).fixed_view::<5, 5>(0, 0))
                })
                .collect();
            // The axis's block, back in radians of tilt.
            let axis = da.map(|da| {
                let block = dense::inverse_block(l_reduced_inv, at_axis, 2);
                M2::from_fn(|r, c| block[(r, c)] * da[r] * da[c])
            });
            Some(Covariance {
                sensors: sensor_blocks,
                joint_sensors,
                poses: pose_blocks,
                axis,
            })
        } else {
            None
        };
        ws.reduced = reduced;
        ws.chunk_t = zt;
        Some((
            Step {
                sensors,
                poses,
                axis,
            },
            covariance,
        ))
    }

    /// The Schur complement onto the sensors (and the magnet axis): given the sensors and the
    /// axis the poses are independent, so each pose's 5×5 block is eliminated on its own and
    /// the reduced system is the dense `12·n_sensors (+ 2)` one. Its cost and memory grow
    /// linearly with the number of poses: the poses' contributions are summed in chunks
    /// ([`POSE_CHUNK`]), and nothing of size poses × poses (or a full Jacobian) is formed.
    #[cfg(test)]
    fn solve_eliminating_poses(
        &self,
        lin: &Linearization,
        lambda: f64,
    ) -> Option<(Step, Option<Covariance>)> {
        self.solve_eliminating_poses_for(lin, lambda, Marginals::ALL, &mut Workspace::new())
    }

    fn solve_eliminating_poses_for(
        &self,
        lin: &Linearization,
        lambda: f64,
        wanted: Marginals,
        ws: &mut Workspace,
    ) -> Option<(Step, Option<Covariance>)> {
        let ns = lin.u.len();
        let np = self.n_poses();
        let (ds, dp) = Self::scales(lin);
        let da = Self::axis_scales(lin);
        let n_axis = if lin.axis.is_some() { 2 } else { 0 };
        let at_axis = 12 * ns;
        let n_reduced = at_axis + n_axis;
        // The reduced system starts as the scaled, damped sensor (and axis) blocks.
        let mut reduced = std::mem::replace(&mut ws.reduced, DMatrix::zeros(0, 0));
        dense::zeroed(&mut reduced, n_reduced, n_reduced);
        let mut rhs = DVector::<f64>::zeros(n_reduced);
        for s in 0..ns {
            for r in 0..12 {
                for c in 0..12 {
                    reduced[(12 * s + r, 12 * s + c)] = lin.u[s][(r, c)] * ds[s][r] * ds[s][c];
                }
                // Parameters without data: pin them with a unit diagonal.
                reduced[(12 * s + r, 12 * s + r)] += if ds[s][r] > 0.0 { lambda } else { 1.0 };
                rhs[12 * s + r] = -lin.g_s[s][r] * ds[s][r];
            }
        }
        if let (Some(blocks), Some(da)) = (&lin.axis, &da) {
            for r in 0..2 {
                for c in 0..2 {
                    reduced[(at_axis + r, at_axis + c)] = blocks.v[(r, c)] * da[r] * da[c];
                }
                reduced[(at_axis + r, at_axis + r)] += if da[r] > 0.0 { lambda } else { 1.0 };
                rhs[at_axis + r] = -blocks.g[r] * da[r];
            }
        }
        // Per pose: Ṽ_p = L Lᵀ, Y_p = L⁻¹ C̃_pᵀ (5 × n_reduced, C̃_p its scaled coupling to the
        // sensors and the axis), y_p = L⁻¹ g̃_p; then S −= Σ Y_pᵀ Y_p and rhs += Σ Y_pᵀ y_p
        // (from δp = Ṽ_p⁻¹(−g̃_p − C̃_pᵀ δx)). A chunk of poses' Y_p is stacked so that its
        // sum is one matrix product.
        let chunk_len = POSE_CHUNK.min(np).max(1);
        // Every entry of the chunks is written before it is read.
        let mut y_chunk = std::mem::replace(&mut ws.chunk, DMatrix::zeros(0, 0));
        dense::sized(&mut y_chunk, 5 * chunk_len, n_reduced);
        let mut yt_chunk = std::mem::replace(&mut ws.chunk_t, DMatrix::zeros(0, 0));
        dense::sized(&mut yt_chunk, n_reduced, 5 * chunk_len);
        let mut g_chunk = DVector::<f64>::zeros(5 * chunk_len);
        let mut pose_factors = Vec::with_capacity(np);
        for start in (0..np).step_by(chunk_len) {
            let end = (start + chunk_len).min(np);
            let rows = 5 * (end - start);
            for p in start..end {
                let mut v = M5::from_fn(|r, c| lin.v[p][(r, c)] * dp[p][r] * dp[p][c]);
                for i in 0..5 {
                    v[(i, i)] += lambda;
                }
                let chol = v.cholesky()?;
                let mut yp = y_chunk.fixed_rows_mut::<5>(5 * (p - start));
                self.pose_coupling(lin, p, (&ds, &dp, &da), &mut yp);
                if !dense::solve_lower_fixed(chol.l_dirty(), &mut yp) {
                    return None;
                }
                let gp = V5::from_fn(|r, _| lin.g_p[p][r] * dp[p][r]);
                g_chunk
                    .rows_mut(5 * (p - start), 5)
                    .copy_from(&chol.l().solve_lower_triangular(&gp)?);
                pose_factors.push(chol);
            }
            let y = y_chunk.rows(0, rows);
            y.transpose_to(&mut yt_chunk.columns_mut(0, rows));
            dense::sub_lower_gram(&mut reduced, yt_chunk.as_slice(), rows);
            rhs.gemv_tr(1.0, &y, &g_chunk.rows(0, rows), 1.0);
        }
        // `reduced` becomes its lower Cholesky factor.
        if !dense::cholesky_in_place(&mut reduced) {
            return None;
        }
        let delta_x = dense::cholesky_solve(&reduced, &rhs)?;
        let sensors = (0..ns)
            .map(|s| V12::from_fn(|r, _| delta_x[12 * s + r] * ds[s][r]))
            .collect();
        let axis = da.map_or_else(V2::zeros, |da| {
            V2::from_fn(|r, _| delta_x[at_axis + r] * da[r])
        });
        // δp̃ = Ṽ_p⁻¹ (−g̃_p − C̃_pᵀ δx̃), C̃_pᵀ δx̃ summed block by block.
        let mut poses = Vec::with_capacity(np);
        for p in 0..np {
            let mut t = V5::from_fn(|r, _| -lin.g_p[p][r] * dp[p][r]);
            for s in 0..ns {
                let w = &lin.w[s * np + p];
                for c in 0..5 {
                    let mut sum = 0.0;
                    for r in 0..12 {
                        sum += w[(r, c)] * ds[s][r] * delta_x[12 * s + r];
                    }
                    t[c] -= sum * dp[p][c];
                }
            }
            if let (Some(blocks), Some(da)) = (&lin.axis, &da) {
                for c in 0..5 {
                    for r in 0..2 {
                        t[c] -= blocks.w[p][(c, r)] * dp[p][c] * da[r] * delta_x[at_axis + r];
                    }
                }
            }
            let delta = pose_factors[p].solve(&t);
            poses.push(V5::from_fn(|r, _| delta[r] * dp[p][r]));
        }
        let covariance = if lambda == 0.0 {
            // The sensors' and the axis's blocks are those of S⁻¹. A pose's (Woodbury):
            // Ṽ⁻¹ + Ṽ⁻¹ C̃ᵀ S⁻¹ C̃ Ṽ⁻¹ = L⁻ᵀ (I + Y S⁻¹ Yᵀ) L⁻¹, Y recomputed chunk by chunk;
            // with S = L_S L_Sᵀ, Y S⁻¹ Yᵀ = QᵀQ for Q = L_S⁻¹ Yᵀ.
            if !dense::lower_inverse_into(&reduced, &mut ws.l_inv) {
                return None;
            }
            let l_reduced_inv = &ws.l_inv;
            let sensor_blocks = (0..ns)
                .map(|s| {
                    M12::from(
                        dense::inverse_block(l_reduced_inv, 12 * s, 12).fixed_view::<12, 12>(0, 0),
                    )
                })
                .collect();
            let axis = da.map(|da| {
                let block = dense::inverse_block(l_reduced_inv, at_axis, 2);
                M2::from_fn(|r, c| block[(r, c)] * da[r] * da[c])
            });
            // The sensors' part of S⁻¹ = L⁻ᵀ L⁻¹, every pair.
            let joint_sensors = (wanted.sensors && wanted.joint_sensors).then(|| {
                let cols = l_reduced_inv.columns(0, 12 * ns);
                cols.tr_mul(&cols)
            });
            let mut pose_blocks = Vec::with_capacity(np);
            for start in (0..np).step_by(chunk_len).filter(|_| wanted.poses) {
                let end = (start + chunk_len).min(np);
                let rows = 5 * (end - start);
                for p in start..end {
                    let mut yp = y_chunk.fixed_rows_mut::<5>(5 * (p - start));
                    self.pose_coupling(lin, p, (&ds, &dp, &da), &mut yp);
                    if !dense::solve_lower_fixed(pose_factors[p].l_dirty(), &mut yp) {
                        return None;
                    }
                }
                let y = y_chunk.rows(0, rows);
                y.transpose_to(&mut yt_chunk.columns_mut(0, rows));
                dense::lower_times_into(l_reduced_inv, yt_chunk.columns(0, rows), &mut ws.product);
                let q = &ws.product;
                for p in start..end {
                    let at = 5 * (p - start);
                    let inner = M5::identity()
                        + M5::from_fn(|r, c| q.column(at + r).dot(&q.column(at + c)));
                    let l_inv = pose_factors[p].l().try_inverse()?;
                    pose_blocks.push(l_inv.transpose() * inner * l_inv);
                }
            }
            Some(Covariance {
                sensors: sensor_blocks,
                joint_sensors,
                poses: pose_blocks,
                axis,
            })
        } else {
            None
        };
        ws.reduced = reduced;
        ws.chunk = y_chunk;
        ws.chunk_t = yt_chunk;
        Some((
            Step {
                sensors,
                poses,
                axis,
            },
            covariance,
        ))
    }

    /// Pose `p`'s scaled coupling to the reduced unknowns, C̃_pᵀ (5 × n_reduced): its sensor
    /// blocks W̃_spᵀ, then its axis block.
    fn pose_coupling<S>(
        &self,
        lin: &Linearization,
        p: usize,
        (ds, dp, da): (&[V12], &[V5], &Option<V2>),
        out: &mut nalgebra::Matrix<f64, nalgebra::Const<5>, nalgebra::Dyn, S>,
    ) where
        S: nalgebra::StorageMut<f64, nalgebra::Const<5>, nalgebra::Dyn>,
    {
        let np = self.n_poses();
        for (s, d) in ds.iter().enumerate() {
            let w = &lin.w[s * np + p];
            for r in 0..12 {
                for c in 0..5 {
                    out[(c, 12 * s + r)] = w[(r, c)] * d[r] * dp[p][c];
                }
            }
        }
        if let (Some(blocks), Some(da)) = (&lin.axis, da) {
            let at_axis = 12 * ds.len();
            for r in 0..2 {
                for c in 0..5 {
                    out[(c, at_axis + r)] = blocks.w[p][(c, r)] * dp[p][c] * da[r];
                }
            }
        }
    }
}

/// Buffers of the reduced system kept from one solve to the next: a fit solves systems of
/// one shape a few dozen times, and fresh zeroed matrices of a megabyte each cost page faults
/// and clearing every time (an eighth of the fit).
struct Workspace {
    reduced: DMatrix<f64>,
    chunk: DMatrix<f64>,
    chunk_t: DMatrix<f64>,
    l_inv: DMatrix<f64>,
    product: DMatrix<f64>,
}

impl Workspace {
    fn new() -> Workspace {
        let empty = || DMatrix::zeros(0, 0);
        Workspace {
            reduced: empty(),
            chunk: empty(),
            chunk_t: empty(),
            l_inv: empty(),
            product: empty(),
        }
    }
}

/// Which marginal covariance blocks an undamped solve computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Marginals {
    sensors: bool,
    poses: bool,
    /// The sensors' joint covariance too (every pair's block).
    joint_sensors: bool,
}

impl Marginals {
    const ALL: Marginals = Marginals {
        sensors: true,
        poses: true,
        joint_sensors: true,
    };
}

/// Which unknowns a solve eliminates (the Schur complement is onto the others).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Elimination {
    /// The sensors (12 each): the reduced system is over the poses, 5 each.
    Sensors,
    /// The poses (5 each): the reduced system is over the sensors.
    Poses,
}

impl Elimination {
    /// The one leaving the smaller reduced system: its dense matrix (memory: its size
    /// squared) and factorisation (its cube) dominate, and forming it costs about the same
    /// either way (the other count times the square of the reduced size).
    fn for_size(sensors: usize, poses: usize) -> Elimination {
        if 12 * sensors < 5 * poses {
            Elimination::Poses
        } else {
            Elimination::Sensors
        }
    }

    /// Parameters in the reduced system (the axis's 2 aside).
    fn reduced_size(self, sensors: usize, poses: usize) -> usize {
        match self {
            Elimination::Sensors => 5 * poses,
            Elimination::Poses => 12 * sensors,
        }
    }
}

/// Poses whose contributions to the reduced system are summed in one matrix product.
const POSE_CHUNK: usize = 64;

/// Most history records the bundle stage adds: one per accepted step, in every round.
pub(crate) fn max_history(options: &BundleOptions) -> usize {
    options
        .max_iterations
        .saturating_mul(MAX_PLACEMENT_ROUNDS + 1)
}

/// About how much memory (bytes) the bundle stage allocates for `sensors` × `poses`, an
/// upper estimate: per reading its coupling block in the linearization (480 bytes, held
/// once) and the IRLS weights (the old and the new while they are re-estimated); per pose
/// its blocks, states and covariance; and the reduced system, its factor and its inverse
/// (the square of the smaller side, [`Elimination::for_size`]), with the sensor
/// elimination's stacked 12·sensors × 5·poses blocks (twice) or the pose elimination's
/// chunks (three).
pub(crate) fn working_memory_bytes(sensors: usize, poses: usize) -> u64 {
    let (s, p) = (sensors as f64, poses as f64);
    let elimination = Elimination::for_size(sensors, poses);
    let n = elimination.reduced_size(sensors, poses) as f64 + 2.0;
    let per_reading = 480.0 + 2.0 * 24.0;
    let per_pose = 2500.0;
    let mut bytes = s * p * per_reading + p * per_pose + 3.0 * n * n * 8.0;
    // The sensor elimination's stacked Zᵀ and, for the final uncertainties, L⁻¹ Zᵀ; the pose
    // elimination's chunk, its transpose and L⁻¹ times it (kept in the solves' workspace).
    bytes += match elimination {
        Elimination::Sensors => 2.0 * 12.0 * s * n * 8.0,
        Elimination::Poses => 3.0 * 5.0 * POSE_CHUNK as f64 * n * 8.0,
    };
    crate::memory::product_bytes(&[bytes])
}

/// True when no position moves by more than 10 nm and no gain entry by more than 1e-7 of the
/// nominal scale (about 6 counts per tesla).
fn step_is_tiny(step: &Step) -> bool {
    let sensors = step
        .sensors
        .iter()
        .all(|d| d.fixed_rows::<3>(0).amax() < 1e-8 && d.rows(3, 9).amax() < 6.0);
    sensors
        && step
            .poses
            .iter()
            .all(|d| d.fixed_rows::<3>(0).amax() < 1e-8 && d.fixed_rows::<2>(3).amax() < 1e-7)
}

fn apply(
    sensors: &[SensorState],
    poses: &[PoseState],
    axis: &MagnetAxis,
    step: &Step,
) -> (Vec<SensorState>, Vec<PoseState>, MagnetAxis) {
    let sensors = sensors
        .iter()
        .zip(&step.sensors)
        .map(|(s, d)| SensorState {
            position_m: s.position_m + d.fixed_rows::<3>(0),
            gain: s.gain + Matrix3::from_fn(|r, c| d[3 + 3 * r + c]),
            sigma: s.sigma,
        })
        .collect();
    let poses = poses
        .iter()
        .zip(&step.poses)
        .map(|(p, d)| {
            let t = tangent_basis(&p.direction);
            PoseState {
                position_m: p.position_m + d.fixed_rows::<3>(0),
                direction: (p.direction + t * d.fixed_rows::<2>(3)).normalize(),
            }
        })
        .collect();
    let axis = MagnetAxis {
        tilt: axis.tilt + step.axis,
    };
    (sensors, poses, axis)
}

/// Channels whose signal is far below what the nominal model predicts: dead or stuck.
fn dead_channels(
    problems: &[SensorProblem],
    strength_tm3: f64,
    counts_per_tesla: f64,
) -> Vec<(usize, f64, f64)> {
    let mut out = Vec::new();
    for problem in problems {
        let gain = problem.axes * counts_per_tesla;
        for a in (0..3).filter(|&a| problem.used[a]) {
            let mut measured = 0.0;
            let mut predicted = 0.0;
            let mut n = 0usize;
            for (p, pose) in problem.poses.iter().enumerate() {
                if problem.valid[p][a] {
                    let b = problem.field_t(strength_tm3, pose, &problem.nominal_position_m);
                    measured += problem.signal_counts[p][a].powi(2);
                    predicted += (gain.row(a) * b)[0].powi(2);
                    n += 1;
                }
            }
            if n > 0 {
                let (m, p) = ((measured / n as f64).sqrt(), (predicted / n as f64).sqrt());
                if m < DEAD_SIGNAL_RATIO * p {
                    out.push((3 * problem.index + a, m, p));
                }
            }
        }
    }
    out
}

pub(crate) fn fit(
    input: &CalibrationInput,
    problems: &[SensorProblem],
    strength_tm3: f64,
    counts_per_tesla: f64,
    options: &BundleOptions,
    progress: &mut dyn FnMut(&FitProgress<'_>) -> ControlFlow<()>,
) -> Result<BundleOutcome, CalibrationError> {
    fit_eliminating(
        input,
        problems,
        (strength_tm3, counts_per_tesla),
        options,
        None,
        progress,
    )
}

/// [`fit`] with every solve eliminating `elimination` (`None`: by size). Its steps: the
/// options checked, dead channels left out, the start from the joint fit at the nominal
/// poses, LM rounds with the placement prior re-estimated between them, then the
/// uncertainties, the report and the moment's split.
fn fit_eliminating(
    input: &CalibrationInput,
    problems: &[SensorProblem],
    (strength_tm3, counts_per_tesla): (f64, f64),
    options: &BundleOptions,
    elimination: Option<Elimination>,
    progress: &mut dyn FnMut(&FitProgress<'_>) -> ControlFlow<()>,
) -> Result<BundleOutcome, CalibrationError> {
    check_options(options)?;
    let (problems, exclusions, clipped_readings) =
        leave_out_dead_channels(problems, strength_tm3, counts_per_tesla);
    let (start, history) = joint::fit(&problems, strength_tm3, counts_per_tesla, progress)?;
    let used_poses = input.used_pose_indices();
    let mut problem = Problem::new(
        input,
        &problems,
        &used_poses,
        (strength_tm3, *options),
        elimination,
    );
    let mut fit = Iterate::start(&problem, &start);
    let mut recorder = Recorder::new(&problems, history);
    let placement = run_rounds(&mut problem, &mut fit, &mut recorder, progress)?;
    let (stds, mut sensor_covariance, magnet_axis) = final_uncertainties(&problem, &mut fit);

    let sse = problem.sensor_sse(&fit.sensors, &fit.poses);
    let mut fits: Vec<SensorFit> = problems
        .iter()
        .zip(&fit.sensors)
        .zip(sse.iter().zip(stds))
        .map(|((p, s), (&cost, std))| SensorFit {
            index: p.index,
            position_m: s.position_m,
            gain: s.gain,
            cost,
            residual_count: p.residual_count(),
            std,
        })
        .collect();
    let mut report = robust_report(
        &problem,
        (&fit.sensors, &fit.poses, &fit.axis),
        &used_poses,
        clipped_readings,
        placement,
        magnet_axis,
    );
    let refined = refined_poses(&problem, &fit.sensors, &fit.poses, &fit.axis, &used_poses);
    // Split the scale only now: the misfit, the robust weights and the refined poses above
    // are computed by `problem`, whose field strength is the nominal moment's, so they need the
    // gains that go with it. The readings predicted are the same either way.
    let mut moment_am2 = input.moment_am2;
    if options.estimate_moment {
        report.moment = split_moment(&problems, &mut fits, counts_per_tesla, input.moment_am2);
        if let Some(moment) = &report.moment {
            moment_am2 = moment.moment_am2;
            // The gains were divided by the moment's factor: so are their rows and columns.
            let alpha = moment.moment_am2 / moment.nominal_am2;
            if let Some(joint) = &mut sensor_covariance {
                let factor = |a: usize| if a % 12 < 3 { 1.0 } else { 1.0 / alpha };
                for b in 0..joint.ncols() {
                    for a in 0..joint.nrows() {
                        joint[(a, b)] *= factor(a) * factor(b);
                    }
                }
            }
        }
    }
    Ok(BundleOutcome {
        sensor_covariance,
        fits,
        history: recorder.history,
        poses: refined,
        report,
        exclusions,
        moment_am2,
    })
}

/// The placement prior's σ must be positive numbers.
fn check_options(options: &BundleOptions) -> Result<(), CalibrationError> {
    let invalid = |field: &str| CalibrationError::Invalid {
        field: field.to_string(),
        message: "must be positive".into(),
    };
    if !(options.prior_position_m.is_finite() && options.prior_position_m > 0.0) {
        return Err(invalid("bundle.prior_position_m"));
    }
    if !(options.prior_angle_rad.is_finite() && options.prior_angle_rad > 0.0) {
        return Err(invalid("bundle.prior_angle_rad"));
    }
    Ok(())
}

/// `problems` without their dead or stuck channels (left out before anything else, each an
/// exclusion with its reason) and without the sensors that have no reading left; with the
/// readings clipped at an ADC rail counted per used channel.
fn leave_out_dead_channels(
    problems: &[SensorProblem],
    strength_tm3: f64,
    counts_per_tesla: f64,
) -> (Vec<SensorProblem>, Vec<Exclusion>, Vec<(usize, usize)>) {
    let mut problems = problems.to_vec();
    let mut exclusions = Vec::new();
    for (channel, measured, predicted) in dead_channels(&problems, strength_tm3, counts_per_tesla) {
        exclusions.push(Exclusion {
            item: ExclusionTarget::Channel { index: channel },
            reason: format!(
                "dead or stuck: signal RMS {measured:.2} counts where about {predicted:.0} is expected"
            ),
        });
        for problem in problems.iter_mut().filter(|p| p.index == channel / 3) {
            problem.used[channel % 3] = false;
            for v in &mut problem.valid {
                v[channel % 3] = false;
            }
        }
    }
    let clipped_readings: Vec<(usize, usize)> = problems
        .iter()
        .flat_map(|p| {
            (0..3).filter(|&a| p.used[a]).filter_map(move |a| {
                let n = p.valid.iter().filter(|v| !v[a]).count();
                (n > 0).then_some((3 * p.index + a, n))
            })
        })
        .collect();
    problems.retain(|p| p.residual_count() > 0);
    (problems, exclusions, clipped_readings)
}

impl<'a> Problem<'a> {
    /// The bundle problem of `problems` over the input's used poses `used_poses`.
    fn new(
        input: &CalibrationInput,
        problems: &'a [SensorProblem],
        used_poses: &[usize],
        (strength_tm3, options): (f64, BundleOptions),
        elimination: Option<Elimination>,
    ) -> Problem<'a> {
        let nominal: Vec<MagnetPose> = used_poses.iter().map(|&i| input.poses[i].pose).collect();
        Problem {
            problems,
            nominal_tangent: nominal
                .iter()
                .map(|p| tangent_basis(&p.direction))
                .collect(),
            frames: used_poses
                .iter()
                .map(|&i| input.holder.pose_frames.get(i).copied().flatten())
                .collect(),
            tolerances: used_poses
                .iter()
                .map(|&i| input.pose_tolerances.get(i).copied().flatten())
                .collect(),
            nominal,
            strength_tm3,
            options,
            elimination,
        }
    }

    /// Sets each sensor's noise scale from its residuals at `sensors`, `poses`.
    fn rescale(&self, sensors: &mut [SensorState], poses: &[PoseState]) {
        let sigmas = self.noise_scales(sensors, poses);
        for (s, sigma) in sensors.iter_mut().zip(sigmas) {
            s.sigma = sigma;
        }
    }
}

/// The bundle's unknowns and LM's state from one step to the next.
struct Iterate {
    sensors: Vec<SensorState>,
    poses: Vec<PoseState>,
    axis: MagnetAxis,
    /// The IRLS weights LM holds fixed, and the cost at the current point with them.
    weights: Weights,
    cost: f64,
    /// The normal equations at the current point (damping is applied in `solve`).
    lin: Linearization,
    lambda: f64,
    workspace: Workspace,
    /// Steps kept and LM iterations so far, over every round.
    accepted: usize,
    iteration: usize,
}

impl Iterate {
    /// The sensors of the joint fit `start` at the nominal poses, the magnet on its axis.
    fn start(problem: &Problem, start: &[SensorFit]) -> Iterate {
        let poses: Vec<PoseState> = problem
            .nominal
            .iter()
            .map(|p| PoseState {
                position_m: p.position_m,
                direction: p.direction,
            })
            .collect();
        let mut sensors: Vec<SensorState> = start
            .iter()
            .map(|f| SensorState {
                position_m: f.position_m,
                gain: f.gain,
                sigma: 1.0,
            })
            .collect();
        problem.rescale(&mut sensors, &poses);
        let axis = MagnetAxis::default();
        let weights = problem.weights(&sensors, &poses, &axis);
        let cost = problem.cost(&sensors, &poses, &axis, &weights);
        let lin = problem.linearize(&sensors, &poses, &axis, &weights);
        Iterate {
            sensors,
            poses,
            axis,
            weights,
            cost,
            lin,
            lambda: 1e-4,
            workspace: Workspace::new(),
            accepted: 0,
            iteration: 0,
        }
    }

    /// The weights re-estimated at the current point, and the cost with them.
    fn reweight(&mut self, problem: &Problem) {
        self.weights = problem.weights(&self.sensors, &self.poses, &self.axis);
        self.cost = problem.cost(&self.sensors, &self.poses, &self.axis, &self.weights);
    }

    /// Moves to the trial point `(sensors, poses, axis)` whose cost is `trial_cost`.
    /// Re-weights (noise scales and robust weights) during the first steps, then holds the
    /// weights so the last steps are plain Gauss–Newton and converge fast.
    fn accept(
        &mut self,
        problem: &Problem,
        (sensors, poses, axis): (Vec<SensorState>, Vec<PoseState>, MagnetAxis),
        trial_cost: f64,
    ) {
        self.sensors = sensors;
        self.poses = poses;
        self.axis = axis;
        self.accepted += 1;
        if self.accepted <= RESCALE_STEPS {
            problem.rescale(&mut self.sensors, &self.poses);
            self.reweight(problem);
        } else {
            self.cost = trial_cost;
        }
        problem.linearize_into(
            &mut self.lin,
            &self.sensors,
            &self.poses,
            &self.axis,
            &self.weights,
        );
        self.lambda = (self.lambda * 0.1).max(1e-9);
    }
}

/// The bundle stage's history (after the joint start's records): one record per kept step,
/// each reported to the caller as it is made.
struct Recorder<'a> {
    problems: &'a [SensorProblem],
    residual_count: usize,
    first_iteration: usize,
    history: Vec<IterationRecord>,
}

impl<'a> Recorder<'a> {
    fn new(problems: &'a [SensorProblem], history: Vec<IterationRecord>) -> Recorder<'a> {
        Recorder {
            problems,
            residual_count: problems.iter().map(SensorProblem::residual_count).sum(),
            first_iteration: history.len(),
            history,
        }
    }

    /// Records the kept step that brought `fit` where it is and reports it; `Cancelled` when
    /// the caller asks to stop.
    fn record(
        &mut self,
        problem: &Problem,
        fit: &Iterate,
        progress: &mut dyn FnMut(&FitProgress<'_>) -> ControlFlow<()>,
    ) -> Result<(), CalibrationError> {
        let sse = problem.sensor_sse(&fit.sensors, &fit.poses);
        self.history.push(IterationRecord {
            iteration: self.first_iteration + fit.accepted - 1,
            total_cost: sse.iter().sum(),
            sensors: self
                .problems
                .iter()
                .zip(&fit.sensors)
                .map(|(p, s)| SensorParams::from_gain(&p.axes, s.position_m, &s.gain))
                .collect(),
            sensor_indices: self.problems.iter().map(|p| p.index).collect(),
        });
        let new_records = &self.history[self.history.len() - 1..];
        let report = FitProgress {
            method: Method::Bundle,
            iteration: fit.iteration,
            // Re-estimating the placement prior runs more rounds than one budget.
            total: problem.options.max_iterations.max(fit.iteration),
            cost: new_records[0].total_cost,
            rms_counts: rms(new_records[0].total_cost, self.residual_count),
            new_records,
        };
        if progress(&report).is_break() {
            return Err(CalibrationError::Cancelled);
        }
        Ok(())
    }
}

/// LM rounds, the placement prior re-estimated from the poses between them (when
/// `estimate_placement`) until it settles; the placement prior the fit ended with.
fn run_rounds(
    problem: &mut Problem,
    fit: &mut Iterate,
    recorder: &mut Recorder,
    progress: &mut dyn FnMut(&FitProgress<'_>) -> ControlFlow<()>,
) -> Result<PlacementTolerance, CalibrationError> {
    let mut placement = PlacementTolerance {
        position_m: problem.options.prior_position_m,
        angle_rad: problem.options.prior_angle_rad,
        estimated: false,
        rounds: 0,
    };
    for round in 0..=MAX_PLACEMENT_ROUNDS {
        lm_round(problem, fit, recorder, progress)?;
        if !problem.options.estimate_placement || round == MAX_PLACEMENT_ROUNDS {
            break;
        }
        let Some(change) = reestimate_placement(problem, fit) else {
            break;
        };
        placement = PlacementTolerance {
            position_m: problem.options.prior_position_m,
            angle_rad: problem.options.prior_angle_rad,
            estimated: true,
            rounds: round + 1,
        };
        if change < PLACEMENT_TOLERANCE_CHANGE {
            break;
        }
    }
    Ok(placement)
}

/// One LM run at the current prior, until it converges, its damping runs away or the
/// iteration cap: a step is kept when it lowers the cost, and each kept step is recorded.
fn lm_round(
    problem: &Problem,
    fit: &mut Iterate,
    recorder: &mut Recorder,
    progress: &mut dyn FnMut(&FitProgress<'_>) -> ControlFlow<()>,
) -> Result<(), CalibrationError> {
    for _ in 0..problem.options.max_iterations {
        fit.iteration += 1;
        let Some((step, _)) = problem.solve(&fit.lin, fit.lambda, &mut fit.workspace) else {
            fit.lambda *= 10.0;
            continue;
        };
        let trial = apply(&fit.sensors, &fit.poses, &fit.axis, &step);
        let trial_cost = problem.cost(&trial.0, &trial.1, &trial.2, &fit.weights);
        if !(trial_cost.is_finite() && trial_cost < fit.cost) {
            fit.lambda *= 10.0;
            if fit.lambda > 1e10 {
                break;
            }
            continue;
        }
        let decrease = (fit.cost - trial_cost) / fit.cost;
        fit.accept(problem, trial, trial_cost);
        recorder.record(problem, fit, progress)?;
        if fit.accepted > RESCALE_STEPS && (decrease < 1e-10 || step_is_tiny(&step)) {
            break;
        }
    }
    Ok(())
}

/// Empirical Bayes: the placement σ that makes the poses' deviations from nominal (with
/// their posterior uncertainty) most likely becomes the prior, and `fit` is re-weighted and
/// re-linearized for the next round with it. The largest relative change of the two σ;
/// `None` when there is no estimate (the prior is left as it was).
fn reestimate_placement(problem: &mut Problem, fit: &mut Iterate) -> Option<f64> {
    let poses_only = Marginals {
        sensors: false,
        poses: true,
        joint_sensors: false,
    };
    let (_, covariance) = problem.solve_for(&fit.lin, 0.0, poses_only, &mut fit.workspace)?;
    let (position_m, angle_rad) = placement_estimate(
        problem,
        &fit.poses,
        &fit.axis,
        &fit.weights,
        &fit.lin,
        &covariance?,
    )?;
    let change = (position_m / problem.options.prior_position_m - 1.0)
        .abs()
        .max((angle_rad / problem.options.prior_angle_rad - 1.0).abs());
    problem.options.prior_position_m = position_m;
    problem.options.prior_angle_rad = angle_rad;
    fit.reweight(problem);
    problem.linearize_into(
        &mut fit.lin,
        &fit.sensors,
        &fit.poses,
        &fit.axis,
        &fit.weights,
    );
    fit.lambda = 1e-4;
    Some(change)
}

/// Each sensor's parameter σ (the poses marginalised, when `covariance`) and the magnet
/// axis's estimate with its σ (when `estimate_magnet_axis`), from the undamped system at the
/// final point and weights: real units, since the readings are weighted by 1/σ².
fn final_uncertainties(
    problem: &Problem,
    fit: &mut Iterate,
) -> (
    Vec<Option<ParameterStd>>,
    Option<DMatrix<f64>>,
    Option<MagnetAxisEstimate>,
) {
    let options = &problem.options;
    let covariance = if options.covariance || options.estimate_magnet_axis {
        let sensors_only = Marginals {
            sensors: true,
            poses: false,
            joint_sensors: options.covariance && options.joint_sensor_covariance,
        };
        problem
            .solve_for(&fit.lin, 0.0, sensors_only, &mut fit.workspace)
            .and_then(|(_, c)| c)
    } else {
        None
    };
    let n_sensors = fit.sensors.len();
    let stds: Vec<Option<ParameterStd>> = match &covariance {
        Some(covariance) if options.covariance && covariance.sensors.len() == n_sensors => {
            let (ds, _) = Problem::scales(&fit.lin);
            (0..n_sensors)
                .map(|s| {
                    let sd = V12::from_fn(|r, _| {
                        (covariance.sensors[s][(r, r)].max(0.0)).sqrt() * ds[s][r]
                    });
                    Some(ParameterStd {
                        position_m: Vector3::new(sd[0], sd[1], sd[2]),
                        gain_counts_per_tesla: Matrix3::from_fn(|r, c| sd[3 + 3 * r + c]),
                    })
                })
                .collect()
        }
        _ => vec![None; n_sensors],
    };
    // The joint covariance back in real units: entry (a, b) times both parameters' scales.
    let joint = covariance
        .as_ref()
        .and_then(|c| c.joint_sensors.as_ref())
        .filter(|j| j.nrows() == 12 * n_sensors)
        .map(|j| {
            let (ds, _) = Problem::scales(&fit.lin);
            DMatrix::from_fn(j.nrows(), j.ncols(), |a, b| {
                j[(a, b)] * ds[a / 12][a % 12] * ds[b / 12][b % 12]
            })
        });
    let magnet_axis = options.estimate_magnet_axis.then(|| MagnetAxisEstimate {
        axis: fit.axis,
        std_rad: covariance
            .as_ref()
            .and_then(|c| c.axis)
            .map(|c| V2::new(c[(0, 0)].max(0.0).sqrt(), c[(1, 1)].max(0.0).sqrt())),
    });
    (stds, joint, magnet_axis)
}

/// Splits the moment × gain scale by assuming the chain's nominal sensitivity is right on
/// average (module docs): the gains of `fits` are divided by the common factor and the
/// moment multiplied by it. `None` (nothing changed) when no gain is positive.
fn split_moment(
    problems: &[SensorProblem],
    fits: &mut [SensorFit],
    counts_per_tesla: f64,
    nominal_am2: f64,
) -> Option<MomentEstimate> {
    let mut log_sum = 0.0;
    let mut n = 0usize;
    for (p, s) in problems.iter().zip(fits.iter()) {
        let (k, _) = super::decompose_gain(&p.axes, &s.gain);
        for v in k.iter().filter(|v| **v > 0.0) {
            log_sum += v.ln();
            n += 1;
        }
    }
    if n == 0 {
        return None;
    }
    let alpha = (log_sum / n as f64).exp() / counts_per_tesla;
    for f in fits.iter_mut() {
        f.gain /= alpha;
        if let Some(std) = &mut f.std {
            std.gain_counts_per_tesla /= alpha;
        }
    }
    Some(MomentEstimate {
        moment_am2: nominal_am2 * alpha,
        nominal_am2,
    })
}

/// One EM step of the placement σ (empirical Bayes on the pose priors): the mean over the
/// poses of each squared deviation from nominal plus its posterior variance, per position
/// coordinate and per direction component. Poses whose prior the robust loss down-weighted
/// (misplaced, not scattered) are left out. `None` when no pose is left.
fn placement_estimate(
    problem: &Problem,
    poses: &[PoseState],
    axis: &MagnetAxis,
    weights: &Weights,
    lin: &Linearization,
    covariance: &Covariance,
) -> Option<(f64, f64)> {
    let (_, dp) = Problem::scales(lin);
    let (mut position_sum, mut angle_sum, mut n) = (0.0, 0.0, 0usize);
    for (p, pose) in poses.iter().enumerate() {
        // A pose with its own tolerance says nothing of the fixture's.
        let trusted = weights.prior[p].iter().all(|&w| w >= REPORT_PRIOR_WEIGHT);
        if !trusted || !problem.placed(p) {
            continue;
        }
        let deviation = pose.position_m - problem.nominal[p].position_m;
        let expected = problem.expected_direction(p, axis);
        let turn = problem.nominal_tangent[p].transpose() * (pose.direction - expected);
        let block = &covariance.poses[p];
        let variance = |r: usize| block[(r, r)].max(0.0) * dp[p][r] * dp[p][r];
        position_sum += deviation.norm_squared() + (0..3).map(variance).sum::<f64>();
        angle_sum += turn.norm_squared() + (3..5).map(variance).sum::<f64>();
        n += 1;
    }
    if n == 0 {
        return None;
    }
    let clamp = |v: f64, (lo, hi): (f64, f64)| v.clamp(lo, hi);
    let position_m = clamp(
        (position_sum / (3 * n) as f64).sqrt(),
        PLACEMENT_POSITION_RANGE_M,
    );
    let angle_rad = clamp(
        (angle_sum / (2 * n) as f64).sqrt(),
        PLACEMENT_ANGLE_RANGE_RAD,
    );
    (position_m.is_finite() && angle_rad.is_finite()).then_some((position_m, angle_rad))
}

/// Mean robust weight per (sensor, channel) and per pose at the solution.
fn reading_weights(
    problem: &Problem,
    sensors: &[SensorState],
    poses: &[PoseState],
) -> (Vec<[f64; 3]>, Vec<f64>) {
    let loss = problem.options.loss;
    let np = poses.len();
    let mut per_channel = vec![[0.0; 3]; sensors.len()];
    let mut per_pose = vec![(0.0, 0usize); np];
    for (si, (sp, s)) in problem.problems.iter().zip(sensors).enumerate() {
        let mut count = [0usize; 3];
        for (p, pose) in poses.iter().enumerate() {
            let r = s.gain * sp.field_t(problem.strength_tm3, &problem.pose(pose), &s.position_m)
                - sp.signal_counts[p];
            for a in (0..3).filter(|&a| sp.valid[p][a]) {
                let w = loss.weight((r[a] / s.sigma).powi(2));
                per_channel[si][a] += w;
                count[a] += 1;
                per_pose[p].0 += w;
                per_pose[p].1 += 1;
            }
        }
        for a in 0..3 {
            per_channel[si][a] = if count[a] > 0 {
                per_channel[si][a] / count[a] as f64
            } else {
                1.0
            };
        }
    }
    let per_pose = per_pose
        .into_iter()
        .map(|(w, n)| if n > 0 { w / n as f64 } else { 1.0 })
        .collect();
    (per_channel, per_pose)
}

fn refined_poses(
    problem: &Problem,
    sensors: &[SensorState],
    poses: &[PoseState],
    axis: &MagnetAxis,
    used: &[usize],
) -> Vec<RefinedPose> {
    let (_, data_weights) = reading_weights(problem, sensors, poses);
    poses
        .iter()
        .enumerate()
        .map(|(p, pose)| {
            let nominal = problem.nominal[p];
            let prior_weight = problem
                .prior_residuals(p, pose, axis)
                .iter()
                .map(|z| problem.options.loss.weight(z * z))
                .fold(1.0, f64::min);
            RefinedPose {
                index: used[p],
                nominal,
                pose: problem.pose(pose),
                shift_m: (pose.position_m - nominal.position_m).norm(),
                angle_rad: physics::angle_between(&pose.direction, &nominal.direction),
                prior_weight,
                data_weight: data_weights[p],
            }
        })
        .collect()
}

fn robust_report(
    problem: &Problem,
    (sensors, poses, axis): (&[SensorState], &[PoseState], &MagnetAxis),
    used: &[usize],
    clipped_readings: Vec<(usize, usize)>,
    placement: PlacementTolerance,
    magnet_axis: Option<MagnetAxisEstimate>,
) -> RobustReport {
    let (per_channel, per_pose) = reading_weights(problem, sensors, poses);
    let mut sigmas: Vec<f64> = sensors.iter().map(|s| s.sigma).collect();
    sigmas.sort_by(f64::total_cmp);
    let median_sigma = sigmas.get(sigmas.len() / 2).copied().unwrap_or(1.0);
    let mut downweighted_channels = Vec::new();
    for ((sp, s), w) in problem.problems.iter().zip(sensors).zip(&per_channel) {
        let relative = (median_sigma / s.sigma).powi(2).min(1.0);
        for a in (0..3).filter(|&a| sp.used[a]) {
            let weight = relative * w[a];
            if weight < REPORT_WEIGHT {
                downweighted_channels.push((3 * sp.index + a, weight));
            }
        }
    }
    let mut downweighted_poses = Vec::new();
    for (p, pose) in poses.iter().enumerate() {
        let prior = problem
            .prior_residuals(p, pose, axis)
            .iter()
            .map(|z| problem.options.loss.weight(z * z))
            .fold(1.0, f64::min);
        if prior < REPORT_PRIOR_WEIGHT || per_pose[p] < REPORT_WEIGHT {
            downweighted_poses.push((used[p], prior.min(per_pose[p])));
        }
    }
    RobustReport {
        loss: problem.options.loss,
        sensor_noise_counts: problem
            .problems
            .iter()
            .zip(sensors)
            .map(|(sp, s)| (sp.id, s.sigma))
            .collect(),
        downweighted_channels,
        downweighted_poses,
        clipped_readings,
        placement,
        magnet_axis,
        moment: None,
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_support::*;
    use super::super::*;
    use super::{
        AxisBlocks, BundleOptions, Elimination, Linearization, M2, M5, M5x2, M12, M12x5,
        POSE_CHUNK, Problem, V2, V5, V12, tangent_basis,
    };
    use crate::rig::Rig;
    use nalgebra::{DMatrix, DVector, SMatrix, SVector};

    fn run(input: &CalibrationInput, options: &FitOptions) -> CalibrationResult {
        calibrate(input, options, &mut |_| ControlFlow::Continue(())).unwrap()
    }

    /// With the platform's placement error, the bundle beats the joint fit on held-out poses and
    /// comes down to the frame's own uncertainty: the mean placement error of the 99 poses,
    /// which no calibration can see (it moves the whole array with the platform).
    #[test]
    fn bundle_beats_joint_with_placement_error() {
        let rig = Rig::default_rig();
        for seed in [31u64, 41, 51] {
            let truth = perturbed_truth(&rig, seed);
            let (set, actual) = synthetic_captures_with_truth(&rig, &truth, 1.5, 0.5e-3, seed + 1);
            let input = CalibrationInput::from_captures(&rig, &set).unwrap();
            let joint = run(&input, &FitOptions::with_method(Method::Joint));
            let mut progress_calls = 0;
            let bundle = calibrate(&input, &FitOptions::with_method(Method::Bundle), &mut |p| {
                if p.method == Method::Bundle {
                    progress_calls += 1;
                }
                ControlFlow::Continue(())
            })
            .unwrap();
            assert!(progress_calls > 0);
            let frame_error = actual
                .iter()
                .zip(&input.poses)
                .map(|(a, n)| a.position_m - n.pose.position_m)
                .sum::<Vector3<f64>>()
                / 99.0;
            let (j_pos, j_ang) = held_out_errors(&joint.array_model(), &truth, 200, 0.15, 33);
            let (b_pos, b_ang) = held_out_errors(&bundle.array_model(), &truth, 200, 0.15, 33);
            println!(
                "seed {seed}: frame error {:.3?} mm; held-out joint {:.3?} mm {:.3}°, bundle {:.3?} mm {:.3}°",
                frame_error * 1e3,
                j_pos * 1e3,
                j_ang.to_degrees(),
                b_pos * 1e3,
                b_ang.to_degrees()
            );
            assert!(b_pos.max() < j_pos.max() && b_ang < j_ang);
            for a in 0..3 {
                assert!(
                    b_pos[a] < frame_error[a].abs() + 0.08e-3,
                    "axis {a}: {b_pos:?}"
                );
            }
            assert!(b_ang.to_degrees() < 0.12);
            // Refined poses are much closer to the truth than the nominal ones were (what is
            // left is mostly the frame's translation and rotation).
            let mean_error = |poses: &mut dyn Iterator<Item = (usize, Vector3<f64>)>| {
                poses
                    .map(|(i, p)| (p - actual[i].position_m).norm())
                    .sum::<f64>()
                    / 99.0
            };
            let refined = mean_error(
                &mut bundle
                    .refined_poses
                    .iter()
                    .map(|r| (r.index, r.pose.position_m)),
            );
            let nominal = mean_error(
                &mut input
                    .poses
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (i, p.pose.position_m)),
            );
            assert!(
                refined < 0.3 * nominal,
                "refined {refined} nominal {nominal}"
            );
            let sd = bundle.sensors[0].std.expect("bundle gives uncertainties");
            assert!(sd.position_m.iter().all(|v| *v > 0.0 && *v < 1e-3));
        }
    }

    /// The fixture's scatter is estimated from the poses: a placement of 1 mm / 1° and one of
    /// 0.5 mm / 0.5° (per coordinate, 1 σ) are found within 30 % whatever the starting prior,
    /// and fixing the prior (the operator's override) reports it as set.
    #[test]
    fn placement_scatter_is_estimated_from_the_poses() {
        let rig = Rig::default_rig();
        for (seed, placement_m) in [(61u64, 1e-3), (71, 0.5e-3)] {
            let truth = perturbed_truth(&rig, seed);
            let set = synthetic_captures(&rig, &truth, 1.5, placement_m, seed + 1);
            let input = CalibrationInput::from_captures(&rig, &set).unwrap();
            for start_m in [0.3e-3, 2e-3] {
                let mut options = FitOptions::with_method(Method::Bundle);
                options.bundle.prior_position_m = start_m;
                options.bundle.prior_angle_rad = (start_m * 1e3).to_radians();
                let result = run(&input, &options);
                let placement = result.robust.as_ref().unwrap().placement;
                println!(
                    "placement {placement_m} from {start_m}: {}",
                    placement.describe()
                );
                assert!(placement.estimated && placement.rounds > 0);
                let position_ratio = placement.position_m / placement_m;
                let angle_ratio = placement.angle_rad / (placement_m * 1e3).to_radians();
                assert!((0.7..1.3).contains(&position_ratio), "{position_ratio}");
                assert!((0.7..1.3).contains(&angle_ratio), "{angle_ratio}");
            }
            let mut fixed = FitOptions::with_method(Method::Bundle);
            fixed.bundle.estimate_placement = false;
            let placement = run(&input, &fixed).robust.unwrap().placement;
            assert!(!placement.estimated && placement.rounds == 0);
            assert_eq!(placement.position_m, fixed.bundle.prior_position_m);
        }
    }

    /// A magnet whose magnetisation is 2° off its geometric axis: the fit finds the offset
    /// (within 0.15°) and still meets the aligned magnet's figures; held out, the located
    /// direction is the magnetisation's. An aligned magnet is found aligned.
    #[test]
    fn the_magnetisation_axis_is_estimated() {
        use crate::holder::MagnetAxis;
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 81);
        for tilt in [
            nalgebra::Vector2::new(0.03, -0.02),
            nalgebra::Vector2::zeros(),
        ] {
            let magnet_axis = MagnetAxis { tilt };
            let bench = Bench {
                noise_counts: 1.5,
                placement_m: 0.5e-3,
                placement_rad: 0.5f64.to_radians(),
                magnet_axis,
            };
            let (set, _) = synthetic_bench(&rig, &truth, &bench, 82);
            let input = CalibrationInput::from_captures(&rig, &set).unwrap();
            let result = run(&input, &FitOptions::with_method(Method::Bundle));
            let found = result.robust.as_ref().unwrap().magnet_axis.unwrap();
            println!(
                "true {:.3}°: {}",
                magnet_axis.offset_rad().to_degrees(),
                found.describe()
            );
            let error = (found.axis.in_holder() - magnet_axis.in_holder()).norm();
            assert!(
                error.to_degrees() < 0.15,
                "axis off by {:.3}°",
                error.to_degrees()
            );
            assert!(found.std_rad.is_some_and(|sd| sd.norm().to_degrees() < 0.2));
            let (pos, ang) = held_out_errors(&result.array_model(), &truth, 200, 0.15, 83);
            assert!(
                pos.max() < 0.15e-3 && ang.to_degrees() < 0.12,
                "{pos:?} {ang}"
            );
            if tilt != nalgebra::Vector2::zeros() {
                let mut aligned = FitOptions::with_method(Method::Bundle);
                aligned.bundle.estimate_magnet_axis = false;
                let without = run(&input, &aligned);
                assert!(without.robust.as_ref().unwrap().magnet_axis.is_none());
                println!(
                    "held out with the axis {:.3?} mm, without {:.3?} mm",
                    pos * 1e3,
                    held_out_errors(&without.array_model(), &truth, 200, 0.15, 83).0 * 1e3
                );
            }
        }
    }

    /// The Schur step and covariance equal a dense solve of the whole damped, scaled system,
    /// whichever unknowns are eliminated.
    #[test]
    fn schur_solve_matches_a_dense_solve() {
        // 70 poses: more than one chunk of poses.
        for (elimination, np) in [
            (Elimination::Sensors, 6),
            (Elimination::Poses, 6),
            (Elimination::Poses, 70),
        ] {
            for with_axis in [false, true] {
                check_schur_solve(with_axis, elimination, np);
            }
        }
    }

    fn check_schur_solve(with_axis: bool, elimination: Elimination, np: usize) {
        assert!(np > POSE_CHUNK || np == 6);
        let ns = 4;
        let mut seed = 12345u64;
        let mut rnd = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        let mut lin = Linearization {
            u: vec![M12::zeros(); ns],
            g_s: vec![V12::zeros(); ns],
            v: vec![M5::identity() * 0.5; np],
            g_p: vec![V5::zeros(); np],
            w: vec![M12x5::zeros(); ns * np],
            axis: None,
        };
        for s in 0..ns {
            for p in 0..np {
                let js = SMatrix::<f64, 3, 12>::from_fn(|_, _| rnd());
                let jp = SMatrix::<f64, 3, 5>::from_fn(|_, _| rnd());
                let r = SVector::<f64, 3>::from_fn(|_, _| rnd());
                lin.u[s] += js.transpose() * js;
                lin.v[p] += jp.transpose() * jp;
                lin.w[s * np + p] = js.transpose() * jp;
                lin.g_s[s] += js.transpose() * r;
                lin.g_p[p] += jp.transpose() * r;
            }
        }
        if with_axis {
            let mut blocks = AxisBlocks {
                v: M2::identity() * 0.1,
                g: V2::zeros(),
                w: vec![M5x2::zeros(); np],
            };
            for p in 0..np {
                let jp = SMatrix::<f64, 2, 5>::from_fn(|_, _| rnd());
                let jg = SMatrix::<f64, 2, 2>::from_fn(|_, _| rnd());
                let r = V2::from_fn(|_, _| rnd());
                lin.v[p] += jp.transpose() * jp;
                lin.g_p[p] += jp.transpose() * r;
                blocks.v += jg.transpose() * jg;
                blocks.w[p] += jp.transpose() * jg;
                blocks.g += jg.transpose() * r;
            }
            lin.axis = Some(blocks);
        }
        // Sensor 2's last parameter has no data (an excluded channel).
        for i in 0..12 {
            lin.u[2][(11, i)] = 0.0;
            lin.u[2][(i, 11)] = 0.0;
        }
        lin.g_s[2][11] = 0.0;
        for p in 0..np {
            for c in 0..5 {
                lin.w[2 * np + p][(11, c)] = 0.0;
            }
        }
        let pose = MagnetPose::new(Vector3::new(0.0, 0.1, 0.0), Vector3::x());
        let problem = Problem {
            problems: &[],
            nominal: vec![pose; np],
            nominal_tangent: vec![tangent_basis(&pose.direction); np],
            frames: Vec::new(),
            tolerances: Vec::new(),
            strength_tm3: 1e-7,
            options: BundleOptions::default(),
            elimination: None,
        };
        let n_axis = if with_axis { 2 } else { 0 };
        let n = 12 * ns + 5 * np + n_axis;
        let mut h = DMatrix::<f64>::zeros(n, n);
        let mut g = DVector::<f64>::zeros(n);
        for s in 0..ns {
            h.view_mut((12 * s, 12 * s), (12, 12)).copy_from(&lin.u[s]);
            g.rows_mut(12 * s, 12).copy_from(&lin.g_s[s]);
            for p in 0..np {
                let w = &lin.w[s * np + p];
                h.view_mut((12 * s, 12 * ns + 5 * p), (12, 5)).copy_from(w);
                h.view_mut((12 * ns + 5 * p, 12 * s), (5, 12))
                    .copy_from(&w.transpose());
            }
        }
        for p in 0..np {
            h.view_mut((12 * ns + 5 * p, 12 * ns + 5 * p), (5, 5))
                .copy_from(&lin.v[p]);
            g.rows_mut(12 * ns + 5 * p, 5).copy_from(&lin.g_p[p]);
        }
        if let Some(blocks) = &lin.axis {
            let at = 12 * ns + 5 * np;
            h.view_mut((at, at), (2, 2)).copy_from(&blocks.v);
            g.rows_mut(at, 2).copy_from(&blocks.g);
            for p in 0..np {
                let row = 12 * ns + 5 * p;
                h.view_mut((row, at), (5, 2)).copy_from(&blocks.w[p]);
                h.view_mut((at, row), (2, 5))
                    .copy_from(&blocks.w[p].transpose());
            }
        }
        let d = DVector::from_fn(n, |i, _| {
            if h[(i, i)] > 0.0 {
                1.0 / h[(i, i)].sqrt()
            } else {
                0.0
            }
        });
        for lambda in [0.0, 1e-3] {
            let mut scaled = DMatrix::from_fn(n, n, |r, c| h[(r, c)] * d[r] * d[c]);
            for i in 0..n {
                scaled[(i, i)] += if d[i] > 0.0 { lambda } else { 1.0 };
            }
            let inverse = scaled.clone().try_inverse().unwrap();
            let dense = -(&inverse * g.component_mul(&d)).component_mul(&d);
            let (step, blocks) = match elimination {
                Elimination::Sensors => problem.solve_eliminating_sensors(&lin, lambda),
                Elimination::Poses => problem.solve_eliminating_poses(&lin, lambda),
            }
            .unwrap();
            for s in 0..ns {
                for r in 0..12 {
                    let want = dense[12 * s + r];
                    assert!((step.sensors[s][r] - want).abs() < 1e-9 * (1.0 + want.abs()));
                }
            }
            for p in 0..np {
                for r in 0..5 {
                    let want = dense[12 * ns + 5 * p + r];
                    assert!((step.poses[p][r] - want).abs() < 1e-9 * (1.0 + want.abs()));
                }
            }
            if with_axis {
                let at = 12 * ns + 5 * np;
                for r in 0..2 {
                    let want = dense[at + r];
                    assert!((step.axis[r] - want).abs() < 1e-9 * (1.0 + want.abs()));
                }
            }
            if lambda == 0.0 {
                let blocks = blocks.unwrap();
                if with_axis {
                    let at = 12 * ns + 5 * np;
                    let axis = blocks.axis.unwrap();
                    for r in 0..2 {
                        let want = inverse[(at + r, at + r)] * d[at + r] * d[at + r];
                        assert!((axis[(r, r)] - want).abs() < 1e-8 * (1.0 + want.abs()));
                    }
                }
                assert_eq!(blocks.sensors.len(), ns);
                for p in 0..np {
                    for r in 0..5 {
                        for c in 0..5 {
                            let at = 12 * ns + 5 * p;
                            let want = inverse[(at + r, at + c)];
                            let got = blocks.poses[p][(r, c)];
                            assert!(
                                (got - want).abs() < 1e-8 * (1.0 + want.abs()),
                                "{got} {want}"
                            );
                        }
                    }
                }
                for s in 0..ns {
                    for r in 0..12 {
                        for c in 0..12 {
                            let want = inverse[(12 * s + r, 12 * s + c)];
                            let got = blocks.sensors[s][(r, c)];
                            assert!(
                                (got - want).abs() < 1e-8 * (1.0 + want.abs()),
                                "{got} {want}"
                            );
                        }
                    }
                }
                // The joint covariance: every sensor pair's block of the dense inverse.
                let joint = blocks.joint_sensors.unwrap();
                assert_eq!(joint.shape(), (12 * ns, 12 * ns));
                for a in 0..12 * ns {
                    for b in 0..12 * ns {
                        let (want, got) = (inverse[(a, b)], joint[(a, b)]);
                        assert!(
                            (got - want).abs() < 1e-8 * (1.0 + want.abs()),
                            "joint ({a}, {b}): {got} {want}"
                        );
                    }
                }
            } else {
                assert!(blocks.is_none());
            }
        }
    }

    /// The whole fit gives the same sensors, poses, placement and uncertainties whichever
    /// unknowns its solves eliminate (the poses are, for 32 sensors × 99 poses; the sensors
    /// were before issue 25). Measured: 1e-12 or less relative apart.
    #[test]
    fn the_fit_is_the_same_whichever_unknowns_are_eliminated() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 91);
        let (set, _) = synthetic_bench(
            &rig,
            &truth,
            &Bench {
                noise_counts: 1.5,
                placement_m: 0.5e-3,
                placement_rad: 0.5f64.to_radians(),
                magnet_axis: crate::holder::MagnetAxis {
                    tilt: nalgebra::Vector2::new(0.02, 0.01),
                },
            },
            92,
        );
        let input = CalibrationInput::from_captures(&rig, &set).unwrap();
        let problems = input.sensor_problems();
        let strength = crate::physics::dipole_strength_tm3(input.moment_am2);
        let c = rig.readout.counts_per_tesla();
        assert_eq!(
            Elimination::for_size(problems.len(), 99),
            Elimination::Poses
        );
        let fit = |elimination| {
            super::fit_eliminating(
                &input,
                &problems,
                (strength, c),
                &BundleOptions::default(),
                Some(elimination),
                &mut |_| ControlFlow::Continue(()),
            )
            .unwrap()
        };
        let (a, b) = (fit(Elimination::Sensors), fit(Elimination::Poses));
        let mut worst: f64 = 0.0;
        let mut compare = |x: f64, y: f64, scale: f64| {
            worst = worst.max((x - y).abs() / scale);
        };
        assert_eq!(a.fits.len(), b.fits.len());
        for (fa, fb) in a.fits.iter().zip(&b.fits) {
            for k in 0..3 {
                compare(fa.position_m[k], fb.position_m[k], 0.1);
            }
            for (ga, gb) in fa.gain.iter().zip(fb.gain.iter()) {
                compare(*ga, *gb, c);
            }
            compare(fa.cost, fb.cost, fa.cost);
            let (sa, sb) = (fa.std.unwrap(), fb.std.unwrap());
            for k in 0..3 {
                compare(sa.position_m[k], sb.position_m[k], sa.position_m[k]);
            }
        }
        for (pa, pb) in a.poses.iter().zip(&b.poses) {
            for k in 0..3 {
                compare(pa.pose.position_m[k], pb.pose.position_m[k], 0.1);
                compare(pa.pose.direction[k], pb.pose.direction[k], 1.0);
            }
        }
        let (ra, rb) = (&a.report, &b.report);
        compare(
            ra.placement.position_m,
            rb.placement.position_m,
            ra.placement.position_m,
        );
        compare(
            ra.placement.angle_rad,
            rb.placement.angle_rad,
            ra.placement.angle_rad,
        );
        assert_eq!(ra.placement.rounds, rb.placement.rounds);
        let (xa, xb) = (ra.magnet_axis.unwrap(), rb.magnet_axis.unwrap());
        for k in 0..2 {
            compare(xa.axis.tilt[k], xb.axis.tilt[k], 1.0);
            compare(
                xa.std_rad.unwrap()[k],
                xb.std_rad.unwrap()[k],
                xa.std_rad.unwrap()[k],
            );
        }
        println!(
            "largest relative difference {worst:e}; accepted steps {} and {}",
            a.history.len(),
            b.history.len()
        );
        assert!(worst < 1e-9, "{worst:e}");
    }

    #[test]
    fn bundle_respects_exclusions_and_cancels() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 7);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.5e-3, 8);
        let mut input = CalibrationInput::from_captures(&rig, &set).unwrap();
        input.excluded_sensors = vec![10];
        input.excluded_poses = vec![5];
        input.excluded_channels = vec![0];
        let result = run(&input, &FitOptions::with_method(Method::Bundle));
        assert!(!result.sensors[9].fitted);
        assert_eq!(result.refined_poses.len(), 98);
        assert!(result.refined_poses.iter().all(|p| p.index != 5));
        assert!(result.excluded_channels.starts_with(&[0, 27, 28, 29]));
        let (pos, _) = worst_errors(&result, &truth);
        assert!(pos < 1e-3, "worst position error {pos}");

        let mut bundle_steps = 0;
        let err = calibrate(&input, &FitOptions::with_method(Method::Bundle), &mut |p| {
            if p.method == Method::Bundle {
                bundle_steps += 1;
                return ControlFlow::Break(());
            }
            ControlFlow::Continue(())
        })
        .unwrap_err();
        assert!(matches!(err, CalibrationError::Cancelled));
        assert_eq!(bundle_steps, 1);
    }
}

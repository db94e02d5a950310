//! Magnet localization (SPEC §7): position and direction (5 DOF, |h| = 1) from one frame of
//! baseline-subtracted counts, by Levenberg–Marquardt with the analytic Jacobian.
//!
//! - **Direction chart.** The direction is moved in the tangent plane of a centre direction c:
//!   h(a, b) = (c + a e₁ + b e₂) / |c + a e₁ + b e₂|. The chart has no pole; when a run ends far
//!   from its centre the chart is re-centred on the result and LM runs again, so the last run
//!   always ends near a = b = 0, where (a, b) are radians along e₁, e₂.
//! - **Cold start.** The field is linear in the moment vector, so at every node of a coarse grid
//!   over the working volume the best moment is solved linearly (normal matrices precomputed per
//!   node by [`Locator::new`]); the best distinct nodes seed LM in turn until one explains the
//!   signal to a few per cent, and the lowest cost wins.
//! - **Convergence.** A fix is `converged` when LM stopped on a tolerance, everything is finite,
//!   and the residual RMS is at most `max_relative_residual` × the signal RMS (the model
//!   explains the signal). Garbage, a removed magnet or a wrong model fail the last test.
//! - **Uncertainty.** Covariance σ² (JᵀJ)⁻¹ at the solution, σ = the given noise or the residual
//!   standard deviation (SSR / (m − 5)). [`cramer_rao`] gives the same bound for a known pose.
//! - **Noise weighting.** With a noise per channel σ_c ([`Locator::with_channel_noise`], from
//!   the bundle's baselines) every residual, every Jacobian row and the cold start's linear
//!   solve are weighted by σ_ref / σ_c, σ_ref = the RMS of σ_c over the used channels, so a
//!   noisy channel counts less and the weighted numbers stay in counts of a typical channel.
//!   σ_c is floored at [`MIN_CHANNEL_NOISE_COUNTS`] (a channel that never moved over the
//!   baseline would otherwise weigh infinitely). Residual and signal RMS, the convergence test
//!   and the uncertainties (with σ = σ_ref unless a noise is given) are then the weighted ones,
//!   which makes JᵀJ / σ_ref² the exact Fisher information.
//! - **Uniform background** ([`LocateOptions::estimate_background`], SPEC §12.3). A field b
//!   that is the same at every sensor (world tesla; the Earth's field after the array turned,
//!   another room) is 3 more unknowns: counts = G (B_magnet + b). The magnet's field falls off
//!   as 1/R³ across the array and b does not, so the array's spread separates them. LM then
//!   has 8 unknowns (b in µT for conditioning), the cold start's linear solve at each node
//!   projects the uniform fields out (moment and b solved together), and the uncertainties
//!   come from the 8 × 8 information: the Cramér–Rao price of not knowing b
//!   ([`cramer_rao_with_background`]).

use std::cell::Cell;

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::storage::Owned;
use nalgebra::{
    DVector, Dyn, Matrix3, Matrix3x2, Matrix5, OMatrix, SMatrix, SVector, U5, U8, Vector3, Vector5,
};

use crate::captures::channel_name;
use crate::model::ArrayModel;
use crate::physics::{self, MagnetPose};
use crate::rig::{MIN_SENSORS, Readout};

/// Re-centre the direction chart when a run ends farther than this from its centre (rad).
const RECENTRE_RAD: f64 = 0.2;
/// At most this many chart runs per refinement (each a full LM).
const MAX_CHART_RUNS: usize = 4;
// Finest grid allowed, so a typo cannot ask for millions of nodes.
use crate::volume::MIN_GRID_SPACING_M;
/// Smallest per-channel noise a weight is made from: the ADC's quantisation noise, 1/√12 counts.
pub const MIN_CHANNEL_NOISE_COUNTS: f64 = 0.288_675_134_594_812_9;
pub use crate::volume::{MAX_LATTICE_NODES, lattice_fits};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LocateError {
    #[error("expected {expected} counts (3 per sensor), got {got}")]
    WrongLength { expected: usize, got: usize },
    #[error("channel {} (index {channel}) is not a finite number ({value})", channel_name(*channel))]
    NonFinite { channel: usize, value: f64 },
    #[error("only {used} sensors have a usable channel; localization needs at least {required}")]
    TooFewSensors { used: usize, required: usize },
    #[error("model: {0}")]
    InvalidModel(String),
    #[error("guess: {0}")]
    InvalidGuess(String),
    #[error("options: {0}")]
    InvalidOptions(String),
    #[error("the data's sensors do not match the array's: {0}")]
    SensorIds(String),
    /// The working volume has no grid node a cold start could use.
    #[error("{}", empty_volume_message(.rig.as_deref(), volume, *clearance_m))]
    EmptyVolume {
        /// [`WorkingVolume::describe`] of the volume.
        volume: String,
        clearance_m: f64,
        /// The rig whose `[volume]` to set, when the caller knows it ([`LocateError::for_rig`]).
        rig: Option<String>,
    },
}

fn empty_volume_message(rig: Option<&str>, volume: &str, clearance_m: f64) -> String {
    let rig = rig.map_or_else(|| "the rig".to_string(), |r| format!("rig {r}"));
    format!(
        "the working volume ({volume}) has no grid node at least {:.0} mm from every sensor; \
         set [volume] in {rig}: shape with centre_m and its size (SPEC §7.1), or range_m to \
         reach farther from a flat array",
        clearance_m * 1e3
    )
}

impl LocateError {
    /// Names `rig` in an [`LocateError::EmptyVolume`] (other errors are returned as they are).
    pub fn for_rig(self, rig: &str) -> LocateError {
        match self {
            LocateError::EmptyVolume {
                volume,
                clearance_m,
                ..
            } => LocateError::EmptyVolume {
                volume,
                clearance_m,
                rig: Some(rig.to_string()),
            },
            other => other,
        }
    }
}

/// For data whose sensors come as sensor 1, 2, … `sensor_count` (a frame, SPEC §9; the
/// columns of a captures CSV, §10), the data channel behind each of `model`'s channels: its
/// sensors are matched by id, wherever they are in its list. Fails naming the ids that are
/// on one side only. Feed `raw[map[c]]` for model channel `c` to [`RawLocator::locate`].
pub fn channel_map_by_id(
    model: &ArrayModel,
    sensor_count: usize,
) -> Result<Vec<usize>, LocateError> {
    let ids: Vec<u32> = model.sensors.iter().map(|s| s.id).collect();
    crate::captures::channel_map_by_id(sensor_count, &ids).map_err(LocateError::SensorIds)
}

pub use crate::volume::WorkingVolume;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocateOptions {
    /// Noise per channel for the uncertainties; `None` estimates it from the residuals.
    pub noise_counts: Option<f64>,
    /// Cold-start search region; `None` derives it from the model's layout
    /// ([`WorkingVolume::from_model`]); callers with a bundle or a rig pass
    /// [`crate::volume::resolve`]'s.
    pub working_volume: Option<WorkingVolume>,
    /// Coarsest spacing of the cold-start grid (adapted to the volume and refined near the
    /// sensors, [`WorkingVolume::grid`]).
    pub grid_spacing_m: f64,
    /// Grid nodes keep this far from every sensor (and up to this far inside the volume's sides).
    pub sensor_clearance_m: f64,
    /// At most this many distinct grid minima seed LM on a cold start, best first; the search
    /// stops at the first fix whose residual RMS is below `early_accept_relative_residual` ×
    /// the signal RMS.
    pub cold_candidates: usize,
    pub early_accept_relative_residual: f64,
    /// `converged` requires residual RMS ≤ this × signal RMS.
    pub max_relative_residual: f64,
    /// When a warm start does not converge, try a cold start and keep the better fix.
    pub fallback_to_cold: bool,
    /// Estimate a uniform background field (3 more unknowns, world tesla) with every fix
    /// (see the module docs); the fix reports it in [`Fix::background_t`].
    pub estimate_background: bool,
}

impl Default for LocateOptions {
    fn default() -> Self {
        Self {
            noise_counts: None,
            working_volume: None,
            grid_spacing_m: 0.04,
            sensor_clearance_m: 0.02,
            cold_candidates: 2,
            early_accept_relative_residual: 0.05,
            max_relative_residual: 0.5,
            fallback_to_cold: true,
            estimate_background: false,
        }
    }
}

/// How the returned fix was started.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StartKind {
    Warm,
    Cold,
    /// The warm start did not converge; the fix comes from the cold start that followed.
    ColdAfterWarm,
}

/// One localization result.
#[derive(Debug, Clone, PartialEq)]
pub struct Fix {
    pub pose: MagnetPose,
    /// RMS of (model − measured) over the used channels.
    pub residual_rms_counts: f64,
    /// RMS of the measured signal over the used channels (what the fit had to explain).
    pub signal_rms_counts: f64,
    pub converged: bool,
    /// LM iterations (Jacobian evaluations) of the refinement that produced the pose.
    pub iterations: usize,
    pub start: StartKind,
    /// Number of channels fitted.
    pub channels_used: usize,
    /// The per-channel σ behind the uncertainties (given or estimated).
    pub noise_counts: f64,
    /// 1-σ of x, y, z; infinite when the information matrix is singular.
    pub sigma_position_m: Vector3<f64>,
    /// 1-σ of the direction's angular error: √(trace of the 2 × 2 tangent covariance).
    pub sigma_direction_rad: f64,
    /// 1-σ of the direction's world components hx, hy, hz.
    pub sigma_direction_components: Vector3<f64>,
    /// Covariance of (x, y, z [m], a, b [rad]) with a, b along `direction_tangent_basis`;
    /// `None` when JᵀJ is singular.
    pub covariance: Option<Matrix5<f64>>,
    /// Unit vectors e₁, e₂ ⊥ the fitted direction that define a and b.
    pub direction_tangent_basis: [Vector3<f64>; 2],
    /// The uniform background field estimated with the fix (world tesla), when
    /// [`LocateOptions::estimate_background`] asked for it; the uncertainties then include
    /// the cost of not knowing it.
    pub background_t: Option<Vector3<f64>>,
}

impl Fix {
    pub fn relative_residual(&self) -> f64 {
        self.residual_rms_counts / self.signal_rms_counts
    }
}

/// One sensor as the solver uses it.
#[derive(Debug, Clone)]
struct SensorData {
    position_m: Vector3<f64>,
    gain: Matrix3<f64>,
    used: [bool; 3],
    /// Gᵀ E G, E masking excluded axes: the sensor's share of the moment normal matrix.
    gram: Matrix3<f64>,
}

/// The validated sensors of a model.
#[derive(Debug, Clone)]
struct SensorSet {
    sensors: Vec<SensorData>,
    strength_tm3: f64,
    /// The magnet model (SPEC §3.1).
    magnet: crate::magnet::MagnetShape,
    channel_count: usize,
    used_channels: Vec<usize>,
    /// σ_ref / σ_c per channel (all channels, 1 without noise information).
    weights: Vec<f64>,
    /// σ_ref: the RMS noise over the used channels, when the noise per channel is known.
    reference_noise_counts: Option<f64>,
}

impl SensorSet {
    fn new(model: &ArrayModel) -> Result<SensorSet, LocateError> {
        SensorSet::weighted(model, None)
    }

    fn weighted(
        model: &ArrayModel,
        channel_noise_counts: Option<&[f64]>,
    ) -> Result<SensorSet, LocateError> {
        if !(model.moment_am2.is_finite() && model.moment_am2 > 0.0) {
            return Err(LocateError::InvalidModel(format!(
                "magnet moment {} A·m² must be a positive number",
                model.moment_am2
            )));
        }
        let channel_count = model.channel_count();
        let (weights, reference_noise_counts) = match channel_noise_counts {
            None => (vec![1.0; channel_count], None),
            Some(noise) => channel_weights(model, noise)?,
        };
        if let Some(&bad) = model
            .excluded_channels
            .iter()
            .find(|&&c| c >= channel_count)
        {
            return Err(LocateError::InvalidModel(format!(
                "excluded channel {bad} does not exist ({channel_count} channels)"
            )));
        }
        let mut sensors = Vec::with_capacity(model.sensors.len());
        let mut used_channels = Vec::with_capacity(channel_count);
        for (i, s) in model.sensors.iter().enumerate() {
            if !s.position_m.iter().all(|v| v.is_finite()) {
                return Err(LocateError::InvalidModel(format!(
                    "sensor {}: position_m is not finite",
                    s.id
                )));
            }
            if !s.gain_counts_per_tesla.iter().all(|v| v.is_finite()) {
                return Err(LocateError::InvalidModel(format!(
                    "sensor {}: gain_counts_per_tesla is not finite",
                    s.id
                )));
            }
            let mut used = [false; 3];
            let mut masked = Matrix3::zeros();
            for (axis, u) in used.iter_mut().enumerate() {
                let channel = 3 * i + axis;
                *u = model.is_channel_used(channel);
                if *u {
                    used_channels.push(channel);
                    masked.set_row(
                        axis,
                        &(s.gain_counts_per_tesla.row(axis) * weights[channel]),
                    );
                }
            }
            // Rows weighted: residuals, Jacobian and the grid's moment solve all see W·G.
            let w = Vector3::new(weights[3 * i], weights[3 * i + 1], weights[3 * i + 2]);
            sensors.push(SensorData {
                position_m: s.position_m,
                gain: Matrix3::from_diagonal(&w) * s.gain_counts_per_tesla,
                used,
                gram: masked.transpose() * masked,
            });
        }
        // The one rule of how many sensors a fix needs (a fit refuses below it too).
        let used_sensors = model.usable_sensor_count();
        if used_sensors < MIN_SENSORS {
            return Err(LocateError::TooFewSensors {
                used: used_sensors,
                required: MIN_SENSORS,
            });
        }
        Ok(SensorSet {
            sensors,
            strength_tm3: model.strength_tm3(),
            magnet: model.magnet,
            channel_count,
            used_channels,
            weights,
            reference_noise_counts,
        })
    }

    fn field_t(&self, strength_tm3: f64, pose: &MagnetPose, point: &Vector3<f64>) -> Vector3<f64> {
        self.magnet.field_t(strength_tm3, pose, point)
    }

    fn field_with_jacobians(
        &self,
        strength_tm3: f64,
        pose: &MagnetPose,
        point: &Vector3<f64>,
    ) -> physics::FieldJacobians {
        self.magnet.field_with_jacobians(strength_tm3, pose, point)
    }

    /// Predicted minus measured, over the used channels; `measured` is already compacted.
    fn residuals(&self, pose: &MagnetPose, measured: &[f64]) -> DVector<f64> {
        let mut out = DVector::zeros(measured.len());
        let mut row = 0;
        for s in &self.sensors {
            if !s.used.iter().any(|&u| u) {
                continue;
            }
            let counts = s.gain * self.field_t(self.strength_tm3, pose, &s.position_m);
            for axis in 0..3 {
                if s.used[axis] {
                    out[row] = counts[axis] - measured[row];
                    row += 1;
                }
            }
        }
        out
    }

    /// ∂(counts)/∂(x, y, z, a, b) over the used channels, `tangent` = ∂h/∂(a, b).
    fn jacobian(&self, pose: &MagnetPose, tangent: &Matrix3x2<f64>) -> OMatrix<f64, Dyn, U5> {
        let mut out = OMatrix::<f64, Dyn, U5>::zeros(self.used_channels.len());
        let mut row = 0;
        for s in &self.sensors {
            if !s.used.iter().any(|&u| u) {
                continue;
            }
            let fj = self.field_with_jacobians(self.strength_tm3, pose, &s.position_m);
            let d_position = s.gain * fj.d_field_d_magnet_position();
            let d_chart = s.gain * (fj.d_field_d_direction * tangent);
            for axis in 0..3 {
                if s.used[axis] {
                    for k in 0..3 {
                        out[(row, k)] = d_position[(axis, k)];
                    }
                    out[(row, 3)] = d_chart[(axis, 0)];
                    out[(row, 4)] = d_chart[(axis, 1)];
                    row += 1;
                }
            }
        }
        out
    }

    /// Checks the length and finiteness of the counts and keeps the used channels, weighted.
    fn compact(&self, signal_counts: &[f64]) -> Result<Vec<f64>, LocateError> {
        if signal_counts.len() != self.channel_count {
            return Err(LocateError::WrongLength {
                expected: self.channel_count,
                got: signal_counts.len(),
            });
        }
        self.used_channels
            .iter()
            .map(|&c| {
                let value = signal_counts[c];
                if value.is_finite() {
                    Ok(value * self.weights[c])
                } else {
                    Err(LocateError::NonFinite { channel: c, value })
                }
            })
            .collect()
    }
}

/// Tangent-plane chart around a centre direction.
#[derive(Debug, Clone, Copy)]
struct DirectionChart {
    centre: Vector3<f64>,
    e1: Vector3<f64>,
    e2: Vector3<f64>,
}

impl DirectionChart {
    fn new(centre: &Vector3<f64>) -> DirectionChart {
        let c = centre.normalize();
        let (e1, e2) = crate::physics::tangent_basis(&c);
        DirectionChart { centre: c, e1, e2 }
    }

    /// Direction at chart coordinates (a, b) and ∂h/∂(a, b).
    fn direction(&self, a: f64, b: f64) -> (Vector3<f64>, Matrix3x2<f64>) {
        let v = self.centre + a * self.e1 + b * self.e2;
        let n = v.norm();
        let h = v / n;
        let t1 = (self.e1 - h * h.dot(&self.e1)) / n;
        let t2 = (self.e2 - h * h.dot(&self.e2)) / n;
        (h, Matrix3x2::from_columns(&[t1, t2]))
    }
}

struct PoseProblem<'a> {
    set: &'a SensorSet,
    measured: &'a [f64],
    chart: DirectionChart,
    params: Vector5<f64>,
    jacobian_evaluations: Cell<usize>,
}

impl PoseProblem<'_> {
    fn pose(&self) -> (MagnetPose, Matrix3x2<f64>) {
        let (h, tangent) = self.chart.direction(self.params[3], self.params[4]);
        let position = Vector3::new(self.params[0], self.params[1], self.params[2]);
        (
            MagnetPose {
                position_m: position,
                direction: h,
            },
            tangent,
        )
    }
}

impl LeastSquaresProblem<f64, Dyn, U5> for PoseProblem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, U5>;
    type ParameterStorage = Owned<f64, U5>;

    fn set_params(&mut self, x: &Vector5<f64>) {
        self.params = *x;
    }

    fn params(&self) -> Vector5<f64> {
        self.params
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        let (pose, _) = self.pose();
        Some(self.set.residuals(&pose, self.measured))
    }

    fn jacobian(&self) -> Option<OMatrix<f64, Dyn, U5>> {
        self.jacobian_evaluations
            .set(self.jacobian_evaluations.get() + 1);
        let (pose, tangent) = self.pose();
        Some(self.set.jacobian(&pose, &tangent))
    }
}

/// Outcome of LM from one start.
#[derive(Debug, Clone, Copy)]
struct Refined {
    pose: MagnetPose,
    /// The uniform background fitted with the pose (T); zero when it is not estimated.
    background_t: Vector3<f64>,
    /// With the background estimated: RMS of the signal less the background, what the
    /// magnet explains (the convergence test's yardstick); `None`: the whole signal.
    magnet_signal_rms: Option<f64>,
    /// Sum of squared residuals.
    cost: f64,
    iterations: usize,
    success: bool,
}

fn is_finite_pose(pose: &MagnetPose) -> bool {
    pose.position_m
        .iter()
        .chain(pose.direction.iter())
        .all(|v| v.is_finite())
}

fn refine(set: &SensorSet, measured: &[f64], start: &MagnetPose) -> Refined {
    let solver = LevenbergMarquardt::new()
        .with_ftol(1e-12)
        .with_xtol(1e-12)
        .with_gtol(1e-12)
        .with_patience(40);
    let mut pose = *start;
    let mut iterations = 0;
    let mut success = false;
    for _ in 0..MAX_CHART_RUNS {
        let problem = PoseProblem {
            set,
            measured,
            chart: DirectionChart::new(&pose.direction),
            params: Vector5::new(
                pose.position_m.x,
                pose.position_m.y,
                pose.position_m.z,
                0.0,
                0.0,
            ),
            jacobian_evaluations: Cell::new(0),
        };
        let (problem, report) = solver.minimize(problem);
        iterations += problem.jacobian_evaluations.get();
        let (next, _) = problem.pose();
        if !is_finite_pose(&next) {
            success = false;
            break;
        }
        pose = next;
        success = report.termination.was_successful();
        let chart_step = problem.params[3].hypot(problem.params[4]);
        if !success || chart_step < RECENTRE_RAD {
            break;
        }
    }
    let cost = set.residuals(&pose, measured).norm_squared();
    Refined {
        pose,
        background_t: Vector3::zeros(),
        magnet_signal_rms: None,
        cost: if cost.is_finite() {
            cost
        } else {
            f64::INFINITY
        },
        iterations,
        success,
    }
}

/// Uncertainties at `pose` for per-channel noise `noise_counts`.
struct Uncertainty {
    sigma_position_m: Vector3<f64>,
    sigma_direction_rad: f64,
    sigma_direction_components: Vector3<f64>,
    covariance: Option<Matrix5<f64>>,
    basis: [Vector3<f64>; 2],
}

fn uncertainty(set: &SensorSet, pose: &MagnetPose, noise_counts: f64) -> Uncertainty {
    let chart = DirectionChart::new(&pose.direction);
    let (h, tangent) = chart.direction(0.0, 0.0);
    let centred = MagnetPose {
        position_m: pose.position_m,
        direction: h,
    };
    let j = set.jacobian(&centred, &tangent);
    let information = j.tr_mul(&j);
    let covariance = information
        .cholesky()
        .map(|c| c.inverse() * (noise_counts * noise_counts))
        .filter(|c| c.iter().all(|v| v.is_finite()));
    uncertainty_from(covariance, [chart.e1, chart.e2])
}

/// The uncertainties from the pose's 5 × 5 covariance (`None`: singular).
fn uncertainty_from(covariance: Option<Matrix5<f64>>, basis: [Vector3<f64>; 2]) -> Uncertainty {
    match covariance {
        Some(c) => {
            let t = Matrix3x2::from_columns(&basis);
            let c_dir = c.fixed_view::<2, 2>(3, 3).into_owned();
            let c_h = t * c_dir * t.transpose();
            Uncertainty {
                sigma_position_m: Vector3::new(c[(0, 0)], c[(1, 1)], c[(2, 2)]).map(f64::sqrt),
                sigma_direction_rad: (c[(3, 3)] + c[(4, 4)]).sqrt(),
                sigma_direction_components: Vector3::new(c_h[(0, 0)], c_h[(1, 1)], c_h[(2, 2)])
                    .map(|v| v.max(0.0).sqrt()),
                covariance: Some(c),
                basis,
            }
        }
        None => Uncertainty {
            sigma_position_m: Vector3::repeat(f64::INFINITY),
            sigma_direction_rad: f64::INFINITY,
            sigma_direction_components: Vector3::repeat(f64::INFINITY),
            covariance: None,
            basis,
        },
    }
}

/// A cold-start grid node: where it is and the inverse of its moment normal matrix AᵀA.
#[derive(Debug, Clone, Copy)]
struct GridNode {
    position_m: Vector3<f64>,
    normal_inverse: Matrix3<f64>,
}

/// Upper triangle (xx, xy, xz, yy, yz, zz) of a symmetric 3 × 3 matrix.
type Symmetric3 = [f64; 6];

fn symmetric_entries(m: &Matrix3<f64>) -> Symmetric3 {
    [
        m[(0, 0)],
        m[(0, 1)],
        m[(0, 2)],
        m[(1, 1)],
        m[(1, 2)],
        m[(2, 2)],
    ]
}

/// A model prepared for repeated localization (the cold-start grid is built once).
#[derive(Debug, Clone)]
pub struct Locator {
    set: SensorSet,
    volume: WorkingVolume,
    grid: Vec<GridNode>,
    /// Indices of the sensors with a used channel (the only ones the grid search visits).
    grid_sensors: Vec<usize>,
    /// Kᵢ = ∂B/∂h at node n for the k-th grid sensor, at `n · grid_sensors.len() + k`.
    grid_moment_maps: Vec<Symmetric3>,
    options: LocateOptions,
    /// The grid's linear solves with a uniform background, when it is estimated.
    background_grid: Option<BackgroundGrid>,
}

impl Locator {
    pub fn new(model: &ArrayModel, options: &LocateOptions) -> Result<Locator, LocateError> {
        Locator::with_channel_noise(model, options, None)
    }

    /// A locator that weights each channel by its noise (3 per sensor, counts; see the module
    /// docs), e.g. the bundle's [`crate::bundle::CalibrationBundle::channel_noise_counts`];
    /// `None` weighs every channel alike.
    pub fn with_channel_noise(
        model: &ArrayModel,
        options: &LocateOptions,
        channel_noise_counts: Option<&[f64]>,
    ) -> Result<Locator, LocateError> {
        validate_options(options)?;
        let set = SensorSet::weighted(model, channel_noise_counts)?;
        let volume = options
            .working_volume
            .unwrap_or_else(|| WorkingVolume::from_model(model));
        if !lattice_fits(volume.grid_lattice_size(options.grid_spacing_m)) {
            return Err(LocateError::InvalidOptions(format!(
                "the working volume ({}) at grid_spacing_m {} needs more than {MAX_LATTICE_NODES} lattice nodes",
                volume.describe(),
                options.grid_spacing_m
            )));
        }
        let sensor_positions: Vec<Vector3<f64>> =
            set.sensors.iter().map(|s| s.position_m).collect();
        let nodes = volume.grid(
            options.grid_spacing_m,
            options.sensor_clearance_m,
            &sensor_positions,
        );
        let grid_sensors: Vec<usize> = (0..set.sensors.len())
            .filter(|&i| set.sensors[i].used.iter().any(|&u| u))
            .collect();
        let mut grid = Vec::with_capacity(nodes.len());
        let mut grid_moment_maps = Vec::with_capacity(nodes.len() * grid_sensors.len());
        let mut maps = Vec::with_capacity(grid_sensors.len());
        for p in nodes {
            // AᵀA = Σ Kᵢ Gᵢᵀ Eᵢ Gᵢ Kᵢ with Kᵢ = ∂B/∂h (symmetric) at sensor i.
            maps.clear();
            let mut normal = Matrix3::zeros();
            for &i in &grid_sensors {
                let s = &set.sensors[i];
                let k = moment_map(set.strength_tm3, &(s.position_m - p));
                normal += k * s.gram * k;
                maps.push(symmetric_entries(&k));
            }
            let inverse = normal
                .try_inverse()
                .filter(|m| m.iter().all(|v| v.is_finite()));
            if let Some(normal_inverse) = inverse
                && maps.iter().flatten().all(|v| v.is_finite())
            {
                grid.push(GridNode {
                    position_m: p,
                    normal_inverse,
                });
                grid_moment_maps.extend_from_slice(&maps);
            }
        }
        if grid.is_empty() {
            return Err(LocateError::EmptyVolume {
                volume: volume.describe(),
                clearance_m: options.sensor_clearance_m,
                rig: None,
            });
        }
        let background_grid = options
            .estimate_background
            .then(|| BackgroundGrid::new(&set, &grid_sensors, &grid_moment_maps));
        Ok(Locator {
            set,
            volume,
            grid,
            grid_sensors,
            grid_moment_maps,
            options: *options,
            background_grid,
        })
    }

    pub fn options(&self) -> &LocateOptions {
        &self.options
    }

    pub fn working_volume(&self) -> &WorkingVolume {
        &self.volume
    }

    /// Number of cold-start grid nodes.
    pub fn grid_len(&self) -> usize {
        self.grid.len()
    }

    /// Channels in the model (the length `signal_counts` must have).
    pub fn channel_count(&self) -> usize {
        self.set.channel_count
    }

    /// Locates the magnet from baseline-subtracted counts (3 per sensor, excluded channels
    /// ignored), warm from `guess` or cold from the grid when `guess` is `None`.
    pub fn locate(
        &self,
        signal_counts: &[f64],
        guess: Option<&MagnetPose>,
    ) -> Result<Fix, LocateError> {
        self.locate_with_background(signal_counts, guess, None)
    }

    /// Like [`Locator::locate`]; with [`LocateOptions::estimate_background`] a warm start also
    /// starts the background at `background_t` (the last fix's; `None`: zero). Without that
    /// option `background_t` is ignored.
    pub fn locate_with_background(
        &self,
        signal_counts: &[f64],
        guess: Option<&MagnetPose>,
        background_t: Option<&Vector3<f64>>,
    ) -> Result<Fix, LocateError> {
        let measured = self.set.compact(signal_counts)?;
        let signal_rms =
            (measured.iter().map(|v| v * v).sum::<f64>() / measured.len() as f64).sqrt();
        let (refined, start) = match guess {
            Some(g) => {
                let norm = g.direction.norm();
                if !is_finite_pose(g) || !norm.is_finite() || norm < 1e-9 {
                    return Err(LocateError::InvalidGuess(format!(
                        "pose {:?} / direction {:?} must be finite with a non-zero direction",
                        g.position_m.as_slice(),
                        g.direction.as_slice()
                    )));
                }
                let start = MagnetPose {
                    position_m: g.position_m,
                    direction: g.direction / norm,
                };
                let warm = self.refine_from(&measured, &start, background_t);
                if self.accepts(&warm, signal_rms, measured.len()) || !self.options.fallback_to_cold
                {
                    (warm, StartKind::Warm)
                } else {
                    let cold = self.cold(&measured);
                    if cold.cost < warm.cost {
                        (cold, StartKind::ColdAfterWarm)
                    } else {
                        (warm, StartKind::Warm)
                    }
                }
            }
            None => (self.cold(&measured), StartKind::Cold),
        };
        Ok(self.make_fix(&refined, start, signal_rms, measured.len()))
    }

    fn accepts(&self, r: &Refined, signal_rms: f64, m: usize) -> bool {
        let signal_rms = r.magnet_signal_rms.unwrap_or(signal_rms);
        let residual_rms = (r.cost / m as f64).sqrt();
        r.success
            && r.cost.is_finite()
            && signal_rms > 0.0
            && residual_rms <= self.options.max_relative_residual * signal_rms
    }

    /// LM from `start` (and, when the background is estimated, from `background_t`).
    fn refine_from(
        &self,
        measured: &[f64],
        start: &MagnetPose,
        background_t: Option<&Vector3<f64>>,
    ) -> Refined {
        if self.options.estimate_background {
            refine_background(
                &self.set,
                measured,
                start,
                &background_t.copied().unwrap_or_else(Vector3::zeros),
            )
        } else {
            refine(&self.set, measured, start)
        }
    }

    /// The cold start's seeds, best first: the distinct grid nodes whose linear moment solve
    /// explains `signal_counts` best, each pointing along its moment (what LM starts from on
    /// a cold start, up to [`LocateOptions::cold_candidates`] of them; without a background).
    pub fn cold_seeds(&self, signal_counts: &[f64]) -> Result<Vec<MagnetPose>, LocateError> {
        let measured = self.set.compact(signal_counts)?;
        Ok(self
            .grid_seeds(&measured)
            .into_iter()
            .map(|(seed, ())| seed)
            .collect())
    }

    /// Grid search with the moment solved linearly, then LM from the best distinct nodes.
    fn cold(&self, measured: &[f64]) -> Refined {
        if let Some(grid) = &self.background_grid {
            return self.cold_background(measured, grid);
        }
        let seeds = self.grid_seeds(measured);
        let signal2: f64 = measured.iter().map(|v| v * v).sum();
        let signal_rms = (signal2 / measured.len() as f64).sqrt();
        self.best_refined(&seeds, measured.len(), signal_rms, |(seed, ())| {
            refine(&self.set, measured, seed)
        })
    }

    /// The grid's distinct best nodes as seeds (see [`Locator::cold_seeds`]).
    fn grid_seeds(&self, measured: &[f64]) -> Vec<(MagnetPose, ())> {
        // uᵢ = Gᵢᵀ Eᵢ sᵢ, so Aᵀs = Σ Kᵢ uᵢ at every node without forming A.
        let mut back_projected = vec![Vector3::zeros(); self.set.sensors.len()];
        let mut row = 0;
        for (s, u) in self.set.sensors.iter().zip(back_projected.iter_mut()) {
            let mut masked = Vector3::zeros();
            for axis in 0..3 {
                if s.used[axis] {
                    masked[axis] = measured[row];
                    row += 1;
                }
            }
            // `gain` and `measured` are both weighted: uᵢ = (WG)ᵀ E (W s).
            *u = s.gain.transpose() * masked;
        }
        let u: Vec<Vector3<f64>> = self
            .grid_sensors
            .iter()
            .map(|&i| back_projected[i])
            .collect();
        let signal2: f64 = measured.iter().map(|v| v * v).sum();
        let mut scored: Vec<(f64, usize, Vector3<f64>)> = self
            .grid
            .iter()
            .zip(self.grid_moment_maps.chunks_exact(u.len()))
            .enumerate()
            .map(|(index, (node, maps))| {
                let (mut bx, mut by, mut bz) = (0.0, 0.0, 0.0);
                for (k, u) in maps.iter().zip(&u) {
                    bx += k[0] * u.x + k[1] * u.y + k[2] * u.z;
                    by += k[1] * u.x + k[3] * u.y + k[4] * u.z;
                    bz += k[2] * u.x + k[4] * u.y + k[5] * u.z;
                }
                let atb = Vector3::new(bx, by, bz);
                let moment = node.normal_inverse * atb;
                let score = signal2 - atb.dot(&moment);
                (
                    if score.is_finite() {
                        score
                    } else {
                        f64::INFINITY
                    },
                    index,
                    moment,
                )
            })
            .collect();
        scored.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));

        // Distinct seeds: skip nodes next to an already chosen one (same basin).
        self.distinct_seeds(
            scored
                .iter()
                .map(|(_, index, moment)| (*index, *moment, ())),
        )
    }

    /// Up to `cold_candidates` seeds from grid nodes scored best first, `(node index, moment,
    /// extra)`, skipping nodes within two grid spacings of one already chosen (the same
    /// basin); each seed points along its node's moment.
    fn distinct_seeds<T>(
        &self,
        scored: impl Iterator<Item = (usize, Vector3<f64>, T)>,
    ) -> Vec<(MagnetPose, T)> {
        let min_separation2 = (2.0 * self.options.grid_spacing_m).powi(2);
        let mut seeds: Vec<(MagnetPose, T)> = Vec::with_capacity(self.options.cold_candidates);
        for (index, moment, extra) in scored {
            if seeds.len() >= self.options.cold_candidates {
                break;
            }
            let p = self.grid[index].position_m;
            if seeds
                .iter()
                .any(|(s, _)| (s.position_m - p).norm_squared() < min_separation2)
            {
                continue;
            }
            let norm = moment.norm();
            // A node with no moment has no preferred direction: any unit vector starts LM.
            let direction = if norm.is_finite() && norm > 0.0 {
                moment / norm
            } else {
                Vector3::y()
            };
            seeds.push((
                MagnetPose {
                    position_m: p,
                    direction,
                },
                extra,
            ));
        }
        seeds
    }

    /// The best of `refine` over `seeds` (a success beats a failure, then the lower cost),
    /// stopping early once a fit explains the signal to `early_accept_relative_residual`:
    /// no other basin can do much better. A failed, infinite-cost result when there is none.
    fn best_refined<S>(
        &self,
        seeds: &[S],
        readings: usize,
        signal_rms: f64,
        mut refine: impl FnMut(&S) -> Refined,
    ) -> Refined {
        let m = readings as f64;
        let mut best: Option<Refined> = None;
        for seed in seeds {
            if let Some(b) = &best
                && b.success
                && (b.cost / m).sqrt() <= self.options.early_accept_relative_residual * signal_rms
            {
                break;
            }
            let r = refine(seed);
            let better = match &best {
                None => true,
                Some(b) => (r.success && !b.success) || (r.success == b.success && r.cost < b.cost),
            };
            if better {
                best = Some(r);
            }
        }
        best.unwrap_or(Refined {
            pose: MagnetPose {
                position_m: Vector3::repeat(f64::NAN),
                direction: Vector3::y(),
            },
            background_t: Vector3::zeros(),
            magnet_signal_rms: None,
            cost: f64::INFINITY,
            iterations: 0,
            success: false,
        })
    }

    fn make_fix(&self, r: &Refined, start: StartKind, signal_rms: f64, m: usize) -> Fix {
        let residual_rms = (r.cost / m as f64).sqrt();
        let noise = match (self.options.noise_counts, self.set.reference_noise_counts) {
            (Some(n), _) | (None, Some(n)) => n,
            (None, None) => {
                let unknowns = if self.options.estimate_background {
                    8
                } else {
                    5
                };
                (r.cost / (m.saturating_sub(unknowns).max(1)) as f64).sqrt()
            }
        };
        let u = if self.options.estimate_background {
            uncertainty_background(&self.set, &r.pose, noise)
        } else {
            uncertainty(&self.set, &r.pose, noise)
        };
        Fix {
            pose: r.pose,
            residual_rms_counts: residual_rms,
            signal_rms_counts: r.magnet_signal_rms.unwrap_or(signal_rms),
            converged: self.accepts(r, signal_rms, m),
            iterations: r.iterations,
            start,
            channels_used: m,
            noise_counts: noise,
            sigma_position_m: u.sigma_position_m,
            sigma_direction_rad: u.sigma_direction_rad,
            sigma_direction_components: u.sigma_direction_components,
            covariance: u.covariance,
            direction_tangent_basis: u.basis,
            background_t: self.options.estimate_background.then_some(r.background_t),
        }
    }
}

/// Raw counts minus offsets (baseline-subtracted counts, what [`Locator::locate`] takes).
pub fn signal_counts(raw_counts: &[f64], offsets: &[f64]) -> Result<Vec<f64>, LocateError> {
    if raw_counts.len() != offsets.len() {
        return Err(LocateError::WrongLength {
            expected: offsets.len(),
            got: raw_counts.len(),
        });
    }
    Ok(raw_counts.iter().zip(offsets).map(|(r, o)| r - o).collect())
}

/// A fix from raw counts, and the channels left out of it because they were clipped.
#[derive(Debug, Clone, PartialEq)]
pub struct RawFix {
    pub fix: Fix,
    /// Used channels of the model whose reading lay at an ADC rail, ascending.
    pub clipped_channels: Vec<usize>,
}

/// Localization from raw counts that leaves out readings clipped at the ADC rails. A clipped
/// reading only says that the field is beyond the range; fitted as a measurement it pulls the
/// fix by millimetres (a magnet near one sensor saturates it). A frame with clipped channels is
/// located with a [`Locator`] for the model without them, built on first use and kept while the
/// same channels stay clipped (a magnet resting near a sensor clips it frame after frame).
#[derive(Debug, Clone)]
pub struct RawLocator {
    model: ArrayModel,
    readout: Option<Readout>,
    channel_noise_counts: Option<Vec<f64>>,
    full: Locator,
    reduced: Option<(Vec<usize>, Locator)>,
}

impl RawLocator {
    /// `readout` gives the rails; `None` (an unknown readout) uses every reading as it is.
    pub fn new(
        model: &ArrayModel,
        options: &LocateOptions,
        readout: Option<Readout>,
    ) -> Result<RawLocator, LocateError> {
        RawLocator::with_channel_noise(model, options, readout, None)
    }

    /// Like [`RawLocator::new`], weighting each channel by its noise
    /// ([`Locator::with_channel_noise`]).
    pub fn with_channel_noise(
        model: &ArrayModel,
        options: &LocateOptions,
        readout: Option<Readout>,
        channel_noise_counts: Option<Vec<f64>>,
    ) -> Result<RawLocator, LocateError> {
        Ok(RawLocator {
            model: model.clone(),
            readout,
            full: Locator::with_channel_noise(model, options, channel_noise_counts.as_deref())?,
            channel_noise_counts,
            reduced: None,
        })
    }

    /// The readout whose rails mark clipped readings (`None`: unknown, nothing is clipped).
    pub fn readout(&self) -> Option<&Readout> {
        self.readout.as_ref()
    }

    /// The locator for frames without clipped readings.
    pub fn locator(&self) -> &Locator {
        &self.full
    }

    /// Locates the magnet from raw counts minus `offsets_counts` (both 3 per sensor), warm from
    /// `guess` or cold; fails like [`Locator::locate`], or when too few sensors are left once
    /// the clipped readings are out.
    pub fn locate(
        &mut self,
        raw_counts: &[f64],
        offsets_counts: &[f64],
        guess: Option<&MagnetPose>,
    ) -> Result<RawFix, LocateError> {
        self.locate_with_background(raw_counts, offsets_counts, guess, None)
    }

    /// Like [`RawLocator::locate`], a warm start's background starting at `background_t`
    /// ([`Locator::locate_with_background`]).
    pub fn locate_with_background(
        &mut self,
        raw_counts: &[f64],
        offsets_counts: &[f64],
        guess: Option<&MagnetPose>,
        background_t: Option<&Vector3<f64>>,
    ) -> Result<RawFix, LocateError> {
        let expected = self.full.channel_count();
        if offsets_counts.len() != expected {
            return Err(LocateError::WrongLength {
                expected,
                got: offsets_counts.len(),
            });
        }
        let signal = signal_counts(raw_counts, offsets_counts)?;
        let clipped: Vec<usize> = match &self.readout {
            Some(readout) => (0..expected)
                .filter(|&c| self.model.is_channel_used(c) && readout.is_at_rail(raw_counts[c]))
                .collect(),
            None => Vec::new(),
        };
        if clipped.is_empty() {
            let fix = self
                .full
                .locate_with_background(&signal, guess, background_t)?;
            return Ok(RawFix {
                fix,
                clipped_channels: clipped,
            });
        }
        let locator = match &mut self.reduced {
            Some((channels, locator)) if *channels == clipped => locator,
            slot => {
                let mut model = self.model.clone();
                model.excluded_channels.extend(&clipped);
                let locator = Locator::with_channel_noise(
                    &model,
                    self.full.options(),
                    self.channel_noise_counts.as_deref(),
                )?;
                &mut slot.insert((clipped.clone(), locator)).1
            }
        };
        Ok(RawFix {
            fix: locator.locate_with_background(&signal, guess, background_t)?,
            clipped_channels: clipped,
        })
    }
}

/// σ_ref / σ_c per channel and σ_ref (RMS over the used channels), σ_c floored at
/// [`MIN_CHANNEL_NOISE_COUNTS`]; the noise of a used channel must be a finite number ≥ 0.
fn channel_weights(
    model: &ArrayModel,
    noise: &[f64],
) -> Result<(Vec<f64>, Option<f64>), LocateError> {
    let n = model.channel_count();
    if noise.len() != n {
        return Err(LocateError::InvalidOptions(format!(
            "noise per channel: {} values for {n} channels",
            noise.len()
        )));
    }
    let mut sum2 = 0.0;
    let mut used = 0usize;
    let floored: Vec<f64> = noise
        .iter()
        .enumerate()
        .map(|(c, &v)| {
            if !model.is_channel_used(c) {
                return Ok(1.0);
            }
            if !(v.is_finite() && v >= 0.0) {
                return Err(LocateError::InvalidOptions(format!(
                    "noise of channel {} is {v}; it must be a finite number ≥ 0",
                    channel_name(c)
                )));
            }
            let v = v.max(MIN_CHANNEL_NOISE_COUNTS);
            sum2 += v * v;
            used += 1;
            Ok(v)
        })
        .collect::<Result<_, _>>()?;
    if used == 0 {
        return Ok((vec![1.0; n], None));
    }
    let reference = (sum2 / used as f64).sqrt();
    let weights = floored
        .iter()
        .enumerate()
        .map(|(c, v)| {
            if model.is_channel_used(c) {
                reference / v
            } else {
                1.0
            }
        })
        .collect();
    Ok((weights, Some(reference)))
}

/// Kᵢ = ∂B/∂h for offset r = sensor − magnet: B_T (3 r rᵀ / R⁵ − I / R³).
fn moment_map(strength_tm3: f64, r: &Vector3<f64>) -> Matrix3<f64> {
    let r2 = r.norm_squared();
    let inv_r3 = 1.0 / (r2 * r2.sqrt());
    strength_tm3 * (3.0 * inv_r3 / r2 * (r * r.transpose()) - inv_r3 * Matrix3::identity())
}

fn validate_options(o: &LocateOptions) -> Result<(), LocateError> {
    let bad = |m: String| Err(LocateError::InvalidOptions(m));
    if let Some(n) = o.noise_counts
        && !(n.is_finite() && n > 0.0)
    {
        return bad(format!("noise_counts {n} must be a positive number"));
    }
    if !(o.grid_spacing_m.is_finite() && o.grid_spacing_m >= MIN_GRID_SPACING_M) {
        return bad(format!(
            "grid_spacing_m {} must be at least {MIN_GRID_SPACING_M} m",
            o.grid_spacing_m
        ));
    }
    if !(o.sensor_clearance_m.is_finite() && o.sensor_clearance_m >= 0.0) {
        return bad(format!(
            "sensor_clearance_m {} must be ≥ 0",
            o.sensor_clearance_m
        ));
    }
    if o.cold_candidates == 0 {
        return bad("cold_candidates must be at least 1".into());
    }
    if !(o.early_accept_relative_residual.is_finite() && o.early_accept_relative_residual >= 0.0) {
        return bad(format!(
            "early_accept_relative_residual {} must be ≥ 0",
            o.early_accept_relative_residual
        ));
    }
    if !(o.max_relative_residual.is_finite() && o.max_relative_residual > 0.0) {
        return bad(format!(
            "max_relative_residual {} must be a positive number",
            o.max_relative_residual
        ));
    }
    if let Some(v) = &o.working_volume
        && let Err(why) = v.check()
    {
        return bad(format!("working volume ({}): {why}", v.describe()));
    }
    Ok(())
}

/// One-shot localization: builds a [`Locator`] (the cold-start grid) and locates once. For a
/// stream of frames build the `Locator` once instead.
pub fn locate(
    model: &ArrayModel,
    signal_counts: &[f64],
    guess: Option<&MagnetPose>,
    options: &LocateOptions,
) -> Result<Fix, LocateError> {
    Locator::new(model, options)?.locate(signal_counts, guess)
}

/// The sensors of a Cramér–Rao bound, once its noise and pose are checked.
fn bound_problem(
    model: &ArrayModel,
    pose: &MagnetPose,
    noise_counts: f64,
) -> Result<SensorSet, LocateError> {
    if !(noise_counts.is_finite() && noise_counts > 0.0) {
        return Err(LocateError::InvalidOptions(format!(
            "noise_counts {noise_counts} must be a positive number"
        )));
    }
    let norm = pose.direction.norm();
    if !(is_finite_pose(pose) && norm.is_finite() && norm > 1e-9) {
        return Err(LocateError::InvalidGuess(format!(
            "pose {:?} / direction {:?} must be finite with a non-zero direction",
            pose.position_m.as_slice(),
            pose.direction.as_slice()
        )));
    }
    let set = SensorSet::new(model)?;
    Ok(set)
}

/// Cramér–Rao bound at a known pose: 1-σ position (m) and angular direction error (rad,
/// √trace of the tangent covariance) for per-channel noise `noise_counts`. Infinite when the
/// pose is unobservable.
pub fn cramer_rao(
    model: &ArrayModel,
    pose: &MagnetPose,
    noise_counts: f64,
) -> Result<(Vector3<f64>, f64), LocateError> {
    let set = bound_problem(model, pose, noise_counts)?;
    let u = uncertainty(&set, pose, noise_counts);
    Ok((u.sigma_position_m, u.sigma_direction_rad))
}

/// Background unknowns are fitted in µT: their Jacobian columns are then of the size of the
/// position's (counts per mm), which keeps LM's scaling sane.
const TESLA_PER_BACKGROUND_UNIT: f64 = 1e-6;

/// The cold start's linear solve with a uniform background b besides the moment m: with
/// A = ∂counts/∂m at a node and C = ∂counts/∂b (the weighted gains, the same at every node),
/// minimise |A m + C b − s|² by eliminating b (U = (CᵀC)⁻¹):
/// m = Q (Aᵀs − X Cᵀs), b = U Cᵀs − Xᵀ m, with X = AᵀC U and Q = (AᵀA − X CᵀA)⁻¹.
#[derive(Debug, Clone)]
struct BackgroundGrid {
    uniform_inverse: Matrix3<f64>,
    /// Per grid node: (X, Q); `None` where the projected normal matrix is singular.
    nodes: Vec<Option<(Matrix3<f64>, Matrix3<f64>)>>,
}

impl BackgroundGrid {
    fn new(set: &SensorSet, grid_sensors: &[usize], maps: &[Symmetric3]) -> BackgroundGrid {
        let uniform: Matrix3<f64> = grid_sensors.iter().map(|&i| set.sensors[i].gram).sum();
        let uniform_inverse = uniform
            .try_inverse()
            .filter(|m| m.iter().all(|v| v.is_finite()))
            .unwrap_or_else(Matrix3::zeros);
        let k = grid_sensors.len().max(1);
        let nodes = maps
            .chunks_exact(k)
            .map(|node| {
                let (mut normal, mut cross) = (Matrix3::zeros(), Matrix3::zeros());
                for (e, &i) in node.iter().zip(grid_sensors) {
                    let k = from_symmetric(e);
                    let gram = set.sensors[i].gram;
                    normal += k * gram * k;
                    cross += k * gram;
                }
                let x = cross * uniform_inverse;
                (normal - x * cross.transpose())
                    .try_inverse()
                    .filter(|q| q.iter().chain(x.iter()).all(|v| v.is_finite()))
                    .map(|q| (x, q))
            })
            .collect();
        BackgroundGrid {
            uniform_inverse,
            nodes,
        }
    }
}

fn from_symmetric(e: &Symmetric3) -> Matrix3<f64> {
    Matrix3::new(e[0], e[1], e[2], e[1], e[3], e[4], e[2], e[4], e[5])
}

impl Locator {
    /// [`Locator::cold`] with the background: the grid scores each node by the misfit left
    /// after the best moment and uniform field, and LM starts from the best distinct nodes
    /// with both.
    fn cold_background(&self, measured: &[f64], bg: &BackgroundGrid) -> Refined {
        let mut back_projected = vec![Vector3::zeros(); self.set.sensors.len()];
        let mut row = 0;
        for (s, u) in self.set.sensors.iter().zip(back_projected.iter_mut()) {
            let mut masked = Vector3::zeros();
            for axis in 0..3 {
                if s.used[axis] {
                    masked[axis] = measured[row];
                    row += 1;
                }
            }
            *u = s.gain.transpose() * masked;
        }
        let u: Vec<Vector3<f64>> = self
            .grid_sensors
            .iter()
            .map(|&i| back_projected[i])
            .collect();
        // Cᵀs: every sensor's back-projection, summed (the uniform field's right-hand side).
        let cts: Vector3<f64> = u.iter().sum();
        let signal2: f64 = measured.iter().map(|v| v * v).sum();
        let mut scored: Vec<(f64, usize, Vector3<f64>, Vector3<f64>)> = self
            .grid_moment_maps
            .chunks_exact(u.len().max(1))
            .zip(&bg.nodes)
            .enumerate()
            .filter_map(|(index, (maps, node))| {
                let (x, q) = node.as_ref()?;
                let atb: Vector3<f64> = maps
                    .iter()
                    .zip(&u)
                    .map(|(k, u)| from_symmetric(k) * u)
                    .sum();
                let moment = q * (atb - x * cts);
                let background = bg.uniform_inverse * cts - x.transpose() * moment;
                let score = signal2 - atb.dot(&moment) - cts.dot(&background);
                score
                    .is_finite()
                    .then_some((score, index, moment, background))
            })
            .collect();
        scored.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        let seeds = self.distinct_seeds(
            scored
                .iter()
                .map(|(_, index, moment, background)| (*index, *moment, *background)),
        );
        let signal_rms = (signal2 / measured.len() as f64).sqrt();
        self.best_refined(&seeds, measured.len(), signal_rms, |(seed, background)| {
            refine_background(&self.set, measured, seed, background)
        })
    }
}

impl SensorSet {
    /// [`SensorSet::residuals`] with a uniform background `background_t` added to the field.
    fn residuals_background(
        &self,
        pose: &MagnetPose,
        background_t: &Vector3<f64>,
        measured: &[f64],
    ) -> DVector<f64> {
        let mut out = DVector::zeros(measured.len());
        let mut row = 0;
        for s in &self.sensors {
            if !s.used.iter().any(|&u| u) {
                continue;
            }
            let counts = s.gain
                * (self.magnet.field_t(self.strength_tm3, pose, &s.position_m) + background_t);
            for axis in 0..3 {
                if s.used[axis] {
                    out[row] = counts[axis] - measured[row];
                    row += 1;
                }
            }
        }
        out
    }

    /// The weighted counts of the background alone minus `measured`: the signal the magnet
    /// must explain, negated.
    fn background_minus(&self, background_t: &Vector3<f64>, measured: &[f64]) -> DVector<f64> {
        let mut out = DVector::zeros(measured.len());
        let mut row = 0;
        for s in &self.sensors {
            let counts = s.gain * background_t;
            for axis in 0..3 {
                if s.used[axis] {
                    out[row] = counts[axis] - measured[row];
                    row += 1;
                }
            }
        }
        out
    }

    /// [`SensorSet::jacobian`] with 3 more columns: ∂(counts)/∂b, b in µT.
    fn jacobian_background(
        &self,
        pose: &MagnetPose,
        tangent: &Matrix3x2<f64>,
    ) -> OMatrix<f64, Dyn, U8> {
        let j5 = self.jacobian(pose, tangent);
        let mut out = OMatrix::<f64, Dyn, U8>::zeros(j5.nrows());
        out.fixed_columns_mut::<5>(0).copy_from(&j5);
        let mut row = 0;
        for s in &self.sensors {
            for axis in 0..3 {
                if s.used[axis] {
                    for k in 0..3 {
                        out[(row, 5 + k)] = s.gain[(axis, k)] * TESLA_PER_BACKGROUND_UNIT;
                    }
                    row += 1;
                }
            }
        }
        out
    }
}

/// LM over pose and uniform background: (x, y, z, a, b, bx, by, bz), b in µT.
struct BackgroundProblem<'a> {
    set: &'a SensorSet,
    measured: &'a [f64],
    chart: DirectionChart,
    params: SVector<f64, 8>,
    jacobian_evaluations: Cell<usize>,
}

impl BackgroundProblem<'_> {
    fn pose(&self) -> (MagnetPose, Matrix3x2<f64>, Vector3<f64>) {
        let (h, tangent) = self.chart.direction(self.params[3], self.params[4]);
        let p = &self.params;
        (
            MagnetPose {
                position_m: Vector3::new(p[0], p[1], p[2]),
                direction: h,
            },
            tangent,
            Vector3::new(p[5], p[6], p[7]) * TESLA_PER_BACKGROUND_UNIT,
        )
    }
}

impl LeastSquaresProblem<f64, Dyn, U8> for BackgroundProblem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, U8>;
    type ParameterStorage = Owned<f64, U8>;

    fn set_params(&mut self, x: &SVector<f64, 8>) {
        self.params = *x;
    }

    fn params(&self) -> SVector<f64, 8> {
        self.params
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        let (pose, _, background) = self.pose();
        Some(
            self.set
                .residuals_background(&pose, &background, self.measured),
        )
    }

    fn jacobian(&self) -> Option<OMatrix<f64, Dyn, U8>> {
        self.jacobian_evaluations
            .set(self.jacobian_evaluations.get() + 1);
        let (pose, tangent, _) = self.pose();
        Some(self.set.jacobian_background(&pose, &tangent))
    }
}

/// [`refine`] with the uniform background as 3 more unknowns, starting at `background_t`.
fn refine_background(
    set: &SensorSet,
    measured: &[f64],
    start: &MagnetPose,
    background_t: &Vector3<f64>,
) -> Refined {
    let solver = LevenbergMarquardt::new()
        .with_ftol(1e-12)
        .with_xtol(1e-12)
        .with_gtol(1e-12)
        .with_patience(40);
    let mut pose = *start;
    let mut background = if background_t.iter().all(|v| v.is_finite()) {
        *background_t
    } else {
        Vector3::zeros()
    };
    let mut iterations = 0;
    let mut success = false;
    for _ in 0..MAX_CHART_RUNS {
        let b = background / TESLA_PER_BACKGROUND_UNIT;
        let problem = BackgroundProblem {
            set,
            measured,
            chart: DirectionChart::new(&pose.direction),
            params: SVector::<f64, 8>::from_column_slice(&[
                pose.position_m.x,
                pose.position_m.y,
                pose.position_m.z,
                0.0,
                0.0,
                b.x,
                b.y,
                b.z,
            ]),
            jacobian_evaluations: Cell::new(0),
        };
        let (problem, report) = solver.minimize(problem);
        iterations += problem.jacobian_evaluations.get();
        let (next, _, next_background) = problem.pose();
        if !is_finite_pose(&next) || !next_background.iter().all(|v| v.is_finite()) {
            success = false;
            break;
        }
        pose = next;
        background = next_background;
        success = report.termination.was_successful();
        let chart_step = problem.params[3].hypot(problem.params[4]);
        if !success || chart_step < RECENTRE_RAD {
            break;
        }
    }
    let cost = set
        .residuals_background(&pose, &background, measured)
        .norm_squared();
    // What the magnet has to explain: the signal less the fitted background.
    let background_only = set.background_minus(&background, measured);
    let magnet_signal_rms = (background_only.norm_squared() / measured.len().max(1) as f64).sqrt();
    Refined {
        pose,
        background_t: background,
        magnet_signal_rms: Some(magnet_signal_rms),
        cost: if cost.is_finite() {
            cost
        } else {
            f64::INFINITY
        },
        iterations,
        success,
    }
}

/// [`uncertainty`] with the background unknown: the pose's block of the inverse of the
/// 8 × 8 information (the Schur complement), never smaller than with the background known.
fn uncertainty_background(set: &SensorSet, pose: &MagnetPose, noise_counts: f64) -> Uncertainty {
    let chart = DirectionChart::new(&pose.direction);
    let (h, tangent) = chart.direction(0.0, 0.0);
    let centred = MagnetPose {
        position_m: pose.position_m,
        direction: h,
    };
    let j = set.jacobian_background(&centred, &tangent);
    let information: SMatrix<f64, 8, 8> = j.tr_mul(&j);
    let covariance = information
        .cholesky()
        .map(|c| c.inverse().fixed_view::<5, 5>(0, 0).into_owned() * (noise_counts * noise_counts))
        .filter(|c| c.iter().all(|v| v.is_finite()));
    uncertainty_from(covariance, [chart.e1, chart.e2])
}

/// [`cramer_rao`] when a uniform background is estimated with the pose
/// ([`LocateOptions::estimate_background`]): the bound with 3 more unknowns.
pub fn cramer_rao_with_background(
    model: &ArrayModel,
    pose: &MagnetPose,
    noise_counts: f64,
) -> Result<(Vector3<f64>, f64), LocateError> {
    let set = bound_problem(model, pose, noise_counts)?;
    let u = uncertainty_background(&set, pose, noise_counts);
    Ok((u.sigma_position_m, u.sigma_direction_rad))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::Rig;

    #[test]
    fn data_channels_are_matched_to_the_model_by_id() {
        let rig = Rig::default_rig();
        let mut model = ArrayModel::nominal(&rig);
        assert_eq!(
            channel_map_by_id(&model, 32).unwrap(),
            (0..96).collect::<Vec<_>>()
        );
        model.sensors.swap(0, 31);
        let map = channel_map_by_id(&model, 32).unwrap();
        assert_eq!(map[0..3], [93, 94, 95]);
        assert_eq!(map[93..96], [0, 1, 2]);
        model.sensors[5].id = 99;
        let err = channel_map_by_id(&model, 32).unwrap_err().to_string();
        assert!(
            err.contains("sensor id 99") && err.contains("sensor 6 is not"),
            "{err}"
        );
    }
}

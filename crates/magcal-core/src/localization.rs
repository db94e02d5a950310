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
//! - **Speed** (issue 23). LM is [`lm`]'s MINPACK trust region on the 5 × 5 (8 × 8) normal
//!   equations, summed sensor by sensor from the analytic Jacobian; the grid's moment maps are
//!   stored node by node as runs over the sensors, scored in one pass over 4-wide lanes; the
//!   buffers of a fix live in the `Locator` and are reused, so a fix allocates nothing.

mod lm;

use std::sync::{Mutex, TryLockError};

use nalgebra::{Matrix3, Matrix3x2, Matrix5, SMatrix, SVector, Vector3, Vector5};

use crate::captures::channel_name;
use crate::model::ArrayModel;
use crate::physics::MagnetPose;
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
    /// ([`ArrayModel::working_volume`]); callers with a bundle or a rig pass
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
    /// E W G: the weighted gain with the rows of unused axes zero, so a model reading, a
    /// Jacobian row and a residual of an unused axis are 0 without a test.
    gain: Matrix3<f64>,
    used: [bool; 3],
    /// Gᵀ E G, E masking excluded axes: the sensor's share of the moment normal matrix.
    gram: Matrix3<f64>,
}

/// Four sensors side by side, one per lane, as [`SensorSet::normal_dipole`] reads them (a
/// structure of arrays, so that every operation of the dipole's Jacobian runs on the four at
/// once).
#[derive(Debug, Clone, Copy)]
struct SensorChunk {
    /// Position x, y, z (m) per lane.
    position_m: [Lanes; 3],
    /// `gain[row][column]`: [`SensorData::gain`] (E W G) per lane.
    gain: [[Lanes; 3]; 3],
    /// The lanes' sensors (indices into [`SensorSet::sensors`]); a padding lane repeats the
    /// chunk's first sensor with a zero gain and `real` 0, so it adds exactly nothing.
    index: [usize; LANES],
    /// 1 for a lane that holds a sensor, 0 for padding (multiplies the measured counts).
    real: Lanes,
}

/// One value per lane of a [`SensorChunk`].
type Lanes = [f64; LANES];

/// [`Lanes`] with arithmetic lane by lane (each operation one vector instruction once
/// compiled for AVX; without fused multiply-add, so the same rounding either way).
#[derive(Debug, Clone, Copy)]
struct L4(Lanes);

impl L4 {
    const ZERO: L4 = L4([0.0; LANES]);

    #[inline(always)]
    fn sqrt(self) -> L4 {
        let a = self.0;
        L4([a[0].sqrt(), a[1].sqrt(), a[2].sqrt(), a[3].sqrt()])
    }
}

macro_rules! lanewise {
    ($trait:ident, $method:ident, $op:tt) => {
        impl std::ops::$trait for L4 {
            type Output = L4;
            #[inline(always)]
            fn $method(self, other: L4) -> L4 {
                // Written out lane by lane (not `array::from_fn`), which the vectorizer turns
                // into one 4-wide instruction.
                let (a, b) = (self.0, other.0);
                L4([a[0] $op b[0], a[1] $op b[1], a[2] $op b[2], a[3] $op b[3]])
            }
        }
    };
}
lanewise!(Add, add, +);
lanewise!(Sub, sub, -);
lanewise!(Mul, mul, *);
lanewise!(Div, div, /);

/// The validated sensors of a model.
#[derive(Debug, Clone)]
struct SensorSet {
    sensors: Vec<SensorData>,
    strength_tm3: f64,
    /// The magnet model (SPEC §3.1).
    magnet: crate::magnet::MagnetShape,
    channel_count: usize,
    used_channels: Vec<usize>,
    /// The sensors with a used channel, the only ones a fix visits.
    active: Vec<usize>,
    /// `active`, four to a chunk ([`SensorChunk`]).
    chunks: Vec<SensorChunk>,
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
            // Rows weighted: residuals, Jacobian and the grid's moment solve all see E·W·G.
            sensors.push(SensorData {
                position_m: s.position_m,
                gain: masked,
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
        let active: Vec<usize> = (0..sensors.len())
            .filter(|&i| sensors[i].used.iter().any(|&u| u))
            .collect();
        let chunks = active
            .chunks(LANES)
            .map(|lanes| {
                let index: [usize; LANES] =
                    std::array::from_fn(|l| lanes.get(l).copied().unwrap_or(lanes[0]));
                let real: Lanes = std::array::from_fn(|l| f64::from(u8::from(l < lanes.len())));
                let s = |l: usize| &sensors[index[l]];
                SensorChunk {
                    position_m: std::array::from_fn(|k| {
                        std::array::from_fn(|l| s(l).position_m[k])
                    }),
                    gain: std::array::from_fn(|row| {
                        std::array::from_fn(|col| {
                            std::array::from_fn(|l| s(l).gain[(row, col)] * real[l])
                        })
                    }),
                    index,
                    real,
                }
            })
            .collect();
        Ok(SensorSet {
            sensors,
            strength_tm3: model.strength_tm3(),
            magnet: model.magnet,
            channel_count,
            used_channels,
            active,
            chunks,
            weights,
            reference_noise_counts,
        })
    }

    /// Sensor `s`'s model counts at `pose` and ∂(counts)/∂(x, y, z, a, b), `tangent` =
    /// ∂h/∂(a, b) (rows of unused axes 0).
    fn block(
        &self,
        s: &SensorData,
        pose: &MagnetPose,
        tangent: &Matrix3x2<f64>,
    ) -> (Vector3<f64>, SMatrix<f64, 3, 5>) {
        let fj = self
            .magnet
            .field_with_jacobians(self.strength_tm3, pose, &s.position_m);
        let mut j = SMatrix::<f64, 3, 5>::zeros();
        j.fixed_columns_mut::<3>(0)
            .copy_from(&(s.gain * fj.d_field_d_magnet_position()));
        j.fixed_columns_mut::<2>(3)
            .copy_from(&(s.gain * (fj.d_field_d_direction * tangent)));
        (s.gain * fj.field_t, j)
    }

    /// The normal equations of the pose at `pose` for `measured` (per sensor, weighted, 0 on
    /// unused axes): rᵀr, JᵀJ and Jᵀr with r = model − measured.
    fn normal(
        &self,
        pose: &MagnetPose,
        tangent: &Matrix3x2<f64>,
        measured: &[Vector3<f64>],
    ) -> lm::Normal<5> {
        if matches!(self.magnet, crate::magnet::MagnetShape::Dipole) {
            return self.normal_dipole(pose, tangent, Some(measured));
        }
        self.normal_general(pose, tangent, measured)
    }

    /// [`SensorSet::normal`] for any magnet model, from its field and Jacobians.
    fn normal_general(
        &self,
        pose: &MagnetPose,
        tangent: &Matrix3x2<f64>,
        measured: &[Vector3<f64>],
    ) -> lm::Normal<5> {
        let mut out = lm::Normal {
            cost: 0.0,
            jtj: Matrix5::zeros(),
            jtr: Vector5::zeros(),
        };
        for &i in &self.active {
            let (counts, j) = self.block(&self.sensors[i], pose, tangent);
            let r = counts - measured[i];
            out.cost += r.norm_squared();
            out.jtj += j.tr_mul(&j);
            out.jtr += j.tr_mul(&r);
        }
        out
    }

    /// [`SensorSet::normal`] for the point dipole (SPEC §3), its Jacobian written out from
    /// G r, G h and G t (G the weighted gain, r from the magnet to the sensor, t the chart's
    /// tangents) instead of forming ∂B/∂P and ∂B/∂h and multiplying them by G, four sensors
    /// side by side in lanes ([`SensorChunk`]: each operation on the four at once) and JᵀJ
    /// summed on its lower triangle. The same numbers as the general path up to rounding. Without
    /// `measured` only JᵀJ is meaningful (the information at `pose`). On x86-64 with AVX2
    /// the same code compiled for its registers (no fused multiply-add: the same numbers).
    fn normal_dipole(
        &self,
        pose: &MagnetPose,
        tangent: &Matrix3x2<f64>,
        measured: Option<&[Vector3<f64>]>,
    ) -> lm::Normal<5> {
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2")]
            fn avx2(
                set: &SensorSet,
                pose: &MagnetPose,
                tangent: &Matrix3x2<f64>,
                measured: Option<&[Vector3<f64>]>,
            ) -> lm::Normal<5> {
                set.normal_dipole_lanes(pose, tangent, measured)
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2 (checked on the line above), all `avx2` enables.
                return unsafe { avx2(self, pose, tangent, measured) };
            }
        }
        self.normal_dipole_lanes(pose, tangent, measured)
    }

    #[inline(always)]
    fn normal_dipole_lanes(
        &self,
        pose: &MagnetPose,
        tangent: &Matrix3x2<f64>,
        measured: Option<&[Vector3<f64>]>,
    ) -> lm::Normal<5> {
        let strength = self.strength_tm3;
        let h = pose.direction;
        let (t1, t2) = (
            tangent.column(0).into_owned(),
            tangent.column(1).into_owned(),
        );
        let splat = |v: f64| L4([v; LANES]);
        let (hx, hy, hz) = (splat(h.x), splat(h.y), splat(h.z));
        let (t1x, t1y, t1z) = (splat(t1.x), splat(t1.y), splat(t1.z));
        let (t2x, t2y, t2z) = (splat(t2.x), splat(t2.y), splat(t2.z));
        let (three_s, s) = (splat(3.0 * strength), splat(strength));
        // Lower triangle of JᵀJ, row by row (00, 10, 11, 20, …), each entry per lane.
        let mut jtj = [L4::ZERO; 15];
        let mut jtr = [L4::ZERO; 5];
        let mut cost = L4::ZERO;
        for chunk in &self.chunks {
            let [px, py, pz] = chunk.position_m.map(L4);
            let rx = px - splat(pose.position_m.x);
            let ry = py - splat(pose.position_m.y);
            let rz = pz - splat(pose.position_m.z);
            let inv_r2 = splat(1.0) / (rx * rx + ry * ry + rz * rz);
            let inv_r = inv_r2.sqrt();
            let inv_r3 = inv_r * inv_r2;
            let hr = hx * rx + hy * ry + hz * rz;
            // B = s (3 (h·r) r / r⁵ − h / r³); ∂B/∂P = s (3 (r hᵀ + (h·r) I + h rᵀ) / r⁵
            // − 15 (h·r) r rᵀ / r⁷) (P the sensor; the magnet's is its negative);
            // ∂B/∂h = s (3 r rᵀ / r⁵ − I / r³).
            let a = three_s * inv_r3 * inv_r2;
            let b = s * inv_r3;
            let c = splat(5.0) * a * hr * inv_r2;
            let rt1 = rx * t1x + ry * t1y + rz * t1z;
            let rt2 = rx * t2x + ry * t2y + rz * t2z;
            for (axis, g) in chunk.gain.iter().enumerate() {
                let [g0, g1, g2] = g.map(L4);
                let gr = g0 * rx + g1 * ry + g2 * rz;
                let gh = g0 * hx + g1 * hy + g2 * hz;
                let gt1 = g0 * t1x + g1 * t1y + g2 * t1z;
                let gt2 = g0 * t2x + g1 * t2y + g2 * t2z;
                let col = [
                    c * gr * rx - a * (gr * hx + hr * g0 + gh * rx),
                    c * gr * ry - a * (gr * hy + hr * g1 + gh * ry),
                    c * gr * rz - a * (gr * hz + hr * g2 + gh * rz),
                    a * gr * rt1 - b * gt1,
                    a * gr * rt2 - b * gt2,
                ];
                let m = match measured {
                    Some(m) => {
                        let [i0, i1, i2, i3] = chunk.index;
                        L4([m[i0][axis], m[i1][axis], m[i2][axis], m[i3][axis]]) * L4(chunk.real)
                    }
                    None => L4::ZERO,
                };
                let residual = (a * hr) * gr - b * gh - m;
                cost = cost + residual * residual;
                let mut k = 0;
                for p in 0..5 {
                    jtr[p] = jtr[p] + col[p] * residual;
                    for q in 0..=p {
                        jtj[k] = jtj[k] + col[p] * col[q];
                        k += 1;
                    }
                }
            }
        }
        let (jtj, jtr, cost) = (jtj.map(|v| v.0), jtr.map(|v| v.0), cost.0);
        let sum = |v: Lanes| (v[0] + v[1]) + (v[2] + v[3]);
        let mut out = lm::Normal {
            cost: sum(cost),
            jtj: Matrix5::zeros(),
            jtr: Vector5::from_fn(|p, _| sum(jtr[p])),
        };
        let mut k = 0;
        for p in 0..5 {
            for q in 0..=p {
                out.jtj[(p, q)] = sum(jtj[k]);
                out.jtj[(q, p)] = out.jtj[(p, q)];
                k += 1;
            }
        }
        out
    }

    /// rᵀr at `pose` (model − measured over the used channels).
    fn cost(&self, pose: &MagnetPose, measured: &[Vector3<f64>]) -> f64 {
        self.active
            .iter()
            .map(|&i| {
                let s = &self.sensors[i];
                let counts = s.gain * self.magnet.field_t(self.strength_tm3, pose, &s.position_m);
                (counts - measured[i]).norm_squared()
            })
            .sum()
    }

    /// Checks the length and finiteness of the counts and writes the used channels, weighted,
    /// per sensor into `out` (0 on unused axes). Returns their sum of squares.
    fn load(&self, signal_counts: &[f64], out: &mut Vec<Vector3<f64>>) -> Result<f64, LocateError> {
        if signal_counts.len() != self.channel_count {
            return Err(LocateError::WrongLength {
                expected: self.channel_count,
                got: signal_counts.len(),
            });
        }
        out.clear();
        out.resize(self.sensors.len(), Vector3::zeros());
        let mut signal2 = 0.0;
        for &c in &self.used_channels {
            let value = signal_counts[c];
            if !value.is_finite() {
                return Err(LocateError::NonFinite { channel: c, value });
            }
            let v = value * self.weights[c];
            out[c / 3][c % 3] = v;
            signal2 += v * v;
        }
        Ok(signal2)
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

impl DirectionChart {
    /// The pose at LM's unknowns (x, y, z, a, b, …) and ∂h/∂(a, b).
    fn pose<const N: usize>(&self, x: &SVector<f64, N>) -> (MagnetPose, Matrix3x2<f64>) {
        let (h, tangent) = self.direction(x[3], x[4]);
        (
            MagnetPose {
                position_m: Vector3::new(x[0], x[1], x[2]),
                direction: h,
            },
            tangent,
        )
    }
}

/// LM's tolerances for a fix: converged to rounding (the fit is cheap; the last digits are
/// what a tracker differentiates).
const LM_CONFIG: lm::Config = lm::Config {
    ftol: 1e-12,
    xtol: 1e-12,
    gtol: 1e-12,
    patience: 40,
};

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

fn refine(set: &SensorSet, measured: &[Vector3<f64>], start: &MagnetPose) -> Refined {
    let mut pose = *start;
    let mut iterations = 0;
    let mut success = false;
    // rᵀr at `pose`, when LM left it there.
    let mut cost = None;
    for _ in 0..MAX_CHART_RUNS {
        let chart = DirectionChart::new(&pose.direction);
        let start = Vector5::new(
            pose.position_m.x,
            pose.position_m.y,
            pose.position_m.z,
            0.0,
            0.0,
        );
        let outcome = lm::minimize(&LM_CONFIG, start, |x| {
            let (pose, tangent) = chart.pose(x);
            set.normal(&pose, &tangent, measured)
        });
        iterations += outcome.jacobian_evaluations;
        let (next, _) = chart.pose(&outcome.x);
        if !is_finite_pose(&next) {
            success = false;
            break;
        }
        pose = next;
        cost = Some(outcome.cost);
        success = outcome.success;
        let chart_step = outcome.x[3].hypot(outcome.x[4]);
        if !success || chart_step < RECENTRE_RAD {
            break;
        }
    }
    let cost = cost.unwrap_or_else(|| set.cost(&pose, measured));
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
    let information: Matrix5<f64> = if matches!(set.magnet, crate::magnet::MagnetShape::Dipole) {
        set.normal_dipole(&centred, &tangent, None).jtj
    } else {
        set.active
            .iter()
            .map(|&i| {
                let (_, j) = set.block(&set.sensors[i], &centred, &tangent);
                j.tr_mul(&j)
            })
            .sum()
    };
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

/// Lanes of the double-precision loops: 4 sensors at a time (one AVX register).
const LANES: usize = 4;
/// Lanes of the grid's scoring pass, in single precision: 8 sensors at a time (one AVX
/// register); the runs over the sensors are padded to a multiple of it (and so of `LANES`).
const GRID_LANES: usize = 8;

/// The grid's moment maps in the layout its scoring reads in one pass: for node n, the six
/// entries of Kᵢ = ∂B/∂h (xx, xy, xz, yy, yz, zz), each a run over the grid sensors padded
/// with zeros to `stride`, at `n · 6 · stride`.
/// Stored in single precision: the pass reads them once per cold fix and half the bytes keep a
/// grid of a few hundred nodes in the core's own cache. The scoring pass sums them in single
/// precision too, 8 lanes at a time (a score only ranks nodes centimetres apart, whose
/// relative misfits differ far more than single precision's 1e-7); the seed's moment, its
/// start direction, and the background's solve sum them in double precision.
#[derive(Debug, Clone, Default)]
struct PackedMaps {
    stride: usize,
    values: Vec<f32>,
}

impl PackedMaps {
    fn new(sensors: usize) -> PackedMaps {
        PackedMaps {
            stride: sensors.div_ceil(GRID_LANES) * GRID_LANES,
            values: Vec::new(),
        }
    }

    fn push(&mut self, maps: &[Symmetric3]) {
        let start = self.values.len();
        self.values.resize(start + 6 * self.stride, 0.0);
        for (k, m) in maps.iter().enumerate() {
            for (e, v) in m.iter().enumerate() {
                self.values[start + e * self.stride + k] = *v as f32;
            }
        }
    }

    /// Aᵀs = Σᵢ Kᵢ uᵢ at node `n`, for the back-projections `u` laid out as three runs
    /// (x, y, z) of `stride` ([`Locator::back_project`]).
    #[inline(always)]
    fn atb(&self, n: usize, u: &[f64]) -> Vector3<f64> {
        let block = 6 * self.stride;
        atb_kernel(&self.values[n * block..(n + 1) * block], u, self.stride)
    }
}

/// Σᵢ Kᵢ uᵢ over `stride` sensors, in `LANES` partial sums (which the compiler keeps in
/// vector registers; the summation order is fixed, so the result does not depend on them).
#[inline(always)]
fn atb_kernel(maps: &[f32], u: &[f64], stride: usize) -> Vector3<f64> {
    fn run<T>(slice: &[T], i: usize, stride: usize) -> &[[T; LANES]] {
        slice[i * stride..(i + 1) * stride].as_chunks::<LANES>().0
    }
    let (k0, k1, k2) = (
        run(maps, 0, stride),
        run(maps, 1, stride),
        run(maps, 2, stride),
    );
    let (k3, k4, k5) = (
        run(maps, 3, stride),
        run(maps, 4, stride),
        run(maps, 5, stride),
    );
    let (ux, uy, uz) = (run(u, 0, stride), run(u, 1, stride), run(u, 2, stride));
    let n = k0.len();
    let (k1, k2, k3, k4, k5) = (&k1[..n], &k2[..n], &k3[..n], &k4[..n], &k5[..n]);
    let (ux, uy, uz) = (&ux[..n], &uy[..n], &uz[..n]);
    let mut ax = [0.0; LANES];
    let mut ay = [0.0; LANES];
    let mut az = [0.0; LANES];
    for c in 0..n {
        for l in 0..LANES {
            let (x, y, z) = (ux[c][l], uy[c][l], uz[c][l]);
            let (m0, m1, m2) = (
                f64::from(k0[c][l]),
                f64::from(k1[c][l]),
                f64::from(k2[c][l]),
            );
            let (m3, m4, m5) = (
                f64::from(k3[c][l]),
                f64::from(k4[c][l]),
                f64::from(k5[c][l]),
            );
            ax[l] += m0 * x + m1 * y + m2 * z;
            ay[l] += m1 * x + m3 * y + m4 * z;
            az[l] += m2 * x + m4 * y + m5 * z;
        }
    }
    let sum = |a: [f64; LANES]| (a[0] + a[1]) + (a[2] + a[3]);
    Vector3::new(sum(ax), sum(ay), sum(az))
}

/// [`atb_kernel`] in single precision for the scoring pass: Σᵢ Kᵢ uᵢ over `stride` sensors in
/// `GRID_LANES` partial sums, added up in double precision in a fixed order.
#[inline(always)]
fn atb_kernel_f32(maps: &[f32], u: &[f32], stride: usize) -> Vector3<f64> {
    fn run(slice: &[f32], i: usize, stride: usize) -> &[[f32; GRID_LANES]] {
        slice[i * stride..(i + 1) * stride]
            .as_chunks::<GRID_LANES>()
            .0
    }
    let k: [&[[f32; GRID_LANES]]; 6] = std::array::from_fn(|e| run(maps, e, stride));
    let (ux, uy, uz) = (run(u, 0, stride), run(u, 1, stride), run(u, 2, stride));
    let n = k[0].len();
    let (ux, uy, uz) = (&ux[..n], &uy[..n], &uz[..n]);
    let mut ax = [0.0f32; GRID_LANES];
    let mut ay = [0.0f32; GRID_LANES];
    let mut az = [0.0f32; GRID_LANES];
    for c in 0..n {
        for l in 0..GRID_LANES {
            let (x, y, z) = (ux[c][l], uy[c][l], uz[c][l]);
            let (m0, m1, m2) = (k[0][c][l], k[1][c][l], k[2][c][l]);
            let (m3, m4, m5) = (k[3][c][l], k[4][c][l], k[5][c][l]);
            ax[l] += (m0 * x + m1 * y) + m2 * z;
            ay[l] += (m1 * x + m3 * y) + m4 * z;
            az[l] += (m2 * x + m4 * y) + m5 * z;
        }
    }
    Vector3::new(sum_lanes_f32(ax), sum_lanes_f32(ay), sum_lanes_f32(az))
}

/// The 8 partial sums of a scoring lane, in double precision, in the order the AVX pass adds
/// its two halves and then its quarters ([`atb_avx2`]).
#[inline(always)]
fn sum_lanes_f32(a: [f32; GRID_LANES]) -> f64 {
    let a = a.map(f64::from);
    ((a[0] + a[4]) + (a[2] + a[6])) + ((a[1] + a[5]) + (a[3] + a[7]))
}

/// The score of every node without the background into `scores`: |s|² − (Aᵀs)ᵀ(AᵀA)⁻¹(Aᵀs),
/// ∞ where not finite. On x86-64 with AVX2 the same code compiled for its 4-wide registers
/// (no fused multiply-add, so the same rounding, the same scores).
fn score_moment_nodes(
    grid: &[GridNode],
    maps: &PackedMaps,
    u: &[f32],
    signal2: f64,
    scores: &mut Vec<f64>,
) {
    // A plain loop: an iterator adapter would be a function of its own, compiled without the
    // target feature.
    #[inline(always)]
    fn scalar(grid: &[GridNode], maps: &PackedMaps, u: &[f32], signal2: f64, scores: &mut [f64]) {
        let block = 6 * maps.stride;
        for (n, (node, score)) in grid.iter().zip(scores.iter_mut()).enumerate() {
            let atb = atb_kernel_f32(&maps.values[n * block..(n + 1) * block], u, maps.stride);
            let s = signal2 - atb.dot(&(node.normal_inverse * atb));
            *score = if s.is_finite() { s } else { f64::INFINITY };
        }
    }
    scores.clear();
    scores.resize(grid.len(), 0.0);
    let scores = scores.as_mut_slice();
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        fn avx2(grid: &[GridNode], maps: &PackedMaps, u: &[f32], signal2: f64, scores: &mut [f64]) {
            let block = 6 * maps.stride;
            for (n, (node, score)) in grid.iter().zip(scores.iter_mut()).enumerate() {
                let atb = atb_avx2(&maps.values[n * block..(n + 1) * block], u, maps.stride);
                let s = signal2 - atb.dot(&(node.normal_inverse * atb));
                *score = if s.is_finite() { s } else { f64::INFINITY };
            }
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked on the line above), all `avx2` enables.
            unsafe { avx2(grid, maps, u, signal2, scores) };
            return;
        }
    }
    scalar(grid, maps, u, signal2, scores)
}

/// [`atb_kernel_f32`] in AVX registers, one lane per `GRID_LANES` partial sum, each summed in
/// the same order with the same operations (no fused multiply-add): the same result to the
/// bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn atb_avx2(maps: &[f32], u: &[f32], stride: usize) -> Vector3<f64> {
    use std::arch::x86_64::{__m256, _mm256_add_ps, _mm256_loadu_ps, _mm256_mul_ps};
    use std::arch::x86_64::{_mm_add_pd, _mm_cvtsd_f64, _mm_unpackhi_pd, _mm256_add_pd};
    use std::arch::x86_64::{_mm256_castpd256_pd128, _mm256_castps256_ps128, _mm256_cvtps_pd};
    use std::arch::x86_64::{_mm256_extractf128_pd, _mm256_extractf128_ps, _mm256_setzero_ps};
    // One check for every load below: `c + GRID_LANES <= stride` in the loop.
    assert!(stride.is_multiple_of(GRID_LANES) && maps.len() >= 6 * stride && u.len() >= 3 * stride);
    let (maps, u) = (maps.as_ptr(), u.as_ptr());
    let load = |run: usize, c: usize| -> __m256 {
        // SAFETY: `run < 3` and `c + GRID_LANES <= stride`: the 8 values are in `u` (asserted
        // above).
        unsafe { _mm256_loadu_ps(u.add(run * stride + c)) }
    };
    let load_map = |run: usize, c: usize| -> __m256 {
        // SAFETY: `run < 6` and `c + GRID_LANES <= stride`: the 8 values are in `maps`
        // (asserted above).
        unsafe { _mm256_loadu_ps(maps.add(run * stride + c)) }
    };
    let (mut ax, mut ay, mut az) = (
        _mm256_setzero_ps(),
        _mm256_setzero_ps(),
        _mm256_setzero_ps(),
    );
    let mut c = 0;
    while c < stride {
        let (x, y, z) = (load(0, c), load(1, c), load(2, c));
        let (k0, k1, k2) = (load_map(0, c), load_map(1, c), load_map(2, c));
        let (k3, k4, k5) = (load_map(3, c), load_map(4, c), load_map(5, c));
        let row = |a: __m256, b: __m256, c: __m256| {
            _mm256_add_ps(
                _mm256_add_ps(_mm256_mul_ps(a, x), _mm256_mul_ps(b, y)),
                _mm256_mul_ps(c, z),
            )
        };
        ax = _mm256_add_ps(ax, row(k0, k1, k2));
        ay = _mm256_add_ps(ay, row(k1, k3, k4));
        az = _mm256_add_ps(az, row(k2, k4, k5));
        c += GRID_LANES;
    }
    // [`sum_lanes_f32`]'s order: lanes l and l + 4 in double, then l and l + 2, then the two.
    let sum = |v: __m256| {
        let halves = _mm256_add_pd(
            _mm256_cvtps_pd(_mm256_castps256_ps128(v)),
            _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(v)),
        );
        let quarters = _mm_add_pd(
            _mm256_castpd256_pd128(halves),
            _mm256_extractf128_pd::<1>(halves),
        );
        _mm_cvtsd_f64(_mm_add_pd(quarters, _mm_unpackhi_pd(quarters, quarters)))
    };
    Vector3::new(sum(ax), sum(ay), sum(az))
}

/// The buffers of one fix, kept by the [`Locator`] between fixes.
#[derive(Debug, Default)]
struct Scratch {
    /// The weighted signal per sensor (0 on unused axes).
    measured: Vec<Vector3<f64>>,
    /// The grid sensors' back-projections uᵢ = (EWG)ᵀ(EWs), runs of x, y, z ([`PackedMaps`]).
    back_projected: Vec<f64>,
    /// `back_projected` in single precision, for the scoring pass ([`atb_kernel_f32`]).
    back_projected_f32: Vec<f32>,
    /// Each grid node's score (misfit left by its best moment).
    scores: Vec<f64>,
    /// Cᵀs = Σ uᵢ: the uniform field's right-hand side.
    uniform_rhs: Vector3<f64>,
    /// Where the seeds chosen so far are.
    chosen_m: Vec<Vector3<f64>>,
}

/// The locator's [`Scratch`]: a fix takes it when it is free (a fix on another thread at the
/// same time uses buffers of its own); a clone starts with empty buffers.
#[derive(Debug, Default)]
struct ScratchSlot(Mutex<Scratch>);

impl Clone for ScratchSlot {
    fn clone(&self) -> Self {
        ScratchSlot::default()
    }
}

/// A model prepared for repeated localization (the cold-start grid is built once).
#[derive(Debug, Clone)]
pub struct Locator {
    set: SensorSet,
    volume: WorkingVolume,
    grid: Vec<GridNode>,
    /// Indices of the sensors with a used channel (the only ones the grid search visits).
    grid_sensors: Vec<usize>,
    /// Kᵢ = ∂B/∂h at every node for every grid sensor.
    maps: PackedMaps,
    options: LocateOptions,
    /// The grid's linear solves with a uniform background, when it is estimated.
    background_grid: Option<BackgroundGrid>,
    scratch: ScratchSlot,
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
            .unwrap_or_else(|| model.working_volume());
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
        let grid_sensors = set.active.clone();
        let mut grid = Vec::with_capacity(nodes.len());
        let mut packed = PackedMaps::new(grid_sensors.len());
        packed
            .values
            .reserve(nodes.len() * 6 * packed.stride.max(1));
        let mut background = options
            .estimate_background
            .then(|| BackgroundGrid::new(&set, &grid_sensors));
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
                packed.push(&maps);
                if let Some(bg) = &mut background {
                    bg.push_node(&set, &grid_sensors, &maps);
                }
            }
        }
        if grid.is_empty() {
            return Err(LocateError::EmptyVolume {
                volume: volume.describe(),
                clearance_m: options.sensor_clearance_m,
                rig: None,
            });
        }
        Ok(Locator {
            set,
            volume,
            grid,
            grid_sensors,
            maps: packed,
            options: *options,
            background_grid: background,
            scratch: ScratchSlot::default(),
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

    /// Runs `f` with the locator's buffers, or fresh ones when another thread has them.
    fn with_scratch<T>(&self, f: impl FnOnce(&mut Scratch) -> T) -> T {
        match self.scratch.0.try_lock() {
            Ok(mut guard) => f(&mut guard),
            // The buffers are rewritten before every use: a panic that poisoned them left
            // nothing that matters.
            Err(TryLockError::Poisoned(poisoned)) => f(&mut poisoned.into_inner()),
            Err(TryLockError::WouldBlock) => f(&mut Scratch::default()),
        }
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
        self.with_scratch(|scratch| {
            let signal2 = self.set.load(signal_counts, &mut scratch.measured)?;
            let m = self.set.used_channels.len();
            let signal_rms = (signal2 / m as f64).sqrt();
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
                    let warm = self.refine_from(&scratch.measured, &start, background_t);
                    if self.accepts(&warm, signal_rms, m) || !self.options.fallback_to_cold {
                        (warm, StartKind::Warm)
                    } else {
                        let cold = self.cold(scratch, signal2);
                        if cold.cost < warm.cost {
                            (cold, StartKind::ColdAfterWarm)
                        } else {
                            (warm, StartKind::Warm)
                        }
                    }
                }
                None => (self.cold(scratch, signal2), StartKind::Cold),
            };
            Ok(self.make_fix(&refined, start, signal_rms, m))
        })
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
        measured: &[Vector3<f64>],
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
    /// (with the background, when it is estimated) explains `signal_counts` best, each
    /// pointing along its moment: what LM starts from on a cold start, up to
    /// [`LocateOptions::cold_candidates`] of them.
    pub fn cold_seeds(&self, signal_counts: &[f64]) -> Result<Vec<MagnetPose>, LocateError> {
        self.with_scratch(|scratch| {
            let signal2 = self.set.load(signal_counts, &mut scratch.measured)?;
            let mut seeds = Vec::with_capacity(self.options.cold_candidates);
            self.score_grid(scratch, signal2);
            scratch.chosen_m.clear();
            while let Some(n) = self.next_seed(&scratch.scores, &mut scratch.chosen_m) {
                seeds.push(self.seed(n, scratch).0);
            }
            Ok(seeds)
        })
    }

    /// uᵢ = Gᵢᵀ Eᵢ sᵢ for the grid sensors into `scratch.back_projected` (so that Aᵀs = Σ Kᵢ uᵢ
    /// at every node without forming A) and Cᵀs = Σ uᵢ into `scratch.uniform_rhs`.
    fn back_project(&self, scratch: &mut Scratch) {
        let stride = self.maps.stride;
        let u = &mut scratch.back_projected;
        u.clear();
        u.resize(3 * stride, 0.0);
        let mut cts = Vector3::zeros();
        for (k, &i) in self.grid_sensors.iter().enumerate() {
            // `gain` and `measured` are both weighted and masked: uᵢ = (EWG)ᵀ (EWs).
            let ui = self.set.sensors[i].gain.tr_mul(&scratch.measured[i]);
            for axis in 0..3 {
                u[axis * stride + k] = ui[axis];
            }
            cts += ui;
        }
        scratch.uniform_rhs = cts;
        scratch.back_projected_f32.clear();
        scratch
            .back_projected_f32
            .extend(u.iter().map(|&v| v as f32));
    }

    /// Scores every grid node in one pass into `scratch.scores`: the misfit left by the best
    /// moment there (and the best uniform field, when it is estimated); ∞ where not finite.
    fn score_grid(&self, scratch: &mut Scratch, signal2: f64) {
        self.back_project(scratch);
        let cts = scratch.uniform_rhs;
        let u = &scratch.back_projected;
        let scores = &mut scratch.scores;
        scores.clear();
        match &self.background_grid {
            None => score_moment_nodes(
                &self.grid,
                &self.maps,
                &scratch.back_projected_f32,
                signal2,
                scores,
            ),
            Some(bg) => scores.extend(bg.nodes.iter().enumerate().map(|(n, node)| {
                let Some((x, q)) = node else {
                    return f64::INFINITY;
                };
                let atb = self.maps.atb(n, u);
                let moment = q * (atb - x * cts);
                let background = bg.uniform_inverse * cts - x.transpose() * moment;
                let score = signal2 - atb.dot(&moment) - cts.dot(&background);
                if score.is_finite() {
                    score
                } else {
                    f64::INFINITY
                }
            })),
        }
    }

    /// The best-scored node not within two grid spacings of a seed already chosen (the same
    /// basin), appended to `chosen_m`; `None` after `cold_candidates` seeds or when every
    /// node is taken. Called seed by seed, so a cold start that the first seed settles never
    /// looks for the second.
    fn next_seed(&self, scores: &[f64], chosen_m: &mut Vec<Vector3<f64>>) -> Option<usize> {
        if chosen_m.len() >= self.options.cold_candidates {
            return None;
        }
        let min_separation2 = (2.0 * self.options.grid_spacing_m).powi(2);
        let mut best: Option<(f64, usize)> = None;
        for (n, &score) in scores.iter().enumerate() {
            if best.is_some_and(|(b, _)| score.total_cmp(&b).is_ge()) {
                continue;
            }
            let p = self.grid[n].position_m;
            if chosen_m
                .iter()
                .any(|c| (c - p).norm_squared() < min_separation2)
            {
                continue;
            }
            best = Some((score, n));
        }
        let (_, n) = best?;
        chosen_m.push(self.grid[n].position_m);
        Some(n)
    }

    /// The seed at node `n`: its position, pointing along its best moment, and the best
    /// uniform field with it (zero without the background).
    fn seed(&self, n: usize, scratch: &Scratch) -> (MagnetPose, Vector3<f64>) {
        let atb = self.maps.atb(n, &scratch.back_projected);
        let cts = scratch.uniform_rhs;
        let (moment, background) = match &self.background_grid {
            None => (self.grid[n].normal_inverse * atb, Vector3::zeros()),
            Some(bg) => match &bg.nodes[n] {
                Some((x, q)) => {
                    let moment = q * (atb - x * cts);
                    (moment, bg.uniform_inverse * cts - x.transpose() * moment)
                }
                None => (Vector3::zeros(), Vector3::zeros()),
            },
        };
        let norm = moment.norm();
        // A node with no moment has no preferred direction: any unit vector starts LM.
        let direction = if norm.is_finite() && norm > 0.0 {
            moment / norm
        } else {
            Vector3::y()
        };
        (
            MagnetPose {
                position_m: self.grid[n].position_m,
                direction,
            },
            background,
        )
    }

    /// Grid search with the moment solved linearly, then LM from the best distinct nodes in
    /// turn (a success beats a failure, then the lower cost), stopping early once a fit
    /// explains the signal to `early_accept_relative_residual`: no other basin can do much
    /// better. A failed, infinite-cost result when there is none.
    fn cold(&self, scratch: &mut Scratch, signal2: f64) -> Refined {
        self.score_grid(scratch, signal2);
        let m = self.set.used_channels.len() as f64;
        let signal_rms = (signal2 / m).sqrt();
        scratch.chosen_m.clear();
        let mut best: Option<Refined> = None;
        while let Some(n) = self.next_seed(&scratch.scores, &mut scratch.chosen_m) {
            let (seed, background) = self.seed(n, scratch);
            let r = if self.background_grid.is_some() {
                refine_background(&self.set, &scratch.measured, &seed, &background)
            } else {
                refine(&self.set, &scratch.measured, &seed)
            };
            let better = match &best {
                None => true,
                Some(b) => (r.success && !b.success) || (r.success == b.success && r.cost < b.cost),
            };
            if better {
                best = Some(r);
            }
            if let Some(b) = &best
                && b.success
                && (b.cost / m).sqrt() <= self.options.early_accept_relative_residual * signal_rms
            {
                break;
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
    /// The last frame's signal (raw − offsets), reused frame after frame.
    signal: Vec<f64>,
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
            signal: Vec::new(),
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
        if raw_counts.len() != expected {
            return Err(LocateError::WrongLength {
                expected,
                got: raw_counts.len(),
            });
        }
        let signal = &mut self.signal;
        signal.clear();
        signal.extend(raw_counts.iter().zip(offsets_counts).map(|(r, o)| r - o));
        let signal = &self.signal;
        let clipped: Vec<usize> = match &self.readout {
            Some(readout) => (0..expected)
                .filter(|&c| self.model.is_channel_used(c) && readout.is_at_rail(raw_counts[c]))
                .collect(),
            None => Vec::new(),
        };
        if clipped.is_empty() {
            let fix = self
                .full
                .locate_with_background(signal, guess, background_t)?;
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
            fix: locator.locate_with_background(signal, guess, background_t)?,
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
    /// No nodes yet ([`BackgroundGrid::push_node`] adds each grid node's).
    fn new(set: &SensorSet, grid_sensors: &[usize]) -> BackgroundGrid {
        let uniform: Matrix3<f64> = grid_sensors.iter().map(|&i| set.sensors[i].gram).sum();
        let uniform_inverse = uniform
            .try_inverse()
            .filter(|m| m.iter().all(|v| v.is_finite()))
            .unwrap_or_else(Matrix3::zeros);
        BackgroundGrid {
            uniform_inverse,
            nodes: Vec::new(),
        }
    }

    /// The (X, Q) of the node whose moment maps (per grid sensor) are `maps`.
    fn push_node(&mut self, set: &SensorSet, grid_sensors: &[usize], maps: &[Symmetric3]) {
        let (mut normal, mut cross) = (Matrix3::zeros(), Matrix3::zeros());
        for (e, &i) in maps.iter().zip(grid_sensors) {
            let k = from_symmetric(e);
            let gram = set.sensors[i].gram;
            normal += k * gram * k;
            cross += k * gram;
        }
        let x = cross * self.uniform_inverse;
        let node = (normal - x * cross.transpose())
            .try_inverse()
            .filter(|q| q.iter().chain(x.iter()).all(|v| v.is_finite()))
            .map(|q| (x, q));
        self.nodes.push(node);
    }
}

fn from_symmetric(e: &Symmetric3) -> Matrix3<f64> {
    Matrix3::new(e[0], e[1], e[2], e[1], e[3], e[4], e[2], e[4], e[5])
}

impl SensorSet {
    /// [`SensorSet::normal`] over pose and background (x, y, z, a, b, bx, by, bz), b in µT:
    /// the field is the magnet's plus `background_t` at every sensor.
    fn normal_background(
        &self,
        pose: &MagnetPose,
        tangent: &Matrix3x2<f64>,
        background_t: &Vector3<f64>,
        measured: &[Vector3<f64>],
    ) -> lm::Normal<8> {
        let mut out = lm::Normal {
            cost: 0.0,
            jtj: SMatrix::<f64, 8, 8>::zeros(),
            jtr: SVector::<f64, 8>::zeros(),
        };
        for &i in &self.active {
            let s = &self.sensors[i];
            let (counts, j) = self.block_background(s, pose, tangent);
            let r = counts + s.gain * background_t - measured[i];
            out.cost += r.norm_squared();
            out.jtj += j.tr_mul(&j);
            out.jtr += j.tr_mul(&r);
        }
        out
    }

    /// [`SensorSet::block`] with the 3 columns ∂(counts)/∂b, b in µT.
    fn block_background(
        &self,
        s: &SensorData,
        pose: &MagnetPose,
        tangent: &Matrix3x2<f64>,
    ) -> (Vector3<f64>, SMatrix<f64, 3, 8>) {
        let (counts, j5) = self.block(s, pose, tangent);
        let mut j = SMatrix::<f64, 3, 8>::zeros();
        j.fixed_columns_mut::<5>(0).copy_from(&j5);
        j.fixed_columns_mut::<3>(5)
            .copy_from(&(s.gain * TESLA_PER_BACKGROUND_UNIT));
        (counts, j)
    }

    /// |C b − s|²: what is left of the signal for the magnet to explain, squared.
    fn background_misfit(&self, background_t: &Vector3<f64>, measured: &[Vector3<f64>]) -> f64 {
        self.active
            .iter()
            .map(|&i| (self.sensors[i].gain * background_t - measured[i]).norm_squared())
            .sum()
    }

    /// rᵀr at `pose` with the background.
    fn cost_background(
        &self,
        pose: &MagnetPose,
        background_t: &Vector3<f64>,
        measured: &[Vector3<f64>],
    ) -> f64 {
        self.active
            .iter()
            .map(|&i| {
                let s = &self.sensors[i];
                let field = self.magnet.field_t(self.strength_tm3, pose, &s.position_m);
                (s.gain * (field + background_t) - measured[i]).norm_squared()
            })
            .sum()
    }
}

/// [`refine`] with the uniform background as 3 more unknowns, starting at `background_t`.
fn refine_background(
    set: &SensorSet,
    measured: &[Vector3<f64>],
    start: &MagnetPose,
    background_t: &Vector3<f64>,
) -> Refined {
    let mut pose = *start;
    let mut background = if background_t.iter().all(|v| v.is_finite()) {
        *background_t
    } else {
        Vector3::zeros()
    };
    let mut iterations = 0;
    let mut success = false;
    let mut cost = None;
    for _ in 0..MAX_CHART_RUNS {
        let chart = DirectionChart::new(&pose.direction);
        let b = background / TESLA_PER_BACKGROUND_UNIT;
        let start = SVector::<f64, 8>::from_column_slice(&[
            pose.position_m.x,
            pose.position_m.y,
            pose.position_m.z,
            0.0,
            0.0,
            b.x,
            b.y,
            b.z,
        ]);
        let outcome = lm::minimize(&LM_CONFIG, start, |x| {
            let (pose, tangent) = chart.pose(x);
            let background = Vector3::new(x[5], x[6], x[7]) * TESLA_PER_BACKGROUND_UNIT;
            set.normal_background(&pose, &tangent, &background, measured)
        });
        iterations += outcome.jacobian_evaluations;
        let (next, _) = chart.pose(&outcome.x);
        let x = &outcome.x;
        let next_background = Vector3::new(x[5], x[6], x[7]) * TESLA_PER_BACKGROUND_UNIT;
        if !is_finite_pose(&next) || !next_background.iter().all(|v| v.is_finite()) {
            success = false;
            break;
        }
        pose = next;
        background = next_background;
        cost = Some(outcome.cost);
        success = outcome.success;
        let chart_step = x[3].hypot(x[4]);
        if !success || chart_step < RECENTRE_RAD {
            break;
        }
    }
    let cost = cost.unwrap_or_else(|| set.cost_background(&pose, &background, measured));
    // What the magnet has to explain: the signal less the fitted background.
    let magnet_signal_rms = (set.background_misfit(&background, measured)
        / set.used_channels.len().max(1) as f64)
        .sqrt();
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
    let information: SMatrix<f64, 8, 8> = set
        .active
        .iter()
        .map(|&i| {
            let (_, j) = set.block_background(&set.sensors[i], &centred, &tangent);
            j.tr_mul(&j)
        })
        .sum();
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
    fn the_dipole_normal_equations_are_the_general_ones() {
        // Noise weights and an excluded channel, so the weighted and masked gains are used.
        let mut model = ArrayModel::nominal(&Rig::default_rig());
        model.excluded_channels = vec![4];
        let noise: Vec<f64> = (0..model.channel_count())
            .map(|c| 1.0 + (c % 5) as f64 * 0.5)
            .collect();
        let set = SensorSet::weighted(&model, Some(&noise)).unwrap();
        let pose = MagnetPose::new(
            Vector3::new(0.03, 0.15, -0.02),
            Vector3::new(0.3, 0.8, -0.5),
        );
        let truth = MagnetPose::new(
            Vector3::new(0.031, 0.149, -0.02),
            Vector3::new(0.3, 0.8, -0.4),
        );
        let mut measured = Vec::new();
        let signal = model.predict_signal_counts(&truth);
        set.load(&signal, &mut measured).unwrap();
        let chart = DirectionChart::new(&Vector3::new(0.3, 0.75, -0.5));
        let (h, tangent) = chart.direction(0.02, -0.05);
        let pose = MagnetPose {
            direction: h,
            ..pose
        };
        let general = set.normal_general(&pose, &tangent, &measured);
        let portable = set.normal_dipole_lanes(&pose, &tangent, Some(&measured));
        let dispatched = set.normal_dipole(&pose, &tangent, Some(&measured));
        let close = |a: f64, b: f64, scale: f64| (a - b).abs() <= 1e-12 * scale;
        assert!(general.cost > 1.0);
        assert!(close(portable.cost, general.cost, general.cost));
        let jtj_scale = general.jtj.amax();
        let jtr_scale = general.jtr.amax();
        for k in 0..25 {
            assert!(close(portable.jtj[k], general.jtj[k], jtj_scale), "JᵀJ {k}");
        }
        for k in 0..5 {
            assert!(close(portable.jtr[k], general.jtr[k], jtr_scale), "Jᵀr {k}");
        }
        // The AVX2 build of the same code gives the same numbers to the bit.
        assert_eq!(dispatched.cost.to_bits(), portable.cost.to_bits());
        assert!(
            dispatched
                .jtj
                .iter()
                .zip(portable.jtj.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
        assert!(
            dispatched
                .jtr
                .iter()
                .zip(portable.jtr.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
        // Without the measured counts only JᵀJ, the information, is asked for.
        let information = set.normal_dipole(&pose, &tangent, None).jtj;
        assert_eq!(information, dispatched.jtj);
    }

    /// The grid's AVX pass gives the portable pass's sums to the bit (the scores, and so the
    /// cold start's seeds, do not depend on the CPU).
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn avx_and_portable_grid_sums_are_identical() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        let stride = 24;
        let value = |i: usize| ((i * 7919 % 1000) as f64 - 500.0) * 1.37e-3 + 1.0 / (i + 3) as f64;
        let maps: Vec<f32> = (0..6 * stride).map(|i| value(i) as f32).collect();
        let u: Vec<f32> = (0..3 * stride)
            .map(|i| (value(i + 4000) * 1e4) as f32)
            .collect();
        let portable = atb_kernel_f32(&maps, &u, stride);
        // SAFETY: AVX2 is there (checked above).
        let avx = unsafe { atb_avx2(&maps, &u, stride) };
        for k in 0..3 {
            assert_eq!(
                portable[k].to_bits(),
                avx[k].to_bits(),
                "{portable} vs {avx}"
            );
        }
    }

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

//! Offsets estimated with the sensors (SPEC §6.1, "Offsets without a baseline"): for benches
//! that cannot take the magnet away, or that record a background per run instead.
//!
//! Model of a raw reading of channel a of sensor s at pose p of run r:
//! `counts = o_sa + (G_s · (B_s(pose_p) + b_r))_a`, with `o` the channel's offset (counts) and
//! `b_r` a uniform background field (tesla, world axes) shared by every sensor. A uniform
//! field common to all runs cannot be told from the offsets (`o` absorbs `G · b`), so the
//! gauge is fixed by `b` of the first run = 0: the offsets are those of the first run, and
//! each other run's background is relative to it. Without runs there is no `b`.
//!
//! Given the poses the problem is separable per sensor (15 unknowns: position, gain, offsets)
//! plus the backgrounds, which couple the sensors: it is solved by Levenberg–Marquardt on the
//! normal equations with the 15×15 sensor blocks eliminated (Schur complement), leaving a
//! `3 · (runs − 1)` system. The joint method is this solve at the nominal poses. The bundle
//! method alternates it with the bundle adjustment (whose poses it then uses), until the
//! offsets move by less than [`CONVERGED_SIGMA`] of their σ. The offsets' 1-σ is the marginal
//! of the inverse weighted normal matrix (the sensor's other unknowns and the backgrounds
//! marginalised), each sensor weighted by its residual variance.

use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, SVector, Vector3};

use super::{CalibrationError, ParameterStd, SensorProblem};
use crate::physics::{self, MagnetPose};

type V15 = SVector<f64, 15>;
type M15 = SMatrix<f64, 15, 15>;

/// The bundle method's rounds of (bundle adjustment, offsets given its poses) at most.
pub const MAX_ROUNDS: usize = 12;
/// The rounds stop when no offset moved by more than this fraction of its σ.
pub const CONVERGED_SIGMA: f64 = 0.05;
/// An offset whose σ exceeds this many µT (through the chain's nominal sensitivity) is
/// reported as poorly determined: the poses barely tell it from the gain.
pub const POORLY_DETERMINED_UT: f64 = 1.0;
/// LM iterations of one solve at most.
const MAX_ITERATIONS: usize = 60;

/// Where a fit takes each capture's offsets from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OffsetsMode {
    /// The baselines when the captures have one, else estimated.
    #[default]
    Auto,
    /// The baselines; a set without one is refused.
    Baselines,
    /// Estimated with the sensors, even when there are baselines.
    Estimate,
}

impl OffsetsMode {
    pub fn as_str(self) -> &'static str {
        match self {
            OffsetsMode::Auto => "auto",
            OffsetsMode::Baselines => "baselines",
            OffsetsMode::Estimate => "estimate",
        }
    }

    pub fn parse(s: &str) -> Option<OffsetsMode> {
        match s {
            "auto" => Some(OffsetsMode::Auto),
            "baselines" => Some(OffsetsMode::Baselines),
            "estimate" => Some(OffsetsMode::Estimate),
            _ => None,
        }
    }
}

/// Why the offsets were estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstimateReason {
    /// The captures have no baseline.
    NoBaseline,
    /// `--offsets estimate` (or the workbench's option) asked for it.
    Asked,
}

/// How a fit's input takes its offsets: what [`super::CalibrationInput`] carries.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OffsetsPlan {
    /// `Some` when the fit estimates the offsets; `None`: from the baselines (as before).
    pub estimate: Option<EstimateReason>,
    /// The run of each pose (index into `run_labels`), as `CalibrationInput::poses`; empty
    /// when the captures mark no runs (one run).
    pub pose_runs: Vec<usize>,
    /// The runs' labels in order of first appearance; the first is the gauge (background 0).
    pub run_labels: Vec<String>,
}

impl OffsetsPlan {
    /// Runs with a background of their own (all but the first).
    pub fn background_runs(&self) -> usize {
        self.run_labels.len().saturating_sub(1)
    }

    fn run_of(&self, pose: usize) -> usize {
        self.pose_runs.get(pose).copied().unwrap_or(0)
    }
}

/// One run's background as estimated (world axes).
#[derive(Debug, Clone, PartialEq)]
pub struct RunBackground {
    pub label: String,
    pub field_t: Vector3<f64>,
    /// 1 σ per axis (tesla); zero for the first run (the gauge).
    pub std_t: Vector3<f64>,
}

/// The offsets a fit estimated, and how well.
#[derive(Debug, Clone, PartialEq)]
pub struct OffsetEstimate {
    pub reason: EstimateReason,
    /// Every channel's offset (counts; the rig's zero-field counts for sensors not fitted).
    pub offset_counts: Vec<f64>,
    /// 1 σ of each channel's offset (counts); `None` for a channel not fitted.
    pub std_counts: Vec<Option<f64>>,
    /// Counts per µT of the chain's nominal sensitivity, for [`Self::std_ut`].
    pub counts_per_ut: f64,
    /// Per run, when the captures mark more than one (first: the gauge, 0).
    pub backgrounds: Vec<RunBackground>,
    /// Alternation rounds with the bundle adjustment (0 for the joint method).
    pub rounds: usize,
    /// The rounds stopped because the offsets settled (always for the joint method).
    pub converged: bool,
}

impl OffsetEstimate {
    /// σ of channel `c`'s offset in µT through the nominal sensitivity.
    pub fn std_ut(&self, channel: usize) -> Option<f64> {
        self.std_counts
            .get(channel)
            .copied()
            .flatten()
            .map(|s| s / self.counts_per_ut)
    }

    /// Median σ over the fitted channels (counts).
    pub fn median_std_counts(&self) -> f64 {
        let mut v: Vec<f64> = self.std_counts.iter().flatten().copied().collect();
        if v.is_empty() {
            return 0.0;
        }
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    }

    /// Channels whose offset σ is above [`POORLY_DETERMINED_UT`], worst first.
    pub fn poorly_determined(&self) -> Vec<(usize, f64)> {
        let mut v: Vec<(usize, f64)> = (0..self.std_counts.len())
            .filter_map(|c| self.std_ut(c).map(|s| (c, s)))
            .filter(|&(_, s)| s > POORLY_DETERMINED_UT)
            .collect();
        v.sort_by(|a, b| b.1.total_cmp(&a.1));
        v
    }

    /// "offsets estimated from the poses: no baseline (σ median 0.52 counts = 0.009 µT, largest
    /// 1.1 counts at s07_z)".
    pub fn describe(&self) -> String {
        let why = match self.reason {
            EstimateReason::NoBaseline => "no baseline",
            EstimateReason::Asked => "as asked",
        };
        let median = self.median_std_counts();
        let mut line = format!(
            "offsets estimated from the poses: {why} (1 σ median {median:.2} counts = {:.4} µT",
            median / self.counts_per_ut
        );
        if let Some((c, s)) = (0..self.std_counts.len())
            .filter_map(|c| self.std_counts[c].map(|s| (c, s)))
            .max_by(|a, b| a.1.total_cmp(&b.1))
        {
            line.push_str(&format!(
                ", largest {s:.2} counts = {:.4} µT at {}",
                s / self.counts_per_ut,
                crate::captures::channel_name(c)
            ));
        }
        line.push(')');
        if !self.converged {
            line.push_str(&format!(
                "; still moving after {} rounds with the bundle adjustment",
                self.rounds
            ));
        }
        if self.backgrounds.len() > 1 {
            line.push_str(&format!(
                "; a uniform background per run for {} runs, relative to run {}",
                self.backgrounds.len(),
                self.backgrounds[0].label
            ));
        }
        line
    }

    /// One line per run after the first: "run 2: background (+12.31, −3.02, +0.40) µT ± 0.02 µT".
    pub fn background_lines(&self) -> Vec<String> {
        self.backgrounds
            .iter()
            .skip(1)
            .map(|b| {
                let f = b.field_t * 1e6;
                format!(
                    "run {}: background ({:+.3}, {:+.3}, {:+.3}) µT relative to run {}, ± {:.3} µT (1 σ)",
                    b.label,
                    f.x,
                    f.y,
                    f.z,
                    self.backgrounds[0].label,
                    b.std_t.norm() * 1e6
                )
            })
            .collect()
    }
}

/// One sensor's raw readings and the model's unknowns.
#[derive(Debug, Clone)]
pub(crate) struct RawSensor<'a> {
    pub problem: &'a SensorProblem,
    /// Raw counts (sensor axes), one per pose of `problem`.
    pub raw_counts: Vec<Vector3<f64>>,
    /// The run of each pose of `problem`.
    pub runs: Vec<usize>,
}

/// A sensor's unknowns: position (3), gain rows (9), offsets (3).
#[derive(Debug, Clone, Copy)]
pub(crate) struct SensorUnknowns {
    pub position_m: Vector3<f64>,
    pub gain: Matrix3<f64>,
    pub offset_counts: Vector3<f64>,
}

fn pack(u: &SensorUnknowns) -> V15 {
    V15::from_fn(|i, _| match i {
        0..=2 => u.position_m[i],
        3..=11 => u.gain[((i - 3) / 3, (i - 3) % 3)],
        _ => u.offset_counts[i - 12],
    })
}

fn unpack(x: &V15) -> SensorUnknowns {
    SensorUnknowns {
        position_m: Vector3::new(x[0], x[1], x[2]),
        gain: Matrix3::from_fn(|r, c| x[3 + 3 * r + c]),
        offset_counts: Vector3::new(x[12], x[13], x[14]),
    }
}

/// What a solve gives back.
#[derive(Debug, Clone)]
pub(crate) struct Solution {
    pub sensors: Vec<SensorUnknowns>,
    /// Background of each run (first: 0).
    pub backgrounds_t: Vec<Vector3<f64>>,
    pub offset_std_counts: Vec<Vector3<f64>>,
    pub sensor_std: Vec<Option<ParameterStd>>,
    pub background_std_t: Vec<Vector3<f64>>,
}

struct Normal {
    u: Vec<M15>,
    w: Vec<DMatrix<f64>>,
    g: Vec<V15>,
    v: DMatrix<f64>,
    gb: DVector<f64>,
    /// Weighted cost.
    cost: f64,
    /// Unweighted cost per sensor.
    costs: Vec<f64>,
}

fn normal_equations(
    sensors: &[RawSensor<'_>],
    strength_tm3: f64,
    poses: &[MagnetPose],
    x: &[SensorUnknowns],
    backgrounds_t: &[Vector3<f64>],
    weights: &[f64],
) -> Normal {
    let nb = 3 * backgrounds_t.len().saturating_sub(1);
    let mut n = Normal {
        u: vec![M15::zeros(); sensors.len()],
        w: vec![DMatrix::zeros(15, nb); sensors.len()],
        g: vec![V15::zeros(); sensors.len()],
        v: DMatrix::zeros(nb, nb),
        gb: DVector::zeros(nb),
        cost: 0.0,
        costs: vec![0.0; sensors.len()],
    };
    for (s, sensor) in sensors.iter().enumerate() {
        let unknowns = &x[s];
        let weight = weights[s];
        for (k, pose) in poses.iter().enumerate() {
            let valid = sensor.problem.valid[k];
            if !valid.iter().any(|&v| v) {
                continue;
            }
            let run = sensor.runs[k];
            let fj = sensor
                .problem
                .field_with_jacobians(strength_tm3, pose, &unknowns.position_m);
            let field = fj.field_t + backgrounds_t[run];
            let predicted = unknowns.offset_counts + unknowns.gain * field;
            let d_position = unknowns.gain * fj.d_field_d_point;
            for a in (0..3).filter(|&a| valid[a]) {
                let r = predicted[a] - sensor.raw_counts[k][a];
                let mut j = V15::zeros();
                for c in 0..3 {
                    j[c] = d_position[(a, c)];
                    j[3 + 3 * a + c] = field[c];
                }
                j[12 + a] = 1.0;
                n.u[s].syger(weight, &j, &j, 1.0);
                n.g[s].axpy(weight * r, &j, 1.0);
                n.cost += weight * r * r;
                n.costs[s] += r * r;
                if run > 0 {
                    let at = 3 * (run - 1);
                    let jb = unknowns.gain.row(a).transpose();
                    for c in 0..3 {
                        for i in 0..15 {
                            n.w[s][(i, at + c)] += weight * j[i] * jb[c];
                        }
                        for d in 0..3 {
                            n.v[(at + c, at + d)] += weight * jb[c] * jb[d];
                        }
                        n.gb[at + c] += weight * r * jb[c];
                    }
                }
            }
        }
        n.u[s].fill_upper_triangle_with_lower_triangle();
    }
    n
}

/// The damped step `(H + λ diag H) δ = −g` by the Schur complement over the sensor blocks, in
/// Jacobi-scaled form (unknowns without data get δ = 0); with `covariance`, also the
/// undamped inverse's sensor and background diagonal blocks.
#[allow(clippy::type_complexity)]
fn solve(
    n: &Normal,
    lambda: f64,
    covariance: bool,
) -> Option<(Vec<V15>, DVector<f64>, Option<(Vec<M15>, DMatrix<f64>)>)> {
    let scale = |v: f64| if v > 0.0 { 1.0 / v.sqrt() } else { 0.0 };
    let nb = n.gb.len();
    let db = DVector::from_fn(nb, |i, _| scale(n.v[(i, i)]));
    let mut reduced = DMatrix::from_fn(nb, nb, |r, c| n.v[(r, c)] * db[r] * db[c]);
    for i in 0..nb {
        reduced[(i, i)] = if db[i] > 0.0 { 1.0 + lambda } else { 1.0 };
    }
    let mut rhs = DVector::from_fn(nb, |i, _| -n.gb[i] * db[i]);
    let mut factors = Vec::with_capacity(n.u.len());
    for s in 0..n.u.len() {
        let ds = V15::from_fn(|i, _| scale(n.u[s][(i, i)]));
        let mut u = M15::from_fn(|r, c| n.u[s][(r, c)] * ds[r] * ds[c]);
        for i in 0..15 {
            u[(i, i)] = if ds[i] > 0.0 { 1.0 + lambda } else { 1.0 };
        }
        let chol = u.cholesky()?;
        let w = DMatrix::from_fn(15, nb, |r, c| n.w[s][(r, c)] * ds[r] * db[c]);
        let gs = V15::from_fn(|i, _| -n.g[s][i] * ds[i]);
        // U⁻¹W and U⁻¹g, column by column.
        let mut uw = DMatrix::zeros(15, nb);
        for c in 0..nb {
            let col = chol.solve(&V15::from_fn(|r, _| w[(r, c)]));
            uw.set_column(c, &DVector::from_column_slice(col.as_slice()));
        }
        let ug = chol.solve(&gs);
        reduced -= w.transpose() * &uw;
        rhs -= w.transpose() * DVector::from_column_slice(ug.as_slice());
        factors.push((ds, chol, w, uw, ug));
    }
    let reduced_chol = reduced.clone().cholesky()?;
    let delta_b = reduced_chol.solve(&rhs);
    let steps: Vec<V15> = factors
        .iter()
        .map(|(ds, _, _, uw, ug)| {
            let t = uw * &delta_b;
            V15::from_fn(|i, _| (ug[i] - t[i]) * ds[i])
        })
        .collect();
    let step_b = DVector::from_fn(nb, |i, _| delta_b[i] * db[i]);
    let cov = covariance.then(|| {
        let s_inv = reduced_chol.inverse();
        let sensors = factors
            .iter()
            .map(|(ds, chol, _, uw, _)| {
                let inner = chol.inverse() + {
                    let t = uw * &s_inv * uw.transpose();
                    M15::from_fn(|r, c| t[(r, c)])
                };
                M15::from_fn(|r, c| inner[(r, c)] * ds[r] * ds[c])
            })
            .collect();
        let b = DMatrix::from_fn(nb, nb, |r, c| s_inv[(r, c)] * db[r] * db[c]);
        (sensors, b)
    });
    Some((steps, step_b, cov))
}

/// Fits position, gain and offsets of every sensor and the runs' backgrounds at the given
/// `poses` (one per entry of each sensor's problem), from `start`.
pub(crate) fn solve_given_poses(
    sensors: &[RawSensor<'_>],
    strength_tm3: f64,
    poses: &[MagnetPose],
    start: Vec<SensorUnknowns>,
    runs: usize,
) -> Result<Solution, CalibrationError> {
    let mut x = start;
    let mut backgrounds = vec![Vector3::zeros(); runs.max(1)];
    let mut weights = vec![1.0; sensors.len()];
    let mut n = normal_equations(sensors, strength_tm3, poses, &x, &backgrounds, &weights);
    // Two passes: unweighted, then each sensor weighted by its residual variance (sensors
    // differ in noise, and the backgrounds' σ needs the readings' real scale).
    for pass in 0..2 {
        if pass == 1 {
            weights = sensors
                .iter()
                .zip(&n.costs)
                .map(|(s, &c)| {
                    let dof = s.problem.residual_count().saturating_sub(15).max(1);
                    let var = (c / dof as f64).max(1e-12);
                    1.0 / var
                })
                .collect();
            n = normal_equations(sensors, strength_tm3, poses, &x, &backgrounds, &weights);
        }
        let mut lambda = 1e-3;
        for _ in 0..MAX_ITERATIONS {
            let Some((steps, step_b, _)) = solve(&n, lambda, false) else {
                lambda *= 10.0;
                if lambda > 1e12 {
                    break;
                }
                continue;
            };
            let trial: Vec<SensorUnknowns> = x
                .iter()
                .zip(&steps)
                .map(|(u, d)| unpack(&(pack(u) + d)))
                .collect();
            let mut trial_b = backgrounds.clone();
            for r in 1..trial_b.len() {
                for c in 0..3 {
                    trial_b[r][c] += step_b[3 * (r - 1) + c];
                }
            }
            let t = normal_equations(sensors, strength_tm3, poses, &trial, &trial_b, &weights);
            if t.cost.is_finite() && t.cost <= n.cost {
                let decrease = n.cost - t.cost;
                (x, backgrounds, n) = (trial, trial_b, t);
                lambda = (lambda * 0.1).max(1e-12);
                if decrease <= 1e-12 * n.cost.max(f64::MIN_POSITIVE) {
                    break;
                }
            } else {
                lambda *= 10.0;
                if lambda > 1e12 {
                    break;
                }
            }
        }
    }
    let Some((_, _, Some((cov_s, cov_b)))) = solve(&n, 0.0, true) else {
        return Err(CalibrationError::Unusable(
            "the offsets cannot be estimated from these poses: the normal equations are \
             singular (too few poses, or poses that do not tell an offset from a gain)"
                .into(),
        ));
    };
    let offset_std_counts = cov_s
        .iter()
        .map(|c| Vector3::from_fn(|a, _| c[(12 + a, 12 + a)].max(0.0).sqrt()))
        .collect();
    let sensor_std = cov_s
        .iter()
        .map(|c| {
            let sd = V15::from_fn(|i, _| c[(i, i)].max(0.0).sqrt());
            Some(ParameterStd {
                position_m: Vector3::new(sd[0], sd[1], sd[2]),
                gain_counts_per_tesla: Matrix3::from_fn(|r, c| sd[3 + 3 * r + c]),
            })
        })
        .collect();
    let background_std_t = (0..backgrounds.len())
        .map(|r| {
            if r == 0 {
                Vector3::zeros()
            } else {
                Vector3::from_fn(|c, _| {
                    let i = 3 * (r - 1) + c;
                    cov_b[(i, i)].max(0.0).sqrt()
                })
            }
        })
        .collect();
    Ok(Solution {
        sensors: x,
        backgrounds_t: backgrounds,
        offset_std_counts,
        sensor_std,
        background_std_t,
    })
}

/// The raw readings of each problem: its signal plus the offsets `input` subtracted.
pub(crate) fn raw_sensors<'a>(
    input: &super::CalibrationInput,
    problems: &'a [SensorProblem],
) -> Vec<RawSensor<'a>> {
    let used = input.used_pose_indices();
    problems
        .iter()
        .map(|problem| {
            let i = problem.index;
            let raw_counts = used
                .iter()
                .zip(&problem.signal_counts)
                .map(|(&p, v)| {
                    let o = input.pose_offsets(p);
                    v + Vector3::from_fn(|a, _| o[3 * i + a])
                })
                .collect();
            let runs = used.iter().map(|&p| input.offsets.run_of(p)).collect();
            RawSensor {
                problem,
                raw_counts,
                runs,
            }
        })
        .collect()
}

/// Each used pose's offsets under `solution`: `o + G · b_run` per channel, every channel of the
/// rig (sensors not solved keep `fallback`).
pub(crate) fn pose_offsets(
    input: &super::CalibrationInput,
    problems: &[SensorProblem],
    solution: &Solution,
    fallback: &[f64],
) -> Vec<Vec<f64>> {
    (0..input.poses.len())
        .map(|p| {
            let run = input.offsets.run_of(p);
            let b = solution.backgrounds_t[run.min(solution.backgrounds_t.len() - 1)];
            let mut o = fallback.to_vec();
            for (problem, s) in problems.iter().zip(&solution.sensors) {
                let v = s.offset_counts + s.gain * b;
                for a in 0..3 {
                    o[3 * problem.index + a] = v[a];
                }
            }
            o
        })
        .collect()
}

/// A fit that estimates the offsets (`input.offsets.estimate` is `Some`): the joint method
/// solves them with the sensors at the nominal poses; the bundle method alternates that solve
/// with the bundle adjustment at its refined poses. The paper's scheme is refused.
pub(crate) fn fit(
    input: &super::CalibrationInput,
    problems: &[SensorProblem],
    options: &super::FitOptions,
    progress: &mut dyn FnMut(&super::FitProgress<'_>) -> std::ops::ControlFlow<()>,
) -> Result<super::CalibrationResult, CalibrationError> {
    use super::Method;
    let reason = input.offsets.estimate.unwrap_or(EstimateReason::Asked);
    if options.method == Method::Paper {
        return Err(CalibrationError::Invalid {
            field: "offsets".into(),
            message: "the paper's method takes the offsets from the baselines and cannot \
                      estimate them; fit with the joint or bundle method, or give baselines"
                .into(),
        });
    }
    let counts_per_tesla = input.nominal.readout.counts_per_tesla();
    let raw = raw_sensors(input, problems);
    let used = input.used_pose_indices();
    let nominal_poses: Vec<MagnetPose> = used.iter().map(|&p| input.poses[p].pose).collect();
    let runs = input.offsets.run_labels.len().max(1);
    let start: Vec<SensorUnknowns> = problems
        .iter()
        .map(|p| SensorUnknowns {
            position_m: p.nominal_position_m,
            gain: p.axes * counts_per_tesla,
            offset_counts: Vector3::from_fn(|a, _| input.baseline_counts[3 * p.index + a]),
        })
        .collect();
    let strength = physics::dipole_strength_tm3(input.moment_am2);
    let mut solution = solve_given_poses(&raw, strength, &nominal_poses, start, runs)?;
    // At the nominal poses the fixture's placement error is part of the residual variance:
    // the backgrounds' σ from there counts it, which σ given the refined poses does not.
    let at_nominal_background_std_t = solution.background_std_t.clone();
    // The same input with the offsets fixed at `solution`'s: what the solvers fit.
    let fixed_at = |solution: &Solution| {
        let mut fixed = input.clone();
        fixed.offsets.estimate = None;
        fixed.drift = None;
        for (problem, s) in problems.iter().zip(&solution.sensors) {
            for a in 0..3 {
                fixed.baseline_counts[3 * problem.index + a] = s.offset_counts[a];
            }
        }
        let offsets = pose_offsets(input, problems, solution, &fixed.baseline_counts);
        for (pose, o) in fixed.poses.iter_mut().zip(offsets) {
            pose.offset_counts = Some(o);
        }
        fixed
    };
    let (mut result, sigma, rounds, converged) = match options.method {
        Method::Bundle => {
            let mut rounds = 0;
            loop {
                let fixed = fixed_at(&solution);
                let result =
                    super::fit_problems(&fixed, &fixed.sensor_problems(), options, progress)?;
                rounds += 1;
                let refined: Vec<MagnetPose> = used
                    .iter()
                    .map(|&p| {
                        result
                            .refined_poses
                            .iter()
                            .find(|r| r.index == p)
                            .map_or(input.poses[p].pose, |r| r.pose)
                    })
                    .collect();
                let start: Vec<SensorUnknowns> = problems
                    .iter()
                    .zip(&solution.sensors)
                    .map(|(p, s)| {
                        let fitted = &result.sensors[p.index];
                        SensorUnknowns {
                            position_m: fitted.position_m,
                            gain: fitted.gain_counts_per_tesla,
                            offset_counts: s.offset_counts,
                        }
                    })
                    .collect();
                let strength = physics::dipole_strength_tm3(result.moment_am2);
                let next = solve_given_poses(&raw, strength, &refined, start, runs)?;
                let moved = solution
                    .sensors
                    .iter()
                    .zip(&next.sensors)
                    .zip(&next.offset_std_counts)
                    .flat_map(|((a, b), sd)| {
                        (0..3).map(move |k| {
                            (a.offset_counts[k] - b.offset_counts[k]).abs() / sd[k].max(1e-12)
                        })
                    })
                    .fold(0.0, f64::max);
                if moved < CONVERGED_SIGMA || rounds >= MAX_ROUNDS {
                    // The values the last bundle run used; their σ given its poses, but a
                    // run's background trades off against the placement of the run's poses
                    // (measured: 35 σ off given the poses, 1.2 σ with the placement
                    // counted), so its σ is the larger of the two.
                    let mut next = next;
                    for (sd, at_nominal) in next
                        .background_std_t
                        .iter_mut()
                        .zip(&at_nominal_background_std_t)
                    {
                        *sd = sd.sup(at_nominal);
                    }
                    break (result, next, rounds, moved < CONVERGED_SIGMA);
                }
                solution = next;
            }
        }
        _ => {
            let fixed = fixed_at(&solution);
            let mut result =
                super::fit_problems(&fixed, &fixed.sensor_problems(), options, progress)?;
            // The sensors' σ with the offsets marginalised, not held.
            for (p, sd) in problems.iter().zip(&solution.sensor_std) {
                result.sensors[p.index].std = *sd;
            }
            let sigma = solution.clone();
            (result, sigma, 0, true)
        }
    };
    let values = &solution;
    let mut std_counts = vec![None; input.channel_count()];
    for (p, sd) in problems.iter().zip(&sigma.offset_std_counts) {
        for a in (0..3).filter(|&a| p.used[a]) {
            std_counts[3 * p.index + a] = Some(sd[a]);
        }
    }
    let backgrounds = if input.offsets.run_labels.len() > 1 {
        input
            .offsets
            .run_labels
            .iter()
            .enumerate()
            .map(|(r, label)| RunBackground {
                label: label.clone(),
                field_t: values.backgrounds_t[r],
                std_t: sigma.background_std_t[r],
            })
            .collect()
    } else {
        Vec::new()
    };
    result.offsets = Some(OffsetEstimate {
        reason,
        offset_counts: result
            .sensors
            .iter()
            .flat_map(|s| s.offset_counts.iter().copied())
            .collect(),
        std_counts,
        counts_per_ut: counts_per_tesla * 1e-6,
        backgrounds,
        rounds,
        converged,
    });
    Ok(result)
}

impl OffsetsPlan {
    /// Checks the runs against `poses` poses.
    pub(crate) fn check(&self, poses: usize) -> Result<(), CalibrationError> {
        let invalid = |message: String| CalibrationError::Invalid {
            field: "offsets.pose_runs".into(),
            message,
        };
        if !self.pose_runs.is_empty() && self.pose_runs.len() != poses {
            return Err(invalid(format!(
                "has {} entries for {poses} poses",
                self.pose_runs.len()
            )));
        }
        if let Some(r) = self.pose_runs.iter().find(|&&r| r >= self.run_labels.len()) {
            return Err(invalid(format!(
                "run {r} is out of range ({} runs)",
                self.run_labels.len()
            )));
        }
        Ok(())
    }
}

impl super::CalibrationInput {
    /// Marks each pose's run from the captures' `run` column (`runs`: one label per capture
    /// of `captures`, as [`crate::captures::read_run_column`] gives). Runs matter only when the
    /// offsets are estimated: each run after the first gets a background of its own. A pose
    /// row without a label is refused naming its row.
    pub fn set_runs(
        &mut self,
        captures: &crate::captures::CaptureSet,
        runs: &[Option<String>],
    ) -> Result<(), CalibrationError> {
        use crate::protocol::StepKind;
        if runs.len() != captures.captures.len() {
            return Err(CalibrationError::Invalid {
                field: "run".into(),
                message: format!(
                    "{} run labels for {} captures",
                    runs.len(),
                    captures.captures.len()
                ),
            });
        }
        let mut labels: Vec<String> = Vec::new();
        let mut pose_runs = Vec::new();
        for (row, (c, run)) in captures.captures.iter().zip(runs).enumerate() {
            if c.kind != StepKind::Pose {
                continue;
            }
            let Some(label) = run.as_deref().filter(|l| !l.is_empty()) else {
                return Err(CalibrationError::CaptureRow {
                    row: row + 1,
                    kind: c.kind.as_str(),
                    message: "the `run` column is empty (mark every pose's run, or none)".into(),
                });
            };
            let index = match labels.iter().position(|l| l == label) {
                Some(i) => i,
                None => {
                    labels.push(label.to_string());
                    labels.len() - 1
                }
            };
            pose_runs.push(index);
        }
        if pose_runs.len() != self.poses.len() {
            return Err(CalibrationError::Invalid {
                field: "run".into(),
                message: format!(
                    "{} pose rows for {} poses of the input",
                    pose_runs.len(),
                    self.poses.len()
                ),
            });
        }
        self.offsets.pose_runs = pose_runs;
        self.offsets.run_labels = labels;
        self.offsets.check(self.poses.len())
    }
}

//! The joint fit: per sensor one Levenberg–Marquardt over position (3) and the gain rows of the
//! used channels (3 each), started at the nominal values.
//!
//! Sensors are independent once the poses are given, so each fit is small (≤ 12 parameters,
//! ≤ 3 residuals per pose). The gain enters linearly, so LM converges in a few steps. The LM
//! works on the 12×12 normal equations (Marquardt's diagonal scaling), which is several times
//! faster than a QR of the 297×12 Jacobian and just as accurate at this conditioning once the
//! columns are scaled. Rows of excluded channels keep their start value.

use std::ops::ControlFlow;

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use super::{
    CalibrationError, FitProgress, IterationRecord, Method, ParameterStd, SensorFit, SensorParams,
    SensorProblem, rms,
};

type Params = SVector<f64, 12>;
type Normal = SMatrix<f64, 12, 12>;

/// Iteration cap per sensor; a sensor converges in well under ten accepted steps.
pub(crate) const MAX_ITERATIONS: usize = 100;

/// One accepted LM iterate of one sensor.
#[derive(Debug, Clone, Copy)]
struct Snapshot {
    position_m: Vector3<f64>,
    gain: Matrix3<f64>,
    cost: f64,
}

/// Parameters: position (3), then the gain's rows (3 × 3).
fn pack(position_m: &Vector3<f64>, gain: &Matrix3<f64>) -> Params {
    Params::from_fn(|i, _| {
        if i < 3 {
            position_m[i]
        } else {
            gain[((i - 3) / 3, (i - 3) % 3)]
        }
    })
}

fn unpack(x: &Params) -> (Vector3<f64>, Matrix3<f64>) {
    (
        Vector3::new(x[0], x[1], x[2]),
        Matrix3::from_fn(|r, c| x[3 + 3 * r + c]),
    )
}

/// Gauss–Newton normal equations `JᵀJ`, `Jᵀr` and the cost at `x` (residual = model − data).
///
/// A reading of channel `a` depends on the position (3) and on row `a` of the gain only, with
/// `∂r/∂G_a = B`: so `JᵀJ` is summed in its blocks (position², position × row `a`, and
/// `B Bᵀ` for row `a`) instead of as a dense 12 × 12 outer product per reading, a sixth of
/// the work.
fn normal_equations(
    problem: &SensorProblem,
    strength_tm3: f64,
    x: &Params,
) -> (Normal, Params, f64) {
    let (position_m, gain) = unpack(x);
    let mut position_block = Matrix3::<f64>::zeros();
    // Per channel a: Σ B ∂r/∂positionᵀ (rows: gain row a, columns: position) and Σ B Bᵀ.
    let mut cross = [Matrix3::<f64>::zeros(); 3];
    let mut field_blocks = [Matrix3::<f64>::zeros(); 3];
    let mut jtr = Params::zeros();
    let mut cost = 0.0;
    let readings = problem.poses.iter().zip(&problem.signal_counts);
    for ((pose, v), valid) in readings.zip(&problem.valid) {
        let fj = problem.field_with_jacobians(strength_tm3, pose, &position_m);
        let b = fj.field_t;
        let predicted = gain * b;
        let d_position = gain * fj.d_field_d_point;
        let outer = b * b.transpose();
        for a in (0..3).filter(|&a| valid[a]) {
            let r = predicted[a] - v[a];
            let dp = d_position.row(a).transpose();
            position_block += dp * dp.transpose();
            cross[a] += b * dp.transpose();
            field_blocks[a] += outer;
            for k in 0..3 {
                jtr[k] += r * dp[k];
                jtr[3 + 3 * a + k] += r * b[k];
            }
            cost += r * r;
        }
    }
    let mut jtj = Normal::zeros();
    jtj.fixed_view_mut::<3, 3>(0, 0).copy_from(&position_block);
    for a in 0..3 {
        let at = 3 + 3 * a;
        jtj.fixed_view_mut::<3, 3>(at, 0).copy_from(&cross[a]);
        jtj.fixed_view_mut::<3, 3>(0, at)
            .copy_from(&cross[a].transpose());
        jtj.fixed_view_mut::<3, 3>(at, at)
            .copy_from(&field_blocks[a]);
    }
    (jtj, jtr, cost)
}

/// Solves `(JᵀJ + λ·diag(JᵀJ)) δ = −Jᵀr` in Jacobi-scaled form; parameters without any data
/// (rows of excluded channels) get δ = 0.
fn damped_step(jtj: &Normal, jtr: &Params, lambda: f64) -> Option<Params> {
    let d = Params::from_fn(|i, _| {
        let v = jtj[(i, i)];
        if v > 0.0 { 1.0 / v.sqrt() } else { 0.0 }
    });
    let mut a = Normal::from_fn(|r, c| jtj[(r, c)] * d[r] * d[c]);
    for i in 0..12 {
        a[(i, i)] = if d[i] > 0.0 { 1.0 + lambda } else { 1.0 };
    }
    let b = -jtr.component_mul(&d);
    let y = a.cholesky()?.solve(&b);
    Some(y.component_mul(&d))
}

/// 1-σ uncertainties from `σ̂² (JᵀJ)⁻¹`, σ̂² the residual variance.
fn parameter_std(
    jtj: &Normal,
    cost: f64,
    residual_count: usize,
    used: [bool; 3],
) -> Option<ParameterStd> {
    let free: Vec<usize> = (0..12).filter(|&i| i < 3 || used[(i - 3) / 3]).collect();
    let dof = residual_count.checked_sub(free.len()).filter(|&d| d > 0)?;
    let sigma2 = cost / dof as f64;
    let sub = nalgebra::DMatrix::from_fn(free.len(), free.len(), |r, c| jtj[(free[r], free[c])]);
    let cov = sub.try_inverse()?;
    let mut sd = Params::zeros();
    for (k, &i) in free.iter().enumerate() {
        sd[i] = (cov[(k, k)].max(0.0) * sigma2).sqrt();
    }
    let (position_m, gain_counts_per_tesla) = unpack(&sd);
    Some(ParameterStd {
        position_m,
        gain_counts_per_tesla,
    })
}

/// Fits one sensor by LM from `gain` and its nominal position; returns the fit and its iterates.
fn fit_sensor(
    problem: &SensorProblem,
    strength_tm3: f64,
    gain: Matrix3<f64>,
) -> (SensorFit, Vec<Snapshot>) {
    let mut x = pack(&problem.nominal_position_m, &gain);
    let (mut jtj, mut jtr, mut cost) = normal_equations(problem, strength_tm3, &x);
    let snapshot = |x: &Params, cost: f64| {
        let (position_m, gain) = unpack(x);
        Snapshot {
            position_m,
            gain,
            cost,
        }
    };
    let mut snapshots = vec![snapshot(&x, cost)];
    let mut lambda = 1e-3;
    for _ in 0..MAX_ITERATIONS {
        let Some(step) = damped_step(&jtj, &jtr, lambda) else {
            lambda *= 10.0;
            continue;
        };
        let trial = x + step;
        let (t_jtj, t_jtr, t_cost) = normal_equations(problem, strength_tm3, &trial);
        if t_cost.is_finite() && t_cost <= cost {
            let decrease = cost - t_cost;
            x = trial;
            (jtj, jtr, cost) = (t_jtj, t_jtr, t_cost);
            snapshots.push(snapshot(&x, cost));
            lambda = (lambda * 0.1).max(1e-12);
            if decrease <= 1e-12 * cost.max(f64::MIN_POSITIVE) {
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e12 {
                break;
            }
        }
    }
    let (position_m, gain) = unpack(&x);
    let residual_count = problem.residual_count();
    (
        SensorFit {
            index: problem.index,
            position_m,
            gain,
            cost,
            residual_count,
            std: parameter_std(&jtj, cost, residual_count, problem.used),
        },
        snapshots,
    )
}

/// The nominal gain matrix of a sensor: its axes times the chain's counts per tesla.
pub(crate) fn nominal_gain(problem: &SensorProblem, counts_per_tesla: f64) -> Matrix3<f64> {
    problem.axes * counts_per_tesla
}

pub(crate) fn fit(
    problems: &[SensorProblem],
    strength_tm3: f64,
    counts_per_tesla: f64,
    progress: &mut dyn FnMut(&FitProgress<'_>) -> ControlFlow<()>,
) -> Result<(Vec<SensorFit>, Vec<IterationRecord>), CalibrationError> {
    let mut fits = Vec::with_capacity(problems.len());
    let mut iterates = Vec::with_capacity(problems.len());
    let mut cost = 0.0;
    let mut count = 0;
    let mut records = Vec::new();
    for (done, problem) in problems.iter().enumerate() {
        let (fit, snapshots) = fit_sensor(
            problem,
            strength_tm3,
            nominal_gain(problem, counts_per_tesla),
        );
        cost += fit.cost;
        count += fit.residual_count;
        fits.push(fit);
        iterates.push(snapshots);
        if done + 1 == problems.len() {
            records = history(problems, &iterates);
        }
        let report = FitProgress {
            method: Method::Joint,
            iteration: done + 1,
            total: problems.len(),
            cost,
            rms_counts: rms(cost, count),
            new_records: &records,
        };
        if progress(&report).is_break() {
            return Err(CalibrationError::Cancelled);
        }
    }
    Ok((fits, records))
}

/// Aligns the per-sensor iterates: record `i` holds every sensor's `i`-th iterate (or its last).
fn history(problems: &[SensorProblem], iterates: &[Vec<Snapshot>]) -> Vec<IterationRecord> {
    let len = iterates.iter().map(Vec::len).max().unwrap_or(0);
    (0..len)
        .map(|i| {
            let mut total_cost = 0.0;
            let sensors = problems
                .iter()
                .zip(iterates)
                .map(|(p, its)| {
                    let s = its[i.min(its.len() - 1)];
                    total_cost += s.cost;
                    SensorParams::from_gain(&p.axes, s.position_m, &s.gain)
                })
                .collect();
            IterationRecord {
                iteration: i,
                total_cost,
                sensors,
                sensor_indices: problems.iter().map(|p| p.index).collect(),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::super::test_support::*;
    use super::super::*;
    use crate::rig::Rig;

    #[test]
    fn joint_fit_recovers_truth_on_clean_poses() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 11);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 12);
        let input = CalibrationInput::from_captures(&rig, &set).unwrap();
        let mut calls = 0;
        let result = calibrate(&input, &FitOptions::with_method(Method::Joint), &mut |p| {
            calls += 1;
            assert!(p.iteration <= p.total && p.cost.is_finite());
            ControlFlow::Continue(())
        })
        .unwrap();
        assert_eq!(calls, 32);
        let (pos, gain) = worst_errors(&result, &truth);
        assert!(pos < 0.5e-3, "worst position error {pos} m");
        assert!(gain < 0.005, "worst relative gain error {gain}");
        // 1.5 counts per frame, 100 frames per pose: the residual RMS is near 0.15 counts.
        let rms = result.rms_counts();
        assert!(rms > 0.1 && rms < 0.25, "rms {rms}");
        assert!(result.history.len() >= 2);
        let first = &result.history[0];
        let last = result.history.last().unwrap();
        assert!(last.total_cost < 1e-2 * first.total_cost);
        assert!((last.total_cost - result.total_cost).abs() < 1e-9 * result.total_cost);
        // The reported uncertainties match the actual errors in size.
        let mut z2 = 0.0;
        for (s, t) in result.sensors.iter().zip(&truth.sensors) {
            let sd = s.std.expect("joint gives uncertainties");
            z2 += (s.position_m - t.position_m)
                .component_div(&sd.position_m)
                .norm_squared();
        }
        let z_rms = (z2 / 96.0).sqrt();
        assert!(
            z_rms > 0.5 && z_rms < 2.0,
            "normalised position error rms {z_rms}"
        );
        // The history starts at the nominal values.
        let c = rig.readout.counts_per_tesla();
        assert!((first.sensors[0].k - Vector3::repeat(c)).norm() < 1e-6 * c);
    }

    #[test]
    fn cancelling_stops_the_fit() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 2);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 3);
        let input = CalibrationInput::from_captures(&rig, &set).unwrap();
        let mut calls = 0;
        let err = calibrate(&input, &FitOptions::with_method(Method::Joint), &mut |_| {
            calls += 1;
            if calls == 3 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .unwrap_err();
        assert!(matches!(err, CalibrationError::Cancelled));
        assert_eq!(calls, 3);
    }

    #[test]
    fn excluded_sensor_and_channel_are_respected() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 5);
        let mut set = synthetic_captures(&rig, &truth, 1.5, 0.0, 6);
        // Channel 7 (sensor 3, y) is stuck: a constant value in every capture.
        for c in &mut set.captures {
            c.mean_counts[7] = 40000.0;
        }
        let mut input = CalibrationInput::from_captures(&rig, &set).unwrap();
        input.excluded_channels = vec![7];
        input.excluded_sensors = vec![10];
        let result = calibrate(&input, &FitOptions::with_method(Method::Joint), &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap();
        let s10 = &result.sensors[9];
        assert!(!s10.fitted);
        assert_eq!(s10.position_m, rig.sensors[9].position_m);
        assert!(
            result.excluded_channels == vec![7, 27, 28, 29],
            "{:?}",
            result.excluded_channels
        );
        let (pos, _) = worst_errors(&result, &truth);
        assert!(pos < 0.5e-3, "worst position error {pos} m");
        // Sensor 3's used rows are still right.
        let g = result.sensors[2].gain_counts_per_tesla;
        let t = truth.sensors[2].gain_counts_per_tesla;
        for r in [0, 2] {
            assert!((g.row(r) - t.row(r)).norm() < 0.005 * t.row(r).norm());
        }
        assert_eq!(result.history[0].sensors.len(), 31);
        let model = result.array_model();
        assert!(!model.is_channel_used(7) && !model.is_channel_used(28));
    }
}

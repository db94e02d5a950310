//! The paper's alternating scheme (SPEC §6, paper §3.1–3.4, fig. 11), per sensor:
//!
//! 1. `k` in closed form, `k_j = Σ V_j B'_j / Σ B'_j²` with `B' = M⁻¹ B` (eqs. 10–13);
//! 2. position by Levenberg–Marquardt on `Σ |V' − G · B(position)|²` (eq. 14);
//! 3. `M` by linear least squares, `M = (B Ṽᵀ)(Ṽ Ṽᵀ)⁻¹` with `Ṽ = V / k` (eqs. 15–18);
//!
//! then the module's normalisation (rows of `M⁻¹` unit length) is re-applied, which leaves the
//! model and the next iterate unchanged (it is a gauge) but keeps `k` and `M` comparable across
//! iterations. `V = Aᵀ V'` are the counts rotated into world axes by the nominal axes `A`.
//!
//! The world rotation mixes a sensor's channels, so an excluded channel cannot just be dropped
//! from steps 1 and 3: its value is imputed from the current model at the start of every
//! iteration (an EM step; at the fixed point the imputed channel contributes no residual).

use std::ops::ControlFlow;

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DVector, Dyn, Matrix3, OMatrix, Owned, U3, Vector3};

use super::{
    CalibrationError, FitProgress, IterationRecord, Method, SensorFit, SensorParams, SensorProblem,
    rms,
};

#[derive(Debug, Clone, Copy)]
struct State {
    position_m: Vector3<f64>,
    k: Vector3<f64>,
    /// M⁻¹, rows of unit length.
    m_inv: Matrix3<f64>,
}

impl State {
    fn gain(&self, axes: &Matrix3<f64>) -> Matrix3<f64> {
        axes * Matrix3::from_diagonal(&self.k) * self.m_inv
    }

    fn params(&self) -> SensorParams {
        SensorParams {
            k: self.k,
            position_m: self.position_m,
            m: self.m_inv.try_inverse().unwrap_or_else(Matrix3::identity),
        }
    }

    /// Re-applies the normalisation to `W = diag(k) M⁻¹`.
    fn normalise(&mut self) {
        let w = Matrix3::from_diagonal(&self.k) * self.m_inv;
        for i in 0..3 {
            let norm = w.row(i).norm();
            if norm > 0.0 && norm.is_finite() {
                self.k[i] = norm;
                self.m_inv.set_row(i, &(w.row(i) / norm));
            }
        }
    }
}

/// Step 2: the position of one sensor with its gain held fixed.
struct PositionProblem<'a> {
    problem: &'a SensorProblem,
    strength_tm3: f64,
    gain: Matrix3<f64>,
    channels: Vec<usize>,
    position_m: Vector3<f64>,
}

impl LeastSquaresProblem<f64, Dyn, U3> for PositionProblem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, U3>;
    type ParameterStorage = Owned<f64, U3>;

    fn set_params(&mut self, x: &Vector3<f64>) {
        self.position_m = *x;
    }

    fn params(&self) -> Vector3<f64> {
        self.position_m
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        let nc = self.channels.len();
        let mut r = DVector::zeros(nc * self.problem.poses.len());
        let readings = self.problem.poses.iter().zip(&self.problem.signal_counts);
        for (p, ((pose, v), valid)) in readings.zip(&self.problem.valid).enumerate() {
            let predicted = self.gain
                * self
                    .problem
                    .field_t(self.strength_tm3, pose, &self.position_m);
            for (c, &a) in self.channels.iter().enumerate() {
                if valid[a] {
                    r[p * nc + c] = predicted[a] - v[a];
                }
            }
        }
        Some(r)
    }

    fn jacobian(&self) -> Option<OMatrix<f64, Dyn, U3>> {
        let nc = self.channels.len();
        let mut j = OMatrix::<f64, Dyn, U3>::zeros(nc * self.problem.poses.len());
        for (p, pose) in self.problem.poses.iter().enumerate() {
            let fj = self
                .problem
                .field_with_jacobians(self.strength_tm3, pose, &self.position_m);
            let d = self.gain * fj.d_field_d_point;
            let valid = &self.problem.valid[p];
            for (c, &a) in self.channels.iter().enumerate().filter(|(_, a)| valid[**a]) {
                for k in 0..3 {
                    j[(p * nc + c, k)] = d[(a, k)];
                }
            }
        }
        Some(j)
    }
}

/// One iteration of the scheme for one sensor.
fn iterate(
    problem: &SensorProblem,
    strength_tm3: f64,
    state: &mut State,
    lm: &LevenbergMarquardt<f64>,
) {
    let axes = &problem.axes;
    // Counts in world axes, with excluded channels imputed from the current model.
    let gain = state.gain(axes);
    let world_counts: Vec<Vector3<f64>> = problem
        .poses
        .iter()
        .zip(&problem.signal_counts)
        .zip(&problem.valid)
        .map(|((pose, v), valid)| {
            let mut v = *v;
            if valid.contains(&false) {
                let predicted = gain * problem.field_t(strength_tm3, pose, &state.position_m);
                for a in (0..3).filter(|&a| !valid[a]) {
                    v[a] = predicted[a];
                }
            }
            axes.transpose() * v
        })
        .collect();

    // 1. Sensitivities, closed form.
    let mut num = Vector3::zeros();
    let mut den = Vector3::zeros();
    for (pose, v) in problem.poses.iter().zip(&world_counts) {
        let b_corrected = state.m_inv * problem.field_t(strength_tm3, pose, &state.position_m);
        num += v.component_mul(&b_corrected);
        den += b_corrected.component_mul(&b_corrected);
    }
    for j in 0..3 {
        if den[j] > 0.0 {
            state.k[j] = num[j] / den[j];
        }
    }

    // 2. Position by LM with the gain held.
    let position = PositionProblem {
        problem,
        strength_tm3,
        gain: state.gain(axes),
        channels: (0..3).filter(|&a| problem.used[a]).collect(),
        position_m: state.position_m,
    };
    let (solved, report) = lm.minimize(position);
    if solved.position_m.iter().all(|v| v.is_finite()) && report.objective_function.is_finite() {
        state.position_m = solved.position_m;
    }

    // 3. M by linear least squares in field space.
    let mut b_vt = Matrix3::zeros();
    let mut v_vt = Matrix3::zeros();
    for (pose, v) in problem.poses.iter().zip(&world_counts) {
        let b = problem.field_t(strength_tm3, pose, &state.position_m);
        let v_scaled = v.component_div(&state.k);
        b_vt += b * v_scaled.transpose();
        v_vt += v_scaled * v_scaled.transpose();
    }
    if let Some(inv) = v_vt.try_inverse() {
        let m = b_vt * inv;
        if let Some(m_inv) = m.try_inverse() {
            state.m_inv = m_inv;
        }
    }
    state.normalise();
}

pub(crate) fn fit(
    problems: &[SensorProblem],
    strength_tm3: f64,
    counts_per_tesla: f64,
    iterations: usize,
    progress: &mut dyn FnMut(&FitProgress<'_>) -> ControlFlow<()>,
) -> Result<(Vec<SensorFit>, Vec<IterationRecord>), CalibrationError> {
    // Each outer iteration only nudges the position: a short LM is enough.
    let lm = LevenbergMarquardt::new()
        .with_ftol(1e-10)
        .with_xtol(1e-10)
        .with_patience(10);
    let mut states: Vec<State> = problems
        .iter()
        .map(|p| State {
            position_m: p.nominal_position_m,
            k: Vector3::repeat(counts_per_tesla),
            m_inv: Matrix3::identity(),
        })
        .collect();
    let residual_count: usize = problems.iter().map(SensorProblem::residual_count).sum();
    let cost_of = |states: &[State]| -> Vec<f64> {
        problems
            .iter()
            .zip(states)
            .map(|(p, s)| p.cost(strength_tm3, &s.position_m, &s.gain(&p.axes)))
            .collect()
    };
    let record = |iteration: usize, states: &[State], costs: &[f64]| IterationRecord {
        iteration,
        total_cost: costs.iter().sum(),
        sensors: states.iter().map(State::params).collect(),
        sensor_indices: problems.iter().map(|p| p.index).collect(),
    };
    let mut costs = cost_of(&states);
    // Grown as the iterations run: `iterations` comes from the user (no allocation from it).
    let mut history = Vec::new();
    history.push(record(0, &states, &costs));
    for iteration in 1..=iterations {
        for (problem, state) in problems.iter().zip(states.iter_mut()) {
            iterate(problem, strength_tm3, state, &lm);
        }
        costs = cost_of(&states);
        let total_cost = costs.iter().sum::<f64>();
        history.push(record(iteration, &states, &costs));
        // The first report also carries the starting point (record 0).
        let new_records = &history[if iteration == 1 { 0 } else { iteration }..];
        let report = FitProgress {
            method: Method::Paper,
            iteration,
            total: iterations,
            cost: total_cost,
            rms_counts: rms(total_cost, residual_count),
            new_records,
        };
        if progress(&report).is_break() {
            return Err(CalibrationError::Cancelled);
        }
    }
    let fits = problems
        .iter()
        .zip(&states)
        .zip(&costs)
        .map(|((p, s), &cost)| SensorFit {
            index: p.index,
            position_m: s.position_m,
            gain: s.gain(&p.axes),
            cost,
            residual_count: p.residual_count(),
            std: None,
        })
        .collect();
    Ok((fits, history))
}

#[cfg(test)]
mod tests {
    use super::super::test_support::*;
    use super::super::*;
    use crate::rig::Rig;

    #[test]
    fn paper_method_approaches_the_joint_fit() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 21);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 22);
        let input = CalibrationInput::from_captures(&rig, &set).unwrap();
        let mut calls = 0;
        let paper = calibrate(&input, &FitOptions::with_method(Method::Paper), &mut |p| {
            calls += 1;
            assert_eq!(p.total, 200);
            ControlFlow::Continue(())
        })
        .unwrap();
        assert_eq!(calls, 200);
        assert_eq!(paper.history.len(), 201);
        let joint = calibrate(&input, &FitOptions::with_method(Method::Joint), &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap();
        // The paper's M step minimises a field-space cost and converges slowly: near, not at, the optimum.
        assert!(paper.total_cost >= joint.total_cost * (1.0 - 1e-9));
        assert!(
            paper.total_cost < joint.total_cost * 1.01,
            "paper {} joint {}",
            paper.total_cost,
            joint.total_cost
        );
        let (pos, gain) = worst_errors(&paper, &truth);
        assert!(pos < 0.5e-3, "paper worst position error {pos} m");
        assert!(gain < 0.005, "paper worst gain error {gain}");
        // The cost falls over the iterations (the figures' data).
        assert!(paper.history[200].total_cost < 0.01 * paper.history[0].total_cost);
    }

    #[test]
    fn paper_method_cancels_and_handles_an_excluded_channel() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 8);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 9);
        let mut input = CalibrationInput::from_captures(&rig, &set).unwrap();
        input.excluded_channels = vec![4];
        let options = FitOptions {
            method: Method::Paper,
            iterations: 60,
            ..FitOptions::default()
        };
        let result = calibrate(&input, &options, &mut |_| ControlFlow::Continue(())).unwrap();
        assert!(result.sensors.iter().all(|s| s.residual_rms_counts < 5.0));
        let err = calibrate(&input, &options, &mut |p| {
            if p.iteration == 5 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .unwrap_err();
        assert!(matches!(err, CalibrationError::Cancelled));
    }
}

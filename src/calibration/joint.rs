//! The joint fit: per sensor one Levenberg–Marquardt over position (3) and the gain rows of the
//! used channels (3 each), started at the nominal values.
//!
//! Sensors are independent once the poses are given, so each fit is small (≤ 12 parameters,
//! ≤ 3 residuals per pose). The gain enters linearly, so LM converges in a few steps.

use std::cell::RefCell;
use std::ops::ControlFlow;

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Dyn, Matrix3, Owned, Vector3};

use super::{
    CalibrationError, FitProgress, IterationRecord, Method, SensorFit, SensorParams, SensorProblem,
    rms,
};
use crate::physics;

/// One accepted LM iterate of one sensor.
#[derive(Debug, Clone, Copy)]
struct Snapshot {
    position_m: Vector3<f64>,
    gain: Matrix3<f64>,
    cost: f64,
}

struct JointProblem<'a> {
    problem: &'a SensorProblem,
    strength_tm3: f64,
    /// Used channels, in order.
    channels: Vec<usize>,
    position_m: Vector3<f64>,
    gain: Matrix3<f64>,
    /// Field and ∂B/∂P at every pose for the current position.
    fields: Vec<(Vector3<f64>, Matrix3<f64>)>,
    residuals: DVector<f64>,
    snapshots: RefCell<Vec<Snapshot>>,
}

impl<'a> JointProblem<'a> {
    fn new(problem: &'a SensorProblem, strength_tm3: f64, gain: Matrix3<f64>) -> Self {
        let channels: Vec<usize> = (0..3).filter(|&a| problem.used[a]).collect();
        let mut p = JointProblem {
            problem,
            strength_tm3,
            residuals: DVector::zeros(channels.len() * problem.poses.len()),
            channels,
            position_m: problem.nominal_position_m,
            gain,
            fields: Vec::with_capacity(problem.poses.len()),
            snapshots: RefCell::new(Vec::new()),
        };
        p.update();
        p
    }

    fn update(&mut self) {
        self.fields.clear();
        let nc = self.channels.len();
        for (j, (pose, v)) in self
            .problem
            .poses
            .iter()
            .zip(&self.problem.signal_counts)
            .enumerate()
        {
            let fj = physics::field_with_jacobians(self.strength_tm3, pose, &self.position_m);
            let predicted = self.gain * fj.field_t;
            for (c, &a) in self.channels.iter().enumerate() {
                self.residuals[j * nc + c] = predicted[a] - v[a];
            }
            self.fields.push((fj.field_t, fj.d_field_d_point));
        }
    }

    fn cost(&self) -> f64 {
        self.residuals.norm_squared()
    }

    fn snapshot(&self) -> Snapshot {
        Snapshot {
            position_m: self.position_m,
            gain: self.gain,
            cost: self.cost(),
        }
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for JointProblem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.position_m = Vector3::new(x[0], x[1], x[2]);
        for (c, &a) in self.channels.iter().enumerate() {
            for col in 0..3 {
                self.gain[(a, col)] = x[3 + 3 * c + col];
            }
        }
        self.update();
    }

    fn params(&self) -> DVector<f64> {
        let mut x = DVector::zeros(3 + 3 * self.channels.len());
        x.fixed_rows_mut::<3>(0).copy_from(&self.position_m);
        for (c, &a) in self.channels.iter().enumerate() {
            for col in 0..3 {
                x[3 + 3 * c + col] = self.gain[(a, col)];
            }
        }
        x
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        Some(self.residuals.clone())
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        // LM asks for the Jacobian once per accepted step: that is the iteration history.
        self.snapshots.borrow_mut().push(self.snapshot());
        let nc = self.channels.len();
        let mut j = DMatrix::zeros(nc * self.fields.len(), 3 + 3 * nc);
        for (p, (b, db_dp)) in self.fields.iter().enumerate() {
            let d_pos = self.gain * db_dp;
            for (c, &a) in self.channels.iter().enumerate() {
                let row = p * nc + c;
                for k in 0..3 {
                    j[(row, k)] = d_pos[(a, k)];
                    j[(row, 3 + 3 * c + k)] = b[k];
                }
            }
        }
        Some(j)
    }
}

/// Fits one sensor from `gain` (and its nominal position); returns the fit and its iterates.
fn fit_sensor(
    problem: &SensorProblem,
    strength_tm3: f64,
    gain: Matrix3<f64>,
) -> (SensorFit, Vec<Snapshot>) {
    let lm = LevenbergMarquardt::new()
        .with_ftol(1e-12)
        .with_xtol(1e-12)
        .with_patience(50);
    let start = JointProblem::new(problem, strength_tm3, gain);
    let (solved, _report) = lm.minimize(start);
    let last = solved.snapshot();
    let mut snapshots = solved.snapshots.take();
    if snapshots
        .last()
        .is_none_or(|s| s.position_m != last.position_m || s.gain != last.gain)
    {
        snapshots.push(last);
    }
    (
        SensorFit {
            index: problem.index,
            position_m: last.position_m,
            gain: last.gain,
            cost: last.cost,
            residual_count: problem.residual_count(),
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
    progress: &mut dyn FnMut(&FitProgress) -> ControlFlow<()>,
) -> Result<(Vec<SensorFit>, Vec<IterationRecord>), CalibrationError> {
    let mut fits = Vec::with_capacity(problems.len());
    let mut iterates = Vec::with_capacity(problems.len());
    let mut cost = 0.0;
    let mut count = 0;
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
        let report = FitProgress {
            method: Method::Joint,
            iteration: done + 1,
            total: problems.len(),
            cost,
            rms_counts: rms(cost, count),
        };
        if progress(&report).is_break() {
            return Err(CalibrationError::Cancelled);
        }
    }
    Ok((fits, history(problems, &iterates)))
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
        let result = calibrate(&input, &FitOptions::default(), &mut |p| {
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
        // The history starts at the nominal values.
        let c = rig.adc.counts_per_tesla();
        assert!((first.sensors[0].k - Vector3::repeat(c)).norm() < 1e-6 * c);
    }

    #[test]
    fn cancelling_stops_the_fit() {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 2);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 3);
        let input = CalibrationInput::from_captures(&rig, &set).unwrap();
        let mut calls = 0;
        let err = calibrate(&input, &FitOptions::default(), &mut |_| {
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
        let result = calibrate(&input, &FitOptions::default(), &mut |_| {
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

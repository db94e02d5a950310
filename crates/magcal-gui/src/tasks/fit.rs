//! The calibration as a [`Task`]: it streams progress (each report with the history records
//! completed since the previous one that got through, so the k / position / M curves grow
//! while it runs) and can be cancelled.

use std::ops::ControlFlow;
use std::time::{Duration, Instant};

use super::{Priority, Task, Wake};
use crate::frame_rate::FitFrameStats;
use crate::results::Basis;
use magcal_core::calibration::{
    self, CalibrationError, CalibrationResult, FitOptions, FitProgress, IterationRecord,
};
use magcal_core::session::FitInput;

/// The fit's thread priority: the command line's (see [`super`]).
pub const FIT_PRIORITY: Priority = Priority::Normal;

/// One message from the worker: its latest report and the history records completed since the
/// previous message that got through.
pub struct FitUpdate {
    progress: FitProgress<'static>,
    records: Vec<IterationRecord>,
}

/// How the fit ended.
#[derive(Debug)]
pub enum FitOutcome {
    Done(Box<CalibrationResult>),
    Cancelled,
    Failed(anyhow::Error),
}

/// The fit running now and what it has reported so far.
pub struct FitRun {
    pub task: Task<Result<CalibrationResult, CalibrationError>, FitUpdate>,
    pub options: FitOptions,
    /// What the fit runs on (kept for the bundle, which records the exclusions' reasons).
    pub fit_input: FitInput,
    /// The captures and exclusions it was started from.
    pub basis: Basis,
    /// Every progress report received so far (the live cost curve).
    pub progress: Vec<FitProgress<'static>>,
    /// The convergence history so far, in iteration order.
    pub history: Vec<IterationRecord>,
    /// How fast the UI drew while this fit ran (reported when it ends).
    pub ui_frames: FitFrameStats,
}

impl FitRun {
    /// Starts the fit on a thread called `fit-worker`, which wakes the UI at most once per
    /// `wake_every` (the pace of the Fit screen's curves, which the caller knows).
    pub fn start(
        fit_input: FitInput,
        options: FitOptions,
        basis: Basis,
        wake: Wake,
        wake_every: Duration,
    ) -> anyhow::Result<FitRun> {
        let worker_input = fit_input.input.clone();
        let worker_options = options.clone();
        // Bounded: when the UI lags, reports are dropped (records are kept and sent with the
        // next message that fits), so the worker never waits on the UI.
        let task = Task::spawn_at("fit-worker", FIT_PRIORITY, 256, wake, move |ctx| {
            let mut last_wake = Instant::now();
            let mut pending: Vec<IterationRecord> = Vec::new();
            let mut on_progress = |p: &FitProgress<'_>| {
                pending.extend_from_slice(p.new_records);
                let update = FitUpdate {
                    progress: p.summary(),
                    records: std::mem::take(&mut pending),
                };
                if let Err(update) = ctx.report(update) {
                    pending = update.records;
                }
                if last_wake.elapsed() > wake_every {
                    ctx.wake();
                    last_wake = Instant::now();
                }
                if ctx.is_cancelled() {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            };
            calibration::calibrate(&worker_input, &worker_options, &mut on_progress)
        })?;
        Ok(FitRun {
            task,
            options,
            fit_input,
            basis,
            progress: Vec::new(),
            history: Vec::new(),
            ui_frames: FitFrameStats::default(),
        })
    }

    pub fn latest(&self) -> Option<&FitProgress<'static>> {
        self.progress.last()
    }

    fn drain_updates(&mut self) {
        for update in self.task.progress() {
            self.progress.push(update.progress);
            self.history.extend(update.records);
        }
    }

    /// Collects progress; the outcome once the worker has finished.
    pub fn poll(&mut self) -> Option<FitOutcome> {
        self.drain_updates();
        let outcome = match self.task.poll()? {
            Ok(Ok(result)) => FitOutcome::Done(Box::new(result)),
            Ok(Err(CalibrationError::Cancelled)) => FitOutcome::Cancelled,
            Ok(Err(e)) => FitOutcome::Failed(anyhow::Error::new(e)),
            Err(e) => FitOutcome::Failed(e),
        };
        // Records sent just before the result.
        self.drain_updates();
        Some(outcome)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use std::time::Duration;

    use magcal_core::calibration::Method;
    use magcal_core::calibration::test_support::{perturbed_truth, synthetic_captures};
    use magcal_core::rig::Rig;

    fn run_to_end(method: Method) -> (FitRun, CalibrationResult) {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 3);
        let captures = synthetic_captures(&rig, &truth, 1.5, 0.5e-3, 3);
        let input =
            magcal_core::calibration::CalibrationInput::from_captures(&rig, &captures).unwrap();
        let input = FitInput {
            input,
            captures,
            applied: Default::default(),
        };
        let options = FitOptions {
            method,
            iterations: 30,
            ..FitOptions::default()
        };
        let mut run = FitRun::start(
            input,
            options,
            Basis::default(),
            Arc::new(|| {}),
            Duration::from_millis(28),
        )
        .unwrap();
        let deadline = Instant::now() + Duration::from_secs(120);
        loop {
            match run.poll() {
                Some(FitOutcome::Done(result)) => return (run, *result),
                Some(other) => panic!("{method} fit ended with {other:?}"),
                None => {
                    assert!(Instant::now() < deadline, "{method} fit did not finish");
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
        }
    }

    #[test]
    fn live_history_is_the_result_history_in_order() {
        for method in [Method::Joint, Method::Paper, Method::Bundle] {
            let (run, result) = run_to_end(method);
            assert!(!run.progress.is_empty(), "{method}: no progress reports");
            // Records arrive in order and without gaps; with a UI that keeps up, all of them.
            assert_eq!(run.history.len(), result.history.len(), "{method}");
            assert_eq!(run.history, result.history, "{method}");
            let last = &run.history[run.history.len() - 1];
            assert_eq!(last.sensor_indices.len(), last.sensors.len());
            assert!(last.params_of(0).is_some(), "{method}: sensor 0 was fitted");
        }
    }
}

//! The calibration running on a named worker thread: progress over a bounded channel, a cancel
//! flag, the result on completion. Dropping the job cancels and joins it.

use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Instant;

use crossbeam_channel::{Receiver, TryRecvError, TrySendError};

use super::state::FitFrameStats;
use crate::calibration::{
    self, CalibrationError, CalibrationInput, CalibrationResult, FitOptions, FitProgress,
    IterationRecord,
};

/// One message from the worker: its latest report and the history records completed since the
/// previous message that got through.
struct FitUpdate {
    progress: FitProgress<'static>,
    records: Vec<IterationRecord>,
}

/// How the job ended.
#[derive(Debug)]
pub enum FitOutcome {
    Done(Box<CalibrationResult>),
    Cancelled,
    Failed(String),
}

pub struct FitJob {
    pub options: FitOptions,
    /// What the fit runs on (kept for the bundle).
    pub input: CalibrationInput,
    pub started: Instant,
    /// Every progress report received so far (the live cost curve).
    pub progress: Vec<FitProgress<'static>>,
    /// The convergence history so far (the live k / position / M curves), in iteration order.
    pub history: Vec<IterationRecord>,
    /// How fast the UI drew while this fit ran (reported when it ends).
    pub ui_frames: FitFrameStats,
    cancel: Arc<AtomicBool>,
    updates_rx: Receiver<FitUpdate>,
    result_rx: Receiver<Result<CalibrationResult, CalibrationError>>,
    handle: Option<JoinHandle<()>>,
}

impl FitJob {
    /// Starts the fit; `repaint` is called from the worker when there is news to draw.
    pub fn start(
        input: CalibrationInput,
        options: FitOptions,
        repaint: impl Fn() + Send + 'static,
    ) -> Result<FitJob, String> {
        let cancel = Arc::new(AtomicBool::new(false));
        // Bounded: when the UI lags, reports are dropped (records are kept and sent with the
        // next message that fits), so the worker never waits on the UI.
        let (updates_tx, updates_rx) = crossbeam_channel::bounded(256);
        let (result_tx, result_rx) = crossbeam_channel::bounded(1);
        let worker_cancel = Arc::clone(&cancel);
        let worker_options = options.clone();
        let kept_input = input.clone();
        let handle = std::thread::Builder::new()
            .name("fit-worker".into())
            .spawn(move || {
                // The UI and its renderer come first (see `priority`).
                super::priority::lower_this_thread();
                let mut last_repaint = Instant::now();
                let mut pending: Vec<IterationRecord> = Vec::new();
                let mut on_progress = |p: &FitProgress<'_>| {
                    pending.extend_from_slice(p.new_records);
                    let update = FitUpdate {
                        progress: p.summary(),
                        records: std::mem::take(&mut pending),
                    };
                    if let Err(TrySendError::Full(update)) = updates_tx.try_send(update) {
                        pending = update.records;
                    }
                    if last_repaint.elapsed() > super::app::LIVE_FRAME_INTERVAL {
                        repaint();
                        last_repaint = Instant::now();
                    }
                    if worker_cancel.load(Ordering::Relaxed) {
                        ControlFlow::Break(())
                    } else {
                        ControlFlow::Continue(())
                    }
                };
                let result = calibration::calibrate(&input, &worker_options, &mut on_progress);
                let _ = result_tx.send(result);
                repaint();
            })
            .map_err(|e| format!("cannot start the fit worker: {e}"))?;
        Ok(FitJob {
            options,
            input: kept_input,
            started: Instant::now(),
            progress: Vec::new(),
            history: Vec::new(),
            ui_frames: FitFrameStats::default(),
            cancel,
            updates_rx,
            result_rx,
            handle: Some(handle),
        })
    }

    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }

    pub fn is_cancelling(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    pub fn latest(&self) -> Option<&FitProgress<'static>> {
        self.progress.last()
    }

    fn drain_updates(&mut self) {
        for update in self.updates_rx.try_iter() {
            self.progress.push(update.progress);
            self.history.extend(update.records);
        }
    }

    /// Collects progress; returns the outcome once the worker has finished.
    pub fn poll(&mut self) -> Option<FitOutcome> {
        self.drain_updates();
        let outcome = match self.result_rx.try_recv() {
            Ok(Ok(result)) => FitOutcome::Done(Box::new(result)),
            Ok(Err(CalibrationError::Cancelled)) => FitOutcome::Cancelled,
            Ok(Err(e)) => FitOutcome::Failed(e.to_string()),
            Err(TryRecvError::Empty) => return None,
            Err(TryRecvError::Disconnected) => {
                FitOutcome::Failed("the fit worker stopped unexpectedly".into())
            }
        };
        self.drain_updates();
        if let Some(handle) = self.handle.take() {
            let _ = handle.join();
        }
        Some(outcome)
    }
}

impl Drop for FitJob {
    fn drop(&mut self) {
        self.cancel();
        if let Some(handle) = self.handle.take() {
            let _ = handle.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    use crate::calibration::Method;
    use crate::calibration::test_support::{perturbed_truth, synthetic_captures};
    use crate::rig::Rig;

    fn run_to_end(method: Method) -> (FitJob, CalibrationResult) {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 3);
        let captures = synthetic_captures(&rig, &truth, 1.5, 0.5e-3, 3);
        let input = CalibrationInput::from_captures(&rig, &captures).unwrap();
        let options = FitOptions {
            method,
            iterations: 30,
            ..FitOptions::default()
        };
        let mut job = FitJob::start(input, options, || {}).unwrap();
        let deadline = Instant::now() + Duration::from_secs(120);
        loop {
            match job.poll() {
                Some(FitOutcome::Done(result)) => return (job, *result),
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
            let (job, result) = run_to_end(method);
            assert!(!job.progress.is_empty(), "{method}: no progress reports");
            // Records arrive in order and without gaps; with a UI that keeps up, all of them.
            assert_eq!(job.history.len(), result.history.len(), "{method}");
            assert_eq!(job.history, result.history, "{method}");
            let last = &job.history[job.history.len() - 1];
            assert_eq!(last.sensor_indices.len(), last.sensors.len());
            assert!(last.params_of(0).is_some(), "{method}: sensor 0 was fitted");
        }
    }
}

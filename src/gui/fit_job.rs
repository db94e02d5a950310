//! The calibration running on a named worker thread: progress over a bounded channel, a cancel
//! flag, the result on completion. Dropping the job cancels and joins it.

use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, TryRecvError};

use crate::calibration::{
    self, CalibrationError, CalibrationInput, CalibrationResult, FitOptions, FitProgress,
};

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
    pub progress: Vec<FitProgress>,
    cancel: Arc<AtomicBool>,
    progress_rx: Receiver<FitProgress>,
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
        // Bounded: a fast fit drops intermediate reports rather than queueing thousands.
        let (progress_tx, progress_rx) = crossbeam_channel::bounded(256);
        let (result_tx, result_rx) = crossbeam_channel::bounded(1);
        let worker_cancel = Arc::clone(&cancel);
        let worker_options = options.clone();
        let kept_input = input.clone();
        let handle = std::thread::Builder::new()
            .name("fit-worker".into())
            .spawn(move || {
                let mut last_repaint = Instant::now();
                let mut on_progress = |p: &FitProgress| {
                    let _ = progress_tx.try_send(*p);
                    if last_repaint.elapsed() > Duration::from_millis(30) {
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
            cancel,
            progress_rx,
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

    pub fn latest(&self) -> Option<&FitProgress> {
        self.progress.last()
    }

    /// Collects progress; returns the outcome once the worker has finished.
    pub fn poll(&mut self) -> Option<FitOutcome> {
        self.progress.extend(self.progress_rx.try_iter());
        let outcome = match self.result_rx.try_recv() {
            Ok(Ok(result)) => FitOutcome::Done(Box::new(result)),
            Ok(Err(CalibrationError::Cancelled)) => FitOutcome::Cancelled,
            Ok(Err(e)) => FitOutcome::Failed(e.to_string()),
            Err(TryRecvError::Empty) => return None,
            Err(TryRecvError::Disconnected) => {
                FitOutcome::Failed("the fit worker stopped unexpectedly".into())
            }
        };
        self.progress.extend(self.progress_rx.try_iter());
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

//! The one registry of background work (after rerun's `background_tasks.rs`). Every task is
//! named, runs on its own named thread at background priority (see [`super::priority`]) except
//! the fit, which the operator waits for and which runs at the priority `magcal fit` has
//! ([`Priority::Normal`]: niced, it lost its core to the window's renderer threads and to any
//! other program, 5.5 s in the window against 0.6 s for the command on the same files),
//! can be cancelled (a flag the work watches; set by [`Task::cancel`] and on drop), may stream
//! progress over a bounded channel, and hands back a typed completion that the app polls once
//! per frame ([`Tasks::poll`]). Dropping a task never waits for its thread: the flag is set
//! and the thread is detached, so the UI thread does not block on work it no longer wants.
//!
//! The registry belongs to the open session ([`crate::state::ActiveSession`]): closing
//! or replacing the session drops every task with it. Each task records the [`Basis`] its
//! inputs were taken at, so its result lands in [`crate::results`] already stamped.

pub mod cross_validation;
pub mod fit;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::anyhow;
use crossbeam_channel::{Receiver, Sender, TryRecvError, TrySendError};

use crate::results::{Basis, HealthRecord};
use crate::validation::{CramerRaoOutcome, CrossValidationOutcome};
use magcal_core::evaluation::{Evaluations, FoldProgress};

pub use fit::{FIT_PRIORITY, FitOutcome, FitRun};

/// Wakes the UI from a worker thread (egui's `request_repaint`).
pub type Wake = Arc<dyn Fn() + Send + Sync>;

/// What the work sees of its task: the cancel flag, the progress channel and the UI's wake-up.
pub struct TaskCtx<P> {
    cancel: Arc<AtomicBool>,
    progress: Sender<P>,
    wake: Wake,
}

impl<P> TaskCtx<P> {
    /// Whether the task was cancelled or dropped; the work should return early once it is.
    pub fn is_cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    /// The cancel flag itself (for core functions that take `&AtomicBool` or a stop closure).
    pub fn cancel_flag(&self) -> &AtomicBool {
        &self.cancel
    }

    /// Sends a progress report without waiting; gives it back when the channel is full (the UI
    /// lags) so the work can hold on to what matters in it.
    pub fn report(&self, progress: P) -> Result<(), P> {
        match self.progress.try_send(progress) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(p) | TrySendError::Disconnected(p)) => Err(p),
        }
    }

    /// Asks the UI to draw a frame (there is news).
    pub fn wake(&self) {
        (self.wake)();
    }
}

/// The scheduling priority a task's thread runs at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Priority {
    /// Below the UI ([`super::priority::lower_this_thread`]): work the operator does not wait
    /// on (evaluation, maps, health, reports) yields to the window and to the fit.
    Background,
    /// The spawning thread's, as the command line's: the fit. The window keeps its frames by
    /// its own pace ([`crate::repaint`]), not by starving the fit.
    Normal,
}

/// One piece of background work with a result of type `T` and progress reports of type `P`.
pub struct Task<T, P = ()> {
    name: &'static str,
    started: Instant,
    cancel: Arc<AtomicBool>,
    result_rx: Receiver<T>,
    progress_rx: Receiver<P>,
}

impl<T: Send + 'static, P: Send + 'static> Task<T, P> {
    /// Runs `work` on a thread called `name` at [`Priority::Background`]; up to
    /// `progress_capacity` reports wait for the UI. `wake` is called when the work is done.
    pub fn spawn(
        name: &'static str,
        progress_capacity: usize,
        wake: Wake,
        work: impl FnOnce(&TaskCtx<P>) -> T + Send + 'static,
    ) -> anyhow::Result<Self> {
        Self::spawn_at(name, Priority::Background, progress_capacity, wake, work)
    }

    /// [`Task::spawn`] at `priority`.
    pub fn spawn_at(
        name: &'static str,
        priority: Priority,
        progress_capacity: usize,
        wake: Wake,
        work: impl FnOnce(&TaskCtx<P>) -> T + Send + 'static,
    ) -> anyhow::Result<Self> {
        let (result_tx, result_rx) = crossbeam_channel::bounded(1);
        let (progress_tx, progress_rx) = crossbeam_channel::bounded(progress_capacity.max(1));
        let cancel = Arc::new(AtomicBool::new(false));
        let ctx = TaskCtx {
            cancel: Arc::clone(&cancel),
            progress: progress_tx,
            wake,
        };
        // The handle is dropped at once: the thread is detached and never joined on the UI
        // thread; its result (or its absence, if it panicked) arrives on `result_rx`.
        std::thread::Builder::new()
            .name(name.to_string())
            .spawn(move || {
                if priority == Priority::Background {
                    super::priority::lower_this_thread();
                }
                let out = work(&ctx);
                let _ = result_tx.send(out);
                ctx.wake();
            })
            .map_err(|e| anyhow!(e).context(format!("cannot start the {name} thread")))?;
        Ok(Task {
            name,
            started: Instant::now(),
            cancel,
            result_rx,
            progress_rx,
        })
    }
}

impl<T, P> Task<T, P> {
    pub fn name(&self) -> &'static str {
        self.name
    }

    pub fn seconds(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }

    pub fn is_cancelling(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    /// The progress reports that arrived since the last call.
    pub fn progress(&self) -> crossbeam_channel::TryIter<'_, P> {
        self.progress_rx.try_iter()
    }

    /// The result once the work is done; an error if its thread ended without one (a panic).
    pub fn poll(&mut self) -> Option<anyhow::Result<T>> {
        match self.result_rx.try_recv() {
            Ok(v) => Some(Ok(v)),
            Err(TryRecvError::Empty) => None,
            Err(TryRecvError::Disconnected) => Some(Err(anyhow!(
                "the {} thread stopped without a result",
                self.name
            ))),
        }
    }
}

impl<T, P> Drop for Task<T, P> {
    fn drop(&mut self) {
        // Detach: the work sees the flag at its next check and its result is discarded.
        self.cancel.store(true, Ordering::Relaxed);
    }
}

/// A task and the basis its inputs were taken at.
pub struct Running<T, P = ()> {
    pub task: Task<T, P>,
    pub basis: Basis,
}

/// The cross-validation with its latest progress report.
pub struct CrossValidationRun {
    pub run: Running<anyhow::Result<Option<CrossValidationOutcome>>, FoldProgress>,
    pub method: magcal_core::calibration::Method,
    pub progress: Option<FoldProgress>,
}

pub type EvaluationTask = Running<anyhow::Result<Option<Evaluations>>>;
pub type HealthTask = Running<anyhow::Result<HealthRecord>>;
pub type CramerRaoTask = Running<anyhow::Result<Option<CramerRaoOutcome>>>;
/// Files a report wrote, and notes on sections it could not compute.
pub type ReportOutcome = (Vec<std::path::PathBuf>, Option<String>);
pub type ReportTask = Running<anyhow::Result<ReportOutcome>>;

/// A finished task, typed by what it computed. `Ok(None)`: it was cancelled.
// A completion is made once per finished task and moved once, into the results: the size of
// the largest variant does not matter, and boxing each would only add indirection.
#[allow(clippy::large_enum_variant)]
pub enum Completion {
    Fit {
        run: Box<FitRun>,
        outcome: FitOutcome,
    },
    Evaluation {
        result: anyhow::Result<Option<Evaluations>>,
        basis: Basis,
        seconds: f64,
    },
    Health {
        result: anyhow::Result<HealthRecord>,
        basis: Basis,
    },
    CrossValidation {
        result: anyhow::Result<Option<CrossValidationOutcome>>,
        basis: Basis,
        seconds: f64,
    },
    CramerRao {
        result: anyhow::Result<Option<CramerRaoOutcome>>,
        basis: Basis,
    },
    Report {
        result: anyhow::Result<ReportOutcome>,
        basis: Basis,
        seconds: f64,
    },
}

/// Every background task of the open session, one slot per kind.
#[derive(Default)]
pub struct Tasks {
    pub fit: Option<FitRun>,
    pub evaluation: Option<EvaluationTask>,
    pub health: Option<HealthTask>,
    pub cross_validation: Option<CrossValidationRun>,
    pub cramer_rao: Option<CramerRaoTask>,
    pub report: Option<ReportTask>,
}

/// Takes the slot's result if its task is done.
fn finished<T, P>(
    slot: &mut Option<Running<anyhow::Result<T>, P>>,
) -> Option<(anyhow::Result<T>, Basis, f64)> {
    let running = slot.as_mut()?;
    let result = running.task.poll()?;
    let seconds = running.task.seconds();
    let basis = running.basis;
    *slot = None;
    Some((result.and_then(|r| r), basis, seconds))
}

impl Tasks {
    /// Collects progress and the tasks that finished since the last frame.
    pub fn poll(&mut self) -> Vec<Completion> {
        let mut done = Vec::new();
        if let Some(run) = &mut self.fit
            && let Some(outcome) = run.poll()
            && let Some(run) = self.fit.take()
        {
            done.push(Completion::Fit {
                run: Box::new(run),
                outcome,
            });
        }
        if let Some((result, basis, seconds)) = finished(&mut self.evaluation) {
            done.push(Completion::Evaluation {
                result,
                basis,
                seconds,
            });
        }
        if let Some((result, basis, _)) = finished(&mut self.health) {
            done.push(Completion::Health { result, basis });
        }
        if let Some(cv) = &mut self.cross_validation {
            if let Some(p) = cv.run.task.progress().last() {
                cv.progress = Some(p);
            }
            if let Some(result) = cv.run.task.poll() {
                let seconds = cv.run.task.seconds();
                let basis = cv.run.basis;
                self.cross_validation = None;
                done.push(Completion::CrossValidation {
                    result: result.and_then(|r| r),
                    basis,
                    seconds,
                });
            }
        }
        if let Some((result, basis, _)) = finished(&mut self.cramer_rao) {
            done.push(Completion::CramerRao { result, basis });
        }
        if let Some((result, basis, seconds)) = finished(&mut self.report) {
            done.push(Completion::Report {
                result,
                basis,
                seconds,
            });
        }
        done
    }

    /// The names of the tasks running now (the status bar lists them).
    pub fn running(&self) -> Vec<&'static str> {
        [
            self.fit.as_ref().map(|r| r.task.name()),
            self.evaluation.as_ref().map(|r| r.task.name()),
            self.health.as_ref().map(|r| r.task.name()),
            self.cross_validation.as_ref().map(|r| r.run.task.name()),
            self.cramer_rao.as_ref().map(|r| r.task.name()),
            self.report.as_ref().map(|r| r.task.name()),
        ]
        .into_iter()
        .flatten()
        .collect()
    }

    pub fn is_busy(&self) -> bool {
        !self.running().is_empty()
    }

    /// Drops the work derived from the active fit (evaluation, validation, map): a new or
    /// re-activated fit makes it pointless. Dropping cancels and detaches.
    pub fn drop_fit_dependents(&mut self) {
        self.evaluation = None;
        self.cross_validation = None;
        self.cramer_rao = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn no_wake() -> Wake {
        Arc::new(|| {})
    }

    fn wait<T, P>(task: &mut Task<T, P>) -> anyhow::Result<T> {
        let start = Instant::now();
        loop {
            if let Some(r) = task.poll() {
                return r;
            }
            assert!(start.elapsed() < Duration::from_secs(10));
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    #[test]
    fn a_task_returns_its_result_and_streams_progress() {
        let mut task: Task<u32, u32> = Task::spawn("test-task", 8, no_wake(), |ctx| {
            for i in 0..3 {
                let _ = ctx.report(i);
            }
            42
        })
        .unwrap();
        assert_eq!(wait(&mut task).unwrap(), 42);
        assert_eq!(task.progress().collect::<Vec<_>>(), vec![0, 1, 2]);
        assert_eq!(task.name(), "test-task");
    }

    #[test]
    fn dropping_a_task_cancels_it_without_waiting() {
        let (seen_tx, seen_rx) = crossbeam_channel::bounded(1);
        let (release_tx, release_rx) = crossbeam_channel::bounded::<()>(1);
        let task: Task<()> = Task::spawn("test-detach", 1, no_wake(), move |ctx| {
            // Blocks until released: a drop that joined would hang here.
            let _ = release_rx.recv_timeout(Duration::from_secs(30));
            let _ = seen_tx.send(ctx.is_cancelled());
        })
        .unwrap();
        let start = Instant::now();
        drop(task);
        assert!(start.elapsed() < Duration::from_millis(500), "drop waited");
        release_tx.send(()).unwrap();
        assert_eq!(
            seen_rx.recv_timeout(Duration::from_secs(10)),
            Ok(true),
            "the detached work saw the cancel flag"
        );
    }

    /// The fit runs at the command line's priority, the rest below it: a niced fit lost its
    /// core to the renderer's threads.
    #[cfg(target_os = "linux")]
    #[test]
    fn the_fit_runs_at_normal_priority_and_other_work_below_it() {
        use crate::priority::{BACKGROUND_NICE_STEPS, this_thread_nice};
        let here = this_thread_nice().unwrap();
        let nice_of = |priority| {
            let mut task: Task<Option<i32>> =
                Task::spawn_at("test-priority", priority, 1, no_wake(), |_| {
                    this_thread_nice()
                })
                .unwrap();
            wait(&mut task).unwrap().unwrap()
        };
        assert_eq!(nice_of(Priority::Normal), here);
        assert_eq!(
            nice_of(Priority::Background),
            (here + BACKGROUND_NICE_STEPS).min(19)
        );
        assert_eq!(super::fit::FIT_PRIORITY, Priority::Normal);
    }

    #[test]
    fn a_panicking_task_reports_an_error() {
        let mut task: Task<()> =
            Task::spawn("test-panic", 1, no_wake(), |_| panic!("boom")).unwrap();
        let e = wait(&mut task).unwrap_err();
        assert!(format!("{e:#}").contains("test-panic"), "{e:#}");
    }

    #[test]
    fn cancel_sets_the_flag_the_work_watches() {
        let mut task: Task<bool> = Task::spawn("test-cancel", 1, no_wake(), |ctx| {
            let start = Instant::now();
            while !ctx.is_cancelled() && start.elapsed() < Duration::from_secs(30) {
                std::thread::sleep(Duration::from_millis(1));
            }
            ctx.is_cancelled()
        })
        .unwrap();
        task.cancel();
        assert!(task.is_cancelling());
        assert!(wait(&mut task).unwrap());
    }
}

//! One-shot background work (evaluation, report writing, the Cramér–Rao map) on a named
//! thread at background priority (see [`super::priority`]): the result comes back on a channel
//! the app polls each frame. Dropping the job sets its cancel flag (work started with
//! [`Job::spawn_cancellable`] watches it) and joins its thread.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Instant;

use crossbeam_channel::{Receiver, TryRecvError};

pub struct Job<T> {
    pub name: String,
    pub started: Instant,
    cancel: Arc<AtomicBool>,
    result_rx: Receiver<T>,
    handle: Option<JoinHandle<()>>,
}

impl<T: Send + 'static> Job<T> {
    /// Runs `work` on a thread called `name`; `repaint` is called when it is done.
    pub fn spawn(
        name: &str,
        work: impl FnOnce() -> T + Send + 'static,
        repaint: impl Fn() + Send + 'static,
    ) -> Result<Job<T>, String> {
        Self::spawn_cancellable(name, move |_| work(), repaint)
    }

    /// Like [`Job::spawn`], but `work` gets the job's cancel flag, set by [`Job::cancel`] or
    /// when the job is dropped, and should return early once it is set.
    pub fn spawn_cancellable(
        name: &str,
        work: impl FnOnce(&AtomicBool) -> T + Send + 'static,
        repaint: impl Fn() + Send + 'static,
    ) -> Result<Job<T>, String> {
        let (tx, result_rx) = crossbeam_channel::bounded(1);
        let cancel = Arc::new(AtomicBool::new(false));
        let worker_cancel = Arc::clone(&cancel);
        let handle = std::thread::Builder::new()
            .name(name.to_string())
            .spawn(move || {
                super::priority::lower_this_thread();
                let _ = tx.send(work(&worker_cancel));
                repaint();
            })
            .map_err(|e| format!("cannot start the {name} thread: {e}"))?;
        Ok(Job {
            name: name.to_string(),
            started: Instant::now(),
            cancel,
            result_rx,
            handle: Some(handle),
        })
    }

    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }

    /// The result once the work is done; an error if the thread died without one.
    pub fn poll(&mut self) -> Option<Result<T, String>> {
        let out = match self.result_rx.try_recv() {
            Ok(v) => Ok(v),
            Err(TryRecvError::Empty) => return None,
            Err(TryRecvError::Disconnected) => {
                Err(format!("the {} thread stopped unexpectedly", self.name))
            }
        };
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
        Some(out)
    }
}

impl<T> Drop for Job<T> {
    fn drop(&mut self) {
        self.cancel.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn job_returns_its_result_once() {
        let mut job = Job::spawn("test-job", || 6 * 7, || {}).unwrap();
        let start = Instant::now();
        let result = loop {
            if let Some(r) = job.poll() {
                break r;
            }
            assert!(start.elapsed().as_secs() < 10);
            std::thread::sleep(std::time::Duration::from_millis(1));
        };
        assert_eq!(result, Ok(42));
    }

    #[test]
    fn dropping_a_job_stops_cancellable_work() {
        let (seen_tx, seen_rx) = crossbeam_channel::bounded(1);
        let job = Job::spawn_cancellable(
            "test-cancel",
            move |cancel| {
                // Would run for ten minutes unless cancelled.
                let start = Instant::now();
                while !cancel.load(Ordering::Relaxed) && start.elapsed().as_secs() < 600 {
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
                let _ = seen_tx.send(cancel.load(Ordering::Relaxed));
            },
            || {},
        )
        .unwrap();
        drop(job);
        // The drop returned, so the thread was joined, and it saw the flag.
        assert_eq!(seen_rx.try_recv(), Ok(true));
    }
}

//! One-shot background work (evaluation, report writing) on a named thread: the result comes
//! back on a channel the app polls each frame. Dropping the job joins its thread.

use std::thread::JoinHandle;
use std::time::Instant;

use crossbeam_channel::{Receiver, TryRecvError};

pub struct Job<T> {
    pub name: String,
    pub started: Instant,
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
        let (tx, result_rx) = crossbeam_channel::bounded(1);
        let handle = std::thread::Builder::new()
            .name(name.to_string())
            .spawn(move || {
                let _ = tx.send(work());
                repaint();
            })
            .map_err(|e| format!("cannot start the {name} thread: {e}"))?;
        Ok(Job {
            name: name.to_string(),
            started: Instant::now(),
            result_rx,
            handle: Some(handle),
        })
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
}

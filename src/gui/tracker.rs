//! Live localization on a named worker thread: raw frames in (bounded; frames that arrive
//! while it is busy are skipped and counted), fixes out. Each fix starts from the previous
//! converged one; readings clipped at the ADC rails are left out of it. Dropping the tracker
//! closes its channel, which ends the thread (detached, not joined).

use std::collections::VecDeque;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TrySendError};

use crate::localization::{Fix, LocateOptions, RawFix, RawLocator};
use crate::model::ArrayModel;
use crate::physics::MagnetPose;
use crate::rig::Readout;

/// Positions kept for the trail in the track view.
pub const TRAIL_LEN: usize = 300;

pub struct TrackResult {
    pub fix: Result<RawFix, String>,
    pub compute_s: f64,
}

pub struct Tracker {
    /// What the model is ("calibration of session X", a bundle path…).
    pub label: String,
    /// Offsets (counts with the magnet removed) subtracted from raw frames.
    pub offsets_counts: Vec<f64>,
    tx: Option<Sender<Vec<f64>>>,
    /// Channels left out of the latest fix because they were clipped (a magnet too close).
    pub clipped_channels: Vec<usize>,
    rx: Receiver<TrackResult>,
    handle: Option<JoinHandle<()>>,
    pub latest: Option<Fix>,
    pub last_error: Option<String>,
    pub trail: VecDeque<MagnetPose>,
    pub fixes: u64,
    pub skipped_frames: u64,
    pub last_compute_s: f64,
    fix_times: VecDeque<Instant>,
}

impl Tracker {
    /// `readout` gives the rails of the frames (`None`: every reading is used).
    pub fn start(
        label: String,
        model: &ArrayModel,
        readout: Option<Readout>,
        repaint: impl Fn() + Send + 'static,
    ) -> anyhow::Result<Tracker> {
        let mut locator = RawLocator::new(model, &LocateOptions::default(), readout)
            .with_context(|| format!("cannot track with {label}"))?;
        let offsets_counts: Vec<f64> = model
            .sensors
            .iter()
            .flat_map(|s| s.offset_counts.iter().copied())
            .collect();
        let worker_offsets = offsets_counts.clone();
        let (tx, work_rx) = crossbeam_channel::bounded::<Vec<f64>>(2);
        let (result_tx, rx) = crossbeam_channel::bounded(64);
        let handle = std::thread::Builder::new()
            .name("tracker".into())
            .spawn(move || {
                let mut guess: Option<MagnetPose> = None;
                loop {
                    let raw = match work_rx.recv_timeout(Duration::from_millis(200)) {
                        Ok(raw) => raw,
                        Err(RecvTimeoutError::Timeout) => continue,
                        Err(RecvTimeoutError::Disconnected) => break,
                    };
                    let t0 = Instant::now();
                    let fix = locator
                        .locate(&raw, &worker_offsets, guess.as_ref())
                        // The whole cause chain, as the Track screen shows it.
                        .map_err(|e| format!("{:#}", anyhow::Error::new(e)));
                    if let Ok(f) = &fix {
                        guess = f.fix.converged.then_some(f.fix.pose);
                    }
                    let result = TrackResult {
                        fix,
                        compute_s: t0.elapsed().as_secs_f64(),
                    };
                    if result_tx.try_send(result).is_ok() {
                        repaint();
                    }
                }
            })
            .context("cannot start the tracker thread")?;
        Ok(Tracker {
            label,
            offsets_counts,
            tx: Some(tx),
            clipped_channels: Vec::new(),
            rx,
            handle: Some(handle),
            latest: None,
            last_error: None,
            trail: VecDeque::new(),
            fixes: 0,
            skipped_frames: 0,
            last_compute_s: 0.0,
            fix_times: VecDeque::new(),
        })
    }

    /// Offers one raw frame; skipped (and counted) while the worker is busy.
    pub fn offer(&mut self, raw_counts: &[u16]) {
        if raw_counts.len() != self.offsets_counts.len() {
            self.last_error = Some(format!(
                "frame has {} channels, the model {}",
                raw_counts.len(),
                self.offsets_counts.len()
            ));
            return;
        }
        let raw: Vec<f64> = raw_counts.iter().map(|&c| f64::from(c)).collect();
        if let Some(tx) = &self.tx {
            match tx.try_send(raw) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) => self.skipped_frames += 1,
                Err(TrySendError::Disconnected(_)) => {
                    self.last_error = Some("the tracker thread stopped".into());
                }
            }
        }
    }

    /// Collects the fixes computed since the last call.
    pub fn poll(&mut self, now: Instant) {
        for r in self.rx.try_iter() {
            self.last_compute_s = r.compute_s;
            match r.fix {
                Ok(RawFix {
                    fix,
                    clipped_channels,
                }) => {
                    self.clipped_channels = clipped_channels;
                    self.fixes += 1;
                    self.fix_times.push_back(now);
                    self.trail.push_back(fix.pose);
                    while self.trail.len() > TRAIL_LEN {
                        self.trail.pop_front();
                    }
                    self.last_error = None;
                    self.latest = Some(fix);
                }
                Err(e) => self.last_error = Some(e),
            }
        }
        while self
            .fix_times
            .front()
            .is_some_and(|t| now.duration_since(*t) > Duration::from_secs(1))
        {
            self.fix_times.pop_front();
        }
    }

    /// Fixes in the last second.
    pub fn fix_rate_hz(&self) -> f64 {
        self.fix_times.len() as f64
    }
}

impl Drop for Tracker {
    fn drop(&mut self) {
        // Closing the channel ends the worker's loop within one receive timeout; the thread is
        // detached rather than joined, so stopping never waits on the UI thread.
        self.tx = None;
        self.handle.take();
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::rig::Rig;

    /// Offers `frame` until the tracker's state satisfies `done` (frames offered before may
    /// still be in the queue, so the first fix to arrive need not be this frame's).
    fn fix_until(tracker: &mut Tracker, frame: &[u16], done: impl Fn(&Tracker) -> bool) -> Fix {
        let start = Instant::now();
        while !done(tracker) {
            assert!(start.elapsed() < Duration::from_secs(30), "no such fix");
            tracker.offer(frame);
            std::thread::sleep(Duration::from_millis(5));
            tracker.poll(Instant::now());
        }
        tracker.latest.clone().expect("a fix")
    }

    #[test]
    fn clipped_channels_are_left_out_and_reported() {
        let rig = Rig::default_rig();
        let model = ArrayModel::nominal(&rig);
        let mut tracker = Tracker::start("test".into(), &model, Some(rig.readout), || {}).unwrap();
        let pose = MagnetPose::new(Vector3::new(0.03, 0.12, -0.02), Vector3::x());
        let frame: Vec<u16> = model
            .predict_raw_counts(Some(&pose))
            .iter()
            .map(|&c| c.round().clamp(0.0, rig.readout.max_counts()) as u16)
            .collect();
        let fix = fix_until(&mut tracker, &frame, |t| t.latest.is_some());
        assert!(tracker.clipped_channels.is_empty());
        assert!(
            (fix.pose.position_m - pose.position_m).norm() < 1e-4,
            "{fix:?}"
        );

        // Sensor 7 pinned at the top rail: left out, and said so.
        let mut clipped = frame.clone();
        clipped[18..21].fill(u16::MAX);
        let fix = fix_until(&mut tracker, &clipped, |t| {
            t.clipped_channels == [18, 19, 20]
        });
        assert_eq!(fix.channels_used, 93);
        assert!(
            (fix.pose.position_m - pose.position_m).norm() < 1e-4,
            "{fix:?}"
        );
    }
}

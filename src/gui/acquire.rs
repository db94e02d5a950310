//! The connected frame source as the GUI sees it: frames drained each UI frame into the live
//! buffers, the capture in progress, and the stability indicator used by auto-capture.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use crate::acquisition::frame::Frame;
use crate::acquisition::source::{FrameSource, LinkState, SourceRequest, SourceStatus};
use crate::captures::Capture;
use crate::physics::MagnetPose;
use crate::protocol::StepKind;
use crate::rig::Rig;

use crate::gui::state::SourceChoice;

/// Counts this close to either ADC rail count as saturated.
pub const SATURATION_MARGIN_COUNTS: f64 = 16.0;

/// Frames kept for the live view's strip chart (at most; also bounded by time).
pub const HISTORY_FRAMES: usize = 4000;

/// No frame for this long while "streaming" shows as a stall.
pub const STALL_AFTER: Duration = Duration::from_secs(1);

/// The live picture: latest frame and a history of baseline-subtracted field per channel.
#[derive(Debug, Default)]
pub struct LiveData {
    pub latest: Option<Frame>,
    pub last_frame_at: Option<Instant>,
    /// (seconds since connect, µT per channel in sensor axes, baseline-subtracted).
    pub history: VecDeque<(f64, Vec<f32>)>,
    pub frames_received: u64,
    /// Channels at or near an ADC rail in the latest frame.
    pub saturated_channels: Vec<usize>,
}

impl LiveData {
    /// Baseline-subtracted field in µT of the latest frame, per channel (sensor axes).
    pub fn latest_field_ut(&self) -> Option<&[f32]> {
        self.history.back().map(|(_, v)| v.as_slice())
    }
}

/// Averaging one step's frames: running mean and variance per channel (Welford).
#[derive(Debug, Clone)]
pub struct CaptureRun {
    pub step: Option<usize>,
    pub kind: StepKind,
    pub pose: Option<MagnetPose>,
    pub frames_needed: u32,
    /// Frames arriving before this instant are discarded (the magnet was just moved).
    pub settle_until: Instant,
    count: u32,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl CaptureRun {
    pub fn new(
        step: Option<usize>,
        kind: StepKind,
        pose: Option<MagnetPose>,
        frames_needed: u32,
        settle_until: Instant,
    ) -> Self {
        Self {
            step,
            kind,
            pose,
            frames_needed: frames_needed.max(1),
            settle_until,
            count: 0,
            mean: Vec::new(),
            m2: Vec::new(),
        }
    }

    pub fn frames_done(&self) -> u32 {
        self.count
    }

    pub fn is_settling(&self, now: Instant) -> bool {
        now < self.settle_until
    }

    /// Adds a frame; returns an error when its channel count differs from the first one's.
    pub fn add(&mut self, counts: &[u16]) -> Result<(), String> {
        if self.count == 0 {
            self.mean = vec![0.0; counts.len()];
            self.m2 = vec![0.0; counts.len()];
        } else if counts.len() != self.mean.len() {
            return Err(format!(
                "frame with {} channels during a capture of {}",
                counts.len(),
                self.mean.len()
            ));
        }
        self.count += 1;
        let n = self.count as f64;
        for (i, &c) in counts.iter().enumerate() {
            let x = c as f64;
            let delta = x - self.mean[i];
            self.mean[i] += delta / n;
            self.m2[i] += delta * (x - self.mean[i]);
        }
        Ok(())
    }

    pub fn is_complete(&self) -> bool {
        self.count >= self.frames_needed
    }

    /// The capture so far (sample standard deviation per channel).
    pub fn to_capture(&self) -> Capture {
        let std = self
            .m2
            .iter()
            .map(|m2| {
                if self.count > 1 {
                    (m2 / (self.count as f64 - 1.0)).max(0.0).sqrt()
                } else {
                    0.0
                }
            })
            .collect();
        Capture {
            kind: self.kind,
            pose: self.pose,
            n_frames: self.count,
            mean_counts: self.mean.clone(),
            std_counts: Some(std),
        }
    }
}

/// Whether the signal holds still: over a short window, the largest per-channel range.
#[derive(Debug, Clone)]
pub struct StabilityTracker {
    window: VecDeque<Vec<u16>>,
    window_frames: usize,
    /// Largest per-channel max−min (counts) over the window still called stable.
    threshold_counts: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stability {
    pub stable: bool,
    /// Largest per-channel range over the window, counts.
    pub spread_counts: f64,
}

impl StabilityTracker {
    pub fn new(window_frames: usize, threshold_counts: f64) -> Self {
        Self {
            window: VecDeque::new(),
            window_frames: window_frames.max(2),
            threshold_counts,
        }
    }

    pub fn reset(&mut self) {
        self.window.clear();
    }

    pub fn push(&mut self, counts: &[u16]) {
        if self.window.front().is_some_and(|f| f.len() != counts.len()) {
            self.window.clear();
        }
        self.window.push_back(counts.to_vec());
        while self.window.len() > self.window_frames {
            self.window.pop_front();
        }
    }

    /// `None` until the window is full.
    pub fn stability(&self) -> Option<Stability> {
        if self.window.len() < self.window_frames {
            return None;
        }
        let channels = self.window.front().map_or(0, Vec::len);
        let mut spread = 0.0f64;
        for c in 0..channels {
            let (lo, hi) = self
                .window
                .iter()
                .fold((u16::MAX, u16::MIN), |(lo, hi), f| {
                    (lo.min(f[c]), hi.max(f[c]))
                });
            spread = spread.max(f64::from(hi) - f64::from(lo));
        }
        Some(Stability {
            stable: spread <= self.threshold_counts,
            spread_counts: spread,
        })
    }

    /// Mean of the window per channel, for comparing against the last capture.
    pub fn mean(&self) -> Option<Vec<f64>> {
        let n = self.window.len();
        let first = self.window.front()?;
        let mut mean = vec![0.0; first.len()];
        for f in &self.window {
            for (m, &c) in mean.iter_mut().zip(f) {
                *m += f64::from(c) / n as f64;
            }
        }
        Some(mean)
    }
}

/// What happened while draining frames.
#[derive(Debug)]
pub enum AcquireEvent {
    CaptureDone(CaptureRun),
    CaptureFailed(String),
}

/// A connected source and everything derived from its frames.
pub struct Acquisition {
    pub choice: SourceChoice,
    source: Box<dyn FrameSource>,
    pub status: SourceStatus,
    pub live: LiveData,
    pub run: Option<CaptureRun>,
    pub stability: StabilityTracker,
    connected_at: Instant,
    /// Counts per tesla per channel (nominal) and zero-field counts, for the µT display.
    counts_per_ut: f64,
    zero_field_counts: f64,
    max_counts: f64,
    /// Baseline (mean raw counts) subtracted in the live view; nominal zero-field if `None`.
    pub baseline_counts: Option<Vec<f64>>,
    pub history_seconds: f64,
}

impl Acquisition {
    pub fn new(choice: SourceChoice, source: Box<dyn FrameSource>, rig: &Rig) -> Self {
        let status = source.status();
        Self {
            choice,
            source,
            status,
            live: LiveData::default(),
            run: None,
            // 0.3 s at 100 frames/s; 12 counts ≈ 0.2 µT, far above 1–2 counts of noise and far
            // below what moving the magnet does.
            stability: StabilityTracker::new(30, 12.0),
            connected_at: Instant::now(),
            counts_per_ut: rig.adc.counts_per_tesla() * 1e-6,
            zero_field_counts: rig.adc.zero_field_counts(),
            max_counts: rig.adc.max_counts(),
            baseline_counts: None,
            history_seconds: 10.0,
        }
    }

    pub fn request(&self, request: SourceRequest) {
        self.source.request(request);
    }

    pub fn sensor_count(&self) -> usize {
        self.source.sensor_count()
    }

    /// The link state, with a stall shown when frames stopped arriving.
    pub fn link_state(&self, now: Instant) -> LinkState {
        match &self.status.state {
            LinkState::Streaming => match self.live.last_frame_at {
                Some(t) if now.duration_since(t) > STALL_AFTER => LinkState::Stalled,
                None if now.duration_since(self.connected_at) > STALL_AFTER * 3 => {
                    LinkState::Stalled
                }
                _ => LinkState::Streaming,
            },
            other => other.clone(),
        }
    }

    /// Drains every waiting frame into the live data, the stability window and the capture.
    pub fn poll(&mut self, now: Instant) -> Vec<AcquireEvent> {
        self.status = self.source.status();
        let mut events = Vec::new();
        let frames: Vec<Frame> = self.source.frames().try_iter().collect();
        for frame in frames {
            self.live.frames_received += 1;
            self.live.last_frame_at = Some(now);
            let t = now.duration_since(self.connected_at).as_secs_f64();
            let field: Vec<f32> = frame
                .counts
                .iter()
                .enumerate()
                .map(|(i, &c)| {
                    let base = self
                        .baseline_counts
                        .as_ref()
                        .and_then(|b| b.get(i).copied())
                        .unwrap_or(self.zero_field_counts);
                    ((f64::from(c) - base) / self.counts_per_ut) as f32
                })
                .collect();
            self.live.history.push_back((t, field));
            self.stability.push(&frame.counts);
            if let Some(run) = &mut self.run
                && !run.is_settling(now)
            {
                match run.add(&frame.counts) {
                    Ok(()) if run.is_complete() => {
                        if let Some(done) = self.run.take() {
                            events.push(AcquireEvent::CaptureDone(done));
                        }
                    }
                    Ok(()) => {}
                    Err(e) => {
                        self.run = None;
                        events.push(AcquireEvent::CaptureFailed(e));
                    }
                }
            }
            self.live.latest = Some(frame);
        }
        if let Some(latest) = &self.live.latest {
            self.live.saturated_channels = latest
                .counts
                .iter()
                .enumerate()
                .filter(|(_, c)| {
                    let c = f64::from(**c);
                    c <= SATURATION_MARGIN_COUNTS || c >= self.max_counts - SATURATION_MARGIN_COUNTS
                })
                .map(|(i, _)| i)
                .collect();
        }
        let oldest = now.duration_since(self.connected_at).as_secs_f64() - self.history_seconds;
        while self.live.history.len() > HISTORY_FRAMES
            || self.live.history.front().is_some_and(|(t, _)| *t < oldest)
        {
            self.live.history.pop_front();
        }
        events
    }

    /// Seconds since connecting, on the same clock as the history.
    pub fn seconds_since_connect(&self, now: Instant) -> f64 {
        now.duration_since(self.connected_at).as_secs_f64()
    }

    pub fn counts_per_ut(&self) -> f64 {
        self.counts_per_ut
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capture_run_mean_and_std_match_direct_formulas() {
        let mut run = CaptureRun::new(Some(3), StepKind::Pose, None, 4, Instant::now());
        for v in [[10u16, 100], [12, 100], [14, 100], [16, 100]] {
            run.add(&v).unwrap();
        }
        assert!(run.is_complete());
        let c = run.to_capture();
        assert_eq!(c.n_frames, 4);
        assert!((c.mean_counts[0] - 13.0).abs() < 1e-12);
        let std = c.std_counts.unwrap();
        // sample std of 10, 12, 14, 16 = sqrt(20/3)
        assert!((std[0] - (20.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(std[1], 0.0);
        assert!(run.add(&[1, 2, 3]).is_err());
    }

    #[test]
    fn stability_needs_a_full_window_and_a_small_spread() {
        let mut s = StabilityTracker::new(3, 5.0);
        s.push(&[100, 200]);
        s.push(&[101, 200]);
        assert_eq!(s.stability(), None);
        s.push(&[102, 201]);
        assert_eq!(
            s.stability(),
            Some(Stability {
                stable: true,
                spread_counts: 2.0
            })
        );
        s.push(&[140, 201]);
        let st = s.stability().unwrap();
        assert!(!st.stable && (st.spread_counts - 39.0).abs() < 1e-12);
    }
}

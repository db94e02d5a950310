//! The connected frame source as the GUI sees it: frames drained each UI frame into the live
//! buffers, the capture in progress, and the stability indicator used by auto-capture.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use magcal_core::acquisition::capture::{
    CaptureError, PoseCapture, Stability, StabilityConfig, StabilityDetector, clipped_channels,
};
use magcal_core::acquisition::frame::Frame;
use magcal_core::acquisition::source::{FrameSource, LinkState, SourceRequest, SourceStatus};
use magcal_core::physics::MagnetPose;
use magcal_core::protocol::StepKind;
use magcal_core::rig::{Readout, Rig};

use crate::settings::SourceChoice;

/// Frames kept for the live view's strip chart (at most; also bounded by time).
pub const HISTORY_FRAMES: usize = 4000;

/// Device-clock steps above this between frames resynchronise the history's clock.
pub const MAX_DEVICE_STEP_S: f64 = 2.0;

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
    /// Channels at an ADC rail in the latest frame ([`Readout::is_at_rail`]).
    pub saturated_channels: Vec<usize>,
    /// When (on the history's clock) a new baseline began to be subtracted while frames were
    /// shown: the strip chart's lines step there by the change of the offsets, and says so.
    pub baseline_applied_s: VecDeque<f64>,
}

impl LiveData {
    /// Baseline-subtracted field in µT of the latest frame, per channel (sensor axes).
    pub fn latest_field_ut(&self) -> Option<&[f32]> {
        self.history.back().map(|(_, v)| v.as_slice())
    }
}

/// One step being captured: the core's [`PoseCapture`] plus which step it belongs to and the
/// settling time after the virtual magnet moved.
#[derive(Debug, Clone)]
pub struct CaptureRun {
    pub step: Option<usize>,
    /// Frames arriving before this instant are discarded (the magnet was just moved).
    pub settle_until: Instant,
    pub capture: PoseCapture,
}

impl CaptureRun {
    pub fn new(
        step: Option<usize>,
        kind: StepKind,
        pose: Option<MagnetPose>,
        frames_needed: u32,
        sensor_count: usize,
        settle_until: Instant,
    ) -> Self {
        Self {
            step,
            settle_until,
            capture: PoseCapture::new(kind, pose, frames_needed, sensor_count),
        }
    }

    pub fn frames_done(&self) -> u32 {
        self.capture.frames_captured()
    }

    pub fn frames_needed(&self) -> u32 {
        self.capture.target_frames()
    }

    pub fn is_settling(&self, now: Instant) -> bool {
        now < self.settle_until
    }
}

/// What happened while draining frames.
#[derive(Debug)]
pub enum AcquireEvent {
    CaptureDone(CaptureRun),
    CaptureFailed(CaptureError),
}

/// A connected source and everything derived from its frames.
pub struct Acquisition {
    pub choice: SourceChoice,
    source: Box<dyn FrameSource>,
    pub status: SourceStatus,
    pub live: LiveData,
    pub run: Option<CaptureRun>,
    pub stability: StabilityDetector,
    connected_at: Instant,
    /// Last frame's device time and its time on the history's clock (seconds since connect):
    /// frames are placed by the device's clock, so a batch drained at once is not bunched.
    device_clock: Option<(u32, f64)>,
    /// Counts per tesla per channel (nominal) and zero-field counts, for the µT display.
    counts_per_ut: f64,
    zero_field_counts: f64,
    /// The rig's ADC: its rails decide which readings are saturated (the core's rule).
    readout: Readout,
    /// Baseline (mean raw counts) subtracted in the live view; nominal zero-field if `None`.
    pub baseline_counts: Option<Vec<f64>>,
    pub history_seconds: f64,
    /// The frames drained by the latest poll (the tracker localizes each of them).
    pub last_batch: Vec<Frame>,
    /// The link state last reported to the operator (changes go to the log and banner).
    pub reported_link: Option<LinkState>,
    /// Keep every raw byte in the session's raw log ([`Settings::keep_all_raw_frames`]);
    /// otherwise only while a capture runs (and a bounded ring before it).
    ///
    /// [`Settings::keep_all_raw_frames`]: crate::settings::Settings::keep_all_raw_frames
    pub keep_all_raw: bool,
    /// The raw-log pause last asked of the source.
    raw_paused: Option<bool>,
    /// A freehand step is being recorded from these frames (the raw log runs as in a capture).
    pub recording_freehand: bool,
    /// The baseline the history's latest frames were subtracted with (to see it change).
    applied_baseline: Option<Vec<f64>>,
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
            stability: StabilityDetector::new(StabilityConfig::default()),
            connected_at: Instant::now(),
            device_clock: None,
            counts_per_ut: rig.readout.counts_per_tesla() * 1e-6,
            zero_field_counts: rig.readout.zero_field_counts(),
            readout: rig.readout,
            baseline_counts: None,
            history_seconds: 10.0,
            last_batch: Vec::new(),
            reported_link: None,
            keep_all_raw: false,
            raw_paused: None,
            recording_freehand: false,
            applied_baseline: None,
        }
    }

    /// Pauses the source's raw log while nothing is being captured (unless every raw byte is
    /// to be kept), resumes it while a capture runs: an idle connection grows no log.
    pub fn sync_raw_log_pause(&mut self) {
        let pause = !(self.keep_all_raw || self.run.is_some() || self.recording_freehand);
        if self.raw_paused != Some(pause) {
            self.source.request(SourceRequest::PauseRawLog(pause));
            self.raw_paused = Some(pause);
        }
    }

    /// The raw-log pause last asked of the source (`None`: not asked yet).
    pub fn raw_log_paused(&self) -> Option<bool> {
        self.raw_paused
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
        // A capture started since the last poll: its frames so far are in the raw log's ring.
        self.sync_raw_log_pause();
        self.status = self.source.status();
        let mut events = Vec::new();
        if self.baseline_counts != self.applied_baseline {
            // Frames already shown were subtracted with the old one: mark the step. The first
            // baseline of a connection (before any frame) is no step.
            if !self.live.history.is_empty() {
                self.live.baseline_applied_s.push_back(self.latest_time_s());
            }
            self.applied_baseline = self.baseline_counts.clone();
        }
        let frames: Vec<Frame> = self.source.frames().try_iter().collect();
        for frame in &frames {
            self.live.frames_received += 1;
            self.live.last_frame_at = Some(now);
            let arrival_s = now.duration_since(self.connected_at).as_secs_f64();
            let t = match self.device_clock {
                Some((last_us, last_s)) => {
                    let step_s = f64::from(frame.device_time_us.wrapping_sub(last_us)) * 1e-6;
                    // A jump (device restart, long gap) resynchronises to the arrival time.
                    if step_s <= MAX_DEVICE_STEP_S {
                        last_s + step_s
                    } else {
                        arrival_s
                    }
                }
                None => arrival_s,
            };
            self.device_clock = Some((frame.device_time_us, t));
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
            self.stability.push(frame);
            if let Some(run) = &mut self.run
                && !run.is_settling(now)
            {
                match run.capture.push(frame) {
                    Ok(true) => {
                        if let Some(done) = self.run.take() {
                            events.push(AcquireEvent::CaptureDone(done));
                        }
                    }
                    Ok(false) => {}
                    Err(e) => {
                        self.run = None;
                        events.push(AcquireEvent::CaptureFailed(e));
                    }
                }
            }
        }
        if let Some(last) = frames.last() {
            self.live.latest = Some(last.clone());
        }
        self.last_batch = frames;
        if let Some(latest) = &self.live.latest {
            self.live.saturated_channels =
                clipped_channels(latest.counts.iter().map(|&c| f64::from(c)), &self.readout);
        }
        self.sync_raw_log_pause();
        let oldest = self.latest_time_s() - self.history_seconds;
        while self.live.history.len() > HISTORY_FRAMES
            || self.live.history.front().is_some_and(|(t, _)| *t < oldest)
        {
            self.live.history.pop_front();
        }
        let first_shown = self.live.history.front().map_or(f64::INFINITY, |(t, _)| *t);
        while self
            .live
            .baseline_applied_s
            .front()
            .is_some_and(|t| *t < first_shown)
        {
            self.live.baseline_applied_s.pop_front();
        }
        events
    }

    /// Time of the newest frame on the history's clock (seconds since connect).
    pub fn latest_time_s(&self) -> f64 {
        self.device_clock.map_or(0.0, |(_, t)| t)
    }

    pub fn counts_per_ut(&self) -> f64 {
        self.counts_per_ut
    }

    /// Stability after the latest frame.
    pub fn stability(&self) -> Stability {
        self.stability.stability()
    }

    /// Uses a baseline capture's per-channel spread as each channel's noise, so one noisy
    /// channel does not keep the signal from ever counting as still.
    pub fn set_channel_noise(&mut self, noise_counts: Vec<f64>) {
        self.stability =
            StabilityDetector::new(StabilityConfig::default()).with_channel_noise(noise_counts);
    }
}

//! Pose capture: the mean and spread of every channel over N frames (one SPEC §10 row), the
//! checks of a finished capture (clipped at a rail, moved while averaging) and the stability
//! detector the GUI's auto-capture uses to know when the magnet is still.

use std::collections::VecDeque;

use crate::acquisition::frame::Frame;
use crate::captures::Capture;
use crate::physics::MagnetPose;
use crate::protocol::StepKind;
use crate::rig::Readout;

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CaptureError {
    #[error("frame seq {seq} has {got} channels but this capture has {expected}")]
    ChannelMismatch {
        seq: u32,
        got: usize,
        expected: usize,
    },
    #[error("a capture needs at least one frame")]
    NoFrames,
}

/// Accumulates frames for one capture (Welford's running mean and variance per channel).
#[derive(Debug, Clone)]
pub struct PoseCapture {
    kind: StepKind,
    pose: Option<MagnetPose>,
    target_frames: u32,
    frames: u32,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl PoseCapture {
    /// A capture of `target_frames` frames (at least 1) of `sensor_count` sensors.
    pub fn new(
        kind: StepKind,
        pose: Option<MagnetPose>,
        target_frames: u32,
        sensor_count: usize,
    ) -> PoseCapture {
        PoseCapture {
            kind,
            pose,
            target_frames: target_frames.max(1),
            frames: 0,
            mean: vec![0.0; 3 * sensor_count],
            m2: vec![0.0; 3 * sensor_count],
        }
    }

    /// Adds a frame; returns whether the capture is complete. Frames after completion are
    /// ignored.
    pub fn push(&mut self, frame: &Frame) -> Result<bool, CaptureError> {
        if frame.counts.len() != self.mean.len() {
            return Err(CaptureError::ChannelMismatch {
                seq: frame.seq,
                got: frame.counts.len(),
                expected: self.mean.len(),
            });
        }
        if self.is_complete() {
            return Ok(true);
        }
        self.frames += 1;
        let n = f64::from(self.frames);
        for ((mean, m2), &c) in self.mean.iter_mut().zip(&mut self.m2).zip(&frame.counts) {
            let x = f64::from(c);
            let delta = x - *mean;
            *mean += delta / n;
            *m2 += delta * (x - *mean);
        }
        Ok(self.is_complete())
    }

    pub fn frames_captured(&self) -> u32 {
        self.frames
    }

    pub fn target_frames(&self) -> u32 {
        self.target_frames
    }

    pub fn is_complete(&self) -> bool {
        self.frames >= self.target_frames
    }

    /// Fraction done, 0 … 1.
    pub fn progress(&self) -> f64 {
        f64::from(self.frames) / f64::from(self.target_frames)
    }

    /// The capture so far (complete or not): mean and sample standard deviation (n − 1; zero
    /// for a single frame) per channel.
    pub fn finish(&self) -> Result<Capture, CaptureError> {
        if self.frames == 0 {
            return Err(CaptureError::NoFrames);
        }
        let dof = f64::from(self.frames.saturating_sub(1).max(1));
        Ok(Capture {
            kind: self.kind,
            pose: self.pose,
            n_frames: self.frames,
            mean_counts: self.mean.clone(),
            std_counts: Some(
                self.m2
                    .iter()
                    .map(|m2| (m2 / dof).max(0.0).sqrt())
                    .collect(),
            ),
            t_s: None,
        })
    }
}

/// One capture from a list of frames (all frames are used).
pub fn capture_from_frames(
    kind: StepKind,
    pose: Option<MagnetPose>,
    frames: &[Frame],
) -> Result<Capture, CaptureError> {
    let first = frames.first().ok_or(CaptureError::NoFrames)?;
    let mut capture = PoseCapture::new(kind, pose, frames.len() as u32, first.sensor_count());
    for f in frames {
        capture.push(f)?;
    }
    capture.finish()
}

/// A channel's spread during a capture above this (counts) and above
/// [`UNSTEADY_NOISE_RATIO`] times its spread in the baseline means the magnet moved while
/// averaging. Relative to the baseline so a noisy sensor does not flag every step.
pub const UNSTEADY_STD_COUNTS: f64 = 8.0;
pub const UNSTEADY_NOISE_RATIO: f64 = 4.0;

/// The channels whose reading (or mean) sits at an ADC rail, by the one rails rule
/// ([`Readout::is_at_rail`]): the field was beyond the sensor's range there. The live view
/// passes a frame's counts, the protocol list a capture's means.
pub fn clipped_channels(counts: impl IntoIterator<Item = f64>, readout: &Readout) -> Vec<usize> {
    counts
        .into_iter()
        .enumerate()
        .filter(|&(_, c)| readout.is_at_rail(c))
        .map(|(i, _)| i)
        .collect()
}

/// The channel of a capture that moved most while it was averaged, if any did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Unsteady {
    /// 3 · sensor index + axis.
    pub channel: usize,
    /// Its spread over the capture (counts).
    pub std_counts: f64,
}

/// The spread above which channel `channel` counts as moved: [`UNSTEADY_STD_COUNTS`], or
/// [`UNSTEADY_NOISE_RATIO`] times the channel's own spread in a baseline (magnet away).
pub fn unsteady_limit(channel: usize, baseline_std_counts: Option<&[f64]>) -> f64 {
    let own = baseline_std_counts
        .and_then(|s| s.get(channel))
        .copied()
        .filter(|s| s.is_finite())
        .unwrap_or(0.0);
    UNSTEADY_STD_COUNTS.max(UNSTEADY_NOISE_RATIO * own)
}

/// Whether a capture with per-channel spreads `std_counts` was taken while the signal moved:
/// the channel furthest over its own [`unsteady_limit`], if any is over it.
pub fn unsteady_channel(
    std_counts: &[f64],
    baseline_std_counts: Option<&[f64]>,
) -> Option<Unsteady> {
    let limit = |c: usize| unsteady_limit(c, baseline_std_counts);
    std_counts
        .iter()
        .enumerate()
        .filter(|&(c, s)| *s > limit(c))
        .max_by(|a, b| (a.1 / limit(a.0)).total_cmp(&(b.1 / limit(b.0))))
        .map(|(channel, &std_counts)| Unsteady {
            channel,
            std_counts,
        })
}

#[derive(Debug, Clone, PartialEq)]
pub struct StabilityConfig {
    /// Frames in the window the spread is measured over (0.25 s at 100 Hz by default).
    pub window_frames: usize,
    /// Per-reading noise, counts rms, used for channels without their own figure.
    pub noise_counts: f64,
    /// Still when every channel's standard deviation over the window is at most this many
    /// times its noise. The largest of 96 pure-noise sample deviations over 25 frames is about
    /// 1.4 σ, so 2 leaves room while a moving magnet gives tens to thousands of σ.
    pub threshold: f64,
}

impl Default for StabilityConfig {
    fn default() -> Self {
        StabilityConfig {
            window_frames: 25,
            noise_counts: 1.5,
            threshold: 2.0,
        }
    }
}

/// What the detector says after a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stability {
    pub still: bool,
    /// The window is full (before that the detector never says still).
    pub window_full: bool,
    /// Largest ratio of a channel's spread to its noise over the window.
    pub spread_ratio: f64,
    /// The channel with that ratio (3 · sensor index + axis).
    pub worst_channel: Option<usize>,
}

/// Decides whether the magnet is still: every channel's spread over the recent window is
/// within its noise. Sums are kept in integers, so adding and removing frames is exact.
#[derive(Debug, Clone)]
pub struct StabilityDetector {
    config: StabilityConfig,
    channel_noise_counts: Option<Vec<f64>>,
    window: VecDeque<Vec<u16>>,
    sum: Vec<u64>,
    sum_sq: Vec<u64>,
    last: Stability,
}

impl StabilityDetector {
    /// Noise levels below this are treated as this (a stuck channel has zero spread).
    pub const NOISE_FLOOR_COUNTS: f64 = 0.5;

    pub fn new(config: StabilityConfig) -> StabilityDetector {
        let mut config = config;
        config.window_frames = config.window_frames.max(2);
        StabilityDetector {
            config,
            channel_noise_counts: None,
            window: VecDeque::new(),
            sum: Vec::new(),
            sum_sq: Vec::new(),
            last: Stability {
                still: false,
                window_full: false,
                spread_ratio: f64::INFINITY,
                worst_channel: None,
            },
        }
    }

    /// Per-channel noise, e.g. a baseline capture's `std_counts`, so a noisy channel does not
    /// keep the magnet from ever counting as still.
    /// Each channel's own noise. A channel's figure is taken as at least half the median of
    /// them: from a short baseline (a few frames) a few of 96 estimates fall far below the
    /// truth, and a detector trusting one would never call the signal still.
    pub fn with_channel_noise(mut self, mut noise_counts: Vec<f64>) -> StabilityDetector {
        let mut finite: Vec<f64> = noise_counts
            .iter()
            .copied()
            .filter(|n| n.is_finite())
            .collect();
        if !finite.is_empty() {
            finite.sort_by(f64::total_cmp);
            let floor = 0.5 * finite[finite.len() / 2];
            for n in noise_counts.iter_mut().filter(|n| n.is_finite()) {
                *n = n.max(floor);
            }
        }
        self.channel_noise_counts = Some(noise_counts);
        self
    }

    pub fn config(&self) -> &StabilityConfig {
        &self.config
    }

    /// Forget the window (after a gap, or when the magnet is known to have moved).
    pub fn reset(&mut self) {
        self.window.clear();
        self.sum.clear();
        self.sum_sq.clear();
        self.last.still = false;
        self.last.window_full = false;
        self.last.spread_ratio = f64::INFINITY;
        self.last.worst_channel = None;
    }

    pub fn stability(&self) -> Stability {
        self.last
    }

    /// The noise (counts rms) assumed for channel `channel`: its own figure, else the
    /// configured one, never below [`Self::NOISE_FLOOR_COUNTS`].
    pub fn channel_noise(&self, channel: usize) -> f64 {
        self.channel_noise_counts
            .as_ref()
            .and_then(|n| n.get(channel).copied())
            .filter(|n| n.is_finite())
            .unwrap_or(self.config.noise_counts)
            .max(Self::NOISE_FLOOR_COUNTS)
    }

    /// Mean counts per channel over the window once it is full: a steadier picture of the
    /// field than one frame, whose noise would otherwise look like movement.
    pub fn window_mean(&self) -> Option<Vec<f64>> {
        let w = self.window.len();
        (w == self.config.window_frames && w > 0)
            .then(|| self.sum.iter().map(|&s| s as f64 / w as f64).collect())
    }

    /// Whether the field moved away from `reference` (e.g. the last capture's mean counts):
    /// some channel's window mean differs from it by more than `min_change_counts` and by more
    /// than `sigmas` times that mean's noise (its channel noise / √window). `None` until the
    /// window is full. One frame is not enough: a noisy channel's single readings cross any
    /// modest threshold every few seconds.
    pub fn moved_from(
        &self,
        reference: &[f64],
        min_change_counts: f64,
        sigmas: f64,
    ) -> Option<bool> {
        let mean = self.window_mean()?;
        let frames = self.config.window_frames as f64;
        Some(reference.iter().zip(&mean).enumerate().any(|(c, (r, m))| {
            let mean_noise = self.channel_noise(c) / frames.sqrt();
            (r - m).abs() > min_change_counts.max(sigmas * mean_noise)
        }))
    }

    pub fn push(&mut self, frame: &Frame) -> Stability {
        if frame.counts.len() != self.sum.len() {
            self.reset();
            self.sum = vec![0; frame.counts.len()];
            self.sum_sq = vec![0; frame.counts.len()];
        }
        if self.window.len() == self.config.window_frames
            && let Some(old) = self.window.pop_front()
        {
            for ((s, q), &c) in self.sum.iter_mut().zip(&mut self.sum_sq).zip(&old) {
                *s -= u64::from(c);
                *q -= u64::from(c) * u64::from(c);
            }
        }
        for ((s, q), &c) in self.sum.iter_mut().zip(&mut self.sum_sq).zip(&frame.counts) {
            *s += u64::from(c);
            *q += u64::from(c) * u64::from(c);
        }
        self.window.push_back(frame.counts.clone());
        self.last = self.evaluate();
        self.last
    }

    fn evaluate(&self) -> Stability {
        let w = self.window.len() as u128;
        let window_full = self.window.len() == self.config.window_frames;
        if w < 2 || self.sum.is_empty() {
            return Stability {
                still: false,
                window_full,
                spread_ratio: f64::INFINITY,
                worst_channel: None,
            };
        }
        let mut worst = (0.0f64, None);
        for (ch, (&s, &q)) in self.sum.iter().zip(&self.sum_sq).enumerate() {
            // Sample variance = (w Σx² − (Σx)²) / (w (w − 1)), exact in integers.
            let numerator = w * u128::from(q) - u128::from(s) * u128::from(s);
            let variance = numerator as f64 / (w * (w - 1)) as f64;
            let noise = self.channel_noise(ch);
            let ratio = variance.sqrt() / noise;
            if worst.1.is_none() || ratio > worst.0 {
                worst = (ratio, Some(ch));
            }
        }
        Stability {
            still: window_full && worst.0 <= self.config.threshold,
            window_full,
            spread_ratio: worst.0,
            worst_channel: worst.1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ArrayModel;
    use crate::rig::Rig;
    use nalgebra::Vector3;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    fn noisy_frame(
        model: &ArrayModel,
        pose: Option<&MagnetPose>,
        seq: u32,
        rng: &mut rand_chacha::ChaCha8Rng,
    ) -> Frame {
        let noise = Normal::new(0.0, 1.5).unwrap();
        let counts = model
            .predict_raw_counts(pose)
            .iter()
            .map(|c| (c + noise.sample(rng)).round().clamp(0.0, 65535.0) as u16)
            .collect();
        Frame {
            seq,
            device_time_us: seq * 10_000,
            counts,
        }
    }

    #[test]
    fn clipped_channels_use_the_rails_rule() {
        let adc = Rig::default_rig().readout;
        let max = adc.max_counts();
        let margin = crate::rig::RAIL_MARGIN_COUNTS;
        let counts = [
            30_000.0,
            margin,             // at the bottom rail's margin: clipped
            margin + 1.0,       // just inside: a measurement
            max - margin,       // at the top rail's margin: clipped
            max - margin - 1.0, // just inside
            max - 16.0,         // 16 counts from the rail: inside the range
        ];
        assert_eq!(clipped_channels(counts, &adc), vec![1, 3]);
        for (i, c) in counts.iter().enumerate() {
            assert_eq!(
                clipped_channels([*c], &adc).len() == 1,
                adc.is_at_rail(*c),
                "{i}"
            );
        }
    }

    #[test]
    fn unsteady_is_relative_to_the_baseline_noise() {
        // Channel 3 is a noisy one (12 counts in the baseline), channel 5 moved.
        let baseline: Vec<f64> = (0..6).map(|c| if c == 3 { 12.0 } else { 1.5 }).collect();
        let quiet: Vec<f64> = baseline.clone();
        assert_eq!(unsteady_channel(&quiet, Some(&baseline)), None);
        let mut moved = baseline.clone();
        moved[5] = 20.0;
        assert_eq!(
            unsteady_channel(&moved, Some(&baseline)),
            Some(Unsteady {
                channel: 5,
                std_counts: 20.0
            })
        );
        // Without a baseline the noisy channel's 12 counts are over the 8-count floor.
        assert_eq!(unsteady_channel(&quiet, None).map(|u| u.channel), Some(3));
        assert_eq!(unsteady_limit(3, Some(&baseline)), 48.0);
        assert_eq!(unsteady_limit(0, Some(&[f64::NAN])), UNSTEADY_STD_COUNTS);
    }

    #[test]
    fn a_noisy_channel_does_not_look_like_a_moved_magnet() {
        // 96 channels at 1.5 counts of noise, sensor 12's three at 12 counts (the simulator's
        // noisy-sensor fault); the magnet does not move.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let level = 30_000.0;
        let sigma = |c: usize| if (33..36).contains(&c) { 12.0 } else { 1.5 };
        let mut frame = |shift: f64, seq: u32| Frame {
            seq,
            device_time_us: seq * 10_000,
            counts: (0..96)
                .map(|c| {
                    let n = Normal::new(0.0, sigma(c)).unwrap().sample(&mut rng);
                    (level + if c == 50 { shift } else { 0.0 } + n).round() as u16
                })
                .collect(),
        };
        let noise: Vec<f64> = (0..96).map(sigma).collect();
        let mut detector =
            StabilityDetector::new(StabilityConfig::default()).with_channel_noise(noise);
        let reference = vec![level; 96];
        let (mut single_frame_alarms, mut window_alarms) = (0, 0);
        for seq in 0..3000 {
            let f = frame(0.0, seq);
            // What comparing one frame with a 30-count threshold would say.
            if f.counts
                .iter()
                .any(|&c| (f64::from(c) - level).abs() > 30.0)
            {
                single_frame_alarms += 1;
            }
            detector.push(&f);
            if detector.moved_from(&reference, 30.0, 8.0) == Some(true) {
                window_alarms += 1;
            }
        }
        assert!(
            single_frame_alarms > 10,
            "the single-frame test would fire: {single_frame_alarms}"
        );
        assert_eq!(window_alarms, 0);
        // A real change of 40 counts on one quiet channel is seen once the window has it.
        for seq in 0..25 {
            detector.push(&frame(40.0, 3000 + seq));
        }
        assert_eq!(detector.moved_from(&reference, 30.0, 8.0), Some(true));
        detector.reset();
        assert_eq!(detector.moved_from(&reference, 30.0, 8.0), None);
    }

    #[test]
    fn capture_mean_and_std_match_a_direct_computation() {
        let frames: Vec<Frame> = [[10u16, 20, 30], [12, 20, 33], [14, 20, 36]]
            .iter()
            .enumerate()
            .map(|(i, c)| Frame {
                seq: i as u32,
                device_time_us: 0,
                counts: c.to_vec(),
            })
            .collect();
        let pose = MagnetPose::new(Vector3::new(0.0, 0.1, 0.0), Vector3::x());
        let c = capture_from_frames(StepKind::Pose, Some(pose), &frames).unwrap();
        assert_eq!(c.n_frames, 3);
        assert_eq!(c.mean_counts, vec![12.0, 20.0, 33.0]);
        let std = c.std_counts.unwrap();
        assert!((std[0] - 2.0).abs() < 1e-12 && std[1] == 0.0 && (std[2] - 3.0).abs() < 1e-12);
        assert_eq!(c.pose, Some(pose));
    }

    #[test]
    fn pose_capture_completes_and_rejects_other_sizes() {
        let mut cap = PoseCapture::new(StepKind::Baseline, None, 2, 1);
        let f = Frame {
            seq: 0,
            device_time_us: 0,
            counts: vec![1, 2, 3],
        };
        assert_eq!(cap.finish(), Err(CaptureError::NoFrames));
        assert_eq!(cap.push(&f), Ok(false));
        assert_eq!(cap.progress(), 0.5);
        assert_eq!(cap.push(&f), Ok(true));
        assert_eq!(cap.push(&f), Ok(true));
        assert_eq!(cap.finish().unwrap().n_frames, 2);
        let wrong = Frame {
            seq: 9,
            device_time_us: 0,
            counts: vec![1; 6],
        };
        assert_eq!(
            cap.push(&wrong),
            Err(CaptureError::ChannelMismatch {
                seq: 9,
                got: 6,
                expected: 3
            })
        );
        assert_eq!(
            capture_from_frames(StepKind::Pose, None, &[]),
            Err(CaptureError::NoFrames)
        );
    }

    #[test]
    fn still_magnet_is_still_and_a_moving_one_is_not() {
        let rig = Rig::default_rig();
        let model = ArrayModel::nominal(&rig);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut det = StabilityDetector::new(StabilityConfig::default());
        let pose = MagnetPose::new(Vector3::new(0.03, 0.12, -0.02), Vector3::y());
        let mut seq = 0;
        // Still for 200 frames: still from the moment the window fills, every frame after.
        for i in 0..200 {
            let s = det.push(&noisy_frame(&model, Some(&pose), seq, &mut rng));
            seq += 1;
            assert_eq!(s.window_full, i >= 24);
            assert_eq!(s.still, i >= 24, "frame {i}: ratio {}", s.spread_ratio);
        }
        // Moving at 5 cm/s (0.5 mm per frame at 100 Hz): not still once it has moved 2.5 mm.
        for i in 1..=100 {
            let p = MagnetPose::new(
                pose.position_m + Vector3::new(0.0005 * f64::from(i), 0.0, 0.0),
                Vector3::y(),
            );
            let s = det.push(&noisy_frame(&model, Some(&p), seq, &mut rng));
            seq += 1;
            if i >= 5 {
                assert!(!s.still, "moving frame {i}: ratio {}", s.spread_ratio);
            }
        }
        // Set down 1 cm further on: still once the window holds only settled frames.
        let settled = MagnetPose::new(pose.position_m + Vector3::new(0.06, 0.0, 0.0), Vector3::y());
        let mut first_still = None;
        for i in 0..100 {
            let s = det.push(&noisy_frame(&model, Some(&settled), seq, &mut rng));
            seq += 1;
            if s.still && first_still.is_none() {
                first_still = Some(i);
            }
        }
        assert_eq!(first_still, Some(24));
    }

    #[test]
    fn per_channel_noise_tolerates_a_noisy_channel() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let loud = Normal::new(0.0, 20.0).unwrap();
        let quiet = Normal::new(0.0, 1.5).unwrap();
        let frames: Vec<Frame> = (0..50)
            .map(|i| Frame {
                seq: i,
                device_time_us: 0,
                counts: vec![
                    (30_000.0f64 + loud.sample(&mut rng)).round() as u16,
                    (30_000.0f64 + quiet.sample(&mut rng)).round() as u16,
                    30_000,
                ],
            })
            .collect();
        let mut plain = StabilityDetector::new(StabilityConfig::default());
        let mut tuned = StabilityDetector::new(StabilityConfig::default())
            .with_channel_noise(vec![20.0, 1.5, 0.0]);
        for f in &frames {
            plain.push(f);
            tuned.push(f);
        }
        assert!(!plain.stability().still);
        assert_eq!(plain.stability().worst_channel, Some(0));
        assert!(tuned.stability().still, "{:?}", tuned.stability());
    }
}

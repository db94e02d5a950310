//! Live localization on a named worker thread with the core's tracker, made by the core's one
//! rule ([`magcal_core::locating_array::LocatingArray::tracker`], as `magcal track` and the
//! Python package make it): every frame goes in
//! through a bounded channel deep enough for the bursts the UI hands over (a UI frame drains
//! several link frames at once), one fix per frame comes out. A frame offered while the queue
//! is full is skipped and counted, and the Track screen says why (locating slower than the
//! frames arrive). The worker also publishes each fix as a JSON-line UDP datagram when asked,
//! so the stream does not depend on the UI being drawn. Dropping the tracker closes its
//! channels, which ends the thread (detached, not joined).

use std::collections::VecDeque;
use std::net::{SocketAddr, UdpSocket};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TrySendError};

use magcal_core::acquisition::frame::Frame;
use magcal_core::localization::{Fix, WorkingVolume};
use magcal_core::locating_array::LocatingArray;
use magcal_core::physics::MagnetPose;
use magcal_core::tracking::{BaselineSummary, FixState, LiveFix, ReZeroOptions};

/// Positions kept for the trail in the track view.
pub const TRAIL_LEN: usize = 300;
/// Frames waiting for the worker: 2.5 s at the firmware's 100 frames/s, so the bursts of a
/// slow UI frame fit and only a locator slower than the link loses frames.
pub const FRAME_QUEUE: usize = 256;
/// Fixes waiting for the UI (it collects them every frame it draws).
const RESULT_QUEUE: usize = 1024;

/// What the worker hands back for one frame.
pub struct TrackResult {
    pub fix: Result<LiveFix, String>,
    pub compute_s: f64,
    /// Fixes sent as datagrams so far, and the last send error.
    pub published: u64,
    pub publish_error: Option<String>,
    /// The baseline under way (0 … 1) after this frame, and the last finished one.
    pub baseline_progress: Option<f64>,
    pub last_baseline: Option<BaselineSummary>,
    /// A re-zero request the core refused.
    pub rezero_error: Option<String>,
}

enum Control {
    Publish(Option<SocketAddr>),
    Baseline(f64),
    ReZero(ReZeroOptions),
}

pub struct Tracker {
    /// What the model is ("calibration of session X", a bundle path…).
    pub label: String,
    /// Where a cold start searches, for the Track screen's fixed axes.
    pub working_volume: WorkingVolume,
    sensor_count: usize,
    tx: Option<Sender<Frame>>,
    control: Option<Sender<Control>>,
    /// Channels left out of the latest fix because they were clipped (a magnet too close).
    pub clipped_channels: Vec<usize>,
    rx: Receiver<TrackResult>,
    handle: Option<JoinHandle<()>>,
    /// The latest frame's result (no magnet, a fix, not converged).
    pub latest_live: Option<LiveFix>,
    /// The latest located fix (converged or not).
    pub latest: Option<Fix>,
    pub last_error: Option<String>,
    /// Converged positions only, since the magnet was last seen placed.
    pub trail: VecDeque<MagnetPose>,
    /// Frames located (any state), and of them without a magnet / not converged.
    pub fixes: u64,
    pub no_magnet: u64,
    pub not_converged: u64,
    pub skipped_frames: u64,
    /// Frames refused because they are not the array's (another sensor count).
    pub refused_frames: u64,
    pub last_compute_s: f64,
    /// The slowest locate of the last second (what decides whether the worker keeps up).
    pub slowest_compute_s: f64,
    /// Where fixes are published, how many went out, and the last send error.
    pub publishing: Option<SocketAddr>,
    pub published: u64,
    pub publish_error: Option<String>,
    fix_times: VecDeque<(Instant, f64)>,
    offer_times: VecDeque<Instant>,
    /// Re-zero: how the tracker follows the background (as last asked), the baseline under
    /// way (0 … 1, `Some(0.0)` from the request until the worker takes its first frame), the
    /// last finished baseline, frames taken into baselines, and the last refusal.
    pub rezero: ReZeroOptions,
    pub baseline_progress: Option<f64>,
    pub last_baseline: Option<BaselineSummary>,
    pub baseline_frames: u64,
    pub rezero_error: Option<String>,
}

impl Tracker {
    /// Tracks with `array` (its readout's rails, its channels' noise, its working volume) as
    /// `magcal track` does by default: the default re-zero and no baseline at the start.
    pub fn start(
        label: String,
        array: &LocatingArray,
        repaint: impl Fn() + Send + 'static,
    ) -> anyhow::Result<Tracker> {
        let rezero = ReZeroOptions::default();
        let mut live = array
            .tracker(rezero, None)
            .with_context(|| format!("cannot track with {label}"))?;
        let working_volume = *live.working_volume();
        let sensor_count = live.sensor_count();
        let (tx, work_rx) = crossbeam_channel::bounded::<Frame>(FRAME_QUEUE);
        let (control_tx, control_rx) = crossbeam_channel::bounded::<Control>(8);
        let (result_tx, rx) = crossbeam_channel::bounded(RESULT_QUEUE);
        let handle = std::thread::Builder::new()
            .name("tracker".into())
            .spawn(move || {
                let started = Instant::now();
                let mut publisher: Option<(UdpSocket, SocketAddr)> = None;
                let mut published = 0u64;
                let mut publish_error: Option<String> = None;
                let mut rezero_error: Option<String> = None;
                loop {
                    for control in control_rx.try_iter() {
                        match control {
                            Control::Publish(to) => {
                                publish_error = None;
                                publisher = to.and_then(|to| match open_publisher(to) {
                                    Ok(socket) => Some((socket, to)),
                                    Err(e) => {
                                        publish_error = Some(e);
                                        None
                                    }
                                });
                            }
                            Control::Baseline(seconds) => {
                                rezero_error =
                                    live.start_baseline(seconds).err().map(|e| e.to_string());
                            }
                            Control::ReZero(options) => {
                                rezero_error =
                                    live.set_rezero(options).err().map(|e| e.to_string());
                            }
                        }
                    }
                    let frame = match work_rx.recv_timeout(Duration::from_millis(200)) {
                        Ok(frame) => frame,
                        Err(RecvTimeoutError::Timeout) => continue,
                        Err(RecvTimeoutError::Disconnected) => break,
                    };
                    let t0 = Instant::now();
                    let t_s = t0.duration_since(started).as_secs_f64();
                    let fix = live
                        .locate_frame(&frame, t_s)
                        // The whole cause chain, as the Track screen shows it.
                        .map_err(|e| format!("{:#}", anyhow::Error::new(e)));
                    if let (Ok(f), Some((socket, to))) = (&fix, &publisher) {
                        match socket.send_to(f.to_json_line().as_bytes(), *to) {
                            Ok(_) => published += 1,
                            Err(e) => publish_error = Some(format!("sending to {to}: {e}")),
                        }
                    }
                    let result = TrackResult {
                        fix,
                        compute_s: t0.elapsed().as_secs_f64(),
                        published,
                        publish_error: publish_error.clone(),
                        baseline_progress: live.baseline_progress(),
                        last_baseline: live.last_baseline().cloned(),
                        rezero_error: rezero_error.clone(),
                    };
                    if result_tx.try_send(result).is_ok() {
                        repaint();
                    }
                }
            })
            .context("cannot start the tracker thread")?;
        Ok(Tracker {
            label,
            working_volume,
            sensor_count,
            tx: Some(tx),
            control: Some(control_tx),
            clipped_channels: Vec::new(),
            rx,
            handle: Some(handle),
            latest_live: None,
            latest: None,
            last_error: None,
            trail: VecDeque::new(),
            fixes: 0,
            no_magnet: 0,
            not_converged: 0,
            skipped_frames: 0,
            refused_frames: 0,
            last_compute_s: 0.0,
            slowest_compute_s: 0.0,
            publishing: None,
            published: 0,
            publish_error: None,
            fix_times: VecDeque::new(),
            offer_times: VecDeque::new(),
            rezero,
            baseline_progress: None,
            last_baseline: None,
            baseline_frames: 0,
            rezero_error: None,
        })
    }

    /// Re-zero: the next `seconds` of frames (the magnet away) become the offsets.
    pub fn start_baseline(&mut self, seconds: f64) {
        self.send_control(Control::Baseline(seconds));
        self.baseline_progress = Some(0.0);
    }

    /// How the tracker follows the background from now on.
    pub fn set_rezero(&mut self, options: ReZeroOptions) {
        self.send_control(Control::ReZero(options));
        self.rezero = options;
    }

    fn send_control(&mut self, control: Control) {
        self.rezero_error = None;
        if let Some(c) = &self.control
            && c.try_send(control).is_err()
        {
            self.rezero_error = Some("the tracker thread did not take the request".into());
        }
    }

    /// Offers one frame from `source_name` (what the Track screen names in a refusal);
    /// skipped (and counted) when the worker's queue is full. A frame of another array is
    /// refused with the core's check ([`magcal_core::tracking::check_frame`], as `magcal track`).
    pub fn offer(&mut self, frame: &Frame, source_name: &str, now: Instant) {
        if let Err(e) = magcal_core::tracking::check_frame(frame, self.sensor_count, source_name) {
            self.refused_frames += 1;
            self.last_error = Some(e.to_string());
            return;
        }
        self.offer_times.push_back(now);
        if let Some(tx) = &self.tx {
            match tx.try_send(frame.clone()) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) => self.skipped_frames += 1,
                Err(TrySendError::Disconnected(_)) => {
                    self.last_error = Some("the tracker thread stopped".into());
                }
            }
        }
    }

    /// Publish every fix as a JSON-line datagram to `to`, or stop (`None`).
    pub fn publish(&mut self, to: Option<SocketAddr>) {
        self.publishing = to;
        self.publish_error = None;
        if let Some(control) = &self.control
            && control.try_send(Control::Publish(to)).is_err()
        {
            self.publish_error = Some("the tracker thread did not take the request".into());
        }
    }

    /// Collects the fixes computed since the last call.
    pub fn poll(&mut self, now: Instant) {
        for r in self.rx.try_iter() {
            self.last_compute_s = r.compute_s;
            self.published = r.published;
            if self.publishing.is_some() {
                self.publish_error = r.publish_error;
            }
            self.fix_times.push_back((now, r.compute_s));
            self.baseline_progress = r.baseline_progress;
            self.last_baseline = r.last_baseline;
            if r.rezero_error.is_some() {
                self.rezero_error = r.rezero_error;
            }
            match r.fix {
                Ok(live) => {
                    self.fixes += 1;
                    self.clipped_channels = live.clipped_channels.clone();
                    match live.state {
                        FixState::Fix => {
                            if let Some(f) = &live.fix {
                                self.trail.push_back(f.pose);
                            }
                            while self.trail.len() > TRAIL_LEN {
                                self.trail.pop_front();
                            }
                        }
                        // The magnet was removed: its next placement starts a new trail.
                        FixState::NoMagnet => {
                            self.no_magnet += 1;
                            self.trail.clear();
                        }
                        FixState::NotConverged => self.not_converged += 1,
                        FixState::Baseline => {
                            self.baseline_frames += 1;
                            self.trail.clear();
                        }
                    }
                    if let Some(f) = &live.fix {
                        self.latest = Some(f.clone());
                    }
                    self.last_error = None;
                    self.latest_live = Some(live);
                }
                Err(e) => self.last_error = Some(e),
            }
        }
        let second_ago = |t: &Instant| now.duration_since(*t) > Duration::from_secs(1);
        while self.fix_times.front().is_some_and(|(t, _)| second_ago(t)) {
            self.fix_times.pop_front();
        }
        while self.offer_times.front().is_some_and(second_ago) {
            self.offer_times.pop_front();
        }
        self.slowest_compute_s = self.fix_times.iter().map(|(_, c)| *c).fold(0.0, f64::max);
    }

    /// Fixes in the last second.
    pub fn fix_rate_hz(&self) -> f64 {
        self.fix_times.len() as f64
    }

    /// Frames offered in the last second (the link's rate as the tracker sees it).
    pub fn frame_rate_hz(&self) -> f64 {
        self.offer_times.len() as f64
    }

    /// Why the tracker does not locate every frame, when it does not: the locate time against
    /// the frame interval, or the queue overflowing.
    pub fn falling_behind(&self) -> Option<String> {
        let rate = self.frame_rate_hz();
        let interval_s = if rate > 0.0 {
            1.0 / rate
        } else {
            f64::INFINITY
        };
        let mean_s = if self.fix_times.is_empty() {
            0.0
        } else {
            self.fix_times.iter().map(|(_, c)| *c).sum::<f64>() / self.fix_times.len() as f64
        };
        (mean_s > interval_s || (self.skipped_frames > 0 && self.fix_rate_hz() < rate)).then(|| {
            format!(
                "not every frame is located: locating takes {:.1} ms, frames arrive every \
                     {:.1} ms ({} frames skipped)",
                mean_s * 1e3,
                interval_s * 1e3,
                self.skipped_frames
            )
        })
    }
}

/// A socket to send fixes from, of `to`'s address family.
fn open_publisher(to: SocketAddr) -> Result<UdpSocket, String> {
    let local: SocketAddr = if to.is_ipv4() {
        ([0, 0, 0, 0], 0).into()
    } else {
        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
    };
    UdpSocket::bind(local).map_err(|e| format!("cannot open a UDP socket for {to}: {e}"))
}

impl Drop for Tracker {
    fn drop(&mut self) {
        // Closing the channel ends the worker's loop within one receive timeout; the thread is
        // detached rather than joined, so stopping never waits on the UI thread.
        self.tx = None;
        self.control = None;
        self.handle.take();
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use magcal_core::rig::Rig;

    fn frame(seq: u32, counts: &[u16]) -> Frame {
        Frame {
            seq,
            device_time_us: 0,
            counts: counts.to_vec(),
        }
    }

    /// Offers `counts` until the tracker's state satisfies `done` (frames offered before may
    /// still be in the queue, so the first fix to arrive need not be this frame's).
    fn fix_until(tracker: &mut Tracker, counts: &[u16], done: impl Fn(&Tracker) -> bool) {
        let start = Instant::now();
        let mut seq = 0;
        while !done(tracker) {
            assert!(start.elapsed() < Duration::from_secs(30), "no such fix");
            seq += 1;
            tracker.offer(&frame(seq, counts), "test", Instant::now());
            std::thread::sleep(Duration::from_millis(5));
            tracker.poll(Instant::now());
        }
    }

    #[test]
    fn a_burst_of_frames_is_located_frame_by_frame() {
        let rig = Rig::default_rig();
        let array = LocatingArray::nominal(&rig);
        let model = array.model.clone();
        let mut tracker = Tracker::start("test".into(), &array, || {}).unwrap();
        let pose = MagnetPose::new(Vector3::new(0.03, 0.12, -0.02), Vector3::x());
        let counts: Vec<u16> = model
            .predict_raw_counts(Some(&pose))
            .iter()
            .map(|&c| c.round().clamp(0.0, rig.readout.max_counts()) as u16)
            .collect();
        // What one UI frame may hand over after a stall: 50 link frames at once.
        let now = Instant::now();
        for seq in 0..50 {
            tracker.offer(&frame(seq, &counts), "test", now);
        }
        let start = Instant::now();
        while tracker.fixes < 50 {
            assert!(
                start.elapsed() < Duration::from_secs(30),
                "{} fixes",
                tracker.fixes
            );
            std::thread::sleep(Duration::from_millis(5));
            tracker.poll(Instant::now());
        }
        assert_eq!(tracker.skipped_frames, 0);
        assert_eq!(tracker.trail.len(), 50);
        let fix = tracker.latest.as_ref().unwrap();
        assert!(
            (fix.pose.position_m - pose.position_m).norm() < 1e-4,
            "{fix:?}"
        );

        // Sensor 7 pinned at the top rail: left out, and said so.
        let mut clipped = counts.clone();
        clipped[18..21].fill(u16::MAX);
        fix_until(&mut tracker, &clipped, |t| {
            t.clipped_channels == [18, 19, 20]
        });
        assert_eq!(tracker.latest.as_ref().unwrap().channels_used, 93);

        // The magnet removed: no magnet, and the trail starts afresh.
        let empty: Vec<u16> = model
            .predict_raw_counts(None)
            .iter()
            .map(|&c| c.round() as u16)
            .collect();
        fix_until(&mut tracker, &empty, |t| {
            t.latest_live
                .as_ref()
                .is_some_and(|l| l.state == FixState::NoMagnet)
        });
        assert!(tracker.trail.is_empty());
    }

    /// The workbench's tracker against `magcal track`'s (the core's
    /// [`LocatingArray::tracker`] with the command's default options), frame by frame on the
    /// same noisy frames: with channels of unequal noise (the weighting and the no-magnet test
    /// depend on it), readings at the rail (the readout decides what is left out) and frames
    /// without a magnet. A tracker made otherwise moves the fixes or changes their state.
    #[test]
    fn the_workbench_locates_every_frame_as_magcal_track_does() {
        let rig = Rig::default_rig();
        let mut array = LocatingArray::nominal(&rig);
        let channels = 3 * rig.sensor_count();
        array.channel_noise_counts = Some((0..channels).map(|c| 1.0 + (c % 5) as f64).collect());
        let mut noise_state: u32 = 0x1234_5678;
        let mut noisy = |pose: Option<&MagnetPose>| -> Vec<u16> {
            array
                .model
                .predict_raw_counts(pose)
                .iter()
                .map(|&c| {
                    noise_state = noise_state.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                    let noise_counts = f64::from((noise_state >> 16) % 9) - 4.0;
                    (c + noise_counts)
                        .round()
                        .clamp(0.0, rig.readout.max_counts()) as u16
                })
                .collect()
        };
        let a = MagnetPose::new(Vector3::new(0.03, 0.12, -0.02), Vector3::x());
        let b = MagnetPose::new(Vector3::new(-0.02, 0.15, 0.01), Vector3::new(0.0, 0.6, 0.8));
        let mut frames: Vec<Vec<u16>> = Vec::new();
        frames.extend((0..8).map(|_| noisy(Some(&a))));
        frames.extend((0..4).map(|_| {
            let mut f = noisy(Some(&a));
            f[18..21].fill(u16::MAX);
            f
        }));
        frames.extend((0..4).map(|_| noisy(None)));
        frames.extend((0..8).map(|_| noisy(Some(&b))));

        let mut command = array.tracker(ReZeroOptions::default(), None).unwrap();
        let mut workbench = Tracker::start("test".into(), &array, || {}).unwrap();
        let mut states = Vec::new();
        for (i, counts) in frames.iter().enumerate() {
            let f = frame(i as u32, counts);
            let expected = command.locate_frame(&f, i as f64 * 0.01).unwrap();
            workbench.offer(&f, "test", Instant::now());
            let start = Instant::now();
            while workbench.fixes < i as u64 + 1 {
                assert!(
                    start.elapsed() < Duration::from_secs(60),
                    "frame {i} not located in 60 s: {:?}",
                    workbench.last_error
                );
                std::thread::sleep(Duration::from_millis(2));
                workbench.poll(Instant::now());
            }
            let got = workbench.latest_live.as_ref().unwrap();
            assert_eq!(got.seq, expected.seq);
            assert_eq!(got.state, expected.state, "frame {i}");
            assert_eq!(got.clipped_channels, expected.clipped_channels, "frame {i}");
            let relative = (got.reduced_chi2 - expected.reduced_chi2).abs()
                / expected.reduced_chi2.abs().max(1e-300);
            assert!(
                relative < 1e-9,
                "frame {i}: no-magnet statistic {} against {}",
                got.reduced_chi2,
                expected.reduced_chi2
            );
            match (&got.fix, &expected.fix) {
                (Some(g), Some(e)) => {
                    let moved_m = (g.pose.position_m - e.pose.position_m).norm();
                    assert!(moved_m < 1e-12, "frame {i}: fixes {moved_m} m apart");
                    assert_eq!(g.converged, e.converged, "frame {i}");
                    assert_eq!(g.channels_used, e.channels_used, "frame {i}");
                }
                (None, None) => {}
                (g, e) => panic!(
                    "frame {i}: a fix {:?} against {:?}",
                    g.is_some(),
                    e.is_some()
                ),
            }
            states.push(got.state);
        }
        // The frames did exercise what the test is for.
        assert!(
            states[..12].iter().all(|s| *s == FixState::Fix),
            "{states:?}"
        );
        assert!(states[12..16].contains(&FixState::NoMagnet), "{states:?}");
        assert_eq!(workbench.skipped_frames, 0);
    }
}

//! The plumbing every frame source shares: the named reader thread, the bounded frame
//! channel, the status the owner reads, requests, raw recording and stop-and-join on drop.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, SendTimeoutError, Sender, TrySendError};

use crate::acquisition::codec::DecoderStats;
use crate::acquisition::frame::Frame;
use crate::acquisition::link_decoder::LinkDecoder;
use crate::acquisition::link_probe::FIRST_BYTES_MAX;
use crate::acquisition::raw::RawRecorder;
use crate::acquisition::source::{
    FRAME_CHANNEL_CAPACITY, LinkState, RawLogStatus, SourceRequest, SourceStats, SourceStatus,
};
use crate::acquisition::text::TextStats;

/// State shared between a source's owner and its thread.
pub(crate) struct Shared {
    status: Mutex<SourceStatus>,
    sensor_count: AtomicUsize,
    stop: AtomicBool,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, SourceStatus> {
        // A panic while holding the lock leaves plain data behind; keep reporting it.
        self.status.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Owner side: what a source struct holds.
pub(crate) struct SourceHandle {
    frames: Receiver<Frame>,
    shared: Arc<Shared>,
    requests: Option<Sender<SourceRequest>>,
    thread: Option<JoinHandle<()>>,
}

impl SourceHandle {
    /// Starts `body` on a thread called `thread_name`.
    pub(crate) fn spawn(
        thread_name: &str,
        description: String,
        sensor_count: usize,
        body: impl FnOnce(SourceContext) + Send + 'static,
    ) -> std::io::Result<SourceHandle> {
        let (frame_tx, frame_rx) = crossbeam_channel::bounded(FRAME_CHANNEL_CAPACITY);
        let (request_tx, request_rx) = crossbeam_channel::bounded(64);
        let shared = Arc::new(Shared {
            status: Mutex::new(SourceStatus {
                state: LinkState::Connecting,
                stats: SourceStats::default(),
                description,
            }),
            sensor_count: AtomicUsize::new(sensor_count),
            stop: AtomicBool::new(false),
        });
        let ctx = SourceContext {
            frames: frame_tx,
            shared: shared.clone(),
            requests: request_rx,
            rate: RateMeter::new(Instant::now()),
            recorder: None,
            requests_closed: false,
            held_raw_log: None,
            raw_paused: false,
        };
        let thread = std::thread::Builder::new()
            .name(thread_name.to_string())
            .spawn(move || body(ctx))?;
        Ok(SourceHandle {
            frames: frame_rx,
            shared,
            requests: Some(request_tx),
            thread: Some(thread),
        })
    }

    pub(crate) fn frames(&self) -> &Receiver<Frame> {
        &self.frames
    }

    pub(crate) fn status(&self) -> SourceStatus {
        self.shared.lock().clone()
    }

    pub(crate) fn request(&self, request: SourceRequest) {
        if let Some(tx) = &self.requests {
            // A full request queue means the thread is far behind; dropping a request beats
            // blocking the caller (the UI).
            let _ = tx.try_send(request);
        }
    }

    pub(crate) fn sensor_count(&self) -> usize {
        self.shared.sensor_count.load(Ordering::Relaxed)
    }
}

/// The one [`FrameSource`](crate::acquisition::source::FrameSource) of a source that is a
/// worker thread: `$source` (serial, simulated, replay) forwards everything to its
/// `handle: SourceHandle`.
macro_rules! frame_source_of_handle {
    ($source:ty) => {
        impl $crate::acquisition::source::FrameSource for $source {
            fn frames(&self) -> &crossbeam_channel::Receiver<$crate::acquisition::frame::Frame> {
                self.handle.frames()
            }
            fn status(&self) -> $crate::acquisition::source::SourceStatus {
                self.handle.status()
            }
            fn request(&self, request: $crate::acquisition::source::SourceRequest) {
                self.handle.request(request)
            }
            /// The configured count, or that of the first frame received (0 before it).
            fn sensor_count(&self) -> usize {
                self.handle.sensor_count()
            }
        }
    };
}
pub(crate) use frame_source_of_handle;

impl Drop for SourceHandle {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        // Closing the request channel wakes a thread waiting on it.
        self.requests = None;
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Thread side: everything a source's reader loop needs.
pub(crate) struct SourceContext {
    frames: Sender<Frame>,
    shared: Arc<Shared>,
    requests: Receiver<SourceRequest>,
    rate: RateMeter,
    recorder: Option<RawRecorder>,
    requests_closed: bool,
    /// Set by a source whose byte stream is not open yet (a serial port): a raw log asked
    /// for meanwhile starts when it opens, so a port that never opens leaves no file.
    held_raw_log: Option<Option<PathBuf>>,
    /// [`SourceRequest::PauseRawLog`]: applies to every raw log this source starts.
    raw_paused: bool,
}

impl SourceContext {
    pub(crate) fn stopping(&self) -> bool {
        self.shared.stop.load(Ordering::Relaxed)
    }

    pub(crate) fn set_state(&self, state: LinkState) {
        let mut status = self.shared.lock();
        if status.state != state {
            status.state = state;
        }
    }

    pub(crate) fn state(&self) -> LinkState {
        self.shared.lock().state.clone()
    }

    pub(crate) fn update_stats(&self, f: impl FnOnce(&mut SourceStats)) {
        f(&mut self.shared.lock().stats);
    }

    pub(crate) fn set_sensor_count(&self, n: usize) {
        self.shared.sensor_count.store(n, Ordering::Relaxed);
    }

    /// Copies the decoder's counters into the status.
    pub(crate) fn publish_decoder_stats(&self, d: &DecoderStats) {
        self.update_stats(|s| {
            s.bytes = d.bytes;
            s.crc_errors = d.crc_errors;
            s.version_errors = d.version_errors;
            s.size_errors = d.size_errors;
            s.other_size_frames = d.other_size_frames;
            s.other_size_sensors = d.other_size_sensors;
            s.resyncs = d.resyncs;
            s.discarded_bytes = d.discarded_bytes;
            s.lost_frames = d.lost_frames;
            s.duplicate_frames = d.duplicate_frames;
            s.sequence_restarts = d.sequence_restarts;
        });
    }

    /// Copies the text decoder's counters into the status (frames are counted on delivery).
    pub(crate) fn publish_text_stats(&self, t: &TextStats) {
        self.update_stats(|s| {
            s.bytes = t.bytes;
            s.discarded_bytes = t.discarded_bytes;
            s.discarded_lines = t.discarded.total();
            s.discarded_by_reason = t.discarded;
            s.values_at_rail = t.values_at_rail;
        });
    }

    /// Copies whichever decoder's counters into the status.
    pub(crate) fn publish_link_stats(&self, decoder: &LinkDecoder) {
        match decoder {
            LinkDecoder::V1(d) => self.publish_decoder_stats(d.stats()),
            LinkDecoder::Text(d) => self.publish_text_stats(d.stats()),
        }
    }

    /// Keeps the start of a connection's bytes (bounded) for the link probe.
    pub(crate) fn keep_first_bytes(&self, bytes: &[u8]) {
        let mut status = self.shared.lock();
        let kept = &mut status.stats.first_bytes;
        let room = FIRST_BYTES_MAX.saturating_sub(kept.len());
        kept.extend_from_slice(&bytes[..room.min(bytes.len())]);
    }

    /// A new connection: the probe looks at its bytes afresh.
    pub(crate) fn clear_first_bytes(&self) {
        self.update_stats(|s| s.first_bytes.clear());
    }

    /// Hands a frame to the consumer without ever blocking; a full channel drops it.
    pub(crate) fn deliver(&mut self, frame: Frame) {
        let dropped = match self.frames.try_send(frame) {
            Ok(()) => false,
            Err(TrySendError::Full(_)) => true,
            // The owner holds the receiver until it has joined this thread, so this cannot
            // happen; if it did, nobody is listening anyway.
            Err(TrySendError::Disconnected(_)) => false,
        };
        self.count_frame(dropped);
    }

    /// Hands a frame over, waiting while the channel is full (replay as fast as the consumer
    /// takes frames). Returns false when the source is stopping.
    pub(crate) fn deliver_waiting(&mut self, frame: Frame) -> bool {
        let mut frame = frame;
        loop {
            match self.frames.send_timeout(frame, Duration::from_millis(50)) {
                Ok(()) => {
                    self.count_frame(false);
                    return true;
                }
                Err(SendTimeoutError::Timeout(f)) => {
                    if self.stopping() {
                        return false;
                    }
                    self.handle_requests();
                    frame = f;
                }
                Err(SendTimeoutError::Disconnected(_)) => return false,
            }
        }
    }

    fn count_frame(&mut self, dropped: bool) {
        let now = Instant::now();
        self.rate.record(now);
        let rate = self.rate.rate_hz(now);
        self.update_stats(|s| {
            s.frames += 1;
            if dropped {
                s.dropped_frames += 1;
            }
            s.frame_rate_hz = rate;
        });
        if self.rate.take_refresh() {
            self.refresh_slow_stats();
        }
    }

    /// Call now and then when no frames arrive so the rate decays and CPU time updates.
    pub(crate) fn tick(&mut self) {
        let now = Instant::now();
        let rate = self.rate.rate_hz(now);
        self.update_stats(|s| s.frame_rate_hz = rate);
        if self.rate.take_refresh() {
            self.refresh_slow_stats();
        }
    }

    fn refresh_slow_stats(&mut self) {
        let cpu = thread_cpu_time_s().unwrap_or(0.0);
        self.update_stats(|s| s.reader_cpu_s = cpu);
    }

    fn raw_log_status(&self) -> Option<RawLogStatus> {
        self.recorder.as_ref().map(|r| RawLogStatus {
            path: r.path().to_path_buf(),
            bytes: r.bytes_written(),
            recording: true,
            error: None,
        })
    }

    /// Starts recording raw bytes to `path` (or stops, with `None`).
    pub(crate) fn start_raw_log(&mut self, path: Option<&std::path::Path>) {
        self.stop_raw_log();
        let Some(path) = path else { return };
        match RawRecorder::create(path).and_then(|mut r| {
            r.set_paused(self.raw_paused)?;
            Ok(r)
        }) {
            Ok(r) => {
                self.recorder = Some(r);
                let raw = self.raw_log_status();
                self.update_stats(|s| s.raw_log = raw);
            }
            Err(e) => self.raw_log_failed(path.to_path_buf(), 0, e.to_string()),
        }
    }

    fn stop_raw_log(&mut self) {
        if let Some(mut r) = self.recorder.take() {
            let path = r.path().to_path_buf();
            let bytes = r.bytes_written();
            let error = r.flush().err().map(|e| e.to_string());
            self.update_stats(|s| {
                s.raw_log = Some(RawLogStatus {
                    path,
                    bytes,
                    recording: false,
                    error,
                })
            });
        }
    }

    fn raw_log_failed(&mut self, path: PathBuf, bytes: u64, message: String) {
        self.recorder = None;
        self.update_stats(|s| {
            s.raw_log = Some(RawLogStatus {
                path,
                bytes,
                recording: false,
                error: Some(message),
            })
        });
    }

    fn after_raw_write(&mut self, result: Result<(), crate::acquisition::raw::RawLogError>) {
        let Some(r) = &self.recorder else { return };
        let (path, bytes) = (r.path().to_path_buf(), r.bytes_written());
        match result {
            Ok(()) => self.update_stats(|s| {
                if let Some(raw) = &mut s.raw_log {
                    raw.bytes = bytes;
                }
            }),
            Err(e) => self.raw_log_failed(path, bytes, e.to_string()),
        }
    }

    /// Appends bytes exactly as they arrived to the raw log, if one is open.
    pub(crate) fn record_bytes(&mut self, bytes: &[u8]) {
        if let Some(r) = &mut self.recorder {
            let result = r.write_bytes(bytes);
            self.after_raw_write(result);
        }
    }

    /// Appends the v1 encoding of a frame to the raw log (sources without a byte stream).
    pub(crate) fn record_frame(&mut self, frame: &Frame) {
        if let Some(r) = &mut self.recorder {
            let result = r.write_frame(frame);
            self.after_raw_write(result);
        }
    }

    /// Handles requests common to all sources; returns the rest in arrival order.
    pub(crate) fn handle_requests(&mut self) -> Vec<SourceRequest> {
        let mut rest = Vec::new();
        while let Ok(r) = self.requests.try_recv() {
            self.handle_one(r, &mut rest);
        }
        rest
    }

    /// Raw-log requests wait (the latest one wins) until [`SourceContext::release_raw_log`].
    pub(crate) fn hold_raw_log(&mut self) {
        self.held_raw_log.get_or_insert(None);
    }

    /// Asks for a raw log that starts when the stream opens (after [`Self::hold_raw_log`]).
    pub(crate) fn request_held_raw_log(&mut self, path: PathBuf) {
        self.held_raw_log = Some(Some(path));
    }

    /// The byte stream is open: start the raw log asked for while it was held, if any.
    pub(crate) fn release_raw_log(&mut self) {
        if let Some(Some(path)) = self.held_raw_log.take() {
            self.start_raw_log(Some(&path));
        }
    }

    fn handle_one(&mut self, request: SourceRequest, rest: &mut Vec<SourceRequest>) {
        match request {
            SourceRequest::RecordRaw(path) if self.held_raw_log.is_some() => {
                self.held_raw_log = Some(path)
            }
            SourceRequest::RecordRaw(path) => self.start_raw_log(path.as_deref()),
            SourceRequest::PauseRawLog(paused) => {
                self.raw_paused = paused;
                if let Some(r) = &mut self.recorder {
                    let result = r.set_paused(paused);
                    self.after_raw_write(result);
                }
            }
            other => rest.push(other),
        }
    }

    /// Sleeps up to `duration`, waking early when the source is stopped. Requests that arrive
    /// meanwhile are handled or returned.
    pub(crate) fn sleep(&mut self, duration: Duration) -> Vec<SourceRequest> {
        let deadline = Instant::now() + duration;
        let mut rest = Vec::new();
        loop {
            if self.stopping() {
                return rest;
            }
            let now = Instant::now();
            if now >= deadline {
                return rest;
            }
            if self.requests_closed {
                // The owner is gone; poll the stop flag instead of spinning.
                std::thread::sleep((deadline - now).min(Duration::from_millis(20)));
                continue;
            }
            match self.requests.recv_timeout(deadline - now) {
                Ok(r) => self.handle_one(r, &mut rest),
                Err(RecvTimeoutError::Timeout) => return rest,
                Err(RecvTimeoutError::Disconnected) => self.requests_closed = true,
            }
        }
    }
}

impl Drop for SourceContext {
    fn drop(&mut self) {
        self.stop_raw_log();
    }
}

/// Frames per second over windows of about a second.
struct RateMeter {
    window_start: Instant,
    count: u64,
    rate_hz: f64,
    refresh: bool,
}

impl RateMeter {
    const WINDOW: Duration = Duration::from_millis(1000);

    fn new(now: Instant) -> Self {
        RateMeter {
            window_start: now,
            count: 0,
            rate_hz: 0.0,
            refresh: false,
        }
    }

    fn record(&mut self, now: Instant) {
        self.roll(now);
        self.count += 1;
    }

    fn rate_hz(&mut self, now: Instant) -> f64 {
        self.roll(now);
        self.rate_hz
    }

    fn roll(&mut self, now: Instant) {
        let elapsed = now.saturating_duration_since(self.window_start);
        if elapsed >= Self::WINDOW {
            self.rate_hz = self.count as f64 / elapsed.as_secs_f64();
            self.count = 0;
            self.window_start = now;
            self.refresh = true;
        }
    }

    /// True once per window: time to refresh the slower statistics.
    fn take_refresh(&mut self) -> bool {
        std::mem::take(&mut self.refresh)
    }
}

/// CPU time the calling thread has used, in seconds.
pub fn thread_cpu_time_s() -> Option<f64> {
    #[cfg(unix)]
    {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: clock_gettime writes into the timespec we own; the clock id is a constant.
        let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
        if rc == 0 {
            return Some(ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9);
        }
        None
    }
    #[cfg(not(unix))]
    {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_meter_reports_frames_per_second_per_window() {
        let t0 = Instant::now();
        let mut m = RateMeter::new(t0);
        for i in 0..100 {
            m.record(t0 + Duration::from_millis(10 * i));
        }
        let r = m.rate_hz(t0 + Duration::from_millis(1000));
        assert!((r - 100.0).abs() < 1e-9, "{r}");
        assert!(m.take_refresh());
        assert!(!m.take_refresh());
        // No frames for a window: the rate falls to zero.
        assert_eq!(m.rate_hz(t0 + Duration::from_millis(2500)), 0.0);
    }

    #[test]
    fn thread_cpu_time_grows_with_work() {
        let Some(before) = thread_cpu_time_s() else {
            return;
        };
        let mut x = 0u64;
        for i in 0..20_000_000u64 {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(i);
        }
        std::hint::black_box(x);
        let after = thread_cpu_time_s().unwrap_or(before);
        assert!(after > before);
    }

    #[test]
    fn a_full_channel_counts_drops_instead_of_blocking() {
        let handle = SourceHandle::spawn("test-source", "test".into(), 1, |mut ctx| {
            for seq in 0..(FRAME_CHANNEL_CAPACITY as u32 + 10) {
                ctx.deliver(Frame {
                    seq,
                    device_time_us: 0,
                    counts: vec![0; 3],
                });
            }
            ctx.set_state(LinkState::Finished);
        })
        .unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        while handle.status().state != LinkState::Finished && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        let status = handle.status();
        assert_eq!(status.stats.frames, FRAME_CHANNEL_CAPACITY as u64 + 10);
        assert_eq!(status.stats.dropped_frames, 10);
        assert_eq!(handle.frames().len(), FRAME_CHANNEL_CAPACITY);
        assert_eq!(handle.frames().try_recv().map(|f| f.seq), Ok(0));
    }

    #[test]
    fn dropping_the_handle_stops_a_sleeping_thread_quickly() {
        let handle = SourceHandle::spawn("test-sleeper", "test".into(), 1, |mut ctx| {
            while !ctx.stopping() {
                ctx.sleep(Duration::from_secs(60));
            }
        })
        .unwrap();
        let t0 = Instant::now();
        drop(handle);
        assert!(t0.elapsed() < Duration::from_secs(5));
    }
}

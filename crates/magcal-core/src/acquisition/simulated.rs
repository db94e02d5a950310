//! The in-process simulator as a [`FrameSource`](crate::acquisition::source::FrameSource): the virtual rig sampled at a steady rate,
//! with the magnet wherever the app puts it ([`SourceRequest::PlaceMagnet`]) or moved by hand
//! along a freehand path ([`SourceRequest::MoveMagnetFreehand`]).

use std::time::{Duration, Instant};

use crate::acquisition::SourceError;
use crate::acquisition::device::Firmware;
use crate::acquisition::source::{LinkState, SourceRequest};
use crate::acquisition::worker::{SourceContext, SourceHandle};
use crate::rig::Rig;
use crate::simulator::{SimConfig, VirtualRig};

/// The firmware's normal rate (SPEC §9).
pub const DEFAULT_RATE_HZ: f64 = 100.0;
/// Falling further behind than this many frames (a suspended laptop) restarts the schedule
/// instead of producing a burst.
const MAX_LAG_FRAMES: u32 = 10;

/// Frame rates the simulator runs at: a frame every 10 s at the slowest.
pub const MIN_RATE_HZ: f64 = 0.1;
pub const MAX_RATE_HZ: f64 = 10_000.0;

pub struct SimulatedSource {
    handle: SourceHandle,
}

impl SimulatedSource {
    /// A virtual rig built from `rig` and `config`, sampled at `rate_hz` ([`MIN_RATE_HZ`] …
    /// [`MAX_RATE_HZ`]).
    pub fn new(rig: Rig, config: SimConfig, rate_hz: f64) -> Result<SimulatedSource, SourceError> {
        Self::from_virtual_rig(VirtualRig::new(rig, config), rate_hz)
    }

    /// Wraps a virtual rig that already exists (e.g. with the magnet placed).
    pub fn from_virtual_rig(rig: VirtualRig, rate_hz: f64) -> Result<SimulatedSource, SourceError> {
        // A rate near 0 would make the frame period overflow a Duration (1e-300 Hz).
        if !(MIN_RATE_HZ..=MAX_RATE_HZ).contains(&rate_hz) {
            return Err(SourceError::Config(format!(
                "simulator rate {rate_hz} Hz is outside {MIN_RATE_HZ} … {MAX_RATE_HZ} Hz"
            )));
        }
        let description = format!(
            "simulator seed {}, {} Hz",
            rig.config().seed,
            format_rate(rate_hz)
        );
        let sensor_count = rig.sensor_count();
        let handle =
            SourceHandle::spawn("simulator-source", description, sensor_count, move |ctx| {
                run(ctx, rig, rate_hz)
            })
            .map_err(|source| SourceError::Spawn {
                name: "simulator-source".into(),
                source,
            })?;
        Ok(SimulatedSource { handle })
    }
}

fn format_rate(rate_hz: f64) -> String {
    if rate_hz.fract() == 0.0 {
        format!("{rate_hz:.0}")
    } else {
        format!("{rate_hz}")
    }
}

crate::acquisition::worker::frame_source_of_handle!(SimulatedSource);

fn run(mut ctx: SourceContext, mut rig: VirtualRig, rate_hz: f64) {
    // The rate was checked; a period a Duration cannot hold still ends the thread, not panics.
    let Ok(period) = Duration::try_from_secs_f64(1.0 / rate_hz) else {
        ctx.set_state(LinkState::Error(format!(
            "simulator rate {rate_hz} Hz gives no frame period"
        )));
        return;
    };
    let mut firmware = Firmware::new(rate_hz);
    let mut start = Instant::now();
    // The virtual rig's clock follows the wall clock, so its offsets drift in real time.
    let clock = Instant::now();
    let mut k: u32 = 0;
    // The freehand path the magnet follows, and when (on `clock`) it started.
    let mut freehand: Option<(crate::freehand_path::FreehandPath, f64)> = None;
    ctx.set_state(LinkState::Streaming);
    while !ctx.stopping() {
        let due = start + period * k;
        let now = Instant::now();
        let requests = if due > now {
            ctx.sleep(due - now)
        } else {
            if now - due > period * MAX_LAG_FRAMES {
                start = now;
                k = 0;
            }
            ctx.handle_requests()
        };
        for r in requests {
            match r {
                SourceRequest::PlaceMagnet(pose) => {
                    freehand = None;
                    rig.place_magnet(pose);
                }
                SourceRequest::MoveMagnetFreehand { seed } => {
                    let volume = rig.nominal_rig().working_volume(&[]).0;
                    let path = crate::freehand_path::FreehandPath::random(
                        &volume,
                        seed,
                        crate::freehand_path::HAND_FREQUENCY_HZ,
                    );
                    freehand = Some((path, clock.elapsed().as_secs_f64()));
                }
                _ => {}
            }
        }
        if ctx.stopping() || Instant::now() < start + period * k {
            continue;
        }
        let now_s = clock.elapsed().as_secs_f64();
        if let Some((path, started_s)) = &freehand {
            rig.set_true_pose(Some(path.pose_at(now_s - started_s)));
        }
        rig.set_time_s(now_s);
        let frame = firmware.next_frame(rig.frame_counts());
        ctx.record_frame(&frame);
        ctx.deliver(frame);
        k = k.wrapping_add(1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::frame::Frame;
    use crate::acquisition::source::FrameSource;
    use crate::physics::MagnetPose;
    use nalgebra::Vector3;

    fn mean_abs_change(a: &Frame, b: &Frame) -> f64 {
        a.counts
            .iter()
            .zip(&b.counts)
            .map(|(x, y)| (f64::from(*x) - f64::from(*y)).abs())
            .sum::<f64>()
            / a.counts.len() as f64
    }

    #[test]
    fn streams_at_its_rate_and_moves_the_magnet_on_request() {
        let source = SimulatedSource::new(Rig::default_rig(), SimConfig::default(), 200.0).unwrap();
        assert_eq!(source.sensor_count(), 32);
        let rx = source.frames();
        let first = rx.recv_timeout(Duration::from_secs(5)).unwrap();
        assert_eq!(first.counts.len(), 96);
        let removed = rx.recv_timeout(Duration::from_secs(5)).unwrap();
        // Noise only between two frames without a magnet.
        assert!(mean_abs_change(&first, &removed) < 5.0);
        let pose = MagnetPose::new(Vector3::new(0.0, 0.1, 0.0), Vector3::x());
        source.request(SourceRequest::PlaceMagnet(Some(pose)));
        let deadline = Instant::now() + Duration::from_secs(5);
        let mut moved = false;
        while Instant::now() < deadline {
            let f = rx.recv_timeout(Duration::from_secs(5)).unwrap();
            if mean_abs_change(&removed, &f) > 50.0 {
                moved = true;
                break;
            }
        }
        assert!(moved, "placing the magnet changes the counts");
        let status = source.status();
        assert_eq!(status.state, LinkState::Streaming);
        assert!(status.description.contains("seed 1"));
        // Sequence numbers are consecutive.
        let a = rx.recv_timeout(Duration::from_secs(5)).unwrap();
        let b = rx.recv_timeout(Duration::from_secs(5)).unwrap();
        assert_eq!(b.seq, a.seq.wrapping_add(1));
        assert_eq!(b.device_time_us - a.device_time_us, 5_000);
    }

    #[test]
    fn a_paused_raw_log_writes_nothing_until_resumed() {
        use crate::acquisition::codec::frame_len;
        use crate::acquisition::raw::RawRecorder;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("frames.v1");
        let source =
            SimulatedSource::new(Rig::default_rig(), SimConfig::default(), 1000.0).unwrap();
        // Paused first, so every frame the log sees is paused.
        source.request(SourceRequest::PauseRawLog(true));
        source.request(SourceRequest::RecordRaw(Some(path.clone())));
        let rx = source.frames();
        let deadline = Instant::now() + Duration::from_secs(5);
        while source.status().stats.raw_log.is_none() && Instant::now() < deadline {
            rx.recv_timeout(Duration::from_secs(5)).unwrap();
        }
        // Frames made before the log started may still wait in the channel.
        let _ = rx.try_iter().count();
        // More idle frames than the ring holds (400 × 206 bytes): the file stays empty.
        for _ in 0..400 {
            rx.recv_timeout(Duration::from_secs(5)).unwrap();
        }
        assert_eq!(std::fs::metadata(&path).unwrap().len(), 0);
        assert_eq!(source.status().stats.raw_log.unwrap().bytes, 0);
        // Resumed: the last RING_BYTES (what led up to now), then whole frames.
        source.request(SourceRequest::PauseRawLog(false));
        let deadline = Instant::now() + Duration::from_secs(5);
        while source.status().stats.raw_log.is_some_and(|r| r.bytes == 0)
            && Instant::now() < deadline
        {
            rx.recv_timeout(Duration::from_secs(5)).unwrap();
        }
        drop(source);
        let len = std::fs::metadata(&path).unwrap().len() as usize;
        assert!(len >= RawRecorder::RING_BYTES, "{len}");
        assert_eq!((len - RawRecorder::RING_BYTES) % frame_len(32), 0, "{len}");
    }

    #[test]
    fn a_freehand_request_moves_the_magnet_until_it_is_placed() {
        let source = SimulatedSource::new(Rig::default_rig(), SimConfig::default(), 500.0).unwrap();
        let rx = source.frames();
        let away = rx.recv_timeout(Duration::from_secs(5)).unwrap();
        source.request(SourceRequest::MoveMagnetFreehand { seed: 3 });
        // The magnet arrives, then keeps moving: frames half a second apart differ.
        let mut frames = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(10);
        while frames.len() < 600 && Instant::now() < deadline {
            frames.push(rx.recv_timeout(Duration::from_secs(5)).unwrap());
        }
        let (first, last) = (&frames[100], &frames[frames.len() - 1]);
        assert!(mean_abs_change(&away, first) > 50.0, "the magnet is near");
        assert!(mean_abs_change(first, last) > 5.0, "the magnet moves");
        // Slowly: consecutive frames differ far less than the magnet's whole signal.
        let step = mean_abs_change(&frames[300], &frames[301]);
        assert!(step < mean_abs_change(&away, first) / 20.0, "{step}");
        // Placing it (away) ends the path.
        source.request(SourceRequest::PlaceMagnet(None));
        let deadline = Instant::now() + Duration::from_secs(5);
        let mut back = false;
        while Instant::now() < deadline {
            let f = rx.recv_timeout(Duration::from_secs(5)).unwrap();
            if mean_abs_change(&away, &f) < 5.0 {
                back = true;
                break;
            }
        }
        assert!(back, "the magnet is away again");
    }

    #[test]
    fn a_bad_rate_is_refused() {
        for rate in [0.0, -1.0, f64::NAN, 1e6, 1e-300, 0.01] {
            assert!(SimulatedSource::new(Rig::default_rig(), SimConfig::default(), rate).is_err());
        }
    }
}

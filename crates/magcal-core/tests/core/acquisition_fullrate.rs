//! Manual measurement (ignored in CI): the virtual device at full link rate (440 frames/s)
//! through a pseudo-terminal for 60 s. No frame may be lost by the host; prints the reader
//! thread's CPU use.
//!
//!     cargo test --release -p magcal-core --test core acquisition_fullrate -- --ignored --nocapture
//!
//! `MAGCAL_FULLRATE_SECONDS` shortens or lengthens the run.
#![cfg(unix)]

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use magcal_core::acquisition::device::{MagnetScript, RunLimits, VirtualDevice, run_device};
use magcal_core::acquisition::serial::{SerialConfig, SerialSource};
use magcal_core::acquisition::source::{FrameSource, LinkState};
use magcal_core::physics::MagnetPose;
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, VirtualRig};
use nalgebra::Vector3;
use serialport::{SerialPort, TTYPort};

#[test]
#[ignore = "60 s manual measurement; run with --ignored --nocapture"]
fn full_rate_for_a_minute_loses_nothing() {
    let seconds: f64 = std::env::var("MAGCAL_FULLRATE_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60.0);
    let rate_hz = 440.0;
    let (mut master, slave) = TTYPort::pair().expect("pseudo-terminal pair");
    master.set_timeout(Duration::from_millis(20)).unwrap();
    let path = slave.name().expect("slave path");
    let mut config = SerialConfig::new(&path);
    config.sensor_count = Some(32);
    let source = SerialSource::open(config).unwrap();
    // Let the reader open the port before the first byte goes out.
    std::thread::sleep(Duration::from_millis(300));

    let pose = MagnetPose::new(Vector3::new(0.02, 0.15, -0.01), Vector3::new(1.0, 1.0, 0.0));
    let rig = VirtualRig::new(Rig::default_rig(), SimConfig::default());
    let mut device = VirtualDevice::new(rig, rate_hz, MagnetScript::Hold(Some(pose)));
    let stop = Arc::new(AtomicBool::new(false));
    let device_stop = stop.clone();
    let limits = RunLimits {
        max_frames: Some((seconds * rate_hz).round() as u64),
        max_duration: None,
    };
    let device_thread = std::thread::Builder::new()
        .name("fullrate-device".into())
        .spawn(move || {
            let stats = run_device(
                &mut device,
                &mut master,
                "pty",
                &device_stop,
                limits,
                &mut |_| {},
            );
            (stats, master, slave)
        })
        .unwrap();

    let start = Instant::now();
    let mut received = 0u64;
    let mut last_seq = None;
    let mut out_of_order = 0u64;
    while !device_thread.is_finished() || !source.frames().is_empty() {
        if let Ok(f) = source.frames().recv_timeout(Duration::from_millis(100)) {
            if let Some(prev) = last_seq
                && f.seq != u32::wrapping_add(prev, 1)
            {
                out_of_order += 1;
            }
            last_seq = Some(f.seq);
            received += 1;
        }
    }
    let streamed_s = start.elapsed().as_secs_f64();
    let (device_stats, _master, _slave) = device_thread.join().unwrap();
    let device_stats = device_stats.unwrap();
    // Let the reader take the last bytes and refresh its counters.
    let deadline = Instant::now() + Duration::from_secs(3);
    while source.status().stats.frames < device_stats.frames && Instant::now() < deadline {
        received += source.frames().try_iter().count() as u64;
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(1100));
    received += source.frames().try_iter().count() as u64;
    let elapsed = streamed_s;
    let status = source.status();
    assert_eq!(
        status.state,
        LinkState::Stalled,
        "quiet after the device stopped"
    );
    let s = &status.stats;
    println!(
        "device: {} frames in {elapsed:.1} s ({:.1} frames/s), {} bytes, {} not taken, {} skipped",
        device_stats.frames,
        device_stats.frames as f64 / elapsed,
        device_stats.bytes_written,
        device_stats.bytes_not_written,
        device_stats.frames_skipped
    );
    println!(
        "host: {} frames received, {} lost, {} CRC errors, {} resyncs, {} discarded bytes, {} \
         dropped, {} out of order",
        received,
        s.lost_frames,
        s.crc_errors,
        s.resyncs,
        s.discarded_bytes,
        s.dropped_frames,
        out_of_order
    );
    println!(
        "reader thread CPU: {:.3} s over {elapsed:.1} s = {:.2} % of one core",
        s.reader_cpu_s,
        100.0 * s.reader_cpu_s / elapsed
    );
    assert_eq!(device_stats.frames_skipped, 0, "the device fell behind");
    assert_eq!(
        device_stats.bytes_not_written, 0,
        "the host did not keep up"
    );
    assert_eq!(received, device_stats.frames);
    assert_eq!((s.lost_frames, s.crc_errors, s.dropped_frames), (0, 0, 0));
    assert_eq!(out_of_order, 0);
}

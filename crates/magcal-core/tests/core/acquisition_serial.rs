//! The serial source through real pseudo-terminal pairs: device → port → decoder.
#![cfg(unix)]

use std::io::Write;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use magcal_core::acquisition::codec::{encode_frame, frame_len};
use magcal_core::acquisition::device::Firmware;
use magcal_core::acquisition::frame::Frame;
use magcal_core::acquisition::replay::{ReplayConfig, ReplaySource, ReplaySpeed};
use magcal_core::acquisition::serial::{SerialConfig, SerialSource};
use magcal_core::acquisition::source::{FrameSource, LinkState, SourceStatus};
use serialport::{SerialPort, TTYPort};

/// Polls `cond` every 5 ms for up to `timeout`, draining frames into `frames`.
fn wait_for(
    source: &SerialSource,
    frames: &mut Vec<Frame>,
    timeout: Duration,
    mut cond: impl FnMut(&SourceStatus, &[Frame]) -> bool,
) -> SourceStatus {
    let deadline = Instant::now() + timeout;
    loop {
        frames.extend(source.frames().try_iter());
        let status = source.status();
        if cond(&status, frames) || Instant::now() >= deadline {
            return status;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn pty() -> (TTYPort, TTYPort, String) {
    let (mut master, slave) = TTYPort::pair().expect("open a pseudo-terminal pair");
    master
        .set_timeout(Duration::from_millis(500))
        .expect("set master timeout");
    let path = slave.name().expect("slave has a path");
    (master, slave, path)
}

/// Counts that never contain the byte 0xA5, so no false sync can appear inside a frame.
fn counts(i: u32) -> Vec<u16> {
    (0..96u32)
        .map(|c| 0x8800 + ((c * 3 + i) % 0x50) as u16)
        .collect()
}

fn has_false_sync(bytes: &[u8]) -> bool {
    bytes[1..].windows(2).any(|w| w == [0xA5, 0x5A])
}

fn fast_config(path: &str) -> SerialConfig {
    let mut c = SerialConfig::new(path);
    c.sensor_count = Some(32);
    c.stall_timeout = Duration::from_millis(300);
    c.reconnect_min = Duration::from_millis(20);
    c.reconnect_max = Duration::from_millis(200);
    c
}

#[test]
fn injected_damage_gives_exact_counters() {
    let (mut master, _slave, path) = pty();
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("session.raw");
    let mut config = fast_config(&path);
    config.raw_log = Some(raw.clone());
    let source = SerialSource::open(config).unwrap();

    // 200 frames from just before the u32 wrap, with a firmware gap of 5 before frame 80.
    let mut fw = Firmware::new(440.0).starting_at(u32::MAX - 60, 123);
    let mut encoded: Vec<Vec<u8>> = Vec::new();
    let mut seqs = Vec::new();
    for i in 0..200u32 {
        if i == 80 {
            for _ in 0..5 {
                fw.skip_frame();
            }
        }
        let f = fw.next_frame(counts(i));
        seqs.push(f.seq);
        let mut one = Vec::new();
        encode_frame(&f, &mut one).unwrap();
        assert!(
            !has_false_sync(&one),
            "test data: frame {i} holds a sync pair"
        );
        encoded.push(one);
    }
    assert!(
        seqs.contains(&u32::MAX) && seqs.contains(&0),
        "the stream crosses the wrap"
    );

    let mut wire = Vec::new();
    // Attached mid-frame: the tail of a frame sent before the reader was there.
    let mut before = Vec::new();
    encode_frame(
        &Frame {
            seq: 7,
            device_time_us: 0,
            counts: counts(999),
        },
        &mut before,
    )
    .unwrap();
    wire.extend_from_slice(&before[before.len() - 90..]);
    let garbage: Vec<u8> = (0..37u8).map(|b| b.wrapping_mul(3)).collect();
    assert!(!garbage.contains(&0xA5));
    for (i, one) in encoded.iter().enumerate() {
        let mut one = one.clone();
        match i {
            10 => one[100] ^= 0x01,                 // CRC error
            20 => wire.extend_from_slice(&garbage), // garbage before a good frame
            30 => one.truncate(100),                // cut short, next frame follows
            40 => continue,                         // lost on the wire
            50 => wire.extend_from_slice(&one),     // sent twice
            60 => one[2] = 2,                       // wrong version
            70 => one[3] = 31,                      // wrong size
            _ => {}
        }
        wire.extend_from_slice(&one);
    }
    for chunk in wire.chunks(333) {
        master.write_all(chunk).unwrap();
    }

    let mut frames = Vec::new();
    let status = wait_for(&source, &mut frames, Duration::from_secs(20), |s, f| {
        s.stats.bytes == wire.len() as u64 && f.len() >= 195
    });
    let s = &status.stats;
    let damaged = [10usize, 30, 40, 60, 70];
    let expected: Vec<u32> = (0..200)
        .filter(|i| !damaged.contains(i))
        .map(|i| seqs[i])
        .collect();
    assert_eq!(frames.iter().map(|f| f.seq).collect::<Vec<_>>(), expected);
    assert_eq!(status.state, LinkState::Streaming);
    assert_eq!(s.bytes, wire.len() as u64);
    assert_eq!(s.frames, 195);
    assert_eq!(s.dropped_frames, 0);
    assert_eq!(s.crc_errors, 2, "{s:?}");
    assert_eq!(s.version_errors, 1, "{s:?}");
    assert_eq!(s.size_errors, 1, "{s:?}");
    assert_eq!(s.resyncs, 5, "{s:?}");
    assert_eq!(s.discarded_bytes, 90 + 206 + 37 + 100 + 206 + 206, "{s:?}");
    assert_eq!(s.lost_frames, 5 + 5, "{s:?}");
    assert_eq!(s.duplicate_frames, 1, "{s:?}");
    assert_eq!(s.sequence_restarts, 0);
    assert_eq!(s.reconnects, 0);
    assert_eq!(frame_len(32), 206);

    // The raw log holds the bytes exactly as they arrived; its replay is the same session.
    drop(source);
    assert_eq!(std::fs::read(&raw).unwrap(), wire);
    let mut rc = ReplayConfig::new(&raw, ReplaySpeed::AsFastAsPossible);
    rc.sensor_count = Some(32);
    let replay = ReplaySource::open(rc).unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while replay.status().state != LinkState::Finished && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
    }
    let replayed: Vec<Frame> = replay.frames().try_iter().collect();
    assert_eq!(replayed, frames);
    let r = replay.status().stats;
    assert_eq!(
        (
            r.bytes,
            r.frames,
            r.crc_errors,
            r.version_errors,
            r.size_errors
        ),
        (
            s.bytes,
            s.frames,
            s.crc_errors,
            s.version_errors,
            s.size_errors
        )
    );
    assert_eq!(
        (
            r.resyncs,
            r.discarded_bytes,
            r.lost_frames,
            r.duplicate_frames
        ),
        (
            s.resyncs,
            s.discarded_bytes,
            s.lost_frames,
            s.duplicate_frames
        )
    );
}

/// Streams frames to `master` at about `rate_hz` until `stop` is set.
fn stream_frames(
    mut master: TTYPort,
    mut fw: Firmware,
    rate_hz: f64,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<(TTYPort, Firmware)> {
    std::thread::Builder::new()
        .name("test-device".into())
        .spawn(move || {
            let period = Duration::from_secs_f64(1.0 / rate_hz);
            let mut bytes = Vec::new();
            while !stop.load(Ordering::Relaxed) {
                bytes.clear();
                let i = fw.frames_made() as u32;
                encode_frame(&fw.next_frame(counts(i)), &mut bytes).unwrap();
                master.write_all(&bytes).unwrap();
                std::thread::sleep(period);
            }
            (master, fw)
        })
        .expect("spawn the device thread")
}

#[test]
fn unplug_mid_stream_is_reported_and_the_source_reconnects() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("ttyMAGCAL");
    let (master, slave, path) = pty();
    std::os::unix::fs::symlink(&path, &link).unwrap();
    let mut config = fast_config(link.to_str().unwrap());
    // Only the unplug may end a connection here: a loaded machine can pause the device thread
    // for longer than the fast configuration's stall, and a stall reopens the port (another
    // reconnect), which is the stall test's business.
    config.stall_timeout = Duration::from_secs(60);
    let source = SerialSource::open(config).unwrap();

    let stop = Arc::new(AtomicBool::new(false));
    let device = stream_frames(master, Firmware::new(200.0), 200.0, stop.clone());
    let mut frames = Vec::new();
    let s = wait_for(&source, &mut frames, Duration::from_secs(30), |_, f| {
        f.len() >= 50
    });
    assert_eq!(s.state, LinkState::Streaming, "{} frames", frames.len());

    // Unplug: the device goes away between two frames, once the reader has every frame it
    // sent (bytes still in the pseudo-terminal when it closes are discarded, which would be
    // loss on the link, not the outage), then the device node disappears. (Removing the name
    // before closing keeps the reader from opening a pseudo-terminal another test may get
    // under the recycled number.)
    stop.store(true, Ordering::Relaxed);
    let (master, fw) = device.join().unwrap();
    let sent = fw.frames_made();
    let last_seq = |f: &[Frame]| f.last().map(|l| u64::from(l.seq));
    let s = wait_for(&source, &mut frames, Duration::from_secs(30), |_, f| {
        last_seq(f) == Some(sent - 1)
    });
    assert_eq!(
        last_seq(&frames),
        Some(sent - 1),
        "the reader did not get the last frame sent before the unplug in 30 s: {:?}",
        s.state
    );
    std::fs::remove_file(&link).unwrap();
    drop(master);
    drop(slave);
    let s = wait_for(&source, &mut frames, Duration::from_secs(30), |s, _| {
        s.state == LinkState::Disconnected
    });
    assert_eq!(s.state, LinkState::Disconnected);
    let before_unplug = s.stats.frames;
    assert_eq!(frames.len() as u64, before_unplug);

    // Plugged back in (a new pseudo-terminal behind the same name, like udev's by-id links);
    // the firmware kept counting while it was away.
    let (master, _slave2, path2) = pty();
    std::os::unix::fs::symlink(&path2, &link).unwrap();
    let mut fw = fw;
    for _ in 0..100 {
        fw.skip_frame();
    }
    let stop2 = Arc::new(AtomicBool::new(false));
    let device = stream_frames(master, fw, 200.0, stop2.clone());
    let s = wait_for(&source, &mut frames, Duration::from_secs(30), |s, f| {
        s.state == LinkState::Streaming && f.len() as u64 >= before_unplug + 50
    });
    stop2.store(true, Ordering::Relaxed);
    let _ = device.join();
    assert_eq!(s.state, LinkState::Streaming);
    assert_eq!(s.stats.reconnects, 1);
    // The gap across the reconnect is the outage, not loss on the link.
    assert_eq!(s.stats.lost_frames, 0);
    assert_eq!((s.stats.crc_errors, s.stats.discarded_bytes), (0, 0));
    let jump = frames[before_unplug as usize].seq - frames[before_unplug as usize - 1].seq;
    assert_eq!(jump, 101);
}

#[test]
fn a_busy_port_gets_its_own_message_and_connects_once_freed() {
    let (mut master, _slave, path) = pty();
    let holder = serialport::new(&path, 921_600).open().unwrap();
    let source = SerialSource::open(fast_config(&path)).unwrap();
    let mut frames = Vec::new();
    let s = wait_for(&source, &mut frames, Duration::from_secs(5), |s, _| {
        matches!(s.state, LinkState::Error(_))
    });
    match &s.state {
        LinkState::Error(m) => assert!(m.contains("busy") && m.contains(&path), "{m}"),
        other => panic!("expected a busy error, got {other:?}"),
    }
    drop(holder);
    let mut fw = Firmware::new(100.0);
    let s = wait_for(&source, &mut frames, Duration::from_secs(5), |s, f| {
        let mut b = Vec::new();
        encode_frame(&fw.next_frame(counts(0)), &mut b).unwrap();
        let _ = master.write_all(&b);
        s.state == LinkState::Streaming && !f.is_empty()
    });
    assert_eq!(s.state, LinkState::Streaming);
}

#[test]
fn bytes_that_never_sync_suggest_a_wrong_baud_rate() {
    let (mut master, _slave, path) = pty();
    let mut config = fast_config(&path);
    config.sensor_count = None;
    let source = SerialSource::open(config).unwrap();
    // What a 921600-baud frame stream looks like when read at the wrong rate: bytes, no sync.
    let mut x: u32 = 12345;
    let mut frames = Vec::new();
    let s = wait_for(&source, &mut frames, Duration::from_secs(5), |s, _| {
        let junk: Vec<u8> = (0..200)
            .map(|_| {
                x = x.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                let b = (x >> 16) as u8;
                if b == 0xA5 { 0x00 } else { b }
            })
            .collect();
        let _ = master.write_all(&junk);
        matches!(s.state, LinkState::Error(_))
    });
    match &s.state {
        LinkState::Error(m) => assert!(m.contains("wrong baud rate"), "{m}"),
        other => panic!("expected a wrong-baud error, got {other:?}"),
    }
    assert!(frames.is_empty());
    assert_eq!(s.stats.frames, 0);
    assert!(s.stats.discarded_bytes > 500);
}

#[test]
fn frames_of_another_sensor_count_say_so_not_wrong_baud() {
    let (mut master, _slave, path) = pty();
    let source = SerialSource::open(fast_config(&path)).unwrap();
    let mut fw = Firmware::new(100.0);
    let mut frames = Vec::new();
    let s = wait_for(&source, &mut frames, Duration::from_secs(5), |s, _| {
        let mut bytes = Vec::new();
        let thirty: Vec<u16> = counts(1).into_iter().take(90).collect();
        encode_frame(&fw.next_frame(thirty), &mut bytes).unwrap();
        let _ = master.write_all(&bytes);
        matches!(s.state, LinkState::Error(_))
    });
    match &s.state {
        LinkState::Error(m) => {
            assert!(m.contains("frames carry 30 sensors, the rig has 32"), "{m}");
            assert!(!m.contains("baud"), "{m}");
        }
        other => panic!("expected an error, got {other:?}"),
    }
    assert!(frames.is_empty());
    assert_eq!(s.stats.other_size_sensors, Some(30));
}

fn send(master: &mut TTYPort, fw: &mut Firmware) {
    let mut b = Vec::new();
    encode_frame(&fw.next_frame(counts(1)), &mut b).unwrap();
    master.write_all(&b).unwrap();
}

#[test]
fn a_silent_link_is_stalled_then_reopened_and_recovers() {
    let (mut master, _slave, path) = pty();
    let source = SerialSource::open(fast_config(&path)).unwrap();
    let mut fw = Firmware::new(100.0);
    let mut frames = Vec::new();
    for _ in 0..10 {
        send(&mut master, &mut fw);
    }
    let s = wait_for(&source, &mut frames, Duration::from_secs(5), |_, f| {
        f.len() == 10
    });
    assert_eq!(s.state, LinkState::Streaming);
    // Silence: stalled after the stall timeout, then the port is reopened.
    let t0 = Instant::now();
    let s = wait_for(&source, &mut frames, Duration::from_secs(5), |s, _| {
        s.state == LinkState::Stalled
    });
    assert_eq!(s.state, LinkState::Stalled);
    assert!(t0.elapsed() >= Duration::from_millis(250));
    let s = wait_for(&source, &mut frames, Duration::from_secs(5), |s, _| {
        s.stats.reconnects >= 1
    });
    assert!(s.stats.reconnects >= 1);
    // The device speaks again.
    let s = wait_for(&source, &mut frames, Duration::from_secs(5), |s, f| {
        send(&mut master, &mut fw);
        std::thread::sleep(Duration::from_millis(10));
        s.state == LinkState::Streaming && f.len() > 10
    });
    assert_eq!(s.state, LinkState::Streaming);
    assert_eq!(s.stats.crc_errors, 0);
}

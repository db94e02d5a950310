//! Raw logs and their replay: a replay reproduces the session's frames and counters.

use std::io::Write;
use std::time::{Duration, Instant};

use magcal_core::acquisition::SourceError;
use magcal_core::acquisition::codec::{Decoder, encode_frame};
use magcal_core::acquisition::device::{Firmware, LinkDamage};
use magcal_core::acquisition::frame::Frame;
use magcal_core::acquisition::replay::{ReplayConfig, ReplaySource, ReplaySpeed};
use magcal_core::acquisition::source::{FrameSource, LinkState, SourceRequest, SourceStatus};

fn damaged_stream(frames: u32, rate_hz: f64, p: f64) -> Vec<u8> {
    let mut fw = Firmware::new(rate_hz);
    let mut damage = LinkDamage::new(p, 42).unwrap();
    let mut wire = Vec::new();
    let mut one = Vec::new();
    for i in 0..frames {
        one.clear();
        let counts = (0..96u32).map(|c| (30_000 + c * 11 + i) as u16).collect();
        encode_frame(&fw.next_frame(counts), &mut one).unwrap();
        damage.apply(&one, &mut wire);
    }
    wire
}

fn drain_until_finished(source: &dyn FrameSource, timeout: Duration) -> (Vec<Frame>, SourceStatus) {
    let deadline = Instant::now() + timeout;
    let mut frames = Vec::new();
    loop {
        frames.extend(source.frames().try_iter());
        let status = source.status();
        if status.state == LinkState::Finished || Instant::now() > deadline {
            frames.extend(source.frames().try_iter());
            return (frames, source.status());
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn fast_replay_reproduces_frames_and_counters_of_the_bytes() {
    let wire = damaged_stream(2000, 100.0, 2e-4);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("session.raw");
    std::fs::write(&path, &wire).unwrap();

    let mut reference = Decoder::new();
    let expected = reference.feed_collect(&wire);
    let r = reference.stats().clone();
    assert!(
        r.crc_errors > 0 && r.lost_frames > 0,
        "the stream should be damaged: {r:?}"
    );

    let source =
        ReplaySource::open(ReplayConfig::new(&path, ReplaySpeed::AsFastAsPossible)).unwrap();
    assert_eq!(source.sensor_count(), 32);
    // Far more frames than the channel holds: as fast as possible waits, it never drops.
    let (frames, status) = drain_until_finished(&source, Duration::from_secs(30));
    assert_eq!(status.state, LinkState::Finished);
    assert_eq!(frames, expected);
    let s = &status.stats;
    assert_eq!(s.dropped_frames, 0);
    assert_eq!(s.frames, r.frames);
    assert_eq!(
        (
            s.bytes,
            s.crc_errors,
            s.resyncs,
            s.discarded_bytes,
            s.lost_frames
        ),
        (
            r.bytes,
            r.crc_errors,
            r.resyncs,
            r.discarded_bytes,
            r.lost_frames
        )
    );
}

#[test]
fn recorded_speed_follows_the_device_clock() {
    let wire = damaged_stream(31, 100.0, 0.0);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("short.raw");
    std::fs::write(&path, &wire).unwrap();
    let source = ReplaySource::open(ReplayConfig::new(&path, ReplaySpeed::Recorded)).unwrap();
    let first = source
        .frames()
        .recv_timeout(Duration::from_secs(5))
        .unwrap();
    let t0 = Instant::now();
    let mut last = first.clone();
    for _ in 0..30 {
        last = source
            .frames()
            .recv_timeout(Duration::from_secs(5))
            .unwrap();
    }
    let elapsed = t0.elapsed();
    assert_eq!(last.seq, 30);
    // 30 frames 10 ms apart in device time take 0.3 s.
    assert!(elapsed >= Duration::from_millis(280), "{elapsed:?}");
    assert!(elapsed < Duration::from_millis(2000), "{elapsed:?}");
}

#[test]
fn a_replay_can_itself_be_recorded_byte_for_byte() {
    let wire = damaged_stream(100, 100.0, 3e-3);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("in.raw");
    let copy = dir.path().join("copy.raw");
    std::fs::write(&path, &wire).unwrap();
    let mut config = ReplayConfig::new(&path, ReplaySpeed::Recorded);
    config.sensor_count = Some(32);
    let source = ReplaySource::open(config).unwrap();
    // Ask for the raw log before the first 256-byte chunk has been paced out.
    source.request(SourceRequest::RecordRaw(Some(copy.clone())));
    let (_frames, status) = drain_until_finished(&source, Duration::from_secs(20));
    assert_eq!(status.state, LinkState::Finished);
    drop(source);
    let copied = std::fs::read(&copy).unwrap();
    // Recording starts with the chunk after the request; everything from there on is exact.
    // How many chunks the replay paced out before the request arrived depends on scheduling
    // (on a loaded machine this thread may wait tens of ms after `open`): at 100 frames/s the
    // 1 s replay keeps more than half unless the request waits half a second.
    assert!(wire.ends_with(&copied), "the copy is not the wire's tail");
    assert_eq!(
        (wire.len() - copied.len()) % 256,
        0,
        "starts at a chunk boundary"
    );
    assert!(
        2 * copied.len() >= wire.len(),
        "{} of {}",
        copied.len(),
        wire.len()
    );
}

#[test]
fn unusable_recordings_are_refused_with_the_file_named() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.raw");
    match ReplaySource::open(ReplayConfig::new(&missing, ReplaySpeed::Recorded)) {
        Err(SourceError::Open { path, .. }) => assert_eq!(path, missing),
        other => panic!("expected an open error, got {:?}", other.err()),
    }
    let junk = dir.path().join("junk.raw");
    let mut f = std::fs::File::create(&junk).unwrap();
    f.write_all(&vec![0x42; 5000]).unwrap();
    drop(f);
    match ReplaySource::open(ReplayConfig::new(&junk, ReplaySpeed::Recorded)) {
        Err(e @ SourceError::Content { .. }) => {
            let m = e.to_string();
            assert!(
                m.contains("junk.raw") && m.contains("no valid v1 frame"),
                "{m}"
            );
        }
        other => panic!("expected a content error, got {:?}", other.err()),
    }
}

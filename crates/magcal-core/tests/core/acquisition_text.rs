//! The text link through a real pseudo-terminal: lines with garbage, partial lines, lines of
//! the wrong length and more go in; exactly the good lines come out as frames, every other
//! line is counted by reason, and the raw recording replays to the same frames.
#![cfg(unix)]

use std::io::Write;
use std::time::{Duration, Instant};

use magcal_core::acquisition::device::{BadLines, MagnetScript, VirtualDevice};
use magcal_core::acquisition::frame::Frame;
use magcal_core::acquisition::replay::{ReplayConfig, ReplaySource, ReplaySpeed};
use magcal_core::acquisition::serial::{SerialConfig, SerialSource};
use magcal_core::acquisition::source::{FrameSource, LinkState, SourceStatus};
use magcal_core::acquisition::text::{MAX_LINE_BYTES, TextDecoder, TextFormat};
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, VirtualRig};
use serialport::{SerialPort, TTYPort};

fn text_rig() -> Rig {
    Rig::load(&asset("wearable32-text.toml")).expect("the text-link example rig loads")
}

fn asset(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../assets/rigs")
        .join(name)
}

fn good_line(i: u16) -> (Vec<u16>, String) {
    let counts: Vec<u16> = (0..96u16).map(|c| 30000 + c * 7 + i).collect();
    let body: Vec<String> = counts.iter().map(u16::to_string).collect();
    (counts, format!("Raw: {}", body.join(",")))
}

fn wait_for(
    source: &dyn FrameSource,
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

#[test]
fn a_text_link_delivers_exactly_the_good_lines_and_counts_the_rest() {
    let rig = text_rig();
    let (mut master, slave) = TTYPort::pair().expect("open a pseudo-terminal pair");
    master.set_timeout(Duration::from_millis(500)).unwrap();
    let path = slave.name().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("session.raw");
    let mut config = SerialConfig::for_rig(&path, &rig);
    config.raw_log = Some(raw.clone());
    let source = SerialSource::open(config).unwrap();

    let mut wire: Vec<u8> = Vec::new();
    let mut expected: Vec<Vec<u16>> = Vec::new();
    // Attached mid-line: the tail of a line sent before the reader was there.
    wire.extend_from_slice(b"35,30123,30456\r\n");
    for i in 0..40u16 {
        let (counts, line) = good_line(i);
        match i {
            // Binary garbage, then the good line on its own.
            5 => wire.extend_from_slice(&[0x00, 0xA5, 0x5A, 0x01, 0xFF, b'\n']),
            // Half a line (a reset mid-line): it runs into line 10, and both are lost.
            9 => {
                wire.extend_from_slice(&line.as_bytes()[..line.len() / 2]);
                continue;
            }
            10 => {
                wire.extend_from_slice(line.as_bytes());
                wire.extend_from_slice(b"\r\n");
                continue;
            }
            // One value short and one too many.
            15 => {
                let short = &line[..line.rfind(',').unwrap()];
                wire.extend_from_slice(format!("{short}\r\n").as_bytes());
                continue;
            }
            16 => {
                wire.extend_from_slice(format!("{line},1\n").as_bytes());
                continue;
            }
            // A debug print without the prefix, a blank line, then the good line.
            20 => wire.extend_from_slice(b"IMU ok, 32 sensors\r\n\r\n"),
            // A word for a number, and a value beyond a u16.
            25 => {
                wire.extend_from_slice(line.replacen("Raw: 30", "Raw: x30", 1).as_bytes());
                wire.extend_from_slice(b"\n");
                continue;
            }
            26 => {
                wire.extend_from_slice(line.replacen(",", ",70000,", 1).as_bytes());
                wire.extend_from_slice(b"\n");
                continue;
            }
            // Longer than any line may be: dropped without being buffered.
            30 => {
                wire.extend(std::iter::repeat_n(b'7', MAX_LINE_BYTES + 500));
                wire.extend_from_slice(b"\n");
            }
            _ => {}
        }
        expected.push(counts);
        // LF and CRLF endings both.
        wire.extend_from_slice(line.as_bytes());
        wire.extend_from_slice(if i % 2 == 0 { b"\r\n" } else { b"\n" });
    }
    for chunk in wire.chunks(333) {
        master.write_all(chunk).unwrap();
    }

    let mut frames = Vec::new();
    let status = wait_for(&source, &mut frames, Duration::from_secs(20), |s, f| {
        s.stats.bytes == wire.len() as u64 && f.len() >= expected.len()
    });
    let s = &status.stats;
    assert_eq!(
        frames.iter().map(|f| f.counts.clone()).collect::<Vec<_>>(),
        expected
    );
    assert_eq!(
        frames.iter().map(|f| f.seq).collect::<Vec<_>>(),
        (0..expected.len() as u32).collect::<Vec<_>>()
    );
    assert_eq!(status.state, LinkState::Streaming);
    assert_eq!(s.bytes, wire.len() as u64);
    assert_eq!(s.frames, expected.len() as u64);
    let d = s.discarded_by_reason;
    assert_eq!(d.partial, 1, "{d:?}");
    assert_eq!(d.too_long_or_garbage, 2, "{d:?}");
    // Line 9 ran into line 10 ("…,30Raw: 30…"), line 25 has "x30".
    assert_eq!(d.not_a_number, 2, "{d:?}");
    assert_eq!(d.wrong_count, 2, "{d:?}");
    assert_eq!(d.out_of_range, 1, "{d:?}");
    assert_eq!(d.prefix_mismatch, 1, "{d:?}");
    assert_eq!(s.discarded_lines, 9);
    assert_eq!(expected.len(), 40 - 6);
    // The start of the connection is kept for the Start screen, bounded.
    assert_eq!(s.first_bytes.len(), 4096);
    assert_eq!(&s.first_bytes[..], &wire[..4096]);

    // The raw recording holds the bytes as they came; replayed with the rig, the same frames.
    drop(source);
    assert_eq!(std::fs::read(&raw).unwrap(), wire);
    let replay = ReplaySource::open(ReplayConfig::for_rig(
        &raw,
        ReplaySpeed::AsFastAsPossible,
        &rig,
    ))
    .unwrap();
    let mut replayed = Vec::new();
    let r = wait_for(&replay, &mut replayed, Duration::from_secs(10), |s, _| {
        s.state == LinkState::Finished
    });
    replayed.extend(replay.frames().try_iter());
    assert_eq!(
        replayed
            .iter()
            .map(|f| f.counts.clone())
            .collect::<Vec<_>>(),
        expected
    );
    assert_eq!(r.stats.discarded_by_reason, d);
    // Without the rig the file is no v1 recording, and says so.
    let err = ReplaySource::open(ReplayConfig::new(&raw, ReplaySpeed::AsFastAsPossible))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("no valid v1 frame"), "{err}");
}

#[test]
fn the_decoder_holds_no_more_than_a_line_of_endless_garbage() {
    let mut d = TextDecoder::new(TextFormat::new(&text_rig().link, 32));
    let junk = vec![b'9'; 64 * 1024];
    for _ in 0..16 {
        assert!(d.feed_collect(&junk).is_empty());
        assert!(d.pending_bytes() <= MAX_LINE_BYTES);
    }
    let (counts, line) = good_line(3);
    let frames = d.feed_collect(format!("\n{line}\n").as_bytes());
    assert_eq!(frames.len(), 1);
    assert_eq!(frames[0].counts, counts);
    assert_eq!(d.stats().discarded.total(), 1);
}

/// The virtual device prints what a µT rig's firmware would (tab-separated, axis-major µT with
/// two decimals), and the decoder turns it back into exactly the device's fixed-point counts.
#[test]
fn a_microtesla_device_round_trips_through_the_text_decoder() {
    let rig = Rig::load(&asset("mmc5983-32.toml")).expect("the µT example rig loads");
    let vr = VirtualRig::new(rig.clone(), SimConfig::default());
    let mut device =
        VirtualDevice::new(vr, 100.0, MagnetScript::Hold(None)).with_bad_lines(BadLines::new(5));
    assert!(device.is_text());
    let mut decoder = TextDecoder::new(TextFormat::new(&rig.link, rig.sensor_count()));
    let mut bytes = Vec::new();
    for _ in 0..40 {
        device.next_bytes(&mut bytes).unwrap();
    }
    let text = String::from_utf8_lossy(&bytes);
    assert!(text.lines().next().unwrap().contains('\t'), "{text:.200}");
    let frames = decoder.feed_collect(&bytes);
    let bad = device.bad_line_stats().unwrap();
    // Every fifth line spoiled (8), and each partial line takes the next one with it.
    assert_eq!(
        bad.garbage + bad.partial + bad.wrong_length + bad.not_a_number,
        8
    );
    assert_eq!(frames.len() as u64, 40 - 8 - bad.partial);
    // The first line was not a tail (the device started it): nothing counted as partial.
    assert_eq!(decoder.stats().discarded.partial, 0);
    assert_eq!(decoder.stats().discarded.total(), 8);
    for f in &frames {
        for &c in &f.counts {
            // Zero field at 32768, Earth's field and offsets within ±655 µT.
            assert!((20000..45000).contains(&c), "{c}");
        }
    }
}

/// A port that does not exist: one error state, and no recording file, neither the one in the
/// settings nor one asked for while the port is missing.
#[test]
fn a_missing_port_leaves_no_recording_file() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = SerialConfig::for_rig("/dev/magcal-no-such-port", &text_rig());
    config.raw_log = Some(dir.path().join("settings.raw"));
    config.reconnect_min = Duration::from_millis(10);
    config.reconnect_max = Duration::from_millis(20);
    let source = SerialSource::open(config).unwrap();
    source.request(magcal_core::acquisition::source::SourceRequest::RecordRaw(
        Some(dir.path().join("asked.raw")),
    ));
    let mut frames = Vec::new();
    let status = wait_for(&source, &mut frames, Duration::from_secs(5), |s, _| {
        matches!(s.state, LinkState::Error(_))
    });
    std::thread::sleep(Duration::from_millis(200));
    let LinkState::Error(message) = &status.state else {
        panic!("{status:?}")
    };
    assert!(message.contains("no such port"), "{message}");
    drop(source);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

//! Replay of a raw log ([`crate::acquisition::raw`]) as a [`FrameSource`](crate::acquisition::source::FrameSource).
//!
//! The bytes go through the same decoder as a live link, so a replay reproduces the session's
//! frames and counters. At recorded speed frames are paced by their device time; as fast as
//! possible, the reader waits for the consumer instead of dropping frames (nothing is lost by
//! waiting on a file).
//!
//! A raw log holds the bytes as received and nothing else, so the replay takes the link from
//! the rig ([`ReplayConfig::for_rig`]): a text link's recording replays through the text
//! decoder. Text lines have no device clock; at recorded speed they are paced at
//! [`TEXT_REPLAY_RATE_HZ`].

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::acquisition::SourceError;
use crate::acquisition::codec::{Decoder, MAX_SENSORS_PER_FRAME};
use crate::acquisition::frame::Frame;
use crate::acquisition::link_decoder::LinkDecoder;
use crate::acquisition::source::LinkState;
use crate::acquisition::worker::{SourceContext, SourceHandle};
use crate::rig::{LinkConfig, Rig};

/// Pace of a text link's replay at recorded speed (its lines carry no time): the firmware's
/// usual rate.
pub const TEXT_REPLAY_RATE_HZ: f64 = 100.0;

/// How far into a file to look for the first frame when opening it.
const PROBE_BYTES: usize = 1 << 20;
/// Gaps in device time longer than this (a reconnect, a device restart) are replayed as this.
pub const MAX_REPLAY_GAP: Duration = Duration::from_secs(1);
/// Bytes handed to the decoder at a time: small, so counters advance with the frames.
const FEED_CHUNK: usize = 256;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplaySpeed {
    /// Paced by the frames' device time, as the session received them.
    Recorded,
    /// As fast as the consumer takes the frames.
    AsFastAsPossible,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReplayConfig {
    pub path: PathBuf,
    pub speed: ReplaySpeed,
    /// Accept only frames with this many sensors; `None` accepts any (v1 only).
    pub sensor_count: Option<usize>,
    /// The link the bytes were received on.
    pub link: LinkConfig,
}

impl ReplayConfig {
    pub fn new(path: impl Into<PathBuf>, speed: ReplaySpeed) -> ReplayConfig {
        ReplayConfig {
            path: path.into(),
            speed,
            sensor_count: None,
            link: LinkConfig::default(),
        }
    }

    /// A recording made on `rig`'s link.
    pub fn for_rig(path: impl Into<PathBuf>, speed: ReplaySpeed, rig: &Rig) -> ReplayConfig {
        ReplayConfig {
            sensor_count: Some(rig.sensor_count()),
            link: rig.link.clone(),
            ..ReplayConfig::new(path, speed)
        }
    }
}

pub struct ReplaySource {
    handle: SourceHandle,
}

impl ReplaySource {
    /// Opens the recording and checks that it holds at least one frame (which also fixes the
    /// sensor count); the replay then runs on its own thread.
    pub fn open(config: ReplayConfig) -> Result<ReplaySource, SourceError> {
        if let Some(n) = config.sensor_count
            && !(1..=MAX_SENSORS_PER_FRAME).contains(&n)
        {
            return Err(SourceError::Config(format!(
                "{}: sensor count {n} is outside 1…{MAX_SENSORS_PER_FRAME}",
                config.path.display()
            )));
        }
        let mut file = File::open(&config.path).map_err(|source| SourceError::Open {
            path: config.path.clone(),
            source,
        })?;
        let sensor_count = probe_sensor_count(&mut file, &config)?;
        file.seek(SeekFrom::Start(0))
            .map_err(|source| SourceError::Open {
                path: config.path.clone(),
                source,
            })?;
        let speed = match config.speed {
            ReplaySpeed::Recorded => "recorded speed",
            ReplaySpeed::AsFastAsPossible => "as fast as possible",
        };
        let description = format!("replay of {} ({speed})", config.path.display());
        let handle = SourceHandle::spawn("replay-reader", description, sensor_count, move |ctx| {
            run(ctx, file, config)
        })
        .map_err(|source| SourceError::Spawn {
            name: "replay-reader".into(),
            source,
        })?;
        Ok(ReplaySource { handle })
    }
}

crate::acquisition::worker::frame_source_of_handle!(ReplaySource);

fn decoder_for(config: &ReplayConfig) -> Result<LinkDecoder, SourceError> {
    LinkDecoder::new(&config.link, config.sensor_count).map_err(|e| SourceError::Content {
        path: config.path.clone(),
        message: e.to_string(),
    })
}

fn probe_sensor_count(file: &mut File, config: &ReplayConfig) -> Result<usize, SourceError> {
    let mut probe = Vec::new();
    file.take(PROBE_BYTES as u64)
        .read_to_end(&mut probe)
        .map_err(|source| SourceError::Open {
            path: config.path.clone(),
            source,
        })?;
    let mut decoder = decoder_for(config)?;
    let mut first: Option<usize> = None;
    decoder.feed(&probe, |f| {
        first.get_or_insert(f.sensor_count());
    });
    first.ok_or_else(|| SourceError::Content {
        path: config.path.clone(),
        message: format!(
            "no valid {} in its first {} bytes (not a raw log of this rig's link?)",
            decoder.unit_name(),
            probe.len()
        ),
    })
}

/// Turns device times into replay offsets, unwrapping the u32 µs clock.
struct DeviceClock {
    previous_us: Option<u32>,
    elapsed: Duration,
}

impl DeviceClock {
    fn new() -> Self {
        DeviceClock {
            previous_us: None,
            elapsed: Duration::ZERO,
        }
    }

    /// Offset of this frame from the first one.
    fn offset(&mut self, device_time_us: u32) -> Duration {
        if let Some(prev) = self.previous_us {
            let step = Duration::from_micros(u64::from(device_time_us.wrapping_sub(prev)));
            self.elapsed += step.min(MAX_REPLAY_GAP);
        }
        self.previous_us = Some(device_time_us);
        self.elapsed
    }
}

fn run(mut ctx: SourceContext, file: File, config: ReplayConfig) {
    let mut reader = BufReader::with_capacity(64 * 1024, file);
    let Ok(mut decoder) = decoder_for(&config) else {
        // `open` built the same decoder; this cannot fail, but must not panic.
        ctx.set_state(LinkState::Error("invalid replay settings".into()));
        return;
    };
    let text_frame_us = (1e6 / TEXT_REPLAY_RATE_HZ) as u32;
    let mut clock = DeviceClock::new();
    let mut start: Option<Instant> = None;
    let mut buf = vec![0u8; FEED_CHUNK];
    let mut frames: Vec<Frame> = Vec::new();
    ctx.set_state(LinkState::Streaming);
    loop {
        if ctx.stopping() {
            return;
        }
        ctx.handle_requests();
        let k = match reader.read(&mut buf) {
            Ok(0) => break,
            Ok(k) => k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => {
                ctx.set_state(LinkState::Error(format!(
                    "cannot read recording {}: {e}",
                    config.path.display()
                )));
                return;
            }
        };
        let bytes = &buf[..k];
        ctx.record_bytes(bytes);
        decoder.feed(bytes, |f| frames.push(f));
        ctx.publish_link_stats(&decoder);
        for mut frame in frames.drain(..) {
            if matches!(decoder, LinkDecoder::Text(_)) {
                frame.device_time_us = frame.seq.wrapping_mul(text_frame_us);
            }
            match config.speed {
                ReplaySpeed::Recorded => {
                    let offset = clock.offset(frame.device_time_us);
                    let t0 = *start.get_or_insert_with(Instant::now);
                    let due = t0 + offset;
                    let now = Instant::now();
                    if due > now {
                        ctx.sleep(due - now);
                        if ctx.stopping() {
                            return;
                        }
                    }
                    ctx.deliver(frame);
                }
                ReplaySpeed::AsFastAsPossible => {
                    if !ctx.deliver_waiting(frame) {
                        return;
                    }
                }
            }
        }
        ctx.tick();
    }
    ctx.publish_link_stats(&decoder);
    ctx.tick();
    ctx.set_state(LinkState::Finished);
}

/// Decodes a whole raw log at once (for tools and tests).
pub fn read_raw_log(
    path: &Path,
) -> Result<(Vec<Frame>, crate::acquisition::codec::DecoderStats), SourceError> {
    let bytes = std::fs::read(path).map_err(|source| SourceError::Open {
        path: path.to_path_buf(),
        source,
    })?;
    let mut decoder = Decoder::new();
    let frames = decoder.feed_collect(&bytes);
    Ok((frames, decoder.stats().clone()))
}

/// Decodes a whole raw log of `link` at once (for tools and tests); the decoder keeps the
/// counters.
pub fn decode_raw_log(
    path: &Path,
    link: &LinkConfig,
    sensor_count: Option<usize>,
) -> Result<(Vec<Frame>, LinkDecoder), SourceError> {
    let bytes = std::fs::read(path).map_err(|source| SourceError::Open {
        path: path.to_path_buf(),
        source,
    })?;
    let mut decoder = LinkDecoder::new(link, sensor_count).map_err(|e| SourceError::Content {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let mut frames = Vec::new();
    decoder.feed(&bytes, |f| frames.push(f));
    Ok((frames, decoder))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_clock_unwraps_and_caps_gaps() {
        let mut c = DeviceClock::new();
        assert_eq!(c.offset(u32::MAX - 4_999), Duration::ZERO);
        assert_eq!(c.offset(5_000), Duration::from_micros(10_000));
        assert_eq!(
            c.offset(5_000 + 60_000_000),
            Duration::from_micros(10_000) + MAX_REPLAY_GAP
        );
        // Backwards (device restart) is a huge wrapped step: capped too.
        assert_eq!(
            c.offset(0),
            Duration::from_micros(10_000) + 2 * MAX_REPLAY_GAP
        );
    }
}

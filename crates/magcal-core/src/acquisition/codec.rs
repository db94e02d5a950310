//! Wire protocol v1 (SPEC §9): the frame encoder and a streaming decoder.
//!
//! Frame layout, little-endian: sync `A5 5A`, version `1`, sensor count n, u32 sequence,
//! u32 device time (µs), 3n u16 counts, CRC-16/CCITT-FALSE over bytes 2 … 12+6n−1, stored
//! little-endian like every other field.
//!
//! The decoder accepts bytes in arbitrary chunks. It can start mid-frame, hunts for the sync
//! bytes after garbage, and checks version, size and CRC before accepting a frame. Every byte
//! fed to it ends up in exactly one of three places: a good frame, `discarded_bytes`, or the
//! pending tail it is still waiting to complete.

use crate::acquisition::frame::Frame;

pub const SYNC: [u8; 2] = [0xA5, 0x5A];
pub const PROTOCOL_VERSION: u8 = 1;
/// Bytes before the counts: sync, version, n, sequence, device time.
pub const HEADER_LEN: usize = 12;
pub const CRC_LEN: usize = 2;
/// The sensor count byte is a u8; zero sensors is not a frame.
pub const MAX_SENSORS_PER_FRAME: usize = 255;
/// A frame whose sequence number is at most this far behind the last accepted one is a
/// duplicate (or stale copy) and is dropped; further behind means the device restarted.
pub const DUPLICATE_WINDOW: u32 = 1024;

/// Length in bytes of a frame carrying `sensor_count` sensors (206 for 32).
pub const fn frame_len(sensor_count: usize) -> usize {
    HEADER_LEN + 6 * sensor_count + CRC_LEN
}

/// CRC-16/CCITT-FALSE (`crc`'s CRC_16_IBM_3740: poly 0x1021, init 0xFFFF, no reflection,
/// xorout 0) with the `crc` crate's slice-by-16 tables. `cargo bench -p magcal-core --bench
/// codec -- crc16` compares it with the slicing-by-8 tables this module had (kept in the
/// bench): on one frame's 202 bytes 137–259 ns against 303–345 ns, on 1 MB 0.96–1.15 ms
/// against 1.56 ms (two runs on a loaded 2-core machine), so the crate's is kept.
const CRC16: crc::Crc<u16, crc::Table<16>> =
    crc::Crc::<u16, crc::Table<16>>::new(&crc::CRC_16_IBM_3740);

/// CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0.
pub fn crc16_ccitt_false(data: &[u8]) -> u16 {
    CRC16.checksum(data)
}

/// Bit-at-a-time reference, for tests of the table version.
#[cfg(test)]
fn crc16_bitwise(data: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in data {
        crc ^= u16::from(b) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("frame seq {seq}: {count} counts is not 3 per sensor")]
    CountsNotTriples { seq: u32, count: usize },
    #[error(
        "frame seq {seq}: {sensors} sensors does not fit protocol v1 (1…{MAX_SENSORS_PER_FRAME})"
    )]
    SensorCount { seq: u32, sensors: usize },
}

/// Appends the v1 encoding of `frame` to `out`.
pub fn encode_frame(frame: &Frame, out: &mut Vec<u8>) -> Result<(), EncodeError> {
    if !frame.counts.len().is_multiple_of(3) {
        return Err(EncodeError::CountsNotTriples {
            seq: frame.seq,
            count: frame.counts.len(),
        });
    }
    let n = frame.counts.len() / 3;
    if n == 0 || n > MAX_SENSORS_PER_FRAME {
        return Err(EncodeError::SensorCount {
            seq: frame.seq,
            sensors: n,
        });
    }
    let start = out.len();
    out.reserve(frame_len(n));
    out.extend_from_slice(&SYNC);
    out.push(PROTOCOL_VERSION);
    out.push(n as u8);
    out.extend_from_slice(&frame.seq.to_le_bytes());
    out.extend_from_slice(&frame.device_time_us.to_le_bytes());
    for c in &frame.counts {
        out.extend_from_slice(&c.to_le_bytes());
    }
    let crc = crc16_ccitt_false(&out[start + 2..]);
    out.extend_from_slice(&crc.to_le_bytes());
    Ok(())
}

/// The v1 encoding of one frame.
pub fn encode_frame_to_vec(frame: &Frame) -> Result<Vec<u8>, EncodeError> {
    let mut out = Vec::new();
    encode_frame(frame, &mut out)?;
    Ok(out)
}

/// What the decoder has seen so far. All counters only grow (until the decoder is replaced).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Bytes fed to the decoder.
    pub bytes: u64,
    /// Good frames delivered (duplicates are not delivered and not counted here).
    pub frames: u64,
    /// Candidates with sync, version and size right whose CRC did not match.
    pub crc_errors: u64,
    /// Sync bytes followed by a version other than 1.
    pub version_errors: u64,
    /// Sync and version followed by a sensor count the decoder does not accept.
    pub size_errors: u64,
    /// Of those, whole frames with a right CRC: real frames of another array size (skipped,
    /// not delivered).
    pub other_size_frames: u64,
    /// The sensor count of the last such frame.
    pub other_size_sensors: Option<usize>,
    /// Times the decoder lost sync: the bytes after a good frame were not another good frame.
    /// Hunting at start-up (attached mid-frame) is not a resync.
    pub resyncs: u64,
    /// Bytes that were not part of any good frame.
    pub discarded_bytes: u64,
    /// Sequence numbers skipped between consecutive good frames.
    pub lost_frames: u64,
    /// Good frames dropped because their sequence number was already seen (or just behind).
    pub duplicate_frames: u64,
    /// Sequence number jumped back further than [`DUPLICATE_WINDOW`]: the device restarted.
    pub sequence_restarts: u64,
}

/// Streaming v1 decoder. Feed it bytes as they arrive; it never panics on any input.
#[derive(Debug, Clone)]
pub struct Decoder {
    buf: Vec<u8>,
    /// Accept only this sensor count; `None` accepts 1…255.
    expected_sensors: Option<u8>,
    /// The last thing decoded was a good frame ending exactly where the buffer resumes.
    synced: bool,
    last_seq: Option<u32>,
    stats: DecoderStats,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    /// A decoder accepting any sensor count from 1 to 255.
    pub fn new() -> Self {
        Decoder {
            buf: Vec::with_capacity(8192),
            expected_sensors: None,
            synced: false,
            last_seq: None,
            stats: DecoderStats::default(),
        }
    }

    /// A decoder that only accepts frames of `sensor_count` sensors: a size byte that differs
    /// is rejected at once instead of waiting for a whole candidate frame and its CRC.
    /// A count outside 1…255 can never match, so such a decoder accepts nothing.
    pub fn with_sensor_count(sensor_count: usize) -> Self {
        let mut d = Self::new();
        d.expected_sensors = Some(u8::try_from(sensor_count).unwrap_or(0));
        d
    }

    /// The only sensor count accepted, if the decoder was made for one.
    pub fn expected_sensor_count(&self) -> Option<usize> {
        self.expected_sensors.map(usize::from)
    }

    pub fn stats(&self) -> &DecoderStats {
        &self.stats
    }

    /// Bytes held back because they may begin a frame that has not fully arrived.
    pub fn pending_bytes(&self) -> usize {
        self.buf.len()
    }

    /// The link was re-established (reconnect): the pending tail can never complete, and the
    /// sequence may restart. Counters are kept; the tail counts as discarded.
    pub fn reset_link(&mut self) {
        self.stats.discarded_bytes += self.buf.len() as u64;
        self.buf.clear();
        self.synced = false;
        self.last_seq = None;
    }

    /// Decodes as much as possible of what has arrived and passes each good frame to `sink`.
    pub fn feed(&mut self, bytes: &[u8], mut sink: impl FnMut(Frame)) {
        self.stats.bytes += bytes.len() as u64;
        // Work on the buffer taken out of `self` so counters can be updated while it is read.
        let mut buf = std::mem::take(&mut self.buf);
        buf.extend_from_slice(bytes);
        let mut pos = 0;
        while pos < buf.len() {
            let rest = &buf[pos..];
            if rest[0] != SYNC[0] {
                let skip = rest
                    .iter()
                    .position(|&b| b == SYNC[0])
                    .unwrap_or(rest.len());
                self.discard(skip);
                pos += skip;
                continue;
            }
            let Some(&second) = rest.get(1) else { break };
            if second != SYNC[1] {
                self.discard(1);
                pos += 1;
                continue;
            }
            let Some(&version) = rest.get(2) else { break };
            if version != PROTOCOL_VERSION {
                self.stats.version_errors += 1;
                self.discard(1);
                pos += 1;
                continue;
            }
            let Some(&n) = rest.get(3) else { break };
            let size_ok = match self.expected_sensors {
                Some(expected) => n == expected,
                None => n != 0,
            };
            if !size_ok {
                self.stats.size_errors += 1;
                // A whole frame of that size with a right CRC is real: the firmware streams
                // another array size, which the operator must be told (not "wrong baud").
                let other_len = frame_len(usize::from(n));
                if n != 0
                    && let Some(other) = rest.get(..other_len)
                    && crc16_ccitt_false(&other[2..other_len - 2])
                        == u16::from_le_bytes([other[other_len - 2], other[other_len - 1]])
                {
                    self.stats.other_size_frames += 1;
                    self.stats.other_size_sensors = Some(usize::from(n));
                    self.discard(other_len);
                    pos += other_len;
                    continue;
                }
                self.discard(1);
                pos += 1;
                continue;
            }
            let len = frame_len(usize::from(n));
            let Some(candidate) = rest.get(..len) else {
                break;
            };
            let received_crc = u16::from_le_bytes([candidate[len - 2], candidate[len - 1]]);
            if crc16_ccitt_false(&candidate[2..len - 2]) != received_crc {
                // The real sync may lie inside this candidate (a truncated frame followed by a
                // good one), so only the first byte is given up.
                self.stats.crc_errors += 1;
                self.discard(1);
                pos += 1;
                continue;
            }
            let frame = parse_checked(candidate);
            self.synced = true;
            pos += len;
            if self.accept_sequence(frame.seq) {
                self.stats.frames += 1;
                sink(frame);
            }
        }
        buf.drain(..pos);
        self.buf = buf;
    }

    /// Convenience for tests and tools: feed and collect the frames.
    pub fn feed_collect(&mut self, bytes: &[u8]) -> Vec<Frame> {
        let mut frames = Vec::new();
        self.feed(bytes, |f| frames.push(f));
        frames
    }

    fn discard(&mut self, count: usize) {
        if count == 0 {
            return;
        }
        if self.synced {
            self.synced = false;
            self.stats.resyncs += 1;
        }
        self.stats.discarded_bytes += count as u64;
    }

    /// Updates sequence counters; returns whether the frame should be delivered.
    fn accept_sequence(&mut self, seq: u32) -> bool {
        let Some(last) = self.last_seq else {
            self.last_seq = Some(seq);
            return true;
        };
        let ahead = seq.wrapping_sub(last);
        if ahead == 0 {
            self.stats.duplicate_frames += 1;
            return false;
        }
        if ahead < 1 << 31 {
            self.stats.lost_frames += u64::from(ahead - 1);
        } else if last.wrapping_sub(seq) <= DUPLICATE_WINDOW {
            self.stats.duplicate_frames += 1;
            return false;
        } else {
            self.stats.sequence_restarts += 1;
        }
        self.last_seq = Some(seq);
        true
    }
}

/// Parses a candidate whose header and CRC have been checked (length is `frame_len(n)`).
fn parse_checked(candidate: &[u8]) -> Frame {
    let n = usize::from(candidate[3]);
    let seq = u32::from_le_bytes([candidate[4], candidate[5], candidate[6], candidate[7]]);
    let device_time_us =
        u32::from_le_bytes([candidate[8], candidate[9], candidate[10], candidate[11]]);
    let counts = candidate[HEADER_LEN..HEADER_LEN + 6 * n]
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect();
    Frame {
        seq,
        device_time_us,
        counts,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(seq: u32, n: usize) -> Frame {
        Frame {
            seq,
            device_time_us: seq.wrapping_mul(10_000),
            counts: (0..3 * n)
                .map(|i| (35_000 + (i as u16) * 7).wrapping_add(seq as u16))
                .collect(),
        }
    }

    fn stream(seqs: impl IntoIterator<Item = u32>, n: usize) -> Vec<u8> {
        let mut out = Vec::new();
        for s in seqs {
            encode_frame(&frame(s, n), &mut out).unwrap();
        }
        out
    }

    #[test]
    fn crc_matches_the_published_check_value() {
        // CRC-16/CCITT-FALSE check value for "123456789".
        assert_eq!(crc16_ccitt_false(b"123456789"), 0x29B1);
    }

    #[test]
    fn table_crc_matches_the_bitwise_definition_at_every_length() {
        let data: Vec<u8> = (0..300u32).map(|i| (i * 151 + 7) as u8).collect();
        for len in 0..data.len() {
            assert_eq!(
                crc16_ccitt_false(&data[..len]),
                crc16_bitwise(&data[..len]),
                "{len}"
            );
        }
    }

    #[test]
    fn a_32_sensor_frame_is_206_bytes_with_spec_layout() {
        let bytes = encode_frame_to_vec(&frame(0x0102_0304, 32)).unwrap();
        assert_eq!(bytes.len(), 206);
        assert_eq!(&bytes[..4], &[0xA5, 0x5A, 1, 32]);
        assert_eq!(&bytes[4..8], &[0x04, 0x03, 0x02, 0x01]);
        let crc = crc16_ccitt_false(&bytes[2..204]);
        assert_eq!(&bytes[204..], &crc.to_le_bytes());
    }

    #[test]
    fn encoder_rejects_frames_that_do_not_fit() {
        let mut f = frame(1, 2);
        f.counts.pop();
        assert!(matches!(
            encode_frame_to_vec(&f),
            Err(EncodeError::CountsNotTriples { seq: 1, count: 5 })
        ));
        let empty = Frame {
            seq: 2,
            device_time_us: 0,
            counts: vec![],
        };
        assert!(matches!(
            encode_frame_to_vec(&empty),
            Err(EncodeError::SensorCount { sensors: 0, .. })
        ));
        let big = Frame {
            seq: 3,
            device_time_us: 0,
            counts: vec![0; 3 * 256],
        };
        assert!(matches!(
            encode_frame_to_vec(&big),
            Err(EncodeError::SensorCount { sensors: 256, .. })
        ));
    }

    #[test]
    fn decodes_byte_by_byte() {
        let bytes = stream(0..5, 32);
        let mut d = Decoder::new();
        let mut frames = Vec::new();
        for b in &bytes {
            d.feed(std::slice::from_ref(b), |f| frames.push(f));
        }
        assert_eq!(frames, (0..5).map(|s| frame(s, 32)).collect::<Vec<_>>());
        assert_eq!(d.stats().frames, 5);
        assert_eq!(d.stats().bytes, bytes.len() as u64);
        assert_eq!(d.stats().discarded_bytes, 0);
        assert_eq!(d.pending_bytes(), 0);
    }

    #[test]
    fn starting_mid_frame_discards_the_tail_without_a_resync() {
        let bytes = stream(0..4, 32);
        let mut d = Decoder::new();
        let frames = d.feed_collect(&bytes[150..]);
        assert_eq!(frames.iter().map(|f| f.seq).collect::<Vec<_>>(), [1, 2, 3]);
        let s = d.stats();
        assert_eq!(s.discarded_bytes, 206 - 150);
        assert_eq!(s.resyncs, 0);
        assert_eq!(s.lost_frames, 0);
    }

    #[test]
    fn garbage_between_frames_is_one_resync() {
        let mut bytes = stream(0..2, 4);
        bytes.extend_from_slice(&[0x00, 0xA5, 0x17, 0xA5, 0x5A, 0x09, 0xFF]);
        bytes.extend(stream(2..4, 4));
        let mut d = Decoder::new();
        assert_eq!(d.feed_collect(&bytes).len(), 4);
        let s = d.stats();
        assert_eq!(s.resyncs, 1);
        assert_eq!(s.discarded_bytes, 7);
        assert_eq!(s.version_errors, 1);
        assert_eq!(s.crc_errors, 0);
    }

    #[test]
    fn bad_crc_drops_the_frame_and_counts_it_lost() {
        let mut bytes = stream(0..3, 32);
        bytes[206 + 100] ^= 0x10;
        let mut d = Decoder::with_sensor_count(32);
        let seqs: Vec<u32> = d.feed_collect(&bytes).iter().map(|f| f.seq).collect();
        assert_eq!(seqs, [0, 2]);
        let s = d.stats();
        assert_eq!(
            (s.crc_errors, s.resyncs, s.discarded_bytes, s.lost_frames),
            (1, 1, 206, 1)
        );
    }

    #[test]
    fn wrong_version_and_size_are_rejected() {
        let mut bytes = stream(0..3, 8);
        let len = frame_len(8);
        bytes[len + 2] = 2; // version of frame 1
        bytes[2 * len + 3] = 9; // size of frame 2
        let mut d = Decoder::with_sensor_count(8);
        let seqs: Vec<u32> = d.feed_collect(&bytes).iter().map(|f| f.seq).collect();
        assert_eq!(seqs, [0]);
        let s = d.stats();
        assert_eq!(s.version_errors, 1);
        assert_eq!(s.size_errors, 1);
        assert_eq!(s.crc_errors, 0);
        assert_eq!(s.discarded_bytes, 2 * len as u64);
    }

    #[test]
    fn truncated_frame_followed_by_a_good_one() {
        let full = stream(0..3, 32);
        let mut bytes = full[..206].to_vec();
        bytes.extend_from_slice(&full[206..206 + 120]); // frame 1 cut short
        bytes.extend_from_slice(&full[412..]);
        let mut d = Decoder::new();
        let seqs: Vec<u32> = d.feed_collect(&bytes).iter().map(|f| f.seq).collect();
        assert_eq!(seqs, [0, 2]);
        let s = d.stats();
        assert_eq!(s.crc_errors, 1);
        assert_eq!(s.discarded_bytes, 120);
        assert_eq!(s.lost_frames, 1);
        assert_eq!(s.resyncs, 1);
    }

    #[test]
    fn sequence_gaps_duplicates_wrap_and_restart() {
        let seqs = [
            u32::MAX - 2,
            u32::MAX - 1,
            u32::MAX - 1, // duplicate
            u32::MAX,
            0, // wrap, no loss
            3, // 1 and 2 lost
            2, // stale: behind the last accepted
            4,
            4_000_000, // a gap of 3_999_995
            10,        // far behind: device restart
            11,
        ];
        let bytes = stream(seqs, 2);
        let mut d = Decoder::new();
        let got: Vec<u32> = d.feed_collect(&bytes).iter().map(|f| f.seq).collect();
        assert_eq!(
            got,
            [
                u32::MAX - 2,
                u32::MAX - 1,
                u32::MAX,
                0,
                3,
                4,
                4_000_000,
                10,
                11
            ]
        );
        let s = d.stats();
        assert_eq!(s.duplicate_frames, 2);
        assert_eq!(s.lost_frames, 2 + 3_999_995);
        assert_eq!(s.sequence_restarts, 1);
        assert_eq!(s.frames, 9);
        assert_eq!(s.discarded_bytes, 0);
        assert_eq!(s.resyncs, 0);
    }

    #[test]
    fn reset_link_discards_the_partial_frame_and_forgets_the_sequence() {
        let bytes = stream(100..102, 4);
        let mut d = Decoder::new();
        d.feed(&bytes[..frame_len(4) + 10], |_| {});
        assert_eq!(d.pending_bytes(), 10);
        d.reset_link();
        assert_eq!(d.pending_bytes(), 0);
        assert_eq!(d.stats().discarded_bytes, 10);
        let seqs: Vec<u32> = d
            .feed_collect(&stream(0..2, 4))
            .iter()
            .map(|f| f.seq)
            .collect();
        assert_eq!(seqs, [0, 1]);
        assert_eq!(d.stats().sequence_restarts, 0);
        assert_eq!(d.stats().lost_frames, 0);
    }

    #[test]
    fn mismatched_sensor_count_decoder_accepts_nothing_else() {
        let bytes = stream(0..2, 4);
        let mut d = Decoder::with_sensor_count(32);
        assert!(d.feed_collect(&bytes).is_empty());
        assert_eq!(d.stats().size_errors, 2);
        assert_eq!(d.stats().discarded_bytes, bytes.len() as u64);
        let mut none = Decoder::with_sensor_count(0);
        assert!(none.feed_collect(&bytes).is_empty());
    }

    #[test]
    fn whole_frames_of_another_size_are_told_apart_from_noise() {
        let mut d = Decoder::with_sensor_count(32);
        assert!(d.feed_collect(&stream(0..3, 30)).is_empty());
        assert_eq!(d.stats().other_size_frames, 3);
        assert_eq!(d.stats().other_size_sensors, Some(30));
        // A damaged one (or a size byte in noise) is not counted as a frame.
        let mut bytes = stream(0..1, 30);
        bytes[50] ^= 0x01;
        let mut d = Decoder::with_sensor_count(32);
        assert!(d.feed_collect(&bytes).is_empty());
        assert_eq!(d.stats().size_errors, 1);
        assert_eq!(d.stats().other_size_frames, 0);
        assert_eq!(d.stats().other_size_sensors, None);
    }
}

//! The text link (SPEC §11): one line of 3n numbers per sample, as lab firmware prints them.
//!
//! [`TextDecoder`] has the v1 decoder's guarantees: it never blocks and never panics on any
//! input, it holds at most [`MAX_LINE_BYTES`] of an unfinished line (a longer line is dropped
//! and counted, not buffered), it resynchronises at the next newline after garbage or a
//! partial line, and it counts every line it discards, by reason. Text lines carry no sequence
//! number or clock, so the decoder numbers the frames it delivers and stamps them with their
//! arrival time: everything downstream of a frame works as it does for v1.

use std::time::Instant;

use crate::acquisition::frame::Frame;
use crate::rig::{LinkConfig, LinkUnit, MICROTESLA_ZERO_COUNTS, Separator, ValueOrder};

/// Longest line kept (without its newline). 96 values of up to 12 characters need ~1.2 KiB.
pub const MAX_LINE_BYTES: usize = 4096;

// What a text line may hold is the rig's link rule (a prefix is checked against it when the
// rig is read).
use crate::rig::is_text_byte;
pub use crate::rig::unmatchable_prefix;

/// Why lines were discarded. Every line that is not a frame lands in exactly one counter.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DiscardedLines {
    /// The first bytes after connecting, before the first newline: attached mid-line.
    pub partial: u64,
    /// A prefix is configured and the line does not start with it.
    pub prefix_mismatch: u64,
    /// Not 3 values per sensor of the rig.
    pub wrong_count: u64,
    /// A value that does not parse as a number of the link's unit.
    pub not_a_number: u64,
    /// A counts value outside 0…65535.
    pub out_of_range: u64,
    /// Longer than [`MAX_LINE_BYTES`], or bytes that are not text (binary noise, wrong baud).
    pub too_long_or_garbage: u64,
}

impl DiscardedLines {
    pub fn total(&self) -> u64 {
        self.partial
            + self.prefix_mismatch
            + self.wrong_count
            + self.not_a_number
            + self.out_of_range
            + self.too_long_or_garbage
    }

    /// "3 wrong count, 1 not a number", reasons with a zero count left out.
    pub fn describe(&self) -> String {
        let parts: Vec<String> = [
            (self.partial, "partial"),
            (self.prefix_mismatch, "without the prefix"),
            (self.wrong_count, "wrong count"),
            (self.not_a_number, "not a number"),
            (self.out_of_range, "out of range"),
            (self.too_long_or_garbage, "too long or garbage"),
        ]
        .iter()
        .filter(|(n, _)| *n > 0)
        .map(|(n, what)| format!("{n} {what}"))
        .collect();
        if parts.is_empty() {
            "none".into()
        } else {
            parts.join(", ")
        }
    }
}

/// What the text decoder has seen so far; counters only grow.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TextStats {
    pub bytes: u64,
    pub frames: u64,
    pub discarded: DiscardedLines,
    /// Empty lines (a firmware's blank `println()`): neither frames nor damage.
    pub blank_lines: u64,
    /// Bytes of discarded lines (and of the pending partial line on a reconnect).
    pub discarded_bytes: u64,
    /// µT values beyond the fixed-point range, put at the rail (counted, and flagged as
    /// clipped downstream by `Readout::is_at_rail`).
    pub values_at_rail: u64,
}

/// How a line is read; built from the rig's [`LinkConfig`] and sensor count.
#[derive(Debug, Clone, PartialEq)]
pub struct TextFormat {
    pub prefix: Option<String>,
    pub separator: Separator,
    pub order: ValueOrder,
    pub unit: LinkUnit,
    pub ut_per_count: f64,
    pub sensor_count: usize,
}

impl TextFormat {
    pub fn new(link: &LinkConfig, sensor_count: usize) -> TextFormat {
        TextFormat {
            prefix: link.prefix.clone(),
            separator: link.separator,
            order: link.order,
            unit: link.unit,
            ut_per_count: link.ut_per_count,
            sensor_count,
        }
    }
}

enum LineError {
    PrefixMismatch,
    WrongCount,
    NotANumber,
    OutOfRange,
    Garbage,
}

/// Streaming text-line decoder. Feed it bytes as they arrive.
#[derive(Debug, Clone)]
pub struct TextDecoder {
    format: TextFormat,
    line: Vec<u8>,
    /// The line under way passed [`MAX_LINE_BYTES`]: its bytes are dropped up to the newline.
    overflowing: bool,
    /// No newline seen since the link (re)started: the bytes so far may be a line's tail.
    at_start: bool,
    next_seq: u32,
    started: Instant,
    stats: TextStats,
}

impl TextDecoder {
    pub fn new(format: TextFormat) -> TextDecoder {
        TextDecoder {
            format,
            line: Vec::with_capacity(1024),
            overflowing: false,
            at_start: true,
            next_seq: 0,
            started: Instant::now(),
            stats: TextStats::default(),
        }
    }

    pub fn stats(&self) -> &TextStats {
        &self.stats
    }

    /// Bytes of the unfinished line held back (at most [`MAX_LINE_BYTES`]).
    pub fn pending_bytes(&self) -> usize {
        self.line.len()
    }

    /// The link was re-established: the pending line can never complete and the next bytes
    /// may start mid-line. Counters and the frame numbering go on.
    pub fn reset_link(&mut self) {
        self.stats.discarded_bytes += self.line.len() as u64;
        self.line.clear();
        self.overflowing = false;
        self.at_start = true;
    }

    /// Decodes every complete line, stamping frames with the time since the decoder was made.
    pub fn feed(&mut self, bytes: &[u8], sink: impl FnMut(Frame)) {
        // Wraps after 71 minutes, like the firmware's µs clock (SPEC §9).
        let now_us = self.started.elapsed().as_micros() as u32;
        self.feed_at(bytes, now_us, sink);
    }

    /// As [`TextDecoder::feed`], with the arrival time given (replay, tests).
    pub fn feed_at(&mut self, bytes: &[u8], device_time_us: u32, mut sink: impl FnMut(Frame)) {
        self.stats.bytes += bytes.len() as u64;
        let mut rest = bytes;
        while !rest.is_empty() {
            match rest.iter().position(|&b| b == b'\n') {
                None => {
                    self.push(rest);
                    break;
                }
                Some(end) => {
                    self.push(&rest[..end]);
                    rest = &rest[end + 1..];
                    self.end_line(device_time_us, &mut sink);
                }
            }
        }
    }

    /// Convenience for tests and tools: feed and collect the frames.
    pub fn feed_collect(&mut self, bytes: &[u8]) -> Vec<Frame> {
        let mut frames = Vec::new();
        self.feed_at(bytes, 0, |f| frames.push(f));
        frames
    }

    fn push(&mut self, part: &[u8]) {
        if self.overflowing {
            self.stats.discarded_bytes += part.len() as u64;
            return;
        }
        if self.line.len() + part.len() > MAX_LINE_BYTES {
            self.stats.discarded_bytes += (self.line.len() + part.len()) as u64;
            self.line.clear();
            self.overflowing = true;
            return;
        }
        self.line.extend_from_slice(part);
    }

    fn end_line(&mut self, device_time_us: u32, sink: &mut impl FnMut(Frame)) {
        let at_start = std::mem::replace(&mut self.at_start, false);
        if std::mem::replace(&mut self.overflowing, false) {
            self.stats.discarded.too_long_or_garbage += 1;
            return;
        }
        let mut line = std::mem::take(&mut self.line);
        if line.last() == Some(&b'\r') {
            line.pop();
        }
        let result = if line.iter().all(u8::is_ascii_whitespace) {
            None
        } else {
            Some(self.parse(&line))
        };
        let len = line.len() as u64;
        line.clear();
        self.line = line;
        match result {
            None => self.stats.blank_lines += 1,
            Some(Ok(counts)) => {
                let frame = Frame {
                    seq: self.next_seq,
                    device_time_us,
                    counts,
                };
                self.next_seq = self.next_seq.wrapping_add(1);
                self.stats.frames += 1;
                sink(frame);
            }
            Some(Err(e)) => {
                self.stats.discarded_bytes += len;
                let d = &mut self.stats.discarded;
                // The first line after connecting is most likely a line's tail, whatever it
                // looks like; a good one was delivered above.
                let counter = match e {
                    _ if at_start => &mut d.partial,
                    LineError::PrefixMismatch => &mut d.prefix_mismatch,
                    LineError::WrongCount => &mut d.wrong_count,
                    LineError::NotANumber => &mut d.not_a_number,
                    LineError::OutOfRange => &mut d.out_of_range,
                    LineError::Garbage => &mut d.too_long_or_garbage,
                };
                *counter += 1;
            }
        }
    }

    fn parse(&mut self, line: &[u8]) -> Result<Vec<u16>, LineError> {
        // Text is printable ASCII; anything else is noise (a wrong baud rate, a v1 frame).
        if !line.iter().copied().all(is_text_byte) {
            return Err(LineError::Garbage);
        }
        let text = std::str::from_utf8(line).map_err(|_| LineError::Garbage)?;
        let text = text.trim();
        let body = match &self.format.prefix {
            Some(prefix) => text
                .strip_prefix(prefix.as_str())
                .ok_or(LineError::PrefixMismatch)?,
            None => text,
        };
        let n = self.format.sensor_count;
        let channels = 3 * n;
        let mut values = Vec::with_capacity(channels);
        let mut at_rail = 0;
        for token in tokens(body, self.format.separator) {
            if values.len() == channels {
                return Err(LineError::WrongCount);
            }
            values.push(self.value(token, &mut at_rail)?);
        }
        if values.len() != channels {
            return Err(LineError::WrongCount);
        }
        self.stats.values_at_rail += at_rail;
        Ok(match self.format.order {
            ValueOrder::SensorMajor => values,
            ValueOrder::AxisMajor => (0..channels).map(|c| values[(c % 3) * n + c / 3]).collect(),
        })
    }

    fn value(&self, token: &str, at_rail: &mut u64) -> Result<u16, LineError> {
        match self.format.unit {
            LinkUnit::Counts => {
                let v: i64 = token.parse().map_err(|_| LineError::NotANumber)?;
                u16::try_from(v).map_err(|_| LineError::OutOfRange)
            }
            LinkUnit::Microtesla => {
                let ut: f64 = token.parse().map_err(|_| LineError::NotANumber)?;
                if !ut.is_finite() {
                    return Err(LineError::NotANumber);
                }
                Ok(microtesla_to_counts(ut, self.format.ut_per_count, at_rail))
            }
        }
    }
}

/// A µT value as fixed-point counts (SPEC §11); beyond the range it is put at the rail and
/// counted in `at_rail`, so the rails rule flags it instead of a wrong value passing.
pub fn microtesla_to_counts(ut: f64, ut_per_count: f64, at_rail: &mut u64) -> u16 {
    let counts = (MICROTESLA_ZERO_COUNTS + ut / ut_per_count).round();
    if counts < 0.0 {
        *at_rail += 1;
        0
    } else if counts > f64::from(u16::MAX) {
        *at_rail += 1;
        u16::MAX
    } else {
        counts as u16
    }
}

/// The value tokens of a line body.
fn tokens(body: &str, separator: Separator) -> Box<dyn Iterator<Item = &str> + '_> {
    match separator {
        Separator::Auto => Box::new(body.split([',', ';', ' ', '\t']).filter(|t| !t.is_empty())),
        Separator::Space => Box::new(body.split(' ').filter(|t| !t.is_empty())),
        // An empty field between two commas is a missing value, not nothing.
        Separator::Comma => Box::new(body.split(',').map(str::trim)),
        Separator::Tab => Box::new(body.split('\t').map(str::trim)),
    }
}

/// Formats one frame as a text line of this format (the virtual device and the docs' example).
pub fn encode_line(format: &TextFormat, counts: &[u16], out: &mut Vec<u8>) {
    use std::fmt::Write as _;
    let n = counts.len() / 3;
    let sep = match format.separator {
        Separator::Comma => ",",
        Separator::Tab => "\t",
        Separator::Space | Separator::Auto => " ",
    };
    let mut line = String::with_capacity(8 * counts.len());
    if let Some(prefix) = &format.prefix {
        line.push_str(prefix);
        line.push(' ');
    }
    for i in 0..counts.len() {
        let c = match format.order {
            ValueOrder::SensorMajor => counts[i],
            ValueOrder::AxisMajor => counts[3 * (i % n) + i / n],
        };
        if i > 0 {
            line.push_str(sep);
        }
        let _ = match format.unit {
            LinkUnit::Counts => write!(line, "{c}"),
            LinkUnit::Microtesla => write!(
                line,
                "{:.2}",
                (f64::from(c) - MICROTESLA_ZERO_COUNTS) * format.ut_per_count
            ),
        };
    }
    line.push_str("\r\n");
    out.extend_from_slice(line.as_bytes());
}

#[cfg(test)]
mod tests {
    use super::*;

    fn format(n: usize) -> TextFormat {
        TextFormat::new(&LinkConfig::default(), n)
    }

    #[test]
    fn axis_major_lines_are_reordered_to_sensor_major() {
        let mut f = format(2);
        f.order = ValueOrder::AxisMajor;
        let mut d = TextDecoder::new(f.clone());
        // x1 x2 y1 y2 z1 z2
        let frames = d.feed_collect(b"\n1 2 3 4 5 6\n");
        assert_eq!(frames[0].counts, vec![1, 3, 5, 2, 4, 6]);
        let mut out = Vec::new();
        encode_line(&f, &frames[0].counts, &mut out);
        assert_eq!(out, b"1 2 3 4 5 6\r\n");
    }

    #[test]
    fn microtesla_values_map_to_fixed_point_and_beyond_range_to_the_rail() {
        let mut f = format(1);
        f.unit = LinkUnit::Microtesla;
        let mut d = TextDecoder::new(f);
        let frames = d.feed_collect(b"\n-1.5 0 700\n");
        assert_eq!(frames[0].counts, vec![32768 - 75, 32768, u16::MAX]);
        assert_eq!(d.stats().values_at_rail, 1);
    }

    #[test]
    fn separators_follow_the_setting() {
        let mut f = format(1);
        f.separator = Separator::Comma;
        let mut d = TextDecoder::new(f);
        let frames = d.feed_collect(b"\n1, 2 ,3\n1,,2,3\n1 2 3\n");
        assert_eq!(frames.len(), 1);
        assert_eq!(frames[0].counts, vec![1, 2, 3]);
        assert_eq!(d.stats().discarded.not_a_number, 2);
    }
}

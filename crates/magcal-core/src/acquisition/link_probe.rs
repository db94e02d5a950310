//! Guessing a link's format from the first bytes a port sent, so the Start screen can propose
//! a `[link]` section for a rig whose firmware is not magcal's (SPEC §11).

use crate::acquisition::codec::Decoder;
use crate::rig::{LinkConfig, LinkFormat, LinkUnit, Rig, Separator};

/// Bytes a source keeps from the start of a connection for the probe and the Start screen.
pub const FIRST_BYTES_MAX: usize = 4096;
/// Lines the Start screen shows.
pub const FIRST_LINES_MAX: usize = 20;
/// Longest line shown, in characters (the rest is elided).
const SHOWN_LINE_CHARS: usize = 160;

/// What the first bytes look like.
#[derive(Debug, Clone, PartialEq)]
pub enum LinkGuess {
    /// Too little arrived to tell.
    Nothing,
    /// v1 frames of this many sensors.
    V1 { sensor_count: usize, frames: usize },
    /// Lines of numbers.
    Text {
        prefix: Option<String>,
        separator: Separator,
        values_per_line: usize,
        /// Values with a decimal point: likely µT from digital sensors.
        decimals: bool,
        /// How many complete lines had this shape, of how many.
        matching_lines: usize,
        lines: usize,
    },
    /// Bytes arrived but neither frames nor lines of numbers (wrong baud rate?).
    Unrecognised { bytes: usize },
}

/// The probe's proposal, compared with a rig.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkProposal {
    pub guess: LinkGuess,
    /// The `[link]` section the bytes suggest (the rig's own link where nothing is known).
    pub link: LinkConfig,
    /// Sensors the data implies (values per line / 3, or the v1 size byte).
    pub sensor_count: Option<usize>,
    /// The bytes fit the rig as it is: same format, prefix and sensor count.
    pub matches_rig: bool,
    /// One sentence for the operator.
    pub summary: String,
}

/// Proposes a link for `first_bytes`, checked against `rig`.
pub fn propose(first_bytes: &[u8], rig: &Rig) -> LinkProposal {
    let guess = guess(first_bytes);
    let n = rig.sensor_count();
    let mut link = rig.link.clone();
    let (sensor_count, matches_rig, summary) = match &guess {
        LinkGuess::Nothing => (None, false, "nothing received yet".to_string()),
        LinkGuess::Unrecognised { bytes } => (
            None,
            false,
            format!(
                "{bytes} bytes but neither v1 frames nor lines of numbers: wrong baud rate? \
                 (the rig says {})",
                rig.link.baud
            ),
        ),
        LinkGuess::V1 { sensor_count, .. } => {
            link = LinkConfig {
                format: LinkFormat::V1,
                baud: rig.link.baud,
                ..LinkConfig::default()
            };
            let ok = rig.link.format == LinkFormat::V1 && *sensor_count == n;
            (
                Some(*sensor_count),
                ok,
                format!(
                    "v1 frames of {sensor_count} sensors{}",
                    fit_note(ok, *sensor_count, n)
                ),
            )
        }
        LinkGuess::Text {
            prefix,
            separator,
            values_per_line,
            decimals,
            matching_lines,
            lines,
        } => {
            link.format = LinkFormat::Text;
            link.prefix = prefix.clone();
            link.separator = *separator;
            if *decimals {
                link.unit = LinkUnit::Microtesla;
            }
            let sensors = values_per_line
                .is_multiple_of(3)
                .then_some(values_per_line / 3);
            let ok = rig.link.format == LinkFormat::Text
                && rig.link.prefix == *prefix
                && sensors == Some(n)
                && (rig.link.unit == LinkUnit::Microtesla) == *decimals;
            let shape = match sensors {
                Some(s) => format!("{values_per_line} values per line = {s} sensors × 3"),
                None => format!("{values_per_line} values per line, not a multiple of 3"),
            };
            let prefix_note = prefix
                .as_ref()
                .map(|p| format!(" after {p:?}"))
                .unwrap_or_default();
            (
                sensors,
                ok,
                format!(
                    "text lines ({matching_lines} of {lines} alike): {shape}{prefix_note}, \
                     separated by {}{}{}",
                    separator_name(*separator),
                    if *decimals {
                        ", with decimals (µT?)"
                    } else {
                        ""
                    },
                    fit_note(ok, sensors.unwrap_or(0), n)
                ),
            )
        }
    };
    LinkProposal {
        guess,
        link,
        sensor_count,
        matches_rig,
        summary,
    }
}

fn fit_note(ok: bool, got: usize, rig: usize) -> String {
    if ok {
        ": matches the rig".into()
    } else if got != rig {
        format!(": the rig has {rig} sensors")
    } else {
        ": the rig's [link] says otherwise".into()
    }
}

fn separator_name(s: Separator) -> &'static str {
    match s {
        Separator::Comma => "commas",
        Separator::Space => "spaces",
        Separator::Tab => "tabs",
        Separator::Auto => "mixed separators",
    }
}

/// What the bytes look like, without a rig.
pub fn guess(bytes: &[u8]) -> LinkGuess {
    if bytes.is_empty() {
        return LinkGuess::Nothing;
    }
    let mut decoder = Decoder::new();
    let frames = decoder.feed_collect(bytes);
    if let Some(first) = frames.first() {
        let sensor_count = first.sensor_count();
        return LinkGuess::V1 {
            sensor_count,
            frames: frames.len(),
        };
    }
    let mut lines: Vec<&[u8]> = bytes.split(|&b| b == b'\n').collect();
    // The last piece has no newline yet and the first may be a line's tail.
    lines.pop();
    if lines.len() > 1 {
        lines.remove(0);
    }
    let shapes: Vec<LineShape> = lines.iter().filter_map(|l| line_shape(l)).collect();
    let mut best: Option<(&LineShape, usize)> = None;
    for s in &shapes {
        let count = shapes.iter().filter(|o| o.same(s)).count();
        if best.is_none_or(|(_, c)| count > c) {
            best = Some((s, count));
        }
    }
    match best {
        Some((shape, matching)) => LinkGuess::Text {
            prefix: shape.prefix.clone(),
            separator: shape.separator,
            values_per_line: shape.values,
            decimals: shapes.iter().any(|o| o.same(shape) && o.decimals),
            matching_lines: matching,
            lines: lines.len(),
        },
        None if lines.is_empty() && bytes.len() < 256 => LinkGuess::Nothing,
        None => LinkGuess::Unrecognised { bytes: bytes.len() },
    }
}

struct LineShape {
    prefix: Option<String>,
    separator: Separator,
    values: usize,
    decimals: bool,
}

impl LineShape {
    fn same(&self, other: &LineShape) -> bool {
        self.prefix == other.prefix
            && self.separator == other.separator
            && self.values == other.values
    }
}

/// A line's label, separator and number of values, if it is a line of (at least 3) numbers.
fn line_shape(line: &[u8]) -> Option<LineShape> {
    let text = std::str::from_utf8(line).ok()?.trim();
    let start = text.find(|c: char| c.is_ascii_digit() || c == '-' || c == '+' || c == '.')?;
    let (label, body) = text.split_at(start);
    let label = label.trim();
    let separator = if body.contains(',') {
        Separator::Comma
    } else if body.contains('\t') {
        Separator::Tab
    } else {
        Separator::Space
    };
    let tokens: Vec<&str> = match separator {
        Separator::Comma => body.split(',').map(str::trim).collect(),
        Separator::Tab => body.split('\t').map(str::trim).collect(),
        _ => body.split(' ').filter(|t| !t.is_empty()).collect(),
    };
    if tokens.len() < 3 || tokens.iter().any(|t| t.parse::<f64>().is_err()) {
        return None;
    }
    Some(LineShape {
        prefix: (!label.is_empty()).then(|| label.to_string()),
        separator,
        values: tokens.len(),
        decimals: tokens.iter().any(|t| t.contains('.')),
    })
}

/// The first lines of `bytes` for display: non-printable bytes as `\xNN`, long lines elided.
pub fn first_lines(bytes: &[u8]) -> Vec<String> {
    bytes
        .split(|&b| b == b'\n')
        .take(FIRST_LINES_MAX)
        .map(|line| {
            let mut shown = String::new();
            for &b in line.strip_suffix(b"\r").unwrap_or(line) {
                if shown.chars().count() >= SHOWN_LINE_CHARS {
                    shown.push('…');
                    break;
                }
                if b.is_ascii_graphic() || b == b' ' {
                    shown.push(char::from(b));
                } else {
                    shown.push_str(&format!("\\x{b:02x}"));
                }
            }
            shown
        })
        .filter(|l| !l.is_empty())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::codec::encode_frame_to_vec;
    use crate::acquisition::frame::Frame;

    #[test]
    fn v1_frames_are_recognised_with_their_size() {
        let rig = Rig::default_rig();
        let frame = Frame {
            seq: 1,
            device_time_us: 0,
            counts: vec![30000; 96],
        };
        let mut bytes = vec![0x13, 0x37];
        bytes.extend(encode_frame_to_vec(&frame).unwrap());
        let p = propose(&bytes, &rig);
        assert_eq!(p.sensor_count, Some(32));
        assert!(p.matches_rig, "{}", p.summary);
    }

    #[test]
    fn labelled_text_lines_propose_prefix_separator_and_count() {
        let rig = Rig::default_rig();
        let line = (0..96).map(|i| i.to_string()).collect::<Vec<_>>().join(",");
        let bytes = format!("23,4\nboot ok\nRaw: {line}\r\nRaw: {line}\r\nRaw: 1,2");
        let p = propose(bytes.as_bytes(), &rig);
        assert_eq!(p.link.format, LinkFormat::Text);
        assert_eq!(p.link.prefix.as_deref(), Some("Raw:"));
        assert_eq!(p.link.separator, Separator::Comma);
        assert_eq!(p.sensor_count, Some(32));
        // The built-in rig is v1, so the proposal differs from it.
        assert!(!p.matches_rig);
        assert!(p.summary.contains("96 values"), "{}", p.summary);
    }

    #[test]
    fn noise_is_unrecognised_and_shown_escaped() {
        let noise: Vec<u8> = (0..600u32).map(|i| (i * 37 % 251) as u8).collect();
        assert!(matches!(guess(&noise), LinkGuess::Unrecognised { .. }));
        assert_eq!(first_lines(b"a\x01b\r\n\nc"), vec!["a\\x01b", "c"]);
    }
}

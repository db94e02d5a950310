//! Any byte stream, fed in any chunking, must leave the text decoder unpanicked, bounded and
//! with every line accounted for: a frame, a blank line or a discarded line (by reason), and
//! every byte in a counted line, discarded, or pending.
#![no_main]

use libfuzzer_sys::fuzz_target;
use magcal_core::acquisition::text::{MAX_LINE_BYTES, TextDecoder, TextFormat};
use magcal_core::rig::{LinkConfig, LinkUnit, Separator, ValueOrder};

fuzz_target!(|data: &[u8]| {
    // The first two bytes pick the format and the chunk size, the rest is the stream.
    let [control, shape, stream @ ..] = data else {
        return;
    };
    let chunk = usize::from(control & 0x3f) + 1;
    let link = LinkConfig {
        prefix: (shape & 0x01 != 0).then(|| "Raw:".to_string()),
        separator: [Separator::Auto, Separator::Comma, Separator::Space, Separator::Tab]
            [usize::from((shape >> 1) & 0x03)],
        order: if shape & 0x08 != 0 {
            ValueOrder::AxisMajor
        } else {
            ValueOrder::SensorMajor
        },
        unit: if shape & 0x10 != 0 {
            LinkUnit::Microtesla
        } else {
            LinkUnit::Counts
        },
        ..LinkConfig::default()
    };
    // Small sensor counts, so short inputs can form good lines.
    let sensors = usize::from((shape >> 5) & 0x03) + 1;
    let mut decoder = TextDecoder::new(TextFormat::new(&link, sensors));
    let mut frames = 0u64;
    for part in stream.chunks(chunk) {
        decoder.feed_at(part, 0, |f| {
            assert_eq!(f.counts.len(), 3 * sensors);
            frames += 1;
        });
        assert!(decoder.pending_bytes() <= MAX_LINE_BYTES);
    }
    let s = decoder.stats();
    assert_eq!(s.bytes, stream.len() as u64);
    assert_eq!(s.frames, frames);
    let newlines = stream.iter().filter(|&&b| b == b'\n').count() as u64;
    assert_eq!(s.frames + s.blank_lines + s.discarded.total(), newlines);
    assert!(s.discarded_bytes + decoder.pending_bytes() as u64 <= s.bytes);
    if control & 0x80 != 0 {
        decoder.reset_link();
        assert_eq!(decoder.pending_bytes(), 0);
    }
});

//! Any byte stream, fed in any chunking, must leave the decoder unpanicked and every byte
//! accounted for: in a good frame, discarded, or pending.
#![no_main]

use libfuzzer_sys::fuzz_target;
use magcal_core::acquisition::codec::{Decoder, frame_len};

fuzz_target!(|data: &[u8]| {
    // The first byte picks the decoder and the chunk size, the rest is the stream.
    let Some((&control, stream)) = data.split_first() else {
        return;
    };
    let chunk = usize::from(control & 0x3f) + 1;
    let mut decoder = if control & 0x40 != 0 {
        Decoder::with_sensor_count(32)
    } else {
        Decoder::new()
    };
    let mut frame_bytes = 0u64;
    let mut sizes = Vec::new();
    for part in stream.chunks(chunk) {
        decoder.feed(part, |f| {
            frame_bytes += frame_len(f.sensor_count()) as u64;
            sizes.push(f.sensor_count());
        });
    }
    let s = decoder.stats();
    assert_eq!(s.bytes, stream.len() as u64);
    assert_eq!(s.frames, sizes.len() as u64);
    // Duplicates are not delivered; their size is known only when all frames agree.
    if s.duplicate_frames == 0 {
        assert_eq!(
            s.bytes,
            frame_bytes + s.discarded_bytes + decoder.pending_bytes() as u64
        );
    }
    if control & 0x80 != 0 {
        decoder.reset_link();
        assert_eq!(decoder.pending_bytes(), 0);
    }
});

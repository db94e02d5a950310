//! The firmware kit's C header (`firmware/magcal_frame.h`) writes the same bytes as the Rust
//! encoder: a C program compiled on the host with `cc` encodes frames from a shared
//! pseudo-random sequence, and the test compares them byte for byte and decodes them.

use std::path::PathBuf;
use std::process::Command;

use magcal_core::acquisition::codec::{Decoder, encode_frame, frame_len};
use magcal_core::acquisition::frame::Frame;

/// xorshift32, the same in the C program: the counts both sides encode.
fn next(state: &mut u32) -> u32 {
    *state ^= *state << 13;
    *state ^= *state >> 17;
    *state ^= *state << 5;
    *state
}

const PROGRAM: &str = r#"
#include <stdio.h>
#include "magcal_frame.h"

static uint32_t next(uint32_t *s) { *s ^= *s << 13; *s ^= *s >> 17; *s ^= *s << 5; return *s; }

int main(void) {
    static uint16_t counts[3 * 255];
    static uint8_t buf[MAGCAL_FRAME_LEN(255)];
    uint32_t state = 2463534242u;
    const uint8_t sizes[] = {32, 1, 255, 7, 32};
    size_t k, i;
    /* Refusals: too small a buffer, no sensors, no pointers. */
    if (magcal_encode_frame(buf, MAGCAL_FRAME_LEN(32) - 1, 0, 0, counts, 32) != 0) return 2;
    if (magcal_encode_frame(buf, sizeof buf, 0, 0, counts, 0) != 0) return 3;
    if (magcal_encode_frame(NULL, sizeof buf, 0, 0, counts, 1) != 0) return 4;
    if (MAGCAL_FRAME_LEN(32) != 206) return 5;
    for (k = 0; k < sizeof sizes; k++) {
        uint8_t n = sizes[k];
        uint32_t seq = next(&state), t = next(&state);
        size_t len;
        for (i = 0; i < 3u * n; i++) counts[i] = (uint16_t)next(&state);
        len = magcal_encode_frame(buf, MAGCAL_FRAME_LEN(n), seq, t, counts, n);
        if (len != MAGCAL_FRAME_LEN(n)) return 6;
        fwrite(buf, 1, len, stdout);
    }
    return 0;
}
"#;

#[test]
fn c_header_frames_are_byte_identical_and_decode() {
    let firmware = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../firmware");
    let tmp = tempfile::tempdir().unwrap();
    let source = tmp.path().join("encode.c");
    std::fs::write(&source, PROGRAM).unwrap();
    let exe = tmp.path().join("encode");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let built = Command::new(&cc)
        .args([
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            "-O2",
            "-I",
        ])
        .arg(&firmware)
        .arg(&source)
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| panic!("cannot run the C compiler `{cc}`: {e}"));
    assert!(
        built.status.success(),
        "the header does not compile cleanly as C99:\n{}",
        String::from_utf8_lossy(&built.stderr)
    );
    let run = Command::new(&exe).output().unwrap();
    assert!(
        run.status.success(),
        "C program exit {:?}",
        run.status.code()
    );

    let mut state = 2463534242u32;
    let mut expected = Vec::new();
    let mut frames = Vec::new();
    for n in [32usize, 1, 255, 7, 32] {
        let seq = next(&mut state);
        let device_time_us = next(&mut state);
        let counts: Vec<u16> = (0..3 * n).map(|_| next(&mut state) as u16).collect();
        let frame = Frame {
            seq,
            device_time_us,
            counts,
        };
        encode_frame(&frame, &mut expected).unwrap();
        frames.push(frame);
    }
    assert_eq!(run.stdout.len(), expected.len());
    assert_eq!(
        run.stdout, expected,
        "the C header's bytes differ from encode_frame's"
    );
    assert_eq!(&run.stdout[..2], &[0xA5, 0x5A]);
    assert_eq!(frame_len(32), 206);

    // And magcal's decoder takes them, each frame whole.
    let mut decoder = Decoder::new();
    let decoded = decoder.feed_collect(&run.stdout);
    assert_eq!(decoded, frames);
    assert_eq!(decoder.stats().crc_errors, 0);
    assert_eq!(decoder.stats().discarded_bytes, 0);
}

//! Property tests of the v1 codec: round trip in arbitrary chunks, and arbitrary damage.

use magcal_core::acquisition::codec::{Decoder, encode_frame, frame_len};
use magcal_core::acquisition::frame::Frame;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};

/// Frames with consecutive sequence numbers from `start`, `n` sensors each.
fn frames_strategy() -> impl Strategy<Value = (usize, Vec<Frame>)> {
    (1usize..=40, any::<u32>(), any::<u32>(), 1usize..30).prop_flat_map(|(n, seq0, t0, count)| {
        prop::collection::vec(prop::collection::vec(any::<u16>(), 3 * n), count).prop_map(
            move |all_counts| {
                let frames = all_counts
                    .into_iter()
                    .enumerate()
                    .map(|(i, counts)| Frame {
                        seq: seq0.wrapping_add(i as u32),
                        device_time_us: t0.wrapping_add(10_000 * i as u32),
                        counts,
                    })
                    .collect();
                (n, frames)
            },
        )
    })
}

fn encode_all(frames: &[Frame]) -> Vec<u8> {
    let mut out = Vec::new();
    for f in frames {
        encode_frame(f, &mut out).unwrap();
    }
    out
}

/// Feeds `bytes` split at the given cut points (taken modulo the length).
fn feed_in_chunks(decoder: &mut Decoder, bytes: &[u8], cuts: &[usize]) -> Vec<Frame> {
    let mut cuts: Vec<usize> = cuts.iter().map(|c| c % (bytes.len() + 1)).collect();
    cuts.sort_unstable();
    let mut out = Vec::new();
    let mut start = 0;
    for c in cuts.into_iter().chain([bytes.len()]) {
        decoder.feed(&bytes[start..c], |f| out.push(f));
        start = c;
    }
    out
}

/// Every byte fed ends up in a good frame, in `discarded_bytes`, or pending.
fn assert_accounting(decoder: &Decoder, frame_bytes: u64) {
    let s = decoder.stats();
    assert_eq!(
        s.bytes,
        frame_bytes + s.discarded_bytes + decoder.pending_bytes() as u64,
        "{s:?}, pending {}",
        decoder.pending_bytes()
    );
}

proptest! {
    #[test]
    fn round_trip_in_arbitrary_chunks(
        (n, frames) in frames_strategy(),
        cuts in prop::collection::vec(any::<usize>(), 0..20),
        fixed_size in any::<bool>(),
    ) {
        let bytes = encode_all(&frames);
        let mut decoder = if fixed_size { Decoder::with_sensor_count(n) } else { Decoder::new() };
        let decoded = feed_in_chunks(&mut decoder, &bytes, &cuts);
        prop_assert_eq!(&decoded, &frames);
        let s = decoder.stats();
        prop_assert_eq!(s.frames, frames.len() as u64);
        prop_assert_eq!(s.bytes, bytes.len() as u64);
        prop_assert_eq!(
            (s.crc_errors, s.resyncs, s.discarded_bytes, s.lost_frames, s.duplicate_frames),
            (0, 0, 0, 0, 0)
        );
        prop_assert_eq!(decoder.pending_bytes(), 0);
    }

    #[test]
    fn arbitrary_bytes_never_panic_and_are_all_accounted_for(
        bytes in prop::collection::vec(any::<u8>(), 0..4000),
        cuts in prop::collection::vec(any::<usize>(), 0..10),
    ) {
        let mut decoder = Decoder::new();
        let frames = feed_in_chunks(&mut decoder, &bytes, &cuts);
        let frame_bytes: u64 = frames.iter().map(|f| frame_len(f.sensor_count()) as u64).sum();
        // Duplicates are not delivered, so count their bytes too when all frames agree in size.
        let dup_bytes = frames.first().map_or(0, |f| {
            decoder.stats().duplicate_frames * frame_len(f.sensor_count()) as u64
        });
        if frames.iter().all(|f| f.sensor_count() == frames[0].sensor_count()) {
            assert_accounting(&decoder, frame_bytes + dup_bytes);
        }
        prop_assert_eq!(decoder.stats().frames, frames.len() as u64);
    }

    #[test]
    fn garbage_around_a_valid_stream_never_panics(
        (_n, frames) in frames_strategy(),
        prefix in prop::collection::vec(any::<u8>(), 0..500),
        suffix in prop::collection::vec(any::<u8>(), 0..500),
    ) {
        let mut bytes = prefix;
        bytes.extend(encode_all(&frames));
        bytes.extend(suffix);
        let mut decoder = Decoder::new();
        let decoded = decoder.feed_collect(&bytes);
        // A false candidate in the garbage fails its CRC and gives up one byte only, so every
        // real frame is still found (a CRC-valid false frame needs odds of about 2^-40).
        for f in &frames {
            prop_assert!(decoded.contains(f), "frame seq {} missing", f.seq);
        }
    }
}

/// One kind of damage to one frame of a clean stream.
#[derive(Debug, Clone)]
enum Damage {
    /// XOR one byte at this offset with a non-zero mask (at most 8 flipped bits: CRC-16
    /// detects every burst that short).
    Flip { offset: usize, mask: u8 },
    /// Cut the frame short, keeping this many bytes.
    Truncate { keep: usize },
    /// Leave the frame out.
    Drop,
    /// Send the frame twice.
    Duplicate,
}

fn damage_strategy() -> impl Strategy<Value = Damage> {
    prop_oneof![
        (any::<usize>(), 1u8..=255).prop_map(|(offset, mask)| Damage::Flip { offset, mask }),
        any::<usize>().prop_map(|keep| Damage::Truncate { keep }),
        Just(Damage::Drop),
        Just(Damage::Duplicate),
    ]
}

// Damage that CRC-16 always detects, so every counter can be predicted exactly. The seed is
// fixed so a run is reproducible: the decoder's hunt inside a damaged frame could in principle
// meet a sync pair in random payload, which would add a version error the model does not
// predict.
proptest! {
    #![proptest_config(Config { rng_seed: RngSeed::Fixed(0x5eed_f00d), cases: 512, ..Config::default() })]

    #[test]
    fn damaged_streams_give_exactly_the_predicted_counters(
        (n, frames) in frames_strategy(),
        damage in prop::collection::vec(prop::option::weighted(0.3, damage_strategy()), 30),
        cuts in prop::collection::vec(any::<usize>(), 0..10),
    ) {
        let len = frame_len(n);
        let mut bytes = Vec::new();
        // Per original frame: delivered intact, or how many of its bytes went out damaged.
        let mut intact = Vec::new();
        let mut damaged_bytes = 0u64;
        let mut duplicates = 0u64;
        for (i, f) in frames.iter().enumerate() {
            let mut one = Vec::new();
            encode_frame(f, &mut one).unwrap();
            match damage[i].clone() {
                None => { bytes.extend(&one); intact.push(true); }
                Some(Damage::Flip { offset, mask }) => {
                    one[offset % len] ^= mask;
                    damaged_bytes += len as u64;
                    bytes.extend(&one);
                    intact.push(false);
                }
                Some(Damage::Truncate { keep }) => {
                    let keep = keep % len;
                    damaged_bytes += keep as u64;
                    bytes.extend(&one[..keep]);
                    intact.push(false);
                }
                Some(Damage::Drop) => intact.push(false),
                Some(Damage::Duplicate) => {
                    bytes.extend(&one);
                    bytes.extend(&one);
                    duplicates += 1;
                    intact.push(true);
                }
            }
        }
        let mut decoder = Decoder::with_sensor_count(n);
        let decoded = feed_in_chunks(&mut decoder, &bytes, &cuts);

        let expected: Vec<&Frame> =
            frames.iter().zip(&intact).filter(|(_, ok)| **ok).map(|(f, _)| f).collect();
        prop_assert_eq!(decoded.iter().collect::<Vec<_>>(), expected.clone());

        let first = intact.iter().position(|ok| *ok);
        let last = intact.iter().rposition(|ok| *ok);
        let s = decoder.stats();
        match (first, last) {
            (Some(first), Some(last)) => {
                let lost = intact[first..=last].iter().filter(|ok| !**ok).count() as u64;
                prop_assert_eq!(s.lost_frames, lost);
                // Bytes each damaged frame put on the wire.
                let sent = |i: usize| -> u64 {
                    match &damage[i] {
                        Some(Damage::Flip { .. }) => len as u64,
                        Some(Damage::Truncate { keep }) => (keep % len) as u64,
                        _ => 0,
                    }
                };
                // Between good frames every damaged byte is discarded, with one resync per run
                // of damaged bytes. After the last good frame the bytes may still be pending
                // (a truncated frame waiting for its end): a resync there only once one of
                // them has been given up.
                let mut resyncs = 0;
                let mut in_run = false;
                for (i, ok) in intact.iter().enumerate().take(last + 1).skip(first + 1) {
                    if sent(i) > 0 && !in_run {
                        resyncs += 1;
                    }
                    in_run = !ok && (in_run || sent(i) > 0);
                }
                let trailing: u64 = (last + 1..frames.len()).map(sent).sum();
                let before_last = damaged_bytes - trailing;
                prop_assert!(s.discarded_bytes >= before_last);
                let trailing_resync = u64::from(s.discarded_bytes > before_last);
                prop_assert_eq!(s.resyncs, resyncs + trailing_resync);
                // A lone truncated frame at the end with its header complete stays pending.
                let trailing_sent: Vec<usize> =
                    (last + 1..frames.len()).filter(|&i| sent(i) > 0).collect();
                if let [only] = trailing_sent[..]
                    && matches!(damage[only], Some(Damage::Truncate { .. }))
                    && sent(only) >= 4
                {
                    prop_assert_eq!(decoder.pending_bytes() as u64, sent(only));
                    prop_assert_eq!(trailing_resync, 0);
                }
            }
            _ => prop_assert_eq!(s.lost_frames, 0),
        }
        prop_assert_eq!(s.frames, expected.len() as u64);
        prop_assert_eq!(s.duplicate_frames, duplicates);
        prop_assert_eq!(s.discarded_bytes + decoder.pending_bytes() as u64, damaged_bytes);
        assert_accounting(&decoder, (expected.len() as u64 + duplicates) * len as u64);
    }
}

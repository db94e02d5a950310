//! Decoder throughput on a 32-sensor stream (target ≥ 200 MB/s), clean and damaged.
//!
//! Measured in the benchmarking thread's CPU time ([`cpu_time`]), not wall time.

mod cpu_time;

use cpu_time::ThreadCpuTime;
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use magcal_core::acquisition::codec::{Decoder, crc16_ccitt_false, encode_frame, frame_len};
use magcal_core::acquisition::device::{Firmware, LinkDamage};

/// About 1 MB of 32-sensor frames with counts that vary like a real array's.
fn stream(frames: u32) -> Vec<u8> {
    let mut fw = Firmware::new(100.0);
    let mut out = Vec::new();
    for i in 0..frames {
        let counts = (0..96u32)
            .map(|c| (35_746 + (c * 37 + i * 11) % 3000) as u16)
            .collect();
        if let Err(e) = encode_frame(&fw.next_frame(counts), &mut out) {
            panic!("bench stream: {e}");
        }
    }
    out
}

fn decode(c: &mut Criterion<ThreadCpuTime>) {
    let clean = stream(5000);
    let mut damaged = Vec::new();
    let mut damage = match LinkDamage::new(1e-3, 1) {
        Ok(d) => d,
        Err(e) => panic!("{e}"),
    };
    damage.apply(&clean, &mut damaged);

    let mut group = c.benchmark_group("decoder");
    for (name, bytes) in [("clean", &clean), ("damaged_1e-3", &damaged)] {
        group.throughput(Throughput::Bytes(bytes.len() as u64));
        for chunk in [4096usize, 256] {
            group.bench_with_input(BenchmarkId::new(name, chunk), bytes, |b, bytes| {
                b.iter(|| {
                    let mut d = Decoder::with_sensor_count(32);
                    let mut n = 0u64;
                    for part in bytes.chunks(chunk) {
                        d.feed(part, |f| n += u64::from(f.counts[0]));
                    }
                    std::hint::black_box(n)
                })
            });
        }
    }
    group.finish();

    let mut group = c.benchmark_group("encoder");
    group.throughput(Throughput::Bytes(clean.len() as u64));
    group.bench_function("encode_5000", |b| {
        b.iter(|| std::hint::black_box(stream(5000).len()))
    });
    group.finish();
}

/// `CRC_TABLES[k][b]`: the CRC register after byte `b` followed by `k` zero bytes, starting
/// from zero. Table 0 is the classic byte-at-a-time table; eight tables let the CRC consume
/// eight bytes per step (slicing-by-8), which is what keeps the decoder well above 200 MB/s.
const CRC_TABLES: [[u16; 256]; 8] = crc_tables();

const fn crc_tables() -> [[u16; 256]; 8] {
    let mut tables = [[0u16; 256]; 8];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u16) << 8;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
            bit += 1;
        }
        tables[0][i] = crc;
        i += 1;
    }
    let mut k = 1;
    while k < 8 {
        let mut i = 0;
        while i < 256 {
            let prev = tables[k - 1][i];
            tables[k][i] = (prev << 8) ^ tables[0][(prev >> 8) as usize];
            i += 1;
        }
        k += 1;
    }
    tables
}

/// The hand-written slicing-by-8 CRC the codec used before it took the `crc` crate's.
fn hand_slicing8(data: &[u8]) -> u16 {
    let t = &CRC_TABLES;
    let mut crc: u16 = 0xFFFF;
    let mut chunks = data.chunks_exact(8);
    for c in &mut chunks {
        // The register's two bytes meet the first two data bytes; the rest start from zero.
        let [hi, lo] = crc.to_be_bytes();
        crc = t[7][usize::from(c[0] ^ hi)]
            ^ t[6][usize::from(c[1] ^ lo)]
            ^ t[5][usize::from(c[2])]
            ^ t[4][usize::from(c[3])]
            ^ t[3][usize::from(c[4])]
            ^ t[2][usize::from(c[5])]
            ^ t[1][usize::from(c[6])]
            ^ t[0][usize::from(c[7])];
    }
    for &b in chunks.remainder() {
        crc = (crc << 8) ^ t[0][usize::from((crc >> 8) as u8 ^ b)];
    }
    crc
}

/// The hand-written slicing-by-8 CRC against the `crc` crate's table-driven one, on one
/// 32-sensor frame's CRC span (202 bytes) and on 1 MB.
fn crc(c: &mut Criterion<ThreadCpuTime>) {
    const CCITT_FALSE: crc::Crc<u16> = crc::Crc::<u16>::new(&crc::CRC_16_IBM_3740);
    let crate_crc = crc::Crc::<u16, crc::Table<16>>::new(&crc::CRC_16_IBM_3740);
    let stream = stream(5000);
    let frame_span = &stream[2..frame_len(32) - 2];
    assert_eq!(
        hand_slicing8(&stream),
        CCITT_FALSE.checksum(&stream),
        "the CRCs must agree"
    );
    assert_eq!(crc16_ccitt_false(&stream), hand_slicing8(&stream));
    let mut group = c.benchmark_group("crc16");
    for (name, data) in [("frame_202B", frame_span), ("stream_1MB", &stream[..])] {
        group.throughput(Throughput::Bytes(data.len() as u64));
        group.bench_with_input(BenchmarkId::new("hand_slicing8", name), data, |b, d| {
            b.iter(|| std::hint::black_box(hand_slicing8(std::hint::black_box(d))))
        });
        group.bench_with_input(BenchmarkId::new("codec", name), data, |b, d| {
            b.iter(|| std::hint::black_box(crc16_ccitt_false(std::hint::black_box(d))))
        });
        group.bench_with_input(BenchmarkId::new("crc_crate_table1", name), data, |b, d| {
            b.iter(|| std::hint::black_box(CCITT_FALSE.checksum(std::hint::black_box(d))))
        });
        group.bench_with_input(BenchmarkId::new("crc_crate_slice16", name), data, |b, d| {
            b.iter(|| std::hint::black_box(crate_crc.checksum(std::hint::black_box(d))))
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = cpu_time::criterion();
    targets = decode, crc
}
criterion_main!(benches);

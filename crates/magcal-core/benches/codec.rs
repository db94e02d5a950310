//! Decoder throughput on a 32-sensor stream (target ≥ 200 MB/s), clean and damaged.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use magcal_core::acquisition::codec::{Decoder, encode_frame};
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

fn decode(c: &mut Criterion) {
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

criterion_group!(benches, decode);
criterion_main!(benches);

//! One frame → one fix with the live tracker ([`magcal_core::tracking::LiveTracker`]), warm
//! from the previous fix as when tracking: the magnet moves 0.5 mm per frame (5 cm/s at 100
//! frames/s) along a loop through the working volume; frames from the virtual rig (ADC noise,
//! quantisation), located with its true array and the noise per channel. Also a frame without
//! a magnet (the no-magnet test only). And a stream without a magnet on a real bench
//! ([`real_bench_no_magnet`]): offsets drifted since calibration.
//!
//! Measured in the benchmarking thread's CPU time ([`cpu_time`]), not wall time.

mod cpu_time;

use std::hint::black_box;

use cpu_time::ThreadCpuTime;
use criterion::{Criterion, criterion_group, criterion_main};
use magcal_core::acquisition::frame::Frame;
use magcal_core::physics::MagnetPose;
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, VirtualRig};
use magcal_core::tracking::{FixState, LiveTracker};
use nalgebra::Vector3;

/// A closed loop of `n` frames, 0.5 mm apart.
fn frames(vr: &mut VirtualRig, n: usize) -> Vec<Frame> {
    let radius_m = 0.5e-3 * n as f64 / std::f64::consts::TAU;
    (0..n)
        .map(|i| {
            let t = i as f64 / n as f64 * std::f64::consts::TAU;
            let pose = MagnetPose::new(
                Vector3::new(
                    radius_m * t.cos(),
                    0.16 + 0.03 * t.sin(),
                    radius_m * t.sin(),
                ),
                Vector3::new(t.cos(), 0.5, t.sin()),
            );
            vr.set_true_pose(Some(pose));
            Frame {
                seq: i as u32,
                device_time_us: i as u32 * 10_000,
                counts: vr.frame_counts(),
            }
        })
        .collect()
}

fn bench(c: &mut Criterion<ThreadCpuTime>) {
    let rig = Rig::default_rig();
    let readout = rig.readout;
    let mut vr = VirtualRig::new(rig, SimConfig::default());
    let model = vr.truth().array_model();
    let noise = vec![1.5; model.channel_count()];
    let moving = frames(&mut vr, 400);
    vr.set_true_pose(None);
    let empty = Frame {
        seq: 0,
        device_time_us: 0,
        counts: vr.frame_counts(),
    };
    let mut tracker = LiveTracker::new(&model, Some(readout), Some(noise)).expect("tracker");
    // Warm up the loop once: every frame of it must be a fix, or the figure means nothing.
    for (i, f) in moving.iter().enumerate() {
        let fix = tracker.locate_frame(f, i as f64 * 0.01).expect("locate");
        assert_eq!(fix.state, FixState::Fix, "frame {i}");
    }
    let mut group = c.benchmark_group("tracking");
    let mut i = 0;
    group.bench_function("frame_to_fix_warm_32_sensors", |b| {
        b.iter(|| {
            i = (i + 1) % moving.len();
            black_box(tracker.locate_frame(black_box(&moving[i]), 0.0))
        })
    });
    group.bench_function("frame_without_magnet", |b| {
        b.iter(|| black_box(tracker.locate_frame(black_box(&empty), 0.0)))
    });
    group.finish();
}

/// A real bench without a magnet: the virtual rig's offsets have drifted
/// for 25 minutes of warm-up since its true array's offsets were taken, so the signal is above
/// the noise (a reduced χ² of a few tens) but far below any magnet in the working volume. A
/// stream of 3000 frames (30 s at 100 frames/s) goes through the tracker in order, its clock
/// advancing 10 ms a frame, as `magcal track` and the Track screen feed it; the figure is one
/// frame's cost averaged over the stream.
fn real_bench_no_magnet(c: &mut Criterion<ThreadCpuTime>) {
    let rig = Rig::default_rig();
    let readout = rig.readout;
    let mut vr = VirtualRig::new(rig, SimConfig::default().real_bench());
    let model = vr.truth().array_model();
    let noise = vec![1.5; model.channel_count()];
    vr.set_true_pose(None);
    let start_s = 1500.0;
    let stream: Vec<Frame> = (0..3000u32)
        .map(|k| {
            vr.set_time_s(start_s + f64::from(k) * 0.01);
            Frame {
                seq: k,
                device_time_us: k.wrapping_mul(10_000),
                counts: vr.frame_counts(),
            }
        })
        .collect();
    let mut tracker = LiveTracker::new(&model, Some(readout), Some(noise)).expect("tracker");
    // What the stream is called, said once (the figure is of these states).
    let mut states = std::collections::BTreeMap::new();
    for (k, f) in stream.iter().enumerate() {
        let fix = tracker.locate_frame(f, k as f64 * 0.01).expect("locate");
        *states.entry(fix.state.as_str()).or_insert(0usize) += 1;
    }
    eprintln!(
        "real bench without a magnet, {} frames: {states:?}",
        stream.len()
    );
    let mut group = c.benchmark_group("tracking_real_bench");
    let (mut k, mut t_s) = (0usize, stream.len() as f64 * 0.01);
    group.bench_function("frame_without_magnet_drifted_offsets", |b| {
        b.iter(|| {
            k = (k + 1) % stream.len();
            t_s += 0.01;
            black_box(tracker.locate_frame(black_box(&stream[k]), t_s))
        })
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = cpu_time::criterion();
    targets = bench, real_bench_no_magnet
}
criterion_main!(benches);

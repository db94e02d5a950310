//! Calibration speed: the joint fit, the paper's method (200 iterations) and the bundle
//! adjustment on 32 sensors × 99 poses of synthetic data, and the bundle adjustment's growth
//! with the array: 32, 64, 128 and 256 sensors × 99 poses, and with the poses: 32 × 99 and
//! 16 × 200 on ring rigs; and the default fit of a simulated real-bench session (drift, a
//! magnet off its axis, a 1 mm / 1° fixture: what `magcal fit` runs on one)
//! (`cargo bench -p magcal-core --bench calibration`).
//!
//! Benchmark IDs (stable, for the README's table): `calibration/joint_32x99`,
//! `calibration/paper_200_iterations_32x99`, `calibration/bundle_32x99`,
//! `calibration/bundle_real_bench_32x99`, `bundle_scaling/{32,64,128,256}x99`,
//! `bundle_poses/{32x99,16x200}`.
//!
//! Measured in the benchmarking thread's CPU time ([`cpu_time`]), not wall time.

mod cpu_time;

use std::hint::black_box;
use std::ops::ControlFlow;

use cpu_time::ThreadCpuTime;
use criterion::{Criterion, criterion_group, criterion_main};
use magcal_core::calibration::{CalibrationInput, FitOptions, Method, PoseObservation, calibrate};
use magcal_core::model::ArrayModel;
use magcal_core::physics::MagnetPose;
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, simulate_session};
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// The default rig's frame (SPEC §4: the ellipse 0.22 × 0.17 m, layers from y = 0.04 to
/// 0.28 m, sensors facing the vertical axis) with `layers × per_layer` sensors.
fn ring_rig(layers: usize, per_layer: usize) -> Rig {
    let mut rig = Rig::default_rig();
    rig.name = format!("ring-{}", layers * per_layer);
    rig.sensors = (0..layers)
        .flat_map(|layer| (0..per_layer).map(move |j| (layer, j)))
        .enumerate()
        .map(|(i, (layer, j))| {
            let y = 0.04 + 0.24 * layer as f64 / (layers - 1) as f64;
            let step = std::f64::consts::TAU / per_layer as f64;
            let phi = step / 2.0 + step * j as f64;
            let (sin, cos) = phi.sin_cos();
            magcal_core::rig::Sensor {
                id: i as u32 + 1,
                position_m: Vector3::new(0.22 * cos, y, 0.17 * sin),
                axes: Matrix3::from_rows(&[
                    Vector3::new(-sin, 0.0, cos).transpose(),
                    Vector3::y().transpose(),
                    Vector3::new(-cos, 0.0, -sin).transpose(),
                ]),
            }
        })
        .collect();
    rig
}

/// `rig` perturbed (positions σ 6 mm, axes σ 4°, gains σ 10 %) and its 99 poses, placed with
/// the platform's error (0.5 mm, 0.5°).
fn input_for(rig: Rig) -> CalibrationInput {
    input_with_poses(rig, 99)
}

/// [`input_for`] with `poses` poses: the default protocol's poses again and again, each
/// placed with its own error.
fn input_with_poses(rig: Rig, poses: usize) -> CalibrationInput {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut g = |sigma: f64| Normal::new(0.0, sigma).map_or(0.0, |n| n.sample(&mut rng));
    let mut truth = ArrayModel::nominal(&rig);
    for s in &mut truth.sensors {
        s.position_m += Vector3::new(g(0.006), g(0.006), g(0.006));
        let rot = Rotation3::new(Vector3::new(g(0.07), g(0.07), g(0.07)));
        let gains = Vector3::new(1.0 + g(0.1), 1.0 + g(0.1), 1.0 + g(0.1));
        s.gain_counts_per_tesla =
            Matrix3::from_diagonal(&gains) * s.gain_counts_per_tesla * rot.into_inner();
    }
    let noise = 0.15;
    let baseline_counts: Vec<f64> = truth
        .predict_raw_counts(None)
        .into_iter()
        .map(|c| c + g(noise))
        .collect();
    let poses = Protocol::default_protocol()
        .steps
        .iter()
        .filter(|s| s.kind == StepKind::Pose)
        .filter_map(|s| s.pose)
        .cycle()
        .take(poses)
        .map(|pose| {
            let placed = MagnetPose::new(
                pose.position_m + Vector3::new(g(0.0005), g(0.0005), g(0.0005)),
                pose.direction + Vector3::new(g(0.0087), g(0.0087), g(0.0087)),
            );
            (pose, placed)
        })
        .collect::<Vec<_>>()
        .into_iter()
        .map(|(pose, placed)| PoseObservation {
            pose,
            raw_counts: truth
                .predict_raw_counts(Some(&placed))
                .into_iter()
                .map(|c| c + g(noise))
                .collect(),
            std_counts: None,
            offset_counts: None,
        })
        .collect();
    CalibrationInput {
        nominal: rig.clone(),
        moment_am2: rig.magnet.moment_am2,
        baseline_counts,
        drift: None,
        baseline_noise_counts: None,
        poses,
        excluded_channels: Vec::new(),
        excluded_sensors: Vec::new(),
        excluded_poses: Vec::new(),
        offsets: Default::default(),
        holder: Default::default(),
        pose_tolerances: Vec::new(),
    }
}

/// One benchmark: `calibrate` on `input` with `options`, to the end.
fn bench_fit(
    group: &mut criterion::BenchmarkGroup<'_, ThreadCpuTime>,
    name: &str,
    input: &CalibrationInput,
    options: &FitOptions,
) {
    group.bench_function(name, |b| {
        b.iter(|| {
            calibrate(
                black_box(input),
                options,
                &mut |_| ControlFlow::Continue(()),
            )
            .map(|r| r.total_cost)
        })
    });
}

fn bench(c: &mut Criterion<ThreadCpuTime>) {
    let input = input_for(Rig::default_rig());
    assert_eq!(input.poses.len(), 99);
    let mut group = c.benchmark_group("calibration");
    group.sample_size(20);
    for (name, method) in [
        ("joint_32x99", Method::Joint),
        ("paper_200_iterations_32x99", Method::Paper),
        ("bundle_32x99", Method::Bundle),
    ] {
        let options = FitOptions::with_method(method);
        bench_fit(&mut group, name, &input, &options);
    }
    // A simulated real-bench session of the default rig and protocol (seed 1), fitted from
    // its captures as `magcal fit` does: offsets interpolated between its baselines, the
    // placement and the magnet axis estimated.
    let rig = Rig::default_rig();
    let config = SimConfig {
        seed: 1,
        test_poses: 40,
        ..SimConfig::default().real_bench()
    };
    let session = simulate_session(&rig, &Protocol::default_protocol(), &config);
    let real_bench = CalibrationInput::from_captures(&rig, &session.captures)
        .expect("a simulated session is a valid fit input");
    let options = FitOptions::with_method(Method::Bundle);
    bench_fit(&mut group, "bundle_real_bench_32x99", &real_bench, &options);
    group.finish();
}

/// The bundle adjustment's cost against the number of sensors: the Schur complement onto the
/// poses keeps it linear (the target: 256 sensors in at most 10× the time of 32).
fn scaling(c: &mut Criterion<ThreadCpuTime>) {
    let mut group = c.benchmark_group("bundle_scaling");
    group.sample_size(10);
    let options = FitOptions::with_method(Method::Bundle);
    for (layers, per_layer) in [(4, 8), (8, 8), (8, 16), (16, 16)] {
        let input = input_for(ring_rig(layers, per_layer));
        let name = format!("{}x99", layers * per_layer);
        bench_fit(&mut group, &name, &input, &options);
    }
    group.finish();
}

/// The bundle adjustment with more poses than sensors' parameters, where its solves
/// eliminate the poses: 32 sensors × 99 poses and 16 × 200.
fn many_poses(c: &mut Criterion<ThreadCpuTime>) {
    let mut group = c.benchmark_group("bundle_poses");
    group.sample_size(10);
    let options = FitOptions::with_method(Method::Bundle);
    for (layers, per_layer, poses) in [(4, 8, 99), (2, 8, 200)] {
        let input = input_with_poses(ring_rig(layers, per_layer), poses);
        let name = format!("{}x{poses}", layers * per_layer);
        bench_fit(&mut group, &name, &input, &options);
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = cpu_time::criterion();
    targets = bench, scaling, many_poses
}
criterion_main!(benches);

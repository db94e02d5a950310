//! Localization speed on the default rig: warm (from a guess 1 mm / 1° off, as when tracking)
//! and cold (grid search + LM), over 32 poses spread through the working volume; and a warm fix
//! with the exact cylinder field against one with the point dipole (`-- cylinder`).

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use magcal_core::localization::{LocateOptions, Locator, locate};
use magcal_core::magnet::MagnetShape;
use magcal_core::model::ArrayModel;
use magcal_core::physics::MagnetPose;
use magcal_core::rig::Rig;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

struct Case {
    signal: Vec<f64>,
    guess: MagnetPose,
}

fn cases(model: &ArrayModel) -> Vec<Case> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let noise = Normal::new(0.0, 1.5).expect("valid σ");
    let mut out = Vec::new();
    while out.len() < 32 {
        let x: f64 = rng.random_range(-0.18..0.18);
        let z: f64 = rng.random_range(-0.13..0.13);
        if (x / 0.18).powi(2) + (z / 0.13).powi(2) > 1.0 {
            continue;
        }
        let y = rng.random_range(0.02..0.30);
        let direction = Vector3::from_fn(|_, _| noise.sample(&mut rng));
        let truth = MagnetPose::new(Vector3::new(x, y, z), direction);
        let signal = model
            .predict_signal_counts(&truth)
            .into_iter()
            .map(|v| v + noise.sample(&mut rng))
            .collect();
        let guess = MagnetPose::new(
            truth.position_m + Vector3::new(0.0006, -0.0006, 0.0006),
            truth.direction + Vector3::new(0.01, 0.01, -0.01),
        );
        out.push(Case { signal, guess });
    }
    out
}

fn bench(c: &mut Criterion) {
    let model = ArrayModel::nominal(&Rig::default_rig());
    let options = LocateOptions::default();
    let locator = Locator::new(&model, &options).expect("default rig is valid");
    let cases = cases(&model);
    let mut group = c.benchmark_group("localization");
    let mut i = 0;
    group.bench_function("warm_32_sensors", |b| {
        b.iter(|| {
            i = (i + 1) % cases.len();
            let case = &cases[i];
            black_box(locator.locate(black_box(&case.signal), Some(&case.guess)))
        })
    });
    group.bench_function("cold_32_sensors", |b| {
        b.iter(|| {
            i = (i + 1) % cases.len();
            black_box(locator.locate(black_box(&cases[i].signal), None))
        })
    });
    group.bench_function("locator_new_grid", |b| {
        b.iter(|| black_box(Locator::new(black_box(&model), &options)))
    });
    group.bench_function("one_shot_cold_32_sensors", |b| {
        b.iter(|| {
            i = (i + 1) % cases.len();
            black_box(locate(&model, black_box(&cases[i].signal), None, &options))
        })
    });
    group.finish();
}

/// Issue 20: a warm fix with the exact cylinder field (the default rig's 6 × 10 mm magnet)
/// against the same fix with the point dipole, each on signals its own model made.
fn bench_cylinder(c: &mut Criterion) {
    let dipole = ArrayModel::nominal(&Rig::default_rig());
    let cylinder = ArrayModel {
        magnet: MagnetShape::Cylinder {
            diameter_m: 0.006,
            length_m: 0.010,
        },
        ..dipole.clone()
    };
    let options = LocateOptions::default();
    let mut group = c.benchmark_group("cylinder");
    for (name, model) in [
        ("dipole_warm_fix", &dipole),
        ("cylinder_warm_fix", &cylinder),
    ] {
        let locator = Locator::new(model, &options).expect("default rig is valid");
        let cases = cases(model);
        let mut i = 0;
        group.bench_function(name, |b| {
            b.iter(|| {
                i = (i + 1) % cases.len();
                let case = &cases[i];
                black_box(locator.locate(black_box(&case.signal), Some(&case.guess)))
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench, bench_cylinder);
criterion_main!(benches);

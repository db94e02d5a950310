//! Localization speed, per fix, on two rigs: the default rig (32 sensors,
//! point dipole) and `assets/rigs/patch-4x4-ut.toml` (16 µT sensors, its 10 × 10 mm cylinder
//! magnet with the exact field). For each: a warm fix (from a guess 1 mm / 1° off, as when
//! tracking), a cold fix (grid search + LM) and the grid search alone (the start grid scored
//! with the linear moment solve, [`Locator::cold_seeds`]), over 32 poses spread through the
//! rig's working volume (the one `magcal locate` uses). Also the grid's construction, a
//! one-shot cold fix (grid included), and a warm fix with the default rig's 6 × 10 mm
//! cylinder against the point dipole (`-- cylinder`).
//!
//! Measured in the benchmarking thread's CPU time ([`cpu_time`]), not wall time.

mod cpu_time;

use std::hint::black_box;
use std::path::Path;

use cpu_time::ThreadCpuTime;
use criterion::{Criterion, criterion_group, criterion_main};
use magcal_core::localization::{LocateOptions, Locator, WorkingVolume, locate};
use magcal_core::magnet::MagnetShape;
use magcal_core::model::ArrayModel;
use magcal_core::physics::MagnetPose;
use magcal_core::rig::Rig;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Noise added to every channel of the benches' signals (counts; 1.5 µT on the µT patch).
const NOISE_COUNTS: f64 = 1.5;
/// Poses per bench, visited in turn.
const CASES: usize = 32;

struct Case {
    signal: Vec<f64>,
    guess: MagnetPose,
}

/// `CASES` poses drawn uniformly in `volume`, each at least twice the grid's clearance (and
/// the magnet's own size) from every sensor, random directions, with noise.
fn cases(model: &ArrayModel, volume: &WorkingVolume, options: &LocateOptions) -> Vec<Case> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let noise = Normal::new(0.0, NOISE_COUNTS).expect("valid σ");
    let min_distance_m = 2.0 * options.sensor_clearance_m + model.magnet.circumradius_m();
    let mut out = Vec::new();
    while out.len() < CASES {
        let unit = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0));
        let p =
            volume.centre_m + volume.world_from_volume * unit.component_mul(&volume.half_extents_m);
        let clear = model
            .sensors
            .iter()
            .all(|s| (s.position_m - p).norm() >= min_distance_m);
        if !(volume.contains(&p, options.sensor_clearance_m) && clear) {
            continue;
        }
        let direction = Vector3::from_fn(|_, _| noise.sample(&mut rng));
        let truth = MagnetPose::new(p, direction);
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

/// A rig's nominal model and the options `magcal locate` uses with it (the rig's volume).
fn setup(rig: &Rig) -> (ArrayModel, LocateOptions) {
    let options = LocateOptions {
        working_volume: Some(rig.working_volume(&[]).0),
        ..LocateOptions::default()
    };
    (ArrayModel::nominal(rig), options)
}

fn patch_rig() -> Rig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/rigs/patch-4x4-ut.toml");
    Rig::load(&path).expect("the patch rig loads")
}

/// Warm, cold and grid-only fixes on one rig, in group `group`.
fn bench_rig(c: &mut Criterion<ThreadCpuTime>, group: &str, rig: &Rig) {
    let (model, options) = setup(rig);
    let locator = Locator::new(&model, &options).expect("rig is valid");
    let volume = locator.working_volume();
    let cases = cases(&model, volume, &options);
    eprintln!("{group}: {} grid nodes", locator.grid_len());
    let mut group = c.benchmark_group(group);
    let mut i = 0;
    group.bench_function("warm_fix", |b| {
        b.iter(|| {
            i = (i + 1) % cases.len();
            let case = &cases[i];
            black_box(locator.locate(black_box(&case.signal), Some(&case.guess)))
        })
    });
    group.bench_function("cold_fix", |b| {
        b.iter(|| {
            i = (i + 1) % cases.len();
            black_box(locator.locate(black_box(&cases[i].signal), None))
        })
    });
    group.bench_function("grid_search", |b| {
        b.iter(|| {
            i = (i + 1) % cases.len();
            black_box(locator.cold_seeds(black_box(&cases[i].signal)))
        })
    });
    group.bench_function("locator_new", |b| {
        b.iter(|| black_box(Locator::new(black_box(&model), &options)))
    });
    group.bench_function("one_shot_cold_fix", |b| {
        b.iter(|| {
            i = (i + 1) % cases.len();
            black_box(locate(&model, black_box(&cases[i].signal), None, &options))
        })
    });
    group.finish();
}

fn bench(c: &mut Criterion<ThreadCpuTime>) {
    bench_rig(c, "localization_default_rig", &Rig::default_rig());
    bench_rig(c, "localization_patch_4x4_ut", &patch_rig());
}

/// A warm fix with the exact cylinder field (the default rig's 6 × 10 mm magnet)
/// against the same fix with the point dipole, each on signals its own model made.
fn bench_cylinder(c: &mut Criterion<ThreadCpuTime>) {
    let (dipole, options) = setup(&Rig::default_rig());
    let cylinder = ArrayModel {
        magnet: MagnetShape::Cylinder {
            diameter_m: 0.006,
            length_m: 0.010,
        },
        ..dipole.clone()
    };
    let mut group = c.benchmark_group("cylinder");
    for (name, model) in [
        ("dipole_warm_fix", &dipole),
        ("cylinder_warm_fix", &cylinder),
    ] {
        let locator = Locator::new(model, &options).expect("default rig is valid");
        let cases = cases(model, locator.working_volume(), &options);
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

criterion_group! {
    name = benches;
    config = cpu_time::criterion();
    targets = bench, bench_cylinder
}
criterion_main!(benches);

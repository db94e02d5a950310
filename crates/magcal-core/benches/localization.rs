//! Localization speed, per fix, on two rigs: the default rig (32 sensors,
//! point dipole) and `assets/rigs/patch-4x4-ut.toml` (16 µT sensors, its 10 × 10 mm cylinder
//! magnet with the exact field). For each: a warm fix (from a guess 1 mm / 1° off, as when
//! tracking), a cold fix (grid search + LM) and the grid search alone (the start grid scored
//! with the linear moment solve, [`Locator::cold_seeds`]), over 32 poses spread through the
//! rig's working volume (the one `magcal locate` uses). Also the grid's construction, a
//! one-shot cold fix (grid included), and a warm fix with the default rig's 6 × 10 mm
//! cylinder against the point dipole (`-- cylinder`). And the whole path of `magcal locate`
//! over many rows (`-- locate_rows`): a captures CSV of 2000 noisy rows through the working
//! volume read from its bytes, and every row located cold from raw counts with the file's
//! baseline as offsets and the readout's rails ([`RawLocator`]), as the command does.
//!
//! Measured in the benchmarking thread's CPU time ([`cpu_time`]), not wall time.

mod cpu_time;

use std::hint::black_box;
use std::path::Path;

use cpu_time::ThreadCpuTime;
use criterion::{Criterion, criterion_group, criterion_main};
use magcal_core::captures::{Capture, CaptureSet};
use magcal_core::localization::{LocateOptions, Locator, RawLocator, WorkingVolume, locate};
use magcal_core::magnet::MagnetShape;
use magcal_core::model::ArrayModel;
use magcal_core::physics::MagnetPose;
use magcal_core::protocol::StepKind;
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
    cases_from(model, volume, options, CASES, 7)
}

/// [`cases`]: `n` of them from `seed`.
fn cases_from(
    model: &ArrayModel,
    volume: &WorkingVolume,
    options: &LocateOptions,
    n: usize,
    seed: u64,
) -> Vec<Case> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, NOISE_COUNTS).expect("valid σ");
    let min_distance_m = 2.0 * options.sensor_clearance_m + model.magnet.circumradius_m();
    let mut out = Vec::new();
    while out.len() < n {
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

/// Rows of the whole-path bench (as the held-out rows `magcal locate` is compared on).
const ROWS: usize = 2000;

/// A captures CSV (SPEC §10) of one baseline and `ROWS` test rows of the default rig, the
/// rows at poses drawn as [`cases`] draws them (raw counts: the model's offsets plus the noisy
/// signal).
fn captures_csv(model: &ArrayModel, volume: &WorkingVolume, options: &LocateOptions) -> Vec<u8> {
    let capture = |kind, counts: Vec<f64>| Capture {
        kind,
        pose: None,
        n_frames: 1,
        mean_counts: counts,
        std_counts: None,
        t_s: None,
    };
    let mut set = CaptureSet {
        sensor_count: model.sensors.len(),
        captures: vec![capture(StepKind::Baseline, model.predict_raw_counts(None))],
    };
    let offsets = model.predict_raw_counts(None);
    for case in cases_from(model, volume, options, ROWS, 11) {
        let raw = offsets
            .iter()
            .zip(&case.signal)
            .map(|(o, s)| o + s)
            .collect();
        set.captures.push(capture(StepKind::Test, raw));
    }
    let mut out = Vec::new();
    set.write_csv(&mut out).expect("writing to memory");
    out
}

/// `magcal locate`'s path over `ROWS` rows, cold: the CSV read from its bytes, each row
/// located from its raw counts less the file's baseline, clipped readings left out.
fn bench_rows(c: &mut Criterion<ThreadCpuTime>) {
    let rig = Rig::default_rig();
    let (model, options) = setup(&rig);
    let mut locator =
        RawLocator::new(&model, &options, Some(rig.readout)).expect("default rig is valid");
    let csv = captures_csv(&model, locator.locator().working_volume(), &options);
    let mut group = c.benchmark_group("locate_rows");
    group.sample_size(10);
    group.bench_function("captures_csv_2000_rows_cold", |b| {
        b.iter(|| {
            let rows = CaptureSet::read_csv_rows(black_box(csv.as_slice()), "bench")
                .expect("the CSV reads");
            let captures: Vec<Capture> = rows
                .rows
                .into_iter()
                .filter_map(|r| r.capture.ok())
                .collect();
            let offsets = &captures[0].mean_counts;
            let mut converged = 0usize;
            for capture in &captures[1..] {
                let fix = locator
                    .locate(&capture.mean_counts, offsets, None)
                    .expect("a row of the array's length");
                converged += usize::from(fix.fix.converged);
            }
            assert_eq!(captures.len(), ROWS + 1);
            black_box(converged)
        })
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = cpu_time::criterion();
    targets = bench, bench_cylinder, bench_rows
}
criterion_main!(benches);

//! The fast solver finds the same fixes as the one it replaced (issue 23, item 2). The fixture
//! `tests/fixtures/locate_fixes_minpack_fe5c309.csv` holds the fixes of commit fe5c309, whose
//! LM was the `levenberg-marquardt` crate's MINPACK port (pivoted QR of the whole Jacobian),
//! on the signals made here: cold and warm, the default rig (dipole, noise weights, an excluded
//! channel, with and without the uniform background) and the µT patch with its cylinder.
//! Every fix must be where the old one was to far below its own uncertainty (σ is tens of µm
//! here), with the same convergence verdict. `cargo test -p magcal-core --test core
//! write_same_fixes_fixture -- --ignored` rewrites the fixture from the code as it is.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use magcal_core::localization::{LocateOptions, Locator};
use magcal_core::model::ArrayModel;
use magcal_core::physics::{MagnetPose, angle_between};
use magcal_core::rig::Rig;
use nalgebra::Vector3;
use rand::Rng;

use super::localization_common::{noisy_signal, random_direction, rng};

/// Position agreement required (m): 0.1 µm, two orders below the fixes' σ.
const POSITION_TOLERANCE_M: f64 = 1e-7;
/// Direction agreement required (rad).
const DIRECTION_TOLERANCE_RAD: f64 = 1e-6;

fn fixture_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/locate_fixes_minpack_fe5c309.csv")
}

/// One located row: case name, row, cold or warm, the pose, the verdict and the residual.
struct Row {
    key: String,
    position_m: Vector3<f64>,
    direction: Vector3<f64>,
    converged: bool,
    residual_rms_counts: f64,
}

/// Poses inside `locator`'s volume at least `min_distance_m` from every sensor.
fn poses(
    model: &ArrayModel,
    locator: &Locator,
    n: usize,
    seed: u64,
    min_distance_m: f64,
) -> Vec<MagnetPose> {
    let mut rng = rng(seed);
    let v = *locator.working_volume();
    let mut out = Vec::new();
    while out.len() < n {
        let unit = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0));
        let p = v.centre_m + v.world_from_volume * unit.component_mul(&v.half_extents_m);
        let clear = model
            .sensors
            .iter()
            .all(|s| (s.position_m - p).norm() >= min_distance_m);
        if v.contains(&p, 0.02) && clear {
            out.push(MagnetPose::new(p, random_direction(&mut rng)));
        }
    }
    out
}

/// Cold and warm fixes of `n` noisy poses, the warm one from a guess `guess_off_m` off in
/// each coordinate with the direction 0.01 off per component, or reversed (`flip`, which
/// sends the warm start to its cold fallback).
struct Case<'a> {
    name: &'a str,
    model: &'a ArrayModel,
    options: &'a LocateOptions,
    noise: Option<&'a [f64]>,
    n: usize,
    seed: u64,
    guess_off_m: f64,
    flip: bool,
}

fn locate_case(case: Case) -> Vec<Row> {
    let Case {
        name,
        model,
        options,
        noise,
        n,
        seed,
        guess_off_m,
        flip,
    } = case;
    let locator = Locator::with_channel_noise(model, options, noise).expect("locator");
    let min_distance_m = 0.04 + model.magnet.circumradius_m();
    let mut noise_rng = rng(seed + 1000);
    let mut rows = Vec::new();
    for (i, truth) in poses(model, &locator, n, seed, min_distance_m)
        .iter()
        .enumerate()
    {
        let signal = noisy_signal(model, truth, 1.5, &mut noise_rng);
        let direction = if flip {
            -truth.direction
        } else {
            truth.direction + Vector3::new(0.01, 0.01, -0.01)
        };
        let guess = MagnetPose::new(
            truth.position_m + Vector3::new(guess_off_m, -guess_off_m, guess_off_m),
            direction,
        );
        for (start, g) in [("cold", None), ("warm", Some(&guess))] {
            let fix = locator.locate(&signal, g).expect("locate");
            rows.push(Row {
                key: format!("{name},{i},{start}"),
                position_m: fix.pose.position_m,
                direction: fix.pose.direction,
                converged: fix.converged,
                residual_rms_counts: fix.residual_rms_counts,
            });
        }
    }
    rows
}

fn all_rows() -> Vec<Row> {
    let default_rig = Rig::default_rig();
    let volume = |rig: &Rig| LocateOptions {
        working_volume: Some(rig.working_volume(&[]).0),
        ..LocateOptions::default()
    };
    let model = ArrayModel::nominal(&default_rig);
    let options = volume(&default_rig);
    // Noise per channel from 1 to 3 counts, as a bundle's baselines give it.
    let noise: Vec<f64> = (0..model.channel_count())
        .map(|c| 1.0 + (c % 5) as f64 * 0.5)
        .collect();
    let mut excluded = model.clone();
    excluded.excluded_channels = vec![4, 17, 50];
    let background = LocateOptions {
        estimate_background: true,
        ..options
    };
    let patch = Rig::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/rigs/patch-4x4-ut.toml"),
    )
    .expect("patch rig");
    let patch_model = ArrayModel::nominal(&patch);
    let patch_options = volume(&patch);
    let case = |name, model, options, n, seed| Case {
        name,
        model,
        options,
        noise: None,
        n,
        seed,
        guess_off_m: 0.0006,
        flip: false,
    };
    [
        case("default", &model, &options, 60, 1),
        Case {
            noise: Some(&noise),
            ..case("default_weighted", &model, &options, 30, 2)
        },
        case("default_excluded", &excluded, &options, 20, 3),
        case("default_background", &model, &background, 20, 4),
        Case {
            guess_off_m: 0.02,
            flip: true,
            ..case("default_bad_guess", &model, &options, 20, 6)
        },
        case("patch_cylinder", &patch_model, &patch_options, 30, 5),
        Case {
            guess_off_m: 0.01,
            flip: true,
            ..case("patch_bad_guess", &patch_model, &patch_options, 10, 7)
        },
    ]
    .into_iter()
    .flat_map(locate_case)
    .collect()
}

fn write_rows(rows: &[Row]) -> String {
    let mut out = String::from(
        "# magcal_core::localization fixes at commit fe5c309 (LM: levenberg-marquardt 0.15, \
         MINPACK port); tests/core/localization_same_fixes.rs\n\
         case,row,start,x_m,y_m,z_m,hx,hy,hz,converged,residual_rms_counts\n",
    );
    for r in rows {
        let p = r.position_m;
        let h = r.direction;
        writeln!(
            out,
            "{},{:?},{:?},{:?},{:?},{:?},{:?},{},{:?}",
            r.key, p.x, p.y, p.z, h.x, h.y, h.z, r.converged, r.residual_rms_counts
        )
        .unwrap();
    }
    out
}

fn read_rows(text: &str) -> Vec<Row> {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .skip(1)
        .map(|line| {
            let cells: Vec<&str> = line.split(',').collect();
            let v = |i: usize| -> f64 { cells[i].parse().expect("number") };
            Row {
                key: cells[..3].join(","),
                position_m: Vector3::new(v(3), v(4), v(5)),
                direction: Vector3::new(v(6), v(7), v(8)),
                converged: cells[9] == "true",
                residual_rms_counts: v(10),
            }
        })
        .collect()
}

#[test]
#[ignore = "rewrites the fixture from the code as it is"]
fn write_same_fixes_fixture() {
    std::fs::write(fixture_path(), write_rows(&all_rows())).expect("write the fixture");
}

#[test]
fn fixes_are_those_of_the_minpack_solver() {
    let text = std::fs::read_to_string(fixture_path()).expect("the fixture");
    let expected = read_rows(&text);
    let got = all_rows();
    assert_eq!(got.len(), expected.len());
    let (mut worst_position_m, mut worst_direction_rad) = (0.0f64, 0.0f64);
    let mut compared = 0;
    for (g, e) in got.iter().zip(&expected) {
        assert_eq!(g.key, e.key);
        assert_eq!(g.converged, e.converged, "{}: convergence differs", g.key);
        if !e.converged {
            continue;
        }
        let dp = (g.position_m - e.position_m).norm();
        let dh = angle_between(&g.direction, &e.direction);
        let dr = (g.residual_rms_counts - e.residual_rms_counts).abs();
        assert!(
            dp <= POSITION_TOLERANCE_M && dh <= DIRECTION_TOLERANCE_RAD,
            "{}: moved {dp:e} m, {dh:e} rad (residual {} → {})",
            g.key,
            e.residual_rms_counts,
            g.residual_rms_counts
        );
        assert!(dr <= 1e-6 * e.residual_rms_counts, "{}: residual", g.key);
        worst_position_m = worst_position_m.max(dp);
        worst_direction_rad = worst_direction_rad.max(dh);
        compared += 1;
    }
    assert!(compared > got.len() / 2, "{compared} converged fixes");
    eprintln!(
        "{compared} fixes compared: worst position difference {worst_position_m:e} m, \
         direction {worst_direction_rad:e} rad"
    );
}

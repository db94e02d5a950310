//! Finite magnets end to end (SPEC §3.1): a flat 4 × 4 patch of µT sensors (6 × 12 mm pitch) with a
//! 10 × 10 mm cylinder magnet 20–50 mm above it, simulated with the exact cylinder field.
//! Fitted as a point dipole the session keeps a clear misfit and biased sensor positions;
//! fitted as the cylinder the rig names, it recovers the truth and the held-out poses locate
//! to ≤ 0.10 mm / 0.3°.
//!
//! The rig and protocol are built here (the example patch rig of `assets/rigs/` and the
//! working volume for planes are covered elsewhere, SPEC §7.1): the locator's derived volume around
//! a plane is used with a grid fine enough for a patch.

use std::ops::ControlFlow;

use magcal_core::bundle::CalibrationBundle;

use crate::held_out::FixtureFrame;
use magcal_core::calibration::{CalibrationInput, CalibrationResult, FitOptions, calibrate};
use magcal_core::evaluation::{self, EvaluateOptions, EvaluationSet};
use magcal_core::localization::LocateOptions;
use magcal_core::magnet::MagnetShape;
use magcal_core::model::ArrayModel;
use magcal_core::physics;
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, SimulatedSession, simulate_session};
use nalgebra::Vector3;

/// The default rig's 6 × 10 mm N45 magnet: long enough (length / diameter 1.67) for a strong
/// octupole.
const CYLINDER_6X10: &str =
    "shape = \"cylinder\"\ndiameter_m = 0.006\nlength_m = 0.010\nremanence_t = 1.3";
/// A 10 × 10 mm magnet: length / diameter 1 is near the 0.866 where a cylinder's
/// octupole vanishes, so the dipole is closer for it.
const CYLINDER_10X10: &str =
    "shape = \"cylinder\"\ndiameter_m = 0.010\nlength_m = 0.010\nremanence_t = 1.3";

/// The patch in the x–z plane at y = 0, every sensor's axes the world's; µT sensors with a
/// range of ±16 mT (0.5 µT per count), as a magnet 20 mm away needs.
fn patch_rig(magnet: &str) -> Rig {
    let mut text = format!(
        "name = \"patch-test\"\n\n[magnet]\n{magnet}\n\n[link]\nformat = \"text\"\nunit = \"uT\"\nut_per_count = 0.5\n"
    );
    let mut id = 1;
    for iz in 0..4 {
        for ix in 0..4 {
            let x = (ix as f64 - 1.5) * 0.006;
            let z = (iz as f64 - 1.5) * 0.012;
            text.push_str(&format!(
                "\n[[sensors]]\nid = {id}\nposition_m = [{x}, 0.0, {z}]\naxes = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n"
            ));
            id += 1;
        }
    }
    Rig::from_toml_str(&text, "patch-test").expect("the test patch rig is valid")
}

/// 3 heights × 3 × 3 points × 3 directions above the patch, then 16 held-out poses between
/// them with tilted directions.
fn patch_protocol() -> Protocol {
    let mut text = String::from(
        "name = \"patch-test\"\nframes_per_pose = 20\nbaseline_frames = 40\nfinal_baseline = true\n\
         heights_m = [0.025, 0.035, 0.05]\n\
         directions = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n\
         points_xz_m = [[-0.012, -0.024], [0.0, -0.024], [0.012, -0.024], [-0.012, 0.0], [0.0, 0.0], \
         [0.012, 0.0], [-0.012, 0.024], [0.0, 0.024], [0.012, 0.024]]\n",
    );
    let tilted = [
        [0.6, 0.8, 0.0],
        [0.0, 0.6, -0.8],
        [-0.48, 0.6, 0.64],
        [0.8, 0.0, 0.6],
    ];
    for (k, (x, z)) in [
        (-0.006, -0.012),
        (0.006, -0.012),
        (-0.006, 0.012),
        (0.006, 0.012),
    ]
    .into_iter()
    .enumerate()
    {
        for (j, y) in [0.03, 0.04].into_iter().enumerate() {
            for d in [tilted[(k + j) % 4], tilted[(k + j + 2) % 4]] {
                text.push_str(&format!(
                    "\n[[poses]]\nkind = \"test\"\nposition_m = [{x}, {y}, {z}]\ndirection = [{}, {}, {}]\n",
                    d[0], d[1], d[2]
                ));
            }
        }
    }
    Protocol::from_toml_str(&text, "patch-test").expect("the test protocol is valid")
}

fn session(magnet: &str) -> (Rig, SimulatedSession) {
    let rig = patch_rig(magnet);
    let config = SimConfig {
        seed: 5,
        position_sigma_m: 0.0015,
        noise_counts: 1.0,
        ..SimConfig::default()
    };
    let s = simulate_session(&rig, &patch_protocol(), &config);
    assert_eq!(
        s.truth.magnet, rig.magnet.shape,
        "the truth is the cylinder's field"
    );
    (rig, s)
}

struct Outcome {
    misfit_rms_ut: f64,
    sensor_position_error_mm: f64,
    held_out_position_mm: f64,
    held_out_direction_deg: f64,
    /// The same against the truth in the ideal frame (equal to the above without a frame).
    held_out_ideal_position_mm: f64,
    held_out_ideal_direction_deg: f64,
    model: ArrayModel,
}

/// Fits the session with `rig` (the same array; its magnet is the model) and locates the
/// held-out poses against where the magnet truly was, on a grid for the test patch.
fn fit_and_hold_out(rig: &Rig, s: &SimulatedSession) -> Outcome {
    fit_and_hold_out_in(rig, s, None, |_| EvaluateOptions {
        locate: LocateOptions {
            grid_spacing_m: 0.005,
            sensor_clearance_m: 0.005,
            ..LocateOptions::default()
        },
        ..EvaluateOptions::for_rig(rig)
    })
}

/// [`fit_and_hold_out`] evaluating with the options `options` makes of the fitted bundle, and
/// comparing with the truth carried into `frame` (when given) as well as in the ideal frame.
fn fit_and_hold_out_in(
    rig: &Rig,
    s: &SimulatedSession,
    frame: Option<&FixtureFrame>,
    options: impl Fn(&CalibrationBundle) -> EvaluateOptions,
) -> Outcome {
    let input = CalibrationInput::from_captures(rig, &s.captures).expect("fit input");
    let result: CalibrationResult = calibrate(&input, &FitOptions::default(), &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("the fit");
    assert_eq!(result.magnet, rig.magnet.shape);
    let bundle = CalibrationBundle::from_result(&result, &input).expect("a valid bundle");
    let back = CalibrationBundle::from_toml_str(&bundle.to_toml_string(), "bundle").unwrap();
    assert_eq!(
        back.magnet, rig.magnet.shape,
        "the bundle says which model it was fitted with"
    );
    let model = back.to_array_model();
    let counts_per_ut = rig.readout.counts_per_tesla() * 1e-6;
    let misfit_rms_ut = (result.total_cost / result.residual_count as f64).sqrt() / counts_per_ut;
    let sensor_position_error_mm = model
        .sensors
        .iter()
        .zip(&s.truth.sensors)
        .map(|(m, t)| (m.position_m - Vector3::from(t.position_m)).norm() * 1e3)
        .sum::<f64>()
        / model.sensors.len() as f64;

    let (set, indices) = evaluation::select_captures(&s.captures);
    assert_eq!(set, EvaluationSet::HeldOut);
    let e = evaluation::evaluate_model("after", &model, &s.captures, &indices, &options(&back))
        .expect("the held-out poses locate");
    assert!(e.failures.is_empty(), "{:?}", e.failures);
    assert_eq!(e.points.len(), indices.len());
    let (mut position_mm, mut direction_deg) = (0.0, 0.0);
    let (mut ideal_position_mm, mut ideal_direction_deg) = (0.0, 0.0);
    for p in &e.points {
        let ideal = s.true_poses[p.capture_index].expect("a placed magnet");
        let truth = frame.map_or(ideal, |f| f.apply(&ideal));
        position_mm += (p.fix.pose.position_m - truth.position_m).norm() * 1e3;
        direction_deg +=
            physics::angle_between(&p.fix.pose.direction, &truth.direction).to_degrees();
        ideal_position_mm += (p.fix.pose.position_m - ideal.position_m).norm() * 1e3;
        ideal_direction_deg +=
            physics::angle_between(&p.fix.pose.direction, &ideal.direction).to_degrees();
    }
    let n = e.points.len() as f64;
    Outcome {
        misfit_rms_ut,
        sensor_position_error_mm,
        held_out_position_mm: position_mm / n,
        held_out_direction_deg: direction_deg / n,
        held_out_ideal_position_mm: ideal_position_mm / n,
        held_out_ideal_direction_deg: ideal_direction_deg / n,
        model,
    }
}

/// Both fits of the session made with `magnet`, printed.
fn both_models(magnet: &str) -> (Rig, Outcome, Outcome) {
    let (rig, s) = session(magnet);
    let dipole_rig = patch_rig(&format!("moment_am2 = {}", rig.magnet.moment_am2));
    assert_eq!(dipole_rig.magnet.shape, MagnetShape::Dipole);
    let as_dipole = fit_and_hold_out(&dipole_rig, &s);
    let as_cylinder = fit_and_hold_out(&rig, &s);
    for (name, o) in [("dipole", &as_dipole), ("cylinder", &as_cylinder)] {
        println!(
            "{}, {name} model: misfit {:.2} µT rms, sensor positions off by {:.3} mm (mean), held out {:.3} mm / {:.3}° (mean)",
            rig.magnet.shape.describe(),
            o.misfit_rms_ut,
            o.sensor_position_error_mm,
            o.held_out_position_mm,
            o.held_out_direction_deg
        );
    }
    assert_eq!(as_cylinder.model.magnet, rig.magnet.shape);
    (rig, as_dipole, as_cylinder)
}

#[test]
fn a_patch_with_a_long_cylinder_is_biased_as_a_dipole_and_exact_as_the_cylinder() {
    let (_, as_dipole, as_cylinder) = both_models(CYLINDER_6X10);
    // The simulated noise is 0.5 µT a frame (20 frames a pose, so 0.11 µT a pose): the
    // cylinder model fits down to it, the dipole leaves the octupole it cannot express.
    assert!(
        as_cylinder.misfit_rms_ut < 0.2,
        "{}",
        as_cylinder.misfit_rms_ut
    );
    assert!(as_dipole.misfit_rms_ut > 10.0 * as_cylinder.misfit_rms_ut);
    assert!(as_dipole.sensor_position_error_mm > 4.0 * as_cylinder.sensor_position_error_mm);
    assert!(as_dipole.held_out_position_mm > 4.0 * as_cylinder.held_out_position_mm);
    assert!(as_dipole.held_out_direction_deg > 4.0 * as_cylinder.held_out_direction_deg);
    // The figure SPEC §3.1's exact model is held to: ≤ 0.10 mm / 0.3° held out with the exact model.
    assert!(as_cylinder.held_out_position_mm <= 0.10);
    assert!(as_cylinder.held_out_direction_deg <= 0.3);
}

#[test]
fn a_patch_with_the_issues_10_by_10_mm_cylinder_calibrates_to_the_issues_figures() {
    let (_, as_dipole, as_cylinder) = both_models(CYLINDER_10X10);
    assert!(
        as_cylinder.misfit_rms_ut < 0.2,
        "{}",
        as_cylinder.misfit_rms_ut
    );
    assert!(as_dipole.misfit_rms_ut > 10.0 * as_cylinder.misfit_rms_ut);
    assert!(as_cylinder.held_out_position_mm <= 0.10);
    assert!(as_cylinder.held_out_direction_deg <= 0.3);
    assert!(as_dipole.held_out_position_mm > 2.0 * as_cylinder.held_out_position_mm);
}

/// The "done means" on the example rig itself: `assets/rigs/patch-4x4-ut.toml` (its 10 × 10 mm
/// cylinder, 1 µT per count) with `assets/protocols/patch-20-60mm.toml`, the simulator's
/// default errors (sensors 6 mm and 4° off, 1.5 counts of noise, the magnet placed within
/// 0.5 mm), and the volume the fit records, as `magcal evaluate` locates. The held-out fixes
/// are compared with where the magnet truly was, carried into the frame the fixture realised
/// (SPEC §6.1 "What the fixture leaves unknown": with 0.5 mm placement and 108 poses no fit
/// can place its frame better than about 0.05 mm per axis, which is not the calibration's
/// error): ≤ 0.10 mm / 0.3° on every seed tried.
#[test]
fn the_example_patch_rig_with_its_cylinder_calibrates_to_the_issues_figures() {
    let assets = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets");
    let rig = Rig::load(&assets.join("rigs/patch-4x4-ut.toml")).expect("the example rig");
    assert!(
        matches!(rig.magnet.shape, MagnetShape::Cylinder { .. }),
        "the example patch names its cylinder: {:?}",
        rig.magnet.shape
    );
    let protocol =
        Protocol::load(&assets.join("protocols/patch-20-60mm.toml")).expect("its protocol");
    for seed in [1, 2, 3, 20] {
        let config = SimConfig {
            seed,
            ..SimConfig::default()
        };
        let s = simulate_session(&rig, &protocol, &config);
        let frame = FixtureFrame::of(&s, &config);
        let o = fit_and_hold_out_in(&rig, &s, Some(&frame), |bundle| {
            EvaluateOptions::for_bundle(&rig, bundle)
        });
        println!(
            "example patch, seed {seed}, cylinder model: misfit {:.2} µT rms, sensor positions off by {:.3} mm (mean), held out {:.3} mm / {:.3}° (mean) in the fixture's frame, {:.3} mm / {:.3}° against the ideal frame",
            o.misfit_rms_ut,
            o.sensor_position_error_mm,
            o.held_out_position_mm,
            o.held_out_direction_deg,
            o.held_out_ideal_position_mm,
            o.held_out_ideal_direction_deg
        );
        assert!(
            o.held_out_position_mm <= 0.10,
            "seed {seed}: {}",
            o.held_out_position_mm
        );
        assert!(
            o.held_out_direction_deg <= 0.3,
            "seed {seed}: {}",
            o.held_out_direction_deg
        );
    }
}

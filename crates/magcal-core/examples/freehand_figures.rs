//! The freehand figures (SPEC §6.2, §6.3, §5.3), measured on the simulator with the exact
//! cylinder field as truth and the textbook noise:
//!
//! - calibration: a 2-minute freehand recording against the platform protocol on the same
//!   array, every model located on the platform run's held-out poses; each figure twice: in
//!   its own frame (mean 3-D error against the placed poses) and aligned (after the one rigid
//!   motion that best puts its fixes on the poses, `ModelEvaluation::aligned`: what is left
//!   apart from where the frame sits). Beside the fits, the floors of each frame: the true
//!   array itself put in that frame (by the similarity that frame's references imply), what
//!   no fit can beat;
//! - the change check: a sensor moved 3 mm, a gain changed 5 %, and nothing changed, on many
//!   simulated arrays.
//!
//! `cargo run --release -p magcal-core --example freehand_figures -- [ARRAYS_CALIB]
//! [ARRAYS_CHECK] [ITERATIONS] [ANCHOR_COUNTS]` (defaults 5, 100, the fit's own, `3,6,10,20,99`:
//! three anchors at fixed poses, more taken evenly from the platform protocol's poses).

use std::ops::ControlFlow;

use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::freehand::{
    FrameChoice, FrameFix, FrameTransform, FreehandOptions, calibrate_freehand, rigid, similarity,
};
use magcal_core::calibration::{CalibrationInput, FitOptions, PoseTolerance, calibrate};
use magcal_core::captures::CaptureSet;
use magcal_core::change_check::{ArrayVerdict, CheckOptions, check_against_bundle};
use magcal_core::evaluation::{EvaluateOptions, EvaluationSet, evaluate_model, set_captures};
use magcal_core::freehand_path::{FreehandPath, HAND_FREQUENCY_HZ, simulate_freehand};
use magcal_core::model::ArrayModel;
use magcal_core::physics::MagnetPose;
use magcal_core::protocol::{FreehandSettings, Protocol, StepKind};
use magcal_core::rig::{DEFAULT_RIG_TOML, Rig};
use magcal_core::simulator::{SimConfig, Truth, VirtualRig, simulate_session};
use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};

fn cylinder_rig() -> Rig {
    let text = DEFAULT_RIG_TOML.replacen(
        "moment_am2 = 0.297",
        "shape = \"cylinder\"\ndiameter_m = 0.006\nlength_m = 0.010\nmoment_am2 = 0.297",
        1,
    );
    Rig::from_toml_str(&text, "cylinder ring").expect("the cylinder rig loads")
}

fn config(seed: u64, tests: usize) -> SimConfig {
    SimConfig {
        seed,
        test_poses: tests,
        ..SimConfig::default()
    }
}

fn freehand(
    rig: &Rig,
    seed: u64,
    seconds: f64,
    tests: usize,
    change: Option<&dyn Fn(&mut Truth)>,
) -> (CaptureSet, usize) {
    let settings = FreehandSettings {
        duration_s: seconds,
        ..FreehandSettings::default()
    };
    let path = FreehandPath::random(
        &rig.working_volume(&[]).0,
        seed * 7919 + seconds as u64,
        HAND_FREQUENCY_HZ,
    );
    let sim = simulate_freehand(rig, &config(seed, tests), &settings, 100, &path, change)
        .expect("the simulated recording");
    (sim.captures, sim.stats.kept)
}

fn platform(rig: &Rig, seed: u64, tests: usize) -> (CalibrationBundle, ArrayModel, CaptureSet) {
    let sim = simulate_session(rig, &Protocol::default_protocol(), &config(seed, tests));
    let input = CalibrationInput::from_captures(rig, &sim.captures).expect("platform input");
    let result = calibrate(&input, &FitOptions::default(), &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("platform fit");
    let bundle = CalibrationBundle::from_result(&result, &input).expect("bundle");
    (bundle, result.array_model(), sim.captures)
}

/// One model's figure on a set's held-out poses: in its own frame and aligned (mm).
#[derive(Debug, Clone, Copy)]
struct Figure {
    in_frame_mm: f64,
    aligned_mm: f64,
    /// Aligned by a similarity (the scale free too).
    aligned_scaled_mm: f64,
}

fn figure(rig: &Rig, model: &ArrayModel, captures: &CaptureSet) -> Figure {
    let tests = set_captures(captures, EvaluationSet::HeldOut);
    let e = evaluate_model(
        "model",
        model,
        captures,
        &tests,
        &EvaluateOptions::for_rig(rig),
    )
    .expect("evaluation");
    Figure {
        in_frame_mm: e.summary.mean_position_3d_mm,
        aligned_mm: e.aligned().expect("aligned").summary.mean_position_3d_mm,
        aligned_scaled_mm: e
            .aligned_with_scale()
            .expect("aligned")
            .summary
            .mean_position_3d_mm,
    }
}

/// `model` moved by the similarity `t`: positions mapped, gains G ↦ s³ G Rᵀ (the readings of
/// the moved magnet at the moved sensors are those of the unmoved pair).
fn moved(model: &ArrayModel, t: &FrameTransform) -> ArrayModel {
    let mut m = model.clone();
    for s in &mut m.sensors {
        s.position_m = t.apply(&s.position_m);
        s.gain_counts_per_tesla =
            t.scale.powi(3) * s.gain_counts_per_tesla * t.rotation.transpose();
    }
    m
}

fn inverse(t: &FrameTransform) -> FrameTransform {
    let rotation = t.rotation.transpose();
    FrameTransform {
        rotation,
        translation_m: -(rotation * t.translation_m) / t.scale,
        scale: 1.0 / t.scale,
        residual_rms_m: 0.0,
        points: t.points,
    }
}

fn positions(model: &ArrayModel) -> Vec<Vector3<f64>> {
    model.sensors.iter().map(|s| s.position_m).collect()
}

/// How far `model`'s scale is from the true array's (%): the similarity onto it.
fn scale_error_percent(model: &ArrayModel, truth: &ArrayModel) -> f64 {
    (similarity(&positions(model), &positions(truth)).scale - 1.0) * 100.0
}

/// The anchors' poses: three fixed ones spread over the volume, or `n` taken evenly from the
/// platform protocol's poses.
fn anchor_poses(n: usize) -> Vec<MagnetPose> {
    if n == 3 {
        return vec![
            MagnetPose::new(Vector3::new(-0.06, 0.10, 0.0), Vector3::x()),
            MagnetPose::new(Vector3::new(0.06, 0.18, 0.06), Vector3::y()),
            MagnetPose::new(Vector3::new(0.0, 0.25, -0.06), Vector3::z()),
        ];
    }
    let poses: Vec<MagnetPose> = Protocol::default_protocol()
        .steps
        .iter()
        .filter_map(|s| s.pose)
        .collect();
    (0..n.min(poses.len()))
        .map(|i| poses[i * poses.len() / n.min(poses.len()).max(1)])
        .collect()
}

/// The recording with anchors placed on the platform (with its placement error), logged at
/// their placed poses, and the same anchors logged where they really were; and where they
/// really were.
fn with_anchors(
    rig: &Rig,
    seed: u64,
    captures: &CaptureSet,
    poses: &[MagnetPose],
) -> (CaptureSet, CaptureSet, Vec<MagnetPose>) {
    let mut placed = captures.clone();
    let mut exact = captures.clone();
    let mut actual_poses = Vec::new();
    let mut vr = VirtualRig::new(rig.clone(), config(seed, 0));
    for (i, &pose) in poses.iter().enumerate() {
        let actual = vr.place_magnet(Some(pose)).unwrap_or(pose);
        let capture = vr.capture(StepKind::Pose, Some(pose), 100);
        exact.captures.insert(
            1 + i,
            magcal_core::freehand_path::with_true_pose(&capture, actual),
        );
        placed.captures.insert(1 + i, capture);
        actual_poses.push(actual);
    }
    (placed, exact, actual_poses)
}

/// The frame fixed after the fit instead of inside it: the anchors of `anchored` located with
/// `model` (the fit in its own frame), then the similarity that puts them where they were
/// logged applied to the model.
fn anchors_after(rig: &Rig, model: &ArrayModel, anchored: &CaptureSet) -> ArrayModel {
    let rows = set_captures(anchored, EvaluationSet::CalibrationPoses);
    let e = evaluate_model(
        "fit",
        model,
        anchored,
        &rows,
        &EvaluateOptions::for_rig(rig),
    )
    .expect("anchors located");
    let from: Vec<Vector3<f64>> = e.points.iter().map(|p| p.fix.pose.position_m).collect();
    let to: Vec<Vector3<f64>> = e.points.iter().map(|p| p.nominal.position_m).collect();
    moved(model, &similarity(&from, &to))
}

fn anchored(rig: &Rig, captures: &CaptureSet, options: FreehandOptions) -> ArrayModel {
    calibrate_freehand(
        rig,
        captures,
        &FreehandOptions {
            frame: FrameChoice::Anchors,
            ..options
        },
    )
    .expect("anchored fit")
    .result
    .array_model()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let number = |i: usize| args.get(i).and_then(|a| a.parse::<usize>().ok());
    let calib_arrays = number(0).unwrap_or(5);
    let check_arrays = number(1).unwrap_or(100);
    // The bundle stage's LM iterations for the freehand fits (default: the fit's).
    let iterations = number(2).unwrap_or(FreehandOptions::default().max_iterations);
    let anchor_counts: Vec<usize> = args
        .get(3)
        .map(|a| a.split(',').filter_map(|n| n.parse().ok()).collect())
        .unwrap_or_else(|| vec![3, 6, 10, 20, 99]);
    let rig = cylinder_rig();
    let options = FreehandOptions {
        max_iterations: iterations,
        ..FreehandOptions::default()
    };
    let cpt = rig.readout.counts_per_tesla();

    println!(
        "# calibration: 2-minute freehand vs the platform protocol (paper, 99 poses, bundle), \
         mean 3-D error on the platform run's 60 held-out poses, mm: in the model's own frame / \
         aligned by one rigid motion / aligned by a similarity; ratio to the platform's same \
         figure (target ≤ 2)"
    );
    // Per row name: its ratios over the arrays (in its frame, aligned, aligned with scale).
    let mut ratios: Vec<(String, [Vec<f64>; 3])> = Vec::new();
    for seed in 1..=calib_arrays as u64 {
        let (_, platform_model, platform_captures) = platform(&rig, seed, 60);
        let (captures, kept) = freehand(&rig, seed, 120.0, 60, None);
        let truth = VirtualRig::new(rig.clone(), config(seed, 0))
            .truth()
            .array_model();
        let nominal_model = ArrayModel::nominal(&rig);
        let fit = calibrate_freehand(&rig, &captures, &options).expect("freehand fit");
        let fit_model = fit.result.array_model();
        let mut rows: Vec<(String, ArrayModel, String)> = vec![
            ("platform".into(), platform_model, String::new()),
            (
                "true array (noise floor)".into(),
                truth.clone(),
                String::new(),
            ),
        ];
        // The nominal frame: its floor, the fit as made (a similarity onto the drawing), the
        // fit as it came out of the bundle adjustment, a rigid motion onto the drawing, and
        // the scale taken from the gains (the chain's nominal sensitivity on average, with
        // the moment: G ↦ s³ G) then a rigid motion.
        let to_nominal = similarity(&positions(&truth), &positions(&nominal_model));
        rows.push((
            "nominal layout: floor (true array, similarity onto the drawing)".into(),
            moved(&truth, &to_nominal),
            format!("scale {:+.3} %", (to_nominal.scale - 1.0) * 100.0),
        ));
        let FrameFix::Transform(applied) = fit.fix else {
            panic!("the nominal frame is a transform after the fit");
        };
        let raw = moved(&fit_model, &inverse(&applied));
        let rigid_nominal = moved(&raw, &rigid(&positions(&raw), &positions(&nominal_model)));
        let log_gain: Vec<f64> = raw
            .sensors
            .iter()
            .flat_map(|s| (0..3).map(move |a| s.gain_counts_per_tesla.row(a).norm()))
            .filter(|v| *v > 0.0)
            .map(|v| (v / cpt).ln())
            .collect();
        let gain_scale = (log_gain.iter().sum::<f64>() / log_gain.len() as f64 / 3.0).exp();
        let by_gains = moved(
            &raw,
            &FrameTransform {
                rotation: Matrix3::identity(),
                translation_m: Vector3::zeros(),
                scale: 1.0 / gain_scale,
                residual_rms_m: 0.0,
                points: 0,
            },
        );
        let gains_rigid = moved(
            &by_gains,
            &rigid(&positions(&by_gains), &positions(&nominal_model)),
        );
        for (name, model) in [
            (
                "nominal layout: fit, similarity (the default)",
                fit_model.clone(),
            ),
            (
                "nominal layout: fit, rigid (the fit's own scale)",
                rigid_nominal,
            ),
            (
                "nominal layout: fit, scale from the gains, rigid",
                gains_rigid,
            ),
        ] {
            let scale = scale_error_percent(&model, &truth);
            rows.push((name.into(), model, format!("scale {scale:+.3} %")));
        }
        // The fit in the true frame: what it resolves apart from where its frame sits.
        for (name, t) in [
            (
                "true frame: fit, rigid onto the true sensors",
                rigid(&positions(&fit_model), &positions(&truth)),
            ),
            (
                "true frame: fit, similarity onto the true sensors",
                similarity(&positions(&fit_model), &positions(&truth)),
            ),
        ] {
            rows.push((name.into(), moved(&fit_model, &t), String::new()));
        }
        for &n in &anchor_counts {
            let poses = anchor_poses(n);
            let (placed, exact, actual) = with_anchors(&rig, seed, &captures, &poses);
            let placed_at: Vec<Vector3<f64>> = poses.iter().map(|p| p.position_m).collect();
            let actual_at: Vec<Vector3<f64>> = actual.iter().map(|p| p.position_m).collect();
            let to_anchors = similarity(&actual_at, &placed_at);
            let n = poses.len();
            rows.push((
                format!("{n} anchors: floor (true array, similarity actual → placed)"),
                moved(&truth, &to_anchors),
                format!(
                    "{:.2} mrad, {:.3} mm, scale {:+.3} %",
                    to_anchors.angle_rad() * 1e3,
                    to_anchors.translation_m.norm() * 1e3,
                    (to_anchors.scale - 1.0) * 100.0
                ),
            ));
            rows.push((
                format!("{n} anchors: fit, placed"),
                anchored(&rig, &placed, options.clone()),
                String::new(),
            ));
            rows.push((
                format!("{n} anchors: fit, logged where they really were"),
                anchored(&rig, &exact, options.clone()),
                String::new(),
            ));
            rows.push((
                format!("{n} anchors: frame after the fit, placed"),
                anchors_after(&rig, &raw, &placed),
                String::new(),
            ));
            rows.push((
                format!("{n} anchors: frame after the fit, logged exactly"),
                anchors_after(&rig, &raw, &exact),
                String::new(),
            ));
            if n == 3 {
                // Is the exact anchors' figure the fit's convergence or the anchors'
                // tolerance? The same with 4× the iterations, and with a tolerance of 10 µm.
                rows.push((
                    format!("{n} anchors: logged exactly, 4x iterations"),
                    anchored(
                        &rig,
                        &exact,
                        FreehandOptions {
                            max_iterations: 4 * iterations,
                            ..options.clone()
                        },
                    ),
                    String::new(),
                ));
                for (what, position_m, angle_rad) in [
                    ("0.01 mm, 0.5°", 1e-5, 0.5f64.to_radians()),
                    ("0.5 mm, 0.01°", 0.5e-3, 0.01f64.to_radians()),
                ] {
                    rows.push((
                        format!("{n} anchors: logged exactly, tolerance {what}"),
                        anchored(
                            &rig,
                            &exact,
                            FreehandOptions {
                                anchor_tolerance: PoseTolerance {
                                    position_m,
                                    angle_rad,
                                },
                                ..options.clone()
                            },
                        ),
                        String::new(),
                    ));
                }
                rows.push((
                    format!("{n} anchors: logged exactly, tolerance 0.01 mm, 0.01°"),
                    anchored(
                        &rig,
                        &exact,
                        FreehandOptions {
                            anchor_tolerance: PoseTolerance {
                                position_m: 1e-5,
                                angle_rad: 0.01f64.to_radians(),
                            },
                            ..options.clone()
                        },
                    ),
                    String::new(),
                ));
            }
        }
        println!(
            "\nseed {seed}: {kept} kept frames; {}; {}",
            fit.frame_description(),
            fit.summary_lines()
                .iter()
                .find(|l| l.starts_with("uncertainty"))
                .map_or("", String::as_str)
        );
        // Are the σ honest? The fit put on the true sensors by the similarity (the frame fixed
        // from the same sensors with the same weights as the nominal layout's, so the same
        // projection): each position error over its σ, rms over the sensors and axes.
        let onto_truth = similarity(&positions(&fit_model), &positions(&truth));
        let z: Vec<f64> = fit
            .result
            .sensors
            .iter()
            .zip(&truth.sensors)
            .filter_map(|(s, t)| {
                let std = s.std?;
                let e = onto_truth.apply(&s.position_m) - t.position_m;
                Some((0..3).map(move |a| e[a] / std.position_m[a]))
            })
            .flatten()
            .collect();
        let z_rms = (z.iter().map(|v| v * v).sum::<f64>() / z.len().max(1) as f64).sqrt();
        println!(
            "  sensor positions against the true ones (similarity onto them) over their σ: rms {z_rms:.2} ({} values; 1: σ honest)",
            z.len()
        );
        let mut base: Option<Figure> = None;
        for (i, (name, model, note)) in rows.iter().enumerate() {
            let f = figure(&rig, model, &platform_captures);
            let b = *base.get_or_insert(f);
            let r = [
                f.in_frame_mm / b.in_frame_mm,
                f.aligned_mm / b.aligned_mm,
                f.aligned_scaled_mm / b.aligned_scaled_mm,
            ];
            println!(
                "  {name:<66} {:6.3} / {:6.3} / {:6.3} mm   ratio {:6.2} / {:6.2} / {:5.2}   {note}",
                f.in_frame_mm, f.aligned_mm, f.aligned_scaled_mm, r[0], r[1], r[2]
            );
            if ratios.len() <= i {
                ratios.push((name.clone(), Default::default()));
            }
            for (all, r) in ratios[i].1.iter_mut().zip(r) {
                all.push(r);
            }
        }
    }
    println!(
        "\n# over {calib_arrays} arrays: ratio to the platform's same figure, range: in its own \
         frame / aligned rigidly / aligned with scale (target ≤ 2)"
    );
    let range = |v: &[f64]| {
        (
            v.iter().copied().fold(f64::INFINITY, f64::min),
            v.iter().copied().fold(0.0, f64::max),
        )
    };
    for (name, r) in &ratios[1..] {
        let [(a, b), (c, d), (e, f)] = [range(&r[0]), range(&r[1]), range(&r[2])];
        let met: Vec<&str> = [
            (b, "in its frame"),
            (d, "aligned"),
            (f, "aligned with scale"),
        ]
        .iter()
        .filter(|(worst, _)| *worst <= 2.0)
        .map(|(_, what)| *what)
        .collect();
        println!(
            "  {name:<66} {a:5.2}–{b:6.2} / {c:5.2}–{d:6.2} / {e:5.2}–{f:5.2}   met: {}",
            if met.is_empty() {
                "none".to_string()
            } else {
                met.join(", ")
            }
        );
    }

    println!(
        "\n# change check: 1-minute freehand against the platform bundle, defaults {:?}",
        CheckOptions::default()
    );
    let options = CheckOptions::default();
    let (mut moved_named, mut gain_named, mut false_alarms, mut cannot_tell) = (0, 0, 0, 0);
    let (mut moved_extra, mut gain_extra) = (0, 0);
    for seed in 1000..1000 + check_arrays as u64 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let (bundle, _, _) = platform(&rig, seed, 0);
        let sensor = rng.random_range(0..rig.sensor_count());
        let id = rig.sensors[sensor].id;
        let dir = loop {
            let v = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0));
            if (0.1..=1.0).contains(&v.norm()) {
                break v.normalize();
            }
        };
        let axis = rng.random_range(0..3);
        let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let moved = move |t: &mut Truth| {
            for (k, v) in t.sensors[sensor].position_m.iter_mut().enumerate() {
                *v += 0.003 * dir[k];
            }
        };
        let gained = move |t: &mut Truth| {
            for v in &mut t.sensors[sensor].gain_counts_per_tesla[axis] {
                *v *= 1.0 + sign * 0.05;
            }
        };
        let (unchanged, _) = freehand(&rig, seed, 60.0, 0, None);
        let r = check_against_bundle(&rig, &bundle, &unchanged, &options).expect("check");
        match r.verdict {
            ArrayVerdict::NeedsRecalibration => false_alarms += 1,
            ArrayVerdict::CannotTell => cannot_tell += 1,
            ArrayVerdict::StillTracks => {}
        }
        let (c, _) = freehand(&rig, seed, 60.0, 0, Some(&moved));
        let r = check_against_bundle(&rig, &bundle, &c, &options).expect("check");
        let ids = r.changed_ids();
        moved_named += usize::from(ids.contains(&id));
        moved_extra += ids.iter().filter(|&&i| i != id).count();
        let (c, _) = freehand(&rig, seed, 60.0, 0, Some(&gained));
        let r = check_against_bundle(&rig, &bundle, &c, &options).expect("check");
        let ids = r.changed_ids();
        gain_named += usize::from(ids.contains(&id));
        gain_extra += ids.iter().filter(|&&i| i != id).count();
        eprintln!(
            "array {}: moved named {moved_named}, gain named {gain_named}, false alarms {false_alarms}",
            seed - 999
        );
    }
    println!(
        "arrays {check_arrays}: sensor moved 3 mm named in {moved_named} (other sensors named {moved_extra} times); gain changed 5 % named in {gain_named} (others {gain_extra}); unchanged: {false_alarms} false alarms, {cannot_tell} 'cannot tell' (targets ≥ 95, ≥ 95, ≤ 1)"
    );
}

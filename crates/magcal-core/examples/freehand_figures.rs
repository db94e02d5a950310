//! The freehand figures (SPEC §6.2, §5.3), measured on the simulator with the exact cylinder
//! field as truth and the textbook noise:
//!
//! - calibration: a 2-minute freehand recording against the platform protocol on the same
//!   array, both located on the same held-out poses;
//! - the change check: a sensor moved 3 mm, a gain changed 5 %, and nothing changed, on many
//!   simulated arrays.
//!
//! `cargo run --release -p magcal-core --example freehand_figures -- [ARRAYS_CALIB] [ARRAYS_CHECK]
//! [ITERATIONS] [ANCHORS]` (defaults 5, 100, the fit's own and 3: three anchors at fixed poses;
//! more are taken evenly from the platform protocol's poses).

use std::ops::ControlFlow;

use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::freehand::{
    FrameChoice, FreehandOptions, apply_frame, calibrate_freehand, similarity,
};
use magcal_core::calibration::{CalibrationInput, FitOptions, calibrate};
use magcal_core::captures::CaptureSet;
use magcal_core::change_check::{ArrayVerdict, CheckOptions, check_against_bundle};
use magcal_core::evaluation::{EvaluateOptions, EvaluationSet, evaluate_model, set_captures};
use magcal_core::freehand_path::{FreehandPath, HAND_FREQUENCY_HZ, simulate_freehand};
use magcal_core::model::ArrayModel;
use magcal_core::physics::MagnetPose;
use magcal_core::protocol::{FreehandSettings, Protocol, StepKind};
use magcal_core::rig::{DEFAULT_RIG_TOML, Rig};
use magcal_core::simulator::{SimConfig, Truth, VirtualRig, simulate_session};
use nalgebra::Vector3;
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

fn held_out_mm(rig: &Rig, model: &ArrayModel, captures: &CaptureSet) -> f64 {
    let tests = set_captures(captures, EvaluationSet::HeldOut);
    evaluate_model(
        "model",
        model,
        captures,
        &tests,
        &EvaluateOptions::for_rig(rig),
    )
    .expect("evaluation")
    .summary
    .mean_position_3d_mm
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

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let calib_arrays = args.first().copied().unwrap_or(5);
    let check_arrays = args.get(1).copied().unwrap_or(100);
    // The bundle stage's LM iterations for the freehand fits (default: the fit's).
    let iterations = args
        .get(2)
        .copied()
        .unwrap_or(FreehandOptions::default().max_iterations);
    let anchor_count = args.get(3).copied().unwrap_or(3);
    let rig = cylinder_rig();
    let anchor_poses: Vec<(Vector3<f64>, Vector3<f64>)> = if anchor_count == 3 {
        vec![
            (Vector3::new(-0.06, 0.10, 0.0), Vector3::x()),
            (Vector3::new(0.06, 0.18, 0.06), Vector3::y()),
            (Vector3::new(0.0, 0.25, -0.06), Vector3::z()),
        ]
    } else {
        let poses: Vec<MagnetPose> = Protocol::default_protocol()
            .steps
            .iter()
            .filter_map(|s| s.pose)
            .collect();
        (0..anchor_count.min(poses.len()))
            .map(|i| poses[i * poses.len() / anchor_count.max(1)])
            .map(|p| (p.position_m, p.direction))
            .collect()
    };
    println!("# anchors: {}", anchor_poses.len());

    println!("# calibration: 2-minute freehand vs the platform protocol (paper, 99 poses, bundle)");
    println!(
        "seed  kept  platform_mm  nominal_frame_mm  nominal_similarity_mm  anchors_mm  exact_anchors_mm  true_frame_mm  | volume-wide: platform_mm  nominal_frame_mm  anchors_mm  true_frame_mm"
    );
    let mut ratios = Vec::new();
    for seed in 1..=calib_arrays as u64 {
        let (_, platform_model, platform_captures) = platform(&rig, seed, 60);
        let (mut captures, kept) = freehand(&rig, seed, 120.0, 60, None);
        let fit =
            calibrate_freehand(&rig, &captures, &FreehandOptions::default()).expect("freehand fit");
        // Three anchors placed on the platform (with its placement error), same array; and the
        // same three logged where they really were (no placement error: the anchors' floor).
        let mut exact = captures.clone();
        let mut vr = VirtualRig::new(rig.clone(), config(seed, 0));
        for (i, &(p, d)) in anchor_poses.iter().enumerate() {
            let pose = MagnetPose::new(p, d);
            let actual = vr.place_magnet(Some(pose));
            let capture = vr.capture(StepKind::Pose, Some(pose), 100);
            exact.captures.insert(
                1 + i,
                magcal_core::freehand_path::with_true_pose(&capture, actual.unwrap_or(pose)),
            );
            captures.captures.insert(1 + i, capture);
        }
        let anchored = calibrate_freehand(
            &rig,
            &captures,
            &FreehandOptions {
                frame: FrameChoice::Anchors,
                max_iterations: iterations,
                ..FreehandOptions::default()
            },
        )
        .expect("anchored fit");
        let exactly_anchored = calibrate_freehand(
            &rig,
            &exact,
            &FreehandOptions {
                frame: FrameChoice::Anchors,
                max_iterations: iterations,
                ..FreehandOptions::default()
            },
        )
        .expect("exactly anchored fit");
        // The nominal frame with its scale free too (a similarity onto the layout instead of
        // the rigid motion), to show what freeing the scale does.
        let mut scaled = fit.result.clone();
        let (from, to): (Vec<Vector3<f64>>, Vec<Vector3<f64>>) = scaled
            .sensors
            .iter()
            .zip(&rig.sensors)
            .map(|(s, n)| (s.position_m, n.position_m))
            .unzip();
        apply_frame(&mut scaled, &rig, &similarity(&from, &to));
        // The same fit in the best frame there is, the similarity onto the true sensors: what
        // the fit resolves apart from where its frame sits.
        let truth = VirtualRig::new(rig.clone(), config(seed, 0))
            .truth()
            .array_model();
        let mut best = fit.result.clone();
        let (from, to): (Vec<Vector3<f64>>, Vec<Vector3<f64>>) = best
            .sensors
            .iter()
            .zip(&truth.sensors)
            .map(|(s, t)| (s.position_m, t.position_m))
            .unzip();
        apply_frame(&mut best, &rig, &similarity(&from, &to));
        let models = [
            platform_model,
            fit.result.array_model(),
            anchored.result.array_model(),
            best.array_model(),
            scaled.array_model(),
            exactly_anchored.result.array_model(),
        ];
        let on_platform: Vec<f64> = models
            .iter()
            .map(|m| held_out_mm(&rig, m, &platform_captures))
            .collect();
        let on_volume: Vec<f64> = models[..4]
            .iter()
            .map(|m| held_out_mm(&rig, m, &captures))
            .collect();
        ratios.push((
            on_platform[1] / on_platform[0],
            on_platform[2] / on_platform[0],
            on_platform[3] / on_platform[0],
            on_platform[5] / on_platform[0],
        ));
        println!(
            "{seed:4}  {kept:4}  {:11.3}  {:16.3}  {:21.3}  {:10.3}  {:16.3}  {:13.3}  | {:24.3}  {:16.3}  {:10.3}  {:13.3}   {}; {}",
            on_platform[0],
            on_platform[1],
            on_platform[4],
            on_platform[2],
            on_platform[5],
            on_platform[3],
            on_volume[0],
            on_volume[1],
            on_volume[2],
            on_volume[3],
            fit.frame_description(),
            anchored.frame_description()
        );
    }
    let worst_nominal = ratios.iter().map(|r| r.0).fold(0.0, f64::max);
    let worst_anchor = ratios.iter().map(|r| r.1).fold(0.0, f64::max);
    let worst_true = ratios.iter().map(|r| r.2).fold(0.0, f64::max);
    let worst_exact = ratios.iter().map(|r| r.3).fold(0.0, f64::max);
    println!(
        "worst ratio freehand / platform on the platform's held-out poses: nominal frame {worst_nominal:.2}, anchors {worst_anchor:.2}, anchors logged exactly {worst_exact:.2}, true frame {worst_true:.2} (target ≤ 2)"
    );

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

//! Synthetic truth and captures for the calibration tests (seeded, straight from the model).

use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::captures::{Capture, CaptureSet};
use crate::model::ArrayModel;
use crate::physics::MagnetPose;
use crate::protocol::{Protocol, StepKind};
use crate::rig::Rig;

fn gauss(rng: &mut ChaCha8Rng, sigma: f64) -> f64 {
    Normal::new(0.0, sigma)
        .map(|n| n.sample(rng))
        .unwrap_or(0.0)
}

fn small_rotation(rng: &mut ChaCha8Rng, sigma_rad: f64) -> Matrix3<f64> {
    let v = Vector3::new(
        gauss(rng, sigma_rad),
        gauss(rng, sigma_rad),
        gauss(rng, sigma_rad),
    );
    Rotation3::new(v).into_inner()
}

/// The nominal array perturbed as SPEC §4 and §6 describe a real one: positions σ 6 mm, axes σ 4°, skew ~1°,
/// gains σ 10 %, offsets including an Earth field.
pub fn perturbed_truth(rig: &Rig, seed: u64) -> ArrayModel {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut model = ArrayModel::nominal(rig);
    let c = rig.readout.counts_per_tesla();
    let earth_t = Vector3::new(20e-6, -40e-6, 15e-6);
    for (s, nominal) in model.sensors.iter_mut().zip(&rig.sensors) {
        s.position_m += Vector3::new(
            gauss(&mut rng, 0.006),
            gauss(&mut rng, 0.006),
            gauss(&mut rng, 0.006),
        );
        let axes = nominal.axes * small_rotation(&mut rng, 4f64.to_radians());
        let mut skewed = axes;
        for r in 0..3 {
            let row = axes.row(r).transpose()
                + Vector3::new(
                    gauss(&mut rng, 0.017),
                    gauss(&mut rng, 0.017),
                    gauss(&mut rng, 0.017),
                );
            skewed.set_row(r, &row.normalize().transpose());
        }
        let gains = Vector3::new(
            1.0 + gauss(&mut rng, 0.1),
            1.0 + gauss(&mut rng, 0.1),
            1.0 + gauss(&mut rng, 0.1),
        );
        s.gain_counts_per_tesla = Matrix3::from_diagonal(&gains) * skewed * c;
        let distortion = Vector3::new(
            gauss(&mut rng, 3e-6),
            gauss(&mut rng, 3e-6),
            gauss(&mut rng, 3e-6),
        );
        s.offset_counts += Vector3::new(
            gauss(&mut rng, 30.0),
            gauss(&mut rng, 30.0),
            gauss(&mut rng, 30.0),
        ) + s.gain_counts_per_tesla * (earth_t + distortion);
    }
    model
}

/// A pose displaced by the platform's tolerance.
pub fn misplace(
    rng: &mut ChaCha8Rng,
    pose: &MagnetPose,
    sigma_m: f64,
    sigma_rad: f64,
) -> MagnetPose {
    let p = pose.position_m
        + Vector3::new(
            gauss(rng, sigma_m),
            gauss(rng, sigma_m),
            gauss(rng, sigma_m),
        );
    MagnetPose::new(p, small_rotation(rng, sigma_rad) * pose.direction)
}

fn noisy(rng: &mut ChaCha8Rng, counts: Vec<f64>, noise: f64) -> Vec<f64> {
    counts.into_iter().map(|c| c + gauss(rng, noise)).collect()
}

/// Baseline plus the 99 default protocol poses as seen by `truth`, with per-frame noise
/// `noise_counts` (a capture's mean has `noise / √frames`) and placement error `placement_m`
/// with the same number of degrees per millimetre (0.5 mm goes with 0.5°).
pub fn synthetic_captures(
    rig: &Rig,
    truth: &ArrayModel,
    noise_counts: f64,
    placement_m: f64,
    seed: u64,
) -> CaptureSet {
    synthetic_captures_with_truth(rig, truth, noise_counts, placement_m, seed).0
}

/// [`synthetic_captures`] and the true pose of every pose capture.
pub fn synthetic_captures_with_truth(
    rig: &Rig,
    truth: &ArrayModel,
    noise_counts: f64,
    placement_m: f64,
    seed: u64,
) -> (CaptureSet, Vec<MagnetPose>) {
    synthetic_bench(
        rig,
        truth,
        &Bench {
            noise_counts,
            placement_m,
            placement_rad: (placement_m * 1000.0).to_radians(),
            magnet_axis: crate::holder::MagnetAxis::default(),
        },
        seed,
    )
}

/// What the synthetic bench adds to the truth.
#[derive(Debug, Clone, Copy)]
pub struct Bench {
    /// Noise of one frame, counts.
    pub noise_counts: f64,
    /// Placement scatter, 1 σ per coordinate (m) and per direction component (rad).
    pub placement_m: f64,
    pub placement_rad: f64,
    /// The magnet's magnetisation axis in its holder.
    pub magnet_axis: crate::holder::MagnetAxis,
}

/// The default protocol captured on a bench with these effects, and the true pose of every
/// pose capture (its direction: the magnetisation's).
pub fn synthetic_bench(
    rig: &Rig,
    truth: &ArrayModel,
    bench: &Bench,
    seed: u64,
) -> (CaptureSet, Vec<MagnetPose>) {
    let noise_counts = bench.noise_counts;
    let mut actual_poses = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let protocol = Protocol::default_protocol();
    let mut captures = Vec::new();
    captures.push(Capture {
        kind: StepKind::Baseline,
        pose: None,
        n_frames: protocol.baseline_frames,
        mean_counts: noisy(
            &mut rng,
            truth.predict_raw_counts(None),
            noise_counts / f64::from(protocol.baseline_frames).sqrt(),
        ),
        std_counts: Some(vec![noise_counts; truth.channel_count()]),
        t_s: None,
    });
    for step in protocol.steps.iter().filter(|s| s.kind == StepKind::Pose) {
        let Some(nominal) = step.pose else { continue };
        let magnetised = MagnetPose::new(
            nominal.position_m,
            bench.magnet_axis.direction(&nominal.direction),
        );
        let actual = misplace(
            &mut rng,
            &magnetised,
            bench.placement_m,
            bench.placement_rad,
        );
        actual_poses.push(actual);
        captures.push(Capture {
            kind: StepKind::Pose,
            pose: Some(nominal),
            n_frames: step.frames,
            mean_counts: noisy(
                &mut rng,
                truth.predict_raw_counts(Some(&actual)),
                noise_counts / f64::from(step.frames).sqrt(),
            ),
            std_counts: Some(vec![noise_counts; truth.channel_count()]),
            t_s: None,
        });
    }
    (
        CaptureSet {
            sensor_count: rig.sensor_count(),
            captures,
        },
        actual_poses,
    )
}

/// Largest position error (m) and relative gain error over the fitted sensors.
pub fn worst_errors(result: &super::CalibrationResult, truth: &ArrayModel) -> (f64, f64) {
    let mut pos: f64 = 0.0;
    let mut gain: f64 = 0.0;
    for (s, t) in result
        .sensors
        .iter()
        .zip(&truth.sensors)
        .filter(|(s, _)| s.fitted)
    {
        pos = pos.max((s.position_m - t.position_m).norm());
        let g = &t.gain_counts_per_tesla;
        gain = gain.max((s.gain_counts_per_tesla - g).norm() / g.norm());
    }
    (pos, gain)
}

/// Gauss–Newton 5-DOF localization from `start` (test helper; the real one is `localization`).
pub fn locate_from(model: &ArrayModel, signal: &[f64], start: &MagnetPose) -> MagnetPose {
    use nalgebra::{SMatrix, SVector};
    let strength = model.strength_tm3();
    let mut pose = *start;
    for _ in 0..30 {
        let t1 = pose
            .direction
            .cross(&if pose.direction.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            })
            .normalize();
        let t2 = pose.direction.cross(&t1);
        let mut jtj = SMatrix::<f64, 5, 5>::zeros();
        let mut jtr = SVector::<f64, 5>::zeros();
        for (i, s) in model.sensors.iter().enumerate() {
            let fj = model.field_with_jacobians(strength, &pose, &s.position_m);
            let g = s.gain_counts_per_tesla;
            let r = g * fj.field_t;
            let dd = -(g * fj.d_field_d_point);
            let dh = g * fj.d_field_d_direction;
            for a in 0..3 {
                if !model.is_channel_used(3 * i + a) {
                    continue;
                }
                let j = SVector::<f64, 5>::new(
                    dd[(a, 0)],
                    dd[(a, 1)],
                    dd[(a, 2)],
                    (dh.row(a) * t1)[0],
                    (dh.row(a) * t2)[0],
                );
                let res = r[a] - signal[3 * i + a];
                jtj += j * j.transpose();
                jtr += res * j;
            }
        }
        let Some(step) = jtj.cholesky().map(|c| c.solve(&-jtr)) else {
            break;
        };
        pose.position_m += step.fixed_rows::<3>(0);
        pose.direction = (pose.direction + t1 * step[3] + t2 * step[4]).normalize();
        if step.fixed_rows::<3>(0).norm() < 1e-10 {
            break;
        }
    }
    pose
}

/// Mean absolute position error per axis (m) and mean direction error (rad) of `model` over
/// `n` random held-out poses seen by `truth` with capture-mean noise `noise_counts`.
pub fn held_out_errors(
    model: &ArrayModel,
    truth: &ArrayModel,
    n: usize,
    noise_counts: f64,
    seed: u64,
) -> (Vector3<f64>, f64) {
    use rand::Rng;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pos = Vector3::zeros();
    let mut ang = 0.0;
    for _ in 0..n {
        let p = Vector3::new(
            rng.random_range(-0.1..0.1),
            rng.random_range(0.09..0.26),
            rng.random_range(-0.07..0.07),
        );
        let h = Vector3::new(
            gauss(&mut rng, 1.0),
            gauss(&mut rng, 1.0),
            gauss(&mut rng, 1.0),
        );
        let actual = MagnetPose::new(p, h);
        let signal = noisy(&mut rng, truth.predict_signal_counts(&actual), noise_counts);
        let found = locate_from(model, &signal, &actual);
        pos += (found.position_m - actual.position_m).abs();
        ang += crate::physics::angle_between(&found.direction, &actual.direction);
    }
    (pos / n as f64, ang / n as f64)
}

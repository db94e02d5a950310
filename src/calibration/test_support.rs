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

/// The nominal array perturbed like SPEC/issue 2: positions σ 6 mm, axes σ 4°, skew ~1°,
/// gains σ 10 %, offsets including an Earth field.
pub fn perturbed_truth(rig: &Rig, seed: u64) -> ArrayModel {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut model = ArrayModel::nominal(rig);
    let c = rig.adc.counts_per_tesla();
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
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let protocol = Protocol::default_protocol();
    let placement_rad = (placement_m * 1000.0).to_radians();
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
    });
    for step in protocol.steps.iter().filter(|s| s.kind == StepKind::Pose) {
        let Some(nominal) = step.pose else { continue };
        let actual = misplace(&mut rng, &nominal, placement_m, placement_rad);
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
        });
    }
    CaptureSet {
        sensor_count: rig.sensor_count(),
        captures,
    }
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

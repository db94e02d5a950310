//! Synthetic arrays and data shared by the localization and evaluation tests.
#![allow(dead_code)]
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use magcal_core::model::ArrayModel;
use magcal_core::physics::MagnetPose;
use magcal_core::rig::Rig;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

pub fn nominal() -> ArrayModel {
    ArrayModel::nominal(&Rig::default_rig())
}

/// The nominal array perturbed like a real build (SPEC §4, issue 2): positions σ 6 mm, axes
/// rotated σ 4°, non-orthogonality ≈ 1°, sensitivities σ 10 %.
pub fn perturbed(seed: u64) -> ArrayModel {
    let mut rng = rng(seed);
    let normal = Normal::new(0.0, 1.0).unwrap();
    let mut model = nominal();
    for s in &mut model.sensors {
        s.position_m += Vector3::from_fn(|_, _| 0.006 * normal.sample(&mut rng));
        let tilt = Rotation3::new(Vector3::from_fn(|_, _| {
            4f64.to_radians() * normal.sample(&mut rng)
        }));
        let skew = Matrix3::identity()
            + Matrix3::from_fn(|i, j| {
                if i == j {
                    0.0
                } else {
                    1f64.to_radians() * normal.sample(&mut rng)
                }
            });
        let scale = Matrix3::from_diagonal(&Vector3::from_fn(|_, _| {
            1.0 + 0.1 * normal.sample(&mut rng)
        }));
        s.gain_counts_per_tesla = scale * skew * s.gain_counts_per_tesla * tilt.matrix();
    }
    model
}

pub fn random_direction(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    let normal = Normal::new(0.0, 1.0).unwrap();
    loop {
        let v = Vector3::from_fn(|_, _| normal.sample(rng));
        if v.norm() > 1e-3 {
            return v.normalize();
        }
    }
}

/// A uniformly random pose at least 4 cm inside the 0.22 × 0.17 m ellipse, y ∈ [0.02, 0.30].
pub fn random_pose(rng: &mut ChaCha8Rng) -> MagnetPose {
    loop {
        let x = rng.random_range(-0.18..0.18);
        let z = rng.random_range(-0.13..0.13);
        if (x / 0.18f64).powi(2) + (z / 0.13f64).powi(2) <= 1.0 {
            let y = rng.random_range(0.02..0.30);
            return MagnetPose::new(Vector3::new(x, y, z), random_direction(rng));
        }
    }
}

/// Baseline-subtracted counts of `model` at `pose` plus Gaussian noise.
pub fn noisy_signal(
    model: &ArrayModel,
    pose: &MagnetPose,
    noise_counts: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<f64> {
    let normal = Normal::new(0.0, noise_counts).unwrap();
    model
        .predict_signal_counts(pose)
        .into_iter()
        .map(|v| v + normal.sample(rng))
        .collect()
}

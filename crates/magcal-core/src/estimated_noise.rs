//! A noise per channel for captures that carry none (SPEC §11.1): a robot logger writes one
//! reading per pose, without `n_frames` or `_std` columns, so there are no baselines' spread
//! to take the noise from. It is estimated from the fit's residuals instead, and used where a
//! measured noise would be (health's noise check, localization's weights and χ², Cramér–Rao),
//! always said to be estimated.
//!
//! Per channel c with residuals r_k = raw − offset − predicted signal over its n poses:
//! σ_c = √(Σ r_k² / (n − p)) · √frames, that is the residual rms × √(n / (n − p)), with
//! p = [`PARAMETERS_PER_CHANNEL`] (the fit's share of unknowns per channel) and frames the
//! mean frames per capture (a mean of f frames has 1/√f of one frame's noise). The residuals
//! also hold what the model does not explain (placement scatter, the magnet model), so the
//! estimate is an upper bound on the noise.

use crate::model::ArrayModel;
use crate::physics::MagnetPose;
use crate::rig::Readout;

/// Unknowns a fit spends per channel: its gain row (3) and a third of the sensor's position.
pub const PARAMETERS_PER_CHANNEL: usize = 4;

/// One pose's reading as the estimate sees it.
#[derive(Debug, Clone, Copy)]
pub struct Reading<'a> {
    pub pose: &'a MagnetPose,
    /// Raw mean counts, 3 per sensor (model order).
    pub raw_counts: &'a [f64],
    /// The channels' offsets for this reading (the model's, or a drift-interpolated baseline).
    pub offset_counts: &'a [f64],
    /// Frames averaged into the reading (1 for one reading per pose).
    pub frames: u32,
}

/// The noise of one frame per channel (model order) from the residuals of `model` on
/// `readings`, readings at a rail of `readout` left out. A channel with too few readings
/// (n ≤ p) gets the median of the others; `None` when no channel has enough.
pub fn noise_from_residuals(
    model: &ArrayModel,
    readings: &[Reading],
    readout: Option<&Readout>,
) -> Option<Vec<f64>> {
    let n = model.channel_count();
    let mut sum2 = vec![0.0; n];
    let mut count = vec![0usize; n];
    let mut frames = 0.0;
    for r in readings {
        if r.raw_counts.len() != n || r.offset_counts.len() != n {
            continue;
        }
        frames += f64::from(r.frames.max(1));
        let predicted = model.predict_signal_counts(r.pose);
        for c in 0..n {
            let raw = r.raw_counts[c];
            if !model.is_channel_used(c) || readout.is_some_and(|o| o.is_at_rail(raw)) {
                continue;
            }
            let residual = raw - r.offset_counts[c] - predicted[c];
            if residual.is_finite() {
                sum2[c] += residual * residual;
                count[c] += 1;
            }
        }
    }
    if readings.is_empty() {
        return None;
    }
    let per_frame = (frames / readings.len() as f64).sqrt();
    let estimate: Vec<Option<f64>> = (0..n)
        .map(|c| {
            (count[c] > PARAMETERS_PER_CHANNEL)
                .then(|| (sum2[c] / (count[c] - PARAMETERS_PER_CHANNEL) as f64).sqrt() * per_frame)
        })
        .collect();
    let mut known: Vec<f64> = estimate.iter().flatten().copied().collect();
    if known.is_empty() {
        return None;
    }
    known.sort_by(f64::total_cmp);
    let median = known[known.len() / 2];
    Some(estimate.into_iter().map(|e| e.unwrap_or(median)).collect())
}

/// The noise per channel of a fit's input that has no baselines' spread, from the fit's
/// residuals on its poses (each pose one reading: the input does not keep frame counts), for
/// the bundle's `noise_counts`. `None` when the input has a measured noise.
pub fn from_calibration(
    result: &crate::calibration::CalibrationResult,
    input: &crate::calibration::CalibrationInput,
) -> Option<Vec<f64>> {
    if input.baseline_noise_counts.is_some() {
        return None;
    }
    let mut model = result.array_model();
    model.excluded_channels.extend(&input.excluded_channels);
    let readings: Vec<Reading> = input
        .poses
        .iter()
        .enumerate()
        .filter(|(i, _)| !input.excluded_poses.contains(i))
        .map(|(_, p)| Reading {
            pose: &p.pose,
            raw_counts: &p.raw_counts,
            offset_counts: p.offset_counts.as_deref().unwrap_or(&input.baseline_counts),
            frames: 1,
        })
        .collect();
    noise_from_residuals(&model, &readings, Some(&input.nominal.readout))
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::rig::Rig;

    #[test]
    fn the_residuals_give_the_noise_of_one_reading() {
        let model = ArrayModel::nominal(&Rig::default_rig());
        let offsets = model.predict_raw_counts(None);
        let poses: Vec<MagnetPose> = (0..60)
            .map(|i| {
                let t = i as f64 * 0.1;
                MagnetPose::new(
                    Vector3::new(0.05 * t.cos(), 0.1 + 0.02 * t, 0.05 * t.sin()),
                    Vector3::new(t.sin(), 1.0, t.cos()),
                )
            })
            .collect();
        // ±2 counts of alternating error: rms 2 counts on every channel.
        let raws: Vec<Vec<f64>> = poses
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let sign = if i % 2 == 0 { 2.0 } else { -2.0 };
                model
                    .predict_raw_counts(Some(p))
                    .iter()
                    .map(|c| c + sign)
                    .collect()
            })
            .collect();
        let readings: Vec<Reading> = poses
            .iter()
            .zip(&raws)
            .map(|(pose, raw)| Reading {
                pose,
                raw_counts: raw,
                offset_counts: &offsets,
                frames: 1,
            })
            .collect();
        let noise = noise_from_residuals(&model, &readings, None).unwrap();
        let expected = 2.0 * (60.0f64 / 56.0).sqrt();
        assert!(
            noise.iter().all(|n| (n - expected).abs() < 1e-9),
            "{:?}",
            &noise[..3]
        );
        assert!(noise_from_residuals(&model, &readings[..4], None).is_none());
    }
}

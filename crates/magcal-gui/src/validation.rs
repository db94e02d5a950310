//! Validation work for the error-maps screen: what the leave-one-height-out cross-validation
//! hands back (it runs as [`crate::tasks::cross_validation`]) and the Cramér–Rao map of the
//! working volume for the calibrated array. Nothing here knows about tasks, so the results
//! store and the task registry can both name these outcomes.

use std::time::Instant;

use anyhow::Context as _;

use magcal_core::calibration::Method;
use magcal_core::captures::CaptureSet;
use magcal_core::evaluation::{self, CramerRaoMap, CrossValidation};
use magcal_core::model::ArrayModel;
use magcal_report::map_noise::{MAP_CLEARANCE_M, NoiseSource, map_noise_counts};

/// Default grid spacing of the map (the `magcal evaluate` default).
pub const DEFAULT_MAP_SPACING_M: f64 = 0.03;
/// Spacings the screen offers.
pub const MAP_SPACINGS_M: [f64; 3] = [0.02, 0.03, 0.04];

/// A finished cross-validation and what it was run with.
#[derive(Debug, Clone, PartialEq)]
pub struct CrossValidationOutcome {
    pub result: CrossValidation,
    pub method: Method,
    pub seconds: f64,
    /// The session's captures or exclusions changed after the kept fit, so the folds were
    /// fitted on data the kept calibration has not seen.
    pub data_changed: bool,
}

/// A finished Cramér–Rao map and how it was made.
#[derive(Debug, Clone, PartialEq)]
pub struct CramerRaoOutcome {
    pub map: CramerRaoMap,
    pub noise: NoiseSource,
    /// What the map is for ("joint fit", …).
    pub model_label: String,
    /// Time spent computing it on the worker.
    pub seconds: f64,
}

/// The map as the screen computes it: derived working volume, [`MAP_CLEARANCE_M`], the
/// captures' noise ([`magcal_report::map_noise`], as the report). Tests call this to compare with what the screen shows.
pub fn compute_cramer_rao(
    model: &ArrayModel,
    volume: Option<&magcal_core::localization::WorkingVolume>,
    captures: &CaptureSet,
    spacing_m: f64,
    model_label: String,
) -> anyhow::Result<CramerRaoOutcome> {
    compute_cramer_rao_until(model, volume, captures, spacing_m, model_label, &|| false)?
        .context("Cramér–Rao map cancelled")
}

/// [`compute_cramer_rao`] that gives up (`Ok(None)`) when `stop` returns true.
pub fn compute_cramer_rao_until(
    model: &ArrayModel,
    volume: Option<&magcal_core::localization::WorkingVolume>,
    captures: &CaptureSet,
    spacing_m: f64,
    model_label: String,
    stop: &dyn Fn() -> bool,
) -> anyhow::Result<Option<CramerRaoOutcome>> {
    let started = Instant::now();
    let (noise_counts, noise) = map_noise_counts(captures);
    let map = evaluation::cramer_rao_map_until(
        model,
        volume,
        spacing_m,
        MAP_CLEARANCE_M,
        noise_counts,
        stop,
    )
    .context("Cramér–Rao map")?;
    Ok(map.map(|map| CramerRaoOutcome {
        map,
        noise,
        model_label,
        seconds: started.elapsed().as_secs_f64(),
    }))
}

/// One horizontal layer (a grid height) of the map.
#[derive(Debug, Clone, PartialEq)]
pub struct MapLayer {
    pub height_m: f64,
    /// Indices into `CramerRaoMap::points`.
    pub points: Vec<usize>,
    pub median_sigma_3d_m: f64,
    pub max_sigma_3d_m: f64,
    pub median_sigma_direction_rad: f64,
}

/// The map's nodes grouped by height (to the millimetre), lowest first.
pub fn map_layers(map: &CramerRaoMap) -> Vec<MapLayer> {
    let key = |y_m: f64| (y_m * 1e3).round() as i64;
    let mut keys: Vec<i64> = map.points.iter().map(|p| key(p.position_m.y)).collect();
    keys.sort_unstable();
    keys.dedup();
    keys.into_iter()
        .map(|k| {
            let points: Vec<usize> = (0..map.points.len())
                .filter(|&i| key(map.points[i].position_m.y) == k)
                .collect();
            let layer = CramerRaoMap {
                noise_counts: map.noise_counts,
                spacing_m: map.spacing_m,
                points: points.iter().map(|&i| map.points[i]).collect(),
            };
            let ((median, max), (median_dir, _)) = layer.median_and_max();
            MapLayer {
                height_m: k as f64 * 1e-3,
                points,
                median_sigma_3d_m: median,
                max_sigma_3d_m: max,
                median_sigma_direction_rad: median_dir,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use magcal_core::protocol::Protocol;
    use magcal_core::rig::Rig;
    use magcal_core::simulator::{SimConfig, simulate_session};

    #[test]
    fn map_layers_partition_the_map_by_height() {
        let rig = Rig::default_rig();
        let config = SimConfig {
            seed: 2,
            frames_per_step: Some(10),
            ..SimConfig::default()
        };
        let captures = simulate_session(&rig, &Protocol::default_protocol(), &config).captures;
        let out = compute_cramer_rao(
            &ArrayModel::nominal(&rig),
            None,
            &captures,
            0.04,
            "nominal".into(),
        )
        .unwrap();
        assert_eq!(out.noise, NoiseSource::Measured);
        let layers = map_layers(&out.map);
        assert!(layers.len() > 2);
        let total: usize = layers.iter().map(|l| l.points.len()).sum();
        assert_eq!(total, out.map.points.len());
        for pair in layers.windows(2) {
            assert!(pair[0].height_m < pair[1].height_m);
        }
        for l in &layers {
            assert!(l.median_sigma_3d_m <= l.max_sigma_3d_m);
            for &i in &l.points {
                assert!((out.map.points[i].position_m.y - l.height_m).abs() < 5e-4);
                assert!(out.map.points[i].sigma_position_3d_m <= l.max_sigma_3d_m);
            }
        }
    }
}

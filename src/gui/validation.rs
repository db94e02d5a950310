//! Validation work for the error-maps screen, each on a named thread: the leave-one-height-out
//! cross-validation (three refits; progress and cancel) and the Cramér–Rao map of the working
//! volume for the calibrated array.

use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::Receiver;

use crate::calibration::{CalibrationInput, FitOptions, Method};
use crate::captures::CaptureSet;
use crate::evaluation::{self, CramerRaoMap, CrossValidation, EvaluateOptions, FoldProgress};
use crate::gui::jobs::Job;
use crate::model::ArrayModel;

/// Noise assumed for the Cramér–Rao map when the captures carry no spreads (as `magcal
/// evaluate` does).
pub const ASSUMED_NOISE_COUNTS: f64 = 1.5;
/// Default grid spacing of the map (the `magcal evaluate` default).
pub const DEFAULT_MAP_SPACING_M: f64 = 0.03;
/// Spacings the screen offers.
pub const MAP_SPACINGS_M: [f64; 3] = [0.02, 0.03, 0.04];
/// Grid nodes keep this distance from the frame and from every sensor.
pub const MAP_CLEARANCE_M: f64 = 0.02;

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

/// How a cross-validation job ended.
#[derive(Debug)]
pub enum CrossValidationEnd {
    Done(Box<CrossValidationOutcome>),
    Cancelled,
    Failed(String),
}

/// The cross-validation running on its thread. Dropping it cancels the running fold and joins.
pub struct CrossValidationRun {
    pub method: Method,
    pub started: Instant,
    /// The latest progress report.
    pub progress: Option<FoldProgress>,
    cancel: Arc<AtomicBool>,
    progress_rx: Receiver<FoldProgress>,
    // Declared last: dropped (joined) after `Drop::drop` has raised the cancel flag.
    job: Job<CrossValidationEnd>,
}

impl CrossValidationRun {
    /// Starts the folds on `input` (the kept fit's input rebuilt from the session, with its
    /// exclusions) with the kept fit's `options`. `repaint` is called when there is news.
    pub fn start(
        input: CalibrationInput,
        captures: CaptureSet,
        options: FitOptions,
        data_changed: bool,
        repaint: impl Fn() + Send + Sync + 'static,
    ) -> Result<CrossValidationRun, String> {
        let cancel = Arc::new(AtomicBool::new(false));
        // Bounded: the UI only shows the latest report, so dropping some is fine.
        let (progress_tx, progress_rx) = crossbeam_channel::bounded(64);
        let method = options.method;
        let worker_cancel = Arc::clone(&cancel);
        let repaint = Arc::new(repaint);
        let worker_repaint = Arc::clone(&repaint);
        let work = move || {
            let started = Instant::now();
            let mut last_repaint = Instant::now();
            let mut on_progress = |p: &FoldProgress| {
                let _ = progress_tx.try_send(*p);
                if last_repaint.elapsed() > Duration::from_millis(50) {
                    worker_repaint();
                    last_repaint = Instant::now();
                }
                if worker_cancel.load(Ordering::Relaxed) {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            };
            let result = evaluation::cross_validate_input(
                &input,
                &captures,
                &options,
                &EvaluateOptions::for_rig(&input.nominal),
                &mut on_progress,
            );
            match result {
                Ok(result) => CrossValidationEnd::Done(Box::new(CrossValidationOutcome {
                    result,
                    method,
                    seconds: started.elapsed().as_secs_f64(),
                    data_changed,
                })),
                Err(_) if worker_cancel.load(Ordering::Relaxed) => CrossValidationEnd::Cancelled,
                Err(e) => CrossValidationEnd::Failed(e.to_string()),
            }
        };
        let job = Job::spawn("cross-validation", work, move || repaint())?;
        Ok(CrossValidationRun {
            method,
            started: Instant::now(),
            progress: None,
            cancel,
            progress_rx,
            job,
        })
    }

    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }

    pub fn is_cancelling(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    /// Collects progress; the end once the thread has finished.
    pub fn poll(&mut self) -> Option<CrossValidationEnd> {
        if let Some(p) = self.progress_rx.try_iter().last() {
            self.progress = Some(p);
        }
        Some(match self.job.poll()? {
            Ok(end) => end,
            Err(e) => CrossValidationEnd::Failed(e),
        })
    }
}

impl Drop for CrossValidationRun {
    fn drop(&mut self) {
        // The fold's fit sees the flag at its next progress report; `job` then joins.
        self.cancel();
    }
}

/// Where the map's noise level comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseSource {
    /// RMS of the captures' per-channel spreads (baselines when they have them).
    Measured,
    /// The captures carry no spreads: [`ASSUMED_NOISE_COUNTS`].
    Assumed,
}

impl NoiseSource {
    pub fn describe(self) -> &'static str {
        match self {
            NoiseSource::Measured => "measured in the captures (RMS per-channel spread)",
            NoiseSource::Assumed => "assumed: the captures record no spread",
        }
    }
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

/// The noise the map uses for `captures`.
pub fn map_noise_counts(captures: &CaptureSet) -> (f64, NoiseSource) {
    match evaluation::measured_noise_counts(captures) {
        Some(n) => (n, NoiseSource::Measured),
        None => (ASSUMED_NOISE_COUNTS, NoiseSource::Assumed),
    }
}

/// The map as the screen computes it: derived working volume, [`MAP_CLEARANCE_M`], the
/// captures' noise. Tests call this to compare with what the screen shows.
pub fn compute_cramer_rao(
    model: &ArrayModel,
    captures: &CaptureSet,
    spacing_m: f64,
    model_label: String,
) -> Result<CramerRaoOutcome, String> {
    compute_cramer_rao_until(model, captures, spacing_m, model_label, &|| false)
}

/// [`compute_cramer_rao`] that gives up when `stop` returns true.
fn compute_cramer_rao_until(
    model: &ArrayModel,
    captures: &CaptureSet,
    spacing_m: f64,
    model_label: String,
    stop: &dyn Fn() -> bool,
) -> Result<CramerRaoOutcome, String> {
    let started = Instant::now();
    let (noise_counts, noise) = map_noise_counts(captures);
    let map = evaluation::cramer_rao_map_until(
        model,
        None,
        spacing_m,
        MAP_CLEARANCE_M,
        noise_counts,
        stop,
    )
    .map_err(|e| format!("Cramér–Rao map: {e}"))?
    .ok_or_else(|| "Cramér–Rao map cancelled".to_string())?;
    Ok(CramerRaoOutcome {
        map,
        noise,
        model_label,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Starts [`compute_cramer_rao`] on a thread called `cramer-rao-map`; dropping the job stops
/// it at the next node.
pub fn start_cramer_rao(
    model: ArrayModel,
    captures: CaptureSet,
    spacing_m: f64,
    model_label: String,
    repaint: impl Fn() + Send + 'static,
) -> Result<Job<Result<CramerRaoOutcome, String>>, String> {
    Job::spawn_cancellable(
        "cramer-rao-map",
        move |cancel| {
            let stop = || cancel.load(Ordering::Relaxed);
            compute_cramer_rao_until(&model, &captures, spacing_m, model_label, &stop)
        },
        repaint,
    )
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
    use crate::protocol::Protocol;
    use crate::rig::Rig;
    use crate::simulator::{SimConfig, simulate_session};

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

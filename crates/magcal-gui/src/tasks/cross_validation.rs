//! The leave-one-height-out cross-validation as a task: three refits with progress and
//! cancel. What it hands back ([`CrossValidationOutcome`]) lives with the rest of the
//! validation work in [`crate::validation`].

use std::ops::ControlFlow;
use std::time::{Duration, Instant};

use super::TaskCtx;
use crate::validation::CrossValidationOutcome;
use magcal_core::calibration::{CalibrationInput, FitOptions};
use magcal_core::captures::CaptureSet;
use magcal_core::evaluation::{self, EvaluateOptions, FoldProgress};

/// The leave-one-height-out cross-validation as a task's work: the folds on `input` (the
/// kept fit's input rebuilt from the session, with its exclusions) with the kept fit's
/// `options`, each fold's progress reported; `Ok(None)` once cancelled.
pub fn cross_validate(
    ctx: &TaskCtx<FoldProgress>,
    input: &CalibrationInput,
    captures: &CaptureSet,
    options: &FitOptions,
    data_changed: bool,
) -> anyhow::Result<Option<CrossValidationOutcome>> {
    let started = Instant::now();
    let mut last_wake = Instant::now();
    let mut on_progress = |p: &FoldProgress| {
        // Only the latest report is shown, so dropping some is fine.
        let _ = ctx.report(*p);
        if last_wake.elapsed() > Duration::from_millis(50) {
            ctx.wake();
            last_wake = Instant::now();
        }
        if ctx.is_cancelled() {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    };
    let result = evaluation::cross_validate_input(
        input,
        captures,
        options,
        &EvaluateOptions::for_rig(&input.nominal).with_volume(input.working_volume().0),
        &mut on_progress,
    );
    match result {
        Ok(result) => Ok(Some(CrossValidationOutcome {
            result,
            method: options.method,
            seconds: started.elapsed().as_secs_f64(),
            data_changed,
        })),
        Err(_) if ctx.is_cancelled() => Ok(None),
        Err(e) => Err(anyhow::Error::new(e).context("cross-validation")),
    }
}

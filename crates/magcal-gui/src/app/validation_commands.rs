//! What is derived from the active fit: the before/after evaluation, the leave-one-height-out
//! cross-validation and the Cramér–Rao map. Each runs as a task stamped with the basis it
//! started from, so a result of an earlier fit lands (and shows) as stale.

use anyhow::Context as _;

use super::Workbench;
use crate::results::{Basis, Stamped};
use crate::tasks::cross_validation::cross_validate;
use crate::tasks::{CrossValidationRun, Running, Task};
use crate::validation::{CramerRaoOutcome, CrossValidationOutcome, compute_cramer_rao_until};
use magcal_core::evaluation::{EvaluateOptions, Evaluations};

impl Workbench {
    pub(super) fn start_evaluation(&mut self) {
        let wake = self.wake();
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            s.messages.warn("open a session before evaluating");
            return;
        };
        if active.tasks.evaluation.is_some() {
            return;
        }
        let Some(fit) = &active.results.fit else {
            s.messages.warn("fit the session before evaluating");
            return;
        };
        // The session's rule: the operator's exclusions are left out before and after alike.
        let (before, after) = match active.session.evaluation_models(fit.value.array_model()) {
            Ok(models) => models,
            Err(e) => {
                s.messages.error(format!("cannot evaluate: {e}"));
                return;
            }
        };
        let captures = active.session.effective_captures();
        let options = EvaluateOptions::for_bundle(&active.session.rig, &fit.value.bundle);
        let basis = active.results.basis();
        // Dropping the task (a new fit, another session) stops it at the next capture.
        let work = move |ctx: &crate::tasks::TaskCtx<()>| {
            let stop = || ctx.is_cancelled();
            magcal_core::evaluation::evaluate_sets_until(
                &before, &after, &captures, &options, &stop,
            )
            .context("evaluation")
        };
        match Task::spawn("evaluation", 1, wake, work) {
            Ok(task) => active.tasks.evaluation = Some(Running { task, basis }),
            Err(e) => s.messages.error(format!("{e:#}")),
        }
    }

    pub(super) fn evaluation_finished(
        &mut self,
        result: anyhow::Result<Option<Evaluations>>,
        basis: Basis,
        seconds: f64,
    ) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        match result {
            Ok(Some(e)) => {
                let sets: Vec<String> = e
                    .iter()
                    .map(|e| {
                        let (b, a) = (&e.before.summary, &e.after.summary);
                        format!(
                            "{} {}s: mean 3-D error {:.2} mm before, {:.2} mm after",
                            a.points, e.set, b.mean_position_3d_mm, a.mean_position_3d_mm
                        )
                    })
                    .collect();
                s.messages
                    .info(format!("evaluated in {seconds:.1} s: {}", sets.join("; ")));
                // The session's fit history records what the active fit does on held-out poses.
                let fit_id = active.results.fit.as_ref().and_then(|f| f.value.id);
                // (Not by a window that has the session read-only: it writes nothing.)
                if basis.fit == active.results.basis().fit
                    && active.read_only.is_none()
                    && let (Some(id), Some(held_out)) = (fit_id, &e.held_out)
                    && let Err(err) = active
                        .session
                        .set_fit_held_out_error(id, held_out.after.summary.mean_position_3d_mm)
                {
                    let err = anyhow::Error::new(err);
                    s.messages
                        .warn(format!("the held-out error is not recorded: {err:#}"));
                }
                active.results.evaluation = Some(Stamped { value: e, basis });
            }
            Ok(None) => s.messages.info("evaluation cancelled"),
            Err(e) => s.messages.error(format!("evaluation failed: {e:#}")),
        }
    }

    pub(super) fn start_cross_validation(&mut self) {
        let wake = self.wake();
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            s.messages.warn("open a session before cross-validating");
            return;
        };
        if active.tasks.cross_validation.is_some() {
            return;
        }
        let Some(fit) = &active.results.fit else {
            s.messages
                .warn("fit the session before cross-validating the calibration");
            return;
        };
        let options = fit.value.options.clone();
        let kept_digest = fit.value.bundle.input_digest.clone();
        // The kept fit's input, rebuilt from the session the same way the fit builds it.
        let magcal_core::session::FitInput {
            input, captures, ..
        } = match active.fit_input() {
            Ok(v) => v,
            Err(e) => {
                s.messages.error(format!("cannot cross-validate: {e:#}"));
                return;
            }
        };
        let data_changed = kept_digest != input.digest_hex();
        let basis = active.results.basis();
        let method = options.method;
        let work = move |ctx: &crate::tasks::TaskCtx<_>| {
            cross_validate(ctx, &input, &captures, &options, data_changed)
        };
        match Task::spawn("cross-validation", 64, wake, work) {
            Ok(task) => {
                s.messages.info(format!(
                    "cross-validation started: {method} refits, one per height left out"
                ));
                active.tasks.cross_validation = Some(CrossValidationRun {
                    run: Running { task, basis },
                    method,
                    progress: None,
                });
            }
            Err(e) => s.messages.error(format!("{e:#}")),
        }
    }

    pub(super) fn cancel_cross_validation(&mut self) {
        let s = &mut self.state;
        if let Some(cv) = s
            .session
            .as_ref()
            .and_then(|a| a.tasks.cross_validation.as_ref())
        {
            cv.run.task.cancel();
            s.messages.info("cancelling the cross-validation…");
        }
    }

    pub(super) fn cross_validation_finished(
        &mut self,
        result: anyhow::Result<Option<CrossValidationOutcome>>,
        basis: Basis,
        seconds: f64,
    ) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        match result {
            Ok(Some(outcome)) => {
                let sum = &outcome.result.summary;
                s.messages.info(format!(
                    "cross-validation done in {seconds:.1} s: {} folds, mean 3-D error {:.3} mm on held-out heights",
                    outcome.result.folds.len(),
                    sum.mean_position_3d_mm
                ));
                if outcome.data_changed {
                    s.messages.warn(
                        "the session's captures or exclusions changed since the fit: the cross-validation used the current ones",
                    );
                }
                active.results.cross_validation = Some(Stamped {
                    value: outcome,
                    basis,
                });
            }
            Ok(None) => s
                .messages
                .info(format!("cross-validation cancelled after {seconds:.1} s")),
            Err(e) => s.messages.error(format!("cross-validation failed: {e:#}")),
        }
    }

    pub(super) fn start_cramer_rao(&mut self, spacing_m: f64) {
        let wake = self.wake();
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        if active.tasks.cramer_rao.is_some() {
            return;
        }
        let Some(fit) = &active.results.fit else {
            s.messages
                .warn("fit the session before mapping its Cramér–Rao bound");
            return;
        };
        let model = fit.value.array_model();
        let volume = fit.value.bundle.working_volume(Some(&active.session.rig)).0;
        let label = format!("{} fit", fit.value.method_name());
        let captures = active.session.effective_captures();
        let basis = active.results.basis();
        let work = move |ctx: &crate::tasks::TaskCtx<()>| {
            compute_cramer_rao_until(&model, Some(&volume), &captures, spacing_m, label, &|| {
                ctx.is_cancelled()
            })
        };
        match Task::spawn("cramer-rao-map", 1, wake, work) {
            Ok(task) => active.tasks.cramer_rao = Some(Running { task, basis }),
            Err(e) => s.messages.error(format!("{e:#}")),
        }
    }

    pub(super) fn cramer_rao_finished(
        &mut self,
        result: anyhow::Result<Option<CramerRaoOutcome>>,
        basis: Basis,
    ) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        match result {
            Ok(Some(out)) => {
                let ((median_m, max_m), _) = out.map.median_and_max();
                s.messages.info(format!(
                    "Cramér–Rao map: {} points at {:.0} mm spacing in {:.0} ms; σ3D median {:.4} mm, max {:.4} mm at {:.2} counts noise",
                    out.map.points.len(),
                    out.map.spacing_m * 1e3,
                    out.seconds * 1e3,
                    median_m * 1e3,
                    max_m * 1e3,
                    out.map.noise_counts
                ));
                active.results.cramer_rao = Some(Stamped { value: out, basis });
            }
            Ok(None) => s.messages.info("Cramér–Rao map cancelled"),
            Err(e) => s.messages.error(format!("{e:#}")),
        }
    }
}

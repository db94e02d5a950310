//! The fit: starting and cancelling it, and what its completion changes. A new fit (or an
//! earlier one made active again) becomes the active fit of [`crate::results`]; what was
//! made from the previous one (evaluation, validation, health, exports) is then stale, and the
//! evaluation and Cramér–Rao map of the new one start by themselves.

use std::sync::Arc;

use super::Workbench;
use crate::command::Command;
use crate::results::FitRecord;
use crate::tasks::{FitOutcome, FitRun};

impl Workbench {
    pub(super) fn start_fit(&mut self) {
        // A freehand session has no poses to fit with: its fit is the freehand fit (SPEC §6.2),
        // whichever button or key asked.
        if self
            .state
            .session
            .as_ref()
            .is_some_and(|a| a.session.protocol.is_freehand())
        {
            self.apply_freehand(crate::freehand::FreehandCommand::StartFit);
            return;
        }
        let wake = self.wake();
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            s.messages.warn("open a session before fitting");
            return;
        };
        if active.tasks.fit.is_some() {
            return;
        }
        let input = match active.fit_input_with(s.persisted.settings.offsets_mode()) {
            Ok(input) => input,
            Err(e) => {
                // Said in the Fit screen's status too, not only the log: nothing was fitted.
                let message = format!("cannot fit: {e:#}");
                active.results.fit_summary = Some(message.clone());
                s.messages.error(message);
                return;
            }
        };
        let options = s.persisted.settings.fit_options();
        s.messages.info(format!(
            "fit started: {} on {} poses",
            options.method,
            input.input.poses.len()
        ));
        match FitRun::start(
            input,
            options,
            active.results.basis(),
            wake,
            crate::repaint::FIT_INTERVAL,
        ) {
            Ok(run) => active.tasks.fit = Some(run),
            Err(e) => s.messages.error(format!("{e:#}")),
        }
    }

    pub(super) fn cancel_fit(&mut self) {
        let s = &mut self.state;
        if let Some(run) = s.session.as_ref().and_then(|a| a.tasks.fit.as_ref()) {
            run.task.cancel();
            s.messages.info("cancelling the fit…");
        }
        if let Some(run) = s.session.as_ref().and_then(|a| a.freehand.fit.as_ref()) {
            run.task.cancel();
            s.messages.info("cancelling the freehand fit…");
        }
    }

    pub(super) fn fit_finished(&mut self, run: FitRun, outcome: FitOutcome) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        let seconds = run.task.seconds();
        let method = run.options.method;
        match outcome {
            FitOutcome::Done(result) => {
                let summary = format!(
                    "{method} fit done in {seconds:.1} s: solver misfit {} rms{}",
                    active.display_unit().format(result.rms_counts(), 2),
                    run.ui_frames.describe()
                );
                // A result that would not load back as a bundle (a non-finite number, no
                // fitted sensor) is not a calibration: it does not become the active fit.
                let bundle = match run.fit_input.bundle(&result) {
                    Ok(bundle) => bundle,
                    Err(e) => {
                        let e = anyhow::Error::new(e);
                        s.messages.error(format!("{method} fit unusable: {e:#}"));
                        active.results.fit_summary = Some(format!("{method} fit unusable: {e:#}"));
                        return;
                    }
                };
                s.messages.info(summary.clone());
                // Kept in the session's fits/; made active as the session's rule says (the one
                // `magcal fit` follows), so reopening restores the chosen one.
                let saved = active.session.save_fit_chosen(
                    &bundle,
                    "workbench",
                    magcal_core::fit_choice::Activation::ByRule,
                );
                let (id, choice) = match saved {
                    Ok((record, choice)) => (Some(record.id), Some(choice)),
                    Err(e) => {
                        let e = anyhow::Error::new(e);
                        s.messages
                            .error(format!("the fit is not kept in the session: {e:#}"));
                        (None, None)
                    }
                };
                let record = FitRecord {
                    id,
                    bundle: Arc::new(bundle),
                    result: Some(Arc::new(*result)),
                    input: Some(run.fit_input.input),
                    options: run.options,
                    summary: summary.clone(),
                    restored_history: None,
                };
                // Its curves are kept beside the bundle, so a reopened session draws them.
                if let (Some(id), Some(result)) = (id, &record.result)
                    && let Err(e) = active.session.save_fit_history(id, &result.history)
                {
                    let e = anyhow::Error::new(e);
                    s.messages.warn(format!(
                        "fit {id}'s convergence history is not kept in the session: {e:#}"
                    ));
                }
                if let (Some(id), Some(magcal_core::fit_choice::Choice::Kept { reason })) =
                    (id, &choice)
                {
                    // Kept with its full result: Make active brings it back as it ran.
                    active.results.keep_earlier_fit(record);
                    let line = format!(
                        "Fit {id} ({method}) is kept, {reason}. Fit {} stays active; Make active \
                         in the list below chooses fit {id}. {summary}",
                        active.session.fits().active.unwrap_or_default()
                    );
                    s.messages.warn(line.clone());
                    active.results.fit_summary = Some(line);
                    return;
                }
                active.results.set_fit(record, run.basis);
                // Said on screen: the new fit is the active one, why, and the result screens
                // switch with it.
                active.results.fit_summary = Some(match (id, &choice) {
                    (Some(id), Some(magcal_core::fit_choice::Choice::Active { why })) => format!(
                        "Fit {id} ({method}) is now the active fit ({why}): Error maps, Track, \
                         Health and Export use it. {summary}"
                    ),
                    _ => {
                        format!("This {method} fit is now the active fit (not saved). {summary}")
                    }
                });
                self.new_active_fit();
            }
            FitOutcome::Cancelled => {
                let line = format!(
                    "{method} fit cancelled after {seconds:.1} s; the previous result is kept{}",
                    run.ui_frames.describe()
                );
                s.messages.info(line.clone());
                active.results.fit_summary = Some(line);
            }
            FitOutcome::Failed(e) => {
                s.messages.error(format!("fit failed: {e:#}"));
                active.results.fit_summary = Some(format!("{method} fit failed: {e:#}"));
            }
        }
    }

    /// Makes fit `id` of the session's fit history the active one again (on disk too).
    pub(super) fn activate_fit(&mut self, id: u32) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        if active.tasks.fit.is_some() {
            s.messages
                .warn("a fit is running: cancel it before choosing an earlier one");
            return;
        }
        if let Err(e) = active.session.set_active_fit(id) {
            let e = anyhow::Error::new(e);
            s.messages
                .error(format!("cannot make fit {id} active: {e:#}"));
            return;
        }
        // The Method box shows the active fit's method: the next fit is of the method in use.
        if let Some(method) = active
            .session
            .fits()
            .get(id)
            .and_then(|f| magcal_core::calibration::Method::parse(&f.method))
        {
            s.persisted.settings.fit_method = method;
        }
        // A fit of this window keeps its full result; an older one comes back as its bundle.
        let restored = match active.results.take_earlier_fit(id) {
            Some(record) => {
                let current = active
                    .session
                    .input_digest()
                    .is_ok_and(|d| d == record.bundle.input_digest);
                let summary = record.summary.clone();
                active.results.set_restored_fit(record, current);
                active.results.fit_summary = Some(summary.clone());
                Ok(Some(summary))
            }
            None => active.restore_active_fit(),
        };
        match restored {
            Ok(Some(summary)) => {
                active.results.fit_summary = Some(format!(
                    "Fit {id} is the active fit again: Error maps, Track, Health and Export use \
                     it. {summary}"
                ));
                s.messages.info(format!("active fit again: {summary}"));
                self.new_active_fit();
            }
            Ok(None) => s.messages.warn(format!("there is no fit {id}")),
            Err(e) => s.messages.error(format!("cannot load fit {id}: {e:#}")),
        }
    }

    /// The active fit changed: drop the work made from the previous one and derive what every
    /// fit gets (its evaluation and Cramér–Rao map).
    fn new_active_fit(&mut self) {
        if let Some(active) = &mut self.state.session {
            active.tasks.drop_fit_dependents();
        }
        // A tracker started from the previous fit keeps its label, so the operator sees which.
        self.commands.push(Command::Evaluate);
        self.commands.push(Command::ComputeCramerRao {
            spacing_m: crate::validation::DEFAULT_MAP_SPACING_M,
        });
    }
}

/// Says in the stale notes what the operator changed since the active fit when the exclusions
/// changed ("sensor 12 excluded since fit 3"): the core compares the fit's bundle with the
/// session's exclusions.
pub(super) fn note_fit_changes(active: &mut crate::state::ActiveSession) {
    let changes = match active.results.fit.as_ref().map(|f| &f.value) {
        Some(FitRecord {
            id: Some(id),
            bundle,
            ..
        }) => magcal_core::health::exclusion_changes_since(
            *id,
            bundle,
            active.session.exclusions(),
            &active.session.effective_captures(),
            &active.session.rig,
        ),
        _ => Vec::new(),
    };
    active.results.fit_changes = changes;
}

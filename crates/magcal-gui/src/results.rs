//! What the open session has computed, and whether each piece is still current.
//!
//! Results go stale by stage instead of being cleared by hand:
//!
//! ```text
//! captures + exclusions ──▶ fit ──▶ evaluation, cross-validation, Cramér–Rao map, export
//!            └──────────────────┴──▶ health (reads the captures and the fit)
//! ```
//!
//! Two counters stand for the inputs: `captures` moves on every capture, redo, skip or change
//! of exclusions, `fit` on every new or re-activated fit. Each result is stored with the
//! [`Basis`] (both counters) its task started from; a result whose basis is behind the
//! counters of the stages it reads is stale, and its view says so. Nothing is thrown away:
//! a stale table is still shown, marked, until it is rerun. Everything here belongs to one
//! session ([`crate::state::ActiveSession`]) and goes when it closes.

use std::path::PathBuf;
use std::sync::Arc;

use crate::validation::{CramerRaoOutcome, CrossValidationOutcome};
use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::{CalibrationInput, CalibrationResult, FitOptions};
use magcal_core::evaluation::Evaluations;
use magcal_core::health::HealthReport;
use magcal_core::model::ArrayModel;

/// The state of the inputs a result was computed from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Basis {
    /// Counts changes to the captures and exclusions.
    pub captures: u64,
    /// Counts new and re-activated fits.
    pub fit: u64,
}

/// A result and the basis it was computed from.
#[derive(Debug, Clone)]
pub struct Stamped<T> {
    pub value: T,
    pub basis: Basis,
}

/// The stages whose results can go stale.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Fit,
    Evaluation,
    CrossValidation,
    CramerRao,
    Health,
    Export,
}

/// A calibration of the session: its bundle always (what exports, tracking, evaluation and
/// health use), and the full result when the fit ran in this window (the convergence history
/// and robustness lines; a fit restored from the session's `fits/` has its bundle only).
#[derive(Debug, Clone)]
pub struct FitRecord {
    /// The fit's id in the session's fit history (`fits/`), once saved there.
    pub id: Option<u32>,
    pub bundle: Arc<CalibrationBundle>,
    pub result: Option<Arc<CalibrationResult>>,
    /// What it was fitted on, when known (a fit of this window).
    pub input: Option<CalibrationInput>,
    /// The options it ran with (a restored fit: its method with the default options).
    pub options: FitOptions,
    /// One line about how it ended and how long it took.
    pub summary: String,
    /// The convergence history kept beside a fit restored from the session (`fits/`), so its
    /// curves are drawn again; `None` for a fit of this window (its `result` has it) or one
    /// kept without it.
    pub restored_history: Option<Arc<Vec<magcal_core::calibration::IterationRecord>>>,
}

impl FitRecord {
    /// The calibrated array: the result's model, else the bundle's.
    pub fn array_model(&self) -> ArrayModel {
        match &self.result {
            Some(r) => r.array_model(),
            None => self.bundle.to_array_model(),
        }
    }

    pub fn method_name(&self) -> &str {
        &self.bundle.method
    }

    /// For the health check of `captures`: the fit its fit-based findings are checked
    /// against, with the fit's own poses when it ran in this window (a restored fit has its
    /// bundle only, which carries none), named with its frame either way (the core's rule).
    pub fn health_fit(
        &self,
        captures: &magcal_core::captures::CaptureSet,
        source: &str,
    ) -> magcal_core::health::Fit {
        match (&self.result, &self.input) {
            (Some(r), Some(input)) => magcal_core::health::Fit::from_calibration(
                r,
                input,
                captures,
                self.bundle.frame.as_deref(),
                source,
            ),
            _ => magcal_core::health::Fit::from_bundle(&self.bundle, source),
        }
    }
}

/// A health report and the fit it was checked against (plotted with it, not with a later one).
#[derive(Debug, Clone)]
pub struct HealthRecord {
    pub report: HealthReport,
    pub calibration: Option<Arc<CalibrationResult>>,
    /// The window's name of the fit it was checked against ([`crate::views::health::fit_name`]),
    /// compared with the active fit's: the report's own `fit.source` may say more (the core
    /// adds a bundle's frame), so it is not the thing to compare.
    pub fit_name: Option<String>,
}

/// The results of the open session.
#[derive(Debug, Default)]
pub struct Results {
    now: Basis,
    /// The active fit.
    pub fit: Option<Stamped<FitRecord>>,
    /// Fits of this window that are no longer active, by session fit id, so making one active
    /// again keeps its full result (the session's `fits/` keeps only bundles).
    pub earlier_fits: Vec<FitRecord>,
    /// One line about the last fit attempt (also a cancelled or failed one).
    pub fit_summary: Option<String>,
    pub evaluation: Option<Stamped<Evaluations>>,
    pub cross_validation: Option<Stamped<CrossValidationOutcome>>,
    pub cramer_rao: Option<Stamped<CramerRaoOutcome>>,
    pub health: Option<Stamped<HealthRecord>>,
    /// What the operator changed since the active fit, when it is the exclusions ("sensor 12
    /// excluded since fit 3", [`magcal_core::health::exclusion_changes_since`]): the stale notes say
    /// it. Cleared by a new or re-activated fit.
    pub fit_changes: Vec<String>,
    /// What the export screen wrote, and where.
    pub exported: Vec<Stamped<(String, PathBuf)>>,
}

/// How many earlier fits of this window keep their full result for re-activation.
pub const MAX_EARLIER_FITS: usize = 8;

impl Results {
    /// The basis a task started now works from.
    pub fn basis(&self) -> Basis {
        self.now
    }

    /// The captures or exclusions changed: the fit (and through it everything) is stale.
    pub fn captures_changed(&mut self) {
        self.now.captures += 1;
    }

    /// A new fit becomes the active one, made from the inputs at `basis`.
    pub fn set_fit(&mut self, record: FitRecord, basis: Basis) {
        self.fit_summary = Some(record.summary.clone());
        let captures = basis.captures;
        self.activate(record, captures);
    }

    /// Makes `record` (restored from the session, or an earlier fit) the active fit; `current`
    /// says whether it was fitted on the session's present captures and exclusions.
    pub fn set_restored_fit(&mut self, record: FitRecord, current: bool) {
        // A basis no capture counter reaches marks it made from other captures.
        let captures = if current { self.now.captures } else { u64::MAX };
        self.activate(record, captures);
    }

    fn activate(&mut self, record: FitRecord, captures: u64) {
        self.now.fit += 1;
        self.fit_changes.clear();
        if let Some(previous) = self.fit.take().map(|f| f.value)
            && previous.result.is_some()
        {
            self.earlier_fits
                .retain(|f| f.id != previous.id || f.id.is_none());
            self.earlier_fits.insert(0, previous);
            self.earlier_fits.truncate(MAX_EARLIER_FITS);
        }
        self.fit = Some(Stamped {
            value: record,
            basis: Basis {
                captures,
                fit: self.now.fit,
            },
        });
    }

    /// Keeps `record`, a fit of this window not made active (the session's rule kept it), with
    /// its full result for a later Make active; the active fit and everything made from it
    /// stay as they are.
    pub fn keep_earlier_fit(&mut self, record: FitRecord) {
        self.earlier_fits
            .retain(|f| f.id != record.id || f.id.is_none());
        self.earlier_fits.insert(0, record);
        self.earlier_fits.truncate(MAX_EARLIER_FITS);
    }

    /// Takes this window's earlier fit with session id `id`, if it is kept.
    pub fn take_earlier_fit(&mut self, id: u32) -> Option<FitRecord> {
        let i = self.earlier_fits.iter().position(|f| f.id == Some(id))?;
        Some(self.earlier_fits.remove(i))
    }

    /// Why `stage`'s result is stale (the text its view shows), or `None` while it is current
    /// or there is none.
    pub fn staleness(&self, stage: Stage) -> Option<&'static str> {
        let basis = match stage {
            Stage::Fit => self.fit.as_ref().map(|s| s.basis),
            Stage::Evaluation => self.evaluation.as_ref().map(|s| s.basis),
            Stage::CrossValidation => self.cross_validation.as_ref().map(|s| s.basis),
            Stage::CramerRao => self.cramer_rao.as_ref().map(|s| s.basis),
            Stage::Health => self.health.as_ref().map(|s| s.basis),
            Stage::Export => self.exported.last().map(|s| s.basis),
        }?;
        let after_fit = basis.fit != self.now.fit;
        let after_captures = basis.captures != self.now.captures;
        match stage {
            Stage::Fit => after_captures.then_some(STALE_AFTER_CAPTURES_REFIT),
            Stage::Health if after_fit => Some(STALE_AFTER_FIT),
            Stage::Health => after_captures.then_some(STALE_AFTER_CAPTURES),
            _ => after_fit.then_some(STALE_AFTER_FIT),
        }
    }

    /// [`Self::staleness`], saying what changed when the exclusions did: "stale: sensor 12
    /// excluded since fit 3 — refit".
    pub fn staleness_text(&self, stage: Stage) -> Option<String> {
        let reason = self.staleness(stage)?;
        if self.fit_changes.is_empty() {
            return Some(reason.to_string());
        }
        let changes = self.fit_changes.join("; ");
        Some(match reason {
            STALE_AFTER_CAPTURES_REFIT => format!("stale: {changes} — refit"),
            STALE_AFTER_CAPTURES => format!("stale: {changes} — refit, then check again"),
            other => other.to_string(),
        })
    }

    pub fn is_stale(&self, stage: Stage) -> bool {
        self.staleness(stage).is_some()
    }

    /// The active fit's convergence history: its full result's, or the one kept beside a fit
    /// restored from the session.
    pub fn convergence_history(&self) -> Option<&[magcal_core::calibration::IterationRecord]> {
        let fit = &self.fit.as_ref()?.value;
        match (&fit.result, &fit.restored_history) {
            (Some(r), _) => Some(&r.history),
            (None, Some(h)) => Some(h.as_slice()),
            (None, None) => None,
        }
    }

    /// The active fit's full result (current or not; `None` for a fit restored from disk).
    pub fn calibration(&self) -> Option<&CalibrationResult> {
        self.fit.as_ref().and_then(|f| f.value.result.as_deref())
    }

    pub fn has_fit(&self) -> bool {
        self.fit.is_some()
    }

    /// The evaluation, if it is of the active fit.
    pub fn current_evaluation(&self) -> Option<&Evaluations> {
        current(&self.evaluation, self.now.fit)
    }

    pub fn current_cross_validation(&self) -> Option<&CrossValidationOutcome> {
        current(&self.cross_validation, self.now.fit)
    }

    pub fn current_cramer_rao(&self) -> Option<&CramerRaoOutcome> {
        current(&self.cramer_rao, self.now.fit)
    }

    pub fn health_report(&self) -> Option<&HealthReport> {
        self.health.as_ref().map(|h| &h.value.report)
    }
}

fn current<T>(slot: &Option<Stamped<T>>, fit: u64) -> Option<&T> {
    slot.as_ref()
        .filter(|s| s.basis.fit == fit)
        .map(|s| &s.value)
}

pub const STALE_AFTER_FIT: &str = "stale: made before the latest fit — rerun";
pub const STALE_AFTER_CAPTURES: &str = "stale: made before the latest captures — rerun";
pub const STALE_AFTER_CAPTURES_REFIT: &str =
    "stale: the captures or exclusions changed since this fit — refit";

#[cfg(test)]
mod tests {
    use super::*;
    use magcal_core::calibration::Method;

    fn record(id: u32) -> (FitRecord, HealthReport) {
        use magcal_core::calibration::test_support::{perturbed_truth, synthetic_captures};
        let rig = magcal_core::rig::Rig::default_rig();
        let truth = perturbed_truth(&rig, 1);
        let captures = synthetic_captures(&rig, &truth, 1.5, 0.5e-3, 1);
        let input = CalibrationInput::from_captures(&rig, &captures).unwrap();
        let options = FitOptions::with_method(Method::Joint);
        let result = magcal_core::calibration::calibrate(&input, &options, &mut |_| {
            std::ops::ControlFlow::Continue(())
        })
        .unwrap();
        let report = magcal_core::health::assess(
            &rig,
            &captures,
            None,
            &magcal_core::health::Thresholds::default(),
        )
        .unwrap();
        let record = FitRecord {
            id: Some(id),
            bundle: Arc::new(CalibrationBundle::from_result(&result, &input).unwrap()),
            result: Some(Arc::new(result)),
            input: Some(input),
            options,
            summary: format!("fit {id}"),
            restored_history: None,
        };
        (record, report)
    }

    fn stamped<T>(value: T, basis: Basis) -> Option<Stamped<T>> {
        Some(Stamped { value, basis })
    }

    #[test]
    fn results_go_stale_by_stage() {
        let mut r = Results::default();
        assert_eq!(r.staleness(Stage::Fit), None, "nothing, so nothing stale");
        let (fit, report) = record(1);
        r.set_fit(fit.clone(), r.basis());
        assert_eq!(r.staleness(Stage::Fit), None);
        let after_fit = r.basis();
        r.exported = vec![Stamped {
            value: ("bundle".into(), PathBuf::from("b.toml")),
            basis: after_fit,
        }];
        r.health = stamped(
            HealthRecord {
                report,
                calibration: fit.result.clone(),
                fit_name: Some("fit 1 (joint)".into()),
            },
            after_fit,
        );
        assert_eq!(r.staleness(Stage::Export), None);
        assert_eq!(r.staleness(Stage::Health), None);

        // New captures: the fit and the health check are stale; the export is of the fit.
        r.captures_changed();
        assert_eq!(r.staleness(Stage::Fit), Some(STALE_AFTER_CAPTURES_REFIT));
        assert_eq!(r.staleness(Stage::Health), Some(STALE_AFTER_CAPTURES));
        assert_eq!(r.staleness(Stage::Export), None);

        // A new fit: everything made from the previous one is stale; the previous one is
        // kept (with its full result) for re-activation.
        let second = FitRecord {
            id: Some(2),
            ..fit.clone()
        };
        r.set_fit(second, r.basis());
        assert_eq!(r.staleness(Stage::Fit), None);
        assert_eq!(r.staleness(Stage::Health), Some(STALE_AFTER_FIT));
        assert_eq!(r.staleness(Stage::Export), Some(STALE_AFTER_FIT));
        assert_eq!(r.earlier_fits.len(), 1);

        // Re-activating the earlier fit is a change of fit too; it was made before the new
        // captures.
        r.exported[0].basis = r.basis();
        let earlier = r.take_earlier_fit(1).unwrap();
        assert!(earlier.result.is_some());
        r.set_restored_fit(earlier, false);
        assert_eq!(r.staleness(Stage::Export), Some(STALE_AFTER_FIT));
        assert_eq!(r.staleness(Stage::Fit), Some(STALE_AFTER_CAPTURES_REFIT));
        assert_eq!(r.earlier_fits.len(), 1, "fit 2 is kept in its place");
        assert!(r.take_earlier_fit(7).is_none());
        // A fit restored from disk whose input digest matches the session's is current.
        let restored = FitRecord {
            result: None,
            ..fit
        };
        r.set_restored_fit(restored, true);
        assert_eq!(r.staleness(Stage::Fit), None);
        assert!(r.calibration().is_none() && r.has_fit());
    }
}

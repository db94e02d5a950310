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
//! session ([`crate::gui::state::ActiveSession`]) and goes when it closes.

use std::path::PathBuf;
use std::sync::Arc;

use crate::calibration::{CalibrationInput, CalibrationResult, FitOptions};
use crate::evaluation::Evaluations;
use crate::gui::validation::{CramerRaoOutcome, CrossValidationOutcome};
use crate::health::HealthReport;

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

/// A finished calibration and what it was made from (the bundle records the input).
#[derive(Debug, Clone)]
pub struct FitRecord {
    pub result: Arc<CalibrationResult>,
    pub input: CalibrationInput,
    pub options: FitOptions,
    /// One line about how it ended and how long it took.
    pub summary: String,
}

/// A health report and the fit it was checked against (plotted with it, not with a later one).
#[derive(Debug, Clone)]
pub struct HealthRecord {
    pub report: HealthReport,
    pub calibration: Option<Arc<CalibrationResult>>,
}

/// The results of the open session.
#[derive(Debug, Default)]
pub struct Results {
    now: Basis,
    /// The active fit.
    pub fit: Option<Stamped<FitRecord>>,
    /// Earlier fits of this session, newest first; any can be made active again.
    pub earlier_fits: Vec<Stamped<FitRecord>>,
    /// One line about the last fit attempt (also a cancelled or failed one).
    pub fit_summary: Option<String>,
    pub evaluation: Option<Stamped<Evaluations>>,
    pub cross_validation: Option<Stamped<CrossValidationOutcome>>,
    pub cramer_rao: Option<Stamped<CramerRaoOutcome>>,
    pub health: Option<Stamped<HealthRecord>>,
    /// What the export screen wrote, and where.
    pub exported: Vec<Stamped<(String, PathBuf)>>,
}

/// How many earlier fits are kept for re-activation.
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

    /// A new fit becomes the active one; the previous one is kept as an earlier fit.
    pub fn set_fit(&mut self, record: FitRecord, basis: Basis) {
        self.now.fit += 1;
        if let Some(previous) = self.fit.take() {
            self.earlier_fits.insert(0, previous);
            self.earlier_fits.truncate(MAX_EARLIER_FITS);
        }
        self.fit_summary = Some(record.summary.clone());
        self.fit = Some(Stamped {
            value: record,
            basis: Basis {
                fit: self.now.fit,
                ..basis
            },
        });
    }

    /// Makes earlier fit `index` the active one again (results of the other one go stale).
    pub fn activate_earlier_fit(&mut self, index: usize) -> Option<&FitRecord> {
        if index >= self.earlier_fits.len() {
            return None;
        }
        let mut chosen = self.earlier_fits.remove(index);
        self.now.fit += 1;
        chosen.basis.fit = self.now.fit;
        if let Some(previous) = self.fit.take() {
            self.earlier_fits.insert(0, previous);
        }
        self.fit = Some(chosen);
        self.fit.as_ref().map(|f| &f.value)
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

    pub fn is_stale(&self, stage: Stage) -> bool {
        self.staleness(stage).is_some()
    }

    /// The active calibration, current or not.
    pub fn calibration(&self) -> Option<&CalibrationResult> {
        self.fit.as_ref().map(|f| f.value.result.as_ref())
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
    use crate::calibration::Method;

    fn record() -> (FitRecord, HealthReport) {
        use crate::calibration::test_support::{perturbed_truth, synthetic_captures};
        let rig = crate::rig::Rig::default_rig();
        let truth = perturbed_truth(&rig, 1);
        let captures = synthetic_captures(&rig, &truth, 1.5, 0.5e-3, 1);
        let input = CalibrationInput::from_captures(&rig, &captures).unwrap();
        let options = FitOptions::with_method(Method::Joint);
        let result = crate::calibration::calibrate(&input, &options, &mut |_| {
            std::ops::ControlFlow::Continue(())
        })
        .unwrap();
        let report =
            crate::health::assess(&rig, &captures, None, &crate::health::Thresholds::default())
                .unwrap();
        let record = FitRecord {
            result: Arc::new(result),
            input,
            options,
            summary: "joint".into(),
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
        let (fit, report) = record();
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
                calibration: Some(Arc::clone(&fit.result)),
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

        // A new fit: everything made from the previous one is stale.
        r.set_fit(fit.clone(), r.basis());
        assert_eq!(r.staleness(Stage::Fit), None);
        assert_eq!(r.staleness(Stage::Health), Some(STALE_AFTER_FIT));
        assert_eq!(r.staleness(Stage::Export), Some(STALE_AFTER_FIT));
        assert_eq!(r.earlier_fits.len(), 1);

        // Re-activating the earlier fit is a change of fit too, and the current fit is kept.
        r.exported[0].basis = r.basis();
        assert!(r.activate_earlier_fit(0).is_some());
        assert_eq!(r.staleness(Stage::Export), Some(STALE_AFTER_FIT));
        assert_eq!(r.earlier_fits.len(), 1);
        // The re-activated fit was made before the new captures.
        assert_eq!(r.staleness(Stage::Fit), Some(STALE_AFTER_CAPTURES_REFIT));
        assert!(r.activate_earlier_fit(5).is_none());
    }
}

//! Which fit of a session becomes the active one (SPEC §13.1): the one rule the workbench and
//! `magcal fit` share. A new fit becomes active when the operator says so, when there is no
//! active fit, when the active fit was made on other input (another input digest: other
//! captures or exclusions, so the figures are not comparable and the new fit is of the files
//! as they are), or when it is not worse than the active fit on the same input: its misfit
//! at most [`MISFIT_MARGIN`] above the active fit's, and, when both fits have a held-out
//! error on record, that at most [`HELD_OUT_MARGIN`] above. Otherwise it is kept in the
//! history, not active, with the reason ("not made active: worse than fit 3 by …").
//!
//! A fit's held-out error is known only once it has been evaluated (after the fit, as the
//! evaluation of the active fit); a fit that has just finished has none, so the rule then
//! compares the misfit alone and says so.

use crate::display_unit::DisplayUnit;

/// How much larger (relative) a new fit's misfit may be than the active fit's on the same
/// input and still be "not worse": 1 %. A refit of the same input by the same method lands
/// within it (solver noise); another method that fits the same readings visibly worse does
/// not.
pub const MISFIT_MARGIN: f64 = 0.01;

/// How much larger (relative) a new fit's held-out error may be than the active fit's, when
/// both are known: 5 % (the held-out error is a mean over a few test captures, noisier than
/// the misfit over every reading).
pub const HELD_OUT_MARGIN: f64 = 0.05;

/// Who decides whether a new fit becomes active.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Activation {
    /// The rule of this module.
    #[default]
    ByRule,
    /// The operator said so (the workbench's Make active, `magcal fit --make-active`).
    Operator,
}

/// What the rule decided for a new fit.
#[derive(Debug, Clone, PartialEq)]
pub enum Choice {
    /// It becomes the active fit; `why` says on what grounds (one clause, for messages).
    Active { why: String },
    /// It is kept in the history but not made active; `reason` is the line kept with it
    /// ("not made active: worse than fit 3 by …").
    Kept { reason: String },
}

impl Choice {
    pub fn is_active(&self) -> bool {
        matches!(self, Choice::Active { .. })
    }
}

/// What the rule compares of a fit (a kept fit's record,
/// [`crate::fit_history::FitRecord::figures`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Figures<'a> {
    pub id: u32,
    pub input_digest: &'a str,
    pub rms_counts: f64,
    pub held_out_error_mm: Option<f64>,
}

/// The rule: whether `new` becomes active over `active` (the session's active fit, if any),
/// misfits said in `unit`.
pub fn choose(
    new: Figures<'_>,
    active: Option<Figures<'_>>,
    activation: Activation,
    unit: DisplayUnit,
) -> Choice {
    if activation == Activation::Operator {
        return Choice::Active {
            why: "made active by the operator".into(),
        };
    }
    let Some(active) = active else {
        return Choice::Active {
            why: "the session had no active fit".into(),
        };
    };
    if active.input_digest != new.input_digest {
        return Choice::Active {
            why: format!(
                "the active fit {} was made on other captures or exclusions",
                active.id
            ),
        };
    }
    let misfit_limit = active.rms_counts * (1.0 + MISFIT_MARGIN);
    // A non-finite new misfit is never "not worse" (against a finite one).
    let worse = !new.rms_counts.is_finite() || new.rms_counts > misfit_limit;
    if worse && active.rms_counts.is_finite() {
        return Choice::Kept {
            reason: format!(
                "not made active: worse than fit {} by {:.1} % in misfit ({} against {} rms; \
                 the margin is {:.0} %)",
                active.id,
                (new.rms_counts / active.rms_counts - 1.0) * 100.0,
                unit.format(new.rms_counts, 3),
                unit.format(active.rms_counts, 3),
                MISFIT_MARGIN * 100.0
            ),
        };
    }
    match (new.held_out_error_mm, active.held_out_error_mm) {
        (Some(new_mm), Some(active_mm)) => {
            if new_mm > active_mm * (1.0 + HELD_OUT_MARGIN) {
                return Choice::Kept {
                    reason: format!(
                        "not made active: worse than fit {} by {:.3} mm in held-out error \
                         ({new_mm:.3} against {active_mm:.3} mm; the margin is {:.0} %)",
                        active.id,
                        new_mm - active_mm,
                        HELD_OUT_MARGIN * 100.0
                    ),
                };
            }
            Choice::Active {
                why: format!(
                    "not worse than fit {} in misfit and held-out error on the same input",
                    active.id
                ),
            }
        }
        _ => Choice::Active {
            why: format!(
                "not worse than fit {} in misfit on the same input (held-out error not \
                 compared: {})",
                active.id,
                if new.held_out_error_mm.is_none() {
                    "a new fit's is known once it is evaluated"
                } else {
                    "the active fit is not evaluated"
                }
            ),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(id: u32, digest: &str, rms: f64, held_out: Option<f64>) -> Figures<'_> {
        Figures {
            id,
            input_digest: digest,
            rms_counts: rms,
            held_out_error_mm: held_out,
        }
    }

    const UNIT: DisplayUnit = DisplayUnit::Counts;

    #[test]
    fn a_worse_fit_on_the_same_input_is_kept_not_made_active() {
        let active = record(3, "aa", 0.160, Some(1.0));
        let worse = record(4, "aa", 0.180, None);
        match choose(worse, Some(active), Activation::ByRule, UNIT) {
            Choice::Kept { reason } => {
                assert!(reason.starts_with("not made active: worse than fit 3 by 12.5 %"));
                assert!(
                    reason.contains("0.180") && reason.contains("0.160"),
                    "{reason}"
                );
            }
            other => panic!("{other:?}"),
        }
        // The operator decides otherwise.
        assert!(choose(worse, Some(active), Activation::Operator, UNIT).is_active());
        // Within the margin: not worse.
        let close = record(4, "aa", 0.160 * (1.0 + MISFIT_MARGIN * 0.9), None);
        match choose(close, Some(active), Activation::ByRule, UNIT) {
            Choice::Active { why } => assert!(why.contains("held-out error not compared"), "{why}"),
            other => panic!("{other:?}"),
        }
        // A NaN misfit is never better.
        assert!(
            !choose(
                record(4, "aa", f64::NAN, None),
                Some(active),
                Activation::ByRule,
                UNIT
            )
            .is_active()
        );
    }

    #[test]
    fn held_out_error_counts_when_both_are_known() {
        let active = record(1, "aa", 0.160, Some(1.00));
        let worse = record(2, "aa", 0.150, Some(1.20));
        match choose(worse, Some(active), Activation::ByRule, UNIT) {
            Choice::Kept { reason } => {
                assert!(reason.contains("by 0.200 mm in held-out error"), "{reason}")
            }
            other => panic!("{other:?}"),
        }
        let better = record(2, "aa", 0.150, Some(1.04));
        assert!(choose(better, Some(active), Activation::ByRule, UNIT).is_active());
    }

    #[test]
    fn a_fit_of_other_input_or_the_first_fit_becomes_active() {
        let active = record(1, "aa", 0.100, None);
        let other_input = record(2, "bb", 0.500, None);
        match choose(other_input, Some(active), Activation::ByRule, UNIT) {
            Choice::Active { why } => assert!(why.contains("other captures or exclusions")),
            other => panic!("{other:?}"),
        }
        assert!(choose(other_input, None, Activation::ByRule, UNIT).is_active());
    }
}

//! The capture check as the workbench runs it (SPEC §5.1): the core's
//! [`magcal_core::capture_check::CaptureChecker`] (the same one `magcal record --session` uses) on the
//! stability window's mean, for the current step, at most every [`CHECK_INTERVAL`] so that
//! locating never holds up a frame. Auto-capture waits while the check says the frames are not
//! the step's; a capture by hand is refused then; "Capture anyway" files it and the session
//! notes that it was taken against the check.

use std::time::{Duration, Instant};

use crate::acquire::Acquisition;
use magcal_core::capture_check::{CaptureChecker, CheckResult, PoseTolerance, Reading, Verdict};
use magcal_core::session::Session;

/// At most this often a check runs on the UI thread (one warm locate, and a cold one when
/// the warm fix does not explain the frames).
pub const CHECK_INTERVAL: Duration = Duration::from_millis(250);

/// One check of the current step.
#[derive(Debug, Clone)]
pub struct StepCheck {
    pub step: usize,
    pub result: CheckResult,
    pub at: Instant,
    /// The signal was still over the window checked (a moving magnet's check is only shown).
    pub still: bool,
}

/// The check state of the open session (part of [`crate::state::ActiveSession`]).
#[derive(Debug, Default)]
pub struct LiveCheck {
    checker: Option<CaptureChecker>,
    /// What the checker was built for: the session's active fit and the tolerance.
    built_for: Option<(Option<u32>, PoseTolerance)>,
    /// Why no checker could be built (shown instead of a check).
    pub unavailable: Option<String>,
    pub latest: Option<StepCheck>,
    /// The step the operator chose to capture anyway, with what the check said then; cleared
    /// once that capture is filed or the step changes.
    pub accepted: Option<(usize, String)>,
    /// Frames in the window may predate the magnet's last move until this instant.
    pub settle_until: Option<Instant>,
    /// The step whose auto-capture wait was logged (once per step).
    pub waiting_logged: Option<usize>,
}

impl LiveCheck {
    /// The latest check of `step`, if any.
    pub fn for_step(&self, step: usize) -> Option<&StepCheck> {
        self.latest.as_ref().filter(|c| c.step == step)
    }

    /// What holds `step`'s capture back: its latest check's mismatch, unless the operator
    /// chose to capture anyway.
    pub fn blocking(&self, step: usize) -> Option<&str> {
        if self.accepted.as_ref().is_some_and(|(s, _)| *s == step) {
            return None;
        }
        self.for_step(step)
            .filter(|c| c.result.verdict.is_mismatch())
            .map(|c| c.result.verdict.message())
    }

    /// Whether `step` is to be captured although the check said it does not match.
    pub fn is_accepted(&self, step: usize) -> bool {
        self.accepted.as_ref().is_some_and(|(s, _)| *s == step)
    }

    /// The step changed or the magnet moved: earlier checks and choices no longer hold.
    pub fn moved(&mut self, settle_until: Instant) {
        self.latest = None;
        self.accepted = None;
        self.waiting_logged = None;
        self.settle_until = Some(settle_until);
    }

    /// Checks the frames of the stability window against `step` of `session` when the latest
    /// check of that step is older than [`CHECK_INTERVAL`], or was not taken while still when
    /// `need_still` (auto-capture is about to start). Nothing while frames may predate a move
    /// or before the window is full.
    pub fn update(
        &mut self,
        session: &Session,
        acq: &mut Acquisition,
        step: usize,
        tolerance: PoseTolerance,
        now: Instant,
        need_still: bool,
    ) {
        if let Some(until) = self.settle_until {
            if now < until {
                return;
            }
            // Frames drained since the move may have been sent before it: start the window
            // again from frames that are surely after it.
            self.settle_until = None;
            acq.stability.reset();
            return;
        }
        let still = acq.stability().still;
        if let Some(latest) = self.for_step(step) {
            let fresh = now.duration_since(latest.at) < CHECK_INTERVAL;
            if fresh && (latest.still || !need_still) {
                return;
            }
        }
        let Some(mean) = acq.stability.window_mean() else {
            return;
        };
        let fit = session.fits().active().map(|r| r.id);
        if self.built_for != Some((fit, tolerance)) {
            self.built_for = Some((fit, tolerance));
            match CaptureChecker::for_session(session, tolerance) {
                Ok(c) => {
                    self.checker = Some(c);
                    self.unavailable = None;
                }
                Err(e) => {
                    self.checker = None;
                    self.unavailable = Some(format!("captures are not checked: {e}"));
                }
            }
        }
        let Some(checker) = &mut self.checker else {
            return;
        };
        let noise: Vec<f64> = (0..mean.len())
            .map(|c| acq.stability.channel_noise(c))
            .collect();
        let reading = Reading {
            mean_counts: &mean,
            std_counts: Some(&noise),
            frames: acq.stability.config().window_frames as u32,
        };
        let result = checker.check_session_step(session, step, &reading);
        self.latest = Some(StepCheck {
            step,
            result,
            at: now,
            still,
        });
    }
}

/// The line the capture panel shows for a check: its words and whether it holds the capture.
pub fn describe(check: &StepCheck, auto_capture: bool) -> (String, bool) {
    match &check.result.verdict {
        Verdict::Matches(m) => (format!("● {m}"), false),
        Verdict::NotChecked(m) => (m.clone(), false),
        Verdict::Mismatch(m) => {
            let waits = if auto_capture {
                "Auto-capture waits: "
            } else {
                ""
            };
            (format!("▲ {waits}{m}"), true)
        }
    }
}

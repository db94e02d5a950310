//! The protocol: moving between steps, capturing, skipping, and auto-capture (which belongs
//! to the open session and starts off whenever a session is opened).

use std::time::Instant;

use super::{AUTO_ARM_CHANGE_COUNTS, AUTO_ARM_NOISE_SIGMAS, SETTLE_AFTER_MOVE, Workbench};
use crate::acquire::CaptureRun;
use crate::settings::SourceChoice;
use crate::state::{ActiveSession, UnsavedCapture};
use crate::ui_command::UiCommand;
use crate::views::live::link_text;
use magcal_core::acquisition::source::SourceRequest;
use magcal_core::captures::Capture;
use magcal_core::session::StepState;

impl Workbench {
    /// Makes `step` current; with the simulator the virtual magnet moves there.
    pub(super) fn goto_step(&mut self, step: usize) {
        let Some(active) = &mut self.state.session else {
            return;
        };
        let Some(pose) = active.session.protocol.steps.get(step).map(|s| s.pose) else {
            return;
        };
        active.current_step = step;
        // Checks and a "Capture anyway" were for the step and the magnet as they were.
        active
            .capture_check
            .moved(Instant::now() + SETTLE_AFTER_MOVE);
        self.state.scroll_to_current = true;
        if let Some(acq) = &mut self.state.source {
            if matches!(acq.choice, SourceChoice::Simulator { .. }) {
                acq.request(SourceRequest::PlaceMagnet(pose));
                self.last_move_at = Some(Instant::now());
            }
            acq.stability.reset();
        }
    }

    pub(super) fn previous_step(&mut self) {
        if let Some(i) = self.state.session.as_ref().map(|a| a.current_step) {
            self.goto_step(i.saturating_sub(1));
        }
    }

    /// Marks the current step skipped (if pending) and goes to the next pending one.
    pub(super) fn skip_step(&mut self) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        let i = active.current_step;
        if active.step_states.get(i) == Some(&StepState::Pending) {
            if let Err(e) = active.session.skip_step(i) {
                let e = anyhow::Error::new(e);
                s.messages.error(format!("cannot record the skip: {e:#}"));
                return;
            }
            active.refresh();
        }
        let next = next_pending_after(active, i)
            .unwrap_or((i + 1).min(active.step_count().saturating_sub(1)));
        self.goto_step(next);
    }

    pub(super) fn start_capture(&mut self) {
        // A capture whose save failed is saved first (the operator asked to capture again).
        if self
            .state
            .session
            .as_ref()
            .is_some_and(|a| a.unsaved.is_some())
        {
            self.retry_unsaved();
            return;
        }
        let tolerance = self.state.persisted.settings.pose_tolerance();
        // The button the refusal names, as the table draws it.
        let anyway = UiCommand::CaptureAnyway.text(&self.state);
        let (Some(active), Some(acq)) = (&mut self.state.session, &mut self.state.source) else {
            self.state
                .messages
                .warn("open a session and connect a frame source before capturing");
            return;
        };
        if acq.run.is_some() {
            return;
        }
        if let Some(why) = &active.read_only {
            let line = format!("not capturing: this window has the session read-only ({why})");
            self.state.messages.warn(line);
            return;
        }
        if active.session.needs_repair() {
            self.state.messages.warn(
                "not capturing: the session has a torn or damaged line; repair it first (Repair, above)",
            );
            return;
        }
        let link = acq.link_state(Instant::now());
        if !link.can_capture() {
            self.state.messages.warn(format!(
                "not capturing: the link is {} (no frames arriving)",
                link_text(&link)
            ));
            return;
        }
        let i = active.current_step;
        // A freehand step keeps its frames by the recorder's rule, not a pose's capture.
        if active.session.protocol.steps.get(i).map(|s| s.kind)
            == Some(magcal_core::protocol::StepKind::Freehand)
        {
            self.start_freehand(i);
            return;
        }
        // The frames must be the step's (SPEC §5.1), unless the operator said otherwise.
        if !active.capture_check.is_accepted(i) {
            active
                .capture_check
                .update(&active.session, acq, i, tolerance, Instant::now(), true);
            if let Some(why) = active.capture_check.blocking(i) {
                let line = format!("not capturing step {}: {why} ({anyway} files it)", i + 1);
                self.state.messages.warn(line);
                return;
            }
        }
        let Some(step) = active.session.protocol.steps.get(i) else {
            return;
        };
        let settle_until = self
            .last_move_at
            .map(|t| t + SETTLE_AFTER_MOVE)
            .unwrap_or_else(Instant::now);
        acq.run = Some(CaptureRun::new(
            Some(i),
            step.kind,
            step.pose,
            step.frames,
            active.session.rig.sensor_count(),
            settle_until,
        ));
    }

    /// Captures the current step although the check says its frames are not the step's; the
    /// session notes it once the capture is filed.
    pub(super) fn capture_anyway(&mut self) {
        let Some(active) = &mut self.state.session else {
            return;
        };
        let i = active.current_step;
        if let Some(message) = active.capture_check.blocking(i).map(str::to_string) {
            self.state.messages.warn(format!(
                "capturing step {} anyway, against the check: {message}",
                i + 1
            ));
            active.capture_check.accepted = Some((i, message));
        }
        self.start_capture();
    }

    /// Runs the capture check of the current step when its last one is old (see
    /// [`crate::capture_check::LiveCheck::update`]); `need_still`: auto-capture is about to
    /// start and needs a check of still frames.
    fn update_capture_check(&mut self, need_still: bool) {
        let tolerance = self.state.persisted.settings.pose_tolerance();
        let (Some(active), Some(acq)) = (&mut self.state.session, &mut self.state.source) else {
            return;
        };
        if acq.run.is_some() {
            return;
        }
        let step = active.current_step;
        active.capture_check.update(
            &active.session,
            acq,
            step,
            tolerance,
            Instant::now(),
            need_still,
        );
    }

    pub(super) fn cancel_capture(&mut self) {
        let s = &mut self.state;
        if let Some(acq) = &mut s.source
            && acq.run.take().is_some()
        {
            s.messages.info("capture cancelled; nothing saved");
        }
    }

    pub(super) fn set_auto_capture(&mut self, on: bool) {
        match &mut self.state.session {
            Some(active) => {
                active.auto_capture.on = on;
                active.auto_capture.armed = false;
            }
            None => self
                .state
                .messages
                .warn("open a session before turning auto-capture on"),
        }
    }

    /// A capture finished: save it into the session and move on to the next pending step.
    pub(super) fn capture_done(&mut self, run: CaptureRun) {
        let capture = match run.capture.finish() {
            Ok(c) => c,
            Err(e) => {
                let e = anyhow::Error::new(e);
                self.state.messages.error(format!("capture failed: {e:#}"));
                return;
            }
        };
        self.save_capture(run.step, capture, run.frames_done());
    }

    /// Saves again the capture whose save failed (Retry, or the next capture).
    pub(super) fn retry_unsaved(&mut self) {
        let Some(unsaved) = self.state.session.as_mut().and_then(|a| a.unsaved.take()) else {
            return;
        };
        self.save_capture(unsaved.step, unsaved.capture, unsaved.frames);
    }

    /// Saves a finished capture into the session and moves on to the next pending step. When
    /// the save fails (the session undid the append), the capture stays in memory to retry.
    fn save_capture(&mut self, step: Option<usize>, capture: Capture, frames: u32) {
        let Some(active) = &mut self.state.session else {
            self.state
                .messages
                .warn("a capture finished but no session is open; it was not saved");
            return;
        };
        let mean = capture.mean_counts.clone();
        let is_baseline = capture.kind == magcal_core::protocol::StepKind::Baseline;
        let row = match active.session.append_capture(step, capture.clone()) {
            Ok(row) => row,
            Err(e) => {
                let reason = if e.is_disk_full() {
                    format!(
                        "disk full: capture kept, not yet saved ({:#})",
                        anyhow::Error::new(e)
                    )
                } else {
                    format!("capture kept, not yet saved: {:#}", anyhow::Error::new(e))
                };
                self.state.messages.error(reason.clone());
                // Said once, by the strip that offers Retry (the log keeps the line).
                self.state.messages.banner = None;
                active.unsaved = Some(UnsavedCapture {
                    step,
                    capture,
                    frames,
                    reason,
                });
                // Not again by itself: the operator retries once there is room.
                active.auto_capture.armed = false;
                return;
            }
        };
        active.unsaved = None;
        // Taken against the check: the session says so (capture_checks.csv).
        if let (Some(i), Some((accepted, message))) = (step, active.capture_check.accepted.take())
            && accepted == i
        {
            match active.session.note_capture_override(row, i, &message) {
                Ok(()) => self.state.messages.warn(format!(
                    "step {} was filed against the capture check (noted in {})",
                    i + 1,
                    active
                        .session
                        .dir()
                        .join(magcal_core::session::CAPTURE_CHECKS_FILE)
                        .display()
                )),
                Err(e) => self.state.messages.error(format!(
                    "step {} was filed against the capture check, but the note failed: {:#}",
                    i + 1,
                    anyhow::Error::new(e)
                )),
            }
        }
        active.refresh();
        // A new or redone capture: the fits (and what was made from them) are stale.
        active.results.captures_changed();
        let label = step
            .and_then(|i| active.session.protocol.steps.get(i))
            .map(|s| s.label.clone())
            .unwrap_or_else(|| "extra capture".into());
        let m = &mut self.state.messages;
        m.info(format!(
            "captured {label}: {frames} frames, saved as row {} of {}",
            row + 1,
            active
                .session
                .dir()
                .join(magcal_core::session::CAPTURES_FILE)
                .display()
        ));
        if let Some(flags) = step.and_then(|i| active.flags.get(i)) {
            for f in flags {
                m.warn(format!("{label}: {}", f.message()));
            }
        }
        let baseline = active.baseline_counts();
        let next = step
            .and_then(|i| next_pending_after(active, i))
            .or_else(|| active.session.next_missing_step());
        active.auto_capture.armed = false;
        if let Some(acq) = &mut self.state.source {
            acq.baseline_counts = baseline;
            // Every baseline so far, pooled: a short one alone is a poor noise figure.
            if is_baseline
                && let Some(noise) = active.session.effective_captures().baseline_noise_counts()
            {
                acq.set_channel_noise(noise);
            }
        }
        self.last_capture_mean = Some(mean);
        match next {
            Some(n) => self.goto_step(n),
            None => self.state.messages.info(format!(
                "every step is captured or skipped: run the fit ({})",
                UiCommand::Show(crate::settings::View::Fit).keys_text()
            )),
        }
    }

    /// Starts a capture by itself when the session has auto-capture on and the signal
    /// changed since the last capture and is stable.
    pub(super) fn auto_capture(&mut self) {
        // The check runs (at its pace) whether or not auto-capture is on: the panel shows it.
        self.update_capture_check(false);
        let (Some(active), Some(acq)) = (&mut self.state.session, &self.state.source) else {
            return;
        };
        if !active.auto_capture.on || acq.run.is_some() || active.unsaved.is_some() {
            return;
        }
        if active.step_states.get(active.current_step) != Some(&StepState::Pending) {
            return;
        }
        if self
            .last_move_at
            .is_some_and(|t| t.elapsed() < SETTLE_AFTER_MOVE)
        {
            return;
        }
        if !active.auto_capture.armed {
            active.auto_capture.armed = match &self.last_capture_mean {
                None => true,
                Some(last) => acq
                    .stability
                    .moved_from(last, AUTO_ARM_CHANGE_COUNTS, AUTO_ARM_NOISE_SIGMAS)
                    .unwrap_or(false),
            };
        }
        if active.auto_capture.armed && acq.stability().still {
            let step = active.current_step;
            // Waits while the check says the frames are not the step's (the panel says why).
            self.update_capture_check(true);
            let Some(active) = &mut self.state.session else {
                return;
            };
            if let Some(why) = active.capture_check.blocking(step) {
                if active.capture_check.waiting_logged != Some(step) {
                    let line = format!("auto-capture waits at step {}: {why}", step + 1);
                    active.capture_check.waiting_logged = Some(step);
                    self.state.messages.warn(line);
                }
                return;
            }
            self.start_capture();
        }
    }
}

/// The first pending step after `i`, wrapping around to the start.
fn next_pending_after(active: &ActiveSession, i: usize) -> Option<usize> {
    let n = active.step_count();
    (1..=n)
        .map(|k| (i + k) % n)
        .find(|&j| active.step_states.get(j) == Some(&StepState::Pending))
}

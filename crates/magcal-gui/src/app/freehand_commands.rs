//! Freehand (SPEC §5.2, §5.3, §6.2): recording a freehand step from the frame source (each
//! kept capture filed as it is kept, so a crash loses at most the one in progress), its
//! coverage, the freehand fit and the change check. The state is [`crate::freehand`]'s.

use std::sync::Arc;

use super::Workbench;
use crate::command::Command;
use crate::freehand::{
    CheckBundle, CheckRecord, CheckRun, CoverageWorker, FreehandCommand, FreehandFitRun, Recording,
};
use crate::results::FitRecord;
use crate::settings::SourceChoice;
use magcal_core::acquisition::source::SourceRequest;
use magcal_core::freehand::FreehandRecorder;

impl Workbench {
    pub(super) fn apply_freehand(&mut self, command: FreehandCommand) {
        match command {
            FreehandCommand::StopRecording => self.finish_freehand("stopped", true),
            FreehandCommand::SetFrame(kind) => {
                if let Some(active) = &mut self.state.session {
                    active.freehand.frame = kind;
                }
            }
            FreehandCommand::StartFit => self.start_freehand_fit(),
            FreehandCommand::RunCheck => self.start_change_check(None),
            FreehandCommand::RunCheckAgainstFile(path) => self.start_change_check(Some(path)),
            FreehandCommand::SetCheckTolerances {
                position_mm,
                gain_percent,
                axis_deg,
            } => {
                if let Some(active) = &mut self.state.session {
                    let o = &mut active.freehand.check_options;
                    let (p, g, a) = crate::freehand::TOLERANCE_RANGES;
                    o.position_tolerance_m = position_mm.clamp(p.0, p.1) * 1e-3;
                    o.gain_tolerance = gain_percent.clamp(g.0, g.1) / 100.0;
                    o.axis_tolerance_rad = axis_deg.clamp(a.0, a.1).to_radians();
                }
            }
        }
    }

    /// Starts recording freehand step `step` (the capture button of a freehand step): the
    /// recorder's blur rule weighs each frame's change against the baselines' noise.
    pub(super) fn start_freehand(&mut self, step: usize) {
        let s = &mut self.state;
        let (Some(active), Some(acq)) = (&mut s.session, &mut s.source) else {
            return;
        };
        if active.freehand.recording.is_some() {
            return;
        }
        let Some(settings) = active.session.protocol.freehand else {
            s.messages
                .error("the session's protocol has no freehand settings: nothing to record");
            return;
        };
        let Some(noise) = active.session.effective_captures().baseline_noise_counts() else {
            s.messages.warn(format!(
                "not recording step {}: capture the baseline first (the blur rule needs each \
                 channel's noise)",
                step + 1
            ));
            return;
        };
        let frames = active
            .session
            .protocol
            .steps
            .get(step)
            .map_or(1, |st| st.frames);
        let recorder = match FreehandRecorder::new(settings, frames, &noise) {
            Ok(r) => r,
            Err(e) => {
                s.messages.error(format!("cannot record: {e}"));
                return;
            }
        };
        acq.recording_freehand = true;
        acq.sync_raw_log_pause();
        if let SourceChoice::Simulator { seed, .. } = acq.choice {
            // The virtual hand moves the magnet along a smooth random path (SPEC §5.2).
            acq.request(SourceRequest::MoveMagnetFreehand { seed });
        }
        active.freehand.recording = Some(Recording::new(step, recorder));
        s.messages.info(format!(
            "recording step {} freehand for {:.0} s: move the magnet slowly through the volume",
            step + 1,
            settings.duration_s
        ));
    }

    /// Ends the recording ("stopped", "done"): what was kept stays filed; with `move_on` the
    /// next pending step (the closing baseline) becomes current.
    fn finish_freehand(&mut self, why: &str, move_on: bool) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        let Some(recording) = active.freehand.recording.take() else {
            return;
        };
        if let Some(acq) = &mut s.source {
            acq.recording_freehand = false;
            acq.sync_raw_log_pause();
        }
        active.refresh();
        active.results.captures_changed();
        let stats = recording.stats();
        s.messages.info(format!(
            "freehand step {} {why} after {:.0} s: {} captures kept and filed, {} of {} frames \
             blurred",
            recording.step + 1,
            recording.elapsed_s(),
            recording.filed,
            stats.blurred,
            stats.frames
        ));
        if move_on {
            let next = active.session.next_missing_step().unwrap_or(recording.step);
            self.goto_step(next);
        }
    }

    /// Each frame: the recording takes the frames just drained, the coverage worker starts
    /// (once a baseline is there) and reports, and the freehand tasks' results land.
    pub(super) fn poll_freehand(&mut self) {
        let wake = self.wake();
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        if !active.session.protocol.is_freehand() {
            return;
        }
        // The coverage of what is filed, located against the latest baseline (read again
        // only when rows were added: it copies the captures).
        let rows = active.session.all_rows().captures.len();
        if active.freehand.rows_seen == Some(rows) && active.freehand.coverage.is_some() {
            if let Some(worker) = &mut active.freehand.coverage {
                worker.poll();
            }
        } else {
            active.freehand.rows_seen = Some(rows);
            self.refresh_coverage(wake);
        }
        self.record_frames();
        self.poll_freehand_tasks();
    }

    /// Starts the coverage worker on the filed freehand captures when there is none yet or
    /// the latest baseline changed.
    fn refresh_coverage(&mut self, wake: crate::tasks::Wake) {
        let Some(active) = &mut self.state.session else {
            return;
        };
        let baseline = active.baseline_counts();
        let restart = match (&active.freehand.coverage, &baseline) {
            (None, Some(_)) => true,
            (Some(w), Some(b)) => w.baseline_counts != *b,
            (_, None) => false,
        };
        if baseline.is_none() {
            active.freehand.coverage_unavailable =
                Some("capture the baseline first: the frames are located against it".into());
        }
        if restart && let Some(baseline) = baseline {
            match CoverageWorker::start(&active.session.rig, baseline, wake.clone()) {
                Ok(mut worker) => {
                    for c in active.session.effective_captures().captures {
                        if c.kind == magcal_core::protocol::StepKind::Freehand {
                            worker.push(c);
                        }
                    }
                    active.freehand.coverage = Some(worker);
                    active.freehand.coverage_unavailable = None;
                }
                Err(e) => active.freehand.coverage_unavailable = Some(format!("{e:#}")),
            }
        }
        if let Some(worker) = &mut active.freehand.coverage {
            worker.poll();
        }
    }

    /// The recording takes the frames the source's poll drained this frame.
    fn record_frames(&mut self) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        // The operator went to another step: the magnet is no longer moved for this one, so
        // its frames are not the freehand step's.
        if active
            .freehand
            .recording
            .as_ref()
            .is_some_and(|r| r.step != active.current_step)
        {
            self.finish_freehand("stopped (another step was chosen)", false);
            return;
        }
        let mut failed = None;
        if let (Some(recording), Some(acq)) = (&mut active.freehand.recording, &s.source) {
            for frame in &acq.last_batch {
                match recording.push(frame) {
                    Ok(Some(capture)) => {
                        match active
                            .session
                            .append_capture(Some(recording.step), capture.clone())
                        {
                            Ok(_) => {
                                recording.filed += 1;
                                if let Some(worker) = &mut active.freehand.coverage {
                                    worker.push(capture);
                                }
                            }
                            Err(e) => {
                                failed = Some(format!(
                                    "freehand capture not saved, recording stopped ({} kept \
                                     captures are filed): {:#}",
                                    recording.filed,
                                    anyhow::Error::new(e)
                                ));
                                break;
                            }
                        }
                    }
                    Ok(None) => {}
                    Err(e) => {
                        failed = Some(format!("freehand recording stopped: {e:#}"));
                        break;
                    }
                }
            }
        }
        let done = active
            .freehand
            .recording
            .as_ref()
            .is_some_and(Recording::is_done);
        if let Some(line) = failed {
            s.messages.error(line);
            self.finish_freehand("stopped by an error", true);
        } else if done {
            self.finish_freehand("done", true);
        }
    }

    fn start_freehand_fit(&mut self) {
        let wake = self.wake();
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        if active.freehand.fit.is_some() {
            return;
        }
        let bundle = active.results.fit.as_ref().map(|f| {
            (
                f.value.bundle.as_ref(),
                // The fit's own name, not its frame's: the new bundle's frame names it
                // ("sensors of fit 2 (bundle)"), and a name with the frame in it would grow
                // with every fit held on the one before.
                crate::views::health::fit_base_name(active).unwrap_or_default(),
            )
        });
        let frame = match active.freehand.frame.choice(bundle) {
            Ok(f) => f,
            Err(e) => {
                let line = format!("cannot fit: {e:#}");
                active.freehand.fit_summary = vec![line.clone()];
                s.messages.warn(line);
                return;
            }
        };
        // The session's rule (its exclusions applied), the one `magcal fit` uses.
        let options = match active.session.freehand_options(frame, true) {
            Ok(o) => o,
            Err(e) => {
                let line = format!("cannot fit: {e:#}");
                active.freehand.fit_summary = vec![line.clone()];
                s.messages.warn(line);
                return;
            }
        };
        let captures = active.session.effective_captures();
        match FreehandFitRun::start(
            &active.session.rig,
            captures,
            options,
            active.results.basis(),
            wake,
        ) {
            Ok(run) => {
                s.messages.info(format!(
                    "freehand fit started (frame: {})",
                    run.frame.as_str()
                ));
                active.freehand.fit = Some(run);
            }
            Err(e) => s.messages.error(format!("{e:#}")),
        }
    }

    /// The change check against `file`, or the active fit's bundle when `None`.
    fn start_change_check(&mut self, file: Option<std::path::PathBuf>) {
        let wake = self.wake();
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        if active.freehand.check.is_some() {
            return;
        }
        let (bundle, against) = match (file, active.results.fit.as_ref()) {
            (Some(path), _) => {
                let path = crate::settings::absolute_path(&path);
                let name = path.display().to_string();
                (CheckBundle::File(path), name)
            }
            (None, Some(fit)) => (
                CheckBundle::Active(Arc::clone(&fit.value.bundle)),
                crate::views::health::fit_name(active).unwrap_or_default(),
            ),
            (None, None) => {
                let line = "no active bundle to check against: fit first, or give a bundle file"
                    .to_string();
                active.freehand.check_error = Some(line.clone());
                s.messages.warn(line);
                return;
            }
        };
        match CheckRun::start(
            &active.session.rig,
            bundle,
            active.session.effective_captures(),
            against,
            active.freehand.check_options,
            active.results.basis(),
            wake,
        ) {
            Ok(run) => {
                active.freehand.check_error = None;
                active.freehand.check = Some(run);
            }
            Err(e) => s.messages.error(format!("{e:#}")),
        }
    }

    fn poll_freehand_tasks(&mut self) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        if let Some(run) = &mut active.freehand.check
            && let Some(result) = run.task.poll()
        {
            let seconds = run.task.seconds();
            let (against, basis) = (run.against.clone(), run.basis);
            active.freehand.check = None;
            match result.and_then(|r| r) {
                Ok(report) => {
                    s.messages.info(format!(
                        "change check against {against} in {seconds:.1} s: {}",
                        report.headline()
                    ));
                    active.freehand.check_result = Some(CheckRecord {
                        report,
                        against,
                        basis,
                        seconds,
                    });
                }
                Err(e) => {
                    let line = format!("change check failed: {e:#}");
                    s.messages.error(line.clone());
                    active.freehand.check_error = Some(line);
                }
            }
        }
        let Some(run) = &mut active.freehand.fit else {
            return;
        };
        let Some(result) = run.task.poll() else {
            return;
        };
        let seconds = run.task.seconds();
        let basis = run.basis;
        let Some(run) = active.freehand.fit.take() else {
            return;
        };
        let fit = match result.and_then(|r| r) {
            Ok(fit) => fit,
            Err(_) if run.task.is_cancelling() => {
                let line = "freehand fit cancelled: no fit was kept, the active one is unchanged"
                    .to_string();
                s.messages.info(line.clone());
                active.freehand.fit_summary = vec![line];
                return;
            }
            Err(e) => {
                let line = format!("freehand fit failed: {e:#}");
                s.messages.error(line.clone());
                active.freehand.fit_summary = vec![line];
                return;
            }
        };
        // The core's bundle of a freehand fit: its frame named, the recording's digest (the
        // command line's `magcal fit` writes the same).
        let bundle = match magcal_core::bundle::CalibrationBundle::from_freehand_fit(
            &fit,
            &active.session.rig,
            &run.captures,
        ) {
            Ok(b) => b,
            Err(e) => {
                let line = format!("freehand fit unusable: {:#}", anyhow::Error::new(e));
                s.messages.error(line.clone());
                active.freehand.fit_summary = vec![line];
                return;
            }
        };
        let mut lines = vec![format!(
            "freehand fit done in {seconds:.1} s: solver misfit {} rms",
            active.display_unit().format(fit.result.rms_counts(), 2)
        )];
        lines.extend(fit.summary_lines());
        let summary = lines.join("; ");
        s.messages.info(summary.clone());
        let saved = active.session.save_fit_chosen(
            &bundle,
            "workbench freehand",
            magcal_core::fit_choice::Activation::ByRule,
        );
        let (id, choice) = match saved {
            Ok((record, choice)) => (Some(record.id), Some(choice)),
            Err(e) => {
                s.messages.error(format!(
                    "the freehand fit is not kept in the session: {:#}",
                    anyhow::Error::new(e)
                ));
                (None, None)
            }
        };
        let record = FitRecord {
            id,
            bundle: Arc::new(bundle),
            result: Some(Arc::new(fit.result)),
            input: Some(fit.input),
            options: magcal_core::calibration::FitOptions::with_method(
                magcal_core::calibration::Method::Bundle,
            ),
            summary: summary.clone(),
            restored_history: None,
        };
        if let Some(magcal_core::fit_choice::Choice::Kept { reason }) = &choice {
            lines.push(format!(
                "kept as fit {}, {reason}; the active fit stays",
                id.unwrap_or_default()
            ));
            active.results.keep_earlier_fit(record);
        } else {
            lines.push(match id {
                Some(id) => format!("fit {id} is now the active fit"),
                None => "this fit is now the active fit (not saved)".into(),
            });
            active.results.set_fit(record, basis);
            active.results.fit_summary = Some(summary);
            active.tasks.drop_fit_dependents();
            self.commands.push(Command::Evaluate);
        }
        if let Some(active) = &mut self.state.session {
            active.freehand.fit_summary = lines;
        }
    }
}

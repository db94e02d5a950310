//! The workbench: owns the state, draws the frame around the views and applies the commands
//! they push. [`Workbench`] is toolkit-host agnostic (eframe in `run`, kittest in tests);
//! [`MagcalApp`] adapts it to `eframe::App`.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use egui::{Key, KeyboardShortcut, Modifiers, RichText, Ui};

use crate::acquisition::source::{FrameSource, LinkState, SourceRequest};
use crate::bundle::CalibrationBundle;
use crate::evaluation::EvaluateOptions;
use crate::gui::acquire::{AcquireEvent, Acquisition, CaptureRun};
use crate::gui::command::{Command, Commands};
use crate::gui::dialog::{DialogAnswer, DialogProvider, DialogPurpose, DialogRequest, Dialogs};
use crate::gui::fit_job::{FitJob, FitOutcome};
use crate::gui::jobs::Job;
use crate::gui::report::{ReportInput, write_report};
use crate::gui::state::{
    ActiveSession, AppState, NewSessionForm, Persisted, STORAGE_KEY, Severity, SourceChoice, View,
    folder_name_for,
};
use crate::gui::tracker::Tracker;
use crate::gui::views;
use crate::gui::widgets::colors;
use crate::protocol::Protocol;
use crate::rig::Rig;
use crate::session::{Session, SessionMeta};

/// Per-view ephemeral widget state (selections…), never persisted.
#[derive(Default)]
pub struct ViewStates {
    pub live: views::live::LiveViewState,
    pub fit: views::fit::FitViewState,
    pub error_maps: views::error_maps::ErrorMapsViewState,
    pub health: views::health::HealthViewState,
}

/// The whole workbench, independent of how it is hosted.
pub struct Workbench {
    pub state: AppState,
    pub views: ViewStates,
    pub dialogs: Dialogs,
    commands: Commands,
    /// Set once the first frame has applied the theme and restored the last session.
    started: bool,
    /// When the virtual magnet was last moved: frames before `+ settle` are stale.
    last_move_at: Option<Instant>,
    /// Mean raw counts of the last capture, to arm auto-capture once the signal changes.
    last_capture_mean: Option<Vec<f64>>,
    /// Opens a frame source for a choice; replaceable so tests can inject their own.
    pub source_opener: SourceOpener,
    /// For waking the UI from worker threads.
    repaint_ctx: Option<egui::Context>,
}

/// Opens the source a [`SourceChoice`] describes, for the given rig.
pub type SourceOpener = Box<dyn Fn(&SourceChoice, &Rig) -> anyhow::Result<Box<dyn FrameSource>>>;

/// How often the window redraws while live data arrives or background work runs (60 frames/s).
pub const LIVE_FRAME_INTERVAL: Duration = Duration::from_millis(16);

/// Frames that arrive this soon after the virtual magnet moved may predate the move.
pub const SETTLE_AFTER_MOVE: Duration = Duration::from_millis(60);

/// Auto-capture arms once some channel's mean over the stability window differs from the last
/// capture by this much (counts, ≈ 0.5 µT) and by [`AUTO_ARM_NOISE_SIGMAS`] of that mean's
/// noise: the operator has moved the magnet, not the noise.
pub const AUTO_ARM_CHANGE_COUNTS: f64 = 30.0;
pub const AUTO_ARM_NOISE_SIGMAS: f64 = 8.0;

impl Workbench {
    pub fn new(persisted: Persisted, dialogs: DialogProvider) -> Self {
        Self {
            state: AppState::new(persisted),
            views: ViewStates::default(),
            dialogs: Dialogs::new(dialogs),
            commands: Commands::default(),
            started: false,
            last_move_at: None,
            last_capture_mean: None,
            source_opener: Box::new(crate::gui::sources::open_source),
            repaint_ctx: None,
        }
    }

    /// Queues a command, applied at the end of the next frame (as if a view had pushed it).
    pub fn push(&mut self, command: Command) {
        self.commands.push(command);
    }

    /// Uses `source` as the frame source (tests inject their own this way).
    pub fn attach_source(&mut self, choice: SourceChoice, source: Box<dyn FrameSource>) {
        let rig = self
            .state
            .session
            .as_ref()
            .map(|a| a.session.rig.clone())
            .unwrap_or_else(Rig::default_rig);
        let mut acq = Acquisition::new(choice, source, &rig);
        acq.history_seconds = self.state.persisted.settings.strip_chart_seconds;
        if acq.sensor_count() != rig.sensor_count() {
            self.state.messages.warn(format!(
                "the source delivers {} sensors, the rig has {}",
                acq.sensor_count(),
                rig.sensor_count()
            ));
        }
        self.state
            .messages
            .info(format!("connected: {}", acq.choice.describe()));
        self.state.source = Some(acq);
        self.bind_source_to_session();
    }

    /// Ties the connected source to the open session: its baseline (for the live view), a raw
    /// log of every frame in the session's folder (one file per connection or session, so a
    /// replay reproduces the session), and the virtual magnet at the current step.
    fn bind_source_to_session(&mut self) {
        let Some(acq) = &mut self.state.source else {
            return;
        };
        acq.baseline_counts = self
            .state
            .session
            .as_ref()
            .and_then(|a| a.baseline_counts());
        match &self.state.session {
            Some(active) => {
                let dir = active.session.dir().join("raw");
                match std::fs::create_dir_all(&dir) {
                    Ok(()) => {
                        // Milliseconds: a reconnect within the same second must not reuse
                        // the file.
                        let name = chrono::Local::now().format("frames-%Y%m%d-%H%M%S-%3f.v1");
                        let path = dir.join(name.to_string());
                        acq.request(SourceRequest::RecordRaw(Some(path.clone())));
                        self.state
                            .messages
                            .info(format!("recording raw frames to {}", path.display()));
                    }
                    Err(e) => self.state.messages.warn(format!(
                        "cannot create {}: {e}; frames are not logged",
                        dir.display()
                    )),
                }
            }
            None => acq.request(SourceRequest::RecordRaw(None)),
        }
        if let Some(step) = self.state.session.as_ref().map(|a| a.current_step) {
            self.goto_step(step);
        }
    }

    /// One frame: background work, shortcuts, drawing, then the commands the views pushed.
    pub fn frame(&mut self, ui: &mut Ui) {
        let ctx = ui.ctx().clone();
        self.logic(&ctx);
        self.ui(ui);
        self.apply_all(&ctx);
    }

    /// Non-drawing work: first-frame setup, dialog answers, shortcuts.
    pub fn logic(&mut self, ctx: &egui::Context) {
        let now_s = ctx.input(|i| i.time);
        self.state.frame_rate.record(now_s);
        if let Some(job) = &mut self.state.fit {
            job.ui_frames.record(now_s, &self.state.frame_rate);
        }
        if self.repaint_ctx.is_none() {
            self.repaint_ctx = Some(ctx.clone());
        }
        if !self.started {
            self.started = true;
            ctx.set_theme(if self.state.persisted.settings.dark_mode {
                egui::Theme::Dark
            } else {
                egui::Theme::Light
            });
            if let Some(dir) = self.state.persisted.last_session.clone()
                && Session::is_session_dir(&dir)
            {
                self.commands.push(Command::OpenSession(dir));
            }
        }
        for answer in self.dialogs.poll() {
            self.commands.push(Command::DialogAnswered(answer));
        }
        self.poll_source();
        self.poll_fit();
        self.poll_evaluation();
        self.poll_cross_validation();
        self.poll_cramer_rao();
        self.poll_health();
        self.poll_tracker();
        self.poll_report();
        self.auto_capture();
        self.shortcuts(ctx);
        if self.state.source.is_some()
            || self.state.fit.is_some()
            || self.state.evaluation_job.is_some()
            || self.state.cross_validation_job.is_some()
            || self.state.cramer_rao_job.is_some()
            || self.state.report_job.is_some()
        {
            // Live data: keep drawing while frames arrive or work runs. Aim at 60 frames/s so
            // that a loaded machine still draws at least 30.
            ctx.request_repaint_after(LIVE_FRAME_INTERVAL);
        }
    }

    fn poll_source(&mut self) {
        let now = Instant::now();
        let Some(acq) = &mut self.state.source else {
            return;
        };
        let events = acq.poll(now);
        let link = acq.link_state(now);
        if acq.reported_link.as_ref() != Some(&link) {
            let previous = acq.reported_link.replace(link.clone());
            let what = acq.choice.describe();
            let m = &mut self.state.messages;
            match &link {
                LinkState::Streaming
                    if matches!(
                        previous,
                        Some(LinkState::Stalled | LinkState::Disconnected | LinkState::Error(_))
                    ) =>
                {
                    m.info(format!("{what}: frames arriving again"))
                }
                LinkState::Stalled => m.warn(format!("{what}: no frames for over a second (link stalled); captures wait until frames arrive")),
                LinkState::Disconnected => m.warn(format!("{what}: disconnected; reconnecting when the device comes back")),
                LinkState::Error(e) => m.error(format!("{what}: {e}")),
                LinkState::Finished => m.info(format!("{what}: the recording has ended")),
                LinkState::Streaming | LinkState::Connecting => {}
            }
        }
        for event in events {
            match event {
                AcquireEvent::CaptureDone(run) => self.capture_done(run),
                AcquireEvent::CaptureFailed(e) => {
                    self.state.messages.error(format!("capture failed: {e}"))
                }
            }
        }
    }

    fn capture_done(&mut self, run: CaptureRun) {
        let capture = match run.capture.finish() {
            Ok(c) => c,
            Err(e) => {
                self.state.messages.error(format!("capture failed: {e}"));
                return;
            }
        };
        let Some(active) = &mut self.state.session else {
            self.state
                .messages
                .warn("a capture finished but no session is open; it was not saved");
            return;
        };
        let mean = capture.mean_counts.clone();
        match active.session.append_capture(run.step, capture) {
            Ok(row) => {
                active.refresh();
                let label = run
                    .step
                    .and_then(|i| active.session.protocol.steps.get(i))
                    .map(|s| s.label.clone())
                    .unwrap_or_else(|| "extra capture".into());
                self.state.messages.info(format!(
                    "captured {label}: {} frames, saved as row {} of {}",
                    run.frames_done(),
                    row + 1,
                    active
                        .session
                        .dir()
                        .join(crate::session::CAPTURES_FILE)
                        .display()
                ));
                if let Some(flags) = run.step.and_then(|i| active.flags.get(i)) {
                    for f in flags {
                        self.state
                            .messages
                            .warn(format!("{label}: {}", f.message()));
                    }
                }
                let baseline = active.baseline_counts();
                let next = run
                    .step
                    .and_then(|i| next_pending_after(active, i))
                    .or_else(|| active.session.next_missing_step());
                let baseline_noise = (run.capture.finish().ok())
                    .filter(|c| c.kind == crate::protocol::StepKind::Baseline)
                    .and_then(|c| c.std_counts);
                if let Some(acq) = &mut self.state.source {
                    acq.baseline_counts = baseline;
                    if let Some(noise) = baseline_noise {
                        acq.set_channel_noise(noise);
                    }
                }
                self.last_capture_mean = Some(mean);
                self.state.auto_armed = false;
                match next {
                    Some(n) => self.goto_step(n),
                    None => self.state.messages.info(
                        "every step is captured or skipped: run the fit (Ctrl+4)".to_string(),
                    ),
                }
            }
            Err(e) => self.state.messages.error(format!("capture not saved: {e}")),
        }
    }

    /// Starts a capture by itself when the signal changed since the last capture and is stable.
    fn auto_capture(&mut self) {
        if !self.state.persisted.settings.auto_capture {
            return;
        }
        let (Some(active), Some(acq)) = (&self.state.session, &self.state.source) else {
            return;
        };
        if acq.run.is_some() {
            return;
        }
        if active.step_states.get(active.current_step) != Some(&crate::session::StepState::Pending)
        {
            return;
        }
        if self
            .last_move_at
            .is_some_and(|t| t.elapsed() < SETTLE_AFTER_MOVE)
        {
            return;
        }
        if !self.state.auto_armed {
            self.state.auto_armed = match &self.last_capture_mean {
                None => true,
                Some(last) => acq
                    .stability
                    .moved_from(last, AUTO_ARM_CHANGE_COUNTS, AUTO_ARM_NOISE_SIGMAS)
                    .unwrap_or(false),
            };
        }
        if self.state.auto_armed && acq.stability().still {
            self.start_capture();
        }
    }

    fn start_fit(&mut self, ctx: &egui::Context) {
        let s = &mut self.state;
        if s.fit.is_some() {
            return;
        }
        if s.session.is_none() {
            s.messages.warn("open a session before fitting");
            return;
        }
        let input = match s.fit_input() {
            Ok((input, _)) => input,
            Err(e) => {
                s.messages.error(format!("cannot fit: {e}"));
                return;
            }
        };
        let options = s.persisted.settings.fit_options();
        s.messages.info(format!(
            "fit started: {} on {} poses",
            options.method,
            input.poses.len()
        ));
        let repaint_ctx = ctx.clone();
        match FitJob::start(input, options, move || repaint_ctx.request_repaint()) {
            Ok(job) => s.fit = Some(job),
            Err(e) => s.messages.error(e),
        }
    }

    fn poll_fit(&mut self) {
        let s = &mut self.state;
        let Some(job) = &mut s.fit else {
            return;
        };
        let Some(outcome) = job.poll() else {
            return;
        };
        let seconds = job.started.elapsed().as_secs_f64();
        let method = job.options.method;
        let Some(job) = s.fit.take() else {
            return;
        };
        match outcome {
            FitOutcome::Done(result) => {
                let line = format!(
                    "{method} fit done in {seconds:.1} s: rms residual {:.2} counts{}",
                    result.rms_counts(),
                    job.ui_frames.describe()
                );
                s.messages.info(line.clone());
                s.fit_summary = Some(line);
                s.calibration = Some(*result);
                s.calibration_input = Some(job.input.clone());
                s.calibration_options = Some(job.options.clone());
                s.evaluation = None;
                clear_validation(s);
                self.commands.push(Command::Evaluate);
                self.commands.push(Command::ComputeCramerRao {
                    spacing_m: crate::gui::validation::DEFAULT_MAP_SPACING_M,
                });
            }
            FitOutcome::Cancelled => {
                let line = format!(
                    "{method} fit cancelled after {seconds:.1} s; the previous result is kept{}",
                    job.ui_frames.describe()
                );
                s.messages.info(line.clone());
                s.fit_summary = Some(line);
            }
            FitOutcome::Failed(e) => {
                s.messages.error(format!("fit failed: {e}"));
                s.fit_summary = Some(format!("{method} fit failed: {e}"));
            }
        }
    }

    fn start_evaluation(&mut self, ctx: &egui::Context) {
        let s = &mut self.state;
        if s.evaluation_job.is_some() {
            return;
        }
        let (Some(active), Some(result)) = (&s.session, &s.calibration) else {
            s.messages.warn("fit the session before evaluating");
            return;
        };
        let before = crate::model::ArrayModel::nominal(&active.session.rig);
        let after = result.array_model();
        let captures = active.session.effective_captures();
        let options = EvaluateOptions::for_rig(&active.session.rig);
        let repaint_ctx = ctx.clone();
        // Dropping the job (a new fit, another session) stops it at the next capture.
        let work = move |cancel: &std::sync::atomic::AtomicBool| {
            let stop = || cancel.load(std::sync::atomic::Ordering::Relaxed);
            crate::evaluation::evaluate_sets_until(&before, &after, &captures, &options, &stop)
                .map_err(|e| e.to_string())
        };
        match Job::spawn_cancellable("evaluation", work, move || repaint_ctx.request_repaint()) {
            Ok(job) => s.evaluation_job = Some(job),
            Err(e) => s.messages.error(e),
        }
    }

    fn start_health(&mut self, ctx: &egui::Context) {
        let s = &mut self.state;
        if s.health_job.is_some() {
            return;
        }
        let Some(active) = &s.session else {
            s.messages.warn("open a session before checking its health");
            return;
        };
        let rig = active.session.rig.clone();
        let captures = active.session.effective_captures();
        let fit = s
            .calibration
            .as_ref()
            .map(|c| crate::health::Fit::from_calibration(c, "the latest fit of this session"));
        let repaint_ctx = ctx.clone();
        let work = move || {
            crate::health::assess(
                &rig,
                &captures,
                fit.as_ref(),
                &crate::health::Thresholds::default(),
            )
            .map_err(|e| e.to_string())
        };
        match Job::spawn("health-check", work, move || repaint_ctx.request_repaint()) {
            Ok(job) => s.health_job = Some(job),
            Err(e) => s.messages.error(e),
        }
    }

    fn poll_health(&mut self) {
        let s = &mut self.state;
        let Some(job) = &mut s.health_job else {
            return;
        };
        let Some(outcome) = job.poll() else {
            return;
        };
        s.health_job = None;
        match outcome.and_then(|r| r) {
            Ok(report) => {
                let ((ok, warn, fail), (_, pose_warn, pose_fail)) = report.counts();
                s.messages.info(format!(
                    "health: {ok} sensors ok, {warn} warn, {fail} fail; {} poses flagged",
                    pose_warn + pose_fail
                ));
                // Mark flagged poses in the protocol list; recapturing the step clears the mark.
                if let Some(active) = &mut s.session {
                    let steps = crate::health::pose_steps(&active.session);
                    for pose in report
                        .poses
                        .iter()
                        .filter(|p| p.status != crate::health::Severity::Ok)
                    {
                        let Some(Some(step)) = steps.get(pose.index).copied() else {
                            continue;
                        };
                        if let Some(flags) = active.flags.get_mut(step) {
                            flags.retain(|f| {
                                !matches!(f, crate::gui::state::StepFlag::HealthOutlier { .. })
                            });
                            flags.push(crate::gui::state::StepFlag::HealthOutlier {
                                message: pose.message.clone(),
                            });
                        }
                    }
                }
                s.health = Some(report);
            }
            Err(e) => s.messages.error(format!("health check failed: {e}")),
        }
    }

    fn poll_evaluation(&mut self) {
        let s = &mut self.state;
        let Some(job) = &mut s.evaluation_job else {
            return;
        };
        let Some(outcome) = job.poll() else {
            return;
        };
        let seconds = job.started.elapsed().as_secs_f64();
        s.evaluation_job = None;
        match outcome.and_then(|r| r) {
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
                s.evaluation = Some(e);
            }
            Ok(None) => s.messages.info("evaluation cancelled"),
            Err(e) => s.messages.error(format!("evaluation failed: {e}")),
        }
    }

    fn start_cross_validation(&mut self, ctx: &egui::Context) {
        let s = &mut self.state;
        if s.cross_validation_job.is_some() {
            return;
        }
        let (Some(_), Some(options)) = (&s.calibration, &s.calibration_options) else {
            s.messages
                .warn("fit the session before cross-validating the calibration");
            return;
        };
        let options = options.clone();
        // The kept fit's input, rebuilt from the session the same way the fit builds it.
        let (input, captures) = match s.fit_input() {
            Ok(v) => v,
            Err(e) => {
                s.messages.error(format!("cannot cross-validate: {e}"));
                return;
            }
        };
        let data_changed = s
            .calibration_input
            .as_ref()
            .is_none_or(|kept| kept.digest_hex() != input.digest_hex());
        let repaint_ctx = ctx.clone();
        match crate::gui::validation::CrossValidationRun::start(
            input,
            captures,
            options,
            data_changed,
            move || repaint_ctx.request_repaint(),
        ) {
            Ok(run) => {
                s.messages.info(format!(
                    "cross-validation started: {} refits, one per height left out",
                    run.method
                ));
                s.cross_validation_job = Some(run);
            }
            Err(e) => s.messages.error(e),
        }
    }

    fn poll_cross_validation(&mut self) {
        use crate::gui::validation::CrossValidationEnd;
        let s = &mut self.state;
        let Some(run) = &mut s.cross_validation_job else {
            return;
        };
        let Some(end) = run.poll() else {
            return;
        };
        let seconds = run.started.elapsed().as_secs_f64();
        s.cross_validation_job = None;
        match end {
            CrossValidationEnd::Done(outcome) => {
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
                s.cross_validation = Some(*outcome);
            }
            CrossValidationEnd::Cancelled => s
                .messages
                .info(format!("cross-validation cancelled after {seconds:.1} s")),
            CrossValidationEnd::Failed(e) => {
                s.messages.error(format!("cross-validation failed: {e}"))
            }
        }
    }

    fn start_cramer_rao(&mut self, ctx: &egui::Context, spacing_m: f64) {
        let s = &mut self.state;
        if s.cramer_rao_job.is_some() {
            return;
        }
        let (Some(active), Some(result)) = (&s.session, &s.calibration) else {
            s.messages
                .warn("fit the session before mapping its Cramér–Rao bound");
            return;
        };
        let repaint_ctx = ctx.clone();
        match crate::gui::validation::start_cramer_rao(
            result.array_model(),
            active.session.effective_captures(),
            spacing_m,
            format!("{} fit", result.method),
            move || repaint_ctx.request_repaint(),
        ) {
            Ok(job) => s.cramer_rao_job = Some(job),
            Err(e) => s.messages.error(e),
        }
    }

    fn poll_cramer_rao(&mut self) {
        let s = &mut self.state;
        let Some(job) = &mut s.cramer_rao_job else {
            return;
        };
        let Some(outcome) = job.poll() else {
            return;
        };
        s.cramer_rao_job = None;
        match outcome.and_then(|r| r) {
            Ok(out) => {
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
                s.cramer_rao = Some(out);
            }
            Err(e) => s.messages.error(e),
        }
    }

    /// Makes `step` current; with the simulator the virtual magnet moves there.
    fn goto_step(&mut self, step: usize) {
        let Some(active) = &mut self.state.session else {
            return;
        };
        let Some(pose) = active.session.protocol.steps.get(step).map(|s| s.pose) else {
            return;
        };
        active.current_step = step;
        self.state.scroll_to_current = true;
        if let Some(acq) = &mut self.state.source {
            if matches!(acq.choice, SourceChoice::Simulator { .. }) {
                acq.request(SourceRequest::PlaceMagnet(pose));
                self.last_move_at = Some(Instant::now());
            }
            acq.stability.reset();
        }
    }

    fn start_capture(&mut self) {
        let (Some(active), Some(acq)) = (&self.state.session, &mut self.state.source) else {
            self.state
                .messages
                .warn("open a session and connect a frame source before capturing");
            return;
        };
        if acq.run.is_some() {
            return;
        }
        let link = acq.link_state(Instant::now());
        if !link.can_capture() {
            self.state.messages.warn(format!(
                "not capturing: the link is {} (no frames arriving)",
                crate::gui::views::live::link_text(&link)
            ));
            return;
        }
        let i = active.current_step;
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

    fn shortcuts(&mut self, ctx: &egui::Context) {
        let ctrl = |key| KeyboardShortcut::new(Modifiers::COMMAND, key);
        ctx.input_mut(|input| {
            if input.consume_key(Modifiers::NONE, Key::F1) {
                self.commands.push(Command::ToggleHelp);
            }
            if input.consume_shortcut(&ctrl(Key::L)) {
                self.commands.push(Command::ToggleLog);
            }
            if input.consume_shortcut(&ctrl(Key::N)) {
                self.commands.push(Command::Navigate(View::Start));
            }
            if input.consume_shortcut(&ctrl(Key::O)) {
                self.commands.push(open_session_dialog(&self.state));
            }
            let digits = [
                Key::Num1,
                Key::Num2,
                Key::Num3,
                Key::Num4,
                Key::Num5,
                Key::Num6,
                Key::Num7,
            ];
            for (key, view) in digits.into_iter().zip(View::ALL) {
                if input.consume_shortcut(&ctrl(key)) {
                    self.commands.push(Command::Navigate(view));
                }
            }
        });
        if ctx.egui_wants_keyboard_input() {
            return;
        }
        let protocol = self.state.view == View::Protocol && self.state.session.is_some();
        let capturing = self.state.source.as_ref().is_some_and(|a| a.run.is_some());
        ctx.input_mut(|input| {
            let mut key = |k| input.consume_key(Modifiers::NONE, k);
            if key(Key::Escape) {
                self.commands.push(if capturing {
                    Command::CancelCapture
                } else {
                    Command::DismissBanner
                });
            }
            if !protocol {
                return;
            }
            if key(Key::Space) && !capturing {
                self.commands.push(Command::StartCapture);
            }
            if (key(Key::ArrowRight) || key(Key::N)) && !capturing {
                self.commands.push(Command::SkipStep);
            }
            if (key(Key::ArrowLeft) || key(Key::B)) && !capturing {
                self.commands.push(Command::PreviousStep);
            }
            if key(Key::R) && !capturing {
                self.commands.push(Command::StartCapture);
            }
            if key(Key::A) {
                let auto = !self.state.persisted.settings.auto_capture;
                self.commands.push(Command::SetAutoCapture(auto));
            }
        });
    }

    /// Draws the top bar, banner, status bar, side panels and the current view.
    pub fn ui(&mut self, ui: &mut Ui) {
        self.draw(ui);
        self.state.scroll_to_current = false;
    }

    fn draw(&mut self, ui: &mut Ui) {
        let commands = &mut self.commands;
        let state = &self.state;
        let view_states = &mut self.views;
        egui::Panel::top("top-bar").show(ui, |ui| top_bar(ui, state, commands));
        if let Some(banner) = &state.messages.banner {
            egui::Panel::top("banner")
                .frame(
                    egui::Frame::new()
                        .fill(banner_fill(banner.severity))
                        .inner_margin(6.0),
                )
                .show(ui, |ui| {
                    ui.horizontal(|ui| {
                        ui.label(
                            RichText::new(&banner.message)
                                .color(egui::Color32::WHITE)
                                .strong(),
                        );
                        ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
                            if ui
                                .button("Dismiss")
                                .on_hover_text("Hide this message (it stays in the log, Ctrl+L)")
                                .clicked()
                            {
                                commands.push(Command::DismissBanner);
                            }
                        });
                    });
                });
        }
        egui::Panel::bottom("status-bar").show(ui, |ui| status_bar(ui, state, commands));
        if state.persisted.settings.show_log {
            egui::Panel::bottom("log-panel")
                .resizable(true)
                .default_size(140.0)
                .show(ui, |ui| log_panel(ui, state));
        }
        if state.persisted.settings.show_help {
            egui::Panel::right("help-panel")
                .resizable(true)
                .default_size(340.0)
                .show(ui, |ui| {
                    egui::ScrollArea::vertical().show(ui, views::help::show);
                });
        }
        egui::CentralPanel::default().show(ui, |ui| match state.view {
            View::Start => views::start::show(ui, state, commands),
            View::Protocol => views::protocol::show(ui, state, commands),
            View::Live => views::live::show(ui, state, &mut view_states.live, commands),
            View::Fit => views::fit::show(ui, state, &mut view_states.fit, commands),
            View::ErrorMaps => {
                views::error_maps::show(ui, state, &mut view_states.error_maps, commands)
            }
            View::Track => views::track::show(ui, state, commands),
            View::Export => views::export::show(ui, state, commands),
            View::Health => {
                views::health_screen::show(ui, state, &mut view_states.health, commands)
            }
        });
    }

    fn apply_all(&mut self, ctx: &egui::Context) {
        // Commands may push more commands (a dialog answer opens a session…); bound the loop.
        for _ in 0..8 {
            let batch = self.commands.take();
            if batch.is_empty() {
                break;
            }
            for command in batch {
                self.apply(ctx, command);
            }
        }
    }

    /// Applies one command. Failures go to the banner and log; nothing here panics.
    pub fn apply(&mut self, ctx: &egui::Context, command: Command) {
        let s = &mut self.state;
        match command {
            Command::Navigate(view) => {
                s.view = view;
                s.persisted.last_view = view;
            }
            Command::ToggleHelp => s.persisted.settings.show_help ^= true,
            Command::ToggleLog => s.persisted.settings.show_log ^= true,
            Command::SetDarkMode(dark) => {
                s.persisted.settings.dark_mode = dark;
                ctx.set_theme(if dark {
                    egui::Theme::Dark
                } else {
                    egui::Theme::Light
                });
            }
            Command::DismissBanner => s.messages.banner = None,
            Command::UpdateNewSessionForm(form) => s.persisted.new_session = form,
            Command::CreateSession(form) => {
                s.persisted.new_session = form.clone();
                match create_session(&s.persisted.settings.sessions_dir, &form) {
                    Ok(session) => {
                        let dir = session.dir().to_path_buf();
                        s.messages
                            .info(format!("created session {}", dir.display()));
                        s.persisted.remember_session(&dir);
                        clear_results(s);
                        s.session = Some(ActiveSession::new(session));
                        // A fresh name for the next session, so Create twice does not collide.
                        s.persisted.new_session.name = crate::gui::state::default_session_name();
                        s.view = View::Protocol;
                        self.commands.push(Command::Connect(form.source));
                    }
                    Err(e) => s
                        .messages
                        .error(format!("cannot create the session: {e:#}")),
                }
            }
            Command::OpenSession(dir) => match Session::open(&dir) {
                Ok(session) => {
                    for w in &session.warnings {
                        s.messages.warn(format!("{}: {w}", dir.display()));
                    }
                    let active = ActiveSession::new(session);
                    s.messages.info(format!(
                        "opened {} ({} of {} steps captured)",
                        dir.display(),
                        active.captured_count(),
                        active.step_count()
                    ));
                    s.persisted.remember_session(&dir);
                    clear_results(s);
                    s.session = Some(active);
                    load_exclusions(s);
                    if s.view == View::Start {
                        s.view = View::Protocol;
                    }
                    // Reconnect what the session last used; else a source already connected
                    // stays and now logs into this session's folder.
                    match s.persisted.source_for(&dir).cloned() {
                        Some(choice) => self.commands.push(Command::Connect(choice)),
                        None => self.bind_source_to_session(),
                    }
                }
                Err(e) => s.messages.error(format!("cannot open the session: {e}")),
            },
            Command::CloseSession => {
                clear_results(s);
                s.session = None;
                s.persisted.last_session = None;
                s.view = View::Start;
                // Frames no longer belong to a session: stop logging them into its folder.
                self.bind_source_to_session();
            }
            Command::ForgetRecent(dir) => {
                s.persisted.recent_sessions.retain(|p| *p != dir);
                if s.persisted.last_session.as_ref() == Some(&dir) {
                    s.persisted.last_session = None;
                }
            }
            Command::OpenDialog(request) => {
                let repaint_ctx = ctx.clone();
                if let Err(e) = self
                    .dialogs
                    .request(request, move || repaint_ctx.request_repaint())
                {
                    self.state.messages.error(e);
                }
            }
            Command::DialogAnswered(answer) => self.dialog_answered(answer),
            Command::Connect(choice) => {
                // Drop (and join) the old source first: a serial port cannot be opened twice.
                s.source = None;
                let rig = s
                    .session
                    .as_ref()
                    .map(|a| a.session.rig.clone())
                    .unwrap_or_else(Rig::default_rig);
                match (self.source_opener)(&choice, &rig) {
                    Ok(source) => {
                        if let Some(active) = &s.session {
                            let dir = active.session.dir().to_path_buf();
                            s.persisted.remember_source(&dir, &choice);
                        }
                        self.attach_source(choice, source)
                    }
                    Err(e) => self
                        .state
                        .messages
                        .error(format!("cannot connect to {}: {e:#}", choice.describe())),
                }
            }
            Command::Disconnect => {
                if let Some(acq) = s.source.take() {
                    s.messages
                        .info(format!("disconnected from {}", acq.choice.describe()));
                }
            }
            Command::RefreshPorts => {
                s.ports = list_ports(&mut s.messages);
            }
            Command::GotoStep(i) => self.goto_step(i),
            Command::PreviousStep => {
                if let Some(i) = s.session.as_ref().map(|a| a.current_step) {
                    self.goto_step(i.saturating_sub(1));
                }
            }
            Command::SkipStep => {
                if let Some(active) = &mut s.session {
                    let i = active.current_step;
                    let pending =
                        active.step_states.get(i) == Some(&crate::session::StepState::Pending);
                    if pending {
                        if let Err(e) = active.session.skip_step(i) {
                            s.messages.error(format!("cannot record the skip: {e}"));
                            return;
                        }
                        active.refresh();
                    }
                    let next = next_pending_after(active, i)
                        .unwrap_or((i + 1).min(active.step_count().saturating_sub(1)));
                    self.goto_step(next);
                }
            }
            Command::StartCapture => self.start_capture(),
            Command::CancelCapture => {
                if let Some(acq) = &mut s.source
                    && acq.run.take().is_some()
                {
                    s.messages.info("capture cancelled; nothing saved");
                }
            }
            Command::SetAutoCapture(on) => {
                s.persisted.settings.auto_capture = on;
                s.auto_armed = false;
            }
            Command::SetFitOptions { method, iterations } => {
                s.persisted.settings.fit_method = method.as_str().into();
                s.persisted.settings.fit_iterations = iterations.max(1);
            }
            Command::SetBundleOptions {
                loss,
                prior_position_mm,
                prior_angle_deg,
            } => {
                let settings = &mut s.persisted.settings;
                settings.robust_loss = loss;
                settings.prior_position_mm = prior_position_mm;
                settings.prior_angle_deg = prior_angle_deg;
            }
            Command::StartFit => self.start_fit(ctx),
            Command::Evaluate => self.start_evaluation(ctx),
            Command::RunCrossValidation => self.start_cross_validation(ctx),
            Command::CancelCrossValidation => {
                if let Some(run) = &s.cross_validation_job {
                    run.cancel();
                    s.messages.info("cancelling the cross-validation…");
                }
            }
            Command::ComputeCramerRao { spacing_m } => self.start_cramer_rao(ctx, spacing_m),
            Command::TrackWithCalibration => {
                let Some(result) = &s.calibration else {
                    s.messages.warn("fit the session before tracking");
                    return;
                };
                let label = match &s.session {
                    Some(a) => format!("{} fit of session {}", result.method, a.session.meta.name),
                    None => format!("{} fit", result.method),
                };
                let model = result.array_model();
                self.start_tracker(ctx, label, &model);
            }
            Command::StopTracking => {
                if s.tracker.take().is_some() {
                    s.messages.info("tracking stopped");
                }
            }
            Command::RunHealthCheck => self.start_health(ctx),
            Command::RecapturePose(pose_index) => {
                let step = s
                    .session
                    .as_ref()
                    .and_then(|a| {
                        crate::health::pose_steps(&a.session)
                            .get(pose_index)
                            .copied()
                    })
                    .flatten();
                match step {
                    Some(step) => {
                        s.view = View::Protocol;
                        self.goto_step(step);
                    }
                    None => s.messages.warn(format!(
                        "pose {pose_index} is not a protocol step of this session; nothing to recapture"
                    )),
                }
            }
            Command::Exclude { target, reason } => {
                let list = &mut s.health_exclusions.items;
                if !list.iter().any(|e| e.target == target) {
                    let what = match &s.session {
                        Some(a) => crate::health::describe_target(&target, &a.session.rig),
                        None => format!("{target:?}"),
                    };
                    s.messages
                        .info(format!("{what} will be left out of the next fit: {reason}"));
                    list.push(crate::health::SuggestedExclusion { target, reason });
                    save_exclusions(s);
                }
            }
            Command::ClearExclusions => {
                s.health_exclusions.items.clear();
                s.messages
                    .info("exclusions cleared: the next fit uses everything");
                save_exclusions(s);
            }
            Command::CancelFit => {
                if let Some(job) = &s.fit {
                    job.cancel();
                    s.messages.info("cancelling the fit…");
                }
            }
        }
    }

    fn start_tracker(
        &mut self,
        ctx: &egui::Context,
        label: String,
        model: &crate::model::ArrayModel,
    ) {
        let s = &mut self.state;
        let repaint_ctx = ctx.clone();
        s.tracker = None;
        // The rails of the ADC the frames come from: the session's rig, else the default one.
        let adc = s
            .session
            .as_ref()
            .map_or_else(|| crate::rig::Rig::default_rig().adc, |a| a.session.rig.adc);
        match Tracker::start(label.clone(), model, Some(adc), move || {
            repaint_ctx.request_repaint()
        }) {
            Ok(t) => {
                s.messages.info(format!("tracking with {label}"));
                s.tracker = Some(t);
                s.view = View::Track;
                if s.source.is_none() {
                    self.commands
                        .push(Command::Connect(s.persisted.new_session.source.clone()));
                }
            }
            Err(e) => s.messages.error(e),
        }
    }

    fn poll_tracker(&mut self) {
        let s = &mut self.state;
        let Some(tracker) = &mut s.tracker else {
            return;
        };
        if let Some(acq) = &s.source {
            for frame in &acq.last_batch {
                tracker.offer(&frame.counts);
            }
        }
        tracker.poll(Instant::now());
    }

    fn save_bundle(&mut self, path: &Path) {
        let s = &mut self.state;
        let (Some(result), Some(input)) = (&s.calibration, &s.calibration_input) else {
            s.messages.warn("no calibration to save: run the fit first");
            return;
        };
        match CalibrationBundle::from_result(result, input).and_then(|b| b.save(path)) {
            Ok(()) => {
                s.messages
                    .info(format!("bundle saved to {}", path.display()));
                s.exported
                    .push(("calibration bundle".into(), path.to_path_buf()));
            }
            Err(e) => s.messages.error(e.to_string()),
        }
    }

    fn load_bundle(&mut self, path: &Path) {
        let loaded = CalibrationBundle::load(path).and_then(|b| {
            if let Some(a) = &self.state.session {
                b.check_rig(&a.session.rig, &path.display().to_string())?;
            }
            Ok(b)
        });
        match loaded {
            Ok(bundle) => {
                let model = bundle.to_array_model();
                let ctx = self.repaint_ctx.clone();
                match ctx {
                    Some(ctx) => {
                        self.start_tracker(&ctx, format!("bundle {}", path.display()), &model)
                    }
                    None => self.state.messages.error("no window to track in"),
                }
            }
            Err(e) => self.state.messages.error(e.to_string()),
        }
    }

    fn start_report(&mut self, dir: &Path) {
        let s = &mut self.state;
        if s.report_job.is_some() {
            return;
        }
        let Some(result) = &s.calibration else {
            s.messages
                .warn("no calibration to report: run the fit first");
            return;
        };
        let input = ReportInput {
            session_name: s
                .session
                .as_ref()
                .map(|a| a.session.meta.name.clone())
                .unwrap_or_default(),
            rig: s
                .session
                .as_ref()
                .map(|a| a.session.rig.clone())
                .unwrap_or_else(Rig::default_rig),
            heights_m: s
                .session
                .as_ref()
                .map(|a| a.session.protocol.heights_m.clone())
                .unwrap_or_default(),
            calibration: result.clone(),
            evaluation: s.evaluation.clone(),
            cross_validation: s.cross_validation.as_ref().map(|o| o.result.clone()),
            cramer_rao: s.cramer_rao.as_ref().map(|o| o.map.clone()),
        };
        let dir = dir.to_path_buf();
        let repaint = self.repaint_ctx.clone();
        let work = move || write_report(&dir, &input).map_err(|e| format!("{e:#}"));
        match Job::spawn("report-writer", work, move || {
            if let Some(c) = &repaint {
                c.request_repaint();
            }
        }) {
            Ok(job) => s.report_job = Some(job),
            Err(e) => s.messages.error(e),
        }
    }

    fn poll_report(&mut self) {
        let s = &mut self.state;
        let Some(job) = &mut s.report_job else {
            return;
        };
        let Some(outcome) = job.poll() else {
            return;
        };
        let seconds = job.started.elapsed().as_secs_f64();
        s.report_job = None;
        match outcome.and_then(|r| r) {
            Ok((files, figure_error)) => {
                s.messages.info(format!(
                    "report: {} files written in {seconds:.1} s",
                    files.len()
                ));
                if let Some(e) = figure_error {
                    s.messages.warn(format!("report: {e}"));
                }
                for f in files {
                    let what = f
                        .extension()
                        .map(|e| format!("report {}", e.to_string_lossy()))
                        .unwrap_or_else(|| "report".into());
                    s.exported.push((what, f));
                }
            }
            Err(e) => s.messages.error(format!("report not written: {e}")),
        }
    }

    fn dialog_answered(&mut self, answer: DialogAnswer) {
        let Some(path) = answer.path else {
            // Cancelled, or no dialog could open (no portal or zenity): say so either way.
            self.state.messages.info(format!(
                "no file chosen ({}): cancelled, or no file dialog could open",
                answer.purpose.title().to_lowercase()
            ));
            return;
        };
        let s = &mut self.state;
        let path_text = path.display().to_string();
        match answer.purpose {
            DialogPurpose::OpenSession => self.commands.push(Command::OpenSession(path)),
            DialogPurpose::SessionsDir => s.persisted.settings.sessions_dir = path,
            DialogPurpose::RigFile => match Rig::load(&path) {
                Ok(rig) => {
                    s.messages.info(format!(
                        "rig {} ({} sensors) from {path_text}",
                        rig.name,
                        rig.sensor_count()
                    ));
                    s.persisted.new_session.rig_path = path_text;
                }
                Err(e) => s.messages.error(e.to_string()),
            },
            DialogPurpose::ProtocolFile => match Protocol::load(&path) {
                Ok(protocol) => {
                    s.messages.info(format!(
                        "protocol {} ({} steps) from {path_text}",
                        protocol.name,
                        protocol.steps.len()
                    ));
                    s.persisted.new_session.protocol_path = path_text;
                }
                Err(e) => s.messages.error(e.to_string()),
            },
            DialogPurpose::ReplayFile => {
                s.persisted.new_session.source = SourceChoice::Replay { path };
            }
            DialogPurpose::SaveBundle => self.save_bundle(&path),
            DialogPurpose::ReportDir => self.start_report(&path),
            DialogPurpose::OpenBundle => self.load_bundle(&path),
        }
    }
}

/// Writes the operator's exclusions into the open session's folder (removes the file when
/// there are none), so they survive a restart and stay with the session.
fn save_exclusions(s: &mut AppState) {
    let Some(active) = &s.session else {
        return;
    };
    let path = active.session.dir().join(crate::session::EXCLUSIONS_FILE);
    let result = if s.health_exclusions.is_empty() {
        match std::fs::remove_file(&path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
            _ => Ok(()),
        }
    } else {
        // Write then rename: a crash mid-write leaves the previous file, not half of one.
        let tmp = path.with_extension("toml.tmp");
        std::fs::write(&tmp, s.health_exclusions.to_toml_string())
            .and_then(|()| std::fs::rename(&tmp, &path))
    };
    if let Err(e) = result {
        s.messages.error(format!(
            "cannot save the exclusions to {}: {e}",
            path.display()
        ));
    }
}

/// Reads the open session's `exclusions.toml`, if it has one.
fn load_exclusions(s: &mut AppState) {
    let Some(active) = &s.session else {
        return;
    };
    let path = active.session.dir().join(crate::session::EXCLUSIONS_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return,
        Err(e) => {
            s.messages
                .warn(format!("cannot read {}: {e}", path.display()));
            return;
        }
    };
    match crate::health::SuggestedExclusions::from_toml_str(&text, &path.display().to_string()) {
        Ok(exclusions) => {
            if !exclusions.is_empty() {
                s.messages.info(format!(
                    "{} exclusions from {} apply to the next fit",
                    exclusions.items.len(),
                    path.display()
                ));
            }
            s.health_exclusions = exclusions;
        }
        Err(e) => s.messages.warn(format!("exclusions ignored: {e}")),
    }
}

/// Forgets everything derived from the open session (on opening, creating or closing one):
/// fits, evaluations, health findings and exclusions (indices into this session's poses and
/// channels), exports.
fn clear_results(s: &mut AppState) {
    s.health = None;
    s.health_job = None;
    s.health_exclusions = Default::default();
    s.report_job = None;
    s.exported.clear();
    s.fit = None;
    s.calibration = None;
    s.calibration_input = None;
    s.fit_summary = None;
    s.evaluation = None;
    s.evaluation_job = None;
    s.tracker = None;
    s.calibration_options = None;
    clear_validation(s);
}

/// Forgets the cross-validation and Cramér–Rao map of the previous calibration (a running
/// cross-validation is cancelled and joined).
fn clear_validation(s: &mut AppState) {
    s.cross_validation = None;
    s.cross_validation_job = None;
    s.cramer_rao = None;
    s.cramer_rao_job = None;
}

/// The first pending step after `i`, wrapping around to the start.
fn next_pending_after(active: &ActiveSession, i: usize) -> Option<usize> {
    let n = active.step_count();
    (1..=n)
        .map(|k| (i + k) % n)
        .find(|&j| active.step_states.get(j) == Some(&crate::session::StepState::Pending))
}

fn open_session_dialog(state: &AppState) -> Command {
    Command::OpenDialog(DialogRequest {
        purpose: DialogPurpose::OpenSession,
        directory: Some(state.persisted.settings.sessions_dir.clone()),
        file_name: None,
    })
}

/// Creates `sessions_dir/<name>` from the form.
pub fn create_session(sessions_dir: &Path, form: &NewSessionForm) -> anyhow::Result<Session> {
    let rig_path = (!form.rig_path.trim().is_empty()).then(|| PathBuf::from(form.rig_path.trim()));
    let rig = Rig::load_or_default(rig_path.as_deref())?;
    let protocol_path =
        (!form.protocol_path.trim().is_empty()).then(|| PathBuf::from(form.protocol_path.trim()));
    let protocol = Protocol::load_or_default(protocol_path.as_deref())?;
    let dir = sessions_dir.join(folder_name_for(&form.name));
    let meta = SessionMeta {
        name: form.name.trim().to_string(),
        operator: form.operator.trim().to_string(),
        notes: form.notes.clone(),
        created: String::new(),
        source: form.source.describe(),
    };
    Ok(Session::create(&dir, meta, &rig, &protocol)?)
}

/// Serial ports on this computer (path, label); a failure is logged and gives an empty list.
fn list_ports(messages: &mut crate::gui::state::Messages) -> Vec<(String, String)> {
    match crate::gui::sources::list_ports() {
        Ok(ports) => ports,
        Err(e) => {
            messages.warn(format!("cannot list serial ports: {e}"));
            Vec::new()
        }
    }
}

fn banner_fill(severity: Severity) -> egui::Color32 {
    match severity {
        Severity::Info => colors::ACCENT,
        Severity::Warning => colors::WARN.gamma_multiply(0.9),
        Severity::Error => colors::FAIL,
    }
}

fn top_bar(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    ui.horizontal(|ui| {
        ui.label(
            RichText::new("magcal")
                .size(18.0)
                .strong()
                .color(colors::ACCENT),
        );
        ui.separator();
        for view in View::ALL {
            let tip = format!("{} (Ctrl+{})", view.tooltip(), view.shortcut_digit());
            if ui
                .selectable_label(state.view == view, RichText::new(view.title()).size(15.0))
                .on_hover_text(tip)
                .clicked()
            {
                commands.push(Command::Navigate(view));
            }
        }
        ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
            if ui
                .selectable_label(state.persisted.settings.show_help, "Help")
                .on_hover_text("Shortcuts and a walk-through (F1)")
                .clicked()
            {
                commands.push(Command::ToggleHelp);
            }
            if ui
                .selectable_label(state.persisted.settings.show_log, "Log")
                .on_hover_text("Every message of this run (Ctrl+L)")
                .clicked()
            {
                commands.push(Command::ToggleLog);
            }
            let dark = state.persisted.settings.dark_mode;
            if ui
                .button(if dark { "Light" } else { "Dark" })
                .on_hover_text(if dark { "Light theme" } else { "Dark theme" })
                .clicked()
            {
                commands.push(Command::SetDarkMode(!dark));
            }
        });
    });
}

fn status_bar(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    ui.horizontal(|ui| {
        match &state.session {
            Some(active) => {
                ui.label(format!(
                    "Session {} — {} / {} steps captured",
                    active.session.meta.name,
                    active.captured_count(),
                    active.step_count()
                ))
                .on_hover_text(active.session.dir().display().to_string());
            }
            None => {
                ui.label(RichText::new("No session").color(colors::MUTED));
            }
        }
        ui.separator();
        match &state.source {
            Some(acq) => {
                let link = acq.link_state(Instant::now());
                crate::gui::widgets::status_chip(
                    ui,
                    views::live::link_color(&link),
                    format!(
                        "{} — {} — {:.0} frames/s",
                        acq.choice.kind_name(),
                        views::live::link_text(&link),
                        acq.status.stats.frame_rate_hz
                    ),
                );
                if !acq.live.saturated_channels.is_empty() {
                    ui.label(
                        RichText::new(format!("▲ {} saturated", acq.live.saturated_channels.len()))
                            .color(colors::WARN),
                    );
                }
            }
            None => {
                ui.label(RichText::new("No source").color(colors::MUTED));
            }
        }
        if let Some(p) = state.capture_progress() {
            ui.separator();
            ui.add(
                egui::ProgressBar::new(p.fraction())
                    .desired_width(160.0)
                    .text(format!("capturing {}/{}", p.frames_done, p.frames_needed)),
            );
        }
        ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
            let errors = state
                .messages
                .log
                .iter()
                .filter(|e| e.severity == Severity::Error)
                .count();
            let text = format!("{} messages, {errors} errors", state.messages.log.len());
            if ui
                .add(egui::Label::new(text).sense(egui::Sense::click()))
                .on_hover_text("Show the log (Ctrl+L)")
                .clicked()
            {
                commands.push(Command::ToggleLog);
            }
        });
    });
}

fn log_panel(ui: &mut Ui, state: &AppState) {
    egui::ScrollArea::vertical()
        .stick_to_bottom(true)
        .auto_shrink([false, false])
        .show(ui, |ui| {
            for entry in &state.messages.log {
                let color = match entry.severity {
                    Severity::Info => ui.visuals().text_color(),
                    Severity::Warning => colors::WARN,
                    Severity::Error => colors::FAIL,
                };
                ui.label(
                    RichText::new(format!(
                        "{}  {}",
                        entry.at.format("%H:%M:%S"),
                        entry.message
                    ))
                    .monospace()
                    .color(color),
                );
            }
        });
}

/// Adapts [`Workbench`] to eframe: persistence through eframe storage.
pub struct MagcalApp {
    pub workbench: Workbench,
}

impl MagcalApp {
    /// `session`, when given, is opened instead of the last session.
    pub fn new(cc: &eframe::CreationContext<'_>, session: Option<PathBuf>) -> Self {
        crate::gui::setup_context(&cc.egui_ctx);
        let mut persisted: Persisted = cc
            .storage
            .and_then(|s| eframe::get_value(s, STORAGE_KEY))
            .unwrap_or_default();
        if session.is_some() {
            persisted.last_session = session;
        }
        let mut workbench = Workbench::new(persisted, DialogProvider::Native);
        workbench.state.messages.echo_to_stderr = true;
        Self { workbench }
    }
}

impl eframe::App for MagcalApp {
    fn logic(&mut self, ctx: &egui::Context, _frame: &mut eframe::Frame) {
        self.workbench.logic(ctx);
    }

    fn ui(&mut self, ui: &mut Ui, _frame: &mut eframe::Frame) {
        let ctx = ui.ctx().clone();
        self.workbench.ui(ui);
        self.workbench.apply_all(&ctx);
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        eframe::set_value(storage, STORAGE_KEY, &self.workbench.state.persisted);
    }
}

//! The workbench as a dispatcher (split across files the way rerun splits its `App`): this
//! file holds [`Workbench`] and the order of a frame; each area applies its own commands
//! (`session_commands`, `source_commands`, `capture_commands`, `fit_commands`,
//! `validation_commands`, `health_commands`, `export_commands`) and `chrome` draws the frame
//! around the views. [`Workbench`] is toolkit-host agnostic (eframe in `run`, kittest in
//! tests); [`MagcalApp`] adapts it to `eframe::App`.
//!
//! A frame: poll the frame source, the session's tasks and the tracker (completions land in
//! the results), handle the shortcuts of [`UiCommand::all`], draw (views push commands), then
//! apply the commands in one place.

mod capture_commands;
mod chrome;
mod export_commands;
mod fit_commands;
mod freehand_commands;
mod health_commands;
mod session_commands;
mod source_commands;
mod validation_commands;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use egui::Ui;

use crate::command::{Command, Commands};
use crate::dialog::{DialogAnswer, DialogProvider, DialogPurpose, Dialogs};
use crate::settings::{Persisted, STORAGE_KEY, SourceChoice, View};
use crate::state::AppState;
use crate::tasks::{Completion, Wake};
use crate::ui_command::{Scope, UiCommand};
use crate::views::{ScreenContext, ViewStates};
use magcal_core::acquisition::source::FrameSource;
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::Session;

pub use session_commands::create_session;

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
    /// How often worker threads may wake the UI (the current screen's pace).
    wake_pace: crate::repaint::WakePace,
    /// Commands applied on the first frame, after the last session is reopened.
    pub startup_commands: Vec<Command>,
}

/// How the window starts (`magcal gui` options): a session to open, then optionally a source
/// to connect, a screen to show and a fit to run, so a scripted run (`tools/window-cpu.sh`)
/// puts the window in a state without clicking.
#[derive(Debug, Clone, Default)]
pub struct Startup {
    pub session: Option<PathBuf>,
    pub connect: Option<SourceChoice>,
    pub view: Option<View>,
    /// A fit to start: its method and (paper) iterations.
    pub fit: Option<(magcal_core::calibration::Method, usize)>,
}

impl Startup {
    /// The commands that bring the window there, in order (after the session opens).
    pub fn commands(&self) -> Vec<Command> {
        let mut commands = Vec::new();
        commands.extend(self.connect.clone().map(Command::Connect));
        commands.extend(self.view.map(Command::Navigate));
        if let Some((method, iterations)) = self.fit {
            commands.push(Command::SetFitOptions { method, iterations });
            commands.push(Command::StartFit);
        }
        commands
    }
}

/// Opens the source a [`SourceChoice`] describes, for the given rig.
pub type SourceOpener = Box<dyn Fn(&SourceChoice, &Rig) -> anyhow::Result<Box<dyn FrameSource>>>;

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
            source_opener: Box::new(crate::sources::open_source),
            repaint_ctx: None,
            wake_pace: Default::default(),
            startup_commands: Vec::new(),
        }
    }

    /// Queues a command, applied at the end of the next frame (as if a view had pushed it).
    pub fn push(&mut self, command: Command) {
        self.commands.push(command);
    }

    /// One frame: polling, shortcuts, drawing, then the commands the views pushed.
    pub fn frame(&mut self, ui: &mut Ui) {
        let ctx = ui.ctx().clone();
        self.logic(&ctx);
        self.ui(ui);
        self.apply_all(&ctx);
    }

    /// A wake-up for worker threads: asks the UI for a frame within the current screen's
    /// pace ([`crate::repaint::WakePace`]), so a worker that reports often (a fit, the
    /// tracker) does not make the window draw at its rate on a screen that does not show it.
    fn wake(&self) -> Wake {
        let ctx = self.repaint_ctx.clone();
        let pace = self.wake_pace.clone();
        Arc::new(move || {
            if let Some(ctx) = &ctx {
                ctx.request_repaint_after(pace.interval());
            }
        })
    }

    /// Non-drawing work: first-frame setup, dialog answers, sources, tasks, shortcuts.
    pub fn logic(&mut self, ctx: &egui::Context) {
        let now_s = ctx.input(|i| i.time);
        self.state.frame_rate.record(now_s);
        if let Some(run) = self
            .state
            .session
            .as_mut()
            .and_then(|a| a.tasks.fit.as_mut())
        {
            run.ui_frames.record(now_s, &self.state.frame_rate);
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
            // An older version stored sessions relative to the folder it ran in.
            let here = std::env::current_dir().ok();
            for line in self
                .state
                .persisted
                .resolve_relative_sessions(here.as_deref())
            {
                self.state.messages.warn(line);
            }
            if let Some(dir) = self.state.persisted.last_session.clone()
                && Session::is_session_dir(&dir)
            {
                self.commands.push(Command::OpenSession(dir));
            }
            for command in std::mem::take(&mut self.startup_commands) {
                self.commands.push(command);
            }
        }
        let answers = self.dialogs.poll();
        if !answers.is_empty() {
            // The answer is applied after this frame is drawn: draw once more to show what it
            // did (a path chosen, or the "no file dialog" banner and its strip), else the
            // window shows it only at the next input.
            ctx.request_repaint();
        }
        for answer in answers {
            self.commands.push(Command::DialogAnswered(answer));
        }
        self.poll_source();
        self.poll_freehand();
        self.poll_tasks();
        self.poll_tracker();
        self.auto_capture();
        self.shortcuts(ctx);
        // Draw again only as often as what this screen shows live needs (repaint.rs).
        let live = crate::repaint::live(&self.state, Instant::now());
        self.wake_pace.set(live);
        if let Some(interval) = live.interval() {
            ctx.request_repaint_after(interval);
        }
    }

    /// Hands each finished task's typed completion to its area.
    fn poll_tasks(&mut self) {
        let Some(active) = &mut self.state.session else {
            return;
        };
        for completion in active.tasks.poll() {
            match completion {
                Completion::Fit { run, outcome } => self.fit_finished(*run, outcome),
                Completion::Evaluation {
                    result,
                    basis,
                    seconds,
                } => self.evaluation_finished(result, basis, seconds),
                Completion::Health { result, basis } => self.health_finished(result, basis),
                Completion::CrossValidation {
                    result,
                    basis,
                    seconds,
                } => self.cross_validation_finished(result, basis, seconds),
                Completion::CramerRao { result, basis } => self.cramer_rao_finished(result, basis),
                Completion::Report {
                    result,
                    basis,
                    seconds,
                } => self.report_finished(result, basis, seconds),
            }
        }
    }

    /// The keys of the one command table, in their scopes.
    fn shortcuts(&mut self, ctx: &egui::Context) {
        let text_focus = ctx.egui_wants_keyboard_input();
        let protocol = self.state.view == View::Protocol && self.state.session.is_some();
        let mut fired = Vec::new();
        ctx.input_mut(|input| {
            for command in UiCommand::all() {
                let active = match command.scope() {
                    Scope::Global => true,
                    Scope::NoTextFocus => !text_focus,
                    Scope::Protocol => protocol && !text_focus,
                };
                if active
                    && command
                        .shortcuts()
                        .iter()
                        .any(|s| input.consume_shortcut(s))
                {
                    fired.push(command);
                }
            }
        });
        for command in fired {
            if let Some(c) = command.command(&self.state) {
                self.commands.push(c);
            }
        }
    }

    /// Draws the top bar, banner, status bar, side panels and the current view.
    pub fn ui(&mut self, ui: &mut Ui) {
        let mut cx = ScreenContext {
            state: &self.state,
            views: &mut self.views,
            commands: &mut self.commands,
        };
        chrome::draw(ui, &mut cx);
        self.state.scroll_to_current = false;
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

    /// Applies one command by handing it to its area. Failures go to the banner and log;
    /// nothing here panics.
    pub fn apply(&mut self, ctx: &egui::Context, command: Command) {
        if self.repaint_ctx.is_none() {
            self.repaint_ctx = Some(ctx.clone());
        }
        if self.refused_read_only(&command) {
            return;
        }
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
            Command::SetKeepAllRawFrames(keep) => {
                s.persisted.settings.keep_all_raw_frames = keep;
                if let Some(acq) = &mut s.source {
                    acq.keep_all_raw = keep;
                    acq.sync_raw_log_pause();
                }
            }
            Command::DismissBanner => s.messages.banner = None,
            Command::DismissPathPrompt => s.path_prompt = None,
            Command::RepairSession => self.repair_session(),
            Command::RetrySave => self.retry_unsaved(),
            Command::OpenDialog(request) => {
                if let Err(e) = self.dialogs.request(request, {
                    let wake = self.wake();
                    move || wake()
                }) {
                    self.state.messages.error(format!("{e:#}"));
                }
            }
            Command::DialogAnswered(answer) => self.dialog_answered(answer),

            Command::UpdateNewSessionForm(form) => s.persisted.new_session = form,
            Command::CreateSession(form) => self.create_session_from(form),
            Command::OpenSession(dir) => self.open_session(dir),
            Command::CloseSession => self.close_session(),
            Command::ForgetRecent(dir) => self.forget_recent(&dir),

            Command::Connect(choice) => self.connect(choice),
            Command::Disconnect => self.disconnect(),
            Command::RefreshPorts => self.refresh_ports(),

            Command::GotoStep(i) => self.goto_step(i),
            Command::PreviousStep => self.previous_step(),
            Command::SkipStep => self.skip_step(),
            Command::StartCapture => self.start_capture(),
            Command::CancelCapture => self.cancel_capture(),
            Command::CaptureAnyway => self.capture_anyway(),
            Command::SetPoseTolerance {
                position_mm,
                angle_deg,
            } => {
                s.persisted.settings.pose_tolerance_mm = position_mm;
                s.persisted.settings.pose_tolerance_deg = angle_deg;
            }
            Command::SetAutoCapture(on) => self.set_auto_capture(on),

            Command::SetFitOptions { method, iterations } => {
                s.persisted.settings.fit_method = method;
                s.persisted.settings.fit_iterations = iterations.max(1);
            }
            Command::SetBundleOptions {
                loss,
                prior_position_mm,
                prior_angle_deg,
                estimate_placement,
                estimate_offsets,
                per_orientation_axis,
            } => {
                let settings = &mut s.persisted.settings;
                settings.estimate_offsets = estimate_offsets;
                settings.per_orientation_axis = per_orientation_axis;
                settings.robust_loss = loss;
                settings.prior_position_mm = prior_position_mm;
                settings.prior_angle_deg = prior_angle_deg;
                settings.estimate_placement = estimate_placement;
            }
            Command::StartFit => self.start_fit(),
            Command::CancelFit => self.cancel_fit(),
            Command::ActivateFit(index) => self.activate_fit(index),

            Command::Evaluate => self.start_evaluation(),
            Command::RunCrossValidation => self.start_cross_validation(),
            Command::CancelCrossValidation => self.cancel_cross_validation(),
            Command::ComputeCramerRao { spacing_m } => self.start_cramer_rao(spacing_m),

            Command::TrackWithCalibration => self.track_with_calibration(),
            Command::StopTracking => self.stop_tracking(),
            Command::PublishFixes(address) => self.publish_fixes(address.as_deref()),
            Command::TrackBaseline(seconds) => {
                if let Some(tracker) = &mut self.state.tracker {
                    tracker.start_baseline(seconds);
                }
            }
            Command::TrackReZero(options) => {
                if let Some(tracker) = &mut self.state.tracker {
                    tracker.set_rezero(options);
                }
            }

            Command::RunHealthCheck => self.start_health(),
            Command::RecapturePose(pose_index) => self.recapture_pose(pose_index),
            Command::Exclude { target, reason } => self.exclude(target, reason),
            Command::ClearExclusions => self.clear_exclusions(),
            Command::Freehand(command) => self.apply_freehand(command),
        }
    }

    fn dialog_answered(&mut self, answer: DialogAnswer) {
        let Some(path) = answer.path else {
            if answer.could_not_open {
                // Say so on screen and ask for the path instead (the frame's prompt).
                self.state.messages.warn(format!(
                    "{NO_DIALOG_MESSAGE} ({}): type the path in the strip below{}",
                    answer.purpose.title().to_lowercase(),
                    answer.purpose.alternative()
                ));
                self.state.path_prompt = Some(answer.purpose);
            } else {
                self.state.messages.info(format!(
                    "no file chosen ({}): cancelled",
                    answer.purpose.title().to_lowercase()
                ));
            }
            return;
        };
        if self.state.path_prompt == Some(answer.purpose) {
            self.state.path_prompt = None;
            self.views.typed_path.clear();
            // The path came: "no file dialog could open" is answered (what the path is used
            // for says its own success or failure).
            if self
                .state
                .messages
                .banner
                .as_ref()
                .is_some_and(|b| b.message.starts_with(NO_DIALOG_MESSAGE))
            {
                self.state.messages.banner = None;
            }
        }
        // Absolute from here on: what is written, logged and remembered says where it is
        // wherever the workbench is launched from next.
        let path = crate::settings::absolute_path(&path);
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
                    // A serial source reads at the rig's link baud unless typed otherwise.
                    if let SourceChoice::Serial { baud, .. } = &mut s.persisted.new_session.source {
                        *baud = rig.link.baud;
                    }
                    s.persisted.new_session.rig_path = path_text.clone();
                    s.form_rig = Some((path_text, rig));
                }
                Err(e) => s.messages.error(format!("{:#}", anyhow::Error::new(e))),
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
                Err(e) => s.messages.error(format!("{:#}", anyhow::Error::new(e))),
            },
            DialogPurpose::ReplayFile => {
                s.persisted.new_session.source = SourceChoice::Replay { path };
            }
            DialogPurpose::SaveBundle => self.save_bundle(&path),
            DialogPurpose::SaveReport => self.start_report(&path),
            DialogPurpose::OpenBundle => self.load_bundle(&path),
        }
    }
}

/// How the warning that no file dialog could open begins (the banner goes once a path came).
const NO_DIALOG_MESSAGE: &str = "No file dialog could open here";

/// Adapts [`Workbench`] to eframe: persistence through eframe storage.
pub struct MagcalApp {
    pub workbench: Workbench,
}

impl MagcalApp {
    /// `startup.session`, when given, is opened instead of the last session.
    pub fn new(cc: &eframe::CreationContext<'_>, startup: Startup) -> Self {
        crate::setup_context(&cc.egui_ctx);
        let mut persisted: Persisted = cc
            .storage
            .and_then(|s| eframe::get_value(s, STORAGE_KEY))
            .unwrap_or_default();
        if startup.session.is_some() {
            persisted.last_session = startup.session.clone();
        }
        let mut workbench = Workbench::new(persisted, DialogProvider::Native);
        workbench.startup_commands = startup.commands();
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

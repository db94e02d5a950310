//! Commands the operator gives with a key or a button, each owning its shortcut, label,
//! tooltip and whether it can run now (after rerun's `re_ui/src/command/ui_command.rs`). The
//! one table [`UiCommand::all`] feeds the key handling (`app/mod.rs`), the Help panel, the
//! top bar and the buttons the screens draw with [`UiCommand::button`] (`command_button.rs`),
//! so a command's text, keys and enabled state are written once.

use egui::{Key, KeyboardShortcut, Modifiers};

use crate::command::Command;
use crate::dialog::{DialogAnswer, DialogPurpose, DialogRequest};
use crate::settings::View;
use crate::state::AppState;
use magcal_core::evaluation;
use magcal_core::session::StepState;

/// Where a shortcut works.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// Anywhere, even while a text field has focus.
    Global,
    /// Anywhere, unless a text field has focus.
    NoTextFocus,
    /// On the protocol screen with a session open, unless a text field has focus.
    Protocol,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UiCommand {
    ToggleHelp,
    ToggleLog,
    ToggleDarkMode,
    NewSession,
    OpenSession,
    CloseSession,
    Show(View),
    /// Cancel a running capture or stop a freehand recording; otherwise dismiss the banner.
    CancelOrDismiss,
    Capture,
    SkipStep,
    PreviousStep,
    RedoStep,
    ToggleAutoCapture,
    /// Open the source chosen on the Start screen.
    Connect,
    /// Close the connected source and open it again.
    Reconnect,
    Disconnect,
    StartFit,
    CancelFit,
    Evaluate,
    RunCrossValidation,
    CancelCrossValidation,
    RunHealthCheck,
    ClearExclusions,
    TrackWithCalibration,
    StopTracking,
    /// Save the bundle where a file dialog says.
    SaveBundle,
    /// Save the bundle into the session folder (no dialog: works where none can open).
    SaveBundleInSession,
    WriteReport,
    WriteReportInSession,
    /// Open the session again (a read-only window, once the other holder has closed it).
    ReopenSession,
    RepairSession,
    RetrySave,
    /// Hide the banner's message (it stays in the log).
    DismissBanner,
    /// Capture the current step although the capture check holds it (SPEC §5.1).
    CaptureAnyway,
    /// Track with a saved bundle a file dialog picks.
    LoadBundle,
}

const fn ctrl(key: Key) -> KeyboardShortcut {
    KeyboardShortcut::new(Modifiers::COMMAND, key)
}

const fn plain(key: Key) -> KeyboardShortcut {
    KeyboardShortcut::new(Modifiers::NONE, key)
}

/// Ctrl + the screen's position in the top bar (Ctrl+1 … Ctrl+8).
const SCREEN_KEYS: [Key; View::ALL.len()] = [
    Key::Num1,
    Key::Num2,
    Key::Num3,
    Key::Num4,
    Key::Num5,
    Key::Num6,
    Key::Num7,
    Key::Num8,
];

/// Why a command cannot run now, as its button says on hover.
pub type Unavailable = String;

impl UiCommand {
    /// Every command: those with keys in the order Help lists them, then the buttons' own.
    pub fn all() -> Vec<UiCommand> {
        let mut all = vec![UiCommand::ToggleHelp];
        all.extend(View::ALL.map(UiCommand::Show));
        all.extend([
            UiCommand::NewSession,
            UiCommand::OpenSession,
            UiCommand::ToggleLog,
            UiCommand::Capture,
            UiCommand::CancelOrDismiss,
            UiCommand::SkipStep,
            UiCommand::PreviousStep,
            UiCommand::RedoStep,
            UiCommand::ToggleAutoCapture,
            UiCommand::ToggleDarkMode,
            UiCommand::CloseSession,
            UiCommand::Connect,
            UiCommand::Reconnect,
            UiCommand::Disconnect,
            UiCommand::StartFit,
            UiCommand::CancelFit,
            UiCommand::Evaluate,
            UiCommand::RunCrossValidation,
            UiCommand::CancelCrossValidation,
            UiCommand::RunHealthCheck,
            UiCommand::ClearExclusions,
            UiCommand::TrackWithCalibration,
            UiCommand::StopTracking,
            UiCommand::SaveBundle,
            UiCommand::SaveBundleInSession,
            UiCommand::WriteReport,
            UiCommand::WriteReportInSession,
            UiCommand::ReopenSession,
            UiCommand::RepairSession,
            UiCommand::RetrySave,
            UiCommand::DismissBanner,
            UiCommand::CaptureAnyway,
            UiCommand::LoadBundle,
        ]);
        all
    }

    /// The commands that have keys, in the order Help lists them.
    pub fn with_keys() -> Vec<UiCommand> {
        Self::all()
            .into_iter()
            .filter(|c| !c.shortcuts().is_empty())
            .collect()
    }

    /// The keys, main one first (none: a button's own command).
    pub fn shortcuts(self) -> Vec<KeyboardShortcut> {
        match self {
            UiCommand::ToggleHelp => vec![plain(Key::F1)],
            UiCommand::ToggleLog => vec![ctrl(Key::L)],
            UiCommand::NewSession => vec![ctrl(Key::N)],
            UiCommand::OpenSession => vec![ctrl(Key::O)],
            UiCommand::Show(view) => {
                let i = View::ALL.iter().position(|v| *v == view).unwrap_or(0);
                vec![ctrl(SCREEN_KEYS[i])]
            }
            UiCommand::CancelOrDismiss => vec![plain(Key::Escape)],
            UiCommand::Capture => vec![plain(Key::Space)],
            UiCommand::SkipStep => vec![plain(Key::ArrowRight), plain(Key::N)],
            UiCommand::PreviousStep => vec![plain(Key::ArrowLeft), plain(Key::B)],
            UiCommand::RedoStep => vec![plain(Key::R)],
            UiCommand::ToggleAutoCapture => vec![plain(Key::A)],
            UiCommand::ToggleDarkMode
            | UiCommand::CloseSession
            | UiCommand::Connect
            | UiCommand::Reconnect
            | UiCommand::Disconnect
            | UiCommand::StartFit
            | UiCommand::CancelFit
            | UiCommand::Evaluate
            | UiCommand::RunCrossValidation
            | UiCommand::CancelCrossValidation
            | UiCommand::RunHealthCheck
            | UiCommand::ClearExclusions
            | UiCommand::TrackWithCalibration
            | UiCommand::StopTracking
            | UiCommand::SaveBundle
            | UiCommand::SaveBundleInSession
            | UiCommand::WriteReport
            | UiCommand::WriteReportInSession
            | UiCommand::ReopenSession
            | UiCommand::RepairSession
            | UiCommand::RetrySave
            | UiCommand::DismissBanner
            | UiCommand::CaptureAnyway
            | UiCommand::LoadBundle => Vec::new(),
        }
    }

    /// The main key, if the command has one.
    pub fn shortcut(self) -> Option<KeyboardShortcut> {
        self.shortcuts().first().copied()
    }

    pub fn scope(self) -> Scope {
        match self {
            UiCommand::CancelOrDismiss => Scope::NoTextFocus,
            UiCommand::Capture
            | UiCommand::SkipStep
            | UiCommand::PreviousStep
            | UiCommand::RedoStep
            | UiCommand::ToggleAutoCapture => Scope::Protocol,
            _ => Scope::Global,
        }
    }

    /// What Help says the command does.
    pub fn label(self) -> String {
        match self {
            UiCommand::ToggleHelp => "Show or hide this help".into(),
            UiCommand::ToggleLog => "Show or hide the log".into(),
            UiCommand::ToggleDarkMode => "Switch between the light and dark theme".into(),
            UiCommand::NewSession => "New session (Start screen)".into(),
            UiCommand::OpenSession => "Open a session folder".into(),
            UiCommand::CloseSession => "Close the session".into(),
            UiCommand::Show(view) => format!("{} screen", view.title()),
            UiCommand::CancelOrDismiss => {
                "Cancel a running capture or stop a freehand recording; otherwise dismiss the \
                 banner"
                    .into()
            }
            UiCommand::Capture => "Protocol: capture the current step".into(),
            UiCommand::SkipStep => "Protocol: next step (skip)".into(),
            UiCommand::PreviousStep => "Protocol: previous step".into(),
            UiCommand::RedoStep => "Protocol: redo the current step".into(),
            UiCommand::ToggleAutoCapture => "Protocol: toggle auto-capture".into(),
            UiCommand::Connect => "Connect the source chosen on the Start screen".into(),
            UiCommand::Reconnect => "Reconnect the source".into(),
            UiCommand::Disconnect => "Disconnect the source".into(),
            UiCommand::StartFit => "Fit: run the calibration".into(),
            UiCommand::CancelFit => "Fit: cancel the running fit".into(),
            UiCommand::Evaluate => "Error maps: evaluate before and after".into(),
            UiCommand::RunCrossValidation => "Error maps: run the cross-validation".into(),
            UiCommand::CancelCrossValidation => "Error maps: cancel the cross-validation".into(),
            UiCommand::RunHealthCheck => "Health: run the sensor health check".into(),
            UiCommand::ClearExclusions => "Health: clear the exclusions".into(),
            UiCommand::TrackWithCalibration => "Track with the session's active fit".into(),
            UiCommand::StopTracking => "Stop tracking".into(),
            UiCommand::SaveBundle => "Export: save the bundle".into(),
            UiCommand::SaveBundleInSession => "Export: save the bundle into the session".into(),
            UiCommand::WriteReport => "Export: write the report".into(),
            UiCommand::WriteReportInSession => "Export: write the report into the session".into(),
            UiCommand::ReopenSession => "Reopen the session".into(),
            UiCommand::RepairSession => "Repair the session's torn or damaged lines".into(),
            UiCommand::RetrySave => "Save the kept capture again".into(),
            UiCommand::DismissBanner => "Dismiss the banner".into(),
            UiCommand::CaptureAnyway => {
                "Protocol: capture the step although the check holds it".into()
            }
            UiCommand::LoadBundle => "Track: load a calibration bundle".into(),
        }
    }

    /// The text on the command's button (or tab, or checkbox), as the state makes it.
    pub fn text(self, state: &AppState) -> String {
        match self {
            UiCommand::ToggleHelp => "Help".into(),
            UiCommand::ToggleLog => "Log".into(),
            UiCommand::ToggleDarkMode if state.persisted.settings.dark_mode => "Light".into(),
            UiCommand::ToggleDarkMode => "Dark".into(),
            UiCommand::NewSession => "Go to Start".into(),
            UiCommand::OpenSession => "Open session folder…".into(),
            UiCommand::CloseSession => "Close session".into(),
            UiCommand::Show(view) => format!("Go to {} ▶", view.title()),
            UiCommand::CancelOrDismiss
                if recording_freehand(state) || current_step_is_freehand(state) =>
            {
                "■ Stop recording".into()
            }
            UiCommand::CancelOrDismiss => "Cancel".into(),
            // A freehand step records (SPEC §5.2): more of it is added to what is filed.
            UiCommand::Capture if recording_freehand(state) => "● Recording…".into(),
            UiCommand::Capture if current_step_is_freehand(state) => {
                let filed = state
                    .session
                    .as_ref()
                    .map_or(0, |a| crate::freehand::filed_count(&a.session));
                if filed > 0 {
                    "● Record more".into()
                } else {
                    "● Start recording".into()
                }
            }
            UiCommand::Capture if current_step_state(state).is_some_and(captured) => {
                "Capture again".into()
            }
            UiCommand::Capture => "Capture".into(),
            UiCommand::SkipStep => "Skip ▶".into(),
            UiCommand::PreviousStep => "◀ Back".into(),
            UiCommand::RedoStep => "↺ Redo".into(),
            UiCommand::ToggleAutoCapture => "Auto-capture when stable".into(),
            UiCommand::Connect => "Connect".into(),
            UiCommand::Reconnect => "Reconnect".into(),
            UiCommand::Disconnect => "Disconnect".into(),
            UiCommand::StartFit if session_is_freehand(state) => "Fit freehand".into(),
            UiCommand::StartFit => "Run fit".into(),
            UiCommand::CancelFit => "Cancel fit".into(),
            UiCommand::Evaluate => "Evaluate".into(),
            UiCommand::RunCrossValidation => "Run cross-validation".into(),
            UiCommand::CancelCrossValidation => "Cancel cross-validation".into(),
            UiCommand::RunHealthCheck => {
                // The check is against the active fit, named (the one Track and Export use).
                match state
                    .results()
                    .and_then(|r| r.fit.as_ref())
                    .map(|f| &f.value)
                {
                    Some(fit) => match fit.id {
                        Some(id) => format!(
                            "Check against the active fit (fit {id}, {})",
                            fit.method_name()
                        ),
                        None => format!(
                            "Check against the active fit ({}, not saved)",
                            fit.method_name()
                        ),
                    },
                    None => "Check health (captures only; fit for gain, axes and residual checks)"
                        .into(),
                }
            }
            UiCommand::ClearExclusions => "Clear exclusions".into(),
            UiCommand::TrackWithCalibration => "Track with this calibration".into(),
            UiCommand::StopTracking => "Stop tracking".into(),
            UiCommand::SaveBundle => "Save bundle…".into(),
            UiCommand::SaveBundleInSession => "Save into the session folder".into(),
            UiCommand::WriteReport => "Write report…".into(),
            UiCommand::WriteReportInSession => "Write into the session folder".into(),
            UiCommand::ReopenSession => "Reopen".into(),
            UiCommand::RepairSession => "Repair (keeps a backup)".into(),
            UiCommand::RetrySave => "Retry saving".into(),
            UiCommand::DismissBanner => "Dismiss".into(),
            UiCommand::CaptureAnyway => "Capture anyway".into(),
            UiCommand::LoadBundle => "Load bundle…".into(),
        }
    }

    /// The text of the command as a tab of the top bar: a screen's title, else [`Self::text`].
    pub fn tab_text(self, state: &AppState) -> String {
        match self {
            UiCommand::Show(view) => view.title().into(),
            other => other.text(state),
        }
    }

    /// What the command does, as its button says on hover (before the keys).
    fn description(self, state: &AppState) -> String {
        match self {
            UiCommand::Show(view) => view.tooltip().into(),
            UiCommand::ToggleHelp => "Shortcuts and a walk-through".into(),
            UiCommand::ToggleLog => "Every message of this run".into(),
            UiCommand::ToggleDarkMode if state.persisted.settings.dark_mode => "Light theme".into(),
            UiCommand::ToggleDarkMode => "Dark theme".into(),
            UiCommand::NewSession => "Create a new session or open one".into(),
            UiCommand::OpenSession => "Open any session folder (one with a session.toml); \
                                       resumes at the first missing step"
                .into(),
            UiCommand::CloseSession => "Close it (everything captured is already on disk)".into(),
            UiCommand::CancelOrDismiss if recording_freehand(state) => {
                "Stop here: what was kept stays filed in the session".into()
            }
            UiCommand::CancelOrDismiss => "Stop averaging; nothing is saved".into(),
            UiCommand::Capture if current_step_is_freehand(state) => {
                let seconds = state
                    .session
                    .as_ref()
                    .and_then(|a| a.session.protocol.freehand)
                    .map_or(0.0, |f| f.duration_s);
                format!(
                    "Keep frames at a steady rate while the magnet moves, for {seconds:.0} s or \
                     until stopped ({}); each kept capture is filed at once",
                    UiCommand::CancelOrDismiss.keys_text()
                )
            }
            UiCommand::Capture => match current_step(state) {
                Some(step) => format!(
                    "Average {} frames at this step and save them at once",
                    step.frames
                ),
                None => "Average the step's frames and save them at once".into(),
            },
            UiCommand::SkipStep => "Leave this step out and go to the next".into(),
            UiCommand::PreviousStep => "Previous step".into(),
            UiCommand::RedoStep => {
                "Capture this step again; the new capture replaces the old one".into()
            }
            UiCommand::ToggleAutoCapture => {
                "Start the capture by itself once the signal has changed and then held still; \
                 for this session only, off whenever a session opens"
                    .into()
            }
            UiCommand::Connect => "Open the source chosen on the Start screen".into(),
            UiCommand::Reconnect => "Close and open the same source again".into(),
            UiCommand::Disconnect => "Close the source (its reader thread stops)".into(),
            UiCommand::StartFit if session_is_freehand(state) => {
                "Locate every kept frame with the nominal model, then fit the sensors and every \
                 pose together in the frame chosen here, on a worker thread"
                    .into()
            }
            UiCommand::StartFit => {
                "Calibrate from this session's captures on a worker thread".into()
            }
            UiCommand::CancelFit => "Stop the worker; the previous result is kept".into(),
            UiCommand::Evaluate => "Locate every evaluated capture with the nominal and the \
                                    calibrated parameters (cold start)"
                .into(),
            UiCommand::RunCrossValidation => {
                let heights = cross_validation_folds(state)
                    .and_then(Result::ok)
                    .unwrap_or(0);
                format!(
                    "Leave-one-height-out: {heights} fits, each leaves one height out and is \
                     evaluated on it (cold-start localization of the left-out poses against \
                     their nominal poses)"
                )
            }
            UiCommand::CancelCrossValidation => "Stop the running fold; nothing is kept".into(),
            UiCommand::RunHealthCheck => "Look for dead, stuck, noisy, saturated or wrongly \
                                          mounted sensors and misplaced poses"
                .into(),
            UiCommand::ClearExclusions => "Fit with every sensor, channel and pose again".into(),
            UiCommand::TrackWithCalibration => {
                "Localize every frame with the session's active fit".into()
            }
            UiCommand::StopTracking => "Stop the tracker thread".into(),
            UiCommand::SaveBundle => {
                "Write the calibrated array (TOML) that localization and tracking load".into()
            }
            UiCommand::SaveBundleInSession => "Write bundle.toml into the session folder (a \
                                               timestamped name if one exists)"
                .into(),
            UiCommand::WriteReport => {
                "Choose where to save report.html; it is written on a worker thread".into()
            }
            UiCommand::WriteReportInSession => "Write report.html into the session folder (a \
                                                timestamped name if it exists)"
                .into(),
            UiCommand::ReopenSession => "Open the session again: once the other holder has \
                                         closed it, this window can write to it"
                .into(),
            UiCommand::RepairSession => "Copy each file to NAME.bak-TIME beside it (the lines \
                                         set aside stay there), then rewrite it without the \
                                         incomplete or damaged lines"
                .into(),
            UiCommand::RetrySave => {
                "Append the kept capture to the session again (make room first)".into()
            }
            UiCommand::DismissBanner => format!(
                "Hide this message (it stays in the log, {})",
                UiCommand::ToggleLog.keys_text()
            ),
            UiCommand::CaptureAnyway => format!(
                "File these frames under step {} although the check says they are not the \
                 step's; the session notes it ({})",
                state.session.as_ref().map_or(0, |a| a.current_step) + 1,
                magcal_core::session::CAPTURE_CHECKS_FILE
            ),
            UiCommand::LoadBundle => "Track with a saved calibration bundle".into(),
        }
    }

    /// What the button says on hover: what it does, then its keys ("… (Ctrl+4)").
    pub fn tooltip(self, state: &AppState) -> String {
        let what = self.description(state);
        if self.shortcuts().is_empty() {
            what
        } else {
            format!("{what} ({})", self.keys_text())
        }
    }

    /// The keys as Help shows them ("Ctrl+4", "→ / N"; empty without keys).
    pub fn keys_text(self) -> String {
        self.shortcuts()
            .iter()
            .map(format_shortcut)
            .collect::<Vec<_>>()
            .join(" / ")
    }

    /// Whether the command's button is on (a toggle or the shown screen); `None` for one that
    /// is not a toggle.
    pub fn selected(self, state: &AppState) -> Option<bool> {
        let settings = &state.persisted.settings;
        match self {
            UiCommand::ToggleHelp => Some(settings.show_help),
            UiCommand::ToggleLog => Some(settings.show_log),
            UiCommand::Show(view) => Some(state.view == view),
            UiCommand::ToggleAutoCapture => Some(state.auto_capture()),
            _ => None,
        }
    }

    /// Whether the command's button can be pressed now, or why not (what its disabled button
    /// says on hover). Keys do not ask: what they do when a command cannot run is the app's
    /// (a message in the banner, or nothing).
    pub fn availability(self, state: &AppState) -> Result<(), Unavailable> {
        let capturing = state.source.as_ref().is_some_and(|a| a.run.is_some());
        let recording = recording_freehand(state);
        let not_capturing = || {
            if capturing {
                Err("A capture is running".to_string())
            } else if recording {
                Err(format!(
                    "A freehand recording is running: stop it first ({})",
                    UiCommand::CancelOrDismiss.keys_text()
                ))
            } else {
                Ok(())
            }
        };
        let needs_fit = |running: bool, running_text: &str| {
            if running {
                Err(running_text.to_string())
            } else if !state.has_fit() {
                Err("Run the fit first".to_string())
            } else {
                Ok(())
            }
        };
        let tasks = state.tasks();
        // What would write into a session this window has read-only is off (the app refuses
        // it too, for keys).
        let read_only = state.session.as_ref().and_then(|a| a.read_only.as_deref());
        if let Some(refusal) = self.command(state).and_then(|c| c.refusal_in(read_only)) {
            return Err(refusal);
        }
        match self {
            UiCommand::Capture => {
                not_capturing()?;
                frames_arriving(state)
            }
            UiCommand::RedoStep => {
                not_capturing()?;
                frames_arriving(state)?;
                match current_step_state(state) {
                    Some(StepState::Captured { .. } | StepState::Skipped) => Ok(()),
                    _ => Err("This step has not been captured or skipped yet".into()),
                }
            }
            UiCommand::SkipStep => not_capturing(),
            UiCommand::PreviousStep => {
                not_capturing()?;
                match state.session.as_ref() {
                    Some(a) if a.current_step > 0 => Ok(()),
                    _ => Err("This is the first step".into()),
                }
            }
            UiCommand::CancelOrDismiss if !capturing && !recording => {
                Err("Cancels a capture or stops a freehand recording while it runs".into())
            }
            UiCommand::CloseSession if state.session.is_none() => Err("No session is open".into()),
            UiCommand::Connect if state.source.is_some() => {
                Err("A source is connected already".into())
            }
            UiCommand::Reconnect | UiCommand::Disconnect if state.source.is_none() => {
                Err("No source is connected".into())
            }
            UiCommand::StartFit => {
                let freehand_fit = state
                    .session
                    .as_ref()
                    .is_some_and(|a| a.freehand.fit.is_some());
                if tasks.is_some_and(|t| t.fit.is_some()) || freehand_fit {
                    Err("A fit is running".into())
                } else if state
                    .session
                    .as_ref()
                    .is_none_or(|a| a.captured_count() <= 1)
                {
                    Err("Open a session with a baseline and poses captured".into())
                } else {
                    Ok(())
                }
            }
            UiCommand::CancelFit
                if tasks.is_none_or(|t| t.fit.is_none())
                    && state
                        .session
                        .as_ref()
                        .is_none_or(|a| a.freehand.fit.is_none()) =>
            {
                Err("No fit is running".into())
            }
            UiCommand::Evaluate => {
                needs_fit(tasks.is_some_and(|t| t.evaluation.is_some()), "Evaluating…")
            }
            // Leave-one-height-out with nothing to leave out (a freehand recording, a single
            // height captured): the core's reason said on the button rather than a failed run.
            UiCommand::RunCrossValidation => {
                if let Some(Err(why)) = cross_validation_folds(state)
                    && (session_is_freehand(state) || state.has_fit())
                {
                    return Err(match why {
                        evaluation::EvaluationError::Freehand => {
                            format!("{why}; see them on the Before / after tab")
                        }
                        _ => why.to_string(),
                    });
                }
                needs_fit(
                    tasks.is_some_and(|t| t.cross_validation.is_some()),
                    "Cross-validating…",
                )
            }
            UiCommand::CancelCrossValidation => {
                match tasks.and_then(|t| t.cross_validation.as_ref()) {
                    None => Err("No cross-validation is running".into()),
                    Some(run) if run.run.task.is_cancelling() => Err("Cancelling…".into()),
                    Some(_) => Ok(()),
                }
            }
            UiCommand::RunHealthCheck => match state.session.as_ref() {
                None => Err("Open or create a session first".into()),
                Some(a) if a.tasks.health.is_some() => Err("The health check is running".into()),
                Some(_) => Ok(()),
            },
            UiCommand::ClearExclusions
                if state
                    .session
                    .as_ref()
                    .is_none_or(|a| a.session.exclusions().is_empty()) =>
            {
                Err("Nothing is excluded".into())
            }
            UiCommand::TrackWithCalibration if !state.has_fit() => {
                Err("Fit the session first, or load a bundle".into())
            }
            UiCommand::StopTracking if state.tracker.is_none() => Err("Not tracking".into()),
            UiCommand::DismissBanner if state.messages.banner.is_none() => {
                Err("No message is shown".into())
            }
            UiCommand::CaptureAnyway => {
                not_capturing()?;
                if state.source.is_none() {
                    Err("Connect a frame source first (Start screen or Live)".into())
                } else {
                    Ok(())
                }
            }
            UiCommand::SaveBundle | UiCommand::SaveBundleInSession if !state.has_fit() => {
                Err("Run the fit first".into())
            }
            UiCommand::WriteReport | UiCommand::WriteReportInSession => {
                if tasks.is_some_and(|t| t.report.is_some()) {
                    Err("A report is being written".into())
                } else if !state.has_fit() {
                    Err("Run the fit first".into())
                } else {
                    Ok(())
                }
            }
            UiCommand::ReopenSession | UiCommand::RetrySave if state.session.is_none() => {
                Err("No session is open".into())
            }
            UiCommand::RepairSession if state.session.is_none() => Err("No session is open".into()),
            _ => Ok(()),
        }
    }

    /// What the command does now (`None`: nothing, e.g. Space while capturing).
    pub fn command(self, state: &AppState) -> Option<Command> {
        let capturing = state.source.as_ref().is_some_and(|a| a.run.is_some());
        // A freehand recording is a capture too: the step keys wait for it, Esc stops it.
        let recording = recording_freehand(state);
        let busy = capturing || recording;
        Some(match self {
            UiCommand::ToggleHelp => Command::ToggleHelp,
            UiCommand::ToggleLog => Command::ToggleLog,
            UiCommand::ToggleDarkMode => Command::SetDarkMode(!state.persisted.settings.dark_mode),
            UiCommand::NewSession => Command::Navigate(View::Start),
            UiCommand::OpenSession => Command::OpenDialog(DialogRequest {
                purpose: DialogPurpose::OpenSession,
                directory: Some(state.persisted.settings.sessions_dir.clone()),
                file_name: None,
            }),
            UiCommand::CloseSession => Command::CloseSession,
            UiCommand::Show(view) => Command::Navigate(view),
            UiCommand::CancelOrDismiss if capturing => Command::CancelCapture,
            UiCommand::CancelOrDismiss if recording => {
                Command::Freehand(crate::freehand::FreehandCommand::StopRecording)
            }
            UiCommand::CancelOrDismiss => Command::DismissBanner,
            UiCommand::Capture | UiCommand::RedoStep if !busy => Command::StartCapture,
            UiCommand::SkipStep if !busy => Command::SkipStep,
            UiCommand::PreviousStep if !busy => Command::PreviousStep,
            UiCommand::ToggleAutoCapture => Command::SetAutoCapture(!state.auto_capture()),
            UiCommand::Capture
            | UiCommand::RedoStep
            | UiCommand::SkipStep
            | UiCommand::PreviousStep => return None,
            UiCommand::Connect => Command::Connect(state.persisted.new_session.source.clone()),
            UiCommand::Reconnect => Command::Connect(state.source.as_ref()?.choice.clone()),
            UiCommand::Disconnect => Command::Disconnect,
            UiCommand::StartFit => Command::StartFit,
            UiCommand::CancelFit => Command::CancelFit,
            UiCommand::Evaluate => Command::Evaluate,
            UiCommand::RunCrossValidation => Command::RunCrossValidation,
            UiCommand::CancelCrossValidation => Command::CancelCrossValidation,
            UiCommand::RunHealthCheck => Command::RunHealthCheck,
            UiCommand::ClearExclusions => Command::ClearExclusions,
            UiCommand::TrackWithCalibration => Command::TrackWithCalibration,
            UiCommand::StopTracking => Command::StopTracking,
            UiCommand::SaveBundle => Command::OpenDialog(DialogRequest {
                purpose: DialogPurpose::SaveBundle,
                directory: session_dir(state),
                file_name: Some("bundle.toml".into()),
            }),
            UiCommand::SaveBundleInSession => Command::DialogAnswered(DialogAnswer::chosen(
                DialogPurpose::SaveBundle,
                free_name(&session_dir(state)?, "bundle", ".toml"),
            )),
            UiCommand::WriteReport => Command::OpenDialog(DialogRequest {
                purpose: DialogPurpose::SaveReport,
                directory: session_dir(state),
                file_name: Some("report.html".into()),
            }),
            UiCommand::WriteReportInSession => Command::DialogAnswered(DialogAnswer::chosen(
                DialogPurpose::SaveReport,
                free_name(&session_dir(state)?, "report", ".html"),
            )),
            UiCommand::ReopenSession => Command::OpenSession(session_dir(state)?),
            UiCommand::RepairSession => Command::RepairSession,
            UiCommand::RetrySave => Command::RetrySave,
            UiCommand::DismissBanner => Command::DismissBanner,
            UiCommand::CaptureAnyway => Command::CaptureAnyway,
            UiCommand::LoadBundle => Command::OpenDialog(DialogRequest {
                purpose: DialogPurpose::OpenBundle,
                directory: session_dir(state),
                file_name: None,
            }),
        })
    }
}

fn session_dir(state: &AppState) -> Option<std::path::PathBuf> {
    Some(state.session.as_ref()?.session.dir().to_path_buf())
}

/// `dir/{stem}{ext}`, or with a timestamp when that exists, so nothing earlier is overwritten.
fn free_name(dir: &std::path::Path, stem: &str, ext: &str) -> std::path::PathBuf {
    let plain = dir.join(format!("{stem}{ext}"));
    if !plain.exists() {
        return plain;
    }
    let stamp = chrono::Local::now().format("%Y%m%d-%H%M%S");
    dir.join(format!("{stem}-{stamp}{ext}"))
}

/// The current protocol step of the open session.
fn current_step(state: &AppState) -> Option<&magcal_core::protocol::Step> {
    let active = state.session.as_ref()?;
    let steps = &active.session.protocol.steps;
    steps.get(active.current_step.min(steps.len().saturating_sub(1)))
}

fn current_step_state(state: &AppState) -> Option<&StepState> {
    let active = state.session.as_ref()?;
    active.step_states.get(active.current_step)
}

/// The open session records its current step freehand now.
fn recording_freehand(state: &AppState) -> bool {
    state
        .session
        .as_ref()
        .is_some_and(|a| a.freehand.recording.is_some())
}

/// The folds a cross-validation of the open session would run, or the core's reason it
/// cannot run; `None` without a session.
pub fn cross_validation_folds(
    state: &AppState,
) -> Option<Result<usize, evaluation::EvaluationError>> {
    state.session.as_ref().map(|a| {
        evaluation::cross_validation_heights(&a.session.protocol, a.session.all_rows())
            .map(|h| h.len())
    })
}

/// The open session's protocol records freehand (its fit is the freehand fit).
fn session_is_freehand(state: &AppState) -> bool {
    state
        .session
        .as_ref()
        .is_some_and(|a| a.session.protocol.is_freehand())
}

fn current_step_is_freehand(state: &AppState) -> bool {
    current_step(state).is_some_and(|s| s.kind == magcal_core::protocol::StepKind::Freehand)
}

fn captured(state: &StepState) -> bool {
    matches!(state, StepState::Captured { .. })
}

/// Capturing needs frames arriving, not just a source object: a stalled or unplugged link says
/// so instead of a stale "still".
fn frames_arriving(state: &AppState) -> Result<(), Unavailable> {
    match state
        .source
        .as_ref()
        .map(|a| a.link_state(std::time::Instant::now()))
    {
        Some(link) if link.can_capture() => Ok(()),
        Some(_) => {
            Err("No frames are arriving: see the link state below and on the Live screen".into())
        }
        None => Err("Connect a frame source first (Start screen or Live)".into()),
    }
}

/// "Ctrl+1", "F1", "→": the same text on every platform (tests compare against it).
pub fn format_shortcut(shortcut: &KeyboardShortcut) -> String {
    let key = match shortcut.logical_key {
        Key::ArrowRight => "→".to_string(),
        Key::ArrowLeft => "←".to_string(),
        Key::Escape => "Esc".to_string(),
        key => key.name().to_string(),
    };
    if shortcut.modifiers.command || shortcut.modifiers.ctrl {
        format!("Ctrl+{key}")
    } else {
        key
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_screen_has_its_own_shortcut_and_no_key_is_taken_twice() {
        let all = UiCommand::all();
        for view in View::ALL {
            assert!(all.contains(&UiCommand::Show(view)), "{view:?}");
        }
        let keys: Vec<String> = all
            .iter()
            .flat_map(|c| c.shortcuts())
            .map(|s| format_shortcut(&s))
            .collect();
        let mut unique = keys.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), keys.len(), "{keys:?}");
        assert_eq!(UiCommand::Show(View::Health).keys_text(), "Ctrl+8");
        assert_eq!(UiCommand::Show(View::Start).keys_text(), "Ctrl+1");
        assert_eq!(UiCommand::SkipStep.keys_text(), "→ / N");
    }

    #[test]
    fn every_command_is_listed_once() {
        let all = UiCommand::all();
        for (i, c) in all.iter().enumerate() {
            assert!(!all[i + 1..].contains(c), "{c:?} is listed twice");
        }
    }
}

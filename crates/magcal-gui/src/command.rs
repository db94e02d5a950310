//! What views ask the app to do. Views never mutate [`crate::state`] themselves: they
//! push a [`Command`], and `app/` applies the queue once per frame (each area's commands in
//! its own file). Keys and their labels are in [`crate::ui_command`].

use std::path::PathBuf;

use crate::dialog::{DialogAnswer, DialogRequest};
use crate::settings::{NewSessionForm, SourceChoice, View};
use magcal_core::calibration::{Method, RobustLoss};
use magcal_core::exclusions::ExclusionTarget;

#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    Navigate(View),
    ToggleHelp,
    ToggleLog,
    SetDarkMode(bool),
    /// Keep every raw frame in the session's raw log, or only around captures (the setting).
    SetKeepAllRawFrames(bool),
    DismissBanner,
    /// Close the typed-path prompt shown when no file dialog could open.
    DismissPathPrompt,

    /// Remember edits to the new-session form (so they persist).
    UpdateNewSessionForm(NewSessionForm),
    CreateSession(NewSessionForm),
    OpenSession(PathBuf),
    CloseSession,
    ForgetRecent(PathBuf),
    /// Remove the torn and damaged lines of the open session's files (a backup of each is kept).
    RepairSession,
    /// Save again the capture whose save failed (a full disk).
    RetrySave,

    OpenDialog(DialogRequest),
    DialogAnswered(DialogAnswer),

    Connect(SourceChoice),
    Disconnect,
    RefreshPorts,

    /// Protocol: make this step the current one (and place the virtual magnet there).
    GotoStep(usize),
    PreviousStep,
    /// Mark the current step skipped and go to the next pending one.
    SkipStep,
    /// Average the current step's frames and save the capture (also redo).
    StartCapture,
    CancelCapture,
    /// Capture the current step although the capture check says the frames are not the
    /// step's (the session notes it).
    CaptureAnyway,
    /// The capture check's pose tolerance (persisted).
    SetPoseTolerance {
        position_mm: f64,
        angle_deg: f64,
    },
    /// Auto-capture of the open session (never persisted; off whenever a session opens).
    SetAutoCapture(bool),

    SetFitOptions {
        method: Method,
        iterations: usize,
    },
    /// The bundle method's robust loss and pose prior.
    SetBundleOptions {
        loss: RobustLoss,
        prior_position_mm: f64,
        prior_angle_deg: f64,
        /// Estimate the placement tolerance from the poses (the two values are its start).
        estimate_placement: bool,
        /// Estimate the offsets even with baselines (SPEC §6.1.1).
        estimate_offsets: bool,
        /// A magnetisation tilt per orientation (SPEC §6.1.2).
        per_orientation_axis: bool,
    },
    StartFit,
    CancelFit,
    /// Make fit `id` of the session's fit history (`fits/`) the active one again.
    ActivateFit(u32),
    /// Locate the evaluated captures before and after calibration (error maps).
    Evaluate,
    /// Leave-one-height-out cross-validation of the latest calibration (one refit per height).
    RunCrossValidation,
    CancelCrossValidation,
    /// The Cramér–Rao map of the latest calibration over the working volume.
    ComputeCramerRao {
        spacing_m: f64,
    },

    /// Track with the session's latest calibration.
    TrackWithCalibration,
    StopTracking,
    /// Publish every fix as a UDP datagram to this `IP:port`, or stop (`None`).
    PublishFixes(Option<String>),
    /// Re-zero the tracker: the next this-many seconds of frames (the magnet away) become its
    /// offsets ([`magcal_core::tracking::LiveTracker::start_baseline`]).
    TrackBaseline(f64),
    /// How the tracker follows the background ([`magcal_core::tracking::ReZeroOptions`]).
    TrackReZero(magcal_core::tracking::ReZeroOptions),

    /// Run the sensor health check on the session's captures (and the latest fit).
    RunHealthCheck,
    /// Go to the protocol step of this health-report pose index to capture it again.
    RecapturePose(usize),
    /// Leave this sensor, channel or pose out of the next fit (and of localization).
    Exclude {
        target: ExclusionTarget,
        reason: String,
    },
    ClearExclusions,
    /// Freehand recording, fit and change check (SPEC §5.2, §5.3).
    Freehand(crate::freehand::FreehandCommand),
}

impl Command {
    /// What this command would write into the session, named for the operator ("capturing");
    /// `None` if it writes nothing there. A window that has the session read-only (SPEC §13)
    /// refuses these, and their buttons are off.
    pub fn writes_session(&self) -> Option<&'static str> {
        Some(match self {
            Command::StartCapture => "capturing",
            Command::CaptureAnyway => "capturing",
            Command::RetrySave => "saving the kept capture",
            Command::SetAutoCapture(true) => "auto-capture",
            Command::SkipStep => "recording a skip",
            Command::RepairSession => "repairing the session",
            Command::Exclude { .. } | Command::ClearExclusions => "changing the exclusions",
            Command::ActivateFit(_) => "choosing the active fit",
            // Every fit of a window is kept in the session.
            Command::StartFit => "fitting",
            Command::Freehand(crate::freehand::FreehandCommand::StartFit) => "fitting",
            _ => return None,
        })
    }

    /// Why this command is off in a window that has its session read-only (`read_only`: who
    /// holds the session, `None` when this window may write), or `None` when it may run: the
    /// one rule the app's refusal, the table's availability and the buttons of commands
    /// outside the table ask.
    pub fn refusal_in(&self, read_only: Option<&str>) -> Option<String> {
        let why = read_only?;
        let what = self.writes_session()?;
        Some(Command::read_only_refusal(what, why))
    }

    /// The refusal of a command that writes into a read-only session (`why`: who holds it).
    pub fn read_only_refusal(what: &str, why: &str) -> String {
        format!(
            "{what} is off: this window has the session read-only ({why}); reopen it once that \
             is closed"
        )
    }
}

/// The queue views push into.
#[derive(Debug, Default)]
pub struct Commands {
    queue: Vec<Command>,
}

impl Commands {
    pub fn push(&mut self, command: Command) {
        self.queue.push(command);
    }

    pub fn take(&mut self) -> Vec<Command> {
        std::mem::take(&mut self.queue)
    }

    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }
}

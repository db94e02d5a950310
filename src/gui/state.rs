//! Everything the workbench remembers: the persisted part (eframe storage) and the runtime part.
//!
//! Views read [`AppState`] and push [`crate::gui::command::Command`]s; only `app.rs` mutates it.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::acquisition::capture::Stability;
use crate::calibration::{CalibrationInput, CalibrationResult, FitOptions, Method};
use crate::captures::CaptureSet;
use crate::evaluation::Evaluations;
use crate::gui::acquire::Acquisition;
use crate::gui::fit_job::FitJob;
use crate::gui::jobs::Job;
use crate::gui::tracker::Tracker;
use crate::session::{Session, StepState};

/// Key under which [`Persisted`] lives in eframe storage.
pub const STORAGE_KEY: &str = "magcal.workbench";

/// How many recent sessions the start screen lists.
pub const MAX_RECENT: usize = 10;

/// How many log lines are kept in memory.
pub const MAX_LOG: usize = 500;

/// The screens of the workbench, in the order of the top bar.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub enum View {
    #[default]
    Start,
    Protocol,
    Live,
    Fit,
    ErrorMaps,
    Track,
    Export,
    Health,
}

impl View {
    pub const ALL: [View; 8] = [
        View::Start,
        View::Protocol,
        View::Live,
        View::Fit,
        View::ErrorMaps,
        View::Track,
        View::Export,
        View::Health,
    ];

    pub fn title(self) -> &'static str {
        match self {
            View::Start => "Start",
            View::Protocol => "Protocol",
            View::Live => "Live",
            View::Fit => "Fit",
            View::ErrorMaps => "Error maps",
            View::Track => "Track",
            View::Export => "Export",
            View::Health => "Health",
        }
    }

    /// Keyboard shortcut digit (Ctrl + digit) for the view.
    pub fn shortcut_digit(self) -> usize {
        View::ALL.iter().position(|v| *v == self).unwrap_or(0) + 1
    }

    pub fn tooltip(self) -> &'static str {
        match self {
            View::Start => "Create, open or resume a session and choose the frame source",
            View::Protocol => "Guided capture: place the magnet at each step and capture it",
            View::Live => "All 96 channels live, baseline-subtracted, in µT",
            View::Fit => "Run the calibration and watch it converge",
            View::ErrorMaps => "Localization error before and after calibration",
            View::Track => "Live localization with the calibrated bundle",
            View::Export => "Save the calibration bundle and a report",
            View::Health => {
                "Sensor health: dead, stuck, noisy, saturated or mismounted sensors and misplaced poses"
            }
        }
    }
}

/// Where frames come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SourceChoice {
    /// The built-in virtual rig: seeded perturbations, frames at `rate_hz`.
    Simulator { seed: u64, rate_hz: f64 },
    /// The array on a serial port.
    Serial { port: String, baud: u32 },
    /// A recorded byte stream or frame file.
    Replay { path: PathBuf },
}

impl Default for SourceChoice {
    fn default() -> Self {
        SourceChoice::Simulator {
            seed: 1,
            rate_hz: 100.0,
        }
    }
}

impl SourceChoice {
    pub fn kind_name(&self) -> &'static str {
        match self {
            SourceChoice::Simulator { .. } => "Simulator",
            SourceChoice::Serial { .. } => "Serial port",
            SourceChoice::Replay { .. } => "Replay",
        }
    }

    pub fn describe(&self) -> String {
        match self {
            SourceChoice::Simulator { seed, rate_hz } => {
                format!("simulator (seed {seed}, {rate_hz:.0} frames/s)")
            }
            SourceChoice::Serial { port, baud } => format!("{port} @ {baud} baud"),
            SourceChoice::Replay { path } => format!("replay of {}", path.display()),
        }
    }
}

/// The new-session form; persisted so the operator's name and choices are remembered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct NewSessionForm {
    pub name: String,
    /// Empty means the built-in wearable-32 rig.
    pub rig_path: String,
    /// Empty means the built-in paper protocol.
    pub protocol_path: String,
    pub operator: String,
    pub notes: String,
    pub source: SourceChoice,
}

impl Default for NewSessionForm {
    fn default() -> Self {
        Self {
            name: default_session_name(),
            rig_path: String::new(),
            protocol_path: String::new(),
            operator: String::new(),
            notes: String::new(),
            source: SourceChoice::default(),
        }
    }
}

/// A name like `session-2026-12-12-1124` that sorts by time.
pub fn default_session_name() -> String {
    chrono::Local::now()
        .format("session-%Y-%m-%d-%H%M")
        .to_string()
}

/// Turns a free-text session name into a folder name.
pub fn folder_name_for(name: &str) -> String {
    let cleaned: String = name
        .trim()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect();
    let cleaned = cleaned.trim_matches('.').to_string();
    if cleaned.is_empty() {
        "session".to_string()
    } else {
        cleaned
    }
}

/// Operator preferences.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Settings {
    /// Folder new sessions are created in.
    pub sessions_dir: PathBuf,
    pub dark_mode: bool,
    /// Capture automatically once the signal is stable.
    pub auto_capture: bool,
    /// Seconds of history in the live strip chart.
    pub strip_chart_seconds: f64,
    /// Show the help side panel.
    pub show_help: bool,
    /// Show the log panel.
    pub show_log: bool,
    /// "joint" or "paper".
    pub fit_method: String,
    /// Iterations of the paper's scheme.
    pub fit_iterations: usize,
    /// Bundle method: robust loss name (`huber`, `cauchy`, `none`).
    pub robust_loss: String,
    /// Bundle method: the platform's placement tolerance, 1 σ per coordinate (mm) and in
    /// direction (degrees).
    pub prior_position_mm: f64,
    pub prior_angle_deg: f64,
}

impl Settings {
    pub fn fit_method(&self) -> Method {
        Method::parse(&self.fit_method).unwrap_or_default()
    }

    /// The options the next fit runs with.
    pub fn fit_options(&self) -> FitOptions {
        let defaults = FitOptions::default();
        let positive = |v: f64, fallback: f64| {
            if v.is_finite() && v > 0.0 {
                v
            } else {
                fallback
            }
        };
        FitOptions {
            method: self.fit_method(),
            iterations: self.fit_iterations,
            bundle: crate::calibration::BundleOptions {
                loss: crate::calibration::RobustLoss::parse(&self.robust_loss)
                    .unwrap_or(defaults.bundle.loss),
                prior_position_m: positive(
                    self.prior_position_mm * 1e-3,
                    defaults.bundle.prior_position_m,
                ),
                prior_angle_rad: positive(
                    self.prior_angle_deg.to_radians(),
                    defaults.bundle.prior_angle_rad,
                ),
                ..defaults.bundle
            },
        }
    }
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            sessions_dir: PathBuf::from("sessions"),
            dark_mode: true,
            auto_capture: false,
            strip_chart_seconds: 10.0,
            show_help: false,
            show_log: false,
            fit_method: Method::default().as_str().into(),
            fit_iterations: 200,
            robust_loss: crate::calibration::RobustLoss::default().name().into(),
            prior_position_mm: FitOptions::default().bundle.prior_position_m * 1e3,
            prior_angle_deg: FitOptions::default().bundle.prior_angle_rad.to_degrees(),
        }
    }
}

/// What survives a restart (eframe storage, key [`STORAGE_KEY`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default)]
pub struct Persisted {
    pub settings: Settings,
    /// Most recent first.
    pub recent_sessions: Vec<PathBuf>,
    /// The session that was open when the workbench last closed.
    pub last_session: Option<PathBuf>,
    pub last_view: View,
    pub new_session: NewSessionForm,
    /// The source each recent session was last connected to, so reopening reconnects it.
    pub session_sources: Vec<(PathBuf, SourceChoice)>,
}

impl Persisted {
    /// Records that the session in `dir` is connected to `choice`.
    pub fn remember_source(&mut self, dir: &Path, choice: &SourceChoice) {
        self.session_sources.retain(|(d, _)| d != dir);
        self.session_sources
            .insert(0, (dir.to_path_buf(), choice.clone()));
        self.session_sources.truncate(MAX_RECENT);
    }

    /// The source the session in `dir` was last connected to.
    pub fn source_for(&self, dir: &Path) -> Option<&SourceChoice> {
        self.session_sources
            .iter()
            .find(|(d, _)| d == dir)
            .map(|(_, c)| c)
    }

    /// Moves `dir` to the front of the recent list.
    pub fn remember_session(&mut self, dir: &Path) {
        self.recent_sessions.retain(|p| p != dir);
        self.recent_sessions.insert(0, dir.to_path_buf());
        self.recent_sessions.truncate(MAX_RECENT);
        self.last_session = Some(dir.to_path_buf());
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Severity {
    Info,
    Warning,
    Error,
}

/// One line of the log; errors and warnings also show as a banner until dismissed.
#[derive(Debug, Clone)]
pub struct LogEntry {
    pub at: chrono::DateTime<chrono::Local>,
    pub severity: Severity,
    pub message: String,
}

/// The banner strip under the top bar: the latest unacknowledged warning or error.
#[derive(Debug, Clone)]
pub struct Banner {
    pub severity: Severity,
    pub message: String,
    pub since: Instant,
}

/// Log plus banner.
#[derive(Debug, Default)]
pub struct Messages {
    pub log: VecDeque<LogEntry>,
    pub banner: Option<Banner>,
    /// Also print each line to stderr (the window does; tests and screenshots do not), so a
    /// terminal or a service log keeps what the session did.
    pub echo_to_stderr: bool,
}

impl Messages {
    pub fn push(&mut self, severity: Severity, message: impl Into<String>) {
        let message = message.into();
        if severity != Severity::Info {
            self.banner = Some(Banner {
                severity,
                message: message.clone(),
                since: Instant::now(),
            });
        }
        let at = chrono::Local::now();
        if self.echo_to_stderr {
            eprintln!("{} {severity:?}: {message}", at.format("%H:%M:%S"));
        }
        self.log.push_back(LogEntry {
            at,
            severity,
            message,
        });
        while self.log.len() > MAX_LOG {
            self.log.pop_front();
        }
    }

    pub fn info(&mut self, message: impl Into<String>) {
        self.push(Severity::Info, message);
    }

    pub fn warn(&mut self, message: impl Into<String>) {
        self.push(Severity::Warning, message);
    }

    pub fn error(&mut self, message: impl Into<String>) {
        self.push(Severity::Error, message);
    }

    pub fn last_error(&self) -> Option<&LogEntry> {
        self.log
            .iter()
            .rev()
            .find(|e| e.severity == Severity::Error)
    }
}

/// The open session plus where the operator is in its protocol.
pub struct ActiveSession {
    pub session: Session,
    /// State of every protocol step, refreshed after each change.
    pub step_states: Vec<StepState>,
    /// Problems noticed in each step's capture (empty when fine).
    pub flags: Vec<Vec<StepFlag>>,
    /// The step shown large in the protocol view.
    pub current_step: usize,
}

/// A channel's spread during a capture above this (counts) and above
/// [`UNSTEADY_NOISE_RATIO`] times its spread in the baseline means the magnet moved while
/// averaging. Relative to the baseline so a noisy sensor does not flag every step.
pub const UNSTEADY_STD_COUNTS: f64 = 8.0;
pub const UNSTEADY_NOISE_RATIO: f64 = 4.0;

/// Why a captured step is flagged for the operator's attention.
#[derive(Debug, Clone, PartialEq)]
pub enum StepFlag {
    /// Channels whose mean sits at an ADC rail: the field is outside the sensor's range.
    Saturated { channels: Vec<usize> },
    /// The signal moved while it was being averaged.
    Unsteady { max_std_counts: f64, channel: usize },
    /// The health check found this pose's residual standing out (magnet misplaced?).
    HealthOutlier { message: String },
}

impl StepFlag {
    pub fn message(&self) -> String {
        match self {
            StepFlag::Saturated { channels } => {
                format!("saturated: {}", crate::captures::channel_list(channels, 4))
            }
            StepFlag::Unsteady {
                max_std_counts,
                channel,
            } => format!(
                "signal moved during the capture ({} spread {max_std_counts:.1} counts)",
                crate::captures::channel_name(*channel)
            ),
            StepFlag::HealthOutlier { message } => format!("health check: {message}"),
        }
    }
}

fn step_flags(session: &Session, states: &[StepState]) -> Vec<Vec<StepFlag>> {
    let rows = &session.all_rows().captures;
    let max = session.rig.adc.max_counts();
    let margin = crate::gui::acquire::SATURATION_MARGIN_COUNTS;
    // Each channel's own noise, from the first captured baseline (the magnet is away).
    let baseline_std: Option<&Vec<f64>> = states.iter().find_map(|state| match state {
        StepState::Captured { row } => rows
            .get(*row)
            .filter(|c| c.kind == crate::protocol::StepKind::Baseline)
            .and_then(|c| c.std_counts.as_ref()),
        _ => None,
    });
    let unsteady_limit = |channel: usize| {
        let own = baseline_std
            .and_then(|s| s.get(channel))
            .copied()
            .filter(|s| s.is_finite())
            .unwrap_or(0.0);
        UNSTEADY_STD_COUNTS.max(UNSTEADY_NOISE_RATIO * own)
    };
    states
        .iter()
        .map(|state| {
            let StepState::Captured { row } = state else {
                return Vec::new();
            };
            let Some(capture) = rows.get(*row) else {
                return Vec::new();
            };
            let mut flags = Vec::new();
            let saturated: Vec<usize> = capture
                .mean_counts
                .iter()
                .enumerate()
                .filter(|(_, m)| **m <= margin || **m >= max - margin)
                .map(|(i, _)| i)
                .collect();
            if !saturated.is_empty() {
                flags.push(StepFlag::Saturated {
                    channels: saturated,
                });
            }
            // The channel furthest over its own limit.
            if let Some(std) = &capture.std_counts
                && let Some((channel, &worst)) = std
                    .iter()
                    .enumerate()
                    .filter(|&(c, s)| *s > unsteady_limit(c))
                    .max_by(|a, b| {
                        (a.1 / unsteady_limit(a.0)).total_cmp(&(b.1 / unsteady_limit(b.0)))
                    })
            {
                flags.push(StepFlag::Unsteady {
                    max_std_counts: worst,
                    channel,
                });
            }
            flags
        })
        .collect()
}

impl ActiveSession {
    pub fn new(session: Session) -> Self {
        let step_states = session.step_states();
        let flags = step_flags(&session, &step_states);
        let current_step = session.next_missing_step().unwrap_or(0);
        Self {
            session,
            step_states,
            flags,
            current_step,
        }
    }

    pub fn refresh(&mut self) {
        self.step_states = self.session.step_states();
        self.flags = step_flags(&self.session, &self.step_states);
    }

    pub fn captured_count(&self) -> usize {
        self.step_states
            .iter()
            .filter(|s| matches!(s, StepState::Captured { .. }))
            .count()
    }

    pub fn step_count(&self) -> usize {
        self.step_states.len()
    }

    /// Baseline counts from the latest captured baseline step, if any.
    pub fn baseline_counts(&self) -> Option<Vec<f64>> {
        self.session.effective_captures().baseline_counts()
    }
}

/// The UI's own frame rate: the times of the frames drawn in the last second.
#[derive(Debug, Default)]
pub struct FrameRate {
    times_s: std::collections::VecDeque<f64>,
}

impl FrameRate {
    /// Records a frame drawn at `now_s` (egui's input time, seconds).
    pub fn record(&mut self, now_s: f64) {
        self.times_s.push_back(now_s);
        while self.times_s.front().is_some_and(|&t| t < now_s - 1.0) {
            self.times_s.pop_front();
        }
    }

    /// Frames per second over the last second; `None` until two frames are known.
    pub fn per_second(&self) -> Option<f64> {
        let (first, last) = (self.times_s.front()?, self.times_s.back()?);
        (last > first).then(|| (self.times_s.len() - 1) as f64 / (last - first))
    }
}

/// How fast the UI drew while a fit ran: frames counted over the fit, and the slowest
/// one-second window once a full second has passed.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct FitFrameStats {
    first_s: Option<f64>,
    last_s: f64,
    frames: u64,
    slowest_per_second: Option<f64>,
}

impl FitFrameStats {
    /// Records a frame drawn at `now_s` with the UI's current `rate` over the last second.
    pub fn record(&mut self, now_s: f64, rate: &FrameRate) {
        let first = *self.first_s.get_or_insert(now_s);
        self.last_s = now_s;
        self.frames += 1;
        // Only windows that lie wholly inside the fit count.
        if now_s - first >= 1.0
            && let Some(fps) = rate.per_second()
        {
            self.slowest_per_second = Some(self.slowest_per_second.map_or(fps, |s| s.min(fps)));
        }
    }

    /// Mean frames per second over the fit; `None` until two frames are known.
    pub fn mean_per_second(&self) -> Option<f64> {
        let span = self.last_s - self.first_s?;
        (span > 0.0 && self.frames > 1).then(|| (self.frames - 1) as f64 / span)
    }

    pub fn slowest_per_second(&self) -> Option<f64> {
        self.slowest_per_second
    }

    /// " — the UI drew 41 frames/s (slowest second 36)", or nothing for a fit too short to say.
    pub fn describe(&self) -> String {
        match (self.mean_per_second(), self.slowest_per_second) {
            (Some(mean), Some(slowest)) => {
                format!(" — the UI drew {mean:.0} frames/s (slowest second {slowest:.0})")
            }
            (Some(mean), None) => format!(" — the UI drew {mean:.0} frames/s"),
            _ => String::new(),
        }
    }
}

/// The whole state of the running workbench. Only `app.rs` mutates it.
#[derive(Default)]
pub struct AppState {
    pub persisted: Persisted,
    /// How fast the UI is drawing (shown while a fit runs).
    pub frame_rate: FrameRate,
    pub view: View,
    pub messages: Messages,
    /// Serial ports found at the last refresh: (path, description).
    pub ports: Vec<(String, String)>,
    pub session: Option<ActiveSession>,
    /// The connected frame source, if any.
    pub source: Option<Acquisition>,
    /// Ask the step list to scroll the current step into view (after it changed).
    pub scroll_to_current: bool,
    /// Auto-capture is armed once the signal differs from the last capture.
    pub auto_armed: bool,
    /// The calibration running now.
    pub fit: Option<FitJob>,
    /// The latest finished calibration of this session.
    pub calibration: Option<CalibrationResult>,
    /// One line about the last fit (how it ended, how long it took).
    pub fit_summary: Option<String>,
    /// The input of the latest finished calibration (the bundle records it).
    pub calibration_input: Option<CalibrationInput>,
    /// Localization before/after of the latest calibration: on the calibration poses and, when
    /// the session has `test` captures, on those (held out) separately.
    pub evaluation: Option<Evaluations>,
    /// `Ok(None)`: the job was cancelled.
    pub evaluation_job: Option<Job<Result<Option<Evaluations>, String>>>,
    /// Live localization, when running.
    pub tracker: Option<Tracker>,
    /// The report being written: files written and, if figures failed, why.
    pub report_job: Option<Job<Result<ReportOutcome, String>>>,
    /// What the export screen wrote, and where.
    pub exported: Vec<(String, PathBuf)>,
    /// The latest sensor health report, and the check running now.
    pub health: Option<crate::health::HealthReport>,
    pub health_job: Option<Job<Result<crate::health::HealthReport, String>>>,
    /// What the operator chose to leave out of the next fit, with reasons.
    pub health_exclusions: crate::health::SuggestedExclusions,
    /// The options of the latest finished calibration (cross-validation refits with them).
    pub calibration_options: Option<FitOptions>,
    /// Leave-one-height-out cross-validation of the latest calibration, and the one running.
    pub cross_validation: Option<crate::gui::validation::CrossValidationOutcome>,
    pub cross_validation_job: Option<crate::gui::validation::CrossValidationRun>,
    /// The Cramér–Rao map of the latest calibration, and the one being computed.
    pub cramer_rao: Option<crate::gui::validation::CramerRaoOutcome>,
    pub cramer_rao_job: Option<Job<Result<crate::gui::validation::CramerRaoOutcome, String>>>,
}

/// Files a report wrote, plus why the figures are missing if they are.
pub type ReportOutcome = (Vec<PathBuf>, Option<String>);

/// The capture in progress as the views show it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaptureProgress {
    pub step: Option<usize>,
    pub frames_done: u32,
    pub frames_needed: u32,
    pub settling: bool,
}

impl CaptureProgress {
    pub fn fraction(&self) -> f32 {
        self.frames_done as f32 / self.frames_needed.max(1) as f32
    }
}

impl AppState {
    pub fn capture_progress(&self) -> Option<CaptureProgress> {
        let run = self.source.as_ref()?.run.as_ref()?;
        Some(CaptureProgress {
            step: run.step,
            frames_done: run.frames_done(),
            frames_needed: run.frames_needed(),
            settling: run.is_settling(Instant::now()),
        })
    }

    pub fn stability(&self) -> Option<Stability> {
        Some(self.source.as_ref()?.stability())
    }
}

impl AppState {
    /// What a fit of the open session runs on: its effective captures, with the operator's
    /// exclusions applied. Shared by the fit and its cross-validation.
    pub fn fit_input(&self) -> Result<(CalibrationInput, CaptureSet), String> {
        let active = self
            .session
            .as_ref()
            .ok_or_else(|| "open a session first".to_string())?;
        let captures = active.session.effective_captures();
        let mut input = CalibrationInput::from_captures(&active.session.rig, &captures)
            .map_err(|e| e.to_string())?;
        self.health_exclusions.apply_to(&mut input, &captures);
        Ok((input, captures))
    }

    pub fn new(persisted: Persisted) -> Self {
        Self {
            view: persisted.last_view,
            persisted,
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_noisy_sensor_does_not_flag_every_step_as_unsteady() {
        use crate::captures::Capture;
        use crate::protocol::{Protocol, StepKind};
        use crate::rig::Rig;
        use crate::session::SessionMeta;
        let dir = tempfile::tempdir().unwrap();
        let rig = Rig::default_rig();
        let protocol = Protocol::default_protocol();
        let meta = SessionMeta {
            name: "flags".into(),
            operator: String::new(),
            notes: String::new(),
            created: String::new(),
            source: "test".into(),
        };
        let mut session = Session::create(&dir.path().join("s"), meta, &rig, &protocol).unwrap();
        // Sensor 12 (channels 33–35) is noisy at 12 counts; the others at 1.5.
        let std = |c: usize, moved: bool| {
            if moved && c == 5 {
                20.0
            } else if (33..36).contains(&c) {
                12.0
            } else {
                1.5
            }
        };
        let capture = |kind: StepKind, step: usize, moved: bool| Capture {
            kind,
            pose: protocol.steps[step].pose,
            n_frames: 100,
            mean_counts: vec![30_000.0; 96],
            std_counts: Some((0..96).map(|c| std(c, moved)).collect()),
        };
        session
            .append_capture(Some(0), capture(StepKind::Baseline, 0, false))
            .unwrap();
        session
            .append_capture(Some(1), capture(StepKind::Pose, 1, false))
            .unwrap();
        session
            .append_capture(Some(2), capture(StepKind::Pose, 2, true))
            .unwrap();
        let active = ActiveSession::new(session);
        assert!(active.flags[0].is_empty(), "{:?}", active.flags[0]);
        assert!(active.flags[1].is_empty(), "{:?}", active.flags[1]);
        assert!(
            matches!(
                active.flags[2].as_slice(),
                [StepFlag::Unsteady { channel: 5, .. }]
            ),
            "{:?}",
            active.flags[2]
        );
    }

    #[test]
    fn bundle_settings_reach_the_fit_options() {
        let mut settings = Settings::default();
        let defaults = FitOptions::default();
        assert_eq!(settings.fit_options(), defaults);
        settings.robust_loss = "cauchy".into();
        settings.prior_position_mm = 2.0;
        settings.prior_angle_deg = 1.0;
        let options = settings.fit_options();
        assert_eq!(options.bundle.loss.name(), "cauchy");
        assert!((options.bundle.prior_position_m - 2e-3).abs() < 1e-15);
        assert!((options.bundle.prior_angle_rad - 1f64.to_radians()).abs() < 1e-15);
        // Nonsense falls back to the defaults rather than failing the fit.
        settings.robust_loss = "bogus".into();
        settings.prior_position_mm = -1.0;
        settings.prior_angle_deg = f64::NAN;
        assert_eq!(settings.fit_options().bundle, defaults.bundle);
    }

    #[test]
    fn fit_frame_stats_give_the_mean_and_the_slowest_full_second() {
        let mut rate = FrameRate::default();
        let mut stats = FitFrameStats::default();
        assert_eq!(stats.describe(), "");
        // 2 s at 50 frames/s, then 1 s at 20 frames/s.
        let mut times: Vec<f64> = (0..100).map(|i| f64::from(i) * 0.02).collect();
        times.extend((0..=20).map(|i| 2.0 + f64::from(i) * 0.05));
        for &t in &times {
            rate.record(t);
            stats.record(t, &rate);
        }
        let mean = stats.mean_per_second().unwrap();
        assert!((mean - 120.0 / 3.0).abs() < 1e-9, "{mean}");
        let slowest = stats.slowest_per_second().unwrap();
        assert!((slowest - 20.0).abs() < 1e-9, "{slowest}");
        assert_eq!(
            stats.describe(),
            " — the UI drew 40 frames/s (slowest second 20)"
        );
    }

    #[test]
    fn frame_rate_counts_the_last_second() {
        let mut rate = FrameRate::default();
        assert_eq!(rate.per_second(), None);
        for i in 0..=120 {
            rate.record(i as f64 / 60.0);
        }
        // Frames older than a second are forgotten: 60 intervals in the last second.
        assert!((rate.per_second().unwrap() - 60.0).abs() < 1e-9);
        rate.record(2.0 + 1.0 / 30.0);
        rate.record(2.0 + 2.0 / 30.0);
        assert!(rate.per_second().unwrap() < 60.0);
    }

    #[test]
    fn each_session_remembers_its_last_source() {
        let mut p = Persisted::default();
        let serial = SourceChoice::Serial {
            port: "/dev/ttyUSB0".into(),
            baud: 921_600,
        };
        p.remember_source(Path::new("a"), &SourceChoice::default());
        p.remember_source(Path::new("b"), &serial);
        p.remember_source(Path::new("a"), &serial);
        assert_eq!(p.source_for(Path::new("a")), Some(&serial));
        assert_eq!(p.source_for(Path::new("b")), Some(&serial));
        assert_eq!(p.source_for(Path::new("c")), None);
        for i in 0..2 * MAX_RECENT {
            p.remember_source(Path::new(&format!("s{i}")), &serial);
        }
        assert_eq!(p.session_sources.len(), MAX_RECENT);
        assert_eq!(
            p.source_for(Path::new("a")),
            None,
            "the oldest are forgotten"
        );
        // It survives eframe storage (serde).
        let text = serde_json::to_string(&p).unwrap();
        assert_eq!(serde_json::from_str::<Persisted>(&text).unwrap(), p);
    }

    #[test]
    fn folder_names_are_safe() {
        assert_eq!(folder_name_for("  run 1/2 "), "run_1_2");
        assert_eq!(folder_name_for("../.."), "_");
        assert_eq!(folder_name_for(".."), "session");
        assert_eq!(folder_name_for(""), "session");
        assert_eq!(folder_name_for("ok-name_1"), "ok-name_1");
    }

    #[test]
    fn recent_sessions_are_most_recent_first_and_bounded() {
        let mut p = Persisted::default();
        for i in 0..15 {
            p.remember_session(Path::new(&format!("s{i}")));
        }
        p.remember_session(Path::new("s3"));
        assert_eq!(p.recent_sessions.len(), MAX_RECENT);
        assert_eq!(p.recent_sessions[0], PathBuf::from("s3"));
        assert_eq!(p.recent_sessions[1], PathBuf::from("s14"));
        assert_eq!(p.last_session, Some(PathBuf::from("s3")));
    }

    #[test]
    fn persisted_round_trips_and_tolerates_missing_fields() {
        let mut p = Persisted::default();
        p.new_session.operator = "Ada".into();
        p.new_session.source = SourceChoice::Serial {
            port: "/dev/ttyUSB0".into(),
            baud: 921_600,
        };
        let text = serde_json::to_string(&p).unwrap();
        let back: Persisted = serde_json::from_str(&text).unwrap();
        assert_eq!(back, p);
        let partial: Persisted = serde_json::from_str(r#"{"last_view":"Fit"}"#).unwrap();
        assert_eq!(partial.last_view, View::Fit);
        assert_eq!(partial.settings, Settings::default());
    }

    #[test]
    fn errors_raise_a_banner_but_info_does_not() {
        let mut m = Messages::default();
        m.info("hello");
        assert!(m.banner.is_none());
        m.error("port /dev/ttyUSB0: permission denied");
        assert_eq!(m.banner.as_ref().map(|b| b.severity), Some(Severity::Error));
        assert_eq!(m.log.len(), 2);
        assert!(m.last_error().is_some());
    }
}

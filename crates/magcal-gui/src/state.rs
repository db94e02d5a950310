//! Everything the workbench holds at run time: the open session with its tasks and results,
//! the frame source, the log. What is persisted lives in [`crate::settings`].
//!
//! Views read [`AppState`] and push [`crate::command::Command`]s; only `app/` mutates it.

use std::collections::VecDeque;
use std::time::Instant;

use crate::acquire::Acquisition;
use crate::frame_rate::FrameRate;
use crate::results::Results;
use crate::tasks::Tasks;
use crate::tracker::Tracker;
use magcal_core::acquisition::capture::Stability;
use magcal_core::calibration::CalibrationResult;
use magcal_core::session::{FitInput, Session, StepState};

use crate::settings::{Persisted, View};

/// How many log lines are kept in memory.
pub const MAX_LOG: usize = 500;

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

/// The open session and everything that belongs to it: where the operator is in its
/// protocol, what is left out of its fits, whether it captures by itself, its background
/// tasks and its results. Opening or closing a session replaces all of it at once.
pub struct ActiveSession {
    pub session: Session,
    /// State of every protocol step, refreshed after each change.
    pub step_states: Vec<StepState>,
    /// Problems noticed in each step's capture (empty when fine).
    pub flags: Vec<Vec<StepFlag>>,
    /// The step shown large in the protocol view.
    pub current_step: usize,
    /// Auto-capture of this session: off whenever a session is opened.
    pub auto_capture: AutoCapture,
    /// The background work of this session.
    pub tasks: Tasks,
    /// What this session has computed, and what of it is stale.
    pub results: Results,
    /// A capture whose save failed (a full disk): kept to save again, by Retry or the next
    /// capture.
    pub unsaved: Option<UnsavedCapture>,
    /// Why this window has the session read-only ("held by magcal gui, pid 1234, since
    /// 21:40"): another window or command holds its lock. `None`: this window holds it.
    pub read_only: Option<String>,
    /// The capture check of the current step (SPEC §5.1): what it said, and a "Capture anyway".
    pub capture_check: crate::capture_check::LiveCheck,
    /// Freehand recording, coverage, fit and change check (SPEC §5.2, §5.3).
    pub freehand: crate::freehand::FreehandState,
}

/// A finished capture that could not be saved (the append was undone, the file is intact).
#[derive(Debug, Clone)]
pub struct UnsavedCapture {
    pub step: Option<usize>,
    pub capture: magcal_core::captures::Capture,
    pub frames: u32,
    /// What the operator was told ("disk full: capture kept, not yet saved …").
    pub reason: String,
}

/// Capturing by itself once the signal is stable (per session, never persisted).
#[derive(Debug, Default, Clone, PartialEq)]
pub struct AutoCapture {
    pub on: bool,
    /// Armed once the signal differs from the last capture.
    pub armed: bool,
}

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
                format!(
                    "saturated: {}",
                    magcal_core::captures::channel_list(channels, 4)
                )
            }
            StepFlag::Unsteady {
                max_std_counts,
                channel,
            } => format!(
                "signal moved during the capture ({} spread {max_std_counts:.1} counts)",
                magcal_core::captures::channel_name(*channel)
            ),
            StepFlag::HealthOutlier { message } => format!("health check: {message}"),
        }
    }
}

/// The flags of every step, by the core's rules (`acquisition::capture`): means at a rail, and
/// spreads above the step's limit relative to the first baseline's.
fn step_flags(session: &Session, states: &[StepState]) -> Vec<Vec<StepFlag>> {
    use magcal_core::acquisition::capture::{clipped_channels, unsteady_channel};
    let rows = &session.all_rows().captures;
    // Each channel's own noise, from the first captured baseline (the magnet is away).
    let baseline_std: Option<&[f64]> = states.iter().find_map(|state| match state {
        StepState::Captured { row } => rows
            .get(*row)
            .filter(|c| c.kind == magcal_core::protocol::StepKind::Baseline)
            .and_then(|c| c.std_counts.as_deref()),
        _ => None,
    });
    states
        .iter()
        .map(|state| {
            let StepState::Captured { row } = state else {
                return Vec::new();
            };
            let Some(capture) = rows.get(*row) else {
                return Vec::new();
            };
            // A freehand step's row is only its latest kept capture, one frame of hundreds: a
            // reading at a rail there is the magnet passing close to a sensor, left out of
            // the fit like any clipped reading, not a reason to redo the step.
            if capture.kind == magcal_core::protocol::StepKind::Freehand {
                return Vec::new();
            }
            let mut flags = Vec::new();
            let saturated =
                clipped_channels(capture.mean_counts.iter().copied(), &session.rig.readout);
            if !saturated.is_empty() {
                flags.push(StepFlag::Saturated {
                    channels: saturated,
                });
            }
            if let Some(u) = capture
                .std_counts
                .as_deref()
                .and_then(|std| unsteady_channel(std, baseline_std))
            {
                flags.push(StepFlag::Unsteady {
                    max_std_counts: u.std_counts,
                    channel: u.channel,
                });
            }
            flags
        })
        .collect()
}

impl ActiveSession {
    /// The unit the session's counts quantities are shown in: its rig's (SPEC §11.1).
    pub fn display_unit(&self) -> magcal_core::display_unit::DisplayUnit {
        magcal_core::display_unit::DisplayUnit::of_rig(&self.session.rig)
    }
}

impl ActiveSession {
    /// A session just opened or created: nothing computed yet, auto-capture off.
    pub fn new(session: Session) -> Self {
        let step_states = session.step_states();
        let flags = step_flags(&session, &step_states);
        let current_step = session.next_missing_step().unwrap_or(0);
        Self {
            session,
            step_states,
            flags,
            current_step,
            auto_capture: AutoCapture::default(),
            tasks: Tasks::default(),
            results: Results::default(),
            unsaved: None,
            read_only: None,
            capture_check: Default::default(),
            freehand: Default::default(),
        }
    }

    /// Re-reads the step states after a capture, redo or skip.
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

    /// Whether every step of the protocol is captured or skipped (none is pending).
    pub fn protocol_complete(&self) -> bool {
        !self.step_states.is_empty() && !self.step_states.contains(&StepState::Pending)
    }

    pub fn step_count(&self) -> usize {
        self.step_states.len()
    }

    /// Baseline counts from the latest captured baseline step, if any.
    pub fn baseline_counts(&self) -> Option<Vec<f64>> {
        self.session.effective_captures().baseline_counts()
    }

    /// What a fit of this session runs on ([`Session::fit_input`]: its effective captures,
    /// with the operator's exclusions applied). Shared by the fit and its cross-validation.
    pub fn fit_input(&self) -> anyhow::Result<FitInput> {
        Ok(self.session.fit_input(true)?)
    }

    /// [`Self::fit_input`] with the offsets as `offsets` says (the Fit screen's option).
    pub fn fit_input_with(
        &self,
        offsets: magcal_core::calibration::OffsetsMode,
    ) -> anyhow::Result<FitInput> {
        Ok(self.session.fit_input_with(true, offsets)?)
    }

    /// Makes the session's active fit (its `fits/`) the active fit of the results, as it was
    /// when the session was last used; it is stale if the captures or exclusions changed
    /// since. Returns what was restored, for the log.
    pub fn restore_active_fit(&mut self) -> anyhow::Result<Option<String>> {
        let Some((record, bundle)) = self.session.active_fit()? else {
            return Ok(None);
        };
        let current = self.session.fit_is_current(record.id) == Some(true);
        // Its convergence curves, kept beside the bundle (none for an older or imported fit;
        // a damaged file loses only the curves, said in the log by the caller's summary).
        let history = self.session.fit_history_records(record.id);
        let history_note = match &history {
            Err(e) => format!(" (its convergence history is not shown: {e})"),
            Ok(_) => String::new(),
        };
        let restored_history = history.ok().flatten().map(std::sync::Arc::new);
        let method = magcal_core::calibration::Method::parse(&record.method).unwrap_or_default();
        let summary = format!(
            "{} (restored from the session){history_note}",
            record.summary_in(self.display_unit())
        );
        self.results.set_restored_fit(
            crate::results::FitRecord {
                id: Some(record.id),
                bundle: std::sync::Arc::new(bundle),
                result: None,
                input: None,
                options: magcal_core::calibration::FitOptions::with_method(method),
                summary: summary.clone(),
                restored_history,
            },
            current,
        );
        self.results.fit_summary = Some(summary.clone());
        Ok(Some(summary))
    }
}

/// The whole state of the running workbench. Only `app/` mutates it.
#[derive(Default)]
pub struct AppState {
    pub persisted: Persisted,
    pub view: View,
    pub messages: Messages,
    /// How fast the UI is drawing (shown while a fit runs).
    pub frame_rate: FrameRate,
    /// Serial ports found at the last refresh: (path, description).
    pub ports: Vec<(String, String)>,
    /// The open session with its tasks and results.
    pub session: Option<ActiveSession>,
    /// The connected frame source, if any (it outlives sessions).
    pub source: Option<Acquisition>,
    /// Live localization, when running (with a session's fit or a loaded bundle).
    pub tracker: Option<Tracker>,
    /// Ask the step list to scroll the current step into view (after it changed).
    pub scroll_to_current: bool,
    /// No file dialog could open for this purpose: the frame asks for a typed path instead.
    pub path_prompt: Option<crate::dialog::DialogPurpose>,
    /// The rig last chosen for the new-session form, with the path it came from (the Start
    /// screen describes its link while the form still names that path).
    pub form_rig: Option<(String, magcal_core::rig::Rig)>,
}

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
    pub fn new(persisted: Persisted) -> Self {
        Self {
            view: persisted.last_view,
            persisted,
            ..Default::default()
        }
    }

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

    /// The open session's results.
    pub fn results(&self) -> Option<&Results> {
        self.session.as_ref().map(|a| &a.results)
    }

    /// The open session's background tasks.
    pub fn tasks(&self) -> Option<&Tasks> {
        self.session.as_ref().map(|a| &a.tasks)
    }

    /// The open session's active calibration's full result (current or stale; `None` for a
    /// fit restored from the session's `fits/`, which has its bundle only).
    pub fn calibration(&self) -> Option<&CalibrationResult> {
        self.results()?.calibration()
    }

    /// Whether the open session has an active fit (made now or restored).
    pub fn has_fit(&self) -> bool {
        self.results().is_some_and(|r| r.has_fit())
    }

    /// Whether auto-capture is on for the open session.
    pub fn auto_capture(&self) -> bool {
        self.session.as_ref().is_some_and(|a| a.auto_capture.on)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_noisy_sensor_does_not_flag_every_step_as_unsteady() {
        use magcal_core::captures::Capture;
        use magcal_core::protocol::{Protocol, StepKind};
        use magcal_core::rig::Rig;
        use magcal_core::session::SessionMeta;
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
            t_s: None,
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

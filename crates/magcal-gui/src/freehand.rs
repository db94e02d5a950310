//! Freehand work of the open session (SPEC §5.2, §5.3, §6.2) as the workbench runs it: the
//! recording (each frame through the core's [`FreehandRecorder`], each kept capture filed as it
//! is kept), the coverage of what was kept (located off the UI thread and counted by the
//! core's [`Coverage`]), the freehand fit and the change check, each a [`Task`].
//!
//! The rules are the core's: what is kept ([`FreehandRecorder`]), where a frame was
//! ([`magcal_core::calibration::freehand::locate_frames`]), what counts as covered and
//! enough ([`Coverage`]), the fit ([`magcal_core::calibration::freehand::calibrate_freehand`])
//! and the verdicts ([`magcal_core::change_check::check_against_bundle`]).

use std::ops::ControlFlow;

use crossbeam_channel::{Receiver, Sender, TrySendError};

use crate::results::Basis;
use crate::tasks::{Task, Wake};
use magcal_core::bundle::CalibrationBundle;

use magcal_core::calibration::freehand::{
    FrameChoice, FreehandFit, FreehandOptions, calibrate_freehand_with, locate_frames,
};
use magcal_core::captures::{Capture, CaptureSet};
use magcal_core::change_check::{CheckOptions, CheckReport, check_against_bundle};
use magcal_core::freehand::{Coverage, FrameVerdict, FreehandRecorder, RecorderStats};
use magcal_core::model::ArrayModel;
use magcal_core::protocol::StepKind;
use magcal_core::rig::Rig;
use magcal_core::volume::WorkingVolume;

/// Kept captures waiting to be located (a 2-minute recording at 10 Hz is 1200): more than
/// that and the coverage counts fewer than were kept (it says how many it could not place).
const COVERAGE_QUEUE: usize = 8192;

/// The freehand captures filed in `session` (every one is used: SPEC §5.2), counted without
/// copying them.
pub fn filed_count(session: &magcal_core::session::Session) -> usize {
    session
        .all_rows()
        .captures
        .iter()
        .filter(|c| c.kind == StepKind::Freehand)
        .count()
}

/// What the coverage worker has counted so far.
#[derive(Debug, Clone)]
pub struct CoverageSnapshot {
    pub coverage: Coverage,
    /// The volume the coverage cuts into cells (its own axes orient the views).
    pub volume: WorkingVolume,
    /// Kept captures located (counted, inside the volume or not).
    pub located: usize,
    /// Kept captures the nominal model could not locate.
    pub not_located: usize,
}

/// Locates kept captures on its own thread and counts them in a [`Coverage`]: the operator
/// sees the coverage grow while the UI thread never locates.
pub struct CoverageWorker {
    /// Captures to locate; dropping it (with the task) ends the worker.
    captures: Sender<Capture>,
    task: Task<(), CoverageSnapshot>,
    /// The latest snapshot received.
    pub latest: Option<CoverageSnapshot>,
    /// Captures handed to the worker.
    pub sent: usize,
    /// Captures the queue was too full to take.
    pub dropped: usize,
    /// The baseline the frames are located against (a newer one starts a new worker).
    pub baseline_counts: Vec<f64>,
}

impl CoverageWorker {
    /// Locates with `rig`'s nominal model (as the freehand fit's first step does) against
    /// `baseline_counts`.
    pub fn start(rig: &Rig, baseline_counts: Vec<f64>, wake: Wake) -> anyhow::Result<Self> {
        let (tx, rx): (Sender<Capture>, Receiver<Capture>) =
            crossbeam_channel::bounded(COVERAGE_QUEUE);
        let rig = rig.clone();
        let offsets = baseline_counts.clone();
        let max_relative_residual = FreehandOptions::default().max_relative_residual;
        let task = Task::spawn("freehand-coverage", 4, wake, move |ctx| {
            let model = ArrayModel::nominal(&rig);
            let volume = rig.working_volume(&[]).0;
            let mut snapshot = CoverageSnapshot {
                coverage: Coverage::for_volume(&volume),
                volume,
                located: 0,
                not_located: 0,
            };
            while !ctx.is_cancelled() {
                let first = match rx.recv_timeout(std::time::Duration::from_millis(200)) {
                    Ok(c) => c,
                    Err(crossbeam_channel::RecvTimeoutError::Timeout) => continue,
                    Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
                };
                let batch: Vec<Capture> = std::iter::once(first).chain(rx.try_iter()).collect();
                let refs: Vec<&Capture> = batch.iter().collect();
                match locate_frames(&rig, &model, &offsets, &refs, max_relative_residual) {
                    Ok(poses) => {
                        for pose in poses {
                            match pose {
                                Some(p) => {
                                    snapshot.coverage.add(&p);
                                    snapshot.located += 1;
                                }
                                None => snapshot.not_located += 1,
                            }
                        }
                    }
                    Err(_) => snapshot.not_located += batch.len(),
                }
                // A full channel: the UI lags; the next batch's snapshot carries this one.
                let _ = ctx.report(snapshot.clone());
                ctx.wake();
            }
        })?;
        Ok(Self {
            captures: tx,
            task,
            latest: None,
            sent: 0,
            dropped: 0,
            baseline_counts,
        })
    }

    /// Hands a kept capture to the worker (never waits).
    pub fn push(&mut self, capture: Capture) {
        match self.captures.try_send(capture) {
            Ok(()) => self.sent += 1,
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => self.dropped += 1,
        }
    }

    /// Takes the snapshots that arrived.
    pub fn poll(&mut self) {
        if let Some(s) = self.task.progress().last() {
            self.latest = Some(s);
        }
    }

    /// Captures handed over and not yet counted.
    pub fn pending(&self) -> usize {
        let counted = self
            .latest
            .as_ref()
            .map_or(0, |s| s.located + s.not_located);
        self.sent.saturating_sub(counted)
    }
}

/// A freehand step being recorded: frames kept by the core's recorder, on the frames' own
/// clock (the device's), until the protocol's duration has passed or the operator stops.
pub struct Recording {
    pub step: usize,
    recorder: FreehandRecorder,
    /// Seconds of frames seen (device clock) and the last frame's device time.
    elapsed_s: f64,
    last_device_us: Option<u32>,
    pub duration_s: f64,
    /// Captures filed into the session.
    pub filed: usize,
    /// The latest frame's change against the noise (the blur figure), for the panel.
    pub last_change_noise: Option<f64>,
}

impl Recording {
    pub fn new(step: usize, recorder: FreehandRecorder) -> Self {
        let duration_s = recorder.settings().duration_s;
        Self {
            step,
            recorder,
            elapsed_s: 0.0,
            last_device_us: None,
            duration_s,
            filed: 0,
            last_change_noise: None,
        }
    }

    pub fn stats(&self) -> RecorderStats {
        self.recorder.stats()
    }

    pub fn elapsed_s(&self) -> f64 {
        self.elapsed_s
    }

    pub fn is_done(&self) -> bool {
        self.elapsed_s >= self.duration_s
    }

    /// One frame through the recorder; the capture it completed, if any.
    pub fn push(
        &mut self,
        frame: &magcal_core::acquisition::frame::Frame,
    ) -> anyhow::Result<Option<Capture>> {
        if let Some(last) = self.last_device_us {
            let step_s = f64::from(frame.device_time_us.wrapping_sub(last)) * 1e-6;
            // A longer step is a gap (a device restart), not recording time: the live
            // history's rule.
            if step_s <= crate::acquire::MAX_DEVICE_STEP_S {
                self.elapsed_s += step_s;
            }
        }
        self.last_device_us = Some(frame.device_time_us);
        let counts: Vec<f64> = frame.counts.iter().map(|&c| f64::from(c)).collect();
        Ok(match self.recorder.push(&counts, self.elapsed_s)? {
            FrameVerdict::Kept(mut capture) => {
                // The session stamps it with its own clock.
                capture.t_s = None;
                Some(capture)
            }
            FrameVerdict::Blurred { change_noise } => {
                self.last_change_noise = Some(change_noise);
                None
            }
            FrameVerdict::Averaging | FrameVerdict::Waiting => None,
        })
    }
}

/// Which reference fixes the frame of a freehand fit (the Fit screen's choice).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FrameKind {
    #[default]
    NominalLayout,
    Anchors,
    /// The sensors of the session's active bundle.
    ActiveBundle,
}

impl FrameKind {
    pub const ALL: [FrameKind; 3] = [
        FrameKind::NominalLayout,
        FrameKind::Anchors,
        FrameKind::ActiveBundle,
    ];

    pub fn label(self) -> &'static str {
        match self {
            FrameKind::NominalLayout => "the rig's nominal layout",
            FrameKind::Anchors => "anchor poses (pose rows placed on the platform)",
            FrameKind::ActiveBundle => "the sensors of the active bundle",
        }
    }

    /// The core's choice; `bundle` (with its name) for [`FrameKind::ActiveBundle`].
    pub fn choice(
        self,
        bundle: Option<(&CalibrationBundle, String)>,
    ) -> anyhow::Result<FrameChoice> {
        Ok(match self {
            FrameKind::NominalLayout => FrameChoice::NominalLayout,
            FrameKind::Anchors => FrameChoice::Anchors,
            FrameKind::ActiveBundle => {
                let (bundle, name) = bundle.ok_or_else(|| {
                    anyhow::anyhow!("there is no active bundle to hold the sensors of")
                })?;
                FrameChoice::HeldSensors {
                    positions_m: bundle.sensors.iter().map(|s| s.position_m).collect(),
                    name,
                }
            }
        })
    }
}

/// A freehand fit running, with what it was started from.
pub struct FreehandFitRun {
    pub task: Task<anyhow::Result<FreehandFit>>,
    pub basis: Basis,
    pub captures: CaptureSet,
    pub frame: String,
}

impl FreehandFitRun {
    pub fn start(
        rig: &Rig,
        captures: CaptureSet,
        options: FreehandOptions,
        basis: Basis,
        wake: Wake,
    ) -> anyhow::Result<Self> {
        let rig = rig.clone();
        let worker_captures = captures.clone();
        // The anchors are counted by the fit; before it, the kind is named.
        let frame = match &options.frame {
            FrameChoice::Anchors => "anchor poses".to_string(),
            other => other.describe(0),
        };
        let task = Task::spawn_at(
            "freehand-fit",
            crate::tasks::FIT_PRIORITY,
            1,
            wake,
            // Cancel (or the window dropping the task) stops it at the next LM step.
            move |ctx| {
                Ok(calibrate_freehand_with(
                    &rig,
                    &worker_captures,
                    &options,
                    &mut |_| {
                        if ctx.is_cancelled() {
                            ControlFlow::Break(())
                        } else {
                            ControlFlow::Continue(())
                        }
                    },
                )?)
            },
        )?;
        Ok(Self {
            task,
            basis,
            captures,
            frame,
        })
    }
}

/// The change check's result and what it was checked against.
pub struct CheckRecord {
    pub report: CheckReport,
    /// "fit 3 (bundle)".
    pub against: String,
    pub basis: Basis,
    pub seconds: f64,
}

/// The bundle a change check compares with.
pub enum CheckBundle {
    /// The session's active fit.
    Active(std::sync::Arc<CalibrationBundle>),
    /// A bundle file (an earlier calibration), read on the check's thread.
    File(std::path::PathBuf),
}

/// A change check running.
pub struct CheckRun {
    pub task: Task<anyhow::Result<CheckReport>>,
    pub against: String,
    pub basis: Basis,
}

impl CheckRun {
    pub fn start(
        rig: &Rig,
        bundle: CheckBundle,
        captures: CaptureSet,
        against: String,
        options: CheckOptions,
        basis: Basis,
        wake: Wake,
    ) -> anyhow::Result<Self> {
        let rig = rig.clone();
        let task = Task::spawn("change-check", 1, wake, move |_| {
            let bundle = match bundle {
                CheckBundle::Active(b) => b,
                CheckBundle::File(path) => {
                    let name = path.display().to_string();
                    let b = CalibrationBundle::load(&path)
                        .map_err(|e| anyhow::Error::new(e).context(format!("bundle {name}")))?;
                    b.check_rig(&rig, &name)?;
                    std::sync::Arc::new(b)
                }
            };
            Ok(check_against_bundle(&rig, &bundle, &captures, &options)?)
        })?;
        Ok(Self {
            task,
            against,
            basis,
        })
    }
}

/// The ranges of the check's tolerances, the core's (as `magcal check` takes them): moved
/// (mm), gain (%), axis (°).
pub const TOLERANCE_RANGES: ((f64, f64), (f64, f64), (f64, f64)) = (
    magcal_core::change_check::POSITION_TOLERANCE_RANGE_MM,
    magcal_core::change_check::GAIN_TOLERANCE_RANGE_PERCENT,
    magcal_core::change_check::AXIS_TOLERANCE_RANGE_DEG,
);

/// The open session's freehand work (dropped with the session: its tasks are cancelled).
#[derive(Default)]
pub struct FreehandState {
    pub recording: Option<Recording>,
    pub coverage: Option<CoverageWorker>,
    /// Set when the coverage cannot be computed (no baseline yet…), said in the panel.
    pub coverage_unavailable: Option<String>,
    pub fit: Option<FreehandFitRun>,
    /// The frame choice of the next freehand fit.
    pub frame: FrameKind,
    /// The last freehand fit's lines (poses used, spread, frame) or its error.
    pub fit_summary: Vec<String>,
    pub check: Option<CheckRun>,
    pub check_result: Option<CheckRecord>,
    /// The last check's error.
    pub check_error: Option<String>,
    /// What counts as a change for the next check (the core's defaults until set).
    pub check_options: CheckOptions,
    /// Rows of the session when its baseline was last read for the coverage (the baseline
    /// is read again only when rows were added).
    pub rows_seen: Option<usize>,
}

impl FreehandState {
    /// The names of the freehand tasks running now (the status bar lists them with the rest).
    pub fn running(&self) -> Vec<&'static str> {
        [
            self.fit.as_ref().map(|r| r.task.name()),
            self.check.as_ref().map(|r| r.task.name()),
        ]
        .into_iter()
        .flatten()
        .collect()
    }

    /// Something freehand is under way: a recording, a task, captures still being located.
    pub fn is_busy(&self) -> bool {
        self.recording.is_some()
            || self.fit.is_some()
            || self.check.is_some()
            || self.coverage.as_ref().is_some_and(|w| w.pending() > 0)
    }
}

/// What the freehand panels ask of the workbench.
#[derive(Debug, Clone, PartialEq)]
pub enum FreehandCommand {
    /// Stop the recording in progress; what was kept stays filed.
    StopRecording,
    /// Use this reference for the frame of the next freehand fit.
    SetFrame(FrameKind),
    /// Fit the session's freehand frames with the freehand fit.
    StartFit,
    /// Check the session's freehand frames against the active bundle.
    RunCheck,
    /// Check them against this bundle file (an earlier calibration).
    RunCheckAgainstFile(std::path::PathBuf),
    /// The tolerances of the next check: moved (mm), gain (%), axis (°); clamped to the
    /// command line's ranges.
    SetCheckTolerances {
        position_mm: f64,
        gain_percent: f64,
        axis_deg: f64,
    },
}

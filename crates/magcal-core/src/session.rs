//! A calibration session on disk: `sessions/NAME/` with
//! - `session.toml`: name, operator, notes, creation time, which files hold the rig and protocol;
//! - `rig.toml`, `protocol.toml`: copies, so the session stays readable if the originals change;
//! - `captures.csv`: SPEC §10 rows, appended and flushed to disk one row per capture;
//! - `journal.csv`: which protocol step each row belongs to (`row,step,action,time`), so a redo
//!   supersedes the earlier row and a reopened session resumes at the first missing step;
//! - `exclusions.toml`: what the operator left out of the fits ([`Session::exclusions`],
//!   [`Session::set_exclusions`], saved atomically; a damaged file is reported and ignored);
//! - `fits/`: every fit made in the session as a bundle, one active ([`Session::fits`],
//!   [`Session::save_fit`], [`Session::set_active_fit`], [`Session::active_fit`]; see
//!   `fit_history.rs`), restored on reopening.
//!
//! What a session means is decided here, once: [`Session::fit_input`] is the input of every fit
//! of the session (its effective captures with the exclusions applied), for the GUI and every
//! command alike.
//!
//! Nothing captured is ever rewritten: every capture is an append followed by `sync_data`, so a
//! crash loses at most the pose in progress. A torn last line (a crash mid-write) is dropped
//! when the session is reopened.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::bundle::CalibrationBundle;
use crate::calibration::{CalibrationError, CalibrationInput, CalibrationResult};
use crate::captures::{self, Capture, CaptureSet, CapturesError};
use crate::fit_history::{FitHistory, FitHistoryError, FitRecord};
use crate::health::{ExclusionTarget, SuggestedExclusions};
use crate::protocol::{Protocol, ProtocolError, StepKind};
use crate::rig::{Rig, RigError};

pub const SESSION_FILE: &str = "session.toml";
pub const CAPTURES_FILE: &str = "captures.csv";
pub const JOURNAL_FILE: &str = "journal.csv";
pub const RIG_FILE: &str = "rig.toml";
pub const PROTOCOL_FILE: &str = "protocol.toml";
/// Sensors, channels and poses the operator left out of this session's fits.
pub const EXCLUSIONS_FILE: &str = "exclusions.toml";

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a session folder (no {SESSION_FILE})")]
    NotASession { path: PathBuf },
    #[error("{path}: a session already exists there")]
    AlreadyExists { path: PathBuf },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error(transparent)]
    Rig(#[from] RigError),
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    #[error(transparent)]
    Captures(#[from] CapturesError),
    #[error(transparent)]
    Fits(#[from] FitHistoryError),
    #[error(transparent)]
    Write(#[from] crate::atomic_file::WriteError),
    #[error("{}: {source}", path.display())]
    Calibration {
        path: PathBuf,
        source: CalibrationError,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SessionError + '_ {
    move |source| SessionError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What the operator wrote about the session.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct SessionMeta {
    pub name: String,
    #[serde(default)]
    pub operator: String,
    #[serde(default)]
    pub notes: String,
    /// RFC 3339 creation time.
    #[serde(default)]
    pub created: String,
    /// Where frames came from ("simulator seed 1", a port path, …).
    #[serde(default)]
    pub source: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct SessionFile {
    schema_version: u32,
    #[serde(flatten)]
    meta: SessionMeta,
    rig_file: String,
    protocol_file: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JournalAction {
    Capture,
    Skip,
}

#[derive(Debug, Clone, PartialEq)]
pub struct JournalEntry {
    /// Row index among the data rows of captures.csv; `None` for a skip.
    pub row: Option<usize>,
    pub step: usize,
    pub action: JournalAction,
    pub time: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepState {
    Pending,
    /// Captured; the latest row that holds it.
    Captured {
        row: usize,
    },
    Skipped,
}

#[derive(Debug)]
pub struct Session {
    dir: PathBuf,
    pub meta: SessionMeta,
    pub rig: Rig,
    pub protocol: Protocol,
    /// Every row of captures.csv, in file order (superseded redos included).
    rows: CaptureSet,
    journal: Vec<JournalEntry>,
    /// Problems found while opening that did not stop it (a torn last line, …).
    pub warnings: Vec<String>,
    /// What the operator left out of this session's fits (`exclusions.toml`).
    exclusions: SuggestedExclusions,
    /// Every fit made in this session, one active (`fits/`).
    fits: FitHistory,
}

impl Session {
    /// Creates `dir` (and parents) and writes an empty session there.
    pub fn create(
        dir: &Path,
        meta: SessionMeta,
        rig: &Rig,
        protocol: &Protocol,
    ) -> Result<Session, SessionError> {
        if dir.join(SESSION_FILE).exists() {
            return Err(SessionError::AlreadyExists {
                path: dir.to_path_buf(),
            });
        }
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let mut meta = meta;
        if meta.created.is_empty() {
            meta.created = chrono::Local::now().to_rfc3339();
        }
        let file = SessionFile {
            schema_version: 1,
            meta: meta.clone(),
            rig_file: RIG_FILE.into(),
            protocol_file: PROTOCOL_FILE.into(),
        };
        let text = toml::to_string_pretty(&file).map_err(|e| SessionError::Invalid {
            path: dir.join(SESSION_FILE),
            message: e.to_string(),
        })?;
        write_new(&dir.join(RIG_FILE), &rig.to_toml_string())?;
        write_new(&dir.join(PROTOCOL_FILE), &protocol.to_toml_string())?;
        write_new(
            &dir.join(CAPTURES_FILE),
            &format!("{}\n", captures::header_for(rig.sensor_count(), true)),
        )?;
        write_new(&dir.join(JOURNAL_FILE), "row,step,action,time\n")?;
        // session.toml last: its presence marks a complete session folder.
        write_new(&dir.join(SESSION_FILE), &text)?;
        Ok(Session {
            dir: dir.to_path_buf(),
            meta,
            rig: rig.clone(),
            protocol: protocol.clone(),
            rows: CaptureSet {
                sensor_count: rig.sensor_count(),
                captures: Vec::new(),
            },
            journal: Vec::new(),
            warnings: Vec::new(),
            exclusions: SuggestedExclusions::default(),
            fits: FitHistory::default(),
        })
    }

    pub fn is_session_dir(dir: &Path) -> bool {
        dir.join(SESSION_FILE).is_file()
    }

    pub fn open(dir: &Path) -> Result<Session, SessionError> {
        let session_path = dir.join(SESSION_FILE);
        if !session_path.is_file() {
            return Err(SessionError::NotASession {
                path: dir.to_path_buf(),
            });
        }
        let text = std::fs::read_to_string(&session_path).map_err(io_err(&session_path))?;
        let file: SessionFile = toml::from_str(&text).map_err(|e| SessionError::Invalid {
            path: session_path.clone(),
            message: e.to_string(),
        })?;
        if file.schema_version != 1 {
            return Err(SessionError::Invalid {
                path: session_path,
                message: format!(
                    "schema_version {} is not supported (1 is)",
                    file.schema_version
                ),
            });
        }
        let rig = Rig::load(&dir.join(&file.rig_file))?;
        let protocol = Protocol::load(&dir.join(&file.protocol_file))?;
        let mut warnings = Vec::new();

        let captures_path = dir.join(CAPTURES_FILE);
        let text = read_repairing(&captures_path, &mut warnings)?;
        let rows = CaptureSet::read_csv_allow_empty(
            text.as_bytes(),
            &captures_path.display().to_string(),
        )?;
        if rows.sensor_count != rig.sensor_count() {
            return Err(SessionError::Invalid {
                path: captures_path,
                message: format!(
                    "{} sensors in the captures, {} in the rig",
                    rows.sensor_count,
                    rig.sensor_count()
                ),
            });
        }
        let journal_path = dir.join(JOURNAL_FILE);
        let journal = if journal_path.exists() {
            let text = read_repairing(&journal_path, &mut warnings)?;
            parse_journal(&text, &journal_path, rows.captures.len(), &mut warnings)
        } else {
            Vec::new()
        };
        let exclusions = load_exclusions(dir, &mut warnings);
        let fits = FitHistory::load(dir, &mut warnings);
        Ok(Session {
            dir: dir.to_path_buf(),
            meta: file.meta,
            rig,
            protocol,
            rows,
            journal,
            warnings,
            exclusions,
            fits,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Every row as written, superseded ones included.
    pub fn all_rows(&self) -> &CaptureSet {
        &self.rows
    }

    pub fn journal(&self) -> &[JournalEntry] {
        &self.journal
    }

    /// Appends a capture for protocol step `step` (or for no step: an extra test capture)
    /// and forces it to disk before returning.
    pub fn append_capture(
        &mut self,
        step: Option<usize>,
        capture: Capture,
    ) -> Result<usize, SessionError> {
        let path = self.dir.join(CAPTURES_FILE);
        if capture.mean_counts.len() != self.rig.channel_count() {
            return Err(SessionError::Invalid {
                path,
                message: format!(
                    "capture has {} channels, the rig {}",
                    capture.mean_counts.len(),
                    self.rig.channel_count()
                ),
            });
        }
        let line = format!("{}\n", captures::format_row(&capture, true));
        append_synced(&path, &line)?;
        let row = self.rows.captures.len();
        self.rows.captures.push(capture);
        if let Some(step) = step {
            self.journal_append(JournalEntry {
                row: Some(row),
                step,
                action: JournalAction::Capture,
                time: chrono::Local::now().to_rfc3339(),
            })?;
        }
        Ok(row)
    }

    /// Marks a step as skipped (the operator chose not to capture it).
    pub fn skip_step(&mut self, step: usize) -> Result<(), SessionError> {
        self.journal_append(JournalEntry {
            row: None,
            step,
            action: JournalAction::Skip,
            time: chrono::Local::now().to_rfc3339(),
        })
    }

    fn journal_append(&mut self, entry: JournalEntry) -> Result<(), SessionError> {
        let path = self.dir.join(JOURNAL_FILE);
        let line = format!(
            "{},{},{},{}\n",
            entry.row.map(|r| r.to_string()).unwrap_or_default(),
            entry.step,
            match entry.action {
                JournalAction::Capture => "capture",
                JournalAction::Skip => "skip",
            },
            entry.time
        );
        append_synced(&path, &line)?;
        self.journal.push(entry);
        Ok(())
    }

    /// Latest state of every protocol step. Rows that the journal does not mention (a session
    /// written by another tool, or a crash between the two appends) are matched to the first
    /// pending step of the same kind and pose.
    pub fn step_states(&self) -> Vec<StepState> {
        let steps = &self.protocol.steps;
        let mut states = vec![StepState::Pending; steps.len()];
        let mut journaled = vec![false; self.rows.captures.len()];
        for e in &self.journal {
            if e.step >= steps.len() {
                continue;
            }
            match (e.action, e.row) {
                (JournalAction::Capture, Some(row)) if row < journaled.len() => {
                    journaled[row] = true;
                    states[e.step] = StepState::Captured { row };
                }
                (JournalAction::Skip, _)
                    if !matches!(states[e.step], StepState::Captured { .. }) =>
                {
                    states[e.step] = StepState::Skipped;
                }
                _ => {}
            }
        }
        for (row, capture) in self.rows.captures.iter().enumerate() {
            if journaled[row] {
                continue;
            }
            let matching = steps.iter().enumerate().position(|(i, s)| {
                states[i] == StepState::Pending
                    && s.kind == capture.kind
                    && match (&s.pose, &capture.pose) {
                        (None, None) => true,
                        (Some(a), Some(b)) => {
                            (a.position_m - b.position_m).norm() < 1e-6
                                && (a.direction - b.direction).norm() < 1e-6
                        }
                        _ => false,
                    }
            });
            if let Some(i) = matching {
                states[i] = StepState::Captured { row };
            }
        }
        states
    }

    /// The first step neither captured nor skipped: where a reopened session resumes.
    pub fn next_missing_step(&self) -> Option<usize> {
        self.step_states()
            .iter()
            .position(|s| *s == StepState::Pending)
    }

    /// The captures a fit should use: the latest row of every captured step, in protocol
    /// order, then rows that belong to no step (extra `test` captures), in file order.
    pub fn effective_captures(&self) -> CaptureSet {
        let states = self.step_states();
        let mut used = vec![false; self.rows.captures.len()];
        let mut captures = Vec::new();
        for state in &states {
            if let StepState::Captured { row } = state {
                used[*row] = true;
                captures.push(self.rows.captures[*row].clone());
            }
        }
        // Rows superseded by a redo are journaled but unused; keep only never-journaled extras.
        let mut journaled = vec![false; self.rows.captures.len()];
        for e in &self.journal {
            if let Some(r) = e.row.filter(|&r| r < journaled.len()) {
                journaled[r] = true;
            }
        }
        for (row, capture) in self.rows.captures.iter().enumerate() {
            if !used[row] && !journaled[row] && capture.kind == StepKind::Test {
                captures.push(capture.clone());
            }
        }
        CaptureSet {
            sensor_count: self.rows.sensor_count,
            captures,
        }
    }
}

/// What a fit of a session runs on: its effective captures and the calibration input made
/// from them, with the operator's exclusions applied unless asked not to. The GUI, its
/// cross-validation and `magcal fit`/`evaluate`/`health` all get their input here.
#[derive(Debug, Clone)]
pub struct FitInput {
    pub input: CalibrationInput,
    pub captures: CaptureSet,
    /// The exclusions applied (empty when ignored or none).
    pub applied: SuggestedExclusions,
}

impl FitInput {
    /// The bundle of a fit of this input: the applied exclusions keep the operator's reasons.
    pub fn bundle(&self, result: &CalibrationResult) -> CalibrationBundle {
        let mut result = result.clone();
        self.applied.record_reasons(&mut result, &self.captures);
        CalibrationBundle::from_result(&result, &self.input)
    }

    /// One line about the exclusions applied, for logs and stderr; `None` when none were.
    pub fn describe_applied(&self) -> Option<String> {
        if self.applied.is_empty() {
            return None;
        }
        let items: Vec<String> = self
            .applied
            .items
            .iter()
            .map(|e| {
                let what = match e.target {
                    ExclusionTarget::Sensor { id } => format!("sensor {id}"),
                    ExclusionTarget::Channel { index } => captures::channel_name(index),
                    ExclusionTarget::Pose { index } => format!("pose {index}"),
                };
                format!("{what} ({})", e.reason)
            })
            .collect();
        let shown = items.iter().take(6).cloned().collect::<Vec<_>>().join(", ");
        let more = items.len().saturating_sub(6);
        Some(format!(
            "{} operator exclusion{} applied: {shown}{}",
            items.len(),
            if items.len() == 1 { "" } else { "s" },
            if more > 0 {
                format!(" and {more} more")
            } else {
                String::new()
            }
        ))
    }
}

/// The operator's exclusions and the session's fits.
impl Session {
    /// `model` with the channels of the operator's excluded sensors and channels left out, so
    /// localization (evaluation, tracking) ignores what the fit was told to ignore.
    pub fn exclude_from_model(&self, model: &mut crate::model::ArrayModel) {
        model
            .excluded_channels
            .extend(self.exclusions.all_channels(&self.rig));
        model.excluded_channels.sort_unstable();
        model.excluded_channels.dedup();
    }

    /// What the operator chose to leave out of this session's fits.
    pub fn exclusions(&self) -> &SuggestedExclusions {
        &self.exclusions
    }

    /// Replaces the exclusions and saves them (atomically; the file is removed when there are
    /// none), so they survive a restart and every command sees them.
    pub fn set_exclusions(&mut self, exclusions: SuggestedExclusions) -> Result<(), SessionError> {
        let path = self.dir.join(EXCLUSIONS_FILE);
        if exclusions.is_empty() {
            match std::fs::remove_file(&path) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(SessionError::Io { path, source: e });
                }
                _ => {}
            }
        } else {
            crate::atomic_file::write_atomic_str(&path, &exclusions.to_toml_string())?;
        }
        self.exclusions = exclusions;
        Ok(())
    }

    /// The input of a fit of this session (see [`FitInput`]).
    pub fn fit_input(&self, apply_exclusions: bool) -> Result<FitInput, SessionError> {
        let captures = self.effective_captures();
        let mut input =
            CalibrationInput::from_captures(&self.rig, &captures).map_err(|source| {
                SessionError::Calibration {
                    path: self.dir.clone(),
                    source,
                }
            })?;
        let applied = if apply_exclusions {
            self.exclusions.clone()
        } else {
            SuggestedExclusions::default()
        };
        applied.apply_to(&mut input, &captures);
        Ok(FitInput {
            input,
            captures,
            applied,
        })
    }

    /// Every fit made in this session.
    pub fn fits(&self) -> &FitHistory {
        &self.fits
    }

    /// Saves `bundle` as a new fit of this session and makes it the active one.
    pub fn save_fit(
        &mut self,
        bundle: &CalibrationBundle,
        origin: &str,
    ) -> Result<FitRecord, SessionError> {
        Ok(self.fits.add(&self.dir, bundle, origin)?)
    }

    /// Makes fit `id` the active one (the one views and exports use).
    pub fn set_active_fit(&mut self, id: u32) -> Result<(), SessionError> {
        Ok(self.fits.set_active(&self.dir, id)?)
    }

    /// The active fit and its bundle, if the session has a fit.
    pub fn active_fit(&self) -> Result<Option<(FitRecord, CalibrationBundle)>, SessionError> {
        let Some(record) = self.fits.active().cloned() else {
            return Ok(None);
        };
        let bundle = self.fits.load_bundle(&self.dir, record.id)?;
        Ok(Some((record, bundle)))
    }

    /// Records fit `id`'s held-out error (mean 3-D, mm) once it has been evaluated.
    pub fn set_fit_held_out_error(&mut self, id: u32, error_mm: f64) -> Result<(), SessionError> {
        Ok(self.fits.set_held_out_error(&self.dir, id, error_mm)?)
    }

    /// Whether fit `id` was made on the session's current captures and exclusions (its input
    /// digest matches); `None` when the current input cannot be built.
    pub fn fit_is_current(&self, id: u32) -> Option<bool> {
        let record = self.fits.get(id)?;
        let now = self.fit_input(true).ok()?;
        Some(now.input.digest_hex() == record.input_digest)
    }
}

/// Reads `exclusions.toml` of the session in `dir`; a damaged file is reported by name and
/// ignored (the fit then uses everything, and says so).
fn load_exclusions(dir: &Path, warnings: &mut Vec<String>) -> SuggestedExclusions {
    let path = dir.join(EXCLUSIONS_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Default::default(),
        Err(e) => {
            warnings.push(format!("{}: {e}; no exclusions applied", path.display()));
            return Default::default();
        }
    };
    match SuggestedExclusions::from_toml_str(&text, &path.display().to_string()) {
        Ok(exclusions) => exclusions,
        Err(e) => {
            warnings.push(format!("{e}; no exclusions applied"));
            Default::default()
        }
    }
}

fn write_new(path: &Path, text: &str) -> Result<(), SessionError> {
    let mut f = File::create(path).map_err(io_err(path))?;
    f.write_all(text.as_bytes()).map_err(io_err(path))?;
    f.sync_all().map_err(io_err(path))
}

fn append_synced(path: &Path, line: &str) -> Result<(), SessionError> {
    let mut f = OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(io_err(path))?;
    f.write_all(line.as_bytes()).map_err(io_err(path))?;
    f.sync_data().map_err(io_err(path))
}

/// Reads a file written by appends; a torn last line (no newline) is cut off the file and
/// reported, so later appends start on a fresh line.
fn read_repairing(path: &Path, warnings: &mut Vec<String>) -> Result<String, SessionError> {
    let mut text = std::fs::read_to_string(path).map_err(io_err(path))?;
    if !text.is_empty() && !text.ends_with('\n') {
        let keep = text.rfind('\n').map(|i| i + 1).unwrap_or(0);
        warnings.push(format!(
            "{}: dropped an incomplete last line ({} bytes), probably from a crash mid-write",
            path.display(),
            text.len() - keep
        ));
        text.truncate(keep);
        let f = OpenOptions::new()
            .write(true)
            .open(path)
            .map_err(io_err(path))?;
        f.set_len(keep as u64).map_err(io_err(path))?;
    }
    Ok(text)
}

fn parse_journal(
    text: &str,
    path: &Path,
    row_count: usize,
    warnings: &mut Vec<String>,
) -> Vec<JournalEntry> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        if line.trim().is_empty() {
            continue;
        }
        let cells: Vec<&str> = line.splitn(4, ',').collect();
        let parsed = (|| {
            if cells.len() != 4 {
                return None;
            }
            let row = if cells[0].is_empty() {
                None
            } else {
                Some(cells[0].parse::<usize>().ok()?)
            };
            let step = cells[1].parse::<usize>().ok()?;
            let action = match cells[2] {
                "capture" => JournalAction::Capture,
                "skip" => JournalAction::Skip,
                _ => return None,
            };
            if action == JournalAction::Capture && row.is_none_or(|r| r >= row_count) {
                return None;
            }
            Some(JournalEntry {
                row,
                step,
                action,
                time: cells[3].to_string(),
            })
        })();
        match parsed {
            Some(e) => out.push(e),
            None => warnings.push(format!(
                "{}: line {}: ignored unreadable journal entry `{line}`",
                path.display(),
                i + 1
            )),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simulator::{SimConfig, VirtualRig};

    fn setup() -> (tempfile::TempDir, Rig, Protocol, VirtualRig) {
        let dir = tempfile::tempdir().unwrap();
        let rig = Rig::default_rig();
        let protocol = Protocol::default_protocol();
        let vr = VirtualRig::new(rig.clone(), SimConfig::default());
        (dir, rig, protocol, vr)
    }

    #[test]
    fn captures_persist_and_resume_at_first_missing_step() {
        let (tmp, rig, protocol, mut vr) = setup();
        let dir = tmp.path().join("s1");
        let meta = SessionMeta {
            name: "s1".into(),
            operator: "op".into(),
            ..Default::default()
        };
        let mut s = Session::create(&dir, meta, &rig, &protocol).unwrap();
        assert!(Session::create(&dir, SessionMeta::default(), &rig, &protocol).is_err());
        for step in 0..4 {
            let st = &protocol.steps[step];
            vr.place_magnet(st.pose);
            s.append_capture(Some(step), vr.capture(st.kind, st.pose, 3))
                .unwrap();
        }
        s.skip_step(4).unwrap();
        // Redo step 2: the newer row wins.
        let st = &protocol.steps[2];
        let redo = vr.capture(st.kind, st.pose, 3);
        s.append_capture(Some(2), redo.clone()).unwrap();
        drop(s);

        let s = Session::open(&dir).unwrap();
        assert!(s.warnings.is_empty(), "{:?}", s.warnings);
        assert_eq!(s.meta.operator, "op");
        assert_eq!(s.all_rows().captures.len(), 5);
        assert_eq!(s.next_missing_step(), Some(5));
        let states = s.step_states();
        assert_eq!(states[2], StepState::Captured { row: 4 });
        assert_eq!(states[4], StepState::Skipped);
        let eff = s.effective_captures();
        assert_eq!(eff.captures.len(), 4);
        // Loads back exactly what was written (4-decimal CSV precision).
        for (a, b) in eff.captures[2].mean_counts.iter().zip(&redo.mean_counts) {
            assert!((a - b).abs() < 1e-4);
        }
    }

    #[test]
    fn torn_last_line_is_dropped_and_appends_continue() {
        let (tmp, rig, protocol, mut vr) = setup();
        let dir = tmp.path().join("torn");
        let mut s = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
        s.append_capture(Some(0), vr.capture(StepKind::Baseline, None, 2))
            .unwrap();
        drop(s);
        let mut f = OpenOptions::new()
            .append(true)
            .open(dir.join(CAPTURES_FILE))
            .unwrap();
        f.write_all(b"pose,0.1,0.2,0.3,1,0,0,5,35000.1,3500")
            .unwrap();
        drop(f);
        let mut s = Session::open(&dir).unwrap();
        assert_eq!(s.warnings.len(), 1, "{:?}", s.warnings);
        assert_eq!(s.all_rows().captures.len(), 1);
        let st = &protocol.steps[1];
        vr.place_magnet(st.pose);
        s.append_capture(Some(1), vr.capture(st.kind, st.pose, 2))
            .unwrap();
        let s = Session::open(&dir).unwrap();
        assert!(s.warnings.is_empty());
        assert_eq!(s.next_missing_step(), Some(2));
    }

    #[test]
    fn rows_without_journal_are_matched_by_pose() {
        let (tmp, rig, protocol, mut vr) = setup();
        let dir = tmp.path().join("nojournal");
        let mut s = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
        for step in 0..3 {
            let st = &protocol.steps[step];
            s.append_capture(None, vr.capture(st.kind, st.pose, 2))
                .unwrap();
        }
        let s = Session::open(&dir).unwrap();
        assert_eq!(s.next_missing_step(), Some(3));
    }

    #[test]
    fn opening_a_non_session_names_the_folder() {
        let tmp = tempfile::tempdir().unwrap();
        let err = Session::open(tmp.path()).unwrap_err().to_string();
        assert!(err.contains("not a session folder"), "{err}");
    }
}

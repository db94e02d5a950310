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
//! crash loses at most the pose in progress. Whole files (the session's initial files, a
//! repair) go through [`crate::atomic_file`].
//!
//! Opening a session never writes. A last line without a newline that still parses as a
//! complete row (or journal entry) is kept, and the next append writes the missing newline
//! first. A last line that does not parse (torn by a crash mid-write) is left out in memory,
//! recorded in [`Session::torn`] and reported in [`Session::warnings`]; the file stays as it
//! is. Appending to such a session is refused until [`Session::repair`] rewrites the file
//! without the torn line (keeping a backup): a user interface offers that repair when it
//! reopens a session whose `torn` is not empty.

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::atomic_file::{self, WriteError};
use crate::bundle::CalibrationBundle;
use crate::calibration::{CalibrationError, CalibrationInput, CalibrationResult};
use crate::captures::{self, Capture, CaptureSet, CapturesError};
use crate::fit_history::{FitHistory, FitHistoryError, FitRecord};
use crate::health::SuggestedExclusions;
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
    /// The OS error is part of the message (and not chained as a source as well, so that
    /// `anyhow`'s `{:#}` prints it once).
    #[error("{path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}: not a session folder (no {SESSION_FILE})")]
    NotASession { path: PathBuf },
    #[error("{path}: a session already exists there")]
    AlreadyExists { path: PathBuf },
    /// Creating a session in a folder that already holds one of its files.
    #[error(
        "{path}: already exists; refusing to create a session over it (pick a new or empty \
         folder)"
    )]
    WouldOverwrite { path: PathBuf },
    /// Appending to a file whose last line is torn (see [`Session::repair`]).
    #[error(
        "{path}: line {line} is an incomplete last line (cut off mid-write); repair the session \
         first (the repair keeps a backup), then capture again"
    )]
    TornLine { path: PathBuf, line: usize },
    /// The file changed on disk since the session was opened; reopen it before repairing.
    #[error("{path}: changed on disk since the session was opened; reopen the session first")]
    Changed { path: PathBuf },
    #[error(transparent)]
    Write(#[from] WriteError),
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
    /// The calibration error is part of the message, not chained (printed once).
    #[error("{}: {error}", path.display())]
    Calibration {
        path: PathBuf,
        error: CalibrationError,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SessionError + '_ {
    move |error| SessionError::Io {
        path: path.to_path_buf(),
        error,
    }
}

/// A last line without a newline that does not parse: most likely cut off by a crash while it
/// was being appended. It is left out of the session in memory; the file keeps it until
/// [`Session::repair`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TornLine {
    pub path: PathBuf,
    /// 1-based line number in the file.
    pub line: usize,
    /// Its length in bytes.
    pub bytes: usize,
    /// Where it starts: the file's length once it is removed.
    pub offset: u64,
}

impl TornLine {
    /// The warning the session reports for it.
    pub fn warning(&self) -> String {
        format!(
            "{}: line {}: incomplete last line ({} bytes, no newline at the end), probably cut \
             off by a crash mid-write; left out (the file is not changed; repairing the session \
             removes it and keeps a backup)",
            self.path.display(),
            self.line,
            self.bytes
        )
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
    /// Torn last lines left out while opening (at most one per file): appends are refused
    /// until [`Session::repair`] removes them.
    pub torn: Vec<TornLine>,
    /// The file's last line has no newline (but is complete): the next append writes one first.
    captures_unterminated: bool,
    journal_unterminated: bool,
    /// The optional columns of this session's captures file (older sessions have no `t_s`):
    /// appended rows match its header.
    captures_columns: captures::Columns,
    /// When the session was created (`meta.created`), the origin of the captures' `t_s`.
    created: Option<chrono::DateTime<chrono::FixedOffset>>,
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
        // Not over the files of another (half-written, or copied) session either.
        if let Some(name) = atomic_file::SESSION_FILES
            .iter()
            .find(|name| dir.join(name).symlink_metadata().is_ok())
        {
            return Err(SessionError::WouldOverwrite {
                path: dir.join(name),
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
            &format!(
                "{}\n",
                captures::header_for(rig.sensor_count(), captures::Columns::ALL)
            ),
        )?;
        write_new(&dir.join(JOURNAL_FILE), JOURNAL_HEADER)?;
        // session.toml last: its presence marks a complete session folder.
        write_new(&dir.join(SESSION_FILE), &text)?;
        Ok(Session {
            dir: dir.to_path_buf(),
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
            torn: Vec::new(),
            captures_unterminated: false,
            journal_unterminated: false,
            captures_columns: captures::Columns::ALL,
            created: chrono::DateTime::parse_from_rfc3339(meta.created.trim()).ok(),
            meta,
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
        let mut torn = Vec::new();

        let captures_path = dir.join(CAPTURES_FILE);
        let captures_file = AppendedFile::read(&captures_path)?;
        let origin = captures_path.display().to_string();
        let parse = |text: &str| CaptureSet::read_csv_allow_empty(text.as_bytes(), &origin);
        let mut captures_unterminated = false;
        let rows = match &captures_file.tail {
            None => parse(&captures_file.text)?,
            Some(tail) => match parse(&captures_file.text) {
                Ok(rows) => {
                    captures_unterminated = true;
                    rows
                }
                // The last line does not parse: torn if everything before it is fine.
                Err(full_error) => match parse(captures_file.head()) {
                    Ok(rows) => {
                        torn.push(tail.torn(&captures_path));
                        rows
                    }
                    Err(_) => return Err(full_error.into()),
                },
            },
        };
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
        let mut journal_unterminated = false;
        let journal = if journal_path.exists() {
            let journal_file = AppendedFile::read(&journal_path)?;
            let row_count = rows.captures.len();
            let mut journal =
                parse_journal(journal_file.head(), &journal_path, row_count, &mut warnings);
            if let Some(tail) = &journal_file.tail {
                let complete = if tail.line == 1 {
                    // The header itself.
                    tail.text.trim() == JOURNAL_HEADER.trim_end()
                } else {
                    // A complete entry ends with its RFC 3339 time; a cut one does not parse.
                    match parse_journal_line(&tail.text, row_count) {
                        Some(entry)
                            if chrono::DateTime::parse_from_rfc3339(entry.time.trim()).is_ok() =>
                        {
                            journal.push(entry);
                            true
                        }
                        _ => tail.text.trim().is_empty(),
                    }
                };
                if complete {
                    journal_unterminated = true;
                } else {
                    torn.push(tail.torn(&journal_path));
                }
            }
            journal
        } else {
            Vec::new()
        };
        let exclusions = load_exclusions(dir, &mut warnings);
        let fits = FitHistory::load(dir, &mut warnings);
        warnings.extend(torn.iter().map(TornLine::warning));
        let captures_columns = captures::Columns::of_file_text(&captures_file.text);
        let created = chrono::DateTime::parse_from_rfc3339(file.meta.created.trim()).ok();
        Ok(Session {
            dir: dir.to_path_buf(),
            meta: file.meta,
            captures_columns,
            created,
            rig,
            protocol,
            rows,
            journal,
            warnings,
            exclusions,
            fits,
            torn,
            captures_unterminated,
            journal_unterminated,
        })
    }

    /// Rewrites every file with a torn last line ([`Session::torn`]) without it, through the
    /// atomic write path, after copying the file as it was to `NAME.bak-YYYYMMDDTHHMMSS`
    /// beside it. Returns the backups written (none when nothing was torn). Refuses a file
    /// that changed on disk since the session was opened.
    pub fn repair(&mut self) -> Result<Vec<PathBuf>, SessionError> {
        let mut backups = Vec::new();
        while let Some(torn) = self.torn.first().cloned() {
            let bytes = std::fs::read(&torn.path).map_err(io_err(&torn.path))?;
            let offset = usize::try_from(torn.offset).unwrap_or(usize::MAX);
            if bytes.len() != offset.saturating_add(torn.bytes) || bytes.last() == Some(&b'\n') {
                return Err(SessionError::Changed { path: torn.path });
            }
            let backup = backup_path(&torn.path);
            atomic_file::write_atomic(&backup, &bytes)?;
            let journal_header_torn = offset == 0 && torn.path == self.dir.join(JOURNAL_FILE);
            let kept = if journal_header_torn {
                JOURNAL_HEADER.as_bytes()
            } else {
                &bytes[..offset]
            };
            atomic_file::write_atomic(&torn.path, kept)?;
            backups.push(backup);
            let warning = torn.warning();
            self.warnings.retain(|w| *w != warning);
            self.torn.remove(0);
        }
        Ok(backups)
    }

    /// Refuses to append to `path` while its torn last line is unrepaired.
    fn refuse_torn(&self, path: &Path) -> Result<(), SessionError> {
        match self.torn.iter().find(|t| t.path == path) {
            Some(t) => Err(SessionError::TornLine {
                path: t.path.clone(),
                line: t.line,
            }),
            None => Ok(()),
        }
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
    /// and forces it to disk before returning. A capture without a time gets the present one,
    /// in seconds since the session was created (the end of the capture: it was just taken).
    pub fn append_capture(
        &mut self,
        step: Option<usize>,
        mut capture: Capture,
    ) -> Result<usize, SessionError> {
        if capture.t_s.is_none() {
            capture.t_s = self.seconds_since_created();
        }
        if !self.captures_columns.time {
            // An older session's file has no `t_s` column: its order stands for time.
            capture.t_s = None;
        }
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
        self.refuse_torn(&path)?;
        self.refuse_torn(&self.dir.join(JOURNAL_FILE))?;
        let line = format!(
            "{}\n",
            captures::format_row(&capture, self.captures_columns)
        );
        append_synced(&path, &line, &mut self.captures_unterminated)?;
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

    /// Seconds from the session's creation to now (`None` when its creation time is unreadable).
    pub fn seconds_since_created(&self) -> Option<f64> {
        let created = self.created?;
        let now = chrono::Local::now().fixed_offset();
        let ms = (now - created).num_milliseconds();
        Some(ms as f64 / 1e3)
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
        self.refuse_torn(&path)?;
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
        append_synced(&path, &line, &mut self.journal_unterminated)?;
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
    pub fn bundle(
        &self,
        result: &CalibrationResult,
    ) -> Result<CalibrationBundle, crate::bundle::BundleError> {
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
                let what = crate::health::describe_target(&e.target, &self.input.nominal);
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
    /// The models every evaluation of this session compares: the nominal rig (before) and
    /// `calibrated` (after), both with the operator's exclusions left out. The workbench's
    /// error maps and `magcal evaluate` both take them from here.
    pub fn evaluation_models(
        &self,
        calibrated: crate::model::ArrayModel,
    ) -> (crate::model::ArrayModel, crate::model::ArrayModel) {
        let mut before = crate::model::ArrayModel::nominal(&self.rig);
        let mut after = calibrated;
        self.exclude_from_model(&mut before);
        self.exclude_from_model(&mut after);
        (before, after)
    }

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
                    return Err(SessionError::Io { path, error: e });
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
        let mut input = CalibrationInput::from_captures(&self.rig, &captures).map_err(|error| {
            SessionError::Calibration {
                path: self.dir.clone(),
                error,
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

const JOURNAL_HEADER: &str = "row,step,action,time\n";

/// Writes one of a new session's files (the caller has checked that none exists).
fn write_new(path: &Path, text: &str) -> Result<(), SessionError> {
    Ok(atomic_file::write_atomic_str(path, text)?)
}

/// Appends one line and syncs it. When the file's last line had no newline, writes one first
/// (in the same write) and clears `unterminated`.
fn append_synced(path: &Path, line: &str, unterminated: &mut bool) -> Result<(), SessionError> {
    let mut f = OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(io_err(path))?;
    let text = if *unterminated {
        format!("\n{line}")
    } else {
        line.to_string()
    };
    f.write_all(text.as_bytes()).map_err(io_err(path))?;
    f.sync_data().map_err(io_err(path))?;
    *unterminated = false;
    Ok(())
}

/// `NAME.bak-YYYYMMDDTHHMMSS` beside `path`, with `-2`, `-3` … if that exists.
fn backup_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let stamp = chrono::Local::now().format("%Y%m%dT%H%M%S");
    let base = path.with_file_name(format!("{name}.bak-{stamp}"));
    let mut candidate = base.clone();
    let mut n = 2;
    while candidate.symlink_metadata().is_ok() {
        candidate = PathBuf::from(format!("{}-{n}", base.display()));
        n += 1;
    }
    candidate
}

/// A file written by appends, as read: its text and, when it does not end with a newline,
/// its last line.
struct AppendedFile {
    text: String,
    tail: Option<Tail>,
}

struct Tail {
    text: String,
    /// 1-based line number.
    line: usize,
    /// Byte offset where it starts.
    offset: usize,
    bytes: usize,
}

impl Tail {
    fn torn(&self, path: &Path) -> TornLine {
        TornLine {
            path: path.to_path_buf(),
            line: self.line,
            bytes: self.bytes,
            offset: self.offset as u64,
        }
    }
}

impl AppendedFile {
    /// Reads `path` without changing it. The complete lines must be UTF-8; a last line
    /// without a newline may be anything (it is torn if it is not text).
    fn read(path: &Path) -> Result<AppendedFile, SessionError> {
        // Read whole, then parsed into about two and a half times as much again (see
        // `CaptureSet::load_csv`): refused up front when that is over the memory limit.
        if let Ok(meta) = std::fs::metadata(path) {
            crate::memory::check_limit(
                || format!("reading {} ({} bytes)", path.display(), meta.len()),
                meta.len().saturating_mul(4),
            )
            .map_err(|e| SessionError::Invalid {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        }
        let mut bytes = std::fs::read(path).map_err(io_err(path))?;
        let head_len = match bytes.last() {
            None | Some(b'\n') => bytes.len(),
            Some(_) => bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1),
        };
        // The text is the bytes themselves, not a copy (the file may be large).
        let tail_bytes = bytes.split_off(head_len);
        let mut text = String::from_utf8(bytes).map_err(|e| {
            let line = e.as_bytes()[..e.utf8_error().valid_up_to()]
                .iter()
                .filter(|&&b| b == b'\n')
                .count()
                + 1;
            SessionError::Invalid {
                path: path.to_path_buf(),
                message: format!("line {line}: not UTF-8 text"),
            }
        })?;
        let tail = (!tail_bytes.is_empty()).then(|| {
            let tail_text = std::str::from_utf8(&tail_bytes)
                .map(str::to_string)
                // Not text: certainly not a complete line; keep it torn.
                .unwrap_or_else(|_| "\u{fffd}".into());
            let line = text.matches('\n').count() + 1;
            text.push_str(&tail_text);
            Tail {
                text: tail_text,
                line,
                offset: head_len,
                bytes: tail_bytes.len(),
            }
        });
        Ok(AppendedFile { text, tail })
    }

    /// The complete (newline-terminated) lines.
    fn head(&self) -> &str {
        match &self.tail {
            Some(t) => &self.text[..t.offset],
            None => &self.text,
        }
    }
}

/// One journal line (`row,step,action,time`), or `None` if it does not parse or names a row
/// the captures do not have.
fn parse_journal_line(line: &str, row_count: usize) -> Option<JournalEntry> {
    let cells: Vec<&str> = line.splitn(4, ',').collect();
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
        match parse_journal_line(line, row_count) {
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
    fn captures_are_stamped_with_their_time_unless_the_file_predates_it() {
        let tmp = tempfile::tempdir().unwrap();
        let (dir, protocol, mut vr) = one_capture(&tmp, "timed");
        let text = std::fs::read_to_string(dir.join(CAPTURES_FILE)).unwrap();
        assert!(text.lines().next().unwrap().contains(",t_s,"));
        let mut s = Session::open(&dir).unwrap();
        let first = s.all_rows().captures[0].t_s.expect("stamped");
        assert!((0.0..60.0).contains(&first), "{first}");
        // A time the capture brings (the simulator's clock) is kept.
        let st = &protocol.steps[1];
        let mut c = vr.capture(st.kind, st.pose, 2);
        c.t_s = Some(1234.5);
        s.append_capture(Some(1), c).unwrap();
        let s = Session::open(&dir).unwrap();
        assert_eq!(s.all_rows().captures[1].t_s, Some(1234.5));

        // A session written before `t_s`: its header has no such column, and appends match it.
        let old = tmp.path().join("old");
        let (_, rig, protocol, mut vr) = setup();
        drop(Session::create(&old, SessionMeta::default(), &rig, &protocol).unwrap());
        let header = captures::header_for(
            rig.sensor_count(),
            captures::Columns {
                std: true,
                time: false,
            },
        );
        std::fs::write(old.join(CAPTURES_FILE), format!("{header}\n")).unwrap();
        let mut s = Session::open(&old).unwrap();
        s.append_capture(Some(0), vr.capture(StepKind::Baseline, None, 2))
            .unwrap();
        let s = Session::open(&old).unwrap();
        assert!(s.warnings.is_empty(), "{:?}", s.warnings);
        assert_eq!(s.all_rows().captures.len(), 1);
        assert_eq!(s.all_rows().captures[0].t_s, None);
    }

    fn append_bytes(path: &Path, bytes: &[u8]) {
        let mut f = OpenOptions::new().append(true).open(path).unwrap();
        f.write_all(bytes).unwrap();
    }

    /// A session with one baseline capture (step 0), closed.
    fn one_capture(tmp: &tempfile::TempDir, name: &str) -> (PathBuf, Protocol, VirtualRig) {
        let (_, rig, protocol, mut vr) = setup();
        let dir = tmp.path().join(name);
        let mut s = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
        s.append_capture(Some(0), vr.capture(StepKind::Baseline, None, 2))
            .unwrap();
        (dir, protocol, vr)
    }

    #[test]
    fn torn_last_line_is_left_in_the_file_and_appends_wait_for_a_repair() {
        let tmp = tempfile::tempdir().unwrap();
        let (dir, protocol, mut vr) = one_capture(&tmp, "torn");
        let captures = dir.join(CAPTURES_FILE);
        append_bytes(&captures, b"pose,0.1,0.2,0.3,1,0,0,5,35000.1,3500");
        let before = std::fs::read(&captures).unwrap();

        let mut s = Session::open(&dir).unwrap();
        assert_eq!(std::fs::read(&captures).unwrap(), before, "open wrote");
        assert_eq!(s.all_rows().captures.len(), 1);
        assert_eq!(s.torn.len(), 1, "{:?}", s.torn);
        let torn = &s.torn[0];
        assert_eq!((torn.path.as_path(), torn.line), (captures.as_path(), 3));
        assert_eq!(torn.bytes, 37);
        assert_eq!(torn.offset as usize + torn.bytes, before.len());
        assert_eq!(s.warnings.len(), 1, "{:?}", s.warnings);
        assert!(
            s.warnings[0].contains("captures.csv: line 3"),
            "{}",
            s.warnings[0]
        );

        let st = &protocol.steps[1];
        vr.place_magnet(st.pose);
        let capture = vr.capture(st.kind, st.pose, 2);
        let err = s.append_capture(Some(1), capture.clone()).unwrap_err();
        assert!(
            matches!(err, SessionError::TornLine { line: 3, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("repair"), "{err}");
        assert!(s.skip_step(1).is_ok(), "the journal is not torn");
        assert_eq!(std::fs::read(&captures).unwrap(), before);

        let backups = s.repair().unwrap();
        assert_eq!(backups.len(), 1);
        let backup_name = backups[0]
            .file_name()
            .unwrap()
            .to_string_lossy()
            .into_owned();
        assert!(
            backup_name.starts_with("captures.csv.bak-"),
            "{backup_name}"
        );
        assert_eq!(std::fs::read(&backups[0]).unwrap(), before);
        assert_eq!(
            std::fs::read(&captures).unwrap(),
            &before[..torn_offset(&before)]
        );
        assert!(s.torn.is_empty() && s.warnings.is_empty());
        assert!(s.repair().unwrap().is_empty(), "nothing left to repair");
        s.append_capture(Some(1), capture).unwrap();
        let s = Session::open(&dir).unwrap();
        assert!(s.warnings.is_empty(), "{:?}", s.warnings);
        assert_eq!(s.all_rows().captures.len(), 2);
        assert_eq!(s.next_missing_step(), Some(2));
    }

    fn torn_offset(bytes: &[u8]) -> usize {
        bytes.iter().rposition(|&b| b == b'\n').unwrap() + 1
    }

    #[test]
    fn complete_last_lines_without_newline_are_kept_and_the_next_append_ends_them() {
        let tmp = tempfile::tempdir().unwrap();
        let (dir, protocol, mut vr) = one_capture(&tmp, "unterminated");
        let mut originals = Vec::new();
        for name in [CAPTURES_FILE, JOURNAL_FILE] {
            let path = dir.join(name);
            let mut bytes = std::fs::read(&path).unwrap();
            assert_eq!(bytes.pop(), Some(b'\n'));
            std::fs::write(&path, &bytes).unwrap();
            originals.push((path, bytes));
        }
        let mut s = Session::open(&dir).unwrap();
        for (path, bytes) in &originals {
            assert_eq!(&std::fs::read(path).unwrap(), bytes, "open wrote {path:?}");
        }
        assert!(
            s.warnings.is_empty() && s.torn.is_empty(),
            "{:?}",
            s.warnings
        );
        assert_eq!(s.all_rows().captures.len(), 1);
        assert_eq!(s.journal().len(), 1);
        assert_eq!(s.next_missing_step(), Some(1));

        let st = &protocol.steps[1];
        vr.place_magnet(st.pose);
        s.append_capture(Some(1), vr.capture(st.kind, st.pose, 2))
            .unwrap();
        for (path, bytes) in &originals {
            let now = std::fs::read(path).unwrap();
            assert_eq!(&now[..bytes.len()], &bytes[..]);
            assert_eq!(now[bytes.len()], b'\n', "{path:?}: newline written first");
            assert!(now.ends_with(b"\n"));
        }
        let s = Session::open(&dir).unwrap();
        assert!(s.warnings.is_empty(), "{:?}", s.warnings);
        assert_eq!(s.all_rows().captures.len(), 2);
        assert_eq!(s.journal().len(), 2);
        assert_eq!(s.next_missing_step(), Some(2));
    }

    #[test]
    fn torn_journal_entry_is_reported_and_repaired() {
        let tmp = tempfile::tempdir().unwrap();
        let (dir, _, mut vr) = one_capture(&tmp, "journal");
        let journal = dir.join(JOURNAL_FILE);
        // Cut inside the time: the entry's fields parse but its time does not.
        append_bytes(&journal, b"0,0,capture,2026-12-16T08:21:33.1");
        let before = std::fs::read(&journal).unwrap();
        let mut s = Session::open(&dir).unwrap();
        assert_eq!(std::fs::read(&journal).unwrap(), before);
        assert_eq!(s.torn.len(), 1);
        assert_eq!(s.torn[0].line, 3);
        assert!(
            s.warnings[0].contains("journal.csv: line 3"),
            "{:?}",
            s.warnings
        );
        assert_eq!(s.journal().len(), 1);
        let capture = vr.capture(StepKind::Baseline, None, 2);
        let err = s.append_capture(None, capture.clone()).unwrap_err();
        assert!(err.to_string().contains("journal.csv: line 3"), "{err}");
        // The file changed since: the repair refuses rather than cut someone else's line.
        append_bytes(&journal, b"\n");
        assert!(matches!(s.repair(), Err(SessionError::Changed { .. })));
        std::fs::write(&journal, &before).unwrap();
        s.repair().unwrap();
        s.append_capture(None, capture).unwrap();
        let s = Session::open(&dir).unwrap();
        assert!(
            s.warnings.is_empty() && s.torn.is_empty(),
            "{:?}",
            s.warnings
        );
        assert_eq!(s.all_rows().captures.len(), 2);
    }

    #[test]
    fn a_torn_journal_header_is_repaired_to_the_header() {
        let tmp = tempfile::tempdir().unwrap();
        let (dir, _, mut vr) = one_capture(&tmp, "header");
        let journal = dir.join(JOURNAL_FILE);
        std::fs::write(&journal, "row,st").unwrap();
        let mut s = Session::open(&dir).unwrap();
        assert_eq!(s.torn.len(), 1);
        assert_eq!((s.torn[0].line, s.torn[0].offset), (1, 0));
        s.repair().unwrap();
        assert_eq!(std::fs::read_to_string(&journal).unwrap(), JOURNAL_HEADER);
        s.append_capture(Some(0), vr.capture(StepKind::Baseline, None, 2))
            .unwrap();
        let s = Session::open(&dir).unwrap();
        assert!(s.warnings.is_empty(), "{:?}", s.warnings);
        assert_eq!(s.journal().len(), 1);
        assert_eq!(s.step_states()[0], StepState::Captured { row: 1 });
    }

    #[test]
    fn create_refuses_a_folder_holding_session_files() {
        let (tmp, rig, protocol, _) = setup();
        for name in [CAPTURES_FILE, JOURNAL_FILE, "truth.toml", "raw"] {
            let dir = tmp.path().join(format!("with-{name}"));
            std::fs::create_dir(&dir).unwrap();
            std::fs::write(dir.join(name), "keep me").unwrap();
            let err = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap_err();
            assert!(matches!(err, SessionError::WouldOverwrite { .. }), "{err}");
            assert!(err.to_string().contains(name), "{err}");
            assert_eq!(std::fs::read_to_string(dir.join(name)).unwrap(), "keep me");
            assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "{name}");
        }
        // Unrelated files are fine.
        let dir = tmp.path().join("notes");
        std::fs::create_dir(&dir).unwrap();
        std::fs::write(dir.join("README.txt"), "x").unwrap();
        Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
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
    fn io_errors_name_the_file_and_carry_the_os_text_once() {
        let tmp = tempfile::tempdir().unwrap();
        let (dir, _, _) = one_capture(&tmp, "missing");
        std::fs::remove_file(dir.join(CAPTURES_FILE)).unwrap();
        let err = Session::open(&dir).unwrap_err();
        assert!(std::error::Error::source(&err).is_none(), "{err:?}");
        let text = err.to_string();
        assert!(text.contains("captures.csv"), "{text}");
        assert_eq!(text.matches("os error").count(), 1, "{text}");
    }

    #[test]
    fn opening_a_non_session_names_the_folder() {
        let tmp = tempfile::tempdir().unwrap();
        let err = Session::open(tmp.path()).unwrap_err().to_string();
        assert!(err.contains("not a session folder"), "{err}");
    }
}

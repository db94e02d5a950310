//! A calibration session on disk: `sessions/NAME/` with
//! - `session.toml`: name, operator, notes, creation time, which files hold the rig and protocol;
//! - `rig.toml`, `protocol.toml`: copies, so the session stays readable if the originals change;
//! - `captures.csv`: SPEC §10 rows, appended and flushed to disk one row per capture;
//! - `journal.csv`: which protocol step each row belongs to (`row,step,action,time`), so a redo
//!   supersedes the earlier row and a reopened session resumes at the first missing step;
//! - `exclusions.toml`: what the operator left out of the fits ([`Session::exclusions`],
//!   [`Session::set_exclusions`], saved atomically). A damaged file (a typo, a missing field,
//!   binary content) is never read as "no exclusions": the session opens, but every fit of it
//!   is refused naming the file, line and column ([`Session::check_fit_files`]) unless the
//!   exclusions are explicitly left out;
//! - `fits/`: every fit made in the session as a bundle, one active ([`Session::fits`],
//!   [`Session::save_fit`], [`Session::set_active_fit`], [`Session::active_fit`]; see
//!   `fit_history.rs`), restored on reopening.
//!
//! One writer at a time ([`crate::session_lock`]): every write here runs under the session's
//! lock, the one this `Session` holds ([`Session::take_lock`], the window's for as long as it
//! has the session open) or else one taken just around the write; a write refused because
//! someone else holds it names the holder. Opening never takes it (a command that reads never
//! writes, not even the lock file).
//!
//! What a session means is decided here, once: [`Session::fit_input`] is the input of every fit
//! of the session (its effective captures with the exclusions applied), for the GUI and every
//! command alike. It is refused while the session's files disagree ([`Session::check_fit_files`]):
//! a damaged exclusions file, or a journal that files captures under steps `protocol.toml`
//! does not have (a fit would silently leave those captures out).
//!
//! Nothing captured is ever rewritten: every capture is an append followed by `sync_data`, so a
//! crash loses at most the pose in progress. Whole files (the session's initial files, a
//! repair) go through [`crate::atomic_file`].
//!
//! An append that fails (disk full, file-size limit, I/O error) is undone: the file is cut back
//! to its length before it and synced, so it still ends in its last complete row, and the
//! error says so ([`SessionError::AppendFailed`]); the caller keeps the capture to retry. When
//! the journal entry of a capture cannot be written, the capture's row is cut back too.
//!
//! Opening a session never writes. A last line without a newline that still parses as a
//! complete row (or journal entry) is kept, and the next append writes the missing newline
//! first. A last line that does not parse (torn by a crash mid-write) is left out in memory,
//! recorded in [`Session::torn`] and reported in [`Session::warnings`]; the file stays as it
//! is. A complete line before it that does not parse (a disk error, an older torn append that
//! the next one was glued onto) is left out the same way and recorded in [`Session::damaged`];
//! journal entries keep pointing at the right rows (they number the file's rows, damaged ones
//! included, and are mapped onto the rows loaded). Appending to such a session is refused
//! until [`Session::repair`] rewrites the files without those lines (keeping a backup of each,
//! and renumbering the journal): a user interface offers that repair when it reopens a session
//! that [`Session::needs_repair`].

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::atomic_file::{self, WriteError};
use crate::bundle::CalibrationBundle;
use crate::calibration::{CalibrationError, CalibrationInput, CalibrationResult};
use crate::captures::{self, Capture, CaptureSet, CapturesError};
use crate::exclusions::SuggestedExclusions;
use crate::fit_history::{FitHistory, FitHistoryError, FitRecord};
use crate::protocol::{Protocol, ProtocolError, StepKind};
use crate::rig::{Rig, RigError};
use crate::session_files::FITS_DIR;
use crate::session_lock::{Hold, LockHolder, SessionLock, SessionLockError};

pub use crate::session_files::{
    CAPTURE_CHECKS_FILE, CAPTURE_CHECKS_REPAIR_FILE, CAPTURES_FILE, EXCLUSIONS_FILE, JOURNAL_FILE,
    JOURNAL_REPAIR_FILE, PROTOCOL_FILE, RIG_FILE, SESSION_FILE,
};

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
    /// Appending to, or fitting, a session with a damaged line (see [`Session::repair`]).
    #[error(
        "{path}: line {line} is damaged (it does not parse); repair the session first (the \
         workbench's Repair sets the line aside in a backup and keeps the rest)"
    )]
    Damaged { path: PathBuf, line: usize },
    /// An append failed and was undone: the file is back to its last complete line.
    #[error(
        "{}: {}: nothing was saved, the file is back to its last complete line ({error})",
        path.display(),
        failure_text(error)
    )]
    AppendFailed {
        path: PathBuf,
        error: std::io::Error,
    },
    /// An append failed and cutting the file back failed too: it may end in a fragment, which
    /// reopening the session reports (and repairs on request).
    #[error(
        "{}: {} ({error}), and cutting the file back failed too ({undo}); reopen the session \
         and repair it",
        path.display(),
        failure_text(error)
    )]
    AppendNotUndone {
        path: PathBuf,
        error: std::io::Error,
        undo: std::io::Error,
    },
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
    /// `exclusions.toml` cannot be read; `message` names the file, line and column.
    #[error(
        "{message}; the operator's exclusions cannot be read, so nothing is fitted or checked \
         as if there were none (fix or remove the file; a command's --ignore-exclusions goes \
         on without them)"
    )]
    DamagedExclusions { message: String },
    /// The journal files captures under steps the session's protocol does not have.
    #[error("{message}")]
    ProtocolMismatch { message: String },
    /// Someone else is writing to the session (or it cannot be locked).
    #[error(transparent)]
    Lock(#[from] SessionLockError),
    /// The calibration error is part of the message, not chained (printed once).
    #[error("{}: {error}", path.display())]
    Calibration {
        path: PathBuf,
        error: CalibrationError,
    },
    /// A bundle to be written where the session keeps its fits (SPEC §13.1).
    #[error(
        "{}: inside the session's {FITS_DIR}/ folder, which the session writes itself (the fit \
         is kept there anyway); give --out elsewhere",
        path.display()
    )]
    OutInFits { path: PathBuf },
    /// A bundle to be written over a kept fit's file.
    #[error(
        "{}: the session's fit {id}; writing over it would change a kept fit (give --out \
         elsewhere)",
        path.display()
    )]
    OutIsKeptFit { path: PathBuf, id: u32 },
}

/// Where a bundle written to a path sits for a session's fits ([`Session::bundle_out`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BundleOut {
    /// Outside the session's folder.
    Elsewhere,
    /// Directly in the session's folder (`SESSION/bundle.toml`): written after the fit is
    /// kept, so that keeping it never takes the file for a bundle of an older session's.
    InSessionFolder,
}

impl SessionError {
    /// The write failed for want of space (a full disk, a quota, a file-size limit).
    pub fn is_disk_full(&self) -> bool {
        match self {
            SessionError::AppendFailed { error, .. }
            | SessionError::AppendNotUndone { error, .. }
            | SessionError::Io { error, .. } => is_out_of_space(error),
            _ => false,
        }
    }
}

fn is_out_of_space(error: &std::io::Error) -> bool {
    use std::io::ErrorKind;
    matches!(
        error.kind(),
        ErrorKind::StorageFull | ErrorKind::QuotaExceeded | ErrorKind::FileTooLarge
    )
}

/// What went wrong with a write, in the operator's words.
fn failure_text(error: &std::io::Error) -> &'static str {
    if error.kind() == std::io::ErrorKind::FileTooLarge {
        "disk full (the file-size limit is reached)"
    } else if is_out_of_space(error) {
        "disk full"
    } else {
        "the write failed"
    }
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

/// A complete line of captures.csv or journal.csv, before its last, that does not parse (a disk
/// error, or an append torn by a full disk that the next append was glued onto). It is left out
/// of the session in memory; the file keeps it until [`Session::repair`] sets it aside.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DamagedLine {
    pub path: PathBuf,
    /// 1-based line number in the file.
    pub line: usize,
    /// Its length in bytes (without the newline).
    pub bytes: usize,
    /// Why it does not parse.
    pub message: String,
}

impl DamagedLine {
    /// The warning the session reports for it.
    pub fn warning(&self) -> String {
        format!(
            "{}: line {}: damaged line ({} bytes: {}); left out (the file is not changed; \
             repairing the session sets it aside in a backup and keeps the other lines)",
            self.path.display(),
            self.line,
            self.bytes,
            self.message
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
    /// Why `exclusions.toml` could not be read (file, line, column): fits are refused.
    exclusions_damaged: Option<String>,
    /// Journal entries under steps beyond the protocol, described: fits are refused.
    protocol_mismatch: Option<String>,
    /// Every fit made in this session, one active (`fits/`).
    fits: FitHistory,
    /// Torn last lines left out while opening (at most one per file): appends are refused
    /// until [`Session::repair`] removes them.
    pub torn: Vec<TornLine>,
    /// Damaged lines before the last, left out while opening: appends and fits are refused
    /// until [`Session::repair`] sets them aside.
    pub damaged: Vec<DamagedLine>,
    /// The journal was read from [`JOURNAL_REPAIR_FILE`] (a repair was cut short after
    /// rewriting the captures): the repair finishes by renaming it over `journal.csv`.
    journal_pending: bool,
    /// Likewise the capture checks, read from [`CAPTURE_CHECKS_REPAIR_FILE`].
    checks_pending: bool,
    /// An append failed and could not be undone: the file may end in a fragment, so appends
    /// are refused until the session is reopened (which reports it).
    undo_failed: Option<PathBuf>,
    /// The file's last line has no newline (but is complete): the next append writes one first.
    captures_unterminated: bool,
    journal_unterminated: bool,
    /// The optional columns of this session's captures file (older sessions have no `t_s`):
    /// appended rows match its header.
    captures_columns: captures::Columns,
    /// When the session was created (`meta.created`), the origin of the captures' `t_s`.
    created: Option<chrono::DateTime<chrono::FixedOffset>>,
    /// The session's lock while this handle holds it ([`Session::take_lock`]); without it,
    /// each write takes the lock just around itself.
    lock: Option<SessionLock>,
}

impl Session {
    /// Creates `dir` (and parents) and writes an empty session there.
    pub fn create(
        dir: &Path,
        meta: SessionMeta,
        rig: &Rig,
        protocol: &Protocol,
    ) -> Result<Session, SessionError> {
        refuse_session_files(dir)?;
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
        // The session holds the rig and protocol as its files say (SPEC §13.1): a reopen, a
        // command and this handle then build the same fit input, bit for bit.
        let rig = &Rig::load(&dir.join(RIG_FILE))?;
        let protocol = &Protocol::load(&dir.join(PROTOCOL_FILE))?;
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
            exclusions_damaged: None,
            protocol_mismatch: None,
            fits: FitHistory::default(),
            torn: Vec::new(),
            damaged: Vec::new(),
            journal_pending: false,
            checks_pending: false,
            undo_failed: None,
            captures_unterminated: false,
            journal_unterminated: false,
            captures_columns: captures::Columns::ALL,
            created: chrono::DateTime::parse_from_rfc3339(meta.created.trim()).ok(),
            meta,
            lock: None,
        })
    }

    /// Creates a whole session at `dir` in one step: it is built under a temporary name beside
    /// it (`.NAME.partial-PID`), filled by `fill` (captures, files beside them in
    /// [`Session::dir`]), and renamed to `dir` only once `fill` succeeded. A run cut short
    /// leaves no half session at `dir`, and of two runs on one `dir` the second fails with
    /// [`SessionError::AlreadyExists`] instead of mixing its rows in. `dir` must not exist or
    /// be an empty folder. On failure the partial folder is removed; one left by a killed
    /// process is removed by the next run.
    pub fn create_whole<E: From<SessionError>>(
        dir: &Path,
        meta: SessionMeta,
        rig: &Rig,
        protocol: &Protocol,
        fill: impl FnOnce(&mut Session) -> Result<(), E>,
    ) -> Result<Session, E> {
        refuse_session_files(dir)?;
        let not_empty = || SessionError::Invalid {
            path: dir.to_path_buf(),
            message: "not an empty folder; a new session is written into a new or empty folder"
                .into(),
        };
        if dir.symlink_metadata().is_ok_and(|m| !m.is_dir()) {
            return Err(not_empty().into());
        }
        // (A folder that cannot be read: creating it below says what is in the way.)
        if std::fs::read_dir(dir).is_ok_and(|mut entries| entries.next().is_some()) {
            return Err(not_empty().into());
        }
        let Some(name) = dir.file_name().map(|n| n.to_string_lossy().into_owned()) else {
            return Err(SessionError::Invalid {
                path: dir.to_path_buf(),
                message: "not a folder name".into(),
            }
            .into());
        };
        let parent = match dir.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(io_err(&parent))?;
        let prefix = format!(".{name}.partial-");
        remove_stale_partials(&parent, &prefix);
        let partial = parent.join(format!("{prefix}{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&partial);
        let built = Session::create(&partial, meta, rig, protocol)
            .map_err(E::from)
            .and_then(|mut session| fill(&mut session).map(|()| session));
        let mut session = match built {
            Ok(session) => session,
            Err(e) => {
                let _ = std::fs::remove_dir_all(&partial);
                return Err(e);
            }
        };
        // Replaces an empty folder, never one that holds anything (another run's session).
        if let Err(error) = std::fs::rename(&partial, dir) {
            let _ = std::fs::remove_dir_all(&partial);
            let taken = matches!(
                error.kind(),
                std::io::ErrorKind::DirectoryNotEmpty | std::io::ErrorKind::AlreadyExists
            );
            return Err(if taken {
                SessionError::AlreadyExists {
                    path: dir.to_path_buf(),
                }
            } else {
                io_err(dir)(error)
            }
            .into());
        }
        if let Ok(d) = std::fs::File::open(&parent) {
            let _ = d.sync_all();
        }
        session.dir = dir.to_path_buf();
        Ok(session)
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
        let files = SessionFiles::scan(dir, &mut warnings)?;
        if files.captures.rows.sensor_count != rig.sensor_count() {
            return Err(SessionError::Invalid {
                path: dir.join(CAPTURES_FILE),
                message: format!(
                    "{} sensors in the captures, {} in the rig",
                    files.captures.rows.sensor_count,
                    rig.sensor_count()
                ),
            });
        }
        let (exclusions, exclusions_damaged) = match load_exclusions(dir) {
            Ok(exclusions) => (exclusions, None),
            Err(message) => (SuggestedExclusions::default(), Some(message)),
        };
        let protocol_mismatch = protocol_mismatch(
            &dir.join(&file.protocol_file),
            &protocol,
            &dir.join(JOURNAL_FILE),
            &files.journal.entries,
        );
        let fits = FitHistory::load(dir, &mut warnings);
        let torn: Vec<TornLine> = files.torn().cloned().collect();
        let damaged: Vec<DamagedLine> = files.damaged().cloned().collect();
        warnings.extend(torn.iter().map(TornLine::warning));
        warnings.extend(damaged.iter().map(DamagedLine::warning));
        if files.journal_pending {
            warnings.push(pending_journal_warning(dir));
        }
        if files.checks_pending {
            warnings.push(pending_checks_warning(dir));
        }
        let created = chrono::DateTime::parse_from_rfc3339(file.meta.created.trim()).ok();
        Ok(Session {
            dir: dir.to_path_buf(),
            meta: file.meta,
            captures_columns: files.captures.columns,
            created,
            rig,
            protocol,
            rows: files.captures.rows,
            journal: files.journal.entries,
            warnings,
            exclusions,
            exclusions_damaged,
            protocol_mismatch,
            fits,
            torn,
            damaged,
            journal_pending: files.journal_pending,
            checks_pending: files.checks_pending,
            undo_failed: None,
            captures_unterminated: files.captures.unterminated,
            journal_unterminated: files.journal.unterminated,
            lock: None,
        })
    }

    /// Takes the session's lock and keeps it until [`Session::release_lock`] or until this
    /// handle is dropped: the workbench window holds it ([`Hold::Session`]) for as long as it
    /// has the session open; a command takes it ([`Hold::Write`]) around a group of writes.
    /// `on_wait` is told once when a brief holder makes it wait. Refused (naming the holder)
    /// when a window holds it, or a brief holder still does after
    /// [`crate::session_lock::BRIEF_WAIT`].
    pub fn take_lock(
        &mut self,
        program: &str,
        hold: Hold,
        on_wait: &mut dyn FnMut(Option<&LockHolder>),
    ) -> Result<(), SessionLockError> {
        if self.lock.is_none() {
            self.lock = Some(SessionLock::acquire(&self.dir, program, hold, on_wait)?);
        }
        Ok(())
    }

    /// Lets the session's lock go (no-op when this handle does not hold it).
    pub fn release_lock(&mut self) {
        self.lock = None;
    }

    /// Whether this handle holds the session's lock.
    pub fn holds_lock(&self) -> bool {
        self.lock.is_some()
    }

    /// Runs a write under the session's lock: the one this handle holds, else one taken just
    /// around it (waiting for a brief holder). `write` must not call another locked method
    /// (it would wait for itself).
    fn locked<T>(
        &mut self,
        write: impl FnOnce(&mut Session, &SessionLock) -> Result<T, SessionError>,
    ) -> Result<T, SessionError> {
        let (lock, held) = match self.lock.take() {
            Some(lock) => (lock, true),
            None => (
                SessionLock::acquire(
                    &self.dir,
                    &crate::session_lock::this_program(),
                    Hold::Write,
                    &mut |_| {},
                )?,
                false,
            ),
        };
        let result = write(self, &lock);
        if held {
            self.lock = Some(lock);
        }
        result
    }

    /// Adds the warnings of an update to [`Session::warnings`] (once each).
    fn note(&mut self, warnings: Vec<String>) {
        for w in warnings {
            if !self.warnings.contains(&w) {
                self.warnings.push(w);
            }
        }
    }

    /// Whether the session has lines left out that [`Session::repair`] would mend (torn,
    /// damaged, or a repair cut short); appends wait for it.
    pub fn needs_repair(&self) -> bool {
        !self.torn.is_empty()
            || !self.damaged.is_empty()
            || self.journal_pending
            || self.checks_pending
    }

    /// Rewrites captures.csv and journal.csv without their torn last lines
    /// ([`Session::torn`]) and damaged lines ([`Session::damaged`]), through the atomic write
    /// path, after copying each file as it was to `NAME.bak-YYYYMMDDTHHMMSS` beside it (the
    /// lines set aside stay there). Journal entries are renumbered onto the rows kept; an entry
    /// whose row was damaged is dropped (its step is pending again). Returns the backups
    /// written (none when there was nothing to repair). Refuses a file that changed on disk
    /// since the session was opened.
    ///
    /// When the captures change, the journal and the capture checks renumbered with them are
    /// written first as [`JOURNAL_REPAIR_FILE`] and [`CAPTURE_CHECKS_REPAIR_FILE`], then the
    /// captures, then each is renamed into place: a repair cut short anywhere leaves files that
    /// agree with each other (opening reads the pending files once the captures are
    /// rewritten, and the next repair puts them in place), never captures renumbered under an
    /// old journal or old checks.
    pub fn repair(&mut self) -> Result<Vec<PathBuf>, SessionError> {
        self.locked(|s, _| s.repair_locked())
    }

    fn repair_locked(&mut self) -> Result<Vec<PathBuf>, SessionError> {
        let mut scan_warnings = Vec::new();
        let files = SessionFiles::scan(&self.dir, &mut scan_warnings)?;
        let changed = |path: &Path| SessionError::Changed {
            path: path.to_path_buf(),
        };
        let captures_path = self.dir.join(CAPTURES_FILE);
        let journal_path = self.dir.join(JOURNAL_FILE);
        // What opening saw, or someone else wrote since: then cut nothing.
        if files.torn().ne(self.torn.iter()) || files.damaged().ne(self.damaged.iter()) {
            let path = files
                .torn()
                .map(|t| &t.path)
                .chain(files.damaged().map(|d| &d.path))
                .chain(self.torn.iter().map(|t| &t.path))
                .chain(self.damaged.iter().map(|d| &d.path))
                .next()
                .cloned()
                .unwrap_or_else(|| captures_path.clone());
            return Err(changed(&path));
        }
        if files.captures.rows.captures.len() != self.rows.captures.len() {
            return Err(changed(&captures_path));
        }
        if files.journal.entries.len() != self.journal.len()
            || files.journal_pending != self.journal_pending
            || files.checks_pending != self.checks_pending
        {
            return Err(changed(&journal_path));
        }
        let captures = &files.captures;
        let journal = &files.journal;
        let captures_change = captures.torn.is_some() || !captures.damaged.is_empty();
        let renumber = !captures.damaged.is_empty();
        let journal_change = journal.bytes.is_some()
            && (journal.torn.is_some() || !journal.damaged.is_empty() || renumber);
        let mut backups = Vec::new();
        if captures_change {
            let backup = backup_path(&captures_path);
            atomic_file::write_atomic(&backup, &captures.bytes)?;
            backups.push(backup);
        }
        let mut new_journal = None;
        if journal_change && let Some(bytes) = &journal.bytes {
            let backup = backup_path(&journal_path);
            atomic_file::write_atomic(&backup, bytes)?;
            backups.push(backup);
            new_journal = Some(journal.repaired(bytes, &captures.file_rows));
        }
        // The capture checks number captures.csv's rows as the journal does (SPEC §5.1):
        // renumbered with it, the lines of rows set aside kept only in the backup.
        let checks_path = self.dir.join(CAPTURE_CHECKS_FILE);
        let checks_pending = self.dir.join(CAPTURE_CHECKS_REPAIR_FILE);
        let mut new_checks = None;
        if renumber && let Ok(bytes) = std::fs::read(&checks_path) {
            let backup = backup_path(&checks_path);
            atomic_file::write_atomic(&backup, &bytes)?;
            backups.push(backup);
            new_checks = Some(renumbered_checks(&bytes, &captures.file_rows));
        }
        let pending = self.dir.join(JOURNAL_REPAIR_FILE);
        // What a repair cut short after the captures left waiting is put in place as it is
        // (it already goes with the captures), after a backup of the file it replaces.
        for (waiting, path) in [
            (self.journal_pending && new_journal.is_none(), &journal_path),
            (self.checks_pending, &checks_path),
        ] {
            if waiting && let Ok(bytes) = std::fs::read(path) {
                let backup = backup_path(path);
                atomic_file::write_atomic(&backup, &bytes)?;
                backups.push(backup);
            }
        }
        // Every renumbered file waits beside its original until the captures are rewritten,
        // then each is renamed over its original (a cut between the two renames leaves one
        // waiting, which opening reads and the next repair finishes on its own).
        if let Some(checks) = &new_checks {
            atomic_file::write_atomic(&checks_pending, checks)?;
        }
        if let Some(new_journal) = &new_journal {
            atomic_file::write_atomic(&pending, new_journal)?;
        }
        if captures_change {
            atomic_file::write_atomic(&captures_path, &captures.repaired())?;
        }
        if new_checks.is_some() || self.checks_pending {
            atomic_file::commit_partial(&checks_pending, &checks_path)?;
        }
        if new_journal.is_some() || self.journal_pending {
            atomic_file::commit_partial(&pending, &journal_path)?;
        }
        // Stale ones, from a repair cut short before the captures were rewritten.
        remove_if_exists(&pending)?;
        remove_if_exists(&checks_pending)?;
        remove_stale_temps(&self.dir);
        // The scan's own warnings (journal entries of damaged rows) are about what is gone too.
        let gone: Vec<String> = scan_warnings
            .into_iter()
            .chain(self.torn.iter().map(TornLine::warning))
            .chain(self.damaged.iter().map(DamagedLine::warning))
            .chain(
                self.journal_pending
                    .then(|| pending_journal_warning(&self.dir)),
            )
            .chain(
                self.checks_pending
                    .then(|| pending_checks_warning(&self.dir)),
            )
            .collect();
        self.warnings.retain(|w| !gone.contains(w));
        self.torn.clear();
        self.damaged.clear();
        self.journal_pending = false;
        self.checks_pending = false;
        Ok(backups)
    }

    /// Refuses to append to `path` while it has a torn or damaged line, or an append to it
    /// could not be undone.
    fn refuse_unrepaired(&self, path: &Path) -> Result<(), SessionError> {
        if let Some(t) = self.torn.iter().find(|t| t.path == path) {
            return Err(SessionError::TornLine {
                path: t.path.clone(),
                line: t.line,
            });
        }
        if let Some(d) = self.damaged.iter().find(|d| d.path == path) {
            return Err(SessionError::Damaged {
                path: d.path.clone(),
                line: d.line,
            });
        }
        if self.journal_pending && path == self.dir.join(JOURNAL_FILE) {
            return Err(SessionError::Invalid {
                path: path.to_path_buf(),
                message: format!(
                    "a repair was cut short ({JOURNAL_REPAIR_FILE} is waiting); repair the \
                     session again to finish it"
                ),
            });
        }
        if self.checks_pending && path == self.dir.join(CAPTURE_CHECKS_FILE) {
            return Err(SessionError::Invalid {
                path: path.to_path_buf(),
                message: format!(
                    "a repair was cut short ({CAPTURE_CHECKS_REPAIR_FILE} is waiting); repair \
                     the session again to finish it"
                ),
            });
        }
        if let Some(p) = self.undo_failed.as_ref().filter(|p| *p == path) {
            return Err(SessionError::Changed { path: p.clone() });
        }
        Ok(())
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
        capture: Capture,
    ) -> Result<usize, SessionError> {
        self.locked(|s, _| s.append_capture_locked(step, capture))
    }

    fn append_capture_locked(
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
        self.refuse_unrepaired(&path)?;
        self.refuse_unrepaired(&self.dir.join(JOURNAL_FILE))?;
        let line = format!(
            "{}\n",
            captures::format_row(&capture, self.captures_columns)
        );
        let was_unterminated = self.captures_unterminated;
        let len_before = self.append(&path, &line, was_unterminated)?;
        self.captures_unterminated = false;
        let row = self.rows.captures.len();
        // Kept as the file holds it (rounded as written), not as measured: the fit input of
        // this handle is then the one a reopen or another process reads (SPEC §13.1).
        let capture = as_written(&capture, self.captures_columns).unwrap_or(capture);
        if let Some(step) = step {
            let entry = JournalEntry {
                row: Some(row),
                step,
                action: JournalAction::Capture,
                time: chrono::Local::now().to_rfc3339(),
            };
            if let Err(e) = self.journal_append(entry) {
                // A row without its journal entry would be matched to a step by its pose on
                // reopening, or to none: take it back so that both files say the same.
                if let Err(undo) = undo_append(&path, len_before) {
                    self.undo_failed = Some(path.clone());
                    let error = match e {
                        SessionError::AppendFailed { error, .. } => error,
                        other => std::io::Error::other(other.to_string()),
                    };
                    return Err(SessionError::AppendNotUndone { path, error, undo });
                }
                self.captures_unterminated = was_unterminated;
                return Err(e);
            }
        }
        self.rows.captures.push(capture);
        Ok(row)
    }

    /// Appends `line` to `path` and syncs it, writing the missing newline first when the file
    /// ends without one. A failed append is undone ([`append_or_undo`]). Returns the file's
    /// length before the append.
    fn append(&mut self, path: &Path, line: &str, unterminated: bool) -> Result<u64, SessionError> {
        let text = if unterminated {
            format!("\n{line}")
        } else {
            line.to_string()
        };
        let mut f = OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(io_err(path))?;
        match append_or_undo(&mut f, text.as_bytes()) {
            Ok(len) => Ok(len),
            Err(AppendFailure { error, undo: None }) => Err(SessionError::AppendFailed {
                path: path.to_path_buf(),
                error,
            }),
            Err(AppendFailure {
                error,
                undo: Some(undo),
            }) => {
                self.undo_failed = Some(path.to_path_buf());
                Err(SessionError::AppendNotUndone {
                    path: path.to_path_buf(),
                    error,
                    undo,
                })
            }
        }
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
        self.locked(|s, _| {
            s.journal_append(JournalEntry {
                row: None,
                step,
                action: JournalAction::Skip,
                time: chrono::Local::now().to_rfc3339(),
            })
        })
    }

    fn journal_append(&mut self, entry: JournalEntry) -> Result<(), SessionError> {
        let path = self.dir.join(JOURNAL_FILE);
        self.refuse_unrepaired(&path)?;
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
        self.append(&path, &line, self.journal_unterminated)?;
        self.journal_unterminated = false;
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

    /// For each pose index of a report on [`Session::effective_captures`], the protocol step the
    /// capture belongs to (`None` for an extra `test` capture outside the protocol): what a
    /// "recapture" button re-runs.
    pub fn pose_steps(&self) -> Vec<Option<usize>> {
        let rows = &self.all_rows().captures;
        // Same order as `Session::effective_captures`: captured steps, then the extra test rows.
        let mut out: Vec<Option<usize>> = self
            .step_states()
            .iter()
            .enumerate()
            .filter_map(|(step, state)| match *state {
                StepState::Captured { row } => rows
                    .get(row)
                    .filter(|c| c.kind != StepKind::Baseline)
                    .map(|_| Some(step)),
                _ => None,
            })
            .collect();
        let extras = self
            .effective_captures()
            .poses()
            .count()
            .saturating_sub(out.len());
        out.extend(std::iter::repeat_n(None, extras));
        out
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
            if let StepState::Captured { row } = state
                && self.rows.captures[*row].kind != StepKind::Freehand
            {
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
        // A freehand step's captures are every frame kept (SPEC §5.2), not its latest row:
        // all of them are used, in file order, after the steps'.
        for (row, capture) in self.rows.captures.iter().enumerate() {
            if !used[row] && capture.kind == StepKind::Freehand {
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
        self.applied
            .record_reasons(&mut result.exclusions, &self.captures);
        CalibrationBundle::from_result(&result, &self.input)
    }

    /// One line about the exclusions applied, for logs and stderr; `None` when none were.
    pub fn describe_applied(&self) -> Option<String> {
        self.applied.describe_applied(&self.input.nominal)
    }
}

/// The operator's exclusions and the session's fits.
impl Session {
    /// The models every evaluation of this session compares: the nominal rig (before) and
    /// `calibrated` (after), both with the operator's exclusions left out. The workbench's
    /// error maps and `magcal evaluate` both take them from here. Refused while the
    /// exclusions file is damaged ([`Session::checked_exclusions`]).
    pub fn evaluation_models(
        &self,
        calibrated: crate::model::ArrayModel,
    ) -> Result<(crate::model::ArrayModel, crate::model::ArrayModel), SessionError> {
        self.checked_exclusions()?;
        let mut before = crate::model::ArrayModel::nominal(&self.rig);
        let mut after = calibrated;
        self.exclude_from_model(&mut before);
        self.exclude_from_model(&mut after);
        Ok((before, after))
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

    /// What the operator chose to leave out of this session's fits (empty, not "read", when
    /// the file is damaged: use [`Session::checked_exclusions`] for anything that applies them).
    pub fn exclusions(&self) -> &SuggestedExclusions {
        &self.exclusions
    }

    /// The exclusions, or the error naming the file, line and column when `exclusions.toml`
    /// is damaged: a damaged file is never taken as "no exclusions".
    pub fn checked_exclusions(&self) -> Result<&SuggestedExclusions, SessionError> {
        match &self.exclusions_damaged {
            Some(message) => Err(SessionError::DamagedExclusions {
                message: message.clone(),
            }),
            None => Ok(&self.exclusions),
        }
    }

    /// Why `exclusions.toml` cannot be read (file, line, column), if it cannot.
    pub fn exclusions_problem(&self) -> Option<&str> {
        self.exclusions_damaged.as_deref()
    }

    /// Why the journal and `protocol.toml` disagree (captures filed under steps the protocol
    /// does not have), if they do.
    pub fn protocol_problem(&self) -> Option<&str> {
        self.protocol_mismatch.as_deref()
    }

    /// The one rule for whether the session's files can make (or check) a fit: refused while
    /// the journal files captures under steps beyond the protocol, and, when the exclusions
    /// are to be applied, while `exclusions.toml` is damaged. Every fit, health check,
    /// evaluation and report of the session asks here.
    pub fn check_fit_files(&self, apply_exclusions: bool) -> Result<(), SessionError> {
        if let Some(message) = &self.protocol_mismatch {
            return Err(SessionError::ProtocolMismatch {
                message: message.clone(),
            });
        }
        if apply_exclusions {
            self.checked_exclusions()?;
        }
        Ok(())
    }

    /// Replaces the exclusions and saves them (atomically; the file is removed when there are
    /// none), so they survive a restart and every command sees them.
    /// Refused while the file on disk is damaged: replacing it would lose what the operator
    /// wrote there without a word.
    pub fn set_exclusions(&mut self, exclusions: SuggestedExclusions) -> Result<(), SessionError> {
        self.checked_exclusions()?;
        self.locked(|s, _| s.set_exclusions_locked(exclusions))
    }

    fn set_exclusions_locked(
        &mut self,
        exclusions: SuggestedExclusions,
    ) -> Result<(), SessionError> {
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
        // As a reopen reads them back (SPEC §13.1).
        self.exclusions = load_exclusions(&self.dir).unwrap_or(exclusions);
        Ok(())
    }

    /// The input of a fit of this session (see [`FitInput`]); refused as
    /// [`Session::check_fit_files`] says.
    pub fn fit_input(&self, apply_exclusions: bool) -> Result<FitInput, SessionError> {
        self.fit_input_with(apply_exclusions, crate::calibration::OffsetsMode::Auto)
    }

    /// [`Session::fit_input`] with the offsets taken as `offsets` says (SPEC §6.1, "Offsets
    /// without a baseline"; `Auto`: the baselines when the session has some, else estimated).
    pub fn fit_input_with(
        &self,
        apply_exclusions: bool,
        offsets: crate::calibration::OffsetsMode,
    ) -> Result<FitInput, SessionError> {
        // Which rows a damaged line held is unknown until it is set aside: fit after the repair.
        if let Some(d) = self.damaged.first() {
            return Err(SessionError::Damaged {
                path: d.path.clone(),
                line: d.line,
            });
        }
        self.check_fit_files(apply_exclusions)?;
        let captures = self.effective_captures();
        let mut input = CalibrationInput::from_captures_with(&self.rig, &captures, offsets)
            .map_err(|error| SessionError::Calibration {
                path: self.dir.clone(),
                error,
            })?;
        let applied = if apply_exclusions {
            self.exclusions.clone()
        } else {
            SuggestedExclusions::default()
        };
        input.apply_exclusions(&applied, &captures);
        // Mounts the protocol declares rolled (SPEC §6.1, "Mounts that differ").
        if !self.protocol.mounts.is_empty() {
            input.holder = crate::calibration::HolderPlan::with_rolls(&input.poses, |d| {
                self.protocol.mount_roll_rad(d)
            });
        }
        Ok(FitInput {
            input,
            captures,
            applied,
        })
    }

    /// Where a bundle a command writes to `out` besides keeping its fit sits for this
    /// session's fits (SPEC §13.1): refused inside `fits/` (the session's own) and over a kept
    /// fit's file (an older session's `bundle.toml` listed as its fit); directly in the
    /// session's folder it must be written after the fit is kept: a session without fits
    /// lists a `bundle.toml` beside its captures as its one (imported) fit, and the new fit
    /// would be listed twice.
    pub fn bundle_out(&self, out: &Path) -> Result<BundleOut, SessionError> {
        let out_canonical = crate::atomic_file::canonical_or_joined(out);
        let Ok(dir) = self.dir.canonicalize() else {
            return Ok(BundleOut::Elsewhere);
        };
        if out_canonical.starts_with(dir.join(FITS_DIR)) {
            return Err(SessionError::OutInFits {
                path: out.to_path_buf(),
            });
        }
        let on_disk = self.fits.fits.iter().find(|f| {
            crate::atomic_file::canonical_or_joined(&self.dir.join(&f.file)) == out_canonical
        });
        if let Some(f) = on_disk {
            return Err(SessionError::OutIsKeptFit {
                path: out.to_path_buf(),
                id: f.id,
            });
        }
        Ok(if out_canonical.parent() == Some(dir.as_path()) {
            BundleOut::InSessionFolder
        } else {
            BundleOut::Elsewhere
        })
    }

    /// Every fit made in this session.
    pub fn fits(&self) -> &FitHistory {
        &self.fits
    }

    /// Saves `bundle` as a new fit of this session and makes it the active one (under the
    /// lock, from the index on disk: fits other windows or commands made since are kept; the
    /// list here is then what is on disk).
    pub fn save_fit(
        &mut self,
        bundle: &CalibrationBundle,
        origin: &str,
    ) -> Result<FitRecord, SessionError> {
        self.locked(|s, lock| {
            let mut warnings = Vec::new();
            let saved = s.fits.add(lock, bundle, origin, &mut warnings);
            s.note(warnings);
            Ok(saved?)
        })
    }

    /// Saves `bundle` as a new fit of this session, made active as the one rule says
    /// ([`crate::fit_choice::choose`]: not worse than the active fit on the same input, or
    /// the operator says so); otherwise kept with the reason. The workbench and `magcal fit`
    /// both save here. Returns the record and the choice (for the message).
    pub fn save_fit_chosen(
        &mut self,
        bundle: &CalibrationBundle,
        origin: &str,
        activation: crate::fit_choice::Activation,
    ) -> Result<(FitRecord, crate::fit_choice::Choice), SessionError> {
        let unit = crate::display_unit::DisplayUnit::of_rig(&self.rig);
        self.locked(|s, lock| {
            let mut warnings = Vec::new();
            let saved = s
                .fits
                .add_chosen(lock, bundle, origin, activation, unit, &mut warnings);
            s.note(warnings);
            Ok(saved?)
        })
    }

    /// Keeps fit `id`'s convergence history beside its bundle (SPEC §13.1), so reopening the
    /// session draws its curves; the workbench and `magcal fit` both keep it.
    pub fn save_fit_history(
        &mut self,
        id: u32,
        history: &[crate::calibration::IterationRecord],
    ) -> Result<(), SessionError> {
        self.locked(|s, lock| Ok(s.fits.save_history(lock, id, history)?))
    }

    /// Fit `id`'s convergence history as kept beside its bundle; `None` when none was kept.
    pub fn fit_history_records(
        &self,
        id: u32,
    ) -> Result<Option<Vec<crate::calibration::IterationRecord>>, SessionError> {
        Ok(self.fits.load_history(&self.dir, id)?)
    }

    /// Makes fit `id` the active one (the one views and exports use), as [`Self::save_fit`].
    pub fn set_active_fit(&mut self, id: u32) -> Result<(), SessionError> {
        self.locked(|s, lock| {
            let mut warnings = Vec::new();
            let done = s.fits.set_active(lock, id, &mut warnings);
            s.note(warnings);
            Ok(done?)
        })
    }

    /// The active fit and its bundle, if the session has a fit.
    pub fn active_fit(&self) -> Result<Option<(FitRecord, CalibrationBundle)>, SessionError> {
        let Some(record) = self.fits.active().cloned() else {
            return Ok(None);
        };
        let bundle = self.fits.load_bundle(&self.dir, record.id)?;
        Ok(Some((record, bundle)))
    }

    /// The kept fit whose file holds exactly `bytes`: a bundle is named as a fit of this
    /// session only when it is that fit's file byte for byte (an edited copy is not).
    pub fn kept_fit_with_bytes(&self, bytes: &[u8]) -> Option<&FitRecord> {
        self.fits.fits.iter().find(|f| {
            std::fs::read(self.dir.join(&f.file)).is_ok_and(|kept| kept.as_slice() == bytes)
        })
    }

    /// Records fit `id`'s held-out error (mean 3-D, mm) once it has been evaluated.
    pub fn set_fit_held_out_error(&mut self, id: u32, error_mm: f64) -> Result<(), SessionError> {
        self.locked(|s, lock| {
            let mut warnings = Vec::new();
            let done = s.fits.set_held_out_error(lock, id, error_mm, &mut warnings);
            s.note(warnings);
            Ok(done?)
        })
    }

    /// Whether fit `id` was made on the session's current captures and exclusions (its input
    /// digest matches); `None` when the current input cannot be built.
    pub fn fit_is_current(&self, id: u32) -> Option<bool> {
        let record = self.fits.get(id)?;
        Some(self.input_digest().ok()? == record.input_digest)
    }

    /// The digest of this session's fit input (captures and exclusions applied, offsets as
    /// `Auto`): the one staleness rule (SPEC §13.1). It is a function of the session's files
    /// alone: this handle keeps what it writes as a reopen reads it back (captures as
    /// rounded in `captures.csv`, the rig, protocol and exclusions as parsed from their
    /// files), so the window that captured, a reopen and every command agree.
    /// A freehand session's is its recording's ([`crate::calibration::freehand::
    /// recording_digest_hex`]): its poses are estimated, not part of a fit input.
    pub fn input_digest(&self) -> Result<String, SessionError> {
        self.input_digest_with(true)
    }

    /// [`Session::input_digest`] of a fit made with the operator's exclusions applied or not
    /// (`magcal report --ignore-exclusions` compares against the latter). A freehand
    /// session's is its recording's with the exclusions applied over it
    /// ([`crate::calibration::freehand::input_digest_hex`]).
    pub fn input_digest_with(&self, apply_exclusions: bool) -> Result<String, SessionError> {
        if self.protocol.is_freehand() {
            let options = self.freehand_options(
                crate::calibration::freehand::FrameChoice::NominalLayout,
                apply_exclusions,
            )?;
            return Ok(crate::calibration::freehand::input_digest_hex(
                &self.rig,
                &self.effective_captures(),
                &options.exclusions,
            ));
        }
        Ok(self.fit_input(apply_exclusions)?.input.digest_hex())
    }

    /// The options of a freehand fit of this session (SPEC §6.2) with its frame fixed as
    /// `frame` says: the operator's exclusions (`exclusions.toml`) applied unless
    /// `apply_exclusions` is false, so `magcal fit` and the workbench fit the same input.
    /// Refused while a damaged line is not yet set aside and as [`Session::check_fit_files`]
    /// says. The fit runs on [`Session::effective_captures`].
    pub fn freehand_options(
        &self,
        frame: crate::calibration::freehand::FrameChoice,
        apply_exclusions: bool,
    ) -> Result<crate::calibration::freehand::FreehandOptions, SessionError> {
        // Which rows a damaged line held is unknown until it is set aside: fit after the repair.
        if let Some(d) = self.damaged.first() {
            return Err(SessionError::Damaged {
                path: d.path.clone(),
                line: d.line,
            });
        }
        self.check_fit_files(apply_exclusions)?;
        Ok(crate::calibration::freehand::FreehandOptions {
            frame,
            exclusions: if apply_exclusions {
                self.exclusions.clone()
            } else {
                SuggestedExclusions::default()
            },
            ..Default::default()
        })
    }
}

/// `capture` as `captures.csv` holds it once written with `columns`: its row formatted and
/// parsed back, so what a session keeps in memory is what a reopen reads. `None` only if the
/// row would not parse (it was just formatted by the same code).
fn as_written(capture: &Capture, columns: captures::Columns) -> Option<Capture> {
    let text = format!(
        "{}\n{}\n",
        captures::header_for(capture.sensor_count(), columns),
        captures::format_row(capture, columns)
    );
    let mut parsed = CaptureSet::read_csv_rows(text.as_bytes(), "a capture").ok()?;
    parsed.rows.pop()?.capture.ok()
}

/// Reads `exclusions.toml` of the session in `dir` ([`SuggestedExclusions::read`]); a damaged
/// file gives the message naming the file, line and column.
fn load_exclusions(dir: &Path) -> Result<SuggestedExclusions, String> {
    SuggestedExclusions::read(&dir.join(EXCLUSIONS_FILE)).map_err(|e| e.to_string())
}

/// A description of the journal entries filed under steps `protocol` does not have (a
/// `protocol.toml` shorter than the one the session was captured with), or `None`.
fn protocol_mismatch(
    protocol_path: &Path,
    protocol: &Protocol,
    journal_path: &Path,
    journal: &[JournalEntry],
) -> Option<String> {
    let steps = protocol.steps.len();
    let beyond: Vec<&JournalEntry> = journal.iter().filter(|e| e.step >= steps).collect();
    let last = beyond.iter().map(|e| e.step).max()?;
    let captures = beyond
        .iter()
        .filter(|e| e.action == JournalAction::Capture)
        .count();
    Some(format!(
        "{} has {steps} steps but {} files captures under steps up to {} ({} entries beyond \
         the protocol, {captures} of them captures): a fit would leave those captures out; \
         restore the protocol the session was captured with",
        protocol_path.display(),
        journal_path.display(),
        last + 1,
        beyond.len(),
    ))
}

const JOURNAL_HEADER: &str = "row,step,action,time\n";

/// Writes one of a new session's files (the caller has checked that none exists).
fn write_new(path: &Path, text: &str) -> Result<(), SessionError> {
    Ok(atomic_file::write_atomic_str(path, text)?)
}

/// Refuses a folder that holds a session, or any of a session's files.
fn refuse_session_files(dir: &Path) -> Result<(), SessionError> {
    if dir.join(SESSION_FILE).exists() {
        return Err(SessionError::AlreadyExists {
            path: dir.to_path_buf(),
        });
    }
    // Not over the files of another (half-written, or copied) session either.
    if let Some(name) = crate::session_files::OWNED
        .iter()
        .find(|name| dir.join(name).symlink_metadata().is_ok())
    {
        return Err(SessionError::WouldOverwrite {
            path: dir.join(name),
        });
    }
    Ok(())
}

/// Removes the folders `PREFIXpid` in `parent` that [`Session::create_whole`] left when its
/// process was killed (the process is gone); a live process's folder is in use and stays.
fn remove_stale_partials(parent: &Path, prefix: &str) {
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(pid) = name
            .strip_prefix(prefix)
            .and_then(|pid| pid.parse::<u32>().ok())
        else {
            continue;
        };
        if !process_alive(pid) && entry.file_type().is_ok_and(|t| t.is_dir()) {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// Where an append goes: the session's file, or in the tests a writer that fails on cue.
trait AppendTarget {
    fn len(&self) -> std::io::Result<u64>;
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize>;
    fn sync(&mut self) -> std::io::Result<()>;
    /// Cuts the file back to `len` bytes and syncs that.
    fn truncate(&mut self, len: u64) -> std::io::Result<()>;
}

impl AppendTarget for std::fs::File {
    fn len(&self) -> std::io::Result<u64> {
        Ok(self.metadata()?.len())
    }
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        Write::write(self, bytes)
    }
    fn sync(&mut self) -> std::io::Result<()> {
        self.sync_data()
    }
    fn truncate(&mut self, len: u64) -> std::io::Result<()> {
        self.set_len(len)?;
        self.sync_data()
    }
}

/// Why an append failed, and why undoing it failed too (if it did).
#[derive(Debug)]
struct AppendFailure {
    error: std::io::Error,
    undo: Option<std::io::Error>,
}

/// Writes all of `bytes` at the end of `target` and syncs them. When that fails (a full disk
/// writes part of a row, then refuses the rest), cuts the target back to its length before,
/// so it ends in its last complete line again, and syncs that. Returns the length before.
fn append_or_undo(target: &mut impl AppendTarget, bytes: &[u8]) -> Result<u64, AppendFailure> {
    let before = target
        .len()
        .map_err(|error| AppendFailure { error, undo: None })?;
    let mut written = 0;
    let mut write = || {
        while written < bytes.len() {
            match target.write(&bytes[written..]) {
                Ok(0) => return Err(std::io::Error::from(std::io::ErrorKind::WriteZero)),
                Ok(n) => written += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        target.sync()
    };
    let Err(error) = write() else {
        return Ok(before);
    };
    // Nothing written: nothing to take back (and a device such as /dev/full has no length).
    let undo = if written == 0 {
        None
    } else {
        target.truncate(before).err()
    };
    Err(AppendFailure { error, undo })
}

/// Takes back a complete append to `path` whose companion append failed.
fn undo_append(path: &Path, len: u64) -> std::io::Result<()> {
    let mut f = OpenOptions::new().write(true).open(path)?;
    AppendTarget::truncate(&mut f, len)
}

fn remove_if_exists(path: &Path) -> Result<(), SessionError> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(SessionError::Io {
            path: path.to_path_buf(),
            error: e,
        }),
        _ => Ok(()),
    }
}

/// Removes the atomic writes' temporary files (`.NAME.tmp-PID-…`) in `dir` whose process is
/// gone (killed mid-write); those of a live process are in use and stay.
fn remove_stale_temps(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(pid) = atomic_file::temp_file_pid(&name) else {
            continue;
        };
        if !process_alive(pid) && entry.file_type().is_ok_and(|t| t.is_file()) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// Whether process `pid` exists (signal 0 probes without sending anything).
fn process_alive(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return false;
    };
    if pid == 0 {
        return false;
    }
    // SAFETY: kill with signal 0 sends nothing; it only reports whether the process exists.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
}

fn pending_checks_warning(dir: &Path) -> String {
    format!(
        "{}: a repair of the session was cut short after rewriting captures.csv; the capture \
         checks are read from there (capture_checks.csv is not changed; repairing the session \
         again finishes it)",
        dir.join(CAPTURE_CHECKS_REPAIR_FILE).display()
    )
}

fn pending_journal_warning(dir: &Path) -> String {
    format!(
        "{}: a repair of the session was cut short after rewriting captures.csv; the journal \
         is read from there (journal.csv is not changed; repairing the session again finishes \
         it)",
        dir.join(JOURNAL_REPAIR_FILE).display()
    )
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

/// captures.csv and journal.csv as read, line by line: what opening and repairing see.
struct SessionFiles {
    captures: CapturesScan,
    journal: JournalScan,
    /// The journal was read from [`JOURNAL_REPAIR_FILE`].
    journal_pending: bool,
    /// [`CAPTURE_CHECKS_REPAIR_FILE`] waits to be put in place (the captures were rewritten).
    checks_pending: bool,
}

impl SessionFiles {
    fn scan(dir: &Path, warnings: &mut Vec<String>) -> Result<SessionFiles, SessionError> {
        let captures = CapturesScan::read(&dir.join(CAPTURES_FILE))?;
        // A repair cut short after rewriting the captures left their journal there; one cut
        // short before that (the captures still damaged) left a stale one, ignored.
        let pending = dir.join(JOURNAL_REPAIR_FILE);
        let journal_pending = captures.damaged.is_empty() && pending.is_file();
        let journal_path = if journal_pending {
            pending
        } else {
            dir.join(JOURNAL_FILE)
        };
        let journal = JournalScan::read(&journal_path, &captures.file_rows, warnings)?;
        let checks_pending =
            captures.damaged.is_empty() && dir.join(CAPTURE_CHECKS_REPAIR_FILE).is_file();
        Ok(SessionFiles {
            captures,
            journal,
            journal_pending,
            checks_pending,
        })
    }

    fn torn(&self) -> impl Iterator<Item = &TornLine> {
        self.captures.torn.iter().chain(&self.journal.torn)
    }

    fn damaged(&self) -> impl Iterator<Item = &DamagedLine> {
        self.captures.damaged.iter().chain(&self.journal.damaged)
    }
}

/// captures.csv as read.
struct CapturesScan {
    bytes: Vec<u8>,
    /// The rows that parse, in file order.
    rows: CaptureSet,
    columns: captures::Columns,
    /// Every data row of the file in order (the numbering the journal uses): its index in
    /// `rows`, `None` for a damaged one.
    file_rows: Vec<Option<usize>>,
    damaged: Vec<DamagedLine>,
    torn: Option<TornLine>,
    /// The last line is complete but has no newline.
    unterminated: bool,
}

impl CapturesScan {
    fn read(path: &Path) -> Result<CapturesScan, SessionError> {
        let file = AppendedFile::read(path)?;
        let origin = path.display().to_string();
        let parsed = CaptureSet::read_csv_rows(file.text.as_bytes(), &origin)?;
        let mut captures = Vec::with_capacity(parsed.rows.len());
        let mut file_rows = Vec::with_capacity(parsed.rows.len());
        let mut damaged = Vec::new();
        let mut torn = None;
        for row in parsed.rows {
            let tail = file.tail.as_ref().filter(|t| t.line == row.line);
            match (row.capture, tail) {
                (Ok(capture), _) => {
                    file_rows.push(Some(captures.len()));
                    captures.push(capture);
                }
                // The last line without a newline: cut off mid-write.
                (Err(_), Some(tail)) => torn = Some(tail.torn(path)),
                (Err(error), None) => {
                    file_rows.push(None);
                    damaged.push(DamagedLine {
                        path: path.to_path_buf(),
                        line: row.line,
                        bytes: file.line_bytes(row.line),
                        message: match error {
                            CapturesError::Row { message, .. } => message,
                            other => other.to_string(),
                        },
                    });
                }
            }
        }
        Ok(CapturesScan {
            unterminated: file.tail.is_some() && torn.is_none(),
            columns: captures::Columns::of_file_text(&file.text),
            rows: CaptureSet {
                sensor_count: parsed.sensor_count,
                captures,
            },
            file_rows,
            damaged,
            torn,
            bytes: file.bytes,
        })
    }

    /// The file without its damaged and torn lines.
    fn repaired(&self) -> Vec<u8> {
        let end = self.torn.as_ref().map_or(self.bytes.len(), |t| {
            usize::try_from(t.offset).unwrap_or(self.bytes.len())
        });
        let damaged: Vec<usize> = self.damaged.iter().map(|d| d.line).collect();
        self.bytes[..end]
            .split_inclusive(|&b| b == b'\n')
            .enumerate()
            .filter(|(i, _)| !damaged.contains(&(i + 1)))
            .flat_map(|(_, line)| line.iter().copied())
            .collect()
    }
}

/// journal.csv as read.
#[derive(Default)]
struct JournalScan {
    /// `None` when there is no journal.
    bytes: Option<Vec<u8>>,
    /// The entries that parse, their rows mapped onto the captures' rows that parse.
    entries: Vec<JournalEntry>,
    damaged: Vec<DamagedLine>,
    torn: Option<TornLine>,
    unterminated: bool,
}

impl JournalScan {
    /// Reads the journal; `file_rows` maps the captures file's rows (which the entries
    /// number) onto the rows loaded. An entry whose row is damaged is left out, with a warning.
    fn read(
        path: &Path,
        file_rows: &[Option<usize>],
        warnings: &mut Vec<String>,
    ) -> Result<JournalScan, SessionError> {
        if !path.exists() {
            return Ok(JournalScan::default());
        }
        let file = AppendedFile::read(path)?;
        let row_count = file_rows.len();
        let mut scan = JournalScan::default();
        let mut keep = |mut entry: JournalEntry, line: usize, entries: &mut Vec<JournalEntry>| {
            if let Some(file_row) = entry.row {
                match file_rows.get(file_row).copied().flatten() {
                    Some(row) => entry.row = Some(row),
                    None => {
                        warnings.push(format!(
                            "{}: line {line}: the capture of step {} is on a damaged line of \
                             captures.csv; left out (the step is pending)",
                            path.display(),
                            entry.step
                        ));
                        return;
                    }
                }
            }
            entries.push(entry);
        };
        for (i, line) in file.head().lines().enumerate().skip(1) {
            if line.trim().is_empty() {
                continue;
            }
            match parse_journal_line(line, row_count) {
                Some(entry) => keep(entry, i + 1, &mut scan.entries),
                None => scan.damaged.push(DamagedLine {
                    path: path.to_path_buf(),
                    line: i + 1,
                    bytes: file.line_bytes(i + 1),
                    message: format!(
                        "not an entry `row,step,action,time` for one of the {row_count} rows of \
                         captures.csv"
                    ),
                }),
            }
        }
        if let Some(tail) = &file.tail {
            let complete = if tail.line == 1 {
                // The header itself.
                tail.text.trim() == JOURNAL_HEADER.trim_end()
            } else {
                // A complete entry ends with its RFC 3339 time; a cut one does not parse.
                match parse_journal_line(&tail.text, row_count) {
                    Some(entry)
                        if chrono::DateTime::parse_from_rfc3339(entry.time.trim()).is_ok() =>
                    {
                        keep(entry, tail.line, &mut scan.entries);
                        true
                    }
                    _ => tail.text.trim().is_empty(),
                }
            };
            if complete {
                scan.unterminated = true;
            } else {
                scan.torn = Some(tail.torn(path));
            }
        }
        scan.bytes = Some(file.bytes);
        Ok(scan)
    }

    /// `bytes` (the journal as read) without its damaged and torn lines, its entries
    /// renumbered onto the captures' rows once their damaged rows are gone (`file_rows`);
    /// entries of damaged rows are dropped. Every other line is kept byte for byte.
    fn repaired(&self, bytes: &[u8], file_rows: &[Option<usize>]) -> Vec<u8> {
        if self.torn.as_ref().is_some_and(|t| t.line == 1) {
            return JOURNAL_HEADER.as_bytes().to_vec();
        }
        let torn_line = self.torn.as_ref().map(|t| t.line);
        let damaged: Vec<usize> = self.damaged.iter().map(|d| d.line).collect();
        let mut out = Vec::with_capacity(bytes.len());
        for (i, line) in bytes.split_inclusive(|&b| b == b'\n').enumerate() {
            let number = i + 1;
            if Some(number) == torn_line {
                break;
            }
            if damaged.contains(&number) {
                continue;
            }
            let Ok(text) = std::str::from_utf8(line) else {
                continue;
            };
            let entry_text = text.trim_end_matches(['\n', '\r']);
            if number == 1 || entry_text.trim().is_empty() {
                out.extend_from_slice(line);
                continue;
            }
            let Some(entry) = parse_journal_line(entry_text, file_rows.len()) else {
                continue;
            };
            match entry.row {
                None => out.extend_from_slice(line),
                Some(file_row) => {
                    let (Some(row), Some(comma)) =
                        (file_rows.get(file_row).copied().flatten(), text.find(','))
                    else {
                        // Its capture is damaged: set aside with it (in the backup).
                        continue;
                    };
                    out.extend_from_slice(row.to_string().as_bytes());
                    out.extend_from_slice(&line[comma..]);
                }
            }
        }
        out
    }
}

/// A file written by appends, as read: its bytes, its text (a line that is not UTF-8 reads as
/// U+FFFD, which no row parses as) and, when it does not end with a newline, its last line.
struct AppendedFile {
    bytes: Vec<u8>,
    text: String,
    /// Where the complete lines end in `text`.
    head_text_len: usize,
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
    /// Reads `path` without changing it.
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
        let bytes = std::fs::read(path).map_err(io_err(path))?;
        let head_len = match bytes.last() {
            None | Some(b'\n') => bytes.len(),
            Some(_) => bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1),
        };
        let mut text = String::with_capacity(bytes.len());
        let mut lines = 0;
        for line in bytes[..head_len].split_inclusive(|&b| b == b'\n') {
            lines += 1;
            match std::str::from_utf8(line) {
                Ok(t) => text.push_str(t),
                Err(_) => text.push_str("\u{fffd}\n"),
            }
        }
        let head_text_len = text.len();
        let tail = (head_len < bytes.len()).then(|| {
            let tail_bytes = &bytes[head_len..];
            let tail_text = std::str::from_utf8(tail_bytes)
                .map(str::to_string)
                // Not text: certainly not a complete line; keep it torn.
                .unwrap_or_else(|_| "\u{fffd}".into());
            text.push_str(&tail_text);
            Tail {
                text: tail_text,
                line: lines + 1,
                offset: head_len,
                bytes: tail_bytes.len(),
            }
        });
        Ok(AppendedFile {
            bytes,
            text,
            head_text_len,
            tail,
        })
    }

    /// The complete (newline-terminated) lines.
    fn head(&self) -> &str {
        &self.text[..self.head_text_len]
    }

    /// The length in bytes of line `line` (1-based), without its newline.
    fn line_bytes(&self, line: usize) -> usize {
        self.bytes
            .split(|&b| b == b'\n')
            .nth(line.saturating_sub(1))
            .map_or(0, |l| l.strip_suffix(b"\r").unwrap_or(l).len())
    }
}

/// One journal line (`row,step,action,time`), or `None` if it does not parse or names a row
/// the captures do not have.
fn parse_journal_line(line: &str, row_count: usize) -> Option<JournalEntry> {
    let mut splitter = crate::csv_line::LineSplitter::new();
    let cells = splitter.split(line);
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

/// `bytes` (a [`CAPTURE_CHECKS_FILE`] as read) with each line's row renumbered onto the
/// captures' rows once their damaged rows are gone (`file_rows`, as the journal's); a line of
/// a damaged row is dropped (it stays in the backup), every other line kept byte for byte.
fn renumbered_checks(bytes: &[u8], file_rows: &[Option<usize>]) -> Vec<u8> {
    let mut out = Vec::with_capacity(bytes.len());
    for (i, line) in bytes.split_inclusive(|&b| b == b'\n').enumerate() {
        let row = std::str::from_utf8(line)
            .ok()
            .and_then(|t| t.split_once(','))
            .and_then(|(row, _)| row.parse::<usize>().ok());
        match row {
            // The header, and lines that do not parse (readers leave them out): as they are.
            None => out.extend_from_slice(line),
            Some(_) if i == 0 => out.extend_from_slice(line),
            Some(file_row) => {
                if let (Some(new_row), Some(comma)) = (
                    file_rows.get(file_row).copied().flatten(),
                    line.iter().position(|&b| b == b','),
                ) {
                    out.extend_from_slice(new_row.to_string().as_bytes());
                    out.extend_from_slice(&line[comma..]);
                }
            }
        }
    }
    out
}

/// The header of [`CAPTURE_CHECKS_FILE`] (SPEC §5.1): one line per capture the operator took
/// although [`crate::capture_check`] said it did not match its step. A separate file, so the
/// journal and the captures keep their format and older readers read the session as before.
const CAPTURE_CHECKS_HEADER: &str = "row,step,time,message\n";

/// One capture taken against the check (a line of [`CAPTURE_CHECKS_FILE`]).
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureOverride {
    /// Row of captures.csv (as the journal numbers them).
    pub row: usize,
    /// Protocol step, from 0.
    pub step: usize,
    pub time: String,
    /// What the check said.
    pub message: String,
}

impl Session {
    /// Records that the capture in `row`, filed under `step`, was taken although the capture
    /// check said `message` (the operator chose Capture anyway / `--accept-mismatch`).
    pub fn note_capture_override(
        &mut self,
        row: usize,
        step: usize,
        message: &str,
    ) -> Result<(), SessionError> {
        self.locked(|s, _| {
            let path = s.dir.join(CAPTURE_CHECKS_FILE);
            s.refuse_unrepaired(&path)?;
            if !path.exists() {
                write_new(&path, CAPTURE_CHECKS_HEADER)?;
            }
            // A last line cut off by a crash gets its newline first.
            let unterminated = std::fs::read(&path)
                .map_err(io_err(&path))?
                .last()
                .is_some_and(|b| *b != b'\n');
            let one_line: String = message
                .chars()
                .map(|c| if c == '\n' || c == '\r' { ' ' } else { c })
                .collect();
            let line = format!(
                "{row},{step},{},{one_line}\n",
                chrono::Local::now().to_rfc3339()
            );
            s.append(&path, &line, unterminated)?;
            Ok(())
        })
    }

    /// The captures taken against the check ([`CAPTURE_CHECKS_FILE`]; empty without the file).
    /// Lines that do not parse are left out.
    pub fn capture_overrides(&self) -> Vec<CaptureOverride> {
        // While a repair cut short waits, its renumbered checks go with its captures.
        let pending = self.dir.join(CAPTURE_CHECKS_REPAIR_FILE);
        let path = if self.checks_pending {
            pending
        } else {
            self.dir.join(CAPTURE_CHECKS_FILE)
        };
        let Ok(text) = std::fs::read_to_string(path) else {
            return Vec::new();
        };
        text.lines()
            .skip(1)
            .filter_map(|line| {
                let cells: Vec<&str> = line.splitn(4, ',').collect();
                let [row, step, time, message] = cells.as_slice() else {
                    return None;
                };
                Some(CaptureOverride {
                    row: row.parse().ok()?,
                    step: step.parse().ok()?,
                    time: time.to_string(),
                    message: message.to_string(),
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file that takes `room` more bytes, then fails like a full disk.
    struct FullDisk {
        bytes: Vec<u8>,
        room: usize,
        fail_sync: bool,
    }

    impl AppendTarget for FullDisk {
        fn len(&self) -> std::io::Result<u64> {
            Ok(self.bytes.len() as u64)
        }
        fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
            if self.room == 0 {
                return Err(std::io::Error::from(std::io::ErrorKind::StorageFull));
            }
            let n = bytes.len().min(self.room);
            self.bytes.extend_from_slice(&bytes[..n]);
            self.room -= n;
            Ok(n)
        }
        fn sync(&mut self) -> std::io::Result<()> {
            if self.fail_sync {
                return Err(std::io::Error::other("EIO"));
            }
            Ok(())
        }
        fn truncate(&mut self, len: u64) -> std::io::Result<()> {
            self.bytes.truncate(len as usize);
            Ok(())
        }
    }

    #[test]
    fn a_failed_append_is_cut_back_to_the_last_complete_line() {
        let rows = b"header\nrow 1\n".to_vec();
        // Part of the row fits, the rest does not: the part is taken back.
        let mut disk = FullDisk {
            bytes: rows.clone(),
            room: 4,
            fail_sync: false,
        };
        let failure = append_or_undo(&mut disk, b"row 2, a long one\n").unwrap_err();
        assert_eq!(failure.error.kind(), std::io::ErrorKind::StorageFull);
        assert!(failure.undo.is_none());
        assert_eq!(disk.bytes, rows);
        // Written whole but not synced (an I/O error): taken back too.
        let mut disk = FullDisk {
            bytes: rows.clone(),
            room: 100,
            fail_sync: true,
        };
        assert!(append_or_undo(&mut disk, b"row 2\n").is_err());
        assert_eq!(disk.bytes, rows);
        // With room, the row is appended and the length before returned.
        let mut disk = FullDisk {
            bytes: rows.clone(),
            room: 100,
            fail_sync: false,
        };
        assert_eq!(append_or_undo(&mut disk, b"row 2\n").unwrap(), 13);
        assert_eq!(disk.bytes, b"header\nrow 1\nrow 2\n");
    }
}

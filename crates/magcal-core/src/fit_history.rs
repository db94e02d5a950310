//! A session's fits: every calibration made in it, kept as bundles in `SESSION/fits/`, one of
//! them active (the one error maps, tracking, health and export use), listed in
//! `SESSION/fits/index.toml`. The GUI and `magcal fit SESSION` save fits here; reopening a
//! session restores its active fit.
//!
//! The bundles are the record; the index only names them, the active one, and what was
//! learned about each later (its held-out error). A missing, empty or damaged index is rebuilt
//! from the bundles in the folder (newest active) with a warning, so no fit is ever lost to it.
//! A session made before fits were kept, with a `bundle.toml` beside its captures, lists that
//! bundle as its one fit. An index entry naming a file anywhere but `fits/NAME` (or that legacy
//! `bundle.toml`), or a file that is not a regular file, is dropped with a warning and never read.
//!
//! Every change ([`FitHistory::add`], [`FitHistory::set_active`],
//! [`FitHistory::set_held_out_error`]) is a read–modify–write of the index on disk under the
//! session's lock ([`SessionLock`], which they take as proof), never a write of what this
//! handle remembers: another window or command may have added fits since it was loaded. The
//! handle is then what is on disk. A new fit's file name is claimed with `create_new`, so no fit
//! replaces another's bundle, even across processes.

use std::path::{Component, Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::atomic_file;
use crate::bundle::CalibrationBundle;
use crate::calibration::{IterationRecord, SensorParams};
use crate::fit_choice::{Activation, Choice};
use crate::session_lock::SessionLock;

pub use crate::session_files::FITS_DIR;
/// The index of the fits folder.
pub const FITS_INDEX_FILE: &str = "index.toml";
/// A session's bundle from before fit histories (written by `magcal simulate` or an export).
pub const LEGACY_BUNDLE_FILE: &str = "bundle.toml";

#[derive(Debug, thiserror::Error)]
pub enum FitHistoryError {
    /// The OS error is part of the message, not chained (printed once).
    #[error("{}: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error(transparent)]
    Write(#[from] atomic_file::WriteError),
    #[error(transparent)]
    Bundle(#[from] crate::bundle::BundleError),
    #[error("{}: no fit {id} in this session", dir.display())]
    NoSuchFit { dir: PathBuf, id: u32 },
    /// A damaged convergence history beside a bundle.
    #[error("{}: line {line}: {message}", path.display())]
    History {
        path: PathBuf,
        line: usize,
        message: String,
    },
    /// An entry naming a file outside the session's `fits/` folder.
    #[error("{}: fit {id} names `{file}`, which is not a bundle in {FITS_DIR}/; not read", dir.display())]
    Outside { dir: PathBuf, id: u32, file: String },
}

/// One fit of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitRecord {
    /// 1, 2, … in the order the fits were made.
    pub id: u32,
    /// The bundle's file name, relative to the session folder.
    pub file: String,
    /// Calibration method (`bundle`, `joint`, `paper`).
    pub method: String,
    /// RFC 3339 time the fit was made (the bundle's `created`).
    pub created: String,
    /// Overall solver misfit, counts rms over the fitted sensors (the bundle's own figure, not
    /// the residual against the poses as placed that health shows).
    pub rms_counts: f64,
    pub sensors_fitted: usize,
    pub sensors_total: usize,
    /// SHA-256 of the fit's input (captures and exclusions): a fit whose digest differs from
    /// the session's current fit input is stale.
    pub input_digest: String,
    /// Mean 3-D localization error of the held-out test captures, mm, once evaluated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held_out_error_mm: Option<f64>,
    /// Where the fit came from: "gui", "cli", "imported" (a legacy bundle.toml).
    #[serde(default)]
    pub origin: String,
    /// What the fit left out ("sensor 12, pose 4"); empty when nothing (or in an index
    /// written before this was recorded).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub excluded: String,
    /// Why this fit was not made active when it was made ([`crate::fit_choice`]: "not made
    /// active: worse than fit 3 by …"); cleared once the operator makes it active.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub not_made_active: Option<String>,
    /// A freehand fit's frame, the bundle's `frame` ("3 anchor poses", SPEC §6.2); `None`: a
    /// fit on the platform's poses (or an index written before this was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame: Option<String>,
}

impl FitRecord {
    /// What the active-fit rule compares of this fit ([`crate::fit_choice::choose`]).
    pub fn figures(&self) -> crate::fit_choice::Figures<'_> {
        crate::fit_choice::Figures {
            id: self.id,
            input_digest: &self.input_digest,
            rms_counts: self.rms_counts,
            held_out_error_mm: self.held_out_error_mm,
        }
    }

    fn for_bundle(id: u32, file: String, bundle: &CalibrationBundle, origin: &str) -> FitRecord {
        let fitted: Vec<f64> = bundle
            .sensors
            .iter()
            .filter(|s| s.fitted)
            .map(|s| s.residual_rms_counts)
            .collect();
        let rms_counts = if fitted.is_empty() {
            f64::NAN
        } else {
            (fitted.iter().map(|r| r * r).sum::<f64>() / fitted.len() as f64).sqrt()
        };
        FitRecord {
            id,
            file,
            method: bundle.method.clone(),
            created: bundle.created.clone(),
            rms_counts,
            sensors_fitted: fitted.len(),
            sensors_total: bundle.sensors.len(),
            input_digest: bundle.input_digest.clone(),
            held_out_error_mm: None,
            origin: origin.to_string(),
            excluded: describe_excluded(bundle),
            not_made_active: None,
            frame: bundle.frame.clone(),
        }
    }

    /// What fixed the fit's frame, for every screen and report that names a fit: "freehand,
    /// frame: 3 anchor poses" ([`frame_words`]); `None` for a fit on the platform's poses.
    pub fn frame_description(&self) -> Option<String> {
        self.frame.as_deref().map(frame_words)
    }

    /// The first 8 hex digits of the input digest: enough to tell inputs apart in a list.
    pub fn short_digest(&self) -> &str {
        self.input_digest
            .get(..8)
            .unwrap_or(self.input_digest.as_str())
    }

    /// The fit list's line: [`FitRecord::summary_in`], then the input's short digest and,
    /// for a fit kept but not made active, why.
    pub fn list_line_in(&self, unit: crate::display_unit::DisplayUnit) -> String {
        let mut line = format!("{} · input {}", self.summary_in(unit), self.short_digest());
        if let Some(why) = &self.not_made_active {
            line.push_str(&format!(" · {why}"));
        }
        line
    }

    /// One line for lists: "fit 2 · bundle · 2026-12-16 09:12 · 0.158 counts rms".
    pub fn summary(&self) -> String {
        self.summary_in(crate::display_unit::DisplayUnit::Counts)
    }

    /// [`FitRecord::summary`] with the misfit in `unit` (the rig's: µT for a µT link).
    pub fn summary_in(&self, unit: crate::display_unit::DisplayUnit) -> String {
        let time = self
            .created
            .get(..16)
            .unwrap_or(&self.created)
            .replace('T', " ");
        let mut line = format!(
            "fit {} · {} · {} · misfit {} rms",
            self.id,
            self.method,
            time,
            unit.format(self.rms_counts, 3)
        );
        if let Some(frame) = self.frame_description() {
            line.push_str(&format!(" · {frame}"));
        }
        if let Some(e) = self.held_out_error_mm {
            line.push_str(&format!(" · held-out {e:.3} mm"));
        }
        if !self.excluded.is_empty() {
            line.push_str(&format!(" · excluded {}", self.excluded));
        }
        line
    }
}

/// "freehand, frame: 3 anchor poses": a freehand fit's frame ([`CalibrationBundle::frame`]) in
/// the words every fit list, health check and report uses.
pub fn frame_words(frame: &str) -> String {
    format!("freehand, frame: {frame}")
}

/// "sensor 12, channel s03_y, pose 4": what a bundle's fit left out, in its words.
fn describe_excluded(bundle: &CalibrationBundle) -> String {
    let items: Vec<String> = bundle
        .excluded
        .iter()
        .map(|e| e.item.describe(|i| bundle.sensors.get(i).map(|s| s.id)))
        .collect();
    const SHOWN: usize = 4;
    let mut text = items
        .iter()
        .take(SHOWN)
        .cloned()
        .collect::<Vec<_>>()
        .join(", ");
    if items.len() > SHOWN {
        text.push_str(&format!(" and {} more", items.len() - SHOWN));
    }
    text
}

/// Every fit of a session, and which is active.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FitHistory {
    /// The active fit's id; `None` when the session has no fit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub active: Option<u32>,
    #[serde(default, rename = "fit")]
    pub fits: Vec<FitRecord>,
}

impl FitHistory {
    pub fn is_empty(&self) -> bool {
        self.fits.is_empty()
    }

    pub fn get(&self, id: u32) -> Option<&FitRecord> {
        self.fits.iter().find(|f| f.id == id)
    }

    pub fn active(&self) -> Option<&FitRecord> {
        self.active.and_then(|id| self.get(id))
    }

    /// Reads the history of the session in `dir`; problems that lose nothing (a damaged or
    /// empty index, a listed bundle that is gone, an entry naming a file outside `fits/`) are
    /// reported in `warnings`.
    pub fn load(dir: &Path, warnings: &mut Vec<String>) -> FitHistory {
        let fits_dir = dir.join(FITS_DIR);
        let index_path = fits_dir.join(FITS_INDEX_FILE);
        let rebuilt_note = |why: &str| {
            format!(
                "{}: {why}, the fit list was rebuilt from the bundles in {}",
                index_path.display(),
                fits_dir.display(),
            )
        };
        let (mut history, empty_text) = match std::fs::read_to_string(&index_path) {
            Ok(text) => match toml::from_str::<FitHistory>(&text) {
                Ok(h) => (h, text.trim().is_empty()),
                Err(e) => {
                    warnings.push(rebuilt_note(&format!("damaged ({})", e.message())));
                    return Self::rebuild(dir, warnings);
                }
            },
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Self::rebuild(dir, warnings);
            }
            Err(e) => {
                warnings.push(rebuilt_note(&e.to_string()));
                return Self::rebuild(dir, warnings);
            }
        };
        history.fits.retain(|f| {
            if !is_bundle_path(&f.file) {
                warnings.push(format!(
                    "{}: fit {} names `{}`, which is not a bundle in {FITS_DIR}/; left out (not \
                     read)",
                    index_path.display(),
                    f.id,
                    f.file
                ));
                return false;
            }
            let there = dir
                .join(&f.file)
                .symlink_metadata()
                .map(|m| m.file_type().is_file());
            match there {
                Ok(true) => true,
                Ok(false) => {
                    warnings.push(format!(
                        "{}: fit {}: {} is not a regular file; left out (not read)",
                        index_path.display(),
                        f.id,
                        f.file
                    ));
                    false
                }
                Err(_) => {
                    warnings.push(format!(
                        "{}: fit {} is listed but its bundle {} is gone",
                        index_path.display(),
                        f.id,
                        f.file
                    ));
                    false
                }
            }
        });
        // An index lists at least the fit that made it: one that lists none (an empty file, a
        // file cut down to its comments, only refused entries) while there are bundles is
        // damaged; adding to it as it is would drop the others from the list.
        if history.fits.is_empty() {
            let mut rebuild_warnings = Vec::new();
            let from_bundles = Self::rebuild(dir, &mut rebuild_warnings);
            if !from_bundles.is_empty() {
                warnings.push(rebuilt_note(if empty_text {
                    "empty"
                } else {
                    "lists no fit"
                }));
                warnings.extend(rebuild_warnings);
                return from_bundles;
            }
        }
        if history.active().is_none() {
            history.active = history.fits.last().map(|f| f.id);
        }
        history
    }

    /// The history implied by the bundles on disk: `fits/*.toml` in name order, or a legacy
    /// `bundle.toml` beside the captures.
    fn rebuild(dir: &Path, warnings: &mut Vec<String>) -> FitHistory {
        let mut files: Vec<String> = std::fs::read_dir(dir.join(FITS_DIR))
            .map(|entries| {
                entries
                    .filter_map(|e| e.ok())
                    // Bundles only: no symlink (to anything outside) is followed.
                    .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.ends_with(".toml") && n != FITS_INDEX_FILE && !n.starts_with('.'))
                    .map(|n| format!("{FITS_DIR}/{n}"))
                    .collect()
            })
            .unwrap_or_default();
        files.sort();
        let origin = if files.is_empty() && dir.join(LEGACY_BUNDLE_FILE).is_file() {
            files.push(LEGACY_BUNDLE_FILE.to_string());
            "imported"
        } else {
            "rebuilt"
        };
        let mut history = FitHistory::default();
        for file in files {
            match CalibrationBundle::load(&dir.join(&file)) {
                Ok(bundle) => {
                    let id = history.next_id();
                    history
                        .fits
                        .push(FitRecord::for_bundle(id, file, &bundle, origin));
                }
                Err(e) => warnings.push(format!("fit not listed: {e}")),
            }
        }
        history.active = history.fits.last().map(|f| f.id);
        history
    }

    fn next_id(&self) -> u32 {
        self.fits
            .iter()
            .map(|f| f.id)
            .max()
            .unwrap_or(0)
            .saturating_add(1)
    }

    fn save_index(&self, dir: &Path) -> Result<(), FitHistoryError> {
        let path = dir.join(FITS_DIR).join(FITS_INDEX_FILE);
        let body = toml::to_string_pretty(self).unwrap_or_default();
        let text = format!(
            "# The fits of this session (magcal): each is a bundle in this folder; `active` is the\n\
             # one the error maps, tracking, health and export use.\n{body}"
        );
        atomic_file::write_atomic_str(&path, &text)?;
        Ok(())
    }

    /// Saves `bundle` as a new fit of the session `lock` is on and makes it active: reads the
    /// index from disk (rebuilding a damaged one first), claims a new file name, writes the
    /// bundle and the index. This handle is then the history on disk.
    pub fn add(
        &mut self,
        lock: &SessionLock,
        bundle: &CalibrationBundle,
        origin: &str,
        warnings: &mut Vec<String>,
    ) -> Result<FitRecord, FitHistoryError> {
        let unit = crate::display_unit::DisplayUnit::Counts;
        self.add_chosen(lock, bundle, origin, Activation::Operator, unit, warnings)
            .map(|(record, _)| record)
    }

    /// [`Self::add`], the new fit made active only as [`crate::fit_choice::choose`] decides
    /// against the active fit on disk (`activation`: by the rule or because the operator said
    /// so; misfits said in `unit`). A fit not made active is kept with the reason.
    pub fn add_chosen(
        &mut self,
        lock: &SessionLock,
        bundle: &CalibrationBundle,
        origin: &str,
        activation: Activation,
        unit: crate::display_unit::DisplayUnit,
        warnings: &mut Vec<String>,
    ) -> Result<(FitRecord, Choice), FitHistoryError> {
        let dir = lock.dir();
        let fits_dir = dir.join(FITS_DIR);
        std::fs::create_dir_all(&fits_dir).map_err(|error| FitHistoryError::Io {
            path: fits_dir.clone(),
            error,
        })?;
        let mut on_disk = Self::load(dir, warnings);
        let (id, file) = claim_file(dir, on_disk.next_id(), &bundle.method)?;
        if let Err(e) = bundle.save(&dir.join(&file)) {
            // Give the name back: an empty claim is not a fit.
            let _ = std::fs::remove_file(dir.join(&file));
            return Err(e.into());
        }
        let mut record = FitRecord::for_bundle(id, file, bundle, origin);
        let choice = crate::fit_choice::choose(
            record.figures(),
            on_disk.active().map(FitRecord::figures),
            activation,
            unit,
        );
        match &choice {
            Choice::Active { .. } => on_disk.active = Some(id),
            Choice::Kept { reason } => record.not_made_active = Some(reason.clone()),
        }
        on_disk.fits.push(record.clone());
        on_disk.save_index(dir)?;
        *self = on_disk;
        Ok((record, choice))
    }

    /// Makes fit `id` the active one (read–modify–write of the index on disk, as [`Self::add`]).
    pub fn set_active(
        &mut self,
        lock: &SessionLock,
        id: u32,
        warnings: &mut Vec<String>,
    ) -> Result<(), FitHistoryError> {
        let dir = lock.dir();
        let mut on_disk = Self::load(dir, warnings);
        if on_disk.get(id).is_none() {
            return Err(FitHistoryError::NoSuchFit {
                dir: dir.to_path_buf(),
                id,
            });
        }
        on_disk.active = Some(id);
        // The operator chose it: what the rule said when it was made no longer holds.
        if let Some(f) = on_disk.fits.iter_mut().find(|f| f.id == id) {
            f.not_made_active = None;
        }
        on_disk.save_index(dir)?;
        *self = on_disk;
        Ok(())
    }

    /// Records fit `id`'s held-out error once it has been evaluated (read–modify–write of the
    /// index on disk, as [`Self::add`]).
    pub fn set_held_out_error(
        &mut self,
        lock: &SessionLock,
        id: u32,
        error_mm: f64,
        warnings: &mut Vec<String>,
    ) -> Result<(), FitHistoryError> {
        let dir = lock.dir();
        let mut on_disk = Self::load(dir, warnings);
        let Some(f) = on_disk.fits.iter_mut().find(|f| f.id == id) else {
            return Err(FitHistoryError::NoSuchFit {
                dir: dir.to_path_buf(),
                id,
            });
        };
        f.held_out_error_mm = error_mm.is_finite().then_some(error_mm);
        on_disk.save_index(dir)?;
        *self = on_disk;
        Ok(())
    }

    /// Fit `id`'s entry, if its file is one of `fits/`'s (an index naming a file elsewhere is
    /// refused before anything is read).
    fn kept_in_fits(&self, dir: &Path, id: u32) -> Result<&FitRecord, FitHistoryError> {
        let f = self.get(id).ok_or_else(|| FitHistoryError::NoSuchFit {
            dir: dir.to_path_buf(),
            id,
        })?;
        if !is_bundle_path(&f.file) {
            return Err(FitHistoryError::Outside {
                dir: dir.to_path_buf(),
                id,
                file: f.file.clone(),
            });
        }
        Ok(f)
    }

    /// Loads fit `id`'s bundle.
    pub fn load_bundle(&self, dir: &Path, id: u32) -> Result<CalibrationBundle, FitHistoryError> {
        let f = self.kept_in_fits(dir, id)?;
        Ok(CalibrationBundle::load(&dir.join(&f.file))?)
    }
}

/// At most this many iteration records are kept beside a fit (evenly spaced, first and last
/// kept): the plots draw a few hundred points per curve anyway, and a 5000-iteration paper fit
/// would otherwise keep megabytes.
pub const MAX_KEPT_RECORDS: usize = 256;

/// The file beside fit `file`'s bundle holding its convergence history
/// (`fits/fit-003-bundle.history.csv`; SPEC §13.1). Not a `.toml`, so rebuilding the index
/// from the bundles never takes it for one.
pub fn history_file(file: &str) -> String {
    let stem = file.strip_suffix(".toml").unwrap_or(file);
    format!("{stem}.history.csv")
}

const HISTORY_HEADER: &str = "iteration,total_cost_counts2,sensor_index,k_x,k_y,k_z,\
     position_x_m,position_y_m,position_z_m,m_xx,m_xy,m_xz,m_yx,m_yy,m_yz,m_zx,m_zy,m_zz";

/// The records of `history` kept beside a fit: every one up to [`MAX_KEPT_RECORDS`], else
/// that many evenly spaced with the first and the last.
fn kept_records(history: &[IterationRecord]) -> Vec<&IterationRecord> {
    let n = history.len();
    if n <= MAX_KEPT_RECORDS {
        return history.iter().collect();
    }
    let mut picked: Vec<usize> = (0..MAX_KEPT_RECORDS)
        .map(|i| i * (n - 1) / (MAX_KEPT_RECORDS - 1))
        .collect();
    picked.dedup();
    picked.iter().map(|&i| &history[i]).collect()
}

impl FitHistory {
    /// Keeps fit `id`'s convergence history beside its bundle (written whole, atomically,
    /// under the session's lock), so a reopened session draws its curves.
    pub fn save_history(
        &self,
        lock: &SessionLock,
        id: u32,
        history: &[IterationRecord],
    ) -> Result<(), FitHistoryError> {
        let dir = lock.dir();
        let f = self.get(id).ok_or_else(|| FitHistoryError::NoSuchFit {
            dir: dir.to_path_buf(),
            id,
        })?;
        let mut text = format!(
            "# The convergence history of {} (magcal): one row per iteration and fitted sensor.\n\
             {HISTORY_HEADER}\n",
            f.file
        );
        for r in kept_records(history) {
            for (index, p) in r.sensor_indices.iter().zip(&r.sensors) {
                text.push_str(&format!("{},{:e},{index}", r.iteration, r.total_cost));
                for v in p.k.iter().chain(p.position_m.iter()) {
                    text.push_str(&format!(",{v:e}"));
                }
                // Row by row, as the header says.
                for row in 0..3 {
                    for col in 0..3 {
                        text.push_str(&format!(",{:e}", p.m[(row, col)]));
                    }
                }
                text.push('\n');
            }
        }
        atomic_file::write_atomic_str(&dir.join(history_file(&f.file)), &text)?;
        Ok(())
    }

    /// Fit `id`'s convergence history as kept beside its bundle; `Ok(None)` when none was kept
    /// (a fit of an older version, an imported bundle). A damaged file is an error naming
    /// its line.
    pub fn load_history(
        &self,
        dir: &Path,
        id: u32,
    ) -> Result<Option<Vec<IterationRecord>>, FitHistoryError> {
        let f = self.kept_in_fits(dir, id)?;
        let path = dir.join(history_file(&f.file));
        let text = match std::fs::read_to_string(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(error) => return Err(FitHistoryError::Io { path, error }),
        };
        parse_history(&text)
            .map(Some)
            .map_err(|(line, message)| FitHistoryError::History {
                path,
                line,
                message,
            })
    }
}

/// The records of a history file; the error is (line, what is wrong).
fn parse_history(text: &str) -> Result<Vec<IterationRecord>, (usize, String)> {
    let mut records: Vec<IterationRecord> = Vec::new();
    let mut header_seen = false;
    for (i, line) in text.lines().enumerate() {
        let line_no = i + 1;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        if !header_seen {
            if line != HISTORY_HEADER {
                return Err((line_no, "not the history header".into()));
            }
            header_seen = true;
            continue;
        }
        let cells: Vec<&str> = line.split(',').collect();
        if cells.len() != 18 {
            return Err((line_no, format!("{} fields, 18 expected", cells.len())));
        }
        let number = |k: usize| -> Result<f64, (usize, String)> {
            cells[k]
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| {
                    (
                        line_no,
                        format!("field {} `{}` is not a number", k + 1, cells[k]),
                    )
                })
        };
        let whole = |k: usize| -> Result<usize, (usize, String)> {
            cells[k].parse::<usize>().map_err(|_| {
                (
                    line_no,
                    format!("field {} `{}` is not a count", k + 1, cells[k]),
                )
            })
        };
        let iteration = whole(0)?;
        let total_cost = number(1)?;
        let sensor_index = whole(2)?;
        let v: Vec<f64> = (3..18).map(number).collect::<Result<_, _>>()?;
        let params = SensorParams {
            k: nalgebra::Vector3::new(v[0], v[1], v[2]),
            position_m: nalgebra::Vector3::new(v[3], v[4], v[5]),
            m: nalgebra::Matrix3::from_row_slice(&v[6..15]),
        };
        match records.last_mut() {
            Some(r) if r.iteration == iteration => {
                r.sensors.push(params);
                r.sensor_indices.push(sensor_index);
            }
            _ => records.push(IterationRecord {
                iteration,
                total_cost,
                sensors: vec![params],
                sensor_indices: vec![sensor_index],
            }),
        }
    }
    Ok(records)
}

/// Whether an index entry's `file` names a bundle the session owns: `fits/NAME` (one plain
/// name, not the index) or the legacy `bundle.toml` beside the captures. Nothing absolute,
/// nothing with `..`.
fn is_bundle_path(file: &str) -> bool {
    let parts: Vec<Component> = Path::new(file).components().collect();
    match parts.as_slice() {
        [Component::Normal(folder), Component::Normal(name)] => {
            *folder == FITS_DIR && *name != FITS_INDEX_FILE
        }
        [Component::Normal(name)] => *name == LEGACY_BUNDLE_FILE,
        _ => false,
    }
}

/// Claims `fits/fit-NNN-METHOD.toml` for a new fit: the first free number from `first_id` on,
/// created empty with `create_new`, so two writers never get the same file. Returns the id and
/// the file (relative to the session folder).
fn claim_file(dir: &Path, first_id: u32, method: &str) -> Result<(u32, String), FitHistoryError> {
    // The method goes into a file name: only its plain characters.
    let method: String = method
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || *c == '-' || *c == '_')
        .collect();
    let mut id = first_id;
    loop {
        let file = format!("{FITS_DIR}/fit-{id:03}-{method}.toml");
        let path = dir.join(&file);
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
        {
            Ok(_) => return Ok((id, file)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && id < u32::MAX => id += 1,
            Err(error) => return Err(FitHistoryError::Io { path, error }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session_lock::{Hold, SessionLock};

    /// A real bundle (the demo session's).
    fn demo_bundle() -> CalibrationBundle {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../sessions/demo/bundle.toml");
        CalibrationBundle::load(&path).unwrap()
    }

    fn lock(dir: &Path) -> SessionLock {
        SessionLock::acquire(dir, "test", Hold::Write, &mut |_| {}).unwrap()
    }

    fn listed_files(dir: &Path) -> Vec<String> {
        let mut warnings = Vec::new();
        let h = FitHistory::load(dir, &mut warnings);
        h.fits.iter().map(|f| f.file.clone()).collect()
    }

    #[test]
    fn a_freehand_fit_is_listed_with_its_frame_and_a_platform_fit_without() {
        let mut bundle = demo_bundle();
        let platform = FitRecord::for_bundle(1, "fits/a.toml".into(), &bundle, "test");
        assert_eq!(platform.frame_description(), None);
        assert!(
            !platform.summary().contains("frame"),
            "{}",
            platform.summary()
        );
        bundle.frame = Some("3 anchor poses".into());
        let record = FitRecord::for_bundle(2, "fits/b.toml".into(), &bundle, "test");
        assert_eq!(
            record.frame_description().as_deref(),
            Some("freehand, frame: 3 anchor poses")
        );
        assert!(
            record
                .summary()
                .contains("· freehand, frame: 3 anchor poses"),
            "{}",
            record.summary()
        );
        // The index keeps it; an index written before it was recorded reads as a platform fit.
        let text = toml::to_string(&record).unwrap();
        let back: FitRecord = toml::from_str(&text).unwrap();
        assert_eq!(back, record);
        let old: FitRecord =
            toml::from_str(&text.replace("frame = \"3 anchor poses\"\n", "")).unwrap();
        assert_eq!(old.frame, None);
    }

    #[test]
    fn adds_from_two_handles_on_one_session_keep_every_fit() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let bundle = demo_bundle();
        let mut w = Vec::new();
        // Two windows or commands that loaded the session before either wrote.
        let mut a = FitHistory::load(dir, &mut w);
        let mut b = FitHistory::load(dir, &mut w);
        assert_eq!(a.add(&lock(dir), &bundle, "a", &mut w).unwrap().id, 1);
        assert_eq!(b.add(&lock(dir), &bundle, "b", &mut w).unwrap().id, 2);
        assert_eq!(a.add(&lock(dir), &bundle, "a", &mut w).unwrap().id, 3);
        // Older handles change one entry and keep the others' fits.
        b.set_active(&lock(dir), 1, &mut w).unwrap();
        a.set_held_out_error(&lock(dir), 2, 0.25, &mut w).unwrap();
        assert!(w.is_empty(), "{w:?}");

        let on_disk = FitHistory::load(dir, &mut w);
        assert_eq!(on_disk, a, "the handle is what is on disk after its write");
        let files: Vec<&str> = on_disk.fits.iter().map(|f| f.file.as_str()).collect();
        assert_eq!(
            files,
            [
                "fits/fit-001-bundle.toml",
                "fits/fit-002-bundle.toml",
                "fits/fit-003-bundle.toml"
            ]
        );
        let origins: Vec<&str> = on_disk.fits.iter().map(|f| f.origin.as_str()).collect();
        assert_eq!(origins, ["a", "b", "a"]);
        assert_eq!(on_disk.active, Some(1));
        assert_eq!(on_disk.get(2).unwrap().held_out_error_mm, Some(0.25));
        for f in &on_disk.fits {
            assert_eq!(CalibrationBundle::load(&dir.join(&f.file)).unwrap(), bundle);
        }
    }

    /// SPEC §13.1, convergence history: a fit's convergence history is kept beside its bundle and read back
    /// as it was (a long one thinned to [`MAX_KEPT_RECORDS`], first and last kept).
    #[test]
    fn a_fits_history_is_kept_beside_its_bundle() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let mut h = FitHistory::default();
        let record = h
            .add(&lock(dir), &demo_bundle(), "test", &mut Vec::new())
            .unwrap();
        assert_eq!(
            h.load_history(dir, record.id).unwrap(),
            None,
            "none kept yet"
        );
        let params = |i: usize| SensorParams {
            k: nalgebra::Vector3::new(1.0e6 + i as f64, 2.0e6 / 3.0, 3.0),
            position_m: nalgebra::Vector3::new(0.1 / 3.0, -0.2, i as f64 * 1e-3),
            m: nalgebra::Matrix3::new(1.0, 0.1, 0.2, 0.3, 1.0, 0.4, 0.5, 0.6, 1.0 / 7.0),
        };
        let history: Vec<IterationRecord> = (0..600)
            .map(|i| IterationRecord {
                iteration: i,
                total_cost: 1.0 / (i as f64 + 1.0),
                sensors: vec![params(i), params(i + 1)],
                sensor_indices: vec![0, 2],
            })
            .collect();
        h.save_history(&lock(dir), record.id, &history[..3])
            .unwrap();
        assert_eq!(
            h.load_history(dir, record.id).unwrap().unwrap(),
            history[..3],
            "read back bit for bit"
        );
        h.save_history(&lock(dir), record.id, &history).unwrap();
        let back = h.load_history(dir, record.id).unwrap().unwrap();
        assert_eq!(back.len(), MAX_KEPT_RECORDS);
        assert_eq!(back.first(), history.first());
        assert_eq!(back.last(), history.last());
        // Rebuilding the index from the bundles never lists it as a fit.
        std::fs::remove_file(dir.join(FITS_DIR).join(FITS_INDEX_FILE)).unwrap();
        assert_eq!(FitHistory::load(dir, &mut Vec::new()).fits.len(), 1);
        // A damaged file names its line.
        let path = dir.join(history_file(&record.file));
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, text.replacen("\n0,1e0,0,", "\n0,1e0,x,", 1)).unwrap();
        let err = h.load_history(dir, record.id).unwrap_err().to_string();
        assert!(err.contains("line 3") && err.contains("`x`"), "{err}");
    }

    #[test]
    fn a_fit_never_replaces_a_file_already_there() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        std::fs::create_dir(dir.join(FITS_DIR)).unwrap();
        // Another writer's bundle, not (yet) in the index.
        let theirs = dir.join("fits/fit-001-bundle.toml");
        std::fs::write(&theirs, "someone else's").unwrap();
        let mut h = FitHistory::default();
        let record = h
            .add(&lock(dir), &demo_bundle(), "test", &mut Vec::new())
            .unwrap();
        assert_eq!(
            (record.id, record.file.as_str()),
            (2, "fits/fit-002-bundle.toml")
        );
        assert_eq!(std::fs::read_to_string(&theirs).unwrap(), "someone else's");
    }

    #[test]
    fn entries_naming_files_outside_fits_are_dropped_and_never_read() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        std::fs::create_dir_all(dir.join(FITS_DIR)).unwrap();
        let bundle = demo_bundle();
        // Good bundles outside the fits folder, where the bad entries point.
        bundle.save(&tmp.path().join("outside.toml")).unwrap();
        bundle.save(&dir.join("captures-copy.toml")).unwrap();
        bundle.save(&dir.join("fits/fit-001-bundle.toml")).unwrap();
        std::os::unix::fs::symlink(tmp.path().join("outside.toml"), dir.join("fits/link.toml"))
            .unwrap();
        let outside = tmp.path().join("outside.toml").display().to_string();
        let bad = [
            "../outside.toml",
            outside.as_str(),
            "fits/../../outside.toml",
            "fits/../captures-copy.toml",
            "captures-copy.toml",
            "./fits/../captures-copy.toml",
            "fits/link.toml",
        ];
        let record = |id: u32, file: &str| FitRecord {
            file: file.to_string(),
            ..FitRecord::for_bundle(id, String::new(), &bundle, "test")
        };
        let mut index = FitHistory {
            active: Some(2),
            fits: vec![record(1, "fits/fit-001-bundle.toml")],
        };
        for (i, file) in bad.iter().enumerate() {
            index.fits.push(record(i as u32 + 2, file));
        }
        index.save_index(&dir).unwrap();

        let mut warnings = Vec::new();
        let h = FitHistory::load(&dir, &mut warnings);
        assert_eq!(
            h.fits.iter().map(|f| f.id).collect::<Vec<_>>(),
            [1],
            "{warnings:?}"
        );
        assert_eq!(h.active, Some(1), "the active entry was refused");
        assert_eq!(warnings.len(), bad.len(), "{warnings:?}");
        for (file, warning) in bad.iter().zip(&warnings) {
            assert!(warning.contains(file), "{warning}");
            assert!(warning.contains("not read"), "{warning}");
        }
        // Handed an entry like that anyway, loading refuses it.
        let forged = FitHistory {
            active: Some(9),
            fits: vec![record(9, "../outside.toml")],
        };
        let err = forged.load_bundle(&dir, 9).unwrap_err();
        assert!(matches!(err, FitHistoryError::Outside { .. }), "{err}");
    }

    #[test]
    fn an_empty_or_damaged_index_is_rebuilt_before_a_fit_is_added() {
        for damage in ["", "\n  \n", "# only a comment\n", "active = \"two\"\n[[["] {
            let tmp = tempfile::tempdir().unwrap();
            let dir = tmp.path();
            let bundle = demo_bundle();
            let mut h = FitHistory::default();
            for _ in 0..2 {
                h.add(&lock(dir), &bundle, "test", &mut Vec::new()).unwrap();
            }
            std::fs::write(dir.join(FITS_DIR).join(FITS_INDEX_FILE), damage).unwrap();

            let mut warnings = Vec::new();
            let mut reopened = FitHistory::load(dir, &mut warnings);
            assert_eq!(reopened.fits.len(), 2, "{damage:?}: {warnings:?}");
            assert!(
                warnings.iter().any(|w| w.contains("rebuilt")),
                "{damage:?}: {warnings:?}"
            );
            let added = reopened
                .add(&lock(dir), &bundle, "test", &mut Vec::new())
                .unwrap();
            assert_eq!(added.id, 3, "{damage:?}");
            assert_eq!(
                listed_files(dir),
                [
                    "fits/fit-001-bundle.toml",
                    "fits/fit-002-bundle.toml",
                    "fits/fit-003-bundle.toml"
                ],
                "{damage:?}"
            );
        }
    }
}

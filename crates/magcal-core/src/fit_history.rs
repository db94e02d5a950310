//! A session's fits: every calibration made in it, kept as bundles in `SESSION/fits/`, one of
//! them active (the one error maps, tracking, health and export use), listed in
//! `SESSION/fits/index.toml`. The GUI and `magcal fit SESSION` save fits here; reopening a
//! session restores its active fit.
//!
//! The bundles are the record; the index only names them, the active one, and what was
//! learned about each later (its held-out error). A missing or damaged index is rebuilt from
//! the bundles in the folder (newest active) with a warning, so no fit is ever lost to it. A
//! session made before fits were kept, with a `bundle.toml` beside its captures, lists that
//! bundle as its one fit.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::atomic_file;
use crate::bundle::CalibrationBundle;

/// The folder inside a session that holds its fits.
pub const FITS_DIR: &str = "fits";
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
}

impl FitRecord {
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
        }
    }

    /// One line for lists: "fit 2 · bundle · 2026-12-16 09:12 · 0.158 counts rms".
    pub fn summary(&self) -> String {
        let time = self
            .created
            .get(..16)
            .unwrap_or(&self.created)
            .replace('T', " ");
        let mut line = format!(
            "fit {} · {} · {} · misfit {:.3} counts rms",
            self.id, self.method, time, self.rms_counts
        );
        if let Some(e) = self.held_out_error_mm {
            line.push_str(&format!(" · held-out {e:.3} mm"));
        }
        line
    }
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

    /// Reads the history of the session in `dir`; problems that lose nothing (a damaged
    /// index, a listed bundle that is gone) are reported in `warnings`.
    pub fn load(dir: &Path, warnings: &mut Vec<String>) -> FitHistory {
        let fits_dir = dir.join(FITS_DIR);
        let index_path = fits_dir.join(FITS_INDEX_FILE);
        let mut history = match std::fs::read_to_string(&index_path) {
            Ok(text) => match toml::from_str::<FitHistory>(&text) {
                Ok(h) => h,
                Err(e) => {
                    warnings.push(format!(
                        "{}: damaged, the fit list was rebuilt from the bundles in {} ({})",
                        index_path.display(),
                        fits_dir.display(),
                        e.message()
                    ));
                    Self::rebuild(dir, warnings)
                }
            },
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Self::rebuild(dir, warnings),
            Err(e) => {
                warnings.push(format!("{}: {e}", index_path.display()));
                Self::rebuild(dir, warnings)
            }
        };
        history.fits.retain(|f| {
            let there = dir.join(&f.file).is_file();
            if !there {
                warnings.push(format!(
                    "{}: fit {} is listed but its bundle {} is gone",
                    index_path.display(),
                    f.id,
                    f.file
                ));
            }
            there
        });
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
        self.fits.iter().map(|f| f.id).max().unwrap_or(0) + 1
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

    /// Saves `bundle` as a new fit of the session in `dir` and makes it active.
    pub fn add(
        &mut self,
        dir: &Path,
        bundle: &CalibrationBundle,
        origin: &str,
    ) -> Result<FitRecord, FitHistoryError> {
        let fits_dir = dir.join(FITS_DIR);
        std::fs::create_dir_all(&fits_dir).map_err(|error| FitHistoryError::Io {
            path: fits_dir.clone(),
            error,
        })?;
        let id = self.next_id();
        let file = format!("{FITS_DIR}/fit-{id:03}-{}.toml", bundle.method);
        bundle.save(&dir.join(&file))?;
        let record = FitRecord::for_bundle(id, file, bundle, origin);
        self.fits.push(record.clone());
        self.active = Some(id);
        self.save_index(dir)?;
        Ok(record)
    }

    /// Makes fit `id` the active one.
    pub fn set_active(&mut self, dir: &Path, id: u32) -> Result<(), FitHistoryError> {
        if self.get(id).is_none() {
            return Err(FitHistoryError::NoSuchFit {
                dir: dir.to_path_buf(),
                id,
            });
        }
        self.active = Some(id);
        self.save_index(dir)
    }

    /// Records fit `id`'s held-out error once it has been evaluated.
    pub fn set_held_out_error(
        &mut self,
        dir: &Path,
        id: u32,
        error_mm: f64,
    ) -> Result<(), FitHistoryError> {
        let Some(f) = self.fits.iter_mut().find(|f| f.id == id) else {
            return Err(FitHistoryError::NoSuchFit {
                dir: dir.to_path_buf(),
                id,
            });
        };
        f.held_out_error_mm = error_mm.is_finite().then_some(error_mm);
        self.save_index(dir)
    }

    /// Loads fit `id`'s bundle.
    pub fn load_bundle(&self, dir: &Path, id: u32) -> Result<CalibrationBundle, FitHistoryError> {
        let f = self.get(id).ok_or_else(|| FitHistoryError::NoSuchFit {
            dir: dir.to_path_buf(),
            id,
        })?;
        Ok(CalibrationBundle::load(&dir.join(&f.file))?)
    }
}

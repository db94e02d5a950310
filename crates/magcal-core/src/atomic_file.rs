//! The one way magcal writes a whole file: into a temporary file in the same folder, flushed
//! and synced, then renamed over the target (and the folder synced). A crash, a full disk or
//! a file-size limit leaves either the old file or the new one, never half of either.
//!
//! Files that grow by appends (captures, journal, raw frame logs) are not written here: they
//! are appended and synced per record by their owners. A long write whose partial content is
//! worth keeping (a recording) goes to a [`PartialFile`] beside the target, renamed over it
//! at the end by [`PartialFile::commit`] or [`commit_partial`].
//!
//! Error messages include the OS error text and do not chain it as a `source` as well, so
//! `anyhow`'s `{:#}` prints it once.

use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// Why a file could not be written; names the file.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("cannot write {}: {error}", path.display())]
    Io { path: PathBuf, error: io::Error },
    #[error("{}: refusing to write an output over one of the inputs ({})", path.display(), what)]
    OutputIsInput { path: PathBuf, what: String },
    #[error("{}: already exists (pass --force to replace it)", path.display())]
    Exists { path: PathBuf },
}

/// Writes `bytes` to `path` atomically: temp file beside it, `sync_all`, rename, folder sync.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    let io = |error| WriteError::Io {
        path: path.to_path_buf(),
        error,
    };
    let dir = parent_dir(path);
    let name = path.file_name().ok_or_else(|| {
        io(io::Error::new(
            io::ErrorKind::InvalidInput,
            "not a file name",
        ))
    })?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        let mut f = OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .open(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        fs::rename(&tmp, path)?;
        // The rename is durable only once the folder's entry is on disk.
        if let Ok(d) = File::open(&dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result.map_err(io)
}

/// Writes text atomically (see [`write_atomic`]).
pub fn write_atomic_str(path: &Path, text: &str) -> Result<(), WriteError> {
    write_atomic(path, text.as_bytes())
}

/// Refuses an output path that names one of the inputs (the same file, through any path).
/// `inputs` pairs each input path with what it is ("the captures", "the rig"); an input that
/// is a folder (a session) refuses every file inside it that the session owns
/// (`session_files`), so `--out SESSION/captures.csv` is refused too.
pub fn refuse_overwriting_inputs(out: &Path, inputs: &[(&Path, &str)]) -> Result<(), WriteError> {
    let out_canonical = canonical_or_joined(out);
    for (input, what) in inputs {
        let Ok(input_canonical) = input.canonicalize() else {
            continue;
        };
        let clash = if input_canonical.is_dir() {
            out_canonical.parent() == Some(input_canonical.as_path())
                && out_canonical
                    .file_name()
                    .is_some_and(|n| is_session_owned(&n.to_string_lossy()))
                || out_canonical == input_canonical
        } else {
            out_canonical == input_canonical
        };
        if clash {
            return Err(WriteError::OutputIsInput {
                path: out.to_path_buf(),
                what: (*what).to_string(),
            });
        }
    }
    Ok(())
}

/// Files (and the raw-log folder) a session folder owns: captures, journal, rig, protocol, its
/// own metadata, and what `magcal simulate` writes beside them. Creating a session refuses a
/// folder that holds any of them.
pub const SESSION_FILES: &[&str] = &[
    "session.toml",
    "captures.csv",
    "journal.csv",
    "rig.toml",
    "protocol.toml",
    "exclusions.toml",
    "truth.toml",
    "simulator.toml",
    "raw",
];

fn is_session_owned(name: &str) -> bool {
    // The lock file too: a file renamed over it would leave its holder locking nothing.
    SESSION_FILES.contains(&name) || name == crate::session_lock::LOCK_FILE
}

/// The canonical path of `p`, or of its folder joined with its name when `p` does not exist yet.
fn canonical_or_joined(p: &Path) -> PathBuf {
    if let Ok(c) = p.canonicalize() {
        return c;
    }
    let parent = match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    match (parent.canonicalize(), p.file_name()) {
        (Ok(d), Some(n)) => d.join(n),
        _ => p.to_path_buf(),
    }
}

/// Refuses to replace an existing file unless `force`.
pub fn refuse_existing(path: &Path, force: bool) -> Result<(), WriteError> {
    if !force && path.exists() {
        return Err(WriteError::Exists {
            path: path.to_path_buf(),
        });
    }
    Ok(())
}

/// The folder holding `path` ("." for a bare file name).
fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Renames a finished partial file over `target`: syncs it, renames, syncs the folder.
pub fn commit_partial(partial: &Path, target: &Path) -> Result<(), WriteError> {
    let io = |error| WriteError::Io {
        path: target.to_path_buf(),
        error,
    };
    File::open(partial).and_then(|f| f.sync_all()).map_err(io)?;
    fs::rename(partial, target).map_err(io)?;
    if let Ok(d) = File::open(parent_dir(target)) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// A file written over a long time (a recording): the bytes go to `NAME.partial-PID` beside
/// the target, which stays untouched until [`PartialFile::commit`] renames the partial file
/// over it. Dropping it without committing leaves the partial file on disk (after a crash it
/// holds what was recorded); [`PartialFile::discard`] removes it.
pub struct PartialFile {
    target: PathBuf,
    partial: PathBuf,
    out: io::BufWriter<File>,
}

impl PartialFile {
    /// The partial file's name for `target`.
    pub fn partial_path(target: &Path) -> PathBuf {
        let name = target
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        parent_dir(target).join(format!("{name}.partial-{}", std::process::id()))
    }

    /// Creates the partial file (refusing to replace one that exists).
    pub fn create(target: &Path) -> Result<PartialFile, WriteError> {
        let partial = Self::partial_path(target);
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&partial)
            .map_err(|error| WriteError::Io {
                path: target.to_path_buf(),
                error,
            })?;
        Ok(PartialFile {
            target: target.to_path_buf(),
            partial,
            out: io::BufWriter::with_capacity(64 * 1024, file),
        })
    }

    pub fn target(&self) -> &Path {
        &self.target
    }

    pub fn partial(&self) -> &Path {
        &self.partial
    }

    /// Appends bytes; an error names the partial file.
    pub fn write_all(&mut self, bytes: &[u8]) -> Result<(), WriteError> {
        self.out.write_all(bytes).map_err(|error| WriteError::Io {
            path: self.partial.clone(),
            error,
        })
    }

    /// Hands the buffered bytes to the OS (the partial file then holds them after a crash).
    pub fn flush(&mut self) -> Result<(), WriteError> {
        self.out.flush().map_err(|error| WriteError::Io {
            path: self.partial.clone(),
            error,
        })
    }

    /// Flushes, syncs and renames the partial file over the target.
    pub fn commit(mut self) -> Result<(), WriteError> {
        self.out.flush().map_err(|error| WriteError::Io {
            path: self.partial.clone(),
            error,
        })?;
        commit_partial(&self.partial, &self.target)
    }

    /// Removes the partial file; the target stays as it was.
    pub fn discard(self) -> Result<(), WriteError> {
        let PartialFile { partial, out, .. } = self;
        drop(out.into_parts().0);
        fs::remove_file(&partial).map_err(|error| WriteError::Io {
            path: partial.clone(),
            error,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_whole_file_and_leaves_no_temp() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("b.toml");
        write_atomic_str(&p, "old").unwrap();
        write_atomic_str(&p, "new contents").unwrap();
        assert_eq!(fs::read_to_string(&p).unwrap(), "new contents");
        let names: Vec<_> = fs::read_dir(tmp.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn failed_write_keeps_the_old_file() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("missing-dir").join("x.toml");
        assert!(write_atomic_str(&p, "x").is_err());
        let q = tmp.path().join("x.toml");
        write_atomic_str(&q, "good").unwrap();
        // A folder in the way of the rename: the write fails, the old file stays.
        let blocked = tmp.path().join("blocked");
        fs::create_dir(&blocked).unwrap();
        fs::write(blocked.join("inner"), "x").unwrap();
        assert!(write_atomic_str(&blocked, "y").is_err());
        assert_eq!(fs::read_to_string(&q).unwrap(), "good");
        assert_eq!(fs::read_dir(tmp.path()).unwrap().count(), 2);
    }

    #[test]
    fn output_that_is_an_input_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let session = tmp.path().join("s1");
        fs::create_dir(&session).unwrap();
        fs::write(session.join("captures.csv"), "x").unwrap();
        let captures = session.join("captures.csv");
        let e = refuse_overwriting_inputs(&captures, &[(&session, "the session")]).unwrap_err();
        assert!(e.to_string().contains("the session"), "{e}");
        // Through another spelling of the same path.
        let other = session.join(".").join("captures.csv");
        assert!(refuse_overwriting_inputs(&other, &[(&captures, "the captures")]).is_err());
        // A bundle beside the captures is fine.
        let bundle = session.join("bundle.toml");
        refuse_overwriting_inputs(&bundle, &[(&session, "the session")]).unwrap();
    }

    #[test]
    fn partial_file_leaves_the_target_until_committed() {
        let tmp = tempfile::tempdir().unwrap();
        let target = tmp.path().join("frames.csv");
        fs::write(&target, "old").unwrap();
        let mut p = PartialFile::create(&target).unwrap();
        p.write_all(b"new rows\n").unwrap();
        assert_eq!(fs::read_to_string(&target).unwrap(), "old");
        let partial = p.partial().to_path_buf();
        assert!(
            PartialFile::create(&target).is_err(),
            "a second partial file"
        );
        p.commit().unwrap();
        assert_eq!(fs::read_to_string(&target).unwrap(), "new rows\n");
        assert!(!partial.exists());

        let mut p = PartialFile::create(&target).unwrap();
        p.write_all(b"discarded").unwrap();
        p.discard().unwrap();
        assert_eq!(fs::read_to_string(&target).unwrap(), "new rows\n");
        assert_eq!(fs::read_dir(tmp.path()).unwrap().count(), 1);
    }

    #[test]
    fn io_errors_print_the_os_text_once() {
        let tmp = tempfile::tempdir().unwrap();
        let e = write_atomic_str(&tmp.path().join("no/such/x.toml"), "x").unwrap_err();
        assert!(std::error::Error::source(&e).is_none());
        let text = e.to_string();
        assert!(text.contains("no/such/x.toml"), "{text}");
        assert_eq!(text.matches("os error").count(), 1, "{text}");
    }
}

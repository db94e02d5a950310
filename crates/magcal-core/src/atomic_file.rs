//! The one way magcal writes a whole file: into a temporary file in the same folder, flushed
//! and synced, then renamed over the target (and the folder synced). A crash, a full disk or
//! a file-size limit leaves either the old file or the new one, never half of either.
//!
//! Files that grow by appends (captures, journal, raw frame logs) are not written here: they
//! are appended and synced per record by their owners. A long write whose partial content is
//! worth keeping (a recording) goes to a [`PartialFile`] beside the target, renamed over it
//! at the end by [`PartialFile::commit`] or [`commit_partial`].
//!
//! A target that is not a regular file is never replaced: a character device (`/dev/null`)
//! or a FIFO is written straight through (opened for writing; no temporary file, no rename,
//! so nothing atomic about it), and any other kind (a folder, a block device, a socket, or a
//! symbolic link to one) is refused. A symbolic link to a regular file (or a dangling one) is
//! itself replaced by the rename: the link becomes a regular file holding the new content and
//! the file it pointed to keeps its old content.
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
    #[error(
        "{}: is {kind}, not a regular file; refusing to write over it (give a file, a FIFO or \
         a character device such as /dev/null)",
        path.display()
    )]
    NotAFile { path: PathBuf, kind: &'static str },
}

/// What an output path is now, following symbolic links.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// Nothing there yet (or a dangling link), or a regular file: written through a
    /// temporary file and a rename.
    File,
    /// A character device or a FIFO: written straight through, never renamed over.
    Stream,
}

/// Classifies `path` for writing; refuses a folder, a block device, a socket (also through a
/// symbolic link).
pub fn target_kind(path: &Path) -> Result<Target, WriteError> {
    let meta = match fs::metadata(path) {
        Ok(m) => m,
        // Missing, a dangling link, or unreadable: the ordinary path reports what goes wrong.
        Err(_) => return Ok(Target::File),
    };
    let t = meta.file_type();
    if t.is_file() {
        return Ok(Target::File);
    }
    if is_stream_type(&t) {
        return Ok(Target::Stream);
    }
    Err(WriteError::NotAFile {
        path: path.to_path_buf(),
        kind: describe_type(&t),
    })
}

#[cfg(unix)]
fn is_stream_type(t: &fs::FileType) -> bool {
    use std::os::unix::fs::FileTypeExt;
    t.is_char_device() || t.is_fifo()
}

#[cfg(not(unix))]
fn is_stream_type(_: &fs::FileType) -> bool {
    false
}

fn describe_type(t: &fs::FileType) -> &'static str {
    if t.is_dir() {
        return "a folder";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    "not a regular file"
}

/// Opens a character device or FIFO for writing (no create, no truncate) and checks that the
/// opened handle is still one: a regular file swapped in since [`target_kind`] looked is
/// refused rather than overwritten in place.
fn open_stream(path: &Path) -> Result<File, WriteError> {
    let io = |error| WriteError::Io {
        path: path.to_path_buf(),
        error,
    };
    // Blocks on a FIFO until a reader opens it, as a shell redirection does.
    let f = OpenOptions::new().write(true).open(path).map_err(io)?;
    let t = f.metadata().map_err(io)?.file_type();
    if !is_stream_type(&t) {
        return Err(WriteError::NotAFile {
            path: path.to_path_buf(),
            kind: if t.is_file() {
                "a regular file now (it changed while being opened)"
            } else {
                describe_type(&t)
            },
        });
    }
    Ok(f)
}

/// Writes `bytes` to `path` atomically: temp file beside it, `sync_all`, rename, folder sync.
/// A character device or FIFO is written straight through; another kind of non-regular file
/// is refused (see the module's comment).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    let io = |error| WriteError::Io {
        path: path.to_path_buf(),
        error,
    };
    if target_kind(path)? == Target::Stream {
        let mut f = open_stream(path)?;
        return f.write_all(bytes).and_then(|()| f.flush()).map_err(io);
    }
    let dir = parent_dir(path);
    let name = path.file_name().ok_or_else(|| {
        io(io::Error::new(
            io::ErrorKind::InvalidInput,
            "not a file name",
        ))
    })?;
    // `.NAME.tmp-PID-RANDOM`: unique per write, so two threads writing one file do not share
    // a temporary file; the process id lets a session remove the ones a killed process left.
    let prefix = format!(
        ".{}{TEMP_MARK}{}-",
        name.to_string_lossy(),
        std::process::id()
    );
    let mut builder = tempfile::Builder::new();
    builder.prefix(&prefix);
    // Like a file created by `File::create` (0666 less the umask), not tempfile's 0600.
    #[cfg(unix)]
    builder.permissions(std::os::unix::fs::PermissionsExt::from_mode(0o666));
    // A failure drops the temporary file, which removes it.
    let mut tmp = builder.tempfile_in(&dir).map_err(io)?;
    tmp.write_all(bytes).map_err(io)?;
    tmp.as_file().sync_all().map_err(io)?;
    tmp.persist(path).map_err(|e| io(e.error))?;
    // The rename is durable only once the folder's entry is on disk.
    if let Ok(d) = File::open(&dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// What names a temporary file of [`write_atomic`]: `.NAME` + this + `PID-RANDOM`.
pub const TEMP_MARK: &str = ".tmp-";

/// The process that made `name` if it is a temporary file of [`write_atomic`] (also one left
/// by a version that named them `.NAME.tmp-PID`).
pub fn temp_file_pid(name: &str) -> Option<u32> {
    let (_, rest) = name.strip_prefix('.')?.rsplit_once(TEMP_MARK)?;
    rest.split('-').next()?.parse().ok()
}

/// Writes text atomically (see [`write_atomic`]).
pub fn write_atomic_str(path: &Path, text: &str) -> Result<(), WriteError> {
    write_atomic(path, text.as_bytes())
}

/// Refuses an output path that names one of the inputs (the same file, through any path).
/// `inputs` pairs each input path with what it is ("the captures", "the rig"); an input that
/// is a folder (a session) refuses every file inside it that the session owns
/// ([`crate::session_files::OWNED`]), so `--out SESSION/captures.csv` is refused too.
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
                    .is_some_and(|n| crate::session_files::is_owned(&n.to_string_lossy()))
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

/// The canonical path of `p`, or of its folder joined with its name when `p` does not exist yet.
pub fn canonical_or_joined(p: &Path) -> PathBuf {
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

/// Refuses to replace an existing file unless `force`. A character device or FIFO replaces
/// nothing (it is written through) and passes; another non-regular file is refused.
pub fn refuse_existing(path: &Path, force: bool) -> Result<(), WriteError> {
    if target_kind(path)? == Target::Stream {
        return Ok(());
    }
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

/// Renames a finished partial file over `target`: syncs it, renames, syncs the folder. A
/// target that is a character device or FIFO is not renamed over: the partial file's bytes are
/// copied into it and the partial file removed.
pub fn commit_partial(partial: &Path, target: &Path) -> Result<(), WriteError> {
    let io = |error| WriteError::Io {
        path: target.to_path_buf(),
        error,
    };
    if target_kind(target)? == Target::Stream {
        let mut out = open_stream(target)?;
        let mut from = File::open(partial).map_err(io)?;
        io::copy(&mut from, &mut out)
            .and_then(|_| out.flush())
            .map_err(io)?;
        return fs::remove_file(partial).map_err(io);
    }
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
///
/// A target that is a character device or FIFO (or a stream given to
/// [`PartialFile::straight_through`], such as standard output) gets the bytes directly: there
/// is no partial file, committing only flushes, and discarding cannot take back what was
/// written.
pub struct PartialFile {
    target: PathBuf,
    /// `None` when writing straight through.
    partial: Option<PathBuf>,
    out: io::BufWriter<Box<dyn Write + Send>>,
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

    /// Creates the partial file (refusing to replace one that exists); opens a character
    /// device or FIFO directly; refuses another non-regular target.
    pub fn create(target: &Path) -> Result<PartialFile, WriteError> {
        if target_kind(target)? == Target::Stream {
            let f = open_stream(target)?;
            return Ok(Self::straight_through(target, Box::new(f)));
        }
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
            partial: Some(partial),
            out: io::BufWriter::with_capacity(64 * 1024, Box::new(file)),
        })
    }

    /// Writes straight to `out` (standard output, an opened device), named `name` in errors.
    pub fn straight_through(name: &Path, out: Box<dyn Write + Send>) -> PartialFile {
        PartialFile {
            target: name.to_path_buf(),
            partial: None,
            out: io::BufWriter::with_capacity(64 * 1024, out),
        }
    }

    pub fn target(&self) -> &Path {
        &self.target
    }

    /// The partial file; the target itself when writing straight through.
    pub fn partial(&self) -> &Path {
        self.partial.as_deref().unwrap_or(&self.target)
    }

    fn error(&self, error: io::Error) -> WriteError {
        WriteError::Io {
            path: self.partial().to_path_buf(),
            error,
        }
    }

    /// Appends bytes; an error names the partial file.
    pub fn write_all(&mut self, bytes: &[u8]) -> Result<(), WriteError> {
        self.out.write_all(bytes).map_err(|e| self.error(e))
    }

    /// Hands the buffered bytes to the OS (the partial file then holds them after a crash).
    pub fn flush(&mut self) -> Result<(), WriteError> {
        self.out.flush().map_err(|e| self.error(e))
    }

    /// Flushes, syncs and renames the partial file over the target (only flushes when writing
    /// straight through).
    pub fn commit(mut self) -> Result<(), WriteError> {
        self.out.flush().map_err(|e| self.error(e))?;
        match &self.partial {
            Some(partial) => commit_partial(partial, &self.target),
            None => Ok(()),
        }
    }

    /// Removes the partial file; the target stays as it was (what went straight through stays
    /// written).
    pub fn discard(self) -> Result<(), WriteError> {
        let PartialFile { partial, out, .. } = self;
        drop(out.into_parts().0);
        match partial {
            Some(partial) => fs::remove_file(&partial).map_err(|error| WriteError::Io {
                path: partial.clone(),
                error,
            }),
            None => Ok(()),
        }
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

    /// Threads of one process writing one file at once: every write succeeds, none sees
    /// another's temporary file, and the file ends as exactly one writer's content.
    #[test]
    fn threads_writing_one_file_at_once_all_succeed() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("exclusions.toml");
        const WRITERS: usize = 8;
        let contents: Vec<String> = (0..WRITERS)
            .map(|w| format!("writer {w}\n").repeat(20_000))
            .collect();
        let barrier = std::sync::Barrier::new(WRITERS);
        std::thread::scope(|scope| {
            let handles: Vec<_> = contents
                .iter()
                .enumerate()
                .map(|(w, text)| {
                    let (p, barrier) = (&p, &barrier);
                    std::thread::Builder::new()
                        .name(format!("writer-{w}"))
                        .spawn_scoped(scope, move || {
                            barrier.wait();
                            (0..5).try_for_each(|_| write_atomic_str(p, text))
                        })
                        .unwrap()
                })
                .collect();
            for h in handles {
                h.join().unwrap().unwrap();
            }
        });
        let now = fs::read_to_string(&p).unwrap();
        assert!(contents.contains(&now), "{} bytes, a mix", now.len());
        assert_eq!(names_in(tmp.path()), ["exclusions.toml"]);
    }

    fn names_in(dir: &Path) -> Vec<String> {
        fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect()
    }

    #[test]
    fn temporary_files_name_their_process() {
        let pid = std::process::id();
        assert_eq!(
            temp_file_pid(&format!(".a.toml.tmp-{pid}-x1Y2z3")),
            Some(pid)
        );
        assert_eq!(temp_file_pid(".journal.csv.tmp-42"), Some(42));
        assert_eq!(temp_file_pid("journal.csv"), None);
        assert_eq!(temp_file_pid(".a.tmp-x"), None);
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
        // Every file and folder the session owns, from the one list (the lock, fits/ too).
        for name in crate::session_files::OWNED {
            let out = session.join(name);
            assert!(
                refuse_overwriting_inputs(&out, &[(&session, "the session")]).is_err(),
                "{name}"
            );
        }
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
    /// A FIFO in `dir` and a thread that reads it to the end.
    #[cfg(unix)]
    fn fifo_with_reader(dir: &Path, name: &str) -> (PathBuf, std::thread::JoinHandle<Vec<u8>>) {
        use std::io::Read;
        use std::os::unix::ffi::OsStrExt;
        let path = dir.join(name);
        let c = std::ffi::CString::new(path.as_os_str().as_bytes()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let reader_path = path.clone();
        let reader = std::thread::Builder::new()
            .name("fifo-reader".into())
            .spawn(move || {
                let mut bytes = Vec::new();
                File::open(&reader_path)
                    .unwrap()
                    .read_to_end(&mut bytes)
                    .unwrap();
                bytes
            })
            .unwrap();
        (path, reader)
    }

    #[cfg(unix)]
    fn names(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    #[cfg(unix)]
    #[test]
    fn a_fifo_is_written_through_and_stays_a_fifo() {
        use std::os::unix::fs::FileTypeExt;
        let tmp = tempfile::tempdir().unwrap();
        let (fifo, reader) = fifo_with_reader(tmp.path(), "pipe");
        write_atomic_str(&fifo, "through the pipe\n").unwrap();
        // Checked before joining: a FIFO renamed over would leave the reader waiting.
        assert!(fs::metadata(&fifo).unwrap().file_type().is_fifo());
        assert_eq!(reader.join().unwrap(), b"through the pipe\n");
        assert_eq!(names(tmp.path()), ["pipe"]);

        // A recording's partial file writes straight through too; nothing is renamed over it.
        let (fifo, reader) = fifo_with_reader(tmp.path(), "rows");
        refuse_existing(&fifo, false).unwrap();
        let mut p = PartialFile::create(&fifo).unwrap();
        p.write_all(b"rows\n").unwrap();
        p.commit().unwrap();
        assert!(fs::metadata(&fifo).unwrap().file_type().is_fifo());
        assert_eq!(reader.join().unwrap(), b"rows\n");
        assert_eq!(names(tmp.path()), ["pipe", "rows"]);
    }

    #[cfg(unix)]
    #[test]
    fn a_partial_file_committed_onto_a_fifo_is_copied_into_it() {
        use std::os::unix::fs::FileTypeExt;
        let tmp = tempfile::tempdir().unwrap();
        let (fifo, reader) = fifo_with_reader(tmp.path(), "pipe");
        let partial = tmp.path().join("raw.partial");
        fs::write(&partial, b"raw bytes").unwrap();
        commit_partial(&partial, &fifo).unwrap();
        assert!(fs::metadata(&fifo).unwrap().file_type().is_fifo());
        assert_eq!(reader.join().unwrap(), b"raw bytes");
        assert_eq!(names(tmp.path()), ["pipe"]);
    }

    /// A character device node like /dev/null (1, 3), made in a temporary folder: the real
    /// /dev/null is never the target. Needs root (mknod); skipped otherwise.
    #[cfg(target_os = "linux")]
    #[test]
    fn a_character_device_is_written_through_and_stays_a_device() {
        use std::os::unix::ffi::OsStrExt;
        use std::os::unix::fs::FileTypeExt;
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } != 0 {
            eprintln!("skipped: mknod needs root");
            return;
        }
        let tmp = tempfile::tempdir().unwrap();
        let node = tmp.path().join("null");
        let c = std::ffi::CString::new(node.as_os_str().as_bytes()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        let made = unsafe { libc::mknod(c.as_ptr(), libc::S_IFCHR | 0o666, libc::makedev(1, 3)) };
        assert_eq!(made, 0, "mknod: {}", io::Error::last_os_error());
        write_atomic_str(&node, "thrown away").unwrap();
        refuse_existing(&node, false).unwrap();
        let mut p = PartialFile::create(&node).unwrap();
        p.write_all(b"rows").unwrap();
        p.commit().unwrap();
        let partial = tmp.path().join("x.partial");
        fs::write(&partial, b"raw").unwrap();
        commit_partial(&partial, &node).unwrap();
        let t = fs::metadata(&node).unwrap().file_type();
        assert!(t.is_char_device(), "{t:?}");
        assert_eq!(names(tmp.path()), ["null"]);
    }

    #[cfg(unix)]
    #[test]
    fn other_non_regular_targets_are_refused_and_left_alone() {
        use std::os::unix::fs::FileTypeExt;
        let tmp = tempfile::tempdir().unwrap();
        let folder = tmp.path().join("folder");
        fs::create_dir(&folder).unwrap();
        let e = write_atomic_str(&folder, "x").unwrap_err().to_string();
        assert!(e.contains("is a folder, not a regular file"), "{e}");
        let socket = tmp.path().join("sock");
        let _listener = std::os::unix::net::UnixListener::bind(&socket).unwrap();
        let e = write_atomic_str(&socket, "x").unwrap_err().to_string();
        assert!(e.contains("is a socket"), "{e}");
        assert!(PartialFile::create(&socket).is_err());
        assert!(refuse_existing(&socket, true).is_err());
        assert!(fs::metadata(&socket).unwrap().file_type().is_socket());
        // Through a symbolic link too: the link and the folder stay.
        let link = tmp.path().join("link");
        std::os::unix::fs::symlink(&folder, &link).unwrap();
        let e = write_atomic_str(&link, "x").unwrap_err().to_string();
        assert!(e.contains("link: is a folder"), "{e}");
        assert!(
            fs::symlink_metadata(&link)
                .unwrap()
                .file_type()
                .is_symlink()
        );
        assert_eq!(names(tmp.path()), ["folder", "link", "sock"]);
    }

    /// The rename replaces a symbolic link to a regular file by the new file; the file it
    /// pointed to keeps its content (documented in the module's comment).
    #[cfg(unix)]
    #[test]
    fn a_link_to_a_regular_file_is_replaced_by_the_new_file() {
        let tmp = tempfile::tempdir().unwrap();
        let real = tmp.path().join("real.toml");
        fs::write(&real, "old").unwrap();
        let link = tmp.path().join("link.toml");
        std::os::unix::fs::symlink(&real, &link).unwrap();
        write_atomic_str(&link, "new").unwrap();
        assert!(fs::symlink_metadata(&link).unwrap().is_file());
        assert_eq!(fs::read_to_string(&link).unwrap(), "new");
        assert_eq!(fs::read_to_string(&real).unwrap(), "old");
    }
}

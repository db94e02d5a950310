//! One writer at a time per session: an advisory lock (`flock`) on `SESSION/.lock`.
//!
//! - The workbench window holds it for as long as it has the session open (it may capture at
//!   any moment); a second window on the same session opens it read-only and says who holds it.
//! - A command that writes into a session (`magcal fit SESSION` keeping its fit, any
//!   [`crate::session::Session`] write without a held lock) takes it just around the write.
//! - Someone who finds it held waits up to [`BRIEF_WAIT`] for a brief holder (a command in the
//!   middle of a write) and refuses at once when a window holds it ([`Hold::Session`]); the
//!   refusal names the holder: "held by magcal gui, pid 1234, since 21:40".
//!
//! The file's content only says who holds the lock (program, pid, host, since); the lock is
//! the `flock`, which the OS releases when its holder exits, however it exits. A `.lock` left by
//! a dead process therefore never blocks, and a record naming a window whose process is gone
//! (same host) is not believed. The holder empties the file when it lets go. The file is never
//! removed (removing a lock file races with a newcomer locking it) and never created by a
//! command that only reads.

use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

pub use crate::session_files::LOCK_FILE;

/// How long a writer waits for a brief holder before refusing. A write of the fit index and a
/// bundle takes milliseconds; this covers a slow disk and a handful of commands in a queue.
pub const BRIEF_WAIT: Duration = Duration::from_secs(10);

/// How often a waiting writer tries again.
const POLL: Duration = Duration::from_millis(20);

/// How long the holder means to keep the lock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Hold {
    /// For as long as it has the session open (the workbench window): others refuse at once.
    Session,
    /// Just around one write (a command): others wait for it.
    Write,
}

/// Who holds a session's lock, as its holder recorded it in the lock file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LockHolder {
    /// "magcal gui", "magcal fit", …
    pub program: String,
    pub pid: u32,
    pub host: String,
    /// RFC 3339 time the lock was taken.
    pub since: String,
    pub hold: Hold,
}

impl LockHolder {
    fn me(program: &str, hold: Hold) -> LockHolder {
        LockHolder {
            program: program.to_string(),
            pid: std::process::id(),
            host: host_name(),
            since: chrono::Local::now().to_rfc3339(),
            hold,
        }
    }

    /// "magcal gui, pid 1234, since 21:40" (the host is named when it is not this one; the
    /// date when it is not today).
    pub fn describe(&self) -> String {
        let host = if self.host == host_name() || self.host.is_empty() {
            String::new()
        } else {
            format!(" on {}", self.host)
        };
        format!(
            "{}, pid {}{host}, since {}",
            self.program,
            self.pid,
            since_text(&self.since)
        )
    }

    /// Whether the process that wrote this record may still be running: `false` only when it
    /// is on this host and no process has its pid (then the record is stale).
    fn may_be_alive(&self) -> bool {
        if self.host != host_name() {
            return true;
        }
        let Ok(pid) = libc::pid_t::try_from(self.pid) else {
            return false;
        };
        if pid <= 0 {
            return false;
        }
        // SAFETY: kill with signal 0 sends nothing; it only checks that the pid exists.
        let r = unsafe { libc::kill(pid, 0) };
        r == 0 || io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SessionLockError {
    /// Someone else holds the lock (still, after waiting for a brief holder).
    #[error("{}: in use: {}", dir.display(), held_text(holder.as_ref()))]
    Held {
        dir: PathBuf,
        holder: Option<LockHolder>,
    },
    /// The lock file could not be opened or locked (a read-only folder, …); the OS error is
    /// part of the message, not chained.
    #[error("{}: cannot lock the session: {error}", path.display())]
    Io { path: PathBuf, error: io::Error },
}

impl SessionLockError {
    /// The holder, when the lock is held by someone who said who they are.
    pub fn holder(&self) -> Option<&LockHolder> {
        match self {
            SessionLockError::Held { holder, .. } => holder.as_ref(),
            SessionLockError::Io { .. } => None,
        }
    }
}

fn held_text(holder: Option<&LockHolder>) -> String {
    match holder {
        Some(h) if h.hold == Hold::Session => format!(
            "held by {}, which keeps it while it has the session open; close the session there, \
             then try again",
            h.describe()
        ),
        Some(h) => format!(
            "held by {}, still after {} s; try again once it has finished",
            h.describe(),
            BRIEF_WAIT.as_secs()
        ),
        None => format!(
            "held by another process (it did not record who it is), still after {} s",
            BRIEF_WAIT.as_secs()
        ),
    }
}

/// A held session lock; dropping it lets go (the file is emptied, the `flock` released).
#[derive(Debug)]
pub struct SessionLock {
    file: File,
    dir: PathBuf,
    holder: LockHolder,
}

impl SessionLock {
    /// Takes the lock of the session in `dir` as `program` (for `hold`). While a brief holder
    /// has it, waits up to [`BRIEF_WAIT`], calling `on_wait` once with the holder; a window's
    /// lock ([`Hold::Session`]) is refused at once.
    pub fn acquire(
        dir: &Path,
        program: &str,
        hold: Hold,
        on_wait: &mut dyn FnMut(Option<&LockHolder>),
    ) -> Result<SessionLock, SessionLockError> {
        let path = dir.join(LOCK_FILE);
        let io_err = |error| SessionLockError::Io {
            path: path.clone(),
            error,
        };
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io_err)?;
        let deadline = Instant::now() + BRIEF_WAIT;
        let mut told = false;
        while !try_flock(&file).map_err(io_err)? {
            let holder = Self::holder(dir);
            // A window keeps it: no use waiting. A record of a window whose process is gone
            // is stale (its holder crashed and someone else has just taken the lock).
            let window = holder
                .as_ref()
                .is_some_and(|h| h.hold == Hold::Session && h.may_be_alive());
            if window || Instant::now() >= deadline {
                return Err(SessionLockError::Held {
                    dir: dir.to_path_buf(),
                    holder,
                });
            }
            if !told {
                on_wait(holder.as_ref());
                told = true;
            }
            std::thread::sleep(POLL);
        }
        let holder = LockHolder::me(program, hold);
        let text = toml::to_string(&holder).unwrap_or_default();
        let mut lock = SessionLock {
            file,
            dir: dir.to_path_buf(),
            holder,
        };
        // Only informative: a lock whose record could not be written still locks.
        let _ = lock.record(&text);
        Ok(lock)
    }

    fn record(&mut self, text: &str) -> io::Result<()> {
        self.file.set_len(0)?;
        // One write at offset 0 (the file has no append flag; set_len does not move the
        // cursor, which is at 0: the file was only opened).
        self.file.write_all(text.as_bytes())?;
        self.file.flush()
    }

    /// Who holds the lock of the session in `dir` as recorded in its lock file (`None` when
    /// nobody recorded anything, or the file cannot be read). Reading never creates the file.
    pub fn holder(dir: &Path) -> Option<LockHolder> {
        let text = std::fs::read_to_string(dir.join(LOCK_FILE)).ok()?;
        toml::from_str(&text).ok()
    }

    /// The session folder this lock is on.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// This holder, as recorded.
    pub fn holder_record(&self) -> &LockHolder {
        &self.holder
    }
}

impl Drop for SessionLock {
    fn drop(&mut self) {
        // Emptied while still held, so nobody reads this record after we let go; the flock
        // goes with the file descriptor.
        let _ = self.file.set_len(0);
    }
}

/// `flock(LOCK_EX | LOCK_NB)`: `Ok(true)` when taken, `Ok(false)` when someone else holds it.
fn try_flock(file: &File) -> io::Result<bool> {
    loop {
        // SAFETY: the fd is open for the lifetime of `file`; flock only changes lock state.
        let r = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if r == 0 {
            return Ok(true);
        }
        let e = io::Error::last_os_error();
        match e.raw_os_error() {
            Some(libc::EINTR) => continue,
            Some(code) if code == libc::EWOULDBLOCK || code == libc::EAGAIN => return Ok(false),
            _ => return Err(e),
        }
    }
}

/// This machine's name ("" when it cannot be read).
fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is writable for its whole length; gethostname NUL-terminates within it
    // or truncates (we cut at the first NUL or the end).
    let r = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
    if r != 0 {
        return String::new();
    }
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).into_owned()
}

/// "21:40" today, "2026-12-20 21:40" another day, the text itself if it is not RFC 3339.
fn since_text(since: &str) -> String {
    let Ok(t) = chrono::DateTime::parse_from_rfc3339(since.trim()) else {
        return since.to_string();
    };
    let t = t.with_timezone(&chrono::Local);
    if t.date_naive() == chrono::Local::now().date_naive() {
        t.format("%H:%M").to_string()
    } else {
        t.format("%Y-%m-%d %H:%M").to_string()
    }
}

/// What this process calls itself in a lock record: "magcal fit" for `magcal fit …` (the
/// program's file name and its subcommand), the file name alone otherwise.
pub fn this_program() -> String {
    let mut args = std::env::args();
    let name = args
        .next()
        .and_then(|a| {
            Path::new(&a)
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
        })
        .unwrap_or_else(|| "magcal".into());
    match args.next() {
        Some(sub)
            if !sub.is_empty()
                && sub.len() <= 32
                && sub.chars().all(|c| c.is_ascii_lowercase() || c == '-') =>
        {
            format!("{name} {sub}")
        }
        _ => name,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn no_wait() -> impl FnMut(Option<&LockHolder>) {
        |_| panic!("should not wait")
    }

    #[test]
    fn a_second_taker_is_refused_with_the_window_named_and_the_lock_is_free_once_dropped() {
        let tmp = tempfile::tempdir().unwrap();
        let window =
            SessionLock::acquire(tmp.path(), "magcal gui", Hold::Session, &mut no_wait()).unwrap();
        assert_eq!(
            SessionLock::holder(tmp.path()).as_ref(),
            Some(window.holder_record())
        );
        // Another open file description conflicts even within one process.
        let err = SessionLock::acquire(tmp.path(), "magcal fit", Hold::Write, &mut no_wait())
            .unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains(&format!("held by magcal gui, pid {}", std::process::id())),
            "{text}"
        );
        assert!(text.contains("since "), "{text}");
        assert_eq!(err.holder().map(|h| h.hold), Some(Hold::Session));
        drop(window);
        assert_eq!(
            std::fs::read(tmp.path().join(LOCK_FILE)).unwrap(),
            b"",
            "emptied"
        );
        SessionLock::acquire(tmp.path(), "magcal fit", Hold::Write, &mut no_wait()).unwrap();
    }

    #[test]
    fn a_stale_record_of_a_dead_window_does_not_block() {
        let tmp = tempfile::tempdir().unwrap();
        let mut dead = LockHolder::me("magcal gui", Hold::Session);
        // A pid no process has (above the kernel's pid_max of 2^22).
        dead.pid = 4_000_000_000;
        std::fs::write(tmp.path().join(LOCK_FILE), toml::to_string(&dead).unwrap()).unwrap();
        assert!(!dead.may_be_alive());
        let lock =
            SessionLock::acquire(tmp.path(), "magcal fit", Hold::Write, &mut no_wait()).unwrap();
        assert_eq!(lock.holder_record().program, "magcal fit");
        assert_eq!(
            SessionLock::holder(tmp.path()).unwrap().program,
            "magcal fit"
        );
    }

    #[test]
    fn since_is_the_time_today_and_the_date_otherwise() {
        let now = chrono::Local::now();
        assert_eq!(
            since_text(&now.to_rfc3339()),
            now.format("%H:%M").to_string()
        );
        assert_eq!(
            since_text("2001-02-03T04:05:06+00:00").len(),
            "2001-02-03 04:05".len()
        );
        assert_eq!(since_text("garbled"), "garbled");
    }
}

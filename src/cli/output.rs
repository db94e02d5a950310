//! The commands' standard output, and `-` as an output file.
//!
//! Every line a command prints goes through [`Printer`] (the [`outln!`] and [`out!`] macros),
//! which returns the write's error instead of panicking as `println!` does: a full disk
//! (`> /dev/full`) is an error message and a non-zero exit, a reader that went away
//! (`| head -1`) ends the process as a broken pipe does ([`exit_broken_pipe`]).
//!
//! An `--out FILE` of `-` is standard output ([`write_whole`], [`partial`]); anything else goes
//! through the atomic path, which writes character devices and FIFOs straight through.

use std::fmt;
use std::io::{self, Write};
use std::path::Path;

use magcal_core::atomic_file::{self, PartialFile, WriteError};

/// The output file name that means standard output.
pub const STDOUT: &str = "-";

/// Whether `--out` names standard output.
pub fn is_stdout(path: &Path) -> bool {
    path.as_os_str() == STDOUT
}

/// How messages name an output ("standard output" for `-`).
pub fn describe(path: &Path) -> String {
    if is_stdout(path) {
        "standard output".to_string()
    } else {
        path.display().to_string()
    }
}

/// A write to standard output failed.
#[derive(Debug, thiserror::Error)]
#[error("cannot write to standard output: {0}")]
pub struct StdoutError(pub io::Error);

/// Writes a whole output: to standard output for `-`, else through
/// [`atomic_file::write_atomic`].
pub fn write_whole(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    if is_stdout(path) {
        let mut out = io::stdout().lock();
        out.write_all(bytes)
            .and_then(|()| out.flush())
            .map_err(StdoutError)?;
        return Ok(());
    }
    Ok(atomic_file::write_atomic(path, bytes)?)
}

/// A long output (a recording): standard output for `-`, else a [`PartialFile`].
pub fn partial(path: &Path) -> Result<PartialFile, WriteError> {
    if is_stdout(path) {
        return Ok(PartialFile::straight_through(
            Path::new("standard output"),
            Box::new(io::stdout()),
        ));
    }
    PartialFile::create(path)
}

/// Where a command's summary lines go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Printer {
    Stdout,
    /// Used when standard output carries the command's data (`--out -`).
    Stderr,
}

impl Printer {
    /// Standard output, or standard error when `out` is `-` (the data is on stdout then).
    pub fn beside(out: &Path) -> Printer {
        if is_stdout(out) {
            Printer::Stderr
        } else {
            Printer::Stdout
        }
    }

    /// Writes and flushes (the consumer may be live, and an error shows at once).
    pub fn write(self, args: fmt::Arguments) -> Result<(), StdoutError> {
        match self {
            Printer::Stdout => {
                let mut out = io::stdout().lock();
                out.write_fmt(args)
                    .and_then(|()| out.flush())
                    .map_err(StdoutError)
            }
            Printer::Stderr => {
                // Nowhere left to report a failing stderr.
                let _ = io::stderr().lock().write_fmt(args);
                Ok(())
            }
        }
    }

    /// Writes one line.
    pub fn line(self, args: fmt::Arguments) -> Result<(), StdoutError> {
        self.write(format_args!("{args}\n"))
    }
}

/// `println!` that returns a [`StdoutError`] instead of panicking; `outln!(printer; …)` prints
/// to a given [`Printer`].
macro_rules! outln {
    () => {
        $crate::cli::output::Printer::Stdout.line(format_args!(""))
    };
    ($printer:expr; $($arg:tt)*) => {
        $printer.line(format_args!($($arg)*))
    };
    ($($arg:tt)*) => {
        $crate::cli::output::Printer::Stdout.line(format_args!($($arg)*))
    };
}

/// `print!` that returns a [`StdoutError`] instead of panicking.
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::cli::output::Printer::Stdout.write(format_args!($($arg)*))
    };
}

pub(crate) use {out, outln};

/// Whether the command failed because its standard output was closed by the reader.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|cause| {
        let io = cause
            .downcast_ref::<StdoutError>()
            .map(|s| &s.0)
            .or_else(|| match cause.downcast_ref::<WriteError>() {
                Some(WriteError::Io { error, .. }) => Some(error),
                _ => None,
            })
            .or_else(|| cause.downcast_ref::<io::Error>());
        io.is_some_and(|io| io.kind() == io::ErrorKind::BrokenPipe)
    })
}

/// Ends the process as a broken pipe conventionally does: killed by SIGPIPE (a shell reports
/// 141); exit code 141 where the signal cannot be raised.
pub fn exit_broken_pipe() -> std::process::ExitCode {
    #[cfg(unix)]
    // SAFETY: restoring the default action and raising a signal are plain libc calls.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGPIPE);
        libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut());
        libc::raise(libc::SIGPIPE);
    }
    std::process::ExitCode::from(141)
}

//! Raw logs: the v1 bytes of a session exactly as they arrived, so that a replay of the file
//! reproduces what the session saw (frames, damage and all counters).
//!
//! A raw log grows by appends: flushed at least every [`RawRecorder::FLUSH_INTERVAL`] and
//! synced to disk at least every [`RawRecorder::SYNC_INTERVAL`] and when it is dropped.
//! Error messages carry the OS error text themselves (it is not chained as a source too).
//!
//! A recorder can be paused ([`RawRecorder::set_paused`]): the workbench keeps raw bytes only
//! while capturing, so an idle connection does not grow the log (about 20 KB/s). While paused
//! the last [`RawRecorder::RING_BYTES`] bytes are kept in memory and written when recording
//! resumes, so the log holds what led up to each capture too.

use std::collections::VecDeque;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::acquisition::codec::{self, EncodeError};
use crate::acquisition::frame::Frame;

#[derive(Debug, thiserror::Error)]
pub enum RawLogError {
    #[error("cannot create raw log {path}: {error}")]
    Create {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("cannot write raw log {path}: {error}")]
    Write {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("raw log {path}: {source}")]
    Encode { path: PathBuf, source: EncodeError },
}

/// Appends bytes to a raw log, flushing at least every [`RawRecorder::FLUSH_INTERVAL`] so a
/// crash loses little; dropping it flushes the rest.
pub struct RawRecorder {
    path: PathBuf,
    out: BufWriter<File>,
    bytes: u64,
    last_flush: Instant,
    last_sync: Instant,
    scratch: Vec<u8>,
    /// A regular file is synced; a FIFO or device (`/dev/null`) cannot be (EINVAL).
    syncs: bool,
    /// Paused: bytes go to `ring` (the most recent [`RawRecorder::RING_BYTES`]), not the file.
    paused: bool,
    ring: VecDeque<u8>,
}

impl RawRecorder {
    pub const FLUSH_INTERVAL: Duration = Duration::from_millis(100);
    pub const SYNC_INTERVAL: Duration = Duration::from_secs(1);
    /// Bytes kept while paused: about 3 s of a 32-sensor link at 100 frames/s.
    pub const RING_BYTES: usize = 64 * 1024;

    /// Creates (or truncates) the log at `path`.
    pub fn create(path: &Path) -> Result<RawRecorder, RawLogError> {
        let file = File::create(path).map_err(|error| RawLogError::Create {
            path: path.to_path_buf(),
            error,
        })?;
        let syncs = file.metadata().is_ok_and(|m| m.is_file());
        Ok(RawRecorder {
            syncs,
            paused: false,
            ring: VecDeque::new(),
            path: path.to_path_buf(),
            out: BufWriter::with_capacity(64 * 1024, file),
            bytes: 0,
            last_flush: Instant::now(),
            last_sync: Instant::now(),
            scratch: Vec::new(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn bytes_written(&self) -> u64 {
        self.bytes
    }

    /// Pauses (keep only the last [`RawRecorder::RING_BYTES`] in memory) or resumes (write
    /// what was kept, then everything).
    pub fn set_paused(&mut self, paused: bool) -> Result<(), RawLogError> {
        if self.paused == paused {
            return Ok(());
        }
        self.paused = paused;
        if paused {
            return self.flush();
        }
        let kept: Vec<u8> = std::mem::take(&mut self.ring).into();
        self.write_bytes(&kept)
    }

    pub fn is_paused(&self) -> bool {
        self.paused
    }

    /// Appends bytes as received (to the in-memory ring while paused).
    pub fn write_bytes(&mut self, bytes: &[u8]) -> Result<(), RawLogError> {
        if self.paused {
            let keep = bytes.len().min(Self::RING_BYTES);
            let excess = (self.ring.len() + keep).saturating_sub(Self::RING_BYTES);
            self.ring.drain(..excess);
            self.ring.extend(&bytes[bytes.len() - keep..]);
            return Ok(());
        }
        self.out
            .write_all(bytes)
            .map_err(|error| RawLogError::Write {
                path: self.path.clone(),
                error,
            })?;
        self.bytes += bytes.len() as u64;
        if self.last_flush.elapsed() >= Self::FLUSH_INTERVAL {
            self.flush()?;
        }
        Ok(())
    }

    /// Appends the v1 encoding of a frame (for sources that produce frames, not bytes).
    pub fn write_frame(&mut self, frame: &Frame) -> Result<(), RawLogError> {
        let mut scratch = std::mem::take(&mut self.scratch);
        scratch.clear();
        let encoded = codec::encode_frame(frame, &mut scratch);
        let result = match encoded {
            Ok(()) => self.write_bytes(&scratch),
            Err(source) => Err(RawLogError::Encode {
                path: self.path.clone(),
                source,
            }),
        };
        self.scratch = scratch;
        result
    }

    /// Hands the buffered bytes to the OS, and syncs them to disk if the last sync was
    /// [`RawRecorder::SYNC_INTERVAL`] ago.
    pub fn flush(&mut self) -> Result<(), RawLogError> {
        self.last_flush = Instant::now();
        let write_err = |error| RawLogError::Write {
            path: self.path.clone(),
            error,
        };
        self.out.flush().map_err(write_err)?;
        if self.last_sync.elapsed() >= Self::SYNC_INTERVAL {
            self.sync()?;
        }
        Ok(())
    }

    /// Flushes and forces everything written so far to disk.
    pub fn sync(&mut self) -> Result<(), RawLogError> {
        let write_err = |error| RawLogError::Write {
            path: self.path.clone(),
            error,
        };
        self.out.flush().map_err(write_err)?;
        if self.syncs {
            self.out.get_ref().sync_data().map_err(write_err)?;
        }
        self.last_sync = Instant::now();
        Ok(())
    }
}

impl Drop for RawRecorder {
    fn drop(&mut self) {
        // Errors were reported by the writes that preceded; nothing left to tell anyone.
        let _ = self.out.flush();
        if self.bytes > 0 && self.syncs {
            let _ = self.out.get_ref().sync_data();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::codec::Decoder;

    #[test]
    fn recorded_bytes_and_frames_read_back_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("session.raw");
        let frame = Frame {
            seq: 7,
            device_time_us: 70_000,
            counts: vec![1, 2, 3, 4, 5, 6],
        };
        {
            let mut r = RawRecorder::create(&path).unwrap();
            r.write_bytes(&[0xde, 0xad]).unwrap();
            r.write_frame(&frame).unwrap();
            assert_eq!(r.bytes_written(), 2 + 26);
        }
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..2], &[0xde, 0xad]);
        let mut d = Decoder::new();
        assert_eq!(d.feed_collect(&bytes), vec![frame]);
        assert_eq!(d.stats().discarded_bytes, 2);
    }

    #[test]
    fn paused_keeps_only_the_latest_bytes_and_writes_them_on_resume() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("idle.raw");
        let ring = RawRecorder::RING_BYTES;
        let mut r = RawRecorder::create(&path).unwrap();
        r.set_paused(true).unwrap();
        // Far more than the ring while idle: nothing reaches the file.
        let bytes: Vec<u8> = (0..10 * ring).map(|i| (i % 251) as u8).collect();
        for chunk in bytes.chunks(1000) {
            r.write_bytes(chunk).unwrap();
        }
        r.sync().unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().len(), 0);
        assert_eq!(r.bytes_written(), 0);
        // Resuming writes the last RING_BYTES, then what follows.
        r.set_paused(false).unwrap();
        r.write_bytes(b"after").unwrap();
        drop(r);
        let written = std::fs::read(&path).unwrap();
        assert_eq!(written.len(), ring + 5);
        assert_eq!(&written[..ring], &bytes[bytes.len() - ring..]);
        assert_eq!(&written[ring..], b"after");
    }

    #[test]
    fn creating_in_a_missing_directory_names_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("no/such/dir/x.raw");
        let err = RawRecorder::create(&path).err().unwrap().to_string();
        assert!(err.contains("no/such/dir/x.raw"), "{err}");
    }
}

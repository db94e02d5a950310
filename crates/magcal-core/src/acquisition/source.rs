//! The one interface every frame source implements: serial port, simulator, replay.
//!
//! A source owns a named reader thread that pushes frames into a bounded channel. When the
//! consumer falls behind the source drops frames (and counts them) rather than blocking the
//! reader. Dropping the source stops and joins its thread.

use std::path::PathBuf;

use crossbeam_channel::Receiver;

use crate::acquisition::frame::Frame;
pub use crate::acquisition::link_probe::FIRST_BYTES_MAX;
pub use crate::acquisition::text::DiscardedLines;
use crate::physics::MagnetPose;

/// Capacity of every source's frame channel: 2 s at the firmware's 100 frames/s... with room.
pub const FRAME_CHANNEL_CAPACITY: usize = 1024;

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkState {
    Connecting,
    Streaming,
    /// Connected but no frame for a while (1 s on the serial port).
    Stalled,
    Disconnected,
    /// Something went wrong; the message names what and where.
    Error(String),
    /// A replay reached the end of its recording.
    Finished,
}

impl LinkState {
    /// Whether a capture can start: frames are arriving or about to (a fresh connection).
    pub fn can_capture(&self) -> bool {
        matches!(self, LinkState::Streaming | LinkState::Connecting)
    }
}

/// Counters a source keeps; decoder counters stay zero for sources without a byte stream.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SourceStats {
    pub frames: u64,
    /// Frames dropped because the consumer's channel was full.
    pub dropped_frames: u64,
    pub bytes: u64,
    pub crc_errors: u64,
    pub resyncs: u64,
    pub discarded_bytes: u64,
    /// Frames missing from the sequence numbers.
    pub lost_frames: u64,
    /// Frames per second over the last second or so.
    pub frame_rate_hz: f64,
    pub reconnects: u64,
    /// Good frames dropped because their sequence number had already been seen.
    pub duplicate_frames: u64,
    /// Sync bytes followed by a protocol version other than 1.
    pub version_errors: u64,
    /// Sync and version followed by a sensor count the decoder does not accept.
    pub size_errors: u64,
    /// Of those, whole frames with a right CRC: frames of another array size.
    pub other_size_frames: u64,
    /// The sensor count of the last such frame.
    pub other_size_sensors: Option<usize>,
    /// Sequence numbers that jumped far back: the device restarted.
    pub sequence_restarts: u64,
    /// CPU time the reader thread has used so far, seconds (0 where the OS cannot tell).
    pub reader_cpu_s: f64,
    /// The raw recording in progress, or the last one (how far it got, what stopped it).
    pub raw_log: Option<RawLogStatus>,
    /// Text link: lines that were not frames (the sum of `discarded_by_reason`).
    pub discarded_lines: u64,
    pub discarded_by_reason: DiscardedLines,
    /// Text link in µT: values beyond the fixed-point range, put at the rail.
    pub values_at_rail: u64,
    /// The first bytes of the current connection (at most [`FIRST_BYTES_MAX`]), for the
    /// link probe and the Start screen.
    pub first_bytes: Vec<u8>,
}

/// A raw recording of the bytes a source received ([`SourceRequest::RecordRaw`]).
#[derive(Debug, Clone, PartialEq)]
pub struct RawLogStatus {
    pub path: PathBuf,
    pub bytes: u64,
    /// Still recording; false once stopped (by request, by the source ending, or an error).
    pub recording: bool,
    /// Set when writing failed; the recording stopped there.
    pub error: Option<String>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SourceStatus {
    pub state: LinkState,
    pub stats: SourceStats,
    /// Human-readable description ("simulator seed 1", "/dev/ttyUSB0 @ 921600", …).
    pub description: String,
}

/// What a consumer can ask of a source. Sources ignore requests that do not apply to them.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceRequest {
    /// Simulator only: put the virtual magnet at this nominal pose (with placement error), or
    /// remove it (`None`).
    PlaceMagnet(Option<MagnetPose>),
    /// Simulator only: from now on the magnet is moved by hand (SPEC §5.2) along the smooth
    /// random path through the rig's working volume drawn from `seed`
    /// ([`crate::freehand_path::FreehandPath::random`]), until the next `PlaceMagnet`.
    MoveMagnetFreehand { seed: u64 },
    /// Append every byte received from now on, exactly as it arrived (v1 frames or text
    /// lines, including damage), to this file, replacing it; `None` stops recording. Sources
    /// without a byte stream (the simulator) record the v1 encoding of each frame they
    /// produce. A replay of the file with the same rig's link reproduces the session.
    RecordRaw(Option<PathBuf>),
    /// Pause the raw log (`true`: keep only the latest bytes in memory, write nothing) or
    /// resume it (`false`: write what was kept, then everything). Applies to the raw log in
    /// progress and to later ones; a source starts unpaused.
    PauseRawLog(bool),
}

pub trait FrameSource: Send {
    /// The channel frames arrive on.
    fn frames(&self) -> &Receiver<Frame>;
    /// Current state and counters.
    fn status(&self) -> SourceStatus;
    /// Ask something of the source; returns immediately.
    fn request(&self, request: SourceRequest);
    /// Number of sensors per frame this source delivers.
    fn sensor_count(&self) -> usize;
}

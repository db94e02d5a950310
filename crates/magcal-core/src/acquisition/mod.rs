//! Acquisition: frames from the array's serial link (v1 frames or text lines, as the rig's
//! `[link]` says), the simulator or a recording, all behind one [`source::FrameSource`]
//! interface.

pub mod capture;
pub mod codec;
pub mod device;
pub mod frame;
pub mod link_decoder;
pub mod link_probe;
pub mod raw;
pub mod replay;
pub mod serial;
pub mod simulated;
pub mod source;
pub mod text;
mod worker;

pub use worker::thread_cpu_time_s;

/// Why a source could not be started.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("cannot start the {name} thread: {source}")]
    Spawn {
        name: String,
        source: std::io::Error,
    },
    #[error("cannot open recording {path}: {source}")]
    Open {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("recording {path}: {message}")]
    Content {
        path: std::path::PathBuf,
        message: String,
    },
    #[error("invalid source settings: {0}")]
    Config(String),
}

//! magcal-core: the GUI-free core of magcal, usable on its own by tracking software (load a
//! calibration bundle, locate the magnet) and by the magcal command line and workbench.
//!
//! One concept per module; see `docs/ARCHITECTURE.md`.

pub mod acquisition;
pub mod atomic_file;
pub mod bundle;
pub mod calibration;
pub mod capture_check;
pub mod captures;
pub mod change_check;
pub mod csv_line;
pub mod display_unit;
pub mod drift;
pub mod estimated_noise;
pub mod evaluation;
pub mod exclusions;
pub mod fit_choice;
pub mod fit_history;
pub mod freehand;
pub mod freehand_path;
pub mod health;
pub mod holder;
pub mod localization;
pub mod locating_array;
pub mod magnet;
pub mod memory;
pub mod model;
pub mod physics;
pub mod protocol;
pub mod reach;
pub mod rig;
pub mod session;
pub mod session_files;
pub mod session_lock;
pub mod simulator;
pub mod stats;
pub mod toml_error;
pub mod tracking;
pub mod volume;

//! magcal: calibration workbench for the magnetometer array of a magnetic capsule tracker.
//!
//! The core (everything but `gui`) never touches the GUI toolkit; see `docs/ARCHITECTURE.md`.

pub mod acquisition;
pub mod bundle;
pub mod calibration;
pub mod captures;
pub mod cli;
pub mod evaluation;
pub mod gui;
pub mod health;
pub mod localization;
pub mod model;
pub mod physics;
pub mod protocol;
pub mod rig;
pub mod session;
pub mod simulator;

//! magcal: calibration workbench for the magnetometer array of a magnetic capsule tracker.
//!
//! This crate is the command line (`cli`) and the workbench (`gui`). Everything they share
//! with tracking software lives in the GUI-free `magcal-core` crate; its modules are
//! re-exported here so `magcal::rig`, `magcal::session`, … name the same items.
//! See `docs/ARCHITECTURE.md`.

pub use magcal_core::{
    acquisition, atomic_file, bundle, calibration, capture_check, captures, evaluation, fit_choice,
    fit_history, health, localization, model, physics, protocol, rig, session, session_lock,
    simulator, tracking, volume,
};

pub mod cli;
pub mod gui;
pub mod report;

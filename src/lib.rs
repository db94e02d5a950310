//! magcal: the command line of the calibration workbench for the magnetometer array of a
//! magnetic capsule tracker.
//!
//! The command line (`cli`) is a library too, so its parsing can be tested beside it; the
//! binary (`main.rs`) only calls [`cli::main`]. What it shares with tracking software is the
//! GUI-free `magcal-core` crate, named as `magcal_core::…`; the report is `magcal-report` and
//! the workbench window `magcal-gui`, linked only with the default `gui` feature. See
//! `docs/ARCHITECTURE.md`.

pub mod cli;

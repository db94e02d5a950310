//! The magcal core as the Python module `magcal` (pyo3, abi3 for CPython ≥ 3.9): tracking
//! software loads a calibration bundle and locates or tracks the magnet with the core's own
//! code, so a fix from Python is the fix `magcal locate` and `magcal track` make.
//!
//! Conventions at this edge (SPEC §9, §10): counts are numpy `float64` arrays in the data's
//! order, sensor 1 first (x, y, z per sensor, as a frame and a captures CSV carry them),
//! matched to the bundle's sensors by id; positions are metres, directions unit vectors, in
//! world axes. Every error of the core is raised as [`MagcalError`] carrying the core's
//! message; arrays of the wrong shape raise `ValueError`.
//!
//! One concept per file: `bundle.rs` (a bundle, its fixes and the batch), `tracker.rs` (live
//! tracking), `frames.rs` (wire frames), `rig.rs` (rigs), `session.rs` (sessions read-only,
//! the simulator).

use pyo3::prelude::*;

mod arrays;
mod bundle;
mod frames;
mod rig;
mod session;
mod tracker;

pyo3::create_exception!(
    magcal,
    MagcalError,
    pyo3::exceptions::PyException,
    "An error of the magcal core; its message is the core's (it names the file, row, field or sensor)."
);

/// A core error as a Python exception, with the core's message.
pub(crate) fn core_error(e: impl std::fmt::Display) -> PyErr {
    MagcalError::new_err(e.to_string())
}

#[pymodule]
fn magcal(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("MagcalError", m.py().get_type::<MagcalError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("TRACK_CSV_HEADER", magcal_core::tracking::CSV_HEADER)?;
    m.add_class::<bundle::Bundle>()?;
    m.add_class::<bundle::Fix>()?;
    m.add_class::<bundle::Fixes>()?;
    m.add_class::<tracker::Tracker>()?;
    m.add_class::<tracker::TrackFix>()?;
    m.add_class::<frames::Frame>()?;
    m.add_class::<frames::FrameDecoder>()?;
    m.add_class::<rig::Rig>()?;
    m.add_class::<session::Session>()?;
    m.add_class::<session::Captures>()?;
    m.add_function(wrap_pyfunction!(session::simulate, m)?)?;
    Ok(())
}

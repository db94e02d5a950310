//! `magcal.Rig`: an array as mounted, loaded and checked by the core; the bundle, the frame
//! codec and the simulator take it.

use std::path::PathBuf;

use numpy::PyArray2;
use pyo3::prelude::*;

use crate::arrays::array2;
use crate::core_error;

/// An array as mounted: sensors, readout, link, magnet (SPEC §2).
#[pyclass(module = "magcal", frozen)]
pub struct Rig {
    pub(crate) rig: magcal_core::rig::Rig,
}

#[pymethods]
impl Rig {
    /// Loads and validates a rig file; `"default"` is the built-in rig.
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Rig> {
        let rig = magcal_core::rig::Rig::load_or_default(Some(&path)).map_err(core_error)?;
        Ok(Rig { rig })
    }

    /// The built-in rig.
    #[staticmethod]
    fn default() -> Rig {
        Rig {
            rig: magcal_core::rig::Rig::default_rig(),
        }
    }

    #[getter]
    fn name(&self) -> &str {
        &self.rig.name
    }

    #[getter]
    fn sensor_ids(&self) -> Vec<u32> {
        self.rig.sensor_ids()
    }

    #[getter]
    fn sensor_count(&self) -> usize {
        self.rig.sensor_count()
    }

    /// Nominal sensor positions (m, world axes), one row per sensor in the rig's order.
    #[getter]
    fn sensor_positions_m<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let values = self
            .rig
            .sensors
            .iter()
            .flat_map(|s| s.position_m.iter().copied())
            .collect();
        array2(py, self.rig.sensor_count(), 3, values)
    }

    /// The rig's `[link]` baud rate.
    #[getter]
    fn baud(&self) -> u32 {
        self.rig.link.baud
    }

    /// The rig as TOML.
    fn to_toml(&self) -> String {
        self.rig.to_toml_string()
    }

    fn __repr__(&self) -> String {
        format!(
            "Rig({:?}, {} sensors)",
            self.rig.name,
            self.rig.sensor_count()
        )
    }
}

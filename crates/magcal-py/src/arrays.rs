//! numpy in and out: shapes checked with messages that say what was expected, and the
//! reordering between the data's channels (sensor 1 first) and the model's.

use nalgebra::Vector3;
use numpy::ndarray::Array2;
use numpy::{AllowTypeChange, IntoPyArray, PyArray1, PyArray2, PyArrayLike1, PyArrayLike2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

pub(crate) type Counts1<'py> = PyArrayLike1<'py, f64, AllowTypeChange>;
pub(crate) type Counts2<'py> = PyArrayLike2<'py, f64, AllowTypeChange>;

/// A 1-D array of `expected` numbers, named `what` in the error.
pub(crate) fn vector(a: &Counts1<'_>, expected: usize, what: &str) -> PyResult<Vec<f64>> {
    let view = a.as_array();
    if view.len() != expected {
        return Err(PyValueError::new_err(format!(
            "{what}: {} values, expected {expected}",
            view.len()
        )));
    }
    Ok(view.iter().copied().collect())
}

pub(crate) fn vector3(a: &Counts1<'_>, what: &str) -> PyResult<Vector3<f64>> {
    let v = vector(a, 3, what)?;
    Ok(Vector3::new(v[0], v[1], v[2]))
}

/// A 2-D array of `columns` columns, row-major, with its row count.
pub(crate) fn matrix(a: &Counts2<'_>, columns: usize, what: &str) -> PyResult<(usize, Vec<f64>)> {
    let view = a.as_array();
    let (rows, cols) = view.dim();
    if cols != columns {
        return Err(PyValueError::new_err(format!(
            "{what}: shape ({rows}, {cols}), expected (N, {columns}): one row per frame, \
             3 counts per sensor"
        )));
    }
    Ok((rows, view.iter().copied().collect()))
}

pub(crate) fn array1<'py>(py: Python<'py>, v: Vec<f64>) -> Bound<'py, PyArray1<f64>> {
    v.into_pyarray(py)
}

pub(crate) fn array3<'py>(py: Python<'py>, v: &Vector3<f64>) -> Bound<'py, PyArray1<f64>> {
    vec![v.x, v.y, v.z].into_pyarray(py)
}

/// `rows` × `columns` from row-major values.
pub(crate) fn array2<'py>(
    py: Python<'py>,
    rows: usize,
    columns: usize,
    values: Vec<f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    Array2::from_shape_vec((rows, columns), values)
        .map(|a| a.into_pyarray(py))
        .map_err(|e| PyValueError::new_err(e.to_string()))
}

/// Model channel `c` reads data channel `map[c]` ([`magcal_core::localization::channel_map_by_id`]).
#[derive(Debug, Clone)]
pub(crate) struct ChannelMap {
    pub map: Vec<usize>,
}

impl ChannelMap {
    /// Data (sensor 1 first) → model order.
    pub fn to_model(&self, data: &[f64]) -> Vec<f64> {
        self.map.iter().map(|&c| data[c]).collect()
    }

    /// Model → data order.
    pub fn to_data(&self, model: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; model.len()];
        for (c, &d) in self.map.iter().enumerate() {
            out[d] = model[c];
        }
        out
    }

    /// A model channel's index in the data.
    pub fn data_channel(&self, model_channel: usize) -> usize {
        self.map[model_channel]
    }
}

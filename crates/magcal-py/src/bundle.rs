//! `magcal.Bundle`: a calibration bundle loaded and checked by the core, located with the
//! core's locator exactly as `magcal locate` makes it
//! ([`magcal_core::locating_array::LocatingArray`]); `Fix` and the batch's `Fixes`.

use std::path::PathBuf;
use std::sync::Mutex;

use magcal_core::bundle::CalibrationBundle;
use magcal_core::localization::{self, RawLocator};
use magcal_core::locating_array::LocatingArray;
use magcal_core::physics::MagnetPose;
use numpy::{PyArray1, PyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::arrays::{
    ChannelMap, Counts1, Counts2, array1, array2, array3, matrix, vector, vector3,
};
use crate::core_error;
use crate::rig::Rig;

/// A calibration bundle: the calibrated array that tracking software locates with.
#[pyclass(module = "magcal", frozen)]
pub struct Bundle {
    pub(crate) bundle: CalibrationBundle,
    pub(crate) array: LocatingArray,
    /// The data's channels matched to the bundle's sensors by id; why not, when they cannot be.
    pub(crate) map: Result<ChannelMap, String>,
    /// Built once (its cold-start grid is the expensive part); taken only with the GIL
    /// released, so a thread waiting for it never holds the GIL its holder needs back.
    locator: Mutex<RawLocator>,
    origin: String,
}

impl Bundle {
    pub(crate) fn from_core(
        bundle: CalibrationBundle,
        rig: Option<&magcal_core::rig::Rig>,
        origin: String,
    ) -> PyResult<Bundle> {
        let array = LocatingArray::from_bundle(&bundle, rig, &origin).map_err(core_error)?;
        let locator = array.locator().map_err(core_error)?;
        let map = localization::channel_map_by_id(&array.model, array.model.sensors.len())
            .map(|map| ChannelMap { map })
            .map_err(|e| format!("{origin}: {e}"));
        Ok(Bundle {
            bundle,
            array,
            map,
            locator: Mutex::new(locator),
            origin,
        })
    }

    pub(crate) fn channel_map(&self) -> PyResult<&ChannelMap> {
        self.map.as_ref().map_err(core_error)
    }

    pub(crate) fn channel_count(&self) -> usize {
        self.array.model.channel_count()
    }

    /// Raw counts of one frame (data order) as the model's, checked.
    fn model_counts(&self, counts: &Counts1<'_>, what: &str) -> PyResult<Vec<f64>> {
        let map = self.channel_map()?;
        Ok(map.to_model(&vector(counts, self.channel_count(), what)?))
    }

    /// The offsets to subtract: given (data order) or the bundle's.
    fn offsets(&self, offsets: Option<&Counts1<'_>>) -> PyResult<Vec<f64>> {
        match offsets {
            Some(o) => self.model_counts(o, "offsets"),
            None => Ok(self.array.offsets_counts()),
        }
    }
}

/// A warm start: a `Fix`, or a `(position_m, direction)` pair.
fn start_pose(start: &Bound<'_, PyAny>) -> PyResult<MagnetPose> {
    if let Ok(fix) = start.cast::<Fix>() {
        return Ok(fix.get().fix.pose);
    }
    let (position, direction): (Counts1<'_>, Counts1<'_>) = start.extract().map_err(|_| {
        PyValueError::new_err("start: a Fix or a (position_m, direction) pair of 3-vectors")
    })?;
    Ok(MagnetPose::new(
        vector3(&position, "start position_m")?,
        vector3(&direction, "start direction")?,
    ))
}

#[pymethods]
impl Bundle {
    /// Loads and validates a bundle (SPEC §12). With `rig`, the bundle must be that rig's
    /// (its readout's rails then mark clipped readings); without, the built-in rig's when the
    /// bundle names it or its sensors are the built-in rig's — as `magcal locate --bundle`.
    #[staticmethod]
    #[pyo3(signature = (path, rig=None))]
    fn load(path: PathBuf, rig: Option<&Rig>) -> PyResult<Bundle> {
        let bundle = CalibrationBundle::load(&path).map_err(core_error)?;
        Bundle::from_core(bundle, rig.map(|r| &r.rig), path.display().to_string())
    }

    /// A bundle from its TOML text; `origin` names it in errors.
    #[staticmethod]
    #[pyo3(signature = (text, origin="<string>", rig=None))]
    fn from_toml(text: &str, origin: &str, rig: Option<&Rig>) -> PyResult<Bundle> {
        let bundle = CalibrationBundle::from_toml_str(text, origin).map_err(core_error)?;
        Bundle::from_core(bundle, rig.map(|r| &r.rig), origin.to_string())
    }

    /// The bundle as TOML (what `load` reads back).
    fn to_toml(&self) -> String {
        self.bundle.to_toml_string()
    }

    /// Where the bundle came from (a path, or `from_toml`'s origin).
    #[getter]
    fn origin(&self) -> &str {
        &self.origin
    }

    #[getter]
    fn rig_name(&self) -> &str {
        &self.bundle.rig_name
    }

    /// The calibration method (`joint`, `paper`, `bundle`).
    #[getter]
    fn method(&self) -> &str {
        &self.bundle.method
    }

    #[getter]
    fn moment_am2(&self) -> f64 {
        self.bundle.moment_am2
    }

    /// Sensor ids in the bundle's order.
    #[getter]
    fn sensor_ids(&self) -> Vec<u32> {
        self.bundle.sensor_ids()
    }

    #[getter]
    fn sensor_count(&self) -> usize {
        self.bundle.sensors.len()
    }

    /// Counts per frame: 3 per sensor.
    #[getter(channel_count)]
    fn py_channel_count(&self) -> usize {
        self.channel_count()
    }

    /// Whether the rails of the readout are known (a rig matched): readings at them are then
    /// left out of every fix.
    #[getter]
    fn rails_known(&self) -> bool {
        self.array.readout.is_some()
    }

    /// The working volume a cold start searches, described.
    #[getter]
    fn working_volume(&self) -> String {
        self.array.volume.describe()
    }

    /// The bundle's offsets per channel (data order): what `locate` subtracts by default.
    #[getter]
    fn offsets_counts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let map = self.channel_map()?;
        Ok(array1(py, map.to_data(&self.array.offsets_counts())))
    }

    /// Noise per channel (data order), or `None` when the bundle has none.
    #[getter]
    fn noise_counts<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray1<f64>>>> {
        let map = self.channel_map()?;
        Ok(self
            .array
            .channel_noise_counts
            .as_ref()
            .map(|n| array1(py, map.to_data(n))))
    }

    /// Channels (data order) the model leaves out: excluded, or of unfitted sensors.
    #[getter]
    fn excluded_channels(&self) -> PyResult<Vec<usize>> {
        let map = self.channel_map()?;
        let mut out: Vec<usize> = self
            .array
            .model
            .excluded_channels
            .iter()
            .map(|&c| map.data_channel(c))
            .collect();
        out.sort_unstable();
        out.dedup();
        Ok(out)
    }

    /// The raw counts per channel (data order) the bundle predicts with the magnet at
    /// `position_m` pointing along `direction`: offsets plus gain times field; with
    /// `include_offsets=False`, the magnet's signal alone.
    #[pyo3(signature = (position_m, direction, include_offsets=true))]
    fn field<'py>(
        &self,
        py: Python<'py>,
        position_m: Counts1<'py>,
        direction: Counts1<'py>,
        include_offsets: bool,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let direction = vector3(&direction, "direction")?;
        if !(direction.norm() > 0.0 && direction.iter().all(|v| v.is_finite())) {
            return Err(PyValueError::new_err(
                "direction: a finite vector of non-zero length",
            ));
        }
        let pose = MagnetPose::new(vector3(&position_m, "position_m")?, direction);
        let model = &self.array.model;
        let counts = if include_offsets {
            model.predict_raw_counts(Some(&pose))
        } else {
            model.predict_signal_counts(&pose)
        };
        Ok(array1(py, self.channel_map()?.to_data(&counts)))
    }

    /// Locates the magnet in one frame's raw counts (data order), minus `offsets` (data
    /// order; default: the bundle's). Cold (a grid search of the working volume) unless
    /// `start` gives a pose to refine from: a `Fix` or `(position_m, direction)`.
    #[pyo3(signature = (counts, start=None, offsets=None))]
    fn locate(
        &self,
        py: Python<'_>,
        counts: Counts1<'_>,
        start: Option<&Bound<'_, PyAny>>,
        offsets: Option<Counts1<'_>>,
    ) -> PyResult<Fix> {
        let raw = self.model_counts(&counts, "counts")?;
        let offsets = self.offsets(offsets.as_ref())?;
        let guess = start.map(start_pose).transpose()?;
        let map = self.channel_map()?;
        let located = py.detach(|| {
            let mut locator = self.locator.lock().unwrap_or_else(|e| e.into_inner());
            locator.locate(&raw, &offsets, guess.as_ref())
        });
        let located = located.map_err(core_error)?;
        Ok(Fix::new(located, map))
    }

    /// Locates every row of `counts` (shape (N, channels), data order) with the GIL released,
    /// as `magcal locate` does row by row: each row cold, or with `warm=True` from the last
    /// converged fix. `offsets`: one row for all (channels,) or one per row (N, channels);
    /// default the bundle's. A row that cannot be located (a non-finite count, too few
    /// sensors left) raises, naming the row.
    #[pyo3(signature = (counts, offsets=None, warm=false))]
    fn locate_many(
        &self,
        py: Python<'_>,
        counts: Counts2<'_>,
        offsets: Option<&Bound<'_, PyAny>>,
        warm: bool,
    ) -> PyResult<Fixes> {
        let channels = self.channel_count();
        let map = self.channel_map()?.clone();
        let (rows, data) = matrix(&counts, channels, "counts")?;
        // Per-row offsets (model order), or one set for all.
        let offsets: Vec<Vec<f64>> = match offsets {
            None => vec![self.array.offsets_counts()],
            Some(o) => match o.extract::<Counts1<'_>>() {
                Ok(one) => vec![self.model_counts(&one, "offsets")?],
                _ => {
                    let per_row: Counts2<'_> = o.extract()?;
                    let (n, values) = matrix(&per_row, channels, "offsets")?;
                    if n != rows {
                        return Err(PyValueError::new_err(format!(
                            "offsets: {n} rows for {rows} rows of counts"
                        )));
                    }
                    values.chunks(channels).map(|r| map.to_model(r)).collect()
                }
            },
        };
        let result = py.detach(|| {
            let mut locator = self.locator.lock().unwrap_or_else(|e| e.into_inner());
            let mut batch = Batch::with_capacity(rows);
            let mut previous: Option<MagnetPose> = None;
            for (i, row) in data.chunks(channels).enumerate() {
                let raw = map.to_model(row);
                let offsets = &offsets[if offsets.len() == 1 { 0 } else { i }];
                let guess = if warm { previous.as_ref() } else { None };
                let located = locator
                    .locate(&raw, offsets, guess)
                    .map_err(|e| format!("row {i}: {e}"))?;
                if located.fix.converged {
                    previous = Some(located.fix.pose);
                }
                batch.push(&located);
            }
            Ok::<Batch, String>(batch)
        });
        let batch = result.map_err(core_error)?;
        batch.into_fixes(py)
    }

    fn __repr__(&self) -> String {
        format!(
            "Bundle({:?}, rig {:?}, {} sensors, method {})",
            self.origin,
            self.bundle.rig_name,
            self.bundle.sensors.len(),
            self.bundle.method
        )
    }
}

/// One fix: where the magnet is, its direction, and how well that is known.
#[pyclass(module = "magcal", frozen)]
pub struct Fix {
    pub(crate) fix: localization::Fix,
    clipped_channels: Vec<usize>,
}

impl Fix {
    pub(crate) fn new(located: localization::RawFix, map: &ChannelMap) -> Fix {
        let mut clipped: Vec<usize> = located
            .clipped_channels
            .iter()
            .map(|&c| map.data_channel(c))
            .collect();
        clipped.sort_unstable();
        Fix {
            fix: located.fix,
            clipped_channels: clipped,
        }
    }
}

#[pymethods]
impl Fix {
    /// The magnet's centre (m, world axes).
    #[getter]
    fn position_m<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        array3(py, &self.fix.pose.position_m)
    }

    /// The moment's unit direction (world axes).
    #[getter]
    fn direction<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        array3(py, &self.fix.pose.direction)
    }

    /// 1-σ of x, y, z (m); infinite when the pose is not observable.
    #[getter]
    fn sigma_position_m<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        array3(py, &self.fix.sigma_position_m)
    }

    /// 1-σ of the direction's angle (rad).
    #[getter]
    fn sigma_direction_rad(&self) -> f64 {
        self.fix.sigma_direction_rad
    }

    /// RMS of model − measured over the channels fitted (counts).
    #[getter]
    fn residual_rms_counts(&self) -> f64 {
        self.fix.residual_rms_counts
    }

    /// Whether the fit converged and the model explains the frame.
    #[getter]
    fn converged(&self) -> bool {
        self.fix.converged
    }

    /// Channels fitted.
    #[getter]
    fn channels_used(&self) -> usize {
        self.fix.channels_used
    }

    /// LM iterations of the refinement.
    #[getter]
    fn iterations(&self) -> usize {
        self.fix.iterations
    }

    /// Channels (data order) left out because their reading lay at a rail.
    #[getter]
    fn clipped_channels(&self) -> Vec<usize> {
        self.clipped_channels.clone()
    }

    /// The uniform background fitted with the fix (T), when the tracker estimates it.
    #[getter]
    fn background_t<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        self.fix.background_t.as_ref().map(|b| array3(py, b))
    }

    fn __repr__(&self) -> String {
        let p = &self.fix.pose.position_m;
        let h = &self.fix.pose.direction;
        format!(
            "Fix(position_m=[{:.6}, {:.6}, {:.6}], direction=[{:.4}, {:.4}, {:.4}], \
             residual_rms_counts={:.3}, converged={})",
            p.x,
            p.y,
            p.z,
            h.x,
            h.y,
            h.z,
            self.fix.residual_rms_counts,
            if self.fix.converged { "True" } else { "False" }
        )
    }
}

/// The fixes of a batch, gathered without the GIL.
struct Batch {
    position_m: Vec<f64>,
    direction: Vec<f64>,
    sigma_position_m: Vec<f64>,
    sigma_direction_rad: Vec<f64>,
    residual_rms_counts: Vec<f64>,
    converged: Vec<bool>,
    clipped: Vec<usize>,
}

impl Batch {
    fn with_capacity(rows: usize) -> Batch {
        Batch {
            position_m: Vec::with_capacity(3 * rows),
            direction: Vec::with_capacity(3 * rows),
            sigma_position_m: Vec::with_capacity(3 * rows),
            sigma_direction_rad: Vec::with_capacity(rows),
            residual_rms_counts: Vec::with_capacity(rows),
            converged: Vec::with_capacity(rows),
            clipped: Vec::with_capacity(rows),
        }
    }

    fn push(&mut self, located: &localization::RawFix) {
        let f = &located.fix;
        self.position_m.extend(f.pose.position_m.iter());
        self.direction.extend(f.pose.direction.iter());
        self.sigma_position_m.extend(f.sigma_position_m.iter());
        self.sigma_direction_rad.push(f.sigma_direction_rad);
        self.residual_rms_counts.push(f.residual_rms_counts);
        self.converged.push(f.converged);
        self.clipped.push(located.clipped_channels.len());
    }

    fn into_fixes(self, py: Python<'_>) -> PyResult<Fixes> {
        let rows = self.converged.len();
        Ok(Fixes {
            position_m: array2(py, rows, 3, self.position_m)?.unbind(),
            direction: array2(py, rows, 3, self.direction)?.unbind(),
            sigma_position_m: array2(py, rows, 3, self.sigma_position_m)?.unbind(),
            sigma_direction_rad: array1(py, self.sigma_direction_rad).unbind(),
            residual_rms_counts: array1(py, self.residual_rms_counts).unbind(),
            converged: numpy::IntoPyArray::into_pyarray(self.converged, py).unbind(),
            clipped_channel_count: numpy::IntoPyArray::into_pyarray(self.clipped, py).unbind(),
        })
    }
}

/// The fixes of `Bundle.locate_many`, one row per row of counts, as numpy arrays.
#[pyclass(module = "magcal", frozen)]
pub struct Fixes {
    position_m: Py<PyArray2<f64>>,
    direction: Py<PyArray2<f64>>,
    sigma_position_m: Py<PyArray2<f64>>,
    sigma_direction_rad: Py<PyArray1<f64>>,
    residual_rms_counts: Py<PyArray1<f64>>,
    converged: Py<PyArray1<bool>>,
    clipped_channel_count: Py<PyArray1<usize>>,
}

#[pymethods]
impl Fixes {
    /// (N, 3), m.
    #[getter]
    fn position_m<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.position_m.bind(py).clone()
    }

    /// (N, 3) unit vectors.
    #[getter]
    fn direction<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.direction.bind(py).clone()
    }

    /// (N, 3), m.
    #[getter]
    fn sigma_position_m<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.sigma_position_m.bind(py).clone()
    }

    /// (N,), rad.
    #[getter]
    fn sigma_direction_rad<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.sigma_direction_rad.bind(py).clone()
    }

    /// (N,), counts.
    #[getter]
    fn residual_rms_counts<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.residual_rms_counts.bind(py).clone()
    }

    /// (N,) bool.
    #[getter]
    fn converged<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        self.converged.bind(py).clone()
    }

    /// (N,): channels left out of each fix at a rail.
    #[getter]
    fn clipped_channel_count<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<usize>> {
        self.clipped_channel_count.bind(py).clone()
    }

    fn __len__(&self, py: Python<'_>) -> usize {
        numpy::PyUntypedArrayMethods::len(self.converged.bind(py))
    }

    fn __repr__(&self, py: Python<'_>) -> String {
        format!("Fixes({} rows)", self.__len__(py))
    }
}

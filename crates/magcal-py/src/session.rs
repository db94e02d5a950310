//! `magcal.Session` (read-only: opening never writes, SPEC §13) with its captures as numpy
//! arrays, fits and exclusions, and `magcal.simulate` for tests.

use std::path::PathBuf;

use magcal_core::captures::CaptureSet;
use magcal_core::protocol::Protocol;
use magcal_core::session::{Session as CoreSession, SessionMeta};
use magcal_core::simulator::SimConfig;
use numpy::{IntoPyArray, PyArray1, PyArray2};
use pyo3::prelude::*;

use crate::arrays::{array1, array2};
use crate::bundle::Bundle;
use crate::core_error;
use crate::rig::Rig;

/// Captures as arrays, one row per capture, channels in SPEC order (sensor 1 first).
#[pyclass(module = "magcal", frozen)]
pub struct Captures {
    set: CaptureSet,
}

impl Captures {
    fn rows(&self) -> usize {
        self.set.captures.len()
    }

    fn channels(&self) -> usize {
        3 * self.set.sensor_count
    }

    /// One value per channel per row; NaN where a row has none.
    fn per_channel<'py>(
        &self,
        py: Python<'py>,
        value: impl Fn(&magcal_core::captures::Capture) -> Option<&[f64]>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let channels = self.channels();
        let mut values = Vec::with_capacity(self.rows() * channels);
        for c in &self.set.captures {
            match value(c) {
                Some(v) if v.len() == channels => values.extend_from_slice(v),
                _ => values.extend(std::iter::repeat_n(f64::NAN, channels)),
            }
        }
        array2(py, self.rows(), channels, values)
    }

    fn pose_part<'py>(
        &self,
        py: Python<'py>,
        part: impl Fn(&magcal_core::physics::MagnetPose) -> nalgebra::Vector3<f64>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let values = self
            .set
            .captures
            .iter()
            .flat_map(|c| {
                c.pose
                    .as_ref()
                    .map_or([f64::NAN; 3], |p| part(p).into())
                    .into_iter()
            })
            .collect();
        array2(py, self.rows(), 3, values)
    }
}

#[pymethods]
impl Captures {
    /// Mean raw counts, (N, channels).
    #[getter]
    fn mean_counts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        self.per_channel(py, |c| Some(&c.mean_counts))
    }

    /// Spread of the counts over each capture's frames, (N, channels); NaN when not recorded.
    #[getter]
    fn std_counts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        self.per_channel(py, |c| c.std_counts.as_deref())
    }

    /// `"baseline"`, `"pose"` or `"test"` per row.
    #[getter]
    fn kinds(&self) -> Vec<&'static str> {
        self.set.captures.iter().map(|c| c.kind.as_str()).collect()
    }

    /// The magnet's nominal position (m), (N, 3); NaN for a baseline.
    #[getter]
    fn position_m<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        self.pose_part(py, |p| p.position_m)
    }

    /// The magnet's nominal direction, (N, 3); NaN for a baseline.
    #[getter]
    fn direction<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        self.pose_part(py, |p| p.direction)
    }

    /// Frames averaged per row.
    #[getter]
    fn n_frames<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<u32>> {
        let v: Vec<u32> = self.set.captures.iter().map(|c| c.n_frames).collect();
        v.into_pyarray(py)
    }

    /// When each capture ended (s from the session's start); NaN when not recorded.
    #[getter]
    fn t_s<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        array1(
            py,
            self.set
                .captures
                .iter()
                .map(|c| c.t_s.unwrap_or(f64::NAN))
                .collect(),
        )
    }

    #[getter]
    fn sensor_count(&self) -> usize {
        self.set.sensor_count
    }

    fn __len__(&self) -> usize {
        self.rows()
    }
}

/// Serialisable core data as Python objects (through JSON: dicts, lists, numbers).
fn to_python<'py>(py: Python<'py>, value: &impl serde::Serialize) -> PyResult<Bound<'py, PyAny>> {
    let text = serde_json::to_string(value).map_err(core_error)?;
    py.import("json")?.call_method1("loads", (text,))
}

/// A calibration session folder, opened read-only: nothing is written, not even its lock.
#[pyclass(module = "magcal", frozen)]
pub struct Session {
    session: CoreSession,
}

#[pymethods]
impl Session {
    /// Opens the session in `dir`; problems that lose nothing are in `warnings`.
    #[staticmethod]
    fn open(dir: PathBuf) -> PyResult<Session> {
        let session = CoreSession::open(&dir).map_err(core_error)?;
        Ok(Session { session })
    }

    #[getter]
    fn dir(&self) -> PathBuf {
        self.session.dir().to_path_buf()
    }

    #[getter]
    fn name(&self) -> &str {
        &self.session.meta.name
    }

    /// The session's copy of its rig.
    #[getter]
    fn rig(&self) -> Rig {
        Rig {
            rig: self.session.rig.clone(),
        }
    }

    /// What opening found (a torn last line, a damaged fit index, …).
    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.session.warnings.clone()
    }

    /// The captures that count: each protocol step's latest (a redo supersedes), and the
    /// held-out tests.
    #[getter]
    fn captures(&self) -> Captures {
        Captures {
            set: self.session.effective_captures(),
        }
    }

    /// Every row of `captures.csv`, in file order (superseded redos included).
    #[getter]
    fn all_rows(&self) -> Captures {
        Captures {
            set: self.session.all_rows().clone(),
        }
    }

    /// What the operator left out of the fits (`exclusions.toml`): a list of
    /// `{"target": {...}, "reason": ...}`.
    #[getter]
    fn exclusions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, self.session.exclusions())
    }

    /// Every fit kept in `fits/` (id, file, method, created, rms_counts, …), oldest first.
    #[getter]
    fn fits<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &self.session.fits().fits)
    }

    /// The active fit's id, or `None`.
    #[getter]
    fn active_fit_id(&self) -> Option<u32> {
        self.session.fits().active
    }

    /// The bundle of fit `fit_id` (default: the active fit), checked against the session's
    /// rig.
    #[pyo3(signature = (fit_id=None))]
    fn bundle(&self, fit_id: Option<u32>) -> PyResult<Bundle> {
        let fits = self.session.fits();
        let Some(id) = fit_id.or(fits.active) else {
            return Err(core_error(format!(
                "session {}: no fit yet",
                self.session.dir().display()
            )));
        };
        let bundle = fits
            .load_bundle(self.session.dir(), id)
            .map_err(core_error)?;
        let origin = match fits.get(id) {
            Some(record) => self.session.dir().join(&record.file).display().to_string(),
            None => format!("{} fit {id}", self.session.dir().display()),
        };
        Bundle::from_core(bundle, Some(&self.session.rig), origin)
    }

    fn __repr__(&self) -> String {
        format!("Session({:?})", self.session.dir().display().to_string())
    }
}

/// Simulates a whole calibration session on the virtual rig (the core's simulator, as
/// `magcal simulate`) into the new or empty folder `out`, with its truth, and opens it.
/// `rig`: default the built-in rig; `protocol`: a protocol file, default the built-in one.
#[pyfunction]
#[pyo3(signature = (rig, seed, out, *, protocol=None, test_poses=33, frames=None,
                    faults=false, real_bench=false))]
#[allow(clippy::too_many_arguments)]
pub fn simulate(
    py: Python<'_>,
    rig: Option<&Rig>,
    seed: u64,
    out: PathBuf,
    protocol: Option<PathBuf>,
    test_poses: usize,
    frames: Option<u32>,
    faults: bool,
    real_bench: bool,
) -> PyResult<Session> {
    let rig = rig.map_or_else(magcal_core::rig::Rig::default_rig, |r| r.rig.clone());
    let protocol = Protocol::load_or_default(protocol.as_deref()).map_err(core_error)?;
    let mut config = SimConfig {
        seed,
        test_poses,
        frames_per_step: frames,
        ..SimConfig::default()
    };
    if faults {
        config = config.with_standard_faults();
    }
    if real_bench {
        config = config.real_bench();
    }
    let meta = SessionMeta {
        name: out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "simulated".into()),
        operator: "magcal.simulate".into(),
        notes: format!("Simulated with seed {seed}; {test_poses} held-out test poses."),
        source: format!("simulator seed {seed}"),
        ..SessionMeta::default()
    };
    let session = py
        .detach(|| magcal_core::simulator::write_session(&out, &rig, &protocol, &config, meta))
        .map_err(core_error)?
        .0;
    Ok(Session { session })
}

//! `magcal.Tracker`: live tracking with the core's one tracking rule
//! ([`magcal_core::tracking::LiveTracker`], made by
//! [`magcal_core::locating_array::LocatingArray::tracker`] as `magcal track` makes it): the
//! no-magnet test, warm starts, bounded cold retries and re-zeroing (SPEC §12.3).

use std::time::Instant;

use magcal_core::acquisition::frame::Frame as CoreFrame;
use magcal_core::tracking::{
    DEFAULT_REZERO_TIME_CONSTANT_S, LiveFix, LiveTracker, ReZeroOptions, TrackingError,
};
use numpy::PyArray1;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::arrays::{ChannelMap, Counts1, array1, array3, vector};
use crate::bundle::{Bundle, Fix};
use crate::core_error;
use crate::frames::Frame;

/// Turns a stream of frames into fixes, one per frame.
#[pyclass(module = "magcal")]
pub struct Tracker {
    tracker: LiveTracker,
    map: ChannelMap,
    started: Instant,
    /// The sequence number given to the next frame pushed as a bare array.
    next_seq: u32,
}

#[pymethods]
impl Tracker {
    /// A tracker for `bundle` (its array, rails, noise and working volume). Re-zeroing as
    /// `magcal track`'s flags: `baseline_seconds` averages the first S seconds of frames
    /// (the magnet away) into new offsets; `follow_no_magnet` keeps updating them from the
    /// frames without a magnet (time constant `rezero_time_constant_s`);
    /// `estimate_background` fits a uniform background with every fix.
    #[new]
    #[pyo3(signature = (bundle, *, baseline_seconds=None, follow_no_magnet=false,
                        rezero_time_constant_s=DEFAULT_REZERO_TIME_CONSTANT_S,
                        estimate_background=false, source_name=None))]
    fn new(
        bundle: &Bundle,
        baseline_seconds: Option<f64>,
        follow_no_magnet: bool,
        rezero_time_constant_s: f64,
        estimate_background: bool,
        source_name: Option<String>,
    ) -> PyResult<Tracker> {
        let rezero = ReZeroOptions {
            follow_no_magnet,
            time_constant_s: rezero_time_constant_s,
            estimate_background,
            ..ReZeroOptions::default()
        };
        let mut tracker = bundle
            .array
            .tracker(rezero, baseline_seconds)
            .map_err(core_error)?;
        if let Some(name) = source_name {
            tracker.set_source_name(name);
        }
        Ok(Tracker {
            tracker,
            map: bundle.channel_map()?.clone(),
            started: Instant::now(),
            next_seq: 0,
        })
    }

    /// Locates one frame: a `Frame` (from `FrameDecoder`), or raw counts (data order, sensor
    /// 1 first). `t_s`: when it arrived, seconds on the caller's clock (default: since the
    /// tracker was made); the re-zeroing and the cold retries are timed by it. A frame of
    /// another array (another sensor count) raises `MagcalError`, naming both counts.
    #[pyo3(signature = (frame, t_s=None))]
    fn push(
        &mut self,
        py: Python<'_>,
        frame: &Bound<'_, PyAny>,
        t_s: Option<f64>,
    ) -> PyResult<TrackFix> {
        let t_s = t_s.unwrap_or_else(|| self.started.elapsed().as_secs_f64());
        if !t_s.is_finite() {
            return Err(PyValueError::new_err(format!("t_s {t_s} is not finite")));
        }
        let located: Result<LiveFix, TrackingError> = if let Ok(f) = frame.cast::<Frame>() {
            let core: CoreFrame = f.borrow().frame.clone();
            self.next_seq = core.seq.wrapping_add(1);
            let tracker = &mut self.tracker;
            py.detach(|| tracker.locate_frame(&core, t_s))
        } else {
            let counts: Counts1<'_> = frame.extract().map_err(|_| {
                PyValueError::new_err("frame: a magcal.Frame or a 1-D array of counts")
            })?;
            let raw = self.map.to_model(&vector(
                &counts,
                self.tracker.channel_count(),
                "frame counts",
            )?);
            let seq = self.next_seq;
            self.next_seq = seq.wrapping_add(1);
            let tracker = &mut self.tracker;
            py.detach(|| tracker.locate_raw(seq, t_s, &raw))
        };
        let live = located.map_err(core_error)?;
        Ok(TrackFix::new(live, &self.map))
    }

    /// Takes the frames of the next `seconds` as a baseline (the magnet away): their mean
    /// becomes the offsets.
    fn start_baseline(&mut self, seconds: f64) -> PyResult<()> {
        self.tracker.start_baseline(seconds).map_err(core_error)
    }

    /// Forgets the last fix: the next frame is located cold.
    fn reset(&mut self) {
        self.tracker.reset();
    }

    /// The offsets subtracted from every frame now (data order).
    #[getter]
    fn offsets_counts<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        array1(py, self.map.to_data(self.tracker.offsets_counts()))
    }

    /// Below this reduced χ² a frame has no magnet.
    #[getter]
    fn no_magnet_threshold(&self) -> f64 {
        self.tracker.no_magnet_threshold()
    }

    /// How far the baseline under way is (0 … 1), or `None`.
    #[getter]
    fn baseline_progress(&self) -> Option<f64> {
        self.tracker.baseline_progress()
    }

    /// The last finished baseline: frames, seconds and how far it moved the offsets (counts
    /// rms), or `None`.
    #[getter]
    fn last_baseline(&self) -> Option<(usize, f64, f64)> {
        self.tracker
            .last_baseline()
            .map(|b| (b.frames, b.seconds, b.offset_change_rms_counts))
    }

    /// The latest uniform background estimate (T), with `estimate_background`.
    #[getter]
    fn background_t<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        self.tracker.background_t().map(|b| array3(py, &b))
    }
}

/// One frame's result: `state` is `"fix"`, `"not_converged"`, `"no_magnet"` or
/// `"baseline"`; `fix` is `None` without a magnet and during a baseline.
#[pyclass(module = "magcal", frozen)]
pub struct TrackFix {
    live: LiveFix,
    fix: Option<Py<Fix>>,
}

impl TrackFix {
    fn new(live: LiveFix, map: &ChannelMap) -> TrackFix {
        let fix = live.fix.clone().map(|fix| {
            Fix::new(
                magcal_core::localization::RawFix {
                    fix,
                    clipped_channels: live.clipped_channels.clone(),
                },
                map,
            )
        });
        TrackFix {
            fix: fix.and_then(|f| Python::attach(|py| Py::new(py, f).ok())),
            live,
        }
    }
}

#[pymethods]
impl TrackFix {
    #[getter]
    fn seq(&self) -> u32 {
        self.live.seq
    }

    #[getter]
    fn t_s(&self) -> f64 {
        self.live.t_s
    }

    #[getter]
    fn state(&self) -> &'static str {
        self.live.state.as_str()
    }

    /// A converged fix.
    #[getter]
    fn converged(&self) -> bool {
        self.live.converged()
    }

    #[getter]
    fn fix(&self, py: Python<'_>) -> Option<Py<Fix>> {
        self.fix.as_ref().map(|f| f.clone_ref(py))
    }

    /// The no-magnet test's statistic.
    #[getter]
    fn reduced_chi2(&self) -> f64 {
        self.live.reduced_chi2
    }

    #[getter]
    fn no_magnet_threshold(&self) -> f64 {
        self.live.no_magnet_threshold
    }

    /// The line `magcal track --format jsonl` writes for this frame.
    fn to_json(&self) -> String {
        self.live.to_json_line()
    }

    /// The row `magcal track --format csv` writes (under `magcal.TRACK_CSV_HEADER`).
    fn to_csv_row(&self) -> String {
        self.live.csv_row()
    }

    fn __repr__(&self) -> String {
        format!(
            "TrackFix(seq={}, state={:?})",
            self.live.seq,
            self.live.state.as_str()
        )
    }
}

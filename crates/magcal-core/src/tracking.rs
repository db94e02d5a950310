//! Live tracking: raw frames in, one fix per frame out. The one tracking rule, used by
//! `magcal track` and the workbench's Track screen alike.
//!
//! For every frame, in this order:
//! 1. the frame's sensors are matched to the calibrated array by id, and the array's offsets
//!    (`offset_counts`, the baseline) are subtracted;
//! 2. the array's excluded channels and the readings at an ADC rail are left out
//!    ([`RawLocator`]);
//! 3. **no magnet**: with σ_c the channel's noise (the bundle's `noise_counts`, floored at
//!    [`MIN_CHANNEL_NOISE_COUNTS`]; [`DEFAULT_NOISE_COUNTS`] when the bundle has none), the
//!    reduced χ² of the signal, Σ (s_c / σ_c)² / n over the n channels left, is below the
//!    tracker's threshold ([`LiveTracker::no_magnet_threshold`]): the larger of
//!    [`NO_MAGNET_REDUCED_CHI2`] (the signal is not above the noise, RMS under 2 σ) and
//!    [`WEAKEST_MAGNET_FRACTION`] of the statistic of the weakest magnet anywhere in the
//!    working volume ([`weakest_magnet_reduced_chi2`]: the magnet at its nominal moment, at
//!    the grid node and in the direction the array sees least). A signal above the noise but
//!    far below anything the magnet gives in the volume is offsets that drifted since they
//!    were taken (warm boards, a background that moved), not a magnet: a fit to it lands
//!    anywhere or nowhere. The frame is not located, which is also what keeps it cheap (no
//!    grid search), and the next magnet is found cold;
//! 4. otherwise the magnet is located, warm from the last converged fix or cold from the grid
//!    over the working volume when there is none (or the warm start fails), weighting each
//!    channel by its noise ([`crate::localization::Locator::with_channel_noise`]); the fix is
//!    [`FixState::Fix`] when it converged, else [`FixState::NotConverged`]. Cold starts are
//!    bounded to one per [`COLD_RETRY_S`] while none converges (a magnet outside the working
//!    volume, or moving in): in between a frame is refined from the last attempt's pose
//!    only, so a stretch the model cannot explain costs an LM, not a grid search, per frame.
//!
//! **Re-zero** (SPEC §12.3): the offsets and the background at the array change after
//! calibration (temperature, the array turned in the Earth's field, another room), and the
//! tracker can follow them ([`ReZeroOptions`], [`LiveTracker::start_baseline`]):
//! - **baseline** ([`LiveTracker::start_baseline`]): the frames of the next S seconds (the
//!   magnet away) are averaged per channel into new offsets; meanwhile each frame is
//!   [`FixState::Baseline`], not located;
//! - **follow no magnet** ([`ReZeroOptions::follow_no_magnet`]): the frames the no-magnet test
//!   passes move the offsets, a running mean over the first `time_constant_s` of such frames
//!   and an exponential average with that time constant after. Robust to a magnet that comes
//!   back: a frame is folded in only once the no-magnet stretch has gone on `guard_s` longer
//!   (the frames just before a magnet is seen, when it may already be near but under the
//!   threshold, are dropped with the stretch's tail), clipped readings never count, and a
//!   single frame moves an offset by at most its weight. A frame folded in whose signal is
//!   above the noise against the offsets as they are (its plain reduced χ² over the
//!   threshold: the background stepped, say the array turned, and the uniform-field test
//!   below called it no magnet) starts the running mean afresh from it, so a step is
//!   followed within the guard and a few frames, not a time constant;
//! - **background** ([`ReZeroOptions::estimate_background`]): a uniform field (world tesla)
//!   is fitted with every fix ([`crate::localization::LocateOptions::estimate_background`]),
//!   each warm start beginning from the last estimate.
//!
//! With either of the last two, the no-magnet test first removes the best uniform field
//! (3 unknowns) from the signal and divides the χ² left by n − 3: a background that moved
//! since the offsets were taken is not a magnet, whereas the field of a magnet in the working
//! volume varies across the array and stays. The calibrated gains are not exact, so a
//! uniform field b leaves up to [`CALIBRATED_GAIN_TOLERANCE`] × |g_c| |b| in channel c (g_c its
//! gain row): that is added to σ_c in quadrature (b from a first solve, then solved again).

use std::collections::VecDeque;

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

use crate::acquisition::frame::Frame;
use crate::bundle::CalibrationBundle;
use crate::localization::{
    Fix, LocateError, LocateOptions, MIN_CHANNEL_NOISE_COUNTS, RawFix, RawLocator, StartKind,
    WorkingVolume, channel_map_by_id,
};
use crate::model::ArrayModel;
use crate::physics::MagnetPose;
use crate::rig::Readout;

/// Reduced χ² of the signal against the noise below which a frame has no magnet: 4 means the
/// signal's RMS is under twice the noise. Noise alone gives 1 ± √(2/n) (± 0.14 for 96
/// channels); the magnet anywhere in the working volume gives thousands.
pub const NO_MAGNET_REDUCED_CHI2: f64 = 4.0;
/// Per-channel noise assumed for the no-magnet test when the bundle has none (SPEC §1: 1–2
/// counts rms).
pub const DEFAULT_NOISE_COUNTS: f64 = 2.0;
/// Default time constant of [`ReZeroOptions::follow_no_magnet`]: 2 s of frames (200 at the
/// firmware's 100 frames/s) put an offset within σ/14 of the truth.
pub const DEFAULT_REZERO_TIME_CONSTANT_S: f64 = 2.0;
/// Default guard of [`ReZeroOptions::follow_no_magnet`]: a magnet coming back is seen within
/// a few frames of entering the working volume; half a second of them is dropped.
pub const DEFAULT_REZERO_GUARD_S: f64 = 0.5;
/// How well a calibrated channel's response to a field is known, relative: a 0.5° axis error
/// alone is 0.9 %, and a joint fit's gains are within a few tenths of a per cent. It sizes
/// what a uniform background leaves in the no-magnet test (module docs): 50 µT on a
/// 60.8 counts/µT channel leaves up to 30 counts.
pub const CALIBRATED_GAIN_TOLERANCE: f64 = 0.01;
/// µT per tesla, for the uniform-field fit of the no-magnet test (solved in µT).
const UT_PER_T: f64 = 1e6;
/// A frame whose no-magnet statistic is below this fraction of the weakest magnet's in the
/// working volume ([`weakest_magnet_reduced_chi2`]) has no magnet in the volume: a quarter of
/// that magnet's signal RMS, which the dipole's 1/r³ gives some 60 % further out than the
/// volume's weakest point. Offsets drifted by a few tenths of a µT stay well under it.
pub const WEAKEST_MAGNET_FRACTION: f64 = 1.0 / 16.0;
/// While no cold start converges, at most one per this many seconds (frames in between are
/// refined from the last attempt's pose only; module docs).
pub const COLD_RETRY_S: f64 = 0.1;

/// How the tracker follows offsets and background that changed after calibration (module
/// docs, SPEC §12.3). The default changes nothing: the bundle's offsets as they are.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReZeroOptions {
    /// Update the offsets during the stretches the no-magnet test calls "no magnet".
    pub follow_no_magnet: bool,
    /// Time constant of that average (s).
    pub time_constant_s: f64,
    /// A no-magnet frame is folded in once the stretch has lasted this much longer (s).
    pub guard_s: f64,
    /// Fit a uniform background field with every fix (3 more unknowns).
    pub estimate_background: bool,
}

impl Default for ReZeroOptions {
    fn default() -> Self {
        ReZeroOptions {
            follow_no_magnet: false,
            time_constant_s: DEFAULT_REZERO_TIME_CONSTANT_S,
            guard_s: DEFAULT_REZERO_GUARD_S,
            estimate_background: false,
        }
    }
}

impl ReZeroOptions {
    /// The no-magnet test removes the best uniform field first.
    fn uniform_aware(&self) -> bool {
        self.follow_no_magnet || self.estimate_background
    }

    fn validate(&self) -> Result<(), TrackingError> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if !(ok(self.time_constant_s) && self.time_constant_s > 0.0 && ok(self.guard_s)) {
            return Err(TrackingError::Options(format!(
                "re-zero time constant {} s must be positive and guard {} s ≥ 0",
                self.time_constant_s, self.guard_s
            )));
        }
        Ok(())
    }
}

/// What a finished baseline did ([`LiveTracker::start_baseline`]).
#[derive(Debug, Clone, PartialEq)]
pub struct BaselineSummary {
    /// Frames averaged.
    pub frames: usize,
    /// From the first frame to the last (s).
    pub seconds: f64,
    /// RMS over the used channels of new − old offset: how far the background had moved.
    pub offset_change_rms_counts: f64,
}

/// A baseline being taken.
#[derive(Debug, Clone)]
struct BaselineRun {
    seconds: f64,
    first_t_s: Option<f64>,
    last_t_s: f64,
    sum_counts: Vec<f64>,
    samples: Vec<u32>,
    frames: usize,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrackingError {
    #[error(transparent)]
    Locate(#[from] LocateError),
    #[error("frame {seq}: {message}")]
    Frame { seq: u32, message: String },
    #[error("{0}")]
    Options(String),
    /// A frame of another array: its sensor count is not the calibrated array's.
    #[error(
        "frame {seq} from {source_name} has {frame_sensors} sensors ({} channels) but the \
         calibrated array has {array_sensors} ({} channels): refused, not located (frames of \
         another array or a link set up for another rig)",
        3 * frame_sensors,
        3 * array_sensors
    )]
    WrongSensorCount {
        seq: u32,
        source_name: String,
        frame_sensors: usize,
        array_sensors: usize,
    },
}

/// The one check of a frame against the array it is to be located with (`magcal track` and
/// the Track screen alike): the same number of sensors, 3 counts each. A frame of another
/// array is refused naming `source_name` (where it came from) and both counts; it is never
/// matched to a part of the array.
pub fn check_frame(
    frame: &Frame,
    array_sensors: usize,
    source_name: &str,
) -> Result<(), TrackingError> {
    let sensors = frame.sensor_count();
    if frame.counts.len() != 3 * sensors {
        return Err(TrackingError::Frame {
            seq: frame.seq,
            message: format!("{} counts is not 3 per sensor", frame.counts.len()),
        });
    }
    if sensors != array_sensors {
        return Err(TrackingError::WrongSensorCount {
            seq: frame.seq,
            source_name: source_name.to_string(),
            frame_sensors: sensors,
            array_sensors,
        });
    }
    Ok(())
}

/// What a frame said about the magnet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FixState {
    /// The signal is at the noise level: no magnet in range.
    NoMagnet,
    /// Located and converged.
    Fix,
    /// Located but the model does not explain the frame (or LM did not stop on a tolerance).
    NotConverged,
    /// Taken into a baseline ([`LiveTracker::start_baseline`]), not located.
    Baseline,
}

impl FixState {
    pub fn as_str(&self) -> &'static str {
        match self {
            FixState::NoMagnet => "no_magnet",
            FixState::Fix => "fix",
            FixState::NotConverged => "not_converged",
            FixState::Baseline => "baseline",
        }
    }
}

/// One frame's result.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveFix {
    /// The frame's sequence number.
    pub seq: u32,
    /// When the frame arrived, seconds since tracking started (the caller's clock).
    pub t_s: f64,
    pub state: FixState,
    /// The localization; `None` for [`FixState::NoMagnet`].
    pub fix: Option<Fix>,
    /// The no-magnet test's statistic, Σ (s_c / σ_c)² / n (after the best uniform field, over
    /// n − 3, when the tracker re-zeroes: module docs).
    pub reduced_chi2: f64,
    /// Below this the frame has no magnet ([`LiveTracker::no_magnet_threshold`]).
    pub no_magnet_threshold: f64,
    /// Used channels left out because their reading lay at a rail, ascending.
    pub clipped_channels: Vec<usize>,
}

/// The columns of [`LiveFix::csv_row`].
pub const CSV_HEADER: &str = "seq,t_s,state,x_m,y_m,z_m,hx,hy,hz,sigma_x_m,sigma_y_m,sigma_z_m,sigma_angle_rad,residual_rms_counts,converged";

/// One fix as a JSON line (field names with units, as a foreign program reads them).
#[derive(Serialize)]
struct FixRecord {
    seq: u32,
    t_s: f64,
    state: &'static str,
    position_m: Option<[f64; 3]>,
    direction: Option<[f64; 3]>,
    sigma_position_m: Option<[f64; 3]>,
    sigma_angle_rad: Option<f64>,
    residual_rms_counts: Option<f64>,
    converged: bool,
    /// The uniform background fitted with the fix (T), with `estimate_background`.
    #[serde(skip_serializing_if = "Option::is_none")]
    background_t: Option<[f64; 3]>,
}

impl LiveFix {
    pub fn converged(&self) -> bool {
        self.state == FixState::Fix
    }

    /// One line of JSON, no newline: `seq`, `t_s`, `state` (`fix`, `not_converged`,
    /// `no_magnet`, `baseline`), `position_m`, `direction`, `sigma_position_m`,
    /// `sigma_angle_rad`, `residual_rms_counts`, `converged`, and `background_t` when the
    /// background is estimated. Without a magnet the numbers are `null`, and so is
    /// an infinite σ (an unobservable pose).
    pub fn to_json_line(&self) -> String {
        let f = self.fix.as_ref();
        let v3 = |v: &nalgebra::Vector3<f64>| [v.x, v.y, v.z];
        let record = FixRecord {
            seq: self.seq,
            t_s: self.t_s,
            state: self.state.as_str(),
            position_m: f.map(|f| v3(&f.pose.position_m)),
            direction: f.map(|f| v3(&f.pose.direction)),
            sigma_position_m: f.map(|f| v3(&f.sigma_position_m)),
            sigma_angle_rad: f.map(|f| f.sigma_direction_rad),
            residual_rms_counts: f.map(|f| f.residual_rms_counts),
            converged: self.converged(),
            background_t: f.and_then(|f| f.background_t.as_ref().map(v3)),
        };
        // Plain numbers, strings and options: serialising cannot fail (non-finite → null).
        serde_json::to_string(&record).unwrap_or_default()
    }

    /// One row under [`CSV_HEADER`]; empty cells without a magnet.
    pub fn csv_row(&self) -> String {
        let head = format!("{},{:.6},{}", self.seq, self.t_s, self.state.as_str());
        match &self.fix {
            None => format!("{head},,,,,,,,,,,,{}", self.converged()),
            Some(f) => {
                let p = &f.pose.position_m;
                let h = &f.pose.direction;
                let s = &f.sigma_position_m;
                format!(
                    "{head},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.3e},{:.3e},{:.3e},{:.3e},{:.4},{}",
                    p.x,
                    p.y,
                    p.z,
                    h.x,
                    h.y,
                    h.z,
                    s.x,
                    s.y,
                    s.z,
                    f.sigma_direction_rad,
                    f.residual_rms_counts,
                    self.converged()
                )
            }
        }
    }
}

/// Turns raw frames into fixes with one calibrated array (see the module docs for the rule).
#[derive(Debug, Clone)]
pub struct LiveTracker {
    model: ArrayModel,
    locator: RawLocator,
    offsets_counts: Vec<f64>,
    /// σ_c of the no-magnet test, per model channel.
    noise_counts: Vec<f64>,
    /// Model channel c reads frame channel `channel_map[c]`, for frames of `mapped_sensors`.
    channel_map: Vec<usize>,
    mapped_sensors: usize,
    last_converged: Option<MagnetPose>,
    /// Where the frames come from, for refusals ([`LiveTracker::set_source_name`]).
    source_name: String,
    /// The noise the locator was built with (to rebuild it for [`LiveTracker::set_rezero`]).
    channel_noise_counts: Option<Vec<f64>>,
    rezero: ReZeroOptions,
    baseline: Option<BaselineRun>,
    last_baseline: Option<BaselineSummary>,
    /// No-magnet frames waiting for the guard: (t_s, weight s, raw counts, clipped).
    pending: VecDeque<PendingFrame>,
    /// Seconds of no-magnet frames folded into the offsets so far.
    followed_s: f64,
    /// The previous frame's time and the latest interval between frames (s).
    last_frame_t_s: Option<f64>,
    frame_interval_s: f64,
    /// The latest uniform background estimate (T), the next warm start's.
    background_t: Option<Vector3<f64>>,
    /// The weakest magnet in the working volume as the no-magnet test sees it, without and
    /// with the uniform field removed ([`weakest_magnet_reduced_chi2`]); 0 when unknown.
    weakest_magnet_chi2: [f64; 2],
    /// When the last cold start ran that did not converge (cleared by a converged fix).
    failed_cold_t_s: Option<f64>,
    /// The pose of the last located frame that did not converge: where the frames between
    /// two cold starts are refined from.
    last_attempt: Option<MagnetPose>,
}

/// The weakest magnet anywhere in `volume` as the no-magnet test sees it: the smallest
/// noise-free statistic Σ (s_c / σ_c)² / n over the used channels (σ_c = `noise_counts`) of
/// the model's magnet at its moment, over the nodes of `volume`'s cold-start grid
/// ([`WorkingVolume::grid`] at `spacing_m`, `clearance_m`) and every direction of the moment:
/// `[as it is, with the uniform field removed]`. Removed, the best uniform field is taken out
/// of the signal first and the sum divided by n − 3 (the test of a re-zeroing tracker). Both
/// in one walk of the grid: the signals at a node are the expensive part and the same for
/// both. `None` when no node gives a finite value (an empty volume, a magnet of no moment).
///
/// Why an eigenvalue: a dipole's signal is linear in its moment, s = J h for a unit direction
/// h (J the n × 3 map, its columns the weighted signals of moments along x, y, z), so the
/// statistic is hᵀ JᵀJ h / n and its least value over directions the least eigenvalue of
/// JᵀJ / n. For a finite magnet (SPEC §3.1) J is built the same way from its field along the
/// three axes: at the distances of the weakest node its field is the dipole's within a
/// fraction of a per cent, far inside the margin [`WEAKEST_MAGNET_FRACTION`] leaves.
pub fn weakest_magnet_reduced_chi2(
    model: &ArrayModel,
    noise_counts: &[f64],
    volume: &WorkingVolume,
    spacing_m: f64,
    clearance_m: f64,
) -> [Option<f64>; 2] {
    let used: Vec<usize> = (0..model.channel_count())
        .filter(|&c| model.is_channel_used(c) && c < noise_counts.len())
        .collect();
    let n = used.len();
    if n <= 3 {
        return [None, None];
    }
    let weight = |c: usize| 1.0 / noise_counts[c].max(MIN_CHANNEL_NOISE_COUNTS);
    // The uniform field's columns (µT), weighted: G, and (GᵀG)⁻¹.
    let uniform_rows: Vec<Vector3<f64>> = used
        .iter()
        .map(|&c| {
            model.sensors[c / 3]
                .gain_counts_per_tesla
                .row(c % 3)
                .transpose()
                / UT_PER_T
                * weight(c)
        })
        .collect();
    let uniform_normal_inverse = uniform_rows
        .iter()
        .map(|g| g * g.transpose())
        .sum::<Matrix3<f64>>()
        .try_inverse();
    let dof = [n as f64, (n - 3) as f64];
    let mut weakest: [Option<f64>; 2] = [None, None];
    let sensors_m: Vec<Vector3<f64>> = model.sensors.iter().map(|s| s.position_m).collect();
    // The cold start's grid; the nodes refined near the sensors see strong signals and never
    // decide the least.
    for p in volume.grid(spacing_m, clearance_m, &sensors_m) {
        let columns = [Vector3::x(), Vector3::y(), Vector3::z()].map(|axis| {
            model.predict_signal_counts(&MagnetPose {
                position_m: p,
                direction: axis,
            })
        });
        let (mut normal, mut cross) = (Matrix3::zeros(), Matrix3::zeros());
        for (row, &c) in used.iter().enumerate() {
            let j = Vector3::new(columns[0][c], columns[1][c], columns[2][c]) * weight(c);
            normal += j * j.transpose();
            // GᵀJ, row by row.
            cross += uniform_rows[row] * j.transpose();
        }
        let removed = uniform_normal_inverse
            .as_ref()
            .map(|inverse| normal - cross.transpose() * inverse * cross);
        for (k, normal) in [Some(normal), removed].into_iter().enumerate() {
            let Some(normal) = normal else { continue };
            let least = normal.symmetric_eigenvalues().min() / dof[k];
            if least.is_finite() {
                weakest[k] = Some(weakest[k].map_or(least, |w: f64| w.min(least)));
            }
        }
    }
    weakest.map(|w| w.map(|w| w.max(0.0)))
}

/// A no-magnet frame waiting for the guard ([`ReZeroOptions::guard_s`]).
#[derive(Debug, Clone)]
struct PendingFrame {
    t_s: f64,
    /// The time it stands for in the average (the interval between frames).
    weight_s: f64,
    raw_counts: Vec<f64>,
    clipped: Vec<usize>,
}

impl LiveTracker {
    /// A tracker for `model` whose frames come through `readout` (`None`: rails unknown, every
    /// reading is used), weighting by `channel_noise_counts` (3 per sensor, model order) when given.
    pub fn new(
        model: &ArrayModel,
        readout: Option<Readout>,
        channel_noise_counts: Option<Vec<f64>>,
    ) -> Result<LiveTracker, TrackingError> {
        LiveTracker::with_volume(model, readout, channel_noise_counts, None)
    }

    /// [`LiveTracker::new`] whose cold starts search `volume` (a bundle's,
    /// [`CalibrationBundle::working_volume`]); `None` derives it from the model's layout.
    pub fn with_volume(
        model: &ArrayModel,
        readout: Option<Readout>,
        channel_noise_counts: Option<Vec<f64>>,
        volume: Option<WorkingVolume>,
    ) -> Result<LiveTracker, TrackingError> {
        let noise_counts = match &channel_noise_counts {
            Some(n) => n.iter().map(|v| v.max(MIN_CHANNEL_NOISE_COUNTS)).collect(),
            None => vec![DEFAULT_NOISE_COUNTS; model.channel_count()],
        };
        let options = LocateOptions {
            working_volume: volume,
            // The tracker decides when to search cold ([`COLD_RETRY_S`]).
            fallback_to_cold: false,
            ..LocateOptions::default()
        };
        let locator =
            RawLocator::with_channel_noise(model, &options, readout, channel_noise_counts.clone())?;
        let search_volume = *locator.locator().working_volume();
        let weakest_magnet_chi2 = weakest_magnet_reduced_chi2(
            model,
            &noise_counts,
            &search_volume,
            options.grid_spacing_m,
            options.sensor_clearance_m,
        )
        .map(|w| w.unwrap_or(0.0));
        let offsets_counts = model
            .sensors
            .iter()
            .flat_map(|s| s.offset_counts.iter().copied())
            .collect();
        Ok(LiveTracker {
            model: model.clone(),
            locator,
            offsets_counts,
            noise_counts,
            channel_map: (0..model.channel_count()).collect(),
            mapped_sensors: model.sensors.len(),
            last_converged: None,
            source_name: "the link".into(),
            channel_noise_counts,
            rezero: ReZeroOptions::default(),
            baseline: None,
            last_baseline: None,
            pending: VecDeque::new(),
            followed_s: 0.0,
            last_frame_t_s: None,
            frame_interval_s: 0.01,
            background_t: None,
            weakest_magnet_chi2,
            failed_cold_t_s: None,
            last_attempt: None,
        })
    }

    /// A tracker for a bundle: its array, excluded channels and noise per channel.
    pub fn from_bundle(
        bundle: &CalibrationBundle,
        readout: Option<Readout>,
    ) -> Result<LiveTracker, TrackingError> {
        LiveTracker::with_volume(
            &bundle.to_array_model(),
            readout,
            bundle.channel_noise_counts(),
            Some(bundle.working_volume(None).0),
        )
    }

    /// Channels a frame must have (3 per sensor of the array).
    pub fn channel_count(&self) -> usize {
        self.offsets_counts.len()
    }

    /// Where a cold start searches: the region the magnet is expected in.
    pub fn working_volume(&self) -> &WorkingVolume {
        self.locator.locator().working_volume()
    }

    /// Forgets the last fix: the next frame is located cold.
    pub fn reset(&mut self) {
        self.last_converged = None;
        self.failed_cold_t_s = None;
        self.last_attempt = None;
    }

    /// The no-magnet test's statistic of the weakest magnet in the working volume, as the
    /// test is made now (with the uniform field removed when re-zeroing;
    /// [`weakest_magnet_reduced_chi2`]); 0 when it could not be computed.
    pub fn weakest_magnet_chi2(&self) -> f64 {
        self.weakest_magnet_chi2[usize::from(self.rezero.uniform_aware())]
    }

    /// Below this statistic a frame has no magnet (module docs): the noise level
    /// [`NO_MAGNET_REDUCED_CHI2`], or [`WEAKEST_MAGNET_FRACTION`] of the weakest magnet in the
    /// working volume when that is more. With the uniform field removed, a frame's threshold
    /// ([`LiveFix::no_magnet_threshold`]) is lower when its uniform field is large: the gain
    /// tolerance widens every σ_c, which shrinks the weakest magnet's statistic too.
    pub fn no_magnet_threshold(&self) -> f64 {
        NO_MAGNET_REDUCED_CHI2.max(WEAKEST_MAGNET_FRACTION * self.weakest_magnet_chi2())
    }

    /// Sets how the tracker re-zeroes (module docs); the locator is rebuilt when the
    /// background estimate is turned on or off.
    pub fn set_rezero(&mut self, options: ReZeroOptions) -> Result<(), TrackingError> {
        options.validate()?;
        if options.estimate_background != self.rezero.estimate_background {
            let locate = LocateOptions {
                estimate_background: options.estimate_background,
                ..*self.locator.locator().options()
            };
            self.locator = RawLocator::with_channel_noise(
                &self.model,
                &locate,
                self.locator.readout().copied(),
                self.channel_noise_counts.clone(),
            )?;
            self.background_t = None;
        }
        if !options.follow_no_magnet {
            self.pending.clear();
        }
        self.rezero = options;
        Ok(())
    }

    pub fn rezero(&self) -> &ReZeroOptions {
        &self.rezero
    }

    /// Takes the frames of the next `seconds` (from the first of them) as a baseline: their
    /// mean per channel becomes the offsets. The magnet must be away meanwhile; the frames are
    /// [`FixState::Baseline`]. A baseline under way starts again.
    pub fn start_baseline(&mut self, seconds: f64) -> Result<(), TrackingError> {
        if !(seconds.is_finite() && seconds > 0.0) {
            return Err(TrackingError::Options(format!(
                "baseline of {seconds} s: it must last a positive number of seconds"
            )));
        }
        let n = self.channel_count();
        self.baseline = Some(BaselineRun {
            seconds,
            first_t_s: None,
            last_t_s: 0.0,
            sum_counts: vec![0.0; n],
            samples: vec![0; n],
            frames: 0,
        });
        Ok(())
    }

    /// How far the baseline under way is (0 … 1); `None` when none is.
    pub fn baseline_progress(&self) -> Option<f64> {
        self.baseline.as_ref().map(|b| match b.first_t_s {
            Some(t0) => ((b.last_t_s - t0) / b.seconds).clamp(0.0, 1.0),
            None => 0.0,
        })
    }

    /// What the last finished baseline did.
    pub fn last_baseline(&self) -> Option<&BaselineSummary> {
        self.last_baseline.as_ref()
    }

    /// The offsets subtracted from every frame now (3 per sensor, model order).
    pub fn offsets_counts(&self) -> &[f64] {
        &self.offsets_counts
    }

    /// The latest uniform background estimate (T), with `estimate_background`.
    pub fn background_t(&self) -> Option<Vector3<f64>> {
        self.background_t
    }

    /// Adds one frame to the baseline under way; finishes it when its time is up.
    fn add_to_baseline(&mut self, t_s: f64, raw_counts: &[f64]) {
        let readout = self.locator.readout().copied();
        let Some(run) = &mut self.baseline else {
            return;
        };
        let t0 = *run.first_t_s.get_or_insert(t_s);
        run.last_t_s = t_s;
        run.frames += 1;
        for (c, &raw) in raw_counts.iter().enumerate() {
            if readout.is_some_and(|r| r.is_at_rail(raw)) {
                continue;
            }
            run.sum_counts[c] += raw;
            run.samples[c] += 1;
        }
        if t_s - t0 < run.seconds {
            return;
        }
        let (mut change2, mut used) = (0.0, 0usize);
        for c in 0..self.offsets_counts.len() {
            // A channel at a rail throughout keeps its offset.
            if run.samples[c] == 0 {
                continue;
            }
            let new = run.sum_counts[c] / f64::from(run.samples[c]);
            if self.model.is_channel_used(c) {
                change2 += (new - self.offsets_counts[c]).powi(2);
                used += 1;
            }
            self.offsets_counts[c] = new;
        }
        self.last_baseline = Some(BaselineSummary {
            frames: run.frames,
            seconds: t_s - t0,
            offset_change_rms_counts: (change2 / used.max(1) as f64).sqrt(),
        });
        // The new offsets hold the background: a following average starts from them.
        self.followed_s = self.followed_s.max(run.seconds);
        self.baseline = None;
        self.pending.clear();
        self.background_t = None;
        self.last_converged = None;
    }

    /// Folds the no-magnet frames older than the guard into the offsets.
    fn follow_offsets(&mut self, now_s: f64) {
        let tau = self.rezero.time_constant_s;
        while self
            .pending
            .front()
            .is_some_and(|p| p.t_s <= now_s - self.rezero.guard_s)
        {
            let Some(p) = self.pending.pop_front() else {
                break;
            };
            // Offsets off by more than the noise (a step in the background): start afresh.
            let (mut chi2, mut n) = (0.0, 0usize);
            for (c, (&r, &offset)) in p.raw_counts.iter().zip(&self.offsets_counts).enumerate() {
                if self.model.is_channel_used(c) && !p.clipped.contains(&c) {
                    chi2 += ((r - offset) / self.noise_counts[c]).powi(2);
                    n += 1;
                }
            }
            if n > 0 && chi2 / n as f64 >= NO_MAGNET_REDUCED_CHI2 {
                self.followed_s = 0.0;
            }
            self.followed_s += p.weight_s;
            // A running mean over the first τ, an exponential average with time constant τ after.
            let alpha = if self.followed_s <= tau {
                p.weight_s / self.followed_s
            } else {
                1.0 - (-p.weight_s / tau).exp()
            };
            for (c, (offset, &r)) in self
                .offsets_counts
                .iter_mut()
                .zip(&p.raw_counts)
                .enumerate()
            {
                if self.model.is_channel_used(c) && !p.clipped.contains(&c) {
                    *offset += alpha * (r - *offset);
                }
            }
        }
    }

    /// The no-magnet statistic after the best uniform field b (µT) is removed from the signal
    /// s_c (counts): with weights w_c = 1/σ'_c, (Σ z² − rᵀ N⁻¹ r) / (n − 3), z_c = w_c s_c,
    /// N = Σ g̃ g̃ᵀ, r = Σ g̃ z, g̃_c = w_c g_c (g_c the channel's gain row, counts/µT), and
    /// σ'_c² = σ_c² + (ε |g_c| |b|)² (ε = [`CALIBRATED_GAIN_TOLERANCE`], b from a first solve
    /// with σ_c).
    /// Returns the statistic, b (T) and the least σ_c² / σ'_c² over the channels (what the
    /// inflation does at least to any signal's statistic, the weakest magnet's included);
    /// `None` when the uniform field is not determined (fewer than 4 channels, or all along
    /// one axis).
    fn uniform_removed_chi2(
        &self,
        signal_and_channel: &[(f64, usize)],
    ) -> Option<(f64, Vector3<f64>, f64)> {
        let n = signal_and_channel.len();
        if n <= 3 {
            return None;
        }
        let solve = |previous_ut: Option<Vector3<f64>>| -> Option<(f64, Vector3<f64>, f64)> {
            let (mut normal, mut rhs, mut chi2) = (Matrix3::zeros(), Vector3::zeros(), 0.0);
            let mut least_scale: f64 = 1.0;
            for &(signal, c) in signal_and_channel {
                let sensor = &self.model.sensors[c / 3];
                let g: Vector3<f64> =
                    sensor.gain_counts_per_tesla.row(c % 3).transpose() / UT_PER_T;
                // Any direction of the gain row may be off: |g| |b|, not g·b.
                let model_counts =
                    previous_ut.map_or(0.0, |b| CALIBRATED_GAIN_TOLERANCE * g.norm() * b.norm());
                let sigma = self.noise_counts[c];
                let w = 1.0 / sigma.hypot(model_counts);
                least_scale = least_scale.min((sigma * w).powi(2));
                let (g, z) = (g * w, signal * w);
                normal += g * g.transpose();
                rhs += g * z;
                chi2 += z * z;
            }
            let b_ut = normal.try_inverse()? * rhs;
            let left = (chi2 - rhs.dot(&b_ut)).max(0.0);
            Some((left / (n - 3) as f64, b_ut, least_scale))
        };
        let (_, first_ut, _) = solve(None)?;
        let (value, b_ut, scale) = solve(Some(first_ut))?;
        (value.is_finite() && b_ut.iter().all(|v| v.is_finite()))
            .then(|| (value, b_ut / UT_PER_T, scale))
    }

    /// Sensors a frame must have (the array's).
    pub fn sensor_count(&self) -> usize {
        self.model.sensors.len()
    }

    /// Names where the frames come from (a port, "the simulator") in refusals.
    pub fn set_source_name(&mut self, name: impl Into<String>) {
        self.source_name = name.into();
    }

    /// Locates one frame that arrived at `t_s`. Fails when the frame is not the array's
    /// ([`check_frame`]), its sensors' ids are not the array's, or too few channels are left
    /// to locate with.
    pub fn locate_frame(&mut self, frame: &Frame, t_s: f64) -> Result<LiveFix, TrackingError> {
        check_frame(frame, self.sensor_count(), &self.source_name)?;
        let sensors = frame.sensor_count();
        if sensors != self.mapped_sensors {
            self.channel_map =
                channel_map_by_id(&self.model, sensors).map_err(|e| TrackingError::Frame {
                    seq: frame.seq,
                    message: e.to_string(),
                })?;
            self.mapped_sensors = sensors;
        }
        let raw: Vec<f64> = self
            .channel_map
            .iter()
            .map(|&c| f64::from(frame.counts[c]))
            .collect();
        self.locate_raw(frame.seq, t_s, &raw)
    }

    /// Locates raw counts already in the array's channel order (3 per sensor).
    pub fn locate_raw(
        &mut self,
        seq: u32,
        t_s: f64,
        raw_counts: &[f64],
    ) -> Result<LiveFix, TrackingError> {
        if raw_counts.len() != self.channel_count() {
            return Err(TrackingError::Frame {
                seq,
                message: format!(
                    "{} channels; the array has {}",
                    raw_counts.len(),
                    self.channel_count()
                ),
            });
        }
        if let Some(last) = self.last_frame_t_s {
            let dt = t_s - last;
            if dt.is_finite() && dt > 0.0 {
                // A long gap (a stalled link) is not a frame's worth of averaging.
                self.frame_interval_s = dt.min(1.0);
            }
        }
        self.last_frame_t_s = Some(t_s);
        if self.baseline.is_some() {
            self.add_to_baseline(t_s, raw_counts);
            return Ok(LiveFix {
                seq,
                t_s,
                state: FixState::Baseline,
                fix: None,
                reduced_chi2: 0.0,
                no_magnet_threshold: self.no_magnet_threshold(),
                clipped_channels: Vec::new(),
            });
        }
        let readout = self.locator.readout();
        let mut chi2 = 0.0;
        let mut n = 0usize;
        let mut clipped = Vec::new();
        let mut signal_and_channel = Vec::new();
        for (c, (&raw, &offset)) in raw_counts.iter().zip(&self.offsets_counts).enumerate() {
            if !self.model.is_channel_used(c) {
                continue;
            }
            if readout.is_some_and(|r| r.is_at_rail(raw)) {
                clipped.push(c);
                continue;
            }
            let z = (raw - offset) / self.noise_counts[c];
            chi2 += z * z;
            n += 1;
            if self.rezero.uniform_aware() {
                signal_and_channel.push((raw - offset, c));
            }
        }
        let mut reduced_chi2 = if n > 0 { chi2 / n as f64 } else { 0.0 };
        let mut uniform_t = None;
        // The weakest magnet as this frame's statistic would see it.
        let mut weakest = self.weakest_magnet_chi2[0];
        if self.rezero.uniform_aware()
            && let Some((value, b_t, scale)) = self.uniform_removed_chi2(&signal_and_channel)
        {
            reduced_chi2 = value;
            uniform_t = Some(b_t);
            weakest = self.weakest_magnet_chi2[1] * scale;
        }
        let no_magnet_threshold = NO_MAGNET_REDUCED_CHI2.max(WEAKEST_MAGNET_FRACTION * weakest);
        if n > 0 && reduced_chi2 < no_magnet_threshold {
            self.last_converged = None;
            self.last_attempt = None;
            if self.rezero.estimate_background && uniform_t.is_some() {
                self.background_t = uniform_t;
            }
            if self.rezero.follow_no_magnet {
                self.pending.push_back(PendingFrame {
                    t_s,
                    weight_s: self.frame_interval_s,
                    raw_counts: raw_counts.to_vec(),
                    clipped: clipped.clone(),
                });
                self.follow_offsets(t_s);
            }
            return Ok(LiveFix {
                seq,
                t_s,
                state: FixState::NoMagnet,
                fix: None,
                reduced_chi2,
                no_magnet_threshold,
                clipped_channels: clipped,
            });
        }
        // A magnet: the stretch's frames still in the guard may have seen it coming.
        self.pending.clear();
        let located = self.locate_magnet(t_s, raw_counts)?;
        let fix = located.fix;
        let state = if fix.converged {
            self.last_converged = Some(fix.pose);
            self.failed_cold_t_s = None;
            self.last_attempt = None;
            if fix.background_t.is_some() {
                self.background_t = fix.background_t;
            }
            FixState::Fix
        } else {
            self.last_converged = None;
            let p = &fix.pose;
            if p.position_m
                .iter()
                .chain(p.direction.iter())
                .all(|v| v.is_finite())
                && p.direction.norm() > 0.0
            {
                self.last_attempt = Some(fix.pose);
            }
            FixState::NotConverged
        };
        Ok(LiveFix {
            seq,
            t_s,
            state,
            fix: Some(fix),
            reduced_chi2,
            no_magnet_threshold,
            clipped_channels: located.clipped_channels,
        })
    }

    /// Warm from the last converged fix (else from the last attempt), cold when there is
    /// neither or the warm start did not converge, but at most one cold start per
    /// [`COLD_RETRY_S`] while none converges (module docs). Of a warm and a cold result the
    /// converged one, else the smaller residual.
    fn locate_magnet(&mut self, t_s: f64, raw_counts: &[f64]) -> Result<RawFix, TrackingError> {
        let warm_from = self.last_converged.or(self.last_attempt);
        let warm = match &warm_from {
            Some(pose) => Some(self.locator.locate_with_background(
                raw_counts,
                &self.offsets_counts,
                Some(pose),
                self.background_t.as_ref(),
            )?),
            None => None,
        };
        let warm = match warm {
            Some(w) if w.fix.converged => return Ok(w),
            other => other,
        };
        // A converged fix just lost (the magnet moved fast) searches at once; a clock that
        // went back does not hold the search off.
        let cold_due = self.last_converged.is_some()
            || self
                .failed_cold_t_s
                .is_none_or(|t| t_s - t >= COLD_RETRY_S || t_s < t);
        if !cold_due && let Some(w) = warm {
            return Ok(w);
        }
        let mut cold = self.locator.locate_with_background(
            raw_counts,
            &self.offsets_counts,
            None,
            self.background_t.as_ref(),
        )?;
        if !cold.fix.converged {
            self.failed_cold_t_s = Some(t_s);
        }
        Ok(match warm {
            Some(w)
                if !cold.fix.converged
                    && w.fix.residual_rms_counts <= cold.fix.residual_rms_counts =>
            {
                w
            }
            Some(_) => {
                cold.fix.start = StartKind::ColdAfterWarm;
                cold
            }
            None => cold,
        })
    }
}

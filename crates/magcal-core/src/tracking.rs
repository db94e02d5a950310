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
//!    reduced χ² of the signal, Σ (s_c / σ_c)² / n over the n channels left, is below
//!    [`NO_MAGNET_REDUCED_CHI2`]: the signal is not above the noise (RMS under 2 σ). The frame
//!    is not located (a fit to noise lands anywhere) and the next magnet is found cold;
//! 4. otherwise the magnet is located, warm from the last converged fix or cold from the grid
//!    over the working volume when there is none (or the warm start fails,
//!    [`crate::localization::LocateOptions::fallback_to_cold`]), weighting each channel by its
//!    noise ([`crate::localization::Locator::with_channel_noise`]); the fix is
//!    [`FixState::Fix`] when it converged, else [`FixState::NotConverged`].

use serde::Serialize;

use crate::acquisition::frame::Frame;
use crate::bundle::CalibrationBundle;
use crate::localization::{
    Fix, LocateError, LocateOptions, MIN_CHANNEL_NOISE_COUNTS, RawLocator, WorkingVolume,
    channel_map_by_id,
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

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrackingError {
    #[error(transparent)]
    Locate(#[from] LocateError),
    #[error("frame {seq}: {message}")]
    Frame { seq: u32, message: String },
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
}

impl FixState {
    pub fn as_str(&self) -> &'static str {
        match self {
            FixState::NoMagnet => "no_magnet",
            FixState::Fix => "fix",
            FixState::NotConverged => "not_converged",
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
    /// The no-magnet test's statistic, Σ (s_c / σ_c)² / n.
    pub reduced_chi2: f64,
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
}

impl LiveFix {
    pub fn converged(&self) -> bool {
        self.state == FixState::Fix
    }

    /// One line of JSON, no newline: `seq`, `t_s`, `state` (`fix`, `not_converged`,
    /// `no_magnet`), `position_m`, `direction`, `sigma_position_m`, `sigma_angle_rad`,
    /// `residual_rms_counts`, `converged`. Without a magnet the numbers are `null`, and so is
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
            ..LocateOptions::default()
        };
        let locator =
            RawLocator::with_channel_noise(model, &options, readout, channel_noise_counts)?;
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
        let readout = self.locator.readout();
        let mut chi2 = 0.0;
        let mut n = 0usize;
        let mut clipped = Vec::new();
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
        }
        let reduced_chi2 = if n > 0 { chi2 / n as f64 } else { 0.0 };
        if n > 0 && reduced_chi2 < NO_MAGNET_REDUCED_CHI2 {
            self.last_converged = None;
            return Ok(LiveFix {
                seq,
                t_s,
                state: FixState::NoMagnet,
                fix: None,
                reduced_chi2,
                clipped_channels: clipped,
            });
        }
        let located = self.locator.locate(
            raw_counts,
            &self.offsets_counts,
            self.last_converged.as_ref(),
        )?;
        let fix = located.fix;
        let state = if fix.converged {
            self.last_converged = Some(fix.pose);
            FixState::Fix
        } else {
            self.last_converged = None;
            FixState::NotConverged
        };
        Ok(LiveFix {
            seq,
            t_s,
            state,
            fix: Some(fix),
            reduced_chi2,
            clipped_channels: located.clipped_channels,
        })
    }
}

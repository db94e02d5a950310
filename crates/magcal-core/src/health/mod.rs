//! Sensor health (the checks `magcal health` and the Health screen run): find broken, noisy or wrongly mounted sensors, and misplaced
//! poses, before trusting a calibration.
//!
//! [`assess`] builds a [`HealthReport`] from a capture set and, optionally, a fitted array
//! ([`Fit`]). Capture-based checks need only the captures and the nominal rig; fit-based
//! checks (gain, axes, residual, pose outliers) need a fitted [`ArrayModel`].
//!
//! Every [`Finding`] has a [`Severity`] and one plain sentence saying what it means and what to
//! do. The thresholds are in [`Thresholds`], each documented with the reason for its value.
//! [`HealthReport::suggested_exclusions`] turns the failed findings into what to leave out of
//! the fit and of localization.
//!
//! Pose indices count from 0 over the non-baseline captures in file order (as
//! [`CaptureSet::poses`] yields them), so `test` captures are indexed too.

mod checks;
mod drift;
pub mod estimates;
mod exclusion;
pub use exclusion::{
    excluded_sensor_line, exclusion_changes_since, exclusion_reason, finding_brief,
};
mod fit;
pub use fit::NEUTRAL_MISPLACEMENT_HINT;

pub use drift::{DRIFT_DEFINITION, DriftSummary, SensorDriftMetrics};

use std::ops::ControlFlow;

use serde::Serialize;

use crate::bundle::CalibrationBundle;
use crate::calibration::{
    self, CalibrationError, CalibrationInput, CalibrationResult, FitOptions, FitProgress,
};
use crate::captures::CaptureSet;
use crate::exclusions::{
    ExclusionTarget, SuggestedExclusion, SuggestedExclusions, calibration_pose_index_map,
    describe_target,
};
use crate::model::ArrayModel;
use crate::physics::MagnetPose;
use crate::protocol::StepKind;
use crate::rig::Rig;

#[derive(Debug, thiserror::Error)]
pub enum HealthError {
    #[error("the captures have {captures} sensors but the rig {rig_name} has {rig}")]
    SensorCountMismatch {
        rig_name: String,
        rig: usize,
        captures: usize,
    },
    #[error(
        "capture {index} (0-based, baselines included) has {got} {what} values, expected {expected}"
    )]
    CaptureLength {
        index: usize,
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("the fitted array has {got} sensors, the rig {expected}")]
    FitSensorCount { got: usize, expected: usize },
    #[error("the default fit failed: {0}")]
    Calibration(#[from] CalibrationError),
    #[error("{fit}: no sensor is fitted (0 of {sensors}), so nothing can be checked against it")]
    NothingFitted { fit: String, sensors: usize },
}

/// How bad a finding is; ordered, so the worst of several is their maximum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Severity {
    Ok,
    Warn,
    Fail,
}

impl Severity {
    pub fn as_str(self) -> &'static str {
        match self {
            Severity::Ok => "ok",
            Severity::Warn => "warn",
            Severity::Fail => "fail",
        }
    }
}

/// What a sensor finding is about (the JSON `kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FindingKind {
    /// No response to the magnet across the poses.
    Dead,
    /// A constant reading (zero spread, identical means).
    Stuck,
    /// More noise at rest than a healthy sensor's 1–2 counts.
    Noisy,
    /// Readings at or near an ADC rail.
    Saturated,
    /// Baseline far from the nominal zero-field counts.
    Offset,
    /// Fitted gain far from nominal.
    Gain,
    /// Fitted axis direction far from nominal.
    Axes,
    /// Calibration residual far above the array's median.
    Residual,
    /// Fitted position farther from nominal than the mounting tolerance.
    Moved,
    /// Offset drift over the session far above the array's median.
    Drift,
    /// Not calibrated by the fit (not fitted, or every channel excluded): left out of every
    /// fix. A failure when fewer sensors than a localization needs are calibrated.
    Uncalibrated,
}

impl FindingKind {
    pub fn as_str(self) -> &'static str {
        match self {
            FindingKind::Dead => "dead",
            FindingKind::Stuck => "stuck",
            FindingKind::Noisy => "noisy",
            FindingKind::Saturated => "saturated",
            FindingKind::Offset => "offset",
            FindingKind::Gain => "gain",
            FindingKind::Axes => "axes",
            FindingKind::Residual => "residual",
            FindingKind::Moved => "moved",
            FindingKind::Drift => "drift",
            FindingKind::Uncalibrated => "uncalibrated",
        }
    }

    /// Whether the finding comes from the fit (as opposed to the captures alone).
    pub fn is_fit_based(self) -> bool {
        matches!(
            self,
            FindingKind::Gain
                | FindingKind::Axes
                | FindingKind::Residual
                | FindingKind::Moved
                | FindingKind::Uncalibrated
        )
    }
}

/// A sensor axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    pub const ALL: [Axis; 3] = [Axis::X, Axis::Y, Axis::Z];

    pub fn index(self) -> usize {
        self as usize
    }

    pub fn from_index(i: usize) -> Option<Axis> {
        Axis::ALL.get(i).copied()
    }

    pub fn as_str(self) -> &'static str {
        ["x", "y", "z"][self.index()]
    }
}

/// One thing found about a sensor or one of its axes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Finding {
    pub kind: FindingKind,
    /// The axis concerned; `None` for the whole sensor.
    pub axis: Option<Axis>,
    pub severity: Severity,
    /// The measured quantity behind the finding; its unit depends on `kind`:
    /// noisy: counts rms; stuck: the constant counts; dead: the signal span ratio (measured /
    /// nominal-model span); saturated: smallest distance of a capture mean to a rail, counts;
    /// offset: baseline − zero-field counts; gain: gain × nominal; axes: degrees from nominal;
    /// residual: the sensor's normalised residual / the array median; moved: mm from the
    /// nominal position; drift: µT the offset moved from the first baseline to the last.
    pub value: Option<f64>,
    pub message: String,
}

/// Per-axis numbers behind the capture and fit checks (`None`: not measurable here).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct ChannelMetrics {
    /// Standard deviation over frames at rest (baseline if recorded, else the median over
    /// captures), counts.
    pub noise_counts: Option<f64>,
    /// Mean baseline reading, counts.
    pub baseline_counts: Option<f64>,
    /// Baseline − nominal zero-field counts.
    pub offset_counts: Option<f64>,
    /// Max − min of the capture means over the captures with a magnet pose, counts.
    pub signal_range_counts: Option<f64>,
    /// The same range predicted by the nominal model at the nominal poses, counts.
    pub predicted_range_counts: Option<f64>,
    /// The signal span ratio, `signal_range_counts / predicted_range_counts` (1 = the axis
    /// swings as much as the nominal model says; the dead-channel check). Not a gain: it also
    /// moves with the sensor's true position and axes. See [`Metric::SpanRatio`].
    pub span_ratio: Option<f64>,
    /// Smallest distance of any capture mean to an ADC rail, counts.
    pub headroom_counts: Option<f64>,
    /// Captures whose reading touches a rail (clipped frames).
    pub clipped_captures: usize,
    /// Gain × nominal: the fitted counts per tesla along this axis (norm of the gain row) over
    /// the rig's nominal counts per tesla. See [`Metric::GainRatio`].
    pub gain_ratio: Option<f64>,
    /// Angle between the fitted and the nominal axis direction, degrees.
    pub axis_error_deg: Option<f64>,
}

/// Whole-sensor numbers from the fit.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct SensorFitMetrics {
    /// Whether the fit estimated this sensor (false: excluded, nominal values kept).
    pub fitted: bool,
    /// The residual, as [`RESIDUAL_DEFINITION`] states (the one definition the Health screen,
    /// `magcal health` and the report show), counts rms.
    pub residual_rms_counts: Option<f64>,
    /// The residual normalised by what noise and the platform tolerance explain, over the
    /// median of the same over fitted sensors (1 = typical).
    pub residual_ratio: Option<f64>,
    /// Distance of the fitted from the nominal position, mm.
    pub position_shift_mm: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SensorHealth {
    pub id: u32,
    /// Index in the rig (and in the captures' channel order: channels 3·index … 3·index+2).
    #[serde(skip)]
    pub index: usize,
    /// The worst severity of the findings; `Ok` without findings.
    pub status: Severity,
    pub findings: Vec<Finding>,
    pub channels: [ChannelMetrics; 3],
    pub fit: Option<SensorFitMetrics>,
    /// The offset's drift over the session; `None` when the captures have fewer than two
    /// baselines (see [`HealthReport::drift`]).
    pub drift: Option<SensorDriftMetrics>,
}

impl SensorHealth {
    /// The findings about one axis (not those about the whole sensor).
    pub fn axis_findings(&self, axis: Axis) -> impl Iterator<Item = &Finding> {
        self.findings.iter().filter(move |f| f.axis == Some(axis))
    }

    pub fn has(&self, kind: FindingKind, axis: Option<Axis>, severity: Severity) -> bool {
        self.findings
            .iter()
            .any(|f| f.kind == kind && f.axis == axis && f.severity >= severity)
    }

    /// The worst severity of the findings of `kind`, if any.
    pub fn worst(&self, kind: FindingKind) -> Option<Severity> {
        self.findings
            .iter()
            .filter(|f| f.kind == kind)
            .map(|f| f.severity)
            .max()
    }

    /// One number per sensor for a sortable table (see [`Metric`]).
    pub fn metric(&self, metric: Metric) -> Option<f64> {
        let over = |f: &dyn Fn(&ChannelMetrics) -> Option<f64>, max: bool| {
            let vals = self.channels.iter().filter_map(f);
            if max {
                vals.reduce(f64::max)
            } else {
                vals.reduce(f64::min)
            }
        };
        match metric {
            Metric::Status => Some(self.status as u8 as f64),
            Metric::NoiseCounts => over(&|c| c.noise_counts, true),
            Metric::OffsetCounts => over(&|c| c.offset_counts.map(f64::abs), true),
            Metric::SpanRatio => over(&|c| c.span_ratio, false),
            Metric::HeadroomCounts => over(&|c| c.headroom_counts, false),
            // The axis farthest from nominal, either way.
            Metric::GainRatio => self
                .channels
                .iter()
                .filter_map(|c| c.gain_ratio)
                .max_by(|a, b| (a - 1.0).abs().total_cmp(&(b - 1.0).abs())),
            Metric::AxisErrorDeg => over(&|c| c.axis_error_deg, true),
            Metric::ResidualRmsCounts => self.fit.and_then(|f| f.residual_rms_counts),
            Metric::ResidualRatio => self.fit.and_then(|f| f.residual_ratio),
            Metric::PositionShiftMm => self.fit.and_then(|f| f.position_shift_mm),
            Metric::DriftUt => self.drift.map(|d| d.magnitude_ut),
        }
    }
}

/// Per-sensor numbers a table can sort by. Each is the worst over the sensor's axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Metric {
    /// 0 ok, 1 warn, 2 fail.
    Status,
    /// Largest noise of the three axes.
    NoiseCounts,
    /// Largest |baseline − zero-field| of the three axes.
    OffsetCounts,
    /// Smallest signal span ratio of the three axes.
    SpanRatio,
    /// Smallest headroom to a rail of the three axes.
    HeadroomCounts,
    /// The gain × nominal of the axis farthest from 1.
    GainRatio,
    /// Largest fitted-axis error of the three axes.
    AxisErrorDeg,
    ResidualRmsCounts,
    ResidualRatio,
    PositionShiftMm,
    /// The offset's drift over the session (length of the vector).
    DriftUt,
}

impl Metric {
    pub const ALL: [Metric; 11] = [
        Metric::Status,
        Metric::NoiseCounts,
        Metric::OffsetCounts,
        Metric::SpanRatio,
        Metric::HeadroomCounts,
        Metric::GainRatio,
        Metric::AxisErrorDeg,
        Metric::ResidualRmsCounts,
        Metric::ResidualRatio,
        Metric::PositionShiftMm,
        Metric::DriftUt,
    ];

    /// Column title, with the unit.
    pub fn label(self) -> &'static str {
        match self {
            Metric::Status => "status",
            Metric::NoiseCounts => "noise (counts)",
            Metric::OffsetCounts => "|offset| (counts)",
            Metric::SpanRatio => "signal span ratio",
            Metric::HeadroomCounts => "headroom (counts)",
            Metric::GainRatio => "gain (× nominal)",
            Metric::AxisErrorDeg => "axis error (°)",
            Metric::ResidualRmsCounts => "residual (counts rms)",
            Metric::ResidualRatio => "residual (× median)",
            Metric::PositionShiftMm => "moved (mm)",
            Metric::DriftUt => "drift (µT)",
        }
    }

    /// What the number is, in one line: the tooltip of the Health screen's column and the
    /// sentence of `magcal health` and the report (one wording everywhere).
    pub const fn description(self) -> &'static str {
        match self {
            Metric::Status => "The worst finding of the sensor: ok, warn or fail.",
            Metric::NoiseCounts => {
                "Spread over frames at rest, counts rms (worst axis); a healthy channel shows 1–2."
            }
            Metric::OffsetCounts => {
                "|Baseline − nominal zero-field counts| (worst axis): ADC offset plus background field."
            }
            Metric::SpanRatio => {
                "Signal span ratio: max − min of the capture means across the poses over the same \
                 span predicted by the nominal model (smallest axis); the dead-channel check, not a \
                 gain (it also moves with the true position and axes)."
            }
            Metric::HeadroomCounts => {
                "Smallest distance of a capture mean to an ADC rail, counts (worst axis)."
            }
            Metric::GainRatio => GAIN_DEFINITION,
            Metric::AxisErrorDeg => {
                "Angle between the fitted and the nominal axis direction, degrees (worst axis)."
            }
            Metric::ResidualRmsCounts => RESIDUAL_DEFINITION,
            Metric::ResidualRatio => {
                "The residual normalised by what noise and the placement tolerance explain, over \
                 the median of the same over the fitted sensors (1 = typical)."
            }
            Metric::PositionShiftMm => {
                "Distance of the fitted from the nominal position, mm (the mounting tolerance \
                 is checked on it)."
            }
            Metric::DriftUt => DRIFT_DEFINITION,
        }
    }
}

/// The one definition of a sensor's residual, stated wherever it is shown.
pub const RESIDUAL_DEFINITION: &str = "Residual: RMS over the sensor's used channels and the \
     fit's poses and freehand frames (outlier poses left out) of measured − predicted counts, \
     baseline subtracted, with the calibrated model at the fit's own estimate of each pose \
     (at the pose as placed when the fit has none; a freehand frame where the model locates \
     it).";

/// The one gain metric, stated wherever it is shown.
pub const GAIN_DEFINITION: &str = "Gain × nominal: the fitted counts per tesla along the axis \
     (norm of its gain row) over the rig's nominal counts per tesla; 1 = as designed, units \
     vary ±10 % (the axis farthest from 1 in a sensor's row).";

/// The check of one non-baseline capture.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PoseHealth {
    /// Index over the non-baseline captures in file order, from 0.
    pub index: usize,
    /// Index into `CaptureSet::captures` (baselines counted).
    #[serde(skip)]
    pub capture_index: usize,
    /// `pose` (calibration) or `test` (held out).
    #[serde(rename = "capture")]
    pub capture_kind: StepKind,
    #[serde(skip)]
    pub pose: Option<MagnetPose>,
    pub status: Severity,
    /// Always `"outlier"`: the pose check is whether its residual stands out.
    pub kind: &'static str,
    /// The pose's normalised residual / the median over poses (`None`: not checked).
    pub value: Option<f64>,
    /// RMS of (measured − predicted) signal over the used channels, counts.
    pub residual_rms_counts: Option<f64>,
    /// Where the magnet seems to have been, relative to the nominal pose, mm.
    pub apparent_shift_mm: Option<f64>,
    /// The angle between the apparent and the nominal magnet direction, degrees.
    pub apparent_tilt_deg: Option<f64>,
    /// Whether recapturing this pose is advised.
    pub recapture: bool,
    pub message: String,
}

impl PoseHealth {
    /// A capture listed but not yet checked: no figure, status ok until a check grades it.
    pub fn unchecked(
        index: usize,
        capture_index: usize,
        capture_kind: StepKind,
        pose: Option<MagnetPose>,
        message: impl Into<String>,
    ) -> PoseHealth {
        PoseHealth {
            index,
            capture_index,
            capture_kind,
            pose,
            status: Severity::Ok,
            kind: "outlier",
            value: None,
            residual_rms_counts: None,
            apparent_shift_mm: None,
            apparent_tilt_deg: None,
            recapture: false,
            message: message.into(),
        }
    }
}

/// A fitted array to check the captures against.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    pub model: ArrayModel,
    /// Sensor ids the fit did not estimate (they keep nominal values).
    pub unfitted_sensors: Vec<u32>,
    /// Where the fit comes from, for the report ("default fit (joint)", "bundle x.toml"),
    /// with a freehand fit's frame named ([`Fit::source_name`]).
    pub source: String,
    /// The fit's own estimate of where the magnet was (the moment's pose), by index into
    /// `CaptureSet::captures`; `None` for a capture it did not estimate (a baseline, a `test`
    /// row, a pose or frame it left out). Empty when the fit has no poses of its own (a bundle
    /// loaded from a file, a method that takes the poses as placed). Residuals are taken at
    /// these poses; elsewhere at the nominal pose, and a freehand frame where the fit's model
    /// locates it.
    pub poses: Vec<Option<MagnetPose>>,
}

impl Fit {
    /// The one name of a fit: `source`, and for a freehand fit its frame (SPEC §6.2):
    /// "bundle x.toml (freehand, frame: 3 anchor poses)".
    pub fn source_name(source: &str, frame: Option<&str>) -> String {
        match frame {
            Some(frame) => format!("{source} ({})", crate::fit_history::frame_words(frame)),
            None => source.to_string(),
        }
    }

    /// The fit of a calibration `result` run on `input`, made of `captures`, with its poses
    /// (the bundle adjustment's refined poses; none for the other methods); `frame` is a
    /// freehand fit's (its bundle's `frame`), `None` for the platform's poses.
    pub fn from_calibration(
        result: &CalibrationResult,
        input: &CalibrationInput,
        captures: &CaptureSet,
        frame: Option<&str>,
        source: impl Into<String>,
    ) -> Fit {
        Fit {
            model: result.array_model(),
            unfitted_sensors: result
                .sensors
                .iter()
                .filter(|s| !s.fitted)
                .map(|s| s.id)
                .collect(),
            source: Fit::source_name(&source.into(), frame),
            poses: poses_by_capture(result, input, captures),
        }
    }

    /// The fit of a freehand fit of `captures` (the recording it ran on), its frame named as
    /// its bundle names it.
    pub fn from_freehand(
        fit: &crate::calibration::freehand::FreehandFit,
        captures: &CaptureSet,
        source: impl Into<String>,
    ) -> Fit {
        Fit::from_calibration(
            &fit.result,
            &fit.input,
            captures,
            Some(&fit.frame.describe(fit.anchors)),
            source,
        )
    }

    /// The fit stored in a calibration bundle (checked against the rig by the caller with
    /// [`CalibrationBundle::check_rig`]); a bundle carries no poses.
    pub fn from_bundle(bundle: &CalibrationBundle, source: impl Into<String>) -> Fit {
        Fit {
            model: bundle.to_array_model(),
            unfitted_sensors: bundle
                .sensors
                .iter()
                .filter(|s| !s.fitted)
                .map(|s| s.id)
                .collect(),
            source: Fit::source_name(&source.into(), bundle.frame.as_deref()),
            poses: Vec::new(),
        }
    }
}

/// `result`'s refined poses by capture index. A fit's input poses are the captures'
/// calibration rows and freehand frames in file order, some left out, each with its capture's
/// mean counts: so each input pose is read from the next such capture with the same readings
/// (a capture changed since the fit matches none, and its pose is not used).
fn poses_by_capture(
    result: &CalibrationResult,
    input: &CalibrationInput,
    captures: &CaptureSet,
) -> Vec<Option<MagnetPose>> {
    if result.refined_poses.is_empty() {
        return Vec::new();
    }
    let mut capture_of_input = vec![None; input.poses.len()];
    let mut next = 0;
    for (k, observation) in input.poses.iter().enumerate() {
        let found = captures.captures[next..]
            .iter()
            .position(|c| fit::enters_fit(c.kind) && c.mean_counts == observation.raw_counts);
        if let Some(offset) = found {
            capture_of_input[k] = Some(next + offset);
            next += offset + 1;
        }
    }
    let mut poses = vec![None; captures.captures.len()];
    for refined in &result.refined_poses {
        if let Some(Some(c)) = capture_of_input.get(refined.index) {
            poses[*c] = Some(refined.pose);
        }
    }
    poses
}

/// The numbers that decide warn and fail. Defaults and why:
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Thresholds {
    /// Noise above which a channel is flagged: a healthy HMC1043 chain shows 1–2 counts rms
    /// (SPEC §1), so 3 is unusual and 6 (3–6× healthy) degrades every fix near the sensor.
    pub noise_warn_counts: f64,
    pub noise_fail_counts: f64,
    /// The same for a rig whose link sends µT (SPEC §11.1), where a count is whatever
    /// `ut_per_count` says: digital magnetometers show 0.03–0.5 µT rms (MMC5983 0.04,
    /// LIS3MDL 0.3, BMM150 0.3–0.6 at their usual rates), so 1 µT is unusual and 2 µT
    /// degrades every fix near the sensor ([`Thresholds::noise_limits_counts`]).
    pub noise_warn_ut: f64,
    pub noise_fail_ut: f64,
    /// Measured / nominal signal range across poses below which a channel is flagged as not
    /// responding. Healthy channels stay within ~0.6–1.6 (gains ±25 %, positions ±6 mm, axes
    /// a few degrees); a dead axis shows only noise (≪ 0.05).
    pub response_warn_ratio: f64,
    pub response_fail_ratio: f64,
    /// Below this predicted range (counts) the dead check cannot tell (magnet too far).
    pub min_predicted_range_counts: f64,
    /// A capture mean this close to a rail (counts; widened to 3 σ of the capture's spread)
    /// means clipped frames.
    pub rail_margin_counts: f64,
    /// Headroom (counts) under which a channel is warned about: 600 counts ≈ 10 µT, less than
    /// the field of the magnet at 15 cm.
    pub headroom_warn_counts: f64,
    /// |baseline − zero-field| above which the offset is flagged. The Earth's field alone is
    /// up to ±50 µT × 60.8 counts/µT ≈ 3040 counts on one axis, plus tens of counts of ADC
    /// offset and a few µT of local distortion, so 4000 (≈ 66 µT) is more than a healthy
    /// channel shows and 8000 (≈ 130 µT) cannot be the background.
    pub offset_warn_counts: f64,
    pub offset_fail_counts: f64,
    /// |fitted / nominal gain − 1| above which a gain is flagged. Units vary ±10 % (SPEC §1);
    /// beyond 30 % something is wrong; beyond 60 % the bridge or amplifier is broken.
    pub gain_warn_fraction: f64,
    pub gain_fail_fraction: f64,
    /// The angular mounting tolerance: a fitted axis farther than this from nominal is
    /// flagged (warn). SPEC §4 puts true axes "a few degrees" off nominal, so 10° is
    /// a bent mount, not the spread of a good one (`magcal health --mount-tolerance-deg`).
    pub mount_tolerance_deg: f64,
    /// Beyond this the axis is a wrong mount (backwards, swapped axes): fail.
    pub axis_fail_deg: f64,
    /// The positional mounting tolerance, mm: a sensor whose fitted position is farther than
    /// this from nominal has moved (warn; fail beyond [`MOVED_FAIL_FACTOR`] × it). SPEC §4
    /// puts true positions "several millimetres" off nominal; the simulator draws them with
    /// 6 mm rms per axis, so a good mount is typically 10 mm off in 3-D and 99 % of good
    /// mounts stay within 20 mm (the 3-D offset follows a χ distribution with 3 degrees of
    /// freedom: 3.37 σ at 99 %). Beyond 20 mm the sensor is more likely moved than mounted
    /// so; a tighter default would flag a third of a healthy array
    /// (`magcal health --mount-tolerance-mm`).
    pub mount_tolerance_mm: f64,
    /// A sensor's residual rms above this multiple of the array median is flagged.
    pub residual_warn_ratio: f64,
    pub residual_fail_ratio: f64,
    /// A pose's normalised residual above this multiple of the median over poses is flagged
    /// (and recapture advised).
    pub pose_warn_ratio: f64,
    pub pose_fail_ratio: f64,
    /// A pose whose readings put the magnet farther than this from its nominal pose fails
    /// whatever its ratio: the capture check's tolerance ([`crate::capture_check`], one rule
    /// before and after the fact; `magcal health --pose-tolerance-mm/-deg`).
    pub pose_tolerance: crate::capture_check::PoseTolerance,
    /// [`assess_with_default_fit`] refits without the calibration poses above this ratio to
    /// see whether they are outliers the first fit partly absorbed (healthy poses stay under
    /// ~2).
    pub pose_suspect_ratio: f64,
    /// Platform tolerance used to normalise pose residuals (SPEC §5: ~0.5 mm, 0.5°).
    pub placement_sigma_m: f64,
    pub placement_sigma_rad: f64,
    /// A sensor's drift magnitude more than this many robust σ (1.4826 × MAD over the array)
    /// above the array's median is flagged (warn), and more than `drift_fail_sigmas` fails.
    /// Peers whose drifts are independent and normal per axis have Maxwell-distributed
    /// magnitudes, the widest spread a healthy array shows. Measured on 20 000 such 32-sensor
    /// arrays, the largest sensor stands 5 σ above the median in 1.4 % of them, 6 σ in 0.25 %,
    /// 10 σ in none; with a common warm-up three times the spread, 0.06 % pass 6 σ. The core
    /// test `health_drift::healthy_drift_spread_rarely_flags` measures the same on simulated
    /// sessions through the whole check.
    pub drift_warn_sigmas: f64,
    pub drift_fail_sigmas: f64,
    /// And it must exceed the median by at least this much (µT): 0.1 µT ≈ 6 counts, a few
    /// times one reading's noise and about ten times the noise of a drift measured between
    /// two 20-frame baselines (1.5 counts / √20 × √2 per axis ≈ 0.008 µT; the largest of 32
    /// such noise drifts in simulated sessions is 0.023–0.028 µT), so a quiet array whose
    /// drifts are all noise (MAD near 0) flags nothing.
    pub drift_warn_floor_ut: f64,
    /// A failure must exceed the median by at least this much (µT): 1 µT is the magnet's
    /// field about 30 cm away broadside (SPEC §1: 59 µT on its axis at 10 cm), the far edge
    /// of the working volume, so an offset error that large hides the magnet there.
    pub drift_fail_floor_ut: f64,
    /// And its drift must exceed this many σ of its own measurement noise (per axis: the
    /// channel's noise at rest × √(2 / baseline frames)), so a noisy channel's baselines are
    /// not read as drift: the length of a pure-noise 3-D vector passes 5 σ about once in
    /// 70 000 (χ with 3 degrees of freedom).
    pub drift_noise_sigmas: f64,
}

impl Default for Thresholds {
    fn default() -> Self {
        Self {
            noise_warn_counts: 3.0,
            noise_fail_counts: 6.0,
            noise_warn_ut: 1.0,
            noise_fail_ut: 2.0,
            response_warn_ratio: 0.3,
            response_fail_ratio: 0.1,
            min_predicted_range_counts: 50.0,
            rail_margin_counts: 10.0,
            headroom_warn_counts: 600.0,
            offset_warn_counts: 4000.0,
            offset_fail_counts: 8000.0,
            gain_warn_fraction: 0.30,
            gain_fail_fraction: 0.60,
            mount_tolerance_deg: 10.0,
            axis_fail_deg: 30.0,
            mount_tolerance_mm: 20.0,
            residual_warn_ratio: 3.0,
            residual_fail_ratio: 6.0,
            pose_warn_ratio: 3.0,
            pose_fail_ratio: 6.0,
            pose_tolerance: crate::capture_check::PoseTolerance::default(),
            pose_suspect_ratio: 2.5,
            placement_sigma_m: 0.0005,
            placement_sigma_rad: 0.5f64.to_radians(),
            drift_warn_sigmas: 6.0,
            drift_fail_sigmas: 10.0,
            drift_warn_floor_ut: 0.1,
            drift_fail_floor_ut: 1.0,
            drift_noise_sigmas: 5.0,
        }
    }
}

impl HealthReport {
    /// Puts the protocol's words for its fixture in the messages (a failed pose's "the magnet
    /// was …"); without a `[fixture]` the neutral words stay.
    pub fn use_fixture_words(&mut self, fixture: &crate::protocol::Fixture) {
        let Some(hint) = &fixture.misplacement_hint else {
            return;
        };
        for p in &mut self.poses {
            p.message = p.message.replace(fit::NEUTRAL_MISPLACEMENT_HINT, hint);
        }
    }
}

/// The noise per channel from `fit`'s residuals on the captures' poses (the model's offsets,
/// or the session's drift-interpolated baselines when it has them).
fn estimated_noise_of(fit: &Fit, captures: &CaptureSet, rig: &Rig) -> Option<Vec<f64>> {
    let offsets = fit.model.predict_raw_counts(None);
    let posed: Vec<(MagnetPose, &crate::captures::Capture)> = captures
        .captures
        .iter()
        .filter(|c| c.kind != crate::protocol::StepKind::Baseline)
        .filter_map(|c| c.pose.map(|p| (p, c)))
        .collect();
    let readings: Vec<crate::estimated_noise::Reading> = posed
        .iter()
        .map(|(pose, c)| crate::estimated_noise::Reading {
            pose,
            raw_counts: &c.mean_counts,
            offset_counts: &offsets,
            frames: c.n_frames,
        })
        .collect();
    crate::estimated_noise::noise_from_residuals(&fit.model, &readings, Some(&rig.readout))
}

impl Thresholds {
    /// The noise limits (warn, fail) in counts for a rig shown in `unit`: the counts limits
    /// for a link that sends counts, the µT limits turned into counts for a µT link.
    pub fn noise_limits_counts(&self, unit: crate::display_unit::DisplayUnit) -> (f64, f64) {
        if unit.is_counts() {
            (self.noise_warn_counts, self.noise_fail_counts)
        } else {
            (
                unit.to_counts(self.noise_warn_ut),
                unit.to_counts(self.noise_fail_ut),
            )
        }
    }

    /// What a healthy channel's noise is, in the rig's words ("1–2" counts as ever; "under
    /// 1.00 µT" for a µT link).
    pub fn healthy_noise_text(&self, unit: crate::display_unit::DisplayUnit) -> String {
        if unit.is_counts() {
            "1–2".to_string()
        } else {
            format!("under {}", unit.format(self.noise_limits_counts(unit).0, 1))
        }
    }
}

/// A sensor farther than this many mounting tolerances from nominal fails the moved check:
/// at 2 × 20 mm it is not where the rig file says (wrong slot, swapped id), whatever the fit
/// made of it.
pub const MOVED_FAIL_FACTOR: f64 = 2.0;

/// What a fit of the report used.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitSummary {
    pub source: String,
    /// Median sensor residual rms over fitted sensors, counts.
    pub median_residual_rms_counts: Option<f64>,
}

/// How many items (sensors or poses) have each status, and how many were not checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct StatusCounts {
    pub ok: usize,
    pub warn: usize,
    pub fail: usize,
    pub unchecked: usize,
}

impl StatusCounts {
    fn add(&mut self, severity: Severity) {
        match severity {
            Severity::Ok => self.ok += 1,
            Severity::Warn => self.warn += 1,
            Severity::Fail => self.fail += 1,
        }
    }

    /// "12 ok, 1 warn, 0 fail" and ", 3 not checked" when some were not: the one wording of
    /// `magcal health` and the Health screen.
    pub fn describe(&self) -> String {
        let mut text = format!("{} ok, {} warn, {} fail", self.ok, self.warn, self.fail);
        if self.unchecked > 0 {
            text.push_str(&format!(", {} not checked", self.unchecked));
        }
        text
    }
}

/// The health of a whole array and session.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HealthReport {
    pub sensors: Vec<SensorHealth>,
    pub poses: Vec<PoseHealth>,
    /// The fit the fit-based findings come from; `None`: capture checks only.
    pub fit: Option<FitSummary>,
    /// Things the reader should know (checks skipped and why, what the fit excluded).
    pub notes: Vec<String>,
    /// The drift check: what each sensor's drift was compared against, or why it was skipped.
    pub drift: DriftSummary,
    #[serde(skip)]
    pub thresholds: Thresholds,
}

impl HealthReport {
    /// The worst status over sensors and poses.
    pub fn status(&self) -> Severity {
        self.sensors
            .iter()
            .map(|s| s.status)
            .chain(self.poses.iter().map(|p| p.status))
            .max()
            .unwrap_or(Severity::Ok)
    }

    /// Why this report does not pass a strict check (`magcal health --strict`), one reason
    /// each; empty when it passes. A report passes only when the fit-based checks ran and
    /// checked the poses, and no sensor or pose fails: "ok" must not mean "not checked".
    pub fn strict_failures(&self) -> Vec<String> {
        let mut out = Vec::new();
        let failed_sensors: Vec<String> = self
            .sensors
            .iter()
            .filter(|s| s.status == Severity::Fail)
            .map(|s| s.id.to_string())
            .collect();
        if !failed_sensors.is_empty() {
            out.push(format!("sensors [{}] fail", failed_sensors.join(", ")));
        }
        let failed_poses: Vec<String> = self
            .poses
            .iter()
            .filter(|p| p.status == Severity::Fail)
            .map(|p| p.index.to_string())
            .collect();
        if !failed_poses.is_empty() {
            out.push(format!("poses [{}] fail", failed_poses.join(", ")));
        }
        match &self.fit {
            None => out.push("no fit: the gain, axis, residual and pose checks did not run".into()),
            Some(fit) => {
                let checked = self.poses.iter().filter(|p| p.value.is_some()).count();
                if checked == 0 && !self.poses.is_empty() {
                    out.push(format!(
                        "0 of {} poses checked against the fit ({})",
                        self.poses.len(),
                        fit.source
                    ));
                }
            }
        }
        out
    }

    pub fn sensor(&self, id: u32) -> Option<&SensorHealth> {
        self.sensors.iter().find(|s| s.id == id)
    }

    pub fn pose(&self, index: usize) -> Option<&PoseHealth> {
        self.poses.get(index)
    }

    /// Number of sensors and poses at each severity, and the poses no check could grade
    /// (no fit, no magnet pose, too few usable channels): those are "not checked", never
    /// "ok". A sensor always has a status from the capture checks.
    pub fn counts(&self) -> (StatusCounts, StatusCounts) {
        let mut sensors = StatusCounts::default();
        for s in &self.sensors {
            sensors.add(s.status);
        }
        let mut poses = StatusCounts::default();
        for p in &self.poses {
            // A failed pose is graded even without a ratio; an ok one without it is not.
            if p.value.is_none() && p.status == Severity::Ok {
                poses.unchecked += 1;
            } else {
                poses.add(p.status);
            }
        }
        (sensors, poses)
    }

    /// What to exclude from the fit and localization: every sensor with a failed finding about
    /// the whole sensor or about two or more axes; otherwise every failed axis as a channel;
    /// every failed pose. The reason is the finding's sentence.
    pub fn suggested_exclusions(&self) -> SuggestedExclusions {
        let mut items = Vec::new();
        for s in &self.sensors {
            // An uncalibrated sensor is already out of the fit: nothing to suggest for it.
            let fails: Vec<&Finding> = s
                .findings
                .iter()
                .filter(|f| f.severity == Severity::Fail && f.kind != FindingKind::Uncalibrated)
                .collect();
            if fails.is_empty() {
                continue;
            }
            let mut axes: Vec<Axis> = fails.iter().filter_map(|f| f.axis).collect();
            axes.sort_unstable();
            axes.dedup();
            let whole = fails.iter().any(|f| f.axis.is_none()) || axes.len() >= 2;
            if whole {
                // One line naming every failed check, then the first check's sentence.
                let mut kinds: Vec<String> = Vec::new();
                for f in &fails {
                    let name = f.kind.as_str();
                    let axes: String = fails
                        .iter()
                        .filter(|g| g.kind == f.kind)
                        .filter_map(|g| g.axis.map(Axis::as_str))
                        .collect::<Vec<_>>()
                        .join(" ");
                    let entry = if axes.is_empty() {
                        name.to_string()
                    } else {
                        format!("{name} ({axes})")
                    };
                    if !kinds.contains(&entry) {
                        kinds.push(entry);
                    }
                }
                // What it is excluded for, and its findings as they were (the refit without
                // it has none of its own): the reason the Health screen and `magcal health`
                // show for an excluded sensor.
                let reason = format!(
                    "{}. Sensor {} failed the {} check{}. {}",
                    exclusion_reason(s, &self.thresholds),
                    s.id,
                    kinds.join(", "),
                    if kinds.len() > 1 { "s" } else { "" },
                    fails[0].message
                );
                items.push(SuggestedExclusion {
                    target: ExclusionTarget::Sensor { id: s.id },
                    reason,
                });
            } else {
                for axis in axes {
                    let reason = fails
                        .iter()
                        .filter(|f| f.axis == Some(axis))
                        .map(|f| f.message.as_str())
                        .collect::<Vec<_>>()
                        .join(" ");
                    items.push(SuggestedExclusion {
                        target: ExclusionTarget::Channel {
                            index: 3 * s.index + axis.index(),
                        },
                        reason,
                    });
                }
            }
        }
        for p in &self.poses {
            if p.status == Severity::Fail {
                items.push(SuggestedExclusion {
                    target: ExclusionTarget::Pose { index: p.index },
                    reason: p.message.clone(),
                });
            }
        }
        SuggestedExclusions { items }
    }

    /// The JSON document of `magcal health --json` (its findings per sensor and pose, plus
    /// metrics, notes and the suggested exclusions).
    pub fn to_json(&self) -> serde_json::Value {
        let mut value = serde_json::to_value(self).unwrap_or(serde_json::Value::Null);
        if let serde_json::Value::Object(map) = &mut value {
            map.insert(
                "status".into(),
                serde_json::Value::String(self.status().as_str().into()),
            );
            map.insert(
                "exclusions".into(),
                serde_json::to_value(self.suggested_exclusions().items)
                    .unwrap_or(serde_json::Value::Null),
            );
            // What the numbers mean and the tolerances they were checked with.
            map.insert("residual_definition".into(), RESIDUAL_DEFINITION.into());
            map.insert("gain_definition".into(), GAIN_DEFINITION.into());
            map.insert("drift_definition".into(), DRIFT_DEFINITION.into());
            map.insert(
                "mount_tolerance_mm".into(),
                self.thresholds.mount_tolerance_mm.into(),
            );
            map.insert(
                "mount_tolerance_deg".into(),
                self.thresholds.mount_tolerance_deg.into(),
            );
        }
        value
    }
}

/// Checks the captures (and the fit, when given) of an array described by `rig`.
pub fn assess(
    rig: &Rig,
    captures: &CaptureSet,
    fit: Option<&Fit>,
    thresholds: &Thresholds,
) -> Result<HealthReport, HealthError> {
    validate(rig, captures)?;
    // Captures without a spread (one reading per pose): the noise from the fit's residuals.
    let estimated_noise = fit
        .filter(|f| !captures.has_std() && f.model.sensors.len() == rig.sensor_count())
        .and_then(|f| estimated_noise_of(f, captures, rig));
    let mut report =
        checks::capture_report_with_noise(rig, captures, thresholds, estimated_noise.as_deref());
    drift::add_drift_findings(&mut report, rig, captures, thresholds);
    if let Some(fit) = fit {
        if fit.model.sensors.len() != rig.sensor_count() {
            return Err(HealthError::FitSensorCount {
                got: fit.model.sensors.len(),
                expected: rig.sensor_count(),
            });
        }
        if fit
            .model
            .sensors
            .iter()
            .all(|s| fit.unfitted_sensors.contains(&s.id))
        {
            return Err(HealthError::NothingFitted {
                fit: fit.source.clone(),
                sensors: fit.model.sensors.len(),
            });
        }
        fit::add_fit_findings(&mut report, rig, captures, fit, thresholds);
        add_uncalibrated_findings(&mut report, fit);
    } else {
        for p in &mut report.poses {
            p.message = "Not checked: the pose check needs a fitted array.".into();
        }
        report
            .notes
            .push("No fit: gain, axes, residual and pose checks were not run.".into());
    }
    for s in &mut report.sensors {
        s.status = s
            .findings
            .iter()
            .map(|f| f.severity)
            .max()
            .unwrap_or(Severity::Ok);
    }
    Ok(report)
}

/// Every sensor the fit does not calibrate (not fitted, or every channel excluded) is a
/// finding: every fix leaves it out. A failure for each when fewer than
/// [`crate::rig::MIN_SENSORS`] sensors are calibrated (the fit cannot locate the magnet, the
/// localization rule [`ArrayModel::usable_sensor_count`]), a warning otherwise.
fn add_uncalibrated_findings(report: &mut HealthReport, fit: &Fit) {
    let calibrated = |index: usize, id: u32| {
        !fit.unfitted_sensors.contains(&id)
            && (0..3).any(|a| fit.model.is_channel_used(3 * index + a))
    };
    let total = report.sensors.len();
    let left = report
        .sensors
        .iter()
        .filter(|s| calibrated(s.index, s.id))
        .count();
    let needed = crate::rig::MIN_SENSORS;
    let (severity, consequence) = if left < needed {
        (
            Severity::Fail,
            format!("localization needs at least {needed}, so this fit cannot locate the magnet"),
        )
    } else {
        (
            Severity::Warn,
            "fixes use the others; refit once the sensor is repaired".to_string(),
        )
    };
    for s in &mut report.sensors {
        if calibrated(s.index, s.id) {
            continue;
        }
        s.findings.push(Finding {
            kind: FindingKind::Uncalibrated,
            axis: None,
            severity,
            value: None,
            message: format!(
                "Sensor {} is not calibrated by {} (not fitted, or all its channels excluded), \
                 so every fix leaves it out: {left} of {total} sensors are calibrated; \
                 {consequence}.",
                s.id, fit.source
            ),
        });
    }
}

/// What [`assess_with_default_fit`] returns: the report, and the fit behind its fit-based
/// findings with the input it was run on (exclusions applied). The calibration's
/// `exclusions` carry the health reasons, so `CalibrationBundle::from_result(&calibration,
/// &input)` records what was excluded and why.
#[derive(Debug, Clone)]
pub struct DefaultFitAssessment {
    pub report: HealthReport,
    pub input: CalibrationInput,
    pub calibration: CalibrationResult,
}

/// Checks the captures, then fits the array the default way and checks the fit:
/// 1. the capture checks; their failed sensors and channels are left out of the fit;
/// 2. a fit with `options`, and the fit checks on it;
/// 3. when calibration poses look suspicious (normalised residual above
///    [`Thresholds::pose_suspect_ratio`] × the median), a second fit without them; those that
///    then fail are the outliers, and the report comes from a fit without exactly those (so a
///    misplaced pose neither bends the sensors near it nor hides its own residual).
///
/// `progress` sees every step of both fits and can cancel them.
pub fn assess_with_default_fit(
    rig: &Rig,
    captures: &CaptureSet,
    thresholds: &Thresholds,
    options: &FitOptions,
    progress: &mut dyn FnMut(&FitProgress) -> ControlFlow<()>,
) -> Result<DefaultFitAssessment, HealthError> {
    let pre = assess(rig, captures, None, thresholds)?;
    let capture_exclusions = pre.suggested_exclusions();
    // Without a baseline the fit estimates the offsets (the one rule: `OffsetsMode::Auto`).
    let mut input =
        CalibrationInput::from_captures_with(rig, captures, calibration::OffsetsMode::Auto)?;
    input.apply_exclusions(&capture_exclusions, captures);
    let source = format!("the default fit ({}) of these captures", options.method);
    let mut fit_and_check = |input: &CalibrationInput| -> Result<_, HealthError> {
        let calibration = calibration::calibrate(input, options, progress)?;
        let fit = Fit::from_calibration(&calibration, input, captures, None, &source);
        let report = assess(rig, captures, Some(&fit), thresholds)?;
        Ok((calibration, report))
    };
    let (mut calibration, mut report) = fit_and_check(&input)?;
    // A misplaced pose bends the sensors near it towards itself, which hides part of its
    // residual; so suspicious poses are confirmed by a fit without them.
    let suspects = |report: &HealthReport, above: f64| -> Vec<usize> {
        report
            .poses
            .iter()
            // A misplaced pose the bundle adjustment moved to its readings fits well there,
            // but fails the placement check: a suspect too.
            .filter(|p| {
                p.capture_kind == StepKind::Pose
                    && (p.value.is_some_and(|v| v > above) || p.status == Severity::Fail)
            })
            .map(|p| p.index)
            .collect()
    };
    let candidates = suspects(&report, thresholds.pose_suspect_ratio);
    let mut refit_without = Vec::new();
    if !candidates.is_empty() {
        let without = |poses: &[usize]| {
            let mut trial = input.clone();
            trial.excluded_poses.extend(poses.iter().filter_map(|&i| {
                calibration_pose_index_map(captures)
                    .get(i)
                    .copied()
                    .flatten()
            }));
            trial.excluded_poses.sort_unstable();
            trial.excluded_poses.dedup();
            trial
        };
        let trial = without(&candidates);
        // Too few poses left: keep the first fit.
        if let Ok((cal_b, report_b)) = fit_and_check(&trial) {
            let confirmed = suspects(&report_b, thresholds.pose_fail_ratio);
            if confirmed == candidates {
                (calibration, report, input) = (cal_b, report_b, trial);
                refit_without = confirmed;
            } else if !confirmed.is_empty() {
                let trial = without(&confirmed);
                if let Ok((cal_c, report_c)) = fit_and_check(&trial) {
                    (calibration, report, input) = (cal_c, report_c, trial);
                    refit_without = confirmed;
                }
            }
        }
    }
    // The bundle written from this fit should say why each item was left out.
    let mut used = capture_exclusions.clone();
    used.items
        .retain(|e| !matches!(e.target, ExclusionTarget::Pose { .. }));
    used.items.extend(
        report
            .poses
            .iter()
            .filter(|p| refit_without.contains(&p.index))
            .map(|p| SuggestedExclusion {
                target: ExclusionTarget::Pose { index: p.index },
                reason: p.message.clone(),
            }),
    );
    used.record_reasons(&mut calibration.exclusions, captures);
    report
        .notes
        .extend(estimates::calibration_notes(&calibration));
    let mut left_out: Vec<String> = capture_exclusions
        .items
        .iter()
        .filter(|e| !matches!(e.target, ExclusionTarget::Pose { .. }))
        .map(|e| describe_target(&e.target, rig))
        .collect();
    left_out.extend(refit_without.iter().map(|i| format!("pose {i}")));
    report.notes.push(if left_out.is_empty() {
        format!("Gain, axes, residual and pose checks come from {source}.")
    } else {
        format!(
            "Gain, axes, residual and pose checks come from {source}, which left out {} \
             (failed checks).",
            left_out.join(", ")
        )
    });
    Ok(DefaultFitAssessment {
        report,
        input,
        calibration,
    })
}

fn validate(rig: &Rig, captures: &CaptureSet) -> Result<(), HealthError> {
    let n = rig.sensor_count();
    if captures.sensor_count != n {
        return Err(HealthError::SensorCountMismatch {
            rig_name: rig.name.clone(),
            rig: n,
            captures: captures.sensor_count,
        });
    }
    for (index, c) in captures.captures.iter().enumerate() {
        if c.mean_counts.len() != 3 * n {
            return Err(HealthError::CaptureLength {
                index,
                what: "mean",
                got: c.mean_counts.len(),
                expected: 3 * n,
            });
        }
        if let Some(s) = &c.std_counts
            && s.len() != 3 * n
        {
            return Err(HealthError::CaptureLength {
                index,
                what: "std",
                got: s.len(),
                expected: 3 * n,
            });
        }
    }
    Ok(())
}

/// `s05 y` style name of a channel of a sensor id.
pub(crate) fn channel_label(id: u32, axis: Axis) -> String {
    format!("Sensor {id} {}", axis.as_str())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn finding(kind: FindingKind, axis: Option<Axis>, severity: Severity) -> Finding {
        Finding {
            kind,
            axis,
            severity,
            value: Some(1.0),
            message: format!("{} {:?}", kind.as_str(), axis),
        }
    }

    fn sensor(id: u32, index: usize, findings: Vec<Finding>) -> SensorHealth {
        SensorHealth {
            id,
            index,
            status: findings
                .iter()
                .map(|f| f.severity)
                .max()
                .unwrap_or(Severity::Ok),
            findings,
            channels: [ChannelMetrics::default(); 3],
            fit: None,
            drift: None,
        }
    }

    #[test]
    fn exclusions_follow_the_failed_findings() {
        let report = HealthReport {
            sensors: vec![
                // One failed axis: the channel.
                sensor(
                    1,
                    0,
                    vec![
                        finding(FindingKind::Dead, Some(Axis::Y), Severity::Fail),
                        finding(FindingKind::Offset, Some(Axis::X), Severity::Warn),
                    ],
                ),
                // Two failed axes: the sensor.
                sensor(
                    2,
                    1,
                    vec![
                        finding(FindingKind::Saturated, Some(Axis::X), Severity::Fail),
                        finding(FindingKind::Offset, Some(Axis::Z), Severity::Fail),
                    ],
                ),
                // A whole-sensor failure: the sensor.
                sensor(
                    3,
                    2,
                    vec![finding(FindingKind::Noisy, None, Severity::Fail)],
                ),
                // Warnings only: nothing.
                sensor(
                    4,
                    3,
                    vec![finding(FindingKind::Gain, Some(Axis::Z), Severity::Warn)],
                ),
            ],
            poses: Vec::new(),
            fit: None,
            notes: Vec::new(),
            drift: DriftSummary::default(),
            thresholds: Thresholds::default(),
        };
        let ex = report.suggested_exclusions();
        assert_eq!(ex.channels(), vec![1]);
        assert_eq!(ex.sensor_ids(), vec![2, 3]);
        // What it is excluded for and its findings then (shown once it is excluded), then
        // the checks' sentence.
        let reason = &ex.items[1].reason;
        assert!(
            reason.starts_with("saturated x (findings before exclusion: fail saturated x, fail offset z). Sensor 2 failed the saturated (x), offset (z) checks."),
            "{reason}"
        );
        assert_eq!(report.status(), Severity::Fail);
        let (sensors, _) = report.counts();
        assert_eq!((sensors.ok, sensors.warn, sensors.fail), (0, 1, 3));
        assert_eq!(report.sensors[0].metric(Metric::Status), Some(2.0));
        assert_eq!(report.sensors[0].metric(Metric::NoiseCounts), None);
    }

    #[test]
    fn strict_needs_a_fit_that_checked_something_and_no_failure() {
        let mut report = HealthReport {
            sensors: vec![
                sensor(
                    1,
                    0,
                    vec![finding(FindingKind::Dead, Some(Axis::Y), Severity::Fail)],
                ),
                sensor(2, 1, Vec::new()),
            ],
            poses: Vec::new(),
            fit: None,
            notes: Vec::new(),
            drift: DriftSummary::default(),
            thresholds: Thresholds::default(),
        };
        let failures = report.strict_failures();
        assert_eq!(failures.len(), 2, "{failures:?}");
        assert_eq!(failures[0], "sensors [1] fail");
        assert!(failures[1].starts_with("no fit"), "{failures:?}");
        report.sensors.remove(0);
        report.fit = Some(FitSummary {
            source: "bundle b.toml".into(),
            median_residual_rms_counts: Some(1.0),
        });
        assert_eq!(report.strict_failures(), Vec::<String>::new());
        // A fit that checked none of the poses (NaN residuals) is not a pass either.
        let unchecked = PoseHealth::unchecked(0, 1, StepKind::Pose, None, "Not checked.");
        report.poses = vec![
            unchecked.clone(),
            PoseHealth {
                index: 1,
                ..unchecked
            },
        ];
        assert_eq!(
            report.strict_failures(),
            vec!["0 of 2 poses checked against the fit (bundle b.toml)".to_string()]
        );
    }

    #[test]
    fn unchecked_poses_are_counted_as_unchecked_not_ok() {
        let unchecked = PoseHealth::unchecked(0, 1, StepKind::Freehand, None, "Not checked.");
        let checked = |index, status| PoseHealth {
            index,
            status,
            value: Some(1.0),
            ..unchecked.clone()
        };
        let report = HealthReport {
            sensors: vec![sensor(1, 0, Vec::new())],
            poses: vec![
                unchecked.clone(),
                checked(1, Severity::Ok),
                checked(2, Severity::Warn),
                checked(3, Severity::Fail),
                PoseHealth {
                    index: 4,
                    ..unchecked.clone()
                },
            ],
            fit: None,
            notes: Vec::new(),
            drift: DriftSummary::default(),
            thresholds: Thresholds::default(),
        };
        let (sensors, poses) = report.counts();
        assert_eq!(
            poses,
            StatusCounts {
                ok: 1,
                warn: 1,
                fail: 1,
                unchecked: 2
            }
        );
        assert_eq!(poses.describe(), "1 ok, 1 warn, 1 fail, 2 not checked");
        assert_eq!(sensors.describe(), "1 ok, 0 warn, 0 fail");
    }

    #[test]
    fn a_fit_with_no_fitted_sensor_is_refused() {
        use crate::calibration::test_support::*;
        use crate::calibration::{FitOptions, Method, calibrate};
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 2);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 3);
        let input = CalibrationInput::from_captures(&rig, &set).unwrap();
        let result = calibrate(&input, &FitOptions::with_method(Method::Joint), &mut |_| {
            std::ops::ControlFlow::Continue(())
        })
        .unwrap();
        let mut fit = Fit::from_calibration(&result, &input, &set, None, "bundle b.toml");
        assess(&rig, &set, Some(&fit), &Thresholds::default()).unwrap();
        fit.unfitted_sensors = rig.sensor_ids();
        let err = assess(&rig, &set, Some(&fit), &Thresholds::default())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("bundle b.toml: no sensor is fitted (0 of 32)"),
            "{err}"
        );
    }

    #[test]
    fn exclusion_file_errors_are_short() {
        let err = SuggestedExclusions::from_toml_str("items = [[", "exclusions.toml")
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("exclusions.toml: line 1, column "), "{err}");
        let long = format!("items = \"{}", "x".repeat(100_000));
        let err = SuggestedExclusions::from_toml_str(&long, "exclusions.toml")
            .unwrap_err()
            .to_string();
        assert!(err.len() < 400, "{} bytes", err.len());
    }

    #[test]
    fn the_gain_metric_is_the_axis_farthest_from_nominal_either_way() {
        let mut s = sensor(1, 0, Vec::new());
        for (c, g) in s.channels.iter_mut().zip([1.05, 0.8, 1.1]) {
            c.gain_ratio = Some(g);
        }
        assert_eq!(s.metric(Metric::GainRatio), Some(0.8));
        s.channels[2].gain_ratio = Some(1.3);
        assert_eq!(s.metric(Metric::GainRatio), Some(1.3));
        assert_eq!(sensor(2, 1, Vec::new()).metric(Metric::GainRatio), None);
    }

    #[test]
    fn severities_order() {
        assert!(Severity::Ok < Severity::Warn && Severity::Warn < Severity::Fail);
        let json = serde_json::to_value(finding(FindingKind::Noisy, None, Severity::Warn)).unwrap();
        assert_eq!(json["kind"], "noisy");
        assert_eq!(json["axis"], serde_json::Value::Null);
        assert_eq!(json["severity"], "warn");
    }
}

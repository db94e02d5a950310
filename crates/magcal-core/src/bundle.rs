//! The calibration bundle: a TOML file holding a calibrated array, what it came from, and how
//! good it is. Localization and evaluation load it; `magcal fit` and the GUI write it.
//!
//! ```toml
//! schema_version = 1
//! rig = "wearable-32"
//! method = "joint"
//! created = "2026-12-12T11:00:00+00:00"   # RFC 3339
//! input_digest = "…"                      # SHA-256 hex of the fit's input data
//! moment_am2 = 0.297
//! moment_source = "rig"                   # optional: "rig" (nominal) | "calibrated"
//! magnet_axis_tilt_rad = [tx, ty]         # optional: the magnetisation off the holder's axis
//! adc_max_counts = 65535                  # optional: the readout's top rail
//! rail_margin_counts = 10                 # optional: readings this close to a rail are clipped
//! frame = "3 anchor poses"                # optional: a freehand fit (poses unknown, SPEC §6.2):
//!                                         # what fixed the frame; absent: a platform fit
//! [freehand]                              # optional, a freehand fit: what it said of its poses
//! frames = 1200                           # freehand frames of the recording (exclusions out)
//! poses_used = 1180                       # of them located and used as poses
//! anchors = 3                             # anchor poses in the fit
//! spread_std_m = [sx, sy, sz]             # 1 σ of the used poses' positions, world axes
//! direction_mean_length = 0.12            # their mean direction's length (0: all round)
//! frame_fix = "3 anchor poses (held …)"   # how the frame was fixed, the fit's words
//! uncertainty = "32 sensors, position …"  # the sensors' 1 σ, the fit's words
//! excluded_rows = 2                       # optional: rows the operator excluded (not used)
//! [magnet]                                # optional: the magnet model the fit used (SPEC §3.1)
//! shape = "cylinder"                      # "sphere" | "cylinder" | "cuboid"; absent: dipole
//! diameter_m = 0.01                       # and length_m (cylinder); length_m, width_m,
//! length_m = 0.01                         # height_m (cuboid); diameter_m (sphere)
//! [units]                                 # what every number means
//! [[excluded]]                            # what = "sensor" (id) | "channel" | "pose" (index)
//! [[downweighted]]                        # robust fits: what, index/id, weight
//! [[sensors]]                             # in rig order; channel c = 3 · list index + axis
//! id = 1
//! position_m = [x, y, z]
//! k = [kx, ky, kz]
//! m = [[…], […], […]]
//! gain_counts_per_tesla = [[…], […], […]] # counts = offset + G · B_world, rows = sensor axes
//! offset_counts = [ox, oy, oz]
//! residual_rms_counts = 0.15
//! fitted = true
//! position_std_m = [sx, sy, sz]            # optional, 1 σ
//! gain_std_counts_per_tesla = [[…], …]     # optional, 1 σ
//! noise_counts = [nx, ny, nz]              # optional: rms noise of one frame (baselines)
//! offset_std_counts = [sx, sy, sz]         # optional: 1 σ of estimated offsets
//! ```
//!
//! Optional, when the fit estimated the offsets (SPEC §12, "Estimated offsets"):
//! `offsets_source = "estimated"` (absent: `"baselines"`), `offsets_reason = "no baseline" |
//! "asked"`, and per run after the first a `[[run_backgrounds]]` table (`run`, `field_t`,
//! `std_t`: a uniform background in world tesla relative to the first run, whose offsets
//! `offset_counts` are). With a tilt per orientation (or declared mount rolls):
//! `holder_model = "per-orientation"` and `[[orientation_tilts]]` (`direction`, `roll_rad`,
//! `poses`, `tilt_rad`, `std_rad`).
//!
//! ## What a tracker that is not magcal needs to reproduce `magcal locate`
//!
//! For a frame of raw counts r (SPEC §9, sensor i's axis a at channel c = 3 i + a, sensors
//! in `[[sensors]]` order):
//! 1. leave out the channels of `[[excluded]]` (`what = "channel"`, `index` = c; `what =
//!    "sensor"`, all three of that id) and every channel of a sensor with `fitted = false`;
//! 2. leave out readings at a rail: r ≤ `rail_margin_counts` or r ≥ `adc_max_counts` −
//!    `rail_margin_counts` (both absent in bundles made before they were recorded: then use
//!    the rig's ADC);
//! 3. signal s = r − `offset_counts`;
//! 4. model: s ≈ G · B(position_m of the sensor; magnet at p with unit direction h and moment
//!    `moment_am2`), G = `gain_counts_per_tesla`, B the point dipole of SPEC §3, or the
//!    finite magnet of `[magnet]` with the same moment (SPEC §3.1);
//! 5. weight each residual by σ_ref / σ_c, σ_c = `noise_counts` (floored at 1/√12 counts),
//!    σ_ref = their RMS over the used channels; without `noise_counts` every weight is 1;
//! 6. minimise the weighted squares over (p, h), |h| = 1, by Levenberg–Marquardt
//!    (`localization.rs` for the start and convergence rules).
//!
//! `moment_source` says where `moment_am2` came from: `rig` (the rig's nominal magnet, which
//! the fit holds fixed) or `calibrated` (estimated for this magnet).
//!
//! `magnet_axis_tilt_rad` is the calibrated magnet's magnetisation axis in its holder (SPEC
//! §6.1: (tx, ty, 1) normalised, holder frame): a fix's direction h is the moment's, and for
//! the same magnet in a holder whose geometric axis is H0 the expected h is that axis turned
//! with the holder. Absent: aligned (h = H0).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::calibration::{CalibrationInput, CalibrationResult, ParameterStd};
use crate::exclusions::{Exclusion, ExclusionTarget};
use crate::holder::MagnetAxis;
use crate::model::{ArrayModel, SensorModel};

/// Largest magnetisation offset a bundle may record (degrees).
pub const MAX_MAGNET_AXIS_OFFSET_DEG: f64 = 20.0;
use crate::rig::Rig;

// Bounds every number of a bundle keeps, on loading and before writing alike: beyond them a
// number is damage (an edit, a bad tool), not a calibration of a magnetometer array.

/// The largest count an ADC of a rig can give (`adc.bits` ≤ 24): the range of a bundle without
/// `adc_max_counts`.
pub const MAX_ADC_COUNTS: f64 = 16_777_215.0;
/// Counts (offsets, residuals, noise) lie within this many ADC ranges of zero: |x| ≤ 4 ×
/// `adc_max_counts` (an offset is a reading, inside the range on a working chain).
pub const COUNTS_RANGE_MULTIPLE: f64 = 4.0;
/// Largest gain or `k` entry, counts per tesla: the rig's own limit for its ADC chain.
pub const MAX_GAIN_COUNTS_PER_TESLA: f64 = 1e15;
/// Largest sensor coordinate (and position σ), metres from the rig's origin.
pub const MAX_POSITION_M: f64 = 10.0;
/// Largest magnet moment, A·m² (a capsule's magnet is about 0.3).
pub const MAX_MOMENT_AM2: f64 = 1e3;
/// `m` is dimensionless with rows of about unit length: no entry beyond this.
pub const MAX_M_ENTRY: f64 = 10.0;
/// Against the rig it is used with ([`CalibrationBundle::check_rig`]): no sensor farther than
/// this from its nominal position, metres.
pub const MAX_POSITION_SHIFT_M: f64 = 0.5;
/// Against the rig: no gain entry above this many times the rig's nominal counts per tesla.
pub const MAX_GAIN_FACTOR: f64 = 10.0;

pub const SCHEMA_VERSION: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    /// The OS error is part of the message, not chained as a source too (printed once).
    #[error("cannot read bundle {path}: {error}")]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("cannot write bundle {path}: {error}")]
    Write {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("bundle {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("bundle {origin}: {field}: {message}")]
    Invalid {
        origin: String,
        field: String,
        message: String,
    },
    #[error("bundle {origin} does not fit rig {rig}: {message}")]
    RigMismatch {
        origin: String,
        rig: String,
        message: String,
    },
}

/// One calibrated sensor as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct BundleSensor {
    pub id: u32,
    pub position_m: Vector3<f64>,
    pub k: Vector3<f64>,
    pub m: Matrix3<f64>,
    pub gain_counts_per_tesla: Matrix3<f64>,
    pub offset_counts: Vector3<f64>,
    pub residual_rms_counts: f64,
    pub fitted: bool,
    pub std: Option<ParameterStd>,
    /// RMS noise of one frame per axis, from the baselines' spread; `None` when the captures
    /// did not record it.
    pub noise_counts: Option<Vector3<f64>>,
}

/// Where the bundle's magnet moment came from.
pub const MOMENT_FROM_RIG: &str = "rig";
/// The moment was estimated for this magnet.
pub const MOMENT_CALIBRATED: &str = "calibrated";

/// The readout's range as localization uses it: readings within `rail_margin_counts` of 0 or
/// of `max_counts` are clipped and left out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BundleReadout {
    pub max_counts: f64,
    pub rail_margin_counts: f64,
}

/// A pose or channel the robust loss trusted less (weight in 0…1).
#[derive(Debug, Clone, PartialEq)]
pub struct Downweighted {
    pub item: ExclusionTarget,
    pub weight: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationBundle {
    pub rig_name: String,
    /// The method's name (`joint`, `paper`, …).
    pub method: String,
    /// RFC 3339.
    pub created: String,
    pub input_digest: String,
    pub moment_am2: f64,
    /// [`MOMENT_FROM_RIG`] or [`MOMENT_CALIBRATED`].
    pub moment_source: String,
    /// The magnet's magnetisation axis in its holder, when the fit estimated it.
    pub magnet_axis: Option<MagnetAxis>,
    /// `None` in bundles made before the range was recorded.
    pub readout: Option<BundleReadout>,
    /// The magnet model the fit used; the dipole in bundles without `[magnet]`.
    pub magnet: crate::magnet::MagnetShape,
    pub excluded: Vec<Exclusion>,
    pub downweighted: Vec<Downweighted>,
    /// In rig order.
    pub sensors: Vec<BundleSensor>,
    /// The working volume the bundle was calibrated over (`[volume]`, SPEC §7.1); `None` in
    /// bundles made before it was recorded (derived from the sensors' layout then).
    pub volume: Option<crate::volume::WorkingVolume>,
    /// Estimated offsets (SPEC §12, "Estimated offsets"); `None`: from the baselines.
    pub offsets: Option<BundleOffsets>,
    /// The magnetisation's tilt per orientation, when the fit estimated it per orientation or
    /// the protocol declared mount rolls (SPEC §12.2); empty otherwise.
    pub orientation_tilts: Vec<crate::holder::OrientationTilt>,
    /// The tilts above are the fitted model (`holder_model = "per-orientation"`), not only
    /// a diagnostic of a shared fit.
    pub per_orientation: bool,
    /// A freehand fit's frame, what fixed what the data cannot see ("3 anchor poses",
    /// "nominal layout", "sensors of B"; SPEC §6.2); `None`: the poses were the platform's.
    pub frame: Option<String>,
    /// What a freehand fit said of its poses and frame (`[freehand]`, SPEC §12); `None` for a
    /// platform fit and in freehand bundles made before it was recorded.
    pub freehand: Option<FreehandPoses>,
}

/// What a freehand fit reports of its poses (SPEC §6.2), kept in its bundle so a report of
/// it can say it without fitting again.
#[derive(Debug, Clone, PartialEq)]
pub struct FreehandPoses {
    /// Freehand frames of the recording the fit ran on (the operator's excluded rows left out).
    pub frames: usize,
    /// Of them, located with the nominal model and used as poses.
    pub poses_used: usize,
    /// Anchor poses (`pose` rows placed on the platform) in the fit.
    pub anchors: usize,
    /// 1 σ of the used poses' positions per world axis.
    pub spread_std_m: Vector3<f64>,
    /// Length of their mean direction (0: all round, 1: all alike).
    pub direction_mean_length: f64,
    /// How the frame was fixed, in the fit's words ("nominal layout (similarity 0.42°, …)").
    pub frame_fix: String,
    /// The sensors' uncertainty, in the fit's words ("32 sensors, position 0.99–1.54 mm, …").
    pub uncertainty: String,
    /// Rows of the recording (freehand frames, anchors) the operator excluded: not used.
    pub excluded_rows: usize,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FreehandFile {
    frames: usize,
    poses_used: usize,
    anchors: usize,
    spread_std_m: Vec<f64>,
    direction_mean_length: f64,
    frame_fix: String,
    uncertainty: String,
    #[serde(default, skip_serializing_if = "is_zero")]
    excluded_rows: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct OrientationTiltFile {
    direction: Vec<f64>,
    #[serde(default)]
    roll_rad: f64,
    poses: usize,
    tilt_rad: Vec<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    std_rad: Option<Vec<f64>>,
}

/// Where the bundle's offsets came from: [`OFFSETS_FROM_BASELINES`] or [`OFFSETS_ESTIMATED`].
pub const OFFSETS_FROM_BASELINES: &str = "baselines";
/// The fit estimated the offsets with the sensors.
pub const OFFSETS_ESTIMATED: &str = "estimated";

/// What a bundle says of offsets the fit estimated.
#[derive(Debug, Clone, PartialEq)]
pub struct BundleOffsets {
    /// "no baseline" or "asked".
    pub reason: String,
    /// 1 σ per channel (counts), bundle order; 0 for channels not fitted.
    pub std_counts: Vec<f64>,
    /// Per run after the first: (label, background field, its 1 σ), world tesla.
    pub run_backgrounds: Vec<(String, Vector3<f64>, Vector3<f64>)>,
}

impl BundleOffsets {
    fn from_estimate(e: &crate::calibration::OffsetEstimate) -> BundleOffsets {
        BundleOffsets {
            reason: match e.reason {
                crate::calibration::EstimateReason::NoBaseline => "no baseline",
                crate::calibration::EstimateReason::Asked => "asked",
            }
            .to_string(),
            std_counts: e.std_counts.iter().map(|s| s.unwrap_or(0.0)).collect(),
            run_backgrounds: e
                .backgrounds
                .iter()
                .skip(1)
                .map(|b| (b.label.clone(), b.field_t, b.std_t))
                .collect(),
        }
    }
}

/// Where a bundle's offsets came from and, when estimated, how well they were determined
/// (SPEC §12.2): "from the baselines (the mean of the magnet-removed captures)", or
/// "estimated from the poses (no baseline): 1 σ median 0.50 counts = 0.008 µT, largest …;
/// run 2 background (…) µT". `counts_per_ut`: the chain's nominal sensitivity.
pub fn describe_offsets(bundle: &CalibrationBundle, counts_per_ut: f64) -> String {
    let Some(o) = &bundle.offsets else {
        return "from the baselines (the mean of the magnet-removed captures)".to_string();
    };
    let mut sd: Vec<(usize, f64)> = o
        .std_counts
        .iter()
        .copied()
        .enumerate()
        .filter(|&(_, v)| v > 0.0)
        .collect();
    sd.sort_by(|a, b| a.1.total_cmp(&b.1));
    let mut text = format!("estimated from the poses ({})", o.reason);
    if let (Some(&(_, median)), Some(&(c, largest))) = (sd.get(sd.len() / 2), sd.last()) {
        text.push_str(&format!(
            ": 1 σ median {median:.2} counts = {:.4} µT, largest {largest:.2} counts = {:.4} µT at {}",
            median / counts_per_ut,
            largest / counts_per_ut,
            crate::captures::channel_name(c)
        ));
        let poor = sd
            .iter()
            .filter(|&&(_, v)| {
                v / counts_per_ut > crate::calibration::offsets::POORLY_DETERMINED_UT
            })
            .count();
        if poor > 0 {
            text.push_str(&format!(
                "; {poor} poorly determined (above {} µT)",
                crate::calibration::offsets::POORLY_DETERMINED_UT
            ));
        }
    }
    for (run, field, std) in &o.run_backgrounds {
        let f = field * 1e6;
        text.push_str(&format!(
            "; run {run} background ({:+.3}, {:+.3}, {:+.3}) µT ± {:.3} µT",
            f.x,
            f.y,
            f.z,
            std.norm() * 1e6
        ));
    }
    text
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RunBackgroundFile {
    run: String,
    field_t: Vec<f64>,
    std_t: Vec<f64>,
}

// ---- on-disk layout (loose types so that validation can name the field) ----

#[derive(Debug, Serialize, Deserialize)]
struct BundleFile {
    schema_version: u32,
    #[serde(default)]
    units: BTreeMap<String, String>,
    rig: String,
    method: String,
    created: String,
    input_digest: String,
    moment_am2: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    moment_source: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    magnet_axis_tilt_rad: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    adc_max_counts: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    rail_margin_counts: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    frame: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    freehand: Option<FreehandFile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    magnet: Option<crate::magnet::MagnetShape>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    excluded: Vec<ItemFile>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    downweighted: Vec<ItemFile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    volume: Option<crate::volume::VolumeFile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    offsets_source: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    offsets_reason: Option<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    run_backgrounds: Vec<RunBackgroundFile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    holder_model: Option<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    orientation_tilts: Vec<OrientationTiltFile>,
    sensors: Vec<SensorFile>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ItemFile {
    what: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    id: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    index: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    reason: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    weight: Option<f64>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SensorFile {
    id: u32,
    position_m: Vec<f64>,
    k: Vec<f64>,
    m: Vec<Vec<f64>>,
    gain_counts_per_tesla: Vec<Vec<f64>>,
    offset_counts: Vec<f64>,
    residual_rms_counts: f64,
    #[serde(default = "yes")]
    fitted: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    position_std_m: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    gain_std_counts_per_tesla: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    noise_counts: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    offset_std_counts: Option<Vec<f64>>,
}

fn yes() -> bool {
    true
}

/// `moment_source` decides what `moment_am2`'s text says: held fixed, or estimated.
fn units_table(moment_source: &str) -> BTreeMap<String, String> {
    let moment = if moment_source == MOMENT_CALIBRATED {
        "magnet moment, A·m² (estimated by the fit, see moment_source)"
    } else {
        "magnet moment, A·m² (held fixed by the fit)"
    };
    [
        ("position_m", "metres, world frame (y up, origin at the frame's base centre)"),
        ("moment_am2", moment),
        (
            "gain_counts_per_tesla",
            "ADC counts per tesla, 3×3 row-major; counts = offset + G · B_world, rows = sensor x, y, z",
        ),
        ("offset_counts", "ADC counts with the magnet removed (baseline)"),
        (
            "k",
            "counts per tesla along corrected world axes: W = Aᵀ·G = diag(k)·M⁻¹, A = nominal axes",
        ),
        ("m", "dimensionless 3×3 row-major, rows of M⁻¹ of unit length"),
        ("residual_rms_counts", "ADC counts, RMS over the fit's used residuals"),
        ("position_std_m", "metres, 1 σ"),
        ("gain_std_counts_per_tesla", "counts per tesla, 1 σ, entry-wise"),
        (
            "noise_counts",
            "ADC counts, RMS noise of one frame per axis (baselines); localization weights by 1/noise",
        ),
        ("moment_source", "rig: the rig's nominal magnet; calibrated: estimated"),
        (
            "magnet_axis_tilt_rad",
            "radians; the magnetisation axis is (tx, ty, 1) normalised in the holder frame (SPEC §6.1)",
        ),
        ("adc_max_counts", "ADC counts, the top rail (the bottom is 0)"),
        (
            "rail_margin_counts",
            "ADC counts; a reading this close to a rail is clipped and left out",
        ),
        ("channel index", "3 · (sensor position in [[sensors]]) + axis (0 x, 1 y, 2 z)"),
        (
            "volume",
            "the working volume calibrated over, metres, world frame: shape, centre_m, half_extents_m along x_axis, y, axis (SPEC §7.1)",
        ),
        (
            "magnet",
            "the magnet model the fit used: shape, sizes in metres (SPEC §3.1); absent: point dipole",
        ),
        (
            "offsets_source",
            "baselines: offset_counts are the baselines' mean; estimated: fitted with the sensors",
        ),
        ("offset_std_counts", "ADC counts, 1 σ of an estimated offset"),
        (
            "run_backgrounds",
            "tesla, world axes: a uniform background per run relative to the first run",
        ),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect()
}

fn vec3(v: &Vector3<f64>) -> Vec<f64> {
    v.iter().copied().collect()
}

fn mat3(m: &Matrix3<f64>) -> Vec<Vec<f64>> {
    (0..3)
        .map(|r| (0..3).map(|c| m[(r, c)]).collect())
        .collect()
}

fn item_what(item: &ExclusionTarget) -> (&'static str, Option<u32>, Option<usize>) {
    match *item {
        ExclusionTarget::Sensor { id } => (item.word(), Some(id), None),
        ExclusionTarget::Channel { index } | ExclusionTarget::Pose { index } => {
            (item.word(), None, Some(index))
        }
    }
}

impl CalibrationBundle {
    /// The bundle of a freehand fit of `captures` (the recording it ran on): the fit's, with
    /// its frame named, the operator's reasons on the sensors and channels it left out, and as
    /// its input's digest the recording's with the exclusions it applied
    /// ([`crate::calibration::freehand::input_digest_hex`], what a session's staleness rule
    /// computes of a freehand session).
    pub fn from_freehand_fit(
        fit: &crate::calibration::freehand::FreehandFit,
        rig: &crate::rig::Rig,
        captures: &crate::captures::CaptureSet,
    ) -> Result<Self, BundleError> {
        let mut result = fit.result.clone();
        // The excluded rows are not in the fit's input (no pose index of it names them).
        fit.applied
            .without_poses()
            .record_reasons(&mut result.exclusions, captures);
        let mut bundle = Self::from_result(&result, &fit.input)?;
        bundle.frame = Some(fit.frame.describe(fit.anchors));
        bundle.freehand = Some(FreehandPoses {
            frames: fit.frames,
            poses_used: fit.poses_used,
            anchors: fit.anchors,
            spread_std_m: fit.spread.position_std_m,
            direction_mean_length: fit.spread.direction_mean_length,
            frame_fix: fit.frame_fix(),
            uncertainty: fit.uncertainty_summary(),
            excluded_rows: fit
                .applied
                .excluded_rows(captures)
                .iter()
                .zip(&captures.captures)
                .filter(|(excluded, c)| {
                    **excluded
                        && matches!(
                            c.kind,
                            crate::protocol::StepKind::Freehand | crate::protocol::StepKind::Pose
                        )
                })
                .count(),
        });
        bundle.validate("the freehand fit's result")?;
        bundle.input_digest =
            crate::calibration::freehand::input_digest_hex(rig, captures, &fit.applied);
        Ok(bundle)
    }

    /// A bundle for `result`, fitted on `input`, stamped with the current time; refused (with
    /// the field named) when it would not load back: a non-finite number, no fitted sensor.
    pub fn from_result(
        result: &CalibrationResult,
        input: &CalibrationInput,
    ) -> Result<Self, BundleError> {
        let bundle = Self::from_result_unchecked(result, input);
        bundle.validate("the fit's result")?;
        Ok(bundle)
    }

    /// Checks what loading checks of the numbers: every number finite and within its bound
    /// (the constants above: counts within [`COUNTS_RANGE_MULTIPLE`] ADC ranges, gains,
    /// positions, the moment), the moment positive, at least one sensor fitted, no fitted
    /// sensor with a singular gain. `origin` names the bundle in the error, the message the
    /// key and the sensor. Run it before writing a bundle; loading runs it too.
    pub fn validate(&self, origin: &str) -> Result<(), BundleError> {
        let v = Validator { origin };
        v.finite("moment_am2", self.moment_am2)?;
        if self.moment_am2 <= 0.0 {
            return Err(v.err(
                "moment_am2",
                format!("must be positive, got {}", self.moment_am2),
            ));
        }
        for (i, s) in self.sensors.iter().enumerate() {
            let f = |name: &str| format!("sensors[{i}] (id {}).{name}", s.id);
            v.vec3(&f("position_m"), &vec3(&s.position_m))?;
            v.vec3(&f("k"), &vec3(&s.k))?;
            v.mat3(&f("m"), &mat3(&s.m))?;
            let gain = v.mat3(&f("gain_counts_per_tesla"), &mat3(&s.gain_counts_per_tesla))?;
            if s.fitted && is_singular(&gain) {
                return Err(v.err(&f("gain_counts_per_tesla"), "is singular"));
            }
            v.vec3(&f("offset_counts"), &vec3(&s.offset_counts))?;
            v.finite(&f("residual_rms_counts"), s.residual_rms_counts)?;
            if let Some(std) = &s.std {
                v.vec3(&f("position_std_m"), &vec3(&std.position_m))?;
                v.mat3(
                    &f("gain_std_counts_per_tesla"),
                    &mat3(&std.gain_counts_per_tesla),
                )?;
            }
            if let Some(noise) = &s.noise_counts {
                v.noise(&f("noise_counts"), &vec3(noise))?;
            }
        }
        if let Some(r) = &self.readout {
            v.readout(r.max_counts, r.rail_margin_counts)?;
        }
        self.check_ranges(&v)?;
        if let Some(a) = &self.magnet_axis {
            v.magnet_axis(&[a.tilt.x, a.tilt.y])?;
        }
        if let Some(f) = &self.freehand {
            v.freehand(f)?;
        }
        for (i, d) in self.downweighted.iter().enumerate() {
            if !(0.0..=1.0).contains(&d.weight) {
                return Err(v.err(
                    &format!("downweighted[{i}].weight"),
                    format!("{} is not in 0…1", d.weight),
                ));
            }
        }
        v.some_fitted(self.sensors.iter().map(|s| s.fitted))
    }

    /// Every number within its physical bound (see the constants above); the message names
    /// the key and the sensor.
    fn check_ranges(&self, v: &Validator) -> Result<(), BundleError> {
        let max_counts = self.readout.map_or(MAX_ADC_COUNTS, |r| r.max_counts);
        if max_counts > MAX_ADC_COUNTS {
            return Err(v.err(
                "adc_max_counts",
                format!("{max_counts} is beyond a 24-bit ADC's {MAX_ADC_COUNTS}"),
            ));
        }
        if self.moment_am2 > MAX_MOMENT_AM2 {
            return Err(v.err(
                "moment_am2",
                format!("{} A·m² is beyond {MAX_MOMENT_AM2} A·m²", self.moment_am2),
            ));
        }
        let counts_bound = COUNTS_RANGE_MULTIPLE * max_counts;
        for (i, s) in self.sensors.iter().enumerate() {
            let f = |name: &str| format!("sensors[{i}] (id {}).{name}", s.id);
            let mut bounded = vec![
                (f("position_m"), vec3(&s.position_m), MAX_POSITION_M, "m"),
                (f("k"), vec3(&s.k), MAX_GAIN_COUNTS_PER_TESLA, "counts/T"),
                (f("m"), s.m.iter().copied().collect(), MAX_M_ENTRY, ""),
                (
                    f("gain_counts_per_tesla"),
                    s.gain_counts_per_tesla.iter().copied().collect(),
                    MAX_GAIN_COUNTS_PER_TESLA,
                    "counts/T",
                ),
                (
                    f("offset_counts"),
                    vec3(&s.offset_counts),
                    counts_bound,
                    "counts",
                ),
                (
                    f("residual_rms_counts"),
                    vec![s.residual_rms_counts],
                    counts_bound,
                    "counts",
                ),
            ];
            if let Some(std) = &s.std {
                bounded.push((
                    f("position_std_m"),
                    vec3(&std.position_m),
                    MAX_POSITION_M,
                    "m",
                ));
                bounded.push((
                    f("gain_std_counts_per_tesla"),
                    std.gain_counts_per_tesla.iter().copied().collect(),
                    MAX_GAIN_COUNTS_PER_TESLA,
                    "counts/T",
                ));
            }
            if let Some(noise) = &s.noise_counts {
                bounded.push((f("noise_counts"), vec3(noise), counts_bound, "counts"));
            }
            for (field, values, bound, unit) in bounded {
                if let Some(bad) = values.iter().find(|x| x.abs() > bound) {
                    let why = match unit {
                        "counts" => format!(
                            " counts ({COUNTS_RANGE_MULTIPLE} × the ADC range of {max_counts})"
                        ),
                        "" => String::new(),
                        unit => format!(" {unit}"),
                    };
                    return Err(v.err(&field, format!("{bad:e} is beyond ±{bound:e}{why}")));
                }
            }
        }
        Ok(())
    }

    /// Fails unless the bundle can locate the magnet: at least [`crate::rig::MIN_SENSORS`]
    /// sensors fitted and not excluded (the rule localization applies,
    /// [`ArrayModel::usable_sensor_count`]). `origin` names the bundle.
    pub fn check_locatable(&self, origin: &str) -> Result<(), BundleError> {
        let usable = self.to_array_model().usable_sensor_count();
        if usable < crate::rig::MIN_SENSORS {
            return Err(BundleError::Invalid {
                origin: origin.to_string(),
                field: "sensors".into(),
                message: format!(
                    "only {usable} of {} sensors are fitted and not excluded; localization \
                     needs at least {}",
                    self.sensors.len(),
                    crate::rig::MIN_SENSORS
                ),
            });
        }
        Ok(())
    }

    fn from_result_unchecked(result: &CalibrationResult, input: &CalibrationInput) -> Self {
        let estimated_noise = crate::estimated_noise::from_calibration(result, input);
        CalibrationBundle {
            rig_name: input.nominal.name.clone(),
            method: result.method.as_str().to_string(),
            created: chrono::Utc::now().to_rfc3339(),
            input_digest: input.digest_hex(),
            moment_am2: result.moment_am2,
            // A fit that moved the moment estimated it (`estimate_moment`); the others hold it.
            moment_source: if result.moment_am2 == input.moment_am2 {
                MOMENT_FROM_RIG
            } else {
                MOMENT_CALIBRATED
            }
            .to_string(),
            magnet_axis: result
                .robust
                .as_ref()
                .and_then(|r| r.magnet_axis)
                .map(|e| e.axis),
            readout: Some(BundleReadout {
                max_counts: input.nominal.readout.max_counts(),
                rail_margin_counts: crate::rig::RAIL_MARGIN_COUNTS,
            }),
            magnet: result.magnet,
            excluded: result.exclusions.clone(),
            downweighted: result
                .robust
                .as_ref()
                .map(|r| {
                    let channels =
                        r.downweighted_channels
                            .iter()
                            .map(|&(index, weight)| Downweighted {
                                item: ExclusionTarget::Channel { index },
                                weight,
                            });
                    let poses = r
                        .downweighted_poses
                        .iter()
                        .map(|&(index, weight)| Downweighted {
                            item: ExclusionTarget::Pose { index },
                            weight,
                        });
                    channels.chain(poses).collect()
                })
                .unwrap_or_default(),
            sensors: result
                .sensors
                .iter()
                .enumerate()
                .map(|(i, s)| BundleSensor {
                    id: s.id,
                    position_m: s.position_m,
                    k: s.k,
                    m: s.m,
                    gain_counts_per_tesla: s.gain_counts_per_tesla,
                    offset_counts: s.offset_counts,
                    residual_rms_counts: s.residual_rms_counts,
                    fitted: s.fitted,
                    std: s.std,
                    // A spread that is not a number ≥ 0 (a foreign CSV) is no noise estimate.
                    // Without one, the noise estimated from the fit's residuals (SPEC §11.1).
                    noise_counts: input
                        .baseline_noise_counts
                        .as_ref()
                        .or(estimated_noise.as_ref())
                        .and_then(|n| n.get(3 * i..3 * i + 3))
                        .map(|n| Vector3::new(n[0], n[1], n[2]))
                        .filter(|n| n.iter().all(|v| v.is_finite() && *v >= 0.0)),
                })
                .collect(),
            volume: Some(input.working_volume().0),
            offsets: result.offsets.as_ref().map(BundleOffsets::from_estimate),
            // Kept when they are the model (per orientation) or in rolled mounts' frames.
            orientation_tilts: result.mounts().tilts,
            per_orientation: result.mounts().per_orientation,
            frame: None,
            freehand: None,
        }
    }

    /// The working volume locate, evaluate, the maps and tracking use with this bundle: the
    /// recorded one, else `rig`'s `[volume]`, else one derived from the sensors' layout
    /// ([`crate::volume::resolve`], the one rule).
    pub fn working_volume(
        &self,
        rig: Option<&Rig>,
    ) -> (crate::volume::WorkingVolume, crate::volume::VolumeSource) {
        crate::volume::resolve(
            self.volume.as_ref(),
            rig.map(|r| &r.volume),
            &self.to_array_model().sensor_placements(),
            &[],
        )
    }

    /// Noise per channel (3 per sensor, bundle order) when every sensor has it, for
    /// [`crate::localization::Locator::with_channel_noise`].
    pub fn channel_noise_counts(&self) -> Option<Vec<f64>> {
        self.sensors
            .iter()
            .map(|s| s.noise_counts.map(|n| [n.x, n.y, n.z]))
            .collect::<Option<Vec<[f64; 3]>>>()
            .map(|v| v.concat())
    }

    /// Channels the model must ignore: excluded channels and all channels of excluded sensors.
    pub fn excluded_channels(&self) -> Vec<usize> {
        let mut out = Vec::new();
        for e in &self.excluded {
            match e.item {
                ExclusionTarget::Channel { index } => out.push(index),
                ExclusionTarget::Sensor { id } => {
                    if let Some(i) = self.sensors.iter().position(|s| s.id == id) {
                        out.extend(3 * i..3 * i + 3);
                    }
                }
                ExclusionTarget::Pose { .. } => {}
            }
        }
        for (i, s) in self.sensors.iter().enumerate() {
            if !s.fitted {
                out.extend(3 * i..3 * i + 3);
            }
        }
        out.sort_unstable();
        out.dedup();
        out
    }

    pub fn to_array_model(&self) -> ArrayModel {
        let sensors = self
            .sensors
            .iter()
            .map(|s| SensorModel {
                id: s.id,
                position_m: s.position_m,
                gain_counts_per_tesla: s.gain_counts_per_tesla,
                offset_counts: s.offset_counts,
            })
            .collect();
        let mounts = crate::holder::MountModel {
            tilts: self.orientation_tilts.clone(),
            per_orientation: self.per_orientation,
        };
        ArrayModel::new(sensors, self.moment_am2, self.magnet)
            .excluding(self.excluded_channels())
            .with_holder(self.magnet_axis.unwrap_or_default(), mounts)
    }

    /// The sensor ids, in the bundle's order (which is its channels' order).
    pub fn sensor_ids(&self) -> Vec<u32> {
        self.sensors.iter().map(|s| s.id).collect()
    }

    /// Checks that the bundle describes this rig's sensors: the same ids (those missing on
    /// either side are named), in the same order (channel indices follow the order).
    pub fn check_rig(&self, rig: &Rig, origin: &str) -> Result<(), BundleError> {
        let mismatch = |message: String| BundleError::RigMismatch {
            origin: origin.to_string(),
            rig: rig.name.clone(),
            message,
        };
        let ours = self.sensor_ids();
        let theirs: Vec<u32> = rig.sensors.iter().map(|s| s.id).collect();
        let not_in = |a: &[u32], b: &[u32]| -> Vec<u32> {
            a.iter().copied().filter(|id| !b.contains(id)).collect()
        };
        let only_bundle = not_in(&ours, &theirs);
        let only_rig = not_in(&theirs, &ours);
        let mut problems = Vec::new();
        if ours.len() != theirs.len() {
            problems.push(format!(
                "{} sensors in the bundle, {} in the rig",
                ours.len(),
                theirs.len()
            ));
        }
        let are = |ids: &[u32]| {
            if ids.len() == 1 {
                format!("sensor id {} is", ids[0])
            } else {
                format!("sensor ids {} are", ids_text(ids))
            }
        };
        if !only_bundle.is_empty() {
            problems.push(format!(
                "{} in the bundle but not in the rig",
                are(&only_bundle)
            ));
        }
        if !only_rig.is_empty() {
            problems.push(format!(
                "{} in the rig but not in the bundle",
                are(&only_rig)
            ));
        }
        if problems.is_empty()
            && let Some(i) = ours.iter().zip(&theirs).position(|(a, b)| a != b)
        {
            problems.push(format!(
                "the sensors are in another order: sensors[{i}] is id {} in the bundle but {} \
                 in the rig (bundle order {}; rig order {})",
                ours[i],
                theirs[i],
                ids_text(&ours),
                ids_text(&theirs)
            ));
        }
        if !problems.is_empty() {
            return Err(mismatch(problems.join("; ")));
        }
        // Within bounds relative to this rig: near the nominal positions, gains of its order.
        let invalid = |field: String, message: String| BundleError::Invalid {
            origin: origin.to_string(),
            field,
            message,
        };
        let gain_bound = MAX_GAIN_FACTOR * rig.readout.counts_per_tesla();
        for (i, (s, nominal)) in self.sensors.iter().zip(&rig.sensors).enumerate() {
            let f = |name: &str| format!("sensors[{i}] (id {}).{name}", s.id);
            let shift_m = (s.position_m - nominal.position_m).norm();
            if shift_m > MAX_POSITION_SHIFT_M {
                return Err(invalid(
                    f("position_m"),
                    format!(
                        "{shift_m:.3} m from the sensor's place in rig {}; at most \
                         {MAX_POSITION_SHIFT_M} m",
                        rig.name
                    ),
                ));
            }
            if let Some(g) = s
                .gain_counts_per_tesla
                .iter()
                .find(|g| g.abs() > gain_bound)
            {
                return Err(invalid(
                    f("gain_counts_per_tesla"),
                    format!(
                        "{g:e} counts/T is more than {MAX_GAIN_FACTOR} × rig {}'s nominal {:e}",
                        rig.name,
                        rig.readout.counts_per_tesla()
                    ),
                ));
            }
        }
        Ok(())
    }

    pub fn to_toml_string(&self) -> String {
        let item = |e: &ExclusionTarget, reason: Option<String>, weight: Option<f64>| {
            let (what, id, index) = item_what(e);
            ItemFile {
                what: what.to_string(),
                id,
                index,
                reason,
                weight,
            }
        };
        let file = BundleFile {
            schema_version: SCHEMA_VERSION,
            units: units_table(&self.moment_source),
            rig: self.rig_name.clone(),
            method: self.method.clone(),
            created: self.created.clone(),
            input_digest: self.input_digest.clone(),
            moment_am2: self.moment_am2,
            moment_source: Some(self.moment_source.clone()),
            magnet_axis_tilt_rad: self.magnet_axis.map(|a| vec![a.tilt.x, a.tilt.y]),
            adc_max_counts: self.readout.map(|r| r.max_counts),
            rail_margin_counts: self.readout.map(|r| r.rail_margin_counts),
            frame: self.frame.clone(),
            freehand: self.freehand.as_ref().map(|f| FreehandFile {
                frames: f.frames,
                poses_used: f.poses_used,
                anchors: f.anchors,
                spread_std_m: vec3(&f.spread_std_m),
                direction_mean_length: f.direction_mean_length,
                frame_fix: f.frame_fix.clone(),
                uncertainty: f.uncertainty.clone(),
                excluded_rows: f.excluded_rows,
            }),
            magnet: (!self.magnet.is_dipole()).then_some(self.magnet),
            excluded: self
                .excluded
                .iter()
                .map(|e| item(&e.item, Some(e.reason.clone()), None))
                .collect(),
            downweighted: self
                .downweighted
                .iter()
                .map(|d| item(&d.item, None, Some(d.weight)))
                .collect(),
            volume: self.volume.map(|v| v.to_file()),
            offsets_source: self.offsets.as_ref().map(|_| OFFSETS_ESTIMATED.to_string()),
            offsets_reason: self.offsets.as_ref().map(|o| o.reason.clone()),
            run_backgrounds: self
                .offsets
                .iter()
                .flat_map(|o| &o.run_backgrounds)
                .map(|(run, f, sd)| RunBackgroundFile {
                    run: run.clone(),
                    field_t: vec3(f),
                    std_t: vec3(sd),
                })
                .collect(),
            holder_model: self.per_orientation.then(|| "per-orientation".to_string()),
            orientation_tilts: self
                .orientation_tilts
                .iter()
                .map(|t| OrientationTiltFile {
                    direction: vec3(&t.nominal_direction),
                    roll_rad: t.roll_rad,
                    poses: t.poses,
                    tilt_rad: vec![t.tilt.x, t.tilt.y],
                    std_rad: t.std_rad.map(|s| vec![s.x, s.y]),
                })
                .collect(),
            sensors: self
                .sensors
                .iter()
                .enumerate()
                .map(|(i, s)| SensorFile {
                    id: s.id,
                    position_m: vec3(&s.position_m),
                    k: vec3(&s.k),
                    m: mat3(&s.m),
                    gain_counts_per_tesla: mat3(&s.gain_counts_per_tesla),
                    offset_counts: vec3(&s.offset_counts),
                    residual_rms_counts: s.residual_rms_counts,
                    fitted: s.fitted,
                    position_std_m: s.std.map(|d| vec3(&d.position_m)),
                    gain_std_counts_per_tesla: s.std.map(|d| mat3(&d.gain_counts_per_tesla)),
                    noise_counts: s.noise_counts.map(|n| vec3(&n)),
                    offset_std_counts: self
                        .offsets
                        .as_ref()
                        .and_then(|o| o.std_counts.get(3 * i..3 * i + 3))
                        .map(<[f64]>::to_vec),
                })
                .collect(),
        };
        // Serialising plain data to TOML cannot fail; an empty string would fail to load.
        toml::to_string_pretty(&file).unwrap_or_default()
    }

    /// Writes the bundle through the atomic path ([`crate::atomic_file::write_atomic`]): a
    /// failure (full disk, size limit, crash) leaves the previous file at `path` intact. The
    /// bundle is checked first (no non-finite number, a fitted sensor): a bundle that would
    /// not load is never written.
    pub fn save(&self, path: &Path) -> Result<(), BundleError> {
        self.validate(&path.display().to_string())?;
        crate::atomic_file::write_atomic_str(path, &self.to_toml_string()).map_err(|e| {
            let error = match e {
                crate::atomic_file::WriteError::Io { error, .. } => error,
                other => std::io::Error::other(other.to_string()),
            };
            BundleError::Write {
                path: path.to_path_buf(),
                error,
            }
        })
    }

    pub fn load(path: &Path) -> Result<CalibrationBundle, BundleError> {
        let text = std::fs::read_to_string(path).map_err(|error| BundleError::Read {
            path: path.to_path_buf(),
            error,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and validates a bundle; `origin` names it in errors (a path).
    pub fn from_toml_str(text: &str, origin: &str) -> Result<CalibrationBundle, BundleError> {
        // Check the schema version before the rest so that a future format says so clearly.
        let value: toml::Table = toml::from_str(text).map_err(|e| BundleError::Parse {
            origin: origin.to_string(),
            message: crate::toml_error::describe(&e, text),
        })?;
        let invalid = |field: &str, message: String| BundleError::Invalid {
            origin: origin.to_string(),
            field: field.to_string(),
            message,
        };
        match value
            .get("schema_version")
            .and_then(toml::Value::as_integer)
        {
            Some(v) if v == i64::from(SCHEMA_VERSION) => {}
            Some(v) => {
                return Err(invalid(
                    "schema_version",
                    format!("version {v} is not supported (this program reads {SCHEMA_VERSION})"),
                ));
            }
            None => {
                return Err(invalid(
                    "schema_version",
                    "missing or not an integer".into(),
                ));
            }
        }
        let file: BundleFile = toml::from_str(text).map_err(|e| BundleError::Parse {
            origin: origin.to_string(),
            message: crate::toml_error::describe(&e, text),
        })?;
        let bundle = Validator { origin }.bundle(file)?;
        bundle.validate(origin)?;
        Ok(bundle)
    }
}

/// `1, 2, 3 … (32 ids)` for long lists.
fn ids_text(ids: &[u32]) -> String {
    const AT_MOST: usize = 8;
    let shown: Vec<String> = ids.iter().take(AT_MOST).map(u32::to_string).collect();
    if ids.len() > AT_MOST {
        format!("{} … ({} ids)", shown.join(", "), ids.len())
    } else {
        shown.join(", ")
    }
}

/// Singular relative to the matrix's scale: localization with it would be meaningless.
fn is_singular(gain: &Matrix3<f64>) -> bool {
    let scale = gain.norm();
    scale == 0.0 || gain.determinant().abs() < 1e-9 * scale.powi(3)
}

struct Validator<'a> {
    origin: &'a str,
}

impl Validator<'_> {
    fn err(&self, field: &str, message: impl Into<String>) -> BundleError {
        BundleError::Invalid {
            origin: self.origin.to_string(),
            field: field.to_string(),
            message: message.into(),
        }
    }

    /// Three noise values, each a finite number ≥ 0.
    fn noise(&self, field: &str, v: &[f64]) -> Result<Vector3<f64>, BundleError> {
        let n = self.vec3(field, v)?;
        if let Some(bad) = n.iter().find(|x| **x < 0.0) {
            return Err(self.err(field, format!("{bad} is negative")));
        }
        Ok(n)
    }

    /// A magnet axis tilt: two finite numbers, the axis less than 20° off (beyond that it is
    /// not a small magnetisation error but a magnet in the holder the wrong way).
    fn magnet_axis(&self, tilt: &[f64]) -> Result<MagnetAxis, BundleError> {
        const FIELD: &str = "magnet_axis_tilt_rad";
        let [tx, ty] = tilt else {
            return Err(self.err(FIELD, format!("{} values, expected 2", tilt.len())));
        };
        let axis = MagnetAxis {
            tilt: nalgebra::Vector2::new(self.finite(FIELD, *tx)?, self.finite(FIELD, *ty)?),
        };
        let offset_deg = axis.offset_rad().to_degrees();
        if offset_deg >= MAX_MAGNET_AXIS_OFFSET_DEG {
            return Err(self.err(
                FIELD,
                format!(
                    "the axis is {offset_deg:.1}° off; at most {MAX_MAGNET_AXIS_OFFSET_DEG}° is a \
                     magnetisation offset"
                ),
            ));
        }
        Ok(axis)
    }

    /// A freehand fit's poses: no more used than recorded, a spread of finite numbers ≥ 0, a
    /// mean direction's length in 0 … 1, the frame said.
    fn freehand(&self, f: &FreehandPoses) -> Result<(), BundleError> {
        if f.poses_used > f.frames {
            return Err(self.err(
                "freehand.poses_used",
                format!("{} is more than the {} frames", f.poses_used, f.frames),
            ));
        }
        self.noise("freehand.spread_std_m", &vec3(&f.spread_std_m))?;
        let length = self.finite("freehand.direction_mean_length", f.direction_mean_length)?;
        // A mean of unit vectors, rounded: at most 1 up to the last digits.
        if !(0.0..=1.0 + 1e-9).contains(&length) {
            return Err(self.err(
                "freehand.direction_mean_length",
                format!("{length} is not in 0 … 1"),
            ));
        }
        if f.frame_fix.trim().is_empty() {
            return Err(self.err("freehand.frame_fix", "must say how the frame was fixed"));
        }
        Ok(())
    }

    /// A positive top rail and a margin in 0 … half of it.
    fn readout(&self, max_counts: f64, margin: f64) -> Result<(), BundleError> {
        let max = self.finite("adc_max_counts", max_counts)?;
        if max <= 0.0 {
            return Err(self.err("adc_max_counts", format!("must be positive, got {max}")));
        }
        let margin = self.finite("rail_margin_counts", margin)?;
        if !(0.0..max / 2.0).contains(&margin) {
            return Err(self.err(
                "rail_margin_counts",
                format!("{margin} is not in 0 … {}", max / 2.0),
            ));
        }
        Ok(())
    }

    fn finite(&self, field: &str, v: f64) -> Result<f64, BundleError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.err(field, format!("not a finite number ({v})")))
        }
    }

    fn vec3(&self, field: &str, v: &[f64]) -> Result<Vector3<f64>, BundleError> {
        if v.len() != 3 {
            return Err(self.err(field, format!("expected 3 numbers, got {}", v.len())));
        }
        for (i, x) in v.iter().enumerate() {
            self.finite(&format!("{field}[{i}]"), *x)?;
        }
        Ok(Vector3::new(v[0], v[1], v[2]))
    }

    fn mat3(&self, field: &str, rows: &[Vec<f64>]) -> Result<Matrix3<f64>, BundleError> {
        if rows.len() != 3 || rows.iter().any(|r| r.len() != 3) {
            let shape: Vec<usize> = rows.iter().map(Vec::len).collect();
            return Err(self.err(
                field,
                format!("expected 3 rows of 3 numbers, got rows of lengths {shape:?}"),
            ));
        }
        let mut m = Matrix3::zeros();
        for (r, row) in rows.iter().enumerate() {
            for (c, x) in row.iter().enumerate() {
                m[(r, c)] = self.finite(&format!("{field}[{r}][{c}]"), *x)?;
            }
        }
        Ok(m)
    }

    fn some_fitted(&self, fitted: impl Iterator<Item = bool>) -> Result<(), BundleError> {
        let (mut n, mut yes) = (0usize, 0usize);
        for f in fitted {
            n += 1;
            yes += usize::from(f);
        }
        if yes == 0 {
            return Err(self.err(
                "sensors",
                format!("no sensor is fitted (fitted = false for all {n}): nothing calibrated"),
            ));
        }
        Ok(())
    }

    fn item(&self, field: &str, f: &ItemFile) -> Result<ExclusionTarget, BundleError> {
        ExclusionTarget::from_word(&f.what, f.id, f.index).map_err(|message| {
            let unknown = !ExclusionTarget::WORDS.contains(&f.what.as_str());
            let field = if unknown {
                format!("{field}.what")
            } else {
                field.to_string()
            };
            self.err(&field, message)
        })
    }

    /// The optional per-orientation tilts (SPEC §12.2).
    #[allow(clippy::type_complexity)]
    fn orientation_tilts(
        &self,
        file: &BundleFile,
    ) -> Result<(Vec<crate::holder::OrientationTilt>, bool), BundleError> {
        let per_orientation = match file.holder_model.as_deref() {
            None | Some("shared") => false,
            Some("per-orientation") => true,
            Some(other) => {
                return Err(self.err(
                    "holder_model",
                    format!(
                        "`{}` is neither `shared` nor `per-orientation`",
                        crate::toml_error::truncate_chars(
                            other,
                            crate::toml_error::MAX_QUOTED_CHARS
                        )
                    ),
                ));
            }
        };
        let mut tilts = Vec::with_capacity(file.orientation_tilts.len());
        for (i, t) in file.orientation_tilts.iter().enumerate() {
            let f = |name: &str| format!("orientation_tilts[{i}].{name}");
            let d = self.vec3(&f("direction"), &t.direction)?;
            if (d.norm() - 1.0).abs() > 1e-6 {
                return Err(self.err(&f("direction"), "is not a unit vector"));
            }
            let roll = self.finite(&f("roll_rad"), t.roll_rad)?;
            let tilt = self.magnet_axis(&t.tilt_rad).map_err(|_| {
                self.err(
                    &f("tilt_rad"),
                    format!("needs 2 finite tilts within {MAX_MAGNET_AXIS_OFFSET_DEG}°"),
                )
            })?;
            let std_rad = match &t.std_rad {
                Some(s) if s.len() == 2 && s.iter().all(|v| v.is_finite() && *v >= 0.0) => {
                    Some(nalgebra::Vector2::new(s[0], s[1]))
                }
                Some(_) => return Err(self.err(&f("std_rad"), "needs 2 numbers ≥ 0")),
                None => None,
            };
            tilts.push(crate::holder::OrientationTilt {
                nominal_direction: d,
                roll_rad: roll,
                poses: t.poses,
                tilt: tilt.tilt,
                std_rad,
            });
        }
        if per_orientation && tilts.is_empty() {
            return Err(self.err(
                "orientation_tilts",
                "holder_model = \"per-orientation\" needs the tilts",
            ));
        }
        Ok((tilts, per_orientation))
    }

    /// The optional keys of estimated offsets (SPEC §12); absent: from the baselines.
    fn offsets(&self, file: &BundleFile) -> Result<Option<BundleOffsets>, BundleError> {
        match file.offsets_source.as_deref() {
            None | Some(OFFSETS_FROM_BASELINES) => {
                if !file.run_backgrounds.is_empty() {
                    return Err(self.err(
                        "run_backgrounds",
                        "run backgrounds need offsets_source = \"estimated\"",
                    ));
                }
                return Ok(None);
            }
            Some(OFFSETS_ESTIMATED) => {}
            Some(other) => {
                return Err(self.err(
                    "offsets_source",
                    format!(
                        "`{}` is neither `{OFFSETS_FROM_BASELINES}` nor `{OFFSETS_ESTIMATED}`",
                        crate::toml_error::truncate_chars(
                            other,
                            crate::toml_error::MAX_QUOTED_CHARS
                        )
                    ),
                ));
            }
        }
        let mut std_counts = Vec::with_capacity(3 * file.sensors.len());
        for (i, s) in file.sensors.iter().enumerate() {
            match &s.offset_std_counts {
                Some(v) => std_counts.extend(
                    self.noise(&format!("sensors[{i}].offset_std_counts"), v)?
                        .iter(),
                ),
                None => std_counts.extend([0.0; 3]),
            }
        }
        let mut run_backgrounds = Vec::with_capacity(file.run_backgrounds.len());
        for (i, b) in file.run_backgrounds.iter().enumerate() {
            let f = |name: &str| format!("run_backgrounds[{i}].{name}");
            let field = self.vec3(&f("field_t"), &b.field_t)?;
            let std = self.vec3(&f("std_t"), &b.std_t)?;
            // A background is a field at the array: beyond a tesla it is damage.
            if field.iter().chain(std.iter()).any(|v| v.abs() > 1.0) || std.min() < 0.0 {
                return Err(self.err(
                    &f("field_t"),
                    "a background and its σ lie within ±1 T (σ ≥ 0)",
                ));
            }
            run_backgrounds.push((b.run.clone(), field, std));
        }
        Ok(Some(BundleOffsets {
            reason: file.offsets_reason.clone().unwrap_or_default(),
            std_counts,
            run_backgrounds,
        }))
    }

    fn bundle(&self, file: BundleFile) -> Result<CalibrationBundle, BundleError> {
        if file.rig.trim().is_empty() {
            return Err(self.err("rig", "empty rig name"));
        }
        if chrono::DateTime::parse_from_rfc3339(&file.created).is_err() {
            return Err(self.err(
                "created",
                format!(
                    "`{}` is not an RFC 3339 time",
                    crate::toml_error::truncate_chars(
                        &file.created,
                        crate::toml_error::MAX_QUOTED_CHARS
                    )
                ),
            ));
        }
        let moment = self.finite("moment_am2", file.moment_am2)?;
        if moment <= 0.0 {
            return Err(self.err("moment_am2", format!("must be positive, got {moment}")));
        }
        if file.sensors.is_empty() {
            return Err(self.err("sensors", "no sensors"));
        }
        let offsets = self.offsets(&file)?;
        let (orientation_tilts, per_orientation) = self.orientation_tilts(&file)?;
        let mut sensors = Vec::with_capacity(file.sensors.len());
        let mut ids = std::collections::BTreeSet::new();
        for (i, s) in file.sensors.iter().enumerate() {
            let f = |name: &str| format!("sensors[{i}].{name}");
            if !ids.insert(s.id) {
                return Err(self.err(&f("id"), format!("duplicate sensor id {}", s.id)));
            }
            let gain = self.mat3(&f("gain_counts_per_tesla"), &s.gain_counts_per_tesla)?;
            if s.fitted && is_singular(&gain) {
                return Err(self.err(&f("gain_counts_per_tesla"), "is singular"));
            }
            let rms = self.finite(&f("residual_rms_counts"), s.residual_rms_counts)?;
            if rms < 0.0 {
                return Err(self.err(&f("residual_rms_counts"), "is negative"));
            }
            let std = match (&s.position_std_m, &s.gain_std_counts_per_tesla) {
                (Some(p), Some(g)) => Some(ParameterStd {
                    position_m: self.vec3(&f("position_std_m"), p)?,
                    gain_counts_per_tesla: self.mat3(&f("gain_std_counts_per_tesla"), g)?,
                }),
                (None, None) => None,
                _ => {
                    return Err(self.err(
                        &f("position_std_m"),
                        "position_std_m and gain_std_counts_per_tesla go together",
                    ));
                }
            };
            let noise_counts = match &s.noise_counts {
                Some(n) => Some(self.noise(&f("noise_counts"), n)?),
                None => None,
            };
            sensors.push(BundleSensor {
                noise_counts,
                id: s.id,
                position_m: self.vec3(&f("position_m"), &s.position_m)?,
                k: self.vec3(&f("k"), &s.k)?,
                m: self.mat3(&f("m"), &s.m)?,
                gain_counts_per_tesla: gain,
                offset_counts: self.vec3(&f("offset_counts"), &s.offset_counts)?,
                residual_rms_counts: rms,
                fitted: s.fitted,
                std,
            });
        }
        self.some_fitted(sensors.iter().map(|s| s.fitted))?;
        let channels = 3 * sensors.len();
        let mut excluded = Vec::new();
        for (i, e) in file.excluded.iter().enumerate() {
            let field = format!("excluded[{i}]");
            let item = self.item(&field, e)?;
            match item {
                ExclusionTarget::Sensor { id } if !ids.contains(&id) => {
                    return Err(self.err(&format!("{field}.id"), format!("no sensor with id {id}")));
                }
                ExclusionTarget::Channel { index } if index >= channels => {
                    return Err(self.err(
                        &format!("{field}.index"),
                        format!("channel {index} is out of range ({channels} channels)"),
                    ));
                }
                _ => {}
            }
            excluded.push(Exclusion {
                item,
                reason: e.reason.clone().unwrap_or_default(),
            });
        }
        let mut downweighted = Vec::new();
        for (i, d) in file.downweighted.iter().enumerate() {
            let field = format!("downweighted[{i}]");
            let item = self.item(&field, d)?;
            let weight = d
                .weight
                .ok_or_else(|| self.err(&format!("{field}.weight"), "missing"))?;
            if !(0.0..=1.0).contains(&weight) {
                return Err(self.err(
                    &format!("{field}.weight"),
                    format!("{weight} is not in 0…1"),
                ));
            }
            downweighted.push(Downweighted { item, weight });
        }
        let moment_source = file
            .moment_source
            .unwrap_or_else(|| MOMENT_FROM_RIG.to_string());
        if moment_source != MOMENT_FROM_RIG && moment_source != MOMENT_CALIBRATED {
            return Err(self.err(
                "moment_source",
                format!(
                    "`{}` is neither `{MOMENT_FROM_RIG}` nor `{MOMENT_CALIBRATED}`",
                    crate::toml_error::truncate_chars(
                        &moment_source,
                        crate::toml_error::MAX_QUOTED_CHARS
                    )
                ),
            ));
        }
        let magnet_axis = match &file.magnet_axis_tilt_rad {
            None => None,
            Some(t) => Some(self.magnet_axis(t)?),
        };
        let readout = match (file.adc_max_counts, file.rail_margin_counts) {
            (Some(max_counts), Some(rail_margin_counts)) => {
                self.readout(max_counts, rail_margin_counts)?;
                Some(BundleReadout {
                    max_counts,
                    rail_margin_counts,
                })
            }
            (None, None) => None,
            _ => {
                return Err(self.err(
                    "adc_max_counts",
                    "adc_max_counts and rail_margin_counts go together",
                ));
            }
        };
        let magnet = file.magnet.unwrap_or_default();
        magnet
            .validate(crate::rig::MAX_MAGNET_SIZE_M)
            .map_err(|(key, message)| self.err(&format!("magnet.{key}"), message))?;
        Ok(CalibrationBundle {
            rig_name: file.rig,
            method: file.method,
            created: file.created,
            input_digest: file.input_digest,
            moment_am2: moment,
            moment_source,
            magnet_axis,
            readout,
            magnet,
            excluded,
            downweighted,
            sensors,
            volume: match &file.volume {
                None => None,
                Some(v) => Some(self.volume(v)?),
            },
            offsets,
            orientation_tilts,
            per_orientation,
            frame: match file.frame {
                Some(f) if f.trim().is_empty() => {
                    return Err(self.err("frame", "must name what fixed the frame"));
                }
                other => other,
            },
            freehand: match &file.freehand {
                None => None,
                Some(f) => Some(FreehandPoses {
                    frames: f.frames,
                    poses_used: f.poses_used,
                    anchors: f.anchors,
                    spread_std_m: self.vec3("freehand.spread_std_m", &f.spread_std_m)?,
                    direction_mean_length: f.direction_mean_length,
                    frame_fix: f.frame_fix.clone(),
                    uncertainty: f.uncertainty.clone(),
                    excluded_rows: f.excluded_rows,
                }),
            },
        })
    }

    /// The recorded working volume: a shape with its centre, size and axes.
    fn volume(
        &self,
        v: &crate::volume::VolumeFile,
    ) -> Result<crate::volume::WorkingVolume, BundleError> {
        let Some(shape) = v.shape else {
            return Err(self.err("volume.shape", "missing: box, cylinder or ellipsoid"));
        };
        if v.range_m.is_some() {
            return Err(self.err(
                "volume.range_m",
                "belongs in a rig's [volume], not a bundle's",
            ));
        }
        let volume = v
            .declared(shape)
            .map_err(|(field, message)| self.err(&field, message))?;
        volume
            .check()
            .map_err(|message| self.err("volume", message))?;
        Ok(volume)
    }
}

#[cfg(test)]
mod tests {
    use std::ops::ControlFlow;

    use super::*;
    use crate::calibration::test_support::*;
    use crate::calibration::{FitOptions, calibrate};

    fn sample() -> (CalibrationBundle, CalibrationResult) {
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 4);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 5);
        let mut input = CalibrationInput::from_captures(&rig, &set).unwrap();
        input.excluded_channels = vec![10];
        input.excluded_sensors = vec![32];
        let result = calibrate(&input, &FitOptions::default(), &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap();
        (
            CalibrationBundle::from_result(&result, &input).unwrap(),
            result,
        )
    }

    #[test]
    fn round_trips_through_a_file() {
        let (bundle, result) = sample();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bundle.toml");
        bundle.save(&path).unwrap();
        let back = CalibrationBundle::load(&path).unwrap();
        assert_eq!(back, bundle);
        assert_eq!(back.to_array_model(), result.array_model());
        assert_eq!(
            back.to_array_model().excluded_channels,
            vec![10, 93, 94, 95]
        );
        back.check_rig(&Rig::default_rig(), "b").unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("schema_version = 1") && text.contains("[units]"));
        assert!(text.contains("what = \"sensor\"") && text.contains("position_std_m"));
        assert!(text.contains("(held fixed by the fit)"), "{text}");
    }

    #[test]
    fn a_freehand_fits_frame_round_trips_and_old_bundles_have_none() {
        let (mut bundle, _) = sample();
        let plain = bundle.to_toml_string();
        assert!(!plain.contains("frame ="), "{plain}");
        // A bundle written before the frame was recorded loads as a platform fit.
        let old = CalibrationBundle::from_toml_str(&plain, "old").unwrap();
        assert_eq!(old.frame, None);
        bundle.frame = Some("3 anchor poses".into());
        let text = bundle.to_toml_string();
        assert!(text.contains("frame = \"3 anchor poses\""), "{text}");
        let back = CalibrationBundle::from_toml_str(&text, "b").unwrap();
        assert_eq!(back.frame.as_deref(), Some("3 anchor poses"));
        assert_eq!(back, bundle);
        let blank = text.replace("frame = \"3 anchor poses\"", "frame = \" \"");
        let err = CalibrationBundle::from_toml_str(&blank, "b.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("b.toml") && err.contains("frame"), "{err}");
    }

    /// A freehand fit's poses round-trip; a bundle without them loads with none; a count or
    /// length that cannot be is refused naming the key.
    #[test]
    fn a_freehand_fits_poses_round_trip_and_are_checked() {
        let (mut bundle, _) = sample();
        let plain = bundle.to_toml_string();
        assert!(!plain.contains("[freehand]"), "{plain}");
        assert_eq!(
            CalibrationBundle::from_toml_str(&plain, "old")
                .unwrap()
                .freehand,
            None
        );
        bundle.frame = Some("3 anchor poses".into());
        bundle.freehand = Some(FreehandPoses {
            frames: 1200,
            poses_used: 1180,
            anchors: 3,
            spread_std_m: Vector3::new(0.06, 0.02, 0.015),
            direction_mean_length: 0.12,
            frame_fix: "3 anchor poses (held in the fit)".into(),
            uncertainty: "32 sensors, position 0.9–1.5 mm".into(),
            excluded_rows: 2,
        });
        let text = bundle.to_toml_string();
        assert!(
            text.contains("[freehand]") && text.contains("poses_used = 1180"),
            "{text}"
        );
        let back = CalibrationBundle::from_toml_str(&text, "b").unwrap();
        assert_eq!(back, bundle);
        for (from, to, key) in [
            (
                "poses_used = 1180",
                "poses_used = 1201",
                "freehand.poses_used",
            ),
            (
                "direction_mean_length = 0.12",
                "direction_mean_length = 1.5",
                "freehand.direction_mean_length",
            ),
            (
                "frame_fix = \"3 anchor poses (held in the fit)\"",
                "frame_fix = \"\"",
                "freehand.frame_fix",
            ),
        ] {
            assert!(text.contains(from), "{from} not in {text}");
            let err = CalibrationBundle::from_toml_str(&text.replace(from, to), "b.toml")
                .unwrap_err()
                .to_string();
            assert!(err.contains("b.toml") && err.contains(key), "{err}");
        }
    }

    #[test]
    fn estimated_offsets_round_trip_and_old_bundles_have_none() {
        let (mut bundle, _) = sample();
        assert!(bundle.offsets.is_none());
        let plain: toml::Table = toml::from_str(&bundle.to_toml_string()).unwrap();
        assert!(!plain.contains_key("offsets_source") && !plain.contains_key("run_backgrounds"));
        let n = 3 * bundle.sensors.len();
        bundle.offsets = Some(BundleOffsets {
            reason: "no baseline".into(),
            std_counts: (0..n).map(|c| 0.1 + c as f64 * 0.01).collect(),
            run_backgrounds: vec![(
                "2".into(),
                Vector3::new(1e-5, -2e-6, 3e-7),
                Vector3::new(1e-8, 1e-8, 2e-8),
            )],
        });
        bundle.per_orientation = true;
        bundle.orientation_tilts = vec![crate::holder::OrientationTilt {
            nominal_direction: Vector3::y(),
            roll_rad: 0.5,
            poses: 33,
            tilt: nalgebra::Vector2::new(0.02, -0.01),
            std_rad: Some(nalgebra::Vector2::new(1e-3, 2e-3)),
        }];
        let text = bundle.to_toml_string();
        assert!(text.contains("offsets_source = \"estimated\""), "{text}");
        assert!(
            text.contains("holder_model = \"per-orientation\""),
            "{text}"
        );
        let back = CalibrationBundle::from_toml_str(&text, "t").unwrap();
        assert_eq!(back.offsets, bundle.offsets);
        assert_eq!(back.orientation_tilts, bundle.orientation_tilts);
        assert!(back.per_orientation);
        let bad = text.replace(
            "offsets_source = \"estimated\"",
            "offsets_source = \"guessed\"",
        );
        let err = CalibrationBundle::from_toml_str(&bad, "t")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("offsets_source") && err.contains("guessed"),
            "{err}"
        );
        let mut file: toml::Table = toml::from_str(&text).unwrap();
        file["run_backgrounds"].as_array_mut().unwrap()[0]
            .as_table_mut()
            .unwrap()
            .insert(
                "field_t".into(),
                toml::Value::try_from(vec![5.0, 0.0, 0.0]).unwrap(),
            );
        let huge = toml::to_string(&file).unwrap();
        let err = CalibrationBundle::from_toml_str(&huge, "t")
            .unwrap_err()
            .to_string();
        assert!(err.contains("run_backgrounds[0].field_t"), "{err}");
    }

    #[test]
    fn units_text_follows_the_moment_source() {
        let (mut bundle, _) = sample();
        bundle.moment_source = MOMENT_CALIBRATED.to_string();
        let text = bundle.to_toml_string();
        assert!(!text.contains("held fixed"), "{text}");
        assert!(
            text.contains("(estimated by the fit, see moment_source)"),
            "{text}"
        );
    }

    #[test]
    fn tracker_fields_are_checked_naming_the_field() {
        let (mut bundle, _) = sample();
        bundle.sensors[2].noise_counts = Some(Vector3::new(1.0, 1.5, 2.0));
        let good = bundle.to_toml_string();
        let back = CalibrationBundle::from_toml_str(&good, "b.toml").unwrap();
        assert_eq!(back.sensors[2].noise_counts, bundle.sensors[2].noise_counts);
        assert_eq!(
            back.readout,
            Some(BundleReadout {
                max_counts: 65535.0,
                rail_margin_counts: crate::rig::RAIL_MARGIN_COUNTS
            })
        );
        let cases = [
            (
                good.replacen(
                    "noise_counts = [\n    1.0,",
                    "noise_counts = [\n    -1.0,",
                    1,
                ),
                "sensors[2].noise_counts",
            ),
            (
                good.replacen("moment_source = \"rig\"", "moment_source = \"guess\"", 1),
                "moment_source",
            ),
            (
                good.replacen("rail_margin_counts = 10.0\n", "", 1),
                "go together",
            ),
            (
                good.replacen(
                    "rail_margin_counts = 10.0",
                    "rail_margin_counts = 40000.0",
                    1,
                ),
                "rail_margin_counts",
            ),
        ];
        for (text, needle) in cases {
            assert_ne!(text, good, "{needle}: the edit did not apply");
            let err = load_err(&text);
            assert!(err.contains(needle), "{needle}: {err}");
        }
    }

    fn load_err(text: &str) -> String {
        CalibrationBundle::from_toml_str(text, "b.toml")
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn corrupt_bundles_are_rejected_naming_the_field() {
        let (bundle, _) = sample();
        let good = bundle.to_toml_string();

        let truncated = &good[..good.len() / 2];
        let err = load_err(truncated);
        assert!(err.contains("b.toml"), "{err}");

        let err = load_err(&good.replacen("schema_version = 1", "schema_version = 7", 1));
        assert!(err.contains("schema_version") && err.contains('7'), "{err}");

        let nan = {
            let mut b = bundle.clone();
            b.sensors[3].gain_counts_per_tesla[(1, 2)] = f64::NAN;
            b.to_toml_string()
        };
        let err = load_err(&nan);
        assert!(
            err.contains("sensors[3].gain_counts_per_tesla[1][2]"),
            "{err}"
        );

        let bad_shape = {
            let mut b = bundle.clone();
            b.sensors[2].gain_counts_per_tesla = Matrix3::zeros();
            b.to_toml_string()
        };
        let err = load_err(&bad_shape);
        assert!(
            err.contains("sensors[2].gain_counts_per_tesla: is singular"),
            "{err}"
        );

        let dup = {
            let mut b = bundle.clone();
            b.sensors[5].id = 1;
            b.to_toml_string()
        };
        let err = load_err(&dup);
        assert!(
            err.contains("sensors[5].id") && err.contains("duplicate"),
            "{err}"
        );

        let inf = {
            let mut b = bundle.clone();
            b.sensors[0].position_m.y = f64::INFINITY;
            b.to_toml_string()
        };
        let err = load_err(&inf);
        assert!(err.contains("sensors[0].position_m[1]"), "{err}");

        let err = load_err(&good.replacen("what = \"channel\"", "what = \"axle\"", 1));
        assert!(err.contains("excluded[1].what"), "{err}");

        let err = CalibrationBundle::load(Path::new("/nonexistent/b.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("/nonexistent/b.toml"), "{err}");
    }

    #[test]
    fn shape_errors_name_the_field() {
        let (bundle, _) = sample();
        let mut file: toml::Table = toml::from_str(&bundle.to_toml_string()).unwrap();
        let sensors = file.get_mut("sensors").unwrap().as_array_mut().unwrap();
        let s = sensors[3].as_table_mut().unwrap();
        s.insert(
            "m".into(),
            toml::Value::Array(vec![toml::Value::Array(vec![1.0.into(), 0.0.into()])]),
        );
        let err = load_err(&toml::to_string(&file).unwrap());
        assert!(err.contains("sensors[3].m: expected 3 rows"), "{err}");
    }

    #[test]
    fn a_bundle_that_would_not_load_back_is_not_made() {
        let (bundle, result) = sample();
        bundle.validate("b").unwrap();
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 4);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 5);
        let input = CalibrationInput::from_captures(&rig, &set).unwrap();

        let mut nan = result.clone();
        nan.sensors[2].position_m.z = f64::NAN;
        let err = CalibrationBundle::from_result(&nan, &input)
            .unwrap_err()
            .to_string();
        assert!(err.contains("sensors[2] (id 3).position_m[2]"), "{err}");

        let mut none = bundle.clone();
        none.sensors.iter_mut().for_each(|s| s.fitted = false);
        let err = none.validate("b").unwrap_err().to_string();
        assert!(err.contains("no sensor is fitted"), "{err}");
        let err = load_err(&none.to_toml_string());
        assert!(
            err.contains("b.toml") && err.contains("no sensor is fitted"),
            "{err}"
        );
    }

    #[test]
    fn toml_errors_are_short_and_say_where() {
        let err = load_err("schema_version = 1\n");
        assert!(err.contains("missing field `rig`"), "{err}");
        assert!(!err.contains("line 1, column 1"), "{err}");
        let mut long = String::from("schema_version = 1\nrig = [");
        long.push_str(&"1, ".repeat(100_000));
        long.push_str("x]");
        let err = load_err(&long);
        assert!(err.len() < 400 && err.contains("line 2"), "{err}");
    }

    #[test]
    fn rig_ids_are_checked_by_id_and_named() {
        let (bundle, _) = sample();
        let rig = Rig::default_rig();
        let mut reversed = bundle.clone();
        reversed.sensors.reverse();
        let err = reversed.check_rig(&rig, "b").unwrap_err().to_string();
        assert!(
            err.contains("another order") && err.contains("id 32 in the bundle but 1"),
            "{err}"
        );
        let mut id99 = bundle.clone();
        id99.sensors[31].id = 99;
        let err = id99.check_rig(&rig, "b").unwrap_err().to_string();
        assert!(
            err.contains("sensor id 99 is in the bundle but not in the rig")
                && err.contains("sensor id 32 is in the rig but not in the bundle"),
            "{err}"
        );
    }

    #[test]
    fn rig_mismatch_is_reported() {
        let (mut bundle, _) = sample();
        bundle.sensors.pop();
        let err = bundle
            .check_rig(&Rig::default_rig(), "b.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("31 sensors"), "{err}");
    }

    #[test]
    fn the_magnet_model_travels_in_the_bundle_and_old_bundles_are_dipoles() {
        use crate::magnet::MagnetShape;
        let (mut bundle, _) = sample();
        assert_eq!(bundle.magnet, MagnetShape::Dipole);
        let dipole_text = bundle.to_toml_string();
        assert!(!dipole_text.contains("[magnet]"), "{dipole_text}");
        bundle.magnet = MagnetShape::Cylinder {
            diameter_m: 0.01,
            length_m: 0.01,
        };
        let text = bundle.to_toml_string();
        assert!(
            text.contains("[magnet]") && text.contains("shape = \"cylinder\""),
            "{text}"
        );
        let back = CalibrationBundle::from_toml_str(&text, "b.toml").unwrap();
        assert_eq!(back.magnet, bundle.magnet);
        assert_eq!(back.to_array_model().magnet, bundle.magnet);
        // Bad sizes and unknown keys are refused naming the key.
        let bad = text.replacen("diameter_m = 0.01", "diameter_m = -0.01", 1);
        let err = load_err(&bad);
        assert!(
            err.contains("magnet.diameter_m") && !err.contains('\n'),
            "{err}"
        );
        let unknown = text.replacen("shape = \"cylinder\"", "shape = \"disc\"", 1);
        let err = load_err(&unknown);
        assert!(err.contains("shape") && err.contains("disc"), "{err}");
    }
}

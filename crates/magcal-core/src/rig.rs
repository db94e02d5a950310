//! The sensor array: nominal geometry of every sensor, how its readings become counts (the
//! [`Readout`]: an analogue ADC chain or sensors that report µT) and the serial link it
//! streams over ([`LinkConfig`], SPEC §11).
//!
//! A rig file (`assets/rigs/*.toml`) is what a technician writes down; the calibration
//! corrects it. The default rig is compiled in so the program runs from any directory.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// The default wearable array of SPEC §4, compiled in.
pub const DEFAULT_RIG_TOML: &str = include_str!("../../../assets/rigs/wearable32.toml");

/// Fewest sensors a 5-DOF localization can work with (the paper's bound).
pub const MIN_SENSORS: usize = 5;

#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error("cannot read rig file {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("rig {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("rig {origin}: {field}: {message}")]
    Invalid {
        origin: String,
        field: String,
        message: String,
    },
}

/// Readings this close to an ADC rail count as clipped ([`Readout::is_at_rail`]).
pub const RAIL_MARGIN_COUNTS: f64 = 10.0;

/// How raw ADC counts relate to the field along one sensor axis (SPEC §1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdcChain {
    pub bits: u32,
    pub vref_v: f64,
    pub zero_v: f64,
    pub gain: f64,
    pub bridge_v: f64,
    pub sensitivity_mv_per_v_per_gauss: f64,
}

impl AdcChain {
    /// Largest count value the ADC can output.
    pub fn max_counts(&self) -> f64 {
        (2f64.powi(self.bits as i32)) - 1.0
    }

    /// A reading (or a mean of readings) within [`RAIL_MARGIN_COUNTS`] of either rail: the
    /// field was beyond the range, so the value is a bound, not a measurement.
    pub fn is_at_rail(&self, raw_counts: f64) -> bool {
        raw_counts >= self.max_counts() - RAIL_MARGIN_COUNTS || raw_counts <= RAIL_MARGIN_COUNTS
    }

    /// Counts at zero field (the reference voltage shifted into the ADC range).
    pub fn zero_field_counts(&self) -> f64 {
        self.zero_v / self.vref_v * self.max_counts()
    }

    /// Nominal counts per tesla: bridge sensitivity × supply × amplifier gain → volts → counts.
    pub fn counts_per_tesla(&self) -> f64 {
        let volts_per_gauss =
            self.sensitivity_mv_per_v_per_gauss * 1e-3 * self.bridge_v * self.gain;
        let volts_per_tesla = volts_per_gauss * 1e4;
        volts_per_tesla / self.vref_v * self.max_counts()
    }
}

/// Zero field of a µT link's fixed-point counts (SPEC §11): the middle of the u16 range.
pub const MICROTESLA_ZERO_COUNTS: f64 = 32768.0;
/// Default resolution of a µT link: 0.02 µT per count, so ±655 µT fits in a u16.
pub const DEFAULT_UT_PER_COUNT: f64 = 0.02;

/// How a reading becomes counts: every consumer asks the readout, never the chain's parts,
/// so a rig of digital sensors (µT) works wherever a rig of analogue ones does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Readout {
    /// Analogue bridges through an amplifier and ADC (`[adc]`, SPEC §1).
    Adc(AdcChain),
    /// Digital sensors reporting µT, carried as fixed-point counts:
    /// counts = [`MICROTESLA_ZERO_COUNTS`] + µT / `ut_per_count` (SPEC §11).
    Microtesla { ut_per_count: f64 },
}

impl Readout {
    /// Largest count value a reading can have.
    pub fn max_counts(&self) -> f64 {
        match self {
            Readout::Adc(adc) => adc.max_counts(),
            Readout::Microtesla { .. } => f64::from(u16::MAX),
        }
    }

    /// A reading (or a mean of readings) within [`RAIL_MARGIN_COUNTS`] of either rail: the
    /// field was beyond the range, so the value is a bound, not a measurement.
    pub fn is_at_rail(&self, raw_counts: f64) -> bool {
        raw_counts >= self.max_counts() - RAIL_MARGIN_COUNTS || raw_counts <= RAIL_MARGIN_COUNTS
    }

    /// Counts at zero field.
    pub fn zero_field_counts(&self) -> f64 {
        match self {
            Readout::Adc(adc) => adc.zero_field_counts(),
            Readout::Microtesla { .. } => MICROTESLA_ZERO_COUNTS,
        }
    }

    /// Nominal counts per tesla.
    pub fn counts_per_tesla(&self) -> f64 {
        match self {
            Readout::Adc(adc) => adc.counts_per_tesla(),
            Readout::Microtesla { ut_per_count } => 1e6 / ut_per_count,
        }
    }

    /// The ADC chain, for a rig that has one.
    pub fn adc(&self) -> Option<&AdcChain> {
        match self {
            Readout::Adc(adc) => Some(adc),
            Readout::Microtesla { .. } => None,
        }
    }
}

/// What the serial link carries (`[link] format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LinkFormat {
    /// The binary frames of SPEC §9.
    #[default]
    V1,
    /// One line of integers per sample (SPEC §11).
    Text,
}

/// How the values of a text line are separated (`[link] separator`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Separator {
    #[serde(rename = ",")]
    Comma,
    #[serde(rename = " ")]
    Space,
    #[serde(rename = "\t")]
    Tab,
    /// Any run of commas, semicolons, spaces and tabs.
    #[default]
    #[serde(rename = "auto")]
    Auto,
}

/// In which order a text line lists the 3n values (`[link] order`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ValueOrder {
    /// s01_x, s01_y, s01_z, s02_x, … (the v1 frame's order).
    #[default]
    SensorMajor,
    /// All x, then all y, then all z.
    AxisMajor,
}

/// What a text line's numbers are (`[link] unit`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum LinkUnit {
    /// Raw counts, through the rig's `[adc]` chain.
    #[default]
    #[serde(rename = "counts")]
    Counts,
    /// Microtesla (digital magnetometers), mapped to fixed-point counts.
    #[serde(rename = "uT")]
    Microtesla,
}

/// The rig's serial link (`[link]`, SPEC §11); the v1 defaults when the section is absent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    pub format: LinkFormat,
    pub baud: u32,
    /// Text only: only lines starting with this are frames (the prefix is cut off).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prefix: Option<String>,
    pub separator: Separator,
    pub order: ValueOrder,
    pub unit: LinkUnit,
    /// µT per fixed-point count for a `unit = "uT"` link.
    pub ut_per_count: f64,
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            format: LinkFormat::V1,
            baud: 921_600,
            prefix: None,
            separator: Separator::Auto,
            order: ValueOrder::SensorMajor,
            unit: LinkUnit::Counts,
            ut_per_count: DEFAULT_UT_PER_COUNT,
        }
    }
}

impl Default for AdcChain {
    fn default() -> Self {
        Self {
            bits: 16,
            vref_v: 3.3,
            zero_v: 1.8,
            gain: 51.0,
            bridge_v: 6.0,
            sensitivity_mv_per_v_per_gauss: 1.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagnetSpec {
    pub moment_am2: f64,
    /// The magnet's shape (SPEC §3.1); the point dipole when the rig names none.
    pub shape: crate::magnet::MagnetShape,
}

/// Largest magnet dimension a rig may give, metres.
pub const MAX_MAGNET_SIZE_M: f64 = 1.0;
/// Largest remanence a rig may give, tesla (sintered NdFeB reaches about 1.5 T).
pub const MAX_REMANENCE_T: f64 = 2.5;
/// A moment and a remanence that are both given must agree this closely (relative).
pub const MOMENT_REMANENCE_TOLERANCE: f64 = 0.01;

/// `[magnet]` as written: a moment, or a shape with a remanence, or both (consistent).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct MagnetFile {
    /// Keys magcal does not know: ignored in a rig that uses none of the shape keys (as such
    /// rigs always loaded), refused beside them (a misspelt size would be silently lost).
    #[serde(flatten, skip_serializing)]
    unknown: std::collections::BTreeMap<String, toml::Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    moment_am2: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    shape: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    diameter_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    length_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    width_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    height_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    remanence_t: Option<f64>,
}

impl MagnetFile {
    fn from_spec(spec: &MagnetSpec) -> MagnetFile {
        use crate::magnet::MagnetShape;
        let mut file = MagnetFile {
            moment_am2: Some(spec.moment_am2),
            ..MagnetFile::default()
        };
        match spec.shape {
            MagnetShape::Dipole => {}
            MagnetShape::Sphere { diameter_m } => {
                file.diameter_m = Some(diameter_m);
            }
            MagnetShape::Cylinder {
                diameter_m,
                length_m,
            } => {
                file.diameter_m = Some(diameter_m);
                file.length_m = Some(length_m);
            }
            MagnetShape::Cuboid {
                length_m,
                width_m,
                height_m,
            } => {
                file.length_m = Some(length_m);
                file.width_m = Some(width_m);
                file.height_m = Some(height_m);
            }
        }
        if spec.shape != MagnetShape::Dipole {
            file.shape = Some(spec.shape.name().to_string());
        }
        file
    }

    /// The checked magnet; errors name the key (`magnet.…`).
    fn resolve(&self) -> Result<MagnetSpec, (String, String)> {
        use crate::magnet::MagnetShape;
        let key = |k: &str| format!("magnet.{k}");
        let size = |k: &str, v: Option<f64>| -> Result<f64, (String, String)> {
            match v {
                None => Err((key(k), format!("missing: a {} needs it", self.shape_name()))),
                Some(v) if v.is_finite() && v > 0.0 && v <= MAX_MAGNET_SIZE_M => Ok(v),
                Some(v) => Err((
                    key(k),
                    format!("must be a length in metres in (0, {MAX_MAGNET_SIZE_M}], got {v}"),
                )),
            }
        };
        let unused = |k: &str, v: Option<f64>| -> Result<(), (String, String)> {
            match v {
                Some(_) => Err((
                    key(k),
                    format!(
                        "does not apply to a {} magnet: remove it",
                        self.shape_name()
                    ),
                )),
                None => Ok(()),
            }
        };
        let describes_a_shape = self.shape.is_some()
            || self.remanence_t.is_some()
            || [self.diameter_m, self.length_m, self.width_m, self.height_m]
                .iter()
                .any(Option::is_some);
        if describes_a_shape && let Some(name) = self.unknown.keys().next() {
            return Err((
                key(name),
                "unknown key: a magnet takes shape, diameter_m, length_m, width_m, height_m, \
                 remanence_t and moment_am2"
                    .into(),
            ));
        }
        let shape = match self.shape_name() {
            "dipole" => {
                unused("diameter_m", self.diameter_m)?;
                unused("length_m", self.length_m)?;
                unused("width_m", self.width_m)?;
                unused("height_m", self.height_m)?;
                MagnetShape::Dipole
            }
            "sphere" => {
                unused("length_m", self.length_m)?;
                unused("width_m", self.width_m)?;
                unused("height_m", self.height_m)?;
                MagnetShape::Sphere {
                    diameter_m: size("diameter_m", self.diameter_m)?,
                }
            }
            "cylinder" => {
                unused("width_m", self.width_m)?;
                unused("height_m", self.height_m)?;
                MagnetShape::Cylinder {
                    diameter_m: size("diameter_m", self.diameter_m)?,
                    length_m: size("length_m", self.length_m)?,
                }
            }
            "cuboid" => {
                unused("diameter_m", self.diameter_m)?;
                MagnetShape::Cuboid {
                    length_m: size("length_m", self.length_m)?,
                    width_m: size("width_m", self.width_m)?,
                    height_m: size("height_m", self.height_m)?,
                }
            }
            other => {
                return Err((
                    key("shape"),
                    format!(
                        "unknown shape {other:?}: use \"dipole\", \"sphere\", \"cylinder\" or \"cuboid\""
                    ),
                ));
            }
        };
        if let Some(m) = self.moment_am2
            && !(m.is_finite() && m > 0.0)
        {
            return Err((
                key("moment_am2"),
                format!("must be a positive number, got {m}"),
            ));
        }
        let from_remanence = match self.remanence_t {
            None => None,
            Some(br) if !(br.is_finite() && br > 0.0 && br <= MAX_REMANENCE_T) => {
                return Err((
                    key("remanence_t"),
                    format!("must be in (0, {MAX_REMANENCE_T}] T, got {br}"),
                ));
            }
            Some(br) => match shape.moment_from_remanence_am2(br) {
                Some(m) => Some((br, m)),
                None => {
                    return Err((
                        key("remanence_t"),
                        "a point dipole has no volume: give moment_am2, or a shape with its size"
                            .into(),
                    ));
                }
            },
        };
        let moment_am2 = match (self.moment_am2, from_remanence) {
            (Some(m), None) => m,
            (None, Some((_, m))) => m,
            (Some(m), Some((br, from_br))) => {
                if (m - from_br).abs() > MOMENT_REMANENCE_TOLERANCE * m {
                    return Err((
                        key("remanence_t"),
                        format!(
                            "{br} T gives this {} {from_br:.6} A·m², but moment_am2 = {m}: give one, or make them agree within {}%",
                            shape.describe(),
                            MOMENT_REMANENCE_TOLERANCE * 100.0
                        ),
                    ));
                }
                m
            }
            (None, None) => {
                return Err((
                    key("moment_am2"),
                    "missing: give moment_am2, or a shape with its size and remanence_t".into(),
                ));
            }
        };
        Ok(MagnetSpec { moment_am2, shape })
    }

    fn shape_name(&self) -> &str {
        self.shape.as_deref().unwrap_or("dipole")
    }
}

/// One three-axis sensor as mounted.
#[derive(Debug, Clone, PartialEq)]
pub struct Sensor {
    pub id: u32,
    pub position_m: Vector3<f64>,
    /// Rows are the sensor's x, y, z axes in world coordinates, so
    /// `field_sensor = world_to_sensor * field_world` with `world_to_sensor = axes`.
    pub axes: Matrix3<f64>,
}

impl Sensor {
    /// The rotation that takes a world vector into this sensor's axes.
    pub fn sensor_from_world(&self) -> Matrix3<f64> {
        self.axes
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    pub name: String,
    pub magnet: MagnetSpec,
    pub readout: Readout,
    pub link: LinkConfig,
    pub sensors: Vec<Sensor>,
    /// Where the magnet can be (`[volume]`, SPEC §7.1); empty when the rig does not say.
    pub volume: crate::volume::RigVolume,
}

/// A byte a text line may hold: printable ASCII, a space or a tab.
pub fn is_text_byte(b: u8) -> bool {
    b.is_ascii_graphic() || b == b' ' || b == b'\t'
}

/// Why a `[link]` prefix could never match a line, if it could not: the decoder takes only
/// printable ASCII (with spaces and tabs) and trims the line before matching the prefix.
pub fn unmatchable_prefix(prefix: &str) -> Option<String> {
    if let Some(c) = prefix
        .chars()
        .find(|&c| !(c.is_ascii() && is_text_byte(c as u8)))
    {
        return Some(format!(
            "holds {c:?}, which no line can match: text lines are printable ASCII (with spaces \
             and tabs)"
        ));
    }
    if prefix.starts_with([' ', '\t']) {
        return Some(
            "starts with a space or tab, which no line can match: lines are trimmed first".into(),
        );
    }
    None
}

/// On-disk layout; names fixed (SPEC §4, §11) because other tools read them.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RigFile {
    name: String,
    magnet: MagnetFile,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    adc: Option<AdcChain>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    link: Option<LinkConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    volume: Option<crate::volume::VolumeFile>,
    sensors: Vec<SensorFile>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SensorFile {
    id: u32,
    position_m: [f64; 3],
    axes: [[f64; 3]; 3],
}

impl Rig {
    /// The compiled-in default rig (`assets/rigs/wearable32.toml`).
    pub fn default_rig() -> Rig {
        Rig::built_in().clone()
    }

    /// The compiled-in default rig, parsed once (views that draw it every frame borrow it).
    pub fn built_in() -> &'static Rig {
        static BUILT_IN: std::sync::OnceLock<Rig> = std::sync::OnceLock::new();
        BUILT_IN.get_or_init(|| {
            // The asset is part of the binary and covered by tests, so failure is a build
            // defect.
            Rig::from_toml_str(DEFAULT_RIG_TOML, "built-in wearable-32")
                .unwrap_or_else(|e| panic!("built-in rig is invalid: {e}"))
        })
    }

    pub fn sensor_count(&self) -> usize {
        self.sensors.len()
    }

    pub fn channel_count(&self) -> usize {
        self.sensors.len() * 3
    }

    /// Loads a rig from a file; `"default"` or `"wearable-32"` name the built-in rig.
    pub fn load(path: &Path) -> Result<Rig, RigError> {
        let text = std::fs::read_to_string(path).map_err(|source| RigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Rig::from_toml_str(&text, &path.display().to_string())
    }

    /// Resolves a `--rig` argument: a path, or the built-in rig when absent.
    pub fn load_or_default(path: Option<&Path>) -> Result<Rig, RigError> {
        match path {
            None => Ok(Rig::default_rig()),
            Some(p) if p.as_os_str() == "default" || p.as_os_str() == "wearable-32" => {
                Ok(Rig::default_rig())
            }
            Some(p) => Rig::load(p),
        }
    }

    pub fn from_toml_str(text: &str, origin: &str) -> Result<Rig, RigError> {
        let file: RigFile = toml::from_str(text).map_err(|e| RigError::Parse {
            origin: origin.to_string(),
            message: crate::toml_error::describe(&e, text),
        })?;
        let invalid = |field: String, message: String| RigError::Invalid {
            origin: origin.to_string(),
            field,
            message,
        };
        let magnet = file
            .magnet
            .resolve()
            .map_err(|(field, message)| invalid(field, message))?;
        let link = file.link.clone().unwrap_or_default();
        let readout = match (file.adc, link.unit) {
            (Some(adc), LinkUnit::Counts) => Readout::Adc(validate_adc(adc, &invalid)?),
            (None, LinkUnit::Counts) => {
                return Err(invalid(
                    "adc".into(),
                    "missing: a rig reads counts through an [adc] chain unless its [link] has \
                     unit = \"uT\""
                        .into(),
                ));
            }
            (Some(_), LinkUnit::Microtesla) => {
                return Err(invalid(
                    "adc".into(),
                    "a [link] with unit = \"uT\" has no ADC chain: remove [adc]".into(),
                ));
            }
            (None, LinkUnit::Microtesla) => {
                let u = link.ut_per_count;
                // 1e-6 µT/count would put ±0.03 µT in the u16 range: nothing real is that fine.
                if !(u.is_finite() && (1e-6..=100.0).contains(&u)) {
                    return Err(invalid(
                        "link.ut_per_count".into(),
                        format!("must be a number in 1e-6…100 µT per count, got {u}"),
                    ));
                }
                Readout::Microtesla { ut_per_count: u }
            }
        };
        if link.baud == 0 {
            return Err(invalid("link.baud".into(), "must be positive".into()));
        }
        if let Some(prefix) = &link.prefix {
            if link.format != LinkFormat::Text {
                return Err(invalid(
                    "link.prefix".into(),
                    "applies to format = \"text\" only".into(),
                ));
            }
            if prefix.len() > 64 || prefix.contains(['\n', '\r']) {
                return Err(invalid(
                    "link.prefix".into(),
                    "must be one line of at most 64 bytes".into(),
                ));
            }
            if let Some(why) = unmatchable_prefix(prefix) {
                return Err(invalid("link.prefix".into(), why));
            }
        }
        if link.format == LinkFormat::V1 && link.unit == LinkUnit::Microtesla {
            return Err(invalid(
                "link.unit".into(),
                "v1 frames carry counts; unit = \"uT\" needs format = \"text\"".into(),
            ));
        }
        if file.sensors.len() < MIN_SENSORS {
            return Err(invalid(
                "sensors".into(),
                format!(
                    "{} sensors; localization needs at least {MIN_SENSORS}",
                    file.sensors.len()
                ),
            ));
        }
        let mut sensors = Vec::with_capacity(file.sensors.len());
        let mut seen = std::collections::BTreeSet::new();
        for (index, s) in file.sensors.iter().enumerate() {
            let label = format!("sensors[{index}] (id {})", s.id);
            if s.id == 0 {
                return Err(invalid(
                    format!("{label}.id"),
                    "sensor ids start at 1 (id NN is column sNN of a captures file)".into(),
                ));
            }
            if !seen.insert(s.id) {
                return Err(invalid(format!("{label}.id"), "duplicate sensor id".into()));
            }
            if s.position_m.iter().any(|v| !v.is_finite()) {
                return Err(invalid(
                    format!("{label}.position_m"),
                    format!("not finite: {:?}", s.position_m),
                ));
            }
            if s.axes.iter().flatten().any(|v| !v.is_finite()) {
                return Err(invalid(
                    format!("{label}.axes"),
                    "contains a non-finite number".into(),
                ));
            }
            let axes = Matrix3::from_fn(|r, c| s.axes[r][c]);
            for (r, name) in ["x", "y", "z"].iter().enumerate() {
                let norm = axes.row(r).norm();
                if (norm - 1.0).abs() > 1e-3 {
                    return Err(invalid(
                        format!("{label}.axes ({name} row)"),
                        format!("is not a unit vector (length {norm:.6})"),
                    ));
                }
            }
            // Near-orthogonal: a technician's nominal axes must be a rotation, up to rounding.
            for (a, b) in [(0usize, 1usize), (0, 2), (1, 2)] {
                let dot = axes.row(a).dot(&axes.row(b));
                if dot.abs() > 1e-3 {
                    return Err(invalid(
                        format!("{label}.axes"),
                        format!("rows {a} and {b} are not orthogonal (dot {dot:.6})"),
                    ));
                }
            }
            if axes.determinant() < 0.0 {
                return Err(invalid(
                    format!("{label}.axes"),
                    "is left-handed (determinant < 0)".into(),
                ));
            }
            sensors.push(Sensor {
                id: s.id,
                position_m: Vector3::from(s.position_m),
                axes,
            });
        }
        let volume = match &file.volume {
            None => crate::volume::RigVolume::default(),
            Some(v) => v
                .to_rig_volume()
                .map_err(|(field, message)| invalid(field, message))?,
        };
        Ok(Rig {
            name: file.name,
            magnet,
            readout,
            link,
            sensors,
            volume,
        })
    }

    pub fn to_toml_string(&self) -> String {
        let file = RigFile {
            name: self.name.clone(),
            magnet: MagnetFile::from_spec(&self.magnet),
            adc: self.readout.adc().copied(),
            // A v1 link at the defaults is written as no section, as rigs were before [link].
            link: (self.link != LinkConfig::default()).then(|| self.link.clone()),
            volume: self.volume_file(),
            sensors: self
                .sensors
                .iter()
                .map(|s| SensorFile {
                    id: s.id,
                    position_m: s.position_m.into(),
                    axes: [0, 1, 2].map(|r| [0, 1, 2].map(|c| s.axes[(r, c)])),
                })
                .collect(),
        };
        toml::to_string_pretty(&file).unwrap_or_default()
    }

    /// The `[volume]` table that reads back as [`Rig::volume`]; `None` when it says nothing.
    fn volume_file(&self) -> Option<crate::volume::VolumeFile> {
        let v = &self.volume;
        if v.declared.is_none() && v.range_m.is_none() {
            return None;
        }
        let mut file = v.declared.map(|d| d.to_file()).unwrap_or_default();
        file.range_m = v.range_m;
        Some(file)
    }

    /// The working volume of this rig without a bundle: its `[volume]`, or one derived from
    /// `poses_m` (calibration poses, may be empty) or the sensors' layout
    /// ([`crate::volume::resolve`]).
    pub fn working_volume(
        &self,
        poses_m: &[Vector3<f64>],
    ) -> (crate::volume::WorkingVolume, crate::volume::VolumeSource) {
        crate::volume::resolve(None, Some(&self.volume), &self.sensor_placements(), poses_m)
    }

    /// The sensors as the working volume's derivation sees them: positions and faces (the
    /// rows of `axes` are the sensor's axes in the world, its z row the face).
    pub fn sensor_placements(&self) -> Vec<crate::volume::SensorPlacement> {
        self.sensors
            .iter()
            .map(|s| crate::volume::SensorPlacement {
                position_m: s.position_m,
                normal: Some(s.axes.row(2).transpose()),
            })
            .collect()
    }

    /// The sensor ids in the rig's order.
    pub fn sensor_ids(&self) -> Vec<u32> {
        self.sensors.iter().map(|s| s.id).collect()
    }

    /// Index of the sensor with this id.
    pub fn sensor_index(&self, id: u32) -> Option<usize> {
        self.sensors.iter().position(|s| s.id == id)
    }

    /// Nominal gain matrix of one sensor: counts (sensor axes) per tesla (world).
    pub fn nominal_gain_counts_per_tesla(&self, index: usize) -> Matrix3<f64> {
        self.sensors[index].axes * self.readout.counts_per_tesla()
    }

    /// The distinct layer heights, ascending.
    pub fn layer_y_values(&self) -> Vec<f64> {
        let mut ys: Vec<f64> = self.sensors.iter().map(|s| s.position_m.y).collect();
        ys.sort_by(f64::total_cmp);
        ys.dedup_by(|a, b| (*a - *b).abs() < 1e-6);
        ys
    }
}

/// The `[adc]` checks: every factor positive, the product usable, zero below the reference.
fn validate_adc(
    adc: AdcChain,
    invalid: &dyn Fn(String, String) -> RigError,
) -> Result<AdcChain, RigError> {
    for (name, v) in [
        ("vref_v", adc.vref_v),
        ("zero_v", adc.zero_v),
        ("gain", adc.gain),
        ("bridge_v", adc.bridge_v),
        (
            "sensitivity_mv_per_v_per_gauss",
            adc.sensitivity_mv_per_v_per_gauss,
        ),
    ] {
        if !v.is_finite() || v <= 0.0 {
            return Err(invalid(
                format!("adc.{name}"),
                format!("must be a positive number, got {v}"),
            ));
        }
    }
    // Each factor may be sane and their product still overflow (fuzzing found 1e300 V).
    let per_tesla = adc.counts_per_tesla();
    if !(per_tesla.is_finite() && per_tesla > 0.0 && per_tesla < 1e15) {
        return Err(invalid(
            "adc".into(),
            format!("the chain's gain, {per_tesla:e} counts/T, is not a usable number"),
        ));
    }
    if adc.bits == 0 || adc.bits > 24 {
        return Err(invalid(
            "adc.bits".into(),
            format!("must be 1..=24, got {}", adc.bits),
        ));
    }
    if adc.zero_v >= adc.vref_v {
        return Err(invalid(
            "adc.zero_v".into(),
            format!(
                "{} V is not below the reference {} V",
                adc.zero_v, adc.vref_v
            ),
        ));
    }
    Ok(adc)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_rig_matches_spec_geometry() {
        let rig = Rig::default_rig();
        assert_eq!(rig.name, "wearable-32");
        assert_eq!(rig.sensor_count(), 32);
        assert_eq!(rig.layer_y_values(), vec![0.04, 0.12, 0.20, 0.28]);
        let s1 = &rig.sensors[0];
        let phi = 22.5f64.to_radians();
        assert!(
            (s1.position_m - Vector3::new(0.22 * phi.cos(), 0.04, 0.17 * phi.sin())).norm() < 1e-9
        );
        // z axis points radially inward, y is up, x = y × z.
        let z = s1.axes.row(2).transpose();
        assert!((z + Vector3::new(phi.cos(), 0.0, phi.sin())).norm() < 1e-9);
        let x = s1.axes.row(0).transpose();
        let y = s1.axes.row(1).transpose();
        assert!((y.cross(&z) - x).norm() < 1e-9);
        assert_eq!(
            rig.sensors.iter().map(|s| s.id).collect::<Vec<_>>(),
            (1..=32).collect::<Vec<_>>()
        );
    }

    #[test]
    fn adc_chain_matches_spec_figures() {
        let adc = AdcChain::default();
        assert!((adc.zero_field_counts() - 35746.4).abs() < 0.5);
        let per_ut = adc.counts_per_tesla() * 1e-6;
        assert!((per_ut - 60.77).abs() < 0.01, "{per_ut}");
    }

    #[test]
    fn validation_names_sensor_and_field() {
        let bad = DEFAULT_RIG_TOML.replacen("position_m = [0.203253497152", "position_m = [nan", 1);
        let err = Rig::from_toml_str(&bad, "test.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("id 1") && err.contains("position_m"), "{err}");

        let dup = DEFAULT_RIG_TOML.replacen("id = 2\n", "id = 1\n", 1);
        let err = Rig::from_toml_str(&dup, "test.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("duplicate"), "{err}");

        let skew = DEFAULT_RIG_TOML.replacen("[0.0, 1.0, 0.0]", "[0.0, 1.0, 0.2]", 1);
        let err = Rig::from_toml_str(&skew, "test.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("axes"), "{err}");

        let err = Rig::from_toml_str("name = 3", "x.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("x.toml"), "{err}");

        let err = Rig::from_toml_str("name = \"x\"", "x.toml")
            .unwrap_err()
            .to_string();
        assert_eq!(err, "rig x.toml: missing field `magnet`");

        let zero = DEFAULT_RIG_TOML.replacen("id = 1\n", "id = 0\n", 1);
        let err = Rig::from_toml_str(&zero, "test.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("id 0") && err.contains("start at 1"), "{err}");
    }

    #[test]
    fn round_trips_through_toml() {
        let rig = Rig::default_rig();
        let back = Rig::from_toml_str(&rig.to_toml_string(), "round trip").unwrap();
        assert_eq!(rig, back);
    }

    fn without_adc(extra: &str) -> String {
        let start = DEFAULT_RIG_TOML.find("[adc]").unwrap();
        let end = DEFAULT_RIG_TOML.find("[[sensors]]").unwrap();
        format!(
            "{}{extra}\n{}",
            &DEFAULT_RIG_TOML[..start],
            &DEFAULT_RIG_TOML[end..]
        )
    }

    #[test]
    fn a_microtesla_rig_needs_no_adc_and_maps_to_fixed_point() {
        let text = without_adc("[link]\nformat = \"text\"\nunit = \"uT\"\nut_per_count = 0.05\n");
        let rig = Rig::from_toml_str(&text, "ut.toml").unwrap();
        assert_eq!(rig.readout, Readout::Microtesla { ut_per_count: 0.05 });
        assert_eq!(rig.readout.zero_field_counts(), 32768.0);
        // 20 counts per µT.
        assert!((rig.readout.counts_per_tesla() * 1e-6 - 20.0).abs() < 1e-9);
        assert!(rig.readout.is_at_rail(65535.0) && !rig.readout.is_at_rail(32768.0));
        let back = Rig::from_toml_str(&rig.to_toml_string(), "round trip").unwrap();
        assert_eq!(rig, back);
    }

    #[test]
    fn a_rig_without_adc_or_with_both_is_refused_by_name() {
        let err = Rig::from_toml_str(&without_adc(""), "x.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("adc") && err.contains("uT"), "{err}");
        let both = DEFAULT_RIG_TOML.replacen(
            "[adc]",
            "[link]\nformat = \"text\"\nunit = \"uT\"\n\n[adc]",
            1,
        );
        let err = Rig::from_toml_str(&both, "x.toml").unwrap_err().to_string();
        assert!(err.contains("remove [adc]"), "{err}");
        let v1_ut = without_adc("[link]\nunit = \"uT\"\n");
        let err = Rig::from_toml_str(&v1_ut, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("link.unit"), "{err}");
    }

    #[test]
    fn a_text_link_section_parses_every_field() {
        let text = DEFAULT_RIG_TOML.replacen(
            "[adc]",
            "[link]\nformat = \"text\"\nbaud = 115200\nprefix = \"Raw:\"\nseparator = \"\\t\"\norder = \"axis-major\"\nunit = \"counts\"\n\n[adc]",
            1,
        );
        let rig = Rig::from_toml_str(&text, "text.toml").unwrap();
        assert_eq!(
            rig.link,
            LinkConfig {
                format: LinkFormat::Text,
                baud: 115_200,
                prefix: Some("Raw:".into()),
                separator: Separator::Tab,
                order: ValueOrder::AxisMajor,
                unit: LinkUnit::Counts,
                ut_per_count: DEFAULT_UT_PER_COUNT,
            }
        );
        assert!(matches!(rig.readout, Readout::Adc(_)));
        assert_eq!(
            Rig::from_toml_str(&rig.to_toml_string(), "rt").unwrap(),
            rig
        );
        // A prefix the text decoder could never match is refused, the key named.
        for (prefix, why) in [
            ("\\u00b5T:", "'µ'"),
            ("Raw\\u0000", "'\\0'"),
            ("Raw\\u001b", "'\\u{1b}'"),
            (" Raw:", "starts with a space"),
        ] {
            let text = text.replace("prefix = \"Raw:\"", &format!("prefix = \"{prefix}\""));
            let err = Rig::from_toml_str(&text, "text.toml")
                .unwrap_err()
                .to_string();
            assert!(
                err.contains("link.prefix") && err.contains(why),
                "{prefix:?}: {err}"
            );
        }
        assert_eq!(Rig::default_rig().link, LinkConfig::default());
        assert!(!Rig::default_rig().to_toml_string().contains("[link]"));
    }

    fn with_magnet(section: &str) -> String {
        let start = DEFAULT_RIG_TOML.find("[magnet]").unwrap();
        let end = start + DEFAULT_RIG_TOML[start..].find("\n[").unwrap();
        format!(
            "{}[magnet]\n{section}\n{}",
            &DEFAULT_RIG_TOML[..start],
            &DEFAULT_RIG_TOML[end..]
        )
    }

    #[test]
    fn a_rig_names_its_magnet_shape_with_a_moment_or_a_remanence() {
        use crate::magnet::MagnetShape;
        assert_eq!(Rig::default_rig().magnet.shape, MagnetShape::Dipole);
        assert!(!Rig::default_rig().to_toml_string().contains("shape"));
        let cylinder = MagnetShape::Cylinder {
            diameter_m: 0.01,
            length_m: 0.01,
        };
        let by_remanence = Rig::from_toml_str(
            &with_magnet(
                "shape = \"cylinder\"\ndiameter_m = 0.01\nlength_m = 0.01\nremanence_t = 1.2",
            ),
            "cyl.toml",
        )
        .unwrap();
        assert_eq!(by_remanence.magnet.shape, cylinder);
        // 1.2 T · π/4 · 1e-6 m³ / μ0 = 0.75 A·m².
        assert!((by_remanence.magnet.moment_am2 - 0.75).abs() < 1e-12);
        let both = Rig::from_toml_str(
            &with_magnet(
                "shape = \"cylinder\"\ndiameter_m = 0.01\nlength_m = 0.01\nremanence_t = 1.2\nmoment_am2 = 0.751",
            ),
            "cyl.toml",
        )
        .unwrap();
        assert_eq!(both.magnet.moment_am2, 0.751);
        let back = Rig::from_toml_str(&both.to_toml_string(), "round trip").unwrap();
        assert_eq!(back, both);
        let cuboid = Rig::from_toml_str(
            &with_magnet(
                "shape = \"cuboid\"\nlength_m = 0.005\nwidth_m = 0.01\nheight_m = 0.01\nmoment_am2 = 0.4",
            ),
            "cub.toml",
        )
        .unwrap();
        assert_eq!(
            cuboid.magnet.shape,
            MagnetShape::Cuboid {
                length_m: 0.005,
                width_m: 0.01,
                height_m: 0.01
            }
        );
        assert_eq!(
            Rig::from_toml_str(&cuboid.to_toml_string(), "rt").unwrap(),
            cuboid
        );
    }

    #[test]
    fn bad_magnet_keys_are_refused_in_one_line_naming_the_file_and_key() {
        for (section, key, why) in [
            (
                "shape = \"cylinder\"\nlength_m = 0.01\nmoment_am2 = 0.3",
                "magnet.diameter_m",
                "missing",
            ),
            (
                "shape = \"cylinder\"\ndiameter_m = -0.01\nlength_m = 0.01\nmoment_am2 = 0.3",
                "magnet.diameter_m",
                "(0, 1]",
            ),
            (
                "shape = \"cylinder\"\ndiameter_m = 0.01\nlength_m = 2.0\nmoment_am2 = 0.3",
                "magnet.length_m",
                "(0, 1]",
            ),
            (
                "shape = \"sphere\"\ndiameter_m = 0.01\nlength_m = 0.01\nmoment_am2 = 0.3",
                "magnet.length_m",
                "does not apply",
            ),
            (
                "shape = \"disc\"\nmoment_am2 = 0.3",
                "magnet.shape",
                "unknown shape",
            ),
            ("remanence_t = 1.2", "magnet.remanence_t", "no volume"),
            (
                "diameter_m = 0.01\nmoment_am2 = 0.3",
                "magnet.diameter_m",
                "dipole",
            ),
            (
                "shape = \"sphere\"\ndiameter_m = 0.01\nremanence_t = 9.0",
                "magnet.remanence_t",
                "(0, 2.5]",
            ),
            (
                "shape = \"sphere\"\ndiameter_m = 0.01",
                "magnet.moment_am2",
                "missing",
            ),
            ("moment_am2 = -1.0", "magnet.moment_am2", "positive"),
            (
                "shape = \"cylinder\"\ndiameter_m = 0.01\nlength_m = 0.01\nremanence_t = 1.2\nmoment_am2 = 0.3",
                "magnet.remanence_t",
                "0.750000 A·m², but moment_am2 = 0.3",
            ),
        ] {
            let err = Rig::from_toml_str(&with_magnet(section), "bench.toml")
                .unwrap_err()
                .to_string();
            assert!(
                err.starts_with("rig bench.toml: ") && err.contains(key) && err.contains(why),
                "{section:?}: {err}"
            );
            assert!(!err.contains('\n'), "{err}");
        }
        let err = Rig::from_toml_str(
            &with_magnet("shape = \"sphere\"\ndiameter = 0.01\nmoment_am2 = 0.3"),
            "bench.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("magnet.diameter") && err.contains("unknown key"),
            "{err}"
        );
        // A rig of before shapes keeps loading with whatever else its [magnet] noted.
        let old = Rig::from_toml_str(
            &with_magnet("moment_am2 = 0.3\ngrade = \"N45\""),
            "old.toml",
        )
        .unwrap();
        assert_eq!(old.magnet.moment_am2, 0.3);
    }

    // The working volume of a rig (SPEC §7.1), from its sensors or its `[volume]` table.
    use crate::volume::{Layout, VolumeShape, VolumeSource};

    const PATCH: &str = include_str!("../../../assets/rigs/patch-4x4-ut.toml");

    #[test]
    fn the_default_rig_is_a_ring_with_the_old_cylinder() {
        let rig = Rig::default_rig();
        let (v, source) = rig.working_volume(&[]);
        assert_eq!(source, VolumeSource::Layout(Layout::Ring));
        assert_eq!(v.shape, VolumeShape::Cylinder);
        let axis = v.world_from_volume.column(2).into_owned();
        assert!((axis - Vector3::y()).norm() < 1e-9, "{}", v.describe());
        let mut semi = [v.half_extents_m.x, v.half_extents_m.y];
        semi.sort_by(f64::total_cmp);
        assert!(
            (semi[0] - 0.17).abs() < 1e-9 && (semi[1] - 0.22).abs() < 1e-9,
            "{}",
            v.describe()
        );
        assert!(
            (v.centre_m - Vector3::new(0.0, 0.16, 0.0)).norm() < 1e-9,
            "{}",
            v.describe()
        );
        assert!((v.half_extents_m.z - 0.16).abs() < 1e-9, "{}", v.describe());
    }

    #[test]
    fn a_ring_of_calibrated_positions_keeps_its_level_axis_and_layers() {
        // Positions scattered by up to 5 mm, as a calibration leaves them.
        let mut rig = Rig::default_rig();
        for (i, s) in rig.sensors.iter_mut().enumerate() {
            let k = i as f64;
            s.position_m += Vector3::new((1.3 * k).sin(), (2.1 * k).cos(), (0.7 * k).sin()) * 0.005;
        }
        let (v, source) = rig.working_volume(&[]);
        assert_eq!(source, VolumeSource::Layout(Layout::Ring));
        assert_eq!(
            v.world_from_volume.column(2).into_owned(),
            Vector3::y(),
            "{}",
            v.describe()
        );
        // Half the layers' 8 cm spacing beyond the outer layers, as for the nominal ring.
        assert!(
            (v.half_extents_m.z - 0.16).abs() < 0.006,
            "{}",
            v.describe()
        );
    }

    #[test]
    fn poses_do_not_replace_a_rings_own_interior() {
        let poses: Vec<Vector3<f64>> = [0.02, 0.04, 0.06]
            .iter()
            .map(|h| Vector3::new(0.009, *h, 0.018))
            .collect();
        let (_, source) = Rig::default_rig().working_volume(&poses);
        assert_eq!(source, VolumeSource::Layout(Layout::Ring));
    }

    #[test]
    fn a_rigs_volume_keys_are_checked_and_named_with_the_rig_file() {
        let with = |table: &str| PATCH.replace("[volume]\nrange_m = 0.08", table);
        let rig = Rig::from_toml_str(
            &with("[volume]\nshape = \"ellipsoid\"\ncentre_m = [0, 0.04, 0]\nsemi_axes_m = [0.03, 0.04, 0.03]\naxis = [0, 1, 0]"),
            "p.toml",
        )
        .unwrap();
        let (v, source) = rig.working_volume(&[]);
        assert_eq!(source, VolumeSource::Rig);
        assert_eq!(v.shape, VolumeShape::Ellipsoid);
        // It round-trips through the rig's TOML (a session keeps a copy).
        let again = Rig::from_toml_str(&rig.to_toml_string(), "copy").unwrap();
        assert_eq!(again.volume, rig.volume);
        for (table, key) in [
            ("[volume]\nrange = 1", "unknown field `range`"),
            ("[volume]\nrange_m = 0", "volume.range_m"),
            (
                "[volume]\nshape = \"box\"\ncentre_m = [0, 0, 0]\nradius_m = 0.1",
                "volume.radius_m",
            ),
        ] {
            let err = Rig::from_toml_str(&with(table), "p.toml")
                .unwrap_err()
                .to_string();
            assert!(
                err.starts_with("rig p.toml") && err.contains(key) && !err.contains('\n'),
                "{err}"
            );
        }
    }
}

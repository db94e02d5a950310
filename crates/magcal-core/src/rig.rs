//! The sensor array: nominal geometry of every sensor and the analogue signal chain.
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

/// Readings this close to an ADC rail count as clipped ([`AdcChain::is_at_rail`]).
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

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MagnetSpec {
    pub moment_am2: f64,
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
    pub adc: AdcChain,
    pub sensors: Vec<Sensor>,
}

/// On-disk layout; names fixed by the issue because other tools read them.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RigFile {
    name: String,
    magnet: MagnetSpec,
    adc: AdcChain,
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
        // The asset is part of the binary and covered by tests, so failure is a build defect.
        Rig::from_toml_str(DEFAULT_RIG_TOML, "built-in wearable-32")
            .unwrap_or_else(|e| panic!("built-in rig is invalid: {e}"))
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
        if !file.magnet.moment_am2.is_finite() || file.magnet.moment_am2 <= 0.0 {
            return Err(invalid(
                "magnet.moment_am2".into(),
                format!("must be a positive number, got {}", file.magnet.moment_am2),
            ));
        }
        let adc = file.adc;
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
        Ok(Rig {
            name: file.name,
            magnet: file.magnet,
            adc,
            sensors,
        })
    }

    pub fn to_toml_string(&self) -> String {
        let file = RigFile {
            name: self.name.clone(),
            magnet: self.magnet,
            adc: self.adc,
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
        self.sensors[index].axes * self.adc.counts_per_tesla()
    }

    /// The distinct layer heights, ascending.
    pub fn layer_y_values(&self) -> Vec<f64> {
        let mut ys: Vec<f64> = self.sensors.iter().map(|s| s.position_m.y).collect();
        ys.sort_by(f64::total_cmp);
        ys.dedup_by(|a, b| (*a - *b).abs() < 1e-6);
        ys
    }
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
}

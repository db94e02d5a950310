//! What the operator leaves out of a session's fits, in one place (SPEC §13.1): the one type
//! naming a sensor, a channel or a pose ([`ExclusionTarget`], also what a calibration result
//! and a bundle record as left out), the session's `exclusions.toml` that lists them with
//! their reasons ([`SuggestedExclusions`]: its format, parsing and validation), and what such
//! a list means for a fit's input ([`SuggestedExclusions::fit_lists`]).
//!
//! Health suggests exclusions and the session keeps them; both depend on this module, neither
//! on the other for it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::captures::CaptureSet;
use crate::protocol::StepKind;
use crate::rig::Rig;

/// Why a session's exclusions could not be read; names the file.
#[derive(Debug, thiserror::Error)]
pub enum ExclusionsError {
    /// The OS error is part of the message, not chained as a source too (printed once).
    #[error("{}: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{origin}: {message}")]
    Invalid { origin: String, message: String },
}

/// Something left out of a fit and of localization: a sensor, one channel of one, or a pose.
///
/// A pose's index counts what its list counts: in a session's exclusions
/// ([`SuggestedExclusions`]) the non-baseline captures in file order, as a health report
/// does; in a calibration result and a bundle the calibration input's poses
/// ([`SuggestedExclusions::to_calibration_exclusions`] maps one onto the other).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase", deny_unknown_fields)]
pub enum ExclusionTarget {
    Sensor {
        id: u32,
    },
    /// Channel index, 3 · sensor index + axis.
    Channel {
        index: usize,
    },
    Pose {
        index: usize,
    },
}

impl ExclusionTarget {
    /// Every kind's [`ExclusionTarget::word`].
    pub const WORDS: [&'static str; 3] = ["sensor", "channel", "pose"];

    /// The word a file names the kind by (`sensor`, `channel`, `pose`: SPEC §12's `what`,
    /// `exclusions.toml`'s `type`).
    pub fn word(&self) -> &'static str {
        match self {
            ExclusionTarget::Sensor { .. } => "sensor",
            ExclusionTarget::Channel { .. } => "channel",
            ExclusionTarget::Pose { .. } => "pose",
        }
    }

    /// The target a file names by its kind's `word` and an `id` (sensor) or an `index`
    /// (channel, pose); the message says what is missing or unknown.
    pub fn from_word(
        word: &str,
        id: Option<u32>,
        index: Option<usize>,
    ) -> Result<ExclusionTarget, String> {
        let need_index = || index.ok_or_else(|| format!("`what = \"{word}\"` needs an `index`"));
        match word {
            "sensor" => id
                .map(|id| ExclusionTarget::Sensor { id })
                .ok_or_else(|| "`what = \"sensor\"` needs an `id`".to_string()),
            "channel" => Ok(ExclusionTarget::Channel {
                index: need_index()?,
            }),
            "pose" => Ok(ExclusionTarget::Pose {
                index: need_index()?,
            }),
            other => Err(format!("`{other}` is not one of sensor, channel, pose")),
        }
    }

    /// "sensor 12", "sensor 5 y", "pose 40": a channel is named by its sensor's id
    /// (`sensor_id` of a sensor index), or by its index when the array has no such sensor.
    pub fn describe(&self, sensor_id: impl Fn(usize) -> Option<u32>) -> String {
        match *self {
            ExclusionTarget::Sensor { id } => format!("sensor {id}"),
            ExclusionTarget::Channel { index } => match sensor_id(index / 3) {
                Some(id) => format!("sensor {id} {}", ["x", "y", "z"][index % 3]),
                None => format!("channel {index}"),
            },
            ExclusionTarget::Pose { index } => format!("pose {index}"),
        }
    }
}

/// "sensor 12", "sensor 5 y", "pose 40", with `rig`'s sensor ids.
pub fn describe_target(target: &ExclusionTarget, rig: &Rig) -> String {
    target.describe(|i| rig.sensors.get(i).map(|s| s.id))
}

/// Something left out of a fit, and why (what a calibration result and a bundle record).
#[derive(Debug, Clone, PartialEq)]
pub struct Exclusion {
    pub item: ExclusionTarget,
    pub reason: String,
}

/// What a session's exclusions leave out of one fit ([`SuggestedExclusions::fit_lists`]).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct FitExclusions {
    /// Sensor ids.
    pub sensors: Vec<u32>,
    /// Channel indices (3 · sensor index + axis) of sensors not excluded as a whole.
    pub channels: Vec<usize>,
    /// Indices among the calibration input's poses.
    pub poses: Vec<usize>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuggestedExclusion {
    pub target: ExclusionTarget,
    pub reason: String,
}

/// Exclusions derived from failed findings, each with its reason.
// Unknown keys are refused: a misspelt table or key (`[[item]]`, `reson`) must not silently
// drop an exclusion.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuggestedExclusions {
    pub items: Vec<SuggestedExclusion>,
}

impl SuggestedExclusions {
    /// The exclusions as a session's `exclusions.toml`.
    pub fn to_toml_string(&self) -> String {
        let body = toml::to_string_pretty(self).unwrap_or_default();
        format!(
            "# What the operator chose to leave out of this session's fits (magcal health).\n\
             # Poses are counted over the non-baseline captures in file order, from 0.\n{body}"
        )
    }

    /// Parses an `exclusions.toml`; `origin` names the file in the error.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ExclusionsError> {
        toml::from_str(text).map_err(|e| ExclusionsError::Invalid {
            origin: origin.to_string(),
            message: crate::toml_error::describe(&e, text),
        })
    }

    /// Reads a session's `exclusions.toml` at `path`: none when there is no file; a damaged
    /// one (not UTF-8, not TOML, an unknown key) is an error naming the file, line and column,
    /// never "no exclusions".
    pub fn read(path: &Path) -> Result<Self, ExclusionsError> {
        let bytes = match std::fs::read(path) {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Self::default()),
            Err(error) => {
                return Err(ExclusionsError::Io {
                    path: path.to_path_buf(),
                    error,
                });
            }
        };
        let origin = path.display().to_string();
        let text = std::str::from_utf8(&bytes).map_err(|e| {
            let valid = String::from_utf8_lossy(&bytes[..e.valid_up_to()]);
            let (line, column) = crate::toml_error::line_column(&valid, valid.len());
            ExclusionsError::Invalid {
                origin: origin.clone(),
                message: format!(
                    "line {line}, column {column}: not UTF-8 text (a binary or damaged file)"
                ),
            }
        })?;
        Self::from_toml_str(text, &origin)
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    pub fn sensor_ids(&self) -> Vec<u32> {
        self.items
            .iter()
            .filter_map(|e| match e.target {
                ExclusionTarget::Sensor { id } => Some(id),
                _ => None,
            })
            .collect()
    }

    pub fn channels(&self) -> Vec<usize> {
        self.items
            .iter()
            .filter_map(|e| match e.target {
                ExclusionTarget::Channel { index } => Some(index),
                _ => None,
            })
            .collect()
    }

    /// Pose indices as in the report.
    pub fn pose_indices(&self) -> Vec<usize> {
        self.items
            .iter()
            .filter_map(|e| match e.target {
                ExclusionTarget::Pose { index } => Some(index),
                _ => None,
            })
            .collect()
    }

    /// The excluded poses as indices among the `pose`-kind captures only (what a calibration
    /// input counts); excluded `test` captures have no such index and are dropped.
    pub fn calibration_pose_indices(&self, captures: &CaptureSet) -> Vec<usize> {
        let map = calibration_pose_index_map(captures);
        self.pose_indices()
            .into_iter()
            .filter_map(|i| map.get(i).copied().flatten())
            .collect()
    }

    /// Channels a localization must ignore: the excluded channels plus every channel of an
    /// excluded sensor, given the rig's sensor order.
    pub fn all_channels(&self, rig: &Rig) -> Vec<usize> {
        let mut out = self.channels();
        for id in self.sensor_ids() {
            if let Some(i) = rig.sensor_index(id) {
                out.extend(3 * i..3 * i + 3);
            }
        }
        out.sort_unstable();
        out.dedup();
        out
    }

    /// What these exclusions leave out of a fit of `captures` over `rig` (SPEC §13.1): the
    /// excluded sensors, the excluded channels of sensors not excluded as a whole (a sensor's
    /// exclusion covers its channels), and the excluded poses as indices among the
    /// `pose`-kind captures (what a calibration input counts); each sorted, once.
    pub fn fit_lists(&self, rig: &Rig, captures: &CaptureSet) -> FitExclusions {
        let mut sensors = self.sensor_ids();
        let mut channels: Vec<usize> = self
            .channels()
            .into_iter()
            .filter(|&c| {
                rig.sensors
                    .get(c / 3)
                    .is_some_and(|s| !sensors.contains(&s.id))
            })
            .collect();
        let mut poses = self.calibration_pose_indices(captures);
        sensors.sort_unstable();
        sensors.dedup();
        for list in [&mut channels, &mut poses] {
            list.sort_unstable();
            list.dedup();
        }
        FitExclusions {
            sensors,
            channels,
            poses,
        }
    }

    /// Which rows of `captures` these exclusions leave out as poses, one flag per capture
    /// (index as `captures.captures`): a pose index counts the non-baseline captures in file
    /// order, as everywhere in a session's exclusions. A freehand fit drops such a row
    /// entirely (SPEC §6.2, §13.1).
    pub fn excluded_rows(&self, captures: &CaptureSet) -> Vec<bool> {
        let mut excluded = vec![false; captures.captures.len()];
        let rows: Vec<usize> = captures
            .captures
            .iter()
            .enumerate()
            .filter(|(_, c)| c.kind != StepKind::Baseline)
            .map(|(row, _)| row)
            .collect();
        for index in self.pose_indices() {
            if let Some(&row) = rows.get(index) {
                excluded[row] = true;
            }
        }
        excluded
    }

    /// These exclusions without their poses: the sensors and channels only.
    pub fn without_poses(&self) -> SuggestedExclusions {
        SuggestedExclusions {
            items: self
                .items
                .iter()
                .filter(|e| !matches!(e.target, ExclusionTarget::Pose { .. }))
                .cloned()
                .collect(),
        }
    }

    /// The digest of a fit input whose data digest is `data_hex` with these exclusions
    /// applied (SPEC §13.1, a freehand session's staleness): `data_hex` itself when there are
    /// none (digests made before exclusions applied stay), else SHA-256 (hex) of it and the
    /// excluded targets, sorted, once (their reasons do not change a fit).
    pub fn digest_over(&self, data_hex: &str) -> String {
        use sha2::{Digest, Sha256};
        if self.is_empty() {
            return data_hex.to_string();
        }
        let mut targets: Vec<ExclusionTarget> = self.items.iter().map(|e| e.target).collect();
        targets.sort_unstable();
        targets.dedup();
        let mut h = Sha256::new();
        h.update(b"magcal-exclusions-v1");
        h.update(data_hex.as_bytes());
        for t in &targets {
            let (kind, value) = match *t {
                ExclusionTarget::Sensor { id } => (0u8, u64::from(id)),
                ExclusionTarget::Channel { index } => (1, index as u64),
                ExclusionTarget::Pose { index } => (2, index as u64),
            };
            h.update([kind]);
            h.update(value.to_le_bytes());
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }

    /// One line about these exclusions applied to a fit over `rig`, for logs and stderr
    /// ("2 operator exclusions applied: sensor 7 (dead), pose 40 (blurred)"); `None` when
    /// there are none.
    pub fn describe_applied(&self, rig: &Rig) -> Option<String> {
        if self.is_empty() {
            return None;
        }
        let items: Vec<String> = self
            .items
            .iter()
            .map(|e| format!("{} ({})", describe_target(&e.target, rig), e.reason))
            .collect();
        let shown = items.iter().take(6).cloned().collect::<Vec<_>>().join(", ");
        let more = items.len().saturating_sub(6);
        Some(format!(
            "{} operator exclusion{} applied: {shown}{}",
            items.len(),
            if items.len() == 1 { "" } else { "s" },
            if more > 0 {
                format!(" and {more} more")
            } else {
                String::new()
            }
        ))
    }

    /// The exclusions as a calibration result and a bundle record them, with the reasons.
    /// Poses are mapped to the calibration input's `pose`-only indexing; `test` poses, which a
    /// fit does not use, are dropped.
    pub fn to_calibration_exclusions(&self, captures: &CaptureSet) -> Vec<Exclusion> {
        let map = calibration_pose_index_map(captures);
        self.items
            .iter()
            .filter_map(|e| {
                let item = match e.target {
                    ExclusionTarget::Pose { index } => ExclusionTarget::Pose {
                        index: map.get(index).copied().flatten()?,
                    },
                    other => other,
                };
                Some(Exclusion {
                    item,
                    reason: e.reason.clone(),
                })
            })
            .collect()
    }

    /// Puts these reasons on the matching exclusions of a calibration result's (so a bundle
    /// written from it says why each item was left out); other exclusions keep theirs.
    pub fn record_reasons(&self, exclusions: &mut [Exclusion], captures: &CaptureSet) {
        for ours in self.to_calibration_exclusions(captures) {
            for theirs in exclusions.iter_mut().filter(|e| e.item == ours.item) {
                theirs.reason = ours.reason.clone();
            }
        }
    }
}

/// For each report pose index, its index among the `pose`-kind captures (None for `test`).
pub fn calibration_pose_index_map(captures: &CaptureSet) -> Vec<Option<usize>> {
    let mut next = 0usize;
    captures
        .poses()
        .map(|c| {
            (c.kind == StepKind::Pose).then(|| {
                next += 1;
                next - 1
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bundle's `what` words and `exclusions.toml`'s `type` tags name the same kinds.
    #[test]
    fn one_target_type_for_the_bundle_and_the_exclusions_file() {
        let targets = [
            ExclusionTarget::Sensor { id: 12 },
            ExclusionTarget::Channel { index: 13 },
            ExclusionTarget::Pose { index: 4 },
        ];
        for t in targets {
            let (id, index) = match t {
                ExclusionTarget::Sensor { id } => (Some(id), None),
                ExclusionTarget::Channel { index } | ExclusionTarget::Pose { index } => {
                    (None, Some(index))
                }
            };
            assert_eq!(ExclusionTarget::from_word(t.word(), id, index), Ok(t));
            let file = SuggestedExclusions {
                items: vec![SuggestedExclusion {
                    target: t,
                    reason: "r".into(),
                }],
            };
            let text = file.to_toml_string();
            assert!(text.contains(&format!("type = \"{}\"", t.word())), "{text}");
            assert_eq!(
                SuggestedExclusions::from_toml_str(&text, "x").unwrap(),
                file
            );
        }
        let e = ExclusionTarget::from_word("sensor", None, Some(3)).unwrap_err();
        assert!(e.contains("needs an `id`"), "{e}");
        let e = ExclusionTarget::from_word("rail", None, None).unwrap_err();
        assert!(e.contains("not one of sensor, channel, pose"), "{e}");
        // A channel is named by its sensor's id where the array has it.
        let ch = ExclusionTarget::Channel { index: 13 };
        assert_eq!(ch.describe(|i| (i == 4).then_some(20)), "sensor 20 y");
        assert_eq!(ch.describe(|_| None), "channel 13");
    }

    fn item(target: ExclusionTarget, reason: &str) -> SuggestedExclusion {
        SuggestedExclusion {
            target,
            reason: reason.into(),
        }
    }

    /// A pose index counts the non-baseline rows in file order, whatever their kind; the
    /// digest over them changes with the targets, not with their order or reasons.
    #[test]
    fn excluded_rows_count_non_baseline_rows_and_the_digest_follows_the_targets() {
        use crate::captures::Capture;
        let row = |kind: StepKind| Capture {
            kind,
            pose: None,
            n_frames: 1,
            mean_counts: vec![0.0; 3],
            std_counts: None,
            t_s: None,
        };
        let captures = CaptureSet {
            sensor_count: 1,
            captures: [
                StepKind::Baseline,
                StepKind::Test,
                StepKind::Freehand,
                StepKind::Baseline,
                StepKind::Freehand,
            ]
            .map(row)
            .to_vec(),
        };
        let ex = SuggestedExclusions {
            items: vec![
                item(ExclusionTarget::Pose { index: 2 }, "blurred"),
                item(ExclusionTarget::Sensor { id: 3 }, "dead"),
                item(ExclusionTarget::Pose { index: 9 }, "not there"),
            ],
        };
        assert_eq!(
            ex.excluded_rows(&captures),
            vec![false, false, false, false, true]
        );
        assert_eq!(
            ex.without_poses().items,
            vec![item(ExclusionTarget::Sensor { id: 3 }, "dead")]
        );
        let data = "ab".repeat(32);
        assert_eq!(SuggestedExclusions::default().digest_over(&data), data);
        let d = ex.digest_over(&data);
        assert_ne!(d, data);
        assert_eq!(d.len(), 64);
        let mut reordered = ex.clone();
        reordered.items.reverse();
        reordered.items[0].reason = "other words".into();
        assert_eq!(reordered.digest_over(&data), d);
        assert_ne!(ex.without_poses().digest_over(&data), d);
        assert_ne!(ex.digest_over(&"cd".repeat(32)), d);
    }

    #[test]
    fn a_missing_file_is_no_exclusions_and_a_damaged_one_an_error() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("exclusions.toml");
        assert!(SuggestedExclusions::read(&path).unwrap().is_empty());
        std::fs::write(&path, b"items = [\xff]").unwrap();
        let e = SuggestedExclusions::read(&path).unwrap_err().to_string();
        assert!(
            e.contains("exclusions.toml") && e.contains("not UTF-8"),
            "{e}"
        );
        std::fs::write(&path, "[[item]]\n").unwrap();
        let e = SuggestedExclusions::read(&path).unwrap_err().to_string();
        assert!(e.contains("exclusions.toml") && e.contains("line 1"), "{e}");
    }
}

//! The calibration protocol: a baseline, then magnet poses on the platform (SPEC §5).
//!
//! A protocol file either describes the platform grid (heights × points × directions), or
//! lists its poses explicitly under `[[poses]]`, or both (explicit poses come after the grid).

use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::physics::MagnetPose;

/// The paper's protocol, compiled in.
pub const DEFAULT_PROTOCOL_TOML: &str = include_str!("../../../assets/protocols/paper.toml");
/// The paper's protocol followed by a held-out pass of 33 `test` poses, compiled in.
pub const PAPER_WITH_TEST_PROTOCOL_TOML: &str =
    include_str!("../../../assets/protocols/paper-with-test.toml");

/// The compiled-in protocols: the name that selects each (wherever a protocol path is taken)
/// and what it is.
pub const BUILTIN_PROTOCOLS: [(&str, &str); 2] = [
    ("paper", "built-in paper protocol (baseline + 99 poses)"),
    (
        "paper-with-test",
        "built-in paper protocol + held-out test pass (99 + 33 poses)",
    ),
];

/// Most steps a protocol may have (the paper's has 101): a bigger grid is a typo, and would
/// take gigabytes to expand.
pub const MAX_STEPS: usize = 100_000;

#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    #[error("cannot read protocol file {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("protocol {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("protocol {origin}: {field}: {message}")]
    Invalid {
        origin: String,
        field: String,
        message: String,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StepKind {
    Baseline,
    /// A calibration pose.
    Pose,
    /// A held-out pose, for evaluation only.
    Test,
}

impl StepKind {
    pub fn as_str(self) -> &'static str {
        match self {
            StepKind::Baseline => "baseline",
            StepKind::Pose => "pose",
            StepKind::Test => "test",
        }
    }
}

/// One thing the operator does: remove the magnet (baseline) or place it at a pose.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub kind: StepKind,
    /// Nominal magnet pose; `None` for a baseline.
    pub pose: Option<MagnetPose>,
    pub frames: u32,
    /// Index into `heights_m` for grid poses (the GUI groups by it).
    pub height_index: Option<usize>,
    pub label: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Protocol {
    pub name: String,
    pub frames_per_pose: u32,
    pub baseline_frames: u32,
    pub heights_m: Vec<f64>,
    pub steps: Vec<Step>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProtocolFile {
    name: String,
    frames_per_pose: u32,
    #[serde(default)]
    baseline_frames: Option<u32>,
    #[serde(default)]
    final_baseline: bool,
    #[serde(default)]
    heights_m: Vec<f64>,
    #[serde(default)]
    directions: Vec<[f64; 3]>,
    #[serde(default)]
    points_xz_m: Vec<[f64; 2]>,
    #[serde(default)]
    poses: Vec<PoseFile>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PoseFile {
    #[serde(default = "default_kind")]
    kind: StepKind,
    position_m: [f64; 3],
    direction: [f64; 3],
    #[serde(default)]
    frames: Option<u32>,
    /// What the operator sees for this step; a session's copy keeps the grid's labels
    /// ("h1 p01 +x …") this way. Absent: made from the kind, index and pose.
    #[serde(default)]
    label: Option<String>,
}

fn default_kind() -> StepKind {
    StepKind::Pose
}

fn axis_name(d: &Vector3<f64>) -> String {
    for (v, name) in [
        (Vector3::x(), "+x"),
        (Vector3::y(), "+y"),
        (Vector3::z(), "+z"),
        (-Vector3::x(), "-x"),
        (-Vector3::y(), "-y"),
        (-Vector3::z(), "-z"),
    ] {
        if (d - v).norm() < 1e-9 {
            return name.to_string();
        }
    }
    format!("({:.2}, {:.2}, {:.2})", d.x, d.y, d.z)
}

impl Protocol {
    pub fn default_protocol() -> Protocol {
        Protocol::from_toml_str(DEFAULT_PROTOCOL_TOML, "built-in paper")
            .unwrap_or_else(|e| panic!("built-in protocol is invalid: {e}"))
    }

    pub fn load(path: &Path) -> Result<Protocol, ProtocolError> {
        let text = std::fs::read_to_string(path).map_err(|source| ProtocolError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Protocol::from_toml_str(&text, &path.display().to_string())
    }

    /// Resolves a `--protocol` argument: a path, or the built-in paper protocol when absent.
    /// A protocol file, or a built-in one by name (see [`BUILTIN_PROTOCOLS`]; "default" is the
    /// paper's), or the paper's when `path` is `None`.
    pub fn load_or_default(path: Option<&Path>) -> Result<Protocol, ProtocolError> {
        match path {
            None => Ok(Protocol::default_protocol()),
            Some(p) if p.as_os_str() == "paper" || p.as_os_str() == "default" => {
                Ok(Protocol::default_protocol())
            }
            Some(p) if p.as_os_str() == "paper-with-test" => {
                Protocol::from_toml_str(PAPER_WITH_TEST_PROTOCOL_TOML, "built-in paper-with-test")
            }
            Some(p) => Protocol::load(p),
        }
    }

    pub fn from_toml_str(text: &str, origin: &str) -> Result<Protocol, ProtocolError> {
        let file: ProtocolFile = toml::from_str(text).map_err(|e| ProtocolError::Parse {
            origin: origin.to_string(),
            message: crate::toml_error::describe(&e, text),
        })?;
        let invalid = |field: String, message: String| ProtocolError::Invalid {
            origin: origin.to_string(),
            field,
            message,
        };
        if file.frames_per_pose == 0 {
            return Err(invalid(
                "frames_per_pose".into(),
                "must be at least 1".into(),
            ));
        }
        let baseline_frames = file.baseline_frames.unwrap_or(file.frames_per_pose);
        if baseline_frames == 0 {
            return Err(invalid(
                "baseline_frames".into(),
                "must be at least 1".into(),
            ));
        }
        let grid_steps = file
            .heights_m
            .len()
            .saturating_mul(file.points_xz_m.len())
            .saturating_mul(file.directions.len().max(1));
        let steps_total = grid_steps.saturating_add(file.poses.len());
        if steps_total > MAX_STEPS {
            return Err(invalid(
                "heights_m/points_xz_m/directions/poses".into(),
                format!("{steps_total} steps; a protocol has at most {MAX_STEPS}"),
            ));
        }
        for (i, h) in file.heights_m.iter().enumerate() {
            if !h.is_finite() {
                return Err(invalid(format!("heights_m[{i}]"), "not finite".into()));
            }
            // A pose's height index is found by value, so two equal heights would regroup.
            if file.heights_m[..i].contains(h) {
                return Err(invalid(
                    format!("heights_m[{i}]"),
                    format!("{h} m is listed twice"),
                ));
            }
        }
        for (i, p) in file.points_xz_m.iter().enumerate() {
            if p.iter().any(|v| !v.is_finite()) {
                return Err(invalid(format!("points_xz_m[{i}]"), "not finite".into()));
            }
        }
        let mut directions = Vec::new();
        for (i, d) in file.directions.iter().enumerate() {
            let v = Vector3::from(*d);
            if !v.iter().all(|x| x.is_finite()) || !(1e-9..1e9).contains(&v.norm()) {
                return Err(invalid(
                    format!("directions[{i}]"),
                    "must be a finite non-zero vector".into(),
                ));
            }
            directions.push(crate::physics::unit_direction(v));
        }
        let grid = !file.points_xz_m.is_empty() || !file.directions.is_empty();
        if grid
            && (file.heights_m.is_empty() || file.points_xz_m.is_empty() || directions.is_empty())
        {
            return Err(invalid(
                "heights_m/points_xz_m/directions".into(),
                "a grid needs all three lists non-empty".into(),
            ));
        }

        let mut steps = vec![Step {
            kind: StepKind::Baseline,
            pose: None,
            frames: baseline_frames,
            height_index: None,
            label: "Baseline (magnet removed)".into(),
        }];
        let grid_heights: &[f64] = if grid { &file.heights_m } else { &[] };
        for (hi, &y) in grid_heights.iter().enumerate() {
            for (pi, p) in file.points_xz_m.iter().enumerate() {
                for d in &directions {
                    let position = Vector3::new(p[0], y, p[1]);
                    steps.push(Step {
                        kind: StepKind::Pose,
                        pose: Some(MagnetPose::new(position, *d)),
                        frames: file.frames_per_pose,
                        height_index: Some(hi),
                        label: format!(
                            "h{} p{:02} {}  (x {:+.0}, y {:.0}, z {:+.0} mm)",
                            hi + 1,
                            pi + 1,
                            axis_name(d),
                            p[0] * 1e3,
                            y * 1e3,
                            p[1] * 1e3
                        ),
                    });
                }
            }
        }
        for (i, p) in file.poses.iter().enumerate() {
            let position = Vector3::from(p.position_m);
            let direction = Vector3::from(p.direction);
            if !position
                .iter()
                .chain(direction.iter())
                .all(|v| v.is_finite())
                || !(1e-9..1e9).contains(&direction.norm())
            {
                return Err(invalid(
                    format!("poses[{i}]"),
                    "position and direction must be finite, direction non-zero (and shorter than 1e9)".into(),
                ));
            }
            if p.kind == StepKind::Baseline {
                return Err(invalid(
                    format!("poses[{i}].kind"),
                    "baselines are added automatically".into(),
                ));
            }
            if p.frames == Some(0) {
                return Err(invalid(
                    format!("poses[{i}].frames"),
                    "must be at least 1".into(),
                ));
            }
            let direction = crate::physics::unit_direction(direction);
            steps.push(Step {
                kind: p.kind,
                pose: Some(MagnetPose::new(position, direction)),
                frames: p.frames.unwrap_or(file.frames_per_pose),
                height_index: file
                    .heights_m
                    .iter()
                    .position(|h| (h - position.y).abs() < 1e-9),
                label: p.label.clone().unwrap_or_else(|| {
                    format!(
                        "{} {} {}  (x {:+.0}, y {:.0}, z {:+.0} mm)",
                        p.kind.as_str(),
                        i + 1,
                        axis_name(&direction),
                        position.x * 1e3,
                        position.y * 1e3,
                        position.z * 1e3
                    )
                }),
            });
        }
        if steps.len() == 1 {
            return Err(invalid("poses".into(), "the protocol has no poses".into()));
        }
        if file.final_baseline {
            steps.push(Step {
                kind: StepKind::Baseline,
                pose: None,
                frames: baseline_frames,
                height_index: None,
                label: "Final baseline (drift check)".into(),
            });
        }
        Ok(Protocol {
            name: file.name,
            frames_per_pose: file.frames_per_pose,
            baseline_frames,
            heights_m: file.heights_m,
            steps,
        })
    }

    /// The protocol as an explicit list of poses, loadable by [`Protocol::from_toml_str`]
    /// (sessions keep this copy so they stay readable when the original file changes).
    pub fn to_toml_string(&self) -> String {
        let mut out = String::new();
        out.push_str(&format!(
            "name = {}\n",
            toml::Value::String(self.name.clone())
        ));
        out.push_str(&format!("frames_per_pose = {}\n", self.frames_per_pose));
        out.push_str(&format!("baseline_frames = {}\n", self.baseline_frames));
        let final_baseline =
            self.steps.len() > 1 && self.steps.last().map(|s| s.kind) == Some(StepKind::Baseline);
        out.push_str(&format!("final_baseline = {final_baseline}\n"));
        let heights: Vec<String> = self.heights_m.iter().map(|h| format!("{h:?}")).collect();
        out.push_str(&format!("heights_m = [{}]\n", heights.join(", ")));
        for step in &self.steps {
            if let Some(p) = &step.pose {
                out.push_str(&format!(
                    "\n[[poses]]\nkind = \"{}\"\nlabel = {}\nposition_m = [{:?}, {:?}, {:?}]\ndirection = [{:?}, {:?}, {:?}]\nframes = {}\n",
                    step.kind.as_str(),
                    toml::Value::String(step.label.clone()),
                    p.position_m.x,
                    p.position_m.y,
                    p.position_m.z,
                    p.direction.x,
                    p.direction.y,
                    p.direction.z,
                    step.frames
                ));
            }
        }
        out
    }

    /// Number of non-baseline steps.
    pub fn pose_count(&self) -> usize {
        self.steps
            .iter()
            .filter(|s| s.kind != StepKind::Baseline)
            .count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_protocol_has_99_poses_and_two_baselines() {
        let p = Protocol::default_protocol();
        assert_eq!(p.pose_count(), 99);
        assert_eq!(p.steps.first().map(|s| s.kind), Some(StepKind::Baseline));
        assert_eq!(p.steps.last().map(|s| s.kind), Some(StepKind::Baseline));
        let heights: Vec<f64> = p
            .steps
            .iter()
            .filter_map(|s| s.pose.map(|q| q.position_m.y))
            .collect();
        for h in [0.10, 0.18, 0.25] {
            assert_eq!(
                heights.iter().filter(|&&y| (y - h).abs() < 1e-12).count(),
                33
            );
        }
        let first = p.steps[1].pose.unwrap();
        assert_eq!(first.position_m, Vector3::new(-0.12, 0.10, 0.0));
        assert_eq!(first.direction, Vector3::x());
        // A session's copy (explicit poses) keeps everything, the grid's step labels included:
        // "h1 p01 +x", not "pose 1 +x".
        let back = Protocol::from_toml_str(&p.to_toml_string(), "explicit").unwrap();
        assert_eq!(back.steps, p.steps);
        assert!(
            back.steps[1].label.starts_with("h1 p01 +x"),
            "{}",
            back.steps[1].label
        );
        assert!(
            back.steps[3].label.starts_with("h1 p01 +z"),
            "{}",
            back.steps[3].label
        );
    }

    #[test]
    fn built_in_test_pass_follows_the_calibration_poses() {
        let p = Protocol::load_or_default(Some(Path::new("paper-with-test"))).unwrap();
        let paper = Protocol::default_protocol();
        let kinds = |p: &Protocol, k: StepKind| p.steps.iter().filter(|s| s.kind == k).count();
        assert_eq!(kinds(&p, StepKind::Pose), 99);
        assert_eq!(kinds(&p, StepKind::Test), 33);
        assert_eq!(p.steps.len(), paper.steps.len() + 33);
        // Same calibration poses, then the test pass, then the drift baseline.
        assert_eq!(p.steps[..100], paper.steps[..100]);
        assert!(p.steps[100..133].iter().all(|s| s.kind == StepKind::Test));
        assert_eq!(p.steps[133].kind, StepKind::Baseline);
        // The test poses are other poses than the calibration ones.
        for t in &p.steps[100..133] {
            let t = t.pose.unwrap();
            assert!(paper.steps.iter().filter_map(|s| s.pose).all(|c| {
                (c.position_m - t.position_m).norm() > 1e-3
                    || crate::physics::angle_between(&c.direction, &t.direction) > 0.1
            }));
        }
        for (name, _) in BUILTIN_PROTOCOLS {
            assert!(
                Protocol::load_or_default(Some(Path::new(name))).is_ok(),
                "{name}"
            );
        }
    }

    #[test]
    fn explicit_poses_and_errors() {
        let text = r#"
name = "two"
frames_per_pose = 10
[[poses]]
position_m = [0.0, 0.1, 0.0]
direction = [0.0, 2.0, 0.0]
[[poses]]
kind = "test"
position_m = [0.01, 0.1, 0.0]
direction = [1.0, 0.0, 0.0]
"#;
        let p = Protocol::from_toml_str(text, "two.toml").unwrap();
        let back = Protocol::from_toml_str(&p.to_toml_string(), "again").unwrap();
        assert_eq!(back.steps, p.steps);
        assert_eq!(p.steps.len(), 3);
        assert_eq!(p.steps[2].kind, StepKind::Test);
        assert_eq!(p.steps[1].pose.unwrap().direction, Vector3::y());

        let err = Protocol::from_toml_str("name = \"x\"\nframes_per_pose = 0\n", "bad.toml")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("bad.toml") && err.contains("frames_per_pose"),
            "{err}"
        );
        let err = Protocol::from_toml_str("name = \"x\"\nframes_per_pose = 3\n", "none.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("no poses"), "{err}");
    }
}

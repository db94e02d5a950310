//! The calibration protocol: a baseline, then magnet poses on the platform (SPEC §5).
//!
//! A protocol file either describes the platform grid (heights × points × directions), or
//! lists its poses explicitly under `[[poses]]`, or both (explicit poses come after the grid).
//! Baselines are never listed: the expansion adds one at the start, one before each change of
//! height (`baseline_at_height_change`) and one at the end (`final_baseline`), so that the
//! offsets' drift over a session is measured (see `drift.rs`).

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
pub const BUILTIN_PROTOCOLS: [(&str, &str); 3] = [
    (
        "paper",
        "built-in paper protocol (99 poses, a baseline at each change of height)",
    ),
    (
        "paper-with-test",
        "built-in paper protocol + held-out test pass (99 + 33 poses, baselines between heights)",
    ),
    (
        FREEHAND_PROTOCOL_NAME,
        "built-in freehand protocol (the magnet moved by hand for 2 minutes, no platform)",
    ),
];

/// The name that selects the built-in freehand protocol (SPEC §5.2) wherever a protocol path
/// is taken (one of [`BUILTIN_PROTOCOLS`]).
pub const FREEHAND_PROTOCOL_NAME: &str = "freehand";

/// Most steps a protocol may have (the paper's has 103): a bigger grid is a typo, and would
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
    /// A frame kept while the magnet moved freely (SPEC §5.2): no known pose.
    Freehand,
}

impl StepKind {
    pub fn as_str(self) -> &'static str {
        match self {
            StepKind::Baseline => "baseline",
            StepKind::Pose => "pose",
            StepKind::Test => "test",
            StepKind::Freehand => "freehand",
        }
    }

    /// The kind a captures row or a protocol names (`as_str`'s words).
    pub fn parse(word: &str) -> Option<StepKind> {
        [
            StepKind::Baseline,
            StepKind::Pose,
            StepKind::Test,
            StepKind::Freehand,
        ]
        .into_iter()
        .find(|k| k.as_str() == word)
    }
}

/// Why a baseline step is where it is (what the operator is told).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BaselineReason {
    /// The first step: the offsets every pose is measured against.
    Start,
    /// Before the poses at another height (`baseline_at_height_change`): the offsets drift as
    /// the boards warm up, so they are measured again while the platform is changed anyway.
    HeightChange {
        /// Index into `heights_m` of the height the next poses are at.
        next_height_index: usize,
        /// The next poses are held-out `test` poses.
        test: bool,
    },
    /// After every pose (`final_baseline`): how far the offsets drifted over the session.
    End,
}

impl BaselineReason {
    /// The step's label: short, as the step list is as wide as its longest label (a pose's
    /// "h1 p05 +x  (x +120, y 100, z +0 mm)"); the Protocol screen says the rest.
    pub fn label(self) -> String {
        match self {
            BaselineReason::Start => "Baseline (magnet removed)".into(),
            BaselineReason::HeightChange {
                next_height_index,
                test,
            } => format!(
                "Baseline before {}height {} (drift)",
                if test { "test " } else { "" },
                next_height_index + 1
            ),
            BaselineReason::End => "Final baseline (drift check)".into(),
        }
    }

    /// Why this baseline is taken, in a sentence for the operator.
    pub fn explanation(self) -> &'static str {
        match self {
            BaselineReason::Start => {
                "This baseline measures every channel's offset with no magnet near the array; \
                 every pose is measured against it."
            }
            BaselineReason::HeightChange { .. } => {
                "The offsets drift by a few tenths of a µT as the boards warm up, so they are \
                 measured again at each change of height; the poses in between are corrected \
                 for the drift."
            }
            BaselineReason::End => {
                "This last baseline shows how far the offsets drifted during the session and \
                 corrects the last poses for it."
            }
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
    /// Index into `heights_m` for poses at one of the platform's heights (the GUI groups by
    /// it); `None` for a baseline.
    pub height_index: Option<usize>,
    pub label: String,
    /// Why a baseline is there; `None` for a pose.
    pub baseline_reason: Option<BaselineReason>,
}

impl Step {
    fn baseline(reason: BaselineReason, frames: u32) -> Step {
        Step {
            kind: StepKind::Baseline,
            pose: None,
            frames,
            height_index: None,
            label: reason.label(),
            baseline_reason: Some(reason),
        }
    }

    /// The one step of a freehand protocol: its captures are the frames kept while the
    /// magnet moves (SPEC §5.2), each the mean of `frames` consecutive frames.
    fn freehand(settings: &FreehandSettings, frames: u32) -> Step {
        Step {
            kind: StepKind::Freehand,
            pose: None,
            frames,
            height_index: None,
            label: format!(
                "Freehand: move the magnet slowly through the volume ({:.0} s)",
                settings.duration_s
            ),
            baseline_reason: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Protocol {
    pub name: String,
    pub frames_per_pose: u32,
    pub baseline_frames: u32,
    pub heights_m: Vec<f64>,
    /// A baseline before every pose at another height than the pose before it (the file's
    /// `baseline_at_height_change`).
    pub baseline_at_height_change: bool,
    pub steps: Vec<Step>,
    /// Mounts declared to sit rolled about the magnet's geometric axis (the file's
    /// `[[mounts]]`, SPEC §6.1 "Mounts that differ"); empty: every mount alike.
    pub mounts: Vec<Mount>,
    /// What the protocol says about its fixture (`[fixture]`, optional; SPEC §11.1).
    pub fixture: Fixture,
    /// A freehand protocol's settings (`kind = "freehand"`, SPEC §5.2); `None`: the platform.
    pub freehand: Option<FreehandSettings>,
}

/// How a freehand recording keeps its frames (SPEC §5.2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FreehandSettings {
    /// How long the operator moves the magnet.
    pub duration_s: f64,
    /// Captures kept per second, at most (a steady rate, whatever the link's).
    pub keep_rate_hz: f64,
    /// A frame blurs when the change from the frame before, RMS over the channels in units of
    /// each channel's noise (√2 σ, so a still magnet gives about 1), is above this.
    pub max_change_noise: f64,
}

impl Default for FreehandSettings {
    fn default() -> Self {
        FreehandSettings {
            duration_s: 120.0,
            keep_rate_hz: 10.0,
            max_change_noise: 30.0,
        }
    }
}

/// What a protocol file describes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
enum ProtocolKind {
    /// Poses placed on the platform (the default).
    #[default]
    Platform,
    /// The magnet moved by hand, no poses (SPEC §5.2).
    Freehand,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FreehandFile {
    #[serde(default)]
    duration_s: Option<f64>,
    #[serde(default)]
    keep_rate_hz: Option<f64>,
    #[serde(default)]
    max_change_noise: Option<f64>,
}

/// A mount of the fixture that holds the magnet with a roll about its geometric axis: poses
/// whose nominal direction is `direction` sit turned by `roll_deg` in their holder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mount {
    pub direction: Vector3<f64>,
    pub roll_deg: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MountFile {
    direction: [f64; 3],
    roll_deg: f64,
}

impl Protocol {
    /// The declared roll (rad) of the mount that holds a pose with this nominal direction;
    /// 0 when none is declared.
    pub fn mount_roll_rad(&self, nominal_direction: &Vector3<f64>) -> f64 {
        self.mounts
            .iter()
            .find(|m| (m.direction - nominal_direction).norm() < 1e-6)
            .map_or(0.0, |m| m.roll_deg.to_radians())
    }
}

/// The protocol's description of its fixture, in the words its operators use. Without it the
/// messages are neutral (they do not assume holes, rods or any platform).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Fixture {
    /// How a magnet is misplaced on this fixture, ending "The magnet was …: recapture this
    /// pose" (e.g. "put in the wrong hole, on the wrong rod or turned over").
    pub misplacement_hint: Option<String>,
}

/// Longest `[fixture]` text accepted (one sentence's part, not a manual).
pub const MAX_FIXTURE_TEXT_CHARS: usize = 200;

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FixtureFile {
    #[serde(default)]
    misplacement_hint: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProtocolFile {
    name: String,
    #[serde(default)]
    kind: ProtocolKind,
    #[serde(default)]
    freehand: Option<FreehandFile>,
    frames_per_pose: u32,
    #[serde(default)]
    baseline_frames: Option<u32>,
    #[serde(default)]
    final_baseline: bool,
    /// Absent in files (and session copies) from before it: their steps stay as they were.
    #[serde(default)]
    baseline_at_height_change: bool,
    #[serde(default)]
    heights_m: Vec<f64>,
    #[serde(default)]
    directions: Vec<[f64; 3]>,
    #[serde(default)]
    points_xz_m: Vec<[f64; 2]>,
    #[serde(default)]
    poses: Vec<PoseFile>,
    #[serde(default)]
    mounts: Vec<MountFile>,
    #[serde(default)]
    fixture: Option<FixtureFile>,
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

    /// Whether this is a freehand protocol (SPEC §5.2: `kind = "freehand"`, its poses unknown):
    /// the one test the workbench, the commands and the session use.
    pub fn is_freehand(&self) -> bool {
        self.freehand.is_some()
    }

    /// A freehand protocol (SPEC §5.2): a baseline, the freehand recording with `settings`
    /// (one frame per capture), a closing baseline; refused when a setting is out of range.
    pub fn freehand(settings: FreehandSettings) -> Result<Protocol, ProtocolError> {
        Protocol::freehand_with_anchors(settings, &[], 1)
    }

    /// [`Protocol::freehand`] with `anchors` (SPEC §5.2): poses placed on the platform, each
    /// the mean of `anchor_frames` frames, after the opening baseline and before the
    /// recording; they can fix a freehand fit's frame (§6.2).
    pub fn freehand_with_anchors(
        settings: FreehandSettings,
        anchors: &[MagnetPose],
        anchor_frames: u32,
    ) -> Result<Protocol, ProtocolError> {
        let mut text = format!(
            "name = \"freehand {:.0} s{}\"\nkind = \"freehand\"\nframes_per_pose = 1\n\
             baseline_frames = 100\nfinal_baseline = true\n\n[freehand]\nduration_s = {:?}\n\
             keep_rate_hz = {:?}\nmax_change_noise = {:?}\n",
            settings.duration_s,
            if anchors.is_empty() {
                String::new()
            } else {
                format!(", {} anchors", anchors.len())
            },
            settings.duration_s,
            settings.keep_rate_hz,
            settings.max_change_noise
        );
        for (i, a) in anchors.iter().enumerate() {
            let (p, d) = (a.position_m, a.direction);
            text.push_str(&format!(
                "\n[[poses]]\nkind = \"pose\"\nlabel = \"anchor {}  (x {:+.0}, y {:.0}, z {:+.0} mm)\"\n\
                 position_m = [{:?}, {:?}, {:?}]\ndirection = [{:?}, {:?}, {:?}]\nframes = {anchor_frames}\n",
                i + 1,
                p.x * 1e3,
                p.y * 1e3,
                p.z * 1e3,
                p.x,
                p.y,
                p.z,
                d.x,
                d.y,
                d.z
            ));
        }
        Protocol::from_toml_str(&text, "built-in freehand")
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
            Some(p) if p.as_os_str() == FREEHAND_PROTOCOL_NAME => {
                Protocol::freehand(FreehandSettings::default())
            }
            Some(p) if p.as_os_str() == "paper-with-test" => {
                Protocol::from_toml_str(PAPER_WITH_TEST_PROTOCOL_TOML, "built-in paper-with-test")
            }
            Some(p) => Protocol::load(p),
        }
    }

    /// Parses and expands a protocol file, one step after another: the `[fixture]` text, the
    /// frame counts, the poses (the grid's, then the explicit ones; or the one freehand step),
    /// the baselines around them, the mounts.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Protocol, ProtocolError> {
        let file: ProtocolFile = toml::from_str(text).map_err(|e| ProtocolError::Parse {
            origin: origin.to_string(),
            message: crate::toml_error::describe(&e, text),
        })?;
        let at = Origin(origin);
        let fixture = parse_fixture(file.fixture.as_ref(), &at)?;
        let baseline_frames = parse_frames(&file, &at)?;
        let freehand = parse_freehand(&file, &at)?;
        let poses = match &freehand {
            // Anchors (`[[poses]]` placed on the platform, SPEC §5.2) before the recording.
            Some(settings) => {
                let mut poses = explicit_poses(&file, &at)?;
                poses.push(Step::freehand(settings, file.frames_per_pose));
                poses
            }
            None => {
                let mut poses = grid_poses(&file, &at)?;
                poses.extend(explicit_poses(&file, &at)?);
                poses
            }
        };
        if poses.is_empty() {
            return Err(at.invalid("poses", "the protocol has no poses".into()));
        }
        let steps = with_baselines(poses, &file, baseline_frames, &at)?;
        let mounts = parse_mounts(&file.mounts, &at)?;
        Ok(Protocol {
            name: file.name,
            frames_per_pose: file.frames_per_pose,
            baseline_frames,
            heights_m: file.heights_m,
            baseline_at_height_change: file.baseline_at_height_change,
            steps,
            mounts,
            fixture,
            freehand,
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
        // Re-expanding the copy must put the baselines where they were.
        out.push_str(&format!(
            "baseline_at_height_change = {}\n",
            self.baseline_at_height_change
        ));
        if self.freehand.is_some() {
            out.push_str("kind = \"freehand\"\n");
        }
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
        for m in &self.mounts {
            out.push_str(&format!(
                "\n[[mounts]]\ndirection = [{:?}, {:?}, {:?}]\nroll_deg = {:?}\n",
                m.direction.x, m.direction.y, m.direction.z, m.roll_deg
            ));
        }
        if let Some(hint) = &self.fixture.misplacement_hint {
            out.push_str(&format!(
                "\n[fixture]\nmisplacement_hint = {}\n",
                toml::Value::String(hint.clone())
            ));
        }
        if let Some(f) = &self.freehand {
            out.push_str(&format!(
                "\n[freehand]\nduration_s = {:?}\nkeep_rate_hz = {:?}\nmax_change_noise = {:?}\n",
                f.duration_s, f.keep_rate_hz, f.max_change_noise
            ));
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

/// Where a protocol came from, for its errors.
struct Origin<'a>(&'a str);

impl Origin<'_> {
    fn invalid(&self, field: impl Into<String>, message: String) -> ProtocolError {
        ProtocolError::Invalid {
            origin: self.0.to_string(),
            field: field.into(),
            message,
        }
    }
}

fn parse_fixture(file: Option<&FixtureFile>, at: &Origin) -> Result<Fixture, ProtocolError> {
    let mut fixture = Fixture::default();
    if let Some(hint) = file.and_then(|f| f.misplacement_hint.as_ref()) {
        let hint = hint.trim().to_string();
        if hint.is_empty()
            || hint.chars().count() > MAX_FIXTURE_TEXT_CHARS
            || hint.chars().any(char::is_control)
        {
            return Err(at.invalid(
                "fixture.misplacement_hint",
                format!(
                    "must be one line of 1 to {MAX_FIXTURE_TEXT_CHARS} characters, got {} \
                     characters",
                    hint.chars().count()
                ),
            ));
        }
        fixture.misplacement_hint = Some(hint);
    }
    Ok(fixture)
}

/// Checks the frame counts; returns the baseline's (the poses' when not given).
fn parse_frames(file: &ProtocolFile, at: &Origin) -> Result<u32, ProtocolError> {
    if file.frames_per_pose == 0 {
        return Err(at.invalid("frames_per_pose", "must be at least 1".into()));
    }
    let baseline_frames = file.baseline_frames.unwrap_or(file.frames_per_pose);
    if baseline_frames == 0 {
        return Err(at.invalid("baseline_frames", "must be at least 1".into()));
    }
    Ok(baseline_frames)
}

/// The freehand settings of a `kind = "freehand"` protocol (SPEC §5.2); `None` for a
/// platform protocol. A freehand protocol places no poses, so the grid's and the explicit
/// poses' keys are refused there.
fn parse_freehand(
    file: &ProtocolFile,
    at: &Origin,
) -> Result<Option<FreehandSettings>, ProtocolError> {
    match (file.kind, &file.freehand) {
        (ProtocolKind::Platform, None) => Ok(None),
        (ProtocolKind::Platform, Some(_)) => Err(at.invalid(
            "freehand",
            "a [freehand] table needs kind = \"freehand\"".into(),
        )),
        (ProtocolKind::Freehand, settings) => {
            if !file.points_xz_m.is_empty()
                || !file.directions.is_empty()
                || file.baseline_at_height_change
            {
                return Err(at.invalid(
                    "kind",
                    "a freehand protocol has no platform grid: points_xz_m, directions and \
                     baseline_at_height_change are for kind = \"platform\" ([[poses]] are its \
                     anchors)"
                        .into(),
                ));
            }
            let f = settings
                .as_ref()
                .map_or_else(FreehandSettings::default, |s| {
                    let d = FreehandSettings::default();
                    FreehandSettings {
                        duration_s: s.duration_s.unwrap_or(d.duration_s),
                        keep_rate_hz: s.keep_rate_hz.unwrap_or(d.keep_rate_hz),
                        max_change_noise: s.max_change_noise.unwrap_or(d.max_change_noise),
                    }
                });
            for (field, value, range) in [
                ("freehand.duration_s", f.duration_s, 1.0..=86_400.0),
                ("freehand.keep_rate_hz", f.keep_rate_hz, 0.01..=10_000.0),
                ("freehand.max_change_noise", f.max_change_noise, 1.0..=1e6),
            ] {
                if !range.contains(&value) {
                    return Err(at.invalid(
                        field,
                        format!("{value} is not within {} … {}", range.start(), range.end()),
                    ));
                }
            }
            Ok(Some(f))
        }
    }
}

/// The platform grid's poses (heights × points × directions), in that order.
fn grid_poses(file: &ProtocolFile, at: &Origin) -> Result<Vec<Step>, ProtocolError> {
    let grid_steps = file
        .heights_m
        .len()
        .saturating_mul(file.points_xz_m.len())
        .saturating_mul(file.directions.len().max(1));
    let steps_total = grid_steps.saturating_add(file.poses.len());
    if steps_total > MAX_STEPS {
        return Err(at.invalid(
            "heights_m/points_xz_m/directions/poses",
            format!("{steps_total} steps; a protocol has at most {MAX_STEPS}"),
        ));
    }
    for (i, h) in file.heights_m.iter().enumerate() {
        if !h.is_finite() {
            return Err(at.invalid(format!("heights_m[{i}]"), "not finite".into()));
        }
        // A pose's height index is found by value, so two equal heights would regroup.
        if file.heights_m[..i].contains(h) {
            return Err(at.invalid(format!("heights_m[{i}]"), format!("{h} m is listed twice")));
        }
    }
    for (i, p) in file.points_xz_m.iter().enumerate() {
        if p.iter().any(|v| !v.is_finite()) {
            return Err(at.invalid(format!("points_xz_m[{i}]"), "not finite".into()));
        }
    }
    let mut directions = Vec::new();
    for (i, d) in file.directions.iter().enumerate() {
        let v = Vector3::from(*d);
        if !v.iter().all(|x| x.is_finite()) || !(1e-9..1e9).contains(&v.norm()) {
            return Err(at.invalid(
                format!("directions[{i}]"),
                "must be a finite non-zero vector".into(),
            ));
        }
        directions.push(crate::physics::unit_direction(v));
    }
    let grid = !file.points_xz_m.is_empty() || !file.directions.is_empty();
    if grid && (file.heights_m.is_empty() || file.points_xz_m.is_empty() || directions.is_empty()) {
        return Err(at.invalid(
            "heights_m/points_xz_m/directions",
            "a grid needs all three lists non-empty".into(),
        ));
    }
    if file.baseline_at_height_change && file.heights_m.is_empty() {
        return Err(at.invalid(
            "baseline_at_height_change",
            "needs heights_m (a pose's height is looked up there)".into(),
        ));
    }
    let mut poses = Vec::new();
    let grid_heights: &[f64] = if grid { &file.heights_m } else { &[] };
    for (hi, &y) in grid_heights.iter().enumerate() {
        for (pi, p) in file.points_xz_m.iter().enumerate() {
            for d in &directions {
                let position = Vector3::new(p[0], y, p[1]);
                poses.push(Step {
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
                    baseline_reason: None,
                });
            }
        }
    }
    Ok(poses)
}

/// The `[[poses]]` listed one by one, after the grid's.
fn explicit_poses(file: &ProtocolFile, at: &Origin) -> Result<Vec<Step>, ProtocolError> {
    let mut poses = Vec::with_capacity(file.poses.len());
    for (i, p) in file.poses.iter().enumerate() {
        let position = Vector3::from(p.position_m);
        let direction = Vector3::from(p.direction);
        if !position
            .iter()
            .chain(direction.iter())
            .all(|v| v.is_finite())
            || !(1e-9..1e9).contains(&direction.norm())
        {
            return Err(at.invalid(
                format!("poses[{i}]"),
                "position and direction must be finite, direction non-zero (and shorter than 1e9)"
                    .into(),
            ));
        }
        if matches!(p.kind, StepKind::Baseline | StepKind::Freehand) {
            return Err(at.invalid(
                format!("poses[{i}].kind"),
                format!(
                    "{} steps are not listed as poses ({})",
                    p.kind.as_str(),
                    if p.kind == StepKind::Baseline {
                        "baselines are added automatically"
                    } else {
                        "a freehand protocol says kind = \"freehand\" at the top"
                    }
                ),
            ));
        }
        if p.frames == Some(0) {
            return Err(at.invalid(format!("poses[{i}].frames"), "must be at least 1".into()));
        }
        let direction = crate::physics::unit_direction(direction);
        poses.push(Step {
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
            baseline_reason: None,
        });
    }
    Ok(poses)
}

/// The poses with the baselines around them: one at the start, one before each change of
/// height (`baseline_at_height_change`), one at the end (`final_baseline`).
fn with_baselines(
    poses: Vec<Step>,
    file: &ProtocolFile,
    baseline_frames: u32,
    at: &Origin,
) -> Result<Vec<Step>, ProtocolError> {
    let mut steps = Vec::with_capacity(poses.len() + 2);
    steps.push(Step::baseline(BaselineReason::Start, baseline_frames));
    let pose_count = poses.len();
    let mut previous_height: Option<Option<usize>> = None;
    for pose in poses {
        // Not before the first pose: the opening baseline is just before it.
        if file.baseline_at_height_change
            && let Some(next_height_index) = pose.height_index
            && previous_height.is_some_and(|h| h != pose.height_index)
        {
            steps.push(Step::baseline(
                BaselineReason::HeightChange {
                    next_height_index,
                    test: pose.kind == StepKind::Test,
                },
                baseline_frames,
            ));
        }
        previous_height = Some(pose.height_index);
        steps.push(pose);
    }
    // The poses were counted against MAX_STEPS before; these baselines can double them.
    let inserted = steps.len() - 1 - pose_count;
    if pose_count + inserted > MAX_STEPS {
        return Err(at.invalid(
            "baseline_at_height_change",
            format!(
                "{pose_count} poses and {inserted} baselines between them; a protocol has at most {MAX_STEPS} steps"
            ),
        ));
    }
    if file.final_baseline {
        steps.push(Step::baseline(BaselineReason::End, baseline_frames));
    }
    Ok(steps)
}

fn parse_mounts(files: &[MountFile], at: &Origin) -> Result<Vec<Mount>, ProtocolError> {
    let mut mounts: Vec<Mount> = Vec::with_capacity(files.len());
    for (i, m) in files.iter().enumerate() {
        let v = Vector3::from(m.direction);
        if v.iter().any(|c| !c.is_finite()) || v.norm() < 1e-9 {
            return Err(at.invalid(
                format!("mounts[{i}].direction"),
                "must be a finite, non-zero vector".into(),
            ));
        }
        if !(m.roll_deg.is_finite() && m.roll_deg.abs() <= 360.0) {
            return Err(at.invalid(
                format!("mounts[{i}].roll_deg"),
                format!("{} is not an angle within ±360°", m.roll_deg),
            ));
        }
        let direction = crate::physics::unit_direction(v);
        if mounts
            .iter()
            .any(|o| (o.direction - direction).norm() < 1e-6)
        {
            return Err(at.invalid(format!("mounts[{i}].direction"), "is declared twice".into()));
        }
        mounts.push(Mount {
            direction,
            roll_deg: m.roll_deg,
        });
    }
    Ok(mounts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mount_rolls_are_declared_kept_in_the_copy_and_checked() {
        let text = format!(
            "{DEFAULT_PROTOCOL_TOML}\n[[mounts]]\ndirection = [0.0, 2.0, 0.0]\nroll_deg = 90.0\n"
        );
        let p = Protocol::from_toml_str(&text, "keyed.toml").unwrap();
        assert_eq!(p.mounts.len(), 1);
        assert!((p.mount_roll_rad(&Vector3::y()) - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        assert_eq!(p.mount_roll_rad(&Vector3::x()), 0.0);
        let back = Protocol::from_toml_str(&p.to_toml_string(), "copy").unwrap();
        assert_eq!(back.mounts, p.mounts);
        assert_eq!(back.steps, p.steps);
        // Without the key: no mounts, as before.
        assert!(Protocol::default_protocol().mounts.is_empty());
        let bad = text.replace("roll_deg = 90.0", "roll_deg = 1000.0");
        let err = Protocol::from_toml_str(&bad, "keyed.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("mounts[0].roll_deg"), "{err}");
        let twice = format!("{text}\n[[mounts]]\ndirection = [0.0, 1.0, 0.0]\nroll_deg = 5.0\n");
        let err = Protocol::from_toml_str(&twice, "keyed.toml")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("mounts[1].direction") && err.contains("twice"),
            "{err}"
        );
    }

    /// Indices of the baseline steps.
    fn baselines(p: &Protocol) -> Vec<usize> {
        (0..p.steps.len())
            .filter(|&i| p.steps[i].kind == StepKind::Baseline)
            .collect()
    }

    #[test]
    fn paper_protocol_has_99_poses_and_a_baseline_at_each_change_of_height() {
        let p = Protocol::default_protocol();
        assert_eq!(p.pose_count(), 99);
        assert_eq!(p.steps.len(), 103);
        // Start, before heights 2 and 3 (after 33 poses each), end.
        assert_eq!(baselines(&p), [0, 34, 68, 102]);
        let reasons: Vec<_> = p.steps.iter().filter_map(|s| s.baseline_reason).collect();
        assert_eq!(
            reasons,
            [
                BaselineReason::Start,
                BaselineReason::HeightChange {
                    next_height_index: 1,
                    test: false
                },
                BaselineReason::HeightChange {
                    next_height_index: 2,
                    test: false
                },
                BaselineReason::End,
            ]
        );
        assert_eq!(p.steps[34].label, "Baseline before height 2 (drift)");
        assert_eq!(p.steps[68].label, "Baseline before height 3 (drift)");
        assert_eq!(p.steps[102].label, "Final baseline (drift check)");
        // Every height's poses sit between two baselines, in one run.
        for (h, run) in [(0, 1..34), (1, 35..68), (2, 69..102)] {
            assert!(
                p.steps[run].iter().all(|s| s.kind == StepKind::Pose
                    && s.height_index == Some(h)
                    && s.baseline_reason.is_none()),
                "height {h}"
            );
        }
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
        // Step 1 is still the first pose: the opening baseline is enough before it.
        let first = p.steps[1].pose.unwrap();
        assert_eq!(first.position_m, Vector3::new(-0.12, 0.10, 0.0));
        assert_eq!(first.direction, Vector3::x());
        // A session's copy (explicit poses) keeps everything, the grid's step labels and the
        // baselines between the heights included: "h1 p01 +x", not "pose 1 +x".
        let copy = p.to_toml_string();
        assert!(
            copy.contains("baseline_at_height_change = true\n"),
            "{copy}"
        );
        let back = Protocol::from_toml_str(&copy, "explicit").unwrap();
        assert_eq!(back.steps, p.steps);
        assert_eq!(back, p);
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
        assert_eq!(kinds(&p, StepKind::Baseline), 7);
        assert_eq!(p.steps.len(), 139);
        // Same calibration poses and baselines up to the last height's poses, then the test
        // pass (a baseline where it starts again at the first height and before each of its
        // other heights), then the drift baseline.
        assert_eq!(p.steps[..102], paper.steps[..102]);
        assert_eq!(baselines(&p), [0, 34, 68, 102, 114, 126, 138]);
        for (b, h) in [(102, 0), (114, 1), (126, 2)] {
            assert_eq!(
                p.steps[b].baseline_reason,
                Some(BaselineReason::HeightChange {
                    next_height_index: h,
                    test: true
                })
            );
            assert!(
                p.steps[b + 1..b + 12]
                    .iter()
                    .all(|s| s.kind == StepKind::Test && s.height_index == Some(h))
            );
        }
        assert_eq!(p.steps[102].label, "Baseline before test height 1 (drift)");
        assert_eq!(p.steps[138].baseline_reason, Some(BaselineReason::End));
        let back = Protocol::from_toml_str(&p.to_toml_string(), "explicit").unwrap();
        assert_eq!(back.steps, p.steps);
        // The test poses are other poses than the calibration ones.
        for t in p.steps.iter().filter(|s| s.kind == StepKind::Test) {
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
    fn a_session_copy_without_the_key_keeps_its_steps() {
        // Written before `baseline_at_height_change`: explicit poses, no labels, two baselines.
        let text = include_str!("../../../sessions/demo/protocol.toml");
        assert!(!text.contains("baseline_at_height_change"));
        let p = Protocol::from_toml_str(text, "sessions/demo/protocol.toml").unwrap();
        assert!(!p.baseline_at_height_change);
        assert_eq!(p.steps.len(), 101);
        assert_eq!(baselines(&p), [0, 100]);
        assert_eq!(p.steps[0].baseline_reason, Some(BaselineReason::Start));
        assert_eq!(p.steps[100].baseline_reason, Some(BaselineReason::End));
        // Its poses are at the three heights all the same: only the key adds baselines.
        assert_eq!(p.steps[34].height_index, Some(1));
        let again = p.to_toml_string();
        assert!(
            again.contains("baseline_at_height_change = false\n"),
            "{again}"
        );
        assert_eq!(
            Protocol::from_toml_str(&again, "again").unwrap().steps,
            p.steps
        );
    }

    #[test]
    fn baselines_go_where_the_height_changes() {
        // Heights 0.1 and 0.2; poses at h1, h1, h2, off the heights, h2, h1 (test).
        let pose = |y: f64, kind: &str| {
            format!(
                "[[poses]]\nkind = \"{kind}\"\nposition_m = [0.0, {y}, 0.0]\ndirection = [1.0, 0.0, 0.0]\n"
            )
        };
        let body: String = [
            pose(0.1, "pose"),
            pose(0.1, "pose"),
            pose(0.2, "pose"),
            pose(0.15, "pose"),
            pose(0.2, "pose"),
            pose(0.1, "test"),
        ]
        .concat();
        let head =
            "name = \"hop\"\nframes_per_pose = 5\nbaseline_frames = 7\nheights_m = [0.1, 0.2]\n";
        let on = format!("{head}baseline_at_height_change = true\n{body}");
        let p = Protocol::from_toml_str(&on, "hop.toml").unwrap();
        let kinds: Vec<&str> = p.steps.iter().map(|s| s.kind.as_str()).collect();
        // Before the h2 pose, none before the pose off the heights (no height to change to),
        // one where h2 follows it, one before the test at h1; no final baseline asked.
        assert_eq!(
            kinds,
            [
                "baseline", "pose", "pose", "baseline", "pose", "pose", "baseline", "pose",
                "baseline", "test"
            ]
        );
        assert!(
            p.steps
                .iter()
                .filter(|s| s.kind == StepKind::Baseline)
                .all(|s| s.frames == 7 && s.pose.is_none() && s.height_index.is_none())
        );
        assert_eq!(p.steps[3].label, "Baseline before height 2 (drift)");
        assert_eq!(p.steps[8].label, "Baseline before test height 1 (drift)");
        let back = Protocol::from_toml_str(&p.to_toml_string(), "again").unwrap();
        assert_eq!(back.steps, p.steps);

        // Off (the default): the poses follow one another.
        let off = Protocol::from_toml_str(&format!("{head}{body}"), "hop.toml").unwrap();
        assert_eq!(baselines(&off), [0]);
        assert_eq!(off.steps.len(), 7);

        // Errors name the field.
        let err = Protocol::from_toml_str(
            &format!("name = \"x\"\nframes_per_pose = 5\nbaseline_at_height_change = true\n{body}"),
            "noheights.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("noheights.toml")
                && err.contains("baseline_at_height_change")
                && err.contains("heights_m"),
            "{err}"
        );
        let err = Protocol::from_toml_str(
            &format!("{head}baseline_at_height_change = \"yes\"\n{body}"),
            "yes.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("baseline_at_height_change"), "{err}");
    }

    #[test]
    fn a_freehand_protocol_is_one_step_between_baselines_and_round_trips() {
        let text = "name = \"hand\"\nkind = \"freehand\"\nframes_per_pose = 2\n\
                    baseline_frames = 50\nfinal_baseline = true\n[freehand]\nduration_s = 60.0\n";
        let p = Protocol::from_toml_str(text, "hand.toml").unwrap();
        let kinds: Vec<StepKind> = p.steps.iter().map(|s| s.kind).collect();
        assert_eq!(
            kinds,
            [StepKind::Baseline, StepKind::Freehand, StepKind::Baseline]
        );
        assert!(p.steps[1].pose.is_none() && p.steps[1].frames == 2);
        assert!(p.steps[1].label.contains("60 s"), "{}", p.steps[1].label);
        let f = p.freehand.unwrap();
        assert_eq!(f.duration_s, 60.0);
        // Unset keys take the defaults.
        assert_eq!(f.keep_rate_hz, FreehandSettings::default().keep_rate_hz);
        let back = Protocol::from_toml_str(&p.to_toml_string(), "copy").unwrap();
        assert_eq!(back, p);
        // The built-in one, by name.
        let builtin = Protocol::load_or_default(Some(Path::new("freehand"))).unwrap();
        assert_eq!(builtin.freehand, Some(FreehandSettings::default()));
        assert_eq!(builtin.pose_count(), 1);
        // Errors name the field.
        for (bad, field) in [
            (text.replace("60.0", "0.0"), "freehand.duration_s"),
            (
                format!("{text}keep_rate_hz = -1.0\n"),
                "freehand.keep_rate_hz",
            ),
            (
                text.replace("kind = \"freehand\"\n", ""),
                "a [freehand] table needs kind",
            ),
            (
                text.replace("final_baseline = true\n", "final_baseline = true\nheights_m = [0.1]\npoints_xz_m = [[0.0, 0.0]]\ndirections = [[1.0, 0.0, 0.0]]\n"),
                "has no platform grid",
            ),
        ] {
            let err = Protocol::from_toml_str(&bad, "hand.toml")
                .unwrap_err()
                .to_string();
            assert!(err.contains("hand.toml") && err.contains(field), "{err}");
        }
        let listed = "name = \"x\"\nframes_per_pose = 3\n[[poses]]\nkind = \"freehand\"\n\
                      position_m = [0.0, 0.1, 0.0]\ndirection = [1.0, 0.0, 0.0]\n";
        let err = Protocol::from_toml_str(listed, "listed.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("poses[0].kind"), "{err}");
    }

    /// Anchors placed on the platform come after the opening baseline, before the recording,
    /// and survive the session's copy.
    #[test]
    fn a_freehand_protocol_with_anchors_places_them_before_the_recording() {
        let anchors = [
            MagnetPose::new(Vector3::new(0.01, 0.1, -0.02), Vector3::x()),
            MagnetPose::new(Vector3::new(-0.03, 0.12, 0.0), Vector3::y()),
        ];
        let p = Protocol::freehand_with_anchors(FreehandSettings::default(), &anchors, 40).unwrap();
        let kinds: Vec<StepKind> = p.steps.iter().map(|s| s.kind).collect();
        assert_eq!(
            kinds,
            [
                StepKind::Baseline,
                StepKind::Pose,
                StepKind::Pose,
                StepKind::Freehand,
                StepKind::Baseline
            ]
        );
        assert_eq!(p.steps[2].pose, Some(anchors[1]));
        assert_eq!(p.steps[1].frames, 40);
        assert!(
            p.steps[1].label.starts_with("anchor 1"),
            "{}",
            p.steps[1].label
        );
        assert!(p.name.contains("2 anchors"), "{}", p.name);
        let back = Protocol::from_toml_str(&p.to_toml_string(), "copy").unwrap();
        assert_eq!(back, p);
        // Without anchors: the plain freehand protocol.
        let plain = Protocol::freehand_with_anchors(FreehandSettings::default(), &[], 40).unwrap();
        assert_eq!(
            plain,
            Protocol::freehand(FreehandSettings::default()).unwrap()
        );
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

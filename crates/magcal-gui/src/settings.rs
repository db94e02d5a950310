//! What survives a restart ([`Persisted`], eframe storage): window layout and operator
//! preferences only. Nothing about a session's work is persisted here (auto-capture belongs
//! to the open session and starts off). Loading is lenient: unknown fields (an older or newer
//! version's) are ignored, missing ones take their defaults, and a value that no longer parses
//! (a method name, a loss name) falls back to its default instead of failing the whole load.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use magcal_core::calibration::{FitOptions, Method, RobustLoss};

/// Key under which [`Persisted`] lives in eframe storage.
pub const STORAGE_KEY: &str = "magcal.workbench";

/// How many recent sessions the start screen lists.
pub const MAX_RECENT: usize = 10;

/// The screens of the workbench, in the order of the top bar.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub enum View {
    #[default]
    Start,
    Protocol,
    Live,
    Fit,
    ErrorMaps,
    Track,
    Export,
    Health,
}

impl View {
    pub const ALL: [View; 8] = [
        View::Start,
        View::Protocol,
        View::Live,
        View::Fit,
        View::ErrorMaps,
        View::Track,
        View::Export,
        View::Health,
    ];

    pub fn title(self) -> &'static str {
        match self {
            View::Start => "Start",
            View::Protocol => "Protocol",
            View::Live => "Live",
            View::Fit => "Fit",
            View::ErrorMaps => "Error maps",
            View::Track => "Track",
            View::Export => "Export",
            View::Health => "Health",
        }
    }

    pub fn tooltip(self) -> &'static str {
        match self {
            View::Start => "Create, open or resume a session and choose the frame source",
            View::Protocol => "Guided capture: place the magnet at each step and capture it",
            View::Live => "All 96 channels live, baseline-subtracted, in µT",
            View::Fit => "Run the calibration and watch it converge",
            View::ErrorMaps => "Localization error before and after calibration",
            View::Track => "Live localization with the calibrated bundle",
            View::Export => "Save the calibration bundle and a report",
            View::Health => {
                "Sensor health: dead, stuck, noisy, saturated or mismounted sensors and misplaced poses"
            }
        }
    }
}

/// Where frames come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SourceChoice {
    /// The built-in virtual rig: seeded perturbations, frames at `rate_hz`; `real_bench` adds
    /// what a real bench has (offset drift, a magnet off its axis, a cruder fixture:
    /// [`magcal_core::simulator::SimConfig::real_bench`]).
    Simulator {
        seed: u64,
        rate_hz: f64,
        #[serde(default)]
        real_bench: bool,
    },
    /// The array on a serial port.
    Serial { port: String, baud: u32 },
    /// A recorded byte stream or frame file.
    Replay { path: PathBuf },
}

impl Default for SourceChoice {
    fn default() -> Self {
        SourceChoice::Simulator {
            seed: 1,
            rate_hz: 100.0,
            real_bench: false,
        }
    }
}

impl SourceChoice {
    pub fn kind_name(&self) -> &'static str {
        match self {
            SourceChoice::Simulator { .. } => "Simulator",
            SourceChoice::Serial { .. } => "Serial port",
            SourceChoice::Replay { .. } => "Replay",
        }
    }

    pub fn describe(&self) -> String {
        match self {
            SourceChoice::Simulator {
                seed,
                rate_hz,
                real_bench,
            } => format!(
                "simulator (seed {seed}, {rate_hz:.0} frames/s{})",
                if *real_bench { ", real bench" } else { "" }
            ),
            SourceChoice::Serial { port, baud } => format!("{port} @ {baud} baud"),
            SourceChoice::Replay { path } => format!("replay of {}", path.display()),
        }
    }
}

/// The new-session form; persisted so the operator's name and choices are remembered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct NewSessionForm {
    pub name: String,
    /// Empty means the built-in wearable-32 rig.
    pub rig_path: String,
    /// Empty means the built-in paper protocol.
    pub protocol_path: String,
    pub operator: String,
    pub notes: String,
    pub source: SourceChoice,
}

impl Default for NewSessionForm {
    fn default() -> Self {
        Self {
            name: default_session_name(),
            rig_path: String::new(),
            protocol_path: String::new(),
            operator: String::new(),
            notes: String::new(),
            source: SourceChoice::default(),
        }
    }
}

/// A name like `session-2026-12-12-1124` that sorts by time.
pub fn default_session_name() -> String {
    chrono::Local::now()
        .format("session-%Y-%m-%d-%H%M")
        .to_string()
}

/// Turns a free-text session name into a folder name.
pub fn folder_name_for(name: &str) -> String {
    let cleaned: String = name
        .trim()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect();
    let cleaned = cleaned.trim_matches('.').to_string();
    if cleaned.is_empty() {
        "session".to_string()
    } else {
        cleaned
    }
}

/// Operator preferences.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Settings {
    /// Folder new sessions are created in.
    pub sessions_dir: PathBuf,
    pub dark_mode: bool,
    /// Seconds of history in the live strip chart.
    pub strip_chart_seconds: f64,
    /// Show the help side panel.
    pub show_help: bool,
    /// Show the log panel.
    pub show_log: bool,
    /// Stored by name (`joint`, `paper`, `bundle`).
    #[serde(with = "by_name::method")]
    pub fit_method: Method,
    /// Iterations of the paper's scheme.
    pub fit_iterations: usize,
    /// Bundle method: the robust loss, stored by name (`huber`, `cauchy`, `none`).
    #[serde(with = "by_name::loss")]
    pub robust_loss: RobustLoss,
    /// Bundle method: the platform's placement tolerance, 1 σ per coordinate (mm) and in
    /// direction (degrees).
    pub prior_position_mm: f64,
    pub prior_angle_deg: f64,
    /// Bundle method: estimate the placement tolerance from the poses (the two values above
    /// are then only where it starts); off, they are used as set.
    pub estimate_placement: bool,
    /// Estimate the offsets with the sensors even when the session has baselines (SPEC
    /// §6.1.1); off, the baselines are used when there are some.
    pub estimate_offsets: bool,
    /// Bundle method: a magnetisation tilt per orientation (SPEC §6.1.2); off, one shared.
    pub per_orientation_axis: bool,
    /// Keep every raw byte of a connection in the session's `raw/` log; off (the default),
    /// only while a step is being captured, with the few seconds before it.
    pub keep_all_raw_frames: bool,
    /// The capture check's pose tolerance (SPEC §5.1): beyond this distance (mm) or angle
    /// (degrees) from the step's pose, auto-capture waits and a capture asks for "Capture
    /// anyway" ([`magcal_core::capture_check::PoseTolerance`]).
    pub pose_tolerance_mm: f64,
    pub pose_tolerance_deg: f64,
}

impl Settings {
    /// Where the fit takes the offsets from ([`Self::estimate_offsets`]).
    pub fn offsets_mode(&self) -> magcal_core::calibration::OffsetsMode {
        if self.estimate_offsets {
            magcal_core::calibration::OffsetsMode::Estimate
        } else {
            magcal_core::calibration::OffsetsMode::Auto
        }
    }

    /// The capture check's tolerance; a stored value that is not a valid tolerance gives the
    /// default.
    pub fn pose_tolerance(&self) -> magcal_core::capture_check::PoseTolerance {
        magcal_core::capture_check::PoseTolerance::new(
            self.pose_tolerance_mm,
            self.pose_tolerance_deg,
        )
        .unwrap_or_default()
    }

    /// The options the next fit runs with.
    pub fn fit_options(&self) -> FitOptions {
        let defaults = FitOptions::default();
        let positive = |v: f64, fallback: f64| {
            if v.is_finite() && v > 0.0 {
                v
            } else {
                fallback
            }
        };
        FitOptions {
            method: self.fit_method,
            iterations: self.fit_iterations.max(1),
            bundle: magcal_core::calibration::BundleOptions {
                loss: self.robust_loss,
                prior_position_m: positive(
                    self.prior_position_mm * 1e-3,
                    defaults.bundle.prior_position_m,
                ),
                prior_angle_rad: positive(
                    self.prior_angle_deg.to_radians(),
                    defaults.bundle.prior_angle_rad,
                ),
                estimate_placement: self.estimate_placement,
                per_orientation_axis: self.per_orientation_axis,
                ..defaults.bundle
            },
        }
    }
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            sessions_dir: PathBuf::from("sessions"),
            dark_mode: true,
            strip_chart_seconds: 10.0,
            show_help: false,
            show_log: false,
            fit_method: Method::default(),
            fit_iterations: 200,
            robust_loss: RobustLoss::default(),
            prior_position_mm: FitOptions::default().bundle.prior_position_m * 1e3,
            prior_angle_deg: FitOptions::default().bundle.prior_angle_rad.to_degrees(),
            estimate_placement: FitOptions::default().bundle.estimate_placement,
            estimate_offsets: false,
            per_orientation_axis: false,
            keep_all_raw_frames: false,
            pose_tolerance_mm: magcal_core::capture_check::PoseTolerance::default().position_mm,
            pose_tolerance_deg: magcal_core::capture_check::PoseTolerance::default().angle_deg,
        }
    }
}

/// Enums stored as the names the CLI also uses; a name that does not parse gives the default.
mod by_name {
    use serde::{Deserialize, Deserializer, Serializer};

    fn lenient<'de, D: Deserializer<'de>, T: Default>(
        d: D,
        parse: impl Fn(&str) -> Option<T>,
    ) -> Result<T, D::Error> {
        // Anything that is not a string (a damaged file) also falls back.
        let value = serde_json::Value::deserialize(d)?;
        Ok(value.as_str().and_then(parse).unwrap_or_default())
    }

    pub mod method {
        use super::*;
        use magcal_core::calibration::Method;

        pub fn serialize<S: Serializer>(m: &Method, s: S) -> Result<S::Ok, S::Error> {
            s.serialize_str(m.as_str())
        }

        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Method, D::Error> {
            lenient(d, Method::parse)
        }
    }

    pub mod loss {
        use super::*;
        use magcal_core::calibration::RobustLoss;

        pub fn serialize<S: Serializer>(l: &RobustLoss, s: S) -> Result<S::Ok, S::Error> {
            s.serialize_str(l.name())
        }

        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<RobustLoss, D::Error> {
            lenient(d, RobustLoss::parse)
        }
    }
}

/// What survives a restart (eframe storage, key [`STORAGE_KEY`]): layout and preferences.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default)]
pub struct Persisted {
    pub settings: Settings,
    /// Most recent first.
    pub recent_sessions: Vec<PathBuf>,
    /// The session that was open when the workbench last closed.
    pub last_session: Option<PathBuf>,
    pub last_view: View,
    pub new_session: NewSessionForm,
    /// The source each recent session was last connected to, so reopening reconnects it.
    pub session_sources: Vec<(PathBuf, SourceChoice)>,
}

impl Persisted {
    /// Records that the session in `dir` is connected to `choice`.
    pub fn remember_source(&mut self, dir: &Path, choice: &SourceChoice) {
        self.session_sources.retain(|(d, _)| d != dir);
        self.session_sources
            .insert(0, (dir.to_path_buf(), choice.clone()));
        self.session_sources.truncate(MAX_RECENT);
    }

    /// The source the session in `dir` was last connected to.
    pub fn source_for(&self, dir: &Path) -> Option<&SourceChoice> {
        self.session_sources
            .iter()
            .find(|(d, _)| d == dir)
            .map(|(_, c)| c)
    }

    /// Moves `dir` to the front of the recent list, stored absolute (canonical when it
    /// exists): a path relative to the folder the workbench ran in is another folder, or none,
    /// once it is launched from elsewhere.
    pub fn remember_session(&mut self, dir: &Path) {
        let dir = absolute_path(dir);
        self.recent_sessions.retain(|p| p != &dir);
        self.recent_sessions.insert(0, dir.clone());
        self.recent_sessions.truncate(MAX_RECENT);
        self.last_session = Some(dir);
    }

    /// Entries an older version stored relative to the folder it ran in: each is resolved
    /// against `base` (that folder, if the workbench runs there again) when a session is found
    /// there, and dropped otherwise. Returns one line per entry dropped, for the log.
    pub fn resolve_relative_sessions(&mut self, base: Option<&Path>) -> Vec<String> {
        let mut dropped = Vec::new();
        let mut resolve = |p: &Path| -> Option<PathBuf> {
            if p.is_absolute() {
                return Some(p.to_path_buf());
            }
            let found = base
                .map(|b| b.join(p))
                .filter(|d| magcal_core::session::Session::is_session_dir(d));
            match found {
                Some(d) => Some(absolute_path(&d)),
                None => {
                    let line = format!(
                        "recent session {} was stored relative to the folder magcal ran in, and \
                         there is no session at {}: dropped from the list (Open session folder… \
                         opens it)",
                        p.display(),
                        base.map_or_else(
                            || "(no current folder)".into(),
                            |b| b.join(p).display().to_string()
                        )
                    );
                    if !dropped.contains(&line) {
                        dropped.push(line);
                    }
                    None
                }
            }
        };
        let mut recent: Vec<PathBuf> = Vec::new();
        for p in std::mem::take(&mut self.recent_sessions) {
            if let Some(d) = resolve(&p)
                && !recent.contains(&d)
            {
                recent.push(d);
            }
        }
        self.recent_sessions = recent;
        self.last_session = self.last_session.take().and_then(|p| resolve(&p));
        let mut sources: Vec<(PathBuf, SourceChoice)> = Vec::new();
        for (p, choice) in std::mem::take(&mut self.session_sources) {
            if let Some(d) = resolve(&p)
                && !sources.iter().any(|(s, _)| s == &d)
            {
                sources.push((d, choice));
            }
        }
        self.session_sources = sources;
        dropped
    }
}

/// A path as the operator should read it: absolute (from the folder magcal runs in when it
/// was relative) and, when it exists, with symbolic links and `..` resolved. A relative path
/// on screen says nothing once the window is launched from elsewhere.
pub fn absolute_path(path: &Path) -> PathBuf {
    std::fs::canonicalize(path)
        .or_else(|_| std::path::absolute(path))
        .unwrap_or_else(|_| path.to_path_buf())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bundle_settings_reach_the_fit_options() {
        let mut settings = Settings::default();
        let defaults = FitOptions::default();
        assert_eq!(settings.fit_options(), defaults);
        settings.robust_loss = RobustLoss::parse("cauchy").unwrap();
        settings.prior_position_mm = 2.0;
        settings.prior_angle_deg = 1.0;
        let options = settings.fit_options();
        assert_eq!(options.bundle.loss.name(), "cauchy");
        assert!((options.bundle.prior_position_m - 2e-3).abs() < 1e-15);
        assert!((options.bundle.prior_angle_rad - 1f64.to_radians()).abs() < 1e-15);
        // Nonsense falls back to the defaults rather than failing the fit.
        settings.robust_loss = RobustLoss::default();
        settings.prior_position_mm = -1.0;
        settings.prior_angle_deg = f64::NAN;
        assert_eq!(settings.fit_options().bundle, defaults.bundle);
    }

    #[test]
    fn each_session_remembers_its_last_source() {
        let mut p = Persisted::default();
        let serial = SourceChoice::Serial {
            port: "/dev/ttyUSB0".into(),
            baud: 921_600,
        };
        p.remember_source(Path::new("a"), &SourceChoice::default());
        p.remember_source(Path::new("b"), &serial);
        p.remember_source(Path::new("a"), &serial);
        assert_eq!(p.source_for(Path::new("a")), Some(&serial));
        assert_eq!(p.source_for(Path::new("b")), Some(&serial));
        assert_eq!(p.source_for(Path::new("c")), None);
        for i in 0..2 * MAX_RECENT {
            p.remember_source(Path::new(&format!("s{i}")), &serial);
        }
        assert_eq!(p.session_sources.len(), MAX_RECENT);
        assert_eq!(
            p.source_for(Path::new("a")),
            None,
            "the oldest are forgotten"
        );
        // It survives eframe storage (serde).
        let text = serde_json::to_string(&p).unwrap();
        assert_eq!(serde_json::from_str::<Persisted>(&text).unwrap(), p);
    }

    #[test]
    fn folder_names_are_safe() {
        assert_eq!(folder_name_for("  run 1/2 "), "run_1_2");
        assert_eq!(folder_name_for("../.."), "_");
        assert_eq!(folder_name_for(".."), "session");
        assert_eq!(folder_name_for(""), "session");
        assert_eq!(folder_name_for("ok-name_1"), "ok-name_1");
    }

    #[test]
    fn recent_sessions_are_most_recent_first_and_bounded() {
        let mut p = Persisted::default();
        for i in 0..15 {
            p.remember_session(Path::new(&format!("s{i}")));
        }
        p.remember_session(Path::new("s3"));
        let here = std::path::absolute(".").unwrap();
        assert_eq!(p.recent_sessions.len(), MAX_RECENT);
        assert_eq!(p.recent_sessions[0], here.join("s3"));
        assert_eq!(p.recent_sessions[1], here.join("s14"));
        assert_eq!(p.last_session, Some(here.join("s3")));
    }

    /// A session opened by a relative path is remembered absolute, so a workbench launched
    /// from another folder finds it; one an older version stored relative is resolved where
    /// it is found and dropped, with a line saying so, where it is not.
    #[test]
    fn sessions_are_remembered_absolute_and_old_relative_ones_resolved_or_dropped() {
        let root = tempfile::tempdir().unwrap();
        let root_path = std::fs::canonicalize(root.path()).unwrap();
        let dir = root_path.join("s1");
        magcal_core::session::Session::create(
            &dir,
            magcal_core::session::SessionMeta::default(),
            &magcal_core::rig::Rig::default_rig(),
            &magcal_core::protocol::Protocol::default_protocol(),
        )
        .unwrap();
        let mut p = Persisted::default();
        p.remember_session(&root_path.join("s1/../s1"));
        assert_eq!(p.recent_sessions, vec![dir.clone()]);
        assert_eq!(p.last_session, Some(dir.clone()));

        let mut old = Persisted {
            recent_sessions: vec![PathBuf::from("s1"), PathBuf::from("gone/s2"), dir.clone()],
            last_session: Some(PathBuf::from("s1")),
            session_sources: vec![
                (PathBuf::from("s1"), SourceChoice::default()),
                (PathBuf::from("gone/s2"), SourceChoice::default()),
            ],
            ..Persisted::default()
        };
        let dropped = old.resolve_relative_sessions(Some(&root_path));
        assert_eq!(
            old.recent_sessions,
            vec![dir.clone()],
            "resolved and deduplicated"
        );
        assert_eq!(old.last_session, Some(dir.clone()));
        assert_eq!(old.session_sources.len(), 1);
        assert_eq!(old.source_for(&dir), Some(&SourceChoice::default()));
        assert_eq!(dropped.len(), 1, "{dropped:?}");
        assert!(
            dropped[0].contains("gone/s2") && dropped[0].contains("relative"),
            "{}",
            dropped[0]
        );
        // From another folder the relative entries are found nowhere: all dropped.
        let mut elsewhere = Persisted {
            recent_sessions: vec![PathBuf::from("s1")],
            last_session: Some(PathBuf::from("s1")),
            ..Persisted::default()
        };
        let dropped = elsewhere.resolve_relative_sessions(Some(&root_path.join("x")));
        assert!(elsewhere.recent_sessions.is_empty() && elsewhere.last_session.is_none());
        assert_eq!(dropped.len(), 1, "said once: {dropped:?}");
    }

    #[test]
    fn persisted_round_trips_and_tolerates_missing_fields() {
        let mut p = Persisted::default();
        p.new_session.operator = "Ada".into();
        p.new_session.source = SourceChoice::Serial {
            port: "/dev/ttyUSB0".into(),
            baud: 921_600,
        };
        p.settings.fit_method = Method::Paper;
        p.settings.robust_loss = RobustLoss::parse("cauchy").unwrap();
        let text = serde_json::to_string(&p).unwrap();
        assert!(text.contains(r#""fit_method":"paper""#), "{text}");
        assert!(text.contains(r#""robust_loss":"cauchy""#), "{text}");
        let back: Persisted = serde_json::from_str(&text).unwrap();
        assert_eq!(back, p);
        let partial: Persisted = serde_json::from_str(r#"{"last_view":"Fit"}"#).unwrap();
        assert_eq!(partial.last_view, View::Fit);
        assert_eq!(partial.settings, Settings::default());
    }

    #[test]
    fn an_older_version_s_state_still_loads() {
        // What the workbench stored before auto-capture moved to the session and the fit
        // settings became enums; plus a field from some other version and a damaged value.
        let old = r#"{
            "settings": {"sessions_dir": "/data/sessions", "dark_mode": false,
                         "auto_capture": true, "fit_method": "paper", "fit_iterations": 300,
                         "robust_loss": "bogus", "prior_angle_deg": 2.0, "future_field": [1, 2]},
            "last_view": "Protocol", "something_new": {"x": 1}
        }"#;
        let p: Persisted = serde_json::from_str(old).unwrap();
        assert_eq!(p.settings.sessions_dir, PathBuf::from("/data/sessions"));
        assert!(!p.settings.dark_mode);
        assert_eq!(p.settings.fit_method, Method::Paper);
        assert_eq!(p.settings.fit_iterations, 300);
        assert_eq!(p.settings.robust_loss, RobustLoss::default());
        assert_eq!(p.settings.prior_angle_deg, 2.0);
        assert_eq!(p.last_view, View::Protocol);
        // Saved again, auto-capture is gone.
        assert!(!serde_json::to_string(&p).unwrap().contains("auto_capture"));
        let numeric: Persisted =
            serde_json::from_str(r#"{"settings": {"fit_method": 3}}"#).unwrap();
        assert_eq!(numeric.settings.fit_method, Method::default());
    }

    #[test]
    fn paths_are_shown_absolute() {
        let shown = absolute_path(std::path::Path::new("no-such-folder/bundle.toml"));
        assert!(shown.is_absolute(), "{}", shown.display());
        assert!(shown.ends_with("no-such-folder/bundle.toml"));
        let here = absolute_path(std::path::Path::new("."));
        assert_eq!(here, std::fs::canonicalize(".").unwrap());
    }
}

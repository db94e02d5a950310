//! The calibration report: one self-contained HTML file (`report.html`) with the session, the
//! rig, the fit, what it left out, the before/after tables per evaluation set, the error maps,
//! the cross-validation, the Cramér–Rao map, the per-sensor results and the convergence. Tables
//! and SVG figures are inline; nothing else is loaded, no script runs, no renderer is involved.
//!
//! Three steps, so a caller can put the slow one on a worker thread:
//! 1. [`ReportSource::new`] takes what the report reads from a session and a bundle (an owned
//!    snapshot: cheap, on the caller's thread);
//! 2. [`ReportData::compute_until`] evaluates, cross-validates and maps the calibration with
//!    the core's functions, the same ones `magcal evaluate` uses (slow, cancellable);
//! 3. [`html::render`] writes the page.
//!
//! [`write_html`] and [`write_html_until`] do all three and write the file atomically.

pub mod color_ramp;
pub mod curve;
pub mod evaluation_text;
pub mod html;
pub mod map_noise;
pub mod svg;

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use nalgebra::Vector3;

use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::{FitOptions, IterationRecord, Method};
use magcal_core::captures::{self, CaptureSet};
use magcal_core::evaluation::{self, CramerRaoMap, CrossValidation, EvaluateOptions, Evaluations};
use magcal_core::exclusions::ExclusionTarget;
use magcal_core::health;
use magcal_core::model::ArrayModel;
use magcal_core::protocol::StepKind;
use magcal_core::rig::Rig;
use magcal_core::session::{FitInput, Session, SessionMeta};

/// Millimetres per metre.
pub const MM_PER_M: f64 = 1000.0;

/// What goes into the report beyond the session and the bundle.
#[derive(Debug, Clone)]
pub struct ReportOptions {
    /// Leave-one-height-out cross-validation (refits once per height: the slow part).
    pub cross_validation: bool,
    /// The Cramér–Rao map of the working volume.
    pub cramer_rao: bool,
    /// Grid spacing of the Cramér–Rao map, metres.
    pub map_spacing_m: f64,
    /// The fit's settings, when the caller knows them (the workbench does; a bundle does not
    /// record them). Cross-validation refits with these, else with the method's defaults.
    pub fit_options: Option<FitOptions>,
    /// The fit's iteration history, when the caller has it (bundles do not keep it); drawn in
    /// the convergence section.
    pub history: Vec<IterationRecord>,
    /// Where the history came from, said under the convergence figures ("this fit", "a refit
    /// of the session with the bundle's method").
    pub history_note: String,
    /// Apply the session's exclusions (`magcal report --ignore-exclusions` turns it off).
    pub apply_exclusions: bool,
}

impl Default for ReportOptions {
    fn default() -> Self {
        ReportOptions {
            cross_validation: true,
            cramer_rao: true,
            map_spacing_m: 0.03,
            fit_options: None,
            history: Vec::new(),
            history_note: String::new(),
            apply_exclusions: true,
        }
    }
}

/// What was written.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportSummary {
    pub path: PathBuf,
    pub bytes: usize,
    /// Sections whose content could not be computed (with why), e.g. a cross-validation that
    /// failed; the report says the same in those sections.
    pub notes: Vec<String>,
}

/// What the report reads from a session and a bundle: an owned snapshot, so the computation
/// can run on another thread while the session stays with its owner.
#[derive(Debug, Clone)]
pub struct ReportSource {
    pub session_dir: PathBuf,
    pub meta: SessionMeta,
    /// Problems found when the session was opened.
    pub session_warnings: Vec<String>,
    pub rig: Rig,
    pub protocol_name: String,
    pub heights_m: Vec<f64>,
    /// The session's effective captures (latest row of every step, extra test captures).
    pub captures: CaptureSet,
    /// The session's fit input with the operator's exclusions (what its fits run on).
    pub fit_input: Result<FitInput, String>,
    /// The digest a fit of the session's current captures carries (the one staleness rule,
    /// [`Session::input_digest`]: a freehand session's is its recording's).
    pub input_digest: Result<String, String>,
    /// Channels the operator excluded (sensors and channels), left out of localization before
    /// and after alike, as `magcal evaluate` does.
    pub excluded_channels: Vec<usize>,
    pub bundle: CalibrationBundle,
    /// Which bundle this is, for the heading ("fit 2 of the session (active), fits/…").
    pub bundle_label: String,
}

impl ReportSource {
    /// The snapshot for `bundle` on `session`, with the operator's exclusions; an error when
    /// the bundle does not fit the session's rig, cannot locate (too few calibrated sensors)
    /// or the session's files cannot make a fit ([`Session::check_fit_files`]).
    pub fn new(
        session: &Session,
        bundle: &CalibrationBundle,
        bundle_label: &str,
    ) -> anyhow::Result<ReportSource> {
        Self::with_exclusions(session, bundle, bundle_label, true)
    }

    /// [`ReportSource::new`], leaving the session's exclusions out unless `apply_exclusions`.
    pub fn with_exclusions(
        session: &Session,
        bundle: &CalibrationBundle,
        bundle_label: &str,
        apply_exclusions: bool,
    ) -> anyhow::Result<ReportSource> {
        bundle
            .check_rig(&session.rig, bundle_label)
            .context("the bundle does not belong to this session's rig")?;
        // A bundle that cannot locate has nothing to report but failures: refused.
        bundle.check_locatable(bundle_label)?;
        session.check_fit_files(apply_exclusions)?;
        let excluded_channels = if apply_exclusions {
            session.checked_exclusions()?.all_channels(&session.rig)
        } else {
            Vec::new()
        };
        Ok(ReportSource {
            session_dir: session.dir().to_path_buf(),
            meta: session.meta.clone(),
            session_warnings: session.warnings.clone(),
            rig: session.rig.clone(),
            protocol_name: session.protocol.name.clone(),
            heights_m: session.protocol.heights_m.clone(),
            captures: session.effective_captures(),
            fit_input: session
                .fit_input(apply_exclusions)
                .map_err(|e| e.to_string()),
            input_digest: session
                .input_digest_with(apply_exclusions)
                .map_err(|e| e.to_string()),
            excluded_channels,
            bundle: bundle.clone(),
            bundle_label: bundle_label.to_string(),
        })
    }
}

/// A part of the report that was computed, not asked for, or could not be computed.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome<T> {
    Done(T),
    Skipped(String),
    Failed(String),
}

impl<T> Outcome<T> {
    pub fn done(&self) -> Option<&T> {
        match self {
            Outcome::Done(t) => Some(t),
            _ => None,
        }
    }
}

/// One sensor's results, in the workbench's units.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorRow {
    pub id: u32,
    pub fitted: bool,
    /// Nominal position, mm.
    pub nominal_mm: Vector3<f64>,
    /// Calibrated − nominal position, mm.
    pub shift_mm: Vector3<f64>,
    pub shift_3d_mm: f64,
    /// Sensitivities k, counts/µT.
    pub k_counts_per_ut: Vector3<f64>,
    /// The residual of [`magcal_core::health::RESIDUAL_DEFINITION`], the number the Health screen and
    /// `magcal health` show (`None`: not fitted, or the check could not run).
    pub residual_rms_counts: Option<f64>,
    /// The solver's own RMS misfit at its solution, as the bundle records it (for bundle
    /// adjustment at the poses it refined, so it can sit far below the residual): how well the
    /// fit converged, not how well the calibration explains the captures.
    pub solver_misfit_rms_counts: f64,
    /// The offset's drift over the session, µT, as the health check measured it (`None`:
    /// fewer than two baselines).
    pub drift_ut: Option<f64>,
    /// The drift check's verdict on it (ok, warn, fail).
    pub drift_status: health::Severity,
    /// 1-σ position, mm, when the fit gave it.
    pub position_std_mm: Option<Vector3<f64>>,
    /// Largest 1-σ gain entry, counts/µT, when the fit gave it.
    pub gain_std_max_counts_per_ut: Option<f64>,
}

/// Something the fit left out or trusted less, in words.
#[derive(Debug, Clone, PartialEq)]
pub struct ItemRow {
    /// "sensor 7", "channel s03_y", "pose 12 (h1 p13 +x)".
    pub what: String,
    /// The reason, or the weight for down-weighted items.
    pub detail: String,
}

/// Everything the page shows.
#[derive(Debug, Clone)]
pub struct ReportData {
    pub source: ReportSource,
    pub options: ReportOptions,
    /// RFC 3339 time the report was made.
    pub generated: String,
    /// Whether the bundle was fitted on the session's current captures and exclusions.
    pub fit_is_current: Option<bool>,
    pub baselines: usize,
    pub poses: usize,
    pub tests: usize,
    /// Frames kept while the magnet moved freely (a freehand recording, SPEC §5.2).
    pub freehand: usize,
    /// The noise the Cramér–Rao map is computed at, counts per channel and frame, and where it
    /// came from ([`map_noise::map_noise_counts`], as the workbench's map).
    pub noise_counts: f64,
    pub noise: map_noise::NoiseSource,
    pub excluded: Vec<ItemRow>,
    pub downweighted: Vec<ItemRow>,
    pub sensors: Vec<SensorRow>,
    /// Median residual over the fitted sensors (as the Health screen's summary), counts rms.
    pub median_residual_rms_counts: Option<f64>,
    /// Why the residuals are missing, when the health check behind them could not run.
    pub residual_failed: Option<String>,
    /// The health check's drift check: the session's drift and what each sensor's was compared
    /// against, or why it was skipped.
    pub drift: health::DriftSummary,
    /// The drift findings' sentences (warnings and failures), sensor by sensor.
    pub drift_findings: Vec<(health::Severity, String)>,
    pub evaluation: Outcome<Evaluations>,
    pub cross_validation: Outcome<CrossValidation>,
    pub cramer_rao: Outcome<CramerRaoMap>,
}

impl ReportData {
    /// [`ReportData::compute_until`] without a stop.
    pub fn compute(source: ReportSource, options: ReportOptions) -> anyhow::Result<ReportData> {
        let never = || false;
        Self::compute_until(source, options, &never)?.context("the report was cancelled")
    }

    /// Evaluates the bundle on the session's captures (before: nominal rig, after: bundle; the
    /// operator's excluded channels left out of both), cross-validates the session's fit input
    /// by height with the bundle's method and maps the Cramér–Rao bound, as `magcal evaluate`
    /// does. `stop` is checked between captures, fit steps and map nodes; `Ok(None)` when it
    /// cut the work short. A part that cannot be computed is reported in its section, not as
    /// an error.
    pub fn compute_until(
        source: ReportSource,
        options: ReportOptions,
        stop: &dyn Fn() -> bool,
    ) -> anyhow::Result<Option<ReportData>> {
        let captures = &source.captures;
        let count = |kind: StepKind| captures.captures.iter().filter(|c| c.kind == kind).count();
        let (baselines, poses, tests, freehand) = (
            count(StepKind::Baseline),
            count(StepKind::Pose),
            count(StepKind::Test),
            count(StepKind::Freehand),
        );
        let bundle = &source.bundle;
        let fit_is_current = source
            .input_digest
            .as_ref()
            .ok()
            .map(|d| *d == bundle.input_digest);

        let (before, after) = evaluated_models(&source);
        let eval_options = EvaluateOptions::for_bundle(&source.rig, bundle);
        let evaluation =
            match evaluation::evaluate_sets_until(&before, &after, captures, &eval_options, stop) {
                Ok(Some(e)) => Outcome::Done(e),
                Ok(None) => return Ok(None),
                Err(e) => Outcome::Failed(e.to_string()),
            };
        let Some(cross_validation) = cross_validation_until(&source, &options, &eval_options, stop)
        else {
            return Ok(None);
        };
        let (noise_counts, noise) = map_noise::map_noise_counts(captures);
        let cramer_rao = if !options.cramer_rao {
            Outcome::Skipped("not computed for this report".into())
        } else {
            match evaluation::cramer_rao_map_until(
                &after,
                eval_options.locate.working_volume.as_ref(),
                options.map_spacing_m,
                map_noise::MAP_CLEARANCE_M,
                noise_counts,
                stop,
            ) {
                Ok(Some(map)) => Outcome::Done(map),
                Ok(None) => return Ok(None),
                Err(e) => Outcome::Failed(e.to_string()),
            }
        };
        let (excluded, downweighted) = item_rows(&source);
        let health = SensorHealth::of(&source);
        let sensors = health.sensor_rows(&source);

        Ok(Some(ReportData {
            generated: chrono::Local::now().to_rfc3339(),
            fit_is_current,
            baselines,
            poses,
            tests,
            freehand,
            noise_counts,
            noise,
            excluded,
            downweighted,
            sensors,
            median_residual_rms_counts: health.median_residual_rms_counts(),
            residual_failed: health.residual_failed,
            drift: health.drift,
            drift_findings: health.drift_findings,
            evaluation,
            cross_validation,
            cramer_rao,
            options,
            source,
        }))
    }

    /// Why parts of the report are missing, one line each.
    pub fn notes(&self) -> Vec<String> {
        let mut notes = Vec::new();
        for (name, failed) in [
            ("evaluation", failed(&self.evaluation)),
            ("cross-validation", failed(&self.cross_validation)),
            ("Cramér–Rao map", failed(&self.cramer_rao)),
        ] {
            if let Some(why) = failed {
                notes.push(format!("{name}: {why}"));
            }
        }
        notes
    }
}

/// The nominal model (before) and the bundle's (after), both without the session's excluded
/// channels.
fn evaluated_models(source: &ReportSource) -> (ArrayModel, ArrayModel) {
    let mut before = ArrayModel::nominal(&source.rig);
    let mut after = source.bundle.to_array_model();
    for model in [&mut before, &mut after] {
        model
            .excluded_channels
            .extend(source.excluded_channels.iter().copied());
        model.excluded_channels.sort_unstable();
        model.excluded_channels.dedup();
    }
    (before, after)
}

/// The leave-one-height-out cross-validation with the bundle's method (or the report's fit
/// options); `None` once `stop` says so.
fn cross_validation_until(
    source: &ReportSource,
    options: &ReportOptions,
    eval_options: &EvaluateOptions,
    stop: &dyn Fn() -> bool,
) -> Option<Outcome<CrossValidation>> {
    if !options.cross_validation {
        return Some(Outcome::Skipped(
            "not run for this report (--no-cross-validation)".into(),
        ));
    }
    // Leaving out a height needs the platform's heights; a freehand fit has none.
    if source.bundle.frame.is_some() {
        return Some(Outcome::Skipped("not run for a freehand fit".into()));
    }
    let fi = match &source.fit_input {
        Err(e) => return Some(Outcome::Failed(format!("the session's fit input: {e}"))),
        Ok(fi) => fi,
    };
    let fit = options.fit_options.clone().unwrap_or_else(|| {
        FitOptions::with_method(Method::parse(&source.bundle.method).unwrap_or_default())
    });
    let result =
        evaluation::cross_validate_input(&fi.input, &fi.captures, &fit, eval_options, &mut |_| {
            if stop() {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        });
    if stop() {
        return None;
    }
    Some(match result {
        Ok(cv) => Outcome::Done(cv),
        Err(e) => Outcome::Failed(e.to_string()),
    })
}

/// The bundle's excluded and down-weighted items, each named as the operator knows it (a pose
/// by its nominal place).
fn item_rows(source: &ReportSource) -> (Vec<ItemRow>, Vec<ItemRow>) {
    let pose_label = |index: usize| -> String {
        let nominal = source
            .fit_input
            .as_ref()
            .ok()
            .and_then(|fi| fi.input.poses.get(index))
            .map(|p| p.pose.position_m * MM_PER_M);
        match nominal {
            Some(p) => format!(
                "pose {index} (x {:+.0}, y {:.0}, z {:+.0} mm)",
                p.x, p.y, p.z
            ),
            None => format!("pose {index}"),
        }
    };
    let what = |item: &ExclusionTarget| match *item {
        ExclusionTarget::Sensor { id } => format!("sensor {id}"),
        ExclusionTarget::Channel { index } => {
            format!("channel {}", captures::channel_name(index))
        }
        ExclusionTarget::Pose { index } => pose_label(index),
    };
    let bundle = &source.bundle;
    let excluded = bundle
        .excluded
        .iter()
        .map(|e| ItemRow {
            what: what(&e.item),
            detail: e.reason.clone(),
        })
        .collect();
    let downweighted = bundle
        .downweighted
        .iter()
        .map(|d| ItemRow {
            what: what(&d.item),
            detail: format!("weight {:.2}", d.weight),
        })
        .collect();
    (excluded, downweighted)
}

/// What the health check says of each sensor: its residual (the check with the fit) and its
/// drift (which needs no fit).
struct SensorHealth {
    report: Option<health::HealthReport>,
    residual_failed: Option<String>,
    /// The capture checks alone, when the fit-based check could not run.
    capture_only: Option<health::HealthReport>,
    drift: health::DriftSummary,
    drift_findings: Vec<(health::Severity, String)>,
}

impl SensorHealth {
    fn of(source: &ReportSource) -> SensorHealth {
        // The residual is the health check's (one definition): the same function on the same
        // captures and fit as the Health screen.
        let captures = &source.captures;
        let health_fit = health::Fit::from_bundle(&source.bundle, source.bundle_label.clone());
        let (report, residual_failed) = match health::assess(
            &source.rig,
            captures,
            Some(&health_fit),
            &health::Thresholds::default(),
        ) {
            Ok(r) => (Some(r), None),
            Err(e) => (None, Some(e.to_string())),
        };
        // The drift needs no fit: when the fit-based check could not run, the capture checks
        // still measure it.
        let capture_only = match &report {
            Some(_) => None,
            None => {
                health::assess(&source.rig, captures, None, &health::Thresholds::default()).ok()
            }
        };
        let drift_report = report.as_ref().or(capture_only.as_ref());
        let drift = drift_report.map(|r| r.drift.clone()).unwrap_or_default();
        let drift_findings = drift_report
            .into_iter()
            .flat_map(|r| &r.sensors)
            .flat_map(|s| &s.findings)
            .filter(|f| f.kind == health::FindingKind::Drift && f.severity > health::Severity::Ok)
            .map(|f| (f.severity, f.message.clone()))
            .collect();
        SensorHealth {
            report,
            residual_failed,
            capture_only,
            drift,
            drift_findings,
        }
    }

    fn drift_of(&self, id: u32) -> (Option<f64>, health::Severity) {
        let drift_report = self.report.as_ref().or(self.capture_only.as_ref());
        let sensor = drift_report.and_then(|r| r.sensor(id));
        (
            sensor.and_then(|s| s.drift).map(|d| d.magnitude_ut),
            sensor
                .and_then(|s| s.worst(health::FindingKind::Drift))
                .unwrap_or(health::Severity::Ok),
        )
    }

    fn residual_of(&self, id: u32) -> Option<f64> {
        self.report
            .as_ref()
            .and_then(|r| r.sensor(id))
            .and_then(|s| s.fit)
            .and_then(|f| f.residual_rms_counts)
    }

    fn median_residual_rms_counts(&self) -> Option<f64> {
        self.report
            .as_ref()
            .and_then(|r| r.fit.as_ref())
            .and_then(|f| f.median_residual_rms_counts)
    }

    /// One row per sensor of the bundle: its shift from nominal, k, residual and drift.
    fn sensor_rows(&self, source: &ReportSource) -> Vec<SensorRow> {
        source
            .bundle
            .sensors
            .iter()
            .zip(&source.rig.sensors)
            .map(|(s, nominal)| {
                let shift_m = s.position_m - nominal.position_m;
                let (drift_ut, drift_status) = self.drift_of(s.id);
                SensorRow {
                    id: s.id,
                    fitted: s.fitted,
                    nominal_mm: nominal.position_m * MM_PER_M,
                    shift_mm: shift_m * MM_PER_M,
                    shift_3d_mm: shift_m.norm() * MM_PER_M,
                    k_counts_per_ut: s.k * 1e-6,
                    residual_rms_counts: self.residual_of(s.id).filter(|_| s.fitted),
                    solver_misfit_rms_counts: s.residual_rms_counts,
                    drift_ut,
                    drift_status,
                    position_std_mm: s.std.map(|d| d.position_m * MM_PER_M),
                    gain_std_max_counts_per_ut: s
                        .std
                        .map(|d| d.gain_counts_per_tesla.abs().max() * 1e-6),
                }
            })
            .collect()
    }
}

fn failed<T>(o: &Outcome<T>) -> Option<&str> {
    match o {
        Outcome::Failed(why) => Some(why),
        _ => None,
    }
}

/// Writes the report for `bundle` on `session` to `out` (atomically). Runs the evaluation and,
/// as `options` say, the cross-validation and the Cramér–Rao map.
pub fn write_html(
    session: &Session,
    bundle: &CalibrationBundle,
    options: &ReportOptions,
    out: &Path,
) -> anyhow::Result<ReportSummary> {
    let never = || false;
    write_html_until(session, bundle, options, out, &never)?.context("the report was cancelled")
}

/// [`write_html`] that gives up (`Ok(None)`, nothing written) when `stop` returns true.
pub fn write_html_until(
    session: &Session,
    bundle: &CalibrationBundle,
    options: &ReportOptions,
    out: &Path,
    stop: &dyn Fn() -> bool,
) -> anyhow::Result<Option<ReportSummary>> {
    let label = bundle_label(session, bundle, None);
    write_html_labelled(session, bundle, &label, options, out, stop, &write_atomic)
}

/// [`write_html_until`] with the bundle's heading given (see [`bundle_label`]) and the page
/// written by `write` (the command line's, where `-` is standard output).
pub fn write_html_labelled(
    session: &Session,
    bundle: &CalibrationBundle,
    label: &str,
    options: &ReportOptions,
    out: &Path,
    stop: &dyn Fn() -> bool,
    write: &dyn Fn(&Path, &[u8]) -> anyhow::Result<()>,
) -> anyhow::Result<Option<ReportSummary>> {
    let source = ReportSource::with_exclusions(session, bundle, label, options.apply_exclusions)?;
    let Some(data) = ReportData::compute_until(source, options.clone(), stop)? else {
        return Ok(None);
    };
    write_data_with(&data, out, write).map(Some)
}

/// The whole page through the core's one atomic path.
fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    Ok(magcal_core::atomic_file::write_atomic(path, bytes)?)
}

/// Renders `data` and writes it to `out` atomically.
pub fn write_data(data: &ReportData, out: &Path) -> anyhow::Result<ReportSummary> {
    write_data_with(data, out, &write_atomic)
}

/// [`write_data`] with the page written by `write`.
pub fn write_data_with(
    data: &ReportData,
    out: &Path,
    write: &dyn Fn(&Path, &[u8]) -> anyhow::Result<()>,
) -> anyhow::Result<ReportSummary> {
    let page = html::render(data);
    write(out, page.as_bytes())?;
    Ok(ReportSummary {
        path: out.to_path_buf(),
        bytes: page.len(),
        notes: data.notes(),
    })
}

/// How the report names `bundle`: as a fit of the session only when its file is
/// byte-identical to that fit's kept file ([`Session::kept_fit_with_bytes`]); otherwise as an
/// outside bundle, with its path. `file` is the bundle's path and bytes as read; `None` for
/// the bundle a caller holds in memory (the workbench's fit), compared as it is written.
pub fn bundle_label(
    session: &Session,
    bundle: &CalibrationBundle,
    file: Option<(&Path, &[u8])>,
) -> String {
    let written;
    let bytes = match file {
        Some((_, bytes)) => bytes,
        None => {
            written = bundle.to_toml_string();
            written.as_bytes()
        }
    };
    match session.kept_fit_with_bytes(bytes) {
        // Named as the fit list names it (method, time, misfit, exclusions), so the report
        // says which fit it is of.
        Some(f) => format!(
            "fit {} of the session{} ({}; {})",
            f.id,
            if session.fits().active == Some(f.id) {
                ", active"
            } else {
                ""
            },
            f.summary_in(magcal_core::display_unit::DisplayUnit::of_rig(&session.rig)),
            f.file
        ),
        None => {
            // A freehand fit's frame, in the words the fit list uses.
            let method = match bundle.frame.as_deref() {
                Some(frame) => format!(
                    "{}, {}",
                    bundle.method,
                    magcal_core::fit_history::frame_words(frame)
                ),
                None => bundle.method.to_string(),
            };
            match file {
                Some((path, _)) => format!(
                    "outside bundle {} ({method}, made {}; not a kept fit of the session)",
                    path.display(),
                    bundle.created
                ),
                None => format!(
                    "{method} bundle made {} (not a kept fit of the session)",
                    bundle.created
                ),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;

    use super::*;
    use magcal_core::calibration::{self, CalibrationResult};
    use magcal_core::protocol::Protocol;
    use magcal_core::simulator::{SimConfig, simulate_session};

    /// A simulated session on disk (few frames, 2 test poses), fitted with `joint`.
    fn fitted_session() -> (
        tempfile::TempDir,
        Session,
        CalibrationBundle,
        CalibrationResult,
    ) {
        fitted_session_with(&[0.0; 32])
    }

    /// The same with the offsets drifting: `drift_counts[sensor index]` on every axis, as a
    /// ramp over the captures.
    fn fitted_session_with(
        drift_counts: &[f64],
    ) -> (
        tempfile::TempDir,
        Session,
        CalibrationBundle,
        CalibrationResult,
    ) {
        let tmp = tempfile::tempdir().unwrap();
        let rig = Rig::default_rig();
        let protocol = Protocol::default_protocol();
        let config = SimConfig {
            seed: 4,
            frames_per_step: Some(5),
            test_poses: 2,
            ..SimConfig::default()
        };
        let mut simulated = simulate_session(&rig, &protocol, &config);
        let meta = SessionMeta {
            name: "unit <b>".into(),
            operator: "tester".into(),
            ..SessionMeta::default()
        };
        let dir = tmp.path().join("s");
        let mut session = Session::create(&dir, meta, &rig, &protocol).unwrap();
        let last = (simulated.captures.captures.len() - 1) as f64;
        for (i, capture) in simulated.captures.captures.iter_mut().enumerate() {
            for (ch, v) in capture.mean_counts.iter_mut().enumerate() {
                *v += drift_counts[ch / 3] * i as f64 / last;
            }
        }
        simulated.append_to(&mut session).unwrap();
        let fit_input = session.fit_input(true).unwrap();
        let result = calibration::calibrate(
            &fit_input.input,
            &FitOptions::with_method(Method::Joint),
            &mut |_| ControlFlow::Continue(()),
        )
        .unwrap();
        let bundle = fit_input.bundle(&result).unwrap();
        (tmp, session, bundle, result)
    }

    #[test]
    fn the_data_is_what_evaluate_computes_in_the_workbench_units() {
        let (_tmp, session, bundle, result) = fitted_session();
        let source = ReportSource::new(&session, &bundle, "in memory").unwrap();
        let options = ReportOptions {
            cross_validation: false,
            map_spacing_m: 0.06,
            fit_options: Some(FitOptions::with_method(Method::Joint)),
            history: result.history.clone(),
            history_note: "this fit".into(),
            ..ReportOptions::default()
        };
        let data = ReportData::compute(source, options).unwrap();
        // The paper protocol's baselines: start, before heights 2 and 3, end.
        assert_eq!((data.baselines, data.poses, data.tests), (4, 99, 2));
        assert_eq!(data.fit_is_current, Some(true));
        // The same evaluation as `magcal evaluate` (nominal before, the bundle after, both
        // over the bundle's working volume).
        let all = data.evaluation.done().unwrap();
        let expected = evaluation::evaluate_sets(
            &ArrayModel::nominal(&session.rig),
            &bundle.to_array_model(),
            &session.effective_captures(),
            &EvaluateOptions::for_bundle(&session.rig, &bundle),
        )
        .unwrap();
        assert_eq!(all, &expected);
        assert!(matches!(data.cross_validation, Outcome::Skipped(_)));
        assert!(data.cramer_rao.done().is_some_and(|m| !m.points.is_empty()));
        // Per-sensor rows in mm and counts/µT.
        assert_eq!(data.sensors.len(), 32);
        let (row, fitted) = (&data.sensors[3], &result.sensors[3]);
        let nominal = session.rig.sensors[3].position_m;
        assert!((row.shift_mm - (fitted.position_m - nominal) * 1e3).norm() < 1e-9);
        assert!((row.k_counts_per_ut - fitted.k * 1e-6).norm() < 1e-12);
        assert!(row.k_counts_per_ut.x > 10.0 && row.k_counts_per_ut.x < 200.0);

        let page = html::render(&data);
        assert!(page.contains("Calibration report — unit &lt;b&gt;"));
        assert!(!page.contains("unit <b>"));
        // The convergence of this fit, and the settings it was given.
        let convergence = &page[page.find("<h2>Convergence</h2>").unwrap()..];
        assert_eq!(convergence.matches("<svg").count(), 3);
        assert!(convergence.contains("this fit"));
        assert!(page.contains("Levenberg–Marquardt per sensor from the nominal values"));
        assert!(!page.contains("not recorded in the bundle"));
        // The sentences the error-map screen writes too, and the map's noise as the
        // workbench's map takes it (the simulated captures record their spreads).
        let held_out = all.headline().unwrap();
        for (label, m) in [("before", &held_out.before), ("after", &held_out.after)] {
            let line = evaluation_text::fixes_line(label, m);
            assert!(line.contains(" converged, "), "{line}");
            assert!(
                page.contains(&maud::html! { (line) }.into_string()),
                "{line}"
            );
        }
        assert_eq!(data.noise, map_noise::NoiseSource::Measured);
        assert!(page.contains(map_noise::NoiseSource::Measured.describe()));
    }

    /// Text from the session, the rig and the bundle is written as text, never as markup:
    /// a name holding a tag, an ampersand and quotes comes out escaped wherever it appears.
    #[test]
    fn names_from_the_session_the_rig_and_the_fit_are_escaped() {
        let (_tmp, session, bundle, _) = fitted_session();
        let source = ReportSource::new(&session, &bundle, "in memory").unwrap();
        let options = ReportOptions {
            cross_validation: false,
            cramer_rao: false,
            ..ReportOptions::default()
        };
        let mut data = ReportData::compute(source, options).unwrap();
        let hostile = "<script>alert(\"x & 'y'\")</script>";
        let s = &mut data.source;
        s.meta.name = hostile.into();
        s.meta.operator = hostile.into();
        s.meta.notes = hostile.into();
        s.rig.name = hostile.into();
        s.protocol_name = hostile.into();
        s.bundle_label = hostile.into();
        s.session_warnings = vec![hostile.into()];
        data.excluded = vec![ItemRow {
            what: hostile.into(),
            detail: hostile.into(),
        }];
        let page = html::render(&data);
        assert!(!page.contains("<script"), "a name written as markup");
        let text = "&lt;script&gt;alert(&quot;x &amp; 'y'&quot;)&lt;/script&gt;";
        for (place, count) in [
            (format!("<title>magcal report — {text}</title>"), 1),
            (format!("<h1>Calibration report — {text}</h1>"), 1),
            (format!("<p class=\"meta\">{text} · rig {text} · "), 1),
            // The session's and the rig's names.
            (format!("<tr><th>Name</th><td>{text}</td></tr>"), 2),
            (format!("<tr><th>Operator</th><td>{text}</td></tr>"), 1),
            (format!("<td class=\"notes\">{text}</td>"), 1),
            (format!("<tr><th>Protocol</th><td>{text}</td></tr>"), 1),
            (format!("<tr><th>Bundle</th><td>{text}</td></tr>"), 1),
            (format!("<li>{text}</li>"), 1),
            (
                format!("<tr><td class=\"l\">{text}</td><td class=\"l\">{text}</td></tr>"),
                1,
            ),
        ] {
            assert_eq!(page.matches(&place).count(), count, "{place}");
        }
    }

    #[test]
    fn a_microtesla_session_reports_its_residuals_in_microtesla() {
        let text = std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../assets/rigs/mmc5983-32.toml"),
        )
        .unwrap()
        .replace("ut_per_count = 0.05", "ut_per_count = 0.02");
        let rig = Rig::from_toml_str(&text, "µT rig").unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let protocol = Protocol::default_protocol();
        let config = SimConfig {
            seed: 4,
            frames_per_step: Some(5),
            test_poses: 2,
            noise_counts: 5.0,
            ..SimConfig::default()
        };
        let simulated = simulate_session(&rig, &protocol, &config);
        let dir = tmp.path().join("s");
        let mut session = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
        simulated.append_to(&mut session).unwrap();
        let fit_input = session.fit_input(true).unwrap();
        let result = calibration::calibrate(
            &fit_input.input,
            &FitOptions::with_method(Method::Joint),
            &mut |_| ControlFlow::Continue(()),
        )
        .unwrap();
        let bundle = fit_input.bundle(&result).unwrap();
        let source = ReportSource::new(&session, &bundle, "in memory").unwrap();
        let options = ReportOptions {
            cross_validation: false,
            cramer_rao: false,
            ..ReportOptions::default()
        };
        let page = html::render(&ReportData::compute(source, options).unwrap());
        assert!(
            page.contains("µT rms over the fitted sensors"),
            "µT residual"
        );
        assert!(!page.contains("counts rms over the fitted sensors"));

        // The counts rig's report says counts, as before.
        let (_tmp, session, bundle, _) = fitted_session();
        let source = ReportSource::new(&session, &bundle, "in memory").unwrap();
        let options = ReportOptions {
            cross_validation: false,
            cramer_rao: false,
            ..ReportOptions::default()
        };
        let page = html::render(&ReportData::compute(source, options).unwrap());
        assert!(page.contains("counts rms over the fitted sensors"));
        assert!(!page.contains("µT rms over the fitted sensors"));
    }

    #[test]
    fn the_drift_per_sensor_is_the_health_checks() {
        let mut drift = vec![15.0; 32];
        drift[6] = 150.0;
        let (_tmp, session, bundle, _) = fitted_session_with(&drift);
        let source = ReportSource::new(&session, &bundle, "in memory").unwrap();
        let options = ReportOptions {
            cross_validation: false,
            cramer_rao: false,
            ..ReportOptions::default()
        };
        let data = ReportData::compute(source, options).unwrap();
        let report = health::assess(
            &session.rig,
            &session.effective_captures(),
            None,
            &health::Thresholds::default(),
        )
        .unwrap();
        assert_eq!(data.drift, report.drift);
        for (row, s) in data.sensors.iter().zip(&report.sensors) {
            assert_eq!(row.drift_ut, s.drift.map(|d| d.magnitude_ut));
        }
        assert_eq!(data.sensors[6].drift_status, health::Severity::Fail);
        assert_eq!(data.drift_findings.len(), 1);
        assert!(
            data.drift_findings[0]
                .1
                .starts_with("Sensor 7's offset drifted")
        );
        let page = html::render(&data);
        let section = &page[page.find("<h2>Per-sensor results</h2>").unwrap()..];
        let section = &section[..section.find("</section>").unwrap()];
        assert!(section.contains("<th>drift µT</th>"));
        assert!(section.contains("<h3>Offset drift</h3>"));
        assert!(section.contains(&maud::html! { (data.drift.describe()) }.into_string()));
        assert!(section.contains(&maud::html! { (data.drift_findings[0].1) }.into_string()));
        assert!(section.contains("Offset drift per sensor"));
        assert!(section.contains(&format!(
            "<td class=\"no\">{:.3}</td>",
            data.sensors[6].drift_ut.unwrap()
        )));
    }

    #[test]
    fn a_stop_writes_nothing() {
        let (tmp, session, bundle, _) = fitted_session();
        let out = tmp.path().join("r.html");
        let options = ReportOptions::default();
        let stop_now = || true;
        assert_eq!(
            write_html_until(&session, &bundle, &options, &out, &stop_now).unwrap(),
            None
        );
        assert!(!out.exists());
        // A stop during the cross-validation (after the evaluation's captures were located).
        let checks = Cell::new(0usize);
        let stop_later = || {
            checks.set(checks.get() + 1);
            checks.get() > 250
        };
        assert_eq!(
            write_html_until(&session, &bundle, &options, &out, &stop_later).unwrap(),
            None
        );
        assert!(checks.get() > 250);
        assert!(!out.exists());
    }

    #[test]
    fn a_freehand_bundles_label_names_its_frame() {
        let (_tmp, session, mut bundle, _) = fitted_session();
        // Not a kept fit of the session: the label is the bundle's own.
        assert!(!bundle_label(&session, &bundle, None).contains("frame"));
        bundle.frame = Some("3 anchor poses".into());
        let label = bundle_label(&session, &bundle, Some((Path::new("hand.toml"), b"x")));
        assert!(
            label.contains("freehand, frame: 3 anchor poses") && label.contains("hand.toml"),
            "{label}"
        );
        assert!(bundle_label(&session, &bundle, None).contains("freehand, frame: 3 anchor poses"));
    }

    #[test]
    fn a_bundle_of_another_rig_is_refused() {
        let (_tmp, session, mut bundle, _) = fitted_session();
        bundle.sensors.pop();
        let err = ReportSource::new(&session, &bundle, "short.toml").unwrap_err();
        assert!(
            format!("{err:#}").contains("31 sensors in the bundle, 32 in the rig"),
            "{err:#}"
        );
    }
}

//! `magcal health`: find broken, noisy or wrongly mounted sensors and misplaced poses.

use crate::cli::output::{out, outln};
use std::fmt::Write as _;
use std::ops::ControlFlow;
use std::path::PathBuf;

use anyhow::Context;

use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::FitOptions;
use magcal_core::health::{
    self, Axis, Fit, HealthError, HealthReport, Metric, SensorHealth, Severity, Thresholds,
};

/// Check sensor health: noise, dead or stuck channels, saturation, offsets, and after a fit
/// gains, axes, residuals, moved sensors and misplaced poses.
#[derive(Debug, clap::Args)]
#[command(after_help = after_help())]
pub struct Args {
    /// A session folder or a captures CSV.
    pub input: PathBuf,
    /// Rig file (default: the session's rig, or the built-in wearable-32 for a CSV).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Calibration bundle to check the captures against (default: fit them first, the default
    /// way, so the fit-based checks can run).
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    /// Print one JSON document on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Exit with a failure status when any sensor or pose fails a check (for scripts and CI);
    /// the report is printed either way.
    #[arg(long)]
    pub strict: bool,
    /// A session's check takes the operator's exclusions (`exclusions.toml`) into account;
    /// this leaves them out (and goes on when that file is damaged).
    #[arg(long)]
    pub ignore_exclusions: bool,
    /// Mounting tolerance of a sensor's position, mm: a fitted position farther than this from
    /// nominal is a "moved" warning (a failure beyond twice it).
    #[arg(long, value_name = "MM", default_value_t = Thresholds::default().mount_tolerance_mm,
          value_parser = mount_tolerance_mm)]
    pub mount_tolerance_mm: f64,
    /// Mounting tolerance of a sensor's axes, degrees: a fitted axis farther than this from
    /// nominal is an "axes" warning (a failure beyond 30°, a wrong mount).
    #[arg(long, value_name = "DEG", default_value_t = Thresholds::default().mount_tolerance_deg,
          value_parser = mount_tolerance_deg)]
    pub mount_tolerance_deg: f64,
    /// Pose tolerance, mm: a pose whose readings put the magnet farther than this from its
    /// nominal pose fails (the same rule `magcal record --session` and the workbench hold a
    /// capture to before it is filed).
    #[arg(long, value_name = "MM",
          default_value_t = magcal_core::capture_check::PoseTolerance::default().position_mm,
          value_parser = super::bounds::pose_tolerance_mm)]
    pub pose_tolerance_mm: f64,
    /// Pose tolerance, degrees: the same for the magnet's direction.
    #[arg(long, value_name = "DEG",
          default_value_t = magcal_core::capture_check::PoseTolerance::default().angle_deg,
          value_parser = super::bounds::pose_tolerance_deg)]
    pub pose_tolerance_deg: f64,
}

/// What the numbers mean, under `--help` (the same sentences the table prints).
fn after_help() -> String {
    format!(
        "{}\n{}\n{}",
        health::RESIDUAL_DEFINITION,
        health::GAIN_DEFINITION,
        Metric::SpanRatio.description()
    )
}

/// Up to 200 mm: beyond that the sensor is not on the frame at all.
fn mount_tolerance_mm(text: &str) -> Result<f64, String> {
    super::bounds::positive_up_to(text, 200.0)
}

/// Up to the 30° of a wrong mount, so the warning comes before the failure.
fn mount_tolerance_deg(text: &str) -> Result<f64, String> {
    super::bounds::positive_up_to(text, Thresholds::default().axis_fail_deg)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let input = super::input::load(&args.input, args.rig.as_deref())?;
    if let Some(session) = &input.session {
        // With another rig the exclusions do not apply; the journal must match either way.
        super::input::check_session_files(session, args.ignore_exclusions || args.rig.is_some())?;
    }
    let thresholds = Thresholds {
        mount_tolerance_mm: args.mount_tolerance_mm,
        mount_tolerance_deg: args.mount_tolerance_deg,
        pose_tolerance: magcal_core::capture_check::PoseTolerance::new(
            args.pose_tolerance_mm,
            args.pose_tolerance_deg,
        )?,
        ..Thresholds::default()
    };
    let report = match &args.bundle {
        Some(path) => {
            let bundle = CalibrationBundle::load(path)?;
            bundle.check_rig(&input.rig, &path.display().to_string())?;
            let fit = Fit::from_bundle(&bundle, format!("bundle {}", path.display()));
            let mut report = health::assess(&input.rig, &input.captures, Some(&fit), &thresholds)?;
            // How well estimated offsets were determined (SPEC §6.1.1).
            if bundle.offsets.is_some() {
                report.notes.push(format!(
                    "The bundle's offsets were {}.",
                    magcal_core::bundle::describe_offsets(
                        &bundle,
                        input.rig.readout.counts_per_tesla() * 1e-6
                    )
                ));
            }
            report
        }
        None => match session_fit(&input, args.rig.is_some())? {
            Some(fit) => health::assess(&input.rig, &input.captures, Some(&fit), &thresholds)?,
            None => default_fit_report(&input.rig, &input.captures, &thresholds)?,
        },
    };
    let mut report = report;
    if let Some(session) = &input.session {
        // The protocol's words for its fixture (neutral ones without a [fixture]).
        report.use_fixture_words(&session.protocol.fixture);
    }
    if let Some(session) = input
        .session
        .as_ref()
        .filter(|_| args.rig.is_none() && !args.ignore_exclusions)
        && !session.exclusions().is_empty()
    {
        report.notes.push(format!(
            "The operator excluded {} item(s) from this session's fits ({}).",
            session.exclusions().items.len(),
            session
                .dir()
                .join(magcal_core::session::EXCLUSIONS_FILE)
                .display()
        ));
    }
    if args.json {
        let text = serde_json::to_string_pretty(&report.to_json())
            .context("serialising the health report")?;
        outln!("{text}")?;
    } else {
        // A session's exclusions (when they apply) are said per excluded sensor.
        let exclusions = input
            .session
            .as_ref()
            .filter(|_| args.rig.is_none() && !args.ignore_exclusions)
            .map(|s| s.exclusions());
        out!(
            "{}",
            table_with_exclusions(&report, &input.rig, &input.description, exclusions)
        )?;
    }
    if args.strict {
        let failures = report.strict_failures();
        if !failures.is_empty() {
            anyhow::bail!("health check failed (--strict): {}", failures.join("; "));
        }
    }
    Ok(())
}

/// A session's active fit, which the checks then use (as the workbench's Health screen does);
/// `None` for a CSV, a `--rig` override, or a session without a fit.
fn session_fit(input: &super::input::Input, rig_override: bool) -> anyhow::Result<Option<Fit>> {
    let Some(session) = input.session.as_ref().filter(|_| !rig_override) else {
        return Ok(None);
    };
    let Some((record, bundle)) = session
        .active_fit()
        .with_context(|| format!("loading the active fit of {}", input.description))?
    else {
        return Ok(None);
    };
    // What changed, as the Health screen says it: "sensor 12 excluded since fit 3".
    let stale = if session.fit_is_current(record.id) == Some(false) {
        let changes = magcal_core::health::exclusion_changes_since(
            record.id,
            &bundle,
            session.exclusions(),
            &session.effective_captures(),
            &session.rig,
        );
        if changes.is_empty() {
            format!(" (stale: the captures changed since fit {})", record.id)
        } else {
            format!(" (stale: {})", changes.join("; "))
        }
    } else {
        String::new()
    };
    eprintln!(
        "magcal: checking against the session's active fit: {}{stale}",
        record.summary_in(magcal_core::display_unit::DisplayUnit::of_rig(&session.rig))
    );
    // Named without the solver's misfit, which is not the residual the table shows.
    Ok(Some(Fit::from_bundle(
        &bundle,
        format!("the session's fit {} ({}){stale}", record.id, record.method),
    )))
}

/// Runs the default fit so the fit-based checks appear; when the fit cannot run (no baseline,
/// too few poses), falls back to the capture checks and says why.
fn default_fit_report(
    rig: &magcal_core::rig::Rig,
    captures: &magcal_core::captures::CaptureSet,
    thresholds: &Thresholds,
) -> anyhow::Result<HealthReport> {
    // A freehand recording's poses are unknown, so the platform's default fit cannot run on it;
    // its fit needs a frame the operator chooses (`magcal fit`).
    if captures
        .captures
        .iter()
        .any(|c| c.kind == magcal_core::protocol::StepKind::Freehand)
    {
        eprintln!(
            "magcal: no bundle given and no fit: a freehand recording has no default fit, so \
             only the capture checks are made"
        );
        let mut report = health::assess(rig, captures, None, thresholds)?;
        report.notes.push(
            "A freehand recording has no default fit (its poses are unknown): fit it with \
             `magcal fit SESSION` (the frame by the nominal layout, anchors or a bundle) and the \
             fit-based checks run against that fit, or give --bundle."
                .into(),
        );
        return Ok(report);
    }
    eprintln!("magcal: no bundle given: running the default fit for the fit-based checks");
    let options = FitOptions::default();
    match health::assess_with_default_fit(rig, captures, thresholds, &options, &mut |_| {
        ControlFlow::Continue(())
    }) {
        Ok(a) => Ok(a.report),
        Err(HealthError::Calibration(e)) => {
            let mut report = health::assess(rig, captures, None, thresholds)?;
            report.notes.push(format!(
                "The default fit could not run ({e}), so only the capture checks were made."
            ));
            Ok(report)
        }
        Err(e) => Err(e.into()),
    }
}

fn cell(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(v) => format!("{v:.digits$}"),
        None => "–".into(),
    }
}

fn tag(s: Severity) -> &'static str {
    match s {
        Severity::Ok => "ok",
        Severity::Warn => "WARN",
        Severity::Fail => "FAIL",
    }
}

fn where_(s: &SensorHealth, axis: Option<Axis>) -> String {
    match axis {
        Some(a) => format!("sensor {} {}", s.id, a.as_str()),
        None => format!("sensor {}", s.id),
    }
}

/// The human-readable report.
pub fn table(report: &HealthReport, rig: &magcal_core::rig::Rig, description: &str) -> String {
    table_with_exclusions(report, rig, description, None)
}

/// [`table`], with the operator's `exclusions`: an excluded sensor's status is "excl" and
/// what it was excluded for is listed (the core's words, as the Health screen shows them).
pub fn table_with_exclusions(
    report: &HealthReport,
    rig: &magcal_core::rig::Rig,
    description: &str,
    exclusions: Option<&magcal_core::exclusions::SuggestedExclusions>,
) -> String {
    let excluded_line =
        |id: u32| exclusions.and_then(|e| magcal_core::health::excluded_sensor_line(id, e));
    let mut out = String::new();
    let (sensor_counts, pose_counts) = report.counts();
    let _ = writeln!(out, "Health of {description} (rig {})", rig.name);
    let _ = writeln!(
        out,
        "Overall: {}. Sensors: {}. Poses: {}.",
        report.status().as_str(),
        sensor_counts.describe(),
        pose_counts.describe()
    );
    match &report.fit {
        Some(f) => {
            let _ = writeln!(out, "Checked against: {}.", f.source);
        }
        None => {
            let _ = writeln!(out, "Fit: none (capture checks only).");
        }
    }
    let _ = writeln!(out);
    // (metric, decimals, title): titles fit the 10-character columns.
    let columns = [
        (Metric::NoiseCounts, 1, "noise"),
        (Metric::OffsetCounts, 0, "|offset|"),
        (Metric::SpanRatio, 2, "span ratio"),
        (Metric::HeadroomCounts, 0, "headroom"),
        (Metric::GainRatio, 3, "gain ×nom"),
        (Metric::AxisErrorDeg, 1, "axis err °"),
        (Metric::PositionShiftMm, 1, "moved mm"),
        (Metric::ResidualRmsCounts, 1, "residual"),
        (Metric::ResidualRatio, 2, "resid ×med"),
        (Metric::DriftUt, 3, "drift µT"),
    ];
    let _ = write!(out, "{:>6}  {:<6}", "sensor", "status");
    for (_, _, title) in &columns {
        let _ = write!(out, " {title:>10}");
    }
    let _ = writeln!(out);
    for s in &report.sensors {
        let status = if excluded_line(s.id).is_some() {
            "excl"
        } else {
            tag(s.status)
        };
        let _ = write!(out, "{:>6}  {:<6}", s.id, status);
        for (metric, digits, _) in &columns {
            let _ = write!(out, " {:>10}", cell(s.metric(*metric), *digits));
        }
        let _ = writeln!(out);
    }
    let _ = writeln!(
        out,
        "(noise, |offset|, headroom, residual in counts; drift in µT; per-axis columns show the worst axis)"
    );
    let _ = writeln!(out, "{}", health::RESIDUAL_DEFINITION);
    let _ = writeln!(out, "{}", health::GAIN_DEFINITION);
    let _ = writeln!(out, "{}", Metric::SpanRatio.description());
    let _ = writeln!(out, "{}", health::DRIFT_DEFINITION);
    let _ = writeln!(out, "{}", report.drift.describe());
    let _ = writeln!(
        out,
        "Mounting tolerance: {} mm, {}°.",
        report.thresholds.mount_tolerance_mm, report.thresholds.mount_tolerance_deg
    );
    let flagged: Vec<(&SensorHealth, &health::Finding)> = report
        .sensors
        .iter()
        .flat_map(|s| s.findings.iter().map(move |f| (s, f)))
        .filter(|(_, f)| f.severity > Severity::Ok)
        .collect();
    let _ = writeln!(out);
    if flagged.is_empty() {
        let _ = writeln!(out, "Sensor findings: none.");
    } else {
        let _ = writeln!(out, "Sensor findings:");
        for (s, f) in flagged {
            let _ = writeln!(
                out,
                "  {:<4} {:<12} {:<9} {}",
                tag(f.severity),
                where_(s, f.axis),
                f.kind.as_str(),
                f.message
            );
        }
    }
    let excluded: Vec<(u32, String)> = report
        .sensors
        .iter()
        .filter_map(|s| excluded_line(s.id).map(|line| (s.id, line)))
        .collect();
    if !excluded.is_empty() {
        let _ = writeln!(out, "Excluded by the operator:");
        for (id, line) in excluded {
            let _ = writeln!(out, "  sensor {id:<4} {line}");
        }
    }
    let poses: Vec<_> = report
        .poses
        .iter()
        .filter(|p| p.status > Severity::Ok)
        .collect();
    if poses.is_empty() {
        let checked = report.poses.iter().filter(|p| p.value.is_some()).count();
        let _ = writeln!(
            out,
            "Pose findings: none ({checked} of {} poses checked).",
            report.poses.len()
        );
    } else {
        let _ = writeln!(out, "Pose findings:");
        for p in poses {
            let _ = writeln!(
                out,
                "  {:<4} pose {:<6} {}{}",
                tag(p.status),
                p.index,
                p.message,
                if p.recapture { " [recapture]" } else { "" }
            );
        }
    }
    let exclusions = report.suggested_exclusions();
    if !exclusions.is_empty() {
        let _ = writeln!(out, "Suggested exclusions (from the failed checks):");
        for e in &exclusions.items {
            let _ = writeln!(
                out,
                "  {}",
                magcal_core::exclusions::describe_target(&e.target, rig)
            );
        }
    }
    if !report.notes.is_empty() {
        let _ = writeln!(out, "Notes:");
        for n in &report.notes {
            let _ = writeln!(out, "  {n}");
        }
    }
    out
}

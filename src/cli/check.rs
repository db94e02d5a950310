//! `magcal check`: has anything changed since calibration? A freehand recording checked
//! against a bundle, sensor by sensor (SPEC §5.3). It only reads.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use crate::cli::bounds;
use crate::cli::output::outln;
use magcal_core::change_check::{
    AXIS_TOLERANCE_RANGE_DEG, GAIN_TOLERANCE_RANGE_PERCENT, POSITION_TOLERANCE_RANGE_MM,
};

/// Exit status when a sensor changed: the array needs a new calibration.
pub const EXIT_CHANGED: u8 = 3;
/// Exit status when nothing changed that the data could tell, but some sensor could not be told.
pub const EXIT_CANNOT_TELL: u8 = 4;

/// Check a freehand recording (a minute of the magnet moved through the volume) against a
/// calibration bundle: per sensor the change in position, gain and axes since the bundle, with
/// its uncertainty, and a verdict.
///
/// Exits 0 when the array still tracks with the bundle, 3 when a sensor changed (the array
/// needs a new calibration), 4 when nothing changed but some sensor cannot be told, 1 on an
/// error. Nothing is written.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Session folder (its effective captures) or captures CSV with `freehand` rows and a
    /// baseline (without one, the bundle's offsets).
    pub input: PathBuf,
    /// The bundle to check against (e.g. the session's active fit, fits/fit-NNN-METHOD.toml).
    #[arg(long)]
    pub bundle: PathBuf,
    /// Rig file (default: the session's, or the built-in rig for a CSV).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// A sensor moved farther than this (mm) has changed.
    #[arg(long, value_name = "MM",
          default_value_t = magcal_core::change_check::CheckOptions::default().position_tolerance_m * 1e3,
          value_parser = |t: &str| bounds::number_in(t, POSITION_TOLERANCE_RANGE_MM.0, POSITION_TOLERANCE_RANGE_MM.1))]
    pub position_tolerance_mm: f64,
    /// An axis's gain changed by more than this (%) has changed.
    #[arg(long, value_name = "PERCENT",
          default_value_t = magcal_core::change_check::CheckOptions::default().gain_tolerance * 100.0,
          value_parser = |t: &str| bounds::number_in(t, GAIN_TOLERANCE_RANGE_PERCENT.0, GAIN_TOLERANCE_RANGE_PERCENT.1))]
    pub gain_tolerance_percent: f64,
    /// An axis turned by more than this (degrees) has changed.
    #[arg(long, value_name = "DEG",
          default_value_t = magcal_core::change_check::CheckOptions::default().axis_tolerance_rad.to_degrees(),
          value_parser = |t: &str| bounds::number_in(t, AXIS_TOLERANCE_RANGE_DEG.0, AXIS_TOLERANCE_RANGE_DEG.1))]
    pub axis_tolerance_deg: f64,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(serde::Serialize)]
struct JsonChange {
    value: f64,
    std: f64,
    verdict: &'static str,
}

#[derive(serde::Serialize)]
struct JsonSensor {
    id: u32,
    checked: bool,
    verdict: &'static str,
    position_change_mm: [f64; 3],
    moved_mm: JsonChange,
    gain_change_percent: [JsonChange; 3],
    axis_change_deg: [JsonChange; 3],
}

#[derive(serde::Serialize)]
struct JsonReport<'a> {
    verdict: &'static str,
    frames: usize,
    frames_used: usize,
    changed: Vec<u32>,
    cannot_tell: Vec<u32>,
    bundle: &'a str,
    sensors: Vec<JsonSensor>,
}

fn change(c: &magcal_core::change_check::Change, scale: f64) -> JsonChange {
    JsonChange {
        value: c.value * scale,
        std: c.std * scale,
        verdict: c.verdict.as_str(),
    }
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    use magcal_core::change_check::{ArrayVerdict, CheckOptions, check_against_bundle};
    let input = crate::cli::input::load(&args.input, args.rig.as_deref())?;
    let bundle = magcal_core::bundle::CalibrationBundle::load(&args.bundle)
        .with_context(|| format!("--bundle {}", args.bundle.display()))?;
    bundle.check_rig(&input.rig, &args.bundle.display().to_string())?;
    let options = CheckOptions {
        position_tolerance_m: args.position_tolerance_mm * 1e-3,
        gain_tolerance: args.gain_tolerance_percent / 100.0,
        axis_tolerance_rad: args.axis_tolerance_deg.to_radians(),
        ..CheckOptions::default()
    };
    let report = check_against_bundle(&input.rig, &bundle, &input.captures, &options)
        .with_context(|| {
            format!(
                "checking {} against {}",
                input.description,
                args.bundle.display()
            )
        })?;
    if args.json {
        let json = JsonReport {
            verdict: match report.verdict {
                ArrayVerdict::StillTracks => "still tracks",
                ArrayVerdict::NeedsRecalibration => "needs recalibration",
                ArrayVerdict::CannotTell => "cannot tell",
            },
            frames: report.frames,
            frames_used: report.frames_used,
            changed: report.changed_ids(),
            cannot_tell: report.cannot_tell_ids(),
            bundle: &args.bundle.to_string_lossy(),
            sensors: report
                .sensors
                .iter()
                .map(|s| JsonSensor {
                    id: s.id,
                    checked: s.checked,
                    verdict: s.verdict.as_str(),
                    position_change_mm: (s.position_change_m * 1e3).into(),
                    moved_mm: change(&s.position, 1e3),
                    gain_change_percent: s.gain.each_ref().map(|c| change(c, 100.0)),
                    axis_change_deg: s
                        .axis
                        .each_ref()
                        .map(|c| change(c, 180.0 / std::f64::consts::PI)),
                })
                .collect(),
        };
        outln!("{}", serde_json::to_string(&json)?)?;
    } else {
        outln!(
            "{} against {}: {}",
            input.description,
            args.bundle.display(),
            report.headline()
        )?;
        outln!(
            "tolerances: moved {} mm, gain {} %, axis {}° (changed beyond them and {} σ)",
            args.position_tolerance_mm,
            args.gain_tolerance_percent,
            args.axis_tolerance_deg,
            options.sigmas
        )?;
        for s in &report.sensors {
            outln!("  {}", s.describe())?;
        }
    }
    Ok(ExitCode::from(match report.verdict {
        ArrayVerdict::StillTracks => 0,
        ArrayVerdict::NeedsRecalibration => EXIT_CHANGED,
        ArrayVerdict::CannotTell => EXIT_CANNOT_TELL,
    }))
}

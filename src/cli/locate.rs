//! `magcal locate`: locate the magnet in every row of a captures CSV or a recording CSV.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

use crate::bundle::CalibrationBundle;
use crate::captures::CaptureSet;
use crate::localization::{Fix, LocateOptions, RawLocator};
use crate::model::ArrayModel;
use crate::physics::MagnetPose;
use crate::protocol::StepKind;
use crate::rig::{AdcChain, Rig};

/// Locate the magnet (position and direction) in every frame of a file. Readings at the rails
/// of the rig's ADC (clipped) are left out of each fix; with a bundle, the default rig's ADC is
/// assumed when the bundle's sensors match it.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("array").required(true).args(["bundle", "rig"])))]
pub struct Args {
    /// A calibration bundle (the calibrated array).
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    /// A rig file, or `default`, to locate with the nominal (uncalibrated) array.
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// A captures CSV (SPEC §10) or a `magcal record` CSV (`seq,t_us,…`).
    #[arg(long)]
    pub frames: PathBuf,
    /// Start each row from the previous fix (for continuous recordings); default cold starts.
    #[arg(long)]
    pub warm: bool,
    /// Output CSV (default: standard output).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub const OUTPUT_HEADER: &str = "x_m,y_m,z_m,hx,hy,hz,residual_rms_counts,converged,sigma_x_m,sigma_y_m,sigma_z_m,sigma_direction_rad";

/// Rows to locate: raw counts per row, and the baseline to subtract if the file has one.
struct FrameRows {
    rows: Vec<Vec<f64>>,
    baseline: Option<Vec<f64>>,
    sensor_count: usize,
}

fn read_frames(path: &Path) -> anyhow::Result<FrameRows> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let origin = path.display().to_string();
    if text.trim_start().starts_with("seq,") {
        return read_recording(&text, &origin);
    }
    let set = CaptureSet::read_csv(text.as_bytes(), &origin)?;
    let baseline = set.baseline_counts();
    let rows = set
        .captures
        .iter()
        .filter(|c| c.kind != StepKind::Baseline)
        .map(|c| c.mean_counts.clone())
        .collect();
    Ok(FrameRows {
        rows,
        baseline,
        sensor_count: set.sensor_count,
    })
}

/// `seq,t_us,c0,c1,…` as written by `magcal record`.
fn read_recording(text: &str, origin: &str) -> anyhow::Result<FrameRows> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        bail!("{origin}: empty file");
    };
    let columns = header.split(',').count();
    if columns < 5 || (columns - 2) % 3 != 0 {
        bail!("{origin}: header: {columns} columns; expected seq,t_us and 3 per sensor");
    }
    let mut rows = Vec::new();
    for (i, line) in lines {
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        if cells.len() != columns {
            bail!(
                "{origin}: row {}: {} cells, the header has {columns} columns",
                i + 1,
                cells.len()
            );
        }
        let mut counts = Vec::with_capacity(columns - 2);
        for (c, cell) in cells[2..].iter().enumerate() {
            let v: f64 = cell.parse().map_err(|_| {
                anyhow::anyhow!(
                    "{origin}: row {}: column {}: `{cell}` is not a number",
                    i + 1,
                    c + 3
                )
            })?;
            if !v.is_finite() {
                bail!(
                    "{origin}: row {}: column {}: `{cell}` is not finite",
                    i + 1,
                    c + 3
                );
            }
            counts.push(v);
        }
        rows.push(counts);
    }
    if rows.is_empty() {
        bail!("{origin}: no frames after the header");
    }
    Ok(FrameRows {
        rows,
        baseline: None,
        sensor_count: (columns - 2) / 3,
    })
}

/// The array to locate with, and the ADC whose rails mark clipped readings (`None` when the
/// bundle's sensors are not the default rig's, so the rails are unknown).
fn load_model(args: &Args) -> anyhow::Result<(ArrayModel, Option<AdcChain>)> {
    if let Some(path) = &args.bundle {
        let bundle = CalibrationBundle::load(path)?;
        let rig = Rig::default_rig();
        let adc = bundle.check_rig(&rig, "").is_ok().then_some(rig.adc);
        Ok((bundle.to_array_model(), adc))
    } else {
        let rig = Rig::load_or_default(args.rig.as_deref())?;
        Ok((ArrayModel::nominal(&rig), Some(rig.adc)))
    }
}

pub fn format_fix(fix: &Fix) -> String {
    let p = &fix.pose;
    format!(
        "{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.4},{},{:.3e},{:.3e},{:.3e},{:.3e}",
        p.position_m.x,
        p.position_m.y,
        p.position_m.z,
        p.direction.x,
        p.direction.y,
        p.direction.z,
        fix.residual_rms_counts,
        fix.converged,
        fix.sigma_position_m.x,
        fix.sigma_position_m.y,
        fix.sigma_position_m.z,
        fix.sigma_direction_rad
    )
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (model, adc) = load_model(&args)?;
    let frames = read_frames(&args.frames)?;
    if frames.sensor_count != model.sensors.len() {
        bail!(
            "{}: {} sensors per row but the array has {}",
            args.frames.display(),
            frames.sensor_count,
            model.sensors.len()
        );
    }
    // The file's own baseline is the better offset: it was taken with this setup.
    let offsets: Vec<f64> = match &frames.baseline {
        Some(b) => b.clone(),
        None => model
            .sensors
            .iter()
            .flat_map(|s| s.offset_counts.iter().copied())
            .collect(),
    };
    let mut locator = RawLocator::new(&model, &LocateOptions::default(), adc)?;
    let mut out: Box<dyn Write> = match &args.out {
        Some(p) => Box::new(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))?,
        )),
        None => Box::new(std::io::stdout().lock()),
    };
    writeln!(out, "{OUTPUT_HEADER}")?;
    let mut previous: Option<MagnetPose> = None;
    let mut converged = 0usize;
    let mut rows_clipped = 0usize;
    for (i, raw) in frames.rows.iter().enumerate() {
        let guess = if args.warm { previous.as_ref() } else { None };
        let located = locator
            .locate(raw, &offsets, guess)
            .with_context(|| format!("{}: row {}", args.frames.display(), i + 1))?;
        if !located.clipped_channels.is_empty() {
            rows_clipped += 1;
        }
        let fix = located.fix;
        if fix.converged {
            converged += 1;
            previous = Some(fix.pose);
        }
        writeln!(out, "{}", format_fix(&fix))?;
    }
    out.flush()?;
    eprintln!(
        "located {} rows ({converged} converged; {rows_clipped} with clipped readings left out); offsets from {}",
        frames.rows.len(),
        if frames.baseline.is_some() {
            "the file's baseline"
        } else {
            "the array model"
        }
    );
    Ok(())
}

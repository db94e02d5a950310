//! `magcal locate`: locate the magnet in every row of a captures CSV or a recording CSV.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

use magcal_core::bundle::CalibrationBundle;
use magcal_core::captures::{CaptureSet, MAX_QUOTED_CHARS};
use magcal_core::localization::{Fix, channel_map_by_id};
use magcal_core::locating_array::LocatingArray;
use magcal_core::physics::MagnetPose;
use magcal_core::protocol::StepKind;
use magcal_core::rig::Rig;
use magcal_core::toml_error::truncate_chars;

/// Locate the magnet (position and direction) in every frame of a file. Readings at the rails
/// of the rig's ADC (clipped) are left out of each fix; with a bundle, the default rig's ADC is
/// assumed when the bundle's sensors match it, and each channel is weighted by the bundle's
/// noise when it has one.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("array").required(true).multiple(true).args(["bundle", "rig"])))]
pub struct Args {
    /// A calibration bundle (the calibrated array).
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    /// A rig file, or `default`, to locate with the nominal (uncalibrated) array; with
    /// `--bundle`, the rig the bundle must match (its ADC marks clipped readings).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// A captures CSV (SPEC §10) or a `magcal record` CSV (`seq,t_us,…`).
    #[arg(long)]
    pub frames: PathBuf,
    /// Start each row from the previous fix (for continuous recordings); default cold starts.
    #[arg(long)]
    pub warm: bool,
    /// Write every number in full (the shortest decimal that reads back as the same double)
    /// instead of rounded to micrometres: for comparing with another program's fixes.
    #[arg(long)]
    pub exact: bool,
    /// Output CSV (default, or `-`: standard output).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub const OUTPUT_HEADER: &str = "x_m,y_m,z_m,hx,hy,hz,residual_rms_counts,converged,sigma_x_m,sigma_y_m,sigma_z_m,sigma_direction_rad";

/// Rows to locate: raw counts per row (in the file's sensor order, sensor 1 first) or why the
/// row cannot be used, each with its line in the file, and the baseline to subtract if the
/// file has one.
struct FrameRows {
    rows: Vec<FrameRow>,
    baseline: Option<Vec<f64>>,
    /// The file has more than one baseline: each row's offsets are interpolated between them.
    drifting: bool,
    sensor_count: usize,
    /// Baseline rows that could not be read (the reason names the line).
    bad_baselines: Vec<String>,
}

struct FrameRow {
    /// 1-based line number in the file.
    line: usize,
    counts: Result<Vec<f64>, String>,
    /// The row's offsets from the file's baselines around it in time (`magcal_core::drift`),
    /// in the file's sensor order; `None`: the file-wide ones.
    offsets: Option<Vec<f64>>,
}

fn read_frames(path: &Path) -> anyhow::Result<FrameRows> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let origin = path.display().to_string();
    if text.trim_start().starts_with("seq,") {
        return read_recording(&text, &origin);
    }
    let csv = CaptureSet::read_csv_rows(text.as_bytes(), &origin)?;
    // Every readable row, in file order: the drift between baselines is interpolated over them.
    let mut readable = CaptureSet {
        sensor_count: csv.sensor_count,
        captures: Vec::new(),
    };
    let mut rows = Vec::new();
    // Per row, its index in `readable` (for its offsets).
    let mut readable_index = Vec::new();
    let mut bad_baselines = Vec::new();
    for row in csv.rows {
        match (row.kind, row.capture) {
            (_, Ok(c)) if c.kind == StepKind::Baseline => readable.captures.push(c),
            (_, Ok(c)) => {
                readable_index.push(Some(readable.captures.len()));
                rows.push(FrameRow {
                    line: row.line,
                    counts: Ok(c.mean_counts.clone()),
                    offsets: None,
                });
                readable.captures.push(c);
            }
            (Some(StepKind::Baseline), Err(e)) => bad_baselines.push(e.to_string()),
            (_, Err(e)) => {
                readable_index.push(None);
                rows.push(FrameRow {
                    line: row.line,
                    counts: Err(e.to_string()),
                    offsets: None,
                });
            }
        }
    }
    if rows.is_empty() {
        bail!("{origin}: no rows to locate (only baselines, or nothing after the header)");
    }
    let track = magcal_core::drift::OffsetTrack::from_captures(&readable)
        .filter(|t| t.baseline_count() > 1);
    if let Some(track) = &track {
        for (row, index) in rows.iter_mut().zip(&readable_index) {
            row.offsets = index.map(|i| track.offsets_for_capture(i));
        }
    }
    Ok(FrameRows {
        rows,
        baseline: readable.baseline_counts(),
        drifting: track.is_some(),
        sensor_count: csv.sensor_count,
        bad_baselines,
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
    let quote = |cell: &str| truncate_chars(cell, MAX_QUOTED_CHARS);
    let parse_row = |line: &str| -> Result<Vec<f64>, String> {
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        if cells.len() != columns {
            return Err(format!(
                "{} cells, the header has {columns} columns",
                cells.len()
            ));
        }
        let mut counts = Vec::with_capacity(columns - 2);
        for (c, cell) in cells[2..].iter().enumerate() {
            let v: f64 = cell
                .parse()
                .map_err(|_| format!("column {}: `{}` is not a number", c + 3, quote(cell)))?;
            if !v.is_finite() {
                return Err(format!("column {}: `{}` is not finite", c + 3, quote(cell)));
            }
            counts.push(v);
        }
        Ok(counts)
    };
    let rows: Vec<FrameRow> = lines
        .map(|(i, line)| FrameRow {
            line: i + 1,
            counts: parse_row(line).map_err(|m| format!("{origin}: line {}: {m}", i + 1)),
            offsets: None,
        })
        .collect();
    if rows.is_empty() {
        bail!("{origin}: no frames after the header");
    }
    Ok(FrameRows {
        rows,
        baseline: None,
        drifting: false,
        sensor_count: (columns - 2) / 3,
        bad_baselines: Vec::new(),
    })
}

/// The array of `--bundle` and/or `--rig` ([`magcal_core::locating_array::LocatingArray`],
/// the rule the Python package follows too): a bundle is checked against the rig it is used
/// with (`--rig`, or the built-in rig when the bundle names it) and refused, naming the ids,
/// when its sensors are not that rig's.
pub fn load_array(bundle: Option<&Path>, rig: Option<&Path>) -> anyhow::Result<LocatingArray> {
    match (bundle, rig) {
        (Some(path), rig) => {
            let bundle = CalibrationBundle::load(path)?;
            let rig = rig.map(|r| Rig::load_or_default(Some(r))).transpose()?;
            Ok(LocatingArray::from_bundle(
                &bundle,
                rig.as_ref(),
                &path.display().to_string(),
            )?)
        }
        (None, rig) => Ok(LocatingArray::nominal(&Rig::load_or_default(rig)?)),
    }
}

/// One output row and its newline, written straight into `out` (no String per row); `exact`
/// writes each number in full ([`Args::exact`]).
pub fn write_fix(out: &mut dyn Write, fix: &Fix, exact: bool) -> std::io::Result<()> {
    let p = &fix.pose;
    if exact {
        return writeln!(
            out,
            "{},{},{},{},{},{},{},{},{},{},{},{}",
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
        );
    }
    writeln!(
        out,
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

/// The output row for a row that could not be used: no numbers, `converged = false`.
pub const UNUSABLE_ROW: &str = ",,,,,,,false,,,,";

/// At most this many unusable rows are described on stderr (the rest are counted).
const MAX_ROW_MESSAGES: usize = 20;

pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(out) = &args.out {
        let mut inputs: Vec<(&std::path::Path, &str)> = vec![(args.frames.as_path(), "--frames")];
        for (p, what) in [(&args.bundle, "--bundle"), (&args.rig, "--rig")] {
            if let Some(p) = p {
                inputs.push((p.as_path(), what));
            }
        }
        magcal_core::atomic_file::refuse_overwriting_inputs(out, &inputs)?;
    }
    let array = load_array(args.bundle.as_deref(), args.rig.as_deref())?;
    let model = &array.model;
    let frames = read_frames(&args.frames)?;
    let file = args.frames.display().to_string();
    // Sensor NN of the file (column sNN, or the NNth sensor of a recording) goes to the
    // array's sensor with id NN, wherever it is in the array's list.
    let map = channel_map_by_id(model, frames.sensor_count).with_context(|| file.clone())?;
    let reorder = |counts: &[f64]| -> Vec<f64> { map.iter().map(|&c| counts[c]).collect() };
    // A row's counts and offsets in the array's order, rewritten row after row (no allocation
    // per row).
    let reorder_into = |counts: &[f64], out: &mut Vec<f64>| {
        out.clear();
        out.extend(map.iter().map(|&c| counts[c]));
    };
    let (mut row_counts, mut row_offsets) = (Vec::new(), Vec::new());
    for b in &frames.bad_baselines {
        eprintln!("magcal: warning: {b}; baseline row left out");
    }
    // The file's own baseline is the better offset: it was taken with this setup.
    let offsets: Vec<f64> = match &frames.baseline {
        Some(b) => reorder(b),
        None => array.offsets_counts(),
    };
    let mut locator = array.locator()?;
    // `--out` is written whole at the end through the atomic path (a few kB per hundred rows):
    // a failure leaves the previous file, never half of one.
    let mut buffer: Vec<u8> = Vec::new();
    let mut stdout = std::io::stdout().lock();
    let file_out = args
        .out
        .as_deref()
        .filter(|p| !crate::cli::output::is_stdout(p));
    let out: &mut dyn Write = match file_out {
        Some(_) => &mut buffer,
        None => &mut stdout,
    };
    writeln!(out, "{OUTPUT_HEADER}")?;
    let mut previous: Option<MagnetPose> = None;
    let mut converged = 0usize;
    let mut rows_clipped = 0usize;
    let mut unusable = 0usize;
    for row in &frames.rows {
        let located = row.counts.as_ref().map_err(Clone::clone).and_then(|raw| {
            let guess = if args.warm { previous.as_ref() } else { None };
            reorder_into(raw, &mut row_counts);
            let offsets = match row.offsets.as_deref() {
                Some(o) => {
                    reorder_into(o, &mut row_offsets);
                    &row_offsets
                }
                None => &offsets,
            };
            locator
                .locate(&row_counts, offsets, guess)
                .map_err(|e| format!("{file}: line {}: {e}", row.line))
        });
        let located = match located {
            Ok(l) => l,
            Err(reason) => {
                unusable += 1;
                if unusable <= MAX_ROW_MESSAGES {
                    eprintln!("magcal: {reason}; written as not converged");
                }
                writeln!(out, "{UNUSABLE_ROW}")?;
                continue;
            }
        };
        if !located.clipped_channels.is_empty() {
            rows_clipped += 1;
        }
        let fix = located.fix;
        if fix.converged {
            converged += 1;
            previous = Some(fix.pose);
        }
        write_fix(out, &fix, args.exact)?;
    }
    out.flush()?;
    if unusable > MAX_ROW_MESSAGES {
        eprintln!(
            "magcal: … and {} more unusable rows",
            unusable - MAX_ROW_MESSAGES
        );
    }
    eprintln!(
        "located {} rows ({converged} converged; {rows_clipped} with clipped readings left out; \
         {unusable} unusable); offsets from {}",
        frames.rows.len(),
        if frames.drifting {
            "the file's baselines, interpolated in time between them"
        } else if frames.baseline.is_some() {
            "the file's baseline"
        } else {
            "the array model"
        }
    );
    if unusable == frames.rows.len() {
        bail!("{file}: no row could be located ({unusable} unusable rows); nothing written");
    }
    if let Some(path) = file_out {
        magcal_core::atomic_file::write_atomic(path, &buffer)?;
    }
    Ok(())
}

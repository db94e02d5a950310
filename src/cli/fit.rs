//! `magcal fit`: calibrate the array from a session or a captures CSV and write a bundle.

use crate::cli::output::{self, outln};
use std::io::Write;
use std::ops::ControlFlow;
use std::path::PathBuf;

use anyhow::Context;

use crate::cli::input;
use magcal_core::calibration::{
    self, CalibrationInput, FitOptions, FitProgress, Method, RobustLoss,
};
use magcal_core::session::BundleOut;

/// Fit every sensor's position, gains and axes; write the calibration bundle.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A session folder or a captures CSV (SPEC §10) written by another tool.
    pub input: PathBuf,
    /// Rig file for a CSV input (default: the built-in wearable-32; a session uses its own).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Calibration method: bundle (default: sensors and the magnet poses together, robust),
    /// joint (per sensor, poses taken as placed) or paper (the paper's alternating scheme).
    #[arg(long, value_enum, default_value_t = MethodArg::Bundle)]
    pub method: MethodArg,
    /// Iterations of the paper's alternating scheme (1 to 100000).
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..=MAX_ITERATIONS))]
    pub iterations: u32,
    /// Bundle method: robust loss.
    #[arg(long, value_enum, default_value_t = LossArg::Huber)]
    pub loss: LossArg,
    /// Bundle method: the fixture's placement tolerance of the magnet's position (1 σ per
    /// axis, mm; more than 0, at most 100). By default it is estimated from the poses; giving
    /// this (or --prior-angle-deg) sets the prior instead (the other at its default, 0.5).
    #[arg(long, value_parser = prior_position_mm)]
    pub prior_position_mm: Option<f64>,
    /// Bundle method: the fixture's placement tolerance of the magnet's direction (1 σ,
    /// degrees; more than 0, at most 90). Estimated from the poses unless given.
    #[arg(long, value_parser = prior_angle_deg)]
    pub prior_angle_deg: Option<f64>,
    /// Bundle method: also estimate the magnet's moment (see the calibration docs).
    #[arg(long)]
    pub estimate_moment: bool,
    /// A session's fit applies the operator's exclusions (`exclusions.toml`, set in the
    /// Health screen); this fits everything instead.
    #[arg(long)]
    pub ignore_exclusions: bool,
    /// Where each capture's offsets come from: auto (the baselines when there are some, else
    /// estimated with the sensors), baselines (refused without one), or estimate (with the
    /// sensors even when there are baselines; a CSV's `run` column gives each run a uniform
    /// background of its own). The paper's method needs baselines.
    #[arg(long, value_enum, default_value_t = OffsetsArg::Auto)]
    pub offsets: OffsetsArg,
    /// Bundle method: how the magnet's magnetisation sits in its holder: shared (one tilt for
    /// every mount, the default) or per-orientation (a tilt per nominal direction of the
    /// poses, for a fixture whose mounts differ; SPEC §6.1.2).
    #[arg(long, value_enum, default_value_t = HolderArg::Shared)]
    pub holder: HolderArg,
    /// Where to write the bundle (TOML; `-` for standard output, the summary then goes to
    /// stderr). A session also keeps the fit in its `fits/` folder and makes it the active
    /// one unless it is worse than the active fit on the same input (SPEC §13.1).
    #[arg(long)]
    pub out: PathBuf,
    /// A session's fit becomes its active fit even when it is worse than the active one on
    /// the same input (by default it is then kept, not made active; SPEC §13.1).
    #[arg(long)]
    pub make_active: bool,
    /// A freehand session's frame (SPEC §6.2): nominal (the rig's layout), anchors (its `pose`
    /// rows, placed on the platform) or bundle:PATH (that bundle's sensors held). Default:
    /// anchors when the recording has at least 3, else nominal. Only for freehand sessions.
    #[arg(long, value_parser = frame_arg)]
    pub frame: Option<FrameArg>,
}

/// `--frame`.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameArg {
    Nominal,
    Anchors,
    Bundle(PathBuf),
}

fn frame_arg(text: &str) -> Result<FrameArg, String> {
    match text {
        "nominal" => Ok(FrameArg::Nominal),
        "anchors" => Ok(FrameArg::Anchors),
        _ => match text.strip_prefix("bundle:") {
            Some(path) if !path.is_empty() => Ok(FrameArg::Bundle(PathBuf::from(path))),
            _ => Err("expected nominal, anchors or bundle:PATH".into()),
        },
    }
}

/// Most iterations `--iterations` accepts (the core's limit).
pub const MAX_ITERATIONS: i64 = calibration::MAX_ITERATIONS as i64;

/// `--method`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodArg {
    Bundle,
    Joint,
    Paper,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Method {
        match m {
            MethodArg::Bundle => Method::Bundle,
            MethodArg::Joint => Method::Joint,
            MethodArg::Paper => Method::Paper,
        }
    }
}

/// `--offsets`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OffsetsArg {
    Auto,
    Baselines,
    Estimate,
}

impl From<OffsetsArg> for calibration::OffsetsMode {
    fn from(o: OffsetsArg) -> calibration::OffsetsMode {
        match o {
            OffsetsArg::Auto => calibration::OffsetsMode::Auto,
            OffsetsArg::Baselines => calibration::OffsetsMode::Baselines,
            OffsetsArg::Estimate => calibration::OffsetsMode::Estimate,
        }
    }
}

/// `--holder`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum HolderArg {
    Shared,
    PerOrientation,
}

/// `--loss`: the bundle method's robust loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LossArg {
    /// Huber, k = 1.345 (the default).
    Huber,
    /// Cauchy, c = 2.385.
    Cauchy,
    /// Plain least squares.
    Squared,
}

impl From<LossArg> for RobustLoss {
    fn from(l: LossArg) -> RobustLoss {
        match l {
            LossArg::Huber => RobustLoss::Huber { k: 1.345 },
            LossArg::Cauchy => RobustLoss::Cauchy { c: 2.385 },
            LossArg::Squared => RobustLoss::Squared,
        }
    }
}

fn prior_position_mm(text: &str) -> Result<f64, String> {
    super::bounds::positive_up_to(text, 100.0)
}

fn prior_angle_deg(text: &str) -> Result<f64, String> {
    super::bounds::positive_up_to(text, 90.0)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let method = Method::from(args.method);
    let loss = RobustLoss::from(args.loss);
    // The bundle never replaces an input (`--out s1/captures.csv`, the rig file).
    let mut inputs: Vec<(&std::path::Path, &str)> = vec![(args.input.as_path(), "the input")];
    if let Some(rig) = &args.rig {
        inputs.push((rig.as_path(), "the --rig file"));
    }
    magcal_core::atomic_file::refuse_overwriting_inputs(&args.out, &inputs)?;
    let mut input = input::load(&args.input, args.rig.as_deref())?;
    let freehand = input
        .session
        .as_ref()
        .is_some_and(|s| s.protocol.is_freehand());
    if freehand {
        return run_freehand(&args, input);
    }
    if args.frame.is_some() {
        anyhow::bail!(
            "--frame is for freehand sessions; {} has its poses from the platform",
            input.description
        );
    }
    // A session keeps the fit: if a window holds the session, say so now rather than after the
    // fit (the lock is taken again, briefly, around the writes at the end).
    let keeps_fit = input.session.is_some() && args.rig.is_none();
    let mut out_place = BundleOut::Elsewhere;
    if let Some(session) = input.session.as_mut().filter(|_| keeps_fit) {
        out_place = bundle_out(session, &args.out)?;
        lock_session(session)?;
        session.release_lock();
    }
    // A session's fit input is the session's rule (its effective captures and the operator's
    // exclusions), the same as the workbench's; a CSV has no exclusions.
    let fit_input = match &input.session {
        Some(session) if args.rig.is_none() => {
            input::check_session_files(session, args.ignore_exclusions)?;
            let fit_input = session
                .fit_input_with(!args.ignore_exclusions, args.offsets.into())
                .with_context(|| format!("preparing the fit of {}", input.description))?;
            if let Some(line) = fit_input.describe_applied() {
                say_exclusions_applied(session, &line);
            }
            fit_input
        }
        _ => {
            if let Some(session) = &input.session {
                // Another rig: no exclusions, but the journal must still match the protocol.
                session.check_fit_files(false)?;
            }
            let mut calibration_input = CalibrationInput::from_captures_with(
                &input.rig,
                &input.captures,
                args.offsets.into(),
            )
            .with_context(|| format!("preparing the fit of {}", input.description))?;
            // A CSV may mark its runs (SPEC §10); they matter when the offsets are estimated.
            if input.session.is_none() && calibration_input.offsets.estimate.is_some() {
                let file = std::fs::File::open(&args.input)
                    .with_context(|| format!("reading {}", args.input.display()))?;
                let origin = args.input.display().to_string();
                if let Some(runs) =
                    magcal_core::captures::read_run_column(std::io::BufReader::new(file), &origin)?
                {
                    calibration_input
                        .set_runs(&input.captures, &runs)
                        .with_context(|| format!("the run column of {origin}"))?;
                }
            }
            magcal_core::session::FitInput {
                input: calibration_input,
                // Moved, not copied: a large file is held once.
                captures: std::mem::take(&mut input.captures),
                applied: Default::default(),
            }
        }
    };
    let calibration_input = &fit_input.input;
    let mut options = FitOptions::with_method(method);
    options.iterations = args.iterations as usize;
    options.bundle.loss = loss;
    if args.prior_position_mm.is_some() || args.prior_angle_deg.is_some() {
        // The operator knows the fixture: an override, not a starting point.
        options.bundle.estimate_placement = false;
    }
    if let Some(mm) = args.prior_position_mm {
        options.bundle.prior_position_m = mm * 1e-3;
    }
    if let Some(deg) = args.prior_angle_deg {
        options.bundle.prior_angle_rad = deg.to_radians();
    }
    options.bundle.estimate_moment = args.estimate_moment;
    options.bundle.per_orientation_axis = args.holder == HolderArg::PerOrientation;
    let mut stderr = std::io::stderr();
    let mut last_percent = usize::MAX;
    let mut report = |p: &FitProgress| {
        let percent = (p.fraction() * 100.0).round() as usize;
        if percent / 5 != last_percent / 5 || p.iteration == p.total {
            last_percent = percent;
            let _ = write!(
                stderr,
                "\r{}: {:>3}% ({}/{}), rms {:.3} counts   ",
                p.method, percent, p.iteration, p.total, p.rms_counts
            );
        }
        ControlFlow::Continue(())
    };
    let result = calibration::calibrate(calibration_input, &options, &mut report)
        .with_context(|| format!("fitting {}", input.description))?;
    eprintln!();
    let bundle = fit_input
        .bundle(&result)
        .with_context(|| format!("fitting {}: no bundle written", input.description))?;
    // One writer at a time: --out (which may be inside the session) and the session's fits/
    // are written under the session's lock.
    if let Some(session) = input.session.as_mut().filter(|_| keeps_fit) {
        lock_session(session)?;
    }
    // With `--out -` the bundle is standard output and the summary goes to stderr.
    let summary = output::Printer::beside(&args.out);
    if out_place == BundleOut::Elsewhere {
        write_bundle(&args.out, &bundle)?;
    }
    let saved = match input.session.as_mut() {
        Some(session) if keeps_fit => {
            let before = session.warnings.len();
            let activation = if args.make_active {
                magcal_core::fit_choice::Activation::Operator
            } else {
                magcal_core::fit_choice::Activation::ByRule
            };
            let saved = session
                .save_fit_chosen(&bundle, "magcal fit", activation)
                .with_context(|| format!("keeping the fit in {}", input.description))?;
            // Its curves beside the bundle, as the workbench keeps them (SPEC §13.1).
            session
                .save_fit_history(saved.0.id, &result.history)
                .with_context(|| format!("keeping the fit's history in {}", input.description))?;
            if out_place == BundleOut::InSessionFolder {
                write_bundle(&args.out, &bundle)?;
            }
            session.release_lock();
            for w in &session.warnings[before..] {
                eprintln!("magcal: warning: {w}");
            }
            Some(saved)
        }
        _ => None,
    };

    let fitted: Vec<_> = result.sensors.iter().filter(|s| s.fitted).collect();
    let worst = fitted
        .iter()
        .max_by(|a, b| a.residual_rms_counts.total_cmp(&b.residual_rms_counts));
    let shifts_mm: Vec<f64> = result
        .sensors
        .iter()
        .zip(&input.rig.sensors)
        .filter(|(s, _)| s.fitted)
        .map(|(s, n)| (s.position_m - n.position_m).norm() * 1e3)
        .collect();
    let nominal_k = input.rig.readout.counts_per_tesla();
    let (k_min, k_max) = fitted
        .iter()
        .flat_map(|s| s.k.iter())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &k| {
            (lo.min(k / nominal_k), hi.max(k / nominal_k))
        });
    outln!(summary; "input       {}", input.description)?;
    outln!(summary;
        "method      {} ({} poses, {} sensors fitted of {})",
        result.method,
        calibration_input.used_pose_indices().len(),
        fitted.len(),
        result.sensors.len()
    )?;
    if !result.magnet.is_dipole() {
        outln!(summary; "magnet      {} (the rig's; its exact field)", result.magnet.describe())?;
    }
    // In the rig's unit: µT for a link that sends µT (SPEC §11.1).
    let unit = magcal_core::display_unit::DisplayUnit::of_rig(&input.rig);
    outln!(summary;
        "misfit      {} rms overall (the solver's at its solution; `magcal health` shows the residual)",
        unit.format(result.rms_counts(), 3)
    )?;
    if let Some(w) = worst {
        outln!(summary;
            "worst       sensor {} at {} rms",
            w.id, unit.format(w.residual_rms_counts, 3)
        )?;
    }
    if !shifts_mm.is_empty() {
        let mean = shifts_mm.iter().sum::<f64>() / shifts_mm.len() as f64;
        let max = shifts_mm.iter().cloned().fold(0.0, f64::max);
        outln!(summary; "positions   moved {mean:.2} mm on average from nominal, {max:.2} mm at most")?;
        outln!(summary;
            "gains       k from {:.1} % to {:.1} % of nominal",
            k_min * 100.0,
            k_max * 100.0
        )?;
    }
    for line in result.robustness_lines() {
        outln!(summary; "robust      {line}")?;
    }

    if let Some(drift) = &calibration_input.drift {
        outln!(summary; "drift       {}", drift.describe(&input.rig.sensor_ids()))?;
    }
    outln!(summary; "bundle      {}", output::describe(&args.out))?;
    if let (Some((record, choice)), Some(session)) = (saved, &input.session) {
        outln!(summary; "{}", kept_line(session, &record, &choice))?;
    }
    Ok(())
}

/// "session     kept as fit 3 in …/fits/fit-003-bundle.toml (active: …)": where a fit was
/// kept and whether it became the active one (every `magcal fit` path says it so).
fn kept_line(
    session: &magcal_core::session::Session,
    record: &magcal_core::fit_history::FitRecord,
    choice: &magcal_core::fit_choice::Choice,
) -> String {
    let status = match choice {
        magcal_core::fit_choice::Choice::Active { why } => format!("active: {why}"),
        magcal_core::fit_choice::Choice::Kept { reason } => {
            format!("{reason}; --make-active makes it the active fit")
        }
    };
    format!(
        "session     kept as fit {} in {} ({status})",
        record.id,
        session.dir().join(&record.file).display()
    )
}

/// `magcal fit` of a freehand session (SPEC §6.2): the poses estimated with the sensors, the
/// frame fixed as `--frame` says; the bundle kept in the session's fits like any fit.
fn run_freehand(args: &Args, mut input: input::Input) -> anyhow::Result<()> {
    use magcal_core::calibration::freehand::{self, FrameChoice};
    if args.rig.is_some() {
        anyhow::bail!("--rig: a freehand session is fitted with its own rig");
    }
    let Some(session) = input.session.as_mut() else {
        anyhow::bail!("{}: a freehand fit needs a session", input.description);
    };
    input::check_session_files(session, args.ignore_exclusions)?;
    let out_place = bundle_out(session, &args.out)?;
    lock_session(session)?;
    session.release_lock();
    let captures = session.effective_captures();
    let frame = match &args.frame {
        None => freehand::default_frame(&captures),
        Some(FrameArg::Nominal) => FrameChoice::NominalLayout,
        Some(FrameArg::Anchors) => FrameChoice::Anchors,
        Some(FrameArg::Bundle(path)) => {
            let held = magcal_core::bundle::CalibrationBundle::load(path)?;
            held.check_rig(&session.rig, &path.display().to_string())?;
            FrameChoice::HeldSensors {
                positions_m: held.sensors.iter().map(|s| s.position_m).collect(),
                name: path.display().to_string(),
            }
        }
    };
    // The session's rule, the workbench's too: its exclusions applied unless told not to.
    let options = session
        .freehand_options(frame, !args.ignore_exclusions)
        .with_context(|| format!("preparing the fit of {}", input.description))?;
    if let Some(line) = options.exclusions.describe_applied(&session.rig) {
        say_exclusions_applied(session, &line);
    }
    eprintln!(
        "magcal: freehand fit of {}: locating the frames, then the bundle adjustment",
        input.description
    );
    let fit = freehand::calibrate_freehand(&session.rig, &captures, &options)
        .with_context(|| format!("fitting {}", input.description))?;
    let bundle =
        magcal_core::bundle::CalibrationBundle::from_freehand_fit(&fit, &session.rig, &captures)
            .with_context(|| format!("fitting {}: no bundle written", input.description))?;
    lock_session(session)?;
    let summary = output::Printer::beside(&args.out);
    if out_place == BundleOut::Elsewhere {
        write_bundle(&args.out, &bundle)?;
    }
    let activation = if args.make_active {
        magcal_core::fit_choice::Activation::Operator
    } else {
        magcal_core::fit_choice::Activation::ByRule
    };
    let before = session.warnings.len();
    let (record, choice) = session
        .save_fit_chosen(&bundle, "magcal fit", activation)
        .with_context(|| format!("keeping the fit in {}", input.description))?;
    session
        .save_fit_history(record.id, &fit.result.history)
        .with_context(|| format!("keeping the fit's history in {}", input.description))?;
    if out_place == BundleOut::InSessionFolder {
        write_bundle(&args.out, &bundle)?;
    }
    session.release_lock();
    for w in &session.warnings[before..] {
        eprintln!("magcal: warning: {w}");
    }
    let unit = magcal_core::display_unit::DisplayUnit::of_rig(&session.rig);
    let fitted = fit.result.sensors.iter().filter(|s| s.fitted).count();
    outln!(summary; "input       {}", input.description)?;
    outln!(summary;
        "method      freehand ({}, poses estimated; {fitted} sensors fitted of {})",
        fit.result.method,
        fit.result.sensors.len()
    )?;
    outln!(summary;
        "misfit      {} rms overall (the solver's at its solution)",
        unit.format(fit.result.rms_counts(), 3)
    )?;
    for line in fit.summary_lines() {
        let (head, rest) = line.split_once(": ").unwrap_or(("", line.as_str()));
        outln!(summary; "{head:<11} {rest}")?;
    }
    for line in fit.sensor_uncertainty_lines() {
        outln!(summary; "            {line}")?;
    }
    outln!(summary; "bundle      {}", output::describe(&args.out))?;
    outln!(summary; "{}", kept_line(session, &record, &choice))?;
    Ok(())
}

/// Where `--out` sits for the session's fits (the session's rule, `Session::bundle_out`);
/// standard output is elsewhere.
fn bundle_out(
    session: &magcal_core::session::Session,
    out: &std::path::Path,
) -> anyhow::Result<BundleOut> {
    if output::is_stdout(out) {
        return Ok(BundleOut::Elsewhere);
    }
    Ok(session.bundle_out(out)?)
}

/// Writes the bundle to `--out` (standard output for `-`), whole.
fn write_bundle(
    out: &std::path::Path,
    bundle: &magcal_core::bundle::CalibrationBundle,
) -> anyhow::Result<()> {
    if output::is_stdout(out) {
        bundle.validate("the bundle")?;
        output::write_whole(out, bundle.to_toml_string().as_bytes())?;
    } else {
        bundle.save(out)?;
    }
    Ok(())
}

/// Takes the session's lock for a write, saying on stderr when a brief holder makes it wait.
fn lock_session(session: &mut magcal_core::session::Session) -> anyhow::Result<()> {
    let dir = session.dir().to_path_buf();
    session
        .take_lock(
            &magcal_core::session_lock::this_program(),
            magcal_core::session_lock::Hold::Write,
            &mut |holder| {
                let who = holder.map_or_else(|| "another process".to_string(), |h| h.describe());
                eprintln!(
                    "magcal: waiting for {} (held by {who})",
                    dir.join(magcal_core::session_lock::LOCK_FILE).display()
                );
            },
        )
        .with_context(|| format!("cannot keep the fit in session {}", dir.display()))
}

/// The operator's exclusions a fit applies, said on stderr with the file they come from.
fn say_exclusions_applied(session: &magcal_core::session::Session, line: &str) {
    eprintln!(
        "magcal: {line} (from {}; --ignore-exclusions to fit everything)",
        session
            .dir()
            .join(magcal_core::session::EXCLUSIONS_FILE)
            .display()
    );
}

//! `magcal report`: the calibration report as one self-contained HTML file.

use crate::cli::output::{self, outln};
use std::ops::ControlFlow;
use std::path::PathBuf;

use anyhow::{Context, bail};

use magcal_core::atomic_file;
use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::{self, FitOptions, Method};
use magcal_core::session::Session;
use magcal_report::{self as report, ReportOptions};

/// Write the calibration report (tables and SVG figures in one HTML file, printable to PDF).
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The session folder. It is read, never written.
    pub session: PathBuf,
    /// The calibration bundle to report on (default: the session's active fit).
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    /// Where to write the report (HTML; `-` for standard output, the summary then goes to
    /// stderr).
    #[arg(long)]
    pub out: PathBuf,
    /// Skip the leave-one-height-out cross-validation (it refits once per height).
    #[arg(long)]
    pub no_cross_validation: bool,
    /// Skip the Cramér–Rao map of the working volume.
    #[arg(long)]
    pub no_cramer_rao: bool,
    /// Grid spacing of the Cramér–Rao map, metres.
    #[arg(long, default_value_t = 0.03)]
    pub map_spacing_m: f64,
    /// Draw the convergence: bundles do not keep the fit's iteration history, so refit the
    /// session's fit input with the bundle's method (default settings) to record it.
    #[arg(long)]
    pub convergence: bool,
    /// The report applies the session's exclusions (`exclusions.toml`); this leaves them out
    /// (and goes on when that file is damaged).
    #[arg(long)]
    pub ignore_exclusions: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if !Session::is_session_dir(&args.session) {
        bail!(
            "{}: not a session folder (no {})",
            args.session.display(),
            magcal_core::session::SESSION_FILE
        );
    }
    let session = Session::open(&args.session)
        .with_context(|| format!("opening session {}", args.session.display()))?;
    for w in &session.warnings {
        eprintln!("magcal: warning: {w}");
    }
    super::input::check_session_files(&session, args.ignore_exclusions)?;
    let (bundle, bundle_path): (CalibrationBundle, PathBuf) = match &args.bundle {
        Some(path) => (CalibrationBundle::load(path)?, path.clone()),
        None => match session
            .active_fit()
            .with_context(|| format!("reading the fits of {}", args.session.display()))?
        {
            Some((record, bundle)) => (bundle, session.dir().join(&record.file)),
            None => bail!(
                "{}: the session has no fit yet; run `magcal fit {} --out BUNDLE` first or pass --bundle",
                args.session.display(),
                args.session.display()
            ),
        },
    };
    atomic_file::refuse_overwriting_inputs(
        &args.out,
        &[
            (args.session.as_path(), "the session"),
            (bundle_path.as_path(), "the bundle"),
        ],
    )?;
    if !(args.map_spacing_m.is_finite() && args.map_spacing_m >= 0.005) {
        bail!(
            "--map-spacing-m must be at least 0.005, got {}",
            args.map_spacing_m
        );
    }

    // Named as a kept fit only when it is that fit's file byte for byte.
    let bytes =
        std::fs::read(&bundle_path).map_err(|error| magcal_core::bundle::BundleError::Read {
            path: bundle_path.clone(),
            error,
        })?;
    let label = report::bundle_label(&session, &bundle, Some((&bundle_path, &bytes)));
    let mut options = ReportOptions {
        apply_exclusions: !args.ignore_exclusions,
        cross_validation: !args.no_cross_validation,
        cramer_rao: !args.no_cramer_rao,
        map_spacing_m: args.map_spacing_m,
        ..ReportOptions::default()
    };
    if args.convergence {
        let Some(method) = Method::parse(&bundle.method) else {
            bail!(
                "--convergence: the bundle's method `{}` is unknown",
                bundle.method
            );
        };
        let fit_input = session
            .fit_input(!args.ignore_exclusions)
            .with_context(|| format!("preparing the refit of {}", args.session.display()))?;
        let fit = FitOptions::with_method(method);
        let result =
            calibration::calibrate(&fit_input.input, &fit, &mut |_| ControlFlow::Continue(()))
                .with_context(|| {
                    format!("refitting {} for the convergence", args.session.display())
                })?;
        let same_input = fit_input.input.digest_hex() == bundle.input_digest;
        options.history_note = format!(
            "Recorded for this report by a refit of the session's fit input with the bundle's method ({method}, default settings){}.",
            if same_input {
                "; the input is the bundle's"
            } else {
                "; the session's captures or exclusions changed since the bundle was made, so the refit may differ from it"
            }
        );
        options.history = result.history;
    }

    let started = std::time::Instant::now();
    let never = || false;
    let summary = report::write_html_labelled(
        &session,
        &bundle,
        &label,
        &options,
        &args.out,
        &never,
        &output::write_whole,
    )?
    .context("the report was cancelled")?;
    for note in &summary.notes {
        eprintln!("magcal: note: {note}");
    }
    outln!(
        output::Printer::beside(&args.out);
        "wrote {} ({} bytes, {:.1} s)",
        output::describe(&summary.path),
        summary.bytes,
        started.elapsed().as_secs_f64()
    )?;
    Ok(())
}

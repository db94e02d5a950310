//! `magcal evaluate`: the paper's before/after table, cross-validation and the Cramér–Rao map.

use crate::cli::output::{out, outln};
use std::ops::ControlFlow;
use std::path::PathBuf;

use anyhow::Context;

use crate::cli::input;
use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::{FitOptions, Method};
use magcal_core::evaluation::{self, EvaluateOptions};
use magcal_core::model::ArrayModel;

/// Localization error before (nominal rig) and after (bundle) calibration.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The calibration bundle to evaluate.
    #[arg(long)]
    pub bundle: PathBuf,
    /// A session folder or a captures CSV: its `test` rows (held out) and its calibration
    /// `pose` rows are evaluated separately.
    pub input: PathBuf,
    /// Rig file for a CSV input (default: the built-in wearable-32; a session uses its own).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Skip the leave-one-height-out cross-validation (it refits once per height).
    #[arg(long)]
    pub no_cross_validation: bool,
    /// Skip the Cramér–Rao map of the working volume.
    #[arg(long)]
    pub no_cramer_rao: bool,
    /// Grid spacing of the Cramér–Rao map, metres (0.01 to 0.1).
    #[arg(long, default_value_t = 0.03, value_parser = map_spacing_m)]
    pub map_spacing_m: f64,
    /// A session's evaluation leaves the operator's exclusions (`exclusions.toml`) out of
    /// localization; this uses every channel instead (and goes on when that file is damaged).
    #[arg(long)]
    pub ignore_exclusions: bool,
}

fn map_spacing_m(text: &str) -> Result<f64, String> {
    super::bounds::number_in(text, 0.01, 0.1)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let input = input::load(&args.input, args.rig.as_deref())?;
    let bundle = CalibrationBundle::load(&args.bundle)?;
    bundle.check_rig(&input.rig, &args.bundle.display().to_string())?;
    // A session's rule (`Session::evaluation_models`): the operator's exclusions hold for
    // localization too, before and after alike.
    if let Some(session) = &input.session {
        input::check_session_files(session, args.ignore_exclusions || args.rig.is_some())?;
    }
    let session = input
        .session
        .as_ref()
        .filter(|_| args.rig.is_none() && !args.ignore_exclusions);
    let (before, after) = match session {
        Some(session) => session.evaluation_models(bundle.to_array_model())?,
        None => (ArrayModel::nominal(&input.rig), bundle.to_array_model()),
    };
    if let Some(session) = session
        && !session.exclusions().is_empty()
    {
        eprintln!(
            "magcal: the {} exclusions of {} apply to localization",
            session.exclusions().items.len(),
            session
                .dir()
                .join(magcal_core::session::EXCLUSIONS_FILE)
                .display()
        );
    }
    let options = EvaluateOptions::for_bundle(&input.rig, &bundle);
    let evaluations = evaluation::evaluate_sets(&before, &after, &input.captures, &options)
        .map_err(|e| e.for_rig(&input.rig.name))
        .with_context(|| format!("evaluating {}", input.description))?;
    outln!("{}", input.description)?;
    outln!(
        "bundle {} (method {})\n",
        args.bundle.display(),
        bundle.method
    )?;
    // The honest table first: the held-out poses when there are any; the calibration poses'
    // table follows, labelled optimistic.
    let mut tables: Vec<_> = evaluations.iter().collect();
    tables.reverse();
    for (i, e) in tables.into_iter().enumerate() {
        if i > 0 {
            outln!()?;
        }
        out!("{}", evaluation::format_table(e))?;
    }

    if !args.no_cross_validation {
        // Refit with the bundle's own method so the folds measure what the bundle did.
        let method = Method::parse(&bundle.method).unwrap_or_default();
        let fit = FitOptions::with_method(method);
        // A session's folds refit its fit input (exclusions applied), as the workbench does,
        // when the session's rule says it has heights to leave out.
        let folds = match input.session.as_ref().filter(|_| args.rig.is_none()) {
            Some(session) => {
                match evaluation::cross_validation_heights(&session.protocol, session.all_rows()) {
                    Err(e) => Err(e),
                    Ok(_) => {
                        let fi = session.fit_input(!args.ignore_exclusions)?;
                        evaluation::cross_validate_input(
                            &fi.input,
                            &fi.captures,
                            &fit,
                            &options,
                            &mut |_| ControlFlow::Continue(()),
                        )
                    }
                }
            }
            None => evaluation::cross_validate_by_height(
                &input.rig,
                &input.captures,
                &fit,
                &options,
                &mut |_| ControlFlow::Continue(()),
            ),
        };
        match folds {
            Ok(cv) => out!("\n{}", evaluation::format_cross_validation(&cv))?,
            Err(e) => outln!("\ncross-validation skipped: {e}")?,
        }
    }
    if !args.no_cramer_rao {
        let noise = evaluation::measured_noise_counts(&input.captures).unwrap_or(1.5);
        let map = evaluation::cramer_rao_map(
            &after,
            options.locate.working_volume.as_ref(),
            args.map_spacing_m,
            0.02,
            noise,
        )
        .map_err(|e| e.for_rig(&input.rig.name))
        .context("computing the Cramér–Rao map")?;
        out!("\n{}", evaluation::format_cramer_rao(&map))?;
    }
    Ok(())
}

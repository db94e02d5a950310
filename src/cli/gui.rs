//! `magcal gui [SESSION]`: the workbench (also what `magcal` without a subcommand opens).

use std::path::PathBuf;

use anyhow::bail;

use magcal_core::calibration::Method;
use magcal_core::session::Session;
use magcal_gui::app::Startup;
use magcal_gui::settings::{SourceChoice, View};

/// Open the workbench window; with a session folder, open that session in it.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A session folder (with session.toml) to open instead of the last one.
    pub session: Option<PathBuf>,
    /// Screen to show first: start, protocol, live, fit, error-maps, track, export, health.
    #[arg(long, value_parser = parse_view)]
    pub view: Option<View>,
    /// Connect the simulator at this many frames/s (0.1 … 2000) once the window opens.
    #[arg(long, value_name = "FRAMES_PER_S", value_parser = simulate_rate)]
    pub simulate: Option<f64>,
    /// Run a fit of SESSION by this method (joint, paper, bundle) once the window opens.
    #[arg(long, requires = "session", value_parser = parse_method)]
    pub fit: Option<Method>,
    /// Iterations of a paper fit started with --fit (1 … 5000).
    #[arg(long, default_value_t = 200, requires = "fit",
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=5000))]
    pub iterations: usize,
}

/// `--simulate`: the simulator's own lower limit (a frame every 10 s), at most 2000 frames/s.
fn simulate_rate(text: &str) -> Result<f64, String> {
    let min = magcal_core::acquisition::simulated::MIN_RATE_HZ;
    crate::cli::bounds::number_in(text, min, 2000.0)
        .map_err(|_| format!("`{text}` is not a frame rate in {min} … 2000 frames/s"))
}

fn parse_method(text: &str) -> Result<Method, String> {
    Method::parse(text.trim())
        .ok_or_else(|| format!("no fit method {text:?}; one of joint, paper, bundle"))
}

/// A screen by its title, lower case with dashes ("error-maps").
fn parse_view(text: &str) -> Result<View, String> {
    let key = |v: View| v.title().to_lowercase().replace(' ', "-");
    View::ALL
        .into_iter()
        .find(|&v| key(v) == text.trim().to_lowercase())
        .ok_or_else(|| {
            let names: Vec<String> = View::ALL.into_iter().map(key).collect();
            format!("no screen {text:?}; one of {}", names.join(", "))
        })
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(dir) = &args.session
        && !Session::is_session_dir(dir)
    {
        bail!(
            "{} is not a session folder (no session.toml)",
            dir.display()
        );
    }
    magcal_gui::run_with(Startup {
        session: args.session,
        connect: args.simulate.map(|rate_hz| SourceChoice::Simulator {
            seed: 1,
            rate_hz,
            real_bench: false,
        }),
        view: args.view,
        fit: args.fit.map(|method| (method, args.iterations)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn screens_parse_by_title() {
        assert_eq!(parse_view("error-maps"), Ok(View::ErrorMaps));
        assert_eq!(parse_view("Protocol"), Ok(View::Protocol));
        let e = parse_view("nowhere").unwrap_err();
        assert!(e.contains("error-maps"), "{e}");
    }

    #[test]
    fn a_simulator_rate_near_zero_is_refused() {
        for text in ["1e-300", "0.01", "0", "-1", "nan", "2001"] {
            let e = simulate_rate(text).unwrap_err();
            assert!(e.contains("0.1 … 2000 frames/s"), "{e}");
        }
        assert_eq!(simulate_rate("0.1"), Ok(0.1));
        assert_eq!(simulate_rate("200"), Ok(200.0));
    }
}

//! The command line. Each subcommand lives in its own file with an `Args` struct and a `run`.
//! Without a subcommand the workbench GUI opens.

use clap::{Parser, Subcommand};

pub mod bounds;
pub mod check;
pub mod device;
pub mod evaluate;
pub mod fit;
pub mod gui;
pub mod health;
pub mod input;
pub mod locate;
pub mod output;
pub mod record;
pub mod report;
pub mod screenshots;
pub mod simulate;
pub mod track;

#[derive(Debug, Parser)]
#[command(name = "magcal", version, about = "Calibration workbench for a magnetic capsule tracker's magnetometer array", long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    Simulate(simulate::Args),
    Fit(fit::Args),
    Locate(locate::Args),
    Evaluate(evaluate::Args),
    Health(health::Args),
    Check(check::Args),
    Device(device::Args),
    Record(record::Args),
    Track(track::Args),
    Report(report::Args),
    Screenshots(screenshots::Args),
    Gui(gui::Args),
}

/// Entry point used by `main.rs`; returns the process exit code.
pub fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result: anyhow::Result<()> = match cli.command {
        None => crate::gui::run(None),
        Some(command) => match command {
            Command::Simulate(args) => simulate::run(args),
            Command::Fit(args) => fit::run(args),
            Command::Locate(args) => locate::run(args),
            Command::Evaluate(args) => evaluate::run(args),
            Command::Health(args) => health::run(args),
            // Its exit status says what it found (SPEC §5.3), not only success.
            Command::Check(args) => match check::run(args) {
                Ok(code) => return code,
                Err(e) => Err(e),
            },
            Command::Device(args) => device::run(args),
            Command::Record(args) => record::run(args),
            Command::Track(args) => track::run(args),
            Command::Report(args) => report::run(args),
            Command::Screenshots(args) => screenshots::run(args),
            Command::Gui(args) => gui::run(args),
        },
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // A reader that went away (`| head -1`) is the usual quiet end, not an error.
        Err(e) if output::is_broken_pipe(&e) => output::exit_broken_pipe(),
        Err(e) => {
            eprintln!("magcal: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

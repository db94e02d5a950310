//! The command line. Each subcommand lives in its own file with an `Args` struct and a `run`.
//! Without a subcommand the workbench GUI opens (in a build with the `gui` feature; without
//! it, `magcal` and `magcal gui` say that this build has no workbench).

use clap::{Parser, Subcommand};

pub mod bounds;
pub mod check;
pub mod device;
pub mod evaluate;
pub mod fit;
#[cfg(feature = "gui")]
pub mod gui;
pub mod health;
pub mod input;
pub mod locate;
pub mod output;
pub mod record;
pub mod repair;
pub mod report;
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
    Repair(repair::Args),
    Track(track::Args),
    Report(report::Args),
    #[cfg(feature = "gui")]
    Gui(gui::Args),
    /// Open the workbench window (not in this build: it was made without the `gui` feature).
    #[cfg(not(feature = "gui"))]
    #[command(disable_help_flag = true)]
    Gui {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
        rest: Vec<std::ffi::OsString>,
    },
}

/// Why `magcal gui` cannot run in a build without the `gui` feature.
#[cfg(not(feature = "gui"))]
pub const NO_WORKBENCH: &str = "this build of magcal has no workbench window (built without the \
     `gui` feature); build it with `cargo build --release` (the feature is on by default) to open it";

/// The workbench window, as `magcal` without a subcommand opens it.
#[cfg(feature = "gui")]
fn open_workbench() -> anyhow::Result<()> {
    magcal_gui::run(None)
}

#[cfg(not(feature = "gui"))]
fn open_workbench() -> anyhow::Result<()> {
    anyhow::bail!("{NO_WORKBENCH}; `magcal --help` lists the commands")
}

/// Entry point used by `main.rs`; returns the process exit code.
pub fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        // Its exit status says what it found (SPEC §5.3), not only success.
        Some(Command::Check(args)) => match check::run(args) {
            Ok(code) => return code,
            Err(e) => Err(e),
        },
        command => run(Cli { command }),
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

/// Runs a parsed command line (also in-process, for the workbench's tests that check the
/// window and the commands agree on a session).
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        None => open_workbench(),
        Some(command) => match command {
            Command::Simulate(args) => simulate::run(args),
            Command::Fit(args) => fit::run(args),
            Command::Locate(args) => locate::run(args),
            Command::Evaluate(args) => evaluate::run(args),
            Command::Health(args) => health::run(args),
            // `main` turns its verdict into the exit status; in-process, only errors count.
            Command::Check(args) => check::run(args).map(|_| ()),
            Command::Device(args) => device::run(args),
            Command::Record(args) => record::run(args),
            Command::Repair(args) => repair::run(args),
            Command::Track(args) => track::run(args),
            Command::Report(args) => report::run(args),
            #[cfg(feature = "gui")]
            Command::Gui(args) => gui::run(args),
            #[cfg(not(feature = "gui"))]
            Command::Gui { .. } => Err(anyhow::anyhow!(NO_WORKBENCH)),
        },
    }
}

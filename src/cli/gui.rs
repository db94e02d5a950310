//! `magcal gui [SESSION]`: the workbench (also what `magcal` without a subcommand opens).

use std::path::PathBuf;

use anyhow::bail;

use crate::session::Session;

/// Open the workbench window; with a session folder, open that session in it.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A session folder (with session.toml) to open instead of the last one.
    pub session: Option<PathBuf>,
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
    crate::gui::run(args.session)
}

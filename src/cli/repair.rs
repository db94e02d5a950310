//! `magcal repair`: mend a session folder the way the workbench's Repair button does (SPEC
//! §5.1, §13): torn last lines cut, damaged lines set aside, a repair cut short finished, each
//! file it changes backed up beside it first.

use std::path::PathBuf;

use anyhow::Context;

use crate::cli::output::outln;

/// Repair a session folder: cut torn last lines, set damaged lines aside (the journal and the
/// capture checks renumbered with the captures), finish a repair that was cut short; every file
/// changed is first copied to NAME.bak-YYYYMMDDTHHMMSS beside it.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The session folder.
    pub session: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut session = magcal_core::session::Session::open(&args.session)
        .with_context(|| format!("cannot open session {}", args.session.display()))?;
    for w in &session.warnings {
        eprintln!("magcal: warning: {w}");
    }
    if !session.needs_repair() {
        outln!("{}: nothing to repair", args.session.display())?;
        return Ok(());
    }
    // The one repair the workbench runs (it takes the session's lock for its writes).
    let backups = session
        .repair()
        .with_context(|| format!("cannot repair session {}", args.session.display()))?;
    outln!("{}: repaired", args.session.display())?;
    for b in backups {
        outln!("backup      {}", b.display())?;
    }
    Ok(())
}

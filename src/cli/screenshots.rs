//! `magcal screenshots`: render each main screen of a simulated demo session to PNG.

use std::path::PathBuf;

use crate::cli::output::outln;

/// Render the workbench's main screens (a simulated demo session) to PNG files.
///
/// Needs a GPU or a software renderer: on Linux without a display, Mesa (llvmpipe) works,
/// e.g. `WGPU_BACKEND=gl magcal screenshots`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Folder to write the PNG files into (created if missing).
    #[arg(long, default_value = "docs/screenshots")]
    pub out: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let written = crate::gui::screenshots::save_all(&args.out)?;
    for path in written {
        outln!("{}", path.display())?;
    }
    Ok(())
}

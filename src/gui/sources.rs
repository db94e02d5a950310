//! Opens the frame source a [`SourceChoice`] names.

use crate::acquisition::source::FrameSource;
use crate::gui::state::SourceChoice;
use crate::rig::Rig;

pub fn open_source(choice: &SourceChoice, rig: &Rig) -> anyhow::Result<Box<dyn FrameSource>> {
    let _ = rig;
    anyhow::bail!("{} sources are not available yet", choice.kind_name())
}

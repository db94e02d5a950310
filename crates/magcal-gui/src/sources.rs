//! Opens the frame source a [`SourceChoice`] names, and lists serial ports for the picker.

use crate::settings::SourceChoice;
use magcal_core::acquisition::replay::{ReplayConfig, ReplaySource, ReplaySpeed};
use magcal_core::acquisition::serial::{SerialConfig, SerialSource};
use magcal_core::acquisition::simulated::SimulatedSource;
use magcal_core::acquisition::source::FrameSource;
use magcal_core::rig::Rig;
use magcal_core::simulator::SimConfig;

/// Opens `choice` for `rig`; errors name the port or file.
pub fn open_source(choice: &SourceChoice, rig: &Rig) -> anyhow::Result<Box<dyn FrameSource>> {
    Ok(match choice {
        SourceChoice::Simulator {
            seed,
            rate_hz,
            real_bench,
        } => {
            let mut config = SimConfig {
                seed: *seed,
                ..SimConfig::default()
            };
            if *real_bench {
                config = config.real_bench();
            }
            Box::new(SimulatedSource::new(rig.clone(), config, *rate_hz)?)
        }
        SourceChoice::Serial { port, baud } => {
            let port = port.trim();
            if port.is_empty() {
                anyhow::bail!("no serial port given: pick one or type its path");
            }
            // The rig's [link] says what the port sends; the baud typed on Start wins.
            let mut config = SerialConfig::for_rig(port, rig);
            config.baud_rate = *baud;
            Box::new(SerialSource::open(config)?)
        }
        SourceChoice::Replay { path } => {
            if path.as_os_str().is_empty() {
                anyhow::bail!("no recording chosen");
            }
            // A raw log does not say its link: it is the rig's (SPEC §11).
            let config = ReplayConfig::for_rig(path.clone(), ReplaySpeed::Recorded, rig);
            Box::new(ReplaySource::open(config)?)
        }
    })
}

/// Port paths with a description each, USB bridges first.
pub fn list_ports() -> anyhow::Result<Vec<(String, String)>> {
    magcal_core::acquisition::serial::list_ports()
        .map(|ports| {
            ports
                .into_iter()
                .map(|p| (p.path.clone(), p.label()))
                .collect()
        })
        .map_err(|e| anyhow::Error::new(e).context("cannot list serial ports"))
}

//! `magcal device`: the simulator as the array's firmware, on a pseudo-terminal or a port.

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, bail};
use nalgebra::Vector3;

use crate::cli::bounds;
use magcal_core::acquisition::device::{
    BadLines, DeviceEvent, LinkDamage, MagnetScript, OperatorTiming, ProtocolWalk, RunLimits,
    VirtualDevice, run_device,
};
use magcal_core::acquisition::serial::open_port;
use magcal_core::physics::MagnetPose;
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, VirtualRig};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Script {
    /// Walk the baseline and every protocol pose, dwelling and moving like an operator.
    Protocol,
    /// The magnet away for --away-seconds (a baseline), then moved by hand along a smooth
    /// random path through the rig's working volume for --freehand-seconds, then away.
    Freehand,
}

/// Run the virtual array as firmware: stream what the rig's [link] says (protocol v1 frames by
/// default, or text lines) to a pseudo-terminal (whose path is printed) or to a serial port.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("link").required(true).args(["pty", "port"])))]
pub struct Args {
    /// Rig file (default: the built-in wearable-32). Its [link] decides what is sent: v1
    /// frames, or text lines in its format and unit.
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Seed of the simulated truth and noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Frames per second, 0.1 … 10000 (the firmware sends 100; the 921600-baud link carries
    /// about 447).
    #[arg(long, default_value_t = 100.0, value_parser = bounds::rate_hz)]
    pub rate: f64,
    /// Inject the standard faults: a dead channel (sensor 5 y), a noisy sensor (12), a
    /// saturated sensor (20), and with --script protocol one pose misplaced by 2 cm (index 40).
    #[arg(long)]
    pub faults: bool,
    /// Damage each byte with this probability, 0 … 1 (flip, drop, duplicate or insert).
    #[arg(long, default_value_t = 0.0, value_parser = bounds::probability)]
    pub corrupt: f64,
    /// Open a pseudo-terminal and print the path to connect to.
    #[arg(long)]
    pub pty: bool,
    /// Write to this serial port instead (e.g. one end of a null-modem pair).
    #[arg(long)]
    pub port: Option<String>,
    /// Baud rate for --port (50 … 12000000; default: the rig's [link] baud).
    #[arg(long, value_parser = clap::value_parser!(u32).range(bounds::MIN_BAUD..=bounds::MAX_BAUD))]
    pub baud: Option<u32>,
    /// Text link only: spoil every Nth line, in turn with binary garbage, a partial line (cut
    /// in half, running into the next), a missing value and a word for a number.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=bounds::MAX_FRAMES))]
    pub bad_lines: Option<u64>,
    /// Move the magnet through the protocol as an operator would.
    #[arg(long, value_enum, conflicts_with = "pose")]
    pub script: Option<Script>,
    /// Protocol file for --script protocol (default: the built-in paper protocol).
    #[arg(long, requires = "script")]
    pub protocol: Option<PathBuf>,
    /// Hold the magnet at x,y,z (metres), hx,hy,hz (direction). Without --pose or --script
    /// the magnet is removed.
    #[arg(long, allow_hyphen_values = true)]
    pub pose: Option<String>,
    /// --script freehand: seconds the magnet is moved by hand (at most a week).
    #[arg(long, default_value_t = 120.0, value_parser = bounds::seconds)]
    pub freehand_seconds: f64,
    /// --script freehand: seconds the magnet is away before and after (at most a week).
    #[arg(long, default_value_t = 5.0, value_parser = bounds::seconds)]
    pub away_seconds: f64,
    /// Stop after this many frames.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=bounds::MAX_FRAMES))]
    pub frames: Option<u64>,
    /// Stop after this many seconds (at most a week).
    #[arg(long, value_parser = bounds::seconds)]
    pub seconds: Option<f64>,
}

/// Parses `x,y,z,hx,hy,hz`.
pub fn parse_pose(text: &str) -> anyhow::Result<MagnetPose> {
    let names = ["x", "y", "z", "hx", "hy", "hz"];
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != 6 {
        bail!(
            "--pose {text:?}: expected 6 comma-separated numbers x,y,z,hx,hy,hz, got {}",
            parts.len()
        );
    }
    let mut v = [0.0; 6];
    for (i, p) in parts.iter().enumerate() {
        v[i] = p
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .with_context(|| format!("--pose: {} = {p:?} is not a finite number", names[i]))?;
    }
    let direction = Vector3::new(v[3], v[4], v[5]);
    if direction.norm() < 1e-9 {
        bail!("--pose: the direction hx,hy,hz must not be zero");
    }
    Ok(MagnetPose::new(Vector3::new(v[0], v[1], v[2]), direction))
}

/// Prints a line to stdout and flushes it at once (scripts wait for the port's path). Whoever
/// started the device may stop reading its output; the device keeps streaming regardless.
fn say(line: &str) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}");
    let _ = out.flush();
}

/// The operator's log on stderr, ignoring a closed stderr for the same reason.
fn note(line: &str) {
    let _ = writeln!(std::io::stderr().lock(), "{line}");
}

fn describe(event: &DeviceEvent) -> String {
    match event {
        DeviceEvent::Placed {
            step,
            label,
            true_pose,
        } => match true_pose {
            Some(p) => format!(
                "step {step}: {label}: magnet at ({:.1}, {:.1}, {:.1}) mm",
                p.position_m.x * 1e3,
                p.position_m.y * 1e3,
                p.position_m.z * 1e3
            ),
            None => format!("step {step}: {label}: magnet removed"),
        },
        DeviceEvent::Moving { to_step } => format!("moving the magnet to step {to_step}"),
        DeviceEvent::Finished => "protocol walk finished; streaming continues".into(),
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let rig = Rig::load_or_default(args.rig.as_deref())?;
    let mut config = SimConfig {
        seed: args.seed,
        ..SimConfig::default()
    };
    if args.faults {
        config = config.with_standard_faults();
    }
    let script = match (args.script, &args.pose) {
        (Some(Script::Protocol), _) => {
            let protocol = Protocol::load_or_default(args.protocol.as_deref())?;
            MagnetScript::Walk(ProtocolWalk::new(
                &protocol,
                args.rate,
                OperatorTiming::default(),
            ))
        }
        (Some(Script::Freehand), _) => MagnetScript::Freehand {
            path: Box::new(magcal_core::freehand_path::FreehandPath::random(
                &rig.working_volume(&[]).0,
                args.seed,
                magcal_core::freehand_path::HAND_FREQUENCY_HZ,
            )),
            away_s: args.away_seconds,
            duration_s: args.freehand_seconds,
        },
        (None, Some(text)) => MagnetScript::Hold(Some(parse_pose(text)?)),
        (None, None) => MagnetScript::Hold(None),
    };
    let baud = args.baud.unwrap_or(rig.link.baud);
    let mut device = VirtualDevice::new(VirtualRig::new(rig, config), args.rate, script);
    if let Some(every) = args.bad_lines {
        if !device.is_text() {
            bail!(
                "--bad-lines needs a rig whose [link] has format = \"text\" (use --corrupt for v1)"
            );
        }
        device = device.with_bad_lines(BadLines::new(every));
    }
    if args.corrupt > 0.0 {
        let damage = LinkDamage::new(args.corrupt, args.seed ^ 0x0C04_40F7)
            .map_err(|e| anyhow::anyhow!("--corrupt: {e}"))?;
        device = device.with_damage(damage);
    }
    let limits = RunLimits {
        max_frames: args.frames,
        max_duration: args.seconds.map(Duration::from_secs_f64),
    };
    // Ctrl-C (or a plain `kill`) ends the stream through the normal path, so the summary of
    // what was sent is printed as at a normal end.
    crate::cli::record::catch_interrupts();
    let stop = &crate::cli::record::INTERRUPTED;
    let mut log = |e: &DeviceEvent| note(&format!("magcal device: {}", describe(e)));
    let what = format!(
        "{} sensors, {}, seed {}, {} Hz{}{}",
        device.sensor_count(),
        if device.is_text() {
            "text lines"
        } else {
            "v1 frames"
        },
        args.seed,
        args.rate,
        if args.faults { ", faults" } else { "" },
        if args.corrupt > 0.0 {
            format!(", corrupting bytes with p = {}", args.corrupt)
        } else {
            String::new()
        }
    );
    let stats = if args.pty {
        let rig_arg = args
            .rig
            .as_ref()
            .map(|r| format!(" --rig {}", r.display()))
            .unwrap_or_default();
        run_on_pty(&mut device, stop, limits, &what, &rig_arg, &mut log)?
    } else {
        let path = args.port.clone().unwrap_or_default();
        let mut port = open_port(&path, baud)?;
        say(&format!(
            "magcal device: streaming on {path} @ {baud} baud ({what})"
        ));
        run_device(&mut device, &mut port, &path, stop, limits, &mut log)?
    };
    note(&format!(
        "magcal device: sent {} frames ({} bytes; {} bytes not taken by the port, {} frames \
         skipped while behind)",
        stats.frames, stats.bytes_written, stats.bytes_not_written, stats.frames_skipped
    ));
    if let Some(b) = device.bad_line_stats() {
        note(&format!(
            "magcal device: bad lines: {} garbage, {} partial, {} wrong length, {} not a number",
            b.garbage, b.partial, b.wrong_length, b.not_a_number
        ));
    }
    if let Some(d) = device.damage_stats() {
        note(&format!(
            "magcal device: damaged bytes: {} flipped, {} dropped, {} duplicated, {} inserted",
            d.flipped, d.dropped, d.duplicated, d.inserted
        ));
    }
    if stop.load(Ordering::Relaxed) {
        note("magcal device: stopped by a signal");
    }
    Ok(())
}

#[cfg(unix)]
fn run_on_pty(
    device: &mut VirtualDevice,
    stop: &AtomicBool,
    limits: RunLimits,
    what: &str,
    rig_arg: &str,
    log: &mut dyn FnMut(&DeviceEvent),
) -> anyhow::Result<magcal_core::acquisition::device::DeviceRunStats> {
    use serialport::SerialPort;
    let (mut master, slave) =
        serialport::TTYPort::pair().context("cannot open a pseudo-terminal pair")?;
    // Short write timeout: with nobody reading, frames are lost as on a real UART instead of
    // stalling the device.
    master
        .set_timeout(Duration::from_millis(20))
        .context("configuring the pseudo-terminal")?;
    let path = slave
        .name()
        .context("the pseudo-terminal has no path to connect to")?;
    say(&format!("magcal device: streaming on {path} ({what})"));
    say(&format!(
        "magcal device: connect with e.g. `magcal record --port {path}{rig_arg} --seconds 10 \
         --out frames.csv`"
    ));
    // The slave stays open for the whole run so that readers can come and go by path.
    let stats = run_device(device, &mut master, &path, stop, limits, log)?;
    drop(slave);
    Ok(stats)
}

#[cfg(not(unix))]
fn run_on_pty(
    _device: &mut VirtualDevice,
    _stop: &AtomicBool,
    _limits: RunLimits,
    _what: &str,
    _rig_arg: &str,
    _log: &mut dyn FnMut(&DeviceEvent),
) -> anyhow::Result<magcal_core::acquisition::device::DeviceRunStats> {
    bail!("--pty needs a Unix system; use --port with a virtual COM-port pair instead")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_parse_and_bad_ones_name_the_field() {
        let p = parse_pose("0.01, 0.1, -0.02, 0, 2, 0").unwrap();
        assert_eq!(p.position_m, Vector3::new(0.01, 0.1, -0.02));
        assert_eq!(p.direction, Vector3::y());
        let e = parse_pose("0,0,0,1,0").unwrap_err().to_string();
        assert!(e.contains("expected 6"), "{e}");
        let e = format!("{:#}", parse_pose("0,0,zz,1,0,0").unwrap_err());
        assert!(e.contains("z = \"zz\""), "{e}");
        let e = parse_pose("0,0,0,0,0,0").unwrap_err().to_string();
        assert!(e.contains("direction"), "{e}");
    }
}

//! The array's serial link (a UART/USB bridge) as a [`FrameSource`](crate::acquisition::source::FrameSource).
//!
//! The reader thread opens the port, decodes v1 frames, and keeps going through everything a
//! serial link does: no frame for [`SerialConfig::stall_timeout`] is reported as stalled and
//! the port is reopened; an unplug is reported as disconnected and the port is reopened with
//! backoff until it comes back. Permission denied, a busy port and a wrong baud rate (bytes
//! arrive but never form a frame) each get their own message.

use std::io::Read;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use serialport::SerialPort;

use crate::acquisition::SourceError;
use crate::acquisition::codec::MAX_SENSORS_PER_FRAME;
use crate::acquisition::frame::Frame;
use crate::acquisition::link_decoder::LinkDecoder;
use crate::acquisition::source::LinkState;
use crate::acquisition::worker::{SourceContext, SourceHandle};
use crate::rig::{LinkConfig, LinkFormat, Rig};

/// The firmware's default link speed (SPEC §9).
pub const DEFAULT_BAUD_RATE: u32 = 921_600;
/// How long a read waits before the reader checks its timers and the stop flag.
const READ_TIMEOUT: Duration = Duration::from_millis(50);
/// Bytes that must arrive without a single frame before a wrong baud rate is suspected
/// (two and a half 32-sensor frames).
const WRONG_BAUD_MIN_BYTES: u64 = 512;

/// Why a port could not be used, worded for the person at the bench.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SerialError {
    #[error(
        "{path}: permission denied. On Linux add yourself to the group that owns the port \
         (usually `dialout`: sudo usermod -aG dialout $USER) and log in again"
    )]
    PermissionDenied { path: String },
    #[error(
        "{path}: the port is busy: another program has it open (a terminal, ModemManager, an \
         IDE's serial monitor or another magcal); close it and the link will connect"
    )]
    Busy { path: String },
    #[error("{path}: no such port (unplugged? check the cable or pick a port from the list)")]
    NotFound { path: String },
    #[error(
        "{path}: {bytes} bytes arrived at {baud_rate} baud but none formed a valid frame: wrong \
         baud rate? (the firmware sends at 921600 baud)"
    )]
    WrongBaud {
        path: String,
        baud_rate: u32,
        bytes: u64,
    },
    #[error(
        "{path}: frames carry {frame_sensors} sensors, the rig has {rig_sensors} ({frames} \
         such frames, none used): the firmware is built for another array, or this is not \
         the rig file for it"
    )]
    OtherSensorCount {
        path: String,
        frame_sensors: usize,
        rig_sensors: usize,
        frames: u64,
    },
    #[error(
        "{path}: {bytes} bytes arrived at {baud_rate} baud but no line matched the rig's [link] \
         ({discarded}): wrong baud rate, prefix or sensor count? The Start screen shows the \
         first lines and proposes a [link]"
    )]
    NoGoodLine {
        path: String,
        baud_rate: u32,
        bytes: u64,
        discarded: String,
    },
    #[error("{path}: the port rejected the settings: {message}")]
    InvalidSettings { path: String, message: String },
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("cannot list serial ports: {message}")]
    List { message: String },
}

/// Maps an error from opening `path` to the message the operator needs.
pub fn classify_open_error(path: &str, error: &serialport::Error) -> SerialError {
    use serialport::ErrorKind;
    let path = path.to_string();
    match error.kind() {
        ErrorKind::Io(std::io::ErrorKind::PermissionDenied) => {
            SerialError::PermissionDenied { path }
        }
        // serialport reports EBUSY (TIOCEXCL held) and a held flock as NoDevice.
        ErrorKind::NoDevice => SerialError::Busy { path },
        ErrorKind::Io(std::io::ErrorKind::NotFound) => SerialError::NotFound { path },
        ErrorKind::InvalidInput => SerialError::InvalidSettings {
            path,
            message: error.to_string(),
        },
        _ => SerialError::Io {
            path,
            message: error.to_string(),
        },
    }
}

/// Opens `path` as the firmware expects it (8N1, no flow control, exclusive).
pub fn open_port(path: &str, baud_rate: u32) -> Result<Box<dyn SerialPort>, SerialError> {
    serialport::new(path, baud_rate)
        .timeout(READ_TIMEOUT)
        .open()
        .map_err(|e| classify_open_error(path, &e))
}

/// How a listed port is attached.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PortKind {
    Usb {
        vid: u16,
        pid: u16,
        manufacturer: Option<String>,
        product: Option<String>,
        serial_number: Option<String>,
    },
    Pci,
    Bluetooth,
    Unknown,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PortInfo {
    /// What to open, e.g. `/dev/ttyUSB0` or `COM3`.
    pub path: String,
    pub kind: PortKind,
}

impl PortInfo {
    /// One line for a port picker: path, then USB ids and product where known.
    pub fn label(&self) -> String {
        match &self.kind {
            PortKind::Usb {
                vid,
                pid,
                manufacturer,
                product,
                serial_number,
            } => {
                let mut s = format!("{} — USB {vid:04x}:{pid:04x}", self.path);
                for part in [manufacturer, product].into_iter().flatten() {
                    s.push(' ');
                    s.push_str(part);
                }
                if let Some(sn) = serial_number {
                    s.push_str(&format!(" (s/n {sn})"));
                }
                s
            }
            PortKind::Pci => format!("{} — PCI", self.path),
            PortKind::Bluetooth => format!("{} — Bluetooth", self.path),
            PortKind::Unknown => self.path.clone(),
        }
    }
}

/// Serial ports the system knows about. A typed path works too, even if not listed
/// (pseudo-terminals of `magcal device --pty` are never listed).
pub fn list_ports() -> Result<Vec<PortInfo>, SerialError> {
    // serialport panics on Linux when sysfs lacks the tty class (some containers).
    #[cfg(target_os = "linux")]
    if !std::path::Path::new("/sys/class/tty").is_dir() {
        return Ok(Vec::new());
    }
    let ports = serialport::available_ports().map_err(|e| SerialError::List {
        message: e.to_string(),
    })?;
    let mut out: Vec<PortInfo> = ports
        .into_iter()
        .map(|p| PortInfo {
            path: p.port_name,
            kind: match p.port_type {
                serialport::SerialPortType::UsbPort(u) => PortKind::Usb {
                    vid: u.vid,
                    pid: u.pid,
                    manufacturer: u.manufacturer,
                    product: u.product,
                    serial_number: u.serial_number,
                },
                serialport::SerialPortType::PciPort => PortKind::Pci,
                serialport::SerialPortType::BluetoothPort => PortKind::Bluetooth,
                serialport::SerialPortType::Unknown => PortKind::Unknown,
            },
        })
        .collect();
    // USB bridges first: that is where the array is.
    out.sort_by_key(|p| (!matches!(p.kind, PortKind::Usb { .. }), p.path.clone()));
    Ok(out)
}

#[derive(Debug, Clone, PartialEq)]
pub struct SerialConfig {
    pub path: String,
    pub baud_rate: u32,
    /// Accept only frames with this many sensors; `None` accepts any (1…255).
    pub sensor_count: Option<usize>,
    /// No frame for this long is a stall (SPEC: 1 s).
    pub stall_timeout: Duration,
    /// First delay before reopening after an unplug, failure or stall; doubles each time.
    pub reconnect_min: Duration,
    pub reconnect_max: Duration,
    /// Record the raw bytes to this file from the moment the port opens (no file before).
    pub raw_log: Option<PathBuf>,
    /// What the bytes are (v1 frames or text lines); a text link needs `sensor_count`.
    pub link: LinkConfig,
}

impl SerialConfig {
    /// Defaults: 921600 baud, any sensor count, 1 s stall, backoff 100 ms … 5 s.
    pub fn new(path: impl Into<String>) -> SerialConfig {
        SerialConfig {
            path: path.into(),
            baud_rate: DEFAULT_BAUD_RATE,
            sensor_count: None,
            stall_timeout: Duration::from_secs(1),
            reconnect_min: Duration::from_millis(100),
            reconnect_max: Duration::from_secs(5),
            raw_log: None,
            link: LinkConfig::default(),
        }
    }

    /// The port as the rig's `[link]` says: its baud rate, format and sensor count.
    pub fn for_rig(path: impl Into<String>, rig: &Rig) -> SerialConfig {
        SerialConfig {
            baud_rate: rig.link.baud,
            sensor_count: Some(rig.sensor_count()),
            link: rig.link.clone(),
            ..SerialConfig::new(path)
        }
    }
}

/// Frames from a serial port. Connecting happens on the reader thread: `open` returns at
/// once and [`FrameSource::status`](crate::acquisition::source::FrameSource::status) tells how the link is doing.
pub struct SerialSource {
    handle: SourceHandle,
}

impl SerialSource {
    pub fn open(config: SerialConfig) -> Result<SerialSource, SourceError> {
        if config.baud_rate == 0 {
            return Err(SourceError::Config(format!(
                "{}: baud rate must be positive",
                config.path
            )));
        }
        if let Some(n) = config.sensor_count
            && !(1..=MAX_SENSORS_PER_FRAME).contains(&n)
        {
            return Err(SourceError::Config(format!(
                "{}: sensor count {n} is outside 1…{MAX_SENSORS_PER_FRAME}",
                config.path
            )));
        }
        // Checked here so a bad setting is refused before any thread or file exists.
        LinkDecoder::new(&config.link, config.sensor_count)
            .map_err(|e| SourceError::Config(format!("{}: {e}", config.path)))?;
        let description = match config.link.format {
            LinkFormat::V1 => format!("{} @ {} baud", config.path, config.baud_rate),
            LinkFormat::Text => format!("{} @ {} baud, text lines", config.path, config.baud_rate),
        };
        let handle = SourceHandle::spawn(
            "serial-reader",
            description,
            config.sensor_count.unwrap_or(0),
            move |ctx| run(ctx, config),
        )
        .map_err(|source| SourceError::Spawn {
            name: "serial-reader".into(),
            source,
        })?;
        Ok(SerialSource { handle })
    }
}

crate::acquisition::worker::frame_source_of_handle!(SerialSource);

enum SessionEnd {
    Stopped,
    Unplugged,
    /// No frame for long enough that reopening the port is worth a try.
    Stalled,
}

fn run(mut ctx: SourceContext, config: SerialConfig) {
    let mut decoder = match LinkDecoder::new(&config.link, config.sensor_count) {
        Ok(d) => d,
        Err(e) => {
            // `open` checked the same settings; this cannot happen, but must not panic.
            ctx.set_state(LinkState::Error(e.to_string()));
            return;
        }
    };
    // Until the port opens, no recording file is made (a missing port leaves none behind).
    ctx.hold_raw_log();
    if let Some(path) = &config.raw_log {
        ctx.request_held_raw_log(path.clone());
    }
    let mut backoff = config.reconnect_min;
    let mut ever_connected = false;
    while !ctx.stopping() {
        ctx.handle_requests();
        let port = match open_port(&config.path, config.baud_rate) {
            Ok(port) => port,
            Err(e) => {
                let state = match e {
                    // Unplugged and not back yet: the expected state, not an error.
                    SerialError::NotFound { .. } if ever_connected => LinkState::Disconnected,
                    e => LinkState::Error(e.to_string()),
                };
                ctx.set_state(state);
                ctx.tick();
                ctx.sleep(backoff);
                backoff = (backoff * 2).min(config.reconnect_max);
                continue;
            }
        };
        if ever_connected {
            ctx.update_stats(|s| s.reconnects += 1);
        }
        ever_connected = true;
        // The recording starts when there is something to record: a port that never opens
        // leaves no file behind.
        ctx.release_raw_log();
        ctx.clear_first_bytes();
        decoder.reset_link();
        let (end, got_frames) = read_session(&mut ctx, port, &mut decoder, &config);
        if got_frames {
            backoff = config.reconnect_min;
        }
        match end {
            SessionEnd::Stopped => break,
            SessionEnd::Unplugged => ctx.set_state(LinkState::Disconnected),
            SessionEnd::Stalled => {}
        }
        ctx.sleep(backoff);
        backoff = (backoff * 2).min(config.reconnect_max);
    }
}

fn read_session(
    ctx: &mut SourceContext,
    mut port: Box<dyn SerialPort>,
    decoder: &mut LinkDecoder,
    config: &SerialConfig,
) -> (SessionEnd, bool) {
    if ctx.state() != LinkState::Stalled {
        ctx.set_state(LinkState::Connecting);
    }
    let opened = Instant::now();
    let mut last_frame: Option<Instant> = None;
    let mut last_byte: Option<Instant> = None;
    let mut bytes_without_frame: u64 = 0;
    let mut got_frames = false;
    let mut buf = vec![0u8; 8192];
    let mut frames: Vec<Frame> = Vec::new();
    loop {
        if ctx.stopping() {
            return (SessionEnd::Stopped, got_frames);
        }
        ctx.handle_requests();
        match port.read(&mut buf) {
            Ok(0) => return (SessionEnd::Unplugged, got_frames),
            Ok(k) => {
                let bytes = &buf[..k];
                let now = Instant::now();
                last_byte = Some(now);
                ctx.record_bytes(bytes);
                ctx.keep_first_bytes(bytes);
                decoder.feed(bytes, |f| frames.push(f));
                if frames.is_empty() {
                    bytes_without_frame += k as u64;
                } else {
                    last_frame = Some(now);
                    bytes_without_frame = 0;
                    got_frames = true;
                    if config.sensor_count.is_none() {
                        ctx.set_sensor_count(frames[0].sensor_count());
                    }
                    ctx.set_state(LinkState::Streaming);
                }
                ctx.publish_link_stats(decoder);
                for f in frames.drain(..) {
                    ctx.deliver(f);
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                        | std::io::ErrorKind::WouldBlock
                ) => {}
            // Hang-up (POLLHUP), EIO after a USB unplug, and anything else: the port is gone.
            Err(_) => return (SessionEnd::Unplugged, got_frames),
        }
        ctx.tick();
        let now = Instant::now();
        let quiet = now.saturating_duration_since(last_frame.unwrap_or(opened));
        if quiet < config.stall_timeout {
            continue;
        }
        let bytes_still_arriving =
            last_byte.is_some_and(|t| now.saturating_duration_since(t) < config.stall_timeout);
        if bytes_still_arriving && bytes_without_frame >= WRONG_BAUD_MIN_BYTES {
            // The link is alive but speaks nothing the rig expects: reopening would not help.
            let error = match decoder {
                LinkDecoder::V1(d) => {
                    match (d.stats().other_size_sensors, d.expected_sensor_count()) {
                        (Some(frame_sensors), Some(rig_sensors)) => SerialError::OtherSensorCount {
                            path: config.path.clone(),
                            frame_sensors,
                            rig_sensors,
                            frames: d.stats().other_size_frames,
                        },
                        _ => SerialError::WrongBaud {
                            path: config.path.clone(),
                            baud_rate: config.baud_rate,
                            bytes: bytes_without_frame,
                        },
                    }
                }
                LinkDecoder::Text(d) => SerialError::NoGoodLine {
                    path: config.path.clone(),
                    baud_rate: config.baud_rate,
                    bytes: bytes_without_frame,
                    discarded: d.stats().discarded.describe(),
                },
            };
            ctx.set_state(LinkState::Error(error.to_string()));
        } else {
            ctx.set_state(LinkState::Stalled);
            if quiet >= config.stall_timeout * 2 {
                return (SessionEnd::Stalled, got_frames);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn open_errors_get_their_own_messages() {
        let e = |kind| serialport::Error::new(kind, "x");
        let p = "/dev/ttyUSB0";
        let denied = classify_open_error(
            p,
            &e(serialport::ErrorKind::Io(
                std::io::ErrorKind::PermissionDenied,
            )),
        );
        assert!(matches!(denied, SerialError::PermissionDenied { .. }));
        assert!(denied.to_string().contains("dialout"));
        let busy = classify_open_error(p, &e(serialport::ErrorKind::NoDevice));
        assert!(busy.to_string().contains("busy"));
        let missing = classify_open_error(
            p,
            &e(serialport::ErrorKind::Io(std::io::ErrorKind::NotFound)),
        );
        assert!(matches!(missing, SerialError::NotFound { .. }));
        for err in [denied, busy, missing] {
            assert!(err.to_string().starts_with(p));
        }
        let baud = SerialError::WrongBaud {
            path: p.into(),
            baud_rate: 115_200,
            bytes: 4000,
        };
        assert!(baud.to_string().contains("wrong baud rate"));
    }

    #[test]
    fn opening_a_missing_port_says_not_found() {
        let err = open_port("/dev/magcal-no-such-port", DEFAULT_BAUD_RATE).err();
        assert!(matches!(err, Some(SerialError::NotFound { .. })), "{err:?}");
    }

    #[test]
    fn usb_ports_are_labelled_with_ids_and_product() {
        let p = PortInfo {
            path: "/dev/ttyUSB0".into(),
            kind: PortKind::Usb {
                vid: 0x0403,
                pid: 0x6001,
                manufacturer: Some("FTDI".into()),
                product: Some("FT232R USB UART".into()),
                serial_number: None,
            },
        };
        assert_eq!(
            p.label(),
            "/dev/ttyUSB0 — USB 0403:6001 FTDI FT232R USB UART"
        );
    }

    #[test]
    fn listing_ports_does_not_fail() {
        assert!(list_ports().is_ok());
    }

    #[test]
    fn bad_settings_are_refused_up_front() {
        let mut c = SerialConfig::new("/dev/null");
        c.baud_rate = 0;
        assert!(SerialSource::open(c).is_err());
        let mut c = SerialConfig::new("/dev/null");
        c.sensor_count = Some(300);
        assert!(SerialSource::open(c).is_err());
    }
}

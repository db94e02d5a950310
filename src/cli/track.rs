//! `magcal track`: live fixes out. Every frame from the port is located with a bundle
//! ([`magcal_core::tracking::LiveTracker`], the rule the workbench's Track screen uses too) and one
//! fix per frame goes to stdout (JSON lines or CSV) or, with `--udp`, one per datagram.
//!
//! Frames are read by the serial source's reader thread, stamped as they leave it (the
//! latency's start) and located here in order; a frame the host could not take in time is
//! dropped by the source and counted, and sequence gaps are counted as lost: the summary on
//! stderr says how many, never silently.

use std::io::Write;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};

use crate::cli::bounds;
use crate::cli::locate::load_array;
use crate::cli::record::{INTERRUPTED, catch_interrupts};
use magcal_core::acquisition::frame::Frame;
use magcal_core::acquisition::serial::{SerialConfig, SerialSource, open_port};
use magcal_core::acquisition::source::{
    FRAME_CHANNEL_CAPACITY, FrameSource, LinkState, SourceStats,
};
use magcal_core::rig::Rig;
use magcal_core::tracking::{CSV_HEADER, FixState, ReZeroOptions};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// One JSON object per line: seq, t_s, state, position_m, direction, sigma_position_m,
    /// sigma_angle_rad, residual_rms_counts, converged.
    Jsonl,
    /// A header, then one row per fix (the same fields, flattened).
    Csv,
}

/// Locate the magnet in every frame from the array's serial port and stream the fixes: one
/// per frame, to stdout or as UDP datagrams. Without a magnet (the signal at the noise level)
/// a fix says `no_magnet`. On exit a summary goes to stderr: frames, fixes, dropped and lost
/// frames, no-magnet and not-converged frames, latency from a frame's arrival to its fix
/// written (p50, p99). Exits non-zero when the port fails or vanishes, or when a magnet was
/// present but nothing was located. Ctrl-C stops.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Serial port (e.g. /dev/ttyUSB0, or the path `magcal device --pty` printed).
    #[arg(long)]
    pub port: String,
    /// Baud rate (50 … 12000000; default: the rig's [link] baud, 921600 without --rig).
    #[arg(long, value_parser = clap::value_parser!(u32).range(bounds::MIN_BAUD..=bounds::MAX_BAUD))]
    pub baud: Option<u32>,
    /// The calibration bundle to locate with.
    #[arg(long)]
    pub bundle: PathBuf,
    /// The rig the bundle must match (its readout marks clipped readings) and whose [link]
    /// says what the port sends (v1 frames or text lines, counts or µT); default: the
    /// built-in rig when the bundle matches it, and v1 frames.
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Output format (a CSV datagram carries one row, no header).
    #[arg(long, value_enum, default_value_t = Format::Jsonl)]
    pub format: Format,
    /// Send each fix as one UDP datagram to this address (HOST:PORT, e.g. 127.0.0.1:9870 or
    /// localhost:9870; a name is resolved once, to its first IPv4 address if it has one)
    /// instead of writing it to stdout.
    #[arg(long, value_name = "HOST:PORT", value_parser = udp_address)]
    pub udp: Option<SocketAddr>,
    /// Stop after this many seconds (at most a week); default: until Ctrl-C.
    #[arg(long, value_parser = bounds::seconds)]
    pub seconds: Option<f64>,
    /// Give up when no frame has arrived for this many seconds (the port vanished or went
    /// silent).
    #[arg(long, default_value_t = 2.0, value_parser = bounds::seconds)]
    pub timeout: f64,
    /// Re-zero at the start: the first S seconds of frames (the magnet away) are averaged
    /// into new offsets (they say `baseline`, not located), for a background or offsets that
    /// changed since calibration (SPEC §12.3).
    #[arg(long, value_name = "S", value_parser = bounds::seconds)]
    pub baseline_seconds: Option<f64>,
    /// Keep re-zeroing: the frames the tracker calls "no magnet" update the offsets (a slow
    /// average, time constant --rezero-time-constant; the last half second of each such
    /// stretch is dropped, in case the magnet was coming back).
    #[arg(long)]
    pub follow_no_magnet: bool,
    /// Time constant of --follow-no-magnet's average (s).
    #[arg(long, value_name = "S", default_value_t = magcal_core::tracking::DEFAULT_REZERO_TIME_CONSTANT_S, value_parser = bounds::seconds)]
    pub rezero_time_constant: f64,
    /// Fit a uniform background field (3 more unknowns, world tesla) with every fix: for an
    /// array that turns in the Earth's field. Each fix gives it as `background_t` (JSON).
    #[arg(long)]
    pub estimate_background: bool,
}

/// `--udp`: an address or a host name with a port. IPv4 first: `localhost` often resolves to
/// ::1 before 127.0.0.1, and receivers usually listen on IPv4.
fn udp_address(text: &str) -> Result<SocketAddr, String> {
    let addrs: Vec<SocketAddr> = text
        .trim()
        .to_socket_addrs()
        .map_err(|e| format!("`{text}` is not a HOST:PORT that resolves: {e}"))?
        .collect();
    addrs
        .iter()
        .find(|a| a.is_ipv4())
        .or(addrs.first())
        .copied()
        .ok_or_else(|| format!("`{text}` resolves to no address"))
}

/// Arrival-to-fix latencies in 10 µs bins up to 100 ms (and one bin above): percentiles
/// without keeping every sample of a long run.
struct LatencyHistogram {
    bins: Vec<u64>,
    count: u64,
    max_s: f64,
}

const LATENCY_BIN_S: f64 = 10e-6;
const LATENCY_BINS: usize = 10_000;

impl LatencyHistogram {
    fn new() -> LatencyHistogram {
        LatencyHistogram {
            bins: vec![0; LATENCY_BINS + 1],
            count: 0,
            max_s: 0.0,
        }
    }

    fn add(&mut self, seconds: f64) {
        let bin = ((seconds / LATENCY_BIN_S) as usize).min(LATENCY_BINS);
        self.bins[bin] += 1;
        self.count += 1;
        self.max_s = self.max_s.max(seconds);
    }

    /// Upper edge of the bin holding quantile `q` (seconds); `None` without samples.
    fn quantile_s(&self, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return Some(if i == LATENCY_BINS {
                    self.max_s
                } else {
                    (i + 1) as f64 * LATENCY_BIN_S
                });
            }
        }
        Some(self.max_s)
    }
}

/// What a run got, however it ended.
struct Outcome {
    frames: u64,
    fixes: u64,
    no_magnet: u64,
    /// The no-magnet test's threshold (χ²/n), once the tracker is made.
    no_magnet_threshold: Option<f64>,
    not_converged: u64,
    /// Frames taken into the start's baseline (--baseline-seconds), and what it did.
    baseline: u64,
    baseline_summary: Option<magcal_core::tracking::BaselineSummary>,
    /// Frames that could not be located (the message of the first is kept).
    unlocated: u64,
    first_unlocated: Option<String>,
    /// Frames of another array (another sensor count), refused (the first message is kept).
    refused: u64,
    first_refused: Option<String>,
    /// Datagrams the OS refused (no listener, full buffer).
    unsent: u64,
    /// Frames waiting in the source's channel when one was taken, at most: 0–1 means the
    /// locator kept up.
    max_queued: usize,
    latency: LatencyHistogram,
    stats: SourceStats,
    elapsed_s: f64,
}

impl Outcome {
    fn new() -> Outcome {
        Outcome {
            frames: 0,
            fixes: 0,
            no_magnet: 0,
            no_magnet_threshold: None,
            not_converged: 0,
            baseline: 0,
            baseline_summary: None,
            unlocated: 0,
            first_unlocated: None,
            refused: 0,
            first_refused: None,
            unsent: 0,
            max_queued: 0,
            latency: LatencyHistogram::new(),
            stats: SourceStats::default(),
            elapsed_s: 0.0,
        }
    }

    fn summary(&self) -> String {
        let ms = |q: f64| {
            self.latency
                .quantile_s(q)
                .map_or("–".to_string(), |s| format!("{:.2}", s * 1e3))
        };
        let s = &self.stats;
        let mut text = format!(
            "magcal track: {} frames in {:.1} s: {} fixes, {} no magnet, {} not converged, {} \
             not located; dropped {} (host too slow), lost {} (sequence gaps on the link), {} \
             checksum failures; latency arrival→fix p50 {} ms, p99 {} ms, max {:.2} ms; at most \
             {} frames queued",
            self.frames,
            self.elapsed_s,
            self.fixes,
            self.no_magnet,
            self.not_converged,
            self.unlocated,
            s.dropped_frames,
            s.lost_frames,
            s.crc_errors,
            ms(0.5),
            ms(0.99),
            self.latency.max_s * 1e3,
            self.max_queued
        );
        if let Some(threshold) = self.no_magnet_threshold {
            text.push_str(&format!(
                "; \"no magnet\" below χ²/n {threshold:.0} (the noise level, or far below the \
                 weakest magnet in the working volume)"
            ));
        }
        if self.baseline > 0 {
            match &self.baseline_summary {
                Some(b) => text.push_str(&format!(
                    "; baseline of {} frames ({:.1} s) moved the offsets by {:.1} counts rms",
                    b.frames, b.seconds, b.offset_change_rms_counts
                )),
                None => text.push_str(&format!(
                    "; the baseline was not finished ({} frames)",
                    self.baseline
                )),
            }
        }
        if self.unsent > 0 {
            text.push_str(&format!("; {} datagrams not sent", self.unsent));
        }
        if let Some(e) = &self.first_refused {
            text.push_str(&format!(
                "; {} frames refused, not the array's: {e}",
                self.refused
            ));
        }
        if let Some(e) = &self.first_unlocated {
            text.push_str(&format!("; first frame not located: {e}"));
        }
        text
    }
}

/// Where fixes go.
enum Sink {
    Stdout(std::io::StdoutLock<'static>),
    Udp { socket: UdpSocket, to: SocketAddr },
}

impl Sink {
    /// Writes one fix; a closed stdout is an error, a refused datagram is counted.
    fn send(&mut self, line: &str, outcome: &mut Outcome) -> anyhow::Result<()> {
        match self {
            Sink::Stdout(out) => {
                // Flushed per fix: the consumer is live.
                writeln!(out, "{line}")
                    .and_then(|()| out.flush())
                    .context("cannot write to stdout")?;
            }
            Sink::Udp { socket, to } => {
                if socket.send_to(line.as_bytes(), *to).is_err() {
                    outcome.unsent += 1;
                }
            }
        }
        Ok(())
    }
}

/// Frames with the moment they left the serial reader: a thread that only waits on the
/// source's channel stamps each as it arrives, so the latency includes any wait in the queue.
/// It ends when either channel closes.
fn stamp_arrivals(
    frames: crossbeam_channel::Receiver<Frame>,
) -> anyhow::Result<crossbeam_channel::Receiver<(Frame, Instant)>> {
    let (tx, rx) = crossbeam_channel::bounded(FRAME_CHANNEL_CAPACITY);
    std::thread::Builder::new()
        .name("track-arrivals".into())
        .spawn(move || {
            loop {
                match frames.recv_timeout(Duration::from_millis(100)) {
                    // Blocks when the locator is behind: the source's own channel then fills,
                    // and the source drops and counts frames.
                    Ok(frame) => {
                        if tx.send((frame, Instant::now())).is_err() {
                            break;
                        }
                    }
                    Err(crossbeam_channel::RecvTimeoutError::Timeout) => {}
                    Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
                }
            }
        })
        .context("cannot start the arrival thread")?;
    Ok(rx)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut outcome = Outcome::new();
    let result = track(&args, &mut outcome);
    eprintln!("{}", outcome.summary());
    result?;
    if outcome.frames == 0 {
        bail!("{}: no frame arrived", args.port);
    }
    if outcome.refused == outcome.frames
        && let Some(e) = &outcome.first_refused
    {
        bail!("every frame was refused: {e}");
    }
    let magnet_frames = outcome.frames - outcome.no_magnet - outcome.refused - outcome.baseline;
    if magnet_frames > 0 && outcome.fixes == 0 {
        bail!(
            "a magnet was present in {magnet_frames} frames but none was located (the bundle \
             does not describe this array, or the magnet is outside the working volume)"
        );
    }
    Ok(())
}

fn track(args: &Args, outcome: &mut Outcome) -> anyhow::Result<()> {
    let array = load_array(Some(&args.bundle), args.rig.as_deref())?;
    let sensors = array.model.sensors.len();
    let rezero = ReZeroOptions {
        follow_no_magnet: args.follow_no_magnet,
        time_constant_s: args.rezero_time_constant,
        estimate_background: args.estimate_background,
        ..ReZeroOptions::default()
    };
    let mut tracker = array
        .tracker(rezero, args.baseline_seconds)
        .with_context(|| format!("cannot track with {}", args.bundle.display()))?;
    tracker.set_source_name(&args.port);
    outcome.no_magnet_threshold = Some(tracker.no_magnet_threshold());
    let mut sink = match args.udp {
        Some(to) => {
            let local: SocketAddr = if to.is_ipv4() {
                ([0, 0, 0, 0], 0).into()
            } else {
                (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
            };
            let socket = UdpSocket::bind(local).context("cannot open a UDP socket")?;
            Sink::Udp { socket, to }
        }
        None => Sink::Stdout(std::io::stdout().lock()),
    };
    catch_interrupts();
    // A port that cannot be opened is a clear error now, not a retry loop.
    let mut config = match &args.rig {
        Some(path) => SerialConfig::for_rig(&args.port, &Rig::load(path)?),
        None => SerialConfig::new(&args.port),
    };
    config.baud_rate = args.baud.unwrap_or(config.baud_rate);
    config.sensor_count =
        magcal_core::acquisition::link_decoder::sensor_count_for_array(&config.link, sensors);
    drop(open_port(&args.port, config.baud_rate)?);
    let source = SerialSource::open(config).map_err(|e| anyhow!("{e}"))?;
    let arrivals = stamp_arrivals(source.frames().clone())?;
    if args.udp.is_none() && args.format == Format::Csv {
        sink.send(CSV_HEADER, outcome)?;
    }
    let start = Instant::now();
    let deadline = args.seconds.map(|s| start + Duration::from_secs_f64(s));
    let timeout = Duration::from_secs_f64(args.timeout);
    let mut last_frame = start;
    let result = loop {
        if INTERRUPTED.load(Ordering::Relaxed) || deadline.is_some_and(|d| Instant::now() >= d) {
            break Ok(());
        }
        let (frame, arrived) = match arrivals.recv_timeout(Duration::from_millis(50)) {
            Ok(stamped) => stamped,
            Err(crossbeam_channel::RecvTimeoutError::Timeout) => {
                if last_frame.elapsed() >= timeout {
                    let status = source.status();
                    let why = match status.state {
                        LinkState::Error(message) => message,
                        LinkState::Disconnected => format!("{}: disconnected", args.port),
                        _ => format!("{}: connected but no frames arrive", args.port),
                    };
                    break Err(anyhow!(
                        "no frame for {} s after {} frames: {why}",
                        args.timeout,
                        outcome.frames
                    ));
                }
                continue;
            }
            Err(crossbeam_channel::RecvTimeoutError::Disconnected) => {
                break Err(anyhow!("{}: the reader stopped unexpectedly", args.port));
            }
        };
        last_frame = Instant::now();
        outcome.frames += 1;
        outcome.max_queued = outcome
            .max_queued
            .max(arrivals.len() + source.frames().len());
        let t_s = arrived.duration_since(start).as_secs_f64();
        let fix = match tracker.locate_frame(&frame, t_s) {
            Ok(fix) => fix,
            Err(e @ magcal_core::tracking::TrackingError::WrongSensorCount { .. }) => {
                outcome.refused += 1;
                outcome.first_refused.get_or_insert_with(|| e.to_string());
                continue;
            }
            Err(e) => {
                outcome.unlocated += 1;
                outcome.first_unlocated.get_or_insert_with(|| e.to_string());
                continue;
            }
        };
        match fix.state {
            FixState::Fix => outcome.fixes += 1,
            FixState::NoMagnet => outcome.no_magnet += 1,
            FixState::NotConverged => outcome.not_converged += 1,
            FixState::Baseline => outcome.baseline += 1,
        }
        if outcome.baseline_summary.is_none() {
            outcome.baseline_summary = tracker.last_baseline().cloned();
        }
        let line = match args.format {
            Format::Jsonl => fix.to_json_line(),
            Format::Csv => fix.csv_row(),
        };
        if let Err(e) = sink.send(&line, outcome) {
            break Err(e);
        }
        outcome.latency.add(arrived.elapsed().as_secs_f64());
    };
    outcome.elapsed_s = start.elapsed().as_secs_f64();
    outcome.stats = source.status().stats;
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_udp_host_name_is_resolved() {
        let a = udp_address("localhost:9870").unwrap();
        assert!(a.ip().is_loopback(), "{a}");
        assert_eq!(a.port(), 9870);
        assert_eq!(
            udp_address("127.0.0.1:9870").unwrap(),
            "127.0.0.1:9870".parse().unwrap()
        );
        assert_eq!(udp_address("[::1]:5").unwrap(), "[::1]:5".parse().unwrap());
        let e = udp_address("localhost").unwrap_err();
        assert!(e.contains("`localhost` is not a HOST:PORT"), "{e}");
    }

    #[test]
    fn latency_quantiles_come_from_the_histogram() {
        let mut h = LatencyHistogram::new();
        assert_eq!(h.quantile_s(0.5), None);
        for i in 1..=100 {
            h.add(i as f64 * 1e-4);
        }
        let p50 = h.quantile_s(0.5).unwrap();
        assert!((p50 - 50e-4).abs() <= LATENCY_BIN_S + 1e-12, "{p50}");
        let p99 = h.quantile_s(0.99).unwrap();
        assert!((p99 - 99e-4).abs() <= LATENCY_BIN_S + 1e-12, "{p99}");
        h.add(1.0);
        assert_eq!(h.quantile_s(1.0), Some(1.0));
    }
}

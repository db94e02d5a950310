//! `magcal record`: frames from a serial port to a CSV (and optionally the raw bytes).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};

use crate::acquisition::frame::Frame;
use crate::acquisition::serial::{DEFAULT_BAUD_RATE, SerialConfig, SerialSource};
use crate::acquisition::source::{FrameSource, LinkState, SourceStats};

/// Record frames from the array's serial port: one CSV row per good frame
/// (`seq,t_us,` then the 3n counts in SPEC order), and a summary of the link's health.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("amount").required(true).args(["frames", "seconds"])))]
pub struct Args {
    /// Serial port to read (e.g. /dev/ttyUSB0, or the path `magcal device --pty` printed).
    #[arg(long)]
    pub port: String,
    #[arg(long, default_value_t = DEFAULT_BAUD_RATE)]
    pub baud: u32,
    /// Stop after this many good frames.
    #[arg(long)]
    pub frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub seconds: Option<f64>,
    /// The CSV to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Also keep the raw bytes exactly as they arrived (replayable).
    #[arg(long)]
    pub raw: Option<PathBuf>,
    /// Print the counters as one JSON object on the last line of stdout.
    #[arg(long)]
    pub json: bool,
    /// Give up when no frame has arrived for this many seconds.
    #[arg(long, default_value_t = 5.0)]
    pub timeout: f64,
}

/// The `--json` line. Field order is part of the interface.
#[derive(Debug, serde::Serialize)]
struct JsonSummary {
    frames: u64,
    crc_errors: u64,
    lost: u64,
    resyncs: u64,
    discarded_bytes: u64,
}

struct CsvOut {
    path: PathBuf,
    out: BufWriter<File>,
    channels: Option<usize>,
    rows: u64,
    line: String,
}

impl CsvOut {
    fn write(&mut self, frame: &Frame) -> anyhow::Result<()> {
        let channels = frame.counts.len();
        match self.channels {
            None => {
                let mut header = String::from("seq,t_us");
                for s in 1..=channels / 3 {
                    for a in ["x", "y", "z"] {
                        header.push_str(&format!(",s{s:02}_{a}"));
                    }
                }
                writeln!(self.out, "{header}")
                    .with_context(|| format!("writing {}", self.path.display()))?;
                self.channels = Some(channels);
            }
            Some(n) if n != channels => bail!(
                "frame seq {} has {} sensors but earlier frames had {}; stopping",
                frame.seq,
                channels / 3,
                n / 3
            ),
            Some(_) => {}
        }
        use std::fmt::Write as _;
        self.line.clear();
        let _ = write!(self.line, "{},{}", frame.seq, frame.device_time_us);
        for c in &frame.counts {
            let _ = write!(self.line, ",{c}");
        }
        writeln!(self.out, "{}", self.line)
            .with_context(|| format!("writing {}", self.path.display()))?;
        self.rows += 1;
        Ok(())
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(s) = args.seconds
        && !(s.is_finite() && s > 0.0)
    {
        bail!("--seconds {s}: must be a positive number");
    }
    if args.frames == Some(0) {
        bail!("--frames 0: nothing to record");
    }
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        bail!(
            "--timeout {}: must be a positive number of seconds",
            args.timeout
        );
    }
    let file =
        File::create(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut csv = CsvOut {
        path: args.out.clone(),
        out: BufWriter::new(file),
        channels: None,
        rows: 0,
        line: String::new(),
    };
    let mut config = SerialConfig::new(&args.port);
    config.baud_rate = args.baud;
    config.raw_log = args.raw.clone();
    let source = SerialSource::open(config)?;

    let start = Instant::now();
    let deadline = args.seconds.map(|s| start + Duration::from_secs_f64(s));
    let timeout = Duration::from_secs_f64(args.timeout);
    let mut last_frame = start;
    'recording: loop {
        if deadline.is_some_and(|d| Instant::now() >= d) {
            break;
        }
        match source.frames().recv_timeout(Duration::from_millis(100)) {
            Ok(frame) => {
                last_frame = Instant::now();
                csv.write(&frame)?;
                if args.frames.is_some_and(|n| csv.rows >= n) {
                    break 'recording;
                }
            }
            Err(crossbeam_channel::RecvTimeoutError::Timeout) => {}
            Err(crossbeam_channel::RecvTimeoutError::Disconnected) => {
                bail!("{}: the reader stopped unexpectedly", args.port)
            }
        }
        if last_frame.elapsed() >= timeout {
            let status = source.status();
            let why = match status.state {
                LinkState::Error(m) => m,
                LinkState::Disconnected => format!("{}: disconnected", args.port),
                LinkState::Stalled => format!("{}: connected but no frames arrive", args.port),
                other => format!("{}: {other:?}", args.port),
            };
            bail!(
                "no frame for {:.1} s after {} rows: {why}",
                args.timeout,
                csv.rows
            );
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    let mut status = source.status();
    // Dropping the source stops its thread and flushes the raw log: take its size after.
    drop(source);
    if let Some(raw) = &mut status.stats.raw_log {
        raw.bytes = std::fs::metadata(&raw.path).map_or(raw.bytes, |m| m.len());
    }
    csv.out
        .flush()
        .with_context(|| format!("writing {}", args.out.display()))?;
    print_summary(&args, csv.rows, elapsed, &status.stats);
    if let Some(raw) = &status.stats.raw_log
        && let Some(e) = &raw.error
    {
        bail!("raw log {}: {e}", raw.path.display());
    }
    Ok(())
}

fn print_summary(args: &Args, rows: u64, elapsed_s: f64, s: &SourceStats) {
    println!(
        "recorded {rows} frames in {elapsed_s:.2} s ({:.1} frames/s) to {}",
        rows as f64 / elapsed_s.max(1e-9),
        args.out.display()
    );
    if let Some(raw) = &s.raw_log {
        println!("raw bytes: {} to {}", raw.bytes, raw.path.display());
    }
    println!(
        "link: {} bytes, {} CRC errors, {} version errors, {} size errors, {} resyncs, {} \
         discarded bytes",
        s.bytes, s.crc_errors, s.version_errors, s.size_errors, s.resyncs, s.discarded_bytes
    );
    println!(
        "frames: {} lost (sequence gaps), {} duplicates, {} dropped by the host, {} reconnects",
        s.lost_frames, s.duplicate_frames, s.dropped_frames, s.reconnects
    );
    if args.json {
        let summary = JsonSummary {
            frames: rows,
            crc_errors: s.crc_errors,
            lost: s.lost_frames,
            resyncs: s.resyncs,
            discarded_bytes: s.discarded_bytes,
        };
        match serde_json::to_string(&summary) {
            Ok(line) => println!("{line}"),
            Err(e) => eprintln!("magcal record: cannot format the JSON summary: {e}"),
        }
    }
}

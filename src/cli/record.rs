//! `magcal record`: frames from a serial port to a CSV (and optionally the raw bytes).
//!
//! Nothing is created or replaced before the port has opened, existing files are kept unless
//! `--force`, and both files are written beside their targets (`NAME.partial-PID`) and
//! renamed over them at the end, also after a failure mid-recording (what was recorded is
//! kept; Ctrl-C counts as such a failure). The exit status is 0 only when everything asked
//! for was recorded; the `--json` summary is printed on every exit path, with an `error` field
//! when the recording failed. After a crash, `NAME.partial-PID` holds what was recorded up to
//! about a second before.
//!
//! With `--session DIR --step N` the recorded frames are also the capture of step N: the
//! capture check of the workbench (`magcal_core::capture_check`, SPEC §5.1) decides whether they
//! are that step's, and they are filed into the session only then, or with `--accept-mismatch`
//! (the session notes it in `capture_checks.csv`). A freehand step (SPEC §5.2) is kept by the
//! freehand recorder's rule instead, each kept capture filed as it is kept.

use crate::cli::output::{self, outln};
use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};

use crate::cli::bounds;
use magcal_core::acquisition::frame::Frame;
use magcal_core::acquisition::serial::{SerialConfig, SerialError, SerialSource, open_port};
use magcal_core::acquisition::source::{FrameSource, LinkState, SourceStats, SourceStatus};
use magcal_core::atomic_file::{
    PartialFile, Target, commit_partial, refuse_existing, refuse_overwriting_inputs,
};
use magcal_core::rig::{LinkFormat, Rig};
use magcal_core::session::Session;

/// Record frames from the array's serial port: one CSV row per good frame
/// (`seq,t_us,` then the 3n counts in SPEC order), and a summary of the link's health.
///
/// With --rig, the port is read as the rig's [link] says (v1 frames or text lines; a text
/// line's frame is numbered by arrival and stamped with its arrival time).
///
/// Exits 0 only when it recorded what was asked (--frames frames, or frames for --seconds
/// seconds without a gap of --timeout). Frames whose sensor count differs from the first
/// frame's are counted and skipped. Ctrl-C stops early: what was recorded is kept, and the
/// exit status is non-zero.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("amount").required(true).args(["frames", "seconds"])))]
pub struct Args {
    /// Serial port to read (e.g. /dev/ttyUSB0, or the path `magcal device --pty` printed).
    #[arg(long)]
    pub port: String,
    /// Rig file whose [link] says what the port sends (default: the built-in rig, v1 frames
    /// of any size).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Baud rate (50 … 12000000; default: the rig's [link] baud, 921600 without --rig).
    #[arg(long, value_parser = clap::value_parser!(u32).range(bounds::MIN_BAUD..=bounds::MAX_BAUD))]
    pub baud: Option<u32>,
    /// Stop after this many good frames.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=bounds::MAX_FRAMES))]
    pub frames: Option<u64>,
    /// Stop after this many seconds (at most a week).
    #[arg(long, value_parser = bounds::seconds)]
    pub seconds: Option<f64>,
    /// The CSV to write (refused if it exists, unless --force; `-` for standard output, the
    /// summary then goes to stderr; a FIFO or a character device is written straight through).
    #[arg(long)]
    pub out: PathBuf,
    /// Also keep the raw bytes exactly as they arrived (replayable; refused if it exists,
    /// unless --force).
    #[arg(long)]
    pub raw: Option<PathBuf>,
    /// Replace existing --out and --raw files (only once something was recorded).
    #[arg(long)]
    pub force: bool,
    /// Print the counters as one JSON object on the last line of stdout.
    #[arg(long)]
    pub json: bool,
    /// Give up when no frame has arrived for this many seconds (at most a week).
    #[arg(long, default_value_t = 5.0, value_parser = bounds::seconds)]
    pub timeout: f64,
    /// A session folder: the recorded frames are also filed there as the capture of --step,
    /// once the capture check says they are that step's (a baseline without a magnet's field,
    /// a pose with the magnet where the step puts it: the workbench's rule). The port is read
    /// as the session's rig says.
    #[arg(long, requires = "step", conflicts_with = "rig")]
    pub session: Option<PathBuf>,
    /// The step of --session to file the frames under, numbered as on the Protocol screen
    /// (1 is the first).
    #[arg(long, requires = "session", value_parser = clap::value_parser!(u32).range(1..))]
    pub step: Option<u32>,
    /// File the capture even when the check says the frames are not the step's; the session
    /// notes it (capture_checks.csv).
    #[arg(long, requires = "session")]
    pub accept_mismatch: bool,
    /// The check's pose tolerance, mm: a magnet located farther than this from the step's
    /// pose is not the step's.
    #[arg(long, value_name = "MM",
          default_value_t = magcal_core::capture_check::PoseTolerance::default().position_mm,
          value_parser = bounds::pose_tolerance_mm)]
    pub pose_tolerance_mm: f64,
    /// The same for the magnet's direction, degrees.
    #[arg(long, value_name = "DEG",
          default_value_t = magcal_core::capture_check::PoseTolerance::default().angle_deg,
          value_parser = bounds::pose_tolerance_deg)]
    pub pose_tolerance_deg: f64,
}

/// The `--json` line. Field order is part of the interface; `other_size` and `error` appear
/// only when not zero / when the recording failed, `discarded_lines` only for a text link.
#[derive(Debug, serde::Serialize)]
struct JsonSummary<'a> {
    frames: u64,
    crc_errors: u64,
    lost: u64,
    resyncs: u64,
    discarded_bytes: u64,
    /// Text link: lines that were not frames (garbage, partial, wrong count, …).
    #[serde(skip_serializing_if = "Option::is_none")]
    discarded_lines: Option<u64>,
    /// Frames skipped because their sensor count differed from the first frame's.
    #[serde(skip_serializing_if = "is_zero")]
    other_size: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<&'a str>,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// What a recording got, however it ended.
#[derive(Default)]
struct Outcome {
    /// The port opened: the link summary means something.
    started: bool,
    rows: u64,
    elapsed_s: f64,
    stats: SourceStats,
    /// Sensor count of the frames written.
    sensors: Option<usize>,
    /// Frames skipped, by sensor count.
    other_size: BTreeMap<usize, u64>,
    /// Files written (renamed into place).
    written: Vec<(PathBuf, String)>,
    /// Size of the raw log as written.
    raw_bytes: u64,
    /// The rig's link is text: lines are counted, not frames' bytes.
    text_link: bool,
    /// With --session: the frames averaged for the step's capture.
    capture: Option<magcal_core::acquisition::capture::PoseCapture>,
    /// With --session: what the capture check said.
    check: Option<String>,
    /// With --session: where the capture was filed.
    filed: Option<String>,
    /// With --session and a freehand step: the captures kept and filed as they come.
    freehand: Option<FreehandFiling>,
}

/// A freehand step recorded headlessly (SPEC §5.2): each kept capture is filed into the
/// session as it is kept, so a crash loses at most the capture in progress.
struct FreehandFiling {
    session: Session,
    step: usize,
    recorder: magcal_core::freehand::FreehandRecorder,
    start: Instant,
    filed: usize,
}

impl FreehandFiling {
    fn new(session: Session, step: usize) -> anyhow::Result<FreehandFiling> {
        let settings = session.protocol.freehand.with_context(|| {
            format!(
                "--step {}: the session's protocol has no freehand settings",
                step + 1
            )
        })?;
        // The blur rule weighs the change between frames against each channel's noise: the
        // latest baseline's spread.
        let captures = session.effective_captures();
        let noise = captures
            .baselines()
            .filter_map(|b| b.std_counts.clone())
            .last()
            .with_context(|| {
                format!(
                    "--step {}: capture the baseline (with its spread) before the freehand step: \
                     the blur rule needs each channel's noise",
                    step + 1
                )
            })?;
        let frames = session.protocol.steps[step].frames;
        Ok(FreehandFiling {
            recorder: magcal_core::freehand::FreehandRecorder::new(settings, frames, &noise)?,
            session,
            step,
            start: Instant::now(),
            filed: 0,
        })
    }

    fn push(&mut self, frame: &Frame) -> anyhow::Result<()> {
        let counts: Vec<f64> = frame.counts.iter().map(|&c| f64::from(c)).collect();
        let t_s = self.start.elapsed().as_secs_f64();
        if let magcal_core::freehand::FrameVerdict::Kept(mut capture) =
            self.recorder.push(&counts, t_s)?
        {
            // The session stamps it with its own clock.
            capture.t_s = None;
            self.session
                .append_capture(Some(self.step), capture)
                .with_context(|| format!("--session {}", self.session.dir().display()))?;
            self.filed += 1;
        }
        Ok(())
    }

    fn summary(&self) -> String {
        let stats = self.recorder.stats();
        format!(
            "filed {} freehand captures under step {} of {} ({} of {} frames blurred)",
            self.filed,
            self.step + 1,
            self.session.dir().display(),
            stats.blurred,
            stats.frames
        )
    }
}

impl Outcome {
    fn other_size_total(&self) -> u64 {
        self.other_size.values().sum()
    }
}

/// The CSV being recorded.
struct CsvOut {
    file: PartialFile,
    line: String,
}

impl CsvOut {
    fn write(&mut self, frame: &Frame, outcome: &mut Outcome) -> anyhow::Result<()> {
        use std::fmt::Write as _;
        let sensors = frame.counts.len() / 3;
        match outcome.sensors {
            None => {
                let mut header = String::from("seq,t_us");
                for s in 1..=sensors {
                    for a in ["x", "y", "z"] {
                        let _ = write!(header, ",s{s:02}_{a}");
                    }
                }
                header.push('\n');
                self.file.write_all(header.as_bytes())?;
                outcome.sensors = Some(sensors);
            }
            Some(n) if n != sensors => {
                *outcome.other_size.entry(sensors).or_default() += 1;
                return Ok(());
            }
            Some(_) => {}
        }
        self.line.clear();
        let _ = write!(self.line, "{},{}", frame.seq, frame.device_time_us);
        for c in &frame.counts {
            let _ = write!(self.line, ",{c}");
        }
        self.line.push('\n');
        self.file.write_all(self.line.as_bytes())?;
        outcome.rows += 1;
        Ok(())
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut outcome = Outcome::default();
    let result = open_session(&args).and_then(|target| {
        let rig = match &target {
            Some((session, _)) => Some(session.rig.clone()),
            None => load_rig(&args)?,
        };
        outcome.text_link = rig
            .as_ref()
            .is_some_and(|r| r.link.format == LinkFormat::Text);
        let mut target = target;
        let freehand_step = target.as_ref().is_some_and(|(session, step)| {
            session.protocol.steps[*step].kind == magcal_core::protocol::StepKind::Freehand
        });
        if freehand_step && let Some((session, step)) = target.take() {
            outcome.freehand = Some(FreehandFiling::new(session, step)?);
        }
        if let Some((session, step)) = &target {
            let s = &session.protocol.steps[*step];
            outcome.capture = Some(magcal_core::acquisition::capture::PoseCapture::new(
                s.kind,
                s.pose,
                u32::MAX,
                session.rig.sensor_count(),
            ));
        }
        let recorded = record(&args, rig.as_ref(), &mut outcome);
        if let Some(f) = &outcome.freehand {
            outcome.filed = Some(f.summary());
        }
        recorded?;
        match target {
            Some((session, step)) => file_capture(&args, session, step, &mut outcome),
            None => Ok(()),
        }
    });
    let error = result.as_ref().err().map(|e| format!("{e:#}"));
    let printed = print_summary(&args, &outcome, error.as_deref());
    match (result, printed) {
        (result, Ok(())) => result,
        (Ok(()), Err(p)) => Err(p.into()),
        // Both: the recording's error, and why its summary is missing.
        (Err(e), Err(p)) => Err(e.context(p.to_string())),
    }
}

/// With --session: the session and the step (from 0), refused before the port is touched when
/// the step is not in its protocol or the session needs a repair.
fn open_session(args: &Args) -> anyhow::Result<Option<(Session, usize)>> {
    let (Some(dir), Some(step)) = (&args.session, args.step) else {
        return Ok(None);
    };
    let session = Session::open(dir).context("--session")?;
    let count = session.protocol.steps.len();
    let index = step as usize - 1;
    if index >= count {
        bail!(
            "--step {step}: the session {} has {count} steps (1 … {count})",
            dir.display()
        );
    }
    if session.needs_repair() {
        bail!(
            "--session {}: it has a torn or damaged line; repair it first (open it in the \
             workbench, Repair)",
            dir.display()
        );
    }
    Ok(Some((session, index)))
}

/// Checks the recorded frames against the step (the workbench's rule) and files them as its
/// capture, or refuses naming what the check saw (`--accept-mismatch` files them anyway, noted
/// in the session).
fn file_capture(
    args: &Args,
    mut session: Session,
    step: usize,
    outcome: &mut Outcome,
) -> anyhow::Result<()> {
    use magcal_core::capture_check::{CaptureChecker, PoseTolerance, Reading, Verdict};
    let Some(capture) = outcome.capture.take() else {
        return Ok(());
    };
    let capture = capture.finish().context("the step's capture")?;
    let tolerance = PoseTolerance::new(args.pose_tolerance_mm, args.pose_tolerance_deg)?;
    let mut checker = CaptureChecker::for_session(&session, tolerance)?;
    let result = checker.check_session_step(&session, step, &Reading::of_capture(&capture));
    outcome.check = Some(result.verdict.message().to_string());
    let label = session.protocol.steps[step].label.clone();
    let against = match &result.verdict {
        Verdict::Mismatch(message) if !args.accept_mismatch => bail!(
            "not filed under step {} ({label}) of {}: {message} (--accept-mismatch files it \
             anyway)",
            step + 1,
            session.dir().display()
        ),
        Verdict::Mismatch(message) => Some(message.clone()),
        _ => None,
    };
    let frames = capture.n_frames;
    let row = session
        .append_capture(Some(step), capture)
        .with_context(|| format!("--session {}", session.dir().display()))?;
    if let Some(message) = &against {
        session
            .note_capture_override(row, step, message)
            .with_context(|| format!("--session {}", session.dir().display()))?;
    }
    outcome.filed = Some(format!(
        "filed {frames} frames as row {} of {} under step {} ({label}){}",
        row + 1,
        session
            .dir()
            .join(magcal_core::session::CAPTURES_FILE)
            .display(),
        step + 1,
        if against.is_some() {
            ", against the capture check (noted in capture_checks.csv)"
        } else {
            ""
        }
    ));
    Ok(())
}

fn load_rig(args: &Args) -> anyhow::Result<Option<Rig>> {
    args.rig
        .as_deref()
        .map(|p| Rig::load_or_default(Some(p)).context("--rig"))
        .transpose()
}

fn record(args: &Args, rig: Option<&Rig>, outcome: &mut Outcome) -> anyhow::Result<()> {
    // Refuse before touching anything: existing outputs, a session's own files (even with
    // --force), one file given twice.
    refuse_existing(&args.out, args.force)?;
    refuse_session_file(&args.out)?;
    if let Some(raw) = &args.raw {
        refuse_existing(raw, args.force)?;
        refuse_session_file(raw)?;
        if same_file(raw, &args.out) {
            bail!(
                "--out and --raw are the same file ({}); give two different files",
                args.out.display()
            );
        }
    }
    catch_interrupts();
    let mut config = match rig {
        Some(rig) => SerialConfig::for_rig(&args.port, rig),
        None => SerialConfig::new(&args.port),
    };
    if let Some(baud) = args.baud {
        config.baud_rate = baud;
    }
    // The port opens before anything is created. The reader thread opens it again.
    drop(open_port(&args.port, config.baud_rate).map_err(|e| open_error(&args.port, e))?);

    let mut csv = CsvOut {
        file: output::partial(&args.out)?,
        line: String::new(),
    };
    // A FIFO or a device (`--raw /dev/null`) is written straight through by the reader: no
    // partial file beside it, nothing renamed over it.
    let raw_stream = match &args.raw {
        Some(raw) => magcal_core::atomic_file::target_kind(raw)? == Target::Stream,
        None => false,
    };
    let raw_partial = match &args.raw {
        Some(raw) if raw_stream => Some(raw.clone()),
        Some(raw) => match create_raw_partial(raw) {
            Ok(p) => Some(p),
            Err(e) => {
                let _ = csv.file.discard();
                return Err(e);
            }
        },
        None => None,
    };
    config.raw_log = raw_partial.clone();
    let source = SerialSource::open(config);
    outcome.started = source.is_ok();
    let recorded = match &source {
        Ok(source) => receive(args, source, &mut csv, outcome),
        Err(e) => Err(anyhow!("{e}")),
    };
    let status = source.as_ref().ok().map(FrameSource::status);
    // Dropping the source stops its thread and flushes (and syncs) the raw log.
    drop(source);
    if let Some(status) = status {
        outcome.stats = status.stats;
    }

    // Keep what was recorded, whatever happened; leave existing files alone otherwise.
    let mut errors: Vec<anyhow::Error> = recorded.err().into_iter().collect();
    if outcome.rows > 0 {
        match csv.file.commit() {
            Ok(()) => outcome
                .written
                .push((args.out.clone(), format!("{} frames", outcome.rows))),
            Err(e) => errors.push(e.into()),
        }
    } else if let Err(e) = csv.file.discard() {
        errors.push(e.into());
    }
    if let (Some(raw), Some(partial)) = (&args.raw, &raw_partial) {
        let bytes = if raw_stream {
            outcome.stats.raw_log.as_ref().map_or(0, |r| r.bytes)
        } else {
            std::fs::metadata(partial).map_or(0, |m| m.len())
        };
        outcome.raw_bytes = bytes;
        if raw_stream {
            outcome
                .written
                .push((raw.clone(), format!("{bytes} raw bytes")));
        } else if bytes > 0 {
            match commit_partial(partial, raw) {
                Ok(()) => outcome
                    .written
                    .push((raw.clone(), format!("{bytes} raw bytes"))),
                Err(e) => errors.push(e.into()),
            }
        } else {
            let _ = std::fs::remove_file(partial);
        }
        if let Some(e) = outcome.stats.raw_log.as_ref().and_then(|r| r.error.clone()) {
            errors.push(anyhow!("raw log {}: {e}", raw.display()));
        }
    }
    if errors.is_empty() {
        return Ok(());
    }
    // A reader of `--out -` that went away ends the recording quietly (see cli::output).
    if let Some(i) = errors.iter().position(output::is_broken_pipe) {
        return Err(errors.swap_remove(i));
    }
    let mut message: Vec<String> = errors.iter().map(|e| format!("{e:#}")).collect();
    if !outcome.written.is_empty() {
        let files: Vec<String> = outcome
            .written
            .iter()
            .map(|(p, what)| format!("{what} in {}", p.display()))
            .collect();
        message.push(format!("kept what was recorded: {}", files.join(", ")));
    }
    Err(anyhow!("{}", message.join("; ")))
}

/// Set by SIGINT / SIGTERM while recording: stop, keep what was recorded, exit non-zero.
pub(crate) static INTERRUPTED: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
extern "C" fn on_signal(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::Relaxed);
}

/// Ctrl-C (and a plain `kill`) end the recording through the normal path, so the files are
/// renamed into place and the summary printed.
pub(crate) fn catch_interrupts() {
    #[cfg(unix)]
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        libc::signal(libc::SIGINT, handler);
        libc::signal(libc::SIGTERM, handler);
    }
}

/// How often the CSV's buffered rows are handed to the OS (what a crash can lose).
const CSV_FLUSH_INTERVAL: Duration = Duration::from_secs(1);

/// Reads frames until the amount asked for is recorded, or fails.
fn receive(
    args: &Args,
    source: &SerialSource,
    csv: &mut CsvOut,
    outcome: &mut Outcome,
) -> anyhow::Result<()> {
    let start = Instant::now();
    let deadline = args.seconds.map(|s| start + Duration::from_secs_f64(s));
    let timeout = Duration::from_secs_f64(args.timeout);
    let mut last_frame = start;
    // The counters when the last good frame arrived: what came after it is what went wrong.
    let mut at_last_frame: Option<SourceStats> = None;
    let mut last_flush = start;
    let result = loop {
        if INTERRUPTED.load(Ordering::Relaxed) {
            break Err(anyhow!("interrupted after {} frames", outcome.rows));
        }
        if last_flush.elapsed() >= CSV_FLUSH_INTERVAL {
            last_flush = Instant::now();
            if let Err(e) = csv.file.flush() {
                break Err(e.into());
            }
        }
        if deadline.is_some_and(|d| Instant::now() >= d) {
            if outcome.rows == 0 {
                break Err(anyhow!(
                    "no frame recorded in {} s: {}",
                    args.seconds.unwrap_or_default(),
                    why_no_frames(
                        &args.port,
                        outcome.text_link,
                        &source.status(),
                        source.sensor_count(),
                        at_last_frame.as_ref()
                    )
                ));
            }
            break Ok(());
        }
        match source.frames().recv_timeout(Duration::from_millis(50)) {
            Ok(frame) => {
                let rows_before = outcome.rows;
                if let Err(e) = csv.write(&frame, outcome) {
                    break Err(e);
                }
                if outcome.rows > rows_before {
                    last_frame = Instant::now();
                    at_last_frame = Some(source.status().stats);
                    // The step's capture (--session) averages the frames recorded.
                    if let Some(capture) = &mut outcome.capture
                        && let Err(e) = capture.push(&frame)
                    {
                        break Err(anyhow!(
                            "{}: {e}; the session's rig does not fit",
                            args.port
                        ));
                    }
                    // A freehand step keeps and files its captures as they come.
                    if let Some(filing) = &mut outcome.freehand
                        && let Err(e) = filing.push(&frame)
                    {
                        break Err(e);
                    }
                }
                if args.frames.is_some_and(|n| outcome.rows >= n) {
                    break Ok(());
                }
            }
            Err(crossbeam_channel::RecvTimeoutError::Timeout) => {}
            Err(crossbeam_channel::RecvTimeoutError::Disconnected) => {
                break Err(anyhow!("{}: the reader stopped unexpectedly", args.port));
            }
        }
        if last_frame.elapsed() >= timeout {
            break Err(anyhow!(
                "no frame for {} s after {} frames: {}",
                args.timeout,
                outcome.rows,
                why_no_frames(
                    &args.port,
                    outcome.text_link,
                    &source.status(),
                    source.sensor_count(),
                    at_last_frame.as_ref()
                )
            ));
        }
    };
    outcome.elapsed_s = start.elapsed().as_secs_f64();
    result
}

/// What the link showed since the last good frame (or since it opened), in words.
fn why_no_frames(
    port: &str,
    text_link: bool,
    status: &SourceStatus,
    rig_sensors: usize,
    at_last_frame: Option<&SourceStats>,
) -> String {
    let now = &status.stats;
    let zero = SourceStats::default();
    let before = at_last_frame.unwrap_or(&zero);
    let bytes = now.bytes.saturating_sub(before.bytes);
    if bytes > 0 && text_link {
        let lines = now.discarded_lines.saturating_sub(before.discarded_lines);
        return format!(
            "{port}: {bytes} bytes received but no line the rig's [link] accepts ({lines} lines \
             discarded: {}); check the baud rate, prefix, separator and sensor count against \
             the first lines the port sends (the workbench's Start screen shows them)",
            now.discarded_by_reason.describe()
        );
    }
    if bytes > 0 {
        let crc = now.crc_errors.saturating_sub(before.crc_errors);
        let version = now.version_errors.saturating_sub(before.version_errors);
        let size = now.size_errors.saturating_sub(before.size_errors);
        let discarded = now.discarded_bytes.saturating_sub(before.discarded_bytes);
        let other = now
            .other_size_frames
            .saturating_sub(before.other_size_frames);
        if let (true, Some(frame_sensors)) = (other > 0, now.other_size_sensors) {
            return format!(
                "{port}: frames carry {frame_sensors} sensors, the rig has {} ({other} such \
                 frames, none recorded): the firmware is built for another array, or --rig is \
                 not its rig file",
                rig_sensors
            );
        }
        let mut text = format!(
            "{port}: {bytes} bytes received but no valid frame ({crc} checksum failures, \
             {version} wrong protocol versions, {size} unusable sensor counts, {discarded} bytes \
             discarded)"
        );
        if crc + version + size > 0 {
            text.push_str(
                "; frames arrive but damaged: a noisy or corrupting link (cable, connector, \
                 grounding) or a device speaking another protocol",
            );
        } else if at_last_frame.is_none() {
            text.push_str(
                "; nothing looked like the start of a v1 frame: wrong baud rate (the firmware \
                 sends at 921600) or not the array's port?",
            );
        }
        return text;
    }
    match &status.state {
        LinkState::Error(message) => message.clone(),
        LinkState::Disconnected => format!("{port}: disconnected"),
        _ => format!("{port}: connected but no bytes arrive"),
    }
}

/// The reason a port cannot be opened; says so when the path is not a serial port at all.
fn open_error(port: &str, e: SerialError) -> anyhow::Error {
    if let SerialError::Io { .. } = &e {
        match std::fs::metadata(port) {
            Ok(m) if m.is_file() => return anyhow!("{port}: a regular file, not a serial port"),
            Ok(m) if m.is_dir() => return anyhow!("{port}: a folder, not a serial port"),
            Ok(_) => {
                let is_terminal = std::fs::File::open(port).is_ok_and(|f| f.is_terminal());
                if !is_terminal {
                    return anyhow!("{port}: not a serial port (a device that is not a terminal)");
                }
            }
            Err(_) => {}
        }
    }
    e.into()
}

/// Creates the raw log's partial file up front, so that a bad --raw path fails before the
/// recording starts (the reader thread then appends to it).
fn create_raw_partial(raw: &Path) -> anyhow::Result<PathBuf> {
    let partial = PartialFile::partial_path(raw);
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&partial)
        .with_context(|| format!("cannot create {}", raw.display()))?;
    Ok(partial)
}

/// Refuses a file that a session folder owns (`SESSION/captures.csv`, …).
fn refuse_session_file(path: &Path) -> anyhow::Result<()> {
    let folder = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if Session::is_session_dir(folder) {
        refuse_overwriting_inputs(path, &[(folder, "a file of the session there")])?;
    }
    Ok(())
}

/// Whether two paths name the same file (also when neither exists yet).
fn same_file(a: &Path, b: &Path) -> bool {
    let canonical = |p: &Path| {
        p.canonicalize().ok().or_else(|| {
            let parent = match p.parent() {
                Some(d) if !d.as_os_str().is_empty() => d,
                _ => Path::new("."),
            };
            Some(parent.canonicalize().ok()?.join(p.file_name()?))
        })
    };
    match (canonical(a), canonical(b)) {
        (Some(x), Some(y)) => x == y,
        _ => a == b,
    }
}

/// Prints the counters: to stdout, or to stderr when the CSV is on stdout (`--out -`).
fn print_summary(
    args: &Args,
    outcome: &Outcome,
    error: Option<&str>,
) -> Result<(), output::StdoutError> {
    let p = output::Printer::beside(&args.out);
    let s = &outcome.stats;
    if outcome.started {
        outln!(p;
            "recorded {} frames in {:.2} s ({:.1} frames/s) to {}",
            outcome.rows,
            outcome.elapsed_s,
            outcome.rows as f64 / outcome.elapsed_s.max(1e-9),
            output::describe(&args.out)
        )?;
        if let Some(raw) = &args.raw {
            outln!(p; "raw bytes: {} to {}", outcome.raw_bytes, raw.display())?;
        }
        outln!(p;
            "link: {} bytes, {} CRC errors, {} version errors, {} size errors, {} resyncs, {} \
             discarded bytes",
            s.bytes, s.crc_errors, s.version_errors, s.size_errors, s.resyncs, s.discarded_bytes
        )?;
        if outcome.text_link {
            outln!(p;
                "lines: {} discarded ({}), {} values beyond the µT range put at the rail",
                s.discarded_lines,
                s.discarded_by_reason.describe(),
                s.values_at_rail
            )?;
        }
        outln!(p;
            "frames: {} lost (sequence gaps), {} duplicates, {} dropped by the host, {} \
             reconnects",
            s.lost_frames, s.duplicate_frames, s.dropped_frames, s.reconnects
        )?;
        if !outcome.other_size.is_empty() {
            let sizes: Vec<String> = outcome
                .other_size
                .iter()
                .map(|(n, count)| format!("{count} with {n} sensors"))
                .collect();
            outln!(p;
                "skipped {} frames of another size ({}; the recording has {} sensors)",
                outcome.other_size_total(),
                sizes.join(", "),
                outcome.sensors.unwrap_or(0)
            )?;
        }
    }
    if let Some(check) = &outcome.check {
        outln!(p; "capture check: {check}")?;
    }
    if let Some(filed) = &outcome.filed {
        outln!(p; "{filed}")?;
    }
    if args.json {
        let summary = JsonSummary {
            frames: outcome.rows,
            crc_errors: s.crc_errors,
            lost: s.lost_frames,
            resyncs: s.resyncs,
            discarded_bytes: s.discarded_bytes,
            discarded_lines: outcome.text_link.then_some(s.discarded_lines),
            other_size: outcome.other_size_total(),
            error,
        };
        match serde_json::to_string(&summary) {
            Ok(line) => outln!(p; "{line}")?,
            Err(e) => eprintln!("magcal record: cannot format the JSON summary: {e}"),
        }
    }
    Ok(())
}

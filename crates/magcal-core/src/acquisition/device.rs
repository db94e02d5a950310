//! The pieces of a virtual device that stands in for the array's firmware: frame numbering
//! and the device clock, v1 frames or text lines as the rig's `[link]` says, byte and line
//! damage on the link, and an operator walking the protocol.

use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Geometric};

use crate::acquisition::codec::{self, EncodeError};
use crate::acquisition::frame::Frame;
use crate::acquisition::text::{TextFormat, encode_line};
use crate::physics::MagnetPose;
use crate::protocol::{Protocol, StepKind};
use crate::rig::LinkFormat;
use crate::simulator::VirtualRig;

/// Numbers frames and stamps them with the device clock, as the firmware does.
#[derive(Debug, Clone)]
pub struct Firmware {
    rate_hz: f64,
    next_seq: u32,
    time_origin_us: u32,
    frames_made: u64,
}

impl Firmware {
    /// Starts at sequence 0 and device time 0. `rate_hz` must be positive and finite.
    pub fn new(rate_hz: f64) -> Firmware {
        Firmware {
            rate_hz,
            next_seq: 0,
            time_origin_us: 0,
            frames_made: 0,
        }
    }

    /// Starts elsewhere, e.g. just before the u32 wrap.
    pub fn starting_at(mut self, seq: u32, device_time_us: u32) -> Firmware {
        self.next_seq = seq;
        self.time_origin_us = device_time_us;
        self
    }

    pub fn rate_hz(&self) -> f64 {
        self.rate_hz
    }

    pub fn frames_made(&self) -> u64 {
        self.frames_made
    }

    /// Wraps one sample of all channels into the next frame.
    pub fn next_frame(&mut self, counts: Vec<u16>) -> Frame {
        let elapsed_us = (self.frames_made as f64 * 1e6 / self.rate_hz).round() as u64;
        // The device clock is a free-running u32: truncation is the wrap.
        let device_time_us = self.time_origin_us.wrapping_add(elapsed_us as u32);
        let frame = Frame {
            seq: self.next_seq,
            device_time_us,
            counts,
        };
        self.next_seq = self.next_seq.wrapping_add(1);
        self.frames_made += 1;
        frame
    }

    /// Skips a frame as if it were sampled and lost before the UART (the host sees a gap).
    pub fn skip_frame(&mut self) {
        self.next_seq = self.next_seq.wrapping_add(1);
        self.frames_made += 1;
    }
}

/// What [`LinkDamage`] did so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DamageStats {
    pub bytes_in: u64,
    pub flipped: u64,
    pub dropped: u64,
    pub duplicated: u64,
    pub inserted: u64,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("corruption probability {0} is not between 0 and 1")]
pub struct BadProbability(pub f64);

/// Damages each byte with probability `p`: a flipped bit, a dropped byte, a duplicated byte or
/// an inserted random byte (equally likely), as a noisy serial line does.
#[derive(Debug, Clone)]
pub struct LinkDamage {
    gap: Option<Geometric>,
    rng: ChaCha8Rng,
    /// Clean bytes left before the next damaged one.
    clean_left: u64,
    stats: DamageStats,
}

impl LinkDamage {
    pub fn new(probability: f64, seed: u64) -> Result<LinkDamage, BadProbability> {
        if !(0.0..=1.0).contains(&probability) {
            return Err(BadProbability(probability));
        }
        let gap = if probability > 0.0 {
            Some(Geometric::new(probability).map_err(|_| BadProbability(probability))?)
        } else {
            None
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let clean_left = gap.as_ref().map_or(u64::MAX, |g| g.sample(&mut rng));
        Ok(LinkDamage {
            gap,
            rng,
            clean_left,
            stats: DamageStats::default(),
        })
    }

    pub fn stats(&self) -> DamageStats {
        self.stats
    }

    /// Appends `bytes`, damaged, to `out`.
    pub fn apply(&mut self, bytes: &[u8], out: &mut Vec<u8>) {
        self.stats.bytes_in += bytes.len() as u64;
        let Some(gap) = self.gap else {
            out.extend_from_slice(bytes);
            return;
        };
        let mut rest = bytes;
        while !rest.is_empty() {
            let clean = usize::try_from(self.clean_left)
                .unwrap_or(usize::MAX)
                .min(rest.len());
            out.extend_from_slice(&rest[..clean]);
            self.clean_left -= clean as u64;
            rest = &rest[clean..];
            let Some((&b, tail)) = rest.split_first() else {
                break;
            };
            match self.rng.random_range(0..4u8) {
                0 => {
                    out.push(b ^ (1 << self.rng.random_range(0..8u8)));
                    self.stats.flipped += 1;
                }
                1 => self.stats.dropped += 1,
                2 => {
                    out.extend_from_slice(&[b, b]);
                    self.stats.duplicated += 1;
                }
                _ => {
                    out.push(self.rng.random());
                    out.push(b);
                    self.stats.inserted += 1;
                }
            }
            rest = tail;
            self.clean_left = gap.sample(&mut self.rng);
        }
    }
}

/// The kinds of bad line [`BadLines`] sends, in turn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BadLine {
    /// Binary noise ending in a newline, instead of the sample's line.
    Garbage,
    /// The first half of the line without its newline: it runs into the next line, so the
    /// host sees one bad line where two samples were sent.
    Partial,
    /// The line without its last value.
    WrongLength,
    /// One value replaced by a word.
    NotANumber,
}

const BAD_LINE_CYCLE: [BadLine; 4] = [
    BadLine::Garbage,
    BadLine::Partial,
    BadLine::WrongLength,
    BadLine::NotANumber,
];

/// What [`BadLines`] did so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BadLineStats {
    pub garbage: u64,
    pub partial: u64,
    pub wrong_length: u64,
    pub not_a_number: u64,
}

/// Spoils every `every`-th text line, cycling through [`BadLine`]'s kinds: the damage a lab's
/// firmware really produces (debug prints, a reset mid-line, a sensor missing from a line).
#[derive(Debug, Clone)]
pub struct BadLines {
    every: u64,
    lines: u64,
    stats: BadLineStats,
}

impl BadLines {
    /// `every` ≥ 1: 1 spoils every line.
    pub fn new(every: u64) -> BadLines {
        BadLines {
            every: every.max(1),
            lines: 0,
            stats: BadLineStats::default(),
        }
    }

    pub fn stats(&self) -> BadLineStats {
        self.stats
    }

    /// Spoils `line` (one encoded line with its newline) if its turn has come.
    pub fn apply(&mut self, line: &mut Vec<u8>) {
        self.lines += 1;
        if !self.lines.is_multiple_of(self.every) {
            return;
        }
        let kind = BAD_LINE_CYCLE[((self.lines / self.every - 1) % 4) as usize];
        match kind {
            BadLine::Garbage => {
                line.clear();
                line.extend_from_slice(&[0x00, 0x13, 0xfe, 0x80, 0xa5, 0x5a, 0x01, b'\n']);
                self.stats.garbage += 1;
            }
            BadLine::Partial => {
                line.truncate(line.len() / 2);
                self.stats.partial += 1;
            }
            BadLine::WrongLength => {
                let body_end = line.len().saturating_sub(2);
                let last_sep = line[..body_end]
                    .iter()
                    .rposition(|&b| matches!(b, b',' | b' ' | b'\t'))
                    .unwrap_or(0);
                line.drain(last_sep..body_end);
                self.stats.wrong_length += 1;
            }
            BadLine::NotANumber => {
                let first_digit = line.iter().position(u8::is_ascii_digit).unwrap_or(0);
                line.splice(first_digit..first_digit, *b"x");
                self.stats.not_a_number += 1;
            }
        }
    }
}

/// How long a simulated operator takes for each part of a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorTiming {
    /// After setting the magnet down, before capture should start (hand off, wobble gone).
    pub settle_s: f64,
    /// Extra time on each step beyond settle and the step's frames.
    pub margin_s: f64,
    /// Carrying the magnet from one pose to the next.
    pub move_s: f64,
    /// How high the magnet is lifted on the way.
    pub lift_m: f64,
}

impl Default for OperatorTiming {
    fn default() -> Self {
        OperatorTiming {
            settle_s: 1.0,
            margin_s: 1.0,
            move_s: 2.0,
            lift_m: 0.05,
        }
    }
}

/// Where the magnet waits while it is "removed": far enough that its field (≈ 0.06 µT) is
/// below the noise.
pub const PARKED_POSITION_M: [f64; 3] = [0.0, 1.0, 0.0];

/// Where the walk is at one moment.
#[derive(Debug, Clone, PartialEq)]
pub enum WalkPhase {
    /// The magnet sits at protocol step `step` (or is removed, for a baseline).
    Dwell { step: usize },
    /// The magnet is in the operator's hand on the way to step `to_step`.
    Moving { to_step: usize },
    /// Every step done; the magnet stays where the last step left it.
    Done,
}

#[derive(Debug, Clone, PartialEq)]
pub struct WalkPoint {
    pub phase: WalkPhase,
    /// Nominal pose while dwelling (`None` = removed); the in-hand pose while moving.
    pub pose: Option<MagnetPose>,
}

#[derive(Debug, Clone)]
struct WalkStep {
    pose: Option<MagnetPose>,
    label: String,
    kind: StepKind,
    start_s: f64,
    dwell_s: f64,
}

/// An operator walking a protocol: dwell on each step long enough to settle and capture its
/// frames at `rate_hz`, then carry the magnet to the next step.
#[derive(Debug, Clone)]
pub struct ProtocolWalk {
    steps: Vec<WalkStep>,
    timing: OperatorTiming,
}

impl ProtocolWalk {
    pub fn new(protocol: &Protocol, rate_hz: f64, timing: OperatorTiming) -> ProtocolWalk {
        let mut t = 0.0;
        let mut steps = Vec::with_capacity(protocol.steps.len());
        for (i, s) in protocol.steps.iter().enumerate() {
            if i > 0 {
                t += timing.move_s;
            }
            let dwell_s = timing.settle_s + f64::from(s.frames) / rate_hz + timing.margin_s;
            steps.push(WalkStep {
                pose: s.pose,
                label: s.label.clone(),
                kind: s.kind,
                start_s: t,
                dwell_s,
            });
            t += dwell_s;
        }
        ProtocolWalk { steps, timing }
    }

    pub fn step_count(&self) -> usize {
        self.steps.len()
    }

    pub fn step_label(&self, step: usize) -> Option<&str> {
        self.steps.get(step).map(|s| s.label.as_str())
    }

    pub fn step_kind(&self, step: usize) -> Option<StepKind> {
        self.steps.get(step).map(|s| s.kind)
    }

    /// Index of a step among the non-baseline steps (`None` for a baseline).
    pub fn pose_index(&self, step: usize) -> Option<usize> {
        let s = self.steps.get(step)?;
        (s.kind != StepKind::Baseline).then(|| {
            self.steps[..step]
                .iter()
                .filter(|s| s.kind != StepKind::Baseline)
                .count()
        })
    }

    /// Nominal pose of a step (`None` for a baseline or past the end).
    pub fn step_pose(&self, step: usize) -> Option<MagnetPose> {
        self.steps.get(step).and_then(|s| s.pose)
    }

    /// Seconds from the start of the walk until the last step's dwell ends.
    pub fn duration_s(&self) -> f64 {
        self.steps.last().map_or(0.0, |s| s.start_s + s.dwell_s)
    }

    pub fn at(&self, t_s: f64) -> WalkPoint {
        for (i, s) in self.steps.iter().enumerate() {
            if t_s < s.start_s {
                // Between the previous step's dwell and this one: moving.
                let prev = &self.steps[i - 1];
                let u = 1.0 - (s.start_s - t_s) / self.timing.move_s;
                return WalkPoint {
                    phase: WalkPhase::Moving { to_step: i },
                    pose: Some(carry(
                        prev.pose,
                        s.pose,
                        u.clamp(0.0, 1.0),
                        self.timing.lift_m,
                    )),
                };
            }
            if t_s < s.start_s + s.dwell_s {
                return WalkPoint {
                    phase: WalkPhase::Dwell { step: i },
                    pose: s.pose,
                };
            }
        }
        WalkPoint {
            phase: WalkPhase::Done,
            pose: self.steps.last().and_then(|s| s.pose),
        }
    }
}

/// What moves the virtual device's magnet.
#[derive(Debug, Clone)]
pub enum MagnetScript {
    /// The magnet is placed once (with the platform's placement error) and stays.
    Hold(Option<MagnetPose>),
    /// An operator walks the protocol.
    Walk(ProtocolWalk),
    /// The magnet away for `away_s` (a baseline), then moved by hand along `path` for
    /// `duration_s` (SPEC §5.2), then away again.
    Freehand {
        path: Box<crate::freehand_path::FreehandPath>,
        away_s: f64,
        duration_s: f64,
    },
}

/// Something the virtual operator did, for the device's log.
#[derive(Debug, Clone, PartialEq)]
pub enum DeviceEvent {
    /// The magnet was set down for a step (or removed, for a baseline); `true_pose` is where it
    /// really is after the placement error.
    Placed {
        step: usize,
        label: String,
        true_pose: Option<MagnetPose>,
    },
    /// The operator picked the magnet up and carries it to `to_step`.
    Moving { to_step: usize },
    /// The walk is over; the magnet stays as the last step left it.
    Finished,
}

/// The virtual rig as firmware: it samples the rig, frames the counts, and damages bytes on
/// the way out if asked, while its script moves the magnet.
pub struct VirtualDevice {
    rig: VirtualRig,
    firmware: Firmware,
    damage: Option<LinkDamage>,
    script: MagnetScript,
    phase: Option<WalkPhase>,
    clean: Vec<u8>,
    /// The rig's text format, when its `[link]` is text; v1 frames otherwise.
    text: Option<TextFormat>,
    bad_lines: Option<BadLines>,
}

impl VirtualDevice {
    pub fn new(rig: VirtualRig, rate_hz: f64, script: MagnetScript) -> VirtualDevice {
        let nominal = rig.nominal_rig();
        let text = (nominal.link.format == LinkFormat::Text)
            .then(|| TextFormat::new(&nominal.link, nominal.sensor_count()));
        VirtualDevice {
            text,
            bad_lines: None,
            rig,
            firmware: Firmware::new(rate_hz),
            damage: None,
            script,
            phase: None,
            clean: Vec::with_capacity(1024),
        }
    }

    pub fn with_damage(mut self, damage: LinkDamage) -> VirtualDevice {
        self.damage = Some(damage);
        self
    }

    /// Spoils text lines (see [`BadLines`]); no effect on a v1 link.
    pub fn with_bad_lines(mut self, bad: BadLines) -> VirtualDevice {
        self.bad_lines = Some(bad);
        self
    }

    /// Whether the device prints text lines (the rig's `[link]` is text).
    pub fn is_text(&self) -> bool {
        self.text.is_some()
    }

    pub fn bad_line_stats(&self) -> Option<BadLineStats> {
        self.bad_lines.as_ref().map(|b| b.stats())
    }

    pub fn rate_hz(&self) -> f64 {
        self.firmware.rate_hz()
    }

    pub fn sensor_count(&self) -> usize {
        self.rig.sensor_count()
    }

    pub fn frames_made(&self) -> u64 {
        self.firmware.frames_made()
    }

    pub fn damage_stats(&self) -> Option<DamageStats> {
        self.damage.as_ref().map(|d| d.stats())
    }

    pub fn rig(&self) -> &VirtualRig {
        &self.rig
    }

    /// Seconds of device time the script needs (0 for a held pose).
    pub fn script_duration_s(&self) -> f64 {
        match &self.script {
            MagnetScript::Hold(_) => 0.0,
            MagnetScript::Walk(w) => w.duration_s(),
            MagnetScript::Freehand {
                away_s, duration_s, ..
            } => 2.0 * away_s + duration_s,
        }
    }

    /// Moves the magnet to where the script has it at the next frame's time; returns what the
    /// operator started doing, if anything changed.
    fn advance_script(&mut self) -> Option<DeviceEvent> {
        let t_s = self.firmware.frames_made() as f64 / self.firmware.rate_hz();
        match &self.script {
            MagnetScript::Hold(pose) => {
                if self.phase.is_some() {
                    return None;
                }
                self.phase = Some(WalkPhase::Dwell { step: 0 });
                let true_pose = self.rig.place_magnet(*pose);
                Some(DeviceEvent::Placed {
                    step: 0,
                    label: "held pose".into(),
                    true_pose,
                })
            }
            MagnetScript::Walk(walk) => {
                let point = walk.at(t_s);
                let changed = self.phase.as_ref() != Some(&point.phase);
                let event = match (&point.phase, changed) {
                    (WalkPhase::Moving { to_step }, _) => {
                        self.rig.set_true_pose(point.pose);
                        changed.then_some(DeviceEvent::Moving { to_step: *to_step })
                    }
                    (WalkPhase::Dwell { step }, true) => {
                        let mut true_pose = self.rig.place_magnet(point.pose);
                        // The simulator's misplaced pose (`--faults`), as in a simulated session.
                        if let (Some(m), Some(p)) =
                            (self.rig.config().misplaced_pose, true_pose.as_mut())
                            && walk.pose_index(*step) == Some(m.pose_index)
                        {
                            p.position_m += Vector3::from(m.offset_m);
                            self.rig.set_true_pose(Some(*p));
                        }
                        Some(DeviceEvent::Placed {
                            step: *step,
                            label: walk.step_label(*step).unwrap_or_default().to_string(),
                            true_pose,
                        })
                    }
                    (WalkPhase::Done, true) => Some(DeviceEvent::Finished),
                    _ => None,
                };
                self.phase = Some(point.phase);
                event
            }
            MagnetScript::Freehand {
                path,
                away_s,
                duration_s,
            } => {
                let moving = t_s >= *away_s && t_s < away_s + duration_s;
                let pose = moving.then(|| path.pose_at(t_s - away_s));
                self.rig.set_true_pose(pose);
                // The phases say when the hand came and went: one event each.
                let phase = if moving {
                    WalkPhase::Moving { to_step: 1 }
                } else if t_s < *away_s {
                    WalkPhase::Dwell { step: 0 }
                } else {
                    WalkPhase::Done
                };
                let changed = self.phase.as_ref() != Some(&phase);
                self.phase = Some(phase.clone());
                match (phase, changed) {
                    (_, false) => None,
                    (WalkPhase::Dwell { .. }, true) => Some(DeviceEvent::Placed {
                        step: 0,
                        label: "magnet away (baseline)".into(),
                        true_pose: None,
                    }),
                    (WalkPhase::Moving { to_step }, true) => Some(DeviceEvent::Moving { to_step }),
                    (_, true) => Some(DeviceEvent::Finished),
                }
            }
        }
    }

    /// Appends the next frame's bytes, as they leave the device (damaged if configured).
    pub fn next_bytes(&mut self, out: &mut Vec<u8>) -> Result<Option<DeviceEvent>, EncodeError> {
        let event = self.advance_script();
        let frame = self.firmware.next_frame(self.rig.frame_counts());
        self.clean.clear();
        match &self.text {
            None => codec::encode_frame(&frame, &mut self.clean)?,
            Some(format) => {
                encode_line(format, &frame.counts, &mut self.clean);
                if let Some(bad) = &mut self.bad_lines {
                    bad.apply(&mut self.clean);
                }
            }
        }
        match &mut self.damage {
            None => out.extend_from_slice(&self.clean),
            Some(damage) => damage.apply(&self.clean, out),
        }
        Ok(event)
    }

    /// Samples a frame that never leaves the device (it fell behind): the host sees a gap.
    /// The script goes on meanwhile; returns what the operator started doing, if anything.
    pub fn skip_frame(&mut self) -> Option<DeviceEvent> {
        let event = self.advance_script();
        let _ = self.rig.frame_counts();
        self.firmware.skip_frame();
        event
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error("frame encoding: {0}")]
    Encode(#[from] EncodeError),
    #[error("writing to {port}: {source}")]
    Write {
        port: String,
        source: std::io::Error,
    },
}

/// What [`run_device`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeviceRunStats {
    pub frames: u64,
    pub bytes_written: u64,
    /// Bytes the port would not take in time (nobody reading): gone, as on a real UART.
    pub bytes_not_written: u64,
    /// Frames sampled but never sent because the device fell more than a second behind.
    pub frames_skipped: u64,
}

/// When to stop [`run_device`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RunLimits {
    pub max_frames: Option<u64>,
    pub max_duration: Option<Duration>,
}

/// Streams the device's frames to `port` at its rate until `stop` is set or a limit is hit.
/// A write that times out (the reader is gone or slow) loses the rest of that frame, as a
/// real UART would; any other write error ends the run.
pub fn run_device(
    device: &mut VirtualDevice,
    port: &mut dyn Write,
    port_name: &str,
    stop: &AtomicBool,
    limits: RunLimits,
    on_event: &mut dyn FnMut(&DeviceEvent),
) -> Result<DeviceRunStats, DeviceError> {
    let rate_hz = device.rate_hz();
    let start = Instant::now();
    let max_backlog = rate_hz.ceil() as u64;
    let mut stats = DeviceRunStats::default();
    let mut bytes = Vec::with_capacity(4096);
    let mut produced: u64 = 0;
    while !stop.load(Ordering::Relaxed) {
        if limits.max_frames.is_some_and(|n| produced >= n)
            || limits.max_duration.is_some_and(|d| start.elapsed() >= d)
        {
            break;
        }
        let due = start + Duration::from_secs_f64(produced as f64 / rate_hz);
        let now = Instant::now();
        if due > now {
            std::thread::sleep((due - now).min(Duration::from_millis(50)));
            continue;
        }
        let behind = ((now - due).as_secs_f64() * rate_hz) as u64;
        if behind > max_backlog {
            for _ in 0..behind {
                if let Some(event) = device.skip_frame() {
                    on_event(&event);
                }
            }
            produced += behind;
            stats.frames_skipped += behind;
            continue;
        }
        bytes.clear();
        if let Some(event) = device.next_bytes(&mut bytes)? {
            on_event(&event);
        }
        produced += 1;
        stats.frames += 1;
        let mut written = 0;
        while written < bytes.len() {
            match port.write(&bytes[written..]) {
                Ok(0) => break,
                Ok(k) => written += k,
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock
                    ) =>
                {
                    break;
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(DeviceError::Write {
                        port: port_name.to_string(),
                        source,
                    });
                }
            }
        }
        stats.bytes_written += written as u64;
        stats.bytes_not_written += (bytes.len() - written) as u64;
    }
    let _ = port.flush();
    Ok(stats)
}

/// The magnet in hand, a fraction `u` of the way from `from` to `to` (`None` = parked).
fn carry(from: Option<MagnetPose>, to: Option<MagnetPose>, u: f64, lift_m: f64) -> MagnetPose {
    let parked = MagnetPose::new(Vector3::from(PARKED_POSITION_M), Vector3::y());
    let a = from.unwrap_or(parked);
    let b = to.unwrap_or(parked);
    // Smooth start and stop, lifted in the middle.
    let s = u * u * (3.0 - 2.0 * u);
    let mut position = a.position_m.lerp(&b.position_m, s);
    position.y += lift_m * (std::f64::consts::PI * u).sin();
    let blended = a.direction.lerp(&b.direction, s);
    let direction = if blended.norm() > 1e-6 {
        blended
    } else {
        // Opposite directions: turn through a perpendicular axis instead of through zero.
        let perpendicular = a.direction.cross(&Vector3::x());
        if perpendicular.norm() > 1e-6 {
            perpendicular
        } else {
            a.direction.cross(&Vector3::y())
        }
    };
    MagnetPose::new(position, direction)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::codec::{Decoder, encode_frame};

    #[test]
    fn firmware_numbers_frames_and_wraps_its_clock() {
        let mut fw = Firmware::new(100.0).starting_at(u32::MAX, u32::MAX - 5_000);
        let a = fw.next_frame(vec![1, 2, 3]);
        let b = fw.next_frame(vec![1, 2, 3]);
        assert_eq!((a.seq, a.device_time_us), (u32::MAX, u32::MAX - 5_000));
        assert_eq!((b.seq, b.device_time_us), (0, 4_999));
        fw.skip_frame();
        assert_eq!(fw.next_frame(vec![0; 3]).seq, 2);
        assert_eq!(fw.frames_made(), 4);
    }

    #[test]
    fn damage_at_zero_probability_is_a_copy_and_at_some_probability_roughly_p() {
        let bytes: Vec<u8> = (0..100_000u32).map(|i| (i * 7) as u8).collect();
        let mut none = LinkDamage::new(0.0, 1).unwrap();
        let mut out = Vec::new();
        none.apply(&bytes, &mut out);
        assert_eq!(out, bytes);
        let mut some = LinkDamage::new(0.01, 1).unwrap();
        let mut out = Vec::new();
        for chunk in bytes.chunks(206) {
            some.apply(chunk, &mut out);
        }
        let s = some.stats();
        let damaged = s.flipped + s.dropped + s.duplicated + s.inserted;
        // 1000 expected; a binomial's σ is about 31.
        assert!((850..1150).contains(&damaged), "{s:?}");
        assert_eq!(
            out.len() as i64,
            bytes.len() as i64 - s.dropped as i64 + s.duplicated as i64 + s.inserted as i64
        );
        assert!(LinkDamage::new(1.5, 0).is_err());
        assert!(LinkDamage::new(f64::NAN, 0).is_err());
    }

    #[test]
    fn damaged_stream_still_decodes_most_frames() {
        let mut fw = Firmware::new(100.0);
        let mut damage = LinkDamage::new(0.001, 7).unwrap();
        let mut wire = Vec::new();
        let mut clean = Vec::new();
        for i in 0..1000u16 {
            clean.clear();
            encode_frame(&fw.next_frame(vec![30_000 + i; 96]), &mut clean).unwrap();
            damage.apply(&clean, &mut wire);
        }
        let mut d = Decoder::with_sensor_count(32);
        let frames = d.feed_collect(&wire);
        // About 0.2 damaged bytes per frame: roughly 80 % of frames get through.
        assert!(
            frames.len() > 700,
            "{} frames, {:?}",
            frames.len(),
            d.stats()
        );
        assert_eq!(d.stats().frames as usize, frames.len());
        assert!(d.stats().lost_frames > 0);
    }

    #[test]
    fn walk_dwells_on_every_step_and_moves_between() {
        let protocol = Protocol::default_protocol();
        let timing = OperatorTiming::default();
        let walk = ProtocolWalk::new(&protocol, 100.0, timing);
        assert_eq!(walk.step_count(), protocol.steps.len());
        // Baseline first: removed.
        let p0 = walk.at(0.5);
        assert_eq!(p0.phase, WalkPhase::Dwell { step: 0 });
        assert_eq!(p0.pose, None);
        let baseline_dwell = 1.0 + 200.0 / 100.0 + 1.0;
        let moving = walk.at(baseline_dwell + 1.0);
        assert_eq!(moving.phase, WalkPhase::Moving { to_step: 1 });
        let carried = moving.pose.unwrap();
        assert!(
            carried.position_m.y > 0.3,
            "halfway from parked: {carried:?}"
        );
        let first = walk.at(baseline_dwell + 2.0 + 0.1);
        assert_eq!(first.phase, WalkPhase::Dwell { step: 1 });
        assert_eq!(first.pose, protocol.steps[1].pose);
        // Every pose step is dwelt on for at least settle + its frames.
        let mut dwelt = vec![0usize; walk.step_count()];
        let dt = 0.01;
        let n = (walk.duration_s() / dt).ceil() as usize + 10;
        for k in 0..n {
            if let WalkPhase::Dwell { step } = walk.at(k as f64 * dt).phase {
                dwelt[step] += 1;
            }
        }
        for (i, s) in protocol.steps.iter().enumerate() {
            let needed = ((timing.settle_s + f64::from(s.frames) / 100.0) / dt) as usize;
            assert!(dwelt[i] >= needed, "step {i}: {} < {needed}", dwelt[i]);
        }
        assert_eq!(walk.at(walk.duration_s() + 1.0).phase, WalkPhase::Done);
        // 99 poses at ≈ 5 s each plus four 4 s baselines and the moves.
        assert!(
            (500.0..560.0).contains(&walk.duration_s()),
            "{}",
            walk.duration_s()
        );
    }

    #[test]
    fn virtual_device_walks_the_protocol_and_its_frames_decode() {
        use crate::rig::Rig;
        use crate::simulator::SimConfig;
        let protocol = Protocol::default_protocol();
        let rate = 100.0;
        let walk = ProtocolWalk::new(&protocol, rate, OperatorTiming::default());
        let rig = VirtualRig::new(Rig::default_rig(), SimConfig::default());
        let mut dev = VirtualDevice::new(rig, rate, MagnetScript::Walk(walk));
        let mut wire = Vec::new();
        let mut events = Vec::new();
        // The first 12 s: baseline (4 s), a move (2 s), pose 1 (3 s), a move, pose 2.
        for _ in 0..1200 {
            if let Some(e) = dev.next_bytes(&mut wire).unwrap() {
                events.push(e);
            }
        }
        assert!(matches!(
            &events[0],
            DeviceEvent::Placed {
                step: 0,
                true_pose: None,
                ..
            }
        ));
        assert_eq!(events[1], DeviceEvent::Moving { to_step: 1 });
        match &events[2] {
            DeviceEvent::Placed {
                step: 1,
                true_pose: Some(p),
                ..
            } => {
                let nominal = protocol.steps[1].pose.unwrap();
                let off_mm = (p.position_m - nominal.position_m).norm() * 1e3;
                assert!(off_mm < 3.0, "placement error {off_mm} mm");
            }
            other => panic!("expected pose 1 placed, got {other:?}"),
        }
        assert_eq!(events[3], DeviceEvent::Moving { to_step: 2 });
        let mut d = codec::Decoder::with_sensor_count(32);
        let frames = d.feed_collect(&wire);
        assert_eq!(frames.len(), 1200);
        assert_eq!(d.stats().lost_frames, 0);
        // Magnet removed vs placed at 10 cm: the counts differ by far more than the noise.
        let diff: f64 = frames[300]
            .counts
            .iter()
            .zip(&frames[700].counts)
            .map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs())
            .fold(0.0, f64::max);
        assert!(diff > 500.0, "{diff}");
    }

    #[test]
    fn run_device_paces_frames_and_survives_a_port_that_will_not_take_them() {
        use crate::rig::Rig;
        use crate::simulator::SimConfig;
        struct Full;
        impl Write for Full {
            fn write(&mut self, _: &[u8]) -> std::io::Result<usize> {
                Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "full"))
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let rig = VirtualRig::new(Rig::default_rig(), SimConfig::default());
        let mut dev = VirtualDevice::new(rig, 1000.0, MagnetScript::Hold(None));
        let stop = AtomicBool::new(false);
        let limits = RunLimits {
            max_frames: Some(50),
            max_duration: Some(Duration::from_secs(10)),
        };
        let mut events = 0;
        let stats = run_device(&mut dev, &mut Full, "full", &stop, limits, &mut |_| {
            events += 1
        })
        .unwrap();
        assert_eq!(stats.frames, 50);
        assert_eq!(stats.bytes_written, 0);
        assert_eq!(stats.bytes_not_written, 50 * 206);
        assert_eq!(events, 1);
        let mut sink = Vec::new();
        let stats = run_device(&mut dev, &mut sink, "vec", &stop, limits, &mut |_| {}).unwrap();
        assert_eq!(stats.bytes_written, 50 * 206);
        let frames = codec::Decoder::new().feed_collect(&sink);
        assert_eq!(frames.first().map(|f| f.seq), Some(50));
    }

    #[test]
    fn carrying_between_opposite_directions_stays_a_unit_vector() {
        let a = MagnetPose::new(Vector3::new(0.0, 0.1, 0.0), Vector3::x());
        let b = MagnetPose::new(Vector3::new(0.06, 0.1, 0.0), -Vector3::x());
        for i in 0..=10 {
            let p = carry(Some(a), Some(b), f64::from(i) / 10.0, 0.05);
            assert!((p.direction.norm() - 1.0).abs() < 1e-12);
            assert!(p.position_m.iter().all(|v| v.is_finite()));
        }
    }
}

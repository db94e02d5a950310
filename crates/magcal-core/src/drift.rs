//! Offset drift over a session (SPEC §5, §10): every channel's offset (bridge offset, amplifier
//! and reference chain) wanders by a few tenths of a µT as the room and the boards warm up.
//! The protocol re-measures it with a baseline at the start, at each change of height and at
//! the end; between two baselines the offset is taken as varying linearly in time, and before
//! the first (after the last) baseline as that baseline's. Every consumer of a capture's
//! offsets (the fits, health, evaluation, `locate`) asks [`OffsetTrack`], so they agree.
//!
//! Time is the captures' `t_s` when every baseline and pose of the set has one, else their
//! order in the set (files from other tools, sessions from before `t_s`): a capture between
//! two baselines then sits between them in proportion to how many captures came before it.

use crate::captures::CaptureSet;
use crate::protocol::StepKind;
use crate::rig::Readout;

/// Where the times of a set's captures come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimeSource {
    /// The captures' `t_s` column.
    CaptureTimes,
    /// No (or not every) capture has a `t_s`: the order of the captures stands for time.
    CaptureOrder,
}

impl TimeSource {
    pub fn describe(self) -> &'static str {
        match self {
            TimeSource::CaptureTimes => "capture times",
            TimeSource::CaptureOrder => "capture order (the captures have no t_s)",
        }
    }
}

/// The offsets of every channel through a session: the baselines, in time order, with linear
/// interpolation between them.
#[derive(Debug, Clone, PartialEq)]
pub struct OffsetTrack {
    /// (time, mean counts per channel) of each baseline, by increasing time; baselines at the
    /// same time are averaged into one knot.
    knots: Vec<(f64, Vec<f64>)>,
    /// The time of every capture of the set, index as in `CaptureSet::captures`.
    capture_times: Vec<f64>,
    pub time_source: TimeSource,
}

/// One sensor's drift over the session.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorDrift {
    /// 0-based index in the set's (the rig's) sensor order.
    pub index: usize,
    /// Offset at the last baseline minus at the first, per axis (counts).
    pub drift_counts: [f64; 3],
    /// The same in µT through the chain's nominal sensitivity.
    pub drift_ut: [f64; 3],
    /// Largest excursion of any axis from its first baseline, over every baseline (counts): a
    /// drift that goes and comes back shows here and not in `drift_counts`.
    pub excursion_counts: f64,
}

impl SensorDrift {
    /// Length of the drift vector (µT).
    pub fn magnitude_ut(&self) -> f64 {
        self.drift_ut.iter().map(|v| v * v).sum::<f64>().sqrt()
    }

    /// Length of the drift vector (counts).
    pub fn magnitude_counts(&self) -> f64 {
        self.drift_counts.iter().map(|v| v * v).sum::<f64>().sqrt()
    }
}

/// The array's drift over a session, per sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct DriftReport {
    /// Baselines (knots) the track has.
    pub baselines: usize,
    /// From the first baseline to the last, in the track's time (s, or captures).
    pub span: f64,
    pub time_source: TimeSource,
    pub sensors: Vec<SensorDrift>,
}

impl DriftReport {
    /// Median drift magnitude over the sensors (µT); `None` for a report of no sensor.
    pub fn median_ut(&self) -> Option<f64> {
        let mut v: Vec<f64> = self.sensors.iter().map(SensorDrift::magnitude_ut).collect();
        crate::stats::median(&mut v)
    }

    /// The span from the first baseline to the last: "20.4 min", "95 s", "101 captures".
    pub fn describe_span(&self) -> String {
        match self.time_source {
            TimeSource::CaptureTimes if self.span >= 120.0 => {
                format!("{:.1} min", self.span / 60.0)
            }
            TimeSource::CaptureTimes => format!("{:.0} s", self.span),
            TimeSource::CaptureOrder => format!("{:.0} captures", self.span),
        }
    }

    /// "offsets drifted 0.31 µT (median over 32 sensors, largest 0.62 µT at sensor 17) over
    /// 20.4 min between 5 baselines, interpolated linearly".
    pub fn describe(&self, sensor_ids: &[u32]) -> String {
        let largest = self
            .sensors
            .iter()
            .max_by(|a, b| a.magnitude_ut().total_cmp(&b.magnitude_ut()));
        let span = self.describe_span();
        let median = self
            .median_ut()
            .map_or_else(|| "by no measure".to_string(), |m| format!("{m:.3} µT"));
        let mut line = format!(
            "offsets drifted {median} (median over {} sensors",
            self.sensors.len()
        );
        if let Some(s) = largest {
            let id = sensor_ids
                .get(s.index)
                .copied()
                .unwrap_or(s.index as u32 + 1);
            line.push_str(&format!(
                ", largest {:.3} µT at sensor {id}",
                s.magnitude_ut()
            ));
        }
        line.push_str(&format!(
            ") over {span} between {} baselines; the offset of each capture is interpolated \
             linearly between the baselines around it",
            self.baselines
        ));
        line
    }
}

impl OffsetTrack {
    /// The track of a capture set; `None` when it has no baseline.
    pub fn from_captures(captures: &CaptureSet) -> Option<OffsetTrack> {
        let timed = captures
            .captures
            .iter()
            .all(|c| c.t_s.is_some_and(f64::is_finite));
        let (capture_times, time_source) = if timed && !captures.captures.is_empty() {
            (
                captures
                    .captures
                    .iter()
                    .map(|c| c.t_s.unwrap_or_default())
                    .collect(),
                TimeSource::CaptureTimes,
            )
        } else {
            (
                (0..captures.captures.len()).map(|i| i as f64).collect(),
                TimeSource::CaptureOrder,
            )
        };
        let n = captures.sensor_count * 3;
        let mut baselines: Vec<(f64, &Vec<f64>)> = captures
            .captures
            .iter()
            .zip(&capture_times)
            .filter(|(c, _)| c.kind == StepKind::Baseline && c.mean_counts.len() == n)
            .map(|(c, &t)| (t, &c.mean_counts))
            .collect();
        if baselines.is_empty() {
            return None;
        }
        baselines.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut knots: Vec<(f64, Vec<f64>, usize)> = Vec::new();
        for (t, counts) in baselines {
            match knots.last_mut() {
                Some((kt, sum, k)) if *kt == t => {
                    for (s, v) in sum.iter_mut().zip(counts) {
                        *s += v;
                    }
                    *k += 1;
                }
                _ => knots.push((t, counts.clone(), 1)),
            }
        }
        let knots = knots
            .into_iter()
            .map(|(t, sum, k)| (t, sum.into_iter().map(|v| v / k as f64).collect()))
            .collect();
        Some(OffsetTrack {
            knots,
            capture_times,
            time_source,
        })
    }

    /// Baselines (knots) in the track.
    pub fn baseline_count(&self) -> usize {
        self.knots.len()
    }

    /// The time of capture `index` of the set the track was made from.
    pub fn capture_time(&self, index: usize) -> Option<f64> {
        self.capture_times.get(index).copied()
    }

    /// Every channel's offset at time `t`.
    pub fn offsets_at(&self, t: f64) -> Vec<f64> {
        let first = &self.knots[0];
        let last = &self.knots[self.knots.len() - 1];
        if t <= first.0 {
            return first.1.clone();
        }
        if t >= last.0 {
            return last.1.clone();
        }
        let after = self.knots.partition_point(|(kt, _)| *kt <= t);
        let (t0, a) = &self.knots[after - 1];
        let (t1, b) = &self.knots[after];
        let f = (t - t0) / (t1 - t0);
        a.iter().zip(b).map(|(a, b)| a + f * (b - a)).collect()
    }

    /// The offsets of capture `index` of the set the track was made from (the first baseline's
    /// for an index out of range).
    pub fn offsets_for_capture(&self, index: usize) -> Vec<f64> {
        match self.capture_time(index) {
            Some(t) => self.offsets_at(t),
            None => self.knots[0].1.clone(),
        }
    }

    /// Each sensor's drift from the first baseline to the last, in counts and in µT through
    /// the nominal sensitivity of `readout`.
    pub fn report(&self, readout: &Readout) -> DriftReport {
        let counts_per_ut = readout.counts_per_tesla() * 1e-6;
        let first = &self.knots[0];
        let last = &self.knots[self.knots.len() - 1];
        let sensors = (0..first.1.len() / 3)
            .map(|i| {
                let drift_counts = [0, 1, 2].map(|a| last.1[3 * i + a] - first.1[3 * i + a]);
                let excursion_counts = self
                    .knots
                    .iter()
                    .flat_map(|(_, k)| {
                        (0..3).map(move |a| (k[3 * i + a] - first.1[3 * i + a]).abs())
                    })
                    .fold(0.0, f64::max);
                SensorDrift {
                    index: i,
                    drift_counts,
                    drift_ut: drift_counts.map(|c| c / counts_per_ut),
                    excursion_counts,
                }
            })
            .collect();
        DriftReport {
            baselines: self.knots.len(),
            span: last.0 - first.0,
            time_source: self.time_source,
            sensors,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::captures::Capture;
    use crate::physics::MagnetPose;
    use nalgebra::Vector3;

    fn capture(kind: StepKind, counts: f64, t_s: Option<f64>) -> Capture {
        Capture {
            kind,
            pose: (kind != StepKind::Baseline)
                .then(|| MagnetPose::new(Vector3::new(0.0, 0.1, 0.0), Vector3::x())),
            n_frames: 10,
            mean_counts: vec![counts; 3],
            std_counts: None,
            t_s,
        }
    }

    #[test]
    fn offsets_are_interpolated_in_time_between_baselines() {
        let set = CaptureSet {
            sensor_count: 1,
            captures: vec![
                capture(StepKind::Baseline, 100.0, Some(0.0)),
                capture(StepKind::Pose, 5000.0, Some(30.0)),
                capture(StepKind::Baseline, 110.0, Some(100.0)),
                capture(StepKind::Pose, 5000.0, Some(150.0)),
                capture(StepKind::Baseline, 106.0, Some(200.0)),
                capture(StepKind::Test, 5000.0, Some(260.0)),
            ],
        };
        let track = OffsetTrack::from_captures(&set).unwrap();
        assert_eq!(track.time_source, TimeSource::CaptureTimes);
        assert_eq!(track.baseline_count(), 3);
        assert!((track.offsets_for_capture(1)[0] - 103.0).abs() < 1e-12);
        assert!((track.offsets_for_capture(3)[0] - 108.0).abs() < 1e-12);
        // After the last baseline: held at it.
        assert_eq!(track.offsets_for_capture(5)[0], 106.0);
        let report = track.report(&crate::rig::Rig::default_rig().readout);
        assert!((report.sensors[0].drift_counts[0] - 6.0).abs() < 1e-12);
        assert!((report.sensors[0].excursion_counts - 10.0).abs() < 1e-12);
        assert_eq!(report.span, 200.0);
    }

    #[test]
    fn without_times_the_capture_order_stands_for_time() {
        let set = CaptureSet {
            sensor_count: 1,
            captures: vec![
                capture(StepKind::Baseline, 100.0, None),
                capture(StepKind::Pose, 5000.0, Some(1.0)),
                capture(StepKind::Pose, 5000.0, None),
                capture(StepKind::Pose, 5000.0, None),
                capture(StepKind::Baseline, 108.0, None),
            ],
        };
        let track = OffsetTrack::from_captures(&set).unwrap();
        assert_eq!(track.time_source, TimeSource::CaptureOrder);
        assert!((track.offsets_for_capture(1)[0] - 102.0).abs() < 1e-12);
        assert!((track.offsets_for_capture(3)[0] - 106.0).abs() < 1e-12);
        // One baseline: constant.
        let one = CaptureSet {
            sensor_count: 1,
            captures: vec![capture(StepKind::Baseline, 100.0, None)],
        };
        let track = OffsetTrack::from_captures(&one).unwrap();
        assert_eq!(track.offsets_at(-5.0), vec![100.0; 3]);
        assert_eq!(track.offsets_at(5.0), vec![100.0; 3]);
        assert!(
            OffsetTrack::from_captures(&CaptureSet {
                sensor_count: 1,
                captures: vec![capture(StepKind::Pose, 1.0, None)],
            })
            .is_none()
        );
    }
}

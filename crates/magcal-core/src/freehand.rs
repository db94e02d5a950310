//! Freehand capture (SPEC §5.2): frames kept at a steady rate while the magnet is moved by
//! hand, blurred frames rejected, and the coverage of the working volume and of the magnet's
//! directions that says when there is enough.
//!
//! A frame blurs when the magnet moved much during it: the channels of a multiplexed array are
//! sampled one after another, so they see the magnet at slightly different places. How much the
//! reading changed since the frame before bounds that, and it is judged against the noise.

use nalgebra::Vector3;

use crate::captures::Capture;
use crate::physics::MagnetPose;
use crate::protocol::{FreehandSettings, StepKind};
use crate::volume::{VolumeShape, WorkingVolume};

/// A channel's noise is never taken below the quantisation's (1/√12 count), so a perfectly
/// quiet channel does not make every change look like a blur.
pub const MIN_NOISE_COUNTS: f64 = 0.288_675_134_594_812_9;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum FreehandError {
    #[error("freehand recorder: {what} has {got} channels, the rig {expected}")]
    Channels {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("freehand recorder: noise of channel {channel} is {value}, not a positive number")]
    Noise { channel: usize, value: f64 },
    #[error("freehand recorder: frames_per_capture must be at least 1")]
    Frames,
}

/// What happened to one frame pushed into the [`FreehandRecorder`].
#[derive(Debug, Clone, PartialEq)]
pub enum FrameVerdict {
    /// The frame completed a capture, to be stored like any other (SPEC §10).
    Kept(Capture),
    /// Part of a capture still being averaged.
    Averaging,
    /// Changed too much since the frame before (the RMS change over the channels in units of
    /// √2 σ, which is about 1 for a still magnet): the capture under way is dropped.
    Blurred { change_noise: f64 },
    /// Not yet time for the next capture (the steady rate), or the first frame (nothing to
    /// compare it with).
    Waiting,
}

/// Counts of what the recorder did with its frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RecorderStats {
    pub frames: usize,
    pub kept: usize,
    pub blurred: usize,
}

/// Keeps frames at a steady rate, rejecting blurred ones; each kept capture is the mean of
/// `frames_per_capture` consecutive frames none of which blurred.
#[derive(Debug, Clone)]
pub struct FreehandRecorder {
    settings: FreehandSettings,
    frames_per_capture: u32,
    /// √2 σ per channel: the noise of the difference of two frames.
    difference_noise_counts: Vec<f64>,
    previous: Option<Vec<f64>>,
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
    averaged: u32,
    next_due_s: Option<f64>,
    stats: RecorderStats,
}

impl FreehandRecorder {
    /// `noise_counts`: one frame's noise per channel (a baseline's spread); floored at
    /// [`MIN_NOISE_COUNTS`].
    pub fn new(
        settings: FreehandSettings,
        frames_per_capture: u32,
        noise_counts: &[f64],
    ) -> Result<FreehandRecorder, FreehandError> {
        if frames_per_capture == 0 {
            return Err(FreehandError::Frames);
        }
        if let Some((channel, &value)) = noise_counts
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
        {
            return Err(FreehandError::Noise { channel, value });
        }
        let n = noise_counts.len();
        Ok(FreehandRecorder {
            settings,
            frames_per_capture,
            difference_noise_counts: noise_counts
                .iter()
                .map(|s| s.max(MIN_NOISE_COUNTS) * std::f64::consts::SQRT_2)
                .collect(),
            previous: None,
            sum: vec![0.0; n],
            sum_sq: vec![0.0; n],
            averaged: 0,
            next_due_s: None,
            stats: RecorderStats::default(),
        })
    }

    pub fn stats(&self) -> RecorderStats {
        self.stats
    }

    pub fn settings(&self) -> &FreehandSettings {
        &self.settings
    }

    /// The change from the frame before, RMS over the channels in units of √2 σ.
    fn change_noise(&self, previous: &[f64], raw_counts: &[f64]) -> f64 {
        let sum: f64 = raw_counts
            .iter()
            .zip(previous)
            .zip(&self.difference_noise_counts)
            .map(|((a, b), s)| ((a - b) / s).powi(2))
            .sum();
        (sum / raw_counts.len().max(1) as f64).sqrt()
    }

    /// Takes one raw frame (counts as received, 3 per sensor) at `t_s` (seconds on the
    /// session's clock).
    pub fn push(&mut self, raw_counts: &[f64], t_s: f64) -> Result<FrameVerdict, FreehandError> {
        let expected = self.difference_noise_counts.len();
        if raw_counts.len() != expected {
            return Err(FreehandError::Channels {
                what: "a frame",
                got: raw_counts.len(),
                expected,
            });
        }
        self.stats.frames += 1;
        let change = self
            .previous
            .as_deref()
            .map(|p| self.change_noise(p, raw_counts));
        match &mut self.previous {
            Some(p) => p.copy_from_slice(raw_counts),
            None => self.previous = Some(raw_counts.to_vec()),
        }
        let Some(change) = change else {
            return Ok(FrameVerdict::Waiting);
        };
        if change > self.settings.max_change_noise {
            self.stats.blurred += 1;
            self.averaged = 0;
            return Ok(FrameVerdict::Blurred {
                change_noise: change,
            });
        }
        let interval_s = 1.0 / self.settings.keep_rate_hz;
        if self.averaged == 0 {
            // A capture starts at the first frame at or after its time (to a microsecond:
            // the clock's sums round).
            if self.next_due_s.is_some_and(|due| t_s < due - 1e-6) {
                return Ok(FrameVerdict::Waiting);
            }
            self.sum.iter_mut().for_each(|v| *v = 0.0);
            self.sum_sq.iter_mut().for_each(|v| *v = 0.0);
        }
        for ((s, q), &v) in self.sum.iter_mut().zip(&mut self.sum_sq).zip(raw_counts) {
            *s += v;
            *q += v * v;
        }
        self.averaged += 1;
        if self.averaged < self.frames_per_capture {
            return Ok(FrameVerdict::Averaging);
        }
        let n = f64::from(self.averaged);
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std_counts = (self.averaged > 1).then(|| {
            self.sum_sq
                .iter()
                .zip(&mean)
                .map(|(q, m)| ((q - n * m * m) / (n - 1.0)).max(0.0).sqrt())
                .collect()
        });
        let capture = Capture {
            kind: StepKind::Freehand,
            pose: None,
            n_frames: self.averaged,
            mean_counts: mean,
            std_counts,
            t_s: Some(t_s),
        };
        self.averaged = 0;
        // Steady: the next capture is one interval after this one was due, unless the
        // recorder fell a whole interval behind (blurred frames), then one after now.
        self.next_due_s = Some(match self.next_due_s {
            Some(due) if t_s - due < interval_s => due + interval_s,
            _ => t_s + interval_s,
        });
        self.stats.kept += 1;
        Ok(FrameVerdict::Kept(capture))
    }
}

/// Coverage reaching this figure is enough to calibrate ([`Coverage::quality`]).
pub const ENOUGH_QUALITY: f64 = 0.8;

/// Which parts of the working volume and which directions of the magnet have been visited.
///
/// The volume is cut into `cells_per_axis`³ cells along its own axes (only those whose centre
/// is inside its shape count); the directions into `direction_bins` cells of equal area on the
/// sphere (the nearest of as many Fibonacci points). A cell is covered after `min_visits`.
#[derive(Debug, Clone)]
pub struct Coverage {
    volume: WorkingVolume,
    cells_per_axis: usize,
    /// For every cell of the cube, `Some(visits)` when its centre is inside the shape.
    cells: Vec<Option<u32>>,
    direction_centres: Vec<Vector3<f64>>,
    direction_visits: Vec<u32>,
    min_visits: u32,
    outside: usize,
}

impl Coverage {
    /// 4 cells per axis, 24 direction bins, 3 visits: a few seconds of slow motion per cell.
    pub fn for_volume(volume: &WorkingVolume) -> Coverage {
        Coverage::new(volume, 4, 24, 3)
    }

    pub fn new(
        volume: &WorkingVolume,
        cells_per_axis: usize,
        direction_bins: usize,
        min_visits: u32,
    ) -> Coverage {
        let k = cells_per_axis.max(1);
        let mut cells = Vec::with_capacity(k * k * k);
        for i in 0..k {
            for j in 0..k {
                for l in 0..k {
                    let u = Vector3::new(i, j, l).map(|c| (c as f64 + 0.5) / k as f64 * 2.0 - 1.0);
                    cells.push((shape_metric(volume.shape, &u) <= 1.0).then_some(0));
                }
            }
        }
        let n = direction_bins.max(1);
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let direction_centres = (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - y * y).max(0.0).sqrt();
                let a = golden * i as f64;
                Vector3::new(r * a.cos(), y, r * a.sin())
            })
            .collect();
        Coverage {
            volume: *volume,
            cells_per_axis: k,
            cells,
            direction_centres,
            direction_visits: vec![0; n],
            min_visits: min_visits.max(1),
            outside: 0,
        }
    }

    /// The volume's coordinates of a point, −1 … 1 along each half extent.
    fn unit_coordinates(&self, point_m: &Vector3<f64>) -> Vector3<f64> {
        let local = self.volume.world_from_volume.transpose() * (point_m - self.volume.centre_m);
        local.component_div(&self.volume.half_extents_m)
    }

    /// Counts a located pose; false when it is outside the volume (not counted).
    pub fn add(&mut self, pose: &MagnetPose) -> bool {
        let u = self.unit_coordinates(&pose.position_m);
        if shape_metric(self.volume.shape, &u) > 1.0 {
            self.outside += 1;
            return false;
        }
        let k = self.cells_per_axis;
        let index = |c: f64| (((c + 1.0) / 2.0 * k as f64) as usize).min(k - 1);
        let cell = (index(u.x) * k + index(u.y)) * k + index(u.z);
        if let Some(Some(v)) = self.cells.get_mut(cell) {
            *v += 1;
        }
        let d = pose.direction.normalize();
        if let Some((bin, _)) = self
            .direction_centres
            .iter()
            .enumerate()
            .map(|(i, c)| (i, c.dot(&d)))
            .max_by(|a, b| a.1.total_cmp(&b.1))
        {
            self.direction_visits[bin] += 1;
        }
        true
    }

    /// Share of the volume's cells visited at least `min_visits` times.
    pub fn volume_fraction(&self) -> f64 {
        let inside: Vec<u32> = self.cells.iter().flatten().copied().collect();
        if inside.is_empty() {
            return 0.0;
        }
        inside.iter().filter(|&&v| v >= self.min_visits).count() as f64 / inside.len() as f64
    }

    /// Share of the direction bins visited at least `min_visits` times.
    pub fn direction_fraction(&self) -> f64 {
        self.direction_visits
            .iter()
            .filter(|&&v| v >= self.min_visits)
            .count() as f64
            / self.direction_visits.len() as f64
    }

    /// The coverage's figure: the lesser of the two fractions (a calibration needs both the
    /// places and the directions), 0 … 1; [`ENOUGH_QUALITY`] is enough.
    pub fn quality(&self) -> f64 {
        self.volume_fraction().min(self.direction_fraction())
    }

    pub fn is_enough(&self) -> bool {
        self.quality() >= ENOUGH_QUALITY
    }

    /// Poses counted outside the volume.
    pub fn outside(&self) -> usize {
        self.outside
    }

    /// Visits per cell for a volume view: (cell centre in world metres, visits), inside cells
    /// only.
    pub fn cell_visits(&self) -> Vec<(Vector3<f64>, u32)> {
        let k = self.cells_per_axis;
        let mut out = Vec::new();
        for (n, visits) in self.cells.iter().enumerate() {
            if let Some(v) = visits {
                let (i, j, l) = (n / (k * k), (n / k) % k, n % k);
                let u = Vector3::new(i, j, l).map(|c| (c as f64 + 0.5) / k as f64 * 2.0 - 1.0);
                let local = u.component_mul(&self.volume.half_extents_m);
                out.push((
                    self.volume.centre_m + self.volume.world_from_volume * local,
                    *v,
                ));
            }
        }
        out
    }

    /// Visits per direction bin for a direction sphere: (bin centre, visits).
    pub fn direction_visits(&self) -> Vec<(Vector3<f64>, u32)> {
        self.direction_centres
            .iter()
            .copied()
            .zip(self.direction_visits.iter().copied())
            .collect()
    }

    /// "coverage 0.85 (volume 0.90, directions 0.85): enough".
    pub fn describe(&self) -> String {
        format!(
            "coverage {:.2} (volume {:.2}, directions {:.2}): {}",
            self.quality(),
            self.volume_fraction(),
            self.direction_fraction(),
            if self.is_enough() {
                "enough"
            } else {
                "keep moving the magnet"
            }
        )
    }
}

/// 1 on the shape's surface, below 1 inside, for coordinates in units of the half extents.
pub fn shape_metric(shape: VolumeShape, u: &Vector3<f64>) -> f64 {
    match shape {
        VolumeShape::Box => u.x.abs().max(u.y.abs()).max(u.z.abs()),
        VolumeShape::Cylinder => (u.x * u.x + u.y * u.y).sqrt().max(u.z.abs()),
        VolumeShape::Ellipsoid => u.norm(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn settings() -> FreehandSettings {
        FreehandSettings {
            duration_s: 10.0,
            keep_rate_hz: 10.0,
            max_change_noise: 5.0,
        }
    }

    #[test]
    fn keeps_frames_at_a_steady_rate_and_drops_blurred_ones() {
        let mut r = FreehandRecorder::new(settings(), 1, &[1.0, 1.0, 1.0]).unwrap();
        let mut kept_at = Vec::new();
        // 100 frames/s for 1 s, still magnet (changes well under the noise).
        for i in 0..100 {
            let t = i as f64 / 100.0;
            let v = 1000.0 + (i % 2) as f64 * 0.5;
            if let FrameVerdict::Kept(c) = r.push(&[v, v, v], t).unwrap() {
                assert_eq!(c.kind, StepKind::Freehand);
                assert!(c.pose.is_none() && c.std_counts.is_none());
                kept_at.push(t);
            }
        }
        // First frame has nothing to compare with; then one every 0.1 s.
        assert_eq!(kept_at.len(), 10, "{kept_at:?}");
        for w in kept_at.windows(2) {
            assert!((w[1] - w[0] - 0.1).abs() < 1e-9, "{kept_at:?}");
        }
        // A jump of 20 σ in every channel is a blur (20/√2 ≈ 14 > 5), and is not kept.
        let v = r.push(&[1020.0, 1020.0, 1020.0], 1.2).unwrap();
        match v {
            FrameVerdict::Blurred { change_noise } => {
                assert!(
                    (change_noise - 20.0 / 2f64.sqrt()).abs() < 0.5,
                    "{change_noise}"
                )
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(r.stats().blurred, 1);
        assert_eq!(r.stats().kept, 10);
        // Averaging: 3 frames per capture, a blur in the middle starts over.
        let mut r = FreehandRecorder::new(settings(), 3, &[1.0]).unwrap();
        let verdicts: Vec<FrameVerdict> = [0.0, 0.0, 1.0, 50.0, 50.0, 51.0, 52.0]
            .iter()
            .enumerate()
            .map(|(i, &v)| r.push(&[v], i as f64 * 0.01).unwrap())
            .collect();
        assert_eq!(verdicts[0], FrameVerdict::Waiting);
        assert_eq!(verdicts[2], FrameVerdict::Averaging);
        assert!(matches!(verdicts[3], FrameVerdict::Blurred { .. }));
        match &verdicts[6] {
            FrameVerdict::Kept(c) => {
                assert_eq!(c.n_frames, 3);
                assert!((c.mean_counts[0] - 51.0).abs() < 1e-12);
                assert!((c.std_counts.as_ref().unwrap()[0] - 1.0).abs() < 1e-12);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            FreehandRecorder::new(settings(), 1, &[1.0])
                .unwrap()
                .push(&[1.0, 2.0], 0.0),
            Err(FreehandError::Channels {
                what: "a frame",
                got: 2,
                expected: 1
            })
        );
        assert!(FreehandRecorder::new(settings(), 1, &[f64::NAN]).is_err());
    }

    #[test]
    fn coverage_grows_with_the_visited_cells_and_directions() {
        let volume = WorkingVolume {
            shape: VolumeShape::Box,
            centre_m: Vector3::new(0.0, 0.1, 0.0),
            world_from_volume: Matrix3::identity(),
            half_extents_m: Vector3::new(0.1, 0.05, 0.1),
        };
        let mut c = Coverage::new(&volume, 2, 6, 1);
        assert_eq!(c.quality(), 0.0);
        // One corner cell, one direction: 1/8 of the volume, 1/6 of the directions.
        assert!(c.add(&MagnetPose::new(
            Vector3::new(0.05, 0.12, 0.05),
            Vector3::y()
        )));
        assert!((c.volume_fraction() - 0.125).abs() < 1e-12);
        assert!((c.direction_fraction() - 1.0 / 6.0).abs() < 1e-12);
        assert!(!c.add(&MagnetPose::new(Vector3::new(0.5, 0.1, 0.0), Vector3::y())));
        assert_eq!(c.outside(), 1);
        // Every cell centre with each bin's direction: everything covered.
        let cells: Vec<Vector3<f64>> = c.cell_visits().iter().map(|(p, _)| *p).collect();
        assert_eq!(cells.len(), 8);
        let bins: Vec<Vector3<f64>> = c.direction_visits().iter().map(|(d, _)| *d).collect();
        for p in &cells {
            for d in &bins {
                assert!(c.add(&MagnetPose::new(*p, *d)));
            }
        }
        assert_eq!(c.volume_fraction(), 1.0);
        assert_eq!(c.direction_fraction(), 1.0);
        assert!(c.is_enough(), "{}", c.describe());
        // A cylinder leaves the cube's corner cells out.
        let cyl = Coverage::new(
            &WorkingVolume {
                shape: VolumeShape::Cylinder,
                ..volume
            },
            4,
            6,
            1,
        );
        assert_eq!(cyl.cell_visits().len(), 4 * 12);
    }
}

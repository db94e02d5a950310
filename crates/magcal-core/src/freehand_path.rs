//! The simulator's freehand recording (SPEC §5.2): a smooth random path of the magnet through
//! the working volume, read by the virtual rig at its frame rate and kept by the same
//! [`FreehandRecorder`] as the workbench's.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::captures::{Capture, CaptureSet};
use crate::freehand::{FrameVerdict, FreehandRecorder, RecorderStats, shape_metric};
use crate::physics::MagnetPose;
use crate::protocol::{FreehandSettings, StepKind};
use crate::rig::Rig;
use crate::simulator::{SimConfig, Truth, VirtualRig};
use crate::volume::WorkingVolume;

/// The highest frequency of a hand's path (Hz): a slow sweep, about 3 cm/s across a
/// 20 cm volume.
pub const HAND_FREQUENCY_HZ: f64 = 0.05;

/// Sinusoids per coordinate: enough for a path that does not repeat within minutes.
const TERMS: usize = 3;
/// The path keeps within this share of the volume's half extents (a hand is not at the edge).
const REACH: f64 = 0.9;

/// A smooth random path: every coordinate (in the volume's frame, in units of its half
/// extents) and every component of the direction is a sum of slow sinusoids.
#[derive(Debug, Clone)]
pub struct FreehandPath {
    volume: WorkingVolume,
    /// (amplitude, frequency Hz, phase rad) per term, per coordinate.
    position: [[(f64, f64, f64); TERMS]; 3],
    direction: [[(f64, f64, f64); TERMS]; 3],
}

impl FreehandPath {
    /// A path through `volume` drawn from `seed`: positions vary at 0.01 … `max_frequency_hz`,
    /// directions a little faster (a hand turns the magnet as it goes).
    pub fn random(volume: &WorkingVolume, seed: u64, max_frequency_hz: f64) -> FreehandPath {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let max_f = max_frequency_hz.max(0.011);
        let mut draw = |amplitude: f64, f_hi: f64| -> [[(f64, f64, f64); TERMS]; 3] {
            [0; 3].map(|_| {
                [0; TERMS].map(|_| {
                    (
                        amplitude * rng.random_range(0.5..1.0),
                        rng.random_range(0.01..f_hi),
                        rng.random_range(0.0..std::f64::consts::TAU),
                    )
                })
            })
        };
        let position = draw(1.0 / TERMS as f64, max_f);
        let direction = draw(1.0, 1.5 * max_f);
        FreehandPath {
            volume: *volume,
            position,
            direction,
        }
    }

    fn sum(terms: &[(f64, f64, f64); TERMS], t_s: f64) -> f64 {
        terms
            .iter()
            .map(|(a, f, p)| a * (std::f64::consts::TAU * f * t_s + p).sin())
            .sum()
    }

    /// A pose drawn uniformly where the path goes (within its reach of the volume), any
    /// direction: a held-out test.
    pub fn random_pose(&self, rng: &mut impl Rng) -> MagnetPose {
        let u = loop {
            let u = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0));
            if shape_metric(self.volume.shape, &u) <= 1.0 {
                break u;
            }
        };
        let direction = loop {
            let v = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0));
            if (1e-3..=1.0).contains(&v.norm()) {
                break v.normalize();
            }
        };
        let local = (u * REACH).component_mul(&self.volume.half_extents_m);
        MagnetPose::new(
            self.volume.centre_m + self.volume.world_from_volume * local,
            direction,
        )
    }

    /// Where the magnet is at `t_s` seconds into the recording.
    pub fn pose_at(&self, t_s: f64) -> MagnetPose {
        let mut u = Vector3::from_fn(|i, _| Self::sum(&self.position[i], t_s));
        // Pulled in where the sum overshoots the shape (a cylinder's or ellipsoid's corners).
        let metric = shape_metric(self.volume.shape, &u);
        if metric > 1.0 {
            u /= metric;
        }
        let local = (u * REACH).component_mul(&self.volume.half_extents_m);
        let position = self.volume.centre_m + self.volume.world_from_volume * local;
        let d = Vector3::from_fn(|i, _| Self::sum(&self.direction[i], t_s));
        let direction = d
            .try_normalize(1e-9)
            .unwrap_or_else(|| Vector3::new(1.0, 0.0, 0.0));
        MagnetPose::new(position, direction)
    }
}

/// A simulated freehand recording.
pub struct SimulatedFreehand {
    /// A baseline, the kept freehand captures, a closing baseline.
    pub captures: CaptureSet,
    /// Where the magnet really was at each capture (`None` for the baselines).
    pub true_poses: Vec<Option<MagnetPose>>,
    pub stats: RecorderStats,
    pub truth: Truth,
}

impl SimulatedFreehand {
    /// The protocol step each capture is filed under: the opening baseline is step 0, the
    /// closing one the last step, every kept frame the freehand step; the held-out tests
    /// belong to no step.
    pub fn steps(&self, protocol: &crate::protocol::Protocol) -> Vec<Option<usize>> {
        let freehand_step = protocol
            .steps
            .iter()
            .position(|s| s.kind == StepKind::Freehand);
        let last = self.captures.captures.len().saturating_sub(1);
        self.captures
            .captures
            .iter()
            .enumerate()
            .map(|(i, capture)| match capture.kind {
                StepKind::Baseline if i == 0 => Some(0),
                StepKind::Baseline if i == last => protocol.steps.len().checked_sub(1),
                StepKind::Freehand => freehand_step,
                _ => None,
            })
            .collect()
    }
}

/// Records `duration_s` of freehand motion along `path` on a virtual rig: a baseline of
/// `baseline_frames` (the recorder's noise comes from its spread), the frames at the rig's
/// frame rate kept by a [`FreehandRecorder`] with `settings`, then a closing baseline.
/// `change` alters the truth after the rig is made (a check's "what changed"). Before the
/// closing baseline, `config.test_poses` held-out `test` captures at random poses in the path's
/// volume (`baseline_frames` frames each), carrying their true pose.
pub fn simulate_freehand(
    rig: &Rig,
    config: &SimConfig,
    settings: &FreehandSettings,
    baseline_frames: u32,
    path: &FreehandPath,
    change: Option<&dyn Fn(&mut Truth)>,
) -> Result<SimulatedFreehand, crate::freehand::FreehandError> {
    let mut vr = VirtualRig::new(rig.clone(), config.clone());
    if let Some(change) = change {
        vr.change_truth(change);
    }
    vr.set_true_pose(None);
    let baseline = vr.capture(StepKind::Baseline, None, baseline_frames.max(2));
    let noise = baseline
        .std_counts
        .clone()
        .unwrap_or_else(|| vec![config.noise_counts; baseline.mean_counts.len()]);
    let mut recorder = FreehandRecorder::new(*settings, 1, &noise)?;
    let mut captures = vec![baseline];
    let mut true_poses = vec![None];
    let frame_s = 1.0 / config.frame_rate_hz.max(1e-3);
    let start_s = vr.time_s();
    let frames = (settings.duration_s / frame_s).round() as usize;
    for i in 0..frames {
        let t = i as f64 * frame_s;
        let pose = path.pose_at(t);
        vr.set_true_pose(Some(pose));
        vr.advance_s(frame_s);
        let raw: Vec<f64> = vr.frame_counts().into_iter().map(f64::from).collect();
        if let FrameVerdict::Kept(c) = recorder.push(&raw, start_s + t)? {
            captures.push(c);
            true_poses.push(Some(pose));
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x7E57);
    for _ in 0..config.test_poses {
        let pose = path.random_pose(&mut rng);
        vr.set_true_pose(Some(pose));
        captures.push(vr.capture(StepKind::Test, Some(pose), baseline_frames.max(1)));
        true_poses.push(Some(pose));
    }
    vr.set_true_pose(None);
    captures.push(vr.capture(StepKind::Baseline, None, baseline_frames.max(2)));
    true_poses.push(None);
    Ok(SimulatedFreehand {
        captures: CaptureSet {
            sensor_count: rig.sensor_count(),
            captures,
        },
        true_poses,
        stats: recorder.stats(),
        truth: vr.truth().clone(),
    })
}

/// A capture's true pose kept as its pose, for tests that check a fit against the truth.
pub fn with_true_pose(capture: &Capture, pose: MagnetPose) -> Capture {
    Capture {
        pose: Some(pose),
        ..capture.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_path_is_smooth_stays_inside_and_the_recording_keeps_frames() {
        let rig = Rig::default_rig();
        let (volume, _) = rig.working_volume(&[]);
        let path = FreehandPath::random(&volume, 7, 0.08);
        let mut previous = path.pose_at(0.0);
        let mut max_speed_m_s: f64 = 0.0;
        for i in 1..6000 {
            let p = path.pose_at(i as f64 * 0.01);
            assert!(volume.contains(&p.position_m, 0.0), "{p:?} outside");
            max_speed_m_s = max_speed_m_s.max((p.position_m - previous.position_m).norm() / 0.01);
            previous = p;
        }
        // Slow: a hand, not a throw (0.08 Hz over the volume's extent).
        assert!(max_speed_m_s < 0.15, "{max_speed_m_s} m/s");
        assert!(max_speed_m_s > 0.005, "{max_speed_m_s} m/s");
        let settings = FreehandSettings {
            duration_s: 5.0,
            keep_rate_hz: 10.0,
            max_change_noise: 1e6,
        };
        let config = SimConfig::default();
        let sim = simulate_freehand(&rig, &config, &settings, 20, &path, None).unwrap();
        let kinds: Vec<StepKind> = sim.captures.captures.iter().map(|c| c.kind).collect();
        assert_eq!(kinds[0], StepKind::Baseline);
        assert_eq!(*kinds.last().unwrap(), StepKind::Baseline);
        // 5 s at 10 per second (the first frame has nothing to compare with).
        assert!((49..=50).contains(&sim.stats.kept), "{:?}", sim.stats);
        assert_eq!(sim.captures.captures.len(), sim.stats.kept + 2);
        // A strict blur threshold keeps fewer: the path moves.
        let strict = FreehandSettings {
            max_change_noise: 1.5,
            ..settings
        };
        let sim2 = simulate_freehand(&rig, &config, &strict, 20, &path, None).unwrap();
        assert!(
            sim2.stats.blurred > 0 && sim2.stats.kept < sim.stats.kept,
            "{:?}",
            sim2.stats
        );
    }
}

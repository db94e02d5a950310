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

/// Where anchors sit: this share of the volume's half extents from its centre, inside every
/// shape (the unit sphere of the volume's frame is within its box, cylinder and ellipsoid)
/// and clear of its sides, as a platform reaches.
const ANCHOR_REACH: f64 = 0.6;

/// `n` anchor poses (SPEC §5.2) spread over `volume`: on the sphere of [`ANCHOR_REACH`] of its
/// half extents in its own frame, at Fibonacci points (evenly spread, no three on a line), the
/// magnet along the volume's axes in turn (as a platform holds it).
pub fn anchor_poses(volume: &WorkingVolume, n: usize) -> Vec<MagnetPose> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            // Heights from near one pole to near the other, turning by the golden angle.
            let z = 1.0 - (2.0 * i as f64 + 1.0) / n as f64;
            let r = (1.0 - z * z).max(0.0).sqrt();
            let turn = golden * i as f64;
            let u = Vector3::new(r * turn.cos(), r * turn.sin(), z);
            let local = (u * ANCHOR_REACH).component_mul(&volume.half_extents_m);
            let axis = volume.world_from_volume.column(i % 3).into_owned();
            MagnetPose::new(volume.centre_m + volume.world_from_volume * local, axis)
        })
        .collect()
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
        let mut anchor_steps = protocol
            .steps
            .iter()
            .enumerate()
            .filter(|(_, s)| s.kind == StepKind::Pose)
            .map(|(i, _)| i);
        self.captures
            .captures
            .iter()
            .enumerate()
            .map(|(i, capture)| match capture.kind {
                StepKind::Baseline if i == 0 => Some(0),
                StepKind::Baseline if i == last => protocol.steps.len().checked_sub(1),
                StepKind::Freehand => freehand_step,
                // Anchors, in the order of the protocol's pose steps.
                StepKind::Pose => anchor_steps.next(),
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
    simulate_freehand_with_anchors(rig, config, settings, baseline_frames, path, &[], change)
}

/// [`simulate_freehand`] with anchor poses (SPEC §5.2): after the opening baseline, the
/// magnet is placed on the platform at each of `anchors` (`Step`s of kind `pose`, with the
/// simulator's placement scatter, as a platform protocol's poses are) and captured with the
/// step's frames, before the freehand motion; each `pose` capture carries its nominal pose.
pub fn simulate_freehand_with_anchors(
    rig: &Rig,
    config: &SimConfig,
    settings: &FreehandSettings,
    baseline_frames: u32,
    path: &FreehandPath,
    anchors: &[crate::protocol::Step],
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
    for step in anchors.iter().filter(|s| s.kind == StepKind::Pose) {
        vr.place_magnet(step.pose);
        captures.push(vr.capture(StepKind::Pose, step.pose, step.frames));
        true_poses.push(vr.true_pose());
    }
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

    /// Anchors spread over any volume (no constant of a rig): inside it, not on one line,
    /// along its axes; placed with the platform's scatter and filed under the pose steps.
    #[test]
    fn anchors_spread_over_the_volume_and_are_placed_with_the_scatter() {
        use crate::volume::VolumeShape;
        let rig = Rig::default_rig();
        let (ring, _) = rig.working_volume(&[]);
        let tilted = WorkingVolume {
            shape: VolumeShape::Box,
            centre_m: Vector3::new(0.3, -0.1, 0.05),
            world_from_volume: *nalgebra::Rotation3::from_euler_angles(0.3, 0.2, -0.4).matrix(),
            half_extents_m: Vector3::new(0.02, 0.3, 0.1),
        };
        for volume in [ring, tilted] {
            let anchors = anchor_poses(&volume, 5);
            assert_eq!(anchors.len(), 5);
            for (i, a) in anchors.iter().enumerate() {
                assert!(
                    volume.contains(&a.position_m, 0.0),
                    "{a:?} outside {volume:?}"
                );
                let axis = volume.world_from_volume.column(i % 3).into_owned();
                assert!((a.direction - axis).norm() < 1e-12);
            }
            // Every three span a triangle, of a size the volume's extents set.
            let smallest = volume.half_extents_m.min();
            for i in 0..5 {
                for j in i + 1..5 {
                    for k in j + 1..5 {
                        let (a, b, c) = (
                            anchors[i].position_m,
                            anchors[j].position_m,
                            anchors[k].position_m,
                        );
                        let area = (b - a).cross(&(c - a)).norm() / 2.0;
                        assert!(area > 1e-3 * smallest * smallest, "{i} {j} {k}: {area}");
                    }
                }
            }
        }
        let settings = FreehandSettings {
            duration_s: 3.0,
            ..FreehandSettings::default()
        };
        let protocol =
            crate::protocol::Protocol::freehand_with_anchors(settings, &anchor_poses(&ring, 3), 20)
                .unwrap();
        let config = SimConfig::default();
        let path = FreehandPath::random(&ring, 3, HAND_FREQUENCY_HZ);
        let sim = simulate_freehand_with_anchors(
            &rig,
            &config,
            &settings,
            20,
            &path,
            &protocol.steps,
            None,
        )
        .unwrap();
        let steps = sim.steps(&protocol);
        let rows = sim
            .captures
            .captures
            .iter()
            .zip(&sim.true_poses)
            .zip(&steps);
        for (i, ((c, truth), step)) in rows.enumerate().skip(1).take(3) {
            assert_eq!(c.kind, StepKind::Pose);
            assert_eq!(c.n_frames, 20);
            assert_eq!(c.pose, protocol.steps[i].pose);
            assert_eq!(*step, Some(i));
            // Where the magnet really was: off the nominal pose by the placement scatter.
            let off = (truth.unwrap().position_m - c.pose.unwrap().position_m).norm();
            assert!(
                off > 0.0 && off < 6.0 * config.placement_sigma_m,
                "{off} m off"
            );
        }
        assert_eq!(sim.captures.captures[4].kind, StepKind::Freehand);
        assert_eq!(steps[4], Some(4));
    }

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

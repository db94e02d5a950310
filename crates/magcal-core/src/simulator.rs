//! The virtual rig: the nominal array perturbed by a seeded "truth", seen through the ADC chain.
//!
//! The simulator stands in for the hardware everywhere (the GUI's default source, the virtual
//! serial device, tests). Its truth is exportable so a calibration can be checked against it.

use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::captures::{Capture, CaptureSet};
use crate::model::{ArrayModel, SensorModel};
use crate::physics::MagnetPose;
use crate::protocol::{Protocol, StepKind};
use crate::rig::Rig;

/// A fault to inject into the virtual array (SPEC: dead sensor; issue 5: the health checks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Fault {
    /// The axis no longer responds to the field: offset plus noise only.
    DeadChannel { sensor_id: u32, axis: usize },
    /// The axis reads one constant value, without noise.
    StuckChannel {
        sensor_id: u32,
        axis: usize,
        counts: u16,
    },
    /// The whole sensor is noisier than the 1–2 counts of a healthy one.
    NoisySensor { sensor_id: u32, noise_counts: f64 },
    /// The sensor's offset sits near the top rail, so the magnet drives it into clipping.
    SaturatedSensor { sensor_id: u32 },
    /// The sensor was mounted turned 180° about the vertical.
    BackwardsSensor { sensor_id: u32 },
}

/// The standard fault set of `--faults` (issue 6's robustness figure): a dead channel, a noisy
/// sensor, a saturated sensor; plus one pose misplaced by 2 cm (see [`SimConfig::misplaced_pose`]).
pub fn standard_faults() -> Vec<Fault> {
    vec![
        Fault::DeadChannel {
            sensor_id: 5,
            axis: 1,
        },
        Fault::NoisySensor {
            sensor_id: 12,
            noise_counts: 12.0,
        },
        Fault::SaturatedSensor { sensor_id: 20 },
    ]
}

/// One calibration pose placed wrongly (e.g. one hole off on the platform).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MisplacedPose {
    /// Index among the non-baseline steps of the protocol, from 0.
    pub pose_index: usize,
    pub offset_m: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    pub seed: u64,
    /// Per-axis σ of the true sensor position about the nominal one.
    pub position_sigma_m: f64,
    /// σ of the angle of each sensor's mounting rotation.
    pub axis_rotation_sigma_rad: f64,
    /// σ of each axis's own tilt away from orthogonality.
    pub non_orthogonality_sigma_rad: f64,
    /// Relative σ of each axis's sensitivity (0.1 = 10 %), truncated at ±2.5 σ.
    pub sensitivity_sigma: f64,
    /// σ of each channel's electronic offset.
    pub offset_sigma_counts: f64,
    /// The Earth's field at the array (world axes).
    pub earth_field_t: [f64; 3],
    /// Per-sensor σ of the local distortion of the background field (steel nearby).
    pub local_distortion_sigma_t: f64,
    /// Per-reading noise of a healthy channel.
    pub noise_counts: f64,
    /// Platform tolerance: per-axis σ of where a placed magnet really is.
    pub placement_sigma_m: f64,
    /// Platform tolerance: σ of the angle of a placed magnet's direction.
    pub placement_sigma_rad: f64,
    /// The magnet's true moment; `None` uses the rig's nominal.
    pub moment_am2: Option<f64>,
    pub faults: Vec<Fault>,
    pub misplaced_pose: Option<MisplacedPose>,
    /// Held-out `test` captures at random poses in the working volume added after the protocol.
    pub test_poses: usize,
    /// Frames averaged per step in [`simulate_session`]; `None` uses the protocol's numbers.
    pub frames_per_step: Option<u32>,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            position_sigma_m: 0.006,
            axis_rotation_sigma_rad: 4f64.to_radians(),
            non_orthogonality_sigma_rad: 1f64.to_radians(),
            sensitivity_sigma: 0.10,
            offset_sigma_counts: 40.0,
            earth_field_t: [18e-6, -42e-6, 20e-6],
            local_distortion_sigma_t: 3e-6,
            noise_counts: 1.5,
            placement_sigma_m: 0.0005,
            placement_sigma_rad: 0.5f64.to_radians(),
            moment_am2: None,
            faults: Vec::new(),
            misplaced_pose: None,
            test_poses: 0,
            frames_per_step: None,
        }
    }
}

impl SimConfig {
    /// Default settings plus the standard fault set and one pose misplaced by 2 cm.
    pub fn with_standard_faults(mut self) -> Self {
        self.faults = standard_faults();
        self.misplaced_pose = Some(MisplacedPose {
            pose_index: 40,
            offset_m: [0.02, 0.0, 0.0],
        });
        self
    }
}

/// The truth about one sensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensorTruth {
    pub id: u32,
    pub position_m: [f64; 3],
    /// Rows: the true (unit, slightly non-orthogonal) sensing directions in world axes.
    pub axes: [[f64; 3]; 3],
    /// Relative sensitivity of each axis (1 = nominal).
    pub sensitivity: [f64; 3],
    /// Counts per tesla, rows sensor axes: diag(sensitivity · nominal) · axes.
    pub gain_counts_per_tesla: [[f64; 3]; 3],
    /// Electronic offset of each channel relative to the nominal zero-field counts.
    pub adc_offset_counts: [f64; 3],
    /// Background field at the sensor (Earth plus local distortion), world axes.
    pub background_field_t: [f64; 3],
    /// What the sensor reads with the magnet removed (noise-free).
    pub offset_counts: [f64; 3],
    pub noise_counts: f64,
}

/// Everything the simulator decided; exportable as TOML (`truth.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    pub rig_name: String,
    pub seed: u64,
    pub moment_am2: f64,
    pub faults: Vec<Fault>,
    pub sensors: Vec<SensorTruth>,
}

fn m3(a: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| a[r][c])
}

fn a3(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|r| [0, 1, 2].map(|c| m[(r, c)]))
}

impl Truth {
    /// The true array as the measurement model sees it.
    pub fn array_model(&self) -> ArrayModel {
        ArrayModel {
            sensors: self
                .sensors
                .iter()
                .map(|s| SensorModel {
                    id: s.id,
                    position_m: Vector3::from(s.position_m),
                    gain_counts_per_tesla: m3(&s.gain_counts_per_tesla),
                    offset_counts: Vector3::from(s.offset_counts),
                })
                .collect(),
            moment_am2: self.moment_am2,
            excluded_channels: Vec::new(),
        }
    }

    pub fn to_toml_string(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    pub fn from_toml_str(text: &str) -> Result<Truth, toml::de::Error> {
        toml::from_str(text)
    }
}

fn normal3(rng: &mut ChaCha8Rng, sigma: f64) -> Vector3<f64> {
    Vector3::from_fn(|_, _| {
        let z: f64 = StandardNormal.sample(rng);
        z * sigma
    })
}

/// A random rotation whose angle has RMS `sigma_rad`.
fn small_rotation(rng: &mut ChaCha8Rng, sigma_rad: f64) -> Rotation3<f64> {
    Rotation3::from_scaled_axis(normal3(rng, sigma_rad / 3f64.sqrt()))
}

/// The simulated array with a magnet that can be placed, removed and read.
pub struct VirtualRig {
    nominal: Rig,
    config: SimConfig,
    truth: Truth,
    model: ArrayModel,
    true_pose: Option<MagnetPose>,
    /// Noise-free raw counts for the current pose, cached between frames.
    ideal_counts: Vec<f64>,
    rng: ChaCha8Rng,
    noise: Vec<f64>,
    stuck: Vec<Option<u16>>,
    max_counts: f64,
}

impl VirtualRig {
    pub fn new(nominal: Rig, config: SimConfig) -> VirtualRig {
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let adc = nominal.readout;
        let counts_per_tesla = adc.counts_per_tesla();
        let earth = Vector3::from(config.earth_field_t);
        let moment_am2 = config.moment_am2.unwrap_or(nominal.magnet.moment_am2);
        let mut sensors = Vec::with_capacity(nominal.sensors.len());
        for s in &nominal.sensors {
            let position = s.position_m + normal3(&mut rng, config.position_sigma_m);
            let mount = small_rotation(&mut rng, config.axis_rotation_sigma_rad);
            let mut axes = Matrix3::zeros();
            for r in 0..3 {
                let nominal_axis = s.axes.row(r).transpose();
                let tilted = small_rotation(&mut rng, config.non_orthogonality_sigma_rad)
                    * (mount * nominal_axis);
                axes.set_row(r, &tilted.normalize().transpose());
            }
            let sensitivity = [0; 3].map(|_| {
                let z: f64 = StandardNormal.sample(&mut rng);
                1.0 + config.sensitivity_sigma * z.clamp(-2.5, 2.5)
            });
            let adc_offset = normal3(&mut rng, config.offset_sigma_counts);
            let background = earth + normal3(&mut rng, config.local_distortion_sigma_t);
            sensors.push((s.id, position, axes, sensitivity, adc_offset, background));
        }
        let mut truth_sensors = Vec::with_capacity(sensors.len());
        for (id, position, mut axes, sensitivity, mut adc_offset, background) in sensors {
            let mut noise = config.noise_counts;
            for f in &config.faults {
                match *f {
                    Fault::NoisySensor {
                        sensor_id,
                        noise_counts,
                    } if sensor_id == id => noise = noise_counts,
                    Fault::BackwardsSensor { sensor_id } if sensor_id == id => {
                        axes = Rotation3::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI)
                            .matrix()
                            * axes.transpose();
                        axes = axes.transpose();
                    }
                    _ => {}
                }
            }
            let mut gain = Matrix3::zeros();
            for (r, k) in sensitivity.iter().enumerate() {
                gain.set_row(r, &(axes.row(r) * (k * counts_per_tesla)));
            }
            for f in &config.faults {
                if let Fault::DeadChannel { sensor_id, axis } = *f
                    && sensor_id == id
                    && axis < 3
                {
                    gain.set_row(axis, &nalgebra::RowVector3::zeros());
                }
            }
            if config
                .faults
                .contains(&Fault::SaturatedSensor { sensor_id: id })
            {
                // Park the baseline ~900 counts (≈ 15 µT) under the top rail.
                let parked = Vector3::repeat(adc.max_counts() - 900.0);
                adc_offset = parked - Vector3::repeat(adc.zero_field_counts()) - gain * background;
            }
            let offset = Vector3::repeat(adc.zero_field_counts()) + adc_offset + gain * background;
            truth_sensors.push(SensorTruth {
                id,
                position_m: position.into(),
                axes: a3(&axes),
                sensitivity,
                gain_counts_per_tesla: a3(&gain),
                adc_offset_counts: adc_offset.into(),
                background_field_t: background.into(),
                offset_counts: offset.into(),
                noise_counts: noise,
            });
        }
        let truth = Truth {
            rig_name: nominal.name.clone(),
            seed: config.seed,
            moment_am2,
            faults: config.faults.clone(),
            sensors: truth_sensors,
        };
        let model = truth.array_model();
        let n = nominal.channel_count();
        let mut stuck = vec![None; n];
        for f in &config.faults {
            if let Fault::StuckChannel {
                sensor_id,
                axis,
                counts,
            } = *f
                && let Some(i) = nominal.sensor_index(sensor_id)
                && axis < 3
            {
                stuck[3 * i + axis] = Some(counts);
            }
        }
        let noise = truth
            .sensors
            .iter()
            .flat_map(|s| [s.noise_counts; 3])
            .collect();
        let ideal_counts = model.predict_raw_counts(None);
        VirtualRig {
            max_counts: adc.max_counts(),
            nominal,
            config,
            truth,
            model,
            true_pose: None,
            ideal_counts,
            rng,
            noise,
            stuck,
        }
    }

    pub fn nominal_rig(&self) -> &Rig {
        &self.nominal
    }

    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    pub fn truth(&self) -> &Truth {
        &self.truth
    }

    pub fn sensor_count(&self) -> usize {
        self.nominal.sensor_count()
    }

    /// Where the magnet really is (`None`: removed).
    pub fn true_pose(&self) -> Option<MagnetPose> {
        self.true_pose
    }

    /// Places the magnet at a nominal pose as an operator would, with the platform's placement
    /// error, and returns where it really is. `None` removes it (for a baseline).
    pub fn place_magnet(&mut self, nominal: Option<MagnetPose>) -> Option<MagnetPose> {
        let actual = nominal.map(|p| {
            let position = p.position_m + normal3(&mut self.rng, self.config.placement_sigma_m);
            let tilt = small_rotation(&mut self.rng, self.config.placement_sigma_rad);
            MagnetPose::new(position, tilt * p.direction)
        });
        self.set_true_pose(actual);
        actual
    }

    /// Puts the magnet exactly at `pose` (no placement error).
    pub fn set_true_pose(&mut self, pose: Option<MagnetPose>) {
        self.true_pose = pose;
        self.ideal_counts = self.model.predict_raw_counts(pose.as_ref());
    }

    /// Noise-free raw counts (before quantisation) for the current pose.
    pub fn ideal_counts(&self) -> &[f64] {
        &self.ideal_counts
    }

    /// One frame: noise, quantisation and clipping at the ADC rails, stuck channels.
    pub fn frame_counts(&mut self) -> Vec<u16> {
        let mut out = Vec::with_capacity(self.ideal_counts.len());
        for (i, &ideal) in self.ideal_counts.iter().enumerate() {
            if let Some(value) = self.stuck[i] {
                out.push(value);
                continue;
            }
            let z: f64 = StandardNormal.sample(&mut self.rng);
            let v = (ideal + z * self.noise[i])
                .round()
                .clamp(0.0, self.max_counts);
            out.push(v as u16);
        }
        out
    }

    /// Mean and standard deviation per channel over `frames` frames at the current pose.
    pub fn capture(&mut self, kind: StepKind, nominal: Option<MagnetPose>, frames: u32) -> Capture {
        let frames = frames.max(1);
        let n = self.ideal_counts.len();
        let mut sum = vec![0.0; n];
        let mut sum_sq = vec![0.0; n];
        for _ in 0..frames {
            for (i, c) in self.frame_counts().into_iter().enumerate() {
                let c = c as f64;
                sum[i] += c;
                sum_sq[i] += c * c;
            }
        }
        let count = frames as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / count).collect();
        let std: Vec<f64> = sum_sq
            .iter()
            .zip(&mean)
            .map(|(sq, m)| {
                if frames > 1 {
                    ((sq - count * m * m) / (count - 1.0)).max(0.0).sqrt()
                } else {
                    0.0
                }
            })
            .collect();
        Capture {
            kind,
            pose: nominal,
            n_frames: frames,
            mean_counts: mean,
            std_counts: Some(std),
            t_s: None,
        }
    }

    /// A random pose in the working volume, for held-out tests: well inside the frame,
    /// between the lowest and highest platform heights, any direction.
    pub fn random_working_pose(&mut self) -> MagnetPose {
        let x = self.rng.random_range(-0.12..0.12);
        let y = self.rng.random_range(0.08..0.27);
        let z = self.rng.random_range(-0.08..0.08);
        let direction = loop {
            let v = normal3(&mut self.rng, 1.0);
            if v.norm() > 1e-6 {
                break v.normalize();
            }
        };
        MagnetPose::new(Vector3::new(x, y, z), direction)
    }
}

/// A complete simulated session.
pub struct SimulatedSession {
    pub captures: CaptureSet,
    pub truth: Truth,
    /// Where the magnet really was for each capture (`None` for baselines).
    pub true_poses: Vec<Option<MagnetPose>>,
}

/// Runs the whole protocol on a virtual rig: every step captured with placement error, then
/// `config.test_poses` held-out `test` captures. Test rows carry the true pose, as if measured
/// by a reference instrument, so they measure the calibration and not the platform.
pub fn simulate_session(rig: &Rig, protocol: &Protocol, config: &SimConfig) -> SimulatedSession {
    let mut vr = VirtualRig::new(rig.clone(), config.clone());
    let mut captures = Vec::new();
    let mut true_poses = Vec::new();
    let mut pose_index = 0usize;
    for step in &protocol.steps {
        let mut actual = vr.place_magnet(step.pose);
        if step.kind != StepKind::Baseline {
            if let (Some(m), Some(a)) = (config.misplaced_pose, actual.as_mut())
                && m.pose_index == pose_index
            {
                a.position_m += Vector3::from(m.offset_m);
                vr.set_true_pose(Some(*a));
            }
            pose_index += 1;
        }
        let frames = config.frames_per_step.unwrap_or(step.frames);
        captures.push(vr.capture(step.kind, step.pose, frames));
        true_poses.push(actual);
    }
    let test_frames = config.frames_per_step.unwrap_or(protocol.frames_per_pose);
    for _ in 0..config.test_poses {
        let pose = vr.random_working_pose();
        vr.set_true_pose(Some(pose));
        captures.push(vr.capture(StepKind::Test, Some(pose), test_frames));
        true_poses.push(Some(pose));
    }
    SimulatedSession {
        captures: CaptureSet {
            sensor_count: rig.sensor_count(),
            captures,
        },
        truth: vr.truth,
        true_poses,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_truth_and_frames() {
        let rig = Rig::default_rig();
        let mut a = VirtualRig::new(rig.clone(), SimConfig::default());
        let mut b = VirtualRig::new(rig.clone(), SimConfig::default());
        assert_eq!(a.truth(), b.truth());
        assert_eq!(a.frame_counts(), b.frame_counts());
        let c = VirtualRig::new(
            rig,
            SimConfig {
                seed: 2,
                ..SimConfig::default()
            },
        );
        assert_ne!(a.truth(), c.truth());
    }

    #[test]
    fn perturbations_have_the_configured_size() {
        let rig = Rig::default_rig();
        let vr = VirtualRig::new(rig.clone(), SimConfig::default());
        let mut pos_sq = 0.0;
        let mut sens_sq = 0.0;
        for (s, t) in rig.sensors.iter().zip(&vr.truth().sensors) {
            pos_sq += (Vector3::from(t.position_m) - s.position_m).norm_squared() / 3.0;
            sens_sq += t.sensitivity.iter().map(|k| (k - 1.0).powi(2)).sum::<f64>() / 3.0;
            for r in 0..3 {
                let angle = crate::physics::angle_between(
                    &Vector3::from(t.axes[r]),
                    &s.axes.row(r).transpose(),
                );
                assert!(angle < 20f64.to_radians());
            }
        }
        let pos_rms = (pos_sq / 32.0).sqrt();
        let sens_rms = (sens_sq / 32.0).sqrt();
        assert!((0.004..0.008).contains(&pos_rms), "{pos_rms}");
        assert!((0.07..0.13).contains(&sens_rms), "{sens_rms}");
    }

    #[test]
    fn frames_are_quantised_noisy_and_centred_on_the_model() {
        let rig = Rig::default_rig();
        let mut vr = VirtualRig::new(rig, SimConfig::default());
        let pose = MagnetPose::new(Vector3::new(0.0, 0.15, 0.0), Vector3::x());
        vr.set_true_pose(Some(pose));
        let cap = vr.capture(StepKind::Pose, Some(pose), 400);
        let ideal = vr.ideal_counts().to_vec();
        for (i, (m, s)) in cap
            .mean_counts
            .iter()
            .zip(cap.std_counts.unwrap())
            .enumerate()
        {
            assert!(
                (m - ideal[i]).abs() < 0.5,
                "channel {i}: {m} vs {}",
                ideal[i]
            );
            assert!((1.1..1.9).contains(&s), "channel {i}: std {s}");
        }
    }

    #[test]
    fn faults_show_in_the_data() {
        let rig = Rig::default_rig();
        let mut config = SimConfig::default().with_standard_faults();
        config.faults.push(Fault::StuckChannel {
            sensor_id: 7,
            axis: 0,
            counts: 1234,
        });
        let mut vr = VirtualRig::new(rig.clone(), config);
        let near = |s: usize| {
            let p = rig.sensors[s].position_m;
            MagnetPose::new(
                Vector3::new(p.x * 0.7, p.y, p.z * 0.7),
                Vector3::new(p.x, 0.0, p.z),
            )
        };
        // Dead: sensor 5's y axis does not move when the magnet comes close.
        vr.set_true_pose(None);
        let base = vr.capture(StepKind::Baseline, None, 50);
        vr.set_true_pose(Some(near(4)));
        let close = vr.capture(StepKind::Pose, None, 50);
        assert!((close.mean_counts[3 * 4 + 1] - base.mean_counts[3 * 4 + 1]).abs() < 1.0);
        assert!((close.mean_counts[3 * 4] - base.mean_counts[3 * 4]).abs() > 100.0);
        // Noisy sensor 12.
        let std = base.std_counts.as_ref().unwrap();
        assert!(std[3 * 11] > 8.0 && std[0] < 2.5);
        // Stuck channel reads its constant.
        assert_eq!(base.mean_counts[3 * 6], 1234.0);
        assert_eq!(base.std_counts.as_ref().unwrap()[3 * 6], 0.0);
        // Saturated sensor 20 clips at the top rail near the magnet.
        let p = near(19);
        let clipped = [Vector3::x(), Vector3::y(), Vector3::z()].iter().any(|d| {
            [1.0, -1.0].iter().any(|sign| {
                vr.set_true_pose(Some(MagnetPose::new(p.position_m, d * *sign)));
                vr.frame_counts()[3 * 19..3 * 19 + 3].contains(&65535)
            })
        });
        assert!(clipped);
    }

    #[test]
    fn session_has_every_step_and_held_out_tests() {
        let rig = Rig::default_rig();
        let protocol = Protocol::default_protocol();
        let config = SimConfig {
            test_poses: 5,
            frames_per_step: Some(5),
            ..SimConfig::default()
        };
        let session = simulate_session(&rig, &protocol, &config);
        assert_eq!(session.captures.captures.len(), protocol.steps.len() + 5);
        let tests: Vec<_> = session
            .captures
            .captures
            .iter()
            .zip(&session.true_poses)
            .filter(|(c, _)| c.kind == StepKind::Test)
            .collect();
        assert_eq!(tests.len(), 5);
        for (c, t) in tests {
            assert_eq!(c.pose, *t);
        }
        // Calibration poses are nominal, the truth is near them.
        let (c, t) = (
            &session.captures.captures[1],
            session.true_poses[1].unwrap(),
        );
        let err = (c.pose.unwrap().position_m - t.position_m).norm();
        assert!(err > 0.0 && err < 0.003, "{err}");
    }

    #[test]
    fn truth_round_trips_through_toml() {
        let vr = VirtualRig::new(
            Rig::default_rig(),
            SimConfig::default().with_standard_faults(),
        );
        let back = Truth::from_toml_str(&vr.truth().to_toml_string()).unwrap();
        assert_eq!(&back, vr.truth());
    }
}

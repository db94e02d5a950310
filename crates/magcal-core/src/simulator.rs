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
use crate::holder::MagnetAxis;
use crate::model::{ArrayModel, SensorModel};
use crate::physics::MagnetPose;
use crate::protocol::{Protocol, StepKind};
use crate::rig::Rig;

/// A fault to inject into the virtual array (SPEC §6: a dead sensor; what the health checks find).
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

/// The standard fault set of `--faults` (what the robust fit of SPEC §6.1 must withstand): a dead channel, a noisy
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
    /// Platform tolerance: RMS angle of the small rotation that tilts a placed magnet (about a
    /// random axis). Per component of the direction (what the fit's placement estimate
    /// reports) that is σ/√3: see [`SimConfig::placement_per_component_rad`].
    pub placement_sigma_rad: f64,
    /// The magnet's magnetisation axis in its holder ([`crate::holder`]): tilt (x, y) from the
    /// geometric axis, radians. Zero: aligned.
    #[serde(default)]
    pub magnet_axis_tilt_rad: [f64; 2],
    /// Mounts that sit rolled about the magnet's geometric axis (a holder keyed another way in
    /// one of the fixture's mounts, SPEC §6.1 "Mounts that differ"): the magnetisation's
    /// offset turns with the roll. Empty: every mount alike.
    #[serde(default)]
    pub mount_rolls: Vec<MountRoll>,
    /// How the channels' offsets drift during the session (off by default).
    #[serde(default)]
    pub drift: DriftConfig,
    /// Seconds the operator takes to set up each step before it is captured (moving the
    /// magnet, waiting for it to settle), so that a session takes as long as on the bench.
    #[serde(default = "default_step_setup_s")]
    pub step_setup_s: f64,
    /// Frames per second of a capture in [`simulate_session`] (the firmware's rate).
    #[serde(default = "default_frame_rate_hz")]
    pub frame_rate_hz: f64,
    /// The magnet's true moment; `None` uses the rig's nominal.
    pub moment_am2: Option<f64>,
    pub faults: Vec<Fault>,
    pub misplaced_pose: Option<MisplacedPose>,
    /// Held-out `test` captures at random poses in the working volume added after the protocol.
    pub test_poses: usize,
    /// Frames averaged per step in [`simulate_session`]; `None` uses the protocol's numbers.
    pub frames_per_step: Option<u32>,
}

/// One mount's roll: poses whose nominal direction is `direction` sit rolled by `roll_deg`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MountRoll {
    pub direction: [f64; 3],
    pub roll_deg: f64,
}

impl SimConfig {
    /// The roll (rad) of the mount of a pose with this nominal direction.
    pub fn mount_roll_rad(&self, nominal_direction: &Vector3<f64>) -> f64 {
        self.mount_rolls
            .iter()
            .find(|m| (Vector3::from(m.direction).normalize() - nominal_direction).norm() < 1e-6)
            .map_or(0.0, |m| m.roll_deg.to_radians())
    }

    /// The magnetisation direction of a magnet held at this nominal direction.
    pub fn held_direction(&self, nominal_direction: &Vector3<f64>) -> Vector3<f64> {
        let roll = self.mount_roll_rad(nominal_direction);
        if roll == 0.0 {
            self.magnet_axis().direction(nominal_direction)
        } else {
            self.magnet_axis()
                .direction_in(&crate::holder::world_from_mount(nominal_direction, roll))
        }
    }
}

fn default_step_setup_s() -> f64 {
    8.0
}

fn default_frame_rate_hz() -> f64 {
    100.0
}

/// Offset drift of every channel over a session: a warm-up, `A·(1 − e^(−t/τ))`, plus a steady
/// wander `R·t`, with A and R drawn per channel (normal, σ as given). Time runs from the
/// virtual rig's creation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DriftConfig {
    /// σ of each channel's warm-up amplitude (µT); 0 turns the warm-up off.
    pub warmup_sigma_ut: f64,
    /// Time constant of the warm-up (s).
    pub warmup_time_constant_s: f64,
    /// σ of each channel's steady drift rate (µT per hour); 0 turns it off.
    pub rate_sigma_ut_per_hour: f64,
}

impl Default for DriftConfig {
    fn default() -> Self {
        DriftConfig {
            warmup_sigma_ut: 0.0,
            warmup_time_constant_s: 600.0,
            rate_sigma_ut_per_hour: 0.0,
        }
    }
}

impl DriftConfig {
    pub fn is_on(&self) -> bool {
        self.warmup_sigma_ut > 0.0 || self.rate_sigma_ut_per_hour > 0.0
    }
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
            magnet_axis_tilt_rad: [0.0, 0.0],
            mount_rolls: Vec::new(),
            drift: DriftConfig::default(),
            step_setup_s: default_step_setup_s(),
            frame_rate_hz: default_frame_rate_hz(),
        }
    }
}

impl SimConfig {
    /// What a real bench adds to the textbook (SPEC §6.1, §12.3): offsets that drift a few tenths of a
    /// µT as the boards warm up (σ 0.3 µT over a 10-minute warm-up, and 0.2 µT/h after), a
    /// magnet magnetised 2° off its geometric axis, and a cruder fixture: twice the default
    /// placement scatter, 1 mm per axis and a 1° RMS tilt (0.58° per direction component).
    pub fn real_bench(mut self) -> Self {
        self.drift = DriftConfig {
            warmup_sigma_ut: 0.3,
            warmup_time_constant_s: 600.0,
            rate_sigma_ut_per_hour: 0.2,
        };
        // 2.0° in all, along neither holder axis.
        self.magnet_axis_tilt_rad = [1.6f64.to_radians(), -1.2f64.to_radians()];
        self.placement_sigma_m = 1e-3;
        self.placement_sigma_rad = 1f64.to_radians();
        self
    }

    /// σ of each component of a placed magnet's direction about its nominal one (rad): the
    /// convention of the fit's placement estimate.
    pub fn placement_per_component_rad(&self) -> f64 {
        self.placement_sigma_rad / 3f64.sqrt()
    }

    pub fn magnet_axis(&self) -> MagnetAxis {
        MagnetAxis {
            tilt: nalgebra::Vector2::from(self.magnet_axis_tilt_rad),
        }
    }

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
    /// What the sensor reads with the magnet removed (noise-free), at time 0.
    pub offset_counts: [f64; 3],
    pub noise_counts: f64,
    /// Warm-up amplitude of each channel's offset drift (counts; see [`DriftConfig`]).
    #[serde(default)]
    pub drift_warmup_counts: [f64; 3],
    /// Steady drift rate of each channel's offset (counts per second).
    #[serde(default)]
    pub drift_rate_counts_per_s: [f64; 3],
}

/// Everything the simulator decided; exportable as TOML (`truth.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    pub rig_name: String,
    pub seed: u64,
    pub moment_am2: f64,
    pub faults: Vec<Fault>,
    pub sensors: Vec<SensorTruth>,
    /// The magnet's magnetisation axis in its holder: tilt (x, y), radians.
    #[serde(default)]
    pub magnet_axis_tilt_rad: [f64; 2],
    /// Time constant of the offsets' warm-up drift (s).
    #[serde(default = "default_warmup_time_constant_s")]
    pub drift_time_constant_s: f64,
    /// The magnet's shape (the rig's): the captures are its exact field (SPEC §3.1).
    #[serde(default, skip_serializing_if = "crate::magnet::MagnetShape::is_dipole")]
    pub magnet: crate::magnet::MagnetShape,
}

fn default_warmup_time_constant_s() -> f64 {
    DriftConfig::default().warmup_time_constant_s
}

fn m3(a: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| a[r][c])
}

fn a3(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|r| [0, 1, 2].map(|c| m[(r, c)]))
}

impl Truth {
    /// How far every channel's offset has drifted at time `t_s` (counts, 3 per sensor).
    pub fn offset_drift_counts(&self, t_s: f64) -> Vec<f64> {
        let warm = 1.0 - (-t_s / self.drift_time_constant_s.max(1e-9)).exp();
        self.sensors
            .iter()
            .flat_map(|s| {
                [0, 1, 2]
                    .map(|a| s.drift_warmup_counts[a] * warm + s.drift_rate_counts_per_s[a] * t_s)
            })
            .collect()
    }

    pub fn magnet_axis(&self) -> MagnetAxis {
        MagnetAxis {
            tilt: nalgebra::Vector2::from(self.magnet_axis_tilt_rad),
        }
    }

    /// The true array as the measurement model sees it.
    pub fn array_model(&self) -> ArrayModel {
        let sensors = self
            .sensors
            .iter()
            .map(|s| SensorModel {
                id: s.id,
                position_m: Vector3::from(s.position_m),
                gain_counts_per_tesla: m3(&s.gain_counts_per_tesla),
                offset_counts: Vector3::from(s.offset_counts),
            })
            .collect();
        ArrayModel::new(sensors, self.moment_am2, self.magnet)
            .with_holder(self.magnet_axis(), crate::holder::MountModel::default())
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
    /// The virtual clock (s since the rig was made): the offsets drift with it.
    time_s: f64,
    /// The drift at `time_s`, per channel (counts), cached.
    drift_counts: Vec<f64>,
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
        // Drawn from their own stream, so that turning drift on leaves every other draw (the
        // array's truth, the noise) as it was.
        let mut drift_rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0xd71f7);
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
            let counts_per_ut = counts_per_tesla * 1e-6;
            let warmup = normal3(&mut drift_rng, config.drift.warmup_sigma_ut * counts_per_ut);
            let rate = normal3(
                &mut drift_rng,
                config.drift.rate_sigma_ut_per_hour * counts_per_ut / 3600.0,
            );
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
                drift_warmup_counts: warmup.into(),
                drift_rate_counts_per_s: rate.into(),
            });
        }
        let truth = Truth {
            rig_name: nominal.name.clone(),
            seed: config.seed,
            moment_am2,
            faults: config.faults.clone(),
            sensors: truth_sensors,
            magnet_axis_tilt_rad: config.magnet_axis_tilt_rad,
            drift_time_constant_s: config.drift.warmup_time_constant_s,
            magnet: nominal.magnet.shape,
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
        let drift_counts = vec![0.0; n];
        VirtualRig {
            time_s: 0.0,
            drift_counts,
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

    /// Changes the truth after the rig was made (a sensor knocked, a gain that drifted: what
    /// a later check must notice, `change_check`) and reads the magnet with the changed array
    /// from then on. The offsets stay those in `offset_counts`.
    pub fn change_truth(&mut self, change: impl FnOnce(&mut Truth)) {
        change(&mut self.truth);
        self.model = self.truth.array_model();
        self.ideal_counts = self.model.predict_raw_counts(self.true_pose.as_ref());
    }

    /// Where the magnet really is (`None`: removed).
    pub fn true_pose(&self) -> Option<MagnetPose> {
        self.true_pose
    }

    /// Places the magnet at a nominal pose as an operator would, with the platform's placement
    /// error, and returns where it really is (its magnetisation: turned off the holder's axis
    /// by [`SimConfig::magnet_axis_tilt_rad`]). `None` removes it (for a baseline).
    pub fn place_magnet(&mut self, nominal: Option<MagnetPose>) -> Option<MagnetPose> {
        let actual = nominal.map(|p| {
            let position = p.position_m + normal3(&mut self.rng, self.config.placement_sigma_m);
            let tilt = small_rotation(&mut self.rng, self.config.placement_sigma_rad);
            MagnetPose::new(position, tilt * self.config.held_direction(&p.direction))
        });
        self.set_true_pose(actual);
        actual
    }

    /// Puts the magnet's holder exactly at `holder` (no placement error): the magnetisation
    /// is the holder's axis turned by the magnet's own offset. Returns the magnetised pose.
    pub fn set_holder_pose(&mut self, holder: MagnetPose) -> MagnetPose {
        let pose = MagnetPose::new(
            holder.position_m,
            self.config.held_direction(&holder.direction),
        );
        self.set_true_pose(Some(pose));
        pose
    }

    /// The virtual clock (s since the rig was made).
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// Sets the virtual clock (a live source follows the wall clock).
    pub fn set_time_s(&mut self, time_s: f64) {
        self.time_s = time_s;
        if self.config.drift.is_on() {
            self.drift_counts = self.truth.offset_drift_counts(time_s);
        }
    }

    /// Moves the virtual clock on by `seconds` (the operator setting up a step).
    pub fn advance_s(&mut self, seconds: f64) {
        self.set_time_s(self.time_s + seconds);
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
            let v = (ideal + self.drift_counts[i] + z * self.noise[i])
                .round()
                .clamp(0.0, self.max_counts);
            out.push(v as u16);
        }
        out
    }

    /// Mean and standard deviation per channel over `frames` frames at the current pose,
    /// taken at the firmware's rate on the virtual clock; the capture's `t_s` is the clock at
    /// its end.
    pub fn capture(&mut self, kind: StepKind, nominal: Option<MagnetPose>, frames: u32) -> Capture {
        let frames = frames.max(1);
        let n = self.ideal_counts.len();
        let mut sum = vec![0.0; n];
        let mut sum_sq = vec![0.0; n];
        let frame_s = 1.0 / self.config.frame_rate_hz.max(1e-3);
        for _ in 0..frames {
            self.advance_s(frame_s);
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
            t_s: Some(self.time_s),
        }
    }

    /// A random pose for held-out tests: uniform in the box from `lo_m` to `hi_m` (where the
    /// protocol's poses are, [`pose_region`]), any direction.
    pub fn random_pose_in(&mut self, lo_m: &Vector3<f64>, hi_m: &Vector3<f64>) -> MagnetPose {
        let mut draw = |lo: f64, hi: f64| {
            if hi > lo {
                self.rng.random_range(lo..hi)
            } else {
                lo
            }
        };
        let x = draw(lo_m.x, hi_m.x);
        let y = draw(lo_m.y, hi_m.y);
        let z = draw(lo_m.z, hi_m.z);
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
    /// The protocol step of each capture (`None` for the added held-out tests).
    pub steps: Vec<Option<usize>>,
}

impl SimulatedSession {
    /// Appends every capture to `session` under its protocol step (its journal then matches
    /// the protocol's steps to the rows, whatever their order in time).
    pub fn append_to(
        &self,
        session: &mut crate::session::Session,
    ) -> Result<(), crate::session::SessionError> {
        for (capture, step) in self.captures.captures.iter().zip(&self.steps) {
            session.append_capture(*step, capture.clone())?;
        }
        Ok(())
    }
}

/// Runs the whole protocol on a virtual rig: every step captured with placement error (after
/// `config.step_setup_s` of setting up, on the virtual clock), then `config.test_poses`
/// held-out `test` captures, before the protocol's closing baseline when it has one (so that
/// the baselines bracket them in time). Test rows carry the true holder pose, as if measured by
/// a reference instrument, so they measure the calibration and not the platform.
pub fn simulate_session(rig: &Rig, protocol: &Protocol, config: &SimConfig) -> SimulatedSession {
    let mut vr = VirtualRig::new(rig.clone(), config.clone());
    let region = pose_region(protocol);
    let mut captures = Vec::new();
    let mut true_poses = Vec::new();
    let mut steps = Vec::new();
    let mut pose_index = 0usize;
    let closing_baseline = protocol.steps.len() > 1
        && protocol.steps.last().map(|s| s.kind) == Some(StepKind::Baseline);
    let tests_at = if closing_baseline {
        protocol.steps.len() - 1
    } else {
        protocol.steps.len()
    };
    let test_frames = config.frames_per_step.unwrap_or(protocol.frames_per_pose);
    for (i, step) in protocol.steps.iter().enumerate() {
        if i == tests_at {
            add_test_captures(
                &mut vr,
                config,
                &region,
                test_frames,
                &mut captures,
                &mut true_poses,
            );
            steps.resize(captures.len(), None);
        }
        vr.advance_s(config.step_setup_s);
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
        steps.push(Some(i));
    }
    if tests_at == protocol.steps.len() {
        add_test_captures(
            &mut vr,
            config,
            &region,
            test_frames,
            &mut captures,
            &mut true_poses,
        );
        steps.resize(captures.len(), None);
    }
    SimulatedSession {
        captures: CaptureSet {
            sensor_count: rig.sensor_count(),
            captures,
        },
        truth: vr.truth,
        true_poses,
        steps,
    }
}

/// The box around the protocol's poses (world axes): where its held-out tests are drawn, so
/// they are where the protocol calibrated whatever the rig. A protocol without poses (none
/// loads) gives the origin.
pub fn pose_region(protocol: &Protocol) -> (Vector3<f64>, Vector3<f64>) {
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for pose in protocol.steps.iter().filter_map(|s| s.pose) {
        lo = lo.inf(&pose.position_m);
        hi = hi.sup(&pose.position_m);
    }
    if !lo.iter().all(|v| v.is_finite()) {
        return (Vector3::zeros(), Vector3::zeros());
    }
    (lo, hi)
}

fn add_test_captures(
    vr: &mut VirtualRig,
    config: &SimConfig,
    region: &(Vector3<f64>, Vector3<f64>),
    frames: u32,
    captures: &mut Vec<Capture>,
    true_poses: &mut Vec<Option<MagnetPose>>,
) {
    for _ in 0..config.test_poses {
        vr.advance_s(config.step_setup_s);
        let holder = vr.random_pose_in(&region.0, &region.1);
        let magnetised = vr.set_holder_pose(holder);
        captures.push(vr.capture(StepKind::Test, Some(holder), frames));
        true_poses.push(Some(magnetised));
    }
}

/// Why a simulated session was not written ([`write_session`]).
#[derive(Debug, thiserror::Error)]
pub enum SimulateError {
    /// The rig cannot see the protocol's poses (a session whose fit would fail later).
    #[error(transparent)]
    Reach(#[from] crate::reach::ReachError),
    #[error(transparent)]
    Session(#[from] crate::session::SessionError),
    #[error("serialising the simulator settings: {0}")]
    Settings(String),
}

// The session's list of files names them (a simulated session's truth and settings).
pub use crate::session_files::{SIMULATOR_FILE, TRUTH_FILE};

/// Simulates `protocol` on `rig` ([`simulate_session`]) and writes it as a session folder
/// `out` (new or empty; built under a temporary name beside it and renamed at the end, so a
/// run cut short leaves no half session) with its truth ([`TRUTH_FILE`]) and settings
/// ([`SIMULATOR_FILE`]): what `magcal simulate` and the Python package's `simulate` write.
/// A protocol the rig cannot see is refused first ([`crate::reach::check_reach`]).
pub fn write_session(
    out: &std::path::Path,
    rig: &Rig,
    protocol: &Protocol,
    config: &SimConfig,
    meta: crate::session::SessionMeta,
) -> Result<(crate::session::Session, SimulatedSession), SimulateError> {
    crate::reach::check_reach(rig, protocol, Some(config.noise_counts))?;
    let simulated = simulate_session(rig, protocol, config);
    let session = write_simulated(
        out,
        meta,
        rig,
        protocol,
        config,
        &simulated.captures,
        &simulated.steps,
        &simulated.truth,
    )?;
    Ok((session, simulated))
}

/// Writes simulated captures (each filed under its protocol step, `None` for held-out tests) as
/// a session folder `out`, built under a temporary name and renamed at the end, with its truth
/// ([`TRUTH_FILE`]) and the simulator's settings ([`SIMULATOR_FILE`]): the one writer of a
/// simulated session, platform ([`write_session`]) or freehand alike.
#[allow(clippy::too_many_arguments)]
pub fn write_simulated(
    out: &std::path::Path,
    meta: crate::session::SessionMeta,
    rig: &Rig,
    protocol: &Protocol,
    config: &SimConfig,
    captures: &CaptureSet,
    steps: &[Option<usize>],
    truth: &Truth,
) -> Result<crate::session::Session, SimulateError> {
    let settings =
        toml::to_string_pretty(config).map_err(|e| SimulateError::Settings(e.to_string()))?;
    let session = crate::session::Session::create_whole(out, meta, rig, protocol, |session| {
        for (capture, step) in captures.captures.iter().zip(steps) {
            session.append_capture(*step, capture.clone())?;
        }
        crate::atomic_file::write_atomic_str(
            &session.dir().join(TRUTH_FILE),
            &truth.to_toml_string(),
        )
        .map_err(crate::session::SessionError::from)?;
        crate::atomic_file::write_atomic_str(&session.dir().join(SIMULATOR_FILE), &settings)
            .map_err(crate::session::SessionError::from)?;
        Ok::<(), SimulateError>(())
    })?;
    Ok(session)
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
    fn the_real_bench_effects_show_in_the_data() {
        let rig = Rig::default_rig();
        let protocol = Protocol::default_protocol();
        let config = SimConfig {
            test_poses: 3,
            frames_per_step: Some(20),
            ..SimConfig::default().real_bench()
        };
        let session = simulate_session(&rig, &protocol, &config);
        let captures = &session.captures.captures;
        // Every capture is timed, in order, about as long apart as setting up a step takes.
        let times: Vec<f64> = captures.iter().map(|c| c.t_s.unwrap()).collect();
        assert!(times.windows(2).all(|w| w[1] - w[0] >= config.step_setup_s));
        // The held-out tests come before the closing baseline.
        assert_eq!(captures.last().unwrap().kind, StepKind::Baseline);
        assert_eq!(captures[captures.len() - 2].kind, StepKind::Test);
        assert_eq!(session.steps.last(), Some(&Some(protocol.steps.len() - 1)));
        assert_eq!(session.steps[captures.len() - 2], None);
        // The two baselines differ by the truth's drift between them (± noise of the means).
        let (first, last) = (&captures[0], captures.last().unwrap());
        let drift0 = session.truth.offset_drift_counts(first.t_s.unwrap());
        let drift1 = session.truth.offset_drift_counts(last.t_s.unwrap());
        let mut err_sq = 0.0;
        let mut drift_sq = 0.0;
        for c in 0..rig.channel_count() {
            let truth = drift1[c] - drift0[c];
            err_sq += (last.mean_counts[c] - first.mean_counts[c] - truth).powi(2);
            drift_sq += truth * truth;
        }
        assert!(
            drift_sq.sqrt() > 20.0 * err_sq.sqrt(),
            "{drift_sq} {err_sq}"
        );
        // The magnet's moment is 2° off the holder's axis (and the fixture's tilt).
        let axis = config.magnet_axis();
        assert!((axis.offset_rad().to_degrees() - 2.0).abs() < 0.01);
        for ((c, t), step) in captures.iter().zip(&session.true_poses).zip(&session.steps) {
            if let (Some(nominal), Some(true_pose), Some(_)) = (c.pose, t, step) {
                let angle = crate::physics::angle_between(&nominal.direction, &true_pose.direction);
                assert!(angle.to_degrees() > 0.2 && angle.to_degrees() < 6.0);
            }
        }
        // The truth keeps all of it.
        let back = Truth::from_toml_str(&session.truth.to_toml_string()).unwrap();
        assert_eq!(back, session.truth);
        assert_eq!(back.magnet_axis(), axis);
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

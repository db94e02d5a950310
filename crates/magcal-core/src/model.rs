//! The measurement model shared by calibration, localization and the simulator:
//! per sensor, raw counts = offset + G · B_world(position), G in counts per tesla.

use nalgebra::{Matrix3, Vector3};

use crate::physics::{self, MagnetPose};
use crate::rig::Rig;

/// One sensor as the model sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorModel {
    pub id: u32,
    pub position_m: Vector3<f64>,
    /// Counts along the sensor's own axes per tesla of world field (rows: sensor x, y, z).
    pub gain_counts_per_tesla: Matrix3<f64>,
    /// Counts with the magnet removed (ADC offset plus the Earth's field).
    pub offset_counts: Vector3<f64>,
}

/// The whole array plus the magnet's moment: everything needed to predict a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ArrayModel {
    pub sensors: Vec<SensorModel>,
    pub moment_am2: f64,
    /// Channels (3 · sensor index + axis) to ignore, e.g. a dead axis.
    pub excluded_channels: Vec<usize>,
    /// The magnet's magnetisation axis in its holder (SPEC §6.1): where a magnet placed with
    /// geometric direction H0 points its moment. Aligned unless a fit estimated it.
    pub magnet_axis: crate::holder::MagnetAxis,
    /// Per-orientation tilts or declared mount rolls (SPEC §6.1.2); empty: `magnet_axis` in
    /// every mount.
    pub mounts: crate::holder::MountModel,
    /// The magnet's shape (SPEC §3.1): its field, scaled by `moment_am2`.
    pub magnet: crate::magnet::MagnetShape,
}

impl ArrayModel {
    /// The one way an array model is put together (the nominal rig's, a fit's, a bundle's, a
    /// simulated truth's): `sensors` and the magnet, every channel used, the magnet aligned in
    /// every mount; [`ArrayModel::excluding`] and [`ArrayModel::with_holder`] add the rest.
    pub fn new(
        sensors: Vec<SensorModel>,
        moment_am2: f64,
        magnet: crate::magnet::MagnetShape,
    ) -> ArrayModel {
        ArrayModel {
            sensors,
            moment_am2,
            excluded_channels: Vec::new(),
            magnet_axis: crate::holder::MagnetAxis::default(),
            mounts: crate::holder::MountModel::default(),
            magnet,
        }
    }

    /// The sensors as the working volume's derivation sees them (the face from the gain's z
    /// row, none when that row is degenerate).
    pub fn sensor_placements(&self) -> Vec<crate::volume::SensorPlacement> {
        self.sensors
            .iter()
            .map(|s| {
                let z = s.gain_counts_per_tesla.row(2).transpose();
                let n = z.norm();
                crate::volume::SensorPlacement {
                    position_m: s.position_m,
                    normal: (n.is_finite() && n > 0.0).then(|| z / n),
                }
            })
            .collect()
    }

    /// The working volume this model's sensor layout implies (no rig, no poses): what a bundle
    /// without a recorded volume uses.
    pub fn working_volume(&self) -> crate::volume::WorkingVolume {
        crate::volume::resolve(None, None, &self.sensor_placements(), &[]).0
    }

    /// The same model ignoring `channels`.
    pub fn excluding(mut self, channels: Vec<usize>) -> ArrayModel {
        self.excluded_channels = channels;
        self
    }

    /// The same model with the magnet sitting in its holder as `axis` and `mounts` say.
    pub fn with_holder(
        mut self,
        axis: crate::holder::MagnetAxis,
        mounts: crate::holder::MountModel,
    ) -> ArrayModel {
        self.magnet_axis = axis;
        self.mounts = mounts;
        self
    }

    /// The technician's nominal array: nominal positions, axes × nominal gain, zero-field offsets.
    pub fn nominal(rig: &Rig) -> ArrayModel {
        let zero = rig.readout.zero_field_counts();
        let sensors = rig
            .sensors
            .iter()
            .enumerate()
            .map(|(i, s)| SensorModel {
                id: s.id,
                position_m: s.position_m,
                gain_counts_per_tesla: rig.nominal_gain_counts_per_tesla(i),
                offset_counts: Vector3::repeat(zero),
            })
            .collect();
        ArrayModel::new(sensors, rig.magnet.moment_am2, rig.magnet.shape)
    }

    /// The pose of the magnet's moment for a magnet whose holder is at `holder` (geometric
    /// axis along `holder.direction`): what a localization should find there.
    pub fn expected_pose(&self, holder: &MagnetPose) -> MagnetPose {
        MagnetPose {
            position_m: holder.position_m,
            direction: self.mounts.direction(&self.magnet_axis, &holder.direction),
        }
    }

    /// The field of this model's magnet with strength `strength_tm3` (SPEC §3.1): what
    /// [`physics::field_t`] is for the point dipole.
    pub fn field_t(
        &self,
        strength_tm3: f64,
        pose: &MagnetPose,
        point_m: &nalgebra::Vector3<f64>,
    ) -> nalgebra::Vector3<f64> {
        self.magnet.field_t(strength_tm3, pose, point_m)
    }

    /// The field of this model's magnet and its Jacobians.
    pub fn field_with_jacobians(
        &self,
        strength_tm3: f64,
        pose: &MagnetPose,
        point_m: &nalgebra::Vector3<f64>,
    ) -> physics::FieldJacobians {
        self.magnet
            .field_with_jacobians(strength_tm3, pose, point_m)
    }

    pub fn strength_tm3(&self) -> f64 {
        physics::dipole_strength_tm3(self.moment_am2)
    }

    pub fn channel_count(&self) -> usize {
        self.sensors.len() * 3
    }

    pub fn is_channel_used(&self, channel: usize) -> bool {
        !self.excluded_channels.contains(&channel)
    }

    /// Sensors with at least one channel not excluded: what a localization counts against
    /// [`crate::rig::MIN_SENSORS`] (the magnet's 5 unknowns need that many sensors' readings).
    pub fn usable_sensor_count(&self) -> usize {
        (0..self.sensors.len())
            .filter(|i| (0..3).any(|a| self.is_channel_used(3 * i + a)))
            .count()
    }

    /// Magnet-only counts (offset removed) predicted for every channel.
    pub fn predict_signal_counts(&self, pose: &MagnetPose) -> Vec<f64> {
        let strength = self.strength_tm3();
        let mut out = Vec::with_capacity(self.channel_count());
        for s in &self.sensors {
            let b = self.field_t(strength, pose, &s.position_m);
            out.extend((s.gain_counts_per_tesla * b).iter());
        }
        out
    }

    /// Raw counts predicted (offset included); `None` pose means the magnet is removed.
    pub fn predict_raw_counts(&self, pose: Option<&MagnetPose>) -> Vec<f64> {
        let signal = match pose {
            Some(p) => self.predict_signal_counts(p),
            None => vec![0.0; self.channel_count()],
        };
        self.sensors
            .iter()
            .flat_map(|s| s.offset_counts.iter().copied())
            .zip(signal)
            .map(|(o, v)| o + v)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nominal_model_predicts_spec_scale() {
        let rig = Rig::default_rig();
        let model = ArrayModel::nominal(&rig);
        // Magnet at the centre pointing at sensor 1: its z axis points inward, so the
        // field along z is negative (field points away from the magnet on its axis).
        let s = &rig.sensors[0];
        let toward = Vector3::new(s.position_m.x, 0.0, s.position_m.z).normalize();
        let pose = MagnetPose::new(Vector3::new(0.0, s.position_m.y, 0.0), toward);
        let counts = model.predict_signal_counts(&pose);
        let r = s.position_m.xz().norm();
        let z_axis = s.axes.row(2).transpose();
        let expected = 2.0 * model.strength_tm3() / r.powi(3)
            * toward.dot(&z_axis)
            * rig.readout.counts_per_tesla();
        assert!(expected < 0.0);
        assert!(
            (counts[2] - expected).abs() < 1e-6 * expected.abs(),
            "{} vs {expected}",
            counts[2]
        );
        let raw = model.predict_raw_counts(None);
        assert!(
            raw.iter()
                .all(|&c| (c - rig.readout.zero_field_counts()).abs() < 1e-9)
        );
    }
}

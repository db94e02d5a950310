//! How the magnet sits in the calibration platform's holder (SPEC §5, "The magnet in its
//! holder").
//!
//! The holder frame's z axis is the magnet's geometric axis. For a protocol pose with nominal
//! direction H0 the holder is turned by the shortest rotation that takes z to H0 (for the
//! built-in orientations: H0 = z the identity, H0 = x a quarter turn about y, H0 = y a quarter
//! turn about −x). A small magnet's magnetisation is often a degree or two off its geometric
//! axis; fixed in the holder, that offset turns with the holder, so across the three
//! orientations it is a pattern of direction errors that a calibration can estimate (it is not
//! a rigid rotation of the whole platform, which the data cannot see).

use nalgebra::{Matrix3x2, Rotation3, Vector2, Vector3};

/// The rotation that takes holder coordinates to world coordinates for a pose whose nominal
/// (geometric-axis) direction is `nominal_direction`.
pub fn world_from_holder(nominal_direction: &Vector3<f64>) -> Rotation3<f64> {
    Rotation3::rotation_between(&Vector3::z(), nominal_direction).unwrap_or_else(|| {
        // Antiparallel to z: a half turn about x (any perpendicular axis would do; x is fixed
        // here so that the holder frame is defined).
        Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    })
}

/// The magnetisation axis of the magnet in its holder: its tilt from the holder's z axis as
/// the components along holder x and y of the unnormalised axis (x, y, 1) (small angles:
/// radians).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MagnetAxis {
    pub tilt: Vector2<f64>,
}

impl MagnetAxis {
    /// The unit magnetisation axis in holder coordinates.
    pub fn in_holder(&self) -> Vector3<f64> {
        Vector3::new(self.tilt.x, self.tilt.y, 1.0).normalize()
    }

    /// Angle between the magnetisation and the geometric axis (rad).
    pub fn offset_rad(&self) -> f64 {
        self.tilt.norm().atan()
    }

    /// The magnetisation direction in the world for a pose with this nominal direction.
    pub fn direction(&self, nominal_direction: &Vector3<f64>) -> Vector3<f64> {
        if self.tilt == Vector2::zeros() {
            // Aligned: exactly the nominal direction (no rounding through the holder frame).
            return *nominal_direction;
        }
        world_from_holder(nominal_direction) * self.in_holder()
    }

    /// d direction / d tilt (3×2) for a pose with this nominal direction.
    pub fn direction_jacobian(&self, nominal_direction: &Vector3<f64>) -> Matrix3x2<f64> {
        let v = Vector3::new(self.tilt.x, self.tilt.y, 1.0);
        let n = v.norm();
        let a = v / n;
        let d_axis = (nalgebra::Matrix3::identity() - a * a.transpose()) / n;
        let world = world_from_holder(nominal_direction);
        world.matrix() * Matrix3x2::from_columns(&[d_axis.column(0), d_axis.column(1)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_holder_turns_z_onto_each_nominal_direction() {
        for h in [Vector3::x(), Vector3::y(), Vector3::z(), -Vector3::z()] {
            let r = world_from_holder(&h);
            assert!((r * Vector3::z() - h).norm() < 1e-12, "{h:?}");
        }
        // A quarter turn about y for x: the holder's x goes to −z.
        let r = world_from_holder(&Vector3::x());
        assert!((r * Vector3::x() + Vector3::z()).norm() < 1e-12);
    }

    #[test]
    fn an_offset_axis_turns_with_the_holder_and_its_jacobian_is_right() {
        let axis = MagnetAxis {
            tilt: Vector2::new(0.03, -0.02),
        };
        assert!((axis.offset_rad() - (0.03f64.hypot(0.02)).atan()).abs() < 1e-15);
        for h in [Vector3::x(), Vector3::y(), Vector3::z()] {
            let d = axis.direction(&h);
            assert!((d.norm() - 1.0).abs() < 1e-12);
            assert!((d.dot(&h).acos() - axis.offset_rad()).abs() < 1e-12);
            let j = axis.direction_jacobian(&h);
            for k in 0..2 {
                let mut moved = axis;
                moved.tilt[k] += 1e-7;
                let numeric = (moved.direction(&h) - d) / 1e-7;
                assert!((numeric - j.column(k)).norm() < 1e-6, "{h:?} {k}");
            }
        }
    }
}

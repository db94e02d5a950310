//! The point-dipole field model of SPEC §3 and its analytic Jacobians.
//!
//! B(P) = B_T · (3 (h·r) r / R⁵ − h / R³), r = P − d, with B_T = μ0 m / 4π.

use nalgebra::{Matrix3, Vector3};

/// μ0 / 4π in T·m/A.
pub const MU0_OVER_4PI: f64 = 1e-7;

/// B_T = μ0 m / 4π in T·m³ for a moment in A·m².
pub fn dipole_strength_tm3(moment_am2: f64) -> f64 {
    MU0_OVER_4PI * moment_am2
}

/// A magnet pose: where it is and which way its moment points (unit vector).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagnetPose {
    pub position_m: Vector3<f64>,
    pub direction: Vector3<f64>,
}

impl MagnetPose {
    pub fn new(position_m: Vector3<f64>, direction: Vector3<f64>) -> Self {
        Self {
            position_m,
            direction: unit_direction(direction),
        }
    }
}

/// `v` scaled to unit length; a vector that is already unit (to rounding) is kept as given:
/// normalising it again can move it by an ulp, so a pose written and read back would drift.
pub fn unit_direction(v: Vector3<f64>) -> Vector3<f64> {
    let norm = v.norm();
    if (norm - 1.0).abs() <= 4.0 * f64::EPSILON {
        v
    } else {
        v / norm
    }
}

/// Field in tesla (world axes) at `point_m` of a dipole with strength `strength_tm3` at `pose`.
pub fn field_t(strength_tm3: f64, pose: &MagnetPose, point_m: &Vector3<f64>) -> Vector3<f64> {
    let r = point_m - pose.position_m;
    let r2 = r.norm_squared();
    let inv_r = 1.0 / r2.sqrt();
    let inv_r3 = inv_r * inv_r * inv_r;
    let inv_r5 = inv_r3 * inv_r * inv_r;
    let h = &pose.direction;
    strength_tm3 * (3.0 * h.dot(&r) * inv_r5 * r - inv_r3 * h)
}

/// The field and its Jacobians at one point.
#[derive(Debug, Clone, Copy)]
pub struct FieldJacobians {
    pub field_t: Vector3<f64>,
    /// ∂B/∂P (sensor position); ∂B/∂d (magnet position) is its negative.
    pub d_field_d_point: Matrix3<f64>,
    /// ∂B/∂h for the unnormalised direction vector h (treated as free).
    pub d_field_d_direction: Matrix3<f64>,
}

impl FieldJacobians {
    pub fn d_field_d_magnet_position(&self) -> Matrix3<f64> {
        -self.d_field_d_point
    }
}

pub fn field_with_jacobians(
    strength_tm3: f64,
    pose: &MagnetPose,
    point_m: &Vector3<f64>,
) -> FieldJacobians {
    let r = point_m - pose.position_m;
    let r2 = r.norm_squared();
    let inv_r = 1.0 / r2.sqrt();
    let inv_r3 = inv_r * inv_r * inv_r;
    let inv_r5 = inv_r3 * inv_r * inv_r;
    let inv_r7 = inv_r5 * inv_r * inv_r;
    let h = &pose.direction;
    let hr = h.dot(&r);
    let field = strength_tm3 * (3.0 * hr * inv_r5 * r - inv_r3 * h);
    let identity = Matrix3::identity();
    let d_point = strength_tm3
        * (3.0 * inv_r5 * (r * h.transpose() + hr * identity + h * r.transpose())
            - 15.0 * hr * inv_r7 * (r * r.transpose()));
    let d_direction = strength_tm3 * (3.0 * inv_r5 * (r * r.transpose()) - inv_r3 * identity);
    FieldJacobians {
        field_t: field,
        d_field_d_point: d_point,
        d_field_d_direction: d_direction,
    }
}

/// Unit vector from spherical angles: polar `theta` from +y (the vertical), azimuth `phi` in x–z.
pub fn direction_from_angles(theta: f64, phi: f64) -> Vector3<f64> {
    Vector3::new(
        theta.sin() * phi.cos(),
        theta.cos(),
        theta.sin() * phi.sin(),
    )
}

/// Two unit vectors completing the unit vector `h` to a right-handed orthonormal frame
/// (e₁, e₂, h): e₁ from the world axis least aligned with `h`, so it is well conditioned.
pub fn tangent_basis(h: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let abs = h.abs();
    let axis = if abs.x <= abs.y && abs.x <= abs.z {
        Vector3::x()
    } else if abs.y <= abs.z {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let e1 = (axis - h * h.dot(&axis)).normalize();
    (e1, h.cross(&e1))
}

/// Angle in radians between two directions.
pub fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let c = a.normalize().dot(&b.normalize()).clamp(-1.0, 1.0);
    // atan2 of cross and dot is accurate near 0 where acos is not.
    a.normalize().cross(&b.normalize()).norm().atan2(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    const STRENGTH: f64 = 0.297e-7;

    fn numeric<F: Fn(&Vector3<f64>) -> Vector3<f64>>(f: F, at: &Vector3<f64>) -> Matrix3<f64> {
        let mut j = Matrix3::zeros();
        let eps = 1e-7;
        for k in 0..3 {
            let mut plus = *at;
            let mut minus = *at;
            plus[k] += eps;
            minus[k] -= eps;
            j.set_column(k, &((f(&plus) - f(&minus)) / (2.0 * eps)));
        }
        j
    }

    #[test]
    fn on_axis_field_matches_closed_form_and_spec_figure() {
        // On the axis B = 2 B_T / R³; the spec gives ≈ 59 µT at 10 cm.
        let pose = MagnetPose::new(Vector3::zeros(), Vector3::new(0.0, 0.0, 1.0));
        let b = field_t(STRENGTH, &pose, &Vector3::new(0.0, 0.0, 0.1));
        assert!((b.z - 2.0 * STRENGTH / 1e-3).abs() < 1e-15);
        assert!((b.z * 1e6 - 59.4).abs() < 0.1, "{}", b.z * 1e6);
        assert!(b.x.abs() < 1e-18 && b.y.abs() < 1e-18);
    }

    #[test]
    fn equatorial_field_is_minus_half_on_axis() {
        let pose = MagnetPose::new(Vector3::new(0.01, 0.02, 0.03), Vector3::new(0.0, 1.0, 0.0));
        let b = field_t(STRENGTH, &pose, &Vector3::new(0.11, 0.02, 0.03));
        assert!((b.y + STRENGTH / 1e-3).abs() < 1e-15);
        assert!(b.x.abs() < 1e-18 && b.z.abs() < 1e-18);
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let pose = MagnetPose::new(
            Vector3::new(0.02, 0.15, -0.03),
            Vector3::new(0.3, -0.5, 0.8),
        );
        let point = Vector3::new(0.2, 0.12, 0.07);
        let j = field_with_jacobians(STRENGTH, &pose, &point);
        assert!((j.field_t - field_t(STRENGTH, &pose, &point)).norm() < 1e-20);

        let by_point = numeric(|p| field_t(STRENGTH, &pose, p), &point);
        let by_magnet = numeric(
            |d| {
                field_t(
                    STRENGTH,
                    &MagnetPose {
                        position_m: *d,
                        direction: pose.direction,
                    },
                    &point,
                )
            },
            &pose.position_m,
        );
        let by_direction = numeric(
            |h| {
                field_t(
                    STRENGTH,
                    &MagnetPose {
                        position_m: pose.position_m,
                        direction: *h,
                    },
                    &point,
                )
            },
            &pose.direction,
        );
        let scale = j.d_field_d_point.norm();
        assert!((j.d_field_d_point - by_point).norm() < 1e-6 * scale);
        assert!((j.d_field_d_magnet_position() - by_magnet).norm() < 1e-6 * scale);
        assert!(
            (j.d_field_d_direction - by_direction).norm() < 1e-6 * j.d_field_d_direction.norm()
        );
    }

    #[test]
    fn angles_give_unit_vectors_and_angle_between_is_accurate() {
        let d = direction_from_angles(0.3, 1.2);
        assert!((d.norm() - 1.0).abs() < 1e-12);
        assert!((direction_from_angles(0.0, 0.7) - Vector3::y()).norm() < 1e-12);
        let tiny: f64 = 1e-6;
        let a = Vector3::x();
        let b = Vector3::new(tiny.cos(), tiny.sin(), 0.0);
        assert!((angle_between(&a, &b) - tiny).abs() < 1e-12);
    }
}

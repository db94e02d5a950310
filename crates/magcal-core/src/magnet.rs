//! The magnet as what it is (SPEC §3.1): a point dipole, a sphere, an axially magnetised
//! cylinder or a cuboid magnetised along its length, each uniformly magnetised.
//!
//! Every shape is scaled by the same number the point dipole is, the strength
//! B_T = μ0 m / 4π (T·m³) of the moment m the fit may estimate, so a finite shape's far field
//! is exactly the dipole of the same moment: remanence B_r = μ0 m / V = 4π B_T / V.
//! [`MagnetShape::field_t`] and [`MagnetShape::field_with_jacobians`] take the arguments of
//! [`physics::field_t`] and [`physics::field_with_jacobians`] and equal them for
//! [`MagnetShape::Dipole`].
//!
//! - **Direction.** `pose.direction` is the magnetisation axis, and the body's geometric axis is
//!   taken to be the same (a degree of tilt between them, [`crate::holder::MagnetAxis`], moves
//!   the near field far less than the noise). As for the dipole, the field is extended to an
//!   unnormalised direction h as |h| · B(h / |h|), so ∂B/∂h · h = B and only the tangential
//!   part of ∂B/∂h carries the rotation.
//! - **Cylinder.** Derby & Olbert (2010), "Cylindrical magnets and ideal solenoids", Am. J.
//!   Phys. 78, 229, with Bulirsch's complete elliptic integral `cel`. The field is exact inside
//!   and outside; the rim (ρ = a on an end face) is singular and gives a non-finite field. The
//!   (ρ, z) gradient: ∂B/∂z is the field of the two end-face current loops (the cylinder is a
//!   stack of loops, so d/dz of the stack is the top loop minus the bottom one, closed form with
//!   K and E from the same `cel` run), ∂Bz/∂ρ = ∂Bρ/∂z (curl-free) and
//!   ∂Bρ/∂ρ = −Bρ/ρ − ∂Bz/∂z (divergence-free); the direction derivative comes from rotation
//!   covariance, B(R h, R r) = R B(h, r): dB = ω × B − ∇B (ω × r) for a rotation ω = h × δh.
//!   Near the axis (ρ² below 1e-10 of the nearer face's a² + z²) Bρ and Bρ/ρ come from their
//!   Taylor series, where the closed form would cancel.
//! - **Sphere.** Outside, exactly the dipole; inside, the uniform 2/3 B_r.
//! - **Cuboid.** The magnetic-surface-charge closed form (Yang 1990; Engel-Herbert & Hesjedal
//!   2005; Camacho & Sosa 2013), evaluated in one octant and mapped by symmetry, as magpylib
//!   does, so points on the extensions of edges stay finite. Its width and height axes are not
//!   fixed by a 5-DOF direction: the body frame is the holder's (the shortest rotation that
//!   takes z to the direction, [`crate::holder::world_from_holder`]). Its Jacobians are central
//!   differences (checked to 1e-5 relative; the closed form's logarithms cancel to ~1e-12),
//!   10 evaluations each. Beyond 1000 circumradii it is its dipole (the octupole there is
//!   below 2e-6 of the field, less than the closed form's rounding).

use nalgebra::{Matrix3, Vector3};

use crate::physics::{self, FieldJacobians, MagnetPose};

/// μ0 in T·m/A (4π · 1e-7, the value the moment ↔ remanence conversion uses).
pub const MU0: f64 = 4.0 * std::f64::consts::PI * 1e-7;

/// Bulirsch's convergence test on the AGM: quadratic convergence makes the result exact to
/// rounding once successive means agree to √ε.
const CEL_TOLERANCE: f64 = 1e-8;
/// ρ² below this fraction of the nearer face's (a² + z²) uses the near-axis series.
const NEAR_AXIS: f64 = 1e-10;
/// Beyond this many circumradii a cuboid is its dipole: the octupole there is below
/// 2 (a/R)² = 2e-6 of the field (the bound `finite_shapes_tend_to_the_dipole_far_away`
/// checks), while the closed form's logarithms cancel to about ε (R/a)³ = 1e-7 and worse
/// farther out.
const CUBOID_DIPOLE_RADII: f64 = 1000.0;

/// The magnet's shape (`[magnet] shape` of a rig, SPEC §3.1). Lengths in metres; the length of
/// a cylinder or cuboid is along the magnetisation.
/// On disk (truth, bundle) as a table tagged by `shape`: `shape = "cylinder"`, `diameter_m`,
/// `length_m`.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(tag = "shape", rename_all = "lowercase", deny_unknown_fields)]
pub enum MagnetShape {
    /// The point dipole of SPEC §3 (no size).
    #[default]
    Dipole,
    Sphere {
        diameter_m: f64,
    },
    /// Axially magnetised.
    Cylinder {
        diameter_m: f64,
        length_m: f64,
    },
    /// Magnetised along `length_m`; `width_m` along the holder frame's x, `height_m` along y.
    Cuboid {
        length_m: f64,
        width_m: f64,
        height_m: f64,
    },
}

impl MagnetShape {
    /// The rig/bundle key value: "dipole", "sphere", "cylinder", "cuboid".
    pub fn name(&self) -> &'static str {
        match self {
            MagnetShape::Dipole => "dipole",
            MagnetShape::Sphere { .. } => "sphere",
            MagnetShape::Cylinder { .. } => "cylinder",
            MagnetShape::Cuboid { .. } => "cuboid",
        }
    }

    pub fn is_dipole(&self) -> bool {
        *self == MagnetShape::Dipole
    }

    /// The shape's sizes with their keys (metres), in the order the rig lists them.
    pub fn sizes_m(&self) -> Vec<(&'static str, f64)> {
        match *self {
            MagnetShape::Dipole => Vec::new(),
            MagnetShape::Sphere { diameter_m } => vec![("diameter_m", diameter_m)],
            MagnetShape::Cylinder {
                diameter_m,
                length_m,
            } => vec![("diameter_m", diameter_m), ("length_m", length_m)],
            MagnetShape::Cuboid {
                length_m,
                width_m,
                height_m,
            } => vec![
                ("length_m", length_m),
                ("width_m", width_m),
                ("height_m", height_m),
            ],
        }
    }

    /// Every size finite, positive and at most `max_size_m`; the error names the key.
    pub fn validate(&self, max_size_m: f64) -> Result<(), (&'static str, String)> {
        let sizes = self.sizes_m();
        for &(key, v) in &sizes {
            if !(v.is_finite() && v > 0.0 && v <= max_size_m) {
                return Err((
                    key,
                    format!("must be a length in metres in (0, {max_size_m}], got {v}"),
                ));
            }
        }
        Ok(())
    }

    /// One line for people: "cylinder Ø10 × 10 mm".
    pub fn describe(&self) -> String {
        let mm = |v: f64| format!("{}", (v * 1e6).round() / 1e3);
        match *self {
            MagnetShape::Dipole => "point dipole".into(),
            MagnetShape::Sphere { diameter_m } => format!("sphere Ø{} mm", mm(diameter_m)),
            MagnetShape::Cylinder {
                diameter_m,
                length_m,
            } => format!("cylinder Ø{} × {} mm", mm(diameter_m), mm(length_m)),
            MagnetShape::Cuboid {
                length_m,
                width_m,
                height_m,
            } => format!(
                "cuboid {} × {} × {} mm (length × width × height)",
                mm(length_m),
                mm(width_m),
                mm(height_m)
            ),
        }
    }

    /// Volume in m³; `None` for the point dipole.
    pub fn volume_m3(&self) -> Option<f64> {
        match *self {
            MagnetShape::Dipole => None,
            MagnetShape::Sphere { diameter_m } => {
                Some(std::f64::consts::PI / 6.0 * diameter_m.powi(3))
            }
            MagnetShape::Cylinder {
                diameter_m,
                length_m,
            } => Some(std::f64::consts::PI / 4.0 * diameter_m * diameter_m * length_m),
            MagnetShape::Cuboid {
                length_m,
                width_m,
                height_m,
            } => Some(length_m * width_m * height_m),
        }
    }

    /// Radius of the smallest sphere about the centre that holds the magnet (0 for the dipole).
    pub fn circumradius_m(&self) -> f64 {
        match *self {
            MagnetShape::Dipole => 0.0,
            MagnetShape::Sphere { diameter_m } => diameter_m / 2.0,
            MagnetShape::Cylinder {
                diameter_m,
                length_m,
            } => 0.5 * diameter_m.hypot(length_m),
            MagnetShape::Cuboid {
                length_m,
                width_m,
                height_m,
            } => 0.5 * (length_m * length_m + width_m * width_m + height_m * height_m).sqrt(),
        }
    }

    /// The moment (A·m²) of this shape magnetised to remanence `remanence_t`: m = B_r V / μ0.
    pub fn moment_from_remanence_am2(&self, remanence_t: f64) -> Option<f64> {
        self.volume_m3().map(|v| remanence_t * v / MU0)
    }

    /// The remanence (T) that gives this shape the moment `moment_am2`.
    pub fn remanence_t(&self, moment_am2: f64) -> Option<f64> {
        self.volume_m3().map(|v| MU0 * moment_am2 / v)
    }

    /// Whether `point_m` is inside (or on) the magnet at `pose`: there the field is the B
    /// inside the material (or, on an edge, not finite), not what a sensor outside would read.
    pub fn contains(&self, pose: &MagnetPose, point_m: &Vector3<f64>) -> bool {
        let r = point_m - pose.position_m;
        let h = physics::unit_direction(pose.direction);
        match *self {
            MagnetShape::Dipole => false,
            MagnetShape::Sphere { diameter_m } => r.norm() <= diameter_m / 2.0,
            MagnetShape::Cylinder {
                diameter_m,
                length_m,
            } => {
                let z = h.dot(&r);
                (r - z * h).norm() <= diameter_m / 2.0 && z.abs() <= length_m / 2.0
            }
            MagnetShape::Cuboid {
                length_m,
                width_m,
                height_m,
            } => {
                let q = crate::holder::world_from_holder(&h).inverse() * r;
                q.x.abs() <= width_m / 2.0
                    && q.y.abs() <= height_m / 2.0
                    && q.z.abs() <= length_m / 2.0
            }
        }
    }

    /// Field in tesla (world axes) at `point_m` of this magnet with dipole strength
    /// `strength_tm3` (= μ0 m / 4π) at `pose`; [`physics::field_t`] for the dipole.
    pub fn field_t(
        &self,
        strength_tm3: f64,
        pose: &MagnetPose,
        point_m: &Vector3<f64>,
    ) -> Vector3<f64> {
        match *self {
            MagnetShape::Dipole => physics::field_t(strength_tm3, pose, point_m),
            MagnetShape::Sphere { diameter_m } => {
                let r = point_m - pose.position_m;
                if r.norm() > diameter_m / 2.0 {
                    physics::field_t(strength_tm3, pose, point_m)
                } else {
                    2.0 / 3.0 * self.remanence_from_strength(strength_tm3) * pose.direction
                }
            }
            MagnetShape::Cylinder {
                diameter_m,
                length_m,
            } => {
                let br = self.remanence_from_strength(strength_tm3);
                let (norm, h, rho_hat, rho, z) = axial_frame(pose, point_m);
                let f = cylinder_rz(diameter_m / 2.0, length_m / 2.0, rho, z, false);
                norm * br * (f.b_rho * rho_hat + f.b_z * h)
            }
            MagnetShape::Cuboid { .. } if self.cuboid_is_far(pose, point_m) => {
                physics::field_t(strength_tm3, pose, point_m)
            }
            MagnetShape::Cuboid {
                length_m,
                width_m,
                height_m,
            } => {
                let br = self.remanence_from_strength(strength_tm3);
                cuboid_world(
                    br,
                    [width_m / 2.0, height_m / 2.0, length_m / 2.0],
                    pose,
                    point_m,
                )
            }
        }
    }

    /// The field and its Jacobians at one point; [`physics::field_with_jacobians`] for the
    /// dipole.
    pub fn field_with_jacobians(
        &self,
        strength_tm3: f64,
        pose: &MagnetPose,
        point_m: &Vector3<f64>,
    ) -> FieldJacobians {
        match *self {
            MagnetShape::Dipole => physics::field_with_jacobians(strength_tm3, pose, point_m),
            MagnetShape::Sphere { diameter_m } => {
                let r = point_m - pose.position_m;
                if r.norm() > diameter_m / 2.0 {
                    physics::field_with_jacobians(strength_tm3, pose, point_m)
                } else {
                    let inside = 2.0 / 3.0 * self.remanence_from_strength(strength_tm3);
                    FieldJacobians {
                        field_t: inside * pose.direction,
                        d_field_d_point: Matrix3::zeros(),
                        d_field_d_direction: inside * Matrix3::identity(),
                    }
                }
            }
            MagnetShape::Cylinder {
                diameter_m,
                length_m,
            } => {
                let br = self.remanence_from_strength(strength_tm3);
                let (norm, h, rho_hat, rho, z) = axial_frame(pose, point_m);
                let f = cylinder_rz(diameter_m / 2.0, length_m / 2.0, rho, z, true);
                let scale = norm * br;
                let field = scale * (f.b_rho * rho_hat + f.b_z * h);
                // ∇B in the (ρ̂, φ̂, h) frame (symmetric, traceless), written with
                // ρ̂ρ̂ᵀ + φ̂φ̂ᵀ = I − hhᵀ so that it is regular on the axis.
                let transverse = Matrix3::identity() - h * h.transpose();
                let d_rho_b_rho = -f.b_rho_over_rho - f.dz_b_z;
                let gradient = scale
                    * (f.b_rho_over_rho * transverse
                        + (d_rho_b_rho - f.b_rho_over_rho) * (rho_hat * rho_hat.transpose())
                        + f.dz_b_z * (h * h.transpose())
                        + f.dz_b_rho * (rho_hat * h.transpose() + h * rho_hat.transpose()));
                let r = point_m - pose.position_m;
                FieldJacobians {
                    field_t: field,
                    d_field_d_point: gradient,
                    d_field_d_direction: rotation_direction_jacobian(
                        &field, &gradient, &h, &r, norm,
                    ),
                }
            }
            MagnetShape::Cuboid { .. } if self.cuboid_is_far(pose, point_m) => {
                physics::field_with_jacobians(strength_tm3, pose, point_m)
            }
            MagnetShape::Cuboid { .. } => self.numeric_jacobians(strength_tm3, pose, point_m),
        }
    }

    fn cuboid_is_far(&self, pose: &MagnetPose, point_m: &Vector3<f64>) -> bool {
        (point_m - pose.position_m).norm() > CUBOID_DIPOLE_RADII * self.circumradius_m()
    }

    /// B_r = 4π B_T / V (the dipole's strength spread over the volume).
    fn remanence_from_strength(&self, strength_tm3: f64) -> f64 {
        match self.volume_m3() {
            Some(v) => 4.0 * std::f64::consts::PI * strength_tm3 / v,
            None => 0.0,
        }
    }

    /// Central differences (the cuboid): steps of 1e-5 of the distance in position and 1e-5 rad
    /// in direction, near the optimum of truncation against rounding (about 1e-9 relative).
    fn numeric_jacobians(
        &self,
        strength_tm3: f64,
        pose: &MagnetPose,
        point_m: &Vector3<f64>,
    ) -> FieldJacobians {
        let field = self.field_t(strength_tm3, pose, point_m);
        let step = 1e-5
            * (point_m - pose.position_m)
                .norm()
                .max(self.circumradius_m());
        let mut d_point = Matrix3::zeros();
        for k in 0..3 {
            let mut plus = *point_m;
            let mut minus = *point_m;
            plus[k] += step;
            minus[k] -= step;
            let diff =
                self.field_t(strength_tm3, pose, &plus) - self.field_t(strength_tm3, pose, &minus);
            d_point.set_column(k, &(diff / (2.0 * step)));
        }
        let norm = pose.direction.norm();
        let h = pose.direction / norm;
        let unit = self.field_t(strength_tm3, &MagnetPose::new(pose.position_m, h), point_m);
        let (t1, t2) = crate::physics::tangent_basis(&h);
        let angle = 1e-5;
        let mut d_direction = unit * h.transpose();
        for t in [t1, t2] {
            let turned = |sign: f64| MagnetPose {
                position_m: pose.position_m,
                direction: (h + sign * angle * t).normalize(),
            };
            let diff = self.field_t(strength_tm3, &turned(1.0), point_m)
                - self.field_t(strength_tm3, &turned(-1.0), point_m);
            // A tangent step of `angle` moves the unit direction by angle / √(1 + angle²).
            let per_unit = diff / (2.0 * angle / (1.0 + angle * angle).sqrt());
            d_direction += per_unit * t.transpose();
        }
        FieldJacobians {
            field_t: field,
            d_field_d_point: d_point,
            d_field_d_direction: d_direction,
        }
    }
}

fn cross_matrix(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// ∂B/∂h of an axisymmetric magnet from rotation covariance: radially B̂ hᵀ (|h| scales the
/// field), tangentially δh = ω × h with ω = h × δh gives dB = ω × B − ∇B (ω × r).
fn rotation_direction_jacobian(
    field: &Vector3<f64>,
    gradient: &Matrix3<f64>,
    h: &Vector3<f64>,
    r: &Vector3<f64>,
    norm: f64,
) -> Matrix3<f64> {
    // The tangential part is that of the unit-direction magnet (|h| only scales it).
    let unit_field = field / norm;
    let unit_gradient = gradient / norm;
    unit_field * h.transpose()
        + (unit_gradient * cross_matrix(r) - cross_matrix(&unit_field)) * cross_matrix(h)
}

/// |h|, the unit axis, the unit radial vector, ρ and z of `point_m` in the magnet's frame.
fn axial_frame(
    pose: &MagnetPose,
    point_m: &Vector3<f64>,
) -> (f64, Vector3<f64>, Vector3<f64>, f64, f64) {
    let norm = pose.direction.norm();
    let h = pose.direction / norm;
    let r = point_m - pose.position_m;
    let z = h.dot(&r);
    let radial = r - z * h;
    let rho = radial.norm();
    let rho_hat = if rho > 0.0 {
        radial / rho
    } else {
        crate::physics::tangent_basis(&h).0
    };
    (norm, h, rho_hat, rho, z)
}

/// Bulirsch's complete elliptic integral
/// cel(kc, p, c, s) = ∫₀^{π/2} (c cos²φ + s sin²φ) / ((cos²φ + p sin²φ) √(cos²φ + kc² sin²φ)) dφ
/// for N (c, s) pairs at once (the AGM depends on kc and p only). NaN for kc = 0.
fn cel<const N: usize>(kc: f64, p: f64, cs: [(f64, f64); N]) -> [f64; N] {
    if kc == 0.0 || !kc.is_finite() || !p.is_finite() {
        return [f64::NAN; N];
    }
    let mut c = cs.map(|(c, _)| c);
    let mut s = cs.map(|(_, s)| s);
    let mut p = p;
    if p > 0.0 {
        p = p.sqrt();
        for si in &mut s {
            *si /= p;
        }
    } else {
        let q = 1.0 - kc * kc;
        let g = 1.0 - p;
        let p_new = ((kc * kc - p) / g).sqrt();
        for i in 0..N {
            let qi = q * (s[i] - c[i] * p);
            let ci = (c[i] - s[i]) / g;
            c[i] = ci;
            s[i] = -qi / (g * g * p_new) + ci * p_new;
        }
        p = p_new;
    }
    let mut em = 1.0;
    let mut qc = kc.abs();
    let mut kk = qc;
    // Quadratic convergence: a few iterations; the bound only guards against NaN input.
    for _ in 0..64 {
        let g = kk / p;
        for i in 0..N {
            let ci = c[i];
            c[i] = ci + s[i] / p;
            s[i] = 2.0 * (s[i] + ci * g);
        }
        p += g;
        let g = em;
        em += qc;
        if (g - qc).abs() <= g * CEL_TOLERANCE {
            break;
        }
        qc = 2.0 * kk.sqrt();
        kk = em * qc;
    }
    let scale = std::f64::consts::FRAC_PI_2 / (em * (em + p));
    let mut out = [0.0; N];
    for i in 0..N {
        out[i] = scale * (s[i] + c[i] * em);
    }
    out
}

/// The cylinder's field per tesla of remanence in its (ρ, z) frame and, when asked, the
/// gradient entries ∂Bz/∂z, ∂Bρ/∂z and Bρ/ρ.
#[derive(Debug, Clone, Copy)]
struct AxialField {
    b_rho: f64,
    b_z: f64,
    dz_b_z: f64,
    dz_b_rho: f64,
    b_rho_over_rho: f64,
}

/// On-axis field of a current loop of radius `a` at axial offset `u`, per μ0 I.
fn loop_axial(a: f64, u: f64) -> f64 {
    let d2 = a * a + u * u;
    a * a / (2.0 * d2 * d2.sqrt())
}

/// Radius `a`, half-length `b` (metres), observer at (ρ, z) in the magnet's frame.
fn cylinder_rz(a: f64, b: f64, rho: f64, z: f64, gradient: bool) -> AxialField {
    let faces = [z + b, z - b];
    let nearest2 = faces.iter().map(|u| u * u).fold(f64::INFINITY, f64::min);
    let near_axis = rho * rho < NEAR_AXIS * (a * a + nearest2);
    let inv_pi = std::f64::consts::FRAC_1_PI;
    let (mut b_rho, mut b_z, mut dz_b_z, mut dz_b_rho) = (0.0, 0.0, 0.0, 0.0);
    let dpr = a + rho;
    let dmr = a - rho;
    let gamma = dmr / dpr;
    for (u, sign) in faces.into_iter().zip([1.0, -1.0]) {
        let u2 = u * u;
        let sq = (u2 + dpr * dpr).sqrt();
        let near2 = u2 + dmr * dmr;
        let kc = (near2 / (u2 + dpr * dpr)).sqrt();
        // Bρ's cel(kc, 1, 1, −1), with K = cel(kc, 1, 1, 1) and E = cel(kc, 1, 1, kc²) for
        // the end-face loop, from one AGM.
        let [c_rho, k, e] = if gradient {
            cel(kc, 1.0, [(1.0, -1.0), (1.0, 1.0), (1.0, kc * kc)])
        } else {
            let [c] = cel(kc, 1.0, [(1.0, -1.0)]);
            [c, 0.0, 0.0]
        };
        let [c_z] = cel(kc, gamma * gamma, [(1.0, gamma)]);
        b_rho += sign * a * c_rho / sq;
        b_z += sign * a / dpr * u * c_z / sq;
        if gradient {
            let two_pi = 2.0 * std::f64::consts::PI;
            dz_b_z += sign * (k + (a * a - rho * rho - u2) / near2 * e) / (two_pi * sq);
            dz_b_rho += sign
                * if near_axis {
                    0.75 * a * a * u * rho / (a * a + u2).powf(2.5)
                } else {
                    u / (rho * sq) * (-k + (a * a + rho * rho + u2) / near2 * e) / two_pi
                };
        }
    }
    b_rho *= inv_pi;
    b_z *= inv_pi;
    // d/dz of the stack of loops is the loop at the bottom face (u = z + b) minus the top.
    let axial_slope = loop_axial(a, z + b) - loop_axial(a, z - b);
    let b_rho_over_rho = if near_axis {
        b_rho = -0.5 * rho * axial_slope;
        -0.5 * axial_slope
    } else {
        b_rho / rho
    };
    AxialField {
        b_rho,
        b_z,
        dz_b_z,
        dz_b_rho,
        b_rho_over_rho,
    }
}

/// Field (T) of a cuboid with half-sides `half_m` (holder x, y, z; magnetised along z) and
/// remanence `br`, in world axes.
fn cuboid_world(
    br: f64,
    half_m: [f64; 3],
    pose: &MagnetPose,
    point_m: &Vector3<f64>,
) -> Vector3<f64> {
    let norm = pose.direction.norm();
    let h = pose.direction / norm;
    let world_from_body = crate::holder::world_from_holder(&h);
    let q = world_from_body.inverse() * (point_m - pose.position_m);
    world_from_body * (norm * br * cuboid_body(half_m, &q))
}

/// Field per tesla of polarisation along body z at body point `q` (the surface-charge closed
/// form; see magpylib's `magnet_cuboid_Bfield`, whose octant mapping this follows).
fn cuboid_body(half: [f64; 3], q: &Vector3<f64>) -> Vector3<f64> {
    let [a, b, c] = half;
    // Evaluate where x ≥ 0, y ≤ 0, z ≤ 0 (no indeterminate forms there) and flip signs back.
    let (mut x, mut y, mut z) = (q.x, q.y, q.z);
    let mut sign = [1.0, 1.0, 1.0];
    if x < 0.0 {
        x = -x;
        sign[0] = -sign[0];
    }
    if y > 0.0 {
        y = -y;
        sign[1] = -sign[1];
    }
    if z > 0.0 {
        z = -z;
        sign[0] = -sign[0];
        sign[1] = -sign[1];
    }
    let (xma, xpa) = (x - a, x + a);
    let (ymb, ypb) = (y - b, y + b);
    let (zmc, zpc) = (z - c, z + c);
    let r = |x: f64, y: f64, z: f64| (x * x + y * y + z * z).sqrt();
    let mmm = r(xma, ymb, zmc);
    let pmp = r(xpa, ymb, zpc);
    let pmm = r(xpa, ymb, zmc);
    let mmp = r(xma, ymb, zpc);
    let mpm = r(xma, ypb, zmc);
    let ppp = r(xpa, ypb, zpc);
    let ppm = r(xpa, ypb, zmc);
    let mpp = r(xma, ypb, zpc);
    let ff2x = ((xma + mmm) * (xpa + ppm) * (xpa + pmp) * (xma + mpp)).ln()
        - ((xpa + pmm) * (xma + mpm) * (xma + mmp) * (xpa + ppp)).ln();
    let ff2y = ((-ymb + mmm) * (-ypb + ppm) * (-ymb + pmp) * (-ypb + mpp)).ln()
        - ((-ymb + pmm) * (-ypb + mpm) * (ymb - mmp) * (ypb - ppp)).ln();
    let ff1z =
        (xma * ymb).atan2(zmc * mmm) - (xpa * ymb).atan2(zmc * pmm) - (xma * ypb).atan2(zmc * mpm)
            + (xpa * ypb).atan2(zmc * ppm)
            - (xma * ymb).atan2(zpc * mmp)
            + (xpa * ymb).atan2(zpc * pmp)
            + (xma * ypb).atan2(zpc * mpp)
            - (xpa * ypb).atan2(zpc * ppp);
    let quarter = 0.25 * std::f64::consts::FRAC_1_PI;
    quarter * Vector3::new(sign[0] * ff2y, -sign[1] * ff2x, sign[2] * ff1z)
}

#[cfg(test)]
mod tests {
    use super::*;

    const STRENGTH: f64 = 0.297e-7;

    fn shapes() -> Vec<MagnetShape> {
        vec![
            MagnetShape::Cylinder {
                diameter_m: 0.01,
                length_m: 0.01,
            },
            MagnetShape::Cylinder {
                diameter_m: 0.006,
                length_m: 0.01,
            },
            MagnetShape::Cylinder {
                diameter_m: 0.02,
                length_m: 0.003,
            },
            MagnetShape::Cuboid {
                length_m: 0.01,
                width_m: 0.006,
                height_m: 0.004,
            },
            MagnetShape::Sphere { diameter_m: 0.01 },
        ]
    }

    #[test]
    fn cel_matches_the_complete_elliptic_integrals() {
        // K(k = 1/√2) = 1.854 074 677 301 372, E = 1.350 643 881 047 675 (Abramowitz & Stegun).
        let kc = 0.5f64.sqrt();
        let [k, e] = cel(kc, 1.0, [(1.0, 1.0), (1.0, kc * kc)]);
        assert!((k - 1.854_074_677_301_372).abs() < 1e-14, "{k}");
        assert!((e - 1.350_643_881_047_675).abs() < 1e-14, "{e}");
        // The p ≤ 0 branch (p = γ² = 0 on the cylinder's mantle): cel(kc, 0, 1, 0) = K.
        let [k0] = cel(kc, 0.0, [(1.0, 0.0)]);
        assert!((k0 - k).abs() < 1e-14, "{k0}");
        // A general p > 0 against the midpoint rule (exponentially accurate: the integrand is
        // smooth and periodic).
        for (kc, p, c, s) in [
            (0.3, 2.5, 0.7, -1.2),
            (0.9, 0.04, 1.0, 0.2),
            (0.05, 1.0, 1.0, -1.0),
        ] {
            let n = 20_000;
            let step = std::f64::consts::FRAC_PI_2 / n as f64;
            let quad: f64 = (0..n)
                .map(|i| {
                    let phi = (i as f64 + 0.5) * step;
                    let (sn, cs) = phi.sin_cos();
                    let (s2, c2) = (sn * sn, cs * cs);
                    (c * c2 + s * s2) / ((c2 + p * s2) * (c2 + kc * kc * s2).sqrt()) * step
                })
                .sum();
            let [got] = cel(kc, p, [(c, s)]);
            assert!(
                (got - quad).abs() < 1e-10 * quad.abs().max(1.0),
                "{got} vs {quad}"
            );
        }
    }

    #[test]
    fn dipole_shape_is_the_physics_dipole() {
        let pose = MagnetPose::new(Vector3::new(0.01, 0.02, 0.03), Vector3::new(0.2, 0.9, -0.3));
        let p = Vector3::new(0.1, -0.05, 0.07);
        let shape = MagnetShape::Dipole;
        assert_eq!(
            shape.field_t(STRENGTH, &pose, &p),
            physics::field_t(STRENGTH, &pose, &p)
        );
        let a = shape.field_with_jacobians(STRENGTH, &pose, &p);
        let b = physics::field_with_jacobians(STRENGTH, &pose, &p);
        assert_eq!(a.d_field_d_point, b.d_field_d_point);
        assert_eq!(a.d_field_d_direction, b.d_field_d_direction);
    }

    #[test]
    fn finite_shapes_tend_to_the_dipole_far_away() {
        let dir = Vector3::new(0.3, -0.5, 0.8).normalize();
        let pose = MagnetPose::new(Vector3::new(0.01, 0.02, -0.01), dir);
        let off = Vector3::new(0.4, 0.7, -0.2).normalize();
        for shape in shapes() {
            let size = shape.circumradius_m();
            let mut last = f64::INFINITY;
            for factor in [10.0, 30.0, 100.0, 300.0] {
                let p = pose.position_m + factor * size * off;
                let exact = shape.field_t(STRENGTH, &pose, &p);
                let dipole = physics::field_t(STRENGTH, &pose, &p);
                let rel = (exact - dipole).norm() / dipole.norm();
                // The first correction is the octupole, (size / R)² relative.
                assert!(
                    rel < 2.0 / (factor * factor),
                    "{shape:?} at {factor}: {rel}"
                );
                assert!(
                    rel < last || rel < 1e-9,
                    "{shape:?} at {factor}: {rel} ≥ {last}"
                );
                last = rel;
            }
        }
    }

    #[test]
    fn a_far_cuboid_hands_over_to_its_dipole_without_a_jump() {
        let shape = MagnetShape::Cuboid {
            length_m: 0.01,
            width_m: 0.006,
            height_m: 0.004,
        };
        let pose = MagnetPose::new(Vector3::zeros(), Vector3::new(0.3, -0.5, 0.8));
        let off = Vector3::new(0.4, 0.7, -0.2).normalize();
        let edge = CUBOID_DIPOLE_RADII * shape.circumradius_m();
        let inside = shape.field_t(STRENGTH, &pose, &(off * edge * (1.0 - 1e-9)));
        let outside = shape.field_t(STRENGTH, &pose, &(off * edge * (1.0 + 1e-9)));
        assert!((inside - outside).norm() < 3e-6 * outside.norm());
        assert_eq!(
            outside,
            physics::field_t(STRENGTH, &pose, &(off * edge * (1.0 + 1e-9)))
        );
    }

    fn numeric<F: Fn(&Vector3<f64>) -> Vector3<f64>>(
        f: F,
        at: &Vector3<f64>,
        eps: f64,
    ) -> Matrix3<f64> {
        let mut j = Matrix3::zeros();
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
    fn jacobians_match_finite_differences_on_and_off_axis() {
        let dir = Vector3::new(0.3, -0.5, 0.8);
        let pose = MagnetPose::new(Vector3::new(0.01, 0.02, -0.01), dir);
        let h = pose.direction;
        let (t1, _) = crate::physics::tangent_basis(&h);
        for shape in shapes() {
            let size = shape.circumradius_m();
            // Off axis near the magnet, near the rim, far, and on the axis itself.
            let points = [
                pose.position_m + 1.6 * size * Vector3::new(0.4, 0.7, -0.2).normalize(),
                pose.position_m + 0.75 * size * h + 1.05 * size * t1,
                pose.position_m + 12.0 * size * Vector3::new(-0.1, 0.3, 0.9).normalize(),
                pose.position_m + 2.0 * size * h,
                pose.position_m + 2.0 * size * h + 1e-9 * t1,
            ];
            // The cuboid's closed form is a sum of logarithms that cancel to 1e-12 or so, so
            // its differences need longer steps (and its Jacobians are differences anyway).
            let cuboid = matches!(shape, MagnetShape::Cuboid { .. });
            let tolerance = if cuboid { 1e-5 } else { 1e-6 };
            for point in points {
                let eps = if cuboid {
                    1e-5 * (point - pose.position_m).norm()
                } else {
                    1e-7
                };
                let j = shape.field_with_jacobians(STRENGTH, &pose, &point);
                let field = shape.field_t(STRENGTH, &pose, &point);
                assert!(
                    (j.field_t - field).norm() <= 1e-14 * field.norm(),
                    "{shape:?}"
                );
                let by_point = numeric(|p| shape.field_t(STRENGTH, &pose, p), &point, eps);
                let by_direction = numeric(
                    |d| {
                        shape.field_t(
                            STRENGTH,
                            &MagnetPose {
                                position_m: pose.position_m,
                                direction: *d,
                            },
                            &point,
                        )
                    },
                    &pose.direction,
                    if cuboid { 1e-5 } else { 1e-7 },
                );
                let scale = j.d_field_d_point.norm();
                assert!(
                    (j.d_field_d_point - by_point).norm() < tolerance * scale,
                    "{shape:?} at {point:?}: {} vs {}",
                    j.d_field_d_point,
                    by_point
                );
                assert!(
                    (j.d_field_d_magnet_position() + by_point).norm() < tolerance * scale,
                    "{shape:?}"
                );
                let dscale = j.d_field_d_direction.norm();
                assert!(
                    (j.d_field_d_direction - by_direction).norm() < tolerance * dscale,
                    "{shape:?} at {point:?}: {} vs {}",
                    j.d_field_d_direction,
                    by_direction
                );
                // Curl-free and divergence-free outside the magnet.
                let g = j.d_field_d_point;
                assert!(g.trace().abs() < tolerance * 1e-3 * scale, "{shape:?}");
                assert!((g - g.transpose()).norm() < tolerance * scale, "{shape:?}");
            }
        }
    }

    /// The committed magpylib fixture (tools/magnet_reference.py): every row within 1e-9 of
    /// the field's scale there, and within 1e-7 relative per component where the component is
    /// not a rounding-level zero.
    #[test]
    fn fields_match_magpylib_reference_values() {
        const FIXTURE: &str = include_str!("../tests/fixtures/magnet_field_magpylib_6.3.0.csv");
        assert!(FIXTURE.starts_with("# magnet fields from magpylib 6.3.0"));
        let mut rows = 0;
        let mut worst: f64 = 0.0;
        for line in FIXTURE.lines().filter(|l| !l.starts_with('#')).skip(1) {
            let cells: Vec<&str> = line.split(',').collect();
            let v: Vec<f64> = cells[1..].iter().map(|c| c.parse().unwrap()).collect();
            let shape = match cells[0] {
                "cylinder" => MagnetShape::Cylinder {
                    diameter_m: v[0],
                    length_m: v[1],
                },
                "cuboid" => MagnetShape::Cuboid {
                    length_m: v[0],
                    width_m: v[1],
                    height_m: v[2],
                },
                "sphere" => MagnetShape::Sphere { diameter_m: v[0] },
                other => panic!("unknown shape {other}"),
            };
            let moment = shape.moment_from_remanence_am2(v[3]).unwrap();
            let strength = physics::dipole_strength_tm3(moment);
            let pose = MagnetPose::new(
                Vector3::new(v[4], v[5], v[6]),
                Vector3::new(v[7], v[8], v[9]),
            );
            let point = Vector3::new(v[10], v[11], v[12]);
            let expected = Vector3::new(v[13], v[14], v[15]);
            let got = shape.field_t(strength, &pose, &point);
            let jac = shape.field_with_jacobians(strength, &pose, &point);
            let scale = expected.norm();
            let err = (got - expected).norm() / scale;
            worst = worst.max(err);
            assert!(err < 1e-9, "{line}: got {got:?}, relative error {err:e}");
            assert!((jac.field_t - got).norm() <= 1e-12 * scale, "{line}");
            for k in 0..3 {
                if expected[k].abs() > 1e-6 * scale {
                    let rel = (got[k] - expected[k]).abs() / expected[k].abs();
                    assert!(rel < 1e-7, "{line}: component {k} relative error {rel:e}");
                }
            }
            rows += 1;
        }
        assert!(rows > 200, "{rows} rows");
        eprintln!("{rows} rows, worst relative error {worst:e}");
    }

    #[test]
    fn moment_and_remanence_convert_through_the_volume() {
        let shape = MagnetShape::Cylinder {
            diameter_m: 0.01,
            length_m: 0.01,
        };
        let m = shape.moment_from_remanence_am2(1.2).unwrap();
        // Br V / μ0 = 1.2 · π/4 · 1e-6 / (4π · 1e-7) = 0.75 A·m².
        assert!((m - 0.75).abs() < 1e-12, "{m}");
        assert!((shape.remanence_t(m).unwrap() - 1.2).abs() < 1e-12);
        assert_eq!(MagnetShape::Dipole.remanence_t(1.0), None);
    }

    #[test]
    fn inside_is_flagged() {
        let pose = MagnetPose::new(Vector3::zeros(), Vector3::z());
        let cyl = MagnetShape::Cylinder {
            diameter_m: 0.01,
            length_m: 0.02,
        };
        assert!(cyl.contains(&pose, &Vector3::new(0.004, 0.0, 0.009)));
        assert!(!cyl.contains(&pose, &Vector3::new(0.006, 0.0, 0.0)));
        assert!(!cyl.contains(&pose, &Vector3::new(0.0, 0.0, 0.011)));
        assert!(!MagnetShape::Dipole.contains(&pose, &Vector3::zeros()));
    }
}

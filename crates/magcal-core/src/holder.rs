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

/// The holder frame of a mount that sits with a roll `roll_rad` about the magnet's geometric
/// axis (SPEC §6.1, "Mounts that differ"): the shortest rotation onto the nominal direction,
/// after a turn of the holder about its own z axis.
pub fn world_from_mount(nominal_direction: &Vector3<f64>, roll_rad: f64) -> Rotation3<f64> {
    world_from_holder(nominal_direction) * Rotation3::from_axis_angle(&Vector3::z_axis(), roll_rad)
}

impl MagnetAxis {
    /// The magnetisation direction in the world for a holder whose frame is `world_from_frame`
    /// (a mount's own frame: [`world_from_mount`], or one that carries an orientation's own
    /// tilt, [`OrientationTilt::frame`]).
    pub fn direction_in(&self, world_from_frame: &Rotation3<f64>) -> Vector3<f64> {
        world_from_frame * self.in_holder()
    }

    /// d [`Self::direction_in`] / d tilt (3×2).
    pub fn direction_jacobian_in(&self, world_from_frame: &Rotation3<f64>) -> Matrix3x2<f64> {
        let v = Vector3::new(self.tilt.x, self.tilt.y, 1.0);
        let n = v.norm();
        let a = v / n;
        let d_axis = (nalgebra::Matrix3::identity() - a * a.transpose()) / n;
        world_from_frame.matrix() * Matrix3x2::from_columns(&[d_axis.column(0), d_axis.column(1)])
    }
}

/// The magnetisation's tilt estimated for one orientation of the protocol (SPEC §6.1,
/// "Mounts that differ"): from the fitted directions of that orientation's poses, in its
/// holder frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientationTilt {
    pub nominal_direction: Vector3<f64>,
    /// The mount's declared roll (rad), 0 when none.
    pub roll_rad: f64,
    pub poses: usize,
    pub tilt: Vector2<f64>,
    /// 1 σ of each component (rad): the poses' scatter over √poses; `None` with one pose.
    pub std_rad: Option<Vector2<f64>>,
}

impl OrientationTilt {
    /// The frame whose z axis is this orientation's magnetisation.
    pub fn frame(&self) -> Rotation3<f64> {
        let axis = MagnetAxis { tilt: self.tilt };
        let frame = world_from_mount(&self.nominal_direction, self.roll_rad);
        Rotation3::rotation_between(&Vector3::z(), &axis.in_holder())
            .map_or(frame, |tilt| frame * tilt)
    }
}

/// How the magnet sits in each mount, beyond the one [`MagnetAxis`] (SPEC §6.1.2): the tilt
/// fitted per orientation, or the mounts' declared rolls. Empty: every mount holds the magnet
/// alike, the shared axis turned by the shortest rotation ([`world_from_holder`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MountModel {
    /// Each orientation's tilt (and its mount's declared roll).
    pub tilts: Vec<OrientationTilt>,
    /// The fit estimated the tilt per orientation: a pose's expected direction is its
    /// orientation's own tilt; otherwise the shared axis turned by the mount's roll.
    pub per_orientation: bool,
}

impl MountModel {
    /// Where a magnet whose holder has nominal direction `nominal_direction` points its moment,
    /// for a magnetisation axis `axis` shared by the mounts.
    pub fn direction(&self, axis: &MagnetAxis, nominal_direction: &Vector3<f64>) -> Vector3<f64> {
        // The same 1e-6 match as the protocol's declared mounts (`Protocol::mount_roll_rad`).
        match self
            .tilts
            .iter()
            .find(|t| (t.nominal_direction - nominal_direction).norm() < 1e-6)
        {
            Some(t) if self.per_orientation => t.frame() * Vector3::z(),
            Some(t) => axis.direction_in(&world_from_mount(nominal_direction, t.roll_rad)),
            None => axis.direction(nominal_direction),
        }
    }
}

/// Each orientation's tilt from `(nominal direction, mount roll, fitted direction)` of every
/// pose: the mean of the fitted directions' tilts in the mount's frame, in the order the
/// orientations first appear.
pub fn orientation_tilts(poses: &[(Vector3<f64>, f64, Vector3<f64>)]) -> Vec<OrientationTilt> {
    let mut groups: Vec<(Vector3<f64>, f64, Vec<Vector2<f64>>)> = Vec::new();
    for (nominal, roll, fitted) in poses {
        let v = world_from_mount(nominal, *roll).inverse() * fitted;
        if v.z <= 0.0 {
            continue;
        }
        let t = Vector2::new(v.x / v.z, v.y / v.z);
        match groups
            .iter_mut()
            .find(|(n, r, _)| (n - nominal).norm() < 1e-6 && r == roll)
        {
            Some(g) => g.2.push(t),
            None => groups.push((*nominal, *roll, vec![t])),
        }
    }
    groups
        .into_iter()
        .map(|(nominal_direction, roll_rad, ts)| {
            let n = ts.len() as f64;
            let mean = ts.iter().sum::<Vector2<f64>>() / n;
            let std_rad = (ts.len() > 1).then(|| {
                let var = ts
                    .iter()
                    .map(|t| (t - mean).component_mul(&(t - mean)))
                    .sum::<Vector2<f64>>()
                    / (n - 1.0);
                var.map(|v| (v / n).sqrt())
            });
            OrientationTilt {
                nominal_direction,
                roll_rad,
                poses: ts.len(),
                tilt: mean,
                std_rad,
            }
        })
        .collect()
}

/// How far the orientations' tilts disagree: the largest difference of one orientation's tilt
/// from the others' weighted mean, in units of its σ (both components), and in radians.
/// `None` with fewer than two orientations that have a σ.
pub fn tilt_disagreement(tilts: &[OrientationTilt]) -> Option<(f64, f64)> {
    let with_sd: Vec<(&OrientationTilt, Vector2<f64>)> = tilts
        .iter()
        .filter_map(|t| t.std_rad.map(|s| (t, s.map(|v| v.max(1e-9)))))
        .collect();
    if with_sd.len() < 2 {
        return None;
    }
    let mut worst: Option<(f64, f64)> = None;
    for (i, (t, sd)) in with_sd.iter().enumerate() {
        // The others' weighted mean and its variance, per component.
        let (mut sum, mut weight) = (Vector2::zeros(), Vector2::zeros());
        for (j, (u, su)) in with_sd.iter().enumerate() {
            if i != j {
                let w = su.map(|v| 1.0 / (v * v));
                sum += u.tilt.component_mul(&w);
                weight += w;
            }
        }
        let others = sum.component_div(&weight);
        let diff = t.tilt - others;
        let sigma = Vector2::from_fn(|k, _| (sd[k] * sd[k] + 1.0 / weight[k]).sqrt());
        let z = diff.component_div(&sigma).norm();
        if worst.is_none_or(|(w, _)| z > w) {
            worst = Some((z, diff.norm()));
        }
    }
    worst
}

/// Orientations whose tilts differ by more than this many σ (their own and the others'
/// mean's, combined) disagree: the shared model does not fit these mounts.
pub const TILT_DISAGREEMENT_SIGMA: f64 = 4.0;
/// ... and by more than this (rad): a difference below it does not matter to a fix.
pub const TILT_DISAGREEMENT_MIN_RAD: f64 = 0.1 * std::f64::consts::PI / 180.0;

/// The per-orientation tilts and whether they agree; `per_orientation`: the fit used them.
pub fn orientation_notes(tilts: &[OrientationTilt], per_orientation: bool) -> Vec<String> {
    if tilts.len() < 2 {
        return Vec::new();
    }
    let list: Vec<String> = tilts
        .iter()
        .map(|t| {
            let d = t.nominal_direction;
            let sd = t
                .std_rad
                .map(|s| format!(" ± {:.2}°", s.norm().to_degrees()))
                .unwrap_or_default();
            format!(
                "({:.2}, {:.2}, {:.2}): {:.2}°{sd}",
                d.x,
                d.y,
                d.z,
                t.tilt.norm().atan().to_degrees()
            )
        })
        .collect();
    let mut notes = vec![format!(
        "Magnetisation off the holder's axis per orientation ({}): {}.",
        if per_orientation {
            "fitted per orientation"
        } else {
            "from the refined poses of a fit that shares one tilt"
        },
        list.join("; ")
    )];
    if let Some((z, rad)) = tilt_disagreement(tilts)
        && z > TILT_DISAGREEMENT_SIGMA
        && rad > TILT_DISAGREEMENT_MIN_RAD
    {
        notes.push(if per_orientation {
            format!(
                "The orientations' tilts differ by up to {:.2}° ({z:.0} σ): the mounts hold \
                 the magnet differently, and the fit estimated each one's own.",
                rad.to_degrees()
            )
        } else {
            format!(
                "Warning: the orientations' tilts disagree by up to {:.2}° ({z:.0} σ): one \
                 tilt shared by every mount does not fit this fixture. Fit with a tilt per \
                 orientation (`magcal fit --holder per-orientation`), or declare the mount's \
                 roll in the protocol (`[[mounts]]`, `roll_deg`).",
                rad.to_degrees()
            )
        });
    }
    notes
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orientation_tilts_recover_each_mounts_own_offset_and_flag_disagreement() {
        let axis = MagnetAxis {
            tilt: Vector2::new(0.02, -0.01),
        };
        let mut poses = Vec::new();
        for (k, h) in [Vector3::x(), Vector3::y(), Vector3::z()]
            .iter()
            .enumerate()
        {
            // The y mount sits a quarter turn rolled: its offset turns with it.
            let roll = if k == 1 {
                std::f64::consts::FRAC_PI_2
            } else {
                0.0
            };
            for i in 0..10 {
                let jitter = Vector2::new(
                    1e-3 * ((i * 7 % 5) as f64 - 2.0),
                    1e-3 * ((i * 3 % 5) as f64 - 2.0),
                );
                let tilted = MagnetAxis {
                    tilt: axis.tilt + jitter,
                };
                poses.push((*h, 0.0, tilted.direction_in(&world_from_mount(h, roll))));
            }
        }
        let tilts = orientation_tilts(&poses);
        assert_eq!(tilts.len(), 3);
        assert!((tilts[0].tilt - axis.tilt).norm() < 2e-3, "{:?}", tilts[0]);
        // The rolled mount's tilt is the offset turned by the roll: (−ty, tx).
        assert!(
            (tilts[1].tilt - Vector2::new(0.01, 0.02)).norm() < 2e-3,
            "{:?}",
            tilts[1]
        );
        let (z, rad) = tilt_disagreement(&tilts).unwrap();
        assert!(z > 5.0 && rad > 0.02, "{z} {rad}");
        // Declared, the roll makes them agree.
        let declared: Vec<_> = poses
            .iter()
            .enumerate()
            .map(|(i, (h, _, d))| {
                (
                    *h,
                    if i / 10 == 1 {
                        std::f64::consts::FRAC_PI_2
                    } else {
                        0.0
                    },
                    *d,
                )
            })
            .collect();
        let tilts = orientation_tilts(&declared);
        for t in &tilts {
            assert!((t.tilt - axis.tilt).norm() < 2e-3, "{t:?}");
            let d = t.frame() * Vector3::z();
            assert!(
                (d - MagnetAxis { tilt: t.tilt }
                    .direction_in(&world_from_mount(&t.nominal_direction, t.roll_rad)))
                .norm()
                    < 1e-12
            );
        }
        assert!(tilt_disagreement(&tilts).unwrap().0 < 4.0);
    }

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

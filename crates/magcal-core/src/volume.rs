//! The working volume (SPEC §7.1): where the magnet can be. The cold-start grid of
//! localization, the Cramér–Rao map, tracking and the protocol's reach check all search or
//! draw this region, so it belongs to the rig and the data, not to one layout.
//!
//! - **Shapes.** A box, a cylinder (elliptic cross-section allowed) or an ellipsoid, centred
//!   anywhere with any orientation: `world_from_volume`'s columns are the volume's own x, y, z
//!   axes (z: the cylinder's axis, the slab's normal).
//! - **Which volume.** [`resolve`] is the one rule: the bundle's recorded volume, else the
//!   rig's `[volume]`, else one derived from the sensor layout ([`classify_layout`]): inside a
//!   ring (the elliptic cylinder through its sensors, as before this module existed), a slab on
//!   the side a plane faces up to `range_m`, a box around a cloud; for a plane or a cloud the
//!   calibration poses, when there are some, give their bounding box grown by a margin instead.
//! - **Grid.** [`WorkingVolume::grid`] adapts its spacing to the volume's size (at most a
//!   sixth of its smallest dimension) and to the distance from the sensors: a node at distance
//!   d from the nearest sensor sits on a lattice of spacing at most 2 d (down to
//!   [`MIN_GRID_SPACING_M`]), so a patch whose magnet moves 20 mm away is covered as densely,
//!   relative to the distance, as a 0.5 m frame.

use std::collections::HashSet;

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use serde::{Deserialize, Serialize};

/// Finest grid spacing, so that a typo or a tiny volume cannot ask for millions of nodes.
pub const MIN_GRID_SPACING_M: f64 = 0.005;
/// Largest lattice a grid over the working volume may test.
pub const MAX_LATTICE_NODES: f64 = 1e6;
/// The coarse spacing is at most this fraction of the volume's smallest dimension, so a small
/// volume still gets a few nodes across.
const NODES_ACROSS_SMALLEST_DIMENSION: f64 = 6.0;
/// The grid's spacing at distance d from the nearest sensor is at most this × d (the cold
/// start's basin of attraction scales with the distance; the default rig's 4 cm grid 2 cm
/// from its sensors is the ratio that has always worked).
const SPACING_PER_DISTANCE: f64 = 2.0;
/// At most this many refinements (halvings) of the coarse spacing near the sensors.
const MAX_REFINEMENTS: u32 = 4;
/// A layout is a plane when its thinnest principal spread is below this fraction of the next.
const PLANE_THICKNESS_RATIO: f64 = 0.1;
/// A ring's sensors lie within this fraction of the fitted ellipse's radius.
const RING_RADIUS_TOLERANCE: f64 = 0.25;
/// A ring goes round: no angular gap between neighbouring sensors larger than this (rad).
const RING_MAX_GAP_RAD: f64 = 2.0 * std::f64::consts::FRAC_PI_3;
/// Margin of a volume derived from poses: this fraction of the poses' largest extent…
const POSE_MARGIN_FRACTION: f64 = 0.25;
/// …and at least this fraction of the poses' smallest distance from a sensor.
const POSE_MARGIN_DISTANCE_FRACTION: f64 = 0.5;
/// A derived ring's axes within this angle of a world axis are taken as that axis (rad).
const SNAP_RAD: f64 = 0.087_266_462_599_716_48; // 5°
/// Axial positions of a ring's sensors closer than this fraction of its smaller semi-axis are
/// one layer (calibrated positions scatter by millimetres about their layer).
const LAYER_GAP_FRACTION: f64 = 0.1;
/// A plane faces one side when the sensors' mean z axis has at least this component along
/// the normal; otherwise the slab extends to both sides.
const FACING_THRESHOLD: f64 = 0.5;

/// The shape of a working volume, in its own frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VolumeShape {
    /// |x| ≤ hx, |y| ≤ hy, |z| ≤ hz.
    Box,
    /// (x/hx)² + (y/hy)² ≤ 1, |z| ≤ hz: the axis is the volume's z.
    Cylinder,
    /// (x/hx)² + (y/hy)² + (z/hz)² ≤ 1.
    Ellipsoid,
}

impl VolumeShape {
    pub fn as_str(self) -> &'static str {
        match self {
            VolumeShape::Box => "box",
            VolumeShape::Cylinder => "cylinder",
            VolumeShape::Ellipsoid => "ellipsoid",
        }
    }
}

/// Where the magnet can be: a shape of `half_extents_m` along the columns of
/// `world_from_volume`, centred on `centre_m` (world metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorkingVolume {
    pub shape: VolumeShape,
    pub centre_m: Vector3<f64>,
    /// A rotation; its columns are the volume's x, y, z axes in world coordinates.
    pub world_from_volume: Matrix3<f64>,
    /// Box: half the sides; cylinder: the cross-section's semi-axes (x, y) and half the
    /// length (z); ellipsoid: the semi-axes.
    pub half_extents_m: Vector3<f64>,
}

/// How a layout of sensors was classified ([`classify_layout`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// Sensors around an axis: the magnet is inside.
    Ring,
    /// Sensors on a plane: the magnet is on the side(s) they face.
    Plane,
    /// Anything else.
    Cloud,
}

impl Layout {
    pub fn as_str(self) -> &'static str {
        match self {
            Layout::Ring => "ring",
            Layout::Plane => "plane",
            Layout::Cloud => "cloud",
        }
    }
}

/// Where a resolved volume came from ([`resolve`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VolumeSource {
    /// Recorded in the calibration bundle.
    Bundle,
    /// The rig's `[volume]`.
    Rig,
    /// The calibration poses' bounding box, grown.
    Poses,
    /// The sensors' layout.
    Layout(Layout),
}

impl VolumeSource {
    pub fn describe(self) -> String {
        match self {
            VolumeSource::Bundle => "recorded in the bundle".into(),
            VolumeSource::Rig => "the rig's [volume]".into(),
            VolumeSource::Poses => "derived from the calibration poses".into(),
            VolumeSource::Layout(l) => format!("derived from the sensors' layout ({})", l.as_str()),
        }
    }
}

/// What a rig says about its volume: a declared one, and/or the range a derived one reaches.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RigVolume {
    pub declared: Option<WorkingVolume>,
    /// How far from a plane (or around a cloud) of sensors the magnet can be.
    pub range_m: Option<f64>,
}

/// One sensor as the derivation sees it: where it is and its z axis (its face), when known.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorPlacement {
    pub position_m: Vector3<f64>,
    pub normal: Option<Vector3<f64>>,
}

/// The one rule of which volume applies: the bundle's, else the rig's declared one, else one
/// derived from the calibration poses (for a plane or a cloud, when there are some) or from the
/// sensors' layout with the rig's `range_m`.
pub fn resolve(
    bundle: Option<&WorkingVolume>,
    rig: Option<&RigVolume>,
    sensors: &[SensorPlacement],
    poses_m: &[Vector3<f64>],
) -> (WorkingVolume, VolumeSource) {
    if let Some(v) = bundle {
        return (*v, VolumeSource::Bundle);
    }
    if let Some(v) = rig.and_then(|r| r.declared) {
        return (v, VolumeSource::Rig);
    }
    let range_m = rig.and_then(|r| r.range_m);
    let (layout_volume, layout) = from_layout(sensors, range_m);
    // Inside a ring the sensors bound the magnet; the poses only sample that region.
    if layout != Layout::Ring
        && let Some(v) = from_poses(sensors, poses_m)
    {
        return (v, VolumeSource::Poses);
    }
    (layout_volume, VolumeSource::Layout(layout))
}

/// Principal axes of `points` about their centroid: (centroid, axes as columns sorted by
/// decreasing spread, the spreads' standard deviations), the frame right-handed.
fn principal_axes(points: &[Vector3<f64>]) -> (Vector3<f64>, Matrix3<f64>, Vector3<f64>) {
    let n = points.len().max(1) as f64;
    let centroid = points.iter().fold(Vector3::zeros(), |a, p| a + p) / n;
    let cov = points.iter().fold(Matrix3::zeros(), |a, p| {
        let d = p - centroid;
        a + d * d.transpose()
    }) / n;
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut axes = Matrix3::from_columns(&order.map(|i| eig.eigenvectors.column(i).into_owned()));
    // Deterministic signs: each axis' largest component positive, then right-handed.
    for c in 0..2 {
        let col = axes.column(c).into_owned();
        let imax = col.iamax();
        if col[imax] < 0.0 {
            axes.set_column(c, &(-col));
        }
    }
    let z = axes.column(0).cross(&axes.column(1));
    axes.set_column(2, &z);
    let spreads = Vector3::from(order.map(|i| eig.eigenvalues[i].max(0.0).sqrt()));
    (centroid, axes, spreads)
}

/// A ring's axis (or its cross-section's) fitted to calibrated positions is off the designed
/// one by their scatter; within [`SNAP_RAD`] of a world axis it is taken as that axis, so the
/// grid's layers stay level with the sensors' and the maps' heights are the layers'.
fn snap_to_world_axis(v: &Vector3<f64>) -> Vector3<f64> {
    let i = v.iamax();
    let mut axis = Vector3::zeros();
    axis[i] = v[i].signum();
    if v.normalize().dot(&axis) >= SNAP_RAD.cos() {
        axis
    } else {
        *v
    }
}

/// A right-handed frame whose z is `axis` and whose x is `x_hint` made perpendicular (or the
/// world axis least aligned with `axis`).
fn frame_with_z(axis: &Vector3<f64>, x_hint: Option<&Vector3<f64>>) -> Matrix3<f64> {
    let z = axis.normalize();
    let hint = x_hint.copied().unwrap_or_else(|| {
        let a = z.abs();
        if a.x <= a.y && a.x <= a.z {
            Vector3::x()
        } else if a.y <= a.z {
            Vector3::y()
        } else {
            Vector3::z()
        }
    });
    let x = (hint - z * z.dot(&hint)).normalize();
    Matrix3::from_columns(&[x, z.cross(&x), z])
}

/// A ring around `axis` (columns 0, 1 of `frame` span the cross-section): the ellipse through
/// the sensors and their axial range, or `None` when the sensors do not go round it.
fn ring_about(
    points: &[Vector3<f64>],
    centroid: &Vector3<f64>,
    frame: &Matrix3<f64>,
) -> Option<(WorkingVolume, f64)> {
    let e1 = frame.column(0).into_owned();
    let e2 = frame.column(1).into_owned();
    let axis = frame.column(2).into_owned();
    // Normal equations of min Σ (u x² + v z² − 1)², u = 1/a², v = 1/b².
    let (mut sxx, mut sxz, mut szz, mut sx, mut sz) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut levels = Vec::with_capacity(points.len());
    for p in points {
        let d = p - centroid;
        let x2 = d.dot(&e1).powi(2);
        let z2 = d.dot(&e2).powi(2);
        sxx += x2 * x2;
        sxz += x2 * z2;
        szz += z2 * z2;
        sx += x2;
        sz += z2;
        let t = d.dot(&axis);
        levels.push(t);
        lo = lo.min(t);
        hi = hi.max(t);
    }
    let det = sxx * szz - sxz * sxz;
    if det.abs() <= 1e-30 {
        return None;
    }
    let u = (sx * szz - sz * sxz) / det;
    let v = (sz * sxx - sx * sxz) / det;
    if !(u > 0.0 && v > 0.0) {
        return None;
    }
    let (a, b) = (1.0 / u.sqrt(), 1.0 / v.sqrt());
    let mut angles = Vec::with_capacity(points.len());
    let mut worst = 0.0f64;
    for p in points {
        let d = p - centroid;
        let (x, z) = (d.dot(&e1) / a, d.dot(&e2) / b);
        let rho = x.hypot(z);
        worst = worst.max((rho - 1.0).abs());
        angles.push(z.atan2(x));
    }
    if worst > RING_RADIUS_TOLERANCE {
        return None;
    }
    angles.sort_by(f64::total_cmp);
    let mut gap = angles[0] + std::f64::consts::TAU - angles[angles.len() - 1];
    for w in angles.windows(2) {
        gap = gap.max(w[1] - w[0]);
    }
    if gap > RING_MAX_GAP_RAD {
        return None;
    }
    // Beyond the outer layers by half the spacing between layers (one layer: half the
    // smaller semi-axis), as far as a layer's sensors reach.
    levels.sort_by(f64::total_cmp);
    // Layers: runs of axial positions without a gap of LAYER_GAP_FRACTION of the smaller
    // semi-axis; the gaps between the layers' means.
    let resolution = LAYER_GAP_FRACTION * a.min(b);
    let mut layers: Vec<Vec<f64>> = Vec::new();
    for t in &levels {
        match layers.last_mut() {
            Some(layer) if t - layer[layer.len() - 1] <= resolution => layer.push(*t),
            _ => layers.push(vec![*t]),
        }
    }
    let means: Vec<f64> = layers
        .iter()
        .map(|l| l.iter().sum::<f64>() / l.len() as f64)
        .collect();
    let mut gaps: Vec<f64> = means.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_by(f64::total_cmp);
    let margin = if gaps.is_empty() {
        0.5 * a.min(b)
    } else {
        0.5 * gaps[gaps.len() / 2]
    };
    let volume = WorkingVolume {
        shape: VolumeShape::Cylinder,
        centre_m: centroid + axis * (0.5 * (lo + hi)),
        world_from_volume: *frame,
        half_extents_m: Vector3::new(a, b, 0.5 * (hi - lo) + margin),
    };
    Some((volume, worst))
}

/// Ring, plane or cloud, by the sensors' principal spreads and whether they go round an axis.
pub fn classify_layout(sensors: &[SensorPlacement]) -> Layout {
    from_layout(sensors, None).1
}

/// The volume the sensors' layout implies, and the layout. `range_m` is how far from a plane
/// (or beyond a cloud) the magnet can be; `None` uses the array's largest span.
pub fn from_layout(sensors: &[SensorPlacement], range_m: Option<f64>) -> (WorkingVolume, Layout) {
    let points: Vec<Vector3<f64>> = sensors.iter().map(|s| s.position_m).collect();
    let (centroid, axes, spreads) = principal_axes(&points);
    if points.len() >= 3 {
        // Try each principal axis as the ring's; the tightest ring wins.
        let mut best: Option<(WorkingVolume, f64)> = None;
        for k in [2usize, 0, 1] {
            let mut axis = axes.column(k).into_owned();
            // Deterministic: the axis' largest component positive (a vertical ring: +y).
            if axis[axis.iamax()] < 0.0 {
                axis = -axis;
            }
            let axis = snap_to_world_axis(&axis);
            let x = snap_to_world_axis(&axes.column((k + 1) % 3).into_owned());
            let frame = frame_with_z(&axis, Some(&x));
            if let Some((v, worst)) = ring_about(&points, &centroid, &frame)
                && best.as_ref().is_none_or(|b| worst < b.1)
            {
                best = Some((v, worst));
            }
        }
        if let Some((v, _)) = best {
            return (v, Layout::Ring);
        }
    }
    // Extent of the sensors along each principal axis.
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for p in &points {
        let q = axes.transpose() * (p - centroid);
        lo = lo.inf(&q);
        hi = hi.sup(&q);
    }
    if !lo.iter().all(|v| v.is_finite()) {
        (lo, hi) = (Vector3::zeros(), Vector3::zeros());
    }
    let span = (hi - lo).norm();
    let range = range_m
        .filter(|r| r.is_finite() && *r > 0.0)
        .unwrap_or(span);
    let planar = spreads[2] <= PLANE_THICKNESS_RATIO * spreads[1];
    if planar {
        let normal = axes.column(2).into_owned();
        let mean_face = sensors
            .iter()
            .filter_map(|s| s.normal)
            .fold(Vector3::zeros(), |a, n| a + n)
            / sensors.len().max(1) as f64;
        let facing = mean_face.dot(&normal);
        let footprint_centre = 0.5 * (lo + hi);
        let lateral = 0.5 * (hi - lo) + Vector3::repeat(0.5 * range);
        let (sign, two_sided) = if facing >= FACING_THRESHOLD {
            (1.0, false)
        } else if facing <= -FACING_THRESHOLD {
            (-1.0, false)
        } else {
            (1.0, true)
        };
        let z = normal * sign;
        let frame = Matrix3::from_columns(&[axes.column(0).into_owned(), axes.column(1) * sign, z]);
        let plane_centre = centroid
            + axes.column(0) * footprint_centre.x
            + axes.column(1) * footprint_centre.y
            + normal * footprint_centre.z;
        let (centre, half_z) = if two_sided {
            (plane_centre, range)
        } else {
            (plane_centre + z * (0.5 * range), 0.5 * range)
        };
        let volume = WorkingVolume {
            shape: VolumeShape::Box,
            centre_m: centre,
            world_from_volume: frame,
            half_extents_m: Vector3::new(lateral.x, lateral.y, half_z),
        };
        return (volume, Layout::Plane);
    }
    let centre = centroid + axes * (0.5 * (lo + hi));
    let volume = WorkingVolume {
        shape: VolumeShape::Box,
        centre_m: centre,
        world_from_volume: axes,
        half_extents_m: 0.5 * (hi - lo) + Vector3::repeat(0.5 * range),
    };
    (volume, Layout::Cloud)
}

/// The poses' bounding box in the sensors' principal frame, grown by a quarter of its largest
/// side (at least half the poses' closest approach to a sensor); `None` without poses or when
/// every pose sits on a sensor.
pub fn from_poses(sensors: &[SensorPlacement], poses_m: &[Vector3<f64>]) -> Option<WorkingVolume> {
    let poses: Vec<Vector3<f64>> = poses_m
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .copied()
        .collect();
    if poses.is_empty() {
        return None;
    }
    let points: Vec<Vector3<f64>> = sensors.iter().map(|s| s.position_m).collect();
    let (_, axes, _) = principal_axes(&points);
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    let mut closest = f64::INFINITY;
    for p in &poses {
        let q = axes.transpose() * p;
        lo = lo.inf(&q);
        hi = hi.sup(&q);
        for s in &points {
            closest = closest.min((s - p).norm());
        }
    }
    let largest = (hi - lo).max();
    let margin = (POSE_MARGIN_FRACTION * largest).max(POSE_MARGIN_DISTANCE_FRACTION * closest);
    if !(margin.is_finite() && margin > 0.0) {
        return None;
    }
    Some(WorkingVolume {
        shape: VolumeShape::Box,
        centre_m: axes * (0.5 * (lo + hi)),
        world_from_volume: axes,
        half_extents_m: 0.5 * (hi - lo) + Vector3::repeat(margin),
    })
}

/// Grid nodes being collected over the levels: each lattice point once.
#[derive(Default)]
struct Nodes {
    /// Lattice indices in units of the finest level's spacing.
    seen: HashSet<[i64; 3]>,
    points: Vec<Vector3<f64>>,
}

/// A lattice of `size` nodes is small enough to build (false for NaN).
pub fn lattice_fits(size: f64) -> bool {
    size.is_finite() && size <= MAX_LATTICE_NODES
}

/// Whole steps of `spacing` in `extent`, robust to rounding (0.2 / 0.04 is 5).
fn steps(extent: f64, spacing: f64) -> f64 {
    (extent.max(0.0) / spacing + 1e-9).floor()
}

impl WorkingVolume {
    /// Checks the numbers: finite, positive half-extents, a rotation. `Err` names the problem.
    pub fn check(&self) -> Result<(), String> {
        if !self
            .centre_m
            .iter()
            .chain(self.half_extents_m.iter())
            .chain(self.world_from_volume.iter())
            .all(|v| v.is_finite())
        {
            return Err("a number is not finite".into());
        }
        if self.half_extents_m.iter().any(|h| *h <= 0.0) {
            return Err("every size must be positive".into());
        }
        let r = self.world_from_volume;
        if (r.transpose() * r - Matrix3::identity()).abs().max() > 1e-6 || r.determinant() < 0.0 {
            return Err("the axes must be orthonormal and right-handed".into());
        }
        Ok(())
    }

    /// The volume's own coordinates of a world point.
    fn local(&self, point_m: &Vector3<f64>) -> Vector3<f64> {
        self.world_from_volume.transpose() * (point_m - self.centre_m)
    }

    /// Inside, with the sides across the axis (x, y) moved in by `lateral_margin_m` (negative:
    /// out); along the axis the volume reaches its ends.
    pub fn contains(&self, point_m: &Vector3<f64>, lateral_margin_m: f64) -> bool {
        let q = self.local(point_m);
        let h = self.half_extents_m;
        let (a, b, c) = (h.x - lateral_margin_m, h.y - lateral_margin_m, h.z);
        if a <= 0.0 || b <= 0.0 {
            return false;
        }
        let eps = 1e-12;
        match self.shape {
            VolumeShape::Box => {
                q.x.abs() <= a + eps && q.y.abs() <= b + eps && q.z.abs() <= c + eps
            }
            VolumeShape::Cylinder => {
                (q.x / a).powi(2) + (q.y / b).powi(2) <= 1.0 + eps && q.z.abs() <= c + eps
            }
            VolumeShape::Ellipsoid => {
                (q.x / a).powi(2) + (q.y / b).powi(2) + (q.z / c).powi(2) <= 1.0 + eps
            }
        }
    }

    /// How far `point_m` is outside (0 inside): the distance to the box around the shape's
    /// extents, scaled for the round shapes by the normalised radius.
    pub fn distance_outside_m(&self, point_m: &Vector3<f64>) -> f64 {
        if self.contains(point_m, 0.0) {
            return 0.0;
        }
        let q = self.local(point_m);
        let h = self.half_extents_m;
        let out = |v: f64, half: f64| (v.abs() - half).max(0.0);
        match self.shape {
            VolumeShape::Box => Vector3::new(out(q.x, h.x), out(q.y, h.y), out(q.z, h.z)).norm(),
            VolumeShape::Cylinder => {
                let rho = ((q.x / h.x).powi(2) + (q.y / h.y).powi(2)).sqrt();
                let radial = (rho - 1.0).max(0.0) * h.x.min(h.y);
                radial.hypot(out(q.z, h.z))
            }
            VolumeShape::Ellipsoid => {
                let rho = ((q.x / h.x).powi(2) + (q.y / h.y).powi(2) + (q.z / h.z).powi(2)).sqrt();
                (rho - 1.0).max(0.0) * h.min()
            }
        }
    }

    /// How far grid nodes keep inside the sides across the axis: the sensor clearance (a
    /// ring's sensors sit on its wall), but at most a quarter of the narrower half-width, so a
    /// small volume keeps its middle.
    pub fn side_margin_m(&self, clearance_m: f64) -> f64 {
        clearance_m.min(0.25 * self.half_extents_m.x.min(self.half_extents_m.y))
    }

    /// The coarse grid spacing for a requested `spacing_m`: no more than a sixth of the
    /// smallest dimension, no less than [`MIN_GRID_SPACING_M`].
    pub fn coarse_spacing_m(&self, spacing_m: f64) -> f64 {
        let smallest = 2.0 * self.half_extents_m.min();
        spacing_m
            .min(smallest / NODES_ACROSS_SMALLEST_DIMENSION)
            .max(MIN_GRID_SPACING_M)
    }

    /// Nodes of the lattice box at `spacing_m` over the whole volume (symmetric about the
    /// centre along each of the volume's axes).
    pub fn lattice_size(&self, spacing_m: f64) -> f64 {
        self.half_extents_m
            .iter()
            .map(|h| 2.0 * steps(*h, spacing_m) + 1.0)
            .product()
    }

    /// The lattice nodes at `spacing_m` (indices along the volume's axes) that keep
    /// `lateral_margin_m` inside it; `keep` filters them by position.
    fn lattice_nodes(
        &self,
        spacing_m: f64,
        index_range: [(i64, i64); 3],
        lateral_margin_m: f64,
        keep: &mut dyn FnMut(&Vector3<f64>) -> bool,
        scale: i64,
        nodes: &mut Nodes,
    ) {
        let [(x0, x1), (y0, y1), (z0, z1)] = index_range;
        for iz in z0..=z1 {
            for ix in x0..=x1 {
                for iy in y0..=y1 {
                    let local = Vector3::new(ix as f64, iy as f64, iz as f64) * spacing_m;
                    let p = self.centre_m + self.world_from_volume * local;
                    // One key per point over all levels: indices in units of the finest step.
                    let key = [ix * scale, iy * scale, iz * scale];
                    if nodes.seen.contains(&key) {
                        continue;
                    }
                    if self.contains(&p, lateral_margin_m) && keep(&p) {
                        nodes.seen.insert(key);
                        nodes.points.push(p);
                    }
                }
            }
        }
    }

    /// The lattice size [`WorkingVolume::grid`] would test for a requested `spacing_m`.
    pub fn grid_lattice_size(&self, spacing_m: f64) -> f64 {
        self.lattice_size(self.coarse_spacing_m(spacing_m))
    }

    /// The cold-start grid for a requested `spacing_m`: a lattice at
    /// [`WorkingVolume::coarse_spacing_m`] over the volume where the nearest sensor is at least
    /// half a spacing away, and lattices of half, a quarter… of it closer in (each where its
    /// spacing is at most twice the distance), all nodes at least `clearance_m` from every
    /// sensor and [`WorkingVolume::side_margin_m`] inside the sides. Empty when the coarse
    /// lattice would exceed [`MAX_LATTICE_NODES`].
    pub fn grid(
        &self,
        spacing_m: f64,
        clearance_m: f64,
        sensors_m: &[Vector3<f64>],
    ) -> Vec<Vector3<f64>> {
        if !(spacing_m.is_finite() && spacing_m > 0.0 && self.check().is_ok()) {
            return Vec::new();
        }
        let coarse = self.coarse_spacing_m(spacing_m);
        if !lattice_fits(self.lattice_size(coarse)) {
            return Vec::new();
        }
        let nearest = |p: &Vector3<f64>| {
            sensors_m
                .iter()
                .map(|s| (s - p).norm())
                .fold(f64::INFINITY, f64::min)
        };
        let mut levels = vec![coarse];
        while levels.len() <= MAX_REFINEMENTS as usize {
            let next = levels[levels.len() - 1] / 2.0;
            if next < MIN_GRID_SPACING_M * (1.0 - 1e-9) {
                break;
            }
            levels.push(next);
        }
        let finest_scale = 1i64 << (levels.len() - 1);
        let mut nodes = Nodes::default();
        let n = self.half_extents_m.map(|h| steps(h, coarse) as i64);
        for (level, &s) in levels.iter().enumerate() {
            let last = level + 1 == levels.len();
            let lower = if last {
                clearance_m
            } else {
                clearance_m.max(s / SPACING_PER_DISTANCE)
            };
            // Band of this level: from `lower` to where the coarser level takes over.
            let upper = if level == 0 {
                f64::INFINITY
            } else {
                levels[level - 1] / SPACING_PER_DISTANCE
            };
            if lower >= upper {
                continue;
            }
            let margin = self.side_margin_m(clearance_m);
            let scale = finest_scale >> level;
            let mut keep = |p: &Vector3<f64>| {
                let d = nearest(p);
                d >= lower && d < upper
            };
            let limit = if level == 0 {
                n
            } else {
                self.half_extents_m.map(|h| steps(h, s) as i64)
            };
            if level == 0 {
                let range = [
                    (-limit.x, limit.x),
                    (-limit.y, limit.y),
                    (-limit.z, limit.z),
                ];
                self.lattice_nodes(s, range, margin, &mut keep, scale, &mut nodes);
                continue;
            }
            // Finer levels only near the sensors: the box of indices within `upper` of each.
            for sensor in sensors_m {
                let q = self.local(sensor);
                let bound = |c: f64, lim: i64| {
                    (
                        (((c - upper) / s).ceil() as i64).max(-lim),
                        (((c + upper) / s).floor() as i64).min(lim),
                    )
                };
                let range = [
                    bound(q.x, limit.x),
                    bound(q.y, limit.y),
                    bound(q.z, limit.z),
                ];
                self.lattice_nodes(s, range, margin, &mut keep, scale, &mut nodes);
            }
        }
        nodes.points
    }

    /// A uniform lattice at `spacing_m` (as given) over the volume: the nodes at least
    /// `clearance_m` from every sensor and [`WorkingVolume::side_margin_m`] inside the sides
    /// (the Cramér–Rao map's points). Empty when it would exceed [`MAX_LATTICE_NODES`].
    pub fn lattice(
        &self,
        spacing_m: f64,
        clearance_m: f64,
        sensors_m: &[Vector3<f64>],
    ) -> Vec<Vector3<f64>> {
        if !(spacing_m.is_finite()
            && spacing_m > 0.0
            && self.check().is_ok()
            && lattice_fits(self.lattice_size(spacing_m)))
        {
            return Vec::new();
        }
        let n = self.half_extents_m.map(|h| steps(h, spacing_m) as i64);
        let clearance2 = clearance_m * clearance_m;
        let mut keep = |p: &Vector3<f64>| {
            sensors_m
                .iter()
                .all(|s| (s - p).norm_squared() >= clearance2)
        };
        let range = [(-n.x, n.x), (-n.y, n.y), (-n.z, n.z)];
        let mut nodes = Nodes::default();
        self.lattice_nodes(
            spacing_m,
            range,
            self.side_margin_m(clearance_m),
            &mut keep,
            1,
            &mut nodes,
        );
        nodes.points
    }

    /// One line for messages: shape, centre, size and axis in millimetres.
    pub fn describe(&self) -> String {
        // `+ 0.0` turns −0 into 0, so a centred volume does not print "-0".
        let r = |x: f64| (x * 1e3).round() + 0.0;
        let mm = |v: &Vector3<f64>| format!("({:.0}, {:.0}, {:.0}) mm", r(v.x), r(v.y), r(v.z));
        let h = self.half_extents_m * 1e3;
        let axis = self.world_from_volume.column(2).into_owned();
        let size = match self.shape {
            VolumeShape::Box => {
                format!("{:.0} × {:.0} × {:.0} mm", 2.0 * h.x, 2.0 * h.y, 2.0 * h.z)
            }
            VolumeShape::Cylinder => format!(
                "semi-axes {:.0} × {:.0} mm, length {:.0} mm",
                h.x,
                h.y,
                2.0 * h.z
            ),
            VolumeShape::Ellipsoid => format!("semi-axes {:.0} × {:.0} × {:.0} mm", h.x, h.y, h.z),
        };
        format!(
            "{} at {}, {size}, axis ({:.2}, {:.2}, {:.2})",
            self.shape.as_str(),
            mm(&self.centre_m),
            axis.x,
            axis.y,
            axis.z
        )
    }

    /// The on-disk form (rig `[volume]`, bundle `[volume]`).
    pub fn to_file(&self) -> VolumeFile {
        let col = |c: usize| {
            let v = self.world_from_volume.column(c);
            Some([v[0], v[1], v[2]])
        };
        VolumeFile {
            shape: Some(self.shape),
            centre_m: Some(self.centre_m.into()),
            half_extents_m: Some(self.half_extents_m.into()),
            axis: col(2),
            x_axis: col(0),
            ..VolumeFile::default()
        }
    }
}

/// The `[volume]` table of a rig or a bundle (SPEC §7.1). A shape needs `centre_m` and its
/// size: `half_extents_m`, or `size_m` (box), `radius_m` + `length_m` (cylinder),
/// `semi_axes_m` (ellipsoid). `axis` is the volume's z (default world z), `x_axis` its x
/// (made perpendicular). `range_m` alone (a rig only) bounds a derived volume.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VolumeFile {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shape: Option<VolumeShape>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub centre_m: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub half_extents_m: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub size_m: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radius_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub length_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub semi_axes_m: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x_axis: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_m: Option<f64>,
}

/// Largest size or distance a `[volume]` may state: beyond it is a typo (the lattice guard
/// would refuse it later with a less helpful message).
pub const MAX_VOLUME_SIZE_M: f64 = 100.0;

impl VolumeFile {
    /// The rig's volume; `Err((key, message))` names the key under `[volume]`.
    pub fn to_rig_volume(&self) -> Result<RigVolume, (String, String)> {
        let err = |key: &str, m: String| Err((format!("volume.{key}"), m));
        let range_m = match self.range_m {
            Some(r) if !(r.is_finite() && r > 0.0 && r <= MAX_VOLUME_SIZE_M) => {
                return err(
                    "range_m",
                    format!(
                        "must be a distance in metres, above 0 and at most {MAX_VOLUME_SIZE_M}, got {r}"
                    ),
                );
            }
            r => r,
        };
        let declared = match self.shape {
            None => {
                for (key, given) in [
                    ("centre_m", self.centre_m.is_some()),
                    ("half_extents_m", self.half_extents_m.is_some()),
                    ("size_m", self.size_m.is_some()),
                    ("radius_m", self.radius_m.is_some()),
                    ("length_m", self.length_m.is_some()),
                    ("semi_axes_m", self.semi_axes_m.is_some()),
                    ("axis", self.axis.is_some()),
                    ("x_axis", self.x_axis.is_some()),
                ] {
                    if given {
                        return err(
                            key,
                            "needs shape = \"box\", \"cylinder\" or \"ellipsoid\"".into(),
                        );
                    }
                }
                None
            }
            Some(shape) => Some(self.declared(shape)?),
        };
        Ok(RigVolume { declared, range_m })
    }

    /// A declared volume of `shape`.
    pub fn declared(&self, shape: VolumeShape) -> Result<WorkingVolume, (String, String)> {
        let err = |key: &str, m: String| Err((format!("volume.{key}"), m));
        let finite3 = |key: &str, v: [f64; 3]| -> Result<Vector3<f64>, (String, String)> {
            if v.iter()
                .all(|x| x.is_finite() && x.abs() <= MAX_VOLUME_SIZE_M)
            {
                Ok(Vector3::from(v))
            } else {
                Err((
                    format!("volume.{key}"),
                    format!(
                        "must be three finite numbers of at most {MAX_VOLUME_SIZE_M} m, got {v:?}"
                    ),
                ))
            }
        };
        let Some(centre) = self.centre_m else {
            return err(
                "centre_m",
                "missing: where the volume's centre is, [x, y, z] metres".into(),
            );
        };
        let centre = finite3("centre_m", centre)?;
        let wrong = |key: &str| -> Result<WorkingVolume, (String, String)> {
            err(
                key,
                format!("does not apply to shape = \"{}\"", shape.as_str()),
            )
        };
        let half = match (shape, self.half_extents_m) {
            (_, Some(h)) => {
                for (key, given) in [
                    ("size_m", self.size_m.is_some()),
                    ("radius_m", self.radius_m.is_some()),
                    ("length_m", self.length_m.is_some()),
                    ("semi_axes_m", self.semi_axes_m.is_some()),
                ] {
                    if given {
                        return err(key, "give either half_extents_m or this, not both".into());
                    }
                }
                finite3("half_extents_m", h)?
            }
            (VolumeShape::Box, None) => {
                if self.radius_m.is_some() {
                    return wrong("radius_m");
                }
                if self.length_m.is_some() {
                    return wrong("length_m");
                }
                if self.semi_axes_m.is_some() {
                    return wrong("semi_axes_m");
                }
                let Some(s) = self.size_m else {
                    return err(
                        "size_m",
                        "missing: the box's sides [x, y, z] in metres".into(),
                    );
                };
                finite3("size_m", s)? * 0.5
            }
            (VolumeShape::Cylinder, None) => {
                if self.size_m.is_some() {
                    return wrong("size_m");
                }
                if self.semi_axes_m.is_some() {
                    return wrong("semi_axes_m");
                }
                let (Some(r), Some(l)) = (self.radius_m, self.length_m) else {
                    let key = if self.radius_m.is_none() {
                        "radius_m"
                    } else {
                        "length_m"
                    };
                    return err(
                        key,
                        "missing: a cylinder needs radius_m and length_m".into(),
                    );
                };
                let v = finite3("radius_m/length_m", [r, r, l])?;
                Vector3::new(v.x, v.y, 0.5 * v.z)
            }
            (VolumeShape::Ellipsoid, None) => {
                if self.size_m.is_some() {
                    return wrong("size_m");
                }
                if self.radius_m.is_some() {
                    return wrong("radius_m");
                }
                if self.length_m.is_some() {
                    return wrong("length_m");
                }
                let Some(s) = self.semi_axes_m else {
                    return err(
                        "semi_axes_m",
                        "missing: the ellipsoid's semi-axes [x, y, z] in metres".into(),
                    );
                };
                finite3("semi_axes_m", s)?
            }
        };
        if half.iter().any(|h| *h <= 0.0) {
            return err(
                "size",
                format!(
                    "every size must be positive, got half-extents {:?} m",
                    half.as_slice()
                ),
            );
        }
        let unit =
            |key: &str, v: Option<[f64; 3]>| -> Result<Option<Vector3<f64>>, (String, String)> {
                match v {
                    None => Ok(None),
                    Some(a) => {
                        let v = Vector3::from(a);
                        let n = v.norm();
                        if v.iter().all(|x| x.is_finite()) && n > 1e-9 && n.is_finite() {
                            Ok(Some(v / n))
                        } else {
                            Err((
                                format!("volume.{key}"),
                                format!("must be a finite non-zero vector, got {a:?}"),
                            ))
                        }
                    }
                }
            };
        let axis = unit("axis", self.axis)?.unwrap_or_else(Vector3::z);
        let x_axis = unit("x_axis", self.x_axis)?;
        if let Some(x) = &x_axis
            && x.cross(&axis).norm() < 1e-3
        {
            return err("x_axis", "is parallel to axis".into());
        }
        let frame = match (x_axis, self.axis) {
            // Neither given: the world's axes.
            (None, None) => Matrix3::identity(),
            (x, _) => frame_with_z(&axis, x.as_ref()),
        };
        Ok(WorkingVolume {
            shape,
            centre_m: centre,
            world_from_volume: frame,
            half_extents_m: half,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_points(nx: usize, nz: usize, pitch: (f64, f64)) -> Vec<SensorPlacement> {
        let mut out = Vec::new();
        for i in 0..nx {
            for j in 0..nz {
                out.push(SensorPlacement {
                    position_m: Vector3::new(i as f64 * pitch.0, 0.0, j as f64 * pitch.1),
                    normal: Some(Vector3::y()),
                });
            }
        }
        out
    }

    #[test]
    fn a_flat_grid_facing_up_gives_a_slab_above_it() {
        let sensors = grid_points(4, 4, (0.006, 0.012));
        let (v, layout) = from_layout(&sensors, Some(0.08));
        assert_eq!(layout, Layout::Plane);
        assert!(v.contains(&Vector3::new(0.009, 0.06, 0.018), 0.0));
        assert!(!v.contains(&Vector3::new(0.009, -0.02, 0.018), 0.0));
        assert!(!v.contains(&Vector3::new(0.009, 0.09, 0.018), 0.0));
        // Facing both ways when the faces do not agree.
        let mut both = sensors.clone();
        for s in &mut both {
            s.normal = None;
        }
        let (v, _) = from_layout(&both, Some(0.08));
        assert!(v.contains(&Vector3::new(0.009, -0.05, 0.018), 0.0));
    }

    #[test]
    fn a_tilted_plane_and_a_cloud_are_told_apart() {
        let r = frame_with_z(&Vector3::new(1.0, 1.0, 0.3), None);
        let tilted: Vec<SensorPlacement> = grid_points(5, 3, (0.02, 0.03))
            .into_iter()
            .map(|s| SensorPlacement {
                position_m: r * s.position_m,
                normal: None,
            })
            .collect();
        assert_eq!(classify_layout(&tilted), Layout::Plane);
        // A filled 3 × 3 × 3 block (its middle sensor rules out a ring).
        let cube: Vec<SensorPlacement> = (0..27)
            .map(|i| SensorPlacement {
                position_m: Vector3::new(
                    (i % 3) as f64 * 0.05,
                    ((i / 3) % 3) as f64 * 0.05,
                    (i / 9) as f64 * 0.05,
                ),
                normal: None,
            })
            .collect();
        let (v, layout) = from_layout(&cube, Some(0.05));
        assert_eq!(layout, Layout::Cloud);
        assert!(v.contains(&Vector3::new(0.05, 0.09, 0.05), 0.0));
    }

    #[test]
    fn poses_give_their_box_grown_and_a_declared_volume_wins() {
        let sensors = grid_points(4, 4, (0.006, 0.012));
        let poses: Vec<Vector3<f64>> = [0.02, 0.04, 0.06]
            .iter()
            .map(|h| Vector3::new(0.009, *h, 0.018))
            .collect();
        let (v, source) = resolve(None, None, &sensors, &poses);
        assert_eq!(source, VolumeSource::Poses);
        // 40 mm of heights grown by 10 mm each way.
        assert!(v.contains(&Vector3::new(0.009, 0.069, 0.018), 0.0));
        assert!(!v.contains(&Vector3::new(0.009, 0.072, 0.018), 0.0));
        let declared = from_layout(&sensors, None).0;
        let rig_volume = RigVolume {
            declared: Some(declared),
            range_m: None,
        };
        assert_eq!(
            resolve(None, Some(&rig_volume), &sensors, &poses),
            (declared, VolumeSource::Rig)
        );
        let (_, source) = resolve(Some(&declared), None, &sensors, &poses);
        assert_eq!(source, VolumeSource::Bundle);
    }

    #[test]
    fn the_grid_is_denser_near_the_sensors() {
        let sensors = grid_points(4, 4, (0.006, 0.012));
        let positions: Vec<Vector3<f64>> = sensors.iter().map(|s| s.position_m).collect();
        let (v, _) = from_layout(&sensors, Some(0.3));
        let grid = v.grid(0.04, 0.01, &positions);
        let nearest = |p: &Vector3<f64>| {
            positions
                .iter()
                .map(|s| (s - p).norm())
                .fold(f64::INFINITY, f64::min)
        };
        let spacing_near = |lo: f64, hi: f64| {
            let near: Vec<&Vector3<f64>> = grid
                .iter()
                .filter(|p| (lo..hi).contains(&nearest(p)))
                .collect();
            let mut best = f64::INFINITY;
            for (i, a) in near.iter().enumerate() {
                for b in &near[i + 1..] {
                    best = best.min((*a - *b).norm());
                }
            }
            best
        };
        let close = spacing_near(0.01, 0.02);
        let far = spacing_near(0.12, 0.3);
        assert!(
            close <= 0.02 + 1e-9 && far >= 0.04 - 1e-9 && close < far,
            "{close} {far}"
        );
        assert!(grid.iter().all(|p| nearest(p) >= 0.01 - 1e-12));
    }

    fn parse(text: &str) -> Result<RigVolume, (String, String)> {
        let file: VolumeFile =
            toml::from_str(text).map_err(|e| ("toml".to_string(), e.to_string()))?;
        file.to_rig_volume()
    }

    #[test]
    fn volume_tables_parse_and_name_their_bad_keys() {
        let v = parse("shape = \"cylinder\"\ncentre_m = [0, 0.1, 0]\nradius_m = 0.2\nlength_m = 0.3\naxis = [0, 1, 0]")
            .unwrap()
            .declared
            .unwrap();
        assert!(v.contains(&Vector3::new(0.19, 0.24, 0.0), 0.0));
        assert!(!v.contains(&Vector3::new(0.0, 0.26, 0.0), 0.0));
        let b = parse("shape = \"box\"\ncentre_m = [0, 0, 0]\nsize_m = [0.2, 0.1, 0.4]")
            .unwrap()
            .declared
            .unwrap();
        assert_eq!(b.half_extents_m, Vector3::new(0.1, 0.05, 0.2));
        assert_eq!(parse("range_m = 0.05").unwrap().range_m, Some(0.05));
        for (text, key) in [
            ("shape = \"box\"\ncentre_m = [0, 0, 0]", "volume.size_m"),
            (
                "shape = \"box\"\ncentre_m = [0, 0, 0]\nsize_m = [0.2, 0, 0.4]",
                "volume.size",
            ),
            (
                "shape = \"cylinder\"\ncentre_m = [0, 0, 0]\nradius_m = 0.1",
                "volume.length_m",
            ),
            (
                "shape = \"ellipsoid\"\ncentre_m = [0, 0, 0]\nsize_m = [1, 1, 1]",
                "volume.size_m",
            ),
            ("centre_m = [0, 0, 0]", "volume.centre_m"),
            ("range_m = -1", "volume.range_m"),
            (
                "shape = \"box\"\ncentre_m = [0, 0, 0]\nsize_m = [1, 1, 1]\naxis = [0, 0, 0]",
                "volume.axis",
            ),
        ] {
            let (k, m) = parse(text).unwrap_err();
            assert_eq!(k, key, "{text}: {m}");
        }
        assert!(parse("shape = \"cone\"").is_err());
        assert!(parse("radius = 1").is_err());
    }
}

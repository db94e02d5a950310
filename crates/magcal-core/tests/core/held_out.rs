//! Held-out evaluation of a simulated session, shared by the calibration tests: the error of
//! each `test` capture's fix against the true pose, in the ideal world frame and in the frame
//! the fixture really realised.

use magcal_core::evaluation::{self, ErrorSummary, EvaluateOptions, PointError};
use magcal_core::model::ArrayModel;
use magcal_core::physics::MagnetPose;
use magcal_core::protocol::StepKind;
use magcal_core::simulator::{SimConfig, SimulatedSession};
use nalgebra::{Matrix3, Vector3};

/// Every held-out capture of `s` located with `model`, each of them converged.
pub fn held_out_points(model: &ArrayModel, s: &SimulatedSession) -> Vec<PointError> {
    let (set, indices) = evaluation::select_captures(&s.captures);
    assert_eq!(set, evaluation::EvaluationSet::HeldOut);
    let e = evaluation::evaluate_model(
        "after",
        model,
        &s.captures,
        &indices,
        &EvaluateOptions::default(),
    )
    .expect("evaluate");
    assert!(e.failures.is_empty(), "{:?}", e.failures);
    assert!(e.points.iter().all(|p| p.fix.converged));
    e.points
}

pub fn print_summary(label: &str, e: &ErrorSummary) {
    println!(
        "{label}: position {:.3?} mm, direction {:.3?} deg (mean angle {:.3}°), {}/{} converged",
        e.mean_abs_position_mm.as_slice(),
        e.mean_abs_direction_deg.as_slice(),
        e.mean_direction_deg,
        e.converged,
        e.points
    );
}

/// The held-out summary in the ideal world frame (the truth's), printed under `label`.
pub fn held_out(label: &str, model: &ArrayModel, s: &SimulatedSession) -> ErrorSummary {
    let e = ErrorSummary::of(&held_out_points(model, s));
    print_summary(label, &e);
    e
}

/// (nominal, true) of every calibration pose.
fn placements(s: &SimulatedSession) -> Vec<(MagnetPose, MagnetPose)> {
    s.captures
        .captures
        .iter()
        .zip(&s.true_poses)
        .filter(|(c, _)| c.kind == StepKind::Pose)
        .map(|(c, t)| (c.pose.expect("pose"), t.expect("placed")))
        .collect()
}

/// The frame the fixture really realised: the similarity (scale, rotation, translation) that
/// best takes where it put the magnet onto where it meant to, weighted by the placement
/// scatter, x ↦ s·R·x + t, directions d ↦ R·d. The fixture's nominal poses are the only
/// definition of the world frame a calibration has, so any fit's frame is this one, off the
/// ideal frame by about σ/√poses in translation (0.1 mm for 1 mm and 99 poses) and
/// proportionally in rotation and scale, whatever the estimator.
pub struct FixtureFrame {
    pub scale: f64,
    pub rotation: Matrix3<f64>,
    pub translation_m: Vector3<f64>,
}

impl FixtureFrame {
    pub fn of(s: &SimulatedSession, config: &SimConfig) -> FixtureFrame {
        let pairs = placements(s);
        let axis = config.magnet_axis();
        let n = pairs.len() as f64;
        let x_mean = pairs
            .iter()
            .map(|(_, t)| t.position_m)
            .sum::<Vector3<f64>>()
            / n;
        let y_mean = pairs
            .iter()
            .map(|(m, _)| m.position_m)
            .sum::<Vector3<f64>>()
            / n;
        let wp = 1.0 / config.placement_sigma_m.powi(2);
        let wa = 1.0 / config.placement_per_component_rad().powi(2);
        let (mut scale, mut rotation) = (1.0, Matrix3::identity());
        // Alternate the rotation (weighted Kabsch over positions and directions) and the scale;
        // the two barely couple at these small errors, so a few rounds settle both.
        for _ in 0..5 {
            let mut h = Matrix3::zeros();
            for (m, t) in &pairs {
                h += scale * wp * (t.position_m - x_mean) * (m.position_m - y_mean).transpose();
                h += wa * t.direction * axis.direction(&m.direction).transpose();
            }
            let svd = h.svd(true, true);
            let (u, v_t) = (svd.u.expect("u"), svd.v_t.expect("v"));
            let d = (v_t.transpose() * u.transpose()).determinant().signum();
            rotation = v_t.transpose()
                * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d))
                * u.transpose();
            let (mut num, mut den) = (0.0, 0.0);
            for (m, t) in &pairs {
                let x = rotation * (t.position_m - x_mean);
                num += x.dot(&(m.position_m - y_mean));
                den += x.norm_squared();
            }
            scale = num / den;
        }
        FixtureFrame {
            scale,
            rotation,
            translation_m: y_mean - scale * rotation * x_mean,
        }
    }

    pub fn apply(&self, pose: &MagnetPose) -> MagnetPose {
        MagnetPose::new(
            self.scale * self.rotation * pose.position_m + self.translation_m,
            self.rotation * pose.direction,
        )
    }

    /// Rotation angle (rad).
    pub fn angle_rad(&self) -> f64 {
        nalgebra::Rotation3::from_matrix_unchecked(self.rotation).angle()
    }
}

/// The held-out errors with the truth carried into the fixture's frame: what the calibration
/// got wrong, without the frame that no measurement on the fixture can see.
pub fn in_fixture_frame(points: &[PointError], frame: &FixtureFrame) -> ErrorSummary {
    let moved: Vec<PointError> = points
        .iter()
        .map(|p| PointError::new(p.capture_index, frame.apply(&p.nominal), p.fix.clone()))
        .collect();
    ErrorSummary::of(&moved)
}

//! Simulate → fit → locate held-out poses: the accuracy figures of SPEC §8, checked on several seeds.

use std::ops::ControlFlow;

use magcal_core::calibration::{self, CalibrationInput, FitOptions, Method};
use magcal_core::localization::{LocateOptions, Locator};
use magcal_core::model::ArrayModel;
use magcal_core::physics::angle_between;
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, simulate_session};

struct Errors {
    position_mm: [f64; 3],
    direction_deg: f64,
}

/// Mean absolute error per axis over the `test` captures, cold start, baseline subtracted.
fn held_out_errors(model: &ArrayModel, captures: &magcal_core::captures::CaptureSet) -> Errors {
    let baseline = captures.baseline_counts().expect("baseline");
    let locator = Locator::new(model, &LocateOptions::default()).expect("locator");
    let mut sum = [0.0; 3];
    let mut angle = 0.0;
    let mut n = 0.0;
    for c in captures
        .captures
        .iter()
        .filter(|c| c.kind == StepKind::Test)
    {
        let truth = c.pose.expect("test rows carry the true pose");
        let signal: Vec<f64> = c
            .mean_counts
            .iter()
            .zip(&baseline)
            .map(|(m, b)| m - b)
            .collect();
        let fix = locator.locate(&signal, None).expect("locate");
        assert!(fix.converged, "no fix at {:?}", truth.position_m);
        for (k, s) in sum.iter_mut().enumerate() {
            *s += (fix.pose.position_m[k] - truth.position_m[k]).abs() * 1e3;
        }
        angle += angle_between(&fix.pose.direction, &truth.direction).to_degrees();
        n += 1.0;
    }
    assert!(n >= 10.0);
    Errors {
        position_mm: sum.map(|s| s / n),
        direction_deg: angle / n,
    }
}

fn run(seed: u64, method: Method) -> (Errors, Errors) {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        seed,
        test_poses: 20,
        frames_per_step: Some(50),
        ..SimConfig::default()
    };
    let session = simulate_session(&rig, &protocol, &config);
    let input = CalibrationInput::from_captures(&rig, &session.captures).expect("input");
    let result = calibration::calibrate(&input, &FitOptions::with_method(method), &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("fit");
    let before = held_out_errors(&ArrayModel::nominal(&rig), &session.captures);
    let after = held_out_errors(&result.array_model(), &session.captures);
    (before, after)
}

#[test]
fn joint_fit_reaches_the_issue_figures_on_held_out_poses() {
    for seed in [1, 2, 3] {
        let (before, after) = run(seed, Method::Joint);
        // Uncalibrated: millimetres, as in the paper's "before" column.
        let before_mean = before.position_mm.iter().sum::<f64>() / 3.0;
        assert!(
            before_mean > 1.5,
            "seed {seed}: before {:?}",
            before.position_mm
        );
        assert!(
            before.direction_deg > 1.0,
            "seed {seed}: before {}",
            before.direction_deg
        );
        for (axis, e) in after.position_mm.iter().enumerate() {
            assert!(
                *e <= 0.3,
                "seed {seed}: axis {axis}: {e:.3} mm after the joint fit"
            );
        }
        assert!(
            after.direction_deg <= 0.3,
            "seed {seed}: {:.3}° after",
            after.direction_deg
        );
    }
}

#[test]
fn paper_method_comes_close_to_the_joint_fit() {
    let (_, joint) = run(4, Method::Joint);
    let (_, paper) = run(4, Method::Paper);
    let mean = |e: &Errors| e.position_mm.iter().sum::<f64>() / 3.0;
    assert!(
        mean(&paper) <= 2.0 * mean(&joint) + 0.1,
        "paper {:.3} mm vs joint {:.3} mm",
        mean(&paper),
        mean(&joint)
    );
    assert!(paper.direction_deg <= 2.0 * joint.direction_deg + 0.1);
}

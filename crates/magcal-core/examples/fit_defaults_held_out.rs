//! Held-out error of the default bundle fit with each estimate the default added turned off
//! in turn: the placement scatter estimated from the poses (off: the fixed 0.5 mm / 0.5°
//! prior), the magnet's axis in its holder (off: taken as aligned), both. On the textbook
//! simulator (the default rig and protocol, `SimConfig::default()`, 60 held-out poses), as the
//! calibration tests build it; the error is each held-out fix against its true pose (ideal
//! world frame), the mean absolute error per axis, averaged over the seeds.
//!
//! `cargo run --release -p magcal-core --example fit_defaults_held_out -- [FIRST LAST] [--faults]`
//! (default seeds 1 to 4).

use std::ops::ControlFlow;

use magcal_core::calibration::{CalibrationInput, FitOptions, Method, calibrate};
use magcal_core::evaluation::{self, ErrorSummary, EvaluateOptions, EvaluationSet};
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, simulate_session};
use nalgebra::Vector3;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let faults = args.iter().any(|a| a == "--faults");
    let numbers: Vec<u64> = args.iter().filter_map(|a| a.parse().ok()).collect();
    let (first, last) = match numbers[..] {
        [a, b, ..] => (a, b),
        _ => (1, 4),
    };
    let variants: [(&str, bool, bool); 4] = [
        ("default (placement and axis estimated)", true, true),
        ("placement estimate off", false, true),
        ("magnet axis estimate off", true, false),
        ("both off", false, false),
    ];
    let rig = Rig::default_rig();
    let mut sums = vec![(Vector3::<f64>::zeros(), Vector3::<f64>::zeros()); variants.len()];
    for seed in first..=last {
        let mut config = SimConfig {
            seed,
            test_poses: 60,
            ..SimConfig::default()
        };
        if faults {
            config = config.with_standard_faults();
        }
        let s = simulate_session(&rig, &Protocol::default_protocol(), &config);
        let input = CalibrationInput::from_captures(&rig, &s.captures)?;
        let (set, indices) = evaluation::select_captures(&s.captures);
        if set != EvaluationSet::HeldOut {
            return Err(format!("seed {seed}: no held-out poses").into());
        }
        for (sum, &(name, placement, axis)) in sums.iter_mut().zip(&variants) {
            let mut options = FitOptions::with_method(Method::Bundle);
            options.bundle.estimate_placement = placement;
            options.bundle.estimate_magnet_axis = axis;
            let result = calibrate(&input, &options, &mut |_| ControlFlow::Continue(()))?;
            let e = evaluation::evaluate_model(
                "after",
                &result.array_model(),
                &s.captures,
                &indices,
                &EvaluateOptions::default(),
            )?;
            let summary = ErrorSummary::of(&e.points);
            println!(
                "seed {seed} {name}: {:.3} / {:.3} / {:.3} mm, {:.3} / {:.3} / {:.3}°, {}/{} converged",
                summary.mean_abs_position_mm.x,
                summary.mean_abs_position_mm.y,
                summary.mean_abs_position_mm.z,
                summary.mean_abs_direction_deg.x,
                summary.mean_abs_direction_deg.y,
                summary.mean_abs_direction_deg.z,
                summary.converged,
                summary.points
            );
            sum.0 += summary.mean_abs_position_mm;
            sum.1 += summary.mean_abs_direction_deg;
        }
    }
    let n = (last - first + 1) as f64;
    println!(
        "mean over seeds {first}–{last}{}:",
        if faults { " (faults)" } else { "" }
    );
    for ((position, direction), (name, _, _)) in sums.iter().zip(&variants) {
        println!(
            "  {name}: {:.3} / {:.3} / {:.3} mm, {:.3} / {:.3} / {:.3}°",
            position.x / n,
            position.y / n,
            position.z / n,
            direction.x / n,
            direction.y / n,
            direction.z / n
        );
    }
    Ok(())
}

//! Offsets estimated with the sensors (SPEC §6.1 "Offsets without a
//! baseline"): a simulated session without its baselines calibrates and localizes as well as
//! with them, each offset within its stated σ of the truth, and per-run backgrounds are
//! recovered. Figures: `cargo test -p magcal-core --test core offsets_estimated -- --nocapture`.

use std::ops::ControlFlow;

use magcal_core::calibration::{
    CalibrationInput, CalibrationResult, EstimateReason, FitOptions, Method, OffsetsMode, calibrate,
};
use magcal_core::captures::CaptureSet;
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, SimulatedSession, simulate_session};
use nalgebra::{Matrix3, Vector3};

use crate::held_out::held_out;

fn session(seed: u64) -> (Rig, SimulatedSession) {
    let rig = Rig::default_rig();
    let config = SimConfig {
        seed,
        test_poses: 60,
        ..SimConfig::default()
    };
    let s = simulate_session(&rig, &Protocol::default_protocol(), &config);
    (rig, s)
}

fn without_baselines(captures: &CaptureSet) -> CaptureSet {
    let mut set = captures.clone();
    set.captures.retain(|c| c.kind != StepKind::Baseline);
    set
}

fn fit(input: &CalibrationInput, method: Method) -> CalibrationResult {
    calibrate(input, &FitOptions::with_method(method), &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("fit")
}

/// (rms of (estimate − truth)/σ over the channels, largest |error| in counts).
fn offset_errors(result: &CalibrationResult, s: &SimulatedSession) -> (f64, f64) {
    let est = result.offsets.as_ref().expect("estimated");
    let (mut z2, mut worst, mut n) = (0.0, 0.0f64, 0usize);
    for (i, t) in s.truth.sensors.iter().enumerate() {
        for a in 0..3 {
            let c = 3 * i + a;
            let e = est.offset_counts[c] - t.offset_counts[a];
            let sd = est.std_counts[c].expect("σ");
            z2 += (e / sd).powi(2);
            worst = worst.max(e.abs());
            n += 1;
        }
    }
    ((z2 / n as f64).sqrt(), worst)
}

#[test]
fn without_baselines_the_offsets_are_estimated_within_their_sigma_and_localize_as_well() {
    let (rig, s) = session(3);
    for method in [Method::Joint, Method::Bundle] {
        let with = CalibrationInput::from_captures(&rig, &s.captures).expect("input");
        let baselines = fit(&with, method);
        assert!(baselines.offsets.is_none());
        let bare = without_baselines(&s.captures);
        let input = CalibrationInput::from_captures_with(&rig, &bare, OffsetsMode::Auto)
            .expect("input without baselines");
        assert_eq!(input.offsets.estimate, Some(EstimateReason::NoBaseline));
        let estimated = fit(&input, method);
        let est = estimated.offsets.as_ref().expect("estimated");
        println!("{method}: {}", est.describe());
        let (z_rms, worst) = offset_errors(&estimated, &s);
        println!(
            "{method}: offsets off the truth by {z_rms:.2} σ rms, {worst:.2} counts at most \
             (median σ {:.2} counts)",
            est.median_std_counts()
        );
        // The stated σ is honest: the errors' spread is about one σ (not 3, not 0.3). The
        // joint fit takes the poses as placed, so the fixture's placement error is a
        // systematic residual its σ (from the residual variance) does not know of: measured
        // 1.4 σ rms there; the bundle, which refines the poses, measured 0.95 σ.
        let honest = if method == Method::Bundle {
            0.6..1.6
        } else {
            0.6..2.0
        };
        assert!(honest.contains(&z_rms), "{method} {z_rms}");
        assert!(est.poorly_determined().is_empty());
        let a = held_out(
            &format!("{method} with baselines"),
            &baselines.array_model(),
            &s,
        );
        let model = estimated.array_model();
        // Localization of the held-out captures (which have no baseline either) uses the
        // model's offsets: the fitted ones.
        let b = held_out(&format!("{method} offsets estimated"), &model, &s);
        assert!(
            b.mean_abs_position_mm.max() <= 1.15 * a.mean_abs_position_mm.max() + 0.01,
            "{b:?} vs {a:?}"
        );
        assert!(
            b.mean_abs_direction_deg.max() <= 1.15 * a.mean_abs_direction_deg.max() + 0.01,
            "{b:?} vs {a:?}"
        );
    }
    // The paper's scheme cannot: refused, saying why.
    let bare = without_baselines(&s.captures);
    let input = CalibrationInput::from_captures_with(&rig, &bare, OffsetsMode::Auto).unwrap();
    let err = calibrate(&input, &FitOptions::with_method(Method::Paper), &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("paper's method") && err.contains("baselines"),
        "{err}"
    );
    // And `Baselines` refuses a set without one, as before.
    assert!(CalibrationInput::from_captures_with(&rig, &bare, OffsetsMode::Baselines).is_err());
}

#[test]
fn a_session_with_baselines_fits_exactly_as_before_unless_asked() {
    let (rig, s) = session(4);
    let old = CalibrationInput::from_captures(&rig, &s.captures).unwrap();
    let auto = CalibrationInput::from_captures_with(&rig, &s.captures, OffsetsMode::Auto).unwrap();
    assert_eq!(old, auto);
    assert_eq!(old.digest_hex(), auto.digest_hex());
    let a = fit(&old, Method::Bundle);
    let b = fit(&auto, Method::Bundle);
    assert_eq!(a, b);
    let asked =
        CalibrationInput::from_captures_with(&rig, &s.captures, OffsetsMode::Estimate).unwrap();
    assert_eq!(asked.offsets.estimate, Some(EstimateReason::Asked));
    assert_ne!(asked.digest_hex(), old.digest_hex());
    let c = fit(&asked, Method::Joint);
    assert!(c.offsets.as_ref().unwrap().describe().contains("as asked"));
}

/// Adds a uniform background `field_t` (world axes) to the poses of `run` through the true
/// gains, and labels every capture's run.
fn with_run_backgrounds(
    s: &SimulatedSession,
    backgrounds_t: &[Vector3<f64>],
) -> (CaptureSet, Vec<Option<String>>) {
    let mut set = without_baselines(&s.captures);
    let mut runs = Vec::new();
    let mut pose = 0usize;
    for c in &mut set.captures {
        // Runs of 11 poses in capture order (a run per point set of one height and
        // orientation); held-out captures belong to the first run.
        let run = if c.kind == StepKind::Pose {
            pose += 1;
            ((pose - 1) / 11) % backgrounds_t.len()
        } else {
            0
        };
        runs.push(Some(format!("r{}", run + 1)));
        for (i, t) in s.truth.sensors.iter().enumerate() {
            let g = Matrix3::from_fn(|r, k| t.gain_counts_per_tesla[r][k]);
            let add = g * backgrounds_t[run];
            for a in 0..3 {
                c.mean_counts[3 * i + a] += add[a];
            }
        }
    }
    (set, runs)
}

#[test]
fn a_uniform_background_per_run_is_recovered() {
    let (rig, s) = session(5);
    let truth = [
        Vector3::zeros(),
        Vector3::new(12e-6, -4e-6, 2e-6),
        Vector3::new(-3e-6, 8e-6, -15e-6),
    ];
    let (set, runs) = with_run_backgrounds(&s, &truth);
    let mut input = CalibrationInput::from_captures_with(&rig, &set, OffsetsMode::Auto).unwrap();
    input.set_runs(&set, &runs).unwrap();
    assert_eq!(input.offsets.run_labels, ["r1", "r2", "r3"]);
    for method in [Method::Joint, Method::Bundle] {
        let result = fit(&input, method);
        let est = result.offsets.as_ref().unwrap();
        for line in est.background_lines() {
            println!("{method}: {line}");
        }
        assert_eq!(est.backgrounds.len(), 3);
        for (b, t) in est.backgrounds.iter().zip(&truth).skip(1) {
            let err = b.field_t - t;
            println!(
                "{method}: run {} background off by {:.4} µT (σ {:.4} µT)",
                b.label,
                err.norm() * 1e6,
                b.std_t.norm() * 1e6
            );
            // Within 4 σ for the bundle; the joint fit's σ leaves out the placement error
            // (see above), so it is held to the size of the error only.
            if method == Method::Bundle {
                for k in 0..3 {
                    assert!(err[k].abs() < 4.0 * b.std_t[k], "{err:?} {:?}", b.std_t);
                }
            }
            assert!(err.norm() < 0.1e-6, "{method} {err:?}");
        }
        let (z_rms, worst) = offset_errors(&result, &s);
        println!("{method}: offsets off the truth by {z_rms:.2} σ rms, {worst:.2} counts at most");
        let honest = if method == Method::Bundle {
            0.5..1.8
        } else {
            0.5..2.5
        };
        assert!(honest.contains(&z_rms), "{method} {z_rms}");
        held_out(
            &format!("{method} per-run backgrounds"),
            &result.array_model(),
            &s,
        );
    }
    // Without the runs, the backgrounds bend the fit: a worse misfit.
    let plain = CalibrationInput::from_captures_with(&rig, &set, OffsetsMode::Auto).unwrap();
    let ignored = fit(&plain, Method::Joint);
    let used = fit(&input, Method::Joint);
    println!(
        "misfit without the runs {:.2} counts rms, with them {:.2}",
        ignored.rms_counts(),
        used.rms_counts()
    );
    assert!(ignored.rms_counts() > 3.0 * used.rms_counts());
}

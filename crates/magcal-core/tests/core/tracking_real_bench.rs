//! Track on a real bench (SPEC §12.3, §12.4): the offsets keep drifting after calibration (the
//! real-bench simulator's warm-up and wander), so with no magnet the signal against the
//! bundle's offsets (the baselines' mean) climbs above the noise. It must still say "no
//! magnet" for as long as no magnet is there (not "not converged" from a fit to the drift),
//! and find the magnet when it is put back.

use std::ops::ControlFlow;

use nalgebra::Vector3;

use magcal_core::acquisition::frame::Frame;
use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::{self, CalibrationInput, FitOptions, Method};
use magcal_core::physics::MagnetPose;
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, VirtualRig, simulate_session};
use magcal_core::tracking::{FixState, LiveTracker, NO_MAGNET_REDUCED_CHI2, ReZeroOptions};

/// Frames per second of the stream (the firmware's).
const RATE_HZ: f64 = 100.0;

/// A real-bench session fitted (joint) into a bundle, the virtual rig it was made on, and the
/// time of its last capture (s on the rig's clock).
fn calibrated(seed: u64) -> (CalibrationBundle, VirtualRig, f64) {
    let rig = Rig::default_rig();
    let config = SimConfig {
        seed,
        test_poses: 0,
        frames_per_step: Some(40),
        ..SimConfig::default().real_bench()
    };
    let session = simulate_session(&rig, &Protocol::default_protocol(), &config);
    let end_s = session
        .captures
        .captures
        .iter()
        .filter_map(|c| c.t_s)
        .fold(0.0, f64::max);
    let input = CalibrationInput::from_captures(&rig, &session.captures).expect("input");
    let result =
        calibration::calibrate(&input, &FitOptions::with_method(Method::Joint), &mut |_| {
            ControlFlow::Continue(())
        })
        .expect("fit");
    let bundle = CalibrationBundle::from_result(&result, &input).expect("bundle");
    (bundle, VirtualRig::new(rig, config), end_s)
}

fn frame(seq: u32, counts: Vec<u16>) -> Frame {
    Frame {
        seq,
        device_time_us: seq.wrapping_mul(10_000),
        counts,
    }
}

/// Streams `seconds` of frames from the rig's clock at `start_s` on, the tracker's clock at
/// `tracker_start_s`; every fix to `check`.
fn stream(
    tracker: &mut LiveTracker,
    vr: &mut VirtualRig,
    start_s: f64,
    tracker_start_s: f64,
    seconds: f64,
    mut check: impl FnMut(f64, &magcal_core::tracking::LiveFix),
) {
    let frames = (seconds * RATE_HZ).round() as u32;
    for k in 0..frames {
        let dt = f64::from(k) / RATE_HZ;
        vr.set_time_s(start_s + dt);
        let fix = tracker
            .locate_frame(&frame(k, vr.frame_counts()), tracker_start_s + dt)
            .expect("locate");
        check(dt, &fix);
    }
}

/// How far the bundle's offsets are from the rig's at `t_s`: the no-magnet statistic of a
/// noise-free frame with no magnet, against the bundle's noise.
fn drift_chi2(bundle: &CalibrationBundle, vr: &mut VirtualRig, t_s: f64) -> f64 {
    let model = bundle.to_array_model();
    let noise = bundle.channel_noise_counts().expect("noise");
    let truth = vr.truth().array_model();
    let drift = vr.truth().offset_drift_counts(t_s);
    let mut chi2 = 0.0;
    let mut n = 0;
    for (c, ((s, t), d)) in model
        .sensors
        .iter()
        .flat_map(|s| s.offset_counts.iter().copied().collect::<Vec<_>>())
        .zip(
            truth
                .sensors
                .iter()
                .flat_map(|s| s.offset_counts.iter().copied().collect::<Vec<_>>()),
        )
        .zip(drift)
        .enumerate()
    {
        if model.is_channel_used(c) {
            chi2 += ((t + d - s) / noise[c]).powi(2);
            n += 1;
        }
    }
    chi2 / n as f64
}

#[test]
fn no_magnet_holds_for_a_minute_of_drifting_offsets_and_the_magnet_is_found_again() {
    let (bundle, mut vr, end_s) = calibrated(3);
    let adc = Rig::default_rig().readout;
    // Tracking starts ten minutes after the last capture: the boards have gone on warming up
    // and the offsets are well off the bundle's, yet far below any magnet in the volume.
    let start_s = end_s + 600.0;
    let at_start = drift_chi2(&bundle, &mut vr, start_s);
    let at_end = drift_chi2(&bundle, &mut vr, start_s + 60.0);
    assert!(
        at_start > 2.0 * NO_MAGNET_REDUCED_CHI2,
        "the drift must put the signal above the noise for this test to mean anything: \
         χ²/n {at_start:.1}"
    );
    for rezero in [
        ReZeroOptions::default(),
        ReZeroOptions {
            follow_no_magnet: true,
            ..ReZeroOptions::default()
        },
    ] {
        let mut tracker = LiveTracker::from_bundle(&bundle, Some(adc)).unwrap();
        tracker.set_rezero(rezero).unwrap();
        let threshold = tracker.no_magnet_threshold();
        assert!(
            threshold > at_end,
            "{rezero:?}: threshold {threshold:.1} over a drift of χ²/n {at_start:.1} … {at_end:.1}"
        );
        vr.set_true_pose(None);
        let mut last_second = Vec::new();
        stream(&mut tracker, &mut vr, start_s, 0.0, 60.0, |t, fix| {
            assert_eq!(
                fix.state,
                FixState::NoMagnet,
                "{rezero:?}, {t:.2} s: χ²/n {:.1} (threshold {:.1})",
                fix.reduced_chi2,
                fix.no_magnet_threshold
            );
            if t >= 59.0 {
                last_second.push(fix.reduced_chi2);
            }
        });
        let last_mean = last_second.iter().sum::<f64>() / last_second.len() as f64;
        if rezero.follow_no_magnet {
            // Following the no-magnet frames took the offsets back to the noise level.
            assert!(last_mean < NO_MAGNET_REDUCED_CHI2, "{last_mean}");
        } else {
            // Nothing moved them: the signal is the drift, above the noise.
            assert!(last_mean > 2.0 * NO_MAGNET_REDUCED_CHI2, "{last_mean}");
        }

        // The magnet put back: located, and near where it is.
        let truth = MagnetPose::new(Vector3::new(0.02, 0.14, -0.03), Vector3::new(0.3, 1.0, 0.2));
        vr.set_true_pose(Some(truth));
        let mut errors_m = Vec::new();
        stream(
            &mut tracker,
            &mut vr,
            start_s + 60.0,
            60.0,
            1.0,
            |t, fix| {
                assert_eq!(
                    fix.state,
                    FixState::Fix,
                    "{rezero:?}, magnet back, {t:.2} s"
                );
                if let Some(f) = &fix.fix {
                    errors_m.push((f.pose.position_m - truth.position_m).norm());
                }
            },
        );
        let mean_error_m = errors_m.iter().sum::<f64>() / errors_m.len() as f64;
        assert!(mean_error_m < 2e-3, "{rezero:?}: {mean_error_m} m");
    }
}

/// A signal the model cannot explain (offsets far off, a pattern no magnet makes) is located,
/// but the grid search is not run on every frame: one cold start per `COLD_RETRY_S` at most,
/// the frames between refined from the last attempt.
#[test]
fn cold_starts_are_bounded_while_nothing_converges() {
    use magcal_core::localization::StartKind;
    use magcal_core::tracking::COLD_RETRY_S;
    let rig = Rig::default_rig();
    let mut vr = VirtualRig::new(rig.clone(), SimConfig::default());
    let model = vr.truth().array_model();
    let mut tracker = LiveTracker::new(&model, Some(rig.readout), Some(vec![1.5; 96])).unwrap();
    // ±60 counts alternating along the array: far above any threshold, and not a dipole.
    let pattern: Vec<f64> = (0..96)
        .map(|c| {
            if (c / 3 + c % 3) % 2 == 0 {
                60.0
            } else {
                -60.0
            }
        })
        .collect();
    vr.set_true_pose(None);
    let (mut cold, mut located, mut not_converged) = (0, 0, 0);
    let seconds = 2.0;
    for k in 0..(seconds * RATE_HZ) as u32 {
        let counts: Vec<u16> = vr
            .frame_counts()
            .iter()
            .zip(&pattern)
            .map(|(&c, &p)| (f64::from(c) + p).round() as u16)
            .collect();
        let fix = tracker
            .locate_frame(&frame(k, counts), f64::from(k) / RATE_HZ)
            .unwrap();
        assert!(
            fix.reduced_chi2 > fix.no_magnet_threshold,
            "frame {k}: the pattern must be above the threshold: {fix:?}"
        );
        if let Some(f) = &fix.fix {
            located += 1;
            if f.start != StartKind::Warm {
                cold += 1;
            }
        }
        if fix.state == FixState::NotConverged {
            not_converged += 1;
        }
    }
    let frames = (seconds * RATE_HZ) as usize;
    assert_eq!(located, frames, "every frame is located");
    assert!(
        not_converged > frames / 2,
        "{not_converged} of {frames} not converged"
    );
    let most = (seconds / COLD_RETRY_S).ceil() as usize + 1;
    assert!(
        (1..=most).contains(&cold),
        "{cold} cold starts in {seconds} s (at most {most})"
    );
}

//! The live tracker: no magnet, fixes near the truth from a calibrated bundle, rails left out,
//! and the bundle's noise per channel weighting the fit.

use std::ops::ControlFlow;

use nalgebra::Vector3;

use magcal_core::acquisition::frame::Frame;
use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::{self, CalibrationInput, FitOptions, Method};
use magcal_core::localization::{LocateOptions, Locator};
use magcal_core::model::ArrayModel;
use magcal_core::physics::MagnetPose;
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, VirtualRig, simulate_session};
use magcal_core::tracking::{FixState, LiveTracker};

use super::localization_common::{noisy_signal, nominal, rng};

/// A simulated session fitted (joint) into a bundle, and the virtual rig it was made on.
fn calibrated(seed: u64) -> (CalibrationBundle, VirtualRig) {
    let rig = Rig::default_rig();
    let config = SimConfig {
        seed,
        test_poses: 0,
        frames_per_step: Some(40),
        ..SimConfig::default()
    };
    let session = simulate_session(&rig, &Protocol::default_protocol(), &config);
    let input = CalibrationInput::from_captures(&rig, &session.captures).expect("input");
    let result =
        calibration::calibrate(&input, &FitOptions::with_method(Method::Joint), &mut |_| {
            ControlFlow::Continue(())
        })
        .expect("fit");
    let bundle = CalibrationBundle::from_result(&result, &input).expect("bundle");
    (bundle, VirtualRig::new(rig, config))
}

fn frame(seq: u32, counts: Vec<u16>) -> Frame {
    Frame {
        seq,
        device_time_us: seq.wrapping_mul(10_000),
        counts,
    }
}

#[test]
fn a_bundle_tracks_the_virtual_rig_and_says_when_the_magnet_is_gone() {
    let (bundle, mut vr) = calibrated(11);
    // The baselines' spread is in the bundle, about the simulator's ADC noise.
    let noise = bundle
        .channel_noise_counts()
        .expect("noise from the baselines");
    assert_eq!(noise.len(), 96);
    assert!(noise.iter().all(|n| (0.3..5.0).contains(n)), "{noise:?}");
    // … and survives a round trip through the file.
    let back = CalibrationBundle::from_toml_str(&bundle.to_toml_string(), "b").unwrap();
    assert_eq!(back.channel_noise_counts(), Some(noise));
    assert!(back.readout.is_some());

    let adc = Rig::default_rig().readout;
    let mut tracker = LiveTracker::from_bundle(&bundle, Some(adc)).unwrap();
    vr.set_true_pose(None);
    for seq in 0..20 {
        let fix = tracker
            .locate_frame(&frame(seq, vr.frame_counts()), seq as f64 * 0.01)
            .unwrap();
        assert_eq!(fix.state, FixState::NoMagnet, "frame {seq}: {fix:?}");
        assert!(fix.fix.is_none() && !fix.converged());
        assert!(fix.to_json_line().contains("\"position_m\":null"));
    }

    let truth = MagnetPose::new(Vector3::new(0.03, 0.15, -0.02), Vector3::new(1.0, 0.5, 0.0));
    vr.set_true_pose(Some(truth));
    for seq in 20..60 {
        let fix = tracker
            .locate_frame(&frame(seq, vr.frame_counts()), seq as f64 * 0.01)
            .unwrap();
        assert_eq!(fix.state, FixState::Fix, "frame {seq}: {fix:?}");
        let f = fix.fix.as_ref().unwrap();
        let error_m = (f.pose.position_m - truth.position_m).norm();
        assert!(error_m < 2e-3, "frame {seq}: {error_m} m off");
        assert!(
            f.sigma_position_m
                .iter()
                .all(|s| s.is_finite() && *s < 2e-3)
        );
        let json: serde_json::Value = serde_json::from_str(&fix.to_json_line()).unwrap();
        assert_eq!(json["state"], "fix");
        assert_eq!(json["seq"], seq);
        assert_eq!(json["converged"], true);
    }

    // Removed again: no magnet at once, not a fix metres away.
    vr.set_true_pose(None);
    let fix = tracker
        .locate_frame(&frame(60, vr.frame_counts()), 0.6)
        .unwrap();
    assert_eq!(fix.state, FixState::NoMagnet);
}

#[test]
fn readings_at_a_rail_are_left_out_of_the_fix_and_the_no_magnet_test() {
    let rig = Rig::default_rig();
    let model = nominal();
    let mut tracker = LiveTracker::new(&model, Some(rig.readout), None).unwrap();
    let pose = MagnetPose::new(Vector3::new(0.03, 0.12, -0.02), Vector3::x());
    let mut counts: Vec<u16> = model
        .predict_raw_counts(Some(&pose))
        .iter()
        .map(|&c| c.round().clamp(0.0, rig.readout.max_counts()) as u16)
        .collect();
    counts[18..21].fill(u16::MAX);
    let fix = tracker.locate_frame(&frame(1, counts), 0.0).unwrap();
    assert_eq!(fix.clipped_channels, [18, 19, 20]);
    let f = fix.fix.unwrap();
    assert_eq!(f.channels_used, 93);
    assert!((f.pose.position_m - pose.position_m).norm() < 1e-4, "{f:?}");

    // A stuck sensor at the rail without a magnet is not a magnet.
    let mut counts: Vec<u16> = model
        .predict_raw_counts(None)
        .iter()
        .map(|&c| c.round() as u16)
        .collect();
    counts[30..33].fill(0);
    let fix = tracker.locate_frame(&frame(2, counts), 0.01).unwrap();
    assert_eq!(fix.state, FixState::NoMagnet, "{fix:?}");
    assert_eq!(fix.clipped_channels, [30, 31, 32]);
}

#[test]
fn the_noise_per_channel_weights_the_fit() {
    // Sensor 4 reads 150 counts off on every axis (a noisy sensor's bad frame): declared as
    // noisy, it barely moves the fix; weighted like the others, it pulls it.
    let model = nominal();
    let mut noise = vec![1.5; 96];
    noise[9..12].fill(150.0);
    let unweighted = Locator::new(&model, &LocateOptions::default()).unwrap();
    let weighted =
        Locator::with_channel_noise(&model, &LocateOptions::default(), Some(&noise)).unwrap();
    let mut r = rng(5);
    let (mut err_weighted, mut err_unweighted) = (0.0, 0.0);
    for i in 0..8 {
        let pose = MagnetPose::new(
            Vector3::new(-0.06 + 0.02 * i as f64, 0.08 + 0.02 * i as f64, 0.03),
            Vector3::new(0.3, 1.0, -0.2),
        );
        let mut signal = noisy_signal(&model, &pose, 1.5, &mut r);
        for s in &mut signal[9..12] {
            *s += 150.0;
        }
        let w = weighted.locate(&signal, None).unwrap();
        let u = unweighted.locate(&signal, None).unwrap();
        assert!(w.converged, "{w:?}");
        err_weighted += (w.pose.position_m - pose.position_m).norm() / 8.0;
        err_unweighted += (u.pose.position_m - pose.position_m).norm() / 8.0;
        // The uncertainty uses the reference noise, the RMS of the declared ones.
        let reference = (noise.iter().map(|n| n * n).sum::<f64>() / 96.0).sqrt();
        assert!((w.noise_counts - reference).abs() < 1e-9);
    }
    assert!(
        err_weighted < 0.3 * err_unweighted && err_weighted < 5e-4,
        "weighted {err_weighted} m, unweighted {err_unweighted} m"
    );
}

#[test]
fn old_bundles_without_noise_or_readout_still_load_and_track() {
    let (bundle, mut vr) = calibrated(12);
    // A bundle as written before noise_counts, the readout range and moment_source existed.
    let mut table: toml::Table = toml::from_str(&bundle.to_toml_string()).unwrap();
    for key in ["adc_max_counts", "rail_margin_counts", "moment_source"] {
        assert!(table.remove(key).is_some(), "{key}");
    }
    for sensor in table["sensors"].as_array_mut().unwrap() {
        assert!(
            sensor
                .as_table_mut()
                .unwrap()
                .remove("noise_counts")
                .is_some()
        );
    }
    let old = toml::to_string(&table).unwrap();
    let old = CalibrationBundle::from_toml_str(&old, "old.toml").unwrap();
    assert_eq!(old.channel_noise_counts(), None);
    assert_eq!(old.readout, None);
    assert_eq!(old.moment_source, "rig");
    let mut tracker = LiveTracker::from_bundle(&old, None).unwrap();
    let truth = MagnetPose::new(Vector3::new(-0.05, 0.2, 0.04), Vector3::z());
    vr.set_true_pose(Some(truth));
    let fix = tracker
        .locate_frame(&frame(0, vr.frame_counts()), 0.0)
        .unwrap();
    assert_eq!(fix.state, FixState::Fix);
    let error_m = (fix.fix.unwrap().pose.position_m - truth.position_m).norm();
    assert!(error_m < 2e-3, "{error_m}");
}

#[test]
fn a_frame_of_another_array_is_an_error_naming_the_frame() {
    let model: ArrayModel = nominal();
    let mut tracker = LiveTracker::new(&model, None, None).unwrap();
    let err = tracker
        .locate_frame(&frame(7, vec![35000; 30]), 0.0)
        .unwrap_err()
        .to_string();
    assert!(err.contains("frame 7"), "{err}");
}

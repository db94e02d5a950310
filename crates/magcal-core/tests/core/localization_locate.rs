//! Localization on synthetic data from `ArrayModel` plus seeded noise.

use super::localization_common::*;
use magcal_core::localization::*;
use magcal_core::physics::{MagnetPose, angle_between};
use nalgebra::Vector3;
use rand_distr::{Distribution, Normal};

const NOISE: f64 = 1.5;

fn position_error_m(fix: &Fix, truth: &MagnetPose) -> f64 {
    (fix.pose.position_m - truth.position_m).norm()
}

/// The fix lies within 5 reported σ of the truth on every axis and in direction, and the
/// reported σ is small: the global minimum was found, not a nearby local one.
fn assert_found(fix: &Fix, truth: &MagnetPose) {
    assert!(fix.converged, "{truth:?} → {fix:?}");
    let error = fix.pose.position_m - truth.position_m;
    for k in 0..3 {
        assert!(
            error[k].abs() < 5.0 * fix.sigma_position_m[k] && fix.sigma_position_m[k] < 2e-4,
            "{truth:?}: axis {k} error {:.3} mm, σ {:.3} mm",
            error[k] * 1e3,
            fix.sigma_position_m[k] * 1e3
        );
    }
    let angle = angle_between(&fix.pose.direction, &truth.direction);
    assert!(
        angle < 5.0 * fix.sigma_direction_rad && fix.sigma_direction_rad < 0.005,
        "{truth:?}: {angle} rad, {fix:?}"
    );
}

#[test]
fn working_volume_of_default_rig_matches_the_frame() {
    // The elliptic cylinder through the ring of sensors, 4 cm (half a layer spacing) beyond
    // the outer layers: 0.22 × 0.17 m, y ∈ [0, 0.32] m.
    let v = nominal().working_volume();
    let inside = |x: f64, y: f64, z: f64| v.contains(&nalgebra::Vector3::new(x, y, z), 0.0);
    assert!(
        inside(0.2199, 0.16, 0.0) && !inside(0.2201, 0.16, 0.0),
        "{}",
        v.describe()
    );
    assert!(
        inside(0.0, 0.16, 0.1699) && !inside(0.0, 0.16, 0.1701),
        "{}",
        v.describe()
    );
    assert!(
        inside(0.0, 0.0001, 0.0) && !inside(0.0, -0.0001, 0.0),
        "{}",
        v.describe()
    );
    assert!(
        inside(0.0, 0.3199, 0.0) && !inside(0.0, 0.3201, 0.0),
        "{}",
        v.describe()
    );
    let locator = Locator::new(&nominal(), &LocateOptions::default()).unwrap();
    assert!(locator.grid_len() > 100, "{}", locator.grid_len());
}

#[test]
fn cold_start_finds_random_poses_in_the_working_volume() {
    let model = perturbed(11);
    let locator = Locator::new(&model, &LocateOptions::default()).unwrap();
    let mut rng = rng(12);
    let n = 300;
    let mut abs_error_mm = Vector3::zeros();
    let mut direction_error_deg = 0.0;
    let mut noise_estimate = 0.0;
    for _ in 0..n {
        let truth = random_pose(&mut rng);
        let signal = noisy_signal(&model, &truth, NOISE, &mut rng);
        let fix = locator.locate(&signal, None).unwrap();
        assert_eq!(fix.start, StartKind::Cold);
        assert_found(&fix, &truth);
        abs_error_mm += (fix.pose.position_m - truth.position_m).abs() * 1e3;
        direction_error_deg += angle_between(&fix.pose.direction, &truth.direction).to_degrees();
        noise_estimate += fix.noise_counts;
    }
    // The residual is the noise (91 degrees of freedom), so the mean estimated σ is close to it.
    noise_estimate /= n as f64;
    assert!(
        (noise_estimate / NOISE - 1.0).abs() < 0.03,
        "{noise_estimate}"
    );
    abs_error_mm /= n as f64;
    direction_error_deg /= n as f64;
    assert!(
        abs_error_mm.max() < 0.1,
        "mean absolute error {abs_error_mm:?} mm"
    );
    assert!(direction_error_deg < 0.1, "{direction_error_deg}°");
}

#[test]
fn warm_start_converges_from_a_nearby_guess_and_tracks_a_moving_magnet() {
    let model = perturbed(21);
    let locator = Locator::new(&model, &LocateOptions::default()).unwrap();
    let mut rng = rng(22);
    for _ in 0..50 {
        let truth = random_pose(&mut rng);
        let guess = MagnetPose::new(
            truth.position_m + Vector3::new(0.01, -0.008, 0.006),
            truth.direction + 0.15 * random_direction(&mut rng),
        );
        let signal = noisy_signal(&model, &truth, NOISE, &mut rng);
        let fix = locator.locate(&signal, Some(&guess)).unwrap();
        assert_eq!(fix.start, StartKind::Warm);
        assert_found(&fix, &truth);
    }
    // A magnet moving 2 mm per frame, each fix started from the previous one.
    let mut previous: Option<Fix> = None;
    for step in 0..100 {
        let t = step as f64 * 0.02;
        let truth = MagnetPose::new(
            Vector3::new(0.1 * t.cos(), 0.05 + 0.1 * t, 0.08 * t.sin()),
            Vector3::new(t.cos(), 0.3, t.sin()),
        );
        let signal = noisy_signal(&model, &truth, NOISE, &mut rng);
        let fix = locator
            .locate(&signal, previous.as_ref().map(|f| &f.pose))
            .unwrap();
        if step > 0 {
            assert_eq!(fix.start, StartKind::Warm);
        }
        assert_found(&fix, &truth);
        previous = Some(fix);
    }
}

#[test]
fn a_bad_warm_guess_falls_back_to_a_cold_start() {
    let model = nominal();
    let locator = Locator::new(&model, &LocateOptions::default()).unwrap();
    let truth = MagnetPose::new(Vector3::new(0.05, 0.2, -0.04), Vector3::new(0.0, 0.0, 1.0));
    let signal = model.predict_signal_counts(&truth);
    // Opposite side of the array, opposite direction.
    let guess = MagnetPose::new(Vector3::new(-0.15, 0.02, 0.1), Vector3::new(0.0, 0.0, -1.0));
    let fix = locator.locate(&signal, Some(&guess)).unwrap();
    assert!(fix.converged, "{fix:?}");
    assert!(position_error_m(&fix, &truth) < 1e-7, "{fix:?}");
    let no_fallback = Locator::new(
        &model,
        &LocateOptions {
            fallback_to_cold: false,
            ..Default::default()
        },
    )
    .unwrap();
    let fix = no_fallback.locate(&signal, Some(&guess)).unwrap();
    assert_eq!(fix.start, StartKind::Warm);
}

#[test]
fn directions_at_and_near_the_poles_are_found() {
    let model = perturbed(31);
    let locator = Locator::new(&model, &LocateOptions::default()).unwrap();
    let mut rng = rng(32);
    let tiny = 1e-9;
    let directions = [
        Vector3::x(),
        -Vector3::x(),
        Vector3::y(),
        -Vector3::y(),
        Vector3::z(),
        -Vector3::z(),
        Vector3::new(tiny, 1.0, 0.0),
        Vector3::new(0.0, -1.0, tiny),
    ];
    for d in directions {
        let truth = MagnetPose::new(Vector3::new(0.03, 0.16, -0.02), d);
        let signal = noisy_signal(&model, &truth, NOISE, &mut rng);
        for guess in [
            None,
            Some(MagnetPose::new(
                truth.position_m + Vector3::repeat(0.005),
                d,
            )),
        ] {
            let fix = locator.locate(&signal, guess.as_ref()).unwrap();
            assert_found(&fix, &truth);
            assert!((fix.pose.direction.norm() - 1.0).abs() < 1e-12);
        }
    }
}

#[test]
fn excluded_channels_are_ignored() {
    let mut model = perturbed(41);
    model.excluded_channels = vec![0, 5, 40, 41, 42, 95];
    let locator = Locator::new(&model, &LocateOptions::default()).unwrap();
    let mut rng = rng(42);
    for _ in 0..20 {
        let truth = random_pose(&mut rng);
        let mut signal = noisy_signal(&model, &truth, NOISE, &mut rng);
        for &c in &model.excluded_channels {
            signal[c] = if c % 2 == 0 { f64::NAN } else { 1e6 };
        }
        let fix = locator.locate(&signal, None).unwrap();
        assert_eq!(fix.channels_used, 90);
        assert_found(&fix, &truth);
    }
    // Too few sensors left.
    model.excluded_channels = (0..3 * 28).collect();
    assert_eq!(
        Locator::new(&model, &LocateOptions::default()).unwrap_err(),
        LocateError::TooFewSensors {
            used: 4,
            required: 5
        }
    );
    model.excluded_channels = vec![96];
    assert!(matches!(
        Locator::new(&model, &LocateOptions::default()),
        Err(LocateError::InvalidModel(_))
    ));
}

/// Readings at an ADC rail are left out of the fix: a sensor clipped by a magnet nearby would
/// otherwise pull the fix by millimetres.
#[test]
fn clipped_readings_are_left_out_of_raw_fixes() {
    let model = perturbed(47);
    let adc = magcal_core::rig::Rig::default_rig().readout;
    let offsets: Vec<f64> = model
        .sensors
        .iter()
        .flat_map(|s| s.offset_counts.iter().copied())
        .collect();
    let mut aware = RawLocator::new(&model, &LocateOptions::default(), Some(adc)).unwrap();
    let mut blind = RawLocator::new(&model, &LocateOptions::default(), None).unwrap();
    let mut rng = rng(48);
    let (mut aware_mm, mut blind_mm) = (0.0f64, 0.0f64);
    for round in 0..10 {
        let truth = random_pose(&mut rng);
        let signal = noisy_signal(&model, &truth, NOISE, &mut rng);
        let mut raw: Vec<f64> = signal.iter().zip(&offsets).map(|(s, o)| s + o).collect();
        // The sensor nearest the magnet saturates on two axes: one at each rail.
        let nearest = (0..model.sensors.len())
            .min_by(|&a, &b| {
                let d = |i: usize| (model.sensors[i].position_m - truth.position_m).norm();
                d(a).total_cmp(&d(b))
            })
            .unwrap();
        raw[3 * nearest] = adc.max_counts();
        raw[3 * nearest + 2] = 0.0;
        let fix = aware.locate(&raw, &offsets, None).unwrap();
        assert_eq!(
            fix.clipped_channels,
            vec![3 * nearest, 3 * nearest + 2],
            "round {round}"
        );
        assert_eq!(fix.fix.channels_used, 94);
        assert_found(&fix.fix, &truth);
        // The same clipped set again (the locator built for it is kept) gives the same fix.
        assert_eq!(aware.locate(&raw, &offsets, None).unwrap(), fix);
        aware_mm = aware_mm.max(position_error_m(&fix.fix, &truth) * 1e3);
        let plain = blind.locate(&raw, &offsets, None).unwrap();
        assert!(plain.clipped_channels.is_empty());
        blind_mm = blind_mm.max(position_error_m(&plain.fix, &truth) * 1e3);
        // Without clipping both agree with the plain locator.
        let clean: Vec<f64> = signal.iter().zip(&offsets).map(|(s, o)| s + o).collect();
        let a = aware.locate(&clean, &offsets, None).unwrap();
        assert!(a.clipped_channels.is_empty());
        assert_eq!(
            a.fix,
            aware
                .locator()
                .locate(&signal_of(&clean, &offsets), None)
                .unwrap()
        );
    }
    assert!(
        blind_mm > 10.0 * aware_mm,
        "worst error: {blind_mm:.3} mm fitting the clipped readings, {aware_mm:.3} mm without"
    );
    let err = aware.locate(&offsets[..90], &offsets, None).unwrap_err();
    assert!(
        matches!(
            err,
            LocateError::WrongLength {
                expected: 96,
                got: 90
            }
        ),
        "{err}"
    );
    // Clipped everywhere: too few sensors left, an error rather than a wild fix.
    let saturated = vec![adc.max_counts(); 96];
    assert!(matches!(
        aware.locate(&saturated, &offsets, None),
        Err(LocateError::TooFewSensors { .. })
    ));
}

fn signal_of(raw: &[f64], offsets: &[f64]) -> Vec<f64> {
    raw.iter().zip(offsets).map(|(r, o)| r - o).collect()
}

#[test]
fn garbage_does_not_converge_and_bad_input_is_an_error() {
    let model = nominal();
    let locator = Locator::new(&model, &LocateOptions::default()).unwrap();
    let mut rng = rng(51);
    let normal = Normal::new(0.0, 500.0).unwrap();
    for _ in 0..10 {
        let garbage: Vec<f64> = (0..96).map(|_| normal.sample(&mut rng)).collect();
        let fix = locator.locate(&garbage, None).unwrap();
        assert!(!fix.converged, "{fix:?}");
        assert!(fix.relative_residual() > 0.5);
    }
    // The magnet removed: nothing but noise, or nothing at all.
    let noise: Vec<f64> = noisy_signal(
        &model,
        &MagnetPose::new(Vector3::repeat(50.0), Vector3::y()),
        NOISE,
        &mut rng,
    );
    assert!(!locator.locate(&noise, None).unwrap().converged);
    let zeros = vec![0.0; 96];
    let fix = locator.locate(&zeros, None).unwrap();
    assert!(!fix.converged);
    let guess = MagnetPose::new(Vector3::new(0.0, 0.1, 0.0), Vector3::x());
    assert!(!locator.locate(&zeros, Some(&guess)).unwrap().converged);
    // Huge values.
    assert!(!locator.locate(&vec![1e300; 96], None).unwrap().converged);

    let mut signal = model.predict_signal_counts(&guess);
    assert_eq!(
        locator.locate(&signal[..95], None).unwrap_err(),
        LocateError::WrongLength {
            expected: 96,
            got: 95
        }
    );
    signal[7] = f64::INFINITY;
    let err = locator.locate(&signal, None).unwrap_err();
    assert!(err.to_string().contains("s03_y"), "{err}");
    signal[7] = 0.0;
    let bad_guess = MagnetPose {
        position_m: Vector3::new(f64::NAN, 0.0, 0.0),
        direction: Vector3::y(),
    };
    assert!(matches!(
        locator.locate(&signal, Some(&bad_guess)),
        Err(LocateError::InvalidGuess(_))
    ));
    let zero_direction = MagnetPose {
        position_m: Vector3::zeros(),
        direction: Vector3::zeros(),
    };
    assert!(matches!(
        locator.locate(&signal, Some(&zero_direction)),
        Err(LocateError::InvalidGuess(_))
    ));
    // A guess sitting on a sensor gives infinite field, not a panic.
    let on_sensor = MagnetPose::new(model.sensors[3].position_m, Vector3::y());
    let fix = locator.locate(&signal, Some(&on_sensor)).unwrap();
    assert!(fix.converged, "fallback should recover: {fix:?}");
}

#[test]
fn a_volume_without_usable_nodes_is_one_line_naming_the_rig_and_the_keys() {
    let options = LocateOptions {
        sensor_clearance_m: 1.0,
        ..Default::default()
    };
    let err = Locator::new(&nominal(), &options)
        .unwrap_err()
        .for_rig("bench-7");
    assert!(matches!(err, LocateError::EmptyVolume { .. }), "{err:?}");
    let text = err.to_string();
    assert!(
        !text.contains('\n') && !text.contains("WorkingVolume") && !text.contains('{'),
        "{text}"
    );
    assert!(
        text.contains("rig bench-7") && text.contains("[volume]") && text.contains("1000 mm"),
        "{text}"
    );
}

#[test]
fn invalid_models_and_options_are_rejected() {
    let mut model = nominal();
    model.sensors[4].position_m.y = f64::NAN;
    let err = Locator::new(&model, &LocateOptions::default()).unwrap_err();
    assert!(err.to_string().contains("sensor 5"), "{err}");
    let mut model = nominal();
    model.moment_am2 = 0.0;
    assert!(matches!(
        Locator::new(&model, &LocateOptions::default()),
        Err(LocateError::InvalidModel(_))
    ));
    let model = nominal();
    for options in [
        LocateOptions {
            grid_spacing_m: 0.0,
            ..Default::default()
        },
        LocateOptions {
            grid_spacing_m: f64::NAN,
            ..Default::default()
        },
        LocateOptions {
            cold_candidates: 0,
            ..Default::default()
        },
        LocateOptions {
            noise_counts: Some(-1.0),
            ..Default::default()
        },
        LocateOptions {
            max_relative_residual: 0.0,
            ..Default::default()
        },
    ] {
        assert!(
            matches!(
                Locator::new(&model, &options),
                Err(LocateError::InvalidOptions(_))
            ),
            "{options:?}"
        );
    }
    assert!(
        cramer_rao(
            &model,
            &MagnetPose::new(Vector3::zeros(), Vector3::y()),
            0.0
        )
        .is_err()
    );
}

/// The reported σ and the Cramér–Rao bound match the scatter of repeated fixes.
#[test]
fn fisher_sigma_matches_monte_carlo_scatter() {
    let model = perturbed(61);
    let known_noise = Locator::new(
        &model,
        &LocateOptions {
            noise_counts: Some(NOISE),
            ..Default::default()
        },
    )
    .unwrap();
    let estimated_noise = Locator::new(&model, &LocateOptions::default()).unwrap();
    let mut rng = rng(62);
    for truth in [
        MagnetPose::new(Vector3::new(0.02, 0.15, 0.01), Vector3::new(0.3, 0.5, -0.8)),
        MagnetPose::new(Vector3::new(-0.12, 0.28, 0.05), Vector3::new(0.0, 1.0, 0.0)),
    ] {
        let (crb_position, crb_direction) = cramer_rao(&model, &truth, NOISE).unwrap();
        let n = 400;
        let mut sum2 = Vector3::zeros();
        let mut angle2 = 0.0;
        let mut reported = Vector3::zeros();
        let mut reported_direction = 0.0;
        for _ in 0..n {
            let signal = noisy_signal(&model, &truth, NOISE, &mut rng);
            let fix = known_noise.locate(&signal, Some(&truth)).unwrap();
            let d = fix.pose.position_m - truth.position_m;
            sum2 += d.component_mul(&d);
            angle2 += angle_between(&fix.pose.direction, &truth.direction).powi(2);
            let estimated = estimated_noise.locate(&signal, Some(&truth)).unwrap();
            reported += estimated.sigma_position_m;
            reported_direction += estimated.sigma_direction_rad;
            assert!((fix.sigma_position_m - crb_position).norm() < 0.05 * crb_position.norm());
        }
        let scatter = (sum2 / n as f64).map(f64::sqrt);
        let angle_scatter = (angle2 / n as f64).sqrt();
        reported /= n as f64;
        reported_direction /= n as f64;
        println!(
            "scatter/CRB {:?}, reported/CRB {:?}, direction scatter/CRB {:.3}, reported/CRB {:.3}",
            scatter.component_div(&crb_position).as_slice(),
            reported.component_div(&crb_position).as_slice(),
            angle_scatter / crb_direction,
            reported_direction / crb_direction
        );
        for k in 0..3 {
            let ratio = scatter[k] / crb_position[k];
            assert!(
                (ratio - 1.0).abs() < 0.15,
                "axis {k}: scatter {} vs CRB {}",
                scatter[k],
                crb_position[k]
            );
            let ratio = reported[k] / crb_position[k];
            assert!(
                (ratio - 1.0).abs() < 0.15,
                "axis {k}: reported {} vs CRB {}",
                reported[k],
                crb_position[k]
            );
        }
        assert!(
            (angle_scatter / crb_direction - 1.0).abs() < 0.15,
            "{angle_scatter} vs {crb_direction}"
        );
        assert!((reported_direction / crb_direction - 1.0).abs() < 0.15);
    }
}

#[test]
fn free_function_matches_locator() {
    let model = perturbed(71);
    let truth = MagnetPose::new(
        Vector3::new(-0.04, 0.09, 0.07),
        Vector3::new(1.0, -1.0, 0.2),
    );
    let signal = model.predict_signal_counts(&truth);
    let fix = locate(&model, &signal, None, &LocateOptions::default()).unwrap();
    let again = Locator::new(&model, &LocateOptions::default())
        .unwrap()
        .locate(&signal, None)
        .unwrap();
    assert_eq!(fix, again);
    assert!(position_error_m(&fix, &truth) < 1e-9);
    assert!(fix.iterations > 0);
}

#[test]
fn oversized_working_volumes_are_rejected() {
    let huge = WorkingVolume {
        shape: magcal_core::volume::VolumeShape::Cylinder,
        centre_m: nalgebra::Vector3::new(0.0, 0.5, 0.0),
        world_from_volume: nalgebra::Matrix3::identity(),
        half_extents_m: nalgebra::Vector3::new(1e6, 1e6, 0.5),
    };
    let options = LocateOptions {
        working_volume: Some(huge),
        ..Default::default()
    };
    let err = Locator::new(&nominal(), &options).unwrap_err();
    assert!(err.to_string().contains("lattice nodes"), "{err}");
    assert!(huge.grid(0.04, 0.02, &[]).is_empty());
}

mod no_panic {
    use super::*;
    use proptest::prelude::*;

    fn any_value() -> impl Strategy<Value = f64> {
        prop_oneof![
            4 => -5000.0..5000.0f64,
            1 => proptest::num::f64::ANY,
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// Any counts and any guess give a fix or an error, never a panic.
        #[test]
        fn locate_never_panics(
            signal in prop_oneof![
                9 => proptest::collection::vec(any_value(), 96),
                1 => proptest::collection::vec(any_value(), 0..200),
            ],
            guess in proptest::option::of(proptest::array::uniform6(any_value())),
        ) {
            let locator = Locator::new(&nominal(), &LocateOptions::default()).unwrap();
            let guess = guess.map(|g| MagnetPose {
                position_m: Vector3::new(g[0], g[1], g[2]) * 1e-4,
                direction: Vector3::new(g[3], g[4], g[5]),
            });
            match locator.locate(&signal, guess.as_ref()) {
                Ok(fix) => {
                    prop_assert_eq!(signal.len(), 96);
                    if fix.converged {
                        prop_assert!(fix.residual_rms_counts.is_finite());
                    }
                }
                Err(e) => prop_assert!(!e.to_string().is_empty()),
            }
        }
    }
}

//! Sensor health on simulated sessions with injected faults: each fault is found at the right
//! sensor, axis or pose, and healthy arrays report no failure.

use std::ops::ControlFlow;

use magcal_core::calibration::{CalibrationInput, FitOptions};
use magcal_core::captures::CaptureSet;
use magcal_core::exclusions::{ExclusionTarget, describe_target};
use magcal_core::health::{
    self, Axis, DefaultFitAssessment, FindingKind, HealthReport, Severity, Thresholds,
};
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::simulator::{Fault, MisplacedPose, SimConfig, simulate_session};

fn session(config: SimConfig) -> (Rig, CaptureSet) {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        frames_per_step: Some(20),
        ..config
    };
    let sim = simulate_session(&rig, &protocol, &config);
    (rig, sim.captures)
}

fn with_faults(seed: u64, faults: Vec<Fault>) -> SimConfig {
    SimConfig {
        seed,
        faults,
        ..SimConfig::default()
    }
}

fn captures_only(rig: &Rig, captures: &CaptureSet) -> HealthReport {
    health::assess(rig, captures, None, &Thresholds::default()).unwrap()
}

fn with_default_fit(rig: &Rig, captures: &CaptureSet) -> DefaultFitAssessment {
    health::assess_with_default_fit(
        rig,
        captures,
        &Thresholds::default(),
        &FitOptions::default(),
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap()
}

/// (sensor id, kind, axis) of every finding at or above `severity`.
fn flagged(report: &HealthReport, severity: Severity) -> Vec<(u32, FindingKind, Option<Axis>)> {
    report
        .sensors
        .iter()
        .flat_map(|s| {
            s.findings
                .iter()
                .filter(move |f| f.severity >= severity)
                .map(move |f| (s.id, f.kind, f.axis))
        })
        .collect()
}

fn failed_poses(report: &HealthReport) -> Vec<usize> {
    report
        .poses
        .iter()
        .filter(|p| p.status == Severity::Fail)
        .map(|p| p.index)
        .collect()
}

#[test]
fn healthy_arrays_report_no_failure() {
    for seed in [1, 2, 3, 7] {
        let (rig, captures) = session(SimConfig {
            seed,
            test_poses: 10,
            ..SimConfig::default()
        });
        let a = with_default_fit(&rig, &captures);
        let r = &a.report;
        assert!(r.fit.is_some(), "seed {seed}: the default fit ran");
        assert_eq!(
            flagged(r, Severity::Fail),
            vec![],
            "seed {seed}: no sensor fails"
        );
        assert_eq!(failed_poses(r), Vec::<usize>::new(), "seed {seed}");
        assert!(r.suggested_exclusions().is_empty(), "seed {seed}");
        // Every pose was checked, and every fitted sensor has its metrics.
        assert!(r.poses.iter().all(|p| p.value.is_some()), "seed {seed}");
        assert_eq!(r.poses.len(), 99 + 10);
        for s in &r.sensors {
            let fit = s.fit.expect("fit metrics");
            assert!(
                fit.fitted && fit.residual_rms_counts.is_some(),
                "seed {seed}"
            );
            for c in &s.channels {
                let noise = c.noise_counts.unwrap();
                assert!((0.5..3.0).contains(&noise), "seed {seed}: noise {noise}");
                assert!(c.gain_ratio.is_some() && c.axis_error_deg.is_some());
            }
        }
    }
}

#[test]
fn dead_channel_is_found_at_its_sensor_and_axis() {
    let (rig, captures) = session(with_faults(
        3,
        vec![Fault::DeadChannel {
            sensor_id: 17,
            axis: 2,
        }],
    ));
    let r = captures_only(&rig, &captures);
    assert_eq!(
        flagged(&r, Severity::Warn),
        vec![(17, FindingKind::Dead, Some(Axis::Z))]
    );
    let s = r.sensor(17).unwrap();
    assert_eq!(s.status, Severity::Fail);
    assert!(s.channels[2].span_ratio.unwrap() < 0.02);
    assert!(s.findings[0].message.contains("Sensor 17 z"));
    let ex = r.suggested_exclusions();
    assert_eq!(ex.channels(), vec![3 * 16 + 2]);
    assert!(ex.sensor_ids().is_empty());
    // The default fit leaves the channel out, and nothing else fails.
    let a = with_default_fit(&rig, &captures);
    assert_eq!(a.input.excluded_channels, vec![3 * 16 + 2]);
    assert_eq!(
        flagged(&a.report, Severity::Fail),
        vec![(17, FindingKind::Dead, Some(Axis::Z))]
    );
}

#[test]
fn stuck_channel_is_found_even_without_spreads() {
    let (rig, mut captures) = session(with_faults(
        4,
        vec![Fault::StuckChannel {
            sensor_id: 7,
            axis: 0,
            counts: 36000,
        }],
    ));
    let r = captures_only(&rig, &captures);
    // Stuck near the zero-field value: only the stuck check can tell.
    assert_eq!(
        flagged(&r, Severity::Warn),
        vec![(7, FindingKind::Stuck, Some(Axis::X))]
    );
    assert_eq!(r.sensor(7).unwrap().findings[0].value, Some(36000.0));
    assert_eq!(r.suggested_exclusions().channels(), vec![18]);
    // A captures CSV from another tool may have no spreads: identical means still show it.
    for c in &mut captures.captures {
        c.std_counts = None;
    }
    let r = captures_only(&rig, &captures);
    assert_eq!(
        flagged(&r, Severity::Warn),
        vec![(7, FindingKind::Stuck, Some(Axis::X))]
    );
    assert!(r.notes.iter().any(|n| n.contains("no per-channel spread")));
}

#[test]
fn noisy_sensor_is_one_sensor_finding() {
    let (rig, captures) = session(with_faults(
        5,
        vec![
            Fault::NoisySensor {
                sensor_id: 12,
                noise_counts: 12.0,
            },
            Fault::NoisySensor {
                sensor_id: 30,
                noise_counts: 4.0,
            },
        ],
    ));
    let r = captures_only(&rig, &captures);
    assert_eq!(
        flagged(&r, Severity::Warn),
        vec![
            (12, FindingKind::Noisy, None),
            (30, FindingKind::Noisy, None)
        ]
    );
    let loud = r.sensor(12).unwrap();
    assert_eq!(loud.status, Severity::Fail);
    let v = loud.findings[0].value.unwrap();
    assert!((10.0..14.0).contains(&v), "{v}");
    assert_eq!(r.sensor(30).unwrap().status, Severity::Warn);
    // Only the failed one is excluded, as a whole sensor.
    let ex = r.suggested_exclusions();
    assert_eq!(ex.sensor_ids(), vec![12]);
    assert!(ex.channels().is_empty());
}

#[test]
fn saturated_sensor_is_found_and_excluded() {
    let (rig, captures) = session(with_faults(
        6,
        vec![Fault::SaturatedSensor { sensor_id: 20 }],
    ));
    let r = captures_only(&rig, &captures);
    let s = r.sensor(20).unwrap();
    assert!(
        s.has(FindingKind::Saturated, Some(Axis::X), Severity::Fail)
            || s.has(FindingKind::Saturated, Some(Axis::Y), Severity::Fail)
            || s.has(FindingKind::Saturated, Some(Axis::Z), Severity::Fail)
    );
    for axis in Axis::ALL {
        assert!(s.has(FindingKind::Offset, Some(axis), Severity::Fail));
    }
    assert!(s.channels.iter().any(|c| c.clipped_captures > 0));
    // Nothing else is flagged.
    assert!(flagged(&r, Severity::Warn).iter().all(|f| f.0 == 20));
    assert_eq!(r.suggested_exclusions().sensor_ids(), vec![20]);
    let a = with_default_fit(&rig, &captures);
    assert_eq!(a.input.excluded_sensors, vec![20]);
    let fitted = a.report.sensor(20).unwrap().fit.unwrap();
    assert!(!fitted.fitted);
}

#[test]
fn backwards_sensor_shows_in_the_fitted_axes() {
    let (rig, captures) = session(with_faults(
        8,
        vec![Fault::BackwardsSensor { sensor_id: 9 }],
    ));
    // Nothing in the captures alone gives it away.
    assert_eq!(
        flagged(&captures_only(&rig, &captures), Severity::Fail),
        vec![]
    );
    let a = with_default_fit(&rig, &captures);
    let fails = flagged(&a.report, Severity::Fail);
    assert_eq!(
        fails,
        vec![
            (9, FindingKind::Axes, Some(Axis::X)),
            (9, FindingKind::Axes, Some(Axis::Z))
        ]
    );
    let s = a.report.sensor(9).unwrap();
    assert!(s.findings[0].message.contains("turned 180°"));
    assert!(s.channels[0].axis_error_deg.unwrap() > 170.0);
    assert!(s.channels[1].axis_error_deg.unwrap() < 10.0);
    assert_eq!(a.report.suggested_exclusions().sensor_ids(), vec![9]);
}

#[test]
fn misplaced_pose_is_an_outlier_to_recapture() {
    let (rig, captures) = session(SimConfig {
        seed: 9,
        test_poses: 5,
        misplaced_pose: Some(MisplacedPose {
            pose_index: 17,
            offset_m: [0.0, 0.0, -0.02],
        }),
        ..SimConfig::default()
    });
    let a = with_default_fit(&rig, &captures);
    let r = &a.report;
    assert_eq!(failed_poses(r), vec![17]);
    let p = r.pose(17).unwrap();
    assert!(p.recapture);
    let shift = p.apparent_shift_mm.unwrap();
    assert!((15.0..25.0).contains(&shift), "apparent shift {shift} mm");
    assert!(r.poses.iter().filter(|p| p.recapture).count() == 1);
    // The refit left the pose out, and no sensor suffers from it.
    assert_eq!(a.input.excluded_poses, vec![17]);
    assert_eq!(flagged(r, Severity::Fail), vec![]);
    assert_eq!(
        r.suggested_exclusions().pose_indices(),
        vec![17],
        "the pose is suggested for exclusion"
    );
}

#[test]
fn standard_faults_are_all_found() {
    let (rig, captures) = session(SimConfig::default().with_standard_faults());
    let a = with_default_fit(&rig, &captures);
    let r = &a.report;
    assert!(
        r.sensor(5)
            .unwrap()
            .has(FindingKind::Dead, Some(Axis::Y), Severity::Fail)
    );
    assert!(
        r.sensor(12)
            .unwrap()
            .has(FindingKind::Noisy, None, Severity::Fail)
    );
    assert_eq!(
        r.sensor(20).unwrap().worst(FindingKind::Saturated),
        Some(Severity::Fail)
    );
    assert_eq!(failed_poses(r), vec![40]);
    let failing: Vec<u32> = r
        .sensors
        .iter()
        .filter(|s| s.status == Severity::Fail)
        .map(|s| s.id)
        .collect();
    assert_eq!(failing, vec![5, 12, 20]);
    let ex = r.suggested_exclusions();
    assert_eq!(ex.sensor_ids(), vec![12, 20]);
    assert_eq!(ex.channels(), vec![13]);
    assert_eq!(ex.pose_indices(), vec![40]);
    assert_eq!(ex.all_channels(&rig).len(), 1 + 3 + 3);
    for e in &ex.items {
        assert!(!e.reason.is_empty());
    }
    // Applying the suggestions to a calibration input.
    let mut input = CalibrationInput::from_captures(&rig, &captures).unwrap();
    input.apply_exclusions(&ex, &captures);
    assert_eq!(input.excluded_sensors, vec![12, 20]);
    assert_eq!(input.excluded_channels, vec![13]);
    assert_eq!(input.excluded_poses, vec![40]);
    assert_eq!(
        ex.items
            .iter()
            .map(|e| describe_target(&e.target, &rig))
            .collect::<Vec<_>>(),
        ["sensor 5 y", "sensor 12", "sensor 20", "pose 40"]
    );
    assert!(matches!(
        ex.items[0].target,
        ExclusionTarget::Channel { index: 13 }
    ));
}

#[test]
fn pose_indices_skip_baselines_and_map_to_calibration_poses() {
    let (rig, mut captures) = session(SimConfig {
        seed: 2,
        test_poses: 3,
        misplaced_pose: Some(MisplacedPose {
            pose_index: 50,
            offset_m: [0.02, 0.0, 0.0],
        }),
        ..SimConfig::default()
    });
    // Move the test rows to the front (after the first baseline): the report's pose indices
    // count them, a calibration input does not.
    let tests: Vec<_> = captures
        .captures
        .iter()
        .filter(|c| c.kind == StepKind::Test)
        .cloned()
        .collect();
    captures.captures.retain(|c| c.kind != StepKind::Test);
    assert_eq!(tests.len(), 3);
    for (k, t) in tests.into_iter().enumerate() {
        captures.captures.insert(1 + k, t);
    }
    let a = with_default_fit(&rig, &captures);
    assert_eq!(failed_poses(&a.report), vec![53]);
    // Pose 53 is calibration pose 50, at the second height: after the opening baseline, the
    // three tests and the baseline before that height.
    assert_eq!(a.report.poses[53].capture_index, 1 + 3 + 50 + 1);
    let ex = a.report.suggested_exclusions();
    assert_eq!(ex.pose_indices(), vec![53]);
    assert_eq!(ex.calibration_pose_indices(&captures), vec![50]);
    assert_eq!(a.input.excluded_poses, vec![50]);
}

#[test]
fn without_a_baseline_the_offset_check_is_skipped_and_said() {
    let (rig, mut captures) = session(SimConfig::default());
    captures
        .captures
        .retain(|c| c.kind != magcal_core::protocol::StepKind::Baseline);
    let r = captures_only(&rig, &captures);
    assert!(r.notes.iter().any(|n| n.contains("No baseline")));
    assert!(
        r.sensors
            .iter()
            .all(|s| s.channels[0].offset_counts.is_none())
    );
    // Without a baseline the default fit estimates the offsets with the sensors (SPEC
    // §6.1.1) and the report says so and how well.
    let a = health::assess_with_default_fit(
        &rig,
        &captures,
        &Thresholds::default(),
        &FitOptions::default(),
        &mut |_| ControlFlow::Continue(()),
    )
    .expect("the default fit estimates the offsets");
    assert!(
        a.report.notes.iter().any(
            |n| n.contains("Offsets estimated from the poses: no baseline") && n.contains("µT")
        ),
        "{:?}",
        a.report.notes
    );
    assert!(a.calibration.offsets.is_some());
}

/// Distance of each sensor's true position from the rig's nominal one, mm.
fn true_offsets_mm(rig: &Rig, truth: &magcal_core::simulator::Truth) -> Vec<(u32, f64)> {
    rig.sensors
        .iter()
        .zip(&truth.sensors)
        .map(|(nominal, t)| {
            let p = nalgebra::Vector3::from(t.position_m);
            (t.id, (p - nominal.position_m).norm() * 1e3)
        })
        .collect()
}

fn moved(report: &HealthReport) -> Vec<u32> {
    report
        .sensors
        .iter()
        .filter(|s| s.worst(FindingKind::Moved).is_some())
        .map(|s| s.id)
        .collect()
}

#[test]
fn a_sensor_moved_beyond_the_mounting_tolerance_is_a_finding() {
    let rig = Rig::default_rig();
    let config = SimConfig {
        seed: 4,
        frames_per_step: Some(20),
        ..SimConfig::default()
    };
    let sim = simulate_session(&rig, &Protocol::default_protocol(), &config);
    let tolerance_mm = Thresholds::default().mount_tolerance_mm;

    // As mounted: a moved finding exactly for the sensors whose true position is beyond the
    // tolerance (the fit recovers positions to a fraction of a millimetre; sensors within 1 mm
    // of the tolerance could go either way and are not asserted).
    let offsets = true_offsets_mm(&rig, &sim.truth);
    let healthy = with_default_fit(&rig, &sim.captures);
    let flagged = moved(&healthy.report);
    for &(id, offset) in &offsets {
        if offset < tolerance_mm - 1.0 {
            assert!(!flagged.contains(&id), "sensor {id} at {offset:.1} mm");
        } else if offset > tolerance_mm + 1.0 {
            assert!(flagged.contains(&id), "sensor {id} at {offset:.1} mm");
        }
    }

    // Sensor 14 moved 20 mm further out along its own offset: its nominal position (the rig
    // file) is now more than 20 mm from where it sits.
    let (id, offset) = offsets[13];
    let mut moved_rig = rig.clone();
    let s = &mut moved_rig.sensors[13];
    let away =
        (nalgebra::Vector3::from(sim.truth.sensors[13].position_m) - s.position_m).normalize();
    s.position_m -= 0.020 * away;
    let a = with_default_fit(&moved_rig, &sim.captures);
    assert!(moved(&a.report).contains(&id), "{:?}", moved(&a.report));
    let sensor = a.report.sensor(id).unwrap();
    let finding = sensor
        .findings
        .iter()
        .find(|f| f.kind == FindingKind::Moved)
        .unwrap();
    let expected_mm = offset + 20.0;
    let value = finding.value.unwrap();
    assert!(
        (value - expected_mm).abs() < 1.0,
        "{value} vs {expected_mm}"
    );
    assert!(finding.severity >= Severity::Warn);
    assert!(
        finding
            .message
            .contains(&format!("Sensor {id} sits {value:.1} mm"))
            && finding.message.contains("tolerance of 20 mm"),
        "{}",
        finding.message
    );
    assert_eq!(
        sensor.fit.unwrap().position_shift_mm.map(|m| m.round()),
        Some(value.round())
    );
    // A tighter tolerance given as an option flags it as a failure (beyond twice it).
    let tight = Thresholds {
        mount_tolerance_mm: 10.0,
        ..Thresholds::default()
    };
    let fit =
        health::Fit::from_calibration(&a.calibration, &a.input, &sim.captures, None, "the fit");
    let r = health::assess(&moved_rig, &sim.captures, Some(&fit), &tight).unwrap();
    assert_eq!(
        r.sensor(id).unwrap().worst(FindingKind::Moved),
        Some(Severity::Fail)
    );
}

/// SPEC §5.1: health's misplaced-pose finding and the workbench's capture check are one rule
/// (`capture_check::PoseTolerance`): a pose whose readings put the magnet beyond the pose
/// tolerance fails even when its residual ratio would not, and a wider tolerance lets it be.
#[test]
fn a_pose_beyond_the_capture_checks_tolerance_fails_whatever_its_ratio() {
    use magcal_core::capture_check::PoseTolerance;
    let (rig, captures) = session(SimConfig {
        seed: 9,
        misplaced_pose: Some(MisplacedPose {
            pose_index: 17,
            offset_m: [0.0, 0.0, -0.02],
        }),
        ..SimConfig::default()
    });
    let assess = |tolerance: PoseTolerance| {
        let thresholds = Thresholds {
            // The ratio rule out of the way: only the tolerance can fail a pose.
            pose_warn_ratio: f64::INFINITY,
            pose_fail_ratio: f64::INFINITY,
            pose_tolerance: tolerance,
            ..Thresholds::default()
        };
        health::assess_with_default_fit(
            &rig,
            &captures,
            &thresholds,
            &FitOptions::default(),
            &mut |_| ControlFlow::Continue(()),
        )
        .unwrap()
    };
    let a = assess(PoseTolerance::default());
    assert_eq!(failed_poses(&a.report), vec![17]);
    let p = a.report.pose(17).unwrap();
    assert!(
        p.message
            .contains("beyond the pose tolerance of 10 mm or 10°"),
        "{}",
        p.message
    );
    let a = assess(PoseTolerance::new(50.0, 10.0).unwrap());
    assert_eq!(failed_poses(&a.report), Vec::<usize>::new());
}

/// A healthy sensor whose reading hits a rail in a few captures, with the magnet close (a
/// freehand pass, a low pose), is a warning that says so: those readings are left out and its
/// resting point is fine. Clipped in most captures it fails.
#[test]
fn a_healthy_sensor_clipped_by_a_close_magnet_warns_and_clipped_mostly_fails() {
    let (rig, mut captures) = session(with_faults(6, vec![]));
    let top = rig.readout.max_counts();
    let channel = 3 * 7; // sensor 8, x
    let posed: Vec<usize> = (0..captures.captures.len())
        .filter(|&i| captures.captures[i].kind == StepKind::Pose)
        .collect();
    // Near a rail, not at it, with the magnet close: no finding at all.
    captures.captures[posed[0]].mean_counts[channel] = top - 100.0;
    let r = captures_only(&rig, &captures);
    assert_eq!(r.sensor(8).unwrap().worst(FindingKind::Saturated), None);
    for &i in &posed[..3] {
        captures.captures[i].mean_counts[channel] = top;
    }
    let r = captures_only(&rig, &captures);
    let s = r.sensor(8).unwrap();
    assert_eq!(s.worst(FindingKind::Saturated), Some(Severity::Warn));
    let f = s
        .findings
        .iter()
        .find(|f| f.kind == FindingKind::Saturated)
        .unwrap();
    assert_eq!(f.axis, Some(Axis::X));
    assert!(f.message.contains("in 3 of"), "{}", f.message);
    assert!(f.message.contains("magnet close"), "{}", f.message);
    assert!(!flagged(&r, Severity::Fail).iter().any(|&(id, ..)| id == 8));

    for &i in &posed {
        captures.captures[i].mean_counts[channel] = top;
    }
    let r = captures_only(&rig, &captures);
    assert_eq!(
        r.sensor(8).unwrap().worst(FindingKind::Saturated),
        Some(Severity::Fail)
    );
}

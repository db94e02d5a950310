//! The core's rules for results to trust (SPEC §13, §13.1): a damaged `exclusions.toml` or a protocol shorter
//! than the journal refuses the session's fit input (naming file, line and column, or both
//! counts); a bundle is a kept fit only byte for byte; a bundle's numbers are bounded; too few
//! calibrated sensors is a health failure; a frame of another array is refused.

use std::ops::ControlFlow;

use magcal_core::acquisition::frame::Frame;
use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::{self, FitOptions, Method};
use magcal_core::exclusions::SuggestedExclusions;
use magcal_core::health::{self, FindingKind, Severity, Thresholds};
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::{EXCLUSIONS_FILE, PROTOCOL_FILE, Session, SessionError, SessionMeta};
use magcal_core::simulator::{SimConfig, simulate_session};
use magcal_core::tracking::{LiveTracker, TrackingError, check_frame};

fn simulated(dir: &std::path::Path) -> Session {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        frames_per_step: Some(5),
        test_poses: 0,
        ..SimConfig::default()
    };
    let sim = simulate_session(&rig, &protocol, &config);
    let mut s = Session::create(dir, SessionMeta::default(), &rig, &protocol).unwrap();
    sim.append_to(&mut s).unwrap();
    s
}

fn fitted_bundle(session: &Session) -> CalibrationBundle {
    let fit_input = session.fit_input(true).unwrap();
    let result = calibration::calibrate(
        &fit_input.input,
        &FitOptions::with_method(Method::Joint),
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap();
    fit_input.bundle(&result).unwrap()
}

#[test]
fn a_damaged_exclusions_file_refuses_the_fit_input_naming_line_and_column() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    drop(simulated(&dir));
    let cases: [(&str, &[u8], &str); 4] = [
        (
            "typo",
            b"[[items]]\nreason = \"r\"\n\n[items.target]\ntype = \"sensr\"\nid = 7\n",
            "exclusions.toml: line 5, column ",
        ),
        (
            "no reason",
            b"[[items]]\n[items.target]\ntype = \"sensor\"\nid = 7\n",
            "missing field `reason`",
        ),
        (
            "binary",
            b"[[items]]\nreason = \"\xc3\x28\"\n",
            "exclusions.toml: line 2, column 11: not UTF-8",
        ),
        (
            "misspelt table",
            b"[[item]]\nreason = \"r\"\n",
            "exclusions.toml: line 1, column ",
        ),
    ];
    for (name, bytes, expected) in cases {
        std::fs::write(dir.join(EXCLUSIONS_FILE), bytes).unwrap();
        let mut s = Session::open(&dir).unwrap();
        assert!(
            s.exclusions_problem().is_some_and(|p| p.contains(expected)),
            "{name}: {:?}",
            s.exclusions_problem()
        );
        let err = s.fit_input(true).unwrap_err();
        assert!(
            matches!(err, SessionError::DamagedExclusions { .. }),
            "{name}: {err}"
        );
        assert!(err.to_string().contains(expected), "{name}: {err}");
        assert!(s.checked_exclusions().is_err());
        let model = magcal_core::model::ArrayModel::nominal(&s.rig);
        assert!(s.evaluation_models(model).is_err(), "{name}");
        // Going on without the exclusions is allowed, and explicit.
        assert!(s.fit_input(false).is_ok(), "{name}");
        assert!(s.check_fit_files(false).is_ok());
        // Nothing overwrites what the operator wrote there.
        assert!(s.set_exclusions(SuggestedExclusions::default()).is_err());
        assert_eq!(std::fs::read(dir.join(EXCLUSIONS_FILE)).unwrap(), bytes);
    }
}

#[test]
fn a_protocol_shorter_than_the_journal_refuses_the_fit_input() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let full = simulated(&dir);
    let steps = full.protocol.steps.len();
    assert!(full.protocol_problem().is_none());
    drop(full);
    let path = dir.join(PROTOCOL_FILE);
    let text = std::fs::read_to_string(&path).unwrap();
    let cut = text.match_indices("[[poses]]").nth(50).unwrap().0;
    std::fs::write(&path, &text[..cut]).unwrap();
    let s = Session::open(&dir).unwrap();
    let short = s.protocol.steps.len();
    assert!(short < steps);
    let problem = s.protocol_problem().expect("not detected");
    assert!(
        problem.contains(&format!("protocol.toml has {short} steps but "))
            && problem.contains(&format!(
                "journal.csv files captures under steps up to {steps}"
            )),
        "{problem}"
    );
    for apply in [true, false] {
        let err = s.fit_input(apply).unwrap_err();
        assert!(
            matches!(err, SessionError::ProtocolMismatch { .. }),
            "{err}"
        );
    }
}

#[test]
fn a_bundle_is_a_kept_fit_only_when_its_bytes_are_the_fits_file() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let mut s = simulated(&dir);
    let bundle = fitted_bundle(&s);
    let record = s.save_fit(&bundle, "test").unwrap();
    let bytes = std::fs::read(dir.join(&record.file)).unwrap();
    assert_eq!(s.kept_fit_with_bytes(&bytes).map(|f| f.id), Some(record.id));
    // The same created time and input digest, one number edited: not the kept fit.
    let text = String::from_utf8(bytes).unwrap();
    let sensors = text.find("\n[[sensors]]\n").unwrap();
    let edited = format!(
        "{}{}",
        &text[..sensors],
        text[sensors..].replacen("residual_rms_counts = ", "residual_rms_counts = 9", 1)
    );
    let back = CalibrationBundle::from_toml_str(&edited, "edited").unwrap();
    assert_eq!(
        (&back.created, &back.input_digest),
        (&bundle.created, &bundle.input_digest)
    );
    assert!(s.kept_fit_with_bytes(edited.as_bytes()).is_none());
}

#[test]
fn a_bundles_numbers_are_bounded_naming_key_and_sensor() {
    let tmp = tempfile::tempdir().unwrap();
    let s = simulated(&tmp.path().join("s"));
    let bundle = fitted_bundle(&s);
    let good = bundle.to_toml_string();
    CalibrationBundle::from_toml_str(&good, "b.toml").unwrap();
    let mut cases = Vec::new();
    let mut b = bundle.clone();
    b.sensors[2].offset_counts.x = 1e300;
    cases.push((b, "sensors[2] (id 3).offset_counts"));
    let mut b = bundle.clone();
    b.sensors[4].position_m.y = 1e3;
    cases.push((b, "sensors[4] (id 5).position_m"));
    let mut b = bundle.clone();
    b.sensors[0].k.y = -1e20;
    cases.push((b, "sensors[0] (id 1).k"));
    let mut b = bundle.clone();
    b.sensors[9].residual_rms_counts = 1e12;
    cases.push((b, "sensors[9] (id 10).residual_rms_counts"));
    let mut b = bundle.clone();
    b.moment_am2 = 1e9;
    cases.push((b, "moment_am2"));
    for (bad, field) in cases {
        let err = CalibrationBundle::from_toml_str(&bad.to_toml_string(), "b.toml")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(field) && err.contains("is beyond"),
            "{field}: {err}"
        );
        // Never written either.
        let out = tmp.path().join("out.toml");
        assert!(bad.save(&out).is_err(), "{field}");
        assert!(!out.exists());
    }
    // Against its rig: a sensor far from its nominal place.
    let mut far = bundle.clone();
    far.sensors[6].position_m.x += 0.8;
    let far = CalibrationBundle::from_toml_str(&far.to_toml_string(), "far.toml").unwrap();
    let err = far.check_rig(&s.rig, "far.toml").unwrap_err().to_string();
    assert!(err.contains("sensors[6] (id 7).position_m"), "{err}");
    // … or a gain twenty times the rig's.
    let mut strong = bundle.clone();
    strong.sensors[11].gain_counts_per_tesla *= 20.0;
    let strong = CalibrationBundle::from_toml_str(&strong.to_toml_string(), "s.toml").unwrap();
    let err = strong.check_rig(&s.rig, "s.toml").unwrap_err().to_string();
    assert!(
        err.contains("sensors[11] (id 12).gain_counts_per_tesla"),
        "{err}"
    );
    bundle.check_rig(&s.rig, "b.toml").unwrap();
}

#[test]
fn too_few_calibrated_sensors_fail_the_health_check_and_the_bundle_cannot_locate() {
    let tmp = tempfile::tempdir().unwrap();
    let s = simulated(&tmp.path().join("s"));
    let bundle = fitted_bundle(&s);
    let captures = s.effective_captures();
    let thresholds = Thresholds::default();
    let mut thin = bundle.clone();
    for sensor in thin.sensors.iter_mut().skip(4) {
        sensor.fitted = false;
    }
    let fit = health::Fit::from_bundle(&thin, "thin");
    let report = health::assess(&s.rig, &captures, Some(&fit), &thresholds).unwrap();
    assert_eq!(report.status(), Severity::Fail);
    let uncalibrated: Vec<_> = report
        .sensors
        .iter()
        .filter(|x| x.has(FindingKind::Uncalibrated, None, Severity::Fail))
        .collect();
    assert_eq!(uncalibrated.len(), 28);
    assert!(!report.strict_failures().is_empty());
    // Nothing to suggest for sensors already out of the fit.
    assert!(report.suggested_exclusions().sensor_ids().is_empty());
    assert!(thin.check_locatable("thin").is_err());

    // One unfitted sensor: a warning only.
    let mut one = bundle.clone();
    one.sensors[3].fitted = false;
    let fit = health::Fit::from_bundle(&one, "one");
    let report = health::assess(&s.rig, &captures, Some(&fit), &thresholds).unwrap();
    let s4 = report.sensor(4).unwrap();
    assert_eq!(s4.worst(FindingKind::Uncalibrated), Some(Severity::Warn));
    assert!(
        report
            .sensors
            .iter()
            .all(|x| x.id == 4 || x.worst(FindingKind::Uncalibrated).is_none())
    );
    one.check_locatable("one").unwrap();
    bundle.check_locatable("b").unwrap();
}

#[test]
fn a_frame_of_another_array_is_refused_with_both_counts() {
    let tmp = tempfile::tempdir().unwrap();
    let s = simulated(&tmp.path().join("s"));
    let bundle = fitted_bundle(&s);
    let frame = Frame {
        seq: 9,
        device_time_us: 0,
        counts: vec![35_000; 48],
    };
    let err = check_frame(&frame, 32, "/dev/pts/7").unwrap_err();
    assert!(
        matches!(
            err,
            TrackingError::WrongSensorCount {
                seq: 9,
                frame_sensors: 16,
                array_sensors: 32,
                ..
            }
        ),
        "{err}"
    );
    let text = err.to_string();
    assert!(
        text.contains("/dev/pts/7") && text.contains("16 sensors") && text.contains("32"),
        "{text}"
    );
    let mut tracker = LiveTracker::from_bundle(&bundle, Some(s.rig.readout)).unwrap();
    tracker.set_source_name("the simulator");
    let err = tracker.locate_frame(&frame, 0.0).unwrap_err();
    assert!(
        err.to_string()
            .contains("from the simulator has 16 sensors"),
        "{err}"
    );
}

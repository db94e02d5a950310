//! What a session means lives in `Session`: the operator's exclusions, every fit made in it
//! (one active), the protocol's step labels. Reopening a session restores all of them.

use std::ops::ControlFlow;

use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::{self, FitOptions, Method};
use magcal_core::exclusions::{ExclusionTarget, SuggestedExclusion, SuggestedExclusions};
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::{EXCLUSIONS_FILE, Session, SessionMeta};
use magcal_core::simulator::{SimConfig, simulate_session};

/// A simulated session on disk (few frames per step, so it is quick).
fn simulated(dir: &std::path::Path) -> Session {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        frames_per_step: Some(5),
        test_poses: 0,
        ..SimConfig::default()
    };
    let sim = simulate_session(&rig, &protocol, &config);
    let meta = SessionMeta {
        name: "truth".into(),
        ..SessionMeta::default()
    };
    let mut s = Session::create(dir, meta, &rig, &protocol).unwrap();
    sim.append_to(&mut s).unwrap();
    s
}

fn fit(session: &Session, method: Method) -> CalibrationBundle {
    let fit_input = session.fit_input(true).unwrap();
    let options = FitOptions::with_method(method);
    let result = calibration::calibrate(&fit_input.input, &options, &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap();
    fit_input.bundle(&result).unwrap()
}

fn sensor_7() -> SuggestedExclusions {
    SuggestedExclusions {
        items: vec![SuggestedExclusion {
            target: ExclusionTarget::Sensor { id: 7 },
            reason: "operator".into(),
        }],
    }
}

#[test]
fn exclusions_are_saved_applied_and_restored() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let mut s = simulated(&dir);
    assert!(s.fit_input(true).unwrap().input.excluded_sensors.is_empty());
    s.set_exclusions(sensor_7()).unwrap();
    assert!(dir.join(EXCLUSIONS_FILE).is_file());

    let reopened = Session::open(&dir).unwrap();
    assert_eq!(reopened.exclusions(), &sensor_7());
    let applied = reopened.fit_input(true).unwrap();
    assert_eq!(applied.input.excluded_sensors, vec![7]);
    assert_eq!(applied.applied, sensor_7());
    let ignored = reopened.fit_input(false).unwrap();
    assert!(ignored.input.excluded_sensors.is_empty());
    assert!(ignored.applied.is_empty());
    // The exclusions change what a fit depends on.
    assert_ne!(applied.input.digest_hex(), ignored.input.digest_hex());

    // Cleared: the file goes.
    let mut reopened = reopened;
    reopened
        .set_exclusions(SuggestedExclusions::default())
        .unwrap();
    assert!(!dir.join(EXCLUSIONS_FILE).exists());
}

#[test]
fn a_damaged_exclusions_file_is_named_and_refuses_the_fit() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    simulated(&dir);
    std::fs::write(dir.join(EXCLUSIONS_FILE), "items = [[[ not toml").unwrap();
    let s = Session::open(&dir).unwrap();
    assert!(s.exclusions().is_empty());
    let problem = s.exclusions_problem().expect("the damage is kept");
    assert!(
        problem.contains(EXCLUSIONS_FILE) && problem.contains("line 1, column "),
        "{problem}"
    );
    // Never taken as "no exclusions": the fit input is refused (see trusted_results.rs).
    assert!(s.fit_input(true).is_err());
}

#[test]
fn fits_are_kept_one_is_active_and_reopening_restores_it() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let mut s = simulated(&dir);
    assert!(s.active_fit().unwrap().is_none());
    let joint = fit(&s, Method::Joint);
    let first = s.save_fit(&joint, "test").unwrap();
    let bundle = fit(&s, Method::Bundle);
    let second = s.save_fit(&bundle, "test").unwrap();
    assert_eq!((first.id, second.id), (1, 2));
    assert_eq!(s.fits().active, Some(2), "the newest fit is active");
    assert_eq!(s.fit_is_current(2), Some(true));
    s.set_active_fit(1).unwrap();
    s.set_fit_held_out_error(1, 0.123).unwrap();
    assert!(s.set_active_fit(9).is_err());

    let reopened = Session::open(&dir).unwrap();
    assert!(reopened.warnings.is_empty(), "{:?}", reopened.warnings);
    assert_eq!(reopened.fits().fits.len(), 2);
    let (record, restored) = reopened.active_fit().unwrap().unwrap();
    assert_eq!(record.id, 1);
    assert_eq!(record.method, "joint");
    assert_eq!(record.held_out_error_mm, Some(0.123));
    assert!(
        record.summary().contains("held-out 0.123 mm"),
        "{}",
        record.summary()
    );
    assert_eq!(restored.to_toml_string(), joint.to_toml_string());
    assert_eq!(reopened.fits().get(2).unwrap().method, "bundle");
    assert!(reopened.fits().get(2).unwrap().rms_counts.is_finite());

    // A changed exclusion makes the fits stale.
    let mut reopened = reopened;
    reopened.set_exclusions(sensor_7()).unwrap();
    assert_eq!(reopened.fit_is_current(1), Some(false));
}

#[test]
fn a_damaged_fit_index_is_rebuilt_from_the_bundles() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let mut s = simulated(&dir);
    let b = fit(&s, Method::Joint);
    s.save_fit(&b, "test").unwrap();
    s.save_fit(&b, "test").unwrap();
    std::fs::write(dir.join("fits/index.toml"), "active = \"two\"\n[[[").unwrap();
    let reopened = Session::open(&dir).unwrap();
    assert_eq!(
        reopened.fits().fits.len(),
        2,
        "no fit lost to a damaged index"
    );
    assert_eq!(reopened.fits().active, Some(2));
    assert!(
        reopened
            .warnings
            .iter()
            .any(|w| w.contains("index.toml") && w.contains("rebuilt")),
        "{:?}",
        reopened.warnings
    );
}

#[test]
fn a_legacy_bundle_beside_the_captures_is_the_sessions_fit() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let s = simulated(&dir);
    let b = fit(&s, Method::Joint);
    b.save(&dir.join("bundle.toml")).unwrap();
    let reopened = Session::open(&dir).unwrap();
    let (record, _) = reopened.active_fit().unwrap().unwrap();
    assert_eq!(
        (record.file.as_str(), record.origin.as_str()),
        ("bundle.toml", "imported")
    );
}

#[test]
fn reopening_keeps_the_step_labels() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let s = simulated(&dir);
    let labels: Vec<String> = s.protocol.steps.iter().map(|st| st.label.clone()).collect();
    let reopened = Session::open(&dir).unwrap();
    let again: Vec<String> = reopened
        .protocol
        .steps
        .iter()
        .map(|st| st.label.clone())
        .collect();
    assert_eq!(again, labels);
    assert!(again[1].starts_with("h1 p01 +x"), "{}", again[1]);
    assert!(again[2].starts_with("h1 p01 +y"), "{}", again[2]);
}

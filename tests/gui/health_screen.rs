//! The Health screen inside the workbench: check a faulty session, see the failed sensors,
//! exclude what the check suggests, and the next fit leaves it out.

use std::time::Duration;

use super::support::{harness, persisted_in, step_until};
use egui_kittest::kittest::Queryable;
use magcal::gui::command::Command;
use magcal::gui::state::View;
use magcal::protocol::Protocol;
use magcal::rig::Rig;
use magcal::session::{Session, SessionMeta};
use magcal::simulator::{SimConfig, simulate_session};

#[test]
fn health_check_finds_the_faults_and_its_exclusions_reach_the_fit() {
    let tmp = tempfile::tempdir().unwrap();
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        frames_per_step: Some(20),
        ..SimConfig::default().with_standard_faults()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    let dir = tmp.path().join("faulty");
    let meta = SessionMeta {
        name: "faulty".into(),
        ..SessionMeta::default()
    };
    let mut session = Session::create(&dir, meta, &rig, &protocol).unwrap();
    for (i, capture) in simulated.captures.captures.into_iter().enumerate() {
        session.append_capture(Some(i), capture).unwrap();
    }
    drop(session);

    let mut h = harness(persisted_in(tmp.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::OpenSession(dir.clone()));
    h.state_mut().apply(&ctx, Command::Navigate(View::Health));
    h.run_steps(2);
    h.get_by_label("Check health (captures only; fit for gain, axes and residual checks)")
        .click();
    assert!(
        step_until(&mut h, Duration::from_secs(60), |wb| wb
            .state
            .results()
            .is_some_and(|r| r.health.is_some())),
        "{:?}",
        h.state().state.messages.log
    );
    h.run_steps(2);
    let report = h
        .state()
        .state
        .results()
        .and_then(|r| r.health_report())
        .cloned()
        .unwrap();
    let failed: Vec<u32> = report
        .sensors
        .iter()
        .filter(|s| s.status == magcal::health::Severity::Fail)
        .map(|s| s.id)
        .collect();
    assert_eq!(
        failed,
        vec![5, 12, 20],
        "capture checks alone find the three faulty sensors"
    );
    assert!(h.query_by_label("Sensor 12").is_some());

    h.get_by_label("Apply all").click();
    h.run_steps(2);
    let excluded = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .exclusions();
    assert_eq!(
        excluded.items.len(),
        report.suggested_exclusions().items.len()
    );
    assert!(!excluded.is_empty());

    // The next fit leaves the suggested sensors out.
    h.state_mut().apply(&ctx, Command::StartFit);
    assert!(
        step_until(&mut h, Duration::from_secs(120), |wb| wb
            .state
            .calibration()
            .is_some()
            && wb.state.tasks().is_none_or(|t| t.fit.is_none())),
        "{:?}",
        h.state().state.messages.log
    );
    let result = h.state().state.calibration().cloned().unwrap();
    for id in report.suggested_exclusions().sensor_ids() {
        let s = result.sensors.iter().find(|s| s.id == id).unwrap();
        assert!(!s.fitted, "sensor {id} was fitted despite its exclusion");
    }
    assert!(!result.exclusions.is_empty());
    // The fit screen lists what the fit left out, the same lines the CLI prints.
    h.state_mut().apply(&ctx, Command::Navigate(View::Fit));
    h.run_steps(2);
    let lines = result.robustness_lines();
    h.get_by_label(&format!(
        "What the fit left out or down-weighted ({})",
        lines.len()
    ))
    .click();
    h.run_steps(3);
    for line in &lines {
        h.get_by_label(line);
    }
    // With a fit, the check also finds the misplaced pose (protocol pose 40, step 41 after
    // the baseline) and flags it in the protocol list, where Redo captures it again.
    h.state_mut().apply(&ctx, Command::RunHealthCheck);
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .tasks()
        .is_none_or(|t| t.health.is_none())));
    let active = h.state().state.session.as_ref().unwrap();
    let flagged: Vec<usize> = active
        .flags
        .iter()
        .enumerate()
        .filter(|(_, f)| {
            f.iter()
                .any(|f| matches!(f, magcal::gui::state::StepFlag::HealthOutlier { .. }))
        })
        .map(|(i, _)| i)
        .collect();
    assert_eq!(flagged, vec![41]);
    h.state_mut().apply(&ctx, Command::RecapturePose(40));
    assert_eq!(h.state().state.view, View::Protocol);
    assert_eq!(h.state().state.session.as_ref().unwrap().current_step, 41);

    // Findings and exclusions belong to this session: closing it forgets them, so another
    // session's pose 40 is not left out of its fit.
    assert!(
        h.state()
            .state
            .results()
            .is_some_and(|r| r.health.is_some())
    );
    let session_dir = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .dir()
        .to_path_buf();
    let kept = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .exclusions()
        .clone();
    let file = session_dir.join(magcal::session::EXCLUSIONS_FILE);
    let text = std::fs::read_to_string(&file).expect("exclusions saved with the session");
    assert_eq!(
        magcal::health::SuggestedExclusions::from_toml_str(&text, "exclusions.toml").unwrap(),
        kept
    );
    h.state_mut().apply(&ctx, Command::CloseSession);
    assert!(h.state().state.results().is_none_or(|r| r.health.is_none()));
    assert!(
        h.state()
            .state
            .session
            .as_ref()
            .is_none_or(|a| a.session.exclusions().is_empty())
    );
    // Reopening the session brings its exclusions back (they also survive a restart).
    h.state_mut()
        .apply(&ctx, Command::OpenSession(session_dir.clone()));
    assert_eq!(
        h.state()
            .state
            .session
            .as_ref()
            .unwrap()
            .session
            .exclusions(),
        &kept
    );
    h.state_mut().apply(&ctx, Command::ClearExclusions);
    assert!(!file.exists(), "no exclusions, no file");
    // A damaged file is reported by name and ignored.
    std::fs::write(&file, "items = 3\n").unwrap();
    h.state_mut().apply(&ctx, Command::OpenSession(session_dir));
    assert!(
        h.state()
            .state
            .session
            .as_ref()
            .is_none_or(|a| a.session.exclusions().is_empty())
    );
    let log = &h.state().state.messages.log;
    assert!(
        log.iter()
            .any(|e| e.message.contains("no exclusions applied")
                && e.message.contains("exclusions.toml")),
        "{log:?}"
    );
}

//! The Health screen inside the workbench: check a faulty session, see the failed sensors,
//! exclude what the check suggests, and the next fit leaves it out.

use std::path::{Path, PathBuf};
use std::time::Duration;

use super::support::{harness, overlaps, persisted_in, step_until};
use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use magcal_core::health::{FindingKind, HealthReport};
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::{Session, SessionMeta};
use magcal_core::simulator::{SimConfig, simulate_session};
use magcal_gui::app::Workbench;
use magcal_gui::command::Command;
use magcal_gui::results::Stage;
use magcal_gui::settings::View;

/// A session named "faulty" in `parent`: the built-in protocol simulated with the standard
/// faults (sensors 5, 12 and 20, and a pose misplaced by 2 cm).
pub(super) fn faulty_session(parent: &Path) -> PathBuf {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        frames_per_step: Some(20),
        ..SimConfig::default().with_standard_faults()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    let dir = parent.join("faulty");
    let meta = SessionMeta {
        name: "faulty".into(),
        ..SessionMeta::default()
    };
    let mut session = Session::create(&dir, meta, &rig, &protocol).unwrap();
    simulated.append_to(&mut session).unwrap();
    dir
}

/// Opens the session at `dir` in a workbench persisted in `home`, runs the Health screen's
/// captures-only check as an operator would (its button) and waits for the report.
fn check_health_of(home: &Path, dir: &Path) -> (Harness<'static, Workbench>, HealthReport) {
    let mut h = harness(persisted_in(home));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut()
        .apply(&ctx, Command::OpenSession(dir.to_path_buf()));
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
    (h, report)
}

#[test]
fn health_check_finds_the_faults_and_its_exclusions_reach_the_fit() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = faulty_session(tmp.path());

    let (mut h, report) = check_health_of(tmp.path(), &dir);
    let ctx = h.ctx.clone();
    let failed: Vec<u32> = report
        .sensors
        .iter()
        .filter(|s| s.status == magcal_core::health::Severity::Fail)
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
        "What the fit estimated, left out or down-weighted ({})",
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
                .any(|f| matches!(f, magcal_gui::state::StepFlag::HealthOutlier { .. }))
        })
        .map(|(i, _)| i)
        .collect();
    // Pose 40 is step 42: the baselines at the start and before height 2 come first.
    assert_eq!(flagged, vec![42]);
    h.state_mut().apply(&ctx, Command::RecapturePose(40));
    assert_eq!(h.state().state.view, View::Protocol);
    assert_eq!(h.state().state.session.as_ref().unwrap().current_step, 42);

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
    let file = session_dir.join(magcal_core::session::EXCLUSIONS_FILE);
    let text = std::fs::read_to_string(&file).expect("exclusions saved with the session");
    assert_eq!(
        magcal_core::exclusions::SuggestedExclusions::from_toml_str(&text, "exclusions.toml")
            .unwrap(),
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
    // A damaged file is reported by name, and the session is not fitted as if it had none.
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
            .any(|e| e.message.contains("exclusions.toml: line 1, column 9")
                && e.message.contains("not fitted until it is fixed")),
        "{log:?}"
    );
}

/// The Health screen of a faulty, fitted session at 1024×700 and 1280×800, with the Help panel
/// open and closed: no part draws over another or under the Help panel, the array views keep
/// a usable size, headings stay horizontal, and the screen names the fit it was checked
/// against. `MAGCAL_HEALTH_PNG=dir` also writes each layout as a PNG to look at.
#[test]
fn the_health_screen_holds_at_small_windows_and_with_help_open() {
    use magcal_gui::dialog::DialogProvider;
    use magcal_gui::views::health::{Arrangement, MIN_VIEW_SIZE};

    let tmp = tempfile::tempdir().unwrap();
    let dir = faulty_session(tmp.path());
    let wb = Workbench::new(persisted_in(tmp.path()), DialogProvider::stub());
    let Some(mut h) =
        crate::shared::offscreen::test_harness([1024.0, 700.0], wb, |ui, wb: &mut Workbench| {
            wb.frame(ui)
        })
    else {
        return;
    };
    h.run_steps(2);
    h.state_mut().push(Command::OpenSession(dir));
    h.state_mut().push(Command::StartFit);
    assert!(
        step_until(&mut h, Duration::from_secs(120), |wb| wb
            .state
            .calibration()
            .is_some()
            && wb.state.tasks().is_none_or(|t| t.fit.is_none())),
        "{:?}",
        h.state().state.messages.log
    );
    h.state_mut().push(Command::Navigate(View::Health));
    h.state_mut().push(Command::RunHealthCheck);
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .results()
        .is_some_and(|r| r.health.is_some())
        && wb.state.tasks().is_none_or(|t| t.health.is_none())));
    // A sensor with findings selected, so the details show metrics, signal and convergence.
    h.state_mut().views.health.selected = Some(5);
    h.run_steps(3);
    let report = h
        .state()
        .state
        .results()
        .unwrap()
        .health_report()
        .unwrap()
        .clone();
    let checked = report.fit.as_ref().unwrap().source.clone();
    assert!(checked.starts_with("fit 1 ("), "{checked}");
    h.get_by_label(&format!("Checked against {checked}"));
    assert!(h.query_by_label_contains("Showing fit 1 ").is_some());
    assert!(h.query_by_label_contains("an earlier fit").is_none());

    let png_dir = std::env::var_os("MAGCAL_HEALTH_PNG").map(std::path::PathBuf::from);
    for (size, help) in [
        ([1024.0, 700.0], false),
        ([1024.0, 700.0], true),
        ([1280.0, 800.0], true),
        ([1280.0, 800.0], false),
    ] {
        if h.state().state.persisted.settings.show_help != help {
            h.state_mut().push(Command::ToggleHelp);
        }
        h.set_size(egui::vec2(size[0], size[1]));
        h.run_steps(4);
        let case = format!(
            "{}x{} help {}",
            size[0],
            size[1],
            if help { "open" } else { "closed" }
        );
        let l = h.state().views.health.layout;
        let parts = [
            ("top view", l.top_view),
            ("side view", l.side_view),
            ("details", l.details),
            ("flagged poses", l.actions),
            ("sensor table", l.table),
        ];
        for (name, rect) in parts {
            assert!(rect.is_positive(), "{case}: {name} not drawn ({rect:?})");
            assert!(rect.left() >= 0.0, "{case}: {name} {rect:?}");
        }
        assert_eq!(overlaps(&parts), Vec::<String>::new(), "{case}");
        for (name, rect) in &parts[..2] {
            assert!(
                rect.width() >= MIN_VIEW_SIZE[0] && rect.height() >= MIN_VIEW_SIZE[1],
                "{case}: {name} squashed to {rect:?}"
            );
        }
        assert!(l.table.width() >= 300.0, "{case}: table {:?}", l.table);
        // Nothing under the Help panel (or off the window).
        let right_edge = if help {
            h.get_by_label("Keyboard shortcuts").rect().left()
        } else {
            size[0]
        };
        for (name, rect) in parts {
            assert!(
                rect.right() <= right_edge,
                "{case}: {name} {rect:?} past {right_edge}"
            );
        }
        // Too narrow for side by side: the parts are stacked in a scrolling column (with the
        // details beside it while they fit).
        let wide = size[0] >= 1280.0 && !help;
        assert_eq!(
            l.arrangement == Arrangement::Wide,
            wide,
            "{case}: {:?}",
            l.arrangement
        );
        if l.arrangement != Arrangement::Stacked {
            assert!(
                l.details.width() >= 300.0,
                "{case}: details {:?}",
                l.details
            );
        }
        // Headings are laid out on one line, not wrapped a letter per line.
        for heading in [
            "Top view",
            "Side view, unrolled",
            "Flagged poses",
            "Findings",
            "Metrics",
        ] {
            let r = h.get_by_label(heading).rect();
            assert!(r.width() > 2.0 * r.height(), "{case}: `{heading}` {r:?}");
        }
        if help {
            for line in ["Keyboard shortcuts", "Screens"] {
                let r = h.get_by_label(line).rect();
                assert!(r.width() > 2.0 * r.height(), "{case}: `{line}` {r:?}");
            }
        }
        if let Some(dir) = &png_dir {
            let name = format!(
                "health-{}x{}-help-{}.png",
                size[0],
                size[1],
                if help { "open" } else { "closed" }
            );
            crate::shared::offscreen::save_png(&mut h, &dir.join(&name)).unwrap();
            // And the whole scrolling column, in a window as tall as it.
            h.set_size(egui::vec2(size[0], 1700.0));
            h.run_steps(4);
            let tall = name.replace(".png", "-tall.png");
            crate::shared::offscreen::save_png(&mut h, &dir.join(tall)).unwrap();
        }
    }

    // A later fit: the report says it was checked against the earlier one.
    h.state_mut().push(Command::StartFit);
    assert!(step_until(&mut h, Duration::from_secs(120), |wb| wb
        .state
        .tasks()
        .is_none_or(|t| t.fit.is_none())
        && wb.state.session.as_ref().is_some_and(|a| a
            .session
            .fits()
            .get(2)
            .is_some())));
    h.run_steps(3);
    assert!(h.query_by_label_contains("Showing fit 2 ").is_some());
    assert!(
        h.query_by_label_contains(&format!("checked against {checked}, an earlier fit"))
            .is_some()
    );
}

#[test]
fn a_drifting_sensor_is_a_finding_on_the_health_screen_and_the_fit_says_the_drift() {
    let tmp = tempfile::tempdir().unwrap();
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        frames_per_step: Some(20),
        test_poses: 0,
        ..SimConfig::default()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    let dir = tmp.path().join("drifting");
    let meta = SessionMeta {
        name: "drifting".into(),
        ..SessionMeta::default()
    };
    let mut session = Session::create(&dir, meta, &rig, &protocol).unwrap();
    // The boards warm up: every offset moves 12 counts per axis over the session, sensor 9's
    // ten times as much; ten seconds a capture.
    let last = (simulated.captures.captures.len() - 1) as f64;
    for (i, (mut capture, step)) in simulated
        .captures
        .captures
        .into_iter()
        .zip(simulated.steps)
        .enumerate()
    {
        let f = i as f64 / last;
        for (ch, v) in capture.mean_counts.iter_mut().enumerate() {
            *v += f * if ch / 3 == 8 { 120.0 } else { 12.0 };
        }
        capture.t_s = Some(10.0 * i as f64);
        session.append_capture(step, capture).unwrap();
    }
    drop(session);

    let (mut h, report) = check_health_of(tmp.path(), &dir);
    let ctx = h.ctx.clone();
    let drifting: Vec<u32> = report
        .sensors
        .iter()
        .filter(|s| s.worst(magcal_core::health::FindingKind::Drift).is_some())
        .map(|s| s.id)
        .collect();
    assert_eq!(drifting, vec![9]);
    // The check's line under the summary, and the sensor's drift in the table.
    h.get_by_label(&report.drift.describe());
    let drift_ut = report.sensor(9).unwrap().drift.unwrap().magnitude_ut;
    assert!(
        (drift_ut - 120.0 * 3f64.sqrt() / 60.8).abs() < 0.05,
        "{drift_ut}"
    );
    assert!(h.query_all_by_label(&format!("{drift_ut:.3}")).count() >= 1);
    assert!(
        h.query_all_by_label("drift").count() >= 1,
        "the finding in the table"
    );
    // The sensor's details: the finding's sentence and its drift against its peers'.
    h.get_by_label("Sensor 9").click();
    h.run_steps(2);
    let finding = report
        .sensor(9)
        .unwrap()
        .findings
        .iter()
        .find(|f| f.kind == magcal_core::health::FindingKind::Drift)
        .unwrap();
    assert!(finding.message.starts_with("Sensor 9's offset drifted"));
    h.get_by_label(&finding.message);
    let median = report.drift.median_ut.unwrap();
    assert!(
        h.query_all_by_label_contains(&format!("peers' median {median:.3} µT"))
            .count()
            >= 1
    );

    // The Fit screen's result says how the offsets drifted, the line `magcal fit` prints.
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
    h.state_mut().apply(&ctx, Command::Navigate(View::Fit));
    h.run_steps(2);
    let input = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .fit_input()
        .unwrap();
    let line = input
        .input
        .drift
        .as_ref()
        .expect("two baselines: drift information")
        .describe(&rig.sensor_ids());
    assert!(
        line.contains("largest 3.4") && line.contains("at sensor 9"),
        "{line}"
    );
    h.get_by_label(&line);
}

/// SPEC §13.1, exclusions on the health report: a sensor whose mount moved beyond the tolerance, excluded and refitted
/// without it, is shown as "excluded: moved … (findings before exclusion: …)", never as "ok";
/// the stale note after the exclusion says what changed, and the check names the active fit.
#[test]
fn an_excluded_moved_sensor_says_why_and_the_stale_note_says_what_changed() {
    let tmp = tempfile::tempdir().unwrap();
    let truth_rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        frames_per_step: Some(10),
        test_poses: 0,
        // Mounts close to nominal, but for the one below.
        position_sigma_m: 0.001,
        ..SimConfig::default()
    };
    let simulated = simulate_session(&truth_rig, &protocol, &config);
    // The rig file puts sensor 12 30 mm from where it sits, beyond the 20 mm mounting
    // tolerance: the fit finds it moved.
    let mut rig = truth_rig.clone();
    let index = rig.sensors.iter().position(|s| s.id == 12).unwrap();
    rig.sensors[index].position_m.x += 0.030;
    let dir = tmp.path().join("moved");
    let mut session = Session::create(&dir, SessionMeta::default(), &rig, &protocol).unwrap();
    simulated.append_to(&mut session).unwrap();
    drop(session);

    let (mut h, _) = check_health_of(tmp.path(), &dir);
    let ctx = h.ctx.clone();
    let fitted = |wb: &Workbench, n: usize| {
        wb.state
            .tasks()
            .is_none_or(|t| t.fit.is_none() && t.health.is_none())
            && wb
                .state
                .session
                .as_ref()
                .is_some_and(|a| a.session.fits().fits.len() == n)
    };
    h.state_mut().apply(&ctx, Command::StartFit);
    assert!(step_until(&mut h, Duration::from_secs(120), |wb| fitted(
        wb, 1
    )));
    h.state_mut().apply(&ctx, Command::Navigate(View::Health));
    h.run_steps(2);
    h.get_by_label_contains("Check against the active fit (fit 1, ")
        .click();
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .results()
        .is_some_and(
            |r| r.health.is_some() && !r.is_stale(Stage::Health)
        )));
    h.run_steps(2);
    let moved = |wb: &Workbench| {
        wb.state
            .results()
            .and_then(|r| r.health_report())
            .and_then(|r| r.sensor(12))
            .is_some_and(|s| s.worst(FindingKind::Moved).is_some())
    };
    assert!(moved(h.state()), "the check finds sensor 12 moved");
    h.get_by_label("Sensor 12").click();
    h.run_steps(2);
    h.get_by_label("Exclude sensor 12").click();
    h.run_steps(3);
    // The stale note says what changed.
    h.get_by_label("▲ stale: sensor 12 excluded since fit 1 — refit, then check again");
    let reason = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .exclusions()
        .items[0]
        .reason
        .clone();
    assert!(
        reason.starts_with("moved ")
            && reason.contains("mm beyond the 20 mm tolerance (findings before exclusion: ")
            && reason.contains(" moved "),
        "{reason}"
    );

    // Refit without it and check again: it is "excluded", with what it was found to be.
    h.state_mut().apply(&ctx, Command::StartFit);
    assert!(step_until(&mut h, Duration::from_secs(120), |wb| fitted(
        wb, 2
    )));
    h.state_mut().apply(&ctx, Command::Navigate(View::Health));
    h.run_steps(2);
    h.get_by_label_contains("Check against the active fit (fit 2, ")
        .click();
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .results()
        .is_some_and(
            |r| r.health.is_some() && !r.is_stale(Stage::Health)
        )));
    h.run_steps(2);
    assert!(
        !moved(h.state()),
        "the fit without it finds nothing of its own"
    );
    h.get_by_label("Sensor 12").click();
    h.run_steps(2);
    h.get_by_label(&format!("excluded: {reason}"));
    assert!(
        h.query_by_label("No findings: this sensor looks healthy.")
            .is_none()
    );
    assert!(h.query_by_label("ok (excl.)").is_none());
}

/// Before the first check the screen points at the button that is there: its label names the
/// active fit ("Check against the active fit (fit N, …)"), so a hint naming "Check health"
/// sent the operator looking for a button that does not exist.
#[test]
fn before_a_check_the_hint_points_at_the_button_that_is_there() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(crate::shared::demo::demo_session(dir.path(), 10).unwrap());
    crate::shared::demo::fitted_demo(&mut h).unwrap();
    h.state_mut().push(Command::Navigate(View::Health));
    h.run_steps(3);
    h.get_by_label_contains("Check against the active fit (fit ");
    h.get_by_label("No health report yet: press the Check button above.");
    assert!(h.query_by_label_contains("press Check health").is_none());
}

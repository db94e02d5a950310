//! A whole simulated session through the UI: create, capture every step (button and Space),
//! resume after a restart, fit, cancel a fit.

use std::time::Duration;

use super::support::{harness, persisted_in, step_until, write_fast_protocol};
use egui_kittest::kittest::Queryable;
use magcal_core::session::{Session, StepState};
use magcal_gui::dialog::DialogPurpose;
use magcal_gui::settings::View;

/// Creates a session with the fast protocol through the start screen.
pub(super) fn start_session(
    h: &mut egui_kittest::Harness<'static, magcal_gui::app::Workbench>,
    dir: &std::path::Path,
) {
    let protocol = write_fast_protocol(dir, 4);
    h.state_mut()
        .dialogs
        .provider
        .set_answer(DialogPurpose::ProtocolFile, protocol);
    h.run_steps(2);
    // The protocol "Choose…" button is the second of its name on the form (rig is first).
    let buttons = h.get_all_by_label("Choose…").collect::<Vec<_>>();
    assert!(buttons.len() >= 2);
    buttons[1].click();
    h.run_steps(3);
    assert!(
        !h.state()
            .state
            .persisted
            .new_session
            .protocol_path
            .is_empty(),
        "{:?}",
        h.state().state.messages.log
    );
    h.get_by_label("Create session").click();
    h.run_steps(3);
    assert_eq!(h.state().state.view, View::Protocol);
}

/// How long a condition may take on a loaded 2-core machine; one that holds returns at once.
const DEADLINE: Duration = Duration::from_secs(300);

fn captured(wb: &magcal_gui::app::Workbench) -> usize {
    wb.state.session.as_ref().map_or(0, |a| a.captured_count())
}

#[test]
fn capture_every_step_resume_fit_and_cancel() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    start_session(&mut h, dir.path());
    let steps = h.state().state.session.as_ref().unwrap().step_count();
    assert_eq!(
        steps, 103,
        "baseline, 99 poses with a baseline between the heights, final baseline"
    );

    // The first steps with the Capture button, the next ones with Space.
    for k in 0..3 {
        h.get_by_label("Capture").click();
        assert!(
            step_until(&mut h, DEADLINE, |wb| captured(wb) == k + 1),
            "capture {k}: {:?}",
            h.state().state.messages.log
        );
    }
    for k in 3..10 {
        h.key_press(egui::Key::Space);
        assert!(step_until(&mut h, DEADLINE, |wb| captured(wb) == k + 1));
    }
    let session_dir = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .dir()
        .to_path_buf();
    assert_eq!(h.state().state.session.as_ref().unwrap().current_step, 10);

    // Restart: a new workbench with the persisted state resumes at the first missing step.
    let persisted = h.state().state.persisted.clone();
    drop(h);
    assert_eq!(
        Session::open(&session_dir).unwrap().next_missing_step(),
        Some(10)
    );
    let mut h = harness(persisted);
    h.run_steps(3);
    {
        let active = h
            .state()
            .state
            .session
            .as_ref()
            .expect("last session reopened");
        assert_eq!(active.session.dir(), session_dir);
        assert_eq!(active.current_step, 10);
        assert_eq!(active.captured_count(), 10);
    }
    // Reopening reconnects the source the session last used (the test's fast simulator).
    assert_eq!(
        h.state().state.source.as_ref().map(|a| a.choice.clone()),
        Some(persisted_in(dir.path()).new_session.source),
        "{:?}",
        h.state().state.messages.log
    );
    // The source's thread opens its raw log when it starts, so the reconnection's log appears
    // some time after the UI reconnected it.
    let raw_logs = || std::fs::read_dir(session_dir.join("raw")).map_or(0, |d| d.count());
    assert!(
        step_until(&mut h, DEADLINE, |_| raw_logs() >= 2),
        "one raw log per connection, got {} after {DEADLINE:?}",
        raw_logs()
    );

    // Skip one step, then capture the rest with auto-capture.
    h.get_by_label("Skip ▶").click();
    h.run_steps(2);
    assert_eq!(
        h.state().state.session.as_ref().unwrap().step_states[10],
        StepState::Skipped
    );
    h.get_by_label("Auto-capture when stable").click();
    h.run_steps(2);
    assert!(h.state().state.auto_capture());
    // However slow a loaded machine makes the captures, each one comes: a stall is a minute
    // without a new capture.
    let mut done = captured(h.state());
    while done < steps - 1 {
        assert!(
            step_until(&mut h, Duration::from_secs(60), |wb| captured(wb) != done),
            "auto-capture stalled at {done} of {}: {:?}",
            steps - 1,
            h.state().state.messages.log
        );
        done = captured(h.state());
    }
    assert_eq!(done, steps - 1);
    let reopened = Session::open(&session_dir).unwrap();
    assert_eq!(reopened.next_missing_step(), None);
    assert_eq!(reopened.effective_captures().captures.len(), steps - 1);

    // Fit (joint), then a paper fit cancelled while it runs.
    h.get_by_label("Fit").click();
    h.run_steps(2);
    // The bundle method's loss and pose tolerance are set on the screen.
    h.get_by_value("huber").click();
    h.run_steps(2);
    h.get_by_label("cauchy").click();
    h.run_steps(2);
    assert_eq!(
        h.state().state.persisted.settings.robust_loss.name(),
        "cauchy"
    );
    h.get_by_label("Run fit").click();
    assert!(step_until(&mut h, DEADLINE, |wb| wb
        .state
        .calibration()
        .is_some()));
    let rms = h.state().state.calibration().unwrap().rms_counts();
    assert!(rms < 5.0, "rms residual {rms} counts");
    let robust = h.state().state.calibration().unwrap().robust.clone();
    assert_eq!(robust.map(|r| r.loss.name()), Some("cauchy"));

    // The evaluation runs after the fit; the error maps show the paper's table.
    assert!(
        step_until(&mut h, DEADLINE, |wb| wb
            .state
            .results()
            .is_some_and(|r| r.current_evaluation().is_some())),
        "{:?}",
        h.state().state.messages.log
    );
    h.get_by_label("Error maps").click();
    h.run_steps(3);
    h.get_by_label("position after, mm");
    h.get_by_label("direction before, °");
    let all = h
        .state()
        .state
        .results()
        .and_then(|r| r.current_evaluation())
        .unwrap();
    let e = all.calibration_poses.as_ref().unwrap();
    assert!(all.held_out.is_none(), "the session has no test captures");
    let (before, after) = (e.before.summary, e.after.summary);
    eprintln!("{}", magcal_core::evaluation::format_table(e));
    let baselines = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .protocol
        .steps
        .iter()
        .filter(|s| s.kind == magcal_core::protocol::StepKind::Baseline)
        .count();
    assert_eq!(
        after.points,
        steps - baselines - 1,
        "every pose located (baselines and the skip aside)"
    );
    assert!(
        after.mean_position_3d_mm < before.mean_position_3d_mm,
        "calibration helps: {} mm after vs {} mm before",
        after.mean_position_3d_mm,
        before.mean_position_3d_mm
    );
    // The height tabs switch the map.
    h.get_by_label("y = 180 mm").click();
    h.run_steps(2);
    assert_eq!(h.state().views.error_maps.group, 1);

    // Export with the dialogs stubbed to a temp folder.
    let out = dir.path().join("export");
    let bundle_path = out.join("bundle.toml");
    let report_dir = out.join("report");
    {
        let provider = &mut h.state_mut().dialogs.provider;
        provider.set_answer(DialogPurpose::SaveBundle, bundle_path.clone());
        provider.set_answer(DialogPurpose::SaveReport, report_dir.clone());
    }
    std::fs::create_dir_all(&out).unwrap();
    h.get_by_label("Export").click();
    h.run_steps(2);
    h.get_by_label("Save bundle…").click();
    h.run_steps(3);
    let bundle =
        magcal_core::bundle::CalibrationBundle::load(&bundle_path).expect("bundle written");
    assert_eq!(bundle.sensors.len(), 32);
    // The Cramér–Rao map is computed after every fit; the report includes it.
    assert!(step_until(&mut h, DEADLINE, |wb| wb
        .state
        .results()
        .is_some_and(|r| r.current_cramer_rao().is_some())));
    h.get_by_label("Write report…").click();
    assert!(
        step_until(&mut h, DEADLINE, |wb| wb
            .state
            .tasks()
            .is_none_or(|t| t.report.is_none())
            && wb.state.results().map_or(0, |r| r.exported.len()) > 1),
        "{:?}",
        h.state().state.messages.log
    );
    // One self-contained HTML file, the same report `magcal report` writes.
    let report = report_dir.with_extension("html");
    let html = std::fs::read_to_string(&report).expect("report.html written");
    for (_, heading) in magcal_report::html::SECTIONS {
        assert!(html.contains(heading), "no `{heading}` section");
    }
    // The workbench has this fit's history: the convergence section draws it.
    assert!(
        html.contains("this fit, as it ran in the workbench"),
        "convergence from the fit"
    );
    assert!(html.contains("<svg"), "figures inline");
    assert!(!html.contains(" src=\""), "nothing loaded from outside");
    // The bundle fit moved the poses; the report says what it left out or down-weighted.
    assert!(
        html.contains("Left out or down-weighted"),
        "robustness section"
    );
    assert!(!html.contains("NaN"));
    // The written files are listed.
    h.get_by_label(&bundle_path.display().to_string());
    // Without a dialog: into the session folder, never over an earlier bundle.
    for _ in 0..2 {
        h.get_by_label("Save into the session folder").click();
        h.run_steps(3);
    }
    let bundles: Vec<String> = std::fs::read_dir(&session_dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("bundle") && n.ends_with(".toml"))
        .collect();
    assert_eq!(bundles.len(), 2, "{bundles:?}");
    for name in &bundles {
        magcal_core::bundle::CalibrationBundle::load(&session_dir.join(name)).expect("a bundle");
    }

    // Track with the calibration: fixes arrive for the live frames.
    h.get_by_label("Track").click();
    h.run_steps(2);
    h.get_by_label("Track with this calibration").click();
    h.run_steps(2);
    // The last step was the final baseline (magnet removed): put the magnet back.
    h.get_by_label("Move the virtual magnet").click();
    h.run_steps(2);
    let placed = {
        let a = h.state().state.session.as_ref().unwrap();
        a.session.protocol.steps[a.current_step]
            .pose
            .expect("a pose step")
    };
    // Frames from before the move (no magnet) may still be queued for the tracker; the trail
    // holds the converged fixes since the magnet was last seen away, so 20 of them are fixes
    // of the placed magnet however long the queue took to drain.
    let tracked = step_until(&mut h, DEADLINE, |wb| {
        wb.state
            .tracker
            .as_ref()
            .is_some_and(|t| t.trail.len() > 20)
    });
    {
        let t = h.state().state.tracker.as_ref().expect("still tracking");
        assert!(
            tracked,
            "no 20 converged fixes in a row in {DEADLINE:?}: {} frames located, {} without a magnet, \
             {} not converged, {} skipped, last error {:?}",
            t.fixes, t.no_magnet, t.not_converged, t.skipped_frames, t.last_error
        );
        let fix = t.latest.as_ref().unwrap();
        assert!(fix.converged, "{fix:?}");
        let error_mm = (fix.pose.position_m - placed.position_m).norm() * 1e3;
        assert!(
            error_mm < 5.0,
            "tracked {error_mm:.2} mm from the placed pose"
        );
    }
    h.get_by_label("Stop tracking").click();
    h.run_steps(2);
    assert!(h.state().state.tracker.is_none());
    h.get_by_label("Fit").click();
    h.run_steps(2);

    h.state_mut().state.persisted.settings.fit_method = magcal_core::calibration::Method::Paper;
    h.state_mut().state.persisted.settings.fit_iterations = 5000;
    h.run_steps(1);
    h.get_by_label("Run fit").click();
    h.run_steps(2);
    assert!(
        h.state().state.tasks().is_some_and(|t| t.fit.is_some()),
        "the paper fit runs"
    );
    // While it runs the convergence plots follow the worker's history, not the old result.
    assert!(step_until(&mut h, DEADLINE, |wb| wb
        .state
        .tasks()
        .and_then(|t| t.fit.as_ref())
        .is_some_and(|job| job.history.len() > 3)));
    h.run_steps(1);
    h.get_by_label_contains("paper fit running:");
    h.get_by_label_contains("Position change from the start (mm");
    {
        let wb = h.state();
        let job = wb.state.tasks().and_then(|t| t.fit.as_ref()).unwrap();
        let sensor = wb.views.fit.sensor;
        let x_mm: Vec<f64> = job
            .history
            .iter()
            .filter_map(|r| r.params_of(sensor).map(|p| p.position_m.x * 1e3))
            .collect();
        assert_eq!(
            x_mm.len(),
            job.history.len(),
            "every record has the drawn sensor"
        );
        assert!(
            x_mm.windows(2).any(|w| w[0] != w[1]),
            "the live position curve moves: {x_mm:?}"
        );
    }
    h.get_by_label("Cancel fit").click();
    assert!(step_until(&mut h, DEADLINE, |wb| wb
        .state
        .tasks()
        .is_none_or(|t| t.fit.is_none())));
    let summary = h
        .state()
        .state
        .results()
        .and_then(|r| r.fit_summary.clone())
        .unwrap_or_default();
    assert!(summary.contains("cancelled"), "{summary}");
    // The earlier result (the default method's) is kept.
    assert_eq!(
        h.state().state.calibration().map(|c| c.method),
        Some(magcal_core::calibration::Method::default())
    );
}

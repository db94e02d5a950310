//! One session, one truth: auto-capture belongs to the open session, results go
//! stale by stage and say so, every shortcut comes from the one command table that Help shows,
//! and the GUI flags saturation by the core's rails rule.

use std::sync::Arc;
use std::time::Duration;

use super::support::{harness, persisted_in, step_until};
use crate::shared::demo::{demo_session, fitted_demo};
use crossbeam_channel::Receiver;
use egui_kittest::kittest::Queryable;
use magcal_core::acquisition::capture::clipped_channels;
use magcal_core::acquisition::frame::Frame;
use magcal_core::acquisition::source::{
    FrameSource, LinkState, SourceRequest, SourceStats, SourceStatus,
};
use magcal_core::captures::Capture;
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::{RAIL_MARGIN_COUNTS, Rig};
use magcal_core::session::{Session, SessionMeta};
use magcal_gui::command::Command;
use magcal_gui::results::{STALE_AFTER_FIT, Stage};
use magcal_gui::settings::{Persisted, SourceChoice, View};
use magcal_gui::state::{ActiveSession, StepFlag};
use magcal_gui::ui_command::UiCommand;

fn auto_capture_on(wb: &magcal_gui::app::Workbench) -> bool {
    wb.state.auto_capture()
}

fn captured(wb: &magcal_gui::app::Workbench) -> usize {
    wb.state.session.as_ref().map_or(0, |a| a.captured_count())
}

#[test]
fn auto_capture_is_off_whenever_a_session_opens() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    h.get_by_label("Create session").click();
    h.run_steps(3);
    assert_eq!(h.state().state.view, View::Protocol);
    assert!(
        !auto_capture_on(h.state()),
        "a new session starts without it"
    );
    let first = h.state().state.persisted.recent_sessions[0].clone();

    // On for this session (the A key of the command table)…
    let a = UiCommand::ToggleAutoCapture.shortcut().unwrap();
    h.key_press_modifiers(a.modifiers, a.logical_key);
    h.run_steps(2);
    assert!(auto_capture_on(h.state()));
    assert!(
        step_until(&mut h, Duration::from_secs(20), |wb| captured(wb) >= 1),
        "auto-capture captured nothing: {:?}",
        h.state().state.messages.log
    );

    // …but not for the next one, nor for this one opened again.
    let mut form = h.state().state.persisted.new_session.clone();
    form.name = "second".into();
    h.state_mut().push(Command::CreateSession(form));
    h.run_steps(3);
    assert_ne!(h.state().state.persisted.recent_sessions[0], first);
    assert!(
        !auto_capture_on(h.state()),
        "it carried over to a new session"
    );
    h.state_mut().push(Command::SetAutoCapture(true));
    h.run_steps(2);
    assert!(auto_capture_on(h.state()));
    h.state_mut().push(Command::OpenSession(first.clone()));
    h.run_steps(3);
    assert_eq!(
        h.state().state.session.as_ref().map(|a| a.session.dir()),
        Some(first.as_path())
    );
    assert!(!auto_capture_on(h.state()), "reopening turned it back on");

    // A restart with the state an older version persisted (auto-capture on in the settings)
    // reopens the session and reconnects its source, and captures nothing by itself.
    let mut stored = serde_json::to_value(&h.state().state.persisted).unwrap();
    stored["settings"]["auto_capture"] = serde_json::Value::Bool(true);
    let persisted: Persisted = serde_json::from_value(stored).unwrap();
    drop(h);
    let mut h = harness(persisted);
    h.run_steps(3);
    let before = captured(h.state());
    assert!(before >= 1, "the session's earlier capture is there");
    assert!(
        h.state().state.session.is_some(),
        "the last session reopened"
    );
    assert!(h.state().state.source.is_some(), "its source reconnected");
    assert!(!auto_capture_on(h.state()));
    // Nobody at the bench: two seconds of stable frames and still no capture.
    assert!(!step_until(&mut h, Duration::from_secs(2), |wb| captured(
        wb
    ) > before));
    assert!(h.state().state.source.as_ref().unwrap().run.is_none());
}

#[test]
fn a_new_fit_marks_health_and_evaluation_stale_visibly() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(demo_session(dir.path(), 10).unwrap());
    fitted_demo(&mut h).unwrap();
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::RunHealthCheck);
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .results()
        .is_some_and(|r| r.health.is_some())));
    h.state_mut().push(Command::Navigate(View::Health));
    h.run_steps(3);
    let stale_label = format!("▲ {STALE_AFTER_FIT}");
    assert!(
        h.query_by_label(&stale_label).is_none(),
        "fresh health is not stale"
    );
    let first_fit = Arc::clone(
        &h.state()
            .state
            .results()
            .unwrap()
            .fit
            .as_ref()
            .unwrap()
            .value
            .result
            .clone()
            .unwrap(),
    );

    // A new fit: the health report (checked against the first fit) and the evaluation are
    // stale until rerun.
    h.state_mut().apply(&ctx, Command::StartFit);
    assert!(step_until(&mut h, Duration::from_secs(120), |wb| wb
        .state
        .results()
        .is_some_and(|r| !r.earlier_fits.is_empty())));
    // The evaluation of the new fit started by itself; stop it to look at the stale one.
    h.state_mut()
        .state
        .session
        .as_mut()
        .unwrap()
        .tasks
        .evaluation = None;
    let results = h.state().state.results().unwrap();
    assert_eq!(results.staleness(Stage::Health), Some(STALE_AFTER_FIT));
    assert_eq!(results.staleness(Stage::Evaluation), Some(STALE_AFTER_FIT));
    assert!(results.current_evaluation().is_none());
    assert_eq!(results.staleness(Stage::Fit), None);
    // The report is drawn with the fit it was checked against, not the new one.
    let record = &results.health.as_ref().unwrap().value;
    let checked_with = record.calibration.as_ref().unwrap();
    assert!(Arc::ptr_eq(checked_with, &first_fit));
    let active_fit = results.fit.as_ref().unwrap().value.result.as_ref().unwrap();
    assert!(!Arc::ptr_eq(checked_with, active_fit));

    h.run_steps(2);
    h.get_by_label(&stale_label);
    h.state_mut().push(Command::Navigate(View::ErrorMaps));
    h.run_steps(3);
    h.get_by_label(&stale_label);
    h.state_mut().push(Command::Navigate(View::Export));
    h.run_steps(3);
    assert!(
        h.query_by_label(&stale_label).is_none(),
        "nothing exported yet"
    );

    // Rerun: current again, and the marks go.
    h.state_mut().apply(&ctx, Command::RunHealthCheck);
    h.state_mut().apply(&ctx, Command::Evaluate);
    assert!(step_until(&mut h, Duration::from_secs(120), |wb| {
        let r = wb.state.results().unwrap();
        !r.is_stale(Stage::Health) && !r.is_stale(Stage::Evaluation)
    }));
    h.state_mut().push(Command::Navigate(View::Health));
    h.run_steps(3);
    assert!(h.query_by_label(&stale_label).is_none());

    // Both fits are kept in the session; the first made active again is a change of fit.
    let active = h.state().state.session.as_ref().unwrap();
    let fits = active.session.fits();
    assert_eq!(fits.fits.len(), 2);
    assert_eq!(fits.active, Some(2));
    h.state_mut().apply(&ctx, Command::ActivateFit(1));
    let results = h.state().state.results().unwrap();
    assert_eq!(results.fit.as_ref().unwrap().value.id, Some(1));
    assert!(
        results.calibration().is_some(),
        "this window's fit keeps its result"
    );
    assert_eq!(results.staleness(Stage::Health), Some(STALE_AFTER_FIT));
    assert_eq!(results.staleness(Stage::Fit), None, "same captures");

    // Reopening the session restores its active fit (as its bundle), current.
    let dir = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .dir()
        .to_path_buf();
    h.state_mut().apply(&ctx, Command::CloseSession);
    assert!(!h.state().state.has_fit());
    h.state_mut().apply(&ctx, Command::OpenSession(dir));
    let results = h.state().state.results().unwrap();
    let restored = &results.fit.as_ref().unwrap().value;
    assert_eq!(restored.id, Some(1));
    assert!(restored.result.is_none());
    assert_eq!(results.staleness(Stage::Fit), None);
    assert!(results.fit_summary.as_ref().unwrap().contains("restored"));
    // Work that needs only the bundle runs on it.
    h.state_mut().apply(&ctx, Command::Evaluate);
    assert!(step_until(&mut h, Duration::from_secs(120), |wb| wb
        .state
        .results()
        .is_some_and(|r| r.current_evaluation().is_some())));
    assert!(
        h.state().state.messages.last_error().is_none(),
        "{:?}",
        h.state().state.messages.log
    );
}

#[test]
fn every_screen_shortcut_comes_from_the_table_help_shows() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    // Backwards so each press changes the screen (the harness starts on Start).
    for view in View::ALL.into_iter().rev() {
        let key = UiCommand::Show(view).shortcut().unwrap();
        h.key_press_modifiers(key.modifiers, key.logical_key);
        h.run_steps(2);
        assert_eq!(
            h.state().state.view,
            view,
            "{} did not show {view:?}",
            UiCommand::Show(view).keys_text()
        );
    }
    assert_eq!(UiCommand::Show(View::Health).keys_text(), "Ctrl+8");

    // Help (its own key) lists every command of the same table, keys and label.
    let f1 = UiCommand::ToggleHelp.shortcut().unwrap();
    h.key_press_modifiers(f1.modifiers, f1.logical_key);
    h.run_steps(3);
    assert!(h.state().state.persisted.settings.show_help);
    for command in UiCommand::with_keys() {
        assert!(
            h.query_all_by_label(&command.keys_text()).next().is_some(),
            "Help does not list {}",
            command.keys_text()
        );
        assert!(
            h.query_all_by_label(&command.label()).next().is_some(),
            "Help does not list {:?}",
            command.label()
        );
    }
    // The shortcuts only Help used to list, and the eighth screen, are handled.
    let log = UiCommand::ToggleLog.shortcut().unwrap();
    h.key_press_modifiers(log.modifiers, log.logical_key);
    h.run_steps(2);
    assert!(h.state().state.persisted.settings.show_log);
}

/// Sends the frames it is given; always streaming.
struct FixedSource {
    frames: Receiver<Frame>,
}

impl FrameSource for FixedSource {
    fn frames(&self) -> &Receiver<Frame> {
        &self.frames
    }
    fn status(&self) -> SourceStatus {
        SourceStatus {
            state: LinkState::Streaming,
            stats: SourceStats::default(),
            description: "fixed".into(),
        }
    }
    fn request(&self, _: SourceRequest) {}
    fn sensor_count(&self) -> usize {
        32
    }
}

#[test]
fn saturation_uses_the_core_rails_rule() {
    let adc = Rig::default_rig().readout;
    let max = adc.max_counts();
    // Channel 0: 12 counts below the top rail (the GUI used to flag it at 16, the core at 10),
    // channel 1: at the core's margin, channel 2: 12 above the bottom rail, 3: at the bottom.
    let mut counts = vec![32_768.0; 96];
    counts[0] = max - 12.0;
    counts[1] = max - RAIL_MARGIN_COUNTS;
    counts[2] = 12.0;
    counts[3] = RAIL_MARGIN_COUNTS;
    let core: Vec<usize> = (0..96).filter(|&c| adc.is_at_rail(counts[c])).collect();
    assert_eq!(core, vec![1, 3]);
    assert_eq!(clipped_channels(counts.iter().copied(), &adc), core);

    // The live view's saturated channels.
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let (tx, rx) = crossbeam_channel::bounded(16);
    h.state_mut().attach_source(
        SourceChoice::Serial {
            port: "/dev/fixed".into(),
            baud: 921_600,
        },
        Box::new(FixedSource { frames: rx }),
    );
    tx.send(Frame {
        seq: 0,
        device_time_us: 0,
        counts: counts.iter().map(|&c| c as u16).collect(),
    })
    .unwrap();
    h.run_steps(2);
    let live = &h.state().state.source.as_ref().unwrap().live;
    assert_eq!(live.saturated_channels, core, "the live view");

    // The protocol list's flag on a captured step (means at the same counts).
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let meta = SessionMeta {
        name: "rails".into(),
        ..SessionMeta::default()
    };
    let mut session = Session::create(&dir.path().join("rails"), meta, &rig, &protocol).unwrap();
    session
        .append_capture(
            Some(1),
            Capture {
                kind: StepKind::Pose,
                pose: protocol.steps[1].pose,
                n_frames: 10,
                mean_counts: counts.clone(),
                std_counts: Some(vec![1.5; 96]),
                t_s: None,
            },
        )
        .unwrap();
    let active = ActiveSession::new(session);
    assert_eq!(
        active.flags[1],
        vec![StepFlag::Saturated { channels: core }],
        "the step flag"
    );
}

#[test]
fn closing_a_session_does_not_wait_for_its_tasks() {
    let dir = tempfile::tempdir().unwrap();
    let mut persisted = demo_session(dir.path(), 10).unwrap();
    // A fit that runs for minutes unless cancelled.
    persisted.settings.fit_method = magcal_core::calibration::Method::Paper;
    persisted.settings.fit_iterations = 100_000;
    let mut h = harness(persisted);
    h.run_steps(3);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::StartFit);
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .tasks()
        .and_then(|t| t.fit.as_ref())
        .is_some_and(|f| !f.history.is_empty())));
    h.state_mut().apply(&ctx, Command::RunHealthCheck);
    assert_eq!(
        h.state().state.tasks().unwrap().running(),
        vec!["fit-worker", "health-check"]
    );
    // The health check cannot be stopped part-way and the fit is mid-iteration: dropping them
    // with the session detaches their threads instead of joining them on the UI thread.
    let start = std::time::Instant::now();
    h.state_mut().apply(&ctx, Command::CloseSession);
    let took = start.elapsed();
    assert!(took < Duration::from_millis(250), "closing took {took:?}");
    assert!(h.state().state.session.is_none());
    h.run_steps(3);
    assert!(h.state().state.messages.last_error().is_none());
}

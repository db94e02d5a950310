//! Freehand in the workbench (SPEC §5.2, §5.3, §6.2): the protocol offered on Start, a
//! freehand step recorded live from the simulator (frames kept and filed as they come), the
//! coverage view with the core's quality figure, the freehand fit from the Fit screen, and
//! the Check tab on Health naming a sensor of a changed array. Sessions are made with the core
//! simulator's freehand recording.

use std::time::Duration;

use egui_kittest::kittest::{NodeT, Queryable};
use magcal_core::bundle::CalibrationBundle;
use magcal_core::calibration::freehand::{FreehandOptions, locate_frames};
use magcal_core::calibration::{CalibrationInput, FitOptions, calibrate};
use magcal_core::freehand::Coverage;
use magcal_core::freehand_path::{FreehandPath, HAND_FREQUENCY_HZ, simulate_freehand};
use magcal_core::model::ArrayModel;
use magcal_core::protocol::{BUILTIN_PROTOCOLS, FreehandSettings, Protocol, StepKind};
use magcal_core::rig::{DEFAULT_RIG_TOML, Rig};
use magcal_core::session::{Session, SessionMeta};
use magcal_core::simulator::{SimConfig, Truth, simulate_session, write_simulated};
use magcal_gui::command::Command;
use magcal_gui::freehand::FreehandCommand;
use magcal_gui::settings::{SourceChoice, View};

use super::support::{harness, persisted_in, step_until};

/// The built-in ring with its magnet as the 6 × 10 mm cylinder it is (as the core's tests).
fn cylinder_rig() -> Rig {
    let text = DEFAULT_RIG_TOML.replacen(
        "moment_am2 = 0.297",
        "shape = \"cylinder\"\ndiameter_m = 0.006\nlength_m = 0.010\nmoment_am2 = 0.297",
        1,
    );
    assert_ne!(text, DEFAULT_RIG_TOML);
    Rig::from_toml_str(&text, "cylinder ring").unwrap()
}

/// A freehand session of `seconds` on the simulator with `seed`, the truth changed by `change`.
fn freehand_session(
    dir: &std::path::Path,
    rig: &Rig,
    seed: u64,
    seconds: f64,
    change: Option<&dyn Fn(&mut Truth)>,
) -> Session {
    let settings = FreehandSettings {
        duration_s: seconds,
        ..FreehandSettings::default()
    };
    let protocol = Protocol::freehand(settings).unwrap();
    let config = SimConfig {
        seed,
        test_poses: 0,
        ..SimConfig::default()
    };
    let path = FreehandPath::random(&rig.working_volume(&[]).0, seed + 100, HAND_FREQUENCY_HZ);
    let sim = simulate_freehand(rig, &config, &settings, 50, &path, change).unwrap();
    let steps = sim.steps(&protocol);
    write_simulated(
        dir,
        SessionMeta::default(),
        rig,
        &protocol,
        &config,
        &sim.captures,
        &steps,
        &sim.truth,
    )
    .unwrap()
}

/// Clicks the widget labelled `label` until `done` holds (a click on a loaded machine can take
/// longer than egui's click, and is then not one); false when it never did.
fn click_until(
    h: &mut egui_kittest::Harness<'static, magcal_gui::app::Workbench>,
    label: &str,
    mut done: impl FnMut(&egui_kittest::Harness<'static, magcal_gui::app::Workbench>) -> bool,
) -> bool {
    for _ in 0..5 {
        if let Some(node) = h.query_by_label_contains(label) {
            node.click();
        }
        h.run_steps(2);
        if done(h) {
            return true;
        }
    }
    false
}

fn simulator() -> SourceChoice {
    SourceChoice::Simulator {
        seed: 7,
        rate_hz: 1000.0,
        real_bench: false,
    }
}

#[test]
fn start_offers_the_freehand_protocol_and_creates_a_freehand_session() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let freehand = BUILTIN_PROTOCOLS
        .iter()
        .find(|(name, _)| *name == magcal_core::protocol::FREEHAND_PROTOCOL_NAME)
        .expect("the freehand protocol is built in");
    h.get_by_value(BUILTIN_PROTOCOLS[0].1).click();
    h.run_steps(2);
    h.get_by_label(freehand.1).click();
    h.run_steps(2);
    assert_eq!(
        h.state().state.persisted.new_session.protocol_path,
        freehand.0
    );
    h.get_by_label("Create session").click();
    h.run_steps(3);
    let active = h.state().state.session.as_ref().expect("a session is open");
    assert!(active.session.protocol.freehand.is_some());
    let kinds: Vec<StepKind> = active
        .session
        .protocol
        .steps
        .iter()
        .map(|s| s.kind)
        .collect();
    assert_eq!(
        kinds,
        [StepKind::Baseline, StepKind::Freehand, StepKind::Baseline]
    );
}

#[test]
fn a_freehand_step_records_live_from_the_simulator_and_files_each_kept_capture() {
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("hand");
    let settings = FreehandSettings {
        duration_s: 3.0,
        keep_rate_hz: 20.0,
        ..FreehandSettings::default()
    };
    let protocol = Protocol::freehand(settings).unwrap();
    drop(
        Session::create(
            &session_dir,
            SessionMeta::default(),
            &Rig::default_rig(),
            &protocol,
        )
        .unwrap(),
    );
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut()
        .apply(&ctx, Command::OpenSession(session_dir.clone()));
    h.state_mut().apply(&ctx, Command::Connect(simulator()));
    h.state_mut().apply(&ctx, Command::Navigate(View::Protocol));
    // The baseline (magnet away), then the freehand step.
    h.state_mut().push(Command::StartCapture);
    assert!(step_until(&mut h, Duration::from_secs(20), |wb| wb
        .state
        .session
        .as_ref()
        .is_some_and(|a| a.current_step == 1)));
    assert!(click_until(&mut h, "● Start recording", |h| h
        .state()
        .state
        .session
        .as_ref()
        .is_some_and(|a| a.freehand.recording.is_some())));
    h.run_steps(3);
    // Counts shown while it records; the step is listed as the freehand recording.
    assert!(h.query_by_label_contains("rejected (blurred)").is_some());
    assert!(h.query_by_label_contains("Freehand recording").is_some());
    // The bytes it records are kept in the raw log, as around any capture.
    assert_eq!(
        h.state().state.source.as_ref().map(|a| a.raw_log_paused()),
        Some(Some(false))
    );
    assert!(step_until(&mut h, Duration::from_secs(30), |wb| wb
        .state
        .session
        .as_ref()
        .is_some_and(|a| a.freehand.recording.is_none())));
    let wb = h.state();
    let active = wb.state.session.as_ref().unwrap();
    // Done: the closing baseline is next.
    assert_eq!(active.current_step, 2, "{:?}", wb.state.messages.log);
    // Every kept capture is in the session's file: a reopen (another process) sees them.
    let reopened = Session::open(&session_dir).unwrap();
    let kept = reopened
        .effective_captures()
        .captures
        .iter()
        .filter(|c| c.kind == StepKind::Freehand)
        .count();
    // 20 a second for 3 s, less the few the magnet's arrival blurred.
    assert!((40..=61).contains(&kept), "{kept} kept");
    assert!(
        super::support::logged(wb, &format!("{kept} captures kept and filed")),
        "{:?}",
        wb.state.messages.log
    );
    // Each kept capture went to the coverage as it was kept: all of them are counted.
    assert!(step_until(&mut h, Duration::from_secs(30), |wb| wb
        .state
        .session
        .as_ref()
        .and_then(|a| a.freehand.coverage.as_ref())
        .and_then(|w| w.latest.as_ref())
        .is_some_and(|s| s.located + s.not_located == kept)));
    let wb = h.state();
    let worker = wb
        .state
        .session
        .as_ref()
        .unwrap()
        .freehand
        .coverage
        .as_ref()
        .unwrap();
    let snapshot = worker.latest.as_ref().unwrap();
    assert!(
        snapshot.located > kept / 2,
        "{} of {kept} located",
        snapshot.located
    );
    assert!(snapshot.coverage.quality() >= 0.0 && snapshot.coverage.volume_fraction() > 0.0);
}

/// Going to another step while recording stops the recording there (the magnet is no
/// longer moved for it): nothing more is filed under the freehand step.
#[test]
fn choosing_another_step_stops_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("hand");
    let protocol = Protocol::freehand(FreehandSettings::default()).unwrap();
    drop(
        Session::create(
            &session_dir,
            SessionMeta::default(),
            &Rig::default_rig(),
            &protocol,
        )
        .unwrap(),
    );
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut()
        .apply(&ctx, Command::OpenSession(session_dir.clone()));
    h.state_mut().apply(&ctx, Command::Connect(simulator()));
    h.state_mut().push(Command::StartCapture);
    assert!(step_until(&mut h, Duration::from_secs(20), |wb| wb
        .state
        .session
        .as_ref()
        .is_some_and(|a| a.current_step == 1)));
    h.state_mut().push(Command::StartCapture);
    assert!(step_until(&mut h, Duration::from_secs(10), |wb| wb
        .state
        .session
        .as_ref()
        .and_then(|a| a.freehand.recording.as_ref())
        .is_some_and(|r| r.filed >= 3)));
    h.state_mut().push(Command::GotoStep(2));
    h.run_steps(2);
    let wb = h.state();
    let active = wb.state.session.as_ref().unwrap();
    assert!(active.freehand.recording.is_none());
    assert_eq!(active.current_step, 2, "the operator's choice stands");
    assert!(super::support::logged(
        wb,
        "stopped (another step was chosen)"
    ));
    let filed = magcal_gui::freehand::filed_count(&active.session);
    h.run_steps(20);
    std::thread::sleep(Duration::from_millis(200));
    h.run_steps(2);
    let active = h.state().state.session.as_ref().unwrap();
    assert_eq!(magcal_gui::freehand::filed_count(&active.session), filed);
}

/// The coverage view says "enough" exactly when the core's coverage is, with its figure.
#[test]
fn the_coverage_view_says_enough_when_the_core_does() {
    use magcal_gui::freehand::CoverageSnapshot;
    let rig = Rig::default_rig();
    let volume = rig.working_volume(&[]).0;
    let empty = Coverage::for_volume(&volume);
    let mut full = empty.clone();
    let cells: Vec<_> = full.cell_visits().iter().map(|(p, _)| *p).collect();
    let bins: Vec<_> = full.direction_visits().iter().map(|(d, _)| *d).collect();
    for _ in 0..3 {
        for p in &cells {
            for d in &bins {
                full.add(&magcal_core::physics::MagnetPose::new(*p, *d));
            }
        }
    }
    assert!(full.is_enough() && !empty.is_enough());
    for (coverage, figure, words) in [
        (full, "Coverage quality 1.00", "enough to calibrate"),
        (empty, "Coverage quality 0.00", "keep moving the magnet"),
    ] {
        let snapshot = CoverageSnapshot {
            coverage,
            located: 0,
            not_located: 0,
        };
        let mut h = egui_kittest::Harness::builder()
            .with_context_setup(magcal_gui::setup_context)
            .build_ui(move |ui| magcal_gui::views::coverage::coverage_view(ui, &snapshot));
        h.run();
        assert!(h.query_by_label(figure).is_some(), "no {figure:?}");
        assert!(h.query_by_label(words).is_some(), "no {words:?}");
    }
}

#[test]
fn a_freehand_session_shows_its_coverage_with_the_cores_quality_figure() {
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("hand");
    let rig = Rig::default_rig();
    let session = freehand_session(&session_dir, &rig, 3, 40.0, None);
    // What the core says of these captures: located with the nominal model, counted.
    let captures = session.effective_captures();
    drop(session);
    let frames: Vec<_> = captures
        .captures
        .iter()
        .filter(|c| c.kind == StepKind::Freehand)
        .collect();
    let poses = locate_frames(
        &rig,
        &ArrayModel::nominal(&rig),
        &captures.baseline_counts().unwrap(),
        &frames,
        FreehandOptions::default().max_relative_residual,
    )
    .unwrap();
    let mut coverage = Coverage::for_volume(&rig.working_volume(&[]).0);
    for p in poses.iter().flatten() {
        coverage.add(p);
    }
    assert!(coverage.quality() > 0.0);

    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::OpenSession(session_dir));
    h.state_mut().apply(&ctx, Command::Navigate(View::Protocol));
    h.state_mut().apply(&ctx, Command::GotoStep(1));
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .session
        .as_ref()
        .and_then(|a| a.freehand.coverage.as_ref())
        .is_some_and(|w| w.latest.is_some() && w.pending() == 0)));
    h.run_steps(3);
    let figure = format!("Coverage quality {:.2}", coverage.quality());
    assert!(h.query_by_label(&figure).is_some(), "no {figure:?}");
    let enough = if coverage.is_enough() {
        "enough to calibrate"
    } else {
        "keep moving the magnet"
    };
    assert!(h.query_by_label_contains(enough).is_some(), "no {enough:?}");
    assert!(h.query_by_label("from above (x, z)").is_some());
    assert!(h.query_by_label("pointing up (+y)").is_some());
}

#[test]
fn the_fit_screen_fits_a_freehand_session_with_the_freehand_fit_in_the_chosen_frame() {
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("hand");
    drop(freehand_session(
        &session_dir,
        &Rig::default_rig(),
        4,
        40.0,
        None,
    ));
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut()
        .apply(&ctx, Command::OpenSession(session_dir.clone()));
    h.state_mut().apply(&ctx, Command::Navigate(View::Fit));
    h.run_steps(2);
    // The frame choice is shown, the nominal layout first.
    assert!(h.query_by_label("Frame by").is_some());
    assert!(h.query_by_value("the rig's nominal layout").is_some());
    assert!(
        click_until(&mut h, "Fit freehand", |h| h
            .state()
            .state
            .session
            .as_ref()
            .is_some_and(
                |a| a.freehand.fit.is_some() || !a.freehand.fit_summary.is_empty()
            )),
        "the fit runs as a task"
    );
    // The status bar lists it with the session's other tasks while it runs.
    if h.state()
        .state
        .session
        .as_ref()
        .is_some_and(|a| a.freehand.fit.is_some())
    {
        assert!(h.query_by_label_contains("running: freehand-fit").is_some());
    }
    assert!(step_until(&mut h, Duration::from_secs(120), |wb| wb
        .state
        .session
        .as_ref()
        .is_some_and(|a| a.freehand.fit.is_none())));
    h.run_steps(2);
    let wb = h.state();
    let active = wb.state.session.as_ref().unwrap();
    let summary = active.freehand.fit_summary.join("\n");
    assert!(summary.contains("frame: nominal layout"), "{summary}");
    assert!(summary.contains("freehand frames used"), "{summary}");
    // It is the session's active fit, kept in its fits/ like any other.
    let fit = active.results.fit.as_ref().expect("an active fit");
    assert_eq!(fit.value.id, Some(1), "{summary}");
    // Its bundle is the core's bundle of a freehand fit: the frame named, as `magcal fit` writes.
    assert_eq!(
        fit.value.bundle.frame.as_deref(),
        Some("nominal layout"),
        "{summary}"
    );
    assert!(Session::open(&session_dir).unwrap().fits().active.is_some());
    // Named on the summary and on the fit list's line.
    assert!(
        h.query_all_by_label_contains("frame: nominal layout")
            .count()
            >= 2
    );
    // Health checks the frames at the fit's own poses: a residual for every fitted sensor,
    // the fit named with its frame as `magcal health` names it, and not taken for an
    // earlier fit.
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::Navigate(View::Health));
    h.run_steps(2);
    assert!(
        click_until(&mut h, "Check against the active fit (fit 1", |h| h
            .state()
            .state
            .results()
            .is_some_and(|r| r.health.is_some()
                || h.state()
                    .state
                    .session
                    .as_ref()
                    .is_some_and(|a| a.tasks.health.is_some()))),
        "{:?}",
        h.state().state.messages.log
    );
    assert!(step_until(&mut h, Duration::from_secs(120), |wb| wb
        .state
        .results()
        .is_some_and(|r| r.health.is_some())));
    h.run_steps(2);
    let wb = h.state();
    let active = wb.state.session.as_ref().unwrap();
    let report = active.results.health_report().expect("a health report");
    let source = &report.fit.as_ref().expect("checked against the fit").source;
    assert_eq!(source, "fit 1 (bundle) (freehand, frame: nominal layout)");
    assert_eq!(
        magcal_gui::views::health_screen::checked_fit_note(report, active),
        None
    );
    let fitted = report
        .sensors
        .iter()
        .filter(|s| s.fit.is_some_and(|f| f.fitted))
        .count();
    assert!(fitted > 0);
    // (A sensor that failed a capture check, e.g. clipped where the hand passed close, has
    // no readings to enter a residual.)
    let without: Vec<String> = report
        .sensors
        .iter()
        .filter(|s| s.status < magcal_core::health::Severity::Fail)
        .filter(|s| {
            s.fit
                .is_some_and(|f| f.fitted && f.residual_rms_counts.is_none())
        })
        .map(|s| format!("{}: {:?}", s.id, s.findings))
        .collect();
    assert!(without.is_empty(), "fitted without a residual: {without:?}");
    assert!(
        report
            .notes
            .iter()
            .any(|n| n.contains("at the fit's own estimate of the pose")),
        "{:?}",
        report.notes
    );
    // The summary counts the poses in the core's words (unchecked ones not as "ok").
    let (_, poses) = report.counts();
    assert!(
        h.query_by_label(&format!("Poses: {}", poses.describe()))
            .is_some(),
        "Poses: {}",
        poses.describe()
    );
}

/// The bundle of a platform calibration of the array with `seed`.
fn platform_bundle(rig: &Rig, seed: u64) -> CalibrationBundle {
    let sim = simulate_session(
        rig,
        &Protocol::default_protocol(),
        &SimConfig {
            seed,
            test_poses: 0,
            frames_per_step: Some(10),
            ..SimConfig::default()
        },
    );
    let input = CalibrationInput::from_captures(rig, &sim.captures).unwrap();
    let result = calibrate(&input, &FitOptions::default(), &mut |_| {
        std::ops::ControlFlow::Continue(())
    })
    .unwrap();
    CalibrationBundle::from_result(&result, &input).unwrap()
}

#[test]
fn the_check_tab_names_the_sensor_of_a_changed_array() {
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("moved");
    let rig = cylinder_rig();
    let seed = 5;
    let bundle = platform_bundle(&rig, seed);
    // Sensor 7 (index 6) moved 3 mm since the bundle.
    let moved = |t: &mut Truth| t.sensors[6].position_m[0] += 0.003;
    let mut session = freehand_session(&session_dir, &rig, seed, 60.0, Some(&moved));
    session
        .save_fit_chosen(
            &bundle,
            "test",
            magcal_core::fit_choice::Activation::Operator,
        )
        .unwrap();
    drop(session);
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::OpenSession(session_dir));
    h.state_mut().apply(&ctx, Command::Navigate(View::Health));
    h.run_steps(2);
    assert!(
        click_until(&mut h, "Check: has anything changed?", |h| h
            .query_by_label_contains("Check against fit 1")
            .is_some()),
        "no check button; log: {:?}",
        h.state().state.messages.log
    );
    assert!(click_until(&mut h, "Check against fit 1", |h| {
        h.state()
            .state
            .session
            .as_ref()
            .is_some_and(|a| a.freehand.check.is_some() || a.freehand.check_result.is_some())
    }));
    assert!(step_until(&mut h, Duration::from_secs(120), |wb| wb
        .state
        .session
        .as_ref()
        .is_some_and(|a| a.freehand.check.is_none())));
    h.run_steps(2);
    let wb = h.state();
    let active = wb.state.session.as_ref().unwrap();
    assert!(
        active.freehand.check_error.is_none(),
        "{:?}",
        active.freehand.check_error
    );
    let report = &active
        .freehand
        .check_result
        .as_ref()
        .expect("a report")
        .report;
    assert_eq!(
        report.changed_ids(),
        [rig.sensors[6].id],
        "{}",
        report.headline()
    );
    assert!(h.query_by_label("Array: needs a new calibration").is_some());
    assert!(h.query_by_label("Changed: sensor 7").is_some());
    // The moved sensor's row: its verdict and its change of about 3 mm with its σ.
    let moved_mm = report.sensors[6].position.value * 1e3;
    assert!((moved_mm - 3.0).abs() < 0.5, "{moved_mm}");
    assert!(
        h.query_by_label_contains(&format!("{moved_mm:.2} ± "))
            .is_some(),
        "no {moved_mm:.2} mm row"
    );
}

/// The freehand step's coverage, rendered (see `snapshots.rs`; update with `UPDATE_SNAPSHOTS=1`).
#[test]
fn the_freehand_coverage_matches_its_snapshot() {
    use crate::shared::offscreen;
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("hand");
    drop(freehand_session(
        &session_dir,
        &Rig::default_rig(),
        3,
        40.0,
        None,
    ));
    let wb = magcal_gui::app::Workbench::new(
        persisted_in(dir.path()),
        magcal_gui::dialog::DialogProvider::stub(),
    );
    let Some(mut h) = offscreen::test_harness(
        crate::shared::demo::SCREEN_SIZE,
        wb,
        |ui, wb: &mut magcal_gui::app::Workbench| wb.frame(ui),
    ) else {
        return;
    };
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::OpenSession(session_dir));
    h.state_mut().apply(&ctx, Command::Navigate(View::Protocol));
    h.state_mut().apply(&ctx, Command::GotoStep(1));
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .session
        .as_ref()
        .and_then(|a| a.freehand.coverage.as_ref())
        .is_some_and(|w| w.latest.is_some() && w.pending() == 0)));
    h.run_steps(4);
    let options = egui_kittest::SnapshotOptions::new()
        .threshold(1.0)
        .max_failed_pixels(200);
    h.snapshot_options("freehand_coverage", &options);
}

/// A session made only to check (no fit of its own) is checked against an earlier bundle's
/// file: the unchanged array still tracks with it.
#[test]
fn the_check_tab_checks_against_a_bundle_file_and_passes_an_unchanged_array() {
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("unchanged");
    let rig = cylinder_rig();
    let seed = 5;
    let bundle_path = dir.path().join("earlier.toml");
    platform_bundle(&rig, seed).save(&bundle_path).unwrap();
    drop(freehand_session(&session_dir, &rig, seed, 60.0, None));
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::OpenSession(session_dir));
    h.state_mut().apply(&ctx, Command::Navigate(View::Health));
    h.run_steps(2);
    assert!(click_until(&mut h, "Check: has anything changed?", |h| h
        .query_by_label("or against the bundle file")
        .is_some()));
    // Tolerances as the operator sets them (clamped to the command line's ranges).
    h.state_mut()
        .push(Command::Freehand(FreehandCommand::SetCheckTolerances {
            position_mm: 2.0,
            gain_percent: 500.0,
            axis_deg: 3.0,
        }));
    h.run_steps(2);
    // No fit of its own: only the file can be checked against.
    assert!(
        h.state()
            .state
            .session
            .as_ref()
            .unwrap()
            .results
            .fit
            .is_none()
    );
    let field = h.get_by_label("or against the bundle file");
    field.focus();
    field.type_text(bundle_path.to_str().unwrap());
    h.run_steps(2);
    assert!(click_until(&mut h, "Check against the file", |h| {
        h.state()
            .state
            .session
            .as_ref()
            .is_some_and(|a| a.freehand.check.is_some() || a.freehand.check_result.is_some())
    }));
    assert!(step_until(&mut h, Duration::from_secs(120), |wb| wb
        .state
        .session
        .as_ref()
        .is_some_and(|a| a.freehand.check.is_none())));
    h.run_steps(2);
    let active = h.state().state.session.as_ref().unwrap();
    let record = active
        .freehand
        .check_result
        .as_ref()
        .unwrap_or_else(|| panic!("{:?}", active.freehand.check_error));
    assert!(
        record.report.changed_ids().is_empty(),
        "{}",
        record.report.headline()
    );
    assert_eq!(record.against, bundle_path.display().to_string());
    let o = record.report.options;
    assert!((o.position_tolerance_m - 2e-3).abs() < 1e-12, "{o:?}");
    assert!((o.gain_tolerance - 1.0).abs() < 1e-12, "{o:?}");
    assert!(
        (o.axis_tolerance_rad - 3f64.to_radians()).abs() < 1e-12,
        "{o:?}"
    );
    assert!(
        h.query_by_label_contains("moved 2.0 mm, gain 100.0 %, axis 3.0°")
            .is_some()
    );
    assert!(
        h.query_by_label("Array: still tracks with the bundle")
            .is_some()
    );
    assert!(h.query_by_label_contains("Changed: sensor").is_none());
}

/// The frame chosen on the Fit screen is the one the fit uses: anchor poses, which a
/// recording without `pose` rows lacks, are refused by the core with its reason, shown.
#[test]
fn the_frame_chosen_on_the_fit_screen_is_the_fits() {
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("hand");
    drop(freehand_session(
        &session_dir,
        &Rig::default_rig(),
        6,
        30.0,
        None,
    ));
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::OpenSession(session_dir));
    h.state_mut().apply(&ctx, Command::Navigate(View::Fit));
    h.run_steps(2);
    // Without an active fit there are no bundle sensors to hold.
    h.get_by_value("the rig's nominal layout").click();
    h.run_steps(2);
    assert!(
        h.get_by_label("the sensors of the active bundle")
            .accesskit_node()
            .is_disabled()
    );
    assert!(click_until(
        &mut h,
        "anchor poses (pose rows placed on the platform)",
        |h| h
            .state()
            .state
            .session
            .as_ref()
            .is_some_and(|a| a.freehand.frame == magcal_gui::freehand::FrameKind::Anchors)
    ));
    assert!(click_until(&mut h, "Fit freehand", |h| h
        .state()
        .state
        .session
        .as_ref()
        .is_some_and(
            |a| a.freehand.fit.is_some() || !a.freehand.fit_summary.is_empty()
        )));
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .session
        .as_ref()
        .is_some_and(|a| a.freehand.fit.is_none())));
    h.run_steps(2);
    let active = h.state().state.session.as_ref().unwrap();
    let summary = active.freehand.fit_summary.join("\n");
    assert!(
        summary.contains("freehand fit failed") && summary.contains("anchor poses"),
        "{summary}"
    );
    assert!(active.results.fit.is_none());
    assert!(super::support::logged(
        h.state(),
        "freehand fit started (frame: anchor poses)"
    ));
}

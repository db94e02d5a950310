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
        // The widget of that exact label first (a sentence may name a button).
        if let Some(node) = h
            .query_by_label(label)
            .or_else(|| h.query_by_label_contains(label))
        {
            node.click();
        }
        h.run_steps(2);
        if done(h) {
            return true;
        }
    }
    false
}

type Bench = egui_kittest::Harness<'static, magcal_gui::app::Workbench>;

/// A workbench persisted in `dir` with a simulated freehand session of the default rig
/// (`seed`, `seconds`) written at `dir/hand`, opened on `view`.
fn opened_freehand_session(
    dir: &std::path::Path,
    seed: u64,
    seconds: f64,
    view: View,
) -> (std::path::PathBuf, Bench) {
    let session_dir = dir.join("hand");
    drop(freehand_session(
        &session_dir,
        &Rig::default_rig(),
        seed,
        seconds,
        None,
    ));
    let mut h = harness(persisted_in(dir));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut()
        .apply(&ctx, Command::OpenSession(session_dir.clone()));
    h.state_mut().apply(&ctx, Command::Navigate(view));
    h.run_steps(2);
    (session_dir, h)
}

/// A workbench persisted in `dir` on a new freehand session (`duration_s`, 20 frames kept a
/// second) of the default rig at `dir/hand`, connected to the simulator, its baseline
/// captured: at the freehand step, not yet recording.
fn at_the_freehand_step(dir: &std::path::Path, duration_s: f64) -> (std::path::PathBuf, Bench) {
    let session_dir = dir.join("hand");
    let settings = FreehandSettings {
        duration_s,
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
    let mut h = harness(persisted_in(dir));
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
    (session_dir, h)
}

/// Clicks "Fit freehand" until the freehand fit runs (or has said why not); false if never.
fn click_fit_freehand(h: &mut Bench) -> bool {
    click_until(h, "Fit freehand", |h| {
        h.state()
            .state
            .session
            .as_ref()
            .is_some_and(|a| a.freehand.fit.is_some() || !a.freehand.fit_summary.is_empty())
    })
}

/// Runs the workbench until no freehand fit is running (at most `seconds`).
fn until_the_freehand_fit_ends(h: &mut Bench, seconds: u64) -> bool {
    step_until(h, Duration::from_secs(seconds), |wb| {
        wb.state
            .session
            .as_ref()
            .is_some_and(|a| a.freehand.fit.is_none())
    })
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
    let (session_dir, mut h) = at_the_freehand_step(dir.path(), 3.0);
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
            volume,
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
    // The built-in ring's volume has its axis (its z) up: the face-on view is from above.
    assert!(h.query_by_label("along the volume's z = +y (up)").is_some());
    assert!(
        h.query_by_label("pointing along the volume's +z = +y (up)")
            .is_some()
    );
}

/// The coverage's cells lie along the working volume's own axes: a volume that is not
/// world-aligned (its axis along world z, or tilted off every world axis) is drawn face-on
/// along its axis, the cells on their grid, and the labels name the world directions of the
/// axes drawn, not a world y that is not up in that volume.
#[test]
fn the_coverage_views_follow_a_volume_that_is_not_world_aligned() {
    use magcal_core::volume::{VolumeShape, WorkingVolume};
    use magcal_gui::freehand::CoverageSnapshot;
    use magcal_gui::views::coverage::{VolumeFrame, columns, coverage_view};
    use nalgebra::{Matrix3, Rotation3, Vector3};
    // A ring's cylinder (its axis the volume's z) turned so that the axis is world +z, then
    // the same turned 30° about world y: the axis (0.50, 0.00, 0.87).
    let upright = Matrix3::from_columns(&[Vector3::x(), -Vector3::z(), Vector3::y()]);
    let about_x =
        *Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2).matrix();
    let about_y = *Rotation3::from_axis_angle(&Vector3::y_axis(), 30f64.to_radians()).matrix();
    // A patch on a wall facing (0.50, 0, 0.87) whose own x is world up (a plane's principal
    // axes need not put y up): the face-on view is turned a quarter so up stays up.
    let wall = Matrix3::from_columns(&[
        Vector3::y(),
        Vector3::new(-0.866_025_403_784_438_6, 0.0, 0.5),
        Vector3::new(0.5, 0.0, 0.866_025_403_784_438_6),
    ]);
    for (world_from_volume, along, right, up) in [
        (
            about_x * upright,
            "along the volume's z = +z",
            "x = +x",
            "y = +y (up)",
        ),
        (
            about_y * about_x * upright,
            "along the volume's z = (0.50, 0.00, 0.87)",
            "x = (0.87, 0.00, −0.50)",
            "y = +y (up)",
        ),
        (
            wall,
            "along the volume's z = (0.50, 0.00, 0.87)",
            "−y = (0.87, 0.00, −0.50)",
            "x = +y (up)",
        ),
    ] {
        let volume = WorkingVolume {
            shape: VolumeShape::Cylinder,
            centre_m: Vector3::new(0.01, 0.12, -0.02),
            world_from_volume,
            half_extents_m: Vector3::new(0.15, 0.1, 0.12),
        };
        let mut coverage = Coverage::for_volume(&volume);
        // A visit in every cell.
        for (p, _) in coverage.clone().cell_visits() {
            coverage.add(&magcal_core::physics::MagnetPose::new(p, Vector3::y()));
        }
        // On the volume's axes the 4 × 4 × 4 cells stand in columns: face-on the 12 of the
        // cylinder's cross-section (the corners are outside it), from the sides 4 × 4, each
        // the sum of the cells behind it.
        let frame = VolumeFrame::of(&volume);
        let local: Vec<(Vector3<f64>, u32)> = coverage
            .cell_visits()
            .into_iter()
            .map(|(p, v)| (frame.local(&p), v))
            .collect();
        let panels = frame.panels();
        let counts: Vec<(usize, Vec<u32>)> = panels
            .iter()
            .map(|p| {
                let c = columns(&local, p.right, p.up);
                let mut visits: Vec<u32> = c.iter().map(|c| c.2).collect();
                visits.sort_unstable();
                visits.dedup();
                (c.len(), visits)
            })
            .collect();
        assert_eq!(counts[0], (12, vec![4]), "{along}");
        assert_eq!(counts[1].0, 16, "{along}");
        assert_eq!(counts[2].0, 16, "{along}");
        assert_eq!(panels[0].title, along);
        assert_eq!(panels[0].axes, format!("→ {right}\n↑ {up}"));
        let snapshot = CoverageSnapshot {
            coverage,
            volume,
            located: 0,
            not_located: 0,
        };
        let mut h = egui_kittest::Harness::builder()
            .with_context_setup(magcal_gui::setup_context)
            .build_ui(move |ui| coverage_view(ui, &snapshot));
        h.run();
        assert!(h.query_by_label(along).is_some(), "no {along:?}");
        assert!(
            h.query_by_label(&format!("→ {right}\n↑ {up}")).is_some(),
            "no axes of {along:?}"
        );
        let pole = along.replace("along the volume's z", "pointing along the volume's +z");
        assert!(h.query_by_label(&pole).is_some(), "no {pole:?}");
        // Nothing claims world y is this volume's up.
        assert!(h.query_by_label_contains("from above").is_none());
        assert!(
            h.query_by_label_contains("along the volume's z = +y")
                .is_none()
        );
    }
}

#[test]
fn the_fit_screen_fits_a_freehand_session_with_the_freehand_fit_in_the_chosen_frame() {
    let dir = tempfile::tempdir().unwrap();
    let (session_dir, mut h) = opened_freehand_session(dir.path(), 4, 40.0, View::Fit);
    // The frame choice is shown, the nominal layout first.
    assert!(h.query_by_label("Frame by").is_some());
    assert!(h.query_by_value("the rig's nominal layout").is_some());
    assert!(click_fit_freehand(&mut h), "the fit runs as a task");
    // The status bar lists it with the session's other tasks while it runs.
    if h.state()
        .state
        .session
        .as_ref()
        .is_some_and(|a| a.freehand.fit.is_some())
    {
        assert!(h.query_by_label_contains("running: freehand-fit").is_some());
    }
    assert!(until_the_freehand_fit_ends(&mut h, 120));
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
        magcal_gui::views::health_screen::checked_fit_note(
            &active.results.health.as_ref().unwrap().value,
            active
        ),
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
    let (_, mut h) = opened_freehand_session(dir.path(), 6, 30.0, View::Fit);
    // No fit yet: the screen says to run it here, with the table's button text.
    assert!(
        h.query_by_label_contains("No calibration yet: run the fit (Fit freehand, above)")
            .is_some()
    );
    assert!(
        h.query_by_label_contains("run a fit on the Fit screen")
            .is_none()
    );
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
    assert!(click_fit_freehand(&mut h));
    assert!(until_the_freehand_fit_ends(&mut h, 60));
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

/// A freehand fit held on the active bundle's sensors names that fit in its frame, without the
/// active fit's own frame words (which would grow with every fit held on the one before).
#[test]
fn a_fit_held_on_the_active_bundle_names_that_fit_in_its_frame() {
    let dir = tempfile::tempdir().unwrap();
    let (_, mut h) = opened_freehand_session(dir.path(), 6, 30.0, View::Fit);
    assert!(click_fit_freehand(&mut h));
    assert!(until_the_freehand_fit_ends(&mut h, 120));
    // The fit is the active one (its bundle's sensors can be held) once its result landed.
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| {
        wb.state
            .session
            .as_ref()
            .is_some_and(|a| a.results.fit.is_some())
    }));
    h.run_steps(2);
    // The active bundle's sensors hold the frame (the menu's command; the menu itself is
    // tested in the_frame_chosen_on_the_fit_screen_is_the_fits).
    let ctx = h.ctx.clone();
    h.state_mut().apply(
        &ctx,
        Command::Freehand(magcal_gui::freehand::FreehandCommand::SetFrame(
            magcal_gui::freehand::FrameKind::ActiveBundle,
        )),
    );
    h.run_steps(2);
    assert!(click_fit_freehand(&mut h));
    assert!(until_the_freehand_fit_ends(&mut h, 120));
    h.run_steps(2);
    let active = h.state().state.session.as_ref().unwrap();
    let frame = active
        .results
        .fit
        .as_ref()
        .and_then(|f| f.value.bundle.frame.clone())
        .unwrap_or_default();
    assert_eq!(
        frame, "sensors of fit 1 (bundle)",
        "{:?}",
        active.freehand.fit_summary
    );
}

/// The recording's keys are the command table's: Space starts it, Esc stops it (its button's
/// tooltip says so), and what was kept until then stays filed; the step keys wait for it.
#[test]
fn esc_stops_a_freehand_recording_and_keeps_what_was_filed() {
    use magcal_gui::ui_command::UiCommand;
    let dir = tempfile::tempdir().unwrap();
    let (session_dir, mut h) = at_the_freehand_step(dir.path(), 60.0);
    h.run_steps(2);
    // The freehand step's buttons are the table's, with their keys on hover.
    let start = UiCommand::Capture.shortcut().unwrap();
    let stop = UiCommand::CancelOrDismiss.shortcut().unwrap();
    assert!(h.query_by_label("● Start recording").is_some());
    assert!(
        UiCommand::Capture
            .tooltip(&h.state().state)
            .ends_with(&format!("({})", UiCommand::Capture.keys_text()))
    );
    // Space starts the recording (the frames must be arriving: a few tries).
    let mut recording = false;
    for _ in 0..50 {
        h.key_press_modifiers(start.modifiers, start.logical_key);
        h.run_steps(2);
        recording = h
            .state()
            .state
            .session
            .as_ref()
            .is_some_and(|a| a.freehand.recording.is_some());
        if recording {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(recording, "{:?}", h.state().state.messages.log);
    assert!(step_until(&mut h, Duration::from_secs(30), |wb| wb
        .state
        .session
        .as_ref()
        .and_then(|a| a.freehand.recording.as_ref())
        .is_some_and(|r| r.filed >= 3)));
    h.run_steps(2);
    assert!(h.query_by_label("● Recording…").is_some());
    let tip = UiCommand::CancelOrDismiss.tooltip(&h.state().state);
    assert!(
        tip.contains("stays filed") && tip.ends_with("(Esc)"),
        "{tip}"
    );
    assert!(
        !h.get_by_label("■ Stop recording")
            .accesskit_node()
            .is_disabled()
    );
    // The step keys wait for the recording (as for a capture): off, and the key does nothing.
    assert!(h.get_by_label("Skip ▶").accesskit_node().is_disabled());
    let skip = UiCommand::SkipStep.shortcut().unwrap();
    h.key_press_modifiers(skip.modifiers, skip.logical_key);
    h.run_steps(2);
    let active = h.state().state.session.as_ref().unwrap();
    assert!(active.freehand.recording.is_some() && active.current_step == 1);

    // Esc stops it.
    h.key_press_modifiers(stop.modifiers, stop.logical_key);
    h.run_steps(2);
    let wb = h.state();
    let active = wb.state.session.as_ref().unwrap();
    assert!(
        active.freehand.recording.is_none(),
        "{:?}",
        wb.state.messages.log
    );
    assert!(super::support::logged(wb, "freehand step 2 stopped"));
    let filed = magcal_gui::freehand::filed_count(&active.session);
    assert!(filed >= 3, "{filed}");
    // What was kept is in the session's file (another process sees it), and nothing more is
    // filed after the stop.
    h.run_steps(10);
    std::thread::sleep(Duration::from_millis(200));
    h.run_steps(2);
    let reopened = Session::open(&session_dir).unwrap();
    let kept = reopened
        .effective_captures()
        .captures
        .iter()
        .filter(|c| c.kind == StepKind::Freehand)
        .count();
    assert_eq!(kept, filed);
    assert!(
        super::support::logged(h.state(), &format!("{filed} captures kept and filed")),
        "{:?}",
        h.state().state.messages.log
    );
}

/// A freehand session's Fit screen lists the session's fits and makes another one active,
/// as a platform session's does, and its fit button is the table's StartFit.
#[test]
fn the_freehand_fit_screen_lists_the_fits_and_makes_another_active() {
    use magcal_core::calibration::freehand::calibrate_freehand;
    use magcal_core::fit_choice::Activation;
    use magcal_gui::ui_command::UiCommand;
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("hand");
    let rig = Rig::default_rig();
    let mut session = freehand_session(&session_dir, &rig, 4, 30.0, None);
    let captures = session.effective_captures();
    let fit = calibrate_freehand(&rig, &captures, &FreehandOptions::default()).unwrap();
    let bundle = CalibrationBundle::from_freehand_fit(&fit, &rig, &captures).unwrap();
    for _ in 0..2 {
        session
            .save_fit_chosen(&bundle, "test", Activation::Operator)
            .unwrap();
    }
    assert_eq!(session.fits().active, Some(2));
    drop(session);

    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut()
        .apply(&ctx, Command::OpenSession(session_dir.clone()));
    h.state_mut().apply(&ctx, Command::Navigate(View::Fit));
    h.run_steps(3);
    assert!(h.query_by_label("Fit freehand").is_some());
    assert_eq!(UiCommand::StartFit.text(&h.state().state), "Fit freehand");
    assert!(h.query_by_label("Fits of this session (2)").is_some());
    assert!(h.query_by_label("● active").is_some());
    assert!(click_until(&mut h, "Make active", |h| h
        .state()
        .state
        .session
        .as_ref()
        .is_some_and(|a| a.session.fits().active == Some(1))));
    // The choice is the session's (another process sees it) and the window uses that fit.
    assert_eq!(Session::open(&session_dir).unwrap().fits().active, Some(1));
    h.run_steps(2);
    let active = h.state().state.session.as_ref().unwrap();
    assert_eq!(
        active.results.fit.as_ref().and_then(|f| f.value.id),
        Some(1)
    );
}

/// A freehand fit restored from the session (its bundle names its frame) is checked by Health
/// in a second, read-only window like any other: the report is not taken for one of an
/// earlier fit, and what would write (exclusions, fitting, the fit choice) is off there.
#[test]
fn health_of_a_restored_freehand_fit_in_a_read_only_window_is_of_the_active_fit() {
    use magcal_core::calibration::freehand::calibrate_freehand;
    use magcal_core::fit_choice::Activation;
    use magcal_gui::ui_command::UiCommand;
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("hand");
    let rig = Rig::default_rig();
    let mut session = freehand_session(&session_dir, &rig, 4, 30.0, None);
    let captures = session.effective_captures();
    let fit = calibrate_freehand(&rig, &captures, &FreehandOptions::default()).unwrap();
    let bundle = CalibrationBundle::from_freehand_fit(&fit, &rig, &captures).unwrap();
    session
        .save_fit_chosen(&bundle, "test", Activation::Operator)
        .unwrap();
    drop(session);

    let mut first = harness(persisted_in(dir.path()));
    let mut second = harness(persisted_in(dir.path()));
    for h in [&mut first, &mut second] {
        h.run_steps(2);
        let ctx = h.ctx.clone();
        h.state_mut()
            .apply(&ctx, Command::OpenSession(session_dir.clone()));
        h.state_mut().apply(&ctx, Command::Navigate(View::Health));
        h.run_steps(3);
    }
    let second_state = &second.state().state;
    assert!(
        second_state
            .session
            .as_ref()
            .is_some_and(|a| a.read_only.is_some()),
        "the second window is read-only"
    );
    for h in [&mut first, &mut second] {
        let check = UiCommand::RunHealthCheck.text(&h.state().state);
        assert!(check.contains("fit 1"), "{check}");
        assert!(!h.get_by_label(&check).accesskit_node().is_disabled());
        h.state_mut().push(Command::RunHealthCheck);
        assert!(step_until(h, Duration::from_secs(120), |wb| wb
            .state
            .results()
            .is_some_and(|r| r.health.is_some())));
        h.run_steps(2);
        let record = &h
            .state()
            .state
            .results()
            .unwrap()
            .health
            .as_ref()
            .unwrap()
            .value;
        // The core names the bundle's frame in the report's source; the screen still knows
        // it for the active fit's.
        let source = &record.report.fit.as_ref().unwrap().source;
        assert!(source.contains("frame: nominal layout"), "{source}");
        assert!(
            h.query_by_label_contains("an earlier fit").is_none(),
            "the report of the active fit is taken for an earlier one"
        );
        assert!(h.query_by_label_contains("Health: ").is_some());
        // The summary counts the frames with the core's one wording (a frame no check could
        // grade is "not checked", never "ok"), and the residual column is the fit's, taken at
        // its own poses.
        let (_, poses) = record.report.counts();
        assert!(poses.ok + poses.warn + poses.fail + poses.unchecked > 0);
        assert!(
            h.query_by_label(&format!("Poses: {}", poses.describe()))
                .is_some()
        );
        assert!(
            record
                .report
                .fit
                .as_ref()
                .is_some_and(|f| f.median_residual_rms_counts.is_some())
        );
        assert!(h.query_by_label("no sensor residual").is_none());
    }
    // The read-only window's buttons that would write are off, with why.
    let state = &second.state().state;
    for command in [UiCommand::StartFit, UiCommand::ClearExclusions] {
        let off = command.availability(state);
        assert!(
            off.as_ref().is_err_and(|why| why.contains("read-only")),
            "{command:?}: {off:?}"
        );
    }
    for label in ["Apply all", "Apply"] {
        for node in second.query_all_by_label(label) {
            assert!(node.accesskit_node().is_disabled(), "{label} is on");
        }
    }
    second.state_mut().push(Command::Navigate(View::Fit));
    second.run_steps(3);
    assert!(
        second
            .get_by_label("Fit freehand")
            .accesskit_node()
            .is_disabled()
    );
}

/// A freehand step is not "flagged" by its latest kept capture: one frame at a rail (the
/// magnet passing close to a sensor) is left out of the fit like any clipped reading, and the
/// freehand panel has no "redo this step" for it (nor said why it would be flagged).
#[test]
fn a_freehand_step_is_not_flagged_by_one_clipped_capture() {
    use magcal_core::captures::Capture;
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("hand");
    let rig = Rig::default_rig();
    let protocol = Protocol::freehand(FreehandSettings::default()).unwrap();
    let mut session =
        Session::create(&session_dir, SessionMeta::default(), &rig, &protocol).unwrap();
    let channels = rig.channel_count();
    let zero = rig.readout.zero_field_counts();
    let baseline = Capture {
        kind: StepKind::Baseline,
        pose: None,
        n_frames: 50,
        mean_counts: vec![zero; channels],
        std_counts: Some(vec![1.5; channels]),
        t_s: None,
    };
    let mut counts = vec![zero + 200.0; channels];
    counts[4] = rig.readout.max_counts();
    let clipped = Capture {
        kind: StepKind::Freehand,
        pose: None,
        n_frames: 1,
        mean_counts: counts,
        std_counts: None,
        t_s: None,
    };
    session.append_capture(Some(0), baseline).unwrap();
    session.append_capture(Some(1), clipped).unwrap();
    drop(session);
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::OpenSession(session_dir));
    h.state_mut().apply(&ctx, Command::Navigate(View::Protocol));
    h.state_mut().apply(&ctx, Command::GotoStep(1));
    h.run_steps(3);
    let active = h.state().state.session.as_ref().unwrap();
    assert!(matches!(
        active.step_states[1],
        magcal_core::session::StepState::Captured { .. }
    ));
    assert!(active.flags[1].is_empty(), "{:?}", active.flags[1]);
    assert!(h.query_by_label_contains("flagged").is_none());
}

/// Leave-one-height-out has no heights to leave out in a freehand session: its button is off
/// and says why, instead of a run that fails with "only 0 usable calibration poses".
#[test]
fn cross_validation_is_off_for_a_freehand_session_and_says_why() {
    use magcal_gui::ui_command::UiCommand;
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("hand");
    drop(freehand_session(
        &session_dir,
        &Rig::default_rig(),
        6,
        10.0,
        None,
    ));
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let ctx = h.ctx.clone();
    h.state_mut().apply(&ctx, Command::OpenSession(session_dir));
    h.state_mut()
        .apply(&ctx, Command::Navigate(View::ErrorMaps));
    h.run_steps(2);
    let off = UiCommand::RunCrossValidation.availability(&h.state().state);
    assert!(
        off.as_ref()
            .is_err_and(|why| why.contains("a freehand recording has no heights")),
        "{off:?}"
    );
    // The tab says it too, instead of "0 heights: 0 fits".
    h.get_by_label("Cross-validation").click();
    h.run_steps(2);
    h.get_by_label_contains("Not available for this session: cross-validation: a freehand");
    assert!(h.query_by_label_contains("0 heights").is_none());
}

#[test]
fn the_workbenchs_freehand_fit_leaves_out_what_the_operator_excluded() {
    use magcal_core::exclusions::{ExclusionTarget, SuggestedExclusion, SuggestedExclusions};
    let dir = tempfile::tempdir().unwrap();
    // The operator left sensor 7 out (as the Health screen's Exclude writes it), before the
    // session is opened.
    let session_dir = dir.path().join("hand");
    let exclusions = SuggestedExclusions {
        items: vec![SuggestedExclusion {
            target: ExclusionTarget::Sensor { id: 7 },
            reason: "dead".into(),
        }],
    };
    let write_exclusions = || {
        std::fs::write(
            session_dir.join(magcal_core::session::EXCLUSIONS_FILE),
            exclusions.to_toml_string(),
        )
        .unwrap()
    };
    let (_, mut h) = opened_freehand_session(dir.path(), 4, 40.0, View::Start);
    write_exclusions();
    let ctx = h.ctx.clone();
    h.state_mut()
        .apply(&ctx, Command::OpenSession(session_dir.clone()));
    h.state_mut().apply(&ctx, Command::Navigate(View::Fit));
    h.run_steps(2);
    assert!(click_fit_freehand(&mut h), "the fit runs as a task");
    assert!(until_the_freehand_fit_ends(&mut h, 120));
    let wb = h.state();
    let active = wb.state.session.as_ref().unwrap();
    let summary = active.freehand.fit_summary.join("\n");
    let fit = active.results.fit.as_ref().expect("an active fit");
    let seven = fit.value.bundle.sensors.iter().find(|s| s.id == 7).unwrap();
    assert!(!seven.fitted, "sensor 7 was excluded: {summary}");
    assert!(
        fit.value
            .bundle
            .sensors
            .iter()
            .filter(|s| s.id != 7)
            .all(|s| s.fitted),
        "{summary}"
    );
    // The fit is of the session's input as the core defines it (exclusions included): not stale.
    let session = Session::open(&session_dir).unwrap();
    assert_eq!(
        fit.value.bundle.input_digest,
        session.input_digest().unwrap(),
        "{summary}"
    );
}

#[test]
fn cancel_fit_stops_a_freehand_fit_and_keeps_the_previous_result() {
    let dir = tempfile::tempdir().unwrap();
    let (session_dir, mut h) = opened_freehand_session(dir.path(), 4, 40.0, View::Fit);
    let ctx = h.ctx.clone();
    // Started and cancelled in one frame: the worker meets the flag at its first LM step.
    h.state_mut().apply(&ctx, Command::StartFit);
    assert!(
        h.state()
            .state
            .session
            .as_ref()
            .is_some_and(|a| a.freehand.fit.is_some()),
        "the freehand fit runs"
    );
    h.run_steps(2);
    // The table's Cancel fit is on the freehand Fit screen while it runs.
    assert!(h.query_by_label("Cancel fit").is_some());
    h.state_mut().apply(&ctx, Command::CancelFit);
    assert!(until_the_freehand_fit_ends(&mut h, 120));
    h.run_steps(2);
    let wb = h.state();
    let active = wb.state.session.as_ref().unwrap();
    let summary = active.freehand.fit_summary.join("\n");
    assert!(summary.contains("freehand fit cancelled"), "{summary}");
    assert!(summary.contains("no fit was kept"), "{summary}");
    assert!(active.results.fit.is_none(), "no fit was made: {summary}");
    assert!(Session::open(&session_dir).unwrap().fits().active.is_none());
}

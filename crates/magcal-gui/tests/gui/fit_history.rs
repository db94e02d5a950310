//! Which calibration (SPEC §13.1): every fit of the session is listed on the Fit screen
//! (method, time, rms, held-out error once evaluated), a new fit becoming active is said on
//! screen, the operator chooses the active one, and Error maps and Export name the fit they
//! show; Export lets the operator choose the fit it exports.

use std::time::Duration;

use super::support::{harness, step_until};
use crate::shared::demo::fitted_demo;
use egui_kittest::kittest::Queryable;
use magcal_core::calibration::Method;
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::{Session, SessionMeta};
use magcal_core::simulator::{SimConfig, simulate_session};
use magcal_gui::command::Command;
use magcal_gui::results::Stage;
use magcal_gui::settings::{Persisted, View};

/// A simulated session with every protocol step and a few held-out test captures.
fn session_with_held_out_poses(dir: &std::path::Path) -> Persisted {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        seed: 5,
        frames_per_step: Some(10),
        test_poses: 8,
        ..SimConfig::default()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    let meta = SessionMeta {
        name: "history".into(),
        operator: String::new(),
        notes: String::new(),
        created: String::new(),
        source: "simulator".into(),
    };
    let session_dir = dir.join("history");
    let mut session = Session::create(&session_dir, meta, &rig, &protocol).unwrap();
    simulated.append_to(&mut session).unwrap();
    let mut persisted = Persisted::default();
    persisted.settings.sessions_dir = dir.to_path_buf();
    persisted.settings.fit_method = Method::Joint;
    persisted.last_session = Some(session_dir);
    persisted
}

fn settled(wb: &magcal_gui::app::Workbench) -> bool {
    wb.state.session.as_ref().is_some_and(|a| {
        !a.tasks.is_busy() && a.results.evaluation.is_some() && a.results.cramer_rao.is_some()
    })
}

#[test]
fn two_fits_are_listed_and_the_chosen_one_is_named_everywhere() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(session_with_held_out_poses(dir.path()));
    fitted_demo(&mut h).unwrap();
    // The first fit (joint) was evaluated on the held-out test captures.
    let first = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .fits()
        .fits[0]
        .clone();
    assert_eq!((first.id, first.method.as_str()), (1, "joint"));
    let held_out = first.held_out_error_mm.expect("held-out error recorded");

    // A second fit, by the paper's method.
    h.state_mut().push(Command::SetFitOptions {
        method: Method::Paper,
        iterations: 5,
    });
    h.state_mut().push(Command::Navigate(View::Fit));
    h.state_mut().push(Command::StartFit);
    assert!(step_until(&mut h, Duration::from_secs(300), |wb| settled(
        wb
    ) && wb
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .fits()
        .fits
        .len()
        == 2));
    h.run_steps(2);
    // SPEC §13.1: five iterations of the paper's scheme fit the same input worse than
    // the joint fit: it is kept, not made active, and the screen says why.
    // (On the Fit screen and in the banner.)
    assert!(
        h.query_all_by_label_contains(
            "Fit 2 (paper) is kept, not made active: worse than fit 1 by"
        )
        .count()
            >= 1
    );
    let fits = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .fits()
        .clone();
    assert_eq!(fits.active, Some(1), "a worse fit became active");
    let second = fits.fits[1].clone();
    let why = second.not_made_active.clone().expect("the reason is kept");
    // In the index: a reopen shows it.
    let on_disk =
        magcal_core::fit_history::FitHistory::load(&dir.path().join("history"), &mut Vec::new());
    assert_eq!(on_disk.get(2).unwrap().not_made_active.as_ref(), Some(&why));
    // Both listed, newest first, the first with its held-out error and each with its input's
    // digest; the kept one with why; one "Make active".
    h.get_by_label(&format!(
        "{} · input {}",
        first.summary(),
        first.short_digest()
    ));
    assert!(
        first
            .summary()
            .contains(&format!("held-out {held_out:.3} mm"))
    );
    h.get_by_label_contains(&format!("fit 2 · paper · {}", &second.created[..10]));
    h.get_by_label(&why);
    h.get_by_label("● active");
    // The kept fit's long line and reason stay in a 1024-point window: they once widened
    // the screen and pushed the right-hand plots out of it.
    h.set_size(egui::vec2(1024.0, 700.0));
    h.run_steps(3);
    let plots = h
        .get_all_by_label("position change plot")
        .collect::<Vec<_>>();
    assert!(!plots.is_empty());
    for plot in plots {
        let r = plot.rect();
        assert!(
            r.right() <= 1024.5,
            "the position change plot ends at {r:?}"
        );
    }
    h.set_size(egui::vec2(1280.0, 800.0));
    h.run_steps(2);

    // The operator makes it active anyway; the Method box then shows its method.
    h.state_mut().push(Command::SetFitOptions {
        method: Method::Bundle,
        iterations: 5,
    });
    h.run_steps(2);
    h.get_by_label("Make active").click();
    assert!(step_until(&mut h, Duration::from_secs(120), settled));
    h.run_steps(2);
    let fits = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .fits()
        .clone();
    assert_eq!(fits.active, Some(2));
    assert!(fits.get(2).unwrap().not_made_active.is_none());
    assert_eq!(h.state().state.persisted.settings.fit_method, Method::Paper);
    h.get_by_label_contains("Fit 2 is the active fit again");
    for view in [View::ErrorMaps, View::Export] {
        h.state_mut().push(Command::Navigate(view));
        h.run_steps(2);
        h.get_by_label_contains("Showing fit 2 · paper");
    }

    // The operator makes the first active again.
    h.state_mut().push(Command::Navigate(View::Fit));
    h.run_steps(2);
    h.get_by_label("Make active").click();
    assert!(step_until(&mut h, Duration::from_secs(120), settled));
    h.run_steps(2);
    assert_eq!(
        h.state()
            .state
            .session
            .as_ref()
            .unwrap()
            .session
            .fits()
            .active,
        Some(1)
    );
    h.get_by_label_contains("Fit 1 is the active fit again");
    assert_eq!(h.state().state.persisted.settings.fit_method, Method::Joint);
    for view in [View::ErrorMaps, View::Export] {
        h.state_mut().push(Command::Navigate(view));
        h.run_steps(2);
        h.get_by_label_contains("Showing fit 1 · joint");
        assert!(h.query_by_label_contains("Showing fit 2").is_none());
    }

    // Export chooses the fit it exports (the active one by default): picking fit 2 there
    // makes it active.
    h.get_by_label("Fit to export").click();
    h.run_steps(2);
    // (Fit 2 was evaluated while active: its line has its held-out error now.)
    let second_now = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .fits()
        .get(2)
        .unwrap()
        .summary();
    assert!(second_now.contains("held-out"), "{second_now}");
    h.get_by_label(&second_now).click();
    assert!(step_until(&mut h, Duration::from_secs(120), settled));
    h.run_steps(2);
    assert_eq!(
        h.state()
            .state
            .session
            .as_ref()
            .unwrap()
            .session
            .fits()
            .active,
        Some(2)
    );
    h.get_by_label_contains("Showing fit 2 · paper");
}

/// The Fit screen's pose tolerance is where the placement estimate starts, unless the
/// operator turns the estimate off: then the values are the prior, as set.
#[test]
fn the_pose_tolerance_is_estimated_unless_the_operator_sets_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = super::support::harness(super::support::persisted_in(dir.path()));
    h.run_steps(2);
    h.get_by_label("Create session").click();
    h.run_steps(3);
    h.state_mut().state.view = magcal_gui::settings::View::Fit;
    h.run_steps(2);
    let options = |h: &egui_kittest::Harness<'_, magcal_gui::app::Workbench>| {
        h.state().state.persisted.settings.fit_options().bundle
    };
    assert!(options(&h).estimate_placement);
    h.get_by_label("estimate from the poses").click();
    h.run_steps(2);
    assert!(!options(&h).estimate_placement);
    h.get_by_label("estimate from the poses").click();
    h.run_steps(2);
    assert!(options(&h).estimate_placement);
}

/// SPEC §13.1, the digest: a fit made right after capturing in the window (the means as measured,
/// not yet as the file rounds them), a reopen and `magcal fit` on the same files agree on the
/// input digest: nobody calls the fit stale, and `magcal report` says "current". Reopening
/// brings back the active fit's evaluation (in the background) and its convergence curves.
#[test]
fn a_fit_right_after_capturing_is_current_for_a_reopen_and_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let session_dir = dir.path().join("fresh");
    drop(Session::create(&session_dir, SessionMeta::default(), &rig, &protocol).unwrap());
    let mut persisted = Persisted::default();
    persisted.settings.sessions_dir = dir.path().to_path_buf();
    persisted.settings.fit_method = Method::Joint;
    persisted.last_session = Some(session_dir.clone());
    let mut h = harness(persisted);
    h.run_steps(3);
    // Captured through the window's own session, as the capture command does: means of 7
    // frames of whole counts, sevenths that captures.csv rounds to 4 decimals.
    let config = SimConfig {
        seed: 9,
        frames_per_step: Some(7),
        test_poses: 4,
        ..SimConfig::default()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    {
        let active = h.state_mut().state.session.as_mut().expect("opened");
        simulated.append_to(&mut active.session).unwrap();
        active.refresh();
        active.results.captures_changed();
    }
    h.state_mut().push(Command::Navigate(View::Fit));
    h.state_mut().push(Command::StartFit);
    assert!(step_until(&mut h, Duration::from_secs(300), |wb| settled(
        wb
    ) && wb
        .state
        .session
        .as_ref()
        .is_some_and(|a| !a.session.fits().is_empty())));
    let gui_fit = {
        let active = h.state().state.session.as_ref().unwrap();
        assert_eq!(active.results.staleness(Stage::Fit), None);
        active.session.fits().active().unwrap().clone()
    };

    // A reopen (another process's view of the files) computes the same digest.
    let reopened = Session::open(&session_dir).unwrap();
    assert_eq!(reopened.input_digest().unwrap(), gui_fit.input_digest);
    assert_eq!(reopened.fit_is_current(gui_fit.id), Some(true));

    // The window reopens it: the fit is current, its curves and evaluation come back.
    h.state_mut().push(Command::CloseSession);
    h.run_steps(2);
    h.state_mut()
        .push(Command::OpenSession(session_dir.clone()));
    assert!(step_until(
        &mut h,
        Duration::from_secs(120),
        settled_evaluation
    ));
    {
        let active = h.state().state.session.as_ref().unwrap();
        assert_eq!(
            active.results.staleness(Stage::Fit),
            None,
            "stale on reopening"
        );
        let fit = &active.results.fit.as_ref().unwrap().value;
        assert!(fit.result.is_none(), "restored from the session");
        assert!(
            active
                .results
                .convergence_history()
                .is_some_and(|h| !h.is_empty()),
            "its curves are kept"
        );
    }
    h.state_mut().push(Command::Navigate(View::ErrorMaps));
    h.run_steps(3);
    assert!(
        h.query_by_label_contains("No evaluation yet").is_none(),
        "the evaluation is restored"
    );
    h.state_mut().push(Command::Navigate(View::Fit));
    h.run_steps(3);
    h.get_by_label_contains("Convergence of the active fit, as kept in the session");

    // The command line, on the same files: the same digest; the report says current.
    h.state_mut().push(Command::CloseSession);
    h.run_steps(2);
    let s = session_dir.to_str().unwrap();
    let out = dir.path().join("cli.toml");
    // The commands' own code, run in-process (`magcal::cli::run`, what the binary runs).
    let run = |args: &[&str]| {
        use clap::Parser as _;
        let cli =
            magcal::cli::Cli::try_parse_from(std::iter::once("magcal").chain(args.iter().copied()))
                .unwrap();
        magcal::cli::run(cli).unwrap();
    };
    run(&[
        "fit",
        s,
        "--method",
        "joint",
        "--out",
        out.to_str().unwrap(),
    ]);
    let cli_bundle = magcal_core::bundle::CalibrationBundle::load(&out).unwrap();
    assert_eq!(cli_bundle.input_digest, gui_fit.input_digest);
    let html = dir.path().join("r.html");
    run(&[
        "report",
        s,
        "--out",
        html.to_str().unwrap(),
        "--no-cross-validation",
        "--no-cramer-rao",
    ]);
    let html = std::fs::read_to_string(&html).unwrap();
    assert!(
        html.contains("current captures and exclusions"),
        "not current"
    );
    assert!(!html.contains("stale: the session"), "said stale");
}

fn settled_evaluation(wb: &magcal_gui::app::Workbench) -> bool {
    wb.state.session.as_ref().is_some_and(|a| {
        !a.tasks.is_busy() && a.results.fit.is_some() && a.results.current_evaluation().is_some()
    })
}

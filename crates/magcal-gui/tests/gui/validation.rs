//! The validation tabs of the error maps, driven through the UI on a fitted demo session:
//! leave-one-height-out cross-validation (run, table, cancel, invalidated by a new fit), the
//! Cramér–Rao map, and held-out `test` captures labelled as such.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Duration;

use super::support::{harness, step_until};
use crate::shared::demo::{demo_session, fitted_demo};
use egui::accesskit::Role;
use egui_kittest::Harness;
use egui_kittest::kittest::{NodeT, Queryable, by};
use magcal_core::calibration::{FitOptions, Method};
use magcal_core::evaluation::{self, ErrorSummary, EvaluateOptions};
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::{Session, SessionMeta};
use magcal_core::simulator::{SimConfig, simulate_session};
use magcal_gui::app::Workbench;
use magcal_gui::command::Command;
use magcal_gui::results::Stage;
use magcal_gui::settings::Persisted;

/// The text of every label and button, in the order the UI laid them out (a grid row's cells
/// are consecutive).
fn label_texts(h: &Harness<'_, Workbench>) -> Vec<String> {
    h.query_all(by().predicate(|n| matches!(n.role(), Role::Label | Role::Button)))
        .filter_map(|n| match n.accesskit_node().role() {
            Role::Label => n.value(),
            _ => n.accesskit_node().label(),
        })
        .collect()
}

/// The cells after the row label `label` (which must appear exactly once).
fn row_after(texts: &[String], label: &str, cells: usize) -> Vec<String> {
    let at: Vec<usize> = (0..texts.len()).filter(|&i| texts[i] == label).collect();
    assert_eq!(at.len(), 1, "row {label:?} in {texts:?}");
    texts[at[0] + 1..at[0] + 1 + cells].to_vec()
}

/// The table's cells for a summary: poses fitted, located, |x| |y| |z|, 3-D mean and max,
/// direction mean and max.
fn expected_cells(fitted: &str, s: &ErrorSummary) -> Vec<String> {
    let p = s.mean_abs_position_mm;
    let mut cells = vec![fitted.to_string(), s.points.to_string()];
    for v in [
        p.x,
        p.y,
        p.z,
        s.mean_position_3d_mm,
        s.max_position_3d_mm,
        s.mean_direction_deg,
        s.max_direction_deg,
    ] {
        cells.push(format!("{v:.3}"));
    }
    cells
}

/// The options the active fit records (cross-validation refits with them).
fn set_fit_options(h: &mut egui_kittest::Harness<'static, Workbench>, options: FitOptions) {
    let active = h.state_mut().state.session.as_mut().unwrap();
    active.results.fit.as_mut().unwrap().value.options = options;
}

fn no_error(wb: &Workbench) -> bool {
    wb.state.messages.last_error().is_none()
}

#[test]
fn cross_validation_and_cramer_rao_map_through_the_error_maps() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(demo_session(dir.path(), 10).unwrap());
    fitted_demo(&mut h).unwrap();
    h.get_by_label("Error maps").click();
    h.run_steps(2);
    h.get_by_label("Cross-validation").click();
    h.run_steps(2);
    assert!(
        h.query_by_label("Not run yet for this calibration.")
            .is_some()
    );

    h.get_by_label("Run cross-validation").click();
    h.run_steps(1);
    assert!(
        h.state()
            .state
            .tasks()
            .is_some_and(|t| t.cross_validation.is_some())
    );
    assert!(
        step_until(&mut h, Duration::from_secs(300), |wb| {
            wb.state
                .results()
                .is_some_and(|r| r.current_cross_validation().is_some())
                || !no_error(wb)
        }),
        "cross-validation did not finish"
    );
    assert!(no_error(h.state()), "{:?}", h.state().state.messages.log);
    h.run_steps(2);

    // The same computation called directly: the demo's fit is `joint` with the default
    // iterations and no exclusions.
    let wb = h.state();
    let fit = FitOptions::with_method(Method::Joint);
    assert_eq!(
        wb.state
            .results()
            .and_then(|r| r.fit.as_ref())
            .map(|f| &f.value.options),
        Some(&fit)
    );
    let active = wb.state.session.as_ref().unwrap();
    let captures = active.session.effective_captures();
    let direct = evaluation::cross_validate_by_height(
        &active.session.rig,
        &captures,
        &fit,
        &EvaluateOptions::default(),
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap();
    let shown = wb
        .state
        .results()
        .and_then(|r| r.current_cross_validation())
        .unwrap();
    assert!(!shown.data_changed);
    assert_eq!(shown.result, direct);
    let heights: Vec<f64> = direct.folds.iter().map(|f| f.height_m).collect();
    assert_eq!(heights, evaluation::calibration_heights(&captures));
    assert_eq!(heights.len(), 3);

    // Every fold's row shows that fold's numbers, and the overall row the overall ones.
    let texts = label_texts(&h);
    for f in &direct.folds {
        let label = format!("y = {:.0} mm", f.height_m * 1e3);
        assert_eq!(
            row_after(&texts, &label, 9),
            expected_cells(&f.poses_fitted.to_string(), &f.evaluation.summary),
            "fold {label}"
        );
        assert_eq!(f.poses_fitted, 66);
        assert_eq!(f.evaluation.summary.points, 33);
    }
    assert_eq!(
        row_after(&texts, "all heights", 9),
        expected_cells("", &direct.summary)
    );
    // Next to them, the after-calibration figures on the poses the fit has seen.
    let all = h
        .state()
        .state
        .results()
        .and_then(|r| r.current_evaluation())
        .unwrap();
    assert!(all.held_out.is_none());
    let after = &all.calibration_poses.as_ref().unwrap().after.summary;
    assert_eq!(
        row_after(&texts, "after calibration (calibration poses)", 9),
        expected_cells("99", after)
    );

    // The before/after table gains the cross-validated rows.
    h.get_by_label("Before / after").click();
    h.run_steps(2);
    let texts = label_texts(&h);
    let p = direct.summary.mean_abs_position_mm;
    assert_eq!(
        row_after(&texts, "position, cross-validated, mm", 3),
        vec![
            format!("{:.2}", p.x),
            format!("{:.2}", p.y),
            format!("{:.2}", p.z)
        ]
    );
    assert!(
        h.query_by_label("Evaluated on: Calibration poses")
            .is_some()
    );

    // Cancelling a second run keeps the finished result. The demo's joint folds finish in
    // milliseconds, so this run refits with a long paper scheme that is sure to be cancelled.
    h.get_by_label("Cross-validation").click();
    h.run_steps(2);
    set_fit_options(
        &mut h,
        FitOptions {
            method: Method::Paper,
            iterations: 100_000,
            ..FitOptions::default()
        },
    );
    h.get_by_label("Run cross-validation").click();
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .tasks()
        .and_then(|t| t.cross_validation.as_ref())
        .is_some_and(|r| r.progress.is_some())));
    h.get_by_label("Cancel cross-validation").click();
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .tasks()
        .is_none_or(|t| t.cross_validation.is_none())));
    assert_eq!(
        h.state()
            .state
            .results()
            .and_then(|r| r.current_cross_validation())
            .map(|c| &c.result),
        Some(&direct)
    );
    assert!(
        h.state()
            .state
            .messages
            .log
            .iter()
            .any(|e| e.message.starts_with("cross-validation cancelled"))
    );
    set_fit_options(&mut h, fit.clone());

    // The Cramér–Rao map is computed after the fit; the tab shows its median.
    h.get_by_label("Cramér–Rao map").click();
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .results()
        .is_some_and(|r| r.current_cramer_rao().is_some())));
    h.run_steps(2);
    let model = h.state().state.calibration().unwrap().array_model();
    let noise = evaluation::measured_noise_counts(&captures).unwrap();
    // Over the volume the screen uses: the bundle's (SPEC §7.1).
    let volume = {
        let state = &h.state().state;
        let bundle = &state.results().unwrap().fit.as_ref().unwrap().value.bundle;
        bundle
            .working_volume(Some(&state.session.as_ref().unwrap().session.rig))
            .0
    };
    let map = evaluation::cramer_rao_map(&model, Some(&volume), 0.03, 0.02, noise).unwrap();
    let ((median_m, max_m), _) = map.median_and_max();
    assert_eq!(
        h.state()
            .state
            .results()
            .and_then(|r| r.current_cramer_rao())
            .unwrap()
            .map,
        map
    );
    h.get_by_label(&format!("median σ3D {:.4} mm", median_m * 1e3));
    h.get_by_label(&format!("max σ3D {:.4} mm", max_m * 1e3));
    assert!(
        h.query_by_label_contains(&format!("noise {noise:.2} counts per channel, measured"))
            .is_some()
    );
    // One row per grid height, each with its node count.
    let layers = magcal_gui::validation::map_layers(&map);
    let texts = label_texts(&h);
    for l in &layers {
        let cells = row_after(&texts, &format!("y = {:.0} mm", l.height_m * 1e3), 2);
        assert_eq!(cells[0], l.points.len().to_string());
        assert_eq!(cells[1], format!("{:.4}", l.median_sigma_3d_m * 1e3));
    }
    // Another spacing recomputes it.
    h.get_by_label("40 mm").click();
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .results()
        .and_then(|r| r.current_cramer_rao())
        .is_some_and(|c| (c.map.spacing_m - 0.04).abs() < 1e-12)));
    let coarse = evaluation::cramer_rao_map(&model, Some(&volume), 0.04, 0.02, noise).unwrap();
    h.run_steps(2);
    h.get_by_label(&format!(
        "median σ3D {:.4} mm",
        coarse.median_and_max().0.0 * 1e3
    ));

    // A new fit replaces the calibration: the old cross-validation and map are gone.
    h.state_mut().push(Command::StartFit);
    h.run_steps(1);
    assert!(step_until(&mut h, Duration::from_secs(300), |wb| wb
        .state
        .tasks()
        .is_none_or(|t| t.fit.is_none())));
    // A new fit makes the old cross-validation stale: kept, marked, not current.
    let results = h.state().state.results().unwrap();
    assert!(results.is_stale(Stage::CrossValidation));
    assert!(results.current_cross_validation().is_none());
    assert_eq!(results.earlier_fits.len(), 1);
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .results()
        .is_some_and(|r| r.current_cramer_rao().is_some())));
    assert_eq!(
        h.state()
            .state
            .results()
            .and_then(|r| r.current_cramer_rao())
            .unwrap()
            .map,
        map
    );
    assert!(no_error(h.state()), "{:?}", h.state().state.messages.log);
}

/// Like `demo_session`, plus held-out `test` captures that belong to no protocol step.
fn session_with_test_captures(dir: &Path) -> PathBuf {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        seed: 4,
        frames_per_step: Some(10),
        test_poses: 12,
        ..SimConfig::default()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    let session_dir = dir.join("held-out");
    let meta = SessionMeta {
        name: "held-out".into(),
        operator: "test".into(),
        notes: String::new(),
        created: "2026-01-01T00:00:00+00:00".into(),
        source: "simulator (seed 4)".into(),
    };
    let mut session = Session::create(&session_dir, meta, &rig, &protocol).unwrap();
    simulated.append_to(&mut session).unwrap();
    session_dir
}

/// The paper's table as the before/after tab shows it: row label → x, y, z, 3-D mean, max.
fn expected_table(e: &evaluation::Evaluation) -> Vec<(String, Vec<String>)> {
    let held_out = if e.set == evaluation::EvaluationSet::HeldOut {
        " (held out)"
    } else {
        ""
    };
    let cells = |v: nalgebra::Vector3<f64>, mean: f64, max: f64| {
        [v.x, v.y, v.z, mean, max]
            .iter()
            .map(|x| format!("{x:.2}"))
            .collect::<Vec<_>>()
    };
    let (b, a) = (&e.before.summary, &e.after.summary);
    vec![
        (
            "position before, mm".into(),
            cells(
                b.mean_abs_position_mm,
                b.mean_position_3d_mm,
                b.max_position_3d_mm,
            ),
        ),
        (
            format!("position after, mm{held_out}"),
            cells(
                a.mean_abs_position_mm,
                a.mean_position_3d_mm,
                a.max_position_3d_mm,
            ),
        ),
        (
            "direction before, °".into(),
            cells(
                b.mean_abs_direction_deg,
                b.mean_direction_deg,
                b.max_direction_deg,
            ),
        ),
        (
            format!("direction after, °{held_out}"),
            cells(
                a.mean_abs_direction_deg,
                a.mean_direction_deg,
                a.max_direction_deg,
            ),
        ),
    ]
}

fn assert_table_shows(h: &Harness<'_, Workbench>, e: &evaluation::Evaluation) {
    let texts = label_texts(h);
    for (label, cells) in expected_table(e) {
        assert_eq!(row_after(&texts, &label, 5), cells, "{:?}: {label}", e.set);
    }
}

#[test]
fn held_out_test_captures_are_labelled_as_held_out() {
    use evaluation::EvaluationSet::{CalibrationPoses, HeldOut};
    let dir = tempfile::tempdir().unwrap();
    let session_dir = session_with_test_captures(dir.path());
    let mut persisted = Persisted::default();
    persisted.settings.sessions_dir = dir.path().to_path_buf();
    persisted.last_session = Some(session_dir);
    persisted.settings.fit_method = Method::Joint;
    let mut h = harness(persisted);
    fitted_demo(&mut h).unwrap();
    h.get_by_label("Error maps").click();
    h.run_steps(3);

    // Both sets were evaluated, each on its own rows, as the core evaluates them.
    let wb = h.state();
    let all = wb
        .state
        .results()
        .and_then(|r| r.current_evaluation())
        .cloned()
        .unwrap();
    let active = wb.state.session.as_ref().unwrap();
    let captures = active.session.effective_captures();
    let before = magcal_core::model::ArrayModel::nominal(&active.session.rig);
    let after = wb.state.calibration().unwrap().array_model();
    let heights = active.session.protocol.heights_m.clone();
    // Located over the bundle's working volume, as the screen does (SPEC §7.1).
    let bundle = &wb
        .state
        .results()
        .unwrap()
        .fit
        .as_ref()
        .unwrap()
        .value
        .bundle;
    let options =
        EvaluateOptions::default().with_volume(bundle.working_volume(Some(&active.session.rig)).0);
    let held_out = evaluation::evaluate_set(&before, &after, &captures, HeldOut, &options).unwrap();
    let poses =
        evaluation::evaluate_set(&before, &after, &captures, CalibrationPoses, &options).unwrap();
    assert_eq!(all.held_out.as_ref(), Some(&held_out));
    assert_eq!(all.calibration_poses.as_ref(), Some(&poses));
    assert_eq!(held_out.after.summary.points, 12);
    assert_eq!(poses.after.summary.points, 99);

    // Shown first: the held-out captures, one group (they sit at random heights), their table.
    h.get_by_label("Evaluated on: Held-out test captures");
    h.get_by_label("held-out test poses");
    let first_height = format!("y = {:.0} mm", heights[0] * 1e3);
    assert!(h.query_by_label(&first_height).is_none());
    assert_table_shows(&h, &held_out);

    // The selector switches to the calibration poses: one group per protocol height, their
    // own table, labelled optimistic.
    h.get_by_label("Calibration poses").click();
    h.run_steps(3);
    h.get_by_label("Evaluated on: Calibration poses");
    assert!(h.query_by_label("held-out test poses").is_none());
    let groups = magcal_gui::views::error_maps::point_groups(&poses, &heights);
    assert_eq!(groups.len(), heights.len());
    for (g, height_m) in groups.iter().zip(&heights) {
        assert_eq!(g.title, format!("y = {:.0} mm", height_m * 1e3));
        assert_eq!(g.capture_indices.len(), 33);
        h.get_by_label(&g.title).click();
        h.run_steps(2);
        assert!(
            h.query_by_label_contains(&format!("Top view, {} after", g.title))
                .is_some(),
            "{}",
            g.title
        );
    }
    assert_table_shows(&h, &poses);

    // And back.
    h.get_by_label("Held-out test captures").click();
    h.run_steps(3);
    h.get_by_label("Evaluated on: Held-out test captures");
    assert_table_shows(&h, &held_out);

    // The cross-validation table sets the kept calibration on each set next to the folds.
    h.get_by_label("Cross-validation").click();
    h.run_steps(2);
    h.get_by_label("Run cross-validation").click();
    assert!(
        step_until(&mut h, Duration::from_secs(300), |wb| {
            wb.state
                .results()
                .is_some_and(|r| r.current_cross_validation().is_some())
                || !no_error(wb)
        }),
        "cross-validation did not finish"
    );
    assert!(no_error(h.state()), "{:?}", h.state().state.messages.log);
    h.run_steps(2);
    let texts = label_texts(&h);
    assert_eq!(
        row_after(&texts, "after calibration (calibration poses)", 9),
        expected_cells("99", &poses.after.summary)
    );
    assert_eq!(
        row_after(&texts, "after calibration (held-out test captures)", 9),
        expected_cells("99", &held_out.after.summary)
    );
}

//! What an operator misreads: the paper's rows named as the paper's, legends
//! beside the bars they name, screens that fit 1024 × 700, one "nothing received yet", a "no
//! dialog" banner that goes once the path came, the Live strip chart's step at a new baseline
//! explained, and paths shown and remembered absolute.

use std::path::{Path, PathBuf};

use super::quiet::{attach_scripted_source, send};
use super::support::{harness, logged, persisted_in, session_with_captures};
use crate::shared::demo::{demo_session, fitted_demo};
use egui_kittest::kittest::{NodeT, Queryable};
use magcal_gui::command::Command;
use magcal_gui::settings::View;
use magcal_gui::views::error_maps::PAPER_SOURCE;

const SMALL: egui::Vec2 = egui::vec2(1024.0, 700.0);

/// A node's text: a label's is its value, a button's its label.
fn text_of(node: &egui_kittest::Node<'_>) -> String {
    let n = node.accesskit_node();
    n.label().or_else(|| n.value()).unwrap_or_default()
}

fn inside(rect: egui::Rect, size: egui::Vec2) -> bool {
    rect.left() >= -0.5
        && rect.top() >= -0.5
        && rect.right() <= size.x + 0.5
        && rect.bottom() <= size.y + 0.5
}

/// The Error maps' "paper" rows carry their unit and say they are the published paper's
/// figures, with the source; for a rig unlike the paper's they are left out and a line says
/// why. The bar chart's legend is above the bars, not on them, and at 1024 × 700 the row of
/// heights and the vector-scale slider stay in the window.
#[test]
fn the_error_maps_name_the_papers_figures_and_fit_a_small_window() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(demo_session(dir.path(), 10).unwrap());
    fitted_demo(&mut h).unwrap();
    h.state_mut().push(Command::Navigate(View::ErrorMaps));
    h.run_steps(3);
    for row in [
        "paper (§4.2): position before, mm",
        "paper (§4.2): position after, mm",
        "paper (§4.2): direction before, °",
        "paper (§4.2): direction after, °",
    ] {
        h.get_by_label(row);
    }
    assert!(h.query_by_label("paper: position before").is_none());
    let note = h.get_by_label_contains("the published paper's figures, not this session's");
    let text = text_of(&note);
    assert!(text.contains(PAPER_SOURCE), "{text}");

    for size in [egui::vec2(1280.0, 800.0), SMALL] {
        h.set_size(size);
        h.run_steps(4);
        let plot = h.get_by_label("error bars plot").rect();
        for entry in ["before (nominal)", "after (calibrated)"] {
            let legend = h.get_by_label(entry).rect();
            assert!(
                !legend.intersects(plot) && legend.bottom() <= plot.top() + 0.5,
                "{size:?}: the legend {entry} {legend:?} is on the bars {plot:?}"
            );
        }
        // The label and the slider it labels.
        let slider: Vec<egui::Rect> = h
            .get_all_by_label("Vector scale")
            .map(|n| n.rect())
            .collect();
        assert_eq!(slider.len(), 2);
        for r in slider {
            assert!(inside(r, size), "{size:?}: the slider {r:?} is cut");
        }
        for height in ["y = 100 mm", "y = 250 mm"] {
            let r = h.get_by_label(height).rect();
            assert!(inside(r, size), "{size:?}: {height} {r:?}");
        }
    }

    // A rig unlike the paper's (one sensor 5 cm off the paper's frame): no paper rows.
    h.state_mut()
        .state
        .session
        .as_mut()
        .unwrap()
        .session
        .rig
        .sensors[0]
        .position_m
        .x += 0.05;
    h.run_steps(2);
    assert!(
        h.query_by_label_contains("paper (§4.2)").is_none(),
        "paper rows beside a rig unlike the paper's"
    );
    h.get_by_label_contains("The published paper's figures (");
    h.get_by_label_contains("do not compare with this rig's");
}

/// A banner with a long message wraps in a 1024-point window: its text and its Dismiss button
/// stay inside.
#[test]
fn a_long_banner_wraps_inside_a_small_window() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.set_size(SMALL);
    h.run_steps(2);
    let message = "the source delivers 16 sensors, the rig has 32: every channel past the 48th \
                   is missing, so captures of this session cannot be fitted with its rig; check \
                   the rig file's sensors against the firmware's frame before capturing anything";
    h.state_mut().state.messages.warn(message);
    h.run_steps(3);
    let label = h.get_by_label(message).rect();
    let dismiss = h.get_by_label("Dismiss").rect();
    assert!(inside(label, SMALL), "the banner's text {label:?} is cut");
    assert!(inside(dismiss, SMALL), "Dismiss {dismiss:?} is cut");
    assert!(!label.intersects(dismiss), "{label:?} under {dismiss:?}");
}

/// The Protocol screen at 1024 × 700: the side view is in the window beside the top view,
/// not cut at its edge.
#[test]
fn the_protocol_views_fit_a_small_window() {
    let dir = tempfile::tempdir().unwrap();
    let session = session_with_captures(&dir.path().join("s"), 3);
    let mut persisted = persisted_in(dir.path());
    persisted.last_session = Some(session);
    let mut h = harness(persisted);
    h.set_size(SMALL);
    h.run_steps(4);
    assert_eq!(h.state().state.view, View::Protocol);
    let top = h.get_by_label("protocol top view").rect();
    let side = h.get_by_label("protocol side view").rect();
    for (name, r) in [("top", top), ("side", side)] {
        assert!(inside(r, SMALL), "the {name} view {r:?} is cut");
    }
    assert!(!top.intersects(side), "{top:?} and {side:?}");

    // With Help open beside it the step list gives way: the views and the capture button
    // stay left of the Help panel instead of running under it.
    h.state_mut().push(Command::ToggleHelp);
    h.run_steps(4);
    let help_left = h.get_by_label("Keyboard shortcuts").rect().left();
    let top = h.get_by_label("protocol top view").rect();
    let side = h.get_by_label("protocol side view").rect();
    let capture = h.get_by_label("Capture").rect();
    for (name, r) in [("top view", top), ("side view", side), ("Capture", capture)] {
        assert!(
            inside(r, SMALL) && r.right() <= help_left + 0.5,
            "{name} {r:?} runs under the Help panel (from x = {help_left})"
        );
    }
    assert!(!top.intersects(side), "{top:?} and {side:?}");
}

/// A protocol file with a long name keeps the new-session form's "Choose…" buttons in their
/// column, clear of "Open or resume"; the whole path is on hover.
#[test]
fn a_long_protocol_name_keeps_choose_in_its_column() {
    let dir = tempfile::tempdir().unwrap();
    let mut persisted = persisted_in(dir.path());
    persisted.new_session.protocol_path = format!(
        "{}/protocols/a-protocol-with-a-very-long-descriptive-name-for-the-second-bench-2026.toml",
        dir.path().display()
    );
    persisted.new_session.rig_path = format!(
        "{}/rigs/a-rig-with-a-very-long-descriptive-name-for-the-second-bench-2026.toml",
        dir.path().display()
    );
    let mut h = harness(persisted);
    h.run_steps(3);
    let open = h.get_by_label("Open or resume").rect();
    let choose: Vec<egui::Rect> = h.get_all_by_label("Choose…").map(|n| n.rect()).collect();
    assert!(choose.len() >= 2);
    for r in choose {
        assert!(
            r.right() <= open.left(),
            "Choose… {r:?} runs into the next column ({open:?})"
        );
    }
}

/// A serial source that has sent nothing yet says "nothing received yet" once on Start.
#[test]
fn nothing_received_yet_is_said_once() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    let _tx = attach_scripted_source(&mut h);
    h.run_steps(3);
    assert_eq!(h.state().state.view, View::Start);
    assert_eq!(
        h.get_all_by_label("nothing received yet").count(),
        1,
        "said more than once"
    );
}

/// Where no file dialog can open, the path typed instead answers it: the "no file dialog"
/// banner goes, and the path (typed relative to the folder magcal runs in) is kept absolute.
#[test]
fn the_no_dialog_banner_goes_once_the_typed_path_is_used() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.state_mut().dialogs.provider.set_unavailable(true);
    h.run_steps(2);
    h.get_all_by_label("Choose…").next().unwrap().click();
    h.run_steps(3);
    assert!(
        h.state()
            .state
            .messages
            .banner
            .as_ref()
            .is_some_and(|b| b.message.starts_with("No file dialog could open"))
    );
    // Tests run in the package's folder (crates/magcal-gui); the assets are the repository's.
    h.state_mut().views.typed_path = "../../assets/rigs/wearable32-text.toml".into();
    h.run_steps(1);
    h.get_by_label("Use this path").click();
    h.run_steps(3);
    let wb = h.state();
    assert!(
        wb.state.messages.banner.is_none(),
        "{:?}",
        wb.state.messages.banner
    );
    assert!(
        h.query_by_label_contains("No file dialog could open")
            .is_none()
    );
    let rig_path = PathBuf::from(&wb.state.persisted.new_session.rig_path);
    assert!(rig_path.is_absolute(), "{}", rig_path.display());
    assert_eq!(
        rig_path,
        std::fs::canonicalize("../../assets/rigs/wearable32-text.toml").unwrap()
    );
    assert!(logged(wb, &rig_path.display().to_string()));
}

/// When a new baseline starts being subtracted, the Live strip chart's lines step; the chart
/// says where and why, naming the baseline.
#[test]
fn the_strip_chart_says_when_a_baseline_was_applied() {
    let dir = tempfile::tempdir().unwrap();
    let session = session_with_captures(&dir.path().join("s"), 1);
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    h.state_mut().push(Command::OpenSession(session));
    h.run_steps(3);
    let tx = attach_scripted_source(&mut h);
    h.state_mut().push(Command::Navigate(View::Live));
    for seq in 0..20 {
        send(&tx, seq);
        h.step();
    }
    assert!(
        h.query_by_label_contains("was applied").is_none(),
        "no step yet"
    );
    // The baseline changes mid-stream, as when a baseline step is captured.
    let acq = h.state_mut().state.source.as_mut().unwrap();
    let shifted: Vec<f64> = acq
        .baseline_counts
        .clone()
        .unwrap_or_else(|| vec![32_768.0; 96])
        .iter()
        .map(|c| c + 50.0)
        .collect();
    acq.baseline_counts = Some(shifted);
    for seq in 20..40 {
        send(&tx, seq);
        h.step();
    }
    h.run_steps(2);
    let note = h.get_by_label_contains("was applied");
    let text = text_of(&note);
    assert!(
        text.contains("\"Baseline (magnet removed)\"") && text.contains("offset"),
        "{text}"
    );
    assert_eq!(
        h.state()
            .state
            .source
            .as_ref()
            .unwrap()
            .live
            .baseline_applied_s
            .len(),
        1
    );
}

/// The path from the test's folder to `target` with `..` steps (a relative path an older
/// version could have stored).
fn relative_from_here(target: &Path) -> PathBuf {
    let here = std::fs::canonicalize(".").unwrap();
    let target = std::fs::canonicalize(target).unwrap();
    let mut up = PathBuf::new();
    let mut base = here.as_path();
    while !target.starts_with(base) {
        up.push("..");
        base = base.parent().unwrap();
    }
    up.join(target.strip_prefix(base).unwrap())
}

/// A session stored relative by an older version is resolved and reopened, then kept
/// absolute; one that is not found from here is dropped from the list with a line that says
/// so, instead of a greyed "gone" entry.
#[test]
fn relative_recent_sessions_are_resolved_or_dropped_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    let session = session_with_captures(&dir.path().join("s"), 2);
    let relative = relative_from_here(&session);
    assert!(relative.is_relative());
    let mut persisted = persisted_in(dir.path());
    persisted.recent_sessions = vec![relative.clone(), PathBuf::from("no-such-folder/s2")];
    persisted.last_session = Some(relative);
    let mut h = harness(persisted);
    h.run_steps(4);
    let wb = h.state();
    let absolute = std::fs::canonicalize(&session).unwrap();
    assert_eq!(wb.state.persisted.recent_sessions, vec![absolute.clone()]);
    assert_eq!(wb.state.persisted.last_session, Some(absolute.clone()));
    assert_eq!(
        wb.state
            .session
            .as_ref()
            .map(|a| a.session.dir().to_path_buf()),
        Some(absolute)
    );
    assert!(
        logged(wb, "no-such-folder/s2 was stored relative"),
        "{:?}",
        wb.state.messages.log
    );
}

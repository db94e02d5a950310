//! The Protocol screen: the end of the protocol is announced on screen with
//! the next action (and the Fit screen knows it), captured points are marked in the views, and
//! nothing moves under the pointer when a capture starts. A baseline between two (SPEC §5)
//! heights tells the operator to remove the magnet and why, and shows in the step list.

use std::path::Path;

use super::quiet::{attach_scripted_source, protocol_with_scripted_source, send};
use super::support::{harness, overlaps};
use egui_kittest::kittest::{NodeT, Queryable};
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::{Session, SessionMeta};
use magcal_core::simulator::{SimConfig, simulate_session};
use magcal_gui::command::Command;
use magcal_gui::geometry::Projection;
use magcal_gui::settings::{Persisted, View};
use magcal_gui::views::protocol::{StepDisplay, point_marks};

/// A simulated session with the protocol's first `captured` steps captured.
fn session_with_steps(dir: &Path, captured: usize) -> Persisted {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let config = SimConfig {
        seed: 3,
        frames_per_step: Some(5),
        test_poses: 0,
        ..SimConfig::default()
    };
    let simulated = simulate_session(&rig, &protocol, &config);
    let meta = SessionMeta {
        name: "partial".into(),
        operator: String::new(),
        notes: String::new(),
        created: String::new(),
        source: "simulator".into(),
    };
    let session_dir = dir.join("partial");
    let mut session = Session::create(&session_dir, meta, &rig, &protocol).unwrap();
    for (step, capture) in simulated
        .captures
        .captures
        .into_iter()
        .enumerate()
        .take(captured)
    {
        session.append_capture(Some(step), capture).unwrap();
    }
    let mut persisted = Persisted::default();
    persisted.settings.sessions_dir = dir.to_path_buf();
    persisted.last_session = Some(session_dir);
    persisted
}

#[test]
fn the_last_capture_brings_a_completion_banner_with_the_next_action() {
    let dir = tempfile::tempdir().unwrap();
    let steps = Protocol::default_protocol().steps.len();
    let mut h = harness(session_with_steps(dir.path(), steps - 1));
    h.run_steps(3);
    assert_eq!(h.state().state.view, View::Protocol);
    assert_eq!(
        h.state().state.session.as_ref().map(|a| a.current_step),
        Some(steps - 1)
    );
    assert!(h.query_by_label_contains("Protocol complete").is_none());
    // The Fit screen knows the protocol is not done yet.
    h.state_mut().push(Command::Navigate(View::Fit));
    h.run_steps(2);
    h.get_by_label_contains(&format!("{} of {steps} steps captured so far", steps - 1));
    h.state_mut().push(Command::Navigate(View::Protocol));
    h.run_steps(2);

    let tx = attach_scripted_source(&mut h);
    for seq in 0..10 {
        send(&tx, seq);
    }
    h.run_steps(2);
    h.state_mut().push(Command::StartCapture);
    h.run_steps(1);
    for seq in 10..1010 {
        send(&tx, seq);
    }
    h.run_steps(3);
    assert!(
        h.state()
            .state
            .session
            .as_ref()
            .is_some_and(|a| a.protocol_complete()),
        "{:?}",
        h.state().state.messages.log
    );
    h.get_by_label_contains(&format!(
        "Protocol complete: {steps} of {steps} steps captured. Next: run the fit."
    ));
    h.get_by_label("Go to Fit ▶").click();
    h.run_steps(2);
    assert_eq!(h.state().state.view, View::Fit);
    // The Fit screen's empty state says the protocol is complete, not "capture the protocol".
    h.get_by_label_contains(&format!(
        "The protocol is complete ({steps} of {steps} steps captured)"
    ));
    assert!(h.query_by_label_contains("Capture the protocol").is_none());
}

#[test]
fn captured_points_are_told_apart_from_pending_ones_in_both_views() {
    let dir = tempfile::tempdir().unwrap();
    let protocol = Protocol::default_protocol();
    // Everything up to and including the first height's points.
    let last_of_height_0 = protocol
        .steps
        .iter()
        .rposition(|s| s.height_index == Some(0))
        .unwrap();
    let mut h = harness(session_with_steps(dir.path(), last_of_height_0 + 1));
    h.run_steps(3);
    let active = h.state().state.session.as_ref().unwrap();
    let height = |h: usize| move |s: &magcal_core::protocol::Step| s.height_index == Some(h);
    let (captured, pending) = point_marks(active, Projection::Top, height(0));
    assert_eq!(
        (captured.len(), pending.len()),
        (11, 0),
        "height 1: all captured"
    );
    let (captured, pending) = point_marks(active, Projection::Top, height(1));
    assert_eq!(
        (captured.len(), pending.len()),
        (0, 11),
        "height 2: none yet"
    );
    // Side view (x against height): every height's points, captured where all are.
    let (captured, pending) = point_marks(active, Projection::Side, |_| true);
    assert!(!captured.is_empty() && !pending.is_empty());
    assert!(
        captured.iter().all(|p| (p[1] - 100.0).abs() < 1e-6),
        "only the first height (y = 100 mm) is captured: {captured:?}"
    );
}

#[test]
fn the_auto_capture_checkbox_stays_put_when_a_capture_starts() {
    let dir = tempfile::tempdir().unwrap();
    let (mut h, tx) = protocol_with_scripted_source(dir.path());
    let checkbox = h.get_by_label("Auto-capture when stable").rect();
    let cancel = h.get_by_label("Cancel").rect();
    assert!(
        h.get_by_label("Cancel").accesskit_node().is_disabled(),
        "no capture to cancel yet"
    );
    h.state_mut().push(Command::StartCapture);
    h.run_steps(1);
    send(&tx, 500);
    h.run_steps(2);
    assert!(
        h.state().state.capture_progress().is_some(),
        "a capture runs"
    );
    assert_eq!(h.get_by_label("Auto-capture when stable").rect(), checkbox);
    assert_eq!(h.get_by_label("Cancel").rect(), cancel);
    assert!(!h.get_by_label("Cancel").accesskit_node().is_disabled());
    h.get_by_label("Cancel").click();
    h.run_steps(2);
    assert!(h.state().state.capture_progress().is_none());
    assert_eq!(h.get_by_label("Auto-capture when stable").rect(), checkbox);
}

/// The step list opens at the width its widest row needs: going from the first baseline to the
/// first pose (its height's group opens, with the longest labels) moves nothing on the right.
#[test]
fn the_step_list_keeps_its_width_when_a_height_opens() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(session_with_steps(dir.path(), 0));
    h.run_steps(3);
    assert_eq!(h.state().state.view, View::Protocol);
    let capture = h.get_by_label("Capture").rect();
    let first_pose = format!("  2  {}", Protocol::default_protocol().steps[1].label);
    assert!(
        h.query_by_label(&first_pose).is_none(),
        "the first height is closed at the baseline"
    );
    h.state_mut().push(Command::GotoStep(1));
    h.run_steps(3);
    let row = h.get_by_label(&first_pose).rect();
    let moved = h.get_by_label("Capture").rect();
    // The instruction above it may take another line; sideways it must stay.
    assert_eq!(moved.left(), capture.left(), "{capture:?} → {moved:?}");
    assert!(row.right() < moved.left(), "{row:?} vs {moved:?}");
}

#[test]
fn a_baseline_between_heights_says_to_remove_the_magnet_and_why() {
    let dir = tempfile::tempdir().unwrap();
    let protocol = Protocol::default_protocol();
    // The opening baseline and the first height's poses captured: next is the baseline
    // before height 2.
    let between = 1 + 33;
    assert_eq!(
        protocol.steps[between].kind,
        magcal_core::protocol::StepKind::Baseline
    );
    let mut h = harness(session_with_steps(dir.path(), between));
    h.run_steps(3);
    assert_eq!(h.state().state.view, View::Protocol);
    assert_eq!(
        h.state().state.session.as_ref().map(|a| a.current_step),
        Some(between)
    );
    let steps = protocol.steps.len();
    h.get_by_label(&format!("Step {} of {steps}", between + 1));
    h.get_by_label("Remove the magnet — baseline");
    let instruction =
        "Take the magnet away from the array before moving on to height 2 (y = 180 mm).";
    // And why this baseline is there: the protocol's reason, said in full.
    let reason = protocol.steps[between]
        .baseline_reason
        .expect("a baseline knows why it is there");
    assert!(reason.explanation().contains("warm up"));
    h.get_by_label(&format!("{instruction} {}", reason.explanation()));
    let entry = format!("{:>3}  Baseline before height 2 (drift)", between + 1);

    // Nothing overlaps, and nothing leaves the window, in the sizes the workbench is used at.
    for size in [[1280.0, 800.0], [1024.0, 700.0]] {
        h.set_size(egui::vec2(size[0], size[1]));
        h.run_steps(4);
        let parts = [
            ("step list entry", h.get_by_label(&entry).rect()),
            (
                "headline",
                h.get_by_label("Remove the magnet — baseline").rect(),
            ),
            (
                "label",
                h.get_by_label("Baseline before height 2 (drift)").rect(),
            ),
            ("instruction", h.get_by_label_contains(instruction).rect()),
            ("capture", h.get_by_label("Capture").rect()),
            ("skip", h.get_by_label("Skip ▶").rect()),
            (
                "auto-capture",
                h.get_by_label("Auto-capture when stable").rect(),
            ),
            ("top view", h.get_by_label("Top view (from above)").rect()),
        ];
        assert_eq!(overlaps(&parts), Vec::<String>::new(), "{size:?}");
        for (name, rect) in parts {
            assert!(
                rect.left() >= 0.0 && rect.right() <= size[0] && rect.bottom() <= size[1],
                "{size:?}: {name} {rect:?} leaves the window"
            );
        }
        // The instruction wraps in the step's panel instead of running under the list.
        let list_right = h.get_by_label(&entry).rect().right();
        assert!(
            h.get_by_label_contains(instruction).rect().left() > list_right,
            "{size:?}"
        );
    }

    // Captured like any other step, it shows so in the step list and on the screen.
    let tx = attach_scripted_source(&mut h);
    for seq in 0..10 {
        send(&tx, seq);
    }
    h.run_steps(2);
    h.get_by_label("Baseline (1/4)");
    h.state_mut().push(Command::StartCapture);
    h.run_steps(1);
    for seq in 10..1010 {
        send(&tx, seq);
    }
    h.run_steps(3);
    let active = h.state().state.session.as_ref().unwrap();
    assert_eq!(
        StepDisplay::of(active, between),
        StepDisplay::Captured,
        "{:?}",
        h.state().state.messages.log
    );
    assert_eq!(active.current_step, between + 1, "on to height 2");
    h.get_by_label("Baseline (2/4)");
    h.get_by_label(&entry);
    h.state_mut().push(Command::GotoStep(between));
    h.run_steps(2);
    h.get_by_label("● captured");
    h.get_by_label("Capture again");
}

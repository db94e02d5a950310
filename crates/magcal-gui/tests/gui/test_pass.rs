//! A session on the built-in protocol with a held-out test pass: chosen on the start screen,
//! its 33 test poses are listed as their own group and captured as `test` rows.

use std::time::Duration;

use super::support::{harness, persisted_in, step_until};
use egui_kittest::kittest::Queryable;
use magcal_core::protocol::{BUILTIN_PROTOCOLS, StepKind};
use magcal_core::session::Session;
use magcal_gui::command::Command;

#[test]
fn test_pass_protocol_from_the_start_screen_captures_test_rows() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    // The combo box shows the selected protocol as its value.
    h.get_by_value(BUILTIN_PROTOCOLS[0].1).click();
    h.run_steps(2);
    h.get_by_label(BUILTIN_PROTOCOLS[1].1).click();
    h.run_steps(2);
    assert_eq!(
        h.state().state.persisted.new_session.protocol_path,
        BUILTIN_PROTOCOLS[1].0
    );
    h.get_by_label("Create session").click();
    h.run_steps(3);
    let (steps, first_test, session_dir) = {
        let active = h.state().state.session.as_ref().expect("a session is open");
        let steps = &active.session.protocol.steps;
        let first_test = steps
            .iter()
            .position(|s| s.kind == StepKind::Test)
            .expect("test steps");
        (steps.len(), first_test, active.session.dir().to_path_buf())
    };
    // 99 + 33 poses; baselines at the start, at the end and at each of the five changes of
    // height (two in the calibration poses, three in the test pass).
    assert_eq!(steps, 99 + 33 + 2 + 5);
    h.get_by_label("Test poses (0/33)");

    // Capture the first three test poses (Space), as the operator would after the 99 poses.
    h.state_mut().push(Command::GotoStep(first_test));
    h.run_steps(2);
    for k in 0..3 {
        h.key_press(egui::Key::Space);
        assert!(
            step_until(&mut h, Duration::from_secs(20), |wb| wb
                .state
                .session
                .as_ref()
                .is_some_and(|a| a.captured_count() == k + 1)),
            "test capture {k}: {:?}",
            h.state().state.messages.log
        );
    }
    h.run_steps(2);
    h.get_by_label("Test poses (3/33)");

    let reopened = Session::open(&session_dir).unwrap();
    let captures = reopened.effective_captures();
    let protocol = &reopened.protocol;
    assert_eq!(captures.captures.len(), 3);
    for (capture, step) in captures
        .captures
        .iter()
        .zip(&protocol.steps[first_test..first_test + 3])
    {
        assert_eq!(capture.kind, StepKind::Test);
        assert_eq!(
            capture.pose, step.pose,
            "the row holds the nominal test pose"
        );
    }
}

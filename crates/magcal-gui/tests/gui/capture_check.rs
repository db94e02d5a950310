//! SPEC §5.1: a capture is checked against the step it is filed under. With the virtual
//! magnet somewhere else than the step's pose, auto-capture waits and the panel says where the
//! magnet looks to be; "Capture anyway" files it and the session notes it.

use std::time::Duration;

use super::support::{harness, persisted_in, step_until};
use egui_kittest::kittest::Queryable;
use magcal_core::acquisition::source::SourceRequest;
use magcal_core::physics::MagnetPose;
use magcal_gui::command::Command;
use magcal_gui::settings::View;

fn captured(wb: &magcal_gui::app::Workbench) -> usize {
    wb.state.session.as_ref().map_or(0, |a| a.captured_count())
}

fn waiting_message(wb: &magcal_gui::app::Workbench) -> Option<String> {
    let active = wb.state.session.as_ref()?;
    active
        .capture_check
        .blocking(active.current_step)
        .map(str::to_string)
}

#[test]
fn auto_capture_waits_on_a_misplaced_magnet_and_capture_anyway_files_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    h.get_by_label("Create session").click();
    h.run_steps(3);
    assert_eq!(h.state().state.view, View::Protocol);
    assert!(
        h.state().state.source.is_some(),
        "the simulator is connected"
    );

    // The first baseline, by hand (the magnet is away).
    h.state_mut().push(Command::StartCapture);
    assert!(
        step_until(&mut h, Duration::from_secs(20), |wb| captured(wb) == 1),
        "{:?}",
        h.state().state.messages.log
    );
    let (step, step_pose, far) = {
        let active = h.state().state.session.as_ref().unwrap();
        let step = active.current_step;
        let pose = active.session.protocol.steps[step]
            .pose
            .expect("a pose step");
        // The protocol's pose farthest from this step's: clearly another place.
        let far: MagnetPose = active
            .session
            .protocol
            .steps
            .iter()
            .filter_map(|s| s.pose)
            .max_by(|a, b| {
                let d = |p: &MagnetPose| (p.position_m - pose.position_m).norm();
                d(a).total_cmp(&d(b))
            })
            .unwrap();
        (step, pose, far)
    };
    assert!((far.position_m - step_pose.position_m).norm() > 0.1);
    // The operator puts the magnet somewhere else, and turns auto-capture on.
    h.state()
        .state
        .source
        .as_ref()
        .unwrap()
        .request(SourceRequest::PlaceMagnet(Some(far)));
    h.state_mut().push(Command::SetAutoCapture(true));
    assert!(
        step_until(&mut h, Duration::from_secs(20), |wb| waiting_message(wb)
            .is_some()),
        "the check never held the capture: {:?}",
        h.state().state.messages.log
    );
    // It waits: two more seconds of still frames and nothing filed.
    assert!(!step_until(&mut h, Duration::from_secs(2), |wb| captured(
        wb
    ) > 1));
    let message = waiting_message(h.state()).unwrap();
    assert!(
        message.starts_with("this looks like the magnet at (")
            && message.contains(&format!("not at step {}", step + 1)),
        "{message}"
    );
    h.get_by_label_contains("Auto-capture waits: this looks like the magnet at (");
    assert!(
        h.state()
            .state
            .messages
            .log
            .iter()
            .any(|e| e.message.contains("auto-capture waits at step")),
        "{:?}",
        h.state().state.messages.log
    );

    // Capture anyway files it under the step, and the session says it was against the check.
    h.get_by_label("Capture anyway").click();
    assert!(
        step_until(&mut h, Duration::from_secs(20), |wb| captured(wb) == 2),
        "{:?}",
        h.state().state.messages.log
    );
    let active = h.state().state.session.as_ref().unwrap();
    assert!(matches!(
        active.step_states[step],
        magcal_core::session::StepState::Captured { .. }
    ));
    let overrides = active.session.capture_overrides();
    assert_eq!(overrides.len(), 1, "{overrides:?}");
    assert_eq!(overrides[0].step, step);
    assert!(
        overrides[0]
            .message
            .starts_with("this looks like the magnet at ("),
        "{overrides:?}"
    );
    // Reopened by another reader, the note is there.
    let reopened = magcal_core::session::Session::open(active.session.dir()).unwrap();
    assert_eq!(reopened.capture_overrides(), overrides);
}

#[test]
fn a_magnet_at_the_step_is_captured_by_itself_and_the_panel_says_how_far_it_is() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    h.get_by_label("Create session").click();
    h.run_steps(3);
    h.state_mut().push(Command::SetAutoCapture(true));
    // Baseline, then the first poses where the simulator puts the magnet (the step's pose):
    // the check says how far the located magnet is, and auto-capture goes on.
    let mut said = None;
    assert!(
        step_until(&mut h, Duration::from_secs(30), |wb| {
            if let Some(active) = &wb.state.session
                && let Some(c) = active.capture_check.for_step(active.current_step)
                && let magcal_core::capture_check::Verdict::Matches(m) = &c.result.verdict
                && c.result.located.is_some()
            {
                said = Some(m.clone());
            }
            captured(wb) >= 3
        }),
        "{:?}",
        h.state().state.messages.log
    );
    let said = said.expect("a pose step was checked");
    assert!(
        said.starts_with("the magnet is ") && said.contains(" mm and "),
        "{said}"
    );
    let active = h.state().state.session.as_ref().unwrap();
    assert!(active.session.capture_overrides().is_empty());
    assert!(
        !h.state()
            .state
            .messages
            .log
            .iter()
            .any(|e| e.message.contains("auto-capture waits")),
        "{:?}",
        h.state().state.messages.log
    );
}

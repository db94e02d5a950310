//! One writer at a time (SPEC §13): a window holds its session's lock while it has the session open; a
//! second window on the same session opens it read-only, says who holds it, and refuses what
//! would write into the session until it is reopened after the first has closed it.

use super::support::{harness, logged, persisted_in};
use egui_kittest::kittest::{NodeT, Queryable};
use magcal_core::exclusions::ExclusionTarget;
use magcal_core::session::{EXCLUSIONS_FILE, JOURNAL_FILE};
use magcal_gui::command::Command;
use magcal_gui::settings::View;
use magcal_gui::ui_command::UiCommand;

fn exclude_sensor_7() -> Command {
    Command::Exclude {
        target: ExclusionTarget::Sensor { id: 7 },
        reason: "cracked solder joint".into(),
    }
}

#[test]
fn a_second_window_on_a_held_session_is_read_only_and_names_the_holder() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = super::support::session_with_captures(&tmp.path().join("held"), 5);

    let mut first = harness(persisted_in(tmp.path()));
    let mut second = harness(persisted_in(tmp.path()));
    for h in [&mut first, &mut second] {
        h.run_steps(2);
        let ctx = h.ctx.clone();
        h.state_mut().apply(&ctx, Command::OpenSession(dir.clone()));
        h.run_steps(3);
    }
    let read_only = |h: &egui_kittest::Harness<'_, magcal_gui::app::Workbench>| {
        h.state()
            .state
            .session
            .as_ref()
            .and_then(|a| a.read_only.clone())
    };
    assert_eq!(
        read_only(&first),
        None,
        "the first window holds the session"
    );
    assert!(first.query_by_label_contains("Read-only").is_none());
    let why = read_only(&second).expect("the second window is read-only");
    let holder = format!("held by magcal gui, pid {}", std::process::id());
    assert!(why.contains(&holder), "{why}");
    second.get_by_label_contains(&format!("Read-only: this session is {holder}"));

    // Its buttons for what would write are off and say why (the table asks the app's rule).
    for command in [
        UiCommand::Capture,
        UiCommand::SkipStep,
        UiCommand::StartFit,
        UiCommand::RepairSession,
        UiCommand::ClearExclusions,
    ] {
        let off = command.availability(&second.state().state);
        assert!(
            off.as_ref().is_err_and(|why| why.contains(&format!(
                "is off: this window has the session read-only ({holder}"
            ))),
            "{command:?}: {off:?}"
        );
    }
    // What does not write is not.
    assert_eq!(
        UiCommand::PreviousStep.availability(&second.state().state),
        Ok(())
    );
    second.state_mut().push(Command::Navigate(View::Fit));
    second.run_steps(3);
    let run_fit = UiCommand::StartFit.text(&second.state().state);
    assert!(second.get_by_label(&run_fit).accesskit_node().is_disabled());
    first.state_mut().push(Command::Navigate(View::Fit));
    first.run_steps(3);
    assert!(!first.get_by_label(&run_fit).accesskit_node().is_disabled());

    // What would write into the session is refused there, with the reason.
    let journal = std::fs::read(dir.join(JOURNAL_FILE)).unwrap();
    let ctx = second.ctx.clone();
    for command in [
        Command::StartCapture,
        Command::SkipStep,
        exclude_sensor_7(),
        Command::StartFit,
        Command::ActivateFit(1),
        Command::RepairSession,
    ] {
        second.state_mut().apply(&ctx, command);
    }
    second.run_steps(2);
    for what in [
        "capturing",
        "recording a skip",
        "changing the exclusions",
        "fitting",
        "choosing the active fit",
        "repairing the session",
    ] {
        assert!(
            logged(
                second.state(),
                &format!("{what} is off: this window has the session read-only ({holder}")
            ),
            "{what}"
        );
    }
    assert!(
        !dir.join(EXCLUSIONS_FILE).exists(),
        "the exclusion was saved"
    );
    assert_eq!(std::fs::read(dir.join(JOURNAL_FILE)).unwrap(), journal);
    assert!(
        second
            .state()
            .state
            .session
            .as_ref()
            .is_some_and(|a| a.tasks.fit.is_none()),
        "a fit started"
    );

    // The first window writes as usual.
    let ctx = first.ctx.clone();
    first.state_mut().apply(&ctx, exclude_sensor_7());
    first.run_steps(2);
    assert!(dir.join(EXCLUSIONS_FILE).is_file());

    // Once the first has closed it, Reopen makes the second one the writer.
    first.state_mut().apply(&ctx, Command::CloseSession);
    first.run_steps(2);
    second.get_by_label("Reopen").click();
    second.run_steps(3);
    assert_eq!(read_only(&second), None);
    assert!(second.query_by_label_contains("Read-only").is_none());
    let ctx = second.ctx.clone();
    second.state_mut().apply(&ctx, Command::ClearExclusions);
    second.run_steps(2);
    assert!(
        !dir.join(EXCLUSIONS_FILE).exists(),
        "cleared by the new writer"
    );
}

//! The command table draws the buttons: a button says the table's text, its tooltip is the
//! table's with the keys, it is enabled as the table says (and says why not), and a click
//! pushes exactly the command's [`Command`]. The screens draw the table's commands with the
//! table's text, so a relabel in the table reaches every button.

use egui_kittest::Harness;
use egui_kittest::kittest::{NodeT, Queryable};
use magcal_gui::command::{Command, Commands};
use magcal_gui::settings::{Persisted, View};
use magcal_gui::state::AppState;
use magcal_gui::ui_command::UiCommand;
use magcal_gui::views::error_maps::ErrorMapsTab;

use crate::shared::demo::{demo_session, fitted_demo};
use crate::support::harness;

/// One command's button alone, drawn from `state`, pushing into the harness's queue.
fn button_harness(state: AppState, command: UiCommand) -> Harness<'static, (AppState, Commands)> {
    Harness::builder()
        .with_size(egui::vec2(900.0, 300.0))
        .with_context_setup(magcal_gui::setup_context)
        .build_ui_state(
            move |ui, (state, commands): &mut (AppState, Commands)| {
                ui.add_space(20.0);
                command.button(ui, state, commands);
            },
            (state, Commands::default()),
        )
}

fn idle_state() -> AppState {
    AppState::new(Persisted::default())
}

/// Hovers the button labelled `text` and returns whether `tip` is shown.
fn shows_on_hover(h: &mut Harness<'_, (AppState, Commands)>, text: &str, tip: &str) -> bool {
    h.get_by_label(text).hover();
    h.run_steps(6);
    h.query_by_label(tip).is_some()
}

#[test]
fn a_command_button_says_the_tables_text_and_its_keys_on_hover() {
    let state = idle_state();
    let command = UiCommand::SkipStep;
    let (text, tip) = (command.text(&state), command.tooltip(&state));
    assert_eq!(text, "Skip ▶");
    assert!(tip.ends_with("(→ / N)"), "{tip}");
    let mut h = button_harness(state, command);
    h.run_steps(2);
    assert!(!h.get_by_label(&text).accesskit_node().is_disabled());
    assert!(shows_on_hover(&mut h, &text, &tip), "no tooltip {tip:?}");
}

#[test]
fn a_disabled_command_button_says_why_and_a_click_pushes_nothing() {
    // Nothing connected: Capture cannot run.
    let state = idle_state();
    let command = UiCommand::Capture;
    let why = command.availability(&state).unwrap_err();
    assert_eq!(why, "Connect a frame source first (Start screen or Live)");
    let text = command.text(&state);
    let mut h = button_harness(state, command);
    h.run_steps(2);
    assert!(h.get_by_label(&text).accesskit_node().is_disabled());
    h.get_by_label(&text).click();
    h.run_steps(2);
    assert_eq!(h.state_mut().1.take(), Vec::<Command>::new());
    assert!(shows_on_hover(&mut h, &text, &why), "no reason {why:?}");
}

#[test]
fn clicking_a_command_button_pushes_exactly_its_command() {
    let state = idle_state();
    let mut clicked = 0;
    for command in UiCommand::all() {
        if command.availability(&state).is_err() {
            continue;
        }
        let expected: Vec<Command> = command.command(&state).into_iter().collect();
        assert_eq!(expected.len(), 1, "{command:?} does nothing when enabled");
        let text = command.text(&state);
        let mut h = button_harness(idle_state(), command);
        h.run_steps(2);
        h.get_by_label(&text).click();
        h.run_steps(2);
        assert_eq!(h.state_mut().1.take(), expected, "{command:?}");
        clicked += 1;
    }
    // The screens, Help, Log, the theme, New/Open session, Skip and Connect at least.
    assert!(clicked >= View::ALL.len() + 6, "{clicked}");
    let mut h = button_harness(idle_state(), UiCommand::Show(View::Fit));
    h.run_steps(2);
    h.get_by_label("Go to Fit ▶").click();
    h.run_steps(2);
    assert_eq!(h.state_mut().1.take(), [Command::Navigate(View::Fit)]);
}

/// Every command of the table, drawn as a button: the table's text, enabled exactly when the
/// table says, and on hover the table's tooltip (its keys in it) or the reason it is off.
#[test]
fn every_command_of_the_table_draws_with_its_table_text_tooltip_and_state() {
    for command in UiCommand::all() {
        let state = idle_state();
        let text = command.text(&state);
        let available = command.availability(&state);
        let tip = match &available {
            Ok(()) => command.tooltip(&state),
            Err(why) => why.clone(),
        };
        if !command.shortcuts().is_empty() {
            assert!(
                command.tooltip(&state).contains(&command.keys_text()),
                "{command:?}: {}",
                command.tooltip(&state)
            );
        }
        let mut h = button_harness(state, command);
        h.run_steps(2);
        let disabled = h.get_by_label(&text).accesskit_node().is_disabled();
        assert_eq!(disabled, available.is_err(), "{command:?}");
        assert!(shows_on_hover(&mut h, &text, &tip), "{command:?}: {tip:?}");
    }
}

/// On the fitted demo, each screen shows the table's commands with the table's text (the top
/// bar's on every screen): a view that wrote a label of its own would not match.
#[test]
fn the_screens_draw_the_tables_commands_with_the_tables_text() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(demo_session(dir.path(), 10).unwrap());
    fitted_demo(&mut h).unwrap();
    let mut on_screens = Vec::new();
    for view in View::ALL {
        let expected: Vec<UiCommand> = match view {
            View::Start => vec![UiCommand::CloseSession, UiCommand::OpenSession],
            View::Protocol => vec![
                UiCommand::Capture,
                UiCommand::CancelOrDismiss,
                UiCommand::PreviousStep,
                UiCommand::SkipStep,
                UiCommand::RedoStep,
                UiCommand::ToggleAutoCapture,
                // The completion banner's next step: the fit is made, so the error maps.
                UiCommand::Show(View::ErrorMaps),
            ],
            View::Live => vec![UiCommand::Connect],
            View::Fit => vec![UiCommand::StartFit],
            View::ErrorMaps => vec![UiCommand::Evaluate],
            View::Track => vec![
                UiCommand::TrackWithCalibration,
                UiCommand::LoadBundle,
                UiCommand::Connect,
            ],
            View::Export => vec![
                UiCommand::SaveBundle,
                UiCommand::SaveBundleInSession,
                UiCommand::WriteReport,
                UiCommand::WriteReportInSession,
            ],
            View::Health => vec![UiCommand::RunHealthCheck],
        };
        h.state_mut().push(Command::Navigate(view));
        h.run_steps(4);
        let state = &h.state().state;
        let mut top_bar: Vec<(UiCommand, String)> = View::ALL
            .map(|v| (UiCommand::Show(v), UiCommand::Show(v).tab_text(state)))
            .into();
        for command in [
            UiCommand::ToggleHelp,
            UiCommand::ToggleLog,
            UiCommand::ToggleDarkMode,
        ] {
            top_bar.push((command, command.tab_text(state)));
        }
        let texts: Vec<(UiCommand, String)> = expected
            .iter()
            .map(|&c| (c, c.text(state)))
            .chain(top_bar)
            .collect();
        for (command, text) in texts {
            assert!(
                h.query_all_by_label(&text).next().is_some(),
                "{view:?} does not show {command:?} as {text:?}"
            );
        }
        on_screens.extend(expected);
    }
    h.state_mut().views.error_maps.tab = ErrorMapsTab::CrossValidation;
    h.state_mut().push(Command::Navigate(View::ErrorMaps));
    h.run_steps(4);
    let text = UiCommand::RunCrossValidation.text(&h.state().state);
    assert!(h.query_all_by_label(&text).next().is_some(), "{text:?}");
    assert!(on_screens.len() >= 18, "{on_screens:?}");
}

/// The status bar's session name has the session's commands as menu entries: each says its
/// Help label with its keys, and choosing one does it (here: closes the session).
#[test]
fn the_session_menu_draws_the_tables_entries_and_runs_the_chosen_one() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(demo_session(dir.path(), 10).unwrap());
    h.run_steps(3);
    assert!(h.state().state.session.is_some());
    h.get_by_label_contains("Session demo-session")
        .click_secondary();
    h.run_steps(3);
    for command in [
        UiCommand::NewSession,
        UiCommand::OpenSession,
        UiCommand::CloseSession,
    ] {
        let label = command.label();
        let entry = h.get_by_label_contains(&label);
        // The entry reads its label, then its keys.
        let read = entry.accesskit_node().label().unwrap_or_default();
        let expected = format!("{label} {}", command.keys_text());
        assert_eq!(read.trim_end(), expected.trim_end(), "{command:?}");
    }
    h.get_by_label_contains(&UiCommand::CloseSession.label())
        .click();
    h.run_steps(3);
    assert!(h.state().state.session.is_none());
    // The menu closed with the choice.
    assert!(
        h.query_by_label_contains(&UiCommand::OpenSession.label())
            .is_none()
    );
}

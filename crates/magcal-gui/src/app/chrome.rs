//! The frame around the views: top bar (screens, help, log, theme), banner, status bar
//! (session, source, running tasks, capture), log panel and help panel.

use std::time::Instant;

use egui::{RichText, Ui};

use crate::command::{Command, Commands};
use crate::settings::View;
use crate::state::{AppState, Severity};
use crate::ui_command::UiCommand;
use crate::views::{self, ScreenContext};
use crate::widgets::colors;

/// The frame around the current view, and the view.
pub(super) fn draw(ui: &mut Ui, cx: &mut ScreenContext<'_>) {
    let state = cx.state;
    egui::Panel::top("top-bar").show(ui, |ui| top_bar(ui, state, cx.commands));
    if let Some(banner) = &state.messages.banner {
        egui::Panel::top("banner")
            .frame(
                egui::Frame::new()
                    .fill(banner_fill(banner.severity))
                    .inner_margin(6.0),
            )
            .show(ui, |ui| {
                // Dismiss at the right, the message wrapped in what is left: on one line a
                // long message ran past a 1024-point window and took the button with it.
                ui.with_layout(egui::Layout::right_to_left(egui::Align::Min), |ui| {
                    UiCommand::DismissBanner.button(ui, state, cx.commands);
                    ui.with_layout(egui::Layout::top_down(egui::Align::Min), |ui| {
                        ui.add(
                            egui::Label::new(
                                RichText::new(&banner.message)
                                    .color(egui::Color32::WHITE)
                                    .strong(),
                            )
                            .wrap(),
                        );
                    });
                });
            });
    }
    if let Some(active) = &state.session
        && let Some(why) = &active.read_only
    {
        egui::Panel::top("read-only")
            .frame(
                egui::Frame::new()
                    .fill(banner_fill(Severity::Warning))
                    .inner_margin(6.0),
            )
            .show(ui, |ui| read_only_strip(ui, why, state, cx.commands));
    }
    if let Some(active) = &state.session
        && active.session.needs_repair()
    {
        egui::Panel::top("repair")
            .frame(
                egui::Frame::new()
                    .fill(banner_fill(Severity::Warning))
                    .inner_margin(6.0),
            )
            .show(ui, |ui| {
                repair_strip(ui, &active.session, state, cx.commands)
            });
    }
    if let Some(unsaved) = state.session.as_ref().and_then(|a| a.unsaved.as_ref()) {
        egui::Panel::top("unsaved-capture")
            .frame(
                egui::Frame::new()
                    .fill(banner_fill(Severity::Error))
                    .inner_margin(6.0),
            )
            .show(ui, |ui| unsaved_strip(ui, unsaved, state, cx.commands));
    }
    if let Some(purpose) = state.path_prompt {
        egui::Panel::top("path-prompt")
            .frame(
                egui::Frame::new()
                    .fill(banner_fill(Severity::Warning))
                    .inner_margin(6.0),
            )
            .show(ui, |ui| {
                path_prompt(ui, purpose, &mut cx.views.typed_path, cx.commands)
            });
    }
    egui::Panel::bottom("status-bar").show(ui, |ui| status_bar(ui, state, cx.commands));
    if state.persisted.settings.show_log {
        egui::Panel::bottom("log-panel")
            .resizable(true)
            .default_size(140.0)
            .show(ui, |ui| log_panel(ui, state));
    }
    if state.persisted.settings.show_help {
        egui::Panel::right("help-panel")
            .resizable(true)
            .default_size(340.0)
            .show(ui, |ui| {
                egui::ScrollArea::vertical().show(ui, views::help::show);
            });
    }
    egui::CentralPanel::default().show(ui, |ui| views::show(state.view, ui, cx));
}

/// Says that this window has the session read-only and who holds it (another window, for as
/// long as it has the session open): nothing here writes into the session until it is
/// reopened once the other has closed it.
fn read_only_strip(ui: &mut Ui, why: &str, state: &AppState, commands: &mut Commands) {
    ui.horizontal_wrapped(|ui| {
        ui.label(
            RichText::new(format!(
                "Read-only: this session is {why}. This window shows it but writes nothing into \
                 it: capturing, skips, repairs, exclusion edits, fitting and choosing the active \
                 fit are off."
            ))
            .color(egui::Color32::WHITE)
            .strong(),
        );
        UiCommand::ReopenSession.button(ui, state, commands);
    });
}

/// Asks the operator to repair a session whose captures or journal end in a torn line (a
/// crash mid-write) or hold a damaged line: opening never writes, so the file stays as it is
/// until they say so, and capturing waits for it. A window with the session read-only cannot
/// repair it.
fn repair_strip(
    ui: &mut Ui,
    session: &magcal_core::session::Session,
    state: &AppState,
    commands: &mut Commands,
) {
    let name = |path: &std::path::Path| {
        path.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    ui.horizontal_wrapped(|ui| {
        let torn: Vec<String> = session
            .torn
            .iter()
            .map(|t| format!("{} line {} ({} bytes)", name(&t.path), t.line, t.bytes))
            .collect();
        let damaged: Vec<String> = session
            .damaged
            .iter()
            .map(|d| format!("{} line {} ({} bytes)", name(&d.path), d.line, d.bytes))
            .collect();
        let mut text = Vec::new();
        if !torn.is_empty() {
            text.push(format!(
                "This session ends in an incomplete line, probably from a crash mid-write: {}.",
                torn.join(", ")
            ));
        }
        if !damaged.is_empty() {
            text.push(format!(
                "This session has damaged lines that do not parse: {}.",
                damaged.join(", ")
            ));
        }
        if torn.is_empty() && damaged.is_empty() {
            text.push("A repair of this session was cut short.".into());
        }
        ui.label(
            RichText::new(format!(
                "{} It is left out; capturing waits until the session is repaired.",
                text.join(" ")
            ))
            .color(egui::Color32::WHITE)
            .strong(),
        );
        UiCommand::RepairSession.button(ui, state, commands);
    });
}

/// A capture whose save failed (a full disk) is kept in memory: say so, and offer to save it
/// again once there is room (the next capture does too).
fn unsaved_strip(
    ui: &mut Ui,
    unsaved: &crate::state::UnsavedCapture,
    state: &AppState,
    commands: &mut Commands,
) {
    ui.horizontal_wrapped(|ui| {
        ui.label(
            RichText::new(&unsaved.reason)
                .color(egui::Color32::WHITE)
                .strong(),
        );
        UiCommand::RetrySave.button(ui, state, commands);
    });
}

/// Where no file dialog can open (no desktop portal, GTK or zenity), the path is typed here
/// and goes where the dialog's answer would have gone.
fn path_prompt(
    ui: &mut Ui,
    purpose: crate::dialog::DialogPurpose,
    text: &mut String,
    commands: &mut Commands,
) {
    ui.horizontal_wrapped(|ui| {
        ui.label(
            RichText::new(format!("No file dialog could open. {}:", purpose.title()))
                .color(egui::Color32::WHITE)
                .strong(),
        );
        let edit = ui.add(
            egui::TextEdit::singleline(text)
                .hint_text("a path, absolute or from the folder magcal runs in; Enter")
                .desired_width(360.0),
        );
        let entered = edit.lost_focus() && ui.input(|i| i.key_pressed(egui::Key::Enter));
        let path = text.trim();
        if (ui
            .add_enabled(!path.is_empty(), egui::Button::new("Use this path"))
            .clicked()
            || entered)
            && !path.is_empty()
        {
            commands.push(Command::DialogAnswered(
                crate::dialog::DialogAnswer::chosen(purpose, path.into()),
            ));
        }
        if ui.button("Cancel").clicked() {
            commands.push(Command::DismissPathPrompt);
        }
    });
}

fn banner_fill(severity: Severity) -> egui::Color32 {
    match severity {
        Severity::Info => colors::ACCENT,
        Severity::Warning => colors::WARN.gamma_multiply(0.9),
        Severity::Error => colors::FAIL,
    }
}

fn top_bar(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    ui.horizontal(|ui| {
        ui.label(
            RichText::new("magcal")
                .size(18.0)
                .strong()
                .color(colors::ACCENT),
        );
        ui.separator();
        for view in View::ALL {
            UiCommand::Show(view)
                .styled()
                .tab()
                .text_size(15.0)
                .show(ui, state, commands);
        }
        ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
            UiCommand::ToggleHelp
                .styled()
                .tab()
                .show(ui, state, commands);
            UiCommand::ToggleLog
                .styled()
                .tab()
                .show(ui, state, commands);
            UiCommand::ToggleDarkMode.button(ui, state, commands);
        });
    });
}

fn status_bar(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    ui.horizontal(|ui| {
        match &state.session {
            Some(active) => {
                let read_only = if active.read_only.is_some() {
                    " (read-only)"
                } else {
                    ""
                };
                let text = if active.session.protocol_problem().is_some() {
                    // The count would be the short protocol's (the Protocol screen says why).
                    format!(
                        "Session {}{read_only} — the journal does not match protocol.toml",
                        active.session.meta.name
                    )
                } else {
                    format!(
                        "Session {}{read_only} — {} / {} steps captured",
                        active.session.meta.name,
                        active.captured_count(),
                        active.step_count()
                    )
                };
                session_label(ui, text.into(), state, commands).on_hover_text(format!(
                    "{}\nRight-click: new, open or close a session",
                    active.session.dir().display()
                ));
            }
            None => {
                session_label(
                    ui,
                    RichText::new("No session").color(colors::MUTED),
                    state,
                    commands,
                );
            }
        }
        ui.separator();
        match &state.source {
            Some(acq) => {
                let link = acq.link_state(Instant::now());
                crate::widgets::status_chip(
                    ui,
                    views::live::link_color(&link),
                    format!(
                        "{} — {} — {:.0} frames/s",
                        acq.choice.kind_name(),
                        views::live::link_text(&link),
                        acq.status.stats.frame_rate_hz
                    ),
                );
                if !acq.live.saturated_channels.is_empty() {
                    ui.label(
                        RichText::new(format!("▲ {} saturated", acq.live.saturated_channels.len()))
                            .color(colors::WARN),
                    );
                }
            }
            None => {
                ui.label(RichText::new("No source").color(colors::MUTED));
            }
        }
        if let Some(running) = state
            .session
            .as_ref()
            .map(|a| [a.tasks.running(), a.freehand.running()].concat())
            .filter(|r| !r.is_empty())
        {
            ui.separator();
            crate::repaint::busy_indicator(ui);
            ui.label(RichText::new(format!("running: {}", running.join(", "))).color(colors::MUTED))
                .on_hover_text("Background tasks of this session (each can be cancelled or is dropped with the session)");
        }
        if let Some(p) = state.capture_progress() {
            ui.separator();
            ui.add(
                egui::ProgressBar::new(p.fraction())
                    .desired_width(160.0)
                    .text(format!("capturing {}/{}", p.frames_done, p.frames_needed)),
            );
        }
        ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
            let errors = state
                .messages
                .log
                .iter()
                .filter(|e| e.severity == Severity::Error)
                .count();
            let text = format!(
                "{}, {}",
                count_of(state.messages.log.len(), "message"),
                count_of(errors, "error")
            );
            if ui
                .add(egui::Label::new(text).sense(egui::Sense::click()))
                .on_hover_text(format!("Show the log ({})", UiCommand::ToggleLog.keys_text()))
                .clicked()
            {
                commands.push(Command::ToggleLog);
            }
        });
    });
}

/// The status bar's session name, whose context menu holds the session's commands.
fn session_label(
    ui: &mut Ui,
    text: RichText,
    state: &AppState,
    commands: &mut Commands,
) -> egui::Response {
    // Clicks sensed over the label, not by it: a clickable label is drawn in the colour of a
    // button's text, and the status bar would change.
    let label = ui.label(text);
    let response = ui.interact(label.rect, label.id.with("menu"), egui::Sense::click());
    response.context_menu(|ui| {
        for command in [
            UiCommand::NewSession,
            UiCommand::OpenSession,
            UiCommand::CloseSession,
        ] {
            command.styled().menu_entry().show(ui, state, commands);
        }
    });
    response
}

/// "1 error", "2 errors", "0 errors".
pub(super) fn count_of(n: usize, noun: &str) -> String {
    if n == 1 {
        format!("1 {noun}")
    } else {
        format!("{n} {noun}s")
    }
}

fn log_panel(ui: &mut Ui, state: &AppState) {
    egui::ScrollArea::vertical()
        .stick_to_bottom(true)
        .auto_shrink([false, false])
        .show(ui, |ui| {
            for entry in &state.messages.log {
                let color = match entry.severity {
                    Severity::Info => ui.visuals().text_color(),
                    Severity::Warning => colors::WARN,
                    Severity::Error => colors::FAIL,
                };
                ui.label(
                    RichText::new(format!(
                        "{}  {}",
                        entry.at.format("%H:%M:%S"),
                        entry.message
                    ))
                    .monospace()
                    .color(color),
                );
            }
        });
}

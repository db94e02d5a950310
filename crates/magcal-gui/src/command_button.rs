//! A command of the table ([`crate::ui_command::UiCommand`]) drawn as a button, tab, checkbox
//! or menu entry: the widget's look is the caller's; its text, tooltip and keys, whether it is
//! enabled (and why not) and the [`crate::command::Command`] it pushes are the table's.

use egui::{Response, RichText, Ui};

use crate::command::{Command, Commands};
use crate::state::AppState;
use crate::ui_command::UiCommand;

impl UiCommand {
    /// The command as a plain button: see [`CommandButton`].
    pub fn button(self, ui: &mut Ui, state: &AppState, commands: &mut Commands) -> Response {
        CommandButton::new(self).show(ui, state, commands)
    }

    /// The command as a button the caller sizes or styles (the text stays the table's).
    pub fn styled(self) -> CommandButton {
        CommandButton::new(self)
    }
}

/// How a command's button looks; what it says, its tooltip and keys, whether it is enabled
/// and what it pushes are the table's.
#[derive(Debug, Clone, Copy)]
pub enum Look {
    Button,
    /// A tab of the top bar: selected while on (the screen shown, a panel open).
    Tab,
    /// A checkbox (for a toggle).
    Checkbox,
    /// A menu entry: what the command does (its Help label), its keys at the right.
    MenuEntry,
}

/// A command drawn as a button, checkbox or menu entry.
#[derive(Debug, Clone, Copy)]
pub struct CommandButton {
    command: UiCommand,
    look: Look,
    text_size: Option<f32>,
    strong: bool,
    min_size: egui::Vec2,
}

impl CommandButton {
    pub fn new(command: UiCommand) -> Self {
        Self {
            command,
            look: Look::Button,
            text_size: None,
            strong: false,
            min_size: egui::Vec2::ZERO,
        }
    }

    pub fn tab(mut self) -> Self {
        self.look = Look::Tab;
        self
    }

    pub fn checkbox(mut self) -> Self {
        self.look = Look::Checkbox;
        self
    }

    pub fn menu_entry(mut self) -> Self {
        self.look = Look::MenuEntry;
        self
    }

    pub fn text_size(mut self, size: f32) -> Self {
        self.text_size = Some(size);
        self
    }

    pub fn strong(mut self) -> Self {
        self.strong = true;
        self
    }

    pub fn min_size(mut self, size: egui::Vec2) -> Self {
        self.min_size = size;
        self
    }

    /// Draws it and pushes the command's [`Command`] when clicked (only while enabled: a
    /// disabled widget reports no click).
    pub fn show(self, ui: &mut Ui, state: &AppState, commands: &mut Commands) -> Response {
        let command = self.command;
        let mut text = RichText::new(match self.look {
            Look::Tab => command.tab_text(state),
            Look::MenuEntry => command.label(),
            Look::Button | Look::Checkbox => command.text(state),
        });
        if let Some(size) = self.text_size {
            text = text.size(size);
        }
        if self.strong {
            text = text.strong();
        }
        let available = command.availability(state);
        let enabled = available.is_ok();
        let selected = command.selected(state);
        let response = match self.look {
            Look::Checkbox => {
                let mut on = selected.unwrap_or(false);
                ui.add_enabled(enabled, egui::Checkbox::new(&mut on, text))
            }
            Look::Button => {
                ui.add_enabled(enabled, egui::Button::new(text).min_size(self.min_size))
            }
            Look::Tab => ui.add_enabled(
                enabled,
                egui::Button::selectable(selected.unwrap_or(false), text).min_size(self.min_size),
            ),
            Look::MenuEntry => ui.add_enabled(
                enabled,
                egui::Button::new(text)
                    .shortcut_text(command.keys_text())
                    .min_size(self.min_size),
            ),
        };
        let response = response.on_hover_text(command.tooltip(state));
        let response = match available {
            Err(why) => response.on_disabled_hover_text(why),
            Ok(()) => response,
        };
        if response.clicked()
            && let Some(c) = command.command(state)
        {
            commands.push(c);
        }
        response
    }
}

/// A button for a command outside the table (one with arguments, such as an exclusion): off,
/// saying why on hover, where this window may not run it ([`Command::refusal_in`]: a session
/// it has read-only, `read_only` saying who holds it). The caller pushes the command on a
/// click (a disabled button reports none).
pub fn refusable_button(
    ui: &mut Ui,
    text: impl Into<egui::WidgetText>,
    command: &Command,
    read_only: Option<&str>,
) -> Response {
    let refusal = command.refusal_in(read_only);
    let response = ui.add_enabled(refusal.is_none(), egui::Button::new(text));
    match refusal {
        Some(why) => response.on_disabled_hover_text(why),
        None => response,
    }
}

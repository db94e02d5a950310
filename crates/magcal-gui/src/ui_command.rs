//! Commands the operator gives with a key or a button, each owning its shortcut, label and
//! tooltip (after rerun's `re_ui/src/command/ui_command.rs`). The one table
//! [`UiCommand::all`] feeds the key handling (`app/mod.rs`), the Help panel and the top bar's
//! tooltips, so they cannot disagree.

use egui::{Key, KeyboardShortcut, Modifiers};

use crate::settings::View;

/// Where a shortcut works.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// Anywhere, even while a text field has focus.
    Global,
    /// Anywhere, unless a text field has focus.
    NoTextFocus,
    /// On the protocol screen with a session open, unless a text field has focus.
    Protocol,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UiCommand {
    ToggleHelp,
    ToggleLog,
    NewSession,
    OpenSession,
    Show(View),
    /// Cancel a running capture; otherwise dismiss the banner.
    CancelOrDismiss,
    Capture,
    SkipStep,
    PreviousStep,
    RedoStep,
    ToggleAutoCapture,
}

const fn ctrl(key: Key) -> KeyboardShortcut {
    KeyboardShortcut::new(Modifiers::COMMAND, key)
}

const fn plain(key: Key) -> KeyboardShortcut {
    KeyboardShortcut::new(Modifiers::NONE, key)
}

/// Ctrl + the screen's position in the top bar (Ctrl+1 … Ctrl+8).
const SCREEN_KEYS: [Key; View::ALL.len()] = [
    Key::Num1,
    Key::Num2,
    Key::Num3,
    Key::Num4,
    Key::Num5,
    Key::Num6,
    Key::Num7,
    Key::Num8,
];

impl UiCommand {
    /// Every command, in the order Help lists them.
    pub fn all() -> Vec<UiCommand> {
        let mut all = vec![UiCommand::ToggleHelp];
        all.extend(View::ALL.map(UiCommand::Show));
        all.extend([
            UiCommand::NewSession,
            UiCommand::OpenSession,
            UiCommand::ToggleLog,
            UiCommand::Capture,
            UiCommand::CancelOrDismiss,
            UiCommand::SkipStep,
            UiCommand::PreviousStep,
            UiCommand::RedoStep,
            UiCommand::ToggleAutoCapture,
        ]);
        all
    }

    /// The keys, main one first.
    pub fn shortcuts(self) -> Vec<KeyboardShortcut> {
        match self {
            UiCommand::ToggleHelp => vec![plain(Key::F1)],
            UiCommand::ToggleLog => vec![ctrl(Key::L)],
            UiCommand::NewSession => vec![ctrl(Key::N)],
            UiCommand::OpenSession => vec![ctrl(Key::O)],
            UiCommand::Show(view) => {
                let i = View::ALL.iter().position(|v| *v == view).unwrap_or(0);
                vec![ctrl(SCREEN_KEYS[i])]
            }
            UiCommand::CancelOrDismiss => vec![plain(Key::Escape)],
            UiCommand::Capture => vec![plain(Key::Space)],
            UiCommand::SkipStep => vec![plain(Key::ArrowRight), plain(Key::N)],
            UiCommand::PreviousStep => vec![plain(Key::ArrowLeft), plain(Key::B)],
            UiCommand::RedoStep => vec![plain(Key::R)],
            UiCommand::ToggleAutoCapture => vec![plain(Key::A)],
        }
    }

    pub fn shortcut(self) -> KeyboardShortcut {
        self.shortcuts()[0]
    }

    pub fn scope(self) -> Scope {
        match self {
            UiCommand::ToggleHelp
            | UiCommand::ToggleLog
            | UiCommand::NewSession
            | UiCommand::OpenSession
            | UiCommand::Show(_) => Scope::Global,
            UiCommand::CancelOrDismiss => Scope::NoTextFocus,
            UiCommand::Capture
            | UiCommand::SkipStep
            | UiCommand::PreviousStep
            | UiCommand::RedoStep
            | UiCommand::ToggleAutoCapture => Scope::Protocol,
        }
    }

    pub fn label(self) -> String {
        match self {
            UiCommand::ToggleHelp => "Show or hide this help".into(),
            UiCommand::ToggleLog => "Show or hide the log".into(),
            UiCommand::NewSession => "New session (Start screen)".into(),
            UiCommand::OpenSession => "Open a session folder".into(),
            UiCommand::Show(view) => format!("{} screen", view.title()),
            UiCommand::CancelOrDismiss => {
                "Cancel a running capture; otherwise dismiss the banner".into()
            }
            UiCommand::Capture => "Protocol: capture the current step".into(),
            UiCommand::SkipStep => "Protocol: next step (skip)".into(),
            UiCommand::PreviousStep => "Protocol: previous step".into(),
            UiCommand::RedoStep => "Protocol: redo the current step".into(),
            UiCommand::ToggleAutoCapture => "Protocol: toggle auto-capture".into(),
        }
    }

    pub fn tooltip(self) -> String {
        let what = match self {
            UiCommand::Show(view) => view.tooltip().to_string(),
            UiCommand::ToggleHelp => "Shortcuts and a walk-through".into(),
            UiCommand::ToggleLog => "Every message of this run".into(),
            other => other.label(),
        };
        format!("{what} ({})", self.keys_text())
    }

    /// The keys as Help shows them ("Ctrl+4", "→ / N").
    pub fn keys_text(self) -> String {
        self.shortcuts()
            .iter()
            .map(format_shortcut)
            .collect::<Vec<_>>()
            .join(" / ")
    }
}

/// "Ctrl+1", "F1", "→": the same text on every platform (tests compare against it).
pub fn format_shortcut(shortcut: &KeyboardShortcut) -> String {
    let key = match shortcut.logical_key {
        Key::ArrowRight => "→".to_string(),
        Key::ArrowLeft => "←".to_string(),
        Key::Escape => "Esc".to_string(),
        key => key.name().to_string(),
    };
    if shortcut.modifiers.command || shortcut.modifiers.ctrl {
        format!("Ctrl+{key}")
    } else {
        key
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_screen_has_its_own_shortcut_and_no_key_is_taken_twice() {
        let all = UiCommand::all();
        for view in View::ALL {
            assert!(all.contains(&UiCommand::Show(view)), "{view:?}");
        }
        let keys: Vec<String> = all
            .iter()
            .flat_map(|c| c.shortcuts())
            .map(|s| format_shortcut(&s))
            .collect();
        let mut unique = keys.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), keys.len(), "{keys:?}");
        assert_eq!(UiCommand::Show(View::Health).keys_text(), "Ctrl+8");
        assert_eq!(UiCommand::Show(View::Start).keys_text(), "Ctrl+1");
        assert_eq!(UiCommand::SkipStep.keys_text(), "→ / N");
    }
}

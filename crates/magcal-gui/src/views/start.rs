//! Start screen: new session, open/resume, recent sessions, frame source.

use egui::{RichText, Ui};

use crate::command::{Command, Commands};
use crate::dialog::{DialogPurpose, DialogRequest};
use crate::settings::{NewSessionForm, SourceChoice};
use crate::state::AppState;
use crate::ui_command::UiCommand;
use crate::views::ScreenContext;
use crate::widgets::{self, colors};
use magcal_core::acquisition::link_probe::{self, LinkGuess};
use magcal_core::protocol::BUILTIN_PROTOCOLS;
use magcal_core::rig::{LinkConfig, LinkFormat, LinkUnit, Rig, ValueOrder};

/// Baud rates offered in the picker; any other can be typed.
pub const COMMON_BAUDS: [u32; 5] = [115_200, 230_400, 460_800, 921_600, 1_000_000];

/// Narrower than this (a small window, or Help open beside it), the two columns are stacked:
/// the new-session form needs about 520 points to lay out without running into its neighbour.
const TWO_COLUMNS_MIN_WIDTH: f32 = 1100.0;

pub fn show(ui: &mut Ui, cx: &mut ScreenContext<'_>) {
    let (state, commands) = (cx.state, &mut *cx.commands);
    egui::ScrollArea::vertical()
        .auto_shrink([false, false])
        .show(ui, |ui| {
            if ui.available_width() >= TWO_COLUMNS_MIN_WIDTH {
                ui.columns(2, |columns| {
                    new_session_column(&mut columns[0], state, commands);
                    open_column(&mut columns[1], state, commands);
                });
            } else {
                new_session_column(ui, state, commands);
                ui.add_space(12.0);
                ui.separator();
                open_column(ui, state, commands);
            }
        });
}

fn new_session_column(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    widgets::section_heading(ui, "New session");
    let mut form = state.persisted.new_session.clone();
    let mut changed = false;
    // The column's right edge: a grid cell's own width is last frame's, so a long name would
    // widen it and run into the next column.
    let right = ui.max_rect().right();
    egui::Grid::new("new-session-grid")
        .num_columns(2)
        .spacing([12.0, 8.0])
        .show(ui, |ui| {
            changed |= widgets::labelled_text(
                ui,
                "Session name",
                &mut form.name,
                "session-2026-01-01",
                "Names the session folder inside the sessions folder",
            );
            ui.end_row();
            changed |= widgets::labelled_text(
                ui,
                "Operator",
                &mut form.operator,
                "your name",
                "Recorded in session.toml and in the bundle",
            );
            ui.end_row();
            ui.label("Rig");
            ui.horizontal(|ui| {
                // The file's name, the whole path on hover: a long path would push the
                // buttons into the next column.
                let (text, hover) = if form.rig_path.is_empty() {
                    ("built-in wearable-32".to_string(), "the compiled-in rig".to_string())
                } else {
                    (file_name_of(&form.rig_path), form.rig_path.clone())
                };
                let room = if form.rig_path.is_empty() {
                    CHOOSE_BUTTON_ROOM
                } else {
                    // "Built-in" too.
                    2.0 * CHOOSE_BUTTON_ROOM
                };
                let width = (right - ui.cursor().left() - room).max(80.0);
                ui.allocate_ui(egui::vec2(width, ui.spacing().interact_size.y), |ui| {
                    ui.add(egui::Label::new(RichText::new(text).monospace()).truncate())
                        .on_hover_text(hover);
                });
                if ui
                    .button("Choose…")
                    .on_hover_text("Pick a rig TOML (nominal sensor positions and axes)")
                    .clicked()
                {
                    commands.push(Command::OpenDialog(DialogRequest {
                        purpose: DialogPurpose::RigFile,
                        directory: Some("assets/rigs".into()),
                        file_name: None,
                    }));
                }
                if !form.rig_path.is_empty()
                    && ui
                        .button("Built-in")
                        .on_hover_text("Use the compiled-in wearable-32 rig")
                        .clicked()
                {
                    form.rig_path.clear();
                    changed = true;
                }
            });
            ui.end_row();
            ui.label("Protocol");
            ui.horizontal(|ui| {
                let builtin = BUILTIN_PROTOCOLS
                    .iter()
                    .find(|(name, _)| form.protocol_path == *name)
                    .or_else(|| {
                        form.protocol_path
                            .is_empty()
                            .then_some(&BUILTIN_PROTOCOLS[0])
                    });
                let text = builtin.map_or_else(|| file_name_of(&form.protocol_path), |(_, title)| title.to_string());
                // As wide as leaves room for "Choose…" in this column, truncated beyond: a
                // long protocol name pushed the button over the next column.
                let width = (right - ui.cursor().left() - CHOOSE_BUTTON_ROOM).clamp(120.0, 480.0);
                ui.allocate_ui(egui::vec2(width, ui.spacing().interact_size.y), |ui| {
                    egui::ComboBox::from_id_salt("protocol-builtin")
                        .selected_text(text)
                        .width(width)
                        .wrap_mode(egui::TextWrapMode::Truncate)
                        .show_ui(ui, |ui| {
                            for (name, title) in BUILTIN_PROTOCOLS {
                                let selected = builtin.is_some_and(|(n, _)| *n == name);
                                if ui.selectable_label(selected, title).clicked() && !selected {
                                    form.protocol_path = if name == BUILTIN_PROTOCOLS[0].0 {
                                        String::new()
                                    } else {
                                        name.to_string()
                                    };
                                    changed = true;
                                }
                            }
                        })
                        .response
                        .on_hover_text(if builtin.is_some() {
                            "The compiled-in protocols; the test pass adds 33 held-out poses that the \
                             error maps evaluate but the fit never uses"
                                .to_string()
                        } else {
                            format!("Protocol file {}", form.protocol_path)
                        });
                });
                if ui
                    .button("Choose…")
                    .on_hover_text("Pick a protocol TOML (heights, points, directions, test poses)")
                    .clicked()
                {
                    commands.push(Command::OpenDialog(DialogRequest {
                        purpose: DialogPurpose::ProtocolFile,
                        directory: Some("assets/protocols".into()),
                        file_name: None,
                    }));
                }
            });
            ui.end_row();
            changed |= widgets::labelled_multiline(
                ui,
                "Notes",
                &mut form.notes,
                "room, rig serial number, anything unusual",
                "Free text stored with the session",
            );
            ui.end_row();
        });

    ui.add_space(8.0);
    widgets::section_heading(ui, "Frame source");
    changed |= source_picker(ui, state, &mut form, commands);
    link_panel(ui, state);

    ui.add_space(12.0);
    let folder = state
        .persisted
        .settings
        .sessions_dir
        .join(crate::settings::folder_name_for(&form.name));
    ui.horizontal_wrapped(|ui| {
        ui.label("Folder:");
        ui.label(
            RichText::new(
                crate::settings::absolute_path(&folder)
                    .display()
                    .to_string(),
            )
            .monospace(),
        );
        if ui
            .small_button("Change…")
            .on_hover_text("Choose the folder new sessions are created in")
            .clicked()
        {
            commands.push(Command::OpenDialog(DialogRequest {
                purpose: DialogPurpose::SessionsDir,
                directory: Some(state.persisted.settings.sessions_dir.clone()),
                file_name: None,
            }));
        }
    });
    let create_enabled = !form.name.trim().is_empty();
    let create = ui
        .horizontal(|ui| {
            ui.add_enabled(
                create_enabled,
                egui::Button::new(RichText::new("Create session").size(16.0))
                    .min_size(egui::vec2(160.0, 32.0)),
            )
            .on_hover_text(
                "Create the session folder, connect the source and go to the guided protocol",
            )
            .on_disabled_hover_text("Give the session a name first")
        })
        .inner;
    if create.clicked() {
        commands.push(Command::CreateSession(form.clone()));
    }
    if changed {
        commands.push(Command::UpdateNewSessionForm(form));
    }
}

/// Room a "Choose…" button needs beside a field in the new-session form.
const CHOOSE_BUTTON_ROOM: f32 = 90.0;

/// The last part of a path typed or chosen on the form (the whole of it when it has none).
pub fn file_name_of(path: &str) -> String {
    std::path::Path::new(path)
        .file_name()
        .map_or_else(|| path.to_string(), |n| n.to_string_lossy().into_owned())
}

/// Radio buttons for the source kind plus the kind's own settings; returns whether it changed.
fn source_picker(
    ui: &mut Ui,
    state: &AppState,
    form: &mut NewSessionForm,
    commands: &mut Commands,
) -> bool {
    let mut changed = false;
    let current = form.source.kind_name();
    ui.horizontal(|ui| {
        for (name, default) in [
            ("Simulator", SourceChoice::default()),
            (
                "Serial port",
                SourceChoice::Serial {
                    port: state
                        .ports
                        .first()
                        .map(|(path, _)| path.clone())
                        .unwrap_or_else(|| "/dev/ttyUSB0".into()),
                    // The open session's rig says its link's baud; v1's default otherwise.
                    baud: state
                        .session
                        .as_ref()
                        .map_or(magcal_core::acquisition::serial::DEFAULT_BAUD_RATE, |a| {
                            a.session.rig.link.baud
                        }),
                },
            ),
            (
                "Replay",
                SourceChoice::Replay {
                    path: std::path::PathBuf::new(),
                },
            ),
        ] {
            let tip = match name {
                "Simulator" => "The built-in virtual rig: no hardware needed",
                "Serial port" => {
                    "The array's USB/UART link: v1 frames or text lines, as the rig's [link] says"
                }
                _ => "Play back a recorded byte stream",
            };
            if ui.radio(current == name, name).on_hover_text(tip).clicked() && current != name {
                form.source = default;
                changed = true;
                if name == "Serial port" {
                    commands.push(Command::RefreshPorts);
                }
            }
        }
    });
    egui::Grid::new("source-grid")
        .num_columns(2)
        .spacing([12.0, 8.0])
        .show(ui, |ui| match &mut form.source {
            SourceChoice::Simulator {
                seed,
                rate_hz,
                real_bench,
            } => {
                let l = ui.label("Seed");
                changed |= ui
                    .add(egui::DragValue::new(seed).range(0..=u32::MAX as u64))
                    .labelled_by(l.id)
                    .on_hover_text("Seeds the virtual rig's perturbations and noise")
                    .changed();
                ui.end_row();
                let l = ui.label("Frame rate");
                changed |= ui
                    .add(
                        egui::DragValue::new(rate_hz)
                            .range(1.0..=1000.0)
                            .suffix(" frames/s"),
                    )
                    .labelled_by(l.id)
                    .on_hover_text("The firmware sends 100 frames/s")
                    .changed();
                ui.end_row();
                ui.label("Bench");
                changed |= ui
                    .checkbox(real_bench, "Real bench")
                    .on_hover_text(
                        "Offsets that drift as the boards warm up, a magnet magnetised 2° off \
                         its axis and a fixture placing it within 1 mm and 1°: what a real \
                         bench adds to the textbook",
                    )
                    .changed();
                ui.end_row();
            }
            SourceChoice::Serial { port, baud } => {
                ui.label("Port");
                ui.horizontal(|ui| {
                    egui::ComboBox::from_id_salt("port-picker")
                        .selected_text(if state.ports.is_empty() {
                            "no ports found".to_string()
                        } else {
                            "detected ports".to_string()
                        })
                        .show_ui(ui, |ui| {
                            for (path, label) in &state.ports {
                                if ui.selectable_label(path == port, label).clicked() {
                                    *port = path.clone();
                                    changed = true;
                                }
                            }
                        })
                        .response
                        .on_hover_text("Serial ports found on this computer");
                    if ui
                        .button("↻")
                        .on_hover_text("Look for serial ports again")
                        .clicked()
                    {
                        commands.push(Command::RefreshPorts);
                    }
                });
                ui.end_row();
                changed |= widgets::labelled_text(
                    ui,
                    "Port path",
                    port,
                    "/dev/ttyUSB0 or COM3",
                    "Type any device path if it is not in the list",
                );
                ui.end_row();
                let l = ui.label("Baud");
                ui.horizontal_wrapped(|ui| {
                    changed |= ui
                        .add(egui::DragValue::new(baud).range(1200..=4_000_000))
                        .labelled_by(l.id)
                        .on_hover_text("Default link: 921600 baud 8N1")
                        .changed();
                    for b in COMMON_BAUDS {
                        if ui.selectable_label(*baud == b, b.to_string()).clicked() {
                            *baud = b;
                            changed = true;
                        }
                    }
                });
                ui.end_row();
            }
            SourceChoice::Replay { path } => {
                ui.label("Recording");
                ui.horizontal(|ui| {
                    let text = if path.as_os_str().is_empty() {
                        "none chosen".to_string()
                    } else {
                        path.display().to_string()
                    };
                    ui.label(RichText::new(text).monospace());
                    if ui
                        .button("Choose…")
                        .on_hover_text("Pick a recording of the serial byte stream")
                        .clicked()
                    {
                        commands.push(Command::OpenDialog(DialogRequest {
                            purpose: DialogPurpose::ReplayFile,
                            directory: None,
                            file_name: None,
                        }));
                    }
                });
                ui.end_row();
            }
        });
    changed
}

/// The rig's link and, once a serial port sends something, its first lines with what they
/// look like: the mapping a rig file's `[link]` needs (SPEC §11).
fn link_panel(ui: &mut Ui, state: &AppState) {
    // The rig the form names (a new session's), else the open session's, else the built-in.
    let form_rig = state
        .form_rig
        .as_ref()
        .filter(|(path, _)| !path.is_empty() && *path == state.persisted.new_session.rig_path);
    let rig = match form_rig {
        Some((_, rig)) => rig,
        None => state
            .session
            .as_ref()
            .map_or_else(|| Rig::built_in(), |a| &a.session.rig),
    };
    ui.label(
        RichText::new(format!(
            "Link (rig {}): {}",
            rig.name,
            describe_link(&rig.link)
        ))
        .color(colors::MUTED),
    )
    .on_hover_text("The rig file's [link] section says what the port sends (SPEC §11)");
    let Some(acq) = &state.source else { return };
    if !matches!(acq.choice, SourceChoice::Serial { .. }) {
        return;
    }
    let bytes = &acq.status.stats.first_bytes;
    ui.add_space(6.0);
    ui.label(RichText::new("First lines from the port").strong());
    let proposal = link_probe::propose(bytes, rig);
    let lines = link_probe::first_lines(bytes);
    egui::ScrollArea::vertical()
        .id_salt("first-lines")
        .max_height(120.0)
        .show(ui, |ui| {
            // Nothing yet: the summary under it says so (once).
            for line in &lines {
                ui.label(RichText::new(line).monospace().size(11.0));
            }
        });
    let color = if proposal.matches_rig {
        colors::MUTED
    } else {
        colors::WARN
    };
    ui.label(RichText::new(&proposal.summary).color(color));
    if !proposal.matches_rig
        && matches!(
            proposal.guess,
            LinkGuess::V1 { .. } | LinkGuess::Text { .. }
        )
    {
        ui.label("Proposed [link] for the rig file:");
        let toml = link_toml(&proposal.link);
        ui.label(RichText::new(&toml).monospace().size(11.0));
        if ui
            .small_button("Copy")
            .on_hover_text("Copy the proposed [link] section")
            .clicked()
        {
            ui.ctx().copy_text(toml);
        }
    }
    let s = &acq.status.stats;
    if s.discarded_lines > 0 {
        ui.label(
            RichText::new(format!(
                "{} lines discarded: {}",
                s.discarded_lines,
                s.discarded_by_reason.describe()
            ))
            .color(colors::MUTED),
        );
    }
}

fn describe_link(link: &LinkConfig) -> String {
    match link.format {
        LinkFormat::V1 => format!("v1 frames @ {} baud", link.baud),
        LinkFormat::Text => format!(
            "text lines @ {} baud{}, {}{}",
            link.baud,
            link.prefix
                .as_ref()
                .map(|p| format!(" after {p:?}"))
                .unwrap_or_default(),
            match link.order {
                ValueOrder::SensorMajor => "sensor-major",
                ValueOrder::AxisMajor => "axis-major",
            },
            match link.unit {
                LinkUnit::Counts => ", counts".to_string(),
                LinkUnit::Microtesla => format!(", µT ({} µT per count)", link.ut_per_count),
            }
        ),
    }
}

/// The `[link]` section as it would go into a rig file.
fn link_toml(link: &LinkConfig) -> String {
    #[derive(serde::Serialize)]
    struct Section<'a> {
        link: &'a LinkConfig,
    }
    toml::to_string(&Section { link }).unwrap_or_default()
}

fn open_column(ui: &mut Ui, state: &AppState, commands: &mut Commands) {
    if let Some(active) = &state.session {
        widgets::section_heading(ui, "Current session");
        ui.label(
            RichText::new(match active.session.protocol_problem() {
                Some(problem) => format!("{}: {problem}", active.session.meta.name),
                None => format!(
                    "{} — {} of {} steps captured",
                    active.session.meta.name,
                    active.captured_count(),
                    active.step_count()
                ),
            })
            .strong(),
        );
        ui.label(RichText::new("folder (hover for the path)").color(colors::MUTED))
            .on_hover_text(active.session.dir().display().to_string());
        ui.horizontal(|ui| {
            if ui
                .button("Continue")
                .on_hover_text("Back to the guided protocol at the current step")
                .clicked()
            {
                commands.push(Command::Navigate(crate::settings::View::Protocol));
            }
            UiCommand::CloseSession.button(ui, state, commands);
        });
        ui.add_space(12.0);
    }
    widgets::section_heading(ui, "Open or resume");
    ui.horizontal(|ui| {
        UiCommand::OpenSession
            .styled()
            .min_size(egui::vec2(160.0, 28.0))
            .show(ui, state, commands);
    });
    ui.add_space(8.0);
    ui.label(RichText::new("Recent sessions").strong());
    if state.persisted.recent_sessions.is_empty() {
        ui.label(RichText::new("None yet.").color(colors::MUTED));
    }
    egui::Grid::new("recent-grid")
        .num_columns(3)
        .striped(true)
        .spacing([12.0, 6.0])
        .show(ui, |ui| {
            for dir in &state.persisted.recent_sessions {
                let exists = dir.join("session.toml").is_file();
                let name = dir
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_else(|| dir.display().to_string());
                let text = RichText::new(&name).monospace();
                ui.label(if exists {
                    text
                } else {
                    text.color(colors::MUTED)
                })
                .on_hover_text(dir.display().to_string());
                if ui
                    .add_enabled(exists, egui::Button::new(format!("Open {name}")))
                    .on_hover_text("Open this session and resume at its first missing step")
                    .on_disabled_hover_text("The folder or its session.toml is gone")
                    .clicked()
                {
                    commands.push(Command::OpenSession(dir.clone()));
                }
                if ui
                    .small_button("×")
                    .on_hover_text("Remove from this list (the folder is kept)")
                    .clicked()
                {
                    commands.push(Command::ForgetRecent(dir.clone()));
                }
                ui.end_row();
            }
        });
}

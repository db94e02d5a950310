//! Small shared widgets: labelled inputs (labelled for accessibility, so tests find them by
//! label), status chips and colours.

use egui::{Color32, RichText, Ui};

/// Colours with a meaning, readable on both themes.
pub mod colors {
    use egui::Color32;
    pub const OK: Color32 = Color32::from_rgb(0x3c, 0xb3, 0x71);
    pub const WARN: Color32 = Color32::from_rgb(0xe6, 0xa2, 0x17);
    pub const FAIL: Color32 = Color32::from_rgb(0xd9, 0x48, 0x3b);
    pub const ACCENT: Color32 = Color32::from_rgb(0x3d, 0x8b, 0xd9);
    pub const MUTED: Color32 = Color32::from_rgb(0x8a, 0x8f, 0x98);
    /// x, y, z axis colours for plots.
    pub const AXES: [Color32; 3] = [
        Color32::from_rgb(0xe0, 0x55, 0x4b),
        Color32::from_rgb(0x4c, 0xb0, 0x5a),
        Color32::from_rgb(0x4a, 0x86, 0xe0),
    ];
}

/// A single-line text input with a label on its left; returns whether it changed.
pub fn labelled_text(
    ui: &mut Ui,
    label: &str,
    value: &mut String,
    hint: &str,
    tooltip: &str,
) -> bool {
    let label_response = ui.label(label);
    let response = ui
        .add(
            egui::TextEdit::singleline(value)
                .hint_text(hint)
                .desired_width(320.0),
        )
        .labelled_by(label_response.id)
        .on_hover_text(tooltip);
    response.changed()
}

/// A multi-line text input with a label on its left; returns whether it changed.
pub fn labelled_multiline(
    ui: &mut Ui,
    label: &str,
    value: &mut String,
    hint: &str,
    tooltip: &str,
) -> bool {
    let label_response = ui.label(label);
    let response = ui
        .add(
            egui::TextEdit::multiline(value)
                .hint_text(hint)
                .desired_rows(3)
                .desired_width(320.0),
        )
        .labelled_by(label_response.id)
        .on_hover_text(tooltip);
    response.changed()
}

/// A coloured status dot followed by text.
pub fn status_chip(ui: &mut Ui, color: Color32, text: impl Into<String>) {
    ui.horizontal(|ui| {
        let (rect, _) = ui.allocate_exact_size(egui::vec2(10.0, 10.0), egui::Sense::hover());
        ui.painter().circle_filled(rect.center(), 4.5, color);
        ui.label(text.into());
    });
}

/// A large section heading.
pub fn section_heading(ui: &mut Ui, text: &str) {
    ui.add_space(4.0);
    ui.label(RichText::new(text).size(18.0).strong());
    ui.add_space(2.0);
}

//! Small shared widgets: labelled inputs (labelled for accessibility, so tests find them by
//! label), status chips and colours.

use egui::{Color32, RichText, Ui};

/// Buckets a long plotted curve is reduced to (about two points per pixel of a plot).
pub const PLOT_BUCKETS: usize = 400;

/// A curve of at most `2 · buckets + 2` points that looks the same at plot resolution: per
/// bucket of consecutive points its minimum and maximum (in order), plus the exact first and
/// last points. Long fits record thousands of iterations; drawing them all costs frame time
/// (and, on a software renderer, most of it) without showing more.
pub fn decimate_min_max(points: Vec<[f64; 2]>, buckets: usize) -> Vec<[f64; 2]> {
    let n = points.len();
    if buckets == 0 || n <= 2 * buckets + 2 {
        return points;
    }
    let mut out = Vec::with_capacity(2 * buckets + 2);
    out.push(points[0]);
    for b in 0..buckets {
        let chunk = &points[b * n / buckets..(b + 1) * n / buckets];
        let (mut lo, mut hi) = (0, 0);
        for (i, p) in chunk.iter().enumerate() {
            if p[1] < chunk[lo][1] {
                lo = i;
            }
            if p[1] > chunk[hi][1] {
                hi = i;
            }
        }
        let (first, second) = (lo.min(hi), lo.max(hi));
        out.push(chunk[first]);
        if second != first {
            out.push(chunk[second]);
        }
    }
    out.push(points[n - 1]);
    out
}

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_the_ends_and_every_bucket_extreme() {
        let short: Vec<[f64; 2]> = (0..10).map(|i| [i as f64, (i * i) as f64]).collect();
        assert_eq!(decimate_min_max(short.clone(), 4), short);

        // A spike in the middle of a long flat curve must survive.
        let mut long: Vec<[f64; 2]> = (0..5000).map(|i| [i as f64, 1.0]).collect();
        long[2345][1] = 9.0;
        long[17][1] = -3.0;
        let out = decimate_min_max(long.clone(), 100);
        assert!(out.len() <= 2 * 100 + 2, "{}", out.len());
        assert_eq!(out.first(), long.first());
        assert_eq!(out.last(), long.last());
        assert!(out.contains(&[2345.0, 9.0]) && out.contains(&[17.0, -3.0]));
        assert!(
            out.windows(2).all(|w| w[0][0] <= w[1][0]),
            "x stays ordered"
        );
    }
}

//! Figures of the report as SVG text, written by hand: axes with ticks, coloured points with a
//! colour legend, polylines with a legend. No fonts are needed (the browser draws the text), no
//! renderer, no GPU. Every figure has a `viewBox` and scales to the width of its container, so
//! it is neither clipped on screen nor in print.
//!
//! Non-finite values are never written: a point whose coordinates or value are NaN or
//! infinite is skipped, and a polyline is broken at such a point.

use std::fmt::Write as _;

/// Escapes text for the SVG figures' content and attribute values (the page around them is maud's
/// markup, which escapes what it splices).
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            _ => out.push(c),
        }
    }
    out
}

/// How values map onto the colour ramp.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScaleKind {
    Linear,
    /// Logarithmic: equal ratios get equal steps of colour (values ≤ 0 are not drawn).
    Log10,
}

/// A colour scale from `min` (green) through yellow to `max` (red); values beyond are drawn at
/// the end colours.
#[derive(Debug, Clone, PartialEq)]
pub struct ColorScale {
    pub min: f64,
    pub max: f64,
    pub kind: ScaleKind,
    /// What the values are, with their unit ("3-D error, mm").
    pub label: String,
}

impl ColorScale {
    /// 0 … a round number at or above the largest finite value of `values`.
    pub fn linear_from_zero(values: impl IntoIterator<Item = f64>, label: &str) -> ColorScale {
        let max = values
            .into_iter()
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max);
        ColorScale {
            min: 0.0,
            max: nice_ceil(max),
            kind: ScaleKind::Linear,
            label: label.to_string(),
        }
    }

    /// The range of the positive finite `values` on a log scale (a decade when they are all
    /// equal or there are none).
    pub fn log_range(values: impl IntoIterator<Item = f64>, label: &str) -> ColorScale {
        let (lo, hi) = values
            .into_iter()
            .filter(|v| v.is_finite() && *v > 0.0)
            .fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
                (lo.min(v), hi.max(v))
            });
        let (min, max) = if lo.is_finite() && hi > lo * 1.01 {
            (lo, hi)
        } else if lo.is_finite() {
            (lo / 10f64.sqrt(), lo * 10f64.sqrt())
        } else {
            (1.0, 10.0)
        };
        ColorScale {
            min,
            max,
            kind: ScaleKind::Log10,
            label: label.to_string(),
        }
    }

    /// Where `value` falls on the ramp, 0 … 1; `None` when it cannot be drawn.
    pub fn fraction(&self, value: f64) -> Option<f64> {
        if !value.is_finite() {
            return None;
        }
        let t = match self.kind {
            ScaleKind::Linear => (value - self.min) / (self.max - self.min),
            ScaleKind::Log10 => {
                if value <= 0.0 || self.min <= 0.0 {
                    return None;
                }
                (value / self.min).log10() / (self.max / self.min).log10()
            }
        };
        t.is_finite().then(|| t.clamp(0.0, 1.0))
    }

    /// The colour of `value`, `#rrggbb`; `None` when it cannot be drawn.
    pub fn color(&self, value: f64) -> Option<String> {
        self.fraction(value).map(ramp)
    }

    /// Values to label on the legend.
    fn ticks(&self) -> Vec<f64> {
        match self.kind {
            ScaleKind::Linear => nice_ticks(self.min, self.max, 5),
            ScaleKind::Log10 => {
                // 1-2-5 steps within the range; whole decades only when it spans many.
                let decades = (self.max / self.min).log10();
                let mantissas: &[f64] = if decades > 3.0 {
                    &[1.0]
                } else if decades > 1.2 {
                    &[1.0, 3.0]
                } else {
                    &[1.0, 2.0, 5.0]
                };
                let mut out = Vec::new();
                let mut e = self.min.log10().floor();
                while e <= self.max.log10().ceil() && out.len() < 16 {
                    for m in mantissas {
                        let v = m * 10f64.powf(e);
                        if v >= self.min * (1.0 - 1e-9) && v <= self.max * (1.0 + 1e-9) {
                            out.push(v);
                        }
                    }
                    e += 1.0;
                }
                out
            }
        }
    }
}

/// Green (0) through yellow (0.5) to red (1): the workbench's error colours
/// ([`crate::color_ramp`]), `#rrggbb`.
pub fn ramp(t: f64) -> String {
    crate::color_ramp::ramp_hex(t)
}

/// Colours for many series (one per sensor): hues around the wheel.
pub fn palette(i: usize, n: usize) -> String {
    let h = (i as f64 / n.max(1) as f64) * 360.0;
    let (s, l) = (0.65, if i.is_multiple_of(2) { 0.42 } else { 0.55 });
    let c = (1.0 - (2.0 * l - 1.0f64).abs()) * s;
    let x = c * (1.0 - ((h / 60.0) % 2.0 - 1.0).abs());
    let m = l - c / 2.0;
    let (r, g, b) = match (h / 60.0) as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let u = |v: f64| ((v + m) * 255.0).round().clamp(0.0, 255.0) as u8;
    format!("#{:02x}{:02x}{:02x}", u(r), u(g), u(b))
}

/// The smallest "round" number (1, 2, 2.5, 5 × 10ⁿ) at or above `v`; 1 for v ≤ 0.
pub fn nice_ceil(v: f64) -> f64 {
    if !(v.is_finite() && v > 0.0) {
        return 1.0;
    }
    let e = 10f64.powf(v.log10().floor());
    for m in [1.0, 2.0, 2.5, 5.0, 10.0] {
        if m * e >= v * (1.0 - 1e-12) {
            return m * e;
        }
    }
    10.0 * e
}

fn nice_step(span: f64, count: usize) -> f64 {
    let raw = span / count.max(1) as f64;
    let e = 10f64.powf(raw.log10().floor());
    for m in [1.0, 2.0, 2.5, 5.0] {
        if m * e >= raw {
            return m * e;
        }
    }
    10.0 * e
}

/// About `count` round tick values covering `min … max` (inside it).
pub fn nice_ticks(min: f64, max: f64, count: usize) -> Vec<f64> {
    if !(min.is_finite() && max.is_finite()) || max <= min {
        return if min.is_finite() {
            vec![min]
        } else {
            Vec::new()
        };
    }
    let step = nice_step(max - min, count);
    let first = (min / step).ceil() * step;
    let scale = 10f64.powi((-(step.log10().floor()) as i32 + 2).clamp(0, 12));
    let mut out = Vec::new();
    let mut i = 0.0;
    loop {
        let v = first + i * step;
        if v > max + step * 1e-9 || out.len() > 50 {
            break;
        }
        // Rounded to the step's decimals (no 0.6000000000000001), and no "-0".
        let v = (v * scale).round() / scale;
        out.push(if v.abs() < step * 1e-9 { 0.0 } else { v });
        i += 1.0;
    }
    out
}

/// A tick label: as many decimals as the step needs.
pub fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step > 0.0 && step.is_finite() {
        (-(step.log10().floor())).clamp(0.0, 6.0) as usize
    } else {
        2
    };
    let decimals = if (step * 10f64.powi(decimals as i32)).fract().abs() > 1e-6 {
        decimals + 1
    } else {
        decimals
    };
    format!("{v:.decimals$}")
}

fn log_label(v: f64) -> String {
    if (1e-3..1e4).contains(&v) {
        let d = (-(v.log10().floor())).max(0.0) as usize;
        format!("{v:.d$}")
    } else {
        format!("{v:.0e}")
    }
}

/// A number for an SVG attribute (two decimals are plenty for pixels).
fn n(v: f64) -> String {
    let v = if v.is_finite() { v } else { 0.0 };
    let s = format!("{v:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.to_string() }
}

/// A point of a scatter map, in data units.
#[derive(Debug, Clone, PartialEq)]
pub struct ScatterPoint {
    pub x: f64,
    pub y: f64,
    /// Coloured by the scale.
    pub value: f64,
    /// Shown when the pointer rests on the point (an SVG `<title>`).
    pub label: String,
}

/// A map of points coloured by a value, equal scales on both axes, with a colour legend.
#[derive(Debug, Clone)]
pub struct Scatter<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    /// Draw +y towards the bottom (the workbench's top view: +z towards the operator).
    pub y_down: bool,
    pub points: &'a [ScatterPoint],
    /// Context drawn in grey under the points (sensor positions), data units.
    pub context: &'a [[f64; 2]],
    /// What the grey marks are, for the legend; empty for none.
    pub context_label: &'a str,
    pub scale: &'a ColorScale,
    /// Point radius, pixels.
    pub radius: f64,
}

const SCATTER_W: f64 = 520.0;
const SCATTER_H: f64 = 440.0;
const FONT: &str = "font-family=\"sans-serif\" font-size=\"12\"";

fn svg_open(out: &mut String, w: f64, h: f64, title: &str) {
    let _ = write!(
        out,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" class=\"figure\" viewBox=\"0 0 {} {}\" width=\"{}\" height=\"{}\" role=\"img\" {FONT}><title>{}</title>",
        n(w),
        n(h),
        n(w),
        n(h),
        escape(title)
    );
    let _ = write!(
        out,
        "<rect x=\"0\" y=\"0\" width=\"{}\" height=\"{}\" fill=\"#ffffff\"/>",
        n(w),
        n(h)
    );
}

/// The finite range of `values`, widened when empty or a single value.
fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        let pad = if lo.abs() > 0.0 { lo.abs() * 0.1 } else { 1.0 };
        return (lo - pad, hi + pad);
    }
    (lo, hi)
}

/// Draws a scatter map (see [`Scatter`]).
pub fn scatter(s: &Scatter) -> String {
    let mut out = String::new();
    svg_open(&mut out, SCATTER_W, SCATTER_H, s.title);
    let (left, right, top, bottom) = (58.0, 100.0, 28.0, 44.0);
    let (pw, ph) = (SCATTER_W - left - right, SCATTER_H - top - bottom);
    let drawn: Vec<&ScatterPoint> = s
        .points
        .iter()
        .filter(|p| p.x.is_finite() && p.y.is_finite() && s.scale.fraction(p.value).is_some())
        .collect();
    let context: Vec<[f64; 2]> = s
        .context
        .iter()
        .copied()
        .filter(|c| c[0].is_finite() && c[1].is_finite())
        .collect();
    let xs = drawn
        .iter()
        .map(|p| p.x)
        .chain(context.iter().map(|c| c[0]));
    let ys = drawn
        .iter()
        .map(|p| p.y)
        .chain(context.iter().map(|c| c[1]));
    let (x0, x1) = range(xs);
    let (y0, y1) = range(ys);
    // Equal scales: the larger span fills its side, the other is centred.
    let pad = 0.06 * (x1 - x0).max(y1 - y0);
    let (x0, x1, y0, y1) = (x0 - pad, x1 + pad, y0 - pad, y1 + pad);
    let k = (pw / (x1 - x0)).min(ph / (y1 - y0));
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (vx0, vx1) = (cx - pw / 2.0 / k, cx + pw / 2.0 / k);
    let (vy0, vy1) = (cy - ph / 2.0 / k, cy + ph / 2.0 / k);
    let px = |x: f64| left + (x - vx0) * k;
    let py = |y: f64| {
        if s.y_down {
            top + (y - vy0) * k
        } else {
            top + ph - (y - vy0) * k
        }
    };
    let _ = write!(
        out,
        "<text x=\"{}\" y=\"18\" font-weight=\"bold\">{}</text>",
        n(left),
        escape(s.title)
    );
    axes(
        &mut out,
        (left, top, pw, ph),
        (vx0, vx1),
        (vy0, vy1),
        &px,
        &py,
        s.x_label,
        s.y_label,
    );
    for c in &context {
        let _ = write!(
            out,
            "<rect x=\"{}\" y=\"{}\" width=\"6\" height=\"6\" fill=\"#b8bcc4\"/>",
            n(px(c[0]) - 3.0),
            n(py(c[1]) - 3.0)
        );
    }
    for p in &drawn {
        let Some(color) = s.scale.color(p.value) else {
            continue;
        };
        let _ = write!(
            out,
            "<circle cx=\"{}\" cy=\"{}\" r=\"{}\" fill=\"{color}\" stroke=\"#333333\" stroke-width=\"0.6\"><title>{}</title></circle>",
            n(px(p.x)),
            n(py(p.y)),
            n(s.radius),
            escape(&p.label)
        );
    }
    color_legend(&mut out, s.scale, SCATTER_W - right + 16.0, top, ph * 0.75);
    if !s.context_label.is_empty() {
        let y = top + ph - 4.0;
        let x = SCATTER_W - right + 12.0;
        let _ = write!(
            out,
            "<rect x=\"{}\" y=\"{}\" width=\"6\" height=\"6\" fill=\"#b8bcc4\"/><text x=\"{}\" y=\"{}\" font-size=\"10\">{}</text>",
            n(x),
            n(y - 6.0),
            n(x + 9.0),
            n(y),
            escape(s.context_label)
        );
    }
    out.push_str("</svg>");
    out
}

/// The frame, grid, ticks and axis labels of a plot area.
#[allow(clippy::too_many_arguments)]
fn axes(
    out: &mut String,
    (left, top, pw, ph): (f64, f64, f64, f64),
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
    px: &dyn Fn(f64) -> f64,
    py: &dyn Fn(f64) -> f64,
    x_label: &str,
    y_label: &str,
) {
    let _ = write!(
        out,
        "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#666666\"/>",
        n(left),
        n(top),
        n(pw),
        n(ph)
    );
    let xt = nice_ticks(x0, x1, 6);
    let xs = if xt.len() > 1 { xt[1] - xt[0] } else { 1.0 };
    for v in &xt {
        let x = px(*v);
        let _ = write!(
            out,
            "<line x1=\"{0}\" y1=\"{1}\" x2=\"{0}\" y2=\"{2}\" stroke=\"#e4e6ea\"/><text x=\"{0}\" y=\"{3}\" text-anchor=\"middle\">{4}</text>",
            n(x),
            n(top),
            n(top + ph),
            n(top + ph + 15.0),
            tick_label(*v, xs)
        );
    }
    let yt = nice_ticks(y0, y1, 6);
    let ys = if yt.len() > 1 { yt[1] - yt[0] } else { 1.0 };
    for v in &yt {
        let y = py(*v);
        let _ = write!(
            out,
            "<line x1=\"{0}\" y1=\"{1}\" x2=\"{2}\" y2=\"{1}\" stroke=\"#e4e6ea\"/><text x=\"{3}\" y=\"{4}\" text-anchor=\"end\">{5}</text>",
            n(left),
            n(y),
            n(left + pw),
            n(left - 5.0),
            n(y + 4.0),
            tick_label(*v, ys)
        );
    }
    let _ = write!(
        out,
        "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{}</text>",
        n(left + pw / 2.0),
        n(top + ph + 34.0),
        escape(x_label)
    );
    let _ = write!(
        out,
        "<text x=\"14\" y=\"{0}\" text-anchor=\"middle\" transform=\"rotate(-90 14 {0})\">{1}</text>",
        n(top + ph / 2.0),
        escape(y_label)
    );
}

/// A vertical colour bar with labelled ticks (class `legend`).
fn color_legend(out: &mut String, scale: &ColorScale, x: f64, y: f64, h: f64) {
    let _ = write!(out, "<g class=\"legend\">");
    let _ = write!(
        out,
        "<text x=\"{}\" y=\"{}\" font-size=\"10\">{}</text>",
        n(x - 6.0),
        n(y - 6.0),
        escape(&scale.label)
    );
    let steps = 24;
    let w = 14.0;
    for i in 0..steps {
        // Top is the maximum.
        let t = 1.0 - (i as f64 + 0.5) / steps as f64;
        let _ = write!(
            out,
            "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"{}\"/>",
            n(x),
            n(y + h * i as f64 / steps as f64),
            n(w),
            n(h / steps as f64 + 0.5),
            ramp(t)
        );
    }
    let _ = write!(
        out,
        "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#666666\"/>",
        n(x),
        n(y),
        n(w),
        n(h)
    );
    let ticks = scale.ticks();
    let step = if ticks.len() > 1 {
        ticks[1] - ticks[0]
    } else {
        1.0
    };
    for v in ticks {
        let Some(t) = scale.fraction(v) else {
            continue;
        };
        let ty = y + h * (1.0 - t);
        let label = match scale.kind {
            ScaleKind::Linear => tick_label(v, step),
            ScaleKind::Log10 => log_label(v),
        };
        let _ = write!(
            out,
            "<line x1=\"{0}\" y1=\"{1}\" x2=\"{2}\" y2=\"{1}\" stroke=\"#333333\"/><text x=\"{3}\" y=\"{4}\" font-size=\"11\">{5}</text>",
            n(x + w),
            n(ty),
            n(x + w + 4.0),
            n(x + w + 6.0),
            n(ty + 4.0),
            label
        );
    }
    let _ = write!(
        out,
        "<text x=\"{}\" y=\"{}\" font-size=\"10\">{}</text></g>",
        n(x - 6.0),
        n(y + h + 14.0),
        match scale.kind {
            ScaleKind::Linear => "linear",
            ScaleKind::Log10 => "log scale",
        }
    );
}

/// One curve of a line chart.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    /// `#rrggbb`.
    pub color: String,
    pub points: Vec<[f64; 2]>,
}

#[derive(Debug, Clone)]
pub struct LineChart<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub series: &'a [Series],
    /// Plot log₁₀ of the values (values ≤ 0 break the line).
    pub log_y: bool,
    /// Name each series in a legend (off for many series).
    pub legend: bool,
}

const LINE_W: f64 = 520.0;
const LINE_H: f64 = 300.0;

/// Draws a line chart (see [`LineChart`]).
pub fn line_chart(c: &LineChart) -> String {
    let mut out = String::new();
    svg_open(&mut out, LINE_W, LINE_H, c.title);
    let (left, right, top, bottom) = (62.0, if c.legend { 90.0 } else { 16.0 }, 28.0, 44.0);
    let (pw, ph) = (LINE_W - left - right, LINE_H - top - bottom);
    let map_y = |v: f64| {
        if c.log_y {
            if v > 0.0 { v.log10() } else { f64::NAN }
        } else {
            v
        }
    };
    let usable = |p: &[f64; 2]| p[0].is_finite() && map_y(p[1]).is_finite();
    let all = || {
        c.series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|p| usable(p))
    };
    let (x0, x1) = range(all().map(|p| p[0]));
    let (y0, y1) = range(all().map(|p| map_y(p[1])));
    let pad = 0.05 * (y1 - y0);
    let (y0, y1) = (y0 - pad, y1 + pad);
    let px = |x: f64| left + (x - x0) / (x1 - x0) * pw;
    let py = |y: f64| top + ph - (y - y0) / (y1 - y0) * ph;
    let _ = write!(
        out,
        "<text x=\"{}\" y=\"18\" font-weight=\"bold\">{}</text>",
        n(left),
        escape(c.title)
    );
    let y_label = if c.log_y {
        format!("log₁₀ {}", c.y_label)
    } else {
        c.y_label.to_string()
    };
    axes(
        &mut out,
        (left, top, pw, ph),
        (x0, x1),
        (y0, y1),
        &px,
        &py,
        c.x_label,
        &y_label,
    );
    for s in c.series {
        let mut runs: Vec<Vec<[f64; 2]>> = vec![Vec::new()];
        for p in &s.points {
            if usable(p) {
                if let Some(run) = runs.last_mut() {
                    run.push([px(p[0]), py(map_y(p[1]))]);
                }
            } else if runs.last().is_some_and(|r| !r.is_empty()) {
                runs.push(Vec::new());
            }
        }
        let _ = write!(out, "<g><title>{}</title>", escape(&s.name));
        for run in runs.iter().filter(|r| !r.is_empty()) {
            if run.len() == 1 {
                let _ = write!(
                    out,
                    "<circle cx=\"{}\" cy=\"{}\" r=\"2\" fill=\"{}\"/>",
                    n(run[0][0]),
                    n(run[0][1]),
                    s.color
                );
                continue;
            }
            let pts: Vec<String> = run
                .iter()
                .map(|p| format!("{},{}", n(p[0]), n(p[1])))
                .collect();
            let _ = write!(
                out,
                "<polyline fill=\"none\" stroke=\"{}\" stroke-width=\"1.4\" points=\"{}\"/>",
                s.color,
                pts.join(" ")
            );
        }
        out.push_str("</g>");
    }
    if c.legend {
        let _ = write!(out, "<g class=\"legend\">");
        for (i, s) in c.series.iter().enumerate().take(16) {
            let y = top + 8.0 + 16.0 * i as f64;
            let x = LINE_W - right + 10.0;
            let _ = write!(
                out,
                "<line x1=\"{0}\" y1=\"{1}\" x2=\"{2}\" y2=\"{1}\" stroke=\"{3}\" stroke-width=\"2\"/><text x=\"{4}\" y=\"{5}\" font-size=\"11\">{6}</text>",
                n(x),
                n(y),
                n(x + 16.0),
                s.color,
                n(x + 20.0),
                n(y + 4.0),
                escape(&s.name)
            );
        }
        out.push_str("</g>");
    }
    out.push_str("</svg>");
    out
}

/// One bar of a bar chart.
#[derive(Debug, Clone, PartialEq)]
pub struct Bar {
    /// Under the bar (a sensor id).
    pub label: String,
    pub value: f64,
    /// `#rrggbb`.
    pub color: String,
    /// Shown when the pointer rests on the bar (an SVG `<title>`).
    pub tooltip: String,
}

/// A horizontal dashed line across a bar chart (a threshold).
#[derive(Debug, Clone, PartialEq)]
pub struct Level {
    pub value: f64,
    pub label: String,
    /// `#rrggbb`.
    pub color: String,
}

#[derive(Debug, Clone)]
pub struct BarChart<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub bars: &'a [Bar],
    pub levels: &'a [Level],
}

const BAR_W: f64 = 1040.0;
const BAR_H: f64 = 260.0;

/// Draws a bar chart from zero (see [`BarChart`]); non-finite values draw no bar.
pub fn bar_chart(c: &BarChart) -> String {
    let mut out = String::new();
    svg_open(&mut out, BAR_W, BAR_H, c.title);
    let (left, right, top, bottom) = (62.0, 150.0, 28.0, 44.0);
    let (pw, ph) = (BAR_W - left - right, BAR_H - top - bottom);
    // Scaled to the bars, not to the levels: drifts a hundred times under the warning level
    // were flat lines on a scale drawn to the level. The scale goes down to a twentieth of the
    // lowest level (smaller bars are noise against it) and the levels above it are named at
    // its top.
    let top_bar = c
        .bars
        .iter()
        .map(|b| b.value)
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max);
    let lowest_level = c
        .levels
        .iter()
        .map(|l| l.value)
        .filter(|v| v.is_finite() && *v > 0.0)
        .fold(f64::INFINITY, f64::min);
    let floor = if lowest_level.is_finite() {
        lowest_level / 20.0
    } else {
        0.0
    };
    let top_value = (top_bar * 1.05).max(floor);
    let y1 = nice_ceil(if top_value > 0.0 { top_value } else { 1.0 });
    let slot = pw / c.bars.len().max(1) as f64;
    let py = |y: f64| top + ph - y / y1 * ph;
    let _ = write!(
        out,
        "<text x=\"{}\" y=\"18\" font-weight=\"bold\">{}</text>",
        n(left),
        escape(c.title)
    );
    let _ = write!(
        out,
        "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#666666\"/>",
        n(left),
        n(top),
        n(pw),
        n(ph)
    );
    let yt = nice_ticks(0.0, y1, 5);
    let ys = if yt.len() > 1 { yt[1] - yt[0] } else { 1.0 };
    for v in &yt {
        let _ = write!(
            out,
            "<line x1=\"{0}\" y1=\"{1}\" x2=\"{2}\" y2=\"{1}\" stroke=\"#e4e6ea\"/><text x=\"{3}\" y=\"{4}\" text-anchor=\"end\">{5}</text>",
            n(left),
            n(py(*v)),
            n(left + pw),
            n(left - 5.0),
            n(py(*v) + 4.0),
            tick_label(*v, ys)
        );
    }
    let _ = write!(
        out,
        "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{}</text>",
        n(left + pw / 2.0),
        n(top + ph + 34.0),
        escape(c.x_label)
    );
    let _ = write!(
        out,
        "<text x=\"14\" y=\"{0}\" text-anchor=\"middle\" transform=\"rotate(-90 14 {0})\">{1}</text>",
        n(top + ph / 2.0),
        escape(c.y_label)
    );
    for (i, b) in c.bars.iter().enumerate() {
        let x = left + slot * i as f64;
        let _ = write!(
            out,
            "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\" font-size=\"10\">{}</text>",
            n(x + slot / 2.0),
            n(top + ph + 13.0),
            escape(&b.label)
        );
        if !b.value.is_finite() {
            continue;
        }
        let h = (b.value.max(0.0) / y1 * ph).min(ph);
        let _ = write!(
            out,
            "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"{}\"><title>{}</title></rect>",
            n(x + slot * 0.15),
            n(top + ph - h),
            n(slot * 0.7),
            n(h),
            b.color,
            escape(&b.tooltip)
        );
        // Each bar's value over it, where a label fits: a bar of a pixel still says its size.
        if slot >= 22.0 {
            let _ = write!(
                out,
                "<text class=\"bar-value\" x=\"{}\" y=\"{}\" text-anchor=\"middle\" font-size=\"9\" fill=\"#4a505a\">{}</text>",
                n(x + slot / 2.0),
                n((top + ph - h - 3.0).max(top + 9.0)),
                tick_label(b.value, ys / 10.0)
            );
        }
    }
    let above: Vec<String> = c
        .levels
        .iter()
        .filter(|l| l.value.is_finite() && l.value > y1)
        .map(|l| escape(&l.label))
        .collect();
    if !above.is_empty() {
        // One line each: the margin right of the plot holds about 20 characters.
        let _ = write!(
            out,
            "<text class=\"levels-above\" x=\"{}\" y=\"{}\" font-size=\"11\" fill=\"#4a505a\">above the scale:",
            n(left + pw + 6.0),
            n(top + 10.0)
        );
        for label in &above {
            let _ = write!(
                out,
                "<tspan x=\"{}\" dy=\"14\">{label}</tspan>",
                n(left + pw + 6.0)
            );
        }
        out.push_str("</text>");
    }
    for l in c
        .levels
        .iter()
        .filter(|l| l.value.is_finite() && l.value <= y1)
    {
        let y = py(l.value);
        let _ = write!(
            out,
            "<line x1=\"{0}\" y1=\"{1}\" x2=\"{2}\" y2=\"{1}\" stroke=\"{3}\" stroke-dasharray=\"5 3\"/><text x=\"{4}\" y=\"{5}\" font-size=\"11\" fill=\"{3}\">{6}</text>",
            n(left),
            n(y),
            n(left + pw),
            l.color,
            n(left + pw + 6.0),
            n(y + 4.0),
            escape(&l.label)
        );
    }
    out.push_str("</svg>");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every number in an attribute of the figure parses as a finite number.
    fn assert_finite_coordinates(svg: &str) {
        assert!(!svg.contains("NaN"), "NaN written: {svg}");
        assert!(!svg.contains("inf"), "infinity written: {svg}");
        for attr in [
            " x=\"",
            " y=\"",
            " cx=\"",
            " cy=\"",
            " x1=\"",
            " y2=\"",
            " width=\"",
            " height=\"",
        ] {
            for part in svg.split(attr).skip(1) {
                let value = part.split('"').next().unwrap();
                let v: f64 = value
                    .parse()
                    .unwrap_or_else(|_| panic!("{attr}{value}: not a number"));
                assert!(v.is_finite());
            }
        }
        for part in svg.split(" points=\"").skip(1) {
            for pair in part.split('"').next().unwrap().split(' ') {
                for v in pair.split(',') {
                    assert!(v.parse::<f64>().unwrap().is_finite(), "{pair}");
                }
            }
        }
    }

    fn point(x: f64, y: f64, value: f64) -> ScatterPoint {
        ScatterPoint {
            x,
            y,
            value,
            label: format!("at {x}, {y}: {value} mm"),
        }
    }

    #[test]
    fn a_scatter_skips_non_finite_points_and_has_its_legend() {
        let points = [
            point(-40.0, 10.0, 0.5),
            point(20.0, -30.0, 2.5),
            point(f64::NAN, 0.0, 1.0),
            point(0.0, f64::INFINITY, 1.0),
            point(5.0, 5.0, f64::NAN),
            point(30.0, 30.0, 1.2),
        ];
        let scale = ColorScale::linear_from_zero(points.iter().map(|p| p.value), "3-D error, mm");
        assert_eq!((scale.min, scale.max), (0.0, 2.5));
        let svg = scatter(&Scatter {
            title: "after <calibration> & more",
            x_label: "x (mm)",
            y_label: "z (mm)",
            y_down: true,
            points: &points,
            context: &[[0.0, 0.0], [f64::NAN, 1.0]],
            context_label: "sensors",
            scale: &scale,
            radius: 5.0,
        });
        assert!(svg.starts_with("<svg xmlns=\"http://www.w3.org/2000/svg\""));
        assert!(svg.ends_with("</svg>"));
        assert_finite_coordinates(&svg);
        // Three drawable points, each with its hover label.
        assert_eq!(svg.matches("<circle").count(), 3);
        assert!(svg.contains("<title>at 20, -30: 2.5 mm</title>"));
        // The colour legend: its label, its bar and the scale's ends.
        assert!(svg.contains("<g class=\"legend\">"));
        assert!(svg.contains("3-D error, mm"));
        assert!(
            svg.contains(">2.5</text>") && svg.contains(">0.0</text>"),
            "{svg}"
        );
        // Text is escaped.
        assert!(svg.contains("after &lt;calibration&gt; &amp; more"));
        assert!(!svg.contains("<calibration>"));
        // The largest error is red, the smallest green-ish.
        assert!(svg.contains(&format!("fill=\"{}\"", ramp(1.0))));
    }

    #[test]
    fn a_log_scale_fits_the_values_and_skips_non_positive_ones() {
        let scale = ColorScale::log_range([0.03, 0.5, 7.0, 0.0, f64::NAN], "σ, mm");
        assert_eq!(scale.kind, ScaleKind::Log10);
        assert_eq!((scale.min, scale.max), (0.03, 7.0));
        assert_eq!(scale.fraction(0.0), None);
        assert_eq!(scale.fraction(f64::NAN), None);
        assert_eq!(scale.fraction(0.03), Some(0.0));
        assert_eq!(scale.fraction(7.0), Some(1.0));
        let mid = (0.03f64 * 7.0).sqrt();
        assert!((scale.fraction(mid).unwrap() - 0.5).abs() < 1e-9);
        let points = [point(0.0, 0.0, 0.0), point(1.0, 1.0, 0.5)];
        let svg = scatter(&Scatter {
            title: "map",
            x_label: "x",
            y_label: "z",
            y_down: false,
            points: &points,
            context: &[],
            context_label: "",
            scale: &scale,
            radius: 4.0,
        });
        assert_finite_coordinates(&svg);
        assert_eq!(svg.matches("<circle").count(), 1);
        assert!(svg.contains("log scale"));
        for label in [">0.03<", ">0.1<", ">0.3<", ">1<", ">3<"] {
            assert!(svg.contains(label), "{label} missing");
        }
    }

    #[test]
    fn a_line_chart_breaks_at_non_finite_values() {
        let series = [
            Series {
                name: "cost".into(),
                color: "#3d8bd9".into(),
                points: vec![
                    [0.0, 100.0],
                    [1.0, 10.0],
                    [2.0, f64::NAN],
                    [3.0, 1.0],
                    [4.0, 0.5],
                    [5.0, -1.0],
                ],
            },
            Series {
                name: "empty".into(),
                color: "#000000".into(),
                points: vec![[f64::NAN, f64::NAN]],
            },
        ];
        let svg = line_chart(&LineChart {
            title: "Total cost",
            x_label: "iteration",
            y_label: "counts²",
            series: &series,
            log_y: true,
            legend: true,
        });
        assert_finite_coordinates(&svg);
        // Two runs: [0, 1] and [3, 4]; the negative value is not drawn on a log axis.
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert!(svg.contains("log₁₀ counts²"));
        assert!(svg.contains("<g class=\"legend\">") && svg.contains(">cost</text>"));
    }

    #[test]
    fn ticks_and_decimation() {
        assert_eq!(nice_ticks(0.0, 1.0, 5), vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0]);
        assert_eq!(nice_ceil(3.7), 5.0);
        assert_eq!(nice_ceil(0.0), 1.0);
        assert_eq!(tick_label(2.5, 0.5), "2.5");
        assert_eq!(tick_label(-100.0, 50.0), "-100");
        let points: Vec<[f64; 2]> = (0..10_000).map(|i| [i as f64, (i % 97) as f64]).collect();
        let d = crate::curve::decimate(points, 100);
        assert!(d.len() <= 202, "{}", d.len());
        assert!(d.iter().any(|p| p[1] == 96.0) && d.iter().any(|p| p[1] == 0.0));
        assert!(d.windows(2).all(|w| w[0][0] <= w[1][0]));
    }

    #[test]
    fn a_bar_chart_draws_finite_bars_and_its_levels() {
        let bars: Vec<Bar> = [0.3, 3.1, f64::NAN, 0.0]
            .iter()
            .enumerate()
            .map(|(i, &value)| Bar {
                label: format!("{}", i + 1),
                value,
                color: "#3d8bd9".into(),
                tooltip: format!("sensor {} <x>", i + 1),
            })
            .collect();
        let levels = [Level {
            value: 1.3,
            label: "fail 1.3 µT".into(),
            color: "#a0282a".into(),
        }];
        let svg = bar_chart(&BarChart {
            title: "drift",
            x_label: "sensor",
            y_label: "µT",
            bars: &bars,
            levels: &levels,
        });
        assert_finite_coordinates(&svg);
        // The frame and three bars (the NaN draws none, the 0 a flat one).
        assert_eq!(svg.matches("<rect").count(), 1 + 1 + 3);
        assert!(svg.contains("sensor 2 &lt;x&gt;"));
        assert!(svg.contains("stroke-dasharray=\"5 3\"") && svg.contains("fail 1.3 µT"));
        // The tallest bar fits under the top of the frame.
        let heights: Vec<f64> = svg
            .split(" height=\"")
            // The <svg>, its background and the frame come first.
            .skip(3)
            .map(|p| p.split('"').next().unwrap().parse().unwrap())
            .collect();
        assert!(
            heights.iter().all(|&h| h <= BAR_H - 28.0 - 44.0),
            "{heights:?}"
        );
    }

    /// Drifts ten times under the warning level are drawn to a scale that shows them
    /// (they were flat on one drawn to the levels), with their values, and the levels above
    /// the scale are named at its top.
    #[test]
    fn small_bars_get_a_scale_of_their_own_and_the_levels_above_it_are_named() {
        let bars: Vec<Bar> = [0.03, 0.09, 0.05]
            .iter()
            .enumerate()
            .map(|(i, &value)| Bar {
                label: format!("{}", i + 1),
                value,
                color: "#3d8bd9".into(),
                tooltip: String::new(),
            })
            .collect();
        let levels = [
            Level {
                value: 1.0,
                label: "warn 1.000 µT".into(),
                color: "#d9962b".into(),
            },
            Level {
                value: 2.0,
                label: "fail 2.000 µT".into(),
                color: "#a0282a".into(),
            },
        ];
        let svg = bar_chart(&BarChart {
            title: "drift",
            x_label: "sensor",
            y_label: "µT",
            bars: &bars,
            levels: &levels,
        });
        assert_finite_coordinates(&svg);
        let heights: Vec<f64> = svg
            .split(" height=\"")
            // What comes before the <svg>, the <svg>, its background and the frame.
            .skip(4)
            .map(|p| p.split('"').next().unwrap().parse().unwrap())
            .collect();
        let plot_h = BAR_H - 28.0 - 44.0;
        // The tallest bar takes most of the plot's height.
        assert!(
            heights.iter().cloned().fold(0.0, f64::max) > 0.5 * plot_h,
            "{heights:?}"
        );
        assert!(
            svg.contains("above the scale:<tspan")
                && svg.contains(">warn 1.000 µT</tspan>")
                && svg.contains(">fail 2.000 µT</tspan>"),
            "{svg}"
        );
        assert!(
            !svg.contains("stroke-dasharray"),
            "no level line inside the scale"
        );
        assert!(svg.contains(">0.030<") && svg.contains(">0.090<"), "{svg}");
        // The scale has a minimum: bars of nothing are not blown up to the full height.
        let zero: Vec<Bar> = bars
            .iter()
            .map(|b| Bar {
                value: 1e-6,
                ..b.clone()
            })
            .collect();
        let svg = bar_chart(&BarChart {
            bars: &zero,
            ..BarChart {
                title: "drift",
                x_label: "sensor",
                y_label: "µT",
                bars: &[],
                levels: &levels,
            }
        });
        let heights: Vec<f64> = svg
            .split(" height=\"")
            // What comes before the <svg>, the <svg>, its background and the frame.
            .skip(4)
            .map(|p| p.split('"').next().unwrap().parse().unwrap())
            .collect();
        assert!(heights.iter().all(|&h| h < 1.0), "{heights:?}");
    }

    #[test]
    fn escaping() {
        assert_eq!(
            escape("<script>alert('x') & \"y\"</script>"),
            "&lt;script&gt;alert(&#39;x&#39;) &amp; &quot;y&quot;&lt;/script&gt;"
        );
    }
}

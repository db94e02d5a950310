//! The report page: one HTML document with its style sheet, tables and SVG figures inline. The
//! markup is maud's `html!`, which escapes every spliced value, so all text from the session,
//! the rig and the bundle is HTML-escaped unless it is marked `PreEscaped` (only the style
//! sheet and the SVG figures, which `svg.rs` writes and escapes itself). No script, no external
//! file; printing puts each section on its own page and keeps figures whole.

use maud::{Markup, PreEscaped, Render, html};

use super::svg::{self, ColorScale, LineChart, Scatter, ScatterPoint, Series};
use super::{MM_PER_M, Outcome, ReportData};
use magcal_core::calibration::{FitOptions, Method, RobustLoss};
use magcal_core::evaluation::{
    CramerRaoMap, CrossValidation, ErrorSummary, Evaluation, EvaluationSet, ModelEvaluation,
};
use magcal_core::health::Severity;
use magcal_core::rig::Readout;

/// The section headings, in page order (each is an `<h2>` with the id beside it).
pub const SECTIONS: [(&str, &str); 10] = [
    ("session", "Session"),
    ("rig", "Rig"),
    ("fit", "Fit method and settings"),
    ("left-out", "Left out or down-weighted"),
    ("before-after", "Localization before and after calibration"),
    ("error-maps", "Error maps per height"),
    (
        "cross-validation",
        "Cross-validation (leave one height out)",
    ),
    ("cramer-rao", "Cramér–Rao map"),
    ("sensors", "Per-sensor results"),
    ("convergence", "Convergence"),
];

const STYLE: &str = r#"
:root { color-scheme: light; }
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif;
  margin: 0 auto; max-width: 1120px; padding: 18px 28px 40px; color: #1d2128; line-height: 1.42; background: #fff; }
h1 { font-size: 25px; margin: 6px 0 4px; }
h2 { font-size: 20px; border-bottom: 2px solid #3d8bd9; padding-bottom: 3px; margin: 30px 0 10px; }
h3 { font-size: 16px; margin: 18px 0 6px; }
p { margin: 6px 0; }
.meta { color: #4a505a; }
.headline { background: #eef5fc; border-left: 4px solid #3d8bd9; padding: 8px 12px; margin: 10px 0; }
nav.toc { columns: 2; font-size: 14px; margin: 8px 0 4px; }
nav.toc a { color: #2a6bb0; text-decoration: none; }
table { border-collapse: collapse; margin: 8px 0 10px; font-size: 13px; }
th, td { border: 1px solid #d3d7dd; padding: 3px 8px; text-align: right; vertical-align: top; }
th { background: #f1f3f6; font-weight: 600; }
th.l, td.l { text-align: left; }
table.kv th { text-align: left; width: 11em; }
table.kv td { text-align: left; }
td.notes { white-space: pre-wrap; max-width: 760px; }
tr.after td { background: #f4faf6; }
td.no { color: #a0282a; }
.badge { display: inline-block; font-size: 12px; font-weight: 600; padding: 1px 7px; border-radius: 9px; margin-left: 6px; vertical-align: 2px; }
.badge.honest { background: #dff3e6; color: #1f6b3c; }
.badge.optimistic { background: #fcebd0; color: #8a4f00; }
.note { color: #4a505a; font-size: 13px; }
.warn { color: #8a4f00; }
ul.lines { margin: 4px 0; padding-left: 20px; font-size: 13px; }
.figs { display: flex; flex-wrap: wrap; gap: 14px; align-items: flex-start; }
figure { margin: 0; flex: 1 1 440px; max-width: 545px; break-inside: avoid; page-break-inside: avoid; }
figure.small { flex: 1 1 300px; max-width: 360px; }
figcaption { font-size: 12px; color: #4a505a; margin-top: 2px; }
svg.figure { width: 100%; height: auto; display: block; border: 1px solid #e4e6ea; }
.table-wrap { overflow-x: auto; }
@page { size: A4; margin: 12mm; }
@media print {
  body { max-width: none; padding: 0; font-size: 12px; }
  nav.toc { display: none; }
  section { break-before: page; page-break-before: always; }
  section.first { break-before: auto; page-break-before: auto; }
  h2, h3 { break-after: avoid; page-break-after: avoid; }
  figure { flex: 1 1 46%; max-width: 49%; }
  figure.small { flex: 1 1 31%; max-width: 32.5%; }
  table { font-size: 10.5px; }
  tr, .headline { break-inside: avoid; page-break-inside: avoid; }
  thead { display: table-header-group; }
  .table-wrap { overflow: visible; }
  a { color: inherit; text-decoration: none; }
}
"#;

/// A number with `d` decimals, or "—" when there is none.
fn f(v: f64, d: usize) -> String {
    if v.is_finite() {
        format!("{v:.d$}")
    } else {
        "—".into()
    }
}

/// A row of a key–value table; `value` is escaped unless it is already markup.
fn kv(key: &str, value: impl Render) -> Markup {
    html! { tr { th { (key) } td { (value) } } }
}

/// Whether the report is on a freehand fit (SPEC §6.2): poses estimated, no platform.
fn freehand(data: &ReportData) -> bool {
    data.source.bundle.frame.is_some()
}

/// The section headings of this report: [`SECTIONS`], a freehand fit's without the
/// platform's heights (a freehand recording has none) and with its frame.
fn sections(data: &ReportData) -> [(&'static str, &'static str); 10] {
    let mut out = SECTIONS;
    if freehand(data) {
        for (id, title) in out.iter_mut() {
            *title = match *id {
                "fit" => "Fit method and frame",
                "error-maps" => "Error maps",
                "cross-validation" => "Cross-validation",
                _ => *title,
            };
        }
    }
    out
}

/// Section `index` of [`sections`] around `body`.
fn section(data: &ReportData, index: usize, body: Markup) -> Markup {
    let (id, title) = sections(data)[index];
    html! {
        section id=(id) class=[(index == 0).then_some("first")] {
            h2 { (title) }
            (body)
        }
    }
}

/// A figure drawn by `svg.rs`, which escapes its own text.
fn figure_svg(svg: String) -> PreEscaped<String> {
    PreEscaped(svg)
}

/// The report page for `data`.
pub fn render(data: &ReportData) -> String {
    let page = html! {
        // The doctype on its own line, as the page has always begun.
        (PreEscaped("<!DOCTYPE html>\n"))
        html lang="en" {
            head {
                meta charset="utf-8";
                meta name="viewport" content="width=device-width, initial-scale=1";
                title { "magcal report — " (data.source.meta.name) }
                // Style sheet text, not markup: written as it is.
                style { (PreEscaped(STYLE)) }
            }
            body {
                (header(data))
                (session(data))
                (rig(data))
                (fit(data))
                (left_out(data))
                (before_after(data))
                (error_maps(data))
                (cross_validation(data))
                (cramer_rao(data))
                (sensors(data))
                (convergence(data))
            }
        }
    };
    let mut out = page.into_string();
    out.push('\n');
    out
}

fn header(data: &ReportData) -> Markup {
    let headline = data.evaluation.done().and_then(|all| all.headline());
    html! {
        header {
            h1 { "Calibration report — " (data.source.meta.name) }
            p.meta {
                (data.source.bundle_label) " · rig " (data.source.rig.name) " · "
                (data.source.bundle.method) " · report made " (data.generated)
            }
            @if let Some(e) = headline {
                p.headline {
                    b { (e.set.heading().0) }
                    ": mean 3-D position error " (f(e.before.summary.mean_position_3d_mm, 2))
                    " mm before calibration, "
                    b { (f(e.after.summary.mean_position_3d_mm, 2)) " mm after" }
                    " (max " (f(e.after.summary.max_position_3d_mm, 2)) " mm); direction "
                    (f(e.before.summary.mean_direction_deg, 2)) "° before, "
                    b { (f(e.after.summary.mean_direction_deg, 2)) "° after" }
                    ", over " (e.after.summary.points) " poses."
                }
            }
            nav.toc {
                @for (i, (id, title)) in sections(data).iter().enumerate() {
                    div { (i + 1) ". " a href={ "#" (id) } { (title) } }
                }
            }
        }
    }
}

fn session(data: &ReportData) -> Markup {
    let m = &data.source.meta;
    let baselines = if data.baselines == 1 {
        "baseline"
    } else {
        "baselines"
    };
    section(
        data,
        0,
        html! {
            table.kv {
                (kv("Name", &m.name))
                (kv("Operator", &m.operator))
                tr { th { "Notes" } td.notes { (m.notes) } }
                (kv("Created", &m.created))
                (kv("Source", &m.source))
                (kv("Folder", data.source.session_dir.display().to_string()))
                (kv("Protocol", &data.source.protocol_name))
                (kv("Captures used", if freehand(data) {
                    // A freehand fit's `pose` rows are its anchors, placed on the platform.
                    format!(
                        "{} {baselines}, {} freehand frames, {} anchor poses, {} held-out test captures",
                        data.baselines, data.freehand, data.poses, data.tests
                    )
                } else {
                    format!(
                        "{} {baselines}, {} calibration poses{}, {} held-out test captures",
                        data.baselines,
                        data.poses,
                        if data.freehand > 0 {
                            format!(", {} freehand frames", data.freehand)
                        } else {
                            String::new()
                        },
                        data.tests
                    )
                }))
            }
            @if !data.source.session_warnings.is_empty() {
                p.warn { "Found when the session was opened:" }
                ul.lines {
                    @for w in &data.source.session_warnings { li { (w) } }
                }
            }
        },
    )
}

fn readout(readout: &Readout) -> Markup {
    match readout {
        Readout::Adc(adc) => html! {
            "ADC: " (adc.bits) " bits, V" sub { "ref" } " " (f(adc.vref_v, 2)) " V, zero "
            (f(adc.zero_v, 2)) " V, amplifier gain " (f(adc.gain, 1)) ", bridge "
            (f(adc.bridge_v, 2)) " V, " (f(adc.sensitivity_mv_per_v_per_gauss, 3)) " mV/V/G"
        },
        Readout::Microtesla { ut_per_count } => html! {
            "sensors report µT, carried as " (f(*ut_per_count, 4)) " µT per count around "
            (magcal_core::rig::MICROTESLA_ZERO_COUNTS) " counts"
        },
    }
}

fn rig(data: &ReportData) -> Markup {
    let rig = &data.source.rig;
    let millimetres = |values: &[f64]| {
        let list: Vec<String> = values.iter().map(|y| f(y * MM_PER_M, 1)).collect();
        format!("{} mm", list.join(", "))
    };
    let counts_per_ut = rig.readout.counts_per_tesla() * 1e-6;
    section(
        data,
        1,
        html! {
            table.kv {
                (kv("Name", &rig.name))
                (kv("Sensors", rig.sensor_count()))
                (kv("Sensor layers (y)", millimetres(&rig.layer_y_values())))
                (kv("Magnet moment", format!(
                    "{} A·m² (nominal; the fit holds the bundle's {} A·m² fixed)",
                    f(rig.magnet.moment_am2, 4),
                    f(data.source.bundle.moment_am2, 4)
                )))
                (kv("Magnet model", format!(
                    "{} (SPEC §3.1; the bundle was fitted with it)",
                    data.source.bundle.magnet.describe()
                )))
                (kv("Readout", readout(&rig.readout)))
                (kv("Offsets", magcal_core::bundle::describe_offsets(
                    &data.source.bundle,
                    counts_per_ut,
                )))
                (kv("Nominal gain k", format!("{} counts/µT", f(counts_per_ut, 3))))
                @if !freehand(data) {
                    (kv("Protocol heights (y)", millimetres(&data.source.heights_m)))
                }
            }
        },
    )
}

fn method_description(method: &str) -> &'static str {
    match Method::parse(method) {
        Some(Method::Joint) => {
            "joint: per sensor one Levenberg–Marquardt fit of position and the full gain matrix, the magnet poses taken as placed"
        }
        Some(Method::Paper) => {
            "paper: the paper's alternating scheme (k in closed form, position by LM, M by linear least squares) for a fixed number of iterations"
        }
        Some(Method::Bundle) => {
            "bundle: the sensors and the magnet poses refined together under the fixture's placement tolerance, with a robust loss, started from the joint fit"
        }
        None => "a method this version of magcal does not know",
    }
}

fn loss_name(loss: &RobustLoss) -> String {
    match *loss {
        RobustLoss::Squared => "squared (plain least squares)".into(),
        RobustLoss::Huber { k } => format!("Huber, k = {}", f(k, 3)),
        RobustLoss::Cauchy { c } => format!("Cauchy, c = {}", f(c, 3)),
    }
}

fn settings_rows(options: &FitOptions) -> Markup {
    match options.method {
        Method::Paper => kv("Iterations", options.iterations),
        Method::Joint => kv(
            "Solver",
            "Levenberg–Marquardt per sensor from the nominal values",
        ),
        Method::Bundle => {
            let b = &options.bundle;
            html! {
                (kv("Pose prior", format!(
                    "{} mm per axis, {}°",
                    f(b.prior_position_m * MM_PER_M, 2),
                    f(b.prior_angle_rad.to_degrees(), 2)
                )))
                (kv("Robust loss", loss_name(&b.loss)))
                (kv("Moment", if b.estimate_moment { "estimated" } else { "held at the rig's" }))
                (kv("Max iterations", b.max_iterations))
                (kv("Parameter σ", if b.covariance { "computed" } else { "not computed" }))
            }
        }
    }
}

fn fit(data: &ReportData) -> Markup {
    let b = &data.source.bundle;
    let fitted: Vec<f64> = b
        .sensors
        .iter()
        .filter(|s| s.fitted)
        .map(|s| s.residual_rms_counts)
        .collect();
    let misfit = if fitted.is_empty() {
        f64::NAN
    } else {
        (fitted.iter().map(|r| r * r).sum::<f64>() / fitted.len() as f64).sqrt()
    };
    // Residuals in the rig's unit: µT for a link that sends µT (SPEC §11.1).
    let unit = magcal_core::display_unit::DisplayUnit::of_rig(&data.source.rig);
    let residual = match (data.median_residual_rms_counts, &data.residual_failed) {
        (Some(m), _) => format!("median {} rms over the fitted sensors", unit.format(m, 3)),
        (None, Some(why)) => format!("not computed: {why}"),
        (None, None) => "not computed".into(),
    };
    let method = if freehand(data) {
        html! {
            b { "freehand" } " — every magnet pose estimated with the sensors ("
            (b.method) ": the bundle adjustment, each pose under a loose prior about where the nominal model located its frame), the frame the data cannot see fixed explicitly (SPEC §6.2)"
        }
    } else {
        html! { b { (b.method) } " — " (method_description(&b.method)) }
    };
    let input = html! {
        (b.input_digest.get(..16).unwrap_or(&b.input_digest)) " · "
        @match data.fit_is_current {
            Some(true) => "made on the session's current captures and exclusions",
            Some(false) => span.warn { "stale: the session's captures or exclusions changed since this fit" },
            None => "the session's current fit input could not be built",
        }
    };
    section(
        data,
        2,
        html! {
            table.kv {
                (kv("Bundle", &data.source.bundle_label))
                (kv("Method", method))
                (kv("Fitted", &b.created))
                (kv("Sensors fitted", format!("{} of {}", fitted.len(), b.sensors.len())))
                (kv("Residual", residual))
                (kv("Solver misfit", format!(
                    "{} rms over the fitted sensors (the solver's own, at its solution)",
                    unit.format(misfit, 3)
                )))
                (kv("Input", input))
                @if let Some(frame) = &b.frame {
                    (freehand_rows(frame, b.freehand.as_ref()))
                } @else {
                @match &data.options.fit_options {
                    Some(options) => (settings_rows(options)),
                    None => {
                        tr {
                            th { "Settings" }
                            td { "not recorded in the bundle; the cross-validation refits with the method's defaults:" }
                        }
                        (settings_rows(&FitOptions::with_method(
                            Method::parse(&b.method).unwrap_or_default(),
                        )))
                    }
                }
                }
            }
        },
    )
}

/// A freehand fit's rows (SPEC §6.2): its frame, the poses it used, their spread and the
/// sensors' uncertainty, as the fit said them, in place of a platform fit's settings (a pose
/// prior, a placement estimate), which it does not have.
fn freehand_rows(frame: &str, poses: Option<&magcal_core::bundle::FreehandPoses>) -> Markup {
    let Some(p) = poses else {
        return html! {
            (kv("Frame", frame))
            (kv("Poses", "not recorded in this bundle (made before freehand bundles kept them); `magcal fit` on the session says them"))
        };
    };
    let s = p.spread_std_m * MM_PER_M;
    html! {
        (kv("Frame", &p.frame_fix))
        (kv("Poses", format!(
            "{} of {} freehand frames located with the nominal model and used{}; every pose estimated with the sensors",
            p.poses_used,
            p.frames,
            if p.anchors > 0 {
                format!(", {} anchor poses placed on the platform", p.anchors)
            } else {
                String::new()
            }
        )))
        (kv("Spread", format!(
            "±{}, ±{}, ±{} mm (x, y, z, 1 σ of the poses' positions); directions' mean length {} (0: all round, 1: all alike)",
            f(s.x, 0),
            f(s.y, 0),
            f(s.z, 0),
            f(p.direction_mean_length, 2)
        )))
        (kv("Uncertainty", &p.uncertainty))
    }
}

fn item_table(rows: &[super::ItemRow], detail: &str) -> Markup {
    html! {
        table {
            thead { tr { th.l { "What" } th.l { (detail) } } }
            tbody {
                @for r in rows { tr { td.l { (r.what) } td.l { (r.detail) } } }
            }
        }
    }
}

fn left_out(data: &ReportData) -> Markup {
    section(
        data,
        3,
        html! {
            @let excluded_rows = data.source.bundle.freehand.as_ref().map_or(0, |f| f.excluded_rows);
            @if data.excluded.is_empty() && data.downweighted.is_empty() && excluded_rows == 0 {
                p { "The fit used every sensor, channel and pose at full weight." }
            }
            @if excluded_rows > 0 {
                p {
                    (excluded_rows) " rows of the freehand recording (frames or anchors) excluded by the operator: not located, not used (SPEC §6.2)."
                }
            }
            @if !data.excluded.is_empty() {
                h3 { "Excluded (" (data.excluded.len()) ")" }
                p.note { "Left out of the fit; excluded sensors keep their nominal values." }
                (item_table(&data.excluded, "Reason"))
            }
            @if !data.downweighted.is_empty() {
                h3 { "Down-weighted (" (data.downweighted.len()) ")" }
                p.note { "Trusted less by the robust loss (weight 1 = full)." }
                (item_table(&data.downweighted, "Weight"))
            }
            @if !data.source.excluded_channels.is_empty() {
                p.note {
                    "The operator's exclusions (" (data.source.excluded_channels.len())
                    " channels) are also left out of localization, before and after alike."
                }
            }
        },
    )
}

fn set_title(set: EvaluationSet) -> Markup {
    let (title, _) = set.heading();
    html! {
        (title)
        @match set {
            EvaluationSet::HeldOut => span.badge.honest { "held out" },
            EvaluationSet::CalibrationPoses => span.badge.optimistic { "optimistic" },
        }
    }
}

/// Held-out first, then the calibration poses.
fn sets_in_order(data: &ReportData) -> Vec<&Evaluation> {
    let mut sets: Vec<&Evaluation> = data
        .evaluation
        .done()
        .map(|all| all.iter().collect())
        .unwrap_or_default();
    sets.reverse();
    sets
}

fn summary_rows(label: &str, class: &str, s: &ErrorSummary) -> Markup {
    let p = s.mean_abs_position_mm;
    let d = s.mean_abs_direction_deg;
    html! {
        tr class=(class) {
            td.l { "position (mm)" } td.l { (label) }
            td { (f(p.x, 3)) } td { (f(p.y, 3)) } td { (f(p.z, 3)) }
            td { (f(s.mean_position_3d_mm, 3)) } td { (f(s.max_position_3d_mm, 3)) }
        }
        tr class=(class) {
            td.l { "direction (°)" } td.l { (label) }
            td { (f(d.x, 3)) } td { (f(d.y, 3)) } td { (f(d.z, 3)) }
            td { (f(s.mean_direction_deg, 3)) } td { (f(s.max_direction_deg, 3)) }
        }
    }
}

fn model_notes(label: &str, m: &ModelEvaluation) -> Markup {
    html! {
        li { (crate::evaluation_text::fixes_line(label, m)) }
        @for p in m.points.iter().filter(|p| !p.clipped_channels.is_empty()) {
            li {
                (label) ", capture " (p.capture_index + 1) ": left out clipped "
                (magcal_core::captures::channel_list(&p.clipped_channels, p.clipped_channels.len()))
            }
        }
        @for fail in &m.failures {
            li { (label) ", capture " (fail.capture_index + 1) ": " (fail.message) }
        }
    }
}

fn table_head() -> Markup {
    html! {
        thead {
            tr {
                th.l { "mean absolute error" } th.l { "model" } th { "x" } th { "y" } th { "z" }
                th { "3-D mean" } th { "3-D max" }
            }
        }
    }
}

/// What a section says when its computation was skipped or failed.
fn failure<T>(o: &Outcome<T>) -> Option<Markup> {
    match o {
        Outcome::Done(_) => None,
        Outcome::Skipped(why) => Some(html! { p.note { "Skipped: " (why) "." } }),
        Outcome::Failed(why) => Some(html! { p.warn { "Could not be computed: " (why) "." } }),
    }
}

fn before_after(data: &ReportData) -> Markup {
    section(
        data,
        4,
        html! {
            (failure(&data.evaluation).unwrap_or_default())
            p.note {
                "Every pose located from a cold start with the nominal rig (before) and the calibrated bundle (after), errors against the nominal poses. Direction per axis: asin |Δh|; 3-D: the angle between the directions."
            }
            @for e in sets_in_order(data) {
                h3 {
                    (set_title(e.set)) " — "
                    (e.before.summary.points.max(e.after.summary.points)) " poses"
                }
                p.note { (e.set.heading().1) }
                table {
                    (table_head())
                    tbody {
                        (summary_rows("before", "before", &e.before.summary))
                        (summary_rows("after", "after", &e.after.summary))
                    }
                }
                ul.lines {
                    (model_notes("before", &e.before))
                    (model_notes("after", &e.after))
                }
            }
        },
    )
}

/// The evaluated captures of `e` grouped by protocol height (within 1 mm), in evaluation
/// order; the rest in one group.
fn point_groups(e: &Evaluation, heights_m: &[f64]) -> Vec<(String, Vec<usize>)> {
    let held_out = e.set == EvaluationSet::HeldOut;
    let prefix = if held_out { "held-out test, " } else { "" };
    let mut groups: Vec<(String, Vec<usize>)> = heights_m
        .iter()
        .map(|h| (format!("{prefix}y = {:.0} mm", h * MM_PER_M), Vec::new()))
        .collect();
    let mut other = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    for p in e.after.points.iter().chain(&e.before.points) {
        if !seen.insert(p.capture_index) {
            continue;
        }
        let y = p.nominal.position_m.y;
        match heights_m.iter().position(|h| (h - y).abs() < 1e-3) {
            Some(g) => groups[g].1.push(p.capture_index),
            None => other.push(p.capture_index),
        }
    }
    groups.retain(|g| !g.1.is_empty());
    if !other.is_empty() {
        let title = match (groups.is_empty(), held_out) {
            (true, true) => "held-out test poses".to_string(),
            (true, false) => "all evaluated poses".to_string(),
            (false, _) => format!("{prefix}other heights"),
        };
        groups.push((title, other));
    }
    groups
}

fn map_points(m: &ModelEvaluation, captures: &[usize]) -> Vec<ScatterPoint> {
    captures
        .iter()
        .filter_map(|&c| m.points.iter().find(|p| p.capture_index == c))
        .map(|p| {
            let n = p.nominal.position_m * MM_PER_M;
            ScatterPoint {
                x: n.x,
                y: n.z,
                value: p.position_error_3d_mm,
                label: format!(
                    "capture {} at x {:.0}, y {:.0}, z {:.0} mm: {} mm, {}°{}",
                    p.capture_index + 1,
                    n.x,
                    n.y,
                    n.z,
                    f(p.position_error_3d_mm, 2),
                    f(p.direction_error_deg, 2),
                    if p.fix.converged {
                        ""
                    } else {
                        " (not converged)"
                    }
                ),
            }
        })
        .collect()
}

/// The rig's sensors in the maps' top view (x, z in mm).
fn sensors_top_view_mm(data: &ReportData) -> Vec<[f64; 2]> {
    data.source
        .rig
        .sensors
        .iter()
        .map(|s| [s.position_m.x * MM_PER_M, s.position_m.z * MM_PER_M])
        .collect()
}

/// One error map (a group's poses before or after) with its caption.
fn error_map(heading: &str, points: &[ScatterPoint], sensors: &[[f64; 2]]) -> Markup {
    let scale = ColorScale::linear_from_zero(points.iter().map(|p| p.value), "3-D error, mm");
    let svg = svg::scatter(&Scatter {
        title: heading,
        x_label: "x (mm)",
        y_label: "z (mm)",
        y_down: true,
        points,
        context: sensors,
        context_label: "sensor",
        scale: &scale,
        radius: 5.0,
    });
    let located = points.iter().map(|p| p.value).filter(|v| v.is_finite());
    let (sum, count) = located.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    html! {
        figure {
            (figure_svg(svg))
            figcaption {
                (heading) " — " (count) " poses located, mean " (f(sum / count.max(1) as f64, 2))
                " mm; colour scale 0–" (f(scale.max, 2)) " mm."
            }
        }
    }
}

fn error_maps(data: &ReportData) -> Markup {
    let sensors = sensors_top_view_mm(data);
    section(
        data,
        5,
        html! {
            (failure(&data.evaluation).unwrap_or_default())
            p.note {
                "Top view (x to the right, +z down, as in the workbench), one point per pose coloured by its 3-D position error; grey squares are the sensors' nominal positions. "
                b { "Before and after have their own linear colour scales" }
                " (each from 0 to its own largest error, see the legend beside each map), so the after map shows its structure; compare the numbers, not the colours. Rest the pointer on a point for its values."
            }
            @for e in sets_in_order(data) {
                h3 { (set_title(e.set)) }
                @for (title, captures) in point_groups(e, &data.source.heights_m) {
                    div.figs {
                        @for (label, m) in [("before", &e.before), ("after", &e.after)] {
                            (error_map(&format!("{title} — {label}"), &map_points(m, &captures), &sensors))
                        }
                    }
                }
            }
        },
    )
}

fn cv_row(label: &str, fitted: &str, s: &ErrorSummary) -> Markup {
    let p = s.mean_abs_position_mm;
    html! {
        tr {
            td.l { (label) } td { (s.points) } td { (fitted) }
            td { (f(p.x, 3)) } td { (f(p.y, 3)) } td { (f(p.z, 3)) }
            td { (f(s.mean_position_3d_mm, 3)) } td { (f(s.max_position_3d_mm, 3)) }
            td { (f(s.mean_direction_deg, 3)) } td { (s.converged) "/" (s.points) }
        }
    }
}

fn cv_table(cv: &CrossValidation) -> Markup {
    html! {
        table {
            thead {
                tr {
                    th.l { "held-out height" } th { "poses located" } th { "poses fitted" }
                    th { "pos x mm" } th { "pos y mm" } th { "pos z mm" } th { "3-D mean mm" }
                    th { "3-D max mm" } th { "dir mean °" } th { "converged" }
                }
            }
            tbody {
                @for fold in &cv.folds {
                    (cv_row(
                        &format!("y = {:.0} mm", fold.height_m * MM_PER_M),
                        &fold.poses_fitted.to_string(),
                        &fold.evaluation.summary,
                    ))
                }
                tr { td colspan="10" class="l" {} }
                (cv_row("all heights", "", &cv.summary))
            }
        }
    }
}

fn cross_validation(data: &ReportData) -> Markup {
    section(
        data,
        6,
        html! {
            @if freehand(data) {
                p.note {
                    "A freehand recording has no platform heights to leave out: its held-out test captures (section 5, when the session has them) are the poses the fit has not seen."
                }
            } @else {
                p.note {
                    "For every calibration height: fit on the other heights' poses (the session's fit input, exclusions applied, the bundle's method) and locate that height's poses with that fit, so every error here is on poses the fit has not seen."
                }
            }
            @match &data.cross_validation {
                Outcome::Done(cv) => (cv_table(cv)),
                other => (failure(other).unwrap_or_default()),
            }
        },
    )
}

fn layer_key(y_m: f64) -> i64 {
    (y_m * MM_PER_M).round() as i64
}

fn cramer_rao_row(label: &str, m: &CramerRaoMap) -> Markup {
    let ((pm, px), (dm, dx)) = m.median_and_max();
    html! {
        tr {
            td.l { (label) } td { (m.points.len()) }
            td { (f(pm * MM_PER_M, 4)) } td { (f(px * MM_PER_M, 4)) }
            td { (f(dm.to_degrees(), 4)) } td { (f(dx.to_degrees(), 4)) }
        }
    }
}

/// One height's Cramér–Rao map with its caption, on the scale shared by every height.
fn cramer_rao_figure(
    key: i64,
    layer: &CramerRaoMap,
    scale: &ColorScale,
    sensors: &[[f64; 2]],
) -> Markup {
    let points: Vec<ScatterPoint> = layer
        .points
        .iter()
        .map(|p| {
            let at = p.position_m * MM_PER_M;
            ScatterPoint {
                x: at.x,
                y: at.z,
                value: p.sigma_position_3d_m * MM_PER_M,
                label: format!(
                    "x {:.0}, y {:.0}, z {:.0} mm: σ3-D {} mm, σdir {}°",
                    at.x,
                    at.y,
                    at.z,
                    f(p.sigma_position_3d_m * MM_PER_M, 3),
                    f(p.sigma_direction_rad.to_degrees(), 3)
                ),
            }
        })
        .collect();
    let title = format!("Cramér–Rao σ3-D at y = {key} mm");
    let svg = svg::scatter(&Scatter {
        title: &title,
        x_label: "x (mm)",
        y_label: "z (mm)",
        y_down: true,
        points: &points,
        context: sensors,
        context_label: "sensor",
        scale,
        radius: 4.0,
    });
    html! {
        figure.small {
            (figure_svg(svg))
            figcaption {
                (title) " — " (points.len()) " grid points; log colour scale "
                (f(scale.min, 3)) "–" (f(scale.max, 3)) " mm."
            }
        }
    }
}

fn cramer_rao(data: &ReportData) -> Markup {
    let map: &CramerRaoMap = match &data.cramer_rao {
        Outcome::Done(map) => map,
        other => return section(data, 7, failure(other).unwrap_or_default()),
    };
    let mut keys: Vec<i64> = map
        .points
        .iter()
        .map(|p| layer_key(p.position_m.y))
        .collect();
    keys.sort_unstable();
    keys.dedup();
    let layer = |key: i64| CramerRaoMap {
        noise_counts: map.noise_counts,
        spacing_m: map.spacing_m,
        points: map
            .points
            .iter()
            .filter(|p| layer_key(p.position_m.y) == key)
            .copied()
            .collect(),
    };
    let scale = ColorScale::log_range(
        map.points.iter().map(|p| p.sigma_position_3d_m * MM_PER_M),
        "σ3-D, mm",
    );
    let sensors = sensors_top_view_mm(data);
    section(
        data,
        7,
        html! {
            p.note {
                "Expected 1-σ localization error of one frame with the calibrated array at "
                (f(map.noise_counts, 2)) " counts noise per channel (" (data.noise.describe())
                "), on a " (f(map.spacing_m * MM_PER_M, 0)) " mm grid of the working volume ("
                (map.points.len()) " points); per axis the RMS over the magnet pointing along x, y and z. One map per height, coloured by σ"
                sub { "3-D" } " on a " b { "logarithmic colour scale shared by every height" } "."
            }
            table {
                thead {
                    tr {
                        th.l { "height" } th { "points" }
                        th { "σ" sub { "3-D" } " median mm" } th { "σ" sub { "3-D" } " max mm" }
                        th { "σ" sub { "dir" } " median °" } th { "σ" sub { "dir" } " max °" }
                    }
                }
                tbody {
                    @for &key in &keys { (cramer_rao_row(&format!("y = {key} mm"), &layer(key))) }
                    (cramer_rao_row("all", map))
                }
            }
            div.figs {
                @for &key in &keys { (cramer_rao_figure(key, &layer(key), &scale, &sensors)) }
            }
        },
    )
}

fn sensors_head(any_std: bool) -> Markup {
    html! {
        thead {
            tr {
                th { "sensor" } th { "fitted" } th { "shift x mm" } th { "shift y mm" }
                th { "shift z mm" } th { "|shift| mm" }
                th { "k" sub { "x" } " counts/µT" } th { "k" sub { "y" } " counts/µT" }
                th { "k" sub { "z" } " counts/µT" }
                th { "residual counts rms" } th { "solver misfit counts rms" } th { "drift µT" }
                @if any_std {
                    th { "σ x mm" } th { "σ y mm" } th { "σ z mm" } th { "max σ gain counts/µT" }
                }
            }
        }
    }
}

fn sensor_row(s: &super::SensorRow, any_std: bool) -> Markup {
    let dash = || "—".to_string();
    let residual = match s.residual_rms_counts {
        Some(r) if s.fitted => f(r, 3),
        _ => dash(),
    };
    let misfit = if s.fitted {
        f(s.solver_misfit_rms_counts, 3)
    } else {
        dash()
    };
    let drift_class = match s.drift_status {
        Severity::Ok => None,
        Severity::Warn => Some("warn"),
        Severity::Fail => Some("no"),
    };
    html! {
        tr {
            td { (s.id) }
            td class=[(!s.fitted).then_some("no")] { @if s.fitted { "yes" } @else { "no" } }
            td { (f(s.shift_mm.x, 2)) } td { (f(s.shift_mm.y, 2)) } td { (f(s.shift_mm.z, 2)) }
            td { (f(s.shift_3d_mm, 2)) }
            td { (f(s.k_counts_per_ut.x, 3)) } td { (f(s.k_counts_per_ut.y, 3)) }
            td { (f(s.k_counts_per_ut.z, 3)) }
            td { (residual) } td { (misfit) }
            td class=[drift_class] { (s.drift_ut.map_or_else(dash, |d| f(d, 3))) }
            @if any_std {
                @match s.position_std_mm {
                    Some(p) => {
                        td { (f(p.x, 3)) } td { (f(p.y, 3)) } td { (f(p.z, 3)) }
                        td { (s.gain_std_max_counts_per_ut.map_or_else(dash, |g| f(g, 4))) }
                    }
                    None => { td { "—" } td { "—" } td { "—" } td { "—" } }
                }
            }
        }
    }
}

fn sensors(data: &ReportData) -> Markup {
    let nominal_k = data.source.rig.readout.counts_per_tesla() * 1e-6;
    let any_std = data.sensors.iter().any(|s| s.position_std_mm.is_some());
    section(
        data,
        8,
        html! {
            p.note {
                "Position shift = calibrated − nominal position (mm, world axes); k = the paper's sensitivity along the corrected world axes (counts/µT; nominal "
                (f(nominal_k, 3)) " counts/µT). " (magcal_core::health::RESIDUAL_DEFINITION)
                " It is the number the Health screen and " code { "magcal health" }
                " show. Solver misfit = the fit's own RMS misfit at its solution, as the bundle records it (for bundle adjustment at the poses it refined, so it can sit far below the residual): how well the fit converged, not how well the calibration explains the captures. σ = 1-σ uncertainties from the fit, when the method gives them. Sensors not fitted keep their nominal values."
                @if let Some(why) = &data.residual_failed {
                    " The residuals could not be computed: " (why) "."
                }
            }
            div.table-wrap {
                table {
                    (sensors_head(any_std))
                    tbody { @for s in &data.sensors { (sensor_row(s, any_std)) } }
                }
            }
            (drift(data))
        },
    )
}

const DRIFT_COLORS: [&str; 3] = ["#3d8bd9", "#d9962b", "#a0282a"];

/// The offsets' drift per sensor: the health check's sentence, its findings and a bar per
/// sensor with the warning and failure levels.
fn drift(data: &ReportData) -> Markup {
    let d = &data.drift;
    let chart = d.checked().then(|| {
        let bars: Vec<svg::Bar> = data
            .sensors
            .iter()
            .map(|s| svg::Bar {
                label: s.id.to_string(),
                value: s.drift_ut.unwrap_or(f64::NAN),
                color: DRIFT_COLORS[s.drift_status as usize].to_string(),
                tooltip: format!(
                    "sensor {}: drift {} µT ({})",
                    s.id,
                    s.drift_ut.map_or("—".into(), |v| f(v, 3)),
                    s.drift_status.as_str()
                ),
            })
            .collect();
        let mut levels = Vec::new();
        for (value, name, color) in [
            (d.median_ut, "median", "#4a505a"),
            (d.warn_above_ut, "warn", DRIFT_COLORS[1]),
            (d.fail_above_ut, "fail", DRIFT_COLORS[2]),
        ] {
            if let Some(v) = value {
                levels.push(svg::Level {
                    value: v,
                    label: format!("{name} {} µT", f(v, 3)),
                    color: color.to_string(),
                });
            }
        }
        svg::bar_chart(&svg::BarChart {
            title: "Offset drift per sensor",
            x_label: "sensor",
            y_label: "drift (µT)",
            bars: &bars,
            levels: &levels,
        })
    });
    html! {
        h3 { "Offset drift" }
        p { (d.describe()) }
        p.note { (magcal_core::health::DRIFT_DEFINITION) }
        @if !data.drift_findings.is_empty() {
            ul.lines {
                @for (severity, message) in &data.drift_findings {
                    li class=(if *severity == Severity::Fail { "no" } else { "warn" }) {
                        (severity.as_str()) ": " (message)
                    }
                }
            }
        }
        @if let Some(chart) = chart {
            div.figs {
                figure style="max-width: none; flex-basis: 100%" {
                    (figure_svg(chart))
                    figcaption {
                        "Each sensor's offset drift from the first baseline to the last (µT); dashed: the array's median and the levels above which a drift is flagged and fails."
                    }
                }
            }
        }
    }
}

/// At most this many points per convergence curve.
const CURVE_BUCKETS: usize = 300;

fn convergence(data: &ReportData) -> Markup {
    let history = &data.options.history;
    if history.is_empty() {
        return section(
            data,
            9,
            html! {
                p.note {
                    "No iteration history: a bundle does not keep it. The workbench's report includes it right after a fit; "
                    code { "magcal report --convergence" }
                    " refits the session with the bundle's method (" (data.source.bundle.method)
                    ") to draw it."
                }
            },
        );
    }
    let cost: Vec<[f64; 2]> = history
        .iter()
        .map(|r| [r.iteration as f64, r.total_cost])
        .collect();
    let cost_series = [Series {
        name: "total cost".into(),
        color: "#3d8bd9".into(),
        points: crate::curve::decimate(cost, CURVE_BUCKETS),
    }];
    let nominal: Vec<_> = data
        .source
        .rig
        .sensors
        .iter()
        .map(|s| s.position_m)
        .collect();
    let mut indices: Vec<usize> = history
        .iter()
        .flat_map(|r| r.sensor_indices.iter().copied())
        .collect();
    indices.sort_unstable();
    indices.dedup();
    let id_of = |i: usize| data.source.rig.sensors.get(i).map_or(i as u32, |s| s.id);
    let per_sensor = |value: &dyn Fn(usize, &magcal_core::calibration::SensorParams) -> f64| {
        indices
            .iter()
            .enumerate()
            .map(|(n, &i)| Series {
                name: format!("sensor {}", id_of(i)),
                color: svg::palette(n, indices.len()),
                points: crate::curve::decimate(
                    history
                        .iter()
                        .filter_map(|r| r.params_of(i).map(|p| [r.iteration as f64, value(i, p)]))
                        .collect(),
                    CURVE_BUCKETS,
                ),
            })
            .collect::<Vec<_>>()
    };
    let k_series = per_sensor(&|_, p| p.k.mean() * 1e-6);
    let shift_series = per_sensor(&|i, p| {
        nominal
            .get(i)
            .map_or(f64::NAN, |n| (p.position_m - n).norm() * MM_PER_M)
    });
    let few = indices.len() <= 12;
    let charts = [
        (
            "Total cost",
            "counts²",
            &cost_series[..],
            true,
            true,
            "Total cost over the fitted sensors against the iteration (log scale).".to_string(),
        ),
        (
            "Mean sensitivity k per sensor",
            "counts/µT",
            &k_series[..],
            false,
            few,
            format!("Mean of kx, ky, kz (counts/µT), one line per fitted sensor ({}); rest the pointer on a line for its sensor.", indices.len()),
        ),
        (
            "Position shift from nominal per sensor",
            "mm",
            &shift_series[..],
            false,
            few,
            "Distance of each sensor's estimate from its nominal position (mm), one line per fitted sensor.".to_string(),
        ),
    ];
    section(
        data,
        9,
        html! {
            @if !data.options.history_note.is_empty() {
                p.note { (data.options.history_note) }
            }
            div.figs {
                @for (title, unit, series, log_y, legend, caption) in charts {
                    figure {
                        (figure_svg(svg::line_chart(&LineChart {
                            title,
                            x_label: "iteration",
                            y_label: unit,
                            series,
                            log_y,
                            legend,
                        })))
                        figcaption { (caption) }
                    }
                }
            }
            p.note { (history.len()) " iterations recorded." }
        },
    )
}

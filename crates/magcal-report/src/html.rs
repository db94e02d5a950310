//! The report page: one HTML document with its style sheet, tables and SVG figures inline. All
//! text from the session, the rig and the bundle is HTML-escaped. No script, no external file;
//! printing puts each section on its own page and keeps figures whole.

use std::fmt::Write as _;

use super::svg::{self, ColorScale, LineChart, Scatter, ScatterPoint, Series, escape};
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

fn kv(out: &mut String, key: &str, value_html: &str) {
    let _ = write!(
        out,
        "<tr><th>{}</th><td>{value_html}</td></tr>",
        escape(key)
    );
}

fn section_open(out: &mut String, index: usize) {
    let (id, title) = SECTIONS[index];
    let _ = write!(
        out,
        "<section id=\"{id}\"{}><h2>{}</h2>",
        if index == 0 { " class=\"first\"" } else { "" },
        escape(title)
    );
}

/// The report page for `data`.
pub fn render(data: &ReportData) -> String {
    let mut out = String::with_capacity(256 * 1024);
    let name = &data.source.meta.name;
    let _ = write!(
        out,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>magcal report — {}</title><style>{STYLE}</style></head><body>",
        escape(name)
    );
    header(&mut out, data);
    session(&mut out, data);
    rig(&mut out, data);
    fit(&mut out, data);
    left_out(&mut out, data);
    before_after(&mut out, data);
    error_maps(&mut out, data);
    cross_validation(&mut out, data);
    cramer_rao(&mut out, data);
    sensors(&mut out, data);
    convergence(&mut out, data);
    out.push_str("</body></html>\n");
    out
}

fn header(out: &mut String, data: &ReportData) {
    let _ = write!(
        out,
        "<header><h1>Calibration report — {}</h1><p class=\"meta\">{} · rig {} · {} · report made {}</p>",
        escape(&data.source.meta.name),
        escape(&data.source.bundle_label),
        escape(&data.source.rig.name),
        escape(&data.source.bundle.method),
        escape(&data.generated)
    );
    if let Some(e) = data.evaluation.done().and_then(|all| all.headline()) {
        let (title, _) = e.set.heading();
        let _ = write!(
            out,
            "<p class=\"headline\"><b>{}</b>: mean 3-D position error {} mm before calibration, <b>{} mm after</b> (max {} mm); direction {}° before, <b>{}° after</b>, over {} poses.</p>",
            escape(title),
            f(e.before.summary.mean_position_3d_mm, 2),
            f(e.after.summary.mean_position_3d_mm, 2),
            f(e.after.summary.max_position_3d_mm, 2),
            f(e.before.summary.mean_direction_deg, 2),
            f(e.after.summary.mean_direction_deg, 2),
            e.after.summary.points
        );
    }
    out.push_str("<nav class=\"toc\">");
    for (i, (id, title)) in SECTIONS.iter().enumerate() {
        let _ = write!(
            out,
            "<div>{}. <a href=\"#{id}\">{}</a></div>",
            i + 1,
            escape(title)
        );
    }
    out.push_str("</nav></header>");
}

fn session(out: &mut String, data: &ReportData) {
    section_open(out, 0);
    let m = &data.source.meta;
    out.push_str("<table class=\"kv\">");
    kv(out, "Name", &escape(&m.name));
    kv(out, "Operator", &escape(&m.operator));
    let _ = write!(
        out,
        "<tr><th>Notes</th><td class=\"notes\">{}</td></tr>",
        escape(&m.notes)
    );
    kv(out, "Created", &escape(&m.created));
    kv(out, "Source", &escape(&m.source));
    kv(
        out,
        "Folder",
        &escape(&data.source.session_dir.display().to_string()),
    );
    kv(out, "Protocol", &escape(&data.source.protocol_name));
    kv(
        out,
        "Captures used",
        &format!(
            "{} {}, {} calibration poses, {} held-out test captures",
            data.baselines,
            if data.baselines == 1 {
                "baseline"
            } else {
                "baselines"
            },
            data.poses,
            data.tests
        ),
    );
    out.push_str("</table>");
    if !data.source.session_warnings.is_empty() {
        out.push_str(
            "<p class=\"warn\">Found when the session was opened:</p><ul class=\"lines\">",
        );
        for w in &data.source.session_warnings {
            let _ = write!(out, "<li>{}</li>", escape(w));
        }
        out.push_str("</ul>");
    }
    out.push_str("</section>");
}

fn rig(out: &mut String, data: &ReportData) {
    section_open(out, 1);
    let rig = &data.source.rig;
    let layers: Vec<String> = rig
        .layer_y_values()
        .iter()
        .map(|y| f(y * MM_PER_M, 1))
        .collect();
    let heights: Vec<String> = data
        .source
        .heights_m
        .iter()
        .map(|y| f(y * MM_PER_M, 1))
        .collect();
    out.push_str("<table class=\"kv\">");
    kv(out, "Name", &escape(&rig.name));
    kv(out, "Sensors", &rig.sensor_count().to_string());
    kv(
        out,
        "Sensor layers (y)",
        &format!("{} mm", escape(&layers.join(", "))),
    );
    kv(
        out,
        "Magnet moment",
        &format!(
            "{} A·m² (nominal; the fit holds the bundle's {} A·m² fixed)",
            f(rig.magnet.moment_am2, 4),
            f(data.source.bundle.moment_am2, 4)
        ),
    );
    kv(
        out,
        "Magnet model",
        &escape(&format!(
            "{} (SPEC §3.1; the bundle was fitted with it)",
            data.source.bundle.magnet.describe()
        )),
    );
    let readout = match &rig.readout {
        Readout::Adc(adc) => format!(
            "ADC: {} bits, V<sub>ref</sub> {} V, zero {} V, amplifier gain {}, bridge {} V, {} mV/V/G",
            adc.bits,
            f(adc.vref_v, 2),
            f(adc.zero_v, 2),
            f(adc.gain, 1),
            f(adc.bridge_v, 2),
            f(adc.sensitivity_mv_per_v_per_gauss, 3)
        ),
        Readout::Microtesla { ut_per_count } => format!(
            "sensors report µT, carried as {} µT per count around {} counts",
            f(*ut_per_count, 4),
            magcal_core::rig::MICROTESLA_ZERO_COUNTS
        ),
    };
    kv(out, "Readout", &readout);
    kv(
        out,
        "Offsets",
        &escape(&magcal_core::bundle::describe_offsets(
            &data.source.bundle,
            rig.readout.counts_per_tesla() * 1e-6,
        )),
    );
    kv(
        out,
        "Nominal gain k",
        &format!("{} counts/µT", f(rig.readout.counts_per_tesla() * 1e-6, 3)),
    );
    kv(
        out,
        "Protocol heights (y)",
        &format!("{} mm", escape(&heights.join(", "))),
    );
    out.push_str("</table></section>");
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

fn settings_rows(out: &mut String, options: &FitOptions) {
    match options.method {
        Method::Paper => kv(out, "Iterations", &options.iterations.to_string()),
        Method::Joint => kv(
            out,
            "Solver",
            "Levenberg–Marquardt per sensor from the nominal values",
        ),
        Method::Bundle => {
            let b = &options.bundle;
            kv(
                out,
                "Pose prior",
                &format!(
                    "{} mm per axis, {}°",
                    f(b.prior_position_m * MM_PER_M, 2),
                    f(b.prior_angle_rad.to_degrees(), 2)
                ),
            );
            kv(out, "Robust loss", &escape(&loss_name(&b.loss)));
            kv(
                out,
                "Moment",
                if b.estimate_moment {
                    "estimated"
                } else {
                    "held at the rig's"
                },
            );
            kv(out, "Max iterations", &b.max_iterations.to_string());
            kv(
                out,
                "Parameter σ",
                if b.covariance {
                    "computed"
                } else {
                    "not computed"
                },
            );
        }
    }
}

fn fit(out: &mut String, data: &ReportData) {
    section_open(out, 2);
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
    out.push_str("<table class=\"kv\">");
    kv(out, "Bundle", &escape(&data.source.bundle_label));
    kv(
        out,
        "Method",
        &format!(
            "<b>{}</b> — {}",
            escape(&b.method),
            escape(method_description(&b.method))
        ),
    );
    kv(out, "Fitted", &escape(&b.created));
    // Residuals in the rig's unit: µT for a link that sends µT (SPEC §11.1).
    let unit = magcal_core::display_unit::DisplayUnit::of_rig(&data.source.rig);
    kv(
        out,
        "Sensors fitted",
        &format!("{} of {}", fitted.len(), b.sensors.len()),
    );
    kv(
        out,
        "Residual",
        &match (data.median_residual_rms_counts, &data.residual_failed) {
            (Some(m), _) => format!(
                "median {} rms over the fitted sensors",
                escape(&unit.format(m, 3))
            ),
            (None, Some(why)) => format!("not computed: {}", escape(why)),
            (None, None) => "not computed".into(),
        },
    );
    kv(
        out,
        "Solver misfit",
        &format!(
            "{} rms over the fitted sensors (the solver's own, at its solution)",
            escape(&unit.format(misfit, 3))
        ),
    );
    kv(
        out,
        "Input",
        &format!(
            "{} · {}",
            escape(b.input_digest.get(..16).unwrap_or(&b.input_digest)),
            match data.fit_is_current {
                Some(true) => "made on the session's current captures and exclusions".to_string(),
                Some(false) => "<span class=\"warn\">stale: the session's captures or exclusions changed since this fit</span>".to_string(),
                None => "the session's current fit input could not be built".to_string(),
            }
        ),
    );
    match &data.options.fit_options {
        Some(options) => settings_rows(out, options),
        None => {
            let defaults = FitOptions::with_method(Method::parse(&b.method).unwrap_or_default());
            out.push_str("<tr><th>Settings</th><td>not recorded in the bundle; the cross-validation refits with the method's defaults:</td></tr>");
            settings_rows(out, &defaults);
        }
    }
    out.push_str("</table></section>");
}

fn item_table(out: &mut String, rows: &[super::ItemRow], detail: &str) {
    let _ = write!(
        out,
        "<table><thead><tr><th class=\"l\">What</th><th class=\"l\">{}</th></tr></thead><tbody>",
        escape(detail)
    );
    for r in rows {
        let _ = write!(
            out,
            "<tr><td class=\"l\">{}</td><td class=\"l\">{}</td></tr>",
            escape(&r.what),
            escape(&r.detail)
        );
    }
    out.push_str("</tbody></table>");
}

fn left_out(out: &mut String, data: &ReportData) {
    section_open(out, 3);
    if data.excluded.is_empty() && data.downweighted.is_empty() {
        out.push_str("<p>The fit used every sensor, channel and pose at full weight.</p>");
    }
    if !data.excluded.is_empty() {
        let _ = write!(
            out,
            "<h3>Excluded ({})</h3><p class=\"note\">Left out of the fit; excluded sensors keep their nominal values.</p>",
            data.excluded.len()
        );
        item_table(out, &data.excluded, "Reason");
    }
    if !data.downweighted.is_empty() {
        let _ = write!(
            out,
            "<h3>Down-weighted ({})</h3><p class=\"note\">Trusted less by the robust loss (weight 1 = full).</p>",
            data.downweighted.len()
        );
        item_table(out, &data.downweighted, "Weight");
    }
    if !data.source.excluded_channels.is_empty() {
        let _ = write!(
            out,
            "<p class=\"note\">The operator's exclusions ({} channels) are also left out of localization, before and after alike.</p>",
            data.source.excluded_channels.len()
        );
    }
    out.push_str("</section>");
}

fn set_title_html(set: EvaluationSet) -> String {
    let (title, _) = set.heading();
    let badge = match set {
        EvaluationSet::HeldOut => "<span class=\"badge honest\">held out</span>",
        EvaluationSet::CalibrationPoses => "<span class=\"badge optimistic\">optimistic</span>",
    };
    format!("{}{badge}", escape(title))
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

fn summary_rows(out: &mut String, label: &str, class: &str, s: &ErrorSummary) {
    let p = s.mean_abs_position_mm;
    let d = s.mean_abs_direction_deg;
    let _ = write!(
        out,
        "<tr class=\"{class}\"><td class=\"l\">position (mm)</td><td class=\"l\">{label}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
        f(p.x, 3),
        f(p.y, 3),
        f(p.z, 3),
        f(s.mean_position_3d_mm, 3),
        f(s.max_position_3d_mm, 3)
    );
    let _ = write!(
        out,
        "<tr class=\"{class}\"><td class=\"l\">direction (°)</td><td class=\"l\">{label}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
        f(d.x, 3),
        f(d.y, 3),
        f(d.z, 3),
        f(s.mean_direction_deg, 3),
        f(s.max_direction_deg, 3)
    );
}

fn model_notes(out: &mut String, label: &str, m: &ModelEvaluation) {
    let line = crate::evaluation_text::fixes_line(label, m);
    let _ = write!(out, "<li>{}</li>", escape(&line));
    for p in m.points.iter().filter(|p| !p.clipped_channels.is_empty()) {
        let _ = write!(
            out,
            "<li>{label}, capture {}: left out clipped {}</li>",
            p.capture_index + 1,
            escape(&magcal_core::captures::channel_list(
                &p.clipped_channels,
                p.clipped_channels.len()
            ))
        );
    }
    for fail in &m.failures {
        let _ = write!(
            out,
            "<li>{label}, capture {}: {}</li>",
            fail.capture_index + 1,
            escape(&fail.message)
        );
    }
}

const TABLE_HEAD: &str = "<thead><tr><th class=\"l\">mean absolute error</th><th class=\"l\">model</th><th>x</th><th>y</th><th>z</th><th>3-D mean</th><th>3-D max</th></tr></thead>";

fn failure_html<T>(o: &Outcome<T>) -> Option<String> {
    match o {
        Outcome::Done(_) => None,
        Outcome::Skipped(why) => Some(format!("<p class=\"note\">Skipped: {}.</p>", escape(why))),
        Outcome::Failed(why) => Some(format!(
            "<p class=\"warn\">Could not be computed: {}.</p>",
            escape(why)
        )),
    }
}

fn before_after(out: &mut String, data: &ReportData) {
    section_open(out, 4);
    if let Some(html) = failure_html(&data.evaluation) {
        out.push_str(&html);
    }
    out.push_str("<p class=\"note\">Every pose located from a cold start with the nominal rig (before) and the calibrated bundle (after), errors against the nominal poses. Direction per axis: asin |Δh|; 3-D: the angle between the directions.</p>");
    for e in sets_in_order(data) {
        let (_, detail) = e.set.heading();
        let _ = write!(
            out,
            "<h3>{} — {} poses</h3><p class=\"note\">{}</p><table>{TABLE_HEAD}<tbody>",
            set_title_html(e.set),
            e.before.summary.points.max(e.after.summary.points),
            escape(detail)
        );
        summary_rows(out, "before", "before", &e.before.summary);
        summary_rows(out, "after", "after", &e.after.summary);
        out.push_str("</tbody></table><ul class=\"lines\">");
        model_notes(out, "before", &e.before);
        model_notes(out, "after", &e.after);
        out.push_str("</ul>");
    }
    out.push_str("</section>");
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

fn error_maps(out: &mut String, data: &ReportData) {
    section_open(out, 5);
    if let Some(html) = failure_html(&data.evaluation) {
        out.push_str(&html);
    }
    out.push_str("<p class=\"note\">Top view (x to the right, +z down, as in the workbench), one point per pose coloured by its 3-D position error; grey squares are the sensors' nominal positions. <b>Before and after have their own linear colour scales</b> (each from 0 to its own largest error, see the legend beside each map), so the after map shows its structure; compare the numbers, not the colours. Rest the pointer on a point for its values.</p>");
    let sensors: Vec<[f64; 2]> = data
        .source
        .rig
        .sensors
        .iter()
        .map(|s| [s.position_m.x * MM_PER_M, s.position_m.z * MM_PER_M])
        .collect();
    for e in sets_in_order(data) {
        let _ = write!(out, "<h3>{}</h3>", set_title_html(e.set));
        for (title, captures) in point_groups(e, &data.source.heights_m) {
            out.push_str("<div class=\"figs\">");
            for (label, m) in [("before", &e.before), ("after", &e.after)] {
                let points = map_points(m, &captures);
                let scale =
                    ColorScale::linear_from_zero(points.iter().map(|p| p.value), "3-D error, mm");
                let heading = format!("{title} — {label}");
                let svg = svg::scatter(&Scatter {
                    title: &heading,
                    x_label: "x (mm)",
                    y_label: "z (mm)",
                    y_down: true,
                    points: &points,
                    context: &sensors,
                    context_label: "sensor",
                    scale: &scale,
                    radius: 5.0,
                });
                let mean = points.iter().map(|p| p.value).filter(|v| v.is_finite());
                let (sum, count) = mean.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
                let _ = write!(
                    out,
                    "<figure>{svg}<figcaption>{} — {} poses located, mean {} mm; colour scale 0–{} mm.</figcaption></figure>",
                    escape(&heading),
                    count,
                    f(sum / count.max(1) as f64, 2),
                    f(scale.max, 2)
                );
            }
            out.push_str("</div>");
        }
    }
    out.push_str("</section>");
}

fn cv_table(out: &mut String, cv: &CrossValidation) {
    out.push_str("<table><thead><tr><th class=\"l\">held-out height</th><th>poses located</th><th>poses fitted</th><th>pos x mm</th><th>pos y mm</th><th>pos z mm</th><th>3-D mean mm</th><th>3-D max mm</th><th>dir mean °</th><th>converged</th></tr></thead><tbody>");
    let row = |out: &mut String, label: String, fitted: String, s: &ErrorSummary| {
        let p = s.mean_abs_position_mm;
        let _ = write!(
            out,
            "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}/{}</td></tr>",
            escape(&label),
            s.points,
            fitted,
            f(p.x, 3),
            f(p.y, 3),
            f(p.z, 3),
            f(s.mean_position_3d_mm, 3),
            f(s.max_position_3d_mm, 3),
            f(s.mean_direction_deg, 3),
            s.converged,
            s.points
        );
    };
    for fold in &cv.folds {
        row(
            out,
            format!("y = {:.0} mm", fold.height_m * MM_PER_M),
            fold.poses_fitted.to_string(),
            &fold.evaluation.summary,
        );
    }
    let _ = write!(out, "<tr><td colspan=\"10\" class=\"l\"></td></tr>");
    row(out, "all heights".into(), String::new(), &cv.summary);
    out.push_str("</tbody></table>");
}

fn cross_validation(out: &mut String, data: &ReportData) {
    section_open(out, 6);
    out.push_str("<p class=\"note\">For every calibration height: fit on the other heights' poses (the session's fit input, exclusions applied, the bundle's method) and locate that height's poses with that fit, so every error here is on poses the fit has not seen.</p>");
    match &data.cross_validation {
        Outcome::Done(cv) => cv_table(out, cv),
        other => out.push_str(&failure_html(other).unwrap_or_default()),
    }
    out.push_str("</section>");
}

fn layer_key(y_m: f64) -> i64 {
    (y_m * MM_PER_M).round() as i64
}

fn cramer_rao(out: &mut String, data: &ReportData) {
    section_open(out, 7);
    let map: &CramerRaoMap = match &data.cramer_rao {
        Outcome::Done(map) => map,
        other => {
            out.push_str(&failure_html(other).unwrap_or_default());
            out.push_str("</section>");
            return;
        }
    };
    let _ = write!(
        out,
        "<p class=\"note\">Expected 1-σ localization error of one frame with the calibrated array at {} counts noise per channel ({}), on a {} mm grid of the working volume ({} points); per axis the RMS over the magnet pointing along x, y and z. One map per height, coloured by σ<sub>3-D</sub> on a <b>logarithmic colour scale shared by every height</b>.</p>",
        f(map.noise_counts, 2),
        escape(data.noise.describe()),
        f(map.spacing_m * MM_PER_M, 0),
        map.points.len()
    );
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
    out.push_str("<table><thead><tr><th class=\"l\">height</th><th>points</th><th>σ<sub>3-D</sub> median mm</th><th>σ<sub>3-D</sub> max mm</th><th>σ<sub>dir</sub> median °</th><th>σ<sub>dir</sub> max °</th></tr></thead><tbody>");
    let row = |out: &mut String, label: String, m: &CramerRaoMap| {
        let ((pm, px), (dm, dx)) = m.median_and_max();
        let _ = write!(
            out,
            "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            escape(&label),
            m.points.len(),
            f(pm * MM_PER_M, 4),
            f(px * MM_PER_M, 4),
            f(dm.to_degrees(), 4),
            f(dx.to_degrees(), 4)
        );
    };
    for &key in &keys {
        row(out, format!("y = {key} mm"), &layer(key));
    }
    row(out, "all".into(), map);
    out.push_str("</tbody></table>");
    let scale = ColorScale::log_range(
        map.points.iter().map(|p| p.sigma_position_3d_m * MM_PER_M),
        "σ3-D, mm",
    );
    let sensors: Vec<[f64; 2]> = data
        .source
        .rig
        .sensors
        .iter()
        .map(|s| [s.position_m.x * MM_PER_M, s.position_m.z * MM_PER_M])
        .collect();
    out.push_str("<div class=\"figs\">");
    for &key in &keys {
        let points: Vec<ScatterPoint> = layer(key)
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
            context: &sensors,
            context_label: "sensor",
            scale: &scale,
            radius: 4.0,
        });
        let _ = write!(
            out,
            "<figure class=\"small\">{svg}<figcaption>{} — {} grid points; log colour scale {}–{} mm.</figcaption></figure>",
            escape(&title),
            points.len(),
            f(scale.min, 3),
            f(scale.max, 3)
        );
    }
    out.push_str("</div></section>");
}

fn sensors(out: &mut String, data: &ReportData) {
    section_open(out, 8);
    let nominal_k = data.source.rig.readout.counts_per_tesla() * 1e-6;
    let _ = write!(
        out,
        "<p class=\"note\">Position shift = calibrated − nominal position (mm, world axes); k = the paper's sensitivity along the corrected world axes (counts/µT; nominal {} counts/µT). {} It is the number the Health screen and <code>magcal health</code> show. Solver misfit = the fit's own RMS misfit at its solution, as the bundle records it (for bundle adjustment at the poses it refined, so it can sit far below the residual): how well the fit converged, not how well the calibration explains the captures. σ = 1-σ uncertainties from the fit, when the method gives them. Sensors not fitted keep their nominal values.{}</p>",
        f(nominal_k, 3),
        escape(magcal_core::health::RESIDUAL_DEFINITION),
        match &data.residual_failed {
            Some(why) => format!(" The residuals could not be computed: {}.", escape(why)),
            None => String::new(),
        }
    );
    let any_std = data.sensors.iter().any(|s| s.position_std_mm.is_some());
    out.push_str("<div class=\"table-wrap\"><table><thead><tr><th>sensor</th><th>fitted</th><th>shift x mm</th><th>shift y mm</th><th>shift z mm</th><th>|shift| mm</th><th>k<sub>x</sub> counts/µT</th><th>k<sub>y</sub> counts/µT</th><th>k<sub>z</sub> counts/µT</th><th>residual counts rms</th><th>solver misfit counts rms</th><th>drift µT</th>");
    if any_std {
        out.push_str("<th>σ x mm</th><th>σ y mm</th><th>σ z mm</th><th>max σ gain counts/µT</th>");
    }
    out.push_str("</tr></thead><tbody>");
    for s in &data.sensors {
        let _ = write!(
            out,
            "<tr><td>{}</td><td{}>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td>",
            s.id,
            if s.fitted { "" } else { " class=\"no\"" },
            if s.fitted { "yes" } else { "no" },
            f(s.shift_mm.x, 2),
            f(s.shift_mm.y, 2),
            f(s.shift_mm.z, 2),
            f(s.shift_3d_mm, 2),
            f(s.k_counts_per_ut.x, 3),
            f(s.k_counts_per_ut.y, 3),
            f(s.k_counts_per_ut.z, 3),
            match s.residual_rms_counts {
                Some(r) if s.fitted => f(r, 3),
                _ => "—".into(),
            },
            if s.fitted {
                f(s.solver_misfit_rms_counts, 3)
            } else {
                "—".into()
            }
        );
        let _ = write!(
            out,
            "<td{}>{}</td>",
            match s.drift_status {
                Severity::Ok => "",
                Severity::Warn => " class=\"warn\"",
                Severity::Fail => " class=\"no\"",
            },
            s.drift_ut.map_or("—".into(), |d| f(d, 3))
        );
        if any_std {
            match (s.position_std_mm, s.gain_std_max_counts_per_ut) {
                (Some(p), g) => {
                    let _ = write!(
                        out,
                        "<td>{}</td><td>{}</td><td>{}</td><td>{}</td>",
                        f(p.x, 3),
                        f(p.y, 3),
                        f(p.z, 3),
                        g.map_or("—".into(), |g| f(g, 4))
                    );
                }
                (None, _) => out.push_str("<td>—</td><td>—</td><td>—</td><td>—</td>"),
            }
        }
        out.push_str("</tr>");
    }
    out.push_str("</tbody></table></div>");
    drift(out, data);
    out.push_str("</section>");
}

const DRIFT_COLORS: [&str; 3] = ["#3d8bd9", "#d9962b", "#a0282a"];

/// The offsets' drift per sensor: the health check's sentence, its findings and a bar per
/// sensor with the warning and failure levels.
fn drift(out: &mut String, data: &ReportData) {
    let d = &data.drift;
    let _ = write!(
        out,
        "<h3>Offset drift</h3><p>{}</p><p class=\"note\">{}</p>",
        escape(&d.describe()),
        escape(magcal_core::health::DRIFT_DEFINITION)
    );
    if !data.drift_findings.is_empty() {
        out.push_str("<ul class=\"lines\">");
        for (severity, message) in &data.drift_findings {
            let _ = write!(
                out,
                "<li class=\"{}\">{}: {}</li>",
                if *severity == Severity::Fail {
                    "no"
                } else {
                    "warn"
                },
                severity.as_str(),
                escape(message)
            );
        }
        out.push_str("</ul>");
    }
    if !d.checked() {
        return;
    }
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
    let _ = write!(
        out,
        "<div class=\"figs\"><figure style=\"max-width: none; flex-basis: 100%\">{}<figcaption>Each sensor's offset drift from the first baseline to the last (µT); dashed: the array's median and the levels above which a drift is flagged and fails.</figcaption></figure></div>",
        svg::bar_chart(&svg::BarChart {
            title: "Offset drift per sensor",
            x_label: "sensor",
            y_label: "drift (µT)",
            bars: &bars,
            levels: &levels,
        })
    );
}

/// At most this many points per convergence curve.
const CURVE_BUCKETS: usize = 300;

fn convergence(out: &mut String, data: &ReportData) {
    section_open(out, 9);
    let history = &data.options.history;
    if history.is_empty() {
        let _ = write!(
            out,
            "<p class=\"note\">No iteration history: a bundle does not keep it. The workbench's report includes it right after a fit; <code>magcal report --convergence</code> refits the session with the bundle's method ({}) to draw it.</p></section>",
            escape(&data.source.bundle.method)
        );
        return;
    }
    if !data.options.history_note.is_empty() {
        let _ = write!(
            out,
            "<p class=\"note\">{}</p>",
            escape(&data.options.history_note)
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
    out.push_str("<div class=\"figs\">");
    for (title, unit, series, log_y, legend, caption) in charts {
        let svg = svg::line_chart(&LineChart {
            title,
            x_label: "iteration",
            y_label: unit,
            series,
            log_y,
            legend,
        });
        let _ = write!(
            out,
            "<figure>{svg}<figcaption>{}</figcaption></figure>",
            escape(&caption)
        );
    }
    let _ = write!(
        out,
        "</div><p class=\"note\">{} iterations recorded.</p></section>",
        history.len()
    );
}

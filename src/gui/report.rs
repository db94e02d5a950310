//! The report: the paper's summary table, per-point errors, per-sensor results and the
//! convergence history as CSV/text, and the error maps and convergence plots as PNG. Each
//! evaluation set (calibration poses, held-out test captures) gets its own table, its own rows
//! in the CSVs (column `set`) and its own error-map figures (`error_map_<set>_<group>_…`).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context as _;

use crate::calibration::CalibrationResult;
use crate::evaluation::{EvaluationSet, Evaluations, ModelEvaluation};
use crate::gui::geometry::MM_PER_M;
use crate::gui::offscreen;
use crate::gui::views::{error_maps, fit};
use crate::rig::Rig;

/// Everything the report is made of (owned, so it can go to a worker thread).
/// Files a report wrote, plus why the figures are missing if they are.
pub type ReportOutcome = (Vec<PathBuf>, Option<String>);

#[derive(Clone)]
pub struct ReportInput {
    pub session_name: String,
    pub rig: Rig,
    pub heights_m: Vec<f64>,
    pub calibration: CalibrationResult,
    /// The calibration poses' evaluation and, when the session has test captures, theirs.
    pub evaluation: Option<Evaluations>,
    /// Leave-one-height-out cross-validation, when it was run.
    pub cross_validation: Option<crate::evaluation::CrossValidation>,
    /// The Cramér–Rao map of the calibrated array, when it was computed.
    pub cramer_rao: Option<crate::evaluation::CramerRaoMap>,
}

/// Size of each figure, logical pixels.
pub const FIGURE_SIZE: [f32; 2] = [1200.0, 600.0];

/// Writes the report into `dir`; returns the files written. Figures need a renderer: when
/// none is available the CSV and text files are still written and the error says so.
pub fn write_report(dir: &Path, input: &ReportInput) -> anyhow::Result<ReportOutcome> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut written = Vec::new();
    let mut write = |name: &str, text: String| -> anyhow::Result<()> {
        let path = dir.join(name);
        std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?;
        written.push(path);
        Ok(())
    };
    write("summary.txt", summary_text(input))?;
    if let Some(all) = &input.evaluation {
        write("summary.csv", summary_csv(all))?;
        write("points.csv", points_csv(all))?;
    }
    write("sensors.csv", sensors_csv(input))?;
    write("convergence.csv", convergence_csv(&input.calibration))?;

    let figures = write_figures(dir, input);
    let figure_error = match figures {
        Ok(paths) => {
            written.extend(paths);
            None
        }
        Err(e) => Some(format!("figures not drawn: {e:#}")),
    };
    Ok((written, figure_error))
}

/// How a set is named in file names and CSV cells.
pub fn set_key(set: EvaluationSet) -> &'static str {
    match set {
        EvaluationSet::CalibrationPoses => "calibration_poses",
        EvaluationSet::HeldOut => "held_out",
    }
}

fn write_figures(dir: &Path, input: &ReportInput) -> anyhow::Result<Vec<PathBuf>> {
    let mut paths = Vec::new();
    // Computed before the canvas, which keeps the drawing closures (and what they borrow).
    let sets: Vec<_> = input
        .evaluation
        .iter()
        .flat_map(|all| all.iter())
        .map(|e| (e, error_maps::point_groups(e, &input.heights_m)))
        .collect();
    let mut canvas = offscreen::Canvas::new()?;
    for (e, groups) in &sets {
        let e = *e;
        for (i, group) in groups.iter().enumerate() {
            for after in [false, true] {
                let path = dir.join(format!(
                    "error_map_{}_{}_{}.png",
                    set_key(e.set),
                    i + 1,
                    if after { "after" } else { "before" }
                ));
                canvas.draw_png(&path, FIGURE_SIZE, move |ui| {
                    let (title, detail) = error_maps::set_heading(e.set);
                    ui.heading(format!("{title} — {detail}"));
                    error_maps::draw_group(
                        ui,
                        &input.rig,
                        e,
                        group,
                        after,
                        5.0,
                        FIGURE_SIZE[1] - 90.0,
                    );
                })?;
                paths.push(path);
            }
        }
    }
    let fitted = input
        .calibration
        .sensors
        .iter()
        .enumerate()
        .filter(|(_, s)| s.fitted)
        .map(|(i, s)| (i, s.id));
    for (sensor_index, id) in fitted {
        let path = dir.join(format!("convergence_sensor_{id:02}.png"));
        canvas.draw_png(&path, [FIGURE_SIZE[0], 800.0], move |ui| {
            ui.heading(format!(
                "Sensor {id}: convergence ({})",
                input.calibration.method
            ));
            crate::gui::views::convergence::convergence_plots(
                ui,
                &input.calibration.history,
                sensor_index,
                &fit::fit_style(340.0),
            );
        })?;
        paths.push(path);
    }
    Ok(paths)
}

pub fn summary_text(input: &ReportInput) -> String {
    let c = &input.calibration;
    let mut out = format!(
        "magcal calibration report — session {}\nrig {} ({} sensors), method {}, rms residual {:.3} counts over {} residuals\n\n",
        input.session_name,
        input.rig.name,
        input.rig.sensor_count(),
        c.method,
        c.rms_counts(),
        c.residual_count
    );
    match &input.evaluation {
        Some(all) => {
            // The honest table first (held out), then the calibration poses' (optimistic).
            let mut tables: Vec<_> = all.iter().collect();
            tables.reverse();
            for (i, e) in tables.into_iter().enumerate() {
                if i > 0 {
                    out.push('\n');
                }
                out.push_str(&crate::evaluation::format_table(e));
            }
        }
        None => out.push_str("No evaluation.\n"),
    }
    if let Some(cv) = &input.cross_validation {
        out.push('\n');
        out.push_str(&crate::evaluation::format_cross_validation(cv));
    }
    if let Some(map) = &input.cramer_rao {
        out.push('\n');
        out.push_str(&crate::evaluation::format_cramer_rao(map));
    }
    let robustness = c.robustness_lines();
    if !robustness.is_empty() {
        out.push_str("\nWhat the fit left out or down-weighted\n");
        for line in robustness {
            let _ = writeln!(out, "- {line}");
        }
    }
    out
}

fn summary_csv(all: &Evaluations) -> String {
    let mut out = String::from("set,quantity,model,x,y,z,mean_3d,max_3d\n");
    for e in all.iter() {
        let set = set_key(e.set);
        for (label, m) in [("before", &e.before), ("after", &e.after)] {
            let s = &m.summary;
            let p = s.mean_abs_position_mm;
            let d = s.mean_abs_direction_deg;
            let _ = writeln!(
                out,
                "{set},position_mm,{label},{:.4},{:.4},{:.4},{:.4},{:.4}",
                p.x, p.y, p.z, s.mean_position_3d_mm, s.max_position_3d_mm
            );
            let _ = writeln!(
                out,
                "{set},direction_deg,{label},{:.4},{:.4},{:.4},{:.4},{:.4}",
                d.x, d.y, d.z, s.mean_direction_deg, s.max_direction_deg
            );
        }
    }
    out
}

fn points_csv(all: &Evaluations) -> String {
    let mut out = String::from(
        "set,capture,x_m,y_m,z_m,hx,hy,hz,model,ex_mm,ey_mm,ez_mm,e3d_mm,direction_deg,residual_rms_counts,converged\n",
    );
    let mut rows = |set: &str, label: &str, m: &ModelEvaluation| {
        for p in &m.points {
            let n = &p.nominal;
            let _ = writeln!(
                out,
                "{set},{},{},{},{},{},{},{},{label},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{}",
                p.capture_index + 1,
                n.position_m.x,
                n.position_m.y,
                n.position_m.z,
                n.direction.x,
                n.direction.y,
                n.direction.z,
                p.position_error_mm.x,
                p.position_error_mm.y,
                p.position_error_mm.z,
                p.position_error_3d_mm,
                p.direction_error_deg,
                p.fix.residual_rms_counts,
                p.fix.converged
            );
        }
    };
    for e in all.iter() {
        rows(set_key(e.set), "before", &e.before);
        rows(set_key(e.set), "after", &e.after);
    }
    out
}

fn sensors_csv(input: &ReportInput) -> String {
    let mut out = String::from(
        "id,fitted,x_m,y_m,z_m,moved_mm,kx_counts_per_ut,ky_counts_per_ut,kz_counts_per_ut,residual_rms_counts\n",
    );
    for s in &input.calibration.sensors {
        let moved_mm = input
            .rig
            .sensor_index(s.id)
            .map(|i| (s.position_m - input.rig.sensors[i].position_m).norm() * MM_PER_M)
            .unwrap_or(f64::NAN);
        let _ = writeln!(
            out,
            "{},{},{},{},{},{:.3},{:.4},{:.4},{:.4},{:.4}",
            s.id,
            s.fitted,
            s.position_m.x,
            s.position_m.y,
            s.position_m.z,
            moved_mm,
            s.k.x * 1e-6,
            s.k.y * 1e-6,
            s.k.z * 1e-6,
            s.residual_rms_counts
        );
    }
    out
}

fn convergence_csv(c: &CalibrationResult) -> String {
    let mut out = String::from(
        "iteration,total_cost_counts2,sensor_id,kx,ky,kz,x_m,y_m,z_m,m11,m12,m13,m21,m22,m23,m31,m32,m33\n",
    );
    for r in &c.history {
        for (p, &index) in r.sensors.iter().zip(&r.sensor_indices) {
            let id = c.sensors.get(index).map_or(index as u32, |s| s.id);
            let _ = write!(
                out,
                "{},{},{id},{},{},{},{},{},{}",
                r.iteration,
                r.total_cost,
                p.k.x,
                p.k.y,
                p.k.z,
                p.position_m.x,
                p.position_m.y,
                p.position_m.z
            );
            for row in 0..3 {
                for col in 0..3 {
                    let _ = write!(out, ",{}", p.m[(row, col)]);
                }
            }
            out.push('\n');
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use std::ops::ControlFlow;

    use super::*;
    use crate::calibration::{self, CalibrationInput, FitOptions, Method};
    use crate::evaluation::{self, EvaluateOptions};
    use crate::model::ArrayModel;
    use crate::protocol::Protocol;
    use crate::simulator::{SimConfig, simulate_session};

    #[test]
    fn every_evaluation_set_gets_its_table_rows_and_figures() {
        let rig = Rig::default_rig();
        let protocol = Protocol::default_protocol();
        let config = SimConfig {
            seed: 6,
            frames_per_step: Some(10),
            test_poses: 4,
            ..SimConfig::default()
        };
        let captures = simulate_session(&rig, &protocol, &config).captures;
        let input = CalibrationInput::from_captures(&rig, &captures).unwrap();
        let calibration =
            calibration::calibrate(&input, &FitOptions::with_method(Method::Joint), &mut |_| {
                ControlFlow::Continue(())
            })
            .unwrap();
        let all = evaluation::evaluate_sets(
            &ArrayModel::nominal(&rig),
            &calibration.array_model(),
            &captures,
            &EvaluateOptions::default(),
        )
        .unwrap();
        let report = ReportInput {
            session_name: "sets".into(),
            rig: rig.clone(),
            heights_m: protocol.heights_m.clone(),
            calibration,
            evaluation: Some(all.clone()),
            cross_validation: None,
            cramer_rao: None,
        };

        // The held-out table first, then the calibration poses', labelled optimistic.
        let text = summary_text(&report);
        let held_out = text.find("Evaluation on 4 held-out test poses");
        let poses = text.find("Evaluation on 99 calibration poses (optimistic");
        assert!(
            matches!((held_out, poses), (Some(h), Some(p)) if h < p),
            "{text}"
        );

        let csv = summary_csv(&all);
        let sets: Vec<&str> = csv
            .lines()
            .skip(1)
            .map(|l| l.split(',').next().unwrap())
            .collect();
        assert_eq!(
            sets,
            [["calibration_poses"; 4], ["held_out"; 4]].concat(),
            "{csv}"
        );
        let held_out = all.held_out.as_ref().unwrap();
        let s = &held_out.after.summary;
        assert!(csv.contains(&format!(
            "held_out,position_mm,after,{:.4},{:.4},{:.4},{:.4},{:.4}",
            s.mean_abs_position_mm.x,
            s.mean_abs_position_mm.y,
            s.mean_abs_position_mm.z,
            s.mean_position_3d_mm,
            s.max_position_3d_mm
        )));

        // One row per located point, model and set; the test rows' captures are the test rows.
        let points = points_csv(&all);
        let count = |prefix: &str| points.lines().filter(|l| l.starts_with(prefix)).count();
        assert_eq!(count("calibration_poses,"), 2 * 99);
        assert_eq!(count("held_out,"), 2 * 4);
        for line in points.lines().filter(|l| l.starts_with("held_out,")) {
            let capture: usize = line.split(',').nth(1).unwrap().parse().unwrap();
            assert_eq!(
                captures.captures[capture - 1].kind,
                crate::protocol::StepKind::Test
            );
        }

        // Figures need a renderer; when there is one, each set has its maps, named by set.
        let dir = tempfile::tempdir().unwrap();
        let (written, figure_error) = write_report(dir.path(), &report).unwrap();
        if let Some(e) = &figure_error {
            eprintln!("{e}");
        } else {
            let names: Vec<String> = written
                .iter()
                .filter_map(|p| p.file_name()?.to_str().map(str::to_string))
                .filter(|n| n.starts_with("error_map_"))
                .collect();
            let mut expected = Vec::new();
            for (set, groups) in [
                ("calibration_poses", protocol.heights_m.len()),
                ("held_out", 1),
            ] {
                for g in 1..=groups {
                    for model in ["before", "after"] {
                        expected.push(format!("error_map_{set}_{g}_{model}.png"));
                    }
                }
            }
            assert_eq!(names, expected);
        }
    }
}

//! Captured poses and the captures CSV of SPEC §10 (the interchange with other tools).
//!
//! One row per capture: `kind,x_m,y_m,z_m,hx,hy,hz,n_frames,s01_x,…,sNN_z`, optionally with
//! `sNN_a_std` columns. Counts are raw means as received, never baseline-subtracted.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use nalgebra::Vector3;

use crate::physics::MagnetPose;
use crate::protocol::StepKind;

#[derive(Debug, thiserror::Error)]
pub enum CapturesError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{origin}: header: {message}")]
    Header { origin: String, message: String },
    #[error("{origin}: row {row}: {message}")]
    Row {
        origin: String,
        /// 1-based line number in the file (the header is line 1).
        row: usize,
        message: String,
    },
    #[error("{origin}: {message}")]
    Content { origin: String, message: String },
}

/// One captured pose (or baseline): mean raw counts over `n_frames` frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Capture {
    pub kind: StepKind,
    /// Nominal magnet pose; `None` for a baseline (and for rows from tools that omit it).
    pub pose: Option<MagnetPose>,
    pub n_frames: u32,
    /// Mean raw ADC counts, 3 per sensor in SPEC order (s1 x, y, z, s2 x, …).
    pub mean_counts: Vec<f64>,
    /// Per-channel standard deviation over the frames, when recorded.
    pub std_counts: Option<Vec<f64>>,
}

impl Capture {
    pub fn sensor_count(&self) -> usize {
        self.mean_counts.len() / 3
    }

    /// Mean counts of one sensor (0-based index) as a vector in sensor axes.
    pub fn sensor_counts(&self, index: usize) -> Vector3<f64> {
        Vector3::new(
            self.mean_counts[3 * index],
            self.mean_counts[3 * index + 1],
            self.mean_counts[3 * index + 2],
        )
    }
}

/// A list of captures over one array.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CaptureSet {
    pub sensor_count: usize,
    pub captures: Vec<Capture>,
}

pub fn header_for(sensor_count: usize, with_std: bool) -> String {
    let mut cols: Vec<String> = ["kind", "x_m", "y_m", "z_m", "hx", "hy", "hz", "n_frames"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    for s in 1..=sensor_count {
        for a in ["x", "y", "z"] {
            cols.push(format!("s{s:02}_{a}"));
        }
    }
    if with_std {
        for s in 1..=sensor_count {
            for a in ["x", "y", "z"] {
                cols.push(format!("s{s:02}_{a}_std"));
            }
        }
    }
    cols.join(",")
}

/// Formats one row matching [`header_for`] (`with_std` must agree with the header).
pub fn format_row(capture: &Capture, with_std: bool) -> String {
    let mut out = String::with_capacity(16 * capture.mean_counts.len() * 2);
    out.push_str(capture.kind.as_str());
    match &capture.pose {
        Some(p) => {
            for v in p.position_m.iter().chain(p.direction.iter()) {
                out.push(',');
                out.push_str(&format!("{v}"));
            }
        }
        None => out.push_str(",,,,,,"),
    }
    out.push_str(&format!(",{}", capture.n_frames));
    for v in &capture.mean_counts {
        out.push_str(&format!(",{v:.4}"));
    }
    if with_std {
        let n = capture.mean_counts.len();
        match &capture.std_counts {
            Some(s) => {
                for v in s {
                    out.push_str(&format!(",{v:.4}"));
                }
            }
            None => out.push_str(&",".repeat(n)),
        }
    }
    out
}

impl CaptureSet {
    pub fn baselines(&self) -> impl Iterator<Item = &Capture> {
        self.captures
            .iter()
            .filter(|c| c.kind == StepKind::Baseline)
    }

    /// The non-baseline captures in file order (the indexing health reports use).
    pub fn poses(&self) -> impl Iterator<Item = &Capture> {
        self.captures
            .iter()
            .filter(|c| c.kind != StepKind::Baseline)
    }

    /// Mean of all baseline captures, per channel; `None` when there is none.
    pub fn baseline_counts(&self) -> Option<Vec<f64>> {
        let baselines: Vec<&Capture> = self.baselines().collect();
        if baselines.is_empty() {
            return None;
        }
        let n = self.sensor_count * 3;
        let mut mean = vec![0.0; n];
        for b in &baselines {
            for (m, v) in mean.iter_mut().zip(&b.mean_counts) {
                *m += v / baselines.len() as f64;
            }
        }
        Some(mean)
    }

    pub fn has_std(&self) -> bool {
        self.captures.iter().any(|c| c.std_counts.is_some())
    }

    pub fn write_csv<W: Write>(&self, mut out: W) -> std::io::Result<()> {
        let with_std = self.has_std();
        writeln!(out, "{}", header_for(self.sensor_count, with_std))?;
        for c in &self.captures {
            writeln!(out, "{}", format_row(c, with_std))?;
        }
        Ok(())
    }

    pub fn save_csv(&self, path: &Path) -> Result<(), CapturesError> {
        let io = |source| CapturesError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = std::fs::File::create(path).map_err(io)?;
        let mut w = std::io::BufWriter::new(file);
        self.write_csv(&mut w).map_err(io)?;
        w.flush().map_err(io)
    }

    pub fn load_csv(path: &Path) -> Result<CaptureSet, CapturesError> {
        let file = std::fs::File::open(path).map_err(|source| CapturesError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        CaptureSet::read_csv(std::io::BufReader::new(file), &path.display().to_string())
    }

    /// Parses a captures CSV. Columns are found by name, so their order is free.
    pub fn read_csv<R: BufRead>(reader: R, origin: &str) -> Result<CaptureSet, CapturesError> {
        Self::read_csv_inner(reader, origin, false)
    }

    /// Like [`CaptureSet::read_csv`] but a header without rows is a valid, empty set
    /// (a session that has not captured anything yet).
    pub fn read_csv_allow_empty<R: BufRead>(
        reader: R,
        origin: &str,
    ) -> Result<CaptureSet, CapturesError> {
        Self::read_csv_inner(reader, origin, true)
    }

    fn read_csv_inner<R: BufRead>(
        reader: R,
        origin: &str,
        allow_empty: bool,
    ) -> Result<CaptureSet, CapturesError> {
        let header_err = |message: String| CapturesError::Header {
            origin: origin.to_string(),
            message,
        };
        let mut lines = reader.lines().enumerate();
        let header = loop {
            match lines.next() {
                None => return Err(header_err("the file is empty".into())),
                Some((_, Err(e))) => return Err(header_err(format!("unreadable: {e}"))),
                Some((_, Ok(l))) if l.trim().is_empty() => continue,
                Some((_, Ok(l))) => break l,
            }
        };
        let names: Vec<String> = header
            .trim_start_matches('\u{feff}')
            .split(',')
            .map(|s| s.trim().to_string())
            .collect();
        let find = |name: &str| names.iter().position(|n| n == name);
        let kind_col = find("kind").ok_or_else(|| header_err("no `kind` column".into()))?;
        let mut pose_cols = [0usize; 7];
        for (slot, name) in pose_cols
            .iter_mut()
            .zip(["x_m", "y_m", "z_m", "hx", "hy", "hz", "n_frames"])
        {
            *slot = find(name).ok_or_else(|| header_err(format!("no `{name}` column")))?;
        }
        // Sensor columns: sNN_a and sNN_a_std.
        let mut sensor_count = 0usize;
        for n in &names {
            if let Some((id, _axis, _std)) = parse_sensor_column(n) {
                sensor_count = sensor_count.max(id);
            } else if !matches!(
                n.as_str(),
                "kind" | "x_m" | "y_m" | "z_m" | "hx" | "hy" | "hz" | "n_frames"
            ) {
                return Err(header_err(format!("unknown column `{n}`")));
            }
        }
        if sensor_count == 0 {
            return Err(header_err("no sensor columns (s01_x …)".into()));
        }
        let mut mean_cols = vec![usize::MAX; sensor_count * 3];
        let mut std_cols = vec![usize::MAX; sensor_count * 3];
        for (col, n) in names.iter().enumerate() {
            if let Some((id, axis, is_std)) = parse_sensor_column(n) {
                let slot = 3 * (id - 1) + axis;
                let target = if is_std {
                    &mut std_cols
                } else {
                    &mut mean_cols
                };
                if target[slot] != usize::MAX {
                    return Err(header_err(format!("column `{n}` appears twice")));
                }
                target[slot] = col;
            }
        }
        if let Some(missing) = mean_cols.iter().position(|&c| c == usize::MAX) {
            return Err(header_err(format!(
                "missing column `{}` ({} sensors implied by the header)",
                channel_name(missing),
                sensor_count
            )));
        }
        let has_std = std_cols.iter().any(|&c| c != usize::MAX);
        if has_std && let Some(missing) = std_cols.iter().position(|&c| c == usize::MAX) {
            return Err(header_err(format!(
                "missing column `{}_std` (other _std columns are present)",
                channel_name(missing)
            )));
        }

        let mut captures = Vec::new();
        for (line_index, line) in lines {
            let row = line_index + 1;
            let row_err = |message: String| CapturesError::Row {
                origin: origin.to_string(),
                row,
                message,
            };
            let line = line.map_err(|e| row_err(format!("unreadable: {e}")))?;
            if line.trim().is_empty() {
                continue;
            }
            let cells: Vec<&str> = line.split(',').map(str::trim).collect();
            if cells.len() != names.len() {
                return Err(row_err(format!(
                    "{} cells, the header has {} columns",
                    cells.len(),
                    names.len()
                )));
            }
            let kind = match cells[kind_col] {
                "baseline" => StepKind::Baseline,
                "pose" => StepKind::Pose,
                "test" => StepKind::Test,
                other => {
                    return Err(row_err(format!(
                        "kind `{other}` is not baseline, pose or test"
                    )));
                }
            };
            let number = |col: usize| -> Result<Option<f64>, CapturesError> {
                let cell = cells[col];
                if cell.is_empty() {
                    return Ok(None);
                }
                let v: f64 = cell.parse().map_err(|_| {
                    row_err(format!("column `{}`: `{cell}` is not a number", names[col]))
                })?;
                if !v.is_finite() {
                    return Err(row_err(format!(
                        "column `{}`: `{cell}` is not finite",
                        names[col]
                    )));
                }
                Ok(Some(v))
            };
            let mut pose_values = [None; 6];
            for (v, &col) in pose_values.iter_mut().zip(&pose_cols[..6]) {
                *v = number(col)?;
            }
            let pose = if pose_values.iter().all(Option::is_some) {
                let p = pose_values.map(|v| v.unwrap_or(0.0));
                let direction = Vector3::new(p[3], p[4], p[5]);
                if direction.norm() < 1e-9 {
                    return Err(row_err("direction hx, hy, hz is zero".into()));
                }
                Some(MagnetPose::new(Vector3::new(p[0], p[1], p[2]), direction))
            } else if pose_values.iter().any(Option::is_some) {
                return Err(row_err(
                    "pose columns x_m … hz are partly empty (give all six or none)".into(),
                ));
            } else {
                None
            };
            let n_frames = match number(pose_cols[6])? {
                None => 1,
                Some(v) if v >= 1.0 && v.fract() == 0.0 && v <= u32::MAX as f64 => v as u32,
                Some(v) => {
                    return Err(row_err(format!(
                        "column `n_frames`: {v} is not a positive whole number"
                    )));
                }
            };
            let mut mean_counts = Vec::with_capacity(mean_cols.len());
            for &col in &mean_cols {
                mean_counts.push(
                    number(col)?
                        .ok_or_else(|| row_err(format!("column `{}` is empty", names[col])))?,
                );
            }
            let std_counts = if has_std {
                let mut stds = Vec::with_capacity(std_cols.len());
                let mut any_empty = false;
                for &col in &std_cols {
                    match number(col)? {
                        Some(v) if v < 0.0 => {
                            return Err(row_err(format!(
                                "column `{}`: standard deviation {v} is negative",
                                names[col]
                            )));
                        }
                        Some(v) => stds.push(v),
                        None => any_empty = true,
                    }
                }
                if any_empty { None } else { Some(stds) }
            } else {
                None
            };
            captures.push(Capture {
                kind,
                pose,
                n_frames,
                mean_counts,
                std_counts,
            });
        }
        if captures.is_empty() && !allow_empty {
            return Err(CapturesError::Content {
                origin: origin.to_string(),
                message: "no capture rows after the header".into(),
            });
        }
        Ok(CaptureSet {
            sensor_count,
            captures,
        })
    }
}

/// `s05_y` for channel 13 (0-based).
pub fn channel_name(channel: usize) -> String {
    format!("s{:02}_{}", channel / 3 + 1, ["x", "y", "z"][channel % 3])
}

/// `s01_x, s05_y and 3 more`: the names of the first `at_most` channels, then how many more.
pub fn channel_list(channels: &[usize], at_most: usize) -> String {
    let names: Vec<String> = channels
        .iter()
        .take(at_most)
        .map(|&c| channel_name(c))
        .collect();
    let more = channels.len().saturating_sub(at_most);
    if more > 0 {
        format!("{} and {more} more", names.join(", "))
    } else {
        names.join(", ")
    }
}

/// Parses `sNN_a` or `sNN_a_std` into (sensor id from 1, axis 0..3, is_std).
fn parse_sensor_column(name: &str) -> Option<(usize, usize, bool)> {
    let rest = name.strip_prefix('s')?;
    let (id, rest) = rest.split_once('_')?;
    let id: usize = id.parse().ok().filter(|i| (1..=999).contains(i))?;
    let (axis, is_std) = match rest {
        "x" => (0, false),
        "y" => (1, false),
        "z" => (2, false),
        "x_std" => (0, true),
        "y_std" => (1, true),
        "z_std" => (2, true),
        _ => return None,
    };
    Some((id, axis, is_std))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_lists_name_the_first_few_and_count_the_rest() {
        assert_eq!(channel_list(&[13], 4), "s05_y");
        assert_eq!(channel_list(&[0, 58, 59], 3), "s01_x, s20_y, s20_z");
        assert_eq!(channel_list(&[0, 1, 2, 3, 4], 2), "s01_x, s01_y and 3 more");
        assert_eq!(channel_list(&[], 4), "");
    }

    fn sample(with_std: bool) -> CaptureSet {
        let n = 5;
        let baseline = Capture {
            kind: StepKind::Baseline,
            pose: None,
            n_frames: 200,
            mean_counts: (0..3 * n).map(|i| 35000.0 + i as f64 * 1.25).collect(),
            std_counts: with_std.then(|| vec![1.5; 3 * n]),
        };
        let pose = Capture {
            kind: StepKind::Pose,
            pose: Some(MagnetPose::new(Vector3::new(-0.12, 0.1, 0.0), Vector3::x())),
            n_frames: 100,
            mean_counts: (0..3 * n).map(|i| 36000.0 - i as f64 * 0.5).collect(),
            std_counts: with_std.then(|| vec![1.25; 3 * n]),
        };
        CaptureSet {
            sensor_count: n,
            captures: vec![baseline, pose],
        }
    }

    #[test]
    fn round_trips_with_and_without_std() {
        for with_std in [false, true] {
            let set = sample(with_std);
            let mut buf = Vec::new();
            set.write_csv(&mut buf).unwrap();
            let back = CaptureSet::read_csv(buf.as_slice(), "mem").unwrap();
            assert_eq!(back, set);
        }
    }

    #[test]
    fn header_matches_spec() {
        let h = header_for(32, false);
        assert!(h.starts_with("kind,x_m,y_m,z_m,hx,hy,hz,n_frames,s01_x,s01_y,s01_z,s02_x"));
        assert!(h.ends_with("s32_z"));
        assert_eq!(h.split(',').count(), 8 + 96);
    }

    fn error_for(text: &str) -> String {
        CaptureSet::read_csv(text.as_bytes(), "caps.csv")
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn malformed_rows_name_file_row_and_column() {
        let mut buf = Vec::new();
        sample(false).write_csv(&mut buf).unwrap();
        let good = String::from_utf8(buf).unwrap();

        let bad = good.replacen("36000.0000", "abc", 1);
        let e = error_for(&bad);
        assert!(
            e.contains("caps.csv") && e.contains("row 3") && e.contains("s01_x"),
            "{e}"
        );

        let bad = good.replacen("36000.0000", "NaN", 1);
        assert!(error_for(&bad).contains("not finite"));
        let bad = good.replacen("36000.0000", "inf", 1);
        assert!(error_for(&bad).contains("not finite"));

        let truncated = &good[..good.len() - 20];
        let e = error_for(truncated);
        assert!(e.contains("row 3") && e.contains("cells"), "{e}");

        assert!(error_for("").contains("empty"));
        assert!(error_for("kind,x_m\n").contains("no `y_m`"));
        let e = error_for(good.lines().next().unwrap());
        assert!(e.contains("no capture rows"), "{e}");

        let bad = good.replacen("pose,", "posed,", 1);
        assert!(error_for(&bad).contains("kind `posed`"));
    }
}

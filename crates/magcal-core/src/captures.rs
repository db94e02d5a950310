//! Captured poses and the captures CSV of SPEC §10 (the interchange with other tools).
//!
//! One row per capture: `kind,x_m,y_m,z_m,hx,hy,hz,n_frames,s01_x,…,sNN_z`, optionally with a
//! `t_s` column (when the capture was taken) and `sNN_a_std` columns. Counts are raw means as
//! received, never baseline-subtracted.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use nalgebra::Vector3;

use crate::csv_line::LineSplitter;
use crate::physics::MagnetPose;
use crate::protocol::StepKind;

#[derive(Debug, thiserror::Error)]
pub enum CapturesError {
    /// The OS error is part of the message, not chained as a source too (printed once).
    #[error("cannot read {path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("cannot write {path}: {error}")]
    Write {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{origin}: header: {message}")]
    Header { origin: String, message: String },
    #[error("{origin}: line {row}: {message}")]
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
    /// When the capture was taken: seconds from the session's start to the end of the capture
    /// (SPEC §10). Only differences matter (the offsets' drift is interpolated in it); `None`
    /// when the file has no `t_s` column or the cell is empty.
    pub t_s: Option<f64>,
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

/// Which optional columns a captures CSV has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Columns {
    /// `sNN_a_std` columns.
    pub std: bool,
    /// The `t_s` column.
    pub time: bool,
}

impl Columns {
    /// The optional columns named by a captures file's header (its first non-blank line);
    /// none when there is no header.
    pub fn of_file_text(text: &str) -> Columns {
        let header = text.lines().find(|l| !l.trim().is_empty()).unwrap_or("");
        let mut splitter = LineSplitter::new();
        let names = splitter.split(header.trim_start_matches('\u{feff}'));
        let mut columns = Columns {
            std: false,
            time: false,
        };
        for n in names {
            columns.time |= n == "t_s";
            columns.std |= n.ends_with("_std");
        }
        columns
    }

    /// Every optional column (what a session writes).
    pub const ALL: Columns = Columns {
        std: true,
        time: true,
    };
}

pub fn header_for(sensor_count: usize, columns: Columns) -> String {
    let with_std = columns.std;
    let mut cols: Vec<String> = ["kind", "x_m", "y_m", "z_m", "hx", "hy", "hz", "n_frames"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    if columns.time {
        cols.push("t_s".into());
    }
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

/// Formats one row matching [`header_for`] (`columns` must agree with the header).
pub fn format_row(capture: &Capture, columns: Columns) -> String {
    let with_std = columns.std;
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
    if columns.time {
        out.push(',');
        if let Some(t) = capture.t_s {
            out.push_str(&format!("{t:.3}"));
        }
    }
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

    /// Noise of one frame per channel over the baselines that recorded a spread: their
    /// variances pooled by degrees of freedom (frames − 1); `None` when none did.
    pub fn baseline_noise_counts(&self) -> Option<Vec<f64>> {
        let n = self.sensor_count * 3;
        let spreads: Vec<(f64, &Vec<f64>)> = self
            .baselines()
            .filter_map(|c| {
                c.std_counts
                    .as_ref()
                    .map(|s| (f64::from(c.n_frames.max(2) - 1), s))
            })
            .filter(|(_, s)| s.len() == n)
            .collect();
        if spreads.is_empty() {
            return None;
        }
        let dof: f64 = spreads.iter().map(|(d, _)| d).sum();
        Some(
            (0..n)
                .map(|c| (spreads.iter().map(|(d, s)| d * s[c] * s[c]).sum::<f64>() / dof).sqrt())
                .collect(),
        )
    }

    pub fn has_std(&self) -> bool {
        self.captures.iter().any(|c| c.std_counts.is_some())
    }

    /// True when some capture has its time.
    pub fn has_time(&self) -> bool {
        self.captures.iter().any(|c| c.t_s.is_some())
    }

    /// The optional columns this set needs written.
    pub fn columns(&self) -> Columns {
        Columns {
            std: self.has_std(),
            time: self.has_time(),
        }
    }

    pub fn write_csv<W: Write>(&self, mut out: W) -> std::io::Result<()> {
        let columns = self.columns();
        writeln!(out, "{}", header_for(self.sensor_count, columns))?;
        for c in &self.captures {
            writeln!(out, "{}", format_row(c, columns))?;
        }
        Ok(())
    }

    pub fn save_csv(&self, path: &Path) -> Result<(), CapturesError> {
        let io = |error| CapturesError::Write {
            path: path.to_path_buf(),
            error,
        };
        let mut bytes = Vec::new();
        self.write_csv(&mut bytes).map_err(io)?;
        crate::atomic_file::write_atomic(path, &bytes).map_err(|e| match e {
            crate::atomic_file::WriteError::Io { error, .. } => io(error),
            other => io(std::io::Error::other(other.to_string())),
        })
    }

    /// Reads a captures CSV line by line (never the whole file at once). A file whose
    /// captures would take more memory than the limit ([`crate::memory`]) is refused before
    /// it is read: parsed, a row takes about two and a half times its text (measured: a
    /// 120 MB file of 5-sensor rows, 290 bytes a row), so three times the file's size.
    pub fn load_csv(path: &Path) -> Result<CaptureSet, CapturesError> {
        let file = std::fs::File::open(path).map_err(|error| CapturesError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        if let Ok(meta) = file.metadata() {
            crate::memory::check_limit(
                || format!("reading the captures ({} bytes)", meta.len()),
                meta.len().saturating_mul(3),
            )
            .map_err(|e| CapturesError::Content {
                origin: path.display().to_string(),
                message: e.to_string(),
            })?;
        }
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
        let rows = Self::read_csv_rows(reader, origin)?;
        let mut captures = Vec::with_capacity(rows.rows.len());
        for row in rows.rows {
            captures.push(row.capture?);
        }
        if captures.is_empty() && !allow_empty {
            return Err(CapturesError::Content {
                origin: origin.to_string(),
                message: "no capture rows after the header".into(),
            });
        }
        Ok(CaptureSet {
            sensor_count: rows.sensor_count,
            captures,
        })
    }

    /// Parses a captures CSV row by row: a bad header fails the whole file, a bad row only
    /// itself (for tools that go on past an unusable row, such as `magcal locate`). Every row
    /// comes with its 1-based line number in the file.
    pub fn read_csv_rows<R: BufRead>(
        mut reader: R,
        origin: &str,
    ) -> Result<CsvRows, CapturesError> {
        let header_err = |message: String| CapturesError::Header {
            origin: origin.to_string(),
            message,
        };
        // `BufRead::lines` into one buffer for the whole file, instead of a String per line.
        let mut line = String::new();
        let mut line_index = 0usize;
        let mut next_line = |line: &mut String| -> Option<std::io::Result<()>> {
            line.clear();
            let read = match reader.read_line(line) {
                Ok(0) => return None,
                Ok(_) => Ok(()),
                Err(e) => Err(e),
            };
            if line.ends_with('\n') {
                line.pop();
                if line.ends_with('\r') {
                    line.pop();
                }
            }
            Some(read)
        };
        let header = loop {
            line_index += 1;
            match next_line(&mut line) {
                None => return Err(header_err("the file is empty".into())),
                Some(Err(e)) => return Err(header_err(format!("unreadable: {e}"))),
                Some(Ok(())) if line.trim().is_empty() => continue,
                Some(Ok(())) => break line.clone(),
            }
        };
        let mut splitter = LineSplitter::new();
        let header = Header::parse(&splitter.split(&header)).map_err(header_err)?;
        let mut rows = Vec::new();
        while let Some(read) = next_line(&mut line) {
            line_index += 1;
            let line_number = line_index;
            let (kind, capture) = match read {
                Err(e) => (None, Err(format!("unreadable: {e}"))),
                Ok(()) if line.trim().is_empty() => continue,
                Ok(()) => header.row(&splitter.split(&line)),
            };
            rows.push(CsvRow {
                line: line_number,
                kind,
                capture: capture.map_err(|message| CapturesError::Row {
                    origin: origin.to_string(),
                    row: line_number,
                    message,
                }),
            });
        }
        Ok(CsvRows {
            sensor_count: header.sensor_count,
            rows,
        })
    }

    /// [`CaptureSet::for_sensor_ids`] without a copy when the file's order is already `ids`
    /// (sensors 1 ..= n in order, the usual case): a large file is then held once.
    pub fn into_sensor_ids(self, ids: &[u32], origin: &str) -> Result<CaptureSet, CapturesError> {
        let in_order = ids.len() == self.sensor_count
            && ids.iter().enumerate().all(|(i, &id)| id as usize == i + 1);
        if in_order {
            return Ok(self);
        }
        self.for_sensor_ids(ids, origin)
    }

    /// The same captures with their counts in the order of `ids` (a rig's or a bundle's
    /// sensor list) instead of the file's `s01 … sNN` order: columns are looked up by sensor
    /// id, not by position. Fails naming the ids that are in one list but not the other.
    pub fn for_sensor_ids(&self, ids: &[u32], origin: &str) -> Result<CaptureSet, CapturesError> {
        let map = channel_map_by_id(self.sensor_count, ids).map_err(|message| {
            CapturesError::Content {
                origin: origin.to_string(),
                message,
            }
        })?;
        let pick = |v: &Vec<f64>| map.iter().map(|&c| v[c]).collect::<Vec<f64>>();
        Ok(CaptureSet {
            sensor_count: ids.len(),
            captures: self
                .captures
                .iter()
                .map(|c| Capture {
                    mean_counts: pick(&c.mean_counts),
                    std_counts: c.std_counts.as_ref().map(pick),
                    ..c.clone()
                })
                .collect(),
        })
    }
}

/// The rows of a captures CSV, each with its 1-based line number in the file.
#[derive(Debug)]
pub struct CsvRows {
    pub sensor_count: usize,
    pub rows: Vec<CsvRow>,
}

/// One row of a captures CSV.
#[derive(Debug)]
pub struct CsvRow {
    /// 1-based line number in the file (the header is line 1 unless blank lines precede it).
    pub line: usize,
    /// The row's `kind`, when that cell could be read (also for a row that failed later).
    pub kind: Option<StepKind>,
    pub capture: Result<Capture, CapturesError>,
}

/// Largest |coordinate| of a magnet position a captures file may give, metres: the platform
/// is well within it, and a far larger number (1e308) would overflow the field model.
pub const MAX_POSITION_M: f64 = 10.0;

/// At most this many characters of a file's content are quoted in a message.
pub const MAX_QUOTED_CHARS: usize = crate::toml_error::MAX_QUOTED_CHARS;

fn quote(text: &str) -> String {
    crate::toml_error::truncate_chars(text, MAX_QUOTED_CHARS)
}

/// For data whose sensors are `1 ..= sensor_count` in order (a captures CSV's `sNN` columns,
/// a frame's sensors, SPEC §9–10), the channel holding each channel of the sensors `ids`, in
/// their order: `3 · list index + axis` → `3 · (id − 1) + axis`. Fails naming the ids that
/// are missing from the data or from the list.
pub fn channel_map_by_id(sensor_count: usize, ids: &[u32]) -> Result<Vec<usize>, String> {
    let missing: Vec<u32> = ids
        .iter()
        .copied()
        .filter(|&id| id == 0 || id as usize > sensor_count)
        .collect();
    let mut listed = vec![false; sensor_count];
    let mut duplicate = Vec::new();
    for &id in ids {
        if let Some(seen) = (id as usize).checked_sub(1).and_then(|i| listed.get_mut(i)) {
            if *seen {
                duplicate.push(id);
            }
            *seen = true;
        }
    }
    let unlisted: Vec<usize> = (1..=sensor_count).filter(|&id| !listed[id - 1]).collect();
    let name = |ids: &[String]| id_list(ids);
    let mut problems = Vec::new();
    if !missing.is_empty() {
        problems.push(format!(
            "sensor id{} {} {} no columns in the data (it has sensors 1 to {sensor_count})",
            if missing.len() == 1 { "" } else { "s" },
            name(&missing.iter().map(u32::to_string).collect::<Vec<_>>()),
            if missing.len() == 1 { "has" } else { "have" },
        ));
    }
    if !duplicate.is_empty() {
        problems.push(format!(
            "sensor ids listed twice: {}",
            name(&duplicate.iter().map(u32::to_string).collect::<Vec<_>>())
        ));
    }
    if !unlisted.is_empty() {
        problems.push(format!(
            "the data's sensor{} {} {} not in the array",
            if unlisted.len() == 1 { "" } else { "s" },
            name(&unlisted.iter().map(usize::to_string).collect::<Vec<_>>()),
            if unlisted.len() == 1 { "is" } else { "are" },
        ));
    }
    if !problems.is_empty() {
        return Err(problems.join("; "));
    }
    Ok(ids
        .iter()
        .flat_map(|&id| {
            let base = 3 * (id as usize - 1);
            [base, base + 1, base + 2]
        })
        .collect())
}

/// `1, 2, 3 and 5 more`: at most eight ids.
fn id_list(ids: &[String]) -> String {
    const AT_MOST: usize = 8;
    let shown = ids[..ids.len().min(AT_MOST)].join(", ");
    if ids.len() > AT_MOST {
        format!("{shown} and {} more", ids.len() - AT_MOST)
    } else {
        shown
    }
}

/// The optional `run` column of a captures CSV (SPEC §10, "Runs"): one label per capture row,
/// in the order [`CaptureSet::read_csv`] gives the captures (blank lines skipped); `None` when
/// the file has no `run` column (one run). A label is the cell's text, trimmed; an empty cell
/// is `None`. The captures themselves ignore the column; a fit that estimates the offsets
/// gives each run after the first a background of its own
/// ([`crate::calibration::CalibrationInput::set_runs`]).
pub fn read_run_column<R: BufRead>(
    reader: R,
    origin: &str,
) -> Result<Option<Vec<Option<String>>>, CapturesError> {
    let mut lines = reader.lines();
    let header = loop {
        match lines.next() {
            None => return Ok(None),
            Some(Err(e)) => {
                return Err(CapturesError::Header {
                    origin: origin.to_string(),
                    message: format!("unreadable: {e}"),
                });
            }
            Some(Ok(l)) if l.trim().is_empty() => continue,
            Some(Ok(l)) => break l,
        }
    };
    let mut splitter = LineSplitter::new();
    let Some(col) = splitter
        .split(header.trim_start_matches('\u{feff}'))
        .iter()
        .position(|&n| n == "run")
    else {
        return Ok(None);
    };
    let mut runs = Vec::new();
    for (index, line) in lines.enumerate() {
        let line = line.map_err(|e| CapturesError::Row {
            origin: origin.to_string(),
            row: index + 2,
            message: format!("unreadable: {e}"),
        })?;
        if line.trim().is_empty() {
            continue;
        }
        let cell = splitter.split(&line).get(col).copied().unwrap_or("");
        runs.push((!cell.is_empty()).then(|| cell.to_string()));
    }
    Ok(Some(runs))
}

/// The columns of a captures CSV.
struct Header {
    names: Vec<String>,
    kind_col: usize,
    pose_cols: [usize; 7],
    sensor_count: usize,
    mean_cols: Vec<usize>,
    std_cols: Option<Vec<usize>>,
    time_col: Option<usize>,
}

impl Header {
    /// `names`: the header's cells (a byte-order mark before the first is ignored).
    fn parse(names: &[&str]) -> Result<Header, String> {
        let names: Vec<String> = names
            .iter()
            .enumerate()
            .map(|(i, n)| {
                if i == 0 {
                    n.trim_start_matches('\u{feff}').trim().to_string()
                } else {
                    n.to_string()
                }
            })
            .collect();
        let find = |name: &str| names.iter().position(|n| n == name);
        let kind_col = find("kind").ok_or("no `kind` column")?;
        let mut pose_cols = [0usize; 7];
        for (slot, name) in pose_cols
            .iter_mut()
            .zip(["x_m", "y_m", "z_m", "hx", "hy", "hz", "n_frames"])
        {
            *slot = find(name).ok_or_else(|| format!("no `{name}` column"))?;
        }
        // Sensor columns: sNN_a and sNN_a_std, any id from 1.
        let mut mean = std::collections::BTreeMap::new();
        let mut std = std::collections::BTreeMap::new();
        for (col, n) in names.iter().enumerate() {
            if let Some((id, axis, is_std)) = parse_sensor_column(n) {
                let target = if is_std { &mut std } else { &mut mean };
                if target.insert((id, axis), col).is_some() {
                    return Err(format!("column `{}` appears twice", quote(n)));
                }
            } else if !matches!(
                n.as_str(),
                "kind" | "x_m" | "y_m" | "z_m" | "hx" | "hy" | "hz" | "n_frames" | "t_s" | "run"
            ) {
                return Err(format!("unknown column `{}`", quote(n)));
            }
        }
        let sensor_count = mean
            .keys()
            .chain(std.keys())
            .map(|&(id, _)| id)
            .max()
            .unwrap_or(0);
        if sensor_count == 0 {
            return Err("no sensor columns (s01_x …)".into());
        }
        // Every channel of sensors 1 ..= the highest id, without allocating by the id: a
        // header naming s4000000000_x has a missing column long before that.
        let channel_cols = |map: &std::collections::BTreeMap<(usize, usize), usize>| {
            let mut cols = Vec::with_capacity(map.len());
            for (i, (&(id, axis), &col)) in map.iter().enumerate() {
                if (id - 1) * 3 + axis != i {
                    return Err(i);
                }
                cols.push(col);
            }
            if cols.len() != 3 * sensor_count {
                return Err(cols.len());
            }
            Ok(cols)
        };
        let mean_cols = channel_cols(&mean).map_err(|missing| {
            format!(
                "missing column `{}` ({sensor_count} sensors implied by the header)",
                channel_name(missing)
            )
        })?;
        let std_cols = if std.is_empty() {
            None
        } else {
            Some(channel_cols(&std).map_err(|missing| {
                format!(
                    "missing column `{}_std` (other _std columns are present)",
                    channel_name(missing)
                )
            })?)
        };
        let time_col = find("t_s");
        Ok(Header {
            names,
            kind_col,
            pose_cols,
            sensor_count,
            mean_cols,
            std_cols,
            time_col,
        })
    }

    /// The row's kind (when readable) and the capture or what is wrong with the row, from
    /// its cells.
    fn row(&self, cells: &[&str]) -> (Option<StepKind>, Result<Capture, String>) {
        let kind = self.kind_of(cells);
        (kind, self.capture(cells))
    }

    fn kind_of(&self, cells: &[&str]) -> Option<StepKind> {
        StepKind::parse(cells.get(self.kind_col)?)
    }

    fn capture(&self, cells: &[&str]) -> Result<Capture, String> {
        let names = &self.names;
        if cells.len() != names.len() {
            return Err(format!(
                "{} cells, the header has {} columns",
                cells.len(),
                names.len()
            ));
        }
        let kind = StepKind::parse(cells[self.kind_col]).ok_or_else(|| {
            format!(
                "kind `{}` is not baseline, pose, test or freehand",
                quote(cells[self.kind_col])
            )
        })?;
        let number = |col: usize| -> Result<Option<f64>, String> {
            let cell = cells[col];
            if cell.is_empty() {
                return Ok(None);
            }
            let v: f64 = crate::csv_line::parse_f64(cell).map_err(|_| {
                format!("column `{}`: `{}` is not a number", names[col], quote(cell))
            })?;
            if !v.is_finite() {
                return Err(format!(
                    "column `{}`: `{}` is not finite",
                    names[col],
                    quote(cell)
                ));
            }
            Ok(Some(v))
        };
        let mut pose_values = [None; 6];
        for (v, &col) in pose_values.iter_mut().zip(&self.pose_cols[..6]) {
            *v = number(col)?;
        }
        for (v, &col) in pose_values.iter().zip(&self.pose_cols[..3]) {
            if let Some(v) = v
                && v.abs() > MAX_POSITION_M
            {
                return Err(format!(
                    "column `{}`: {v:e} m is not a magnet position (beyond ±{MAX_POSITION_M} m)",
                    names[col]
                ));
            }
        }
        let pose = if let [Some(x), Some(y), Some(z), Some(hx), Some(hy), Some(hz)] = pose_values {
            let direction = Vector3::new(hx, hy, hz);
            let norm = direction.norm();
            if norm < 1e-9 {
                return Err("direction hx, hy, hz is zero".into());
            }
            if norm > 1e9 {
                return Err(format!(
                    "direction hx, hy, hz has length {norm:e}, too long to be a direction"
                ));
            }
            Some(MagnetPose::new(Vector3::new(x, y, z), direction))
        } else if pose_values.iter().any(Option::is_some) {
            return Err("pose columns x_m … hz are partly empty (give all six or none)".into());
        } else {
            None
        };
        if kind == StepKind::Freehand && pose.is_some() {
            // Freehand frames have no known pose (SPEC §10): a pose here is another kind's row.
            return Err("a freehand row has no pose: its columns x_m … hz must be empty".into());
        }
        let n_frames = match number(self.pose_cols[6])? {
            None => 1,
            Some(v) if v >= 1.0 && v.fract() == 0.0 && v <= u32::MAX as f64 => v as u32,
            Some(v) => {
                return Err(format!(
                    "column `n_frames`: {v} is not a positive whole number"
                ));
            }
        };
        let mut mean_counts = Vec::with_capacity(self.mean_cols.len());
        for &col in &self.mean_cols {
            mean_counts
                .push(number(col)?.ok_or_else(|| format!("column `{}` is empty", names[col]))?);
        }
        let std_counts = match &self.std_cols {
            Some(std_cols) => {
                let mut stds = Vec::with_capacity(std_cols.len());
                let mut any_empty = false;
                for &col in std_cols {
                    match number(col)? {
                        Some(v) if v < 0.0 => {
                            return Err(format!(
                                "column `{}`: standard deviation {v} is negative",
                                names[col]
                            ));
                        }
                        Some(v) => stds.push(v),
                        None => any_empty = true,
                    }
                }
                if any_empty { None } else { Some(stds) }
            }
            None => None,
        };
        let t_s = match self.time_col {
            Some(col) => number(col)?,
            None => None,
        };
        Ok(Capture {
            kind,
            pose,
            n_frames,
            mean_counts,
            std_counts,
            t_s,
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
    // Any id from 1 (`s1000_x` as `header_for` writes it); ids are u32 like the rig's.
    if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let id: usize = id.parse::<u32>().ok().filter(|&i| i >= 1)? as usize;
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
            t_s: None,
        };
        let pose = Capture {
            kind: StepKind::Pose,
            pose: Some(MagnetPose::new(Vector3::new(-0.12, 0.1, 0.0), Vector3::x())),
            n_frames: 100,
            mean_counts: (0..3 * n).map(|i| 36000.0 - i as f64 * 0.5).collect(),
            std_counts: with_std.then(|| vec![1.25; 3 * n]),
            t_s: None,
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
    fn freehand_rows_have_no_pose_and_round_trip() {
        let mut set = sample(true);
        set.captures.push(Capture {
            kind: StepKind::Freehand,
            pose: None,
            n_frames: 1,
            mean_counts: (0..15).map(|i| 36100.0 + i as f64).collect(),
            std_counts: None,
            t_s: Some(12.5),
        });
        let mut buf = Vec::new();
        set.write_csv(&mut buf).unwrap();
        let text = String::from_utf8(buf).unwrap();
        let row = text.lines().last().unwrap();
        assert!(row.starts_with("freehand,,,,,,,1,12.500,"), "{row}");
        let back = CaptureSet::read_csv(text.as_bytes(), "mem").unwrap();
        assert_eq!(back.captures[2], set.captures[2]);
        // Not a calibration pose: the poses are still those of the platform.
        assert_eq!(back.poses().count(), 2);
        // A freehand row with a pose is another kind's row.
        let bad = text.replace("freehand,,,,,,,1", "freehand,0.1,0.1,0,1,0,0,1");
        let err = CaptureSet::read_csv(bad.as_bytes(), "bad.csv")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("bad.csv")
                && err.contains("line 4")
                && err.contains("freehand row has no pose"),
            "{err}"
        );
        let unknown = text.replace("freehand,,,,,,,1", "wave,,,,,,,1");
        let err = CaptureSet::read_csv(unknown.as_bytes(), "u.csv")
            .unwrap_err()
            .to_string();
        assert!(err.contains("baseline, pose, test or freehand"), "{err}");
    }

    #[test]
    fn capture_times_round_trip_and_files_without_them_still_load() {
        let mut set = sample(true);
        set.captures[0].t_s = Some(0.0);
        set.captures[1].t_s = Some(12.345);
        let mut buf = Vec::new();
        set.write_csv(&mut buf).unwrap();
        let text = String::from_utf8(buf).unwrap();
        let header = text.lines().next().unwrap();
        assert!(
            header.starts_with("kind,x_m,y_m,z_m,hx,hy,hz,n_frames,t_s,s01_x"),
            "{header}"
        );
        assert_eq!(Columns::of_file_text(&text), Columns::ALL);
        assert_eq!(CaptureSet::read_csv(text.as_bytes(), "mem").unwrap(), set);
        // Without the column (older files, other tools): no times, nothing else changes.
        let old = sample(true);
        let mut buf = Vec::new();
        old.write_csv(&mut buf).unwrap();
        let back = CaptureSet::read_csv(buf.as_slice(), "mem").unwrap();
        assert!(back.captures.iter().all(|c| c.t_s.is_none()));
        assert!(!Columns::of_file_text(std::str::from_utf8(&buf).unwrap()).time);
        // An empty cell is no time; a bad one names its column.
        let e = error_for(
            "kind,x_m,y_m,z_m,hx,hy,hz,n_frames,t_s,s01_x,s01_y,s01_z\nbaseline,,,,,,,1,soon,1,2,3\n",
        );
        assert!(e.contains("column `t_s`") && e.contains("soon"), "{e}");
        let set = CaptureSet::read_csv(
            "kind,x_m,y_m,z_m,hx,hy,hz,n_frames,t_s,s01_x,s01_y,s01_z\nbaseline,,,,,,,1,,1,2,3\n"
                .as_bytes(),
            "mem",
        )
        .unwrap();
        assert_eq!(set.captures[0].t_s, None);
    }

    #[test]
    fn sensor_ids_past_999_round_trip() {
        let n = 1000;
        let set = CaptureSet {
            sensor_count: n,
            captures: vec![Capture {
                kind: StepKind::Pose,
                pose: Some(MagnetPose::new(Vector3::new(0.0, 0.1, 0.0), Vector3::y())),
                n_frames: 2,
                mean_counts: (0..3 * n).map(|i| i as f64).collect(),
                std_counts: Some(vec![0.5; 3 * n]),
                t_s: None,
            }],
        };
        let mut buf = Vec::new();
        set.write_csv(&mut buf).unwrap();
        let text = String::from_utf8(buf).unwrap();
        assert!(text.lines().next().unwrap().ends_with("s1000_z_std"));
        assert_eq!(CaptureSet::read_csv(text.as_bytes(), "mem").unwrap(), set);
    }

    #[test]
    fn a_huge_sensor_id_in_a_header_is_a_missing_column_not_an_allocation() {
        let e = error_for("kind,x_m,y_m,z_m,hx,hy,hz,n_frames,s4000000000_x\npose,,,,,,,1,3\n");
        assert!(e.contains("missing column `s01_x`"), "{e}");
        let e = error_for("kind,x_m,y_m,z_m,hx,hy,hz,n_frames,s01_x,s1_x\n");
        assert!(e.contains("appears twice"), "{e}");
    }

    #[test]
    fn columns_are_matched_to_a_list_of_sensors_by_id() {
        let set = sample(true);
        // Sensors listed 5 … 1: the first sensor's counts are column s05's.
        let reversed = set.for_sensor_ids(&[5, 4, 3, 2, 1], "mem").unwrap();
        let (a, b) = (&set.captures[1], &reversed.captures[1]);
        assert_eq!(b.mean_counts[0..3], a.mean_counts[12..15]);
        assert_eq!(b.mean_counts[12..15], a.mean_counts[0..3]);
        assert_eq!(
            b.std_counts.as_ref().unwrap().len(),
            a.std_counts.as_ref().unwrap().len()
        );
        assert_eq!(set.for_sensor_ids(&[1, 2, 3, 4, 5], "mem").unwrap(), set);
        assert_eq!(
            set.clone()
                .into_sensor_ids(&[1, 2, 3, 4, 5], "mem")
                .unwrap(),
            set
        );
        assert_eq!(
            set.clone()
                .into_sensor_ids(&[5, 4, 3, 2, 1], "mem")
                .unwrap(),
            reversed
        );

        let e = set
            .for_sensor_ids(&[1, 2, 3, 4, 99], "mem")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("mem")
                && e.contains("sensor id 99 has no columns")
                && e.contains("sensor 5 is not"),
            "{e}"
        );
        let e = channel_map_by_id(3, &[1, 1, 2]).unwrap_err();
        assert!(
            e.contains("listed twice: 1") && e.contains("sensor 3"),
            "{e}"
        );
    }

    #[test]
    fn a_long_cell_is_quoted_briefly_and_rows_are_file_lines() {
        let mut buf = Vec::new();
        sample(false).write_csv(&mut buf).unwrap();
        let good = String::from_utf8(buf).unwrap();
        let long = "y".repeat(100_000);
        let bad = good
            .replacen("36000.0000", &long, 1)
            .replacen('\n', "\n\n", 1);
        let e = error_for(&bad);
        assert!(e.len() < 400, "{} bytes", e.len());
        assert!(e.contains("line 4") && e.contains("s01_x"), "{e}");

        let bad = good.replacen("-0.12", "1e308", 1);
        let e = error_for(&bad);
        assert!(
            e.contains("line 3") && e.contains("x_m") && e.contains("1e308"),
            "{e}"
        );
    }

    #[test]
    fn rows_can_be_read_one_by_one() {
        let mut buf = Vec::new();
        sample(false).write_csv(&mut buf).unwrap();
        let text = String::from_utf8(buf)
            .unwrap()
            .replacen("36000.0000", "abc", 1);
        let rows = CaptureSet::read_csv_rows(text.as_bytes(), "mem").unwrap();
        assert_eq!(rows.rows.len(), 2);
        assert!(rows.rows[0].capture.is_ok());
        assert_eq!(rows.rows[1].line, 3);
        assert_eq!(rows.rows[1].kind, Some(StepKind::Pose));
        let e = rows.rows[1].capture.as_ref().unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("abc"), "{e}");
    }

    #[test]
    fn header_matches_spec() {
        let h = header_for(
            32,
            Columns {
                std: false,
                time: false,
            },
        );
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
            e.contains("caps.csv") && e.contains("line 3") && e.contains("s01_x"),
            "{e}"
        );

        let bad = good.replacen("36000.0000", "NaN", 1);
        assert!(error_for(&bad).contains("not finite"));
        let bad = good.replacen("36000.0000", "inf", 1);
        assert!(error_for(&bad).contains("not finite"));

        let truncated = &good[..good.len() - 20];
        let e = error_for(truncated);
        assert!(e.contains("line 3") && e.contains("cells"), "{e}");

        assert!(error_for("").contains("empty"));
        assert!(error_for("kind,x_m\n").contains("no `y_m`"));
        let e = error_for(good.lines().next().unwrap());
        assert!(e.contains("no capture rows"), "{e}");

        let bad = good.replacen("pose,", "posed,", 1);
        assert!(error_for(&bad).contains("kind `posed`"));

        // Quoted the way a spreadsheet writes them, the errors still name file, line, column.
        let quoted = quote_every_cell(&good);
        let bad = quoted.replacen("\"36000.0000\"", "\"abc\"", 1);
        let e = error_for(&bad);
        assert!(
            e.contains("caps.csv") && e.contains("line 3") && e.contains("s01_x"),
            "{e}"
        );
        let e = error_for(&quoted.replacen("\"kind\"", "\"kind\",\"x m\"", 1));
        assert!(
            e.contains("header") && e.contains("unknown column `x m`"),
            "{e}"
        );
    }

    /// `text` as a spreadsheet saves it: every cell in quotes, lines ending in CRLF.
    fn quote_every_cell(text: &str) -> String {
        text.lines()
            .map(|l| {
                let cells: Vec<String> = l.split(',').map(|c| format!("\"{c}\"")).collect();
                format!("{}\r\n", cells.join(","))
            })
            .collect()
    }

    /// SPEC §10: a captures file from a spreadsheet (quoted header and cells, a cell with a
    /// comma or an escaped quote in a column the parser ignores) reads as the bare file does.
    #[test]
    fn a_spreadsheets_quoted_header_and_cells_load() {
        for with_std in [false, true] {
            let set = sample(with_std);
            let mut buf = Vec::new();
            set.write_csv(&mut buf).unwrap();
            let bare = String::from_utf8(buf).unwrap();
            let quoted = quote_every_cell(&bare);
            assert!(quoted.starts_with("\"kind\",\"x_m\""), "{quoted}");
            let read = CaptureSet::read_csv(quoted.as_bytes(), "sheet.csv").unwrap();
            assert_eq!(
                read,
                CaptureSet::read_csv(bare.as_bytes(), "bare.csv").unwrap()
            );
            assert_eq!(Columns::of_file_text(&quoted), set.columns());
        }
        // The `run` column, quoted, with a label holding a comma and a quote.
        let mut buf = Vec::new();
        sample(false).write_csv(&mut buf).unwrap();
        let bare = String::from_utf8(buf).unwrap();
        let mut lines = bare.lines();
        let mut with_runs = format!("\"run\",{}\n", lines.next().unwrap());
        for (i, l) in lines.enumerate() {
            with_runs.push_str(&format!("\"bench, \"\"{i}\"\"\",{l}\n"));
        }
        let runs = read_run_column(with_runs.as_bytes(), "runs.csv")
            .unwrap()
            .unwrap();
        assert_eq!(runs[1].as_deref(), Some("bench, \"1\""));
        assert_eq!(
            CaptureSet::read_csv(with_runs.as_bytes(), "runs.csv").unwrap(),
            sample(false)
        );
    }
}

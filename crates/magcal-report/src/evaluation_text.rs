//! Sentences about an evaluation that the workbench's error-map screen and the report both
//! write, worded once.

use magcal_core::evaluation::ModelEvaluation;

/// "before: 31/33 converged, offsets from the file's baselines, 2 not located": how many of
/// the evaluated poses `m` (the nominal or the calibrated model, named by `label`) located.
pub fn fixes_line(label: &str, m: &ModelEvaluation) -> String {
    let mut line = format!(
        "{label}: {}/{} converged, {}",
        m.summary.converged,
        m.summary.points,
        m.offsets.describe()
    );
    if !m.failures.is_empty() {
        line.push_str(&format!(", {} not located", m.failures.len()));
    }
    line
}

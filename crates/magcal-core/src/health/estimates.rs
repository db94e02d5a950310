//! What health says of the unknowns a fit estimated besides the sensors (SPEC §6.1): offsets
//! estimated without a baseline (how well each was determined), and the magnetisation's tilt
//! per orientation (whether the mounts agree). Notes, one line each, in the report's words.

use crate::calibration::{CalibrationResult, OffsetEstimate};
// The holder's rule, named here for the report's notes.
pub use crate::holder::{TILT_DISAGREEMENT_MIN_RAD, TILT_DISAGREEMENT_SIGMA, orientation_notes};

/// Notes on a calibration result's estimated offsets and orientation tilts.
pub fn calibration_notes(result: &CalibrationResult) -> Vec<String> {
    let mut notes = Vec::new();
    if let Some(offsets) = &result.offsets {
        notes.extend(offset_notes(offsets));
    }
    notes.extend(orientation_notes(
        &result.orientation_tilts,
        result.per_orientation_rounds > 0,
    ));
    notes
}

/// How well the offsets were determined: the median and largest 1 σ in counts and µT, and
/// the channels above [`crate::calibration::offsets::POORLY_DETERMINED_UT`].
pub fn offset_notes(offsets: &OffsetEstimate) -> Vec<String> {
    let mut notes = vec![format!("{}.", capitalised(&offsets.describe()))];
    notes.extend(
        offsets
            .background_lines()
            .into_iter()
            .map(|l| format!("{}.", capitalised(&l))),
    );
    let poor = offsets.poorly_determined();
    if !poor.is_empty() {
        let list: Vec<String> = poor
            .iter()
            .take(6)
            .map(|&(c, ut)| format!("{} (± {ut:.2} µT)", crate::captures::channel_name(c)))
            .collect();
        notes.push(format!(
            "{} offset{} poorly determined by the poses (1 σ above {} µT): {}{}; poses that \
             vary the field more at these sensors, or a baseline, would fix them.",
            poor.len(),
            if poor.len() == 1 { " is" } else { "s are" },
            crate::calibration::offsets::POORLY_DETERMINED_UT,
            list.join(", "),
            if poor.len() > 6 { ", …" } else { "" }
        ));
    }
    notes
}

fn capitalised(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().chain(c).collect(),
        None => String::new(),
    }
}

//! What health says of the unknowns a fit estimated besides the sensors (SPEC §6.1): offsets
//! estimated without a baseline (how well each was determined), and the magnetisation's tilt
//! per orientation (whether the mounts agree). Notes, one line each, in the report's words.

use crate::calibration::{CalibrationResult, OffsetEstimate};
use crate::holder::{OrientationTilt, tilt_disagreement};

/// Orientations whose tilts differ by more than this many σ (their own and the others'
/// mean's, combined) disagree: the shared model does not fit these mounts.
pub const TILT_DISAGREEMENT_SIGMA: f64 = 4.0;
/// ... and by more than this (rad): a difference below it does not matter to a fix.
pub const TILT_DISAGREEMENT_MIN_RAD: f64 = 0.1 * std::f64::consts::PI / 180.0;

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

/// The per-orientation tilts and whether they agree; `per_orientation`: the fit used them.
pub fn orientation_notes(tilts: &[OrientationTilt], per_orientation: bool) -> Vec<String> {
    if tilts.len() < 2 {
        return Vec::new();
    }
    let list: Vec<String> = tilts
        .iter()
        .map(|t| {
            let d = t.nominal_direction;
            let sd = t
                .std_rad
                .map(|s| format!(" ± {:.2}°", s.norm().to_degrees()))
                .unwrap_or_default();
            format!(
                "({:.2}, {:.2}, {:.2}): {:.2}°{sd}",
                d.x,
                d.y,
                d.z,
                t.tilt.norm().atan().to_degrees()
            )
        })
        .collect();
    let mut notes = vec![format!(
        "Magnetisation off the holder's axis per orientation ({}): {}.",
        if per_orientation {
            "fitted per orientation"
        } else {
            "from the refined poses of a fit that shares one tilt"
        },
        list.join("; ")
    )];
    if let Some((z, rad)) = tilt_disagreement(tilts)
        && z > TILT_DISAGREEMENT_SIGMA
        && rad > TILT_DISAGREEMENT_MIN_RAD
    {
        notes.push(if per_orientation {
            format!(
                "The orientations' tilts differ by up to {:.2}° ({z:.0} σ): the mounts hold \
                 the magnet differently, and the fit estimated each one's own.",
                rad.to_degrees()
            )
        } else {
            format!(
                "Warning: the orientations' tilts disagree by up to {:.2}° ({z:.0} σ): one \
                 tilt shared by every mount does not fit this fixture. Fit with a tilt per \
                 orientation (`magcal fit --holder per-orientation`), or declare the mount's \
                 roll in the protocol (`[[mounts]]`, `roll_deg`).",
                rad.to_degrees()
            )
        });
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

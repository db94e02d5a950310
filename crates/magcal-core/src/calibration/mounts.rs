//! The magnetisation's tilt per orientation of the protocol (SPEC §6.1, "Mounts that differ"):
//! for a holder keyed to sit with another roll in one mount, or a fixture whose mounts differ,
//! one tilt shared by every mount is the wrong model.
//!
//! Each orientation's tilt is the mean of its poses' refined directions in that mount's frame
//! (`crate::holder::orientation_tilts`): the placement prior's centre estimated from the
//! poses, an EM step like the placement scatter's. The per-orientation fit starts from the
//! shared fit, then refits with each pose's prior centred on its orientation's tilt, until the
//! tilts move by less than [`CONVERGED_SIGMA`] of their σ (at most [`MAX_ROUNDS`] refits).

use super::{CalibrationError, CalibrationInput, CalibrationResult, FitOptions, FitProgress};
use crate::holder::{OrientationTilt, orientation_tilts};

/// Refits of the per-orientation model at most.
pub const MAX_ROUNDS: usize = 4;
/// The refits stop when no tilt component moved by more than this fraction of its σ.
pub const CONVERGED_SIGMA: f64 = 0.05;

/// The orientations' tilts from a bundle fit's refined poses.
pub fn tilts_of(input: &CalibrationInput, result: &CalibrationResult) -> Vec<OrientationTilt> {
    let poses: Vec<_> = result
        .refined_poses
        .iter()
        .map(|r| {
            (
                r.nominal.direction,
                input.holder.roll_rad(r.index),
                r.pose.direction,
            )
        })
        .collect();
    orientation_tilts(&poses)
}

/// The bundle fit with a tilt per orientation.
pub(crate) fn fit(
    input: &CalibrationInput,
    options: &FitOptions,
    progress: &mut dyn FnMut(&FitProgress<'_>) -> std::ops::ControlFlow<()>,
) -> Result<CalibrationResult, CalibrationError> {
    let mut shared = options.clone();
    shared.bundle.per_orientation_axis = false;
    let mut result = super::fit_problems(input, &input.sensor_problems(), &shared, progress)?;
    let mut tilts = result.orientation_tilts.clone();
    let mut own = shared.clone();
    // The tilt is in each pose's frame now; a shared one on top would be a second name for it.
    own.bundle.estimate_magnet_axis = false;
    let mut current = input.clone();
    for round in 1..=MAX_ROUNDS {
        current.holder.pose_frames = input
            .poses
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let roll = input.holder.roll_rad(i);
                tilts
                    .iter()
                    .find(|t| {
                        (t.nominal_direction - p.pose.direction).norm() < 1e-6 && t.roll_rad == roll
                    })
                    .map(OrientationTilt::frame)
            })
            .collect();
        let next = super::fit_problems(&current, &current.sensor_problems(), &own, progress)?;
        let moved = next
            .orientation_tilts
            .iter()
            .zip(&tilts)
            .map(|(a, b)| {
                let sd = b.std_rad.unwrap_or_default().map(|v| v.max(1e-9));
                (a.tilt - b.tilt).component_div(&sd).abs().max()
            })
            .fold(0.0, f64::max);
        tilts = next.orientation_tilts.clone();
        result = next;
        result.per_orientation_rounds = round;
        if moved < CONVERGED_SIGMA {
            break;
        }
    }
    Ok(result)
}

/// The fit summary's lines on the holder: each orientation's tilt when fitted per
/// orientation, or a warning when the shared model's orientations disagree (the health note's
/// words, [`crate::holder::orientation_notes`]).
pub fn summary_lines(result: &CalibrationResult) -> Vec<String> {
    let per_orientation = result.per_orientation_rounds > 0;
    let notes = crate::holder::orientation_notes(&result.orientation_tilts, per_orientation);
    if per_orientation {
        notes
    } else {
        notes.into_iter().skip(1).collect()
    }
}

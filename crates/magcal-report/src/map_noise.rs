//! The noise and clearance a Cramér–Rao map of the working volume is computed at, and the words
//! for where the noise came from: one rule for the workbench's map and the report's.

use magcal_core::captures::CaptureSet;
use magcal_core::evaluation;

/// Noise assumed for the Cramér–Rao map when the captures carry no spreads (as `magcal
/// evaluate` does), counts per channel and frame.
pub const ASSUMED_NOISE_COUNTS: f64 = 1.5;
/// Grid nodes keep this distance from the frame and from every sensor.
pub const MAP_CLEARANCE_M: f64 = 0.02;

/// Where the map's noise level comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseSource {
    /// RMS of the captures' per-channel spreads (baselines when they have them).
    Measured,
    /// The captures carry no spreads: [`ASSUMED_NOISE_COUNTS`].
    Assumed,
}

impl NoiseSource {
    pub fn describe(self) -> &'static str {
        match self {
            NoiseSource::Measured => "measured in the captures (RMS per-channel spread)",
            NoiseSource::Assumed => "assumed: the captures record no spread",
        }
    }
}

/// The noise the map uses for `captures`, counts per channel and frame, and where it came from.
pub fn map_noise_counts(captures: &CaptureSet) -> (f64, NoiseSource) {
    match evaluation::measured_noise_counts(captures) {
        Some(n) => (n, NoiseSource::Measured),
        None => (ASSUMED_NOISE_COUNTS, NoiseSource::Assumed),
    }
}

//! The protocol's reach check (SPEC §7.1): a protocol whose poses the rig cannot see (outside
//! its working volume, or too far for its sensors to hear the magnet) is refused before a
//! session is made, with the one line that says which step and what to change. It joins the
//! rig, its protocol, the nominal model and the working volume, so it sits above all four.

use crate::model::ArrayModel;
use crate::protocol::Protocol;
use crate::rig::Rig;

/// A protocol pose is within reach when the strongest field it puts on a sensor is at least
/// this many times the noise of one reading…
pub const REACH_MIN_SIGNAL_TO_NOISE: f64 = 20.0;
/// …and it lies in the rig's working volume, or outside it by at most this fraction of the
/// volume's largest half-extent (a pose at the edge is still calibrated well).
pub const REACH_TOLERANCE_FRACTION: f64 = 0.1;
/// The noise of one reading the reach check assumes when the caller knows none (counts): the
/// noise a healthy channel has (SPEC §8).
pub const REACH_DEFAULT_NOISE_COUNTS: f64 = 2.0;

/// A protocol that puts the magnet where the rig cannot see it (one line, SPEC §7.1).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct ReachError(pub String);

/// Refuses a protocol out of `rig`'s reach: a pose outside the rig's working volume (its
/// `[volume]`, or the one its sensors' layout implies; never the protocol's own poses) by more
/// than [`REACH_TOLERANCE_FRACTION`], or whose strongest field at a sensor is below
/// [`REACH_MIN_SIGNAL_TO_NOISE`] × `noise_counts` (`None`: [`REACH_DEFAULT_NOISE_COUNTS`]).
/// The message names the first such step, its distance from the nearest sensor and what to
/// change. `simulate` and the workbench's Start call it before a session is made.
pub fn check_reach(
    rig: &Rig,
    protocol: &Protocol,
    noise_counts: Option<f64>,
) -> Result<(), ReachError> {
    let (volume, source) = rig.working_volume(&[]);
    let model = ArrayModel::nominal(rig);
    let noise = noise_counts
        .filter(|n| n.is_finite() && *n > 0.0)
        .unwrap_or(REACH_DEFAULT_NOISE_COUNTS);
    let tolerance = REACH_TOLERANCE_FRACTION * volume.half_extents_m.max();
    let mut first: Option<String> = None;
    let mut failing = 0usize;
    for (index, step) in protocol.steps.iter().enumerate() {
        let Some(pose) = step.pose else {
            continue;
        };
        let nearest_m = rig
            .sensors
            .iter()
            .map(|s| (s.position_m - pose.position_m).norm())
            .fold(f64::INFINITY, f64::min);
        let outside_m = volume.distance_outside_m(&pose.position_m);
        let signal = model.predict_signal_counts(&pose);
        let strongest = signal
            .chunks_exact(3)
            .map(|c| (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt())
            .fold(0.0f64, f64::max);
        let why = if outside_m > tolerance {
            Some(format!(
                "{:.0} mm outside the rig's working volume ({}, {})",
                outside_m * 1e3,
                volume.describe(),
                source.describe()
            ))
        } else if strongest.is_nan() || strongest < REACH_MIN_SIGNAL_TO_NOISE * noise {
            Some(format!(
                "where its strongest field at a sensor, {strongest:.1} counts, is below \
                 {REACH_MIN_SIGNAL_TO_NOISE:.0} × the noise of {noise:.1} counts"
            ))
        } else {
            None
        };
        if let Some(why) = why {
            failing += 1;
            if first.is_none() {
                first = Some(format!(
                    "step {} ({}) puts the magnet {:.0} mm from the nearest sensor, {why}",
                    index + 1,
                    step.label.trim(),
                    nearest_m * 1e3
                ));
            }
        }
    }
    match first {
        None => Ok(()),
        Some(first) => Err(ReachError(format!(
            "protocol {} is out of the reach of rig {}: {first}{}; use a protocol whose poses \
             suit this rig, or set the rig's [volume] (shape and size, or range_m; SPEC §7.1)",
            protocol.name,
            rig.name,
            if failing > 1 {
                format!(" (and {} more steps)", failing - 1)
            } else {
                String::new()
            }
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PATCH: &str = include_str!("../../../assets/rigs/patch-4x4-ut.toml");
    const PATCH_PROTOCOL: &str = include_str!("../../../assets/protocols/patch-20-60mm.toml");

    #[test]
    fn the_reach_check_refuses_a_protocol_the_rig_cannot_see() {
        let patch = Rig::from_toml_str(PATCH, "patch.toml").unwrap();
        let own = Protocol::from_toml_str(PATCH_PROTOCOL, "patch protocol").unwrap();
        let paper = Protocol::default_protocol();
        check_reach(&Rig::default_rig(), &paper, Some(1.5)).unwrap();
        check_reach(&patch, &own, Some(1.5)).unwrap();
        let err = check_reach(&patch, &paper, Some(1.5))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("150 mm from the nearest sensor")
                && err.contains("outside the rig's working volume")
                && err.contains("(and 98 more steps)")
                && !err.contains('\n'),
            "{err}"
        );
        // Within the volume but too weak to see: a magnet ten thousand times weaker.
        let mut weak = patch.clone();
        weak.magnet.moment_am2 *= 1e-4;
        let err = check_reach(&weak, &own, Some(1.5)).unwrap_err().to_string();
        assert!(err.contains("below 20 × the noise of 1.5 counts"), "{err}");
    }
}

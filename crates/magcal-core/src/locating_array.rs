//! The array a magnet is located with, as `magcal locate`, `magcal track` and the Python
//! package make it: the model (a bundle's calibrated array or a rig's nominal one), the
//! readout whose rails mark clipped readings, the noise per channel that weights the fit, and
//! the working volume a cold start searches. One rule for which rig's readout applies to a
//! bundle (SPEC §12), so every consumer of a bundle locates alike.

use crate::bundle::{BundleError, CalibrationBundle};
use crate::localization::{LocateError, LocateOptions, RawLocator, WorkingVolume};
use crate::model::ArrayModel;
use crate::rig::{Readout, Rig};
use crate::tracking::{LiveTracker, ReZeroOptions, TrackingError};

/// The array to locate with.
#[derive(Debug, Clone)]
pub struct LocatingArray {
    pub model: ArrayModel,
    /// The readout whose rails mark clipped readings (`None` when the rig behind a bundle is
    /// unknown, so the rails are unknown).
    pub readout: Option<Readout>,
    /// The bundle's noise per channel (model order), when it has one.
    pub channel_noise_counts: Option<Vec<f64>>,
    /// Where a cold start searches ([`CalibrationBundle::working_volume`] or the rig's).
    pub volume: WorkingVolume,
    /// The rig a volume error names.
    pub rig_name: String,
}

impl LocatingArray {
    /// A bundle's array. It is checked against the rig it is used with (`rig`, or the
    /// built-in rig when the bundle names it) and refused, naming the ids, when its sensors
    /// are not that rig's; without `rig`, a bundle of another rig whose sensors happen to be
    /// the built-in rig's takes its readout, and any other has unknown rails. `origin` names
    /// the bundle in errors.
    pub fn from_bundle(
        bundle: &CalibrationBundle,
        rig: Option<&Rig>,
        origin: &str,
    ) -> Result<LocatingArray, BundleError> {
        let matched = match rig {
            Some(rig) => {
                bundle.check_rig(rig, origin)?;
                Some(rig.clone())
            }
            None => {
                let rig = Rig::default_rig();
                if bundle.rig_name == rig.name {
                    bundle.check_rig(&rig, origin)?;
                    Some(rig)
                } else {
                    bundle.check_rig(&rig, origin).is_ok().then_some(rig)
                }
            }
        };
        Ok(LocatingArray {
            model: bundle.to_array_model(),
            readout: matched.as_ref().map(|r| r.readout),
            channel_noise_counts: bundle.channel_noise_counts(),
            volume: bundle.working_volume(matched.as_ref()).0,
            rig_name: bundle.rig_name.clone(),
        })
    }

    /// A rig's nominal (uncalibrated) array.
    pub fn nominal(rig: &Rig) -> LocatingArray {
        LocatingArray {
            model: ArrayModel::nominal(rig),
            readout: Some(rig.readout),
            channel_noise_counts: None,
            volume: rig.working_volume(&[]).0,
            rig_name: rig.name.clone(),
        }
    }

    /// The model's offsets, 3 per sensor in model order: what a frame's raw counts lose when
    /// there is no better baseline.
    pub fn offsets_counts(&self) -> Vec<f64> {
        self.model
            .sensors
            .iter()
            .flat_map(|s| s.offset_counts.iter().copied())
            .collect()
    }

    /// The locator of `magcal locate`: cold starts over [`LocatingArray::volume`], readings
    /// at the rails left out, each channel weighted by its noise. An empty volume's error
    /// names the rig.
    pub fn locator(&self) -> Result<RawLocator, LocateError> {
        let options = LocateOptions {
            working_volume: Some(self.volume),
            ..LocateOptions::default()
        };
        RawLocator::with_channel_noise(
            &self.model,
            &options,
            self.readout,
            self.channel_noise_counts.clone(),
        )
        .map_err(|e| e.for_rig(&self.rig_name))
    }

    /// The tracker of `magcal track`: [`LiveTracker`] over this array, re-zeroing as
    /// `rezero` says and, with `baseline_seconds`, taking that long of the first frames as
    /// a baseline (SPEC §12.3).
    pub fn tracker(
        &self,
        rezero: ReZeroOptions,
        baseline_seconds: Option<f64>,
    ) -> Result<LiveTracker, TrackingError> {
        let mut tracker = LiveTracker::with_volume(
            &self.model,
            self.readout,
            self.channel_noise_counts.clone(),
            Some(self.volume),
        )?;
        tracker.set_rezero(rezero)?;
        if let Some(seconds) = baseline_seconds {
            tracker.start_baseline(seconds)?;
        }
        Ok(tracker)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A bundle of the built-in rig's sensors under another rig's name: the built-in rig's
    /// readout when it matches, no rails when another rig is given whose ids differ.
    #[test]
    fn a_bundle_takes_the_readout_of_the_rig_it_matches() {
        use crate::calibration::test_support::{perturbed_truth, synthetic_captures};
        use crate::calibration::{CalibrationInput, FitOptions, calibrate};
        let rig = Rig::default_rig();
        let truth = perturbed_truth(&rig, 4);
        let set = synthetic_captures(&rig, &truth, 1.5, 0.0, 5);
        let input = CalibrationInput::from_captures(&rig, &set).unwrap();
        let result = calibrate(&input, &FitOptions::default(), &mut |_| {
            std::ops::ControlFlow::Continue(())
        })
        .unwrap();
        let mut bundle = CalibrationBundle::from_result(&result, &input).unwrap();
        let array = LocatingArray::from_bundle(&bundle, None, "b.toml").unwrap();
        assert_eq!(array.readout, Some(rig.readout));
        assert_eq!(array.offsets_counts().len(), 3 * rig.sensor_count());

        bundle.rig_name = "another rig".into();
        let array = LocatingArray::from_bundle(&bundle, None, "b.toml").unwrap();
        assert_eq!(
            array.readout,
            Some(rig.readout),
            "its sensors are the built-in's"
        );

        bundle.sensors[0].id = 999;
        let array = LocatingArray::from_bundle(&bundle, None, "b.toml").unwrap();
        assert_eq!(array.readout, None, "no rig matches: rails unknown");
        let e = LocatingArray::from_bundle(&bundle, Some(&rig), "b.toml").unwrap_err();
        assert!(e.to_string().contains("b.toml does not fit rig"), "{e}");
    }
}

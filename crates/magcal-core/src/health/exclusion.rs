//! What an operator's exclusion means on a health report (SPEC §13.1): a sensor left out of
//! the fit has no fit-based findings of its own any more (the fit did not estimate it), so a
//! report checked against a fit without it would call it healthy. The exclusion keeps what it
//! was excluded for, and the report says so: "excluded: moved 4.1 mm beyond the 2 mm
//! tolerance (findings before exclusion: …)". The workbench's Health screen and `magcal
//! health` both say it with these functions; the reason is written when the sensor is
//! excluded ([`exclusion_reason`]), so it survives the refit that loses the findings.

use super::{
    ExclusionTarget, Finding, FindingKind, SensorHealth, Severity, SuggestedExclusions, Thresholds,
};
use crate::bundle::CalibrationBundle;
use crate::captures::CaptureSet;
use crate::rig::Rig;

/// A finding in a few words: "moved 4.1 mm beyond the 2 mm tolerance", "axes y 12° off
/// (tolerance 5°)", "noisy x".
pub fn finding_brief(f: &Finding, t: &Thresholds) -> String {
    let axis = f
        .axis
        .map(|a| format!(" {}", a.as_str()))
        .unwrap_or_default();
    match (f.kind, f.value) {
        (FindingKind::Moved, Some(mm)) => format!(
            "moved {mm:.1} mm beyond the {} mm tolerance",
            t.mount_tolerance_mm
        ),
        (FindingKind::Axes, Some(deg)) => format!(
            "axis{axis} {deg:.0}° off nominal, beyond the {}° tolerance",
            t.mount_tolerance_deg
        ),
        (FindingKind::Gain, Some(ratio)) => format!("gain{axis} {ratio:.2} × nominal"),
        (FindingKind::Residual, Some(ratio)) => {
            format!("residual {ratio:.1} × the array's median")
        }
        (FindingKind::Noisy, Some(counts)) => format!("noisy{axis}, {counts:.1} counts rms"),
        _ => format!("{}{axis}", f.kind.as_str()),
    }
}

/// The reason recorded when the operator excludes `sensor` from the fit, from its findings
/// at that moment: the worst finding in brief, then every flagged finding ("moved 4.1 mm
/// beyond the 2 mm tolerance (findings before exclusion: fail moved 4.1 mm beyond …, warn
/// residual 3.2 × the array's median)"). A sensor without flagged findings was excluded by
/// choice, and that is said.
pub fn exclusion_reason(sensor: &SensorHealth, t: &Thresholds) -> String {
    let mut flagged: Vec<&Finding> = sensor
        .findings
        .iter()
        // Not calibrated by the fit is a consequence of an exclusion, not a reason for one.
        .filter(|f| f.severity > Severity::Ok && f.kind != FindingKind::Uncalibrated)
        .collect();
    if flagged.is_empty() {
        return "excluded by choice (findings before exclusion: none)".into();
    }
    // Worst first; the order of the checks among equals.
    flagged.sort_by_key(|f| std::cmp::Reverse(f.severity));
    let listed = flagged
        .iter()
        .map(|f| format!("{} {}", f.severity.as_str(), finding_brief(f, t)))
        .collect::<Vec<_>>()
        .join(", ");
    format!(
        "{} (findings before exclusion: {listed})",
        finding_brief(flagged[0], t)
    )
}

/// "excluded: moved 4.1 mm beyond the 2 mm tolerance (findings before exclusion: …)" for a
/// sensor the operator excluded (as a whole), `None` for one that is not.
pub fn excluded_sensor_line(id: u32, exclusions: &SuggestedExclusions) -> Option<String> {
    let e = exclusions
        .items
        .iter()
        .find(|e| e.target == ExclusionTarget::Sensor { id })?;
    let reason = e.reason.trim();
    Some(if reason.is_empty() {
        "excluded (no reason recorded)".into()
    } else {
        format!("excluded: {reason}")
    })
}

/// What differs between the exclusions fit `fit_id` (its `bundle`) was made with and the
/// session's exclusions now, one clause each: "sensor 12 excluded since fit 3", "pose 4 no
/// longer excluded since fit 3". Empty when they are the same. The fit's own exclusions
/// beyond the operator's (what the solver left out by itself) are not the operator's change
/// and are compared as they are: both sides are what the fit's input applies.
pub fn exclusion_changes_since(
    fit_id: u32,
    bundle: &CalibrationBundle,
    now: &SuggestedExclusions,
    captures: &CaptureSet,
    rig: &Rig,
) -> Vec<String> {
    let then: Vec<ExclusionTarget> = bundle.excluded.iter().map(|e| e.item).collect();
    let now: Vec<ExclusionTarget> = now
        .to_calibration_exclusions(captures)
        .into_iter()
        .map(|e| e.item)
        .collect();
    let name = |item: &ExclusionTarget| super::describe_target(item, rig);
    let mut changes: Vec<String> = now
        .iter()
        .filter(|i| !then.contains(i))
        .map(|i| format!("{} excluded since fit {fit_id}", name(i)))
        .collect();
    changes.extend(
        then.iter()
            .filter(|i| !now.contains(i))
            // A channel of a sensor excluded now is in the sensor's exclusion.
            .filter(|i| match i {
                ExclusionTarget::Channel { index } => rig
                    .sensors
                    .get(index / 3)
                    .is_none_or(|s| !now.contains(&ExclusionTarget::Sensor { id: s.id })),
                _ => true,
            })
            .map(|i| format!("{} no longer excluded since fit {fit_id}", name(i))),
    );
    changes
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::exclusions::SuggestedExclusion;
    use crate::health::Axis;

    fn finding(kind: FindingKind, axis: Option<Axis>, severity: Severity, value: f64) -> Finding {
        Finding {
            kind,
            axis,
            severity,
            value: Some(value),
            message: format!("{} sentence", kind.as_str()),
        }
    }

    fn sensor(id: u32, findings: Vec<Finding>) -> SensorHealth {
        SensorHealth {
            id,
            index: 0,
            status: findings
                .iter()
                .map(|f| f.severity)
                .max()
                .unwrap_or(Severity::Ok),
            findings,
            channels: Default::default(),
            fit: None,
            drift: None,
        }
    }

    #[test]
    fn an_excluded_moved_sensor_says_why_and_what_was_found() {
        let report = sensor(
            12,
            vec![
                finding(FindingKind::Residual, None, Severity::Warn, 3.2),
                finding(FindingKind::Moved, None, Severity::Fail, 4.1),
            ],
        );
        let t = Thresholds {
            mount_tolerance_mm: 2.0,
            ..Thresholds::default()
        };
        let reason = exclusion_reason(&report, &t);
        assert_eq!(
            reason,
            "moved 4.1 mm beyond the 2 mm tolerance (findings before exclusion: fail moved 4.1 \
             mm beyond the 2 mm tolerance, warn residual 3.2 × the array's median)"
        );
        let exclusions = SuggestedExclusions {
            items: vec![SuggestedExclusion {
                target: ExclusionTarget::Sensor { id: 12 },
                reason,
            }],
        };
        let line = excluded_sensor_line(12, &exclusions).unwrap();
        assert!(
            line.starts_with("excluded: moved 4.1 mm beyond the 2 mm tolerance (findings"),
            "{line}"
        );
        assert!(excluded_sensor_line(11, &exclusions).is_none());
        let healthy = sensor(3, Vec::new());
        assert!(exclusion_reason(&healthy, &t).starts_with("excluded by choice"));
    }
}

//! The built-in protocols re-measure the offsets at each change of height (SPEC §5): a session
//! written by `magcal simulate` has a baseline at the start, before every height and at the
//! end, in time order.

use std::path::Path;

use magcal_core::captures::CaptureSet;
use magcal_core::protocol::{Protocol, StepKind};

use super::support::magcal;

/// Height (y, m) of a capture's nominal pose.
fn height_m(c: &magcal_core::captures::Capture) -> Option<f64> {
    c.pose.map(|p| p.position_m.y)
}

#[test]
fn simulate_takes_a_baseline_at_each_change_of_height() {
    let tmp = tempfile::tempdir().unwrap();
    for (protocol, baselines_expected, rows) in [
        ("paper", vec![0, 34, 68, 102], 103),
        ("paper-with-test", vec![0, 34, 68, 102, 114, 126, 138], 139),
    ] {
        let dir = tmp.path().join(protocol);
        let (ok, stdout, stderr) = magcal(&[
            "simulate",
            "--protocol",
            protocol,
            "--frames",
            "4",
            "--test-poses",
            "0",
            "--out",
            dir.to_str().unwrap(),
        ]);
        assert!(ok, "{stderr}");
        assert!(
            stdout.contains(&format!("({} baselines,", baselines_expected.len())),
            "{stdout}"
        );
        let set = CaptureSet::load_csv(&dir.join("captures.csv")).unwrap();
        assert_eq!(set.captures.len(), rows, "{protocol}");
        let baselines: Vec<usize> = (0..rows)
            .filter(|&i| set.captures[i].kind == StepKind::Baseline)
            .collect();
        assert_eq!(baselines, baselines_expected, "{protocol}");
        // Every change of height between two poses has a baseline between them, and every
        // baseline but the first and last stands at one.
        for i in 1..rows {
            let (before, here) = (&set.captures[i - 1], &set.captures[i]);
            if here.kind != StepKind::Baseline && before.kind != StepKind::Baseline {
                assert_eq!(height_m(before), height_m(here), "{protocol} row {i}");
            }
        }
        for &b in &baselines_expected[1..baselines_expected.len() - 1] {
            let (before, after) = (&set.captures[b - 1], &set.captures[b + 1]);
            assert_ne!(height_m(before), height_m(after), "{protocol} row {b}");
        }
        // In time order: every capture has a time, none before the one before it.
        let times: Vec<f64> = set
            .captures
            .iter()
            .map(|c| c.t_s.expect("every capture has its time"))
            .collect();
        assert!(
            times.windows(2).all(|w| w[0] <= w[1]),
            "{protocol}: {times:?}"
        );
        // The session's copy of the protocol gives the same steps back.
        let copy = Protocol::load(&dir.join("protocol.toml")).unwrap();
        let built_in = Protocol::load_or_default(Some(Path::new(protocol))).unwrap();
        assert_eq!(copy.steps, built_in.steps, "{protocol}");
    }
}

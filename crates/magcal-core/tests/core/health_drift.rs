//! The drift check on simulated sessions whose offsets drift: the simulator's offsets hold, so
//! a drift is added as a linear ramp in time (the capture order: the simulator stamps no t_s)
//! to every capture of the set, as a warming board would move them.

use magcal_core::captures::CaptureSet;
use magcal_core::health::{self, FindingKind, HealthReport, Severity, Thresholds};
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, simulate_session};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

fn session(seed: u64) -> (Rig, CaptureSet) {
    let rig = Rig::default_rig();
    let config = SimConfig {
        seed,
        frames_per_step: Some(20),
        test_poses: 0,
        ..SimConfig::default()
    };
    let sim = simulate_session(&rig, &Protocol::default_protocol(), &config);
    (rig, sim.captures)
}

/// Adds `drift_ut[sensor]` (x, y, z), reached at the last capture, as a ramp over the captures.
fn with_drift(rig: &Rig, captures: &CaptureSet, drift_ut: &[[f64; 3]]) -> CaptureSet {
    let counts_per_ut = rig.readout.counts_per_tesla() * 1e-6;
    let mut out = captures.clone();
    let last = (out.captures.len() - 1) as f64;
    for (i, c) in out.captures.iter_mut().enumerate() {
        let f = i as f64 / last;
        for (s, d) in drift_ut.iter().enumerate() {
            for (a, d) in d.iter().enumerate() {
                c.mean_counts[3 * s + a] += f * d * counts_per_ut;
            }
        }
    }
    out
}

fn gaussian_drifts(rng: &mut ChaCha8Rng, n: usize, sigma_ut: f64) -> Vec<[f64; 3]> {
    (0..n)
        .map(|_| {
            [0, 1, 2].map(|_| {
                let z: f64 = StandardNormal.sample(rng);
                sigma_ut * z
            })
        })
        .collect()
}

fn check(rig: &Rig, captures: &CaptureSet) -> HealthReport {
    health::assess(rig, captures, None, &Thresholds::default()).unwrap()
}

/// (sensor id, severity) of every drift finding.
fn drift_flags(report: &HealthReport) -> Vec<(u32, Severity)> {
    report
        .sensors
        .iter()
        .flat_map(|s| {
            s.findings
                .iter()
                .filter(|f| f.kind == FindingKind::Drift)
                .map(move |f| (s.id, f.severity))
        })
        .collect()
}

#[test]
fn one_sensor_with_ten_times_the_drift_is_flagged_and_named() {
    let (rig, captures) = session(11);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    // A common warm-up of 0.3 µT with a 0.03 µT spread per axis; sensor 17 (index 16) drifts
    // ten times the common part.
    let common = [0.2, -0.15, 0.16];
    let mut drifts: Vec<[f64; 3]> = gaussian_drifts(&mut rng, 32, 0.03)
        .into_iter()
        .map(|e| [0, 1, 2].map(|a| common[a] + e[a]))
        .collect();
    drifts[16] = common.map(|c| 10.0 * c);
    let report = check(&rig, &with_drift(&rig, &captures, &drifts));
    assert!(report.drift.checked(), "{:?}", report.drift);
    assert_eq!(drift_flags(&report), vec![(17, Severity::Fail)]);
    let s = report.sensor(17).unwrap();
    let d = s.drift.unwrap();
    let expected_ut = 10.0 * common.iter().map(|c| c * c).sum::<f64>().sqrt();
    assert!(
        (d.magnitude_ut - expected_ut).abs() < 0.02,
        "{} vs {expected_ut}",
        d.magnitude_ut
    );
    let finding = s
        .findings
        .iter()
        .find(|f| f.kind == FindingKind::Drift)
        .unwrap();
    let median = report.drift.median_ut.unwrap();
    assert!((median - 0.3).abs() < 0.05, "median {median}");
    for part in [
        "Sensor 17's offset drifted".to_string(),
        format!("{:.2} µT", d.magnitude_ut),
        format!("{:.0} counts", d.magnitude_counts),
        format!("peers' median is {median:.2} µT"),
        "moved while the others held".to_string(),
        "interpolated".to_string(),
    ] {
        assert!(
            finding.message.contains(&part),
            "{part:?} in {}",
            finding.message
        );
    }
    // A failure is a suggested exclusion, with the drift as its reason.
    let exclusions = report.suggested_exclusions();
    assert_eq!(exclusions.sensor_ids(), vec![17]);
    assert!(
        exclusions.items[0].reason.contains("drift"),
        "{:?}",
        exclusions.items
    );
    // Every sensor's drift is in the JSON, flagged or not, with what it was compared against.
    let json = report.to_json();
    for (i, s) in json["sensors"].as_array().unwrap().iter().enumerate() {
        let ut = s["drift"]["magnitude_ut"].as_f64().unwrap();
        assert!((ut - report.sensors[i].drift.unwrap().magnitude_ut).abs() < 1e-12);
        assert_eq!(s["drift"]["drift_counts"].as_array().unwrap().len(), 3);
    }
    assert_eq!(json["drift"]["skipped"], serde_json::Value::Null);
    assert!(json["drift"]["median_ut"].is_number());
    let largest = format!("largest {:.3} µT at sensor 17", d.magnitude_ut);
    assert!(
        json["drift"]["description"]
            .as_str()
            .unwrap()
            .contains(&largest),
        "{}",
        json["drift"]
    );

    // Half as far out, above the warning but under the failure: a warning.
    drifts[16] = common.map(|c| 3.0 * c);
    let report = check(&rig, &with_drift(&rig, &captures, &drifts));
    assert_eq!(drift_flags(&report), vec![(17, Severity::Warn)]);
    assert!(report.suggested_exclusions().is_empty());
}

#[test]
fn a_uniform_drift_flags_nothing() {
    let (rig, captures) = session(12);
    // Every board warms the same: 1.47 µT on every sensor, far above the floors.
    let drifts = vec![[1.0, -0.9, 0.6]; 32];
    let report = check(&rig, &with_drift(&rig, &captures, &drifts));
    assert!(report.drift.checked());
    assert_eq!(drift_flags(&report), vec![]);
    let median = report.drift.median_ut.unwrap();
    let expected = (1.0f64 + 0.81 + 0.36).sqrt();
    assert!((median - expected).abs() < 0.01, "median {median}");
    // The same drift in opposite directions is the same magnitude: still nothing.
    let mixed: Vec<[f64; 3]> = (0..32)
        .map(|i| {
            if i % 2 == 0 {
                [1.0, -0.9, 0.6]
            } else {
                [-0.6, 1.0, 0.9]
            }
        })
        .collect();
    assert_eq!(
        drift_flags(&check(&rig, &with_drift(&rig, &captures, &mixed))),
        vec![]
    );
}

#[test]
fn a_quiet_array_does_not_flag_its_baseline_noise() {
    // No drift at all: the drifts are the noise of two 20-frame baselines; the MAD is tiny, so
    // only the floor keeps the largest of them from standing out.
    for seed in [1, 2, 3] {
        let (rig, captures) = session(seed);
        let report = check(&rig, &captures);
        assert!(report.drift.checked());
        let largest = report
            .sensors
            .iter()
            .map(|s| s.drift.unwrap().magnitude_ut)
            .fold(0.0, f64::max);
        eprintln!("quiet array, seed {seed}: largest drift {largest:.4} µT");
        assert!(largest < 0.05, "seed {seed}: largest drift {largest} µT");
        assert_eq!(drift_flags(&report), vec![], "seed {seed}");
    }
}

#[test]
fn healthy_drift_spread_rarely_flags() {
    // Peers that drift independently, normal per axis (no common part: the widest spread of
    // magnitudes a healthy array gives, Maxwell-distributed), at 0.2 µT per axis.
    let (rig, captures) = session(21);
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let trials = 2000;
    let mut warned = 0;
    let mut failed = 0;
    for _ in 0..trials {
        let drifts = gaussian_drifts(&mut rng, 32, 0.2);
        let flags = drift_flags(&check(&rig, &with_drift(&rig, &captures, &drifts)));
        warned += usize::from(!flags.is_empty());
        failed += usize::from(flags.iter().any(|(_, s)| *s == Severity::Fail));
    }
    eprintln!("healthy Maxwell drift spread: {warned} of {trials} arrays warned, {failed} failed");
    assert!(
        warned * 100 <= trials,
        "{warned} of {trials} healthy arrays flagged"
    );
    assert_eq!(failed, 0);
}

#[test]
fn with_one_baseline_the_check_is_skipped_and_says_why() {
    let (rig, captures) = session(13);
    let mut first = true;
    let mut one = captures.clone();
    one.captures.retain(|c| {
        let keep = c.kind != magcal_core::protocol::StepKind::Baseline || first;
        if c.kind == magcal_core::protocol::StepKind::Baseline {
            first = false;
        }
        keep
    });
    assert_eq!(one.baselines().count(), 1);
    let drifts = vec![[1.0, 0.0, 0.0]; 32];
    let report = check(&rig, &with_drift(&rig, &one, &drifts));
    assert!(!report.drift.checked());
    assert_eq!(report.drift.baselines, 1);
    let why = report.drift.skipped.as_deref().unwrap();
    assert!(
        why.starts_with("one baseline: the drift check needs two"),
        "{why}"
    );
    assert!(
        report
            .notes
            .iter()
            .any(|n| n.starts_with("The drift check was skipped: one baseline")),
        "{:?}",
        report.notes
    );
    assert!(report.sensors.iter().all(|s| s.drift.is_none()));
    assert_eq!(drift_flags(&report), vec![]);
    let json = report.to_json();
    assert!(
        json["drift"]["skipped"]
            .as_str()
            .unwrap()
            .contains("one baseline")
    );
    assert_eq!(json["sensors"][0]["drift"], serde_json::Value::Null);
}

#[test]
fn real_bench_sessions_flag_no_healthy_drift() {
    // The simulator's real bench: every channel's offset warms up (σ 0.3 µT) and wanders
    // (σ 0.2 µT/h) on its own, on the virtual clock of a session as long as at the bench.
    let rig = Rig::default_rig();
    let mut flagged = 0;
    let mut largest_sigmas: f64 = 0.0;
    let mut medians = Vec::new();
    let seeds = 12u64;
    for seed in 0..seeds {
        let config = SimConfig {
            seed,
            frames_per_step: Some(20),
            ..SimConfig::default().real_bench()
        };
        let sim = simulate_session(&rig, &Protocol::default_protocol(), &config);
        let report = check(&rig, &sim.captures);
        assert!(report.drift.checked(), "{:?}", report.drift);
        flagged += usize::from(!drift_flags(&report).is_empty());
        medians.push(report.drift.median_ut.unwrap());
        for s in &report.sensors {
            largest_sigmas = largest_sigmas.max(s.drift.unwrap().robust_sigmas.unwrap_or(0.0));
        }
        assert!(
            drift_flags(&report)
                .iter()
                .all(|(_, s)| *s < Severity::Fail),
            "seed {seed}: {:?}",
            drift_flags(&report)
        );
    }
    eprintln!(
        "real bench: {flagged} of {seeds} sessions flagged; medians {medians:.3?} µT; largest \
         {largest_sigmas:.1} robust σ"
    );
    assert!(
        flagged <= 1,
        "{flagged} of {seeds} healthy real-bench sessions flagged"
    );
    // The drift is there to be seen: tenths of a µT.
    assert!(medians.iter().all(|&m| m > 0.05), "{medians:?}");
}

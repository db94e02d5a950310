//! The bundle fit's memory on many poses (a session far larger than a protocol's): a 2400-pose session on an
//! 8-sensor rig is fitted within a budget that the fit's old reduced pose system (a dense
//! 12 000 × 12 000 matrix, 1.15 GB, and as much again for its inverse) cannot fit in, and its
//! measured peak stays under the core's own estimate, the figure the fit refuses by
//! ([`calibration::working_memory_bytes`]).
//!
//! Its own test binary: the global allocator here counts every allocation of the process and
//! refuses any beyond the budget (the process then aborts: "memory allocation of … failed").

use std::alloc::{GlobalAlloc, Layout, System};
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicUsize, Ordering};

use magcal_core::calibration::{self, CalibrationInput, FitOptions, Method};
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, simulate_session};

/// What the whole test process may hold at once.
const BUDGET_BYTES: usize = 400_000_000;

struct Budget;

static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator; only counts, and refuses (null) over the budget.
unsafe impl GlobalAlloc for Budget {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let now = CURRENT.fetch_add(layout.size(), Ordering::SeqCst) + layout.size();
        if now > BUDGET_BYTES {
            CURRENT.fetch_sub(layout.size(), Ordering::SeqCst);
            return std::ptr::null_mut();
        }
        PEAK.fetch_max(now, Ordering::SeqCst);
        // SAFETY: the caller's layout, as GlobalAlloc requires.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        CURRENT.fetch_sub(layout.size(), Ordering::SeqCst);
        // SAFETY: allocated by `alloc` above with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Budget = Budget;

/// The default rig's sensors 1, 5, 9 … (8, over every layer).
fn small_rig() -> Rig {
    let mut rig = Rig::default_rig();
    rig.name = "every-fourth-8".into();
    rig.sensors = rig.sensors.into_iter().step_by(4).collect();
    rig
}

/// The default protocol's poses again and again, `poses` in all, after one baseline.
fn long_protocol(poses: usize) -> Protocol {
    let mut protocol = Protocol::default_protocol();
    let baseline = protocol.steps[0].clone();
    assert_eq!(baseline.kind, StepKind::Baseline);
    let pose_steps: Vec<_> = protocol
        .steps
        .iter()
        .filter(|s| s.kind == StepKind::Pose)
        .cloned()
        .collect();
    protocol.steps = std::iter::once(baseline)
        .chain(pose_steps.iter().cycle().take(poses).cloned())
        .collect();
    protocol
}

#[test]
fn a_bundle_fit_of_2400_poses_stays_within_its_estimate() {
    fit_within_estimate(small_rig(), 2400);
}

/// The large case: 10 000 poses on the built-in 32-sensor rig (about a minute; run with
/// `--ignored --nocapture` to see the figures).
#[test]
#[ignore]
fn the_issues_10000_poses_of_32_sensors() {
    fit_within_estimate(Rig::default_rig(), 10_000);
}

fn fit_within_estimate(rig: Rig, poses: usize) {
    let config = SimConfig {
        seed: 25,
        frames_per_step: Some(4),
        ..SimConfig::default()
    };
    let session = simulate_session(&rig, &long_protocol(poses), &config);
    let input = CalibrationInput::from_captures(&rig, &session.captures).expect("valid input");
    assert_eq!(input.poses.len(), poses);
    let options = FitOptions::with_method(Method::Bundle);
    let estimate = calibration::working_memory_bytes(&options, rig.sensor_count(), poses);
    let before = CURRENT.load(Ordering::SeqCst);
    PEAK.store(before, Ordering::SeqCst);
    let started = std::time::Instant::now();
    let result = calibration::calibrate(&input, &options, &mut |_| ControlFlow::Continue(()))
        .expect("the fit runs within the budget");
    let peak = PEAK.load(Ordering::SeqCst) - before;
    println!(
        "{poses} poses × {} sensors: peak {:.1} MB above the input, estimate {:.1} MB, {:.1} s",
        rig.sensor_count(),
        peak as f64 / 1e6,
        estimate as f64 / 1e6,
        started.elapsed().as_secs_f64()
    );
    assert!(
        peak <= estimate as usize,
        "peak {peak} over the estimate {estimate}"
    );
    // The estimate is near the peak, not a blanket figure.
    assert!(
        estimate as usize <= 4 * peak,
        "estimate {estimate}, peak {peak}"
    );
    // And the fit is a fit: every sensor fitted, poses refined, placement estimated.
    assert!(result.sensors.iter().all(|s| s.fitted));
    assert_eq!(result.refined_poses.len(), poses);
    let placement = result.robust.as_ref().expect("bundle report").placement;
    assert!(placement.estimated, "{}", placement.describe());
    let truth = session.truth.array_model();
    for (s, t) in result.sensors.iter().zip(&truth.sensors) {
        let error_m = (s.position_m - t.position_m).norm();
        assert!(error_m < 1e-3, "sensor {} off by {error_m} m", s.id);
    }
}

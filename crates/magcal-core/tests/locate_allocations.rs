//! A fix allocates nothing once its locator has served one (issue 23, item 2): warm and cold
//! fixes, with and without the uniform background, and raw fixes through a `RawLocator`,
//! counted by a global allocator that counts every allocation of this test binary's thread.
//!
//! Its own test binary: the global allocator here sees the whole process.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use magcal_core::localization::{LocateOptions, Locator, RawLocator};
use magcal_core::model::ArrayModel;
use magcal_core::physics::MagnetPose;
use magcal_core::rig::Rig;
use nalgebra::Vector3;

struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; only counts (per thread, so the test harness's
// other threads do not disturb the count).
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        // SAFETY: the caller's layout, as GlobalAlloc requires.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: allocated by `alloc` above with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        // SAFETY: as `GlobalAlloc::realloc` requires, forwarded.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations_during(f: impl FnOnce()) -> usize {
    let before = ALLOCATIONS.with(Cell::get);
    f();
    ALLOCATIONS.with(Cell::get) - before
}

fn poses() -> Vec<MagnetPose> {
    [
        ([0.02, 0.12, -0.03], [0.0, 0.0, 1.0]),
        ([-0.05, 0.2, 0.04], [0.3, -0.8, 0.2]),
        ([0.08, 0.06, 0.0], [-1.0, 0.2, 0.4]),
    ]
    .iter()
    .map(|(p, h)| MagnetPose::new(Vector3::from(*p), Vector3::from(*h)))
    .collect()
}

#[test]
fn warm_and_cold_fixes_allocate_nothing() {
    let rig = Rig::default_rig();
    let model = ArrayModel::nominal(&rig);
    for estimate_background in [false, true] {
        let options = LocateOptions {
            working_volume: Some(rig.working_volume(&[]).0),
            estimate_background,
            ..LocateOptions::default()
        };
        let locator = Locator::new(&model, &options).expect("locator");
        let poses = poses();
        let signals: Vec<Vec<f64>> = poses
            .iter()
            .map(|p| model.predict_signal_counts(p))
            .collect();
        // The first fix sizes the locator's buffers.
        locator.locate(&signals[0], None).expect("fix");
        let mut fixes = Vec::with_capacity(2 * signals.len());
        let n = allocations_during(|| {
            for (signal, pose) in signals.iter().zip(&poses) {
                fixes.push(locator.locate(signal, None).expect("cold fix"));
                fixes.push(locator.locate(signal, Some(pose)).expect("warm fix"));
            }
        });
        assert!(
            fixes.iter().all(|f| f.converged),
            "background {estimate_background}"
        );
        assert_eq!(
            n,
            0,
            "{n} allocations in {} fixes (background {estimate_background})",
            fixes.len()
        );
    }
}

#[test]
fn raw_fixes_allocate_nothing() {
    let rig = Rig::default_rig();
    let model = ArrayModel::nominal(&rig);
    let options = LocateOptions {
        working_volume: Some(rig.working_volume(&[]).0),
        ..LocateOptions::default()
    };
    let mut locator = RawLocator::new(&model, &options, Some(rig.readout)).expect("locator");
    let offsets = model.predict_raw_counts(None);
    let poses = poses();
    let frames: Vec<Vec<f64>> = poses
        .iter()
        .map(|p| model.predict_raw_counts(Some(p)))
        .collect();
    locator.locate(&frames[0], &offsets, None).expect("fix");
    let mut converged = 0;
    let n = allocations_during(|| {
        for (frame, pose) in frames.iter().zip(&poses) {
            let raw = locator.locate(frame, &offsets, Some(pose)).expect("fix");
            converged += usize::from(raw.fix.converged && raw.clipped_channels.is_empty());
        }
    });
    assert_eq!(converged, frames.len());
    assert_eq!(n, 0, "{n} allocations in {} raw fixes", frames.len());
}

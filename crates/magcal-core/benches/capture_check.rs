//! One capture check ([`magcal_core::capture_check`]) as the workbench runs it on the UI
//! thread (at most 4 times a second): the built-in ring, the nominal model, a quarter second
//! of frames (25) averaged. A pose at its step (a warm locate, and a cold one when the warm fix
//! leaves more than 5 % unexplained, as the nominal model does), a magnet at another place (warm
//! and cold), and a baseline.
//!
//! Measured in the benchmarking thread's CPU time ([`cpu_time`]), not wall time.

mod cpu_time;

use std::hint::black_box;

use cpu_time::ThreadCpuTime;
use criterion::{Criterion, criterion_group, criterion_main};
use magcal_core::capture_check::{CaptureChecker, PoseTolerance, Reading};
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, VirtualRig};

fn bench(c: &mut Criterion<ThreadCpuTime>) {
    let rig = Rig::default_rig();
    let protocol = Protocol::default_protocol();
    let mut sim = VirtualRig::new(rig.clone(), SimConfig::default());
    sim.place_magnet(None);
    let baseline = sim.capture(StepKind::Baseline, None, protocol.baseline_frames);
    let again = sim.capture(StepKind::Baseline, None, 25);
    let i = protocol
        .steps
        .iter()
        .position(|s| s.kind == StepKind::Pose)
        .expect("a pose step");
    let step = protocol.steps[i].clone();
    let pose = step.pose.expect("a pose");
    sim.place_magnet(Some(pose));
    let at = sim.capture(StepKind::Pose, Some(pose), 25);
    let far = protocol
        .steps
        .iter()
        .filter_map(|s| s.pose)
        .max_by(|a, b| {
            let d = |p: &magcal_core::physics::MagnetPose| (p.position_m - pose.position_m).norm();
            d(a).total_cmp(&d(b))
        })
        .expect("poses");
    sim.place_magnet(Some(far));
    let elsewhere = sim.capture(StepKind::Pose, Some(pose), 25);
    let mut checker =
        CaptureChecker::for_rig(&rig, &protocol.steps, None, PoseTolerance::default())
            .expect("a checker");
    let mut group = c.benchmark_group("capture_check");
    group.bench_function("pose_at_its_step", |b| {
        b.iter(|| {
            black_box(checker.check_step(&step, i, &Reading::of_capture(&at), Some(&baseline)))
        })
    });
    group.bench_function("pose_elsewhere", |b| {
        b.iter(|| {
            black_box(checker.check_step(
                &step,
                i,
                &Reading::of_capture(&elsewhere),
                Some(&baseline),
            ))
        })
    });
    group.bench_function("baseline", |b| {
        b.iter(|| {
            black_box(checker.check_step(
                &protocol.steps[0],
                0,
                &Reading::of_capture(&again),
                Some(&baseline),
            ))
        })
    });
    group.bench_function("build_checker", |b| {
        b.iter(|| {
            black_box(
                CaptureChecker::for_rig(&rig, &protocol.steps, None, PoseTolerance::default())
                    .expect("a checker"),
            )
        })
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = cpu_time::criterion();
    targets = bench
}
criterion_main!(benches);

//! Any text given as a protocol file (`assets/protocols/*.toml`, or a session's
//! `protocol.toml`) either loads into a protocol whose steps can be captured, or gives an
//! error naming the file. A loaded protocol written with `to_toml_string` (the explicit copy a
//! session keeps) loads again to the same steps, and that copy is a fixed point.
#![no_main]

use libfuzzer_sys::fuzz_target;
use magcal_core::protocol::{Protocol, StepKind};
use magcal_fuzz::check_error_message;

const ORIGIN: &str = "fuzz-protocol.toml";

/// Whether to assert that every step asks for at least one frame. `frames_per_pose` and
/// `baseline_frames` are checked, an explicit pose's own `frames = 0` is not (see
/// fuzz/README.md, "Findings"; artifacts/protocol/zero-frames.repro). Off so the target
/// explores past that finding.
const CHECK_STEP_FRAMES: bool = true;

/// Whether to assert that a protocol name survives `to_toml_string`. The name is written with
/// Rust's `{:?}`, whose escapes (`\0`, `\u{1b}`, …) are not TOML's (see fuzz/README.md,
/// "Findings"; artifacts/protocol/name-escape.repro). Off so the target explores past that
/// finding: protocols whose name Rust escapes differently are then not written back.
const CHECK_NAME_ESCAPES: bool = true;

/// Whether to assert that a grid pose keeps its `height_index` through the explicit copy:
/// the copy looks the height up by value, so repeated heights regroup (see fuzz/README.md;
/// artifacts/protocol/repeated-heights.repro). Off so the target explores past that finding.
const CHECK_HEIGHT_INDEX: bool = true;

/// Grids are heights × points × directions steps; a few kilobytes of lists make millions
/// of steps. Inputs whose grid exceeds this are skipped when `CHECK_GRID_SIZE` is off.
const MAX_GRID_STEPS: usize = 100_000;
/// Whether to let large grids through (libFuzzer then reports the memory or time they take:
/// artifacts/protocol/grid-memory.repro, 3.6 KB, needs more than 3 GB). Off so the target
/// explores past that finding.
const CHECK_GRID_SIZE: bool = true;

/// Whether to assert that every accepted pose has a unit direction. The loader checks a
/// direction's length before normalising it, and a length that overflows (`1e200`) passes the
/// check and normalises to NaN (artifacts/protocol/huge-direction.repro). Off so the target
/// explores past that finding: protocols with such a pose are then skipped.
const CHECK_OVERFLOWING_DIRECTION: bool = true;

fn grid_steps(text: &str) -> Option<usize> {
    let table: toml::Table = text.parse().ok()?;
    let len = |k: &str| table.get(k).and_then(|v| v.as_array()).map_or(0, Vec::len);
    Some(len("heights_m") * len("points_xz_m") * len("directions"))
}

/// Rust's `{:?}` of the name is also a TOML basic string for the same text.
fn debug_is_toml(name: &str) -> bool {
    let doc = format!("n = {name:?}\n");
    doc.parse::<toml::Table>()
        .ok()
        .and_then(|t| t.get("n").and_then(|v| v.as_str().map(|s| s == name)))
        .unwrap_or(false)
}

fn check_protocol(p: &Protocol) {
    assert!(p.frames_per_pose >= 1 && p.baseline_frames >= 1);
    assert!(p.heights_m.iter().all(|h| h.is_finite()));
    assert!(p.pose_count() >= 1, "a protocol without poses was accepted");
    let first = &p.steps[0];
    assert_eq!(first.kind, StepKind::Baseline);
    assert_eq!(first.frames, p.baseline_frames);
    for (i, s) in p.steps.iter().enumerate() {
        match (s.kind, &s.pose) {
            (StepKind::Baseline, None) => {
                assert!(i == 0 || i == p.steps.len() - 1, "baseline at step {i}");
                assert!(s.height_index.is_none());
            }
            (StepKind::Pose | StepKind::Test, Some(pose)) => {
                assert!(pose.position_m.iter().all(|v| v.is_finite()), "step {i}");
                let n = pose.direction.norm();
                assert!(
                    (n - 1.0).abs() < 1e-9,
                    "step {i}: direction {:?} (length {n}) accepted",
                    pose.direction
                );
            }
            (kind, pose) => panic!("step {i}: {kind:?} with pose {pose:?}"),
        }
        if let Some(h) = s.height_index {
            assert!(h < p.heights_m.len(), "step {i}: height index {h}");
        }
        if CHECK_STEP_FRAMES {
            assert!(s.frames >= 1, "step {i} ({}) asks for 0 frames", s.label);
        }
        assert!(!s.label.is_empty());
    }
}

fuzz_target!(|data: &[u8]| {
    // Protocol::load reads the file as UTF-8 text first.
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if !CHECK_GRID_SIZE && grid_steps(text).is_some_and(|n| n > MAX_GRID_STEPS) {
        return;
    }
    let protocol = match Protocol::from_toml_str(text, ORIGIN) {
        Ok(p) => p,
        Err(e) => {
            check_error_message(&e.to_string(), ORIGIN);
            return;
        }
    };
    if !CHECK_OVERFLOWING_DIRECTION
        && protocol.steps.iter().filter_map(|s| s.pose).any(|p| {
            p.direction.iter().all(|v| *v == 0.0) || p.direction.iter().any(|v| v.is_nan())
        })
    {
        return;
    }
    check_protocol(&protocol);
    if !CHECK_NAME_ESCAPES && !debug_is_toml(&protocol.name) {
        return;
    }

    let written = protocol.to_toml_string();
    let back = match Protocol::from_toml_str(&written, "rewritten.toml") {
        Ok(back) => back,
        Err(e) => panic!("a loaded protocol written out does not load again: {e}\n{written}"),
    };
    assert_eq!(back.name, protocol.name);
    assert_eq!(back.frames_per_pose, protocol.frames_per_pose);
    assert_eq!(back.baseline_frames, protocol.baseline_frames);
    assert_eq!(back.heights_m, protocol.heights_m);
    assert_eq!(back.steps.len(), protocol.steps.len());
    for (i, (a, b)) in protocol.steps.iter().zip(&back.steps).enumerate() {
        assert_eq!(
            (a.kind, a.pose, a.frames),
            (b.kind, b.pose, b.frames),
            "step {i} changed by the explicit copy"
        );
        if CHECK_HEIGHT_INDEX {
            assert_eq!(
                a.height_index, b.height_index,
                "step {i}: height index changed by the explicit copy (heights {:?})",
                protocol.heights_m
            );
        }
    }
    // The explicit copy is canonical: loading and writing it again changes nothing.
    let again = Protocol::from_toml_str(&back.to_toml_string(), "rewritten-again.toml")
        .expect("the explicit copy of an explicit copy loads");
    assert_eq!(again, back, "the explicit copy is not a fixed point");
    assert_eq!(back.to_toml_string(), written);
});

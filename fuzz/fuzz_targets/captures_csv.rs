//! Any bytes given as a captures CSV (SPEC §10) either parse into a consistent set or give an
//! error naming the file; a parsed set written back out parses again to the same set.
//!
//! Both entry points are driven on every input, `read_csv` (what `magcal fit`, `health` and
//! `locate` use through `CaptureSet::load_csv` or on the file's text) and
//! `read_csv_allow_empty` (what a session load uses), and so is reading through a tiny
//! `BufReader` (how `load_csv` reads a file), which must not change the outcome.
#![no_main]

use std::io::BufReader;

use libfuzzer_sys::fuzz_target;
use magcal_core::captures::{CaptureSet, CapturesError};
use magcal_core::protocol::StepKind;
use magcal_fuzz::check_error_message;

const ORIGIN: &str = "fuzz.csv";

/// Whether a pose direction must come back bit for bit. The reader normalises the direction
/// it reads, and normalising an already normalised vector can move it by an ulp, so a set
/// written and read back differs in the last digit (artifacts/captures_csv/
/// direction-renormalised.repro; see fuzz/README.md, "Findings"). Off so the target explores
/// past that finding: directions are then compared within a few ulps.
const CHECK_EXACT_DIRECTION: bool = true;

/// Whether to assert that every accepted pose has a unit direction. The reader checks the
/// direction's length before normalising it, and a length that overflows (`hx = 1e200`)
/// passes the check and normalises to zero (artifacts/captures_csv/huge-direction.repro).
/// Off so the target explores past that finding: sets with such a pose are then skipped.
const CHECK_OVERFLOWING_DIRECTION: bool = true;

/// A pose direction of the known overflow case: all zero or NaN.
fn overflowed(d: &[f64]) -> bool {
    d.iter().all(|v| *v == 0.0) || d.iter().any(|v| v.is_nan())
}

/// Directions agree: exactly, or within rounding when [`CHECK_EXACT_DIRECTION`] is off.
fn same_direction(a: f64, b: f64) -> bool {
    a == b || (!CHECK_EXACT_DIRECTION && (a - b).abs() <= 4.0 * f64::EPSILON)
}

/// Two texts written by `write_csv` agree cell for cell (direction cells `hx`, `hy`, `hz`,
/// columns 4 to 6, as [`same_direction`] says).
fn same_text(a: &str, b: &str) -> bool {
    let (la, lb): (Vec<&str>, Vec<&str>) = (a.lines().collect(), b.lines().collect());
    la.len() == lb.len()
        && la.iter().zip(&lb).all(|(x, y)| {
            let (cx, cy): (Vec<&str>, Vec<&str>) = (x.split(',').collect(), y.split(',').collect());
            cx.len() == cy.len() && cx.iter().zip(&cy).enumerate().all(|(col, (p, q))| {
                p == q
                    || ((4..=6).contains(&col)
                        && matches!((p.parse(), q.parse()), (Ok(u), Ok(v)) if same_direction(u, v)))
            })
        })
}

/// Counts are written with 4 decimals, so one write/read may move a value by half a unit in
/// the 4th decimal (plus the rounding of the parse).
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 0.5e-4 * (1.0 + 1e-9) + 4.0 * f64::EPSILON * a.abs().max(b.abs())
}

fn check_set(set: &CaptureSet) {
    let channels = 3 * set.sensor_count;
    assert!(
        (1..=999).contains(&set.sensor_count),
        "sensor count {}",
        set.sensor_count
    );
    for (i, c) in set.captures.iter().enumerate() {
        assert_eq!(c.mean_counts.len(), channels, "capture {i}: mean counts");
        assert_eq!(c.sensor_count(), set.sensor_count, "capture {i}");
        assert!(
            c.mean_counts.iter().all(|v| v.is_finite()),
            "capture {i}: non-finite mean counts accepted"
        );
        if let Some(std) = &c.std_counts {
            assert_eq!(std.len(), channels, "capture {i}: std counts");
            assert!(
                std.iter().all(|v| v.is_finite() && *v >= 0.0),
                "capture {i}: std counts not finite and non-negative: {std:?}"
            );
        }
        assert!(c.n_frames >= 1, "capture {i}: n_frames 0");
        if let Some(p) = &c.pose {
            assert!(
                p.position_m.iter().all(|v| v.is_finite()),
                "capture {i}: position {:?}",
                p.position_m
            );
            assert!(
                (p.direction.norm() - 1.0).abs() < 1e-9,
                "capture {i}: direction {:?} accepted but is not a unit vector",
                p.direction
            );
        }
        let last = c.sensor_counts(set.sensor_count - 1);
        assert!(last.iter().all(|v| v.is_finite()));
    }
    let baselines = set.baselines().count();
    assert_eq!(baselines + set.poses().count(), set.captures.len());
    match set.baseline_counts() {
        None => assert_eq!(baselines, 0),
        Some(mean) => {
            assert!(baselines > 0);
            assert_eq!(mean.len(), channels);
            assert!(
                mean.iter().all(|v| v.is_finite()),
                "baseline mean not finite"
            );
        }
    }
}

fn write(set: &CaptureSet) -> String {
    let mut buf = Vec::new();
    set.write_csv(&mut buf).expect("writing to memory");
    String::from_utf8(buf).expect("write_csv writes UTF-8")
}

fn same_outcome(a: &Result<CaptureSet, CapturesError>, b: &Result<CaptureSet, CapturesError>) {
    match (a, b) {
        (Ok(a), Ok(b)) => assert_eq!(a, b),
        (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string()),
        (a, b) => panic!("outcomes differ: {a:?} / {b:?}"),
    }
}

fuzz_target!(|data: &[u8]| {
    let strict = CaptureSet::read_csv(data, ORIGIN);
    let lenient = CaptureSet::read_csv_allow_empty(data, ORIGIN);
    // How the file loader reads: through a BufReader, here a tiny one.
    let buffered = CaptureSet::read_csv(BufReader::with_capacity(3, data), ORIGIN);
    same_outcome(&strict, &buffered);

    // The two entry points differ only on a header without rows.
    match (&strict, &lenient) {
        (Ok(s), Ok(l)) => {
            assert_eq!(s, l);
            assert!(!s.captures.is_empty());
        }
        (Err(CapturesError::Content { .. }), Ok(l)) => assert!(l.captures.is_empty()),
        (Err(s), Err(l)) => assert_eq!(s.to_string(), l.to_string()),
        (s, l) => panic!("read_csv {s:?} but read_csv_allow_empty {l:?}"),
    }

    let set = match lenient {
        Ok(set) => set,
        Err(e) => {
            let message = e.to_string();
            check_error_message(&message, ORIGIN);
            if let CapturesError::Row { row, .. } = e {
                let lines = data.split(|&b| b == b'\n').count();
                assert!(
                    row >= 2 && row <= lines,
                    "row {row} of {lines} lines: {message}"
                );
            }
            return;
        }
    };
    if !CHECK_OVERFLOWING_DIRECTION
        && set
            .captures
            .iter()
            .filter_map(|c| c.pose.as_ref())
            .any(|p| overflowed(p.direction.as_slice()))
    {
        return;
    }
    check_set(&set);

    // Written out and read back: the same captures, counts rounded to the written precision.
    let text = write(&set);
    let back = match CaptureSet::read_csv_allow_empty(text.as_bytes(), "rewritten.csv") {
        Ok(back) => back,
        Err(e) => panic!("a parsed set written out does not parse again: {e}\n{text}"),
    };
    assert_eq!(back.sensor_count, set.sensor_count);
    assert_eq!(back.captures.len(), set.captures.len());
    for (i, (a, b)) in set.captures.iter().zip(&back.captures).enumerate() {
        assert_eq!(a.kind, b.kind, "capture {i}");
        assert_eq!(a.n_frames, b.n_frames, "capture {i}");
        match (&a.pose, &b.pose) {
            (None, None) => {}
            (Some(p), Some(q)) => {
                assert_eq!(p.position_m, q.position_m, "capture {i}: position changed");
                assert!(
                    p.direction
                        .iter()
                        .zip(q.direction.iter())
                        .all(|(u, v)| same_direction(*u, *v)),
                    "capture {i}: direction {:?} read back as {:?}",
                    p.direction,
                    q.direction
                );
            }
            (p, q) => panic!("capture {i}: pose {p:?} read back as {q:?}"),
        }
        for (x, y) in a.mean_counts.iter().zip(&b.mean_counts) {
            assert!(close(*x, *y), "capture {i}: count {x} read back as {y}");
        }
        assert_eq!(
            a.std_counts.is_some(),
            b.std_counts.is_some(),
            "capture {i}"
        );
        if let (Some(sa), Some(sb)) = (&a.std_counts, &b.std_counts) {
            for (x, y) in sa.iter().zip(sb) {
                assert!(close(*x, *y), "capture {i}: std {x} read back as {y}");
            }
        }
        assert!(a.kind != StepKind::Baseline || b.kind == StepKind::Baseline);
    }
    // After one write the text is canonical: writing the re-read set gives the same bytes.
    let again = write(&back);
    assert!(
        same_text(&again, &text),
        "write → read → write is not a fixed point:\n{text}\n{again}"
    );
});

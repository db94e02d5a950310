//! Rigs that are not ours (SPEC §3.1, §7.1): the example rigs of `assets/rigs/` (a flat 4 × 4 µT patch and a planar
//! 8 × 8 board) run the whole workflow on a simulated session (simulate, fit, locate,
//! evaluate, report), and a protocol out of a rig's reach is refused by `simulate`.

use std::path::{Path, PathBuf};

use crate::support::magcal;

fn asset(path: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("assets")
        .join(path)
        .display()
        .to_string()
}

/// The 3-D mean position error (mm) before and after of the first (held-out) table.
fn held_out_position_mm(evaluate_stdout: &str) -> (f64, f64) {
    let mean = |label: &str| -> f64 {
        let line = evaluate_stdout
            .lines()
            .find(|l| l.starts_with(label))
            .unwrap_or_else(|| panic!("no `{label}` line in {evaluate_stdout}"));
        // label, x, y, z, 3-D mean, 3-D max
        line[label.len()..]
            .split_whitespace()
            .nth(3)
            .unwrap()
            .parse()
            .unwrap()
    };
    assert!(
        evaluate_stdout.contains("held-out test poses"),
        "{evaluate_stdout}"
    );
    (mean("position before mm"), mean("position after  mm"))
}

/// Runs simulate → fit → locate → evaluate → report on `rig` with `protocol`; returns the
/// held-out 3-D mean error before and after (mm).
fn whole_workflow(
    rig: &str,
    protocol: &str,
    fit_method: &str,
    cross_validation: bool,
) -> (f64, f64) {
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("s");
    let s = session.to_str().unwrap();
    let (rig, protocol) = (asset(rig), asset(protocol));
    let r = magcal(&[
        "simulate",
        "--rig",
        &rig,
        "--protocol",
        &protocol,
        "--frames",
        "10",
        "--test-poses",
        "8",
        "--out",
        s,
    ]);
    assert!(r.0, "{}", r.2);
    let bundle: PathBuf = tmp.path().join("b.toml");
    let b = bundle.to_str().unwrap();
    let r = magcal(&["fit", s, "--method", fit_method, "--out", b]);
    assert!(r.0, "{}", r.2);
    // The bundle records the volume it was calibrated over.
    let text = std::fs::read_to_string(&bundle).unwrap();
    assert!(
        text.contains("[volume]") && text.contains("shape = \"box\""),
        "{text}"
    );

    let fixes = tmp.path().join("fixes.csv");
    let frames = session.join("captures.csv");
    let r = magcal(&[
        "locate",
        "--bundle",
        b,
        "--rig",
        &rig,
        "--frames",
        frames.to_str().unwrap(),
        "--out",
        fixes.to_str().unwrap(),
    ]);
    assert!(r.0, "{}", r.2);
    // Every pose row is found within a few mm of where the protocol put the magnet.
    let captures = std::fs::read_to_string(&frames).unwrap();
    let located = std::fs::read_to_string(&fixes).unwrap();
    let mut checked = 0;
    // One fix per capture that is not a baseline, in file order.
    let rows = captures
        .lines()
        .skip(1)
        .filter(|l| !l.starts_with("baseline"));
    for (capture, fix) in rows.zip(located.lines().skip(1)) {
        let c: Vec<&str> = capture.split(',').collect();
        let f: Vec<&str> = fix.split(',').collect();
        assert_eq!(f[7], "true", "{fix}");
        let error_m: f64 = (1..4)
            .map(|k| (c[k].parse::<f64>().unwrap() - f[k - 1].parse::<f64>().unwrap()).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(error_m < 5e-3, "{capture:.60} located at {fix}");
        checked += 1;
    }
    assert!(checked > 100, "{checked}");

    let mut args = vec!["evaluate", "--bundle", b, s];
    if !cross_validation {
        args.push("--no-cross-validation");
    }
    let r = magcal(&args);
    assert!(r.0, "{}", r.2);
    if cross_validation {
        assert!(
            r.1.contains("Leave-one-height-out cross-validation"),
            "{}",
            r.1
        );
    }
    assert!(r.1.contains("Cramér–Rao bound"), "{}", r.1);
    let errors = held_out_position_mm(&r.1);

    let report = tmp.path().join("report.html");
    let mut args = vec![
        "report",
        s,
        "--bundle",
        b,
        "--out",
        report.to_str().unwrap(),
    ];
    if !cross_validation {
        args.push("--no-cross-validation");
    }
    let r = magcal(&args);
    assert!(r.0, "{}", r.2);
    let html = std::fs::read_to_string(&report).unwrap();
    assert!(
        html.len() > 10_000 && html.contains("<svg"),
        "{}",
        html.len()
    );
    errors
}

#[test]
fn the_flat_patch_runs_the_whole_workflow() {
    let (before, after) = whole_workflow(
        "rigs/patch-4x4-ut.toml",
        "protocols/patch-20-60mm.toml",
        "bundle",
        false,
    );
    // Measured with these settings (seed 1, 10 frames, 8 random tests): 12.2 mm before,
    // 0.46 mm after over the 20 held-out poses.
    assert!(
        after < 0.6 && after < before / 10.0,
        "{before} → {after} mm"
    );
}

#[test]
fn the_planar_board_runs_the_whole_workflow() {
    let (before, after) = whole_workflow(
        "rigs/board-8x8.toml",
        "protocols/board-50-160mm.toml",
        "joint",
        true,
    );
    // Measured with these settings (joint fit): 4.4 mm before, 0.75 mm after.
    assert!(after < 1.2 && after < before / 3.0, "{before} → {after} mm");
}

#[test]
fn simulate_refuses_a_protocol_out_of_the_rigs_reach() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("s");
    let rig = asset("rigs/patch-4x4-ut.toml");
    let r = magcal(&["simulate", "--rig", &rig, "--out", out.to_str().unwrap()]);
    assert!(!r.0, "{}", r.1);
    let line = r.2.trim();
    assert_eq!(line.lines().count(), 1, "{line}");
    assert!(
        line.contains("out of the reach of rig patch-4x4-ut")
            && line.contains("150 mm from the nearest sensor")
            && line.contains("[volume]"),
        "{line}"
    );
    assert!(!out.exists());
}

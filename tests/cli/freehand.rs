//! `magcal simulate --freehand` and `magcal check` (SPEC §5.2, §5.3).

use std::process::Command;

use crate::support::magcal;

fn listing(dir: &std::path::Path) -> Vec<(String, u64)> {
    let mut out: Vec<(String, u64)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                e.metadata().unwrap().len(),
            )
        })
        .collect();
    out.sort();
    out
}

#[test]
fn a_freehand_session_is_checked_against_the_bundle_of_its_array_and_of_another() {
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("hand");
    let (ok, out, err) = magcal(&[
        "simulate",
        "--freehand",
        "60",
        "--seed",
        "4",
        "--test-poses",
        "0",
        "--out",
        session.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("frames kept"), "{out}");
    let captures = std::fs::read_to_string(session.join("captures.csv")).unwrap();
    let freehand = captures
        .lines()
        .filter(|l| l.starts_with("freehand,"))
        .count();
    assert!(freehand >= 590, "{freehand} freehand rows");
    assert!(
        std::fs::read_to_string(session.join("protocol.toml"))
            .unwrap()
            .contains("kind = \"freehand\"")
    );
    // Written by the one writer of simulated sessions, as a platform simulation is: the truth
    // and the simulator's settings beside the captures.
    for file in ["truth.toml", "simulator.toml"] {
        assert!(session.join(file).is_file(), "{file} missing");
    }

    // The platform calibration of the same array (seed 4), and of another (seed 9).
    let bundle = |seed: &str| {
        let platform = tmp.path().join(format!("platform-{seed}"));
        let (ok, _, err) = magcal(&[
            "simulate",
            "--seed",
            seed,
            "--test-poses",
            "0",
            "--frames",
            "10",
            "--out",
            platform.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        let out = tmp.path().join(format!("bundle-{seed}.toml"));
        let (ok, _, err) = magcal(&[
            "fit",
            platform.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        out
    };
    let same = bundle("4");
    let before = listing(&session);
    let run = |bundle: &std::path::Path, json: bool| {
        let mut args = vec![
            "check",
            session.to_str().unwrap(),
            "--bundle",
            bundle.to_str().unwrap(),
        ];
        if json {
            args.push("--json");
        }
        Command::new(env!("CARGO_BIN_EXE_magcal"))
            .args(&args)
            .output()
            .unwrap()
    };
    let out = run(&same, false);
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("still tracks with the bundle"), "{text}");
    assert!(text.contains("sensor 32: unchanged"), "{text}");
    let out = run(&same, true);
    assert_eq!(out.status.code(), Some(0));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["verdict"], "still tracks");
    assert_eq!(json["sensors"].as_array().unwrap().len(), 32);
    assert!(json["changed"].as_array().unwrap().is_empty());
    // Another array's bundle: its sensors sit millimetres elsewhere, with other gains.
    let other = bundle("9");
    let out = run(&other, true);
    assert_eq!(
        out.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["verdict"], "needs recalibration");
    assert!(json["changed"].as_array().unwrap().len() > 10, "{json}");
    // A command that reads never writes.
    assert_eq!(listing(&session), before);
    // No freehand frames: an error (exit 1) naming it.
    let platform = tmp.path().join("platform-4");
    let (ok, _, err) = magcal(&[
        "check",
        platform.to_str().unwrap(),
        "--bundle",
        same.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("no freehand frames"), "{err}");
}

#[test]
fn record_keeps_a_freehand_step_headlessly_and_files_each_capture() {
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("hand");
    // A freehand session whose baseline is captured (the simulator's, 5 s of motion).
    let (ok, _, err) = magcal(&[
        "simulate",
        "--freehand",
        "5",
        "--test-poses",
        "0",
        "--out",
        session.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let rows = |dir: &std::path::Path| {
        std::fs::read_to_string(dir.join("captures.csv"))
            .unwrap()
            .lines()
            .filter(|l| l.starts_with("freehand,"))
            .count()
    };
    let before = rows(&session);
    // The device: the magnet moved by hand from the start, 100 frames a second.
    let (mut device, port) = crate::support::start_device(&[
        "--script",
        "freehand",
        "--away-seconds",
        "0.01",
        "--freehand-seconds",
        "60",
        "--rate",
        "100",
    ]);
    let out = Command::new(env!("CARGO_BIN_EXE_magcal"))
        .args(["record", "--port", &port, "--seconds", "3", "--step", "2"])
        .arg("--session")
        .arg(&session)
        .arg("--out")
        .arg(tmp.path().join("frames.csv"))
        .output()
        .unwrap();
    let _ = device.kill();
    let _ = device.wait();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    assert!(text.contains("freehand captures under step 2"), "{text}");
    // About 10 a second for 3 s (the first frame has nothing to compare with).
    let added = rows(&session) - before;
    assert!((20..=31).contains(&added), "{added} rows added: {text}");
}

#[test]
fn fit_of_a_freehand_session_keeps_a_bundle_that_names_its_frame_and_health_names_it() {
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("hand");
    let (ok, _, err) = magcal(&[
        "simulate",
        "--freehand",
        "15",
        "--seed",
        "4",
        "--test-poses",
        "0",
        "--out",
        session.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    // Before any fit health makes the capture checks and says why there is no default fit.
    let (ok, text, err) = magcal(&["health", session.to_str().unwrap()]);
    assert!(
        ok && text.contains("Fit: none (capture checks only).")
            && text.contains("A freehand recording has no default fit")
            && err.contains("a freehand recording has no default fit")
            && !err.contains("running the default fit"),
        "{ok} {text}\n{err}"
    );
    // The simulated recording has no anchors: asking for them is refused, naming them.
    let refused = tmp.path().join("refused.toml");
    let (ok, _, err) = magcal(&[
        "fit",
        session.to_str().unwrap(),
        "--frame",
        "anchors",
        "--out",
        refused.to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("anchor poses") && err.contains("got 0"),
        "{err}"
    );
    assert!(!refused.exists());
    // Without anchors the default frame is the nominal layout.
    let out = tmp.path().join("hand.toml");
    let (ok, text, err) = magcal(&[
        "fit",
        session.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    for line in [
        "method      freehand",
        "poses       ",
        "spread      ",
        "uncertainty 32 sensors",
        "sensor 32: position ±",
        "frame       nominal layout (similarity",
        "session     kept as fit 1",
    ] {
        assert!(text.contains(line), "{line:?} missing:\n{text}");
    }
    let bundle = magcal_core::bundle::CalibrationBundle::load(&out).unwrap();
    assert_eq!(bundle.frame.as_deref(), Some("nominal layout"));
    assert!(bundle.sensors.iter().all(|s| s.std.is_some()));
    let index = std::fs::read_to_string(session.join("fits/index.toml")).unwrap();
    assert!(index.contains("frame = \"nominal layout\""), "{index}");
    // The fit is the session's current one (its digest is the recording's).
    let opened = magcal_core::session::Session::open(&session).unwrap();
    assert_eq!(opened.fit_is_current(1), Some(true));
    // Health checks the captures against it and names its frame.
    let (ok, text, err) = magcal(&["health", session.to_str().unwrap()]);
    assert!(
        ok && text.contains("Checked against: the session's fit 1")
            && text.contains("(freehand, frame: nominal layout)"),
        "{ok} {text}\n{err}"
    );
    // The report treats it like any fit: its frame named, made on the current recording, the
    // freehand frames counted.
    let report = tmp.path().join("report.html");
    let html = super::support::quick_report(&session, None, &report);
    assert!(
        html.contains("freehand, frame: nominal layout"),
        "no frame named"
    );
    assert!(
        html.contains("made on the session's current captures and exclusions"),
        "the freehand fit is not seen as current"
    );
    assert!(
        html.contains(" freehand frames,"),
        "freehand frames not counted"
    );
    // --frame is a freehand session's: a platform session refuses it.
    let platform = tmp.path().join("platform");
    let (ok, _, err) = magcal(&[
        "simulate",
        "--frames",
        "5",
        "--test-poses",
        "0",
        "--out",
        platform.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let (ok, _, err) = magcal(&[
        "fit",
        platform.to_str().unwrap(),
        "--frame",
        "nominal",
        "--out",
        tmp.path().join("p.toml").to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("--frame is for freehand sessions"),
        "{err}"
    );
}

/// What `magcal simulate --freehand 15 --seed 4` writes, with `tests` held-out poses.
fn freehand_session(dir: &std::path::Path, tests: &str) -> std::path::PathBuf {
    let session = dir.join("hand");
    let (ok, _, err) = magcal(&[
        "simulate",
        "--freehand",
        "15",
        "--seed",
        "4",
        "--test-poses",
        tests,
        "--out",
        session.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    session
}

/// "148 of 148 freehand frames used" of a freehand fit's summary.
fn poses_line(summary: &str) -> String {
    summary
        .lines()
        .find(|l| l.starts_with("poses "))
        .unwrap_or_else(|| panic!("no poses line:\n{summary}"))
        .to_string()
}

#[test]
fn a_freehand_fit_honours_the_operators_exclusions_and_goes_stale_with_them() {
    use magcal_core::calibration::freehand::FrameChoice;
    use magcal_core::exclusions::{ExclusionTarget, SuggestedExclusion, SuggestedExclusions};
    let tmp = tempfile::tempdir().unwrap();
    // Two held-out tests: the freehand rows are the non-baseline captures from index 2 on.
    let session = freehand_session(tmp.path(), "2");
    let fit = |name: &str, extra: &[&str]| {
        let out = tmp.path().join(name);
        let mut args = vec![
            "fit",
            session.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let (ok, text, err) = magcal(&args);
        assert!(ok, "{err}");
        (
            magcal_core::bundle::CalibrationBundle::load(&out).unwrap(),
            text,
            err,
        )
    };
    let (all, all_text, _) = fit("all.toml", &[]);
    assert!(all.sensors.iter().all(|s| s.fitted));
    let frames: usize = poses_line(&all_text)
        .split_whitespace()
        .nth(3)
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{all_text}"));

    // The operator leaves out sensor 7 and two frames that blurred.
    let item = |target, reason: &str| SuggestedExclusion {
        target,
        reason: reason.into(),
    };
    let exclusions = SuggestedExclusions {
        items: vec![
            item(ExclusionTarget::Sensor { id: 7 }, "dead"),
            item(ExclusionTarget::Pose { index: 2 }, "blurred"),
            item(ExclusionTarget::Pose { index: 3 }, "blurred"),
        ],
    };
    std::fs::write(
        session.join(magcal_core::session::EXCLUSIONS_FILE),
        exclusions.to_toml_string(),
    )
    .unwrap();
    let (excluded, text, err) = fit("excluded.toml", &[]);
    assert!(
        err.contains("3 operator exclusions applied: sensor 7 (dead)"),
        "{err}"
    );
    assert!(text.contains("31 sensors fitted of 32"), "{text}");
    // The two frames are not used at all: two fewer frames of the recording.
    assert!(
        poses_line(&text).contains(&format!("of {} freehand frames", frames - 2)),
        "{text}"
    );
    let seven = excluded.sensors.iter().find(|s| s.id == 7).unwrap();
    assert!(!seven.fitted);
    assert!(
        excluded
            .excluded
            .iter()
            .any(|e| e.item == ExclusionTarget::Sensor { id: 7 } && e.reason == "dead"),
        "{:?}",
        excluded.excluded
    );
    // Staleness follows the exclusions: the fit without them is no longer current.
    assert_ne!(excluded.input_digest, all.input_digest);
    let opened = magcal_core::session::Session::open(&session).unwrap();
    assert_eq!(opened.fit_is_current(2), Some(true));
    assert_eq!(opened.fit_is_current(1), Some(false));
    // The session offers the workbench the same options as `magcal fit` used.
    let options = opened
        .freehand_options(FrameChoice::NominalLayout, true)
        .unwrap();
    assert_eq!(&options.exclusions, opened.exclusions());
    assert!(
        opened
            .freehand_options(FrameChoice::NominalLayout, false)
            .unwrap()
            .exclusions
            .is_empty()
    );
    let poses = excluded.freehand.as_ref().unwrap();
    assert_eq!((poses.frames, poses.excluded_rows), (frames - 2, 2));
    // The report on it says what was left out, the excluded frames too.
    let report = tmp.path().join("report.html");
    let html = super::support::quick_report(&session, None, &report);
    assert!(
        html.contains("2 rows of the freehand recording (frames or anchors) excluded"),
        "excluded frames not said"
    );
    assert!(html.contains("<td class=\"l\">sensor 7</td><td class=\"l\">dead</td>"));
    assert!(!html.contains("The fit used every sensor"));
    // --ignore-exclusions fits everything: the first fit's input again.
    let (ignored, text, _) = fit("ignored.toml", &["--ignore-exclusions"]);
    assert_eq!(ignored.input_digest, all.input_digest);
    assert!(ignored.sensors.iter().all(|s| s.fitted));
    assert_eq!(poses_line(&text), poses_line(&all_text));
}

/// `magcal simulate --freehand S --anchors N`: N anchor poses on the platform, so the frame
/// by anchors can be tried from the command line.
#[test]
fn simulated_anchors_let_a_freehand_fit_take_its_frame_from_them() {
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("anchored");
    let (ok, out, err) = magcal(&[
        "simulate",
        "--freehand",
        "15",
        "--seed",
        "4",
        "--anchors",
        "3",
        "--test-poses",
        "0",
        "--out",
        session.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("3 anchor poses"), "{out}");
    let opened = magcal_core::session::Session::open(&session).unwrap();
    let anchors: Vec<_> = opened
        .protocol
        .steps
        .iter()
        .filter(|s| s.kind == magcal_core::protocol::StepKind::Pose)
        .collect();
    assert_eq!(anchors.len(), 3);
    let (volume, _) = opened.rig.working_volume(&[]);
    for a in &anchors {
        assert!(volume.contains(&a.pose.unwrap().position_m, 0.0), "{a:?}");
    }
    // Filed under their steps: the session's captures have them, at their nominal poses.
    let captures = opened.effective_captures();
    let rows: Vec<_> = captures
        .captures
        .iter()
        .filter(|c| c.kind == magcal_core::protocol::StepKind::Pose)
        .collect();
    assert_eq!(rows.len(), 3);
    for (row, step) in rows.iter().zip(&anchors) {
        let (a, b) = (row.pose.unwrap(), step.pose.unwrap());
        assert!((a.position_m - b.position_m).norm() < 1e-6, "{a:?} {b:?}");
    }
    // The default frame is then the anchors'.
    let bundle = tmp.path().join("anchored.toml");
    let (ok, text, err) = magcal(&[
        "fit",
        session.to_str().unwrap(),
        "--out",
        bundle.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(text.contains("3 anchor poses"), "{text}");
    assert!(
        text.contains("frame       3 anchor poses (held in the fit"),
        "{text}"
    );
    let b = magcal_core::bundle::CalibrationBundle::load(&bundle).unwrap();
    assert_eq!(b.frame.as_deref(), Some("3 anchor poses"));
    // The anchors sit at several heights, but they fix the frame: `magcal evaluate` asks the
    // session's one rule (the workbench's button says the same words) and refits no fold.
    let (ok, out, err) = magcal(&[
        "evaluate",
        "--bundle",
        bundle.to_str().unwrap(),
        session.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(
        out.contains("cross-validation skipped")
            && out.contains("a freehand recording has no heights to leave out"),
        "{out}"
    );
    // Anchors belong to a freehand recording.
    let (ok, _, err) = magcal(&[
        "simulate",
        "--anchors",
        "3",
        "--out",
        tmp.path().join("platform").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("--freehand"), "{err}");
}

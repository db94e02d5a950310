//! `magcal simulate --real-bench`: a session with drift, a magnet off its axis and a cruder
//! fixture, fitted and evaluated by the commands (issue 13).

use crate::support::magcal;

#[test]
fn a_real_bench_session_is_timed_and_its_magnet_axis_goes_into_the_bundle() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("bench");
    let dir_s = dir.to_str().unwrap();
    let (ok, out, err) = magcal(&[
        "simulate",
        "--out",
        dir_s,
        "--real-bench",
        "--frames",
        "20",
        "--test-poses",
        "10",
        "--seed",
        "4",
    ]);
    assert!(ok, "{out}{err}");
    // Every capture is timed: the drift between baselines is interpolated in it.
    let text = std::fs::read_to_string(dir.join("captures.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let t_col = header.iter().position(|c| *c == "t_s").expect("t_s column");
    let times: Vec<f64> = lines
        .map(|l| l.split(',').nth(t_col).unwrap().parse().unwrap())
        .collect();
    assert!(times.windows(2).all(|w| w[1] > w[0]), "{times:?}");
    let truth = std::fs::read_to_string(dir.join("truth.toml")).unwrap();
    assert!(truth.contains("magnet_axis_tilt_rad"));

    let bundle = tmp.path().join("b.toml");
    let (ok, out, err) = magcal(&["fit", dir_s, "--out", bundle.to_str().unwrap()]);
    assert!(ok, "{out}{err}");
    assert!(out.contains("off its geometric axis"), "{out}");
    assert!(
        out.contains("the fixture placed the magnet within"),
        "{out}"
    );
    let text = std::fs::read_to_string(&bundle).unwrap();
    let parsed: toml::Value = toml::from_str(&text).unwrap();
    let values: Vec<f64> = parsed["magnet_axis_tilt_rad"]
        .as_array()
        .expect("the bundle records the magnet")
        .iter()
        .map(|v| v.as_float().unwrap())
        .collect();
    let offset_deg = values[0].hypot(values[1]).atan().to_degrees();
    assert!((offset_deg - 2.0).abs() < 0.5, "{values:?}");

    // Evaluating with the bundle expects the moment off the holder's axis: held-out errors
    // stay small (with the axis ignored they would be about 2°).
    let (ok, out, err) = magcal(&[
        "evaluate",
        dir_s,
        "--bundle",
        bundle.to_str().unwrap(),
        "--no-cross-validation",
        "--no-cramer-rao",
    ]);
    assert!(ok, "{out}{err}");
    let held_out_direction = out
        .lines()
        .find(|l| l.starts_with("direction after"))
        .expect("a direction line");
    let mean_angle_deg: f64 = held_out_direction
        .split_whitespace()
        .filter_map(|v| v.parse().ok())
        .nth(3)
        .expect("3-D mean");
    assert!(mean_angle_deg < 0.5, "{out}");
}

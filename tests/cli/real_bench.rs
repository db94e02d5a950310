//! `magcal simulate --real-bench`: a session with drift, a magnet off its axis and a cruder
//! fixture, fitted and evaluated by the commands (SPEC §6.1, §12.4).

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

    // `locate` takes each row's offsets from the baselines around it in time, as the fit
    // did: the held-out rows (true poses) are located within a millimetre.
    let captures = dir.join("captures.csv");
    let (ok, out, err) = magcal(&[
        "locate",
        "--bundle",
        bundle.to_str().unwrap(),
        "--frames",
        captures.to_str().unwrap(),
    ]);
    assert!(ok, "{out}{err}");
    assert!(err.contains("interpolated in time"), "{err}");
    let text = std::fs::read_to_string(&captures).unwrap();
    let rows: Vec<Vec<String>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    let located: Vec<Vec<f64>> = out
        .lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .take(3)
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    // Located rows are the non-baseline rows, in file order.
    let poses: Vec<&Vec<String>> = rows.iter().filter(|r| r[0] != "baseline").collect();
    assert_eq!(poses.len(), located.len());
    let mut tests = 0;
    for (row, fix) in poses.iter().zip(&located) {
        if row[0] != "test" {
            continue;
        }
        tests += 1;
        let truth: Vec<f64> = row[1..4].iter().map(|v| v.parse().unwrap()).collect();
        let error_mm = (0..3)
            .map(|a| (fix[a] - truth[a]).powi(2))
            .sum::<f64>()
            .sqrt()
            * 1e3;
        assert!(error_mm < 1.0, "{error_mm} mm: {row:?}");
    }
    assert_eq!(tests, 10);
}

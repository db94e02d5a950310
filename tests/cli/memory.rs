//! Bounded memory (SPEC §6.1, Memory): a fit too large for the memory limit is refused before
//! it allocates, saying how much it needs.

use std::io::Write;
use std::process::Command;

/// The built-in rig with its first five sensors only (a row of a 1e6-row file stays short).
fn five_sensor_rig() -> String {
    let full = include_str!("../../assets/rigs/wearable32.toml");
    let cut = full
        .find("[[sensors]]\nid = 6\n")
        .expect("the built-in rig lists sensor 6");
    full[..cut].replace("name = \"wearable-32\"", "name = \"wearable-5\"")
}

/// A captures CSV of a baseline and `poses` pose rows over ten distinct poses.
fn write_captures(path: &std::path::Path, poses: usize) {
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut header = String::from("kind,x_m,y_m,z_m,hx,hy,hz,n_frames");
    for s in 1..=5 {
        for a in ["x", "y", "z"] {
            header.push_str(&format!(",s{s:02}_{a}"));
        }
    }
    writeln!(out, "{header}").unwrap();
    let counts = ",32800".repeat(15);
    writeln!(out, "baseline,,,,,,,100{counts}").unwrap();
    let rows: Vec<String> = (0..10)
        .map(|i| {
            format!(
                "pose,{:.3},0.1{},0.0,0,0,1,10{counts}",
                -0.05 + 0.01 * i as f64,
                i % 3
            )
        })
        .collect();
    for p in 0..poses {
        writeln!(out, "{}", rows[p % rows.len()]).unwrap();
    }
    out.flush().unwrap();
}

#[test]
fn a_fit_of_a_million_poses_is_refused_saying_what_it_needs() {
    let tmp = tempfile::tempdir().unwrap();
    let rig = tmp.path().join("rig.toml");
    std::fs::write(&rig, five_sensor_rig()).unwrap();
    let captures = tmp.path().join("captures.csv");
    write_captures(&captures, 1_000_000);
    let out = tmp.path().join("bundle.toml");
    let run = |limit_gb: Option<&str>| {
        let mut command = Command::new(env!("CARGO_BIN_EXE_magcal"));
        command.args([
            "fit",
            captures.to_str().unwrap(),
            "--rig",
            rig.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        command.env_remove("MAGCAL_MEMORY_LIMIT_GB");
        if let Some(gb) = limit_gb {
            command.env("MAGCAL_MEMORY_LIMIT_GB", gb);
        }
        command.output().expect("run magcal")
    };
    let refused = run(None);
    let err = String::from_utf8_lossy(&refused.stderr).into_owned();
    assert!(!refused.status.success(), "{err}");
    assert!(
        err.contains("this bundle fit for 1000000 poses × 5 sensors needs about ")
            && err.contains(" GB of memory; the limit is 4.0 GB (set MAGCAL_MEMORY_LIMIT_GB"),
        "{err}"
    );
    assert!(!out.exists());
    // Under a limit below the file's own size, reading it is refused before it is read.
    let small = run(Some("0.05"));
    let err = String::from_utf8_lossy(&small.stderr).into_owned();
    assert!(!small.status.success());
    assert!(
        err.contains("reading the captures (") && err.contains("the limit is 50 MB"),
        "{err}"
    );
    let bad_limit = run(Some("lots"));
    let err = String::from_utf8_lossy(&bad_limit.stderr).into_owned();
    assert!(!bad_limit.status.success());
    assert!(
        err.contains("MAGCAL_MEMORY_LIMIT_GB=\"lots\" is not a positive number of GB"),
        "{err}"
    );
}

//! SPEC §13.1 on the command line: `magcal fit` makes a new fit active only as the
//! session's rule says (or `--make-active`), keeps the others with why, and every process
//! agrees on the input digest; `magcal health` says what an exclusion means.

use std::path::Path;

use super::support::magcal;
use magcal_core::fit_history::FitHistory;
use magcal_core::session::Session;

fn simulated(dir: &Path) -> String {
    let session = dir.join("s");
    let s = session.to_str().unwrap().to_string();
    let (ok, _, err) = magcal(&[
        "simulate",
        "--frames",
        "20",
        "--test-poses",
        "3",
        "--out",
        &s,
    ]);
    assert!(ok, "{err}");
    s
}

fn fit(session: &str, out: &Path, extra: &[&str]) -> String {
    let mut args = vec!["fit", session, "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    let (ok, stdout, err) = magcal(&args);
    assert!(ok, "{err}");
    stdout
}

fn history(session: &str) -> FitHistory {
    FitHistory::load(Path::new(session), &mut Vec::new())
}

#[test]
fn a_worse_fit_is_kept_not_made_active_unless_the_operator_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let s = simulated(tmp.path());
    let out = tmp.path().join("b.toml");
    // `magcal simulate` leaves a bundle of its own; the first fit of ours is fit 2 or 1.
    let first = fit(&s, &out, &["--method", "bundle"]);
    let active = history(&s).active.unwrap();
    assert!(
        first.contains(&format!("kept as fit {active} in")),
        "{first}"
    );
    // The paper's scheme cut at 3 iterations fits the same input visibly worse.
    let worse = fit(&s, &out, &["--method", "paper", "--iterations", "3"]);
    let h = history(&s);
    let kept = h.fits.last().unwrap().clone();
    assert_eq!(h.active, Some(active), "{worse}");
    let reason = kept.not_made_active.clone().expect("the reason is kept");
    assert!(
        reason.starts_with(&format!("not made active: worse than fit {active} by ")),
        "{reason}"
    );
    assert!(worse.contains(&reason), "{worse}");
    assert!(worse.contains("--make-active"), "{worse}");
    // Reopening shows it (the index keeps it), and the list tells the fits apart.
    let reopened = Session::open(Path::new(&s)).unwrap();
    assert_eq!(
        reopened.fits().get(kept.id).unwrap().not_made_active,
        Some(reason)
    );
    assert_eq!(kept.short_digest().len(), 8);
    // The report names the active fit, not the latest one.
    let html_path = tmp.path().join("r.html");
    let (ok, _, err) = magcal(&[
        "report",
        &s,
        "--out",
        html_path.to_str().unwrap(),
        "--no-cross-validation",
        "--no-cramer-rao",
    ]);
    assert!(ok, "{err}");
    let html = std::fs::read_to_string(&html_path).unwrap();
    assert!(
        html.contains(&format!(
            "fit {active} of the session, active (fit {active} · bundle"
        )),
        "the report names the active fit"
    );
    assert!(
        html.contains("made on the session&#39;s current captures and exclusions")
            || html.contains("made on the session's current captures and exclusions")
    );

    // The operator says so.
    let forced = fit(
        &s,
        &out,
        &["--method", "paper", "--iterations", "3", "--make-active"],
    );
    let h = history(&s);
    let newest = h.fits.last().unwrap();
    assert_eq!(h.active, Some(newest.id), "{forced}");
    assert!(
        forced.contains("active: made active by the operator"),
        "{forced}"
    );
    assert!(newest.not_made_active.is_none());
}

#[test]
fn every_process_agrees_on_the_digest_and_health_says_what_an_exclusion_means() {
    let tmp = tempfile::tempdir().unwrap();
    let s = simulated(tmp.path());
    let out = tmp.path().join("b.toml");
    fit(&s, &out, &["--method", "joint"]);
    let session = Session::open(Path::new(&s)).unwrap();
    let record = session.fits().active().unwrap().clone();
    assert_eq!(session.input_digest().unwrap(), record.input_digest);
    assert_eq!(session.fit_is_current(record.id), Some(true));
    // Its curves are kept beside the bundle.
    let curves = session.fit_history_records(record.id).unwrap().unwrap();
    assert!(!curves.is_empty());

    // The operator excludes sensor 5 for a moved mount, as the Health screen writes it.
    let mut exclusions = magcal_core::exclusions::SuggestedExclusions::default();
    exclusions
        .items
        .push(magcal_core::exclusions::SuggestedExclusion {
            target: magcal_core::exclusions::ExclusionTarget::Sensor { id: 5 },
            reason: "moved 4.1 mm beyond the 2 mm tolerance (findings before exclusion: fail \
                 moved 4.1 mm beyond the 2 mm tolerance)"
                .into(),
        });
    let mut session = session;
    session.set_exclusions(exclusions).unwrap();
    drop(session);
    let (ok, stdout, err) = magcal(&["health", &s]);
    assert!(ok, "{err}");
    // The stale note says what changed; the sensor is shown as excluded, with why.
    assert!(
        err.contains(&format!(
            "(stale: sensor 5 excluded since fit {})",
            record.id
        )),
        "{err}"
    );
    assert!(
        stdout.contains(
            "sensor 5    excluded: moved 4.1 mm beyond the 2 mm tolerance (findings before \
             exclusion: fail moved"
        ),
        "{stdout}"
    );
    let row = stdout
        .lines()
        .find(|l| l.trim_start().starts_with("5  "))
        .unwrap();
    assert!(row.contains("excl"), "{row}");
}

/// `magcal fit S --out S/bundle.toml`: the bundle beside the captures is the fit's copy, not
/// a second (imported) fit; `fits/` and a kept fit's own file are refused as `--out`.
#[test]
fn a_bundle_written_into_the_session_folder_is_not_listed_as_another_fit() {
    let tmp = tempfile::tempdir().unwrap();
    let s = simulated(tmp.path());
    let session = Path::new(&s);
    let inside = session.join("bundle.toml");
    for round in 1..=2u32 {
        let text = fit(&s, &inside, &[]);
        assert!(
            text.contains(&format!("kept as fit {round} in")),
            "round {round}: {text}"
        );
        let fits = history(&s).fits;
        assert_eq!(fits.len(), round as usize, "{fits:?}");
        assert!(
            fits.iter()
                .all(|f| f.origin == "magcal fit" && f.file.starts_with("fits/")),
            "{fits:?}"
        );
        // The file written is the new fit's, byte for byte.
        let kept = std::fs::read(session.join(&fits[round as usize - 1].file)).unwrap();
        assert_eq!(std::fs::read(&inside).unwrap(), kept);
    }
    // Inside fits/: the session's own folder, refused before anything is fitted.
    let (ok, _, err) = magcal(&[
        "fit",
        &s,
        "--out",
        session.join("fits/mine.toml").to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("inside the session's fits/ folder"),
        "{err}"
    );
    assert!(!session.join("fits/mine.toml").exists());
    assert_eq!(history(&s).fits.len(), 2);

    // An older session's bundle.toml is its one fit: writing over it is refused.
    let old = tmp.path().join("old");
    let (ok, _, err) = magcal(&[
        "simulate",
        "--frames",
        "5",
        "--test-poses",
        "0",
        "--out",
        old.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    std::fs::copy(&inside, old.join("bundle.toml")).unwrap();
    let before = std::fs::read(old.join("bundle.toml")).unwrap();
    let (ok, _, err) = magcal(&[
        "fit",
        old.to_str().unwrap(),
        "--out",
        old.join("bundle.toml").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("the session's fit 1"), "{err}");
    assert_eq!(std::fs::read(old.join("bundle.toml")).unwrap(), before);
}

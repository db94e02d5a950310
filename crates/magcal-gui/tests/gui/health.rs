//! The sensor health view, driven with kittest on the report of a simulated session with the
//! standard faults (dead channel 5 y, noisy sensor 12, saturated sensor 20, pose 40 misplaced by
//! 2 cm).

use std::ops::ControlFlow;
use std::sync::OnceLock;

use egui_kittest::Harness;
use egui_kittest::kittest::{NodeT, Queryable};
use magcal_core::calibration::{CalibrationResult, FitOptions};
use magcal_core::captures::CaptureSet;
use magcal_core::exclusions::ExclusionTarget;
use magcal_core::health::{HealthReport, Metric, Severity, Thresholds};
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::simulator::{SimConfig, simulate_session};
use magcal_gui::command::{Command, Commands};
use magcal_gui::views::health::{self, HealthExtras, HealthViewState};

const SIZE: [f32; 2] = [1400.0, 1000.0];

struct Fixture {
    rig: Rig,
    captures: CaptureSet,
    report: HealthReport,
    calibration: CalibrationResult,
    /// The report of the capture checks alone (no fit).
    captures_only: HealthReport,
}

/// One simulated session and its default-fit health report, shared by the tests.
fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let rig = Rig::default_rig();
        let config = SimConfig {
            frames_per_step: Some(20),
            ..SimConfig::default().with_standard_faults()
        };
        let sim = simulate_session(&rig, &Protocol::default_protocol(), &config);
        let thresholds = Thresholds::default();
        let assessment = magcal_core::health::assess_with_default_fit(
            &rig,
            &sim.captures,
            &thresholds,
            &FitOptions::default(),
            &mut |_| ControlFlow::Continue(()),
        )
        .expect("the default fit runs on the simulated session");
        let captures_only = magcal_core::health::assess(&rig, &sim.captures, None, &thresholds)
            .expect("the capture checks run");
        // As the Health screen's check does: the protocol's words for its fixture.
        let mut report = assessment.report;
        report.use_fixture_words(&Protocol::default_protocol().fixture);
        Fixture {
            rig,
            captures: sim.captures,
            report,
            calibration: assessment.calibration,
            captures_only,
        }
    })
}

struct Host {
    view: HealthViewState,
    /// Every command the view pushed, in order.
    commands: Vec<Command>,
    /// Give the view the captures and the fit, or only the report.
    extras: bool,
    /// Show the capture-only report instead of the default-fit one.
    captures_only: bool,
}

fn harness(extras: bool, captures_only: bool) -> Harness<'static, Host> {
    let f = fixture();
    Harness::builder()
        .with_size(egui::vec2(SIZE[0], SIZE[1]))
        .with_context_setup(magcal_gui::setup_context)
        .build_ui_state(
            move |ui, host: &mut Host| {
                let extras = if host.extras {
                    HealthExtras {
                        captures: Some(&f.captures),
                        calibration: Some(&f.calibration),
                        ..HealthExtras::default()
                    }
                } else {
                    HealthExtras::default()
                };
                let report = if host.captures_only {
                    &f.captures_only
                } else {
                    &f.report
                };
                let mut commands = Commands::default();
                health::show(
                    ui,
                    &mut host.view,
                    report,
                    &f.rig,
                    &extras,
                    None,
                    &mut commands,
                );
                host.commands.extend(commands.take());
            },
            Host {
                view: HealthViewState::default(),
                commands: Vec::new(),
                extras,
                captures_only,
            },
        )
}

/// Sensor ids of the table's rows, top to bottom (row buttons are labelled "Sensor N").
fn table_ids(h: &Harness<'_, Host>) -> Vec<u32> {
    let mut rows: Vec<(f32, u32)> = h
        .query_all_by(|n| {
            n.label()
                .and_then(|l| l.strip_prefix("Sensor ").map(|r| r.parse::<u32>().is_ok()))
                .unwrap_or(false)
        })
        .map(|n| {
            let id = n
                .accesskit_node()
                .label()
                .and_then(|l| l.strip_prefix("Sensor ").and_then(|r| r.parse().ok()))
                .unwrap_or(0);
            (n.rect().min.y, id)
        })
        .collect();
    rows.sort_by(|a, b| a.0.total_cmp(&b.0));
    rows.into_iter().map(|(_, id)| id).collect()
}

/// Ids ordered by `metric`, largest first (or smallest), sensors without it last, ties by id.
fn expected_order(report: &HealthReport, metric: Metric, descending: bool) -> Vec<u32> {
    let mut with: Vec<(f64, u32)> = report
        .sensors
        .iter()
        .filter_map(|s| s.metric(metric).map(|v| (v, s.id)))
        .collect();
    with.sort_by(|a, b| {
        let o = if descending {
            b.0.total_cmp(&a.0)
        } else {
            a.0.total_cmp(&b.0)
        };
        o.then(a.1.cmp(&b.1))
    });
    let mut ids: Vec<u32> = with.into_iter().map(|(_, id)| id).collect();
    let mut without: Vec<u32> = report
        .sensors
        .iter()
        .filter(|s| s.metric(metric).is_none())
        .map(|s| s.id)
        .collect();
    without.sort_unstable();
    ids.extend(without);
    ids
}

fn failed_ids(report: &HealthReport) -> Vec<u32> {
    report
        .sensors
        .iter()
        .filter(|s| s.status == Severity::Fail)
        .map(|s| s.id)
        .collect()
}

#[test]
fn failed_sensors_are_listed_first_and_clicking_one_shows_its_findings() {
    let f = fixture();
    assert_eq!(failed_ids(&f.report), vec![5, 12, 20]);
    let mut h = harness(true, false);
    h.run();
    // Worst first by default: the three failed sensors head the table.
    let rows = table_ids(&h);
    assert_eq!(rows.len(), 32);
    let mut head = rows[..3].to_vec();
    head.sort_unstable();
    assert_eq!(head, vec![5, 12, 20], "table order {rows:?}");

    // Nothing selected yet: the details ask for a click.
    assert!(h.query_by_label("Sensor 12 · fail").is_none());
    let noisy = &f.report.sensor(12).unwrap().findings[0].message;
    let before = h.query_all_by_label(noisy).count();
    h.get_by_label("Sensor 12").click();
    h.run();
    assert_eq!(h.state().view.selected, Some(12));
    // Selecting is the view's own state: nothing for the app to do.
    assert!(h.state().commands.is_empty(), "{:?}", h.state().commands);
    h.get_by_label("Sensor 12 · fail");
    assert_eq!(
        h.query_all_by_label(noisy).count(),
        before + 1,
        "the noisy finding's sentence is shown: {noisy}"
    );
    h.get_by_label_contains("fail · noisy");

    // Clicking a dot in the rig views selects too.
    let dead = &f.report.sensor(5).unwrap().findings[0].message;
    assert!(dead.contains("Sensor 5 y"), "{dead}");
    let before = h.query_all_by_label(dead).count();
    h.get_by_label("Sensor 5 (top view)").click();
    h.run();
    assert_eq!(h.state().view.selected, Some(5));
    h.get_by_label("Sensor 5 · fail");
    assert_eq!(h.query_all_by_label(dead).count(), before + 1);
    h.get_by_label("Exclude 5 y");

    h.get_by_label("Sensor 20 (side view)").click();
    h.run();
    assert_eq!(h.state().view.selected, Some(20));
    assert!(h.query_all_by_label_contains("fail · saturated").count() >= 1);

    // Excluding from the details returns the sensor with its reasons.
    h.get_by_label("Exclude sensor 20").click();
    h.run();
    let excluded = h.state().commands.iter().find_map(|a| match a {
        Command::Exclude {
            target: ExclusionTarget::Sensor { id },
            reason,
        } => Some((*id, reason.clone())),
        _ => None,
    });
    let (id, reason) = excluded.expect("an Exclude command for a sensor");
    assert_eq!(id, 20);
    // What it is excluded for, and its findings as they were (SPEC §13.1).
    assert!(
        reason.starts_with("saturated ")
            && reason.contains("(findings before exclusion: fail saturated"),
        "{reason}"
    );
}

#[test]
fn clicking_a_sort_header_reorders_the_table() {
    let f = fixture();
    let mut h = harness(true, false);
    h.run();
    h.get_by_label("Sort by noise (counts)").click();
    h.run();
    let noise_desc = expected_order(&f.report, Metric::NoiseCounts, true);
    assert_eq!(noise_desc[0], 12, "the noisy sensor is the noisiest");
    assert_eq!(table_ids(&h), noise_desc);

    h.get_by_label("Sort by noise (counts)").click();
    h.run();
    assert_eq!(
        table_ids(&h),
        expected_order(&f.report, Metric::NoiseCounts, false)
    );

    // The signal span ratio sorts smallest (worst) first: the dead channel's sensor leads.
    h.get_by_label("Sort by signal span ratio").click();
    h.run();
    let response_asc = expected_order(&f.report, Metric::SpanRatio, false);
    assert_eq!(response_asc[0], 5);
    assert_eq!(table_ids(&h), response_asc);

    h.get_by_label("Sort by sensor").click();
    h.run();
    assert_eq!(table_ids(&h), (1..=32).collect::<Vec<u32>>());

    // The filter narrows the rows.
    h.get_by_label("Filter").focus();
    h.get_by_label("Filter").type_text("fail");
    h.run();
    assert_eq!(table_ids(&h), vec![5, 12, 20]);
}

#[test]
fn recapture_on_the_misplaced_pose_returns_its_index() {
    let f = fixture();
    let flagged: Vec<usize> = f
        .report
        .poses
        .iter()
        .filter(|p| p.recapture)
        .map(|p| p.index)
        .collect();
    assert_eq!(
        flagged,
        vec![40],
        "the misplaced pose is the one to recapture"
    );
    let mut h = harness(true, false);
    h.run();
    h.get_by_label("Recapture pose 40").click();
    h.run();
    assert_eq!(h.state().commands, vec![Command::RecapturePose(40)]);

    // "Apply all": one Exclude per suggested exclusion, with its reason.
    let before = h.state().commands.len();
    h.get_by_label("Apply all").click();
    h.run();
    let suggested: Vec<Command> = f
        .report
        .suggested_exclusions()
        .items
        .into_iter()
        .map(|e| Command::Exclude {
            target: e.target,
            reason: e.reason,
        })
        .collect();
    assert!(!suggested.is_empty());
    assert_eq!(h.state().commands[before..], suggested[..]);
    h.get_by_label("Apply exclusion of sensor 5 y").click();
    h.run();
    match h.state().commands.last() {
        Some(Command::Exclude {
            target: ExclusionTarget::Channel { index },
            reason,
        }) => {
            assert_eq!(*index, 13);
            assert!(reason.contains("Sensor 5 y"), "{reason}");
        }
        other => panic!("expected ExcludeChannel, got {other:?}"),
    }
    h.get_by_label("Exclude pose 40").click();
    h.run();
    assert!(matches!(
        h.state().commands.last(),
        Some(Command::Exclude {
            target: ExclusionTarget::Pose { index: 40 },
            ..
        })
    ));
}

#[test]
fn the_view_works_with_only_a_capture_report() {
    let f = fixture();
    let mut h = harness(false, true);
    h.run();
    h.get_by_label("Poses not checked: the pose check needs a fitted array.");
    h.get_by_label("No fit: capture checks only");
    h.get_by_label("Sensor 12").click();
    h.run();
    h.get_by_label("Sensor 12 · fail");
    h.get_by_label("Not shown: the view was given no captures.");
    h.get_by_label("Not shown: the view was given no fit.");
    // The capture checks alone find the same failed sensors.
    assert_eq!(failed_ids(&f.captures_only), vec![5, 12, 20]);
    let mut head = table_ids(&h)[..3].to_vec();
    head.sort_unstable();
    assert_eq!(head, vec![5, 12, 20]);
}

#[test]
fn snapshot_of_the_view() {
    let mut h = harness(true, false);
    h.run();
    h.get_by_label("Sensor 5").click();
    h.run();
    h.snapshot("health_view");
}

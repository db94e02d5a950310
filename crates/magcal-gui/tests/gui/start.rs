//! Start screen: fill in a new session and create it; reopen it from the recent list.

use std::time::Duration;

use super::support::{harness, persisted_in, step_until};
use egui_kittest::kittest::Queryable;
use magcal_gui::settings::View;

#[test]
fn create_a_session_from_the_start_screen_and_reopen_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut persisted = persisted_in(dir.path());
    // Every frame in the raw log, not only around captures (tests/gui/raw_log.rs).
    persisted.settings.keep_all_raw_frames = true;
    let mut h = harness(persisted);
    h.run_steps(2);
    assert_eq!(h.state().state.view, View::Start);

    let name = h.get_by_label("Session name");
    name.focus();
    name.type_text("-bench");
    h.run_steps(2);
    let operator = h.get_by_label("Operator");
    operator.focus();
    operator.type_text("Ada");
    h.run_steps(2);
    h.get_by_label("Create session").click();
    h.run_steps(3);

    let wb = h.state();
    assert_eq!(
        wb.state.view,
        View::Protocol,
        "log: {:?}",
        wb.state.messages.log
    );
    let active = wb.state.session.as_ref().expect("a session is open");
    assert!(
        active.session.meta.name.contains("-bench"),
        "{}",
        active.session.meta.name
    );
    assert_eq!(active.session.meta.operator, "Ada");
    assert!(active.session.dir().join("session.toml").is_file());
    assert_eq!(active.current_step, 0);
    assert_eq!(wb.state.persisted.recent_sessions.len(), 1);
    assert!(wb.state.source.is_some(), "the simulator is connected");

    // Frames flow into the live view.
    assert!(step_until(&mut h, Duration::from_secs(5), |wb| wb
        .state
        .source
        .as_ref()
        .is_some_and(|a| a.live.frames_received > 10)));

    // With the keep-all setting every received frame is also in the session's raw log,
    // readable as v1 frames.
    let session_dir = h.state().state.persisted.recent_sessions[0].clone();
    let raw_dir = session_dir.join("raw");
    assert!(
        step_until(&mut h, Duration::from_secs(5), |_| {
            std::fs::read_dir(&raw_dir)
                .ok()
                .and_then(|mut d| d.next())
                .and_then(|e| e.ok())
                .and_then(|e| magcal_core::acquisition::replay::read_raw_log(&e.path()).ok())
                .is_some_and(|(frames, stats)| frames.len() > 5 && stats.crc_errors == 0)
        }),
        "no raw log in {}",
        raw_dir.display()
    );

    // Back to Start: the new session is in the recent list and opens again.
    h.get_by_label("Start").click();
    h.run_steps(2);
    h.get_by_label("Recent sessions").hover();
    h.run_steps(2);
    let folder = session_dir
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    let open_label = format!("Open {folder}");
    let open = h.get_by_label(&open_label);
    eprintln!("open button at {:?}", open.rect());
    open.click();
    h.run_steps(3);
    assert_eq!(
        h.state().state.view,
        View::Protocol,
        "{:?}",
        h.state().state.messages.log
    );
    assert_eq!(
        h.state()
            .state
            .session
            .as_ref()
            .map(|a| a.session.dir().to_path_buf()),
        Some(session_dir)
    );
}

/// At 1024×700 with Help open the Start screen stacks its columns: no two of its controls
/// overlap and none runs under the Help panel.
#[test]
fn the_start_screen_holds_its_layout_small_and_with_help_open() {
    let dir = tempfile::tempdir().unwrap();
    let mut persisted = persisted_in(dir.path());
    persisted.settings.show_help = true;
    persisted.new_session.source = magcal_gui::settings::SourceChoice::Serial {
        port: "/dev/ttyUSB0".into(),
        baud: 921_600,
    };
    let wb = magcal_gui::app::Workbench::new(persisted, magcal_gui::dialog::DialogProvider::stub());
    let mut h = egui_kittest::Harness::builder()
        .with_size(egui::vec2(1024.0, 700.0))
        .with_max_steps(10_000)
        .with_context_setup(magcal_gui::setup_context)
        .build_ui_state(|ui, wb: &mut magcal_gui::app::Workbench| wb.frame(ui), wb);
    h.run_steps(3);
    let labels = [
        "Session name",
        "Operator",
        "Create session",
        "Open session folder…",
        "Port path",
        "460800",
        "1000000",
        "Change…",
    ];
    let mut rects: Vec<(&str, egui::Rect)> = labels
        .iter()
        .map(|l| (*l, h.get_by_label(l).rect()))
        .collect();
    for node in h.get_all_by_label("Choose…") {
        rects.push(("Choose…", node.rect()));
    }
    let help_left = h.get_by_label("Keyboard shortcuts").rect().left();
    for (i, (a, ra)) in rects.iter().enumerate() {
        assert!(
            ra.right() <= help_left + 0.5,
            "{a} ({ra:?}) runs under the Help panel (from x = {help_left})"
        );
        for (b, rb) in &rects[i + 1..] {
            assert!(!ra.intersects(*rb), "{a} {ra:?} overlaps {b} {rb:?}");
        }
    }
}

/// Where no file dialog can open (no portal, GTK or zenity), choosing a file says so on screen
/// and offers a typed path, which goes where the dialog's answer would have gone.
#[test]
fn without_file_dialogs_the_path_is_typed_instead_and_the_rig_sets_the_baud() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = super::support::harness(super::support::persisted_in(dir.path()));
    h.state_mut().dialogs.provider.set_unavailable(true);
    h.state_mut().state.persisted.new_session.source = magcal_gui::settings::SourceChoice::Serial {
        port: "/dev/ttyUSB9".into(),
        baud: 921_600,
    };
    h.run_steps(2);
    // The rig's "Choose…" is the first of its name on the new-session form.
    h.get_all_by_label("Choose…").next().unwrap().click();
    h.run_steps(3);
    let wb = h.state();
    assert_eq!(
        wb.state.path_prompt,
        Some(magcal_gui::dialog::DialogPurpose::RigFile)
    );
    let banner = wb.state.messages.banner.as_ref().expect("a banner says so");
    assert!(
        banner.message.contains("No file dialog could open"),
        "{}",
        banner.message
    );
    assert!(h.query_by_label("Use this path").is_some());
    // The repository's asset, as an absolute path without `..` (what the field keeps).
    let rig = std::fs::canonicalize(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../assets/rigs/wearable32-text.toml"
    ))
    .unwrap()
    .to_string_lossy()
    .into_owned();
    h.state_mut().views.typed_path = rig.clone();
    h.run_steps(1);
    h.get_by_label("Use this path").click();
    h.run_steps(3);
    let wb = h.state();
    // Stored absolute with `..` resolved (the package sits two folders below the assets).
    let canonical = std::fs::canonicalize(rig).unwrap();
    assert_eq!(
        std::path::Path::new(&wb.state.persisted.new_session.rig_path),
        canonical
    );
    // The serial source takes the chosen rig's link baud (its text firmware runs at 115200).
    assert!(matches!(
        wb.state.persisted.new_session.source,
        magcal_gui::settings::SourceChoice::Serial { baud: 115_200, .. }
    ));
    assert_eq!(wb.state.path_prompt, None);
    assert!(h.query_by_label("Use this path").is_none());
    // The Start screen describes the chosen rig's link, not the built-in one's.
    assert!(
        h.query_by_label_contains("Link (rig wearable-32-text): text lines")
            .is_some()
    );
}

/// "Real bench" on Start: the session's simulator drifts, has a magnet off its axis and a
/// cruder fixture, and says so where the source is described.
#[test]
fn the_simulator_can_be_a_real_bench() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    h.get_by_label("Real bench").click();
    h.run_steps(2);
    assert!(matches!(
        h.state().state.persisted.new_session.source,
        magcal_gui::settings::SourceChoice::Simulator {
            real_bench: true,
            ..
        }
    ));
    h.get_by_label("Create session").click();
    h.run_steps(3);
    let wb = h.state();
    let acq = wb
        .state
        .source
        .as_ref()
        .expect("the simulator is connected");
    assert!(
        acq.choice.describe().contains("real bench"),
        "{}",
        acq.choice.describe()
    );
}

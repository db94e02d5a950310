//! The session's raw log: written while a step is captured (with the seconds before it),
//! not while the link idles, unless the setting keeps every frame.

use std::time::Duration;

use super::session::start_session;
use super::support::{harness, persisted_in, step_until};
use egui_kittest::kittest::Queryable;
use magcal_gui::app::Workbench;

/// Bytes the source has written to its raw log so far (whatever is still buffered too).
fn raw_bytes(wb: &Workbench) -> u64 {
    wb.state
        .source
        .as_ref()
        .and_then(|a| a.status.stats.raw_log.as_ref())
        .map_or(0, |r| r.bytes)
}

fn frames(wb: &Workbench) -> u64 {
    wb.state
        .source
        .as_ref()
        .map_or(0, |a| a.live.frames_received)
}

/// Steps until `n` more frames arrived.
fn idle_frames(h: &mut egui_kittest::Harness<'static, Workbench>, n: u64) {
    let target = frames(h.state()) + n;
    assert!(step_until(h, Duration::from_secs(20), |wb| frames(wb) >= target));
}

#[test]
fn an_idle_link_writes_no_raw_frames_and_a_capture_does() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    start_session(&mut h, dir.path());
    // 500 frames of 206 bytes at 1000 frames/s, nothing captured: nothing logged.
    idle_frames(&mut h, 500);
    assert!(
        h.state()
            .state
            .source
            .as_ref()
            .unwrap()
            .status
            .stats
            .raw_log
            .is_some()
    );
    assert_eq!(raw_bytes(h.state()), 0);

    h.get_by_label("Capture").click();
    let captured = |wb: &Workbench| wb.state.session.as_ref().map_or(0, |a| a.captured_count());
    assert!(step_until(&mut h, Duration::from_secs(10), |wb| captured(
        wb
    ) == 1));
    h.run_steps(5);
    let after_capture = raw_bytes(h.state());
    // The ring before the capture (full after 500 idle frames) and the capture's frames.
    assert!(
        after_capture >= magcal_core::acquisition::raw::RawRecorder::RING_BYTES as u64,
        "{after_capture}"
    );
    // Idle again: the log stops growing.
    idle_frames(&mut h, 500);
    assert_eq!(raw_bytes(h.state()), after_capture);

    // With the setting on, idle frames are logged too.
    h.state_mut()
        .push(magcal_gui::command::Command::SetKeepAllRawFrames(true));
    h.run_steps(2);
    idle_frames(&mut h, 300);
    assert!(raw_bytes(h.state()) > after_capture);
    assert!(h.state().state.persisted.settings.keep_all_raw_frames);
}

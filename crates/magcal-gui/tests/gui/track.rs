//! The Track screen on a fitted demo session with the simulator (seed 1, the session's own):
//! "no magnet" while the magnet is removed, converged fixes only, every frame located, the
//! fit named, and the fixes published as UDP datagrams.

use std::net::UdpSocket;
use std::time::{Duration, Instant};

use crate::shared::demo::demo_session;
use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use magcal_core::tracking::FixState;
use magcal_gui::app::Workbench;
use magcal_gui::command::Command;
use magcal_gui::settings::View;

use super::support::{harness, step_until};

/// The demo session opened and fitted (the fit only; the result screens are not waited for).
fn fitted(h: &mut Harness<'static, Workbench>) {
    h.run_steps(3);
    assert!(h.state().state.session.is_some(), "the demo session opened");
    h.state_mut().push(Command::StartFit);
    assert!(
        step_until(h, Duration::from_secs(300), |wb| wb
            .state
            .session
            .as_ref()
            .is_some_and(|a| a.results.fit.is_some())),
        "the fit finished"
    );
}

fn state_is(wb: &Workbench, state: FixState) -> bool {
    wb.state
        .tracker
        .as_ref()
        .and_then(|t| t.latest_live.as_ref())
        .is_some_and(|l| l.state == state)
}

#[test]
fn track_says_no_magnet_draws_converged_fixes_and_publishes_them() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(demo_session(dir.path(), 10).unwrap());
    fitted(&mut h);
    h.get_by_label("Track").click();
    h.run_steps(2);
    assert_eq!(h.state().state.view, View::Track);
    // The screen names the fit it tracks with.
    assert!(
        h.query_by_label_contains("Showing the joint fit").is_some()
            || h.query_by_label_contains("Showing fit").is_some(),
        "no active-fit line"
    );
    h.get_by_label("Track with this calibration").click();
    h.run_steps(3);
    // Baseline step: the magnet is removed, as after the protocol's final baseline.
    h.state_mut().push(Command::GotoStep(0));
    assert!(
        step_until(&mut h, Duration::from_secs(30), |wb| state_is(
            wb,
            FixState::NoMagnet
        ) && wb
            .state
            .tracker
            .as_ref()
            .is_some_and(|t| t.no_magnet > 50)),
        "no \"no magnet\" state: {:?}",
        h.state().state.tracker.as_ref().map(|t| &t.latest_live)
    );
    h.run_steps(2);
    assert!(h.query_by_label("no magnet").is_some());
    assert!(h.query_by_label("converged").is_none());
    assert!(h.query_by_label_contains("position (").is_none());
    {
        let t = h.state().state.tracker.as_ref().unwrap();
        assert!(t.trail.is_empty(), "a trail without a magnet");
        assert_eq!(t.not_converged, 0, "fits to noise were attempted");
    }

    // Re-zero with the magnet away: the next second of frames becomes the offsets, with the
    // baseline's progress shown meanwhile and what it did after.
    h.get_by_label("Re-zero").click();
    h.run_steps(1);
    assert!(
        step_until(&mut h, Duration::from_secs(30), |wb| wb
            .state
            .tracker
            .as_ref()
            .is_some_and(|t| t.last_baseline.is_some())),
        "the baseline did not finish"
    );
    h.run_steps(2);
    {
        let t = h.state().state.tracker.as_ref().unwrap();
        assert!(
            t.baseline_frames >= 50,
            "{} baseline frames",
            t.baseline_frames
        );
        let b = t.last_baseline.as_ref().unwrap();
        // The simulator's background has not changed: the offsets barely moved.
        assert!(b.offset_change_rms_counts < 2.0, "{b:?}");
    }
    assert!(h.query_by_label_contains("last baseline:").is_some());
    assert!(step_until(&mut h, Duration::from_secs(10), |wb| state_is(
        wb,
        FixState::NoMagnet
    )));

    // The control says what it does, then the magnet goes to the next protocol pose.
    assert!(
        h.query_by_label_contains("steps through the protocol poses")
            .is_some()
    );
    h.get_by_label("Move the virtual magnet").click();
    h.run_steps(2);
    let placed = {
        let a = h.state().state.session.as_ref().unwrap();
        a.session.protocol.steps[a.current_step]
            .pose
            .expect("a pose step")
    };
    let before = h.state().state.tracker.as_ref().unwrap().fixes;
    assert!(step_until(&mut h, Duration::from_secs(30), |wb| {
        state_is(wb, FixState::Fix)
            && wb
                .state
                .tracker
                .as_ref()
                .is_some_and(|t| t.trail.len() > 50)
    }));
    h.run_steps(2);
    assert!(h.query_by_label("converged").is_some());
    assert!(h.query_by_label("no magnet").is_none());
    {
        let t = h.state().state.tracker.as_ref().unwrap();
        // Every frame located: the simulator's 100 frames/s, none skipped.
        assert_eq!(t.skipped_frames, 0);
        assert!(t.falling_behind().is_none(), "{:?}", t.falling_behind());
        assert!(t.fixes > before + 50);
        // The trail holds converged fixes only, all at the placed magnet.
        for p in &t.trail {
            let error_mm = (p.position_m - placed.position_m).norm() * 1e3;
            assert!(
                error_mm < 5.0,
                "trail point {error_mm:.1} mm from the magnet"
            );
        }
    }

    // Publish: every fix as a JSON line to a UDP address typed on the screen.
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    socket.set_nonblocking(true).unwrap();
    let addr = socket.local_addr().unwrap().to_string();
    let field = h.get_by_label("to");
    field.focus();
    field.type_text(&addr);
    h.run_steps(2);
    h.get_by_label("Publish").click();
    h.run_steps(2);
    assert_eq!(
        h.state()
            .state
            .tracker
            .as_ref()
            .and_then(|t| t.publishing)
            .map(|a| a.to_string()),
        Some(addr.clone())
    );
    let mut datagrams = Vec::new();
    let mut buf = [0u8; 2048];
    let start = Instant::now();
    while datagrams.len() < 30 && start.elapsed() < Duration::from_secs(30) {
        h.run_steps(1);
        std::thread::sleep(Duration::from_millis(10));
        while let Ok(n) = socket.recv(&mut buf) {
            datagrams.push(String::from_utf8_lossy(&buf[..n]).into_owned());
        }
    }
    assert!(datagrams.len() >= 30, "{} datagrams", datagrams.len());
    for d in &datagrams {
        let fix: serde_json::Value = serde_json::from_str(d).unwrap_or_else(|e| panic!("{e}: {d}"));
        assert_eq!(fix["state"], "fix", "{d}");
        assert!(fix["position_m"].is_array(), "{d}");
    }
    h.run_steps(2);
    assert!(h.query_by_label_contains("fixes sent to").is_some());
}

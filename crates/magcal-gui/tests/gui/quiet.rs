//! A quiet window: the workbench asks for a frame only as often as what the
//! current screen shows live needs (`repaint.rs`): nothing with no source and no work,
//! the link's status at 4 Hz (Protocol), a capture's progress at 10 Hz, plots at 30 Hz (Live),
//! a fit's curves at 60 Hz (Fit);
//! frames are still drained on every frame drawn, so captures complete.

use std::time::Duration;

use super::support::{harness, persisted_in, step_until};
use crate::shared::demo::demo_session;
use crossbeam_channel::{Receiver, Sender};
use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use magcal_core::acquisition::frame::Frame;
use magcal_core::acquisition::source::{
    FrameSource, LinkState, SourceRequest, SourceStats, SourceStatus,
};
use magcal_gui::app::Workbench;
use magcal_gui::command::Command;
use magcal_gui::repaint::{FIT_INTERVAL, INDICATOR_INTERVAL, PLOT_INTERVAL, STATUS_INTERVAL};
use magcal_gui::settings::{SourceChoice, View};

/// The repaint the last frame asked for (`Duration::MAX`: none).
fn requested_repaint(h: &Harness<'_, Workbench>) -> Duration {
    h.output()
        .viewport_output
        .get(&egui::ViewportId::ROOT)
        .map_or(Duration::MAX, |v| v.repaint_delay)
}

/// The first frames of a screen lay it out: egui asks for them at once (a widget it has not
/// seen yet is drawn again). What a screen asks for after that is its own pace.
fn settle(h: &mut Harness<'_, Workbench>) {
    for _ in 0..4 {
        h.step();
    }
}

/// A source that streams whatever the test sends, always "streaming".
pub struct ScriptedSource {
    pub frames: Receiver<Frame>,
}

impl FrameSource for ScriptedSource {
    fn frames(&self) -> &Receiver<Frame> {
        &self.frames
    }
    fn status(&self) -> SourceStatus {
        SourceStatus {
            state: LinkState::Streaming,
            stats: SourceStats::default(),
            description: "scripted".into(),
        }
    }
    fn request(&self, _: SourceRequest) {}
    fn sensor_count(&self) -> usize {
        32
    }
}

pub fn send(tx: &Sender<Frame>, seq: u32) {
    let _ = tx.try_send(Frame {
        seq,
        device_time_us: seq * 10_000,
        counts: vec![32_768; 96],
    });
}

/// Attaches a scripted source to the workbench (as a serial port, with the real sources'
/// frames-channel capacity) and returns the sender its frames come from.
pub fn attach_scripted_source(h: &mut Harness<'static, Workbench>) -> Sender<Frame> {
    let (tx, rx) =
        crossbeam_channel::bounded(magcal_core::acquisition::source::FRAME_CHANNEL_CAPACITY);
    h.state_mut().attach_source(
        SourceChoice::Serial {
            port: "/dev/scripted".into(),
            baud: 921_600,
        },
        Box::new(ScriptedSource { frames: rx }),
    );
    tx
}

/// A new session on the Protocol screen with a scripted source attached (frames channel of the
/// sources' capacity).
pub fn protocol_with_scripted_source(
    dir: &std::path::Path,
) -> (Harness<'static, Workbench>, Sender<Frame>) {
    let mut h = harness(persisted_in(dir));
    h.run_steps(2);
    h.get_by_label("Create session").click();
    h.run_steps(3);
    assert_eq!(h.state().state.view, View::Protocol);
    let tx = attach_scripted_source(&mut h);
    for seq in 0..20 {
        send(&tx, seq);
    }
    h.run_steps(3);
    (h, tx)
}

#[test]
fn with_no_source_and_no_work_the_window_asks_for_no_frame() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run();
    h.step();
    assert_eq!(
        requested_repaint(&h),
        Duration::MAX,
        "the idle Start screen asked for a repaint"
    );
    assert!(!h.ctx.has_requested_repaint());
}

#[test]
fn a_streaming_source_redraws_its_status_at_4_hz_and_plots_at_30() {
    let dir = tempfile::tempdir().unwrap();
    let (mut h, tx) = protocol_with_scripted_source(dir.path());
    // Protocol: the stability dot and the status bar's rate only.
    for seq in 20..40 {
        send(&tx, seq);
        h.step();
        assert_eq!(
            requested_repaint(&h),
            STATUS_INTERVAL,
            "Protocol, frame {seq}"
        );
    }
    assert!(STATUS_INTERVAL >= Duration::from_millis(100));
    // Live: the strip chart.
    h.state_mut().push(Command::Navigate(View::Live));
    settle(&mut h);
    for seq in 40..50 {
        send(&tx, seq);
        h.step();
        assert_eq!(
            requested_repaint(&h),
            PLOT_INTERVAL,
            "Live, frame {seq}: {:?}",
            h.ctx.repaint_causes()
        );
    }
    assert!(PLOT_INTERVAL >= Duration::from_millis(33));
    // The frames were all drained, at whatever pace the screens drew.
    let received = h
        .state()
        .state
        .source
        .as_ref()
        .unwrap()
        .live
        .frames_received;
    assert_eq!(received, 50);
    // Disconnected: quiet again.
    h.state_mut().push(Command::Disconnect);
    h.run_steps(2);
    h.step();
    assert_eq!(requested_repaint(&h), Duration::MAX);
}

/// A capture consumes every frame that waited since the last frame drawn: at a 10 Hz pace a
/// 100 frames/s link leaves ten at a time, and a whole step's frames can wait at once.
#[test]
fn a_capture_completes_on_frames_drained_in_one_slow_frame() {
    let dir = tempfile::tempdir().unwrap();
    let (mut h, tx) = protocol_with_scripted_source(dir.path());
    let needed = {
        let active = h.state().state.session.as_ref().unwrap();
        active.session.protocol.steps[active.current_step].frames
    };
    h.state_mut().push(Command::StartCapture);
    // Past the settling time after the (simulated) magnet last moved.
    assert!(step_until(&mut h, Duration::from_secs(10), |wb| wb
        .state
        .capture_progress()
        .is_some_and(|p| !p.settling)));
    // The capture's progress bar moves: indicators at 10 Hz (once the bar is laid out).
    settle(&mut h);
    assert_eq!(
        requested_repaint(&h),
        INDICATOR_INTERVAL,
        "during a capture"
    );
    for seq in 0..needed {
        send(&tx, 100 + seq);
    }
    h.step();
    assert_eq!(
        h.state().state.session.as_ref().unwrap().captured_count(),
        1,
        "the step's {needed} frames were consumed in one frame: {:?}",
        h.state().state.messages.log
    );
}

#[test]
fn the_fit_screen_draws_fast_while_a_fit_runs() {
    let dir = tempfile::tempdir().unwrap();
    let mut persisted = demo_session(dir.path(), 5).unwrap();
    persisted.settings.fit_method = magcal_core::calibration::Method::Paper;
    persisted.settings.fit_iterations = 5000;
    persisted.last_view = View::Fit;
    let mut h = harness(persisted);
    h.run_steps(3);
    h.state_mut().push(Command::StartFit);
    assert!(step_until(&mut h, Duration::from_secs(60), |wb| wb
        .state
        .tasks()
        .and_then(|t| t.fit.as_ref())
        .is_some_and(|f| !f.history.is_empty())));
    settle(&mut h);
    assert_eq!(
        requested_repaint(&h),
        FIT_INTERVAL,
        "Fit screen during a fit: {:?}",
        h.ctx.repaint_causes()
    );
    // The same fit seen from the Protocol screen: its status line only.
    h.state_mut().push(Command::Navigate(View::Protocol));
    settle(&mut h);
    // The policy, not the context's delay: a wake-up the fit worker prepared while the Fit
    // screen was still shown may land a frame later with the Fit screen's pace.
    assert_eq!(
        magcal_gui::repaint::live(&h.state().state, std::time::Instant::now()),
        magcal_gui::repaint::Live::Indicators,
        "Protocol during a fit"
    );
    assert!(h.state().state.tasks().is_some_and(|t| t.fit.is_some()));
    h.state_mut().push(Command::CancelFit);
    assert!(step_until(&mut h, Duration::from_secs(30), |wb| wb
        .state
        .tasks()
        .is_none_or(|t| !t.is_busy())));
}

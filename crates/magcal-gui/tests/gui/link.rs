//! A link that goes away while a session is open: the operator is told (log and banner), the
//! protocol screen shows the link state instead of a stale "still", and capturing is refused
//! until frames arrive again.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::support::{harness, logged, persisted_in, step_until};
use crossbeam_channel::{Receiver, Sender};
use egui_kittest::kittest::Queryable;
use magcal_core::acquisition::frame::Frame;
use magcal_core::acquisition::source::{
    FrameSource, LinkState, SourceRequest, SourceStats, SourceStatus,
};
use magcal_gui::command::Command;
use magcal_gui::settings::{SourceChoice, View};

/// A source whose frames and link state the test drives.
struct ScriptedSource {
    frames: Receiver<Frame>,
    state: Arc<Mutex<LinkState>>,
}

impl FrameSource for ScriptedSource {
    fn frames(&self) -> &Receiver<Frame> {
        &self.frames
    }
    fn status(&self) -> SourceStatus {
        SourceStatus {
            state: self.state.lock().unwrap().clone(),
            stats: SourceStats::default(),
            description: "scripted".into(),
        }
    }
    fn request(&self, _: SourceRequest) {}
    fn sensor_count(&self) -> usize {
        32
    }
}

fn send(tx: &Sender<Frame>, seq: u32) {
    let _ = tx.try_send(Frame {
        seq,
        device_time_us: seq * 10_000,
        counts: vec![32_768; 96],
    });
}

#[test]
fn a_lost_link_is_reported_and_blocks_capture() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    h.get_by_label("Create session").click();
    h.run_steps(3);
    assert_eq!(h.state().state.view, View::Protocol);

    let (tx, rx) = crossbeam_channel::bounded(1024);
    let state = Arc::new(Mutex::new(LinkState::Streaming));
    h.state_mut().attach_source(
        SourceChoice::Serial {
            port: "/dev/scripted".into(),
            baud: 921_600,
        },
        Box::new(ScriptedSource {
            frames: rx,
            state: Arc::clone(&state),
        }),
    );
    for seq in 0..50 {
        send(&tx, seq);
    }
    h.run_steps(3);
    h.get_by_label_contains("Capture");
    assert!(h.query_by_label_contains("no frames to capture").is_none());

    // Unplugged.
    *state.lock().unwrap() = LinkState::Disconnected;
    h.run_steps(3);
    assert!(
        logged(h.state(), "disconnected"),
        "{:?}",
        h.state().state.messages.log
    );
    h.get_by_label_contains("Link disconnected: no frames to capture");
    let before = h.state().state.session.as_ref().unwrap().captured_count();
    h.state_mut().push(Command::StartCapture);
    h.run_steps(2);
    assert!(h.state().state.source.as_ref().unwrap().run.is_none());
    assert!(logged(h.state(), "not capturing"));

    // Back: frames arrive again and a capture goes through.
    *state.lock().unwrap() = LinkState::Streaming;
    let sender = std::thread::Builder::new()
        .name("scripted-frames".into())
        .spawn(move || {
            for seq in 50..2_000 {
                send(&tx, seq);
                std::thread::sleep(Duration::from_millis(2));
            }
        })
        .unwrap();
    h.run_steps(3);
    assert!(logged(h.state(), "frames arriving again"));
    h.state_mut().push(Command::StartCapture);
    assert!(
        step_until(&mut h, Duration::from_secs(20), |wb| wb
            .state
            .session
            .as_ref()
            .is_some_and(|a| a.captured_count() == before + 1)),
        "{:?}",
        h.state().state.messages.log
    );
    drop(h);
    sender.join().unwrap();
}

/// A serial source that has sent some bytes, in a given link state.
struct PortWithBytes {
    frames: Receiver<Frame>,
    state: Arc<Mutex<LinkState>>,
    first_bytes: Vec<u8>,
}

impl FrameSource for PortWithBytes {
    fn frames(&self) -> &Receiver<Frame> {
        &self.frames
    }
    fn status(&self) -> SourceStatus {
        SourceStatus {
            state: self.state.lock().unwrap().clone(),
            stats: SourceStats {
                first_bytes: self.first_bytes.clone(),
                ..SourceStats::default()
            },
            description: "port".into(),
        }
    }
    fn request(&self, _: SourceRequest) {}
    fn sensor_count(&self) -> usize {
        32
    }
}

#[test]
fn start_shows_the_first_lines_and_proposes_a_link_and_says_connected_only_once_open() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    assert_eq!(h.state().state.view, View::Start);
    let values: Vec<String> = (0..96).map(|i| (30_000 + i).to_string()).collect();
    let line = format!("Raw: {}\r\n", values.join(","));
    let first_bytes = format!("00,30001\r\nboot v2\r\n{line}{line}{line}").into_bytes();
    let (_tx, rx) = crossbeam_channel::bounded(16);
    let state = Arc::new(Mutex::new(LinkState::Connecting));
    h.state_mut().attach_source(
        SourceChoice::Serial {
            port: "/dev/text-array".into(),
            baud: 115_200,
        },
        Box::new(PortWithBytes {
            frames: rx,
            state: Arc::clone(&state),
            first_bytes,
        }),
    );
    h.run_steps(3);
    // The port is not open yet: no "connected" in the log.
    assert!(
        !logged(h.state(), "connected:"),
        "{:?}",
        h.state().state.messages.log
    );
    assert!(logged(h.state(), "opening /dev/text-array"));
    h.get_by_label("First lines from the port");
    h.get_by_label("boot v2");
    h.get_by_label_contains("96 values per line = 32 sensors × 3 after \"Raw:\"");
    // The built-in rig is v1: the Start screen proposes the text link it saw.
    h.get_by_label("Proposed [link] for the rig file:");
    h.get_by_label_contains("format = \"text\"");
    h.get_by_label_contains("prefix = \"Raw:\"");

    *state.lock().unwrap() = LinkState::Streaming;
    h.run_steps(3);
    let connected = h
        .state()
        .state
        .messages
        .log
        .iter()
        .filter(|l| l.message.contains("connected: /dev/text-array"))
        .count();
    assert_eq!(connected, 1, "{:?}", h.state().state.messages.log);
}

#[test]
fn a_second_session_gets_a_name_of_its_own() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    h.get_by_label("Create session").click();
    h.run_steps(3);
    let first = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .dir()
        .to_path_buf();
    h.state_mut().push(Command::CloseSession);
    h.state_mut().push(Command::Navigate(View::Start));
    h.run_steps(3);
    h.get_by_label("Create session").click();
    h.run_steps(3);
    let wb = h.state();
    let second = wb
        .state
        .session
        .as_ref()
        .expect("a second session")
        .session
        .dir();
    assert_ne!(first, second, "{:?}", wb.state.messages.log);
    assert!(!logged(wb, "already exists"), "{:?}", wb.state.messages.log);
}

/// A serial port that does not exist: one error message (the banner; the Live screen and the
/// status bar say "error" without repeating it), no "connected", and no raw file made.
#[test]
fn a_port_that_does_not_exist_is_one_error_and_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(persisted_in(dir.path()));
    h.run_steps(2);
    h.get_by_label("Create session").click();
    h.run_steps(3);
    let port = "/dev/magcal-no-such-port";
    // The session's simulator recorded its own raw file; the port must add none.
    let raw = h
        .state()
        .state
        .session
        .as_ref()
        .unwrap()
        .session
        .dir()
        .join("raw");
    let count_raw = || std::fs::read_dir(&raw).map_or(0, |d| d.count());
    let raw_before = count_raw();
    h.state_mut().push(Command::Connect(SourceChoice::Serial {
        port: port.into(),
        baud: 921_600,
    }));
    assert!(step_until(&mut h, Duration::from_secs(10), |wb| wb
        .state
        .source
        .as_ref()
        .is_some_and(|a| matches!(a.status.state, LinkState::Error(_)))));
    h.state_mut().state.view = View::Live;
    h.run_steps(3);
    let shown = h.query_all_by_label_contains(port).count();
    let wb = h.state();
    let banner = wb
        .state
        .messages
        .banner
        .as_ref()
        .expect("the error is on screen");
    assert!(banner.message.contains(port), "{}", banner.message);
    // The banner, and the connection row naming the port (not the error) on Live.
    assert!(shown <= 2, "{shown} widgets name {port}");
    assert_eq!(
        h.query_all_by_label_contains("no such port").count()
            + h.query_all_by_label_contains("not found").count(),
        1,
        "the error is said once"
    );
    assert!(!logged(wb, &format!("connected: {port}")));
    assert_eq!(
        count_raw(),
        raw_before,
        "a raw file made for a port that never opened"
    );
}

//! Shared pieces of the GUI tests: a kittest harness around the workbench.

#![allow(dead_code)]

use std::path::Path;
use std::time::{Duration, Instant};

use egui_kittest::Harness;
use magcal::gui::app::Workbench;
use magcal::gui::dialog::DialogProvider;
use magcal::gui::state::{Persisted, SourceChoice};

pub const SIZE: [f32; 2] = [1280.0, 800.0];

/// A workbench with stub dialogs whose sessions go to `sessions_dir`, driven by kittest.
pub fn harness(persisted: Persisted) -> Harness<'static, Workbench> {
    let wb = Workbench::new(persisted, DialogProvider::stub());
    Harness::builder()
        .with_size(egui::vec2(SIZE[0], SIZE[1]))
        .with_max_steps(10_000)
        .with_context_setup(magcal::gui::setup_context)
        .build_ui_state(|ui, wb: &mut Workbench| wb.frame(ui), wb)
}

/// Settings for tests: sessions under `dir`, a fast simulator.
pub fn persisted_in(dir: &Path) -> Persisted {
    let mut p = Persisted::default();
    p.settings.sessions_dir = dir.to_path_buf();
    p.new_session.source = SourceChoice::Simulator {
        seed: 7,
        rate_hz: 1000.0,
    };
    p
}

/// Steps the UI in real time until `done` holds or `timeout` passes; returns whether it held.
pub fn step_until(
    harness: &mut Harness<'static, Workbench>,
    timeout: Duration,
    mut done: impl FnMut(&Workbench) -> bool,
) -> bool {
    let start = Instant::now();
    while start.elapsed() < timeout {
        harness.step();
        if done(harness.state()) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    false
}

/// A protocol like the paper's but with few frames per step, so a session runs in seconds.
pub fn write_fast_protocol(dir: &Path, frames: u32) -> std::path::PathBuf {
    let text = magcal::protocol::DEFAULT_PROTOCOL_TOML
        .replace(
            "frames_per_pose = 100",
            &format!("frames_per_pose = {frames}"),
        )
        .replace(
            "baseline_frames = 200",
            &format!("baseline_frames = {}", frames * 2),
        );
    let path = dir.join("fast-protocol.toml");
    std::fs::write(&path, text).expect("write the test protocol");
    path
}

/// A frame source over the simulator's `VirtualRig`, for tests only: frames at `rate_hz` on a
/// named thread, `PlaceMagnet` moves the virtual magnet (with placement error).
pub mod test_source {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};
    use std::thread::JoinHandle;
    use std::time::{Duration, Instant};

    use crossbeam_channel::{Receiver, Sender};
    use magcal::acquisition::frame::Frame;
    use magcal::acquisition::source::{
        FrameSource, LinkState, SourceRequest, SourceStats, SourceStatus,
    };
    use magcal::rig::Rig;
    use magcal::simulator::{SimConfig, VirtualRig};

    pub struct TestSource {
        frames: Receiver<Frame>,
        requests: Sender<SourceRequest>,
        status: Arc<Mutex<SourceStatus>>,
        stop: Arc<AtomicBool>,
        handle: Option<JoinHandle<()>>,
        sensors: usize,
    }

    impl TestSource {
        pub fn start(rig: &Rig, seed: u64, rate_hz: f64) -> TestSource {
            let mut vr = VirtualRig::new(
                rig.clone(),
                SimConfig {
                    seed,
                    ..SimConfig::default()
                },
            );
            let (tx, frames) = crossbeam_channel::bounded(1024);
            let (requests, req_rx) = crossbeam_channel::bounded::<SourceRequest>(64);
            let status = Arc::new(Mutex::new(SourceStatus {
                state: LinkState::Streaming,
                stats: SourceStats::default(),
                description: format!("test simulator seed {seed}"),
            }));
            let stop = Arc::new(AtomicBool::new(false));
            let (thread_status, thread_stop) = (Arc::clone(&status), Arc::clone(&stop));
            let period = Duration::from_secs_f64(1.0 / rate_hz);
            let handle = std::thread::Builder::new()
                .name("test-sim-source".into())
                .spawn(move || {
                    let start = Instant::now();
                    let mut seq = 0u32;
                    while !thread_stop.load(Ordering::Relaxed) {
                        for r in req_rx.try_iter() {
                            #[allow(irrefutable_let_patterns)]
                            if let SourceRequest::PlaceMagnet(p) = r {
                                vr.place_magnet(p);
                            }
                        }
                        let counts = vr.frame_counts();
                        let frame = Frame {
                            seq,
                            device_time_us: start.elapsed().as_micros() as u32,
                            counts,
                        };
                        seq = seq.wrapping_add(1);
                        let dropped = tx.try_send(frame).is_err();
                        if let Ok(mut s) = thread_status.lock() {
                            s.stats.frames += 1;
                            s.stats.dropped_frames += dropped as u64;
                            s.stats.frame_rate_hz = rate_hz;
                        }
                        std::thread::sleep(period);
                    }
                })
                .expect("spawn the test source");
            TestSource {
                frames,
                requests,
                status,
                stop,
                handle: Some(handle),
                sensors: rig.sensor_count(),
            }
        }
    }

    impl FrameSource for TestSource {
        fn frames(&self) -> &Receiver<Frame> {
            &self.frames
        }
        fn status(&self) -> SourceStatus {
            self.status.lock().map(|s| s.clone()).expect("status lock")
        }
        fn request(&self, request: SourceRequest) {
            let _ = self.requests.send(request);
        }
        fn sensor_count(&self) -> usize {
            self.sensors
        }
    }

    impl Drop for TestSource {
        fn drop(&mut self) {
            self.stop.store(true, Ordering::Relaxed);
            if let Some(h) = self.handle.take() {
                let _ = h.join();
            }
        }
    }
}

/// Makes the workbench open [`test_source::TestSource`] for simulator choices.
pub fn use_test_source(wb: &mut Workbench) {
    wb.source_opener = Box::new(|choice, rig| match choice {
        SourceChoice::Simulator { seed, rate_hz } => Ok(Box::new(test_source::TestSource::start(
            rig, *seed, *rate_hz,
        ))),
        other => anyhow::bail!("tests only simulate, not {}", other.describe()),
    });
}

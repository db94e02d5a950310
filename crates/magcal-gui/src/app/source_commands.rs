//! The frame source: connecting, binding it to the open session (raw log, baseline, virtual
//! magnet), draining its frames each frame and reporting link changes.

use std::time::Instant;

use super::Workbench;
use crate::acquire::{AcquireEvent, Acquisition};
use crate::settings::SourceChoice;
use magcal_core::acquisition::source::{FrameSource, LinkState, SourceRequest};
use magcal_core::rig::Rig;

impl Workbench {
    /// Uses `source` as the frame source (tests inject their own this way).
    pub fn attach_source(&mut self, choice: SourceChoice, source: Box<dyn FrameSource>) {
        let rig = self.rig();
        let mut acq = Acquisition::new(choice, source, &rig);
        acq.history_seconds = self.state.persisted.settings.strip_chart_seconds;
        // Before the raw log starts: an idle connection logs nothing.
        acq.keep_all_raw = self.state.persisted.settings.keep_all_raw_frames;
        acq.sync_raw_log_pause();
        if acq.sensor_count() != rig.sensor_count() {
            self.state.messages.warn(format!(
                "the source delivers {} sensors, the rig has {}",
                acq.sensor_count(),
                rig.sensor_count()
            ));
        }
        // A port opens on the reader thread: "connected" waits for its first frames.
        let message = match &acq.choice {
            SourceChoice::Serial { .. } => format!("opening {}…", acq.choice.describe()),
            _ => format!("connected: {}", acq.choice.describe()),
        };
        self.state.messages.info(message);
        self.state.source = Some(acq);
        self.bind_source_to_session();
    }

    /// The open session's rig, else the built-in one.
    pub(super) fn rig(&self) -> Rig {
        self.state
            .session
            .as_ref()
            .map(|a| a.session.rig.clone())
            .unwrap_or_else(Rig::default_rig)
    }

    /// Ties the connected source to the open session: its baseline (for the live view), a raw
    /// log in the session's folder (one file per connection or session; the bytes around each
    /// capture, or every byte with the keep-all setting, so a replay reproduces the captures),
    /// and the virtual magnet at the current step.
    pub(super) fn bind_source_to_session(&mut self) {
        let Some(acq) = &mut self.state.source else {
            return;
        };
        acq.baseline_counts = self
            .state
            .session
            .as_ref()
            .and_then(|a| a.baseline_counts());
        match &self.state.session {
            // A window with the session read-only writes nothing into it.
            Some(active) if active.read_only.is_none() => {
                let dir = active
                    .session
                    .dir()
                    .join(magcal_core::session_files::RAW_DIR);
                match std::fs::create_dir_all(&dir) {
                    Ok(()) => {
                        // Milliseconds: a reconnect within the same second must not reuse
                        // the file.
                        let name = chrono::Local::now().format("frames-%Y%m%d-%H%M%S-%3f.v1");
                        let path = dir.join(name.to_string());
                        acq.request(SourceRequest::RecordRaw(Some(path.clone())));
                        self.state.messages.info(format!(
                            "recording raw frames to {} ({})",
                            path.display(),
                            if acq.keep_all_raw {
                                "all of them"
                            } else {
                                "while capturing"
                            }
                        ));
                    }
                    Err(e) => self.state.messages.warn(format!(
                        "cannot create {}: {e}; frames are not logged",
                        dir.display()
                    )),
                }
            }
            _ => acq.request(SourceRequest::RecordRaw(None)),
        }
        if let Some(step) = self.state.session.as_ref().map(|a| a.current_step) {
            self.goto_step(step);
        }
    }

    pub(super) fn connect(&mut self, choice: SourceChoice) {
        // Drop the old source first: a serial port cannot be opened twice.
        self.state.source = None;
        let rig = self.rig();
        match (self.source_opener)(&choice, &rig) {
            Ok(source) => {
                let s = &mut self.state;
                if let Some(active) = &s.session {
                    let dir = active.session.dir().to_path_buf();
                    s.persisted.remember_source(&dir, &choice);
                }
                self.attach_source(choice, source)
            }
            Err(e) => self
                .state
                .messages
                .error(format!("cannot connect to {}: {e:#}", choice.describe())),
        }
    }

    pub(super) fn disconnect(&mut self) {
        let s = &mut self.state;
        if let Some(acq) = s.source.take() {
            s.messages
                .info(format!("disconnected from {}", acq.choice.describe()));
        }
    }

    /// Serial ports on this computer; a failure is logged and gives an empty list.
    pub(super) fn refresh_ports(&mut self) {
        let s = &mut self.state;
        s.ports = match crate::sources::list_ports() {
            Ok(ports) => ports,
            Err(e) => {
                s.messages.warn(format!("{e:#}"));
                Vec::new()
            }
        };
    }

    pub(super) fn poll_source(&mut self) {
        let now = Instant::now();
        let Some(acq) = &mut self.state.source else {
            return;
        };
        let events = acq.poll(now);
        let link = acq.link_state(now);
        if acq.reported_link.as_ref() != Some(&link) {
            let previous = acq.reported_link.replace(link.clone());
            let what = acq.choice.describe();
            let m = &mut self.state.messages;
            match &link {
                LinkState::Streaming
                    if matches!(
                        previous,
                        Some(LinkState::Stalled | LinkState::Disconnected | LinkState::Error(_))
                    ) =>
                {
                    m.info(format!("{what}: frames arriving again"))
                }
                LinkState::Streaming if matches!(acq.choice, SourceChoice::Serial { .. }) => {
                    m.info(format!("connected: {what}"))
                }
                LinkState::Stalled => m.warn(format!(
                    "{what}: no frames for over a second (link stalled); captures wait until frames arrive"
                )),
                LinkState::Disconnected => m.warn(format!(
                    "{what}: disconnected; reconnecting when the device comes back"
                )),
                LinkState::Error(e) => m.error(format!("{what}: {e}")),
                LinkState::Finished => m.info(format!("{what}: the recording has ended")),
                LinkState::Streaming | LinkState::Connecting => {}
            }
        }
        for event in events {
            match event {
                AcquireEvent::CaptureDone(run) => self.capture_done(run),
                AcquireEvent::CaptureFailed(e) => {
                    let e = anyhow::Error::new(e);
                    self.state.messages.error(format!("capture failed: {e:#}"))
                }
            }
        }
    }
}

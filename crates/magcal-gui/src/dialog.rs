//! File dialogs that never block the UI thread, and a stub for tests.
//!
//! A native dialog runs on its own named thread; its answer arrives on a channel the app polls
//! each frame. The stub answers immediately with paths the test chose.

use std::collections::HashMap;
use std::path::PathBuf;

use crossbeam_channel::{Receiver, Sender};

/// What the dialog is for; decides the title, filters and what the app does with the answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DialogPurpose {
    /// A session folder to open or resume.
    OpenSession,
    /// A folder to create new sessions in.
    SessionsDir,
    /// A rig TOML for a new session.
    RigFile,
    /// A protocol TOML for a new session.
    ProtocolFile,
    /// A recording to replay.
    ReplayFile,
    /// A calibration bundle to load for tracking.
    OpenBundle,
    /// Where to save the calibration bundle.
    SaveBundle,
    /// Where to write the report (one HTML file).
    SaveReport,
}

impl DialogPurpose {
    pub fn title(self) -> &'static str {
        match self {
            DialogPurpose::OpenSession => "Open a session folder",
            DialogPurpose::SessionsDir => "Folder for new sessions",
            DialogPurpose::RigFile => "Rig file",
            DialogPurpose::ProtocolFile => "Protocol file",
            DialogPurpose::ReplayFile => "Recording to replay",
            DialogPurpose::OpenBundle => "Calibration bundle",
            DialogPurpose::SaveBundle => "Save calibration bundle",
            DialogPurpose::SaveReport => "Save the report",
        }
    }

    /// What else the operator can do when no dialog opens, beside typing the path.
    pub fn alternative(self) -> &'static str {
        match self {
            DialogPurpose::SaveBundle | DialogPurpose::SaveReport => {
                ", or use \"into the session folder\" on this screen"
            }
            DialogPurpose::OpenSession => ", or pick it from the recent sessions",
            _ => "",
        }
    }

    fn is_folder(self) -> bool {
        matches!(
            self,
            DialogPurpose::OpenSession | DialogPurpose::SessionsDir
        )
    }

    fn is_save(self) -> bool {
        matches!(self, DialogPurpose::SaveBundle | DialogPurpose::SaveReport)
    }

    fn filter(self) -> Option<(&'static str, &'static [&'static str])> {
        match self {
            DialogPurpose::RigFile | DialogPurpose::ProtocolFile => Some(("TOML", &["toml"])),
            DialogPurpose::ReplayFile => Some(("Recording", &["bin", "raw", "csv", "log"])),
            DialogPurpose::OpenBundle | DialogPurpose::SaveBundle => {
                Some(("Calibration bundle", &["toml", "json"]))
            }
            DialogPurpose::SaveReport => Some(("Report", &["html"])),
            _ => None,
        }
    }
}

/// A dialog request: purpose plus a starting folder and suggested file name.
#[derive(Debug, Clone, PartialEq)]
pub struct DialogRequest {
    pub purpose: DialogPurpose,
    pub directory: Option<PathBuf>,
    pub file_name: Option<String>,
}

/// The answer: `None` when the operator cancelled.
#[derive(Debug, Clone, PartialEq)]
pub struct DialogAnswer {
    pub purpose: DialogPurpose,
    pub path: Option<PathBuf>,
    /// No dialog could open (no desktop portal, GTK or zenity): the app asks for a typed path.
    pub could_not_open: bool,
}

impl DialogAnswer {
    /// A path the operator chose (or one the app chose for them, like a session-folder file).
    pub fn chosen(purpose: DialogPurpose, path: PathBuf) -> DialogAnswer {
        DialogAnswer {
            purpose,
            path: Some(path),
            could_not_open: false,
        }
    }
}

/// A native dialog answering "nothing" faster than this could not have been shown: no
/// operator cancels a dialog within a quarter of a second. rfd does not tell the two apart.
const NO_DIALOG_WITHIN: std::time::Duration = std::time::Duration::from_millis(250);

/// Native dialogs (rfd) or canned answers for tests.
pub enum DialogProvider {
    Native,
    /// Answers each purpose with the given path (or cancels when missing); records requests.
    Stub {
        answers: HashMap<DialogPurpose, PathBuf>,
        requests: Vec<DialogRequest>,
        /// Behave like a desktop where no dialog can open.
        unavailable: bool,
    },
}

impl DialogProvider {
    pub fn stub() -> Self {
        DialogProvider::Stub {
            answers: HashMap::new(),
            requests: Vec::new(),
            unavailable: false,
        }
    }

    /// Stub only: from now on no dialog can open, as on a desktop without a portal (tests).
    #[cfg(any(test, feature = "testing"))]
    pub fn set_unavailable(&mut self, no_dialogs: bool) {
        if let DialogProvider::Stub { unavailable, .. } = self {
            *unavailable = no_dialogs;
        }
    }

    /// Stub only: answer `purpose` with `path` from now on (tests; `testing` feature).
    #[cfg(any(test, feature = "testing"))]
    pub fn set_answer(&mut self, purpose: DialogPurpose, path: PathBuf) {
        if let DialogProvider::Stub { answers, .. } = self {
            answers.insert(purpose, path);
        }
    }

    /// Stub only: the requests made so far (tests; `testing` feature).
    #[cfg(any(test, feature = "testing"))]
    pub fn requests(&self) -> &[DialogRequest] {
        match self {
            DialogProvider::Stub { requests, .. } => requests,
            DialogProvider::Native => &[],
        }
    }
}

/// Runs dialogs and collects their answers.
pub struct Dialogs {
    pub provider: DialogProvider,
    tx: Sender<DialogAnswer>,
    rx: Receiver<DialogAnswer>,
    /// How many native dialogs are open (at most one at a time is allowed).
    open: usize,
}

impl Dialogs {
    pub fn new(provider: DialogProvider) -> Self {
        let (tx, rx) = crossbeam_channel::bounded(8);
        Self {
            provider,
            tx,
            rx,
            open: 0,
        }
    }

    pub fn is_open(&self) -> bool {
        self.open > 0
    }

    /// Starts a dialog; returns an error message if it could not be shown.
    pub fn request(
        &mut self,
        request: DialogRequest,
        repaint: impl Fn() + Send + 'static,
    ) -> anyhow::Result<()> {
        match &mut self.provider {
            DialogProvider::Stub {
                answers,
                requests,
                unavailable,
            } => {
                let path = answers.get(&request.purpose).cloned();
                let purpose = request.purpose;
                requests.push(request);
                self.tx
                    .try_send(DialogAnswer {
                        purpose,
                        path: path.filter(|_| !*unavailable),
                        could_not_open: *unavailable,
                    })
                    .map_err(|e| anyhow::anyhow!("stub dialog: {e}"))
            }
            DialogProvider::Native => {
                if self.open > 0 {
                    anyhow::bail!("a file dialog is already open");
                }
                let tx = self.tx.clone();
                let spawned = std::thread::Builder::new()
                    .name("file-dialog".into())
                    .spawn(move || {
                        let started = std::time::Instant::now();
                        let path = run_native(&request);
                        let could_not_open = path.is_none() && started.elapsed() < NO_DIALOG_WITHIN;
                        // The app may have closed meanwhile; nothing to do then.
                        let _ = tx.send(DialogAnswer {
                            purpose: request.purpose,
                            path,
                            could_not_open,
                        });
                        repaint();
                    });
                match spawned {
                    Ok(_detached) => {
                        // Detached on purpose: a native dialog cannot be cancelled from outside;
                        // its thread ends when the operator closes it.
                        self.open += 1;
                        Ok(())
                    }
                    Err(e) => Err(anyhow::Error::new(e).context("cannot start the file dialog")),
                }
            }
        }
    }

    /// Answers that arrived since the last call.
    pub fn poll(&mut self) -> Vec<DialogAnswer> {
        let answers: Vec<DialogAnswer> = self.rx.try_iter().collect();
        if matches!(self.provider, DialogProvider::Native) {
            self.open = self.open.saturating_sub(answers.len());
        }
        answers
    }
}

fn run_native(request: &DialogRequest) -> Option<PathBuf> {
    let mut dialog = rfd::FileDialog::new().set_title(request.purpose.title());
    if let Some(dir) = &request.directory {
        dialog = dialog.set_directory(dir);
    }
    if let Some(name) = &request.file_name {
        dialog = dialog.set_file_name(name.clone());
    }
    if let Some((name, extensions)) = request.purpose.filter() {
        dialog = dialog.add_filter(name, extensions);
    }
    if request.purpose.is_folder() {
        dialog.set_can_create_directories(true).pick_folder()
    } else if request.purpose.is_save() {
        dialog.set_can_create_directories(true).save_file()
    } else {
        dialog.pick_file()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stub_answers_configured_purposes_and_cancels_others() {
        let mut dialogs = Dialogs::new(DialogProvider::stub());
        dialogs.provider.set_answer(
            DialogPurpose::SaveBundle,
            PathBuf::from("/tmp/x/bundle.toml"),
        );
        let req = |purpose| DialogRequest {
            purpose,
            directory: None,
            file_name: None,
        };
        dialogs
            .request(req(DialogPurpose::SaveBundle), || {})
            .unwrap();
        dialogs
            .request(req(DialogPurpose::OpenBundle), || {})
            .unwrap();
        let answers = dialogs.poll();
        assert_eq!(answers.len(), 2);
        assert_eq!(answers[0].path, Some(PathBuf::from("/tmp/x/bundle.toml")));
        assert_eq!(answers[1].path, None);
        assert_eq!(dialogs.provider.requests().len(), 2);
        assert!(!dialogs.is_open());
    }
}

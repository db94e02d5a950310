//! Creating, opening and closing sessions.
//!
//! Opening or creating a session builds a fresh [`ActiveSession`]: its tasks, results and
//! auto-capture (off) come with it, and whatever the previous session had is dropped with it
//! (its running tasks are cancelled and detached). The session itself (the core's `Session`)
//! keeps its exclusions and its fit history on disk; opening it restores its active fit.
//!
//! The window holds the session's lock ([`magcal_core::session_lock`]) for as long as it has the
//! session open. A session someone else holds (another window) opens read-only: the frame says
//! who holds it, and what would write into the session (capturing, skips, repairs, exclusion
//! edits, choosing the active fit, fitting: a fit is kept in the session) is refused here with
//! that reason.

use std::path::{Path, PathBuf};

use super::Workbench;
use crate::command::Command;
use crate::settings::{NewSessionForm, View, folder_name_for};
use crate::state::{ActiveSession, Messages};
use magcal_core::protocol::Protocol;
use magcal_core::rig::Rig;
use magcal_core::session::{Session, SessionMeta};

impl Workbench {
    pub(super) fn create_session_from(&mut self, form: NewSessionForm) {
        let s = &mut self.state;
        s.persisted.new_session = form.clone();
        let sessions_dir = crate::settings::absolute_path(&s.persisted.settings.sessions_dir);
        match create_session(&sessions_dir, &form) {
            Ok(mut session) => {
                let dir = session.dir().to_path_buf();
                s.messages
                    .info(format!("created session {}", dir.display()));
                s.persisted.remember_session(&dir);
                s.session = None;
                let read_only = hold_session(&mut session, &mut s.messages);
                s.session = Some(ActiveSession::new(session));
                if let Some(active) = &mut s.session {
                    active.read_only = read_only;
                }
                s.tracker = None;
                // A fresh name for the next session, so Create twice does not collide (the
                // default name changes once a minute; a folder of that name may exist).
                s.persisted.new_session.name =
                    unique_session_name(&s.persisted.settings.sessions_dir);
                s.view = View::Protocol;
                self.commands.push(Command::Connect(form.source));
            }
            Err(e) => s
                .messages
                .error(format!("cannot create the session: {e:#}")),
        }
    }

    pub(super) fn open_session(&mut self, dir: PathBuf) {
        // Absolute, so the log, the recent list and the session's own paths say where it is.
        let dir = crate::settings::absolute_path(&dir);
        let s = &mut self.state;
        let mut session = match Session::open(&dir) {
            Ok(session) => session,
            Err(e) => {
                let e = anyhow::Error::new(e).context(format!("cannot open {}", dir.display()));
                s.messages.error(format!("cannot open the session: {e:#}"));
                return;
            }
        };
        for w in &session.warnings {
            // Most of the core's warnings name their file by its whole path already.
            if Path::new(w.split(": ").next().unwrap_or_default()).starts_with(&dir) {
                s.messages.warn(w.clone());
            } else {
                s.messages.warn(format!("{}: {w}", dir.display()));
            }
        }
        // The previous session (this one, when reopened) lets its lock go first.
        s.session = None;
        let read_only = hold_session(&mut session, &mut s.messages);
        let mut active = ActiveSession::new(session);
        active.read_only = read_only;
        match active.session.protocol_problem() {
            // The step count would be the short protocol's, not what was captured.
            Some(problem) => s
                .messages
                .error(format!("opened {}: {problem}", dir.display())),
            None => s.messages.info(format!(
                "opened {} ({} of {} steps captured)",
                dir.display(),
                active.captured_count(),
                active.step_count()
            )),
        }
        if let Some(problem) = active.session.exclusions_problem() {
            s.messages.error(format!(
                "{problem}; the session is not fitted until it is fixed"
            ));
        }
        s.persisted.remember_session(&dir);
        // Its exclusions came with it (`Session::exclusions`); its active fit comes back too.
        if !active.session.exclusions().is_empty() {
            s.messages.info(format!(
                "{} exclusions from {} apply to the next fit",
                active.session.exclusions().items.len(),
                dir.join(magcal_core::session::EXCLUSIONS_FILE).display()
            ));
        }
        match active.restore_active_fit() {
            Ok(Some(summary)) => {
                s.messages.info(format!("active fit: {summary}"));
                super::fit_commands::note_fit_changes(&mut active);
                // Its evaluation is recomputed in the background (the Error maps show it
                // again without a click); the window does not wait for it.
                self.commands.push(Command::Evaluate);
            }
            Ok(None) => {}
            Err(e) => s
                .messages
                .warn(format!("the session's active fit is not restored: {e:#}")),
        }
        s.session = Some(active);
        s.tracker = None;
        if s.view == View::Start {
            s.view = View::Protocol;
        }
        // Reconnect what the session last used; else a source already connected stays and
        // now logs into this session's folder.
        match s.persisted.source_for(&dir).cloned() {
            Some(choice) => self.commands.push(Command::Connect(choice)),
            None => self.bind_source_to_session(),
        }
    }

    /// Repairs the open session's torn files (the operator asked: opening never writes).
    pub(super) fn repair_session(&mut self) {
        let s = &mut self.state;
        let Some(active) = s.session.as_mut() else {
            return;
        };
        match active.session.repair() {
            Ok(backups) => {
                for b in &backups {
                    s.messages
                        .info(format!("repaired: the original is kept as {}", b.display()));
                }
                s.messages.banner = None;
            }
            Err(e) => {
                let e = anyhow::Error::new(e).context("cannot repair the session");
                s.messages.error(format!("{e:#}"));
            }
        }
    }

    /// Refuses (with the reason, in the log and banner) a command that would write into a
    /// session this window has read-only; `true` when refused.
    pub(super) fn refused_read_only(&mut self, command: &Command) -> bool {
        let s = &mut self.state;
        let read_only = s.session.as_ref().and_then(|a| a.read_only.as_deref());
        let Some(refusal) = command.refusal_in(read_only) else {
            return false;
        };
        s.messages.warn(refusal);
        true
    }

    pub(super) fn close_session(&mut self) {
        let s = &mut self.state;
        s.session = None;
        // A tracker of this session's fit goes with it.
        s.tracker = None;
        s.persisted.last_session = None;
        s.view = View::Start;
        // Frames no longer belong to a session: stop logging them into its folder.
        self.bind_source_to_session();
    }

    pub(super) fn forget_recent(&mut self, dir: &Path) {
        let p = &mut self.state.persisted;
        p.recent_sessions.retain(|d| d != dir);
        if p.last_session.as_deref() == Some(dir) {
            p.last_session = None;
        }
    }
}

/// What a window calls itself in a session's lock file.
pub const WINDOW_PROGRAM: &str = "magcal gui";

/// Takes the session's lock for this window, for as long as it has the session open. Returns
/// why the session is read-only instead (someone else holds it, or it cannot be locked), said
/// in the log too.
fn hold_session(session: &mut Session, messages: &mut Messages) -> Option<String> {
    let lock = session.take_lock(
        WINDOW_PROGRAM,
        magcal_core::session_lock::Hold::Session,
        &mut |_| {},
    );
    let e = lock.err()?;
    let why = match e.holder() {
        Some(holder) => format!("held by {}", holder.describe()),
        None => e.to_string(),
    };
    messages.warn(format!(
        "{} is open read-only in this window: {e}",
        session.dir().display()
    ));
    Some(why)
}

/// Creates `sessions_dir/<name>` from the form.
/// The default session name, with `-2`, `-3`, … added while a folder of that name exists.
pub fn unique_session_name(sessions_dir: &Path) -> String {
    let base = crate::settings::default_session_name();
    let taken = |name: &str| sessions_dir.join(folder_name_for(name)).exists();
    if !taken(&base) {
        return base;
    }
    (2..)
        .map(|k| format!("{base}-{k}"))
        .find(|name| !taken(name))
        .unwrap_or(base)
}

pub fn create_session(sessions_dir: &Path, form: &NewSessionForm) -> anyhow::Result<Session> {
    let rig_path = (!form.rig_path.trim().is_empty()).then(|| PathBuf::from(form.rig_path.trim()));
    let rig = Rig::load_or_default(rig_path.as_deref())?;
    let protocol_path =
        (!form.protocol_path.trim().is_empty()).then(|| PathBuf::from(form.protocol_path.trim()));
    let protocol = Protocol::load_or_default(protocol_path.as_deref())?;
    // The same refusal as `magcal simulate`: a protocol out of the rig's reach.
    magcal_core::reach::check_reach(&rig, &protocol, None)?;
    let dir = sessions_dir.join(folder_name_for(&form.name));
    let meta = SessionMeta {
        name: form.name.trim().to_string(),
        operator: form.operator.trim().to_string(),
        notes: form.notes.clone(),
        created: String::new(),
        source: form.source.describe(),
    };
    Ok(Session::create(&dir, meta, &rig, &protocol)?)
}

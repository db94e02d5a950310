//! Resolving a command's INPUT: a session folder or a captures CSV written by another tool.

use std::path::Path;

use anyhow::{Context, bail};

use magcal_core::captures::CaptureSet;
use magcal_core::rig::Rig;
use magcal_core::session::Session;

/// What a command works on: the rig and the captures.
pub struct Input {
    pub rig: Rig,
    pub captures: CaptureSet,
    /// Set when INPUT was a session folder.
    pub session: Option<Session>,
    /// What INPUT was, for messages.
    pub description: String,
}

/// Loads a session folder (its own rig unless `--rig` overrides it, its effective captures:
/// the latest capture of every step) or a captures CSV (with `--rig` or the built-in rig).
pub fn load(input: &Path, rig_override: Option<&Path>) -> anyhow::Result<Input> {
    if input.is_dir() {
        let session =
            Session::open(input).with_context(|| format!("opening session {}", input.display()))?;
        for w in &session.warnings {
            eprintln!("magcal: warning: {w}");
        }
        let rig = match rig_override {
            Some(p) => Rig::load_or_default(Some(p))?,
            None => session.rig.clone(),
        };
        // The session's captures are in its own rig's order: another rig must list the same
        // sensor ids in the same order.
        let session_ids = session.rig.sensor_ids();
        if rig.sensor_ids() != session_ids {
            bail!(
                "{}: rig `{}` does not list the session's sensors (ids {}) in the session's order \
                 (it lists {})",
                input.display(),
                rig.name,
                ids_text(&session_ids),
                ids_text(&rig.sensor_ids())
            );
        }
        let captures = session.effective_captures();
        check_sensor_count(&rig, &captures, input)?;
        Ok(Input {
            rig,
            captures,
            description: format!("session {}", input.display()),
            session: Some(session),
        })
    } else {
        if !input.exists() {
            bail!("{}: no such file or folder", input.display());
        }
        let captures = CaptureSet::load_csv(input)?;
        let rig = Rig::load_or_default(rig_override)?;
        // Columns `sNN_a` are sensor NN: put them in the rig's order, by id.
        let captures = captures
            .into_sensor_ids(&rig.sensor_ids(), &input.display().to_string())
            .with_context(|| format!("matching the captures' sensors to rig `{}`", rig.name))?;
        Ok(Input {
            rig,
            captures,
            description: format!("captures {}", input.display()),
            session: None,
        })
    }
}

/// The session's rule for its files ([`Session::check_fit_files`]) for a command that applies
/// the operator's exclusions unless `ignore_exclusions` (`--ignore-exclusions`): refused,
/// naming the file, while they disagree; with the flag, says on stderr what is left out.
pub fn check_session_files(session: &Session, ignore_exclusions: bool) -> anyhow::Result<()> {
    session.check_fit_files(!ignore_exclusions)?;
    if ignore_exclusions {
        if let Some(problem) = session.exclusions_problem() {
            eprintln!("magcal: --ignore-exclusions: going on without the exclusions ({problem})");
        } else if !session.exclusions().is_empty() {
            eprintln!(
                "magcal: --ignore-exclusions: the {} exclusions of {} are not applied",
                session.exclusions().items.len(),
                session
                    .dir()
                    .join(magcal_core::session::EXCLUSIONS_FILE)
                    .display()
            );
        }
    }
    Ok(())
}

/// `1, 2, 3 … (32 ids)` for long lists.
pub fn ids_text(ids: &[u32]) -> String {
    const AT_MOST: usize = 8;
    let shown: Vec<String> = ids.iter().take(AT_MOST).map(u32::to_string).collect();
    if ids.len() > AT_MOST {
        format!("{} … ({} ids)", shown.join(", "), ids.len())
    } else {
        shown.join(", ")
    }
}

fn check_sensor_count(rig: &Rig, captures: &CaptureSet, input: &Path) -> anyhow::Result<()> {
    if captures.sensor_count != rig.sensor_count() {
        bail!(
            "{}: {} sensors in the captures but rig `{}` has {} (pass the matching --rig)",
            input.display(),
            captures.sensor_count,
            rig.name,
            rig.sensor_count()
        );
    }
    Ok(())
}

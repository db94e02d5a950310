//! The names of the files and folders a session folder holds (SPEC §13), in one place: the
//! session reads and repairs them by these names, a new session refuses a folder that holds
//! any of them, and no output may be written over one of them
//! ([`crate::atomic_file::refuse_overwriting_inputs`]).

/// Name, operator, notes, creation time; its presence marks a complete session folder.
pub const SESSION_FILE: &str = "session.toml";
/// The captured rows (SPEC §10), appended one per capture.
pub const CAPTURES_FILE: &str = "captures.csv";
/// Which protocol step each row of the captures belongs to (`row,step,action,time`).
pub const JOURNAL_FILE: &str = "journal.csv";
/// The journal a repair cut short had rewritten (read instead of [`JOURNAL_FILE`]).
pub const JOURNAL_REPAIR_FILE: &str = "journal.csv.repair";
/// The session's copy of the rig.
pub const RIG_FILE: &str = "rig.toml";
/// The session's copy of the protocol.
pub const PROTOCOL_FILE: &str = "protocol.toml";
/// Sensors, channels and poses the operator left out of this session's fits.
pub const EXCLUSIONS_FILE: &str = "exclusions.toml";
/// Captures taken although the capture check said they did not match their step (SPEC §5.1).
pub const CAPTURE_CHECKS_FILE: &str = "capture_checks.csv";
/// The capture checks a repair cut short had renumbered (read instead of
/// [`CAPTURE_CHECKS_FILE`] while it waits beside rewritten captures).
pub const CAPTURE_CHECKS_REPAIR_FILE: &str = "capture_checks.csv.repair";
/// What `magcal simulate` writes beside the captures: the simulated truth and its settings.
pub const TRUTH_FILE: &str = "truth.toml";
pub const SIMULATOR_FILE: &str = "simulator.toml";
/// The folder of the session's kept fits (SPEC §13.1).
pub const FITS_DIR: &str = "fits";
/// The folder of the raw frame logs of a recording.
pub const RAW_DIR: &str = "raw";
/// The lock file (SPEC §13): a file renamed over it would leave its holder locking nothing.
pub const LOCK_FILE: &str = ".lock";

/// Every file and folder above: what a session owns.
pub const OWNED: &[&str] = &[
    SESSION_FILE,
    CAPTURES_FILE,
    JOURNAL_FILE,
    JOURNAL_REPAIR_FILE,
    RIG_FILE,
    PROTOCOL_FILE,
    EXCLUSIONS_FILE,
    CAPTURE_CHECKS_FILE,
    CAPTURE_CHECKS_REPAIR_FILE,
    TRUTH_FILE,
    SIMULATOR_FILE,
    FITS_DIR,
    RAW_DIR,
    LOCK_FILE,
];

/// Whether `name` (a file name inside a session folder) is one of the session's own.
pub fn is_owned(name: &str) -> bool {
    OWNED.contains(&name)
}

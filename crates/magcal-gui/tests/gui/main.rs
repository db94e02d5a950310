//! The workbench driven with egui_kittest, one test binary: every screen, a whole session,
//! links that go away, health, validation, one session's one truth (auto-capture, stale
//! results, the command table, the rails rule), and the snapshot images.

mod capture_check;
mod commands;
mod example_rigs;
mod fit_history;
mod freehand;
mod health;
mod health_screen;
mod link;
mod one_truth;
mod operator;
mod protocol;
mod quiet;
mod raw_log;
mod repair;
mod session;
mod session_lock;
#[path = "../shared/mod.rs"]
mod shared;
mod snapshots;
mod start;
mod support;
mod test_pass;
mod track;
mod trust;
mod validation;

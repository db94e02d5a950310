//! The workbench driven with egui_kittest, one test binary: every screen, a whole session,
//! links that go away, health, validation, and the snapshot images.

mod health;
mod health_screen;
mod link;
mod session;
mod snapshots;
mod start;
mod support;
mod test_pass;
mod validation;

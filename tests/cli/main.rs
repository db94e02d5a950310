//! The `magcal` binary end to end, one test binary: the commands on simulated sessions and
//! malformed inputs, the device/record pair through a pseudo-terminal, and `magcal health`.

mod acquisition;
mod active_fit;
mod capture_check;
mod commands;
mod disk;
mod example_rigs;
mod files;
mod freehand;
mod health;
mod magnet;
mod memory;
mod protocol;
mod real_bench;
mod report;
mod results;
mod session;
mod session_lock;
mod streams;
mod support;
mod track;
mod trust;

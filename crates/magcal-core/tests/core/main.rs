//! The core's end-to-end tests, one binary (one link) for all of them: acquisition through real
//! pseudo-terminals, simulate → fit → locate, localization, health fault injection. Nothing here
//! links the GUI.

mod acquisition_codec;
mod acquisition_fullrate;
mod acquisition_replay;
mod acquisition_serial;
mod acquisition_text;
mod calibration_microtesla;
mod calibration_simulated;
mod end_to_end;
mod firmware_header;
mod freehand;
mod fuzz_findings;
mod health_drift;
mod health_faults;
mod health_fit_poses;
mod held_out;
mod localization_common;
mod localization_evaluate;
mod localization_locate;
mod localization_same_fixes;
mod magnet_cylinder;
mod mounts_differ;
mod offsets_estimated;
mod real_bench;
mod session;
mod session_truth;
mod tracking;
mod tracking_real_bench;
mod tracking_rezero;
mod trusted_results;
mod units_words;

//! What the GUI's tests, the `gui_frame` bench and the `screenshots` example share: a fitted
//! demo session on a kittest harness (`demo.rs`) and offscreen rendering (`offscreen.rs`).
//! kittest and its wgpu renderer are dev-dependencies, so each of those targets includes this
//! module (`#[path]`) instead of the window's library carrying it.

#![allow(dead_code)]

pub mod demo;
pub mod offscreen;

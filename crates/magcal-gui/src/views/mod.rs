//! One file per screen. Each `show` reads the state, keeps its own widget state, and pushes
//! commands.

pub mod capture_check;
pub mod convergence;
pub mod coverage;
pub mod cramer_rao;
pub mod error_maps;
pub mod export;
pub mod fit;
pub mod freehand_fit;
pub mod health;
pub mod health_screen;
pub mod help;
pub mod live;
pub mod protocol;
pub mod start;
pub mod track;
pub mod validation;

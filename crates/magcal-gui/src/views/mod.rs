//! One file per screen. Each screen's `show` takes the one [`ScreenContext`]: it reads the
//! state, keeps its own widget state, and pushes commands (the table's buttons push theirs,
//! [`crate::ui_command::UiCommand::button`]).

pub mod capture_check;
pub mod convergence;
pub mod coverage;
pub mod cramer_rao;
pub mod error_maps;
pub mod export;
pub mod fit;
pub mod fit_history;
pub mod freehand_fit;
pub mod health;
pub mod health_screen;
pub mod help;
pub mod live;
pub mod protocol;
pub mod start;
pub mod track;
pub mod validation;

use egui::Ui;

use crate::command::Commands;
use crate::settings::View;
use crate::state::AppState;

/// Per-view ephemeral widget state (selections…), never persisted.
#[derive(Default)]
pub struct ViewStates {
    pub live: live::LiveViewState,
    pub fit: fit::FitViewState,
    pub error_maps: error_maps::ErrorMapsViewState,
    pub health: health::HealthViewState,
    /// The text of the typed-path prompt (when no file dialog could open).
    pub typed_path: String,
}

/// What every screen is given: the state to read, its own widget state, and the queue to push
/// commands into.
pub struct ScreenContext<'a> {
    pub state: &'a AppState,
    pub views: &'a mut ViewStates,
    pub commands: &'a mut Commands,
}

/// Draws `view`'s screen.
pub fn show(view: View, ui: &mut Ui, cx: &mut ScreenContext<'_>) {
    match view {
        View::Start => start::show(ui, cx),
        View::Protocol => protocol::show(ui, cx),
        View::Live => live::show(ui, cx),
        View::Fit => fit::show(ui, cx),
        View::ErrorMaps => error_maps::show(ui, cx),
        View::Track => track::show(ui, cx),
        View::Export => export::show(ui, cx),
        View::Health => health_screen::show(ui, cx),
    }
}

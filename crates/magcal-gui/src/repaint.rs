//! When the window draws its next frame: the one repaint policy. The window redraws when
//! something visible changed, not at the frame rate of the link: each screen shows some
//! things live ([`Live`]), and each of those has its own pace. Input (pointer, keys) still
//! draws a frame at once (egui does that); worker threads wake the UI at most at the current
//! screen's pace ([`WakePace`]), so a tracker or a fit on another screen does not make the
//! window draw at their rate.
//!
//! Frames are drained from the source on every frame drawn (in `Workbench::logic`), so at
//! the slowest pace with a source (4 Hz) a 100 frames/s link leaves about 25 frames waiting,
//! far below the source channel's capacity (`FRAME_CHANNEL_CAPACITY`, 1024).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crate::state::AppState;

use crate::settings::View;

/// Indicators that move while the operator watches them (a capture's progress, a task's
/// progress): at most 10 frames/s.
pub const INDICATOR_INTERVAL: Duration = Duration::from_millis(100);

/// The link's state and rate and the stability dot, with nothing else moving: 4 frames/s.
/// Every frame is a full repaint, on a software renderer about 25–30 ms of CPU under load
/// (measured with tools/window-cpu.sh: 32 % of a core at 10 frames/s on the Protocol
/// screen), so a screen that only shows the link's state draws less often; auto-capture
/// still sees every frame (they are drained at each repaint) and reacts within 250 ms.
pub const STATUS_INTERVAL: Duration = Duration::from_millis(250);

/// Live plots (strip charts, the tracked magnet): at most 30 frames/s.
pub const PLOT_INTERVAL: Duration = Duration::from_millis(33);

/// The short settling time of a capture (frames that arrive while the magnet settles are
/// drained and dropped promptly, so the capture starts on frames that came after the move):
/// 60 frames/s.
pub const FAST_INTERVAL: Duration = Duration::from_millis(16);

/// A fit's live curves on the Fit screen: 36 frames/s at most (the pace is asked at the start
/// of each frame, so a frame shorter than it keeps it), above the 30 the curves need. Not 60:
/// on a software renderer (llvmpipe, on two cores) a window drawing at 60 kept its threads
/// runnable and took the CPU the fit needed, whose own thread the operator waits for.
pub const FIT_INTERVAL: Duration = Duration::from_millis(28);

/// What the window shows that changes by itself, from the fastest to nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Live {
    /// A capture settling after the magnet moved.
    Fast,
    /// A fit's curves on the Fit screen.
    Fit,
    /// Live plots on a screen that draws them.
    Plots,
    /// Indicators that move: a capture's progress, a task's progress.
    Indicators,
    /// Only the link's state and rate and the stability dot.
    Status,
    /// Nothing changes unless the operator does something or a worker finishes.
    Nothing,
}

impl Live {
    /// The longest wait before the next frame; `None`: no frame until something happens.
    pub fn interval(self) -> Option<Duration> {
        match self {
            Live::Fast => Some(FAST_INTERVAL),
            Live::Fit => Some(FIT_INTERVAL),
            Live::Plots => Some(PLOT_INTERVAL),
            Live::Indicators => Some(INDICATOR_INTERVAL),
            Live::Status => Some(STATUS_INTERVAL),
            Live::Nothing => None,
        }
    }
}

/// What the current screen shows live now.
pub fn live(state: &AppState, now: Instant) -> Live {
    let tasks = state.tasks();
    let fitting = tasks.is_some_and(|t| t.fit.is_some());
    let settling = state
        .source
        .as_ref()
        .and_then(|a| a.run.as_ref())
        .is_some_and(|run| run.is_settling(now));
    if settling {
        return Live::Fast;
    }
    if fitting && state.view == View::Fit {
        return Live::Fit;
    }
    let plots = match state.view {
        View::Live => state.source.is_some(),
        View::Track => state.source.is_some() || state.tracker.is_some(),
        _ => false,
    };
    if plots {
        return Live::Plots;
    }
    let busy = tasks.is_some_and(|t| t.is_busy());
    let capturing = state.source.as_ref().is_some_and(|a| a.run.is_some())
        || state.session.as_ref().is_some_and(|a| a.freehand.is_busy());
    if capturing || busy {
        return Live::Indicators;
    }
    if state.source.is_some() || state.tracker.is_some() {
        return Live::Status;
    }
    Live::Nothing
}

/// The pace at which worker threads may wake the UI, shared with them: the current screen's
/// interval, and [`INDICATOR_INTERVAL`] when it shows nothing live (a finished task still
/// gets its frame, a tenth of a second later at most).
#[derive(Clone, Debug)]
pub struct WakePace(Arc<AtomicU64>);

impl Default for WakePace {
    fn default() -> Self {
        Self(Arc::new(AtomicU64::new(millis(INDICATOR_INTERVAL))))
    }
}

fn millis(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}

impl WakePace {
    /// Sets the pace from what the screen shows now (called once per frame).
    pub fn set(&self, live: Live) {
        let interval = live.interval().unwrap_or(INDICATOR_INTERVAL);
        self.0.store(millis(interval), Ordering::Relaxed);
    }

    pub fn interval(&self) -> Duration {
        Duration::from_millis(self.0.load(Ordering::Relaxed))
    }
}

/// A small busy indicator (a turning arc) that redraws at [`INDICATOR_INTERVAL`]; egui's
/// spinner asks for a frame every frame, which keeps the window drawing at full rate.
pub fn busy_indicator(ui: &mut egui::Ui) {
    let size = ui.spacing().interact_size.y;
    let (rect, _) = ui.allocate_exact_size(egui::vec2(size, size), egui::Sense::hover());
    if ui.is_rect_visible(rect) {
        let t = ui.input(|i| i.time);
        // One turn every 1.2 s in steps of the indicator pace.
        let start = (t / 1.2).fract() * std::f64::consts::TAU;
        let radius = rect.height() * 0.35;
        let points: Vec<egui::Pos2> = (0..=16)
            .map(|k| {
                let a = start + f64::from(k) / 16.0 * 4.5;
                rect.center() + radius * egui::vec2(a.cos() as f32, a.sin() as f32)
            })
            .collect();
        let stroke = egui::Stroke::new(2.0, ui.visuals().strong_text_color());
        ui.painter().add(egui::Shape::line(points, stroke));
        ui.ctx().request_repaint_after(INDICATOR_INTERVAL);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paces_are_ordered_and_nothing_has_none() {
        assert!(Live::Fast.interval() < Live::Fit.interval());
        assert!(Live::Fit.interval() < Live::Plots.interval());
        // A fit's curves: above 30 frames/s, well below 60 (the fit needs the CPU).
        assert!(
            FIT_INTERVAL < Duration::from_millis(33) && FIT_INTERVAL > Duration::from_millis(20)
        );
        assert!(Live::Plots.interval() < Live::Indicators.interval());
        assert!(Live::Indicators.interval() < Live::Status.interval());
        assert_eq!(Live::Nothing.interval(), None);
        let pace = WakePace::default();
        pace.set(Live::Nothing);
        assert_eq!(pace.interval(), INDICATOR_INTERVAL);
        pace.set(Live::Plots);
        assert_eq!(pace.clone().interval(), PLOT_INTERVAL);
    }

    #[test]
    fn an_idle_window_shows_nothing_live() {
        let state = AppState::default();
        assert_eq!(live(&state, Instant::now()), Live::Nothing);
    }
}

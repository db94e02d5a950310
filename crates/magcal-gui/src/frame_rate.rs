//! How fast the UI draws: the frame rate over the last second, and its summary over a fit
//! (the fit's log line says how the window kept up while the fit ran).

use std::collections::VecDeque;

/// The UI's own frame rate: the times of the frames drawn in the last second.
#[derive(Debug, Default)]
pub struct FrameRate {
    times_s: VecDeque<f64>,
}

impl FrameRate {
    /// Records a frame drawn at `now_s` (egui's input time, seconds).
    pub fn record(&mut self, now_s: f64) {
        self.times_s.push_back(now_s);
        while self.times_s.front().is_some_and(|&t| t < now_s - 1.0) {
            self.times_s.pop_front();
        }
    }

    /// Frames per second over the last second; `None` until two frames are known.
    pub fn per_second(&self) -> Option<f64> {
        let (first, last) = (self.times_s.front()?, self.times_s.back()?);
        (last > first).then(|| (self.times_s.len() - 1) as f64 / (last - first))
    }
}

/// How fast the UI drew while a fit ran: frames counted over the fit, and the slowest
/// one-second window once a full second has passed.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct FitFrameStats {
    first_s: Option<f64>,
    last_s: f64,
    frames: u64,
    slowest_per_second: Option<f64>,
}

impl FitFrameStats {
    /// Records a frame drawn at `now_s` with the UI's current `rate` over the last second.
    pub fn record(&mut self, now_s: f64, rate: &FrameRate) {
        let first = *self.first_s.get_or_insert(now_s);
        self.last_s = now_s;
        self.frames += 1;
        // Only windows that lie wholly inside the fit count.
        if now_s - first >= 1.0
            && let Some(fps) = rate.per_second()
        {
            self.slowest_per_second = Some(self.slowest_per_second.map_or(fps, |s| s.min(fps)));
        }
    }

    /// Mean frames per second over the fit; `None` until two frames are known.
    pub fn mean_per_second(&self) -> Option<f64> {
        let span = self.last_s - self.first_s?;
        (span > 0.0 && self.frames > 1).then(|| (self.frames - 1) as f64 / span)
    }

    pub fn slowest_per_second(&self) -> Option<f64> {
        self.slowest_per_second
    }

    /// " — the UI drew 41 frames/s (slowest second 36)", or nothing for a fit too short to say.
    pub fn describe(&self) -> String {
        match (self.mean_per_second(), self.slowest_per_second) {
            (Some(mean), Some(slowest)) => {
                format!(" — the UI drew {mean:.0} frames/s (slowest second {slowest:.0})")
            }
            (Some(mean), None) => format!(" — the UI drew {mean:.0} frames/s"),
            _ => String::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_frame_stats_give_the_mean_and_the_slowest_full_second() {
        let mut rate = FrameRate::default();
        let mut stats = FitFrameStats::default();
        assert_eq!(stats.describe(), "");
        // 2 s at 50 frames/s, then 1 s at 20 frames/s.
        let mut times: Vec<f64> = (0..100).map(|i| f64::from(i) * 0.02).collect();
        times.extend((0..=20).map(|i| 2.0 + f64::from(i) * 0.05));
        for &t in &times {
            rate.record(t);
            stats.record(t, &rate);
        }
        let mean = stats.mean_per_second().unwrap();
        assert!((mean - 120.0 / 3.0).abs() < 1e-9, "{mean}");
        let slowest = stats.slowest_per_second().unwrap();
        assert!((slowest - 20.0).abs() < 1e-9, "{slowest}");
        assert_eq!(
            stats.describe(),
            " — the UI drew 40 frames/s (slowest second 20)"
        );
    }

    #[test]
    fn frame_rate_counts_the_last_second() {
        let mut rate = FrameRate::default();
        assert_eq!(rate.per_second(), None);
        for i in 0..=120 {
            rate.record(i as f64 / 60.0);
        }
        // Frames older than a second are forgotten: 60 intervals in the last second.
        assert!((rate.per_second().unwrap() - 60.0).abs() < 1e-9);
        rate.record(2.0 + 1.0 / 30.0);
        rate.record(2.0 + 2.0 / 30.0);
        assert!(rate.per_second().unwrap() < 60.0);
    }
}

//! The freehand step (SPEC §5.2): its controls (record, stop, kept and blurred counts) and the
//! coverage as it goes: the working volume's cells shaded by visits in three projections, the
//! magnet's directions on two hemispheres, and the core's quality figure with whether it is
//! enough. Every figure is the core's [`magcal_core::freehand::Coverage`]'s; the view only
//! draws them.

use egui::{Color32, Pos2, Rect, RichText, Sense, Stroke, Ui, Vec2};
use nalgebra::Vector3;

use crate::command::Commands;
use crate::freehand::CoverageSnapshot;
use crate::state::{ActiveSession, AppState};
use crate::ui_command::UiCommand;
use crate::widgets::colors;
use magcal_core::freehand::ENOUGH_QUALITY;
use magcal_core::protocol::Step;
use magcal_core::session::StepState;
use magcal_core::volume::WorkingVolume;

/// Side of one projection's square (points).
const PANEL_SIZE: f32 = 170.0;

/// The current step's panel when the step is a freehand one.
pub fn freehand_step(
    ui: &mut Ui,
    active: &ActiveSession,
    state: &AppState,
    step: &Step,
    commands: &mut Commands,
) {
    let fh = &active.freehand;
    ui.label(
        RichText::new("Freehand: move the magnet slowly through the volume")
            .size(26.0)
            .strong(),
    );
    ui.label(RichText::new(&step.label).color(colors::MUTED));
    ui.label(
        "Turn it as you go, so that every direction is visited; frames that blur (the magnet \
         moved too fast) are rejected.",
    );
    ui.add_space(6.0);
    let filed = crate::freehand::filed_count(&active.session);
    // Start, stop and the step keys are the command table's (Space records, Esc stops), so
    // the keys, the buttons and their tooltips say the same. Stop is always there (off when
    // idle) so nothing moves under the pointer when the recording starts.
    ui.horizontal(|ui| {
        UiCommand::Capture
            .styled()
            .text_size(18.0)
            .strong()
            .min_size(egui::vec2(180.0, 36.0))
            .show(ui, state, commands);
        UiCommand::CancelOrDismiss
            .styled()
            .min_size(egui::vec2(80.0, 36.0))
            .show(ui, state, commands);
        ui.add_space(12.0);
        UiCommand::PreviousStep.button(ui, state, commands);
        UiCommand::SkipStep.button(ui, state, commands);
    });
    ui.horizontal(|ui| match &fh.recording {
        Some(rec) => {
            ui.add(
                egui::ProgressBar::new((rec.elapsed_s() / rec.duration_s.max(1e-9)) as f32)
                    .desired_width(240.0)
                    .text(format!("{:.0} of {:.0} s", rec.elapsed_s(), rec.duration_s)),
            );
            let stats = rec.stats();
            ui.label(
                RichText::new(format!(
                    "kept {}   rejected (blurred) {}   of {} frames",
                    stats.kept, stats.blurred, stats.frames
                ))
                .strong(),
            );
            if let Some(c) = rec.last_change_noise {
                ui.label(
                    RichText::new(format!("last blur: change {c:.1} × noise")).color(colors::WARN),
                );
            }
        }
        None => {
            let done = matches!(
                active.step_states.get(active.current_step),
                Some(StepState::Captured { .. })
            );
            ui.label(format!(
                "{filed} freehand captures filed{}",
                if done { "" } else { " so far" }
            ));
        }
    });
    ui.add_space(8.0);
    match (&fh.coverage, &fh.coverage_unavailable) {
        (Some(worker), _) => {
            // What is not counted yet first, then the figures, which scroll in a small window
            // (the steps and buttons above stay put).
            // Always one line, so the figures below do not jump while captures are located.
            let pending = worker.pending();
            let line = if pending > 0 {
                format!("still locating {pending} of the kept captures")
            } else {
                "every kept capture counted".to_string()
            };
            ui.label(RichText::new(line).color(colors::MUTED));
            if worker.dropped > 0 {
                ui.label(
                    RichText::new(format!(
                        "{} kept captures are filed but not counted here (the locator fell behind)",
                        worker.dropped
                    ))
                    .color(colors::WARN),
                );
            }
            match &worker.latest {
                Some(snapshot) => {
                    egui::ScrollArea::vertical()
                        .id_salt("freehand-coverage")
                        .auto_shrink([false, true])
                        .show(ui, |ui| coverage_view(ui, snapshot));
                }
                None => {
                    ui.label("locating the kept captures…");
                }
            }
        }
        (None, Some(why)) => {
            ui.label(RichText::new(format!("Coverage: {why}")).color(colors::MUTED));
        }
        (None, None) => {}
    }
}

/// The quality line, the volume's three projections and the direction hemispheres.
pub fn coverage_view(ui: &mut Ui, snapshot: &CoverageSnapshot) {
    let c = &snapshot.coverage;
    let enough = c.is_enough();
    ui.horizontal(|ui| {
        ui.label(
            RichText::new(format!("Coverage quality {:.2}", c.quality()))
                .size(20.0)
                .strong(),
        );
        let (text, color) = if enough {
            ("enough to calibrate", colors::OK)
        } else {
            ("keep moving the magnet", colors::WARN)
        };
        crate::widgets::status_chip(ui, color, text);
    });
    ui.label(format!(
        "volume {:.0} % of cells, directions {:.0} % of bins (enough at {:.0} % of both); {} \
         kept captures located, {} not, {} outside the volume",
        c.volume_fraction() * 100.0,
        c.direction_fraction() * 100.0,
        ENOUGH_QUALITY * 100.0,
        snapshot.located,
        snapshot.not_located,
        c.outside()
    ));
    ui.add(
        egui::ProgressBar::new(c.quality() as f32)
            .desired_width(PANEL_SIZE * 3.0 + 16.0)
            .fill(if enough { colors::OK } else { colors::ACCENT }),
    );
    ui.add_space(4.0);
    let frame = VolumeFrame::of(&snapshot.volume);
    let cells: Vec<(Vector3<f64>, u32)> = c
        .cell_visits()
        .into_iter()
        .map(|(p, v)| (frame.local(&p), v))
        .collect();
    let max_cell = cells.iter().map(|(_, v)| *v).max().unwrap_or(0);
    ui.label(RichText::new("Volume: visits per cell (summed along the hidden axis)").strong());
    // The cells are cut along the volume's own axes (SPEC §5.2), which need not be the
    // world's: each projection looks along one of them and names the world direction of each.
    let panels = frame.panels();
    ui.horizontal(|ui| {
        for panel in &panels {
            ui.vertical(|ui| {
                // As wide as the panel: a long direction wraps instead of pushing the next.
                ui.set_width(PANEL_SIZE);
                ui.add(egui::Label::new(RichText::new(&panel.title).color(colors::MUTED)).wrap());
                ui.add(egui::Label::new(RichText::new(&panel.axes).color(colors::MUTED)).wrap());
                projection(ui, &cells, panel.right, panel.up, max_cell);
            });
        }
    });
    ui.add_space(4.0);
    let dirs: Vec<(Vector3<f64>, u32)> = c
        .direction_visits()
        .into_iter()
        .map(|(d, v)| (frame.local_direction(&d), v))
        .collect();
    ui.label(RichText::new("Directions of the magnet: visits per bin").strong());
    ui.horizontal(|ui| {
        for (title, along) in frame.hemisphere_titles().into_iter().zip([true, false]) {
            ui.vertical(|ui| {
                ui.set_width(PANEL_SIZE);
                ui.add(egui::Label::new(RichText::new(title).color(colors::MUTED)).wrap());
                hemisphere(ui, &dirs, along, &panels[0]);
            });
        }
    });
}

/// A volume axis drawn along a screen direction: its index (0 x, 1 y, 2 z) and sign.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScreenAxis {
    pub index: usize,
    /// +1 or −1.
    pub sign: f64,
}

impl ScreenAxis {
    const fn plus(index: usize) -> Self {
        Self { index, sign: 1.0 }
    }

    fn flipped(self) -> Self {
        Self {
            index: self.index,
            sign: -self.sign,
        }
    }

    /// The coordinate of a point (volume coordinates) along this screen direction.
    pub fn of(self, p: &Vector3<f64>) -> f64 {
        self.sign * p[self.index]
    }
}

/// One projection of the volume's cells: looking along one of its axes, with `right` and `up`
/// the (signed) volume axes drawn to the right and up.
#[derive(Debug, Clone, PartialEq)]
pub struct CoveragePanel {
    /// "along the volume's z = +y (up)".
    pub title: String,
    /// "→ x = +x" and "↑ y = −z" on two lines.
    pub axes: String,
    pub right: ScreenAxis,
    pub up: ScreenAxis,
}

/// Within this (length of the difference of unit vectors, ≈ 0.06°) a volume axis is named by
/// the world axis it lies on; further off, by its components.
const AXIS_NAME_TOLERANCE: f64 = 1e-3;

/// A drawn axis whose world up component (SPEC §2: y) is below this is horizontal: the view
/// keeps the volume's own order rather than turning for it.
const VERTICAL_COMPONENT: f64 = 1e-3;

/// The working volume's own frame, in which the coverage's cells lie on a grid.
#[derive(Debug, Clone, Copy)]
pub struct VolumeFrame {
    centre_m: Vector3<f64>,
    world_from_volume: nalgebra::Matrix3<f64>,
}

impl VolumeFrame {
    pub fn of(volume: &WorkingVolume) -> Self {
        Self {
            centre_m: volume.centre_m,
            world_from_volume: volume.world_from_volume,
        }
    }

    /// A world point in the volume's coordinates (m).
    pub fn local(&self, point_m: &Vector3<f64>) -> Vector3<f64> {
        self.world_from_volume.transpose() * (point_m - self.centre_m)
    }

    pub fn local_direction(&self, d: &Vector3<f64>) -> Vector3<f64> {
        self.world_from_volume.transpose() * d
    }

    fn world_of(&self, a: ScreenAxis) -> Vector3<f64> {
        self.world_from_volume.column(a.index) * a.sign
    }

    /// "x = +x", "−y = (0.87, 0.00, −0.50)": a signed volume axis and its world direction.
    fn axis(&self, a: ScreenAxis) -> String {
        let name = ["x", "y", "z"][a.index];
        let sign = if a.sign < 0.0 { "−" } else { "" };
        let world = crate::geometry::world_direction_name(&self.world_of(a), AXIS_NAME_TOLERANCE);
        format!("{sign}{name} = {world}")
    }

    /// The view looking along `hidden` with `right` and `up` turned (a quarter or half turn,
    /// never mirrored) so that the more upright of the two points up on the screen, as the
    /// operator sees the rig; a view looking down keeps the volume's order.
    fn upright(&self, right: ScreenAxis, up: ScreenAxis) -> (ScreenAxis, ScreenAxis) {
        let height = |a: ScreenAxis| self.world_of(a).y;
        let (right, up) = if height(right).abs() > height(up).abs() + VERTICAL_COMPONENT {
            // A quarter turn: (r, u) → (−u, r) keeps the side the view is seen from.
            (up.flipped(), right)
        } else {
            (right, up)
        };
        if height(up) < -VERTICAL_COMPONENT {
            (right.flipped(), up.flipped())
        } else {
            (right, up)
        }
    }

    /// Face-on first (along z: a ring's axis, a slab's normal, SPEC §7.1), then along y
    /// and along x; each turned so that what is up in the world is up on the screen.
    pub fn panels(&self) -> [CoveragePanel; 3] {
        let panel = |hidden: usize, right: usize, up: usize| {
            let (right, up) = self.upright(ScreenAxis::plus(right), ScreenAxis::plus(up));
            CoveragePanel {
                title: format!("along the volume's {}", self.axis(ScreenAxis::plus(hidden))),
                axes: format!("→ {}\n↑ {}", self.axis(right), self.axis(up)),
                right,
                up,
            }
        };
        [panel(2, 0, 1), panel(1, 0, 2), panel(0, 1, 2)]
    }

    /// The two hemispheres of directions: along the volume's +z and against it.
    pub fn hemisphere_titles(&self) -> [String; 2] {
        let z = self.world_from_volume.column(2).into_owned();
        let name = |d: Vector3<f64>| crate::geometry::world_direction_name(&d, AXIS_NAME_TOLERANCE);
        [
            format!("pointing along the volume's +z = {}", name(z)),
            format!("pointing along its −z = {}", name(-z)),
        ]
    }
}

/// Cells sharing a projected centre (to 0.1 mm) are one column: (right, up, summed visits)
/// for cells in the volume's coordinates drawn with `right` and `up`.
pub fn columns(
    cells: &[(Vector3<f64>, u32)],
    right: ScreenAxis,
    up: ScreenAxis,
) -> Vec<(f64, f64, u32)> {
    let key = |v: f64| (v * 1e4).round() as i64;
    let mut columns: std::collections::BTreeMap<(i64, i64), (f64, f64, u32)> = Default::default();
    for (p, v) in cells {
        let (x, y) = (right.of(p), up.of(p));
        let e = columns.entry((key(x), key(y))).or_insert((x, y, 0));
        e.2 += v;
    }
    columns.into_values().collect()
}

/// Faint for no visit, deeper green the more visits (relative to the most visited).
fn shade(visits: u32, max: u32) -> Color32 {
    if visits == 0 {
        return Color32::from_gray(70).gamma_multiply(0.35);
    }
    let t = (f64::from(visits) / f64::from(max.max(1))).sqrt() as f32;
    colors::OK.gamma_multiply(0.25 + 0.75 * t)
}

/// The cells (volume coordinates) projected on signed volume axes `a` (right) and `b` (up),
/// visits summed along the third.
fn projection(
    ui: &mut Ui,
    cells: &[(Vector3<f64>, u32)],
    a: ScreenAxis,
    b: ScreenAxis,
    max_cell: u32,
) {
    let (rect, _) = ui.allocate_exact_size(Vec2::splat(PANEL_SIZE), Sense::hover());
    let painter = ui.painter_at(rect);
    painter.rect_stroke(
        rect,
        2.0,
        Stroke::new(1.0, colors::MUTED),
        egui::StrokeKind::Inside,
    );
    let columns = columns(cells, a, b);
    if columns.is_empty() {
        return;
    }
    let spacing = |values: Vec<f64>| {
        let mut v = values;
        v.sort_by(f64::total_cmp);
        v.dedup_by(|x, y| (*x - *y).abs() < 1e-4);
        let step = v
            .windows(2)
            .map(|w| w[1] - w[0])
            .fold(f64::INFINITY, f64::min);
        let lo = v.first().copied().unwrap_or(0.0);
        let hi = v.last().copied().unwrap_or(0.0);
        let step = if step.is_finite() { step } else { 1.0 };
        (lo - step / 2.0, hi + step / 2.0, step)
    };
    let (a_lo, a_hi, a_step) = spacing(columns.iter().map(|c| c.0).collect());
    let (b_lo, b_hi, b_step) = spacing(columns.iter().map(|c| c.1).collect());
    let scale = (f64::from(PANEL_SIZE) - 12.0) / (a_hi - a_lo).max(b_hi - b_lo).max(1e-9);
    let centre = rect.center();
    let to_screen = |x: f64, y: f64| {
        Pos2::new(
            centre.x + ((x - (a_lo + a_hi) / 2.0) * scale) as f32,
            centre.y - ((y - (b_lo + b_hi) / 2.0) * scale) as f32,
        )
    };
    let max_column = columns.iter().map(|c| c.2).max().unwrap_or(max_cell);
    for (x, y, visits) in &columns {
        let half = Vec2::new(
            (a_step * scale / 2.0) as f32 - 1.0,
            (b_step * scale / 2.0) as f32 - 1.0,
        );
        let r = Rect::from_center_size(to_screen(*x, *y), half * 2.0);
        painter.rect_filled(r, 1.0, shade(*visits, max_column));
    }
}

/// The direction bins (volume coordinates) of one hemisphere in an equal-area azimuthal map
/// (Lambert): the volume's z in the middle, its xy plane on the rim, turned as the face-on
/// projection is; `along`: the +z half.
fn hemisphere(ui: &mut Ui, dirs: &[(Vector3<f64>, u32)], along: bool, face_on: &CoveragePanel) {
    let (rect, _) = ui.allocate_exact_size(Vec2::splat(PANEL_SIZE), Sense::hover());
    let painter = ui.painter_at(rect);
    // Bins of equal area, n on two discs: a dot of radius R √(2/n) would fill its share;
    // 0.6 of that leaves the bins apart.
    let n = dirs.len().max(1) as f32;
    let dot = (0.6 * (PANEL_SIZE / 2.0) * (2.0 / n).sqrt()).clamp(3.0, 18.0);
    let radius = PANEL_SIZE / 2.0 - dot - 2.0;
    let centre = rect.center();
    painter.circle_stroke(centre, radius, Stroke::new(1.0, colors::MUTED));
    let max = dirs.iter().map(|(_, v)| *v).max().unwrap_or(0);
    for (d, v) in dirs {
        let height = if along { d.z } else { -d.z };
        if height < 0.0 {
            continue;
        }
        let r = (1.0 - height).max(0.0).sqrt() as f32 * radius;
        let angle = face_on.up.of(d).atan2(face_on.right.of(d)) as f32;
        let p = centre + Vec2::new(angle.cos(), -angle.sin()) * r;
        painter.circle_filled(p, dot, shade(*v, max));
        painter.circle_stroke(p, dot, Stroke::new(0.5, colors::MUTED));
    }
}

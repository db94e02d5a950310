//! The error colours: green (good) through yellow to red (bad). One ramp for the workbench's
//! error maps and Cramér–Rao map and for the report's figures, so a colour reads the same in
//! the window and on paper.

/// Good: the ramp's start (the workbench's "ok" colour), sRGB.
pub const OK_RGB: [u8; 3] = [0x3c, 0xb3, 0x71];
/// Half-way: the ramp's middle (the workbench's "warn" colour), sRGB.
pub const WARN_RGB: [u8; 3] = [0xe6, 0xa2, 0x17];
/// Bad: the ramp's end (the workbench's "fail" colour), sRGB.
pub const FAIL_RGB: [u8; 3] = [0xd9, 0x48, 0x3b];

/// The colour at `t` (0 … 1, clamped; not finite is 0): OK at 0, WARN at 0.5, FAIL at 1,
/// straight lines in sRGB between them, each channel rounded.
pub fn ramp_rgb(t: f64) -> [u8; 3] {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (a, b, u) = if t < 0.5 {
        (OK_RGB, WARN_RGB, t * 2.0)
    } else {
        (WARN_RGB, FAIL_RGB, (t - 0.5) * 2.0)
    };
    std::array::from_fn(|i| {
        let (a, b) = (f64::from(a[i]), f64::from(b[i]));
        (a + (b - a) * u).round() as u8
    })
}

/// [`ramp_rgb`] as `#rrggbb`.
pub fn ramp_hex(t: f64) -> String {
    let [r, g, b] = ramp_rgb(t);
    format!("#{r:02x}{g:02x}{b:02x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ramp_runs_through_its_three_colours() {
        assert_eq!(ramp_rgb(0.0), OK_RGB);
        assert_eq!(ramp_rgb(0.5), WARN_RGB);
        assert_eq!(ramp_rgb(1.0), FAIL_RGB);
        assert_eq!(ramp_rgb(-3.0), OK_RGB);
        assert_eq!(ramp_rgb(7.0), FAIL_RGB);
        assert_eq!(ramp_rgb(f64::NAN), OK_RGB);
        // A quarter of the way: half-way between OK and WARN, rounded (60+230)/2, (179+162)/2…
        assert_eq!(ramp_rgb(0.25), [145, 171, 68]);
        assert_eq!(ramp_hex(1.0), "#d9483b");
    }
}

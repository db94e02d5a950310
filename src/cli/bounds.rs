//! Value parsers for numeric arguments, used through clap's `value_parser = …` so that an
//! out-of-range value is refused while the command line is parsed, with a message that names
//! the limit (instead of a panic deep inside, e.g. in `Duration::from_secs_f64(1e300)`).
//!
//! Integers use clap's own ranges, e.g. `value_parser = clap::value_parser!(u32).range(1..)`;
//! the limits shared by several commands are constants here.

/// The longest duration any command accepts: one week.
pub const MAX_SECONDS: f64 = 7.0 * 24.0 * 3600.0;
/// Frame rates a virtual device accepts (the 921600-baud link carries about 447 frames/s).
pub const MIN_RATE_HZ: f64 = 0.1;
pub const MAX_RATE_HZ: f64 = 10_000.0;
/// Serial baud rates: from a teletype's 50 to 12 Mbaud (fast USB bridges).
pub const MIN_BAUD: i64 = 50;
pub const MAX_BAUD: i64 = 12_000_000;
/// Frames a command may be asked to record or send: a week at the link's fastest, and more.
pub const MAX_FRAMES: u64 = 1_000_000_000;

fn number(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a number"))?;
    if !v.is_finite() {
        return Err(format!("`{s}` is not a finite number"));
    }
    Ok(v)
}

/// A duration in seconds: finite, above 0, at most one week (604800 s).
pub fn seconds(s: &str) -> Result<f64, String> {
    let v = number(s)?;
    if !(v > 0.0 && v <= MAX_SECONDS) {
        return Err(format!(
            "out of range: must be above 0 and at most {MAX_SECONDS} s (one week)"
        ));
    }
    Ok(v)
}

/// A frame rate in Hz: 0.1 … 10000.
pub fn rate_hz(s: &str) -> Result<f64, String> {
    let v = number(s)?;
    if !(MIN_RATE_HZ..=MAX_RATE_HZ).contains(&v) {
        return Err(format!(
            "out of range: must be {MIN_RATE_HZ} … {MAX_RATE_HZ} Hz"
        ));
    }
    Ok(v)
}

/// A probability: 0 … 1.
pub fn probability(s: &str) -> Result<f64, String> {
    let v = number(s)?;
    if !(0.0..=1.0).contains(&v) {
        return Err("out of range: must be between 0 and 1".into());
    }
    Ok(v)
}

/// Parses a finite number within `min ..= max` for a command-line option (clap value
/// parsers), saying the limits when it is not.
pub fn number_in(text: &str, min: f64, max: f64) -> Result<f64, String> {
    let v: f64 = text
        .trim()
        .parse()
        .map_err(|_| format!("`{text}` is not a number"))?;
    if !v.is_finite() || v < min || v > max {
        return Err(format!("{v} is not in {min} … {max}"));
    }
    Ok(v)
}

/// Like [`number_in`] with the lower limit excluded (`min < v ≤ max`).
pub fn positive_up_to(text: &str, max: f64) -> Result<f64, String> {
    let v = number_in(text, 0.0, max)
        .map_err(|_| format!("`{text}` is not a number greater than 0 and at most {max}"))?;
    if v == 0.0 {
        return Err(format!(
            "`{text}` is not a number greater than 0 and at most {max}"
        ));
    }
    Ok(v)
}

/// The capture check's position tolerance (`--pose-tolerance-mm` of `magcal record` and
/// `magcal health`): up to a metre, beyond any working volume's scale of a misplacement.
pub fn pose_tolerance_mm(text: &str) -> Result<f64, String> {
    positive_up_to(text, 1000.0)
}

/// The capture check's angle tolerance (`--pose-tolerance-deg`): up to 180°.
pub fn pose_tolerance_deg(text: &str) -> Result<f64, String> {
    positive_up_to(text, 180.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seconds_accept_up_to_a_week_and_name_the_limit() {
        assert_eq!(seconds("0.25"), Ok(0.25));
        assert_eq!(seconds("604800"), Ok(MAX_SECONDS));
        for bad in ["0", "-1", "1e300", "inf", "NaN", "604800.5"] {
            let e = seconds(bad).unwrap_err();
            assert!(e.contains("604800") || e.contains("finite"), "{bad}: {e}");
        }
        assert!(seconds("ten").unwrap_err().contains("not a number"));
    }

    #[test]
    fn rates_and_probabilities_are_bounded() {
        assert_eq!(rate_hz("100"), Ok(100.0));
        for bad in ["1e-300", "0", "10001", "-5"] {
            assert!(rate_hz(bad).unwrap_err().contains("0.1 … 10000"), "{bad}");
        }
        assert_eq!(probability("1"), Ok(1.0));
        assert!(probability("2").unwrap_err().contains("between 0 and 1"));
        assert!(probability("-0.1").is_err());
    }
}

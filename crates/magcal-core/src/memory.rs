//! The memory a command may use for work that grows with its input (a fit, reading a captures
//! file): estimated before anything is allocated, and refused with a message naming what it
//! would need when it is over the limit, instead of running the machine out of memory.
//!
//! The limit is [`DEFAULT_LIMIT_BYTES`] (4 GB) unless the environment variable
//! [`LIMIT_ENV`] (`MAGCAL_MEMORY_LIMIT_GB`) gives another number of gigabytes (10⁹ bytes).

/// The limit when [`LIMIT_ENV`] is not set: 4 GB.
pub const DEFAULT_LIMIT_BYTES: u64 = 4_000_000_000;

/// Environment variable that sets the limit, in GB (for example `16` or `0.5`).
pub const LIMIT_ENV: &str = "MAGCAL_MEMORY_LIMIT_GB";

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MemoryError {
    #[error(
        "{what} needs about {} of memory; the limit is {} (set {LIMIT_ENV} to a number of GB \
         to raise it)",
        shown(.needed_bytes),
        shown(.limit_bytes)
    )]
    OverLimit {
        /// What would need it: "this fit … for 1000000 poses × 5 sensors".
        what: String,
        needed_bytes: u64,
        limit_bytes: u64,
    },
    #[error("{LIMIT_ENV}={value:?} is not a positive number of GB")]
    BadLimit { value: String },
}

/// The limit in bytes: [`LIMIT_ENV`] when set, else [`DEFAULT_LIMIT_BYTES`].
pub fn limit_bytes() -> Result<u64, MemoryError> {
    match std::env::var_os(LIMIT_ENV) {
        None => Ok(DEFAULT_LIMIT_BYTES),
        Some(value) => {
            let text = value.to_string_lossy().into_owned();
            match text.trim().parse::<f64>() {
                // Saturates at u64::MAX for an absurdly large number (no limit).
                Ok(gb) if gb.is_finite() && gb > 0.0 => Ok((gb * 1e9) as u64),
                _ => Err(MemoryError::BadLimit { value: text }),
            }
        }
    }
}

/// Refuses `needed_bytes` over `limit_bytes`, naming `what` needs it.
pub fn check(
    what: impl FnOnce() -> String,
    needed_bytes: u64,
    limit_bytes: u64,
) -> Result<(), MemoryError> {
    if needed_bytes > limit_bytes {
        return Err(MemoryError::OverLimit {
            what: what(),
            needed_bytes,
            limit_bytes,
        });
    }
    Ok(())
}

/// [`check`] against [`limit_bytes`].
pub fn check_limit(what: impl FnOnce() -> String, needed_bytes: u64) -> Result<(), MemoryError> {
    check(what, needed_bytes, limit_bytes()?)
}

fn shown(bytes: &u64) -> String {
    format_bytes(*bytes)
}

/// "5.7 GB", "0.35 GB", "12 MB".
pub fn format_bytes(bytes: u64) -> String {
    let gb = bytes as f64 / 1e9;
    if gb >= 10.0 {
        format!("{gb:.0} GB")
    } else if gb >= 1.0 {
        format!("{gb:.1} GB")
    } else if gb >= 0.1 {
        format!("{gb:.2} GB")
    } else {
        format!("{:.0} MB", (bytes as f64 / 1e6).max(1.0))
    }
}

/// `a × b × …` bytes in f64 (no overflow), saturated into a u64.
pub fn product_bytes(factors: &[f64]) -> u64 {
    let v: f64 = factors.iter().product();
    if v.is_finite() && v >= 0.0 {
        v as u64
    } else {
        u64::MAX
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn over_the_limit_is_refused_naming_what_it_needs() {
        let err = check(
            || "this fit for 10 poses".into(),
            5_700_000_000,
            4_000_000_000,
        )
        .unwrap_err()
        .to_string();
        assert_eq!(
            err,
            "this fit for 10 poses needs about 5.7 GB of memory; the limit is 4.0 GB (set \
             MAGCAL_MEMORY_LIMIT_GB to a number of GB to raise it)"
        );
        assert!(check(|| unreachable!(), 4_000_000_000, 4_000_000_000).is_ok());
        assert_eq!(format_bytes(12_300_000), "12 MB");
        assert_eq!(format_bytes(350_000_000), "0.35 GB");
        assert_eq!(format_bytes(25_000_000_000), "25 GB");
        assert_eq!(product_bytes(&[1e300, 1e300]), u64::MAX);
    }
}

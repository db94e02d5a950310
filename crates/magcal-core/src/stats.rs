//! Small statistics shared by the checks (health, drift), one copy of each.

/// The median of `values` (reordered in place), the mean of the two middle values for an even
/// count; `None` for no values: a median of nothing is not 0, and each caller says what it
/// does then (skip a check, report no drift).
pub fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    Some(if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_median_of_odd_even_and_no_values() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(&mut [-0.0, 7.5]), Some(3.75));
        // Nothing to take the median of is said, not read as 0.
        assert_eq!(median(&mut []), None);
    }
}

//! The unit a rig's counts quantities are shown in (SPEC §11.1): a rig whose link sends µT
//! (`[link] unit = "uT"`) sees its noise, residuals, offsets and thresholds in µT; a rig whose
//! link sends ADC counts sees counts. Everything is computed in counts; this is the one place
//! that turns a counts quantity into the rig's words (health, the CLI and the HTML report).

use crate::rig::{Readout, Rig};

/// How a quantity kept in counts is shown for a rig.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DisplayUnit {
    /// The link sends ADC counts: shown as counts.
    Counts,
    /// The link sends µT carried as fixed-point counts of `ut_per_count` µT each.
    Microtesla { ut_per_count: f64 },
}

impl DisplayUnit {
    pub fn of_readout(readout: &Readout) -> DisplayUnit {
        match readout {
            Readout::Adc(_) => DisplayUnit::Counts,
            Readout::Microtesla { ut_per_count } => DisplayUnit::Microtesla {
                ut_per_count: *ut_per_count,
            },
        }
    }

    pub fn of_rig(rig: &Rig) -> DisplayUnit {
        DisplayUnit::of_readout(&rig.readout)
    }

    pub fn is_counts(&self) -> bool {
        matches!(self, DisplayUnit::Counts)
    }

    /// "counts" or "µT".
    pub fn symbol(&self) -> &'static str {
        match self {
            DisplayUnit::Counts => "counts",
            DisplayUnit::Microtesla { .. } => "µT",
        }
    }

    /// A difference of counts (noise, a residual, an offset from zero field) in this unit.
    pub fn value(&self, counts: f64) -> f64 {
        match self {
            DisplayUnit::Counts => counts,
            DisplayUnit::Microtesla { ut_per_count } => counts * ut_per_count,
        }
    }

    /// The counts of a difference given in this unit.
    pub fn to_counts(&self, value: f64) -> f64 {
        match self {
            DisplayUnit::Counts => value,
            DisplayUnit::Microtesla { ut_per_count } => value / ut_per_count,
        }
    }

    /// Decimals that show a quantity to the resolution `counts_decimals` gives in counts:
    /// 1 decimal of a count at 0.02 µT per count is 3 decimals of a µT.
    pub fn decimals(&self, counts_decimals: usize) -> usize {
        match self {
            DisplayUnit::Counts => counts_decimals,
            DisplayUnit::Microtesla { ut_per_count } => {
                let extra = (-ut_per_count.log10()).ceil();
                let extra = if extra.is_finite() {
                    extra.clamp(-(counts_decimals as f64), 6.0) as i64
                } else {
                    0
                };
                (counts_decimals as i64 + extra).max(0) as usize
            }
        }
    }

    /// `counts` as "1.5 counts" or "0.030 µT", to the resolution `counts_decimals` gives in
    /// counts.
    pub fn format(&self, counts: f64, counts_decimals: usize) -> String {
        format!(
            "{:.*} {}",
            self.decimals(counts_decimals),
            self.value(counts),
            self.symbol()
        )
    }

    /// [`DisplayUnit::format`] with a sign.
    pub fn format_signed(&self, counts: f64, counts_decimals: usize) -> String {
        format!(
            "{:+.*} {}",
            self.decimals(counts_decimals),
            self.value(counts),
            self.symbol()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_stay_counts_and_microtesla_links_read_in_microtesla() {
        let counts = DisplayUnit::of_rig(&Rig::default_rig());
        assert_eq!(counts, DisplayUnit::Counts);
        assert_eq!(counts.format(1.54, 1), "1.5 counts");
        let ut = DisplayUnit::of_readout(&Readout::Microtesla { ut_per_count: 0.02 });
        assert_eq!(ut.format(5.0, 1), "0.100 µT");
        assert_eq!(ut.format_signed(-250.0, 0), "-5.00 µT");
        assert!((ut.to_counts(0.1) - 5.0).abs() < 1e-12);
        let coarse = DisplayUnit::of_readout(&Readout::Microtesla { ut_per_count: 2.0 });
        assert_eq!(coarse.format(3.0, 1), "6.0 µT");
    }
}

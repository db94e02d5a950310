//! Robust losses for the bundle adjustment, applied to residuals normalised by their noise
//! scale `z = r / σ`, and a robust scale estimate.
//!
//! Costs are written as `2ρ(z)` so that they equal `z²` near zero (plain least squares there);
//! the iteratively reweighted least squares weight is `ρ'(z) / z`.

/// Which loss the robust fit uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobustLoss {
    /// Plain least squares.
    Squared,
    /// Quadratic up to `|z| = k`, linear beyond (convex; k = 1.345 is 95 % efficient).
    Huber { k: f64 },
    /// `c² ln(1 + z²/c²)`: gross outliers lose almost all influence (c = 2.385 is 95 %).
    Cauchy { c: f64 },
}

impl Default for RobustLoss {
    fn default() -> Self {
        RobustLoss::Huber { k: 1.345 }
    }
}

impl RobustLoss {
    /// `2ρ(z)` from `z²`.
    pub fn cost(&self, z2: f64) -> f64 {
        match *self {
            RobustLoss::Squared => z2,
            RobustLoss::Huber { k } => {
                let z = z2.sqrt();
                if z <= k { z2 } else { 2.0 * k * z - k * k }
            }
            RobustLoss::Cauchy { c } => c * c * (z2 / (c * c)).ln_1p(),
        }
    }

    /// IRLS weight `ρ'(z)/z` in 0…1 from `z²`.
    pub fn weight(&self, z2: f64) -> f64 {
        match *self {
            RobustLoss::Squared => 1.0,
            RobustLoss::Huber { k } => {
                let z = z2.sqrt();
                if z <= k { 1.0 } else { k / z }
            }
            RobustLoss::Cauchy { c } => 1.0 / (1.0 + z2 / (c * c)),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            RobustLoss::Squared => "none",
            RobustLoss::Huber { .. } => "huber",
            RobustLoss::Cauchy { .. } => "cauchy",
        }
    }

    /// `none`, `huber`, `cauchy` (default tuning constants), or `huber:K` / `cauchy:C`.
    pub fn parse(text: &str) -> Option<RobustLoss> {
        let (name, constant) = match text.split_once(':') {
            Some((n, c)) => (
                n,
                Some(
                    c.parse::<f64>()
                        .ok()
                        .filter(|v| *v > 0.0 && v.is_finite())?,
                ),
            ),
            None => (text, None),
        };
        match name {
            "none" | "squared" => Some(RobustLoss::Squared),
            "huber" => Some(RobustLoss::Huber {
                k: constant.unwrap_or(1.345),
            }),
            "cauchy" => Some(RobustLoss::Cauchy {
                c: constant.unwrap_or(2.385),
            }),
            _ => None,
        }
    }
}

impl std::fmt::Display for RobustLoss {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            RobustLoss::Squared => f.write_str("none"),
            RobustLoss::Huber { k } => write!(f, "huber:{k}"),
            RobustLoss::Cauchy { c } => write!(f, "cauchy:{c}"),
        }
    }
}

/// Robust standard deviation of zero-mean residuals: 1.4826 × median |r|. `None` when empty.
pub fn mad_scale(residuals: &mut [f64]) -> Option<f64> {
    if residuals.is_empty() {
        return None;
    }
    for r in residuals.iter_mut() {
        *r = r.abs();
    }
    let mid = residuals.len() / 2;
    let (_, median, _) = residuals.select_nth_unstable_by(mid, f64::total_cmp);
    Some(1.4826 * *median)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn losses_are_quadratic_near_zero_and_weights_fall_off() {
        for loss in [
            RobustLoss::Squared,
            RobustLoss::default(),
            RobustLoss::Cauchy { c: 2.385 },
        ] {
            assert!((loss.cost(0.01) - 0.01).abs() < 1e-4, "{loss}");
            assert!((loss.weight(0.0) - 1.0).abs() < 1e-12);
        }
        let huber = RobustLoss::Huber { k: 1.0 };
        assert_eq!(huber.cost(9.0), 5.0);
        assert!((huber.weight(100.0) - 0.1).abs() < 1e-12);
        let cauchy = RobustLoss::Cauchy { c: 1.0 };
        assert!((cauchy.weight(99.0) - 0.01).abs() < 1e-12);
        // Cauchy's cost derivative is weight · z: check by finite difference.
        let z: f64 = 3.0;
        let d = (cauchy.cost((z + 1e-6).powi(2)) - cauchy.cost((z - 1e-6).powi(2))) / 2e-6;
        assert!((d / 2.0 - cauchy.weight(z * z) * z).abs() < 1e-6);
    }

    #[test]
    fn parses_names_and_constants() {
        assert_eq!(RobustLoss::parse("none"), Some(RobustLoss::Squared));
        assert_eq!(
            RobustLoss::parse("huber:2"),
            Some(RobustLoss::Huber { k: 2.0 })
        );
        assert_eq!(
            RobustLoss::parse("cauchy"),
            Some(RobustLoss::Cauchy { c: 2.385 })
        );
        assert_eq!(RobustLoss::parse("cauchy:-1"), None);
        assert_eq!(RobustLoss::parse("l1"), None);
        let l = RobustLoss::Huber { k: 1.5 };
        assert_eq!(RobustLoss::parse(&l.to_string()), Some(l));
    }

    #[test]
    fn mad_scale_of_gaussian_like_data_and_outliers() {
        let mut v: Vec<f64> = (-500..=500).map(|i| i as f64 / 500.0 * 1.6449).collect();
        // Uniform on ±1.645σ has median |x| = 0.8224 ≈ 0.6745·1.2193; just check robustness:
        let clean = mad_scale(&mut v.clone()).unwrap();
        v.extend([1e6; 50]);
        let dirty = mad_scale(&mut v).unwrap();
        assert!((dirty - clean).abs() < 0.1 * clean, "{clean} {dirty}");
        assert_eq!(mad_scale(&mut []), None);
    }
}

//! Levenberg–Marquardt for the few unknowns of one fix (5, or 8 with a background), on the
//! normal equations in fixed-size matrices: nothing is allocated, and the problem hands over
//! JᵀJ and Jᵀr summed sensor by sensor instead of the m × n Jacobian.
//!
//! The trust-region logic is MINPACK's `lmder` (Moré 1978), as ported by the
//! `levenberg-marquardt` crate that the fixes used before (same step bound, scaling, λ search,
//! ratio tests and termination tests, so the same starts end in the same minima). Where MINPACK
//! factors J by pivoted QR, this factors D⁻¹(JᵀJ + λD²)D⁻¹ by Cholesky: the scaling by the
//! column norms D makes its diagonal ≈ 1, which keeps the squared condition number harmless for
//! a 5 × 5 system whose columns are well separated (the localization's are).

use nalgebra::{Cholesky, SMatrix, SVector};

/// JᵀJ, Jᵀr and rᵀr at one point (r = model − measured); the cost is not finite where the
/// model is not (then the step is refused, as MINPACK refuses a step whose residual grew).
#[derive(Debug, Clone, Copy)]
pub(super) struct Normal<const N: usize> {
    pub cost: f64,
    pub jtj: SMatrix<f64, N, N>,
    pub jtr: SVector<f64, N>,
}

/// Tolerances of [`minimize`] (MINPACK's meaning).
#[derive(Debug, Clone, Copy)]
pub(super) struct Config {
    pub ftol: f64,
    pub xtol: f64,
    pub gtol: f64,
    /// At most `patience · (N + 1)` residual evaluations.
    pub patience: usize,
}

/// MINPACK's initial trust region: `STEPBOUND` × |D x|.
const STEPBOUND: f64 = 100.0;

#[derive(Debug, Clone, Copy)]
pub(super) struct Outcome<const N: usize> {
    pub x: SVector<f64, N>,
    /// rᵀr at `x`.
    pub cost: f64,
    /// Jacobian evaluations (points where a step was computed).
    pub jacobian_evaluations: usize,
    /// Stopped on a tolerance (ftol, xtol, gtol) or a zero residual.
    pub success: bool,
}

/// Minimises rᵀr from `x0`; `evaluate` gives the normal equations at a point.
pub(super) fn minimize<const N: usize>(
    config: &Config,
    x0: SVector<f64, N>,
    mut evaluate: impl FnMut(&SVector<f64, N>) -> Normal<N>,
) -> Outcome<N> {
    let mut current = evaluate(&x0);
    let mut x = x0;
    let mut residuals_norm = current.cost.sqrt();
    let mut out = Outcome {
        x,
        cost: current.cost,
        jacobian_evaluations: 0,
        success: false,
    };
    if !residuals_norm.is_finite() {
        return out;
    }
    if residuals_norm <= f64::MIN_POSITIVE {
        out.success = true;
        return out;
    }
    let max_evaluations = config.patience * (N + 1);
    let mut evaluations = 1usize;
    let mut diag = SVector::<f64, N>::repeat(1.0);
    let mut first_update = true;
    let mut first_trust_region_iteration = true;
    let (mut delta, mut lambda, mut xnorm) = (0.0f64, 0.0f64, 0.0f64);
    let finish = |x, cost, jacobian_evaluations, success| Outcome {
        x,
        cost,
        jacobian_evaluations,
        success,
    };
    loop {
        out.jacobian_evaluations += 1;
        let column_norms = current.jtj.diagonal().map(|v| v.max(0.0).sqrt());
        // Scaled gradient: the cosine between r and each column of J.
        let mut gnorm = 0.0f64;
        for j in 0..N {
            if column_norms[j] == 0.0 {
                continue;
            }
            let t = (current.jtr[j] / residuals_norm / column_norms[j]).abs();
            if t.is_nan() {
                return finish(x, current.cost, out.jacobian_evaluations, false);
            }
            gnorm = gnorm.max(t);
        }
        if gnorm <= config.gtol {
            return finish(x, current.cost, out.jacobian_evaluations, true);
        }
        if first_update {
            for j in 0..N {
                diag[j] = if column_norms[j] == 0.0 {
                    1.0
                } else {
                    column_norms[j]
                };
            }
            xnorm = diag.component_mul(&x).norm();
            if !xnorm.is_finite() {
                return finish(x, current.cost, out.jacobian_evaluations, false);
            }
            delta = if xnorm == 0.0 {
                STEPBOUND
            } else {
                STEPBOUND * xnorm
            };
            first_update = false;
        } else {
            for j in 0..N {
                diag[j] = column_norms[j].max(diag[j]);
            }
        }
        // The system in the scaled unknowns y = D p: D⁻¹ JᵀJ D⁻¹ y = D⁻¹ Jᵀr.
        let inverse_diag = diag.map(|d| 1.0 / d);
        let scaled = SMatrix::<f64, N, N>::from_fn(|i, j| {
            current.jtj[(i, j)] * inverse_diag[i] * inverse_diag[j]
        });
        let scaled_gradient = current.jtr.component_mul(&inverse_diag);
        loop {
            let (y, next_lambda) = trust_region_step(&scaled, &scaled_gradient, delta, lambda);
            lambda = next_lambda;
            let pnorm = y.norm();
            if !pnorm.is_finite() {
                return finish(x, current.cost, out.jacobian_evaluations, false);
            }
            let jp_norm = y.dot(&(scaled * y)).max(0.0).sqrt();
            let temp1 = (jp_norm / residuals_norm).powi(2);
            let temp2 = ((lambda.sqrt() * pnorm) / residuals_norm).powi(2);
            if !(temp1.is_finite() && temp2.is_finite()) {
                return finish(x, current.cost, out.jacobian_evaluations, false);
            }
            let predicted_reduction = temp1 + temp2 / 0.5;
            let dir_der = -(temp1 + temp2);
            if first_trust_region_iteration && pnorm < delta {
                delta = pnorm;
            }
            first_trust_region_iteration = false;

            let trial_x = x - y.component_mul(&inverse_diag);
            let trial = evaluate(&trial_x);
            evaluations += 1;
            let new_norm = trial.cost.sqrt();
            let actual_reduction = if new_norm * 0.1 < residuals_norm {
                1.0 - (new_norm / residuals_norm).powi(2)
            } else {
                -1.0
            };
            let ratio = if predicted_reduction == 0.0 {
                0.0
            } else {
                actual_reduction / predicted_reduction
            };
            if ratio <= 0.25 {
                let mut temp = if actual_reduction >= 0.0 {
                    0.5
                } else {
                    0.5 * dir_der / (dir_der + 0.5 * actual_reduction)
                };
                if new_norm * 0.1 >= residuals_norm || temp < 0.1 {
                    temp = 0.1;
                }
                delta = temp * delta.min(pnorm * 10.0);
                lambda /= temp;
            } else if lambda == 0.0 || ratio >= 0.75 {
                delta = pnorm / 0.5;
                lambda *= 0.5;
            }
            let accepted = ratio >= 1e-4;
            if accepted {
                x = trial_x;
                current = trial;
                xnorm = diag.component_mul(&x).norm();
                if !xnorm.is_finite() {
                    return finish(x, current.cost, out.jacobian_evaluations, false);
                }
                residuals_norm = new_norm;
            }
            // The tests of MINPACK, in its order; on a refused step x is the last good point.
            if residuals_norm <= f64::MIN_POSITIVE {
                return finish(x, current.cost, out.jacobian_evaluations, true);
            }
            let ftol_check = actual_reduction.abs() <= config.ftol
                && predicted_reduction <= config.ftol
                && ratio * 0.5 <= 1.0;
            let xtol_check = delta <= config.xtol * xnorm;
            if ftol_check || xtol_check {
                return finish(x, current.cost, out.jacobian_evaluations, true);
            }
            if evaluations >= max_evaluations {
                return finish(x, current.cost, out.jacobian_evaluations, false);
            }
            let eps = f64::EPSILON;
            if (actual_reduction.abs() <= eps && predicted_reduction <= eps && ratio * 0.5 <= 1.0)
                || delta <= eps * xnorm
                || gnorm <= eps
            {
                return finish(x, current.cost, out.jacobian_evaluations, false);
            }
            if accepted {
                break;
            }
        }
    }
}

/// MINPACK's `lmpar` in the scaled unknowns: the step y = D p with |y| ≈ `delta` (within
/// 10 %) that solves (A + λ I) y = g for the λ ≥ 0 it finds (0 when the Gauss–Newton step
/// fits), starting the search at `initial_lambda`. Returns y and λ.
fn trust_region_step<const N: usize>(
    a: &SMatrix<f64, N, N>,
    g: &SVector<f64, N>,
    delta: f64,
    initial_lambda: f64,
) -> (SVector<f64, N>, f64) {
    let gauss_newton = Cholesky::new(*a);
    let (mut y, mut y_norm) = match &gauss_newton {
        Some(c) => {
            let y = c.solve(g);
            (y, y.norm())
        }
        None => (SVector::zeros(), f64::INFINITY),
    };
    let mut fp = y_norm - delta;
    if fp <= delta * 0.1 {
        return (y, 0.0);
    }
    // |L⁻¹ y/|y||² with L L ᵀ = the factored matrix: −φ'(λ)·|y| of φ(λ) = |y(λ)| − delta.
    let slope = |l: &Cholesky<f64, nalgebra::Const<N>>, y: &SVector<f64, N>, y_norm: f64| {
        let mut z = *y / y_norm;
        l.l_dirty().solve_lower_triangular_mut(&mut z);
        z.norm_squared()
    };
    let mut lambda_lower = match &gauss_newton {
        Some(c) => (fp / delta) / slope(c, &y, y_norm),
        None => 0.0,
    };
    let gnorm = g.norm();
    let mut lambda_upper = gnorm / delta;
    if lambda_upper == 0.0 {
        lambda_upper = f64::MIN_POSITIVE / delta.min(0.1);
    }
    let mut lambda = initial_lambda.max(lambda_lower).min(lambda_upper);
    if lambda == 0.0 {
        lambda = gnorm / y_norm;
    }
    for iteration in 1.. {
        if lambda == 0.0 {
            lambda = f64::MIN_POSITIVE.max(lambda_upper * 0.001);
        }
        let mut damped = *a;
        for j in 0..N {
            damped[(j, j)] += lambda;
        }
        let Some(c) = Cholesky::new(damped) else {
            return (SVector::repeat(f64::NAN), lambda);
        };
        y = c.solve(g);
        y_norm = y.norm();
        if iteration == 10 {
            break;
        }
        let fp_old = fp;
        fp = y_norm - delta;
        if fp.abs() <= delta * 0.1 || (lambda_lower == 0.0 && fp <= fp_old && fp_old < 0.0) {
            break;
        }
        let correction = (fp / delta) / slope(&c, &y, y_norm);
        if fp > 0.0 {
            lambda_lower = lambda_lower.max(lambda);
        } else {
            lambda_upper = lambda_upper.min(lambda);
        }
        lambda = lambda_lower.max(lambda + correction);
    }
    (y, lambda)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix4x3, Vector3, Vector4};

    /// The λ search against the `levenberg-marquardt` crate's own MINPACK cases (its
    /// trust_region tests): the same λ and step for the same J, r, D and trust region.
    #[test]
    #[allow(clippy::excessive_precision)] // the crate's figures, as it prints them
    fn trust_region_step_matches_minpack_lmpar() {
        let cases = [
            (
                [
                    33., -40., 44., -43., -37., -1., -40., 48., 43., -11., -40., 43.,
                ],
                [7., -1., 0., -1.],
                [18.2, 18.2, 3.2],
                34.628643558156341,
                [0.017591648698939, -0.020395135814051, 0.059285196018896],
            ),
            (
                [
                    -7., 28., -40., 29., 7., -49., -39., 43., -25., -47., -11., 34.,
                ],
                [-7., -8., -8., -10.],
                [10.2, 13.2, 1.2],
                0.0,
                [-0.048474221517806, -0.007207732068190, 0.083138659283539],
            ),
            (
                [
                    8., -42., -34., -31., -30., -15., -36., -1., 27., 22., 44., 6.,
                ],
                [1., -5., 2., 7.],
                [4.2, 8.2, 11.2],
                0.017646940861467262,
                [-0.008462374169585, 0.033658082419054, 0.037230479167632],
            ),
        ];
        for (j, r, d, lambda, step) in cases {
            let j = Matrix4x3::from_column_slice(&j);
            let r = Vector4::from_column_slice(&r);
            let d = Vector3::from_column_slice(&d);
            let inverse = d.map(|v| 1.0 / v);
            let jtj = j.tr_mul(&j);
            let a = SMatrix::<f64, 3, 3>::from_fn(|i, k| jtj[(i, k)] * inverse[i] * inverse[k]);
            let g = (j.tr_mul(&r)).component_mul(&inverse);
            let (y, got_lambda) = trust_region_step(&a, &g, 0.5, 0.2);
            let p = y.component_mul(&inverse);
            assert!(
                (got_lambda - lambda).abs() <= 1e-9 * lambda.max(1.0),
                "{got_lambda} vs {lambda}"
            );
            let step = Vector3::from_column_slice(&step);
            assert!((p - step).norm() < 1e-12, "{p} vs {step}");
        }
    }

    /// Rosenbrock as least squares, r = (10 (x₂ − x₁²), 1 − x₁), from MINPACK's start.
    #[test]
    fn minimizes_rosenbrock() {
        let config = Config {
            ftol: 1e-12,
            xtol: 1e-12,
            gtol: 1e-12,
            patience: 100,
        };
        let outcome = minimize(&config, SVector::<f64, 2>::new(-1.2, 1.0), |x| {
            let r = SVector::<f64, 2>::new(10.0 * (x[1] - x[0] * x[0]), 1.0 - x[0]);
            let j = SMatrix::<f64, 2, 2>::new(-20.0 * x[0], 10.0, -1.0, 0.0);
            Normal {
                cost: r.norm_squared(),
                jtj: j.tr_mul(&j),
                jtr: j.tr_mul(&r),
            }
        });
        assert!(outcome.success);
        assert!((outcome.x - SVector::<f64, 2>::new(1.0, 1.0)).norm() < 1e-9);
        assert!(outcome.cost < 1e-20);
    }
}

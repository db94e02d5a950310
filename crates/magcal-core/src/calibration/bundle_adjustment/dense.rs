//! Dense kernels of the reduced Schur system, blocked so that their bulk is matrix products
//! (nalgebra's `gemm` on dynamic views runs matrixmultiply's cache-blocked kernel; its own
//! Cholesky and `gemm_tr` work a column or a dot product at a time, several times slower at
//! the reduced system's few hundred unknowns).

use nalgebra::{Const, DMatrix, DMatrixView, DVector, Dyn, Matrix, SMatrix, StorageMut};

/// Columns per block: a block column of a few hundred rows stays in the L2 cache.
const BLOCK: usize = 64;

/// `s −= yᵀ y` on the lower triangle of `s` (diagonal included), given `yt = yᵀ` as the first
/// `k` columns of a column-major `s.nrows() × k` slice: the reduced system's update from a
/// chunk of eliminated unknowns. `y` is read through a transposed view of the same storage
/// (no copy). The upper triangle is left as it is (only the lower one is read by
/// [`cholesky_in_place`]).
pub(super) fn sub_lower_gram(s: &mut DMatrix<f64>, yt: &[f64], k: usize) {
    let n = s.nrows();
    if k == 0 || n == 0 {
        return;
    }
    let data = &yt[..n * k];
    let yt = DMatrixView::from_slice(data, n, k);
    let y = DMatrixView::from_slice_with_strides(data, k, n, n, 1);
    let mut c0 = 0;
    while c0 < n {
        let cb = BLOCK.min(n - c0);
        s.view_mut((c0, c0), (n - c0, cb)).gemm(
            -1.0,
            &yt.view((c0, 0), (n - c0, k)),
            &y.view((0, c0), (k, cb)),
            1.0,
        );
        c0 += cb;
    }
}

/// Overwrites the lower triangle of the symmetric `a` (only that triangle is read) with its
/// Cholesky factor `L` (`a = L Lᵀ`) and zeroes the upper one. `false` when `a` is not
/// positive definite (or not finite). Right-looking by panels of [`BLOCK`] columns: each
/// panel is factored column by column, then the trailing matrix is updated by products.
pub(super) fn cholesky_in_place(a: &mut DMatrix<f64>) -> bool {
    let n = a.nrows();
    let mut panel_t = DMatrix::<f64>::zeros(0, 0);
    let mut k0 = 0;
    while k0 < n {
        let kb = BLOCK.min(n - k0);
        // The panel's columns, left-looking within the panel (the earlier panels' share is
        // already subtracted by their trailing updates).
        for j in k0..k0 + kb {
            for k in k0..j {
                let factor = -a[(j, k)];
                let (mut col_j, col_k) = a.columns_range_pair_mut(j, k);
                col_j
                    .rows_range_mut(j..)
                    .axpy(factor, &col_k.rows_range(j..), 1.0);
            }
            let diag = a[(j, j)];
            if !(diag > 0.0 && diag.is_finite()) {
                return false;
            }
            let root = diag.sqrt();
            a[(j, j)] = root;
            a.view_range_mut(j + 1.., j).unscale_mut(root);
        }
        // The trailing matrix: A22 −= P Pᵀ, P the panel below its diagonal block.
        let start = k0 + kb;
        if start < n {
            let m = n - start;
            panel_t.resize_mut(kb, m, 0.0);
            let (panel, mut trailing) = a.columns_range_pair_mut(k0..start, start..n);
            panel.rows_range(start..).transpose_to(&mut panel_t);
            let mut c0 = 0;
            while c0 < m {
                let cb = BLOCK.min(m - c0);
                trailing.view_mut((start + c0, c0), (m - c0, cb)).gemm(
                    -1.0,
                    &panel.view((start + c0, 0), (m - c0, kb)),
                    &panel_t.view((0, c0), (kb, cb)),
                    1.0,
                );
                c0 += cb;
            }
        }
        k0 += kb;
    }
    a.fill_upper_triangle(0.0, 1);
    true
}

/// `L⁻¹` of a lower-triangular `l` (its upper triangle ignored), by block rows: row block
/// `I` of `L X = I` is `X_I = L_II⁻¹ (E_I − L_I,<I X_<I)`, the sum a product.
#[cfg(test)]
pub(super) fn lower_inverse(l: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let mut x = DMatrix::zeros(0, 0);
    lower_inverse_into(l, &mut x).then_some(x)
}

/// `l_inv · b` for a lower-triangular `l_inv` (its upper triangle zero), by block rows so
/// that the zeros above the diagonal are not multiplied.
#[cfg(test)]
pub(super) fn lower_times(l_inv: &DMatrix<f64>, b: DMatrixView<'_, f64>) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(0, 0);
    lower_times_into(l_inv, b, &mut out);
    out
}

/// [`lower_inverse`] into `x` (resized; its storage reused when the size is the same).
/// `false` when `l` is singular.
pub(super) fn lower_inverse_into(l: &DMatrix<f64>, x: &mut DMatrix<f64>) -> bool {
    let n = l.nrows();
    zeroed(x, n, n);
    let mut rows = DMatrix::<f64>::zeros(0, 0);
    let mut i0 = 0;
    while i0 < n {
        let ib = BLOCK.min(n - i0);
        zeroed(&mut rows, ib, i0 + ib);
        for r in 0..ib {
            rows[(r, i0 + r)] = 1.0;
        }
        if i0 > 0 {
            rows.view_mut((0, 0), (ib, i0)).gemm(
                -1.0,
                &l.view((i0, 0), (ib, i0)),
                &x.view((0, 0), (i0, i0)),
                1.0,
            );
        }
        let diag = l.view((i0, i0), (ib, ib)).lower_triangle();
        if !diag.solve_lower_triangular_mut(&mut rows) {
            return false;
        }
        x.view_mut((i0, 0), (ib, i0 + ib)).copy_from(&rows);
        i0 += ib;
    }
    true
}

/// [`lower_times`] into `out` (resized; its storage reused when the size is the same).
pub(super) fn lower_times_into(
    l_inv: &DMatrix<f64>,
    b: DMatrixView<'_, f64>,
    out: &mut DMatrix<f64>,
) {
    let n = l_inv.nrows();
    sized(out, n, b.ncols());
    let mut i0 = 0;
    while i0 < n {
        let ib = BLOCK.min(n - i0);
        out.rows_mut(i0, ib).gemm(
            1.0,
            &l_inv.view((i0, 0), (ib, i0 + ib)),
            &b.rows(0, i0 + ib),
            0.0,
        );
        i0 += ib;
    }
}

/// Solves `L X = B` in place for a small fixed-size lower-triangular `l` (its upper triangle
/// not read) and a `D × n` block `b`: a pose's 5 × n or a sensor's 12 × n coupling in the
/// Schur complement. The same operations in the same order as nalgebra's
/// `solve_lower_triangular_mut` (so the same results to the bit), without its dynamic view
/// and `axpy` per column and row, which at n of a few hundred were a fifth of a fit's time.
/// `false` when `l` has a zero on its diagonal (`b` is then left as it was).
pub(super) fn solve_lower_fixed<const D: usize, S>(
    l: &SMatrix<f64, D, D>,
    b: &mut Matrix<f64, Const<D>, Dyn, S>,
) -> bool
where
    S: StorageMut<f64, Const<D>, Dyn>,
{
    if (0..D).any(|i| l[(i, i)] == 0.0) {
        return false;
    }
    for j in 0..b.ncols() {
        let mut x = [0.0; D];
        for (i, v) in x.iter_mut().enumerate() {
            *v = b[(i, j)];
        }
        for i in 0..D {
            let coeff = x[i] / l[(i, i)];
            x[i] = coeff;
            for k in i + 1..D {
                x[k] -= coeff * l[(k, i)];
            }
        }
        for (i, v) in x.iter().enumerate() {
            b[(i, j)] = *v;
        }
    }
    true
}

/// `m` as an `r × c` matrix of zeros, its storage reused when it has that size already.
pub(super) fn zeroed(m: &mut DMatrix<f64>, r: usize, c: usize) {
    if m.shape() == (r, c) {
        m.fill(0.0);
    } else {
        *m = DMatrix::zeros(r, c);
    }
}

/// `m` as an `r × c` matrix whose entries the caller overwrites, its storage reused when it
/// has that size already.
pub(super) fn sized(m: &mut DMatrix<f64>, r: usize, c: usize) {
    if m.shape() != (r, c) {
        *m = DMatrix::zeros(r, c);
    }
}

/// `x` solving `L Lᵀ x = b` for the lower factor `l`.
pub(super) fn cholesky_solve(l: &DMatrix<f64>, b: &DVector<f64>) -> Option<DVector<f64>> {
    let mut x = b.clone();
    if !l.solve_lower_triangular_mut(&mut x) || !l.tr_solve_lower_triangular_mut(&mut x) {
        return None;
    }
    Some(x)
}

/// `(Σ⁻¹)` block `(at..at+len)²` from `L⁻¹` (`Σ = L Lᵀ`, so `Σ⁻¹ = L⁻ᵀ L⁻¹`): only rows
/// `at..` of `L⁻¹`'s columns `at..at+len` are nonzero.
pub(super) fn inverse_block(l_inv: &DMatrix<f64>, at: usize, len: usize) -> DMatrix<f64> {
    let n = l_inv.nrows();
    let cols = l_inv.view((at, at), (n - at, len));
    cols.transpose() * cols
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A random symmetric positive definite matrix of size `n` (not a multiple of the block).
    fn spd(n: usize, seed: u64) -> DMatrix<f64> {
        let mut state = seed;
        let mut rnd = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        let b = DMatrix::from_fn(n + 7, n, |_, _| rnd());
        b.transpose() * b + DMatrix::identity(n, n) * 0.1
    }

    /// The blocked kernels agree with nalgebra's unblocked ones to rounding.
    #[test]
    fn blocked_kernels_match_nalgebra() {
        for n in [1, 5, 64, 65, 150] {
            let a = spd(n, n as u64);
            let mut l = a.clone();
            // The upper triangle is not read: spoil it.
            l.fill_upper_triangle(f64::NAN, 1);
            assert!(cholesky_in_place(&mut l));
            let reference = a.clone().cholesky().unwrap();
            assert!((&l - reference.l()).amax() < 1e-12 * a.amax(), "n {n}");
            let l_inv = lower_inverse(&l).unwrap();
            let inverse = reference.inverse();
            let scale = inverse.amax();
            assert!(
                (&l_inv * &l - DMatrix::identity(n, n)).amax() < 1e-10,
                "n {n}"
            );
            for at in [0, n / 2] {
                let len = (n - at).min(12);
                let block = inverse_block(&l_inv, at, len);
                let want = inverse.view((at, at), (len, len));
                assert!((block - want).amax() < 1e-10 * scale, "n {n}");
            }
            let b = DMatrix::from_fn(n, 3, |r, c| (r + c) as f64 - 3.0);
            let product = lower_times(&l_inv, b.as_view());
            assert!((product - &l_inv * &b).amax() < 1e-10 * scale * b.amax());
            let b = DVector::from_fn(n, |i, _| i as f64 - 3.0);
            let x = cholesky_solve(&l, &b).unwrap();
            assert!((&a * &x - &b).amax() < 1e-9 * b.amax() * scale * a.amax());
            // The Gram update on the lower triangle.
            let y = DMatrix::from_fn(9, n, |r, c| ((r * 7 + c * 3) % 11) as f64 - 5.0);
            let mut s = a.clone();
            let yt = y.transpose();
            sub_lower_gram(&mut s, yt.as_slice(), y.nrows());
            let want = &a - y.transpose() * &y;
            for c in 0..n {
                for r in c..n {
                    assert!((s[(r, c)] - want[(r, c)]).abs() < 1e-9 * (1.0 + want.amax()));
                }
            }
        }
        let mut not_definite = -DMatrix::<f64>::identity(70, 70);
        assert!(!cholesky_in_place(&mut not_definite));
    }

    /// The fixed-size triangular solve gives nalgebra's results to the bit, and refuses a
    /// singular factor as it does.
    #[test]
    fn fixed_triangular_solve_is_nalgebras() {
        fn check<const D: usize>(seed: u64) {
            let a = spd(D, seed);
            let l = SMatrix::<f64, D, D>::from_fn(|r, c| a[(r, c)])
                .cholesky()
                .unwrap()
                .l();
            // A dirty upper triangle is not read.
            let mut dirty = l;
            dirty.fill_upper_triangle(f64::NAN, 1);
            let b = nalgebra::OMatrix::<f64, Const<D>, Dyn>::from_fn(37, |r, c| {
                ((r * 13 + c * 7) % 17) as f64 - 8.5
            });
            let mut want = b.clone();
            assert!(l.solve_lower_triangular_mut(&mut want));
            let mut got = b.clone();
            assert!(solve_lower_fixed(&dirty, &mut got));
            assert_eq!(got, want, "D {D}");
            let mut singular = l;
            singular[(D - 1, D - 1)] = 0.0;
            let mut untouched = b.clone();
            assert!(!solve_lower_fixed(&singular, &mut untouched));
            assert_eq!(untouched, b);
        }
        check::<5>(3);
        check::<12>(4);
    }
}

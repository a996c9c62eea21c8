//! A blocked, right-looking dense Cholesky factorisation A = L L^T (Golub & Van Loan alg.
//! 4.2.1 in blocks), for the reduced camera systems of the bundle adjustments. nalgebra's
//! Cholesky is unblocked (scalar, cache-unfriendly at n ~ 2000); here each panel is factorised
//! unblocked, the column below it solved against it, and the lower triangle of the trailing
//! matrix updated by GEMM products (matrixmultiply's kernels), one per column block, in
//! parallel: that is where the O(n^3) work goes.

use nalgebra::{DMatrix, DMatrixViewMut, DVector};

/// Panel width.
const BLOCK: usize = 96;

/// Factorises the symmetric positive definite `a` in place into its lower Cholesky factor
/// (the upper triangle is left as garbage); `false` if `a` is not positive definite.
pub fn factor(a: &mut DMatrix<f64>) -> bool {
    factor_view(&mut a.as_view_mut())
}

/// [`factor`] on a view (a square block of a larger matrix, factorised in place).
pub fn factor_view(a: &mut DMatrixViewMut<f64>) -> bool {
    let n = a.nrows();
    let mut k = 0;
    while k < n {
        let b = BLOCK.min(n - k);
        // Panel: unblocked Cholesky of the diagonal block.
        let mut d = a.view((k, k), (b, b)).clone_owned();
        for j in 0..b {
            let mut s = d[(j, j)];
            for p in 0..j {
                s -= d[(j, p)] * d[(j, p)];
            }
            if !(s > 0.0) || !s.is_finite() {
                return false;
            }
            let l = s.sqrt();
            d[(j, j)] = l;
            for i in j + 1..b {
                let mut t = d[(i, j)];
                for p in 0..j {
                    t -= d[(i, p)] * d[(j, p)];
                }
                d[(i, j)] = t / l;
            }
        }
        for j in 0..b {
            for i in 0..j {
                d[(i, j)] = 0.0;
            }
        }
        a.view_mut((k, k), (b, b)).copy_from(&d);
        let rest = n - k - b;
        if rest > 0 {
            // L21 = A21 L11^-T: solve L11 Y = A21^T, whose columns are independent: solved in
            // parallel, BLOCK at a time (each column as nalgebra solves it alone).
            use rayon::prelude::*;
            let a21t = a.view((k + b, k), (rest, b)).transpose();
            let starts: Vec<usize> = (0..rest).step_by(BLOCK).collect();
            let solved: Option<Vec<DMatrix<f64>>> = starts
                .par_iter()
                .map(|&j0| d.solve_lower_triangular(&a21t.columns(j0, BLOCK.min(rest - j0))))
                .collect();
            let Some(solved) = solved else {
                return false;
            };
            let mut l21 = DMatrix::<f64>::zeros(rest, b);
            for (&j0, y) in starts.iter().zip(&solved) {
                l21.rows_mut(j0, y.ncols()).copy_from(&y.transpose());
            }
            a.view_mut((k + b, k), (rest, b)).copy_from(&l21);
            // A22 -= L21 L21^T, lower triangle only: per column block, in parallel, the product
            // of the rows from the block's first column down, subtracted from its own columns
            // (disjoint between blocks, so every entry gets the same operations in any order).
            let first = k + b;
            let mut tail = a.columns_mut(first, rest);
            let mut columns: Vec<_> = tail.column_iter_mut().collect();
            columns
                .par_chunks_mut(BLOCK)
                .enumerate()
                .for_each(|(block, columns)| {
                    let j0 = block * BLOCK;
                    let product = l21.rows(j0, rest - j0) * l21.rows(j0, columns.len()).transpose();
                    for (c, column) in columns.iter_mut().enumerate() {
                        for r in c..product.nrows() {
                            column[first + j0 + r] -= product[(r, c)];
                        }
                    }
                });
        }
        k += b;
    }
    true
}

/// Solves A x = b for the symmetric positive definite A; `None` if it is not.
pub fn solve(mut a: DMatrix<f64>, b: &DVector<f64>) -> Option<DVector<f64>> {
    if !factor(&mut a) {
        return None;
    }
    let n = a.nrows();
    // Forward: L y = b; backward: L^T x = y.
    let mut y = b.clone();
    for i in 0..n {
        let mut s = y[i];
        for p in 0..i {
            s -= a[(i, p)] * y[p];
        }
        y[i] = s / a[(i, i)];
    }
    let mut x = y;
    for i in (0..n).rev() {
        let mut s = x[i];
        for p in i + 1..n {
            s -= a[(p, i)] * x[p];
        }
        x[i] = s / a[(i, i)];
    }
    Some(x)
}

/// The inverse of the symmetric positive definite `a`, (L L^T)^-1 = L^-T L^-1 (the covariance
/// of a least-squares fit from its normal matrix); `None` if `a` is not positive definite.
pub fn inverse(mut a: DMatrix<f64>) -> Option<DMatrix<f64>> {
    if !factor(&mut a) {
        return None;
    }
    let l_inv = lower_inverse(&a);
    Some(l_inv.transpose() * l_inv)
}

/// L^-1 for the lower triangle L of `l` (its upper triangle ignored): column j of L^-1 solves
/// L x = e_j from row j down (its rows above are zero), by columns of L (contiguous), so the
/// work is n^3 / 6; the columns are independent, solved in parallel.
fn lower_inverse(l: &DMatrix<f64>) -> DMatrix<f64> {
    use rayon::prelude::*;
    let n = l.nrows();
    let mut inv = DMatrix::<f64>::zeros(n, n);
    inv.as_mut_slice()
        .par_chunks_mut(n.max(1))
        .enumerate()
        .for_each(|(j, x)| {
            x[j] = 1.0;
            for p in j..n {
                let column = &l.as_slice()[p * n..(p + 1) * n];
                x[p] /= column[p];
                let xp = x[p];
                for (xi, lip) in x[p + 1..].iter_mut().zip(&column[p + 1..]) {
                    *xi -= lip * xp;
                }
            }
        });
    inv
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn agrees_with_nalgebra_and_solves() {
        for n in [5, 96, 97, 250] {
            let m = DMatrix::<f64>::from_fn(n, n, |i, j| {
                (((i * 31 + j * 17) % 23) as f64 - 11.0) / 7.0
            });
            let a = &m * m.transpose() + DMatrix::<f64>::identity(n, n) * n as f64;
            let b = DVector::<f64>::from_fn(n, |i, _| (i as f64).sin());
            let x = solve(a.clone(), &b).unwrap();
            assert!((&a * &x - &b).norm() < 1e-9 * b.norm(), "{n}");
            let mut l = a.clone();
            assert!(factor(&mut l));
            let l = l.lower_triangle();
            let reference = a.clone().cholesky().unwrap().l();
            assert!((l - reference).norm() < 1e-9 * a.norm(), "{n}");
            let inv = inverse(a.clone()).unwrap();
            let identity = DMatrix::<f64>::identity(n, n);
            assert!(
                (&a * &inv - &identity).norm() < 1e-9 * (n as f64).sqrt(),
                "{n}"
            );
            assert!((&inv - inv.transpose()).norm() < 1e-12 * inv.norm(), "{n}");
        }
        let mut not_pd = DMatrix::<f64>::identity(3, 3);
        not_pd[(2, 2)] = -1.0;
        assert!(inverse(not_pd.clone()).is_none());
        assert!(!factor(&mut not_pd));
    }
}

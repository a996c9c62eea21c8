//! The null space of a minimal sample's design matrix by Gauss-Jordan elimination.
//!
//! A minimal sample (7 points for F, 4 for H) gives an r x 9 system of full rank r (7 or 8),
//! whose null space has dimension 9 - r and is exact: no least squares is involved, so an SVD
//! (about 30 times the work, and RANSAC's largest cost when it fits thousands of samples per
//! pair) is not needed. Elimination with full pivoting reduces A to [I | M] up to a column
//! permutation; the null space is then spanned by (-M e_f, e_f) for each free column f
//! (Golub & Van Loan 2013, 3.4). A pivot below `RANK_TOLERANCE` times the largest entry means
//! the sample is degenerate (its points are not in general position): no model.

/// A pivot smaller than this share of the matrix's largest entry counts as zero.
const RANK_TOLERANCE: f64 = 1e-10;

/// Unit vectors spanning the null space of the `rows` x 9 matrix `a` (row-major), or `None`
/// where its rank is below `rows`. `rows` must be below 9.
pub fn null_space(a: &[[f64; 9]], rows: usize) -> Option<Vec<[f64; 9]>> {
    if rows == 0 || rows >= 9 || a.len() < rows {
        return None;
    }
    let mut m: Vec<[f64; 9]> = a[..rows].to_vec();
    let scale = m
        .iter()
        .flat_map(|r| r.iter())
        .fold(0.0f64, |acc, v| acc.max(v.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    // col[k]: the column of the k-th pivot, columns in their permuted order.
    let mut col: [usize; 9] = [0, 1, 2, 3, 4, 5, 6, 7, 8];
    for k in 0..rows {
        // Full pivoting: the largest entry of the block not yet reduced.
        let (mut pr, mut pc, mut best) = (k, k, 0.0f64);
        for (i, row) in m.iter().enumerate().skip(k) {
            for (j, &c) in col.iter().enumerate().skip(k) {
                let v = row[c].abs();
                if v > best {
                    (pr, pc, best) = (i, j, v);
                }
            }
        }
        if best <= RANK_TOLERANCE * scale {
            return None;
        }
        m.swap(k, pr);
        col.swap(k, pc);
        let c = col[k];
        let inv = 1.0 / m[k][c];
        for v in m[k].iter_mut() {
            *v *= inv;
        }
        let pivot = m[k];
        for (i, row) in m.iter_mut().enumerate() {
            if i == k {
                continue;
            }
            let f = row[c];
            if f != 0.0 {
                for (v, p) in row.iter_mut().zip(&pivot) {
                    *v -= f * p;
                }
            }
        }
    }
    // Orthonormalised (Gram-Schmidt): the free columns' vectors can be nearly parallel, and
    // the 7-point method combines two of them.
    let mut basis: Vec<[f64; 9]> = Vec::with_capacity(9 - rows);
    for &f in &col[rows..] {
        let mut x = [0.0; 9];
        x[f] = 1.0;
        for (k, row) in m.iter().enumerate() {
            x[col[k]] = -row[f];
        }
        for b in &basis {
            let d: f64 = x.iter().zip(b).map(|(p, q)| p * q).sum();
            for (v, q) in x.iter_mut().zip(b) {
                *v -= d * q;
            }
        }
        let n = x.iter().map(|v| v * v).sum::<f64>().sqrt();
        basis.push(x.map(|v| v / n));
    }
    Some(basis)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn apply(a: &[[f64; 9]], x: &[f64; 9]) -> f64 {
        a.iter()
            .map(|r| r.iter().zip(x).map(|(p, q)| p * q).sum::<f64>().abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn spans_the_null_space_of_a_full_rank_system() {
        // A fixed pseudo-random 8 x 9 and 7 x 9 matrix.
        let mut s = 12345u64;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let a: Vec<[f64; 9]> = (0..8).map(|_| std::array::from_fn(|_| rnd())).collect();
        for rows in [7, 8] {
            let basis = null_space(&a, rows).expect("full rank");
            assert_eq!(basis.len(), 9 - rows);
            for x in &basis {
                assert!(
                    apply(&a[..rows], x) < 1e-13,
                    "A x = {}",
                    apply(&a[..rows], x)
                );
                let n: f64 = x.iter().map(|v| v * v).sum();
                assert!((n - 1.0).abs() < 1e-14);
            }
            if rows == 7 {
                let d: f64 = basis[0].iter().zip(&basis[1]).map(|(p, q)| p * q).sum();
                assert!(d.abs() < 1e-14, "the two vectors are orthogonal: {d}");
            }
        }
    }

    #[test]
    fn a_rank_deficient_system_has_no_answer() {
        let mut a = vec![[0.0; 9]; 8];
        for (i, row) in a.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = ((i + 1) * (j + 2)) as f64; // rank 1
            }
        }
        assert!(null_space(&a, 8).is_none());
        assert!(null_space(&[[0.0; 9]; 7], 7).is_none());
    }
}

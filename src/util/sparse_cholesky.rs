//! Block-sparse Cholesky factorisation A = P^T L L^T P of a symmetric positive definite matrix
//! made of dense blocks (the reduced camera systems of the bundle adjustments: 11x11 blocks,
//! one per free camera, non-zero where two cameras share a point).
//!
//! Method (Davis, "Direct Methods for Sparse Linear Systems", 2006, ch. 4 and 7; George & Liu
//! 1989 for minimum degree):
//! - ordering: minimum degree on the block graph, by explicit elimination on bit-set
//!   adjacency (exact degrees; the graphs have a few hundred nodes, so AMD's approximate degrees
//!   and quotient graph buy nothing here). Ties go to the lowest index, so it is deterministic;
//! - symbolic factorisation: the same elimination gives the pattern of each block column of L
//!   (the neighbours of a node when it is eliminated), with no separate etree pass;
//! - numeric factorisation: right-looking by block columns (a supernodal method whose
//!   supernodes are the blocks): each column's diagonal block is factorised densely, the blocks
//!   below it solved against it, and the outer product of that panel subtracted from the later
//!   columns by GEMM (matrixmultiply) straight into their storage.
//!
//! Why: a camera graph of a sequence (each point seen by a few consecutive views) is banded,
//! so the factor keeps O(n b^2) work instead of the dense O(n^3 / 3); [`Symbolic::flops`]
//! lets the caller pick dense or sparse by the work each would do.

use nalgebra::{DMatrix, DVector, DVectorView, Dim, Matrix, RawStorage};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CholeskyError {
    #[error("the matrix is not positive definite (pivot {pivot} is {value})")]
    NotPositiveDefinite { pivot: usize, value: f64 },
    #[error("block ({row}, {col}) is outside the {blocks}-block pattern")]
    OutsidePattern {
        row: usize,
        col: usize,
        blocks: usize,
    },
    #[error("block ({row}, {col}) should be {rows}x{cols}, got {got_rows}x{got_cols}")]
    BlockShape {
        row: usize,
        col: usize,
        rows: usize,
        cols: usize,
        got_rows: usize,
        got_cols: usize,
    },
}

/// Dense bit-set adjacency of a graph on `n` nodes.
struct BitGraph {
    words: usize,
    bits: Vec<u64>,
}

impl BitGraph {
    fn new(n: usize) -> Self {
        let words = n.div_ceil(64).max(1);
        BitGraph {
            words,
            bits: vec![0; n * words],
        }
    }
    fn row(&self, i: usize) -> &[u64] {
        &self.bits[i * self.words..(i + 1) * self.words]
    }
    fn set(&mut self, i: usize, j: usize) {
        self.bits[i * self.words + j / 64] |= 1 << (j % 64);
    }
    fn clear(&mut self, i: usize, j: usize) {
        self.bits[i * self.words + j / 64] &= !(1 << (j % 64));
    }
    fn degree(&self, i: usize) -> u32 {
        self.row(i).iter().map(|w| w.count_ones()).sum()
    }
    fn members(&self, i: usize) -> Vec<usize> {
        let mut out = Vec::new();
        for (k, &w) in self.row(i).iter().enumerate() {
            let mut w = w;
            while w != 0 {
                out.push(64 * k + w.trailing_zeros() as usize);
                w &= w - 1;
            }
        }
        out
    }
}

/// Eliminates the graph's nodes in `order`, or by minimum degree when `order` is `None`;
/// returns the order and, for each step, the (old-index) neighbours of the node eliminated.
fn eliminate(
    n: usize,
    edges: &[(usize, usize)],
    order: Option<&[usize]>,
) -> Vec<(usize, Vec<usize>)> {
    let mut g = BitGraph::new(n);
    for &(i, j) in edges {
        if i != j {
            g.set(i, j);
            g.set(j, i);
        }
    }
    let mut done = vec![false; n];
    let mut degree: Vec<u32> = (0..n).map(|i| g.degree(i)).collect();
    let mut steps = Vec::with_capacity(n);
    for step in 0..n {
        let v = match order {
            Some(o) => o[step],
            None => {
                let mut best = usize::MAX;
                for i in 0..n {
                    if !done[i] && (best == usize::MAX || degree[i] < degree[best]) {
                        best = i;
                    }
                }
                best
            }
        };
        let nbrs = g.members(v);
        // The neighbours become a clique (the fill of eliminating v).
        let vrow: Vec<u64> = g.row(v).to_vec();
        for &a in &nbrs {
            let base = a * g.words;
            for (k, w) in vrow.iter().enumerate() {
                g.bits[base + k] |= w;
            }
            g.clear(a, a);
            g.clear(a, v);
            degree[a] = g.degree(a);
        }
        for k in 0..g.words {
            g.bits[v * g.words + k] = 0;
        }
        done[v] = true;
        steps.push((v, nbrs));
    }
    steps
}

/// A fill-reducing ordering of the graph's nodes (minimum degree): `perm[new] = old`.
pub fn minimum_degree(n: usize, edges: &[(usize, usize)]) -> Vec<usize> {
    eliminate(n, edges, None)
        .into_iter()
        .map(|(v, _)| v)
        .collect()
}

/// One block column of L: its block rows (new indices, sorted, the diagonal first), their row
/// offsets inside the column's dense panel, the panel height and width.
#[derive(Debug, Clone)]
struct Column {
    rows: Vec<usize>,
    offsets: Vec<usize>,
    height: usize,
    width: usize,
}

impl Column {
    fn offset_of(&self, block: usize) -> Option<usize> {
        self.rows
            .binary_search(&block)
            .ok()
            .map(|k| self.offsets[k])
    }
}

/// The ordering and block pattern of L for one block pattern of A; computed once, reused by
/// every factorisation with that pattern.
#[derive(Debug, Clone)]
pub struct Symbolic {
    sizes: Vec<usize>,
    /// Scalar offsets of the blocks in the original ordering.
    offsets: Vec<usize>,
    perm: Vec<usize>,
    iperm: Vec<usize>,
    cols: Vec<Column>,
    n: usize,
}

impl Symbolic {
    /// Blocks of sizes `sizes`; `pattern` lists the non-zero blocks (i, j) (either triangle,
    /// the diagonal implied). `order` forces an ordering (`perm[new] = old`); `None` takes
    /// minimum degree.
    pub fn new(sizes: &[usize], pattern: &[(usize, usize)], order: Option<&[usize]>) -> Self {
        let nb = sizes.len();
        let steps = eliminate(nb, pattern, order);
        let perm: Vec<usize> = steps.iter().map(|(v, _)| *v).collect();
        let mut iperm = vec![0; nb];
        for (new, &old) in perm.iter().enumerate() {
            iperm[old] = new;
        }
        let cols = steps
            .iter()
            .map(|(v, nbrs)| {
                let mut rows: Vec<usize> = nbrs.iter().map(|&o| iperm[o]).collect();
                rows.sort_unstable();
                rows.insert(0, iperm[*v]);
                let mut offsets = Vec::with_capacity(rows.len());
                let mut h = 0;
                for &r in &rows {
                    offsets.push(h);
                    h += sizes[perm[r]];
                }
                Column {
                    rows,
                    offsets,
                    height: h,
                    width: sizes[*v],
                }
            })
            .collect();
        let mut offsets = Vec::with_capacity(nb);
        let mut n = 0;
        for &s in sizes {
            offsets.push(n);
            n += s;
        }
        Symbolic {
            sizes: sizes.to_vec(),
            offsets,
            perm,
            iperm,
            cols,
            n,
        }
    }

    /// The ordering, `perm[new] = old`.
    pub fn permutation(&self) -> &[usize] {
        &self.perm
    }

    /// Order of the matrix (scalar rows).
    pub fn dim(&self) -> usize {
        self.n
    }

    /// Stored entries of L (its block columns' panels).
    pub fn nnz(&self) -> usize {
        self.cols.iter().map(|c| c.height * c.width).sum()
    }

    /// Floating-point operations of one numeric factorisation (Davis ch. 4: sum over the
    /// columns of the squared column counts), and of a dense one (n^3 / 3).
    pub fn flops(&self) -> (f64, f64) {
        let sparse = self
            .cols
            .iter()
            .map(|c| {
                let (w, h) = (c.width as f64, (c.height - c.width) as f64);
                w * w * w / 3.0 + h * w * w + h * h * w
            })
            .sum();
        let n = self.n as f64;
        (sparse, n * n * n / 3.0)
    }

    /// A zero matrix with this pattern, to be filled by [`SparseCholesky::add`].
    pub fn zeros(&self) -> SparseCholesky<'_> {
        SparseCholesky {
            sym: self,
            panels: self
                .cols
                .iter()
                .map(|c| DMatrix::zeros(c.height, c.width))
                .collect(),
            factored: false,
        }
    }
}

/// A block-sparse symmetric matrix in the pattern of its Cholesky factor, then the factor.
pub struct SparseCholesky<'a> {
    sym: &'a Symbolic,
    panels: Vec<DMatrix<f64>>,
    factored: bool,
}

impl SparseCholesky<'_> {
    /// Adds `m` to block (i, j) (original block indices, either triangle: only one of (i, j)
    /// and (j, i) is to be given for i != j).
    pub fn add<R: Dim, C: Dim, S: RawStorage<f64, R, C>>(
        &mut self,
        i: usize,
        j: usize,
        m: &Matrix<f64, R, C, S>,
    ) -> Result<(), CholeskyError> {
        let s = self.sym;
        let nb = s.sizes.len();
        if i >= nb || j >= nb {
            return Err(CholeskyError::OutsidePattern {
                row: i,
                col: j,
                blocks: nb,
            });
        }
        if m.nrows() != s.sizes[i] || m.ncols() != s.sizes[j] {
            return Err(CholeskyError::BlockShape {
                row: i,
                col: j,
                rows: s.sizes[i],
                cols: s.sizes[j],
                got_rows: m.nrows(),
                got_cols: m.ncols(),
            });
        }
        let (pi, pj) = (s.iperm[i], s.iperm[j]);
        let (r, c, transpose) = if pi >= pj {
            (pi, pj, false)
        } else {
            (pj, pi, true)
        };
        let Some(off) = s.cols[c].offset_of(r) else {
            return Err(CholeskyError::OutsidePattern {
                row: i,
                col: j,
                blocks: nb,
            });
        };
        let panel = &mut self.panels[c];
        for cc in 0..m.ncols() {
            for r in 0..m.nrows() {
                if transpose {
                    panel[(off + cc, r)] += m[(r, cc)];
                } else {
                    panel[(off + r, cc)] += m[(r, cc)];
                }
            }
        }
        Ok(())
    }

    /// Factorises in place (sequential, so bit-for-bit reproducible).
    pub fn factor(&mut self) -> Result<(), CholeskyError> {
        let s = self.sym;
        let mut pivot0 = 0;
        for j in 0..s.cols.len() {
            let col = &s.cols[j];
            let (w, hgt) = (col.width, col.height);
            let (left, right) = self.panels.split_at_mut(j + 1);
            let p = &mut left[j];
            // Diagonal block: unblocked Cholesky (Golub & Van Loan alg. 4.2.2).
            for c in 0..w {
                let mut d = p[(c, c)];
                for k in 0..c {
                    d -= p[(c, k)] * p[(c, k)];
                }
                if !(d > 0.0) || !d.is_finite() {
                    return Err(CholeskyError::NotPositiveDefinite {
                        pivot: pivot0 + c,
                        value: d,
                    });
                }
                let l = d.sqrt();
                p[(c, c)] = l;
                // The rest of column c, down the whole panel (the diagonal block's lower
                // part and the blocks below: L21 = A21 L11^-T by the same recurrence).
                for k in 0..c {
                    let lck = p[(c, k)];
                    if lck != 0.0 {
                        for r in c + 1..hgt {
                            let v = p[(r, k)];
                            p[(r, c)] -= v * lck;
                        }
                    }
                }
                let inv = 1.0 / l;
                for r in c + 1..hgt {
                    p[(r, c)] *= inv;
                }
                for r in 0..c {
                    p[(r, c)] = 0.0;
                }
            }
            pivot0 += w;
            // Outer-product update of the later columns: A_pq -= L_pj L_qj^T, for block rows
            // p >= q of this column, written into column q's panel.
            let below = hgt - w;
            if below == 0 {
                continue;
            }
            let (rs, cs) = (p.strides().0 as isize, p.strides().1 as isize);
            let base = p.as_ptr();
            for (qi, &q) in col.rows.iter().enumerate().skip(1) {
                let target_col = &s.cols[q];
                let sq = s.sizes[s.perm[q]];
                let target = &mut right[q - j - 1];
                let (trs, tcs) = (target.strides().0 as isize, target.strides().1 as isize);
                let tptr = target.as_mut_ptr();
                let lq = col.offsets[qi];
                for (pi, &pb) in col.rows.iter().enumerate().skip(qi) {
                    let lp = col.offsets[pi];
                    let sp = s.sizes[s.perm[pb]];
                    let Some(toff) = target_col.offset_of(pb) else {
                        // The symbolic factorisation puts every such block in column q.
                        return Err(CholeskyError::OutsidePattern {
                            row: pb,
                            col: q,
                            blocks: s.cols.len(),
                        });
                    };
                    // SAFETY: the views lie inside the panels (offsets and sizes from the
                    // symbolic factorisation), `p` and `target` are distinct matrices, and
                    // matrixmultiply only reads a, b and writes c within the given shapes.
                    unsafe {
                        matrixmultiply::dgemm(
                            sp,
                            w,
                            sq,
                            -1.0,
                            base.offset(lp as isize * rs),
                            rs,
                            cs,
                            base.offset(lq as isize * rs),
                            cs,
                            rs,
                            1.0,
                            tptr.offset(toff as isize * trs),
                            trs,
                            tcs,
                        );
                    }
                }
            }
        }
        self.factored = true;
        Ok(())
    }

    /// Solves A x = b with the factor (original ordering in and out).
    pub fn solve(&self, b: &DVector<f64>) -> Result<DVector<f64>, CholeskyError> {
        let s = self.sym;
        if !self.factored {
            return Err(CholeskyError::NotPositiveDefinite {
                pivot: 0,
                value: f64::NAN,
            });
        }
        // Permuted right-hand side, block by block.
        let mut start = Vec::with_capacity(s.cols.len());
        let mut y = DVector::<f64>::zeros(s.n);
        let mut at = 0;
        for &old in &s.perm {
            start.push(at);
            let (o, k) = (s.offsets[old], s.sizes[old]);
            y.rows_mut(at, k).copy_from(&b.rows(o, k));
            at += k;
        }
        // Forward: L z = y.
        for (j, col) in s.cols.iter().enumerate() {
            let p = &self.panels[j];
            let w = col.width;
            let y0 = start[j];
            for c in 0..w {
                let mut v = y[y0 + c];
                for k in 0..c {
                    v -= p[(c, k)] * y[y0 + k];
                }
                y[y0 + c] = v / p[(c, c)];
            }
            let yj: DVector<f64> = y.rows(y0, w).into_owned();
            for (k, &r) in col.rows.iter().enumerate().skip(1) {
                let sr = s.sizes[s.perm[r]];
                let upd = p.view((col.offsets[k], 0), (sr, w)) * &yj;
                let mut t = y.rows_mut(start[r], sr);
                t -= upd;
            }
        }
        // Backward: L^T x = z.
        for (j, col) in s.cols.iter().enumerate().rev() {
            let p = &self.panels[j];
            let w = col.width;
            let y0 = start[j];
            let mut acc: DVector<f64> = y.rows(y0, w).into_owned();
            for (k, &r) in col.rows.iter().enumerate().skip(1) {
                let sr = s.sizes[s.perm[r]];
                let yr: DVectorView<f64> = y.rows(start[r], sr);
                acc -= p.view((col.offsets[k], 0), (sr, w)).tr_mul(&yr);
            }
            for c in (0..w).rev() {
                let mut v = acc[c];
                for k in c + 1..w {
                    v -= p[(k, c)] * acc[k];
                }
                acc[c] = v / p[(c, c)];
            }
            y.rows_mut(y0, w).copy_from(&acc);
        }
        let mut x = DVector::<f64>::zeros(s.n);
        for (j, &old) in s.perm.iter().enumerate() {
            let (o, k) = (s.offsets[old], s.sizes[old]);
            x.rows_mut(o, k).copy_from(&y.rows(start[j], k));
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::hash::mix;

    fn u(a: u64, b: u64) -> f64 {
        (mix(a, b) >> 11) as f64 / (1u64 << 53) as f64
    }

    /// A random SPD block-sparse matrix: blocks of `sizes`, the given pattern, dense copy.
    fn random_spd(sizes: &[usize], pattern: &[(usize, usize)], seed: u64) -> DMatrix<f64> {
        let offsets: Vec<usize> = sizes
            .iter()
            .scan(0, |a, &s| {
                let o = *a;
                *a += s;
                Some(o)
            })
            .collect();
        let n: usize = sizes.iter().sum();
        let mut a = DMatrix::<f64>::zeros(n, n);
        for (k, &(i, j)) in pattern.iter().enumerate() {
            if i == j {
                continue;
            }
            for r in 0..sizes[i] {
                for c in 0..sizes[j] {
                    let v = u(seed, (k * 10_000 + r * 100 + c) as u64) - 0.5;
                    a[(offsets[i] + r, offsets[j] + c)] = v;
                    a[(offsets[j] + c, offsets[i] + r)] = v;
                }
            }
        }
        // Diagonal dominance makes it SPD.
        for r in 0..n {
            let off: f64 = (0..n).filter(|&c| c != r).map(|c| a[(r, c)].abs()).sum();
            a[(r, r)] = off + 1.0 + u(seed ^ 77, r as u64);
        }
        a
    }

    fn fill<'a>(
        sym: &'a Symbolic,
        a: &DMatrix<f64>,
        sizes: &[usize],
        pattern: &[(usize, usize)],
    ) -> SparseCholesky<'a> {
        let offsets: Vec<usize> = sizes
            .iter()
            .scan(0, |acc, &s| {
                let o = *acc;
                *acc += s;
                Some(o)
            })
            .collect();
        let mut m = sym.zeros();
        for i in 0..sizes.len() {
            m.add(
                i,
                i,
                &a.view((offsets[i], offsets[i]), (sizes[i], sizes[i]))
                    .into_owned(),
            )
            .unwrap();
        }
        for &(i, j) in pattern {
            if i != j {
                m.add(
                    i,
                    j,
                    &a.view((offsets[i], offsets[j]), (sizes[i], sizes[j]))
                        .into_owned(),
                )
                .unwrap();
            }
        }
        m
    }

    fn banded_pattern(nb: usize, band: usize, seed: u64) -> Vec<(usize, usize)> {
        let mut p = Vec::new();
        for i in 0..nb {
            for j in 0..i {
                if i - j <= band || u(seed, (i * nb + j) as u64) < 0.02 {
                    p.push((i, j));
                }
            }
        }
        p
    }

    #[test]
    fn minimum_degree_is_a_permutation_and_reduces_fill() {
        // An arrow matrix: natural order fills completely, minimum degree not at all.
        let nb = 30;
        let edges: Vec<(usize, usize)> = (1..nb).map(|i| (0, i)).collect();
        let perm = minimum_degree(nb, &edges);
        let mut seen = perm.clone();
        seen.sort_unstable();
        assert_eq!(seen, (0..nb).collect::<Vec<_>>());
        assert!(
            perm[nb - 2..].contains(&0),
            "the hub goes last (or with the last leaf)"
        );
        let sizes = vec![3; nb];
        let natural: Vec<usize> = (0..nb).collect();
        let md = Symbolic::new(&sizes, &edges, None);
        let nat = Symbolic::new(&sizes, &edges, Some(&natural));
        assert_eq!(md.nnz(), 9 * (nb + nb - 1));
        assert_eq!(nat.nnz(), 9 * nb * (nb + 1) / 2);
        // Random banded patterns: a permutation every time.
        for seed in 0..5 {
            let p = banded_pattern(40, 3, seed);
            let perm = minimum_degree(40, &p);
            let mut s = perm.clone();
            s.sort_unstable();
            assert_eq!(s, (0..40).collect::<Vec<_>>());
        }
    }

    #[test]
    fn agrees_with_the_dense_factorisation() {
        for (seed, nb, band) in [(1u64, 12usize, 2usize), (2, 40, 4), (3, 25, 24), (4, 1, 0)] {
            let mut sizes = vec![11; nb];
            // A trailing small block coupled to everything (the distortion parameters).
            sizes.push(2);
            let mut pattern = banded_pattern(nb, band, seed);
            for i in 0..nb {
                pattern.push((nb, i));
            }
            let a = random_spd(&sizes, &pattern, seed);
            let n = a.nrows();
            let b = DVector::<f64>::from_fn(n, |i, _| u(seed + 100, i as u64) - 0.5);
            let sym = Symbolic::new(&sizes, &pattern, None);
            assert_eq!(sym.dim(), n);
            let mut m = fill(&sym, &a, &sizes, &pattern);
            m.factor().unwrap();
            let x = m.solve(&b).unwrap();
            let reference = crate::util::cholesky::solve(a.clone(), &b).unwrap();
            let rel = (&x - &reference).norm() / reference.norm();
            assert!(rel < 1e-9, "seed {seed}: relative difference {rel}");
            assert!((&a * &x - &b).norm() < 1e-9 * b.norm());
            // The factor itself: L L^T = P A P^T.
            let mut l = DMatrix::<f64>::zeros(n, n);
            let starts: Vec<usize> = sym
                .perm
                .iter()
                .scan(0, |acc, &o| {
                    let s = *acc;
                    *acc += sizes[o];
                    Some(s)
                })
                .collect();
            for (j, col) in sym.cols.iter().enumerate() {
                for (k, &r) in col.rows.iter().enumerate() {
                    let sr = sizes[sym.perm[r]];
                    l.view_mut((starts[r], starts[j]), (sr, col.width))
                        .copy_from(&m.panels[j].view((col.offsets[k], 0), (sr, col.width)));
                }
            }
            let mut pap = DMatrix::<f64>::zeros(n, n);
            for (bi, &oi) in sym.perm.iter().enumerate() {
                for (bj, &oj) in sym.perm.iter().enumerate() {
                    let oi0: usize = sizes[..oi].iter().sum();
                    let oj0: usize = sizes[..oj].iter().sum();
                    pap.view_mut((starts[bi], starts[bj]), (sizes[oi], sizes[oj]))
                        .copy_from(&a.view((oi0, oj0), (sizes[oi], sizes[oj])));
                }
            }
            let mut dense_l = pap.clone();
            assert!(crate::util::cholesky::factor(&mut dense_l));
            let dense_l = dense_l.lower_triangle();
            let rel = (&l - &dense_l).norm() / dense_l.norm();
            assert!(rel < 1e-9, "seed {seed}: factor differs by {rel}");
        }
    }

    #[test]
    fn a_matrix_that_is_not_positive_definite_is_reported() {
        let sizes = vec![11, 11, 11];
        let pattern = vec![(1, 0), (2, 1)];
        let mut a = random_spd(&sizes, &pattern, 9);
        a[(15, 15)] = -1.0;
        let sym = Symbolic::new(&sizes, &pattern, None);
        let mut m = fill(&sym, &a, &sizes, &pattern);
        assert!(matches!(
            m.factor(),
            Err(CholeskyError::NotPositiveDefinite { .. })
        ));
        assert!(m.solve(&DVector::zeros(33)).is_err());
        // A block outside the pattern is refused.
        let mut m = sym.zeros();
        assert!(matches!(
            m.add(2, 0, &DMatrix::zeros(11, 11)),
            Err(CholeskyError::OutsidePattern { .. })
        ));
        assert!(matches!(
            m.add(1, 0, &DMatrix::zeros(2, 11)),
            Err(CholeskyError::BlockShape { .. })
        ));
    }
}

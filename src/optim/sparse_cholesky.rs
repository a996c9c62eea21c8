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
//!   (the neighbours of a node when it is eliminated); the elimination tree is then
//!   postordered (the same fill, Liu 1990), so that related columns are consecutive;
//! - supernodes: consecutive block columns with (nearly) the same pattern below the diagonal
//!   share one dense panel (fundamental supernodes, Liu, Ng & Peyton 1993, relaxed to at most
//!   25% explicit zeros as CHOLMOD does); on a dense-ish graph minimum degree leaves a dense
//!   trailing clique, which becomes one wide supernode;
//! - numeric factorisation: right-looking, supernode by supernode: the diagonal block is
//!   factorised densely (in the panel when narrow, by the blocked [`super::cholesky`] when
//!   wide), the blocks below solved against it, and the panel's outer product subtracted from
//!   the later supernodes by GEMM (matrixmultiply), one per run of target columns, computed
//!   in parallel into buffers and scattered in a fixed order (bit-for-bit reproducible).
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

/// Reorders elimination steps by a postorder of their elimination tree (parent: the first
/// neighbour eliminated after): the same fill (an equivalent ordering, Liu 1990), and each
/// supernode's columns become consecutive.
fn postorder(steps: Vec<(usize, Vec<usize>)>) -> Vec<(usize, Vec<usize>)> {
    let n = steps.len();
    let mut pos = vec![0; n];
    for (k, (v, _)) in steps.iter().enumerate() {
        pos[*v] = k;
    }
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut roots = Vec::new();
    for (k, (_, nbrs)) in steps.iter().enumerate() {
        match nbrs.iter().map(|&o| pos[o]).min() {
            Some(p) => children[p].push(k),
            None => roots.push(k),
        }
    }
    let mut order = Vec::with_capacity(n);
    for r in roots {
        // Iterative depth-first search: (node, next child).
        let mut stack = vec![(r, 0usize)];
        while let Some(&mut (v, ref mut next)) = stack.last_mut() {
            if *next < children[v].len() {
                let c = children[v][*next];
                *next += 1;
                stack.push((c, 0));
            } else {
                order.push(v);
                stack.pop();
            }
        }
    }
    let mut steps: Vec<Option<(usize, Vec<usize>)>> = steps.into_iter().map(Some).collect();
    order.into_iter().filter_map(|k| steps[k].take()).collect()
}

/// A fill-reducing ordering of the graph's nodes (minimum degree): `perm[new] = old`.
pub fn minimum_degree(n: usize, edges: &[(usize, usize)]) -> Vec<usize> {
    postorder(eliminate(n, edges, None))
        .into_iter()
        .map(|(v, _)| v)
        .collect()
}

/// A supernode: consecutive block columns of L (new indices `first..end`) with the same
/// pattern below their diagonal, stored as one dense panel: its block rows (its own, then those
/// below, sorted), their row offsets in the panel, the panel height and width.
#[derive(Debug, Clone)]
struct Supernode {
    first: usize,
    end: usize,
    rows: Vec<usize>,
    offsets: Vec<usize>,
    height: usize,
    width: usize,
}

impl Supernode {
    fn offset_of(&self, block: usize) -> Option<usize> {
        self.rows
            .binary_search(&block)
            .ok()
            .map(|k| self.offsets[k])
    }
    fn own(&self) -> usize {
        self.end - self.first
    }
}

/// Diagonal blocks up to this width are factorised inside the panel by the unblocked
/// recurrence; wider ones by the blocked dense code.
const SMALL_PANEL: usize = 48;

/// A supernode's updates run in parallel above this many flops.
const PARALLEL_FLOPS: f64 = 2e6;

/// Largest share of explicit zeros in a relaxed supernode's panel.
const RELAX: f64 = 0.25;

/// The ordering and block pattern of L for one block pattern of A; computed once, reused by
/// every factorisation with that pattern.
#[derive(Debug, Clone)]
pub struct Symbolic {
    sizes: Vec<usize>,
    /// Scalar offsets of the blocks in the original ordering.
    offsets: Vec<usize>,
    perm: Vec<usize>,
    iperm: Vec<usize>,
    /// Scalar offsets of the blocks in the new ordering.
    start: Vec<usize>,
    /// For each block column (new index): its number of blocks in L (with the diagonal).
    col_counts: Vec<Vec<usize>>,
    sn: Vec<Supernode>,
    /// Supernode of each block column, and the column's offset inside it.
    sn_of: Vec<usize>,
    col_offset: Vec<usize>,
    n: usize,
}

impl Symbolic {
    /// Blocks of sizes `sizes`; `pattern` lists the non-zero blocks (i, j) (either triangle,
    /// the diagonal implied). `order` forces an ordering (`perm[new] = old`); `None` takes
    /// minimum degree.
    pub fn new(sizes: &[usize], pattern: &[(usize, usize)], order: Option<&[usize]>) -> Self {
        let nb = sizes.len();
        let steps = postorder(eliminate(nb, pattern, order));
        let perm: Vec<usize> = steps.iter().map(|(v, _)| *v).collect();
        let mut iperm = vec![0; nb];
        for (new, &old) in perm.iter().enumerate() {
            iperm[old] = new;
        }
        let size_new: Vec<usize> = perm.iter().map(|&o| sizes[o]).collect();
        let mut start = Vec::with_capacity(nb);
        let mut at = 0;
        for &s in &size_new {
            start.push(at);
            at += s;
        }
        // Block rows of each column of L (new indices, sorted, the diagonal first).
        let cols: Vec<Vec<usize>> = steps
            .iter()
            .map(|(v, nbrs)| {
                let mut rows: Vec<usize> = nbrs.iter().map(|&o| iperm[o]).collect();
                rows.sort_unstable();
                rows.insert(0, iperm[*v]);
                rows
            })
            .collect();
        // Supernodes: column j joins the supernode ending at j - 1 when j is j - 1's parent
        // and the merged panel's explicit zeros stay below RELAX of it (fundamental supernodes,
        // Liu, Ng & Peyton 1993, have none; relaxed amalgamation as in CHOLMOD, Davis ch. 4).
        let height_below = |j: usize| -> usize { cols[j][1..].iter().map(|&r| size_new[r]).sum() };
        let mut sn: Vec<Supernode> = Vec::new();
        let mut zeros = 0usize;
        for j in 0..nb {
            let mut merge = false;
            if let Some(last) = sn.last() {
                if cols[j - 1].get(1) == Some(&j) {
                    // The supernode's columns gain the rows of j's pattern they lack.
                    let extra = height_below(j) + size_new[j] - height_below(j - 1);
                    let z = zeros + last.width * extra;
                    let w = last.width + size_new[j];
                    let entries = w * (w + 1) / 2 + w * height_below(j);
                    if (z as f64) <= RELAX * entries as f64 {
                        merge = true;
                        zeros = z;
                    }
                }
            }
            match sn.last_mut() {
                Some(last) if merge => {
                    last.end = j + 1;
                    last.width += size_new[j];
                }
                _ => {
                    zeros = 0;
                    sn.push(Supernode {
                        first: j,
                        end: j + 1,
                        rows: Vec::new(),
                        offsets: Vec::new(),
                        height: 0,
                        width: size_new[j],
                    });
                }
            }
        }
        let mut sn_of = vec![0; nb];
        let mut col_offset = vec![0; nb];
        for (k, s) in sn.iter_mut().enumerate() {
            let mut w = 0;
            for j in s.first..s.end {
                sn_of[j] = k;
                col_offset[j] = w;
                w += size_new[j];
            }
            debug_assert_eq!(s.width, w);
            s.rows = (s.first..s.end).collect();
            s.rows.extend_from_slice(&cols[s.end - 1][1..]);
            let mut h = 0;
            for &r in &s.rows {
                s.offsets.push(h);
                h += size_new[r];
            }
            s.height = h;
        }
        let col_counts = cols;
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
            start,
            col_counts,
            sn,
            sn_of,
            col_offset,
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

    /// Number of supernodes.
    pub fn supernodes(&self) -> usize {
        self.sn.len()
    }

    fn size_new(&self, block: usize) -> usize {
        self.sizes[self.perm[block]]
    }

    /// Entries of L (lower triangle, its block columns).
    pub fn nnz(&self) -> usize {
        self.col_counts
            .iter()
            .enumerate()
            .map(|(j, rows)| {
                let w = self.size_new(j);
                let h: usize = rows.iter().map(|&r| self.size_new(r)).sum();
                w * (w + 1) / 2 + (h - w) * w
            })
            .sum()
    }

    /// Floating-point operations of one numeric factorisation (Davis ch. 4: sum over the
    /// columns of the squared column counts), and of a dense one (n^3 / 3).
    pub fn flops(&self) -> (f64, f64) {
        let sparse = self
            .col_counts
            .iter()
            .enumerate()
            .map(|(j, rows)| {
                let w = self.size_new(j) as f64;
                let h = rows[1..].iter().map(|&r| self.size_new(r)).sum::<usize>() as f64;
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
                .sn
                .iter()
                .map(|s| DMatrix::zeros(s.height, s.width))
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
        let outside = CholeskyError::OutsidePattern {
            row: i,
            col: j,
            blocks: nb,
        };
        if s.col_counts[c].binary_search(&r).is_err() {
            return Err(outside);
        }
        let sn = &s.sn[s.sn_of[c]];
        let Some(off) = sn.offset_of(r) else {
            return Err(outside);
        };
        let c0 = s.col_offset[c];
        let panel = &mut self.panels[s.sn_of[c]];
        for cc in 0..m.ncols() {
            for rr in 0..m.nrows() {
                if transpose {
                    panel[(off + cc, c0 + rr)] += m[(rr, cc)];
                } else {
                    panel[(off + rr, c0 + cc)] += m[(rr, cc)];
                }
            }
        }
        Ok(())
    }

    /// Factorises in place, supernode by supernode (right-looking); bit-for-bit reproducible
    /// whatever the thread count.
    pub fn factor(&mut self) -> Result<(), CholeskyError> {
        let s = self.sym;
        for si in 0..s.sn.len() {
            let sn = &s.sn[si];
            let (w, hgt) = (sn.width, sn.height);
            let pivot0 = s.start[sn.first];
            let (left, right) = self.panels.split_at_mut(si + 1);
            let p = &mut left[si];
            if w <= SMALL_PANEL {
                factor_panel(p, pivot0)?;
            } else {
                // Golub & Van Loan alg. 4.2.1 in blocks on the diagonal block, in place, then
                // L21 = A21 L11^-T by a blocked triangular solve.
                if !crate::optim::cholesky::factor_view(&mut p.view_mut((0, 0), (w, w))) {
                    return Err(CholeskyError::NotPositiveDefinite {
                        pivot: pivot0,
                        value: f64::NAN,
                    });
                }
                if hgt > w {
                    solve_below(p, w);
                }
            }
            // Outer-product update of the later supernodes: A_pq -= L_p L_q^T for the block
            // rows p >= q below the diagonal, by runs of rows q that are consecutive columns
            // of one target supernode: one GEMM per run into its own buffer (in parallel when
            // the work is worth it), then scattered in order, so bit-for-bit reproducible.
            let nrows = sn.rows.len();
            let off = |k: usize| if k < nrows { sn.offsets[k] } else { hgt };
            let mut runs: Vec<(usize, usize)> = Vec::new();
            let mut k = sn.own();
            while k < nrows {
                let t = s.sn_of[sn.rows[k]];
                let mut e = k + 1;
                while e < nrows && sn.rows[e] == sn.rows[e - 1] + 1 && s.sn_of[sn.rows[e]] == t {
                    e += 1;
                }
                runs.push((k, e));
                k = e;
            }
            let panel: &DMatrix<f64> = p;
            let product = |&(k, e): &(usize, usize)| -> Vec<f64> {
                let (r0, wrun) = (off(k), off(e) - off(k));
                let hrest = hgt - r0;
                let mut buf = vec![0.0; hrest * wrun];
                let (rs, cs) = (panel.strides().0 as isize, panel.strides().1 as isize);
                // SAFETY: both operands lie inside the panel (rows r0.., columns ..w; strides
                // from nalgebra) and the buffer is hrest x wrun, column-major.
                unsafe {
                    let base = panel.as_ptr().offset(r0 as isize * rs);
                    matrixmultiply::dgemm(
                        hrest,
                        w,
                        wrun,
                        1.0,
                        base,
                        rs,
                        cs,
                        base,
                        cs,
                        rs,
                        0.0,
                        buf.as_mut_ptr(),
                        1,
                        hrest as isize,
                    );
                }
                buf
            };
            let below = (hgt - w) as f64;
            let products: Vec<Vec<f64>> = if below * below * w as f64 > PARALLEL_FLOPS {
                use rayon::prelude::*;
                runs.par_iter().map(product).collect()
            } else {
                runs.iter().map(product).collect()
            };
            for (&(k, e), buf) in runs.iter().zip(&products) {
                let q0 = sn.rows[k];
                let t = s.sn_of[q0];
                let (r0, wrun) = (off(k), off(e) - off(k));
                let hrest = hgt - r0;
                let tsn = &s.sn[t];
                let target = &mut right[t - si - 1];
                let c0 = s.col_offset[q0];
                for m in k..nrows {
                    let pb = sn.rows[m];
                    let Some(toff) = tsn.offset_of(pb) else {
                        // The symbolic factorisation puts every such block in the target.
                        return Err(CholeskyError::OutsidePattern {
                            row: pb,
                            col: q0,
                            blocks: s.sizes.len(),
                        });
                    };
                    let (b0, sp) = (off(m) - r0, s.size_new(pb));
                    for c in 0..wrun {
                        let src = &buf[c * hrest + b0..c * hrest + b0 + sp];
                        let mut dst = target.view_mut((toff, c0 + c), (sp, 1));
                        for (d, v) in dst.iter_mut().zip(src) {
                            *d -= v;
                        }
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
        let mut y = DVector::<f64>::zeros(s.n);
        for (j, &old) in s.perm.iter().enumerate() {
            let (o, k) = (s.offsets[old], s.sizes[old]);
            y.rows_mut(s.start[j], k).copy_from(&b.rows(o, k));
        }
        // Forward: L z = y.
        for (si, sn) in s.sn.iter().enumerate() {
            let p = &self.panels[si];
            let (w, y0) = (sn.width, s.start[sn.first]);
            // Column-oriented (contiguous in the column-major panel).
            for c in 0..w {
                let v = y[y0 + c] / p[(c, c)];
                y[y0 + c] = v;
                if v != 0.0 {
                    let col = p.column(c);
                    for r in c + 1..w {
                        y[y0 + r] -= col[r] * v;
                    }
                }
            }
            let yj: DVector<f64> = y.rows(y0, w).into_owned();
            for (k, &r) in sn.rows.iter().enumerate().skip(sn.own()) {
                let sr = s.size_new(r);
                let upd = p.view((sn.offsets[k], 0), (sr, w)) * &yj;
                let mut t = y.rows_mut(s.start[r], sr);
                t -= upd;
            }
        }
        // Backward: L^T x = z.
        for (si, sn) in s.sn.iter().enumerate().rev() {
            let p = &self.panels[si];
            let (w, y0) = (sn.width, s.start[sn.first]);
            let mut acc: DVector<f64> = y.rows(y0, w).into_owned();
            for (k, &r) in sn.rows.iter().enumerate().skip(sn.own()) {
                let sr = s.size_new(r);
                let yr: DVectorView<f64> = y.rows(s.start[r], sr);
                acc -= p.view((sn.offsets[k], 0), (sr, w)).tr_mul(&yr);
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
            x.rows_mut(o, k).copy_from(&y.rows(s.start[j], k));
        }
        Ok(x)
    }
}

/// L21 = A21 L11^-T in place for a panel whose first `w` rows hold L11 (lower triangle): in
/// column blocks, each first updated by the blocks left of it (GEMM), then solved against
/// its small diagonal block (Golub & Van Loan sec. 3.1.4, by blocks).
fn solve_below(p: &mut DMatrix<f64>, w: usize) {
    let h = p.nrows() - w;
    let (rs, cs) = (p.strides().0 as isize, p.strides().1 as isize);
    let mut k = 0;
    while k < w {
        let bw = SMALL_PANEL.min(w - k);
        if k > 0 {
            let base = p.as_mut_ptr();
            // SAFETY: A = rows w.., columns ..k; B^T = rows k..k+bw, columns ..k; C = rows
            // w.., columns k..k+bw: inside the panel, and C overlaps neither A nor B.
            unsafe {
                matrixmultiply::dgemm(
                    h,
                    k,
                    bw,
                    -1.0,
                    base.offset(w as isize * rs),
                    rs,
                    cs,
                    base.offset(k as isize * rs),
                    cs,
                    rs,
                    1.0,
                    base.offset(w as isize * rs + k as isize * cs),
                    rs,
                    cs,
                );
            }
        }
        // X L_kk^T = B, column by column of X.
        for c in k..k + bw {
            for q in k..c {
                let l = p[(c, q)];
                if l != 0.0 {
                    for r in w..w + h {
                        let v = p[(r, q)];
                        p[(r, c)] -= v * l;
                    }
                }
            }
            let inv = 1.0 / p[(c, c)];
            for r in w..w + h {
                p[(r, c)] *= inv;
            }
        }
        k += bw;
    }
}

/// Unblocked Cholesky of a narrow panel's diagonal block and, by the same recurrence, the
/// blocks below it (L21 = A21 L11^-T); Golub & Van Loan alg. 4.2.2.
fn factor_panel(p: &mut DMatrix<f64>, pivot0: usize) -> Result<(), CholeskyError> {
    let (hgt, w) = (p.nrows(), p.ncols());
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
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn u(a: u64, b: u64) -> f64 {
        crate::util::hash::unit(a, b)
    }

    /// The first row of each block of `sizes`.
    fn offsets_of(sizes: &[usize]) -> Vec<usize> {
        sizes
            .iter()
            .scan(0, |next, &s| {
                let first = *next;
                *next += s;
                Some(first)
            })
            .collect()
    }

    /// A random SPD block-sparse matrix: blocks of `sizes`, the given pattern, dense copy.
    fn random_spd(sizes: &[usize], pattern: &[(usize, usize)], seed: u64) -> DMatrix<f64> {
        let offsets = offsets_of(sizes);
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
        let offsets = offsets_of(sizes);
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
        assert_eq!(md.nnz(), 6 * nb + 9 * (nb - 1));
        assert_eq!(nat.nnz(), 6 * nb + 9 * nb * (nb - 1) / 2);
        // Random banded patterns: a permutation every time.
        for seed in 0..5 {
            let p = banded_pattern(40, 3, seed);
            let perm = minimum_degree(40, &p);
            let mut s = perm.clone();
            s.sort_unstable();
            assert_eq!(s, (0..40).collect::<Vec<_>>());
        }
    }

    /// Factorises a random SPD matrix of the pattern and checks the solution and the factor
    /// against the dense code.
    fn check(
        sizes: &[usize],
        pattern: &[(usize, usize)],
        order: Option<&[usize]>,
        seed: u64,
    ) -> Symbolic {
        let a = random_spd(sizes, pattern, seed);
        let n = a.nrows();
        let b = DVector::<f64>::from_fn(n, |i, _| u(seed + 100, i as u64) - 0.5);
        let sym = Symbolic::new(sizes, pattern, order);
        assert_eq!(sym.dim(), n);
        let mut m = fill(&sym, &a, sizes, pattern);
        m.factor().unwrap();
        let x = m.solve(&b).unwrap();
        let reference = crate::optim::cholesky::solve(a.clone(), &b).unwrap();
        let rel = (&x - &reference).norm() / reference.norm();
        assert!(rel < 1e-9, "seed {seed}: relative difference {rel}");
        assert!((&a * &x - &b).norm() < 1e-9 * b.norm());
        // The factor itself: L L^T = P A P^T.
        let mut l = DMatrix::<f64>::zeros(n, n);
        let starts = sym.start.clone();
        for (si, sn) in sym.sn.iter().enumerate() {
            let c0 = starts[sn.first];
            for (k, &r) in sn.rows.iter().enumerate() {
                let sr = sizes[sym.perm[r]];
                l.view_mut((starts[r], c0), (sr, sn.width))
                    .copy_from(&m.panels[si].view((sn.offsets[k], 0), (sr, sn.width)));
            }
        }
        let l = l.lower_triangle();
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
        assert!(crate::optim::cholesky::factor(&mut dense_l));
        let dense_l = dense_l.lower_triangle();
        let rel = (&l - &dense_l).norm() / dense_l.norm();
        assert!(rel < 1e-9, "seed {seed}: factor differs by {rel}");
        sym
    }

    #[test]
    fn agrees_with_the_dense_factorisation() {
        let mut wide_with_below = false;
        for (seed, nb, band) in [
            (1u64, 12usize, 2usize),
            (2, 40, 4),
            (3, 25, 24),
            (4, 1, 0),
            (5, 30, 12),
            (6, 60, 20),
        ] {
            let mut sizes = vec![11; nb];
            // A trailing small block coupled to everything (the distortion parameters).
            sizes.push(2);
            let mut pattern = banded_pattern(nb, band, seed);
            for i in 0..nb {
                pattern.push((nb, i));
            }
            let sym = check(&sizes, &pattern, None, seed);
            wide_with_below |= sym
                .sn
                .iter()
                .any(|s| s.width > SMALL_PANEL && s.height > s.width);
        }
        // A clique of 7 blocks coupled to the last two of a chain, in natural order: one wide
        // supernode (77 columns) with blocks below it.
        let sizes = vec![11; 12];
        let mut pattern = Vec::new();
        for i in 0..7 {
            for j in 0..i {
                pattern.push((i, j));
            }
            pattern.push((10, i));
            pattern.push((11, i));
        }
        for i in 7..11 {
            pattern.push((i + 1, i));
        }
        let natural: Vec<usize> = (0..12).collect();
        let sym = check(&sizes, &pattern, Some(&natural), 7);
        wide_with_below |= sym
            .sn
            .iter()
            .any(|s| s.width > SMALL_PANEL && s.height > s.width);
        assert!(
            wide_with_below,
            "no case took the wide-supernode path with blocks below"
        );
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

    #[test]
    fn the_factor_is_identical_whatever_the_thread_count() {
        let nb = 60;
        let sizes = vec![11; nb];
        let pattern = banded_pattern(nb, 25, 11);
        let a = random_spd(&sizes, &pattern, 11);
        let b = DVector::<f64>::from_fn(a.nrows(), |i, _| u(3, i as u64) - 0.5);
        let sym = Symbolic::new(&sizes, &pattern, None);
        // The parallel update path is taken.
        assert!(sym.sn.iter().any(|s| {
            let h = (s.height - s.width) as f64;
            h * h * s.width as f64 > PARALLEL_FLOPS
        }));
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut m = fill(&sym, &a, &sizes, &pattern);
                m.factor().unwrap();
                m.solve(&b).unwrap()
            })
        };
        let one = run(1);
        assert_eq!(one, run(2));
        assert_eq!(one, run(3));
    }
}

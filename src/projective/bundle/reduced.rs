//! The reduced camera system of the projective bundle adjustment: each linearisation's
//! analytic Jacobians and point blocks (V_j, W_j, in parallel chunks summed in order), the
//! Schur complement over the points (H&Z A6.3) into the cameras' (and distortion's) normal
//! equations, their dense or block-sparse Cholesky solve, whichever needs less work for the
//! camera graph, and the points' back-substitution; as a problem of the crate's
//! Levenberg-Marquardt driver ([`crate::optim::Problem`]).

use crate::geometry::tangent_basis;
use crate::optim::sparse_cholesky::{CholeskyError, SparseCholesky, Symbolic};
use crate::projective::distortion::RadialDistortion;
use nalgebra::{DMatrix, DVector, Matrix3, Matrix3x4, SMatrix, SVector, Vector4};
use rayon::prelude::*;
use std::cell::Cell;
use std::time::Instant;

use super::{
    cost_of, weight, BundleOptions, BundleProfile, Obs, Problem, RcsSolver, SolverChoice,
    SolverRule,
};

/// Chunks of points whose Schur contributions are summed separately (in parallel).
pub(super) const SCHUR_CHUNKS: usize = 4;

/// Chunks of points whose Jacobians and camera terms are formed separately (in parallel).
pub(super) const LIN_CHUNKS: usize = 8;

/// The sparse factorisation is taken when its flop count times this is below the dense one's:
/// per flop it runs 1.1 (one wide supernode) to 1.6 times slower than the dense code on
/// camera graphs of middling density, so it wins below ~0.65 of the dense flops (measured
/// with `armcal-bench cholesky`; see the README).
pub(super) const SPARSE_FLOP_COST: f64 = 1.5;

/// Below this order the dense factorisation is always taken (it costs microseconds).
pub(super) const SPARSE_MIN_DIM: usize = 100;

pub(super) type Mat11 = SMatrix<f64, 11, 11>;

pub(super) type Mat11x3 = SMatrix<f64, 11, 3>;

pub(super) type Mat2x11 = SMatrix<f64, 2, 11>;

pub(super) type Mat2x3 = SMatrix<f64, 2, 3>;

pub(super) struct Lin {
    pub(super) r: [f64; 2],
    pub(super) w: f64,
    pub(super) jc: Mat2x11,
    pub(super) jp: Mat2x3,
    pub(super) jk: SMatrix<f64, 2, 2>,
}

/// A reduced camera system of one pattern, dense or block-sparse, to be filled by blocks.
pub(super) enum Rcs<'a> {
    Dense(DMatrix<f64>),
    Sparse(SparseCholesky<'a>),
}

impl Rcs<'_> {
    /// Adds `m` to block (i, j) (block indices: free cameras, then the distortion block) and,
    /// for the dense matrix, its transpose to (j, i) when i != j.
    fn add<R: nalgebra::Dim, C: nalgebra::Dim, S: nalgebra::RawStorage<f64, R, C>>(
        &mut self,
        i: usize,
        j: usize,
        m: &nalgebra::Matrix<f64, R, C, S>,
    ) -> Result<(), CholeskyError> {
        match self {
            Rcs::Dense(s) => {
                let (ri, cj) = (11 * i, 11 * j);
                for c in 0..m.ncols() {
                    for r in 0..m.nrows() {
                        s[(ri + r, cj + c)] += m[(r, c)];
                        if i != j {
                            s[(cj + c, ri + r)] += m[(r, c)];
                        }
                    }
                }
                Ok(())
            }
            Rcs::Sparse(f) => f.add(i, j, m),
        }
    }

    fn solve(self, rhs: &DVector<f64>) -> Result<DVector<f64>, CholeskyError> {
        match self {
            Rcs::Dense(s) => {
                crate::optim::cholesky::solve(s, rhs).ok_or(CholeskyError::NotPositiveDefinite {
                    pivot: 0,
                    value: f64::NAN,
                })
            }
            Rcs::Sparse(mut f) => {
                f.factor()?;
                f.solve(rhs)
            }
        }
    }
}

/// block -= e wc^T for 11x3 factors (the Schur complement's inner kernel), column by column
/// of the block so that the compiler vectorises it.
#[inline(always)]
pub(super) fn sub_outer(block: &mut Mat11, e: &Mat11x3, wc: &Mat11x3) {
    let (e, w) = (e.as_slice(), wc.as_slice());
    for (j, col) in block.as_mut_slice().chunks_exact_mut(11).enumerate() {
        let (w0, w1, w2) = (w[j], w[j + 11], w[j + 22]);
        for (i, b) in col.iter_mut().enumerate() {
            *b -= e[i] * w0 + e[i + 11] * w1 + e[i + 22] * w2;
        }
    }
}

/// The point terms of the normal equations, which do not depend on the damping: V_j = J_p^T
/// J_p, g_j = J_p^T r, W_ij = J_c^T J_p per free camera, and the distortion's J_k^T J_p.
#[derive(Debug, PartialEq)]
pub(super) struct PointTerms {
    pub(super) v: Matrix3<f64>,
    pub(super) g: SVector<f64, 3>,
    pub(super) rows: Vec<(usize, Mat11x3)>,
    pub(super) wg: Mat2x3,
}

/// The damping at which no step of use is left: a step refused there ends the adjustment.
pub(super) const MAX_LAMBDA: f64 = 1e10;

/// What the adjustment moves: the cameras, the points and the distortion.
#[derive(Clone)]
pub(super) struct State {
    pub(super) cams: Vec<Matrix3x4<f64>>,
    pub(super) points: Vec<Vector4<f64>>,
    pub(super) distortion: RadialDistortion,
}

/// The camera terms of the normal equations, summed over a camera's observations: U_c, g_c and
/// the distortion's coupling J_k^T J_c.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct CamTerms {
    pub(super) u: Mat11,
    pub(super) g: SVector<f64, 11>,
    pub(super) uk: SMatrix<f64, 2, 11>,
}

impl CamTerms {
    pub(super) fn zero() -> CamTerms {
        CamTerms {
            u: Mat11::zeros(),
            g: SVector::zeros(),
            uk: SMatrix::zeros(),
        }
    }
}

/// One linearisation: the tangent bases it was taken in, the point and camera terms, and the
/// distortion's block and gradient.
pub(super) struct Linearisation {
    pub(super) cam_bases: Vec<SMatrix<f64, 12, 11>>,
    pub(super) pt_bases: Vec<SMatrix<f64, 4, 3>>,
    pub(super) terms: Vec<PointTerms>,
    pub(super) cam_terms: Vec<CamTerms>,
    pub(super) ug: SMatrix<f64, 2, 2>,
    pub(super) gg: SVector<f64, 2>,
}

/// One step, in the ambient coordinates: each camera's change (zero for a fixed one), each
/// point's change (`None`: its block could not be inverted; it is only renormalised), the
/// distortion's, and the norm of the tangent step.
pub(super) struct Step {
    pub(super) cams: Vec<Matrix3x4<f64>>,
    pub(super) points: Vec<Option<Vector4<f64>>>,
    pub(super) dk: SVector<f64, 2>,
    pub(super) norm: f64,
}

/// What stays fixed through one adjustment: the observations, their grouping by point, the
/// pattern of the reduced camera system and its factorisation.
pub(super) struct Plan<'a> {
    pub(super) obs: &'a [Obs],
    pub(super) o: &'a BundleOptions,
    pub(super) by_point: Vec<Vec<usize>>,
    /// Each camera's index among the free ones (`usize::MAX`: fixed).
    pub(super) slot: Vec<usize>,
    pub(super) free: usize,
    /// Distortion parameters estimated (0 or 2).
    pub(super) nk: usize,
    /// Order of the reduced camera system.
    pub(super) n: usize,
    /// The camera pairs (a <= c) sharing a point, and every (a, a): the non-zero blocks of
    /// the Schur complement, in sorted order, with a dense lookup table.
    pub(super) pairs: Vec<(usize, usize)>,
    pub(super) pair_at: Vec<u32>,
    pub(super) symbolic: Symbolic,
    pub(super) choice: SolverChoice,
}

/// The bundle adjustment as a least-squares problem of [`crate::optim`]: its plan, and what
/// the evaluations leave for the report (the phases' wall time, the first and latest RMS, px).
pub(super) struct Adjustment<'a> {
    pub(super) plan: Plan<'a>,
    pub(super) profile: Cell<BundleProfile>,
    pub(super) first_rms: Cell<Option<f64>>,
    pub(super) last_rms: Cell<f64>,
}

impl<'a> Plan<'a> {
    pub(super) fn new(problem: &'a Problem, npt: usize, o: &'a BundleOptions) -> Plan<'a> {
        let ncam = problem.fixed.len();
        let mut slot = vec![usize::MAX; ncam];
        let mut free = 0;
        for (s, &fixed) in slot.iter_mut().zip(&problem.fixed) {
            if !fixed {
                *s = free;
                free += 1;
            }
        }
        let nk = if problem.estimate_distortion { 2 } else { 0 };
        let n = 11 * free + nk;
        let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); npt];
        for (k, ob) in problem.obs.iter().enumerate() {
            by_point[ob.point].push(k);
        }
        let mut pair_set: std::collections::BTreeSet<(usize, usize)> =
            (0..free).map(|f| (f, f)).collect();
        for obs_of in &by_point {
            let cams: Vec<usize> = obs_of
                .iter()
                .map(|&k| slot[problem.obs[k].cam])
                .filter(|&s| s != usize::MAX)
                .collect();
            for &a in &cams {
                for &c in &cams {
                    if a < c {
                        pair_set.insert((a, c));
                    }
                }
            }
        }
        let pairs: Vec<(usize, usize)> = pair_set.into_iter().collect();
        let mut pair_at = vec![u32::MAX; free * free];
        for (k, &(a, c)) in pairs.iter().enumerate() {
            pair_at[a * free + c] = k as u32;
        }
        // Dense or sparse Cholesky, by the work of each (see SPARSE_FLOP_COST).
        let mut sizes = vec![11; free];
        let mut pattern: Vec<(usize, usize)> = pairs
            .iter()
            .filter(|(a, c)| a != c)
            .map(|&(a, c)| (c, a))
            .collect();
        if nk > 0 {
            sizes.push(2);
            pattern.extend((0..free).map(|f| (free, f)));
        }
        let symbolic = Symbolic::new(&sizes, &pattern, None);
        let (sparse_flops, dense_flops) = symbolic.flops();
        let solver = match o.rcs_solver {
            SolverRule::Auto => {
                if n >= SPARSE_MIN_DIM && sparse_flops * SPARSE_FLOP_COST < dense_flops {
                    RcsSolver::Sparse
                } else {
                    RcsSolver::Dense
                }
            }
            SolverRule::Dense => RcsSolver::Dense,
            SolverRule::Sparse => RcsSolver::Sparse,
        };
        let choice = SolverChoice {
            solver,
            dim: n,
            fill: symbolic.nnz() as f64 / (n * (n + 1) / 2).max(1) as f64,
            sparse_flops,
            dense_flops,
        };
        Plan {
            obs: &problem.obs,
            o,
            by_point,
            slot,
            free,
            nk,
            n,
            pairs,
            pair_at,
            symbolic,
            choice,
        }
    }

    /// The Jacobians of observation `k` at `state`; not stored (at 50k points they would be
    /// ~100 MB a linearisation), but folded into the point and camera terms as they come.
    #[inline(always)]
    pub(super) fn lin_of(
        &self,
        state: &State,
        bases: (&[SMatrix<f64, 12, 11>], &[SMatrix<f64, 4, 3>]),
        k: usize,
    ) -> Option<Lin> {
        let ob = &self.obs[k];
        let (p, s) = (&state.cams[ob.cam], &state.points[ob.point]);
        let h = p * s;
        if h.z.abs() < 1e-300 {
            return None;
        }
        let (u, v) = (h.x / h.z, h.y / h.z);
        let xu = state.distortion.undistort(ob.x);
        let r = [u - xu[0], v - xu[1]];
        let (_, w) = weight(self.o.loss, self.o.loss_scale, r[0] * r[0] + r[1] * r[1]);
        // d(u, v) / d(P entries, row-major).
        let mut jfull = SMatrix::<f64, 2, 12>::zeros();
        for c in 0..4 {
            jfull[(0, c)] = s[c] / h.z;
            jfull[(0, 8 + c)] = -u * s[c] / h.z;
            jfull[(1, 4 + c)] = s[c] / h.z;
            jfull[(1, 8 + c)] = -v * s[c] / h.z;
        }
        // A camera held still needs no Jacobian (nor its tangent basis, left zero).
        let jc = if self.slot[ob.cam] == usize::MAX {
            SMatrix::<f64, 2, 11>::zeros()
        } else {
            jfull * bases.0[ob.cam]
        };
        let mut js = SMatrix::<f64, 2, 4>::zeros();
        for c in 0..4 {
            js[(0, c)] = (p[(0, c)] - u * p[(2, c)]) / h.z;
            js[(1, c)] = (p[(1, c)] - v * p[(2, c)]) / h.z;
        }
        let jp = js * bases.1[ob.point];
        let dk = state.distortion.jacobian(ob.x);
        let jk = SMatrix::<f64, 2, 2>::new(-dk[0][0], -dk[0][1], -dk[1][0], -dk[1][1]);
        Some(Lin { r, w, jc, jp, jk })
    }
}

impl Adjustment<'_> {
    /// Adds the time since `since` to one phase of the profile.
    pub(super) fn time(&self, phase: fn(&mut BundleProfile) -> &mut f64, since: Instant) {
        let mut p = self.profile.get();
        *phase(&mut p) += since.elapsed().as_secs_f64();
        self.profile.set(p);
    }
}

impl crate::optim::Problem for Adjustment<'_> {
    type State = State;
    type Normal = Linearisation;
    type Step = Step;

    /// Half the (robustified) sum of squared residuals; the plain RMS is kept aside.
    fn cost(&self, state: &State) -> f64 {
        let t = Instant::now();
        let plan = &self.plan;
        let (cost, rms) = cost_of(
            plan.obs,
            (&state.cams, &state.points, &state.distortion),
            plan.o,
        );
        if self.first_rms.get().is_none() {
            self.first_rms.set(Some(rms));
        }
        self.last_rms.set(rms);
        self.time(|p| &mut p.cost, t);
        cost
    }

    fn linearise(&self, state: &State) -> Linearisation {
        let plan = &self.plan;
        let t = Instant::now();
        let (ncam, npt) = (state.cams.len(), state.points.len());
        let (cam_bases, pt_bases) = tangent_bases(plan, state);
        // One pass over the points, in a fixed number of chunks (parallel): each point's
        // terms, and the camera terms summed per chunk, then over the chunks in order:
        // deterministic whatever the thread count.
        let chunk = npt.div_ceil(LIN_CHUNKS).max(1);
        let parts: Vec<ChunkTerms> = (0..LIN_CHUNKS)
            .into_par_iter()
            .map(|ci| {
                let (lo, hi) = ((ci * chunk).min(npt), ((ci + 1) * chunk).min(npt));
                linearise_chunk(plan, state, (&cam_bases, &pt_bases), lo..hi)
            })
            .collect();
        let mut lin = Linearisation {
            cam_bases,
            pt_bases,
            terms: Vec::with_capacity(npt),
            cam_terms: vec![CamTerms::zero(); ncam],
            ug: SMatrix::zeros(),
            gg: SVector::zeros(),
        };
        for (pts, cams, kk, gk) in parts {
            lin.terms.extend(pts);
            for (acc, c) in lin.cam_terms.iter_mut().zip(&cams) {
                acc.u += c.u;
                acc.g += c.g;
                acc.uk += c.uk;
            }
            lin.ug += kk;
            lin.gg += gk;
        }
        self.time(|p| &mut p.linearise, t);
        lin
    }

    fn solve(&self, lin: &Linearisation, lambda: f64) -> Option<Step> {
        let plan = &self.plan;
        let t = Instant::now();
        let (free, nk, n) = (plan.free, plan.nk, plan.n);
        let g0 = 11 * free;
        let (reduced, vinv) = plan.reduce(lin, lambda);
        let (blocks, cam_global, global, rhs) = reduced;
        let mut rcs = match plan.choice.solver {
            RcsSolver::Dense => Rcs::Dense(DMatrix::zeros(n, n)),
            RcsSolver::Sparse => Rcs::Sparse(plan.symbolic.zeros()),
        };
        let mut filled: Result<(), CholeskyError> = Ok(());
        for (&(a, c), b) in plan.pairs.iter().zip(&blocks) {
            filled = filled.and_then(|_| rcs.add(a, c, b));
        }
        if nk > 0 {
            for (f, b) in cam_global.iter().enumerate() {
                filled = filled.and_then(|_| rcs.add(f, free, b));
            }
            filled = filled.and_then(|_| rcs.add(free, free, &global));
        }
        self.time(|p| &mut p.schur, t);
        let t = Instant::now();
        let solved = filled.and_then(|_| rcs.solve(&rhs));
        self.time(|p| &mut p.factor, t);
        let dy = solved.ok()?;
        let t = Instant::now();
        // Back-substitution.
        let dcam = |f: usize| -> SVector<f64, 11> { dy.fixed_rows::<11>(11 * f).into_owned() };
        let dk = if nk > 0 {
            SVector::<f64, 2>::new(dy[g0], dy[g0 + 1])
        } else {
            SVector::zeros()
        };
        let points: Vec<Option<Vector4<f64>>> = (0..lin.terms.len())
            .into_par_iter()
            .map(|j| {
                let vinv = vinv[j]?;
                let b = &lin.terms[j];
                let mut acc = b.g + b.wg.transpose() * dk;
                for (f, w) in &b.rows {
                    acc += w.transpose() * dcam(*f);
                }
                let dp = -(vinv * acc);
                Some(lin.pt_bases[j] * dp)
            })
            .collect();
        let cams: Vec<Matrix3x4<f64>> = (0..plan.slot.len())
            .map(|c| {
                let d = if plan.slot[c] == usize::MAX {
                    SVector::<f64, 12>::zeros()
                } else {
                    lin.cam_bases[c] * dcam(plan.slot[c])
                };
                Matrix3x4::from_row_slice(d.as_slice())
            })
            .collect();
        self.time(|p| &mut p.back, t);
        Some(Step {
            cams,
            points,
            dk,
            norm: dy.norm(),
        })
    }

    fn apply(&self, state: &State, step: &Step) -> State {
        let t = Instant::now();
        let points = state
            .points
            .par_iter()
            .zip(&step.points)
            .map(|(s, d)| match d {
                Some(d) => {
                    let s = s + d;
                    s / s.norm()
                }
                None => s / s.norm(),
            })
            .collect();
        let cams = state
            .cams
            .iter()
            .zip(&step.cams)
            .map(|(p, d)| {
                let p = p + d;
                p / p.norm()
            })
            .collect();
        let mut distortion = state.distortion;
        distortion.k1 += step.dk[0];
        distortion.k2 += step.dk[1];
        self.time(|p| &mut p.back, t);
        State {
            cams,
            points,
            distortion,
        }
    }

    fn step_norm(&self, step: &Step) -> f64 {
        step.norm
    }
}

/// The reduced camera system of one damping: its blocks (in the order of `pairs`), the
/// cameras' coupling to the distortion, the distortion's block, and the right-hand side.
pub(super) type Reduced = (
    Vec<Mat11>,
    Vec<SMatrix<f64, 11, 2>>,
    SMatrix<f64, 2, 2>,
    DVector<f64>,
);

impl Plan<'_> {
    /// Eliminates the points (H&Z A6.3): each point's damped block is inverted, and its
    /// contribution W_j V_j^-1 W_j^T to the reduced system accumulated over the camera pairs
    /// that share it, in a fixed number of chunks summed in order: the result depends neither
    /// on the scheduling nor on the thread count (bit-for-bit reproducible runs). Returns the
    /// reduced system and the points' inverted blocks (`None`: singular).
    pub(super) fn reduce(
        &self,
        lin: &Linearisation,
        lambda: f64,
    ) -> (Reduced, Vec<Option<Matrix3<f64>>>) {
        let (free, nk, n) = (self.free, self.nk, self.n);
        let npt = lin.terms.len();
        let g0 = 11 * free;
        let chunk = npt.div_ceil(SCHUR_CHUNKS).max(1);
        let partial: Vec<Partial> = lin
            .terms
            .par_chunks(chunk)
            .map(|part| reduce_chunk(self, part, lambda))
            .collect();
        // Sum of the chunks, in order, with the damped camera blocks.
        let mut blocks = vec![Mat11::zeros(); self.pairs.len()];
        let mut cam_global = vec![SMatrix::<f64, 11, 2>::zeros(); if nk > 0 { free } else { 0 }];
        let mut global = lin.ug;
        for d in 0..nk {
            global[(d, d)] += lambda * global[(d, d)].max(1e-12) + 1e-12;
        }
        let mut rhs = DVector::<f64>::zeros(n);
        for (c, terms) in lin.cam_terms.iter().enumerate() {
            if self.slot[c] == usize::MAX {
                continue;
            }
            let f = self.slot[c];
            let mut b = terms.u;
            for d in 0..11 {
                b[(d, d)] += lambda * b[(d, d)].max(1e-12) + 1e-12;
            }
            blocks[self.pair_at[f * free + f] as usize] += b;
            rhs.fixed_rows_mut::<11>(11 * f).copy_from(&(-terms.g));
            if nk > 0 {
                cam_global[f] += terms.uk.transpose();
            }
        }
        if nk > 0 {
            rhs.fixed_rows_mut::<2>(g0).copy_from(&(-lin.gg));
        }
        let mut vinv: Vec<Option<Matrix3<f64>>> = Vec::with_capacity(npt);
        for acc in partial {
            for (b, p) in blocks.iter_mut().zip(&acc.pairs) {
                *b += p;
            }
            for (b, p) in cam_global.iter_mut().zip(&acc.cam_global) {
                *b += p;
            }
            global += acc.global;
            rhs += acc.rhs;
            vinv.extend(acc.vinv);
        }
        ((blocks, cam_global, global, rhs), vinv)
    }
}

/// The tangent bases of the cameras (the free ones only: a camera held still is never
/// stepped, its basis left zero) and of the points at `state`.
pub(super) type Bases = (Vec<SMatrix<f64, 12, 11>>, Vec<SMatrix<f64, 4, 3>>);

pub(super) fn tangent_bases(plan: &Plan<'_>, state: &State) -> Bases {
    let cam_bases = state
        .cams
        .iter()
        .zip(&plan.slot)
        .map(|(p, &slot)| {
            if slot == usize::MAX {
                return SMatrix::zeros();
            }
            tangent_basis::<12, 11>(&SVector::<f64, 12>::from_row_slice(
                p.transpose().as_slice(),
            ))
        })
        .collect();
    let pt_bases = state.points.par_iter().map(tangent_basis::<4, 3>).collect();
    (cam_bases, pt_bases)
}

/// One chunk's part of a linearisation: each point's terms, and the camera and distortion
/// terms summed over the chunk.
pub(super) type ChunkTerms = (
    Vec<PointTerms>,
    Vec<CamTerms>,
    SMatrix<f64, 2, 2>,
    SVector<f64, 2>,
);

crate::util::simd::wide_kernel!(
    /// The terms of the points `range` (`Adjustment::linearise`), built for the CPU's vector
    /// width ([`crate::util::simd`]).
    pub(super) fn linearise_chunk(
        plan: &Plan<'_>,
        state: &State,
        bases: (&[SMatrix<f64, 12, 11>], &[SMatrix<f64, 4, 3>]),
        range: std::ops::Range<usize>,
    ) -> ChunkTerms = linearise_chunk_body
);

#[inline(always)]
pub(super) fn linearise_chunk_body(
    plan: &Plan<'_>,
    state: &State,
    bases: (&[SMatrix<f64, 12, 11>], &[SMatrix<f64, 4, 3>]),
    range: std::ops::Range<usize>,
) -> ChunkTerms {
    let (ncam, nk) = (state.cams.len(), plan.nk);
    let (lo, hi) = (range.start, range.end);
    let mut cams = vec![CamTerms::zero(); ncam];
    let (mut kk, mut gk) = (SMatrix::<f64, 2, 2>::zeros(), SVector::<f64, 2>::zeros());
    let mut pts = Vec::with_capacity(hi - lo);
    for j in lo..hi {
        let mut t = PointTerms {
            v: Matrix3::zeros(),
            g: SVector::zeros(),
            rows: Vec::with_capacity(plan.by_point[j].len()),
            wg: Mat2x3::zeros(),
        };
        for &k in &plan.by_point[j] {
            let Some(l) = plan.lin_of(state, bases, k) else {
                continue;
            };
            let r = SVector::<f64, 2>::new(l.r[0], l.r[1]);
            let jpw = l.jp.transpose() * l.w;
            t.v += jpw * l.jp;
            t.g += jpw * r;
            let c = plan.obs[k].cam;
            // Terms of a camera held still would never be read.
            let free_cam = plan.slot[c] != usize::MAX;
            if free_cam {
                let jcw = l.jc.transpose() * l.w;
                t.rows.push((plan.slot[c], jcw * l.jp));
                let ct = &mut cams[c];
                ct.u += jcw * l.jc;
                ct.g += jcw * r;
            }
            if nk > 0 {
                let jkw = l.jk.transpose() * l.w;
                t.wg += jkw * l.jp;
                kk += jkw * l.jk;
                gk += jkw * r;
                if free_cam {
                    cams[c].uk += jkw * l.jc;
                }
            }
        }
        pts.push(t);
    }
    (pts, cams, kk, gk)
}

/// One chunk's part of [`Plan::reduce`].
#[derive(Debug, PartialEq)]
pub(super) struct Partial {
    pub(super) pairs: Vec<Mat11>,
    pub(super) cam_global: Vec<SMatrix<f64, 11, 2>>,
    pub(super) global: SMatrix<f64, 2, 2>,
    pub(super) rhs: DVector<f64>,
    pub(super) vinv: Vec<Option<Matrix3<f64>>>,
}

crate::util::simd::wide_kernel!(
    /// The points of one chunk eliminated ([`Plan::reduce`]), built for the CPU's vector width
    /// ([`crate::util::simd`]).
    pub(super) fn reduce_chunk(plan: &Plan<'_>, part: &[PointTerms], lambda: f64) -> Partial = reduce_chunk_body
);

#[inline(always)]
pub(super) fn reduce_chunk_body(plan: &Plan<'_>, part: &[PointTerms], lambda: f64) -> Partial {
    let (free, nk, n) = (plan.free, plan.nk, plan.n);
    let g0 = 11 * free;
    let mut acc = Partial {
        pairs: vec![Mat11::zeros(); plan.pairs.len()],
        cam_global: vec![SMatrix::<f64, 11, 2>::zeros(); if nk > 0 { free } else { 0 }],
        global: SMatrix::<f64, 2, 2>::zeros(),
        rhs: DVector::<f64>::zeros(n),
        vinv: Vec::with_capacity(part.len()),
    };
    for b in part {
        let mut v = b.v;
        for d in 0..3 {
            v[(d, d)] += lambda * v[(d, d)].max(1e-12) + 1e-12;
        }
        let Some(vinv) = v.try_inverse() else {
            acc.vinv.push(None);
            continue;
        };
        acc.vinv.push(Some(vinv));
        let vig = vinv * b.g;
        for (a, wa) in &b.rows {
            let e = wa * vinv;
            for (c, wc) in &b.rows {
                if a <= c {
                    let k = plan.pair_at[a * free + c] as usize;
                    sub_outer(&mut acc.pairs[k], &e, wc);
                }
            }
            let mut rv = acc.rhs.fixed_rows_mut::<11>(11 * a);
            rv += wa * vig;
            if nk > 0 {
                acc.cam_global[*a] -= e * b.wg.transpose();
            }
        }
        if nk > 0 {
            acc.global -= b.wg * vinv * b.wg.transpose();
            let mut rv = acc.rhs.fixed_rows_mut::<2>(g0);
            rv += b.wg * vig;
        }
    }
    acc
}

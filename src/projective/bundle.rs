//! Projective bundle adjustment: Levenberg-Marquardt on the paper's error function (section 2)
//!   f = sum_ij | x_ij - proj(N_i S_j) |^2
//! over all cameras N_i (3x4, unit Frobenius norm: 11 degrees of freedom, updated in the
//! tangent space of the unit sphere) and points S_j (unit 4-vectors: 3 degrees of freedom),
//! optionally with the shared radial distortion of [`super::distortion`] (2 more).
//!
//! Jacobians are analytic and evaluated in parallel (rayon). The normal equations are reduced
//! to the cameras (and distortion) by the Schur complement over the points (H&Z A6.3), and the
//! reduced camera system solved by Cholesky, dense ([`crate::optim::cholesky`]) or block-sparse
//! ([`crate::optim::sparse_cholesky`], minimum-degree ordering of the camera graph), whichever
//! needs less work for the graph at hand (a sequence's graph is banded: sparse wins from a few
//! tens of views; the choice is in the report); the points are recovered by
//! back-substitution. The point blocks V_j, W_j are formed once per linearisation, not per
//! damping trial (only V_j's diagonal moves with lambda). Sums over points run in a fixed
//! number of chunks added in order, so results do not depend on the thread count. Gauge: a
//! projective reconstruction is defined up to a 4x4 homography (15 dof); one camera is fixed (11),
//! and the remaining 4 (the plane at infinity, which images alone do not fix) are kept out of
//! the steps by the Marquardt damping, which never falls below `min_lambda`. An optional robust
//! loss (Huber, Cauchy) reweights the residuals (IRLS). The adjustment is a problem of the
//! crate's one Levenberg-Marquardt driver ([`crate::optim`]), which counts each refused step as
//! an iteration here (a trial costs a Schur complement and a factorisation, as much as a
//! linearisation); it stops on a small relative decrease of the cost, a small step, no decrease
//! at the largest damping, or the iteration cap, and every tried step is in the report.

use std::cell::Cell;
use std::time::Instant;

use nalgebra::{DMatrix, DVector, Matrix3, Matrix3x4, SMatrix, SVector, Vector4};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::optim::sparse_cholesky::{CholeskyError, SparseCholesky, Symbolic};
use crate::optim::{Outcome, Termination};

use super::distortion::RadialDistortion;
use crate::geometry::tangent_basis;

/// Chunks of points whose Schur contributions are summed separately (in parallel).
const SCHUR_CHUNKS: usize = 4;

/// Chunks of points whose Jacobians and camera terms are formed separately (in parallel).
const LIN_CHUNKS: usize = 8;

/// The sparse factorisation is taken when its flop count times this is below the dense one's:
/// per flop it runs 1.1 (one wide supernode) to 1.6 times slower than the dense code on
/// camera graphs of middling density, so it wins below ~0.65 of the dense flops (measured
/// with `armcal-bench cholesky`; see the README).
const SPARSE_FLOP_COST: f64 = 1.5;

/// Below this order the dense factorisation is always taken (it costs microseconds).
const SPARSE_MIN_DIM: usize = 100;

type Mat11 = SMatrix<f64, 11, 11>;
type Mat11x3 = SMatrix<f64, 11, 3>;
type Mat2x11 = SMatrix<f64, 2, 11>;
type Mat2x3 = SMatrix<f64, 2, 3>;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Loss {
    Squared,
    Huber,
    Cauchy,
}

/// Which Cholesky factorisation solves the reduced camera system.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RcsSolver {
    #[default]
    Dense,
    Sparse,
}

/// How the factorisation is chosen: by the work of each (`auto`), or forced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SolverRule {
    #[default]
    Auto,
    Dense,
    Sparse,
}

/// The factorisation that ran, with the figures it was chosen by.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct SolverChoice {
    pub solver: RcsSolver,
    /// Order of the reduced camera system.
    pub dim: usize,
    /// Entries of the sparse factor (after fill) over those of a dense lower triangle.
    pub fill: f64,
    /// Estimated flops of one sparse and one dense factorisation.
    pub sparse_flops: f64,
    pub dense_flops: f64,
}

/// Wall time of the phases, s: linearisation (Jacobians, point and camera terms), Schur
/// complement (point inverses and the reduced system), factorisation and solve,
/// back-substitution and update, cost evaluations.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BundleProfile {
    pub linearise: f64,
    pub schur: f64,
    pub factor: f64,
    pub back: f64,
    pub cost: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BundleOptions {
    pub max_iterations: usize,
    /// Stop when the cost falls by less than this fraction.
    pub function_tolerance: f64,
    /// Stop when the step (parameter norm) is below this.
    pub step_tolerance: f64,
    pub initial_lambda: f64,
    pub min_lambda: f64,
    pub loss: Loss,
    /// Scale of the robust loss, px.
    pub loss_scale: f64,
    /// Dense or sparse Cholesky for the reduced camera system.
    pub rcs_solver: SolverRule,
}

impl Default for BundleOptions {
    fn default() -> Self {
        BundleOptions {
            max_iterations: 60,
            function_tolerance: 1e-6,
            step_tolerance: 1e-12,
            initial_lambda: 1e-4,
            min_lambda: 1e-9,
            loss: Loss::Squared,
            loss_scale: 2.0,
            rcs_solver: SolverRule::Auto,
        }
    }
}

impl BundleOptions {
    /// Checks the options; `key` is where they sit in the config (`projective.bundle`).
    pub fn validate(&self, key: &str) -> Result<(), String> {
        if self.max_iterations == 0 {
            return Err(format!("{key}.max_iterations must be at least 1"));
        }
        let non_negative = |v: f64| v >= 0.0 && v.is_finite();
        if !non_negative(self.function_tolerance) || !non_negative(self.step_tolerance) {
            return Err(format!(
                "{key}.function_tolerance and {key}.step_tolerance must be numbers >= 0"
            ));
        }
        if !(self.min_lambda > 0.0 && self.initial_lambda >= self.min_lambda)
            || !self.initial_lambda.is_finite()
        {
            return Err(format!(
                "{key}.min_lambda must be positive and {key}.initial_lambda at least min_lambda"
            ));
        }
        if !(self.loss_scale > 0.0 && self.loss_scale.is_finite()) {
            return Err(format!("{key}.loss_scale must be a positive number (px)"));
        }
        Ok(())
    }
}

/// One observation: camera, point, measured (distorted) position in px.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obs {
    pub cam: usize,
    pub point: usize,
    pub x: [f64; 2],
}

/// The problem, adjusted in place.
pub struct Problem {
    pub cams: Vec<Matrix3x4<f64>>,
    pub points: Vec<Vector4<f64>>,
    pub obs: Vec<Obs>,
    /// Cameras held fixed (at least one, for the gauge).
    pub fixed: Vec<bool>,
    pub distortion: RadialDistortion,
    pub estimate_distortion: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Iteration {
    pub cost: f64,
    pub rms_px: f64,
    pub lambda: f64,
    pub accepted: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BundleReport {
    pub initial_rms_px: f64,
    pub final_rms_px: f64,
    pub iterations: Vec<Iteration>,
    pub termination: String,
    /// The factorisation of the reduced camera system.
    #[serde(default)]
    pub solver: SolverChoice,
    /// Wall time; not serialised, so artifacts stay identical from run to run.
    #[serde(skip)]
    pub seconds: f64,
    /// Wall time by phase; not serialised either.
    #[serde(skip)]
    pub profile: BundleProfile,
}

fn residual(
    p: &Matrix3x4<f64>,
    s: &Vector4<f64>,
    d: &RadialDistortion,
    x: [f64; 2],
) -> Option<[f64; 2]> {
    let h = p * s;
    if h.z.abs() < 1e-300 {
        return None;
    }
    let u = d.undistort(x);
    Some([h.x / h.z - u[0], h.y / h.z - u[1]])
}

fn weight(loss: Loss, scale: f64, r2: f64) -> (f64, f64) {
    // (rho(s), rho'(s)) for s = |r|^2.
    let d2 = scale * scale;
    match loss {
        Loss::Squared => (r2, 1.0),
        Loss::Huber => {
            if r2 <= d2 {
                (r2, 1.0)
            } else {
                let r = r2.sqrt();
                (2.0 * scale * r - d2, scale / r)
            }
        }
        Loss::Cauchy => (d2 * (1.0 + r2 / d2).ln(), 1.0 / (1.0 + r2 / d2)),
    }
}

/// Half the (robustified) sum of squared residuals of `obs` under `cams`, `points` and
/// `distortion`, and the plain RMS in px.
fn cost_of(
    obs: &[Obs],
    (cams, points, distortion): (&[Matrix3x4<f64>], &[Vector4<f64>], &RadialDistortion),
    o: &BundleOptions,
) -> (f64, f64) {
    // Collected, then summed in order: deterministic whatever the scheduling.
    let terms: Vec<(f64, f64)> = obs
        .par_iter()
        .map(
            |ob| match residual(&cams[ob.cam], &points[ob.point], distortion, ob.x) {
                Some(r) => {
                    let r2 = r[0] * r[0] + r[1] * r[1];
                    (weight(o.loss, o.loss_scale, r2).0, r2)
                }
                None => (1e12, 1e12),
            },
        )
        .collect();
    let (c, s2) = terms.iter().fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
    (0.5 * c, (s2 / obs.len().max(1) as f64).sqrt())
}

impl Problem {
    /// Half the (robustified) sum of squared residuals, and the plain RMS in px.
    pub fn cost(&self, o: &BundleOptions) -> (f64, f64) {
        cost_of(&self.obs, (&self.cams, &self.points, &self.distortion), o)
    }

    /// Per-observation reprojection errors, px.
    pub fn errors(&self) -> Vec<f64> {
        self.obs
            .par_iter()
            .map(|ob| {
                residual(
                    &self.cams[ob.cam],
                    &self.points[ob.point],
                    &self.distortion,
                    ob.x,
                )
                .map(|r| (r[0] * r[0] + r[1] * r[1]).sqrt())
                .unwrap_or(f64::INFINITY)
            })
            .collect()
    }
}

struct Lin {
    r: [f64; 2],
    w: f64,
    jc: Mat2x11,
    jp: Mat2x3,
    jk: SMatrix<f64, 2, 2>,
}

/// A reduced camera system of one pattern, dense or block-sparse, to be filled by blocks.
enum Rcs<'a> {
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
fn sub_outer(block: &mut Mat11, e: &Mat11x3, wc: &Mat11x3) {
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
struct PointTerms {
    v: Matrix3<f64>,
    g: SVector<f64, 3>,
    rows: Vec<(usize, Mat11x3)>,
    wg: Mat2x3,
}

/// A start for tests and benchmarks: `cams` (camera 0 kept, the gauge) and unit `points`
/// with every entry scaled by 1 + `relative` (noise - 1/2), the noise (in [0, 1)) keyed by
/// (`cam_key` + camera, entry) and (`point_key` + point, entry); points renormalised.
pub fn perturbed_start(
    cams: &[Matrix3x4<f64>],
    points: &[Vector4<f64>],
    relative: f64,
    (cam_key, point_key): (u64, u64),
    noise: &dyn Fn(u64, u64) -> f64,
) -> (Vec<Matrix3x4<f64>>, Vec<Vector4<f64>>) {
    let perturb = |m: f64, i: u64, k: u64| m * (1.0 + relative * (noise(i, k) - 0.5));
    let cams = cams
        .iter()
        .enumerate()
        .map(|(c, p)| {
            if c == 0 {
                *p
            } else {
                p.map_with_location(|r, q, v| perturb(v, cam_key + c as u64, (4 * r + q) as u64))
            }
        })
        .collect();
    let points = points
        .iter()
        .enumerate()
        .map(|(j, s)| {
            let t = s.map_with_location(|r, _, v| perturb(v, point_key + j as u64, r as u64));
            t / t.norm()
        })
        .collect();
    (cams, points)
}

/// Runs Levenberg-Marquardt; returns the report.
pub fn adjust(problem: &mut Problem, o: &BundleOptions) -> BundleReport {
    adjust_with(problem, o, &|_| {})
}

/// [`adjust`], calling `on_step` after each accepted iteration (for progress displays).
pub fn adjust_with(
    problem: &mut Problem,
    o: &BundleOptions,
    on_step: &dyn Fn(&Iteration),
) -> BundleReport {
    let start = Instant::now();
    let state = State {
        cams: std::mem::take(&mut problem.cams),
        points: std::mem::take(&mut problem.points),
        distortion: problem.distortion,
    };
    let adjustment = Adjustment {
        plan: Plan::new(problem, state.points.len(), o),
        profile: Cell::new(BundleProfile::default()),
        first_rms: Cell::new(None),
        last_rms: Cell::new(0.0),
    };
    let options = crate::optim::Options {
        max_iterations: o.max_iterations,
        function_tolerance: o.function_tolerance,
        step_tolerance: o.step_tolerance,
        initial_lambda: o.initial_lambda,
        min_lambda: o.min_lambda,
        max_lambda: MAX_LAMBDA,
        // Each trial costs a Schur complement and a factorisation, as much as a
        // linearisation: the cap bounds them all.
        max_trials: usize::MAX,
        count_refused: true,
    };
    let mut iterations = Vec::new();
    // The RMS of the last accepted state (none yet: the start's).
    let mut accepted_rms = None;
    let (state, result, _) = crate::optim::minimise(&adjustment, state, &options, &mut |t| {
        let accepted = t.outcome == Outcome::Accepted;
        if accepted {
            accepted_rms = Some(adjustment.last_rms.get());
            tracing::debug!(target: "armcal::bundle", cost = t.cost, rms_px = adjustment.last_rms.get(), lambda = t.lambda, "projective bundle adjustment step");
        }
        iterations.push(Iteration {
            cost: t.cost,
            rms_px: accepted_rms.or(adjustment.first_rms.get()).unwrap_or(0.0),
            lambda: t.lambda,
            accepted,
        });
        if let (true, Some(last)) = (accepted, iterations.last()) {
            on_step(last);
        }
    });
    let initial_rms_px = adjustment.first_rms.get().unwrap_or(0.0);
    let report = BundleReport {
        initial_rms_px,
        final_rms_px: accepted_rms.unwrap_or(initial_rms_px),
        iterations,
        termination: match result.termination {
            Termination::Converged => "relative cost decrease below tolerance",
            Termination::SmallStep => "step below tolerance",
            Termination::NoDecrease => "no decrease at the largest damping (converged)",
            Termination::Singular => "the reduced system is singular",
            Termination::IterationCap => "iteration cap",
        }
        .into(),
        solver: adjustment.plan.choice.clone(),
        seconds: start.elapsed().as_secs_f64(),
        profile: adjustment.profile.get(),
    };
    problem.cams = state.cams;
    problem.points = state.points;
    problem.distortion = state.distortion;
    report
}

/// The damping at which no step of use is left: a step refused there ends the adjustment.
const MAX_LAMBDA: f64 = 1e10;

/// What the adjustment moves: the cameras, the points and the distortion.
#[derive(Clone)]
struct State {
    cams: Vec<Matrix3x4<f64>>,
    points: Vec<Vector4<f64>>,
    distortion: RadialDistortion,
}

/// The camera terms of the normal equations, summed over a camera's observations: U_c, g_c and
/// the distortion's coupling J_k^T J_c.
#[derive(Clone, Debug, PartialEq)]
struct CamTerms {
    u: Mat11,
    g: SVector<f64, 11>,
    uk: SMatrix<f64, 2, 11>,
}

impl CamTerms {
    fn zero() -> CamTerms {
        CamTerms {
            u: Mat11::zeros(),
            g: SVector::zeros(),
            uk: SMatrix::zeros(),
        }
    }
}

/// One linearisation: the tangent bases it was taken in, the point and camera terms, and the
/// distortion's block and gradient.
struct Linearisation {
    cam_bases: Vec<SMatrix<f64, 12, 11>>,
    pt_bases: Vec<SMatrix<f64, 4, 3>>,
    terms: Vec<PointTerms>,
    cam_terms: Vec<CamTerms>,
    ug: SMatrix<f64, 2, 2>,
    gg: SVector<f64, 2>,
}

/// One step, in the ambient coordinates: each camera's change (zero for a fixed one), each
/// point's change (`None`: its block could not be inverted; it is only renormalised), the
/// distortion's, and the norm of the tangent step.
struct Step {
    cams: Vec<Matrix3x4<f64>>,
    points: Vec<Option<Vector4<f64>>>,
    dk: SVector<f64, 2>,
    norm: f64,
}

/// What stays fixed through one adjustment: the observations, their grouping by point, the
/// pattern of the reduced camera system and its factorisation.
struct Plan<'a> {
    obs: &'a [Obs],
    o: &'a BundleOptions,
    by_point: Vec<Vec<usize>>,
    /// Each camera's index among the free ones (`usize::MAX`: fixed).
    slot: Vec<usize>,
    free: usize,
    /// Distortion parameters estimated (0 or 2).
    nk: usize,
    /// Order of the reduced camera system.
    n: usize,
    /// The camera pairs (a <= c) sharing a point, and every (a, a): the non-zero blocks of
    /// the Schur complement, in sorted order, with a dense lookup table.
    pairs: Vec<(usize, usize)>,
    pair_at: Vec<u32>,
    symbolic: Symbolic,
    choice: SolverChoice,
}

/// The bundle adjustment as a least-squares problem of [`crate::optim`]: its plan, and what
/// the evaluations leave for the report (the phases' wall time, the first and latest RMS, px).
struct Adjustment<'a> {
    plan: Plan<'a>,
    profile: Cell<BundleProfile>,
    first_rms: Cell<Option<f64>>,
    last_rms: Cell<f64>,
}

impl<'a> Plan<'a> {
    fn new(problem: &'a Problem, npt: usize, o: &'a BundleOptions) -> Plan<'a> {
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
    fn lin_of(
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
    fn time(&self, phase: fn(&mut BundleProfile) -> &mut f64, since: Instant) {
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
type Reduced = (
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
    fn reduce(&self, lin: &Linearisation, lambda: f64) -> (Reduced, Vec<Option<Matrix3<f64>>>) {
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
type Bases = (Vec<SMatrix<f64, 12, 11>>, Vec<SMatrix<f64, 4, 3>>);

fn tangent_bases(plan: &Plan<'_>, state: &State) -> Bases {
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
type ChunkTerms = (
    Vec<PointTerms>,
    Vec<CamTerms>,
    SMatrix<f64, 2, 2>,
    SVector<f64, 2>,
);

crate::util::simd::wide_kernel!(
    /// The terms of the points `range` (`Adjustment::linearise`), built for the CPU's vector
    /// width ([`crate::util::simd`]).
    fn linearise_chunk(
        plan: &Plan<'_>,
        state: &State,
        bases: (&[SMatrix<f64, 12, 11>], &[SMatrix<f64, 4, 3>]),
        range: std::ops::Range<usize>,
    ) -> ChunkTerms = linearise_chunk_body
);

#[inline(always)]
fn linearise_chunk_body(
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
struct Partial {
    pairs: Vec<Mat11>,
    cam_global: Vec<SMatrix<f64, 11, 2>>,
    global: SMatrix<f64, 2, 2>,
    rhs: DVector<f64>,
    vinv: Vec<Option<Matrix3<f64>>>,
}

crate::util::simd::wide_kernel!(
    /// The points of one chunk eliminated ([`Plan::reduce`]), built for the CPU's vector width
    /// ([`crate::util::simd`]).
    fn reduce_chunk(plan: &Plan<'_>, part: &[PointTerms], lambda: f64) -> Partial = reduce_chunk_body
);

#[inline(always)]
fn reduce_chunk_body(plan: &Plan<'_>, part: &[PointTerms], lambda: f64) -> Partial {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::projective::project;
    use crate::projective::tests::{rnd, scene};

    #[test]
    fn converges_from_perturbed_start_and_recovers_distortion() {
        let (cams, pts) = scene(200);
        let dist = RadialDistortion {
            k1: 0.08,
            k2: -0.02,
            ..RadialDistortion::none(640, 480)
        };
        // Observations: the true projection, "distorted" by inverting the correction.
        let mut obs = Vec::new();
        for (j, s) in pts.iter().enumerate() {
            for (c, p) in cams.iter().enumerate() {
                let u = project(p, s).unwrap();
                // Invert x_u = undistort(x_d) by fixed-point iteration.
                let mut x = u;
                for _ in 0..50 {
                    let y = dist.undistort(x);
                    x = [x[0] + (u[0] - y[0]), x[1] + (u[1] - y[1])];
                }
                obs.push(Obs {
                    cam: c,
                    point: j,
                    x,
                });
            }
        }
        let (start_cams, start_points) = perturbed_start(&cams, &pts, 2e-3, (0, 1000), &rnd);
        let mut problem = Problem {
            cams: start_cams,
            points: start_points,
            obs,
            fixed: vec![true, false, false, false],
            distortion: RadialDistortion::none(640, 480),
            estimate_distortion: true,
        };
        let report = adjust(&mut problem, &BundleOptions::default());
        assert!(report.initial_rms_px > 1.0, "{}", report.initial_rms_px);
        assert!(
            report.final_rms_px < 1e-6,
            "{} after {:?}",
            report.final_rms_px,
            report.termination
        );
        assert!(
            (problem.distortion.k1 - 0.08).abs() < 1e-6
                && (problem.distortion.k2 + 0.02).abs() < 1e-6,
            "{:?}",
            problem.distortion
        );
    }

    /// A sequence: `views` cameras on an arc, each point seen by a window of 4 consecutive
    /// views (a banded camera graph), exact observations, a perturbed start.
    fn sequence(views: usize, points: usize) -> Problem {
        use nalgebra::{Rotation3, Vector3};
        let k = Matrix3::new(800.0, 0.0, 320.0, 0.0, 800.0, 240.0, 0.0, 0.0, 1.0);
        let cams: Vec<Matrix3x4<f64>> = (0..views)
            .map(|i| {
                let a = -0.3 + 0.6 * i as f64 / views as f64;
                let r = Rotation3::from_scaled_axis(Vector3::new(0.03 * i as f64, -a, 0.02));
                let c = Vector3::new(1500.0 * a.sin(), 20.0 * i as f64, 1500.0 - 1500.0 * a.cos());
                let mut rt = Matrix3x4::zeros();
                rt.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
                rt.set_column(3, &(-(r * c)));
                let p = k * rt;
                p / p.norm()
            })
            .collect();
        let mut pts = Vec::new();
        let mut obs = Vec::new();
        for j in 0..points {
            let s = Vector4::new(
                600.0 * (rnd(j as u64, 1) - 0.5),
                400.0 * (rnd(j as u64, 2) - 0.5),
                1500.0 + 400.0 * (rnd(j as u64, 3) - 0.5),
                1.0,
            );
            let first = (j * (views - 3)) / points;
            for (c, p) in cams.iter().enumerate().skip(first).take(4) {
                obs.push(Obs {
                    cam: c,
                    point: j,
                    x: project(p, &s).unwrap(),
                });
            }
            pts.push(s / s.norm());
        }
        let (start_cams, start_points) = perturbed_start(&cams, &pts, 1e-3, (0, 5000), &rnd);
        Problem {
            cams: start_cams,
            points: start_points,
            obs,
            fixed: (0..views).map(|c| c == 0).collect(),
            distortion: RadialDistortion::none(640, 480),
            estimate_distortion: true,
        }
    }

    fn copy(p: &Problem) -> Problem {
        Problem {
            cams: p.cams.clone(),
            points: p.points.clone(),
            obs: p.obs.clone(),
            fixed: p.fixed.clone(),
            distortion: p.distortion,
            estimate_distortion: p.estimate_distortion,
        }
    }

    #[test]
    fn sparse_and_dense_solvers_agree_and_the_choice_is_reported() {
        let start = sequence(24, 600);
        let o = BundleOptions {
            max_iterations: 8,
            function_tolerance: 0.0,
            ..Default::default()
        };
        let mut auto = copy(&start);
        let ra = adjust(&mut auto, &o);
        assert_eq!(ra.solver.solver, RcsSolver::Sparse, "{:?}", ra.solver);
        assert_eq!(ra.solver.dim, 23 * 11 + 2);
        assert!(ra.solver.sparse_flops < ra.solver.dense_flops / 1.5);
        assert!(ra.final_rms_px < 1e-3 * ra.initial_rms_px, "{ra:?}");
        let mut dense = copy(&start);
        let rd = adjust(
            &mut dense,
            &BundleOptions {
                rcs_solver: SolverRule::Dense,
                ..o.clone()
            },
        );
        assert_eq!(rd.solver.solver, RcsSolver::Dense);
        assert_eq!(ra.iterations.len(), rd.iterations.len());
        for (a, d) in ra.iterations.iter().zip(&rd.iterations) {
            assert_eq!(a.accepted, d.accepted);
            // Rounding differs (the gauge's 4 free dof are held by the damping alone, so
            // differences grow through the iterations); the paths are the same.
            assert!((a.cost - d.cost).abs() <= 1e-6 * d.cost, "{a:?} {d:?}");
        }
        for (a, d) in auto.cams.iter().zip(&dense.cams) {
            assert!((a - d).norm() < 1e-7, "{}", (a - d).norm());
        }
        // The choice goes into the artifact.
        let json = serde_json::to_string(&ra).unwrap();
        assert!(json.contains("\"solver\":\"sparse\""), "{json}");
    }

    #[test]
    fn results_are_identical_whatever_the_thread_count() {
        let start = sequence(16, 400);
        let run = |threads: usize, rule: SolverRule| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut p = copy(&start);
            let o = BundleOptions {
                max_iterations: 5,
                rcs_solver: rule,
                ..Default::default()
            };
            let r = pool.install(|| adjust(&mut p, &o));
            (p.cams, p.points, p.distortion, r.iterations)
        };
        for rule in [SolverRule::Dense, SolverRule::Sparse] {
            let one = run(1, rule);
            for threads in [2, 3] {
                let other = run(threads, rule);
                assert!(
                    one.0 == other.0 && one.1 == other.1,
                    "{rule:?}, {threads} threads"
                );
                assert_eq!(one.2, other.2);
                assert_eq!(one.3, other.3);
            }
        }
    }

    /// The AVX2 builds of the linearisation and of the points' elimination give the baseline
    /// builds' bits (where the CPU has AVX2 and FMA; elsewhere both are the baseline).
    #[test]
    fn the_wide_kernels_give_the_baseline_bits() {
        if !crate::util::simd::wide() {
            eprintln!("this CPU has no AVX2 and FMA: the kernels have one build here");
        }
        let problem = sequence(12, 300);
        let o = BundleOptions {
            loss: Loss::Cauchy,
            ..Default::default()
        };
        let plan = Plan::new(&problem, problem.points.len(), &o);
        let state = State {
            cams: problem.cams.clone(),
            points: problem.points.clone(),
            distortion: problem.distortion,
        };
        let (cam_bases, pt_bases) = tangent_bases(&plan, &state);
        let bases = (cam_bases.as_slice(), pt_bases.as_slice());
        let all = 0..problem.points.len();
        let wide = linearise_chunk(&plan, &state, bases, all.clone());
        let baseline = linearise_chunk_body(&plan, &state, bases, all);
        assert!(wide.0.iter().any(|t| !t.rows.is_empty()));
        assert_eq!(wide, baseline);
        let wide = reduce_chunk(&plan, &baseline.0, 1e-3);
        assert!(wide.pairs.iter().any(|b| b.norm() > 0.0));
        assert_eq!(wide, reduce_chunk_body(&plan, &baseline.0, 1e-3));
    }
}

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
//!
//! This file holds the problem, its options and the driver; [`reduced`] the linearisation and
//! the reduced camera system.

use super::distortion::RadialDistortion;
use crate::optim::{Outcome, Termination};
use nalgebra::{Matrix3x4, Vector4};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::cell::Cell;
use std::time::Instant;

mod reduced;

use reduced::{Adjustment, Plan, State, MAX_LAMBDA};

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

#[cfg(test)]
mod tests {
    use super::reduced::{
        linearise_chunk, linearise_chunk_body, reduce_chunk, reduce_chunk_body, tangent_bases,
    };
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
        use nalgebra::{Matrix3, Rotation3, Vector3};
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

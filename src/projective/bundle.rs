//! Projective bundle adjustment: Levenberg-Marquardt on the paper's error function (section 2)
//!   f = sum_ij | x_ij - proj(N_i S_j) |^2
//! over all cameras N_i (3x4, unit Frobenius norm: 11 degrees of freedom, updated in the
//! tangent space of the unit sphere) and points S_j (unit 4-vectors: 3 degrees of freedom),
//! optionally with the shared radial distortion of [`super::distortion`] (2 more).
//!
//! Jacobians are analytic and evaluated in parallel (rayon). The normal equations are reduced
//! to the cameras (and distortion) by the Schur complement over the points (H&Z A6.3), solved
//! by dense Cholesky, and the points are recovered by back-substitution. Gauge: a projective
//! reconstruction is defined up to a 4x4 homography (15 dof); one camera is held fixed (11),
//! and the remaining 4 (the plane at infinity, which images alone do not fix) are kept out of
//! the steps by the Marquardt damping, which never falls below `min_lambda`. An optional robust
//! loss (Huber, Cauchy) reweights the residuals (IRLS). It stops on a small relative decrease of
//! the cost, a small step, or the iteration cap, and logs every iteration.

use nalgebra::{DMatrix, DVector, Matrix3, Matrix3x4, SMatrix, SVector, Vector4};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::distortion::RadialDistortion;
use super::tangent_basis;

/// Chunks of points whose Schur contributions are summed separately (in parallel).
const SCHUR_CHUNKS: usize = 4;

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
        }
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
    /// Wall time; not serialised, so artifacts stay identical from run to run.
    #[serde(skip)]
    pub seconds: f64,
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

impl Problem {
    /// Half the (robustified) sum of squared residuals, and the plain RMS in px.
    pub fn cost(&self, o: &BundleOptions) -> (f64, f64) {
        // Collected, then summed in order: deterministic whatever the scheduling.
        let terms: Vec<(f64, f64)> = self
            .obs
            .par_iter()
            .map(|ob| {
                match residual(
                    &self.cams[ob.cam],
                    &self.points[ob.point],
                    &self.distortion,
                    ob.x,
                ) {
                    Some(r) => {
                        let r2 = r[0] * r[0] + r[1] * r[1];
                        (weight(o.loss, o.loss_scale, r2).0, r2)
                    }
                    None => (1e12, 1e12),
                }
            })
            .collect();
        let (c, s2) = terms.iter().fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
        (0.5 * c, (s2 / self.obs.len().max(1) as f64).sqrt())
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

/// Runs Levenberg-Marquardt; returns the report.
pub fn adjust(problem: &mut Problem, o: &BundleOptions) -> BundleReport {
    let start = std::time::Instant::now();
    let ncam = problem.cams.len();
    let npt = problem.points.len();
    let mut slot = vec![usize::MAX; ncam];
    let mut free = 0;
    for c in 0..ncam {
        if !problem.fixed[c] {
            slot[c] = free;
            free += 1;
        }
    }
    let nk = if problem.estimate_distortion { 2 } else { 0 };
    let n = 11 * free + nk;
    // Observations grouped by point.
    let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); npt];
    for (k, ob) in problem.obs.iter().enumerate() {
        by_point[ob.point].push(k);
    }
    // The camera pairs (row offsets in the reduced system, a <= c) that share a point: the
    // non-zero blocks of the Schur complement. A BTreeMap keeps the assembly order fixed.
    let mut pair_index: std::collections::BTreeMap<(usize, usize), usize> =
        std::collections::BTreeMap::new();
    for obs_of in &by_point {
        let cams: Vec<usize> = obs_of
            .iter()
            .map(|&k| problem.obs[k].cam)
            .filter(|&c| slot[c] != usize::MAX)
            .map(|c| 11 * slot[c])
            .collect();
        for &a in &cams {
            for &c in &cams {
                if a <= c {
                    let next = pair_index.len();
                    pair_index.entry((a, c)).or_insert(next);
                }
            }
        }
    }
    let (mut cost, rms0) = problem.cost(o);
    let mut report = BundleReport {
        initial_rms_px: rms0,
        final_rms_px: rms0,
        iterations: Vec::new(),
        termination: "iteration cap".into(),
        seconds: 0.0,
    };
    let mut lambda = o.initial_lambda;
    let mut iter = 0;
    'outer: while iter < o.max_iterations {
        iter += 1;
        let cam_bases: Vec<SMatrix<f64, 12, 11>> = problem
            .cams
            .iter()
            .map(|p| {
                tangent_basis::<12, 11>(&SVector::<f64, 12>::from_row_slice(
                    p.transpose().as_slice(),
                ))
            })
            .collect();
        let pt_bases: Vec<SMatrix<f64, 4, 3>> = problem
            .points
            .par_iter()
            .map(|s| tangent_basis::<4, 3>(s))
            .collect();
        let lin: Vec<Option<Lin>> = problem
            .obs
            .par_iter()
            .map(|ob| {
                let (p, s) = (&problem.cams[ob.cam], &problem.points[ob.point]);
                let h = p * s;
                if h.z.abs() < 1e-300 {
                    return None;
                }
                let (u, v) = (h.x / h.z, h.y / h.z);
                let xu = problem.distortion.undistort(ob.x);
                let r = [u - xu[0], v - xu[1]];
                let (_, w) = weight(o.loss, o.loss_scale, r[0] * r[0] + r[1] * r[1]);
                // d(u, v) / d(P entries, row-major).
                let mut jfull = SMatrix::<f64, 2, 12>::zeros();
                for c in 0..4 {
                    jfull[(0, c)] = s[c] / h.z;
                    jfull[(0, 8 + c)] = -u * s[c] / h.z;
                    jfull[(1, 4 + c)] = s[c] / h.z;
                    jfull[(1, 8 + c)] = -v * s[c] / h.z;
                }
                let jc = jfull * cam_bases[ob.cam];
                let mut js = SMatrix::<f64, 2, 4>::zeros();
                for c in 0..4 {
                    js[(0, c)] = (p[(0, c)] - u * p[(2, c)]) / h.z;
                    js[(1, c)] = (p[(1, c)] - v * p[(2, c)]) / h.z;
                }
                let jp = js * pt_bases[ob.point];
                let dk = problem.distortion.jacobian(ob.x);
                let jk = SMatrix::<f64, 2, 2>::new(-dk[0][0], -dk[0][1], -dk[1][0], -dk[1][1]);
                Some(Lin { r, w, jc, jp, jk })
            })
            .collect();
        // Blocks of the normal equations.
        let mut u = vec![Mat11::zeros(); ncam];
        let mut gc = vec![SVector::<f64, 11>::zeros(); ncam];
        let mut ug = SMatrix::<f64, 2, 2>::zeros();
        let mut gg = SVector::<f64, 2>::zeros();
        let mut ugc = vec![SMatrix::<f64, 2, 11>::zeros(); ncam];
        for (ob, l) in problem.obs.iter().zip(&lin) {
            let Some(l) = l else { continue };
            let r = SVector::<f64, 2>::new(l.r[0], l.r[1]);
            u[ob.cam] += l.jc.transpose() * l.jc * l.w;
            gc[ob.cam] += l.jc.transpose() * r * l.w;
            if nk > 0 {
                ug += l.jk.transpose() * l.jk * l.w;
                gg += l.jk.transpose() * r * l.w;
                ugc[ob.cam] += l.jk.transpose() * l.jc * l.w;
            }
        }
        loop {
            // Damped, reduced camera system.
            let mut s = DMatrix::<f64>::zeros(n, n);
            let mut rhs = DVector::<f64>::zeros(n);
            for c in 0..ncam {
                if slot[c] == usize::MAX {
                    continue;
                }
                let i = 11 * slot[c];
                let mut b = u[c];
                for d in 0..11 {
                    b[(d, d)] += lambda * b[(d, d)].max(1e-12) + 1e-12;
                }
                s.view_mut((i, i), (11, 11)).copy_from(&b);
                rhs.rows_mut(i, 11).copy_from(&(-gc[c]));
                if nk > 0 {
                    let g = 11 * free;
                    s.view_mut((g, i), (2, 11)).copy_from(&ugc[c]);
                    s.view_mut((i, g), (11, 2)).copy_from(&ugc[c].transpose());
                }
            }
            if nk > 0 {
                let g = 11 * free;
                let mut b = ug;
                for d in 0..2 {
                    b[(d, d)] += lambda * b[(d, d)].max(1e-12) + 1e-12;
                }
                s.view_mut((g, g), (2, 2)).copy_from(&b);
                rhs.rows_mut(g, 2).copy_from(&(-gg));
            }
            // Eliminate the points: each point's block is inverted, and its contribution
            // B_j V_j^-1 B_j^T to the reduced system is accumulated by rayon workers into their
            // own dense copies, summed at the end.
            struct PointBlock {
                vinv: Matrix3<f64>,
                g: SVector<f64, 3>,
                rows: Vec<(usize, Mat11x3)>,
                wg: Mat2x3,
            }
            let blocks: Vec<Option<PointBlock>> = (0..npt)
                .into_par_iter()
                .map(|j| {
                    let mut v = Matrix3::<f64>::zeros();
                    let mut g = SVector::<f64, 3>::zeros();
                    let mut rows: Vec<(usize, Mat11x3)> = Vec::new();
                    let mut wg = Mat2x3::zeros();
                    for &k in &by_point[j] {
                        if let Some(l) = &lin[k] {
                            v += l.jp.transpose() * l.jp * l.w;
                            g += l.jp.transpose() * SVector::<f64, 2>::new(l.r[0], l.r[1]) * l.w;
                            let c = problem.obs[k].cam;
                            if slot[c] != usize::MAX {
                                rows.push((11 * slot[c], l.jc.transpose() * l.jp * l.w));
                            }
                            if nk > 0 {
                                wg += l.jk.transpose() * l.jp * l.w;
                            }
                        }
                    }
                    for d in 0..3 {
                        v[(d, d)] += lambda * v[(d, d)].max(1e-12) + 1e-12;
                    }
                    v.try_inverse().map(|vinv| PointBlock { vinv, g, rows, wg })
                })
                .collect();
            let g0 = 11 * free;
            // Block-sparse accumulation of the point terms over the camera pairs that share a
            // point, in a fixed number of chunks summed in order: the result depends neither on
            // the scheduling nor on the thread count (bit-for-bit reproducible runs).
            struct Partial {
                pairs: Vec<Mat11>,
                cam_global: Vec<SMatrix<f64, 11, 2>>,
                global: SMatrix<f64, 2, 2>,
                rhs: DVector<f64>,
            }
            let chunk = npt.div_ceil(SCHUR_CHUNKS).max(1);
            let partial: Vec<Partial> = blocks
                .par_chunks(chunk)
                .map(|part| {
                    let mut acc = Partial {
                        pairs: vec![Mat11::zeros(); pair_index.len()],
                        cam_global: vec![
                            SMatrix::<f64, 11, 2>::zeros();
                            if nk > 0 { free } else { 0 }
                        ],
                        global: SMatrix::<f64, 2, 2>::zeros(),
                        rhs: DVector::<f64>::zeros(n),
                    };
                    for b in part.iter().flatten() {
                        let vig = b.vinv * b.g;
                        for (a, wa) in &b.rows {
                            let e = wa * b.vinv;
                            for (c, wc) in &b.rows {
                                if a <= c {
                                    if let Some(&k) = pair_index.get(&(*a, *c)) {
                                        acc.pairs[k] -= e * wc.transpose();
                                    }
                                }
                            }
                            let mut rv = acc.rhs.rows_mut(*a, 11);
                            rv += wa * vig;
                            if nk > 0 {
                                acc.cam_global[*a / 11] -= e * b.wg.transpose();
                            }
                        }
                        if nk > 0 {
                            acc.global -= b.wg * b.vinv * b.wg.transpose();
                            let mut rv = acc.rhs.rows_mut(g0, 2);
                            rv += b.wg * vig;
                        }
                    }
                    acc
                })
                .collect();
            for acc in partial {
                for (&(a, c), &k) in pair_index.iter() {
                    let blk = acc.pairs[k];
                    {
                        let mut v = s.view_mut((a, c), (11, 11));
                        v += blk;
                    }
                    if a != c {
                        let mut v = s.view_mut((c, a), (11, 11));
                        v += blk.transpose();
                    }
                }
                if nk > 0 {
                    for (f, cg) in acc.cam_global.iter().enumerate() {
                        let mut v1 = s.view_mut((11 * f, g0), (11, 2));
                        v1 += cg;
                        let mut v2 = s.view_mut((g0, 11 * f), (2, 11));
                        v2 += cg.transpose();
                    }
                    let mut v = s.view_mut((g0, g0), (2, 2));
                    v += acc.global;
                }
                rhs += acc.rhs;
            }
            let vinv: Vec<Matrix3<f64>> = blocks
                .iter()
                .map(|b| b.as_ref().map(|b| b.vinv).unwrap_or_else(Matrix3::zeros))
                .collect();
            let gp: Vec<SVector<f64, 3>> = blocks
                .iter()
                .map(|b| b.as_ref().map(|b| b.g).unwrap_or_else(SVector::zeros))
                .collect();
            let Some(dy) = crate::util::cholesky::solve(s, &rhs) else {
                lambda *= 10.0;
                report.iterations.push(Iteration {
                    cost,
                    rms_px: report.final_rms_px,
                    lambda,
                    accepted: false,
                });
                if lambda > 1e12 {
                    report.termination = "the reduced system is singular".into();
                    break 'outer;
                }
                continue;
            };
            // Back-substitution and the trial update.
            let dcam = |c: usize| -> SVector<f64, 11> {
                if slot[c] == usize::MAX {
                    SVector::zeros()
                } else {
                    dy.fixed_rows::<11>(11 * slot[c]).into_owned()
                }
            };
            let dk = if nk > 0 {
                SVector::<f64, 2>::new(dy[11 * free], dy[11 * free + 1])
            } else {
                SVector::zeros()
            };
            let new_points: Vec<Vector4<f64>> = (0..npt)
                .into_par_iter()
                .map(|j| {
                    let mut acc = gp[j];
                    for &k in &by_point[j] {
                        if let Some(l) = &lin[k] {
                            acc += l.jp.transpose()
                                * (l.jc * dcam(problem.obs[k].cam) + l.jk * dk)
                                * l.w;
                        }
                    }
                    let dp = -(vinv[j] * acc);
                    let s = problem.points[j] + pt_bases[j] * dp;
                    s / s.norm()
                })
                .collect();
            let new_cams: Vec<Matrix3x4<f64>> = (0..ncam)
                .map(|c| {
                    let d = cam_bases[c] * dcam(c);
                    let p = problem.cams[c] + Matrix3x4::from_row_slice(d.as_slice());
                    p / p.norm()
                })
                .collect();
            let step = dy.norm();
            let old_cams = std::mem::replace(&mut problem.cams, new_cams);
            let old_points = std::mem::replace(&mut problem.points, new_points);
            let old_dist = problem.distortion;
            problem.distortion.k1 += dk[0];
            problem.distortion.k2 += dk[1];
            let (new_cost, rms) = problem.cost(o);
            if new_cost < cost {
                let decrease = (cost - new_cost) / cost.max(1e-300);
                cost = new_cost;
                lambda = (lambda / 3.0).max(o.min_lambda);
                report.final_rms_px = rms;
                report.iterations.push(Iteration {
                    cost,
                    rms_px: rms,
                    lambda,
                    accepted: true,
                });
                if decrease < o.function_tolerance {
                    report.termination = "relative cost decrease below tolerance".into();
                    break 'outer;
                }
                if step < o.step_tolerance {
                    report.termination = "step below tolerance".into();
                    break 'outer;
                }
                break;
            }
            problem.cams = old_cams;
            problem.points = old_points;
            problem.distortion = old_dist;
            lambda *= 4.0;
            report.iterations.push(Iteration {
                cost,
                rms_px: report.final_rms_px,
                lambda,
                accepted: false,
            });
            if lambda > 1e10 {
                report.termination = "no decrease at the largest damping (converged)".into();
                break 'outer;
            }
            iter += 1;
            if iter >= o.max_iterations {
                break 'outer;
            }
        }
    }
    report.seconds = start.elapsed().as_secs_f64();
    report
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
        let perturb = |m: f64, i: u64, k: u64| m * (1.0 + 2e-3 * (rnd(i, k) - 0.5));
        let mut problem = Problem {
            cams: cams
                .iter()
                .enumerate()
                .map(|(c, p)| {
                    if c == 0 {
                        *p
                    } else {
                        p.map_with_location(|r, q, v| perturb(v, c as u64, (4 * r + q) as u64))
                    }
                })
                .collect(),
            points: pts
                .iter()
                .enumerate()
                .map(|(j, s)| {
                    let t = s.map_with_location(|r, _, v| perturb(v, 1000 + j as u64, r as u64));
                    t / t.norm()
                })
                .collect(),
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
}

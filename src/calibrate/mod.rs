//! The metric bundle adjustment (beyond the paper, as the best tools finish it): the
//! maximum-likelihood fit of the reprojection error over the intrinsics C (alpha_u, alpha_v,
//! skew, u0, v0), OpenCV's lens distortion (k1, k2 and optionally p1, p2, k3), the hand-eye
//! transform X = cam_from_hand and the metric points Q_j (robot-base frame), with the image of
//! point j in view i predicted by
//!   x_ij = C dist( X hand_i_from_base Q_j )      (conventions.md, "the metric model"),
//! the robot poses held as given. The points are eliminated by the Schur complement, leaving a
//! small dense system over the camera parameters; the covariance of those parameters is
//! sigma^2 (J^T J)^-1 reduced over the points (the Schur complement at the solution), with
//! sigma^2 the residual variance, so every intrinsic and hand-eye parameter has a standard
//! deviation. Jacobians are central differences (16 global parameters: cheap).

use nalgebra::{DMatrix, DVector, Matrix3, Point3, Rotation3, SMatrix, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::rigid::rigid;
use crate::geometry::{Camera, Distortion, Intrinsics, Rigid};

/// Global parameters: alpha_u, alpha_v, skew, u0, v0, k1, k2, p1, p2, k3, rotation update
/// (3, rad), translation (3, mm).
pub const GLOBALS: usize = 16;
pub const PARAM_NAMES: [&str; GLOBALS] = [
    "alpha_u", "alpha_v", "skew", "u0", "v0", "k1", "k2", "p1", "p2", "k3", "rot_x", "rot_y", "rot_z", "t_x", "t_y", "t_z",
];
const STEPS: [f64; GLOBALS] = [1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6, 1e-7, 1e-7, 1e-6, 1e-7, 1e-7, 1e-7, 1e-4, 1e-4, 1e-4];
const POINT_STEP_MM: f64 = 1e-4;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrateOptions {
    /// Estimate the skew r (otherwise held at 0, as OpenCV's model does).
    pub skew: bool,
    /// Estimate the tangential terms p1, p2.
    pub tangential: bool,
    /// Estimate k3.
    pub k3: bool,
    pub max_iterations: usize,
    /// Observations worse than this after a first fit are removed and the fit repeated, px.
    pub max_reprojection_px: f64,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        CalibrateOptions { skew: true, tangential: false, k3: false, max_iterations: 50, max_reprojection_px: 3.0 }
    }
}

/// An observation: view, point, measured pixel.
#[derive(Debug, Clone, Copy)]
pub struct MetricObs {
    pub view: usize,
    pub point: usize,
    pub x: [f64; 2],
}

/// The state of the fit.
#[derive(Debug, Clone)]
pub struct MetricModel {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    pub cam_from_hand: Rigid,
    pub points: Vec<Point3<f64>>,
}

/// What the fit found, with standard deviations.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FitReport {
    pub rms_px: f64,
    pub rms_per_view_px: Vec<Option<f64>>,
    pub iterations: usize,
    pub observations: usize,
    pub removed_observations: usize,
    /// Standard deviation of each global parameter (0 where held fixed), in PARAM_NAMES order;
    /// the rotation's in rad about the camera axes, the translation's in mm.
    pub std_dev: Vec<f64>,
    pub sigma_px: f64,
}

fn apply(model: &MetricModel, g: &[f64; GLOBALS]) -> (Camera, Rigid) {
    let i = Intrinsics { alpha_u: model.intrinsics.alpha_u + g[0], alpha_v: model.intrinsics.alpha_v + g[1], skew: model.intrinsics.skew + g[2], u0: model.intrinsics.u0 + g[3], v0: model.intrinsics.v0 + g[4] };
    let d = &model.distortion;
    let d = Distortion { k1: d.k1 + g[5], k2: d.k2 + g[6], p1: d.p1 + g[7], p2: d.p2 + g[8], k3: d.k3 + g[9] };
    let r = Rotation3::from_scaled_axis(Vector3::new(g[10], g[11], g[12])) * model.cam_from_hand.rotation.to_rotation_matrix();
    let t = model.cam_from_hand.translation.vector + Vector3::new(g[13], g[14], g[15]);
    (Camera { width: 0, height: 0, intrinsics: i, distortion: d }, rigid(r, t))
}

fn predict(cam: &Camera, cam_from_hand: &Rigid, hand_from_base: &Rigid, q: &Point3<f64>) -> Option<[f64; 2]> {
    cam.project(&(cam_from_hand * (hand_from_base * q))).map(|p| [p.x, p.y])
}

/// Which global parameters are estimated.
fn mask(o: &CalibrateOptions) -> Vec<usize> {
    (0..GLOBALS).filter(|&k| match k {
        2 => o.skew,
        7 | 8 => o.tangential,
        9 => o.k3,
        _ => true,
    }).collect()
}

struct Lin {
    r: [f64; 2],
    jg: Vec<[f64; 2]>,
    jp: SMatrix<f64, 2, 3>,
}

fn linearise(model: &MetricModel, obs: &[MetricObs], hand_from_base: &[Rigid], free: &[usize]) -> Vec<Option<Lin>> {
    let (cam, x) = apply(model, &[0.0; GLOBALS]);
    obs.par_iter()
        .map(|o| {
            let q = model.points[o.point];
            let h = &hand_from_base[o.view];
            let p = predict(&cam, &x, h, &q)?;
            let r = [p[0] - o.x[0], p[1] - o.x[1]];
            let mut jg = Vec::with_capacity(free.len());
            for &k in free {
                let mut g = [0.0; GLOBALS];
                g[k] = STEPS[k];
                let (c1, x1) = apply(model, &g);
                g[k] = -STEPS[k];
                let (c2, x2) = apply(model, &g);
                let (a, b) = (predict(&c1, &x1, h, &q)?, predict(&c2, &x2, h, &q)?);
                jg.push([(a[0] - b[0]) / (2.0 * STEPS[k]), (a[1] - b[1]) / (2.0 * STEPS[k])]);
            }
            let mut jp = SMatrix::<f64, 2, 3>::zeros();
            for c in 0..3 {
                let mut q1 = q;
                q1[c] += POINT_STEP_MM;
                let mut q2 = q;
                q2[c] -= POINT_STEP_MM;
                let (a, b) = (predict(&cam, &x, h, &q1)?, predict(&cam, &x, h, &q2)?);
                jp[(0, c)] = (a[0] - b[0]) / (2.0 * POINT_STEP_MM);
                jp[(1, c)] = (a[1] - b[1]) / (2.0 * POINT_STEP_MM);
            }
            Some(Lin { r, jg, jp })
        })
        .collect()
}

fn cost(model: &MetricModel, obs: &[MetricObs], hand_from_base: &[Rigid]) -> (f64, usize) {
    let (cam, x) = apply(model, &[0.0; GLOBALS]);
    let terms: Vec<Option<f64>> = obs
        .par_iter()
        .map(|o| predict(&cam, &x, &hand_from_base[o.view], &model.points[o.point]).map(|p| (p[0] - o.x[0]).powi(2) + (p[1] - o.x[1]).powi(2)))
        .collect();
    let mut s = 0.0;
    let mut n = 0;
    for t in terms {
        match t {
            Some(v) => {
                s += v;
                n += 1;
            }
            None => s += 1e6,
        }
    }
    (s, n)
}

/// One LM solve; returns (iterations, final reduced normal matrix, final cost).
fn solve_lm(model: &mut MetricModel, obs: &[MetricObs], hand_from_base: &[Rigid], free: &[usize], o: &CalibrateOptions) -> (usize, DMatrix<f64>) {
    let g = free.len();
    let npt = model.points.len();
    let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); npt];
    for (k, ob) in obs.iter().enumerate() {
        by_point[ob.point].push(k);
    }
    let mut c = cost(model, obs, hand_from_base).0;
    let mut lambda = 1e-3;
    let mut last_s = DMatrix::<f64>::zeros(g, g);
    let mut it = 0;
    while it < o.max_iterations {
        it += 1;
        let lin = linearise(model, obs, hand_from_base, free);
        let mut u = DMatrix::<f64>::zeros(g, g);
        let mut gg = DVector::<f64>::zeros(g);
        for l in lin.iter().flatten() {
            for a in 0..g {
                gg[a] += l.jg[a][0] * l.r[0] + l.jg[a][1] * l.r[1];
                for b in 0..g {
                    u[(a, b)] += l.jg[a][0] * l.jg[b][0] + l.jg[a][1] * l.jg[b][1];
                }
            }
        }
        // Per point: V_j, W_j (g x 3), g_j.
        let blocks: Vec<Option<(Matrix3<f64>, DMatrix<f64>, Vector3<f64>)>> = (0..npt)
            .into_par_iter()
            .map(|j| {
                let mut v = Matrix3::zeros();
                let mut w = DMatrix::<f64>::zeros(g, 3);
                let mut gp = Vector3::zeros();
                for &k in &by_point[j] {
                    let Some(l) = &lin[k] else { continue };
                    v += l.jp.transpose() * l.jp;
                    gp += l.jp.transpose() * nalgebra::Vector2::new(l.r[0], l.r[1]);
                    for a in 0..g {
                        for c3 in 0..3 {
                            w[(a, c3)] += l.jg[a][0] * l.jp[(0, c3)] + l.jg[a][1] * l.jp[(1, c3)];
                        }
                    }
                }
                (v.trace() > 0.0).then_some((v, w, gp))
            })
            .collect();
        let mut improved = false;
        for _ in 0..12 {
            let mut s = u.clone();
            for a in 0..g {
                s[(a, a)] += lambda * u[(a, a)].max(1e-12);
            }
            let mut rhs = -gg.clone();
            let mut undamped = u.clone();
            let mut vinvs = vec![None; npt];
            for (j, b) in blocks.iter().enumerate() {
                let Some((v, w, gp)) = b else { continue };
                let mut vd = *v;
                for d in 0..3 {
                    vd[(d, d)] += lambda * v[(d, d)].max(1e-12);
                }
                let (Some(vi), Some(vi0)) = (vd.try_inverse(), v.try_inverse()) else { continue };
                let wv = w * vi;
                s -= &wv * w.transpose();
                rhs += &wv * gp;
                undamped -= w * vi0 * w.transpose();
                vinvs[j] = Some(vi);
            }
            let Some(dg) = s.clone().cholesky().map(|ch| ch.solve(&rhs)) else {
                lambda *= 10.0;
                continue;
            };
            let mut trial = model.clone();
            let mut step = [0.0; GLOBALS];
            for (a, &k) in free.iter().enumerate() {
                step[k] = dg[a];
            }
            let (cam, x) = apply(model, &step);
            trial.intrinsics = cam.intrinsics;
            trial.distortion = cam.distortion;
            trial.cam_from_hand = x;
            for (j, b) in blocks.iter().enumerate() {
                let (Some((_, w, gp)), Some(vi)) = (b, vinvs[j]) else { continue };
                let dp = -(vi * (gp + w.transpose() * &dg));
                trial.points[j] += dp;
            }
            let cn = cost(&trial, obs, hand_from_base).0;
            if cn < c {
                let rel = (c - cn) / c.max(1e-300);
                *model = trial;
                c = cn;
                lambda = (lambda / 3.0).max(1e-12);
                last_s = undamped;
                improved = true;
                if rel < 1e-10 {
                    return (it, last_s);
                }
                break;
            }
            lambda *= 4.0;
        }
        if !improved {
            break;
        }
    }
    (it, last_s)
}

/// Fits the model; removes observations worse than `max_reprojection_px` after a first fit
/// and fits again. `hand_from_base[i]` = (base_from_hand_i)^-1 as the robot reported it.
pub fn fit(model: &mut MetricModel, obs: &mut Vec<MetricObs>, hand_from_base: &[Rigid], views: usize, o: &CalibrateOptions) -> FitReport {
    let free = mask(o);
    let (it1, _) = solve_lm(model, obs, hand_from_base, &free, o);
    let (cam, x) = apply(model, &[0.0; GLOBALS]);
    let before = obs.len();
    let t2 = o.max_reprojection_px * o.max_reprojection_px;
    obs.retain(|ob| predict(&cam, &x, &hand_from_base[ob.view], &model.points[ob.point]).map(|p| (p[0] - ob.x[0]).powi(2) + (p[1] - ob.x[1]).powi(2) <= t2).unwrap_or(false));
    let removed = before - obs.len();
    let (it2, s) = solve_lm(model, obs, hand_from_base, &free, o);
    let (sq, n) = cost(model, obs, hand_from_base);
    // Degrees of freedom: 2 per observation, less the parameters (globals and 3 a point seen).
    let seen = {
        let mut v = vec![false; model.points.len()];
        for ob in obs.iter() {
            v[ob.point] = true;
        }
        v.iter().filter(|b| **b).count()
    };
    let dof = (2 * n).saturating_sub(free.len() + 3 * seen).max(1);
    let sigma2 = sq / dof as f64;
    let mut std_dev = vec![0.0; GLOBALS];
    if let Some(inv) = s.clone().try_inverse() {
        for (a, &k) in free.iter().enumerate() {
            std_dev[k] = (inv[(a, a)].max(0.0) * sigma2).sqrt();
        }
    }
    let (cam, x) = apply(model, &[0.0; GLOBALS]);
    let mut per = vec![(0.0, 0usize); views];
    for ob in obs.iter() {
        if let Some(p) = predict(&cam, &x, &hand_from_base[ob.view], &model.points[ob.point]) {
            per[ob.view].0 += (p[0] - ob.x[0]).powi(2) + (p[1] - ob.x[1]).powi(2);
            per[ob.view].1 += 1;
        }
    }
    FitReport {
        rms_px: (sq / n.max(1) as f64).sqrt(),
        rms_per_view_px: per.iter().map(|(s, c)| (*c > 0).then(|| (s / *c as f64).sqrt())).collect(),
        iterations: it1 + it2,
        observations: obs.len(),
        removed_observations: removed,
        std_dev,
        sigma_px: sigma2.sqrt(),
    }
}

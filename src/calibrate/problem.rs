//! The least-squares problem of the metric fit: the residuals and their analytic Jacobians
//! ([`linearise`]), the cost with the pose priors, the normal equations with the points
//! eliminated by the Schur complement (H&Z A6.7; the points' 3x3 blocks, reduced in parallel
//! chunks), the damped solve (Levenberg-Marquardt through `optim::minimise`), and the final
//! fit's data ([`FinalFit`]: the kept observations and their tracks' weights).

use crate::geometry::rotation::{skew, so3_right_jacobian};
use crate::geometry::Rigid;
use nalgebra::{DMatrix, DVector, Matrix3, Point3, Rotation3, SMatrix, Vector3};
use rayon::prelude::*;

use super::model::{apply, corrected, priors, MetricModel, MetricObs, Predictor, GLOBALS};
use super::options::CalibrateOptions;

/// The metric fit stops when an accepted step lowers the cost by less than this share, the
/// projective bundle adjustment's default (and Ceres's): on tabb1 the fit's last iterations
/// below it moved no figure by more than 0.003 of its standard deviation.
pub(super) const FUNCTION_TOLERANCE: f64 = 1e-6;

pub(super) struct Lin {
    pub(super) r: [f64; 2],
    /// (parameter index, d residual / d parameter), weighted.
    pub(super) j: JacobianRow,
    pub(super) jp: SMatrix<f64, 2, 3>,
}

/// The entries of one observation's Jacobian over the globals and its view's pose correction,
/// in place (at most GLOBALS + 6; a linearisation holds one per observation, so a heap
/// allocation each would cost more than the entries).
#[derive(Clone, Copy)]
pub(super) struct JacobianRow {
    pub(super) len: usize,
    pub(super) entries: [(usize, [f64; 2]); GLOBALS + 6],
}

impl JacobianRow {
    pub(super) fn new() -> Self {
        JacobianRow {
            len: 0,
            entries: [(0, [0.0; 2]); GLOBALS + 6],
        }
    }

    pub(super) fn push(&mut self, entry: (usize, [f64; 2])) {
        self.entries[self.len] = entry;
        self.len += 1;
    }
}

impl std::ops::Deref for JacobianRow {
    type Target = [(usize, [f64; 2])];
    fn deref(&self) -> &Self::Target {
        &self.entries[..self.len]
    }
}

/// The weighted residuals and their Jacobians at the current model, one per observation
/// (None behind a camera). Analytic, by the chain rule through
///   p = R_x (Exp(c_w) (hand_i_from_base Q) + c_t) + t_x,   n = (p_x, p_y) / p_z,
///   x = C dist(n):
/// the cam_from_hand update is a left perturbation (d p / d w_x = -[p - t_x]x), a pose
/// correction's rotation goes through SO(3)'s right Jacobian (Exp(c + d) = Exp(c) Exp(J_r d)).
pub(super) fn linearise(
    model: &MetricModel,
    obs: &[MetricObs],
    hand_from_base: &[Rigid],
    free: &[usize],
    poses: bool,
    w_image: f64,
    ow: &[f64],
) -> Vec<Option<Lin>> {
    let (cam, x) = apply(model, &[0.0; GLOBALS]);
    let g = free.len();
    let rx = x.rotation.to_rotation_matrix().into_inner();
    let tx = x.translation.vector;
    // Per view: hand_i_from_base as corrected, Exp(c_w), and d (hand point) / d (c_w) up to
    // the point-dependent [z]x factor: -Exp(c_w) [z]x J_r(c_w).
    let views: Vec<(Rigid, Matrix3<f64>, Matrix3<f64>)> = hand_from_base
        .iter()
        .zip(&model.pose_corrections)
        .map(|(hb, c)| {
            let w = Vector3::new(c[0], c[1], c[2]);
            let e = Rotation3::from_scaled_axis(w).into_inner();
            (corrected(hb, c, &[0.0; 6]), e, so3_right_jacobian(&w))
        })
        .collect();
    let i = &cam.intrinsics;
    obs.par_iter()
        .zip(ow.par_iter())
        .map(|(o, f)| {
            let w = w_image * f;
            let q = model.points[o.point];
            let (h, e, jr) = &views[o.view];
            let y = h * q;
            let p = rx * y.coords + tx;
            let pr = cam.project_with_jacobian(&Point3::from(p))?;
            let (n, dn, px) = (pr.normalised, pr.distorted, pr.pixel);
            let r = [(px.x - o.x[0]) * w, (px.y - o.x[1]) * w];
            // d pixel / d p, weighted.
            let dpx_dp = pr.d_pixel_d_point * w;
            let (xn, yn) = (n.x, n.y);
            let r2 = xn * xn + yn * yn;
            let mut j = JacobianRow::new();
            let ry = rx * y.coords;
            for (a, &k) in free.iter().enumerate() {
                // d pixel / d parameter k, weighted.
                let col: nalgebra::Vector2<f64> = match k {
                    0 => nalgebra::Vector2::new(dn.x, 0.0) * w,
                    1 => nalgebra::Vector2::new(0.0, dn.y) * w,
                    2 => nalgebra::Vector2::new(dn.y, 0.0) * w,
                    3 => nalgebra::Vector2::new(1.0, 0.0) * w,
                    4 => nalgebra::Vector2::new(0.0, 1.0) * w,
                    5..=9 => {
                        // d dist / d coefficient, then through C.
                        let (ddx, ddy) = match k {
                            5 => (xn * r2, yn * r2),
                            6 => (xn * r2 * r2, yn * r2 * r2),
                            7 => (2.0 * xn * yn, r2 + 2.0 * yn * yn),
                            8 => (r2 + 2.0 * xn * xn, 2.0 * xn * yn),
                            _ => (xn * r2 * r2 * r2, yn * r2 * r2 * r2),
                        };
                        nalgebra::Vector2::new(i.alpha_u * ddx + i.skew * ddy, i.alpha_v * ddy) * w
                    }
                    // d p / d w_x = -[R_x y]x e_k = e_k x (R_x y).
                    10..=12 => dpx_dp * Vector3::ith(k - 10, 1.0).cross(&ry),
                    _ => dpx_dp.column(k - 13).into_owned(),
                };
                j.push((a, [col[0], col[1]]));
            }
            if poses {
                // y = Exp(c_w) z + c_t with z = hand_i_from_base Q.
                let z = hand_from_base[o.view] * q;
                let dp_dw = rx * (-(e * skew(&z.coords)) * jr);
                let a = dpx_dp * dp_dw;
                let b = dpx_dp * rx;
                for k in 0..3 {
                    j.push((g + 6 * o.view + k, [a[(0, k)], a[(1, k)]]));
                }
                for k in 0..3 {
                    j.push((g + 6 * o.view + 3 + k, [b[(0, k)], b[(1, k)]]));
                }
            }
            let rq = rx * h.rotation.to_rotation_matrix().into_inner();
            let jp = dpx_dp * rq;
            Some(Lin { r, j, jp })
        })
        .collect()
}

/// (image sum of squares in px^2, observations predicted, prior sum of squares in sigma units).
pub(super) fn cost(
    model: &MetricModel,
    obs: &[MetricObs],
    hand_from_base: &[Rigid],
    prior: Option<[f64; 6]>,
    ow: &[f64],
) -> (f64, usize, f64) {
    let predictor = Predictor::new(model, hand_from_base);
    let terms: Vec<Option<f64>> = obs
        .par_iter()
        .zip(ow.par_iter())
        .map(|(o, f)| predictor.squared_error(o).map(|e| f * f * e))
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
    let p = prior
        .map(|sd| {
            model
                .pose_corrections
                .iter()
                .map(|c| (0..6).map(|k| (c[k] / sd[k]).powi(2)).sum::<f64>())
                .sum()
        })
        .unwrap_or(0.0);
    (s, n, p)
}

pub(super) fn total(c: (f64, usize, f64), w: f64) -> f64 {
    c.0 * w * w + c.2
}

/// LM's first damping (relative to the normal matrix's diagonal, Marquardt's scaling).
pub(super) const INITIAL_LAMBDA: f64 = 1e-3;

/// The damping a fit from a nearby minimum starts at (the floor of [`lambda_start`]).
pub(super) const WARM_LAMBDA: f64 = 1e-6;

/// The damping a solve starts from: the one handed on, but not below [`WARM_LAMBDA`] (a step
/// too long for the new weights is then caught after a few trials rather than a dozen).
pub(super) fn lambda_start(handed_on: f64) -> f64 {
    handed_on.clamp(WARM_LAMBDA, INITIAL_LAMBDA)
}

/// One LM solve from the damping `lambda` (updated to the last accepted step's); returns
/// (iterations, the undamped reduced normal matrix over the globals and pose corrections).
/// Consecutive solves of one fit (robust rounds, noise rounds) pass the damping on: each
/// starts near the last one's minimum, where a fresh start's heavy damping would spend
/// iterations on steps the model no longer needs.
pub(super) fn solve_lm(
    model: &mut MetricModel,
    obs: &[MetricObs],
    hand_from_base: &[Rigid],
    free: &[usize],
    o: &CalibrateOptions,
    ow: &[f64],
    (max_iterations, function_tolerance): (usize, f64),
    damping: &mut f64,
) -> (usize, DMatrix<f64>) {
    let prior = priors(o);
    let w = if prior.is_some() {
        1.0 / o.image_sigma_px.max(1e-9)
    } else {
        1.0
    };
    let g = free.len();
    let nv = model.pose_corrections.len();
    let np = g + if prior.is_some() { 6 * nv } else { 0 };
    let by_point = observations_by_point(obs, model.points.len());
    // Per view with a pose correction in the fit (none without the prior).
    let mut by_view: Vec<Vec<usize>> = vec![Vec::new(); (np - g) / 6];
    for (k, ob) in obs.iter().enumerate() {
        if let Some(v) = by_view.get_mut(ob.view) {
            v.push(k);
        }
    }
    let problem = MetricProblem {
        obs,
        hand_from_base,
        free,
        prior,
        w,
        ow,
        by_point,
        by_view,
        np,
    };
    let options = crate::optim::Options {
        max_iterations,
        function_tolerance,
        initial_lambda: lambda_start(*damping),
        ..Default::default()
    };
    let (fitted, report, last) = crate::optim::minimise(
        &problem,
        model.clone(),
        &options,
        &mut |t| {
            if t.outcome == crate::optim::Outcome::Accepted {
                tracing::debug!(target: "armcal::calibrate", iteration = t.iteration, cost = t.cost, lambda = t.lambda, "metric fit step");
            }
        },
    );
    *model = fitted;
    *damping = report.lambda;
    let undamped = match last {
        Some(MetricNormal { u, blocks, .. }) => {
            let (reduction, _, _) = reduce_points(&blocks, np, None);
            u - reduction
        }
        None => DMatrix::<f64>::zeros(np, np),
    };
    (report.iterations, undamped)
}

/// The metric fit's least squares ([`solve_lm`]): the free globals, the pose corrections under
/// their prior, and the points, which the damped solve eliminates first (Schur complement, a
/// 3x3 block each).
pub(super) struct MetricProblem<'a> {
    pub(super) obs: &'a [MetricObs],
    pub(super) hand_from_base: &'a [Rigid],
    pub(super) free: &'a [usize],
    pub(super) prior: Option<[f64; 6]>,
    /// The image residuals' weight, 1 / sigma (1 without a prior).
    pub(super) w: f64,
    /// The robust start's weight per observation.
    pub(super) ow: &'a [f64],
    /// Observations by point, and by view where the poses are corrected.
    pub(super) by_point: Vec<Vec<usize>>,
    pub(super) by_view: Vec<Vec<usize>>,
    /// Globals and pose corrections.
    pub(super) np: usize,
}

/// [`MetricProblem`]'s linearisation: U and g over the globals and pose corrections, and the
/// points' blocks.
pub(super) struct MetricNormal {
    pub(super) u: DMatrix<f64>,
    pub(super) gg: DVector<f64>,
    pub(super) blocks: Vec<Option<PointBlock>>,
}

/// A step of [`MetricProblem`]: globals and pose corrections, and each point's move.
pub(super) struct MetricStep {
    pub(super) dg: DVector<f64>,
    pub(super) points: Vec<Option<Vector3<f64>>>,
}

impl crate::optim::Problem for MetricProblem<'_> {
    type State = MetricModel;
    type Normal = MetricNormal;
    type Step = MetricStep;

    fn cost(&self, model: &MetricModel) -> f64 {
        total(
            cost(model, self.obs, self.hand_from_base, self.prior, self.ow),
            self.w,
        )
    }

    fn linearise(&self, model: &MetricModel) -> MetricNormal {
        let (np, g) = (self.np, self.free.len());
        let lin = linearise(
            model,
            self.obs,
            self.hand_from_base,
            self.free,
            self.prior.is_some(),
            self.w,
            self.ow,
        );
        let (mut u, mut gg) = accumulate_normal(&lin, &self.by_view, g, np);
        if let Some(sd) = self.prior {
            for (v, corr) in model.pose_corrections.iter().enumerate() {
                for k in 0..6 {
                    let i = g + 6 * v + k;
                    u[(i, i)] += 1.0 / (sd[k] * sd[k]);
                    gg[i] += corr[k] / (sd[k] * sd[k]);
                }
            }
        }
        // Per point: V_j, the sparse W_j (parameter -> 1x3 row), g_j.
        let blocks: Vec<Option<PointBlock>> = (0..model.points.len())
            .into_par_iter()
            .map(|j| {
                let mut v = Matrix3::zeros();
                // W_j's rows: the globals' at 0..g, then six per view of the point in the
                // order met, each summed in the observations' order.
                let mut rows: Vec<(usize, nalgebra::RowVector3<f64>)> =
                    (0..g).map(|a| (a, nalgebra::RowVector3::zeros())).collect();
                let mut gp = Vector3::zeros();
                for &k in &self.by_point[j] {
                    let Some(l) = &lin[k] else { continue };
                    v += l.jp.transpose() * l.jp;
                    gp += l.jp.transpose() * nalgebra::Vector2::new(l.r[0], l.r[1]);
                    for &(a, ja) in l.j.iter() {
                        let row = nalgebra::RowVector3::new(
                            ja[0] * l.jp[(0, 0)] + ja[1] * l.jp[(1, 0)],
                            ja[0] * l.jp[(0, 1)] + ja[1] * l.jp[(1, 1)],
                            ja[0] * l.jp[(0, 2)] + ja[1] * l.jp[(1, 2)],
                        );
                        let at = if a < g {
                            a
                        } else {
                            let group = g + 6 * ((a - g) / 6);
                            match rows[g..].iter().step_by(6).position(|e| e.0 == group) {
                                Some(i) => g + 6 * i + (a - group),
                                None => {
                                    rows.extend(
                                        (group..group + 6)
                                            .map(|b| (b, nalgebra::RowVector3::zeros())),
                                    );
                                    rows.len() - 6 + (a - group)
                                }
                            }
                        };
                        rows[at].1 += row;
                    }
                }
                rows[g..].sort_by_key(|e| e.0);
                (v.trace() > 0.0).then_some((v, rows, gp))
            })
            .collect();
        MetricNormal { u, gg, blocks }
    }

    fn solve(&self, n: &MetricNormal, lambda: f64) -> Option<MetricStep> {
        let (reduction, rhs_add, vinvs) = reduce_points(&n.blocks, self.np, Some(lambda));
        let mut s = n.u.clone();
        for a in 0..self.np {
            s[(a, a)] += lambda * n.u[(a, a)].max(crate::optim::DIAGONAL_FLOOR);
        }
        s -= reduction;
        let rhs = rhs_add - &n.gg;
        let dg = crate::optim::cholesky::solve(s, &rhs)?;
        let points = n
            .blocks
            .iter()
            .zip(&vinvs)
            .map(|(b, vi)| {
                let (Some((_, wrows, gp)), Some(vi)) = (b, vi) else {
                    return None;
                };
                let mut acc = *gp;
                for (a, wa) in wrows {
                    acc += wa.transpose() * dg[*a];
                }
                Some(-(vi * acc))
            })
            .collect();
        Some(MetricStep { dg, points })
    }

    fn apply(&self, model: &MetricModel, step: &MetricStep) -> MetricModel {
        let g = self.free.len();
        let mut trial = model.clone();
        let mut globals = [0.0; GLOBALS];
        for (a, &k) in self.free.iter().enumerate() {
            globals[k] = step.dg[a];
        }
        let (cam, x) = apply(model, &globals);
        trial.intrinsics = cam.intrinsics;
        trial.distortion = cam.distortion;
        trial.cam_from_hand = x;
        if self.prior.is_some() {
            for (v, corr) in trial.pose_corrections.iter_mut().enumerate() {
                for (k, c) in corr.iter_mut().enumerate() {
                    *c += step.dg[g + 6 * v + k];
                }
            }
        }
        for (p, d) in trial.points.iter_mut().zip(&step.points) {
            if let Some(d) = d {
                *p += d;
            }
        }
        trial
    }
}

/// U = sum J^T J and g = sum J^T r over the globals and pose corrections. An observation's
/// row has the g globals and its own view's six pose entries, so U is the globals' block, one
/// globals-by-pose and one pose block per view, and zeros: the globals' block is summed over
/// every observation while each view's blocks are summed over its own in parallel, every entry
/// in the observations' order (the sums of the dense serial loop, bit for bit). `by_view`: the
/// observations of each view with a pose correction.
pub(super) fn accumulate_normal(
    lin: &[Option<Lin>],
    by_view: &[Vec<usize>],
    g: usize,
    np: usize,
) -> (DMatrix<f64>, DVector<f64>) {
    let globals = || {
        let (mut m, mut r) = (vec![0.0; g * g], vec![0.0; g]);
        for l in lin.iter().flatten() {
            let j = &l.j[..g];
            // The upper triangle (the lower one holds the same sums, commuted).
            for (at, &(a, ja)) in j.iter().enumerate() {
                r[a] += ja[0] * l.r[0] + ja[1] * l.r[1];
                let row = &mut m[a * g..(a + 1) * g];
                for &(b, jb) in &j[at..] {
                    row[b] += ja[0] * jb[0] + ja[1] * jb[1];
                }
            }
        }
        (m, r)
    };
    // Per view: its six pose rows over the globals and over its own six, and their g.
    let per_view = || -> Vec<(Vec<f64>, [[f64; 6]; 6], [f64; 6])> {
        by_view
            .par_iter()
            .enumerate()
            .map(|(_, members)| {
                let (mut pg, mut pp, mut r) = (vec![0.0; 6 * g], [[0.0; 6]; 6], [0.0; 6]);
                for &k in members {
                    let Some(l) = &lin[k] else { continue };
                    let (jg, jv) = l.j.split_at(g);
                    for (i, &(_, ja)) in jv.iter().enumerate() {
                        r[i] += ja[0] * l.r[0] + ja[1] * l.r[1];
                        for (x, &(_, jb)) in pg[i * g..(i + 1) * g].iter_mut().zip(jg) {
                            *x += ja[0] * jb[0] + ja[1] * jb[1];
                        }
                        for (x, &(_, jb)) in pp[i].iter_mut().zip(jv) {
                            *x += ja[0] * jb[0] + ja[1] * jb[1];
                        }
                    }
                }
                (pg, pp, r)
            })
            .collect()
    };
    let ((m, r), blocks) = rayon::join(globals, per_view);
    let mut u = DMatrix::<f64>::zeros(np, np);
    let mut gg = DVector::<f64>::zeros(np);
    for a in 0..g {
        gg[a] = r[a];
        for b in a..g {
            u[(a, b)] = m[a * g + b];
            u[(b, a)] = m[a * g + b];
        }
    }
    for (v, (pg, pp, r)) in blocks.into_iter().enumerate() {
        let base = g + 6 * v;
        for i in 0..6 {
            gg[base + i] = r[i];
            for b in 0..g {
                // u[(b, a)] sums the same products, commuted: the same values.
                u[(base + i, b)] = pg[i * g + b];
                u[(b, base + i)] = pg[i * g + b];
            }
            for c in 0..6 {
                u[(base + i, base + c)] = pp[i][c];
            }
        }
    }
    (u, gg)
}

/// Per point j of the metric fit: V_j = J_j^T J_j (3x3), the sparse W_j (parameter index ->
/// the 1x3 row of J_params^T J_j) and g_j = J_j^T r.
pub(super) type PointBlock = (
    Matrix3<f64>,
    Vec<(usize, nalgebra::RowVector3<f64>)>,
    Vector3<f64>,
);

/// Points summed in one chunk of [`reduce_points`]: a fixed split, so the sums (and the run)
/// are the same bit for bit whatever the thread count.
pub(super) const REDUCE_CHUNKS: usize = 8;

/// The points' part of the Schur complement (H&Z A6.3): sum_j W_j V_j'^-1 W_j^T, the reduced
/// right-hand side sum_j W_j V_j'^-1 g_j and each V_j'^-1, with V_j' damped by `lambda`
/// (V_j + lambda diag V_j) or, for the covariance (`None`), with a relative ridge of 1e-6 (a
/// point seen with little parallax has a nearly singular V_j, whose exact inverse would swamp
/// the complement with rounding errors).
pub(super) fn reduce_points(
    blocks: &[Option<PointBlock>],
    np: usize,
    lambda: Option<f64>,
) -> (DMatrix<f64>, DVector<f64>, Vec<Option<Matrix3<f64>>>) {
    let vinvs: Vec<Option<Matrix3<f64>>> = blocks
        .par_iter()
        .map(|b| {
            let (v, _, _) = b.as_ref()?;
            let damped = match lambda {
                Some(l) => {
                    let mut vd = *v;
                    for d in 0..3 {
                        vd[(d, d)] += l * v[(d, d)].max(1e-12);
                    }
                    vd
                }
                None => v + Matrix3::identity() * (1e-6 * v.trace() / 3.0),
            };
            damped.try_inverse()
        })
        .collect();
    let chunk = blocks.len().div_ceil(REDUCE_CHUNKS).max(1);
    let parts: Vec<(DMatrix<f64>, DVector<f64>)> = blocks
        .par_chunks(chunk)
        .zip(vinvs.par_chunks(chunk))
        .map(|(bs, vis)| {
            // Accumulated transposed (column a holds row a's sums), so the inner loop walks
            // down one column of the column-major matrix; transposed back once per chunk.
            let mut mt = DMatrix::<f64>::zeros(np, np);
            let mut r = DVector::<f64>::zeros(np);
            for (b, vi) in bs.iter().zip(vis) {
                let (Some((_, wrows, gp)), Some(vi)) = (b, vi) else {
                    continue;
                };
                // The rows are sorted by parameter, so the pairs from one on fill the upper
                // triangle (the complement is symmetric; mirrored once at the end).
                for (at, (a, wa)) in wrows.iter().enumerate() {
                    let e = wa * vi;
                    r[*a] += (e * gp)[0];
                    let mut column = mt.column_mut(*a);
                    for (b2, wb) in &wrows[at..] {
                        column[*b2] += e.dot(wb);
                    }
                }
            }
            (mt.transpose(), r)
        })
        .collect();
    let mut m = DMatrix::<f64>::zeros(np, np);
    let mut r = DVector::<f64>::zeros(np);
    for (pm, pr) in parts {
        m += pm;
        r += pr;
    }
    m.fill_lower_triangle_with_upper_triangle();
    (m, r, vinvs)
}

/// The final fit's data: the kept observations, and per observation the square root of its
/// track's weight (1 until [`weigh_tracks`] sets them).
pub(super) struct FinalFit<'a> {
    pub(super) obs: &'a [MetricObs],
    pub(super) hand_from_base: &'a [Rigid],
    pub(super) free: &'a [usize],
    pub(super) ow: Vec<f64>,
    /// The share of the image residuals' expected square sum the weights keep under Gaussian
    /// errors (1 unweighted; [`TrackWeights::consistency`]).
    pub(super) consistency: f64,
    /// The tracks' weights' scale sigma^2 (px^2), once they are set.
    pub(super) track_scale2: Option<f64>,
    /// The observations of each point (indices into `obs`).
    pub(super) by_point: Vec<Vec<usize>>,
}

impl FinalFit<'_> {
    /// The weight of the track whose observations are `members` (not empty).
    pub(super) fn track_weight(&self, members: &[usize]) -> f64 {
        self.ow[members[0]] * self.ow[members[0]]
    }

    /// At most `iterations` of the fit under the noise levels of `o`; the iterations run and
    /// the undamped reduced normal matrix of the globals.
    pub(super) fn solve(
        &self,
        model: &mut MetricModel,
        o: &CalibrateOptions,
        iterations: usize,
        lambda: &mut f64,
    ) -> (usize, DMatrix<f64>) {
        solve_lm(
            model,
            self.obs,
            self.hand_from_base,
            self.free,
            o,
            &self.ow,
            (iterations, FUNCTION_TOLERANCE),
            lambda,
        )
    }
}

/// The observations (indices into `obs`) of each of `points` points, in the observations'
/// order.
pub(super) fn observations_by_point(obs: &[MetricObs], points: usize) -> Vec<Vec<usize>> {
    let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); points];
    for (k, ob) in obs.iter().enumerate() {
        if let Some(list) = by_point.get_mut(ob.point) {
            list.push(k);
        }
    }
    by_point
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::testing::*;

    /// The analytic Jacobians of [`linearise`] equal central differences (every global
    /// parameter, pose corrections and points), on a sequence with distortion, skew and pose
    /// corrections that are not zero.
    #[test]
    fn the_analytic_jacobians_equal_central_differences() {
        let (mut model, obs, hand_from_base) = sequence(5, (0.02, 0.05), 0.3);
        model.intrinsics.skew = 0.7;
        model.distortion = Distortion {
            k1: -0.12,
            k2: 0.05,
            p1: 0.0008,
            p2: -0.0005,
            k3: 0.01,
        };
        model.pose_corrections = (0..hand_from_base.len())
            .map(|v| {
                let s = v as f64;
                [
                    1e-3 * (s - 3.0),
                    5e-4 * s,
                    -8e-4,
                    0.2 * s - 1.0,
                    -0.3,
                    0.1 * s,
                ]
            })
            .collect();
        let free: Vec<usize> = (0..GLOBALS).collect();
        let ow = vec![1.0; obs.len()];
        let a = linearise(&model, &obs, &hand_from_base, &free, true, 2.0, &ow);
        let b = linearise_by_differences(&model, &obs, &hand_from_base, &free, true, 2.0, &ow);
        let mut worst = 0.0f64;
        for (la, lb) in a.iter().zip(&b) {
            let (Some(la), Some(lb)) = (la, lb) else {
                assert!(la.is_none() && lb.is_none());
                continue;
            };
            for c in 0..2 {
                assert!((la.r[c] - lb.r[c]).abs() < 1e-9, "{:?} {:?}", la.r, lb.r);
            }
            assert_eq!(la.j.len(), lb.j.len());
            for ((ia, ja), (ib, jb)) in la.j.iter().zip(lb.j.iter()) {
                assert_eq!(ia, ib);
                for c in 0..2 {
                    let scale = jb[c].abs().max(1.0);
                    worst = worst.max((ja[c] - jb[c]).abs() / scale);
                }
            }
            for k in 0..6 {
                let scale = lb.jp[k].abs().max(1e-3);
                worst = worst.max((la.jp[k] - lb.jp[k]).abs() / scale);
            }
        }
        assert!(worst < 1e-4, "largest relative difference {worst:e}");
    }
}

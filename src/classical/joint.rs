//! The joint refinement classical hand-eye tools end with: the maximum-likelihood fit of the
//! chessboard corners' reprojection error over the intrinsics, the distortion, the hand-eye
//! transform and the board's pose in the base frame, the robot poses held as reported:
//!   x_ij = C dist( cam_from_hand hand_i_from_base base_from_target P_j ),
//! the same model armcal's metric fit uses, with the scene replaced by the rigid board
//! (22 parameters at most, against thousands of corners). Levenberg-Marquardt on central-
//! difference Jacobians (the problem is small and dense); the covariance is
//! sigma^2 (J^T J)^-1 at the solution, sigma^2 the residual variance.

use std::collections::BTreeMap;

use nalgebra::{DMatrix, DVector, Point3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use super::DistortionModel;
use crate::geometry::rigid::{rigid, serde_rigid};
use crate::geometry::{Camera, Distortion, Intrinsics, Rigid};

pub const PARAMS: usize = 22;
pub const PARAM_NAMES: [&str; PARAMS] = [
    "alpha_u",
    "alpha_v",
    "skew",
    "u0",
    "v0",
    "k1",
    "k2",
    "p1",
    "p2",
    "k3",
    "rot_x",
    "rot_y",
    "rot_z",
    "t_x",
    "t_y",
    "t_z",
    "target_rot_x",
    "target_rot_y",
    "target_rot_z",
    "target_t_x",
    "target_t_y",
    "target_t_z",
];
const STEPS: [f64; PARAMS] = [
    1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6, 1e-7, 1e-7, 1e-6, 1e-7, 1e-7, 1e-7, 1e-4, 1e-4, 1e-4,
    1e-7, 1e-7, 1e-7, 1e-4, 1e-4, 1e-4,
];
const MAX_ITERATIONS: usize = 100;
const RELATIVE_DECREASE: f64 = 1e-12;

/// The state of the fit.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JointModel {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    #[serde(with = "serde_rigid")]
    pub cam_from_hand: Rigid,
    #[serde(with = "serde_rigid")]
    pub base_from_target: Rigid,
}

/// A corner seen in a view.
#[derive(Debug, Clone, Copy)]
pub struct CornerObs {
    pub view: usize,
    pub corner: usize,
    pub x: [f64; 2],
}

/// What the fit found.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JointFit {
    pub model: JointModel,
    pub rms_px: f64,
    pub rms_per_view_px: BTreeMap<usize, f64>,
    /// Standard deviations (0 where held fixed); rotations in rad (left perturbations), mm.
    pub std_dev: BTreeMap<String, f64>,
    pub hand_eye_rotation_std_deg: f64,
    pub iterations: usize,
    pub observations: usize,
}

fn apply(m: &JointModel, g: &[f64; PARAMS]) -> (Camera, Rigid, Rigid) {
    let i = &m.intrinsics;
    let d = &m.distortion;
    let cam = Camera {
        width: 0,
        height: 0,
        intrinsics: Intrinsics {
            alpha_u: i.alpha_u + g[0],
            alpha_v: i.alpha_v + g[1],
            skew: i.skew + g[2],
            u0: i.u0 + g[3],
            v0: i.v0 + g[4],
        },
        distortion: Distortion {
            k1: d.k1 + g[5],
            k2: d.k2 + g[6],
            p1: d.p1 + g[7],
            p2: d.p2 + g[8],
            k3: d.k3 + g[9],
        },
    };
    let x = rigid(
        Rotation3::from_scaled_axis(Vector3::new(g[10], g[11], g[12]))
            * m.cam_from_hand.rotation.to_rotation_matrix(),
        m.cam_from_hand.translation.vector + Vector3::new(g[13], g[14], g[15]),
    );
    let b = rigid(
        Rotation3::from_scaled_axis(Vector3::new(g[16], g[17], g[18]))
            * m.base_from_target.rotation.to_rotation_matrix(),
        m.base_from_target.translation.vector + Vector3::new(g[19], g[20], g[21]),
    );
    (cam, x, b)
}

/// Predicted pixel of a board corner in a view with robot pose `hand_from_base`.
pub fn predict(m: &JointModel, hand_from_base: &Rigid, p_target: &Point3<f64>) -> Option<[f64; 2]> {
    let (cam, x, b) = apply(m, &[0.0; PARAMS]);
    cam.project(&(x * (hand_from_base * (b * p_target))))
        .map(|p| [p.x, p.y])
}

fn residuals(
    m: &JointModel,
    g: &[f64; PARAMS],
    obs: &[CornerObs],
    hand_from_base: &[Rigid],
    object: &[Point3<f64>],
) -> DVector<f64> {
    let (cam, x, b) = apply(m, g);
    let mut r = DVector::zeros(2 * obs.len());
    for (k, o) in obs.iter().enumerate() {
        // A corner behind the camera gets a large, smooth-free penalty; it never happens at
        // a sensible start.
        let p = cam
            .project(&(x * (hand_from_base[o.view] * (b * object[o.corner]))))
            .map(|p| [p.x, p.y])
            .unwrap_or([1e6, 1e6]);
        r[2 * k] = p[0] - o.x[0];
        r[2 * k + 1] = p[1] - o.x[1];
    }
    r
}

fn free_params(model: DistortionModel, skew: bool) -> Vec<usize> {
    (0..PARAMS)
        .filter(|&k| match k {
            2 => skew,
            7 | 8 => model.tangential,
            9 => model.k3,
            _ => true,
        })
        .collect()
}

fn absorb(m: &mut JointModel, g: &[f64; PARAMS]) {
    let (cam, x, b) = apply(m, g);
    m.intrinsics = cam.intrinsics;
    m.distortion = cam.distortion;
    m.cam_from_hand = x;
    m.base_from_target = b;
}

fn jacobian(
    m: &JointModel,
    free: &[usize],
    obs: &[CornerObs],
    hand_from_base: &[Rigid],
    object: &[Point3<f64>],
) -> DMatrix<f64> {
    let mut j = DMatrix::zeros(2 * obs.len(), free.len());
    for (c, &k) in free.iter().enumerate() {
        let mut gp = [0.0; PARAMS];
        let mut gm = [0.0; PARAMS];
        gp[k] = STEPS[k];
        gm[k] = -STEPS[k];
        let rp = residuals(m, &gp, obs, hand_from_base, object);
        let rm = residuals(m, &gm, obs, hand_from_base, object);
        j.set_column(c, &((rp - rm) / (2.0 * STEPS[k])));
    }
    j
}

/// [`fit`]'s least squares over the free parameters (see [`free_params`]).
struct JointProblem<'a> {
    free: &'a [usize],
    obs: &'a [CornerObs],
    hand_from_base: &'a [Rigid],
    object: &'a [Point3<f64>],
}

impl crate::optim::Problem for JointProblem<'_> {
    type State = JointModel;
    type Normal = crate::optim::DenseNormal;
    type Step = DVector<f64>;

    fn cost(&self, m: &JointModel) -> f64 {
        residuals(
            m,
            &[0.0; PARAMS],
            self.obs,
            self.hand_from_base,
            self.object,
        )
        .norm_squared()
    }

    fn linearise(&self, m: &JointModel) -> crate::optim::DenseNormal {
        let r = residuals(
            m,
            &[0.0; PARAMS],
            self.obs,
            self.hand_from_base,
            self.object,
        );
        let j = jacobian(m, self.free, self.obs, self.hand_from_base, self.object);
        crate::optim::DenseNormal::from_jacobian(&j, &r)
    }

    fn solve(&self, n: &crate::optim::DenseNormal, lambda: f64) -> Option<DVector<f64>> {
        crate::optim::solve_dense(n, lambda)
    }

    fn apply(&self, m: &JointModel, step: &DVector<f64>) -> JointModel {
        let mut g = [0.0; PARAMS];
        for (c, &k) in self.free.iter().enumerate() {
            g[k] = step[c];
        }
        let mut out = m.clone();
        absorb(&mut out, &g);
        out
    }
}

/// Corner observations of board views `(image, corners)`, those whose image `keep` accepts.
pub fn observations(
    views: &[(usize, Vec<[f64; 2]>)],
    keep: impl Fn(usize) -> bool,
) -> Vec<CornerObs> {
    let mut obs = Vec::new();
    for (i, c) in views {
        if !keep(*i) {
            continue;
        }
        for (k, x) in c.iter().enumerate() {
            obs.push(CornerObs {
                view: *i,
                corner: k,
                x: *x,
            });
        }
    }
    obs
}

/// What the joint fit's hold-out gave ([`holdout`]).
#[derive(Debug, Clone)]
pub struct Holdout {
    /// The fit on the training views.
    pub fit: JointFit,
    /// Every held-out corner's prediction error, px (infinite where it projects behind).
    pub errors: Vec<f64>,
    /// Each held-out view's RMS prediction error, px, by image index.
    pub per_view_rms_px: Vec<(usize, f64)>,
}

/// The hold-out check of the joint fit: fitted from `start` on the views `(image, corners)`
/// that [`crate::classical::is_held_out`] keeps for training (every `every`-th image held
/// out), then each held-out view's corners predicted from its robot pose alone.
pub fn holdout(
    start: JointModel,
    object: &[Point3<f64>],
    views: &[(usize, Vec<[f64; 2]>)],
    hand_from_base: &[Rigid],
    model: DistortionModel,
    every: usize,
) -> Holdout {
    use crate::classical::is_held_out;
    let train = observations(views, |i| !is_held_out(i, every));
    let fit = fit(start, object, &train, hand_from_base, model, false);
    let mut errors = Vec::new();
    let mut per_view_rms_px = Vec::new();
    for (i, c) in views.iter().filter(|(i, _)| is_held_out(*i, every)) {
        let mut s = 0.0;
        for (k, x) in c.iter().enumerate() {
            let e = predict(&fit.model, &hand_from_base[*i], &object[k])
                .map(|p| ((p[0] - x[0]).powi(2) + (p[1] - x[1]).powi(2)).sqrt())
                .unwrap_or(f64::INFINITY);
            s += e * e;
            errors.push(e);
        }
        per_view_rms_px.push((*i, (s / c.len().max(1) as f64).sqrt()));
    }
    Holdout {
        fit,
        errors,
        per_view_rms_px,
    }
}

/// Fits the model from `start`. `hand_from_base[i]` is (base_from_hand_i)^-1 as reported.
pub fn fit(
    start: JointModel,
    object: &[Point3<f64>],
    obs: &[CornerObs],
    hand_from_base: &[Rigid],
    model: DistortionModel,
    skew: bool,
) -> JointFit {
    let free = free_params(model, skew);
    let mut m = start;
    if !skew {
        m.intrinsics.skew = 0.0;
    }
    if !model.tangential {
        m.distortion.p1 = 0.0;
        m.distortion.p2 = 0.0;
    }
    if !model.k3 {
        m.distortion.k3 = 0.0;
    }
    let problem = JointProblem {
        free: &free,
        obs,
        hand_from_base,
        object,
    };
    let options = crate::optim::Options::new(MAX_ITERATIONS, RELATIVE_DECREASE);
    let (m, report, _) = crate::optim::minimise(&problem, m, &options, &mut |_| {});
    let (cost, iterations) = (report.cost, report.iterations);
    let r = residuals(&m, &[0.0; PARAMS], obs, hand_from_base, object);
    // Covariance at the solution.
    let j = jacobian(&m, &free, obs, hand_from_base, object);
    let jtj = j.transpose() * &j;
    let dof = (2 * obs.len()).saturating_sub(free.len()).max(1);
    let s2 = cost / dof as f64;
    let mut std_dev: BTreeMap<String, f64> =
        PARAM_NAMES.iter().map(|k| (k.to_string(), 0.0)).collect();
    if let Some(inv) = jtj.try_inverse() {
        for (c, &k) in free.iter().enumerate() {
            std_dev.insert(
                PARAM_NAMES[k].to_string(),
                (inv[(c, c)].max(0.0) * s2).sqrt(),
            );
        }
    }
    let rot = ["rot_x", "rot_y", "rot_z"]
        .iter()
        .map(|k| std_dev.get(*k).copied().unwrap_or(0.0).powi(2))
        .sum::<f64>()
        .sqrt()
        .to_degrees();
    let mut per: BTreeMap<usize, (f64, usize)> = BTreeMap::new();
    for (k, o) in obs.iter().enumerate() {
        let e = per.entry(o.view).or_insert((0.0, 0));
        e.0 += r[2 * k].powi(2) + r[2 * k + 1].powi(2);
        e.1 += 1;
    }
    JointFit {
        model: m,
        rms_px: (cost / obs.len().max(1) as f64).sqrt(),
        rms_per_view_px: per
            .into_iter()
            .map(|(v, (s, c))| (v, (s / c as f64).sqrt()))
            .collect(),
        std_dev,
        hand_eye_rotation_std_deg: rot,
        iterations,
        observations: obs.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// A board seen from 12 hand poses with 0.1 px noise: the truth, the board's points, the
    /// hand_from_base poses and the corners.
    fn scene() -> (JointModel, Vec<Point3<f64>>, Vec<Rigid>, Vec<CornerObs>) {
        let board = crate::classical::Board::parse("8x6", 28.5).unwrap();
        let truth = JointModel {
            intrinsics: Intrinsics {
                alpha_u: 1000.0,
                alpha_v: 1004.0,
                skew: 0.0,
                u0: 322.0,
                v0: 241.0,
            },
            distortion: Distortion {
                k1: -0.2,
                k2: 0.15,
                ..Default::default()
            },
            cam_from_hand: rigid(
                Rotation3::from_scaled_axis(Vector3::new(0.05, -0.1, 1.5)),
                Vector3::new(30.0, -20.0, 60.0),
            ),
            base_from_target: rigid(
                Rotation3::from_scaled_axis(Vector3::new(3.1, 0.0, 0.0)),
                Vector3::new(500.0, -100.0, 0.0),
            ),
        };
        let object = board.object_points();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let noise = Normal::new(0.0, 0.1).unwrap();
        let mut hand_from_base = Vec::new();
        let mut obs = Vec::new();
        for v in 0..12 {
            // The hand looks down at the board from about 500 mm, turning about each axis.
            let a = v as f64;
            let cam_from_target = rigid(
                Rotation3::from_scaled_axis(Vector3::new(
                    0.2 * (a * 0.7).sin(),
                    0.2 * (a * 1.3).cos(),
                    0.3 * a,
                )),
                Vector3::new(-100.0 + 5.0 * a, -70.0, 500.0 + 10.0 * a),
            );
            let h =
                truth.cam_from_hand.inverse() * cam_from_target * truth.base_from_target.inverse();
            for (k, p) in object.iter().enumerate() {
                let x = predict(&truth, &h, p).unwrap();
                obs.push(CornerObs {
                    view: v,
                    corner: k,
                    x: [x[0] + noise.sample(&mut rng), x[1] + noise.sample(&mut rng)],
                });
            }
            hand_from_base.push(h);
        }
        (truth, object, hand_from_base, obs)
    }

    #[test]
    fn recovers_the_truth_from_a_perturbed_start() {
        let (truth, object, hand_from_base, obs) = scene();
        let mut start = truth.clone();
        start.intrinsics.alpha_u *= 1.03;
        start.intrinsics.alpha_v *= 0.98;
        start.intrinsics.u0 += 8.0;
        start.distortion = Distortion::default();
        start.cam_from_hand = rigid(
            Rotation3::from_scaled_axis(Vector3::new(0.02, 0.0, -0.02)),
            Vector3::new(5.0, 5.0, -5.0),
        ) * start.cam_from_hand;
        let f = fit(
            start,
            &object,
            &obs,
            &hand_from_base,
            DistortionModel::default(),
            false,
        );
        let m = &f.model;
        let du = m.intrinsics.alpha_u - truth.intrinsics.alpha_u;
        assert!(
            du.abs() < 4.0 * f.std_dev["alpha_u"] + 1e-9,
            "{du} {:?}",
            f.std_dev
        );
        assert!((m.intrinsics.u0 - 322.0).abs() < 4.0 * f.std_dev["u0"]);
        let rot = (m.cam_from_hand.rotation.inverse() * truth.cam_from_hand.rotation).angle();
        assert!(
            rot.to_degrees() < 4.0 * f.hand_eye_rotation_std_deg,
            "{rot}"
        );
        // The residual RMS estimates the injected noise (0.1 px per coordinate).
        let per_coord = f.rms_px / 2f64.sqrt();
        assert!((per_coord - 0.1).abs() < 0.01, "{}", f.rms_px);
    }

    #[test]
    fn the_holdout_fits_the_training_views_and_predicts_every_fourth() {
        let (truth, object, hand_from_base, obs) = scene();
        let mut views: Vec<(usize, Vec<[f64; 2]>)> = Vec::new();
        for o in &obs {
            if views.last().is_none_or(|v| v.0 != o.view) {
                views.push((o.view, Vec::new()));
            }
            if let Some(v) = views.last_mut() {
                v.1.push(o.x);
            }
        }
        let h = holdout(
            truth,
            &object,
            &views,
            &hand_from_base,
            DistortionModel::default(),
            4,
        );
        let held: Vec<usize> = h.per_view_rms_px.iter().map(|p| p.0).collect();
        assert_eq!(held, vec![3, 7, 11]);
        assert_eq!(h.fit.observations, 9 * object.len());
        assert_eq!(h.errors.len(), 3 * object.len());
        // 0.1 px of noise per coordinate: a prediction error of about 0.14 px per corner, plus
        // what the fit's own errors add.
        for (i, rms) in &h.per_view_rms_px {
            assert!(*rms > 0.05 && *rms < 0.3, "view {i}: {rms}");
        }
    }
}

//! The metric bundle adjustment (beyond the paper, as the best tools finish it): the
//! maximum-likelihood fit of the reprojection error over the intrinsics C (alpha_u, alpha_v,
//! skew, u0, v0), OpenCV's lens distortion (k1, k2 and optionally p1, p2, k3), the hand-eye
//! transform X = cam_from_hand and the metric points Q_j (robot-base frame), with the image of
//! point j in view i predicted by
//!   x_ij = C dist( X hand_i_from_base Q_j )      (docs/conventions.md, "the paper's symbols"),
//! the robot poses held as given. The points are eliminated by the Schur complement, leaving a
//! small dense system over the camera parameters; the covariance of those parameters is
//! sigma^2 (J^T J)^-1 reduced over the points (the Schur complement at the solution), with
//! sigma^2 the residual variance, so every intrinsic and hand-eye parameter has a standard
//! deviation. Jacobians are central differences (16 global parameters: cheap).
//!
//! Robot kinematics are not exact. Optionally each reported pose gets a small correction
//! hand_i_from_base <- exp([w_i, t_i]) hand_i_from_base, 6 parameters a view, under a Gaussian
//! prior of `pose_prior_deg` and `pose_prior_mm`; the image residuals then count with weight
//! 1 / `image_sigma_px`^2, and the corrections are reported per pose in deg and mm. With
//! `estimate_noise` the three noise levels (image px, pose deg, pose mm) are not taken as given
//! but estimated from the fit by variance component estimation (Foerstner 1979): each group's
//! weighted residual square sum over its share of the redundancy, re-weighted and refitted until
//! they agree; so the weights and the covariance follow the robot and camera at hand. The
//! covariance is clustered by track (the sandwich S^-1 B S^-1 with B = sum_j g_j g_j^T over
//! the tracks' gradients, [`track_clustered_covariance`]): a track's observations are aligned
//! to one reference patch and share part of their errors, which sigma^2 S^-1 (the reduced
//! chi-square times the inverse, the option's off state) counts as independent.
//!
//! Each track weighs by how well its observations agree on one point ([`weigh_tracks`]:
//! Student's t over the tracks, capped at 1, refitted with the noise levels): a feature that
//! moves with the viewpoint (where one surface's edge crosses another's texture at another
//! depth, a board's rim over the table) has a misfit that is systematic, not noise, and under
//! any outlier threshold; with its weight the covariance's bread is the weighed objective's
//! Hessian ([`robust_bread`]).
//!
//! Views the projective stage left weak (few observations) are tied in through the robot:
//! their other tracks are triangulated from cam_from_base_i = X hand_i_from_base
//! ([`add_weak_view_tracks`]). [`holdout`] is the self-check: a fit without every k-th view
//! predicts those views from their robot poses alone.
//!
//! The corrections make the camera right, but a new view comes with its reported pose only:
//! [`refit_for_reported_poses`] refits X and the points with the camera held and the poses as
//! reported, the transform that places views best from the robot's poses where its kinematic
//! errors are systematic. The self-check predicts through both, and says which predicts better.

pub mod sequence;

use nalgebra::{DMatrix, DVector, Matrix3, Point2, Point3, Rotation3, SMatrix, Vector2, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::rigid::rigid;
use crate::geometry::rotation::{skew, so3_right_jacobian};
use crate::geometry::{Camera, Distortion, Intrinsics, Rigid};

/// Global parameters: alpha_u, alpha_v, skew, u0, v0, k1, k2, p1, p2, k3, rotation update
/// (3, rad, left perturbation of cam_from_hand), translation (3, mm).
pub const GLOBALS: usize = 16;
pub const PARAM_NAMES: [&str; GLOBALS] = [
    "alpha_u", "alpha_v", "skew", "u0", "v0", "k1", "k2", "p1", "p2", "k3", "rot_x", "rot_y",
    "rot_z", "t_x", "t_y", "t_z",
];
/// Observations further off than this many times `max_reprojection_px` at the start are
/// removed before the first solve.
const START_GATE_FACTOR: f64 = 10.0;
/// Rounds of the robust start, the scale shrinking by this factor each round, and the LM
/// iterations of each round.
const MAX_ROBUST_ROUNDS: usize = 8;
const ROBUST_SHRINK: f64 = 3.0;
const ROBUST_ROUND_ITERATIONS: usize = 15;
/// A robust round stops at this relative decrease of its cost, as the projective mapper's
/// intermediate adjustments do (`intermediate_function_tolerance`): each round is the start
/// of the next (under other weights), and the last one the start of the final fit, which
/// converges to [`FUNCTION_TOLERANCE`] from there. Past it, a round's iterations move the cost
/// by under 0.01 % of itself and change which observations the final fit's pixel gate keeps
/// by a few (tabb1: 46 785 against 46 784; its figures by at most 0.004 of their standard
/// deviations).
const ROBUST_ROUND_TOLERANCE: f64 = 1e-4;

/// Bounds of the estimated robot pose noise, deg and mm per axis. Below the lower bounds the
/// corrections are numerically nil (far under any arm's repeatability, about 0.01 mm), and the
/// bound keeps the normal matrix conditioned; above the upper ones a "correction" is no longer a
/// kinematic error but another pose, and the poses would carry no information.
pub const POSE_NOISE_DEG: (f64, f64) = (1e-4, 1.0);
pub const POSE_NOISE_MM: (f64, f64) = (1e-3, 10.0);
/// Bounds of the estimated image noise, px.
const IMAGE_NOISE_PX: (f64, f64) = (0.01, 10.0);
/// Rounds of variance component estimation, and the factor within which an estimate counts as
/// converged.
const NOISE_ROUNDS: usize = 4;
/// LM iterations of each re-weighted fit (a warm start; a last full solve follows if capped).
const NOISE_ROUND_ITERATIONS: usize = 8;
const NOISE_TOLERANCE: f64 = 0.05;
/// Largest contraction ratio the extrapolation of the noise rounds trusts (a step at most 4
/// times the plain re-weighting's).
const MAX_NOISE_CONTRACTION: f64 = 0.75;
/// A noise group (pose rotations, pose translations) whose share of redundancy falls below this
/// is no longer re-estimated.
const MIN_REDUNDANCY_SHARE: f64 = 0.2;
/// Degrees of freedom of Student's t over the tracks' weights ([`weigh_tracks`]): 4, the
/// value Lange, Little & Taylor (1989) recommend where nothing is known of the tails; a track
/// whose residuals are twice the rest's then weighs about a third.
const TRACK_T_DOF: f64 = 4.0;
/// The tracks' weights count as converged when none moves by more than this.
const TRACK_WEIGHT_TOLERANCE: f64 = 0.02;
/// Iterations and relative tolerance of the scale's fixed point within one re-weighting.
const SCALE_ITERATIONS: usize = 100;
const SCALE_TOLERANCE: f64 = 1e-9;
/// Re-weighting rounds at most (track weights and noise levels together).
const REWEIGHT_ROUNDS: usize = 8;
/// A track weighing less than this counts as down-weighted in the report.
pub const DOWN_WEIGHTED_BELOW: f64 = 0.5;

/// A point (in the frame the poses map from) from its pixels in several views: the linear
/// (DLT) triangulation in normalised coordinates (H&Z 12.2); `views` holds each view's
/// cam_from_frame and pixel. `None` where a pixel cannot be unprojected or the point lies at
/// infinity.
pub fn triangulate_metric(cam: &Camera, views: &[(Rigid, [f64; 2])]) -> Option<Point3<f64>> {
    let mut a = DMatrix::<f64>::zeros(2 * views.len(), 4);
    for (k, (pose, x)) in views.iter().enumerate() {
        let n = cam.unproject(Point2::new(x[0], x[1]))?;
        let m = pose.to_homogeneous();
        for c in 0..4 {
            a[(2 * k, c)] = n.x * m[(2, c)] - m[(0, c)];
            a[(2 * k + 1, c)] = n.y * m[(2, c)] - m[(1, c)];
        }
    }
    let svd = a.svd(false, true);
    let k = svd.singular_values.imin();
    let h = svd.v_t?.row(k).into_owned();
    if h[3].abs() < 1e-12 {
        return None;
    }
    Some(Point3::new(h[0] / h[3], h[1] / h[3], h[2] / h[3]))
}

/// Gauss-Newton steps of [`triangulate_optimal`] at most; it stops earlier once a step moves
/// the point by less than [`TRIANGULATION_TOLERANCE`] of its distance from the origin.
const TRIANGULATION_ITERATIONS: usize = 20;
const TRIANGULATION_TOLERANCE: f64 = 1e-10;

/// The metric fit stops when an accepted step lowers the cost by less than this share, the
/// projective bundle adjustment's default (and Ceres's): on tabb1 the fit's last iterations
/// below it moved no figure by more than 0.003 of its standard deviation.
const FUNCTION_TOLERANCE: f64 = 1e-6;

/// The point that minimises the sum of squared pixel reprojection errors over `views` (the
/// gold standard of H&Z 12.5 for known cameras), by Gauss-Newton from the linear
/// [`triangulate_metric`]. The linear solution weighs each view by its algebraic error, which
/// depends on depth and on the distortion; this one weighs every pixel alike. `None` where the
/// linear one is, or where the point ends behind a camera.
pub fn triangulate_optimal(cam: &Camera, views: &[(Rigid, [f64; 2])]) -> Option<Point3<f64>> {
    let mut q = triangulate_metric(cam, views)?;
    for _ in 0..TRIANGULATION_ITERATIONS {
        let mut h = Matrix3::<f64>::zeros();
        let mut g = Vector3::<f64>::zeros();
        for (cam_from_frame, x) in views {
            let pr = cam.project_with_jacobian(&(cam_from_frame * q))?;
            let r = Vector2::new(pr.pixel.x - x[0], pr.pixel.y - x[1]);
            let j = pr.d_pixel_d_point * cam_from_frame.rotation.to_rotation_matrix().matrix();
            h += j.transpose() * j;
            g += j.transpose() * r;
        }
        let step = h.cholesky()?.solve(&g);
        q -= step;
        if step.norm() <= TRIANGULATION_TOLERANCE * (1.0 + q.coords.norm()) {
            break;
        }
    }
    views
        .iter()
        .all(|(pose, _)| (pose * q).z > 0.0)
        .then_some(q)
}

/// Each point whose median reprojection error exceeds `scale` px is triangulated again from
/// its observations through the current cameras (linear, in normalised coordinates), and the
/// new position kept where its median error is lower.
fn retriangulate(model: &mut MetricModel, obs: &[MetricObs], hand_from_base: &[Rigid], scale: f64) {
    let (cam, x) = apply(model, &[0.0; GLOBALS]);
    let mut by_point: Vec<Vec<&MetricObs>> = vec![Vec::new(); model.points.len()];
    for ob in obs {
        by_point[ob.point].push(ob);
    }
    let poses: Vec<Rigid> = hand_from_base
        .iter()
        .zip(&model.pose_corrections)
        .map(|(h, c)| x * corrected(h, c, &[0.0; 6]))
        .collect();
    let median_error = |q: &Point3<f64>, list: &[&MetricObs]| -> f64 {
        let mut e: Vec<f64> = list
            .iter()
            .map(|ob| {
                cam.project(&(poses[ob.view] * q))
                    .map(|p| ((p.x - ob.x[0]).powi(2) + (p.y - ob.x[1]).powi(2)).sqrt())
                    .unwrap_or(f64::INFINITY)
            })
            .collect();
        e.sort_by(|a, b| a.total_cmp(b));
        e.get(e.len() / 2).copied().unwrap_or(f64::INFINITY)
    };
    let updates: Vec<Option<Point3<f64>>> = by_point
        .par_iter()
        .enumerate()
        .map(|(j, list)| {
            if list.len() < 2 {
                return None;
            }
            let now = median_error(&model.points[j], list);
            if now <= scale {
                return None;
            }
            let views: Vec<(Rigid, [f64; 2])> =
                list.iter().map(|ob| (poses[ob.view], ob.x)).collect();
            let q = triangulate_metric(&cam, &views)?;
            (median_error(&q, list) < now).then_some(q)
        })
        .collect();
    for (p, u) in model.points.iter_mut().zip(updates) {
        if let Some(q) = u {
            *p = q;
        }
    }
}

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
    /// Per-pose corrections of the robot poses under this prior (deg, per axis); `None`: the
    /// poses are held as given (so is 0). The default suits an industrial arm's kinematics; holding the
    /// poses fixed biased the sample's focal lengths by 0.3% (its robot noise: 0.02 deg).
    pub pose_prior_deg: Option<f64>,
    /// ... and this one (mm, per axis).
    pub pose_prior_mm: Option<f64>,
    /// Standard deviation of an image measurement, px (weights the image residuals against the
    /// pose priors).
    pub image_sigma_px: f64,
    /// A hand-eye translation longer than this is refused as implausible, mm (a camera on a
    /// robot's hand sits within its tool's reach; the sets measured here: 0 to 280 mm).
    pub max_hand_eye_mm: f64,
    /// Estimate the robot's pose noise and the image noise from the fit itself (variance
    /// component estimation): `pose_prior_deg`, `pose_prior_mm` and `image_sigma_px` are then
    /// only the starting values. Off: they are used as given.
    pub estimate_noise: bool,
    /// The self-check: fit again without every k-th view and predict those views from their
    /// robot poses alone (0 or 1: no check).
    pub holdout_every: usize,
    /// Refit the hand-eye transform, the camera held, for the robot poses as reported (see
    /// [`refit_for_reported_poses`]): reported beside the fit's, and the self-check predicts
    /// through it.
    pub reported_poses_hand_eye: bool,
    /// The standard deviations from the covariance clustered by track (the sandwich
    /// S^-1 B S^-1, B summing each track's outer product of its gradient): it holds whatever
    /// the errors of one track's observations share, as the sub-pixel refinement's do (each
    /// is aligned to one reference patch; two observations of a track correlate about 0.4 on
    /// rendered sequences). Off: sigma^2 S^-1, which takes every observation's error as
    /// independent, and on rendered sequences with known truth gave intrinsics 1.3 to 2 of
    /// their standard deviations off on average (README, "Benchmarks", `sigmas`).
    pub track_clustered_covariance: bool,
    /// Weigh each track by how well its observations agree on one point (Student's t over
    /// the tracks, [`weigh_tracks`]): a feature that is not a fixed point of the scene (where
    /// one surface's edge crosses another's texture, a board's rim over the table, a highlight)
    /// moves with the viewpoint, and its misfit is systematic rather than noise. Off: every
    /// track weighs the same.
    pub track_weights: bool,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        CalibrateOptions {
            skew: true,
            tangential: false,
            k3: false,
            max_iterations: 50,
            max_reprojection_px: 3.0,
            pose_prior_deg: Some(0.05),
            pose_prior_mm: Some(0.1),
            image_sigma_px: 0.3,
            max_hand_eye_mm: 1500.0,
            estimate_noise: true,
            holdout_every: 4,
            reported_poses_hand_eye: true,
            track_clustered_covariance: true,
            track_weights: true,
        }
    }
}

impl CalibrateOptions {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.max_reprojection_px > 0.0) || !(self.image_sigma_px > 0.0) {
            return Err(
                "calibrate.max_reprojection_px and calibrate.image_sigma_px must be positive"
                    .into(),
            );
        }
        if !(self.max_hand_eye_mm > 0.0) {
            return Err("calibrate.max_hand_eye_mm must be positive".into());
        }
        if self.pose_prior_deg.is_some_and(|v| v < 0.0)
            || self.pose_prior_mm.is_some_and(|v| v < 0.0)
        {
            return Err(
                "calibrate.pose_prior_deg and calibrate.pose_prior_mm must not be negative".into(),
            );
        }
        Ok(())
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
    /// Per view: rotation vector (rad) and translation (mm) of the pose correction.
    pub pose_corrections: Vec<[f64; 6]>,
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
    /// sqrt of the reduced chi-square (1 when the noise model is right).
    pub sigma_scale: f64,
    /// Per view: the pose correction's rotation (deg) and translation (mm), if estimated.
    pub pose_corrections_deg_mm: Vec<[f64; 2]>,
    /// The covariance of cam_from_hand's rotation (rad, left perturbation) and translation
    /// (mm), 6x6 in that order.
    #[serde(default)]
    pub hand_eye_covariance: Option<Vec<Vec<f64>>>,
    /// The noise levels the final fit weighed with (estimated where `estimate_noise`): image
    /// px, and the robot poses' deg and mm per axis (`None` where the poses were held).
    #[serde(default)]
    pub noise: Option<NoiseLevels>,
    /// How the tracks were weighed (`None` where `track_weights` is off).
    #[serde(default)]
    pub track_weights: Option<TrackWeighting>,
}

/// The tracks' weights of the final fit ([`weigh_tracks`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackWeighting {
    /// Tracks (points) the final fit weighed.
    pub tracks: usize,
    /// Of those, the ones weighing less than [`DOWN_WEIGHTED_BELOW`] (0.5).
    pub down_weighted: usize,
    /// The observations' mean weight.
    pub mean_weight: f64,
    /// Re-weighting rounds run.
    pub rounds: usize,
}

impl TrackWeighting {
    /// The weighting in words, as `calibrate` and the report's verdict print it: "1339 of
    /// 5783 weigh under 0.5 (...), mean weight 0.74; ...".
    pub fn words(&self) -> String {
        format!(
            "{} of {} weigh under {} (poorly located features, and ones that move with the viewpoint, such as one surface's edge over another's texture), mean weight {:.2}; the image noise above is the agreeing tracks'",
            self.down_weighted, self.tracks, DOWN_WEIGHTED_BELOW, self.mean_weight
        )
    }
}

/// Standard deviations of the two kinds of measurement, and how they were found.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NoiseLevels {
    pub image_px: f64,
    pub pose_deg: f64,
    pub pose_mm: f64,
    /// Re-weighted fits of the variance component estimation (0: the options' values).
    pub rounds: usize,
    /// Whether an estimate reached a bound of [`POSE_NOISE_DEG`] or [`POSE_NOISE_MM`].
    pub at_bound: bool,
}

fn apply(model: &MetricModel, g: &[f64; GLOBALS]) -> (Camera, Rigid) {
    let i = Intrinsics {
        alpha_u: model.intrinsics.alpha_u + g[0],
        alpha_v: model.intrinsics.alpha_v + g[1],
        skew: model.intrinsics.skew + g[2],
        u0: model.intrinsics.u0 + g[3],
        v0: model.intrinsics.v0 + g[4],
    };
    let d = &model.distortion;
    let d = Distortion {
        k1: d.k1 + g[5],
        k2: d.k2 + g[6],
        p1: d.p1 + g[7],
        p2: d.p2 + g[8],
        k3: d.k3 + g[9],
    };
    let r = Rotation3::from_scaled_axis(Vector3::new(g[10], g[11], g[12]))
        * model.cam_from_hand.rotation.to_rotation_matrix();
    let t = model.cam_from_hand.translation.vector + Vector3::new(g[13], g[14], g[15]);
    (
        Camera {
            width: 0,
            height: 0,
            intrinsics: i,
            distortion: d,
        },
        rigid(r, t),
    )
}

/// A reported pose with its estimated correction applied: exp([w, t]) hand_i_from_base.
pub fn corrected_pose(hand_from_base: &Rigid, correction: &[f64; 6]) -> Rigid {
    corrected(hand_from_base, correction, &[0.0; 6])
}

fn corrected(hand_from_base: &Rigid, c: &[f64; 6], d: &[f64; 6]) -> Rigid {
    rigid(
        Rotation3::from_scaled_axis(Vector3::new(c[0] + d[0], c[1] + d[1], c[2] + d[2])),
        Vector3::new(c[3] + d[3], c[4] + d[4], c[5] + d[5]),
    ) * hand_from_base
}

/// The model's camera, cam_from_hand and corrected hand poses, made once for predicting many
/// observations (the same arithmetic as per observation, so the same bits).
struct Predictor<'a> {
    cam: Camera,
    cam_from_hand: Rigid,
    hand_from_base: Vec<Rigid>,
    points: &'a [Point3<f64>],
}

impl<'a> Predictor<'a> {
    fn new(model: &'a MetricModel, hand_from_base: &[Rigid]) -> Predictor<'a> {
        let (cam, cam_from_hand) = apply(model, &[0.0; GLOBALS]);
        Predictor {
            cam,
            cam_from_hand,
            hand_from_base: hand_from_base
                .iter()
                .zip(&model.pose_corrections)
                .map(|(h, c)| corrected(h, c, &[0.0; 6]))
                .collect(),
            points: &model.points,
        }
    }

    /// `ob`'s predicted pixel (`None`: behind the camera).
    fn predict(&self, ob: &MetricObs) -> Option<[f64; 2]> {
        predict(
            &self.cam,
            &self.cam_from_hand,
            &self.hand_from_base[ob.view],
            &self.points[ob.point],
        )
    }

    /// `ob`'s point's depth in its view's camera, mm.
    fn depth(&self, ob: &MetricObs) -> f64 {
        (self.cam_from_hand * (self.hand_from_base[ob.view] * self.points[ob.point])).z
    }

    /// The squared reprojection error of `ob`, px^2 (`None`: behind the camera).
    fn squared_error(&self, ob: &MetricObs) -> Option<f64> {
        self.predict(ob)
            .map(|p| (p[0] - ob.x[0]).powi(2) + (p[1] - ob.x[1]).powi(2))
    }
}

fn predict(
    cam: &Camera,
    cam_from_hand: &Rigid,
    hand_from_base: &Rigid,
    q: &Point3<f64>,
) -> Option<[f64; 2]> {
    cam.project(&(cam_from_hand * (hand_from_base * q)))
        .map(|p| [p.x, p.y])
}

/// Which global parameters are estimated.
fn mask(o: &CalibrateOptions) -> Vec<usize> {
    (0..GLOBALS)
        .filter(|&k| match k {
            2 => o.skew,
            7 | 8 => o.tangential,
            9 => o.k3,
            _ => true,
        })
        .collect()
}

/// The prior's standard deviations (rad x3, mm x3), if pose corrections are estimated.
fn priors(o: &CalibrateOptions) -> Option<[f64; 6]> {
    match (o.pose_prior_deg, o.pose_prior_mm) {
        (Some(d), Some(m)) if d > 0.0 && m > 0.0 => {
            let r = d.to_radians();
            Some([r, r, r, m, m, m])
        }
        _ => None,
    }
}

struct Lin {
    r: [f64; 2],
    /// (parameter index, d residual / d parameter), weighted.
    j: JacobianRow,
    jp: SMatrix<f64, 2, 3>,
}

/// The entries of one observation's Jacobian over the globals and its view's pose correction,
/// in place (at most GLOBALS + 6; a linearisation holds one per observation, so a heap
/// allocation each would cost more than the entries).
#[derive(Clone, Copy)]
struct JacobianRow {
    len: usize,
    entries: [(usize, [f64; 2]); GLOBALS + 6],
}

impl JacobianRow {
    fn new() -> Self {
        JacobianRow {
            len: 0,
            entries: [(0, [0.0; 2]); GLOBALS + 6],
        }
    }

    fn push(&mut self, entry: (usize, [f64; 2])) {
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
fn linearise(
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
fn cost(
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

fn total(c: (f64, usize, f64), w: f64) -> f64 {
    c.0 * w * w + c.2
}

/// LM's first damping (relative to the normal matrix's diagonal, Marquardt's scaling).
const INITIAL_LAMBDA: f64 = 1e-3;
/// The damping a fit from a nearby minimum starts at (the floor of [`lambda_start`]).
const WARM_LAMBDA: f64 = 1e-6;

/// The damping a solve starts from: the one handed on, but not below [`WARM_LAMBDA`] (a step
/// too long for the new weights is then caught after a few trials rather than a dozen).
fn lambda_start(handed_on: f64) -> f64 {
    handed_on.clamp(WARM_LAMBDA, INITIAL_LAMBDA)
}

/// One LM solve from the damping `lambda` (updated to the last accepted step's); returns
/// (iterations, the undamped reduced normal matrix over the globals and pose corrections).
/// Consecutive solves of one fit (robust rounds, noise rounds) pass the damping on: each
/// starts near the last one's minimum, where a fresh start's heavy damping would spend
/// iterations on steps the model no longer needs.
fn solve_lm(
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
struct MetricProblem<'a> {
    obs: &'a [MetricObs],
    hand_from_base: &'a [Rigid],
    free: &'a [usize],
    prior: Option<[f64; 6]>,
    /// The image residuals' weight, 1 / sigma (1 without a prior).
    w: f64,
    /// The robust start's weight per observation.
    ow: &'a [f64],
    /// Observations by point, and by view where the poses are corrected.
    by_point: Vec<Vec<usize>>,
    by_view: Vec<Vec<usize>>,
    /// Globals and pose corrections.
    np: usize,
}

/// [`MetricProblem`]'s linearisation: U and g over the globals and pose corrections, and the
/// points' blocks.
struct MetricNormal {
    u: DMatrix<f64>,
    gg: DVector<f64>,
    blocks: Vec<Option<PointBlock>>,
}

/// A step of [`MetricProblem`]: globals and pose corrections, and each point's move.
struct MetricStep {
    dg: DVector<f64>,
    points: Vec<Option<Vector3<f64>>>,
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
fn accumulate_normal(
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
type PointBlock = (
    Matrix3<f64>,
    Vec<(usize, nalgebra::RowVector3<f64>)>,
    Vector3<f64>,
);

/// Points summed in one chunk of [`reduce_points`]: a fixed split, so the sums (and the run)
/// are the same bit for bit whatever the thread count.
const REDUCE_CHUNKS: usize = 8;

/// The points' part of the Schur complement (H&Z A6.3): sum_j W_j V_j'^-1 W_j^T, the reduced
/// right-hand side sum_j W_j V_j'^-1 g_j and each V_j'^-1, with V_j' damped by `lambda`
/// (V_j + lambda diag V_j) or, for the covariance (`None`), with a relative ridge of 1e-6 (a
/// point seen with little parallax has a nearly singular V_j, whose exact inverse would swamp
/// the complement with rounding errors).
fn reduce_points(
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

/// Fits the model; removes observations worse than `max_reprojection_px` after a first fit
/// and fits again. `hand_from_base[i]` = (base_from_hand_i)^-1 as the robot reported it.
pub fn fit(
    model: &mut MetricModel,
    obs: &mut Vec<MetricObs>,
    hand_from_base: &[Rigid],
    views: usize,
    o: &CalibrateOptions,
) -> FitReport {
    fit_damped(
        model,
        obs,
        hand_from_base,
        views,
        o,
        (INITIAL_LAMBDA, &mask(o)),
    )
}

/// [`fit`] from the damping `initial_lambda` over the global parameters `free` (the others
/// held): a start already at a nearby minimum (the hold-out's, from the full fit) takes
/// [`WARM_LAMBDA`]. Marquardt's damping scales each point's diagonal, so a large one holds
/// back the poorly conditioned direction of a point seen at a small baseline (its depth) for
/// many iterations.
fn fit_damped(
    model: &mut MetricModel,
    obs: &mut Vec<MetricObs>,
    hand_from_base: &[Rigid],
    views: usize,
    o: &CalibrateOptions,
    (initial_lambda, free): (f64, &[usize]),
) -> FitReport {
    if model.pose_corrections.len() != hand_from_base.len() {
        model.pose_corrections = vec![[0.0; 6]; hand_from_base.len()];
    }
    let all = obs.clone();
    let before = all.len();
    let mut lambda = initial_lambda;
    let it1 = robust_start(model, &all, hand_from_base, free, o, &mut lambda);
    retriangulate(model, &all, hand_from_base, o.max_reprojection_px);
    let t2 = o.max_reprojection_px * o.max_reprojection_px;
    *obs = all;
    let predictor = Predictor::new(model, hand_from_base);
    let mut near = near_camera(&predictor, obs);
    obs.retain(|ob| predictor.squared_error(ob).is_some_and(|e| e <= t2));
    let mut iterations = it1;
    let mut round = 0;
    loop {
        if !near.is_empty() {
            tracing::debug!(target: "armcal::calibrate", points = near.len(), round, "points at a camera left out");
            obs.retain(|ob| near.binary_search(&ob.point).is_err());
        }
        // The final fit over the kept observations, unweighted by the robust start.
        let mut fit = FinalFit {
            ow: vec![1.0; obs.len()],
            consistency: 1.0,
            track_scale2: None,
            by_point: observations_by_point(obs, model.points.len()),
            obs,
            hand_from_base,
            free,
        };
        let (it2, s) = fit.solve(model, o, o.max_iterations, &mut lambda);
        // Points the kept observations see.
        let seen = {
            let mut v = vec![false; model.points.len()];
            for ob in fit.obs.iter() {
                v[ob.point] = true;
            }
            v.iter().filter(|b| **b).count()
        };
        let noise = reweight(&mut fit, model, o, seen, s, &mut lambda);
        iterations += it2 + noise.iterations;
        // A point can reach a camera's centre during the fit (another track's at that view's
        // epipoles): then it is left out too, and the final fit run again.
        near = near_camera(&Predictor::new(model, hand_from_base), fit.obs);
        if near.is_empty() || round == NEAR_CAMERA_REFITS {
            let removed = before - fit.obs.len();
            return fit_report(&fit, model, (views, seen), &noise, iterations, removed);
        }
        round += 1;
    }
}

/// How many times the final fit is run again without the points that reached a camera's
/// centre during it ([`MIN_DEPTH_SHARE`]).
const NEAR_CAMERA_REFITS: usize = 3;

/// A point nearer a camera that sees it than this share of the view's median depth is left
/// out of the fit. No focused camera images such a point (it lies far inside the near limit
/// of the depth of field of a lens focused on the scene), and a point there is a degenerate
/// triangulation rather than the scene: a track whose features sit at the epipoles of one
/// view in the others (where the rays have no parallax) is explained by a point at that
/// view's centre, where its own observation is matched by any direction. Its image moves by
/// f / Z px per mm of the camera's motion, so at a fraction of a millimetre from the centre
/// it outweighs every other observation of the hand-eye translation (on CS_synthetic_1, one
/// observation 0.15 mm from its camera carried all but 1e-6 of that translation's
/// information and made its standard deviation 1e-5 mm with the poses held).
pub const MIN_DEPTH_SHARE: f64 = 0.01;

/// The points of `obs` nearer a camera that sees them than [`MIN_DEPTH_SHARE`] of that
/// view's median depth (sorted).
fn near_camera(predictor: &Predictor, obs: &[MetricObs]) -> Vec<usize> {
    let depths: Vec<f64> = obs.iter().map(|ob| predictor.depth(ob)).collect();
    let mut by_view: Vec<Vec<f64>> = vec![Vec::new(); predictor.hand_from_base.len()];
    for (ob, &z) in obs.iter().zip(&depths) {
        if z > 0.0 {
            by_view[ob.view].push(z);
        }
    }
    let median: Vec<f64> = by_view
        .iter_mut()
        .map(|z| {
            z.sort_by(f64::total_cmp);
            z.get(z.len() / 2).copied().unwrap_or(0.0)
        })
        .collect();
    let mut near: Vec<usize> = obs
        .iter()
        .zip(&depths)
        .filter(|(ob, &z)| z > 0.0 && z < MIN_DEPTH_SHARE * median[ob.view])
        .map(|(ob, _)| ob.point)
        .collect();
    near.sort_unstable();
    near.dedup();
    near
}

/// What [`refit_for_reported_poses`] gave on a whole sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportedPosesFit {
    #[serde(with = "crate::geometry::rigid::serde_rigid")]
    pub cam_from_hand: Rigid,
    /// The views' RMS under their reported poses, px.
    pub rms_px: f64,
    pub observations: usize,
}

/// The hand-eye parameters among the globals (cam_from_hand's rotation and translation).
const HAND_EYE_PARAMS: std::ops::Range<usize> = 10..GLOBALS;

/// The hand-eye transform refitted for the robot poses as reported: from `model` (a fit's
/// solution), the camera (intrinsics, distortion) held, the pose corrections dropped and the
/// poses held as given, cam_from_hand and the points refitted to the image residuals alone.
/// The fit's own cam_from_hand is the transform between the flange and the camera under the
/// corrected poses, each pose's kinematic error taken up by its correction. A new view comes
/// with its reported pose only, and where the kinematics' errors are systematic over the
/// workspace (as a real arm's are: on kuka_1 and tabb1 the corrections predict worse than
/// none), the transform that places the training views best from their reported poses is
/// the one that predicts new views best. Returns that model (its points refitted too) and its
/// report (the RMS is the training views' under the reported poses).
pub fn refit_for_reported_poses(
    model: &MetricModel,
    obs: &[MetricObs],
    hand_from_base: &[Rigid],
    views: usize,
    o: &CalibrateOptions,
) -> (MetricModel, FitReport) {
    let held = CalibrateOptions {
        pose_prior_deg: None,
        pose_prior_mm: None,
        estimate_noise: false,
        ..o.clone()
    };
    let mut m = MetricModel {
        pose_corrections: vec![[0.0; 6]; hand_from_base.len()],
        ..model.clone()
    };
    let mut kept = obs.to_vec();
    let free: Vec<usize> = HAND_EYE_PARAMS.collect();
    let report = fit_damped(
        &mut m,
        &mut kept,
        hand_from_base,
        views,
        &held,
        (WARM_LAMBDA, &free),
    );
    (m, report)
}

/// A robust start: the upgrade's camera may be some way off (its translation most, where
/// few motions rotate), and the observations that would correct it are then the ones
/// furthest off. Rounds of Cauchy-weighted fits (IRLS, w = 1 / (1 + e^2 / s^2)) over every
/// observation within START_GATE_FACTOR s, the scale s shrinking by ROBUST_SHRINK from the
/// start's median error to max_reprojection_px, with points whose observations disagree
/// triangulated again from the current cameras, keep them in play; gross outliers of the
/// start (a point the upgrade put near a camera's plane reprojects millions of pixels off)
/// stay out of every round. Returns the iterations run.
fn robust_start(
    model: &mut MetricModel,
    all: &[MetricObs],
    hand_from_base: &[Rigid],
    free: &[usize],
    o: &CalibrateOptions,
    lambda: &mut f64,
) -> usize {
    let errors = |model: &MetricModel| -> Vec<Option<f64>> {
        let predictor = Predictor::new(model, hand_from_base);
        all.par_iter()
            .map(|ob| predictor.squared_error(ob).map(f64::sqrt))
            .collect()
    };
    let mut scale = {
        let mut e: Vec<f64> = errors(model).into_iter().flatten().collect();
        e.sort_by(|a, b| a.total_cmp(b));
        e.get(e.len() / 2)
            .copied()
            .unwrap_or(0.0)
            .max(o.max_reprojection_px)
    };
    let mut iterations = 0;
    for _ in 0..MAX_ROBUST_ROUNDS {
        retriangulate(model, all, hand_from_base, scale);
        let e = errors(model);
        let gate = START_GATE_FACTOR * scale;
        let (round, ow): (Vec<MetricObs>, Vec<f64>) = all
            .iter()
            .zip(&e)
            .filter_map(|(ob, e)| {
                e.filter(|e| *e <= gate)
                    .map(|e| (*ob, 1.0 / (1.0 + (e / scale).powi(2)).sqrt()))
            })
            .unzip();
        tracing::debug!(target: "armcal::calibrate", scale_px = scale, observations = round.len(), "robust round");
        iterations += solve_lm(
            model,
            &round,
            hand_from_base,
            free,
            o,
            &ow,
            (ROBUST_ROUND_ITERATIONS, ROBUST_ROUND_TOLERANCE),
            lambda,
        )
        .0;
        if scale <= o.max_reprojection_px {
            break;
        }
        scale = (scale / ROBUST_SHRINK).max(o.max_reprojection_px);
    }
    iterations
}

/// The final fit's data: the kept observations, and per observation the square root of its
/// track's weight (1 until [`weigh_tracks`] sets them).
struct FinalFit<'a> {
    obs: &'a [MetricObs],
    hand_from_base: &'a [Rigid],
    free: &'a [usize],
    ow: Vec<f64>,
    /// The share of the image residuals' expected square sum the weights keep under Gaussian
    /// errors (1 unweighted; [`TrackWeights::consistency`]).
    consistency: f64,
    /// The tracks' weights' scale sigma^2 (px^2), once they are set.
    track_scale2: Option<f64>,
    /// The observations of each point (indices into `obs`).
    by_point: Vec<Vec<usize>>,
}

impl FinalFit<'_> {
    /// The weight of the track whose observations are `members` (not empty).
    fn track_weight(&self, members: &[usize]) -> f64 {
        self.ow[members[0]] * self.ow[members[0]]
    }

    /// At most `iterations` of the fit under the noise levels of `o`; the iterations run and
    /// the undamped reduced normal matrix of the globals.
    fn solve(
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

/// The noise levels and track weights the final fit weighs with, and what finding them took.
struct NoiseEstimate {
    /// The options with the estimated levels.
    options: CalibrateOptions,
    /// Re-weighting rounds run, those that moved the noise levels and those that moved the
    /// tracks' weights, and whether a level reached its bound.
    rounds: usize,
    noise_rounds: usize,
    weight_rounds: usize,
    at_bound: bool,
    /// Iterations of the refits.
    iterations: usize,
    /// The undamped reduced normal matrix of the globals at the end.
    normal: DMatrix<f64>,
}

/// The degrees of freedom of a track's misfit: 2 per observation, less the 3 of its point
/// (at least 1, a track of two observations).
pub fn track_dof(observations: usize) -> f64 {
    (2.0 * observations as f64 - 3.0).max(1.0)
}

/// The weight of a track of `d` degrees of freedom whose squared residual sum is `t` times
/// the scale ([`weigh_tracks`]): Student's t's, (nu + d) / (nu + t), capped at 1.
fn track_weight(t: f64, d: f64) -> f64 {
    ((TRACK_T_DOF + d) / (TRACK_T_DOF + t)).min(1.0)
}

/// Steps of the quadrature of [`gaussian_consistency`].
const CONSISTENCY_STEPS: usize = 4000;

/// E[w(t) t] / d for t ~ chi-square(d), w = [`track_weight`]: the share of a track's
/// squared residuals the weights keep where the errors are Gaussian and the scale right.
/// Dividing the weighted square sum by it makes the scale (and the image noise estimated
/// from it) unbiased under Gaussian errors, which the weights alone would understate (a
/// track above its expected misfit by chance weighs less). By the trapezoid rule over
/// [0, d + 12 sqrt(2 d) + 30] of the unnormalised density t^(d/2) e^(-t/2) (the chi-square's
/// times t, whose integral is the mean d times the normalisation, which cancels).
fn gaussian_consistency(d: f64) -> f64 {
    let end = d + 12.0 * (2.0 * d).sqrt() + 30.0;
    let h = end / CONSISTENCY_STEPS as f64;
    // log of t^(d/2) e^(-t/2) less its maximum (at t = d), so nothing overflows.
    let peak = 0.5 * d * d.ln() - 0.5 * d;
    let (mut num, mut den) = (0.0, 0.0);
    for k in 1..=CONSISTENCY_STEPS {
        let t = k as f64 * h;
        let f = (0.5 * d * t.ln() - 0.5 * t - peak).exp();
        let edge = if k == CONSISTENCY_STEPS { 0.5 } else { 1.0 };
        num += edge * f * track_weight(t, d);
        den += edge * f;
    }
    if den > 0.0 {
        num / den
    } else {
        1.0
    }
}

/// New track weights ([`weigh_tracks`]).
struct TrackWeights {
    /// Per observation, the square root of its track's weight.
    ow: Vec<f64>,
    /// The largest change of a track's weight from the fit's current ones.
    change: f64,
    /// sum_j c(d_j) d_j / sum_j d_j ([`gaussian_consistency`]): the share of the image
    /// residuals' expected square sum the weights keep under Gaussian errors.
    consistency: f64,
    /// The weights' scale sigma^2, px^2.
    scale2: f64,
}

/// Each track's weight by how well its observations agree on one point: Student's t over
/// the tracks (Lange, Little & Taylor 1989, the E step of its EM), capped at 1. A track j of
/// n_j observations and squared residual sum s_j (px^2) has d_j = 2 n_j - 3 degrees of
/// freedom (its point takes three) and weighs
///   w_j = min(1, (nu + d_j) / (nu + s_j / sigma^2)),
///   sigma^2 = sum_j w_j s_j / sum_j c(d_j) d_j,
/// with nu = [`TRACK_T_DOF`], c the consistency factor that makes sigma^2 unbiased under
/// Gaussian errors ([`gaussian_consistency`]), and sigma^2 and the weights solved together
/// for the current residuals. A track that agrees on its point as the noise lets weighs 1;
/// one whose observations no single point explains (a feature that moves with the
/// viewpoint) weighs less by how far it is off, rather than in or out at a threshold. The
/// cap keeps a track that agrees better than the noise from counting as more precise: a
/// track's observations share part of their errors (the refinement aligns them to one
/// reference patch), which a small misfit cannot reveal. `None` where no track has a
/// residual.
fn weigh_tracks(model: &MetricModel, fit: &FinalFit) -> Option<TrackWeights> {
    let predictor = Predictor::new(model, fit.hand_from_base);
    let errors: Vec<Option<f64>> = fit
        .obs
        .par_iter()
        .map(|ob| predictor.squared_error(ob))
        .collect();
    // Per track: (squared residual sum, degrees of freedom, current weight).
    let tracks: Vec<(f64, f64, f64)> = fit
        .by_point
        .iter()
        .filter(|m| !m.is_empty())
        .map(|m| {
            let (s, n) = m
                .iter()
                .filter_map(|&k| errors[k])
                .fold((0.0, 0usize), |(s, n), e| (s + e, n + 1));
            (s, track_dof(n), fit.track_weight(m))
        })
        .collect();
    let sums: Vec<(f64, f64)> = tracks.iter().map(|t| (t.0, t.1)).collect();
    let (weights, consistency, scale2) = student_track_weights(&sums)?;
    let mut ow = vec![1.0; fit.obs.len()];
    let mut change: f64 = 0.0;
    let members = fit.by_point.iter().filter(|m| !m.is_empty());
    for ((m, &(_, _, w_old)), &w) in members.zip(&tracks).zip(&weights) {
        change = change.max((w - w_old).abs());
        for &k in m {
            ow[k] = w.sqrt();
        }
    }
    Some(TrackWeights {
        ow,
        change,
        consistency,
        scale2,
    })
}

/// The tracks' weights of [`weigh_tracks`] for their squared residual sums s_j (px^2) and
/// degrees of freedom d_j (`tracks`, as (s_j, d_j)), with the scale sigma^2 and the weights
/// solved together (a fixed point: the weights fall with sigma^2 and sigma^2 with them, a
/// slow mode refits would otherwise take round by round), from the unweighted scale. Returns
/// the weights, the consistency sum_j c(d_j) d_j / sum_j d_j and the scale sigma^2 (px^2);
/// `None` where no track has a residual.
pub fn student_track_weights(tracks: &[(f64, f64)]) -> Option<(Vec<f64>, f64, f64)> {
    let mut by_dof: std::collections::HashMap<u64, f64> = std::collections::HashMap::new();
    let expected: f64 = tracks
        .iter()
        .map(|t| {
            t.1 * *by_dof
                .entry(t.1 as u64)
                .or_insert_with(|| gaussian_consistency(t.1))
        })
        .sum();
    let dofs: f64 = tracks.iter().map(|t| t.1).sum();
    if !(expected > 0.0) {
        return None;
    }
    let mut sigma2 = tracks.iter().map(|t| t.0).sum::<f64>() / expected;
    for _ in 0..SCALE_ITERATIONS {
        if !(sigma2 > 0.0) {
            return None;
        }
        let next = tracks
            .iter()
            .map(|t| track_weight(t.0 / sigma2, t.1) * t.0)
            .sum::<f64>()
            / expected;
        let done = (next / sigma2 - 1.0).abs() < SCALE_TOLERANCE;
        sigma2 = next;
        if done {
            break;
        }
    }
    if !(sigma2 > 0.0) {
        return None;
    }
    let weights = tracks
        .iter()
        .map(|t| track_weight(t.0 / sigma2, t.1))
        .collect();
    Some((weights, expected / dofs.max(1.0), sigma2))
}

/// The re-weighting of the final fit, each round refitting under the new weights: the
/// tracks' weights ([`weigh_tracks`], where `track_weights`) and the noise levels estimated
/// from the fit itself (variance component estimation, see [`variance_factors`], where
/// `estimate_noise` and the poses are corrected; otherwise the levels as given), until
/// neither moves.
fn reweight(
    fit: &mut FinalFit,
    model: &mut MetricModel,
    o: &CalibrateOptions,
    seen: usize,
    normal: DMatrix<f64>,
    lambda: &mut f64,
) -> NoiseEstimate {
    let mut e = NoiseEstimate {
        options: o.clone(),
        rounds: 0,
        noise_rounds: 0,
        weight_rounds: 0,
        at_bound: false,
        iterations: 0,
        normal,
    };
    let noise = o.estimate_noise && priors(o).is_some();
    if !(noise || o.track_weights) {
        return e;
    }
    let o = &mut e.options;
    // A group whose redundancy share falls under MIN_REDUNDANCY_SHARE is barely checked by
    // the rest (its prior decides its corrections): its variance cannot be told, so it is
    // kept from then on. The image group always has redundancy to spare.
    let mut frozen = [false; 3];
    let mut noise_settled = !noise;
    let mut capped = false;
    let mut last_log_factor: [Option<f64>; 3] = [None; 3];
    while e.rounds < REWEIGHT_ROUNDS {
        let mut moved = false;
        if o.track_weights {
            if let Some(t) = weigh_tracks(model, fit) {
                tracing::debug!(target: "armcal::calibrate", round = e.rounds, largest_change = t.change, consistency = t.consistency, "track weights");
                if t.change > TRACK_WEIGHT_TOLERANCE {
                    moved = true;
                    e.weight_rounds += 1;
                }
                fit.ow = t.ow;
                fit.consistency = t.consistency;
                fit.track_scale2 = Some(t.scale2);
            }
        }
        if !noise_settled && e.noise_rounds < NOISE_ROUNDS {
            match variance_factors(model, fit, seen, o, &e.normal) {
                None => noise_settled = true,
                Some(v) => {
                    let mut f = v.factor;
                    for k in 1..3 {
                        frozen[k] |= v.redundancy_share[k] < MIN_REDUNDANCY_SHARE;
                        if frozen[k] {
                            f[k] = 1.0;
                        }
                    }
                    tracing::debug!(target: "armcal::calibrate", factors = ?v.factor, redundancy_share = ?v.redundancy_share, ?frozen, "variance components");
                    if f.iter().all(|f| (f.sqrt() - 1.0).abs() <= NOISE_TOLERANCE) {
                        noise_settled = true;
                    } else {
                        moved = true;
                        // The re-weighting converges linearly: where a group's factor shrinks
                        // by a steady ratio rho (in log variance), its fixed point lies
                        // l / (1 - rho) away rather than l (Aitken's extrapolation), rho
                        // capped so that a step is at most 1 / (1 - MAX_NOISE_CONTRACTION)
                        // times the plain one. Only where the factor did shrink (rho < 1):
                        // one that grew is no contraction, and extrapolating it would
                        // overshoot (a pose group 6 times under its truth, then frozen there
                        // as its redundancy fell with it).
                        for k in 0..3 {
                            let l = f[k].ln();
                            let mut step = l;
                            if let Some(p) = last_log_factor[k] {
                                let rho = l / p;
                                if rho > 0.0 && rho < 1.0 && p.abs() > 0.0 {
                                    step = l / (1.0 - rho.min(MAX_NOISE_CONTRACTION));
                                }
                            }
                            last_log_factor[k] = Some(l);
                            f[k] = step.exp();
                        }
                        let clamp = |v: f64, (lo, hi): (f64, f64), hit: &mut bool| {
                            *hit |= v <= lo || v >= hi;
                            v.clamp(lo, hi)
                        };
                        let mut hit = false;
                        o.image_sigma_px =
                            clamp(o.image_sigma_px * f[0].sqrt(), IMAGE_NOISE_PX, &mut hit);
                        o.pose_prior_deg = o
                            .pose_prior_deg
                            .map(|d| clamp(d * f[1].sqrt(), POSE_NOISE_DEG, &mut hit));
                        o.pose_prior_mm = o
                            .pose_prior_mm
                            .map(|m| clamp(m * f[2].sqrt(), POSE_NOISE_MM, &mut hit));
                        e.at_bound = hit;
                        e.noise_rounds += 1;
                        tracing::debug!(target: "armcal::calibrate", round = e.rounds, image_px = o.image_sigma_px, pose_deg = ?o.pose_prior_deg, pose_mm = ?o.pose_prior_mm, "noise levels re-estimated");
                    }
                }
            }
        }
        if !moved {
            break;
        }
        e.rounds += 1;
        let (i, s2) = fit.solve(model, o, NOISE_ROUND_ITERATIONS, lambda);
        e.iterations += i;
        e.normal = s2;
        capped = i >= NOISE_ROUND_ITERATIONS;
    }
    if capped {
        let (i, s2) = fit.solve(model, o, o.max_iterations, lambda);
        e.iterations += i;
        e.normal = s2;
    }
    e
}

/// The fit's report: RMS overall and per view, the standard deviations (clustered by track,
/// [`track_clustered_covariance`], or the inverse of the reduced normal matrix scaled by the
/// reduced chi-square), the hand-eye covariance, the pose
/// corrections and the noise levels, with the fit's `iterations` and the observations it
/// `removed`. `seen`: the points the kept observations see.
fn fit_report(
    fit: &FinalFit,
    model: &MetricModel,
    (views, seen): (usize, usize),
    noise: &NoiseEstimate,
    iterations: usize,
    removed: usize,
) -> FitReport {
    let (obs, hand_from_base, free) = (fit.obs, fit.hand_from_base, fit.free);
    let o = &noise.options;
    let prior = priors(o);
    // The chi-square weighs each track as the fit did; the RMS is the plain one.
    let (sq, n, pr) = cost(model, obs, hand_from_base, prior, &fit.ow);
    let plain = cost(model, obs, hand_from_base, prior, &vec![1.0; obs.len()]).0;
    let w = if prior.is_some() {
        1.0 / o.image_sigma_px.max(1e-9)
    } else {
        1.0
    };
    // Degrees of freedom: 2 per observation (and 6 prior terms a view), less the parameters.
    let extra = if prior.is_some() {
        6 * hand_from_base.len()
    } else {
        0
    };
    let dof = (2 * n + extra)
        .saturating_sub(free.len() + extra + 3 * seen)
        .max(1);
    // The weighted image square sum over the share the weights keep under Gaussian errors,
    // so that the reduced chi-square is about 1 where the noise model holds.
    let chi2 = sq * w * w / fit.consistency + pr;
    let scale2 = chi2 / dof as f64;
    let mut std_dev = vec![0.0; GLOBALS];
    let mut hand_eye_covariance = None;
    let lin = o.track_clustered_covariance.then(|| {
        linearise(
            model,
            obs,
            hand_from_base,
            free,
            prior.is_some(),
            w,
            &fit.ow,
        )
    });
    // The sandwich's bread is the robust objective's Hessian where the tracks are weighed
    // ([`robust_bread`], inverted by its Cholesky factor, which fails where it is not
    // definite); the plain normal matrix otherwise.
    let robust_inverse = match (&lin, fit.track_scale2) {
        (Some(lin), Some(scale2)) => {
            crate::optim::cholesky::inverse(robust_bread(&noise.normal, lin, fit, scale2, w))
        }
        _ => None,
    };
    if let Some(inv) = robust_inverse.or_else(|| spd_inverse(&noise.normal)) {
        let inv = if let Some(lin) = &lin {
            track_clustered_covariance(
                lin,
                obs,
                model.points.len(),
                &inv.rows(0, free.len()).into_owned(),
                prior,
            )
        } else {
            inv.view((0, 0), (free.len(), free.len())) * scale2
        };
        for (a, &k) in free.iter().enumerate() {
            std_dev[k] = inv[(a, a)].max(0.0).sqrt();
        }
        // The hand-eye block (rotation, translation of cam_from_hand), where all six are free.
        let at: Vec<Option<usize>> = (10..16)
            .map(|k| free.iter().position(|&f| f == k))
            .collect();
        if at.iter().all(Option::is_some) {
            let at: Vec<usize> = at.into_iter().flatten().collect();
            hand_eye_covariance = Some(
                (0..6)
                    .map(|r| (0..6).map(|c| inv[(at[r], at[c])]).collect())
                    .collect(),
            );
        }
    }
    let predictor = Predictor::new(model, hand_from_base);
    let mut per = vec![(0.0, 0usize); views];
    for ob in obs.iter() {
        if let Some(e) = predictor.squared_error(ob) {
            per[ob.view].0 += e;
            per[ob.view].1 += 1;
        }
    }
    FitReport {
        rms_px: (plain / n.max(1) as f64).sqrt(),
        rms_per_view_px: per
            .iter()
            .map(|(s, c)| (*c > 0).then(|| (s / *c as f64).sqrt()))
            .collect(),
        iterations,
        observations: obs.len(),
        removed_observations: removed,
        std_dev,
        sigma_scale: scale2.sqrt(),
        pose_corrections_deg_mm: model
            .pose_corrections
            .iter()
            .map(|c| {
                [
                    Vector3::new(c[0], c[1], c[2]).norm().to_degrees(),
                    Vector3::new(c[3], c[4], c[5]).norm(),
                ]
            })
            .collect(),
        hand_eye_covariance,
        noise: prior.map(|_| NoiseLevels {
            image_px: o.image_sigma_px,
            pose_deg: o.pose_prior_deg.unwrap_or(0.0),
            pose_mm: o.pose_prior_mm.unwrap_or(0.0),
            rounds: noise.noise_rounds,
            at_bound: noise.at_bound,
        }),
        track_weights: o.track_weights.then(|| {
            let weights: Vec<f64> = fit
                .by_point
                .iter()
                .filter(|m| !m.is_empty())
                .map(|m| fit.track_weight(m))
                .collect();
            TrackWeighting {
                tracks: weights.len(),
                down_weighted: weights.iter().filter(|w| **w < DOWN_WEIGHTED_BELOW).count(),
                mean_weight: fit.ow.iter().map(|f| f * f).sum::<f64>() / fit.ow.len().max(1) as f64,
                rounds: noise.weight_rounds,
            }
        }),
    }
}

/// The Hessian of the robust objective the weighed fit minimises, the bread of its sandwich
/// (Huber 1967): with the tracks' weights w_j = w(s_j) of [`weigh_tracks`] the image part of
/// the objective is (1/2) w_i^2 sum_j rho(s_j) with rho' = w, whose Hessian is
///   sum_j w_i^2 (w_j J_j^T J_j + 2 w'(s_j) g_j g_j^T),   g_j = J_j^T r_j,
/// w_i the image weight. The first sum is the weighed normal matrix `normal` (reduced over
/// the points, whose own gradient is zero at the solution, so the second term lies in the
/// globals' and corrections' block); the second is negative for each down-weighted track
/// (w'(s) = -w^2 / ((nu + d) sigma^2) where w < 1, 0 where the cap holds), so a direction
/// that rests on tracks the fit has discounted is not counted as better known than they
/// make it. In `lin`'s weighted terms (g~_j = w_j w_i^2 g_j) a track adds
/// -2 / ((nu + d_j) sigma^2 w_i^2) g~_j g~_j^T. Where the result is not positive definite,
/// [`fit_report`] takes the plain normal matrix as the bread.
fn robust_bread(
    normal: &DMatrix<f64>,
    lin: &[Option<Lin>],
    fit: &FinalFit,
    scale2: f64,
    w_image: f64,
) -> DMatrix<f64> {
    let np = normal.nrows();
    let mut bread = normal.clone();
    let mut g = vec![0.0; np];
    let mut mark = vec![false; np];
    let mut touched: Vec<usize> = Vec::new();
    for members in fit.by_point.iter().filter(|m| !m.is_empty()) {
        if fit.track_weight(members) >= 1.0 {
            continue;
        }
        let d = track_dof(members.iter().filter(|&&k| lin[k].is_some()).count());
        for &k in members {
            let Some(l) = &lin[k] else { continue };
            for &(a, ja) in l.j.iter() {
                if a < np {
                    if !mark[a] {
                        mark[a] = true;
                        touched.push(a);
                    }
                    g[a] += ja[0] * l.r[0] + ja[1] * l.r[1];
                }
            }
        }
        let c = 2.0 / ((TRACK_T_DOF + d) * scale2 * w_image * w_image);
        for &a in &touched {
            for &b in &touched {
                bread[(a, b)] -= c * g[a] * g[b];
            }
        }
        for &a in &touched {
            g[a] = 0.0;
            mark[a] = false;
        }
        touched.clear();
    }
    bread
}

/// The observations (indices into `obs`) of each of `points` points, in the observations'
/// order.
fn observations_by_point(obs: &[MetricObs], points: usize) -> Vec<Vec<usize>> {
    let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); points];
    for (k, ob) in obs.iter().enumerate() {
        if let Some(list) = by_point.get_mut(ob.point) {
            list.push(k);
        }
    }
    by_point
}

/// The globals' block of the covariance clustered by track, the sandwich S^-1 B S^-1 (White
/// 1980; clustered as in Liang & Zeger 1986), `rows` the globals' rows of S^-1. The meat
/// B = sum_j g_j g_j^T runs over the points j, g_j = sum_k J_k^T r_k over the point's
/// observations k (weighted, over the globals and pose corrections: at the solution the
/// point's own gradient is zero, so this is the track's gradient of the reduced problem).
/// Where the errors are independent and the model right,
/// E[B] = sigma^2 S and the sandwich is the usual sigma^2 S^-1; errors that a track's
/// observations share add to B and not to S. Summed as sum_j (R g_j)(R g_j)^T with R = `rows`,
/// so a track costs its support times the globals, not its support squared.
///
/// The pose priors enter at their expected share instead, J_v^T J_v = D^-2 for view v with D
/// the priors' standard deviations (`prior`; the views' corrections are `rows`' columns after
/// the globals'), as in the usual
/// covariance. Their scores would be clusters too, but poor ones: a view's prior is one of a
/// few clusters (one a view) that together fix the hand-eye transform, so its residual is
/// shorter than its error by the share the fit absorbed (its hat block, about 6 / n of the
/// identity where n views' images leave the correction to the prior), and n outer products
/// estimate a 6 x 6 block with few degrees of freedom. Measured on the unit test's sequences
/// (16 views, the noise levels known): the prior scores made the hand-eye translation's
/// variance 0.50 to 0.81 of the usual covariance's, and left out by their leverage
/// (Bell & McCaffrey 2002, CR2) still 0.66 to 1.0. The priors' noise levels are estimated
/// from all their residuals at once (the variance components), and robot noise is independent
/// from view to view by the model the priors state, so nothing is lost that the scores held.
fn track_clustered_covariance(
    lin: &[Option<Lin>],
    obs: &[MetricObs],
    points: usize,
    rows: &DMatrix<f64>,
    prior: Option<[f64; 6]>,
) -> DMatrix<f64> {
    let (g, np) = (rows.nrows(), rows.ncols());
    let by_point = observations_by_point(obs, points);
    let add = |cov: &mut DMatrix<f64>, h: &DVector<f64>| {
        for c in 0..g {
            for a in 0..g {
                cov[(a, c)] += h[a] * h[c];
            }
        }
    };
    let chunk = points.div_ceil(REDUCE_CHUNKS).max(1);
    let parts: Vec<DMatrix<f64>> = by_point
        .par_chunks(chunk)
        .map(|tracks| {
            let mut cov = DMatrix::<f64>::zeros(g, g);
            let mut h = DVector::<f64>::zeros(g);
            for members in tracks {
                h.fill(0.0);
                for &k in members {
                    let Some(l) = &lin[k] else { continue };
                    for &(a, ja) in l.j.iter() {
                        if a < np {
                            let e = ja[0] * l.r[0] + ja[1] * l.r[1];
                            h.axpy(e, &rows.column(a), 1.0);
                        }
                    }
                }
                add(&mut cov, &h);
            }
            cov
        })
        .collect();
    let mut cov = DMatrix::<f64>::zeros(g, g);
    for p in parts {
        cov += p;
    }
    if let Some(sd) = prior {
        // Each view's pose prior at its expected outer product, J_v^T J_v = D^-2.
        let mut h = DVector::<f64>::zeros(g);
        for base in (g..np.saturating_sub(5)).step_by(6) {
            for (k, sd) in sd.iter().enumerate() {
                h.fill(0.0);
                h.axpy(1.0 / sd, &rows.column(base + k), 1.0);
                add(&mut cov, &h);
            }
        }
    }
    cov
}

/// Variance component estimation (Foerstner 1979; Koch, Parameter Estimation and Hypothesis
/// Testing, 3.6): for each group k of measurements (image residuals, pose rotation priors, pose
/// translation priors) the factor sigma_k^2 by which its assumed variance is off,
///   sigma_k^2 = (v_k^T P_k v_k) / r_k,   r_k = n_k - tr(N^-1 N_k),
/// with v_k its weighted residuals, r_k its share of the redundancy and N the normal matrix
/// (here `s`, reduced over the points, which leaves the trace over the globals and
/// corrections unchanged). The image group's redundancy is the rest of the total. `None` where
/// the image group has less than one degree of freedom.
fn variance_factors(
    model: &MetricModel,
    fit: &FinalFit,
    seen: usize,
    o: &CalibrateOptions,
    s: &DMatrix<f64>,
) -> Option<VarianceFactors> {
    let (obs, hand_from_base, g) = (fit.obs, fit.hand_from_base, fit.free.len());
    let sd = priors(o)?;
    let inv = spd_inverse(s)?;
    let nv = model.pose_corrections.len();
    let (mut tr, mut omega) = ([0.0; 2], [0.0; 2]);
    for (v, c) in model.pose_corrections.iter().enumerate() {
        for k in 0..6 {
            let i = g + 6 * v + k;
            if i >= inv.nrows() {
                return None;
            }
            tr[k / 3] += inv[(i, i)] / (sd[k] * sd[k]);
            omega[k / 3] += (c[k] / sd[k]).powi(2);
        }
    }
    // The image group's residuals weighed as the fit weighs them (the tracks' weights are
    // relative weights within the group).
    let (sq, n, _) = cost(model, obs, hand_from_base, Some(sd), &fit.ow);
    let total = (2 * n) as f64 - (g + 3 * seen) as f64;
    let r_rot = 3.0 * nv as f64 - tr[0];
    let r_tr = 3.0 * nv as f64 - tr[1];
    let r_img = total - r_rot - r_tr;
    if r_img < 1.0 {
        return None;
    }
    let w2 = 1.0 / (o.image_sigma_px * o.image_sigma_px);
    let n_prior = 3.0 * nv as f64;
    Some(VarianceFactors {
        factor: [
            sq * w2 / (r_img * fit.consistency),
            omega[0] / r_rot.max(1e-12),
            omega[1] / r_tr.max(1e-12),
        ],
        redundancy_share: [r_img / (2 * n) as f64, r_rot / n_prior, r_tr / n_prior],
    })
}

/// The inverse of a reduced normal matrix (symmetric, positive definite under the pose
/// prior) by its Cholesky factor, a third of LU's work; LU where the factor does not exist.
fn spd_inverse(m: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    crate::optim::cholesky::inverse(m.clone()).or_else(|| m.clone().try_inverse())
}

/// What [`variance_factors`] finds: per group (image, pose rotation, pose translation) the
/// factor its variance is off by, and its redundancy as a share of its measurements.
struct VarianceFactors {
    factor: [f64; 3],
    redundancy_share: [f64; 3],
}

/// Training views the hold-out needs at least (fewer motions do not determine the fit).
pub const MIN_HOLDOUT_TRAIN_VIEWS: usize = 6;

/// The smallest angle (deg) between two training rays of a point for the hold-out to predict
/// it. Below it the training views barely fix the point's depth (its relative uncertainty is
/// about sigma / (f theta): 4 % for 1 px at f = 1000 px and 1.5 deg, and growing as 1 / theta),
/// so a held-out view that sees it from elsewhere tests the point's depth, not the calibration.
/// The same bound as incremental SfM's for a well-triangulated point.
pub const HOLDOUT_MIN_TRIANGULATION_DEG: f64 = 1.5;

/// The hold-out check: how well a calibration predicts views it did not see.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Holdout {
    pub every: usize,
    pub train_views: usize,
    pub test_views: usize,
    pub fit_rms_px: f64,
    /// Distances between the held-out views' observations and their predictions, px. No
    /// outlier test touches the held-out views, so their mismatches are in it: the median and
    /// the 90th percentile judge the calibration, the RMS and the maximum show the mismatches.
    pub prediction: crate::classical::ErrorSummary,
    /// Held-out observations not predicted: their point's training rays meet at less than
    /// [`HOLDOUT_MIN_TRIANGULATION_DEG`].
    #[serde(default)]
    pub weakly_triangulated: usize,
    /// The calibration the training views alone give: what a prediction of other points in
    /// the held-out views (a board's corners, say) must use to stay a hold-out.
    #[serde(default)]
    pub fitted: Option<HoldoutCalibration>,
    /// The same check through the hand-eye transform refitted on the training views for the
    /// poses as reported ([`refit_for_reported_poses`]; `None` where
    /// `reported_poses_hand_eye` is off).
    #[serde(default)]
    pub reported_poses: Option<HoldoutReportedPoses>,
}

/// The self-check through the hand-eye refitted for the reported poses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HoldoutReportedPoses {
    /// The training views' RMS under their reported poses, px.
    pub fit_rms_px: f64,
    /// The held-out observations' prediction errors (those of [`Holdout::prediction`]).
    pub prediction: crate::classical::ErrorSummary,
    /// Its cam_from_hand (the camera is the hold-out fit's).
    #[serde(with = "crate::geometry::rigid::serde_rigid")]
    pub cam_from_hand: Rigid,
}

impl Holdout {
    /// Whether the hand-eye refitted for the reported poses predicts the held-out views
    /// better than the fit's own: over the bulk of the errors, its median and its 90th
    /// percentile both lower (`None` where it was not refitted).
    pub fn reported_poses_predict_better(&self) -> Option<bool> {
        let r = self.reported_poses.as_ref()?;
        Some(
            r.prediction.median_px < self.prediction.median_px
                && r.prediction.p90_px < self.prediction.p90_px,
        )
    }

    /// Which hand-eye to place the camera with from the robot's reported poses, in words, with
    /// the two predictions' figures (`None` where it was not refitted).
    pub fn reported_poses_words(&self) -> Option<String> {
        let r = self.reported_poses.as_ref()?;
        let better = self.reported_poses_predict_better() == Some(true);
        Some(format!(
            "it predicts the held-out views {} ({:.2} against {:.2} px median, {:.2} against {:.2} px at the 90th percentile): {}",
            if better { "better" } else { "no better" },
            r.prediction.median_px,
            self.prediction.median_px,
            r.prediction.p90_px,
            self.prediction.p90_px,
            if better {
                "use it to place the camera from the robot's reported poses"
            } else {
                "the fit's hand_from_cam is the one to use"
            }
        ))
    }

    /// The prediction in words: "0.45 px off (median; 90% within 0.70 px, over 5049
    /// observations)", naming the observations of weakly triangulated points left out.
    pub fn prediction_words(&self) -> String {
        let p = &self.prediction;
        let weak = match self.weakly_triangulated {
            0 => String::new(),
            n => format!(
                "; {n} more of points whose training rays meet at under {HOLDOUT_MIN_TRIANGULATION_DEG} deg not predicted"
            ),
        };
        format!(
            "{:.2} px off (median; 90% within {:.2} px, over {} observations{weak})",
            p.median_px, p.p90_px, p.count
        )
    }
}

/// The camera and hand-eye transform of a hold-out fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HoldoutCalibration {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    #[serde(with = "crate::geometry::rigid::serde_rigid")]
    pub cam_from_hand: Rigid,
}

/// Fits the model from `start` on the observations of every view but each `every`-th (of
/// points seen in at least two training views), then predicts the held-out views' observations
/// of those points from the robot poses as reported (no pose correction: a new view has none).
/// `None` where fewer than [`MIN_HOLDOUT_TRAIN_VIEWS`] training views or no test observation.
pub fn holdout(
    start: &MetricModel,
    obs: &[MetricObs],
    hand_from_base: &[Rigid],
    views: usize,
    every: usize,
    o: &CalibrateOptions,
) -> Option<Holdout> {
    use crate::classical::is_held_out;
    let test_views = (0..views).filter(|&v| is_held_out(v, every)).count();
    let train_views = views - test_views;
    if test_views == 0 || train_views < MIN_HOLDOUT_TRAIN_VIEWS {
        return None;
    }
    let mut train_count = vec![0usize; start.points.len()];
    for ob in obs {
        if !is_held_out(ob.view, every) {
            train_count[ob.point] += 1;
        }
    }
    let mut new_index = vec![usize::MAX; start.points.len()];
    let mut points = Vec::new();
    for (k, p) in start.points.iter().enumerate() {
        if train_count[k] >= 2 {
            new_index[k] = points.len();
            points.push(*p);
        }
    }
    let remap = |ob: &MetricObs| MetricObs {
        view: ob.view,
        point: new_index[ob.point],
        x: ob.x,
    };
    let (mut train, mut test) = (Vec::new(), Vec::new());
    for ob in obs.iter().filter(|ob| new_index[ob.point] != usize::MAX) {
        if is_held_out(ob.view, every) {
            test.push(remap(ob));
        } else {
            train.push(remap(ob));
        }
    }
    if test.is_empty() {
        return None;
    }
    // Started from the full fit, its pose corrections included (the held-out views' set to
    // none, as they have no observations here): the fit converges to the training set's own
    // minimum, in a few iterations instead of re-learning every correction from zero.
    let pose_corrections = (0..views)
        .map(|v| match start.pose_corrections.get(v) {
            Some(c) if !is_held_out(v, every) => *c,
            _ => [0.0; 6],
        })
        .collect();
    let mut model = MetricModel {
        points,
        pose_corrections,
        ..start.clone()
    };
    let report = fit_damped(
        &mut model,
        &mut train,
        hand_from_base,
        views,
        o,
        (WARM_LAMBDA, &mask(o)),
    );
    let (predicted, weakly_triangulated) =
        held_out_predicted(&model, &train, &test, hand_from_base);
    let prediction = prediction_errors(&model, &predicted, hand_from_base);
    // The same observations predicted through the hand-eye transform refitted for the poses as
    // reported (its points refitted too).
    let reported_poses = o.reported_poses_hand_eye.then(|| {
        let (m, r) = refit_for_reported_poses(&model, &train, hand_from_base, views, o);
        let prediction = prediction_errors(&m, &predicted, hand_from_base);
        HoldoutReportedPoses {
            fit_rms_px: r.rms_px,
            prediction,
            cam_from_hand: m.cam_from_hand,
        }
    });
    Some(Holdout {
        every,
        train_views,
        test_views,
        fit_rms_px: report.rms_px,
        prediction,
        weakly_triangulated,
        fitted: Some(HoldoutCalibration {
            intrinsics: model.intrinsics,
            distortion: model.distortion,
            cam_from_hand: model.cam_from_hand,
        }),
        reported_poses,
    })
}

/// The held-out observations `test` a hold-out fit (`model`, the training observations it
/// kept `train`) predicts: those of points it kept whose training rays meet at
/// [`HOLDOUT_MIN_TRIANGULATION_DEG`] or more; and the count of those whose rays meet at less.
fn held_out_predicted(
    model: &MetricModel,
    train: &[MetricObs],
    test: &[MetricObs],
    hand_from_base: &[Rigid],
) -> (Vec<MetricObs>, usize) {
    // Only points the fit kept: one whose training observations it removed as outliers keeps
    // its start position and would be predicted from that.
    let mut kept = vec![0usize; model.points.len()];
    for ob in train {
        kept[ob.point] += 1;
    }
    let well_triangulated = triangulation_angles_deg(model, train, hand_from_base)
        .into_iter()
        .map(|a| a >= HOLDOUT_MIN_TRIANGULATION_DEG)
        .collect::<Vec<_>>();
    let kept_points: Vec<&MetricObs> = test.iter().filter(|ob| kept[ob.point] >= 2).collect();
    let weak = kept_points
        .iter()
        .filter(|ob| !well_triangulated[ob.point])
        .count();
    let predicted = kept_points
        .into_iter()
        .filter(|ob| well_triangulated[ob.point])
        .cloned()
        .collect();
    (predicted, weak)
}

/// The distances between `predicted` observations and their prediction by `model` from the
/// robot poses as reported (no correction: a new view has none), px.
fn prediction_errors(
    model: &MetricModel,
    predicted: &[MetricObs],
    hand_from_base: &[Rigid],
) -> crate::classical::ErrorSummary {
    let cam = Camera {
        width: 0,
        height: 0,
        intrinsics: model.intrinsics,
        distortion: model.distortion,
    };
    let errors: Vec<f64> = predicted
        .iter()
        .map(|ob| {
            cam.project(&(model.cam_from_hand * (hand_from_base[ob.view] * model.points[ob.point])))
                .map(|p| (p.x - ob.x[0]).hypot(p.y - ob.x[1]))
                .unwrap_or(f64::INFINITY)
        })
        .collect();
    crate::classical::ErrorSummary::of(&errors)
}

/// Per point of `model`, the largest angle (deg) between two of its rays in `obs`: from the
/// point to the centres of the cameras that observe it (their poses corrected), H&Z 12.6's
/// measure of how well the rays fix it. 0 for a point seen from one centre.
pub fn triangulation_angles_deg(
    model: &MetricModel,
    obs: &[MetricObs],
    hand_from_base: &[Rigid],
) -> Vec<f64> {
    let centres: Vec<Point3<f64>> = (0..hand_from_base.len())
        .map(|v| {
            let hand_from_base = match model.pose_corrections.get(v) {
                Some(c) => corrected_pose(&hand_from_base[v], c),
                None => hand_from_base[v],
            };
            let cam_from_base = model.cam_from_hand * hand_from_base;
            Point3::from(cam_from_base.inverse().translation.vector)
        })
        .collect();
    let mut rays: Vec<Vec<Vector3<f64>>> = vec![Vec::new(); model.points.len()];
    for ob in obs {
        if let Some(ray) = (centres[ob.view] - model.points[ob.point]).try_normalize(0.0) {
            rays[ob.point].push(ray);
        }
    }
    rays.iter()
        .map(|r| {
            // The smallest cosine over all pairs is the widest angle.
            let mut min_cos = 1.0f64;
            for (i, a) in r.iter().enumerate() {
                for b in &r[i + 1..] {
                    min_cos = min_cos.min(a.dot(b));
                }
            }
            min_cos.clamp(-1.0, 1.0).acos().to_degrees()
        })
        .collect()
}

/// A view tied to the fit by fewer observations than this is weak (every view of a sequence
/// that registered well has hundreds): its other tracks are triangulated from the robot poses.
pub const WEAK_VIEW_OBSERVATIONS: usize = 100;
/// Rays of a track triangulated from the robot poses must meet at this angle at least, deg
/// (below it the depth rests on the noise).
const MIN_TRIANGULATION_DEG: f64 = 2.0;

/// The robot as a second source: tracks the projective stage could not reconstruct (their
/// views were not registered, or not enough of them) are triangulated through the calibrated
/// cameras, cam_from_base_i = X hand_i_from_base (corrected), where they reach a weak view
/// (fewer than [`WEAK_VIEW_OBSERVATIONS`] observations). A track is added only where its rays
/// meet at [`MIN_TRIANGULATION_DEG`] or more and every observation reprojects within
/// `max_reprojection_px`, in front of its camera. Returns the indices of the added
/// `candidates` (their points are appended to the model, their observations to `obs`).
pub fn add_weak_view_tracks(
    model: &mut MetricModel,
    obs: &mut Vec<MetricObs>,
    hand_from_base: &[Rigid],
    candidates: &[Vec<(usize, [f64; 2])>],
    o: &CalibrateOptions,
) -> Vec<usize> {
    let mut per_view = vec![0usize; hand_from_base.len()];
    for ob in obs.iter() {
        per_view[ob.view] += 1;
    }
    let weak: Vec<bool> = per_view
        .iter()
        .map(|&n| n < WEAK_VIEW_OBSERVATIONS)
        .collect();
    if !weak.iter().any(|w| *w) {
        return Vec::new();
    }
    let (cam, x) = apply(model, &[0.0; GLOBALS]);
    let corrections = |v: usize| model.pose_corrections.get(v).copied().unwrap_or([0.0; 6]);
    let cam_from_base: Vec<Rigid> = (0..hand_from_base.len())
        .map(|v| x * corrected(&hand_from_base[v], &corrections(v), &[0.0; 6]))
        .collect();
    let found: Vec<Option<Point3<f64>>> = candidates
        .par_iter()
        .map(|track| {
            if track.len() < 2 || !track.iter().any(|(v, _)| weak.get(*v) == Some(&true)) {
                return None;
            }
            let views: Vec<(Rigid, [f64; 2])> =
                track.iter().map(|(v, p)| (cam_from_base[*v], *p)).collect();
            let q = triangulate_metric(&cam, &views)?;
            let mut rays = Vec::with_capacity(views.len());
            for (pose, px) in &views {
                let in_cam = pose * q;
                let p = cam.project(&in_cam)?;
                if in_cam.z <= 0.0 || (p.x - px[0]).hypot(p.y - px[1]) > o.max_reprojection_px {
                    return None;
                }
                // The ray from the camera centre to the point, in the base frame.
                rays.push((q - pose.inverse() * Point3::origin()).normalize());
            }
            let widest = rays
                .iter()
                .flat_map(|a| rays.iter().map(move |b| a.angle(b)))
                .fold(0.0, f64::max);
            (widest.to_degrees() >= MIN_TRIANGULATION_DEG).then_some(q)
        })
        .collect();
    let mut added = Vec::new();
    for (k, q) in found.into_iter().enumerate() {
        let Some(q) = q else { continue };
        let point = model.points.len();
        model.points.push(q);
        for (v, p) in &candidates[k] {
            obs.push(MetricObs {
                view: *v,
                point,
                x: *p,
            });
        }
        added.push(k);
    }
    added
}

/// Why the metric calibration is refused.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error("the metric fit kept {kept} of {total} observations (the rest reproject worse than {max_px} px or lie behind the camera): the upgrade's camera (alpha_u {alpha_u:.1}, alpha_v {alpha_v:.1}, skew {skew:.1} px) is not the real one; check the motion check, or give a focal length guess (--focal-guess PX) and rerun from `upgrade`")]
    LostObservations {
        kept: usize,
        total: usize,
        max_px: f64,
        alpha_u: f64,
        alpha_v: f64,
        skew: f64,
    },
    #[error("the metric fit ended with a calibration that cannot be right: {findings}. Check the pose file (--pose-direction, --length-unit) and the order of images and poses")]
    Implausible { findings: String },
    #[error("the calibration does not predict views it did not see: fitted without every {every}th view ({test} views), it predicts those views' points {median:.1} px off (median; limit {limit:.1} px, {share:.0}% of the image diagonal), while it fits its own views to {fit:.2} px RMS. The robot poses and the images disagree: check the pose file (--pose-direction, --length-unit), the order of images and poses, and that the camera is rigidly fixed to the hand")]
    PoorPrediction {
        every: usize,
        test: usize,
        median: f64,
        limit: f64,
        share: f64,
        fit: f64,
    },
}

/// The standard deviations of hand_from_cam's translation (mm) from the covariance of
/// cam_from_hand = (R, t) over (rotation left perturbation d, translation e): hand_from_cam's
/// translation is -R^T t, and to first order it moves by -R^T [t]x d - R^T e.
pub fn hand_from_cam_translation_std(
    cam_from_hand: &Rigid,
    covariance: &[Vec<f64>],
) -> Option<[f64; 3]> {
    if covariance.len() != 6 || covariance.iter().any(|r| r.len() != 6) {
        return None;
    }
    let rt = cam_from_hand
        .rotation
        .to_rotation_matrix()
        .matrix()
        .transpose();
    let t = cam_from_hand.translation.vector;
    let jd = -rt * t.cross_matrix();
    let mut j = SMatrix::<f64, 3, 6>::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&jd);
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-rt));
    let c = SMatrix::<f64, 6, 6>::from_fn(|r, k| covariance[r][k]);
    let cov = j * c * j.transpose();
    Some(std::array::from_fn(|k| cov[(k, k)].max(0.0).sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// The optimal triangulation returns the point from exact pixels, through distortion and
    /// skew, and from noisy ones a point that reprojects no worse than the linear one.
    #[test]
    fn the_optimal_triangulation_minimises_the_pixel_error() {
        let cam = Camera {
            width: 640,
            height: 480,
            intrinsics: Intrinsics {
                alpha_u: 800.0,
                alpha_v: 790.0,
                skew: 2.0,
                u0: 320.0,
                v0: 240.0,
            },
            distortion: Distortion {
                k1: -0.25,
                k2: 0.1,
                p1: 0.001,
                p2: -0.0005,
                k3: 0.0,
            },
        };
        let truth = Point3::new(120.0, -80.0, 40.0);
        let poses: Vec<Rigid> = (0..5)
            .map(|k| {
                let a = 0.15 * k as f64;
                rigid(
                    Rotation3::from_scaled_axis(Vector3::new(0.05 * a, -a, 0.02)),
                    Vector3::new(-100.0 + 60.0 * k as f64, 30.0, 900.0 + 40.0 * k as f64),
                )
            })
            .collect();
        let pixels: Vec<[f64; 2]> = poses
            .iter()
            .map(|p| {
                let q = cam.project(&(p * truth)).unwrap_or_else(|| unreachable!());
                [q.x, q.y]
            })
            .collect();
        let exact: Vec<(Rigid, [f64; 2])> =
            poses.iter().copied().zip(pixels.iter().copied()).collect();
        let q = triangulate_optimal(&cam, &exact).unwrap_or_else(|| unreachable!());
        assert!((q - truth).norm() < 1e-6, "{q} against {truth}");
        let noisy: Vec<(Rigid, [f64; 2])> = exact
            .iter()
            .enumerate()
            .map(|(k, (p, x))| {
                (
                    *p,
                    [
                        x[0] + [0.9, -1.2, 0.4, 1.5, -0.7][k],
                        x[1] - [0.3, 1.1, -1.4, 0.2, 0.8][k],
                    ],
                )
            })
            .collect();
        let sq = |q: &Point3<f64>| -> f64 {
            noisy
                .iter()
                .map(|(p, x)| {
                    let r = cam.project(&(p * q)).unwrap_or_else(|| unreachable!());
                    (r.x - x[0]).powi(2) + (r.y - x[1]).powi(2)
                })
                .sum()
        };
        let linear = triangulate_metric(&cam, &noisy).unwrap_or_else(|| unreachable!());
        let optimal = triangulate_optimal(&cam, &noisy).unwrap_or_else(|| unreachable!());
        assert!(
            sq(&optimal) <= sq(&linear),
            "{} against {}",
            sq(&optimal),
            sq(&linear)
        );
        // At the minimum, a small move in any direction costs more.
        for d in [Vector3::x(), Vector3::y(), Vector3::z()] {
            assert!(sq(&(optimal + 0.05 * d)) > sq(&optimal));
            assert!(sq(&(optimal - 0.05 * d)) > sq(&optimal));
        }
    }

    /// A synthetic eye-in-hand sequence: 16 cameras about 1 m from a 400 mm cloud of points,
    /// the reported robot poses off by `pose_noise` (deg, mm per axis), the pixels by
    /// `pixel_noise`. Returns the true model, the observations and the reported poses.
    pub(super) fn sequence(
        seed: u64,
        pose_noise: (f64, f64),
        pixel_noise: f64,
    ) -> (MetricModel, Vec<MetricObs>, Vec<Rigid>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let unit = Normal::new(0.0, 1.0).unwrap_or_else(|_| unreachable!());
        let intrinsics = Intrinsics {
            alpha_u: 800.0,
            alpha_v: 795.0,
            skew: 0.0,
            u0: 322.0,
            v0: 241.0,
        };
        let cam = Camera {
            width: 640,
            height: 480,
            intrinsics,
            distortion: Distortion::default(),
        };
        let cam_from_hand = rigid(
            Rotation3::from_scaled_axis(Vector3::new(0.1, -0.2, 0.3)),
            Vector3::new(40.0, -20.0, 60.0),
        );
        let points: Vec<Point3<f64>> = (0..400)
            .map(|_| {
                Point3::new(
                    200.0 * (2.0 * rand::Rng::gen::<f64>(&mut rng) - 1.0),
                    200.0 * (2.0 * rand::Rng::gen::<f64>(&mut rng) - 1.0),
                    200.0 * (2.0 * rand::Rng::gen::<f64>(&mut rng) - 1.0),
                )
            })
            .collect();
        let mut reported = Vec::new();
        let mut obs = Vec::new();
        for v in 0..16 {
            let a = v as f64 * 0.4;
            let eye = Vector3::new(
                900.0 * a.cos() * 0.5,
                900.0 * a.sin() * 0.5,
                -900.0 + 60.0 * (v % 3) as f64,
            );
            let z = (-eye).normalize();
            let x = z.cross(&Vector3::new(0.3 * a.sin(), 1.0, 0.2)).normalize();
            let y = z.cross(&x);
            let r = Rotation3::from_matrix_unchecked(Matrix3::from_rows(&[
                x.transpose(),
                y.transpose(),
                z.transpose(),
            ]));
            let cam_from_base = rigid(r, -(r * eye));
            let hand_from_base = cam_from_hand.inverse() * cam_from_base;
            let (d, m) = pose_noise;
            let noise: [f64; 6] = std::array::from_fn(|k| {
                unit.sample(&mut rng) * if k < 3 { d.to_radians() } else { m }
            });
            reported.push(corrected(&hand_from_base, &noise, &[0.0; 6]));
            for (j, q) in points.iter().enumerate() {
                if let Some(p) = cam.project(&(cam_from_base * q)) {
                    if p.x >= 0.0 && p.y >= 0.0 && p.x < 640.0 && p.y < 480.0 {
                        obs.push(MetricObs {
                            view: v,
                            point: j,
                            x: [
                                p.x + pixel_noise * unit.sample(&mut rng),
                                p.y + pixel_noise * unit.sample(&mut rng),
                            ],
                        });
                    }
                }
            }
        }
        let model = MetricModel {
            intrinsics,
            distortion: Distortion::default(),
            cam_from_hand,
            points,
            pose_corrections: Vec::new(),
        };
        (model, obs, reported)
    }

    /// Steps of the central differences: globals, pose corrections (rad, mm), points (mm).
    const STEPS: [f64; GLOBALS] = [
        1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6, 1e-7, 1e-7, 1e-6, 1e-7, 1e-7, 1e-7, 1e-4, 1e-4,
        1e-4,
    ];
    const POSE_STEPS: [f64; 6] = [1e-7, 1e-7, 1e-7, 1e-4, 1e-4, 1e-4];
    const POINT_STEP_MM: f64 = 1e-4;

    /// The central differences the analytic Jacobians are checked against.
    fn linearise_by_differences(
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
        // The perturbed cameras and poses are the same for every observation: built once.
        let globals: Vec<[(Camera, Rigid); 2]> = free
            .iter()
            .map(|&k| {
                let mut d = [0.0; GLOBALS];
                d[k] = STEPS[k];
                let plus = apply(model, &d);
                d[k] = -STEPS[k];
                [plus, apply(model, &d)]
            })
            .collect();
        let views: Vec<(Rigid, Vec<[Rigid; 2]>)> = hand_from_base
            .iter()
            .zip(&model.pose_corrections)
            .map(|(hb, c)| {
                let h = corrected(hb, c, &[0.0; 6]);
                let steps = if poses {
                    (0..6)
                        .map(|k| {
                            let mut d = [0.0; 6];
                            d[k] = POSE_STEPS[k];
                            let h1 = corrected(hb, c, &d);
                            d[k] = -POSE_STEPS[k];
                            [h1, corrected(hb, c, &d)]
                        })
                        .collect()
                } else {
                    Vec::new()
                };
                (h, steps)
            })
            .collect();
        obs.par_iter()
            .zip(ow.par_iter())
            .map(|(o, f)| {
                let w = w_image * f;
                let q = model.points[o.point];
                let (h, pose_steps) = &views[o.view];
                let h = *h;
                let p = predict(&cam, &x, &h, &q)?;
                let r = [(p[0] - o.x[0]) * w, (p[1] - o.x[1]) * w];
                let mut j = JacobianRow::new();
                for (a, &k) in free.iter().enumerate() {
                    let [(c1, x1), (c2, x2)] = &globals[a];
                    let (u, v) = (predict(c1, x1, &h, &q)?, predict(c2, x2, &h, &q)?);
                    j.push((
                        a,
                        [
                            w * (u[0] - v[0]) / (2.0 * STEPS[k]),
                            w * (u[1] - v[1]) / (2.0 * STEPS[k]),
                        ],
                    ));
                }
                if poses {
                    for (k, [h1, h2]) in pose_steps.iter().enumerate() {
                        let (u, v) = (predict(&cam, &x, h1, &q)?, predict(&cam, &x, h2, &q)?);
                        j.push((
                            g + 6 * o.view + k,
                            [
                                w * (u[0] - v[0]) / (2.0 * POSE_STEPS[k]),
                                w * (u[1] - v[1]) / (2.0 * POSE_STEPS[k]),
                            ],
                        ));
                    }
                }
                let mut jp = SMatrix::<f64, 2, 3>::zeros();
                for a in 0..3 {
                    let mut q1 = q;
                    q1[a] += POINT_STEP_MM;
                    let mut q2 = q;
                    q2[a] -= POINT_STEP_MM;
                    let (u, v) = (predict(&cam, &x, &h, &q1)?, predict(&cam, &x, &h, &q2)?);
                    jp[(0, a)] = w * (u[0] - v[0]) / (2.0 * POINT_STEP_MM);
                    jp[(1, a)] = w * (u[1] - v[1]) / (2.0 * POINT_STEP_MM);
                }
                Some(Lin { r, j, jp })
            })
            .collect()
    }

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

    /// `noise`'s noise levels as they are (not estimated), one fit with no refits, the tracks
    /// unweighted (the weights count a duplicated observation as new degrees of freedom; the
    /// tests using this are of the covariance alone): the usual covariance, and clustered.
    fn covariance_options(noise: CalibrateOptions) -> [CalibrateOptions; 2] {
        let usual = CalibrateOptions {
            estimate_noise: false,
            holdout_every: 0,
            reported_poses_hand_eye: false,
            track_clustered_covariance: false,
            track_weights: false,
            ..noise
        };
        let clustered = CalibrateOptions {
            track_clustered_covariance: true,
            ..usual.clone()
        };
        [usual, clustered]
    }

    /// The covariance clustered by track: with independent errors it is the model's, within
    /// the scatter of an estimate over 400 tracks; with every observation entered twice (the
    /// same pixel twice in its track: errors shared, no new information) the model's standard
    /// deviations shrink by about sqrt(2) while the clustered ones stay.
    #[test]
    fn the_track_clustered_covariance_holds_errors_a_track_shares() {
        let (model, obs, reported) = sequence(11, (0.0, 0.0), 0.3);
        let [fixed, clustered] = covariance_options(CalibrateOptions {
            pose_prior_deg: None,
            pose_prior_mm: None,
            ..CalibrateOptions::default()
        });
        let sd = |o: &CalibrateOptions, obs: &[MetricObs]| {
            let (mut m, mut ob) = (model.clone(), obs.to_vec());
            fit(&mut m, &mut ob, &reported, 16, o).std_dev
        };
        let twice: Vec<MetricObs> = obs.iter().flat_map(|o| [*o, *o]).collect();
        let (model_sd, clustered_sd) = (sd(&fixed, &obs), sd(&clustered, &obs));
        let (model_twice, clustered_twice) = (sd(&fixed, &twice), sd(&clustered, &twice));
        // alpha_u, u0, the hand-eye rotation about x and translation along z.
        for k in [0, 3, 10, 15] {
            let ratio = clustered_sd[k] / model_sd[k];
            assert!((0.8..1.25).contains(&ratio), "{}: {ratio}", PARAM_NAMES[k]);
            let shrunk = model_twice[k] / model_sd[k];
            // (1 / sqrt(2), less the residual degrees of freedom the points take: 3 a track.)
            assert!(
                (shrunk * 2f64.sqrt() - 1.0).abs() < 0.05,
                "{}: {shrunk}",
                PARAM_NAMES[k]
            );
            let kept = clustered_twice[k] / clustered_sd[k];
            assert!((kept - 1.0).abs() < 1e-3, "{}: {kept}", PARAM_NAMES[k]);
        }
    }

    /// The pose priors enter the clustered covariance at their expected share: on the test
    /// sequences with the robot's noise carrying most of the hand-eye's error (0.05 deg and
    /// 0.3 mm against 0.05 px) and the noise levels known, so that the usual covariance is
    /// right, the clustered hand-eye standard deviations are within 15 % of it in every
    /// sequence (measured: 0.92 to 1.01). With the priors' scores as clusters of their own
    /// the first sequence's rotation about x had 0.76 of it (their leverage: each is one of
    /// 16 that fix the hand-eye).
    #[test]
    fn the_pose_priors_enter_the_clustered_covariance_at_their_expected_share() {
        for seed in 1..=8u64 {
            let (model, obs, reported) = sequence(seed, (0.05, 0.3), 0.05);
            let [usual, clustered] = covariance_options(CalibrateOptions {
                pose_prior_deg: Some(0.05),
                pose_prior_mm: Some(0.3),
                image_sigma_px: 0.05,
                ..CalibrateOptions::default()
            });
            let sd = |o: &CalibrateOptions| {
                let (mut m, mut ob) = (model.clone(), obs.clone());
                fit(&mut m, &mut ob, &reported, 16, o).std_dev
            };
            let (usual_sd, clustered_sd) = (sd(&usual), sd(&clustered));
            for k in 10..16 {
                let ratio = clustered_sd[k] / usual_sd[k];
                assert!(
                    (0.85..1.15).contains(&ratio),
                    "seed {seed}, {}: clustered / usual {ratio:.3}",
                    PARAM_NAMES[k]
                );
            }
        }
    }

    /// A point 0.2 mm in front of one camera, seen there at the principal point and where it
    /// projects in two neighbouring views (a triangulation a track at that view's epipoles
    /// allows), is left out of the fit: its observations are among the removed ones, and the
    /// hand-eye translation's standard deviations are those of the fit without it (kept, its
    /// image moves by f / 0.2 px per mm of the camera, and t_x's came out at 0.75 of them).
    #[test]
    fn a_point_at_a_cameras_centre_is_left_out() {
        let (model, obs, reported) = sequence(3, (0.0, 0.0), 0.2);
        let o = CalibrateOptions {
            holdout_every: 0,
            reported_poses_hand_eye: false,
            ..CalibrateOptions::default()
        };
        let (mut plain, mut plain_obs) = (model.clone(), obs.clone());
        let without = fit(&mut plain, &mut plain_obs, &reported, 16, &o);
        let (mut with, mut with_obs) = (model.clone(), obs.clone());
        let (cam, cam_from_hand) = apply(&model, &[0.0; GLOBALS]);
        let base_from_cam = (cam_from_hand * reported[5]).inverse();
        let q = base_from_cam * Point3::new(0.0, 0.0, 0.2);
        with.points.push(q);
        let j = with.points.len() - 1;
        let mut added = 0;
        for v in [4, 5, 6] {
            if let Some(p) = cam.project(&(cam_from_hand * (reported[v] * q))) {
                with_obs.push(MetricObs {
                    view: v,
                    point: j,
                    x: [p.x, p.y],
                });
                added += 1;
            }
        }
        assert!(added >= 2, "the point is seen in {added} views");
        let report = fit(&mut with, &mut with_obs, &reported, 16, &o);
        assert_eq!(
            report.removed_observations,
            without.removed_observations + added
        );
        for k in 13..16 {
            let ratio = report.std_dev[k] / without.std_dev[k];
            assert!((ratio - 1.0).abs() < 0.01, "{}: {ratio}", PARAM_NAMES[k]);
        }
    }

    /// The observations with every tenth track's feature moving with the viewpoint: 2 px
    /// around a circle as the camera circles the scene (0.4 rad a view), each track from its
    /// own phase.
    fn moving_every_tenth_track(obs: &[MetricObs]) -> Vec<MetricObs> {
        obs.iter()
            .map(|ob| {
                let a = 0.4 * ob.view as f64 + ob.point as f64;
                let x = if ob.point.is_multiple_of(10) {
                    [ob.x[0] + 2.0 * a.cos(), ob.x[1] + 2.0 * a.sin()]
                } else {
                    ob.x
                };
                MetricObs { x, ..*ob }
            })
            .collect()
    }

    /// The robust bread is the weighed normal matrix less a positive semi-definite term from
    /// the down-weighted tracks alone: the same matrix where every track weighs 1, smaller
    /// (never larger in any direction) where the moving tracks of
    /// [`moving_every_tenth_track`] are discounted.
    #[test]
    fn the_robust_bread_discounts_only_the_down_weighted_tracks() {
        let (model, obs, reported) = sequence(3, (0.02, 0.05), 0.2);
        let shifted = moving_every_tenth_track(&obs);
        let o = CalibrateOptions {
            holdout_every: 0,
            reported_poses_hand_eye: false,
            estimate_noise: false,
            ..CalibrateOptions::default()
        };
        let (mut m, mut kept) = (model.clone(), shifted);
        fit(&mut m, &mut kept, &reported, 16, &o);
        let free = mask(&o);
        let mut f = FinalFit {
            ow: vec![1.0; kept.len()],
            consistency: 1.0,
            track_scale2: None,
            by_point: observations_by_point(&kept, m.points.len()),
            obs: &kept,
            hand_from_base: &reported,
            free: &free,
        };
        let t = weigh_tracks(&m, &f).expect("weights");
        f.ow = t.ow;
        let mut lambda = WARM_LAMBDA;
        let (_, normal) = f.solve(&mut m, &o, 1, &mut lambda);
        let w = 1.0 / o.image_sigma_px;
        let lin = linearise(&m, &kept, &reported, &free, true, w, &f.ow);
        let bread = robust_bread(&normal, &lin, &f, t.scale2, w);
        assert!(
            crate::optim::cholesky::inverse(bread.clone()).is_some(),
            "not definite"
        );
        let eig = (&normal - &bread).symmetric_eigen().eigenvalues;
        let (lo, hi) = (eig.min(), eig.max());
        assert!(hi > 0.0 && lo > -1e-9 * hi, "eigenvalues {lo} to {hi}");
        // Where no track is discounted, the bread is the normal matrix itself.
        f.ow = vec![1.0; kept.len()];
        let lin = linearise(&m, &kept, &reported, &free, true, w, &f.ow);
        let same = robust_bread(&normal, &lin, &f, t.scale2, w);
        assert_eq!(same, normal);
    }

    /// The consistency factor against a Monte Carlo estimate of E[w(t) t] / d over
    /// chi-square draws (sums of squared standard normals), 100 000 a degree of freedom.
    #[test]
    fn the_consistency_factor_is_the_weights_share_under_gaussian_errors() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        let unit = Normal::new(0.0, 1.0).unwrap_or_else(|_| unreachable!());
        for d in [1usize, 5, 29, 120] {
            let n = 100_000;
            let mut sum = 0.0;
            for _ in 0..n {
                let t: f64 = (0..d)
                    .map(|_| {
                        let z: f64 = unit.sample(&mut rng);
                        z * z
                    })
                    .sum();
                sum += track_weight(t, d as f64) * t;
            }
            let mc = sum / (n as f64 * d as f64);
            let c = gaussian_consistency(d as f64);
            assert!((c - mc).abs() < 0.004, "d = {d}: {c} against {mc}");
            assert!(c < 1.0 && c > 0.7, "d = {d}: {c}");
        }
    }

    /// Tracks whose feature moves with the viewpoint (a tenth of them, 2 px around a circle
    /// as the camera circles the scene, [`moving_every_tenth_track`], as where one surface's edge crosses another's texture
    /// at a different depth) are down-weighted, all of them and nearly nothing else, and the
    /// calibration stays with the truth where the unweighted fit is pulled off it.
    #[test]
    fn tracks_that_move_with_the_viewpoint_are_down_weighted() {
        let (model, obs, reported) = sequence(3, (0.02, 0.05), 0.2);
        let shifted = moving_every_tenth_track(&obs);
        let sliders = (0..model.points.len())
            .filter(|p| p.is_multiple_of(10))
            .count();
        let on = CalibrateOptions {
            holdout_every: 0,
            reported_poses_hand_eye: false,
            ..CalibrateOptions::default()
        };
        let off = CalibrateOptions {
            track_weights: false,
            ..on.clone()
        };
        let run = |o: &CalibrateOptions| {
            let (mut m, mut ob) = (model.clone(), shifted.clone());
            let r = fit(&mut m, &mut ob, &reported, 16, o);
            (m, r)
        };
        let (m_on, r_on) = run(&on);
        let (m_off, r_off) = run(&off);
        let w = r_on.track_weights.expect("weights");
        // As many tracks weigh under 0.5 as move, within 2 (the moving ones; the others'
        // chance of it is nil: 16 views, d = 29, w < 0.5 takes a chi-square beyond 62).
        assert!(
            (sliders - 2..=sliders + 2).contains(&w.down_weighted),
            "{w:?}, {sliders} moving"
        );
        // The image noise is the other tracks' (0.2 px), where unweighted it is inflated.
        let image = |r: &FitReport| r.noise.map_or(f64::NAN, |n| n.image_px);
        assert!((image(&r_on) / 0.2 - 1.0).abs() < 0.05, "{:?}", r_on.noise);
        assert!(image(&r_off) > 0.3, "{:?}", r_off.noise);
        // alpha_u, u0, v0: within 2 of their standard deviations of the truth, and at most
        // half as far off as unweighted (u0 and v0; alpha_u: closer).
        let get = |m: &MetricModel| [m.intrinsics.alpha_u, m.intrinsics.u0, m.intrinsics.v0];
        let (on_err, off_err) = (get(&m_on), get(&m_off));
        for (i, (k, truth)) in [(0, 800.0), (3, 322.0), (4, 241.0)].into_iter().enumerate() {
            let (e_on, e_off) = ((on_err[i] - truth).abs(), (off_err[i] - truth).abs());
            let name = PARAM_NAMES[k];
            assert!(
                e_on < 2.0 * r_on.std_dev[k],
                "{name}: {e_on} sd {}",
                r_on.std_dev[k]
            );
            let factor = if k == 0 { 1.0 } else { 0.5 };
            assert!(
                e_on < factor * e_off,
                "{name}: {e_on} against {e_off} unweighted"
            );
        }
    }

    #[test]
    fn the_noise_levels_are_estimated_from_the_fit() {
        let truth = (0.1, 0.3, 0.25);
        let (model, mut obs, reported) = sequence(7, (truth.0, truth.1), truth.2);
        let mut obs2 = obs.clone();
        let mut start = model.clone();
        start.intrinsics.alpha_u += 3.0;
        start.intrinsics.u0 -= 2.0;
        let o = CalibrateOptions::default();
        let report = fit(&mut start, &mut obs, &reported, 16, &o);
        let n = report.noise.expect("noise levels");
        assert!(n.rounds > 0, "{n:?}");
        // Each level within 25% of the truth (16 views: the pose groups' redundancy is about
        // 40 each, so their estimates scatter by some 20%).
        assert!((n.image_px / truth.2 - 1.0).abs() < 0.1, "{n:?}");
        assert!((n.pose_deg / truth.0 - 1.0).abs() < 0.25, "{n:?}");
        assert!((n.pose_mm / truth.1 - 1.0).abs() < 0.25, "{n:?}");
        // And the calibration is the true one within 3 of its standard deviations.
        let i = start.intrinsics;
        assert!(
            (i.alpha_u - 800.0).abs() < 3.0 * report.std_dev[0],
            "{i:?} {:?}",
            report.std_dev
        );
        assert!(
            (i.u0 - 322.0).abs() < 3.0 * report.std_dev[3],
            "{i:?} {:?}",
            report.std_dev
        );
        // Held as given (estimate_noise off), the levels are the options'.
        let mut again = model.clone();
        let fixed = CalibrateOptions {
            estimate_noise: false,
            ..CalibrateOptions::default()
        };
        let n2 = fit(&mut again, &mut obs2, &reported, 16, &fixed)
            .noise
            .expect("noise levels");
        assert_eq!((n2.rounds, n2.pose_deg, n2.pose_mm), (0, 0.05, 0.1));
    }

    #[test]
    fn hand_from_cam_translation_std_propagates_the_covariance() {
        let x = rigid(
            Rotation3::from_scaled_axis(Vector3::new(0.3, -0.5, 1.1)),
            Vector3::new(40.0, -70.0, 120.0),
        );
        // A covariance with rotation-translation coupling: A A^T.
        let a = SMatrix::<f64, 6, 6>::from_fn(|r, c| {
            ((r * 7 + c * 3) % 5) as f64 * 0.01 + if r == c { 0.02 } else { 0.0 }
        });
        let cov = a * a.transpose();
        let rows: Vec<Vec<f64>> = (0..6)
            .map(|r| (0..6).map(|c| cov[(r, c)]).collect())
            .collect();
        let got = hand_from_cam_translation_std(&x, &rows).expect("a 6x6 covariance");
        // Against the Jacobian of -R(d)^T (t + e) by central differences.
        let f = |p: &[f64; 6]| -> Vector3<f64> {
            let r = Rotation3::from_scaled_axis(Vector3::new(p[0], p[1], p[2]))
                * x.rotation.to_rotation_matrix();
            -(r.transpose() * (x.translation.vector + Vector3::new(p[3], p[4], p[5])))
        };
        let mut j = SMatrix::<f64, 3, 6>::zeros();
        for k in 0..6 {
            let (mut p, mut q) = ([0.0; 6], [0.0; 6]);
            p[k] = 1e-6;
            q[k] = -1e-6;
            j.set_column(k, &((f(&p) - f(&q)) / 2e-6));
        }
        let want = j * cov * j.transpose();
        for k in 0..3 {
            assert!(
                (got[k] - want[(k, k)].sqrt()).abs() < 1e-6 * (1.0 + got[k]),
                "{got:?}"
            );
        }
        assert!(hand_from_cam_translation_std(&x, &rows[..5]).is_none());
    }

    #[test]
    fn triangulation_angles_are_the_widest_pair_of_rays() {
        // Cameras at the hand (identity hand-eye) with centres (0,0,0), (100,0,0) and again
        // (0,0,0): hand_from_base translates by minus the centre.
        let at = |x: f64| rigid(Rotation3::identity(), Vector3::new(-x, 0.0, 0.0));
        let model = MetricModel {
            intrinsics: Intrinsics {
                alpha_u: 1000.0,
                alpha_v: 1000.0,
                skew: 0.0,
                u0: 320.0,
                v0: 240.0,
            },
            distortion: Distortion::default(),
            cam_from_hand: Rigid::identity(),
            points: vec![
                Point3::new(50.0, 0.0, 50.0),
                Point3::new(50.0, 0.0, 1e5),
                Point3::new(0.0, 0.0, 10.0),
            ],
            pose_corrections: vec![[0.0; 6]; 3],
        };
        let ob = |view, point| MetricObs {
            view,
            point,
            x: [0.0; 2],
        };
        let obs = [ob(0, 0), ob(1, 0), ob(2, 0), ob(0, 1), ob(1, 1), ob(2, 2)];
        let a = triangulation_angles_deg(&model, &obs, &[at(0.0), at(100.0), at(0.0)]);
        // Rays of 45 deg either side of the normal; 100 mm seen from 100 m: 0.057 deg; a
        // point seen once: 0.
        assert!((a[0] - 90.0).abs() < 1e-9, "{a:?}");
        assert!(
            (a[1] - (100.0f64 / 1e5).atan().to_degrees()).abs() < 1e-6,
            "{a:?}"
        );
        assert_eq!(a[2], 0.0);
        assert!(a[1] < HOLDOUT_MIN_TRIANGULATION_DEG);
    }

    #[test]
    fn the_holdout_predicts_left_out_views_within_the_robot_noise() {
        let (model, obs, reported) = sequence(3, (0.02, 0.05), 0.2);
        let o = CalibrateOptions::default();
        let h = holdout(&model, &obs, &reported, 16, 4, &o).expect("a hold-out");
        assert_eq!((h.train_views, h.test_views), (12, 4));
        // 0.02 deg of pose noise at 1 m is 0.3 px at this focal length: the median prediction
        // error lies within a pixel, and the fit's own RMS between the pixel noise (0.2) less
        // the parameters' share and the pixel noise plus the poses' part (0.3).
        assert!(h.prediction.median_px < 1.0, "{h:?}");
        assert!(h.fit_rms_px > 0.15 && h.fit_rms_px < 0.4, "{h:?}");
        // Too few views to leave some out (6 views: 5 to train on): no hold-out.
        let few: Vec<MetricObs> = obs.iter().filter(|ob| ob.view < 6).copied().collect();
        assert!(holdout(&model, &few, &reported[..6], 6, 4, &o).is_none());
    }

    /// Kinematic errors that follow the pose (systematic over the workspace, as a real arm's
    /// are) are taken up by the fit's per-pose corrections, which a new view lacks: the
    /// hand-eye refitted for the reported poses predicts the held-out views better, at the
    /// median (by more than 10 %) and the 90th percentile. With exact poses the refit keeps
    /// the fit's transform.
    #[test]
    fn the_hand_eye_for_reported_poses_predicts_better_under_systematic_pose_errors() {
        let o = CalibrateOptions::default();
        let (model, obs, exact) = sequence(5, (0.0, 0.0), 0.2);
        // Reported = true but for a stretch of the reach (link lengths off by 0.1 to 0.2 %) and a
        // tilt growing with it (2 urad a mm): about 2 mm and 0.1 deg at the sequence's 1 m.
        let stretch = Matrix3::new(0.002, 0.001, 0.0, 0.0, -0.0015, 0.0, 0.0, 0.0, 0.001);
        let systematic: Vec<Rigid> = exact
            .iter()
            .map(|hand_from_base| {
                let base_from_hand = hand_from_base.inverse();
                let t = base_from_hand.translation.vector;
                let tilt = Rotation3::from_scaled_axis(Vector3::new(t.y, -t.x, 0.0) * 2e-6);
                rigid(
                    tilt * base_from_hand.rotation.to_rotation_matrix(),
                    t + stretch * t,
                )
                .inverse()
            })
            .collect();
        let h = holdout(&model, &obs, &systematic, 16, 4, &o).expect("a hold-out");
        let r = h
            .reported_poses
            .as_ref()
            .expect("refitted for the reported poses");
        assert_eq!(h.reported_poses_predict_better(), Some(true), "{h:?}");
        assert!(
            r.prediction.median_px < 0.9 * h.prediction.median_px,
            "{:?} against {:?}",
            r.prediction,
            h.prediction
        );
        // Exact poses: the refit from the fit's solution stays within a fraction of the
        // translation's standard deviations (0.05, 0.05, 0.4 mm here) of the fit's transform.
        let (mut fitted, mut kept) = (model.clone(), obs.clone());
        fit(&mut fitted, &mut kept, &exact, 16, &o);
        let (refit, report) = refit_for_reported_poses(&fitted, &obs, &exact, 16, &o);
        let d = fitted.cam_from_hand.inverse() * refit.cam_from_hand;
        assert!(
            d.rotation.angle().to_degrees() < 0.005 && d.translation.vector.norm() < 0.2,
            "{d:?}"
        );
        // 0.2 px of noise an axis: 0.28 px an observation.
        assert!(report.rms_px < 0.3, "{}", report.rms_px);
    }
}

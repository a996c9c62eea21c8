//! The metric start from the robot's motions and the image pairs' epipolar geometry, beside the
//! paper's eq. 6: it needs no projective frame.
//!
//! For a camera C (alpha_u, alpha_v, u0, v0, the skew held at 0), OpenCV's radial distortion
//! (k1, k2) and the hand-eye X = cam_from_hand, the relative motion of the cameras of every image
//! pair (a, b) follows from the robot's:
//!   cam_b_from_cam_a = X hand_b_from_hand_a X^-1 = (R, t),   t = R_X t_hand + (I - R) t_X,
//! so do its essential matrix E = [t]x R and F = C^-T E C^-1 (H&Z 9.6). The Sampson error
//! (H&Z 11.9) of the pairs' correspondences, in undistorted pixels, is then an objective in C,
//! distortion and X (11 unknowns) with no projective reconstruction in it. The epipolar
//! constraint holds for points on one plane as for any other, so a scene that one plane
//! dominates (a board, a table top), which leaves one projective frame for all views
//! ill-conditioned, leaves this objective determined, and a thin front end does too: every pair
//! counts on its own.
//!
//! The starts: for each focal guess (principal point at the image centre, no distortion), each
//! pair's essential matrix (OpenCV's five-point RANSAC, which a plane does not defeat, and
//! `recoverPose`) gives the camera's relative rotation; X's rotation matches the robot's rotation
//! axes to the cameras' (axis(R_cam) = R_X axis(R_hand), Kabsch over the pairs that rotate, those
//! whose angle disagrees with the robot's left out), and X's translation solves
//! s_ab d_ab = R_X t_hand + (I - R_cam) t_X (d_ab the pair's translation direction) in least
//! squares. From each start, rounds of Cauchy-weighted Levenberg-Marquardt (IRLS), the
//! distortion held at 0, then freed; the lowest robust cost among real cameras wins. The tracks
//! are then triangulated through the robot poses (cam_from_base_i = X hand_i_from_base) for the
//! metric fit to refine.

mod readings;
mod start;

use nalgebra::{DMatrix, DVector, Matrix3, Point2, Point3, Rotation3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::calibrate::triangulate_metric;
use crate::geometry::rigid::rigid;
use crate::geometry::rotation::skew;
use crate::geometry::{Camera, Distortion, Intrinsics, Rigid};
use crate::optim::{minimise, solve_dense, DenseNormal, Options as LmOptions, Problem};
use crate::tracks::Track;

pub use readings::{start_from_readings, Reading};
pub use start::motion_start;

/// The parameters: alpha_u, alpha_v, u0, v0, k1, k2, the rotation update of cam_from_hand (3,
/// rad, a left perturbation) and its translation (3, mm).
pub const PARAMS: usize = 12;
/// The distortion's parameters among them (held at 0 in the first rounds).
const DISTORTION_PARAMS: [usize; 2] = [4, 5];
/// Steps of the central differences, in each parameter's unit.
const STEPS: [f64; PARAMS] = [
    1e-3, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6, 1e-7, 1e-7, 1e-7, 1e-4, 1e-4, 1e-4,
];
/// IRLS rounds of each phase (distortion held, distortion free) at most, and the LM iterations
/// of each.
const ROUNDS: usize = 5;
const ROUND_ITERATIONS: usize = 10;
/// The starts refined: those whose focal guess the most pairs' rotation angles agree with.
const REFINED_STARTS: usize = 2;
/// A pair whose hand moved less than this (mm, and deg) shows no epipolar geometry.
const MIN_HAND_MOTION_MM: f64 = 1.0;
const MIN_HAND_MOTION_DEG: f64 = 1.0;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpipolarOptions {
    /// Start the metric fit from the pairs' epipolar geometry where eq. 6 refuses.
    pub enabled: bool,
    /// Focal length guesses, as multiples of the larger image side.
    pub focal_guesses: Vec<f64>,
    /// A pair counts with at least this many correspondences (observations of one track).
    pub min_pair_correspondences: usize,
    /// ... and at most this many (evenly subsampled beyond).
    pub max_pair_correspondences: usize,
    /// Each view keeps its pairs with this many partners at most, those sharing the most tracks.
    pub max_partners: usize,
    /// The Cauchy loss's scale, px: correspondences further off than a few times it weigh little.
    pub cauchy_scale_px: f64,
    /// Pairs whose robot rotation is below this (deg) do not vote for X's rotation.
    pub min_rotation_deg: f64,
    /// A start is accepted where its median Sampson error is within this (px): the
    /// threshold the matches were verified at (matching.ransac.threshold's default).
    pub max_median_sampson_px: f64,
}

impl Default for EpipolarOptions {
    fn default() -> Self {
        EpipolarOptions {
            enabled: true,
            focal_guesses: vec![0.5, 0.7, 1.0, 1.4, 2.0],
            min_pair_correspondences: 30,
            max_pair_correspondences: 200,
            max_partners: 10,
            cauchy_scale_px: 0.5,
            min_rotation_deg: 5.0,
            max_median_sampson_px: 1.5,
        }
    }
}

impl EpipolarOptions {
    pub fn validate(&self) -> Result<(), String> {
        if self.focal_guesses.is_empty() || self.focal_guesses.iter().any(|f| !(*f > 0.0)) {
            return Err("epipolar.focal_guesses must be positive and not empty".into());
        }
        if self.min_pair_correspondences < 8
            || self.max_pair_correspondences < self.min_pair_correspondences
        {
            return Err("epipolar.min_pair_correspondences must be at least 8 and at most epipolar.max_pair_correspondences".into());
        }
        if self.max_partners == 0
            || !(self.cauchy_scale_px > 0.0)
            || !(self.max_median_sampson_px > 0.0)
            || !(self.min_rotation_deg >= 0.0)
        {
            return Err("epipolar.max_partners, epipolar.cauchy_scale_px and epipolar.max_median_sampson_px must be positive, epipolar.min_rotation_deg not negative".into());
        }
        Ok(())
    }
}

/// Why the epipolar start found no camera.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EpipolarError {
    #[error(
        "only {pairs} image pairs share {min} track observations or more (at least 3 are needed)"
    )]
    TooFewPairs { pairs: usize, min: usize },
    #[error("no focal guess gives a real camera from the pairs' epipolar geometry (best: alpha_u {alpha_u:.1}, alpha_v {alpha_v:.1}, principal point ({u0:.1}, {v0:.1}) px)")]
    NoRealCamera {
        alpha_u: f64,
        alpha_v: f64,
        u0: f64,
        v0: f64,
    },
    #[error("no pair's essential matrix could be estimated at any focal guess")]
    NoStart,
}

/// The correspondences of one image pair (a < b): the observations of the tracks both see,
/// and the hand's motion between them.
#[derive(Debug, Clone)]
pub struct PairCorrespondences {
    pub a: usize,
    pub b: usize,
    pub xa: Vec<[f64; 2]>,
    pub xb: Vec<[f64; 2]>,
    pub hand_b_from_hand_a: Rigid,
}

/// The pairs the objective sums over, from the tracks (every track's observations, two by two):
/// those sharing at least `min_pair_correspondences` observations and whose hand moved, each
/// view keeping its `max_partners` pairs that share the most, their correspondences evenly
/// subsampled to `max_pair_correspondences`. `base_from_hand[i]` is image i's pose.
pub fn pairs_from_tracks(
    tracks: &[Track],
    base_from_hand: &[Rigid],
    o: &EpipolarOptions,
) -> Vec<PairCorrespondences> {
    let n = base_from_hand.len();
    let mut by_pair: std::collections::BTreeMap<(usize, usize), (Vec<[f64; 2]>, Vec<[f64; 2]>)> =
        Default::default();
    for t in tracks {
        for (k, p) in t.iter().enumerate() {
            for q in &t[k + 1..] {
                if p.image >= n || q.image >= n || p.image == q.image {
                    continue;
                }
                let (lo, hi) = if p.image < q.image { (p, q) } else { (q, p) };
                let e = by_pair.entry((lo.image, hi.image)).or_default();
                e.0.push(lo.x);
                e.1.push(hi.x);
            }
        }
    }
    let moved = |a: usize, b: usize| {
        let m = base_from_hand[b].inverse() * base_from_hand[a];
        m.translation.vector.norm() >= MIN_HAND_MOTION_MM
            || m.rotation.angle().to_degrees() >= MIN_HAND_MOTION_DEG
    };
    let mut candidates: Vec<((usize, usize), usize)> = by_pair
        .iter()
        .filter(|(&(a, b), (xa, _))| xa.len() >= o.min_pair_correspondences && moved(a, b))
        .map(|(&k, (xa, _))| (k, xa.len()))
        .collect();
    // Each view's partners, most shared first (ties by index: deterministic).
    candidates.sort_by(|x, y| y.1.cmp(&x.1).then(x.0.cmp(&y.0)));
    let mut partners = vec![0usize; n];
    let mut keep = Vec::new();
    for ((a, b), _) in candidates {
        if partners[a] < o.max_partners || partners[b] < o.max_partners {
            partners[a] += 1;
            partners[b] += 1;
            keep.push((a, b));
        }
    }
    keep.sort_unstable();
    keep.into_iter()
        .map(|(a, b)| {
            let (xa, xb) = &by_pair[&(a, b)];
            let stride = xa.len().div_ceil(o.max_pair_correspondences).max(1);
            PairCorrespondences {
                a,
                b,
                xa: xa.iter().step_by(stride).copied().collect(),
                xb: xb.iter().step_by(stride).copied().collect(),
                hand_b_from_hand_a: base_from_hand[b].inverse() * base_from_hand[a],
            }
        })
        .collect()
}

/// A camera and hand-eye transform of the objective.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpipolarModel {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    pub cam_from_hand: Rigid,
}

impl EpipolarModel {
    /// The model moved by the parameter update `g` ([`PARAMS`]).
    fn updated(&self, g: &[f64]) -> EpipolarModel {
        let i = &self.intrinsics;
        let r = Rotation3::from_scaled_axis(Vector3::new(g[6], g[7], g[8]))
            * self.cam_from_hand.rotation.to_rotation_matrix();
        EpipolarModel {
            intrinsics: Intrinsics {
                alpha_u: i.alpha_u + g[0],
                alpha_v: i.alpha_v + g[1],
                skew: 0.0,
                u0: i.u0 + g[2],
                v0: i.v0 + g[3],
            },
            distortion: Distortion {
                k1: self.distortion.k1 + g[4],
                k2: self.distortion.k2 + g[5],
                ..Distortion::default()
            },
            cam_from_hand: rigid(
                r,
                self.cam_from_hand.translation.vector + Vector3::new(g[9], g[10], g[11]),
            ),
        }
    }

    fn camera(&self) -> Camera {
        Camera::lens(self.intrinsics, self.distortion)
    }
}

/// A pair's correspondences in undistorted pixels, x~ = C undistort(C^-1 x) (`None` where a
/// pixel cannot be undistorted). They depend on the camera alone, not on X: the Jacobian's
/// columns of X's parameters reuse them.
type Undistorted = Vec<Option<(Vector3<f64>, Vector3<f64>)>>;

fn undistort_pair(model: &EpipolarModel, pair: &PairCorrespondences) -> Undistorted {
    let c = model.intrinsics.matrix();
    let cam = model.camera();
    let undistorted = |p: &[f64; 2]| -> Option<Vector3<f64>> {
        let n = cam.unproject(Point2::new(p[0], p[1]))?;
        Some(c * Vector3::new(n.x, n.y, 1.0))
    };
    pair.xa
        .iter()
        .zip(&pair.xb)
        .map(|(pa, pb)| Some((undistorted(pa)?, undistorted(pb)?)))
        .collect()
}

/// What a correspondence that cannot be undistorted, or whose epipolar geometry vanishes,
/// counts as (px): far off, not 0, so that a lens or camera which maps pixels nowhere
/// (undistortion that does not converge, a degenerate F) cannot explain the matches by
/// dropping them.
const UNEXPLAINED_PX: f64 = 100.0;

/// The signed Sampson errors (px) of a pair's undistorted correspondences `und` under
/// `model`, appended to `out` ([`UNEXPLAINED_PX`] where a pixel could not be undistorted or
/// the pair's epipolar geometry vanishes).
fn pair_residuals(
    model: &EpipolarModel,
    pair: &PairCorrespondences,
    und: &Undistorted,
    out: &mut Vec<f64>,
) {
    let x = model.cam_from_hand;
    let cam_b_from_cam_a = x * pair.hand_b_from_hand_a * x.inverse();
    let r = cam_b_from_cam_a.rotation.to_rotation_matrix().into_inner();
    let t = cam_b_from_cam_a.translation.vector;
    let Some(c_inv) = model.intrinsics.matrix().try_inverse() else {
        out.extend(std::iter::repeat_n(UNEXPLAINED_PX, und.len()));
        return;
    };
    let f: Matrix3<f64> = c_inv.transpose() * skew(&t) * r * c_inv;
    for u in und {
        let e = match u {
            Some((ua, ub)) => {
                let fa = f * ua;
                let fb = f.transpose() * ub;
                let d = fa.x * fa.x + fa.y * fa.y + fb.x * fb.x + fb.y * fb.y;
                if d > 0.0 {
                    ub.dot(&fa) / d.sqrt()
                } else {
                    UNEXPLAINED_PX
                }
            }
            None => UNEXPLAINED_PX,
        };
        out.push(e);
    }
}

/// Every pair's undistorted correspondences under `model`'s camera.
fn undistort_all(model: &EpipolarModel, pairs: &[PairCorrespondences]) -> Vec<Undistorted> {
    pairs.par_iter().map(|p| undistort_pair(model, p)).collect()
}

/// Every pair's Sampson errors from their undistorted correspondences, pair after pair (in
/// parallel, in order).
fn residuals_with(
    model: &EpipolarModel,
    pairs: &[PairCorrespondences],
    und: &[Undistorted],
) -> Vec<f64> {
    pairs
        .par_iter()
        .zip(und)
        .map(|(p, u)| {
            let mut v = Vec::with_capacity(u.len());
            pair_residuals(model, p, u, &mut v);
            v
        })
        .flatten()
        .collect()
}

/// Every pair's Sampson errors, px.
pub fn residuals(model: &EpipolarModel, pairs: &[PairCorrespondences]) -> Vec<f64> {
    residuals_with(model, pairs, &undistort_all(model, pairs))
}

/// The weighted least-squares problem of one IRLS round: the Sampson errors times fixed
/// weights, over the parameters `free`.
struct EpipolarProblem<'a> {
    pairs: &'a [PairCorrespondences],
    sqrt_weights: &'a [f64],
    free: &'a [usize],
}

impl EpipolarProblem<'_> {
    /// The weighted residuals, from the undistorted correspondences `und` where given (valid
    /// for `model`'s camera), else undistorted anew.
    fn weighted(&self, model: &EpipolarModel, und: Option<&[Undistorted]>) -> Vec<f64> {
        let r = match und {
            Some(u) => residuals_with(model, self.pairs, u),
            None => residuals(model, self.pairs),
        };
        r.into_iter()
            .zip(self.sqrt_weights)
            .map(|(r, w)| r * w)
            .collect()
    }
}

/// The first of X's parameters: from it on, a perturbation leaves the camera, and so the
/// undistorted correspondences, as they are.
const HAND_EYE_FIRST: usize = 6;

impl Problem for EpipolarProblem<'_> {
    type State = EpipolarModel;
    type Normal = DenseNormal;
    type Step = DVector<f64>;

    fn cost(&self, state: &EpipolarModel) -> f64 {
        self.weighted(state, None).iter().map(|r| r * r).sum()
    }

    /// The Jacobian by central differences (12 parameters); X's columns reuse the state's
    /// undistorted correspondences.
    fn linearise(&self, state: &EpipolarModel) -> DenseNormal {
        let und = undistort_all(state, self.pairs);
        let r0 = DVector::from_vec(self.weighted(state, Some(&und)));
        let mut j = DMatrix::<f64>::zeros(r0.len(), self.free.len());
        for (col, &k) in self.free.iter().enumerate() {
            let same_camera = (k >= HAND_EYE_FIRST).then_some(und.as_slice());
            let mut g = [0.0; PARAMS];
            g[k] = STEPS[k];
            let plus = self.weighted(&state.updated(&g), same_camera);
            g[k] = -STEPS[k];
            let minus = self.weighted(&state.updated(&g), same_camera);
            for (row, (p, m)) in plus.iter().zip(&minus).enumerate() {
                j[(row, col)] = (p - m) / (2.0 * STEPS[k]);
            }
        }
        DenseNormal::from_jacobian(&j, &r0)
    }

    fn solve(&self, normal: &DenseNormal, lambda: f64) -> Option<DVector<f64>> {
        solve_dense(normal, lambda)
    }

    fn apply(&self, state: &EpipolarModel, step: &DVector<f64>) -> EpipolarModel {
        let mut g = [0.0; PARAMS];
        for (a, &k) in self.free.iter().enumerate() {
            g[k] = step[a];
        }
        state.updated(&g)
    }
}

/// The Cauchy weights' square roots, 1 / sqrt(1 + r^2 / s^2), of the current residuals.
fn cauchy_sqrt_weights(r: &[f64], scale: f64) -> Vec<f64> {
    r.iter()
        .map(|e| 1.0 / (1.0 + (e / scale).powi(2)).sqrt())
        .collect()
}

/// The robust cost sum_i s^2 log(1 + r_i^2 / s^2) of the residuals.
pub fn cauchy_cost(r: &[f64], scale: f64) -> f64 {
    let s2 = scale * scale;
    r.iter().map(|e| s2 * (1.0 + e * e / s2).ln()).sum()
}

/// Rounds of Cauchy-weighted fits from `model` over the parameters `free`.
fn irls(
    model: EpipolarModel,
    pairs: &[PairCorrespondences],
    free: &[usize],
    scale: f64,
    (rounds, iterations): (usize, usize),
) -> EpipolarModel {
    let mut model = model;
    for _ in 0..rounds {
        // The scale follows the fit down from the start's median error to `scale`: a start
        // some way off is not held to the few correspondences it already explains.
        let r = residuals(&model, pairs);
        let w = cauchy_sqrt_weights(&r, median_abs(&r).max(scale));
        let problem = EpipolarProblem {
            pairs,
            sqrt_weights: &w,
            free,
        };
        let (m, report, _) = minimise(
            &problem,
            model,
            &LmOptions::new(iterations, 1e-6),
            &mut |_| {},
        );
        model = m;
        if report.accepted == 0 {
            break;
        }
    }
    model
}

/// The fit from a start: the distortion held at 0, then freed.
pub fn refine(model: EpipolarModel, pairs: &[PairCorrespondences], scale: f64) -> EpipolarModel {
    let held: Vec<usize> = (0..PARAMS)
        .filter(|k| !DISTORTION_PARAMS.contains(k))
        .collect();
    let all: Vec<usize> = (0..PARAMS).collect();
    let model = irls(model, pairs, &held, scale, (ROUNDS, ROUND_ITERATIONS));
    irls(model, pairs, &all, scale, (ROUNDS, ROUND_ITERATIONS))
}

/// What the epipolar start found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpipolarStart {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    #[serde(with = "crate::geometry::rigid::serde_rigid")]
    pub cam_from_hand: Rigid,
    /// The image pairs and correspondences the objective summed over.
    pub pairs: usize,
    pub correspondences: usize,
    /// The Sampson errors at the solution: median and the share within 1 px.
    pub median_px: f64,
    pub within_1px: f64,
    /// Each focal guess's result: (guess as a multiple of the larger side, alpha_u, robust
    /// cost, real camera).
    pub starts: Vec<(f64, f64, f64, bool)>,
}

/// Whether `m` is a real camera's for images of `width` x `height`: the upgrade's bounds on
/// C, and a lens that maps the image one to one (see [`lens_is_one_to_one`]).
fn real(m: &EpipolarModel, width: u32, height: u32) -> bool {
    crate::upgrade::plausible(&m.intrinsics.matrix(), width, height)
        && lens_is_one_to_one(&m.intrinsics, &m.distortion, width, height)
}

/// Samples of the radius from the centre to the image's farthest corner.
const LENS_SAMPLES: usize = 200;

/// Whether the radial distortion r_d = r (1 + k1 r^2 + k2 r^4) grows with r out to the
/// image's farthest corner (normalised radius): a real lens maps every radius to one image
/// radius; where r_d turns back, two rays meet one pixel, which no lens does (a fit gone into
/// the polynomial's fold).
pub fn lens_is_one_to_one(c: &Intrinsics, d: &Distortion, width: u32, height: u32) -> bool {
    let corner = [
        (0.0, 0.0),
        (width as f64, 0.0),
        (0.0, height as f64),
        (width as f64, height as f64),
    ]
    .iter()
    .map(|(u, v)| ((u - c.u0) / c.alpha_u).hypot((v - c.v0) / c.alpha_v))
    .fold(0.0, f64::max);
    let rd = |r: f64| r * (1.0 + d.k1 * r * r + d.k2 * r.powi(4));
    (1..=LENS_SAMPLES).all(|k| {
        let r = corner * k as f64 / LENS_SAMPLES as f64;
        let before = corner * (k - 1) as f64 / LENS_SAMPLES as f64;
        rd(r) > rd(before)
    })
}

/// Median of the absolute values.
fn median_abs(r: &[f64]) -> f64 {
    let mut a: Vec<f64> = r.iter().map(|e| e.abs()).collect();
    a.sort_by(f64::total_cmp);
    a.get(a.len() / 2).copied().unwrap_or(f64::INFINITY)
}

/// The camera and hand-eye from the pairs' epipolar geometry (module docs), for images of
/// `width` x `height`.
pub fn estimate(
    pairs: &[PairCorrespondences],
    width: u32,
    height: u32,
    o: &EpipolarOptions,
) -> Result<EpipolarStart, EpipolarError> {
    if pairs.len() < 3 {
        return Err(EpipolarError::TooFewPairs {
            pairs: pairs.len(),
            min: o.min_pair_correspondences,
        });
    }
    let side = width.max(height) as f64;
    // Each focal guess's start, ranked by how many pairs' rotation angles agree with the
    // robot's at it: the best ones are refined.
    let mut quick: Vec<(usize, EpipolarModel, f64)> = o
        .focal_guesses
        .iter()
        .filter_map(|&guess| {
            let (start, agreeing) = motion_start(pairs, guess * side, width, height, o)?;
            tracing::debug!(target: "armcal::epipolar", guess, agreeing, "start");
            Some((agreeing, start, guess))
        })
        .collect();
    quick.sort_by(|a, b| b.0.cmp(&a.0).then(a.2.total_cmp(&b.2)));
    let mut best: Option<(f64, EpipolarModel, bool)> = None;
    let mut starts = Vec::new();
    for (k, &(_, start, guess)) in quick.iter().enumerate() {
        let model = if k < REFINED_STARTS {
            refine(start, pairs, o.cauchy_scale_px)
        } else {
            start
        };
        let cost = cauchy_cost(&residuals(&model, pairs), o.cauchy_scale_px);
        let is_real = real(&model, width, height) && cost.is_finite();
        starts.push((guess, model.intrinsics.alpha_u, cost, is_real));
        let better = match &best {
            None => true,
            Some((c, _, r)) => (is_real && !r) || (is_real == *r && cost < *c),
        };
        if better {
            best = Some((cost, model, is_real));
        }
    }
    let Some((_, model, is_real)) = best else {
        return Err(EpipolarError::NoStart);
    };
    if !is_real {
        let c = model.intrinsics;
        return Err(EpipolarError::NoRealCamera {
            alpha_u: c.alpha_u,
            alpha_v: c.alpha_v,
            u0: c.u0,
            v0: c.v0,
        });
    }
    let r = residuals(&model, pairs);
    Ok(EpipolarStart {
        intrinsics: model.intrinsics,
        distortion: model.distortion,
        cam_from_hand: model.cam_from_hand,
        pairs: pairs.len(),
        correspondences: r.len(),
        median_px: median_abs(&r),
        within_1px: r.iter().filter(|e| e.abs() <= 1.0).count() as f64 / r.len().max(1) as f64,
        starts,
    })
}

/// The smallest angle between two rays of a triangulated track, deg, for it to be kept.
pub const MIN_TRIANGULATION_DEG: f64 = 1.0;

/// Every track of two or more observations triangulated through the robot poses,
/// cam_from_base_i = X hand_i_from_base, where its rays meet at [`MIN_TRIANGULATION_DEG`] or
/// more and it lies in front of every camera that sees it: (track id, point in the base
/// frame, mm).
pub fn triangulate_tracks(
    start: &EpipolarStart,
    tracks: &[Track],
    base_from_hand: &[Rigid],
) -> Vec<(usize, Point3<f64>)> {
    let cam = Camera::lens(start.intrinsics, start.distortion);
    let cam_from_base = cams_from_base(start, base_from_hand);
    let points: Vec<Option<(usize, Point3<f64>)>> = tracks
        .par_iter()
        .enumerate()
        .map(|(t, track)| {
            let views: Vec<(Rigid, [f64; 2])> = track
                .iter()
                .filter(|o| o.image < cam_from_base.len())
                .map(|o| (cam_from_base[o.image], o.x))
                .collect();
            if views.len() < 2 {
                return None;
            }
            let q = triangulate_metric(&cam, &views)?;
            let angle = widest_angle_deg(&views, &q);
            let in_front = views.iter().all(|(p, _)| (p * q).z > 0.0);
            (in_front && angle >= MIN_TRIANGULATION_DEG).then_some((t, q))
        })
        .collect();
    points.into_iter().flatten().collect()
}

/// Each image's camera through its robot pose: cam_from_base_i = X hand_i_from_base.
fn cams_from_base(start: &EpipolarStart, base_from_hand: &[Rigid]) -> Vec<Rigid> {
    base_from_hand
        .iter()
        .map(|b| start.cam_from_hand * b.inverse())
        .collect()
}

/// The triangulated scene and how it reprojects through the robot poses: what the upgrade
/// stage writes for the metric fit to start from.
pub struct EpipolarScene {
    /// track, x, y, z per point (mm, base frame).
    pub rows: Vec<f64>,
    pub rms_px: f64,
    pub median_px: f64,
}

/// [`triangulate_tracks`], with the reprojection errors of the points' observations through
/// C, the distortion and X hand_i_from_base.
pub fn scene(start: &EpipolarStart, tracks: &[Track], base_from_hand: &[Rigid]) -> EpipolarScene {
    let cam = Camera::lens(start.intrinsics, start.distortion);
    let points = triangulate_tracks(start, tracks, base_from_hand);
    let cam_from_base = cams_from_base(start, base_from_hand);
    let mut rows = Vec::with_capacity(4 * points.len());
    let mut errors = Vec::new();
    for (t, q) in &points {
        rows.extend_from_slice(&[*t as f64, q.x, q.y, q.z]);
        for o in tracks[*t].iter().filter(|o| o.image < cam_from_base.len()) {
            if let Some(p) = cam.project(&(cam_from_base[o.image] * q)) {
                errors.push((p.x - o.x[0]).hypot(p.y - o.x[1]));
            }
        }
    }
    let rms_px = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len().max(1) as f64).sqrt();
    EpipolarScene {
        rows,
        rms_px,
        median_px: median_abs(&errors),
    }
}

/// The widest angle between two of a point's rays from the cameras `views` (cam_from_base),
/// deg.
fn widest_angle_deg(views: &[(Rigid, [f64; 2])], q: &Point3<f64>) -> f64 {
    let rays: Vec<Vector3<f64>> = views
        .iter()
        .map(|(cam_from_base, _)| {
            (q - Point3::from(cam_from_base.inverse().translation.vector)).normalize()
        })
        .collect();
    let mut widest: f64 = 0.0;
    for (k, a) in rays.iter().enumerate() {
        for b in &rays[k + 1..] {
            widest = widest.max(a.dot(b).clamp(-1.0, 1.0).acos());
        }
    }
    widest.to_degrees()
}

#[cfg(test)]
mod tests;

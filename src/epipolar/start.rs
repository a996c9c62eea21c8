//! A start of the epipolar objective for one focal guess (principal point at the image centre,
//! no distortion).
//!
//! Each pair gives candidate camera rotations: the essential matrix's (OpenCV's five-point
//! RANSAC and `recoverPose`) and the homography's (its decomposition, Malis & Vargas). A scene
//! that one plane dominates makes the essential matrix ambiguous (the plane's twin solution,
//! H&Z 13.2 and Longuet-Higgins 1986) and only the homography's candidates hold the true
//! rotation then, so every pair keeps all of them. The hand-eye rotation R_X is then found by
//! RANSAC over the pairs: two pairs' rotation axes fix a hypothesis (axis(R_cam) = R_X
//! axis(R_hand)), and a pair supports it where one of its candidates is within a tolerance of
//! R_X R_hand R_X^T. The supported candidates refine R_X (Kabsch over their axes). With each
//! pair's camera rotation known, its translation direction d is the null vector of the rows
//! (R a x b)^T of its normalised correspondences (b^T [d]x R a = 0, H&Z 9.6), signed so that
//! the points lie in front of both cameras; X's translation solves
//! s d = R_X t_hand + (I - R_cam) t_X in least squares.

use nalgebra::{DMatrix, Matrix3, Rotation3, Vector3, SVD};
use opencv::core::{Mat, Point2d, Vector};
use opencv::prelude::*;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use super::{EpipolarModel, EpipolarOptions, PairCorrespondences};
use crate::geometry::rigid::rigid;
use crate::geometry::{Distortion, Intrinsics};

/// RANSAC of the essential matrix and the homography: confidence, inlier threshold (px),
/// trials at most.
const TWO_VIEW_CONFIDENCE: f64 = 0.999;
const TWO_VIEW_THRESHOLD_PX: f64 = 1.0;
const TWO_VIEW_MAX_TRIALS: i32 = 1000;
/// A candidate rotation supports R_X where it is within this share of the robot's rotation
/// angle of R_X R_hand R_X^T (or `MIN_SUPPORT_DEG`, whichever is larger): a focal guess some
/// way off bends the cameras' rotations in proportion to their angle.
const SUPPORT_SHARE: f64 = 0.1;
const MIN_SUPPORT_DEG: f64 = 2.0;
/// Hypotheses of R_X drawn (two pairs each) at most; the seed makes the draw reproducible.
const HYPOTHESES: usize = 1000;
const SEED: u64 = 0x5eed_e919;
/// Two pairs fix a hypothesis where their robot rotation axes are at least this far apart
/// (deg).
const MIN_AXIS_SEPARATION_DEG: f64 = 10.0;
/// Pairs that support R_X at least, for a start: two axes fix it, more confirm it.
const MIN_SUPPORT: usize = 3;

/// One pair's candidate camera rotations (cam_b_from_cam_a) at a focal guess.
pub(super) struct PairCandidates {
    pub rotations: Vec<Rotation3<f64>>,
}

fn points(x: &[[f64; 2]]) -> Vector<Point2d> {
    x.iter().map(|p| Point2d::new(p[0], p[1])).collect()
}

fn matrix3(m: &Mat) -> Option<Matrix3<f64>> {
    let mut out = Matrix3::zeros();
    for r in 0..3 {
        for c in 0..3 {
            out[(r, c)] = *m.at_2d::<f64>(r as i32, c as i32).ok()?;
        }
    }
    Some(out)
}

/// The rotation of the essential matrix at focal `f`, principal point `pp`, where enough
/// correspondences lie in front of both cameras.
fn essential_rotation(
    pa: &Vector<Point2d>,
    pb: &Vector<Point2d>,
    f: f64,
    pp: Point2d,
) -> Option<Rotation3<f64>> {
    let mut mask = Mat::default();
    let e = opencv::calib3d::find_essential_mat_1(
        pa,
        pb,
        f,
        pp,
        opencv::calib3d::RANSAC,
        TWO_VIEW_CONFIDENCE,
        TWO_VIEW_THRESHOLD_PX,
        TWO_VIEW_MAX_TRIALS,
        &mut mask,
    )
    .ok()?;
    if e.rows() < 3 || e.cols() != 3 {
        return None;
    }
    let e = Mat::roi(&e, opencv::core::Rect::new(0, 0, 3, 3))
        .ok()?
        .try_clone()
        .ok()?;
    let (mut r, mut t) = (Mat::default(), Mat::default());
    let inliers =
        opencv::calib3d::recover_pose(&e, pa, pb, &mut r, &mut t, f, pp, &mut mask).ok()?;
    let enough = usize::try_from(inliers).ok()? >= pa.len() / 4 && inliers >= 8;
    let m = matrix3(&r)?;
    enough.then(|| Rotation3::from_matrix_unchecked(m))
}

/// The rotations of the homography's decomposition at `k` (each appears with both signs of
/// the translation: kept once).
fn homography_rotations(
    pa: &Vector<Point2d>,
    pb: &Vector<Point2d>,
    k: &Mat,
) -> Vec<Rotation3<f64>> {
    let mut mask = Mat::default();
    let Ok(h) = opencv::calib3d::find_homography(
        pa,
        pb,
        &mut mask,
        opencv::calib3d::RANSAC,
        TWO_VIEW_THRESHOLD_PX,
    ) else {
        return Vec::new();
    };
    if h.rows() != 3 || h.cols() != 3 {
        return Vec::new();
    }
    let (mut rs, mut ts, mut ns) = (
        Vector::<Mat>::new(),
        Vector::<Mat>::new(),
        Vector::<Mat>::new(),
    );
    if opencv::calib3d::decompose_homography_mat(&h, k, &mut rs, &mut ts, &mut ns).is_err() {
        return Vec::new();
    }
    let mut out: Vec<Rotation3<f64>> = Vec::new();
    for r in rs.iter() {
        let Some(m) = matrix3(&r) else { continue };
        let r = Rotation3::from_matrix_unchecked(m);
        if out.iter().all(|q| q.angle_to(&r) > 1e-6) {
            out.push(r);
        }
    }
    out
}

/// The pair's candidate rotations at focal length `f` and principal point `pp`.
pub(super) fn pair_candidates(pair: &PairCorrespondences, f: f64, pp: Point2d) -> PairCandidates {
    crate::util::opencv::serial();
    let (pa, pb) = (points(&pair.xa), points(&pair.xb));
    let mut rotations = Vec::new();
    if let Some(r) = essential_rotation(&pa, &pb, f, pp) {
        rotations.push(r);
    }
    let k = Mat::from_slice_2d(&[[f, 0.0, pp.x], [0.0, f, pp.y], [0.0, 0.0, 1.0]]);
    if let Ok(k) = k {
        for r in homography_rotations(&pa, &pb, &k) {
            if rotations.iter().all(|q| q.angle_to(&r) > 1e-6) {
                rotations.push(r);
            }
        }
    }
    PairCandidates { rotations }
}

/// The tolerance (rad) within which a candidate supports R_X, for a robot rotation of `angle`
/// rad.
fn tolerance(angle: f64) -> f64 {
    (SUPPORT_SHARE * angle).max(MIN_SUPPORT_DEG.to_radians())
}

/// The candidate of each pair that supports `r_x` (closest to R_X R_hand R_X^T, within the
/// tolerance): index per pair.
fn supporters(
    pairs: &[PairCorrespondences],
    candidates: &[PairCandidates],
    r_x: &Rotation3<f64>,
    usable: &[bool],
) -> Vec<Option<usize>> {
    pairs
        .iter()
        .zip(candidates)
        .zip(usable)
        .map(|((p, c), &ok)| {
            if !ok {
                return None;
            }
            let hand = p.hand_b_from_hand_a.rotation.to_rotation_matrix();
            let predicted = r_x * hand * r_x.inverse();
            let tol = tolerance(hand.angle());
            c.rotations
                .iter()
                .enumerate()
                .map(|(k, r)| (k, r.angle_to(&predicted)))
                .filter(|(_, e)| *e <= tol)
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(k, _)| k)
        })
        .collect()
}

/// Kabsch: the rotation taking the `from` axes to the `to` axes, each with its weight.
fn kabsch(axes: &[(Vector3<f64>, Vector3<f64>, f64)]) -> Option<Rotation3<f64>> {
    let mut h = Matrix3::zeros();
    for (from, to, w) in axes {
        h += *w * from * to.transpose();
    }
    // H = sum from to^T = U S V^T; R = V diag(1, 1, det(V U^T)) U^T maps from to to.
    let svd = SVD::new(h, true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    Some(Rotation3::from_matrix_unchecked(r))
}

/// The axis pair (robot's, camera's) and weight of a pair's candidate: weighed by the sine of
/// the angle, so that a small rotation's poorly defined axis counts little.
fn axis_pair(
    p: &PairCorrespondences,
    r_cam: &Rotation3<f64>,
) -> Option<(Vector3<f64>, Vector3<f64>, f64)> {
    let hand = p.hand_b_from_hand_a.rotation;
    let (a_hand, a_cam) = (hand.axis()?, r_cam.axis()?);
    Some((
        a_hand.into_inner(),
        a_cam.into_inner(),
        hand.angle().sin().abs(),
    ))
}

/// R_X by RANSAC over the pairs (module docs), with the candidate each pair's support chose;
/// `None` where fewer than [`MIN_SUPPORT`] pairs agree on one.
fn hand_eye_rotation(
    pairs: &[PairCorrespondences],
    candidates: &[PairCandidates],
    o: &EpipolarOptions,
) -> Option<(Rotation3<f64>, Vec<Option<usize>>)> {
    let usable: Vec<bool> = pairs
        .iter()
        .map(|p| p.hand_b_from_hand_a.rotation.angle().to_degrees() >= o.min_rotation_deg)
        .collect();
    let rotating: Vec<usize> = (0..pairs.len())
        .filter(|&i| usable[i] && !candidates[i].rotations.is_empty())
        .collect();
    if rotating.len() < 2 {
        return None;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(SEED);
    let mut best: Option<(usize, Rotation3<f64>)> = None;
    for _ in 0..HYPOTHESES {
        let (i, j) = (
            rotating[rng.gen_range(0..rotating.len())],
            rotating[rng.gen_range(0..rotating.len())],
        );
        let (Some(ai), Some(aj)) = (
            pairs[i].hand_b_from_hand_a.rotation.axis(),
            pairs[j].hand_b_from_hand_a.rotation.axis(),
        ) else {
            continue;
        };
        let separation = ai.dot(&aj).abs().clamp(0.0, 1.0).acos().to_degrees();
        if i == j || separation < MIN_AXIS_SEPARATION_DEG {
            continue;
        }
        let ci = &candidates[i].rotations[rng.gen_range(0..candidates[i].rotations.len())];
        let cj = &candidates[j].rotations[rng.gen_range(0..candidates[j].rotations.len())];
        let (Some(x), Some(y)) = (axis_pair(&pairs[i], ci), axis_pair(&pairs[j], cj)) else {
            continue;
        };
        let Some(r_x) = kabsch(&[x, y]) else { continue };
        let support = supporters(pairs, candidates, &r_x, &usable)
            .iter()
            .flatten()
            .count();
        if best.as_ref().is_none_or(|(s, _)| support > *s) {
            best = Some((support, r_x));
        }
    }
    let (_, mut r_x) = best?;
    // Refined on its supporters, twice (the support may grow as R_X sharpens).
    let mut chosen = supporters(pairs, candidates, &r_x, &usable);
    for _ in 0..2 {
        let axes: Vec<_> = chosen
            .iter()
            .enumerate()
            .filter_map(|(i, c)| axis_pair(&pairs[i], &candidates[i].rotations[(*c)?]))
            .collect();
        r_x = kabsch(&axes)?;
        chosen = supporters(pairs, candidates, &r_x, &usable);
    }
    (chosen.iter().flatten().count() >= MIN_SUPPORT).then_some((r_x, chosen))
}

/// The translation direction of a pair whose camera rotation `r` is known, from its
/// normalised correspondences (module docs), signed so that most points lie in front.
fn translation_direction(
    pair: &PairCorrespondences,
    r: &Matrix3<f64>,
    norm: impl Fn(&[f64; 2]) -> Vector3<f64>,
) -> Option<Vector3<f64>> {
    let rows: Vec<(Vector3<f64>, Vector3<f64>)> = pair
        .xa
        .iter()
        .zip(&pair.xb)
        .map(|(a, b)| (r * norm(a), norm(b)))
        .collect();
    let a = DMatrix::from_fn(rows.len(), 3, |i, k| rows[i].0.cross(&rows[i].1)[k]);
    let svd = (a.transpose() * &a).svd(false, true);
    let v_t = svd.v_t?;
    let m = svd.singular_values.imin();
    let d = Vector3::new(v_t[(m, 0)], v_t[(m, 1)], v_t[(m, 2)]);
    // b ~ depth_b; depth_b b = depth_a R a + d: depths from the two rays' closest points.
    let in_front = rows
        .iter()
        .filter(|(ra, b)| {
            // Solve depth_a R a - depth_b b = -d in least squares.
            let m = nalgebra::Matrix3x2::from_columns(&[*ra, -*b]);
            let Some(inv) = (m.transpose() * m).try_inverse() else {
                return false;
            };
            let s = inv * m.transpose() * (-d);
            s.x > 0.0 && s.y > 0.0
        })
        .count();
    let d = if 2 * in_front >= rows.len() { d } else { -d };
    (d.norm() > 0.0).then(|| d.normalize())
}

/// X's translation t_X from the pairs' translation directions d: the predicted translation
/// R_X t_hand + (I - R) t_X is parallel to d, so its part orthogonal to d,
/// P_d ((I - R) t_X + R_X t_hand) with P_d = I - d d^T, vanishes: linear least squares in t_X.
fn hand_eye_translation(
    pairs: &[PairCorrespondences],
    directions: &[Option<Vector3<f64>>],
    r_x: &Rotation3<f64>,
) -> Option<Vector3<f64>> {
    let (mut a, mut b) = (Matrix3::zeros(), Vector3::zeros());
    for (p, d) in pairs.iter().zip(directions) {
        let Some(d) = d else { continue };
        let r = r_x * p.hand_b_from_hand_a.rotation.to_rotation_matrix() * r_x.inverse();
        let p_d = Matrix3::identity() - d * d.transpose();
        let m_rows = p_d * (Matrix3::identity() - r.into_inner());
        let rhs = -(p_d * (r_x * p.hand_b_from_hand_a.translation.vector));
        a += m_rows.transpose() * m_rows;
        b += m_rows.transpose() * rhs;
    }
    // A ridge of a millionth of the trace keeps pure translations (no rotation: t_X free)
    // solvable, at t_X = 0.
    let ridge = 1e-6 * a.trace().max(f64::MIN_POSITIVE);
    (a + Matrix3::identity() * ridge)
        .try_inverse()
        .map(|inv| inv * b)
}

/// The start for focal length `f` px (module docs) and how many pairs support its hand-eye
/// rotation (at a wrong focal length the cameras' rotations agree with the robot's less);
/// `None` where fewer than [`MIN_SUPPORT`] do.
pub fn motion_start(
    pairs: &[PairCorrespondences],
    f: f64,
    width: u32,
    height: u32,
    o: &EpipolarOptions,
) -> Option<(EpipolarModel, usize)> {
    let (u0, v0) = ((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0);
    let pp = Point2d::new(u0, v0);
    let candidates: Vec<PairCandidates> = pairs
        .par_iter()
        .map(|p| pair_candidates(p, f, pp))
        .collect();
    let (r_x, _) = hand_eye_rotation(pairs, &candidates, o)?;
    let norm = |x: &[f64; 2]| Vector3::new((x[0] - u0) / f, (x[1] - v0) / f, 1.0);
    // Every moving pair's direction, its camera rotation predicted by R_X and the robot.
    let directions: Vec<Option<Vector3<f64>>> = pairs
        .par_iter()
        .map(|p| {
            let r = r_x * p.hand_b_from_hand_a.rotation.to_rotation_matrix() * r_x.inverse();
            translation_direction(p, r.matrix(), norm)
        })
        .collect();
    let t_x = hand_eye_translation(pairs, &directions, &r_x)?;
    let usable: Vec<bool> = vec![true; pairs.len()];
    let support = supporters(pairs, &candidates, &r_x, &usable)
        .iter()
        .flatten()
        .count();
    let model = EpipolarModel {
        intrinsics: Intrinsics {
            alpha_u: f,
            alpha_v: f,
            skew: 0.0,
            u0,
            v0,
        },
        distortion: Distortion::default(),
        cam_from_hand: rigid(r_x, t_x),
    };
    Some((model, support))
}

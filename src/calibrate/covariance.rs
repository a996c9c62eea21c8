//! The covariance of the global parameters. The points are eliminated by the Schur complement,
//! leaving S, the reduced normal matrix of the globals (and pose corrections). The covariance is
//! clustered by track (the sandwich S^-1 B S^-1 with B = sum_j g_j g_j^T over the tracks'
//! gradients, [`track_clustered_covariance`]): a track's observations are aligned to one
//! reference patch and share part of their errors, which sigma^2 S^-1 (the option's off
//! state) counts as independent. Where the tracks are weighed, the bread is the weighed
//! objective's Hessian ([`robust_bread`]). The hand-eye translation's own standard deviations
//! (hand_from_cam's) are propagated from the 6x6 hand-eye block.

use crate::geometry::Rigid;
use nalgebra::{DMatrix, DVector, SMatrix};
use rayon::prelude::*;

use super::model::{priors, MetricModel, MetricObs, GLOBALS};
use super::noise::NoiseEstimate;
use super::problem::{linearise, observations_by_point, FinalFit, Lin, REDUCE_CHUNKS};
use super::weights::{track_dof, TRACK_T_DOF};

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
pub(super) fn robust_bread(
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
pub(super) fn track_clustered_covariance(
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

/// The inverse of a reduced normal matrix (symmetric, positive definite under the pose
/// prior) by its Cholesky factor, a third of LU's work; LU where the factor does not exist.
pub(super) fn spd_inverse(m: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    crate::optim::cholesky::inverse(m.clone()).or_else(|| m.clone().try_inverse())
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

/// The standard deviations of the globals (0 where held) and the hand-eye block of their
/// covariance (where all six of it are free): clustered by track
/// ([`track_clustered_covariance`], its bread the robust objective's Hessian where the tracks
/// are weighed, [`robust_bread`], inverted by its Cholesky factor, which fails where it is not
/// definite: the plain normal matrix then), or the inverse of the reduced normal matrix
/// scaled by the reduced chi-square `scale2`. `w`: the image residuals' weight.
pub(super) fn parameter_covariance(
    fit: &FinalFit,
    model: &MetricModel,
    noise: &NoiseEstimate,
    w: f64,
    scale2: f64,
) -> (Vec<f64>, Option<Vec<Vec<f64>>>) {
    let (obs, hand_from_base, free) = (fit.obs, fit.hand_from_base, fit.free);
    let o = &noise.options;
    let prior = priors(o);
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
    (std_dev, hand_eye_covariance)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::testing::*;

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
}

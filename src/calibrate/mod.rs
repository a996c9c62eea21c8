//! The metric bundle adjustment (beyond the paper, as the best tools finish it): the
//! maximum-likelihood fit of the reprojection error over the intrinsics C (alpha_u, alpha_v,
//! skew, u0, v0), OpenCV's lens distortion (k1, k2 and optionally p1, p2, k3), the hand-eye
//! transform X = cam_from_hand and the metric points Q_j (robot-base frame), with the image of
//! point j in view i predicted by
//!   x_ij = C dist( X hand_i_from_base Q_j )      (docs/conventions.md, "the paper's symbols"),
//! the robot poses corrected under a prior. The points are eliminated by the Schur complement,
//! leaving a small dense system over the camera parameters, and every intrinsic and hand-eye
//! parameter has a standard deviation.
//!
//! The fit's steps ([`fit`], top to bottom in [`fit_damped`]), each in its own part:
//! 1. the robust start ([`robust`]): Cauchy-weighted rounds from the upgrade's camera, the
//!    points retriangulated as the cameras improve ([`triangulation`]);
//! 2. the pixel gate: observations worse than `max_reprojection_px` are left out, and so are
//!    points at a camera's centre ([`triangulation`]);
//! 3. the final fit: Levenberg-Marquardt over the globals, the pose corrections and the
//!    points ([`problem`]: residuals, Jacobians, Schur complement, damped solve);
//! 4. the re-weighting: the tracks' weights ([`weights`]) and the noise levels by variance
//!    component estimation ([`noise`]), refitted until neither moves;
//! 5. the points that reached a camera's centre during the fit are left out and the final fit
//!    run again (up to [`NEAR_CAMERA_REFITS`] times);
//! 6. the report ([`report`]) with the covariance clustered by track ([`covariance`]).
//!
//! Around the fit: the model and its parameter blocks ([`model`]), the options
//! ([`options`]), the tracks of weak views added through the robot ([`weak_views`]), the
//! self-check and the hand-eye refitted for the reported poses ([`selfcheck`]), a sequence
//! fitted and judged ([`sequence`]), and the refusals ([`error`]).

pub mod sequence;

mod covariance;
mod error;
mod model;
mod noise;
mod options;
mod problem;
mod report;
mod robust;
mod selfcheck;
#[cfg(test)]
pub(crate) mod testing;
mod triangulation;
mod weak_views;
mod weights;

pub use covariance::hand_from_cam_translation_std;
pub use error::CalibrateError;
pub use model::{corrected_pose, MetricModel, MetricObs, GLOBALS, PARAM_NAMES};
pub use noise::{NoiseLevels, POSE_NOISE_DEG, POSE_NOISE_MM};
pub use options::CalibrateOptions;
pub use report::FitReport;
pub use selfcheck::{
    holdout, refit_for_reported_poses, Holdout, HoldoutCalibration, HoldoutReportedPoses,
    ReportedPosesFit, HOLDOUT_MIN_TRIANGULATION_DEG, MIN_HOLDOUT_TRAIN_VIEWS,
};
pub use triangulation::{
    triangulate_metric, triangulate_optimal, triangulation_angles_deg, MIN_DEPTH_SHARE,
};
pub use weak_views::{add_weak_view_tracks, WEAK_VIEW_OBSERVATIONS};
pub use weights::{student_track_weights, track_dof, TrackWeighting, DOWN_WEIGHTED_BELOW};

use crate::geometry::Rigid;

use model::{mask, Predictor};
use noise::reweight;
use problem::{observations_by_point, FinalFit, INITIAL_LAMBDA};
use report::fit_report;
use robust::robust_start;
use triangulation::{near_camera, retriangulate};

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::testing::*;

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
}

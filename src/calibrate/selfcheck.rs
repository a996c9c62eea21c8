//! The self-check and the hand-eye for the reported poses. [`holdout`] fits again without
//! every k-th view and predicts those views from their robot poses alone. The pose
//! corrections make the camera right, but a new view comes with its reported pose only:
//! [`refit_for_reported_poses`] refits X and the points with the camera held and the poses as
//! reported, the transform that places views best from the robot's poses where its kinematic
//! errors are systematic. The self-check predicts through both and says which predicts better.

use crate::geometry::{Camera, Distortion, Intrinsics, Rigid};
use serde::{Deserialize, Serialize};

use super::fit_damped;
use super::model::{mask, MetricModel, MetricObs, HAND_EYE_PARAMS};
use super::options::CalibrateOptions;
use super::problem::WARM_LAMBDA;
use super::report::FitReport;
use super::triangulation::triangulation_angles_deg;

/// What [`refit_for_reported_poses`] gave on a whole sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportedPosesFit {
    #[serde(with = "crate::geometry::rigid::serde_rigid")]
    pub cam_from_hand: Rigid,
    /// The views' RMS under their reported poses, px.
    pub rms_px: f64,
    pub observations: usize,
}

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
pub(super) fn held_out_predicted(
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
pub(super) fn prediction_errors(
    model: &MetricModel,
    predicted: &[MetricObs],
    hand_from_base: &[Rigid],
) -> crate::classical::ErrorSummary {
    let cam = Camera::lens(model.intrinsics, model.distortion);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::testing::*;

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

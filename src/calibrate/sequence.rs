//! The metric fit of a sequence from the upgrade's start: the fit (again with the tracks of
//! weak views added through the robot poses), the checks of what a real camera on a robot's
//! hand must satisfy, and the self-check that predicts held-out views from their robot poses.

use crate::geometry::{Intrinsics, Rigid};

use super::{fit, CalibrateError, CalibrateOptions, FitReport, Holdout, MetricModel, MetricObs};

/// The hold-out's median prediction error, as a share of the image diagonal, above which the
/// calibration is refused: predictions of new views that far off make it of no use for any
/// task (at a working distance of 0.5 m, 5% of a 60 deg field of view is some 3 cm).
pub const HOLDOUT_REFUSE_SHARE: f64 = 0.05;
/// ... and above which it is calibrated with a warning.
pub const HOLDOUT_WARN_SHARE: f64 = 0.01;
/// A fit that ends this far from the upgrade's start (relative focal length change, principal
/// point shift as a share of the diagonal) is reported: the start was poor, or the fit found
/// another solution.
const FAR_FROM_START_FOCAL: f64 = 0.25;
const FAR_FROM_START_PP_SHARE: f64 = 0.1;

/// Observations the metric fit needs at least, per estimated global parameter.
const MIN_OBSERVATIONS_PER_PARAMETER: usize = 10;

/// The metric fit's problem as the upgrade leaves it: the model started from the upgrade's
/// intrinsics, hand-eye and base-frame points, the projective stage's radial distortion
/// converted to OpenCV's model, every track observation of those points, and the robot poses.
pub struct SequenceProblem {
    pub model: MetricModel,
    pub obs: Vec<MetricObs>,
    /// (base_from_hand_i)^-1 as reported, per image.
    pub hand_from_base: Vec<Rigid>,
    /// The track id of each model point.
    pub track_of_point: Vec<usize>,
    /// The tracks without a model point: (track id, its observations as (view, pixel)).
    pub other_tracks: Vec<(usize, Vec<(usize, [f64; 2])>)>,
}

/// The metric fit of a sequence: its model, the observations it kept and all it was given
/// (the hold-out refits from those), the report, the upgrade's camera it started from, and
/// each point's track.
pub struct MetricFit {
    pub model: MetricModel,
    pub all_obs: Vec<MetricObs>,
    pub hand_from_base: Vec<Rigid>,
    pub report: FitReport,
    pub start: Intrinsics,
    pub track_of_point: Vec<usize>,
    /// The hand-eye transform refitted for the poses as reported
    /// ([`super::refit_for_reported_poses`]), where `reported_poses_hand_eye` is on.
    pub reported_poses: Option<super::ReportedPosesFit>,
}

/// Fits the metric model from the upgrade's start. Views the projective stage left weak (or
/// out) get their other tracks through the robot poses after a first fit, and the fit runs
/// again from where it stopped; the noise levels are estimated in the last fit only. Refuses
/// a fit that kept too few observations.
pub fn fit_sequence(
    problem: SequenceProblem,
    views: usize,
    o: &CalibrateOptions,
) -> Result<MetricFit, CalibrateError> {
    let SequenceProblem {
        mut model,
        mut obs,
        hand_from_base,
        mut track_of_point,
        other_tracks,
    } = problem;
    if !o.skew {
        model.intrinsics.skew = 0.0;
    }
    let total = obs.len();
    let start = model.intrinsics;
    let mut all_obs = obs.clone();
    let mut per_view = vec![0usize; views];
    for ob in &obs {
        per_view[ob.view] += 1;
    }
    let weak_views = per_view.iter().any(|&n| n < super::WEAK_VIEW_OBSERVATIONS);
    let first_options = CalibrateOptions {
        estimate_noise: o.estimate_noise && !weak_views,
        ..o.clone()
    };
    let mut report = fit(&mut model, &mut obs, &hand_from_base, views, &first_options);
    let candidates: Vec<Vec<(usize, [f64; 2])>> =
        other_tracks.iter().map(|(_, o)| o.clone()).collect();
    let added = super::add_weak_view_tracks(&mut model, &mut obs, &hand_from_base, &candidates, o);
    if !added.is_empty() {
        let first = all_obs.len();
        all_obs.extend(obs.iter().filter(|ob| ob.point >= track_of_point.len()));
        track_of_point.extend(added.iter().map(|&k| other_tracks[k].0));
        tracing::debug!(target: "armcal::calibrate", tracks = added.len(), observations = all_obs.len() - first, "tracks of weak views added through the robot poses");
        obs = all_obs.clone();
        report = fit(&mut model, &mut obs, &hand_from_base, views, o);
    }
    if report.observations < MIN_OBSERVATIONS_PER_PARAMETER * super::GLOBALS {
        return Err(CalibrateError::LostObservations {
            kept: report.observations,
            total,
            max_px: o.max_reprojection_px,
            alpha_u: start.alpha_u,
            alpha_v: start.alpha_v,
            skew: start.skew,
        });
    }
    Ok(MetricFit {
        model,
        all_obs,
        hand_from_base,
        report,
        start,
        track_of_point,
        reported_poses: None,
    })
}

/// What a real camera on a robot's hand must satisfy (a fit that ends elsewhere fits the
/// images with a camera that is not one): refused where it does not; the warnings where the
/// fit moved far from the upgrade's start.
pub fn check_plausible(
    fitted: &MetricFit,
    (width, height): (u32, u32),
    o: &CalibrateOptions,
) -> Result<Vec<String>, CalibrateError> {
    let (c_fit, start) = (fitted.model.intrinsics, fitted.start);
    let t = fitted.model.cam_from_hand.inverse().translation.vector;
    let c_mat = nalgebra::Matrix3::new(
        c_fit.alpha_u,
        c_fit.skew,
        c_fit.u0,
        0.0,
        c_fit.alpha_v,
        c_fit.v0,
        0.0,
        0.0,
        1.0,
    );
    let mut implausible = Vec::new();
    if !crate::upgrade::plausible(&c_mat, width, height) {
        implausible.push(format!(
            "its camera is not a real one (alpha_u {:.1}, alpha_v {:.1}, skew {:.1}, u0 {:.1}, v0 {:.1} px for {}x{} images)",
            c_fit.alpha_u, c_fit.alpha_v, c_fit.skew, c_fit.u0, c_fit.v0, width, height
        ));
    }
    let max_offset = o.max_hand_eye_mm;
    if t.norm() > max_offset {
        implausible.push(format!(
            "the camera sits {:.0} mm from the hand's origin (limit calibrate.max_hand_eye_mm = {max_offset:.0} mm; raise it if the camera really is mounted that far)",
            t.norm()
        ));
    }
    if !implausible.is_empty() {
        return Err(CalibrateError::Implausible {
            findings: implausible.join("; "),
        });
    }
    let diagonal = (width as f64).hypot(height as f64);
    let mut warnings = Vec::new();
    let focal_change = ((c_fit.alpha_u / start.alpha_u - 1.0).abs())
        .max((c_fit.alpha_v / start.alpha_v - 1.0).abs());
    let pp_shift = (c_fit.u0 - start.u0).hypot(c_fit.v0 - start.v0);
    if focal_change > FAR_FROM_START_FOCAL || pp_shift > FAR_FROM_START_PP_SHARE * diagonal {
        warnings.push(format!(
            "the fit moved far from the upgrade's start (focal length by {:.0}%, principal point by {:.0} px): check the hold-out below",
            100.0 * focal_change,
            pp_shift
        ));
    }
    Ok(warnings)
}

/// The self-check: the fit again without every k-th view, those views predicted from their
/// robot poses. Refused where the prediction is off by more than [`HOLDOUT_REFUSE_SHARE`] of
/// the image diagonal; a warning (first in `warnings`) beyond [`HOLDOUT_WARN_SHARE`], and one
/// where the robot noise estimate reached a bound.
pub fn self_check(
    fitted: &MetricFit,
    views: usize,
    (width, height): (u32, u32),
    o: &CalibrateOptions,
    warnings: &mut Vec<String>,
) -> Result<Option<super::Holdout>, CalibrateError> {
    let diagonal = (width as f64).hypot(height as f64);
    let report = &fitted.report;
    let every = o.holdout_every;
    let holdout = if every >= 2 {
        // The noise levels are the robot's and the camera's: the hold-out's fit weighs with
        // the ones the full fit estimated.
        let mut held = o.clone();
        if let Some(n) = report.noise {
            held.estimate_noise = false;
            held.image_sigma_px = n.image_px;
            held.pose_prior_deg = Some(n.pose_deg);
            held.pose_prior_mm = Some(n.pose_mm);
        }
        super::holdout(
            &fitted.model,
            &fitted.all_obs,
            &fitted.hand_from_base,
            views,
            every,
            &held,
        )
    } else {
        None
    };
    if let Some(h) = &holdout {
        let median = h.prediction.median_px;
        if !(median <= HOLDOUT_REFUSE_SHARE * diagonal) {
            return Err(CalibrateError::PoorPrediction {
                every,
                test: h.test_views,
                median,
                limit: HOLDOUT_REFUSE_SHARE * diagonal,
                share: 100.0 * HOLDOUT_REFUSE_SHARE,
                fit: h.fit_rms_px,
            });
        }
        if median > HOLDOUT_WARN_SHARE * diagonal {
            warnings.insert(0, format!(
                "views left out of the fit are predicted {median:.1} px off (median; more than {:.0}% of the image diagonal, {:.1} px): the robot poses and the images agree only roughly",
                100.0 * HOLDOUT_WARN_SHARE,
                HOLDOUT_WARN_SHARE * diagonal
            ));
        }
    }
    if let Some(n) = report.noise.filter(|n| n.at_bound) {
        warnings.push(format!(
            "the robot pose noise estimate reached a bound ({:.4} deg, {:.3} mm per axis; bounds {:?} deg, {:?} mm)",
            n.pose_deg,
            n.pose_mm,
            super::POSE_NOISE_DEG,
            super::POSE_NOISE_MM
        ));
    }
    Ok(holdout)
}

/// The whole metric fit of a sequence of `views` images of `size` ([`fit_sequence`], then
/// [`check_plausible`] and [`self_check`]): the fit, its self-check, and the warnings, worst
/// first.
pub fn calibrate_sequence(
    problem: SequenceProblem,
    views: usize,
    size: (u32, u32),
    o: &CalibrateOptions,
) -> Result<(MetricFit, Option<Holdout>, Vec<String>), CalibrateError> {
    let mut fitted = fit_sequence(problem, views, o)?;
    let mut warnings = check_plausible(&fitted, size, o)?;
    // The self-check and the reported-poses refit are two independent fits from the same
    // full fit: run side by side (each one's own parallel loops leave cores idle between
    // them), their results as if one after the other.
    let (holdout, reported_poses) = rayon::join(
        || self_check(&fitted, views, size, o, &mut warnings),
        || {
            o.reported_poses_hand_eye.then(|| {
                let (m, r) = super::refit_for_reported_poses(
                    &fitted.model,
                    &fitted.all_obs,
                    &fitted.hand_from_base,
                    views,
                    o,
                );
                super::ReportedPosesFit {
                    cam_from_hand: m.cam_from_hand,
                    rms_px: r.rms_px,
                    observations: r.observations,
                }
            })
        },
    );
    let holdout = holdout?;
    fitted.reported_poses = reported_poses;
    Ok((fitted, holdout, warnings))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn problem() -> SequenceProblem {
        let (model, obs, hand_from_base) =
            crate::calibrate::testing::sequence(5, (0.02, 0.05), 0.2);
        SequenceProblem {
            track_of_point: (0..model.points.len()).collect(),
            model,
            obs,
            hand_from_base,
            other_tracks: Vec::new(),
        }
    }

    /// A synthetic sequence (16 views, the truth as the start) calibrates with its self-check
    /// and no warning; with the hand-eye offset limit below the camera's 74.8 mm it is refused,
    /// saying how far the camera sits and which option to raise.
    #[test]
    fn a_sequence_calibrates_and_an_implausible_offset_is_refused() {
        let o = CalibrateOptions::default();
        let (fitted, holdout, warnings) =
            calibrate_sequence(problem(), 16, (640, 480), &o).unwrap_or_else(|e| panic!("{e}"));
        assert!(warnings.is_empty(), "{warnings:?}");
        assert!((fitted.model.intrinsics.alpha_u - 800.0).abs() < 2.0);
        let h = holdout.expect("a self-check");
        assert!(h.prediction.median_px < 1.0, "{h:?}");
        let tight = CalibrateOptions {
            max_hand_eye_mm: 50.0,
            ..o
        };
        let e = calibrate_sequence(problem(), 16, (640, 480), &tight)
            .err()
            .expect("refused");
        let text = e.to_string();
        // The camera's true offset is |(40, -20, 60)| = 74.8 mm; the fit's, rounded to the mm.
        let said = |t: &str| -> Option<f64> {
            t.split("the camera sits ")
                .nth(1)?
                .split(" mm")
                .next()?
                .parse()
                .ok()
        };
        assert!(
            said(&text).is_some_and(|mm| (mm - 74.8).abs() < 1.0)
                && text.contains(
                    " mm from the hand's origin (limit calibrate.max_hand_eye_mm = 50 mm"
                ),
            "{text}"
        );
    }
}

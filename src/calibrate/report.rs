//! The fit's report: RMS overall and per view, the standard deviations, the hand-eye
//! covariance, the pose corrections in deg and mm, the noise levels and the tracks' weighting.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::covariance::parameter_covariance;
use super::model::{priors, MetricModel, Predictor};
use super::noise::{NoiseEstimate, NoiseLevels};
use super::problem::{cost, FinalFit};
use super::weights::TrackWeighting;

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

/// The fit's report: RMS overall and per view, the standard deviations (clustered by track,
/// [`track_clustered_covariance`], or the inverse of the reduced normal matrix scaled by the
/// reduced chi-square), the hand-eye covariance, the pose
/// corrections and the noise levels, with the fit's `iterations` and the observations it
/// `removed`. `seen`: the points the kept observations see.
pub(super) fn fit_report(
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
    let (std_dev, hand_eye_covariance) = parameter_covariance(fit, model, noise, w, scale2);
    FitReport {
        rms_px: (plain / n.max(1) as f64).sqrt(),
        rms_per_view_px: rms_per_view(fit, model, views),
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
        track_weights: o
            .track_weights
            .then(|| TrackWeighting::of(fit, noise.weight_rounds)),
    }
}

/// Each view's RMS reprojection error over the kept observations, px (`None`: none kept).
fn rms_per_view(fit: &FinalFit, model: &MetricModel, views: usize) -> Vec<Option<f64>> {
    let predictor = Predictor::new(model, fit.hand_from_base);
    let mut per = vec![(0.0, 0usize); views];
    for ob in fit.obs.iter() {
        if let Some(e) = predictor.squared_error(ob) {
            per[ob.view].0 += e;
            per[ob.view].1 += 1;
        }
    }
    per.iter()
        .map(|(s, c)| (*c > 0).then(|| (s / *c as f64).sqrt()))
        .collect()
}

//! The noise levels. Robot kinematics are not exact: each reported pose gets a small
//! correction hand_i_from_base <- exp([w_i, t_i]) hand_i_from_base, 6 parameters a view, under
//! a Gaussian prior of `pose_prior_deg` and `pose_prior_mm`; the image residuals count with
//! weight 1 / `image_sigma_px`^2. With `estimate_noise` the three levels (image px, pose deg,
//! pose mm) are estimated from the fit by variance component estimation (Foerstner 1979):
//! each group's weighted residual square sum over its share of the redundancy, re-weighted
//! and refitted until they agree ([`reweight`], with the tracks' weights of `weights`).

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::covariance::spd_inverse;
use super::model::{priors, MetricModel};
use super::options::CalibrateOptions;
use super::problem::{cost, FinalFit};
use super::weights::{weigh_tracks, TRACK_WEIGHT_TOLERANCE};

/// Bounds of the estimated robot pose noise, deg and mm per axis. Below the lower bounds the
/// corrections are numerically nil (far under any arm's repeatability, about 0.01 mm), and the
/// bound keeps the normal matrix conditioned; above the upper ones a "correction" is no longer a
/// kinematic error but another pose, and the poses would carry no information.
pub const POSE_NOISE_DEG: (f64, f64) = (1e-4, 1.0);

pub const POSE_NOISE_MM: (f64, f64) = (1e-3, 10.0);

/// Bounds of the estimated image noise, px.
pub(super) const IMAGE_NOISE_PX: (f64, f64) = (0.01, 10.0);

/// Rounds of variance component estimation, and the factor within which an estimate counts as
/// converged.
pub(super) const NOISE_ROUNDS: usize = 4;

/// LM iterations of each re-weighted fit (a warm start; a last full solve follows if capped).
pub(super) const NOISE_ROUND_ITERATIONS: usize = 8;

pub(super) const NOISE_TOLERANCE: f64 = 0.05;

/// Largest contraction ratio the extrapolation of the noise rounds trusts (a step at most 4
/// times the plain re-weighting's).
pub(super) const MAX_NOISE_CONTRACTION: f64 = 0.75;

/// A noise group (pose rotations, pose translations) whose share of redundancy falls below this
/// is no longer re-estimated.
pub(super) const MIN_REDUNDANCY_SHARE: f64 = 0.2;

/// Re-weighting rounds at most (track weights and noise levels together).
pub(super) const REWEIGHT_ROUNDS: usize = 8;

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

/// The noise levels and track weights the final fit weighs with, and what finding them took.
pub(super) struct NoiseEstimate {
    /// The options with the estimated levels.
    pub(super) options: CalibrateOptions,
    /// Re-weighting rounds run, those that moved the noise levels and those that moved the
    /// tracks' weights, and whether a level reached its bound.
    pub(super) rounds: usize,
    pub(super) noise_rounds: usize,
    pub(super) weight_rounds: usize,
    pub(super) at_bound: bool,
    /// Iterations of the refits.
    pub(super) iterations: usize,
    /// The undamped reduced normal matrix of the globals at the end.
    pub(super) normal: DMatrix<f64>,
}

/// The re-weighting of the final fit, each round refitting under the new weights: the
/// tracks' weights ([`weigh_tracks`], where `track_weights`) and the noise levels estimated
/// from the fit itself (variance component estimation, see [`variance_factors`], where
/// `estimate_noise` and the poses are corrected; otherwise the levels as given), until
/// neither moves.
pub(super) fn reweight(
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

/// Variance component estimation (Foerstner 1979; Koch, Parameter Estimation and Hypothesis
/// Testing, 3.6): for each group k of measurements (image residuals, pose rotation priors, pose
/// translation priors) the factor sigma_k^2 by which its assumed variance is off,
///   sigma_k^2 = (v_k^T P_k v_k) / r_k,   r_k = n_k - tr(N^-1 N_k),
/// with v_k its weighted residuals, r_k its share of the redundancy and N the normal matrix
/// (here `s`, reduced over the points, which leaves the trace over the globals and
/// corrections unchanged). The image group's redundancy is the rest of the total. `None` where
/// the image group has less than one degree of freedom.
pub(super) fn variance_factors(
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

/// What [`variance_factors`] finds: per group (image, pose rotation, pose translation) the
/// factor its variance is off by, and its redundancy as a share of its measurements.
pub(super) struct VarianceFactors {
    pub(super) factor: [f64; 3],
    pub(super) redundancy_share: [f64; 3],
}

#[cfg(test)]
mod tests {
    use crate::calibrate::testing::*;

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
}

//! The tracks' weights. Each track weighs by how well its observations agree on one point
//! ([`weigh_tracks`]: Student's t over the tracks, capped at 1, refitted with the noise
//! levels): a feature that moves with the viewpoint (where one surface's edge crosses
//! another's texture at another depth, a board's rim over the table) has a misfit that is
//! systematic, not noise, and under any outlier threshold. The consistency factor
//! ([`gaussian_consistency`]) keeps the scale unbiased under Gaussian errors.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::model::{MetricModel, Predictor};
use super::problem::FinalFit;

/// Degrees of freedom of Student's t over the tracks' weights ([`weigh_tracks`]): 4, the
/// value Lange, Little & Taylor (1989) recommend where nothing is known of the tails; a track
/// whose residuals are twice the rest's then weighs about a third.
pub(super) const TRACK_T_DOF: f64 = 4.0;

/// The tracks' weights count as converged when none moves by more than this.
pub(super) const TRACK_WEIGHT_TOLERANCE: f64 = 0.02;

/// Iterations and relative tolerance of the scale's fixed point within one re-weighting.
pub(super) const SCALE_ITERATIONS: usize = 100;

pub(super) const SCALE_TOLERANCE: f64 = 1e-9;

/// A track weighing less than this counts as down-weighted in the report.
pub const DOWN_WEIGHTED_BELOW: f64 = 0.5;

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

    /// The final fit's weighting, after `rounds` re-weighting rounds.
    pub(super) fn of(fit: &FinalFit, rounds: usize) -> TrackWeighting {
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
            rounds,
        }
    }
}

/// The degrees of freedom of a track's misfit: 2 per observation, less the 3 of its point
/// (at least 1, a track of two observations).
pub fn track_dof(observations: usize) -> f64 {
    (2.0 * observations as f64 - 3.0).max(1.0)
}

/// The weight of a track of `d` degrees of freedom whose squared residual sum is `t` times
/// the scale ([`weigh_tracks`]): Student's t's, (nu + d) / (nu + t), capped at 1.
pub(super) fn track_weight(t: f64, d: f64) -> f64 {
    ((TRACK_T_DOF + d) / (TRACK_T_DOF + t)).min(1.0)
}

/// Steps of the quadrature of [`gaussian_consistency`].
pub(super) const CONSISTENCY_STEPS: usize = 4000;

/// E[w(t) t] / d for t ~ chi-square(d), w = [`track_weight`]: the share of a track's
/// squared residuals the weights keep where the errors are Gaussian and the scale right.
/// Dividing the weighted square sum by it makes the scale (and the image noise estimated
/// from it) unbiased under Gaussian errors, which the weights alone would understate (a
/// track above its expected misfit by chance weighs less). By the trapezoid rule over
/// [0, d + 12 sqrt(2 d) + 30] of the unnormalised density t^(d/2) e^(-t/2) (the chi-square's
/// times t, whose integral is the mean d times the normalisation, which cancels).
pub(super) fn gaussian_consistency(d: f64) -> f64 {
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
pub(super) struct TrackWeights {
    /// Per observation, the square root of its track's weight.
    pub(super) ow: Vec<f64>,
    /// The largest change of a track's weight from the fit's current ones.
    pub(super) change: f64,
    /// sum_j c(d_j) d_j / sum_j d_j ([`gaussian_consistency`]): the share of the image
    /// residuals' expected square sum the weights keep under Gaussian errors.
    pub(super) consistency: f64,
    /// The weights' scale sigma^2, px^2.
    pub(super) scale2: f64,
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
pub(super) fn weigh_tracks(model: &MetricModel, fit: &FinalFit) -> Option<TrackWeights> {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::testing::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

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
}

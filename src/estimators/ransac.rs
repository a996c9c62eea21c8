//! LO-RANSAC (Chum, Matas & Kittler 2003) with the MSAC score (Torr & Zisserman 2000), generic
//! over an [`Estimator`].
//!
//! Each trial fits the models of a random minimal sample and scores them by
//! sum_i min(r_i^2, t^2); a new best model is refined by least squares on its inliers, a few
//! times (local optimisation), which is what makes RANSAC's answer stable. The number of trials
//! adapts to the inlier ratio w found so far: N = log(1 - p) / log(1 - w^s) (H&Z eq. 4.18).
//! Asked only whether some model explains a given share w* of the data ([`ransac_for_share`]),
//! it needs no more than N(w*) trials: were there such a model, an all-inlier sample of it
//! would have been drawn by then with the confidence p, the same guarantee as the adaptive
//! stop's (which waits for N(w) > N(w*) while the best share w found is below w*).
//! The sampler is a seeded ChaCha generator: the same data and seed give the same answer.

use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::Estimator;

/// Least-squares refits of a new best model.
const LOCAL_OPTIMIZATION_STEPS: usize = 4;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RansacOptions {
    /// Inlier threshold on the residual (its square root), e.g. pixels.
    pub threshold: f64,
    /// Probability of having drawn at least one all-inlier sample when stopping.
    pub confidence: f64,
    pub min_trials: usize,
    pub max_trials: usize,
    pub local_optimization: bool,
    pub seed: u64,
}

impl Default for RansacOptions {
    fn default() -> Self {
        RansacOptions {
            threshold: 1.0,
            confidence: 0.9999,
            min_trials: 30,
            max_trials: 5000,
            local_optimization: true,
            seed: 0,
        }
    }
}

impl RansacOptions {
    /// Checks the options; `key` is where they sit in the config (`match.ransac`), which the
    /// message names.
    pub fn validate(&self, key: &str) -> Result<(), String> {
        if !(self.threshold > 0.0 && self.threshold.is_finite()) {
            return Err(format!("{key}.threshold must be a positive number"));
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return Err(format!("{key}.confidence must lie in (0, 1)"));
        }
        if self.max_trials == 0 || self.min_trials > self.max_trials {
            return Err(format!(
                "{key}.max_trials must be at least 1 and at least {key}.min_trials"
            ));
        }
        Ok(())
    }
}

/// What RANSAC found.
#[derive(Debug, Clone)]
pub struct RansacReport<M> {
    pub model: Option<M>,
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    pub trials: usize,
    /// MSAC score of the model (lower is better).
    pub score: f64,
}

fn score(residuals: &[f64], t2: f64) -> (f64, usize) {
    let mut s = 0.0;
    let mut n = 0;
    for &r in residuals {
        if r < t2 {
            s += r;
            n += 1;
        } else {
            s += t2;
        }
    }
    (s, n)
}

/// Data scored between two checks of [`score_below`] against the best score.
const SCORE_CHUNK: usize = 64;

/// The MSAC score of `model` if it is below `bound`, with every datum's residual in
/// `residuals`; `None` as soon as the partial sum reaches `bound`. Each term is at least 0 and
/// the terms are summed in the data's order, as [`score`] sums them, so the partial sums only
/// grow and a model is dropped exactly where its whole score would not have beaten `bound`:
/// the same models win, at a fraction of the residuals for the many that lose (most of a
/// homography's trials on a scene that is not a plane).
fn score_below<E: Estimator>(
    estimator: &E,
    model: &E::Model,
    data: &[E::Datum],
    t2: f64,
    bound: f64,
    residuals: &mut Vec<f64>,
    chunk: &mut Vec<f64>,
) -> Option<f64> {
    residuals.clear();
    let mut s = 0.0;
    for part in data.chunks(SCORE_CHUNK) {
        estimator.residuals(model, part, chunk);
        for &r in chunk.iter() {
            s += if r < t2 { r } else { t2 };
        }
        if s >= bound {
            return None;
        }
        residuals.extend_from_slice(chunk);
    }
    Some(s)
}

/// Trials needed for `confidence` with inlier ratio `w` and samples of `s`.
pub fn required_trials(w: f64, s: usize, confidence: f64) -> usize {
    let ws = w.powi(s as i32);
    if ws <= f64::EPSILON {
        return usize::MAX;
    }
    if ws >= 1.0 - f64::EPSILON {
        return 1;
    }
    ((1.0 - confidence).ln() / (1.0 - ws).ln()).ceil() as usize
}

/// Runs LO-RANSAC.
pub fn ransac<E: Estimator>(
    estimator: &E,
    data: &[E::Datum],
    options: &RansacOptions,
) -> RansacReport<E::Model> {
    ransac_capped(estimator, data, options, usize::MAX)
}

/// LO-RANSAC that answers whether some model explains at least `share` of the data: it stops
/// after the trials that would have found such a model with `options.confidence`
/// (`required_trials(share)`, within `min_trials` and `max_trials`) or as the adaptive stop
/// says, whichever comes first (module docs). The best model found is reported as
/// [`ransac`] reports it; with fewer trials its inliers can be fewer.
pub fn ransac_for_share<E: Estimator>(
    estimator: &E,
    data: &[E::Datum],
    options: &RansacOptions,
    share: f64,
) -> RansacReport<E::Model> {
    let cap = required_trials(share.min(1.0), E::MIN_SAMPLES, options.confidence);
    ransac_capped(estimator, data, options, cap)
}

/// [`ransac`] with at most `cap` trials beyond `min_trials`.
fn ransac_capped<E: Estimator>(
    estimator: &E,
    data: &[E::Datum],
    options: &RansacOptions,
    cap: usize,
) -> RansacReport<E::Model> {
    let n = data.len();
    let t2 = options.threshold * options.threshold;
    let mut best: RansacReport<E::Model> = RansacReport {
        model: None,
        inliers: vec![false; n],
        num_inliers: 0,
        trials: 0,
        score: f64::INFINITY,
    };
    if n < E::MIN_SAMPLES {
        return best;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let mut residuals = Vec::with_capacity(n);
    let mut chunk = Vec::with_capacity(SCORE_CHUNK);
    let mut needed = options.max_trials;
    let mut trials = 0;
    while trials
        < needed
            .min(cap)
            .max(options.min_trials)
            .min(options.max_trials)
    {
        trials += 1;
        let idx = sample(&mut rng, n, E::MIN_SAMPLES);
        let subset: Vec<&E::Datum> = idx.iter().map(|i| &data[i]).collect();
        for model in estimator.estimate(&subset) {
            let Some(s) = score_below(
                estimator,
                &model,
                data,
                t2,
                best.score,
                &mut residuals,
                &mut chunk,
            ) else {
                continue;
            };
            let (mut m, mut s) = (model, s);
            if options.local_optimization {
                for _ in 0..LOCAL_OPTIMIZATION_STEPS {
                    let inl: Vec<&E::Datum> = data
                        .iter()
                        .zip(&residuals)
                        .filter(|(_, r)| **r < t2)
                        .map(|(d, _)| d)
                        .collect();
                    if inl.len() <= E::MIN_SAMPLES {
                        break;
                    }
                    let Some(refit) = estimator.estimate(&inl).into_iter().next() else {
                        break;
                    };
                    let mut r2 = Vec::with_capacity(n);
                    estimator.residuals(&refit, data, &mut r2);
                    let (s2, _) = score(&r2, t2);
                    if s2 < s {
                        m = refit;
                        s = s2;
                        residuals = r2;
                    } else {
                        break;
                    }
                }
            }
            estimator.residuals(&m, data, &mut residuals);
            let (s, count) = score(&residuals, t2);
            best.inliers = residuals.iter().map(|r| *r < t2).collect();
            best.num_inliers = count;
            best.model = Some(m);
            best.score = s;
            needed = required_trials(count as f64 / n as f64, E::MIN_SAMPLES, options.confidence);
        }
    }
    best.trials = trials;
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::fundamental::{tests::two_views, FundamentalEstimator};
    use crate::estimators::Correspondence;
    use nalgebra::Matrix3;

    #[test]
    fn finds_the_inliers_among_outliers_and_is_reproducible() {
        let (mut data, _) = two_views(200);
        // 40% outliers: the second point replaced by a random one.
        for (i, c) in data.iter_mut().enumerate() {
            if i % 5 < 2 {
                let u = |k: u64| crate::util::hash::unit(i as u64, k);
                *c = Correspondence {
                    x1: c.x1,
                    x2: [u(7) * 640.0, u(8) * 480.0],
                };
            }
        }
        let est = FundamentalEstimator::new(&data);
        let opts = RansacOptions {
            threshold: 1.0,
            seed: 3,
            ..Default::default()
        };
        let a = ransac(&est, &data, &opts);
        let b = ransac(&est, &data, &opts);
        assert_eq!(a.inliers, b.inliers);
        assert_eq!(a.trials, b.trials);
        let truth: Vec<bool> = (0..200).map(|i| i % 5 >= 2).collect();
        let wrong = a.inliers.iter().zip(&truth).filter(|(x, y)| x != y).count();
        assert!(wrong <= 2, "{wrong} misclassified");
        assert!(a.trials < 5000, "adaptive stop: {} trials", a.trials);
    }

    /// The bounded score drops a model exactly where the whole score would not beat the bound,
    /// and otherwise gives the whole score's bits and every residual.
    #[test]
    fn the_bounded_score_is_the_whole_score_or_none() {
        let (mut data, f) = two_views(300);
        for (i, c) in data.iter_mut().enumerate().filter(|(i, _)| i % 3 == 0) {
            c.x2[0] += 5.0 + i as f64 * 0.01;
        }
        let est = FundamentalEstimator::new(&data);
        let t2 = 1.0;
        let mut whole = Vec::new();
        est.residuals(&f, &data, &mut whole);
        let (full, _) = score(&whole, t2);
        assert!(
            full > 50.0 && full < 300.0,
            "a score with inliers and outliers: {full}"
        );
        let (mut residuals, mut chunk) = (Vec::new(), Vec::new());
        for bound in [f64::INFINITY, full.next_up(), full, full * 0.5, 1.0] {
            let got = score_below(&est, &f, &data, t2, bound, &mut residuals, &mut chunk);
            if full < bound {
                assert_eq!(got.map(f64::to_bits), Some(full.to_bits()));
                assert_eq!(residuals, whole);
            } else {
                assert_eq!(got, None, "bound {bound}");
            }
        }
    }

    /// Asked whether a homography explains 90 % of two views of a deep scene (none does), the
    /// capped RANSAC stops at the trials that would have found one, while the adaptive stop
    /// waits for the far lower share it finds; on a plane seen with 20 % mismatches it finds
    /// the plane's homography as the full run does.
    #[test]
    fn the_share_asked_about_caps_the_trials() {
        use crate::estimators::homography::HomographyEstimator;
        let (deep, _) = two_views(200);
        let est = HomographyEstimator::new(&deep);
        let opts = RansacOptions {
            threshold: 2.0,
            seed: 5,
            ..Default::default()
        };
        let full = ransac(&est, &deep, &opts);
        let capped = ransac_for_share(&est, &deep, &opts, 0.9);
        let cap = required_trials(0.9, 4, opts.confidence).max(opts.min_trials);
        assert_eq!(capped.trials, cap);
        assert!(full.trials > 10 * cap, "{} against {cap}", full.trials);
        assert!(full.num_inliers < 180 && capped.num_inliers < 180);
        // A plane z = 800 seen from the same two cameras, one point in five mismatched.
        let h = Matrix3::new(1.05, 0.02, -40.0, -0.01, 0.98, 12.0, 2e-5, -1e-5, 1.0);
        let plane: Vec<Correspondence> = (0..200)
            .map(|i| {
                let u = |k: u64| crate::util::hash::unit(i as u64, k);
                let x1 = [u(1) * 640.0, u(2) * 480.0];
                let y = h * nalgebra::Vector3::new(x1[0], x1[1], 1.0);
                let x2 = if i % 5 == 0 {
                    [u(3) * 640.0, u(4) * 480.0]
                } else {
                    [y.x / y.z, y.y / y.z]
                };
                Correspondence { x1, x2 }
            })
            .collect();
        let est = HomographyEstimator::new(&plane);
        let full = ransac(&est, &plane, &opts);
        let capped = ransac_for_share(&est, &plane, &opts, 0.7);
        assert_eq!(full.num_inliers, 160);
        assert_eq!(capped.num_inliers, 160);
        assert!(capped.trials <= full.trials);
    }

    #[test]
    fn trial_count_formula() {
        // H&Z table 4.3: s = 7, 50% outliers, p = 0.99 -> 588 trials.
        assert_eq!(required_trials(0.5, 7, 0.99), 588);
        assert_eq!(required_trials(1.0, 7, 0.99), 1);
    }
}

//! The robust start: the upgrade's camera may be some way off (its translation most, where
//! few motions rotate), and the observations that would correct it are then the ones furthest
//! off. Rounds of Cauchy-weighted fits (IRLS, w = 1 / (1 + e^2 / s^2)), the scale s shrinking
//! from the start's median error to `max_reprojection_px`, with the points whose observations
//! disagree triangulated again from the current cameras.

use crate::geometry::Rigid;
use rayon::prelude::*;

use super::model::{MetricModel, MetricObs, Predictor};
use super::options::CalibrateOptions;
use super::problem::solve_lm;
use super::triangulation::retriangulate;

/// Observations further off than this many times `max_reprojection_px` at the start are
/// removed before the first solve.
pub(super) const START_GATE_FACTOR: f64 = 10.0;

/// Rounds of the robust start, the scale shrinking by this factor each round, and the LM
/// iterations of each round.
pub(super) const MAX_ROBUST_ROUNDS: usize = 8;

pub(super) const ROBUST_SHRINK: f64 = 3.0;

pub(super) const ROBUST_ROUND_ITERATIONS: usize = 15;

/// A robust round stops at this relative decrease of its cost, as the projective mapper's
/// intermediate adjustments do (`intermediate_function_tolerance`): each round is the start
/// of the next (under other weights), and the last one the start of the final fit, which
/// converges to [`FUNCTION_TOLERANCE`] from there. Past it, a round's iterations move the cost
/// by under 0.01 % of itself and change which observations the final fit's pixel gate keeps
/// by a few (tabb1: 46 785 against 46 784; its figures by at most 0.004 of their standard
/// deviations).
pub(super) const ROBUST_ROUND_TOLERANCE: f64 = 1e-4;

/// A robust start: the upgrade's camera may be some way off (its translation most, where
/// few motions rotate), and the observations that would correct it are then the ones
/// furthest off. Rounds of Cauchy-weighted fits (IRLS, w = 1 / (1 + e^2 / s^2)) over every
/// observation within START_GATE_FACTOR s, the scale s shrinking by ROBUST_SHRINK from the
/// start's median error to max_reprojection_px, with points whose observations disagree
/// triangulated again from the current cameras, keep them in play; gross outliers of the
/// start (a point the upgrade put near a camera's plane reprojects millions of pixels off)
/// stay out of every round. Returns the iterations run.
pub(super) fn robust_start(
    model: &mut MetricModel,
    all: &[MetricObs],
    hand_from_base: &[Rigid],
    free: &[usize],
    o: &CalibrateOptions,
    lambda: &mut f64,
) -> usize {
    let errors = |model: &MetricModel| -> Vec<Option<f64>> {
        let predictor = Predictor::new(model, hand_from_base);
        all.par_iter()
            .map(|ob| predictor.squared_error(ob).map(f64::sqrt))
            .collect()
    };
    let mut scale = {
        let mut e: Vec<f64> = errors(model).into_iter().flatten().collect();
        e.sort_by(|a, b| a.total_cmp(b));
        e.get(e.len() / 2)
            .copied()
            .unwrap_or(0.0)
            .max(o.max_reprojection_px)
    };
    let mut iterations = 0;
    for _ in 0..MAX_ROBUST_ROUNDS {
        retriangulate(model, all, hand_from_base, scale);
        let e = errors(model);
        let gate = START_GATE_FACTOR * scale;
        let (round, ow): (Vec<MetricObs>, Vec<f64>) = all
            .iter()
            .zip(&e)
            .filter_map(|(ob, e)| {
                e.filter(|e| *e <= gate)
                    .map(|e| (*ob, 1.0 / (1.0 + (e / scale).powi(2)).sqrt()))
            })
            .unzip();
        tracing::debug!(target: "armcal::calibrate", scale_px = scale, observations = round.len(), "robust round");
        iterations += solve_lm(
            model,
            &round,
            hand_from_base,
            free,
            o,
            &ow,
            (ROBUST_ROUND_ITERATIONS, ROBUST_ROUND_TOLERANCE),
            lambda,
        )
        .0;
        if scale <= o.max_reprojection_px {
            break;
        }
        scale = (scale / ROBUST_SHRINK).max(o.max_reprojection_px);
    }
    iterations
}

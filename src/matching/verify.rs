//! Geometric verification of a pair's descriptor matches, and guided matching.
//!
//! 1. LO-RANSAC of F (7-point minimal, 8-point refits; Sampson error in px).
//! 2. LO-RANSAC of H on the same matches: where a homography explains nearly as many matches
//!    as F (`homography_ratio`), the pair is a plane or a pure rotation, whose epipolar
//!    geometry is not determined; it is rejected and the reason recorded. That verdict asks
//!    only whether some H explains `homography_ratio` times F's inlier share, so the trials
//!    stop where such an H would have been found with RANSAC's confidence
//!    ([`ransac_for_share`]): on a scene that is not a plane the best H explains far fewer,
//!    and the adaptive stop would wait for that lower share's many more trials (tabb1: 20 489
//!    trials over its 654 pairs instead of 462 319, the same 17 pairs rejected). The count
//!    of H's inliers this leaves is the verdict's (`PairReport::h_inliers`); where H explains
//!    little it falls short of the full trials' (on tabb1's best initial pairs by a third),
//!    so the ranking of the initial pairs, which weighs that count, takes it from a RANSAC run
//!    to the adaptive stop ([`homography_consensus`]) for the pairs it needs.
//! 3. Guided matching: with F known, each feature of A not yet matched looks for its match
//!    among B's features within `guided_distance_px` of its epipolar line l = F x (a kiddo 2-D
//!    index of B's keypoints is queried at points stepped along the line), taking the nearest
//!    descriptor if it passes a ratio test against the runner-up among those candidates.

use kiddo::ImmutableKdTree;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use super::descriptors::Descriptors;
use super::MatchOptions;
use crate::estimators::fundamental::{sampson, FundamentalEstimator};
use crate::estimators::homography::HomographyEstimator;
use crate::estimators::ransac::{ransac, ransac_for_share, RansacOptions};
use crate::estimators::Correspondence;
use crate::features::Keypoint;

/// Radius of the kiddo queries stepped along an epipolar line, px.
const GUIDED_QUERY_RADIUS_PX: f64 = 16.0;

/// The outcome of one pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairReport {
    pub a: usize,
    pub b: usize,
    /// Descriptor matches that passed the ratio and mutual tests.
    pub putative: usize,
    pub f_inliers: usize,
    /// Inliers of the best homography the verdict's trials found (module docs).
    pub h_inliers: usize,
    pub ransac_trials: usize,
    pub guided_added: usize,
    pub verified: bool,
    /// Why a pair was rejected.
    pub reason: Option<String>,
    /// F with x_b^T F x_a = 0, pixels (zeros where none was found).
    pub fundamental: [[f64; 3]; 3],
    /// Verified matches / putative matches.
    pub inlier_ratio: f64,
    /// Median image distance between the two ends of the putative matches, px.
    #[serde(default)]
    pub median_shift_px: f64,
}

/// Pairs whose putative matches moved less than this (median, px) show the same view: below a
/// pixel of motion no epipolar geometry can be told from another at the inlier threshold.
pub const STILL_PAIR_PX: f64 = 1.0;
/// The start of the reason given to such a pair.
pub const STILL_PAIR_REASON: &str = "the two images show the same view";

/// A 2-D index of one image's keypoints for guided matching.
pub struct KeypointIndex {
    tree: ImmutableKdTree<f64, 2>,
}

impl KeypointIndex {
    pub fn new(kps: &[Keypoint]) -> Self {
        let pts: Vec<[f64; 2]> = kps.iter().map(|k| [k.x as f64, k.y as f64]).collect();
        KeypointIndex {
            tree: ImmutableKdTree::new_from_slice(&pts),
        }
    }

    /// Features within `radius` of `p`.
    pub fn within(&self, p: [f64; 2], radius: f64) -> impl Iterator<Item = usize> + '_ {
        self.tree
            .within_unsorted::<kiddo::SquaredEuclidean>(&p, radius * radius)
            .into_iter()
            .map(|n| n.item as usize)
    }
}

fn correspondences(ka: &[Keypoint], kb: &[Keypoint], m: &[(u32, u32)]) -> Vec<Correspondence> {
    m.iter()
        .map(|&(i, j)| {
            let (p, q) = (&ka[i as usize], &kb[j as usize]);
            Correspondence {
                x1: [p.x as f64, p.y as f64],
                x2: [q.x as f64, q.y as f64],
            }
        })
        .collect()
}

fn to_array(f: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [
        [f[(0, 0)], f[(0, 1)], f[(0, 2)]],
        [f[(1, 0)], f[(1, 1)], f[(1, 2)]],
        [f[(2, 0)], f[(2, 1)], f[(2, 2)]],
    ]
}

/// Everything a pair needs: keypoints, descriptors and B's 2-D index.
pub struct View<'a> {
    pub keypoints: &'a [Keypoint],
    pub descriptors: &'a Descriptors,
    pub index: &'a KeypointIndex,
    pub size: (u32, u32),
}

/// The seed of the pair `index` (its place in the match stage's list) under the base seed
/// `base` (`match.ransac.seed`).
pub fn pair_seed(base: u64, index: usize) -> u64 {
    crate::util::hash::mix(base, index as u64)
}

/// The homography RANSAC's options for a pair of seed `pair_seed`: F's RANSAC with the
/// homography's threshold and a seed of its own.
pub fn homography_options(
    ransac: &RansacOptions,
    threshold_px: f64,
    pair_seed: u64,
) -> RansacOptions {
    RansacOptions {
        threshold: threshold_px,
        seed: pair_seed ^ 0x4,
        ..ransac.clone()
    }
}

/// The inliers of the best homography between `ka` and `kb` over the putative matches, by
/// LO-RANSAC run to its adaptive stop (the verdict's test stops earlier: module docs). What
/// ranks the initial pairs; `options` from [`homography_options`].
pub fn homography_consensus(
    ka: &[Keypoint],
    kb: &[Keypoint],
    putative: &[(u32, u32)],
    options: &RansacOptions,
) -> usize {
    let data = correspondences(ka, kb, putative);
    ransac(&HomographyEstimator::new(&data), &data, options).num_inliers
}

/// Verifies one pair; returns its report and its final matches (i in A, j in B).
pub fn verify_pair(
    a: usize,
    b: usize,
    va: &View,
    vb: &View,
    putative: &[(u32, u32)],
    o: &MatchOptions,
    seed: u64,
) -> (PairReport, Vec<(u32, u32)>) {
    let mut report = PairReport {
        a,
        b,
        putative: putative.len(),
        f_inliers: 0,
        h_inliers: 0,
        ransac_trials: 0,
        guided_added: 0,
        verified: false,
        reason: None,
        fundamental: [[0.0; 3]; 3],
        inlier_ratio: 0.0,
        median_shift_px: 0.0,
    };
    let mut shifts: Vec<f64> = putative
        .iter()
        .map(|&(i, j)| {
            let (p, q) = (&va.keypoints[i as usize], &vb.keypoints[j as usize]);
            ((p.x - q.x) as f64).hypot((p.y - q.y) as f64)
        })
        .collect();
    shifts.sort_by(|x, y| x.total_cmp(y));
    report.median_shift_px = shifts.get(shifts.len() / 2).copied().unwrap_or(0.0);
    if putative.len() < o.min_inliers {
        report.reason = Some(format!(
            "{} putative matches, fewer than {}",
            putative.len(),
            o.min_inliers
        ));
        return (report, Vec::new());
    }
    if report.median_shift_px < STILL_PAIR_PX {
        report.reason = Some(format!(
            "{STILL_PAIR_REASON}: the median feature moved {:.2} px (under {STILL_PAIR_PX} px, the camera did not move)",
            report.median_shift_px
        ));
        return (report, Vec::new());
    }
    let data = correspondences(va.keypoints, vb.keypoints, putative);
    let ropts = RansacOptions {
        seed,
        ..o.ransac.clone()
    };
    let fr = ransac(&FundamentalEstimator::new(&data), &data, &ropts);
    report.f_inliers = fr.num_inliers;
    report.ransac_trials = fr.trials;
    let Some(f) = fr.model else {
        report.reason = Some("no fundamental matrix found".into());
        return (report, Vec::new());
    };
    report.fundamental = to_array(&f);
    if fr.num_inliers < o.min_inliers {
        report.reason = Some(format!(
            "{} epipolar inliers, fewer than {}",
            fr.num_inliers, o.min_inliers
        ));
        return (report, Vec::new());
    }
    let hopts = homography_options(&o.ransac, o.homography_threshold_px, seed);
    let verdict_share = o.homography_ratio * fr.num_inliers as f64 / data.len() as f64;
    let hr = ransac_for_share(
        &HomographyEstimator::new(&data),
        &data,
        &hopts,
        verdict_share,
    );
    report.h_inliers = hr.num_inliers;
    if hr.num_inliers as f64 >= o.homography_ratio * fr.num_inliers as f64 {
        report.reason = Some(format!(
            "a homography explains {} of the {} epipolar inliers: a plane or a pure rotation, whose epipolar geometry is not determined",
            hr.num_inliers, fr.num_inliers
        ));
        return (report, Vec::new());
    }
    let mut matches: Vec<(u32, u32)> = putative
        .iter()
        .zip(&fr.inliers)
        .filter(|(_, ok)| **ok)
        .map(|(m, _)| *m)
        .collect();
    if o.guided {
        let added = guided(va, vb, &f, &mut matches, o);
        report.guided_added = added;
    }
    report.verified = true;
    report.inlier_ratio = matches.len() as f64 / putative.len() as f64;
    (report, matches)
}

/// Adds matches near the epipolar lines; returns how many.
fn guided(
    va: &View,
    vb: &View,
    f: &Matrix3<f64>,
    matches: &mut Vec<(u32, u32)>,
    o: &MatchOptions,
) -> usize {
    let mut used_a = vec![false; va.keypoints.len()];
    let mut used_b = vec![false; vb.keypoints.len()];
    for &(i, j) in matches.iter() {
        used_a[i as usize] = true;
        used_b[j as usize] = true;
    }
    let (w, h) = (vb.size.0 as f64, vb.size.1 as f64);
    let step = GUIDED_QUERY_RADIUS_PX * std::f64::consts::SQRT_2;
    let ratio2 = (o.guided_ratio * o.guided_ratio) as f32;
    // Best claim on each feature of B: (distance^2, i).
    let mut claims: Vec<Option<(f32, u32)>> = vec![None; vb.keypoints.len()];
    let mut candidates = Vec::new();
    for (i, kp) in va.keypoints.iter().enumerate() {
        if used_a[i] {
            continue;
        }
        let l = f * Vector3::new(kp.x as f64, kp.y as f64, 1.0);
        let norm = (l.x * l.x + l.y * l.y).sqrt();
        if norm < 1e-12 {
            continue;
        }
        let l = l / norm;
        // The line's segment inside the image: parameterise by its foot point and direction.
        let foot = [-l.x * l.z, -l.y * l.z];
        let dir = [-l.y, l.x];
        let half = (w * w + h * h).sqrt();
        candidates.clear();
        let mut t = -half;
        while t <= half {
            let p = [foot[0] + dir[0] * t, foot[1] + dir[1] * t];
            if p[0] >= -GUIDED_QUERY_RADIUS_PX
                && p[1] >= -GUIDED_QUERY_RADIUS_PX
                && p[0] <= w + GUIDED_QUERY_RADIUS_PX
                && p[1] <= h + GUIDED_QUERY_RADIUS_PX
            {
                for j in vb.index.within(p, GUIDED_QUERY_RADIUS_PX) {
                    let q = &vb.keypoints[j];
                    let d = (l.x * q.x as f64 + l.y * q.y as f64 + l.z).abs();
                    if !used_b[j] && d <= o.guided_distance_px && !candidates.contains(&j) {
                        candidates.push(j);
                    }
                }
            }
            t += step;
        }
        if candidates.is_empty() {
            continue;
        }
        let (mut d1, mut d2, mut best) = (f32::INFINITY, f32::INFINITY, 0usize);
        for &j in &candidates {
            let s = va.descriptors.similarity(i, vb.descriptors, j);
            let d = (2.0 - 2.0 * s).max(0.0);
            if d < d1 {
                d2 = d1;
                d1 = d;
                best = j;
            } else if d < d2 {
                d2 = d;
            }
        }
        if d1 > (o.guided_max_distance * o.guided_max_distance) as f32
            || (d2.is_finite() && d1 >= ratio2 * d2)
        {
            continue;
        }
        let c = Correspondence {
            x1: [kp.x as f64, kp.y as f64],
            x2: [vb.keypoints[best].x as f64, vb.keypoints[best].y as f64],
        };
        if sampson(f, &c) > o.ransac.threshold * o.ransac.threshold {
            continue;
        }
        match claims[best] {
            Some((d, _)) if d <= d1 => {}
            _ => claims[best] = Some((d1, i as u32)),
        }
    }
    let before = matches.len();
    for (j, c) in claims.iter().enumerate() {
        if let Some((_, i)) = c {
            matches.push((*i, j as u32));
        }
    }
    matches.sort_unstable();
    matches.len() - before
}

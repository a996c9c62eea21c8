//! Two-view epipolar initialisation of the projective reconstruction.
//!
//! - [`rank_pairs`]: the candidate initial pairs, best first. A pair's score is the tracks
//!   seen in both images times how badly a homography explains it (1 - h_inliers / f_inliers:
//!   a baseline with parallax, not a plane or a pure rotation), times how well its two images
//!   are connected to the rest of the sequence (the share of the other views that share tracks
//!   with either image): a pair that sees many points but only a corner of the sequence grows a
//!   model that stalls, as COLMAP's FindInitialImagePair starts from well connected images.
//!   The homography's inliers come from a RANSAC of its own per pair (the dearest term), so
//!   they are counted only for the pairs that can still rank among the best kept: the score
//!   is at most common tracks x connectivity (h_inliers >= 0), and once the k-th best score
//!   counted exceeds the next pair's bound, no pair left can enter the first k. The first k
//!   are those of the ranking with every pair counted, in the same order.
//! - [`two_view`]: F by LO-RANSAC (7/8-point) on the refined track positions, the canonical
//!   cameras P1 = [I | 0], P2 = [[e']x F | e'] (H&Z result 9.14) and the tracks triangulated
//!   (linear, then the reprojection error of each point minimised); the frame is projective,
//!   so no cheirality test applies.

use nalgebra::{Matrix3, Matrix3x4, Vector4};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::estimators::fundamental::FundamentalEstimator;
use crate::estimators::ransac::{ransac, RansacOptions};
use crate::estimators::Correspondence;

use super::{reprojection_errors, triangulate, two_view as canonical_cameras, Track};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InitOptions {
    /// RANSAC of F on the tracks of the pair (Sampson distance, px).
    pub ransac: RansacOptions,
    /// Largest reprojection error of an initial point, px.
    pub max_reprojection_px: f64,
    /// Fewest initial points.
    pub min_points: usize,
}

impl Default for InitOptions {
    fn default() -> Self {
        InitOptions {
            ransac: RansacOptions {
                threshold: 2.0,
                ..Default::default()
            },
            max_reprojection_px: 3.0,
            min_points: 50,
        }
    }
}

impl InitOptions {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.max_reprojection_px > 0.0) || !(self.ransac.threshold > 0.0) {
            return Err(
                "init.max_reprojection_px and init.ransac.threshold must be positive".into(),
            );
        }
        if self.min_points < 8 {
            return Err("init.min_points must be at least 8 (the 8-point algorithm)".into());
        }
        self.ransac.validate("init.ransac")
    }
}

/// A verified pair as the match stage reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VerifiedPair {
    pub a: usize,
    pub b: usize,
    pub f_inliers: usize,
}

/// Pairs whose homography inliers are counted at a time (in parallel), in the order of their
/// bounds: a whole number of batches is counted, so the pairs counted do not depend on the
/// threads.
const RANK_BATCH: usize = 8;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairCandidate {
    pub a: usize,
    pub b: usize,
    pub common_tracks: usize,
    pub homography_share: f64,
    /// Share of the other views that share a track with a or b.
    #[serde(default)]
    pub connectivity: f64,
    pub score: f64,
}

/// The best `keep` candidate initial pairs, best first (ties by image index), as a ranking of
/// every pair would give them; `h_inliers(k)` counts the inliers of a homography of
/// `pairs[k]`, and is called only for the pairs that can rank among the first `keep` (module
/// docs). Two views count as linked when they share at least `min_shared` tracks (what a
/// resection needs).
pub fn rank_pairs(
    pairs: &[VerifiedPair],
    tracks: &[Track],
    n_images: usize,
    min_shared: usize,
    keep: usize,
    h_inliers: &(dyn Fn(usize) -> usize + Sync),
) -> Vec<PairCandidate> {
    if keep == 0 {
        return Vec::new();
    }
    let mut common = std::collections::HashMap::<(usize, usize), usize>::new();
    for t in tracks {
        for (x, oa) in t.iter().enumerate() {
            for ob in &t[x + 1..] {
                let (a, b) = (oa.image.min(ob.image), oa.image.max(ob.image));
                *common.entry((a, b)).or_default() += 1;
            }
        }
    }
    // Which views share a track with each view.
    let mut linked = vec![vec![false; n_images]; n_images];
    for (&(a, b), &c) in &common {
        if c >= min_shared.max(1) && a < n_images && b < n_images {
            linked[a][b] = true;
            linked[b][a] = true;
        }
    }
    let others = n_images.saturating_sub(2).max(1) as f64;
    // Each pair with its homography share unknown yet, and its score's bound c x reach.
    let mut bounded: Vec<(usize, PairCandidate)> = pairs
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let c = common
                .get(&(p.a.min(p.b), p.a.max(p.b)))
                .copied()
                .unwrap_or(0);
            let reach = (0..n_images)
                .filter(|&k| k != p.a && k != p.b)
                .filter(|&k| {
                    linked.get(p.a).is_some_and(|l| l[k]) || linked.get(p.b).is_some_and(|l| l[k])
                })
                .count() as f64
                / others;
            let bound = PairCandidate {
                a: p.a,
                b: p.b,
                common_tracks: c,
                homography_share: 0.0,
                connectivity: reach,
                score: c as f64 * reach,
            };
            (k, bound)
        })
        .collect();
    let order = |x: &PairCandidate, y: &PairCandidate| {
        y.score
            .total_cmp(&x.score)
            .then((x.a, x.b).cmp(&(y.a, y.b)))
    };
    bounded.sort_by(|x, y| order(&x.1, &y.1));
    let mut ranked: Vec<PairCandidate> = Vec::new();
    for batch in bounded.chunks(RANK_BATCH) {
        // The k-th best score counted so far; a pair whose bound is below it cannot enter.
        if ranked.len() >= keep && batch[0].1.score < ranked[keep - 1].score {
            break;
        }
        let counted: Vec<PairCandidate> = batch
            .par_iter()
            .map(|(k, bound)| {
                let h = h_inliers(*k) as f64 / pairs[*k].f_inliers.max(1) as f64;
                let c = bound.common_tracks as f64;
                PairCandidate {
                    homography_share: h,
                    // c (1 - h) reach is at most c reach: rounding is monotone.
                    score: c * (1.0 - h).max(0.0) * bound.connectivity,
                    ..bound.clone()
                }
            })
            .collect();
        ranked.extend(counted);
        ranked.sort_by(order);
    }
    tracing::debug!(target: "armcal::init", counted = ranked.len(), pairs = pairs.len(), "homographies counted for the ranking");
    ranked.truncate(keep);
    ranked
}

/// The two-view reconstruction a model grows from.
#[derive(Debug, Clone, PartialEq)]
pub struct TwoView {
    pub a: usize,
    pub b: usize,
    /// x_b^T F x_a = 0, pixels.
    pub fundamental: Matrix3<f64>,
    pub cameras: [Matrix3x4<f64>; 2],
    pub f_inliers: usize,
    /// (track, S).
    pub points: Vec<(usize, Vector4<f64>)>,
    pub rms_px: f64,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the pair gives only {points} points (need {need})")]
pub struct TooFewPoints {
    pub points: usize,
    pub need: usize,
}

/// The canonical two-view reconstruction of images `a` and `b` from the tracks they share.
pub fn two_view(
    tracks: &[Track],
    a: usize,
    b: usize,
    o: &InitOptions,
) -> Result<TwoView, TooFewPoints> {
    let mut corr = Vec::new();
    let mut ids = Vec::new();
    for (tid, t) in tracks.iter().enumerate() {
        let pa = t.iter().find(|o| o.image == a);
        let pb = t.iter().find(|o| o.image == b);
        if let (Some(pa), Some(pb)) = (pa, pb) {
            corr.push(Correspondence { x1: pa.x, x2: pb.x });
            ids.push(tid);
        }
    }
    let none = TooFewPoints {
        points: 0,
        need: o.min_points,
    };
    if corr.len() < o.min_points {
        return Err(TooFewPoints {
            points: corr.len(),
            need: o.min_points,
        });
    }
    let fr = ransac(&FundamentalEstimator::new(&corr), &corr, &o.ransac);
    let f = fr.model.ok_or(none)?;
    let (p1, p2) = canonical_cameras(&f);
    let t2 = o.max_reprojection_px * o.max_reprojection_px;
    let mut points = Vec::new();
    let mut sq = 0.0;
    for ((c, tid), inl) in corr.iter().zip(&ids).zip(&fr.inliers) {
        if !*inl {
            continue;
        }
        let Some(s) = triangulate(&[&p1, &p2], &[c.x1, c.x2]) else {
            continue;
        };
        let e = reprojection_errors(&[&p1, &p2], &[c.x1, c.x2], &s);
        if e.iter().all(|v| *v <= t2) {
            sq += e[0] + e[1];
            points.push((*tid, s));
        }
    }
    if points.len() < o.min_points {
        return Err(TooFewPoints {
            points: points.len(),
            need: o.min_points,
        });
    }
    let rms_px = (sq / (2 * points.len()) as f64).sqrt();
    Ok(TwoView {
        a,
        b,
        fundamental: f,
        cameras: [p1, p2],
        f_inliers: fr.num_inliers,
        points,
        rms_px,
    })
}

/// Why the two-view initialisation found no start.
#[derive(Debug, thiserror::Error)]
pub enum InitError {
    #[error("no verified image pair shares {need} tracks (best: {best}); {cause}")]
    NoPair {
        need: usize,
        best: usize,
        cause: String,
    },
    #[error("the initial pair {a} / {b} gives only {points} points (need {need}); the scene may be planar or the pair a pure rotation")]
    TooFewPoints {
        a: String,
        b: String,
        points: usize,
        need: usize,
    },
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::projective::TrackObs;

    fn pair(a: usize, b: usize) -> VerifiedPair {
        VerifiedPair {
            a,
            b,
            f_inliers: 100,
        }
    }

    fn track(images: &[usize]) -> Track {
        images
            .iter()
            .map(|&i| TrackObs {
                image: i,
                feature: 0,
                x: [0.0, 0.0],
            })
            .collect()
    }

    /// A pair that sees the most points but links to nothing else loses to a pair in the
    /// well connected part of the sequence.
    #[test]
    fn an_isolated_pair_ranks_below_a_connected_one() {
        let mut tracks = Vec::new();
        for _ in 0..100 {
            tracks.push(track(&[0, 1])); // 0-1: many points, no other view
        }
        for _ in 0..60 {
            tracks.push(track(&[2, 3, 4, 5]));
        }
        let ranked = rank_pairs(&[pair(0, 1), pair(2, 3)], &tracks, 6, 20, 10, &|_| 10);
        assert_eq!((ranked[0].a, ranked[0].b), (2, 3));
        assert_eq!(ranked[1].connectivity, 0.0);
        assert!((ranked[0].connectivity - 0.5).abs() < 1e-12);
        assert!((ranked[0].score - 60.0 * 0.9 * 0.5).abs() < 1e-9);
    }

    /// The first k of the bounded ranking are the full ranking's first k, bit for bit and in
    /// order, with the homographies of fewer pairs counted: 30 views in a chain, the pairs of
    /// neighbours and next neighbours, tracks of 2 to 5 views, homography shares spread over
    /// [0, 0.9] (some pairs' shares make ties of bounds irrelevant, some reorder them).
    #[test]
    fn the_bounded_ranking_is_the_full_rankings_head() {
        use std::sync::atomic::{AtomicUsize, Ordering};
        let n = 30;
        let u = crate::util::hash::unit;
        let mut tracks = Vec::new();
        for t in 0..3000u64 {
            let start = (u(t, 1) * (n - 1) as f64) as usize;
            let len = 2 + (u(t, 2) * 4.0) as usize;
            let views: Vec<usize> = (start..(start + len).min(n)).collect();
            if views.len() >= 2 {
                tracks.push(track(&views));
            }
        }
        let pairs: Vec<VerifiedPair> = (0..n)
            .flat_map(|a| [(a, a + 1), (a, a + 2)])
            .filter(|&(_, b)| b < n)
            .map(|(a, b)| pair(a, b))
            .collect();
        let h = |k: usize| (u(k as u64, 3) * 90.0) as usize;
        let full = rank_pairs(&pairs, &tracks, n, 20, pairs.len(), &h);
        assert_eq!(full.len(), pairs.len());
        for keep in [1, 3, 10] {
            let calls = AtomicUsize::new(0);
            let counted = |k: usize| {
                calls.fetch_add(1, Ordering::Relaxed);
                h(k)
            };
            let head = rank_pairs(&pairs, &tracks, n, 20, keep, &counted);
            assert_eq!(head, full[..keep].to_vec(), "keep {keep}");
            let calls = calls.load(Ordering::Relaxed);
            assert!(
                calls < pairs.len(),
                "keep {keep}: {calls} of {} pairs counted",
                pairs.len()
            );
        }
    }
}

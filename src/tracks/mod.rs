//! Stage 3, tracks: the verified pairwise matches joined into tracks, each a set of features
//! (at most one per image) that see one scene point.
//!
//! SIFT reports a keypoint once per dominant orientation, so one image point can be several
//! features at the same position; they are one node here (the lowest index represents them),
//! or every track through them would look like a conflict.
//!
//! Union-find over (image, feature) nodes joins every verified match. A wrong match can merge
//! two tracks so that one image holds two of its features; such a conflict is resolved by
//! keeping, in each image where it occurs, the feature with the most matches inside the track
//! and cutting the others loose, then joining again; a track still in conflict after
//! [`MAX_SPLIT_ROUNDS`] rounds is dropped.

pub mod refine;

use serde::{Deserialize, Serialize};

pub use refine::RefineOptions;

/// One observation of a track: the feature `feature` of image `image`, at `x` (px, distorted,
/// refined).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackObs {
    pub image: usize,
    pub feature: u32,
    pub x: [f64; 2],
}

/// A track: the observations of one scene point, at most one per image, sorted by image.
pub type Track = Vec<TrackObs>;

/// What the sub-pixel refinement of every track gave ([`refine_tracks`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RefinedTracks {
    /// The tracks with their kept observations, at least `min_length` long.
    pub tracks: Vec<Track>,
    /// Observations dropped (mismatches, and those the alignment could not improve unless
    /// kept).
    pub dropped: usize,
    /// Observations kept unimproved at their SIFT position.
    pub unimproved: usize,
    /// `dropped`, by reason.
    pub drops: RefineDrops,
    /// The images' blur the alignment matched resolutions with, px.
    pub image_blur: BlurEstimate,
}

/// The refinement's dropped observations by reason: where a thin front end loses its tracks.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RefineDrops {
    /// Aligned, but the patch does not correlate with the reference's (`refine.min_ncc`): a
    /// wrong match, or a patch that changes with the viewpoint (an edge over a background).
    pub mismatch: usize,
    /// Not aligned: a flat or clipped patch, no convergence, or a move beyond
    /// `refine.max_shift_px` (dropped unless `refine.keep_unimproved`).
    pub unaligned: usize,
    /// Kept by the alignment, but in a track left shorter than `min_length` (or without a
    /// reference), which goes as a whole.
    pub short_track: usize,
}

/// The images' blur ([`estimate_image_blur`]), or the option's value where it was not
/// estimated.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct BlurEstimate {
    /// The blur used, px (a Gaussian's sigma).
    pub sigma_px: f64,
    /// Whether it was estimated (false: the option's value).
    pub estimated: bool,
    /// Observation pairs the estimate used (the most any two neighbouring blurs both aligned).
    pub pairs: usize,
    /// Each blur tried, px, with its score: the pairs' mean correlation under it less that
    /// under the first, summed from blur to blur over the pairs both align.
    pub candidates: Vec<(f64, f64)>,
}

/// Blurs tried by [`estimate_image_blur`], px: a factor sqrt 2 apart, from a sharp sensor
/// (0.25) to a soft lens (2.8).
const BLUR_CANDIDATES_PX: [f64; 8] = [0.25, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0, 2.8];
/// Scale ratio between an observation and its reference from which a pair tells blurs apart
/// (at 1.25 the matching blur is 0.75 of the image's).
const BLUR_MIN_SCALE_RATIO: f32 = 1.25;
/// Pairs the estimate uses at most (spread evenly over the tracks), and needs at least.
const BLUR_MAX_PAIRS: usize = 400;
const BLUR_MIN_PAIRS: usize = 30;

/// Rounds of conflict splitting before conflicting tracks are dropped.
pub const MAX_SPLIT_ROUNDS: usize = 4;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackOptions {
    /// Shortest track kept (observations).
    pub min_length: usize,
    /// Images in fewer tracks than this are named in the statistics and warned about.
    pub warn_below: usize,
    /// Sub-pixel refinement of the positions by patch alignment.
    pub refine: RefineOptions,
    /// Largest Sampson distance (px) between two observations of a track in a pair whose F
    /// was verified; the observation in most violations is removed until none remains
    /// (0: no check). It catches wrong merges that no single match showed.
    pub max_epipolar_px: f64,
}

impl Default for TrackOptions {
    fn default() -> Self {
        TrackOptions {
            min_length: 2,
            warn_below: 50,
            refine: RefineOptions::default(),
            max_epipolar_px: 1.0,
        }
    }
}

impl TrackOptions {
    pub fn validate(&self) -> Result<(), String> {
        if self.min_length < 2 {
            return Err("tracks.min_length must be at least 2 (a point needs two views)".into());
        }
        if !(self.max_epipolar_px >= 0.0 && self.max_epipolar_px.is_finite()) {
            return Err("tracks.max_epipolar_px must be a number >= 0 (0: no check)".into());
        }
        self.refine.validate()
    }
}

/// A verified match between feature `fa` of image `a` and feature `fb` of image `b`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    pub a: u32,
    pub fa: u32,
    pub b: u32,
    pub fb: u32,
}

/// Tracks as (image, feature) observations, each track's sorted by image.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TrackSet {
    pub tracks: Vec<Vec<(u32, u32)>>,
    /// Tracks split because two of their features fell in one image.
    pub split: usize,
    /// Features cut loose by the splitting.
    pub features_cut: usize,
    /// Tracks dropped because splitting did not resolve them.
    pub dropped: usize,
}

struct UnionFind {
    parent: Vec<u32>,
}

impl UnionFind {
    fn new(n: usize) -> Self {
        UnionFind {
            parent: (0..n as u32).collect(),
        }
    }
    fn find(&mut self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            let p = self.parent[x as usize];
            self.parent[x as usize] = self.parent[p as usize];
            x = p;
        }
        x
    }
    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        // The smaller root wins: the result does not depend on the order of the matches.
        if ra < rb {
            self.parent[rb as usize] = ra;
        } else if rb < ra {
            self.parent[ra as usize] = rb;
        }
    }
}

/// For each feature of an image, the lowest-index feature at the same position.
fn representatives(positions: &[[f32; 2]]) -> Vec<u32> {
    let mut first: std::collections::HashMap<(u32, u32), u32> = std::collections::HashMap::new();
    positions
        .iter()
        .enumerate()
        .map(|(i, p)| {
            *first
                .entry((p[0].to_bits(), p[1].to_bits()))
                .or_insert(i as u32)
        })
        .collect()
}

/// Builds the tracks; `positions[i]` holds the keypoint positions of image i.
pub fn build_tracks(
    positions: &[Vec<[f32; 2]>],
    matches: &[Match],
    options: &TrackOptions,
) -> TrackSet {
    let mut offset = Vec::with_capacity(positions.len() + 1);
    offset.push(0u32);
    for p in positions {
        offset.push(offset[offset.len() - 1] + p.len() as u32);
    }
    let total = offset[positions.len()] as usize;
    let reps: Vec<Vec<u32>> = positions.iter().map(|p| representatives(p)).collect();
    let image_of = |node: u32| -> u32 { (offset.partition_point(|&o| o <= node) - 1) as u32 };
    let mut edges: Vec<(u32, u32)> = matches
        .iter()
        .map(|m| {
            (
                offset[m.a as usize] + reps[m.a as usize][m.fa as usize],
                offset[m.b as usize] + reps[m.b as usize][m.fb as usize],
            )
        })
        .collect();
    edges.sort_unstable();
    edges.dedup();
    let mut alive = vec![true; total];
    let mut result = TrackSet::default();
    let mut split_tracks = std::collections::HashSet::new();
    for round in 0..=MAX_SPLIT_ROUNDS {
        let mut uf = UnionFind::new(total);
        let mut degree = vec![0u32; total];
        for &(x, y) in &edges {
            if alive[x as usize] && alive[y as usize] {
                uf.union(x, y);
                degree[x as usize] += 1;
                degree[y as usize] += 1;
            }
        }
        // Group the matched nodes by root.
        let mut members: std::collections::BTreeMap<u32, Vec<u32>> =
            std::collections::BTreeMap::new();
        for node in 0..total as u32 {
            if alive[node as usize] && degree[node as usize] > 0 {
                members.entry(uf.find(node)).or_default().push(node);
            }
        }
        let mut conflicts = 0;
        let mut tracks = Vec::new();
        for (root, nodes) in members {
            let mut obs: Vec<(u32, u32, u32)> = nodes
                .iter()
                .map(|&n| (image_of(n), n, degree[n as usize]))
                .collect();
            obs.sort_unstable();
            let conflicted = obs.windows(2).any(|w| w[0].0 == w[1].0);
            if !conflicted {
                tracks.push(
                    obs.iter()
                        .map(|&(img, n, _)| (img, n - offset[img as usize]))
                        .collect::<Vec<_>>(),
                );
                continue;
            }
            conflicts += 1;
            if round == MAX_SPLIT_ROUNDS {
                result.dropped += 1;
                continue;
            }
            split_tracks.insert(root);
            // In each image of the conflict keep the best-connected feature (lowest id on ties).
            let mut k = 0;
            while k < obs.len() {
                let mut e = k;
                while e < obs.len() && obs[e].0 == obs[k].0 {
                    e += 1;
                }
                if e - k > 1 {
                    let keep = obs[k..e]
                        .iter()
                        .max_by(|a, b| a.2.cmp(&b.2).then(b.1.cmp(&a.1)))
                        .map(|o| o.1);
                    for o in &obs[k..e] {
                        if Some(o.1) != keep {
                            alive[o.1 as usize] = false;
                            result.features_cut += 1;
                        }
                    }
                }
                k = e;
            }
        }
        if conflicts == 0 || round == MAX_SPLIT_ROUNDS {
            result.tracks = tracks
                .into_iter()
                .filter(|t| t.len() >= options.min_length)
                .collect();
            break;
        }
    }
    result.split = split_tracks.len();
    result
}

/// The rotations to try between an observation's keypoint angles and its reference's
/// (within 5 deg counts as one).
fn candidate_rotations(angles: &[f32], ref_angles: &[f32]) -> Vec<f32> {
    let mut rotations: Vec<f32> = Vec::new();
    for a in angles {
        for b in ref_angles {
            let d = (a - b).rem_euclid(360.0);
            if !rotations
                .iter()
                .any(|r| ((r - d + 180.0).rem_euclid(360.0) - 180.0).abs() < 5.0)
            {
                rotations.push(d);
            }
        }
    }
    rotations
}

/// The orientations of all keypoints at each position, per image (SIFT gives a position one
/// keypoint per dominant orientation).
fn keypoint_orientations(
    keypoints: &[Vec<crate::features::Keypoint>],
) -> Vec<std::collections::HashMap<(u32, u32), Vec<f32>>> {
    use rayon::prelude::*;
    keypoints
        .par_iter()
        .map(|kps| {
            let mut m: std::collections::HashMap<(u32, u32), Vec<f32>> =
                std::collections::HashMap::new();
            for k in kps {
                m.entry((k.x.to_bits(), k.y.to_bits()))
                    .or_default()
                    .push(k.angle);
            }
            m
        })
        .collect()
}

/// The orientations of observation `o`'s keypoint position ([`keypoint_orientations`]).
fn angles_of(
    orientations: &[std::collections::HashMap<(u32, u32), Vec<f32>>],
    keypoints: &[Vec<crate::features::Keypoint>],
    o: &(u32, u32),
) -> Vec<f32> {
    let k = &keypoints[o.0 as usize][o.1 as usize];
    orientations[o.0 as usize]
        .get(&(k.x.to_bits(), k.y.to_bits()))
        .cloned()
        .unwrap_or_else(|| vec![k.angle])
}

/// A track's reference: its finest-scale observation; ties go to the lowest image.
fn reference_of<'a>(
    track: &'a [(u32, u32)],
    keypoints: &[Vec<crate::features::Keypoint>],
) -> Option<&'a (u32, u32)> {
    let kp = |o: &(u32, u32)| &keypoints[o.0 as usize][o.1 as usize];
    track
        .iter()
        .min_by(|a, b| kp(a).size.total_cmp(&kp(b).size).then(a.0.cmp(&b.0)))
}

/// Estimates the images' blur (px, a Gaussian's sigma) from the tracks: two views of a patch
/// at scales s apart differ, once warped, by a blur of sigma sqrt(s^2 - 1) besides the
/// motion, and the alignment removes that only with the right sigma ([`refine`]). Under a
/// wrong one the warped patches still differ (too sharp or too soft), so the sigma under
/// which they correlate best is the images' own. Each track gives at most one pair (its
/// reference and the observation seen largest against it, at a scale ratio of at least
/// 1.25), at most 400 spread over the tracks; each blur of [`BLUR_CANDIDATES_PX`] aligns all
/// of them, each is scored against the next by the mean change of correlation over the pairs
/// both align, and the best blur is refined by a parabola through its neighbours' scores (in
/// log sigma). Where fewer than 30 pairs qualify (a sequence without depth changes needs no
/// matching), the option's value is kept. Deterministic: the pairs and their order do not
/// depend on the threads.
pub fn estimate_image_blur(
    tracks: &[Vec<(u32, u32)>],
    keypoints: &[Vec<crate::features::Keypoint>],
    images: &[refine::Image],
    options: &RefineOptions,
) -> BlurEstimate {
    let orientations = keypoint_orientations(keypoints);
    estimate_image_blur_with(tracks, keypoints, &orientations, images, options)
}

/// [`estimate_image_blur`] with the keypoints' orientations ([`keypoint_orientations`])
/// already gathered.
fn estimate_image_blur_with(
    tracks: &[Vec<(u32, u32)>],
    keypoints: &[Vec<crate::features::Keypoint>],
    orientations: &[std::collections::HashMap<(u32, u32), Vec<f32>>],
    images: &[refine::Image],
    options: &RefineOptions,
) -> BlurEstimate {
    use rayon::prelude::*;
    let fallback = BlurEstimate {
        sigma_px: options.image_blur_px,
        estimated: false,
        pairs: 0,
        candidates: Vec::new(),
    };
    if !options.enabled || !options.estimate_image_blur || images.is_empty() {
        return fallback;
    }
    let kp = |o: &(u32, u32)| &keypoints[o.0 as usize][o.1 as usize];
    let candidates: Vec<((u32, u32), (u32, u32))> = tracks
        .iter()
        .filter_map(|t| {
            let r = reference_of(t, keypoints)?;
            let o = t
                .iter()
                .filter(|o| *o != r)
                .max_by(|a, b| kp(a).size.total_cmp(&kp(b).size).then(b.0.cmp(&a.0)))?;
            (kp(o).size >= BLUR_MIN_SCALE_RATIO * kp(r).size).then_some((*r, *o))
        })
        .collect();
    if candidates.len() < BLUR_MIN_PAIRS {
        return BlurEstimate {
            pairs: candidates.len(),
            ..fallback
        };
    }
    let stride = candidates.len().div_ceil(BLUR_MAX_PAIRS);
    let pairs: Vec<_> = candidates.iter().step_by(stride).collect();
    let angles = |o: &(u32, u32)| angles_of(orientations, keypoints, o);
    // Every converged alignment reports its correlation (none is called a mismatch here).
    let probe = RefineOptions {
        min_ncc: -1.0,
        ..options.clone()
    };
    let ncc: Vec<Vec<Option<f64>>> = pairs
        .par_iter()
        .map(|(r, o)| {
            let rotations = candidate_rotations(&angles(o), &angles(r));
            BLUR_CANDIDATES_PX
                .iter()
                .map(|&sigma| {
                    let o_sigma = RefineOptions {
                        image_blur_px: sigma,
                        ..probe.clone()
                    };
                    match refine::align_any(
                        &images[r.0 as usize],
                        kp(r),
                        &images[o.0 as usize],
                        kp(o),
                        &rotations,
                        &o_sigma,
                    ) {
                        refine::Alignment::Refined { matched_ncc, .. } => Some(matched_ncc),
                        _ => None,
                    }
                })
                .collect()
        })
        .collect();
    // Each blur against the next on the pairs both align: a pair that only one of them aligns
    // says nothing of which makes the views alike (a strong blur flattens fine texture until
    // its alignment stops converging), so the scores are the running sums of those mean
    // differences, up to the first step with fewer than BLUR_MIN_PAIRS pairs in common.
    let mut scores = vec![0.0f64];
    let mut pairs_used = 0;
    for c in 1..BLUR_CANDIDATES_PX.len() {
        let both: Vec<f64> = ncc
            .iter()
            .filter_map(|row| Some(row[c]? - row[c - 1]?))
            .collect();
        if both.len() < BLUR_MIN_PAIRS {
            break;
        }
        pairs_used = pairs_used.max(both.len());
        let last = scores[c - 1];
        scores.push(last + both.iter().sum::<f64>() / both.len() as f64);
    }
    if scores.len() < 2 {
        return BlurEstimate {
            pairs: pairs_used,
            ..fallback
        };
    }
    let best = scores
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(i, _)| i);
    let log = |i: usize| BLUR_CANDIDATES_PX[i].ln();
    let sigma = if best == 0 || best + 1 == scores.len() {
        BLUR_CANDIDATES_PX[best]
    } else {
        // The vertex of the parabola through the three scores, on a uniform grid in log sigma.
        let (a, b, c) = (scores[best - 1], scores[best], scores[best + 1]);
        let curvature = a - 2.0 * b + c;
        let offset = if curvature < 0.0 {
            0.5 * (a - c) / curvature
        } else {
            0.0
        };
        (log(best) + offset.clamp(-0.5, 0.5) * (log(best + 1) - log(best))).exp()
    };
    BlurEstimate {
        sigma_px: sigma,
        estimated: true,
        pairs: pairs_used,
        candidates: BLUR_CANDIDATES_PX.iter().copied().zip(scores).collect(),
    }
}

/// Refines the positions of every track (see [`refine`]): `keypoints[i]` are image i's
/// keypoints, `images[i]` the image. Returns, per track, the kept observations with their
/// refined positions (the SIFT position where the alignment could not improve it), with the
/// number of observations dropped and the number kept unimproved.
pub fn refine_tracks(
    tracks: &[Vec<(u32, u32)>],
    keypoints: &[Vec<crate::features::Keypoint>],
    images: &[refine::Image],
    options: &TrackOptions,
) -> RefinedTracks {
    use rayon::prelude::*;
    let orientations = keypoint_orientations(keypoints);
    let image_blur =
        estimate_image_blur_with(tracks, keypoints, &orientations, images, &options.refine);
    let refine_options = RefineOptions {
        image_blur_px: image_blur.sigma_px,
        ..options.refine.clone()
    };
    let angles = |o: &(u32, u32)| angles_of(&orientations, keypoints, o);
    let unimproved = std::sync::atomic::AtomicUsize::new(0);
    let (mismatch, unaligned) = (
        std::sync::atomic::AtomicUsize::new(0),
        std::sync::atomic::AtomicUsize::new(0),
    );
    let count = |c: &std::sync::atomic::AtomicUsize| {
        c.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    };
    let obs = |o: &(u32, u32), x: [f64; 2]| TrackObs {
        image: o.0 as usize,
        feature: o.1,
        x,
    };
    let refined: Vec<Track> = tracks
        .par_iter()
        .map(|t| {
            let kp = |o: &(u32, u32)| &keypoints[o.0 as usize][o.1 as usize];
            let position = |o: &(u32, u32)| [kp(o).x as f64, kp(o).y as f64];
            if !options.refine.enabled {
                return t.iter().map(|o| obs(o, position(o))).collect();
            }
            let Some(r) = reference_of(t, keypoints) else {
                return Vec::new();
            };
            let reference = kp(r);
            let ref_angles = angles(r);
            let mut out: Track = t
                .iter()
                .filter_map(|o| {
                    if o == r {
                        return Some(obs(o, position(o)));
                    }
                    let rotations = candidate_rotations(&angles(o), &ref_angles);
                    match refine::align_any(
                        &images[r.0 as usize],
                        reference,
                        &images[o.0 as usize],
                        kp(o),
                        &rotations,
                        &refine_options,
                    ) {
                        refine::Alignment::Refined { position, .. } => Some(obs(o, position)),
                        refine::Alignment::Unimproved if options.refine.keep_unimproved => {
                            unimproved.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                            Some(obs(o, position(o)))
                        }
                        refine::Alignment::Unimproved => {
                            count(&unaligned);
                            None
                        }
                        refine::Alignment::Mismatch => {
                            count(&mismatch);
                            None
                        }
                    }
                })
                .collect();
            if out.len() < options.min_length.max(2) {
                out.clear();
            }
            out
        })
        .collect();
    let kept: usize = refined.iter().map(|t| t.len()).sum();
    let total: usize = tracks.iter().map(|t| t.len()).sum();
    let (mismatch, unaligned) = (mismatch.into_inner(), unaligned.into_inner());
    RefinedTracks {
        tracks: refined.into_iter().filter(|t| !t.is_empty()).collect(),
        dropped: total - kept,
        unimproved: unimproved.into_inner(),
        drops: RefineDrops {
            mismatch,
            unaligned,
            short_track: (total - kept).saturating_sub(mismatch + unaligned),
        },
        image_blur,
    }
}

/// A sequence's tracks, built, refined and filtered, and what each step removed.
pub struct SequenceTracks {
    pub tracks: Vec<Track>,
    /// [`build_tracks`]'s counts.
    pub split: usize,
    pub features_cut: usize,
    pub dropped: usize,
    /// [`refine_tracks`]'s counts.
    pub refine_dropped: usize,
    pub refine_unimproved: usize,
    pub refine_drops: RefineDrops,
    pub image_blur: BlurEstimate,
    /// Observations [`epipolar_filter`] removed.
    pub epipolar_removed: usize,
}

/// The tracks of a sequence: the verified matches joined ([`build_tracks`]), each observation
/// aligned to its track's reference ([`refine_tracks`]; `images` empty where the refinement
/// is off), and observations off a verified pair's epipolar line removed
/// ([`epipolar_filter`], `fundamental` of an image pair).
pub fn track_sequence(
    keypoints: &[Vec<crate::features::Keypoint>],
    matches: &[Match],
    images: &[refine::Image],
    fundamental: &(dyn Fn(usize, usize) -> Option<nalgebra::Matrix3<f64>> + Sync),
    options: &TrackOptions,
) -> SequenceTracks {
    let positions: Vec<Vec<[f32; 2]>> = keypoints
        .iter()
        .map(|k| k.iter().map(|p| [p.x, p.y]).collect())
        .collect();
    let set = build_tracks(&positions, matches, options);
    let RefinedTracks {
        mut tracks,
        dropped: refine_dropped,
        unimproved: refine_unimproved,
        drops: refine_drops,
        image_blur,
    } = refine_tracks(&set.tracks, keypoints, images, options);
    let epipolar_removed = epipolar_filter(&mut tracks, fundamental, options);
    SequenceTracks {
        tracks,
        split: set.split,
        features_cut: set.features_cut,
        dropped: set.dropped,
        refine_dropped,
        refine_unimproved,
        refine_drops,
        image_blur,
        epipolar_removed,
    }
}

/// Removes observations that break the epipolar geometry of verified pairs (see
/// [`TrackOptions::max_epipolar_px`]); `fundamental(a, b)` is F with x_b^T F x_a = 0 for a
/// verified pair a < b. Returns the number of observations removed.
pub fn epipolar_filter(
    tracks: &mut Vec<Track>,
    fundamental: &(dyn Fn(usize, usize) -> Option<nalgebra::Matrix3<f64>> + Sync),
    options: &TrackOptions,
) -> usize {
    use rayon::prelude::*;
    if options.max_epipolar_px <= 0.0 {
        return 0;
    }
    let t2 = options.max_epipolar_px * options.max_epipolar_px;
    let removed: usize = tracks
        .par_iter_mut()
        .map(|t| {
            let mut removed = 0;
            loop {
                let mut violations = vec![0usize; t.len()];
                for i in 0..t.len() {
                    for j in i + 1..t.len() {
                        let (a, b) = (&t[i], &t[j]);
                        let (lo, hi) = if a.image < b.image { (a, b) } else { (b, a) };
                        if let Some(f) = fundamental(lo.image, hi.image) {
                            let c = crate::estimators::Correspondence { x1: lo.x, x2: hi.x };
                            if crate::estimators::fundamental::sampson(&f, &c) > t2 {
                                violations[i] += 1;
                                violations[j] += 1;
                            }
                        }
                    }
                }
                let Some((worst, &count)) = violations
                    .iter()
                    .enumerate()
                    .max_by_key(|(k, v)| (**v, std::cmp::Reverse(*k)))
                else {
                    break;
                };
                if count == 0 {
                    break;
                }
                t.remove(worst);
                removed += 1;
            }
            if t.len() < options.min_length.max(2) {
                removed += t.len();
                t.clear();
            }
            removed
        })
        .sum();
    tracks.retain(|t| !t.is_empty());
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two views of sharp-edged discs, the second at 1.5 times the first's scale, rendered
    /// with 0.4 px and with 1.0 px of optical blur (with the pixel's own box, about 0.49 and
    /// 1.04 px): the estimate finds each within 30 %, and falls back to the option's value
    /// where the views share their scale or the estimate is off.
    #[test]
    fn the_images_blur_is_estimated_from_views_at_different_scales() {
        use refine::test_scene::{discs, keypoint as kp};
        let (size, centre, scale) = (200usize, 100.0, 1.5);
        let grid: Vec<(f64, f64)> = (0..8)
            .flat_map(|gy| {
                (0..8).map(move |gx| {
                    (
                        62.0 + 11.0 * gx as f64 + 0.31 * gy as f64,
                        62.0 + 11.0 * gy as f64 + 0.23 * gx as f64,
                    )
                })
            })
            .collect();
        let estimate = |blur: f64, scale: f64, options: &RefineOptions| {
            let images = vec![
                refine::Image::from_gray(size, size, &discs(size, centre, 1.0, blur)),
                refine::Image::from_gray(size, size, &discs(size, centre, scale, blur)),
            ];
            let keypoints = vec![
                grid.iter().map(|&(x, y)| kp(x, y, 4.0)).collect::<Vec<_>>(),
                grid.iter()
                    .map(|&(x, y)| {
                        kp(
                            centre + scale * (x - centre) + 0.1,
                            centre + scale * (y - centre) - 0.1,
                            4.0 * scale,
                        )
                    })
                    .collect(),
            ];
            let tracks: Vec<Vec<(u32, u32)>> = (0..grid.len() as u32)
                .map(|k| vec![(0, k), (1, k)])
                .collect();
            estimate_image_blur(&tracks, &keypoints, &images, options)
        };
        let o = RefineOptions {
            estimate_image_blur: true,
            image_blur_px: refine::IMAGE_BLUR_PX,
            ..RefineOptions::default()
        };
        for (blur, truth) in [(0.4, 0.49), (1.0, 1.04)] {
            let e = estimate(blur, scale, &o);
            assert!(e.estimated && e.pairs >= BLUR_MIN_PAIRS, "{e:?}");
            assert!((e.sigma_px / truth - 1.0).abs() < 0.3, "blur {blur}: {e:?}");
        }
        let same = estimate(1.0, 1.0, &o);
        assert!(
            !same.estimated && same.sigma_px == o.image_blur_px && same.pairs == 0,
            "{same:?}"
        );
        let off = RefineOptions {
            estimate_image_blur: false,
            image_blur_px: 0.7,
            ..o.clone()
        };
        let fixed = estimate(1.0, scale, &off);
        assert!(!fixed.estimated && fixed.sigma_px == 0.7, "{fixed:?}");
    }

    fn m(a: u32, fa: u32, b: u32, fb: u32) -> Match {
        Match { a, fa, b, fb }
    }

    /// Three images: two chains of matches become two tracks of three; an observation off its
    /// pair's epipolar line (image 2's of the second track) is removed.
    #[test]
    fn a_sequence_is_tracked_and_filtered() {
        let kp = |x: f32, y: f32| crate::features::Keypoint {
            x,
            y,
            size: 2.0,
            angle: 0.0,
            response: 1.0,
        };
        // Image i sees feature 0 at (100 + 10 i, 50) and feature 1 at (200 + 10 i, 80), but
        // image 2's feature 1 sits 9 px off its row.
        let keypoints: Vec<Vec<crate::features::Keypoint>> = (0..3)
            .map(|i| {
                let dx = 10.0 * i as f32;
                let off = if i == 2 { 9.0 } else { 0.0 };
                vec![kp(100.0 + dx, 50.0), kp(200.0 + dx, 80.0 + off)]
            })
            .collect();
        let matches = [m(0, 0, 1, 0), m(1, 0, 2, 0), m(0, 1, 1, 1), m(1, 1, 2, 1)];
        // A pure horizontal motion: epipolar lines are image rows, F = [e]x with e = (1, 0, 0).
        let f = nalgebra::Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
        let mut o = TrackOptions::default();
        o.refine.enabled = false;
        let t = track_sequence(&keypoints, &matches, &[], &|_, _| Some(f), &o);
        assert_eq!(t.tracks.len(), 2);
        assert_eq!(t.tracks[0].len(), 3);
        assert_eq!((t.split, t.dropped, t.refine_dropped), (0, 0, 0));
        assert!(t.epipolar_removed >= 1, "{}", t.epipolar_removed);
        assert!(t.tracks[1].iter().all(|o| o.image != 2));
    }

    #[test]
    fn joins_chains_and_splits_conflicts() {
        // Track A: (0,0)-(1,0)-(2,0); track B: (0,1)-(1,1); a wrong match (2,0)-(0,1) merges them,
        // putting features 0 and 1 of image 0 into one track.
        let matches = [
            m(0, 0, 1, 0),
            m(1, 0, 2, 0),
            m(0, 0, 2, 0),
            m(0, 1, 1, 1),
            m(2, 0, 0, 1),
        ];
        let pos = |n: usize| (0..n).map(|k| [k as f32 * 10.0, 0.0]).collect::<Vec<_>>();
        let positions = vec![pos(2), pos(2), pos(1)];
        let t = build_tracks(&positions, &matches, &TrackOptions::default());
        assert_eq!(t.split, 1);
        assert_eq!(t.tracks, vec![vec![(0, 0), (1, 0), (2, 0)]]);
        assert!(t.features_cut >= 1);
        // Without the wrong match both tracks survive, in a deterministic order.
        let t = build_tracks(&positions, &matches[..4], &TrackOptions::default());
        assert_eq!(
            t.tracks,
            vec![vec![(0, 0), (1, 0), (2, 0)], vec![(0, 1), (1, 1)]]
        );
        assert_eq!(t.split, 0);
        // Features at one position (two SIFT orientations) are one point, not a conflict.
        let mut same = positions.clone();
        same[0][1] = same[0][0];
        same[1][1] = same[1][0];
        let t = build_tracks(&same, &matches, &TrackOptions::default());
        assert_eq!(t.split, 0);
        assert_eq!(t.tracks, vec![vec![(0, 0), (1, 0), (2, 0)]]);
    }
}

//! Stage `init`: two-view epipolar initialisation of the projective reconstruction
//! ([`crate::projective::init`]): the verified pairs ranked, the best one's F, canonical
//! cameras and triangulated points written, with the runners-up the projective stage tries
//! when a model grown from the best one stalls. The ranking counts a homography's inliers
//! over a pair's putative matches (the match stage's `putative.npy`, with the match stage's
//! RANSAC options and the pair's seed) for the pairs that can rank among those kept.

use serde::{Deserialize, Serialize};

use rayon::prelude::*;

use crate::estimators::ransac::RansacOptions;
use crate::matching::verify::{homography_consensus, homography_options, pair_seed};
use crate::options::Config;
use crate::projective::init::{rank_pairs, two_view, TwoView, VerifiedPair};
use crate::runner::{JsonArtifact, NpyArtifact, Stage, StageContext, Workspace};
use crate::Error;

use super::features::FeaturesArtifact;
use super::matching::PairsArtifact;
use super::tracks::load_tracks;

/// The stage's [`InitArtifact`] (JSON), as the stages after it read it.
pub const INIT: JsonArtifact<InitArtifact> = JsonArtifact::new("init", INIT_FILE);
/// The initial pair's points: (track, homogeneous X).
pub const INIT_POINTS: NpyArtifact<f64> = NpyArtifact::new("init", INIT_POINTS_FILE, 5);
pub use crate::projective::init::InitError;

pub const INIT_FILE: &str = "init.json";
pub const INIT_POINTS_FILE: &str = "init_points.npy";
/// Candidate pairs recorded in init.json (the projective stage tries them in order when a
/// model stalls).
const INIT_CANDIDATES_KEPT: usize = 10;

pub use crate::projective::init::{InitOptions, PairCandidate};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InitArtifact {
    pub a: usize,
    pub b: usize,
    pub images: [String; 2],
    pub reason: String,
    /// The best candidates, best first.
    pub candidates: Vec<PairCandidate>,
    pub fundamental: [[f64; 3]; 3],
    /// P1 = [I | 0] and P2, row-major 3x4.
    pub cameras: [[f64; 12]; 2],
    pub f_inliers: usize,
    pub points: usize,
    pub rms_px: f64,
}

/// The stage's two-view reconstruction, as the mapper takes it.
pub fn load_two_view(ws: &Workspace) -> Result<(InitArtifact, TwoView), Error> {
    let init: InitArtifact = ws.read(&INIT)?;
    let f = &init.fundamental;
    let tv = TwoView {
        a: init.a,
        b: init.b,
        fundamental: nalgebra::Matrix3::new(
            f[0][0], f[0][1], f[0][2], f[1][0], f[1][1], f[1][2], f[2][0], f[2][1], f[2][2],
        ),
        cameras: [
            nalgebra::Matrix3x4::from_row_slice(&init.cameras[0]),
            nalgebra::Matrix3x4::from_row_slice(&init.cameras[1]),
        ],
        f_inliers: init.f_inliers,
        points: load_init_points(ws)?,
        rms_px: init.rms_px,
    };
    Ok((init, tv))
}

/// Initial points: (track, homogeneous 4-vector).
pub fn load_init_points(ws: &Workspace) -> Result<Vec<(usize, nalgebra::Vector4<f64>)>, Error> {
    let (v, rows) = ws.read_rows(&INIT_POINTS)?;
    Ok((0..rows)
        .map(|r| {
            (
                v[5 * r] as usize,
                nalgebra::Vector4::new(v[5 * r + 1], v[5 * r + 2], v[5 * r + 3], v[5 * r + 4]),
            )
        })
        .collect())
}

pub struct InitStage;

/// What the init stage reads of the configuration: its own section, the resection floor the
/// pairs are ranked by (a pair whose points the next views cannot resect from is no start),
/// the match stage's RANSAC and homography threshold (the homography of a pair is counted as
/// the match stage would), and the two limits its message on a failure judges the matches
/// and features by.
#[derive(Debug, Clone, Serialize)]
pub struct InitStageOptions {
    pub init: InitOptions,
    #[serde(rename = "match.ransac")]
    pub match_ransac: RansacOptions,
    #[serde(rename = "match.homography_threshold_px")]
    pub homography_threshold_px: f64,
    #[serde(rename = "projective.min_resection_inliers")]
    pub min_resection_inliers: usize,
    #[serde(rename = "match.min_inliers")]
    pub min_match_inliers: usize,
    #[serde(rename = "features.warn_below")]
    pub features_warn_below: usize,
}

impl Stage for InitStage {
    type Config = Config;
    type Options = InitStageOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "init"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "the initial pair, F, canonical projective cameras, first points"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["features", "match", "tracks"]
    }
    fn options(&self, config: &Config) -> InitStageOptions {
        InitStageOptions {
            init: config.init.clone(),
            match_ransac: config.matching.ransac.clone(),
            homography_threshold_px: config.matching.homography_threshold_px,
            min_resection_inliers: config.projective.min_resection_inliers,
            min_match_inliers: config.matching.min_inliers,
            features_warn_below: config.features.warn_below,
        }
    }
    fn run(&self, ctx: &mut StageContext<InitStageOptions>) -> Result<serde_json::Value, Error> {
        let o = &ctx.options.init;
        let pairs: PairsArtifact = ctx.ws.read(&super::matching::PAIRS)?;
        let tracks = load_tracks(ctx.ws)?;
        let n = pairs.images.len();
        let (verified, index) = verified_pairs(&pairs);
        let count_homography = homography_counter(ctx, &pairs, &index)?;
        let candidates = rank_pairs(
            &verified,
            &tracks,
            n,
            ctx.options.min_resection_inliers,
            INIT_CANDIDATES_KEPT,
            &count_homography,
        );
        let best_common = candidates.first().map(|c| c.common_tracks).unwrap_or(0);
        if best_common < o.min_points {
            return Err(InitError::NoPair {
                need: o.min_points,
                best: best_common,
                cause: no_pair_cause(ctx, &pairs)?,
            }
            .into());
        }
        let Some(best) = candidates.first().cloned() else {
            return Err(InitError::NoPair {
                need: o.min_points,
                best: 0,
                cause: no_pair_cause(ctx, &pairs)?,
            }
            .into());
        };
        let (a, b) = (best.a, best.b);
        let tv = two_view(&tracks, a, b, o).map_err(|e| InitError::TooFewPoints {
            a: pairs.images[a].clone(),
            b: pairs.images[b].clone(),
            points: e.points,
            need: e.need,
        })?;
        let rows: Vec<f64> = tv
            .points
            .iter()
            .flat_map(|(t, s)| [*t as f64, s[0], s[1], s[2], s[3]])
            .collect();
        ctx.write_rows(&INIT_POINTS, &rows)?;
        let artifact = init_artifact(&pairs, &best, candidates, &tv);
        ctx.write_json(INIT_FILE, &artifact)?;
        Ok(
            serde_json::json!({ "pair": artifact.images, "points": artifact.points, "rms_px": artifact.rms_px }),
        )
    }
}

/// The pairs the match stage verified, as the ranking takes them, with each one's index in
/// pairs.json.
fn verified_pairs(pairs: &PairsArtifact) -> (Vec<VerifiedPair>, Vec<usize>) {
    pairs
        .pairs
        .iter()
        .enumerate()
        .filter(|(_, p)| p.verified)
        .map(|(k, p)| {
            let pair = VerifiedPair {
                a: p.a,
                b: p.b,
                f_inliers: p.f_inliers,
            };
            (pair, k)
        })
        .unzip()
}

/// Counts the inliers of the homography of the `k`-th verified pair (`index[k]` in
/// pairs.json) over its putative matches, as the match stage's RANSAC would to its adaptive
/// stop: the keypoints of every image and the putative matches are read here, once.
fn homography_counter<'a>(
    ctx: &StageContext<InitStageOptions>,
    pairs: &'a PairsArtifact,
    index: &'a [usize],
) -> Result<impl Fn(usize) -> usize + Sync + 'a, Error> {
    let feats: FeaturesArtifact = ctx.ws.read(&super::features::FEATURES)?;
    let keypoints: Vec<Vec<crate::features::Keypoint>> = (0..feats.images.len())
        .into_par_iter()
        .map(|i| feats.load_keypoints(ctx.ws, i))
        .collect::<Result<_, _>>()?;
    let (rows, n_rows) = ctx.ws.read_rows(&super::matching::PUTATIVE)?;
    let mut putative: Vec<Vec<(u32, u32)>> = vec![Vec::new(); pairs.pairs.len()];
    for r in 0..n_rows {
        let (p, i, j) = (rows[3 * r] as usize, rows[3 * r + 1], rows[3 * r + 2]);
        if let Some(list) = putative.get_mut(p) {
            list.push((i, j));
        }
    }
    let (ransac, threshold) = (
        ctx.options.match_ransac.clone(),
        ctx.options.homography_threshold_px,
    );
    Ok(move |k: usize| {
        let p = index[k];
        let report = &pairs.pairs[p];
        let (Some(ka), Some(kb)) = (keypoints.get(report.a), keypoints.get(report.b)) else {
            return 0;
        };
        let options = homography_options(&ransac, threshold, pair_seed(ransac.seed, p));
        homography_consensus(ka, kb, &putative[p], &options)
    })
}

/// Why no pair shares enough tracks, as far as the matches and features tell.
fn no_pair_cause(
    ctx: &StageContext<InitStageOptions>,
    pairs: &PairsArtifact,
) -> Result<String, Error> {
    // Images that do not move are the first thing to rule out (copies of one image, or
    // a robot that did not move while the camera took them).
    let matched: Vec<&crate::matching::verify::PairReport> = pairs
        .pairs
        .iter()
        .filter(|p| p.putative >= ctx.options.min_match_inliers)
        .collect();
    let still = matched
        .iter()
        .filter(|p| {
            p.reason
                .as_deref()
                .is_some_and(|r| r.starts_with(crate::matching::verify::STILL_PAIR_REASON))
        })
        .count();
    if still > 0 && 2 * still >= matched.len() {
        return Ok(format!(
            "the images do not move: {still} of {} matched pairs show the same view (their features moved under {} px); the camera must move between images: check that the images are not copies of one, and that the robot moved while they were taken",
            matched.len(),
            crate::matching::verify::STILL_PAIR_PX
        ));
    }
    // Featureless images are the next thing to rule out.
    let feats: super::features::FeaturesArtifact = ctx.ws.read(&super::features::FEATURES)?;
    let poor: Vec<&str> = feats
        .images
        .iter()
        .filter(|e| e.count < ctx.options.features_warn_below)
        .map(|e| e.image.as_str())
        .collect();
    Ok(if poor.is_empty() {
        "the scene may be planar, the motions too small, or the images too few: add views with parallax".into()
    } else {
        format!(
            "{} of {} images have almost no features ({}): the images are blank, featureless, blurred or badly exposed",
            poor.len(),
            feats.images.len(),
            poor.join(", ")
        )
    })
}

/// A 3x4 matrix's entries, row-major.
fn row_major(p: &nalgebra::Matrix3x4<f64>) -> [f64; 12] {
    let mut v = [0.0; 12];
    for r in 0..3 {
        for c in 0..4 {
            v[4 * r + c] = p[(r, c)];
        }
    }
    v
}

/// The stage's artifact: the chosen pair `best` and why, the ranked `candidates` kept, and its
/// two-view reconstruction `tv`.
fn init_artifact(
    pairs: &PairsArtifact,
    best: &PairCandidate,
    candidates: Vec<PairCandidate>,
    tv: &TwoView,
) -> InitArtifact {
    let (a, b) = (best.a, best.b);
    let (f, p1, p2) = (tv.fundamental, tv.cameras[0], tv.cameras[1]);
    let runner_up = candidates
        .get(1)
        .map(|c| {
            format!(
                "; runner-up {} / {} (score {:.0})",
                pairs.images[c.a], pairs.images[c.b], c.score
            )
        })
        .unwrap_or_default();
    InitArtifact {
        a,
        b,
        images: [pairs.images[a].clone(), pairs.images[b].clone()],
        reason: format!(
            "highest score = common tracks x (1 - homography share) x connectivity: {} x (1 - {:.2}) x {:.2} = {:.0}{runner_up}",
            best.common_tracks, best.homography_share, best.connectivity, best.score
        ),
        candidates: candidates.into_iter().take(INIT_CANDIDATES_KEPT).collect(),
        fundamental: [[f[(0, 0)], f[(0, 1)], f[(0, 2)]], [f[(1, 0)], f[(1, 1)], f[(1, 2)]], [f[(2, 0)], f[(2, 1)], f[(2, 2)]]],
        cameras: [row_major(&p1), row_major(&p2)],
        f_inliers: tv.f_inliers,
        points: tv.points.len(),
        rms_px: tv.rms_px,
    }
}

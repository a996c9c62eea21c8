//! Stage `match`: pairs chosen by the hand poses, descriptor matches, geometric verification.
//! Artifacts: `pairs.json` (one report per pair: counts, F, verdict and reason),
//! `matches.npy` (uint32 rows: pair index in pairs.json, feature in A, feature in B) and
//! `putative.npy` (the same rows for the descriptor matches of the verified pairs, before
//! verification: what the init stage counts a homography's inliers over).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::matching::descriptors::{match_brute_force, Descriptors, RatioTest};
use crate::matching::pairs::{densify, select_pairs};
use crate::matching::verify::{pair_seed, verify_pair, KeypointIndex, PairReport, View};
use crate::options::Config;
use crate::runner::{JsonArtifact, NpyArtifact, Stage, StageContext};
use crate::Error;

use super::features::FeaturesArtifact;
use super::poses::PosesArtifact;

/// The stage's [`PairsArtifact`] (JSON), as the stages after it read it.
pub const PAIRS: JsonArtifact<PairsArtifact> = JsonArtifact::new("match", PAIRS_FILE);
/// Verified matches: (pair, feature in a, feature in b).
pub const MATCHES: NpyArtifact<u32> = NpyArtifact::new("match", MATCHES_FILE, 3);
/// The verified pairs' putative (descriptor) matches: (pair, feature in a, feature in b).
pub const PUTATIVE: NpyArtifact<u32> = NpyArtifact::new("match", PUTATIVE_FILE, 3);

pub const PAIRS_FILE: &str = "pairs.json";
pub const MATCHES_FILE: &str = "matches.npy";
pub const PUTATIVE_FILE: &str = "putative.npy";
/// Rounds of extra pairs around views with too few verified neighbours.
const DENSIFY_ROUNDS: usize = 2;

/// The `match` stage's index artifact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairsArtifact {
    pub images: Vec<String>,
    pub pairs: Vec<PairReport>,
}

pub struct MatchStage;

impl Stage for MatchStage {
    type Config = Config;
    type Options = crate::matching::MatchOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "match"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "pairs, descriptor matches, geometric verification (F, H), guided matching"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["poses", "features"]
    }
    fn options(&self, config: &Config) -> crate::matching::MatchOptions {
        config.matching.clone()
    }
    fn run(
        &self,
        ctx: &mut StageContext<crate::matching::MatchOptions>,
    ) -> Result<serde_json::Value, Error> {
        let o = ctx.options;
        let poses: PosesArtifact = ctx.ws.read(&super::poses::POSES)?;
        let feats: FeaturesArtifact = ctx.ws.read(&super::features::FEATURES)?;
        let loaded: Vec<_> = (0..feats.images.len())
            .into_par_iter()
            .map(|i| feats.load(ctx.ws, i))
            .collect::<Result<_, _>>()?;
        let descriptors: Vec<Descriptors> =
            loaded.par_iter().map(Descriptors::from_features).collect();
        let indexes: Vec<KeypointIndex> = loaded
            .iter()
            .map(|f| KeypointIndex::new(&f.keypoints))
            .collect();
        let size = (feats.width, feats.height);
        let views: Vec<View> = (0..loaded.len())
            .map(|i| View {
                keypoints: &loaded[i].keypoints,
                descriptors: &descriptors[i],
                index: &indexes[i],
                size,
            })
            .collect();
        let hand: Vec<_> = poses.frames.iter().map(|f| f.base_from_hand).collect();
        let pairs = select_pairs(
            o.pairs,
            &hand,
            o.window,
            o.neighbors,
            o.pose_distance_mm,
            o.pose_angle_deg,
        );
        let test = RatioTest {
            ratio: o.ratio as f32,
            mutual: o.mutual,
        };
        let bar = ctx.bar("match", "pairs", pairs.len() as u64);
        let match_pairs = |list: &[(usize, usize)], first: usize| -> Vec<PairResult> {
            list.par_iter()
                .enumerate()
                .map(|(k, &(a, b))| {
                    let putative = match_brute_force(&descriptors[a], &descriptors[b], test);
                    bar.inc(1);
                    let (report, matches) = verify_pair(
                        a,
                        b,
                        &views[a],
                        &views[b],
                        &putative,
                        o,
                        pair_seed(o.ransac.seed, first + k),
                    );
                    let putative = if report.verified {
                        putative
                    } else {
                        Vec::new()
                    };
                    (report, matches, putative)
                })
                .collect()
        };
        let mut results = match_pairs(&pairs, 0);
        densify_matches(&mut results, &pairs, &hand, o, &*bar, match_pairs);
        let pairs_added = results.len() - pairs.len();
        let rows = match_rows(results.iter().map(|(_, m, _)| m));
        let n_matches = rows.len() / 3;
        ctx.write_rows(&MATCHES, &rows)?;
        let putative_rows = match_rows(results.iter().map(|(_, _, p)| p));
        ctx.write_rows(&PUTATIVE, &putative_rows)?;
        let reports: Vec<PairReport> = results.into_iter().map(|(r, _, _)| r).collect();
        let artifact = PairsArtifact {
            images: poses.frames.iter().map(|f| f.image.clone()).collect(),
            pairs: reports,
        };
        ctx.write_json(PAIRS_FILE, &artifact)?;
        Ok(summary(&artifact.pairs, n_matches, pairs_added))
    }
}

/// The stage's summary: pairs by verdict, matches, and the pairs added around thin views.
fn summary(reports: &[PairReport], n_matches: usize, pairs_added: usize) -> serde_json::Value {
    let verified = reports.iter().filter(|r| r.verified).count();
    let planar = reports
        .iter()
        .filter(|r| {
            r.reason
                .as_deref()
                .is_some_and(|s| s.contains("homography"))
        })
        .count();
    let guided: usize = reports.iter().map(|r| r.guided_added).sum();
    serde_json::json!({
        "pairs": reports.len(),
        "verified": verified,
        "rejected_planar_or_rotation": planar,
        "rejected_too_few": reports.len() - verified - planar,
        "matches": n_matches,
        "guided_added": guided,
        "pairs_added_for_thin_views": pairs_added,
    })
}

/// One pair's verification report, its verified matches (feature in A, feature in B) and, for
/// a verified pair, its putative matches (empty otherwise).
type PairResult = (PairReport, Vec<(u32, u32)>, Vec<(u32, u32)>);

/// Matches views left with too few verified neighbours with their next nearest views (by
/// hand pose), in rounds, until each has enough or none is left to try; appends to `results`.
/// `match_pairs` matches a list of pairs, numbering their seeds from its second argument.
fn densify_matches<F>(
    results: &mut Vec<PairResult>,
    pairs: &[(usize, usize)],
    hand: &[crate::geometry::Rigid],
    o: &crate::matching::MatchOptions,
    bar: &dyn crate::util::progress::Bar,
    match_pairs: F,
) where
    F: Fn(&[(usize, usize)], usize) -> Vec<PairResult>,
{
    let mut tried: std::collections::BTreeSet<(usize, usize)> = pairs.iter().copied().collect();
    for _ in 0..DENSIFY_ROUNDS {
        let verified: Vec<(usize, usize)> = results
            .iter()
            .filter(|(r, _, _)| r.verified)
            .map(|(r, _, _)| (r.a, r.b))
            .collect();
        let extra = densify(
            hand,
            &tried,
            &verified,
            o.neighbors.max(1),
            o.pose_distance_mm,
            o.pose_angle_deg,
        );
        if extra.is_empty() {
            break;
        }
        bar.message(format!(
            "{} more pairs around views with few verified neighbours",
            extra.len()
        ));
        tried.extend(extra.iter().copied());
        let more = match_pairs(&extra, results.len());
        results.extend(more);
    }
}

/// The matches as uint32 rows: pair index, feature in A, feature in B.
fn match_rows<'a>(per_pair: impl Iterator<Item = &'a Vec<(u32, u32)>>) -> Vec<u32> {
    let mut rows = Vec::new();
    for (k, m) in per_pair.enumerate() {
        for &(i, j) in m {
            rows.extend_from_slice(&[k as u32, i, j]);
        }
    }
    rows
}

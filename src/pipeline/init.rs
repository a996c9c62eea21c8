//! Stage `init`: two-view epipolar initialisation of the projective reconstruction.
//!
//! The initial pair is chosen by measure: among the verified pairs, the most tracks seen in
//! both images, weighted by how badly a homography explains the pair (1 - h_inliers /
//! f_inliers: a wide baseline with parallax, not a plane or a pure rotation). F is estimated
//! again (LO-RANSAC, 7/8-point) on the refined track positions, the canonical cameras
//! P1 = [I | 0], P2 = [[e']x F | e'] follow (H&Z result 9.14), and the tracks are triangulated
//! (linear, then the reprojection error of each point minimised); the frame is projective, so
//! no cheirality test applies.

use serde::{Deserialize, Serialize};

use crate::estimators::fundamental::FundamentalEstimator;
use crate::estimators::ransac::{ransac, RansacOptions};
use crate::estimators::Correspondence;
use crate::options::Config;
use crate::projective::{reprojection_errors, triangulate, two_view};
use crate::runner::{Stage, StageContext, Workspace};
use crate::util::npy::to_npy;
use crate::Error;

use super::matching::{PairsArtifact, PAIRS_FILE};
use super::tracks::load_tracks;

pub const INIT_FILE: &str = "init.json";
pub const INIT_POINTS_FILE: &str = "init_points.npy";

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

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairCandidate {
    pub a: usize,
    pub b: usize,
    pub common_tracks: usize,
    pub homography_share: f64,
    pub score: f64,
}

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

/// Initial points: (track, homogeneous 4-vector).
pub fn load_init_points(ws: &Workspace) -> Result<Vec<(usize, nalgebra::Vector4<f64>)>, Error> {
    let (v, rows) = ws.read_npy::<f64>("init", INIT_POINTS_FILE, 5)?;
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

impl Stage for InitStage {
    fn name(&self) -> &'static str {
        "init"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["match", "tracks"]
    }
    fn options(&self, config: &Config) -> serde_json::Value {
        serde_json::to_value(&config.init).unwrap_or_default()
    }
    fn run(&self, ctx: &mut StageContext) -> Result<serde_json::Value, Error> {
        let o = &ctx.config.init;
        let pairs: PairsArtifact = ctx.ws.read_json("match", PAIRS_FILE)?;
        let tracks = load_tracks(ctx.ws)?;
        let n = pairs.images.len();
        // Tracks seen by both images of each verified pair.
        let mut common = std::collections::HashMap::<(usize, usize), usize>::new();
        for t in &tracks {
            for (x, oa) in t.iter().enumerate() {
                for ob in &t[x + 1..] {
                    let (a, b) = (oa.0.min(ob.0) as usize, oa.0.max(ob.0) as usize);
                    *common.entry((a, b)).or_default() += 1;
                }
            }
        }
        let mut candidates: Vec<PairCandidate> = pairs
            .pairs
            .iter()
            .filter(|p| p.verified)
            .map(|p| {
                let c = common.get(&(p.a, p.b)).copied().unwrap_or(0);
                let h = p.h_inliers as f64 / p.f_inliers.max(1) as f64;
                PairCandidate {
                    a: p.a,
                    b: p.b,
                    common_tracks: c,
                    homography_share: h,
                    score: c as f64 * (1.0 - h).max(0.0),
                }
            })
            .collect();
        candidates.sort_by(|x, y| {
            y.score
                .total_cmp(&x.score)
                .then((x.a, x.b).cmp(&(y.a, y.b)))
        });
        let cause = || -> Result<String, Error> {
            // Featureless images are the first thing to rule out.
            let feats: super::features::FeaturesArtifact = ctx
                .ws
                .read_json("features", super::features::FEATURES_FILE)?;
            let poor: Vec<&str> = feats
                .images
                .iter()
                .filter(|e| e.count < ctx.config.features.warn_below)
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
        };
        let best_common = candidates.first().map(|c| c.common_tracks).unwrap_or(0);
        if best_common < o.min_points {
            return Err(InitError::NoPair {
                need: o.min_points,
                best: best_common,
                cause: cause()?,
            }
            .into());
        }
        let Some(best) = candidates.first().cloned() else {
            return Err(InitError::NoPair {
                need: o.min_points,
                best: 0,
                cause: cause()?,
            }
            .into());
        };
        let (a, b) = (best.a, best.b);
        let _ = n;
        // Correspondences of the pair, with their tracks.
        let mut corr = Vec::new();
        let mut ids = Vec::new();
        for (tid, t) in tracks.iter().enumerate() {
            let pa = t.iter().find(|o| o.0 as usize == a);
            let pb = t.iter().find(|o| o.0 as usize == b);
            if let (Some(pa), Some(pb)) = (pa, pb) {
                corr.push(Correspondence {
                    x1: [pa.2, pa.3],
                    x2: [pb.2, pb.3],
                });
                ids.push(tid);
            }
        }
        let fr = ransac(&FundamentalEstimator::new(&corr), &corr, &o.ransac);
        let f = fr.model.ok_or(InitError::TooFewPoints {
            a: pairs.images[a].clone(),
            b: pairs.images[b].clone(),
            points: 0,
            need: o.min_points,
        })?;
        let (p1, p2) = two_view(&f);
        let t2 = o.max_reprojection_px * o.max_reprojection_px;
        let mut rows = Vec::new();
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
                rows.extend_from_slice(&[*tid as f64, s[0], s[1], s[2], s[3]]);
            }
        }
        let points = rows.len() / 5;
        if points < o.min_points {
            return Err(InitError::TooFewPoints {
                a: pairs.images[a].clone(),
                b: pairs.images[b].clone(),
                points,
                need: o.min_points,
            }
            .into());
        }
        ctx.write(INIT_POINTS_FILE, &to_npy(&rows, points, 5))?;
        let flat = |p: &nalgebra::Matrix3x4<f64>| {
            let mut v = [0.0; 12];
            for r in 0..3 {
                for c in 0..4 {
                    v[4 * r + c] = p[(r, c)];
                }
            }
            v
        };
        let runner_up = candidates
            .get(1)
            .map(|c| {
                format!(
                    "; runner-up {} / {} (score {:.0})",
                    pairs.images[c.a], pairs.images[c.b], c.score
                )
            })
            .unwrap_or_default();
        let artifact = InitArtifact {
            a,
            b,
            images: [pairs.images[a].clone(), pairs.images[b].clone()],
            reason: format!(
                "highest score = common tracks x (1 - homography share): {} x (1 - {:.2}) = {:.0}{runner_up}",
                best.common_tracks, best.homography_share, best.score
            ),
            candidates: candidates.into_iter().take(5).collect(),
            fundamental: [[f[(0, 0)], f[(0, 1)], f[(0, 2)]], [f[(1, 0)], f[(1, 1)], f[(1, 2)]], [f[(2, 0)], f[(2, 1)], f[(2, 2)]]],
            cameras: [flat(&p1), flat(&p2)],
            f_inliers: fr.num_inliers,
            points,
            rms_px: (sq / (2 * points) as f64).sqrt(),
        };
        ctx.write_json(INIT_FILE, &artifact)?;
        Ok(
            serde_json::json!({ "pair": artifact.images, "points": points, "rms_px": artifact.rms_px }),
        )
    }
}

//! Stage `tracks`: verified matches joined into tracks. Artifacts: `tracks.npy` (uint32 rows:
//! track, image, feature), `positions.npy` (float64 rows: x, y in px, the same order) and
//! `tracks.json` (statistics: length histogram, tracks per image, images with too few).

use serde::{Deserialize, Serialize};

use crate::options::Config;
use crate::runner::{Stage, StageContext, Workspace};
use crate::tracks::{build_tracks, Match};
use crate::util::npy::{from_npy, to_npy};
use crate::Error;

use super::features::{FeaturesArtifact, FEATURES_FILE};
use super::matching::{PairsArtifact, MATCHES_FILE, PAIRS_FILE};

pub const TRACKS_FILE: &str = "tracks.npy";
pub const POSITIONS_FILE: &str = "positions.npy";
pub const TRACK_STATS_FILE: &str = "tracks.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackStats {
    pub tracks: usize,
    pub observations: usize,
    /// Tracks of length >= 3.
    pub tracks_3_or_longer: usize,
    /// `length_histogram[k]`: tracks of length k (index 0 and 1 unused).
    pub length_histogram: Vec<usize>,
    pub tracks_per_image: Vec<usize>,
    pub images: Vec<String>,
    /// Images in fewer than `tracks.warn_below` tracks.
    pub weak_images: Vec<String>,
    pub split: usize,
    pub features_cut: usize,
    pub dropped: usize,
}

/// Tracks loaded from the artifacts: per track, (image, feature, x, y).
pub fn load_tracks(ws: &Workspace) -> Result<Vec<Vec<(u32, u32, f64, f64)>>, Error> {
    let ids = ws.read_artifact("tracks", TRACKS_FILE)?;
    let pos = ws.read_artifact("tracks", POSITIONS_FILE)?;
    let bad = |e: crate::util::npy::NpyError| crate::runner::RunnerError::Parse { path: ws.artifact_path("tracks", TRACKS_FILE), message: e.to_string() };
    let (ids, rows, _) = from_npy::<u32>(&ids).map_err(bad)?;
    let (pos, _, _) = from_npy::<f64>(&pos).map_err(bad)?;
    let mut out: Vec<Vec<(u32, u32, f64, f64)>> = Vec::new();
    for r in 0..rows {
        let t = ids[3 * r] as usize;
        if t >= out.len() {
            out.resize(t + 1, Vec::new());
        }
        out[t].push((ids[3 * r + 1], ids[3 * r + 2], pos[2 * r], pos[2 * r + 1]));
    }
    Ok(out)
}

pub struct TracksStage;

impl Stage for TracksStage {
    fn name(&self) -> &'static str {
        "tracks"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["features", "match"]
    }
    fn options(&self, config: &Config) -> serde_json::Value {
        serde_json::to_value(&config.tracks).unwrap_or_default()
    }
    fn run(&self, ctx: &mut StageContext) -> Result<serde_json::Value, Error> {
        let feats: FeaturesArtifact = ctx.ws.read_json("features", FEATURES_FILE)?;
        let pairs: PairsArtifact = ctx.ws.read_json("match", PAIRS_FILE)?;
        let bytes = ctx.ws.read_artifact("match", MATCHES_FILE)?;
        let (rows, n, _) = from_npy::<u32>(&bytes)
            .map_err(|e| crate::runner::RunnerError::Parse { path: ctx.ws.artifact_path("match", MATCHES_FILE), message: e.to_string() })?;
        let matches: Vec<Match> = (0..n)
            .map(|k| {
                let p = &pairs.pairs[rows[3 * k] as usize];
                Match { a: p.a as u32, fa: rows[3 * k + 1], b: p.b as u32, fb: rows[3 * k + 2] }
            })
            .collect();
        let keypoints: Vec<Vec<crate::features::Keypoint>> = (0..feats.images.len()).map(|i| feats.load(ctx.ws, i).map(|f| f.keypoints)).collect::<Result<_, _>>()?;
        let positions: Vec<Vec<[f32; 2]>> = keypoints.iter().map(|k| k.iter().map(|p| [p.x, p.y]).collect()).collect();
        let set = build_tracks(&positions, &matches, &ctx.config.tracks);
        let mut ids = Vec::new();
        let mut pos = Vec::new();
        let mut per_image = vec![0usize; feats.images.len()];
        let mut hist = vec![0usize; 3];
        for (t, track) in set.tracks.iter().enumerate() {
            if track.len() >= hist.len() {
                hist.resize(track.len() + 1, 0);
            }
            hist[track.len()] += 1;
            for &(img, f) in track {
                ids.extend_from_slice(&[t as u32, img, f]);
                let k = &keypoints[img as usize][f as usize];
                pos.extend_from_slice(&[k.x as f64, k.y as f64]);
                per_image[img as usize] += 1;
            }
        }
        let m = ids.len() / 3;
        ctx.write(TRACKS_FILE, &to_npy(&ids, m, 3))?;
        ctx.write(POSITIONS_FILE, &to_npy(&pos, m, 2))?;
        let images: Vec<String> = feats.images.iter().map(|e| e.image.clone()).collect();
        let weak_images = images.iter().zip(&per_image).filter(|(_, &c)| c < ctx.config.tracks.warn_below).map(|(n, _)| n.clone()).collect();
        let stats = TrackStats {
            tracks: set.tracks.len(),
            observations: m,
            tracks_3_or_longer: set.tracks.iter().filter(|t| t.len() >= 3).count(),
            length_histogram: hist,
            tracks_per_image: per_image,
            images,
            weak_images,
            split: set.split,
            features_cut: set.features_cut,
            dropped: set.dropped,
        };
        ctx.write_json(TRACK_STATS_FILE, &stats)?;
        Ok(serde_json::json!({
            "tracks": stats.tracks,
            "tracks_3_or_longer": stats.tracks_3_or_longer,
            "observations": stats.observations,
            "min_tracks_per_image": stats.tracks_per_image.iter().min(),
            "split": stats.split,
            "dropped": stats.dropped,
        }))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let s: TrackStats = ws.read_json("tracks", TRACK_STATS_FILE)?;
        Ok(s.weak_images
            .iter()
            .map(|n| {
                let i = s.images.iter().position(|m| m == n).unwrap_or(0);
                format!("warning: {n} is in only {} tracks; it may not be reconstructed", s.tracks_per_image[i])
            })
            .collect())
    }
}

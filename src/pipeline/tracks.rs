//! Stage `tracks`: verified matches joined into tracks. Artifacts: `tracks.npy` (uint32 rows:
//! track, image, feature), `positions.npy` (float64 rows: x, y in px, the same order) and
//! `tracks.json` (statistics: length histogram, tracks per image, images with too few).

use serde::{Deserialize, Serialize};

use crate::features::decode_gray;
use crate::options::Config;
use crate::runner::{JsonArtifact, NpyArtifact, Stage, StageContext, Workspace};
use crate::tracks::refine::Image;
use crate::tracks::{track_sequence, Match, Track, TrackObs};
use crate::Error;
use opencv::prelude::*;
use rayon::prelude::*;

use super::features::FeaturesArtifact;
use super::matching::PairsArtifact;
use super::poses::PosesArtifact;

/// The stage's [`TrackStats`] (JSON), as the stages after it read it.
pub const TRACK_STATS: JsonArtifact<TrackStats> = JsonArtifact::new("tracks", TRACK_STATS_FILE);
/// Track observations: (track, image, feature).
pub const TRACK_IDS: NpyArtifact<u32> = NpyArtifact::new("tracks", TRACKS_FILE, 3);
/// The observations' refined positions (x, y), px, row for row with [`TRACK_IDS`].
pub const TRACK_POSITIONS: NpyArtifact<f64> = NpyArtifact::new("tracks", POSITIONS_FILE, 2);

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
    /// Observations dropped by the sub-pixel refinement (alignment failed).
    pub refine_dropped: usize,
    /// Observations the refinement could not improve, kept at their SIFT position.
    #[serde(default)]
    pub refine_unimproved: usize,
    /// `refine_dropped` by reason.
    #[serde(default)]
    pub refine_drops: crate::tracks::RefineDrops,
    /// Observations removed for breaking a verified pair's epipolar geometry.
    pub epipolar_removed: usize,
    /// The images' blur the refinement matched resolutions with.
    #[serde(default)]
    pub image_blur: crate::tracks::BlurEstimate,
    /// Mean and largest move of the refined positions from the SIFT positions, px.
    pub refine_mean_shift_px: f64,
    pub refine_max_shift_px: f64,
}

/// Tracks loaded from the artifacts.
pub fn load_tracks(ws: &Workspace) -> Result<Vec<Track>, Error> {
    let (ids, rows) = ws.read_rows(&TRACK_IDS)?;
    let (pos, prows) = ws.read_rows(&TRACK_POSITIONS)?;
    let bad = |message: String| -> Error {
        crate::runner::RunnerError::Parse {
            path: ws.artifact_path("tracks", TRACKS_FILE),
            message,
        }
        .into()
    };
    if prows != rows {
        return Err(bad(format!(
            "{rows} observations but {prows} positions in {POSITIONS_FILE}"
        )));
    }
    // Tracks are numbered densely, each with at least one observation.
    if let Some(t) = (0..rows).map(|r| ids[3 * r]).find(|&t| t as usize >= rows) {
        return Err(bad(format!(
            "track id {t} out of range for {rows} observations"
        )));
    }
    let mut out: Vec<Track> = Vec::new();
    for r in 0..rows {
        let t = ids[3 * r] as usize;
        if t >= out.len() {
            out.resize(t + 1, Vec::new());
        }
        out[t].push(TrackObs {
            image: ids[3 * r + 1] as usize,
            feature: ids[3 * r + 2],
            x: [pos[2 * r], pos[2 * r + 1]],
        });
    }
    Ok(out)
}

pub struct TracksStage;

/// Every image of the sequence, grey, for the alignment (decoded in parallel).
fn grey_images(poses: &PosesArtifact) -> Result<Vec<Image>, Error> {
    poses
        .frames
        .par_iter()
        .map(|f| -> Result<Image, Error> {
            let path = poses.images_dir.join(&f.image);
            let bytes = std::fs::read(&path).map_err(|e| crate::features::FeatureError::Read {
                path: path.clone(),
                message: e.to_string(),
            })?;
            let m = decode_gray(&f.image, &bytes)?;
            let data = m
                .data_bytes()
                .map_err(|e| crate::features::FeatureError::OpenCv {
                    image: f.image.clone(),
                    message: e.message,
                })?;
            Ok(Image::from_gray(m.cols() as usize, m.rows() as usize, data))
        })
        .collect()
}

/// The fundamental matrix of every verified pair, by (a, b).
fn verified_fundamentals(
    pairs: &PairsArtifact,
) -> std::collections::HashMap<(usize, usize), nalgebra::Matrix3<f64>> {
    pairs
        .pairs
        .iter()
        .filter(|p| p.verified)
        .map(|p| {
            (
                (p.a, p.b),
                nalgebra::Matrix3::from_fn(|r, c| p.fundamental[r][c]),
            )
        })
        .collect()
}

/// The tracks as the stage's arrays (track, image, feature ids; refined positions), with the
/// counts per image, the length histogram and the refinement's shifts from SIFT's positions.
struct TrackRows {
    ids: Vec<u32>,
    pos: Vec<f64>,
    per_image: Vec<usize>,
    hist: Vec<usize>,
    shift_sum: f64,
    shift_max: f64,
}

fn track_rows(
    refined: &[crate::tracks::Track],
    keypoints: &[Vec<crate::features::Keypoint>],
    images: usize,
) -> TrackRows {
    let mut ids = Vec::new();
    let mut pos = Vec::new();
    let mut per_image = vec![0usize; images];
    let mut hist = vec![0usize; 3];
    let (mut shift_sum, mut shift_max) = (0.0f64, 0.0f64);
    for (t, track) in refined.iter().enumerate() {
        if track.len() >= hist.len() {
            hist.resize(track.len() + 1, 0);
        }
        hist[track.len()] += 1;
        for o in track {
            ids.extend_from_slice(&[t as u32, o.image as u32, o.feature]);
            let k = &keypoints[o.image][o.feature as usize];
            let p = o.x;
            let shift = ((p[0] - k.x as f64).powi(2) + (p[1] - k.y as f64).powi(2)).sqrt();
            shift_sum += shift;
            shift_max = shift_max.max(shift);
            pos.extend_from_slice(&p);
            per_image[o.image] += 1;
        }
    }
    TrackRows {
        ids,
        pos,
        per_image,
        hist,
        shift_sum,
        shift_max,
    }
}

impl Stage for TracksStage {
    type Config = Config;
    type Options = crate::tracks::TrackOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "tracks"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "verified matches joined into tracks across the sequence"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["poses", "features", "match"]
    }
    fn options(&self, config: &Config) -> crate::tracks::TrackOptions {
        config.tracks.clone()
    }
    fn run(
        &self,
        ctx: &mut StageContext<crate::tracks::TrackOptions>,
    ) -> Result<serde_json::Value, Error> {
        let feats: FeaturesArtifact = ctx.ws.read(&super::features::FEATURES)?;
        let pairs: PairsArtifact = ctx.ws.read(&super::matching::PAIRS)?;
        let (rows, n) = ctx.ws.read_rows(&super::matching::MATCHES)?;
        let matches: Vec<Match> = (0..n)
            .map(|k| {
                let p = &pairs.pairs[rows[3 * k] as usize];
                Match {
                    a: p.a as u32,
                    fa: rows[3 * k + 1],
                    b: p.b as u32,
                    fb: rows[3 * k + 2],
                }
            })
            .collect();
        let keypoints: Vec<Vec<crate::features::Keypoint>> = (0..feats.images.len())
            .map(|i| feats.load(ctx.ws, i).map(|f| f.keypoints))
            .collect::<Result<_, _>>()?;
        let images: Vec<Image> = if ctx.options.refine.enabled {
            let poses: PosesArtifact = ctx.ws.read(&super::poses::POSES)?;
            grey_images(&poses)?
        } else {
            Vec::new()
        };
        let f_of = verified_fundamentals(&pairs);
        let set = track_sequence(
            &keypoints,
            &matches,
            &images,
            &|a, b| f_of.get(&(a, b)).copied(),
            ctx.options,
        );
        drop(images);
        let refined = &set.tracks;
        let rows = track_rows(refined, &keypoints, feats.images.len());
        let m = rows.ids.len() / 3;
        ctx.write_rows(&TRACK_IDS, &rows.ids)?;
        ctx.write_rows(&TRACK_POSITIONS, &rows.pos)?;
        let images: Vec<String> = feats.images.iter().map(|e| e.image.clone()).collect();
        let weak_images = images
            .iter()
            .zip(&rows.per_image)
            .filter(|(_, &c)| c < ctx.options.warn_below)
            .map(|(n, _)| n.clone())
            .collect();
        let stats = TrackStats {
            tracks: refined.len(),
            observations: m,
            tracks_3_or_longer: refined.iter().filter(|t| t.len() >= 3).count(),
            length_histogram: rows.hist,
            tracks_per_image: rows.per_image,
            images,
            weak_images,
            split: set.split,
            features_cut: set.features_cut,
            dropped: set.dropped,
            refine_dropped: set.refine_dropped,
            refine_unimproved: set.refine_unimproved,
            refine_drops: set.refine_drops,
            epipolar_removed: set.epipolar_removed,
            image_blur: set.image_blur.clone(),
            refine_mean_shift_px: rows.shift_sum / m.max(1) as f64,
            refine_max_shift_px: rows.shift_max,
        };
        ctx.write_json(TRACK_STATS_FILE, &stats)?;
        let mut summary = serde_json::json!({
            "tracks": stats.tracks,
            "tracks_3_or_longer": stats.tracks_3_or_longer,
            "observations": stats.observations,
            "min_tracks_per_image": stats.tracks_per_image.iter().min(),
            "split": stats.split,
            "dropped": stats.dropped,
            "refine_dropped": stats.refine_dropped,
            "refine_unimproved": stats.refine_unimproved,
            "epipolar_removed": stats.epipolar_removed,
            "refine_mean_shift_px": stats.refine_mean_shift_px,
        });
        // The matched-resolution alignment's blur, where it is used.
        if stats.image_blur.sigma_px > 0.0 {
            summary["image_blur_px"] = stats.image_blur.sigma_px.into();
            summary["image_blur_estimated"] = stats.image_blur.estimated.into();
        }
        Ok(summary)
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let s: TrackStats = ws.read(&TRACK_STATS)?;
        let d = &s.refine_drops;
        let mut lines = Vec::new();
        if s.refine_dropped > 0 {
            lines.push(format!(
                "the sub-pixel refinement dropped {} observations: {} mismatched (the patch does not correlate with the track's reference), {} not aligned (flat, clipped or moving too far), {} in tracks it left too short",
                s.refine_dropped, d.mismatch, d.unaligned, d.short_track
            ));
        }
        lines.extend(s.weak_images.iter().map(|n| {
            let i = s.images.iter().position(|m| m == n).unwrap_or(0);
            format!(
                "warning: {n} is in only {} tracks; it may not be reconstructed",
                s.tracks_per_image[i]
            )
        }));
        Ok(lines)
    }
}

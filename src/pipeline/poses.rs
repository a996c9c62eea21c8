//! Stage `poses`: the images paired with the hand poses the robot reported.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::geometry::rigid::serde_rigid;
use crate::geometry::Rigid;
use crate::imageio::list_images;
use crate::options::Config;
use crate::poses::{self, PoseFormat};
use crate::runner::{hash_inputs, Stage, StageContext};
use crate::Error;

/// One image of the sequence and the hand pose the robot reported for it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    pub image: String,
    /// Hand coordinates to robot-base coordinates, translation in mm.
    #[serde(with = "serde_rigid")]
    pub base_from_hand: Rigid,
}

/// The `poses` stage's artifact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PosesArtifact {
    pub images_dir: PathBuf,
    pub pose_source: PathBuf,
    /// The format the file was read as (resolved when the option said `auto`).
    pub format: PoseFormat,
    pub frames: Vec<Frame>,
}

/// Reads and pairs the images and the poses: the pure part of the `poses` stage.
pub fn load_frames(config: &Config) -> Result<PosesArtifact, Error> {
    let folder = crate::imageio::scan_images(&config.inputs.images)?;
    for (name, why) in &folder.skipped {
        tracing::debug!(target: "armcal::poses", "skipped {name} in the images folder: {why}");
    }
    let images = folder.names;
    let format = match config.poses.format {
        PoseFormat::Auto => poses::detect_format(&config.inputs.poses)?,
        f => f,
    };
    let options = poses::PoseOptions {
        format,
        ..config.poses.clone()
    };
    let records = poses::read_poses(&config.inputs.poses, &options)?;
    let paired = poses::pair_with_images(&records, &images, &config.inputs.images)?;
    Ok(PosesArtifact {
        images_dir: config.inputs.images.clone(),
        pose_source: config.inputs.poses.clone(),
        format,
        frames: paired
            .into_iter()
            .map(|p| Frame {
                image: p.image,
                base_from_hand: p.base_from_hand,
            })
            .collect(),
    })
}

pub struct PosesStage;

pub const POSES_FILE: &str = "poses.json";

/// Largest distance between two hand positions of a sequence, mm, beyond which the lengths are
/// refused as read in the wrong unit (a robot arm's reach is a few metres; millimetres read as
/// metres multiply it by 1000), and beyond which they are only unusual (a gantry).
const MAX_HAND_SPREAD_MM: f64 = 20_000.0;
const WARN_HAND_SPREAD_MM: f64 = 5_000.0;
/// ... and the smallest: the method needs the camera to move by centimetres (metres read as
/// millimetres divide the travel by 1000); below the warning bound only a macro setup moves
/// so little.
const MIN_HAND_SPREAD_MM: f64 = 2.0;
const WARN_MIN_HAND_SPREAD_MM: f64 = 10.0;

#[derive(Debug, thiserror::Error)]
pub enum PosesStageError {
    #[error("the hand positions spread over {spread_mm:.0} mm ({:.1} m); no robot arm's hand travels that far in a calibration sequence (limit {MAX_HAND_SPREAD_MM:.0} mm): the pose file's lengths are most likely millimetres read as metres; pass --length-unit mm", spread_mm / 1000.0)]
    TooLarge { spread_mm: f64 },
    #[error("the hand positions spread over only {spread_mm:.3} mm; the calibration needs the camera to move by centimetres (limit {MIN_HAND_SPREAD_MM} mm): the pose file's lengths are most likely metres read as millimetres; pass --length-unit m")]
    TooSmall { spread_mm: f64 },
}

/// The largest distance between two hand positions, mm.
pub fn hand_spread_mm(frames: &[Frame]) -> f64 {
    let p: Vec<nalgebra::Vector3<f64>> = frames
        .iter()
        .map(|f| f.base_from_hand.translation.vector)
        .collect();
    let mut most = 0.0f64;
    for i in 0..p.len() {
        for j in i + 1..p.len() {
            most = most.max((p[i] - p[j]).norm());
        }
    }
    most
}

impl Stage for PosesStage {
    type Config = Config;
    type Error = Error;
    fn name(&self) -> &'static str {
        "poses"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &[]
    }
    fn options(&self, config: &Config) -> Result<serde_json::Value, Error> {
        Ok(serde_json::json!({
            "inputs": crate::options::to_json("inputs", &config.inputs)?,
            "poses": crate::options::to_json("poses", &config.poses)?,
        }))
    }
    fn external_inputs(&self, config: &Config) -> Result<BTreeMap<String, String>, Error> {
        let dir = &config.inputs.images;
        let mut files: Vec<(String, PathBuf)> = list_images(dir)?
            .into_iter()
            .map(|n| (format!("image:{n}"), dir.join(&n)))
            .collect();
        let p = &config.inputs.poses;
        if p.is_dir() {
            let entries = std::fs::read_dir(p).map_err(|source| poses::PoseError::Io {
                path: p.clone(),
                source,
            })?;
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                files.push((format!("poses:{name}"), e.path()));
            }
        } else if !p.is_file() {
            return Err(poses::PoseError::Io {
                path: p.clone(),
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
            }
            .into());
        } else {
            files.push(("poses".into(), p.clone()));
        }
        Ok(hash_inputs(files)?)
    }
    fn run(&self, ctx: &mut StageContext<Config>) -> Result<serde_json::Value, Error> {
        let artifact = load_frames(ctx.config)?;
        let spread_mm = hand_spread_mm(&artifact.frames);
        if artifact.frames.len() >= 2 {
            if spread_mm > MAX_HAND_SPREAD_MM {
                return Err(PosesStageError::TooLarge { spread_mm }.into());
            }
            if spread_mm < MIN_HAND_SPREAD_MM {
                return Err(PosesStageError::TooSmall { spread_mm }.into());
            }
        }
        ctx.write_json(POSES_FILE, &artifact)?;
        Ok(serde_json::json!({
            "images": artifact.frames.len(),
            "format": artifact.format.name(),
            "hand_spread_mm": spread_mm,
        }))
    }
    fn verify(&self, ws: &crate::runner::Workspace) -> Result<Vec<String>, Error> {
        let a: PosesArtifact = ws.read(&super::artifacts::POSES)?;
        let spread = hand_spread_mm(&a.frames);
        Ok(if spread > WARN_HAND_SPREAD_MM {
            vec![format!("warning: the hand positions spread over {:.1} m, more than an arm's usual reach; check the pose file's length unit (--length-unit)", spread / 1000.0)]
        } else if a.frames.len() >= 2 && spread < WARN_MIN_HAND_SPREAD_MM {
            vec![format!("warning: the hand positions spread over only {spread:.2} mm; check the pose file's length unit (--length-unit)")]
        } else {
            Vec::new()
        })
    }
}

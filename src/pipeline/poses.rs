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
    let images = list_images(&config.inputs.images)?;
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

impl Stage for PosesStage {
    fn name(&self) -> &'static str {
        "poses"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &[]
    }
    fn options(&self, config: &Config) -> serde_json::Value {
        serde_json::json!({ "inputs": config.inputs, "poses": config.poses })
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
    fn run(&self, ctx: &mut StageContext) -> Result<serde_json::Value, Error> {
        let artifact = load_frames(ctx.config)?;
        ctx.write_json(POSES_FILE, &artifact)?;
        Ok(serde_json::json!({
            "images": artifact.frames.len(),
            "format": artifact.format.name(),
        }))
    }
}

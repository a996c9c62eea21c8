//! Stage `poses`: the images paired with the hand poses the robot reported.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::geometry::rigid::serde_rigid;
use crate::geometry::Rigid;
use crate::imageio::list_images;
use crate::options::Config;
pub use crate::poses::PosesStageError;
use crate::poses::{self, PoseFormat};
use crate::poses::{
    MAX_HAND_SPREAD_MM, MIN_HAND_SPREAD_MM, WARN_HAND_SPREAD_MM, WARN_MIN_HAND_SPREAD_MM,
};
use crate::runner::{hash_inputs, JsonArtifact, Stage, StageContext};
use crate::Error;

/// The stage's [`PosesArtifact`] (JSON), as the stages after it read it.
pub const POSES: JsonArtifact<PosesArtifact> = JsonArtifact::new("poses", POSES_FILE);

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

/// What the poses stage reads of the configuration: where the data are and how to read the
/// pose file.
#[derive(Debug, Clone, Serialize)]
pub struct PosesStageOptions {
    pub inputs: crate::options::Inputs,
    pub poses: poses::PoseOptions,
}

/// Reads and pairs the images and the poses: the pure part of the `poses` stage.
pub fn load_frames(options: &PosesStageOptions) -> Result<PosesArtifact, Error> {
    let folder = crate::imageio::scan_images(&options.inputs.images)?;
    for (name, why) in &folder.skipped {
        tracing::debug!(target: "armcal::poses", "skipped {name} in the images folder: {why}");
    }
    let images = folder.names;
    let format = match options.poses.format {
        PoseFormat::Auto => poses::detect_format(&options.inputs.poses)?,
        f => f,
    };
    let reading = poses::PoseOptions {
        format,
        ..options.poses.clone()
    };
    let records = poses::read_poses(&options.inputs.poses, &reading)?;
    let paired = poses::pair_with_images(&records, &images, &options.inputs.images)?;
    Ok(PosesArtifact {
        images_dir: options.inputs.images.clone(),
        pose_source: options.inputs.poses.clone(),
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
    type Options = PosesStageOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "poses"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "pair the images with the pose file's hand poses"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &[]
    }
    fn options(&self, config: &Config) -> PosesStageOptions {
        PosesStageOptions {
            inputs: config.inputs.clone(),
            poses: config.poses.clone(),
        }
    }
    fn external_inputs(
        &self,
        options: &PosesStageOptions,
    ) -> Result<BTreeMap<String, String>, Error> {
        let dir = &options.inputs.images;
        let mut files: Vec<(String, PathBuf)> = list_images(dir)?
            .into_iter()
            .map(|n| (format!("image:{n}"), dir.join(&n)))
            .collect();
        let p = &options.inputs.poses;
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
    fn run(&self, ctx: &mut StageContext<PosesStageOptions>) -> Result<serde_json::Value, Error> {
        let artifact = load_frames(ctx.options)?;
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
        let a: PosesArtifact = ws.read(&POSES)?;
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

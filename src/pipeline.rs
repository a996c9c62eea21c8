//! The pipeline: its stages in order, each a pure function of typed inputs and options wrapped
//! for the [`runner`](crate::runner), and the driver behind `armcal run` and `armcal STAGE`.
//!
//! Stages built so far:
//! - `poses`: lists the images, reads the pose file, pairs them, writes `poses.json`
//!   (`base_from_hand` per image, mm).
//! - `motion`: the motion check of section 4.1 on the relative motions B_1i: `motion.json`,
//!   `motion.csv`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::geometry::rigid::serde_rigid;
use crate::geometry::Rigid;
use crate::imageio::list_images;
use crate::motion::{self, MotionReport, Verdict};
use crate::options::Config;
use crate::poses::{self, PoseFormat};
use crate::runner::{hash_inputs, RunnerError, Stage, StageContext, Status, Workspace};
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
pub const MOTION_FILE: &str = "motion.json";
pub const MOTION_CSV: &str = "motion.csv";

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

pub struct MotionStage;

impl Stage for MotionStage {
    fn name(&self) -> &'static str {
        "motion"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["poses"]
    }
    fn options(&self, config: &Config) -> serde_json::Value {
        serde_json::to_value(&config.motion).unwrap_or_default()
    }
    fn run(&self, ctx: &mut StageContext) -> Result<serde_json::Value, Error> {
        let poses: PosesArtifact = ctx.ws.read_json("poses", POSES_FILE)?;
        let hand: Vec<Rigid> = poses.frames.iter().map(|f| f.base_from_hand).collect();
        let report = motion::check(&hand, &ctx.config.motion);
        ctx.write(MOTION_CSV, report.to_csv().as_bytes())?;
        ctx.write_json(MOTION_FILE, &report)?;
        Ok(serde_json::json!({
            "motions": report.motions.len(),
            "verdict": report.verdict,
            "max_axis_angle_deg": report.max_axis_angle_deg,
            "max_axial_ratio": report.max_axial_ratio,
        }))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let report: MotionReport = ws.read_json("motion", MOTION_FILE)?;
        match report.verdict {
            Verdict::Fail => Err(Error::DegenerateMotion {
                summary: report.summary(),
            }),
            Verdict::Weak => Ok(vec![format!(
                "warning: the motions determine the calibration only weakly; expect large uncertainties.\n{}",
                report.summary()
            )]),
            Verdict::Pass => Ok(vec![report.summary()]),
        }
    }
}

/// Every stage built so far, in pipeline order.
pub fn stages() -> Vec<Box<dyn Stage>> {
    vec![Box::new(PosesStage), Box::new(MotionStage)]
}

/// The names of the stages, in order.
pub fn stage_names() -> Vec<&'static str> {
    stages().iter().map(|s| s.name()).collect()
}

/// What to run.
#[derive(Debug, Clone, Default)]
pub struct RunRequest {
    /// Run only this stage and what it needs (`armcal STAGE`); `None`: the whole pipeline.
    pub target: Option<String>,
    /// Rerun from this stage on, even where up to date.
    pub from: Option<String>,
    /// Stop after this stage.
    pub until: Option<String>,
    /// Rerun these stages even where up to date.
    pub force: Vec<String>,
}

fn index_of(names: &[&str], stage: &str) -> Result<usize, Error> {
    names
        .iter()
        .position(|n| *n == stage)
        .ok_or_else(|| RunnerError::UnknownStage(stage.to_string()).into())
}

/// Runs the requested stages in order, skipping those that are done, and verifying each.
pub fn run(
    ws: &Workspace,
    config: &Config,
    request: &RunRequest,
    log: &mut dyn FnMut(&str),
) -> Result<(), Error> {
    config.validate()?;
    let stages = stages();
    let names = stage_names();
    let from = request
        .from
        .as_deref()
        .map(|s| index_of(&names, s))
        .transpose()?;
    let until = request
        .until
        .as_deref()
        .map(|s| index_of(&names, s))
        .transpose()?;
    for f in &request.force {
        index_of(&names, f)?;
    }
    let selected: Vec<bool> = match &request.target {
        Some(t) => {
            let ti = index_of(&names, t)?;
            let mut needed = vec![false; stages.len()];
            needed[ti] = true;
            for i in (0..=ti).rev() {
                if needed[i] {
                    for up in stages[i].upstream() {
                        needed[index_of(&names, up)?] = true;
                    }
                }
            }
            needed
        }
        None => (0..stages.len())
            .map(|i| until.is_none_or(|u| i <= u))
            .collect(),
    };
    for (i, stage) in stages.iter().enumerate() {
        if !selected[i] {
            continue;
        }
        let name = stage.name();
        let forced = request.force.iter().any(|f| f == name) || from.is_some_and(|f| i >= f);
        let status = ws.status(stage.as_ref(), config)?;
        match (&status, forced) {
            (Status::Done, false) => log(&format!("[{name}] up to date, skipped")),
            _ => {
                let why = match &status {
                    Status::Done => "forced".to_string(),
                    other => other.label(),
                };
                log(&format!("[{name}] running ({why})"));
                let m = ws.execute(stage.as_ref(), config)?;
                log(&format!(
                    "[{name}] done in {:.2} s: {}",
                    m.wall_time_s, m.counts
                ));
            }
        }
        for line in stage.verify(ws)? {
            log(&format!("[{name}] {line}"));
        }
    }
    Ok(())
}

//! Stage `compare`: the paper's Table 1 for this dataset ([`crate::compare`]), from the
//! calibrate stage's artifact, the chessboard baselines' where stage `classical` has run, and
//! the ground truth where `ground_truth.json` lies beside the pose file (rendered data).
//! Artifacts: `compare.json`, `compare.md` (the same tables in Markdown, also printed).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::calibrate::sequence::SequenceProblem;
use crate::compare::{ArmcalCalibration, CompareInput};
use crate::options::Config;
use crate::render::GroundTruth;
use crate::runner::{JsonArtifact, Stage, StageContext, Workspace};
use crate::util::hash_file;
use crate::Error;

use super::calibrate::{metric_problem, CalibrationArtifact};
use super::chessboard::CornersArtifact;
use super::classical::ClassicalArtifact;
use super::poses::PosesArtifact;
use super::upgrade::UpgradeArtifact;

/// The stage's [`CompareArtifact`] (JSON), as the stages after it read it.
pub const COMPARE: JsonArtifact<CompareArtifact> = JsonArtifact::new("compare", COMPARE_FILE);

pub use crate::classical::CompareOptions;
pub use crate::compare::{markdown, CompareArtifact, HoldoutResult, Row, RowKind, TruthError};

pub const COMPARE_FILE: &str = "compare.json";
pub const COMPARE_MARKDOWN: &str = "compare.md";
/// The ground truth the renderer writes, looked for beside the pose file.
pub const GROUND_TRUTH_FILE: &str = "ground_truth.json";

pub struct CompareStage;

/// What the compare stage reads of the configuration: its own section, the metric fit's
/// (its hold-out refits with them), and the pose file, beside which the ground truth is
/// looked for.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CompareStageOptions {
    pub compare: CompareOptions,
    pub calibrate: crate::calibrate::CalibrateOptions,
    #[serde(rename = "inputs.poses")]
    pub pose_file: PathBuf,
}

fn ground_truth_path(options: &CompareStageOptions) -> Option<PathBuf> {
    let p = options.pose_file.parent()?.join(GROUND_TRUTH_FILE);
    p.is_file().then_some(p)
}

/// armcal's hold-out (crate::calibrate::holdout) from the upgrade's start.
fn armcal_holdout(
    problem: &SequenceProblem,
    calibrate: &crate::calibrate::CalibrateOptions,
    every: usize,
    views: usize,
) -> Option<crate::calibrate::Holdout> {
    let mut start = problem.model.clone();
    if !calibrate.skew {
        start.intrinsics.skew = 0.0;
    }
    crate::calibrate::holdout(
        &start,
        &problem.obs,
        &problem.hand_from_base,
        views,
        every,
        calibrate,
    )
}

/// The ground truth, read where the renderer left one beside the pose file.
fn read_ground_truth(p: &Path) -> Result<GroundTruth, Error> {
    let bytes = crate::util::fsio::read(p).map_err(crate::runner::RunnerError::from)?;
    Ok(
        serde_json::from_slice(&bytes).map_err(|e| crate::runner::RunnerError::Parse {
            path: p.to_path_buf(),
            message: e.to_string(),
        })?,
    )
}

/// The comparison from what the stages wrote: reads the artifacts, runs armcal's hold-out
/// where the calibrate stage's self-check left out other views, and compares.
pub fn compare(ws: &Workspace, options: &CompareStageOptions) -> Result<CompareArtifact, Error> {
    let calib: CalibrationArtifact = ws.read(&super::calibrate::CALIBRATION)?;
    let classical: Option<ClassicalArtifact> = ws
        .manifest("classical")
        .map(|_| ws.read(&super::classical::CLASSICAL))
        .transpose()?;
    let corners: Option<CornersArtifact> = classical
        .as_ref()
        .map(|_| ws.read(&super::chessboard::CORNERS))
        .transpose()?;
    let truth = match ground_truth_path(options) {
        Some(p) => Some((read_ground_truth(&p)?, p)),
        None => None,
    };
    let every = options.compare.holdout_every;
    // The calibrate stage's own check where it held out the same views; otherwise the same
    // check from the upgrade's start.
    let own = calib.holdout.as_ref().filter(|h| h.every == every);
    let rerun = if own.is_none() && every >= 2 {
        let poses: PosesArtifact = ws.read(&super::poses::POSES)?;
        let up: UpgradeArtifact = ws.read(&super::upgrade::UPGRADE)?;
        let problem = metric_problem(ws, &poses, &up)?;
        armcal_holdout(&problem, &options.calibrate, every, poses.frames.len())
    } else {
        None
    };
    let armcal_holdout = own.or(rerun.as_ref());
    let views = calib
        .fit
        .rms_per_view_px
        .iter()
        .filter(|v| v.is_some())
        .count();
    Ok(crate::compare::compare(&CompareInput {
        armcal: ArmcalCalibration {
            image_size: (calib.image_width, calib.image_height),
            intrinsics: calib.intrinsics,
            distortion: calib.distortion,
            std_dev: &calib.std_dev,
            hand_from_cam: calib.hand_eye.hand_from_cam,
            hand_eye_rotation_std_deg: calib.hand_eye_rotation_std_deg,
            rms_px: calib.fit.rms_px,
            views,
        },
        armcal_holdout,
        classical: classical
            .as_ref()
            .zip(corners.as_ref())
            .map(|(c, k)| (c, k.images.as_slice())),
        truth: truth.as_ref().map(|(t, p)| (t, p.clone())),
        holdout_every: every,
    }))
}

impl Stage for CompareStage {
    type Config = Config;
    type Options = CompareStageOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "compare"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "the paper's Table 1: classical rows, armcal's, the ground truth where known, and the hold-out prediction error (compare.json, compare.md)"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &[
            "poses",
            "features",
            "tracks",
            "projective",
            "upgrade",
            "calibrate",
        ]
    }
    fn options(&self, config: &Config) -> CompareStageOptions {
        CompareStageOptions {
            compare: config.compare.clone(),
            calibrate: config.calibrate.clone(),
            pose_file: config.inputs.poses.clone(),
        }
    }
    fn optional_upstream(&self) -> &'static [&'static str] {
        &["chessboard", "classical"]
    }
    /// The ground truth's hash (or its absence) is an input: it appearing reruns the table.
    fn external_inputs(
        &self,
        options: &CompareStageOptions,
    ) -> Result<BTreeMap<String, String>, Error> {
        let mut m = BTreeMap::new();
        let value = match ground_truth_path(options) {
            Some(p) => hash_file(&p).map_err(|source| crate::runner::RunnerError::Hash {
                path: p.clone(),
                source,
            })?,
            None => "absent".into(),
        };
        m.insert(GROUND_TRUTH_FILE.to_string(), value);
        Ok(m)
    }
    fn run(&self, ctx: &mut StageContext<CompareStageOptions>) -> Result<serde_json::Value, Error> {
        let a = compare(ctx.ws, ctx.options)?;
        ctx.write_json(COMPARE_FILE, &a)?;
        ctx.write(COMPARE_MARKDOWN, markdown(&a).as_bytes())?;
        Ok(serde_json::json!({
            "rows": a.rows.len(),
            "holdout": a.holdout.iter().map(|h| (h.method.clone(), h.prediction.median_px)).collect::<Vec<_>>(),
        }))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let a: CompareArtifact = ws.read(&COMPARE)?;
        let mut lines = vec![format!(
            "{} rows{}",
            a.rows.len(),
            if a.ground_truth.is_some() {
                ", with the ground truth"
            } else {
                ""
            }
        )];
        for h in &a.holdout {
            lines.push(format!(
                "hold-out {}: {} predictions, median {:.3} px, RMS {:.3} px",
                h.method, h.prediction.count, h.prediction.median_px, h.prediction.rms_px
            ));
        }
        Ok(lines)
    }
}

//! Stage `classical`: the chessboard baselines ([`crate::classical`]) on the corners of stage
//! `chessboard` and the robot poses: the corner order made consistent across images, OpenCV's
//! calibrateCamera on all views and on disjoint subsets, the seven OpenCV hand-eye methods,
//! the joint refinement with the robot poses held fixed (started from each method, the best
//! kept), and the hold-out prediction check. Artifact: `classical.json`.

use crate::classical::baseline::{baseline, BaselineInput};
use crate::classical::DistortionModel;
use crate::geometry::Rigid;
use crate::options::Config;
use crate::runner::{JsonArtifact, Stage, StageContext, Workspace};
use crate::Error;

use super::chessboard::CornersArtifact;
use super::poses::PosesArtifact;

/// The stage's [`ClassicalArtifact`] (JSON), as the stages after it read it.
pub const CLASSICAL: JsonArtifact<ClassicalArtifact> =
    JsonArtifact::new("classical", CLASSICAL_FILE);

pub const CLASSICAL_FILE: &str = "classical.json";

pub use crate::classical::baseline::{Baseline as ClassicalArtifact, Dropped, Holdout};

pub struct ClassicalStage;

/// What the classical stage reads of the configuration: its own section, the metric fit's
/// distortion model (the baseline fits the same one), and the comparison's hold-out interval
/// (the baseline's hold-out check leaves out the same views).
#[derive(Debug, Clone, serde::Serialize)]
pub struct ClassicalStageOptions {
    pub classical: crate::classical::ClassicalOptions,
    #[serde(rename = "calibrate.tangential")]
    pub tangential: bool,
    #[serde(rename = "calibrate.k3")]
    pub k3: bool,
    #[serde(rename = "compare.holdout_every")]
    pub holdout_every: usize,
}

impl Stage for ClassicalStage {
    type Config = Config;
    type Options = ClassicalStageOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "classical"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "the classical baseline on a visible chessboard: calibrateCamera (all views and disjoint subsets), the OpenCV hand-eye methods, the joint refinement, the hold-out check"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["poses", "chessboard"]
    }
    fn options(&self, config: &Config) -> ClassicalStageOptions {
        ClassicalStageOptions {
            classical: config.classical.clone(),
            tangential: config.calibrate.tangential,
            k3: config.calibrate.k3,
            holdout_every: config.compare.holdout_every,
        }
    }
    fn run(
        &self,
        ctx: &mut StageContext<ClassicalStageOptions>,
    ) -> Result<serde_json::Value, Error> {
        let poses: PosesArtifact = ctx.ws.read(&super::poses::POSES)?;
        let found: CornersArtifact = ctx.ws.read(&super::chessboard::CORNERS)?;
        let names: Vec<String> = found.images.iter().map(|c| c.image.clone()).collect();
        let corners: Vec<Option<Vec<[f64; 2]>>> =
            found.images.iter().map(|c| c.corners.clone()).collect();
        let base_from_hand: Vec<Rigid> = poses.frames.iter().map(|f| f.base_from_hand).collect();
        let model = DistortionModel {
            tangential: ctx.options.tangential,
            k3: ctx.options.k3,
        };
        let (art, notes) = baseline(
            &BaselineInput {
                board: &found.board,
                size: (found.width, found.height),
                names: &names,
                corners: &corners,
                base_from_hand: &base_from_hand,
            },
            &ctx.options.classical,
            model,
            ctx.options.holdout_every,
        )?;
        for n in notes {
            ctx.note(n);
        }
        ctx.write_json(CLASSICAL_FILE, &art)?;
        Ok(serde_json::json!({
            "views": art.images.len(),
            "reversed": art.reversed.len(),
            "dropped": art.dropped.len(),
            "calibrate_camera_rms_px": art.all_views.rms_px,
            "joint_rms_px": art.joint.rms_px,
        }))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let a: ClassicalArtifact = ws.read(&CLASSICAL)?;
        let c = &a.all_views.intrinsics;
        let j = &a.joint.model.intrinsics;
        let mut lines = vec![
            format!(
                "{} views used, {} reversed to a consistent corner order, {} dropped",
                a.images.len(),
                a.reversed.len(),
                a.dropped.len()
            ),
            format!(
                "calibrateCamera (all views): alpha_u {:.2} alpha_v {:.2} u0 {:.2} v0 {:.2} k1 {:.4} k2 {:.4}, RMS {:.3} px",
                c.alpha_u, c.alpha_v, c.u0, c.v0, a.all_views.distortion.k1, a.all_views.distortion.k2, a.all_views.rms_px
            ),
        ];
        if let Some(b) = &a.bowed {
            let c = &b.calibration.intrinsics;
            lines.push(format!(
                "calibrateCamera's model, bowed board: alpha_u {:.2} alpha_v {:.2} u0 {:.2} v0 {:.2}, RMS {:.3} px; bow ({:+.3}, {:+.3}, {:+.3}) mm at 100 mm, corners {:+.2}..{:+.2} mm off the plane",
                c.alpha_u, c.alpha_v, c.u0, c.v0, b.calibration.rms_px, b.bow_mm[0], b.bow_mm[1], b.bow_mm[2], b.corner_heights_mm[0], b.corner_heights_mm[1]
            ));
        }
        if let Some(r) = &a.released {
            let c = &r.calibration.intrinsics;
            lines.push(format!(
                "calibrateCameraRO (board points released): alpha_u {:.2} alpha_v {:.2} u0 {:.2} v0 {:.2}, RMS {:.3} px; the board {:+.2}..{:+.2} mm out of its plane",
                c.alpha_u, c.alpha_v, c.u0, c.v0, r.calibration.rms_px, r.board.out_of_plane_mm[0], r.board.out_of_plane_mm[1]
            ));
        }
        for e in &a.hand_eye {
            let t = e.hand_from_cam.translation.vector;
            let r = e.hand_from_cam.rotation.scaled_axis().map(f64::to_degrees);
            lines.push(format!(
                "hand-eye {:<20} hand_from_cam rotation ({:.3}, {:.3}, {:.3}) deg, translation ({:.2}, {:.2}, {:.2}) mm",
                e.method.label(), r.x, r.y, r.z, t.x, t.y, t.z
            ));
        }
        let t = a.joint.model.cam_from_hand.inverse().translation.vector;
        lines.push(format!(
            "joint fit (poses fixed, from {}): alpha_u {:.2} alpha_v {:.2} u0 {:.2} v0 {:.2}, hand_from_cam translation ({:.2}, {:.2}, {:.2}) mm, RMS {:.3} px",
            a.joint_start.label(), j.alpha_u, j.alpha_v, j.u0, j.v0, t.x, t.y, t.z, a.joint.rms_px
        ));
        if let Some(h) = &a.holdout {
            lines.push(format!(
                "hold-out ({} views predicted from their robot poses): median {:.3} px, RMS {:.3} px, 90% {:.3} px",
                h.test_images.len(), h.prediction.median_px, h.prediction.rms_px, h.prediction.p90_px
            ));
        }
        Ok(lines)
    }
}

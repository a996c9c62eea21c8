//! Stage `classical`: the chessboard baselines ([`crate::classical`]) on the corners of stage
//! `chessboard` and the robot poses: the corner order made consistent across images, OpenCV's
//! calibrateCamera on all views and on disjoint subsets, the seven OpenCV hand-eye methods,
//! the joint refinement with the robot poses held fixed (started from each method, the best
//! kept), and the hold-out prediction check. Artifact: `classical.json`.

use serde::{Deserialize, Serialize};

use crate::classical::bowed::{self, BowedCalibration};
use crate::classical::corners::{check_order, reversed};
use crate::classical::joint::{self, CornerObs, JointFit, JointModel};
use crate::classical::{
    calibrate_camera, calibrate_camera_released, drop_inconsistent_views, hand_eye, is_held_out,
    mean_base_from_target, Board, ClassicalError, DistortionModel, ErrorSummary, HandEyeEstimate,
    HandEyeMethod, IntrinsicCalibration, ReleasedCalibration, MIN_SUBSET_VIEWS,
};
use crate::geometry::Rigid;
use crate::options::Config;
use crate::runner::{Stage, StageContext, Workspace};
use crate::Error;

use super::chessboard::CornersArtifact;
use super::poses::PosesArtifact;

pub const CLASSICAL_FILE: &str = "classical.json";

/// Views the baseline needs at least (calibrateCamera and hand-eye).
const MIN_VIEWS: usize = 4;
/// Hand-eye starts of the joint fit closer than this to an earlier start are skipped.
const DUPLICATE_START_DEG: f64 = 0.5;
const DUPLICATE_START_MM: f64 = 5.0;

/// A view left out, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dropped {
    pub image: String,
    pub reason: String,
}

/// Calibrate on the views not held out, predict the held-out views' corners from their robot
/// poses.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Holdout {
    pub every: usize,
    pub train_images: Vec<String>,
    pub test_images: Vec<String>,
    pub fit_rms_px: f64,
    pub prediction: ErrorSummary,
    /// Per held-out image: the RMS prediction error of its corners, px.
    pub per_image_rms_px: Vec<(String, f64)>,
    /// The joint fit on the training views alone.
    #[serde(default)]
    pub model: Option<JointModel>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ClassicalArtifact {
    pub board: Board,
    pub image_width: u32,
    pub image_height: u32,
    /// The images used (board found, order consistent), in order.
    pub images: Vec<String>,
    /// Their indices in the image list.
    pub image_indices: Vec<usize>,
    /// Images whose corner order was reversed to agree with the others.
    pub reversed: Vec<String>,
    pub dropped: Vec<Dropped>,
    /// Per used image: the median angle discrepancy of the order check, deg.
    pub order_discrepancy_deg: Vec<f64>,
    pub distortion_model: DistortionModel,
    /// calibrateCamera on all used views.
    pub all_views: IntrinsicCalibration,
    /// calibrateCameraRO on all used views (board points released), where asked for.
    #[serde(default)]
    pub released: Option<ReleasedCalibration>,
    /// calibrateCamera's model with a bowed board (`classical::bowed`), where asked for.
    #[serde(default)]
    pub bowed: Option<BowedCalibration>,
    /// calibrateCamera on disjoint subsets (view k goes to subset k mod n).
    pub subsets: Vec<IntrinsicCalibration>,
    /// Every OpenCV hand-eye method, on the board poses of `all_views`.
    pub hand_eye: Vec<HandEyeEstimate>,
    /// The joint refinement (robot poses fixed), from the start that ended lowest.
    pub joint: JointFit,
    pub joint_start: HandEyeMethod,
    pub holdout: Option<Holdout>,
}

pub struct ClassicalStage;

fn hand_from_base(poses: &PosesArtifact) -> Vec<Rigid> {
    poses
        .frames
        .iter()
        .map(|f| f.base_from_hand.inverse())
        .collect()
}

/// The joint fit from every hand-eye estimate; the lowest RMS is kept.
fn best_joint(
    board: &Board,
    calib: &IntrinsicCalibration,
    estimates: &[HandEyeEstimate],
    base_from_hand: &[Rigid],
    obs: &[CornerObs],
    hand_from_base: &[Rigid],
    model: DistortionModel,
) -> Option<(JointFit, HandEyeMethod)> {
    let poses_used: Vec<Rigid> = calib.views.iter().map(|&i| base_from_hand[i]).collect();
    // Starts within 0.5 deg and 5 mm of an earlier one end in the same minimum: skipped.
    let mut starts: Vec<&HandEyeEstimate> = Vec::new();
    for e in estimates {
        let near = starts.iter().any(|s| {
            let d = s.hand_from_cam.inverse() * e.hand_from_cam;
            d.rotation.angle().to_degrees() < DUPLICATE_START_DEG
                && d.translation.vector.norm() < DUPLICATE_START_MM
        });
        if !near {
            starts.push(e);
        }
    }
    starts
        .into_iter()
        .map(|e| {
            let start = JointModel {
                intrinsics: calib.intrinsics,
                distortion: calib.distortion,
                cam_from_hand: e.hand_from_cam.inverse(),
                base_from_target: mean_base_from_target(
                    &poses_used,
                    &e.hand_from_cam,
                    &calib.cam_from_target,
                ),
            };
            (
                joint::fit(
                    start,
                    &board.object_points(),
                    obs,
                    hand_from_base,
                    model,
                    false,
                ),
                e.method,
            )
        })
        .filter(|(f, _)| f.rms_px.is_finite())
        .min_by(|a, b| a.0.rms_px.total_cmp(&b.0.rms_px))
}

/// The views whose corner order agrees with the robot motions (Tsai and Lenz's order check),
/// each in the order that agrees (those reversed named), with the discrepancy of each; a view
/// that agrees in neither direction goes to `dropped`.
#[allow(clippy::type_complexity)]
fn order_checked(
    board: &Board,
    mut views: Vec<(usize, Vec<[f64; 2]>)>,
    base_from_hand: &[Rigid],
    cam_from_target: &[Rigid],
    poses: &PosesArtifact,
    max_discrepancy_deg: f64,
    dropped: &mut Vec<Dropped>,
) -> Result<(Vec<(usize, Vec<[f64; 2]>)>, Vec<String>, Vec<f64>), ClassicalError> {
    let used_poses: Vec<Rigid> = views.iter().map(|(i, _)| base_from_hand[*i]).collect();
    let check = check_order(board, &used_poses, cam_from_target);
    let mut reversed_images = Vec::new();
    let mut kept = Vec::new();
    let mut discrepancy = Vec::new();
    for (k, (i, c)) in views.drain(..).enumerate() {
        let name = poses.frames[i].image.clone();
        if check.discrepancy_deg[k] > max_discrepancy_deg {
            dropped.push(Dropped {
                image: name,
                reason: format!(
                    "corner order agrees with the robot motions in neither direction (median discrepancy {:.2} deg)",
                    check.discrepancy_deg[k]
                ),
            });
            continue;
        }
        let c = if check.flipped[k] {
            reversed_images.push(name);
            reversed(&c)
        } else {
            c
        };
        discrepancy.push(check.discrepancy_deg[k]);
        kept.push((i, c));
    }
    let views = kept;
    if views.len() < MIN_VIEWS {
        return Err(ClassicalError::TooFewViews {
            found: views.len(),
            needed: MIN_VIEWS,
            what: "the classical calibration after the order check".into(),
        });
    }
    Ok((views, reversed_images, discrepancy))
}

/// The hold-out: the joint fit on the training views (all but every `every`-th), from the
/// full fit's values, predicting the others from their robot poses; `None` where too few
/// views remain on either side.
fn joint_holdout(
    board: &Board,
    joint_fit: &JointFit,
    views: &[(usize, Vec<[f64; 2]>)],
    hfb: &[Rigid],
    model: DistortionModel,
    every: usize,
    poses: &PosesArtifact,
) -> Option<Holdout> {
    // Hold-out: the joint fit on the training views, from the full fit's values.
    let train_views = views
        .iter()
        .filter(|(i, _)| !is_held_out(*i, every))
        .count();
    if every >= 2 && train_views >= MIN_VIEWS && train_views < views.len() {
        let joint::Holdout {
            fit: f,
            errors,
            per_view_rms_px,
        } = joint::holdout(
            joint_fit.model.clone(),
            &board.object_points(),
            &views,
            &hfb,
            model,
            every,
        );
        let per_image: Vec<(String, f64)> = per_view_rms_px
            .into_iter()
            .map(|(i, r)| (poses.frames[i].image.clone(), r))
            .collect();
        Some(Holdout {
            every,
            train_images: views
                .iter()
                .filter(|(i, _)| !is_held_out(*i, every))
                .map(|(i, _)| poses.frames[*i].image.clone())
                .collect(),
            test_images: per_image.iter().map(|p| p.0.clone()).collect(),
            fit_rms_px: f.rms_px,
            prediction: ErrorSummary::of(&errors),
            per_image_rms_px: per_image,
            model: Some(f.model),
        })
    } else {
        None
    }
}

/// The views whose board was found, as (image, corners), and the others as dropped.
#[allow(clippy::type_complexity)]
fn found_views(found: &CornersArtifact) -> (Vec<(usize, Vec<[f64; 2]>)>, Vec<Dropped>) {
    let views: Vec<(usize, Vec<[f64; 2]>)> = found
        .images
        .iter()
        .enumerate()
        .filter_map(|(i, c)| c.corners.clone().map(|c| (i, c)))
        .collect();
    let dropped: Vec<Dropped> = found
        .images
        .iter()
        .filter(|c| c.corners.is_none())
        .map(|c| Dropped {
            image: c.image.clone(),
            reason: "board not found".into(),
        })
        .collect();
    (views, dropped)
}

/// The views `keep` selects (by their rank among `views`), as (image, corners).
fn view_refs<'a>(
    views: &'a [(usize, Vec<[f64; 2]>)],
    keep: &dyn Fn(usize) -> bool,
) -> Vec<(usize, &'a [[f64; 2]])> {
    views
        .iter()
        .enumerate()
        .filter(|(k, _)| keep(*k))
        .map(|(_, (i, c))| (*i, c.as_slice()))
        .collect()
}

/// calibrateCamera on `n_sub` disjoint subsets of the views (every `n_sub`-th from each
/// start), for the spread of its figures; none below two subsets.
fn subset_calibrations(
    board: &Board,
    size: (u32, u32),
    views: &[(usize, Vec<[f64; 2]>)],
    n_sub: usize,
    model: DistortionModel,
) -> Result<Vec<crate::classical::IntrinsicCalibration>, ClassicalError> {
    let mut subsets = Vec::new();
    if n_sub >= 2 {
        for s in 0..n_sub {
            subsets.push(calibrate_camera(
                board,
                size,
                &view_refs(views, &|k| k % n_sub == s),
                model,
            )?);
        }
    }
    Ok(subsets)
}

impl Stage for ClassicalStage {
    type Config = Config;
    type Error = Error;
    fn name(&self) -> &'static str {
        "classical"
    }
    fn about(&self) -> &'static str {
        "the classical baseline on a visible chessboard: calibrateCamera (all views and disjoint subsets), the OpenCV hand-eye methods, the joint refinement, the hold-out check"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["poses", "chessboard"]
    }
    fn options(&self, config: &Config) -> Result<serde_json::Value, Error> {
        Ok(serde_json::json!({
            "classical": crate::options::to_json("classical", &config.classical)?,
            "tangential": config.calibrate.tangential,
            "k3": config.calibrate.k3,
            "holdout_every": config.compare.holdout_every,
        }))
    }
    fn run(&self, ctx: &mut StageContext<Config>) -> Result<serde_json::Value, Error> {
        let o = &ctx.config.classical;
        let poses: PosesArtifact = ctx.ws.read(&super::artifacts::POSES)?;
        let found: CornersArtifact = ctx.ws.read(&super::artifacts::CORNERS)?;
        let board = found.board;
        let model = DistortionModel {
            tangential: ctx.config.calibrate.tangential,
            k3: ctx.config.calibrate.k3,
        };
        let size = (found.width, found.height);
        let base_from_hand: Vec<Rigid> = poses.frames.iter().map(|f| f.base_from_hand).collect();
        let hfb = hand_from_base(&poses);
        let (mut views, mut dropped) = found_views(&found);
        if views.len() < MIN_VIEWS {
            return Err(ClassicalError::TooFewViews {
                found: views.len(),
                needed: MIN_VIEWS,
                what: "the classical calibration".into(),
            }
            .into());
        }
        // The order check needs board poses: calibrateCamera does not mind the order. A wrong
        // detection spoils it for every view, so such views go first.
        let (first, inconsistent) =
            drop_inconsistent_views(&board, size, &mut views, model, MIN_VIEWS)?;
        dropped.extend(inconsistent.iter().map(|d| Dropped {
            image: poses.frames[d.image].image.clone(),
            reason: format!(
                "corners inconsistent with the other views (calibrateCamera RMS {:.3} px with it, {:.3} px without)",
                d.rms_with_px, d.rms_without_px
            ),
        }));
        let (views, reversed_images, discrepancy) = order_checked(
            &board,
            views,
            &base_from_hand,
            &first.cam_from_target,
            &poses,
            o.max_order_discrepancy_deg,
            &mut dropped,
        )?;
        let all = calibrate_camera(&board, size, &view_refs(&views, &|_| true), model)?;
        let n_sub = o.subsets.min(views.len() / MIN_SUBSET_VIEWS);
        let subsets = subset_calibrations(&board, size, &views, n_sub, model)?;
        let released = if o.release_board {
            match calibrate_camera_released(&board, size, &view_refs(&views, &|_| true), model) {
                Ok(r) => Some(r),
                Err(e) => {
                    ctx.note(format!(
                        "calibrateCameraRO failed ({e}); its row is left out"
                    ));
                    None
                }
            }
        } else {
            None
        };
        let bowed = o.bow_board.then(|| {
            let images: Vec<&[[f64; 2]]> = views.iter().map(|(_, c)| c.as_slice()).collect();
            bowed::fit(&board, &all, &images, model)
        });
        let poses_used: Vec<Rigid> = all.views.iter().map(|&i| base_from_hand[i]).collect();
        let estimates: Vec<HandEyeEstimate> = HandEyeMethod::ALL
            .iter()
            .map(|&m| hand_eye(m, &poses_used, &all.cam_from_target))
            .collect::<Result<_, _>>()?;
        let obs = joint::observations(&views, |_| true);
        let (joint_fit, joint_start) =
            best_joint(&board, &all, &estimates, &base_from_hand, &obs, &hfb, model).ok_or(
                ClassicalError::TooFewViews {
                    found: views.len(),
                    needed: MIN_VIEWS,
                    what: "a finite joint refinement".into(),
                },
            )?;
        let every = ctx.config.compare.holdout_every;
        let holdout = joint_holdout(&board, &joint_fit, &views, &hfb, model, every, &poses);
        let art = ClassicalArtifact {
            board,
            image_width: size.0,
            image_height: size.1,
            images: views
                .iter()
                .map(|(i, _)| poses.frames[*i].image.clone())
                .collect(),
            image_indices: views.iter().map(|(i, _)| *i).collect(),
            reversed: reversed_images,
            dropped,
            order_discrepancy_deg: discrepancy,
            distortion_model: model,
            all_views: all,
            released,
            bowed,
            subsets,
            hand_eye: estimates,
            joint: joint_fit,
            joint_start,
            holdout,
        };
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
        let a: ClassicalArtifact = ws.read(&super::artifacts::CLASSICAL)?;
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

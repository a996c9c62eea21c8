//! Stage `compare`: the paper's Table 1 for this dataset. Rows for the classical calibrations
//! (calibrateCamera on all views and on disjoint subsets, the seven hand-eye methods, the
//! joint refinement) when stage `classical` has run, for armcal's pattern-free calibration,
//! and for the ground truth where `ground_truth.json` lies beside the pose file (rendered
//! data), with every row's error against it. Columns: alpha_u, alpha_v, alpha_u/alpha_v, r,
//! u0, v0, the distortion, the hand-eye rotation (angle-axis) and translation, their
//! differences from armcal's and the joint fit's, and the reprojection RMS.
//!
//! The hold-out check needs no ground truth: every n-th image is left out, each method is
//! fitted on the others (armcal's metric fit on the tracks of the training images, started from
//! the upgrade; the classical joint fit on their corners), and the left-out images are
//! predicted from their robot poses alone: where the scene's points (armcal) or the board's
//! corners (classical) appear. The error of that prediction is what a robot user meets.
//! The chessboard also judges every camera model, armcal's included: with a row's intrinsics
//! and distortion held fixed and each board pose refitted, what the corners have left over
//! says whether the board can tell that model from calibrateCamera's (`classical::pnp`).
//! Artifacts: `compare.json`, `compare.md` (the same tables in Markdown, also printed).

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::classical::corners::reversed;
use crate::classical::{pnp, ErrorSummary};
use crate::geometry::rotation::angle_between_deg;
use crate::geometry::{Camera, Distortion, Intrinsics, Rigid, RigidMatrix};
use crate::options::Config;
use crate::render::GroundTruth;
use crate::runner::{Stage, StageContext, Workspace};
use crate::util::hash_file;
use crate::Error;

use super::calibrate::{metric_problem, CalibrationArtifact};
use super::chessboard::CornersArtifact;
use super::classical::ClassicalArtifact;
use super::poses::PosesArtifact;
use super::upgrade::UpgradeArtifact;
use crate::calibrate::sequence::SequenceProblem;

pub const COMPARE_FILE: &str = "compare.json";
pub const COMPARE_MARKDOWN: &str = "compare.md";
/// The ground truth the renderer writes, looked for beside the pose file.
pub const GROUND_TRUTH_FILE: &str = "ground_truth.json";

pub use crate::classical::CompareOptions;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RowKind {
    Truth,
    Classical,
    Armcal,
}

/// A row's errors against the ground truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthError {
    /// (alpha_u, alpha_v) relative error, %.
    pub focal_pct: Option<[f64; 2]>,
    /// Distance of (u0, v0) from the truth, px.
    pub principal_point_px: Option<f64>,
    pub rotation_deg: Option<f64>,
    pub translation_mm: Option<f64>,
}

/// One row of the table; `None` where the method does not estimate the quantity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub label: String,
    pub kind: RowKind,
    pub views: Option<usize>,
    pub intrinsics: Option<Intrinsics>,
    /// Standard deviations in the same layout, where the method gives them.
    pub intrinsics_std: Option<Intrinsics>,
    pub distortion: Option<Distortion>,
    pub hand_from_cam: Option<RigidMatrix>,
    pub hand_eye_rotation_std_deg: Option<f64>,
    pub rms_px: Option<f64>,
    pub truth_error: Option<TruthError>,
    /// Hand-eye differences (rotation deg, translation mm) from armcal's and from the
    /// classical joint fit's.
    pub vs_armcal: Option<[f64; 2]>,
    pub vs_joint: Option<[f64; 2]>,
    /// The chessboard's corners under this row's intrinsics and distortion, every board pose
    /// refitted ([`crate::classical::pnp`]): the board's verdict on the camera model.
    #[serde(default)]
    pub board_check: Option<ErrorSummary>,
    /// The angle between this row's and armcal's rays through the image centre, in the hand
    /// frame, deg (a hand-eye row takes calibrateCamera's intrinsics). Unlike the hand-eye
    /// rotation, it does not count a principal point shift that the rotation absorbs
    /// (12 px ~ 0.6 deg at these focal lengths): it compares where the camera looks.
    #[serde(default)]
    pub centre_ray_vs_armcal_deg: Option<f64>,
}

impl Row {
    /// A row that estimates nothing yet, with nothing derived from the others yet (the
    /// comparisons are filled in once all rows are there).
    fn new(label: impl Into<String>, kind: RowKind) -> Row {
        Row {
            label: label.into(),
            kind,
            views: None,
            intrinsics: None,
            intrinsics_std: None,
            distortion: None,
            hand_from_cam: None,
            hand_eye_rotation_std_deg: None,
            rms_px: None,
            truth_error: None,
            vs_armcal: None,
            vs_joint: None,
            board_check: None,
            centre_ray_vs_armcal_deg: None,
        }
    }
}

/// One method's hold-out result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HoldoutResult {
    pub method: String,
    pub train_views: usize,
    pub test_views: usize,
    pub fit_rms_px: f64,
    pub prediction: ErrorSummary,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CompareArtifact {
    pub rows: Vec<Row>,
    pub holdout_every: usize,
    pub holdout: Vec<HoldoutResult>,
    pub ground_truth: Option<PathBuf>,
    pub notes: Vec<String>,
}

pub struct CompareStage;

fn ground_truth_path(config: &Config) -> Option<PathBuf> {
    let p = config.inputs.poses.parent()?.join(GROUND_TRUTH_FILE);
    p.is_file().then_some(p)
}

fn hand_eye_diff(a: &Rigid, b: &Rigid) -> [f64; 2] {
    [
        angle_between_deg(
            &a.rotation.to_rotation_matrix(),
            &b.rotation.to_rotation_matrix(),
        ),
        (a.translation.vector - b.translation.vector).norm(),
    ]
}

fn truth_error(
    truth: &GroundTruth,
    intrinsics: Option<&Intrinsics>,
    hand_from_cam: Option<&Rigid>,
) -> TruthError {
    let t = &truth.camera.intrinsics;
    TruthError {
        focal_pct: intrinsics.map(|c| {
            [
                100.0 * (c.alpha_u - t.alpha_u) / t.alpha_u,
                100.0 * (c.alpha_v - t.alpha_v) / t.alpha_v,
            ]
        }),
        principal_point_px: intrinsics.map(|c| (c.u0 - t.u0).hypot(c.v0 - t.v0)),
        rotation_deg: hand_from_cam.map(|h| hand_eye_diff(h, &truth.hand_from_cam)[0]),
        translation_mm: hand_from_cam.map(|h| hand_eye_diff(h, &truth.hand_from_cam)[1]),
    }
}

/// armcal's hold-out (crate::calibrate::holdout) from the upgrade's start.
fn armcal_holdout(
    problem: &SequenceProblem,
    config: &Config,
    every: usize,
    views: usize,
) -> Option<HoldoutResult> {
    let mut start = problem.model.clone();
    if !config.calibrate.skew {
        start.intrinsics.skew = 0.0;
    }
    let h = crate::calibrate::holdout(
        &start,
        &problem.obs,
        &problem.hand_from_base,
        views,
        every,
        &config.calibrate,
    )?;
    Some(holdout_row(&h))
}

fn holdout_row(h: &crate::calibrate::Holdout) -> HoldoutResult {
    HoldoutResult {
        method: "armcal (pattern-free)".into(),
        train_views: h.train_views,
        test_views: h.test_views,
        fit_rms_px: h.fit_rms_px,
        prediction: h.prediction.clone(),
    }
}

fn classical_rows(c: &ClassicalArtifact) -> Vec<Row> {
    let mut rows = Vec::new();
    let intrinsic_row = |label: String, k: &crate::classical::IntrinsicCalibration| Row {
        views: Some(k.views.len()),
        intrinsics: Some(k.intrinsics),
        intrinsics_std: k.intrinsics_std,
        distortion: Some(k.distortion),
        rms_px: Some(k.rms_px),
        ..Row::new(label, RowKind::Classical)
    };
    rows.push(intrinsic_row(
        "calibrateCamera, all views".into(),
        &c.all_views,
    ));
    if let Some(b) = &c.bowed {
        rows.push(intrinsic_row(
            format!(
                "calibrateCamera's model, bowed board (corners {:+.2}..{:+.2} mm off the plane)",
                b.corner_heights_mm[0], b.corner_heights_mm[1]
            ),
            &b.calibration,
        ));
    }
    if let Some(r) = &c.released {
        let b = &r.board;
        rows.push(intrinsic_row(
            format!(
                "calibrateCameraRO, board points refined (out of plane {:+.2}..{:+.2} mm)",
                b.out_of_plane_mm[0], b.out_of_plane_mm[1]
            ),
            &r.calibration,
        ));
    }
    let n = c.subsets.len();
    for (s, k) in c.subsets.iter().enumerate() {
        rows.push(intrinsic_row(
            format!("calibrateCamera, subset {} of {n}", s + 1),
            k,
        ));
    }
    for e in &c.hand_eye {
        rows.push(Row {
            views: Some(c.images.len()),
            hand_from_cam: Some((&e.hand_from_cam).into()),
            ..Row::new(format!("hand-eye {}", e.method.label()), RowKind::Classical)
        });
    }
    let j = &c.joint;
    rows.push(Row {
        views: Some(c.images.len()),
        intrinsics: Some(j.model.intrinsics),
        intrinsics_std: Some(intrinsics_std(&j.std_dev)),
        distortion: Some(j.model.distortion),
        hand_from_cam: Some((&j.model.cam_from_hand.inverse()).into()),
        hand_eye_rotation_std_deg: Some(j.hand_eye_rotation_std_deg),
        rms_px: Some(j.rms_px),
        ..Row::new("joint fit, poses fixed", RowKind::Classical)
    });
    rows
}

fn armcal_row(a: &CalibrationArtifact, views: usize) -> Row {
    Row {
        views: Some(views),
        intrinsics: Some(a.intrinsics),
        intrinsics_std: Some(intrinsics_std(&a.std_dev)),
        distortion: Some(a.distortion),
        hand_from_cam: Some((&a.hand_eye.hand_from_cam).into()),
        hand_eye_rotation_std_deg: Some(a.hand_eye_rotation_std_deg),
        rms_px: Some(a.fit.rms_px),
        ..Row::new("armcal, pattern-free", RowKind::Armcal)
    }
}

/// The intrinsics' standard deviations from a fit's table of them (0 where held fixed).
fn intrinsics_std(std_dev: &BTreeMap<String, f64>) -> Intrinsics {
    let s = |k: &str| std_dev.get(k).copied().unwrap_or(0.0);
    Intrinsics {
        alpha_u: s("alpha_u"),
        alpha_v: s("alpha_v"),
        skew: s("skew"),
        u0: s("u0"),
        v0: s("v0"),
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        _ => "-".into(),
    }
}

fn with_std(v: Option<f64>, s: Option<f64>, digits: usize) -> String {
    match (v, s) {
        (Some(v), Some(s)) if s > 0.0 => format!("{v:.digits$} +- {s:.digits$}"),
        (v, _) => opt(v, digits),
    }
}

/// Each row's camera model judged on the chessboard corners of the views the classical stage
/// used (in the order it settled on), from calibrateCamera's board poses.
fn board_checks(ws: &Workspace, c: &ClassicalArtifact, rows: &mut [Row]) -> Result<(), Error> {
    use rayon::prelude::*;
    let found: CornersArtifact = ws.read(&super::artifacts::CORNERS)?;
    let object = c.board.object_points();
    let corners: Vec<Vec<[f64; 2]>> = c
        .all_views
        .views
        .iter()
        .filter_map(|&i| {
            let f = found.images.get(i)?;
            let k = f.corners.as_ref()?;
            Some(if c.reversed.contains(&f.image) {
                reversed(k)
            } else {
                k.clone()
            })
        })
        .collect();
    if corners.len() != c.all_views.cam_from_target.len() {
        // The corners no longer match the classical stage's views (rerun it).
        return Ok(());
    }
    let views: Vec<(&[[f64; 2]], Rigid)> = corners
        .iter()
        .zip(&c.all_views.cam_from_target)
        .map(|(k, p)| (k.as_slice(), *p))
        .collect();
    rows.par_iter_mut().for_each(|r| {
        if let (Some(intrinsics), Some(distortion)) = (r.intrinsics, r.distortion) {
            let camera = Camera {
                width: c.image_width,
                height: c.image_height,
                intrinsics,
                distortion,
            };
            r.board_check = Some(pnp::check(&camera, &object, &views).corners);
        }
    });
    Ok(())
}

/// The tables in Markdown (also what the terminal shows).
pub fn markdown(a: &CompareArtifact) -> String {
    let mut s = String::new();
    intrinsics_table(&mut s, a);
    board_check_table(&mut s, a);
    hand_eye_table(&mut s, a);
    truth_error_table(&mut s, a);
    holdout_table(&mut s, a);
    for n in &a.notes {
        s.push_str(&format!("\n{n}\n"));
    }
    s
}

/// The intrinsics table, with a caution where calibrateCameraRO has a row.
fn intrinsics_table(s: &mut String, a: &CompareArtifact) {
    s.push_str("## Intrinsics (the paper's Table 1)\n\n");
    s.push_str("| method | views | alpha_u | alpha_v | alpha_u/alpha_v | r | u0 | v0 | k1 | k2 | RMS (px) |\n");
    s.push_str("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n");
    for r in a.rows.iter().filter(|r| r.intrinsics.is_some()) {
        let c = r.intrinsics.as_ref();
        let sd = r.intrinsics_std.as_ref();
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.label,
            r.views.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
            with_std(c.map(|c| c.alpha_u), sd.map(|s| s.alpha_u), 2),
            with_std(c.map(|c| c.alpha_v), sd.map(|s| s.alpha_v), 2),
            opt(c.map(|c| c.alpha_u / c.alpha_v), 4),
            with_std(c.map(|c| c.skew), sd.map(|s| s.skew), 2),
            with_std(c.map(|c| c.u0), sd.map(|s| s.u0), 2),
            with_std(c.map(|c| c.v0), sd.map(|s| s.v0), 2),
            opt(r.distortion.map(|d| d.k1), 4),
            opt(r.distortion.map(|d| d.k2), 4),
            opt(r.rms_px, 3),
        ));
    }
    if a.rows
        .iter()
        .any(|r| r.label.starts_with("calibrateCameraRO"))
    {
        s.push_str("\ncalibrateCameraRO frees the board's points but three; its aspect ratio can trade against the board's row spacing where the views do not tell them apart: read its row as how far the board is from its specification, not as a reference.\n");
    }
}

/// The board's residuals under each row's camera model, where any row has them.
fn board_check_table(s: &mut String, a: &CompareArtifact) {
    if a.rows.iter().any(|r| r.board_check.is_some()) {
        s.push_str("\n## The chessboard's corners under each camera model\n\n");
        s.push_str("Intrinsics and distortion held as the row gives them, every board pose refitted; a subset's row is judged on all views, most of which it did not see.\n\n");
        s.push_str("| method | corners | median (px) | RMS (px) | 90% (px) | max (px) |\n");
        s.push_str("| --- | ---: | ---: | ---: | ---: | ---: |\n");
        for r in a.rows.iter() {
            let Some(b) = &r.board_check else { continue };
            s.push_str(&format!(
                "| {} | {} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
                r.label, b.count, b.median_px, b.rms_px, b.p90_px, b.max_px
            ));
        }
    }
}

/// The hand-eye table: each row's hand_from_cam and its differences from the others.
fn hand_eye_table(s: &mut String, a: &CompareArtifact) {
    s.push_str("\n## Hand-eye (hand_from_cam)\n\n");
    s.push_str("| method | rotation vector (deg) | translation (mm) | vs armcal: rotation (deg), translation (mm) | image-centre ray vs armcal's (deg) | vs joint fit: rotation (deg), translation (mm) |\n");
    s.push_str("| --- | --- | --- | ---: | ---: | ---: |\n");
    for r in a.rows.iter().filter(|r| r.hand_from_cam.is_some()) {
        let Some(h) = r.hand_from_cam.map(|m| m.to_rigid()) else {
            continue;
        };
        let v = h.rotation.scaled_axis().map(f64::to_degrees);
        let t = h.translation.vector;
        let pair = |d: Option<[f64; 2]>| match d {
            Some(d) => format!("{:.3}, {:.2}", d[0], d[1]),
            None => "-".into(),
        };
        let std = r
            .hand_eye_rotation_std_deg
            .map(|s| format!(" (+- {s:.3})"))
            .unwrap_or_default();
        s.push_str(&format!(
            "| {} | ({:.3}, {:.3}, {:.3}){} | ({:.2}, {:.2}, {:.2}) | {} | {} | {} |\n",
            r.label,
            v.x,
            v.y,
            v.z,
            std,
            t.x,
            t.y,
            t.z,
            pair(r.vs_armcal),
            opt(r.centre_ray_vs_armcal_deg, 3),
            pair(r.vs_joint)
        ));
    }
}

/// Each row's errors against the ground truth, where there is one.
fn truth_error_table(s: &mut String, a: &CompareArtifact) {
    if a.ground_truth.is_some() {
        s.push_str("\n## Errors against the ground truth\n\n");
        s.push_str("| method | alpha_u (%) | alpha_v (%) | principal point (px) | hand-eye rotation (deg) | hand-eye translation (mm) |\n");
        s.push_str("| --- | ---: | ---: | ---: | ---: | ---: |\n");
        for r in a.rows.iter().filter(|r| r.kind != RowKind::Truth) {
            let Some(e) = &r.truth_error else { continue };
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} |\n",
                r.label,
                opt(e.focal_pct.map(|f| f[0]), 3),
                opt(e.focal_pct.map(|f| f[1]), 3),
                opt(e.principal_point_px, 2),
                opt(e.rotation_deg, 3),
                opt(e.translation_mm, 2),
            ));
        }
    }
}

/// The hold-out predictions, where any method made them.
fn holdout_table(s: &mut String, a: &CompareArtifact) {
    if !a.holdout.is_empty() {
        s.push_str(&format!(
            "\n## Hold-out: every {}th image predicted from its robot pose\n\n",
            a.holdout_every
        ));
        s.push_str("| method | fitted on | predicted | fit RMS (px) | predictions | median (px) | RMS (px) | 90% (px) |\n");
        s.push_str("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n");
        for h in &a.holdout {
            s.push_str(&format!(
                "| {} | {} | {} | {:.3} | {} | {:.3} | {:.3} | {:.3} |\n",
                h.method,
                h.train_views,
                h.test_views,
                h.fit_rms_px,
                h.prediction.count,
                h.prediction.median_px,
                h.prediction.rms_px,
                h.prediction.p90_px
            ));
        }
    }
}

/// The ground truth, read where the renderer left one beside the pose file.
fn read_ground_truth(path: &Option<PathBuf>) -> Result<Option<GroundTruth>, Error> {
    Ok(match path {
        Some(p) => {
            let bytes = crate::util::fsio::read(p).map_err(crate::runner::RunnerError::from)?;
            Some(
                serde_json::from_slice(&bytes).map_err(|e| crate::runner::RunnerError::Parse {
                    path: p.clone(),
                    message: e.to_string(),
                })?,
            )
        }
        None => None,
    })
}

/// The ray through the image centre of a camera of armcal's image size, in the hand frame.
fn centre_ray(
    calib: &CalibrationArtifact,
    intrinsics: Intrinsics,
    distortion: Distortion,
    hand_from_cam: &Rigid,
) -> Option<nalgebra::Vector3<f64>> {
    let centre = nalgebra::Point2::new(
        calib.image_width as f64 / 2.0,
        calib.image_height as f64 / 2.0,
    );
    let camera = Camera {
        width: calib.image_width,
        height: calib.image_height,
        intrinsics,
        distortion,
    };
    camera
        .unproject(centre)
        .map(|n| hand_from_cam.rotation * nalgebra::Vector3::new(n.x, n.y, 1.0))
}

/// Fills in every row's comparisons once all rows are there: against armcal's hand-eye and
/// centre ray, against the classical joint fit's hand-eye, and against the ground truth.
fn fill_comparisons(
    rows: &mut [Row],
    calib: &CalibrationArtifact,
    classical: Option<&ClassicalArtifact>,
    truth: Option<&GroundTruth>,
) {
    let armcal_he = calib.hand_eye.hand_from_cam;
    let armcal_ray = centre_ray(calib, calib.intrinsics, calib.distortion, &armcal_he);
    // A hand-eye row has no camera model of its own: it takes calibrateCamera's.
    let fallback = classical.map(|c| (c.all_views.intrinsics, c.all_views.distortion));
    let joint_he = classical.map(|c| c.joint.model.cam_from_hand.inverse());
    for r in rows.iter_mut() {
        let h = r.hand_from_cam.map(|m| m.to_rigid());
        if let Some(h) = &h {
            if r.kind != RowKind::Armcal {
                r.vs_armcal = Some(hand_eye_diff(h, &armcal_he));
                let model = match (r.intrinsics, r.distortion) {
                    (Some(i), Some(d)) => Some((i, d)),
                    _ => fallback,
                };
                if let (Some((i, d)), Some(a)) = (model, armcal_ray) {
                    r.centre_ray_vs_armcal_deg =
                        centre_ray(calib, i, d, h).map(|b| a.angle(&b).to_degrees());
                }
            }
            if let Some(j) = &joint_he {
                r.vs_joint = Some(hand_eye_diff(h, j));
            }
        }
        if let (Some(t), true) = (truth, r.kind != RowKind::Truth) {
            r.truth_error = Some(truth_error(t, r.intrinsics.as_ref(), h.as_ref()));
        }
    }
}

/// The hold-out results of armcal and of the classical joint fit, holding out every
/// `every`-th image (none below 2).
fn holdout_results(
    ws: &Workspace,
    config: &Config,
    every: usize,
    poses: &PosesArtifact,
    calib: &CalibrationArtifact,
    up: &UpgradeArtifact,
    classical: Option<&ClassicalArtifact>,
) -> Result<Vec<HoldoutResult>, Error> {
    let mut holdout = Vec::new();
    if every >= 2 {
        // The calibrate stage's own check where it held out the same views; otherwise the
        // same check from the upgrade's start.
        match calib.holdout.as_ref().filter(|h| h.every == every) {
            Some(h) => holdout.push(holdout_row(h)),
            None => {
                let problem = metric_problem(ws, poses, up)?;
                if let Some(h) = armcal_holdout(&problem, config, every, poses.frames.len()) {
                    holdout.push(h);
                }
            }
        }
        if let Some(h) = classical.and_then(|c| c.holdout.as_ref()) {
            holdout.push(HoldoutResult {
                method: "classical joint fit (chessboard)".into(),
                train_views: h.train_images.len(),
                test_views: h.test_images.len(),
                fit_rms_px: h.fit_rms_px,
                prediction: h.prediction.clone(),
            });
        }
    }
    Ok(holdout)
}

/// The comparison from what the stages wrote: a pure function of the artifacts.
pub fn compare(ws: &Workspace, config: &Config) -> Result<CompareArtifact, Error> {
    let poses: PosesArtifact = ws.read(&super::artifacts::POSES)?;
    let calib: CalibrationArtifact = ws.read(&super::artifacts::CALIBRATION)?;
    let up: UpgradeArtifact = ws.read(&super::artifacts::UPGRADE)?;
    let classical: Option<ClassicalArtifact> = ws
        .manifest("classical")
        .map(|_| ws.read(&super::artifacts::CLASSICAL))
        .transpose()?;
    let gt_path = ground_truth_path(config);
    let truth = read_ground_truth(&gt_path)?;
    let mut rows = Vec::new();
    let mut notes = Vec::new();
    if let Some(t) = &truth {
        rows.push(Row {
            intrinsics: Some(t.camera.intrinsics),
            distortion: Some(t.camera.distortion),
            hand_from_cam: Some((&t.hand_from_cam).into()),
            ..Row::new("ground truth", RowKind::Truth)
        });
    }
    match &classical {
        Some(c) => rows.extend(classical_rows(c)),
        None => notes.push(
            "No classical rows: stage `classical` has not run (armcal classical IMAGES POSES --board COLSxROWS --square MM --work DIR)."
                .to_string(),
        ),
    }
    let views_used = calib
        .fit
        .rms_per_view_px
        .iter()
        .filter(|v| v.is_some())
        .count();
    rows.push(armcal_row(&calib, views_used));
    if let Some(c) = &classical {
        board_checks(ws, c, &mut rows)?;
    }
    fill_comparisons(&mut rows, &calib, classical.as_ref(), truth.as_ref());
    let every = config.compare.holdout_every;
    let holdout = holdout_results(ws, config, every, &poses, &calib, &up, classical.as_ref())?;
    Ok(CompareArtifact {
        rows,
        holdout_every: every,
        holdout,
        ground_truth: gt_path,
        notes,
    })
}

impl Stage for CompareStage {
    type Config = Config;
    type Error = Error;
    fn name(&self) -> &'static str {
        "compare"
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
    fn options(&self, config: &Config) -> Result<serde_json::Value, Error> {
        Ok(serde_json::json!({
            "compare": crate::options::to_json("compare", &config.compare)?,
            "calibrate": crate::options::to_json("calibrate", &config.calibrate)?,
        }))
    }
    fn optional_upstream(&self) -> &'static [&'static str] {
        &["chessboard", "classical"]
    }
    /// The ground truth's hash (or its absence) is an input: it appearing reruns the table.
    fn external_inputs(&self, config: &Config) -> Result<BTreeMap<String, String>, Error> {
        let mut m = BTreeMap::new();
        let value = match ground_truth_path(config) {
            Some(p) => hash_file(&p).map_err(|source| crate::runner::RunnerError::Hash {
                path: p.clone(),
                source,
            })?,
            None => "absent".into(),
        };
        m.insert(GROUND_TRUTH_FILE.to_string(), value);
        Ok(m)
    }
    fn run(&self, ctx: &mut StageContext<Config>) -> Result<serde_json::Value, Error> {
        let a = compare(ctx.ws, ctx.config)?;
        ctx.write_json(COMPARE_FILE, &a)?;
        ctx.write(COMPARE_MARKDOWN, markdown(&a).as_bytes())?;
        Ok(serde_json::json!({
            "rows": a.rows.len(),
            "holdout": a.holdout.iter().map(|h| (h.method.clone(), h.prediction.median_px)).collect::<Vec<_>>(),
        }))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let a: CompareArtifact = ws.read(&super::artifacts::COMPARE)?;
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

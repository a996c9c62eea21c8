//! Stage `calibrate`: the metric bundle adjustment over intrinsics, OpenCV distortion, hand-eye
//! and points with the robot poses held fixed ([`crate::calibrate`]), started from the upgrade.
//! Artifacts: `calibration.json` (everything, with standard deviations), `points.ply` (the
//! metric scene in the robot-base frame, mm), `camera.yaml` (OpenCV FileStorage),
//! `camera_info.yaml` (ROS sensor_msgs/CameraInfo).

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::calibrate::sequence::{calibrate_sequence, MetricFit, SequenceProblem};
use crate::calibrate::{FitReport, MetricModel, MetricObs, PARAM_NAMES};
use crate::geometry::rigid::serde_rigid;
use crate::geometry::{Distortion, Intrinsics, Rigid};
use crate::motion::MotionReport;
use crate::options::Config;
use crate::runner::{JsonArtifact, NpyArtifact, Stage, StageContext, Workspace};
use crate::Error;

use super::features::FeaturesArtifact;
use super::poses::PosesArtifact;
use super::projective::ProjectiveArtifact;
use super::tracks::load_tracks;
use super::upgrade::UpgradeArtifact;

/// The stage's [`CalibrationArtifact`] (JSON), as the stages after it read it.
pub const CALIBRATION: JsonArtifact<CalibrationArtifact> =
    JsonArtifact::new("calibrate", CALIBRATION_FILE);
/// The calibrated points in the robot base's frame: (track, X, Y, Z).
pub const CALIBRATED_POINTS: NpyArtifact<f64> = NpyArtifact::new("calibrate", POINTS_FILE, 4);
pub use crate::calibrate::CalibrateError;

pub const CALIBRATION_FILE: &str = "calibration.json";
/// The fitted metric points: (track, x, y, z) in the robot-base frame, mm.
pub const POINTS_FILE: &str = "points.npy";

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HandEye {
    /// Camera coordinates to hand coordinates (what OpenCV's calibrateHandEye calls cam2gripper).
    #[serde(with = "serde_rigid")]
    pub hand_from_cam: Rigid,
    /// The unit quaternion of hand_from_cam, (x, y, z, w).
    pub hand_from_cam_quaternion_xyzw: [f64; 4],
    pub hand_from_cam_translation_mm: [f64; 3],
    /// The paper's X (eq. 4): hand coordinates to camera coordinates.
    #[serde(with = "serde_rigid")]
    pub cam_from_hand: Rigid,
}

impl HandEye {
    /// The transform's forms from cam_from_hand.
    pub fn from_cam_from_hand(cam_from_hand: Rigid) -> HandEye {
        let hand_from_cam = cam_from_hand.inverse();
        let q = hand_from_cam.rotation;
        let t = hand_from_cam.translation.vector;
        HandEye {
            hand_from_cam,
            hand_from_cam_quaternion_xyzw: [q.i, q.j, q.k, q.w],
            hand_from_cam_translation_mm: [t.x, t.y, t.z],
            cam_from_hand,
        }
    }
}

/// The hand-eye transform refitted with the camera held for the robot poses as reported
/// (crate::calibrate::refit_for_reported_poses): the one to place the camera from the poses
/// the robot reports, and the one the self-check predicts through.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ReportedPosesHandEye {
    #[serde(flatten)]
    pub hand_eye: HandEye,
    /// The views' RMS under their reported poses, px (the fit's own is under the corrected
    /// poses).
    pub rms_px: f64,
    pub observations: usize,
    /// How far it is from `hand_eye`: rotation (deg) and hand_from_cam's translation (mm).
    pub from_hand_eye_deg: f64,
    pub from_hand_eye_mm: f64,
    /// Whether it predicts the self-check's held-out views better than `hand_eye` (its
    /// median and 90th percentile both lower; `None` without a self-check): then it is the
    /// one to place the camera from the robot's reported poses.
    pub predicts_better: Option<bool>,
}

impl ReportedPosesHandEye {
    /// The transform in words, for the verify lines and the report: hand_from_cam's rotation
    /// vector and translation, its distance from the fit's, and its RMS under the reported
    /// poses.
    pub fn describe(&self) -> String {
        let t = self.hand_eye.hand_from_cam_translation_mm;
        let r = self
            .hand_eye
            .hand_from_cam
            .rotation
            .scaled_axis()
            .map(f64::to_degrees);
        format!(
            "hand_from_cam for the poses as reported (the camera held, the poses uncorrected): rotation vector ({:.3}, {:.3}, {:.3}) deg, translation ({:.2}, {:.2}, {:.2}) mm, {:.3} deg and {:.2} mm from the fit's; RMS {:.3} px under the reported poses",
            r.x, r.y, r.z, t[0], t[1], t[2], self.from_hand_eye_deg, self.from_hand_eye_mm, self.rms_px
        )
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CalibrationArtifact {
    pub image_width: u32,
    pub image_height: u32,
    pub intrinsics: Intrinsics,
    /// OpenCV's model and order: k1, k2, p1, p2, k3.
    pub distortion: Distortion,
    pub hand_eye: HandEye,
    /// Standard deviation of each estimated parameter (0: held fixed); the rotation's as
    /// rad about the camera axes (a left perturbation of cam_from_hand), the translation's in mm
    /// (of cam_from_hand's translation).
    pub std_dev: std::collections::BTreeMap<String, f64>,
    /// Standard deviation of the hand-eye rotation, deg (root sum of squares of the three).
    pub hand_eye_rotation_std_deg: f64,
    pub fit: FitReport,
    pub upgrade_start: UpgradeStart,
    pub motion_check: MotionReport,
    /// Per image, the estimated pose correction (rotation vector rad, translation mm): the fit
    /// predicts with exp([w, t]) hand_i_from_base (all zero when the poses are held fixed).
    #[serde(default)]
    pub pose_corrections: Vec<[f64; 6]>,
    /// The self-check: every `holdout_every`-th view predicted from its robot pose by a fit
    /// without it (`None` where switched off or too few views).
    #[serde(default)]
    pub holdout: Option<crate::calibrate::Holdout>,
    /// The verdict: what the checks found, worst first (empty: calibrated, no warning).
    #[serde(default)]
    pub warnings: Vec<String>,
    /// Standard deviations of hand_from_cam's translation, mm (`std_dev`'s t_x.. are
    /// cam_from_hand's).
    #[serde(default)]
    pub hand_from_cam_translation_std_mm: Option<[f64; 3]>,
    /// The hand-eye transform for the robot poses as reported (`None` where
    /// calibrate.reported_poses_hand_eye is off).
    #[serde(default)]
    pub hand_eye_reported_poses: Option<ReportedPosesHandEye>,
    /// Which hand-eye transform to place the camera with from the robot's reported poses, the
    /// one the exports carry: `fit` (`hand_eye`), or `reported_poses`
    /// (`hand_eye_reported_poses`) where the self-check found it predicts held-out views
    /// better through the reported poses (a robot places the camera through the poses it
    /// reports, with its own systematic errors).
    #[serde(default)]
    pub recommended_hand_eye: Recommended,
}

/// The hand-eye transform the exports carry.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Recommended {
    /// The metric fit's, `hand_eye`.
    #[default]
    Fit,
    /// The one refitted for the robot poses as reported, `hand_eye_reported_poses`.
    ReportedPoses,
}

impl CalibrationArtifact {
    /// The hand-eye transform to place the camera with from the robot's reported poses
    /// ([`CalibrationArtifact::recommended_hand_eye`]).
    pub fn recommended(&self) -> &HandEye {
        match (&self.recommended_hand_eye, &self.hand_eye_reported_poses) {
            (Recommended::ReportedPoses, Some(r)) => &r.hand_eye,
            _ => &self.hand_eye,
        }
    }

    /// The recommended transform's name in words, for the verify lines and the report.
    pub fn recommended_words(&self) -> &'static str {
        match self.recommended_hand_eye {
            Recommended::Fit => "the fit's hand_from_cam",
            Recommended::ReportedPoses => {
                "hand_from_cam for the poses as reported (it predicts held-out views better through them)"
            }
        }
    }
}

/// Where the fit started (the upgrade's values), to see what the bundle adjustment changed.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct UpgradeStart {
    /// Which metric start the fit took: eq. 6's, or the pairs' epipolar geometry's.
    #[serde(default)]
    pub route: super::upgrade::Route,
    pub intrinsics: Intrinsics,
    #[serde(with = "serde_rigid")]
    pub hand_from_cam: Rigid,
}

pub struct CalibrateStage;

/// Each image's camera pose through its reported robot pose and a hand-eye transform (the
/// calibration's, or a hold-out fit's): cam_from_base_i = X hand_i_from_base.
pub fn cam_from_base(cam_from_hand: &Rigid, poses: &PosesArtifact) -> Vec<Rigid> {
    poses
        .frames
        .iter()
        .map(|f| cam_from_hand * f.base_from_hand.inverse())
        .collect()
}

pub fn metric_problem(
    ws: &Workspace,
    poses: &PosesArtifact,
    up: &UpgradeArtifact,
) -> Result<SequenceProblem, Error> {
    let tracks = load_tracks(ws)?;
    let proj: ProjectiveArtifact = ws.read(&super::projective::PROJECTIVE)?;
    let feats: FeaturesArtifact = ws.read(&super::features::FEATURES)?;
    let (rows, n) = ws.read_rows(&super::upgrade::UPGRADE_POINTS)?;
    let mut points = Vec::with_capacity(n);
    let mut track_of_point = Vec::with_capacity(n);
    let mut obs = Vec::new();
    for r in 0..n {
        let t = rows[4 * r] as usize;
        let k = points.len();
        points.push(Point3::new(
            rows[4 * r + 1],
            rows[4 * r + 2],
            rows[4 * r + 3],
        ));
        track_of_point.push(t);
        for o in &tracks[t] {
            obs.push(MetricObs {
                view: o.image,
                point: k,
                x: o.x,
            });
        }
    }
    let hand_from_base: Vec<Rigid> = poses
        .frames
        .iter()
        .map(|f| f.base_from_hand.inverse())
        .collect();
    let mut in_model = vec![false; tracks.len()];
    for &t in &track_of_point {
        if let Some(f) = in_model.get_mut(t) {
            *f = true;
        }
    }
    let other_tracks = tracks
        .iter()
        .enumerate()
        .filter(|(t, track)| !in_model[*t] && track.len() >= 2)
        .map(|(t, track)| (t, track.iter().map(|o| (o.image, o.x)).collect()))
        .collect();
    Ok(SequenceProblem {
        model: MetricModel {
            intrinsics: up.intrinsics,
            distortion: up.distortion.unwrap_or_else(|| {
                proj.distortion
                    .to_opencv(&up.intrinsics, feats.width, feats.height)
            }),
            cam_from_hand: up.cam_from_hand,
            points,
            pose_corrections: Vec::new(),
        },
        obs,
        hand_from_base,
        track_of_point,
        other_tracks,
    })
}

fn opencv_yaml(a: &CalibrationArtifact) -> String {
    let c = &a.intrinsics;
    let d = a.distortion.opencv_coefficients();
    format!(
        "%YAML:1.0\n---\nimage_width: {}\nimage_height: {}\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ {:.10}, {:.10}, {:.10}, 0., {:.10}, {:.10}, 0., 0., 1. ]\ndistortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ {:.10}, {:.10}, {:.10}, {:.10}, {:.10} ]\n",
        a.image_width, a.image_height, c.alpha_u, c.skew, c.u0, c.alpha_v, c.v0, d[0], d[1], d[2], d[3], d[4]
    )
}

fn ros_yaml(a: &CalibrationArtifact) -> String {
    let c = &a.intrinsics;
    let d = a.distortion.opencv_coefficients();
    format!(
        "image_width: {}\nimage_height: {}\ncamera_name: armcal\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [{}, {}, {}, 0.0, {}, {}, 0.0, 0.0, 1.0]\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [{}, {}, {}, {}, {}]\nrectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: [{}, {}, {}, 0.0, 0.0, {}, {}, 0.0, 0.0, 0.0, 1.0, 0.0]\n",
        a.image_width, a.image_height, c.alpha_u, c.skew, c.u0, c.alpha_v, c.v0, d[0], d[1], d[2], d[3], d[4], c.alpha_u, c.skew, c.u0, c.alpha_v, c.v0
    )
}

fn ply(points: &[Point3<f64>]) -> String {
    let mut s = format!("ply\nformat ascii 1.0\ncomment armcal metric scene, robot-base frame, mm\nelement vertex {}\nproperty double x\nproperty double y\nproperty double z\nend_header\n", points.len());
    for p in points {
        s.push_str(&format!("{:.4} {:.4} {:.4}\n", p.x, p.y, p.z));
    }
    s
}

/// `calibration.json`: the fitted model with its standard deviations, the fit's report, the
/// upgrade's start, the motion check, the self-check and the warnings.
fn calibration_artifact(
    model: &MetricModel,
    report: FitReport,
    (width, height): (u32, u32),
    up: &UpgradeArtifact,
    motion: MotionReport,
    holdout: Option<crate::calibrate::Holdout>,
    warnings: Vec<String>,
    reported_poses: Option<&crate::calibrate::ReportedPosesFit>,
) -> CalibrationArtifact {
    let hand_eye = HandEye::from_cam_from_hand(model.cam_from_hand);
    let std_dev: std::collections::BTreeMap<String, f64> = PARAM_NAMES
        .iter()
        .zip(&report.std_dev)
        .map(|(k, v)| (k.to_string(), *v))
        .collect();
    let rot_std =
        (report.std_dev[10].powi(2) + report.std_dev[11].powi(2) + report.std_dev[12].powi(2))
            .sqrt()
            .to_degrees();
    let hand_from_cam_translation_std_mm = report
        .hand_eye_covariance
        .as_ref()
        .and_then(|c| crate::calibrate::hand_from_cam_translation_std(&model.cam_from_hand, c));
    CalibrationArtifact {
        image_width: width,
        image_height: height,
        intrinsics: model.intrinsics,
        distortion: model.distortion,
        hand_eye_reported_poses: reported_poses.map(|r| {
            let other = HandEye::from_cam_from_hand(r.cam_from_hand);
            let d = hand_eye.hand_from_cam.inverse() * other.hand_from_cam;
            ReportedPosesHandEye {
                from_hand_eye_deg: d.rotation.angle().to_degrees(),
                from_hand_eye_mm: (other.hand_from_cam.translation.vector
                    - hand_eye.hand_from_cam.translation.vector)
                    .norm(),
                hand_eye: other,
                rms_px: r.rms_px,
                observations: r.observations,
                predicts_better: holdout
                    .as_ref()
                    .and_then(|h| h.reported_poses_predict_better()),
            }
        }),
        recommended_hand_eye: match holdout
            .as_ref()
            .and_then(|h| h.reported_poses_predict_better())
        {
            Some(true) if reported_poses.is_some() => Recommended::ReportedPoses,
            _ => Recommended::Fit,
        },
        hand_eye,
        std_dev,
        hand_eye_rotation_std_deg: rot_std,
        fit: report,
        upgrade_start: UpgradeStart {
            route: up.route,
            intrinsics: up.intrinsics,
            hand_from_cam: up.hand_from_cam,
        },
        motion_check: motion,
        pose_corrections: model.pose_corrections.clone(),
        holdout,
        warnings,
        hand_from_cam_translation_std_mm,
    }
}

impl Stage for CalibrateStage {
    type Config = Config;
    type Options = crate::calibrate::CalibrateOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "calibrate"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "the metric bundle adjustment and calibration.json, with its self-check"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &[
            "poses",
            "motion",
            "features",
            "tracks",
            "projective",
            "upgrade",
        ]
    }
    fn options(&self, config: &Config) -> crate::calibrate::CalibrateOptions {
        config.calibrate.clone()
    }
    fn run(
        &self,
        ctx: &mut StageContext<crate::calibrate::CalibrateOptions>,
    ) -> Result<serde_json::Value, Error> {
        let poses: PosesArtifact = ctx.ws.read(&super::poses::POSES)?;
        let feats: FeaturesArtifact = ctx.ws.read(&super::features::FEATURES)?;
        let up: UpgradeArtifact = ctx.ws.read(&super::upgrade::UPGRADE)?;
        let motion: MotionReport = ctx.ws.read(&super::motion::MOTION)?;
        let problem = metric_problem(ctx.ws, &poses, &up)?;
        let size = (feats.width, feats.height);
        let (fitted, holdout, warnings) =
            calibrate_sequence(problem, poses.frames.len(), size, ctx.options)?;
        let MetricFit {
            model,
            report,
            track_of_point,
            reported_poses,
            ..
        } = fitted;
        let art = calibration_artifact(
            &model,
            report,
            size,
            &up,
            motion,
            holdout,
            warnings,
            reported_poses.as_ref(),
        );
        ctx.write_json(CALIBRATION_FILE, &art)?;
        ctx.write("points.ply", ply(&model.points).as_bytes())?;
        let rows: Vec<f64> = model
            .points
            .iter()
            .zip(&track_of_point)
            .flat_map(|(p, t)| [*t as f64, p.x, p.y, p.z])
            .collect();
        ctx.write_rows(&CALIBRATED_POINTS, &rows)?;
        ctx.write("camera.yaml", opencv_yaml(&art).as_bytes())?;
        ctx.write("camera_info.yaml", ros_yaml(&art).as_bytes())?;
        Ok(serde_json::json!({
            "rms_px": art.fit.rms_px,
            "alpha_u": art.intrinsics.alpha_u,
            "alpha_v": art.intrinsics.alpha_v,
            "k1": art.distortion.k1,
            "hand_from_cam_translation_mm": art.hand_eye.hand_from_cam_translation_mm,
            "observations": art.fit.observations,
            "holdout_median_px": art.holdout.as_ref().map(|h| h.prediction.median_px),
            "warnings": art.warnings.len(),
        }))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let a: CalibrationArtifact = ws.read(&CALIBRATION)?;
        let c = &a.intrinsics;
        let s = |k: &str| a.std_dev.get(k).copied().unwrap_or(0.0);
        let t = a.hand_eye.hand_from_cam_translation_mm;
        let r = a
            .hand_eye
            .hand_from_cam
            .rotation
            .scaled_axis()
            .map(f64::to_degrees);
        let mut lines = vec![match a.warnings.len() {
            0 => "verdict: calibrated".to_string(),
            n => format!(
                "verdict: calibrated, with {n} warning{}",
                if n == 1 { "" } else { "s" }
            ),
        }];
        lines.extend(a.warnings.iter().map(|w| format!("warning: {w}")));
        if a.upgrade_start.route != super::upgrade::Route::Eq6 {
            lines.push(format!(
                "metric start: {}",
                a.upgrade_start.route.describe()
            ));
        }
        lines.push(match &a.holdout {
            Some(h) => format!(
                "self-check: fitted without every {}th view, the {} views left out are predicted from their robot poses {}{}",
                h.every, h.test_views, h.prediction_words(),
                match &h.reported_poses {
                    Some(r) => format!(
                        "; through the hand-eye for the poses as reported {:.2} px off (median; 90% within {:.2} px)",
                        r.prediction.median_px, r.prediction.p90_px
                    ),
                    None => String::new(),
                }
            ),
            None => "self-check: none (calibrate.holdout_every is off, or too few views to leave some out)".to_string(),
        });
        lines.extend(vec![
            "| alpha_u | alpha_v | alpha_u/alpha_v | r | u0 | v0 |".into(),
            format!(
                "| {:.2} +- {:.2} | {:.2} +- {:.2} | {:.4} | {:.2} +- {:.2} | {:.2} +- {:.2} | {:.2} +- {:.2} |",
                c.alpha_u, s("alpha_u"), c.alpha_v, s("alpha_v"), c.alpha_u / c.alpha_v, c.skew, s("skew"), c.u0, s("u0"), c.v0, s("v0")
            ),
            format!("distortion k1 {:.5} k2 {:.5} p1 {:.6} p2 {:.6} k3 {:.5}", a.distortion.k1, a.distortion.k2, a.distortion.p1, a.distortion.p2, a.distortion.k3),
            format!(
                "hand_from_cam: rotation vector ({:.3}, {:.3}, {:.3}) deg (+- {:.3} deg), translation ({:.2}, {:.2}, {:.2}) mm (+- {})",
                r.x, r.y, r.z, a.hand_eye_rotation_std_deg, t[0], t[1], t[2],
                match a.hand_from_cam_translation_std_mm {
                    Some(d) => format!("{:.2}, {:.2}, {:.2} mm", d[0], d[1], d[2]),
                    None => format!("cam_from_hand's: {:.2}, {:.2}, {:.2} mm", s("t_x"), s("t_y"), s("t_z")),
                }
            ),
            format!(
                "reprojection RMS {:.3} px over {} observations, {}",
                a.fit.rms_px,
                a.fit.observations,
                match a.fit.pose_corrections_deg_mm.iter().map(|c| c[0]).reduce(f64::max) {
                    Some(m) if m > 0.0 => format!("robot poses corrected under their prior (largest correction {:.3} deg)", m),
                    _ => "robot poses held fixed".to_string(),
                }
            ),
            match &a.fit.noise {
                Some(n) if n.rounds > 0 => format!(
                    "noise estimated from the fit ({} rounds{}): image {:.3} px, robot poses {:.4} deg and {:.3} mm per axis",
                    n.rounds,
                    if n.at_bound { ", at a bound" } else { "" },
                    n.image_px, n.pose_deg, n.pose_mm
                ),
                Some(n) => format!(
                    "noise as set: image {:.3} px, robot poses {:.4} deg and {:.3} mm per axis",
                    n.image_px, n.pose_deg, n.pose_mm
                ),
                None => "noise: image residuals unweighted (poses held)".to_string(),
            },
        ]);
        if let Some(w) = &a.fit.track_weights {
            lines.push(format!(
                "tracks weighed by how well their observations agree on one point: {}",
                w.words()
            ));
        }
        if let Some(p) = &a.hand_eye_reported_poses {
            let verdict = a
                .holdout
                .as_ref()
                .and_then(|h| h.reported_poses_words())
                .map_or(String::new(), |w| format!("; {w}"));
            lines.push(format!("{}{verdict}", p.describe()));
            lines.push(format!("exported: {}", a.recommended_words()));
        }
        Ok(lines)
    }
}

/// The calibration as the later stages (export, report) read it: the artifact, the camera,
/// and the fitted points with their tracks.
pub struct Fitted {
    pub calibration: CalibrationArtifact,
    pub camera: crate::geometry::Camera,
    pub points: Vec<Point3<f64>>,
    /// The track of each point.
    pub track_of_point: Vec<usize>,
}

/// A track observation of a fitted point that reprojects within the limit.
pub struct FittedObs {
    pub image: usize,
    pub point: usize,
    /// The measured pixel (OpenCV convention).
    pub x: [f64; 2],
    /// Predicted minus measured, px.
    pub residual: [f64; 2],
}

pub fn load_fitted(ws: &Workspace) -> Result<Fitted, Error> {
    let calibration: CalibrationArtifact = ws.read(&CALIBRATION)?;
    let (rows, n) = ws.read_rows(&CALIBRATED_POINTS)?;
    let camera = crate::geometry::Camera {
        width: calibration.image_width,
        height: calibration.image_height,
        intrinsics: calibration.intrinsics,
        distortion: calibration.distortion,
    };
    Ok(Fitted {
        calibration,
        camera,
        points: (0..n)
            .map(|r| Point3::new(rows[4 * r + 1], rows[4 * r + 2], rows[4 * r + 3]))
            .collect(),
        track_of_point: (0..n).map(|r| rows[4 * r] as usize).collect(),
    })
}

impl Fitted {
    /// The fitted points re-triangulated for the cameras `export_cam_from_base` (the robot
    /// poses as reported and the hand-eye transform exported), with their observations within
    /// `limit_px` through them: a model whose points and poses agree. Each point keeps the
    /// observations the fit's own cameras (its hand-eye through the corrected poses,
    /// `fit_cam_from_base`) place within `limit_px`, and is triangulated from them (H&Z 12.2;
    /// a point with fewer than two keeps its fitted position).
    pub fn for_cameras(
        &self,
        tracks: &[crate::tracks::Track],
        (fit_cam_from_base, export_cam_from_base): (&[Rigid], &[Rigid]),
        limit_px: f64,
    ) -> (Vec<Point3<f64>>, Vec<FittedObs>) {
        let kept = self.observations(tracks, fit_cam_from_base, limit_px);
        let mut views: Vec<Vec<(Rigid, [f64; 2])>> = vec![Vec::new(); self.points.len()];
        for o in &kept {
            if let Some(pose) = export_cam_from_base.get(o.image) {
                views[o.point].push((*pose, o.x));
            }
        }
        let points: Vec<Point3<f64>> = self
            .points
            .iter()
            .zip(&views)
            .map(|(p, v)| match v.len() >= 2 {
                true => crate::calibrate::triangulate_metric(&self.camera, v).unwrap_or(*p),
                false => *p,
            })
            .collect();
        let obs = self.observations_of(&points, tracks, export_cam_from_base, limit_px);
        (points, obs)
    }

    /// The observations of the fitted points (from `tracks`) that reproject within
    /// `limit_px` through `cam_from_base` (one pose per image), point by point.
    pub fn observations(
        &self,
        tracks: &[crate::tracks::Track],
        cam_from_base: &[Rigid],
        limit_px: f64,
    ) -> Vec<FittedObs> {
        self.observations_of(&self.points, tracks, cam_from_base, limit_px)
    }

    /// [`Fitted::observations`] of `points` in place of the fitted ones (one per fitted
    /// point, same tracks).
    fn observations_of(
        &self,
        points: &[Point3<f64>],
        tracks: &[crate::tracks::Track],
        cam_from_base: &[Rigid],
        limit_px: f64,
    ) -> Vec<FittedObs> {
        let mut out = Vec::new();
        for (k, (p, &t)) in points.iter().zip(&self.track_of_point).enumerate() {
            for o in tracks.get(t).map(Vec::as_slice).unwrap_or(&[]) {
                let image = o.image;
                let Some(pose) = cam_from_base.get(image) else {
                    continue;
                };
                let Some(q) = self.camera.project(&(pose * p)) else {
                    continue;
                };
                let residual = [q.x - o.x[0], q.y - o.x[1]];
                if residual[0].hypot(residual[1]) <= limit_px {
                    out.push(FittedObs {
                        image,
                        point: k,
                        x: o.x,
                        residual,
                    });
                }
            }
        }
        out
    }
}

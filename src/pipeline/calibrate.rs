//! Stage `calibrate`: the metric bundle adjustment over intrinsics, OpenCV distortion, hand-eye
//! and points with the robot poses held fixed ([`crate::calibrate`]), started from the upgrade.
//! Artifacts: `calibration.json` (everything, with standard deviations), `points.ply` (the
//! metric scene in the robot-base frame, mm), `camera.yaml` (OpenCV FileStorage),
//! `camera_info.yaml` (ROS sensor_msgs/CameraInfo).

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::calibrate::{fit, FitReport, MetricModel, MetricObs, PARAM_NAMES};
use crate::geometry::rigid::serde_rigid;
use crate::geometry::{Distortion, Intrinsics, Rigid};
use crate::motion::MotionReport;
use crate::options::Config;
use crate::runner::{Stage, StageContext, Workspace};
use crate::Error;

use super::features::FeaturesArtifact;
use super::poses::PosesArtifact;
use super::projective::ProjectiveArtifact;
use super::tracks::load_tracks;
use super::upgrade::UpgradeArtifact;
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
}

/// The hold-out's median prediction error, as a share of the image diagonal, above which the
/// calibration is refused: predictions of new views that far off make it of no use for any
/// task (at a working distance of 0.5 m, 5% of a 60 deg field of view is some 3 cm).
pub const HOLDOUT_REFUSE_SHARE: f64 = 0.05;
/// ... and above which it is calibrated with a warning.
pub const HOLDOUT_WARN_SHARE: f64 = 0.01;
/// A fit that ends this far from the upgrade's start (relative focal length change, principal
/// point shift as a share of the diagonal) is reported: the start was poor, or the fit found
/// another solution.
const FAR_FROM_START_FOCAL: f64 = 0.25;
const FAR_FROM_START_PP_SHARE: f64 = 0.1;

/// Where the fit started (the upgrade's values), to see what the bundle adjustment changed.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct UpgradeStart {
    pub intrinsics: Intrinsics,
    #[serde(with = "serde_rigid")]
    pub hand_from_cam: Rigid,
}

pub struct CalibrateStage;

/// Observations the metric fit needs at least, per estimated global parameter.
const MIN_OBSERVATIONS_PER_PARAMETER: usize = 10;

/// Each image's camera pose through its reported robot pose and a hand-eye transform (the
/// calibration's, or a hold-out fit's): cam_from_base_i = X hand_i_from_base.
pub fn cam_from_base(cam_from_hand: &Rigid, poses: &PosesArtifact) -> Vec<Rigid> {
    poses
        .frames
        .iter()
        .map(|f| cam_from_hand * f.base_from_hand.inverse())
        .collect()
}

/// The metric fit's problem as the upgrade leaves it: the model started from the upgrade's
/// intrinsics, hand-eye and base-frame points, the projective stage's radial distortion
/// converted to OpenCV's model, every track observation of those points, and the robot poses.
pub struct MetricProblem {
    pub model: MetricModel,
    pub obs: Vec<MetricObs>,
    /// (base_from_hand_i)^-1 as reported, per image.
    pub hand_from_base: Vec<Rigid>,
    /// The track id of each model point.
    pub track_of_point: Vec<usize>,
    /// The tracks without a model point: (track id, its observations as (view, pixel)).
    pub other_tracks: Vec<(usize, Vec<(usize, [f64; 2])>)>,
}

pub fn metric_problem(
    ws: &Workspace,
    poses: &PosesArtifact,
    up: &UpgradeArtifact,
) -> Result<MetricProblem, Error> {
    let tracks = load_tracks(ws)?;
    let proj: ProjectiveArtifact = ws.read(&super::artifacts::PROJECTIVE)?;
    let feats: FeaturesArtifact = ws.read(&super::artifacts::FEATURES)?;
    let (rows, n) = ws.read_rows(&super::artifacts::UPGRADE_POINTS)?;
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
    Ok(MetricProblem {
        model: MetricModel {
            intrinsics: up.intrinsics,
            distortion: proj
                .distortion
                .to_opencv(&up.intrinsics, feats.width, feats.height),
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

/// The metric fit of a sequence: its model, the observations it kept and all it was given
/// (the hold-out refits from those), the report, the upgrade's camera it started from, and
/// each point's track.
struct MetricFit {
    model: MetricModel,
    all_obs: Vec<MetricObs>,
    hand_from_base: Vec<Rigid>,
    report: FitReport,
    start: Intrinsics,
    track_of_point: Vec<usize>,
}

/// Fits the metric model from the upgrade's start. Views the projective stage left weak (or
/// out) get their other tracks through the robot poses after a first fit, and the fit runs
/// again from where it stopped; the noise levels are estimated in the last fit only. Refuses
/// a fit that kept too few observations.
fn fit_sequence(
    problem: MetricProblem,
    views: usize,
    o: &crate::calibrate::CalibrateOptions,
) -> Result<MetricFit, CalibrateError> {
    let MetricProblem {
        mut model,
        mut obs,
        hand_from_base,
        mut track_of_point,
        other_tracks,
    } = problem;
    if !o.skew {
        model.intrinsics.skew = 0.0;
    }
    let total = obs.len();
    let start = model.intrinsics;
    let mut all_obs = obs.clone();
    let mut per_view = vec![0usize; views];
    for ob in &obs {
        per_view[ob.view] += 1;
    }
    let weak_views = per_view
        .iter()
        .any(|&n| n < crate::calibrate::WEAK_VIEW_OBSERVATIONS);
    let first_options = crate::calibrate::CalibrateOptions {
        estimate_noise: o.estimate_noise && !weak_views,
        ..o.clone()
    };
    let mut report = fit(&mut model, &mut obs, &hand_from_base, views, &first_options);
    let candidates: Vec<Vec<(usize, [f64; 2])>> =
        other_tracks.iter().map(|(_, o)| o.clone()).collect();
    let added = crate::calibrate::add_weak_view_tracks(
        &mut model,
        &mut obs,
        &hand_from_base,
        &candidates,
        o,
    );
    if !added.is_empty() {
        let first = all_obs.len();
        all_obs.extend(obs.iter().filter(|ob| ob.point >= track_of_point.len()));
        track_of_point.extend(added.iter().map(|&k| other_tracks[k].0));
        tracing::debug!(target: "armcal::calibrate", tracks = added.len(), observations = all_obs.len() - first, "tracks of weak views added through the robot poses");
        obs = all_obs.clone();
        report = fit(&mut model, &mut obs, &hand_from_base, views, o);
    }
    if report.observations < MIN_OBSERVATIONS_PER_PARAMETER * crate::calibrate::GLOBALS {
        return Err(CalibrateError::LostObservations {
            kept: report.observations,
            total,
            max_px: o.max_reprojection_px,
            alpha_u: start.alpha_u,
            alpha_v: start.alpha_v,
            skew: start.skew,
        });
    }
    Ok(MetricFit {
        model,
        all_obs,
        hand_from_base,
        report,
        start,
        track_of_point,
    })
}

/// What a real camera on a robot's hand must satisfy (a fit that ends elsewhere fits the
/// images with a camera that is not one): refused where it does not; the warnings where the
/// fit moved far from the upgrade's start.
fn check_plausible(
    fitted: &MetricFit,
    (width, height): (u32, u32),
    o: &crate::calibrate::CalibrateOptions,
) -> Result<Vec<String>, CalibrateError> {
    let (c_fit, start) = (fitted.model.intrinsics, fitted.start);
    let t = fitted.model.cam_from_hand.inverse().translation.vector;
    let c_mat = nalgebra::Matrix3::new(
        c_fit.alpha_u,
        c_fit.skew,
        c_fit.u0,
        0.0,
        c_fit.alpha_v,
        c_fit.v0,
        0.0,
        0.0,
        1.0,
    );
    let mut implausible = Vec::new();
    if !crate::upgrade::plausible(&c_mat, width, height) {
        implausible.push(format!(
            "its camera is not a real one (alpha_u {:.1}, alpha_v {:.1}, skew {:.1}, u0 {:.1}, v0 {:.1} px for {}x{} images)",
            c_fit.alpha_u, c_fit.alpha_v, c_fit.skew, c_fit.u0, c_fit.v0, width, height
        ));
    }
    let max_offset = o.max_hand_eye_mm;
    if t.norm() > max_offset {
        implausible.push(format!(
            "the camera sits {:.0} mm from the hand's origin (limit calibrate.max_hand_eye_mm = {max_offset:.0} mm; raise it if the camera really is mounted that far)",
            t.norm()
        ));
    }
    if !implausible.is_empty() {
        return Err(CalibrateError::Implausible {
            findings: implausible.join("; "),
        });
    }
    let diagonal = (width as f64).hypot(height as f64);
    let mut warnings = Vec::new();
    let focal_change = ((c_fit.alpha_u / start.alpha_u - 1.0).abs())
        .max((c_fit.alpha_v / start.alpha_v - 1.0).abs());
    let pp_shift = (c_fit.u0 - start.u0).hypot(c_fit.v0 - start.v0);
    if focal_change > FAR_FROM_START_FOCAL || pp_shift > FAR_FROM_START_PP_SHARE * diagonal {
        warnings.push(format!(
            "the fit moved far from the upgrade's start (focal length by {:.0}%, principal point by {:.0} px): check the hold-out below",
            100.0 * focal_change,
            pp_shift
        ));
    }
    Ok(warnings)
}

/// The self-check: the fit again without every k-th view, those views predicted from their
/// robot poses. Refused where the prediction is off by more than [`HOLDOUT_REFUSE_SHARE`] of
/// the image diagonal; a warning (first in `warnings`) beyond [`HOLDOUT_WARN_SHARE`], and one
/// where the robot noise estimate reached a bound.
fn self_check(
    fitted: &MetricFit,
    views: usize,
    (width, height): (u32, u32),
    o: &crate::calibrate::CalibrateOptions,
    warnings: &mut Vec<String>,
) -> Result<Option<crate::calibrate::Holdout>, CalibrateError> {
    let diagonal = (width as f64).hypot(height as f64);
    let report = &fitted.report;
    let every = o.holdout_every;
    let holdout = if every >= 2 {
        // The noise levels are the robot's and the camera's: the hold-out's fit weighs with
        // the ones the full fit estimated.
        let mut held = o.clone();
        if let Some(n) = report.noise {
            held.estimate_noise = false;
            held.image_sigma_px = n.image_px;
            held.pose_prior_deg = Some(n.pose_deg);
            held.pose_prior_mm = Some(n.pose_mm);
        }
        crate::calibrate::holdout(
            &fitted.model,
            &fitted.all_obs,
            &fitted.hand_from_base,
            views,
            every,
            &held,
        )
    } else {
        None
    };
    if let Some(h) = &holdout {
        let median = h.prediction.median_px;
        if !(median <= HOLDOUT_REFUSE_SHARE * diagonal) {
            return Err(CalibrateError::PoorPrediction {
                every,
                test: h.test_views,
                median,
                limit: HOLDOUT_REFUSE_SHARE * diagonal,
                share: 100.0 * HOLDOUT_REFUSE_SHARE,
                fit: h.fit_rms_px,
            });
        }
        if median > HOLDOUT_WARN_SHARE * diagonal {
            warnings.insert(0, format!(
                "views left out of the fit are predicted {median:.1} px off (median; more than {:.0}% of the image diagonal, {:.1} px): the robot poses and the images agree only roughly",
                100.0 * HOLDOUT_WARN_SHARE,
                HOLDOUT_WARN_SHARE * diagonal
            ));
        }
    }
    if let Some(n) = report.noise.filter(|n| n.at_bound) {
        warnings.push(format!(
            "the robot pose noise estimate reached a bound ({:.4} deg, {:.3} mm per axis; bounds {:?} deg, {:?} mm)",
            n.pose_deg,
            n.pose_mm,
            crate::calibrate::POSE_NOISE_DEG,
            crate::calibrate::POSE_NOISE_MM
        ));
    }
    Ok(holdout)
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
) -> CalibrationArtifact {
    let hand_from_cam = model.cam_from_hand.inverse();
    let q = hand_from_cam.rotation;
    let t = hand_from_cam.translation.vector;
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
        hand_eye: HandEye {
            hand_from_cam,
            hand_from_cam_quaternion_xyzw: [q.i, q.j, q.k, q.w],
            hand_from_cam_translation_mm: [t.x, t.y, t.z],
            cam_from_hand: model.cam_from_hand,
        },
        std_dev,
        hand_eye_rotation_std_deg: rot_std,
        fit: report,
        upgrade_start: UpgradeStart {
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
    type Error = Error;
    fn name(&self) -> &'static str {
        "calibrate"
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
    fn options(&self, config: &Config) -> Result<serde_json::Value, Error> {
        Ok(crate::options::to_json("calibrate", &config.calibrate)?)
    }
    fn run(&self, ctx: &mut StageContext<Config>) -> Result<serde_json::Value, Error> {
        let poses: PosesArtifact = ctx.ws.read(&super::artifacts::POSES)?;
        let feats: FeaturesArtifact = ctx.ws.read(&super::artifacts::FEATURES)?;
        let up: UpgradeArtifact = ctx.ws.read(&super::artifacts::UPGRADE)?;
        let motion: MotionReport = ctx.ws.read(&super::artifacts::MOTION)?;
        let problem = metric_problem(ctx.ws, &poses, &up)?;
        let o = &ctx.config.calibrate;
        let fitted = fit_sequence(problem, poses.frames.len(), o)?;
        let size = (feats.width, feats.height);
        let mut warnings = check_plausible(&fitted, size, o)?;
        let holdout = self_check(&fitted, poses.frames.len(), size, o, &mut warnings)?;
        let MetricFit {
            model,
            report,
            track_of_point,
            ..
        } = fitted;
        let art = calibration_artifact(&model, report, size, &up, motion, holdout, warnings);
        ctx.write_json(CALIBRATION_FILE, &art)?;
        ctx.write("points.ply", ply(&model.points).as_bytes())?;
        let rows: Vec<f64> = model
            .points
            .iter()
            .zip(&track_of_point)
            .flat_map(|(p, t)| [*t as f64, p.x, p.y, p.z])
            .collect();
        ctx.write_rows(&super::artifacts::CALIBRATED_POINTS, &rows)?;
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
        let a: CalibrationArtifact = ws.read(&super::artifacts::CALIBRATION)?;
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
        lines.push(match &a.holdout {
            Some(h) => format!(
                "self-check: fitted without every {}th view, the {} views left out are predicted from their robot poses {:.2} px off (median; 90% within {:.2} px, over {} observations)",
                h.every, h.test_views, h.prediction.median_px, h.prediction.p90_px, h.prediction.count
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
    let calibration: CalibrationArtifact = ws.read(&super::artifacts::CALIBRATION)?;
    let (rows, n) = ws.read_rows(&super::artifacts::CALIBRATED_POINTS)?;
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
    /// The observations of the fitted points (from `tracks`) that reproject within
    /// `limit_px` through `cam_from_base` (one pose per image), point by point.
    pub fn observations(
        &self,
        tracks: &[crate::tracks::Track],
        cam_from_base: &[Rigid],
        limit_px: f64,
    ) -> Vec<FittedObs> {
        let mut out = Vec::new();
        for (k, (p, &t)) in self.points.iter().zip(&self.track_of_point).enumerate() {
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

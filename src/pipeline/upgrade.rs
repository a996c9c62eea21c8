//! Stage `upgrade`: the projective reconstruction made metric by the robot's motions (eq. 6),
//! refused when the motion check failed. Artifacts: `upgrade.json` (Y_1, the intrinsics and
//! hand-eye transform from the RQ decomposition of M = N_1 Y_1, every start of the search with
//! its cost, the residuals) and `points_base.npy` (track, x, y, z: the metric scene in the
//! robot-base frame, mm).
//!
//! Where eq. 6 is refused (a scene that one plane dominates leaves the projective frame
//! ill-conditioned), the second metric start takes over: the camera, distortion and hand-eye
//! from the image pairs' epipolar geometry and the robot's motions ([`crate::epipolar`]), the
//! tracks triangulated through the robot poses. `route` names the start the metric fit takes.

use serde::{Deserialize, Serialize};

use crate::epipolar::{EpipolarOptions, EpipolarStart, Reading};
use crate::geometry::rigid::serde_rigid;
use crate::geometry::{Distortion, Intrinsics, Rigid};
use crate::motion::{MotionReport, Verdict};
use crate::options::Config;
use crate::runner::{JsonArtifact, NpyArtifact, Stage, StageContext, Workspace};
use crate::upgrade::sequence::{median, upgrade_sequence, MetricPoints, SequenceInput};
use crate::upgrade::Start;
use crate::Error;

use super::poses::PosesArtifact;
use super::projective::{load_reconstruction, ProjectiveArtifact};
use super::tracks::load_tracks;

/// The stage's [`UpgradeArtifact`] (JSON), as the stages after it read it.
pub const UPGRADE: JsonArtifact<UpgradeArtifact> = JsonArtifact::new("upgrade", UPGRADE_FILE);
/// The upgraded points in the robot base's frame: (track, X, Y, Z).
pub const UPGRADE_POINTS: NpyArtifact<f64> = NpyArtifact::new("upgrade", POINTS_BASE_FILE, 4);
pub use crate::upgrade::UpgradeError;

pub const UPGRADE_FILE: &str = "upgrade.json";
pub const POINTS_BASE_FILE: &str = "points_base.npy";

/// Which start the metric fit takes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Route {
    /// The paper's: the projective reconstruction upgraded by eq. 6.
    #[default]
    Eq6,
    /// The image pairs' epipolar geometry and the robot's motions, with no projective frame.
    Epipolar,
}

impl Route {
    pub fn describe(&self) -> &'static str {
        match self {
            Route::Eq6 => "eq. 6 (the projective reconstruction upgraded)",
            Route::Epipolar => "the pairs' epipolar geometry and the robot motions (eq. 6 refused)",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UpgradeArtifact {
    /// Which start this is.
    #[serde(default)]
    pub route: Route,
    /// Why eq. 6 was refused, where the epipolar route was taken.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eq6_refusal: Option<String>,
    /// The epipolar start's findings, on that route.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epipolar: Option<EpipolarStart>,
    /// The lens distortion of the start, OpenCV's model, on the epipolar route (on eq. 6's,
    /// the projective stage's correction is converted).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distortion: Option<Distortion>,
    /// Position 1 of the paper: the view whose hand frame the metric points are first in.
    pub reference: String,
    pub views: usize,
    /// Y_1, row-major: hand_1 coordinates (mm) to projective coordinates (zero on the
    /// epipolar route: there is no projective frame).
    pub y: [[f64; 4]; 4],
    /// The paper's Table 1 row: alpha_u, alpha_v, skew r, u0, v0 (px).
    pub intrinsics: Intrinsics,
    /// X of eq. 4: hand coordinates to camera coordinates, mm.
    #[serde(with = "serde_rigid")]
    pub cam_from_hand: Rigid,
    /// X^-1, as OpenCV's calibrateHandEye and ROS report it.
    #[serde(with = "serde_rigid")]
    pub hand_from_cam: Rigid,
    /// RMS of the normalised residuals of eq. 6 at the solution (on the epipolar route, the
    /// median Sampson error of the pairs, px).
    pub equation_rms: f64,
    /// Reprojection RMS of the metric points through C X B_1i (with the projective stage's
    /// distortion correction), px.
    pub metric_rms_px: f64,
    /// Its median, px.
    #[serde(default)]
    pub metric_median_px: f64,
    pub starts: Vec<Start>,
    /// Views whose projective camera disagrees with the robot motion, left out of eq. 6 (the
    /// metric fit still uses their observations, through their robot poses).
    #[serde(default)]
    pub outlier_views: Vec<OutlierView>,
    pub motion_verdict: Verdict,
    pub warnings: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutlierView {
    pub image: String,
    /// The view's RMS residual of eq. 6 when it was left out.
    pub equation_rms: f64,
}

pub struct UpgradeStage;

/// Observations each view kept in the projective model (its residuals): how well each camera
/// is known. A track's other observations, filtered out as disagreeing with the model, say
/// nothing of the camera.
fn kept_observations(ws: &Workspace, views: usize) -> Result<Vec<usize>, Error> {
    let (res, nres) = ws.read_rows(&super::projective::PROJECTIVE_RESIDUALS)?;
    let mut seen = vec![0usize; views];
    for r in 0..nres {
        if let Some(c) = seen.get_mut(res[6 * r + 1] as usize) {
            *c += 1;
        }
    }
    Ok(seen)
}

/// The upgrade's warnings: views left out of eq. 6, weak motions (of every view, or of the
/// views eq. 6 kept), a large skew.
fn upgrade_warnings(
    outlier_views: &[OutlierView],
    view_rms: &[f64],
    (motion, kept_motion): (&MotionReport, Option<&MotionReport>),
    intrinsics: &Intrinsics,
) -> Vec<String> {
    let mut warnings = Vec::new();
    for v in outlier_views {
        warnings.push(format!(
            "{} disagrees with the robot motion (eq. 6 residual {:.4}, the other views' median {:.4}); left out of the upgrade, kept in the metric fit through its robot pose",
            v.image,
            v.equation_rms,
            median(view_rms)
        ));
    }
    if motion.verdict == Verdict::Weak {
        warnings.push(format!(
            "the motions determine the calibration only weakly: {}",
            motion.summary()
        ));
    }
    if let Some(k) = kept_motion.filter(|k| k.verdict == Verdict::Weak) {
        warnings.push(format!(
            "the motions of the views eq. 6 kept determine the calibration only weakly: {}",
            k.summary()
        ));
    }
    if intrinsics.skew.abs() > 0.05 * intrinsics.alpha_u {
        warnings.push(format!(
            "the skew r = {:.1} px is large: a sign of a poor solution, not of the camera",
            intrinsics.skew
        ));
    }
    warnings
}

/// What the upgrade stage reads of the configuration: its own section, the motion check's
/// thresholds (applied again to the views eq. 6 keeps), and the pose direction, whose
/// alternative it names when the motions disagree.
#[derive(Debug, Clone, Serialize)]
pub struct UpgradeStageOptions {
    pub upgrade: crate::upgrade::UpgradeOptions,
    /// The motion check's thresholds, applied again to the views eq. 6 keeps.
    pub motion: crate::motion::MotionOptions,
    #[serde(rename = "poses.direction")]
    pub pose_direction: crate::poses::Direction,
    /// The second start, where eq. 6 refuses.
    pub epipolar: EpipolarOptions,
}

impl Stage for UpgradeStage {
    type Config = Config;
    type Options = UpgradeStageOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "upgrade"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "the metric upgrade by the robot motions (eq. 6), intrinsics and hand-eye"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["poses", "motion", "features", "tracks", "projective"]
    }
    fn options(&self, config: &Config) -> UpgradeStageOptions {
        UpgradeStageOptions {
            upgrade: config.upgrade.clone(),
            motion: config.motion.clone(),
            pose_direction: config.poses.direction,
            epipolar: config.epipolar.clone(),
        }
    }
    fn run(&self, ctx: &mut StageContext<UpgradeStageOptions>) -> Result<serde_json::Value, Error> {
        let motion: MotionReport = ctx.ws.read(&super::motion::MOTION)?;
        if motion.verdict == Verdict::Fail {
            return Err(Error::DegenerateMotion {
                summary: motion.summary(),
            });
        }
        let poses: PosesArtifact = ctx.ws.read(&super::poses::POSES)?;
        let proj: ProjectiveArtifact = ctx.ws.read(&super::projective::PROJECTIVE)?;
        let (cams, points) = load_reconstruction(ctx.ws)?;
        let tracks = load_tracks(ctx.ws)?;
        let base_from_hand: Vec<Rigid> = poses.frames.iter().map(|f| f.base_from_hand).collect();
        let images: Vec<String> = poses.frames.iter().map(|f| f.image.clone()).collect();
        let up = match upgrade_sequence(
            &SequenceInput {
                cams: &cams,
                points: &points,
                tracks: &tracks,
                base_from_hand: &base_from_hand,
                kept_observations: &kept_observations(ctx.ws, cams.len())?,
                distortion: &proj.distortion,
                other_direction: ctx.options.pose_direction.other().name(),
                images: &images,
                motion: &ctx.options.motion,
            },
            &ctx.options.upgrade,
        ) {
            Ok(up) => up,
            Err(refusal) if ctx.options.epipolar.enabled => {
                return epipolar_route(ctx, (&poses, &base_from_hand, &motion), &tracks, refusal)
            }
            Err(refusal) => return Err(refusal.into()),
        };
        let (sol, intrinsics, cam_from_hand) = (&up.solution, up.intrinsics, up.cam_from_hand);
        let outlier_views: Vec<OutlierView> = up
            .outliers
            .iter()
            .map(|&(i, r)| OutlierView {
                image: poses.frames[i].image.clone(),
                equation_rms: r,
            })
            .collect();
        let MetricPoints {
            rows,
            metric_rms_px,
            metric_median_px,
            ..
        } = up.points;
        let npts = rows.len() / 4;
        ctx.write_rows(&UPGRADE_POINTS, &rows)?;
        let warnings = upgrade_warnings(
            &outlier_views,
            &sol.view_rms,
            (&motion, up.kept_motion.as_ref()),
            &intrinsics,
        );
        let art = UpgradeArtifact {
            route: Route::Eq6,
            eq6_refusal: None,
            epipolar: None,
            distortion: None,
            reference: poses.frames[up.reference].image.clone(),
            views: up.kept.len(),
            y: [0, 1, 2, 3].map(|r| [0, 1, 2, 3].map(|k| sol.y[(r, k)])),
            intrinsics,
            cam_from_hand,
            hand_from_cam: cam_from_hand.inverse(),
            equation_rms: sol.rms,
            metric_rms_px,
            metric_median_px,
            starts: sol.starts.clone(),
            outlier_views: outlier_views.clone(),
            motion_verdict: motion.verdict,
            warnings,
        };
        ctx.write_json(UPGRADE_FILE, &art)?;
        Ok(counts(&art, npts))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let a: UpgradeArtifact = ws.read(&UPGRADE)?;
        let c = &a.intrinsics;
        let mut out = Vec::new();
        if a.route == Route::Epipolar {
            out.push(format!("route: {}", a.route.describe()));
        }
        out.push(format!(
            "alpha_u {:.2}  alpha_v {:.2}  alpha_u/alpha_v {:.4}  r {:.2}  u0 {:.2}  v0 {:.2}  (px); metric reprojection RMS {:.3} px",
            c.alpha_u, c.alpha_v, c.alpha_u / c.alpha_v, c.skew, c.u0, c.v0, a.metric_rms_px
        ));
        out.extend(a.warnings.iter().map(|w| format!("warning: {w}")));
        Ok(out)
    }
}

/// The stage's counts (its manifest's summary).
fn counts(art: &UpgradeArtifact, points: usize) -> serde_json::Value {
    let (c, h) = (&art.intrinsics, &art.hand_from_cam);
    let mut v = serde_json::json!({
        "alpha_u": c.alpha_u, "alpha_v": c.alpha_v, "skew": c.skew, "u0": c.u0, "v0": c.v0,
        "hand_from_cam_translation_mm": [h.translation.vector.x, h.translation.vector.y, h.translation.vector.z],
        "hand_from_cam_rotation_deg": h.rotation.angle().to_degrees(),
        "metric_rms_px": art.metric_rms_px,
        "points": points,
    });
    if art.route == Route::Epipolar {
        v["route"] = serde_json::json!("epipolar");
    }
    v
}

/// The second start, where eq. 6 was refused with `refusal`: the camera, distortion and
/// hand-eye from the pairs' epipolar geometry, the tracks triangulated through the robot
/// poses. Refused in turn with both findings.
fn epipolar_route(
    ctx: &mut StageContext<UpgradeStageOptions>,
    (poses, base_from_hand, motion): (&PosesArtifact, &[Rigid], &MotionReport),
    tracks: &[crate::tracks::Track],
    refusal: UpgradeError,
) -> Result<serde_json::Value, Error> {
    let o = &ctx.options.epipolar;
    let feats: super::features::FeaturesArtifact = ctx.ws.read(&super::features::FEATURES)?;
    let reversed: Vec<Rigid> = base_from_hand.iter().map(|p| p.inverse()).collect();
    let given = ctx.options.pose_direction.name();
    let other = ctx.options.pose_direction.other().name();
    // eq. 6's comparison of the two readings weighs residuals, not calibrations: the
    // readings' starts below judge them.
    let refusal = refusal.without_advice();
    let start = crate::epipolar::start_from_readings(
        &Reading {
            name: given,
            base_from_hand,
        },
        &Reading {
            name: other,
            base_from_hand: &reversed,
        },
        tracks,
        (feats.width, feats.height),
        o,
    )
    .map_err(|epipolar| Error::NoMetricStart {
        eq6: refusal.to_string(),
        epipolar,
    })?;
    let scene = crate::epipolar::scene(&start, tracks, base_from_hand);
    let npts = scene.rows.len() / 4;
    ctx.write_rows(&UPGRADE_POINTS, &scene.rows)?;
    let mut warnings = vec![format!(
        "eq. 6 was refused ({refusal}); the metric fit starts from the image pairs' epipolar geometry and the robot motions ({} pairs, median Sampson error {:.2} px)",
        start.pairs, start.median_px
    )];
    warnings.extend(upgrade_warnings(
        &[],
        &[],
        (motion, None),
        &start.intrinsics,
    ));
    let art = UpgradeArtifact {
        route: Route::Epipolar,
        eq6_refusal: Some(refusal.to_string()),
        distortion: Some(start.distortion),
        reference: poses
            .frames
            .first()
            .map(|f| f.image.clone())
            .unwrap_or_default(),
        views: poses.frames.len(),
        y: [[0.0; 4]; 4],
        intrinsics: start.intrinsics,
        cam_from_hand: start.cam_from_hand,
        hand_from_cam: start.cam_from_hand.inverse(),
        equation_rms: start.median_px,
        metric_rms_px: scene.rms_px,
        metric_median_px: scene.median_px,
        starts: Vec::new(),
        outlier_views: Vec::new(),
        motion_verdict: motion.verdict,
        warnings,
        epipolar: Some(start),
    };
    ctx.write_json(UPGRADE_FILE, &art)?;
    Ok(counts(&art, npts))
}

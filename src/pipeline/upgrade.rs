//! Stage `upgrade`: the projective reconstruction made metric by the robot's motions (eq. 6),
//! refused when the motion check failed. Artifacts: `upgrade.json` (Y_1, the intrinsics and
//! hand-eye transform from the RQ decomposition of M = N_1 Y_1, every start of the search with
//! its cost, the residuals) and `points_base.npy` (track, x, y, z: the metric scene in the
//! robot-base frame, mm).

use nalgebra::{Matrix3x4, Matrix4, Vector4};
use serde::{Deserialize, Serialize};

use crate::geometry::rigid::{rigid, serde_rigid};
use crate::geometry::rotation::nearest_rotation;
use crate::geometry::{Intrinsics, Rigid};
use crate::motion::{MotionReport, Verdict};
use crate::options::Config;
use crate::runner::{Stage, StageContext, Workspace};
use crate::upgrade::{decompose, observation_weights, solve_robust, Start};
use crate::Error;

use super::poses::PosesArtifact;
use super::projective::{load_reconstruction, ProjectiveArtifact};
use super::tracks::load_tracks;
pub use crate::upgrade::UpgradeError;

pub const UPGRADE_FILE: &str = "upgrade.json";
pub const POINTS_BASE_FILE: &str = "points_base.npy";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UpgradeArtifact {
    /// Position 1 of the paper: the view whose hand frame the metric points are first in.
    pub reference: String,
    pub views: usize,
    /// Y_1, row-major: hand_1 coordinates (mm) to projective coordinates.
    pub y: [[f64; 4]; 4],
    /// The paper's Table 1 row: alpha_u, alpha_v, skew r, u0, v0 (px).
    pub intrinsics: Intrinsics,
    /// X of eq. 4: hand coordinates to camera coordinates, mm.
    #[serde(with = "serde_rigid")]
    pub cam_from_hand: Rigid,
    /// X^-1, as OpenCV's calibrateHandEye and ROS report it.
    #[serde(with = "serde_rigid")]
    pub hand_from_cam: Rigid,
    /// RMS of the normalised residuals of eq. 6 at the solution.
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

/// Largest RMS of the (weighted, normalised) residuals of eq. 6 accepted: the residuals are
/// relative errors of the 3x4 camera matrices, and a start more than 5% off a camera is no
/// start for the metric fit. Measured on consistent sequences: the sample 2e-4, tabb1 7e-4,
/// kuka_1 1e-3, CS_synthetic_1 0.014 (wide baselines, far scene, three rotating views); the
/// sample with its poses reversed 0.046. Consistency itself is judged by the comparisons
/// below, not by this bound.
const MAX_EQUATION_RMS: f64 = 0.05;
/// The other reading of the pose file (the inverse transforms) is reported as the likely one
/// when it satisfies eq. 6 this many times better (tabb1: the right reading 7e-4, the reverse
/// 4.6e-3).
const ALTERNATIVE_RATIO: f64 = 2.0;
/// Largest median reprojection of the upgraded scene through C X B_1i, as a share of the image
/// diagonal. The upgrade only starts the metric fit, whose robust rounds recover from starts a
/// tenth of the image off (kuka_1 less its first image: a median of 230 px on a 2275 px
/// diagonal; tabb1 2.3 px on 800); poses read in the wrong direction are off by the order of
/// the image itself (tabb1 reversed: 873 px on 800). The metric fit's own checks judge the
/// result.
const MAX_METRIC_MEDIAN_SHARE: f64 = 0.25;

pub struct UpgradeStage;

fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| *x > 0.0).collect();
    s.sort_by(|a, b| a.total_cmp(b));
    s.get(s.len() / 2).copied().unwrap_or(0.0)
}

/// The upgraded scene in the robot-base frame, and how it reprojects through the robot poses.
struct MetricPoints {
    /// track, x, y, z per point (mm).
    rows: Vec<f64>,
    metric_rms_px: f64,
    metric_median_px: f64,
    /// Observations in front of their cameras.
    count: usize,
}

/// Metric points P = Y^-1 S (hand_1 frame, eq. 7), then base_from_hand_1 P, each point's
/// observations reprojected through C X B_1i (with the projective stage's distortion
/// correction).
fn metric_points(
    points: &[(usize, Vector4<f64>)],
    tracks: &[crate::tracks::Track],
    cams: &[Option<Matrix3x4<f64>>],
    poses: &PosesArtifact,
    (yinv, base_from_ref): (&Matrix4<f64>, &Rigid),
    (c, cam_from_hand): (&nalgebra::Matrix3<f64>, &Rigid),
    distortion: &crate::projective::distortion::RadialDistortion,
) -> MetricPoints {
    let (yinv, base_from_ref, c, cam_from_hand) = (*yinv, *base_from_ref, *c, *cam_from_hand);
    let mut rows = Vec::new();
    let (mut sq, mut count) = (0.0, 0usize);
    let mut errors = Vec::new();
    for (track, s) in points {
        let p: Vector4<f64> = yinv * s;
        if p.w.abs() < 1e-12 {
            continue;
        }
        let ph = nalgebra::Point3::from(p.xyz() / p.w);
        let pb = base_from_ref * ph;
        rows.extend_from_slice(&[*track as f64, pb.x, pb.y, pb.z]);
        for o in &tracks[*track] {
            let i = o.image;
            if cams[i].is_none() {
                continue;
            }
            let pc = cam_from_hand * (poses.frames[i].base_from_hand.inverse() * pb);
            if pc.z <= 0.0 {
                continue;
            }
            let q = c * pc.coords;
            let u = distortion.undistort([o.x[0], o.x[1]]);
            let e2 = (q.x / q.z - u[0]).powi(2) + (q.y / q.z - u[1]).powi(2);
            sq += e2;
            errors.push(e2.sqrt());
            count += 1;
        }
    }
    let metric_rms_px = (sq / count.max(1) as f64).sqrt();
    // The median, not the RMS: a few points near a camera's plane reproject millions of
    // pixels off in a good upgrade too (the metric fit removes them).
    errors.sort_by(|a, b| a.total_cmp(b));
    let metric_median_px = errors
        .get(errors.len() / 2)
        .copied()
        .unwrap_or(f64::INFINITY);
    MetricPoints {
        rows,
        metric_rms_px,
        metric_median_px,
        count,
    }
}

/// The metric camera of M = N_1 Y_1 by RQ decomposition (C, and X as a rigid transform with
/// the nearest rotation), and Y_1^-1; `NoSolution` where either is singular.
fn metric_camera(
    m: &Matrix3x4<f64>,
    y: &Matrix4<f64>,
    starts: usize,
) -> Result<(nalgebra::Matrix3<f64>, Rigid, Intrinsics, Matrix4<f64>), UpgradeError> {
    let (c, r, t) = decompose(m).ok_or(UpgradeError::NoSolution { starts })?;
    let cam_from_hand = rigid(nearest_rotation(&r), t);
    let intrinsics = Intrinsics {
        alpha_u: c[(0, 0)],
        alpha_v: c[(1, 1)],
        skew: c[(0, 1)],
        u0: c[(0, 2)],
        v0: c[(1, 2)],
    };
    // Metric points: P = Y^-1 S (hand_1 frame), then base_from_hand_1 P.
    let yinv: Matrix4<f64> = y.try_inverse().ok_or(UpgradeError::NoSolution { starts })?;
    Ok((c, cam_from_hand, intrinsics, yinv))
}

/// Observations each of the views `ids` kept in the projective model (its residuals): how
/// well each camera is known. A track's other observations, filtered out as disagreeing with
/// the model, say nothing of the camera.
fn kept_observations(ws: &Workspace, views: usize, ids: &[usize]) -> Result<Vec<usize>, Error> {
    let (res, nres) = ws.read_rows(&super::artifacts::PROJECTIVE_RESIDUALS)?;
    let mut seen = vec![0usize; views];
    for r in 0..nres {
        if let Some(c) = seen.get_mut(res[6 * r + 1] as usize) {
            *c += 1;
        }
    }
    Ok(ids.iter().map(|&i| seen[i]).collect())
}

/// The upgrade's warnings: views left out of eq. 6, weak motions, a large skew.
fn upgrade_warnings(
    outlier_views: &[OutlierView],
    view_rms: &[f64],
    motion: &MotionReport,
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
    if intrinsics.skew.abs() > 0.05 * intrinsics.alpha_u {
        warnings.push(format!(
            "the skew r = {:.1} px is large: a sign of a poor solution, not of the camera",
            intrinsics.skew
        ));
    }
    warnings
}

/// Whether eq. 6's solution is one to go on from: some start gives a real camera, the
/// residual is within [`MAX_EQUATION_RMS`], and the other reading of the pose file (its RMS
/// `alternative`, where it gives a real camera) does not fit [`ALTERNATIVE_RATIO`] times
/// better. A refusal names every test that failed, with its figures.
fn judge(
    robust: &crate::upgrade::RobustSolution,
    alternative: Option<f64>,
    direction: crate::poses::Direction,
) -> Result<(), UpgradeError> {
    let sol = &robust.solution;
    let plausible = sol.starts.iter().filter(|s| s.plausible).count();
    let other_direction = match direction {
        crate::poses::Direction::BaseFromHand => "hand_from_base",
        crate::poses::Direction::HandFromBase => "base_from_hand",
    };
    let alternative_better = alternative.filter(|a| *a * ALTERNATIVE_RATIO < sol.rms);
    if plausible == 0 || sol.rms > MAX_EQUATION_RMS || alternative_better.is_some() {
        let mut failed = Vec::new();
        if let Some(a) = alternative_better {
            failed.push(format!(
                "read as {other_direction} the motions agree better (eq. 6 RMS {a:.4} against {:.4}): pass --pose-direction {other_direction}",
                sol.rms
            ));
        }
        if sol.rms > MAX_EQUATION_RMS {
            failed.push(format!(
                "the self-calibration equations (eq. 6) are left with an RMS residual of {:.4} over {} views (accepted up to {MAX_EQUATION_RMS}; {} views were left out as outliers, fewer than half may be)",
                sol.rms,
                robust.kept.len(),
                robust.outliers.len()
            ));
        }
        if plausible == 0 {
            failed.push(format!(
                "none of the {} starts gives a real camera (aspect below {}, skew below {} of the focal length, principal point near the image)",
                sol.starts.len(),
                crate::upgrade::MAX_ASPECT,
                crate::upgrade::MAX_SKEW_RATIO
            ));
        }
        if alternative_better.is_none() {
            failed.push(match alternative {
                Some(a) => {
                    format!("read as {other_direction} the poses do no better (eq. 6 RMS {a:.4})")
                }
                None => {
                    format!("read as {other_direction} the poses give no real camera either")
                }
            });
        }
        return Err(UpgradeError::Inconsistent {
            finding: failed.join("; "),
        });
    }
    Ok(())
}

impl Stage for UpgradeStage {
    type Config = Config;
    type Error = Error;
    fn name(&self) -> &'static str {
        "upgrade"
    }
    fn about(&self) -> &'static str {
        "the metric upgrade by the robot motions (eq. 6), intrinsics and hand-eye"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["poses", "motion", "tracks", "projective"]
    }
    fn options(&self, config: &Config) -> Result<serde_json::Value, Error> {
        Ok(crate::options::to_json("upgrade", &config.upgrade)?)
    }
    fn run(&self, ctx: &mut StageContext<Config>) -> Result<serde_json::Value, Error> {
        let motion: MotionReport = ctx.ws.read(&super::artifacts::MOTION)?;
        if motion.verdict == Verdict::Fail {
            return Err(Error::DegenerateMotion {
                summary: motion.summary(),
            });
        }
        let poses: PosesArtifact = ctx.ws.read(&super::artifacts::POSES)?;
        let proj: ProjectiveArtifact = ctx.ws.read(&super::artifacts::PROJECTIVE)?;
        let (cams, points) = load_reconstruction(ctx.ws)?;
        let ids: Vec<usize> = (0..cams.len()).filter(|&i| cams[i].is_some()).collect();
        let reference = ids[0];
        let n: Vec<Matrix3x4<f64>> = ids.iter().filter_map(|&i| cams[i]).collect();
        let base_from_ref = poses.frames[reference].base_from_hand;
        let b: Vec<Rigid> = ids
            .iter()
            .map(|&i| poses.frames[i].base_from_hand.inverse() * base_from_ref)
            .collect();
        let size = (
            proj.distortion.center[0] * 2.0 + 1.0,
            proj.distortion.center[1] * 2.0 + 1.0,
        );
        let weights = observation_weights(&kept_observations(ctx.ws, cams.len(), &ids)?);
        let solve_with = |b: &[Rigid]| {
            solve_robust(
                &n,
                b,
                &weights,
                0,
                size.0.round() as u32,
                size.1.round() as u32,
                &ctx.config.upgrade,
            )
        };
        let robust = solve_with(&b).ok_or(UpgradeError::NoSolution { starts: 24 })?;
        let sol = &robust.solution;
        tracing::debug!(target: "armcal::upgrade", view_rms = ?sol.view_rms, outliers = ?robust.outliers, "eq. 6 residual per view");
        let outlier_views: Vec<OutlierView> = robust
            .outliers
            .iter()
            .map(|&(k, r)| OutlierView {
                image: poses.frames[ids[k]].image.clone(),
                equation_rms: r,
            })
            .collect();
        // The other reading of the pose file: each transform inverted.
        let alternative = {
            let inv_ref = poses.frames[reference].base_from_hand.inverse();
            let b_alt: Vec<Rigid> = ids
                .iter()
                .map(|&i| poses.frames[i].base_from_hand * inv_ref)
                .collect();
            solve_with(&b_alt)
                .filter(|a| a.solution.starts.iter().any(|s| s.plausible))
                .map(|a| a.solution.rms)
        };
        judge(&robust, alternative, ctx.config.poses.direction)?;
        let m = n[0] * sol.y;
        let ids: Vec<usize> = robust.kept.iter().map(|&k| ids[k]).collect();
        let (c, cam_from_hand, intrinsics, yinv) = metric_camera(&m, &sol.y, sol.starts.len())?;
        let tracks = load_tracks(ctx.ws)?;
        let metric = metric_points(
            &points,
            &tracks,
            &cams,
            &poses,
            (&yinv, &base_from_ref),
            (&c, &cam_from_hand),
            &proj.distortion,
        );
        let MetricPoints {
            rows,
            metric_rms_px,
            metric_median_px,
            count,
        } = metric;
        let max_median_px = MAX_METRIC_MEDIAN_SHARE * size.0.hypot(size.1);
        if metric_median_px > max_median_px {
            return Err(UpgradeError::Inconsistent {
                finding: format!(
                    "the upgraded scene reprojects at a median {metric_median_px:.1} px through the robot poses ({count} observations in front of the cameras; a consistent sequence gives a few px, limit {max_median_px:.0} px, {:.0}% of the image diagonal)",
                    100.0 * MAX_METRIC_MEDIAN_SHARE
                ),
            }
            .into());
        }
        let npts = rows.len() / 4;
        ctx.write_rows(&super::artifacts::UPGRADE_POINTS, &rows)?;
        let warnings = upgrade_warnings(&outlier_views, &sol.view_rms, &motion, &intrinsics);
        let art = UpgradeArtifact {
            reference: poses.frames[reference].image.clone(),
            views: ids.len(),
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
        let h = art.hand_from_cam;
        Ok(serde_json::json!({
            "alpha_u": intrinsics.alpha_u, "alpha_v": intrinsics.alpha_v, "skew": intrinsics.skew,
            "u0": intrinsics.u0, "v0": intrinsics.v0,
            "hand_from_cam_translation_mm": [h.translation.vector.x, h.translation.vector.y, h.translation.vector.z],
            "hand_from_cam_rotation_deg": h.rotation.angle().to_degrees(),
            "metric_rms_px": art.metric_rms_px,
            "points": npts,
        }))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let a: UpgradeArtifact = ws.read(&super::artifacts::UPGRADE)?;
        let c = &a.intrinsics;
        let mut out = vec![format!(
            "alpha_u {:.2}  alpha_v {:.2}  alpha_u/alpha_v {:.4}  r {:.2}  u0 {:.2}  v0 {:.2}  (px); metric reprojection RMS {:.3} px",
            c.alpha_u, c.alpha_v, c.alpha_u / c.alpha_v, c.skew, c.u0, c.v0, a.metric_rms_px
        )];
        out.extend(a.warnings.iter().map(|w| format!("warning: {w}")));
        Ok(out)
    }
}

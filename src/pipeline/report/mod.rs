//! Stage `report`: one self-contained HTML page (`report.html`: inline SVG and CSS, no script,
//! no network) drawn from the artifacts: the result as the paper's Table 1 row with standard
//! deviations, the hand-eye transform, the motion-check figures, the reprojection residual
//! histogram, the RMS per view, the residual vectors over the image (distortion left over
//! shows there), the track lengths, the camera trajectory and the metric scene from above and
//! from the side in the base frame, the comparison tables where stage `compare` has run, and
//! the stage timings. Also `armcal report --work DIR`. The page's sections are built in
//! [`page`] from the artifacts; the plots are [`crate::report`]'s.

pub mod page;

use crate::calibrate::corrected_pose;
use crate::geometry::Rigid;
use crate::motion::MotionReport;
use crate::options::Config;
use crate::runner::{Stage, StageContext};
use crate::Error;

use page::{Partial, Report};

use super::calibrate::load_fitted;
use super::motion::MOTION_FILE;
use super::poses::{PosesArtifact, POSES_FILE};
use super::projective::{ProjectiveArtifact, PROJECTIVE_FILE};
use super::tracks::{load_tracks, TrackStats, TRACK_STATS_FILE};
use super::upgrade::{UpgradeArtifact, UPGRADE_FILE};

pub const REPORT_FILE: &str = "report.html";

pub struct ReportStage;

/// When the calibration was made: the calibrate stage's finishing time (its manifest's).
fn calibrated_on(ws: &crate::runner::Workspace) -> String {
    match ws.manifest("calibrate").map(|m| m.finished_unix_s) {
        Some(t) if t > 0 => crate::util::time::utc_string(t),
        _ => "an unrecorded date".into(),
    }
}

/// Per image (by name): where it was left out and why, empty where it was used throughout.
fn view_notes(
    poses: &PosesArtifact,
    proj: &ProjectiveArtifact,
    up: &UpgradeArtifact,
    cal: &super::calibrate::CalibrationArtifact,
) -> Vec<(String, String)> {
    poses
        .frames
        .iter()
        .enumerate()
        .map(|(v, f)| {
            let mut parts = Vec::new();
            if let Some(u) = proj.unregistered.iter().find(|u| u.image == f.image) {
                parts.push(format!(
                    "not in the projective reconstruction ({})",
                    u.reason
                ));
            }
            if let Some(o) = up.outlier_views.iter().find(|o| o.image == f.image) {
                parts.push(format!(
                    "left out of the upgrade (eq. 6 residual {:.4})",
                    o.equation_rms
                ));
            }
            if cal.fit.rms_per_view_px.get(v).copied().flatten().is_none() {
                parts.push("not in the metric fit (no observation of a fitted point)".into());
            }
            (f.image.clone(), parts.join("; "))
        })
        .collect()
}

impl Stage for ReportStage {
    type Config = Config;
    /// The whole configuration: the report lists every option.
    type Options = Config;
    type Error = Error;
    fn name(&self) -> &'static str {
        "report"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "the HTML report of a work directory (also written at the end of `run`)"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &[
            "poses",
            "motion",
            "tracks",
            "projective",
            "upgrade",
            "calibrate",
        ]
    }
    fn optional_upstream(&self) -> &'static [&'static str] {
        &["compare"]
    }
    fn options(&self, config: &Config) -> Config {
        config.clone()
    }
    fn run(&self, ctx: &mut StageContext<Config>) -> Result<serde_json::Value, Error> {
        let ws = ctx.ws;
        let poses: PosesArtifact = ws.read(&super::poses::POSES)?;
        let motion: MotionReport = ws.read(&super::motion::MOTION)?;
        let stats: TrackStats = ws.read(&super::tracks::TRACK_STATS)?;
        let proj: ProjectiveArtifact = ws.read(&super::projective::PROJECTIVE)?;
        let up: UpgradeArtifact = ws.read(&super::upgrade::UPGRADE)?;
        let fitted = load_fitted(ws)?;
        let cal = &fitted.calibration;
        let n = fitted.points.len();
        let tracks = load_tracks(ws)?;
        let cam_from_base = fitted_cam_from_base(&poses, cal);
        let limit = ctx.options.calibrate.max_reprojection_px;
        let obs = fitted.observations(&tracks, &cam_from_base, limit);
        let comparison = match ws.manifest("compare") {
            Some(_) => {
                let md = ws.read_artifact("compare", super::compare::COMPARE_MARKDOWN)?;
                Some(String::from_utf8_lossy(&md).into_owned())
            }
            None => None,
        };
        let html = page::full(&Report {
            poses: &poses,
            motion: &motion,
            stats: &stats,
            cal,
            points: &fitted.points,
            cam_from_base: &cam_from_base,
            obs: &obs,
            limit,
            notes: view_notes(&poses, &proj, &up, cal),
            calibrated_on: calibrated_on(ws),
            comparison,
            options_toml: ctx.options.to_toml()?,
            timings: stage_timings(ws),
        });
        ctx.write(REPORT_FILE, html.as_bytes())?;
        Ok(serde_json::json!({ "residuals": obs.len(), "points": n }))
    }
}

/// The cameras as the fit has them (reported poses with their corrections).
fn fitted_cam_from_base(
    poses: &PosesArtifact,
    cal: &super::calibrate::CalibrationArtifact,
) -> Vec<Rigid> {
    let x = cal.hand_eye.cam_from_hand;
    poses
        .frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let h = f.base_from_hand.inverse();
            let h = cal
                .pose_corrections
                .get(i)
                .map(|c| corrected_pose(&h, c))
                .unwrap_or(h);
            x * h
        })
        .collect()
}

/// The wall time of each stage that has run, in pipeline order (s).
fn stage_timings(ws: &crate::runner::Workspace) -> Vec<(&'static str, f64)> {
    super::stage_names()
        .into_iter()
        .filter_map(|s| ws.manifest(s).map(|m| (s, m.wall_time_s)))
        .collect()
}

/// The report's page when the run stopped before the calibration: the verdict (refused, with
/// the error, which says what to change), every stage's state, what the stages that did run
/// found (the images and poses, the motion check, the tracks, the projective registration and
/// the views it left out, the upgrade), and the options. Written to `report/report.html` in
/// place of a full report (the report stage is marked as not run, with the reason), without
/// rerunning anything. Returns the page's path.
pub fn write_partial(
    ws: &crate::runner::Workspace,
    config: &Config,
    error: &str,
) -> Result<std::path::PathBuf, Error> {
    let date = crate::util::time::utc_string(crate::util::time::unix_now());
    let mut stages = Vec::new();
    for (name, status) in ws.statuses(&super::stages(), config)? {
        if !super::in_whole_run(&name, config) && ws.manifest(&name).is_none() {
            continue;
        }
        stages.push((name, status.label()));
    }
    let html = page::partial(&Partial {
        images_dir: &config.inputs.images,
        poses_path: &config.inputs.poses,
        date,
        error,
        stages,
        poses: ws.read_json("poses", POSES_FILE).ok(),
        motion: ws.read_json("motion", MOTION_FILE).ok(),
        tracks: ws.read_json("tracks", TRACK_STATS_FILE).ok(),
        projective: ws.read_json("projective", PROJECTIVE_FILE).ok(),
        upgrade: ws.read_json("upgrade", UPGRADE_FILE).ok(),
        options_toml: config.to_toml()?,
    });
    Ok(ws.record_not_run(
        "report",
        "not written: the run was refused (the failed stage above says why); report.html shows what it reached",
        REPORT_FILE,
        html.as_bytes(),
    )?)
}

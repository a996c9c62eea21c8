//! The report's HTML pages, section by section: the full page once the calibration is made
//! ([`full`]) and the page of a refused run ([`partial`]). Each takes what the stages found as
//! a typed struct and returns the page's text; reading the artifacts is the caller's.

use std::fmt::Write;
use std::path::Path;

use nalgebra::Point3;

use crate::geometry::Rigid;
use crate::motion::MotionReport;
use crate::pipeline::calibrate::{CalibrationArtifact, FittedObs};
use crate::pipeline::poses::PosesArtifact;
use crate::pipeline::projective::ProjectiveArtifact;
use crate::pipeline::tracks::TrackStats;
use crate::pipeline::upgrade::UpgradeArtifact;

use crate::report::{bars, esc, histogram, map, markdown_to_html, quiver};

/// The files a run writes for its user, and what each is for.
const OUTPUT_FILES: &str = "<h2>Output files</h2><ul id=\"outputs\">\
<li><code>calibrate/calibration.json</code>: everything, with standard deviations, the noise levels, the self-check and the warnings</li>\
<li><code>calibrate/camera.yaml</code>: the intrinsics and distortion as OpenCV FileStorage (cv::FileStorage, calibrateCamera's layout)</li>\
<li><code>calibrate/camera_info.yaml</code>: the same as a ROS sensor_msgs/CameraInfo</li>\
<li><code>export/hand_from_cam.txt</code>: the hand-eye transform as a 4x4 matrix (mm)</li>\
<li><code>export/hand_eye.urdf.xml</code>: a fixed URDF joint from the flange to the camera</li>\
<li><code>export/static_transform_publisher.txt</code>: the arguments of ROS 1 and 2 static_transform_publisher (m, quaternion x y z w)</li>\
<li><code>export/colmap/</code>: a COLMAP text model (cameras, images, points) to inspect in COLMAP</li>\
<li><code>export/points.ply</code>, <code>calibrate/points.ply</code>: the metric scene in the robot-base frame (mm)</li>\
<li><code>compare/compare.md</code>: the comparison table (with <code>armcal compare</code>)</li>\
<li><code>report/report.html</code>: this page</li></ul>";
/// At most this many residual arrows and map points are drawn (a subsample in a fixed order).
const MAX_ARROWS: usize = 3000;
const MAX_MAP_POINTS: usize = 6000;
/// Residual arrows are drawn this many times longer than they are.
const ARROW_SCALE: f64 = 20.0;

/// What the full report shows, gathered from the artifacts.
pub struct Report<'a> {
    pub poses: &'a PosesArtifact,
    pub motion: &'a MotionReport,
    pub stats: &'a TrackStats,
    pub cal: &'a CalibrationArtifact,
    /// The metric points, base frame.
    pub points: &'a [Point3<f64>],
    /// The cameras as the fit has them (reported poses with their corrections).
    pub cam_from_base: &'a [Rigid],
    /// The observations the fit kept (within `limit`).
    pub obs: &'a [FittedObs],
    /// `calibrate.max_reprojection_px`.
    pub limit: f64,
    /// Per image (by name): where it was left out and why, empty where it was used throughout.
    pub notes: Vec<(String, String)>,
    /// When the calibration was made.
    pub calibrated_on: String,
    /// Stage `compare`'s Markdown, where it has run.
    pub comparison: Option<String>,
    /// The run's options as TOML.
    pub options_toml: String,
    /// Wall time of each stage that has run, in pipeline order (s).
    pub timings: Vec<(&'static str, f64)>,
}

/// What a refused run's page shows, gathered from the stages that did run.
pub struct Partial<'a> {
    pub images_dir: &'a Path,
    pub poses_path: &'a Path,
    /// When the page is written.
    pub date: String,
    /// The error that stopped the run.
    pub error: &'a str,
    /// Each stage of the run (name, state).
    pub stages: Vec<(String, String)>,
    pub poses: Option<PosesArtifact>,
    pub motion: Option<MotionReport>,
    pub tracks: Option<TrackStats>,
    pub projective: Option<ProjectiveArtifact>,
    pub upgrade: Option<UpgradeArtifact>,
    /// The run's options as TOML.
    pub options_toml: String,
}

/// The motion check's reasons as a sentence to append (empty where there are none).
fn motion_reasons(m: &MotionReport) -> String {
    if m.reasons.is_empty() {
        String::new()
    } else {
        format!(" {}", esc(&m.reasons.join(" ")))
    }
}

/// Every k-th element so that at most `max` remain (deterministic).
fn thin<T: Clone>(v: &[T], max: usize) -> Vec<T> {
    let k = v.len().div_ceil(max.max(1)).max(1);
    v.iter().step_by(k).cloned().collect()
}

/// A parameter's standard deviation (0 where the fit has none).
fn std_dev_of(cal: &CalibrationArtifact, k: &str) -> f64 {
    cal.std_dev.get(k).copied().unwrap_or(0.0)
}

/// The full report page.
pub fn full(r: &Report) -> String {
    let mut html = head(r);
    // The verdict first: what the checks found, and how well views left out are predicted.
    html.push_str(&verdict(r.cal));
    html.push_str(&result(r.cal));
    html.push_str(&motion_check(r.motion));
    html.push_str(&reprojection(r));
    html.push_str(&scene(r));
    if let Some(md) = &r.comparison {
        html.push_str("<h2>Comparison</h2>");
        html.push_str(&markdown_to_html(md));
    }
    html.push_str(&left_out(&r.notes));
    html.push_str(&per_image(r));
    html.push_str(OUTPUT_FILES);
    html.push_str(&footer(r));
    html
}

/// The page's head, title and where the images and poses came from.
fn head(r: &Report) -> String {
    format!(
        r#"<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>armcal report</title>
<style>body{{font-family:sans-serif;max-width:1180px;margin:1em auto;color:#222}}table{{border-collapse:collapse;margin:0.5em 0}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}th{{background:#eee}}.plots{{display:flex;flex-wrap:wrap;gap:8px}}h2{{border-bottom:1px solid #ccc}}</style>
</head><body>
<h1>armcal calibration report</h1>
<p>{} images from <code>{}</code>, poses from <code>{}</code>; calibrated by armcal {} on {}.</p>
"#,
        r.poses.frames.len(),
        esc(&r.poses.images_dir.display().to_string()),
        esc(&r.poses.pose_source.display().to_string()),
        crate::runner::VERSION,
        r.calibrated_on,
    )
}

/// The verdict: the warnings, the self-check's prediction of the views left out, and the
/// noise levels the fit weighed with.
fn verdict(cal: &CalibrationArtifact) -> String {
    let mut verdict = format!(
        "<h2 id=\"verdict\">Verdict</h2><p><b>{}</b></p>",
        match cal.warnings.len() {
            0 => "calibrated".to_string(),
            k => format!(
                "calibrated, with {k} warning{}",
                if k == 1 { "" } else { "s" }
            ),
        }
    );
    if !cal.warnings.is_empty() {
        verdict.push_str("<ul>");
        for w in &cal.warnings {
            let _ = write!(verdict, "<li>{}</li>", esc(w));
        }
        verdict.push_str("</ul>");
    }
    let _ = write!(
        verdict,
        "<p>Metric start: {}.</p>",
        esc(cal.upgrade_start.route.describe())
    );
    match &cal.holdout {
        Some(h) => {
            let _ = write!(
                verdict,
                "<p>Self-check: fitted without every {}th image, the {} images left out are predicted from their robot poses {}; the fit reprojects its own images to {:.2} px RMS.</p>",
                h.every, h.test_views, h.prediction_words(), h.fit_rms_px
            );
        }
        None => verdict.push_str("<p>Self-check: none (switched off, or too few images).</p>"),
    }
    if let Some(nl) = &cal.fit.noise {
        let _ = write!(
            verdict,
            "<p>Noise levels the fit weighed with{}: image {:.3} px, robot poses {:.4} deg and {:.3} mm per axis.</p>",
            if nl.rounds > 0 { " (estimated from the fit)" } else { "" },
            nl.image_px, nl.pose_deg, nl.pose_mm
        );
    }
    if let Some(w) = &cal.fit.track_weights {
        let _ = write!(
            verdict,
            "<p>Tracks weighed by how well their observations agree on one point: {}.</p>",
            w.words()
        );
    }
    verdict
}

/// The result as the paper's Table 1 row with standard deviations, the distortion and the
/// hand-eye transform.
fn result(cal: &CalibrationArtifact) -> String {
    let c = &cal.intrinsics;
    let sd = |k: &str| std_dev_of(cal, k);
    let t = cal.hand_eye.hand_from_cam_translation_mm;
    let rv = cal
        .hand_eye
        .hand_from_cam
        .rotation
        .scaled_axis()
        .map(f64::to_degrees);
    let d = &cal.distortion;
    let he_std = cal
        .hand_from_cam_translation_std_mm
        .unwrap_or([sd("t_x"), sd("t_y"), sd("t_z")]);
    format!(
        r#"<h2>Result</h2>
<table id="result"><tr><th>alpha_u</th><th>alpha_v</th><th>alpha_u/alpha_v</th><th>r</th><th>u0</th><th>v0</th><th>RMS (px)</th></tr>
<tr><td>{:.2} &plusmn; {:.2}</td><td>{:.2} &plusmn; {:.2}</td><td>{:.4}</td><td>{:.2} &plusmn; {:.2}</td><td>{:.2} &plusmn; {:.2}</td><td>{:.2} &plusmn; {:.2}</td><td>{:.3}</td></tr></table>
<p>Distortion (OpenCV): k1 {:.5} &plusmn; {:.5}, k2 {:.5} &plusmn; {:.5}, p1 {:.6}, p2 {:.6}, k3 {:.5}.</p>
<p>hand_from_cam: rotation vector ({:.3}, {:.3}, {:.3}) deg (&plusmn; {:.3} deg), translation ({:.2}, {:.2}, {:.2}) mm ({} &plusmn; {:.2}, {:.2}, {:.2} mm).</p>
"#,
        c.alpha_u,
        sd("alpha_u"),
        c.alpha_v,
        sd("alpha_v"),
        c.alpha_u / c.alpha_v,
        c.skew,
        sd("skew"),
        c.u0,
        sd("u0"),
        c.v0,
        sd("v0"),
        cal.fit.rms_px,
        d.k1,
        sd("k1"),
        d.k2,
        sd("k2"),
        d.p1,
        d.p2,
        d.k3,
        rv.x,
        rv.y,
        rv.z,
        cal.hand_eye_rotation_std_deg,
        t[0],
        t[1],
        t[2],
        if cal.hand_from_cam_translation_std_mm.is_some() {
            "hand_from_cam translation"
        } else {
            "cam_from_hand translation"
        },
        he_std[0],
        he_std[1],
        he_std[2],
    ) + &reported_poses(cal)
}

/// The hand-eye transform for the poses as reported, and which of the two to place the camera
/// with from the robot's reported poses.
fn reported_poses(cal: &CalibrationArtifact) -> String {
    let Some(p) = &cal.hand_eye_reported_poses else {
        return String::new();
    };
    let advice = cal
        .holdout
        .as_ref()
        .and_then(|h| h.reported_poses_words())
        .map_or(String::new(), |w| format!(" The self-check: {w}."));
    format!(
        "<p>{}.{advice}</p>\n<p><b>Exported</b> (hand_from_cam.txt, the URDF joint, the ROS transform, the COLMAP poses): {}.</p>\n",
        p.describe(),
        esc(cal.recommended_words())
    )
}

/// The motion check's figures (section 4.1).
fn motion_check(motion: &MotionReport) -> String {
    format!(
        r#"<h2>Motion check (section 4.1)</h2>
<p>Verdict: <b>{:?}</b> over {} motions ({} rotating); largest angle between rotation axes {:.2} deg; largest |t.n|/|t| {:.3}; singular values of the stacked axes {:.3} {:.3} {:.3}.{}</p>
"#,
        motion.verdict,
        motion.motions.len(),
        motion.rotating_motions,
        motion.max_axis_angle_deg,
        motion.max_axial_ratio,
        motion.axis_singular_values[0],
        motion.axis_singular_values[1],
        motion.axis_singular_values[2],
        motion_reasons(motion)
    )
}

/// The reprojection plots: the residual histogram, the RMS per view, the residual vectors
/// over the image and the track lengths.
fn reprojection(r: &Report) -> String {
    let cal = r.cal;
    let stats = r.stats;
    let residuals: Vec<f64> = r
        .obs
        .iter()
        .map(|o| o.residual[0].hypot(o.residual[1]))
        .collect();
    let arrows: Vec<([f64; 2], [f64; 2])> = r.obs.iter().map(|o| (o.x, o.residual)).collect();
    let mut html = String::from("<h2>Reprojection</h2><div class=\"plots\">");
    html.push_str(&histogram(
        "Reprojection residuals",
        "residual (px)",
        &residuals,
        40,
        Some(r.limit.min(2.0)),
    ));
    let names: Vec<String> = r.poses.frames.iter().map(|f| f.image.clone()).collect();
    html.push_str(&bars(
        "RMS per view",
        "RMS (px)",
        &names,
        &cal.fit.rms_per_view_px,
    ));
    html.push_str(&quiver(
        &format!("Residual vectors (x{ARROW_SCALE})"),
        cal.image_width as f64,
        cal.image_height as f64,
        &thin(&arrows, MAX_ARROWS),
        ARROW_SCALE,
    ));
    let lengths: Vec<f64> = stats
        .length_histogram
        .iter()
        .enumerate()
        .flat_map(|(len, &count)| std::iter::repeat_n(len as f64, count))
        .collect();
    html.push_str(&histogram(
        "Track lengths",
        "images per track",
        &lengths,
        stats.length_histogram.len().max(2),
        Some(stats.length_histogram.len() as f64),
    ));
    html.push_str("</div>");
    html
}

/// The cameras and the scene in the base frame, from above and from the side.
fn scene(r: &Report) -> String {
    let mut html =
        String::from("<h2>Cameras and scene (robot base frame, mm)</h2><div class=\"plots\">");
    let base_from_cam: Vec<Rigid> = r.cam_from_base.iter().map(|c| c.inverse()).collect();
    let pts = thin(r.points, MAX_MAP_POINTS);
    let top: Vec<[f64; 2]> = pts.iter().map(|p| [p.x, p.y]).collect();
    let side: Vec<[f64; 2]> = pts.iter().map(|p| [p.x, p.z]).collect();
    let cams_top = camera_marks(&base_from_cam, 1);
    let cams_side = camera_marks(&base_from_cam, 2);
    html.push_str(&map("From above", "x (mm)", "y (mm)", &top, &cams_top));
    html.push_str(&map("From the side", "x (mm)", "z (mm)", &side, &cams_side));
    html.push_str("</div>");
    html
}

/// The cameras on a map of x against coordinate `k` (1: y, 2: z): each one's position and
/// optical axis.
fn camera_marks(base_from_cam: &[Rigid], k: usize) -> Vec<([f64; 2], [f64; 2])> {
    base_from_cam
        .iter()
        .map(|b| {
            let (o, a) = (b.translation.vector, b.rotation * nalgebra::Vector3::z());
            ([o.x, o[k]], [a.x, a[k]])
        })
        .collect()
}

/// The images not used everywhere, with where and why (nothing when every image was).
fn left_out(notes: &[(String, String)]) -> String {
    let mut html = String::new();
    let left_out: Vec<&(String, String)> = notes.iter().filter(|(_, n)| !n.is_empty()).collect();
    if !left_out.is_empty() {
        html.push_str("<h2>Images not used everywhere</h2><ul id=\"left-out\">");
        for (image, note) in &left_out {
            let _ = write!(html, "<li><code>{}</code>: {}</li>", esc(image), esc(note));
        }
        html.push_str("</ul>");
    }
    html
}

/// Per image, by name: what the fit made of it.
fn per_image(r: &Report) -> String {
    let cal = r.cal;
    let mut per_image = vec![0usize; r.poses.frames.len()];
    for o in r.obs {
        if let Some(c) = per_image.get_mut(o.image) {
            *c += 1;
        }
    }
    let every = cal.holdout.as_ref().map(|h| h.every).unwrap_or(0);
    let mut html = String::from("<h2>Per image</h2><table id=\"images\"><tr><th>image</th><th>observations</th><th>RMS (px)</th><th>robot pose correction (deg)</th><th>(mm)</th><th>left out by the self-check</th><th>note</th></tr>");
    for (v, f) in r.poses.frames.iter().enumerate() {
        let rms = cal
            .fit
            .rms_per_view_px
            .get(v)
            .copied()
            .flatten()
            .map(|rms| format!("{rms:.3}"))
            .unwrap_or_else(|| "-".into());
        let corr = cal.fit.pose_corrections_deg_mm.get(v);
        let _ =
            write!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{rms}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            esc(&f.image),
            per_image[v],
            corr.map(|c| format!("{:.4}", c[0])).unwrap_or_else(|| "-".into()),
            corr.map(|c| format!("{:.3}", c[1])).unwrap_or_else(|| "-".into()),
            if crate::classical::is_held_out(v, every) { "yes" } else { "" },
            esc(r.notes.get(v).map(|n| n.1.as_str()).unwrap_or(""))
        );
    }
    html.push_str("</table>");
    html
}

/// The options of the run, the stage timings and the counts behind the plots.
fn footer(r: &Report) -> String {
    let mut html = String::new();
    let _ = write!(
        html,
        "<h2>Options of this run</h2><pre id=\"options\">{}</pre>",
        esc(&r.options_toml)
    );
    html.push_str(
        "<h2>Stage timings</h2><table id=\"timings\"><tr><th>stage</th><th>wall time (s)</th></tr>",
    );
    let mut total = 0.0;
    for (s, wall_time_s) in &r.timings {
        total += wall_time_s;
        let _ = write!(html, "<tr><td>{s}</td><td>{wall_time_s:.2}</td></tr>");
    }
    let _ = write!(
        html,
        "<tr><th>total</th><th>{total:.2}</th></tr></table>\n<p>{} residuals within {} px, {} points, {} tracks.</p>\n</body></html>\n",
        r.obs.len(),
        r.limit,
        r.points.len(),
        r.stats.tracks
    );
    html
}

/// The page of a refused run: the verdict (refused, with the error, which says what to
/// change), every stage's state, what the stages that did run found, and the options.
pub fn partial(p: &Partial) -> String {
    let mut html = String::from(
        r#"<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>armcal report (refused)</title>
<style>body{font-family:sans-serif;max-width:1180px;margin:1em auto;color:#222}table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:left}th{background:#eee}h2{border-bottom:1px solid #ccc}.refused{color:#a01818}</style>
</head><body>
<h1>armcal calibration report</h1>
"#,
    );
    let _ = write!(
        html,
        "<p>Images from <code>{}</code>, poses from <code>{}</code>; armcal {}, {}.</p>\n<h2 id=\"verdict\">Verdict</h2><p class=\"refused\"><b>refused</b>: {}</p>\n<p>This page shows what the run reached; no calibration was written. Change what the message says and run <code>armcal run</code> again: the stages that are done are kept.</p>\n",
        esc(&p.images_dir.display().to_string()),
        esc(&p.poses_path.display().to_string()),
        crate::runner::VERSION,
        p.date,
        esc(p.error)
    );
    html.push_str("<h2>Stages</h2><table id=\"stages\"><tr><th>stage</th><th>state</th></tr>");
    for (name, label) in &p.stages {
        let _ = write!(html, "<tr><td>{name}</td><td>{}</td></tr>", esc(label));
    }
    html.push_str("</table><h2>What the stages found</h2><ul id=\"found\">");
    html.push_str(&found(p));
    html.push_str("</ul>");
    let _ = write!(
        html,
        "<h2>Options of this run</h2><pre id=\"options\">{}</pre>\n</body></html>\n",
        esc(&p.options_toml)
    );
    html
}

/// What the stages that did run found, one list item per finding.
fn found(p: &Partial) -> String {
    let mut html = String::new();
    if let Some(poses) = &p.poses {
        let _ = write!(
            html,
            "<li>{} images paired with their poses (read as {:?}).</li>",
            poses.frames.len(),
            poses.format
        );
    }
    if let Some(m) = &p.motion {
        let _ = write!(
            html,
            "<li>Motion check: {:?} over {} motions ({} rotating), largest angle between rotation axes {:.2} deg.{}</li>",
            m.verdict,
            m.motions.len(),
            m.rotating_motions,
            m.max_axis_angle_deg,
            motion_reasons(m)
        );
    }
    if let Some(t) = &p.tracks {
        let _ = write!(
            html,
            "<li>{} tracks ({} of 3 images or more), {} observations.{}</li>",
            t.tracks,
            t.tracks_3_or_longer,
            t.observations,
            if t.weak_images.is_empty() {
                String::new()
            } else {
                format!(" Weakly tracked: {}.", esc(&t.weak_images.join(", ")))
            }
        );
    }
    if let Some(pr) = &p.projective {
        html.push_str(&found_projective(pr));
    }
    if let Some(u) = &p.upgrade {
        let _ = write!(
            html,
            "<li>Upgrade: eq. 6 RMS {:.5} over {} views; alpha_u {:.1}, alpha_v {:.1}, (u0, v0) ({:.1}, {:.1}).</li>",
            u.equation_rms, u.views, u.intrinsics.alpha_u, u.intrinsics.alpha_v, u.intrinsics.u0, u.intrinsics.v0
        );
        for w in &u.warnings {
            let _ = write!(html, "<li>Upgrade warning: {}</li>", esc(w));
        }
    }
    html
}

/// The projective registration and the images it left out, as list items.
fn found_projective(p: &ProjectiveArtifact) -> String {
    let mut html = String::new();
    let registered = p.registered.iter().filter(|r| **r).count();
    let _ = write!(
        html,
        "<li>Projective reconstruction: {registered} of {} images registered, {} points, RMS {:.3} px.</li>",
        p.images.len(),
        p.points,
        p.rms_px
    );
    for u in &p.unregistered {
        let _ = write!(
            html,
            "<li><code>{}</code> not registered: {}</li>",
            esc(&u.image),
            esc(&u.reason)
        );
    }
    html
}

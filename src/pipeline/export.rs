//! Stage `export`: the calibration in the forms other tools read, in `WORK/export/`:
//! - `colmap/cameras.txt`, `images.txt`, `points3D.txt`: the metric reconstruction as a COLMAP
//!   text model (opens in COLMAP's GUI: File > Import model). One OPENCV camera (fx, fy, cx,
//!   cy, k1, k2, p1, p2; COLMAP has no skew, so r is dropped, and its pixel centres sit at +0.5,
//!   so cx, cy and the 2-D points are shifted by half a pixel); each image's pose is
//!   cam_from_base = cam_from_hand hand_i_from_base (the robot pose as reported); the world
//!   frame is the robot base, in mm.
//! - `points.ply`: the metric points with the grey level of the images at their observations
//!   (as RGB), in the base frame, mm.
//! - `hand_from_cam.txt`: the hand-eye transform as a 4x4 matrix (mm), the one calibration.json
//!   recommends for the reported poses (`recommended_hand_eye`), as are the COLMAP poses;
//!   `hand_eye.urdf.xml`: a fixed URDF joint from the flange to the camera's optical frame
//!   (metres, rpy = URDF's fixed-axis roll, pitch, yaw); `static_transform_publisher.txt`: the
//!   arguments of ROS's static transform publisher (metres, quaternion x y z w), ROS 2 and
//!   ROS 1 forms.
//!
//! Only observations that the metric fit kept (within `calibrate.max_reprojection_px` through
//! its own cameras, the corrected poses) are exported, each point triangulated from them
//! through the exported cameras (the reported poses and the exported hand-eye), and kept where
//! it reprojects within the same limit through them: the model's points and poses agree.

use nalgebra::Point3;
use rayon::prelude::*;
use serde::Serialize;

use crate::geometry::Rigid;
use crate::options::Config;
use crate::runner::{Stage, StageContext};
use crate::Error;

use super::calibrate::{load_fitted, CalibrationArtifact, FittedObs};
use super::poses::PosesArtifact;
use super::tracks::load_tracks;

/// Frame names written into the URDF and ROS snippets (rename to your robot's).
const PARENT_FRAME: &str = "tool0";
const CHILD_FRAME: &str = "camera_optical_frame";

pub struct ExportStage;

fn grey_at(img: &image::GrayImage, x: [f64; 2]) -> Option<u8> {
    let (u, v) = (x[0].round(), x[1].round());
    if u < 0.0 || v < 0.0 || u >= img.width() as f64 || v >= img.height() as f64 {
        return None;
    }
    Some(img.get_pixel(u as u32, v as u32)[0])
}

fn matrix_text(t: &Rigid) -> String {
    let m = t.to_homogeneous();
    (0..4)
        .map(|r| {
            (0..4)
                .map(|c| format!("{:.12}", m[(r, c)]))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect::<Vec<_>>()
        .join("\n")
        + "\n"
}

/// URDF `<origin>` of a transform: xyz in metres, rpy with R = Rz(yaw) Ry(pitch) Rx(roll).
pub fn urdf_origin(t: &Rigid) -> ([f64; 3], [f64; 3]) {
    let v = t.translation.vector / 1000.0;
    let (r, p, y) = t.rotation.euler_angles();
    ([v.x, v.y, v.z], [r, p, y])
}

/// The points exported and what is known of each from the observations the fit kept.
struct ExportedPoints<'a> {
    /// The kept observations, image by image.
    by_image: Vec<Vec<&'a FittedObs>>,
    /// Per point: the sum of squared residuals (px^2) and the observation count.
    err_sum: Vec<(f64, usize)>,
    /// Per point: the sum of grey levels at its observations and their count.
    grey: Vec<(u64, u64)>,
    /// The points seen at least twice, in point order.
    kept: Vec<usize>,
    /// Per point: its COLMAP id (0 where not kept).
    id: Vec<usize>,
}

impl<'a> ExportedPoints<'a> {
    /// The per-point sums of `n` points over the observations `obs`, with the images' grey
    /// levels read from `poses.images_dir`.
    fn new(poses: &PosesArtifact, n: usize, obs: &'a [FittedObs]) -> ExportedPoints<'a> {
        let mut err_sum = vec![(0.0, 0usize); n];
        for o in obs {
            err_sum[o.point].0 += o.residual[0].powi(2) + o.residual[1].powi(2);
            err_sum[o.point].1 += 1;
        }
        // Grey levels at the observations, image by image in parallel (one decoded image per
        // thread at a time; integer sums, so the order does not matter), decoded as the
        // features were.
        let mut grey = vec![(0u64, 0u64); n];
        let mut by_image: Vec<Vec<&FittedObs>> = vec![Vec::new(); poses.frames.len()];
        for o in obs {
            by_image[o.image].push(o);
        }
        let levels: Vec<Vec<(usize, u8)>> = by_image
            .par_iter()
            .enumerate()
            .map(|(i, list)| {
                if list.is_empty() {
                    return Vec::new();
                }
                let name = &poses.frames[i].image;
                let Some(img) = std::fs::read(poses.images_dir.join(name))
                    .ok()
                    .and_then(|bytes| crate::features::decode_gray(name, &bytes).ok())
                    .and_then(|m| {
                        use opencv::prelude::*;
                        let (w, h) = (m.cols() as u32, m.rows() as u32);
                        image::GrayImage::from_raw(w, h, m.data_bytes().ok()?.to_vec())
                    })
                else {
                    return Vec::new();
                };
                list.iter()
                    .filter_map(|o| grey_at(&img, o.x).map(|g| (o.point, g)))
                    .collect()
            })
            .collect();
        for (point, g) in levels.into_iter().flatten() {
            grey[point].0 += g as u64;
            grey[point].1 += 1;
        }
        let kept: Vec<usize> = (0..n).filter(|&k| err_sum[k].1 >= 2).collect();
        let mut id = vec![0usize; n];
        for (j, &k) in kept.iter().enumerate() {
            id[k] = j + 1; // COLMAP ids start at 1
        }
        ExportedPoints {
            by_image,
            err_sum,
            grey,
            kept,
            id,
        }
    }

    /// Point `k`'s mean grey level (mid-grey where no image showed it).
    fn grey_level(&self, k: usize) -> u8 {
        let (s, c) = self.grey[k];
        s.checked_div(c).map_or(128, |m| m as u8)
    }
}

/// COLMAP's `cameras.txt`: the one OPENCV camera.
fn colmap_cameras(cal: &CalibrationArtifact) -> String {
    let c = &cal.intrinsics;
    let d = &cal.distortion;
    format!(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: 1\n1 OPENCV {} {} {:.10} {:.10} {:.10} {:.10} {:.10} {:.10} {:.10} {:.10}\n",
        cal.image_width, cal.image_height, c.alpha_u, c.alpha_v, c.u0 + 0.5, c.v0 + 0.5, d.k1, d.k2, d.p1, d.p2
    )
}

/// COLMAP's `images.txt`, each point's track as (image id, index of the 2-D point), and the
/// number of images written (those that see a kept point).
fn colmap_images(
    poses: &PosesArtifact,
    cam_from_base: &[Rigid],
    scene: &ExportedPoints,
) -> (String, Vec<Vec<(usize, usize)>>, usize) {
    let id = &scene.id;
    let mut images = String::from("# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n");
    let mut track_of: Vec<Vec<(usize, usize)>> = vec![Vec::new(); id.len()];
    let mut registered = 0;
    for (i, f) in poses.frames.iter().enumerate() {
        let list: Vec<&&FittedObs> = scene.by_image[i]
            .iter()
            .filter(|o| id[o.point] > 0)
            .collect();
        if list.is_empty() {
            continue;
        }
        registered += 1;
        let pose = &cam_from_base[i];
        let q = pose.rotation;
        let t = pose.translation.vector;
        images.push_str(&format!(
            "{} {:.12} {:.12} {:.12} {:.12} {:.6} {:.6} {:.6} 1 {}\n",
            i + 1,
            q.w,
            q.i,
            q.j,
            q.k,
            t.x,
            t.y,
            t.z,
            f.image
        ));
        let line: Vec<String> = list
            .iter()
            .enumerate()
            .map(|(idx, o)| {
                track_of[o.point].push((i + 1, idx));
                format!("{:.4} {:.4} {}", o.x[0] + 0.5, o.x[1] + 0.5, id[o.point])
            })
            .collect();
        images.push_str(&line.join(" "));
        images.push('\n');
    }
    (images, track_of, registered)
}

/// COLMAP's `points3D.txt`: the kept points with their grey level, RMS and track.
fn colmap_points(
    points: &[Point3<f64>],
    scene: &ExportedPoints,
    track_of: &[Vec<(usize, usize)>],
) -> String {
    let mut points3d = format!("# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n# Number of points: {}\n", scene.kept.len());
    for &k in &scene.kept {
        let p = points[k];
        let v = scene.grey_level(k);
        let rms = (scene.err_sum[k].0 / scene.err_sum[k].1 as f64).sqrt();
        let tr: Vec<String> = track_of[k]
            .iter()
            .map(|(im, idx)| format!("{im} {idx}"))
            .collect();
        points3d.push_str(&format!(
            "{} {:.6} {:.6} {:.6} {v} {v} {v} {:.6} {}\n",
            scene.id[k],
            p.x,
            p.y,
            p.z,
            rms,
            tr.join(" ")
        ));
    }
    points3d
}

/// `points.ply`: the kept points with their grey level as RGB.
fn ply_text(points: &[Point3<f64>], scene: &ExportedPoints) -> String {
    let mut ply = format!("ply\nformat ascii 1.0\ncomment armcal metric scene, robot-base frame, mm; colour = grey level at the observations\nelement vertex {}\nproperty double x\nproperty double y\nproperty double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n", scene.kept.len());
    for &k in &scene.kept {
        let p = points[k];
        let v = scene.grey_level(k);
        ply.push_str(&format!("{:.4} {:.4} {:.4} {v} {v} {v}\n", p.x, p.y, p.z));
    }
    ply
}

/// A fixed URDF joint from the flange to the camera's optical frame.
fn urdf_text(hand_from_cam: &Rigid) -> String {
    let (xyz, rpy) = urdf_origin(hand_from_cam);
    format!(
        "<!-- armcal hand-eye calibration: the camera's optical frame (x right, y down, z forward) on the flange -->\n<joint name=\"{PARENT_FRAME}_to_{CHILD_FRAME}\" type=\"fixed\">\n  <parent link=\"{PARENT_FRAME}\"/>\n  <child link=\"{CHILD_FRAME}\"/>\n  <origin xyz=\"{:.9} {:.9} {:.9}\" rpy=\"{:.12} {:.12} {:.12}\"/>\n</joint>\n",
        xyz[0], xyz[1], xyz[2], rpy[0], rpy[1], rpy[2]
    )
}

/// The arguments of ROS's static transform publisher, ROS 2 and ROS 1 forms.
fn static_transform_text(hand_from_cam: &Rigid) -> String {
    let (xyz, _) = urdf_origin(hand_from_cam);
    let q = hand_from_cam.rotation;
    let args = format!(
        "{:.9} {:.9} {:.9} {:.12} {:.12} {:.12} {:.12}",
        xyz[0], xyz[1], xyz[2], q.i, q.j, q.k, q.w
    );
    format!(
        "# ROS 2: ros2 run tf2_ros static_transform_publisher --x {:.9} --y {:.9} --z {:.9} --qx {:.12} --qy {:.12} --qz {:.12} --qw {:.12} --frame-id {PARENT_FRAME} --child-frame-id {CHILD_FRAME}\n# ROS 1: rosrun tf2_ros static_transform_publisher {args} {PARENT_FRAME} {CHILD_FRAME}\n{args}\n",
        xyz[0], xyz[1], xyz[2], q.i, q.j, q.k, q.w
    )
}

/// What the export stage reads of the configuration: the reprojection limit above which an
/// observation is not exported.
#[derive(Debug, Clone, Serialize)]
pub struct ExportStageOptions {
    #[serde(rename = "calibrate.max_reprojection_px")]
    pub max_reprojection_px: f64,
}

impl Stage for ExportStage {
    type Config = Config;
    type Options = ExportStageOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "export"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "COLMAP text model, coloured PLY, hand-eye as a matrix, URDF joint and ROS static transform arguments"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["poses", "tracks", "calibrate"]
    }
    fn options(&self, config: &Config) -> ExportStageOptions {
        ExportStageOptions {
            max_reprojection_px: config.calibrate.max_reprojection_px,
        }
    }
    fn run(&self, ctx: &mut StageContext<ExportStageOptions>) -> Result<serde_json::Value, Error> {
        let poses: PosesArtifact = ctx.ws.read(&super::poses::POSES)?;
        let fitted = load_fitted(ctx.ws)?;
        let cal = &fitted.calibration;
        let tracks = load_tracks(ctx.ws)?;
        // The hand-eye transform to place the camera with from the reported poses: the
        // COLMAP poses and the robot files carry it, and the points are triangulated for it.
        let hand_eye = cal.recommended();
        let cam_from_base = super::calibrate::cam_from_base(&hand_eye.cam_from_hand, &poses);
        let fit_cam_from_base: Vec<Rigid> = poses
            .frames
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let correction = cal.pose_corrections.get(i).copied().unwrap_or([0.0; 6]);
                cal.hand_eye.cam_from_hand
                    * crate::calibrate::corrected_pose(&f.base_from_hand.inverse(), &correction)
            })
            .collect();
        let (points, obs) = fitted.for_cameras(
            &tracks,
            (&fit_cam_from_base, &cam_from_base),
            ctx.options.max_reprojection_px,
        );
        let points = &points;
        let scene = ExportedPoints::new(&poses, points.len(), &obs);
        let cameras = colmap_cameras(cal);
        let (images, track_of, registered) = colmap_images(&poses, &cam_from_base, &scene);
        let points3d = colmap_points(points, &scene, &track_of);
        let ply = ply_text(points, &scene);
        // COLMAP's text reader splits images.txt on white space: a name with a space would be
        // read as another field, so the model is not written (the warning says why).
        let colmap = spaced_names(&poses).is_empty();
        if colmap {
            ctx.write("colmap/cameras.txt", cameras.as_bytes())?;
            ctx.write("colmap/images.txt", images.as_bytes())?;
            ctx.write("colmap/points3D.txt", points3d.as_bytes())?;
        }
        ctx.write("points.ply", ply.as_bytes())?;
        // The hand-eye transform for robot software.
        let h = hand_eye.hand_from_cam;
        ctx.write("hand_from_cam.txt", matrix_text(&h).as_bytes())?;
        ctx.write("hand_eye.urdf.xml", urdf_text(&h).as_bytes())?;
        ctx.write(
            "static_transform_publisher.txt",
            static_transform_text(&h).as_bytes(),
        )?;
        Ok(serde_json::json!({
            "colmap_images": if colmap { registered } else { 0 },
            "colmap_points": if colmap { scene.kept.len() } else { 0 },
            "observations": obs.len(),
        }))
    }
    fn verify(&self, ws: &crate::runner::Workspace) -> Result<Vec<String>, Error> {
        let poses: PosesArtifact = ws.read(&super::poses::POSES)?;
        let spaced = spaced_names(&poses);
        Ok(if spaced.is_empty() {
            Vec::new()
        } else {
            vec![format!(
                "warning: the COLMAP model is not written: COLMAP's text reader splits on white space, and {} image names hold some ({}); rename the images to export it",
                spaced.len(),
                spaced.join(", ")
            )]
        })
    }
}

/// Image names COLMAP's text format cannot hold (white space inside).
fn spaced_names(poses: &PosesArtifact) -> Vec<String> {
    poses
        .frames
        .iter()
        .filter(|f| f.image.chars().any(char::is_whitespace))
        .map(|f| format!("`{}`", f.image))
        .collect()
}

//! The classical baselines armcal is judged against, as the paper judges its self-calibration
//! (Table 1): chessboard calibration of the intrinsics (OpenCV's calibrateCamera, Zhang 2000),
//! hand-eye calibration from the board poses and the robot poses (AX = XB; OpenCV's
//! calibrateHandEye by Tsai, Park, Horaud, Andreff and Daniilidis, and the robot-world
//! AX = ZB form, calibrateRobotWorldHandEye by Shah and Li), and the joint refinement the best
//! classical tools end with (`joint`).
//!
//! Conventions (docs/conventions.md): `cam_from_target` is the board pose OpenCV's calibrateCamera
//! returns (its rvec, tvec: "target2cam"), `base_from_hand` the robot's reported pose
//! ("gripper2base"), and calibrateHandEye's output "cam2gripper" is `hand_from_cam`.
//! The board's inner corner (c, r) is at (c s, r s, 0) in the target frame, row-major with
//! the column index fastest, as OpenCV orders findChessboardCorners' output.

pub mod baseline;
pub mod bowed;
pub mod corners;
pub mod joint;
pub mod pnp;

use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::rigid::rigid;
use crate::geometry::rotation::nearest_rotation;
use crate::geometry::{Distortion, Intrinsics, Rigid};

/// Iteration cap and tolerance of calibrateCamera's Levenberg-Marquardt (OpenCV's default of
/// 30 iterations stops short of the minimum on 88 views).
const CALIBRATE_MAX_ITERATIONS: i32 = 200;
const CALIBRATE_EPSILON: f64 = 1e-12;

#[derive(Debug, thiserror::Error)]
pub enum ClassicalError {
    #[error("invalid board `{0}`: expected COLSxROWS inner corners, e.g. 8x6, both at least 2")]
    BadBoard(String),
    #[error("no chessboard given: pass --board COLSxROWS (inner corners, e.g. 8x6) and --square MM (or set classical.board and classical.square_mm in the config)")]
    NoBoard,
    #[error("invalid square size {0} mm: must be a positive number")]
    BadSquare(f64),
    #[error("OpenCV failed in {context}: {message}")]
    OpenCv { context: String, message: String },
    #[error("the chessboard was found usable in {found} images; {needed} are needed for {what}")]
    TooFewViews {
        found: usize,
        needed: usize,
        what: String,
    },
}

fn cv(context: &str) -> impl Fn(opencv::Error) -> ClassicalError + '_ {
    move |e| ClassicalError::OpenCv {
        context: context.to_string(),
        message: e.message,
    }
}

/// A chessboard: inner corners per row (`cols`) and per column (`rows`), square size in mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Board {
    pub cols: u32,
    pub rows: u32,
    pub square_mm: f64,
}

impl Board {
    /// The board the options `classical.board` and `classical.square_mm` give, or the error
    /// that says how to give it where one is missing.
    pub fn from_options(
        spec: Option<&str>,
        square_mm: Option<f64>,
    ) -> Result<Board, ClassicalError> {
        match (spec, square_mm) {
            (Some(b), Some(s)) => Board::parse(b, s),
            _ => Err(ClassicalError::NoBoard),
        }
    }

    /// Parses `COLSxROWS` (inner corners) and checks the square size.
    pub fn parse(spec: &str, square_mm: f64) -> Result<Board, ClassicalError> {
        let bad = || ClassicalError::BadBoard(spec.to_string());
        let (c, r) = spec.trim().split_once(['x', 'X']).ok_or_else(bad)?;
        let cols: u32 = c.trim().parse().map_err(|_| bad())?;
        let rows: u32 = r.trim().parse().map_err(|_| bad())?;
        if cols < 2 || rows < 2 {
            return Err(bad());
        }
        if !(square_mm > 0.0 && square_mm.is_finite()) {
            return Err(ClassicalError::BadSquare(square_mm));
        }
        Ok(Board {
            cols,
            rows,
            square_mm,
        })
    }

    pub fn corners(&self) -> usize {
        (self.cols * self.rows) as usize
    }

    /// The inner corners in the target frame, mm, in OpenCV's order.
    pub fn object_points(&self) -> Vec<Point3<f64>> {
        let mut v = Vec::with_capacity(self.corners());
        for r in 0..self.rows {
            for c in 0..self.cols {
                v.push(Point3::new(
                    c as f64 * self.square_mm,
                    r as f64 * self.square_mm,
                    0.0,
                ));
            }
        }
        v
    }

    /// The board's symmetry under a half turn: reversing the corner order maps corner (c, r)
    /// to (cols-1-c, rows-1-r), the rigid motion `target_from_flipped` (a rotation of 180 deg
    /// about the board's normal through its centre). A detector may return either order.
    pub fn half_turn(&self) -> Rigid {
        let w = (self.cols - 1) as f64 * self.square_mm;
        let h = (self.rows - 1) as f64 * self.square_mm;
        rigid(
            Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
            Vector3::new(w, h, 0.0),
        )
    }
}

/// Which OpenCV distortion terms are estimated (k1, k2 always).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct DistortionModel {
    pub tangential: bool,
    pub k3: bool,
}

/// One calibrateCamera result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IntrinsicCalibration {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    /// OpenCV's standard deviations of the intrinsics (skew 0: not estimated).
    #[serde(default)]
    pub intrinsics_std: Option<Intrinsics>,
    /// OpenCV's returned RMS reprojection error, px.
    pub rms_px: f64,
    /// The image indices used.
    pub views: Vec<usize>,
    /// Per used view, the board pose.
    #[serde(with = "crate::geometry::rigid::serde_rigid_vec")]
    pub cam_from_target: Vec<Rigid>,
}

fn mat3(m: &Mat) -> Result<Matrix3<f64>, ClassicalError> {
    let mut r = Matrix3::zeros();
    for i in 0..3 {
        for j in 0..3 {
            r[(i, j)] = *m
                .at_2d::<f64>(i as i32, j as i32)
                .map_err(cv("reading a matrix"))?;
        }
    }
    Ok(r)
}

fn vec3(m: &Mat) -> Result<Vector3<f64>, ClassicalError> {
    let n = m.total();
    if n < 3 {
        return Err(ClassicalError::OpenCv {
            context: "reading a vector".into(),
            message: format!("expected 3 elements, got {n}"),
        });
    }
    let mut v = Vector3::zeros();
    for (i, x) in v.iter_mut().enumerate() {
        *x = *m.at::<f64>(i as i32).map_err(cv("reading a vector"))?;
    }
    Ok(v)
}

fn rotation_mat(r: &Rotation3<f64>) -> Result<Mat, ClassicalError> {
    let m = r.matrix();
    let rows: Vec<[f64; 3]> = (0..3).map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)]]).collect();
    Mat::from_slice_2d(&rows).map_err(cv("building a rotation"))
}

fn translation_mat(t: &Vector3<f64>) -> Result<Mat, ClassicalError> {
    Mat::from_slice_2d(&[[t.x], [t.y], [t.z]]).map_err(cv("building a translation"))
}

/// calibrateCamera RMS above which the views are checked one by one, px: clean detections
/// give about 0.1 px (0.108 on tabb1, 0.08 on the rendered sample), a wrong one (corners out
/// of their grid on a partly hidden board) several times that.
pub const SUSPECT_RMS_PX: f64 = 0.3;
/// A view is dropped when leaving it out multiplies the RMS by less than this.
pub const LEAVE_ONE_OUT_GAIN: f64 = 0.7;

/// A view [`drop_inconsistent_views`] removed: its image index and calibrateCamera's RMS with
/// and without it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InconsistentView {
    pub image: usize,
    pub rms_with_px: f64,
    pub rms_without_px: f64,
}

/// Leave-one-out on the board views `(image, corners)`: while calibrateCamera's RMS is above
/// [`SUSPECT_RMS_PX`] and more than `min_views` remain, the view whose removal lowers the RMS
/// most is removed if that divides the RMS by more than 1 / [`LEAVE_ONE_OUT_GAIN`]. Returns
/// the calibration of the views kept and the views removed, in order.
pub fn drop_inconsistent_views(
    board: &Board,
    size: (u32, u32),
    views: &mut Vec<(usize, Vec<[f64; 2]>)>,
    model: DistortionModel,
    min_views: usize,
) -> Result<(IntrinsicCalibration, Vec<InconsistentView>), ClassicalError> {
    let mut removed = Vec::new();
    loop {
        let v: Vec<(usize, &[[f64; 2]])> = views.iter().map(|(i, c)| (*i, c.as_slice())).collect();
        let all = calibrate_camera(board, size, &v, model)?;
        if all.rms_px <= SUSPECT_RMS_PX || views.len() <= min_views {
            return Ok((all, removed));
        }
        let mut best: Option<(usize, f64)> = None;
        for k in 0..v.len() {
            let rest: Vec<(usize, &[[f64; 2]])> = v
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != k)
                .map(|(_, x)| *x)
                .collect();
            if let Ok(c) = calibrate_camera(board, size, &rest, model) {
                if best.is_none_or(|b| c.rms_px < b.1) {
                    best = Some((k, c.rms_px));
                }
            }
        }
        match best {
            Some((k, rms)) if rms < LEAVE_ONE_OUT_GAIN * all.rms_px => {
                let (image, _) = views.remove(k);
                removed.push(InconsistentView {
                    image,
                    rms_with_px: all.rms_px,
                    rms_without_px: rms,
                });
            }
            _ => return Ok((all, removed)),
        }
    }
}

/// cv::calibrateCamera on the given views (image index, corners in the board's order): the
/// intrinsics (skew 0, as OpenCV's model has none), the distortion and every board pose.
pub fn calibrate_camera(
    board: &Board,
    size: (u32, u32),
    views: &[(usize, &[[f64; 2]])],
    model: DistortionModel,
) -> Result<IntrinsicCalibration, ClassicalError> {
    calibrate(board, size, views, model, false).map(|(c, _)| c)
}

/// calibrateCameraRO (Strobl & Hirzinger 2011): calibrateCamera with the board's points
/// released, for a target that is not the exact plane its specification says (a printed sheet
/// on a clipboard). The first corner, the last of the first row and the last are held, which
/// fixes the gauge; OpenCV's LU solver (its QR default is ~7x slower here, same result).
pub fn calibrate_camera_released(
    board: &Board,
    size: (u32, u32),
    views: &[(usize, &[[f64; 2]])],
    model: DistortionModel,
) -> Result<ReleasedCalibration, ClassicalError> {
    let (calibration, board) = calibrate(board, size, views, model, true)?;
    let board = board.ok_or_else(|| ClassicalError::OpenCv {
        context: "calibrateCameraRO".into(),
        message: "no refined board points returned".into(),
    })?;
    Ok(ReleasedCalibration { calibration, board })
}

/// calibrateCameraRO's result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ReleasedCalibration {
    pub calibration: IntrinsicCalibration,
    pub board: ReleasedBoard,
}

/// The board as calibrateCameraRO refined it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReleasedBoard {
    /// Refined corner positions in the board frame, mm, in corner order.
    pub points_mm: Vec<[f64; 3]>,
    /// Out of the board's plane: the lowest and highest corner, mm.
    pub out_of_plane_mm: [f64; 2],
    /// The largest in-plane displacement from the specified grid, mm.
    pub in_plane_max_mm: f64,
}

/// calibrateCamera, or calibrateCameraRO with `release`, on the given views: the calibration
/// and, when released, the board as refined.
fn calibrate(
    board: &Board,
    size: (u32, u32),
    views: &[(usize, &[[f64; 2]])],
    model: DistortionModel,
    release: bool,
) -> Result<(IntrinsicCalibration, Option<ReleasedBoard>), ClassicalError> {
    crate::util::opencv::serial();
    if views.len() < 3 {
        return Err(ClassicalError::TooFewViews {
            found: views.len(),
            needed: 3,
            what: "calibrateCamera".into(),
        });
    }
    let solved = run_calibration(board, size, views, model, release)?;
    let released = if release {
        Some(released_board(board, &solved.new_points)?)
    } else {
        None
    };
    Ok((intrinsic_calibration(&solved, views)?, released))
}

/// OpenCV's outputs of calibrateCamera (or calibrateCameraRO), as it returns them.
struct OpenCvCalibration {
    /// The camera matrix.
    k: Mat,
    /// The distortion coefficients: k1, k2, p1, p2, k3.
    d: Mat,
    rvecs: Vector<Mat>,
    tvecs: Vector<Mat>,
    std_intrinsics: Mat,
    /// calibrateCameraRO's refined board points (empty otherwise).
    new_points: Mat,
    rms: f64,
}

/// The board's corners and each view's image corners as OpenCV's single-precision lists.
fn point_lists(
    board: &Board,
    views: &[(usize, &[[f64; 2]])],
) -> (Vector<Vector<Point3f>>, Vector<Vector<Point2f>>) {
    let obj: Vector<Point3f> = board
        .object_points()
        .iter()
        .map(|p| Point3f::new(p.x as f32, p.y as f32, p.z as f32))
        .collect();
    let mut object_points = Vector::<Vector<Point3f>>::new();
    let mut image_points = Vector::<Vector<Point2f>>::new();
    for (_, c) in views {
        object_points.push(obj.clone());
        image_points.push(
            c.iter()
                .map(|p| Point2f::new(p[0] as f32, p[1] as f32))
                .collect(),
        );
    }
    (object_points, image_points)
}

/// The calibration flags for the distortion model (tangential and k3 terms held at zero
/// unless asked for).
fn calibration_flags(model: DistortionModel) -> i32 {
    let mut flags = 0;
    if !model.tangential {
        flags |= opencv::calib3d::CALIB_ZERO_TANGENT_DIST;
    }
    if !model.k3 {
        flags |= opencv::calib3d::CALIB_FIX_K3;
    }
    flags
}

/// The OpenCV call itself: calibrateCameraRO (LU solver) with `release`, else calibrateCamera.
fn run_calibration(
    board: &Board,
    size: (u32, u32),
    views: &[(usize, &[[f64; 2]])],
    model: DistortionModel,
    release: bool,
) -> Result<OpenCvCalibration, ClassicalError> {
    let (object_points, image_points) = point_lists(board, views);
    let mut k = Mat::default();
    let mut d = Mat::default();
    let mut rvecs = Vector::<Mat>::new();
    let mut tvecs = Vector::<Mat>::new();
    let flags = calibration_flags(model);
    let criteria = TermCriteria::new(
        opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
        CALIBRATE_MAX_ITERATIONS,
        CALIBRATE_EPSILON,
    )
    .map_err(cv("calibrateCamera"))?;
    let mut std_intrinsics = Mat::default();
    let mut std_extrinsics = Mat::default();
    let mut per_view = Mat::default();
    let mut new_points = Mat::default();
    let mut std_points = Mat::default();
    let rms = if release {
        opencv::calib3d::calibrate_camera_ro_extended(
            &object_points,
            &image_points,
            Size::new(size.0 as i32, size.1 as i32),
            board.cols as i32 - 1,
            &mut k,
            &mut d,
            &mut rvecs,
            &mut tvecs,
            &mut new_points,
            &mut std_intrinsics,
            &mut std_extrinsics,
            &mut std_points,
            &mut per_view,
            flags | opencv::calib3d::CALIB_USE_LU,
            criteria,
        )
        .map_err(cv("calibrateCameraRO"))?
    } else {
        opencv::calib3d::calibrate_camera_extended(
            &object_points,
            &image_points,
            Size::new(size.0 as i32, size.1 as i32),
            &mut k,
            &mut d,
            &mut rvecs,
            &mut tvecs,
            &mut std_intrinsics,
            &mut std_extrinsics,
            &mut per_view,
            flags,
            criteria,
        )
        .map_err(cv("calibrateCamera"))?
    };
    Ok(OpenCvCalibration {
        k,
        d,
        rvecs,
        tvecs,
        std_intrinsics,
        new_points,
        rms,
    })
}

/// The board as calibrateCameraRO refined it, and how far that is from its specification.
fn released_board(board: &Board, new_points: &Mat) -> Result<ReleasedBoard, ClassicalError> {
    let spec = board.object_points();
    let mut points_mm = Vec::with_capacity(spec.len());
    for i in 0..new_points.total() as i32 {
        let p = new_points
            .at::<opencv::core::Vec3f>(i)
            .map_err(cv("reading the refined board"))?;
        points_mm.push([p[0] as f64, p[1] as f64, p[2] as f64]);
    }
    let z = points_mm.iter().map(|p| p[2]);
    let in_plane_max_mm = points_mm
        .iter()
        .zip(&spec)
        .map(|(p, q)| (p[0] - q.x).hypot(p[1] - q.y))
        .fold(0.0, f64::max);
    Ok(ReleasedBoard {
        out_of_plane_mm: [
            z.clone().fold(f64::INFINITY, f64::min),
            z.fold(f64::NEG_INFINITY, f64::max),
        ],
        points_mm,
        in_plane_max_mm,
    })
}

/// OpenCV's outputs as armcal's intrinsics, distortion, standard deviations and board poses.
fn intrinsic_calibration(
    solved: &OpenCvCalibration,
    views: &[(usize, &[[f64; 2]])],
) -> Result<IntrinsicCalibration, ClassicalError> {
    let OpenCvCalibration {
        k,
        d,
        rvecs,
        tvecs,
        std_intrinsics,
        rms,
        ..
    } = solved;
    // OpenCV's standard deviations: fx, fy, cx, cy, k1, k2, p1, p2, k3, ... (from J^T J at the
    // solution, scaled by the residual variance).
    let sd: Vec<f64> = (0..std_intrinsics.total() as i32)
        .map(|i| std_intrinsics.at::<f64>(i).copied().unwrap_or(f64::NAN))
        .collect();
    let intrinsics_std = (sd.len() >= 4).then(|| Intrinsics {
        alpha_u: sd[0],
        alpha_v: sd[1],
        skew: 0.0,
        u0: sd[2],
        v0: sd[3],
    });
    let km = mat3(k)?;
    let dc: Vec<f64> = (0..d.total() as i32)
        .map(|i| d.at::<f64>(i).copied().unwrap_or(0.0))
        .collect();
    let get = |i: usize| dc.get(i).copied().unwrap_or(0.0);
    let mut cam_from_target = Vec::with_capacity(views.len());
    for (rv, tv) in rvecs.iter().zip(tvecs.iter()) {
        let r = vec3(&rv)?;
        let t = vec3(&tv)?;
        cam_from_target.push(rigid(Rotation3::from_scaled_axis(r), t));
    }
    Ok(IntrinsicCalibration {
        intrinsics: Intrinsics {
            alpha_u: km[(0, 0)],
            alpha_v: km[(1, 1)],
            skew: km[(0, 1)],
            u0: km[(0, 2)],
            v0: km[(1, 2)],
        },
        distortion: Distortion {
            k1: get(0),
            k2: get(1),
            p1: get(2),
            p2: get(3),
            k3: get(4),
        },
        intrinsics_std,
        rms_px: *rms,
        views: views.iter().map(|v| v.0).collect(),
        cam_from_target,
    })
}

/// The hand-eye methods OpenCV offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum HandEyeMethod {
    Tsai,
    Park,
    Horaud,
    Andreff,
    Daniilidis,
    /// Robot-world hand-eye (AX = ZB), Shah 2013.
    Shah,
    /// Robot-world hand-eye (AX = ZB), Li, Wang & Wu 2010.
    Li,
}

impl HandEyeMethod {
    pub const ALL: [HandEyeMethod; 7] = [
        HandEyeMethod::Tsai,
        HandEyeMethod::Park,
        HandEyeMethod::Horaud,
        HandEyeMethod::Andreff,
        HandEyeMethod::Daniilidis,
        HandEyeMethod::Shah,
        HandEyeMethod::Li,
    ];

    pub fn label(&self) -> &'static str {
        match self {
            HandEyeMethod::Tsai => "Tsai-Lenz",
            HandEyeMethod::Park => "Park-Martin",
            HandEyeMethod::Horaud => "Horaud-Dornaika",
            HandEyeMethod::Andreff => "Andreff",
            HandEyeMethod::Daniilidis => "Daniilidis",
            HandEyeMethod::Shah => "Shah (robot-world)",
            HandEyeMethod::Li => "Li (robot-world)",
        }
    }
}

/// One hand-eye estimate.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HandEyeEstimate {
    pub method: HandEyeMethod,
    #[serde(with = "crate::geometry::rigid::serde_rigid")]
    pub hand_from_cam: Rigid,
    /// The robot-world methods also give the board in the base frame.
    pub base_from_target: Option<crate::geometry::RigidMatrix>,
}

/// Hand-eye from paired robot poses and board poses by one of OpenCV's methods.
pub fn hand_eye(
    method: HandEyeMethod,
    base_from_hand: &[Rigid],
    cam_from_target: &[Rigid],
) -> Result<HandEyeEstimate, ClassicalError> {
    crate::util::opencv::serial();
    if base_from_hand.len() < 3 || base_from_hand.len() != cam_from_target.len() {
        return Err(ClassicalError::TooFewViews {
            found: base_from_hand.len().min(cam_from_target.len()),
            needed: 3,
            what: "hand-eye calibration".into(),
        });
    }
    let mut ra = Vector::<Mat>::new();
    let mut ta = Vector::<Mat>::new();
    let mut rb = Vector::<Mat>::new();
    let mut tb = Vector::<Mat>::new();
    let robot_world = matches!(method, HandEyeMethod::Shah | HandEyeMethod::Li);
    for (h, c) in base_from_hand.iter().zip(cam_from_target) {
        // calibrateHandEye wants gripper2base; the robot-world form base2gripper.
        let h = if robot_world { h.inverse() } else { *h };
        ra.push(rotation_mat(&h.rotation.to_rotation_matrix())?);
        ta.push(translation_mat(&h.translation.vector)?);
        rb.push(rotation_mat(&c.rotation.to_rotation_matrix())?);
        tb.push(translation_mat(&c.translation.vector)?);
    }
    let mut r = Mat::default();
    let mut t = Mat::default();
    let context = method.label();
    if robot_world {
        let mut rw = Mat::default();
        let mut tw = Mat::default();
        let m = match method {
            HandEyeMethod::Shah => {
                opencv::calib3d::RobotWorldHandEyeCalibrationMethod::CALIB_ROBOT_WORLD_HAND_EYE_SHAH
            }
            _ => opencv::calib3d::RobotWorldHandEyeCalibrationMethod::CALIB_ROBOT_WORLD_HAND_EYE_LI,
        };
        opencv::calib3d::calibrate_robot_world_hand_eye(
            &rb, &tb, &ra, &ta, &mut rw, &mut tw, &mut r, &mut t, m,
        )
        .map_err(cv(context))?;
        // Outputs: base2world = target_from_base, gripper2cam = cam_from_hand.
        let target_from_base = rigid(nearest_rotation(&mat3(&rw)?), vec3(&tw)?);
        let cam_from_hand = rigid(nearest_rotation(&mat3(&r)?), vec3(&t)?);
        return Ok(HandEyeEstimate {
            method,
            hand_from_cam: cam_from_hand.inverse(),
            base_from_target: Some((&target_from_base.inverse()).into()),
        });
    }
    let m = match method {
        HandEyeMethod::Tsai => opencv::calib3d::HandEyeCalibrationMethod::CALIB_HAND_EYE_TSAI,
        HandEyeMethod::Park => opencv::calib3d::HandEyeCalibrationMethod::CALIB_HAND_EYE_PARK,
        HandEyeMethod::Horaud => opencv::calib3d::HandEyeCalibrationMethod::CALIB_HAND_EYE_HORAUD,
        HandEyeMethod::Andreff => opencv::calib3d::HandEyeCalibrationMethod::CALIB_HAND_EYE_ANDREFF,
        _ => opencv::calib3d::HandEyeCalibrationMethod::CALIB_HAND_EYE_DANIILIDIS,
    };
    opencv::calib3d::calibrate_hand_eye(&ra, &ta, &rb, &tb, &mut r, &mut t, m)
        .map_err(cv(context))?;
    Ok(HandEyeEstimate {
        method,
        hand_from_cam: rigid(nearest_rotation(&mat3(&r)?), vec3(&t)?),
        base_from_target: None,
    })
}

/// The board in the base frame implied by each view, averaged: the chordal mean of the
/// rotations (the nearest rotation to their sum) and the mean of the translations.
pub fn mean_base_from_target(
    base_from_hand: &[Rigid],
    hand_from_cam: &Rigid,
    cam_from_target: &[Rigid],
) -> Rigid {
    let mut rs = Matrix3::zeros();
    let mut ts = Vector3::zeros();
    for (h, c) in base_from_hand.iter().zip(cam_from_target) {
        let b = h * hand_from_cam * c;
        rs += b.rotation.to_rotation_matrix().matrix();
        ts += b.translation.vector;
    }
    let n = base_from_hand.len().max(1) as f64;
    rigid(nearest_rotation(&rs), ts / n)
}

/// Options of the classical baseline (`[classical]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClassicalOptions {
    /// Inner corners, `COLSxROWS` (e.g. `8x6`); required by the classical stages.
    pub board: Option<String>,
    /// Square size, mm; required by the classical stages.
    pub square_mm: Option<f64>,
    /// Number of disjoint subsets of the views calibrated separately (the spread of the
    /// classical method, as the paper's Table 1 shows seven classical rows).
    pub subsets: usize,
    /// Views whose corner order disagrees with the robot motions by more than this (deg, the
    /// median over the other views) are dropped.
    pub max_order_discrepancy_deg: f64,
    /// Also calibrate with the board's points released (calibrateCameraRO): a printed board is
    /// rarely flat to the tenth of a millimetre that a 0.1 px calibration assumes.
    pub release_board: bool,
    /// Also calibrate with a quadratic bow of the board (`classical::bowed`), the grid kept in
    /// its plane.
    pub bow_board: bool,
}

impl Default for ClassicalOptions {
    fn default() -> Self {
        ClassicalOptions {
            board: None,
            square_mm: None,
            subsets: 7,
            max_order_discrepancy_deg: 2.0,
            release_board: true,
            bow_board: true,
        }
    }
}

/// Views per subset calibration, at least.
pub const MIN_SUBSET_VIEWS: usize = 4;

impl ClassicalOptions {
    /// The board, or the error that says how to give it.
    pub fn board(&self) -> Result<Board, ClassicalError> {
        Board::from_options(self.board.as_deref(), self.square_mm)
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.board.is_some() || self.square_mm.is_some() {
            self.board().map_err(|e| e.to_string())?;
        }
        if self.subsets == 0 {
            return Err("classical.subsets must be at least 1".into());
        }
        if !(self.max_order_discrepancy_deg > 0.0) {
            return Err("classical.max_order_discrepancy_deg must be positive".into());
        }
        Ok(())
    }
}

/// Prediction errors summarised, px.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorSummary {
    pub count: usize,
    pub median_px: f64,
    pub rms_px: f64,
    pub p90_px: f64,
    pub max_px: f64,
}

impl ErrorSummary {
    pub fn of(errors: &[f64]) -> ErrorSummary {
        let mut v: Vec<f64> = errors.iter().copied().filter(|e| e.is_finite()).collect();
        v.sort_by(|a, b| a.total_cmp(b));
        let n = v.len();
        let at = |q: f64| {
            if n == 0 {
                f64::NAN
            } else {
                v[((q * (n - 1) as f64).round() as usize).min(n - 1)]
            }
        };
        ErrorSummary {
            count: n,
            median_px: at(0.5),
            rms_px: if n == 0 {
                f64::NAN
            } else {
                (v.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt()
            },
            p90_px: at(0.9),
            max_px: v.last().copied().unwrap_or(f64::NAN),
        }
    }
}

/// Options of the comparison of the methods by their hold-out (`[compare]` in the config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CompareOptions {
    /// Every n-th image (the last of each group of n) is held out of the hold-out fits and
    /// predicted from its robot pose; 0 or 1: no hold-out check.
    pub holdout_every: usize,
}

impl Default for CompareOptions {
    fn default() -> Self {
        CompareOptions { holdout_every: 4 }
    }
}

/// The views a hold-out check predicts rather than fits: every `every`-th image (by index,
/// the last of each group), the same for every method so they are compared on equal terms.
pub fn is_held_out(image_index: usize, every: usize) -> bool {
    every >= 2 && image_index % every == every - 1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::camera::Camera;

    /// An 8x6 board of 28.5 mm squares, a 640x480 camera with radial distortion, and `n`
    /// cam_from_target poses: the board tilted 0.35 rad towards a direction turning by `step`
    /// rad a view, turned by `turn` times that angle about the optical axis, 500 mm plus 15 mm a
    /// view away.
    pub(super) fn board_views(n: usize, step: f64, turn: f64) -> (Board, Camera, Vec<Rigid>) {
        let board = Board::parse("8x6", 28.5).unwrap_or_else(|e| panic!("{e}"));
        let camera = Camera {
            width: 640,
            height: 480,
            intrinsics: Intrinsics {
                alpha_u: 800.0,
                alpha_v: 800.0,
                skew: 0.0,
                u0: 320.0,
                v0: 240.0,
            },
            distortion: Distortion {
                k1: -0.1,
                k2: 0.05,
                ..Default::default()
            },
        };
        let poses: Vec<Rigid> = (0..n)
            .map(|k| {
                let a = k as f64 * step;
                rigid(
                    Rotation3::from_euler_angles(0.35 * a.cos(), 0.35 * a.sin(), turn * a),
                    Vector3::new(-100.0, -70.0, 500.0 + 15.0 * k as f64),
                )
            })
            .collect();
        (board, camera, poses)
    }

    /// Eight views of the board, the tilt's direction an eighth of a turn apart.
    fn views() -> (Board, Vec<(usize, Vec<[f64; 2]>)>) {
        let (board, camera, poses) = board_views(8, std::f64::consts::PI / 4.0, 0.1);
        let images = pnp::project_views(&camera, &board.object_points(), &poses);
        (board, images.into_iter().enumerate().collect())
    }

    #[test]
    fn leave_one_out_drops_the_view_whose_corners_are_out_of_their_grid() {
        let model = DistortionModel {
            tangential: false,
            k3: false,
        };
        // Clean views: nothing to drop.
        let (board, mut clean) = views();
        let (all, removed) = drop_inconsistent_views(&board, (640, 480), &mut clean, model, 4)
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(removed.is_empty() && clean.len() == 8);
        assert!(all.rms_px < 0.01, "{}", all.rms_px);
        // View 5's first row is detected one square to the side (a corner grid found shifted):
        // it goes, and only it.
        let (board, mut bad) = views();
        for k in 0..7 {
            bad[5].1[k] = bad[5].1[k + 1];
        }
        let (all, removed) = drop_inconsistent_views(&board, (640, 480), &mut bad, model, 4)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(removed.len(), 1, "{removed:?}");
        assert_eq!(removed[0].image, 5);
        assert!(removed[0].rms_with_px > SUSPECT_RMS_PX);
        assert!(removed[0].rms_without_px < LEAVE_ONE_OUT_GAIN * removed[0].rms_with_px);
        assert!(all.rms_px < 0.01, "{}", all.rms_px);
        assert_eq!(bad.len(), 7);
    }
}

//! A camera model judged on the chessboard: with the intrinsics and distortion held fixed, each
//! board view's pose is refitted (perspective-n-point, the maximum-likelihood pose
//!   min over cam_from_target of sum_j | x_j - C dist(cam_from_target P_j) |^2,
//! Levenberg-Marquardt in 6 parameters from calibrateCamera's pose) and the corners' residuals
//! are what is left. A model that the board cannot tell from calibrateCamera's own leaves about
//! its RMS; a wrong focal length, principal point or distortion leaves more. This is how a
//! pattern-free calibration is put to the chessboard's test without the board's poses being
//! part of it, and how a chessboard calibration is held against its own corners.
//!
//! Our own projection (skew included, which OpenCV's solvePnP ignores), central differences
//! (six parameters, 48 corners a view).

use nalgebra::{DMatrix, DVector, Point3, Rotation3, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use super::ErrorSummary;
use crate::geometry::rigid::rigid;
use crate::geometry::{Camera, Rigid};

const MAX_ITERATIONS: usize = 50;
const STEP_ROTATION: f64 = 1e-7;
const STEP_TRANSLATION_MM: f64 = 1e-4;
const RELATIVE_DECREASE: f64 = 1e-12;

/// The corners' residuals under a fixed camera model, every view's pose refitted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoardCheck {
    /// Over all corners of all views, px.
    pub corners: ErrorSummary,
    /// The RMS of each view, px, in view order.
    pub rms_per_view_px: Vec<f64>,
}

/// `pose` moved by a left rotation (rotation vector g[0..3], rad) and a translation (g[3..6], mm).
pub(crate) fn perturbed(pose: &Rigid, g: &Vector6<f64>) -> Rigid {
    rigid(
        Rotation3::from_scaled_axis(Vector3::new(g[0], g[1], g[2]))
            * pose.rotation.to_rotation_matrix(),
        pose.translation.vector + Vector3::new(g[3], g[4], g[5]),
    )
}

/// Residuals (2 per corner; a corner behind the camera counts 1e6 px, so a step there is
/// refused).
pub(crate) fn residuals(
    camera: &Camera,
    pose: &Rigid,
    object: &[Point3<f64>],
    image: &[[f64; 2]],
) -> Vec<f64> {
    let mut r = Vec::with_capacity(2 * image.len());
    for (p, x) in object.iter().zip(image) {
        match camera.project(&(pose * p)) {
            Some(q) => {
                r.push(q.x - x[0]);
                r.push(q.y - x[1]);
            }
            None => {
                r.push(1e6);
                r.push(1e6);
            }
        }
    }
    r
}

/// [`refine_pose`]'s least squares over the pose (a left rotation vector and a translation).
struct PoseRefinement<'a> {
    camera: &'a Camera,
    object: &'a [Point3<f64>],
    image: &'a [[f64; 2]],
}

impl crate::optim::Problem for PoseRefinement<'_> {
    type State = Rigid;
    type Normal = crate::optim::DenseNormal;
    type Step = DVector<f64>;

    fn cost(&self, pose: &Rigid) -> f64 {
        residuals(self.camera, pose, self.object, self.image)
            .iter()
            .map(|v| v * v)
            .sum()
    }

    fn linearise(&self, pose: &Rigid) -> crate::optim::DenseNormal {
        let r = residuals(self.camera, pose, self.object, self.image);
        // Central differences, 2n x 6.
        let mut jac = DMatrix::<f64>::zeros(r.len(), 6);
        for k in 0..6 {
            let h = if k < 3 {
                STEP_ROTATION
            } else {
                STEP_TRANSLATION_MM
            };
            let mut g = Vector6::zeros();
            g[k] = h;
            let plus = residuals(self.camera, &perturbed(pose, &g), self.object, self.image);
            g[k] = -h;
            let minus = residuals(self.camera, &perturbed(pose, &g), self.object, self.image);
            for (row, (a, b)) in plus.iter().zip(&minus).enumerate() {
                jac[(row, k)] = (a - b) / (2.0 * h);
            }
        }
        crate::optim::DenseNormal::from_jacobian(&jac, &DVector::from_vec(r))
    }

    fn solve(&self, n: &crate::optim::DenseNormal, lambda: f64) -> Option<DVector<f64>> {
        crate::optim::solve_dense(n, lambda)
    }

    fn apply(&self, pose: &Rigid, step: &DVector<f64>) -> Rigid {
        perturbed(pose, &Vector6::from_column_slice(step.as_slice()))
    }
}

/// The maximum-likelihood pose of one view under `camera`, from `start`.
pub fn refine_pose(
    camera: &Camera,
    start: &Rigid,
    object: &[Point3<f64>],
    image: &[[f64; 2]],
) -> Rigid {
    let problem = PoseRefinement {
        camera,
        object,
        image,
    };
    let options = crate::optim::Options::new(MAX_ITERATIONS, RELATIVE_DECREASE);
    crate::optim::minimise(&problem, *start, &options, &mut |_| {}).0
}

/// Every view's pose refitted under `camera` (starts: one per view, e.g. calibrateCamera's),
/// and the corners' residuals.
pub fn check(
    camera: &Camera,
    object: &[Point3<f64>],
    views: &[(&[[f64; 2]], Rigid)],
) -> BoardCheck {
    let mut errors = Vec::new();
    let mut per_view = Vec::with_capacity(views.len());
    for (image, start) in views {
        let pose = refine_pose(camera, start, object, image);
        let r = residuals(camera, &pose, object, image);
        let e: Vec<f64> = r.chunks_exact(2).map(|d| d[0].hypot(d[1])).collect();
        per_view.push((e.iter().map(|v| v * v).sum::<f64>() / e.len().max(1) as f64).sqrt());
        errors.extend(e);
    }
    BoardCheck {
        corners: ErrorSummary::of(&errors),
        rms_per_view_px: per_view,
    }
}

/// Test data: the board's corners as `camera` sees them from each of `poses` (noise-free).
#[cfg(test)]
pub(crate) fn project_views(
    camera: &Camera,
    object: &[Point3<f64>],
    poses: &[Rigid],
) -> Vec<Vec<[f64; 2]>> {
    poses
        .iter()
        .map(|p| {
            object
                .iter()
                .map(|o| {
                    let q = camera
                        .project(&(p * o))
                        .expect("test views see the board from the front");
                    [q.x, q.y]
                })
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classical::Board;
    use crate::geometry::{Distortion, Intrinsics};

    fn camera(alpha: f64) -> Camera {
        Camera {
            width: 640,
            height: 480,
            intrinsics: Intrinsics {
                alpha_u: alpha,
                alpha_v: alpha * 1.001,
                skew: 0.5,
                u0: 322.0,
                v0: 241.0,
            },
            distortion: Distortion {
                k1: -0.2,
                k2: 0.15,
                ..Default::default()
            },
        }
    }

    #[test]
    fn the_true_camera_fits_exactly_and_a_wrong_focal_does_not() {
        let board = Board::parse("8x6", 28.5).unwrap();
        let object = board.object_points();
        let truth = camera(1100.0);
        let poses: Vec<Rigid> = (0..6)
            .map(|k| {
                let a = 0.15 * k as f64;
                rigid(
                    Rotation3::from_euler_angles(0.3 - 0.1 * k as f64, 0.4 * a.sin(), 0.2 * a),
                    Vector3::new(-100.0 + 10.0 * k as f64, -70.0, 450.0 + 40.0 * k as f64),
                )
            })
            .collect();
        let images = project_views(&truth, &object, &poses);
        // Starts off by 2 deg and 10 mm.
        let start = |p: &Rigid| perturbed(p, &Vector6::new(0.02, -0.03, 0.01, 10.0, -5.0, 8.0));
        let views: Vec<(&[[f64; 2]], Rigid)> = images
            .iter()
            .zip(&poses)
            .map(|(i, p)| (i.as_slice(), start(p)))
            .collect();
        let exact = check(&truth, &object, &views);
        assert!(exact.corners.max_px < 1e-6, "{:?}", exact.corners);
        assert_eq!(exact.rms_per_view_px.len(), 6);
        // 3% off in focal length: the board's perspective shows it.
        let wrong = check(&camera(1133.0), &object, &views);
        assert!(wrong.corners.rms_px > 0.05, "{:?}", wrong.corners);
    }
}

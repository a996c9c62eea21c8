//! calibrateCamera's model with the board allowed to bow. A printed sheet on a clipboard is not
//! the plane z = 0 that calibrateCamera assumes (tabb1's board, released point by point with
//! calibrateCameraRO, lies -1.0..+0.6 mm off it), and a board's flatness error trades against
//! the focal length. Here the board's corners are
//!   P_j = (x_j, y_j, b0 u_j^2 + b1 v_j^2 + b2 u_j v_j),  (u, v) = (x - x_c, y - y_c) / 100 mm,
//! a quadratic bow about the board's centre (b in mm at 100 mm from it; the constant and linear
//! terms would only move the board's pose), and the maximum-likelihood fit is over the
//! intrinsics (alpha_u, alpha_v, u0, v0; skew 0 as in OpenCV), the distortion of the pipeline's
//! model, the three bow coefficients and every view's board pose:
//!   min sum_ij | x_ij - C dist(cam_from_target_i P_j) |^2.
//! Unlike calibrateCameraRO, the board keeps its printed grid in its plane, so the aspect ratio
//! cannot trade against the row spacing.
//!
//! Levenberg-Marquardt from calibrateCamera's solution with the bow at 0; central-difference
//! Jacobians (each view's residuals depend on the 12 shared parameters and its own 6); the
//! normal equations reduced to the shared parameters by the Schur complement over the poses
//! (H&Z A6.3). Covariance of the shared parameters: sigma^2 S^-1 at the solution, sigma^2 the
//! residual variance.

use nalgebra::{DMatrix, DVector, Matrix6, Point3, SMatrix, Vector6};
use serde::{Deserialize, Serialize};

use super::pnp::{perturbed, residuals};
use super::{Board, DistortionModel, IntrinsicCalibration};
use crate::geometry::{Camera, Distortion, Intrinsics, Rigid};

/// Shared parameters: alpha_u, alpha_v, u0, v0, k1, k2, p1, p2, k3, b0, b1, b2.
const SHARED: usize = 12;
const STEPS: [f64; SHARED] = [
    1e-3, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6, 1e-7, 1e-7, 1e-6, 1e-4, 1e-4, 1e-4,
];
const STEP_ROTATION: f64 = 1e-7;
const STEP_TRANSLATION_MM: f64 = 1e-4;
/// The bow's unit length: coefficients are mm of height at this distance from the centre.
const BOW_UNIT_MM: f64 = 100.0;
const MAX_ITERATIONS: usize = 100;
const RELATIVE_DECREASE: f64 = 1e-12;

/// The fit's result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BowedCalibration {
    /// Intrinsics (with standard deviations), distortion, RMS and the refitted board poses.
    pub calibration: IntrinsicCalibration,
    /// b0, b1, b2: mm of height at 100 mm from the board's centre along x, along y, and the
    /// cross term.
    pub bow_mm: [f64; 3],
    pub bow_std_mm: [f64; 3],
    /// The corners' heights off the plane: lowest and highest, mm.
    pub corner_heights_mm: [f64; 2],
    pub iterations: usize,
}

#[derive(Clone)]
struct Shared {
    g: [f64; SHARED],
}

impl Shared {
    fn camera(&self) -> Camera {
        let g = &self.g;
        Camera {
            width: 0,
            height: 0,
            intrinsics: Intrinsics {
                alpha_u: g[0],
                alpha_v: g[1],
                skew: 0.0,
                u0: g[2],
                v0: g[3],
            },
            distortion: Distortion {
                k1: g[4],
                k2: g[5],
                p1: g[6],
                p2: g[7],
                k3: g[8],
            },
        }
    }
    fn board(&self, flat: &[Point3<f64>], centre: (f64, f64)) -> Vec<Point3<f64>> {
        flat.iter()
            .map(|p| {
                let u = (p.x - centre.0) / BOW_UNIT_MM;
                let v = (p.y - centre.1) / BOW_UNIT_MM;
                Point3::new(
                    p.x,
                    p.y,
                    self.g[9] * u * u + self.g[10] * v * v + self.g[11] * u * v,
                )
            })
            .collect()
    }
}

fn total_cost(
    shared: &Shared,
    poses: &[Rigid],
    flat: &[Point3<f64>],
    centre: (f64, f64),
    images: &[&[[f64; 2]]],
) -> f64 {
    let camera = shared.camera();
    let object = shared.board(flat, centre);
    poses
        .iter()
        .zip(images)
        .map(|(p, i)| {
            residuals(&camera, p, &object, i)
                .iter()
                .map(|v| v * v)
                .sum::<f64>()
        })
        .sum()
}

/// The free shared parameters under the distortion model.
fn free_shared(model: DistortionModel) -> Vec<usize> {
    let mut f = vec![0, 1, 2, 3, 4, 5];
    if model.tangential {
        f.extend([6, 7]);
    }
    if model.k3 {
        f.push(8);
    }
    f.extend([9, 10, 11]);
    f
}

/// The normal equations at one state: the shared block J_s^T J_s and gradient J_s^T r, and per
/// view the pose block J_p^T J_p, the coupling J_s^T J_p and the pose gradient J_p^T r.
struct Linearisation {
    shared: DMatrix<f64>,
    rhs: DVector<f64>,
    blocks: Vec<(Matrix6<f64>, DMatrix<f64>, Vector6<f64>)>,
}

fn linearise(
    shared: &Shared,
    poses: &[Rigid],
    free: &[usize],
    flat: &[Point3<f64>],
    centre: (f64, f64),
    images: &[&[[f64; 2]]],
) -> Linearisation {
    let nf = free.len();
    let camera = shared.camera();
    let object = shared.board(flat, centre);
    // Each free shared parameter moved either way: the camera and the board, for every view.
    let shifted: Vec<[(Camera, Vec<Point3<f64>>); 2]> = free
        .iter()
        .map(|&k| {
            [STEPS[k], -STEPS[k]].map(|h| {
                let mut moved = Shared { g: shared.g };
                moved.g[k] += h;
                (moved.camera(), moved.board(flat, centre))
            })
        })
        .collect();
    let mut g_mat = DMatrix::<f64>::zeros(nf, nf);
    let mut g_rhs = DVector::<f64>::zeros(nf);
    let mut blocks = Vec::with_capacity(poses.len());
    for (pose, image) in poses.iter().zip(images) {
        let r = residuals(&camera, pose, &object, image);
        let m = r.len();
        let mut js = DMatrix::<f64>::zeros(m, nf);
        for (col, (&k, [(cp, bp), (cm, bm)])) in free.iter().zip(&shifted).enumerate() {
            let rp = residuals(cp, pose, bp, image);
            let rm = residuals(cm, pose, bm, image);
            for row in 0..m {
                js[(row, col)] = (rp[row] - rm[row]) / (2.0 * STEPS[k]);
            }
        }
        let mut jp = SMatrix::<f64, 6, 1>::zeros();
        let mut jp_rows: Vec<Vector6<f64>> = vec![Vector6::zeros(); m];
        for k in 0..6 {
            let h = if k < 3 {
                STEP_ROTATION
            } else {
                STEP_TRANSLATION_MM
            };
            jp.fill(0.0);
            jp[k] = h;
            let rp = residuals(&camera, &perturbed(pose, &jp), &object, image);
            jp[k] = -h;
            let rm = residuals(&camera, &perturbed(pose, &jp), &object, image);
            for row in 0..m {
                jp_rows[row][k] = (rp[row] - rm[row]) / (2.0 * h);
            }
        }
        let mut p = Matrix6::zeros();
        let mut w = DMatrix::<f64>::zeros(nf, 6);
        let mut gp = Vector6::zeros();
        for row in 0..m {
            let a = &jp_rows[row];
            p += a * a.transpose();
            gp += a * r[row];
            for c in 0..nf {
                let s = js[(row, c)];
                g_rhs[c] += s * r[row];
                for k in 0..6 {
                    w[(c, k)] += s * a[k];
                }
            }
        }
        g_mat += js.transpose() * &js;
        blocks.push((p, w, gp));
    }
    Linearisation {
        shared: g_mat,
        rhs: g_rhs,
        blocks,
    }
}

/// [`fit`]'s least squares: the shared parameters and every view's pose, the poses
/// eliminated first (Schur complement: a 6x6 block each).
struct BowedProblem<'a> {
    free: &'a [usize],
    flat: &'a [Point3<f64>],
    centre: (f64, f64),
    images: &'a [&'a [[f64; 2]]],
}

/// A step of [`BowedProblem`]: the shared parameters' and each pose's.
struct BowedStep {
    shared: DVector<f64>,
    poses: Vec<Vector6<f64>>,
}

impl crate::optim::Problem for BowedProblem<'_> {
    type State = (Shared, Vec<Rigid>);
    type Normal = Linearisation;
    type Step = BowedStep;

    fn cost(&self, (shared, poses): &(Shared, Vec<Rigid>)) -> f64 {
        total_cost(shared, poses, self.flat, self.centre, self.images)
    }

    fn linearise(&self, (shared, poses): &(Shared, Vec<Rigid>)) -> Linearisation {
        linearise(
            shared,
            poses,
            self.free,
            self.flat,
            self.centre,
            self.images,
        )
    }

    fn solve(&self, l: &Linearisation, lambda: f64) -> Option<BowedStep> {
        let damp = |d: f64| lambda * d.max(crate::optim::DIAGONAL_FLOOR);
        let mut s = l.shared.clone();
        let mut rhs = -l.rhs.clone();
        for k in 0..s.nrows() {
            s[(k, k)] += damp(l.shared[(k, k)]);
        }
        let mut inverses = Vec::with_capacity(l.blocks.len());
        for (p, w, gp) in &l.blocks {
            let mut pd = *p;
            for k in 0..6 {
                pd[(k, k)] += damp(p[(k, k)]);
            }
            let pinv = pd.try_inverse()?;
            let wp = w * pinv;
            s -= &wp * w.transpose();
            rhs += &wp * gp;
            inverses.push(pinv);
        }
        let dg = s.cholesky()?.solve(&rhs);
        let poses = l
            .blocks
            .iter()
            .zip(&inverses)
            .map(|((_, w, gp), pinv)| {
                let wt = w.transpose() * &dg;
                pinv * -(gp + Vector6::from_iterator(wt.iter().copied()))
            })
            .collect();
        Some(BowedStep { shared: dg, poses })
    }

    fn apply(
        &self,
        (shared, poses): &(Shared, Vec<Rigid>),
        step: &BowedStep,
    ) -> (Shared, Vec<Rigid>) {
        let mut candidate = Shared { g: shared.g };
        for (col, &k) in self.free.iter().enumerate() {
            candidate.g[k] += step.shared[col];
        }
        let moved = poses
            .iter()
            .zip(&step.poses)
            .map(|(pose, d)| perturbed(pose, d))
            .collect();
        (candidate, moved)
    }
}

/// Fits the bowed board from calibrateCamera's solution `start` (its views and poses).
pub fn fit(
    board: &Board,
    start: &IntrinsicCalibration,
    images: &[&[[f64; 2]]],
    model: DistortionModel,
) -> BowedCalibration {
    let flat = board.object_points();
    let centre = (
        (board.cols as f64 - 1.0) * board.square_mm / 2.0,
        (board.rows as f64 - 1.0) * board.square_mm / 2.0,
    );
    let i = &start.intrinsics;
    let d = &start.distortion;
    let shared = Shared {
        g: [
            i.alpha_u, i.alpha_v, i.u0, i.v0, d.k1, d.k2, d.p1, d.p2, d.k3, 0.0, 0.0, 0.0,
        ],
    };
    let free = free_shared(model);
    let nf = free.len();
    let n_res: usize = images.iter().map(|i| 2 * i.len()).sum();
    let problem = BowedProblem {
        free: &free,
        flat: &flat,
        centre,
        images,
    };
    let options = crate::optim::Options::new(MAX_ITERATIONS, RELATIVE_DECREASE);
    let ((shared, poses), report, _) = crate::optim::minimise(
        &problem,
        (shared, start.cam_from_target.clone()),
        &options,
        &mut |_| {},
    );
    let (cost, iterations) = (report.cost, report.iterations);
    let dof = n_res.saturating_sub(nf + 6 * poses.len()).max(1);
    let sigma2 = cost / dof as f64;
    // The undamped reduced system at the solution.
    let at_solution = linearise(&shared, &poses, &free, &flat, centre, images);
    let mut reduced = at_solution.shared;
    for (p, w, _) in &at_solution.blocks {
        if let Some(pinv) = p.try_inverse() {
            reduced -= w * pinv * w.transpose();
        }
    }
    let cov = reduced
        .try_inverse()
        .unwrap_or_else(|| DMatrix::from_element(nf, nf, f64::NAN));
    let std_of = |k: usize| -> f64 {
        free.iter()
            .position(|&f| f == k)
            .map(|c| (sigma2 * cov[(c, c)]).max(0.0).sqrt())
            .unwrap_or(0.0)
    };
    let camera = shared.camera();
    let object = shared.board(&flat, centre);
    let heights = object.iter().map(|p| p.z);
    let corner_heights_mm = [
        heights.clone().fold(f64::INFINITY, f64::min),
        heights.fold(f64::NEG_INFINITY, f64::max),
    ];
    BowedCalibration {
        calibration: IntrinsicCalibration {
            intrinsics: camera.intrinsics,
            distortion: camera.distortion,
            intrinsics_std: Some(Intrinsics {
                alpha_u: std_of(0),
                alpha_v: std_of(1),
                skew: 0.0,
                u0: std_of(2),
                v0: std_of(3),
            }),
            rms_px: (cost / (n_res / 2).max(1) as f64).sqrt(),
            views: start.views.clone(),
            cam_from_target: poses,
        },
        bow_mm: [shared.g[9], shared.g[10], shared.g[11]],
        bow_std_mm: [std_of(9), std_of(10), std_of(11)],
        corner_heights_mm,
        iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rigid::rigid;
    use nalgebra::{Rotation3, Vector3};

    #[test]
    fn recovers_a_bowed_board_and_the_focal_it_would_bias() {
        let board = Board::parse("8x6", 28.5).unwrap();
        let truth = Shared {
            g: [
                1100.0, 1101.0, 322.0, 241.0, -0.2, 0.15, 0.0, 0.0, 0.0, 0.4, -0.25, 0.1,
            ],
        };
        let flat = board.object_points();
        let centre = (3.5 * 28.5, 2.5 * 28.5);
        let object = truth.board(&flat, centre);
        let camera = truth.camera();
        let poses: Vec<Rigid> = (0..10)
            .map(|k| {
                let a = k as f64;
                rigid(
                    Rotation3::from_euler_angles(
                        0.5 * (0.9 * a).sin(),
                        0.45 * (1.3 * a).cos(),
                        0.3 * a,
                    ),
                    Vector3::new(-90.0 + 8.0 * a, -60.0, 420.0 + 25.0 * a),
                )
            })
            .collect();
        let images = crate::classical::pnp::project_views(&camera, &object, &poses);
        let refs: Vec<&[[f64; 2]]> = images.iter().map(|v| v.as_slice()).collect();
        // A flat-board calibration's answer as the start: 2% off in focal, poses 1 deg off.
        let start = IntrinsicCalibration {
            intrinsics: Intrinsics {
                alpha_u: 1078.0,
                alpha_v: 1080.0,
                skew: 0.0,
                u0: 318.0,
                v0: 245.0,
            },
            distortion: Distortion {
                k1: -0.18,
                k2: 0.1,
                ..Default::default()
            },
            intrinsics_std: None,
            rms_px: 0.0,
            views: (0..10).collect(),
            cam_from_target: poses
                .iter()
                .map(|p| perturbed(p, &Vector6::new(0.01, -0.015, 0.01, 3.0, -2.0, 5.0)))
                .collect(),
        };
        let f = fit(&board, &start, &refs, DistortionModel::default());
        let c = &f.calibration;
        assert!(c.rms_px < 1e-6, "{}", c.rms_px);
        let i = c.intrinsics;
        assert!((i.alpha_u / 1100.0 - 1.0).abs() < 1e-6, "{i:?}");
        assert!((i.alpha_v / 1101.0 - 1.0).abs() < 1e-6, "{i:?}");
        assert!(
            (i.u0 - 322.0).abs() < 1e-4 && (i.v0 - 241.0).abs() < 1e-4,
            "{i:?}"
        );
        for (got, want) in f.bow_mm.iter().zip([0.4, -0.25, 0.1]) {
            assert!((got - want).abs() < 1e-5, "{:?}", f.bow_mm);
        }
        // The corners at (+-99.75, +-71.25) mm: heights from the bow.
        assert!(f.corner_heights_mm[1] > 0.3, "{:?}", f.corner_heights_mm);
    }
}

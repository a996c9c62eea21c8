//! Metric triangulation through known cameras: the linear DLT in normalised coordinates
//! (H&Z 12.2), the optimal one that minimises the pixel error through distortion (H&Z 12.5,
//! by Gauss-Newton from the linear point), the robust start's retriangulation of the points
//! whose observations disagree, the points a fit drives to a camera's centre (a degenerate
//! triangulation, left out), and the widest angle between a point's rays.

use crate::geometry::{Camera, Rigid};
use nalgebra::{DMatrix, Matrix3, Point2, Point3, Vector2, Vector3};
use rayon::prelude::*;

use super::model::{apply, corrected, corrected_pose, MetricModel, MetricObs, Predictor, GLOBALS};

/// A point (in the frame the poses map from) from its pixels in several views: the linear
/// (DLT) triangulation in normalised coordinates (H&Z 12.2); `views` holds each view's
/// cam_from_frame and pixel. `None` where a pixel cannot be unprojected or the point lies at
/// infinity.
pub fn triangulate_metric(cam: &Camera, views: &[(Rigid, [f64; 2])]) -> Option<Point3<f64>> {
    let mut a = DMatrix::<f64>::zeros(2 * views.len(), 4);
    for (k, (pose, x)) in views.iter().enumerate() {
        let n = cam.unproject(Point2::new(x[0], x[1]))?;
        let m = pose.to_homogeneous();
        for c in 0..4 {
            a[(2 * k, c)] = n.x * m[(2, c)] - m[(0, c)];
            a[(2 * k + 1, c)] = n.y * m[(2, c)] - m[(1, c)];
        }
    }
    let svd = a.svd(false, true);
    let k = svd.singular_values.imin();
    let h = svd.v_t?.row(k).into_owned();
    if h[3].abs() < 1e-12 {
        return None;
    }
    Some(Point3::new(h[0] / h[3], h[1] / h[3], h[2] / h[3]))
}

/// Gauss-Newton steps of [`triangulate_optimal`] at most; it stops earlier once a step moves
/// the point by less than [`TRIANGULATION_TOLERANCE`] of its distance from the origin.
pub(super) const TRIANGULATION_ITERATIONS: usize = 20;

pub(super) const TRIANGULATION_TOLERANCE: f64 = 1e-10;

/// The point that minimises the sum of squared pixel reprojection errors over `views` (the
/// gold standard of H&Z 12.5 for known cameras), by Gauss-Newton from the linear
/// [`triangulate_metric`]. The linear solution weighs each view by its algebraic error, which
/// depends on depth and on the distortion; this one weighs every pixel alike. `None` where the
/// linear one is, or where the point ends behind a camera.
pub fn triangulate_optimal(cam: &Camera, views: &[(Rigid, [f64; 2])]) -> Option<Point3<f64>> {
    let mut q = triangulate_metric(cam, views)?;
    for _ in 0..TRIANGULATION_ITERATIONS {
        let mut h = Matrix3::<f64>::zeros();
        let mut g = Vector3::<f64>::zeros();
        for (cam_from_frame, x) in views {
            let pr = cam.project_with_jacobian(&(cam_from_frame * q))?;
            let r = Vector2::new(pr.pixel.x - x[0], pr.pixel.y - x[1]);
            let j = pr.d_pixel_d_point * cam_from_frame.rotation.to_rotation_matrix().matrix();
            h += j.transpose() * j;
            g += j.transpose() * r;
        }
        let step = h.cholesky()?.solve(&g);
        q -= step;
        if step.norm() <= TRIANGULATION_TOLERANCE * (1.0 + q.coords.norm()) {
            break;
        }
    }
    views
        .iter()
        .all(|(pose, _)| (pose * q).z > 0.0)
        .then_some(q)
}

/// Each point whose median reprojection error exceeds `scale` px is triangulated again from
/// its observations through the current cameras (linear, in normalised coordinates), and the
/// new position kept where its median error is lower.
pub(super) fn retriangulate(
    model: &mut MetricModel,
    obs: &[MetricObs],
    hand_from_base: &[Rigid],
    scale: f64,
) {
    let (cam, x) = apply(model, &[0.0; GLOBALS]);
    let mut by_point: Vec<Vec<&MetricObs>> = vec![Vec::new(); model.points.len()];
    for ob in obs {
        by_point[ob.point].push(ob);
    }
    let poses: Vec<Rigid> = hand_from_base
        .iter()
        .zip(&model.pose_corrections)
        .map(|(h, c)| x * corrected(h, c, &[0.0; 6]))
        .collect();
    let median_error = |q: &Point3<f64>, list: &[&MetricObs]| -> f64 {
        let mut e: Vec<f64> = list
            .iter()
            .map(|ob| {
                cam.project(&(poses[ob.view] * q))
                    .map(|p| ((p.x - ob.x[0]).powi(2) + (p.y - ob.x[1]).powi(2)).sqrt())
                    .unwrap_or(f64::INFINITY)
            })
            .collect();
        e.sort_by(|a, b| a.total_cmp(b));
        e.get(e.len() / 2).copied().unwrap_or(f64::INFINITY)
    };
    let updates: Vec<Option<Point3<f64>>> = by_point
        .par_iter()
        .enumerate()
        .map(|(j, list)| {
            if list.len() < 2 {
                return None;
            }
            let now = median_error(&model.points[j], list);
            if now <= scale {
                return None;
            }
            let views: Vec<(Rigid, [f64; 2])> =
                list.iter().map(|ob| (poses[ob.view], ob.x)).collect();
            let q = triangulate_metric(&cam, &views)?;
            (median_error(&q, list) < now).then_some(q)
        })
        .collect();
    for (p, u) in model.points.iter_mut().zip(updates) {
        if let Some(q) = u {
            *p = q;
        }
    }
}

/// A point nearer a camera that sees it than this share of the view's median depth is left
/// out of the fit. No focused camera images such a point (it lies far inside the near limit
/// of the depth of field of a lens focused on the scene), and a point there is a degenerate
/// triangulation rather than the scene: a track whose features sit at the epipoles of one
/// view in the others (where the rays have no parallax) is explained by a point at that
/// view's centre, where its own observation is matched by any direction. Its image moves by
/// f / Z px per mm of the camera's motion, so at a fraction of a millimetre from the centre
/// it outweighs every other observation of the hand-eye translation (on CS_synthetic_1, one
/// observation 0.15 mm from its camera carried all but 1e-6 of that translation's
/// information and made its standard deviation 1e-5 mm with the poses held).
pub const MIN_DEPTH_SHARE: f64 = 0.01;

/// The points of `obs` nearer a camera that sees them than [`MIN_DEPTH_SHARE`] of that
/// view's median depth (sorted).
pub(super) fn near_camera(predictor: &Predictor, obs: &[MetricObs]) -> Vec<usize> {
    let depths: Vec<f64> = obs.iter().map(|ob| predictor.depth(ob)).collect();
    let mut by_view: Vec<Vec<f64>> = vec![Vec::new(); predictor.hand_from_base.len()];
    for (ob, &z) in obs.iter().zip(&depths) {
        if z > 0.0 {
            by_view[ob.view].push(z);
        }
    }
    let median: Vec<f64> = by_view
        .iter_mut()
        .map(|z| {
            z.sort_by(f64::total_cmp);
            z.get(z.len() / 2).copied().unwrap_or(0.0)
        })
        .collect();
    let mut near: Vec<usize> = obs
        .iter()
        .zip(&depths)
        .filter(|(ob, &z)| z > 0.0 && z < MIN_DEPTH_SHARE * median[ob.view])
        .map(|(ob, _)| ob.point)
        .collect();
    near.sort_unstable();
    near.dedup();
    near
}

/// Per point of `model`, the largest angle (deg) between two of its rays in `obs`: from the
/// point to the centres of the cameras that observe it (their poses corrected), H&Z 12.6's
/// measure of how well the rays fix it. 0 for a point seen from one centre.
pub fn triangulation_angles_deg(
    model: &MetricModel,
    obs: &[MetricObs],
    hand_from_base: &[Rigid],
) -> Vec<f64> {
    let centres: Vec<Point3<f64>> = (0..hand_from_base.len())
        .map(|v| {
            let hand_from_base = match model.pose_corrections.get(v) {
                Some(c) => corrected_pose(&hand_from_base[v], c),
                None => hand_from_base[v],
            };
            let cam_from_base = model.cam_from_hand * hand_from_base;
            Point3::from(cam_from_base.inverse().translation.vector)
        })
        .collect();
    let mut rays: Vec<Vec<Vector3<f64>>> = vec![Vec::new(); model.points.len()];
    for ob in obs {
        if let Some(ray) = (centres[ob.view] - model.points[ob.point]).try_normalize(0.0) {
            rays[ob.point].push(ray);
        }
    }
    rays.iter()
        .map(|r| {
            // The smallest cosine over all pairs is the widest angle.
            let mut min_cos = 1.0f64;
            for (i, a) in r.iter().enumerate() {
                for b in &r[i + 1..] {
                    min_cos = min_cos.min(a.dot(b));
                }
            }
            min_cos.clamp(-1.0, 1.0).acos().to_degrees()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::testing::*;

    /// The optimal triangulation returns the point from exact pixels, through distortion and
    /// skew, and from noisy ones a point that reprojects no worse than the linear one.
    #[test]
    fn the_optimal_triangulation_minimises_the_pixel_error() {
        let cam = Camera {
            width: 640,
            height: 480,
            intrinsics: Intrinsics {
                alpha_u: 800.0,
                alpha_v: 790.0,
                skew: 2.0,
                u0: 320.0,
                v0: 240.0,
            },
            distortion: Distortion {
                k1: -0.25,
                k2: 0.1,
                p1: 0.001,
                p2: -0.0005,
                k3: 0.0,
            },
        };
        let truth = Point3::new(120.0, -80.0, 40.0);
        let poses: Vec<Rigid> = (0..5)
            .map(|k| {
                let a = 0.15 * k as f64;
                rigid(
                    Rotation3::from_scaled_axis(Vector3::new(0.05 * a, -a, 0.02)),
                    Vector3::new(-100.0 + 60.0 * k as f64, 30.0, 900.0 + 40.0 * k as f64),
                )
            })
            .collect();
        let pixels: Vec<[f64; 2]> = poses
            .iter()
            .map(|p| {
                let q = cam.project(&(p * truth)).unwrap_or_else(|| unreachable!());
                [q.x, q.y]
            })
            .collect();
        let exact: Vec<(Rigid, [f64; 2])> =
            poses.iter().copied().zip(pixels.iter().copied()).collect();
        let q = triangulate_optimal(&cam, &exact).unwrap_or_else(|| unreachable!());
        assert!((q - truth).norm() < 1e-6, "{q} against {truth}");
        let noisy: Vec<(Rigid, [f64; 2])> = exact
            .iter()
            .enumerate()
            .map(|(k, (p, x))| {
                (
                    *p,
                    [
                        x[0] + [0.9, -1.2, 0.4, 1.5, -0.7][k],
                        x[1] - [0.3, 1.1, -1.4, 0.2, 0.8][k],
                    ],
                )
            })
            .collect();
        let sq = |q: &Point3<f64>| -> f64 {
            noisy
                .iter()
                .map(|(p, x)| {
                    let r = cam.project(&(p * q)).unwrap_or_else(|| unreachable!());
                    (r.x - x[0]).powi(2) + (r.y - x[1]).powi(2)
                })
                .sum()
        };
        let linear = triangulate_metric(&cam, &noisy).unwrap_or_else(|| unreachable!());
        let optimal = triangulate_optimal(&cam, &noisy).unwrap_or_else(|| unreachable!());
        assert!(
            sq(&optimal) <= sq(&linear),
            "{} against {}",
            sq(&optimal),
            sq(&linear)
        );
        // At the minimum, a small move in any direction costs more.
        for d in [Vector3::x(), Vector3::y(), Vector3::z()] {
            assert!(sq(&(optimal + 0.05 * d)) > sq(&optimal));
            assert!(sq(&(optimal - 0.05 * d)) > sq(&optimal));
        }
    }

    #[test]
    fn triangulation_angles_are_the_widest_pair_of_rays() {
        // Cameras at the hand (identity hand-eye) with centres (0,0,0), (100,0,0) and again
        // (0,0,0): hand_from_base translates by minus the centre.
        let at = |x: f64| rigid(Rotation3::identity(), Vector3::new(-x, 0.0, 0.0));
        let model = MetricModel {
            intrinsics: Intrinsics {
                alpha_u: 1000.0,
                alpha_v: 1000.0,
                skew: 0.0,
                u0: 320.0,
                v0: 240.0,
            },
            distortion: Distortion::default(),
            cam_from_hand: Rigid::identity(),
            points: vec![
                Point3::new(50.0, 0.0, 50.0),
                Point3::new(50.0, 0.0, 1e5),
                Point3::new(0.0, 0.0, 10.0),
            ],
            pose_corrections: vec![[0.0; 6]; 3],
        };
        let ob = |view, point| MetricObs {
            view,
            point,
            x: [0.0; 2],
        };
        let obs = [ob(0, 0), ob(1, 0), ob(2, 0), ob(0, 1), ob(1, 1), ob(2, 2)];
        let a = triangulation_angles_deg(&model, &obs, &[at(0.0), at(100.0), at(0.0)]);
        // Rays of 45 deg either side of the normal; 100 mm seen from 100 m: 0.057 deg; a
        // point seen once: 0.
        assert!((a[0] - 90.0).abs() < 1e-9, "{a:?}");
        assert!(
            (a[1] - (100.0f64 / 1e5).atan().to_degrees()).abs() < 1e-6,
            "{a:?}"
        );
        assert_eq!(a[2], 0.0);
        assert!(a[1] < HOLDOUT_MIN_TRIANGULATION_DEG);
    }
}

//! Projective reconstruction (the paper's section 2, eq. 3): cameras N_i (3x4) and points S_j
//! (homogeneous 4-vectors) with p_ij ~ N_i S_j, determined up to a 4x4 homography.
//!
//! - [`two_view`]: canonical cameras from F, P1 = [I | 0], P2 = [[e']x F | e'] (H&Z result
//!   9.14), e' the left epipole (F^T e' = 0).
//! - [`triangulate`]: the linear (DLT) point from two or more views (H&Z 12.2), refined by
//!   Gauss-Newton on the reprojection error in the point's tangent space.
//! - [`ResectionEstimator`]: a camera from six or more 2-D/projective-3-D correspondences by
//!   the normalised DLT (H&Z 7.1), for the generic RANSAC.
//! - [`bundle`]: the projective bundle adjustment (the paper's error function), with a radial
//!   distortion shared by all views ([`distortion`]).

pub mod bundle;
pub mod distortion;
pub mod init;
pub mod mapper;

use nalgebra::{DMatrix, Matrix3, Matrix3x4, Matrix4, Vector3, Vector4};

use crate::estimators::normalize::{apply, hartley};
use crate::estimators::Estimator;
use crate::geometry::tangent_basis;

pub use crate::tracks::{Track, TrackObs};

/// Projects a homogeneous point; `None` at infinity in the image.
pub fn project(p: &Matrix3x4<f64>, s: &Vector4<f64>) -> Option<[f64; 2]> {
    let x = p * s;
    (x.z.abs() > 1e-300).then(|| [x.x / x.z, x.y / x.z])
}

pub use crate::geometry::rotation::skew;

/// Canonical cameras of a fundamental matrix F (x2^T F x1 = 0): P1 = [I | 0],
/// P2 = [[e']x F | e'] with F^T e' = 0 (H&Z result 9.14).
pub fn two_view(f: &Matrix3<f64>) -> (Matrix3x4<f64>, Matrix3x4<f64>) {
    let svd = f.transpose().svd(false, true);
    let e = match svd.v_t {
        Some(v_t) => {
            let k = svd.singular_values.imin();
            Vector3::new(v_t[(k, 0)], v_t[(k, 1)], v_t[(k, 2)])
        }
        None => Vector3::z(),
    };
    let a = skew(&e) * f;
    let mut p2 = Matrix3x4::zeros();
    p2.fixed_view_mut::<3, 3>(0, 0).copy_from(&a);
    p2.set_column(3, &e);
    (Matrix3x4::identity(), p2 / p2.norm())
}

/// The linear (DLT) triangulation of a point seen by `cams` at `obs` (H&Z 12.2), with
/// Hartley-style conditioning of each row; unit norm.
pub fn triangulate_linear(cams: &[&Matrix3x4<f64>], obs: &[[f64; 2]]) -> Option<Vector4<f64>> {
    if cams.len() < 2 {
        return None;
    }
    let mut a = DMatrix::zeros((2 * cams.len()).max(4), 4);
    for (k, (p, x)) in cams.iter().zip(obs).enumerate() {
        let r0 = p.row(2) * x[0] - p.row(0);
        let r1 = p.row(2) * x[1] - p.row(1);
        let (n0, n1) = (r0.norm().max(1e-300), r1.norm().max(1e-300));
        for c in 0..4 {
            a[(2 * k, c)] = r0[c] / n0;
            a[(2 * k + 1, c)] = r1[c] / n1;
        }
    }
    let svd = a.svd(false, true);
    let v_t = svd.v_t?;
    let k = svd.singular_values.imin();
    let s = Vector4::new(v_t[(k, 0)], v_t[(k, 1)], v_t[(k, 2)], v_t[(k, 3)]);
    Some(s / s.norm())
}

/// Squared reprojection errors of a point in each view.
pub fn reprojection_errors(
    cams: &[&Matrix3x4<f64>],
    obs: &[[f64; 2]],
    s: &Vector4<f64>,
) -> Vec<f64> {
    cams.iter()
        .zip(obs)
        .map(|(p, x)| match project(p, s) {
            Some(q) => (q[0] - x[0]).powi(2) + (q[1] - x[1]).powi(2),
            None => f64::INFINITY,
        })
        .collect()
}

/// Linear triangulation refined by Gauss-Newton on the reprojection error (the point moves in
/// its 3-D tangent space, so its scale never drifts).
pub fn triangulate(cams: &[&Matrix3x4<f64>], obs: &[[f64; 2]]) -> Option<Vector4<f64>> {
    let mut s = triangulate_linear(cams, obs)?;
    let mut cost: f64 = reprojection_errors(cams, obs, &s).iter().sum();
    for _ in 0..10 {
        let b: nalgebra::SMatrix<f64, 4, 3> = tangent_basis(&s);
        let mut jtj = nalgebra::Matrix3::zeros();
        let mut jtr = nalgebra::Vector3::zeros();
        for (p, x) in cams.iter().zip(obs) {
            let h = *p * s;
            if h.z.abs() < 1e-300 {
                return Some(s);
            }
            let (u, v) = (h.x / h.z, h.y / h.z);
            let du = (p.row(0) - p.row(2) * u) / h.z;
            let dv = (p.row(1) - p.row(2) * v) / h.z;
            let ju = du * b;
            let jv = dv * b;
            let (ru, rv) = (u - x[0], v - x[1]);
            jtj += ju.transpose() * ju + jv.transpose() * jv;
            jtr += ju.transpose() * ru + jv.transpose() * rv;
        }
        let Some(step) = jtj.try_inverse().map(|m| m * jtr) else {
            break;
        };
        let cand = s - b * step;
        let cand = cand / cand.norm();
        let c: f64 = reprojection_errors(cams, obs, &cand).iter().sum();
        if c < cost {
            let done = (cost - c) < 1e-12 * cost.max(1e-300);
            s = cand;
            cost = c;
            if done {
                break;
            }
        } else {
            break;
        }
    }
    Some(s)
}

/// A 2-D observation of a projective 3-D point.
#[derive(Debug, Clone, Copy)]
pub struct Observation2d3d {
    pub x: [f64; 2],
    pub s: Vector4<f64>,
}

/// The squared reprojection error of a 2-D / 3-D correspondence under camera `p`, px^2
/// (infinite at the camera's plane): the resection's residual.
pub fn resection_residual(p: &Matrix3x4<f64>, d: &Observation2d3d) -> f64 {
    match project(p, &d.s) {
        Some(q) => (q[0] - d.x[0]).powi(2) + (q[1] - d.x[1]).powi(2),
        None => f64::INFINITY,
    }
}

/// [`refine_camera`]'s least squares: the reprojection error of the used correspondences over
/// the 12 entries of P, kept at unit norm.
struct CameraRefinement<'a> {
    used: Vec<&'a Observation2d3d>,
}

impl crate::optim::Problem for CameraRefinement<'_> {
    type State = Matrix3x4<f64>;
    type Normal = crate::optim::DenseNormal;
    type Step = nalgebra::DVector<f64>;

    fn cost(&self, p: &Matrix3x4<f64>) -> f64 {
        self.used
            .iter()
            .map(|o| resection_residual(p, o).min(1e12))
            .sum()
    }

    fn linearise(&self, p: &Matrix3x4<f64>) -> crate::optim::DenseNormal {
        let mut h = nalgebra::SMatrix::<f64, 12, 12>::zeros();
        let mut g = nalgebra::SVector::<f64, 12>::zeros();
        for o in &self.used {
            let q = p * o.s;
            if q.z.abs() < 1e-300 {
                continue;
            }
            let (u, v) = (q.x / q.z, q.y / q.z);
            let (ru, rv) = (u - o.x[0], v - o.x[1]);
            // Rows of d(u, v) / d(P) over P's rows (0, 1, 2), entries row-major.
            let mut ju = nalgebra::SVector::<f64, 12>::zeros();
            let mut jv = nalgebra::SVector::<f64, 12>::zeros();
            for k in 0..4 {
                ju[k] = o.s[k] / q.z;
                jv[4 + k] = o.s[k] / q.z;
                ju[8 + k] = -u * o.s[k] / q.z;
                jv[8 + k] = -v * o.s[k] / q.z;
            }
            h += ju * ju.transpose() + jv * jv.transpose();
            g += ju * ru + jv * rv;
        }
        crate::optim::DenseNormal {
            jtj: nalgebra::DMatrix::from_column_slice(12, 12, h.as_slice()),
            jtr: nalgebra::DVector::from_column_slice(g.as_slice()),
        }
    }

    fn solve(&self, n: &crate::optim::DenseNormal, lambda: f64) -> Option<nalgebra::DVector<f64>> {
        crate::optim::solve_dense(n, lambda)
    }

    fn apply(&self, p: &Matrix3x4<f64>, step: &nalgebra::DVector<f64>) -> Matrix3x4<f64> {
        let mut trial = *p;
        for r in 0..3 {
            for k in 0..4 {
                trial[(r, k)] += step[4 * r + k];
            }
        }
        trial / trial.norm()
    }
}

/// LM iterations of [`refine_camera`].
pub const CAMERA_REFINE_ITERATIONS: usize = 10;

/// A resected camera refined alone (motion-only adjustment, the points held): Levenberg-
/// Marquardt on the reprojection error over the 12 entries of P (its scale, the one direction
/// the error does not see, is held by the damping), using the correspondences within `gate_px`
/// of the start (the resection's inliers). The DLT minimises an algebraic error; judging a new
/// view by it would call a well-placed view poorly resected. Returns the start where there are
/// too few correspondences or no step improves.
pub fn refine_camera(p: &Matrix3x4<f64>, data: &[Observation2d3d], gate_px: f64) -> Matrix3x4<f64> {
    let g2 = gate_px * gate_px;
    let used: Vec<&Observation2d3d> = data
        .iter()
        .filter(|o| resection_residual(p, o) <= g2)
        .collect();
    if used.len() < 6 {
        return *p;
    }
    let problem = CameraRefinement { used };
    let options = crate::optim::Options::new(CAMERA_REFINE_ITERATIONS, 1e-10);
    let (best, _, _) = crate::optim::minimise(&problem, *p / p.norm(), &options, &mut |_| {});
    // The caller's scale: entries comparable with the other cameras'.
    best * p.norm()
}

/// Camera resection by the normalised DLT (H&Z alg. 7.1): 2-D points conditioned by Hartley's
/// similarity, 3-D points by a 4x4 similarity over their dehomogenised coordinates where
/// finite (unit vectors otherwise); the residual is the squared reprojection error in px.
pub struct ResectionEstimator {
    t2: Matrix3<f64>,
    t3: Matrix4<f64>,
}

impl ResectionEstimator {
    pub fn new(data: &[Observation2d3d]) -> Self {
        let t2 = hartley(data.iter().map(|d| d.x));
        // Centre and scale the finite points; points at (or near) infinity leave it unchanged.
        let finite: Vec<Vector3<f64>> = data
            .iter()
            .filter(|d| d.s.w.abs() > 1e-9)
            .map(|d| d.s.xyz() / d.s.w)
            .collect();
        let mut t3 = Matrix4::identity();
        if finite.len() >= 4 {
            let c = finite.iter().sum::<Vector3<f64>>() / finite.len() as f64;
            let d = finite.iter().map(|p| (p - c).norm()).sum::<f64>() / finite.len() as f64;
            let s = if d > 1e-12 { 3f64.sqrt() / d } else { 1.0 };
            t3 = Matrix4::new(
                s,
                0.0,
                0.0,
                -s * c.x,
                0.0,
                s,
                0.0,
                -s * c.y,
                0.0,
                0.0,
                s,
                -s * c.z,
                0.0,
                0.0,
                0.0,
                1.0,
            );
        }
        ResectionEstimator { t2, t3 }
    }
}

impl Estimator for ResectionEstimator {
    type Datum = Observation2d3d;
    type Model = Matrix3x4<f64>;
    const MIN_SAMPLES: usize = 6;

    fn estimate(&self, sample: &[&Observation2d3d]) -> Vec<Matrix3x4<f64>> {
        if sample.len() < 6 {
            return Vec::new();
        }
        let mut a = DMatrix::zeros((2 * sample.len()).max(12), 12);
        for (k, d) in sample.iter().enumerate() {
            let x = apply(&self.t2, d.x);
            let s = self.t3 * d.s;
            let s = s / s.norm();
            for c in 0..4 {
                // Row for u: P1.S - u P3.S = 0; for v: P2.S - v P3.S = 0.
                a[(2 * k, c)] = s[c];
                a[(2 * k, 8 + c)] = -x[0] * s[c];
                a[(2 * k + 1, 4 + c)] = s[c];
                a[(2 * k + 1, 8 + c)] = -x[1] * s[c];
            }
        }
        let svd = a.svd(false, true);
        let Some(v_t) = svd.v_t else {
            return Vec::new();
        };
        let k = svd.singular_values.imin();
        let pn = Matrix3x4::from_fn(|r, c| v_t[(k, 4 * r + c)]);
        let Some(t2inv) = self.t2.try_inverse() else {
            return Vec::new();
        };
        let p = t2inv * pn * self.t3;
        vec![p / p.norm()]
    }

    fn residuals(&self, p: &Matrix3x4<f64>, data: &[Observation2d3d], out: &mut Vec<f64>) {
        out.clear();
        out.extend(data.iter().map(|d| resection_residual(p, d)));
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub fn rnd(i: u64, k: u64) -> f64 {
        crate::util::hash::unit(i, k)
    }

    /// A random projective camera and points in front of it.
    pub fn scene(n: usize) -> (Vec<Matrix3x4<f64>>, Vec<Vector4<f64>>) {
        let cams: Vec<Matrix3x4<f64>> = (0..4)
            .map(|c| {
                let k = Matrix3::new(800.0, 0.0, 320.0, 0.0, 790.0, 240.0, 0.0, 0.0, 1.0);
                let r = nalgebra::Rotation3::from_scaled_axis(Vector3::new(
                    0.1 * c as f64,
                    -0.2 + 0.1 * c as f64,
                    0.05,
                ));
                let t = Vector3::new(-100.0 * c as f64, 30.0, 10.0 * c as f64);
                let mut rt = Matrix3x4::zeros();
                rt.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
                rt.set_column(3, &t);
                let p = k * rt;
                p / p.norm()
            })
            .collect();
        let pts = (0..n)
            .map(|i| {
                let s = Vector4::new(
                    rnd(i as u64, 1) * 600.0 - 300.0,
                    rnd(i as u64, 2) * 400.0 - 200.0,
                    700.0 + rnd(i as u64, 3) * 600.0,
                    1.0,
                );
                s / s.norm()
            })
            .collect();
        (cams, pts)
    }

    fn same_up_to_scale<const R: usize, const C: usize>(
        a: &nalgebra::SMatrix<f64, R, C>,
        b: &nalgebra::SMatrix<f64, R, C>,
    ) -> f64 {
        let (a, b) = (a / a.norm(), b / b.norm());
        (a - b).norm().min((a + b).norm())
    }

    /// The refinement brings a disturbed camera back to the one the points were made with,
    /// and ignores a correspondence beyond its gate.
    #[test]
    fn refine_camera_recovers_a_disturbed_camera() {
        let p = Matrix3x4::new(
            800.0, 0.0, 320.0, 100.0, 0.0, 790.0, 240.0, -50.0, 0.0, 0.0, 1.0, 1000.0,
        );
        let mut data: Vec<Observation2d3d> = (0..60)
            .map(|k| {
                let s = Vector4::new(
                    rnd(k, 1) * 400.0 - 200.0,
                    rnd(k, 2) * 300.0 - 150.0,
                    rnd(k, 3) * 300.0,
                    1.0,
                );
                let x = project(&p, &s).unwrap();
                Observation2d3d { x, s }
            })
            .collect();
        data[7].x[0] += 40.0;
        let mut start = p;
        start[(0, 3)] += 2000.0;
        start[(1, 1)] *= 1.01;
        let e = |c: &Matrix3x4<f64>| -> f64 {
            data.iter()
                .skip(8)
                .map(|o| resection_residual(c, o))
                .fold(0.0, f64::max)
                .sqrt()
        };
        assert!(e(&start) > 0.5, "{}", e(&start));
        let r = refine_camera(&start, &data, 4.0);
        assert!(e(&r) < 1e-6, "{}", e(&r));
    }

    #[test]
    fn dlt_resection_recovers_the_camera() {
        let (cams, pts) = scene(30);
        let data: Vec<Observation2d3d> = pts
            .iter()
            .map(|s| Observation2d3d {
                x: project(&cams[2], s).unwrap(),
                s: *s,
            })
            .collect();
        let est = ResectionEstimator::new(&data);
        for n in [6, 30] {
            let refs: Vec<&Observation2d3d> = data[..n].iter().collect();
            let p = est.estimate(&refs)[0];
            assert!(
                same_up_to_scale(&p, &cams[2]) < 1e-9,
                "{n}: {}",
                same_up_to_scale(&p, &cams[2])
            );
        }
    }

    #[test]
    fn triangulation_recovers_the_point() {
        let (cams, pts) = scene(10);
        for s in &pts {
            let refs: Vec<&Matrix3x4<f64>> = cams.iter().collect();
            let obs: Vec<[f64; 2]> = cams.iter().map(|p| project(p, s).unwrap()).collect();
            let got = triangulate(&refs, &obs).unwrap();
            assert!(
                same_up_to_scale(&got, s) < 1e-9,
                "{}",
                same_up_to_scale(&got, s)
            );
            let got2 = triangulate_linear(&refs[..2], &obs[..2]).unwrap();
            assert!(same_up_to_scale(&got2, s) < 1e-9);
        }
    }

    #[test]
    fn canonical_cameras_reproduce_the_epipolar_geometry() {
        let (cams, pts) = scene(20);
        let corr: Vec<crate::estimators::Correspondence> = pts
            .iter()
            .map(|s| crate::estimators::Correspondence {
                x1: project(&cams[0], s).unwrap(),
                x2: project(&cams[1], s).unwrap(),
            })
            .collect();
        let est = crate::estimators::fundamental::FundamentalEstimator::new(&corr);
        let refs: Vec<_> = corr.iter().collect();
        let f = est.estimate(&refs)[0];
        let (p1, p2) = two_view(&f);
        // Points triangulated with the canonical cameras reproject exactly in both views.
        for c in &corr {
            let s = triangulate(&[&p1, &p2], &[c.x1, c.x2]).unwrap();
            let e = reprojection_errors(&[&p1, &p2], &[c.x1, c.x2], &s);
            assert!(e.iter().all(|v| *v < 1e-12), "{e:?}");
        }
    }

    #[test]
    fn tangent_basis_is_orthonormal_and_orthogonal_to_x() {
        let x = nalgebra::Vector4::new(0.3, -0.5, 0.2, 0.7).normalize();
        let b: nalgebra::SMatrix<f64, 4, 3> = tangent_basis(&x);
        assert!((b.transpose() * b - nalgebra::Matrix3::identity()).norm() < 1e-12);
        assert!((b.transpose() * x).norm() < 1e-12);
        let xn = -x;
        let b: nalgebra::SMatrix<f64, 4, 3> = tangent_basis(&xn);
        assert!((b.transpose() * xn).norm() < 1e-12);
    }
}

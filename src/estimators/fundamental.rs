//! The fundamental matrix, x2^T F x1 = 0 (H&Z ch. 9 and 11).
//!
//! Points are normalised first (Hartley, H&Z 11.2): the estimator holds the similarities T1, T2
//! computed over all correspondences, solves for F^ on normalised points, and returns
//! F = T2^T F^ T1 in pixels, so residuals and thresholds are in pixels.
//! - 7 points (H&Z 11.1.2): the 2-D null space F^ = a F1 + (1 - a) F2 of the 7x9 system (exact,
//!   by elimination: [`super::nullspace`]), and the real roots of the cubic det(F^) = 0: one or
//!   three solutions.
//! - 8 or more (H&Z alg. 11.1): the least-squares null vector, then the closest rank-2 matrix.

use nalgebra::{DMatrix, Matrix3, Vector3};

use super::normalize::{apply, hartley};
use super::{Correspondence, Estimator};

pub struct FundamentalEstimator {
    t1: Matrix3<f64>,
    t2: Matrix3<f64>,
}

impl FundamentalEstimator {
    /// Builds the estimator with the normalisation of these correspondences.
    pub fn new(data: &[Correspondence]) -> Self {
        FundamentalEstimator {
            t1: hartley(data.iter().map(|c| c.x1)),
            t2: hartley(data.iter().map(|c| c.x2)),
        }
    }

    /// The rows of the normalised system A f = 0, one per correspondence.
    fn rows(&self, sample: &[&Correspondence]) -> Vec<[f64; 9]> {
        sample
            .iter()
            .map(|c| {
                let p = apply(&self.t1, c.x1);
                let q = apply(&self.t2, c.x2);
                [
                    q[0] * p[0],
                    q[0] * p[1],
                    q[0],
                    q[1] * p[0],
                    q[1] * p[1],
                    q[1],
                    p[0],
                    p[1],
                    1.0,
                ]
            })
            .collect()
    }

    fn denormalize(&self, f: &Matrix3<f64>) -> Matrix3<f64> {
        let f = self.t2.transpose() * f * self.t1;
        let n = f.norm();
        if n > 0.0 {
            f / n
        } else {
            f
        }
    }
}

fn to_matrix(v: &[f64]) -> Matrix3<f64> {
    Matrix3::new(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8])
}

/// A system's rows as a matrix of at least 9 rows (zero rows added), for the SVD.
pub(crate) fn design(rows: &[[f64; 9]]) -> DMatrix<f64> {
    let mut a = DMatrix::zeros(rows.len().max(9), 9);
    for (r, row) in rows.iter().enumerate() {
        for (k, v) in row.iter().enumerate() {
            a[(r, k)] = *v;
        }
    }
    a
}

/// The right singular vectors of the two smallest singular values of a (rows >= 9) x 9 matrix.
pub(crate) fn null_vectors(a: &DMatrix<f64>) -> Option<([f64; 9], [f64; 9])> {
    let svd = a.clone().svd(false, true);
    let v_t = svd.v_t?;
    let mut order: Vec<usize> = (0..svd.singular_values.len()).collect();
    order.sort_by(|&i, &j| svd.singular_values[i].total_cmp(&svd.singular_values[j]));
    let row = |k: usize| {
        let mut out = [0.0; 9];
        for (c, o) in out.iter_mut().enumerate() {
            *o = v_t[(order[k], c)];
        }
        out
    };
    Some((row(0), row(1)))
}

/// The closest rank-2 matrix (Frobenius), by zeroing the smallest singular value.
pub fn enforce_rank2(f: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = f.svd(true, true);
    match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => {
            let mut s = svd.singular_values;
            // nalgebra sorts singular values in descending order.
            s[2] = 0.0;
            u * Matrix3::from_diagonal(&s) * v_t
        }
        _ => *f,
    }
}

/// The real roots of a x^3 + b x^2 + c x + d.
pub fn real_cubic_roots(a: f64, b: f64, c: f64, d: f64) -> Vec<f64> {
    if a.abs() < 1e-14 * (b.abs() + c.abs() + d.abs()).max(1e-300) {
        // Quadratic (or lower).
        if b.abs() < 1e-300 {
            return if c.abs() > 1e-300 {
                vec![-d / c]
            } else {
                vec![]
            };
        }
        let disc = c * c - 4.0 * b * d;
        if disc < 0.0 {
            return vec![];
        }
        let s = disc.sqrt();
        return vec![(-c + s) / (2.0 * b), (-c - s) / (2.0 * b)];
    }
    let (b, c, d) = (b / a, c / a, d / a);
    // Depressed cubic t^3 + p t + q with x = t - b/3.
    let p = c - b * b / 3.0;
    let q = 2.0 * b * b * b / 27.0 - b * c / 3.0 + d;
    let shift = -b / 3.0;
    let disc = q * q / 4.0 + p * p * p / 27.0;
    let mut roots = if disc > 0.0 {
        let s = disc.sqrt();
        vec![(-q / 2.0 + s).cbrt() + (-q / 2.0 - s).cbrt() + shift]
    } else {
        // Three real roots (trigonometric form).
        let r = (-p / 3.0).sqrt();
        let phi = if r > 0.0 {
            (-q / (2.0 * r * r * r)).clamp(-1.0, 1.0).acos()
        } else {
            0.0
        };
        (0..3)
            .map(|k| 2.0 * r * ((phi + 2.0 * std::f64::consts::PI * k as f64) / 3.0).cos() + shift)
            .collect()
    };
    // One Newton step each polishes the closed form.
    for x in roots.iter_mut() {
        let f = ((*x + b) * *x + c) * *x + d;
        let df = (3.0 * *x + 2.0 * b) * *x + c;
        if df.abs() > 1e-300 {
            *x -= f / df;
        }
    }
    roots
}

impl Estimator for FundamentalEstimator {
    type Datum = Correspondence;
    type Model = Matrix3<f64>;
    const MIN_SAMPLES: usize = 7;

    fn estimate(&self, sample: &[&Correspondence]) -> Vec<Matrix3<f64>> {
        if sample.len() < 7 {
            return Vec::new();
        }
        let rows = self.rows(sample);
        if sample.len() > 7 {
            let Some((v1, _)) = null_vectors(&design(&rows)) else {
                return Vec::new();
            };
            return vec![self.denormalize(&enforce_rank2(&to_matrix(&v1)))];
        }
        // The minimal sample's null space is exact (see [`super::nullspace`]).
        let Some(basis) = super::nullspace::null_space(&rows, 7) else {
            return Vec::new();
        };
        let (v1, v2) = (basis[0], basis[1]);
        let (f1, f2) = (to_matrix(&v1), to_matrix(&v2));
        // det(l F1 + (1 - l) F2) is a cubic in l: fit it exactly from four values.
        let det = |l: f64| (f1 * l + f2 * (1.0 - l)).determinant();
        let (d0, d1, dm1, d2) = (det(0.0), det(1.0), det(-1.0), det(2.0));
        let c0 = d0;
        let c2 = (d1 + dm1) / 2.0 - c0;
        let c3 = (d2 - 2.0 * d1 + c0 - 2.0 * c2) / 6.0;
        let c1 = d1 - c0 - c2 - c3;
        real_cubic_roots(c3, c2, c1, c0)
            .into_iter()
            .map(|l| self.denormalize(&(f1 * l + f2 * (1.0 - l))))
            .collect()
    }

    fn residuals(&self, f: &Matrix3<f64>, data: &[Correspondence], out: &mut Vec<f64>) {
        out.clear();
        out.extend(data.iter().map(|c| sampson(f, c)));
    }
}

/// Squared Sampson distance of a correspondence to F (H&Z eq. 11.9), pixels^2.
pub fn sampson(f: &Matrix3<f64>, c: &Correspondence) -> f64 {
    let x1 = Vector3::new(c.x1[0], c.x1[1], 1.0);
    let x2 = Vector3::new(c.x2[0], c.x2[1], 1.0);
    let fx1 = f * x1;
    let ftx2 = f.transpose() * x2;
    let e = x2.dot(&fx1);
    let d = fx1.x * fx1.x + fx1.y * fx1.y + ftx2.x * ftx2.x + ftx2.y * ftx2.y;
    if d > 0.0 {
        e * e / d
    } else {
        f64::INFINITY
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nalgebra::{Matrix3x4, Point3, Rotation3};

    pub(crate) fn two_views(n: usize) -> (Vec<Correspondence>, Matrix3<f64>) {
        let k = Matrix3::new(800.0, 0.0, 320.0, 0.0, 780.0, 240.0, 0.0, 0.0, 1.0);
        let r = Rotation3::from_scaled_axis(Vector3::new(0.1, -0.25, 0.05));
        let t = Vector3::new(-120.0, 20.0, 15.0);
        let p1 = k * Matrix3x4::identity();
        let mut rt = Matrix3x4::zeros();
        rt.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        rt.set_column(3, &t);
        let p2 = k * rt;
        let mut data = Vec::new();
        for i in 0..n {
            let u = |k: u64| crate::util::hash::unit(i as u64, k);
            let x = Point3::new(
                u(1) * 400.0 - 200.0,
                u(2) * 300.0 - 150.0,
                600.0 + u(3) * 500.0,
            );
            let h = x.to_homogeneous();
            let a = p1 * h;
            let b = p2 * h;
            data.push(Correspondence {
                x1: [a.x / a.z, a.y / a.z],
                x2: [b.x / b.z, b.y / b.z],
            });
        }
        // F = K^-T [t]x R K^-1 (H&Z eq. 9.12).
        let kinv = k.try_inverse().unwrap();
        let tx = Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0);
        let f = kinv.transpose() * tx * r.matrix() * kinv;
        (data, f / f.norm())
    }

    fn same_up_to_sign(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
        let (a, b) = (a / a.norm(), b / b.norm());
        (a - b).norm().min((a + b).norm())
    }

    #[test]
    fn eight_point_recovers_f_exactly() {
        let (data, f) = two_views(40);
        let est = FundamentalEstimator::new(&data);
        let refs: Vec<&Correspondence> = data.iter().collect();
        let got = est.estimate(&refs);
        assert_eq!(got.len(), 1);
        assert!(
            same_up_to_sign(&got[0], &f) < 1e-9,
            "{}",
            same_up_to_sign(&got[0], &f)
        );
        let mut r = Vec::new();
        est.residuals(&got[0], &data, &mut r);
        assert!(r.iter().all(|v| *v < 1e-16));
    }

    #[test]
    fn seven_point_has_the_true_f_among_its_solutions() {
        let (data, f) = two_views(7);
        let est = FundamentalEstimator::new(&data);
        let refs: Vec<&Correspondence> = data.iter().collect();
        let sols = est.estimate(&refs);
        assert!(!sols.is_empty() && sols.len() <= 3);
        let best = sols
            .iter()
            .map(|s| same_up_to_sign(s, &f))
            .fold(f64::INFINITY, f64::min);
        assert!(best < 1e-9, "{best}");
    }

    #[test]
    fn cubic_roots() {
        let mut r = real_cubic_roots(1.0, -6.0, 11.0, -6.0);
        r.sort_by(f64::total_cmp);
        assert!(
            (r[0] - 1.0).abs() < 1e-12 && (r[1] - 2.0).abs() < 1e-12 && (r[2] - 3.0).abs() < 1e-12
        );
        let r = real_cubic_roots(1.0, 0.0, 1.0, -2.0);
        assert_eq!(r.len(), 1);
        assert!((r[0] - 1.0).abs() < 1e-12);
    }
}

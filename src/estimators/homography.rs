//! The homography x2 ~ H x1 (H&Z ch. 4): normalised DLT from 4 or more correspondences
//! (H&Z alg. 4.2; from exactly 4 the null vector is exact, by elimination: [`super::nullspace`]),
//! residual the symmetric squared transfer error
//! (|x2 - H x1|^2 + |x1 - H^-1 x2|^2) / 2. The matcher uses it to find pairs that a plane or a
//! pure rotation explains as well as the epipolar geometry does.

use nalgebra::Matrix3;

use super::normalize::{apply, hartley};
use super::{Correspondence, Estimator};

pub struct HomographyEstimator {
    t1: Matrix3<f64>,
    t2: Matrix3<f64>,
}

impl HomographyEstimator {
    pub fn new(data: &[Correspondence]) -> Self {
        HomographyEstimator {
            t1: hartley(data.iter().map(|c| c.x1)),
            t2: hartley(data.iter().map(|c| c.x2)),
        }
    }
}

impl Estimator for HomographyEstimator {
    type Datum = Correspondence;
    /// (H, H^-1).
    type Model = (Matrix3<f64>, Matrix3<f64>);
    const MIN_SAMPLES: usize = 4;

    fn estimate(&self, sample: &[&Correspondence]) -> Vec<Self::Model> {
        if sample.len() < 4 {
            return Vec::new();
        }
        let mut rows: Vec<[f64; 9]> = Vec::with_capacity(2 * sample.len());
        for c in sample {
            let p = apply(&self.t1, c.x1);
            let q = apply(&self.t2, c.x2);
            rows.push([
                0.0,
                0.0,
                0.0,
                -p[0],
                -p[1],
                -1.0,
                q[1] * p[0],
                q[1] * p[1],
                q[1],
            ]);
            rows.push([
                p[0],
                p[1],
                1.0,
                0.0,
                0.0,
                0.0,
                -q[0] * p[0],
                -q[0] * p[1],
                -q[0],
            ]);
        }
        let h = if sample.len() == Self::MIN_SAMPLES {
            // Exact for a minimal sample (see [`super::nullspace`]).
            let Some(basis) = super::nullspace::null_space(&rows, 8) else {
                return Vec::new();
            };
            basis[0]
        } else {
            let a = super::fundamental::design(&rows);
            let Some((h, _)) = super::fundamental::null_vectors(&a) else {
                return Vec::new();
            };
            h
        };
        let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
        let Some(t2inv) = self.t2.try_inverse() else {
            return Vec::new();
        };
        let hm = t2inv * hn * self.t1;
        match hm.try_inverse() {
            Some(inv) => vec![(hm / hm.norm(), inv / inv.norm())],
            None => Vec::new(),
        }
    }

    fn residuals(&self, (h, hinv): &Self::Model, data: &[Correspondence], out: &mut Vec<f64>) {
        out.clear();
        out.extend(data.iter().map(|c| {
            let f = apply(h, c.x1);
            let b = apply(hinv, c.x2);
            let e = ((f[0] - c.x2[0]).powi(2)
                + (f[1] - c.x2[1]).powi(2)
                + (b[0] - c.x1[0]).powi(2)
                + (b[1] - c.x1[1]).powi(2))
                / 2.0;
            if e.is_finite() {
                e
            } else {
                f64::INFINITY
            }
        }));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dlt_recovers_h_exactly() {
        let h = Matrix3::new(1.1, 0.05, 12.0, -0.03, 0.95, -7.0, 1e-4, -2e-4, 1.0);
        let data: Vec<Correspondence> = (0..12)
            .map(|i| {
                let p = [
                    (i * i * 53 % 640) as f64,
                    (i * 37 % 480) as f64 + (i % 3) as f64 * 70.0,
                ];
                Correspondence {
                    x1: p,
                    x2: apply(&h, p),
                }
            })
            .collect();
        let est = HomographyEstimator::new(&data);
        for n in [4, 12] {
            let refs: Vec<&Correspondence> = data[..n].iter().collect();
            let (got, _) = est.estimate(&refs)[0];
            let (a, b) = (got / got[(2, 2)], h / h[(2, 2)]);
            assert!((a - b).abs().max() < 1e-9, "{n}: {}", (a - b).abs().max());
        }
    }
}

//! Hartley's normalisation (H&Z section 4.4.4): translate points to their centroid and scale
//! them so the mean distance from it is sqrt(2), which makes the DLT systems well conditioned.

use nalgebra::Matrix3;

/// The similarity T with T x the normalised point, for the given points.
pub fn hartley(points: impl Iterator<Item = [f64; 2]> + Clone) -> Matrix3<f64> {
    let n = points.clone().count().max(1) as f64;
    let (mut cx, mut cy) = (0.0, 0.0);
    for p in points.clone() {
        cx += p[0];
        cy += p[1];
    }
    cx /= n;
    cy /= n;
    let mean_dist = points
        .map(|p| ((p[0] - cx).powi(2) + (p[1] - cy).powi(2)).sqrt())
        .sum::<f64>()
        / n;
    let s = if mean_dist > 1e-12 {
        std::f64::consts::SQRT_2 / mean_dist
    } else {
        1.0
    };
    Matrix3::new(s, 0.0, -s * cx, 0.0, s, -s * cy, 0.0, 0.0, 1.0)
}

/// Applies a 3x3 transform to an inhomogeneous point.
pub fn apply(t: &Matrix3<f64>, p: [f64; 2]) -> [f64; 2] {
    let w = t[(2, 0)] * p[0] + t[(2, 1)] * p[1] + t[(2, 2)];
    [
        (t[(0, 0)] * p[0] + t[(0, 1)] * p[1] + t[(0, 2)]) / w,
        (t[(1, 0)] * p[0] + t[(1, 1)] * p[1] + t[(1, 2)]) / w,
    ]
}

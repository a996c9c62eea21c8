//! The radial distortion of the projective bundle adjustment: one model shared by all views,
//! an image-space map that does not depend on the projective frame. It corrects a measured
//! (distorted) point x_d about the image centre c:
//!   x_u = c + (x_d - c) (1 + k1 r^2 + k2 r^4),   r = |x_d - c| / s,
//! with s the larger image side, so k1 and k2 are of order 0.1 for ordinary lenses (barrel
//! distortion gives k1 > 0 here: the measured points lie too close to the centre). Being the
//! inverse direction of OpenCV's model, the metric stage converts it (they agree to first order:
//! k1 here ~ -k1_OpenCV (f/s)^2).

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

use crate::geometry::{Distortion, Intrinsics};

/// Grid of image points (per side) on which the model is converted to OpenCV's.
const CONVERSION_GRID: usize = 16;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RadialDistortion {
    pub k1: f64,
    pub k2: f64,
    pub center: [f64; 2],
    pub scale: f64,
}

impl RadialDistortion {
    /// No distortion, for images of the given size.
    pub fn none(width: u32, height: u32) -> Self {
        RadialDistortion {
            k1: 0.0,
            k2: 0.0,
            center: [(width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0],
            scale: width.max(height) as f64,
        }
    }

    /// The corrected point.
    pub fn undistort(&self, p: [f64; 2]) -> [f64; 2] {
        let (dx, dy) = (p[0] - self.center[0], p[1] - self.center[1]);
        let r2 = (dx * dx + dy * dy) / (self.scale * self.scale);
        let f = 1.0 + r2 * (self.k1 + r2 * self.k2);
        [self.center[0] + dx * f, self.center[1] + dy * f]
    }

    /// d x_u / d (k1, k2): columns k1, k2 of the 2x2 Jacobian.
    pub fn jacobian(&self, p: [f64; 2]) -> [[f64; 2]; 2] {
        let (dx, dy) = (p[0] - self.center[0], p[1] - self.center[1]);
        let r2 = (dx * dx + dy * dy) / (self.scale * self.scale);
        [[dx * r2, dx * r2 * r2], [dy * r2, dy * r2 * r2]]
    }

    /// The largest correction over the image, px (what the model "found").
    pub fn max_correction_px(&self, width: u32, height: u32) -> f64 {
        let corners = [
            [0.0, 0.0],
            [width as f64 - 1.0, 0.0],
            [0.0, height as f64 - 1.0],
            [width as f64 - 1.0, height as f64 - 1.0],
        ];
        corners
            .iter()
            .map(|c| {
                let u = self.undistort(*c);
                ((u[0] - c[0]).powi(2) + (u[1] - c[1]).powi(2)).sqrt()
            })
            .fold(0.0, f64::max)
    }

    /// OpenCV's k1, k2 that best reproduce this correction for a camera with intrinsics `k`,
    /// the start of the metric fit. OpenCV maps ideal normalised points to distorted ones,
    /// n_d = n_u (1 + k1 r^2 + k2 r^4) with r = |n_u|; on a grid over the image, n_d and
    /// n_u = K^-1 undistort(x_d) give a linear least-squares problem in (k1, k2). The two models
    /// differ in centre (image centre here, principal point there), which the fit absorbs.
    pub fn to_opencv(&self, k: &Intrinsics, width: u32, height: u32) -> Distortion {
        let mut ata = Matrix2::<f64>::zeros();
        let mut atb = Vector2::<f64>::zeros();
        for i in 0..CONVERSION_GRID {
            for j in 0..CONVERSION_GRID {
                let xd = [
                    (width as f64 - 1.0) * i as f64 / (CONVERSION_GRID - 1) as f64,
                    (height as f64 - 1.0) * j as f64 / (CONVERSION_GRID - 1) as f64,
                ];
                let xu = self.undistort(xd);
                let nd = k.to_normalised(nalgebra::Point2::new(xd[0], xd[1]));
                let nu = k.to_normalised(nalgebra::Point2::new(xu[0], xu[1]));
                let r2 = nu.norm_squared();
                for d in 0..2 {
                    let a = Vector2::new(nu[d] * r2, nu[d] * r2 * r2);
                    ata += a * a.transpose();
                    atb += a * (nd[d] - nu[d]);
                }
            }
        }
        let (k1, k2) = match ata.try_inverse() {
            Some(inv) => {
                let x = inv * atb;
                (x[0], x[1])
            }
            None => (0.0, 0.0),
        };
        Distortion {
            k1,
            k2,
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn converts_to_opencv_within_a_tenth_of_a_pixel() {
        // An OpenCV lens like tabb1's, and the projective model fitted to its inverse.
        let k = Intrinsics {
            alpha_u: 1070.0,
            alpha_v: 1072.0,
            skew: 0.0,
            u0: 322.0,
            v0: 238.0,
        };
        let cv = Distortion {
            k1: -0.23,
            k2: 0.17,
            ..Default::default()
        };
        let (w, h) = (640u32, 480u32);
        let camera = crate::geometry::Camera {
            width: w,
            height: h,
            intrinsics: k,
            distortion: cv,
        };
        // Least squares for the projective (k1, k2) on the same grid.
        let mut m = RadialDistortion::none(w, h);
        let mut ata = Matrix2::<f64>::zeros();
        let mut atb = Vector2::<f64>::zeros();
        let mut grid = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                let xd = nalgebra::Point2::new(639.0 * i as f64 / 19.0, 479.0 * j as f64 / 19.0);
                let nu = camera.unproject(xd).unwrap();
                let xu = k.to_pixel(nu);
                grid.push(([xd.x, xd.y], [xu.x, xu.y]));
                let jac = m.jacobian([xd.x, xd.y]);
                for d in 0..2 {
                    let a = Vector2::new(jac[d][0], jac[d][1]);
                    ata += a * a.transpose();
                    atb += a * ([xu.x, xu.y][d] - [xd.x, xd.y][d]);
                }
            }
        }
        let x = ata.try_inverse().unwrap() * atb;
        m.k1 = x[0];
        m.k2 = x[1];
        let back = m.to_opencv(&k, w, h);
        let camera_back = crate::geometry::Camera {
            distortion: back,
            ..camera
        };
        // The converted model maps ideal points to where the original lens puts them.
        let mut worst: f64 = 0.0;
        for (xd, _) in &grid {
            let nu = camera
                .unproject(nalgebra::Point2::new(xd[0], xd[1]))
                .unwrap();
            let p = camera_back
                .project(&nalgebra::Point3::new(nu.x, nu.y, 1.0))
                .unwrap();
            worst = worst.max((p.x - xd[0]).hypot(p.y - xd[1]));
        }
        assert!(worst < 0.1, "{worst} px; {back:?}");
        assert!((back.k1 - cv.k1).abs() < 0.03, "{back:?}");
    }
}

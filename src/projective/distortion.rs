//! The radial distortion of the projective bundle adjustment: one model shared by all views,
//! an image-space map that does not depend on the projective frame. It corrects a measured
//! (distorted) point x_d about the image centre c:
//!   x_u = c + (x_d - c) (1 + k1 r^2 + k2 r^4),   r = |x_d - c| / s,
//! with s the larger image side, so k1 and k2 are of order 0.1 for ordinary lenses (barrel
//! distortion gives k1 > 0 here: the measured points lie too close to the centre). Being the
//! inverse direction of OpenCV's model, the metric stage converts it (they agree to first order:
//! k1 here ~ -k1_OpenCV (f/s)^2).

use serde::{Deserialize, Serialize};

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
}

//! The metric camera model: intrinsics C of the paper's eq. 2 (alpha_u, alpha_v, skew r, u0, v0)
//! and OpenCV's lens distortion (k1, k2, p1, p2, k3), applied to normalised coordinates before C.
//!
//! With x = X/Z, y = Y/Z, r^2 = x^2 + y^2 and radial = 1 + k1 r^2 + k2 r^4 + k3 r^6:
//!   x_d = x radial + 2 p1 x y + p2 (r^2 + 2 x^2)
//!   y_d = y radial + p1 (r^2 + 2 y^2) + 2 p2 x y
//!   u = alpha_u x_d + r y_d + u0,   v = alpha_v y_d + v0.
//! OpenCV has no skew; with skew = 0 this is exactly its model (cv::projectPoints).

use nalgebra::{Matrix2, Matrix2x3, Matrix3, Point2, Point3, Vector2};
use serde::{Deserialize, Serialize};

/// Newton iterations of [`Distortion::undistort`]; it converges in a handful for real lenses.
const UNDISTORT_MAX_ITERATIONS: usize = 30;
/// Convergence tolerance of [`Distortion::undistort`], in normalised units (~1e-9 px).
const UNDISTORT_TOLERANCE: f64 = 1e-13;

/// Intrinsic parameters C (paper eq. 2), pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub alpha_u: f64,
    pub alpha_v: f64,
    pub skew: f64,
    pub u0: f64,
    pub v0: f64,
}

impl Intrinsics {
    /// The 3x3 upper-triangular matrix C.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.alpha_u,
            self.skew,
            self.u0,
            0.0,
            self.alpha_v,
            self.v0,
            0.0,
            0.0,
            1.0,
        )
    }

    /// Normalised (distorted) coordinates to pixels.
    pub fn to_pixel(&self, n: Vector2<f64>) -> Point2<f64> {
        Point2::new(
            self.alpha_u * n.x + self.skew * n.y + self.u0,
            self.alpha_v * n.y + self.v0,
        )
    }

    /// Pixels to normalised (distorted) coordinates.
    pub fn to_normalised(&self, p: Point2<f64>) -> Vector2<f64> {
        let y = (p.y - self.v0) / self.alpha_v;
        let x = (p.x - self.u0 - self.skew * y) / self.alpha_u;
        Vector2::new(x, y)
    }
}

/// OpenCV's distortion coefficients (k1, k2, p1, p2, k3).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl Distortion {
    /// OpenCV's order: [k1, k2, p1, p2, k3].
    pub fn opencv_coefficients(&self) -> [f64; 5] {
        [self.k1, self.k2, self.p1, self.p2, self.k3]
    }

    /// Applies the distortion to ideal normalised coordinates.
    pub fn distort(&self, n: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (n.x, n.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Jacobian of [`Self::distort`] with respect to (x, y).
    pub fn jacobian(&self, n: Vector2<f64>) -> Matrix2<f64> {
        let (x, y) = (n.x, n.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        // d radial / d r2
        let dradial = self.k1 + r2 * (2.0 * self.k2 + 3.0 * r2 * self.k3);
        let dxx = radial + x * dradial * 2.0 * x + 2.0 * self.p1 * y + self.p2 * 6.0 * x;
        let dxy = x * dradial * 2.0 * y + 2.0 * self.p1 * x + self.p2 * 2.0 * y;
        let dyx = y * dradial * 2.0 * x + self.p1 * 2.0 * x + 2.0 * self.p2 * y;
        let dyy = radial + y * dradial * 2.0 * y + self.p1 * 6.0 * y + 2.0 * self.p2 * x;
        Matrix2::new(dxx, dxy, dyx, dyy)
    }

    /// Inverts [`Self::distort`] by Newton's method started at the distorted point.
    /// Returns `None` where it does not converge (far outside the lens's valid field).
    pub fn undistort(&self, d: Vector2<f64>) -> Option<Vector2<f64>> {
        let mut n = d;
        for _ in 0..UNDISTORT_MAX_ITERATIONS {
            let residual = self.distort(n) - d;
            if residual.norm() < UNDISTORT_TOLERANCE {
                return Some(n);
            }
            let step = self.jacobian(n).try_inverse()? * residual;
            n -= step;
        }
        ((self.distort(n) - d).norm() < 1e-9).then_some(n)
    }
}

/// A point's projection with its intermediate values (for Jacobians with respect to the
/// intrinsics and distortion, which need them) and its Jacobian with respect to the point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// n = (x/z, y/z), undistorted.
    pub normalised: Vector2<f64>,
    /// dist(n).
    pub distorted: Vector2<f64>,
    pub pixel: Point2<f64>,
    pub d_pixel_d_point: Matrix2x3<f64>,
}

/// A complete camera: intrinsics, distortion and the image size in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
}

impl Camera {
    /// A camera for projecting and unprojecting alone, where the image size plays no part.
    pub fn lens(intrinsics: Intrinsics, distortion: Distortion) -> Camera {
        Camera {
            width: 0,
            height: 0,
            intrinsics,
            distortion,
        }
    }

    /// Projects a point in camera coordinates (OpenCV axes, z forward) to pixels; `None`
    /// behind the camera.
    pub fn project(&self, p_cam: &Point3<f64>) -> Option<Point2<f64>> {
        if p_cam.z <= 0.0 {
            return None;
        }
        let n = Vector2::new(p_cam.x / p_cam.z, p_cam.y / p_cam.z);
        Some(self.intrinsics.to_pixel(self.distortion.distort(n)))
    }

    /// [`Self::project`] with its Jacobian with respect to the camera-frame point:
    /// d pixel / d p = K (2x2) . d distort / d n . d n / d p, with n = (x/z, y/z); `None`
    /// behind the camera.
    pub fn project_with_jacobian(&self, p_cam: &Point3<f64>) -> Option<Projection> {
        if p_cam.z <= 0.0 {
            return None;
        }
        let k = &self.intrinsics;
        let n = Vector2::new(p_cam.x / p_cam.z, p_cam.y / p_cam.z);
        let distorted = self.distortion.distort(n);
        let (iz, iz2) = (1.0 / p_cam.z, 1.0 / (p_cam.z * p_cam.z));
        let dn_dp = Matrix2x3::new(iz, 0.0, -p_cam.x * iz2, 0.0, iz, -p_cam.y * iz2);
        let kk = Matrix2::new(k.alpha_u, k.skew, 0.0, k.alpha_v);
        Some(Projection {
            normalised: n,
            distorted,
            pixel: k.to_pixel(distorted),
            d_pixel_d_point: kk * self.distortion.jacobian(n) * dn_dp,
        })
    }

    /// The ideal normalised coordinates (x, y) with ray (x, y, 1) seen at pixel `p`.
    pub fn unproject(&self, p: Point2<f64>) -> Option<Vector2<f64>> {
        self.distortion.undistort(self.intrinsics.to_normalised(p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Camera {
        Camera {
            width: 640,
            height: 480,
            intrinsics: Intrinsics {
                alpha_u: 800.0,
                alpha_v: 790.0,
                skew: 0.5,
                u0: 323.0,
                v0: 237.5,
            },
            distortion: Distortion {
                k1: -0.1,
                k2: 0.05,
                p1: 0.001,
                p2: -0.0007,
                k3: -0.01,
            },
        }
    }

    #[test]
    fn unproject_inverts_project() {
        let c = cam();
        for &(x, y, z) in &[
            (0.0, 0.0, 1.0),
            (0.3, -0.2, 1.0),
            (-0.35, 0.28, 1.0),
            (1.0, 2.0, 5.0),
        ] {
            let p = c.project(&Point3::new(x, y, z)).unwrap();
            let n = c.unproject(p).unwrap();
            assert!(
                (n - Vector2::new(x / z, y / z)).norm() < 1e-12,
                "{n} vs {x},{y}"
            );
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let d = cam().distortion;
        let n = Vector2::new(0.21, -0.13);
        let j = d.jacobian(n);
        let h = 1e-7;
        for k in 0..2 {
            let mut e = Vector2::zeros();
            e[k] = h;
            let fd = (d.distort(n + e) - d.distort(n - e)) / (2.0 * h);
            assert!((fd - j.column(k)).norm() < 1e-7);
        }
    }
}

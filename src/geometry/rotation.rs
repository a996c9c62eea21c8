//! Rotations from and to the parameterisations found in robot pose files.
//!
//! - Quaternion q = (w, x, y, z), unit norm: nalgebra's `UnitQuaternion`.
//! - Rotation vector (axis * angle, UR's rx ry rz, ViSP's theta-u): `Rotation3::from_scaled_axis`.
//! - KUKA A B C: Z-Y-X Euler angles, R = Rz(A) Ry(B) Rx(C).

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};

/// Quaternion from its scalar and vector parts; `None` if the norm is not within `tol` of 1.
pub fn quaternion(w: f64, x: f64, y: f64, z: f64, tol: f64) -> Result<Rotation3<f64>, f64> {
    let q = Quaternion::new(w, x, y, z);
    let n = q.norm();
    if (n - 1.0).abs() > tol {
        return Err(n);
    }
    Ok(UnitQuaternion::from_quaternion(q).to_rotation_matrix())
}

/// Rotation vector (axis times angle in radians).
pub fn rotation_vector(v: Vector3<f64>) -> Rotation3<f64> {
    Rotation3::from_scaled_axis(v)
}

/// KUKA's Z-Y-X Euler angles in radians: R = Rz(a) Ry(b) Rx(c).
pub fn kuka_abc(a: f64, b: f64, c: f64) -> Rotation3<f64> {
    // nalgebra's from_euler_angles(roll, pitch, yaw) is Rz(yaw) Ry(pitch) Rx(roll).
    Rotation3::from_euler_angles(c, b, a)
}

/// Inverse of [`kuka_abc`]: (a, b, c) in radians.
pub fn to_kuka_abc(r: &Rotation3<f64>) -> (f64, f64, f64) {
    let (roll, pitch, yaw) = r.euler_angles();
    (yaw, pitch, roll)
}

/// How far a 3x3 matrix is from orthonormal: the largest entry of |R^T R - I|.
pub fn orthonormality_error(m: &Matrix3<f64>) -> f64 {
    (m.transpose() * m - Matrix3::identity()).abs().max()
}

/// The rotation nearest to `m` in the Frobenius norm (SVD projection; Hartley & Zisserman A4.1.2).
/// The caller checks beforehand that `m` is close to a rotation with positive determinant.
pub fn nearest_rotation(m: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = m.svd(true, true);
    match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => {
            let mut d = Matrix3::identity();
            if (u * v_t).determinant() < 0.0 {
                d[(2, 2)] = -1.0;
            }
            Rotation3::from_matrix_unchecked(u * d * v_t)
        }
        _ => Rotation3::from_matrix(m),
    }
}

/// Rotation angle in degrees of a rotation.
pub fn angle_deg(r: &Rotation3<f64>) -> f64 {
    r.angle().to_degrees()
}

/// Angle between two rotations, in degrees: the angle of a^-1 b. From the quaternion by
/// atan2, which stays finite and accurate near 0 (acos of the trace rounds to NaN there).
pub fn angle_between_deg(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(&(a.inverse() * b));
    (2.0 * q.imag().norm().atan2(q.w.abs())).to_degrees()
}

/// The skew matrix [v]x with [v]x w = v x w.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The right Jacobian of SO(3)'s exponential: Exp(w + d) = Exp(w) Exp(J_r(w) d) to first order
/// (Chirikjian; Sola et al., "A micro Lie theory", eq. 143). Its series below 1e-4 rad.
pub fn so3_right_jacobian(w: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = w.norm_squared();
    let k = skew(w);
    let (a, b) = if theta2 < 1e-8 {
        (0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0)
    } else {
        let theta = theta2.sqrt();
        (
            (1.0 - theta.cos()) / theta2,
            (theta - theta.sin()) / (theta2 * theta),
        )
    };
    Matrix3::identity() - k * a + k * k * b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_between_is_finite_at_zero_and_exact_elsewhere() {
        let a = Rotation3::from_scaled_axis(nalgebra::Vector3::new(0.3, -1.2, 0.7));
        assert_eq!(angle_between_deg(&a, &a), 0.0);
        let b = a * Rotation3::from_scaled_axis(nalgebra::Vector3::new(0.0, 0.0, 0.25));
        assert!((angle_between_deg(&a, &b) - 0.25f64.to_degrees()).abs() < 1e-12);
    }

    #[test]
    fn kuka_round_trip_and_order() {
        let (a, b, c) = (0.3, -0.2, 1.1);
        let r = kuka_abc(a, b, c);
        let expect = Rotation3::from_axis_angle(&Vector3::z_axis(), a)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), b)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), c);
        assert!((r.matrix() - expect.matrix()).abs().max() < 1e-12);
        let (a2, b2, c2) = to_kuka_abc(&r);
        assert!((a - a2).abs() < 1e-12 && (b - b2).abs() < 1e-12 && (c - c2).abs() < 1e-12);
    }

    #[test]
    fn nearest_rotation_fixes_rounding() {
        let r = Rotation3::from_scaled_axis(Vector3::new(0.4, -0.7, 0.2));
        let noisy = r.matrix().map(|v: f64| (v * 1e4).round() / 1e4);
        assert!(orthonormality_error(&noisy) > 1e-6);
        let fixed = nearest_rotation(&noisy);
        assert!(orthonormality_error(fixed.matrix()) < 1e-12);
        assert!(angle_between_deg(&fixed, &r) < 0.01);
    }
}

//! Geometry shared by every stage: rotations in the parameterisations robots use, rigid
//! transforms named by direction (`base_from_hand`: hand coordinates to base coordinates), and
//! the metric camera model (pinhole with OpenCV's distortion, plus the paper's skew r, eq. 2),
//! and the tangent space of the unit sphere (homogeneous vectors and matrices updated on it).

pub mod camera;
pub mod rigid;
pub mod rotation;

pub use camera::{Camera, Distortion, Intrinsics};
pub use rigid::{Rigid, RigidMatrix};

/// An orthonormal basis (columns) of the tangent space of the unit sphere at unit `x`
/// (the orthogonal complement of x), from a Householder reflection.
pub fn tangent_basis<const N: usize, const M: usize>(
    x: &nalgebra::SVector<f64, N>,
) -> nalgebra::SMatrix<f64, N, M> {
    // H = I - 2 v v^T / v^T v maps x to -sign(x0) e0; its other columns span x's complement.
    let mut v = *x;
    let s = if x[0] >= 0.0 { 1.0 } else { -1.0 };
    v[0] += s;
    let vv = v.dot(&v);
    let h = nalgebra::SMatrix::<f64, N, N>::identity() - v * v.transpose() * (2.0 / vv.max(1e-300));
    h.fixed_view::<N, M>(0, 1).into_owned()
}

//! Rigid transforms. armcal names every transform by direction, `a_from_b` mapping a point's
//! b coordinates to its a coordinates, so `a_from_b * b_from_c = a_from_c` reads left to right.
//! Translations are in millimetres throughout.

use nalgebra::{Isometry3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A rigid transform (rotation, then translation in mm): p_a = R p_b + t.
pub type Rigid = Isometry3<f64>;

/// Builds a rigid transform from a rotation and a translation in mm.
pub fn rigid(rotation: Rotation3<f64>, translation_mm: Vector3<f64>) -> Rigid {
    Isometry3::from_parts(
        Translation3::from(translation_mm),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// The serialised form of a rigid transform: a row-major 4x4 matrix, translation in mm, the
/// form every tool can read. Deserialisation re-orthonormalises nothing: it is exact on what
/// armcal wrote.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct RigidMatrix(pub [[f64; 4]; 4]);

impl From<&Rigid> for RigidMatrix {
    fn from(t: &Rigid) -> Self {
        let m: Matrix4<f64> = t.to_homogeneous();
        let mut rows = [[0.0; 4]; 4];
        for (r, row) in rows.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = m[(r, c)];
            }
        }
        RigidMatrix(rows)
    }
}

impl RigidMatrix {
    /// Back to a rigid transform; the rotation block is projected onto SO(3) to absorb the
    /// rounding of a text round trip.
    pub fn to_rigid(&self) -> Rigid {
        let m = &self.0;
        let r = nalgebra::Matrix3::new(
            m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
        );
        rigid(
            super::rotation::nearest_rotation(&r),
            Vector3::new(m[0][3], m[1][3], m[2][3]),
        )
    }
}

/// Serde helpers so structs can hold `Rigid` fields and serialise them as 4x4 matrices.
pub mod serde_rigid {
    use super::{Rigid, RigidMatrix};
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(t: &Rigid, s: S) -> Result<S::Ok, S::Error> {
        RigidMatrix::from(t).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Rigid, D::Error> {
        Ok(RigidMatrix::deserialize(d)?.to_rigid())
    }
}

/// Serde helpers for `Vec<Rigid>`.
pub mod serde_rigid_vec {
    use super::{Rigid, RigidMatrix};
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &[Rigid], s: S) -> Result<S::Ok, S::Error> {
        let m: Vec<RigidMatrix> = v.iter().map(RigidMatrix::from).collect();
        m.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Rigid>, D::Error> {
        Ok(Vec::<RigidMatrix>::deserialize(d)?
            .iter()
            .map(RigidMatrix::to_rigid)
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrix_round_trip() {
        let t = rigid(
            Rotation3::from_scaled_axis(Vector3::new(0.1, 0.2, -0.3)),
            Vector3::new(10.0, -20.0, 30.5),
        );
        let back = RigidMatrix::from(&t).to_rigid();
        assert!((back.to_homogeneous() - t.to_homogeneous()).abs().max() < 1e-12);
    }
}

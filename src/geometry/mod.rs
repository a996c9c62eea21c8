//! Geometry shared by every stage: rotations in the parameterisations robots use, rigid
//! transforms named by direction (`base_from_hand`: hand coordinates to base coordinates), and
//! the metric camera model (pinhole with OpenCV's distortion, plus the paper's skew r, eq. 2).

pub mod camera;
pub mod rigid;
pub mod rotation;

pub use camera::{Camera, Distortion, Intrinsics};
pub use rigid::{Rigid, RigidMatrix};

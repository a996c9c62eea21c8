//! armcal: pattern-free calibration of a camera rigidly mounted on a robot hand.
//!
//! The method is Horaud, Mohr, Dornaika & Boufama (1995), "The advantage of mounting a camera
//! onto a robot arm": a projective reconstruction from the images alone is upgraded to a metric
//! one with the hand motions the robot reports, solving N1 Y1 B1i = lambda_i Ni Y1 (eq. 6) for the
//! 4x4 Y1; M = N1 Y1 = C X (eq. 4) then yields the intrinsics C and the hand-eye transform X.
//!
//! Modules are layered; each imports only modules of the lines above it (the conventions
//! they share, frames, units and pixel centres, are in docs/conventions.md):
//! - [`util`], [`geometry`]: hashing, atomic writes, names, time; rotations, rigid transforms
//!   named by direction, the camera model with its distortion.
//! - [`estimators`] (the fundamental matrix, homography, DLT resection, and a RANSAC generic
//!   over them), [`optim`] (the one Levenberg-Marquardt driver and its problem trait),
//!   [`imageio`] (reading and checking images).
//! - [`poses`] (the robot's hand poses in the formats robots write), [`motion`] (section 4.1:
//!   do the motions determine the solution?), [`features`] (SIFT through OpenCV).
//! - [`matching`] (pairs, descriptor matching, epipolar verification), [`tracks`] (tracks
//!   across the sequence and their sub-pixel refinement).
//! - [`projective`] (two-view initialisation, the incremental mapper, projective bundle
//!   adjustment), [`upgrade`] (eq. 6 for Y1, linear then nonlinear; the RQ decomposition of
//!   eq. 17), [`classical`] (the chessboard baselines: intrinsics, hand-eye, the joint fit,
//!   the hold-out), [`calibrate`] (the metric bundle adjustment against the robot poses, with
//!   the sigmas), [`compare`] (every calibration of a sequence side by side, the paper's
//!   Table 1, with the hold-out).
//! - [`render`] (synthetic sequences with ground truth), [`draw`] and [`report`] (pictures
//!   and the HTML report's plots).
//! - [`options`]: every module's options in one validated [`options::Config`].
//! - [`runner`]: the work directory, manifests, staleness and resume.
//! - [`pipeline`]: the stages, each wiring the functions above to the runner; [`error`], the
//!   crate's error, which wraps each module's.

// Range checks are written so that a NaN fails them: `!(x > 0.0)` holds for a NaN, where the
// "simpler" `x <= 0.0` does not.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::nonminimal_bool)]

pub mod calibrate;
pub mod classical;
pub mod compare;
pub mod draw;
pub mod epipolar;
pub mod error;
pub mod estimators;
pub mod features;
pub mod geometry;
pub mod imageio;
pub mod matching;
pub mod motion;
pub mod optim;
pub mod options;
pub mod pipeline;
pub mod poses;
pub mod projective;
pub mod render;
pub mod report;
pub mod runner;
pub mod tracks;
pub mod upgrade;
pub mod util;

pub use error::Error;

//! armcal: pattern-free calibration of a camera rigidly mounted on a robot hand.
//!
//! The method is Horaud, Mohr, Dornaika & Boufama (1995), "The advantage of mounting a camera
//! onto a robot arm": a projective reconstruction from the images alone is upgraded to a metric
//! one with the hand motions the robot reports, solving N1 Y1 B1i = lambda_i Ni Y1 (eq. 6) for the
//! 4x4 Y1; M = N1 Y1 = C X (eq. 4) then yields the intrinsics C and the hand-eye transform X.
//!
//! Modules are layered like the pipeline reads; each imports only the ones above it:
//! - [`util`]: hashing, atomic file writes, natural ordering of names.
//! - [`geometry`]: rotations, rigid transforms named by direction, the camera model.
//! - [`poses`]: reading the robot's hand poses in the formats robots and their tools write.
//! - [`motion`]: the motion check of the paper's section 4.1 (is the solution unique?).
//! - [`render`]: the synthetic eye-in-hand sequences with ground truth (tools/render).
//! - [`options`]: the typed, validated options of every stage, read from TOML or flags.
//! - [`runner`]: the work directory, manifests, staleness and resume logic.
//! - [`pipeline`]: the stages themselves, wiring pure stage functions to the runner.

pub mod calibrate;
pub mod classical;
pub mod draw;
pub mod error;
pub mod estimators;
pub mod features;
pub mod geometry;
pub mod imageio;
pub mod matching;
pub mod motion;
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

//! Estimators and the RANSAC that is generic over them (COLMAP's layering): an estimator says
//! how many data a minimal sample takes, fits models to a sample (`estimate`: minimal or
//! least squares over more), and scores data against a model (`residuals`, squared, in the
//! units of the RANSAC threshold squared).
//!
//! - [`fundamental`]: F from 7 points (three solutions of the cubic det F = 0) and from 8 or
//!   more (normalised 8-point with rank-2 projection), Hartley & Zisserman ch. 11; residual:
//!   squared Sampson distance (H&Z eq. 11.9).
//! - [`homography`]: H from 4 or more points (normalised DLT, H&Z alg. 4.2); residual:
//!   symmetric squared transfer error.
//! - [`nullspace`]: the exact null space of a minimal sample's system (Gauss-Jordan), which
//!   spares RANSAC an SVD per sample.
//! - [`ransac`]: LO-RANSAC with an MSAC score, adaptive stopping and a seeded sampler.

pub mod fundamental;
pub mod homography;
pub mod normalize;
pub mod nullspace;
pub mod ransac;

/// A model fitted from samples of data.
pub trait Estimator {
    type Datum;
    type Model: Clone;
    /// Data in a minimal sample.
    const MIN_SAMPLES: usize;
    /// Models fitting `sample` (empty where it is degenerate). With `MIN_SAMPLES` data, the
    /// minimal solver; with more, the least-squares fit.
    fn estimate(&self, sample: &[&Self::Datum]) -> Vec<Self::Model>;
    /// Squared residual of each datum.
    fn residuals(&self, model: &Self::Model, data: &[Self::Datum], out: &mut Vec<f64>);
}

/// A correspondence between two images, pixels: (x1, y1) in the first, (x2, y2) in the second.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    pub x1: [f64; 2],
    pub x2: [f64; 2],
}

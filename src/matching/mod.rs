//! Stage 2, matching: pair selection ([`pairs`]), descriptor matching ([`descriptors`]) and
//! geometric verification with guided matching ([`verify`]).

pub mod descriptors;
pub mod pairs;
pub mod verify;

use serde::{Deserialize, Serialize};

use crate::estimators::ransac::RansacOptions;
pub use pairs::PairMode;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MatchOptions {
    pub pairs: PairMode,
    /// `window` mode: each image with the next `window` images.
    pub window: usize,
    /// `pose-guided` mode: each image with its nearest `neighbors` in hand-pose space.
    pub neighbors: usize,
    /// `pose-guided` mode: translation counting as one unit of pose distance, mm.
    pub pose_distance_mm: f64,
    /// `pose-guided` mode: rotation counting as one unit of pose distance, deg.
    pub pose_angle_deg: f64,
    /// Lowe's ratio.
    pub ratio: f64,
    pub mutual: bool,
    /// RANSAC of F; its threshold is the Sampson distance in px.
    pub ransac: RansacOptions,
    pub min_inliers: usize,
    /// Reject a pair when a homography explains this fraction of the F inliers.
    pub homography_ratio: f64,
    pub homography_threshold_px: f64,
    /// Guided matching along the epipolar lines. Off by default: on tabb1 it added 72k matches
    /// that passed F and the descriptor tests but merged distinct tracks (tracks of length >= 3
    /// fell from 6456 to 4815).
    pub guided: bool,
    /// Guided matching: distance to the epipolar line, px.
    pub guided_distance_px: f64,
    /// Guided matching: ratio against the runner-up among the candidates near the line.
    pub guided_ratio: f64,
    /// Guided matching: largest RootSIFT distance accepted.
    pub guided_max_distance: f64,
}

impl Default for MatchOptions {
    fn default() -> Self {
        MatchOptions {
            pairs: PairMode::PoseGuided,
            window: 8,
            neighbors: 12,
            pose_distance_mm: 400.0,
            pose_angle_deg: 30.0,
            ratio: 0.8,
            mutual: true,
            ransac: RansacOptions {
                threshold: 1.5,
                ..Default::default()
            },
            min_inliers: 20,
            homography_ratio: 0.95,
            homography_threshold_px: 2.0,
            guided: false,
            guided_distance_px: 1.5,
            guided_ratio: 0.9,
            guided_max_distance: 0.6,
        }
    }
}

impl MatchOptions {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.ratio > 0.0 && self.ratio <= 1.0)
            || !(self.guided_ratio > 0.0 && self.guided_ratio <= 1.0)
        {
            return Err("match.ratio and match.guided_ratio must lie in (0, 1]".into());
        }
        if self.ransac.threshold <= 0.0
            || self.guided_distance_px <= 0.0
            || self.homography_threshold_px <= 0.0
        {
            return Err("match thresholds must be positive".into());
        }
        if self.min_inliers < 8 {
            return Err("match.min_inliers must be at least 8".into());
        }
        self.ransac.validate("match.ransac")?;
        if !(self.guided_max_distance > 0.0) {
            return Err("match.guided_max_distance must be positive".into());
        }
        Ok(())
    }
}

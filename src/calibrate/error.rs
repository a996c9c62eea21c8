//! Why the metric calibration is refused.

/// Why the metric calibration is refused.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error("the metric fit kept {kept} of {total} observations (the rest reproject worse than {max_px} px or lie behind the camera): the upgrade's camera (alpha_u {alpha_u:.1}, alpha_v {alpha_v:.1}, skew {skew:.1} px) is not the real one; check the motion check, or give a focal length guess (--focal-guess PX) and rerun from `upgrade`")]
    LostObservations {
        kept: usize,
        total: usize,
        max_px: f64,
        alpha_u: f64,
        alpha_v: f64,
        skew: f64,
    },
    #[error("the metric fit ended with a calibration that cannot be right: {findings}. Check the pose file (--pose-direction, --length-unit) and the order of images and poses")]
    Implausible { findings: String },
    #[error("the calibration does not predict views it did not see: fitted without every {every}th view ({test} views), it predicts those views' points {median:.1} px off (median; limit {limit:.1} px, {share:.0}% of the image diagonal), while it fits its own views to {fit:.2} px RMS. The robot poses and the images disagree: check the pose file (--pose-direction, --length-unit), the order of images and poses, and that the camera is rigidly fixed to the hand")]
    PoorPrediction {
        every: usize,
        test: usize,
        median: f64,
        limit: f64,
        share: f64,
        fit: f64,
    },
}

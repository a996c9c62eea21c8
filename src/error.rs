//! The crate's top-level error, and the exit code each kind of failure maps to:
//! 1 for a failure of the data (degenerate motions, too few matches), 2 for bad usage or
//! unreadable input.

use crate::features::FeatureError;
use crate::imageio::ImageIoError;
use crate::options::OptionsError;
use crate::poses::PoseError;
use crate::runner::RunnerError;

/// Exit code of a failure of the data.
pub const EXIT_DATA: i32 = 1;
/// Exit code of bad usage or unreadable input.
pub const EXIT_INPUT: i32 = 2;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Poses(#[from] PoseError),
    #[error(transparent)]
    Images(#[from] ImageIoError),
    #[error(transparent)]
    Options(#[from] OptionsError),
    #[error(transparent)]
    Runner(#[from] RunnerError),
    #[error(transparent)]
    Features(#[from] FeatureError),
    #[error("the robot motions cannot determine the calibration: {summary}")]
    DegenerateMotion { summary: String },
    #[error(transparent)]
    Init(#[from] crate::projective::init::InitError),
    #[error(transparent)]
    Projective(#[from] crate::projective::mapper::ProjectiveError),
    #[error(transparent)]
    Upgrade(#[from] crate::upgrade::UpgradeError),
    #[error("neither metric start gives a calibration. Eq. 6: {eq6}. The image pairs' epipolar geometry with the robot motions: {epipolar}")]
    NoMetricStart { eq6: String, epipolar: String },
    #[error(transparent)]
    Classical(#[from] crate::classical::ClassicalError),
    #[error(transparent)]
    Calibrate(#[from] crate::calibrate::CalibrateError),
    #[error(transparent)]
    PoseScale(#[from] crate::poses::PosesStageError),
}

impl Error {
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::DegenerateMotion { .. }
            | Error::Init(_)
            | Error::Projective(_)
            | Error::Upgrade(_)
            | Error::NoMetricStart { .. }
            | Error::Calibrate(_)
            | Error::PoseScale(_)
            | Error::Classical(
                crate::classical::ClassicalError::TooFewViews { .. }
                | crate::classical::ClassicalError::OpenCv { .. },
            ) => EXIT_DATA,
            _ => EXIT_INPUT,
        }
    }
}

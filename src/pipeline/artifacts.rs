//! The stages' JSON artifacts, one typed handle each ([`JsonArtifact`]): `ws.read(&POSES)`
//! reads `poses/poses.json` as a [`PosesArtifact`](super::poses::PosesArtifact).

use crate::runner::JsonArtifact;

pub const POSES: JsonArtifact<super::poses::PosesArtifact> =
    JsonArtifact::new("poses", super::poses::POSES_FILE);
pub const MOTION: JsonArtifact<crate::motion::MotionReport> =
    JsonArtifact::new("motion", super::motion::MOTION_FILE);
pub const FEATURES: JsonArtifact<super::features::FeaturesArtifact> =
    JsonArtifact::new("features", super::features::FEATURES_FILE);
pub const PAIRS: JsonArtifact<super::matching::PairsArtifact> =
    JsonArtifact::new("match", super::matching::PAIRS_FILE);
pub const TRACK_STATS: JsonArtifact<super::tracks::TrackStats> =
    JsonArtifact::new("tracks", super::tracks::TRACK_STATS_FILE);
pub const INIT: JsonArtifact<super::init::InitArtifact> =
    JsonArtifact::new("init", super::init::INIT_FILE);
pub const PROJECTIVE: JsonArtifact<super::projective::ProjectiveArtifact> =
    JsonArtifact::new("projective", super::projective::PROJECTIVE_FILE);
pub const UPGRADE: JsonArtifact<super::upgrade::UpgradeArtifact> =
    JsonArtifact::new("upgrade", super::upgrade::UPGRADE_FILE);
pub const CALIBRATION: JsonArtifact<super::calibrate::CalibrationArtifact> =
    JsonArtifact::new("calibrate", super::calibrate::CALIBRATION_FILE);
pub const CORNERS: JsonArtifact<super::chessboard::CornersArtifact> =
    JsonArtifact::new("chessboard", super::chessboard::CORNERS_FILE);
pub const CLASSICAL: JsonArtifact<super::classical::ClassicalArtifact> =
    JsonArtifact::new("classical", super::classical::CLASSICAL_FILE);
pub const COMPARE: JsonArtifact<super::compare::CompareArtifact> =
    JsonArtifact::new("compare", super::compare::COMPARE_FILE);

//! The stages' artifacts, one typed handle each: the JSON ones ([`JsonArtifact`]; `ws.read(&POSES)`
//! reads `poses/poses.json` as a [`PosesArtifact`](super::poses::PosesArtifact)) and the
//! .npy tables ([`NpyArtifact`]; `ws.read_rows(&TRACK_IDS)` reads `tracks/tracks.npy` as u32
//! rows of 3, a stage writes one with `ctx.write_rows`).

use crate::runner::{JsonArtifact, NpyArtifact};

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

/// Verified matches: (pair, feature in a, feature in b).
pub const MATCHES: NpyArtifact<u32> = NpyArtifact::new("match", super::matching::MATCHES_FILE, 3);
/// The verified pairs' putative (descriptor) matches: (pair, feature in a, feature in b).
pub const PUTATIVE: NpyArtifact<u32> = NpyArtifact::new("match", super::matching::PUTATIVE_FILE, 3);
/// Track observations: (track, image, feature).
pub const TRACK_IDS: NpyArtifact<u32> = NpyArtifact::new("tracks", super::tracks::TRACKS_FILE, 3);
/// The observations' refined positions (x, y), px, row for row with [`TRACK_IDS`].
pub const TRACK_POSITIONS: NpyArtifact<f64> =
    NpyArtifact::new("tracks", super::tracks::POSITIONS_FILE, 2);
/// The initial pair's points: (track, homogeneous X).
pub const INIT_POINTS: NpyArtifact<f64> =
    NpyArtifact::new("init", super::init::INIT_POINTS_FILE, 5);
/// Every registered view's 3x4 projective camera, row-major.
pub const PROJECTIVE_CAMERAS: NpyArtifact<f64> =
    NpyArtifact::new("projective", super::projective::CAMERAS_FILE, 12);
/// The projective points: (track, homogeneous X).
pub const PROJECTIVE_POINTS: NpyArtifact<f64> =
    NpyArtifact::new("projective", super::projective::POINTS_FILE, 5);
/// The projective adjustment's residuals per observation.
pub const PROJECTIVE_RESIDUALS: NpyArtifact<f64> =
    NpyArtifact::new("projective", super::projective::RESIDUALS_FILE, 6);
/// The upgraded points in the robot base's frame: (track, X, Y, Z).
pub const UPGRADE_POINTS: NpyArtifact<f64> =
    NpyArtifact::new("upgrade", super::upgrade::POINTS_BASE_FILE, 4);
/// The calibrated points in the robot base's frame: (track, X, Y, Z).
pub const CALIBRATED_POINTS: NpyArtifact<f64> =
    NpyArtifact::new("calibrate", super::calibrate::POINTS_FILE, 4);

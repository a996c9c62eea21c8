//! The metric fit's options (`[calibrate]` in config.toml), with their defaults and checks.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrateOptions {
    /// Estimate the skew r (otherwise held at 0, as OpenCV's model does).
    pub skew: bool,
    /// Estimate the tangential terms p1, p2.
    pub tangential: bool,
    /// Estimate k3.
    pub k3: bool,
    pub max_iterations: usize,
    /// Observations worse than this after a first fit are removed and the fit repeated, px.
    pub max_reprojection_px: f64,
    /// Per-pose corrections of the robot poses under this prior (deg, per axis); `None`: the
    /// poses are held as given (so is 0). The default suits an industrial arm's kinematics; holding the
    /// poses fixed biased the sample's focal lengths by 0.3% (its robot noise: 0.02 deg).
    pub pose_prior_deg: Option<f64>,
    /// ... and this one (mm, per axis).
    pub pose_prior_mm: Option<f64>,
    /// Standard deviation of an image measurement, px (weights the image residuals against the
    /// pose priors).
    pub image_sigma_px: f64,
    /// A hand-eye translation longer than this is refused as implausible, mm (a camera on a
    /// robot's hand sits within its tool's reach; the sets measured here: 0 to 280 mm).
    pub max_hand_eye_mm: f64,
    /// Estimate the robot's pose noise and the image noise from the fit itself (variance
    /// component estimation): `pose_prior_deg`, `pose_prior_mm` and `image_sigma_px` are then
    /// only the starting values. Off: they are used as given.
    pub estimate_noise: bool,
    /// The self-check: fit again without every k-th view and predict those views from their
    /// robot poses alone (0 or 1: no check).
    pub holdout_every: usize,
    /// Refit the hand-eye transform, the camera held, for the robot poses as reported (see
    /// [`refit_for_reported_poses`]): reported beside the fit's, and the self-check predicts
    /// through it.
    pub reported_poses_hand_eye: bool,
    /// The standard deviations from the covariance clustered by track (the sandwich
    /// S^-1 B S^-1, B summing each track's outer product of its gradient): it holds whatever
    /// the errors of one track's observations share, as the sub-pixel refinement's do (each
    /// is aligned to one reference patch; two observations of a track correlate about 0.4 on
    /// rendered sequences). Off: sigma^2 S^-1, which takes every observation's error as
    /// independent, and on rendered sequences with known truth gave intrinsics 1.3 to 2 of
    /// their standard deviations off on average (README, "Benchmarks", `sigmas`).
    pub track_clustered_covariance: bool,
    /// Weigh each track by how well its observations agree on one point (Student's t over
    /// the tracks, [`weigh_tracks`]): a feature that is not a fixed point of the scene (where
    /// one surface's edge crosses another's texture, a board's rim over the table, a highlight)
    /// moves with the viewpoint, and its misfit is systematic rather than noise. Off: every
    /// track weighs the same.
    pub track_weights: bool,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        CalibrateOptions {
            skew: true,
            tangential: false,
            k3: false,
            max_iterations: 50,
            max_reprojection_px: 3.0,
            pose_prior_deg: Some(0.05),
            pose_prior_mm: Some(0.1),
            image_sigma_px: 0.3,
            max_hand_eye_mm: 1500.0,
            estimate_noise: true,
            holdout_every: 4,
            reported_poses_hand_eye: true,
            track_clustered_covariance: true,
            track_weights: true,
        }
    }
}

impl CalibrateOptions {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.max_reprojection_px > 0.0) || !(self.image_sigma_px > 0.0) {
            return Err(
                "calibrate.max_reprojection_px and calibrate.image_sigma_px must be positive"
                    .into(),
            );
        }
        if !(self.max_hand_eye_mm > 0.0) {
            return Err("calibrate.max_hand_eye_mm must be positive".into());
        }
        if self.pose_prior_deg.is_some_and(|v| v < 0.0)
            || self.pose_prior_mm.is_some_and(|v| v < 0.0)
        {
            return Err(
                "calibrate.pose_prior_deg and calibrate.pose_prior_mm must not be negative".into(),
            );
        }
        Ok(())
    }
}

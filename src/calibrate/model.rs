//! The metric model and its parameter blocks: the state of the fit ([`MetricModel`]: C,
//! distortion, X = cam_from_hand, the base-frame points Q_j and the per-pose corrections), the
//! 16 global parameters in [`PARAM_NAMES`] order and how an update of them applies
//! ([`apply`]), the corrected poses exp([w_i, t_i]) hand_i_from_base, and the prediction
//!   x_ij = C dist( X hand_i_from_base Q_j )      (docs/conventions.md, "the paper's symbols").

use crate::geometry::rigid::rigid;
use crate::geometry::{Camera, Distortion, Intrinsics, Rigid};
use nalgebra::{Point3, Rotation3, Vector3};

use super::options::CalibrateOptions;

/// Global parameters: alpha_u, alpha_v, skew, u0, v0, k1, k2, p1, p2, k3, rotation update
/// (3, rad, left perturbation of cam_from_hand), translation (3, mm).
pub const GLOBALS: usize = 16;

pub const PARAM_NAMES: [&str; GLOBALS] = [
    "alpha_u", "alpha_v", "skew", "u0", "v0", "k1", "k2", "p1", "p2", "k3", "rot_x", "rot_y",
    "rot_z", "t_x", "t_y", "t_z",
];

/// An observation: view, point, measured pixel.
#[derive(Debug, Clone, Copy)]
pub struct MetricObs {
    pub view: usize,
    pub point: usize,
    pub x: [f64; 2],
}

/// The state of the fit.
#[derive(Debug, Clone)]
pub struct MetricModel {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    pub cam_from_hand: Rigid,
    pub points: Vec<Point3<f64>>,
    /// Per view: rotation vector (rad) and translation (mm) of the pose correction.
    pub pose_corrections: Vec<[f64; 6]>,
}

pub(super) fn apply(model: &MetricModel, g: &[f64; GLOBALS]) -> (Camera, Rigid) {
    let i = Intrinsics {
        alpha_u: model.intrinsics.alpha_u + g[0],
        alpha_v: model.intrinsics.alpha_v + g[1],
        skew: model.intrinsics.skew + g[2],
        u0: model.intrinsics.u0 + g[3],
        v0: model.intrinsics.v0 + g[4],
    };
    let d = &model.distortion;
    let d = Distortion {
        k1: d.k1 + g[5],
        k2: d.k2 + g[6],
        p1: d.p1 + g[7],
        p2: d.p2 + g[8],
        k3: d.k3 + g[9],
    };
    let r = Rotation3::from_scaled_axis(Vector3::new(g[10], g[11], g[12]))
        * model.cam_from_hand.rotation.to_rotation_matrix();
    let t = model.cam_from_hand.translation.vector + Vector3::new(g[13], g[14], g[15]);
    (Camera::lens(i, d), rigid(r, t))
}

/// A reported pose with its estimated correction applied: exp([w, t]) hand_i_from_base.
pub fn corrected_pose(hand_from_base: &Rigid, correction: &[f64; 6]) -> Rigid {
    corrected(hand_from_base, correction, &[0.0; 6])
}

pub(super) fn corrected(hand_from_base: &Rigid, c: &[f64; 6], d: &[f64; 6]) -> Rigid {
    rigid(
        Rotation3::from_scaled_axis(Vector3::new(c[0] + d[0], c[1] + d[1], c[2] + d[2])),
        Vector3::new(c[3] + d[3], c[4] + d[4], c[5] + d[5]),
    ) * hand_from_base
}

/// The model's camera, cam_from_hand and corrected hand poses, made once for predicting many
/// observations (the same arithmetic as per observation, so the same bits).
pub(super) struct Predictor<'a> {
    pub(super) cam: Camera,
    pub(super) cam_from_hand: Rigid,
    pub(super) hand_from_base: Vec<Rigid>,
    pub(super) points: &'a [Point3<f64>],
}

impl<'a> Predictor<'a> {
    pub(super) fn new(model: &'a MetricModel, hand_from_base: &[Rigid]) -> Predictor<'a> {
        let (cam, cam_from_hand) = apply(model, &[0.0; GLOBALS]);
        Predictor {
            cam,
            cam_from_hand,
            hand_from_base: hand_from_base
                .iter()
                .zip(&model.pose_corrections)
                .map(|(h, c)| corrected(h, c, &[0.0; 6]))
                .collect(),
            points: &model.points,
        }
    }

    /// `ob`'s predicted pixel (`None`: behind the camera).
    pub(super) fn predict(&self, ob: &MetricObs) -> Option<[f64; 2]> {
        predict(
            &self.cam,
            &self.cam_from_hand,
            &self.hand_from_base[ob.view],
            &self.points[ob.point],
        )
    }

    /// `ob`'s point's depth in its view's camera, mm.
    pub(super) fn depth(&self, ob: &MetricObs) -> f64 {
        (self.cam_from_hand * (self.hand_from_base[ob.view] * self.points[ob.point])).z
    }

    /// The squared reprojection error of `ob`, px^2 (`None`: behind the camera).
    pub(super) fn squared_error(&self, ob: &MetricObs) -> Option<f64> {
        self.predict(ob)
            .map(|p| (p[0] - ob.x[0]).powi(2) + (p[1] - ob.x[1]).powi(2))
    }
}

pub(super) fn predict(
    cam: &Camera,
    cam_from_hand: &Rigid,
    hand_from_base: &Rigid,
    q: &Point3<f64>,
) -> Option<[f64; 2]> {
    cam.project(&(cam_from_hand * (hand_from_base * q)))
        .map(|p| [p.x, p.y])
}

/// Which global parameters are estimated.
pub(super) fn mask(o: &CalibrateOptions) -> Vec<usize> {
    (0..GLOBALS)
        .filter(|&k| match k {
            2 => o.skew,
            7 | 8 => o.tangential,
            9 => o.k3,
            _ => true,
        })
        .collect()
}

/// The prior's standard deviations (rad x3, mm x3), if pose corrections are estimated.
pub(super) fn priors(o: &CalibrateOptions) -> Option<[f64; 6]> {
    match (o.pose_prior_deg, o.pose_prior_mm) {
        (Some(d), Some(m)) if d > 0.0 && m > 0.0 => {
            let r = d.to_radians();
            Some([r, r, r, m, m, m])
        }
        _ => None,
    }
}

/// The hand-eye parameters among the globals (cam_from_hand's rotation and translation).
pub(super) const HAND_EYE_PARAMS: std::ops::Range<usize> = 10..GLOBALS;

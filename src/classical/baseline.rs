//! The classical baseline of a sequence on its chessboard corners and robot poses: the
//! corner order made consistent across images (views whose detections disagree with the rest
//! left out first), OpenCV's calibrateCamera on all views and on disjoint subsets, the seven
//! OpenCV hand-eye methods, the joint refinement with the robot poses held fixed (started from
//! each method, the best kept), and the hold-out prediction check.

use serde::{Deserialize, Serialize};

use super::bowed::{self, BowedCalibration};
use super::corners::{check_order, reversed};
use super::joint::{self, CornerObs, JointFit, JointModel};
use super::{
    calibrate_camera, calibrate_camera_released, drop_inconsistent_views, hand_eye, is_held_out,
    mean_base_from_target, Board, ClassicalError, ClassicalOptions, DistortionModel, ErrorSummary,
    HandEyeEstimate, HandEyeMethod, IntrinsicCalibration, ReleasedCalibration, MIN_SUBSET_VIEWS,
};
use crate::geometry::Rigid;

/// Views the baseline needs at least (calibrateCamera and hand-eye).
pub const MIN_VIEWS: usize = 4;
/// Hand-eye starts of the joint fit closer than this to an earlier start are skipped.
const DUPLICATE_START_DEG: f64 = 0.5;
const DUPLICATE_START_MM: f64 = 5.0;

/// A view left out, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dropped {
    pub image: String,
    pub reason: String,
}

/// Calibrate on the views not held out, predict the held-out views' corners from their robot
/// poses.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Holdout {
    pub every: usize,
    pub train_images: Vec<String>,
    pub test_images: Vec<String>,
    pub fit_rms_px: f64,
    pub prediction: ErrorSummary,
    /// Per held-out image: the RMS prediction error of its corners, px.
    pub per_image_rms_px: Vec<(String, f64)>,
    /// The joint fit on the training views alone.
    #[serde(default)]
    pub model: Option<JointModel>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Baseline {
    pub board: Board,
    pub image_width: u32,
    pub image_height: u32,
    /// The images used (board found, order consistent), in order.
    pub images: Vec<String>,
    /// Their indices in the image list.
    pub image_indices: Vec<usize>,
    /// Images whose corner order was reversed to agree with the others.
    pub reversed: Vec<String>,
    pub dropped: Vec<Dropped>,
    /// Per used image: the median angle discrepancy of the order check, deg.
    pub order_discrepancy_deg: Vec<f64>,
    pub distortion_model: DistortionModel,
    /// calibrateCamera on all used views.
    pub all_views: IntrinsicCalibration,
    /// calibrateCameraRO on all used views (board points released), where asked for.
    #[serde(default)]
    pub released: Option<ReleasedCalibration>,
    /// calibrateCamera's model with a bowed board (`classical::bowed`), where asked for.
    #[serde(default)]
    pub bowed: Option<BowedCalibration>,
    /// calibrateCamera on disjoint subsets (view k goes to subset k mod n).
    pub subsets: Vec<IntrinsicCalibration>,
    /// Every OpenCV hand-eye method, on the board poses of `all_views`.
    pub hand_eye: Vec<HandEyeEstimate>,
    /// The joint refinement (robot poses fixed), from the start that ended lowest.
    pub joint: JointFit,
    pub joint_start: HandEyeMethod,
    pub holdout: Option<Holdout>,
}

/// What the baseline reads: the board, the image size, and per image its name, its corners
/// where the board was found, and base_from_hand as the robot reported it (mm).
pub struct BaselineInput<'a> {
    pub board: &'a Board,
    pub size: (u32, u32),
    pub names: &'a [String],
    pub corners: &'a [Option<Vec<[f64; 2]>>],
    pub base_from_hand: &'a [Rigid],
}

/// The joint fit from every hand-eye estimate; the lowest RMS is kept.
fn best_joint(
    board: &Board,
    calib: &IntrinsicCalibration,
    estimates: &[HandEyeEstimate],
    base_from_hand: &[Rigid],
    obs: &[CornerObs],
    hand_from_base: &[Rigid],
    model: DistortionModel,
) -> Option<(JointFit, HandEyeMethod)> {
    let poses_used: Vec<Rigid> = calib.views.iter().map(|&i| base_from_hand[i]).collect();
    // Starts within 0.5 deg and 5 mm of an earlier one end in the same minimum: skipped.
    let mut starts: Vec<&HandEyeEstimate> = Vec::new();
    for e in estimates {
        let near = starts.iter().any(|s| {
            let d = s.hand_from_cam.inverse() * e.hand_from_cam;
            d.rotation.angle().to_degrees() < DUPLICATE_START_DEG
                && d.translation.vector.norm() < DUPLICATE_START_MM
        });
        if !near {
            starts.push(e);
        }
    }
    starts
        .into_iter()
        .map(|e| {
            let start = JointModel {
                intrinsics: calib.intrinsics,
                distortion: calib.distortion,
                cam_from_hand: e.hand_from_cam.inverse(),
                base_from_target: mean_base_from_target(
                    &poses_used,
                    &e.hand_from_cam,
                    &calib.cam_from_target,
                ),
            };
            (
                joint::fit(
                    start,
                    &board.object_points(),
                    obs,
                    hand_from_base,
                    model,
                    false,
                ),
                e.method,
            )
        })
        .filter(|(f, _)| f.rms_px.is_finite())
        .min_by(|a, b| a.0.rms_px.total_cmp(&b.0.rms_px))
}

/// The views whose corner order agrees with the robot motions (Tsai and Lenz's order check),
/// each in the order that agrees (those reversed named), with the discrepancy of each; a view
/// that agrees in neither direction goes to `dropped`.
#[allow(clippy::type_complexity)]
fn order_checked(
    board: &Board,
    mut views: Vec<(usize, Vec<[f64; 2]>)>,
    base_from_hand: &[Rigid],
    cam_from_target: &[Rigid],
    names: &[String],
    max_discrepancy_deg: f64,
    dropped: &mut Vec<Dropped>,
) -> Result<(Vec<(usize, Vec<[f64; 2]>)>, Vec<String>, Vec<f64>), ClassicalError> {
    let used_poses: Vec<Rigid> = views.iter().map(|(i, _)| base_from_hand[*i]).collect();
    let check = check_order(board, &used_poses, cam_from_target);
    let mut reversed_images = Vec::new();
    let mut kept = Vec::new();
    let mut discrepancy = Vec::new();
    for (k, (i, c)) in views.drain(..).enumerate() {
        let name = names[i].clone();
        if check.discrepancy_deg[k] > max_discrepancy_deg {
            dropped.push(Dropped {
                image: name,
                reason: format!(
                    "corner order agrees with the robot motions in neither direction (median discrepancy {:.2} deg)",
                    check.discrepancy_deg[k]
                ),
            });
            continue;
        }
        let c = if check.flipped[k] {
            reversed_images.push(name);
            reversed(&c)
        } else {
            c
        };
        discrepancy.push(check.discrepancy_deg[k]);
        kept.push((i, c));
    }
    let views = kept;
    if views.len() < MIN_VIEWS {
        return Err(ClassicalError::TooFewViews {
            found: views.len(),
            needed: MIN_VIEWS,
            what: "the classical calibration after the order check".into(),
        });
    }
    Ok((views, reversed_images, discrepancy))
}

/// The hold-out: the joint fit on the training views (all but every `every`-th), from the
/// full fit's values, predicting the others from their robot poses; `None` where too few
/// views remain on either side.
fn joint_holdout(
    board: &Board,
    joint_fit: &JointFit,
    views: &[(usize, Vec<[f64; 2]>)],
    hfb: &[Rigid],
    model: DistortionModel,
    every: usize,
    names: &[String],
) -> Option<Holdout> {
    // Hold-out: the joint fit on the training views, from the full fit's values.
    let train_views = views
        .iter()
        .filter(|(i, _)| !is_held_out(*i, every))
        .count();
    if every >= 2 && train_views >= MIN_VIEWS && train_views < views.len() {
        let joint::Holdout {
            fit: f,
            errors,
            per_view_rms_px,
        } = joint::holdout(
            joint_fit.model.clone(),
            &board.object_points(),
            views,
            hfb,
            model,
            every,
        );
        let per_image: Vec<(String, f64)> = per_view_rms_px
            .into_iter()
            .map(|(i, r)| (names[i].clone(), r))
            .collect();
        Some(Holdout {
            every,
            train_images: views
                .iter()
                .filter(|(i, _)| !is_held_out(*i, every))
                .map(|(i, _)| names[*i].clone())
                .collect(),
            test_images: per_image.iter().map(|p| p.0.clone()).collect(),
            fit_rms_px: f.rms_px,
            prediction: ErrorSummary::of(&errors),
            per_image_rms_px: per_image,
            model: Some(f.model),
        })
    } else {
        None
    }
}

/// The views whose board was found, as (image, corners), and the others as dropped.
#[allow(clippy::type_complexity)]
fn found_views(
    corners: &[Option<Vec<[f64; 2]>>],
    names: &[String],
) -> (Vec<(usize, Vec<[f64; 2]>)>, Vec<Dropped>) {
    let views: Vec<(usize, Vec<[f64; 2]>)> = corners
        .iter()
        .enumerate()
        .filter_map(|(i, c)| c.clone().map(|c| (i, c)))
        .collect();
    let dropped: Vec<Dropped> = corners
        .iter()
        .zip(names)
        .filter(|(c, _)| c.is_none())
        .map(|(_, name)| Dropped {
            image: name.clone(),
            reason: "board not found".into(),
        })
        .collect();
    (views, dropped)
}

/// The views `keep` selects (by their rank among `views`), as (image, corners).
fn view_refs<'a>(
    views: &'a [(usize, Vec<[f64; 2]>)],
    keep: &dyn Fn(usize) -> bool,
) -> Vec<(usize, &'a [[f64; 2]])> {
    views
        .iter()
        .enumerate()
        .filter(|(k, _)| keep(*k))
        .map(|(_, (i, c))| (*i, c.as_slice()))
        .collect()
}

/// calibrateCamera on `n_sub` disjoint subsets of the views (every `n_sub`-th from each
/// start), for the spread of its figures; none below two subsets.
fn subset_calibrations(
    board: &Board,
    size: (u32, u32),
    views: &[(usize, Vec<[f64; 2]>)],
    n_sub: usize,
    model: DistortionModel,
) -> Result<Vec<IntrinsicCalibration>, ClassicalError> {
    let mut subsets = Vec::new();
    if n_sub >= 2 {
        for s in 0..n_sub {
            subsets.push(calibrate_camera(
                board,
                size,
                &view_refs(views, &|k| k % n_sub == s),
                model,
            )?);
        }
    }
    Ok(subsets)
}

/// The whole baseline ([`BaselineInput`], `every`: the hold-out's period, 0 or 1 for none);
/// returns it with notes on the rows left out.
pub fn baseline(
    input: &BaselineInput,
    o: &ClassicalOptions,
    model: DistortionModel,
    every: usize,
) -> Result<(Baseline, Vec<String>), ClassicalError> {
    let (board, size, names) = (input.board, input.size, input.names);
    let base_from_hand = input.base_from_hand;
    let hfb: Vec<Rigid> = base_from_hand.iter().map(|b| b.inverse()).collect();
    let mut notes = Vec::new();
    let (mut views, mut dropped) = found_views(input.corners, names);
    if views.len() < MIN_VIEWS {
        return Err(ClassicalError::TooFewViews {
            found: views.len(),
            needed: MIN_VIEWS,
            what: "the classical calibration".into(),
        });
    }
    // The order check needs board poses: calibrateCamera does not mind the order. A wrong
    // detection spoils it for every view, so such views go first.
    let (first, inconsistent) = drop_inconsistent_views(board, size, &mut views, model, MIN_VIEWS)?;
    dropped.extend(inconsistent.iter().map(|d| Dropped {
            image: names[d.image].clone(),
            reason: format!(
                "corners inconsistent with the other views (calibrateCamera RMS {:.3} px with it, {:.3} px without)",
                d.rms_with_px, d.rms_without_px
            ),
        }));
    let (views, reversed_images, discrepancy) = order_checked(
        board,
        views,
        base_from_hand,
        &first.cam_from_target,
        names,
        o.max_order_discrepancy_deg,
        &mut dropped,
    )?;
    let all = calibrate_camera(board, size, &view_refs(&views, &|_| true), model)?;
    let n_sub = o.subsets.min(views.len() / MIN_SUBSET_VIEWS);
    let subsets = subset_calibrations(board, size, &views, n_sub, model)?;
    let released = if o.release_board {
        match calibrate_camera_released(board, size, &view_refs(&views, &|_| true), model) {
            Ok(r) => Some(r),
            Err(e) => {
                notes.push(format!(
                    "calibrateCameraRO failed ({e}); its row is left out"
                ));
                None
            }
        }
    } else {
        None
    };
    let bowed = o.bow_board.then(|| {
        let images: Vec<&[[f64; 2]]> = views.iter().map(|(_, c)| c.as_slice()).collect();
        bowed::fit(board, &all, &images, model)
    });
    let poses_used: Vec<Rigid> = all.views.iter().map(|&i| base_from_hand[i]).collect();
    let estimates: Vec<HandEyeEstimate> = HandEyeMethod::ALL
        .iter()
        .map(|&m| hand_eye(m, &poses_used, &all.cam_from_target))
        .collect::<Result<_, _>>()?;
    let obs = joint::observations(&views, |_| true);
    let (joint_fit, joint_start) =
        best_joint(board, &all, &estimates, base_from_hand, &obs, &hfb, model).ok_or(
            ClassicalError::TooFewViews {
                found: views.len(),
                needed: MIN_VIEWS,
                what: "a finite joint refinement".into(),
            },
        )?;
    let holdout = joint_holdout(board, &joint_fit, &views, &hfb, model, every, names);
    let art = Baseline {
        board: *board,
        image_width: size.0,
        image_height: size.1,
        images: views.iter().map(|(i, _)| names[*i].clone()).collect(),
        image_indices: views.iter().map(|(i, _)| *i).collect(),
        reversed: reversed_images,
        dropped,
        order_discrepancy_deg: discrepancy,
        distortion_model: model,
        all_views: all,
        released,
        bowed,
        subsets,
        hand_eye: estimates,
        joint: joint_fit,
        joint_start,
        holdout,
    };
    Ok((art, notes))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::camera::Camera;
    use crate::geometry::rigid::rigid;
    use crate::geometry::Intrinsics;
    use nalgebra::{Rotation3, Vector3};

    /// Eleven views of an 8x6 board by a camera on a hand, the board found in ten: the baseline
    /// recovers the camera and the hand-eye transform, names the view without a board, and
    /// predicts the held-out views from their robot poses.
    #[test]
    fn the_baseline_recovers_the_camera_and_predicts_held_out_views() {
        let (board, camera, cam_from_target) =
            crate::classical::tests::board_views(11, std::f64::consts::PI / 5.0, 0.3);
        let camera = Camera {
            intrinsics: Intrinsics {
                alpha_v: 795.0,
                u0: 322.0,
                v0: 238.0,
                ..camera.intrinsics
            },
            ..camera
        };
        let cam_from_hand = rigid(
            Rotation3::from_scaled_axis(Vector3::new(0.1, -0.2, 0.3)),
            Vector3::new(30.0, -50.0, 60.0),
        );
        let base_from_target = rigid(
            Rotation3::from_scaled_axis(Vector3::new(0.0, 0.3, 0.1)),
            Vector3::new(600.0, 50.0, -20.0),
        );
        let base_from_hand: Vec<Rigid> = cam_from_target
            .iter()
            .map(|c| base_from_target * c.inverse() * cam_from_hand)
            .collect();
        let projected =
            super::super::pnp::project_views(&camera, &board.object_points(), &cam_from_target);
        let corners: Vec<Option<Vec<[f64; 2]>>> = projected
            .into_iter()
            .enumerate()
            .map(|(k, c)| (k != 6).then_some(c))
            .collect();
        let names: Vec<String> = (0..11).map(|k| format!("image{k:02}.png")).collect();
        let model = DistortionModel {
            tangential: false,
            k3: false,
        };
        let (b, _) = baseline(
            &BaselineInput {
                board: &board,
                size: (640, 480),
                names: &names,
                corners: &corners,
                base_from_hand: &base_from_hand,
            },
            &ClassicalOptions::default(),
            model,
            4,
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(b.images.len(), 10);
        assert_eq!(b.dropped.len(), 1);
        assert_eq!(
            (b.dropped[0].image.as_str(), b.dropped[0].reason.as_str()),
            ("image06.png", "board not found")
        );
        let j = &b.joint.model;
        assert!(
            (j.intrinsics.alpha_u - 800.0).abs() < 1e-3,
            "{:?}",
            j.intrinsics
        );
        assert!((j.intrinsics.v0 - 238.0).abs() < 1e-3, "{:?}", j.intrinsics);
        let dt = (j.cam_from_hand.translation.vector - cam_from_hand.translation.vector).norm();
        assert!(dt < 1e-2, "{dt}");
        let h = b.holdout.as_ref().expect("a hold-out");
        // Every 4th view is held out: 3 and 7.
        assert_eq!(h.test_images, ["image03.png", "image07.png"]);
        assert!(h.prediction.median_px < 1e-3, "{:?}", h.prediction);
    }
}

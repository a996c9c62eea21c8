//! The comparison of calibrations: the paper's Table 1 for one sequence. Rows for the
//! classical calibrations (calibrateCamera on all views and on disjoint subsets, the seven
//! hand-eye methods, the joint refinement) where the chessboard baselines ran, for armcal's
//! pattern-free calibration, and for the ground truth where there is one (rendered data), with
//! every row's error against it. Columns: alpha_u, alpha_v, alpha_u/alpha_v, r, u0, v0, the
//! distortion, the hand-eye rotation (angle-axis) and translation, their differences from
//! armcal's and the joint fit's, and the reprojection RMS.
//!
//! The hold-out check needs no ground truth: every n-th image is left out, each method is
//! fitted on the others (armcal's metric fit on the tracks of the training images; the
//! classical joint fit on their corners), and the left-out images are predicted from their
//! robot poses alone: where the scene's points (armcal) or the board's corners (classical)
//! appear. The error of that prediction is what a robot user meets.
//! The chessboard also judges every camera model, armcal's included: with a row's intrinsics
//! and distortion held fixed and each board pose refitted, what the corners have left over
//! says whether the board can tell that model from calibrateCamera's
//! ([`crate::classical::pnp`]). [`tables`] writes the comparison as Markdown.

pub mod tables;

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::calibrate::Holdout;
use crate::classical::baseline::Baseline;
use crate::classical::corners::{reversed, ImageCorners};
use crate::classical::{pnp, ErrorSummary};
use crate::geometry::rotation::angle_between_deg;
use crate::geometry::{Camera, Distortion, Intrinsics, Rigid, RigidMatrix};
use crate::render::GroundTruth;

pub use tables::markdown;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RowKind {
    Truth,
    Classical,
    Armcal,
}

/// A row's errors against the ground truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthError {
    /// (alpha_u, alpha_v) relative error, %.
    pub focal_pct: Option<[f64; 2]>,
    /// Distance of (u0, v0) from the truth, px.
    pub principal_point_px: Option<f64>,
    pub rotation_deg: Option<f64>,
    pub translation_mm: Option<f64>,
}

/// One row of the table; `None` where the method does not estimate the quantity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub label: String,
    pub kind: RowKind,
    pub views: Option<usize>,
    pub intrinsics: Option<Intrinsics>,
    /// Standard deviations in the same layout, where the method gives them.
    pub intrinsics_std: Option<Intrinsics>,
    pub distortion: Option<Distortion>,
    pub hand_from_cam: Option<RigidMatrix>,
    pub hand_eye_rotation_std_deg: Option<f64>,
    pub rms_px: Option<f64>,
    pub truth_error: Option<TruthError>,
    /// Hand-eye differences (rotation deg, translation mm) from armcal's and from the
    /// classical joint fit's.
    pub vs_armcal: Option<[f64; 2]>,
    pub vs_joint: Option<[f64; 2]>,
    /// The chessboard's corners under this row's intrinsics and distortion, every board pose
    /// refitted ([`crate::classical::pnp`]): the board's verdict on the camera model.
    #[serde(default)]
    pub board_check: Option<ErrorSummary>,
    /// The angle between this row's and armcal's rays through the image centre, in the hand
    /// frame, deg (a hand-eye row takes calibrateCamera's intrinsics). Unlike the hand-eye
    /// rotation, it does not count a principal point shift that the rotation absorbs
    /// (12 px ~ 0.6 deg at these focal lengths): it compares where the camera looks.
    #[serde(default)]
    pub centre_ray_vs_armcal_deg: Option<f64>,
}

impl Row {
    /// A row that estimates nothing yet, with nothing derived from the others yet (the
    /// comparisons are filled in once all rows are there).
    pub fn new(label: impl Into<String>, kind: RowKind) -> Row {
        Row {
            label: label.into(),
            kind,
            views: None,
            intrinsics: None,
            intrinsics_std: None,
            distortion: None,
            hand_from_cam: None,
            hand_eye_rotation_std_deg: None,
            rms_px: None,
            truth_error: None,
            vs_armcal: None,
            vs_joint: None,
            board_check: None,
            centre_ray_vs_armcal_deg: None,
        }
    }
}

/// One method's hold-out result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HoldoutResult {
    pub method: String,
    pub train_views: usize,
    pub test_views: usize,
    pub fit_rms_px: f64,
    pub prediction: ErrorSummary,
}

/// The comparison: its rows, the hold-out results, where the truth came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CompareArtifact {
    pub rows: Vec<Row>,
    pub holdout_every: usize,
    pub holdout: Vec<HoldoutResult>,
    pub ground_truth: Option<PathBuf>,
    pub notes: Vec<String>,
}

/// armcal's calibration, as the comparison reads it.
#[derive(Debug, Clone)]
pub struct ArmcalCalibration<'a> {
    /// (width, height), px.
    pub image_size: (u32, u32),
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    /// Standard deviations by parameter name (0 where held fixed).
    pub std_dev: &'a BTreeMap<String, f64>,
    pub hand_from_cam: Rigid,
    pub hand_eye_rotation_std_deg: f64,
    pub rms_px: f64,
    /// Views the fit used.
    pub views: usize,
}

/// What the comparison is made of.
#[derive(Debug, Clone)]
pub struct CompareInput<'a> {
    pub armcal: ArmcalCalibration<'a>,
    /// armcal's hold-out with every `holdout_every`-th view left out, if made.
    pub armcal_holdout: Option<&'a Holdout>,
    /// The chessboard baselines, if they ran, with the corners found per image (to judge every
    /// row's camera model on them).
    pub classical: Option<(&'a Baseline, &'a [ImageCorners])>,
    /// The ground truth and where it was read.
    pub truth: Option<(&'a GroundTruth, PathBuf)>,
    pub holdout_every: usize,
}

/// The comparison of every calibration in `input`: a pure function of it.
pub fn compare(input: &CompareInput) -> CompareArtifact {
    let classical = input.classical.map(|(c, _)| c);
    let truth = input.truth.as_ref().map(|(t, _)| *t);
    let mut rows = Vec::new();
    let mut notes = Vec::new();
    if let Some(t) = truth {
        rows.push(Row {
            intrinsics: Some(t.camera.intrinsics),
            distortion: Some(t.camera.distortion),
            hand_from_cam: Some((&t.hand_from_cam).into()),
            ..Row::new("ground truth", RowKind::Truth)
        });
    }
    match classical {
        Some(c) => rows.extend(classical_rows(c)),
        None => notes.push(
            "No classical rows: stage `classical` has not run (armcal classical IMAGES POSES --board COLSxROWS --square MM --work DIR)."
                .to_string(),
        ),
    }
    rows.push(armcal_row(&input.armcal));
    if let Some((c, found)) = input.classical {
        board_checks(c, found, &mut rows);
    }
    fill_comparisons(&mut rows, &input.armcal, classical, truth);
    let every = input.holdout_every;
    let mut holdout = Vec::new();
    if every >= 2 {
        holdout.extend(input.armcal_holdout.map(armcal_holdout_row));
        if let Some(h) = classical.and_then(|c| c.holdout.as_ref()) {
            holdout.push(HoldoutResult {
                method: "classical joint fit (chessboard)".into(),
                train_views: h.train_images.len(),
                test_views: h.test_images.len(),
                fit_rms_px: h.fit_rms_px,
                prediction: h.prediction.clone(),
            });
        }
    }
    CompareArtifact {
        rows,
        holdout_every: every,
        holdout,
        ground_truth: input.truth.as_ref().map(|(_, p)| p.clone()),
        notes,
    }
}

/// The rotation (deg) and translation (mm) between two hand-eye transforms.
pub fn hand_eye_diff(a: &Rigid, b: &Rigid) -> [f64; 2] {
    [
        angle_between_deg(
            &a.rotation.to_rotation_matrix(),
            &b.rotation.to_rotation_matrix(),
        ),
        (a.translation.vector - b.translation.vector).norm(),
    ]
}

/// A row's errors against the ground truth.
pub fn truth_error(
    truth: &GroundTruth,
    intrinsics: Option<&Intrinsics>,
    hand_from_cam: Option<&Rigid>,
) -> TruthError {
    let t = &truth.camera.intrinsics;
    let hand_eye = hand_from_cam.map(|h| hand_eye_diff(h, &truth.hand_from_cam));
    TruthError {
        focal_pct: intrinsics.map(|c| {
            [
                100.0 * (c.alpha_u - t.alpha_u) / t.alpha_u,
                100.0 * (c.alpha_v - t.alpha_v) / t.alpha_v,
            ]
        }),
        principal_point_px: intrinsics.map(|c| (c.u0 - t.u0).hypot(c.v0 - t.v0)),
        rotation_deg: hand_eye.map(|d| d[0]),
        translation_mm: hand_eye.map(|d| d[1]),
    }
}

/// armcal's row of the hold-out table from its self-check (or the same check run again),
/// through the hand-eye transform it recommends for the reported poses: the one refitted for
/// them where it predicts the held-out views better, else the fit's.
pub fn armcal_holdout_row(h: &crate::calibrate::Holdout) -> HoldoutResult {
    let (method, fit_rms_px, prediction) =
        match (&h.reported_poses, h.reported_poses_predict_better()) {
            (Some(r), Some(true)) => (
                "armcal (pattern-free, hand-eye for the poses as reported)",
                r.fit_rms_px,
                &r.prediction,
            ),
            _ => ("armcal (pattern-free)", h.fit_rms_px, &h.prediction),
        };
    HoldoutResult {
        method: method.into(),
        train_views: h.train_views,
        test_views: h.test_views,
        fit_rms_px,
        prediction: prediction.clone(),
    }
}

/// The chessboard baselines' rows: calibrateCamera and its variants, the hand-eye methods,
/// the joint fit.
pub fn classical_rows(c: &Baseline) -> Vec<Row> {
    let mut rows = Vec::new();
    let intrinsic_row = |label: String, k: &crate::classical::IntrinsicCalibration| Row {
        views: Some(k.views.len()),
        intrinsics: Some(k.intrinsics),
        intrinsics_std: k.intrinsics_std,
        distortion: Some(k.distortion),
        rms_px: Some(k.rms_px),
        ..Row::new(label, RowKind::Classical)
    };
    rows.push(intrinsic_row(
        "calibrateCamera, all views".into(),
        &c.all_views,
    ));
    if let Some(b) = &c.bowed {
        rows.push(intrinsic_row(
            format!(
                "calibrateCamera's model, bowed board (corners {:+.2}..{:+.2} mm off the plane)",
                b.corner_heights_mm[0], b.corner_heights_mm[1]
            ),
            &b.calibration,
        ));
    }
    if let Some(r) = &c.released {
        let b = &r.board;
        rows.push(intrinsic_row(
            format!(
                "calibrateCameraRO, board points refined (out of plane {:+.2}..{:+.2} mm)",
                b.out_of_plane_mm[0], b.out_of_plane_mm[1]
            ),
            &r.calibration,
        ));
    }
    let n = c.subsets.len();
    for (s, k) in c.subsets.iter().enumerate() {
        rows.push(intrinsic_row(
            format!("calibrateCamera, subset {} of {n}", s + 1),
            k,
        ));
    }
    for e in &c.hand_eye {
        rows.push(Row {
            views: Some(c.images.len()),
            hand_from_cam: Some((&e.hand_from_cam).into()),
            ..Row::new(format!("hand-eye {}", e.method.label()), RowKind::Classical)
        });
    }
    let j = &c.joint;
    rows.push(Row {
        views: Some(c.images.len()),
        intrinsics: Some(j.model.intrinsics),
        intrinsics_std: Some(intrinsics_std(&j.std_dev)),
        distortion: Some(j.model.distortion),
        hand_from_cam: Some((&j.model.cam_from_hand.inverse()).into()),
        hand_eye_rotation_std_deg: Some(j.hand_eye_rotation_std_deg),
        rms_px: Some(j.rms_px),
        ..Row::new("joint fit, poses fixed", RowKind::Classical)
    });
    rows
}

fn armcal_row(a: &ArmcalCalibration) -> Row {
    Row {
        views: Some(a.views),
        intrinsics: Some(a.intrinsics),
        intrinsics_std: Some(intrinsics_std(a.std_dev)),
        distortion: Some(a.distortion),
        hand_from_cam: Some((&a.hand_from_cam).into()),
        hand_eye_rotation_std_deg: Some(a.hand_eye_rotation_std_deg),
        rms_px: Some(a.rms_px),
        ..Row::new("armcal, pattern-free", RowKind::Armcal)
    }
}

/// The intrinsics' standard deviations from a fit's table of them (0 where held fixed).
fn intrinsics_std(std_dev: &BTreeMap<String, f64>) -> Intrinsics {
    let s = |k: &str| std_dev.get(k).copied().unwrap_or(0.0);
    Intrinsics {
        alpha_u: s("alpha_u"),
        alpha_v: s("alpha_v"),
        skew: s("skew"),
        u0: s("u0"),
        v0: s("v0"),
    }
}

/// Each row's camera model judged on the chessboard corners of the views the classical stage
/// used (in the order it settled on), from calibrateCamera's board poses.
fn board_checks(c: &Baseline, found: &[ImageCorners], rows: &mut [Row]) {
    use rayon::prelude::*;
    let object = c.board.object_points();
    let corners: Vec<Vec<[f64; 2]>> = c
        .all_views
        .views
        .iter()
        .filter_map(|&i| {
            let f = found.get(i)?;
            let k = f.corners.as_ref()?;
            Some(if c.reversed.contains(&f.image) {
                reversed(k)
            } else {
                k.clone()
            })
        })
        .collect();
    if corners.len() != c.all_views.cam_from_target.len() {
        // The corners no longer match the classical stage's views (rerun it).
        return;
    }
    let views: Vec<(&[[f64; 2]], Rigid)> = corners
        .iter()
        .zip(&c.all_views.cam_from_target)
        .map(|(k, p)| (k.as_slice(), *p))
        .collect();
    rows.par_iter_mut().for_each(|r| {
        if let (Some(intrinsics), Some(distortion)) = (r.intrinsics, r.distortion) {
            let camera = Camera {
                width: c.image_width,
                height: c.image_height,
                intrinsics,
                distortion,
            };
            r.board_check = Some(pnp::check(&camera, &object, &views).corners);
        }
    });
}

/// The ray through the image centre of a camera of armcal's image size, in the hand frame.
fn centre_ray(
    image_size: (u32, u32),
    intrinsics: Intrinsics,
    distortion: Distortion,
    hand_from_cam: &Rigid,
) -> Option<nalgebra::Vector3<f64>> {
    let centre = nalgebra::Point2::new(image_size.0 as f64 / 2.0, image_size.1 as f64 / 2.0);
    let camera = Camera {
        width: image_size.0,
        height: image_size.1,
        intrinsics,
        distortion,
    };
    camera
        .unproject(centre)
        .map(|n| hand_from_cam.rotation * nalgebra::Vector3::new(n.x, n.y, 1.0))
}

/// Fills in every row's comparisons once all rows are there: against armcal's hand-eye and
/// centre ray, against the classical joint fit's hand-eye, and against the ground truth.
fn fill_comparisons(
    rows: &mut [Row],
    armcal: &ArmcalCalibration,
    classical: Option<&Baseline>,
    truth: Option<&GroundTruth>,
) {
    let armcal_he = armcal.hand_from_cam;
    let size = armcal.image_size;
    let armcal_ray = centre_ray(size, armcal.intrinsics, armcal.distortion, &armcal_he);
    // A hand-eye row has no camera model of its own: it takes calibrateCamera's.
    let fallback = classical.map(|c| (c.all_views.intrinsics, c.all_views.distortion));
    let joint_he = classical.map(|c| c.joint.model.cam_from_hand.inverse());
    for r in rows.iter_mut() {
        let h = r.hand_from_cam.map(|m| m.to_rigid());
        if let Some(h) = &h {
            if r.kind != RowKind::Armcal {
                r.vs_armcal = Some(hand_eye_diff(h, &armcal_he));
                let model = match (r.intrinsics, r.distortion) {
                    (Some(i), Some(d)) => Some((i, d)),
                    _ => fallback,
                };
                if let (Some((i, d)), Some(a)) = (model, armcal_ray) {
                    r.centre_ray_vs_armcal_deg =
                        centre_ray(size, i, d, h).map(|b| a.angle(&b).to_degrees());
                }
            }
            if let Some(j) = &joint_he {
                r.vs_joint = Some(hand_eye_diff(h, j));
            }
        }
        if let (Some(t), true) = (truth, r.kind != RowKind::Truth) {
            r.truth_error = Some(truth_error(t, r.intrinsics.as_ref(), h.as_ref()));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    fn sample_truth() -> GroundTruth {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/poses/ground_truth.json");
        let bytes = std::fs::read(path).expect("the sample's ground truth");
        serde_json::from_slice(&bytes).expect("a ground truth")
    }

    #[test]
    fn armcal_is_compared_with_the_truth_and_its_holdout_tabled() {
        let truth = sample_truth();
        let t = truth.camera.intrinsics;
        // 1 % longer focal lengths, the principal point (3, 4) px off, the hand-eye turned by
        // 0.5 deg and moved by 2 mm.
        let intrinsics = Intrinsics {
            alpha_u: t.alpha_u * 1.01,
            alpha_v: t.alpha_v * 1.01,
            u0: t.u0 + 3.0,
            v0: t.v0 + 4.0,
            ..t
        };
        let turn = Rotation3::from_scaled_axis(Vector3::new(0.0, 0.5f64.to_radians(), 0.0));
        let hand_from_cam = crate::geometry::rigid::rigid(
            turn * truth.hand_from_cam.rotation.to_rotation_matrix(),
            truth.hand_from_cam.translation.vector + Vector3::new(0.0, 0.0, 2.0),
        );
        let std_dev: BTreeMap<String, f64> = [("alpha_u".to_string(), 0.5)].into();
        let holdout = Holdout {
            every: 4,
            train_views: 12,
            test_views: 4,
            fit_rms_px: 0.2,
            prediction: ErrorSummary::of(&[0.1, 0.3, 0.2]),
            weakly_triangulated: 0,
            fitted: None,
            reported_poses: None,
        };
        let input = CompareInput {
            armcal: ArmcalCalibration {
                image_size: (truth.camera.width, truth.camera.height),
                intrinsics,
                distortion: truth.camera.distortion,
                std_dev: &std_dev,
                hand_from_cam,
                hand_eye_rotation_std_deg: 0.1,
                rms_px: 0.2,
                views: 16,
            },
            armcal_holdout: Some(&holdout),
            classical: None,
            truth: Some((&truth, PathBuf::from("ground_truth.json"))),
            holdout_every: 4,
        };
        let a = compare(&input);
        let kinds: Vec<RowKind> = a.rows.iter().map(|r| r.kind).collect();
        assert_eq!(kinds, [RowKind::Truth, RowKind::Armcal]);
        let e = a.rows[1].truth_error.as_ref().expect("armcal's errors");
        let f = e.focal_pct.expect("focal errors");
        assert!(
            (f[0] - 1.0).abs() < 1e-9 && (f[1] - 1.0).abs() < 1e-9,
            "{e:?}"
        );
        assert!((e.principal_point_px.expect("a distance") - 5.0).abs() < 1e-9);
        assert!((e.rotation_deg.expect("an angle") - 0.5).abs() < 1e-9);
        assert!((e.translation_mm.expect("a distance") - 2.0).abs() < 1e-9);
        assert_eq!(a.rows[1].intrinsics_std.map(|s| s.alpha_u), Some(0.5));
        // The truth row is armcal's reference too: the same 0.5 deg and 2 mm.
        let d = a.rows[0].vs_armcal.expect("the truth against armcal");
        assert!(
            (d[0] - 0.5).abs() < 1e-9 && (d[1] - 2.0).abs() < 1e-9,
            "{d:?}"
        );
        assert!(a.notes[0].starts_with("No classical rows"), "{:?}", a.notes);
        assert_eq!(a.holdout.len(), 1);
        assert_eq!(a.holdout[0].prediction.median_px, 0.2);
        // The tables carry each part.
        let md = markdown(&a);
        for part in [
            "## Intrinsics",
            "## Hand-eye",
            "## Errors against the ground truth",
            "## Hold-out: every 4th image",
        ] {
            assert!(md.contains(part), "{part} missing from:\n{md}");
        }
        // Without a hold-out interval, no hold-out row even where one is given.
        let off = compare(&CompareInput {
            holdout_every: 0,
            ..input
        });
        assert!(off.holdout.is_empty());
    }
}

use super::*;
use crate::tracks::TrackObs;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

/// The camera of the synthetic sequences: the sample's (640x480, f 800, OpenCV distortion).
fn camera() -> Camera {
    crate::render::RenderOptions::default().camera
}

fn cam_from_hand_truth() -> Rigid {
    rigid(
        Rotation3::from_scaled_axis(Vector3::new(0.26, -0.27, 0.38)),
        Vector3::new(-40.0, 25.0, 70.0),
    )
}

/// A camera `distance` mm from the origin of the base frame, looking at it from the direction
/// at `azimuth` and `tilt` (rad), turned by `roll` about its axis: cam_from_base.
fn looking_at_origin(distance: f64, azimuth: f64, tilt: f64, roll: f64) -> Rigid {
    let c = Vector3::new(
        distance * tilt.sin() * azimuth.cos(),
        distance * tilt.sin() * azimuth.sin(),
        distance * tilt.cos(),
    );
    let z = (-c).normalize();
    let up = Vector3::new(-azimuth.sin(), azimuth.cos(), 0.0);
    let x0 = up.cross(&z).normalize();
    let y0 = z.cross(&x0);
    let (x, y) = (
        x0 * roll.cos() + y0 * roll.sin(),
        -x0 * roll.sin() + y0 * roll.cos(),
    );
    let base_from_cam = Matrix3::from_columns(&[x, y, z]);
    let r = Rotation3::from_matrix_unchecked(base_from_cam.transpose());
    rigid(r, -(r * c))
}

/// A sequence of `views` images of a textured plane (z = 0 in the base frame, points on a
/// grid) and, where `relief`, as many points above it; pixels with `noise` px of Gaussian
/// noise. Returns the tracks and the reported base_from_hand per image.
fn plane_sequence(views: usize, relief: bool, noise: f64, seed: u64) -> (Vec<Track>, Vec<Rigid>) {
    let cam = camera();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let unit = Normal::new(0.0, 1.0).unwrap_or_else(|_| unreachable!());
    let hand_from_cam = cam_from_hand_truth().inverse();
    let cam_from_base: Vec<Rigid> = (0..views)
        .map(|k| {
            let a = k as f64 / views as f64 * std::f64::consts::TAU;
            looking_at_origin(
                750.0 + 40.0 * (k % 3) as f64,
                a,
                0.25 + 0.15 * (k % 2) as f64,
                0.4 * (a * 2.0).sin(),
            )
        })
        .collect();
    let base_from_hand: Vec<Rigid> = cam_from_base
        .iter()
        .map(|c| c.inverse() * hand_from_cam.inverse())
        .collect();
    let mut points = Vec::new();
    for i in 0..25 {
        for j in 0..25 {
            let (x, y) = (-360.0 + 30.0 * i as f64, -360.0 + 30.0 * j as f64);
            points.push(Point3::new(x, y, 0.0));
            if relief && (i + j) % 2 == 0 {
                points.push(Point3::new(
                    x + 7.0,
                    y + 3.0,
                    40.0 + 2.0 * ((i * j) % 40) as f64,
                ));
            }
        }
    }
    let tracks = points
        .iter()
        .map(|q| {
            (0..views)
                .filter_map(|v| {
                    let p = cam.project(&(cam_from_base[v] * q))?;
                    let inside = p.x >= 0.0 && p.y >= 0.0 && p.x < 640.0 && p.y < 480.0;
                    inside.then(|| TrackObs {
                        image: v,
                        feature: 0,
                        x: [
                            p.x + noise * unit.sample(&mut rng),
                            p.y + noise * unit.sample(&mut rng),
                        ],
                    })
                })
                .collect::<Track>()
        })
        .filter(|t| t.len() >= 2)
        .collect();
    (tracks, base_from_hand)
}

/// The angle between two rotations, deg, and the distance between two translations, mm.
fn hand_eye_error(a: &Rigid, b: &Rigid) -> (f64, f64) {
    (
        (a.rotation.inverse() * b.rotation).angle().to_degrees(),
        (a.translation.vector - b.translation.vector).norm(),
    )
}

/// A textured plane alone, which leaves a projective frame undetermined, gives the camera and
/// the hand-eye transform from the pairs' epipolar geometry and the robot's motions.
#[test]
fn a_plane_alone_calibrates_from_the_pairs_and_the_robot() {
    let (tracks, base_from_hand) = plane_sequence(14, false, 0.3, 3);
    let o = EpipolarOptions::default();
    let pairs = pairs_from_tracks(&tracks, &base_from_hand, &o);
    assert!(pairs.len() >= 20, "{} pairs", pairs.len());
    let found = estimate(&pairs, 640, 480, &o).unwrap_or_else(|e| panic!("{e}"));
    let (c, truth) = (found.intrinsics, camera().intrinsics);
    assert!((c.alpha_u / truth.alpha_u - 1.0).abs() < 0.003, "{c:?}");
    assert!((c.alpha_v / truth.alpha_v - 1.0).abs() < 0.003, "{c:?}");
    assert!((c.u0 - truth.u0).hypot(c.v0 - truth.v0) < 3.0, "{c:?}");
    let (rot, trans) = hand_eye_error(&found.cam_from_hand, &cam_from_hand_truth());
    // The start, before any metric fit: the translation is the weakest (the motions rotate by
    // 20 to 40 deg).
    assert!(
        rot < 0.2 && trans < 6.0,
        "hand-eye {rot} deg, {trans} mm off"
    );
    assert!(
        found.median_px < 0.4,
        "median Sampson error {} px",
        found.median_px
    );
    // The lens: k1 and k2 trade off against each other, their displacement at the image's
    // corner (about 10 px there) does not. The epipolar constraint sees distortion only across
    // the epipolar lines, not along them, so the start holds it to a few pixels; the metric fit,
    // which reprojects, takes it the rest of the way.
    let r2 =
        ((640.0 - truth.u0) / truth.alpha_u).powi(2) + ((480.0 - truth.v0) / truth.alpha_v).powi(2);
    let shift = |d: &Distortion| (d.k1 * r2 + d.k2 * r2 * r2) * r2.sqrt() * truth.alpha_u;
    let (found_px, true_px) = (shift(&found.distortion), shift(&camera().distortion));
    assert!(
        (found_px - true_px).abs() < 3.0,
        "corner displacement {found_px} px, truth {true_px} px"
    );
}

/// The tracks triangulated through the robot poses with the start's camera lie where the
/// scene is: the plane's points at z = 0 to a millimetre.
#[test]
fn the_tracks_are_triangulated_through_the_robot_poses() {
    let (tracks, base_from_hand) = plane_sequence(10, true, 0.0, 5);
    let start = EpipolarStart {
        intrinsics: camera().intrinsics,
        distortion: camera().distortion,
        cam_from_hand: cam_from_hand_truth(),
        pairs: 0,
        correspondences: 0,
        median_px: 0.0,
        within_1px: 1.0,
        starts: Vec::new(),
    };
    let points = triangulate_tracks(&start, &tracks, &base_from_hand);
    assert!(
        points.len() > tracks.len() * 9 / 10,
        "{} of {}",
        points.len(),
        tracks.len()
    );
    let on_plane = points.iter().filter(|(_, q)| q.z.abs() < 1e-6).count();
    assert!(on_plane > 300, "{on_plane} points on the plane");
    assert!(points.iter().all(|(_, q)| q.z > -1e-6 && q.z < 200.0));
}

/// Pairs the hand did not move between, or that share too few tracks, are not kept.
#[test]
fn pairs_without_motion_or_correspondences_are_left_out() {
    let (tracks, mut base_from_hand) = plane_sequence(6, false, 0.0, 1);
    base_from_hand[1] = base_from_hand[0];
    let o = EpipolarOptions {
        max_partners: 100,
        ..EpipolarOptions::default()
    };
    let pairs = pairs_from_tracks(&tracks, &base_from_hand, &o);
    assert!(!pairs.iter().any(|p| (p.a, p.b) == (0, 1)));
    assert!(pairs.iter().all(|p| p.xa.len() >= 30 && p.xa.len() <= 200));
    let few = pairs_from_tracks(&tracks[..5], &base_from_hand, &o);
    assert!(few.is_empty());
    assert_eq!(
        estimate(&few, 640, 480, &o).unwrap_err(),
        EpipolarError::TooFewPairs { pairs: 0, min: 30 }
    );
}

/// A lens whose polynomial folds back inside the image maps two rays to one pixel: not a real
/// lens. The sample's lens (k1 -0.1, k2 0.02) grows to its corners; a fit gone into the fold
/// (k1 1.02, k2 -0.31 at f 78 px, as a wrong pose order once gave) does not.
#[test]
fn a_lens_that_folds_inside_the_image_is_not_real() {
    let cam = camera();
    assert!(lens_is_one_to_one(
        &cam.intrinsics,
        &cam.distortion,
        640,
        480
    ));
    let wide = Intrinsics {
        alpha_u: 77.7,
        alpha_v: 66.6,
        ..cam.intrinsics
    };
    let folded = Distortion {
        k1: 1.02,
        k2: -0.31,
        ..Distortion::default()
    };
    assert!(!lens_is_one_to_one(&wide, &folded, 640, 480));
    // The same lens at the sample's focal length folds only beyond the image's corners.
    assert!(lens_is_one_to_one(&cam.intrinsics, &folded, 640, 480));
}

/// Correspondences a camera cannot undistort count as far off, not as explained.
#[test]
fn correspondences_that_cannot_be_undistorted_are_unexplained() {
    let (tracks, base_from_hand) = plane_sequence(6, false, 0.0, 1);
    let o = EpipolarOptions::default();
    let pairs = pairs_from_tracks(&tracks, &base_from_hand, &o);
    let truth = EpipolarModel {
        intrinsics: camera().intrinsics,
        distortion: camera().distortion,
        cam_from_hand: cam_from_hand_truth(),
    };
    let r = residuals(&truth, &pairs);
    assert!(median_abs(&r) < 1e-6, "{}", median_abs(&r));
    let singular = EpipolarModel {
        intrinsics: Intrinsics {
            alpha_u: 0.0,
            ..camera().intrinsics
        },
        ..truth
    };
    assert!(residuals(&singular, &pairs)
        .iter()
        .all(|e| *e == UNEXPLAINED_PX));
}

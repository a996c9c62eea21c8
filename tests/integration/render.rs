//! The renderer: geometry against the camera model, determinism, the written poses, the
//! trajectories' motion check, and SIFT's yield on the bundled sample.

use crate::common;

use armcal::geometry::{Distortion, Rigid};
use armcal::motion::{check, MotionOptions, Verdict};
use armcal::poses::{read_poses, PoseOptions};
use armcal::render::scene::{DiscSpec, PlaneSpec, SceneSpec};
use armcal::render::texture::TextureSpec;
use armcal::render::trajectory::{hand_poses, look_at, MotionKind};
use armcal::render::{render_sequence, render_view, sample_rays, RenderOptions};
use nalgebra::{Point2, Point3};

/// A black plane z = 0 with small white discs lying 0.01 mm above it.
fn disc_scene(centers: &[[f64; 3]]) -> SceneSpec {
    SceneSpec {
        planes: vec![PlaneSpec {
            name: "black".into(),
            origin: [-2000.0, -2000.0, 0.0],
            u_axis: [1.0, 0.0, 0.0],
            v_axis: [0.0, 1.0, 0.0],
            size: [4000.0, 4000.0],
            texture: TextureSpec::Constant { value: 0.0 },
        }],
        discs: centers
            .iter()
            .map(|c| DiscSpec {
                center: [c[0], c[1], 0.01],
                normal: [0.0, 0.0, 1.0],
                radius: 1.5,
                value: 1.0,
            })
            .collect(),
        background: 0.0,
        ..Default::default()
    }
}

/// Intensity centroid of the blob around `near` (window of +-7 px), background subtracted.
fn centroid(img: &image::GrayImage, near: Point2<f64>, black: f64) -> Point2<f64> {
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    let (cx, cy) = (near.x.round() as i64, near.y.round() as i64);
    for y in cy - 7..=cy + 7 {
        for x in cx - 7..=cx + 7 {
            let w = (img.get_pixel(x as u32, y as u32)[0] as f64 - black).max(0.0);
            sw += w;
            sx += w * x as f64;
            sy += w * y as f64;
        }
    }
    Point2::new(sx / sw, sy / sw)
}

fn check_disc_centroids(distortion: Distortion) -> f64 {
    let mut o = RenderOptions {
        supersampling: 10,
        blur_sigma_px: 0.0,
        vignetting: 0.0,
        noise_sigma: 0.0,
        ..Default::default()
    };
    o.camera.distortion = distortion;
    // Looking straight down from 600 mm, so the discs spread over the whole image.
    let base_from_cam: Rigid = look_at(
        Point3::new(0.0, 0.0, 600.0),
        Point3::new(1e-3, 0.0, 0.0),
        0.3,
    );
    let cam_from_base = base_from_cam.inverse();
    let mut centers = Vec::new();
    for gx in -3..=3 {
        for gy in -2..=2 {
            centers.push([gx as f64 * 62.0 + 3.1, gy as f64 * 62.0 - 1.7, 0.0]);
        }
    }
    let scene = disc_scene(&centers).build(0);
    let rays = sample_rays(&o.camera, o.supersampling);
    let img = render_view(&scene, &o, &rays, &base_from_cam, 0);
    let mut worst: f64 = 0.0;
    let mut seen = 0;
    for c in &centers {
        let p = cam_from_base * Point3::new(c[0], c[1], 0.01);
        let proj = o.camera.project(&p).unwrap();
        if proj.x < 10.0 || proj.y < 10.0 || proj.x > 629.0 || proj.y > 469.0 {
            continue;
        }
        seen += 1;
        let got = centroid(&img, proj, o.black_level);
        worst = worst.max((got - proj).norm());
    }
    assert!(seen >= 20, "only {seen} discs in view");
    eprintln!("{seen} discs, worst centroid error {worst:.4} px");
    worst
}

#[test]
fn disc_centroids_land_on_their_projection_without_distortion() {
    let worst = check_disc_centroids(Distortion::default());
    assert!(worst < 0.05, "worst centroid error {worst:.4} px");
}

#[test]
fn disc_centroids_land_on_their_projection_with_distortion() {
    let d = Distortion {
        k1: -0.1,
        k2: 0.02,
        p1: 0.0008,
        p2: -0.0005,
        k3: 0.0,
    };
    let worst = check_disc_centroids(d);
    assert!(worst < 0.05, "worst centroid error {worst:.4} px");
}

fn small_options(seed: u64) -> RenderOptions {
    let mut o = RenderOptions {
        seed,
        images: 3,
        supersampling: 1,
        ..Default::default()
    };
    o.camera.width = 160;
    o.camera.height = 120;
    o.camera.intrinsics.alpha_u /= 4.0;
    o.camera.intrinsics.alpha_v /= 4.0;
    o.camera.intrinsics.u0 /= 4.0;
    o.camera.intrinsics.v0 /= 4.0;
    o
}

fn png_bytes(seq: &armcal::render::Sequence) -> Vec<Vec<u8>> {
    seq.images
        .iter()
        .map(|img| {
            let mut v = Vec::new();
            img.write_to(&mut std::io::Cursor::new(&mut v), image::ImageFormat::Png)
                .unwrap();
            v
        })
        .collect()
}

#[test]
fn same_seed_same_bytes_other_seed_other_sequence() {
    let scene = SceneSpec::from_toml(armcal::render::scene::DEFAULT_SCENE).unwrap();
    let a = render_sequence(&scene, &small_options(5)).unwrap();
    let b = render_sequence(&scene, &small_options(5)).unwrap();
    let c = render_sequence(&scene, &small_options(6)).unwrap();
    assert_eq!(png_bytes(&a), png_bytes(&b));
    assert_eq!(
        serde_json::to_string(&a.truth).unwrap(),
        serde_json::to_string(&b.truth).unwrap()
    );
    let (pa, pc) = (png_bytes(&a), png_bytes(&c));
    assert!(
        pa.iter().zip(&pc).all(|(x, y)| x != y),
        "another seed must change every image"
    );
    assert_ne!(a.truth.base_from_hand_true, c.truth.base_from_hand_true);
}

#[test]
fn bundled_pose_file_reads_back_as_the_ground_truth() {
    let truth = common::sample_truth();
    let records = read_poses(
        &common::root().join("poses/poses.txt"),
        &PoseOptions::default(),
    )
    .unwrap();
    assert_eq!(records.len(), truth.images.len());
    for (r, t) in records.iter().zip(&truth.base_from_hand_reported) {
        let d = (r.base_from_hand.to_homogeneous() - t.to_homogeneous())
            .abs()
            .max();
        assert!(d < 1e-9, "pose differs by {d}");
    }
    // The reported poses carry the robot noise of the defaults: about 0.02 deg and 0.05 mm.
    let worst_deg = truth
        .base_from_hand_true
        .iter()
        .zip(&truth.base_from_hand_reported)
        .map(|(a, b)| a.rotation.angle_to(&b.rotation).to_degrees())
        .fold(0.0, f64::max);
    assert!(
        worst_deg > 0.005 && worst_deg < 0.15,
        "robot noise {worst_deg} deg"
    );
    let images = armcal::imageio::list_images(&common::root().join("images")).unwrap();
    assert_eq!(images, truth.images);
}

#[test]
fn motion_check_passes_on_the_default_trajectory_and_fails_on_each_degeneracy() {
    let opts = MotionOptions::default();
    let verdict = |kind: MotionKind| {
        let mut o = RenderOptions::default();
        o.trajectory.motion = kind;
        o.robot_noise_deg = 0.0;
        o.robot_noise_mm = 0.0;
        check(&hand_poses(&o).0, &opts)
    };
    let general = verdict(MotionKind::General);
    assert_eq!(general.verdict, Verdict::Pass, "{}", general.summary());
    let translation = verdict(MotionKind::Translation);
    assert_eq!(translation.verdict, Verdict::Fail);
    assert_eq!(translation.rotating_motions, 0);
    let one_axis = verdict(MotionKind::OneAxis);
    assert_eq!(one_axis.verdict, Verdict::Fail);
    assert!(
        one_axis.max_axis_angle_deg < 1e-4,
        "{}",
        one_axis.max_axis_angle_deg
    );
    assert!(
        one_axis.max_axial_ratio > 0.1,
        "the screw must translate along its axis"
    );
    let orbit = verdict(MotionKind::Orbit);
    assert_eq!(orbit.verdict, Verdict::Fail);
    assert!(orbit.max_axis_angle_deg > 20.0);
    assert!(orbit.max_axial_ratio < 1e-5, "{}", orbit.max_axial_ratio);
    // The bundled sample passes too.
    let truth = common::sample_truth();
    assert_eq!(
        check(&truth.base_from_hand_reported, &opts).verdict,
        Verdict::Pass
    );
}

#[test]
fn sift_finds_over_1000_features_in_each_sample_image() {
    use opencv::core::{Mat, Vector};
    use opencv::features2d::SIFT;
    use opencv::prelude::*;
    let truth = common::sample_truth();
    let mut sift = SIFT::create(0, 3, 0.04, 10.0, 1.6).unwrap();
    for name in &truth.images {
        let path = common::root().join("images").join(name);
        let img =
            opencv::imgcodecs::imread(path.to_str().unwrap(), opencv::imgcodecs::IMREAD_GRAYSCALE)
                .unwrap();
        assert_eq!((img.cols(), img.rows()), (640, 480));
        let mut kp = Vector::new();
        let mut desc = Mat::default();
        sift.detect_and_compute(&img, &Mat::default(), &mut kp, &mut desc, false)
            .unwrap();
        eprintln!("{name}: {} SIFT features", kp.len());
        assert!(kp.len() >= 1000, "{name}: {} SIFT features", kp.len());
    }
}

/// The lab scene without its chessboard (`armcal-bench sigmas --no-board`): the same views,
/// the images differing only where the board lay, and no board corners in the truth.
#[test]
fn the_lab_sequence_without_its_board_differs_only_where_the_board_lay() {
    let (with, board) = armcal::render::lab_board_sequence(1, 2, 0.0, 0.0, 0.0).unwrap();
    let (without, _) = armcal::render::lab_sequence(1, 2, 0.0, 0.0, 0.0, false).unwrap();
    assert!(with.truth.chessboard_corners.is_some());
    assert!(without.truth.chessboard_corners.is_none());
    assert_eq!(
        with.truth.base_from_hand_true,
        without.truth.base_from_hand_true
    );
    let truth = &with.truth;
    let (o, u, v) = (
        nalgebra::Vector3::from(board.origin),
        nalgebra::Vector3::from(board.u_axis).normalize(),
        nalgebra::Vector3::from(board.v_axis).normalize(),
    );
    let [w, h] = board.extent_mm();
    let cams_from_base = common::true_cam_from_base(truth);
    for (i, (a, b)) in with.images.iter().zip(&without.images).enumerate() {
        let cam_from_base = cams_from_base[i];
        // The board's outline in the image, with a margin for the pixel's footprint.
        let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
        for (s, t) in [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)] {
            let p = truth
                .camera
                .project(&(cam_from_base * Point3::from(o + u * s + v * t)))
                .unwrap();
            lo = [lo[0].min(p.x - 2.0), lo[1].min(p.y - 2.0)];
            hi = [hi[0].max(p.x + 2.0), hi[1].max(p.y + 2.0)];
        }
        let (mut inside, mut outside) = (0usize, 0usize);
        for (x, y, pa) in a.enumerate_pixels() {
            if pa.0[0] == b.get_pixel(x, y).0[0] {
                continue;
            }
            let (xf, yf) = (x as f64, y as f64);
            if xf >= lo[0] && xf <= hi[0] && yf >= lo[1] && yf <= hi[1] {
                inside += 1;
            } else {
                outside += 1;
            }
        }
        assert_eq!(
            outside, 0,
            "image {i}: {outside} pixels differ away from the board"
        );
        assert!(
            inside > 5000,
            "image {i}: only {inside} pixels differ where the board lay"
        );
    }
}

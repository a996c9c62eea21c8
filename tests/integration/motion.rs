//! The motion check (section 4.1) on crafted motions and on tabb1.

use crate::common;

use armcal::geometry::rigid::rigid;
use armcal::geometry::Rigid;
use armcal::motion::{check, relative_motions, MotionOptions, Verdict};
use armcal::poses::{read_poses, Direction, PoseOptions};
use nalgebra::{Rotation3, Vector3};

/// Hand poses whose motions B_1i are exactly `motions` (B_1i = hand_i_from_hand_1).
fn poses_from_motions(motions: &[Rigid]) -> Vec<Rigid> {
    let first = rigid(
        Rotation3::from_scaled_axis(Vector3::new(0.2, -0.4, 1.0)),
        Vector3::new(500.0, 100.0, 400.0),
    );
    std::iter::once(first)
        .chain(motions.iter().map(|b| first * b.inverse()))
        .collect()
}

fn motion(axis: Vector3<f64>, deg: f64, t: Vector3<f64>) -> Rigid {
    rigid(
        Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), deg.to_radians()),
        t,
    )
}

#[test]
fn relative_motions_follow_the_conventions() {
    let m = [
        motion(Vector3::x(), 20.0, Vector3::new(1.0, 2.0, 3.0)),
        motion(Vector3::y(), 30.0, Vector3::new(0.0, 5.0, 0.0)),
    ];
    let poses = poses_from_motions(&m);
    let b = relative_motions(&poses);
    assert!(
        (b[0].to_homogeneous() - nalgebra::Matrix4::identity())
            .abs()
            .max()
            < 1e-12
    );
    for (got, want) in b[1..].iter().zip(&m) {
        assert!((got.to_homogeneous() - want.to_homogeneous()).abs().max() < 1e-9);
    }
}

#[test]
fn general_motions_pass_with_exact_figures() {
    let m = [
        motion(Vector3::x(), 20.0, Vector3::new(30.0, 40.0, 0.0)),
        motion(Vector3::y(), 35.0, Vector3::new(10.0, 0.0, 0.0)),
        motion(
            Vector3::new(1.0, 1.0, 1.0),
            15.0,
            Vector3::new(0.0, 0.0, 50.0),
        ),
    ];
    let r = check(&poses_from_motions(&m), &MotionOptions::default());
    assert_eq!(r.verdict, Verdict::Pass, "{}", r.summary());
    assert!(r.reasons.is_empty());
    assert!((r.motions[0].rotation_deg - 20.0).abs() < 1e-9);
    assert!(
        (r.motions[0].axial_ratio - 0.6).abs() < 1e-9,
        "{}",
        r.motions[0].axial_ratio
    );
    assert!((r.motions[1].axial_ratio - 0.0).abs() < 1e-9);
    assert!((r.max_axis_angle_deg - 90.0).abs() < 1e-9);
    assert_eq!(r.max_axis_angle_pair, Some((1, 2)));
    assert!((r.max_axial_ratio - 0.6).abs() < 1e-9);
    assert!((r.motions[2].axial_ratio - 1.0 / 3f64.sqrt()).abs() < 1e-9);
    assert_eq!(r.max_axial_motion, Some(1));
}

#[test]
fn parallel_axes_fail() {
    let m = [
        motion(Vector3::z(), 20.0, Vector3::new(0.0, 10.0, 40.0)),
        motion(Vector3::z(), -35.0, Vector3::new(10.0, 0.0, 5.0)),
        motion(Vector3::z(), 50.0, Vector3::new(3.0, 0.0, -20.0)),
    ];
    let r = check(&poses_from_motions(&m), &MotionOptions::default());
    assert_eq!(r.verdict, Verdict::Fail);
    assert!(r.max_axis_angle_deg < 1e-6);
    assert!(r.axis_singular_values[1] < 1e-6);
    assert_eq!(
        r.reasons,
        vec!["all rotation axes are parallel (largest angle between two 0.00 deg, below 1 deg): rotate the hand about a second axis".to_string()]
    );
}

#[test]
fn pure_translations_fail() {
    let m = [
        motion(Vector3::z(), 0.0, Vector3::new(100.0, 0.0, 0.0)),
        motion(Vector3::z(), 0.0, Vector3::new(0.0, 80.0, 10.0)),
    ];
    let r = check(&poses_from_motions(&m), &MotionOptions::default());
    assert_eq!(r.verdict, Verdict::Fail);
    assert_eq!(r.rotating_motions, 0);
    assert_eq!(
        r.reasons,
        vec![
            "0 motion(s) rotate by 1 deg or more; the solution needs two with non-parallel axes"
                .to_string()
        ]
    );
}

#[test]
fn translations_orthogonal_to_their_axes_fail() {
    let m = [
        motion(Vector3::x(), 20.0, Vector3::new(0.0, 40.0, 30.0)),
        motion(Vector3::y(), 35.0, Vector3::new(10.0, 0.0, -60.0)),
        motion(Vector3::z(), 25.0, Vector3::new(10.0, 5.0, 0.0)),
    ];
    let r = check(&poses_from_motions(&m), &MotionOptions::default());
    assert_eq!(r.verdict, Verdict::Fail);
    assert!(r.max_axial_ratio < 1e-9);
    assert_eq!(r.reasons.len(), 1);
    assert!(
        r.reasons[0].starts_with("every translation is orthogonal to its rotation axis"),
        "{}",
        r.reasons[0]
    );
}

#[test]
fn nearly_parallel_axes_are_weak() {
    let tilt = 5f64.to_radians();
    let m = [
        motion(Vector3::z(), 20.0, Vector3::new(0.0, 10.0, 40.0)),
        motion(
            Vector3::new(tilt.sin(), 0.0, tilt.cos()),
            30.0,
            Vector3::new(0.0, 0.0, 40.0),
        ),
    ];
    let r = check(&poses_from_motions(&m), &MotionOptions::default());
    assert_eq!(r.verdict, Verdict::Weak, "{}", r.summary());
    assert!((r.max_axis_angle_deg - 5.0).abs() < 1e-6);
    // A stricter threshold turns it into a failure.
    let strict = MotionOptions {
        fail_axis_angle_deg: 6.0,
        ..Default::default()
    };
    assert_eq!(
        check(&poses_from_motions(&m), &strict).verdict,
        Verdict::Fail
    );
}

#[test]
fn tabb1_passes_with_axes_close_to_one_plane() {
    let Some(dir) = common::tabb1("tabb1_passes_with_axes_close_to_one_plane") else {
        return;
    };
    let o = PoseOptions {
        direction: Direction::HandFromBase,
        ..Default::default()
    };
    let poses: Vec<Rigid> = read_poses(&dir.join("robot_cali.txt"), &o)
        .unwrap()
        .iter()
        .map(|r| r.base_from_hand)
        .collect();
    let r = check(&poses, &MotionOptions::default());
    eprintln!("{}", r.summary());
    assert_eq!(r.verdict, Verdict::Pass);
    assert_eq!(r.motions.len(), 87);
    assert!(r.max_axis_angle_deg > 45.0);
    // DATASET.md: the rotation axes lie close to one plane.
    assert!(
        r.axis_singular_values[2] < 0.1,
        "{:?}",
        r.axis_singular_values
    );
    assert!(
        r.axis_singular_values[1] > 0.3,
        "{:?}",
        r.axis_singular_values
    );
}

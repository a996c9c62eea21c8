//! Every pose format reads a known pose back to 1e-9; direction and unit options; each kind of
//! bad input gives its exact error.

use crate::common;

use std::path::{Path, PathBuf};

use armcal::geometry::rigid::rigid;
use armcal::geometry::rotation::to_kuka_abc;
use armcal::geometry::Rigid;
use armcal::poses::{
    pair_with_images, read_poses, AngleUnit, Direction, LengthUnit, PoseFormat, PoseOptions,
};
use nalgebra::{Rotation3, UnitQuaternion, Vector3};

fn known() -> Rigid {
    rigid(
        Rotation3::from_scaled_axis(Vector3::new(0.3, -0.5, 0.8)),
        Vector3::new(412.5, -120.25, 633.0),
    )
}

fn other() -> Rigid {
    rigid(
        Rotation3::from_scaled_axis(Vector3::new(-1.1, 0.2, 2.5)),
        Vector3::new(-35.0, 800.125, 12.0),
    )
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn opts(format: PoseFormat) -> PoseOptions {
    PoseOptions {
        format,
        ..Default::default()
    }
}

fn assert_close(got: &Rigid, want: &Rigid) {
    let d = (got.to_homogeneous() - want.to_homogeneous()).abs().max();
    assert!(d < 1e-9, "pose differs by {d:e}:\n{got}\nvs\n{want}");
}

fn read_two(path: &Path, o: &PoseOptions) -> Vec<Rigid> {
    let r = read_poses(path, o).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.len(), 2);
    r.iter().map(|r| r.base_from_hand).collect()
}

fn matrix_line(p: &Rigid) -> String {
    let m = p.to_homogeneous();
    (0..4)
        .flat_map(|r| (0..4).map(move |c| (r, c)))
        .map(|(r, c)| format!("{:.15}", m[(r, c)]))
        .collect::<Vec<_>>()
        .join(" ")
}

fn quat(p: &Rigid) -> UnitQuaternion<f64> {
    p.rotation
}

#[test]
fn matrix_sixteen_a_line_and_four_lines_with_count() {
    let d = tempfile::tempdir().unwrap();
    let one = write(
        d.path(),
        "a.txt",
        &format!(
            "# poses\n{}\n\n{}\n",
            matrix_line(&known()),
            matrix_line(&other())
        ),
    );
    let got = read_two(&one, &opts(PoseFormat::Auto));
    assert_close(&got[0], &known());
    assert_close(&got[1], &other());
    let mut four = String::from("2\n");
    for p in [known(), other()] {
        let m = p.to_homogeneous();
        for r in 0..4 {
            four += &format!(
                "{:.15} {:.15} {:.15} {:.15}\n",
                m[(r, 0)],
                m[(r, 1)],
                m[(r, 2)],
                m[(r, 3)]
            );
        }
        four += "\n";
    }
    let f = write(d.path(), "b.txt", &four);
    let got = read_two(&f, &opts(PoseFormat::Matrix));
    assert_close(&got[0], &known());
    assert_close(&got[1], &other());
    assert_eq!(
        armcal::poses::detect_format(&f).unwrap(),
        PoseFormat::Matrix
    );
}

#[test]
fn tum_both_quaternion_orders_in_metres() {
    let d = tempfile::tempdir().unwrap();
    let line = |p: &Rigid, wxyz: bool| {
        let (t, q) = (p.translation.vector / 1000.0, quat(p));
        if wxyz {
            format!(
                "{:.15} {:.15} {:.15} {:.15} {:.15} {:.15} {:.15}",
                t.x, t.y, t.z, q.w, q.i, q.j, q.k
            )
        } else {
            format!(
                "{:.15} {:.15} {:.15} {:.15} {:.15} {:.15} {:.15}",
                t.x, t.y, t.z, q.i, q.j, q.k, q.w
            )
        }
    };
    for (wxyz, format) in [(false, PoseFormat::Tum), (true, PoseFormat::TumWxyz)] {
        let f = write(
            d.path(),
            "t.txt",
            &format!("{}\n{}\n", line(&known(), wxyz), line(&other(), wxyz)),
        );
        let got = read_two(&f, &opts(format));
        assert_close(&got[0], &known());
        assert_close(&got[1], &other());
    }
}

#[test]
fn ur_rotation_vector_metres_radians_with_p_brackets() {
    let d = tempfile::tempdir().unwrap();
    let line = |p: &Rigid| {
        let (t, r) = (p.translation.vector / 1000.0, p.rotation.scaled_axis());
        format!(
            "p[{:.15}, {:.15}, {:.15}, {:.15}, {:.15}, {:.15}]",
            t.x, t.y, t.z, r.x, r.y, r.z
        )
    };
    let f = write(
        d.path(),
        "ur.txt",
        &format!("{}\n{}\n", line(&known()), line(&other())),
    );
    let got = read_two(&f, &opts(PoseFormat::Ur));
    assert_close(&got[0], &known());
    assert_close(&got[1], &other());
}

#[test]
fn kuka_abc_millimetres_degrees() {
    let d = tempfile::tempdir().unwrap();
    let line = |p: &Rigid| {
        let t = p.translation.vector;
        let (a, b, c) = to_kuka_abc(&p.rotation.to_rotation_matrix());
        format!(
            "{:.15} {:.15} {:.15} {:.15} {:.15} {:.15}",
            t.x,
            t.y,
            t.z,
            a.to_degrees(),
            b.to_degrees(),
            c.to_degrees()
        )
    };
    let f = write(
        d.path(),
        "kuka.txt",
        &format!("{}\n{}\n", line(&known()), line(&other())),
    );
    let got = read_two(&f, &opts(PoseFormat::Kuka));
    assert_close(&got[0], &known());
    assert_close(&got[1], &other());
}

#[test]
fn abb_scalar_first_quaternion_millimetres() {
    let d = tempfile::tempdir().unwrap();
    let line = |p: &Rigid| {
        let (t, q) = (p.translation.vector, quat(p));
        format!(
            "{:.15} {:.15} {:.15} {:.15} {:.15} {:.15} {:.15}",
            t.x, t.y, t.z, q.w, q.i, q.j, q.k
        )
    };
    let f = write(
        d.path(),
        "abb.txt",
        &format!("{}\n{}\n", line(&known()), line(&other())),
    );
    let got = read_two(&f, &opts(PoseFormat::Abb));
    assert_close(&got[0], &known());
    assert_close(&got[1], &other());
}

#[test]
fn visp_folder_of_yaml_pose_vectors() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("visp");
    std::fs::create_dir(&dir).unwrap();
    for (k, p) in [known(), other()].iter().enumerate() {
        let (t, r) = (p.translation.vector / 1000.0, p.rotation.scaled_axis());
        let yaml = format!(
            "%YAML:1.0\nrows: 6\ncols: 1\ndata:\n  - [{:.15}]\n  - [{:.15}]\n  - [{:.15}]\n  - [{:.15}]\n  - [{:.15}]\n  - [{:.15}]\n",
            t.x, t.y, t.z, r.x, r.y, r.z
        );
        // Natural order: pose_fPe_2 must come before pose_fPe_10.
        write(&dir, &format!("pose_fPe_{}.yaml", [2, 10][k]), &yaml);
    }
    let got = read_two(&dir, &opts(PoseFormat::Auto));
    assert_close(&got[0], &known());
    assert_close(&got[1], &other());
}

#[test]
fn csv_with_each_rotation_layout_and_image_names() {
    let d = tempfile::tempdir().unwrap();
    let rows = |f: &dyn Fn(&Rigid) -> String| format!("{}\n{}\n", f(&known()), f(&other()));
    let cases: Vec<(String, String)> = vec![
        (
            "image,timestamp,tx,ty,tz,qx,qy,qz,qw".into(),
            rows(&|p| {
                let (t, q) = (p.translation.vector, quat(p));
                format!(
                    "img{}.png,0,{:.15},{:.15},{:.15},{:.15},{:.15},{:.15},{:.15}",
                    if p == &known() { 1 } else { 2 },
                    t.x,
                    t.y,
                    t.z,
                    q.i,
                    q.j,
                    q.k,
                    q.w
                )
            }),
        ),
        (
            "X,Y,Z,RX,RY,RZ".into(),
            rows(&|p| {
                let (t, r) = (p.translation.vector, p.rotation.scaled_axis());
                format!(
                    "{:.15},{:.15},{:.15},{:.15},{:.15},{:.15}",
                    t.x, t.y, t.z, r.x, r.y, r.z
                )
            }),
        ),
        (
            "x,y,z,r11,r12,r13,r21,r22,r23,r31,r32,r33".into(),
            rows(&|p| {
                let (t, m) = (
                    p.translation.vector,
                    p.rotation.to_rotation_matrix().into_inner(),
                );
                let r: Vec<String> = (0..3)
                    .flat_map(|i| (0..3).map(move |j| (i, j)))
                    .map(|(i, j)| format!("{:.15}", m[(i, j)]))
                    .collect();
                format!("{:.15},{:.15},{:.15},{}", t.x, t.y, t.z, r.join(","))
            }),
        ),
    ];
    for (header, body) in cases {
        let f = write(d.path(), "p.csv", &format!("{header}\n{body}"));
        let records =
            read_poses(&f, &opts(PoseFormat::Auto)).unwrap_or_else(|e| panic!("{header}: {e}"));
        assert_close(&records[0].base_from_hand, &known());
        assert_close(&records[1].base_from_hand, &other());
        if header.starts_with("image") {
            assert_eq!(records[1].image.as_deref(), Some("img2.png"));
        }
    }
}

#[test]
fn direction_and_unit_options() {
    let d = tempfile::tempdir().unwrap();
    let f = write(
        d.path(),
        "a.txt",
        &format!(
            "{}\n{}\n",
            matrix_line(&known().inverse()),
            matrix_line(&other().inverse())
        ),
    );
    let o = PoseOptions {
        direction: Direction::HandFromBase,
        ..opts(PoseFormat::Matrix)
    };
    let got = read_two(&f, &o);
    assert_close(&got[0], &known());
    // Metres, as a ROS tool writes a matrix file.
    let m = |p: &Rigid| {
        let mut p = *p;
        p.translation.vector /= 1000.0;
        matrix_line(&p)
    };
    let f = write(
        d.path(),
        "m.txt",
        &format!("{}\n{}\n", m(&known()), m(&other())),
    );
    let got = read_two(
        &f,
        &PoseOptions {
            length_unit: Some(LengthUnit::M),
            ..opts(PoseFormat::Matrix)
        },
    );
    assert_close(&got[1], &other());
    // UR rotation vectors given in degrees and millimetres.
    let line = |p: &Rigid| {
        let (t, r) = (
            p.translation.vector,
            p.rotation.scaled_axis() * (180.0 / std::f64::consts::PI),
        );
        format!(
            "{:.15} {:.15} {:.15} {:.15} {:.15} {:.15}",
            t.x, t.y, t.z, r.x, r.y, r.z
        )
    };
    let f = write(
        d.path(),
        "ur.txt",
        &format!("{}\n{}\n", line(&known()), line(&other())),
    );
    let o = PoseOptions {
        length_unit: Some(LengthUnit::Mm),
        angle_unit: Some(AngleUnit::Deg),
        ..opts(PoseFormat::Ur)
    };
    let got = read_two(&f, &o);
    assert_close(&got[0], &known());
    assert_close(&got[1], &other());
}

fn err(path: &Path, format: PoseFormat) -> String {
    read_poses(path, &opts(format))
        .map(|_| ())
        .unwrap_err()
        .to_string()
}

/// A UTF-8 byte-order mark (as Windows editors write it) is not part of the text.
#[test]
fn a_byte_order_mark_is_ignored() {
    let d = tempfile::tempdir().unwrap();
    let f = write(
        d.path(),
        "bom.txt",
        "\u{feff}1 0 0 5 0 1 0 6 0 0 1 7 0 0 0 1\n1 0 0 8 0 1 0 6 0 0 1 7 0 0 0 1\n",
    );
    for format in [PoseFormat::Auto, PoseFormat::Matrix] {
        let poses = read_poses(&f, &opts(format)).unwrap();
        assert_eq!(poses.len(), 2);
        assert_eq!(poses[1].base_from_hand.translation.vector.x, 8.0);
    }
}

#[test]
fn bad_rotations_and_numbers_give_their_exact_errors() {
    let d = tempfile::tempdir().unwrap();
    let p = |name: &str, text: &str| write(d.path(), name, text);
    let f = p("skew.txt", "1 0.01 0 5  0 1 0 6  0 0 1 7  0 0 0 1\n");
    assert_eq!(
        err(&f, PoseFormat::Matrix),
        format!("{}:1: the rotation is not orthonormal (largest |R^T R - I| entry 1.00e-2, tolerance 1e-3); check the numbers, or raise poses.rotation_tolerance if the file rounds heavily", f.display())
    );
    let f = p(
        "refl.txt",
        "1 0 0 5  0 1 0 6  0 0 1 7  0 0 0 1\n-1 0 0 5  0 1 0 6  0 0 1 7  0 0 0 1\n",
    );
    assert_eq!(
        err(&f, PoseFormat::Matrix),
        format!("{}:2: the rotation has determinant -1.0000, a reflection, not a rotation; check the sign of one axis", f.display())
    );
    let f = p("nan.txt", "1 0 0 nan  0 1 0 6  0 0 1 7  0 0 0 1\n");
    assert_eq!(
        err(&f, PoseFormat::Matrix),
        format!(
            "{}:1: the pose holds a number that is not finite (NaN or infinity)",
            f.display()
        )
    );
    // In a file of four lines a pose, the NaN's own line.
    let f = p("nan4.txt", "1 0 0 5\n0 1 0 6\n0 0 1 nan\n0 0 0 1\n");
    assert_eq!(
        err(&f, PoseFormat::Matrix),
        format!(
            "{}:3: the pose holds a number that is not finite (NaN or infinity)",
            f.display()
        )
    );
    let f = p("tok.txt", "0 0 0 0 0 0 1\n0 0 x 0 0 0 1\n");
    assert_eq!(
        err(&f, PoseFormat::Tum),
        format!("{}:2: `x` is not a number", f.display())
    );
    let f = p("short.txt", "0 0 0 0 0 0 1\n\n0 0 0 0 0 1\n");
    assert_eq!(
        err(&f, PoseFormat::Tum),
        format!(
            "{}:3: 6 numbers on this line; the format `tum` takes 7: tx ty tz qx qy qz qw",
            f.display()
        )
    );
    let f = p("quat.txt", "0 0 0 0 0 0 0.9\n");
    assert_eq!(err(&f, PoseFormat::Tum), format!("{}:1: the quaternion has norm 0.900000, not 1 (tolerance 1e-3); check the column order", f.display()));
    let f = p(
        "count.txt",
        "3\n1 0 0 5  0 1 0 6  0 0 1 7  0 0 0 1\n1 0 0 5  0 1 0 6  0 0 1 7  0 0 0 1\n",
    );
    assert_eq!(
        err(&f, PoseFormat::Matrix),
        format!(
            "{}:1: the count line says 3 poses but the file holds 2",
            f.display()
        )
    );
    let f = p("bottom.txt", "1 0 0 5  0 1 0 6  0 0 1 7  0 0 1 1\n");
    assert_eq!(
        err(&f, PoseFormat::Matrix),
        format!(
            "{}:1: the bottom row of a rigid transform must be 0 0 0 1, found 0 0 1 1",
            f.display()
        )
    );
    let f = p("seven.txt", "0 0 0 0 0 0 1\n");
    assert_eq!(
        err(&f, PoseFormat::Auto),
        format!("{}: cannot tell the format from the file (7 numbers a line fits more than one format (tum, tum-wxyz, abb take 7; ur, kuka take 6)); name it with --pose-format", f.display())
    );
    let f = p("empty.txt", "# nothing\n");
    assert_eq!(
        err(&f, PoseFormat::Tum),
        format!("{} holds no poses", f.display())
    );
}

#[test]
fn pairing_errors_are_exact() {
    let d = tempfile::tempdir().unwrap();
    let images: Vec<String> = ["a.png", "b.png"].iter().map(|s| s.to_string()).collect();
    let dir = d.path().join("imgs");
    let read = |name: &str, text: &str| {
        read_poses(&write(d.path(), name, text), &opts(PoseFormat::Tum)).unwrap()
    };
    let pair_err = |r: &[armcal::poses::PoseRecord]| {
        pair_with_images(r, &images, &dir)
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    let r = read("n.txt", "0 0 0 0 0 0 1\n");
    assert_eq!(
        pair_err(&r),
        format!("{} holds 1 poses but {} holds 2 images; give one pose per image, in image order, or name the images in the pose file", d.path().join("n.txt").display(), dir.display())
    );
    let r = read("dup.txt", "a.png 0 0 0 0 0 0 1\n./a.png 0 0 0 0 0 0 1\n");
    assert_eq!(
        pair_err(&r),
        format!(
            "{}:2: image a.png is named twice (first on line 1); each image takes one pose",
            d.path().join("dup.txt").display()
        )
    );
    let r = read("out.txt", "../secret.png 0 0 0 0 0 0 1\n");
    assert_eq!(
        pair_err(&r),
        format!("{}:1: image name ../secret.png resolves outside the images folder; name images relative to it", d.path().join("out.txt").display())
    );
    let r = read("unk.txt", "c.png 0 0 0 0 0 0 1\n");
    assert_eq!(
        pair_err(&r),
        format!(
            "{}:1: image c.png is not in the images folder {}",
            d.path().join("unk.txt").display(),
            dir.display()
        )
    );
    let r = read("ok.txt", "b.png 0 0 0 0 0 0 1\na.png 1 0 0 0 0 0 1\n");
    let paired = pair_with_images(&r, &images, &dir).unwrap();
    assert_eq!(paired[1].image, "a.png");
    assert!((paired[1].base_from_hand.translation.vector.x - 1000.0).abs() < 1e-9);
}

#[test]
fn tabb1_reads_as_hand_from_base_matrices() {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/tabb1/robot_cali.txt");
    if !p.is_file() {
        common::skip(
            "tabb1_reads_as_hand_from_base_matrices",
            "../shared/data/tabb1",
        );
        return;
    }
    let o = PoseOptions {
        direction: Direction::HandFromBase,
        ..Default::default()
    };
    let r = read_poses(&p, &o).unwrap();
    assert_eq!(r.len(), 88);
    // DATASET.md: the hand positions, so inverted, lie 0.5 m to 1 m from the base.
    for rec in &r {
        let d = rec.base_from_hand.translation.vector.norm();
        assert!((450.0..=1100.0).contains(&d), "line {}: {d} mm", rec.line);
    }
    assert_eq!(r[1].line, 7);
}

#[test]
fn tabb1_direction_gives_the_commanded_round_positions() {
    // The robot was commanded to positions on a grid of round millimetres; only the right
    // direction (hand_from_base in the file, inverted) shows them.
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/tabb1/robot_cali.txt");
    if !p.is_file() {
        common::skip(
            "tabb1_direction_gives_the_commanded_round_positions",
            "../shared/data/tabb1",
        );
        return;
    }
    let round_share = |direction: Direction| {
        let r = read_poses(
            &p,
            &PoseOptions {
                direction,
                ..Default::default()
            },
        )
        .unwrap();
        let coords: Vec<f64> = r
            .iter()
            .flat_map(|rec| {
                rec.base_from_hand
                    .translation
                    .vector
                    .iter()
                    .copied()
                    .collect::<Vec<_>>()
            })
            .collect();
        coords
            .iter()
            .filter(|c| ((*c / 10.0).round() * 10.0 - *c).abs() < 0.01)
            .count() as f64
            / coords.len() as f64
    };
    let right = round_share(Direction::HandFromBase);
    let wrong = round_share(Direction::BaseFromHand);
    assert!(right > 0.9, "{right}");
    assert!(wrong < 0.1, "{wrong}");
}

//! The classical baseline and the comparison: on a rendered sequence with a chessboard
//! (ground truth known) through the command line, and its bad input.

use crate::common;

use std::path::Path;
use std::process::{Command, Output};

use armcal::classical::Board;
use armcal::pipeline::classical::ClassicalArtifact;
use armcal::pipeline::compare::{CompareArtifact, RowKind};
use armcal::render::GroundTruth;
use armcal::runner::Workspace;
use nalgebra::Point3;

fn run(exe: &str, args: &[&str]) -> Output {
    Command::new(exe).args(args).output().unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Renders 12 views with a chessboard into `d` and runs `armcal run` with the board and
/// `armcal compare` through the command line; the poses folder (with the ground truth) and
/// the work directory.
fn render_and_compare(d: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let (images, poses) = (d.join("images"), d.join("poses"));
    let o = run(
        env!("CARGO_BIN_EXE_armcal-render"),
        &[
            "--images-dir",
            s(&images),
            "--poses-dir",
            s(&poses),
            "--chessboard",
            "--count",
            "12",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let work = d.join("work");
    let o = run(
        env!("CARGO_BIN_EXE_armcal"),
        &[
            "run",
            s(&images),
            s(&poses.join("poses.txt")),
            "--work",
            s(&work),
            "--board",
            "8x6",
            "--square",
            "28.5",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run(
        env!("CARGO_BIN_EXE_armcal"),
        &["compare", "--work", s(&work)],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let table = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        table.contains("| ground truth | - | 800.00 | 797.00 |"),
        "{table}"
    );
    (poses, work)
}

/// After the order check, every used image orders its corners the same way. The truth
/// indexes the corners in its own frame, which may differ from OpenCV's by a symmetry of
/// the grid (a half turn, or a mirror when its normal points the other way), so the test
/// finds which symmetry maps the detection onto the truth in each image and requires the
/// same one everywhere. The detector starts from either end of this symmetric board
/// (`c.reversed` lists the images where it did), and the check must have undone that.
fn check_corner_order(ws: &Workspace, c: &ClassicalArtifact, truth: &GroundTruth) {
    let board = Board::parse("8x6", 28.5).unwrap();
    let (cols, rows) = (board.cols as usize, board.rows as usize);
    let corners_base: Vec<Point3<f64>> = truth
        .chessboard_corners
        .as_ref()
        .unwrap()
        .iter()
        .map(|p| Point3::new(p[0], p[1], p[2]))
        .collect();
    let symmetries: [fn(usize, usize, usize, usize) -> usize; 4] = [
        |r, c, _, cols| r * cols + c,
        |r, c, rows, cols| (rows - 1 - r) * cols + (cols - 1 - c),
        |r, c, rows, cols| (rows - 1 - r) * cols + c,
        |r, c, _, cols| r * cols + (cols - 1 - c),
    ];
    let found: armcal::pipeline::chessboard::CornersArtifact =
        ws.read(&armcal::pipeline::chessboard::CORNERS).unwrap();
    let mut symmetry = None;
    for (name, &i) in c.images.iter().zip(&c.image_indices) {
        let detected = found.images[i].corners.clone().unwrap();
        let corners = if c.reversed.contains(name) {
            armcal::classical::corners::reversed(&detected)
        } else {
            detected
        };
        let cam_from_base = (truth.base_from_hand_true[i] * truth.hand_from_cam).inverse();
        let worst: Vec<f64> = symmetries
            .iter()
            .map(|f| {
                let mut w: f64 = 0.0;
                for r in 0..rows {
                    for col in 0..cols {
                        let p = truth
                            .camera
                            .project(&(cam_from_base * corners_base[f(r, col, rows, cols)]))
                            .unwrap();
                        let q = corners[r * cols + col];
                        w = w.max((p.x - q[0]).hypot(p.y - q[1]));
                    }
                }
                w
            })
            .collect();
        let best = (0..4)
            .min_by(|&a, &b| worst[a].total_cmp(&worst[b]))
            .unwrap();
        assert!(worst[best] < 1.0, "{name}: {worst:?} px");
        assert_eq!(
            *symmetry.get_or_insert(best),
            best,
            "{name} is ordered unlike the others"
        );
    }
}

/// The comparison's row of a label.
fn row<'a>(cmp: &'a CompareArtifact, label: &str) -> &'a armcal::pipeline::compare::Row {
    cmp.rows.iter().find(|r| r.label == label).unwrap()
}

/// The classical joint fit's and armcal's errors against the truth, and armcal's centre ray.
fn check_truth_errors(cmp: &CompareArtifact) {
    // The classical joint fit (measured: 0.7% focal, 0.24 deg, 4.7 mm off with the robot's
    // 0.02 deg / 0.05 mm pose noise held fixed) and armcal (0.02%, 0.013 deg, 0.3 mm).
    let joint = row(cmp, "joint fit, poses fixed")
        .truth_error
        .clone()
        .unwrap();
    let ours = row(cmp, "armcal, pattern-free")
        .truth_error
        .clone()
        .unwrap();
    assert!(
        joint.focal_pct.unwrap().iter().all(|f| f.abs() < 2.0),
        "{joint:?}"
    );
    assert!(
        joint.rotation_deg.unwrap() < 0.6 && joint.translation_mm.unwrap() < 10.0,
        "{joint:?}"
    );
    assert!(
        ours.focal_pct.unwrap().iter().all(|f| f.abs() < 0.3),
        "{ours:?}"
    );
    assert!(
        ours.rotation_deg.unwrap() < 0.1 && ours.translation_mm.unwrap() < 1.0,
        "{ours:?}"
    );
    assert_eq!(cmp.rows[0].kind, RowKind::Truth);
    // armcal looks where the true camera looks, through the image centre.
    let ray = row(cmp, "ground truth").centre_ray_vs_armcal_deg.unwrap();
    assert!(ray < 0.05, "{ray}");
}

/// The board's verdict on each camera model (poses refitted): calibrateCamera's is the
/// least-squares optimum of these corners, the truth's and armcal's leave about as little.
fn check_board_verdicts(cmp: &CompareArtifact) {
    let board = |label: &str| row(cmp, label).board_check.clone().unwrap();
    let cv = board("calibrateCamera, all views");
    let truth_board = board("ground truth");
    let ours_board = board("armcal, pattern-free");
    assert!(
        cv.rms_px <= truth_board.rms_px * 1.0001,
        "{cv:?} {truth_board:?}"
    );
    assert!(
        truth_board.rms_px < 1.2 * cv.rms_px,
        "{cv:?} {truth_board:?}"
    );
    assert!(ours_board.rms_px < 1.2 * cv.rms_px, "{cv:?} {ours_board:?}");
    assert_eq!(cv.count, truth_board.count);
}

/// The released and the bowed board fits of the rendered board, and calibrateCameraRO's row.
fn check_board_flatness(ws: &Workspace, cmp: &CompareArtifact) {
    // The rendered board is exactly flat: calibrateCameraRO finds it so (measured -0.19..+0.05
    // mm from 12 views; tabb1's paper board: -1.01..+0.60 mm).
    let classical: armcal::pipeline::classical::ClassicalArtifact =
        ws.read(&armcal::pipeline::classical::CLASSICAL).unwrap();
    let released = classical.released.unwrap().board;
    assert!(
        released.out_of_plane_mm.iter().all(|z| z.abs() < 0.3),
        "{:?}",
        released.out_of_plane_mm
    );
    assert!(cmp
        .rows
        .iter()
        .any(|r| r.label.starts_with("calibrateCameraRO") && r.board_check.is_some()));
    // ... and the bowed-board fit finds next to no bow (measured -0.044, +0.015, -0.002 mm at
    // 100 mm from the centre; tabb1's paper board: +0.277, -0.179, +0.128 +- 0.03..0.05).
    let bowed = classical.bowed.unwrap();
    assert!(
        bowed.bow_mm.iter().all(|b| b.abs() < 0.1),
        "{:?} +- {:?}",
        bowed.bow_mm,
        bowed.bow_std_mm
    );
}

#[test]
fn rendered_board_classical_rows_and_armcal_against_the_truth() {
    let d = tempfile::tempdir().unwrap();
    let (poses, work) = render_and_compare(d.path());

    let truth: GroundTruth =
        serde_json::from_slice(&std::fs::read(poses.join("ground_truth.json")).unwrap()).unwrap();
    let ws = Workspace::new(&work);
    let c: ClassicalArtifact = ws.read(&armcal::pipeline::classical::CLASSICAL).unwrap();
    assert!(
        c.images.len() >= 10,
        "board found in {} images",
        c.images.len()
    );
    check_corner_order(&ws, &c, &truth);
    let cmp: CompareArtifact = ws.read(&armcal::pipeline::compare::COMPARE).unwrap();
    check_truth_errors(&cmp);
    check_board_verdicts(&cmp);
    check_board_flatness(&ws, &cmp);
    // Seven hand-eye rows, one per OpenCV method.
    assert_eq!(
        cmp.rows
            .iter()
            .filter(|r| r.label.starts_with("hand-eye "))
            .count(),
        7
    );
    // Both methods predict the held-out images from their robot poses to under a pixel.
    assert_eq!(cmp.holdout.len(), 2);
    for h in &cmp.holdout {
        assert_eq!(h.test_views, 3, "{h:?}");
        assert!(h.prediction.median_px < 1.0, "{h:?}");
    }
}

#[test]
fn classical_bad_input_messages_and_exit_codes() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 4);
    let exe = env!("CARGO_BIN_EXE_armcal");
    let w = d.path().join("w");
    let classical = |board: &str, square: &str| {
        run(
            exe,
            &[
                "classical",
                s(&images),
                s(&poses),
                "--board",
                board,
                "--square",
                square,
                "--work",
                s(&w),
            ],
        )
    };
    let o = classical("8", "28.5");
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(
        stderr(&o),
        "error: invalid option: invalid board `8`: expected COLSxROWS inner corners, e.g. 8x6, both at least 2\n"
    );
    let o = classical("8x6", "0");
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(
        stderr(&o),
        "error: invalid option: invalid square size 0 mm: must be a positive number\n"
    );
    // The bundled sample shows no chessboard: the corners stage completes and says so, the
    // calibration stops with exit code 1.
    let o = classical("8x6", "28.5");
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("[chessboard] board 8x6 found in 0 of 4 images"),
        "{e}"
    );
    assert!(
        e.ends_with("error: the chessboard was found usable in 0 images; 4 are needed for the classical calibration\n"),
        "{e}"
    );
    assert!(w.join("chessboard/manifest.json").is_file());
    assert!(!w.join("classical/manifest.json").exists());
}

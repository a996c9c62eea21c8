//! Bad input, faults and concurrency, through the command line: each case ends with a message
//! naming the file and the problem, the documented exit code (1 data, 2 usage, input or
//! environment), and no artifact lost or half-written.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn armcal(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_armcal"));
    c.args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Every file under `dir` (recursively) with its bytes, the lock file left out.
fn tree(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().unwrap() != armcal::runner::LOCK_FILE {
                out.push((p.clone(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn a_second_process_is_refused_while_the_first_holds_the_work_directory() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 4);
    let work = d.path().join("w");
    let ws = armcal::runner::Workspace::new(&work);
    let lock = ws.lock().unwrap();
    let o = armcal(
        &[
            "run",
            s(&images),
            s(&poses),
            "--work",
            s(&work),
            "--until",
            "poses",
        ],
        &[],
    );
    assert_eq!(o.status.code(), Some(2));
    let want = format!(
        "error: the work directory {} is in use by another armcal process (pid {}); wait for it to finish, or give another --work\n",
        work.display(),
        std::process::id()
    );
    assert!(stderr(&o).ends_with(&want), "{}", stderr(&o));
    assert!(
        !work.join("poses").exists(),
        "the refused process wrote into the work directory"
    );
    drop(lock);
    let o = armcal(
        &[
            "run",
            s(&images),
            s(&poses),
            "--work",
            s(&work),
            "--until",
            "poses",
        ],
        &[],
    );
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn a_full_or_read_only_disk_fails_cleanly_and_loses_nothing() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 5);
    let work = d.path().join("w");
    let run_until_tracks = || {
        armcal(
            &[
                "run",
                s(&images),
                s(&poses),
                "--work",
                s(&work),
                "--until",
                "tracks",
            ],
            &[],
        )
    };
    let o = run_until_tracks();
    assert!(o.status.success(), "{}", stderr(&o));
    let before = tree(&work);
    for (spec, text) in [
        ("2", "No space left on device (os error 28)"),
        ("0:30", "Read-only file system (os error 30)"),
    ] {
        let o = armcal(
            &["features", "--work", s(&work), "--force"],
            &[(armcal::util::fsio::FAIL_WRITES_ENV, spec)],
        );
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        let e = stderr(&o);
        let last = e.lines().last().unwrap();
        assert!(
            last.starts_with(&format!("error: cannot write {}/", work.display()))
                && last.ends_with(&format!(": {text}")),
            "{e}"
        );
        // No temporary file is left behind, and the stages before are intact.
        let leftovers: Vec<_> = tree(&work)
            .into_iter()
            .filter(|(p, _)| p.file_name().unwrap().to_string_lossy().contains(".tmp"))
            .collect();
        assert!(
            leftovers.is_empty(),
            "{:?}",
            leftovers.iter().map(|l| &l.0).collect::<Vec<_>>()
        );
        let st = armcal(&["status", "--work", s(&work)], &[]);
        let st = String::from_utf8_lossy(&st.stdout).into_owned();
        // The failure itself cannot be recorded on a disk that takes no writes: the stage
        // reads as interrupted (or failed, where the record could still be written).
        assert!(
            st.starts_with("poses      done\nmotion     done\nfeatures   interrupted: ")
                || st.starts_with(
                    "poses      done\nmotion     done\nfeatures   failed: cannot write "
                ),
            "{st}"
        );
    }
    // Once the disk takes writes again, the rerun gives back the very same artifacts.
    let o = run_until_tracks();
    assert!(o.status.success(), "{}", stderr(&o));
    let strip = |t: Vec<(PathBuf, Vec<u8>)>| -> Vec<(PathBuf, Vec<u8>)> {
        t.into_iter()
            .map(|(p, b)| {
                if p.file_name().unwrap() == "manifest.json" {
                    let mut m: serde_json::Value = serde_json::from_slice(&b).unwrap();
                    m["wall_time_s"] = serde_json::Value::Null;
                    m["finished_unix_s"] = serde_json::Value::Null;
                    m["notes"] = serde_json::Value::Null;
                    (p, m.to_string().into_bytes())
                } else {
                    (p, b)
                }
            })
            .collect()
    };
    assert!(
        strip(tree(&work)) == strip(before),
        "artifacts differ after the recovery"
    );
}

#[test]
fn empty_folder_truncated_image_and_bad_config_values() {
    let d = tempfile::tempdir().unwrap();
    let poses = d.path().join("poses.txt");
    std::fs::write(&poses, "0\n").unwrap();
    let empty = d.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::write(empty.join("notes.txt"), "not an image").unwrap();
    let o = armcal(
        &[
            "run",
            s(&empty),
            s(&poses),
            "--work",
            s(&d.path().join("w0")),
        ],
        &[],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).ends_with(&format!(
            "error: the images folder {} holds no images (looked for .png, .jpg, .tif, .bmp, .pgm files)\n",
            std::fs::canonicalize(&empty).unwrap().display()
        )),
        "{}",
        stderr(&o)
    );

    // A PNG cut short (a copy that stopped half way).
    let (images, poses) = common::sample_subset(&d.path().join("s"), 4);
    let bytes = std::fs::read(images.join("image01.png")).unwrap();
    std::fs::write(images.join("image01.png"), &bytes[..bytes.len() / 2]).unwrap();
    let o = armcal(
        &[
            "run",
            s(&images),
            s(&poses),
            "--work",
            s(&d.path().join("w1")),
        ],
        &[],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).ends_with(&format!(
            "error: image01.png cannot be decoded as an image ({} bytes); replace or remove it\n",
            bytes.len() / 2
        )),
        "{}",
        stderr(&o)
    );

    // A config file with a bad value, and one with an unknown key: file and line.
    let cfg = d.path().join("bad.toml");
    let w2 = d.path().join("w2");
    let with_config = || {
        armcal(
            &[
                "run",
                s(&images),
                s(&poses),
                "--work",
                s(&w2),
                "--config",
                s(&cfg),
            ],
            &[],
        )
    };
    std::fs::write(&cfg, "[features]\n\n[match]\nratio = \"high\"\n").unwrap();
    let o = with_config();
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(
        stderr(&o),
        format!(
            "error: {}: invalid type: string \"high\", expected f64 (at line 4)\n",
            cfg.display()
        )
    );
    std::fs::write(&cfg, "[calibrate]\npose_prior = 0.1\n").unwrap();
    let o = with_config();
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(
        e.starts_with(&format!(
            "error: {}: unknown field `pose_prior`",
            cfg.display()
        )) && e.ends_with("(at line 2)\n"),
        "{e}"
    );
}

#[test]
fn a_reversed_pose_direction_and_a_featureless_sequence_are_diagnosed() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 8);
    let work = d.path().join("w");
    let o = armcal(
        &[
            "run",
            s(&images),
            s(&poses),
            "--work",
            s(&work),
            "--pose-direction",
            "hand_from_base",
        ],
        &[],
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    let last = e.lines().last().unwrap();
    // The advice comes from the other reading solved (the pairs' epipolar geometry gives a
    // camera with it, and none as given), not from eq. 6's residuals alone.
    assert!(
        last.starts_with("error: neither metric start gives a calibration. Eq. 6: the robot motions do not match the image motions: read as base_from_hand the motions agree better (eq. 6 RMS ")
            && last.contains("read as given (hand_from_base): ")
            && last.ends_with(", a calibration start: pass --pose-direction base_from_hand"),
        "{e}"
    );
    assert_eq!(last.matches("pass --pose-direction").count(), 1, "{e}");
    // Everything upstream of the upgrade is kept.
    assert!(work.join("projective/manifest.json").is_file());
    assert!(!work.join("upgrade/manifest.json").exists());

    // Blank images: named at the first stage that needs features.
    for i in 0..8 {
        image::GrayImage::from_pixel(640, 480, image::Luma([100u8]))
            .save(images.join(format!("image{i:02}.png")))
            .unwrap();
    }
    let o = armcal(
        &[
            "run",
            s(&images),
            s(&poses),
            "--work",
            s(&d.path().join("w2")),
        ],
        &[],
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).ends_with("error: no verified image pair shares 50 tracks (best: 0); 8 of 8 images have almost no features (image00.png, image01.png, image02.png, image03.png, image04.png, image05.png, image06.png, image07.png): the images are blank, featureless, blurred or badly exposed\n"),
        "{}",
        stderr(&o)
    );
}

/// Poses in the reverse order of the images: neither reading of the file gives a camera, and
/// the refusal says so with both readings' figures and recommends no flag.
#[test]
fn poses_out_of_order_are_refused_without_advice() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 8);
    let mut reversed = common::sample_truth().base_from_hand_reported[..8].to_vec();
    reversed.reverse();
    std::fs::write(&poses, armcal::poses::format_matrix_file(&reversed)).unwrap();
    let o = armcal(
        &[
            "run",
            s(&images),
            s(&poses),
            "--work",
            s(&d.path().join("w")),
        ],
        &[],
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    let last = e.lines().last().unwrap();
    assert!(
        last.starts_with("error: neither metric start gives a calibration. Eq. 6: ")
            && last.contains("read as given (base_from_hand): ")
            && last.contains("; read as hand_from_base: ")
            && last.ends_with("neither reading gives a start, so no other reading is recommended"),
        "{e}"
    );
    assert!(!last.contains("pass --pose-direction"), "{e}");
}

/// A metric fit that ends with the camera further from the hand than a camera on a robot's
/// hand can be is refused (exit 1) with the figure and the option, not returned with exit 0.
#[test]
fn an_implausible_hand_eye_offset_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 8);
    let cfg = d.path().join("c.toml");
    // The sample's camera sits 101 mm from the flange: a 50 mm limit must refuse it.
    std::fs::write(&cfg, "[calibrate]\nmax_hand_eye_mm = 50.0\n").unwrap();
    let work = d.path().join("w");
    let o = armcal(
        &[
            "run",
            s(&images),
            s(&poses),
            "--work",
            s(&work),
            "--config",
            s(&cfg),
            "--until",
            "calibrate",
        ],
        &[],
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    let last = e.lines().last().unwrap();
    assert!(
        last.starts_with("error: the metric fit ended with a calibration that cannot be right: the camera sits 10")
            && last.contains("mm from the hand's origin (limit calibrate.max_hand_eye_mm = 50 mm; raise it if the camera really is mounted that far)"),
        "{e}"
    );
    assert!(!work.join("calibrate/manifest.json").exists());
}

/// An image name with a space cannot go into COLMAP's text model (its reader splits on white
/// space): the calibration and the other exports are written, the COLMAP model is not, and a
/// warning says why.
#[test]
fn image_names_with_spaces_skip_the_colmap_model_with_a_warning() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 8);
    // The last image, so that the name still sorts in the poses' order.
    std::fs::rename(images.join("image07.png"), images.join("image07 copy.png")).unwrap();
    let work = d.path().join("w");
    let o = armcal(
        &[
            "run",
            s(&images),
            s(&poses),
            "--work",
            s(&work),
            "--until",
            "export",
        ],
        &[],
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("[export] warning: the COLMAP model is not written: COLMAP's text reader splits on white space, and 1 image names hold some (`image07 copy.png`); rename the images to export it"),
        "{}",
        stderr(&o)
    );
    assert!(!work.join("export/colmap/images.txt").exists());
    assert!(work.join("export/hand_eye.urdf.xml").is_file());
    assert!(work.join("calibrate/calibration.json").is_file());
}

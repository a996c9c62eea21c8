//! The command line: exit codes (0 success, 1 a failure of the data, 2 bad usage or input),
//! exact messages, nothing written on bad input, the default work directory, one-stage runs.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn armcal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_armcal"))
        .args(args)
        .output()
        .unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `n` sample images with the given pose file text.
fn dataset(dir: &Path, n: usize, poses: &str) -> (PathBuf, PathBuf) {
    let truth = common::sample_truth();
    let images = dir.join("imgs");
    std::fs::create_dir_all(&images).unwrap();
    for name in &truth.images[..n] {
        std::fs::copy(common::root().join("images").join(name), images.join(name)).unwrap();
    }
    let p = dir.join("poses.txt");
    std::fs::write(&p, poses).unwrap();
    (images, p)
}

#[test]
fn bad_pose_file_exits_2_with_file_and_line_and_writes_nothing() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = dataset(
        d.path(),
        2,
        "2\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\n1 0 0 0\n0 1 0.2 0\n0 0 1 0\n0 0 0 1\n",
    );
    let work = d.path().join("w");
    let o = armcal(&["run", s(&images), s(&poses), "--work", s(&work)]);
    assert_eq!(o.status.code(), Some(2));
    let canonical = std::fs::canonicalize(&poses).unwrap();
    assert!(
        stderr(&o).ends_with(&format!("error: {}:7: the rotation is not orthonormal (largest |R^T R - I| entry 2.00e-1, tolerance 1e-3); check the numbers, or raise poses.rotation_tolerance if the file rounds heavily\n", canonical.display())),
        "{}",
        stderr(&o)
    );
    assert!(!work.join("poses/manifest.json").exists());
    assert!(!work.join("poses/poses.json").exists());
}

#[test]
fn count_mismatch_exits_2() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = dataset(
        d.path(),
        3,
        "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n1 0 0 5 0 1 0 0 0 0 1 0 0 0 0 1\n",
    );
    let o = armcal(&[
        "run",
        s(&images),
        s(&poses),
        "--work",
        s(&d.path().join("w")),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("holds 2 poses but"), "{}", stderr(&o));
    assert!(stderr(&o).contains("holds 3 images"), "{}", stderr(&o));
}

#[test]
fn degenerate_motions_exit_1_and_keep_the_report() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = dataset(
        d.path(),
        3,
        "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n1 0 0 50 0 1 0 0 0 0 1 0 0 0 0 1\n1 0 0 0 0 1 0 80 0 0 1 0 0 0 0 1\n",
    );
    let work = d.path().join("w");
    let o = armcal(&["run", s(&images), s(&poses), "--work", s(&work)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("error: the robot motions cannot determine the calibration: motion check: FAIL over 2 motions (0 rotating)"),
        "{}",
        stderr(&o)
    );
    assert!(
        stderr(&o).contains("0 motion(s) rotate by 1 deg or more"),
        "{}",
        stderr(&o)
    );
    assert!(work.join("motion/motion.json").exists());
    // The refused run leaves the page of what it reached, and status says why there is no
    // full report.
    let page = std::fs::read_to_string(work.join("report/report.html")).unwrap();
    assert!(
        page.contains("<b>refused</b>: the robot motions cannot determine the calibration"),
        "{page:.600}"
    );
    assert!(page.contains("<li>Motion check: Fail over 2 motions (0 rotating)"));
    assert!(page.contains("<tr><td>motion</td><td>done</td></tr>"));
    let o = armcal(&["status", "--work", s(&work)]);
    assert!(
        stdout(&o).contains("report     failed: not written: the run was refused"),
        "{}",
        stdout(&o)
    );
    // `armcal report` gives the same verdict and the same page.
    std::fs::remove_file(work.join("report/report.html")).unwrap();
    let o = armcal(&["report", "--work", s(&work)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("[report] wrote a partial report"),
        "{}",
        stderr(&o)
    );
    assert!(work.join("report/report.html").exists());
    // Asking again gives the same verdict without rerunning.
    let o = armcal(&["motion", "--work", s(&work)]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("[motion] up to date, skipped"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn usage_errors_exit_2() {
    assert_eq!(armcal(&["run"]).status.code(), Some(2));
    let d = tempfile::tempdir().unwrap();
    let o = armcal(&["motion", "--work", s(d.path())]);
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(
        stderr(&o),
        format!(
            "error: {} is not an armcal work directory (no config.toml); start with `armcal run IMAGES POSES --work {}`\n",
            d.path().display(),
            d.path().display()
        )
    );
    let root = common::root();
    let o = armcal(&[
        "run",
        s(&root.join("images")),
        s(&root.join("poses/poses.txt")),
        "--work",
        s(&d.path().join("w")),
        "--from",
        "features2",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).ends_with("error: unknown stage `features2`\n"),
        "{}",
        stderr(&o)
    );
    let o = armcal(&[
        "run",
        s(&d.path().join("nope")),
        s(&root.join("poses/poses.txt")),
        "--work",
        s(&d.path().join("w2")),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("cannot read the images folder"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn default_work_dir_is_beside_the_images_and_one_stage_reruns_alone() {
    let d = tempfile::tempdir().unwrap();
    let truth = common::sample_truth();
    let (images, poses) = dataset(
        d.path(),
        4,
        &armcal::poses::format_matrix_file(&truth.base_from_hand_reported[..4]),
    );
    let o = armcal(&["run", s(&images), s(&poses)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let work = std::fs::canonicalize(d.path()).unwrap().join("imgs-armcal");
    assert!(
        stderr(&o).starts_with(&format!(
            "armcal {}: work directory {}\n",
            env!("CARGO_PKG_VERSION"),
            work.display()
        )),
        "{}",
        stderr(&o)
    );
    let o = armcal(&["motion", "--work", s(&work), "--weak-axis-angle-deg", "20"]);
    assert!(o.status.success());
    assert!(
        stderr(&o).contains("[poses] up to date, skipped"),
        "{}",
        stderr(&o)
    );
    assert!(
        stderr(&o).contains(
            "[motion] running (stale: option motion.weak_axis_angle_deg changed (10.0 -> 20.0))"
        ),
        "{}",
        stderr(&o)
    );
    // The option is kept in the work directory: motion is done with it, and only the stages
    // that read the motion check are stale.
    let o = armcal(&["status", "--work", s(&work)]);
    let config = armcal::options::Config::default();
    let want: String = armcal::pipeline::stage_names()
        .iter()
        .filter(|n| armcal::pipeline::in_whole_run(n, &config))
        .map(|n| match *n {
            "calibrate" => format!("{n:<10} stale: upstream stage `motion` changed\n"),
            // The upgrade checks the motions of the views it keeps with the motion options,
            // and the report lists every option: each is in their cache keys.
            "upgrade" | "report" => {
                format!("{n:<10} stale: option motion.weak_axis_angle_deg changed (10.0 -> 20.0)\n")
            }
            "export" => format!("{n:<10} stale: upstream stage `calibrate` is not done\n"),
            _ => format!("{n:<10} done\n"),
        })
        .collect();
    assert_eq!(String::from_utf8_lossy(&o.stdout), want);
}

#[test]
fn quiet_json_logs_and_progress_bars_only_on_a_terminal() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 4);
    let run = |work: &str, extra: &[&str]| {
        let mut args = vec![
            "run",
            s(&images),
            s(&poses),
            "--work",
            work,
            "--until",
            "features",
        ];
        args.extend_from_slice(extra);
        armcal(&args)
    };
    let w1 = d.path().join("w1");
    let o = run(s(&w1), &["--quiet"]);
    assert!(o.status.success());
    assert_eq!(stderr(&o), "", "--quiet prints nothing on success");
    let w2 = d.path().join("w2");
    let o = run(s(&w2), &["--log-json"]);
    assert!(o.status.success());
    let lines: Vec<serde_json::Value> = stderr(&o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}")))
        .collect();
    assert!(lines.iter().all(|l| l["level"] == "INFO"));
    assert!(lines
        .iter()
        .any(|l| l["fields"]["message"] == "[features] running (missing: never run)"));
    // Not a terminal: no bar characters in the plain log either.
    let o = run(s(&d.path().join("w3")), &[]);
    assert!(
        !stderr(&o).contains('\u{2588}') && !stderr(&o).contains("eta"),
        "{}",
        stderr(&o)
    );
    // On a terminal (util-linux `script` gives the process a pseudo-terminal) the features
    // stage draws its bar.
    if std::process::Command::new("script")
        .arg("--version")
        .output()
        .is_err()
    {
        eprintln!("SKIPPED the terminal half: `script` (util-linux) is absent");
        return;
    }
    let w4 = d.path().join("w4");
    let cmd = format!(
        "{} run {} {} --work {} --until features",
        env!("CARGO_BIN_EXE_armcal"),
        s(&images),
        s(&poses),
        s(&w4)
    );
    let o = std::process::Command::new("script")
        .args(["-qec", &cmd, "/dev/null"])
        .output()
        .unwrap();
    let shown = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{shown}");
    assert!(
        shown.contains("[features]") && shown.contains("images"),
        "{shown}"
    );
    assert!(
        shown.contains("4/4") || shown.contains("eta"),
        "no bar drawn: {shown}"
    );
}

/// A rerun of `armcal run` on a work directory keeps the options it was given before (a flag
/// or file changes only its keys, and the changes are printed); `--defaults` starts afresh.
#[test]
fn a_rerun_keeps_the_work_directorys_options() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 3);
    let work = d.path().join("w");
    let cfg = d.path().join("c.toml");
    std::fs::write(&cfg, "[features]\ncontrast_threshold = 0.02\n").unwrap();
    let base = [
        "run",
        s(&images),
        s(&poses),
        "--work",
        s(&work),
        "--until",
        "poses",
    ];
    let o = armcal(
        &[
            &base[..],
            &["--config", s(&cfg), "--pose-direction", "hand_from_base"],
        ]
        .concat(),
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let o = armcal(&[&base[..], &["--focal-guess", "900"]].concat());
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(
        stderr(&o).contains(
            "option upgrade.focal_guess_px changed (0.0 -> 900.0) from the work directory's"
        ),
        "{}",
        stderr(&o)
    );
    let kept = std::fs::read_to_string(work.join("config.toml")).unwrap();
    assert!(kept.contains("contrast_threshold = 0.02"), "{kept}");
    assert!(kept.contains("direction = \"hand_from_base\""), "{kept}");
    assert!(kept.contains("focal_guess_px = 900.0"), "{kept}");
    // No float32 leftovers in the stored options.
    assert!(kept.contains("ratio = 0.8\n"), "{kept}");
    let o = armcal(&[&base[..], &["--defaults"]].concat());
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let fresh = std::fs::read_to_string(work.join("config.toml")).unwrap();
    assert!(fresh.contains("contrast_threshold = 0.01"), "{fresh}");
    assert!(fresh.contains("direction = \"base_from_hand\""), "{fresh}");
}

/// A run whose inputs cannot be read leaves the work directory's options as they were.
#[test]
fn a_failed_run_does_not_overwrite_the_work_directorys_options() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 3);
    let work = d.path().join("w");
    let o = armcal(&[
        "run",
        s(&images),
        s(&poses),
        "--work",
        s(&work),
        "--until",
        "poses",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let before = std::fs::read(work.join("config.toml")).unwrap();
    let typo = d.path().join("typo");
    let o = armcal(&["run", s(&typo), s(&poses), "--work", s(&work)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("cannot read the images folder"),
        "{}",
        stderr(&o)
    );
    let o = armcal(&["run", s(&images), s(&typo), "--work", s(&work)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains(&format!(
            "cannot read the pose file {}: no such file or folder",
            typo.display()
        )),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read(work.join("config.toml")).unwrap(), before);
}

/// A pose file read in the wrong length unit is refused at once, both ways, with the spread
/// of the hand positions and the option to pass.
#[test]
fn a_wrong_length_unit_is_refused_in_both_directions() {
    let d = tempfile::tempdir().unwrap();
    let truth = common::sample_truth();
    let (images, poses) = common::sample_subset(d.path(), 4);
    // Millimetres read as metres.
    let o = armcal(&[
        "run",
        s(&images),
        s(&poses),
        "--work",
        s(&d.path().join("w1")),
        "--length-unit",
        "m",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("error: the hand positions spread over "), "{e}");
    assert!(e.ends_with("the pose file's lengths are most likely millimetres read as metres; pass --length-unit mm\n"), "{e}");
    // status names the stage as failed, with its error.
    let st = armcal(&["status", "--work", s(&d.path().join("w1"))]);
    let text = String::from_utf8_lossy(&st.stdout).into_owned();
    let first = text.lines().next().unwrap_or_default();
    assert!(
        first.starts_with("poses      failed: the hand positions spread over ")
            && first.ends_with("pass --length-unit mm"),
        "{text}"
    );
    // Metres read as millimetres.
    let metres: Vec<armcal::geometry::Rigid> = truth.base_from_hand_reported[..4]
        .iter()
        .map(|p| {
            let mut q = *p;
            q.translation.vector /= 1000.0;
            q
        })
        .collect();
    let pm = d.path().join("poses_m.txt");
    std::fs::write(&pm, armcal::poses::format_matrix_file(&metres)).unwrap();
    let o = armcal(&["run", s(&images), s(&pm), "--work", s(&d.path().join("w2"))]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("error: the hand positions spread over only "),
        "{e}"
    );
    assert!(e.ends_with("the pose file's lengths are most likely metres read as millimetres; pass --length-unit m\n"), "{e}");
}

/// A work directory that is a file is named as such (exit 2), before anything is written.
#[test]
fn a_work_directory_that_is_a_file_is_named() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 3);
    let file = d.path().join("work.txt");
    std::fs::write(&file, b"notes").unwrap();
    let o = armcal(&["run", s(&images), s(&poses), "--work", s(&file)]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).ends_with(&format!(
            "\nerror: the work directory {} is a file, not a folder; give --work a folder (it is created where missing)\n",
            file.display()
        )),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read(&file).unwrap(), b"notes");
}

/// A poses folder without .yaml files says what it looked for and which file to pass.
#[test]
fn a_poses_folder_without_yaml_files_names_the_file_to_pass() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 3);
    let folder = d.path().join("poses");
    std::fs::create_dir_all(&folder).unwrap();
    std::fs::copy(&poses, folder.join("robot.txt")).unwrap();
    let o = armcal(&[
        "run",
        s(&images),
        s(&folder),
        "--work",
        s(&d.path().join("w")),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).ends_with(&format!(
        "error: the poses folder {} holds no .yaml or .yml files (a folder is read as ViSP's one pose file per image) (it holds robot.txt: pass {}); a pose file can be passed instead of a folder\n",
        folder.display(),
        folder.join("robot.txt").display()
    )), "{}", stderr(&o));
}

/// Copies of one image (a camera that never moved) are named as such, not as a planar scene.
#[test]
fn identical_images_are_said_not_to_move() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 6);
    let truth = common::sample_truth();
    for name in &truth.images[1..6] {
        std::fs::copy(images.join(&truth.images[0]), images.join(name)).unwrap();
    }
    let o = armcal(&[
        "run",
        s(&images),
        s(&poses),
        "--work",
        s(&d.path().join("w")),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("the images do not move: 15 of 15 matched pairs show the same view (their features moved under 1 px); the camera must move between images"),
        "{e}"
    );
    let error = e
        .lines()
        .find(|l| l.starts_with("error: "))
        .unwrap_or_default();
    assert!(!error.contains("planar"), "{error}");
}

/// Files of the images folder that are not read are listed with -v, with the reason.
#[test]
fn skipped_files_of_the_images_folder_are_listed_with_verbose() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 3);
    std::fs::write(images.join("notes.txt"), b"x").unwrap();
    #[cfg(unix)]
    std::os::unix::fs::symlink(d.path().join("gone.png"), images.join("zlink.png")).unwrap();
    let work = d.path().join("w");
    let o = armcal(&[
        "-v",
        "run",
        s(&images),
        s(&poses),
        "--work",
        s(&work),
        "--until",
        "poses",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("skipped notes.txt in the images folder: not an image file name (.png, .jpg, .tif, .bmp, .pgm, .ppm)"),
        "{e}"
    );
    #[cfg(unix)]
    assert!(
        e.contains("skipped zlink.png in the images folder: a broken link"),
        "{e}"
    );
    // Without -v they are not listed.
    let o = armcal(&[
        "run",
        s(&images),
        s(&poses),
        "--work",
        s(&d.path().join("w2")),
        "--until",
        "poses",
    ]);
    assert!(!stderr(&o).contains("skipped"), "{}", stderr(&o));
}

#[test]
fn every_stage_has_a_command_from_the_stage_list() {
    let help = stdout(&armcal(&["--help"]));
    for stage in armcal::pipeline::stages() {
        let line = format!(
            "{:<11} Stage `{}`: {}",
            stage.name(),
            stage.name(),
            stage.about()
        );
        assert!(
            help.lines().any(|l| l.trim_start() == line.trim_end()),
            "no command line for stage {}: {help}",
            stage.name()
        );
        let o = armcal(&[stage.name(), "--help"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let own = stdout(&o);
        assert!(own.contains("--work <WORK>"), "{own}");
        // The stages with drawings take --draw; the others do not.
        let draws = matches!(stage.name(), "features" | "match" | "tracks");
        assert_eq!(own.contains("--draw"), draws, "{}: {own}", stage.name());
    }
    // Two values for a pair, none for overlays.
    let o = armcal(&["match", "--work", "/nonexistent", "--draw", "a"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("2 values required for '--draw <A> <B>' but 1 was provided"),
        "{}",
        stderr(&o)
    );
}

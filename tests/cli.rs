//! The command line: exit codes (0 success, 1 a failure of the data, 2 bad usage or input),
//! exact messages, nothing written on bad input, the default work directory, one-stage runs.

mod common;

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
            "upgrade" | "calibrate" | "report" => {
                format!("{n:<10} stale: upstream stage `motion` changed\n")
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

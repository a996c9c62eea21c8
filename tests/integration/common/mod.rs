//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

pub mod golden;

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Where this variable is set (CI sets it), a test whose data set is absent fails instead of
/// skipping: a CI without ../shared must not pass as if it had run them.
pub const REQUIRE_DATA_ENV: &str = "ARMCAL_REQUIRE_DATA";

/// Says that `test` skips for want of `what`, or fails where [`REQUIRE_DATA_ENV`] is set.
pub fn skip(test: &str, what: &str) {
    if std::env::var_os(REQUIRE_DATA_ENV).is_some() {
        panic!("{test}: {what} is absent, and {REQUIRE_DATA_ENV} says the data must be there");
    }
    eprintln!("SKIPPED {test}: {what} is absent (CI has it)");
}

/// ../shared/data/tabb1, or `None` (with a message saying the test is skipped) where absent.
pub fn tabb1(test: &str) -> Option<PathBuf> {
    let p = root().join("../shared/data/tabb1");
    if p.join("robot_cali.txt").is_file() {
        Some(p)
    } else {
        skip(test, "../shared/data/tabb1");
        None
    }
}

/// The bundled sample's ground truth.
pub fn sample_truth() -> armcal::render::GroundTruth {
    let bytes =
        std::fs::read(root().join("poses/ground_truth.json")).expect("poses/ground_truth.json");
    serde_json::from_slice(&bytes).expect("ground truth parses")
}

/// The first `n` sample images, in `dir/images`, and their reported poses in `dir/poses.txt`.
pub fn sample_subset(dir: &std::path::Path, n: usize) -> (PathBuf, PathBuf) {
    let truth = sample_truth();
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    for name in &truth.images[..n] {
        std::fs::copy(root().join("images").join(name), images.join(name)).unwrap();
    }
    let poses = dir.join("poses.txt");
    std::fs::write(
        &poses,
        armcal::poses::format_matrix_file(&truth.base_from_hand_reported[..n]),
    )
    .unwrap();
    (images, poses)
}

/// Runs the pipeline (up to `until`, or all of it) through the library; returns the work
/// directory and the log lines.
pub fn run_pipeline(
    images: &std::path::Path,
    poses: &std::path::Path,
    work: &std::path::Path,
    config: armcal::options::Config,
    until: Option<&str>,
) -> Result<(armcal::runner::Workspace, Vec<String>), armcal::Error> {
    let mut c = config;
    c.inputs.images = images.to_path_buf();
    c.inputs.poses = poses.to_path_buf();
    let ws = armcal::runner::Workspace::new(work);
    let mut log = Vec::new();
    let req = armcal::pipeline::RunRequest {
        until: until.map(str::to_string),
        ..Default::default()
    };
    armcal::pipeline::run(&ws, &c, &req, &mut |l| log.push(l.to_string()))?;
    Ok((ws, log))
}

/// The sample's true cameras, `cam_from_base` per image (through the true hand poses).
pub fn true_cam_from_base(truth: &armcal::render::GroundTruth) -> Vec<armcal::geometry::Rigid> {
    truth
        .base_from_hand_true
        .iter()
        .map(|p| (p * truth.hand_from_cam).inverse())
        .collect()
}

/// A whole run with the default options that several tests read: its work directory (in
/// cargo's temporary folder for tests, made afresh by the first test that asks) and its log.
pub struct SharedRun {
    pub ws: armcal::runner::Workspace,
    pub log: Vec<String>,
}

/// A fresh folder for a shared run, `name` in cargo's temporary folder for integration tests.
fn shared_dir(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The whole pipeline on the bundled sample with the default options, run once for every test
/// that reads it (the first caller runs it, the others wait).
pub fn sample_run() -> &'static SharedRun {
    static RUN: std::sync::OnceLock<SharedRun> = std::sync::OnceLock::new();
    RUN.get_or_init(|| {
        let root = root();
        let (ws, log) = run_pipeline(
            &root.join("images"),
            &root.join("poses/poses.txt"),
            &shared_dir("sample").join("w"),
            armcal::options::Config::default(),
            None,
        )
        .unwrap();
        SharedRun { ws, log }
    })
}

/// The options of the tabb1 runs: hand_from_base poses, defaults otherwise.
pub fn tabb1_config() -> armcal::options::Config {
    let mut c = armcal::options::Config::default();
    c.poses.direction = armcal::poses::Direction::HandFromBase;
    c
}

/// The whole pipeline on tabb1 ([`tabb1_config`]), run once for every test that reads it;
/// `None`, with the skip message for `test`, where tabb1 is absent.
pub fn tabb1_run(test: &str) -> Option<&'static SharedRun> {
    let dir = tabb1(test)?;
    static RUN: std::sync::OnceLock<SharedRun> = std::sync::OnceLock::new();
    Some(RUN.get_or_init(|| {
        let (ws, log) = run_pipeline(
            &dir,
            &dir.join("robot_cali.txt"),
            &shared_dir("tabb1").join("w"),
            tabb1_config(),
            None,
        )
        .unwrap();
        SharedRun { ws, log }
    }))
}

/// Writes a rendered sequence into `dir` ([`armcal::render::Sequence::write`]); returns the
/// images folder and the pose file.
pub fn write_sequence(seq: &armcal::render::Sequence, dir: &std::path::Path) -> (PathBuf, PathBuf) {
    seq.write(dir).unwrap()
}

//! `armcal-bench speed IMAGES POSES [-- RUN FLAGS]`: where a run's time goes. Each stage runs
//! as its own child process (`armcal run ... --until STAGE`, the stages before it done), timed
//! by wait4: wall time, CPU time and peak memory; then one whole `armcal run` in a fresh work
//! directory. Beside them, in the same run (after them), the floor: bare OpenCV SIFT (imread +
//! detectAndCompute, the same parameters) on the same images with all threads, both as OpenCV
//! threads itself (one image after another) and one image per thread; the lower is the floor.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use armcal::features::FeatureOptions;
use armcal::options::Config;
use opencv::core::{Mat, Vector};
use opencv::prelude::*;
use rayon::prelude::*;

use crate::corpus::{armcal_binary, run_timed};

#[derive(clap::Args)]
pub struct SpeedArgs {
    images: PathBuf,
    poses: PathBuf,
    /// Flags passed to `armcal run` (pose options, say), after `--`.
    #[arg(last = true)]
    run_flags: Vec<String>,
    /// Where the work directories go (recreated).
    #[arg(long, default_value = "target/speed")]
    work: PathBuf,
}

/// Bare OpenCV SIFT on one image (imread + detectAndCompute with armcal's parameters): the
/// keypoints found.
pub(crate) fn sift_one(path: &std::path::Path, o: &FeatureOptions) -> anyhow::Result<usize> {
    let img = opencv::imgcodecs::imread(
        path.to_str().context("path")?,
        opencv::imgcodecs::IMREAD_GRAYSCALE,
    )?;
    let budget = o.budget((img.cols() * img.rows()) as usize) as i32;
    let mut sift = opencv::features2d::SIFT::create(
        budget,
        o.octave_layers,
        o.contrast_threshold,
        o.edge_threshold,
        o.sigma,
    )?;
    let mut kp = Vector::new();
    let mut desc = Mat::default();
    sift.detect_and_compute(&img, &Mat::default(), &mut kp, &mut desc, false)?;
    Ok(kp.len())
}

/// The bare-SIFT floor, s: (OpenCV's own threads over one image at a time, one image per
/// thread with OpenCV single-threaded).
fn sift_floor(dir: &std::path::Path, c: &Config) -> anyhow::Result<(f64, f64)> {
    let names = armcal::imageio::list_images(dir)?;
    let paths: Vec<PathBuf> = names.iter().map(|n| dir.join(n)).collect();
    let threads = rayon::current_num_threads() as i32;
    let _ = opencv::core::set_num_threads(threads);
    let start = Instant::now();
    for p in &paths {
        sift_one(p, &c.features)?;
    }
    let opencv_threads = start.elapsed().as_secs_f64();
    let _ = opencv::core::set_num_threads(1);
    let start = Instant::now();
    paths
        .par_iter()
        .map(|p| sift_one(p, &c.features))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let per_image = start.elapsed().as_secs_f64();
    Ok((opencv_threads, per_image))
}

pub fn speed(a: &SpeedArgs) -> anyhow::Result<()> {
    let armcal = armcal_binary()?;
    let images = std::fs::canonicalize(&a.images)?;
    let poses = std::fs::canonicalize(&a.poses)?;
    std::fs::create_dir_all(&a.work)?;
    let staged = a.work.join("staged");
    let whole = a.work.join("whole");
    for d in [&staged, &whole] {
        if d.exists() {
            std::fs::remove_dir_all(d)?;
        }
    }
    let c = Config::default();
    let stages: Vec<&str> = armcal::pipeline::stage_names()
        .into_iter()
        .filter(|s| armcal::pipeline::in_whole_run(s, &c))
        .collect();
    let threads = rayon::current_num_threads();
    println!(
        "armcal on {} ({} threads): each stage as its own process (the stages before it done), then one whole run; the floor is bare OpenCV SIFT on the same images",
        images.display(),
        threads
    );
    println!("| stage | wall (s) | CPU (s) | CPU / wall | peak memory (MB) |");
    println!("| --- | ---: | ---: | ---: | ---: |");
    let run = |work: &PathBuf| {
        let mut cmd = std::process::Command::new(&armcal);
        cmd.arg("--quiet")
            .arg("run")
            .arg(&images)
            .arg(&poses)
            .arg("--work")
            .arg(work)
            .args(&a.run_flags);
        cmd
    };
    let mut sum = 0.0;
    for stage in &stages {
        let mut cmd = run(&staged);
        cmd.args(["--until", stage]);
        let t = run_timed(&mut cmd, &a.work.join(format!("{stage}.log")))?;
        if t.code != 0 {
            anyhow::bail!(
                "armcal run --until {stage} exited {}; see {}",
                t.code,
                a.work.join(format!("{stage}.log")).display()
            );
        }
        sum += t.seconds;
        println!(
            "| {stage} | {:.2} | {:.2} | {:.2} | {:.0} |",
            t.seconds,
            t.cpu_seconds,
            t.cpu_seconds / t.seconds.max(1e-9),
            t.peak_mb
        );
    }
    let t = run_timed(&mut run(&whole), &a.work.join("whole.log"))?;
    // The floor last: a child forked from a process that holds the images would count the
    // parent's pages in its peak memory.
    let (cv_threads, cv_per_image) = sift_floor(&images, &c)?;
    let floor = cv_threads.min(cv_per_image);
    println!(
        "| sum of the stages | {sum:.2} | | | |\n| whole run (one process) | {:.2} | {:.2} | {:.2} | {:.0} |",
        t.seconds,
        t.cpu_seconds,
        t.cpu_seconds / t.seconds.max(1e-9),
        t.peak_mb
    );
    println!(
        "| floor: OpenCV SIFT, its own {threads} threads, one image after another | {cv_threads:.2} | | | |\n| floor: OpenCV SIFT, one image per thread | {cv_per_image:.2} | | | |"
    );
    println!(
        "\nwhole run / floor: {:.2}x (floor {floor:.2} s); exit {}",
        t.seconds / floor,
        t.code
    );
    Ok(())
}

//! `armcal-bench speed IMAGES POSES [-- RUN FLAGS]`: where a run's time goes. Each stage runs
//! as its own child process (`armcal run ... --until STAGE`, the stages before it done), timed
//! by wait4: wall time, CPU time and peak memory; then one whole `armcal run` in a fresh work
//! directory. Beside them, in the same run (after them), the floor: bare OpenCV SIFT (imread +
//! detectAndCompute, the same parameters) on the same images with all threads, both as OpenCV
//! threads itself (one image after another) and one image per thread; the lower is the floor.
//! The per-image floor is measured once more with armcal's allocator thresholds
//! (`util::alloc`), the same bare SIFT otherwise: how much of the ratio they account for.
//! Last, the CPU bound: a run on n threads cannot take less than its CPU time / n, so the
//! whole run's CPU time says how far below its wall time any schedule of the same work could
//! go, and 2x the floor asks for at most 2 n floor CPU-seconds of work in all.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use armcal::features::FeatureOptions;
use armcal::options::Config;
use opencv::core::{Mat, Vector};
use opencv::prelude::*;
use rayon::prelude::*;

use crate::corpus::{armcal_binary, cpu_seconds, run_timed};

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

/// This process's CPU time so far (user + system, every thread), s.
fn own_cpu_seconds() -> f64 {
    // SAFETY: rusage is plain data, filled by the kernel.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) } != 0 {
        return f64::NAN;
    }
    cpu_seconds(&usage)
}

/// The floors of [`sift_floor`]: OpenCV's threads (wall s), one image per thread (wall and CPU
/// s), the same with armcal's allocator thresholds (wall and CPU s).
type Floors = (f64, (f64, f64), (f64, f64));

/// The bare-SIFT floor: wall s with OpenCV's own threads over one image at a time, then wall
/// and CPU s one image per thread with OpenCV single-threaded, then the same with armcal's
/// allocator thresholds (set from then on, for the rest of this process).
fn sift_floor(dir: &std::path::Path, c: &Config) -> anyhow::Result<Floors> {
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
    let per_image = || -> anyhow::Result<(f64, f64)> {
        let (start, cpu) = (Instant::now(), own_cpu_seconds());
        paths
            .par_iter()
            .map(|p| sift_one(p, &c.features))
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok((start.elapsed().as_secs_f64(), own_cpu_seconds() - cpu))
    };
    let bare = per_image()?;
    armcal::util::alloc::keep_large_buffers();
    let tuned = per_image()?;
    Ok((opencv_threads, bare, tuned))
}

/// The CPU bound of a run that took `cpu` CPU-seconds on `threads` threads against a floor of
/// `floor` s: (the shortest wall time any schedule of that work could reach, s; that time over
/// the floor; the CPU-seconds a run of `ratio` times the floor could spend at most).
fn cpu_bound(cpu: f64, threads: usize, floor: f64, ratio: f64) -> (f64, f64, f64) {
    let shortest = cpu / threads.max(1) as f64;
    (
        shortest,
        shortest / floor,
        ratio * floor * threads.max(1) as f64,
    )
}

/// The whole run's target, as a multiple of the floor (README, "Benchmarks").
const TARGET_RATIO: f64 = 2.0;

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
    let mut features_cpu = None;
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
        if *stage == "features" {
            features_cpu = Some(t.cpu_seconds);
        }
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
    let (cv_threads, (cv_per_image, cv_per_image_cpu), (cv_tuned, cv_tuned_cpu)) =
        sift_floor(&images, &c)?;
    let floor = cv_threads.min(cv_per_image);
    println!(
        "| sum of the stages | {sum:.2} | | | |\n| whole run (one process) | {:.2} | {:.2} | {:.2} | {:.0} |",
        t.seconds,
        t.cpu_seconds,
        t.cpu_seconds / t.seconds.max(1e-9),
        t.peak_mb
    );
    println!(
        "| floor: OpenCV SIFT, its own {threads} threads, one image after another | {cv_threads:.2} | | | |\n| floor: OpenCV SIFT, one image per thread | {cv_per_image:.2} | {cv_per_image_cpu:.2} | {:.2} | |",
        cv_per_image_cpu / cv_per_image.max(1e-9)
    );
    println!(
        "| OpenCV SIFT, one image per thread, with armcal's allocator thresholds | {cv_tuned:.2} | {cv_tuned_cpu:.2} | {:.2} | |",
        cv_tuned_cpu / cv_tuned.max(1e-9)
    );
    println!(
        "\nwhole run / floor: {:.2}x (floor {floor:.2} s; {:.2}x bare SIFT with armcal's allocator thresholds); exit {}",
        t.seconds / floor,
        t.seconds / cv_tuned.max(1e-9),
        t.code
    );
    let (shortest, shortest_ratio, budget) = cpu_bound(t.cpu_seconds, threads, floor, TARGET_RATIO);
    let after_features = features_cpu
        .map(|f| {
            format!(
                "; the features stage alone took {f:.2} CPU-s, so the stages after it took about {:.2} and could take {:.2} at most",
                t.cpu_seconds - f,
                budget - f
            )
        })
        .unwrap_or_default();
    println!(
        "CPU bound: the whole run took {:.2} CPU-s, so no schedule of the same work on {threads} threads takes under {shortest:.2} s ({shortest_ratio:.2}x the floor); {TARGET_RATIO}x the floor allows {budget:.2} CPU-s in all{after_features}",
        t.cpu_seconds
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 13 CPU-s on 2 threads cannot take under 6.5 s: 2.6x a floor of 2.5 s, whose 2x allows
    /// 10 CPU-s of work.
    #[test]
    fn the_cpu_bound_is_the_cpu_time_over_the_threads() {
        let (shortest, ratio, budget) = cpu_bound(13.0, 2, 2.5, 2.0);
        assert!((shortest - 6.5).abs() < 1e-12, "{shortest}");
        assert!((ratio - 2.6).abs() < 1e-12, "{ratio}");
        assert!((budget - 10.0).abs() < 1e-12, "{budget}");
    }
}

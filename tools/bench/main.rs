//! `armcal-bench`: benchmarks that print figures (never timed assertions in tests), with the
//! peer measured beside armcal in the same run, since these machines are noisy.
//!
//! - `frontend IMAGES POSES`: the features, match and tracks stages on a dataset, beside bare
//!   OpenCV SIFT on the same images with the same parameters at the same thread count.
//! - `matchers IMAGES POSES`: descriptor matchers on the same descriptor sets (the pose-guided
//!   pairs): armcal's SGEMM brute force, kiddo's exact k-d tree, OpenCV's BFMatcher and FLANN;
//!   time per pair on one thread, and recall and precision against the exact matches.

use std::collections::HashSet;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use armcal::features::FeatureOptions;
use armcal::matching::descriptors::{match_brute_force, Descriptors, KdTreeMatcher, RatioTest};
use armcal::options::Config;
use armcal::pipeline::features::{FeaturesArtifact, FEATURES_FILE};
use armcal::pipeline::matching::{PairsArtifact, PAIRS_FILE};
use armcal::pipeline::{self, RunRequest};
use armcal::poses::Direction;
use armcal::runner::Workspace;
use clap::{Parser, Subcommand};
use opencv::core::{DMatch, Mat, Ptr, Vector};
use opencv::prelude::*;

#[derive(Parser)]
#[command(
    name = "armcal-bench",
    about = "armcal's benchmarks: figures beside the peer's"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args)]
struct Data {
    images: PathBuf,
    poses: PathBuf,
    #[arg(long, value_enum, default_value = "base_from_hand")]
    pose_direction: Direction,
    /// Repetitions (the best is reported).
    #[arg(long, default_value_t = 3)]
    repeat: usize,
}

#[derive(Subcommand)]
enum Command {
    Frontend(Data),
    Matchers(Data),
}

fn config(d: &Data) -> anyhow::Result<Config> {
    let mut c = Config::default();
    c.inputs.images = std::fs::canonicalize(&d.images)?;
    c.inputs.poses = std::fs::canonicalize(&d.poses)?;
    c.poses.direction = d.pose_direction;
    Ok(c)
}

fn run_until(ws: &Workspace, c: &Config, stage: &str, force: &[&str]) -> anyhow::Result<()> {
    let req = RunRequest {
        until: Some(stage.into()),
        force: force.iter().map(|s| s.to_string()).collect(),
        ..Default::default()
    };
    pipeline::run(ws, c, &req, &mut |_| {})?;
    Ok(())
}

/// Bare OpenCV: imread + SIFT detect_and_compute on every image, one after another, with
/// OpenCV's own threads.
fn opencv_sift(c: &Config, o: &FeatureOptions, images: &[String]) -> anyhow::Result<(f64, usize)> {
    let start = Instant::now();
    let mut total = 0;
    for name in images {
        let path = c.inputs.images.join(name);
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
        total += kp.len();
    }
    Ok((start.elapsed().as_secs_f64(), total))
}

fn wall(ws: &Workspace, stage: &str) -> f64 {
    ws.manifest(stage)
        .map(|m| m.wall_time_s)
        .unwrap_or(f64::NAN)
}

fn frontend(d: &Data) -> anyhow::Result<()> {
    let c = config(d)?;
    let images = armcal::imageio::list_images(&c.inputs.images)?;
    let threads = rayon::current_num_threads();
    let (mut best_cv, mut best_f, mut best_m, mut best_t) =
        (f64::INFINITY, f64::INFINITY, f64::INFINITY, f64::INFINITY);
    let mut cv_count = 0;
    let mut dir = tempfile::tempdir()?;
    for _ in 0..d.repeat {
        let _ = opencv::core::set_num_threads(threads as i32);
        let (t, n) = opencv_sift(&c, &c.features, &images)?;
        best_cv = best_cv.min(t);
        cv_count = n;
        // A fresh work directory each time: nothing is reused.
        dir = tempfile::tempdir()?;
        let ws = Workspace::new(dir.path());
        run_until(&ws, &c, "tracks", &[])?;
        best_f = best_f.min(wall(&ws, "features"));
        best_m = best_m.min(wall(&ws, "match"));
        best_t = best_t.min(wall(&ws, "tracks"));
    }
    let ws = Workspace::new(dir.path());
    let feats: FeaturesArtifact = ws.read_json("features", FEATURES_FILE)?;
    let ours: usize = feats.images.iter().map(|e| e.count).sum();
    let stats: armcal::pipeline::tracks::TrackStats =
        ws.read_json("tracks", armcal::pipeline::tracks::TRACK_STATS_FILE)?;
    println!(
        "front end on {} ({} images), {threads} threads, best of {}",
        c.inputs.images.display(),
        images.len(),
        d.repeat
    );
    println!("| step | time (s) | beside |");
    println!("| --- | ---: | --- |");
    println!("| OpenCV SIFT alone (imread + detectAndCompute, {cv_count} features) | {best_cv:.2} | peer |");
    println!("| armcal features (SIFT + RootSIFT + .npy, {ours} features) | {best_f:.2} | {:.2}x OpenCV |", best_f / best_cv);
    println!("| armcal match | {best_m:.2} | |");
    println!("| armcal tracks (incl. sub-pixel refinement) | {best_t:.2} | |");
    println!(
        "| front end total | {:.2} | {} tracks, {} of length >= 3 |",
        best_f + best_m + best_t,
        stats.tracks,
        stats.tracks_3_or_longer
    );
    Ok(())
}

fn to_mat(d: &Descriptors) -> anyhow::Result<Mat> {
    let m = Mat::from_slice(&d.data)?;
    Ok(m.reshape(1, d.rows as i32)?.try_clone()?)
}

fn knn(
    matcher: &mut impl DescriptorMatcherTrait,
    a: &Mat,
    b: &Mat,
) -> anyhow::Result<Vec<(usize, f32, f32)>> {
    let mut m: Vector<Vector<DMatch>> = Vector::new();
    matcher.knn_train_match(a, b, &mut m, 2, &Mat::default(), false)?;
    Ok(m.iter()
        .map(|v| {
            if v.len() >= 2 {
                (
                    v.get(0).map(|x| x.train_idx as usize).unwrap_or(0),
                    v.get(0).map(|x| x.distance).unwrap_or(f32::INFINITY),
                    v.get(1).map(|x| x.distance).unwrap_or(f32::INFINITY),
                )
            } else {
                (0, f32::INFINITY, f32::INFINITY)
            }
        })
        .collect())
}

/// Ratio test and mutual check from two k-NN lists (distances are L2, not squared).
fn ratio_mutual(
    ab: &[(usize, f32, f32)],
    ba: &[(usize, f32, f32)],
    t: RatioTest,
) -> Vec<(u32, u32)> {
    ab.iter()
        .enumerate()
        .filter(|(i, m)| {
            m.1 < t.ratio * m.2 && (!t.mutual || ba.get(m.0).map(|b| b.0 == *i).unwrap_or(false))
        })
        .map(|(i, m)| (i as u32, m.0 as u32))
        .collect()
}

fn matchers(d: &Data) -> anyhow::Result<()> {
    let c = config(d)?;
    let dir = tempfile::tempdir()?;
    let ws = Workspace::new(dir.path());
    run_until(&ws, &c, "match", &[])?;
    let feats: FeaturesArtifact = ws.read_json("features", FEATURES_FILE)?;
    let pairs: PairsArtifact = ws.read_json("match", PAIRS_FILE)?;
    let chosen: Vec<(usize, usize)> = pairs
        .pairs
        .iter()
        .filter(|p| p.verified)
        .take(40)
        .map(|p| (p.a, p.b))
        .collect();
    let descs: Vec<Descriptors> = (0..feats.images.len())
        .map(|i| feats.load(&ws, i).map(|f| Descriptors::from_features(&f)))
        .collect::<Result<_, _>>()?;
    let mats: Vec<Mat> = descs.iter().map(to_mat).collect::<anyhow::Result<_>>()?;
    let t = RatioTest {
        ratio: c.matching.ratio,
        mutual: c.matching.mutual,
    };
    let _ = opencv::core::set_num_threads(1);
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build_global()
        .ok();
    let reference: Vec<HashSet<(u32, u32)>> = chosen
        .iter()
        .map(|&(a, b)| {
            match_brute_force(&descs[a], &descs[b], t)
                .into_iter()
                .collect()
        })
        .collect();
    let mut rows = Vec::new();
    let mut bench = |name: &str,
                     f: &mut dyn FnMut(usize, usize) -> anyhow::Result<Vec<(u32, u32)>>|
     -> anyhow::Result<()> {
        let mut best = f64::INFINITY;
        let mut found: Vec<HashSet<(u32, u32)>> = Vec::new();
        for _ in 0..d.repeat {
            let start = Instant::now();
            found = chosen
                .iter()
                .map(|&(a, b)| f(a, b).map(|m| m.into_iter().collect()))
                .collect::<anyhow::Result<_>>()?;
            best = best.min(start.elapsed().as_secs_f64());
        }
        let (mut tp, mut nf, mut nr) = (0, 0, 0);
        for (f, r) in found.iter().zip(&reference) {
            tp += f.intersection(r).count();
            nf += f.len();
            nr += r.len();
        }
        rows.push(format!(
            "| {name} | {:.2} | {:.3} | {:.3} |",
            1000.0 * best / chosen.len() as f64,
            tp as f64 / nr.max(1) as f64,
            tp as f64 / nf.max(1) as f64
        ));
        Ok(())
    };
    bench("armcal SGEMM brute force", &mut |a, b| {
        Ok(match_brute_force(&descs[a], &descs[b], t))
    })?;
    bench("kiddo k-d tree (exact, 128-D)", &mut |a, b| {
        let (ka, kb) = (KdTreeMatcher::new(&descs[a]), KdTreeMatcher::new(&descs[b]));
        Ok(kb.match_to(&descs[a], &descs[b], &ka, t))
    })?;
    let mut bf = opencv::features2d::BFMatcher::create(opencv::core::NORM_L2, false)?;
    bench("OpenCV BFMatcher (L2, knn 2, both ways)", &mut |a, b| {
        let ab = knn(&mut bf, &mats[a], &mats[b])?;
        let ba = knn(&mut bf, &mats[b], &mats[a])?;
        Ok(ratio_mutual(&ab, &ba, t))
    })?;
    let index: Ptr<opencv::flann::IndexParams> =
        Ptr::new(opencv::flann::KDTreeIndexParams::new(4)?).into();
    let search = Ptr::new(opencv::flann::SearchParams::new_1(32, 0.0, true)?);
    let mut flann = opencv::features2d::FlannBasedMatcher::new(&index, &search)?;
    bench(
        "OpenCV FLANN (4 k-d trees, 32 checks, both ways)",
        &mut |a, b| {
            let ab = knn(&mut flann, &mats[a], &mats[b])?;
            let ba = knn(&mut flann, &mats[b], &mats[a])?;
            Ok(ratio_mutual(&ab, &ba, t))
        },
    )?;
    let n: usize = chosen
        .iter()
        .map(|&(a, b)| descs[a].rows + descs[b].rows)
        .sum::<usize>()
        / (2 * chosen.len().max(1));
    println!("descriptor matchers on {} pairs of {} (about {n} features an image), one thread, best of {}", chosen.len(), c.inputs.images.display(), d.repeat);
    println!("| matcher | ms per pair | recall vs exact | precision vs exact |");
    println!("| --- | ---: | ---: | ---: |");
    for r in rows {
        println!("{r}");
    }
    // Where kiddo serves: 2-D radius queries over an image's keypoints (guided matching).
    let kps: Vec<Vec<[f64; 2]>> = (0..feats.images.len())
        .map(|i| {
            feats.load(&ws, i).map(|f| {
                f.keypoints
                    .iter()
                    .map(|k| [k.x as f64, k.y as f64])
                    .collect()
            })
        })
        .collect::<Result<_, _>>()?;
    let queries: Vec<[f64; 2]> = (0..20000u64)
        .map(|k| {
            let u = |s: u64| (armcal::util::hash::mix(k, s) >> 11) as f64 / (1u64 << 53) as f64;
            [u(1) * feats.width as f64, u(2) * feats.height as f64]
        })
        .collect();
    let r2 = 16.0f64 * 16.0;
    let (mut t_tree, mut t_scan, mut hits_tree, mut hits_scan) =
        (f64::INFINITY, f64::INFINITY, 0usize, 0usize);
    for _ in 0..d.repeat {
        let start = Instant::now();
        hits_tree = 0;
        for p in kps.iter().take(10) {
            let tree: kiddo::ImmutableKdTree<f64, 2> = kiddo::ImmutableKdTree::new_from_slice(p);
            for q in &queries {
                hits_tree += tree.within_unsorted::<kiddo::SquaredEuclidean>(q, r2).len();
            }
        }
        t_tree = t_tree.min(start.elapsed().as_secs_f64());
        let start = Instant::now();
        hits_scan = 0;
        for p in kps.iter().take(10) {
            for q in &queries {
                hits_scan += p
                    .iter()
                    .filter(|k| (k[0] - q[0]).powi(2) + (k[1] - q[1]).powi(2) <= r2)
                    .count();
            }
        }
        t_scan = t_scan.min(start.elapsed().as_secs_f64());
    }
    let n = 10 * queries.len();
    println!();
    println!("2-D radius queries (16 px) over an image's keypoints, {n} queries (tree build included), one thread");
    println!("| index | us per query | hits |");
    println!("| --- | ---: | ---: |");
    println!(
        "| kiddo ImmutableKdTree<f64, 2> | {:.3} | {hits_tree} |",
        1e6 * t_tree / n as f64
    );
    println!(
        "| linear scan | {:.3} | {hits_scan} |",
        1e6 * t_scan / n as f64
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Frontend(d) => frontend(&d),
        Command::Matchers(d) => matchers(&d),
    }
}

//! `armcal-bench`: benchmarks that print figures (never timed assertions in tests), with the
//! peer measured beside armcal in the same run, since these machines are noisy.
//!
//! - `frontend IMAGES POSES`: the features, match and tracks stages on a dataset, beside bare
//!   OpenCV SIFT on the same images with the same parameters at the same thread count.
//! - `matchers IMAGES POSES`: descriptor matchers on the same descriptor sets (the pose-guided
//!   pairs): armcal's SGEMM brute force, kiddo's exact k-d tree, OpenCV's BFMatcher and FLANN;
//!   time per pair on one thread, and recall and precision against the exact matches.
//! - `bundle`: the projective bundle adjustment on synthetic sequences beside Ceres (dense and
//!   sparse Schur), with armcal's time by phase.
//! - `cholesky`: dense against block-sparse Cholesky on reduced-camera-system patterns of
//!   growing density: the measured crossover behind the bundle's choice.
//! - `accuracy`: armcal beside the classical chessboard calibration (see accuracy.rs).
//! - `bias`: where in a rendered scene the tracks' positions move the calibration (bias.rs).
//! - `corpus [DIR...]`: armcal with its defaults on every data set of a corpus, against each
//!   set's reference.json, with COLMAP beside it where pycolmap is installed (see corpus.rs).

mod accuracy;
mod bias;
mod corpus;
mod speed;

use std::collections::HashSet;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use armcal::features::FeatureOptions;
use armcal::matching::descriptors::{match_brute_force, Descriptors, KdTreeMatcher, RatioTest};
use armcal::options::Config;
use armcal::pipeline::features::FeaturesArtifact;
use armcal::pipeline::matching::PairsArtifact;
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
    /// The projective bundle adjustment on synthetic problems of 20 to 200 views, beside Ceres.
    Bundle(BundleArgs),
    /// Calibration errors against ground truth on rendered sequences, over image and robot noise.
    Sweep(SweepArgs),
    /// armcal beside the classical chessboard calibration: rendered sequences against the
    /// truth over seeds and noise, and a real dataset's comparison table and hold-out.
    Accuracy(accuracy::AccuracyArgs),
    /// Whether the reported standard deviations are the errors' size (rendered sequences).
    Sigmas(accuracy::SigmasArgs),
    /// Where in a rendered scene the tracks' positions move the calibration (a linear model).
    Bias(bias::BiasArgs),
    /// Per stage wall time, CPU time and peak memory beside the bare-SIFT floor.
    Speed(speed::SpeedArgs),
    /// Dense against block-sparse Cholesky over camera-graph densities (the crossover).
    Cholesky(CholeskyArgs),
    /// armcal with its defaults on every data set of a corpus, one table against the
    /// references (and COLMAP where pycolmap is installed).
    Corpus(corpus::CorpusArgs),
}

#[derive(clap::Args)]
struct CholeskyArgs {
    /// Free cameras (11x11 blocks).
    #[arg(long, value_delimiter = ',', default_value = "50,100,200")]
    cameras: Vec<usize>,
    /// Probabilities that two cameras share a point (besides a band of 7 neighbours).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "0,0.02,0.05,0.1,0.2,0.3,0.5,1"
    )]
    density: Vec<f64>,
    /// Repetitions (the best is reported).
    #[arg(long, default_value_t = 3)]
    repeat: usize,
}

#[derive(clap::Args)]
struct SweepArgs {
    /// Sensor noise levels, grey levels (the resulting feature noise in px is measured).
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,4")]
    sensor_noise: Vec<f64>,
    /// Robot noise levels as deg:mm.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "0:0,0.05:0.1,0.2:0.5,0.2:2"
    )]
    robot_noise: Vec<String>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(clap::Args)]
struct BundleArgs {
    /// Views of each problem (points grow with them: 2k, 8k, 20k, 50k at 20, 50, 100, 200).
    #[arg(long, value_delimiter = ',', default_value = "20,50,100,200")]
    views: Vec<usize>,
    /// Levenberg-Marquardt iterations timed.
    #[arg(long, default_value_t = 10)]
    iterations: usize,
    /// Also time armcal with the dense and the sparse factorisation forced (the crossover).
    #[arg(long)]
    both: bool,
    /// Runs of each solver, armcal's and Ceres's; the fastest is reported (a shared machine).
    #[arg(long, default_value_t = 1)]
    repeat: usize,
    /// The Ceres peer (built by tools/bench/ceres/build.sh); skipped where absent.
    #[arg(long, default_value = "target/ceres_projective_ba")]
    ceres: PathBuf,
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
        total += speed::sift_one(&c.inputs.images.join(name), o)?;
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
    // armcal sets OpenCV to one thread once (util::opencv); the peer gets all threads for its
    // own run, and armcal's run gets one again. Safe here: nothing else runs meanwhile.
    armcal::util::opencv::serial();
    for _ in 0..d.repeat {
        let _ = opencv::core::set_num_threads(threads as i32);
        let (t, n) = opencv_sift(&c, &c.features, &images)?;
        let _ = opencv::core::set_num_threads(1);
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
    let feats: FeaturesArtifact = ws.read(&armcal::pipeline::features::FEATURES)?;
    let ours: usize = feats.images.iter().map(|e| e.count).sum();
    let stats: armcal::pipeline::tracks::TrackStats =
        ws.read(&armcal::pipeline::tracks::TRACK_STATS)?;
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
    let rows = d.unit_rows();
    let m = Mat::from_slice(&rows)?;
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

/// The descriptor matchers' common ground: the pairs each is timed on and the exact matches
/// it is judged against, and the table rows so far.
struct MatcherBench<'a> {
    chosen: &'a [(usize, usize)],
    reference: &'a [HashSet<(u32, u32)>],
    repeat: usize,
    rows: Vec<String>,
}

impl MatcherBench<'_> {
    /// Times `f` on every chosen pair (the best of `repeat`) and adds its row: ms per pair,
    /// recall and precision against the exact matches.
    fn bench(
        &mut self,
        name: &str,
        f: &mut dyn FnMut(usize, usize) -> anyhow::Result<Vec<(u32, u32)>>,
    ) -> anyhow::Result<()> {
        let mut best = f64::INFINITY;
        let mut found: Vec<HashSet<(u32, u32)>> = Vec::new();
        for _ in 0..self.repeat {
            let start = Instant::now();
            found = self
                .chosen
                .iter()
                .map(|&(a, b)| f(a, b).map(|m| m.into_iter().collect()))
                .collect::<anyhow::Result<_>>()?;
            best = best.min(start.elapsed().as_secs_f64());
        }
        let (mut tp, mut nf, mut nr) = (0, 0, 0);
        for (f, r) in found.iter().zip(self.reference) {
            tp += f.intersection(r).count();
            nf += f.len();
            nr += r.len();
        }
        self.rows.push(format!(
            "| {name} | {:.2} | {:.3} | {:.3} |",
            1000.0 * best / self.chosen.len() as f64,
            tp as f64 / nr.max(1) as f64,
            tp as f64 / nf.max(1) as f64
        ));
        Ok(())
    }
}

/// Where kiddo serves: 2-D radius queries over an image's keypoints (guided matching), a
/// k-d tree against a linear scan; prints their table.
fn radius_queries(ws: &Workspace, feats: &FeaturesArtifact, repeat: usize) -> anyhow::Result<()> {
    let kps: Vec<Vec<[f64; 2]>> = (0..feats.images.len())
        .map(|i| {
            feats.load(ws, i).map(|f| {
                f.keypoints
                    .iter()
                    .map(|k| [k.x as f64, k.y as f64])
                    .collect()
            })
        })
        .collect::<Result<_, _>>()?;
    let queries: Vec<[f64; 2]> = (0..20000u64)
        .map(|k| {
            let u = |s: u64| armcal::util::hash::unit(k, s);
            [u(1) * feats.width as f64, u(2) * feats.height as f64]
        })
        .collect();
    let r2 = 16.0f64 * 16.0;
    let (mut t_tree, mut t_scan, mut hits_tree, mut hits_scan) =
        (f64::INFINITY, f64::INFINITY, 0usize, 0usize);
    for _ in 0..repeat {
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

fn matchers(d: &Data) -> anyhow::Result<()> {
    let c = config(d)?;
    let dir = tempfile::tempdir()?;
    let ws = Workspace::new(dir.path());
    run_until(&ws, &c, "match", &[])?;
    let feats: FeaturesArtifact = ws.read(&armcal::pipeline::features::FEATURES)?;
    let pairs: PairsArtifact = ws.read(&armcal::pipeline::matching::PAIRS)?;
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
        ratio: c.matching.ratio as f32,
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
    let mut m = MatcherBench {
        chosen: &chosen,
        reference: &reference,
        repeat: d.repeat,
        rows: Vec::new(),
    };
    let kernel = format!(
        "armcal exact integer kernel ({})",
        armcal::matching::descriptors::kernel_name()
    );
    m.bench(&kernel, &mut |a, b| {
        Ok(match_brute_force(&descs[a], &descs[b], t))
    })?;
    m.bench("kiddo k-d tree (exact, 128-D)", &mut |a, b| {
        let (ka, kb) = (KdTreeMatcher::new(&descs[a]), KdTreeMatcher::new(&descs[b]));
        Ok(kb.match_to(&descs[a], &descs[b], &ka, t))
    })?;
    let mut bf = opencv::features2d::BFMatcher::create(opencv::core::NORM_L2, false)?;
    m.bench("OpenCV BFMatcher (L2, knn 2, both ways)", &mut |a, b| {
        let ab = knn(&mut bf, &mats[a], &mats[b])?;
        let ba = knn(&mut bf, &mats[b], &mats[a])?;
        Ok(ratio_mutual(&ab, &ba, t))
    })?;
    let index: Ptr<opencv::flann::IndexParams> =
        Ptr::new(opencv::flann::KDTreeIndexParams::new(4)?).into();
    let search = Ptr::new(opencv::flann::SearchParams::new_1(32, 0.0, true)?);
    let mut flann = opencv::features2d::FlannBasedMatcher::new(&index, &search)?;
    m.bench(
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
    for r in m.rows {
        println!("{r}");
    }
    radius_queries(&ws, &feats, d.repeat)
}

/// A synthetic projective problem: cameras on an arc looking at a cloud, each point seen by
/// (those of) a window of 8 consecutive views that image it, at least 2; observations with
/// 0.5 px noise, a perturbed start. Exactly 2k, 8k, 20k, 50k points at 20, 50, 100, 200 views.
fn synthetic(views: usize) -> armcal::projective::bundle::Problem {
    use armcal::projective::bundle::{Obs, Problem};
    use armcal::util::hash::mix;
    use nalgebra::{Matrix3, Matrix3x4, Rotation3, Vector3, Vector4};
    let u = |a: u64, b: u64| (mix(a, b) >> 11) as f64 / (1u64 << 53) as f64;
    let points = match views {
        v if v <= 20 => 2000,
        v if v <= 50 => 8000,
        v if v <= 100 => 20000,
        v => 250 * v,
    };
    let k = Matrix3::new(800.0, 0.0, 320.0, 0.0, 800.0, 240.0, 0.0, 0.0, 1.0);
    let cams: Vec<Matrix3x4<f64>> = (0..views)
        .map(|i| {
            let a = -0.6 + 1.2 * i as f64 / views as f64;
            let r =
                Rotation3::from_scaled_axis(Vector3::new(0.05 * (i as f64 * 0.7).sin(), -a, 0.02));
            let c = Vector3::new(
                1500.0 * a.sin(),
                30.0 * (i as f64 * 0.3).cos(),
                -1500.0 * a.cos() + 1500.0,
            );
            let mut rt = Matrix3x4::zeros();
            rt.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
            rt.set_column(3, &(-(r * c)));
            let p = k * rt;
            p / p.norm()
        })
        .collect();
    let mut pts = Vec::with_capacity(points);
    let mut obs = Vec::new();
    let gauss = |a: u64, b: u64| {
        (-2.0 * u(a, b).max(1e-300).ln()).sqrt() * (std::f64::consts::TAU * u(a, b ^ 0xFF)).cos()
    };
    // Candidates are drawn until `points` of them are seen by at least two views.
    let mut j = 0usize;
    while pts.len() < points {
        j += 1;
        let s = Vector4::new(
            600.0 * (u(j as u64, 1) - 0.5),
            400.0 * (u(j as u64, 2) - 0.5),
            1500.0 + 600.0 * (u(j as u64, 3) - 0.5),
            1.0,
        );
        let first = ((u(j as u64, 4) * views as f64) as usize).min(views.saturating_sub(8));
        let mut seen = 0;
        for c in first..(first + 8).min(views) {
            let h = cams[c] * s;
            let (x, y) = (h.x / h.z, h.y / h.z);
            if (0.0..640.0).contains(&x) && (0.0..480.0).contains(&y) {
                obs.push(Obs {
                    cam: c,
                    point: pts.len(),
                    x: [
                        x + 0.5 * gauss(j as u64, 10 + c as u64),
                        y + 0.5 * gauss(j as u64, 1000 + c as u64),
                    ],
                });
                seen += 1;
            }
        }
        if seen < 2 {
            obs.truncate(obs.len() - seen);
            continue;
        }
        pts.push(s / s.norm());
    }
    let (start_cams, start_points) =
        armcal::projective::bundle::perturbed_start(&cams, &pts, 1e-4, (7, 100_000), &u);
    Problem {
        cams: start_cams,
        points: start_points,
        obs,
        fixed: (0..views).map(|c| c == 0).collect(),
        distortion: armcal::projective::distortion::RadialDistortion::none(640, 480),
        estimate_distortion: false,
    }
}

/// Runs the Ceres peer on a problem file with a linear solver; (s per iteration, final RMS).
fn ceres_run(
    b: &BundleArgs,
    file: &std::path::Path,
    threads: usize,
    linear: &str,
) -> anyhow::Result<(f64, f64)> {
    let out = std::process::Command::new(&b.ceres)
        .arg(file)
        .arg(threads.to_string())
        .arg(b.iterations.to_string())
        .arg(linear)
        .output()?;
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let field = |name: &str| {
        text.split_whitespace()
            .skip_while(|t| *t != name)
            .nth(1)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    Ok((field("per_iteration_s"), field("final_rms")))
}

/// Writes a problem in the Ceres peer's text format: the counts, each camera's 12 entries,
/// each point's 4, each observation's camera, point and pixel.
fn write_problem(
    file: &std::fs::File,
    p: &armcal::projective::bundle::Problem,
) -> anyhow::Result<()> {
    use std::io::Write;
    let mut w = std::io::BufWriter::new(file);
    writeln!(w, "{} {} {}", p.cams.len(), p.points.len(), p.obs.len())?;
    for c in &p.cams {
        let row: Vec<String> = (0..12)
            .map(|k| format!("{:.17e}", c[(k / 4, k % 4)]))
            .collect();
        writeln!(w, "{}", row.join(" "))?;
    }
    for s in &p.points {
        writeln!(w, "{:.17e} {:.17e} {:.17e} {:.17e}", s[0], s[1], s[2], s[3])?;
    }
    for o in &p.obs {
        writeln!(w, "{} {} {:.17e} {:.17e}", o.cam, o.point, o.x[0], o.x[1])?;
    }
    Ok(())
}

/// A bundle report's seconds per iteration.
fn per_iteration(r: &armcal::projective::bundle::BundleReport) -> f64 {
    r.seconds / r.iterations.len().max(1) as f64
}

/// armcal's fastest bundle report under each solver rule timed, in the order timed.
type RuleReports = Vec<(
    armcal::projective::bundle::SolverRule,
    armcal::projective::bundle::BundleReport,
)>;

/// armcal's bundle adjustment of `problem` under each solver rule (Auto, and with --both the
/// dense and sparse ones forced), the fastest of --repeat runs of each.
fn time_armcal(b: &BundleArgs, problem: &armcal::projective::bundle::Problem) -> RuleReports {
    use armcal::projective::bundle::SolverRule;
    let rules: &[SolverRule] = if b.both {
        &[SolverRule::Auto, SolverRule::Dense, SolverRule::Sparse]
    } else {
        &[SolverRule::Auto]
    };
    let mut ours: RuleReports = Vec::new();
    for &rule in rules {
        for _ in 0..b.repeat.max(1) {
            let mut p = armcal::projective::bundle::Problem {
                cams: problem.cams.clone(),
                points: problem.points.clone(),
                obs: problem.obs.clone(),
                fixed: problem.fixed.clone(),
                distortion: problem.distortion,
                estimate_distortion: problem.estimate_distortion,
            };
            let opts = armcal::projective::bundle::BundleOptions {
                max_iterations: b.iterations,
                function_tolerance: 0.0,
                step_tolerance: 0.0,
                rcs_solver: rule,
                ..Default::default()
            };
            let rep = armcal::projective::bundle::adjust(&mut p, &opts);
            match ours.last_mut() {
                Some(last) if last.0 == rule => {
                    if per_iteration(&rep) < per_iteration(&last.1) {
                        last.1 = rep;
                    }
                }
                _ => ours.push((rule, rep)),
            }
        }
    }
    ours
}

/// Prints armcal's time by phase, per problem size and solver rule.
fn print_profiles(profiles: &[(usize, RuleReports)]) {
    println!();
    println!("armcal by phase, s per iteration (linearise: Jacobians and point terms; schur: point inverses and the reduced system; factor: Cholesky and solve; back: back-substitution; cost):");
    println!(
        "| views | rule | solver | n | fill | s/iter | linearise | schur | factor | back | cost |"
    );
    println!("| ---: | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    for (v, ours) in profiles {
        for (rule, r) in ours {
            let k = r.iterations.len().max(1) as f64;
            let p = &r.profile;
            println!(
                "| {v} | {rule:?} | {:?} | {} | {:.3} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} |",
                r.solver.solver,
                r.solver.dim,
                r.solver.fill,
                r.seconds / k,
                p.linearise / k,
                p.schur / k,
                p.factor / k,
                p.back / k,
                p.cost / k
            );
        }
    }
}

fn bundle(b: &BundleArgs) -> anyhow::Result<()> {
    use armcal::projective::bundle::RcsSolver;
    let threads = rayon::current_num_threads();
    println!("projective bundle adjustment, {} LM iterations timed, {threads} threads, best of {} (Ceres: SphereManifold, autodiff, DENSE_SCHUR and SPARSE_SCHUR)", b.iterations, b.repeat.max(1));
    println!("| views | points | observations | armcal s/iter (solver) | Ceres dense-Schur s/iter | Ceres sparse-Schur s/iter | armcal / dense-Schur | armcal / sparse-Schur | final RMS armcal / Ceres dense / sparse (px) |");
    println!("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    let mut profiles = Vec::new();
    for &v in &b.views {
        let problem = synthetic(v);
        let file = tempfile::NamedTempFile::new()?;
        write_problem(file.as_file(), &problem)?;
        let (npts, nobs) = (problem.points.len(), problem.obs.len());
        let ours = time_armcal(b, &problem);
        let (dense, dense_rms) = if b.ceres.is_file() {
            ceres_run(b, file.path(), threads, "dense_schur")?
        } else {
            (f64::NAN, f64::NAN)
        };
        let (sparse, sparse_rms) = if b.ceres.is_file() {
            ceres_run(b, file.path(), threads, "sparse_schur")?
        } else {
            (f64::NAN, f64::NAN)
        };
        let auto = &ours[0].1;
        let t = per_iteration(auto);
        let name = |s: RcsSolver| match s {
            RcsSolver::Dense => "dense",
            RcsSolver::Sparse => "sparse",
        };
        println!(
            "| {v} | {npts} | {nobs} | {t:.4} ({}) | {dense:.4} | {sparse:.4} | {:.2} | {:.2} | {:.4} / {:.4} / {:.4} |",
            name(auto.solver.solver),
            t / dense,
            t / sparse,
            auto.final_rms_px,
            dense_rms,
            sparse_rms
        );
        profiles.push((v, ours));
    }
    print_profiles(&profiles);
    if !b.ceres.is_file() {
        println!(
            "(no Ceres peer at {}: build it with tools/bench/ceres/build.sh)",
            b.ceres.display()
        );
    }
    Ok(())
}

/// Times dense and block-sparse Cholesky (factor and solve) on random SPD matrices with the
/// pattern of a camera graph: a band of 7 neighbours plus random pairs of the given density.
fn cholesky(a: &CholeskyArgs) -> anyhow::Result<()> {
    use armcal::optim::sparse_cholesky::Symbolic;
    use armcal::util::hash::mix;
    use nalgebra::{DMatrix, DVector};
    let u = |x: u64, y: u64| (mix(x, y) >> 11) as f64 / (1u64 << 53) as f64;
    println!("dense (blocked, {} threads) against block-sparse Cholesky (minimum degree), factor + solve, best of {}", rayon::current_num_threads(), a.repeat);
    println!("| cameras | n | density | fill of L | sparse / dense flops | dense s | sparse s | sparse / dense time | time ratio / flop ratio |");
    println!("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    for &nb in &a.cameras {
        for &p in &a.density {
            let mut pattern = Vec::new();
            for i in 0..nb {
                for j in 0..i {
                    if i - j <= 7 || u(nb as u64 * 1000 + i as u64, j as u64) < p {
                        pattern.push((i, j));
                    }
                }
            }
            let n = 11 * nb;
            let mut m = DMatrix::<f64>::zeros(n, n);
            for (k, &(i, j)) in pattern.iter().enumerate() {
                for r in 0..11 {
                    for c in 0..11 {
                        let v = u(k as u64, (r * 11 + c) as u64) - 0.5;
                        m[(11 * i + r, 11 * j + c)] = v;
                        m[(11 * j + c, 11 * i + r)] = v;
                    }
                }
            }
            for r in 0..n {
                let off: f64 = m.row(r).iter().map(|v| v.abs()).sum();
                m[(r, r)] = off + 1.0;
            }
            let b = DVector::<f64>::from_fn(n, |i, _| u(7, i as u64) - 0.5);
            let sizes = vec![11; nb];
            let sym = Symbolic::new(&sizes, &pattern, None);
            let (sf, df) = sym.flops();
            let mut best = (f64::INFINITY, f64::INFINITY);
            let mut diff = 0.0;
            for _ in 0..a.repeat {
                let t = Instant::now();
                let xd = armcal::optim::cholesky::solve(m.clone(), &b)
                    .context("dense Cholesky failed")?;
                best.0 = best.0.min(t.elapsed().as_secs_f64());
                let t = Instant::now();
                let mut f = sym.zeros();
                for i in 0..nb {
                    f.add(i, i, &m.view((11 * i, 11 * i), (11, 11)))?;
                }
                for &(i, j) in &pattern {
                    f.add(i, j, &m.view((11 * i, 11 * j), (11, 11)))?;
                }
                f.factor()?;
                let xs = f.solve(&b)?;
                best.1 = best.1.min(t.elapsed().as_secs_f64());
                diff = (&xs - &xd).norm() / xd.norm();
            }
            anyhow::ensure!(diff < 1e-9, "sparse and dense solutions differ by {diff}");
            println!(
                "| {nb} | {n} | {p} | {:.3} | {:.3} | {:.5} | {:.5} | {:.3} | {:.2} |",
                sym.nnz() as f64 / (n * (n + 1) / 2) as f64,
                sf / df,
                best.0,
                best.1,
                best.1 / best.0,
                (best.1 / best.0) / (sf / df)
            );
        }
    }
    Ok(())
}

/// Renders one sequence, runs the whole pipeline, returns the errors against the truth:
/// (feature RMS px, focal %, pp px, hand-eye deg, hand-eye mm, focal std %, reprojection RMS).
fn sweep_one(seed: u64, sensor: f64, robot_deg: f64, robot_mm: f64) -> anyhow::Result<[f64; 7]> {
    use armcal::pipeline::calibrate::CalibrationArtifact;
    use armcal::render::scene::{SceneSpec, DEFAULT_SCENE};
    use armcal::render::{render_sequence, RenderOptions};
    let scene = SceneSpec::from_toml(DEFAULT_SCENE).map_err(anyhow::Error::msg)?;
    let o = RenderOptions {
        seed,
        noise_sigma: sensor,
        robot_noise_deg: robot_deg,
        robot_noise_mm: robot_mm,
        ..Default::default()
    };
    let seq = render_sequence(&scene, &o).map_err(anyhow::Error::msg)?;
    let (dir, images, poses) = accuracy::write_sequence(&seq)?;
    let mut c = Config::default();
    c.inputs.images = images;
    c.inputs.poses = poses;
    // The prior follows the robot noise (a floor keeps it positive when there is none).
    c.calibrate.pose_prior_deg = Some(robot_deg.max(0.005));
    c.calibrate.pose_prior_mm = Some(robot_mm.max(0.01));
    let ws = Workspace::new(dir.path().join("w"));
    pipeline::run(&ws, &c, &RunRequest::default(), &mut |_| {})?;
    let proj: armcal::pipeline::projective::ProjectiveArtifact =
        ws.read(&armcal::pipeline::projective::PROJECTIVE)?;
    let a: CalibrationArtifact = ws.read(&armcal::pipeline::calibrate::CALIBRATION)?;
    let t = seq.truth.camera.intrinsics;
    let i = a.intrinsics;
    let focal =
        100.0 * ((i.alpha_u / t.alpha_u - 1.0).abs()).max((i.alpha_v / t.alpha_v - 1.0).abs());
    let pp = (i.u0 - t.u0).hypot(i.v0 - t.v0);
    let rot = a
        .hand_eye
        .hand_from_cam
        .rotation
        .angle_to(&seq.truth.hand_from_cam.rotation)
        .to_degrees();
    let tr = (a.hand_eye.hand_from_cam.translation.vector
        - seq.truth.hand_from_cam.translation.vector)
        .norm();
    let sd = 100.0 * a.std_dev["alpha_u"] / t.alpha_u;
    Ok([proj.rms_px, focal, pp, rot, tr, sd, a.fit.rms_px])
}

fn sweep(a: &SweepArgs) -> anyhow::Result<()> {
    println!(
        "calibration errors against ground truth, rendered sample scene (16 views), seed {}",
        a.seed
    );
    println!("| sensor noise (grey) | robot noise (deg / mm) | feature RMS (px) | focal error (%) | focal std (%) | principal point error (px) | hand-eye rotation error (deg) | hand-eye translation error (mm) | reprojection RMS (px) |");
    println!("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    let row = |sensor: f64, rd: f64, rm: f64| -> anyhow::Result<()> {
        match sweep_one(a.seed, sensor, rd, rm) {
            Ok(e) => println!("| {sensor} | {rd} / {rm} | {:.3} | {:.3} | {:.3} | {:.2} | {:.3} | {:.2} | {:.3} |", e[0], e[1], e[5], e[2], e[3], e[4], e[6]),
            Err(err) => println!("| {sensor} | {rd} / {rm} | failed: {err} | | | | | | |"),
        }
        Ok(())
    };
    for &s in &a.sensor_noise {
        row(s, 0.02, 0.05)?;
    }
    for r in &a.robot_noise {
        let (d, m) = r.split_once(':').context("robot noise as deg:mm")?;
        row(1.0, d.parse()?, m.parse()?)?;
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Frontend(d) => frontend(&d),
        Command::Matchers(d) => matchers(&d),
        Command::Bundle(b) => bundle(&b),
        Command::Sweep(a) => sweep(&a),
        Command::Accuracy(a) => accuracy::accuracy(&a),
        Command::Sigmas(a) => accuracy::sigmas(&a),
        Command::Bias(a) => bias::bias(&a),
        Command::Speed(a) => speed::speed(&a),
        Command::Cholesky(a) => cholesky(&a),
        Command::Corpus(a) => corpus::corpus(&a),
    }
}

//! `armcal-bench accuracy`: armcal's pattern-free calibration beside the classical chessboard
//! calibration, against the ground truth of rendered sequences (the lab scene with the board on
//! its table, cameras aimed at it), over seeds and noise levels; and on a real dataset with a
//! board (tabb1), the comparison table and the hold-out prediction error of both.

use std::path::PathBuf;

use anyhow::Context;
use armcal::options::Config;
use armcal::pipeline::compare::{markdown, CompareArtifact, Row};
use armcal::pipeline::{self, RunRequest};
use armcal::poses::Direction;
use armcal::render::scene::ChessboardSpec;
use armcal::runner::Workspace;

#[derive(clap::Args)]
pub struct AccuracyArgs {
    /// Seeds of the rendered sequences.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    seeds: Vec<u64>,
    /// Sensor noise levels, grey levels.
    #[arg(long, value_delimiter = ',', default_value = "1,3")]
    sensor_noise: Vec<f64>,
    /// Robot noise levels as deg:mm.
    #[arg(long, value_delimiter = ',', default_value = "0.02:0.05,0.1:0.3")]
    robot_noise: Vec<String>,
    /// Images per sequence.
    #[arg(long, default_value_t = 16)]
    count: usize,
    /// A real dataset with a visible board (images folder; its pose file is
    /// robot_cali.txt, hand_from_base, as tabb1's), run after the rendered ones.
    #[arg(long)]
    tabb1: Option<PathBuf>,
    #[arg(long, default_value = "8x6")]
    board: String,
    #[arg(long, default_value_t = 28.5)]
    square: f64,
    /// Keep each rendered sequence with its work directory (the folder is printed), to rerun a
    /// stage on it.
    #[arg(long)]
    keep: bool,
    /// Options merged over the defaults (a TOML file as `armcal run --config` takes), to
    /// compare a variant with the defaults on the same sequences.
    #[arg(long)]
    config: Option<PathBuf>,
}

/// Writes a rendered sequence into a temporary folder: `images/`, `poses.txt` (the reported
/// poses, base_from_hand, mm) and `ground_truth.json` beside it.
pub fn write_sequence(
    seq: &armcal::render::Sequence,
) -> anyhow::Result<(tempfile::TempDir, PathBuf, PathBuf)> {
    let dir = tempfile::tempdir()?;
    let (images, poses) = seq.write(dir.path())?;
    Ok((dir, images, poses))
}

/// Per method: focal error (%, worst of the two), principal point (px), hand-eye rotation
/// (deg) and translation (mm), hold-out median (px).
type Errors = [f64; 5];

fn errors(cmp: &CompareArtifact, label: &str, holdout: &str) -> Errors {
    let nan = f64::NAN;
    let row: Option<&Row> = cmp.rows.iter().find(|r| r.label == label);
    let e = row.and_then(|r| r.truth_error.clone());
    let focal = e
        .as_ref()
        .and_then(|e| e.focal_pct)
        .map(|f| f[0].abs().max(f[1].abs()))
        .unwrap_or(nan);
    let h = cmp
        .holdout
        .iter()
        .find(|h| h.method.starts_with(holdout))
        .map(|h| h.prediction.median_px)
        .unwrap_or(nan);
    [
        focal,
        e.as_ref().and_then(|e| e.principal_point_px).unwrap_or(nan),
        e.as_ref().and_then(|e| e.rotation_deg).unwrap_or(nan),
        e.as_ref().and_then(|e| e.translation_mm).unwrap_or(nan),
        h,
    ]
}

/// How a bench names the options it ran with.
pub fn options_label(config: Option<&std::path::Path>) -> String {
    config.map_or("its defaults".to_string(), |p| {
        format!("the options of {}", p.display())
    })
}

/// How a bench names the lab scene it rendered (with or without its chessboard).
pub fn scene_label(no_board: bool) -> &'static str {
    if no_board {
        " without the chessboard"
    } else {
        ""
    }
}

/// The defaults, with a config file's keys merged over them where one is given (`--config`).
pub fn defaults_with(config: Option<&std::path::Path>) -> anyhow::Result<Config> {
    Ok(match config {
        Some(p) => Config::merged_with_file(&Config::default(), p)?,
        None => Config::default(),
    })
}

fn one(
    seed: u64,
    sensor: f64,
    robot_deg: f64,
    robot_mm: f64,
    count: usize,
    keep: bool,
    base: &Config,
) -> anyhow::Result<(Errors, Errors, usize)> {
    let (seq, board) = armcal::render::lab_board_sequence(seed, count, sensor, robot_deg, robot_mm)
        .map_err(anyhow::Error::msg)?;
    let (dir, images, poses) = write_sequence(&seq)?;
    let result = one_in(&seq, &board, &dir, images, poses, base);
    if keep {
        let kept = dir.keep();
        eprintln!(
            "[accuracy] seed {seed}, sensor noise {sensor}, robot noise {robot_deg} / {robot_mm}: kept {} (work directory w/)",
            kept.display()
        );
    }
    result
}

fn one_in(
    seq: &armcal::render::Sequence,
    board: &ChessboardSpec,
    dir: &tempfile::TempDir,
    images: PathBuf,
    poses: PathBuf,
    base: &Config,
) -> anyhow::Result<(Errors, Errors, usize)> {
    let mut cfg = base.clone();
    cfg.inputs.images = images;
    cfg.inputs.poses = poses;
    cfg.classical.board = Some(format!("{}x{}", board.cols, board.rows));
    cfg.classical.square_mm = Some(board.square_mm);
    // armcal's defaults: the robot noise is estimated from the fit, not told.
    let ws = Workspace::new(dir.path().join("w"));
    // The pattern-free pipeline, then the classical baseline on its own, so that either
    // failing leaves the other's figures (a failure is reported as NaN).
    let target = |t: &str| RunRequest {
        target: Some(t.into()),
        ..Default::default()
    };
    let armcal_ok = pipeline::run(&ws, &cfg, &target("calibrate"), &mut |_| {});
    let classical_ok = pipeline::run(&ws, &cfg, &target("classical"), &mut |_| {});
    if let (Err(a), Err(c)) = (&armcal_ok, &classical_ok) {
        anyhow::bail!("armcal: {a}; classical: {c}");
    }
    if let Err(e) = &armcal_ok {
        eprintln!(
            "[accuracy] seed {}: armcal failed: {e}",
            seq.truth.options.seed
        );
    }
    if armcal_ok.is_err() {
        // The comparison needs armcal's calibration: the classical figures from its artifact.
        let c: armcal::pipeline::classical::ClassicalArtifact =
            ws.read(&armcal::pipeline::classical::CLASSICAL)?;
        let t = &seq.truth;
        let j = &c.joint.model;
        let focal = 100.0
            * (j.intrinsics.alpha_u / t.camera.intrinsics.alpha_u - 1.0)
                .abs()
                .max((j.intrinsics.alpha_v / t.camera.intrinsics.alpha_v - 1.0).abs());
        let pp = (j.intrinsics.u0 - t.camera.intrinsics.u0)
            .hypot(j.intrinsics.v0 - t.camera.intrinsics.v0);
        let he = j.cam_from_hand.inverse();
        let [rot, tr] = armcal::compare::hand_eye_diff(&he, &t.hand_from_cam);
        let h = c
            .holdout
            .map(|h| h.prediction.median_px)
            .unwrap_or(f64::NAN);
        return Ok(([f64::NAN; 5], [focal, pp, rot, tr, h], c.images.len()));
    }
    pipeline::run(&ws, &cfg, &target("compare"), &mut |_| {})?;
    let cmp: CompareArtifact = ws.read(&armcal::pipeline::compare::COMPARE)?;
    let views = cmp
        .rows
        .iter()
        .find(|r| r.label == "joint fit, poses fixed")
        .and_then(|r| r.views)
        .unwrap_or(0);
    Ok((
        errors(&cmp, "armcal, pattern-free", "armcal"),
        errors(&cmp, "joint fit, poses fixed", "classical"),
        views,
    ))
}

fn fmt(e: &Errors) -> String {
    format!(
        "{:.3} | {:.2} | {:.3} | {:.2} | {:.3}",
        e[0], e[1], e[2], e[3], e[4]
    )
}

pub fn accuracy(a: &AccuracyArgs) -> anyhow::Result<()> {
    let base = defaults_with(a.config.as_deref())?;
    if let Some(p) = &a.config {
        println!("options merged from {}", p.display());
    }
    println!("armcal (pattern-free) beside the classical joint fit on the chessboard (robot poses fixed), against the ground truth; rendered lab scene with the board on the table, {} images a sequence; hold-out: every 4th image predicted from its robot pose (median px); NaN: the method failed on that sequence", a.count);
    println!("| seed | sensor noise (grey) | robot noise (deg / mm) | board views | armcal focal (%) | pp (px) | rot (deg) | trans (mm) | hold-out (px) | classical focal (%) | pp (px) | rot (deg) | trans (mm) | hold-out (px) |");
    println!("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    let mut levels: Vec<(f64, f64, f64)> = Vec::new();
    for &s in &a.sensor_noise {
        for r in &a.robot_noise {
            let (d, m) = r.split_once(':').context("robot noise as deg:mm")?;
            levels.push((s, d.parse()?, m.parse()?));
        }
    }
    let mut summary = Vec::new();
    for &(s, d, m) in &levels {
        // Per method: sums of the errors where it succeeded, successes, failures.
        let mut sums = [[0.0; 5]; 2];
        let mut ok = [0usize; 2];
        for &seed in &a.seeds {
            let (ours, theirs) = match one(seed, s, d, m, a.count, a.keep, &base) {
                Ok((ours, theirs, views)) => {
                    println!(
                        "| {seed} | {s} | {d} / {m} | {views} | {} | {} |",
                        fmt(&ours),
                        fmt(&theirs)
                    );
                    (ours, theirs)
                }
                Err(e) => {
                    println!("| {seed} | {s} | {d} / {m} | failed: {e} | | | | | | | | | | |");
                    ([f64::NAN; 5], [f64::NAN; 5])
                }
            };
            for (k, e) in [ours, theirs].iter().enumerate() {
                if e[0].is_finite() {
                    ok[k] += 1;
                    for q in 0..5 {
                        sums[k][q] += e[q];
                    }
                }
            }
        }
        let mean = |k: usize| sums[k].map(|x| x / ok[k].max(1) as f64);
        summary.push((s, d, m, mean(0), mean(1), ok));
    }
    let n = a.seeds.len();
    println!("\nmeans over the seeds where each method succeeded");
    println!("| sensor noise (grey) | robot noise (deg / mm) | succeeded: armcal / classical (of {n}) | armcal focal (%) | pp (px) | rot (deg) | trans (mm) | hold-out (px) | classical focal (%) | pp (px) | rot (deg) | trans (mm) | hold-out (px) |");
    println!("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    for (s, d, m, ours, theirs, ok) in &summary {
        println!(
            "| {s} | {d} / {m} | {} / {} | {} | {} |",
            ok[0],
            ok[1],
            fmt(ours),
            fmt(theirs)
        );
    }
    if let Some(dir) = &a.tabb1 {
        let work = tempfile::tempdir()?;
        let mut cfg = Config::default();
        cfg.inputs.images = std::fs::canonicalize(dir)?;
        cfg.inputs.poses = cfg.inputs.images.join("robot_cali.txt");
        cfg.poses.direction = Direction::HandFromBase;
        cfg.classical.board = Some(a.board.clone());
        cfg.classical.square_mm = Some(a.square);
        let ws = Workspace::new(work.path().join("w"));
        pipeline::run(&ws, &cfg, &RunRequest::default(), &mut |_| {})?;
        let req = RunRequest {
            target: Some("compare".into()),
            ..Default::default()
        };
        pipeline::run(&ws, &cfg, &req, &mut |_| {})?;
        let cmp: CompareArtifact = ws.read(&armcal::pipeline::compare::COMPARE)?;
        println!("\n{}: armcal beside the classical rows\n", dir.display());
        println!("{}", markdown(&cmp));
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct SigmasArgs {
    /// Seeds of the rendered sequences.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20"
    )]
    seeds: Vec<u64>,
    /// Sensor noise, grey levels.
    #[arg(long, default_value_t = 1.0)]
    sensor_noise: f64,
    /// Robot noise levels as deg:mm.
    #[arg(long, value_delimiter = ',', default_value = "0.02:0.05,0.1:0.3")]
    robot_noise: Vec<String>,
    /// Images per sequence.
    #[arg(long, default_value_t = 16)]
    count: usize,
    /// Options (TOML, as `armcal run --config`) over the defaults, to check the sigmas of
    /// other settings.
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Also print every sequence's errors (and the images' blur the tracks used), so that two
    /// settings can be compared seed by seed.
    #[arg(long)]
    per_seed: bool,
    /// Render the lab scene without its chessboard (the table's texture where it lay), the
    /// views aimed as with it.
    #[arg(long)]
    no_board: bool,
}

/// The parameters whose standard deviations are checked: the intrinsics, and the hand-eye
/// (cam_from_hand) rotation about the camera axes and translation, as calibration.json states
/// their standard deviations.
const SIGMA_NAMES: [&str; 11] = [
    "alpha_u", "alpha_v", "skew", "u0", "v0", "rot_x", "rot_y", "rot_z", "t_x", "t_y", "t_z",
];

/// The root mean square of the finite values (0 where there are none).
fn rms_finite(values: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = values.filter(|x| x.is_finite()).collect();
    (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// Units of [`SIGMA_NAMES`]' errors, as the table prints them.
const SIGMA_UNITS: [&str; 11] = [
    "px", "px", "px", "px", "px", "deg", "deg", "deg", "mm", "mm", "mm",
];

/// Errors of one calibration against the truth (in [`SIGMA_UNITS`]) and its own standard
/// deviations of them.
fn errors_and_sigmas(
    cal: &armcal::pipeline::calibrate::CalibrationArtifact,
    truth: &armcal::render::GroundTruth,
) -> (Vec<f64>, Vec<f64>) {
    let (i, t) = (&cal.intrinsics, &truth.camera.intrinsics);
    let s = |k: &str| cal.std_dev.get(k).copied().unwrap_or(f64::NAN);
    // cam_from_hand's rotation error as the left perturbation the fit's covariance is about:
    // R_est = exp([d]) R_true.
    let r_est = cal.hand_eye.cam_from_hand.rotation;
    let r_true = truth.cam_from_hand.rotation;
    let d = (r_est * r_true.inverse()).scaled_axis();
    let te = cal.hand_eye.cam_from_hand.translation.vector - truth.cam_from_hand.translation.vector;
    let errors = vec![
        i.alpha_u - t.alpha_u,
        i.alpha_v - t.alpha_v,
        i.skew - t.skew,
        i.u0 - t.u0,
        i.v0 - t.v0,
        d.x.to_degrees(),
        d.y.to_degrees(),
        d.z.to_degrees(),
        te.x,
        te.y,
        te.z,
    ];
    let sigmas = SIGMA_NAMES
        .iter()
        .zip(&SIGMA_UNITS)
        .map(|(k, u)| if *u == "deg" { s(k).to_degrees() } else { s(k) })
        .collect();
    (errors, sigmas)
}

/// `armcal-bench sigmas`: are the reported standard deviations the errors' size? Over rendered
/// sequences (the lab scene, known truth), per parameter the RMS of error / sigma (1 when the
/// sigmas are right) and the share of errors within 3 sigma (99.7% for a normal error).
pub fn sigmas(a: &SigmasArgs) -> anyhow::Result<()> {
    let names = SIGMA_NAMES;
    let base = defaults_with(a.config.as_deref())?;
    println!(
        "armcal with {} on rendered lab sequences{} ({} images, sensor noise {} grey), errors against the truth in units of the reported standard deviations",
        options_label(a.config.as_deref()),
        scene_label(a.no_board),
        a.count,
        a.sensor_noise
    );
    for r in &a.robot_noise {
        let (d, m) = r.split_once(':').context("robot noise as deg:mm")?;
        let (d, m): (f64, f64) = (d.parse()?, m.parse()?);
        let mut all: Vec<(Vec<f64>, Vec<f64>)> = Vec::new();
        let mut noise = Vec::new();
        let mut rows = Vec::new();
        let mut failed = 0;
        for &seed in &a.seeds {
            match sigma_run(seed, a.sensor_noise, d, m, a.count, !a.no_board, &base) {
                Ok((z, n, blur)) => {
                    rows.push((seed, blur));
                    all.push(z);
                    noise.push(n);
                }
                Err(e) => {
                    failed += 1;
                    eprintln!("seed {seed}, robot noise {d} / {m}: failed: {e}");
                }
            }
        }
        println!(
            "\nrobot noise {d} deg / {m} mm: {} sequences ({failed} failed); estimated robot noise, mean: {:.4} deg, {:.3} mm per axis",
            all.len(),
            noise.iter().map(|n: &[f64; 2]| n[0]).sum::<f64>() / noise.len().max(1) as f64,
            noise.iter().map(|n| n[1]).sum::<f64>() / noise.len().max(1) as f64
        );
        println!("| parameter | RMS of error / sigma | mean of error / sigma | within 3 sigma (%) | largest abs(error / sigma) | RMS of error | RMS of sigma |");
        println!("| --- | ---: | ---: | ---: | ---: | ---: | ---: |");
        for (k, name) in names.iter().enumerate() {
            let z: Vec<f64> = all
                .iter()
                .map(|(e, s)| e[k] / s[k])
                .filter(|z| z.is_finite())
                .collect();
            if z.is_empty() {
                println!("| {name} | - | - | - | - | - | - |");
                continue;
            }
            let unit = SIGMA_UNITS[k];
            let e_rms = rms_finite(all.iter().map(|(e, _)| e[k]));
            let s_rms = rms_finite(all.iter().map(|(_, s)| s[k]));
            let rms = rms_finite(z.iter().copied());
            let within =
                100.0 * z.iter().filter(|z| z.abs() <= 3.0).count() as f64 / z.len() as f64;
            let worst = z.iter().fold(0.0f64, |w, z| w.max(z.abs()));
            // A mean far from 0 (beyond about 2 / sqrt(n)) is a bias, which no sigma scale
            // can make calibrated.
            let mean = z.iter().sum::<f64>() / z.len() as f64;
            println!("| {name} | {rms:.2} | {mean:+.2} | {within:.0} | {worst:.1} | {e_rms:.4} {unit} | {s_rms:.4} {unit} |");
        }
        if a.per_seed {
            println!("\nerrors per sequence ({}), and the images' blur the tracks used (px; * estimated)", SIGMA_UNITS.join(", "));
            println!("| seed | {} | blur |", names.join(" | "));
            println!("| ---: |{} ---: |", " ---: |".repeat(names.len()));
            for ((seed, blur), (errors, _)) in rows.iter().zip(&all) {
                let cells: Vec<String> = errors.iter().map(|e| format!("{e:+.4}")).collect();
                let star = if blur.estimated { "*" } else { "" };
                println!(
                    "| {seed} | {} | {:.3}{star} |",
                    cells.join(" | "),
                    blur.sigma_px
                );
            }
        }
    }
    Ok(())
}

fn sigma_run(
    seed: u64,
    sensor: f64,
    robot_deg: f64,
    robot_mm: f64,
    count: usize,
    board: bool,
    base: &Config,
) -> anyhow::Result<((Vec<f64>, Vec<f64>), [f64; 2], armcal::tracks::BlurEstimate)> {
    let (seq, _) = armcal::render::lab_sequence(seed, count, sensor, robot_deg, robot_mm, board)
        .map_err(anyhow::Error::msg)?;
    let (dir, images, poses) = write_sequence(&seq)?;
    let mut cfg = base.clone();
    cfg.inputs.images = images;
    cfg.inputs.poses = poses;
    // The self-check refits without some views; it does not change the calibration.
    cfg.calibrate.holdout_every = 0;
    let ws = Workspace::new(dir.path().join("w"));
    let req = RunRequest {
        target: Some("calibrate".into()),
        ..Default::default()
    };
    pipeline::run(&ws, &cfg, &req, &mut |_| {})?;
    let cal: armcal::pipeline::calibrate::CalibrationArtifact =
        ws.read(&armcal::pipeline::calibrate::CALIBRATION)?;
    let n = cal
        .fit
        .noise
        .map(|n| [n.pose_deg, n.pose_mm])
        .unwrap_or([f64::NAN; 2]);
    let tracks: armcal::pipeline::tracks::TrackStats =
        ws.read(&armcal::pipeline::tracks::TRACK_STATS)?;
    Ok((errors_and_sigmas(&cal, &seq.truth), n, tracks.image_blur))
}

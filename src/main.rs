//! The `armcal` command line: parsed arguments become a validated [`Config`] and a
//! [`RunRequest`]; everything else happens in the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use armcal::options::Config;
use armcal::pipeline::{self, RunRequest};
use armcal::poses::{AngleUnit, Direction, LengthUnit, PoseFormat};
use armcal::runner::Workspace;
use clap::{Args, Parser, Subcommand};

/// Name of the effective configuration a work directory keeps.
const WORK_CONFIG: &str = "config.toml";

#[derive(Parser)]
#[command(
    name = "armcal",
    version,
    about = "Calibrate a camera on a robot arm from images and hand poses, without a calibration pattern"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the whole pipeline (as far as it is built) on a folder of images and a pose file.
    Run(RunArgs),
    /// Print each stage of a work directory as done, stale (and why) or missing.
    Status(WorkArgs),
    /// Stage `poses`: pair the images with the pose file's hand poses.
    Poses(StageArgs),
    /// Stage `motion`: check that the hand motions determine the calibration (section 4.1).
    Motion(StageArgs),
    /// Stage `features`: SIFT keypoints and RootSIFT descriptors per image.
    Features(FeaturesArgs),
    /// Stage `match`: pairs, descriptor matches, geometric verification (F, H), guided matching.
    Match(MatchArgs),
    /// Stage `tracks`: verified matches joined into tracks across the sequence.
    Tracks(FeaturesArgs),
    /// Stage `init`: the initial pair, F, canonical projective cameras, first points.
    Init(StageArgs),
    /// Stage `projective`: all views (DLT resection) and the projective bundle adjustment.
    Projective(StageArgs),
    /// Stage `upgrade`: the metric upgrade by the robot motions (eq. 6), intrinsics and hand-eye.
    Upgrade(StageArgs),
    /// Stage `calibrate`: the metric bundle adjustment, calibration.json and the exports.
    Calibrate(StageArgs),
    /// Stage `export`: COLMAP text model, coloured PLY, hand-eye as a matrix, URDF joint and
    /// ROS static transform arguments.
    Export(StageArgs),
    /// The classical baseline on a visible chessboard: corners, calibrateCamera (all views and
    /// disjoint subsets), the OpenCV hand-eye methods, the joint refinement, the hold-out check.
    Classical(ClassicalArgs),
    /// Stage `chessboard` alone: the board's corners in every image.
    Chessboard(StageArgs),
    /// The paper's Table 1 for a work directory: classical rows, armcal's, the ground truth
    /// where known, and the hold-out prediction error (compare.json, compare.md).
    Compare(StageArgs),
}

#[derive(Args)]
struct ClassicalArgs {
    /// Folder of images.
    images: PathBuf,
    /// Pose file (or folder of ViSP pose files), one hand pose per image.
    poses: PathBuf,
    /// Inner corners of the board, COLSxROWS (e.g. 8x6).
    #[arg(long)]
    board: String,
    /// Square size, mm.
    #[arg(long)]
    square: f64,
    /// Work directory [default: a folder beside the images, IMAGES-armcal].
    #[arg(long)]
    work: Option<PathBuf>,
    /// Rerun the classical stages even if up to date.
    #[arg(long)]
    force: bool,
    #[command(flatten)]
    options: OptionFlags,
}

#[derive(Args)]
struct RunArgs {
    /// Folder of images.
    images: PathBuf,
    /// Pose file (or folder of ViSP pose files), one hand pose per image.
    poses: PathBuf,
    /// Work directory [default: a folder beside the images, IMAGES-armcal].
    #[arg(long)]
    work: Option<PathBuf>,
    /// Rerun from this stage on.
    #[arg(long)]
    from: Option<String>,
    /// Stop after this stage.
    #[arg(long)]
    until: Option<String>,
    /// Rerun this stage even if up to date (repeatable).
    #[arg(long)]
    force: Vec<String>,
    /// Also run the classical chessboard baseline: inner corners COLSxROWS (e.g. 8x6).
    #[arg(long, requires = "square")]
    board: Option<String>,
    /// The chessboard's square size, mm.
    #[arg(long, requires = "board")]
    square: Option<f64>,
    #[command(flatten)]
    options: OptionFlags,
}

#[derive(Args)]
struct WorkArgs {
    /// Work directory.
    #[arg(long)]
    work: PathBuf,
}

#[derive(Args)]
struct StageArgs {
    /// Work directory made by `armcal run` (it keeps the inputs and options in config.toml).
    #[arg(long)]
    work: PathBuf,
    /// Rerun this stage even if up to date.
    #[arg(long)]
    force: bool,
    #[command(flatten)]
    options: OptionFlags,
}

#[derive(Args)]
struct FeaturesArgs {
    #[command(flatten)]
    stage: StageArgs,
    /// Also write PNG overlays into WORK/<stage>/draw/.
    #[arg(long)]
    draw: bool,
}

#[derive(Args)]
struct MatchArgs {
    #[command(flatten)]
    stage: StageArgs,
    /// Also draw the matches of one pair (image names or indices) into WORK/match/draw/.
    #[arg(long, num_args = 2, value_names = ["A", "B"])]
    draw: Option<Vec<String>>,
}

/// Options that override the config file.
#[derive(Args, Default)]
struct OptionFlags {
    /// TOML file of options (see README.md); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Pose file format.
    #[arg(long, value_enum)]
    pose_format: Option<PoseFormat>,
    /// Which way the pose file's transforms go.
    #[arg(long, value_enum)]
    pose_direction: Option<Direction>,
    /// Translation unit of the pose file [default: the format's].
    #[arg(long, value_enum)]
    length_unit: Option<LengthUnit>,
    /// Angle unit of the pose file [default: the format's].
    #[arg(long, value_enum)]
    angle_unit: Option<AngleUnit>,
    /// Largest accepted |R^T R - I| entry of a pose's rotation.
    #[arg(long)]
    rotation_tolerance: Option<f64>,
    /// Motion check: smallest rotation (deg) whose axis counts.
    #[arg(long)]
    min_rotation_deg: Option<f64>,
    /// Motion check: fail below this largest angle between axes (deg).
    #[arg(long)]
    fail_axis_angle_deg: Option<f64>,
    /// Motion check: warn below this largest angle between axes (deg).
    #[arg(long)]
    weak_axis_angle_deg: Option<f64>,
    /// Upgrade: a focal length guess, px (default: the larger image side).
    #[arg(long)]
    focal_guess: Option<f64>,
}

impl OptionFlags {
    /// Applies the config file, then the flags, on top of `base`.
    fn apply(&self, base: Config) -> anyhow::Result<Config> {
        let mut c = match &self.config {
            Some(p) => {
                let mut file = Config::from_toml_file(p)?;
                if file.inputs == Default::default() {
                    file.inputs = base.inputs.clone();
                }
                file
            }
            None => base,
        };
        macro_rules! set {
            ($flag:expr, $field:expr) => {
                if let Some(v) = $flag.clone() {
                    $field = v;
                }
            };
        }
        set!(self.pose_format, c.poses.format);
        set!(self.pose_direction, c.poses.direction);
        if self.length_unit.is_some() {
            c.poses.length_unit = self.length_unit;
        }
        if self.angle_unit.is_some() {
            c.poses.angle_unit = self.angle_unit;
        }
        set!(self.rotation_tolerance, c.poses.rotation_tolerance);
        set!(self.min_rotation_deg, c.motion.min_rotation_deg);
        set!(self.fail_axis_angle_deg, c.motion.fail_axis_angle_deg);
        set!(self.weak_axis_angle_deg, c.motion.weak_axis_angle_deg);
        set!(self.focal_guess, c.upgrade.focal_guess_px);
        c.validate()?;
        Ok(c)
    }
}

fn absolute(p: &Path) -> anyhow::Result<PathBuf> {
    std::fs::canonicalize(p)
        .or_else(|_| std::path::absolute(p))
        .with_context(|| format!("cannot resolve the path {}", p.display()))
}

fn default_work_dir(images: &Path) -> PathBuf {
    let name = images
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "images".into());
    images
        .parent()
        .unwrap_or_else(|| Path::new("."))
        .join(format!("{name}-armcal"))
}

fn load_work_config(work: &Path) -> anyhow::Result<Config> {
    let path = work.join(WORK_CONFIG);
    if !path.exists() {
        anyhow::bail!(
            "{} is not an armcal work directory (no {WORK_CONFIG}); start with `armcal run IMAGES POSES --work {}`",
            work.display(),
            work.display()
        );
    }
    Ok(Config::from_toml_file(&path)?)
}

fn save_work_config(work: &Path, config: &Config) -> anyhow::Result<()> {
    armcal::util::write_atomic(&work.join(WORK_CONFIG), config.to_toml().as_bytes())?;
    Ok(())
}

fn print_line(line: &str) {
    eprintln!("{line}");
}

fn real_main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Run(a) => {
            let mut config = a.options.apply(Config::default())?;
            config.inputs.images = absolute(&a.images)?;
            config.inputs.poses = absolute(&a.poses)?;
            if a.board.is_some() {
                config.classical.board = a.board.clone();
                config.classical.square_mm = a.square;
                config.validate()?;
            }
            let work = match a.work {
                Some(w) => w,
                None => default_work_dir(&config.inputs.images),
            };
            eprintln!(
                "armcal {}: work directory {}",
                armcal::runner::VERSION,
                work.display()
            );
            let ws = Workspace::new(&work);
            let lock = ws.lock()?;
            save_work_config(&work, &config)?;
            let request = RunRequest {
                target: None,
                from: a.from,
                until: a.until,
                force: a.force,
            };
            pipeline::run_locked(&ws, &lock, &config, &request, &mut print_line)?;
        }
        Command::Classical(a) => {
            // A work directory of a pipeline run keeps its options; new inputs replace them.
            let work = match &a.work {
                Some(w) => w.clone(),
                None => default_work_dir(&absolute(&a.images)?),
            };
            let base = load_work_config(&work).unwrap_or_default();
            let mut config = a.options.apply(base)?;
            config.inputs.images = absolute(&a.images)?;
            config.inputs.poses = absolute(&a.poses)?;
            config.classical.board = Some(a.board.clone());
            config.classical.square_mm = Some(a.square);
            config.validate()?;
            eprintln!(
                "armcal {}: work directory {}",
                armcal::runner::VERSION,
                work.display()
            );
            let ws = Workspace::new(&work);
            let lock = ws.lock()?;
            save_work_config(&work, &config)?;
            let request = RunRequest {
                target: Some("classical".into()),
                force: if a.force {
                    vec!["chessboard".into(), "classical".into()]
                } else {
                    Vec::new()
                },
                ..Default::default()
            };
            pipeline::run_locked(&ws, &lock, &config, &request, &mut print_line)?;
        }
        Command::Export(a) => {
            let ws = run_stage("export", a)?;
            eprintln!("[export] wrote {}", ws.stage_dir("export").display());
        }
        Command::Chessboard(a) => {
            run_stage("chessboard", a)?;
        }
        Command::Compare(a) => {
            let ws = run_stage("compare", a)?;
            let table = std::fs::read_to_string(
                ws.artifact_path("compare", pipeline::compare::COMPARE_MARKDOWN),
            )?;
            println!("{table}");
            eprintln!(
                "[compare] wrote {} and {}",
                ws.artifact_path("compare", pipeline::compare::COMPARE_FILE)
                    .display(),
                ws.artifact_path("compare", pipeline::compare::COMPARE_MARKDOWN)
                    .display()
            );
        }
        Command::Status(a) => {
            let config = load_work_config(&a.work)?;
            let ws = Workspace::new(&a.work);
            for (name, status) in ws.statuses(&pipeline::stages(), &config)? {
                // The optional stages are listed once they have run or are asked for.
                if !pipeline::in_whole_run(&name, &config) && ws.manifest(&name).is_none() {
                    continue;
                }
                println!("{name:<10} {}", status.label());
            }
        }
        Command::Init(a) => {
            run_stage("init", a)?;
        }
        Command::Projective(a) => {
            run_stage("projective", a)?;
        }
        Command::Upgrade(a) => {
            run_stage("upgrade", a)?;
        }
        Command::Calibrate(a) => {
            run_stage("calibrate", a)?;
        }
        Command::Poses(a) => {
            run_stage("poses", a)?;
        }
        Command::Motion(a) => {
            run_stage("motion", a)?;
        }
        Command::Features(a) => {
            let ws = run_stage("features", a.stage)?;
            if a.draw {
                let files = pipeline::draw::draw_features(&ws)?;
                eprintln!(
                    "[features] drew {} overlays into {}",
                    files.len(),
                    ws.stage_dir("features").join("draw").display()
                );
            }
        }
        Command::Match(a) => {
            let ws = run_stage("match", a.stage)?;
            if let Some(pair) = a.draw {
                let config = load_work_config(&ws.root)?;
                let ratio = armcal::matching::descriptors::RatioTest {
                    ratio: config.matching.ratio,
                    mutual: config.matching.mutual,
                };
                let file = pipeline::draw::draw_match(&ws, &pair[0], &pair[1], ratio)?;
                eprintln!("[match] drew {}", file.display());
            }
        }
        Command::Tracks(a) => {
            let ws = run_stage("tracks", a.stage)?;
            if a.draw {
                let files = pipeline::draw::draw_tracks(&ws)?;
                eprintln!(
                    "[tracks] drew {} overlays and the longest tracks' patches into {}",
                    files.len() - 1,
                    ws.stage_dir("tracks").join("draw").display()
                );
            }
        }
    }
    Ok(())
}

fn run_stage(stage: &str, a: StageArgs) -> anyhow::Result<Workspace> {
    let config = a.options.apply(load_work_config(&a.work)?)?;
    let ws = Workspace::new(&a.work);
    let lock = ws.lock()?;
    save_work_config(&a.work, &config)?;
    let request = RunRequest {
        target: Some(stage.to_string()),
        force: if a.force {
            vec![stage.to_string()]
        } else {
            Vec::new()
        },
        ..Default::default()
    };
    pipeline::run_locked(&ws, &lock, &config, &request, &mut print_line)?;
    Ok(ws)
}

fn main() -> ExitCode {
    match real_main() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            let code = e
                .downcast_ref::<armcal::Error>()
                .map(|e| e.exit_code())
                .unwrap_or(armcal::error::EXIT_INPUT);
            ExitCode::from(code as u8)
        }
    }
}

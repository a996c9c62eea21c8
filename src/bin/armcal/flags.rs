//! The command line as clap parses it, and the option flags applied over a base [`Config`].

use std::path::PathBuf;

use armcal::options::Config;
use armcal::poses::{AngleUnit, Direction, LengthUnit, PoseFormat};
use clap::{Args, Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "armcal",
    version,
    about = "Calibrate a camera on a robot arm from images and hand poses, without a calibration pattern"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Print only warnings and errors (no progress bars).
    #[arg(long, short, global = true)]
    pub quiet: bool,
    /// Detailed logs (-v: each stage's inputs and outputs, every solver iteration; -vv: more).
    #[arg(long, short, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    /// Logs as JSON lines on stderr, for machines (no progress bars).
    #[arg(long, global = true)]
    pub log_json: bool,
}

#[derive(Subcommand)]
pub enum Command {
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
    /// The HTML report of a work directory (also written at the end of `run`).
    Report(StageArgs),
    /// Stage `chessboard` alone: the board's corners in every image.
    Chessboard(StageArgs),
    /// The paper's Table 1 for a work directory: classical rows, armcal's, the ground truth
    /// where known, and the hold-out prediction error (compare.json, compare.md).
    Compare(StageArgs),
}

#[derive(Args)]
pub struct ClassicalArgs {
    /// Folder of images.
    pub images: PathBuf,
    /// Pose file (or folder of ViSP pose files), one hand pose per image.
    pub poses: PathBuf,
    /// Inner corners of the board, COLSxROWS (e.g. 8x6).
    #[arg(long)]
    pub board: String,
    /// Square size, mm.
    #[arg(long)]
    pub square: f64,
    /// Work directory [default: a folder beside the images, IMAGES-armcal].
    #[arg(long)]
    pub work: Option<PathBuf>,
    /// Rerun the classical stages even if up to date.
    #[arg(long)]
    pub force: bool,
    #[command(flatten)]
    pub options: OptionFlags,
}

#[derive(Args)]
pub struct RunArgs {
    /// Folder of images.
    pub images: PathBuf,
    /// Pose file (or folder of ViSP pose files), one hand pose per image.
    pub poses: PathBuf,
    /// Work directory [default: a folder beside the images, IMAGES-armcal].
    #[arg(long)]
    pub work: Option<PathBuf>,
    /// Rerun from this stage on.
    #[arg(long)]
    pub from: Option<String>,
    /// Stop after this stage.
    #[arg(long)]
    pub until: Option<String>,
    /// Rerun this stage even if up to date (repeatable).
    #[arg(long)]
    pub force: Vec<String>,
    /// Also run the classical chessboard baseline: inner corners COLSxROWS (e.g. 8x6).
    #[arg(long, requires = "square")]
    pub board: Option<String>,
    /// The chessboard's square size, mm.
    #[arg(long, requires = "board")]
    pub square: Option<f64>,
    /// Start from the default options instead of the ones the work directory keeps.
    #[arg(long)]
    pub defaults: bool,
    #[command(flatten)]
    pub options: OptionFlags,
}

#[derive(Args)]
pub struct WorkArgs {
    /// Work directory.
    #[arg(long)]
    pub work: PathBuf,
}

#[derive(Args)]
pub struct StageArgs {
    /// Work directory made by `armcal run` (it keeps the inputs and options in config.toml).
    #[arg(long)]
    pub work: PathBuf,
    /// Rerun this stage even if up to date.
    #[arg(long)]
    pub force: bool,
    #[command(flatten)]
    pub options: OptionFlags,
}

#[derive(Args)]
pub struct FeaturesArgs {
    #[command(flatten)]
    pub stage: StageArgs,
    /// Also write PNG overlays into WORK/<stage>/draw/.
    #[arg(long)]
    pub draw: bool,
}

#[derive(Args)]
pub struct MatchArgs {
    #[command(flatten)]
    pub stage: StageArgs,
    /// Also draw the matches of one pair (image names or indices) into WORK/match/draw/.
    #[arg(long, num_args = 2, value_names = ["A", "B"])]
    pub draw: Option<Vec<String>>,
}

/// Options that override the config file.
#[derive(Args, Default)]
pub struct OptionFlags {
    /// TOML file of options (see README.md); flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Pose file format.
    #[arg(long, value_enum)]
    pub pose_format: Option<PoseFormat>,
    /// Which way the pose file's transforms go.
    #[arg(long, value_enum)]
    pub pose_direction: Option<Direction>,
    /// Translation unit of the pose file [default: the format's].
    #[arg(long, value_enum)]
    pub length_unit: Option<LengthUnit>,
    /// Angle unit of the pose file [default: the format's].
    #[arg(long, value_enum)]
    pub angle_unit: Option<AngleUnit>,
    /// Largest accepted |R^T R - I| entry of a pose's rotation.
    #[arg(long)]
    pub rotation_tolerance: Option<f64>,
    /// Motion check: smallest rotation (deg) whose axis counts.
    #[arg(long)]
    pub min_rotation_deg: Option<f64>,
    /// Motion check: fail below this largest angle between axes (deg).
    #[arg(long)]
    pub fail_axis_angle_deg: Option<f64>,
    /// Motion check: warn below this largest angle between axes (deg).
    #[arg(long)]
    pub weak_axis_angle_deg: Option<f64>,
    /// Upgrade: a focal length guess, px (default: the larger image side).
    #[arg(long)]
    pub focal_guess: Option<f64>,
}

impl OptionFlags {
    /// Applies the config file, then the flags, on top of `base`.
    pub fn apply(&self, base: Config) -> anyhow::Result<Config> {
        // A config file changes the keys it sets, on top of `base` (the work directory's
        // options, or the defaults for a new run).
        let mut c = match &self.config {
            Some(p) => Config::merged_with_file(&base, p)?,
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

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

/// A command: `run`, `status`, or one stage of [`pipeline::stages`], each of which gets its
/// subcommand from that list (its name and [`armcal::runner::Stage::about`]), so a new stage
/// is a new command without an edit here. A stage command takes [`StageArgs`]; `classical`
/// takes its inputs and board instead ([`ClassicalArgs`]: it can start a work directory), and
/// the stages with drawings take `--draw` ([`STAGE_DRAWINGS`]).
pub enum Command {
    /// Run the whole pipeline on a folder of images and a pose file.
    Run(RunArgs),
    /// Print each stage of a work directory as done, stale (and why) or missing.
    Status(WorkArgs),
    /// The classical baseline on a visible chessboard, from the images and poses.
    Classical(ClassicalArgs),
    /// One stage (and what it needs) in a work directory.
    Stage(StageCommand),
}

/// A stage command as parsed: the stage's name, its flags, and what to draw.
pub struct StageCommand {
    pub name: String,
    pub args: StageArgs,
    pub draw: Draw,
}

/// What a stage command draws into WORK/STAGE/draw/ besides running the stage.
#[derive(Debug, Clone, PartialEq)]
pub enum Draw {
    Nothing,
    /// The stage's overlays (`--draw`).
    Overlays,
    /// One pair's matches (`--draw A B`: image names or indices).
    Pair(String, String),
}

/// The stages whose command draws, and how: `features` and `tracks` overlays on every image,
/// `match` one pair.
pub const STAGE_DRAWINGS: [(&str, DrawKind); 3] = [
    ("features", DrawKind::Overlays),
    ("match", DrawKind::Pair),
    ("tracks", DrawKind::Overlays),
];

/// The shape of a stage's `--draw` flag.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DrawKind {
    Overlays,
    Pair,
}

const RUN_ABOUT: &str =
    "Run the whole pipeline (as far as it is built) on a folder of images and a pose file";
const STATUS_ABOUT: &str =
    "Print each stage of a work directory as done, stale (and why) or missing";

fn draw_kind(stage: &str) -> Option<DrawKind> {
    STAGE_DRAWINGS
        .iter()
        .find(|(name, _)| *name == stage)
        .map(|(_, kind)| *kind)
}

/// The subcommand of one stage: its help from the stage, its flags from its shape.
fn stage_subcommand(name: &'static str, about: &'static str) -> clap::Command {
    let cmd = clap::Command::new(name);
    // After the flags: a flattened struct's doc would otherwise stand as the command's help.
    let about = |c: clap::Command| c.about(format!("Stage `{name}`: {about}")).long_about(None);
    if name == "classical" {
        return about(ClassicalArgs::augment_args(cmd));
    }
    let cmd = about(StageArgs::augment_args(cmd));
    match draw_kind(name) {
        Some(DrawKind::Overlays) => cmd.arg(
            clap::Arg::new("draw")
                .long("draw")
                .action(clap::ArgAction::SetTrue)
                .help(format!("Also write PNG overlays into WORK/{name}/draw/")),
        ),
        Some(DrawKind::Pair) => cmd.arg(
            clap::Arg::new("draw")
                .long("draw")
                .num_args(2)
                .value_names(["A", "B"])
                .help(format!(
                    "Also draw the matches of one pair (image names or indices) into WORK/{name}/draw/"
                )),
        ),
        None => cmd,
    }
}

impl clap::FromArgMatches for Command {
    fn from_arg_matches(m: &clap::ArgMatches) -> Result<Self, clap::Error> {
        let (name, sub) = m.subcommand().ok_or_else(|| {
            clap::Error::raw(
                clap::error::ErrorKind::MissingSubcommand,
                "a command is required (see --help)",
            )
        })?;
        Ok(match name {
            "run" => Command::Run(RunArgs::from_arg_matches(sub)?),
            "status" => Command::Status(WorkArgs::from_arg_matches(sub)?),
            "classical" => Command::Classical(ClassicalArgs::from_arg_matches(sub)?),
            _ if armcal::pipeline::stage_names().contains(&name) => {
                let draw = match draw_kind(name) {
                    Some(DrawKind::Overlays) if sub.get_flag("draw") => Draw::Overlays,
                    Some(DrawKind::Pair) => match sub.get_many::<String>("draw") {
                        Some(v) => {
                            let v: Vec<&String> = v.collect();
                            Draw::Pair(v[0].clone(), v[1].clone())
                        }
                        None => Draw::Nothing,
                    },
                    _ => Draw::Nothing,
                };
                Command::Stage(StageCommand {
                    name: name.to_string(),
                    args: StageArgs::from_arg_matches(sub)?,
                    draw,
                })
            }
            _ => {
                return Err(clap::Error::raw(
                    clap::error::ErrorKind::InvalidSubcommand,
                    format!("unknown command `{name}`"),
                ))
            }
        })
    }

    fn update_from_arg_matches(&mut self, m: &clap::ArgMatches) -> Result<(), clap::Error> {
        *self = Self::from_arg_matches(m)?;
        Ok(())
    }
}

impl Subcommand for Command {
    fn augment_subcommands(cmd: clap::Command) -> clap::Command {
        let mut cmd = cmd
            .subcommand(
                RunArgs::augment_args(clap::Command::new("run"))
                    .about(RUN_ABOUT)
                    .long_about(None),
            )
            .subcommand(
                WorkArgs::augment_args(clap::Command::new("status"))
                    .about(STATUS_ABOUT)
                    .long_about(None),
            );
        for stage in armcal::pipeline::stages() {
            cmd = cmd.subcommand(stage_subcommand(stage.name(), stage.about()));
        }
        cmd.subcommand_required(true)
    }

    fn augment_subcommands_for_update(cmd: clap::Command) -> clap::Command {
        Self::augment_subcommands(cmd)
    }

    fn has_subcommand(name: &str) -> bool {
        matches!(name, "run" | "status") || armcal::pipeline::stage_names().contains(&name)
    }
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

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
    /// Print only warnings and errors (no progress bars).
    #[arg(long, short, global = true)]
    quiet: bool,
    /// Detailed logs (-v: each stage's inputs and outputs, every solver iteration; -vv: more).
    #[arg(long, short, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    /// Logs as JSON lines on stderr, for machines (no progress bars).
    #[arg(long, global = true)]
    log_json: bool,
}

/// How the run is shown: progress bars (on a terminal only) and log lines that do not tear
/// them.
struct Ui {
    multi: indicatif::MultiProgress,
    bars: bool,
}

/// Writes log lines above the bars.
struct AboveBars(indicatif::MultiProgress);

impl std::io::Write for AboveBars {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.suspend(|| std::io::stderr().write_all(buf))?;
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

struct IndicatifBar(indicatif::ProgressBar);

impl armcal::util::progress::Bar for IndicatifBar {
    fn inc(&self, n: u64) {
        self.0.inc(n);
    }
    fn message(&self, text: String) {
        self.0.set_message(text);
    }
    fn finish(&self) {
        self.0.finish_and_clear();
    }
}

impl Drop for IndicatifBar {
    fn drop(&mut self) {
        self.0.finish_and_clear();
    }
}

impl armcal::util::progress::Progress for Ui {
    fn bar(&self, stage: &str, what: &str, total: u64) -> Box<dyn armcal::util::progress::Bar> {
        if !self.bars {
            return armcal::util::progress::Silent.bar(stage, what, total);
        }
        let pb = self.multi.add(indicatif::ProgressBar::new(total));
        let style = indicatif::ProgressStyle::with_template(
            "[{prefix}] {bar:30} {pos}/{len} {wide_msg} {per_sec} eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
        pb.set_style(style);
        pb.set_prefix(stage.to_string());
        pb.set_message(what.to_string());
        Box::new(IndicatifBar(pb))
    }
}

impl Ui {
    /// Sets up logging (tracing) and the bars from the global flags.
    fn new(cli: &Cli) -> Ui {
        use std::io::IsTerminal;
        let terminal = std::io::stderr().is_terminal();
        let bars = terminal && !cli.quiet && !cli.log_json;
        let multi = if bars {
            indicatif::MultiProgress::new()
        } else {
            indicatif::MultiProgress::with_draw_target(indicatif::ProgressDrawTarget::hidden())
        };
        let level = match (cli.quiet, cli.verbose) {
            (true, _) => tracing::Level::WARN,
            (false, 0) => tracing::Level::INFO,
            (false, 1) => tracing::Level::DEBUG,
            _ => tracing::Level::TRACE,
        };
        let writer = {
            let m = multi.clone();
            move || AboveBars(m.clone())
        };
        let builder = tracing_subscriber::fmt()
            .with_max_level(level)
            .with_writer(writer)
            .with_ansi(terminal);
        // Plain lines by default (what the stages say), timestamps and sources with -v.
        let _ = if cli.log_json {
            builder.json().try_init()
        } else if cli.verbose > 0 {
            builder.try_init()
        } else {
            builder
                .without_time()
                .with_level(false)
                .with_target(false)
                .try_init()
        };
        Ui { multi, bars }
    }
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
    /// The HTML report of a work directory (also written at the end of `run`).
    Report(StageArgs),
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
    /// Start from the default options instead of the ones the work directory keeps.
    #[arg(long)]
    defaults: bool,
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
    armcal::util::write_atomic(&work.join(WORK_CONFIG), config.to_toml()?.as_bytes())?;
    Ok(())
}

/// A line of results on stdout; a closed pipe (`| head`) is not an error.
fn stdout_line(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stdout(), "{line}");
}

/// A line from the pipeline: warnings at warn level, the rest at info.
fn print_line(line: &str) {
    if line.contains("] warning:") || line.starts_with("warning:") {
        tracing::warn!("{line}");
    } else {
        tracing::info!("{line}");
    }
}

fn real_main(cli: Cli, ui: &Ui) -> anyhow::Result<()> {
    match cli.command {
        Command::Run(a) => {
            let images = absolute(&a.images)?;
            let work = match &a.work {
                Some(w) => w.clone(),
                None => default_work_dir(&images),
            };
            // A work directory keeps its options: flags and a config file change only the
            // keys they set, unless --defaults starts afresh.
            let kept = if a.defaults || !work.join(WORK_CONFIG).exists() {
                None
            } else {
                Some(load_work_config(&work)?)
            };
            let mut config = a.options.apply(kept.clone().unwrap_or_default())?;
            config.inputs.images = images;
            config.inputs.poses = absolute(&a.poses)?;
            if a.board.is_some() {
                config.classical.board = a.board.clone();
                config.classical.square_mm = a.square;
                config.validate()?;
            }
            // The inputs must be readable before the work directory's options change.
            armcal::imageio::list_images(&config.inputs.images)?;
            if !config.inputs.poses.exists() {
                anyhow::bail!(
                    "cannot read the pose file {}: no such file or folder",
                    config.inputs.poses.display()
                );
            }
            tracing::info!(
                "armcal {}: work directory {}",
                armcal::runner::VERSION,
                work.display()
            );
            if let Some(old) = &kept {
                let (o, n) = (serde_json::to_value(old)?, serde_json::to_value(&config)?);
                for line in armcal::runner::option_changes(None, &o, &n) {
                    tracing::info!("{line} from the work directory's");
                }
            } else if a.defaults && work.join(WORK_CONFIG).exists() {
                tracing::info!("starting from the default options (--defaults)");
            }
            let ws = Workspace::new(&work);
            let lock = ws.lock()?;
            save_work_config(&work, &config)?;
            let request = RunRequest {
                target: None,
                from: a.from,
                until: a.until,
                force: a.force,
            };
            let whole = request.until.is_none();
            if let Err(e) = pipeline::run_with(&ws, &lock, &config, &request, &mut print_line, ui) {
                // A refused run still leaves its user a page: what the stages found.
                if whole {
                    leave_partial_report(&ws, &config, &e.to_string());
                }
                return Err(e.into());
            }
        }
        Command::Classical(a) => {
            // A work directory of a pipeline run keeps its options; new inputs replace them.
            let work = match &a.work {
                Some(w) => w.clone(),
                None => default_work_dir(&absolute(&a.images)?),
            };
            // A new work directory starts from the defaults; an existing one's options must read.
            let base = if work.join(WORK_CONFIG).exists() {
                load_work_config(&work)?
            } else {
                Config::default()
            };
            let mut config = a.options.apply(base)?;
            config.inputs.images = absolute(&a.images)?;
            config.inputs.poses = absolute(&a.poses)?;
            config.classical.board = Some(a.board.clone());
            config.classical.square_mm = Some(a.square);
            config.validate()?;
            tracing::info!(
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
            pipeline::run_with(&ws, &lock, &config, &request, &mut print_line, ui)?;
        }
        Command::Export(a) => {
            let ws = run_stage("export", a, ui)?;
            tracing::info!("[export] wrote {}", ws.stage_dir("export").display());
        }
        Command::Report(a) => {
            // After a refused run, the page of what it reached, instead of running the failed
            // stage again (unless options change or --force asks for it).
            let kept = load_work_config(&a.work)?;
            let config = a.options.apply(kept.clone())?;
            let ws = Workspace::new(&a.work);
            let same = serde_json::to_value(&kept)? == serde_json::to_value(&config)?;
            let failed = ws
                .statuses(&pipeline::stages(), &config)?
                .into_iter()
                .find_map(|(name, status)| match status {
                    armcal::runner::Status::Failed(e)
                        if name != "report" && pipeline::in_whole_run(&name, &config) =>
                    {
                        Some(format!("stage `{name}` failed: {e}"))
                    }
                    _ => None,
                });
            if let (Some(error), true, false) = (failed, same, a.force) {
                let _lock = ws.lock()?;
                let p = pipeline::report::write_partial(&ws, &config, &error)?;
                tracing::info!(
                    "[report] {error}\n[report] wrote a partial report (nothing rerun): {}; `armcal report --force` runs the failed stage again",
                    p.display()
                );
                return Ok(());
            }
            let work = a.work.clone();
            let ws = match run_stage("report", a, ui) {
                Ok(ws) => ws,
                Err(e) => {
                    let ws = Workspace::new(&work);
                    if let Ok(_lock) = ws.lock() {
                        leave_partial_report(&ws, &config, &e.to_string());
                    }
                    return Err(e);
                }
            };
            tracing::info!(
                "[report] wrote {}",
                ws.artifact_path("report", armcal::pipeline::report::REPORT_FILE)
                    .display()
            );
        }
        Command::Chessboard(a) => {
            run_stage("chessboard", a, ui)?;
        }
        Command::Compare(a) => {
            let ws = run_stage("compare", a, ui)?;
            let table = std::fs::read_to_string(
                ws.artifact_path("compare", pipeline::compare::COMPARE_MARKDOWN),
            )?;
            stdout_line(&table);
            tracing::info!(
                "[compare] wrote {} and {}",
                ws.artifact_path("compare", pipeline::compare::COMPARE_FILE)
                    .display(),
                ws.artifact_path("compare", pipeline::compare::COMPARE_MARKDOWN)
                    .display()
            );
            // The report shows the comparison: refresh it.
            let config = load_work_config(&ws.root)?;
            let lock = ws.lock()?;
            let request = RunRequest {
                target: Some("report".into()),
                ..Default::default()
            };
            pipeline::run_with(&ws, &lock, &config, &request, &mut print_line, ui)?;
        }
        Command::Status(a) => {
            let config = load_work_config(&a.work)?;
            let ws = Workspace::new(&a.work);
            for (name, status) in ws.statuses(&pipeline::stages(), &config)? {
                // The optional stages are listed once they have run or are asked for.
                if !pipeline::in_whole_run(&name, &config) && ws.manifest(&name).is_none() {
                    continue;
                }
                stdout_line(&format!("{name:<10} {}", status.label()));
            }
        }
        Command::Init(a) => {
            run_stage("init", a, ui)?;
        }
        Command::Projective(a) => {
            run_stage("projective", a, ui)?;
        }
        Command::Upgrade(a) => {
            run_stage("upgrade", a, ui)?;
        }
        Command::Calibrate(a) => {
            run_stage("calibrate", a, ui)?;
        }
        Command::Poses(a) => {
            run_stage("poses", a, ui)?;
        }
        Command::Motion(a) => {
            run_stage("motion", a, ui)?;
        }
        Command::Features(a) => {
            let ws = run_stage("features", a.stage, ui)?;
            if a.draw {
                let files = pipeline::draw::draw_features(&ws)?;
                tracing::info!(
                    "[features] drew {} overlays into {}",
                    files.len(),
                    ws.stage_dir("features").join("draw").display()
                );
            }
        }
        Command::Match(a) => {
            let ws = run_stage("match", a.stage, ui)?;
            if let Some(pair) = a.draw {
                let config = load_work_config(&ws.root)?;
                let ratio = armcal::matching::descriptors::RatioTest {
                    ratio: config.matching.ratio as f32,
                    mutual: config.matching.mutual,
                };
                let file = pipeline::draw::draw_match(&ws, &pair[0], &pair[1], ratio)?;
                tracing::info!("[match] drew {}", file.display());
            }
        }
        Command::Tracks(a) => {
            let ws = run_stage("tracks", a.stage, ui)?;
            if a.draw {
                let files = pipeline::draw::draw_tracks(&ws)?;
                tracing::info!(
                    "[tracks] drew {} overlays and the longest tracks' patches into {}",
                    files.len() - 1,
                    ws.stage_dir("tracks").join("draw").display()
                );
            }
        }
    }
    Ok(())
}

/// Writes the page of what a refused run reached (the caller holds the lock); a page that
/// cannot be written is a warning, as the refusal is the error to report.
fn leave_partial_report(ws: &Workspace, config: &armcal::options::Config, error: &str) {
    match pipeline::report::write_partial(ws, config, error) {
        Ok(p) => tracing::info!("[report] wrote a partial report: {}", p.display()),
        Err(w) => tracing::warn!("cannot write the partial report: {w}"),
    }
}

fn run_stage(stage: &str, a: StageArgs, ui: &Ui) -> anyhow::Result<Workspace> {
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
    pipeline::run_with(&ws, &lock, &config, &request, &mut print_line, ui)?;
    Ok(ws)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let ui = Ui::new(&cli);
    let json = cli.log_json;
    match real_main(cli, &ui) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let _ = ui.multi.clear();
            if json {
                tracing::error!("{e}");
            } else {
                eprintln!("error: {e}");
            }
            let code = e
                .downcast_ref::<armcal::Error>()
                .map(|e| e.exit_code())
                .unwrap_or(armcal::error::EXIT_INPUT);
            ExitCode::from(code as u8)
        }
    }
}

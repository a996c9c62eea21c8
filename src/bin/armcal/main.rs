//! The `armcal` command line: parsed arguments ([`flags`]) become a validated [`Config`] and a
//! [`RunRequest`]; the library runs them and [`ui`] shows the run.

mod flags;
mod ui;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use armcal::options::Config;
use armcal::pipeline::{self, RunRequest};
use armcal::runner::Workspace;
use clap::Parser;

use flags::{Cli, Command, Draw, StageArgs, StageCommand};
use ui::{print_line, stdout_line, Ui};

/// Name of the effective configuration a work directory keeps.
const WORK_CONFIG: &str = "config.toml";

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

/// The options a work directory keeps; `None` where it keeps none yet (a new one). Options
/// that do not read are an error, not the defaults.
fn kept_work_config(work: &Path) -> anyhow::Result<Option<Config>> {
    if work.join(WORK_CONFIG).exists() {
        Ok(Some(load_work_config(work)?))
    } else {
        Ok(None)
    }
}

fn save_work_config(work: &Path, config: &Config) -> anyhow::Result<()> {
    armcal::util::write_atomic(&work.join(WORK_CONFIG), config.to_toml()?.as_bytes())?;
    Ok(())
}

fn real_main(cli: Cli, ui: &Ui) -> anyhow::Result<()> {
    match cli.command {
        Command::Run(a) => run(a, ui),
        Command::Classical(a) => classical(a, ui),
        Command::Status(a) => status(a),
        Command::Stage(c) => stage_command(c, ui),
    }
}

/// A stage command: the stage (and what it needs), then what that stage's command does
/// besides (its drawings, the report's partial page, the comparison's table).
fn stage_command(c: StageCommand, ui: &Ui) -> anyhow::Result<()> {
    match c.name.as_str() {
        "report" => report(c.args, ui),
        "compare" => compare(c.args, ui),
        name => {
            let ws = run_stage(name, c.args, ui)?;
            match c.draw {
                Draw::Nothing if name == "export" => {
                    tracing::info!("[export] wrote {}", ws.stage_dir("export").display());
                }
                Draw::Nothing => {}
                Draw::Overlays => draw_overlays(&ws, name)?,
                Draw::Pair(a, b) => {
                    let config = load_work_config(&ws.root)?;
                    let ratio = armcal::matching::descriptors::RatioTest {
                        ratio: config.matching.ratio as f32,
                        mutual: config.matching.mutual,
                    };
                    let file = pipeline::draw::draw_match(&ws, &a, &b, ratio)?;
                    tracing::info!("[{name}] drew {}", file.display());
                }
            }
            Ok(())
        }
    }
}

/// `armcal run`: the whole pipeline, the work directory keeping its options.
fn run(a: flags::RunArgs, ui: &Ui) -> anyhow::Result<()> {
    let images = absolute(&a.images)?;
    let work = match &a.work {
        Some(w) => w.clone(),
        None => default_work_dir(&images),
    };
    // A work directory keeps its options: flags and a config file change only the
    // keys they set, unless --defaults starts afresh.
    let kept = if a.defaults {
        None
    } else {
        kept_work_config(&work)?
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
        for line in armcal::runner::option_changes::<Config>(None, &o, &n) {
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
        summary: true,
    };
    let whole = request.until.is_none();
    if let Err(e) = pipeline::run_with(&ws, &lock, &config, &request, &mut print_line, ui) {
        // A refused run still leaves its user a page: what the stages found.
        if whole {
            leave_partial_report(&ws, &config, &e.to_string());
        }
        return Err(e.into());
    }
    Ok(())
}

/// `armcal classical`: the chessboard baseline.
fn classical(a: flags::ClassicalArgs, ui: &Ui) -> anyhow::Result<()> {
    // A work directory of a pipeline run keeps its options; new inputs replace them.
    let work = match &a.work {
        Some(w) => w.clone(),
        None => default_work_dir(&absolute(&a.images)?),
    };
    // A new work directory starts from the defaults.
    let mut config = a
        .options
        .apply(kept_work_config(&work)?.unwrap_or_default())?;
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
    Ok(())
}

/// `armcal report`: the page, or after a refused run the page of what it reached.
fn report(a: StageArgs, ui: &Ui) -> anyhow::Result<()> {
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
    Ok(())
}

/// `armcal compare`: the comparison table, printed, and the report refreshed.
fn compare(a: StageArgs, ui: &Ui) -> anyhow::Result<()> {
    let ws = run_stage("compare", a, ui)?;
    let table =
        std::fs::read_to_string(ws.artifact_path("compare", pipeline::compare::COMPARE_MARKDOWN))?;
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
    Ok(())
}

/// `armcal status`: each stage of the whole run, and the optional ones that ran.
fn status(a: flags::WorkArgs) -> anyhow::Result<()> {
    let config = load_work_config(&a.work)?;
    let ws = Workspace::new(&a.work);
    for (name, status) in ws.statuses(&pipeline::stages(), &config)? {
        // The optional stages are listed once they have run or are asked for.
        if !pipeline::in_whole_run(&name, &config) && ws.manifest(&name).is_none() {
            continue;
        }
        stdout_line(&format!("{name:<10} {}", status.label()));
    }
    Ok(())
}

/// The overlays of `stage` (features: keypoints on every image; tracks: tracked points and
/// the longest tracks' patches).
fn draw_overlays(ws: &Workspace, stage: &str) -> anyhow::Result<()> {
    let dir = ws.stage_dir(stage).join(armcal::runner::DRAW_FOLDER);
    match stage {
        "features" => {
            let files = pipeline::draw::draw_features(ws)?;
            tracing::info!(
                "[features] drew {} overlays into {}",
                files.len(),
                dir.display()
            );
        }
        "tracks" => {
            let files = pipeline::draw::draw_tracks(ws)?;
            tracing::info!(
                "[tracks] drew {} overlays and the longest tracks' patches into {}",
                files.len().saturating_sub(1),
                dir.display()
            );
        }
        other => anyhow::bail!("stage `{other}` has no overlays to draw"),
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
    armcal::util::alloc::keep_large_buffers();
    let cli = Cli::parse();
    let ui = Ui::new(cli.quiet, cli.verbose, cli.log_json);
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

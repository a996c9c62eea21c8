//! The pipeline: its stages in order, each a function of typed inputs and options wrapped for
//! the [`runner`](crate::runner), and the driver behind `armcal run` and `armcal STAGE`.
//!
//! The stages and what each writes in its folder of the work directory (README, "Stages"):
//! - `poses`: the images paired with the robot's poses (`poses.json`, base_from_hand, mm).
//! - `motion`: the motion check of section 4.1 (`motion.json`, `motion.csv`).
//! - `features`: SIFT per image (`features.json`; keypoints and descriptors per image as `.npy`).
//! - `match`: verified pairs (`pairs.json`, `matches.npy`).
//! - `tracks`: tracks with refined positions (`tracks.npy`, `positions.npy`, `tracks.json`).
//! - `init`: the initial pair, F and the canonical cameras (`init.json`, `init_points.npy`).
//! - `projective`: every view's camera and the points in one projective frame, adjusted
//!   (`projective.json`, `cameras.npy`, `points.npy`, `residuals.npy`).
//! - `upgrade`: Y1 by eq. 6 and the first metric camera (`upgrade.json`, `points_base.npy`).
//! - `calibrate`: the metric bundle adjustment with sigmas and the self-check hold-out
//!   (`calibration.json`, `points.npy`).
//! - `export`: the result for other tools (COLMAP text model, PLY points, the hand-eye
//!   transform as a matrix and as ROS expects it).
//! - `report`: `report.html`.
//! - `chessboard`, `classical`, `compare`: the chessboard baselines and the comparison
//!   table, where a board is given.

pub mod calibrate;
pub mod chessboard;
pub mod classical;
pub mod compare;
pub mod draw;
pub mod export;
pub mod features;
pub mod init;
pub mod matching;
pub mod motion;
pub mod poses;
pub mod projective;
pub mod report;
pub mod tracks;
pub mod upgrade;

use crate::options::Config;
use crate::runner::{DynStage, RunnerError, Status, Workspace};
use crate::Error;

pub use calibrate::CalibrateStage;
pub use chessboard::ChessboardStage;
pub use classical::ClassicalStage;
pub use compare::CompareStage;
pub use export::ExportStage;
pub use features::FeaturesStage;
pub use init::InitStage;
pub use matching::MatchStage;
pub use motion::MotionStage;
pub use poses::{Frame, PosesArtifact, PosesStage};
pub use projective::ProjectiveStage;
pub use report::ReportStage;
pub use tracks::TracksStage;
pub use upgrade::UpgradeStage;

/// The code each file of the pipeline reaches, with its fingerprint (made by build.rs, which
/// says what a file reaches).
pub mod code {
    include!(concat!(env!("OUT_DIR"), "/stage_code.rs"));
}

/// The fingerprint of the code that the stage in `file` (its `file!()`) reaches: what its
/// manifest records as [`crate::runner::Stage::code`]. The whole build's where the table lacks the file.
pub fn code_of(file: &str) -> &'static str {
    let file = file.replace('\\', "/");
    code::STAGE_CODE
        .iter()
        .find(|(f, _, _)| *f == file)
        .map(|(_, c, _)| *c)
        .unwrap_or(crate::runner::CODE)
}

/// A stage of this pipeline: it reads [`Config`] and fails with the crate's [`Error`].
pub type PipelineStage = dyn DynStage<Config = Config, Error = Error>;

/// Every stage, in order: the pipeline, then the classical baseline and the comparison
/// (which `armcal run` includes only where asked, see [`in_whole_run`]).
pub fn stages() -> Vec<Box<PipelineStage>> {
    vec![
        Box::new(PosesStage),
        Box::new(MotionStage),
        Box::new(FeaturesStage),
        Box::new(MatchStage),
        Box::new(TracksStage),
        Box::new(InitStage),
        Box::new(ProjectiveStage),
        Box::new(UpgradeStage),
        Box::new(CalibrateStage),
        Box::new(ExportStage),
        Box::new(ChessboardStage),
        Box::new(ClassicalStage),
        Box::new(CompareStage),
        Box::new(ReportStage),
    ]
}

/// Whether `armcal run` (no target stage) runs this stage: the pattern-free pipeline always,
/// the chessboard baseline when a board is configured, the comparison only on request
/// (`armcal compare`: its hold-out fit costs as much as the calibration).
pub fn in_whole_run(stage: &str, config: &Config) -> bool {
    match stage {
        "chessboard" | "classical" => config.classical.board.is_some(),
        "compare" => false,
        _ => true,
    }
}

/// The names of the stages, in order.
pub fn stage_names() -> Vec<&'static str> {
    stages().iter().map(|s| s.name()).collect()
}

/// What to run.
#[derive(Debug, Clone, Default)]
pub struct RunRequest {
    /// Run only this stage and what it needs (`armcal STAGE`); `None`: the whole pipeline.
    pub target: Option<String>,
    /// Rerun from this stage on, even where up to date.
    pub from: Option<String>,
    /// Stop after this stage.
    pub until: Option<String>,
    /// Rerun these stages even where up to date.
    pub force: Vec<String>,
    /// End with the run's summary (the calibrate stage's verdict, calibration and self-check)
    /// where that stage was up to date and so printed nothing: `armcal run` asks for it, a
    /// stage's own command does not (the summary of a run is printed once, however many
    /// commands follow it).
    pub summary: bool,
}

/// The stage whose verify lines are the run's summary.
pub const SUMMARY_STAGE: &str = "calibrate";

fn index_of(names: &[&str], stage: &str) -> Result<usize, Error> {
    names
        .iter()
        .position(|n| *n == stage)
        .ok_or_else(|| RunnerError::UnknownStage(stage.to_string()).into())
}

/// Runs the requested stages in order, skipping those that are done, and verifying each;
/// holds the work directory's lock meanwhile.
pub fn run(
    ws: &Workspace,
    config: &Config,
    request: &RunRequest,
    log: &mut dyn FnMut(&str),
) -> Result<(), Error> {
    let lock = ws.lock()?;
    run_locked(ws, &lock, config, request, log)
}

/// [`run`] for a caller that already holds the lock (the CLI takes it before it writes the
/// work directory's config.toml).
pub fn run_locked(
    ws: &Workspace,
    lock: &crate::runner::WorkLock,
    config: &Config,
    request: &RunRequest,
    log: &mut dyn FnMut(&str),
) -> Result<(), Error> {
    run_with(
        ws,
        lock,
        config,
        request,
        log,
        &crate::util::progress::Silent,
    )
}

/// [`run_locked`], with the stages' progress shown through `progress`.
pub fn run_with(
    ws: &Workspace,
    _lock: &crate::runner::WorkLock,
    config: &Config,
    request: &RunRequest,
    log: &mut dyn FnMut(&str),
    progress: &dyn crate::util::progress::Progress,
) -> Result<(), Error> {
    config.validate()?;
    let stages = stages();
    let names = stage_names();
    let from = request
        .from
        .as_deref()
        .map(|s| index_of(&names, s))
        .transpose()?;
    let until = request
        .until
        .as_deref()
        .map(|s| index_of(&names, s))
        .transpose()?;
    for f in &request.force {
        index_of(&names, f)?;
    }
    let selected: Vec<bool> = match &request.target {
        Some(t) => {
            let ti = index_of(&names, t)?;
            let mut needed = vec![false; stages.len()];
            needed[ti] = true;
            for i in (0..=ti).rev() {
                if needed[i] {
                    for up in stages[i].upstream() {
                        needed[index_of(&names, up)?] = true;
                    }
                }
            }
            needed
        }
        None => (0..stages.len())
            .map(|i| until.is_none_or(|u| i <= u) && in_whole_run(names[i], config))
            .collect(),
    };
    // A stage's verify lines are printed when it runs, or when the command names it; a stage
    // up to date is verified all the same (its verdict can stop the run) but says nothing
    // more, so that chained commands print each stage's figures once.
    let mut summary_pending = false;
    for (i, stage) in stages.iter().enumerate() {
        if !selected[i] {
            continue;
        }
        let name = stage.name();
        let forced = request.force.iter().any(|f| f == name) || from.is_some_and(|f| i >= f);
        let status = ws.status(stage.as_ref(), config)?;
        let ran = !matches!((&status, forced), (Status::Done, false));
        match (&status, forced) {
            (Status::Done, false) => log(&format!("[{name}] up to date, skipped")),
            _ => {
                let why = match &status {
                    Status::Done => "forced".to_string(),
                    other => other.label(),
                };
                log(&format!("[{name}] running ({why})"));
                let m = ws.execute_with(stage.as_ref(), config, progress)?;
                log(&format!(
                    "[{name}] done in {:.2} s: {}",
                    m.wall_time_s, m.counts
                ));
                for n in &m.notes {
                    log(&format!("[{name}] {n}"));
                }
            }
        }
        let lines = stage.verify(ws)?;
        if ran || request.target.as_deref() == Some(name) {
            for line in lines {
                log(&format!("[{name}] {line}"));
            }
        } else if name == SUMMARY_STAGE {
            summary_pending = request.summary;
        }
    }
    if summary_pending {
        let calibrate = &stages[index_of(&names, SUMMARY_STAGE)?];
        for line in calibrate.verify(ws)? {
            log(&format!("[{SUMMARY_STAGE}] {line}"));
        }
    }
    Ok(())
}

#[cfg(test)]
mod code_tests {
    use super::*;

    fn sources(file: &str) -> &'static [&'static str] {
        code::STAGE_CODE
            .iter()
            .find(|(f, _, _)| *f == file)
            .map(|(_, _, s)| *s)
            .unwrap_or_else(|| panic!("{file} is not in the table"))
    }

    #[test]
    fn each_stage_records_the_code_it_reaches() {
        // Every stage finds its file in the table (else it would record the whole build's).
        for stage in stages() {
            assert_ne!(stage.code(), crate::runner::CODE, "{}", stage.name());
        }
        // SIFT does not rerun for a change of the metric fit or of the matcher ...
        let features = sources("src/pipeline/features.rs");
        assert!(features.contains(&"src/features/mod.rs"), "{features:?}");
        assert!(
            !features
                .iter()
                .any(|f| f.starts_with("src/calibrate/") || f.starts_with("src/matching/")),
            "{features:?}"
        );
        // ... while the calibrate stage reaches the fit and the upgrade it starts from, and
        // the report reaches its page.
        let calibrate = sources("src/pipeline/calibrate.rs");
        for f in [
            "src/calibrate/mod.rs",
            "src/calibrate/sequence.rs",
            "src/upgrade/mod.rs",
        ] {
            assert!(calibrate.contains(&f), "{f} missing from {calibrate:?}");
        }
        assert!(sources("src/pipeline/report/mod.rs").contains(&"src/pipeline/report/page.rs"));
        // The runner and the libraries' versions are in every stage's code; a text file a
        // module includes is in its users' (the renderer's scene, for the compare stage,
        // which reads the renderer's ground truth).
        for (f, _, s) in code::STAGE_CODE {
            assert!(
                s.contains(&"src/runner/mod.rs") && s.contains(&"Cargo.lock"),
                "{f}"
            );
        }
        assert!(sources("src/pipeline/compare.rs").contains(&"tools/scenes/lab.toml"));
    }
}

#[cfg(test)]
mod options_tests {
    use super::*;
    use crate::runner::{option_changes, option_keys};

    /// Every key a stage's manifest holds is a key of config.toml, named as config.toml names
    /// it (so that a changed-option message points at the key to edit).
    #[test]
    fn each_stage_hashes_config_keys_under_their_config_names() {
        let config = Config::default();
        let all: std::collections::BTreeSet<String> = option_keys::<Config>(
            None,
            &serde_json::to_value(&config).expect("the configuration serialises"),
        )
        .into_iter()
        .collect();
        for stage in stages() {
            let options = stage.options_json(&config).expect("options serialise");
            let keys = option_keys::<Config>(Some(stage.name()), &options);
            assert!(!keys.is_empty(), "{} reads no option", stage.name());
            for k in keys {
                assert!(
                    all.contains(&k),
                    "{}: {k} is not a config key",
                    stage.name()
                );
            }
        }
    }

    /// A stage reads only its declared options, so each option it reads is in its cache key:
    /// the init stage ranks pairs by the resection floor of the projective section, and the
    /// classical baseline fits the metric fit's distortion model.
    #[test]
    fn an_option_a_stage_reads_beyond_its_section_reruns_it() {
        let stage = |name: &str| {
            stages()
                .into_iter()
                .find(|s| s.name() == name)
                .unwrap_or_else(|| panic!("no stage {name}"))
        };
        let base = Config::default();
        let mut changed = base.clone();
        changed.projective.min_resection_inliers += 1;
        changed.calibrate.tangential = !base.calibrate.tangential;
        changed.calibrate.max_reprojection_px += 1.0;
        changed.poses.direction = crate::poses::Direction::HandFromBase;
        let change = |name: &str| {
            let s = stage(name);
            option_changes::<Config>(
                Some(name),
                &s.options_json(&base).expect("options serialise"),
                &s.options_json(&changed).expect("options serialise"),
            )
        };
        let floor = base.projective.min_resection_inliers;
        assert_eq!(
            change("init"),
            vec![format!(
                "option projective.min_resection_inliers changed ({floor} -> {})",
                floor + 1
            )]
        );
        assert_eq!(
            change("classical"),
            vec![format!(
                "option calibrate.tangential changed ({} -> {})",
                base.calibrate.tangential, !base.calibrate.tangential
            )]
        );
        let limit = base.calibrate.max_reprojection_px;
        assert_eq!(
            change("export"),
            vec![format!(
                "option calibrate.max_reprojection_px changed ({limit:?} -> {:?})",
                limit + 1.0
            )]
        );
        assert_eq!(
            change("upgrade"),
            vec!["option poses.direction changed (\"base_from_hand\" -> \"hand_from_base\")"]
        );
        // The features stage reads none of these.
        assert!(change("features").is_empty());
    }
}

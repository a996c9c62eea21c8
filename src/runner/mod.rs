//! The stage runner: the one place that does disk I/O, hashing and resume logic.
//!
//! Each stage owns a folder `WORK/<stage>/` holding its artifacts and `manifest.json`:
//! armcal's version, the stage's options, the content hashes of its inputs (external files
//! and the fingerprints of the upstream stages) and of its outputs, wall time and counts.
//! A stage is *done* when its manifest matches the options and inputs now in force and every
//! output still has its recorded hash; otherwise it is *stale* (with the reason) or *missing*.
//!
//! The fingerprint of a stage hashes its version, options, inputs and outputs; downstream
//! stages record it as an input, so a changed option or input reruns that stage and what
//! depends on it, and nothing upstream. Every artifact is written atomically
//! (`util::write_atomic`) and the manifest last, after the old one is removed: a process killed
//! at any moment leaves a stage either complete or without a manifest, and so rerun.

//!
//! Its parts: [`stage`] (the `Stage` trait and the context a stage runs in), [`artifact`]
//! (typed artifact handles), [`manifest`] (what a run records, and what changed since),
//! [`workspace`] (the work directory, its lock and its typed reads) and [`execute`] (status,
//! run, commit).

mod artifact;
mod execute;
mod manifest;
mod stage;
mod workspace;

pub use artifact::{JsonArtifact, NpyArtifact};
pub use manifest::{hash_inputs, option_changes, option_keys, Manifest, RunRecord};
pub use stage::{DynStage, Stage, StageContext, StageIo, Status};
pub use workspace::{WorkLock, Workspace};

use crate::util::FsError;
use std::path::PathBuf;

/// armcal's version, recorded in every manifest.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// A fingerprint of armcal's source code (build.rs), recorded in every manifest: artifacts
/// written by other code are stale even within one version.
pub const CODE: &str = env!("ARMCAL_CODE_HASH");

/// The manifest's file name inside a stage folder.
pub const MANIFEST: &str = "manifest.json";

/// Debugging hook for the resume tests: pause this many ms after each artifact write, so a
/// test can kill the process in the middle of a stage.
pub const PAUSE_ENV: &str = "ARMCAL_DEBUG_PAUSE_AFTER_WRITE_MS";

#[derive(Debug, thiserror::Error)]
pub enum RunnerError {
    #[error(transparent)]
    Fs(#[from] FsError),
    #[error("artifact {path} does not match its manifest (truncated or edited); rerun the stage `{stage}` (armcal {stage} --work ...)")]
    Corrupt { stage: String, path: PathBuf },
    #[error("artifact {path} cannot be parsed: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("stage `{stage}` needs stage `{upstream}`, which is not done")]
    UpstreamNotDone { stage: String, upstream: String },
    #[error("cannot hash input {path}: {source}")]
    Hash {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot store the options of stage `{stage}`: {message}")]
    Options { stage: String, message: String },
    #[error("unknown stage `{0}`")]
    UnknownStage(String),
    #[error("stage `{reader}` read {stage}/{file} without declaring stage `{stage}` upstream (an error of armcal's: its cache key would miss that input)")]
    UndeclaredRead {
        reader: String,
        stage: String,
        file: String,
    },
    #[error("the work directory {dir} is in use by another armcal process ({holder}); wait for it to finish, or give another --work")]
    Locked { dir: PathBuf, holder: String },
    #[error("the work directory {dir} is a file, not a folder; give --work a folder (it is created where missing)")]
    WorkIsFile { dir: PathBuf },
    #[error(
        "cannot create the work directory {dir}: {source}; give --work a folder you can write to"
    )]
    WorkCreate {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// The lock file that keeps two armcal processes from writing into one work directory.
pub const LOCK_FILE: &str = ".armcal.lock";

/// A stage's run record inside its folder: written when the stage starts ("running", with the
/// process id), rewritten when it fails ("failed", with the error), removed once its manifest is
/// written. `status` reads it to tell a running stage from an interrupted or a failed one.
pub const RUN_RECORD: &str = "run.json";

/// The sub-folder of a stage folder that holds what is drawn from the stage's artifacts on
/// request (not an artifact: the runner neither hashes nor removes it).
pub const DRAW_FOLDER: &str = "draw";

//! What a stage is to the runner: the [`Stage`] trait (a pure function from its options and
//! upstream artifacts to its own), its type-erased form [`DynStage`], its state ([`Status`]), and
//! the context it runs in ([`StageContext`], [`StageIo`]: atomic writes, recorded hashes, notes).

use crate::util::{hash_bytes, write_atomic};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Duration;

use super::artifact::NpyArtifact;
use super::workspace::Workspace;
use super::{RunnerError, CODE};

/// A stage of the pipeline: a pure function from its inputs and options to its artifacts,
/// plus what the runner needs to know to decide whether it must run. The runner knows neither
/// the configuration nor the stages' errors: each stage names them.
///
/// A stage declares its [`Options`](Stage::Options): the part of the configuration it reads,
/// selected by [`Stage::options`]. The runner hashes exactly that into the manifest and hands
/// only that to [`Stage::run`] (as [`StageContext::options`]), so a stage cannot depend on an
/// option its cache key does not hold.
pub trait Stage {
    /// The configuration the stage's options are selected from.
    type Config: Serialize + Default;
    /// What the stage reads of the configuration. Its JSON is the manifest's `options`; a key
    /// that starts with a section of the configuration (`projective.min_resection_inliers`) is
    /// named as it is in config.toml, any other as `<stage>.<key>`.
    type Options: Serialize;
    /// The stage's error; the runner's own convert into it.
    type Error: From<RunnerError> + std::fmt::Display;
    fn name(&self) -> &'static str;
    /// What the stage computes, in a line (the command line's help for it).
    fn about(&self) -> &'static str;
    /// Stages whose artifacts this one reads.
    fn upstream(&self) -> &'static [&'static str];
    /// A fingerprint of the code this stage runs: its manifest records it, and a change of it
    /// makes the stage's artifacts stale. By default the whole build's ([`CODE`]); a stage
    /// that knows which code it reaches gives that code's alone, so that changing one
    /// algorithm reruns only the stages that use it.
    fn code(&self) -> &'static str {
        CODE
    }
    /// Stages whose artifacts this one reads where they exist (their fingerprint, or their
    /// absence, is an input: one appearing or changing reruns this stage).
    fn optional_upstream(&self) -> &'static [&'static str] {
        &[]
    }
    /// The options this stage reads, taken from the configuration.
    fn options(&self, config: &Self::Config) -> Self::Options;
    /// Hashes of the external files this stage reads (not produced by a stage), found through
    /// its options.
    fn external_inputs(
        &self,
        _options: &Self::Options,
    ) -> Result<BTreeMap<String, String>, Self::Error> {
        Ok(BTreeMap::new())
    }
    /// Computes and writes the artifacts through `ctx`; returns the counts for the manifest.
    fn run(
        &self,
        ctx: &mut StageContext<'_, Self::Options>,
    ) -> Result<serde_json::Value, Self::Error>;
    /// Checks a done stage's verdict (e.g. the motion check's), whether it ran or was skipped;
    /// returns warnings to print, or the error that stops the pipeline.
    fn verify(&self, _ws: &Workspace) -> Result<Vec<String>, Self::Error> {
        Ok(Vec::new())
    }
}

/// A [`Stage`] with its options type erased: what the runner drives, and what a list of
/// stages of one pipeline holds (`Box<dyn DynStage<Config = C, Error = E>>`). Every stage is
/// one, through the blanket implementation.
pub trait DynStage {
    type Config: Serialize + Default;
    type Error: From<RunnerError> + std::fmt::Display;
    fn name(&self) -> &'static str;
    fn about(&self) -> &'static str;
    fn upstream(&self) -> &'static [&'static str];
    fn optional_upstream(&self) -> &'static [&'static str];
    fn code(&self) -> &'static str;
    /// The stage's options as its manifest stores them.
    fn options_json(&self, config: &Self::Config) -> Result<serde_json::Value, Self::Error>;
    fn external_inputs(
        &self,
        config: &Self::Config,
    ) -> Result<BTreeMap<String, String>, Self::Error>;
    /// Runs the stage on its options taken from `config`, writing through `io`; returns the
    /// options it ran with (as stored in the manifest) and its counts.
    fn run_on(
        &self,
        config: &Self::Config,
        ws: &Workspace,
        io: &StageIo<'_>,
    ) -> Result<(serde_json::Value, serde_json::Value), Self::Error>;
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Self::Error>;
}

pub(super) fn options_json<S: Stage + ?Sized>(
    stage: &S,
    options: &S::Options,
) -> Result<serde_json::Value, RunnerError> {
    serde_json::to_value(options).map_err(|e| RunnerError::Options {
        stage: Stage::name(stage).to_string(),
        message: e.to_string(),
    })
}

impl<S: Stage> DynStage for S {
    type Config = S::Config;
    type Error = S::Error;
    fn name(&self) -> &'static str {
        Stage::name(self)
    }
    fn about(&self) -> &'static str {
        Stage::about(self)
    }
    fn upstream(&self) -> &'static [&'static str] {
        Stage::upstream(self)
    }
    fn optional_upstream(&self) -> &'static [&'static str] {
        Stage::optional_upstream(self)
    }
    fn code(&self) -> &'static str {
        Stage::code(self)
    }
    fn options_json(&self, config: &S::Config) -> Result<serde_json::Value, S::Error> {
        Ok(options_json(self, &Stage::options(self, config))?)
    }
    fn external_inputs(&self, config: &S::Config) -> Result<BTreeMap<String, String>, S::Error> {
        Stage::external_inputs(self, &Stage::options(self, config))
    }
    fn run_on(
        &self,
        config: &S::Config,
        ws: &Workspace,
        io: &StageIo<'_>,
    ) -> Result<(serde_json::Value, serde_json::Value), S::Error> {
        let options = Stage::options(self, config);
        let json = options_json(self, &options)?;
        let mut ctx = StageContext {
            ws,
            options: &options,
            io,
        };
        let counts = Stage::run(self, &mut ctx)?;
        Ok((json, counts))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, S::Error> {
        Stage::verify(self, ws)
    }
}

/// The state of a stage against the options and inputs now in force.
#[derive(Debug, Clone, PartialEq)]
pub enum Status {
    Done,
    Stale(String),
    Missing(String),
    /// Its last run ended in this error.
    Failed(String),
    /// Its last run was stopped (killed, or the machine went down) before it finished.
    Interrupted(String),
    /// Another process (or this one) is running it now.
    Running(String),
}

impl Status {
    pub fn label(&self) -> String {
        match self {
            Status::Done => "done".into(),
            Status::Stale(r) => format!("stale: {r}"),
            Status::Missing(r) => format!("missing: {r}"),
            Status::Failed(e) => format!("failed: {e}"),
            Status::Interrupted(r) => format!("interrupted: {r}"),
            Status::Running(r) => format!("running now ({r})"),
        }
    }
}

/// What a running stage sees: its options, the upstream artifacts (through `ws`), and a
/// writer for its own (through the [`StageIo`] it dereferences to).
pub struct StageContext<'a, O> {
    pub ws: &'a Workspace,
    /// The options the stage declared ([`Stage::Options`]): all it reads of the configuration.
    pub options: &'a O,
    io: &'a StageIo<'a>,
}

impl<'a, O> std::ops::Deref for StageContext<'a, O> {
    type Target = StageIo<'a>;
    fn deref(&self) -> &StageIo<'a> {
        self.io
    }
}

/// A running stage's writer: its folder, the hashes of what it wrote, its notes.
/// Writing takes `&self`, so workers of a parallel stage write their artifacts as they finish
/// them (an interrupted run keeps what was done).
pub struct StageIo<'a> {
    pub(super) dir: PathBuf,
    pub(super) outputs: Mutex<BTreeMap<String, String>>,
    pub(super) notes: Mutex<Vec<String>>,
    pub(super) pause: Option<Duration>,
    pub(super) progress: &'a dyn crate::util::progress::Progress,
}

impl StageIo<'_> {
    fn record(&self, file: &str, hash: String) {
        let mut outputs = self.outputs.lock().unwrap_or_else(|e| e.into_inner());
        outputs.insert(file.to_string(), hash);
    }

    /// Writes an artifact atomically and records its hash.
    /// A progress bar for `total` units of `what` in this stage.
    pub fn bar(&self, stage: &str, what: &str, total: u64) -> Box<dyn crate::util::progress::Bar> {
        self.progress.bar(stage, what, total)
    }

    /// A note on how this run went (kept in the manifest's `notes` and printed), for what is
    /// not part of the result.
    pub fn note(&self, line: String) {
        if let Ok(mut n) = self.notes.lock() {
            n.push(line);
        }
    }

    /// Writes the .npy artifact `artifact` names: `data` row-major, `artifact.cols` a row.
    pub fn write_rows<T: crate::util::npy::NpyElement>(
        &self,
        artifact: &NpyArtifact<T>,
        data: &[T],
    ) -> Result<(), RunnerError> {
        debug_assert_eq!(data.len() % artifact.cols, 0);
        let rows = data.len() / artifact.cols;
        self.write(
            artifact.file,
            &crate::util::npy::to_npy(data, rows, artifact.cols),
        )
    }

    pub fn write(&self, file: &str, bytes: &[u8]) -> Result<(), RunnerError> {
        write_atomic(&self.dir.join(file), bytes)?;
        self.record(file, hash_bytes(bytes));
        if let Some(p) = self.pause {
            std::thread::sleep(p);
        }
        Ok(())
    }

    /// An artifact that an earlier, interrupted run of this stage left complete (writes are
    /// atomic): its bytes, recorded as an output of this run. The caller checks that it is
    /// what it would compute (its name carries the hash of the inputs it was made from).
    pub fn reuse(&self, file: &str) -> Option<Vec<u8>> {
        let bytes = std::fs::read(self.dir.join(file)).ok()?;
        self.record(file, hash_bytes(&bytes));
        Some(bytes)
    }

    /// Writes a JSON artifact (pretty-printed, so a person can read and diff it).
    pub fn write_json<T: Serialize>(&self, file: &str, value: &T) -> Result<(), RunnerError> {
        let bytes = serde_json::to_vec_pretty(value).map_err(|e| RunnerError::Parse {
            path: self.dir.join(file),
            message: e.to_string(),
        })?;
        self.write(file, &bytes)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

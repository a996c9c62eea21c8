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

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::util::time::unix_now;
use crate::util::{hash_bytes, hash_file, write_atomic, FsError};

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

/// What [`RUN_RECORD`] holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    /// "running" or "failed".
    pub state: String,
    pub pid: u32,
    /// Seconds since the Unix epoch when the stage started.
    pub started_unix_s: u64,
    #[serde(default)]
    pub error: Option<String>,
}

/// Held while a process works in a work directory (an advisory lock on [`LOCK_FILE`], which
/// the operating system releases when the process ends, even when it is killed).
#[derive(Debug)]
pub struct WorkLock {
    _file: std::fs::File,
}

/// What a stage recorded about its last successful run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub armcal_version: String,
    /// The fingerprint of the stage's code in the build that wrote it ([`Stage::code`]).
    #[serde(default)]
    pub code: String,
    pub stage: String,
    pub options: serde_json::Value,
    /// Input name (an external file, or `stage:<name>` for an upstream stage) -> hash.
    pub inputs: BTreeMap<String, String>,
    /// Artifact file name -> hash.
    pub outputs: BTreeMap<String, String>,
    pub fingerprint: String,
    /// How this run went, not what it computed (neither is in the fingerprint, and a resumed
    /// run differs from an uninterrupted one only here): the wall time, and notes such as
    /// files reused from an interrupted run.
    pub wall_time_s: f64,
    /// When the stage finished, seconds since the Unix epoch (0 in manifests of older builds).
    #[serde(default)]
    pub finished_unix_s: u64,
    #[serde(default)]
    pub notes: Vec<String>,
    pub counts: serde_json::Value,
}

fn fingerprint(
    stage: &str,
    code: &str,
    options: &serde_json::Value,
    inputs: &BTreeMap<String, String>,
    outputs: &BTreeMap<String, String>,
) -> String {
    let v = serde_json::json!({
        "version": VERSION, "code": code, "stage": stage, "options": options,
        "inputs": inputs, "outputs": outputs,
    });
    hash_bytes(v.to_string().as_bytes())
}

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

fn options_json<S: Stage + ?Sized>(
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

/// The work directory.
#[derive(Debug, Clone)]
pub struct Workspace {
    pub root: PathBuf,
    /// In the view a running stage reads through (`StageContext::ws`): its name and the stages
    /// it declares ([`Stage::upstream`] and [`Stage::optional_upstream`]), whose artifacts alone
    /// (and its own) it may read, so that a stage cannot depend on an artifact its cache key
    /// does not hold. `None`: every artifact reads.
    reading: Option<(String, Vec<String>)>,
}

impl Workspace {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Workspace {
            root: root.into(),
            reading: Default::default(),
        }
    }

    /// Takes the work directory's lock, or says who holds it.
    pub fn lock(&self) -> Result<WorkLock, RunnerError> {
        use std::io::{Read, Seek, Write};
        let path = self.root.join(LOCK_FILE);
        let werr = |source| {
            RunnerError::Fs(FsError::Write {
                path: path.clone(),
                source,
            })
        };
        if self.root.exists() && !self.root.is_dir() {
            return Err(RunnerError::WorkIsFile {
                dir: self.root.clone(),
            });
        }
        std::fs::create_dir_all(&self.root).map_err(|source| RunnerError::WorkCreate {
            dir: self.root.clone(),
            source,
        })?;
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(werr)?;
        match file.try_lock() {
            Ok(()) => {
                file.set_len(0).map_err(werr)?;
                file.seek(std::io::SeekFrom::Start(0)).map_err(werr)?;
                write!(file, "pid {}", std::process::id()).map_err(werr)?;
                Ok(WorkLock { _file: file })
            }
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                if holder.trim().is_empty() {
                    holder = "pid unknown".into();
                }
                Err(RunnerError::Locked {
                    dir: self.root.clone(),
                    holder: holder.trim().to_string(),
                })
            }
            Err(std::fs::TryLockError::Error(e)) => Err(werr(e)),
        }
    }

    /// The process id holding the work directory's lock now, if any (this process included).
    pub fn lock_holder(&self) -> Option<u32> {
        use std::io::Read;
        let mut file = std::fs::File::open(self.root.join(LOCK_FILE)).ok()?;
        match file.try_lock() {
            Ok(()) => {
                let _ = file.unlock();
                None
            }
            Err(_) => {
                let mut text = String::new();
                file.read_to_string(&mut text).ok()?;
                text.trim().strip_prefix("pid ")?.parse().ok()
            }
        }
    }

    /// The run record of a stage, if one is there.
    pub fn run_record(&self, stage: &str) -> Option<RunRecord> {
        let bytes = std::fs::read(self.artifact_path(stage, RUN_RECORD)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    fn write_run_record(&self, stage: &str, record: &RunRecord) -> Result<(), RunnerError> {
        let path = self.artifact_path(stage, RUN_RECORD);
        let bytes = serde_json::to_vec_pretty(record).map_err(|e| RunnerError::Parse {
            path: path.clone(),
            message: e.to_string(),
        })?;
        write_atomic(&path, &bytes).map_err(RunnerError::from)
    }

    /// Marks a stage as not done, with the reason as its failure (what `status` shows), and
    /// writes `file` into its folder: for a stage that could not run because an upstream one
    /// failed, and leaves a file in its place (the report's partial page).
    pub fn record_not_run(
        &self,
        stage: &str,
        reason: &str,
        file: &str,
        bytes: &[u8],
    ) -> Result<PathBuf, RunnerError> {
        let dir = self.stage_dir(stage);
        std::fs::create_dir_all(&dir).map_err(|source| FsError::Write {
            path: dir.clone(),
            source,
        })?;
        match std::fs::remove_file(dir.join(MANIFEST)) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(source) => {
                return Err(FsError::Write {
                    path: dir.join(MANIFEST),
                    source,
                }
                .into())
            }
        }
        let path = dir.join(file);
        write_atomic(&path, bytes)?;
        self.write_run_record(
            stage,
            &RunRecord {
                state: "failed".into(),
                pid: std::process::id(),
                started_unix_s: unix_now(),
                error: Some(reason.into()),
            },
        )?;
        Ok(path)
    }

    pub fn stage_dir(&self, stage: &str) -> PathBuf {
        self.root.join(stage)
    }

    pub fn artifact_path(&self, stage: &str, file: &str) -> PathBuf {
        self.stage_dir(stage).join(file)
    }

    pub fn manifest(&self, stage: &str) -> Option<Manifest> {
        let bytes = std::fs::read(self.artifact_path(stage, MANIFEST)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    /// Reads an artifact of a done stage, checking it against its manifest hash.
    pub fn read_artifact(&self, stage: &str, file: &str) -> Result<Vec<u8>, RunnerError> {
        if let Some((reader, declared)) = &self.reading {
            if stage != reader && !declared.iter().any(|d| d == stage) {
                return Err(RunnerError::UndeclaredRead {
                    reader: reader.clone(),
                    stage: stage.into(),
                    file: file.into(),
                });
            }
        }
        let path = self.artifact_path(stage, file);
        let manifest = self
            .manifest(stage)
            .ok_or_else(|| RunnerError::UpstreamNotDone {
                stage: "(reader)".into(),
                upstream: stage.into(),
            })?;
        let bytes = crate::util::fsio::read(&path)?;
        if manifest.outputs.get(file) != Some(&hash_bytes(&bytes)) {
            return Err(RunnerError::Corrupt {
                stage: stage.into(),
                path,
            });
        }
        Ok(bytes)
    }

    /// Reads and parses a JSON artifact of a done stage.
    /// Reads and parses the JSON artifact `artifact` names (see [`JsonArtifact`]).
    pub fn read<T: DeserializeOwned>(&self, artifact: &JsonArtifact<T>) -> Result<T, RunnerError> {
        self.read_json(artifact.stage, artifact.file)
    }

    pub fn read_json<T: DeserializeOwned>(
        &self,
        stage: &str,
        file: &str,
    ) -> Result<T, RunnerError> {
        let bytes = self.read_artifact(stage, file)?;
        serde_json::from_slice(&bytes).map_err(|e| RunnerError::Parse {
            path: self.artifact_path(stage, file),
            message: e.to_string(),
        })
    }

    /// Reads the .npy artifact `artifact` names (see [`NpyArtifact`]): (data, rows).
    pub fn read_rows<T: crate::util::npy::NpyElement>(
        &self,
        artifact: &NpyArtifact<T>,
    ) -> Result<(Vec<T>, usize), RunnerError> {
        self.read_npy(artifact.stage, artifact.file, artifact.cols)
    }

    /// Reads and parses a 2-D .npy artifact of a done stage with `cols` columns: (data, rows).
    /// A file of another shape is a parse error (readers index rows by the column count).
    fn read_npy<T: crate::util::npy::NpyElement>(
        &self,
        stage: &str,
        file: &str,
        cols: usize,
    ) -> Result<(Vec<T>, usize), RunnerError> {
        let bytes = self.read_artifact(stage, file)?;
        let parse = |message: String| RunnerError::Parse {
            path: self.artifact_path(stage, file),
            message,
        };
        let (data, rows, c) =
            crate::util::npy::from_npy::<T>(&bytes).map_err(|e| parse(e.to_string()))?;
        if c != cols && rows > 0 {
            return Err(parse(format!("want {cols} columns, got {c}")));
        }
        Ok((data, rows))
    }

    /// The inputs a stage would record now; `Err(reason)` when an upstream stage is not done.
    fn expected_inputs<S: DynStage + ?Sized>(
        &self,
        stage: &S,
        config: &S::Config,
    ) -> Result<Result<BTreeMap<String, String>, String>, S::Error> {
        let mut inputs = stage.external_inputs(config)?;
        for up in stage.upstream() {
            match self.manifest(up) {
                Some(m) => {
                    inputs.insert(format!("stage:{up}"), m.fingerprint);
                }
                None => return Ok(Err(format!("needs stage `{up}`, which is not done"))),
            }
        }
        for up in stage.optional_upstream() {
            let value = self
                .manifest(up)
                .map(|m| m.fingerprint)
                .unwrap_or_else(|| "absent".into());
            inputs.insert(format!("stage:{up}"), value);
        }
        Ok(Ok(inputs))
    }

    /// The state of one stage; upstream stages must have been evaluated first by the caller
    /// for the answer to mean "runnable as is" (see [`Self::statuses`]).
    pub fn status<S: DynStage + ?Sized>(
        &self,
        stage: &S,
        config: &S::Config,
    ) -> Result<Status, S::Error> {
        let dir = self.stage_dir(stage.name());
        let Some(m) = self.manifest(stage.name()) else {
            if let Some(r) = self.run_record(stage.name()) {
                let ago = unix_now().saturating_sub(r.started_unix_s);
                return Ok(match r.state.as_str() {
                    "failed" => Status::Failed(r.error.unwrap_or_else(|| "no error recorded".into())),
                    _ if self.lock_holder() == Some(r.pid) => {
                        Status::Running(format!("pid {}, started {ago} s ago", r.pid))
                    }
                    _ => Status::Interrupted(format!(
                        "the run of pid {} (started {ago} s ago) stopped before it finished; rerun to resume",
                        r.pid
                    )),
                });
            }
            let partial = std::fs::read_dir(&dir)
                .map(|mut d| d.next().is_some())
                .unwrap_or(false);
            return Ok(Status::Missing(if partial {
                "an earlier run stopped before it finished".into()
            } else {
                "never run".into()
            }));
        };
        if m.armcal_version != VERSION {
            return Ok(Status::Stale(format!(
                "armcal version changed ({} -> {VERSION})",
                m.armcal_version
            )));
        }
        let code = stage.code();
        if m.code != code {
            return Ok(Status::Stale(format!(
                "the stage's code changed (build {} -> {code})",
                if m.code.is_empty() {
                    "unknown"
                } else {
                    &m.code
                }
            )));
        }
        let options = stage.options_json(config)?;
        if m.options != options {
            return Ok(Status::Stale(describe_option_change::<S::Config>(
                stage.name(),
                &m.options,
                &options,
            )));
        }
        let inputs = match self.expected_inputs(stage, config)? {
            Ok(i) => i,
            Err(reason) => return Ok(Status::Stale(reason)),
        };
        if m.inputs != inputs {
            return Ok(Status::Stale(describe_input_change(&m.inputs, &inputs)));
        }
        for (file, hash) in &m.outputs {
            let path = dir.join(file);
            match hash_file(&path) {
                Err(_) => {
                    return Ok(Status::Stale(format!(
                        "artifact {} is missing",
                        path.display()
                    )))
                }
                Ok(h) if &h != hash => {
                    return Ok(Status::Stale(format!(
                        "artifact {} does not match its recorded hash (truncated or edited)",
                        path.display()
                    )))
                }
                Ok(_) => {}
            }
        }
        Ok(Status::Done)
    }

    /// The state of every stage, in order; a stage after a not-done upstream is stale.
    pub fn statuses<S: DynStage + ?Sized>(
        &self,
        stages: &[Box<S>],
        config: &S::Config,
    ) -> Result<Vec<(String, Status)>, S::Error> {
        let mut out: Vec<(String, Status)> = Vec::new();
        for s in stages {
            let blocked = s
                .upstream()
                .iter()
                .find(|up| out.iter().any(|(n, st)| n == *up && *st != Status::Done));
            let st = match blocked {
                Some(up) => match self.status(s.as_ref(), config)? {
                    Status::Done => Status::Stale(format!("upstream stage `{up}` is not done")),
                    other => other,
                },
                None => self.status(s.as_ref(), config)?,
            };
            out.push((s.name().to_string(), st));
        }
        Ok(out)
    }

    /// Runs one stage unconditionally: removes its manifest, runs it, writes the manifest.
    pub fn execute<S: DynStage + ?Sized>(
        &self,
        stage: &S,
        config: &S::Config,
    ) -> Result<Manifest, S::Error> {
        self.execute_with(stage, config, &crate::util::progress::Silent)
    }

    /// [`Self::execute`], with the stage's progress shown through `progress`.
    pub fn execute_with<S: DynStage + ?Sized>(
        &self,
        stage: &S,
        config: &S::Config,
        progress: &dyn crate::util::progress::Progress,
    ) -> Result<Manifest, S::Error> {
        let name = stage.name();
        let (inputs, dir, manifest_path) = self.prepare(stage, config)?;
        let pause = std::env::var(PAUSE_ENV)
            .ok()
            .and_then(|v| v.parse::<u64>().ok())
            .map(Duration::from_millis);
        let start = Instant::now();
        // The stage reads through a view of the work directory that holds it to what it
        // declares.
        let view = Workspace {
            root: self.root.clone(),
            reading: Some((
                name.to_string(),
                stage
                    .upstream()
                    .iter()
                    .chain(stage.optional_upstream())
                    .map(|s| s.to_string())
                    .collect(),
            )),
        };
        let io = StageIo {
            dir: dir.clone(),
            outputs: Mutex::new(BTreeMap::new()),
            notes: Mutex::new(Vec::new()),
            pause,
            progress,
        };
        tracing::debug!(stage = name, inputs = ?inputs, "running");
        let mut record = RunRecord {
            state: "running".into(),
            pid: std::process::id(),
            started_unix_s: unix_now(),
            error: None,
        };
        std::fs::create_dir_all(&dir).map_err(|source| {
            RunnerError::Fs(FsError::Write {
                path: dir.clone(),
                source,
            })
        })?;
        self.write_run_record(name, &record)?;
        let (options, counts) = match stage.run_on(config, &view, &io) {
            Ok(c) => c,
            Err(e) => {
                record.state = "failed".into();
                record.error = Some(e.to_string());
                // The stage's own error is the one to report; a record that cannot be written
                // leaves the "running" one, which status reads as interrupted.
                if let Err(w) = self.write_run_record(name, &record) {
                    tracing::warn!(stage = name, error = %w, "cannot record the failure");
                }
                return Err(e);
            }
        };
        let notes = io.notes.into_inner().unwrap_or_else(|e| e.into_inner());
        let outputs = io.outputs.into_inner().unwrap_or_else(|e| e.into_inner());
        remove_leftovers(&dir, &outputs);
        let manifest = Manifest {
            armcal_version: VERSION.into(),
            code: stage.code().into(),
            stage: name.into(),
            fingerprint: fingerprint(name, stage.code(), &options, &inputs, &outputs),
            options,
            inputs,
            outputs,
            wall_time_s: start.elapsed().as_secs_f64(),
            finished_unix_s: unix_now(),
            notes,
            counts,
        };
        self.commit(&dir, &manifest_path, &manifest)?;
        Ok(manifest)
    }
}

impl Workspace {
    /// A stage's inputs as now in force, its folder and its manifest's path, the old manifest
    /// removed (a stage being run is not done); an upstream stage not done is an error.
    fn prepare<S: DynStage + ?Sized>(
        &self,
        stage: &S,
        config: &S::Config,
    ) -> Result<(BTreeMap<String, String>, PathBuf, PathBuf), S::Error> {
        let name = stage.name();
        let inputs = match self.expected_inputs(stage, config)? {
            Ok(i) => i,
            Err(_) => {
                let upstream = stage
                    .upstream()
                    .iter()
                    .find(|u| self.manifest(u).is_none())
                    .map(|u| u.to_string())
                    // Every upstream has a manifest, yet the inputs could not be gathered.
                    .unwrap_or_else(|| stage.upstream().join(", "));
                return Err(RunnerError::UpstreamNotDone {
                    stage: name.into(),
                    upstream,
                }
                .into());
            }
        };
        let dir = self.stage_dir(name);
        let manifest_path = dir.join(MANIFEST);
        if manifest_path.exists() {
            std::fs::remove_file(&manifest_path).map_err(|source| {
                RunnerError::Fs(FsError::Write {
                    path: manifest_path.clone(),
                    source,
                })
            })?;
        }
        Ok((inputs, dir, manifest_path))
    }

    /// Writes a finished stage's manifest, its run record removed first.
    fn commit(
        &self,
        dir: &Path,
        manifest_path: &Path,
        manifest: &Manifest,
    ) -> Result<(), RunnerError> {
        let bytes = serde_json::to_vec_pretty(manifest).map_err(|e| RunnerError::Parse {
            path: manifest_path.to_path_buf(),
            message: e.to_string(),
        })?;
        // The run record goes before the manifest comes: a process killed in between leaves a
        // stage without either (rerun as stopped before it finished), never a done stage with a
        // stale record beside its artifacts.
        let record_path = dir.join(RUN_RECORD);
        match std::fs::remove_file(&record_path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(RunnerError::Fs(FsError::Write {
                    path: record_path,
                    source: e,
                }))
            }
            _ => {}
        }
        write_atomic(manifest_path, &bytes)?;
        tracing::debug!(stage = %manifest.stage, outputs = ?manifest.outputs, fingerprint = %manifest.fingerprint, "done");
        Ok(())
    }
}

/// Deletes files of a stage folder, at any depth, that the last run did not write: artifacts of
/// an older run with other options, and the temporary file of a write a kill interrupted. The
/// manifest, the run record and the [`DRAW_FOLDER`] stay; folders left empty go.
fn remove_leftovers(dir: &Path, outputs: &BTreeMap<String, String>) {
    fn walk(dir: &Path, prefix: &str, outputs: &BTreeMap<String, String>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let key = format!("{prefix}{name}");
            let path = e.path();
            if path.is_dir() {
                if prefix.is_empty() && name == DRAW_FOLDER {
                    continue;
                }
                walk(&path, &format!("{key}/"), outputs);
                // Fails, as it should, where the folder still holds an output.
                let _ = std::fs::remove_dir(&path);
            } else if !(prefix.is_empty() && (name == MANIFEST || name == RUN_RECORD))
                && !outputs.contains_key(&key)
            {
                let _ = std::fs::remove_file(&path);
            }
        }
    }
    walk(dir, "", outputs);
}

/// A stage's JSON artifact as a typed handle: the stage that writes it, its file, and the
/// type it parses to, so that a read names neither by a string of its own nor a type by hand
/// (the pipeline's table of them: `pipeline::artifacts`).
pub struct JsonArtifact<T> {
    pub stage: &'static str,
    pub file: &'static str,
    kind: std::marker::PhantomData<fn() -> T>,
}

impl<T> JsonArtifact<T> {
    pub const fn new(stage: &'static str, file: &'static str) -> Self {
        JsonArtifact {
            stage,
            file,
            kind: std::marker::PhantomData,
        }
    }
}

/// A stage's 2-D .npy artifact as a typed handle: the stage that writes it, its file, its
/// element type and its column count (a file of another shape is a parse error).
pub struct NpyArtifact<T> {
    pub stage: &'static str,
    pub file: &'static str,
    pub cols: usize,
    kind: std::marker::PhantomData<fn() -> T>,
}

impl<T> NpyArtifact<T> {
    pub const fn new(stage: &'static str, file: &'static str, cols: usize) -> Self {
        NpyArtifact {
            stage,
            file,
            cols,
            kind: std::marker::PhantomData,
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
    dir: PathBuf,
    outputs: Mutex<BTreeMap<String, String>>,
    notes: Mutex<Vec<String>>,
    pause: Option<Duration>,
    progress: &'a dyn crate::util::progress::Progress,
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

fn describe_option_change<C: Serialize + Default>(
    stage: &str,
    old: &serde_json::Value,
    new: &serde_json::Value,
) -> String {
    option_changes::<C>(Some(stage), old, new).join("; ")
}

/// Each option that differs between two option trees, as `option KEY changed (OLD -> NEW)`.
/// Keys are named as in config.toml: a stage's options that already start with a section of
/// the configuration (`poses.length_unit`) are not prefixed again with the stage's name; a
/// null is an option left at its default. The sections are those of the configuration `C`.
pub fn option_changes<C: Serialize + Default>(
    stage: Option<&str>,
    old: &serde_json::Value,
    new: &serde_json::Value,
) -> Vec<String> {
    let (mut a, mut b) = (BTreeMap::new(), BTreeMap::new());
    flatten("", old, &mut a);
    flatten("", new, &mut b);
    let sections = sections_of::<C>();
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    keys.into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| {
            let show = |m: &BTreeMap<String, String>| {
                m.get(k).cloned().unwrap_or_else(|| "(unset)".into())
            };
            format!(
                "option {} changed ({} -> {})",
                option_name(stage, &sections, k),
                show(&a),
                show(&b)
            )
        })
        .collect()
}

/// The keys of an option tree, named as in config.toml (as [`option_changes`] names them).
pub fn option_keys<C: Serialize + Default>(
    stage: Option<&str>,
    options: &serde_json::Value,
) -> Vec<String> {
    let mut leaves = BTreeMap::new();
    flatten("", options, &mut leaves);
    let sections = sections_of::<C>();
    leaves
        .keys()
        .map(|k| option_name(stage, &sections, k))
        .collect()
}

fn sections_of<C: Serialize + Default>() -> Vec<String> {
    match serde_json::to_value(C::default()) {
        Ok(serde_json::Value::Object(m)) => m.keys().cloned().collect(),
        _ => Vec::new(),
    }
}

/// A stage's option key as config.toml names it: keys that start with a section of the
/// configuration are named as they are, others are the stage's own section's.
fn option_name(stage: Option<&str>, sections: &[String], key: &str) -> String {
    let first = key.split('.').next().unwrap_or("");
    match stage {
        Some(s) if !sections.iter().any(|x| x == first) => format!("{s}.{key}"),
        _ => key.to_string(),
    }
}

fn flatten(prefix: &str, v: &serde_json::Value, out: &mut BTreeMap<String, String>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, v) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, v, out);
            }
        }
        serde_json::Value::Null => {
            out.insert(prefix.to_string(), "default".to_string());
        }
        other => {
            out.insert(prefix.to_string(), other.to_string());
        }
    }
}

fn describe_input_change(old: &BTreeMap<String, String>, new: &BTreeMap<String, String>) -> String {
    let mut changes = Vec::new();
    for (k, v) in new {
        match old.get(k) {
            None => changes.push(format!("input {k} is new")),
            Some(o) if o != v => changes.push(match k.strip_prefix("stage:") {
                Some(s) => format!("upstream stage `{s}` changed"),
                None => format!("input {k} changed"),
            }),
            _ => {}
        }
    }
    for k in old.keys().filter(|k| !new.contains_key(*k)) {
        changes.push(format!("input {k} is gone"));
    }
    let n = changes.len();
    let mut shown: Vec<String> = changes.into_iter().take(3).collect();
    if n > 3 {
        shown.push(format!("and {} more", n - 3));
    }
    shown.join("; ")
}

/// Hashes external input files under display names.
pub fn hash_inputs(
    files: impl IntoIterator<Item = (String, PathBuf)>,
) -> Result<BTreeMap<String, String>, RunnerError> {
    files
        .into_iter()
        .map(|(name, path)| {
            hash_file(&path)
                .map(|h| (name, h))
                .map_err(|source| RunnerError::Hash { path, source })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stage that writes `value.json` and, where `reads` is given, first reads that stage's
    /// `value.json`.
    struct Toy {
        name: &'static str,
        upstream: &'static [&'static str],
        reads: Option<&'static str>,
    }

    impl Stage for Toy {
        type Config = ();
        type Options = ();
        type Error = RunnerError;
        fn name(&self) -> &'static str {
            self.name
        }
        fn about(&self) -> &'static str {
            "a toy stage"
        }
        fn upstream(&self) -> &'static [&'static str] {
            self.upstream
        }
        fn options(&self, _config: &()) {}
        fn run(&self, ctx: &mut StageContext<'_, ()>) -> Result<serde_json::Value, RunnerError> {
            if let Some(up) = self.reads {
                let _: u32 = ctx.ws.read_json(up, "value.json")?;
            }
            ctx.write_json("value.json", &1u32)?;
            Ok(serde_json::json!({}))
        }
    }

    #[test]
    fn a_stage_reads_only_what_it_declares() {
        let dir = tempfile::tempdir().expect("a temporary folder");
        let ws = Workspace::new(dir.path());
        let first = Toy {
            name: "first",
            upstream: &[],
            reads: None,
        };
        ws.execute(&first, &()).expect("the first stage runs");
        let declared = Toy {
            name: "declared",
            upstream: &["first"],
            reads: Some("first"),
        };
        ws.execute(&declared, &())
            .expect("a declared read is allowed");
        let undeclared = Toy {
            name: "undeclared",
            upstream: &[],
            reads: Some("first"),
        };
        let e = ws
            .execute(&undeclared, &())
            .expect_err("an undeclared read fails");
        assert_eq!(
            e.to_string(),
            "stage `undeclared` read first/value.json without declaring stage `first` upstream (an error of armcal's: its cache key would miss that input)"
        );
        // Outside a stage's run (a report, a status), every artifact reads.
        let v: u32 = ws
            .read_json("first", "value.json")
            .expect("read outside a run");
        assert_eq!(v, 1);
    }

    #[test]
    fn leftovers_go_at_any_depth_and_drawings_stay() {
        let dir = tempfile::tempdir().expect("a temporary folder");
        let stage = dir.path();
        let files = [
            "out.json",
            "sub/kept.txt",
            "sub/.kept.txt.tmp77",
            "old/stale.txt",
            "stale.npy",
            MANIFEST,
            RUN_RECORD,
            "draw/image00.png.png",
        ];
        for f in files {
            let p = stage.join(f);
            std::fs::create_dir_all(p.parent().expect("a parent")).expect("create folder");
            std::fs::write(&p, b"x").expect("write");
        }
        let outputs: BTreeMap<String, String> = ["out.json", "sub/kept.txt"]
            .iter()
            .map(|k| (k.to_string(), String::new()))
            .collect();
        remove_leftovers(stage, &outputs);
        let left: Vec<&str> = files
            .iter()
            .copied()
            .filter(|f| stage.join(f).exists())
            .collect();
        assert_eq!(
            left,
            [
                "out.json",
                "sub/kept.txt",
                MANIFEST,
                RUN_RECORD,
                "draw/image00.png.png"
            ]
        );
        assert!(!stage.join("old").exists(), "an emptied folder goes");
    }
}

//! The work directory: its lock, the run records, the stages' folders and manifests, and the
//! typed reads of artifacts (each checked against its recorded hash, and, in a running stage's
//! view, refused where the stage does not declare the stage that wrote it).

use crate::util::time::unix_now;
use crate::util::{hash_bytes, write_atomic, FsError};
use serde::de::DeserializeOwned;
use std::path::PathBuf;

use super::artifact::{JsonArtifact, NpyArtifact};
use super::manifest::{Manifest, RunRecord};
use super::{RunnerError, LOCK_FILE, MANIFEST, RUN_RECORD};

/// Held while a process works in a work directory (an advisory lock on [`LOCK_FILE`], which
/// the operating system releases when the process ends, even when it is killed).
#[derive(Debug)]
pub struct WorkLock {
    _file: std::fs::File,
}

/// The work directory.
#[derive(Debug, Clone)]
pub struct Workspace {
    pub root: PathBuf,
    /// In the view a running stage reads through (`StageContext::ws`): its name and the stages
    /// it declares ([`Stage::upstream`] and [`Stage::optional_upstream`]), whose artifacts alone
    /// (and its own) it may read, so that a stage cannot depend on an artifact its cache key
    /// does not hold. `None`: every artifact reads.
    pub(super) reading: Option<(String, Vec<String>)>,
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

    pub(super) fn write_run_record(
        &self,
        stage: &str,
        record: &RunRecord,
    ) -> Result<(), RunnerError> {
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
}

//! Running a stage and resuming: its status against the options and inputs in force, the
//! preparation (inputs, old manifest removed), the run, and the commit (outputs hashed,
//! leftovers of an earlier run removed, the manifest written last).

use crate::util::time::unix_now;
use crate::util::{hash_file, write_atomic, FsError};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use super::manifest::{
    describe_input_change, describe_option_change, fingerprint, Manifest, RunRecord,
};
use super::stage::{DynStage, StageIo, Status};
use super::workspace::Workspace;
use super::{RunnerError, DRAW_FOLDER, MANIFEST, PAUSE_ENV, RUN_RECORD, VERSION};

impl Workspace {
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
pub(super) fn remove_leftovers(dir: &Path, outputs: &BTreeMap<String, String>) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runner::{Stage, StageContext};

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

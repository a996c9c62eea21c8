//! What a stage records of its last run: the manifest (version, code, options, inputs' and
//! outputs' hashes, the fingerprint), the run record of a stage running or failed, and the
//! descriptions of what changed since (options, inputs) that `status` prints.

use crate::util::{hash_bytes, hash_file};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

use super::{RunnerError, VERSION};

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

pub(super) fn fingerprint(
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

pub(super) fn describe_option_change<C: Serialize + Default>(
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

pub(super) fn sections_of<C: Serialize + Default>() -> Vec<String> {
    match serde_json::to_value(C::default()) {
        Ok(serde_json::Value::Object(m)) => m.keys().cloned().collect(),
        _ => Vec::new(),
    }
}

/// A stage's option key as config.toml names it: keys that start with a section of the
/// configuration are named as they are, others are the stage's own section's.
pub(super) fn option_name(stage: Option<&str>, sections: &[String], key: &str) -> String {
    let first = key.split('.').next().unwrap_or("");
    match stage {
        Some(s) if !sections.iter().any(|x| x == first) => format!("{s}.{key}"),
        _ => key.to_string(),
    }
}

pub(super) fn flatten(prefix: &str, v: &serde_json::Value, out: &mut BTreeMap<String, String>) {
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

pub(super) fn describe_input_change(
    old: &BTreeMap<String, String>,
    new: &BTreeMap<String, String>,
) -> String {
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

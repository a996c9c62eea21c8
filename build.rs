//! Records fingerprints of armcal's source code, which the stage manifests store: a changed
//! algorithm makes the artifacts it wrote stale even within one version number.
//!
//! - ARMCAL_CODE_HASH: every source file (and Cargo.lock, the libraries' versions).
//! - `stage_code.rs` in OUT_DIR: per stage file of src/pipeline, a fingerprint of the files its
//!   code can reach, so that a change to one algorithm reruns the stages that use it and no
//!   others. A file reaches what it names: `crate::M` (all of module M's files; for
//!   `crate::pipeline::S`, stage file S), `super::S` in src/pipeline (stage file S, or the
//!   pipeline's mod.rs for an item of its own), and `include_str!` files; then what those reach
//!   (the paths are read by tools/shared/crate_paths.rs, the layering test's scanner too).
//!   Two files are taken as they are, without following what they name: src/options.rs and
//!   src/error.rs (they name every module, for its options and its errors, but compute
//!   nothing a stage writes). A stage's artifact handles are declared in its own file, so a
//!   stage that reads them reaches the writer's file too (it reads the writer's types
//!   already). The runner, util, lib.rs, the pipeline's mod.rs and Cargo.lock are in every
//!   stage's set.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// FNV-1a over each file's path and bytes: stable across builds and toolchains.
fn fnv(paths: &BTreeSet<String>, text: &BTreeMap<String, Vec<u8>>) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for p in paths {
        let empty = Vec::new();
        let bytes = text.get(p).unwrap_or(&empty);
        for b in p.as_bytes().iter().chain(bytes) {
            h ^= *b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    format!("{h:016x}")
}

include!("tools/shared/crate_paths.rs");

struct Tree {
    text: BTreeMap<String, Vec<u8>>,
}

impl Tree {
    /// The files of top module `m`: src/m.rs, or every file under src/m/.
    fn module(&self, m: &str) -> Vec<String> {
        let file = format!("src/{m}.rs");
        if self.text.contains_key(&file) {
            return vec![file];
        }
        let dir = format!("src/{m}/");
        self.text
            .keys()
            .filter(|k| k.starts_with(&dir))
            .cloned()
            .collect()
    }

    /// Stage file (or folder) `s` of src/pipeline; the pipeline's mod.rs for one of its items.
    fn pipeline_unit(&self, s: &str) -> Vec<String> {
        let file = format!("src/pipeline/{s}.rs");
        if self.text.contains_key(&file) {
            return vec![file];
        }
        let dir = format!("src/pipeline/{s}/");
        let inside: Vec<String> = self
            .text
            .keys()
            .filter(|k| k.starts_with(&dir))
            .cloned()
            .collect();
        if inside.is_empty() {
            vec!["src/pipeline/mod.rs".into()]
        } else {
            inside
        }
    }

    /// What `file` names (see the module docs).
    fn reaches(&self, file: &str) -> Vec<String> {
        const LEAVES: [&str; 2] = ["src/options.rs", "src/error.rs"];
        if LEAVES.contains(&file) {
            return Vec::new();
        }
        let Some(bytes) = self.text.get(file) else {
            return Vec::new();
        };
        let text = String::from_utf8_lossy(bytes);
        let mut out = Vec::new();
        for (_, first, second) in paths_after(&text, "crate::") {
            match (first.as_str(), second) {
                ("pipeline", Some(s)) => out.extend(self.pipeline_unit(&s)),
                ("pipeline", None) => out.push("src/pipeline/mod.rs".into()),
                (m, _) => {
                    let files = self.module(m);
                    if files.is_empty() {
                        // An item of the crate root (crate::Error): lib.rs, in every set.
                        continue;
                    }
                    out.extend(files);
                }
            }
        }
        if let Some(in_pipeline) = file.strip_prefix("src/pipeline/") {
            // A stage kept in a folder: its mod.rs reaches the folder's files (its `mod`s).
            if in_pipeline.ends_with("/mod.rs") {
                let dir = &file[..file.len() - "mod.rs".len()];
                out.extend(self.text.keys().filter(|k| k.starts_with(dir)).cloned());
            }
            let nested = in_pipeline.contains('/') && !in_pipeline.ends_with("/mod.rs");
            for (_, first, _) in paths_after(&text, "super::") {
                if nested {
                    // super:: of a file in a stage's folder is that folder's module.
                    let dir = &file[..file.rfind('/').unwrap_or(0) + 1];
                    out.extend(self.text.keys().filter(|k| k.starts_with(dir)).cloned());
                } else {
                    out.extend(self.pipeline_unit(&first));
                }
            }
        }
        // Files a module includes as text.
        for (at, _) in text.match_indices("include_str!(\"") {
            let rest = &text[at + "include_str!(\"".len()..];
            if let Some(end) = rest.find('"') {
                let base = Path::new(file).parent().unwrap_or(Path::new(""));
                out.push(normalise(&base.join(&rest[..end])));
            }
        }
        out
    }

    fn closure(&self, start: &[String]) -> BTreeSet<String> {
        let mut seen: BTreeSet<String> = BTreeSet::new();
        let mut todo: Vec<String> = start.to_vec();
        while let Some(f) = todo.pop() {
            if seen.insert(f.clone()) {
                todo.extend(self.reaches(&f));
            }
        }
        seen
    }
}

/// `a/b/../c` as `a/c` (paths of include_str!).
fn normalise(p: &Path) -> String {
    let mut parts: Vec<String> = Vec::new();
    for c in p.components() {
        match c {
            std::path::Component::ParentDir => {
                parts.pop();
            }
            std::path::Component::CurDir => {}
            c => parts.push(c.as_os_str().to_string_lossy().into_owned()),
        }
    }
    parts.join("/")
}

fn main() {
    println!("cargo:rerun-if-changed=src");
    println!("cargo:rerun-if-changed=Cargo.lock");
    println!("cargo:rerun-if-changed=tools/shared/crate_paths.rs");
    let mut list = Vec::new();
    files(Path::new("src"), &mut list);
    let text: BTreeMap<String, Vec<u8>> = list
        .iter()
        .map(|p| {
            let key = p.to_string_lossy().replace('\\', "/");
            (key, std::fs::read(p).unwrap_or_default())
        })
        .collect();
    let mut tree = Tree { text };
    // Included files and the lock file take part as well.
    let included: Vec<String> = tree
        .text
        .keys()
        .flat_map(|f| tree.reaches(f))
        .filter(|f| !f.starts_with("src/"))
        .collect();
    for f in included.into_iter().chain(["Cargo.lock".to_string()]) {
        println!("cargo:rerun-if-changed={f}");
        let bytes = std::fs::read(&f).unwrap_or_default();
        tree.text.insert(f, bytes);
    }
    let all: BTreeSet<String> = tree.text.keys().cloned().collect();
    println!("cargo:rustc-env=ARMCAL_CODE_HASH={}", fnv(&all, &tree.text));

    let mut common: Vec<String> = vec![
        "src/lib.rs".into(),
        "src/pipeline/mod.rs".into(),
        "Cargo.lock".into(),
    ];
    common.extend(tree.module("runner"));
    common.extend(tree.module("util"));
    let mut table = String::from(
        "/// Per stage file of src/pipeline: the fingerprint of the code it reaches, and the files\n/// it reaches (build.rs).\npub const STAGE_CODE: &[(&str, &str, &[&str])] = &[\n",
    );
    for f in tree
        .text
        .keys()
        .filter(|k| k.starts_with("src/pipeline/") && k.as_str() != "src/pipeline/mod.rs")
    {
        let mut start = common.clone();
        start.push(f.clone());
        let reach = tree.closure(&start);
        table.push_str(&format!(
            "    ({f:?}, {:?}, &{:?}),\n",
            fnv(&reach, &tree.text),
            reach.iter().collect::<Vec<_>>()
        ));
    }
    table.push_str("];\n");
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap_or_else(|_| ".".into()));
    if let Err(e) = std::fs::write(out.join("stage_code.rs"), table) {
        println!("cargo:warning=cannot write stage_code.rs: {e}");
    }
}

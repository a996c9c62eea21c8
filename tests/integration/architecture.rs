//! The crate's layering (README, "Architecture"): a module names only modules of the layers
//! below its own, in code (comments may cite any).

use std::path::{Path, PathBuf};

/// The layers, lowest first; `runner` is generic and uses `util` alone.
const LAYERS: &[&[&str]] = &[
    &["util"],
    &["geometry", "optim", "draw", "report"],
    &["poses", "imageio", "features", "motion", "estimators"],
    &["matching", "tracks", "render"],
    &["projective"],
    &["upgrade"],
    &["classical"],
    &["calibrate"],
    &["compare"],
    &["options", "runner"],
    &["error"],
    &["pipeline"],
];

fn layer(module: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&module))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("a source folder") {
        let path = entry.expect("a folder entry").path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

include!("../../tools/shared/crate_paths.rs");

/// Every `crate::NAME` in the code of `text` (not in its comments), with its line; the crate
/// root's `Error` is the error module's.
fn named_modules(text: &str) -> Vec<(usize, String)> {
    paths_after(text, "crate::")
        .into_iter()
        .map(|(n, name, _)| {
            (
                n,
                if name == "Error" {
                    "error".into()
                } else {
                    name
                },
            )
        })
        .collect()
}

#[test]
fn every_module_names_only_lower_layers() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut breaches = Vec::new();
    let mut checked = 0;
    for f in &files {
        let rel = f.strip_prefix(&src).expect("under src");
        let first = rel.components().next().expect("a path");
        let module = first
            .as_os_str()
            .to_string_lossy()
            .trim_end_matches(".rs")
            .to_string();
        if module == "bin" || module == "lib" {
            continue;
        }
        let own = layer(&module)
            .unwrap_or_else(|| panic!("{module} is in no layer: add it to LAYERS and the README"));
        let text = std::fs::read_to_string(f).expect("a source file");
        for (line, name) in named_modules(&text) {
            checked += 1;
            match layer(&name) {
                Some(l) if name == module || l < own => {}
                _ => breaches.push(format!(
                    "{}:{line}: {module} names crate::{name}",
                    rel.display()
                )),
            }
        }
    }
    assert!(
        checked > 100,
        "only {checked} paths found: is the scan broken?"
    );
    assert!(
        breaches.is_empty(),
        "upward imports:\n{}",
        breaches.join("\n")
    );
}

#[test]
fn the_scan_sees_code_and_not_comments() {
    let text = "use crate::geometry::Rigid; // crate::pipeline in a comment\n/// [`crate::runner`]\nlet e: crate::Error;";
    assert_eq!(
        named_modules(text),
        [(1, "geometry".to_string()), (3, "error".to_string())]
    );
}

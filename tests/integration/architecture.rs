//! The crate's layering (docs/architecture.md): a module names only modules of the layers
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
    &["epipolar"],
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
        let own = layer(&module).unwrap_or_else(|| {
            panic!("{module} is in no layer: add it to LAYERS and docs/architecture.md")
        });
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

/// A file of `src/` holds at most this many lines before its tests: past it, it holds more
/// than one concern (docs/architecture.md, "Sizes").
const MAX_FILE_LINES: usize = 1000;
/// A function holds at most this many lines, from `fn` to its closing brace.
const MAX_FUNCTION_LINES: usize = 120;

/// `line` with its comment, string and character literals blanked, so that only the code's
/// own braces count; `in_block` carries a `/* */` comment across lines.
fn code_of_line(line: &str, in_block: &mut bool) -> String {
    let b = line.as_bytes();
    let mut out = String::new();
    let mut i = 0;
    while i < b.len() {
        if *in_block {
            if b[i..].starts_with(b"*/") {
                *in_block = false;
                i += 2;
            } else {
                i += 1;
            }
            continue;
        }
        match b[i] {
            b'/' if b[i..].starts_with(b"//") => break,
            b'/' if b[i..].starts_with(b"/*") => {
                *in_block = true;
                i += 2;
            }
            b'"' => {
                // A string (escapes skipped; a raw string's hashes end it the same way on one line).
                i += 1;
                while i < b.len() && b[i] != b'"' {
                    i += if b[i] == b'\\' { 2 } else { 1 };
                }
                i += 1;
                out.push_str("\"\"");
            }
            b'\'' if i + 2 < b.len() && (b[i + 2] == b'\'' || b[i + 1] == b'\\') => {
                // A character literal ('{', '\n'); a lifetime ('a) has no closing quote.
                let end = b[i + 2..]
                    .iter()
                    .position(|&c| c == b'\'')
                    .map_or(b.len(), |p| i + 3 + p);
                i = end;
                out.push_str("' '");
            }
            c => {
                out.push(c as char);
                i += 1;
            }
        }
    }
    out
}

/// Every function of `text` (name, first line, length in lines), from its `fn` line to the
/// brace that closes its body; declarations without a body are skipped.
fn functions(text: &str) -> Vec<(String, usize, usize)> {
    let mut in_block = false;
    let code: Vec<String> = text
        .lines()
        .map(|l| code_of_line(l, &mut in_block))
        .collect();
    let mut out = Vec::new();
    for (start, line) in code.iter().enumerate() {
        let Some(at) = line.find("fn ").filter(|&a| {
            a == 0
                || !line.as_bytes()[a - 1].is_ascii_alphanumeric() && line.as_bytes()[a - 1] != b'_'
        }) else {
            continue;
        };
        let name: String = line[at + 3..]
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect();
        if name.is_empty() {
            continue;
        }
        let mut depth = 0i64;
        // Parentheses and brackets of the signature: a `;` inside them (`[u8; 3]`) ends no
        // declaration.
        let mut nested = 0i64;
        let mut opened = false;
        'scan: for (k, l) in code.iter().enumerate().skip(start) {
            let from = if k == start { at } else { 0 };
            for c in l[from..].chars() {
                match c {
                    '{' => {
                        depth += 1;
                        opened = true;
                    }
                    '}' => depth -= 1,
                    '(' | '[' if !opened => nested += 1,
                    ')' | ']' if !opened => nested -= 1,
                    ';' if !opened && depth == 0 && nested == 0 => break 'scan,
                    _ => {}
                }
                if opened && depth == 0 {
                    out.push((name.clone(), start + 1, k - start + 1));
                    break 'scan;
                }
            }
        }
    }
    out
}

/// The Rust files under each of `dirs` (relative to the crate's root).
fn files_under(dirs: &[&str]) -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    for d in dirs {
        rust_files(&root.join(d), &mut files);
    }
    files
}

#[test]
fn no_source_file_is_over_its_size_before_its_tests() {
    let files = files_under(&["src"]);
    assert!(files.len() > 50, "only {} files found", files.len());
    let over: Vec<String> = files
        .iter()
        .filter_map(|f| {
            let text = std::fs::read_to_string(f).expect("a source file");
            let lines: Vec<&str> = text.lines().collect();
            let before = lines
                .windows(2)
                .position(|w| w[0] == "#[cfg(test)]" && w[1].starts_with("mod tests"))
                .unwrap_or(lines.len());
            (before > MAX_FILE_LINES).then(|| format!("{}: {before} lines", f.display()))
        })
        .collect();
    assert!(
        over.is_empty(),
        "files over {MAX_FILE_LINES} lines before their tests (split them by concern):\n{}",
        over.join("\n")
    );
}

#[test]
fn no_function_is_over_its_size() {
    let mut seen = 0;
    let mut over = Vec::new();
    for f in files_under(&["src", "tools", "tests"]) {
        let text = std::fs::read_to_string(&f).expect("a source file");
        for (name, line, len) in functions(&text) {
            seen += 1;
            if len > MAX_FUNCTION_LINES {
                over.push(format!("{}:{line}: fn {name}, {len} lines", f.display()));
            }
        }
    }
    assert!(
        seen > 1000,
        "only {seen} functions found: is the scan broken?"
    );
    assert!(
        over.is_empty(),
        "functions over {MAX_FUNCTION_LINES} lines (split them):\n{}",
        over.join("\n")
    );
}

#[test]
fn the_function_scan_counts_bodies_and_not_braces_in_text() {
    let text = "fn a() {\n    let s = \"}}\"; // }\n    let c = '{';\n}\ntrait T { fn b(&self); }\nfn c<'x>(v: &'x str) -> [u8; 3] {\n    /* { */ v\n}\n";
    assert_eq!(
        functions(text),
        [("a".to_string(), 1, 4), ("c".to_string(), 6, 3)]
    );
}

#[test]
fn the_readme_is_a_guide_with_its_two_commands_first() {
    let readme = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md"))
        .expect("README.md");
    let lines: Vec<&str> = readme.lines().collect();
    assert!(
        lines.len() <= 400,
        "README.md has {} lines: move measurements to docs/",
        lines.len()
    );
    let head = lines[..30.min(lines.len())].join("\n");
    for command in ["tools/demo.sh", "tools/test.sh"] {
        assert!(
            head.contains(command),
            "{command} is not in README.md's first 30 lines"
        );
    }
}

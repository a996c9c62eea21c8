//! Golden-file regression checks: a run's summary (every stage's manifest counts and the
//! final values) against `tests/golden/NAME.json`, field by field.
//!
//! Tolerances: strings, booleans and integers (counts, ids) exact; floats within a relative
//! 1e-6 (the pipeline is deterministic bit for bit on one build, so this only absorbs
//! compiler and libm differences), fields in pixels (their key contains `px`) also within
//! 1e-4 px absolute, and errors in percent (`pct`) within 1e-6 % absolute (they sit near zero,
//! where a relative tolerance means nothing). `UPDATE_GOLDEN=1` rewrites the file instead of comparing: do it
//! only after a change meant to move the results, and say in the commit why they moved.

use std::path::PathBuf;

use serde_json::Value;

const RELATIVE: f64 = 1e-6;
const ABSOLUTE: f64 = 1e-12;
const PX_ABSOLUTE: f64 = 1e-4;
const PCT_ABSOLUTE: f64 = 1e-6;

pub fn path(name: &str) -> PathBuf {
    super::root()
        .join("tests/golden")
        .join(format!("{name}.json"))
}

fn compare(path: &str, golden: &Value, actual: &Value, diffs: &mut Vec<String>) {
    match (golden, actual) {
        (Value::Object(g), Value::Object(a)) => {
            for (k, gv) in g {
                let p = format!("{path}.{k}");
                match a.get(k) {
                    Some(av) => compare(&p, gv, av, diffs),
                    None => diffs.push(format!("{p}: missing (golden {gv})")),
                }
            }
            for k in a.keys().filter(|k| !g.contains_key(*k)) {
                diffs.push(format!("{path}.{k}: new field (not in the golden file)"));
            }
        }
        (Value::Array(g), Value::Array(a)) => {
            if g.len() != a.len() {
                diffs.push(format!("{path}: length {} -> {}", g.len(), a.len()));
            }
            for (i, (gv, av)) in g.iter().zip(a).enumerate() {
                compare(&format!("{path}[{i}]"), gv, av, diffs);
            }
        }
        (Value::Number(g), Value::Number(a)) => {
            let exact = (g.is_i64() || g.is_u64()) && (a.is_i64() || a.is_u64());
            if exact {
                if g != a {
                    diffs.push(format!(
                        "{path}: {g} -> {a} (counts and ids must match exactly)"
                    ));
                }
                return;
            }
            let (gf, af) = (
                g.as_f64().unwrap_or(f64::NAN),
                a.as_f64().unwrap_or(f64::NAN),
            );
            let mut tol = (RELATIVE * gf.abs()).max(ABSOLUTE);
            let key = path.rsplit('.').next().unwrap_or("");
            if key.contains("px") {
                tol = tol.max(PX_ABSOLUTE);
            }
            if key.contains("pct") {
                tol = tol.max(PCT_ABSOLUTE);
            }
            if !((gf - af).abs() <= tol) {
                diffs.push(format!(
                    "{path}: {gf} -> {af} (moved by {:.3e}, tolerance {tol:.1e})",
                    af - gf
                ));
            }
        }
        (g, a) if g == a => {}
        (g, a) => diffs.push(format!("{path}: {g} -> {a}")),
    }
}

/// Compares `actual` with the golden file `name` (or rewrites it under UPDATE_GOLDEN=1);
/// panics listing every field that moved, and by how much.
pub fn check(name: &str, actual: &Value) {
    let p = path(name);
    if std::env::var_os("UPDATE_GOLDEN").is_some_and(|v| v == "1") {
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(&p, serde_json::to_string_pretty(actual).unwrap() + "\n").unwrap();
        eprintln!("UPDATE_GOLDEN=1: rewrote {}", p.display());
        return;
    }
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| {
        panic!(
            "cannot read the golden file {}: {e}; create it with UPDATE_GOLDEN=1",
            p.display()
        )
    });
    let golden: Value = serde_json::from_str(&text).unwrap();
    let mut diffs = Vec::new();
    compare(name, &golden, actual, &mut diffs);
    assert!(
        diffs.is_empty(),
        "{} fields differ from {} (rerun with UPDATE_GOLDEN=1 if the change is intended):\n{}",
        diffs.len(),
        p.display(),
        diffs.join("\n")
    );
}

/// The summary of a run: every listed stage's manifest counts, and the given artifacts'
/// selected fields (`(stage, file, [json pointers])`).
pub fn summary(
    ws: &armcal::runner::Workspace,
    stages: &[&str],
    fields: &[(&str, &str, &[&str])],
) -> Value {
    let mut out = serde_json::Map::new();
    for s in stages {
        let m = ws
            .manifest(s)
            .unwrap_or_else(|| panic!("stage {s} has no manifest"));
        out.insert(format!("{s}.counts"), m.counts);
    }
    for (stage, file, pointers) in fields {
        let v: Value = ws.read_json(stage, file).unwrap();
        for ptr in *pointers {
            let x = v
                .pointer(ptr)
                .unwrap_or_else(|| panic!("{stage}/{file} has no {ptr}"))
                .clone();
            out.insert(format!("{stage}/{file}{ptr}"), x);
        }
    }
    Value::Object(out)
}

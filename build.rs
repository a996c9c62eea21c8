//! Records a fingerprint of armcal's source code (ARMCAL_CODE_HASH), which every stage
//! manifest stores: a changed algorithm makes the artifacts it wrote stale even within one
//! version number.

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

fn main() {
    println!("cargo:rerun-if-changed=src");
    let mut list = Vec::new();
    files(Path::new("src"), &mut list);
    list.sort();
    // FNV-1a over each file's path and bytes: stable across builds and toolchains.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for p in &list {
        let bytes = std::fs::read(p).unwrap_or_default();
        for b in p.to_string_lossy().as_bytes().iter().chain(&bytes) {
            h ^= *b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    println!("cargo:rustc-env=ARMCAL_CODE_HASH={h:016x}");
}

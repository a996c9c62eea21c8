//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// ../shared/data/tabb1, or `None` (with a message saying the test is skipped) where absent.
pub fn tabb1(test: &str) -> Option<PathBuf> {
    let p = root().join("../shared/data/tabb1");
    if p.join("robot_cali.txt").is_file() {
        Some(p)
    } else {
        eprintln!("SKIPPED {test}: ../shared/data/tabb1 is absent (CI has it)");
        None
    }
}

/// The bundled sample's ground truth.
pub fn sample_truth() -> armcal::render::GroundTruth {
    let bytes =
        std::fs::read(root().join("poses/ground_truth.json")).expect("poses/ground_truth.json");
    serde_json::from_slice(&bytes).expect("ground truth parses")
}

//! Seeded, bounded fuzzing of the readers of untrusted bytes: the pose file reader (every
//! format) and the artifact readers (.npy, the features and tracks artifacts behind a valid
//! manifest, the JSON artifacts). Inputs are random mutations of valid files and random text;
//! every outcome must be a value or an error, never a panic. Fixed seeds: a failure reproduces.

use crate::common;

use std::path::Path;

use armcal::poses::{read_poses, PoseFormat, PoseOptions};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};

const CASES: u32 = 300;

fn runner(seed: u8) -> TestRunner {
    TestRunner::new_with_rng(
        Config {
            cases: CASES,
            failure_persistence: None,
            ..Config::default()
        },
        TestRng::from_seed(RngAlgorithm::ChaCha, &[seed; 32]),
    )
}

/// A byte string derived from `base` by a few random edits (replace, insert, delete, cut).
fn mutated(base: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let n = base.len().max(1);
    proptest::collection::vec((0usize..4, 0usize..n, any::<u8>()), 1..8).prop_map(move |edits| {
        let mut b = base.clone();
        for (kind, at, byte) in edits {
            let at = at.min(b.len());
            match kind {
                0 if at < b.len() => b[at] = byte,
                1 => b.insert(at, byte),
                2 if at < b.len() => {
                    b.remove(at);
                }
                _ => b.truncate(at),
            }
        }
        b
    })
}

/// Text made of what pose files are made of.
fn pose_like_text() -> impl Strategy<Value = String> {
    proptest::collection::vec(
        prop_oneof![
            Just(" ".to_string()),
            Just("\n".to_string()),
            Just(",".to_string()),
            Just("p[".to_string()),
            Just("]".to_string()),
            Just("nan".to_string()),
            Just("inf".to_string()),
            Just("-".to_string()),
            Just("1e308".to_string()),
            Just("x,y,z,qx,qy,qz,qw,image\n".to_string()),
            (-1000.0f64..1000.0).prop_map(|v| format!("{v}")),
            (0u32..20).prop_map(|v| v.to_string()),
        ],
        0..120,
    )
    .prop_map(|v| v.concat())
}

const FORMATS: [PoseFormat; 8] = [
    PoseFormat::Auto,
    PoseFormat::Matrix,
    PoseFormat::Tum,
    PoseFormat::TumWxyz,
    PoseFormat::Ur,
    PoseFormat::Kuka,
    PoseFormat::Abb,
    PoseFormat::Csv,
];

fn read_all_formats(dir: &Path, bytes: &[u8]) {
    for (k, format) in FORMATS.iter().enumerate() {
        let p = dir.join(if *format == PoseFormat::Csv {
            "p.csv"
        } else {
            "p.txt"
        });
        std::fs::write(&p, bytes).unwrap();
        let o = PoseOptions {
            format: *format,
            ..Default::default()
        };
        let _ = (k, read_poses(&p, &o));
    }
}

#[test]
fn pose_reader_never_panics() {
    let d = tempfile::tempdir().unwrap();
    let valid = std::fs::read(common::root().join("poses/poses.txt")).unwrap();
    runner(1)
        .run(&mutated(valid), |bytes| {
            read_all_formats(d.path(), &bytes);
            Ok(())
        })
        .unwrap();
    runner(2)
        .run(&pose_like_text(), |text| {
            read_all_formats(d.path(), text.as_bytes());
            Ok(())
        })
        .unwrap();
}

#[test]
fn npy_and_feature_readers_never_panic() {
    let kp = armcal::util::npy::to_npy::<f32>(&[1.0; 15], 3, 5);
    let desc = armcal::util::npy::to_npy::<u8>(&[7; 3 * 128], 3, 128);
    runner(3)
        .run(&(mutated(kp.clone()), mutated(desc.clone())), |(k, d)| {
            let _ = armcal::util::npy::from_npy::<f64>(&k);
            let _ = armcal::util::npy::from_npy::<u32>(&d);
            let _ = armcal::features::ImageFeatures::from_npy(&k, &d);
            let _ = armcal::features::ImageFeatures::from_npy(&kp, &d);
            Ok(())
        })
        .unwrap();
}

/// Writes `files` as the artifacts of `stage` with a manifest that vouches for them, as a
/// run of another (buggy) build could have left them.
fn vouched(ws: &armcal::runner::Workspace, stage: &str, files: &[(&str, &[u8])]) {
    let dir = ws.stage_dir(stage);
    std::fs::create_dir_all(&dir).unwrap();
    let mut outputs = std::collections::BTreeMap::new();
    for (name, bytes) in files {
        std::fs::write(dir.join(name), bytes).unwrap();
        outputs.insert(name.to_string(), armcal::util::hash_bytes(bytes));
    }
    let m = armcal::runner::Manifest {
        armcal_version: armcal::runner::VERSION.into(),
        code: armcal::runner::CODE.into(),
        stage: stage.into(),
        options: serde_json::Value::Null,
        inputs: Default::default(),
        outputs,
        fingerprint: String::new(),
        wall_time_s: 0.0,
        finished_unix_s: 0,
        notes: Vec::new(),
        counts: serde_json::Value::Null,
    };
    std::fs::write(dir.join("manifest.json"), serde_json::to_vec(&m).unwrap()).unwrap();
}

#[test]
fn artifact_readers_never_panic_on_vouched_garbage() {
    let d = tempfile::tempdir().unwrap();
    let ws = armcal::runner::Workspace::new(d.path());
    let tracks = armcal::util::npy::to_npy::<u32>(&[0, 0, 1, 0, 1, 2, 1, 2, 0], 3, 3);
    let positions = armcal::util::npy::to_npy::<f64>(&[1.0; 6], 3, 2);
    let poses_json = br#"{"images_dir":"/x","pose_source":"/y","format":"matrix","frames":[{"image":"a.png","base_from_hand":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}"#.to_vec();
    runner(4)
        .run(
            &(mutated(tracks), mutated(positions), mutated(poses_json)),
            |(t, p, j)| {
                vouched(&ws, "tracks", &[("tracks.npy", &t), ("positions.npy", &p)]);
                let _ = armcal::pipeline::tracks::load_tracks(&ws);
                vouched(&ws, "poses", &[("poses.json", &j)]);
                let _ = ws.read_json::<armcal::pipeline::PosesArtifact>("poses", "poses.json");
                Ok(())
            },
        )
        .unwrap();
}

/// Well-formed .npy arrays of random shape and content: the readers must check shapes and
/// ids, not only the bytes.
#[test]
fn track_reader_checks_shapes_and_ids() {
    let d = tempfile::tempdir().unwrap();
    let ws = armcal::runner::Workspace::new(d.path());
    let arrays = (0usize..6, 0usize..5, 0usize..6, 0usize..4).prop_flat_map(|(r1, c1, r2, c2)| {
        (
            proptest::collection::vec(prop_oneof![0u32..4, Just(u32::MAX)], r1 * c1)
                .prop_map(move |v| armcal::util::npy::to_npy::<u32>(&v, r1, c1)),
            proptest::collection::vec(-1e3f64..1e3, r2 * c2)
                .prop_map(move |v| armcal::util::npy::to_npy::<f64>(&v, r2, c2)),
        )
    });
    runner(5)
        .run(&arrays, |(t, p)| {
            vouched(&ws, "tracks", &[("tracks.npy", &t), ("positions.npy", &p)]);
            let _ = armcal::pipeline::tracks::load_tracks(&ws);
            Ok(())
        })
        .unwrap();
}

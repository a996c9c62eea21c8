//! ViSP pose files: one YAML file per pose, as `vpPoseVector::saveYAML` writes them (ViSP's
//! hand-eye tutorial names them pose_fPe_1.yaml ...): a 6x1 matrix tx ty tz tux tuy tuz, the
//! translation in metres and the rotation as theta-u (a rotation vector) in radians.
//!
//! ```yaml
//! rows: 6
//! cols: 1
//! data:
//!   - [0.1]
//!   ...
//! ```

use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use serde::Deserialize;

use super::{PoseError, PoseRecord, Units};
use crate::geometry::rigid::rigid;
use crate::geometry::rotation;
use crate::util::natural_cmp;

#[derive(Deserialize)]
struct PoseVector {
    rows: usize,
    cols: usize,
    data: Vec<Vec<f64>>,
}

/// Reads one .yaml file, or every .yaml/.yml file of a folder in natural order.
pub(crate) fn read(path: &Path, units: &Units) -> Result<Vec<PoseRecord>, PoseError> {
    let files: Vec<PathBuf> = if path.is_dir() {
        let entries = std::fs::read_dir(path).map_err(|source| PoseError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut files: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                matches!(
                    p.extension().and_then(|e| e.to_str()),
                    Some("yaml") | Some("yml")
                )
            })
            .collect();
        files.sort_by(|a, b| natural_cmp(&a.to_string_lossy(), &b.to_string_lossy()));
        if files.is_empty() {
            return Err(PoseError::NoPoseFiles {
                path: path.to_path_buf(),
                candidates: pose_file_candidates(path),
            });
        }
        files
    } else {
        vec![path.to_path_buf()]
    };
    files.iter().map(|f| read_one(f, units)).collect()
}

/// Files of a folder that could be a pose file (text, CSV, JSON), for the error that suggests
/// passing one of them.
fn pose_file_candidates(dir: &Path) -> String {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .filter(|e| e.path().is_file())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| {
                    let l = n.to_ascii_lowercase();
                    [".txt", ".csv", ".json", ".dat"]
                        .iter()
                        .any(|x| l.ends_with(x))
                })
                .collect()
        })
        .unwrap_or_default();
    names.sort_by(|a, b| natural_cmp(a, b));
    match names.as_slice() {
        [] => String::new(),
        [one] => format!(" (it holds {one}: pass {})", dir.join(one).display()),
        many => format!(
            " (it holds {}: pass the one with the poses)",
            many.iter().take(5).cloned().collect::<Vec<_>>().join(", ")
        ),
    }
}

fn read_one(path: &Path, units: &Units) -> Result<PoseRecord, PoseError> {
    let text = super::read_text(path)?;
    // YAML's own `%YAML:1.0` directive line (OpenCV FileStorage style) is not YAML 1.2: skip it.
    let body: String = text
        .lines()
        .filter(|l| !l.starts_with('%'))
        .collect::<Vec<_>>()
        .join("\n");
    let malformed = |line: usize, reason: String| PoseError::Malformed {
        path: path.to_path_buf(),
        line,
        reason,
    };
    let v: PoseVector = serde_yaml::from_str(&body).map_err(|e| {
        let line = e.location().map(|l| l.line()).unwrap_or(1);
        malformed(
            line,
            format!("not a ViSP pose vector (rows, cols, data): {e}"),
        )
    })?;
    let values: Vec<f64> = v.data.iter().flatten().copied().collect();
    if v.rows * v.cols != 6 || values.len() != 6 {
        return Err(malformed(
            1,
            format!(
                "a ViSP pose vector holds 6 numbers (tx ty tz tux tuy tuz), this one {}x{} with {}",
                v.rows,
                v.cols,
                values.len()
            ),
        ));
    }
    if values.iter().any(|x| !x.is_finite()) {
        return Err(PoseError::NonFinite {
            path: path.to_path_buf(),
            line: 0,
        });
    }
    let t = Vector3::new(values[0], values[1], values[2]) * units.to_mm;
    let r = rotation::rotation_vector(Vector3::new(values[3], values[4], values[5]) * units.to_rad);
    Ok(PoseRecord {
        image: None,
        source: path.to_path_buf(),
        line: 0,
        base_from_hand: rigid(r, t),
    })
}

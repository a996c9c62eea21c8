//! Whitespace-separated pose files: 4x4 matrices, and one pose a line (TUM, UR, KUKA, ABB).
//! Commas, semicolons and brackets separate numbers too, so UR's `p[x, y, z, rx, ry, rz]` reads
//! as it is. `#` starts a comment. A line may start with an image name (a token that is not a
//! number); then every pose line must.

use std::path::Path;

use nalgebra::{Matrix3, Vector3};

use super::{checked_rigid, PoseError, PoseFormat, PoseRecord, Units};
use crate::geometry::rigid::rigid;
use crate::geometry::rotation;

/// One non-empty line: its number, an optional leading name, and its numbers.
pub(crate) struct Line {
    pub number: usize,
    pub name: Option<String>,
    pub values: Vec<f64>,
}

fn is_separator(c: char) -> bool {
    c.is_whitespace() || matches!(c, ',' | ';' | '[' | ']' | '(' | ')')
}

/// Splits a file into lines of numbers; a non-numeric token is only allowed first (the name).
fn tokenize(path: &Path, text: &str) -> Result<Vec<Line>, PoseError> {
    let mut lines = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let number = i + 1;
        let content = raw.split('#').next().unwrap_or("");
        // UR's "p[" prefix: drop a leading "p" glued to a bracket.
        let content = content.trim_start().strip_prefix("p[").unwrap_or(content);
        let tokens: Vec<&str> = content
            .split(is_separator)
            .filter(|t| !t.is_empty())
            .collect();
        if tokens.is_empty() {
            continue;
        }
        let mut name = None;
        let mut values = Vec::with_capacity(tokens.len());
        for (k, tok) in tokens.iter().enumerate() {
            match tok.parse::<f64>() {
                Ok(v) => values.push(v),
                Err(_) if k == 0 => name = Some(tok.to_string()),
                Err(_) => {
                    return Err(PoseError::Malformed {
                        path: path.to_path_buf(),
                        line: number,
                        reason: format!("`{tok}` is not a number"),
                    })
                }
            }
        }
        lines.push(Line {
            number,
            name,
            values,
        });
    }
    Ok(lines)
}

/// Strips a leading count line (one integer alone), checking it against `count`.
fn strip_count(path: &Path, lines: &mut Vec<Line>, per_pose_lines: usize) -> Result<(), PoseError> {
    let is_count = lines
        .first()
        .map(|l| l.name.is_none() && l.values.len() == 1 && l.values[0].fract() == 0.0)
        .unwrap_or(false);
    if is_count {
        let first = lines.remove(0);
        let said = first.values[0] as usize;
        let held = lines.len() / per_pose_lines.max(1);
        if said != held || !lines.len().is_multiple_of(per_pose_lines.max(1)) {
            return Err(PoseError::Malformed {
                path: path.to_path_buf(),
                line: first.number,
                reason: format!("the count line says {said} poses but the file holds {held}"),
            });
        }
    }
    Ok(())
}

/// Guesses the format of a text file; only the unambiguous matrix layouts are guessed.
pub(crate) fn detect(path: &Path, text: &str) -> Result<PoseFormat, PoseError> {
    let lines = tokenize(path, text)?;
    let widths: Vec<usize> = lines
        .iter()
        .map(|l| l.values.len())
        .filter(|&w| w != 1)
        .collect();
    match widths.first() {
        None => Err(PoseError::Empty {
            path: path.to_path_buf(),
        }),
        Some(16) | Some(4) => Ok(PoseFormat::Matrix),
        Some(&w) => Err(PoseError::UnknownFormat {
            path: path.to_path_buf(),
            reason: format!(
                "{w} numbers a line fits more than one format (tum, tum-wxyz, abb take 7; ur, kuka take 6)"
            ),
        }),
    }
}

/// 4x4 matrices: 16 numbers a line (optionally after an image name), or four lines of four;
/// an optional first line holding the count.
pub(crate) fn read_matrices(
    path: &Path,
    text: &str,
    units: &Units,
) -> Result<Vec<PoseRecord>, PoseError> {
    let mut lines = tokenize(path, text)?;
    let per_pose = match lines
        .iter()
        .find(|l| l.values.len() != 1 || l.name.is_some())
    {
        Some(l) if l.values.len() == 4 && l.name.is_none() => 4,
        _ => 1,
    };
    strip_count(path, &mut lines, per_pose)?;
    let mut out = Vec::new();
    for chunk in lines.chunks(per_pose) {
        let first = &chunk[0];
        let mut m = Vec::with_capacity(16);
        for l in chunk {
            let want = 16 / per_pose;
            if l.values.len() != want || (per_pose == 4 && l.name.is_some()) {
                return Err(PoseError::Malformed {
                    path: path.to_path_buf(),
                    line: l.number,
                    reason: format!(
                        "a matrix row holds {} numbers here, expected {want} ({})",
                        l.values.len(),
                        if per_pose == 4 {
                            "four lines of four numbers a pose"
                        } else {
                            "16 numbers a line"
                        }
                    ),
                });
            }
            m.extend_from_slice(&l.values);
        }
        if chunk.len() != per_pose {
            return Err(PoseError::Malformed {
                path: path.to_path_buf(),
                line: chunk[chunk.len() - 1].number,
                reason: "the file ends in the middle of a matrix".into(),
            });
        }
        // A NaN or infinity is reported on its own line, not the pose's first.
        if let Some(l) = chunk
            .iter()
            .find(|l| l.values.iter().any(|v| !v.is_finite()))
        {
            return Err(PoseError::NonFinite {
                path: path.to_path_buf(),
                line: l.number,
            });
        }
        let bottom = [m[12], m[13], m[14], m[15]];
        if bottom.iter().all(|v| v.is_finite())
            && (bottom[0].abs() + bottom[1].abs() + bottom[2].abs() + (bottom[3] - 1.0).abs())
                > super::BOTTOM_ROW_TOLERANCE
        {
            return Err(PoseError::Malformed {
                path: path.to_path_buf(),
                line: chunk[chunk.len() - 1].number,
                reason: format!(
                    "the bottom row of a rigid transform must be 0 0 0 1, found {} {} {} {}",
                    bottom[0], bottom[1], bottom[2], bottom[3]
                ),
            });
        }
        let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
        let t = Vector3::new(m[3], m[7], m[11]) * units.to_mm;
        out.push(PoseRecord {
            image: first.name.clone(),
            source: path.to_path_buf(),
            line: first.number,
            base_from_hand: checked_rigid(r, t, path, first.number, units.tolerance)?,
        });
    }
    Ok(out)
}

/// One pose a line: TUM, TUM scalar-first, UR, KUKA, ABB.
pub(crate) fn read_lines(
    path: &Path,
    text: &str,
    format: PoseFormat,
    units: &Units,
) -> Result<Vec<PoseRecord>, PoseError> {
    let (width, layout) = match format {
        PoseFormat::Tum => (7, "tx ty tz qx qy qz qw"),
        PoseFormat::TumWxyz => (7, "tx ty tz qw qx qy qz"),
        PoseFormat::Abb => (7, "x y z q1 q2 q3 q4"),
        PoseFormat::Ur => (6, "x y z rx ry rz"),
        PoseFormat::Kuka => (6, "X Y Z A B C"),
        other => {
            return Err(PoseError::UnknownFormat {
                path: path.to_path_buf(),
                reason: format!("`{}` is not a one-pose-a-line format", other.name()),
            })
        }
    };
    let mut lines = tokenize(path, text)?;
    strip_count(path, &mut lines, 1)?;
    let mut out = Vec::with_capacity(lines.len());
    for l in &lines {
        if l.values.len() != width {
            return Err(PoseError::Malformed {
                path: path.to_path_buf(),
                line: l.number,
                reason: format!(
                    "{} numbers on this line; the format `{}` takes {width}: {layout}",
                    l.values.len(),
                    format.name()
                ),
            });
        }
        let v = &l.values;
        if v.iter().any(|x| !x.is_finite()) {
            return Err(PoseError::NonFinite {
                path: path.to_path_buf(),
                line: l.number,
            });
        }
        let t = Vector3::new(v[0], v[1], v[2]) * units.to_mm;
        let quat = |w: f64, x: f64, y: f64, z: f64| {
            rotation::quaternion(w, x, y, z, units.tolerance).map_err(|norm| {
                PoseError::QuaternionNorm {
                    path: path.to_path_buf(),
                    line: l.number,
                    norm,
                    tolerance: units.tolerance,
                }
            })
        };
        let r = match format {
            PoseFormat::Tum => quat(v[6], v[3], v[4], v[5])?,
            PoseFormat::TumWxyz | PoseFormat::Abb => quat(v[3], v[4], v[5], v[6])?,
            PoseFormat::Ur => {
                rotation::rotation_vector(Vector3::new(v[3], v[4], v[5]) * units.to_rad)
            }
            _ => rotation::kuka_abc(
                v[3] * units.to_rad,
                v[4] * units.to_rad,
                v[5] * units.to_rad,
            ),
        };
        out.push(PoseRecord {
            image: l.name.clone(),
            source: path.to_path_buf(),
            line: l.number,
            base_from_hand: rigid(r, t),
        });
    }
    Ok(out)
}

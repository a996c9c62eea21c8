//! CSV pose files with a header row naming the columns (case-insensitive; other columns, such
//! as timestamps, are ignored):
//! - image name (optional): `image`, `image_name`, `file`, `filename`;
//! - translation: `x y z` or `tx ty tz`;
//! - rotation, one of: `qx qy qz qw` (quaternion), `rx ry rz` (rotation vector),
//!   `a b c` (KUKA Z-Y-X Euler), `r11 .. r33` (matrix, row-major).

use std::path::Path;

use nalgebra::{Matrix3, Vector3};

use super::{checked_rigid, PoseError, PoseRecord, Units};
use crate::geometry::rigid::rigid;
use crate::geometry::rotation;

enum Rot {
    Quaternion([usize; 4]),
    Vector([usize; 3]),
    Kuka([usize; 3]),
    Matrix([usize; 9]),
}

/// What a header row says: the column names and where the pose's columns are.
struct Header {
    /// The column names, trimmed, unquoted and lower-cased.
    cols: Vec<String>,
    image_col: Option<usize>,
    t_cols: [usize; 3],
    rot: Rot,
}

pub(crate) fn read(path: &Path, text: &str, units: &Units) -> Result<Vec<PoseRecord>, PoseError> {
    let mut rows = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    let Some((header_line, header)) = rows.next() else {
        return Err(PoseError::Empty {
            path: path.to_path_buf(),
        });
    };
    let header = parse_header(path, header_line, header)?;
    let mut out = Vec::new();
    for (line, row) in rows {
        out.push(parse_row(path, &header, line, row, units)?);
    }
    Ok(out)
}

/// The header row's columns: the image name's, the translation's and the rotation's.
fn parse_header(path: &Path, header_line: usize, header: &str) -> Result<Header, PoseError> {
    let cols: Vec<String> = header
        .split(',')
        .map(|c| c.trim().trim_matches('"').to_ascii_lowercase())
        .collect();
    let find = |names: &[&str]| cols.iter().position(|c| names.contains(&c.as_str()));
    let header_err = |reason: String| PoseError::Malformed {
        path: path.to_path_buf(),
        line: header_line,
        reason,
    };
    let image_col = find(&["image", "image_name", "file", "filename"]);
    let t_cols = match (find(&["x", "tx"]), find(&["y", "ty"]), find(&["z", "tz"])) {
        (Some(x), Some(y), Some(z)) => [x, y, z],
        _ => {
            return Err(header_err(
                "the header names no translation columns (x y z or tx ty tz)".into(),
            ))
        }
    };
    let all = |names: &[&str]| -> Option<Vec<usize>> { names.iter().map(|n| find(&[n])).collect() };
    let rot = if let Some(q) = all(&["qx", "qy", "qz", "qw"]) {
        Rot::Quaternion([q[0], q[1], q[2], q[3]])
    } else if let Some(r) = all(&["rx", "ry", "rz"]) {
        Rot::Vector([r[0], r[1], r[2]])
    } else if let Some(r) = all(&["a", "b", "c"]) {
        Rot::Kuka([r[0], r[1], r[2]])
    } else if let Some(m) = all(&[
        "r11", "r12", "r13", "r21", "r22", "r23", "r31", "r32", "r33",
    ]) {
        let mut a = [0; 9];
        a.copy_from_slice(&m);
        Rot::Matrix(a)
    } else {
        return Err(header_err(
            "the header names no rotation columns (qx qy qz qw, rx ry rz, a b c, or r11..r33)"
                .into(),
        ));
    };
    Ok(Header {
        cols,
        image_col,
        t_cols,
        rot,
    })
}

/// One data row (at 1-based `line`) as a pose, in the columns the header named.
fn parse_row(
    path: &Path,
    header: &Header,
    line: usize,
    row: &str,
    units: &Units,
) -> Result<PoseRecord, PoseError> {
    let cols = &header.cols;
    let t_cols = &header.t_cols;
    let fields: Vec<&str> = row.split(',').map(|f| f.trim().trim_matches('"')).collect();
    if fields.len() != cols.len() {
        return Err(PoseError::Malformed {
            path: path.to_path_buf(),
            line,
            reason: format!("{} fields, the header names {}", fields.len(), cols.len()),
        });
    }
    let num = |k: usize| -> Result<f64, PoseError> {
        let v: f64 = fields[k].parse().map_err(|_| PoseError::Malformed {
            path: path.to_path_buf(),
            line,
            reason: format!("column `{}` holds `{}`, not a number", cols[k], fields[k]),
        })?;
        if !v.is_finite() {
            return Err(PoseError::NonFinite {
                path: path.to_path_buf(),
                line,
            });
        }
        Ok(v)
    };
    let t = Vector3::new(num(t_cols[0])?, num(t_cols[1])?, num(t_cols[2])?) * units.to_mm;
    let base_from_hand = match &header.rot {
        Rot::Quaternion(q) => {
            let r = rotation::quaternion(
                num(q[3])?,
                num(q[0])?,
                num(q[1])?,
                num(q[2])?,
                units.tolerance,
            )
            .map_err(|norm| PoseError::QuaternionNorm {
                path: path.to_path_buf(),
                line,
                norm,
                tolerance: units.tolerance,
            })?;
            rigid(r, t)
        }
        Rot::Vector(r) => rigid(
            rotation::rotation_vector(
                Vector3::new(num(r[0])?, num(r[1])?, num(r[2])?) * units.to_rad,
            ),
            t,
        ),
        Rot::Kuka(r) => rigid(
            rotation::kuka_abc(
                num(r[0])? * units.to_rad,
                num(r[1])? * units.to_rad,
                num(r[2])? * units.to_rad,
            ),
            t,
        ),
        Rot::Matrix(m) => {
            let mut v = [0.0; 9];
            for (k, &c) in m.iter().enumerate() {
                v[k] = num(c)?;
            }
            checked_rigid(Matrix3::from_row_slice(&v), t, path, line, units.tolerance)?
        }
    };
    Ok(PoseRecord {
        image: header.image_col.map(|c| fields[c].to_string()),
        source: path.to_path_buf(),
        line,
        base_from_hand,
    })
}

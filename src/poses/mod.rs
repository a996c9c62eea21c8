//! Robot hand poses: the formats robots and their tools write, read into one type.
//!
//! Whatever the file holds, armcal works with `base_from_hand` (hand coordinates to robot-base
//! coordinates, translation in mm) per image. Options say the format, the direction the file's
//! transforms go (tabb1 stores hand_from_base) and the units. Every pose is validated: finite
//! numbers, an orthonormal rotation block within [`PoseOptions::rotation_tolerance`], det +1,
//! unit quaternions; a rotation within tolerance is projected exactly onto SO(3) (SVD).
//! poses/README.md documents each format with an example.

mod csv;
mod text;
mod visp;

use std::collections::HashMap;
use std::path::{Component, Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::rigid::{rigid, Rigid};
use crate::geometry::rotation::{nearest_rotation, orthonormality_error};

/// Largest |R^T R - I| entry (and |norm - 1| of a quaternion) accepted by default: robot
/// controllers print 4 to 6 decimals, which gives errors of 1e-4 at worst.
pub const DEFAULT_ROTATION_TOLERANCE: f64 = 1e-3;
/// Tolerance on the bottom row (0 0 0 1) of a 4x4 matrix.
const BOTTOM_ROW_TOLERANCE: f64 = 1e-6;

/// The pose file formats armcal reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PoseFormat {
    /// Guess from the file: a folder of .yaml files is ViSP, .csv is CSV, 16 numbers a line or
    /// 4 lines of 4 is a matrix file. The 6- and 7-number formats must be named.
    Auto,
    /// 4x4 homogeneous matrices: 16 numbers a line, or four lines of four; optional count line.
    Matrix,
    /// `tx ty tz qx qy qz qw` (TUM, ROS order: scalar last). Default units: m.
    Tum,
    /// `tx ty tz qw qx qy qz` (scalar first). Default units: m.
    TumWxyz,
    /// Universal Robots `x y z rx ry rz`: rotation vector. Default units: m, rad.
    Ur,
    /// KUKA `X Y Z A B C`: Z-Y-X Euler angles, R = Rz(A) Ry(B) Rx(C). Default units: mm, deg.
    Kuka,
    /// ABB `x y z q1 q2 q3 q4`, q1 the scalar part. Default units: mm.
    Abb,
    /// ViSP vpPoseVector YAML, one file per pose (tx ty tz tux tuy tuz). Default units: m, rad.
    Visp,
    /// CSV with a header naming its columns (see poses/README.md).
    Csv,
}

impl PoseFormat {
    pub fn name(self) -> &'static str {
        match self {
            PoseFormat::Auto => "auto",
            PoseFormat::Matrix => "matrix",
            PoseFormat::Tum => "tum",
            PoseFormat::TumWxyz => "tum-wxyz",
            PoseFormat::Ur => "ur",
            PoseFormat::Kuka => "kuka",
            PoseFormat::Abb => "abb",
            PoseFormat::Visp => "visp",
            PoseFormat::Csv => "csv",
        }
    }

    /// The translation unit a format uses when the options do not say.
    pub fn default_length_unit(self) -> LengthUnit {
        match self {
            PoseFormat::Tum | PoseFormat::TumWxyz | PoseFormat::Ur | PoseFormat::Visp => {
                LengthUnit::M
            }
            _ => LengthUnit::Mm,
        }
    }

    /// The angle unit a format uses when the options do not say (for formats with angles).
    pub fn default_angle_unit(self) -> AngleUnit {
        match self {
            PoseFormat::Kuka => AngleUnit::Deg,
            _ => AngleUnit::Rad,
        }
    }
}

/// Which way the file's transforms go.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// The hand pose in the base frame: hand coordinates to base coordinates (the usual one).
    #[value(name = "base_from_hand")]
    BaseFromHand,
    /// Base coordinates to hand coordinates (tabb1's robot_cali.txt).
    #[value(name = "hand_from_base")]
    HandFromBase,
}

impl Direction {
    /// The name `--pose-direction` takes.
    pub fn name(&self) -> &'static str {
        match self {
            Direction::BaseFromHand => "base_from_hand",
            Direction::HandFromBase => "hand_from_base",
        }
    }

    /// The file's transforms read the other way round.
    pub fn other(&self) -> Direction {
        match self {
            Direction::BaseFromHand => Direction::HandFromBase,
            Direction::HandFromBase => Direction::BaseFromHand,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LengthUnit {
    Mm,
    M,
}

impl LengthUnit {
    pub fn to_mm(self) -> f64 {
        match self {
            LengthUnit::Mm => 1.0,
            LengthUnit::M => 1000.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum AngleUnit {
    Deg,
    Rad,
}

impl AngleUnit {
    pub fn to_rad(self) -> f64 {
        match self {
            AngleUnit::Deg => std::f64::consts::PI / 180.0,
            AngleUnit::Rad => 1.0,
        }
    }
}

/// How to read a pose file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseOptions {
    pub format: PoseFormat,
    pub direction: Direction,
    /// Translation unit of the file; `None`: the format's default.
    pub length_unit: Option<LengthUnit>,
    /// Angle unit of the file, for formats with angles; `None`: the format's default.
    pub angle_unit: Option<AngleUnit>,
    /// Largest accepted |R^T R - I| entry and |quaternion norm - 1|.
    pub rotation_tolerance: f64,
}

impl Default for PoseOptions {
    fn default() -> Self {
        PoseOptions {
            format: PoseFormat::Auto,
            direction: Direction::BaseFromHand,
            length_unit: None,
            angle_unit: None,
            rotation_tolerance: DEFAULT_ROTATION_TOLERANCE,
        }
    }
}

impl PoseOptions {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.rotation_tolerance > 0.0 && self.rotation_tolerance < 0.5) {
            return Err(format!(
                "poses.rotation_tolerance must lie in (0, 0.5), got {}",
                self.rotation_tolerance
            ));
        }
        Ok(())
    }
}

/// One pose as read, before pairing with the images.
#[derive(Debug, Clone)]
pub struct PoseRecord {
    /// The image the file names for this pose, if it names one.
    pub image: Option<String>,
    /// Where it came from: the file, and the (first) line, 1-based; 0 for a whole file.
    pub source: PathBuf,
    pub line: usize,
    pub base_from_hand: Rigid,
}

/// A pose paired with its image.
#[derive(Debug, Clone)]
pub struct ImagePose {
    pub image: String,
    pub base_from_hand: Rigid,
}

#[derive(Debug, thiserror::Error)]
pub enum PoseError {
    #[error("cannot read the pose file {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}:{line}: {reason}")]
    Malformed {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{path}:{line}: the pose holds a number that is not finite (NaN or infinity)")]
    NonFinite { path: PathBuf, line: usize },
    #[error("{path}:{line}: the rotation is not orthonormal (largest |R^T R - I| entry {deviation:.2e}, tolerance {tolerance:.0e}); check the numbers, or raise poses.rotation_tolerance if the file rounds heavily")]
    NotOrthonormal {
        path: PathBuf,
        line: usize,
        deviation: f64,
        tolerance: f64,
    },
    #[error("{path}:{line}: the rotation has determinant {det:.4}, a reflection, not a rotation; check the sign of one axis")]
    Reflection {
        path: PathBuf,
        line: usize,
        det: f64,
    },
    #[error("{path}:{line}: the quaternion has norm {norm:.6}, not 1 (tolerance {tolerance:.0e}); check the column order")]
    QuaternionNorm {
        path: PathBuf,
        line: usize,
        norm: f64,
        tolerance: f64,
    },
    #[error("{path} holds {poses} poses but {images_dir} holds {images} images; give one pose per image, in image order, or name the images in the pose file")]
    CountMismatch {
        path: PathBuf,
        poses: usize,
        images: usize,
        images_dir: PathBuf,
    },
    #[error("{path}:{line}: image {name} is named twice (first on line {first_line}); each image takes one pose")]
    DuplicateImage {
        path: PathBuf,
        line: usize,
        name: String,
        first_line: usize,
    },
    #[error("{path}:{line}: image name {name} resolves outside the images folder; name images relative to it")]
    ImageOutsideFolder {
        path: PathBuf,
        line: usize,
        name: String,
    },
    #[error("{path}:{line}: image {name} is not in the images folder {images_dir}")]
    UnknownImage {
        path: PathBuf,
        line: usize,
        name: String,
        images_dir: PathBuf,
    },
    #[error("{path}: cannot tell the format from the file ({reason}); name it with --pose-format")]
    UnknownFormat { path: PathBuf, reason: String },
    #[error("{path} holds no poses")]
    Empty { path: PathBuf },
    #[error("the poses folder {path} holds no .yaml or .yml files (a folder is read as ViSP's one pose file per image){candidates}; a pose file can be passed instead of a folder")]
    NoPoseFiles { path: PathBuf, candidates: String },
}

/// Reads a pose file (or, for ViSP, a folder of pose files) into `base_from_hand` poses in mm.
pub fn read_poses(path: &Path, options: &PoseOptions) -> Result<Vec<PoseRecord>, PoseError> {
    let format = match options.format {
        PoseFormat::Auto => detect_format(path)?,
        f => f,
    };
    let units = Units {
        to_mm: options
            .length_unit
            .unwrap_or(format.default_length_unit())
            .to_mm(),
        to_rad: options
            .angle_unit
            .unwrap_or(format.default_angle_unit())
            .to_rad(),
        tolerance: options.rotation_tolerance,
    };
    let records = match format {
        PoseFormat::Visp => visp::read(path, &units)?,
        PoseFormat::Csv => csv::read(path, &read_text(path)?, &units)?,
        PoseFormat::Matrix => text::read_matrices(path, &read_text(path)?, &units)?,
        f => text::read_lines(path, &read_text(path)?, f, &units)?,
    };
    if records.is_empty() {
        return Err(PoseError::Empty {
            path: path.to_path_buf(),
        });
    }
    Ok(records
        .into_iter()
        .map(|mut r| {
            if options.direction == Direction::HandFromBase {
                r.base_from_hand = r.base_from_hand.inverse();
            }
            r
        })
        .collect())
}

/// The resolved format of a file, as [`read_poses`] would read it.
pub fn detect_format(path: &Path) -> Result<PoseFormat, PoseError> {
    if path.is_dir() {
        return Ok(PoseFormat::Visp);
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    match ext.as_deref() {
        Some("csv") => return Ok(PoseFormat::Csv),
        Some("yaml") | Some("yml") => return Ok(PoseFormat::Visp),
        _ => {}
    }
    let text = read_text(path)?;
    text::detect(path, &text)
}

/// The file's text, without a UTF-8 byte-order mark (Windows editors and Excel write one).
pub(crate) fn read_text(path: &Path) -> Result<String, PoseError> {
    let text = std::fs::read_to_string(path).map_err(|source| PoseError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(match text.strip_prefix('\u{feff}') {
        Some(rest) => rest.to_string(),
        None => text,
    })
}

/// Unit conversions and tolerance in force while reading one file.
pub(crate) struct Units {
    pub to_mm: f64,
    pub to_rad: f64,
    pub tolerance: f64,
}

/// Validates a rotation block and builds the transform: finite, orthonormal, det +1.
pub(crate) fn checked_rigid(
    r: Matrix3<f64>,
    t: Vector3<f64>,
    path: &Path,
    line: usize,
    tolerance: f64,
) -> Result<Rigid, PoseError> {
    if r.iter().chain(t.iter()).any(|v| !v.is_finite()) {
        return Err(PoseError::NonFinite {
            path: path.to_path_buf(),
            line,
        });
    }
    let deviation = orthonormality_error(&r);
    if deviation > tolerance {
        return Err(PoseError::NotOrthonormal {
            path: path.to_path_buf(),
            line,
            deviation,
            tolerance,
        });
    }
    let det = r.determinant();
    if det < 0.0 {
        return Err(PoseError::Reflection {
            path: path.to_path_buf(),
            line,
            det,
        });
    }
    Ok(rigid(nearest_rotation(&r), t))
}

/// Pairs poses with the images of `images_dir` (listed in natural order in `images`): by name
/// where the pose file names images, else by order, in which case the counts must agree.
pub fn pair_with_images(
    records: &[PoseRecord],
    images: &[String],
    images_dir: &Path,
) -> Result<Vec<ImagePose>, PoseError> {
    let named = records.iter().filter(|r| r.image.is_some()).count();
    if named == 0 {
        if records.len() != images.len() {
            return Err(PoseError::CountMismatch {
                path: records[0].source.clone(),
                poses: records.len(),
                images: images.len(),
                images_dir: images_dir.to_path_buf(),
            });
        }
        return Ok(records
            .iter()
            .zip(images)
            .map(|(r, name)| ImagePose {
                image: name.clone(),
                base_from_hand: r.base_from_hand,
            })
            .collect());
    }
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut out = Vec::with_capacity(records.len());
    for r in records {
        let Some(raw) = &r.image else {
            return Err(PoseError::Malformed {
                path: r.source.clone(),
                line: r.line,
                reason: "this pose names no image while others do; name an image on every line"
                    .into(),
            });
        };
        let name = resolve_image_name(raw).ok_or_else(|| PoseError::ImageOutsideFolder {
            path: r.source.clone(),
            line: r.line,
            name: raw.clone(),
        })?;
        if let Some(&first_line) = seen.get(&name) {
            return Err(PoseError::DuplicateImage {
                path: r.source.clone(),
                line: r.line,
                name,
                first_line,
            });
        }
        if !images.contains(&name) {
            return Err(PoseError::UnknownImage {
                path: r.source.clone(),
                line: r.line,
                name,
                images_dir: images_dir.to_path_buf(),
            });
        }
        seen.insert(name.clone(), r.line);
        out.push(ImagePose {
            image: name,
            base_from_hand: r.base_from_hand,
        });
    }
    Ok(out)
}

/// An image name relative to the images folder, normalised lexically ("./a.png" is "a.png");
/// `None` where it is absolute or climbs out of the folder.
fn resolve_image_name(raw: &str) -> Option<String> {
    let mut parts: Vec<String> = Vec::new();
    for c in Path::new(raw).components() {
        match c {
            Component::Normal(p) => parts.push(p.to_string_lossy().into_owned()),
            Component::CurDir => {}
            Component::ParentDir => {
                parts.pop()?;
            }
            Component::RootDir | Component::Prefix(_) => return None,
        }
    }
    (!parts.is_empty()).then(|| parts.join("/"))
}

/// Writes poses in the matrix format (count line, then four lines of four numbers a pose), as
/// `base_from_hand` in mm: the format the renderer writes.
pub fn format_matrix_file(poses: &[Rigid]) -> String {
    let mut s = format!("{}\n", poses.len());
    for p in poses {
        let m = p.to_homogeneous();
        for r in 0..4 {
            let row: Vec<String> = (0..4).map(|c| format!("{:.12}", m[(r, c)])).collect();
            s.push_str(&row.join(" "));
            s.push('\n');
        }
        s.push('\n');
    }
    s
}

/// Largest distance between two hand positions of a sequence, mm, beyond which the lengths are
/// refused as read in the wrong unit (a robot arm's reach is a few metres; millimetres read as
/// metres multiply it by 1000), and beyond which they are only unusual (a gantry).
pub const MAX_HAND_SPREAD_MM: f64 = 20_000.0;
pub const WARN_HAND_SPREAD_MM: f64 = 5_000.0;
/// ... and the smallest: the method needs the camera to move by centimetres (metres read as
/// millimetres divide the travel by 1000); below the warning bound only a macro setup moves
/// so little.
pub const MIN_HAND_SPREAD_MM: f64 = 2.0;
pub const WARN_MIN_HAND_SPREAD_MM: f64 = 10.0;

/// A pose file whose lengths are in the wrong unit, by the hand's travel.
#[derive(Debug, thiserror::Error)]
pub enum PosesStageError {
    #[error("the hand positions spread over {spread_mm:.0} mm ({:.1} m); no robot arm's hand travels that far in a calibration sequence (limit {MAX_HAND_SPREAD_MM:.0} mm): the pose file's lengths are most likely millimetres read as metres; pass --length-unit mm", spread_mm / 1000.0)]
    TooLarge { spread_mm: f64 },
    #[error("the hand positions spread over only {spread_mm:.3} mm; the calibration needs the camera to move by centimetres (limit {MIN_HAND_SPREAD_MM} mm): the pose file's lengths are most likely metres read as millimetres; pass --length-unit m")]
    TooSmall { spread_mm: f64 },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_names_resolve_inside_folder_only() {
        assert_eq!(resolve_image_name("./a.png").as_deref(), Some("a.png"));
        assert_eq!(resolve_image_name("x/../a.png").as_deref(), Some("a.png"));
        assert_eq!(resolve_image_name("../a.png"), None);
        assert_eq!(resolve_image_name("/etc/a.png"), None);
    }
}

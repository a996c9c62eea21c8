//! The images folder: which files are images, in which order. Images are paired with poses by
//! this order (natural order of the file names), or by name when the pose file names them.

use std::path::{Path, PathBuf};

use crate::util::natural_cmp;

/// File endings armcal reads as images (what OpenCV's imread and the image crate both decode).
pub const IMAGE_EXTENSIONS: [&str; 8] = ["png", "jpg", "jpeg", "tif", "tiff", "bmp", "pgm", "ppm"];

#[derive(Debug, thiserror::Error)]
pub enum ImageIoError {
    #[error("cannot read the images folder {path}: {source}")]
    Folder {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "the images folder {path} holds no images (looked for .png, .jpg, .tif, .bmp, .pgm files)"
    )]
    Empty { path: PathBuf },
}

/// The image files directly inside `dir`, naturally ordered by name (image2 before image10).
pub fn list_images(dir: &Path) -> Result<Vec<String>, ImageIoError> {
    let entries = std::fs::read_dir(dir).map_err(|source| ImageIoError::Folder {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|source| ImageIoError::Folder {
            path: dir.to_path_buf(),
            source,
        })?;
        let path = entry.path();
        let is_image = path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
            .unwrap_or(false);
        if is_image && path.is_file() {
            if let Some(name) = path.file_name().and_then(|n| n.to_str()) {
                names.push(name.to_string());
            }
        }
    }
    if names.is_empty() {
        return Err(ImageIoError::Empty {
            path: dir.to_path_buf(),
        });
    }
    names.sort_by(|a, b| natural_cmp(a, b));
    Ok(names)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_images_in_natural_order_and_skips_others() {
        let d = tempfile::tempdir().unwrap();
        for n in ["img10.png", "img2.PNG", "img1.jpg", "notes.txt"] {
            std::fs::write(d.path().join(n), b"x").unwrap();
        }
        std::fs::create_dir(d.path().join("sub.png")).unwrap();
        assert_eq!(
            list_images(d.path()).unwrap(),
            ["img1.jpg", "img2.PNG", "img10.png"]
        );
        let e = tempfile::tempdir().unwrap();
        assert!(matches!(
            list_images(e.path()),
            Err(ImageIoError::Empty { .. })
        ));
    }
}

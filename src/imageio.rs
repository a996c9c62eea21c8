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
    #[error("the image file name {name:?} in {path} is not valid UTF-8; rename it (armcal pairs images with poses by name and writes the names into its artifacts)")]
    NotUtf8 { path: PathBuf, name: String },
}

/// The image files directly inside `dir`, naturally ordered by name (image2 before image10).
pub fn list_images(dir: &Path) -> Result<Vec<String>, ImageIoError> {
    scan_images(dir).map(|f| f.names)
}

/// What a look into the images folder found.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageFolder {
    /// The image files, naturally ordered.
    pub names: Vec<String>,
    /// Entries that are not read, with the reason (a listing for `-v`).
    pub skipped: Vec<(String, &'static str)>,
}

/// [`list_images`], with the entries it skipped and why.
pub fn scan_images(dir: &Path) -> Result<ImageFolder, ImageIoError> {
    let entries = std::fs::read_dir(dir).map_err(|source| ImageIoError::Folder {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut names = Vec::new();
    let mut skipped = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|source| ImageIoError::Folder {
            path: dir.to_path_buf(),
            source,
        })?;
        let path = entry.path();
        let file_name = entry.file_name();
        let is_image = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.as_str()));
        let lossy = file_name.to_string_lossy().into_owned();
        let mut skip = |why: &'static str| skipped.push((lossy.clone(), why));
        if !is_image {
            skip("not an image file name (.png, .jpg, .tif, .bmp, .pgm, .ppm)");
            continue;
        }
        if path.is_dir() {
            skip("a folder");
            continue;
        }
        if !path.exists() {
            skip("a broken link");
            continue;
        }
        if !path.is_file() {
            skip("not a regular file");
            continue;
        }
        match file_name.to_str() {
            Some(name) => names.push(name.to_string()),
            None => {
                return Err(ImageIoError::NotUtf8 {
                    path: dir.to_path_buf(),
                    name: lossy,
                })
            }
        }
    }
    if names.is_empty() {
        return Err(ImageIoError::Empty {
            path: dir.to_path_buf(),
        });
    }
    names.sort_by(|a, b| natural_cmp(a, b));
    skipped.sort_by(|a, b| natural_cmp(&a.0, &b.0));
    Ok(ImageFolder { names, skipped })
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
        #[cfg(unix)]
        {
            use std::os::unix::ffi::OsStrExt;
            std::os::unix::fs::symlink(d.path().join("gone.png"), d.path().join("link.png"))
                .unwrap();
            let f = scan_images(d.path()).unwrap();
            assert_eq!(f.names.len(), 3);
            assert_eq!(
                f.skipped,
                [
                    ("link.png".to_string(), "a broken link"),
                    (
                        "notes.txt".to_string(),
                        "not an image file name (.png, .jpg, .tif, .bmp, .pgm, .ppm)"
                    ),
                    ("sub.png".to_string(), "a folder"),
                ]
            );
            let bad = std::ffi::OsStr::from_bytes(b"img\xff.png");
            std::fs::write(d.path().join(bad), b"x").unwrap();
            let err = list_images(d.path()).unwrap_err().to_string();
            assert!(
                err.starts_with("the image file name \"img\u{FFFD}.png\" in ")
                    && err.ends_with("is not valid UTF-8; rename it (armcal pairs images with poses by name and writes the names into its artifacts)"),
                "{err}"
            );
        }
        let e = tempfile::tempdir().unwrap();
        assert!(matches!(
            list_images(e.path()),
            Err(ImageIoError::Empty { .. })
        ));
    }
}

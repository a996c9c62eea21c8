//! Stage 1, feature detection: SIFT (Lowe 2004) through OpenCV, with RootSIFT descriptors
//! (Arandjelovic & Zisserman 2012): d' = sqrt(d / |d|_1), so that the Euclidean distance of d'
//! is the Hellinger kernel of d, which matches better than SIFT's L2.
//!
//! Descriptors are stored as bytes: `min(255, round(512 d'))` (|d'|_2 = 1, and no component of
//! a SIFT descriptor exceeds 0.2 of its norm, so the scale loses nothing to saturation in
//! practice); keypoints as float32 rows (x, y, size, angle, response), OpenCV's pixel
//! convention (centre of the top-left pixel at 0, 0). Both are .npy files, one pair per image.

use opencv::core::{Mat, Vector};
use opencv::features2d::SIFT;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::util::npy::{from_npy, to_npy, NpyError};

/// Length of a SIFT descriptor.
pub const DESCRIPTOR_LEN: usize = 128;
/// Scale of the stored RootSIFT bytes.
pub const ROOTSIFT_SCALE: f32 = 512.0;
/// Floats stored per keypoint: x, y, size, angle, response.
pub const KEYPOINT_COLUMNS: usize = 5;
/// How far OpenCV's SIFT places a keypoint from its position in the input image's pixel
/// convention, px of that image (it detects on a copy upsampled 2x and halves the positions).
const SIFT_OFFSET_PX: f64 = 0.25;
/// Pixels per feature of the automatic feature budget (3072 features at 640x480).
const PIXELS_PER_FEATURE: usize = 100;
/// Bounds of the automatic feature budget. The upper one is COLMAP's default: matching costs
/// grow with the square of the count, and past it the added features are weak ones that
/// rarely match (CS_synthetic_1, 2 MP: capping 10k features at 8192 gave the same calibration,
/// within its standard deviations, with the match stage 12% faster).
const AUTO_FEATURES: (usize, usize) = (2000, 8192);

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FeatureOptions {
    /// Most features kept per image (the strongest); 0: automatic, one per 100 pixels within
    /// 2000..8192 (3072 at 640x480, 8192 from 0.8 MP). Matching costs grow with its square.
    pub max_features: usize,
    /// SIFT's contrast threshold (OpenCV's default is 0.04; lower finds more, weaker features:
    /// on tabb1, 0.01 gives 1460 a view and 6456 tracks of length >= 3, 0.02 only 885 and 5128).
    pub contrast_threshold: f64,
    pub edge_threshold: f64,
    pub octave_layers: i32,
    pub sigma: f64,
    /// A mask image of the images' size: features only where it is non-zero.
    pub mask: Option<std::path::PathBuf>,
    /// Fewer features than this in an image gives a named warning.
    pub warn_below: usize,
    /// Detect on a copy of each image resized by this factor (area averaging), in (0, 1]:
    /// SIFT's cost falls with the pixel count, and the keypoints are mapped back to the full
    /// image, where the tracks' sub-pixel refinement aligns them. 1: the image as it is. The
    /// README measures the trade on 2.3 MP images.
    pub detect_scale: f64,
}

impl Default for FeatureOptions {
    fn default() -> Self {
        FeatureOptions {
            max_features: 0,
            contrast_threshold: 0.01,
            edge_threshold: 10.0,
            octave_layers: 3,
            sigma: 1.6,
            mask: None,
            warn_below: 200,
            detect_scale: 1.0,
        }
    }
}

impl FeatureOptions {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.contrast_threshold > 0.0 && self.contrast_threshold < 1.0) {
            return Err("features.contrast_threshold must lie in (0, 1)".into());
        }
        if !(self.detect_scale > 0.0 && self.detect_scale <= 1.0) {
            return Err(format!(
                "features.detect_scale must lie in (0, 1], not {}",
                self.detect_scale
            ));
        }
        if !(1..=10).contains(&self.octave_layers)
            || self.sigma <= 0.0
            || self.edge_threshold <= 0.0
        {
            return Err(
                "features: octave_layers in 1..=10, sigma and edge_threshold positive".into(),
            );
        }
        Ok(())
    }

    /// The feature budget for an image of `pixels` pixels.
    pub fn budget(&self, pixels: usize) -> usize {
        if self.max_features > 0 {
            self.max_features
        } else {
            (pixels / PIXELS_PER_FEATURE).clamp(AUTO_FEATURES.0, AUTO_FEATURES.1)
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    #[error("OpenCV failed on {image}: {message}")]
    OpenCv { image: String, message: String },
    #[error("{image} cannot be decoded as an image ({bytes} bytes); replace or remove it")]
    Undecodable { image: String, bytes: usize },
    #[error("{image} is {width}x{height} but {first} is {first_width}x{first_height}; all images must come from one camera at one resolution")]
    SizeMismatch {
        image: String,
        width: u32,
        height: u32,
        first: String,
        first_width: u32,
        first_height: u32,
    },
    #[error("{image} is {width}x{height}, more than {limit_mp:.0} megapixels (SIFT's scale space of such an image needs several GB); downscale the images")]
    TooLarge {
        image: String,
        width: u32,
        height: u32,
        limit_mp: f64,
    },
    #[error("cannot read {path}: {message}")]
    Read {
        path: std::path::PathBuf,
        message: String,
    },
    #[error("the feature file {file} is damaged: {source}")]
    Npy {
        file: String,
        #[source]
        source: NpyError,
    },
    #[error("the mask {path} is {width}x{height}, the images {image_width}x{image_height}")]
    MaskSize {
        path: std::path::PathBuf,
        width: i32,
        height: i32,
        image_width: i32,
        image_height: i32,
    },
}

/// A detected keypoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    pub size: f32,
    pub angle: f32,
    pub response: f32,
}

/// The features of one image.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ImageFeatures {
    pub keypoints: Vec<Keypoint>,
    /// `keypoints.len() * 128` RootSIFT bytes, row-major.
    pub descriptors: Vec<u8>,
}

impl ImageFeatures {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    pub fn descriptor(&self, i: usize) -> &[u8] {
        &self.descriptors[i * DESCRIPTOR_LEN..(i + 1) * DESCRIPTOR_LEN]
    }

    pub fn keypoints_npy(&self) -> Vec<u8> {
        let flat: Vec<f32> = self
            .keypoints
            .iter()
            .flat_map(|k| [k.x, k.y, k.size, k.angle, k.response])
            .collect();
        to_npy(&flat, self.keypoints.len(), KEYPOINT_COLUMNS)
    }

    pub fn descriptors_npy(&self) -> Vec<u8> {
        to_npy(&self.descriptors, self.keypoints.len(), DESCRIPTOR_LEN)
    }

    /// Parses the two .npy files written by [`Self::keypoints_npy`] and [`Self::descriptors_npy`].
    pub fn from_npy(keypoints: &[u8], descriptors: &[u8]) -> Result<ImageFeatures, NpyError> {
        let (k, rows, cols) = from_npy::<f32>(keypoints)?;
        let (d, drows, dcols) = from_npy::<u8>(descriptors)?;
        if cols != KEYPOINT_COLUMNS || dcols != DESCRIPTOR_LEN || rows != drows {
            return Err(NpyError::Header(format!(
                "keypoints {rows}x{cols} and descriptors {drows}x{dcols} do not pair"
            )));
        }
        Ok(ImageFeatures {
            keypoints: keypoint_rows(&k),
            descriptors: d,
        })
    }

    /// The keypoints alone of a `keypoints_npy` file.
    pub fn keypoints_from_npy(keypoints: &[u8]) -> Result<Vec<Keypoint>, NpyError> {
        let (k, rows, cols) = from_npy::<f32>(keypoints)?;
        if cols != KEYPOINT_COLUMNS {
            return Err(NpyError::Header(format!(
                "keypoints {rows}x{cols}, not {KEYPOINT_COLUMNS} columns"
            )));
        }
        Ok(keypoint_rows(&k))
    }
}

/// Keypoints from their rows (x, y, size, angle, response).
fn keypoint_rows(k: &[f32]) -> Vec<Keypoint> {
    k.chunks_exact(KEYPOINT_COLUMNS)
        .map(|c| Keypoint {
            x: c[0],
            y: c[1],
            size: c[2],
            angle: c[3],
            response: c[4],
        })
        .collect()
}

fn cv_err(image: &str) -> impl Fn(opencv::Error) -> FeatureError + '_ {
    move |e| FeatureError::OpenCv {
        image: image.to_string(),
        message: e.message,
    }
}

/// Decoded grey images kept for the stages after the first that decodes them (a whole run
/// decodes each image for the features, the refinement, the export and the drawings: on a
/// 640 x 480 PNG the decoding costs about a third of what its SIFT does), up to this many
/// bytes of pixels; images beyond it are decoded each time.
pub const DECODED_CACHE_BYTES: usize = 256 << 20;

/// The grey pixels of decoded images, by the BLAKE3 hash of the file's bytes (so a changed
/// file is decoded again), with the bytes they hold.
struct DecodedCache {
    images: std::collections::HashMap<[u8; 32], std::sync::Arc<(i32, i32, Vec<u8>)>>,
    bytes: usize,
}

fn decoded_cache() -> &'static std::sync::Mutex<DecodedCache> {
    static CACHE: std::sync::OnceLock<std::sync::Mutex<DecodedCache>> = std::sync::OnceLock::new();
    CACHE.get_or_init(|| {
        std::sync::Mutex::new(DecodedCache {
            images: std::collections::HashMap::new(),
            bytes: 0,
        })
    })
}

/// Decodes image bytes to 8-bit grey (OpenCV's decoder and grey conversion, whoever asks, so
/// every stage sees the same pixels); an image decoded before in this process is copied from
/// [`DECODED_CACHE_BYTES`]' cache instead.
pub fn decode_gray(name: &str, bytes: &[u8]) -> Result<Mat, FeatureError> {
    decode_gray_hashed(name, bytes, &blake3::hash(bytes))
}

/// [`decode_gray`] for a caller that has hashed the bytes already (`hash`: their BLAKE3
/// hash, the cache's key).
pub fn decode_gray_hashed(
    name: &str,
    bytes: &[u8],
    hash: &blake3::Hash,
) -> Result<Mat, FeatureError> {
    crate::util::opencv::serial();
    if bytes.is_empty() {
        return Err(FeatureError::Undecodable {
            image: name.to_string(),
            bytes: 0,
        });
    }
    let key = *hash.as_bytes();
    let cached = decoded_cache()
        .lock()
        .ok()
        .and_then(|c| c.images.get(&key).cloned());
    if let Some(entry) = cached {
        let (cols, rows, data) = &*entry;
        let flat = Mat::from_slice(data).map_err(cv_err(name))?;
        return flat
            .reshape(1, *rows)
            .and_then(|m| m.try_clone())
            .ok()
            .filter(|m| m.cols() == *cols)
            .ok_or_else(|| FeatureError::OpenCv {
                image: name.to_string(),
                message: "a cached image could not be copied".to_string(),
            });
    }
    let buf = Vector::<u8>::from_slice(bytes);
    let img = opencv::imgcodecs::imdecode(&buf, opencv::imgcodecs::IMREAD_GRAYSCALE)
        .map_err(cv_err(name))?;
    if img.empty() {
        return Err(FeatureError::Undecodable {
            image: name.to_string(),
            bytes: bytes.len(),
        });
    }
    if let (Ok(data), Ok(mut cache)) = (img.data_bytes(), decoded_cache().lock()) {
        if cache.bytes + data.len() <= DECODED_CACHE_BYTES && !cache.images.contains_key(&key) {
            cache.bytes += data.len();
            cache.images.insert(
                key,
                std::sync::Arc::new((img.cols(), img.rows(), data.to_vec())),
            );
        }
    }
    Ok(img)
}

/// Detects SIFT features in an 8-bit grey image and computes RootSIFT bytes: a pure function
/// of the image and the options (OpenCV's SIFT is deterministic).
pub fn detect(
    name: &str,
    gray: &Mat,
    mask: Option<&Mat>,
    options: &FeatureOptions,
) -> Result<ImageFeatures, FeatureError> {
    crate::util::opencv::serial();
    let err = cv_err(name);
    let budget = options.budget((gray.cols() * gray.rows()) as usize);
    let mut sift = SIFT::create(
        budget as i32,
        options.octave_layers,
        options.contrast_threshold,
        options.edge_threshold,
        options.sigma,
    )
    .map_err(&err)?;
    let mut kps = Vector::new();
    let mut desc = Mat::default();
    let no_mask = Mat::default();
    let s = options.detect_scale;
    let resized = |m: &Mat, interpolation| -> Result<Mat, FeatureError> {
        let mut out = Mat::default();
        opencv::imgproc::resize(
            m,
            &mut out,
            opencv::core::Size::default(),
            s,
            s,
            interpolation,
        )
        .map_err(&err)?;
        Ok(out)
    };
    let (small_gray, small_mask);
    let (image, mask) = if s < 1.0 {
        small_gray = resized(gray, opencv::imgproc::INTER_AREA)?;
        small_mask = mask
            .map(|m| resized(m, opencv::imgproc::INTER_NEAREST))
            .transpose()?;
        (&small_gray, small_mask.as_ref())
    } else {
        (gray, mask)
    };
    sift.detect_and_compute(image, mask.unwrap_or(&no_mask), &mut kps, &mut desc, false)
        .map_err(&err)?;
    // Back to the full image. With pixel centres at integers in both images, the copy's x is
    // the full image's (x + 1/2) / s - 1/2; but OpenCV's SIFT reports positions a quarter of a
    // pixel of its input too far (it detects on a 2x upsampled copy and halves the positions
    // without the half-pixel term: measured on the sample, a half-size copy mapped by the
    // formula alone lands 0.245 px off in x and y). The full image's features carry that
    // quarter pixel too, so it is taken off at the copy's scale and put back at the full
    // image's: the option does not move the principal point.
    let to_full =
        |v: f32| ((f64::from(v) - SIFT_OFFSET_PX + 0.5) / s - 0.5 + SIFT_OFFSET_PX) as f32;
    let n = kps.len();
    let mut keypoints = Vec::with_capacity(n);
    for k in kps.iter() {
        let p = k.pt();
        keypoints.push(Keypoint {
            x: to_full(p.x),
            y: to_full(p.y),
            size: (f64::from(k.size()) / s) as f32,
            angle: k.angle(),
            response: k.response(),
        });
    }
    let mut descriptors = Vec::with_capacity(n * DESCRIPTOR_LEN);
    if n > 0 {
        let raw: &[f32] = desc.data_typed::<f32>().map_err(&err)?;
        for row in raw.chunks_exact(DESCRIPTOR_LEN) {
            let l1: f32 = row
                .iter()
                .map(|v| v.abs())
                .sum::<f32>()
                .max(f32::MIN_POSITIVE);
            descriptors.extend(
                row.iter()
                    .map(|v| ((v.abs() / l1).sqrt() * ROOTSIFT_SCALE).round().min(255.0) as u8),
            );
        }
    }
    Ok(ImageFeatures {
        keypoints,
        descriptors,
    })
}

/// Reads a mask image (non-zero: keep) for images of the given size.
pub fn read_mask(path: &std::path::Path, width: i32, height: i32) -> Result<Mat, FeatureError> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| FeatureError::Read {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let m = decode_gray(&name, &bytes)?;
    if m.cols() != width || m.rows() != height {
        return Err(FeatureError::MaskSize {
            path: path.to_path_buf(),
            width: m.cols(),
            height: m.rows(),
            image_width: width,
            image_height: height,
        });
    }
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An image decoded again comes from the cache with the pixels of the first decoding, as
    /// a copy of its own (writing into one result leaves the next as it was), and other bytes
    /// are another image: the cache is keyed by the bytes, not by a name.
    #[test]
    fn a_second_decoding_gives_the_first_ones_pixels_as_a_copy() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("images/image00.png");
        let bytes = std::fs::read(&path).unwrap_or_default();
        let pixels = |m: &Mat| m.data_bytes().map(|d| d.to_vec()).unwrap_or_default();
        let first = decode_gray("image00.png", &bytes).unwrap_or_else(|e| panic!("{e}"));
        let mut second = decode_gray("image00.png", &bytes).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((second.cols(), second.rows()), (first.cols(), first.rows()));
        assert!(!pixels(&first).is_empty() && pixels(&first) == pixels(&second));
        // A write into one copy does not reach the cache.
        let before = pixels(&second);
        if let Ok(d) = second.data_bytes_mut() {
            d.iter_mut().for_each(|v| *v = 255 - *v);
        }
        assert_ne!(pixels(&second), before);
        let third = decode_gray("image00.png", &bytes).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(pixels(&third), before);
        // Another file under the same name is decoded, not taken from the cache.
        let other = std::fs::read(path.with_file_name("image01.png")).unwrap_or_default();
        let fourth = decode_gray("image00.png", &other).unwrap_or_else(|e| panic!("{e}"));
        assert_ne!(pixels(&fourth), before);
    }

    /// Features detected on a half-size copy land where the full image's features are: the
    /// same scene points, once mapped back, within a fraction of a full-resolution pixel (a
    /// mapping off by half a pixel of the copy would put them 0.5 px off), their sizes doubled.
    #[test]
    fn features_of_a_downscaled_copy_map_back_to_the_full_image() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("images/image00.png");
        let bytes = std::fs::read(&path).unwrap_or_default();
        let gray = decode_gray("image00.png", &bytes).unwrap_or_else(|e| panic!("{e}"));
        let full = detect("image00.png", &gray, None, &FeatureOptions::default())
            .unwrap_or_else(|e| panic!("{e}"));
        let half_options = FeatureOptions {
            detect_scale: 0.5,
            ..FeatureOptions::default()
        };
        let half =
            detect("image00.png", &gray, None, &half_options).unwrap_or_else(|e| panic!("{e}"));
        assert!(
            half.len() > 200 && half.len() < full.len(),
            "{} of {}",
            half.len(),
            full.len()
        );
        // For each half-scale feature, the full-scale one of similar size and orientation
        // nearest to it.
        let mut offsets: Vec<(f64, f64)> = Vec::new();
        for h in &half.keypoints {
            let best = full
                .keypoints
                .iter()
                .filter(|f| (f.size / h.size - 1.0).abs() < 0.25)
                .filter(|f| {
                    let d = (f.angle - h.angle).rem_euclid(360.0);
                    d.min(360.0 - d) < 10.0
                })
                .map(|f| (f64::from(f.x - h.x), f64::from(f.y - h.y)))
                .min_by(|a, b| a.0.hypot(a.1).total_cmp(&b.0.hypot(b.1)));
            if let Some(o) = best.filter(|o| o.0.hypot(o.1) < 2.0) {
                offsets.push(o);
            }
        }
        assert!(
            offsets.len() > half.len() / 3,
            "{} of {} found again",
            offsets.len(),
            half.len()
        );
        let mean = |k: usize| {
            offsets
                .iter()
                .map(|o| if k == 0 { o.0 } else { o.1 })
                .sum::<f64>()
                / offsets.len() as f64
        };
        // No systematic shift: the mapping's half-pixel terms are right.
        assert!(
            mean(0).abs() < 0.01 && mean(1).abs() < 0.01,
            "mean offset ({}, {})",
            mean(0),
            mean(1)
        );
        assert_eq!(
            FeatureOptions {
                detect_scale: 0.0,
                ..FeatureOptions::default()
            }
            .validate(),
            Err("features.detect_scale must lie in (0, 1], not 0".to_string())
        );
    }
}

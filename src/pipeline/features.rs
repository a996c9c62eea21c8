//! Stage `features`: SIFT/RootSIFT per image, in parallel over images (rayon) with OpenCV's
//! own thread pool at one thread for the whole process (`util::opencv`), so the two pools do
//! not fight over the cores. Images are
//! streamed: each worker holds one decoded image at a time. Each image's files are named after
//! the hash of its bytes and of the options, and written as soon as they are computed, so an
//! interrupted run keeps the images already done and the rerun reuses them.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::features::{
    decode_gray_hashed, detect, read_mask, FeatureError, ImageFeatures, Keypoint,
};
use crate::options::Config;
use crate::runner::{JsonArtifact, Stage, StageContext, Workspace};
use crate::util::hash_bytes;
use crate::Error;
use opencv::prelude::*;

use super::poses::PosesArtifact;

/// The stage's [`FeaturesArtifact`] (JSON), as the stages after it read it.
pub const FEATURES: JsonArtifact<FeaturesArtifact> = JsonArtifact::new("features", FEATURES_FILE);

pub const FEATURES_FILE: &str = "features.json";

/// One image's entry in the features index.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureEntry {
    pub image: String,
    pub count: usize,
    /// float32 (n, 5): x, y, size, angle, response.
    pub keypoints_file: String,
    /// uint8 (n, 128): RootSIFT * 512.
    pub descriptors_file: String,
}

/// The `features` stage's index artifact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeaturesArtifact {
    pub width: u32,
    pub height: u32,
    pub images: Vec<FeatureEntry>,
    /// Named warnings (images with too few features).
    pub warnings: Vec<String>,
}

impl FeaturesArtifact {
    /// Reads one image's features, checking the files against the manifest.
    pub fn load(&self, ws: &Workspace, index: usize) -> Result<ImageFeatures, Error> {
        let e = &self.images[index];
        let k = ws.read_artifact("features", &e.keypoints_file)?;
        let d = ws.read_artifact("features", &e.descriptors_file)?;
        ImageFeatures::from_npy(&k, &d).map_err(|source| {
            FeatureError::Npy {
                file: e.keypoints_file.clone(),
                source,
            }
            .into()
        })
    }

    /// Reads one image's keypoints alone, checking the file against the manifest.
    pub fn load_keypoints(&self, ws: &Workspace, index: usize) -> Result<Vec<Keypoint>, Error> {
        let e = &self.images[index];
        let k = ws.read_artifact("features", &e.keypoints_file)?;
        ImageFeatures::keypoints_from_npy(&k).map_err(|source| {
            FeatureError::Npy {
                file: e.keypoints_file.clone(),
                source,
            }
            .into()
        })
    }
}

pub struct FeaturesStage;

/// Largest image accepted, pixels: SIFT's scale space of a 50 MP image takes several GB per
/// worker; larger images are refused with their size rather than exhausting the memory.
const MAX_IMAGE_PIXELS: u64 = 50_000_000;

struct Done {
    entry: FeatureEntry,
    size: (u32, u32),
    reused: bool,
}

/// Refuses, from the images' headers (PNG, so with memory bounded), an image whose size differs
/// from the first's, or a first image that is too large.
fn check_headers(poses: &PosesArtifact) -> Result<(), Error> {
    let headers: Vec<(String, Option<(u32, u32)>)> = poses
        .frames
        .par_iter()
        .map(|f| {
            let dims = image::image_dimensions(poses.images_dir.join(&f.image)).ok();
            (f.image.clone(), dims)
        })
        .collect();
    let known: Vec<&(String, Option<(u32, u32)>)> =
        headers.iter().filter(|h| h.1.is_some()).collect();
    if let Some((first, Some((w0, h0)))) = known.first().map(|h| (*h).clone()) {
        for (name, dims) in &known[1..] {
            let Some((w, h)) = *dims else { continue };
            if (w, h) != (w0, h0) {
                return Err(FeatureError::SizeMismatch {
                    image: name.clone(),
                    width: w,
                    height: h,
                    first: first.clone(),
                    first_width: w0,
                    first_height: h0,
                }
                .into());
            }
        }
        if (w0 as u64) * (h0 as u64) > MAX_IMAGE_PIXELS {
            return Err(FeatureError::TooLarge {
                image: first,
                width: w0,
                height: h0,
                limit_mp: MAX_IMAGE_PIXELS as f64 / 1e6,
            }
            .into());
        }
    }
    Ok(())
}

/// One image's features: read back where an interrupted run left its files, detected and
/// written otherwise. The files are named after the hash of the image's bytes and of the
/// options (`options_key`); the mask is read once, at the first image's size.
fn image_features(
    ctx: &StageContext<crate::features::FeatureOptions>,
    images_dir: &std::path::Path,
    image: &str,
    options_key: &str,
    mask: &std::sync::OnceLock<Result<opencv::core::Mat, FeatureError>>,
    bar: &dyn crate::util::progress::Bar,
) -> Result<Done, Error> {
    let options = ctx.options;
    let path = images_dir.join(image);
    let bytes = std::fs::read(&path).map_err(|e| FeatureError::Read {
        path: path.clone(),
        message: e.to_string(),
    })?;
    // One hash of the bytes, for the files' names and the decoder's cache.
    let digest = blake3::hash(&bytes);
    let key = &hash_bytes(format!("{options_key}{}", digest.to_hex()).as_bytes())[..12];
    let kp_file = format!("{image}.{key}.kp.npy");
    let desc_file = format!("{image}.{key}.desc.npy");
    let gray = decode_gray_hashed(image, &bytes, &digest)?;
    let size = (gray.cols() as u32, gray.rows() as u32);
    drop(bytes);
    bar.inc(1);
    if let (Some(k), Some(d)) = (ctx.reuse(&kp_file), ctx.reuse(&desc_file)) {
        if let Ok(f) = ImageFeatures::from_npy(&k, &d) {
            let entry = FeatureEntry {
                image: image.to_string(),
                count: f.len(),
                keypoints_file: kp_file,
                descriptors_file: desc_file,
            };
            return Ok(Done {
                entry,
                size,
                reused: true,
            });
        }
    }
    let mask = match &options.mask {
        Some(p) => Some(
            mask.get_or_init(|| read_mask(p, size.0 as i32, size.1 as i32))
                .as_ref()
                .map_err(|e| FeatureError::Read {
                    path: p.clone(),
                    message: e.to_string(),
                })?,
        ),
        None => None,
    };
    let f = detect(image, &gray, mask, options)?;
    drop(gray);
    ctx.write(&kp_file, &f.keypoints_npy())?;
    ctx.write(&desc_file, &f.descriptors_npy())?;
    let entry = FeatureEntry {
        image: image.to_string(),
        count: f.len(),
        keypoints_file: kp_file,
        descriptors_file: desc_file,
    };
    Ok(Done {
        entry,
        size,
        reused: false,
    })
}

/// The images' common size, refusing an image whose decoded size differs from the first's.
fn common_size(done: &[Done]) -> Result<(u32, u32), Error> {
    let (width, height) = done[0].size;
    for d in &done[1..] {
        if d.size != (width, height) {
            return Err(FeatureError::SizeMismatch {
                image: d.entry.image.clone(),
                width: d.size.0,
                height: d.size.1,
                first: done[0].entry.image.clone(),
                first_width: width,
                first_height: height,
            }
            .into());
        }
    }
    Ok((width, height))
}

impl Stage for FeaturesStage {
    type Config = Config;
    type Options = crate::features::FeatureOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "features"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "SIFT keypoints and RootSIFT descriptors per image"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["poses"]
    }
    fn options(&self, config: &Config) -> crate::features::FeatureOptions {
        config.features.clone()
    }
    fn run(
        &self,
        ctx: &mut StageContext<crate::features::FeatureOptions>,
    ) -> Result<serde_json::Value, Error> {
        let poses: PosesArtifact = ctx.ws.read(&super::poses::POSES)?;
        let options = ctx.options;
        let options_key = hash_bytes(
            serde_json::to_string(options)
                .map_err(crate::options::OptionsError::store("features"))?
                .as_bytes(),
        );
        // Sizes first: a mismatched or oversized image is refused before SIFT runs.
        check_headers(&poses)?;
        let mask = std::sync::OnceLock::new();
        let bar = ctx.bar("features", "images", poses.frames.len() as u64);
        let ctx_ref = &*ctx;
        let results: Vec<Result<Done, Error>> = poses
            .frames
            .par_iter()
            .map(|frame| -> Result<Done, Error> {
                image_features(
                    ctx_ref,
                    &poses.images_dir,
                    &frame.image,
                    &options_key,
                    &mask,
                    &*bar,
                )
            })
            .collect();
        let mut done = Vec::with_capacity(results.len());
        for r in results {
            done.push(r?);
        }
        let (width, height) = common_size(&done)?;
        let warnings: Vec<String> = done
            .iter()
            .filter(|d| d.entry.count < options.warn_below)
            .map(|d| {
                format!(
                    "{}: only {} features (blank, featureless, blurred or badly exposed?)",
                    d.entry.image, d.entry.count
                )
            })
            .collect();
        let reused = done.iter().filter(|d| d.reused).count();
        if reused > 0 {
            ctx.note(format!(
                "reused the features of {reused} images from an interrupted run"
            ));
        }
        let counts: Vec<usize> = done.iter().map(|d| d.entry.count).collect();
        let artifact = FeaturesArtifact {
            width,
            height,
            images: done.into_iter().map(|d| d.entry).collect(),
            warnings,
        };
        ctx.write_json(FEATURES_FILE, &artifact)?;
        Ok(serde_json::json!({
            "images": counts.len(),
            "features_total": counts.iter().sum::<usize>(),
            "features_min": counts.iter().min(),
            "features_max": counts.iter().max(),
            "warnings": artifact.warnings.len(),
        }))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let a: FeaturesArtifact = ws.read(&FEATURES)?;
        Ok(a.warnings.iter().map(|w| format!("warning: {w}")).collect())
    }
}

//! The debugging overlays behind `armcal features --draw`, `armcal match --draw A B` and
//! `armcal tracks --draw`: PNG files in a `draw/` folder of the stage's work directory (not
//! artifacts: they are not hashed and never read back).

use std::path::PathBuf;

use image::RgbImage;
use opencv::prelude::*;

use crate::draw::{circle, cross, line, to_rgb, CYAN, GREEN, RED, YELLOW};
use crate::features::{decode_gray, FeatureError};
use crate::matching::descriptors::{match_brute_force, Descriptors, RatioTest};
use crate::runner::{RunnerError, Workspace, DRAW_FOLDER};
use crate::Error;

use super::features::FeaturesArtifact;
use super::matching::PairsArtifact;
use super::poses::PosesArtifact;
use super::tracks::load_tracks;

/// Longest tracks drawn as patch mosaics.
const MOSAIC_TRACKS: usize = 8;
/// Half size of a mosaic patch, px.
const PATCH_HALF: i64 = 20;

fn gray_image(poses: &PosesArtifact, index: usize) -> Result<(Vec<u8>, u32, u32), Error> {
    let name = &poses.frames[index].image;
    let path = poses.images_dir.join(name);
    let bytes = std::fs::read(&path).map_err(|e| FeatureError::Read {
        path,
        message: e.to_string(),
    })?;
    let m = decode_gray(name, &bytes)?;
    let data = m
        .data_bytes()
        .map_err(|e| FeatureError::OpenCv {
            image: name.clone(),
            message: e.message,
        })?
        .to_vec();
    Ok((data, m.cols() as u32, m.rows() as u32))
}

fn save(img: &RgbImage, path: &std::path::Path) -> Result<(), Error> {
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| RunnerError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    crate::util::write_atomic(path, &png).map_err(RunnerError::from)?;
    Ok(())
}

fn image_index(poses: &PosesArtifact, key: &str) -> Result<usize, Error> {
    poses
        .frames
        .iter()
        .position(|f| f.image == key)
        .or_else(|| {
            key.parse::<usize>()
                .ok()
                .filter(|&i| i < poses.frames.len())
        })
        .ok_or_else(|| {
            RunnerError::Parse {
                path: PathBuf::from(key),
                message: "no such image (give its file name or its index)".into(),
            }
            .into()
        })
}

/// Keypoints (circle of their scale, line of their orientation) on every image.
pub fn draw_features(ws: &Workspace) -> Result<Vec<PathBuf>, Error> {
    let poses: PosesArtifact = ws.read(&super::poses::POSES)?;
    let feats: FeaturesArtifact = ws.read(&super::features::FEATURES)?;
    let mut out = Vec::new();
    for (i, e) in feats.images.iter().enumerate() {
        let f = feats.load(ws, i)?;
        let (g, w, h) = gray_image(&poses, i)?;
        let mut img = to_rgb(&g, w, h);
        for k in &f.keypoints {
            let (x, y, r) = (k.x as f64, k.y as f64, (k.size as f64 * 0.5).max(1.5));
            circle(&mut img, (x, y), r, GREEN);
            let a = (k.angle as f64).to_radians();
            line(&mut img, (x, y), (x + r * a.cos(), y + r * a.sin()), YELLOW);
        }
        let path = ws
            .stage_dir("features")
            .join(DRAW_FOLDER)
            .join(format!("{}.png", e.image));
        save(&img, &path)?;
        out.push(path);
    }
    Ok(out)
}

/// One pair side by side: verified matches in green, the putative ones that failed
/// verification in red.
pub fn draw_match(ws: &Workspace, a: &str, b: &str, ratio: RatioTest) -> Result<PathBuf, Error> {
    let poses: PosesArtifact = ws.read(&super::poses::POSES)?;
    let feats: FeaturesArtifact = ws.read(&super::features::FEATURES)?;
    let pairs: PairsArtifact = ws.read(&super::matching::PAIRS)?;
    let (mut ia, mut ib) = (image_index(&poses, a)?, image_index(&poses, b)?);
    if ia > ib {
        std::mem::swap(&mut ia, &mut ib);
    }
    let (fa, fb) = (feats.load(ws, ia)?, feats.load(ws, ib)?);
    let (rows, n) = ws.read_rows(&super::matching::MATCHES)?;
    let pair = pairs.pairs.iter().position(|p| p.a == ia && p.b == ib);
    let verified: std::collections::HashSet<(u32, u32)> = (0..n)
        .filter(|&k| Some(rows[3 * k] as usize) == pair)
        .map(|k| (rows[3 * k + 1], rows[3 * k + 2]))
        .collect();
    let putative = match_brute_force(
        &Descriptors::from_features(&fa),
        &Descriptors::from_features(&fb),
        ratio,
    );
    let ((ga, w, h), (gb, _, _)) = (gray_image(&poses, ia)?, gray_image(&poses, ib)?);
    let mut img = RgbImage::new(2 * w, h);
    image::imageops::replace(&mut img, &to_rgb(&ga, w, h), 0, 0);
    image::imageops::replace(&mut img, &to_rgb(&gb, w, h), w as i64, 0);
    let at = |f: &crate::features::ImageFeatures, i: u32, dx: f64| {
        (
            f.keypoints[i as usize].x as f64 + dx,
            f.keypoints[i as usize].y as f64,
        )
    };
    for &(i, j) in putative.iter().filter(|m| !verified.contains(m)) {
        line(&mut img, at(&fa, i, 0.0), at(&fb, j, w as f64), RED);
    }
    for &(i, j) in &verified {
        line(&mut img, at(&fa, i, 0.0), at(&fb, j, w as f64), GREEN);
    }
    let stem = |i: usize| {
        std::path::Path::new(&poses.frames[i].image)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let path =
        ws.stage_dir("match")
            .join(DRAW_FOLDER)
            .join(format!("{}__{}.png", stem(ia), stem(ib)));
    save(&img, &path)?;
    Ok(path)
}

/// Every image with its tracked points (cyan: length 2, green: longer), and mosaics of the
/// patches around the longest tracks' positions, one row per track, one patch per image.
pub fn draw_tracks(ws: &Workspace) -> Result<Vec<PathBuf>, Error> {
    let poses: PosesArtifact = ws.read(&super::poses::POSES)?;
    let tracks = load_tracks(ws)?;
    let grays: Vec<(Vec<u8>, u32, u32)> = (0..poses.frames.len())
        .map(|i| gray_image(&poses, i))
        .collect::<Result<_, _>>()?;
    let mut out = Vec::new();
    let dir = ws.stage_dir("tracks").join(DRAW_FOLDER);
    for (i, (g, w, h)) in grays.iter().enumerate() {
        let mut img = to_rgb(g, *w, *h);
        for t in &tracks {
            for o in t.iter().filter(|o| o.image == i) {
                cross(
                    &mut img,
                    (o.x[0], o.x[1]),
                    2,
                    if t.len() > 2 { GREEN } else { CYAN },
                );
            }
        }
        let path = dir.join(format!("{}.png", poses.frames[i].image));
        save(&img, &path)?;
        out.push(path);
    }
    let mut order: Vec<usize> = (0..tracks.len()).collect();
    order.sort_by_key(|&t| (std::cmp::Reverse(tracks[t].len()), t));
    let side = (2 * PATCH_HALF + 1) as u32;
    let cols = tracks.iter().map(|t| t.len()).max().unwrap_or(1) as u32;
    let rows = order.len().min(MOSAIC_TRACKS) as u32;
    let mut mosaic = RgbImage::new(cols * side, rows.max(1) * side);
    for (r, &t) in order.iter().take(MOSAIC_TRACKS).enumerate() {
        for (c, o) in tracks[t].iter().enumerate() {
            let (g, w, h) = &grays[o.image];
            for dy in -PATCH_HALF..=PATCH_HALF {
                for dx in -PATCH_HALF..=PATCH_HALF {
                    let (x, y) = (o.x[0].round() as i64 + dx, o.x[1].round() as i64 + dy);
                    let v = if x >= 0 && y >= 0 && x < *w as i64 && y < *h as i64 {
                        g[(y as u32 * w + x as u32) as usize]
                    } else {
                        0
                    };
                    mosaic.put_pixel(
                        c as u32 * side + (dx + PATCH_HALF) as u32,
                        r as u32 * side + (dy + PATCH_HALF) as u32,
                        image::Rgb([v, v, v]),
                    );
                }
            }
            let centre = (
                c as f64 * side as f64 + PATCH_HALF as f64 + (o.x[0] - o.x[0].round()),
                r as f64 * side as f64 + PATCH_HALF as f64 + (o.x[1] - o.x[1].round()),
            );
            cross(&mut mosaic, centre, 3, RED);
        }
    }
    let path = dir.join("longest_tracks.png");
    save(&mosaic, &path)?;
    out.push(path);
    Ok(out)
}

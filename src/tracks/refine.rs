//! Sub-pixel refinement of a track's positions by patch alignment.
//!
//! SIFT locates a feature at the extremum of a difference of Gaussians at the feature's own
//! scale, and that extremum moves with the viewpoint by a fraction of the scale: on the
//! rendered sample, with the ground-truth cameras, a third of the tracks containing a feature
//! larger than 8 px reproject worse than 1 px somewhere. Here each observation is aligned to
//! one reference observation of its track (the one of finest scale) by Lucas-Kanade (Baker &
//! Matthews 2004, forwards additive) with an affine warp and a gain and bias:
//!   r(x) = alpha I_t(t + A x) + beta - T(x),   T(x) = I_ref(p_ref + x),
//! over a square patch of the reference, minimised by Gauss-Newton over (t, A, alpha, beta),
//! A started from the SIFT scales and orientations. An observation whose aligned patch
//! correlates worse than `min_ncc` does not look like the reference: a wrong match, dropped
//! from the track. One the alignment cannot improve (a flat or clipped patch, no convergence, a
//! move beyond `max_shift_px`) is dropped too by default; with `keep_unimproved` it keeps its
//! SIFT position for the later geometric checks to judge (README, "Sequences from other labs",
//! for why the default drops them).

use nalgebra::{SMatrix, SVector};
use serde::{Deserialize, Serialize};

use crate::features::Keypoint;

/// Stop when the translation update is below this, px.
const CONVERGED_PX: f64 = 1e-2;
/// A translation update below this after the last iteration counts as converged too, px.
const STALLED_PX: f64 = 5e-2;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineOptions {
    pub enabled: bool,
    /// Half size of the reference patch, px: the reference keypoint's size times
    /// `patch_scale`, within [min_half_px, max_half_px].
    pub patch_scale: f64,
    pub min_half_px: f64,
    pub max_half_px: f64,
    pub iterations: usize,
    pub min_ncc: f64,
    pub max_shift_px: f64,
    /// Keep an observation the alignment cannot improve at its SIFT position (instead of
    /// dropping it).
    pub keep_unimproved: bool,
}

impl Default for RefineOptions {
    fn default() -> Self {
        RefineOptions {
            enabled: true,
            patch_scale: 1.0,
            min_half_px: 5.0,
            max_half_px: 12.0,
            iterations: 30,
            min_ncc: 0.85,
            max_shift_px: 6.0,
            keep_unimproved: false,
        }
    }
}

impl RefineOptions {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.patch_scale > 0.0 && self.patch_scale.is_finite()) {
            return Err("tracks.refine.patch_scale must be a positive number".into());
        }
        if !(self.min_half_px >= 1.0 && self.max_half_px >= self.min_half_px)
            || !self.max_half_px.is_finite()
        {
            return Err(
                "tracks.refine.min_half_px must be at least 1 and max_half_px at least min_half_px"
                    .into(),
            );
        }
        if self.iterations == 0 {
            return Err("tracks.refine.iterations must be at least 1".into());
        }
        if !(-1.0..=1.0).contains(&self.min_ncc) {
            return Err("tracks.refine.min_ncc must lie in [-1, 1] (a correlation)".into());
        }
        if !(self.max_shift_px > 0.0) {
            return Err("tracks.refine.max_shift_px must be positive".into());
        }
        Ok(())
    }
}

/// A grey image as floats in [0, 1], with its central-difference gradients, interleaved
/// (value, d/dx, d/dy) so that a bilinear sample reads neighbouring memory, not three arrays.
pub struct Image {
    pub width: usize,
    pub height: usize,
    px: Vec<[f32; 3]>,
}

impl Image {
    pub fn from_gray(width: usize, height: usize, bytes: &[u8]) -> Image {
        let value = |k: usize| bytes[k] as f32 / 255.0;
        let mut px: Vec<[f32; 3]> = (0..bytes.len()).map(|k| [value(k), 0.0, 0.0]).collect();
        for y in 1..height.saturating_sub(1) {
            for x in 1..width.saturating_sub(1) {
                let k = y * width + x;
                px[k][1] = 0.5 * (value(k + 1) - value(k - 1));
                px[k][2] = 0.5 * (value(k + width) - value(k - width));
            }
        }
        Image { width, height, px }
    }

    /// Whether [`Self::sample`] is defined at (x, y).
    #[inline(always)]
    fn inside(&self, x: f64, y: f64) -> bool {
        x >= 1.0 && y >= 1.0 && x < (self.width - 2) as f64 && y < (self.height - 2) as f64
    }

    /// Bilinear sample of the image and its gradient; `None` outside the image.
    #[inline(always)]
    fn sample(&self, x: f64, y: f64) -> Option<(f64, f64, f64)> {
        if !self.inside(x, y) {
            return None;
        }
        Some(self.sample_inside(x, y))
    }

    /// [`Self::sample`] where (x, y) is known to be inside.
    #[inline(always)]
    fn sample_inside(&self, x: f64, y: f64) -> (f64, f64, f64) {
        // Both are at least 1 here, so truncation is the floor (and needs no call).
        let (x0, y0) = (x as usize, y as usize);
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let k = y0 * self.width + x0;
        let (w00, w10, w01, w11) = (
            (1.0 - fx) * (1.0 - fy),
            fx * (1.0 - fy),
            (1.0 - fx) * fy,
            fx * fy,
        );
        let (a, b, c, d) = (
            self.px[k],
            self.px[k + 1],
            self.px[k + self.width],
            self.px[k + self.width + 1],
        );
        let bil = |i: usize| {
            w00 * a[i] as f64 + w10 * b[i] as f64 + w01 * c[i] as f64 + w11 * d[i] as f64
        };
        (bil(0), bil(1), bil(2))
    }

    /// Whether the affine image of the square patch of half size `half` about `centre`,
    /// (x, y) = centre + A (ox, oy), lies inside with a margin: a parallelogram is inside
    /// when its corners are, and the margin covers the rounding of the points between.
    fn patch_inside(&self, centre: (f64, f64), a: [f64; 4], half: f64) -> bool {
        const MARGIN: f64 = 1e-6;
        [(-half, -half), (half, -half), (-half, half), (half, half)]
            .iter()
            .all(|&(ox, oy)| {
                let x = centre.0 + a[0] * ox + a[1] * oy;
                let y = centre.1 + a[2] * ox + a[3] * oy;
                self.inside(x - MARGIN, y - MARGIN) && self.inside(x + MARGIN, y + MARGIN)
            })
    }
}

/// The initial affine map from reference patch offsets to target offsets: the scale ratio and
/// the rotation `rotation_deg` (OpenCV's keypoint angle is the orientation in image
/// coordinates, y down, in degrees, so the difference of two is the rotation between them).
fn initial_affine(reference: &Keypoint, target: &Keypoint, rotation_deg: f32) -> [f64; 4] {
    let s = (target.size / reference.size.max(1e-3)) as f64;
    let d = (rotation_deg as f64).to_radians();
    [s * d.cos(), -s * d.sin(), s * d.sin(), s * d.cos()]
}

/// Aligns with each candidate rotation (SIFT gives a point one keypoint per dominant
/// orientation, and which of them correspond is not known) and keeps the best correlation.
/// What the alignment of one observation gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Alignment {
    /// The refined position.
    Refined([f64; 2]),
    /// The alignment could not improve the SIFT position (kept as it is).
    Unimproved,
    /// The aligned patch does not look like the reference (a wrong match).
    Mismatch,
}

pub fn align_any(
    ref_img: &Image,
    reference: &Keypoint,
    tgt_img: &Image,
    target: &Keypoint,
    rotations_deg: &[f32],
    o: &RefineOptions,
) -> Alignment {
    let mut best: Option<([f64; 2], f64)> = None;
    let mut unimproved = false;
    for &r in rotations_deg {
        match align_with(ref_img, reference, tgt_img, target, r, o) {
            Some((p, ncc)) if ncc >= o.min_ncc => {
                if best.is_none_or(|b| ncc > b.1) {
                    best = Some((p, ncc));
                }
                if ncc > 0.97 {
                    break;
                }
            }
            Some(_) => {}
            None => unimproved = true,
        }
    }
    match best {
        Some((p, _)) => Alignment::Refined(p),
        None if unimproved => Alignment::Unimproved,
        None => Alignment::Mismatch,
    }
}

crate::util::simd::wide_kernel!(
    /// Aligns the patch of `reference` (in `ref_img`) to `target` (in `tgt_img`); returns the
    /// refined target position and the patches' correlation, or `None` where the alignment
    /// cannot be done or does not converge. Built for the CPU's vector width
    /// ([`crate::util::simd`]).
    fn align_with(
        ref_img: &Image,
        reference: &Keypoint,
        tgt_img: &Image,
        target: &Keypoint,
        rotation_deg: f32,
        o: &RefineOptions,
    ) -> Option<([f64; 2], f64)> = align_with_body
);

#[inline(always)]
fn align_with_body(
    ref_img: &Image,
    reference: &Keypoint,
    tgt_img: &Image,
    target: &Keypoint,
    rotation_deg: f32,
    o: &RefineOptions,
) -> Option<([f64; 2], f64)> {
    let half = (reference.size as f64 * o.patch_scale)
        .clamp(o.min_half_px, o.max_half_px)
        .round() as i32;
    let (rx, ry) = (reference.x as f64, reference.y as f64);
    let mut offsets = Vec::with_capacity(((2 * half + 1) * (2 * half + 1)) as usize);
    let mut template = Vec::with_capacity(offsets.capacity());
    for dy in -half..=half {
        for dx in -half..=half {
            let (ox, oy) = (dx as f64, dy as f64);
            let (v, _, _) = ref_img.sample(rx + ox, ry + oy)?;
            offsets.push((ox, oy));
            template.push(v);
        }
    }
    let n = template.len() as f64;
    let tmean = template.iter().sum::<f64>() / n;
    let tvar = template.iter().map(|v| (v - tmean).powi(2)).sum::<f64>() / n;
    if tvar < 1e-5 {
        return None; // A flat patch cannot be aligned.
    }
    let a0 = initial_affine(reference, target, rotation_deg);
    // p = (tx, ty, a11, a12, a21, a22, alpha, beta)
    let mut p = SVector::<f64, 8>::from_row_slice(&[
        target.x as f64,
        target.y as f64,
        a0[0],
        a0[1],
        a0[2],
        a0[3],
        1.0,
        0.0,
    ]);
    let start = (p[0], p[1]);
    let mut converged = false;
    let mut last_step = f64::INFINITY;
    for _ in 0..o.iterations {
        // J^T J's upper triangle, packed row by row, and J^T r, as plain arrays (the loops
        // unroll into vector code), mirrored into the matrix after the patch.
        let mut upper = [0.0f64; 36];
        let mut jtr_acc = [0.0f64; 8];
        // One bounds check for the whole patch where it is well inside (the same samples).
        let inside = tgt_img.patch_inside((p[0], p[1]), [p[2], p[3], p[4], p[5]], half as f64);
        for (k, &(ox, oy)) in offsets.iter().enumerate() {
            let wx = p[0] + p[2] * ox + p[3] * oy;
            let wy = p[1] + p[4] * ox + p[5] * oy;
            let (i, gx, gy) = if inside {
                tgt_img.sample_inside(wx, wy)
            } else {
                tgt_img.sample(wx, wy)?
            };
            let r = p[6] * i + p[7] - template[k];
            let (ax, ay) = (p[6] * gx, p[6] * gy);
            let j = [ax, ay, ax * ox, ax * oy, ay * ox, ay * oy, i, 1.0];
            let mut at = 0;
            for a in 0..8 {
                for b in a..8 {
                    upper[at] += j[a] * j[b];
                    at += 1;
                }
                jtr_acc[a] += j[a] * r;
            }
        }
        let mut jtj = SMatrix::<f64, 8, 8>::zeros();
        let mut at = 0;
        for a in 0..8 {
            for b in a..8 {
                jtj[(a, b)] = upper[at];
                jtj[(b, a)] = upper[at];
                at += 1;
            }
        }
        let jtr = SVector::<f64, 8>::from_row_slice(&jtr_acc);
        for d in 0..8 {
            jtj[(d, d)] *= 1.0 + 1e-6;
        }
        let step = jtj.cholesky()?.solve(&jtr);
        p -= step;
        if ((p[0] - start.0).powi(2) + (p[1] - start.1).powi(2)).sqrt() > o.max_shift_px {
            return None;
        }
        last_step = (step[0] * step[0] + step[1] * step[1]).sqrt();
        if last_step < CONVERGED_PX {
            converged = true;
            break;
        }
    }
    // Noise can leave the last steps dithering by a few hundredths of a pixel.
    converged |= last_step < STALLED_PX;
    if !converged {
        return None;
    }
    // Zero-mean normalised cross-correlation of the aligned patches.
    let mut warped = Vec::with_capacity(offsets.len());
    for &(ox, oy) in &offsets {
        let (i, _, _) =
            tgt_img.sample(p[0] + p[2] * ox + p[3] * oy, p[1] + p[4] * ox + p[5] * oy)?;
        warped.push(i);
    }
    let wmean = warped.iter().sum::<f64>() / n;
    let cov: f64 = warped
        .iter()
        .zip(&template)
        .map(|(w, t)| (w - wmean) * (t - tmean))
        .sum::<f64>()
        / n;
    let wvar = warped.iter().map(|w| (w - wmean).powi(2)).sum::<f64>() / n;
    let ncc = cov / (wvar * tvar).sqrt().max(1e-12);
    Some(([p[0], p[1]], ncc))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth texture moved by (2.4, 1.2) px is aligned to that move, and the AVX2 build of
    /// the alignment gives the baseline build's bits (where the CPU has AVX2 and FMA).
    #[test]
    fn a_moved_patch_is_aligned_and_the_wide_build_gives_the_baseline_bits() {
        let (w, h) = (80usize, 80usize);
        let texture = |x: f64, y: f64| {
            let v = 0.5 + 0.2 * (0.31 * x).sin() * (0.23 * y).cos() + 0.15 * (0.17 * (x + y)).sin();
            (255.0 * v).round().clamp(0.0, 255.0) as u8
        };
        let (dx, dy) = (2.4, 1.2);
        let reference: Vec<u8> = (0..w * h)
            .map(|k| texture((k % w) as f64, (k / w) as f64))
            .collect();
        let moved: Vec<u8> = (0..w * h)
            .map(|k| texture((k % w) as f64 - dx, (k / w) as f64 - dy))
            .collect();
        let (ref_img, tgt_img) = (
            Image::from_gray(w, h, &reference),
            Image::from_gray(w, h, &moved),
        );
        let kp = |x: f32, y: f32| crate::features::Keypoint {
            x,
            y,
            size: 4.0,
            angle: 0.0,
            response: 1.0,
        };
        let (r, t) = (kp(40.0, 40.0), kp(42.0, 41.0));
        let o = RefineOptions::default();
        let wide = align_with(&ref_img, &r, &tgt_img, &t, 0.0, &o);
        assert_eq!(wide, align_with_body(&ref_img, &r, &tgt_img, &t, 0.0, &o));
        let (p, ncc) = wide.expect("the patch aligns");
        assert!(
            (p[0] - 42.4).abs() < 0.05 && (p[1] - 41.2).abs() < 0.05,
            "{p:?}"
        );
        assert!(ncc > 0.99, "{ncc}");
    }
}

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
//! A started from the SIFT scales and orientations. The normal equations are summed row by
//! row of the patch, 25 products a pixel instead of 44 ([`WarpedPatch::normal_equations`]),
//! and the target is interpolated in single precision, as its pixels are stored. An
//! observation whose aligned patch correlates worse than `min_ncc` does not look like the
//! reference: a wrong match, dropped from the track. One the alignment cannot improve (a
//! flat or clipped patch, no convergence, a move beyond `max_shift_px`) is dropped too by
//! default; with `keep_unimproved` it keeps its SIFT position for the later geometric checks
//! to judge (README, "Sequences from other labs", for why the default drops them).
//!
//! Matched resolution. Two views of a patch at scales s apart do not differ by the warp
//! alone: the view that sees it larger resolves detail the other averages away. With images
//! of blur sigma (a Gaussian's, px), the warped target carries sigma / s of blur in the
//! reference's pixels against the reference's sigma, and where the patch has sharp edges
//! (print, object contours) the alignment fits that difference with the warp and moves the
//! centre. So the sharper view is blurred first, by sigma sqrt(s^2 - 1) in its own pixels
//! (variances add; the warp scales them by s^2), s from the SIFT sizes: both then carry the
//! same blur. On a rendered plane with the lab scene's texture, seen at 1.4 times the
//! reference's scale (SIFT's keypoints, 4 x 4 rays a pixel), the error per axis goes from
//! 0.146 to 0.110 px with 0.4 px of optical blur (sigma about 0.5 px with the pixel's box),
//! and with 1.0 px of blur from 0.237 to 0.068 px, but only with sigma right: 0.184 px with
//! 0.5 px assumed, 0.113 with 1.4. So sigma can be estimated from the tracks
//! ([`crate::tracks::estimate_image_blur`]). Off by default (`image_blur_px = 0`): it places
//! the sample's observations better at every scale ratio, but on the rendered sequences its
//! standard deviations shrink more than its errors, and on a scene without a chessboard its
//! focal error is larger (README, "Benchmarks").

use nalgebra::{SMatrix, SVector};
use serde::{Deserialize, Serialize};

use crate::features::Keypoint;

/// Stop when the translation update is below this, px.
const CONVERGED_PX: f64 = 1e-2;
/// A translation update below this after the last iteration counts as converged too, px.
const STALLED_PX: f64 = 5e-2;
/// A typical image's blur, px: the pixel's own box (sigma 1/sqrt 12 = 0.29) and a lens near
/// its best focus; SIFT makes the same assumption of its input (Lowe 2004, 0.5).
pub const IMAGE_BLUR_PX: f64 = 0.5;
/// Beyond this an assumed blur is not a focused camera's.
pub const MAX_IMAGE_BLUR_PX: f64 = 3.0;
/// A matching blur below this is not applied (its kernel would be a delta), px.
const MIN_MATCHING_BLUR_PX: f64 = 0.05;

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
    /// The blur every image is taken to have, px (a Gaussian's sigma): the sharper of the two
    /// patches is blurred to the other's resolution before they are aligned (module docs). 0
    /// (the default: measured, not adopted, README "Benchmarks") aligns the images as they
    /// are. Used as it is where `estimate_image_blur` is false or too few observations see
    /// their reference at a different scale.
    pub image_blur_px: f64,
    /// Estimate the images' blur from the tracks before refining (the blur under which
    /// patches seen at different scales correlate best; [`crate::tracks::estimate_image_blur`]).
    pub estimate_image_blur: bool,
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
            image_blur_px: 0.0,
            estimate_image_blur: false,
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
        if !(0.0..=MAX_IMAGE_BLUR_PX).contains(&self.image_blur_px) {
            return Err(format!(
                "tracks.refine.image_blur_px must lie in [0, {MAX_IMAGE_BLUR_PX}] (px; 0: off)"
            ));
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

    /// The window of `radius` px about `centre`, its values blurred by a Gaussian of `sigma`
    /// px ([`gaussian_kernel`], separable, the image's own pixels read beyond the window's
    /// edge so that only the image's border is clamped) and its gradients recomputed, with
    /// the window's origin in this image's pixels.
    fn blurred_window(
        &self,
        centre: (f64, f64),
        radius: f64,
        sigma: f64,
    ) -> (Image, (usize, usize)) {
        let clamp = |v: f64, hi: usize| (v.max(0.0) as usize).min(hi);
        let (x0, y0) = (
            clamp((centre.0 - radius).floor(), self.width),
            clamp((centre.1 - radius).floor(), self.height),
        );
        let (x1, y1) = (
            clamp((centre.0 + radius).ceil() + 2.0, self.width),
            clamp((centre.1 + radius).ceil() + 2.0, self.height),
        );
        let (w, h) = (x1.saturating_sub(x0), y1.saturating_sub(y0));
        let kernel: Vec<f32> = gaussian_kernel(sigma).iter().map(|&k| k as f32).collect();
        let kr = kernel.len() / 2;
        // The source with the kernel's reach on every side, clamped at the image's border.
        let (sw, sh) = (w + 2 * kr, h + 2 * kr);
        let mut source = vec![0.0f32; sw * sh];
        for r in 0..sh {
            let y = (y0 as i64 + r as i64 - kr as i64).clamp(0, self.height as i64 - 1) as usize;
            let row = &self.px[y * self.width..(y + 1) * self.width];
            for (c, v) in source[r * sw..(r + 1) * sw].iter_mut().enumerate() {
                let x = (x0 as i64 + c as i64 - kr as i64).clamp(0, self.width as i64 - 1);
                *v = row[x as usize][0];
            }
        }
        // Rows first over the window's height plus the kernel's reach, then columns.
        let mut horizontal = vec![0.0f32; sh * w];
        for r in 0..sh {
            let src = &source[r * sw..(r + 1) * sw];
            for (c, out) in horizontal[r * w..(r + 1) * w].iter_mut().enumerate() {
                *out = kernel
                    .iter()
                    .zip(&src[c..c + kernel.len()])
                    .map(|(k, v)| k * v)
                    .sum();
            }
        }
        let mut px = vec![[0.0f32; 3]; w * h];
        for r in 0..h {
            for c in 0..w {
                px[r * w + c][0] = kernel
                    .iter()
                    .enumerate()
                    .map(|(j, k)| k * horizontal[(r + j) * w + c])
                    .sum();
            }
        }
        for y in 1..h.saturating_sub(1) {
            for x in 1..w.saturating_sub(1) {
                let k = y * w + x;
                px[k][1] = 0.5 * (px[k + 1][0] - px[k - 1][0]);
                px[k][2] = 0.5 * (px[k + w][0] - px[k - w][0]);
            }
        }
        (
            Image {
                width: w,
                height: h,
                px,
            },
            (x0, y0),
        )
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
        // In single precision, as the pixels are: 1e-7 of a grey level's range, against the
        // alignment's 1e-2 px steps.
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        // Each corner's (value, d/dx, d/dy) read as four floats (the fourth belongs to the
        // next pixel and is not used), so the interpolation is three vector operations a row.
        // The last corner's fourth float exists: x0 + 1 is at most width - 2 (`inside`).
        let flat = self.px.as_flattened();
        let k = 3 * (y0 * self.width + x0);
        let corner = |at: usize| -> [f32; 4] {
            let c = &flat[at..at + 4];
            [c[0], c[1], c[2], c[3]]
        };
        let lerp = |a: [f32; 4], b: [f32; 4], t: f32| -> [f32; 4] {
            std::array::from_fn(|l| a[l] + t * (b[l] - a[l]))
        };
        let below = k + 3 * self.width;
        let v = lerp(
            lerp(corner(k), corner(k + 3), fx),
            lerp(corner(below), corner(below + 3), fx),
            fy,
        );
        (v[0] as f64, v[1] as f64, v[2] as f64)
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

/// A normalised sampled Gaussian whose variance is sigma^2 (its width chosen by bisection):
/// sampled at whole pixels with the nominal width, a Gaussian of sigma below about 0.7 px has
/// a smaller variance than sigma^2 (0.21 px^2 at sigma 0.5), and below 0.4 px it is all but a
/// delta, while the blur to match is set by its variance (variances add).
fn gaussian_kernel(sigma: f64) -> Vec<f64> {
    let sampled = |width: f64| -> Vec<f64> {
        let radius = (3.0 * width).ceil().max(1.0) as i64;
        let k: Vec<f64> = (-radius..=radius)
            .map(|i| (-((i * i) as f64) / (2.0 * width * width)).exp())
            .collect();
        let sum: f64 = k.iter().sum();
        k.iter().map(|v| v / sum).collect()
    };
    let variance = |k: &[f64]| {
        let r = (k.len() / 2) as f64;
        k.iter()
            .enumerate()
            .map(|(i, v)| v * (i as f64 - r).powi(2))
            .sum::<f64>()
    };
    // From 0.7 px on, the sampled Gaussian's variance is sigma^2 within 0.5 % (0.2 % at 0.7 px).
    if sigma >= 0.7 {
        return sampled(sigma);
    }
    let target = sigma * sigma;
    let (mut lo, mut hi) = (1e-3, 1.0);
    for _ in 0..30 {
        let mid = 0.5 * (lo + hi);
        if variance(&sampled(mid)) < target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    sampled(0.5 * (lo + hi))
}

/// Half size of the reference patch, px.
fn patch_half(reference: &Keypoint, o: &RefineOptions) -> i32 {
    (reference.size as f64 * o.patch_scale)
        .clamp(o.min_half_px, o.max_half_px)
        .round() as i32
}

/// The initial affine map from reference patch offsets to target offsets: the scale ratio and
/// the rotation `rotation_deg` (OpenCV's keypoint angle is the orientation in image
/// coordinates, y down, in degrees, so the difference of two is the rotation between them).
fn initial_affine(reference: &Keypoint, target: &Keypoint, rotation_deg: f32) -> [f64; 4] {
    let s = (target.size / reference.size.max(1e-3)) as f64;
    let d = (rotation_deg as f64).to_radians();
    [s * d.cos(), -s * d.sin(), s * d.sin(), s * d.cos()]
}

/// What the alignment of one observation gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Alignment {
    /// The refined position, and the aligned patches' correlation as the images are and at
    /// matched resolution (the same where no blur was needed).
    Refined {
        position: [f64; 2],
        ncc: f64,
        matched_ncc: f64,
    },
    /// The alignment could not improve the SIFT position (kept as it is).
    Unimproved,
    /// The aligned patch does not look like the reference (a wrong match).
    Mismatch,
}

/// Aligns with each candidate rotation (SIFT gives a point one keypoint per dominant
/// orientation, and which of them correspond is not known) and keeps the best correlation.
pub fn align_any(
    ref_img: &Image,
    reference: &Keypoint,
    tgt_img: &Image,
    target: &Keypoint,
    rotations_deg: &[f32],
    o: &RefineOptions,
) -> Alignment {
    // Matched resolution: the view that sees the patch larger (scale ratio s from the SIFT
    // sizes, as the start of A) resolves detail the other cannot; blurred by
    // image_blur_px * sqrt(s^2 - 1) in its own pixels, it has the other's blur once warped
    // (Gaussian variances add; the warp scales them by s^2), so the two patches differ by the
    // motion alone (module docs for the figures).
    let s = (target.size / reference.size.max(1e-3)) as f64;
    let blur = |ratio: f64| o.image_blur_px * (ratio * ratio - 1.0).max(0.0).sqrt();
    let (sigma_target, sigma_reference) = (blur(s), blur(1.0 / s.max(1e-3)));
    let half = patch_half(reference, o);
    let window = |img: &Image, kp: &Keypoint, radius: f64, sigma: f64| {
        (sigma >= MIN_MATCHING_BLUR_PX)
            .then(|| img.blurred_window((kp.x as f64, kp.y as f64), radius, sigma))
    };
    let moved = |kp: &Keypoint, origin: (usize, usize)| Keypoint {
        x: kp.x - origin.0 as f32,
        y: kp.y - origin.1 as f32,
        ..*kp
    };
    // The reference patch and, for the target, its warped image (at most s sqrt 2 times the
    // half size with a rotation) anywhere within max_shift_px of the start.
    let ref_window = window(ref_img, reference, half as f64 + 2.0, sigma_reference);
    let tgt_window = window(
        tgt_img,
        target,
        half as f64 * s.max(1.0) * std::f64::consts::SQRT_2 + o.max_shift_px + 2.0,
        sigma_target,
    );
    let (ref_view, ref_origin) = match &ref_window {
        Some((img, origin)) => (img, *origin),
        None => (ref_img, (0, 0)),
    };
    let (tgt_view, tgt_origin) = match &tgt_window {
        Some((img, origin)) => (img, *origin),
        None => (tgt_img, (0, 0)),
    };
    let (moved_reference, moved_target) = (moved(reference, ref_origin), moved(target, tgt_origin));
    // Whether the observation is the reference's point is judged on the images as they are:
    // the matching blur makes every pair of patches more alike, wrong ones too. So where a
    // patch was blurred the correlation is taken again against the reference's own patch.
    let plain_template = if ref_window.is_some() || tgt_window.is_some() {
        match reference_patch(ref_img, (reference.x as f64, reference.y as f64), half) {
            Some(t) => Some(t),
            None => return Alignment::Unimproved,
        }
    } else {
        None
    };
    // (position, correlation as the images are, correlation at matched resolution)
    let mut best: Option<([f64; 2], f64, f64)> = None;
    let mut unimproved = false;
    for &r in rotations_deg {
        let Some((map, matched_ncc)) =
            align_with(ref_view, &moved_reference, tgt_view, &moved_target, r, o)
        else {
            unimproved = true;
            continue;
        };
        let (dx, dy) = (tgt_origin.0 as f64, tgt_origin.1 as f64);
        let map = [map[0] + dx, map[1] + dy, map[2], map[3], map[4], map[5]];
        let ncc = match &plain_template {
            Some(template) => match correlation(template, tgt_img, map, half) {
                Some(ncc) => ncc,
                None => {
                    unimproved = true;
                    continue;
                }
            },
            None => matched_ncc,
        };
        if ncc >= o.min_ncc {
            if best.is_none_or(|b| ncc > b.1) {
                best = Some(([map[0], map[1]], ncc, matched_ncc));
            }
            if ncc > 0.97 {
                break;
            }
        }
    }
    match best {
        Some((position, ncc, matched_ncc)) => Alignment::Refined {
            position,
            ncc,
            matched_ncc,
        },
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
    ) -> Option<([f64; 6], f64)> = align_with_body
);

#[inline(always)]
fn align_with_body(
    ref_img: &Image,
    reference: &Keypoint,
    tgt_img: &Image,
    target: &Keypoint,
    rotation_deg: f32,
    o: &RefineOptions,
) -> Option<([f64; 6], f64)> {
    let half = patch_half(reference, o);
    let (rx, ry) = (reference.x as f64, reference.y as f64);
    let template = reference_patch(ref_img, (rx, ry), half)?;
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
    let mut patch = WarpedPatch::new(half);
    for _ in 0..o.iterations {
        patch.sample(tgt_img, &p, &template)?;
        let (upper, jtr_acc) = patch.normal_equations();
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
    let map = [p[0], p[1], p[2], p[3], p[4], p[5]];
    let ncc = correlation(&template, tgt_img, map, half)?;
    Some((map, ncc))
}

/// Lanes of the normal equations' sums: each lane adds every `LANES`-th pixel of a row, so
/// the sums vectorise without reordering any one of them (the baseline and wide builds agree
/// bit for bit).
const LANES: usize = 4;
type Lane = [f64; LANES];

#[inline(always)]
fn lane(v: &[f64]) -> Lane {
    std::array::from_fn(|l| v[l])
}

#[inline(always)]
fn mul(a: Lane, b: Lane) -> Lane {
    std::array::from_fn(|l| a[l] * b[l])
}

#[inline(always)]
fn add(a: Lane, b: Lane) -> Lane {
    std::array::from_fn(|l| a[l] + b[l])
}

/// The target's patch under the current warp, one Gauss-Newton iteration's worth: per pixel
/// the gain-scaled gradient (a_x, a_y) = alpha grad I_t, the warped intensity i and the
/// residual r = alpha i + beta - T, row by row, each row padded with zeros to a whole number
/// of lanes (a padded pixel adds nothing to any sum).
struct WarpedPatch {
    half: i32,
    /// Row length with its padding.
    stride: usize,
    ax: Vec<f64>,
    ay: Vec<f64>,
    i: Vec<f64>,
    r: Vec<f64>,
    /// The column offsets o_x of one row (0 in the padding).
    ox: Vec<f64>,
}

impl WarpedPatch {
    fn new(half: i32) -> WarpedPatch {
        let side = (2 * half + 1) as usize;
        let stride = side.div_ceil(LANES) * LANES;
        let mut ox = vec![0.0; stride];
        for (c, v) in ox.iter_mut().take(side).enumerate() {
            *v = c as f64 - half as f64;
        }
        let zeros = vec![0.0; stride * side];
        WarpedPatch {
            half,
            stride,
            ax: zeros.clone(),
            ay: zeros.clone(),
            i: zeros.clone(),
            r: zeros,
            ox,
        }
    }

    /// Samples the target under p = (t, A, alpha, beta) against `template` (row by row);
    /// `None` where the warped patch leaves the image.
    #[inline(always)]
    fn sample(&mut self, tgt_img: &Image, p: &SVector<f64, 8>, template: &[f64]) -> Option<()> {
        let half = self.half;
        let side = (2 * half + 1) as usize;
        // One bounds check for the whole patch where it is well inside (the same samples).
        let inside = tgt_img.patch_inside((p[0], p[1]), [p[2], p[3], p[4], p[5]], half as f64);
        for row in 0..side {
            let oy = row as f64 - half as f64;
            for col in 0..side {
                let ox = col as f64 - half as f64;
                let wx = p[0] + p[2] * ox + p[3] * oy;
                let wy = p[1] + p[4] * ox + p[5] * oy;
                let (i, gx, gy) = if inside {
                    tgt_img.sample_inside(wx, wy)
                } else {
                    tgt_img.sample(wx, wy)?
                };
                let k = row * self.stride + col;
                self.ax[k] = p[6] * gx;
                self.ay[k] = p[6] * gy;
                self.i[k] = i;
                self.r[k] = p[6] * i + p[7] - template[row * side + col];
            }
        }
        Some(())
    }

    /// J^T J's upper triangle (packed row by row) and J^T r, the Jacobian's row of a pixel at
    /// offset (o_x, o_y) being (a_x, a_y, a_x o_x, a_x o_y, a_y o_x, a_y o_y, i, 1). Along a
    /// row o_y is constant, so each of the 44 sums is o_y^k times one of 25 row sums over
    /// products of a_x, a_y, i, r and o_x^m (m <= 2): 25 multiply-adds a pixel instead of 44.
    #[inline(always)]
    fn normal_equations(&self) -> ([f64; 36], [f64; 8]) {
        let half = self.half;
        let side = (2 * half + 1) as usize;
        let mut upper = [0.0f64; 36];
        let mut jtr = [0.0f64; 8];
        for row in 0..side {
            let oy = row as f64 - half as f64;
            let base = row * self.stride;
            // Lane sums of the row: xx, xy, yy times o_x^0..2 (9); a_x i, a_y i, a_x, a_y,
            // a_x r, a_y r times o_x^0..1 (12); i^2, i, i r, r (4).
            let mut acc = [[0.0f64; LANES]; 25];
            let row = base..base + self.stride;
            let lanes = self.ax[row.clone()]
                .chunks_exact(LANES)
                .zip(self.ay[row.clone()].chunks_exact(LANES))
                .zip(self.i[row.clone()].chunks_exact(LANES))
                .zip(self.r[row].chunks_exact(LANES))
                .zip(self.ox.chunks_exact(LANES));
            for ((((ax, ay), i), r), ox) in lanes {
                let (ax, ay, i, r, ox) = (lane(ax), lane(ay), lane(i), lane(r), lane(ox));
                let (xx, xy, yy) = (mul(ax, ax), mul(ax, ay), mul(ay, ay));
                let (xi, yi, xr, yr) = (mul(ax, i), mul(ay, i), mul(ax, r), mul(ay, r));
                let (xxo, xyo, yyo) = (mul(xx, ox), mul(xy, ox), mul(yy, ox));
                let terms = [
                    xx,
                    xxo,
                    mul(xxo, ox),
                    xy,
                    xyo,
                    mul(xyo, ox),
                    yy,
                    yyo,
                    mul(yyo, ox),
                    xi,
                    mul(xi, ox),
                    yi,
                    mul(yi, ox),
                    ax,
                    mul(ax, ox),
                    ay,
                    mul(ay, ox),
                    xr,
                    mul(xr, ox),
                    yr,
                    mul(yr, ox),
                    mul(i, i),
                    i,
                    mul(i, r),
                    r,
                ];
                for (a, t) in acc.iter_mut().zip(terms) {
                    *a = add(*a, t);
                }
            }
            let s: [f64; 25] = std::array::from_fn(|m| {
                let a = &acc[m];
                (a[0] + a[1]) + (a[2] + a[3])
            });
            let [xx0, xx1, xx2, xy0, xy1, xy2, yy0, yy1, yy2, rest @ ..] = s;
            let [xi0, xi1, yi0, yi1, x0, x1, y0, y1, rest @ ..] = rest;
            let [xr0, xr1, yr0, yr1, ii, i0, ir, r0] = rest;
            let oy2 = oy * oy;
            let row_upper = [
                // (0, 0..8)
                xx0,
                xy0,
                xx1,
                oy * xx0,
                xy1,
                oy * xy0,
                xi0,
                x0,
                // (1, 1..8)
                yy0,
                xy1,
                oy * xy0,
                yy1,
                oy * yy0,
                yi0,
                y0,
                // (2, 2..8)
                xx2,
                oy * xx1,
                xy2,
                oy * xy1,
                xi1,
                x1,
                // (3, 3..8)
                oy2 * xx0,
                oy * xy1,
                oy2 * xy0,
                oy * xi0,
                oy * x0,
                // (4, 4..8)
                yy2,
                oy * yy1,
                yi1,
                y1,
                // (5, 5..8)
                oy2 * yy0,
                oy * yi0,
                oy * y0,
                // (6, 6..8)
                ii,
                i0,
                // (7, 7)
                side as f64,
            ];
            for (u, v) in upper.iter_mut().zip(row_upper) {
                *u += v;
            }
            let row_jtr = [xr0, yr0, xr1, oy * xr0, yr1, oy * yr0, ir, r0];
            for (u, v) in jtr.iter_mut().zip(row_jtr) {
                *u += v;
            }
        }
        (upper, jtr)
    }
}

/// The reference's patch of half size `half` about `centre`, row by row (the order
/// [`correlation`] reads it in); `None` where it leaves the image.
fn reference_patch(ref_img: &Image, centre: (f64, f64), half: i32) -> Option<Vec<f64>> {
    let mut template = Vec::with_capacity(((2 * half + 1) * (2 * half + 1)) as usize);
    for dy in -half..=half {
        for dx in -half..=half {
            template.push(
                ref_img
                    .sample(centre.0 + dx as f64, centre.1 + dy as f64)?
                    .0,
            );
        }
    }
    Some(template)
}

/// Zero-mean normalised cross-correlation of `template` (the reference's patch of half size
/// `half`, row by row) with the target's patch under `map` (t, A: x' = t + A x); `None` where
/// the warped patch leaves the image.
fn correlation(template: &[f64], tgt_img: &Image, map: [f64; 6], half: i32) -> Option<f64> {
    let mut warped = Vec::with_capacity(template.len());
    for dy in -half..=half {
        for dx in -half..=half {
            let (ox, oy) = (dx as f64, dy as f64);
            let (i, _, _) = tgt_img.sample(
                map[0] + map[2] * ox + map[3] * oy,
                map[1] + map[4] * ox + map[5] * oy,
            )?;
            warped.push(i);
        }
    }
    let n = template.len() as f64;
    let tmean = template.iter().sum::<f64>() / n;
    let tvar = template.iter().map(|v| (v - tmean).powi(2)).sum::<f64>() / n;
    let wmean = warped.iter().sum::<f64>() / n;
    let cov: f64 = warped
        .iter()
        .zip(template)
        .map(|(w, t)| (w - wmean) * (t - tmean))
        .sum::<f64>()
        / n;
    let wvar = warped.iter().map(|w| (w - wmean).powi(2)).sum::<f64>() / n;
    Some(cov / (wvar * tvar).sqrt().max(1e-12))
}

#[cfg(test)]
mod tests {
    use super::*;
    /// The row-factored normal equations are the per-pixel sums of J^T J and J^T r, with J's
    /// row (a_x, a_y, a_x o_x, a_x o_y, a_y o_x, a_y o_y, i, 1), on a patch whose rows are
    /// not a whole number of lanes (half size 5: 11 pixels a row, padded to 12).
    #[test]
    fn the_row_factored_normal_equations_are_the_per_pixel_sums() {
        let half = 5;
        let mut patch = WarpedPatch::new(half);
        let side = (2 * half + 1) as usize;
        let value = |row: usize, col: usize, salt: f64| ((row * 31 + col * 17) as f64 * salt).sin();
        for row in 0..side {
            for col in 0..side {
                let k = row * patch.stride + col;
                patch.ax[k] = value(row, col, 0.37);
                patch.ay[k] = value(row, col, 0.53);
                patch.i[k] = 0.5 + 0.4 * value(row, col, 0.71);
                patch.r[k] = 0.1 * value(row, col, 0.29);
            }
        }
        let (mut upper, mut jtr) = ([0.0f64; 36], [0.0f64; 8]);
        for row in 0..side {
            for col in 0..side {
                let k = row * patch.stride + col;
                let (ox, oy) = (col as f64 - half as f64, row as f64 - half as f64);
                let (ax, ay, i, r) = (patch.ax[k], patch.ay[k], patch.i[k], patch.r[k]);
                let j = [ax, ay, ax * ox, ax * oy, ay * ox, ay * oy, i, 1.0];
                let mut at = 0;
                for a in 0..8 {
                    for b in a..8 {
                        upper[at] += j[a] * j[b];
                        at += 1;
                    }
                    jtr[a] += j[a] * r;
                }
            }
        }
        let (got_upper, got_jtr) = patch.normal_equations();
        for (g, e) in got_upper.iter().zip(&upper).chain(got_jtr.iter().zip(&jtr)) {
            assert!((g - e).abs() <= 1e-12 * (1.0 + e.abs()), "{g} against {e}");
        }
    }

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

    /// Sharp-edged discs seen at 1.5 times the reference's scale (rendered with 4 x 4 rays a
    /// pixel and 0.4 px of optical blur, about the 0.5 px assumed): aligned at matched
    /// resolution the positions are nearer the truth than aligned as the images are or under
    /// twice the blur, and where both views share the scale the matching changes nothing.
    #[test]
    fn a_magnified_view_is_aligned_at_the_reference_resolution() {
        use super::test_scene::{discs, hash, keypoint as kp};
        let (size, centre) = (140usize, 70.0);
        let scale = 1.5;
        let (ref_img, tgt_img) = (
            Image::from_gray(size, size, &discs(size, centre, 1.0, 0.4)),
            Image::from_gray(size, size, &discs(size, centre, scale, 0.4)),
        );
        let rms = |image_blur_px: f64, target: &Image, scale: f64| {
            let o = RefineOptions {
                image_blur_px,
                ..RefineOptions::default()
            };
            let (mut sum, mut n) = (0.0, 0usize);
            for gy in 0..11 {
                for gx in 0..11 {
                    let (rx, ry) = (
                        50.0 + 4.0 * gx as f64 + 0.37 * gy as f64,
                        50.0 + 4.0 * gy as f64 + 0.29 * gx as f64,
                    );
                    let (tx, ty) = (
                        centre + scale * (rx - centre),
                        centre + scale * (ry - centre),
                    );
                    let start = kp(
                        tx + 0.3 * hash(gx, gy, 5) - 0.15,
                        ty + 0.3 * hash(gx, gy, 6) - 0.15,
                        4.0 * scale,
                    );
                    if let Alignment::Refined { position: p, .. } =
                        align_any(&ref_img, &kp(rx, ry, 4.0), target, &start, &[0.0], &o)
                    {
                        sum += (p[0] - tx).powi(2) + (p[1] - ty).powi(2);
                        n += 1;
                    }
                }
            }
            assert!(n >= 100, "{n} of 121 aligned");
            (sum / (2 * n) as f64).sqrt()
        };
        let (matched, unmatched) = (
            rms(IMAGE_BLUR_PX, &tgt_img, scale),
            rms(0.0, &tgt_img, scale),
        );
        let overblurred = rms(2.0 * IMAGE_BLUR_PX, &tgt_img, scale);
        assert!(
            matched < 0.8 * unmatched && matched < 0.05 && overblurred > matched,
            "matched {matched:.4} px, unmatched {unmatched:.4} px, over-blurred {overblurred:.4} px"
        );
        let same = Image::from_gray(size, size, &discs(size, centre, 1.0, 0.4));
        assert_eq!(rms(IMAGE_BLUR_PX, &same, 1.0), rms(0.0, &same, 1.0));
    }
}

/// Rendered test images shared by the refinement's and the blur estimate's tests.
#[cfg(test)]
pub(crate) mod test_scene {
    /// An upright keypoint at (x, y) of SIFT size `size`.
    pub fn keypoint(x: f64, y: f64, size: f64) -> crate::features::Keypoint {
        crate::features::Keypoint {
            x: x as f32,
            y: y as f32,
            size: size as f32,
            angle: 0.0,
            response: 1.0,
        }
    }

    /// A hash of (i, j, k) in [0, 1).
    pub fn hash(i: i64, j: i64, k: u64) -> f64 {
        let mut h = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
            ^ k.wrapping_mul(0x1656_67B1_9E37_79F9);
        h ^= h >> 31;
        h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h ^= h >> 29;
        (h >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Sharp-edged discs of radius 0.7 to 2.2 units, dark or bright, one per 4-unit cell (and
    /// its neighbours' reaching in), on grey.
    fn texture(u: f64, v: f64) -> f64 {
        let (ci, cj) = ((u / 4.0).floor() as i64, (v / 4.0).floor() as i64);
        let mut value = 0.5;
        for i in ci - 1..=ci + 1 {
            for j in cj - 1..=cj + 1 {
                let (cx, cy) = (
                    4.0 * (i as f64 + hash(i, j, 1)),
                    4.0 * (j as f64 + hash(i, j, 2)),
                );
                let r = 0.7 + 1.5 * hash(i, j, 3);
                if (u - cx).powi(2) + (v - cy).powi(2) < r * r {
                    value = if hash(i, j, 4) < 0.5 { 0.15 } else { 0.85 };
                }
            }
        }
        value
    }

    /// The texture (one unit a pixel at scale 1) magnified by `scale` about `centre`, `size`
    /// px square, 4 x 4 rays a pixel, then a Gaussian optical blur of `blur` px; 8-bit.
    pub fn discs(size: usize, centre: f64, scale: f64, blur: f64) -> Vec<u8> {
        let (w, h) = (size, size);
        let mut img = vec![0.0f64; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0;
                for sy in 0..4 {
                    for sx in 0..4 {
                        let px = x as f64 + (sx as f64 + 0.5) / 4.0 - 0.5;
                        let py = y as f64 + (sy as f64 + 0.5) / 4.0 - 0.5;
                        acc += texture(
                            (px - centre) / scale + centre,
                            (py - centre) / scale + centre,
                        );
                    }
                }
                img[y * w + x] = acc / 16.0;
            }
        }
        let r = (4.0 * blur).ceil() as i64;
        let kernel: Vec<f64> = (-r..=r)
            .map(|i| (-((i * i) as f64) / (2.0 * blur * blur)).exp())
            .collect();
        let ksum: f64 = kernel.iter().sum();
        for pass in 0..2 {
            let mut out = vec![0.0; w * h];
            for y in 0..h {
                for x in 0..w {
                    let mut acc = 0.0;
                    for (j, k) in kernel.iter().enumerate() {
                        let d = j as i64 - r;
                        let (xx, yy) = if pass == 0 {
                            ((x as i64 + d).clamp(0, w as i64 - 1) as usize, y)
                        } else {
                            (x, (y as i64 + d).clamp(0, h as i64 - 1) as usize)
                        };
                        acc += k * img[yy * w + xx];
                    }
                    out[y * w + x] = acc / ksum;
                }
            }
            img = out;
        }
        img.iter().map(|v| (255.0 * v).round() as u8).collect()
    }
}

//! Descriptor matching with Lowe's ratio test and a mutual (cross) check.
//!
//! RootSIFT descriptors are unit vectors stored as bytes q = round(512 d'), so the similarity
//! of two of them is s = (q_a . q_b) / (|q_a| |q_b|) and |a - b|^2 = 2 - 2 s. The ratio test
//! keeps d1 < ratio * d2, i.e. 2 - 2 s1 < ratio^2 (2 - 2 s2); the mutual check keeps a match
//! only if it is also the best of its column.
//!
//! The dot products q_a . q_b are computed exactly, in integers (at most 128 * 255^2 < 2^24,
//! so exact in f32 as well), and turned into s by the same two f32 products on every path:
//! the matches do not depend on the SIMD width or the summation order, so a run gives the same
//! matches bit for bit on any x86-64 or other CPU. The kernel works over register tiles of MR
//! rows of A x NR rows of B, in three builds chosen at run time: AVX-512 VNNI (`vpdpbusd` on
//! byte quads, 64 multiply-adds an instruction, B's bytes offset by 128 to fit its signed
//! operand and the offset's share added back exactly), AVX2 (`vpmaddwd` on i16 pairs) and
//! plain loops. Each tile's similarities update the running best two of every row and the
//! best of every column at once, so the full |A| x |B| similarity matrix (144 MB at 6000 x
//! 6000) is never written. [`KdTreeMatcher`] (kiddo, exact k-d tree search) gives the same
//! matches and is kept for the benchmark that decided against it in 128-D.

use std::num::NonZero;

use crate::features::{ImageFeatures, DESCRIPTOR_LEN};

/// Rows of A in a register tile.
const MR: usize = 8;
/// Rows of B in a register tile (two AVX-512 vectors of i32).
const NR: usize = 32;
/// Pairs of descriptor components (the kernel multiplies i16 pairs into i32 lanes).
const KPAIRS: usize = DESCRIPTOR_LEN / 2;
/// Quads of descriptor components (AVX-512 VNNI multiplies u8 x i8 quads into i32 lanes).
const KQUADS: usize = DESCRIPTOR_LEN / 4;

/// Whether the CPU has AVX-512 VNNI (and BW): for [`tile_avx512`], its layouts and the
/// dispatch ([`kernel_name`]).
fn vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx512vnni") && is_x86_feature_detected!("avx512bw")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// RootSIFT descriptors of one image, laid out for the matching kernel.
#[derive(Debug, Clone)]
pub struct Descriptors {
    pub rows: usize,
    /// The bytes widened to i16, row-major, padded with zero rows to a multiple of MR.
    values: Vec<i16>,
    /// The same, packed for the B side of a tile: blocks of NR rows, in each block for every
    /// component pair k the NR rows' (q[2k], q[2k+1]); padded with zero rows to NR.
    packed: Vec<i16>,
    /// For AVX-512 VNNI (empty on CPUs without it): the bytes row-major as they are (A's side),
    /// each row's byte sum, and B's side packed as `packed` but by quads of components, each
    /// byte less 128 so that it fits an i8 ([`tile_avx512`]).
    bytes: Vec<u8>,
    byte_sums: Vec<i32>,
    packed_quads: Vec<i8>,
    /// 1 / |q| per row, 0 on padding rows.
    inv_norm: Vec<f32>,
    /// 0 on real rows, -inf on padding rows (added to a similarity, it can never win).
    bias: Vec<f32>,
}

fn padded(n: usize, to: usize) -> usize {
    n.div_ceil(to).max(1) * to
}

impl Descriptors {
    pub fn from_features(f: &ImageFeatures) -> Descriptors {
        let rows = f.len();
        let pad = padded(rows, MR).max(padded(rows, NR));
        let mut values = vec![0i16; pad * DESCRIPTOR_LEN];
        let mut inv_norm = vec![0.0f32; pad];
        let mut bias = vec![f32::NEG_INFINITY; pad];
        for i in 0..rows {
            let d = f.descriptor(i);
            let sq: u32 = d.iter().map(|&v| v as u32 * v as u32).sum();
            inv_norm[i] = 1.0 / (sq as f32).sqrt().max(f32::MIN_POSITIVE);
            bias[i] = 0.0;
            for (k, &v) in d.iter().enumerate() {
                values[i * DESCRIPTOR_LEN + k] = v as i16;
            }
        }
        let nb = padded(rows, NR);
        let mut packed = vec![0i16; nb * DESCRIPTOR_LEN];
        for j in 0..rows {
            let (block, c) = (j / NR, j % NR);
            for k in 0..KPAIRS {
                let at = block * NR * DESCRIPTOR_LEN + k * 2 * NR + 2 * c;
                packed[at] = values[j * DESCRIPTOR_LEN + 2 * k];
                packed[at + 1] = values[j * DESCRIPTOR_LEN + 2 * k + 1];
            }
        }
        let (bytes, byte_sums, packed_quads) = if vnni() {
            let bytes: Vec<u8> = values.iter().map(|&v| v as u8).collect();
            let byte_sums: Vec<i32> = bytes
                .chunks_exact(DESCRIPTOR_LEN)
                .map(|row| row.iter().map(|&v| v as i32).sum())
                .collect();
            // A padding row is zeros: -128 here, and its dot products come out 0 as well.
            let mut quads = vec![-128i8; nb * DESCRIPTOR_LEN];
            for j in 0..rows {
                let (block, c) = (j / NR, j % NR);
                for k in 0..KQUADS {
                    let at = block * NR * DESCRIPTOR_LEN + k * 4 * NR + 4 * c;
                    for m in 0..4 {
                        quads[at + m] = (values[j * DESCRIPTOR_LEN + 4 * k + m] - 128) as i8;
                    }
                }
            }
            (bytes, byte_sums, quads)
        } else {
            (Vec::new(), Vec::new(), Vec::new())
        };
        Descriptors {
            rows,
            values,
            packed,
            bytes,
            byte_sums,
            packed_quads,
            inv_norm,
            bias,
        }
    }

    /// The unit-norm descriptor of row i.
    pub fn unit_row(&self, i: usize) -> [f32; DESCRIPTOR_LEN] {
        let mut out = [0.0; DESCRIPTOR_LEN];
        let q = &self.values[i * DESCRIPTOR_LEN..(i + 1) * DESCRIPTOR_LEN];
        for (o, &v) in out.iter_mut().zip(q) {
            *o = v as f32 * self.inv_norm[i];
        }
        out
    }

    /// All unit-norm descriptors, row-major (for the matcher benchmark's peers).
    pub fn unit_rows(&self) -> Vec<f32> {
        (0..self.rows).flat_map(|i| self.unit_row(i)).collect()
    }

    /// The cosine similarity of row i and `other`'s row j, exactly as the kernel computes it.
    pub fn similarity(&self, i: usize, other: &Descriptors, j: usize) -> f32 {
        let a = &self.values[i * DESCRIPTOR_LEN..(i + 1) * DESCRIPTOR_LEN];
        let b = &other.values[j * DESCRIPTOR_LEN..(j + 1) * DESCRIPTOR_LEN];
        let dot: i32 = a.iter().zip(b).map(|(&x, &y)| x as i32 * y as i32).sum();
        (dot as f32 * self.inv_norm[i]) * other.inv_norm[j]
    }
}

/// Options of descriptor matching.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RatioTest {
    pub ratio: f32,
    pub mutual: bool,
}

/// The best and second best similarity of a row, and the best's column.
#[derive(Debug, Clone, Copy)]
struct Best2 {
    s1: f32,
    s2: f32,
    j: usize,
}

fn accept(b: &Best2, ratio2: f32) -> bool {
    let (d1, d2) = ((2.0 - 2.0 * b.s1).max(0.0), (2.0 - 2.0 * b.s2).max(0.0));
    d1 < ratio2 * d2
}

#[inline(always)]
fn max(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

#[inline(always)]
fn min(a: f32, b: f32) -> f32 {
    if a < b {
        a
    } else {
        b
    }
}

/// Running state of a scan: per row of A the lane-wise best two (lane c sees B's rows
/// j = c mod NR), per row of B the best row of A.
struct Scan {
    rows: Vec<Best2>,
    col_i: Vec<u32>,
}

/// One register tile: acc[r][c] = A's row r . B's row c, for MR rows of A (row-major, 128
/// i16 each) and NR rows of B (packed by component pairs). The baseline's plain loops.
fn tile_baseline(a: &[i16], b: &[i16], acc: &mut [[i32; NR]; MR]) {
    for k in 0..KPAIRS {
        let bk = &b[k * 2 * NR..(k + 1) * 2 * NR];
        for (r, row) in acc.iter_mut().enumerate() {
            let x0 = a[r * DESCRIPTOR_LEN + 2 * k] as i32;
            let x1 = a[r * DESCRIPTOR_LEN + 2 * k + 1] as i32;
            for (c, v) in row.iter_mut().enumerate() {
                *v += x0 * bk[2 * c] as i32 + x1 * bk[2 * c + 1] as i32;
            }
        }
    }
}

/// The pair (a[2k], a[2k+1]) of row r as one i32, to broadcast.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn pair(a: &[i16], r: usize, k: usize) -> i32 {
    let i = r * DESCRIPTOR_LEN + 2 * k;
    (a[i] as u16 as u32 | ((a[i + 1] as u16 as u32) << 16)) as i32
}

/// The quad (a[4k], .., a[4k+3]) of row r as one i32, to broadcast.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn quad(a: &[u8], r: usize, k: usize) -> i32 {
    let i = r * DESCRIPTOR_LEN + 4 * k;
    i32::from_le_bytes([a[i], a[i + 1], a[i + 2], a[i + 3]])
}

/// AVX-512 VNNI: `vpdpbusd` multiplies 64 pairs of an unsigned and a signed byte and adds
/// them, four by four, to 16 i32 lanes, twice the products of `vpdpwssd` on i16 pairs. The
/// bytes q are unsigned (0 to 255), so B's side holds q - 128 (an i8) and
///   a . b = a . (b - 128) + 128 sum(a),
/// with A's byte sums added once per tile: the same integers, exactly, as the other kernels
/// (each quad's sum is at most 4 * 255 * 128, far inside an i32). The 8 x 32 tile is 16
/// accumulators.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn tile_avx512(a: &[u8], sums: &[i32], b: &[i8], acc: &mut [[i32; NR]; MR]) {
    use std::arch::x86_64::*;
    assert!(a.len() >= MR * DESCRIPTOR_LEN && sums.len() >= MR && b.len() >= NR * DESCRIPTOR_LEN);
    let mut v = [[_mm512_setzero_si512(); 2]; MR];
    for k in 0..KQUADS {
        // SAFETY: the assertion above bounds both 64-byte reads of B's quad k.
        let (b0, b1) = unsafe {
            let p = b.as_ptr().add(k * 4 * NR);
            (
                _mm512_loadu_si512(p.cast()),
                _mm512_loadu_si512(p.add(64).cast()),
            )
        };
        for (r, vr) in v.iter_mut().enumerate() {
            let x = _mm512_set1_epi32(quad(a, r, k));
            vr[0] = _mm512_dpbusd_epi32(vr[0], x, b0);
            vr[1] = _mm512_dpbusd_epi32(vr[1], x, b1);
        }
    }
    for ((row, vr), &sum) in acc.iter_mut().zip(&v).zip(sums) {
        let offset = _mm512_set1_epi32(128 * sum);
        // SAFETY: each row of acc holds 32 i32, two 64-byte stores.
        unsafe {
            _mm512_storeu_si512(row.as_mut_ptr().cast(), _mm512_add_epi32(vr[0], offset));
            _mm512_storeu_si512(
                row.as_mut_ptr().add(16).cast(),
                _mm512_add_epi32(vr[1], offset),
            );
        }
    }
}

/// AVX2: `vpmaddwd` multiplies 16 i16 pairs into 8 i32 lanes; two rows of A at a time keep
/// the 8 accumulators and B's 4 vectors in the 16 registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn tile_avx2(a: &[i16], b: &[i16], acc: &mut [[i32; NR]; MR]) {
    use std::arch::x86_64::*;
    assert!(a.len() >= MR * DESCRIPTOR_LEN && b.len() >= NR * DESCRIPTOR_LEN);
    for r0 in (0..MR).step_by(2) {
        let mut v = [[_mm256_setzero_si256(); 4]; 2];
        for k in 0..KPAIRS {
            // SAFETY: the assertion above bounds the four 32-byte reads of B's pair k.
            let bv: [__m256i; 4] = unsafe {
                let p = b.as_ptr().add(k * 2 * NR);
                std::array::from_fn(|c| _mm256_loadu_si256(p.add(16 * c).cast()))
            };
            for (rr, vr) in v.iter_mut().enumerate() {
                let x = _mm256_set1_epi32(pair(a, r0 + rr, k));
                for c in 0..4 {
                    vr[c] = _mm256_add_epi32(vr[c], _mm256_madd_epi16(x, bv[c]));
                }
            }
        }
        for (rr, vr) in v.iter().enumerate() {
            for (c, &x) in vr.iter().enumerate() {
                // SAFETY: acc[r0 + rr] holds 32 i32; c < 4 selects 8 of them.
                unsafe { _mm256_storeu_si256(acc[r0 + rr].as_mut_ptr().add(8 * c).cast(), x) };
            }
        }
    }
}

/// The running best two of one tile of A's rows, lane by lane (lane c sees B's rows
/// j = c mod NR): similarities and the row of B of the best.
struct RowTile {
    b1: [[f32; NR]; MR],
    b2: [[f32; NR]; MR],
    bj: [[u32; NR]; MR],
}

/// N rows of one side of a tile (MR of A, NR of B): their inverse norms and biases, and the
/// first row's index.
struct TileRows<'a, const N: usize> {
    inv_norm: &'a [f32; N],
    bias: &'a [f32; N],
    first: usize,
}

impl<'a, const N: usize> TileRows<'a, N> {
    /// Rows `first..first + N` of `d` (its padding makes every tile whole).
    fn of(d: &'a Descriptors, first: usize) -> Self {
        let part =
            |v: &'a [f32]| -> &'a [f32; N] { v[first..first + N].try_into().expect("N rows") };
        TileRows {
            inv_norm: part(&d.inv_norm),
            bias: part(&d.bias),
            first,
        }
    }
}

/// The best similarity of each of B's tile rows so far, and A's row that gave it.
type ColumnBest<'a> = (&'a mut [f32; NR], &'a mut [u32; NR]);

/// One tile's similarities s = (dot ia) ib + (bb + ba) folded into the rows' best two and the
/// columns' best; plain Rust for every kernel but AVX-512.
fn update_portable(
    acc: &[[i32; NR]; MR],
    rows: &TileRows<MR>,
    cols: &TileRows<NR>,
    t: &mut RowTile,
    (cs, ci): ColumnBest,
) {
    let (ia, ba, i0) = (rows.inv_norm, rows.bias, rows.first);
    let (ib, bb, j0) = (cols.inv_norm, cols.bias, cols.first);
    for r in 0..MR {
        for c in 0..NR {
            let s = (acc[r][c] as f32 * ia[r]) * ib[c] + (bb[c] + ba[r]);
            let better = s > t.b1[r][c];
            t.b2[r][c] = max(t.b2[r][c], min(s, t.b1[r][c]));
            t.bj[r][c] = if better { (j0 + c) as u32 } else { t.bj[r][c] };
            t.b1[r][c] = max(t.b1[r][c], s);
            // Rows ascend, so a strict > keeps the first best row on ties.
            let col_better = s > cs[c];
            cs[c] = if col_better { s } else { cs[c] };
            ci[c] = if col_better { (i0 + r) as u32 } else { ci[c] };
        }
    }
}

/// [`update_portable`] in AVX-512, 16 lanes at a time, operation for operation: the same
/// products and sums (the dot products are exact in f32), and each `max`, `min` and choice
/// as the same comparison (ordered, so a NaN compares false as in Rust). Written out rather
/// than left to the compiler, which vectorised the plain loop in some builds and not in
/// others (the match stage's time then doubled).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn update_avx512(
    acc: &[[i32; NR]; MR],
    rows: &TileRows<MR>,
    cols: &TileRows<NR>,
    t: &mut RowTile,
    (cs, ci): ColumnBest,
) {
    use std::arch::x86_64::*;
    const LANES: usize = 16;
    let (ia, ba, i0) = (rows.inv_norm, rows.bias, rows.first);
    for h in 0..NR / LANES {
        let at = h * LANES;
        // SAFETY: every pointer below addresses LANES entries from `at` of an array of NR.
        unsafe {
            let ib = _mm512_loadu_ps(cols.inv_norm.as_ptr().add(at));
            let bb = _mm512_loadu_ps(cols.bias.as_ptr().add(at));
            let lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
            let j = _mm512_add_epi32(_mm512_set1_epi32((cols.first + at) as i32), lane);
            let mut col_s = _mm512_loadu_ps(cs.as_ptr().add(at));
            let mut col_i = _mm512_loadu_si512(ci.as_ptr().add(at).cast());
            for r in 0..MR {
                let dot = _mm512_cvtepi32_ps(_mm512_loadu_si512(acc[r].as_ptr().add(at).cast()));
                let s = _mm512_add_ps(
                    _mm512_mul_ps(_mm512_mul_ps(dot, _mm512_set1_ps(ia[r])), ib),
                    _mm512_add_ps(bb, _mm512_set1_ps(ba[r])),
                );
                let b1 = _mm512_loadu_ps(t.b1[r].as_ptr().add(at));
                let b2 = _mm512_loadu_ps(t.b2[r].as_ptr().add(at));
                let bj = _mm512_loadu_si512(t.bj[r].as_ptr().add(at).cast());
                let better = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(s, b1);
                // min(s, b1) = if s < b1 { s } else { b1 }; max(b2, m) = if b2 > m { b2 } else { m }.
                let m = _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_LT_OQ>(s, b1), b1, s);
                let b2 = _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(b2, m), m, b2);
                let bj = _mm512_mask_blend_epi32(better, bj, j);
                // max(b1, s) = if b1 > s { b1 } else { s }.
                let b1 = _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(b1, s), s, b1);
                _mm512_storeu_ps(t.b1[r].as_mut_ptr().add(at), b1);
                _mm512_storeu_ps(t.b2[r].as_mut_ptr().add(at), b2);
                _mm512_storeu_si512(t.bj[r].as_mut_ptr().add(at).cast(), bj);
                let col_better = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(s, col_s);
                col_s = _mm512_mask_blend_ps(col_better, col_s, s);
                col_i =
                    _mm512_mask_blend_epi32(col_better, col_i, _mm512_set1_epi32((i0 + r) as i32));
            }
            _mm512_storeu_ps(cs.as_mut_ptr().add(at), col_s);
            _mm512_storeu_si512(ci.as_mut_ptr().add(at).cast(), col_i);
        }
    }
}

/// [`update_portable`] in AVX2, 8 lanes at a time, operation for operation as
/// [`update_avx512`] (blends instead of mask registers). The optimiser turns "blend with the
/// value loaded from here, store here" into a masked store (`vmaskmovps`), which AMD's CPUs
/// microcode: in the plain loop that took 40 % of the scan's time. The blended values pass
/// through an empty `asm!` so that it cannot (the scan is 1.4x faster on AMD Zen 3).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn update_avx2(
    acc: &[[i32; NR]; MR],
    rows: &TileRows<MR>,
    cols: &TileRows<NR>,
    t: &mut RowTile,
    (cs, ci): ColumnBest,
) {
    use std::arch::x86_64::*;
    const LANES: usize = 8;
    let (ia, ba, i0) = (rows.inv_norm, rows.bias, rows.first);
    for h in 0..NR / LANES {
        let at = h * LANES;
        // SAFETY: every pointer below addresses LANES entries from `at` of an array of NR.
        unsafe {
            let ib = _mm256_loadu_ps(cols.inv_norm.as_ptr().add(at));
            let bb = _mm256_loadu_ps(cols.bias.as_ptr().add(at));
            let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            let j = _mm256_add_epi32(_mm256_set1_epi32((cols.first + at) as i32), lane);
            let mut col_s = _mm256_loadu_ps(cs.as_ptr().add(at));
            let mut col_i = _mm256_loadu_si256(ci.as_ptr().add(at).cast());
            for r in 0..MR {
                let dot = _mm256_cvtepi32_ps(_mm256_loadu_si256(acc[r].as_ptr().add(at).cast()));
                let s = _mm256_add_ps(
                    _mm256_mul_ps(_mm256_mul_ps(dot, _mm256_set1_ps(ia[r])), ib),
                    _mm256_add_ps(bb, _mm256_set1_ps(ba[r])),
                );
                let b1 = _mm256_loadu_ps(t.b1[r].as_ptr().add(at));
                let b2 = _mm256_loadu_ps(t.b2[r].as_ptr().add(at));
                let bj = _mm256_loadu_si256(t.bj[r].as_ptr().add(at).cast());
                let better = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_GT_OQ>(s, b1));
                // min(s, b1) = if s < b1 { s } else { b1 }; max(b2, m) = if b2 > m { b2 } else { m }.
                let m = _mm256_blendv_ps(b1, s, _mm256_cmp_ps::<_CMP_LT_OQ>(s, b1));
                let b2 = _mm256_blendv_ps(m, b2, _mm256_cmp_ps::<_CMP_GT_OQ>(b2, m));
                let bj = _mm256_blendv_epi8(bj, j, better);
                // max(b1, s) = if b1 > s { b1 } else { s }.
                let b1 = _mm256_blendv_ps(s, b1, _mm256_cmp_ps::<_CMP_GT_OQ>(b1, s));
                // Hidden from the optimiser, which would otherwise turn "blend with what was
                // loaded from here, store here" into a masked store.
                let (mut b1, mut b2) = (b1, b2);
                std::arch::asm!("/* {0} {1} */", inout(ymm_reg) b1, inout(ymm_reg) b2,
                    options(pure, nomem, nostack, preserves_flags));
                _mm256_storeu_ps(t.b1[r].as_mut_ptr().add(at), b1);
                _mm256_storeu_ps(t.b2[r].as_mut_ptr().add(at), b2);
                _mm256_storeu_si256(t.bj[r].as_mut_ptr().add(at).cast(), bj);
                let col_better = _mm256_cmp_ps::<_CMP_GT_OQ>(s, col_s);
                col_s = _mm256_blendv_ps(col_s, s, col_better);
                col_i = _mm256_blendv_epi8(
                    col_i,
                    _mm256_set1_epi32((i0 + r) as i32),
                    _mm256_castps_si256(col_better),
                );
            }
            _mm256_storeu_ps(cs.as_mut_ptr().add(at), col_s);
            _mm256_storeu_si256(ci.as_mut_ptr().add(at).cast(), col_i);
        }
    }
}

/// The i16 layouts' tiles: A's MR rows from i0 (row-major), B's NR rows from j0 (packed).
#[inline(always)]
fn i16_tiles<'a>(
    a: &'a Descriptors,
    i0: usize,
    b: &'a Descriptors,
    j0: usize,
) -> (&'a [i16], &'a [i16]) {
    (
        &a.values[i0 * DESCRIPTOR_LEN..(i0 + MR) * DESCRIPTOR_LEN],
        &b.packed[j0 * DESCRIPTOR_LEN..(j0 + NR) * DESCRIPTOR_LEN],
    )
}

/// The scan over every tile, given the tile kernel.
#[inline(always)]
fn scan_impl(
    a: &Descriptors,
    b: &Descriptors,
    tile: impl Fn(&Descriptors, usize, &Descriptors, usize, &mut [[i32; NR]; MR]),
    update: impl Fn(&[[i32; NR]; MR], &TileRows<MR>, &TileRows<NR>, &mut RowTile, ColumnBest),
) -> Scan {
    let nb = padded(b.rows, NR);
    let mut col_s = vec![f32::NEG_INFINITY; nb];
    let mut col_i = vec![u32::MAX; nb];
    let mut rows = Vec::with_capacity(a.rows + MR);
    for i0 in (0..a.rows).step_by(MR) {
        let rows_of_a = TileRows::<MR>::of(a, i0);
        let mut best = RowTile {
            b1: [[f32::NEG_INFINITY; NR]; MR],
            b2: [[f32::NEG_INFINITY; NR]; MR],
            bj: [[0u32; NR]; MR],
        };
        for j0 in (0..nb).step_by(NR) {
            let mut acc = [[0i32; NR]; MR];
            tile(a, i0, b, j0, &mut acc);
            let columns = TileRows::<NR>::of(b, j0);
            let cs: &mut [f32; NR] = (&mut col_s[j0..j0 + NR]).try_into().expect("NR columns");
            let ci: &mut [u32; NR] = (&mut col_i[j0..j0 + NR]).try_into().expect("NR columns");
            update(&acc, &rows_of_a, &columns, &mut best, (cs, ci));
        }
        let RowTile { b1, b2, bj } = best;
        for r in 0..MR.min(a.rows - i0) {
            // Merge the lanes: the multiset's top two, and the smallest column holding the top.
            let s1 = b1[r].iter().copied().fold(f32::NEG_INFINITY, max);
            let mut j = u32::MAX;
            let mut s2 = f32::NEG_INFINITY;
            let mut seen_top = false;
            for c in 0..NR {
                if b1[r][c] == s1 {
                    j = j.min(bj[r][c]);
                    if seen_top {
                        s2 = s1;
                    }
                    seen_top = true;
                } else {
                    s2 = max(s2, b1[r][c]);
                }
                s2 = max(s2, b2[r][c]);
            }
            rows.push(Best2 {
                s1,
                s2,
                j: j as usize,
            });
        }
    }
    Scan { rows, col_i }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn scan_avx512(a: &Descriptors, b: &Descriptors) -> Scan {
    assert!(
        !a.bytes.is_empty() && !b.packed_quads.is_empty(),
        "the VNNI layouts exist where the CPU has VNNI"
    );
    scan_impl(
        a,
        b,
        |a, i0, b, j0, acc| {
            tile_avx512(
                &a.bytes[i0 * DESCRIPTOR_LEN..(i0 + MR) * DESCRIPTOR_LEN],
                &a.byte_sums[i0..i0 + MR],
                &b.packed_quads[j0 * DESCRIPTOR_LEN..(j0 + NR) * DESCRIPTOR_LEN],
                acc,
            )
        },
        |acc, rows, cols, best, col| update_avx512(acc, rows, cols, best, col),
    )
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn scan_avx2(a: &Descriptors, b: &Descriptors) -> Scan {
    scan_impl(
        a,
        b,
        |a, i0, b, j0, acc| {
            let (x, y) = i16_tiles(a, i0, b, j0);
            tile_avx2(x, y, acc)
        },
        |acc, rows, cols, best, col| update_avx2(acc, rows, cols, best, col),
    )
}

fn scan_baseline(a: &Descriptors, b: &Descriptors) -> Scan {
    scan_impl(
        a,
        b,
        |a, i0, b, j0, acc| {
            let (x, y) = i16_tiles(a, i0, b, j0);
            tile_baseline(x, y, acc)
        },
        update_portable,
    )
}

/// The environment variable that picks a narrower kernel than the CPU's widest (`avx2` or
/// `baseline`), to time them on one machine: every kernel gives the same matches bit for bit,
/// so it changes the time alone.
pub const KERNEL_VARIABLE: &str = "ARMCAL_MATCH_KERNEL";

/// Which compiled copy of the kernel this CPU runs: the widest it has, or a narrower one that
/// [`KERNEL_VARIABLE`] names.
pub fn kernel_name() -> &'static str {
    // The crate-wide choice of the baseline build (crate::util::simd) holds here too.
    let asked = std::env::var(KERNEL_VARIABLE).ok().or_else(|| {
        std::env::var(crate::util::simd::KERNEL_ENV)
            .ok()
            .filter(|v| v == "baseline")
    });
    let allowed = |k: &str| asked.as_deref().is_none_or(|a| a == k);
    #[cfg(target_arch = "x86_64")]
    {
        if allowed("avx512-vnni") && vnni() {
            return "avx512-vnni";
        }
        if allowed("avx2") && is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return "avx2";
        }
    }
    "baseline"
}

fn scan(a: &Descriptors, b: &Descriptors) -> Scan {
    #[cfg(target_arch = "x86_64")]
    {
        match kernel_name() {
            // SAFETY: the CPU was just checked for these features.
            "avx512-vnni" => return unsafe { scan_avx512(a, b) },
            // SAFETY: as above.
            "avx2" => return unsafe { scan_avx2(a, b) },
            _ => {}
        }
    }
    scan_baseline(a, b)
}

/// Brute-force matching: the matches (i in A, j in B).
pub fn match_brute_force(a: &Descriptors, b: &Descriptors, test: RatioTest) -> Vec<(u32, u32)> {
    if a.rows < 2 || b.rows < 2 {
        return Vec::new();
    }
    let scan = scan(a, b);
    let ratio2 = test.ratio * test.ratio;
    scan.rows
        .iter()
        .enumerate()
        .filter(|(i, r)| accept(r, ratio2) && (!test.mutual || scan.col_i[r.j] as usize == *i))
        .map(|(i, r)| (i as u32, r.j as u32))
        .collect()
}

/// The same matches by a plain scalar scan over every pair (the kernel's reference in tests).
pub fn match_reference(a: &Descriptors, b: &Descriptors, test: RatioTest) -> Vec<(u32, u32)> {
    if a.rows < 2 || b.rows < 2 {
        return Vec::new();
    }
    let mut col_best = vec![(f32::NEG_INFINITY, usize::MAX); b.rows];
    let mut rows = Vec::with_capacity(a.rows);
    for i in 0..a.rows {
        let mut best = Best2 {
            s1: f32::NEG_INFINITY,
            s2: f32::NEG_INFINITY,
            j: 0,
        };
        for (j, cb) in col_best.iter_mut().enumerate() {
            let v = a.similarity(i, b, j);
            if v > best.s1 {
                best.s2 = best.s1;
                best.s1 = v;
                best.j = j;
            } else if v > best.s2 {
                best.s2 = v;
            }
            if v > cb.0 {
                *cb = (v, i);
            }
        }
        rows.push(best);
    }
    let ratio2 = test.ratio * test.ratio;
    rows.iter()
        .enumerate()
        .filter(|(i, b)| accept(b, ratio2) && (!test.mutual || col_best[b.j].1 == *i))
        .map(|(i, b)| (i as u32, b.j as u32))
        .collect()
}

/// Exact nearest-neighbour matching with kiddo's k-d tree in 128-D (for the benchmark).
pub struct KdTreeMatcher {
    tree: kiddo::ImmutableKdTree<f32, DESCRIPTOR_LEN>,
}

impl KdTreeMatcher {
    pub fn new(b: &Descriptors) -> Self {
        let points: Vec<[f32; DESCRIPTOR_LEN]> = (0..b.rows).map(|j| b.unit_row(j)).collect();
        KdTreeMatcher {
            tree: kiddo::ImmutableKdTree::new_from_slice(&points),
        }
    }

    /// Same contract as [`match_brute_force`]; the mutual check queries the other direction.
    pub fn match_to(
        &self,
        a: &Descriptors,
        b: &Descriptors,
        back: &KdTreeMatcher,
        test: RatioTest,
    ) -> Vec<(u32, u32)> {
        let two = NonZero::new(2).unwrap_or(NonZero::<usize>::MIN);
        let ratio2 = test.ratio * test.ratio;
        let mut out = Vec::new();
        for i in 0..a.rows {
            let q = a.unit_row(i);
            let nn = self.tree.nearest_n::<kiddo::SquaredEuclidean>(&q, two);
            if nn.len() < 2 || nn[0].distance >= ratio2 * nn[1].distance {
                continue;
            }
            let j = nn[0].item as usize;
            if test.mutual {
                let p = b.unit_row(j);
                let back_nn = back.tree.nearest_one::<kiddo::SquaredEuclidean>(&p);
                if back_nn.item as usize != i {
                    continue;
                }
            }
            out.push((i as u32, j as u32));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::{ImageFeatures, Keypoint};
    use crate::util::hash::mix;

    fn random_features(n: usize, seed: u64) -> ImageFeatures {
        let k = Keypoint {
            x: 0.0,
            y: 0.0,
            size: 1.0,
            angle: 0.0,
            response: 1.0,
        };
        let descriptors = (0..n * DESCRIPTOR_LEN)
            .map(|i| (mix(seed, i as u64) % 200) as u8)
            .collect();
        ImageFeatures {
            keypoints: vec![k; n],
            descriptors,
        }
    }

    const TEST: RatioTest = RatioTest {
        ratio: 0.8,
        mutual: true,
    };

    #[test]
    fn every_compiled_kernel_gives_the_reference_matches() {
        // Sizes off the tile multiples, few distinct byte values (ties on purpose) and planted
        // near-copies, so that rows, columns, padding and tie-breaking are all exercised.
        for &(na, nb, seed) in &[(2, 2, 3u64), (37, 61, 4), (300, 401, 5), (129, 33, 6)] {
            let fa = random_features(na, seed);
            let mut fb = random_features(nb, seed + 100);
            for i in 0..na.min(nb) / 3 {
                let j = (5 * i + 1) % nb;
                let src: Vec<u8> = fa.descriptor(i).to_vec();
                fb.descriptors[j * DESCRIPTOR_LEN..(j + 1) * DESCRIPTOR_LEN].copy_from_slice(&src);
                if i % 4 == 0 {
                    // An exact tie, NR rows apart (another lane): no match may survive it.
                    let j2 = (j + NR) % nb;
                    fb.descriptors[j2 * DESCRIPTOR_LEN..(j2 + 1) * DESCRIPTOR_LEN]
                        .copy_from_slice(&src);
                }
            }
            let (a, b) = (
                Descriptors::from_features(&fa),
                Descriptors::from_features(&fb),
            );
            for test in [
                TEST,
                RatioTest {
                    ratio: 0.95,
                    mutual: false,
                },
            ] {
                let reference = match_reference(&a, &b, test);
                assert!(na < 30 || !reference.is_empty());
                let run = |s: &Scan| -> Vec<(u32, u32)> {
                    let ratio2 = test.ratio * test.ratio;
                    s.rows
                        .iter()
                        .enumerate()
                        .filter(|(i, r)| {
                            accept(r, ratio2) && (!test.mutual || s.col_i[r.j] as usize == *i)
                        })
                        .map(|(i, r)| (i as u32, r.j as u32))
                        .collect()
                };
                assert_eq!(run(&scan_baseline(&a, &b)), reference, "baseline {na}x{nb}");
                assert_eq!(
                    match_brute_force(&a, &b, test),
                    reference,
                    "dispatched {na}x{nb}"
                );
                #[cfg(target_arch = "x86_64")]
                {
                    // The written-out updates against the plain one: every row's best two and
                    // every column's best, bit for bit.
                    let p = scan_baseline(&a, &b);
                    let bits = |s: &Scan| -> Vec<(u32, u32, usize)> {
                        s.rows
                            .iter()
                            .map(|r| (r.s1.to_bits(), r.s2.to_bits(), r.j))
                            .collect()
                    };
                    if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                        // SAFETY: checked just above.
                        let s = unsafe { scan_avx2(&a, &b) };
                        assert_eq!(run(&s), reference, "avx2 {na}x{nb}");
                        assert_eq!(bits(&s), bits(&p), "avx2 rows {na}x{nb}");
                        assert_eq!(s.col_i, p.col_i, "avx2 columns {na}x{nb}");
                    }
                    if kernel_name() == "avx512-vnni" {
                        // SAFETY: the CPU has the features (kernel_name checked them).
                        let v = unsafe { scan_avx512(&a, &b) };
                        assert_eq!(bits(&v), bits(&p), "avx512 rows {na}x{nb}");
                        assert_eq!(v.col_i, p.col_i, "avx512 columns {na}x{nb}");
                    }
                }
            }
        }
    }

    #[test]
    fn brute_force_and_kd_tree_agree_and_find_planted_matches() {
        let fa = random_features(300, 1);
        let mut fb = random_features(400, 2);
        // Plant 50 near-copies of A's descriptors in B, at shifted positions.
        for i in 0..50 {
            let src: Vec<u8> = fa
                .descriptor(i)
                .iter()
                .map(|v| v.saturating_add(1))
                .collect();
            let j = 7 * i + 3;
            fb.descriptors[j * DESCRIPTOR_LEN..(j + 1) * DESCRIPTOR_LEN].copy_from_slice(&src);
        }
        let (a, b) = (
            Descriptors::from_features(&fa),
            Descriptors::from_features(&fb),
        );
        let test = RatioTest {
            ratio: 0.8,
            mutual: true,
        };
        let bf = match_brute_force(&a, &b, test);
        let kd = KdTreeMatcher::new(&b).match_to(&a, &b, &KdTreeMatcher::new(&a), test);
        assert_eq!(bf, kd);
        let planted: Vec<(u32, u32)> = (0..50).map(|i| (i, 7 * i + 3)).collect();
        assert_eq!(bf, planted);
    }
}

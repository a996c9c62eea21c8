//! Descriptor matching with Lowe's ratio test and a mutual (cross) check.
//!
//! RootSIFT descriptors are unit vectors, so |a - b|^2 = 2 - 2 a.b and the nearest neighbours of
//! every descriptor of image A among those of image B come from one matrix product S = A B^T
//! (an SGEMM, `matrixmultiply`'s AVX/FMA kernels through nalgebra). The ratio test keeps
//! d1 < ratio * d2, i.e. 2 - 2 s1 < ratio^2 (2 - 2 s2); the mutual check keeps a match only if
//! it is also the best of its column. [`KdTreeMatcher`] (kiddo, exact k-d tree search) gives
//! the same matches and is kept for the benchmark that decided against it in 128-D.

use std::num::NonZero;

use nalgebra::DMatrix;

use crate::features::{ImageFeatures, DESCRIPTOR_LEN};

/// Unit-norm f32 descriptors, row-major, one row per feature.
#[derive(Debug, Clone)]
pub struct Descriptors {
    pub rows: usize,
    pub data: Vec<f32>,
}

impl Descriptors {
    pub fn from_features(f: &ImageFeatures) -> Descriptors {
        let rows = f.len();
        let mut data = Vec::with_capacity(rows * DESCRIPTOR_LEN);
        for i in 0..rows {
            let d = f.descriptor(i);
            let norm = d
                .iter()
                .map(|&v| (v as f32) * (v as f32))
                .sum::<f32>()
                .sqrt()
                .max(f32::MIN_POSITIVE);
            data.extend(d.iter().map(|&v| v as f32 / norm));
        }
        Descriptors { rows, data }
    }

    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * DESCRIPTOR_LEN..(i + 1) * DESCRIPTOR_LEN]
    }

    fn matrix(&self) -> DMatrix<f32> {
        // Column-major 128 x rows: each column one descriptor, no copy of the layout needed.
        DMatrix::from_column_slice(DESCRIPTOR_LEN, self.rows, &self.data)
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

/// Brute-force matching by one SGEMM per pair: the matches (i in A, j in B).
pub fn match_brute_force(a: &Descriptors, b: &Descriptors, test: RatioTest) -> Vec<(u32, u32)> {
    if a.rows < 2 || b.rows < 2 {
        return Vec::new();
    }
    // S^T = B^T A: column i holds the similarities of A's descriptor i to all of B.
    let s = b.matrix().transpose() * a.matrix();
    let (nb, na) = (b.rows, a.rows);
    let mut col_best = vec![(f32::NEG_INFINITY, usize::MAX); nb];
    let mut rows = Vec::with_capacity(na);
    for i in 0..na {
        let col = &s.as_slice()[i * nb..(i + 1) * nb];
        let mut best = Best2 {
            s1: f32::NEG_INFINITY,
            s2: f32::NEG_INFINITY,
            j: 0,
        };
        for (j, &v) in col.iter().enumerate() {
            if v > best.s1 {
                best.s2 = best.s1;
                best.s1 = v;
                best.j = j;
            } else if v > best.s2 {
                best.s2 = v;
            }
            if v > col_best[j].0 {
                col_best[j] = (v, i);
            }
        }
        rows.push(best);
    }
    collect(&rows, &col_best, test)
}

fn collect(rows: &[Best2], col_best: &[(f32, usize)], test: RatioTest) -> Vec<(u32, u32)> {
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
        let points: Vec<[f32; DESCRIPTOR_LEN]> = (0..b.rows)
            .map(|j| {
                let mut p = [0.0; DESCRIPTOR_LEN];
                p.copy_from_slice(b.row(j));
                p
            })
            .collect();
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
            let mut q = [0.0; DESCRIPTOR_LEN];
            q.copy_from_slice(a.row(i));
            let nn = self.tree.nearest_n::<kiddo::SquaredEuclidean>(&q, two);
            if nn.len() < 2 || nn[0].distance >= ratio2 * nn[1].distance {
                continue;
            }
            let j = nn[0].item as usize;
            if test.mutual {
                let mut p = [0.0; DESCRIPTOR_LEN];
                p.copy_from_slice(b.row(j));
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

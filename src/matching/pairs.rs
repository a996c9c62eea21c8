//! Which image pairs to match. Exhaustive matching costs n(n-1)/2 pairs; a robot's sequence
//! rarely needs them all, and its poses are known: views whose hand poses are close (in
//! position and in orientation) see overlapping parts of the scene whatever the hand-eye
//! transform, since the camera moves rigidly with the hand. The pose-guided mode links each
//! image to its nearest neighbours in a pose space where `pose_distance_mm` of translation or
//! `pose_angle_deg` of rotation count as one unit (a 7-D kiddo k-d tree over translation and
//! sign-fixed unit quaternion, whose chord |q1 - q2| is about half the angle between them).

use std::collections::BTreeSet;
use std::num::NonZero;

use serde::{Deserialize, Serialize};

use crate::geometry::Rigid;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PairMode {
    /// Every pair.
    Exhaustive,
    /// Each image with the next `window` images of the sequence.
    Window,
    /// Each image with its `neighbors` nearest in hand-pose space, plus the next image.
    PoseGuided,
}

/// Pairs (i < j) in increasing order.
pub fn select_pairs(
    mode: PairMode,
    poses: &[Rigid],
    window: usize,
    neighbors: usize,
    distance_mm: f64,
    angle_deg: f64,
) -> Vec<(usize, usize)> {
    let n = poses.len();
    let mut set = BTreeSet::new();
    match mode {
        PairMode::Exhaustive => {
            for i in 0..n {
                for j in i + 1..n {
                    set.insert((i, j));
                }
            }
        }
        PairMode::Window => {
            for i in 0..n {
                for j in i + 1..(i + 1 + window).min(n) {
                    set.insert((i, j));
                }
            }
        }
        PairMode::PoseGuided => {
            let angle_scale = 2.0 / angle_deg.to_radians().max(1e-9);
            let points: Vec<[f64; 7]> = poses
                .iter()
                .map(|p| {
                    let t = p.translation.vector / distance_mm.max(1e-9);
                    let q = p.rotation.into_inner();
                    let s = if q.w < 0.0 { -1.0 } else { 1.0 };
                    [
                        t.x,
                        t.y,
                        t.z,
                        s * q.w * angle_scale,
                        s * q.i * angle_scale,
                        s * q.j * angle_scale,
                        s * q.k * angle_scale,
                    ]
                })
                .collect();
            let tree: kiddo::ImmutableKdTree<f64, 7> =
                kiddo::ImmutableKdTree::new_from_slice(&points);
            let k = NonZero::new((neighbors + 1).min(n).max(1)).unwrap_or(NonZero::<usize>::MIN);
            for (i, p) in points.iter().enumerate() {
                for nn in tree.nearest_n::<kiddo::SquaredEuclidean>(p, k) {
                    let j = nn.item as usize;
                    if j != i {
                        set.insert((i.min(j), i.max(j)));
                    }
                }
                if i + 1 < n {
                    set.insert((i, i + 1));
                }
            }
        }
    }
    set.into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rigid::rigid;
    use nalgebra::{Rotation3, Vector3};

    #[test]
    fn modes_give_the_expected_pairs() {
        let poses: Vec<Rigid> = (0..6)
            .map(|i| {
                rigid(
                    Rotation3::from_scaled_axis(Vector3::new(0.0, 0.0, 0.05 * i as f64)),
                    Vector3::new(100.0 * i as f64, 0.0, 0.0),
                )
            })
            .collect();
        assert_eq!(
            select_pairs(PairMode::Exhaustive, &poses, 0, 0, 500.0, 30.0).len(),
            15
        );
        assert_eq!(
            select_pairs(PairMode::Window, &poses, 2, 0, 500.0, 30.0),
            vec![
                (0, 1),
                (0, 2),
                (1, 2),
                (1, 3),
                (2, 3),
                (2, 4),
                (3, 4),
                (3, 5),
                (4, 5)
            ]
        );
        // On a line of equally spaced poses, the 2 nearest are the immediate neighbours (and
        // the next-but-one at the ends).
        let g = select_pairs(PairMode::PoseGuided, &poses, 0, 2, 500.0, 30.0);
        assert_eq!(
            g,
            vec![(0, 1), (0, 2), (1, 2), (2, 3), (3, 4), (3, 5), (4, 5)]
        );
    }
}

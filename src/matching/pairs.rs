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

/// Verified neighbours a view needs before the match graph around it counts as dense enough:
/// a view is registered from points it shares with others, and one link is one wrong pair
/// away from none.
pub const MIN_VERIFIED_NEIGHBOURS: usize = 3;

/// Extra pairs for the views with fewer than [`MIN_VERIFIED_NEIGHBOURS`] verified pairs: each
/// such view with its `count` nearest views (in the pose space of [`PairMode::PoseGuided`])
/// that it has not been matched with yet. `tried` holds every pair matched so far (i < j),
/// `verified` the ones that passed.
pub fn densify(
    poses: &[Rigid],
    tried: &BTreeSet<(usize, usize)>,
    verified: &[(usize, usize)],
    count: usize,
    distance_mm: f64,
    angle_deg: f64,
) -> Vec<(usize, usize)> {
    let n = poses.len();
    let mut degree = vec![0usize; n];
    for &(a, b) in verified {
        degree[a] += 1;
        degree[b] += 1;
    }
    let distance = |a: &Rigid, b: &Rigid| {
        let d = a.inverse() * b;
        d.translation.vector.norm() / distance_mm.max(1e-9)
            + d.rotation.angle().to_degrees() / angle_deg.max(1e-9)
    };
    let mut out = BTreeSet::new();
    for v in (0..n).filter(|&v| degree[v] < MIN_VERIFIED_NEIGHBOURS) {
        let mut others: Vec<(f64, usize)> = (0..n)
            .filter(|&u| u != v && !tried.contains(&(u.min(v), u.max(v))))
            .map(|u| (distance(&poses[v], &poses[u]), u))
            .collect();
        others.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        for (_, u) in others.into_iter().take(count) {
            out.insert((u.min(v), u.max(v)));
        }
    }
    out.into_iter().collect()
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

    /// A view left with one verified neighbour is paired with its nearest untried views; views
    /// with enough verified neighbours get nothing.
    #[test]
    fn densify_adds_pairs_only_around_thin_views() {
        let poses: Vec<Rigid> = (0..6)
            .map(|i| {
                rigid(
                    Rotation3::identity(),
                    Vector3::new(100.0 * i as f64, 0.0, 0.0),
                )
            })
            .collect();
        let tried: BTreeSet<(usize, usize)> = [
            (0, 1),
            (1, 2),
            (1, 3),
            (2, 3),
            (2, 4),
            (3, 4),
            (3, 5),
            (4, 5),
            (2, 5),
        ]
        .into_iter()
        .collect();
        let verified: Vec<(usize, usize)> = tried.iter().copied().collect();
        // View 0 has one verified neighbour (1): its two nearest untried views are 2 and 3.
        assert_eq!(
            densify(&poses, &tried, &verified, 2, 500.0, 30.0),
            vec![(0, 2), (0, 3)]
        );
        let all: Vec<(usize, usize)> = (0..6)
            .flat_map(|a| (a + 1..6).map(move |b| (a, b)))
            .collect();
        let tried_all: BTreeSet<(usize, usize)> = all.iter().copied().collect();
        assert!(densify(&poses, &tried_all, &all, 2, 500.0, 30.0).is_empty());
    }
}

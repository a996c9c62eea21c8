//! Chessboard corners and the consistency of their order across images.
//!
//! findChessboardCornersSB (Duda & Frese 2018) returns the inner corners with sub-pixel
//! accuracy (it fits each corner's local intensity model; no cornerSubPix pass is needed).
//! A board whose inner corners form a rectangle looks the same after a half turn, and the
//! detector may then start its order from either end: the image's board pose differs by
//! `Board::half_turn`, which calibrateCamera does not notice (every view has its own pose) but
//! a hand-eye calibration does (the board is fixed in the base frame).
//!
//! The check uses the one invariant of AX = XB that needs no hand-eye estimate: the rotation
//! angle of the camera's motion between views i and j equals the angle of the hand's motion
//! (the two are conjugate). With the order of view j reversed, the camera motion becomes
//! cam_i_from_target half_turn (cam_j_from_target)^-1, whose angle differs by up to 180 deg.
//! Flipping both views of a pair changes nothing, so each view gets a flip bit chosen to
//! agree with the others (by the median discrepancy over all pairs, iterated to a fixed
//! point); views that agree with neither order are reported, and dropped by the caller.

use nalgebra::Point2;
use opencv::core::{Mat, Point2f, Size, Vector};
use serde::{Deserialize, Serialize};

use super::{cv, Board, ClassicalError};
use crate::geometry::Rigid;

/// One image's corners (in the detector's order), if the board was found whole.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageCorners {
    pub image: String,
    pub corners: Option<Vec<[f64; 2]>>,
}

/// Passes of the flip assignment (it settles in two or three).
const MAX_PASSES: usize = 10;

/// Detects the inner corners of `board` in an 8-bit grey image; `None` where the board is not
/// found whole.
///
/// First with the image's histogram equalised (CALIB_CB_NORMALIZE_IMAGE, which helps a dull,
/// low-contrast view), then, where that fails, without: a bright board in a dark scene
/// saturates once equalised (kuka_1: the board is found in 5 of 30 views with it, in every
/// view without).
pub fn detect(gray: &Mat, board: &Board) -> Result<Option<Vec<[f64; 2]>>, ClassicalError> {
    crate::util::opencv::serial();
    let base = opencv::calib3d::CALIB_CB_EXHAUSTIVE | opencv::calib3d::CALIB_CB_ACCURACY;
    for flags in [base | opencv::calib3d::CALIB_CB_NORMALIZE_IMAGE, base] {
        let mut corners = Vector::<Point2f>::new();
        let found = opencv::calib3d::find_chessboard_corners_sb(
            gray,
            Size::new(board.cols as i32, board.rows as i32),
            &mut corners,
            flags,
        )
        .map_err(cv("findChessboardCornersSB"))?;
        if found && corners.len() == board.corners() {
            return Ok(Some(
                corners.iter().map(|p| [p.x as f64, p.y as f64]).collect(),
            ));
        }
    }
    Ok(None)
}

/// The flip bit and the agreement of each view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OrderCheck {
    /// Per view: its corner order must be reversed to agree with the others.
    pub flipped: Vec<bool>,
    /// Per view, with the chosen order: the median over the other views of
    /// |angle(camera motion) - angle(hand motion)|, deg.
    pub discrepancy_deg: Vec<f64>,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::INFINITY;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Chooses the corner order of each view (see the module doc). `cam_from_target[i]` is view
/// i's board pose with the order as detected, `base_from_hand[i]` its robot pose.
pub fn check_order(
    board: &Board,
    base_from_hand: &[Rigid],
    cam_from_target: &[Rigid],
) -> OrderCheck {
    let n = cam_from_target.len().min(base_from_hand.len());
    let half = board.half_turn();
    // d[s][i][j]: discrepancy of the pair when exactly s of the two views is reversed.
    let mut d = vec![vec![vec![0.0; n]; n]; 2];
    for i in 0..n {
        for j in 0..n {
            if i == j {
                continue;
            }
            let hand = (base_from_hand[i].inverse() * base_from_hand[j])
                .rotation
                .angle();
            let same = (cam_from_target[i] * cam_from_target[j].inverse())
                .rotation
                .angle();
            let other = (cam_from_target[i] * half * cam_from_target[j].inverse())
                .rotation
                .angle();
            d[0][i][j] = (same - hand).abs().to_degrees();
            d[1][i][j] = (other - hand).abs().to_degrees();
        }
    }
    let mut flipped = vec![false; n];
    let score = |flipped: &[bool], j: usize, fj: bool| {
        let mut v: Vec<f64> = (0..n)
            .filter(|&i| i != j)
            .map(|i| d[usize::from(flipped[i] != fj)][i][j])
            .collect();
        median(&mut v)
    };
    for _ in 0..MAX_PASSES {
        let mut changed = false;
        for j in 0..n {
            let keep = score(&flipped, j, flipped[j]);
            let swap = score(&flipped, j, !flipped[j]);
            if swap < keep {
                flipped[j] = !flipped[j];
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    // Report relative to the majority order, so an all-reversed answer reads as no flips.
    if flipped.iter().filter(|f| **f).count() * 2 > n {
        for f in flipped.iter_mut() {
            *f = !*f;
        }
    }
    let discrepancy_deg = (0..n).map(|j| score(&flipped, j, flipped[j])).collect();
    OrderCheck {
        flipped,
        discrepancy_deg,
    }
}

/// Reverses a view's corner order (the board's half turn).
pub fn reversed(corners: &[[f64; 2]]) -> Vec<[f64; 2]> {
    corners.iter().rev().copied().collect()
}

/// The corners as points (for drawing).
pub fn points(corners: &[[f64; 2]]) -> Vec<Point2<f64>> {
    corners.iter().map(|p| Point2::new(p[0], p[1])).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rigid::rigid;
    use nalgebra::{Rotation3, Vector3};
    use rand::{Rng, SeedableRng};

    #[test]
    fn finds_reversed_views_from_the_robot_motion() {
        let board = Board::parse("8x6", 28.5).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let hand_from_cam = rigid(
            Rotation3::from_scaled_axis(Vector3::new(0.1, -0.2, 0.3)),
            Vector3::new(10.0, 20.0, 80.0),
        );
        let base_from_target = rigid(
            Rotation3::from_scaled_axis(Vector3::new(3.0, 0.1, 0.0)),
            Vector3::new(400.0, 0.0, 0.0),
        );
        let mut base_from_hand = Vec::new();
        let mut cam_from_target = Vec::new();
        let reversed_views = [2usize, 5, 6];
        for i in 0..10 {
            let r = Vector3::new(
                rng.gen_range(-0.5..0.5),
                rng.gen_range(-0.5..0.5),
                rng.gen_range(-1.5..1.5),
            );
            let h = rigid(
                Rotation3::from_scaled_axis(r),
                Vector3::new(rng.gen_range(0.0..100.0), rng.gen_range(-50.0..50.0), 500.0),
            );
            let mut c = hand_from_cam.inverse() * h.inverse() * base_from_target;
            if reversed_views.contains(&i) {
                c *= board.half_turn();
            }
            base_from_hand.push(h);
            cam_from_target.push(c);
        }
        let check = check_order(&board, &base_from_hand, &cam_from_target);
        for i in 0..10 {
            assert_eq!(check.flipped[i], reversed_views.contains(&i), "view {i}");
            assert!(
                check.discrepancy_deg[i] < 1e-6,
                "{:?}",
                check.discrepancy_deg
            );
        }
    }
}

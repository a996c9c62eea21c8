//! Views the projective stage left weak (few observations) are tied in through the robot:
//! their other tracks are triangulated from cam_from_base_i = X hand_i_from_base
//! ([`add_weak_view_tracks`]).

use crate::geometry::Rigid;
use nalgebra::Point3;
use rayon::prelude::*;

use super::model::{apply, corrected, MetricModel, MetricObs, GLOBALS};
use super::options::CalibrateOptions;
use super::triangulation::triangulate_metric;

/// A view tied to the fit by fewer observations than this is weak (every view of a sequence
/// that registered well has hundreds): its other tracks are triangulated from the robot poses.
pub const WEAK_VIEW_OBSERVATIONS: usize = 100;

/// Rays of a track triangulated from the robot poses must meet at this angle at least, deg
/// (below it the depth rests on the noise).
pub(super) const MIN_TRIANGULATION_DEG: f64 = 2.0;

/// The robot as a second source: tracks the projective stage could not reconstruct (their
/// views were not registered, or not enough of them) are triangulated through the calibrated
/// cameras, cam_from_base_i = X hand_i_from_base (corrected), where they reach a weak view
/// (fewer than [`WEAK_VIEW_OBSERVATIONS`] observations). A track is added only where its rays
/// meet at [`MIN_TRIANGULATION_DEG`] or more and every observation reprojects within
/// `max_reprojection_px`, in front of its camera. Returns the indices of the added
/// `candidates` (their points are appended to the model, their observations to `obs`).
pub fn add_weak_view_tracks(
    model: &mut MetricModel,
    obs: &mut Vec<MetricObs>,
    hand_from_base: &[Rigid],
    candidates: &[Vec<(usize, [f64; 2])>],
    o: &CalibrateOptions,
) -> Vec<usize> {
    let mut per_view = vec![0usize; hand_from_base.len()];
    for ob in obs.iter() {
        per_view[ob.view] += 1;
    }
    let weak: Vec<bool> = per_view
        .iter()
        .map(|&n| n < WEAK_VIEW_OBSERVATIONS)
        .collect();
    if !weak.iter().any(|w| *w) {
        return Vec::new();
    }
    let (cam, x) = apply(model, &[0.0; GLOBALS]);
    let corrections = |v: usize| model.pose_corrections.get(v).copied().unwrap_or([0.0; 6]);
    let cam_from_base: Vec<Rigid> = (0..hand_from_base.len())
        .map(|v| x * corrected(&hand_from_base[v], &corrections(v), &[0.0; 6]))
        .collect();
    let found: Vec<Option<Point3<f64>>> = candidates
        .par_iter()
        .map(|track| {
            if track.len() < 2 || !track.iter().any(|(v, _)| weak.get(*v) == Some(&true)) {
                return None;
            }
            let views: Vec<(Rigid, [f64; 2])> =
                track.iter().map(|(v, p)| (cam_from_base[*v], *p)).collect();
            let q = triangulate_metric(&cam, &views)?;
            let mut rays = Vec::with_capacity(views.len());
            for (pose, px) in &views {
                let in_cam = pose * q;
                let p = cam.project(&in_cam)?;
                if in_cam.z <= 0.0 || (p.x - px[0]).hypot(p.y - px[1]) > o.max_reprojection_px {
                    return None;
                }
                // The ray from the camera centre to the point, in the base frame.
                rays.push((q - pose.inverse() * Point3::origin()).normalize());
            }
            let widest = rays
                .iter()
                .flat_map(|a| rays.iter().map(move |b| a.angle(b)))
                .fold(0.0, f64::max);
            (widest.to_degrees() >= MIN_TRIANGULATION_DEG).then_some(q)
        })
        .collect();
    let mut added = Vec::new();
    for (k, q) in found.into_iter().enumerate() {
        let Some(q) = q else { continue };
        let point = model.points.len();
        model.points.push(q);
        for (v, p) in &candidates[k] {
            obs.push(MetricObs {
                view: *v,
                point,
                x: *p,
            });
        }
        added.push(k);
    }
    added
}

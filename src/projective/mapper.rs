//! The incremental projective mapper: every view and every track in one projective frame
//! (the paper's section 2), grown from a two-view reconstruction ([`super::init`]).
//!
//! - Next view ([`Model::next_view`]): the unregistered view that sees the most reconstructed
//!   points, its camera by the DLT inside the generic RANSAC ([`ResectionEstimator`]).
//! - Triangulation ([`Model::triangulate_new`]): every track seen by two registered views.
//! - Adjustment: a global one ([`Model::bundle`], with the shared radial distortion from the
//!   fourth view on) whenever the model has grown by `bundle_growth` (at least `bundle_every`
//!   views), and at once when a new view reprojects worse than `bundle_trigger_ratio` times the
//!   last global RMS (several poorly placed views can drive the model into a wrong minimum that
//!   still fits the images). Optionally (`local_bundle_views`), as fast incremental SfM
//!   schedules it: the new view's camera refined alone ([`super::refine_camera`]), then a local
//!   adjustment ([`Model::bundle_local`]: the new view and its most connected neighbours move,
//!   the rest holds, Cauchy's loss as the view's mismatches are not filtered yet), whose cost
//!   does not grow with the model; the trigger then judges the view after it.
//!   These intermediate adjustments, local and global, stop at a relative decrease of the cost
//!   of `intermediate_function_tolerance` (0.1 %): they keep the model close enough for the
//!   next resections and pixel-sized filters. So does the first of the two final adjustments,
//!   which serves the last filter; the second converges fully.
//! - Filtering ([`Model::filter`]): observations reprojecting worse than a bound are removed,
//!   points left with fewer than two dropped; after each adjustment, and optionally
//!   (`filter_new_view`) for each new view as soon as it is registered.
//! - Views that could not be resected are tried again whenever they see more reconstructed
//!   points than when they failed (after an adjustment has triangulated more of the scene).
//! - [`reconstruct`]: when a model stalls before it holds every view, further initial pairs are
//!   tried (up to `initial_pairs`) and the model with the most views is kept, as COLMAP's
//!   incremental mapper does with its initial pair search.

use nalgebra::{Matrix3x4, Vector4};
use serde::{Deserialize, Serialize};

use crate::estimators::ransac::{ransac, RansacOptions};
use crate::util::progress::Bar;

use super::bundle::{adjust_with, BundleOptions, BundleReport, Loss, Obs, Problem};
use super::distortion::RadialDistortion;
use super::init::{two_view, InitOptions, PairCandidate, TwoView};
use super::{
    refine_camera, reprojection_errors, triangulate, Observation2d3d, ResectionEstimator, Track,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProjectiveOptions {
    /// RANSAC of the DLT resection (reprojection error, px).
    pub resection: RansacOptions,
    /// Fewest inliers of a resection.
    pub min_resection_inliers: usize,
    /// Largest reprojection error of an observation kept, px.
    pub max_reprojection_px: f64,
    /// Bundle adjustment once the model has grown by this many views and by `bundle_growth`
    /// (a geometric schedule: the cost of an adjustment grows with the model).
    pub bundle_every: usize,
    pub bundle_growth: f64,
    /// Estimate the shared radial distortion.
    pub distortion: bool,
    /// An intermediate adjustment also runs as soon as a newly registered view reprojects
    /// (RMS) worse than this many times the last adjustment's RMS, whatever `bundle_every`
    /// says.
    pub bundle_trigger_ratio: f64,
    /// Iteration cap of the intermediate adjustments, local and global (the final one uses
    /// `bundle`'s).
    pub intermediate_iterations: usize,
    /// The intermediate adjustments (local and global, and the first of the two final ones)
    /// stop once an iteration lowers the cost by less than this fraction of it (the last
    /// adjustment uses `bundle`'s tolerance). They only keep the model close enough for the
    /// next resections and filters, whose thresholds are pixels: past a decrease of 0.1 % an
    /// iteration moves the RMS by under 0.05 % of itself.
    pub intermediate_function_tolerance: f64,
    /// Views the local adjustment after each new view moves: the new one and its most
    /// connected registered neighbours (by shared points), 6 as COLMAP's. 0: no local
    /// adjustment, every intermediate adjustment global (a cost that grows with the model at
    /// every trigger).
    pub local_bundle_views: usize,
    /// Filter a new view's observations (as the adjustments' filter does) as soon as it is
    /// registered, so that its mismatches neither enter an adjustment nor set off the trigger:
    /// the trigger then answers a view that is badly placed, not one with a few gross
    /// mismatches. Views this lets into the model that do not agree with the robot motions
    /// are the upgrade's outliers (`upgrade::solve_robust`).
    pub filter_new_view: bool,
    /// The reconstruction is refused as planar when, distortion removed, a homography explains
    /// more than this share of the initial pair's matches (within 1 px). Lens distortion hides
    /// a plane from the match stage's homography test; here it is undone.
    pub planar_share: f64,
    /// Initial pairs tried, best first, while the model stalls before holding every view.
    pub initial_pairs: usize,
    pub bundle: BundleOptions,
}

impl Default for ProjectiveOptions {
    fn default() -> Self {
        ProjectiveOptions {
            resection: RansacOptions {
                threshold: 4.0,
                ..Default::default()
            },
            min_resection_inliers: 20,
            max_reprojection_px: 2.0,
            bundle_every: 3,
            bundle_growth: 1.4,
            distortion: true,
            bundle_trigger_ratio: 3.0,
            intermediate_iterations: 10,
            intermediate_function_tolerance: 1e-3,
            local_bundle_views: 6,
            filter_new_view: true,
            planar_share: 0.9,
            initial_pairs: 5,
            bundle: BundleOptions::default(),
        }
    }
}

impl ProjectiveOptions {
    pub fn validate(&self) -> Result<(), String> {
        if self.min_resection_inliers < 6 {
            return Err("projective.min_resection_inliers must be at least 6 (the DLT)".into());
        }
        if !(self.max_reprojection_px > 0.0) || !(self.resection.threshold > 0.0) {
            return Err(
                "projective.max_reprojection_px and projective.resection.threshold must be positive"
                    .into(),
            );
        }
        if self.initial_pairs == 0 {
            return Err("projective.initial_pairs must be at least 1".into());
        }
        if !(self.bundle_growth >= 1.0) || !(self.bundle_trigger_ratio > 1.0) {
            return Err(
                "projective.bundle_growth must be >= 1 and bundle_trigger_ratio > 1".into(),
            );
        }
        if !(0.0..=1.0).contains(&self.planar_share) {
            return Err("projective.planar_share must lie in [0, 1]".into());
        }
        if !(self.intermediate_function_tolerance >= 0.0
            && self.intermediate_function_tolerance < 1.0)
        {
            return Err("projective.intermediate_function_tolerance must lie in [0, 1)".into());
        }
        if self.bundle_every == 0 || self.intermediate_iterations == 0 {
            return Err(
                "projective.bundle_every and projective.intermediate_iterations must be at least 1"
                    .into(),
            );
        }
        self.resection.validate("projective.resection")?;
        self.bundle.validate("projective.bundle")
    }
}

/// Floor of the RMS the trigger of intermediate adjustments compares with, px.
const MIN_TRIGGER_RMS_PX: f64 = 0.2;

/// A growing projective model.
#[derive(Debug, Clone)]
pub struct Model {
    pub cams: Vec<Option<Matrix3x4<f64>>>,
    /// Track -> point.
    pub points: Vec<Option<Vector4<f64>>>,
    /// Per track, its observations (image, x, y) still in use.
    pub obs: Vec<Vec<(usize, [f64; 2])>>,
    pub distortion: RadialDistortion,
    /// The initial pair, whose first camera is the gauge.
    pub initial: (usize, usize),
    /// Why each view is not (yet) in the model, and how many reconstructed points it saw then.
    pub failed: Vec<Option<(String, usize)>>,
    /// (views, RMS before, RMS after) of every global adjustment.
    pub history: Vec<(usize, f64, f64)>,
    /// Iterations of the global adjustments in all.
    pub global_iterations: usize,
    /// Local adjustments run, and their iterations in all.
    pub local_adjustments: usize,
    pub local_iterations: usize,
}

impl Model {
    /// The share of the initial pair's correspondences (distortion removed) that one
    /// homography explains (RANSAC under `ransac`): a plane, seen through a distorting lens,
    /// passes the match stage's homography test; with the estimated distortion removed it
    /// does not.
    pub fn initial_pair_homography_share(&self, options: &RansacOptions) -> f64 {
        let (ia, ib) = self.initial;
        let corr: Vec<crate::estimators::Correspondence> = self
            .obs
            .iter()
            .filter_map(|t| {
                let pa = t.iter().find(|o| o.0 == ia)?;
                let pb = t.iter().find(|o| o.0 == ib)?;
                Some(crate::estimators::Correspondence {
                    x1: self.distortion.undistort(pa.1),
                    x2: self.distortion.undistort(pb.1),
                })
            })
            .collect();
        let h = ransac(
            &crate::estimators::homography::HomographyEstimator::new(&corr),
            &corr,
            options,
        );
        h.num_inliers as f64 / corr.len().max(1) as f64
    }

    /// The model of a two-view reconstruction.
    pub fn new(
        tracks: &[Track],
        n_images: usize,
        init: &TwoView,
        distortion: RadialDistortion,
    ) -> Model {
        let mut m = Model {
            cams: vec![None; n_images],
            points: vec![None; tracks.len()],
            obs: tracks
                .iter()
                .map(|t| t.iter().map(|o| (o.image, o.x)).collect())
                .collect(),
            distortion,
            initial: (init.a, init.b),
            failed: vec![None; n_images],
            history: Vec::new(),
            global_iterations: 0,
            local_adjustments: 0,
            local_iterations: 0,
        };
        m.cams[init.a] = Some(init.cameras[0]);
        m.cams[init.b] = Some(init.cameras[1]);
        for (t, s) in &init.points {
            if *t < m.points.len() {
                m.points[*t] = Some(*s);
            }
        }
        m
    }

    pub fn registered(&self) -> usize {
        self.cams.iter().filter(|c| c.is_some()).count()
    }

    /// Reconstructed points each view sees.
    pub fn visible_counts(&self) -> Vec<usize> {
        let mut counts = vec![0usize; self.cams.len()];
        for (t, p) in self.points.iter().enumerate() {
            if p.is_some() {
                for ob in &self.obs[t] {
                    counts[ob.0] += 1;
                }
            }
        }
        counts
    }

    /// The unregistered view seeing the most reconstructed points, among those not failed or
    /// seeing more points than when they failed.
    pub fn next_view(&self) -> Option<usize> {
        let counts = self.visible_counts();
        (0..self.cams.len())
            .filter(|&i| self.cams[i].is_none())
            .filter(|&i| self.failed[i].as_ref().is_none_or(|f| counts[i] > f.1))
            .max_by_key(|&i| (counts[i], std::cmp::Reverse(i)))
    }

    /// The view's 2-D / projective 3-D correspondences.
    fn correspondences(&self, v: usize) -> Vec<Observation2d3d> {
        (0..self.obs.len())
            .filter_map(|t| {
                let s = self.points[t]?;
                self.obs[t]
                    .iter()
                    .find(|ob| ob.0 == v)
                    .map(|ob| Observation2d3d {
                        x: self.distortion.undistort(ob.1),
                        s,
                    })
            })
            .collect()
    }

    /// Resects view `v`; on failure records why (and returns false).
    pub fn register(&mut self, v: usize, o: &ProjectiveOptions) -> bool {
        let data = self.correspondences(v);
        tracing::debug!(target: "armcal::projective", view = v, points = data.len(), "resecting");
        if data.len() < o.min_resection_inliers {
            self.failed[v] = Some((
                format!(
                    "sees {} reconstructed points, fewer than {}",
                    data.len(),
                    o.min_resection_inliers
                ),
                data.len(),
            ));
            return false;
        }
        let r = ransac(
            &ResectionEstimator::new(&data),
            &data,
            &RansacOptions {
                seed: o.resection.seed ^ v as u64,
                ..o.resection.clone()
            },
        );
        match r.model {
            Some(p) if r.num_inliers >= o.min_resection_inliers => {
                self.cams[v] = Some(p);
                self.failed[v] = None;
                true
            }
            _ => {
                tracing::debug!(target: "armcal::projective", view = v, inliers = r.num_inliers, points = data.len(), "resection failed");
                self.failed[v] = Some((
                    format!(
                        "the DLT resection found {} inliers among {} points, fewer than {}",
                        r.num_inliers,
                        data.len(),
                        o.min_resection_inliers
                    ),
                    data.len(),
                ));
                false
            }
        }
    }

    /// RMS reprojection of one view's observations of reconstructed points, px (0 if none).
    /// The RMS, not a median: the wrong minimum starts with views whose errors are mostly
    /// small and partly large.
    pub fn view_rms(&self, v: usize) -> f64 {
        let Some(cam) = self.cams[v] else { return 0.0 };
        let (mut sq, mut n) = (0.0, 0usize);
        for (t, p) in self.points.iter().enumerate() {
            let Some(s) = p else { continue };
            for ob in self.obs[t].iter().filter(|ob| ob.0 == v) {
                let q = cam * s;
                if q.z.abs() < 1e-12 {
                    continue;
                }
                let u = self.distortion.undistort(ob.1);
                sq += (q.x / q.z - u[0]).powi(2) + (q.y / q.z - u[1]).powi(2);
                n += 1;
            }
        }
        if n == 0 {
            0.0
        } else {
            (sq / n as f64).sqrt()
        }
    }

    /// Triangulates every track seen by two registered views that has no point yet, keeping
    /// the points that reproject within `max_px` in all of them.
    pub fn triangulate_new(&mut self, max_px: f64) {
        let t2 = max_px * max_px;
        for t in 0..self.obs.len() {
            if self.points[t].is_some() {
                continue;
            }
            let seen: Vec<(usize, [f64; 2])> = self.obs[t]
                .iter()
                .filter(|o| self.cams[o.0].is_some())
                .map(|o| (o.0, self.distortion.undistort(o.1)))
                .collect();
            if seen.len() < 2 {
                continue;
            }
            let cams: Vec<&Matrix3x4<f64>> = seen
                .iter()
                .filter_map(|o| self.cams[o.0].as_ref())
                .collect();
            let xs: Vec<[f64; 2]> = seen.iter().map(|o| o.1).collect();
            if let Some(s) = triangulate(&cams, &xs) {
                if reprojection_errors(&cams, &xs, &s).iter().all(|e| *e <= t2) {
                    self.points[t] = Some(s);
                }
            }
        }
    }

    /// The projective bundle adjustment of every registered view and reconstructed point.
    pub fn bundle(&mut self, distortion: bool, o: &BundleOptions, bar: &dyn Bar) -> BundleReport {
        let free: Vec<bool> = self.cams.iter().map(|c| c.is_some()).collect();
        let pts: Vec<usize> = (0..self.points.len())
            .filter(|&t| self.points[t].is_some())
            .collect();
        let report = self.adjust(&free, &pts, distortion, o, bar);
        self.global_iterations += report.iterations.len();
        self.history.push((
            self.registered(),
            report.initial_rms_px,
            report.final_rms_px,
        ));
        report
    }

    /// The registered views sharing the most reconstructed points with view `v` (at most `k`,
    /// most shared first, ties by index).
    pub fn neighbours(&self, v: usize, k: usize) -> Vec<usize> {
        let mut shared = vec![0usize; self.cams.len()];
        for (t, p) in self.points.iter().enumerate() {
            if p.is_none() || !self.obs[t].iter().any(|o| o.0 == v) {
                continue;
            }
            for o in &self.obs[t] {
                if o.0 != v && self.cams[o.0].is_some() {
                    shared[o.0] += 1;
                }
            }
        }
        let mut order: Vec<usize> = (0..self.cams.len()).filter(|&c| shared[c] > 0).collect();
        order.sort_by_key(|&c| (std::cmp::Reverse(shared[c]), c));
        order.truncate(k);
        order
    }

    /// The local adjustment after view `v` joined: `v` and its `neighbours` most connected
    /// views move, with every point they see; the other views that see those points hold
    /// still (they fix the gauge, with the initial camera) and so does the distortion. A new
    /// view's DLT camera is refined at once, at a cost that does not grow with the model (as
    /// COLMAP's local bundle adjustment after each registration).
    pub fn bundle_local(
        &mut self,
        v: usize,
        neighbours: usize,
        o: &BundleOptions,
        bar: &dyn Bar,
    ) -> BundleReport {
        let mut free = vec![false; self.cams.len()];
        free[v] = true;
        for c in self.neighbours(v, neighbours) {
            free[c] = true;
        }
        let pts: Vec<usize> = (0..self.points.len())
            .filter(|&t| self.points[t].is_some() && self.obs[t].iter().any(|o| free[o.0]))
            .collect();
        let report = self.adjust(&free, &pts, false, o, bar);
        self.local_adjustments += 1;
        self.local_iterations += report.iterations.len();
        report
    }

    /// Adjusts the `free` views and the points `pts` against every observation of those points
    /// by a registered view; the other views (and the initial pair's first) hold still.
    fn adjust(
        &mut self,
        free: &[bool],
        pts: &[usize],
        distortion: bool,
        o: &BundleOptions,
        bar: &dyn Bar,
    ) -> BundleReport {
        let gauge = self.initial.0;
        let mut used = vec![false; self.cams.len()];
        for &t in pts {
            for ob in &self.obs[t] {
                if self.cams[ob.0].is_some() {
                    used[ob.0] = true;
                }
            }
        }
        let cam_ids: Vec<usize> = (0..self.cams.len())
            .filter(|&c| self.cams[c].is_some() && (used[c] || free[c]))
            .collect();
        let mut cam_slot = vec![usize::MAX; self.cams.len()];
        for (k, &c) in cam_ids.iter().enumerate() {
            cam_slot[c] = k;
        }
        let mut obs = Vec::new();
        for (k, &t) in pts.iter().enumerate() {
            for ob in &self.obs[t] {
                if cam_slot[ob.0] != usize::MAX {
                    obs.push(Obs {
                        cam: cam_slot[ob.0],
                        point: k,
                        x: ob.1,
                    });
                }
            }
        }
        let mut problem = Problem {
            cams: cam_ids.iter().filter_map(|&c| self.cams[c]).collect(),
            points: pts.iter().filter_map(|&t| self.points[t]).collect(),
            obs,
            fixed: cam_ids.iter().map(|&c| c == gauge || !free[c]).collect(),
            distortion: self.distortion,
            estimate_distortion: distortion,
        };
        let report = adjust_with(&mut problem, o, &|it| {
            bar.message(format!(
                "bundle adjustment: cost {:.4e}, RMS {:.3} px",
                it.cost, it.rms_px
            ))
        });
        for (k, &c) in cam_ids.iter().enumerate() {
            if free[c] {
                self.cams[c] = Some(problem.cams[k]);
            }
        }
        for (k, &t) in pts.iter().enumerate() {
            self.points[t] = Some(problem.points[k]);
        }
        self.distortion = problem.distortion;
        report
    }

    /// Removes observations worse than `max_px`, and points left with fewer than two.
    pub fn filter(&mut self, max_px: f64) -> usize {
        self.filter_views(max_px, |_| true)
    }

    /// [`Self::filter`] on the observations of the views `judge` accepts only.
    pub fn filter_views(&mut self, max_px: f64, judge: impl Fn(usize) -> bool) -> usize {
        let t2 = max_px * max_px;
        let mut removed = 0;
        for t in 0..self.obs.len() {
            let Some(s) = self.points[t] else { continue };
            let before = self.obs[t].len();
            let (cams, d) = (&self.cams, &self.distortion);
            self.obs[t].retain(|o| match &cams[o.0] {
                Some(p) if judge(o.0) => {
                    reprojection_errors(&[p], &[d.undistort(o.1)], &s)[0] <= t2
                }
                _ => true,
            });
            removed += before - self.obs[t].len();
            if self.registered_observers(t) < 2 {
                self.points[t] = None;
            }
        }
        removed
    }

    /// How many registered views observe track `t`.
    fn registered_observers(&self, t: usize) -> usize {
        self.obs[t]
            .iter()
            .filter(|o| self.cams[o.0].is_some())
            .count()
    }

    /// [`Self::filter`] at `max_px`, then [`Self::drop_weak_views`] below `min_observations`:
    /// what follows every adjustment. Returns the observations removed.
    pub fn prune(&mut self, max_px: f64, min_observations: usize) -> usize {
        let removed = self.filter(max_px);
        self.drop_weak_views(min_observations);
        removed
    }

    /// Unregisters every view but the gauge view that the filters have left with fewer than
    /// `min` observations of reconstructed points (a camera resected on more may keep too few
    /// once its mismatches are gone, and 11 degrees of freedom on a handful of points fit them
    /// exactly whatever the camera); its reason is recorded, so it is retried once it sees more
    /// points. Points left in fewer than two registered views lose their position. Returns the
    /// views unregistered.
    pub fn drop_weak_views(&mut self, min: usize) -> Vec<usize> {
        let counts = self.visible_counts();
        let weak: Vec<usize> = (0..self.cams.len())
            .filter(|&v| self.cams[v].is_some() && v != self.initial.0 && counts[v] < min)
            .collect();
        for &v in &weak {
            tracing::debug!(target: "armcal::projective", view = v, observations = counts[v], "view unregistered: too few observations left");
            self.cams[v] = None;
            self.failed[v] = Some((
                format!(
                    "kept {} observations after the outlier filter, fewer than {min}",
                    counts[v]
                ),
                counts[v],
            ));
        }
        if !weak.is_empty() {
            for t in 0..self.obs.len() {
                if self.registered_observers(t) < 2 {
                    self.points[t] = None;
                }
            }
        }
        weak
    }

    /// Grows the model one view at a time until no view can be added, with the adjustments of
    /// the module's schedule: global by growth or by the trigger, and local after each new
    /// view where `local_bundle_views` asks for them.
    pub fn grow(&mut self, init_rms_px: f64, o: &ProjectiveOptions, bar: &dyn Bar) {
        let mut last_bundle = self.registered();
        let mut last_rms = init_rms_px.max(MIN_TRIGGER_RMS_PX);
        let quick = BundleOptions {
            max_iterations: o.intermediate_iterations,
            function_tolerance: o.intermediate_function_tolerance,
            ..o.bundle.clone()
        };
        // The local adjustment meets a new view's observations before any filter has: its
        // mismatches, tens of pixels off, count by Cauchy's loss at the filter's scale.
        let local = BundleOptions {
            loss: Loss::Cauchy,
            loss_scale: o.max_reprojection_px,
            ..quick.clone()
        };
        while let Some(v) = self.next_view() {
            if !self.register(v, o) {
                continue;
            }
            bar.inc(1);
            let registered = self.registered();
            self.triangulate_new(o.max_reprojection_px * 2.0);
            if o.filter_new_view {
                // The resection's RANSAC kept the view's mismatches with points not yet in it
                // and its threshold's stragglers: out before any adjustment meets them.
                self.filter_views(o.max_reprojection_px * 2.0, |c| c == v);
            }
            let grown = registered >= last_bundle + o.bundle_every
                && registered as f64 >= last_bundle as f64 * o.bundle_growth;
            let local_schedule = o.local_bundle_views > 0;
            if local_schedule {
                // The DLT minimises an algebraic error: the camera refined alone first.
                if let Some(p) = self.cams[v] {
                    let data = self.correspondences(v);
                    self.cams[v] = Some(refine_camera(&p, &data, o.resection.threshold));
                }
                if !grown {
                    self.bundle_local(v, o.local_bundle_views - 1, &local, bar);
                    self.prune(o.max_reprojection_px * 2.0, o.min_resection_inliers);
                    self.triangulate_new(o.max_reprojection_px * 2.0);
                }
            }
            // Without local adjustments the trigger judges the view as resected; with them,
            // once its local adjustment (robust: its mismatches cannot pull it) and the filter
            // are done. Either way a view that reprojects badly sits in a model only a global
            // adjustment can put right.
            let triggered = self.view_rms(v) > o.bundle_trigger_ratio * last_rms;
            if grown || triggered {
                let rep = self.bundle(o.distortion && registered >= 4, &quick, bar);
                self.prune(o.max_reprojection_px * 2.0, o.min_resection_inliers);
                // Points the adjusted cameras now agree on; views that failed see them.
                self.triangulate_new(o.max_reprojection_px * 2.0);
                last_bundle = registered;
                last_rms = rep.final_rms_px.max(MIN_TRIGGER_RMS_PX);
            }
        }
    }
}

/// One initial pair tried.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Attempt {
    pub a: usize,
    pub b: usize,
    /// Views the model grew to (0 where the pair gave no two-view reconstruction).
    pub registered: usize,
    pub note: String,
}

/// The incremental reconstruction from the first initial pair that grows to every view, or
/// the largest of up to `o.initial_pairs` tried (the given `first`, then the `candidates` in
/// order), before the final adjustments. Returns the model (None if no pair gave one) and
/// every attempt.
pub fn reconstruct(
    tracks: &[Track],
    n_images: usize,
    distortion: RadialDistortion,
    first: Option<&TwoView>,
    candidates: &[PairCandidate],
    init: &InitOptions,
    o: &ProjectiveOptions,
    bar: &dyn Bar,
) -> (Option<Model>, Vec<Attempt>) {
    let mut attempts = Vec::new();
    let mut best: Option<Model> = None;
    let mut pairs: Vec<(usize, usize)> = first.iter().map(|t| (t.a, t.b)).collect();
    for c in candidates {
        if !pairs.contains(&(c.a, c.b)) {
            pairs.push((c.a, c.b));
        }
    }
    for (k, &(a, b)) in pairs.iter().take(o.initial_pairs).enumerate() {
        let tv = match (k, first) {
            (0, Some(t)) => Ok(t.clone()),
            _ => two_view(tracks, a, b, init),
        };
        let tv = match tv {
            Ok(tv) => tv,
            Err(e) => {
                attempts.push(Attempt {
                    a,
                    b,
                    registered: 0,
                    note: e.to_string(),
                });
                continue;
            }
        };
        let mut model = Model::new(tracks, n_images, &tv, distortion);
        model.grow(tv.rms_px, o, bar);
        let registered = model.registered();
        tracing::debug!(target: "armcal::projective", a, b, registered, "initial pair tried");
        attempts.push(Attempt {
            a,
            b,
            registered,
            note: format!("{registered} of {n_images} views"),
        });
        if best.as_ref().is_none_or(|m| registered > m.registered()) {
            best = Some(model);
        }
        if registered == n_images {
            break;
        }
    }
    (best, attempts)
}

/// Why view `i` is not in the model: the resection's failure, or that it was never tried.
pub fn unregistered_reason(m: &Model, i: usize) -> String {
    m.failed[i]
        .as_ref()
        .map(|f| f.0.clone())
        .unwrap_or_else(|| "not tried: the registration stopped before reaching it".into())
}

/// The projective reconstruction of a sequence, accepted: the model after its final
/// adjustments, and what they found.
pub struct Reconstruction {
    pub model: Model,
    /// Every initial pair tried.
    pub attempts: Vec<Attempt>,
    /// The last global adjustment.
    pub report: BundleReport,
    /// Observations the filter between the final adjustments removed.
    pub removed: usize,
    /// The share of the initial pair's matches a homography explains, distortion removed.
    pub homography_share: f64,
}

/// The whole projective stage's mathematics: [`reconstruct`] from `first` (or the
/// `candidates`), refused where fewer than three views or half of them register; then two
/// global adjustments with a filter and a triangulation between (the first to the
/// intermediate adjustments' tolerance, the second to convergence), and the planar-scene test
/// (a plane seen through a distorting lens passes the match stage's homography test; with the
/// estimated distortion removed it does not). `names` name the views in the errors.
pub fn reconstruct_sequence(
    tracks: &[Track],
    names: &[String],
    distortion: RadialDistortion,
    (first, candidates): (Option<&TwoView>, &[PairCandidate]),
    init: &InitOptions,
    o: &ProjectiveOptions,
    bar: &dyn Bar,
) -> Result<Reconstruction, ProjectiveError> {
    let n = names.len();
    let (model, attempts) = reconstruct(tracks, n, distortion, first, candidates, init, o, bar);
    let too_few = |m: Option<&Model>| ProjectiveError::TooFewViews {
        registered: m.map(|m| m.registered()).unwrap_or(0),
        total: n,
        tried: attempts.len(),
        need: o.min_resection_inliers,
        reasons: m
            .map(|m| {
                (0..n)
                    .filter(|&i| m.cams[i].is_none())
                    .map(|i| format!("{} ({})", names[i], unregistered_reason(m, i)))
                    .collect::<Vec<_>>()
                    .join(", ")
            })
            .unwrap_or_default(),
    };
    let Some(mut model) = model else {
        return Err(too_few(None));
    };
    let registered = model.registered();
    if registered < 3 || registered * 2 < n {
        return Err(too_few(Some(&model)));
    }
    // The first of the two serves the filter, whose bound is in pixels: it stops at the
    // intermediate adjustments' tolerance, and the second converges fully.
    let before_filter = BundleOptions {
        function_tolerance: o.intermediate_function_tolerance,
        ..o.bundle.clone()
    };
    model.bundle(o.distortion, &before_filter, bar);
    let removed = model.prune(o.max_reprojection_px, o.min_resection_inliers);
    model.triangulate_new(o.max_reprojection_px);
    let report = model.bundle(o.distortion, &o.bundle, bar);
    let homography_share = model.initial_pair_homography_share(&RansacOptions {
        threshold: 1.0,
        ..o.resection.clone()
    });
    if homography_share > o.planar_share {
        let (a, b) = model.initial;
        return Err(ProjectiveError::Planar {
            a: names[a].clone(),
            b: names[b].clone(),
            share: 100.0 * homography_share,
            limit: 100.0 * o.planar_share,
        });
    }
    Ok(Reconstruction {
        model,
        attempts,
        report,
        removed,
        homography_share,
    })
}

/// Why the projective reconstruction is refused.
#[derive(Debug, thiserror::Error)]
pub enum ProjectiveError {
    #[error("the scene is planar: with the lens distortion removed, a homography explains {share:.0}% of the matches of {a} / {b} (limit {limit:.0}%); a plane does not determine the structure: add objects off the plane")]
    Planar {
        a: String,
        b: String,
        share: f64,
        limit: f64,
    },
    #[error("only {registered} of {total} views could be reconstructed from any of {tried} initial pairs; the views left out: {reasons}. Views need {need} points they share with the others: add views between them, or more texture")]
    TooFewViews {
        registered: usize,
        total: usize,
        tried: usize,
        need: usize,
        reasons: String,
    },
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::projective::init::two_view;
    use crate::projective::tests::rnd;
    use crate::projective::{project, TrackObs};
    use crate::util::progress::{Progress, Silent};
    use nalgebra::{Matrix3, Rotation3, Vector3};

    /// `n` metric cameras on an arc around a box of points, as pinhole 640x480 images.
    fn cameras(n: usize) -> Vec<Matrix3x4<f64>> {
        let k = Matrix3::new(800.0, 0.0, 320.0, 0.0, 800.0, 240.0, 0.0, 0.0, 1.0);
        (0..n)
            .map(|c| {
                let a = 0.08 * c as f64 - 0.04 * n as f64;
                let r = Rotation3::from_scaled_axis(Vector3::new(0.02 * (c % 3) as f64, a, 0.0));
                let centre =
                    Vector3::new(1500.0 * a.sin(), 30.0 * (c % 2) as f64, -1500.0 * a.cos());
                let t = -(r.matrix() * centre);
                let mut rt = Matrix3x4::zeros();
                rt.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
                rt.set_column(3, &t);
                k * rt
            })
            .collect()
    }

    /// Tracks of `points` random points in a box, seen by the views `seen(point)` returns.
    fn tracks(
        cams: &[Matrix3x4<f64>],
        points: usize,
        seen: &dyn Fn(usize) -> Vec<usize>,
        seed: u64,
    ) -> Vec<Track> {
        (0..points)
            .map(|j| {
                let s = Vector4::new(
                    rnd(j as u64 + seed, 1) * 800.0 - 400.0,
                    rnd(j as u64 + seed, 2) * 600.0 - 300.0,
                    rnd(j as u64 + seed, 3) * 600.0 - 300.0,
                    1.0,
                );
                seen(j)
                    .into_iter()
                    .filter_map(|v| {
                        project(&cams[v], &s).map(|x| TrackObs {
                            image: v,
                            feature: j as u32,
                            x,
                        })
                    })
                    .collect()
            })
            .collect()
    }

    fn options() -> ProjectiveOptions {
        ProjectiveOptions {
            distortion: false,
            ..Default::default()
        }
    }

    /// A model grown from a good pair holds every view, and reprojects its noise-free tracks.
    #[test]
    fn a_model_grows_to_every_view_from_a_pair() {
        let cams = cameras(6);
        let t = tracks(&cams, 300, &|_| (0..6).collect(), 0);
        let tv = two_view(&t, 0, 3, &InitOptions::default()).unwrap();
        let bar = Silent.bar("t", "views", 0);
        let mut m = Model::new(&t, 6, &tv, RadialDistortion::none(640, 480));
        m.grow(tv.rms_px, &options(), bar.as_ref());
        assert_eq!(m.registered(), 6);
        for v in 0..6 {
            assert!(m.view_rms(v) < 1e-3, "view {v}: {}", m.view_rms(v));
        }
    }

    /// The whole reconstruction accepts a sequence whose views all register, and refuses one
    /// where fewer than half do, naming the views left out.
    #[test]
    fn a_sequence_is_refused_when_fewer_than_half_its_views_register() {
        let cams = cameras(6);
        let names: Vec<String> = (0..6).map(|i| format!("v{i}.png")).collect();
        let bar = Silent.bar("t", "views", 0);
        let run = |t: &[Track]| {
            let tv = two_view(t, 0, 1, &InitOptions::default()).unwrap();
            reconstruct_sequence(
                t,
                &names,
                RadialDistortion::none(640, 480),
                (Some(&tv), &[]),
                &InitOptions::default(),
                &options(),
                bar.as_ref(),
            )
        };
        let all = tracks(&cams, 300, &|_| (0..6).collect(), 0);
        let r = run(&all).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.model.registered(), 6);
        assert!(r.report.final_rms_px < 1e-3, "{}", r.report.final_rms_px);
        // Views 2 to 5 see no point: only the pair registers.
        let pair = tracks(&cams, 300, &|_| vec![0, 1], 0);
        let e = run(&pair).err().expect("refused");
        let text = e.to_string();
        assert!(
            text.starts_with("only 2 of 6 views could be reconstructed from any of 1 initial pairs; the views left out: v2.png ("),
            "{text}"
        );
    }

    /// The first pair sees a corner of the sequence that links to nothing else (views 4, 5 share
    /// points only with each other); the mapper tries the next pair and keeps the larger model,
    /// naming why the views it could not add are out.
    #[test]
    fn a_stalled_model_makes_way_for_the_next_initial_pair() {
        let cams = cameras(6);
        let t = tracks(
            &cams,
            400,
            &|j| {
                if j < 150 {
                    vec![4, 5]
                } else {
                    vec![0, 1, 2, 3]
                }
            },
            7,
        );
        let first = two_view(&t, 4, 5, &InitOptions::default()).unwrap();
        let candidates = [PairCandidate {
            a: 0,
            b: 2,
            common_tracks: 250,
            homography_share: 0.1,
            connectivity: 1.0,
            score: 1.0,
        }];
        let bar = Silent.bar("t", "views", 0);
        let (model, attempts) = reconstruct(
            &t,
            6,
            RadialDistortion::none(640, 480),
            Some(&first),
            &candidates,
            &InitOptions::default(),
            &options(),
            bar.as_ref(),
        );
        let m = model.unwrap();
        assert_eq!(attempts.len(), 2);
        assert_eq!(
            (attempts[0].a, attempts[0].b, attempts[0].registered),
            (4, 5, 2)
        );
        assert_eq!(
            (attempts[1].a, attempts[1].b, attempts[1].registered),
            (0, 2, 4)
        );
        assert_eq!(m.initial, (0, 2));
        assert!(m.cams[4].is_none() && m.cams[5].is_none());
        let why = m.failed[4].as_ref().unwrap();
        assert!(
            why.0.starts_with("sees 0 reconstructed points"),
            "{}",
            why.0
        );
    }

    /// The local adjustment refines a disturbed new view against its neighbours and leaves
    /// every other view exactly where it was.
    #[test]
    fn the_local_adjustment_moves_only_the_new_view_and_its_neighbours() {
        let cams = cameras(8);
        // Consecutive views share points: view v sees the points of the windows around it.
        let t = tracks(
            &cams,
            600,
            &|j| {
                let c = j % 8;
                (c.saturating_sub(1)..(c + 2).min(8)).collect()
            },
            11,
        );
        let tv = two_view(&t, 3, 4, &InitOptions::default()).unwrap();
        let bar = Silent.bar("t", "views", 0);
        let mut m = Model::new(&t, 8, &tv, RadialDistortion::none(640, 480));
        m.grow(tv.rms_px, &options(), bar.as_ref());
        assert_eq!(m.registered(), 8);
        let nb = m.neighbours(6, 2);
        assert_eq!(nb.len(), 2);
        assert!(nb.contains(&5) && nb.contains(&7), "{nb:?}");
        let before = m.cams.clone();
        let (locals, globals) = (m.local_adjustments, m.history.len());
        let mut p = m.cams[6].unwrap();
        p[(0, 3)] += 0.01 * p[(0, 3)].abs().max(1.0);
        p[(1, 0)] *= 1.002;
        m.cams[6] = Some(p);
        let disturbed = m.view_rms(6);
        assert!(disturbed > 0.5, "{disturbed}");
        let rep = m.bundle_local(6, 2, &BundleOptions::default(), bar.as_ref());
        assert!(m.view_rms(6) < 1e-3, "{} (from {disturbed})", m.view_rms(6));
        assert!(rep.final_rms_px < 1e-3);
        for v in [0, 1, 2, 3, 4] {
            assert_eq!(m.cams[v], before[v], "view {v} moved");
        }
        assert_eq!(
            (m.local_adjustments, m.history.len()),
            (locals + 1, globals)
        );
    }

    /// Four views that see all of 100 points (noise seed `seed`), grown from views 0 and 1:
    /// every view registered.
    fn four_views_grown(seed: u64) -> Model {
        let cams = cameras(4);
        let t = tracks(&cams, 100, &|_| (0..4).collect(), seed);
        let tv = two_view(&t, 0, 1, &InitOptions::default()).unwrap();
        let mut m = Model::new(&t, 4, &tv, RadialDistortion::none(640, 480));
        let bar = Silent.bar("t", "views", 0);
        m.grow(tv.rms_px, &options(), bar.as_ref());
        assert_eq!(m.registered(), 4);
        m
    }

    /// A view the filter leaves with fewer observations than a resection needs is unregistered,
    /// with the reason, and tried again once it sees more (the gauge view excepted).
    #[test]
    fn a_view_left_with_too_few_observations_is_unregistered_until_it_sees_more() {
        let mut m = four_views_grown(5);
        assert!(m.drop_weak_views(20).is_empty());
        // As if the filter had removed all but 10 of view 3's observations.
        let mut kept = 0;
        for obs in m.obs.iter_mut() {
            if obs.iter().any(|o| o.0 == 3) {
                if kept < 10 {
                    kept += 1;
                } else {
                    obs.retain(|o| o.0 != 3);
                }
            }
        }
        assert_eq!(m.drop_weak_views(20), vec![3]);
        assert!(m.cams[3].is_none());
        let (reason, seen) = m.failed[3].clone().unwrap();
        assert_eq!(
            reason,
            "kept 10 observations after the outlier filter, fewer than 20"
        );
        assert_eq!(seen, 10);
        // The gauge view stays whatever its count; view 3 is retried once it sees more.
        assert!(m.drop_weak_views(1000).iter().all(|&v| v != m.initial.0));
        assert_eq!(m.next_view(), None);
    }

    /// Filtering removes the observations a wrong position gives, and drops a point left with
    /// fewer than two.
    #[test]
    fn filtering_removes_bad_observations() {
        let mut m = four_views_grown(3);
        assert_eq!(m.filter(2.0), 0);
        // Track 10: its observation in view 3 moved by 20 px; track 11: two of four; track 12:
        // three of four.
        m.obs[10][3].1[0] += 20.0;
        m.obs[11][2].1[1] += 20.0;
        m.obs[11][3].1[1] -= 20.0;
        for k in 1..4 {
            m.obs[12][k].1[0] += 20.0;
        }
        // A new view's filter judges that view's observations only: tracks 11 and 12 in
        // view 2.
        assert_eq!(m.filter_views(2.0, |c| c == 2), 2);
        assert_eq!(m.filter(2.0), 4);
        assert!(m.obs[10].iter().all(|o| o.0 != 3) && m.obs[10].len() == 3);
        assert!(m.points[11].is_some() && m.obs[11].len() == 2);
        assert!(m.points[12].is_none());
    }
}

//! Stage `projective`: every view and every track in one projective frame, refined by the
//! projective bundle adjustment (the paper's section 2).
//!
//! Starting from the two-view initialisation, views are added one at a time, the one that
//! sees the most reconstructed points first: its camera by the DLT inside the generic RANSAC
//! (`ResectionEstimator`), then every track seen by two registered views is triangulated. The
//! bundle adjustment runs whenever the model has grown by `bundle_growth` (at least
//! `bundle_every` views) and at the end, with the shared radial
//! distortion from the fourth view on; observations that reproject worse than
//! `max_reprojection_px` are then removed and the adjustment run once more. Views that cannot
//! be resected are named in the artifact with the reason.

use nalgebra::{Matrix3x4, Vector4};
use serde::{Deserialize, Serialize};

use crate::estimators::ransac::{ransac, RansacOptions};
use crate::options::Config;
use crate::projective::bundle::{adjust_with, BundleOptions, BundleReport, Obs, Problem};
use crate::projective::distortion::RadialDistortion;
use crate::projective::{reprojection_errors, triangulate, Observation2d3d, ResectionEstimator};
use crate::runner::{Stage, StageContext, Workspace};
use crate::util::npy::to_npy;
use crate::Error;

use super::features::{FeaturesArtifact, FEATURES_FILE};
use super::init::{load_init_points, InitArtifact, INIT_FILE};
use super::tracks::load_tracks;

pub const PROJECTIVE_FILE: &str = "projective.json";
pub const CAMERAS_FILE: &str = "cameras.npy";
pub const POINTS_FILE: &str = "points.npy";
pub const RESIDUALS_FILE: &str = "residuals.npy";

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
    /// says (on tabb1 most views do: the stage takes 18 s instead of 9).
    pub bundle_trigger_ratio: f64,
    /// Iteration cap of the intermediate adjustments (the final one uses `bundle`'s).
    pub intermediate_iterations: usize,
    /// The reconstruction is refused as planar when, distortion removed, a homography explains
    /// more than this share of the initial pair's matches (within 1 px). Lens distortion hides
    /// a plane from the match stage's homography test; here it is undone.
    pub planar_share: f64,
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
            planar_share: 0.9,
            bundle: BundleOptions::default(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Unregistered {
    pub image: String,
    pub reason: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProjectiveArtifact {
    pub images: Vec<String>,
    /// Whether each image's camera is in the reconstruction (its row of cameras.npy).
    pub registered: Vec<bool>,
    pub unregistered: Vec<Unregistered>,
    /// The camera held fixed (the gauge).
    pub fixed_camera: usize,
    pub distortion: RadialDistortion,
    pub distortion_max_correction_px: f64,
    pub points: usize,
    pub observations: usize,
    pub rms_px: f64,
    /// RMS per view, px (null for views not in the reconstruction).
    pub rms_per_view_px: Vec<Option<f64>>,
    pub removed_observations: usize,
    /// Share of the initial pair's matches a homography explains once distortion is removed.
    pub homography_share: f64,
    /// The final bundle adjustment's report (iteration log).
    pub bundle: BundleReport,
    /// RMS of every bundle adjustment run, in order.
    pub bundle_history: Vec<(usize, f64, f64)>,
}

/// Cameras (None where unregistered) and points (track, S) of a done stage.
pub fn load_reconstruction(
    ws: &Workspace,
) -> Result<(Vec<Option<Matrix3x4<f64>>>, Vec<(usize, Vector4<f64>)>), Error> {
    let (c, nc) = ws.read_npy::<f64>("projective", CAMERAS_FILE, 12)?;
    let cams = (0..nc).map(|i| {
        let row = &c[12 * i..12 * i + 12];
        (!row[0].is_nan()).then(|| Matrix3x4::from_row_slice(row))
    });
    let (p, np) = ws.read_npy::<f64>("projective", POINTS_FILE, 5)?;
    let pts = (0..np)
        .map(|j| {
            (
                p[5 * j] as usize,
                Vector4::new(p[5 * j + 1], p[5 * j + 2], p[5 * j + 3], p[5 * j + 4]),
            )
        })
        .collect();
    Ok((cams.collect(), pts))
}

#[derive(Debug, thiserror::Error)]
pub enum ProjectiveError {
    #[error("the scene is planar: with the lens distortion removed, a homography explains {share:.0}% of the matches of {a} / {b} (limit {limit:.0}%); a plane does not determine the structure: add objects off the plane")]
    Planar {
        a: String,
        b: String,
        share: f64,
        limit: f64,
    },
    #[error("only {registered} of {total} views could be reconstructed; the others see too few reconstructed points (need {need})")]
    TooFewViews {
        registered: usize,
        total: usize,
        need: usize,
    },
}

struct State {
    cams: Vec<Option<Matrix3x4<f64>>>,
    /// Track -> point.
    points: Vec<Option<Vector4<f64>>>,
    /// Per track, its observations (image, x, y) still in use.
    obs: Vec<Vec<(usize, [f64; 2])>>,
    distortion: RadialDistortion,
}

impl State {
    /// RMS reprojection of one view's observations of reconstructed points, px (0 if none).
    /// The RMS, not a median: the wrong minimum starts with views whose errors are mostly
    /// small and partly large.
    fn view_rms(&self, v: usize) -> f64 {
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

    fn triangulate_new(&mut self, max_px: f64) {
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

    fn bundle(
        &mut self,
        fixed: usize,
        distortion: bool,
        o: &BundleOptions,
        bar: &dyn crate::util::progress::Bar,
    ) -> BundleReport {
        let cam_ids: Vec<usize> = (0..self.cams.len())
            .filter(|&c| self.cams[c].is_some())
            .collect();
        let mut cam_slot = vec![usize::MAX; self.cams.len()];
        for (k, &c) in cam_ids.iter().enumerate() {
            cam_slot[c] = k;
        }
        let pt_ids: Vec<usize> = (0..self.points.len())
            .filter(|&t| self.points[t].is_some())
            .collect();
        let mut obs = Vec::new();
        for (k, &t) in pt_ids.iter().enumerate() {
            for o in &self.obs[t] {
                if cam_slot[o.0] != usize::MAX {
                    obs.push(Obs {
                        cam: cam_slot[o.0],
                        point: k,
                        x: o.1,
                    });
                }
            }
        }
        let mut problem = Problem {
            cams: cam_ids.iter().filter_map(|&c| self.cams[c]).collect(),
            points: pt_ids.iter().filter_map(|&t| self.points[t]).collect(),
            obs,
            fixed: cam_ids.iter().map(|&c| c == fixed).collect(),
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
            self.cams[c] = Some(problem.cams[k]);
        }
        for (k, &t) in pt_ids.iter().enumerate() {
            self.points[t] = Some(problem.points[k]);
        }
        self.distortion = problem.distortion;
        report
    }

    /// Removes observations worse than `max_px`, and points left with fewer than two.
    fn filter(&mut self, max_px: f64) -> usize {
        let t2 = max_px * max_px;
        let mut removed = 0;
        for t in 0..self.obs.len() {
            let Some(s) = self.points[t] else { continue };
            let before = self.obs[t].len();
            let (cams, d) = (&self.cams, &self.distortion);
            self.obs[t].retain(|o| match &cams[o.0] {
                Some(p) => reprojection_errors(&[p], &[d.undistort(o.1)], &s)[0] <= t2,
                None => true,
            });
            removed += before - self.obs[t].len();
            if self.obs[t]
                .iter()
                .filter(|o| self.cams[o.0].is_some())
                .count()
                < 2
            {
                self.points[t] = None;
            }
        }
        removed
    }
}

pub struct ProjectiveStage;

/// Floor of the RMS the trigger of intermediate adjustments compares with, px.
const MIN_TRIGGER_RMS_PX: f64 = 0.2;

impl Stage for ProjectiveStage {
    fn name(&self) -> &'static str {
        "projective"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["features", "tracks", "init"]
    }
    fn options(&self, config: &Config) -> serde_json::Value {
        serde_json::to_value(&config.projective).unwrap_or_default()
    }
    fn run(&self, ctx: &mut StageContext) -> Result<serde_json::Value, Error> {
        let o = &ctx.config.projective;
        let feats: FeaturesArtifact = ctx.ws.read_json("features", FEATURES_FILE)?;
        let init: InitArtifact = ctx.ws.read_json("init", INIT_FILE)?;
        let tracks = load_tracks(ctx.ws)?;
        let n = feats.images.len();
        let mut st = State {
            cams: vec![None; n],
            points: vec![None; tracks.len()],
            obs: tracks
                .iter()
                .map(|t| t.iter().map(|o| (o.0 as usize, [o.2, o.3])).collect())
                .collect(),
            distortion: RadialDistortion::none(feats.width, feats.height),
        };
        st.cams[init.a] = Some(Matrix3x4::from_row_slice(&init.cameras[0]));
        st.cams[init.b] = Some(Matrix3x4::from_row_slice(&init.cameras[1]));
        for (t, s) in load_init_points(ctx.ws)? {
            st.points[t] = Some(s);
        }
        let mut failed: Vec<Option<String>> = vec![None; n];
        let mut history = Vec::new();
        let mut last_bundle = 2usize;
        // The RMS of the last adjustment (the initial pair's triangulation until the first).
        let mut last_rms = init.rms_px.max(MIN_TRIGGER_RMS_PX);
        let mut registered = 2;
        let bar = ctx.bar("projective", "views", n.saturating_sub(2) as u64);
        loop {
            // The unregistered view seeing the most reconstructed points.
            let mut counts = vec![0usize; n];
            for (t, p) in st.points.iter().enumerate() {
                if p.is_some() {
                    for ob in &st.obs[t] {
                        counts[ob.0] += 1;
                    }
                }
            }
            let next = (0..n)
                .filter(|&i| st.cams[i].is_none() && failed[i].is_none())
                .max_by_key(|&i| (counts[i], std::cmp::Reverse(i)));
            let Some(v) = next else { break };
            bar.inc(1);
            let data: Vec<Observation2d3d> = (0..tracks.len())
                .filter_map(|t| {
                    let s = st.points[t]?;
                    st.obs[t]
                        .iter()
                        .find(|ob| ob.0 == v)
                        .map(|ob| Observation2d3d {
                            x: st.distortion.undistort(ob.1),
                            s,
                        })
                })
                .collect();
            if data.len() < o.min_resection_inliers {
                failed[v] = Some(format!(
                    "sees {} reconstructed points, fewer than {}",
                    data.len(),
                    o.min_resection_inliers
                ));
                continue;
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
                    st.cams[v] = Some(p);
                    registered += 1;
                    st.triangulate_new(o.max_reprojection_px * 2.0);
                    // A view that reprojects poorly right after its resection is adjusted at
                    // once: several such views between adjustments can drive the model into a
                    // wrong minimum that still fits the images (seen on a view of a nearly
                    // planar table: 0.23 px RMS, yet not projectively the scene).
                    let new_view_rms = st.view_rms(v);
                    if (registered >= last_bundle + o.bundle_every
                        && registered as f64 >= last_bundle as f64 * o.bundle_growth)
                        || new_view_rms > o.bundle_trigger_ratio * last_rms
                    {
                        let quick = BundleOptions {
                            max_iterations: o.intermediate_iterations,
                            ..o.bundle.clone()
                        };
                        let rep = st.bundle(
                            init.a,
                            o.distortion && registered >= 4,
                            &quick,
                            bar.as_ref(),
                        );
                        history.push((registered, rep.initial_rms_px, rep.final_rms_px));
                        st.filter(o.max_reprojection_px * 2.0);
                        last_bundle = registered;
                        last_rms = rep.final_rms_px.max(MIN_TRIGGER_RMS_PX);
                    }
                }
                _ => {
                    failed[v] = Some(format!(
                        "the DLT resection found {} inliers among {} points, fewer than {}",
                        r.num_inliers,
                        data.len(),
                        o.min_resection_inliers
                    ))
                }
            }
        }
        if registered < 3 || registered * 2 < n {
            return Err(ProjectiveError::TooFewViews {
                registered,
                total: n,
                need: o.min_resection_inliers,
            }
            .into());
        }
        let rep = st.bundle(init.a, o.distortion, &o.bundle, bar.as_ref());
        history.push((registered, rep.initial_rms_px, rep.final_rms_px));
        let removed = st.filter(o.max_reprojection_px);
        st.triangulate_new(o.max_reprojection_px);
        let report = st.bundle(init.a, o.distortion, &o.bundle, bar.as_ref());
        history.push((registered, report.initial_rms_px, report.final_rms_px));
        // A plane, seen through a distorting lens, passes the match stage's homography test;
        // with the estimated distortion removed it does not.
        let homography_share = {
            let corr: Vec<crate::estimators::Correspondence> = st
                .obs
                .iter()
                .filter_map(|t| {
                    let pa = t.iter().find(|o| o.0 == init.a)?;
                    let pb = t.iter().find(|o| o.0 == init.b)?;
                    Some(crate::estimators::Correspondence {
                        x1: st.distortion.undistort(pa.1),
                        x2: st.distortion.undistort(pb.1),
                    })
                })
                .collect();
            let h = ransac(
                &crate::estimators::homography::HomographyEstimator::new(&corr),
                &corr,
                &RansacOptions {
                    threshold: 1.0,
                    ..o.resection.clone()
                },
            );
            let share = h.num_inliers as f64 / corr.len().max(1) as f64;
            if share > o.planar_share {
                return Err(ProjectiveError::Planar {
                    a: init.images[0].clone(),
                    b: init.images[1].clone(),
                    share: 100.0 * share,
                    limit: 100.0 * o.planar_share,
                }
                .into());
            }
            share
        };
        // Artifacts.
        let mut cam_rows = Vec::with_capacity(12 * n);
        for c in &st.cams {
            match c {
                Some(p) => cam_rows.extend((0..12).map(|k| p[(k / 4, k % 4)])),
                None => cam_rows.extend([f64::NAN; 12]),
            }
        }
        let mut pt_rows = Vec::new();
        let mut res_rows = Vec::new();
        let (mut per_view_sq, mut per_view_n) = (vec![0.0; n], vec![0usize; n]);
        for (t, p) in st.points.iter().enumerate() {
            let Some(s) = p else { continue };
            pt_rows.extend_from_slice(&[t as f64, s[0], s[1], s[2], s[3]]);
            for ob in &st.obs[t] {
                if let Some(cam) = &st.cams[ob.0] {
                    let u = st.distortion.undistort(ob.1);
                    if let Some(q) = crate::projective::project(cam, s) {
                        let (rx, ry) = (q[0] - u[0], q[1] - u[1]);
                        res_rows.extend_from_slice(&[
                            t as f64,
                            ob.0 as f64,
                            ob.1[0],
                            ob.1[1],
                            rx,
                            ry,
                        ]);
                        per_view_sq[ob.0] += rx * rx + ry * ry;
                        per_view_n[ob.0] += 1;
                    }
                }
            }
        }
        let points = pt_rows.len() / 5;
        let observations = res_rows.len() / 6;
        ctx.write(CAMERAS_FILE, &to_npy(&cam_rows, n, 12))?;
        ctx.write(POINTS_FILE, &to_npy(&pt_rows, points, 5))?;
        ctx.write(RESIDUALS_FILE, &to_npy(&res_rows, observations, 6))?;
        let artifact = ProjectiveArtifact {
            images: feats.images.iter().map(|e| e.image.clone()).collect(),
            registered: st.cams.iter().map(|c| c.is_some()).collect(),
            unregistered: (0..n)
                .filter(|&i| st.cams[i].is_none())
                .map(|i| Unregistered {
                    image: feats.images[i].image.clone(),
                    reason: failed[i].clone().unwrap_or_default(),
                })
                .collect(),
            fixed_camera: init.a,
            distortion: st.distortion,
            distortion_max_correction_px: st
                .distortion
                .max_correction_px(feats.width, feats.height),
            points,
            observations,
            rms_px: report.final_rms_px,
            rms_per_view_px: per_view_sq
                .iter()
                .zip(&per_view_n)
                .map(|(s, &c)| (c > 0).then(|| (s / c as f64).sqrt()))
                .collect(),
            removed_observations: removed,
            homography_share,
            bundle: report,
            bundle_history: history,
        };
        ctx.write_json(PROJECTIVE_FILE, &artifact)?;
        Ok(serde_json::json!({
            "registered": registered,
            "views": n,
            "points": points,
            "observations": observations,
            "rms_px": artifact.rms_px,
            "distortion_max_correction_px": artifact.distortion_max_correction_px,
            "bundle_iterations": artifact.bundle.iterations.len(),
        }))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let a: ProjectiveArtifact = ws.read_json("projective", PROJECTIVE_FILE)?;
        Ok(a.unregistered
            .iter()
            .map(|u| {
                format!(
                    "warning: {} is not in the reconstruction: {}",
                    u.image, u.reason
                )
            })
            .collect())
    }
}

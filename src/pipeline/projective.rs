//! Stage `projective`: every view and every track in one projective frame, refined by the
//! projective bundle adjustment (the paper's section 2). The incremental mapper is
//! [`crate::projective::mapper`], whose `reconstruct_sequence` also runs the final
//! adjustments and the planar-scene check; this stage feeds it the init stage's pair and
//! runners-up and writes the artifacts. Views left out are named with the reason.

use nalgebra::{Matrix3x4, Vector4};
use serde::{Deserialize, Serialize};

use crate::options::Config;
use crate::projective::bundle::BundleReport;
use crate::projective::distortion::RadialDistortion;
use crate::projective::mapper::{
    reconstruct_sequence, unregistered_reason, Attempt, Model, Reconstruction,
};
use crate::runner::{JsonArtifact, NpyArtifact, Stage, StageContext, Workspace};
use crate::Error;

pub use crate::projective::mapper::ProjectiveOptions;

use super::features::FeaturesArtifact;
use super::init::load_two_view;
use super::tracks::load_tracks;

/// The stage's [`ProjectiveArtifact`] (JSON), as the stages after it read it.
pub const PROJECTIVE: JsonArtifact<ProjectiveArtifact> =
    JsonArtifact::new("projective", PROJECTIVE_FILE);
/// Every registered view's 3x4 projective camera, row-major.
pub const PROJECTIVE_CAMERAS: NpyArtifact<f64> = NpyArtifact::new("projective", CAMERAS_FILE, 12);
/// The projective points: (track, homogeneous X).
pub const PROJECTIVE_POINTS: NpyArtifact<f64> = NpyArtifact::new("projective", POINTS_FILE, 5);
/// The projective adjustment's residuals per observation.
pub const PROJECTIVE_RESIDUALS: NpyArtifact<f64> =
    NpyArtifact::new("projective", RESIDUALS_FILE, 6);
pub use crate::projective::mapper::ProjectiveError;

pub const PROJECTIVE_FILE: &str = "projective.json";
pub const CAMERAS_FILE: &str = "cameras.npy";
pub const POINTS_FILE: &str = "points.npy";
pub const RESIDUALS_FILE: &str = "residuals.npy";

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
    /// (views, RMS before, RMS after) of every global bundle adjustment, in order.
    pub bundle_history: Vec<(usize, f64, f64)>,
    /// Iterations of the global adjustments in all (the final ones included).
    #[serde(default)]
    pub global_iterations: usize,
    /// Local adjustments (one after each new view) and their iterations in all.
    #[serde(default)]
    pub local_adjustments: usize,
    #[serde(default)]
    pub local_iterations: usize,
    /// The initial pairs tried, in order (the model kept is the largest).
    #[serde(default)]
    pub initial_pairs: Vec<Attempt>,
    /// The initial pair of the model kept.
    #[serde(default)]
    pub initial_pair: [String; 2],
}

/// Cameras (None where unregistered) and points (track, S) of a done stage.
pub fn load_reconstruction(
    ws: &Workspace,
) -> Result<(Vec<Option<Matrix3x4<f64>>>, Vec<(usize, Vector4<f64>)>), Error> {
    let (c, nc) = ws.read_rows(&PROJECTIVE_CAMERAS)?;
    let cams = (0..nc).map(|i| {
        let row = &c[12 * i..12 * i + 12];
        (!row[0].is_nan()).then(|| Matrix3x4::from_row_slice(row))
    });
    let (p, np) = ws.read_rows(&PROJECTIVE_POINTS)?;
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

pub struct ProjectiveStage;

/// The model as the stage's arrays: each camera's 12 entries (NaN where unregistered), each
/// point (track, S), each observation (track, view, x, y, residual), and each view's RMS.
struct ModelRows {
    cam_rows: Vec<f64>,
    pt_rows: Vec<f64>,
    res_rows: Vec<f64>,
    rms_per_view_px: Vec<Option<f64>>,
}

fn model_rows(st: &Model) -> ModelRows {
    let n = st.cams.len();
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
                    res_rows.extend_from_slice(&[t as f64, ob.0 as f64, ob.1[0], ob.1[1], rx, ry]);
                    per_view_sq[ob.0] += rx * rx + ry * ry;
                    per_view_n[ob.0] += 1;
                }
            }
        }
    }
    ModelRows {
        cam_rows,
        pt_rows,
        res_rows,
        rms_per_view_px: per_view_sq
            .iter()
            .zip(&per_view_n)
            .map(|(s, &c)| (c > 0).then(|| (s / c as f64).sqrt()))
            .collect(),
    }
}

/// What the projective stage reads of the configuration: its own section, and the init
/// stage's, with which it initialises the runners-up when a model grown from the best pair
/// stalls.
#[derive(Debug, Clone, Serialize)]
pub struct ProjectiveStageOptions {
    pub projective: crate::projective::mapper::ProjectiveOptions,
    pub init: crate::projective::init::InitOptions,
}

impl Stage for ProjectiveStage {
    type Config = Config;
    type Options = ProjectiveStageOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "projective"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "all views (DLT resection) and the projective bundle adjustment"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["features", "tracks", "init"]
    }
    fn options(&self, config: &Config) -> ProjectiveStageOptions {
        ProjectiveStageOptions {
            projective: config.projective.clone(),
            init: config.init.clone(),
        }
    }
    fn run(
        &self,
        ctx: &mut StageContext<ProjectiveStageOptions>,
    ) -> Result<serde_json::Value, Error> {
        let feats: FeaturesArtifact = ctx.ws.read(&super::features::FEATURES)?;
        let (init, first) = load_two_view(ctx.ws)?;
        let tracks = load_tracks(ctx.ws)?;
        let names: Vec<String> = feats.images.iter().map(|e| e.image.clone()).collect();
        let n = names.len();
        let bar = ctx.bar("projective", "views", n.saturating_sub(2) as u64);
        let Reconstruction {
            model: st,
            attempts,
            report,
            removed,
            homography_share,
        } = reconstruct_sequence(
            &tracks,
            &names,
            RadialDistortion::none(feats.width, feats.height),
            (Some(&first), &init.candidates),
            &ctx.options.init,
            &ctx.options.projective,
            bar.as_ref(),
        )?;
        let (ia, ib) = st.initial;
        let name = |i: usize| names[i].clone();
        let ModelRows {
            cam_rows,
            pt_rows,
            res_rows,
            rms_per_view_px,
        } = model_rows(&st);
        let points = pt_rows.len() / 5;
        let observations = res_rows.len() / 6;
        ctx.write_rows(&PROJECTIVE_CAMERAS, &cam_rows)?;
        ctx.write_rows(&PROJECTIVE_POINTS, &pt_rows)?;
        ctx.write_rows(&PROJECTIVE_RESIDUALS, &res_rows)?;
        let artifact = ProjectiveArtifact {
            images: feats.images.iter().map(|e| e.image.clone()).collect(),
            registered: st.cams.iter().map(|c| c.is_some()).collect(),
            unregistered: (0..n)
                .filter(|&i| st.cams[i].is_none())
                .map(|i| Unregistered {
                    image: feats.images[i].image.clone(),
                    reason: unregistered_reason(&st, i),
                })
                .collect(),
            fixed_camera: ia,
            distortion: st.distortion,
            distortion_max_correction_px: st
                .distortion
                .max_correction_px(feats.width, feats.height),
            points,
            observations,
            rms_px: report.final_rms_px,
            rms_per_view_px,
            removed_observations: removed,
            homography_share,
            bundle: report,
            bundle_history: st.history.clone(),
            global_iterations: st.global_iterations,
            local_adjustments: st.local_adjustments,
            local_iterations: st.local_iterations,
            initial_pairs: attempts,
            initial_pair: [name(ia), name(ib)],
        };
        ctx.write_json(PROJECTIVE_FILE, &artifact)?;
        Ok(serde_json::json!({
            "registered": st.registered(),
            "views": n,
            "points": points,
            "observations": observations,
            "rms_px": artifact.rms_px,
            "distortion_max_correction_px": artifact.distortion_max_correction_px,
            "bundle_iterations": artifact.bundle.iterations.len(),
            "global_adjustments": artifact.bundle_history.len(),
            "global_iterations": artifact.global_iterations,
            "local_adjustments": artifact.local_adjustments,
            "local_iterations": artifact.local_iterations,
            "initial_pairs_tried": artifact.initial_pairs.len(),
        }))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let a: ProjectiveArtifact = ws.read(&PROJECTIVE)?;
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

//! `bias`: where in a rendered scene the tracks' positions move the calibration. For each
//! sequence (robot poses exact) the tracks stage runs with the options given, then the metric
//! fit's linear model attributes the parameters' move from the truth to the observations: the
//! points eliminated (the Schur complement per track), the 13 camera and hand-eye parameters
//! theta = (alpha_u, alpha_v, skew, u0, v0, k1, k2, cam_from_hand's rotation and translation)
//! and each view's pose correction (hand_i_from_base <- exp(c_i) hand_i_from_base, under a
//! Gaussian prior as the fit has it; `--pose-prior 0:0` holds the poses) move by
//!   d theta = H^-1 sum_k Jr_k^T e_k / sigma^2,   H = sum_k Jr_k^T Jr_k / sigma^2 + P,
//! with e_k the observation's error against the projection of its track's point (triangulated
//! through the true cameras), Jr_k its reduced Jacobian J_k - Jp_k V_j^-1 W_j (Jp the point's,
//! V_j = sum Jp^T Jp and W_j = sum Jp^T J over the track), sigma the image noise the prior P is
//! weighed against. A track's share, H^-1 sum over its observations, does not depend on where
//! its point was triangulated, so the shares of the tracks on each surface of the scene (the
//! board, each plane, the boxes) and of each size of the reference's SIFT feature add up to
//! the whole. Tracks with an observation more than 1 px off are left out, as the metric fit's
//! robust start removes them. Each track weighs as the fit weighs it
//! (`calibrate.track_weights`, `armcal::calibrate::student_track_weights`), by its misfit
//! against the point through the true cameras. The model is the fit's first step from the truth: it says where
//! a move comes from, and its size to first order.

use armcal::geometry::{Camera, Rigid};
use armcal::pipeline::tracks::load_tracks;
use armcal::pipeline::{self, RunRequest};
use armcal::render::scene::SceneSpec;
use armcal::render::GroundTruth;
use armcal::runner::Workspace;
use nalgebra::{DMatrix, DVector, Matrix2x3, Matrix3, Point3, SVector, Vector2, Vector3};

use crate::accuracy::{defaults_with, options_label, scene_label, write_sequence};

#[derive(clap::Args)]
pub struct BiasArgs {
    /// Seeds of the rendered sequences.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "1,2,3,4,5,6,7,8,9,10,11,12"
    )]
    seeds: Vec<u64>,
    /// Images per sequence.
    #[arg(long, default_value_t = 16)]
    count: usize,
    /// Sensor noise, grey levels.
    #[arg(long, default_value_t = 1.0)]
    sensor_noise: f64,
    /// Options (TOML, as `armcal run --config`) over the defaults.
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// The lab scene without its chessboard.
    #[arg(long)]
    no_board: bool,
    /// Also attribute the SIFT positions of the same observations (the refinement's input).
    #[arg(long)]
    sift: bool,
    /// Free each view's robot pose under a prior of these standard deviations (deg:mm), as
    /// the metric fit corrects them; "0:0" holds the poses at their truth.
    #[arg(long, default_value = "0.02:0.05")]
    pose_prior: String,
    /// The image noise the prior is weighed against (px).
    #[arg(long, default_value_t = 0.15)]
    image_sigma: f64,
}

const NP: usize = 13;
const NAMES: [&str; NP] = [
    "alpha_u", "alpha_v", "skew", "u0", "v0", "k1", "k2", "rot_x", "rot_y", "rot_z", "t_x", "t_y",
    "t_z",
];
/// Central-difference steps of the parameters (px, px, px, px, px, -, -, rad x3, mm x3).
const STEPS: [f64; NP] = [
    1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6, 1e-7, 1e-7, 1e-7, 1e-4, 1e-4, 1e-4,
];
/// A point this close to a surface (mm) lies on it.
const ON_SURFACE_MM: f64 = 3.0;
/// A track with an observation further off than this (px) is left out.
const MAX_ERROR_PX: f64 = 1.0;
/// Bands of the reference's SIFT size (px): upper edges.
const SIZE_BANDS: [f64; 5] = [3.0, 6.0, 12.0, 24.0, f64::INFINITY];

type Params = SVector<f64, NP>;

/// The truth with parameter `k` moved by `d`: the camera and cam_from_hand.
fn moved(truth: &GroundTruth, k: usize, d: f64) -> (Camera, Rigid) {
    let mut cam = truth.camera.clone();
    let mut cam_from_hand = truth.hand_from_cam.inverse();
    match k {
        0 => cam.intrinsics.alpha_u += d,
        1 => cam.intrinsics.alpha_v += d,
        2 => cam.intrinsics.skew += d,
        3 => cam.intrinsics.u0 += d,
        4 => cam.intrinsics.v0 += d,
        5 => cam.distortion.k1 += d,
        6 => cam.distortion.k2 += d,
        // The rotation and translation of cam_from_hand, as a left perturbation (the fit's).
        _ => {
            let mut c = [0.0; 6];
            c[k - 7] = d;
            cam_from_hand = armcal::calibrate::corrected_pose(&cam_from_hand, &c);
        }
    }
    (cam, cam_from_hand)
}

/// The surfaces a point is attributed to: the board, each named plane, and the rest (boxes).
fn surface_names(scene: &SceneSpec) -> Vec<String> {
    let mut names = Vec::new();
    if scene.chessboard.is_some() {
        names.push("chessboard".to_string());
    }
    names.extend(scene.planes.iter().map(|p| p.name.clone()));
    names.push("boxes and the rest".to_string());
    names
}

/// Whether `x` lies on the rectangle origin + s u + t v, s in [0, size_u], t in [0, size_v].
fn on_rectangle(
    x: &Point3<f64>,
    origin: [f64; 3],
    u: [f64; 3],
    v: [f64; 3],
    size: [f64; 2],
) -> bool {
    let (u, v) = (Vector3::from(u).normalize(), Vector3::from(v).normalize());
    let d = x.coords - Vector3::from(origin);
    let n = u.cross(&v).normalize();
    let (s, t) = (d.dot(&u), d.dot(&v));
    d.dot(&n).abs() < ON_SURFACE_MM
        && (-ON_SURFACE_MM..=size[0] + ON_SURFACE_MM).contains(&s)
        && (-ON_SURFACE_MM..=size[1] + ON_SURFACE_MM).contains(&t)
}

fn surface_of(scene: &SceneSpec, x: &Point3<f64>) -> usize {
    let mut k = 0;
    if let Some(b) = &scene.chessboard {
        if on_rectangle(x, b.origin, b.u_axis, b.v_axis, b.extent_mm()) {
            return 0;
        }
        k = 1;
    }
    for (i, p) in scene.planes.iter().enumerate() {
        if on_rectangle(x, p.origin, p.u_axis, p.v_axis, p.size) {
            return k + i;
        }
    }
    k + scene.planes.len()
}

/// One sequence's attribution: the whole move, its shares by surface and by the reference's
/// SIFT size band, and the observations counted in each.
struct Attribution {
    total: Params,
    by_surface: Vec<(Params, usize)>,
    by_size: Vec<(Params, usize)>,
    /// The board's tracks alone, by the reference's size (empty without a board).
    board_by_size: Vec<(Params, usize)>,
}

/// The pose prior's standard deviations (rad x3, mm x3), or `None` (poses held).
type PosePrior = Option<[f64; 6]>;

fn pose_prior(spec: &str) -> anyhow::Result<PosePrior> {
    let (d, m) = spec
        .split_once(':')
        .ok_or_else(|| anyhow::anyhow!("--pose-prior as deg:mm"))?;
    let (d, m): (f64, f64) = (d.parse()?, m.parse()?);
    if d <= 0.0 || m <= 0.0 {
        return Ok(None);
    }
    let r = d.to_radians();
    Ok(Some([r, r, r, m, m, m]))
}

/// A pose correction's central-difference steps (rad x3, mm x3).
const POSE_STEPS: [f64; 6] = [1e-7, 1e-7, 1e-7, 1e-4, 1e-4, 1e-4];

/// A sequence's tracks and the SIFT keypoints they refer to, read once for every attribution.
struct SequenceTracks {
    keypoints: Vec<Vec<armcal::features::Keypoint>>,
    tracks: Vec<armcal::tracks::Track>,
}

fn read_tracks(ws: &Workspace) -> anyhow::Result<SequenceTracks> {
    let features: armcal::pipeline::features::FeaturesArtifact =
        ws.read(&armcal::pipeline::features::FEATURES)?;
    let keypoints = (0..features.images.len())
        .map(|i| features.load(ws, i).map(|f| f.keypoints))
        .collect::<Result<_, _>>()?;
    Ok(SequenceTracks {
        keypoints,
        tracks: load_tracks(ws)?,
    })
}

/// A track's reduced Jacobians and errors per observation, its squared misfit (px^2), and
/// where it lies.
struct KeptTrack {
    reduced: Vec<(DMatrix<f64>, DVector<f64>)>,
    misfit: f64,
    surface: usize,
    band: usize,
}

/// Where one sequence is linearised: the true camera and cam_from_hand, each view's true
/// hand_from_base, and the moved copies the central differences project through.
struct Linearisation<'a> {
    cam: &'a Camera,
    cam_from_hand: Rigid,
    hand_from_base: Vec<Rigid>,
    /// The camera and cam_from_hand with each parameter moved by + and - its step.
    variants: Vec<((Camera, Rigid), (Camera, Rigid))>,
    /// Each view's pose moved by + and - each correction component's step.
    pose_variants: Vec<[(Rigid, Rigid); 6]>,
    /// Whether the poses are free under a prior (their corrections among the parameters).
    free_poses: bool,
    /// The parameters' count: the 13, and 6 per view where the poses are free.
    np: usize,
}

fn linearisation(truth: &GroundTruth, prior: PosePrior) -> Linearisation<'_> {
    let variants: Vec<((Camera, Rigid), (Camera, Rigid))> = (0..NP)
        .map(|k| (moved(truth, k, STEPS[k]), moved(truth, k, -STEPS[k])))
        .collect();
    let hand_from_base: Vec<Rigid> = truth
        .base_from_hand_true
        .iter()
        .map(|p| p.inverse())
        .collect();
    let views = hand_from_base.len();
    // The views' poses moved by each correction component (hand_i_from_base <- exp(c) it).
    let pose_variants: Vec<[(Rigid, Rigid); 6]> = hand_from_base
        .iter()
        .map(|h| {
            std::array::from_fn(|k| {
                let mut c = [0.0; 6];
                c[k] = POSE_STEPS[k];
                let plus = armcal::calibrate::corrected_pose(h, &c);
                c[k] = -POSE_STEPS[k];
                (plus, armcal::calibrate::corrected_pose(h, &c))
            })
        })
        .collect();
    let np = NP + if prior.is_some() { 6 * views } else { 0 };
    Linearisation {
        cam: &truth.camera,
        cam_from_hand: truth.hand_from_cam.inverse(),
        hand_from_base,
        variants,
        pose_variants,
        free_poses: prior.is_some(),
        np,
    }
}

/// One observation at `p` in a view with camera `c` of the point `x`: its point Jacobian, the
/// parameters' Jacobian (dense over np, by central differences) and its error; `None` where a
/// projection fails.
fn observation_row(
    lin: &Linearisation,
    o: &armcal::tracks::TrackObs,
    c: &Rigid,
    p: &Vector2<f64>,
    x: &Point3<f64>,
) -> Option<(Matrix2x3<f64>, DMatrix<f64>, Vector2<f64>)> {
    let (cam, cam_from_hand) = (lin.cam, lin.cam_from_hand);
    let pr = cam.project_with_jacobian(&(c * x))?;
    let jp = pr.d_pixel_d_point * c.rotation.to_rotation_matrix().into_inner();
    let mut j = DMatrix::<f64>::zeros(2, lin.np);
    let hb = lin.hand_from_base[o.image];
    for (k, ((ca, xa), (cb, xb))) in lin.variants.iter().enumerate() {
        let a = ca.project(&((xa * hb) * x))?;
        let b = cb.project(&((xb * hb) * x))?;
        j[(0, k)] = (a.x - b.x) / (2.0 * STEPS[k]);
        j[(1, k)] = (a.y - b.y) / (2.0 * STEPS[k]);
    }
    if lin.free_poses {
        for (k, (hp, hm)) in lin.pose_variants[o.image].iter().enumerate() {
            let a = cam.project(&((cam_from_hand * hp) * x))?;
            let b = cam.project(&((cam_from_hand * hm) * x))?;
            j[(0, NP + 6 * o.image + k)] = (a.x - b.x) / (2.0 * POSE_STEPS[k]);
            j[(1, NP + 6 * o.image + k)] = (a.y - b.y) / (2.0 * POSE_STEPS[k]);
        }
    }
    Some((jp, j, p - Vector2::new(pr.pixel.x, pr.pixel.y)))
}

/// A track's linear model with its point eliminated (the Schur complement), or `None` where
/// it is left out: its point not triangulated or not projected in every view, an observation
/// more than MAX_ERROR_PX off, or a singular point block.
fn keep_track(
    lin: &Linearisation,
    scene: &SceneSpec,
    t: &armcal::tracks::Track,
    keypoints: &[Vec<armcal::features::Keypoint>],
    sift: bool,
) -> Option<KeptTrack> {
    let np = lin.np;
    let kp = |o: &armcal::tracks::TrackObs| &keypoints[o.image][o.feature as usize];
    let pos: Vec<Vector2<f64>> = t
        .iter()
        .map(|o| {
            if sift {
                Vector2::new(kp(o).x as f64, kp(o).y as f64)
            } else {
                Vector2::new(o.x[0], o.x[1])
            }
        })
        .collect();
    let cams: Vec<Rigid> = t
        .iter()
        .map(|o| lin.cam_from_hand * lin.hand_from_base[o.image])
        .collect();
    let views: Vec<(Rigid, [f64; 2])> = cams
        .iter()
        .zip(&pos)
        .map(|(c, p)| (*c, [p.x, p.y]))
        .collect();
    let x = armcal::calibrate::triangulate_optimal(lin.cam, &views)?;
    // Per observation: the point's Jacobian, the parameters' (dense over np), the error.
    let rows: Vec<(Matrix2x3<f64>, DMatrix<f64>, Vector2<f64>)> = t
        .iter()
        .zip(&cams)
        .zip(&pos)
        .map(|((o, c), p)| observation_row(lin, o, c, p, &x))
        .collect::<Option<_>>()?;
    if rows.iter().any(|r| r.2.norm() > MAX_ERROR_PX) {
        return None;
    }
    let mut v = Matrix3::<f64>::zeros();
    let mut wt = DMatrix::<f64>::zeros(3, np);
    for (jp, j, _) in &rows {
        v += jp.transpose() * jp;
        wt += DMatrix::from_column_slice(3, 2, jp.transpose().as_slice()) * j;
    }
    let v_inv = v.try_inverse()?;
    let elimination = DMatrix::from_column_slice(3, 3, v_inv.as_slice()) * wt;
    let reduced: Vec<(DMatrix<f64>, DVector<f64>)> = rows
        .iter()
        .map(|(jp, j, e)| {
            (
                j - DMatrix::from_column_slice(2, 3, jp.as_slice()) * &elimination,
                DVector::from_column_slice(e.as_slice()),
            )
        })
        .collect();
    let misfit: f64 = rows.iter().map(|r| r.2.norm_squared()).sum();
    let s = surface_of(scene, &x);
    let ref_size = t
        .iter()
        .map(|o| kp(o).size as f64)
        .fold(f64::INFINITY, f64::min);
    let band = SIZE_BANDS
        .iter()
        .position(|&b| ref_size < b)
        .unwrap_or(SIZE_BANDS.len() - 1);
    Some(KeptTrack {
        reduced,
        misfit,
        surface: s,
        band,
    })
}

/// Each track's weight as the fit weighs it (calibrate.track_weights): by its misfit against
/// its own point, here the one through the true cameras; all 1 unweighted.
fn track_weights(kept: &[KeptTrack], weighted: bool) -> Vec<f64> {
    if weighted {
        let sums: Vec<(f64, f64)> = kept
            .iter()
            .map(|k| (k.misfit, armcal::calibrate::track_dof(k.reduced.len())))
            .collect();
        armcal::calibrate::student_track_weights(&sums)
            .map(|(w, _, _)| w)
            .unwrap_or_else(|| vec![1.0; kept.len()])
    } else {
        vec![1.0; kept.len()]
    }
}

fn attribute(
    truth: &GroundTruth,
    data: &SequenceTracks,
    sift: bool,
    (prior, image_sigma): (PosePrior, f64),
    weighted: bool,
) -> anyhow::Result<Attribution> {
    let lin = linearisation(truth, prior);
    let (np, views) = (lin.np, lin.hand_from_base.len());
    let (keypoints, tracks) = (&data.keypoints, &data.tracks);
    let surfaces = surface_names(&truth.scene).len();
    let w = 1.0 / (image_sigma * image_sigma);
    let mut h = DMatrix::<f64>::zeros(np, np);
    if let Some(sd) = prior {
        for v in 0..views {
            for k in 0..6 {
                h[(NP + 6 * v + k, NP + 6 * v + k)] = 1.0 / (sd[k] * sd[k]);
            }
        }
    }
    let mut by_surface = vec![(DVector::<f64>::zeros(np), 0usize); surfaces];
    let mut by_size = vec![(DVector::<f64>::zeros(np), 0usize); SIZE_BANDS.len()];
    let mut board_by_size = by_size.clone();
    let kept: Vec<KeptTrack> = tracks
        .iter()
        .filter(|t| t.len() >= 3)
        .filter_map(|t| keep_track(&lin, &truth.scene, t, keypoints, sift))
        .collect();
    let weights = track_weights(&kept, weighted);
    for (k, wt) in kept.iter().zip(&weights) {
        let mut g = DVector::<f64>::zeros(np);
        for (jr, e) in &k.reduced {
            h += (jr.transpose() * jr) * (w * wt);
            g += jr.transpose() * e * (w * wt);
        }
        let n = k.reduced.len();
        by_surface[k.surface].0 += &g;
        by_surface[k.surface].1 += n;
        by_size[k.band].0 += &g;
        by_size[k.band].1 += n;
        if truth.scene.chessboard.is_some() && k.surface == 0 {
            board_by_size[k.band].0 += &g;
            board_by_size[k.band].1 += n;
        }
    }
    let h_inv = h
        .try_inverse()
        .ok_or_else(|| anyhow::anyhow!("the attribution's normal matrix is singular"))?;
    let head = |d: DVector<f64>| Params::from_iterator(d.iter().take(NP).copied());
    let scale = |parts: Vec<(DVector<f64>, usize)>| -> Vec<(Params, usize)> {
        parts
            .into_iter()
            .map(|(g, n)| (head(&h_inv * g), n))
            .collect()
    };
    let by_surface = scale(by_surface);
    let by_size = scale(by_size);
    let board_by_size = scale(board_by_size);
    let total = by_surface.iter().fold(Params::zeros(), |a, (d, _)| a + d);
    Ok(Attribution {
        total,
        by_surface,
        by_size,
        board_by_size,
    })
}

fn tracks_of(
    seed: u64,
    a: &BiasArgs,
    base: &armcal::options::Config,
) -> anyhow::Result<(GroundTruth, tempfile::TempDir)> {
    let (seq, _) =
        armcal::render::lab_sequence(seed, a.count, a.sensor_noise, 0.0, 0.0, !a.no_board)
            .map_err(anyhow::Error::msg)?;
    let (dir, images, poses) = write_sequence(&seq)?;
    let mut cfg = base.clone();
    cfg.inputs.images = images;
    cfg.inputs.poses = poses;
    let ws = Workspace::new(dir.path().join("w"));
    let req = RunRequest {
        target: Some("tracks".into()),
        ..Default::default()
    };
    pipeline::run(&ws, &cfg, &req, &mut |_| {})?;
    Ok((seq.truth, dir))
}

fn print_parts(label: &str, names: &[String], parts: &[(Params, usize)], n: f64) {
    println!(
        "| {label} | observations | alpha_u (px) | alpha_v (px) | u0 (px) | v0 (px) | t_z (mm) |"
    );
    println!("| --- | ---: | ---: | ---: | ---: | ---: | ---: |");
    for (name, (d, count)) in names.iter().zip(parts) {
        let d = d / n;
        println!(
            "| {name} | {count} | {:+.4} | {:+.4} | {:+.4} | {:+.4} | {:+.4} |",
            d[0], d[1], d[3], d[4], d[12]
        );
    }
}

pub fn bias(a: &BiasArgs) -> anyhow::Result<()> {
    let base = defaults_with(a.config.as_deref())?;
    let prior = pose_prior(&a.pose_prior)?;
    println!(
        "where the positions move the calibration: armcal's tracks ({}) on rendered lab sequences{} ({} images, sensor noise {} grey), robot poses and points as in the module docs of tools/bench/bias.rs",
        options_label(a.config.as_deref()),
        scene_label(a.no_board),
        a.count,
        a.sensor_noise
    );
    let methods: &[(bool, &str)] = if a.sift {
        &[(false, "refined positions"), (true, "SIFT positions")]
    } else {
        &[(false, "refined positions")]
    };
    let mut runs = Vec::new();
    for &seed in &a.seeds {
        let (truth, dir) = tracks_of(seed, a, &base)?;
        let data = read_tracks(&Workspace::new(dir.path().join("w")))?;
        let per: Vec<Attribution> = methods
            .iter()
            .map(|(sift, _)| {
                attribute(
                    &truth,
                    &data,
                    *sift,
                    (prior, a.image_sigma),
                    base.calibrate.track_weights,
                )
            })
            .collect::<anyhow::Result<_>>()?;
        runs.push((truth, per));
    }
    let Some((truth0, _)) = runs.first() else {
        anyhow::bail!("no seeds");
    };
    let surfaces = surface_names(&truth0.scene);
    let sizes: Vec<String> = SIZE_BANDS
        .iter()
        .scan(0.0, |lo, &hi| {
            let s = if hi.is_finite() {
                format!("reference SIFT size {lo:.0} to {hi:.0} px")
            } else {
                format!("reference SIFT size {lo:.0} px and more")
            };
            *lo = hi;
            Some(s)
        })
        .collect();
    for (m, (_, name)) in methods.iter().enumerate() {
        let n = runs.len() as f64;
        let totals: Vec<Params> = runs.iter().map(|(_, p)| p[m].total).collect();
        let mean = totals.iter().fold(Params::zeros(), |a, b| a + b) / n;
        println!("\n{name}: the parameters' move from the truth, mean over {} sequences (standard error of the mean)", runs.len());
        println!("| parameter | move | standard error |");
        println!("| --- | ---: | ---: |");
        for k in 0..NP {
            let sd = (totals.iter().map(|d| (d[k] - mean[k]).powi(2)).sum::<f64>()
                / (n - 1.0).max(1.0))
            .sqrt();
            println!("| {} | {:+.5} | {:.5} |", NAMES[k], mean[k], sd / n.sqrt());
        }
        let sum_parts = |pick: &dyn Fn(&Attribution) -> &Vec<(Params, usize)>, len: usize| {
            let mut acc = vec![(Params::zeros(), 0usize); len];
            for (_, p) in &runs {
                for (a, (d, c)) in acc.iter_mut().zip(pick(&p[m])) {
                    a.0 += d;
                    a.1 += c;
                }
            }
            acc
        };
        println!("\nshares by where the track's point lies (mean over the sequences; observations summed)");
        print_parts(
            "surface",
            &surfaces,
            &sum_parts(&|p| &p.by_surface, surfaces.len()),
            n,
        );
        println!("\nshares by the size of the track's reference feature");
        print_parts(
            "reference size",
            &sizes,
            &sum_parts(&|p| &p.by_size, sizes.len()),
            n,
        );
        if truth0.scene.chessboard.is_some() {
            println!("\nthe board's share by the size of the track's reference feature");
            print_parts(
                "reference size, on the board",
                &sizes,
                &sum_parts(&|p| &p.board_by_size, sizes.len()),
                n,
            );
        }
    }
    Ok(())
}

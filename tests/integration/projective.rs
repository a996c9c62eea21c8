//! Projective reconstruction against ground truth (the bundled sample), the acceptance figures
//! on tabb1, and the planar scene that must stop the pipeline with exit code 1.

use crate::common;

use armcal::options::Config;
use armcal::pipeline::projective::{load_reconstruction, ProjectiveArtifact};
use armcal::pipeline::tracks::load_tracks;
use nalgebra::{DMatrix, Matrix3x4, Matrix4, Point2, Point3, Vector4};

/// The DLT of a 4x4 H with X ~ H S (X finite, [x y z 1]).
fn fit_homography(s: &[Vector4<f64>], x: &[Point3<f64>]) -> Matrix4<f64> {
    let c = x.iter().map(|p| p.coords).sum::<nalgebra::Vector3<f64>>() / x.len() as f64;
    let d = x.iter().map(|p| (p.coords - c).norm()).sum::<f64>() / x.len() as f64;
    let k = 3f64.sqrt() / d;
    let t = Matrix4::new(
        k,
        0.0,
        0.0,
        -k * c.x,
        0.0,
        k,
        0.0,
        -k * c.y,
        0.0,
        0.0,
        k,
        -k * c.z,
        0.0,
        0.0,
        0.0,
        1.0,
    );
    let mut a = DMatrix::zeros(3 * s.len(), 16);
    for (j, (sj, xj)) in s.iter().zip(x).enumerate() {
        let xn = t * xj.to_homogeneous();
        for r in 0..3 {
            for q in 0..4 {
                a[(3 * j + r, 4 * r + q)] = sj[q];
                a[(3 * j + r, 12 + q)] = -xn[r] * sj[q];
            }
        }
    }
    let svd = a.svd(false, true);
    let v_t = svd.v_t.unwrap();
    let m = svd.singular_values.imin();
    let hn = Matrix4::from_fn(|r, q| v_t[(m, 4 * r + q)]);
    t.try_inverse().unwrap() * hn
}

#[test]
fn sample_reconstruction_equals_the_truth_up_to_a_homography() {
    let ws = &common::sample_run().ws;
    let truth = common::sample_truth();
    let cam_from_base = common::true_cam_from_base(&truth);
    let art: ProjectiveArtifact = ws.read(&armcal::pipeline::projective::PROJECTIVE).unwrap();
    assert!(art.registered.iter().all(|r| *r), "{:?}", art.unregistered);
    let (cams, points) = load_reconstruction(ws).unwrap();
    let tracks = load_tracks(ws).unwrap();
    // The observations the reconstruction kept (its outlier removal's survivors): it is
    // judged on what it reconstructed, not on the observations it rejected.
    let (res, nres) = ws
        .read_rows(&armcal::pipeline::projective::PROJECTIVE_RESIDUALS)
        .unwrap();
    let kept_obs: std::collections::HashSet<(usize, usize)> = (0..nres)
        .map(|r| (res[6 * r] as usize, res[6 * r + 1] as usize))
        .collect();
    // Ground-truth points: each track triangulated with the true cameras, through the true lens.
    let mut gt = Vec::new();
    let mut rec = Vec::new();
    let (mut gt_sq, mut nobs) = (0.0, 0usize);
    let (mut unexplained, mut kept) = (0usize, Vec::new());
    for (t, s) in &points {
        let obs: Vec<(usize, Point2<f64>)> = tracks[*t]
            .iter()
            .filter(|o| kept_obs.contains(&(*t, o.image)))
            .map(|o| (o.image, Point2::new(o.x[0], o.x[1])))
            .collect();
        if obs.len() < 2 {
            continue;
        }
        let mats: Vec<Matrix3x4<f64>> = obs
            .iter()
            .map(|(i, _)| {
                cam_from_base[*i]
                    .to_homogeneous()
                    .fixed_view::<3, 4>(0, 0)
                    .into_owned()
            })
            .collect();
        let refs: Vec<&Matrix3x4<f64>> = mats.iter().collect();
        let norm: Vec<[f64; 2]> = obs
            .iter()
            .map(|(_, p)| {
                let n = truth.camera.unproject(*p).unwrap();
                [n.x, n.y]
            })
            .collect();
        let Some(x) = armcal::projective::triangulate_linear(&refs, &norm) else {
            continue;
        };
        let x = Point3::from(x.xyz() / x.w);
        // A track whose observations no true point explains (one of them is a wrong match)
        // triangulates behind a camera; such tracks must stay rare, and are left out.
        let projected: Option<Vec<Point2<f64>>> = obs
            .iter()
            .map(|(i, _)| truth.camera.project(&(cam_from_base[*i] * x)))
            .collect();
        let Some(projected) = projected else {
            unexplained += 1;
            continue;
        };
        for ((_, p), q) in obs.iter().zip(&projected) {
            gt_sq += (q - p).norm_squared();
            nobs += 1;
        }
        gt.push(x);
        rec.push(*s);
        kept.push((*t, *s));
    }
    assert!(
        unexplained * 1000 <= points.len(),
        "{unexplained} of {} tracks explained by no true point",
        points.len()
    );
    let points = kept;
    let gt_rms = (gt_sq / nobs as f64).sqrt();
    let h = fit_homography(&rec, &gt);
    // After mapping, the points agree with the truth, and reproject as the truth does.
    let mut sq = 0.0;
    let mut dist = Vec::new();
    for (j, (t, s)) in points.iter().enumerate() {
        let y = h * s;
        let y = Point3::from(y.xyz() / y.w);
        dist.push((y - gt[j]).norm());
        for o in tracks[*t]
            .iter()
            .filter(|o| kept_obs.contains(&(*t, o.image)))
        {
            let q = truth.camera.project(&(cam_from_base[o.image] * y)).unwrap();
            sq += (q - Point2::new(o.x[0], o.x[1])).norm_squared();
        }
    }
    dist.sort_by(f64::total_cmp);
    let mapped_rms = (sq / nobs as f64).sqrt();
    let median_mm = dist[dist.len() / 2];
    eprintln!(
        "sample: BA RMS {:.3} px, ground-truth RMS {gt_rms:.3} px, mapped-points RMS {mapped_rms:.3} px, median point distance {median_mm:.3} mm, {} points ({unexplained} explained by no true point)",
        art.rms_px,
        points.len()
    );
    assert!(
        art.rms_px <= 1.1 * gt_rms,
        "BA RMS {} vs ground truth {gt_rms}",
        art.rms_px
    );
    assert!(
        mapped_rms <= 1.5 * gt_rms,
        "mapped {mapped_rms} vs {gt_rms}"
    );
    assert!(median_mm < 0.5, "median distance {median_mm} mm");
    cameras_map_to_the_truth(&cams, &h, &truth, &cam_from_base);
}

/// The cameras, mapped by H^-1, are the true ones (up to scale).
fn cameras_map_to_the_truth(
    cams: &[Option<Matrix3x4<f64>>],
    h: &Matrix4<f64>,
    truth: &armcal::render::GroundTruth,
    cam_from_base: &[armcal::geometry::Rigid],
) {
    let hinv = h.try_inverse().unwrap();
    for (i, c) in cams.iter().enumerate() {
        let mapped = c.unwrap() * hinv;
        let k = truth.camera.intrinsics.matrix();
        let truth_p = k * cam_from_base[i]
            .to_homogeneous()
            .fixed_view::<3, 4>(0, 0)
            .into_owned();
        let (a, b) = (mapped / mapped.norm(), truth_p / truth_p.norm());
        let diff = (a - b).norm().min((a + b).norm());
        assert!(diff < 0.02, "camera {i} differs by {diff}");
    }
}

#[test]
fn tabb1_reconstructs_all_views_below_half_a_pixel() {
    let Some(run) = common::tabb1_run("tabb1_reconstructs_all_views_below_half_a_pixel") else {
        return;
    };
    let ws = &run.ws;
    let art: ProjectiveArtifact = ws.read(&armcal::pipeline::projective::PROJECTIVE).unwrap();
    eprintln!(
        "tabb1: {} views, {} points, RMS {:.3} px, distortion corrects up to {:.1} px",
        art.registered.iter().filter(|r| **r).count(),
        art.points,
        art.rms_px,
        art.distortion_max_correction_px
    );
    assert!(art.registered.iter().all(|r| *r), "{:?}", art.unregistered);
    assert!(art.rms_px <= 0.5, "RMS {}", art.rms_px);
    assert!(
        art.distortion_max_correction_px > 5.0,
        "the visible barrel distortion was not found"
    );
}

#[test]
fn a_planar_scene_stops_with_a_data_error_and_keeps_upstream() {
    use armcal::render::scene::{PlaneSpec, SceneSpec};
    use armcal::render::texture::TextureSpec;
    use armcal::render::{render_sequence, RenderOptions};
    let d = tempfile::tempdir().unwrap();
    let scene = SceneSpec {
        planes: vec![PlaneSpec {
            name: "floor".into(),
            origin: [-500.0, -2000.0, 0.0],
            u_axis: [1.0, 0.0, 0.0],
            v_axis: [0.0, 1.0, 0.0],
            size: [3000.0, 4000.0],
            texture: TextureSpec::Procedural {
                seed: 5,
                density: 1.0,
            },
        }],
        ..Default::default()
    };
    let o = RenderOptions {
        images: 5,
        supersampling: 2,
        ..Default::default()
    };
    let seq = render_sequence(&scene, &o).unwrap();
    let (images, poses) = common::write_sequence(&seq, d.path());
    let work = d.path().join("w");
    let err = common::run_pipeline(
        &images,
        &poses,
        &work,
        Config::default(),
        Some("projective"),
    )
    .map(|_| ())
    .unwrap_err();
    assert_eq!(err.exit_code(), 1, "{err}");
    let msg = err.to_string();
    assert!(
        msg.starts_with(
            "the scene is planar: with the lens distortion removed, a homography explains "
        ),
        "{msg}"
    );
    assert!(
        msg.ends_with(
            "(limit 90%); a plane does not determine the structure: add objects off the plane"
        ),
        "{msg}"
    );
    // Nothing upstream is lost, and nothing of the refused stage is kept.
    assert!(work.join("tracks/manifest.json").exists());
    assert!(work.join("init/manifest.json").exists());
    assert!(!work.join("projective/manifest.json").exists());
}

/// The accuracy bench's lab sequence of seed 3 (16 images, sensor noise 1 grey, robot noise
/// 0.02 deg / 0.05 mm) with `config`: the calibration, or the error.
fn lab_seed_3(config: Config) -> Result<armcal::pipeline::calibrate::CalibrationArtifact, String> {
    let (seq, _) = armcal::render::lab_board_sequence(3, 16, 1.0, 0.02, 0.05).unwrap();
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::write_sequence(&seq, d.path());
    let mut config = config;
    config.calibrate.holdout_every = 0;
    let (ws, _) = common::run_pipeline(
        &images,
        &poses,
        &d.path().join("w"),
        config,
        Some("calibrate"),
    )
    .map_err(|e| e.to_string())?;
    let cal: armcal::pipeline::calibrate::CalibrationArtifact =
        ws.read(&armcal::pipeline::calibrate::CALIBRATION).unwrap();
    let t = seq.truth.camera.intrinsics;
    let focal_pct = 100.0 * (cal.intrinsics.alpha_u / t.alpha_u - 1.0);
    let pp_px = (cal.intrinsics.u0 - t.u0).hypot(cal.intrinsics.v0 - t.v0);
    eprintln!("lab seed 3: alpha_u {focal_pct:+.3} %, principal point {pp_px:.2} px off the truth");
    assert!(focal_pct.abs() < 0.1 && pp_px < 1.0, "{focal_pct} {pp_px}");
    Ok(cal)
}

/// Two poorly resected views of the nearly planar table, registered between the intermediate
/// adjustments, once led this sequence's projective model into a wrong minimum that the
/// upgrade then refused. Three safeguards now stand against it, and each alone suffices here
/// (measured one at a time): the trigger (an adjustment at once when a new view reprojects
/// worse than `bundle_trigger_ratio` times the last one), the filter of each new view's
/// observations with the local adjustment, and the upgrade's trimmed view selection, which
/// leaves such views out. The default pipeline must calibrate the sequence to its tolerance.
#[test]
fn a_sequence_with_badly_resected_views_calibrates_to_the_truth() {
    lab_seed_3(Config::default()).unwrap();
}

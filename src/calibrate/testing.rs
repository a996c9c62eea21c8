//! Fixtures of the metric fit's tests: a synthetic eye-in-hand sequence with its truth, the
//! central differences the analytic Jacobians are checked against, and the options of the
//! covariance tests. Every part of the fit is re-exported here for its tests.

pub(super) use super::fit;
pub(super) use super::{model::*, options::*, problem::*, report::*, selfcheck::*, weights::*};
pub(super) use crate::geometry::rigid::rigid;
pub(super) use crate::geometry::{Camera, Distortion, Intrinsics, Rigid};
pub(super) use nalgebra::{Matrix3, Point3, Rotation3, SMatrix, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
pub(super) use rayon::prelude::*;

/// A synthetic eye-in-hand sequence: 16 cameras about 1 m from a 400 mm cloud of points,
/// the reported robot poses off by `pose_noise` (deg, mm per axis), the pixels by
/// `pixel_noise`. Returns the true model, the observations and the reported poses.
pub(super) fn sequence(
    seed: u64,
    pose_noise: (f64, f64),
    pixel_noise: f64,
) -> (MetricModel, Vec<MetricObs>, Vec<Rigid>) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let unit = Normal::new(0.0, 1.0).unwrap_or_else(|_| unreachable!());
    let intrinsics = Intrinsics {
        alpha_u: 800.0,
        alpha_v: 795.0,
        skew: 0.0,
        u0: 322.0,
        v0: 241.0,
    };
    let cam = Camera {
        width: 640,
        height: 480,
        intrinsics,
        distortion: Distortion::default(),
    };
    let cam_from_hand = rigid(
        Rotation3::from_scaled_axis(Vector3::new(0.1, -0.2, 0.3)),
        Vector3::new(40.0, -20.0, 60.0),
    );
    let points: Vec<Point3<f64>> = (0..400)
        .map(|_| {
            Point3::new(
                200.0 * (2.0 * rand::Rng::gen::<f64>(&mut rng) - 1.0),
                200.0 * (2.0 * rand::Rng::gen::<f64>(&mut rng) - 1.0),
                200.0 * (2.0 * rand::Rng::gen::<f64>(&mut rng) - 1.0),
            )
        })
        .collect();
    let mut reported = Vec::new();
    let mut obs = Vec::new();
    for v in 0..16 {
        let a = v as f64 * 0.4;
        let eye = Vector3::new(
            900.0 * a.cos() * 0.5,
            900.0 * a.sin() * 0.5,
            -900.0 + 60.0 * (v % 3) as f64,
        );
        let z = (-eye).normalize();
        let x = z.cross(&Vector3::new(0.3 * a.sin(), 1.0, 0.2)).normalize();
        let y = z.cross(&x);
        let r = Rotation3::from_matrix_unchecked(Matrix3::from_rows(&[
            x.transpose(),
            y.transpose(),
            z.transpose(),
        ]));
        let cam_from_base = rigid(r, -(r * eye));
        let hand_from_base = cam_from_hand.inverse() * cam_from_base;
        let (d, m) = pose_noise;
        let noise: [f64; 6] =
            std::array::from_fn(|k| unit.sample(&mut rng) * if k < 3 { d.to_radians() } else { m });
        reported.push(corrected(&hand_from_base, &noise, &[0.0; 6]));
        for (j, q) in points.iter().enumerate() {
            if let Some(p) = cam.project(&(cam_from_base * q)) {
                if p.x >= 0.0 && p.y >= 0.0 && p.x < 640.0 && p.y < 480.0 {
                    obs.push(MetricObs {
                        view: v,
                        point: j,
                        x: [
                            p.x + pixel_noise * unit.sample(&mut rng),
                            p.y + pixel_noise * unit.sample(&mut rng),
                        ],
                    });
                }
            }
        }
    }
    let model = MetricModel {
        intrinsics,
        distortion: Distortion::default(),
        cam_from_hand,
        points,
        pose_corrections: Vec::new(),
    };
    (model, obs, reported)
}

/// Steps of the central differences: globals, pose corrections (rad, mm), points (mm).
pub(super) const STEPS: [f64; GLOBALS] = [
    1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6, 1e-7, 1e-7, 1e-6, 1e-7, 1e-7, 1e-7, 1e-4, 1e-4, 1e-4,
];

pub(super) const POSE_STEPS: [f64; 6] = [1e-7, 1e-7, 1e-7, 1e-4, 1e-4, 1e-4];

pub(super) const POINT_STEP_MM: f64 = 1e-4;

/// The central differences the analytic Jacobians are checked against.
pub(super) fn linearise_by_differences(
    model: &MetricModel,
    obs: &[MetricObs],
    hand_from_base: &[Rigid],
    free: &[usize],
    poses: bool,
    w_image: f64,
    ow: &[f64],
) -> Vec<Option<Lin>> {
    let (cam, x) = apply(model, &[0.0; GLOBALS]);
    let g = free.len();
    // The perturbed cameras and poses are the same for every observation: built once.
    let globals: Vec<[(Camera, Rigid); 2]> = free
        .iter()
        .map(|&k| {
            let mut d = [0.0; GLOBALS];
            d[k] = STEPS[k];
            let plus = apply(model, &d);
            d[k] = -STEPS[k];
            [plus, apply(model, &d)]
        })
        .collect();
    let views: Vec<(Rigid, Vec<[Rigid; 2]>)> = hand_from_base
        .iter()
        .zip(&model.pose_corrections)
        .map(|(hb, c)| {
            let h = corrected(hb, c, &[0.0; 6]);
            let steps = if poses {
                (0..6)
                    .map(|k| {
                        let mut d = [0.0; 6];
                        d[k] = POSE_STEPS[k];
                        let h1 = corrected(hb, c, &d);
                        d[k] = -POSE_STEPS[k];
                        [h1, corrected(hb, c, &d)]
                    })
                    .collect()
            } else {
                Vec::new()
            };
            (h, steps)
        })
        .collect();
    obs.par_iter()
        .zip(ow.par_iter())
        .map(|(o, f)| {
            let w = w_image * f;
            let q = model.points[o.point];
            let (h, pose_steps) = &views[o.view];
            let h = *h;
            let p = predict(&cam, &x, &h, &q)?;
            let r = [(p[0] - o.x[0]) * w, (p[1] - o.x[1]) * w];
            let mut j = JacobianRow::new();
            for (a, &k) in free.iter().enumerate() {
                let [(c1, x1), (c2, x2)] = &globals[a];
                let (u, v) = (predict(c1, x1, &h, &q)?, predict(c2, x2, &h, &q)?);
                j.push((
                    a,
                    [
                        w * (u[0] - v[0]) / (2.0 * STEPS[k]),
                        w * (u[1] - v[1]) / (2.0 * STEPS[k]),
                    ],
                ));
            }
            if poses {
                for (k, [h1, h2]) in pose_steps.iter().enumerate() {
                    let (u, v) = (predict(&cam, &x, h1, &q)?, predict(&cam, &x, h2, &q)?);
                    j.push((
                        g + 6 * o.view + k,
                        [
                            w * (u[0] - v[0]) / (2.0 * POSE_STEPS[k]),
                            w * (u[1] - v[1]) / (2.0 * POSE_STEPS[k]),
                        ],
                    ));
                }
            }
            let mut jp = SMatrix::<f64, 2, 3>::zeros();
            for a in 0..3 {
                let mut q1 = q;
                q1[a] += POINT_STEP_MM;
                let mut q2 = q;
                q2[a] -= POINT_STEP_MM;
                let (u, v) = (predict(&cam, &x, &h, &q1)?, predict(&cam, &x, &h, &q2)?);
                jp[(0, a)] = w * (u[0] - v[0]) / (2.0 * POINT_STEP_MM);
                jp[(1, a)] = w * (u[1] - v[1]) / (2.0 * POINT_STEP_MM);
            }
            Some(Lin { r, j, jp })
        })
        .collect()
}

/// `noise`'s noise levels as they are (not estimated), one fit with no refits, the tracks
/// unweighted (the weights count a duplicated observation as new degrees of freedom; the
/// tests using this are of the covariance alone): the usual covariance, and clustered.
pub(super) fn covariance_options(noise: CalibrateOptions) -> [CalibrateOptions; 2] {
    let usual = CalibrateOptions {
        estimate_noise: false,
        holdout_every: 0,
        reported_poses_hand_eye: false,
        track_clustered_covariance: false,
        track_weights: false,
        ..noise
    };
    let clustered = CalibrateOptions {
        track_clustered_covariance: true,
        ..usual.clone()
    };
    [usual, clustered]
}

/// The observations with every tenth track's feature moving with the viewpoint: 2 px
/// around a circle as the camera circles the scene (0.4 rad a view), each track from its
/// own phase.
pub(super) fn moving_every_tenth_track(obs: &[MetricObs]) -> Vec<MetricObs> {
    obs.iter()
        .map(|ob| {
            let a = 0.4 * ob.view as f64 + ob.point as f64;
            let x = if ob.point.is_multiple_of(10) {
                [ob.x[0] + 2.0 * a.cos(), ob.x[1] + 2.0 * a.sin()]
            } else {
                ob.x
            };
            MetricObs { x, ..*ob }
        })
        .collect()
}

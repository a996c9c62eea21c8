//! The upgrade of one sequence: eq. 6 solved robustly from the projective cameras and the
//! robot's motions (both readings of the pose file, to name the likely one), judged, the metric
//! camera by RQ decomposition of M = N_1 Y_1, and the scene made metric, P = Y_1^-1 S (eq. 7),
//! reprojected through the robot poses as the last check before the metric fit.

use nalgebra::{Matrix3x4, Matrix4, Vector4};

use crate::geometry::rigid::rigid;
use crate::geometry::rotation::nearest_rotation;
use crate::geometry::{Intrinsics, Rigid};
use crate::motion::{MotionOptions, MotionReport, Verdict};
use crate::projective::distortion::RadialDistortion;

use super::{
    decompose, observation_weights, solve_robust, RobustSolution, UpgradeError, UpgradeOptions,
    MAX_ASPECT, MAX_SKEW_RATIO,
};

/// Largest RMS of the (weighted, normalised) residuals of eq. 6 accepted: the residuals are
/// relative errors of the 3x4 camera matrices, and a start more than 5% off a camera is no
/// start for the metric fit. Measured on consistent sequences: the sample 2e-4, tabb1 7e-4,
/// kuka_1 1e-3, CS_synthetic_1 0.014 (wide baselines, far scene, three rotating views); the
/// sample with its poses reversed 0.046. Consistency itself is judged by the comparisons
/// below, not by this bound.
pub const MAX_EQUATION_RMS: f64 = 0.05;
/// The other reading of the pose file (the inverse transforms) is reported as the likely one
/// when it satisfies eq. 6 this many times better (tabb1: the right reading 7e-4, the reverse
/// 4.6e-3).
pub const ALTERNATIVE_RATIO: f64 = 2.0;
/// Largest median reprojection of the upgraded scene through C X B_1i, as a share of the image
/// diagonal. The upgrade only starts the metric fit, whose robust rounds recover from starts a
/// tenth of the image off (kuka_1 less its first image: a median of 230 px on a 2275 px
/// diagonal; tabb1 2.3 px on 800); poses read in the wrong direction are off by the order of
/// the image itself (tabb1 reversed: 873 px on 800). The metric fit's own checks judge the
/// result.
pub const MAX_METRIC_MEDIAN_SHARE: f64 = 0.25;

/// The median of the positive entries of `v` (0 where none is).
pub fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| *x > 0.0).collect();
    s.sort_by(|a, b| a.total_cmp(b));
    s.get(s.len() / 2).copied().unwrap_or(0.0)
}

/// For the views `ids` (in that order), how many of the model's points each pair sees: the
/// points' tracks, the observations of views outside `ids` ignored.
pub fn shared_points(
    points: &[(usize, Vector4<f64>)],
    tracks: &[crate::tracks::Track],
    ids: &[usize],
) -> Vec<Vec<usize>> {
    let mut place = vec![None; ids.iter().max().map_or(0, |m| m + 1)];
    for (k, &i) in ids.iter().enumerate() {
        place[i] = Some(k);
    }
    let mut ties = vec![vec![0usize; ids.len()]; ids.len()];
    let mut seen = Vec::new();
    for &(track, _) in points {
        let Some(obs) = tracks.get(track) else {
            continue;
        };
        seen.clear();
        seen.extend(
            obs.iter()
                .filter_map(|o| place.get(o.image).copied().flatten()),
        );
        for (a, &i) in seen.iter().enumerate() {
            for &j in &seen[a..] {
                ties[i][j] += 1;
                if i != j {
                    ties[j][i] += 1;
                }
            }
        }
    }
    ties
}

/// The view (its place in `ties`) that shares the most points with the others, the lowest on
/// a tie: the upgrade's reference. The reference is never left out of eq. 6, and its hand
/// frame is Y_1's, so it must lie in the projective frame most views share; a view tied to the
/// rest by few points may sit in a frame of its own (see [`solve_robust`]), and the first
/// registered view can be such a one (CS_synthetic_1 in reverse order: its first image is).
pub fn hub(ties: &[Vec<usize>]) -> usize {
    let shared = |i: usize| -> usize {
        ties[i]
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(_, t)| *t)
            .sum()
    };
    (0..ties.len())
        .max_by_key(|&i| (shared(i), usize::MAX - i))
        .unwrap_or(0)
}

/// What the upgrade of a sequence needs: the registered views' projective cameras, the points
/// with their tracks, the robot poses, and how many observations each view kept.
pub struct SequenceInput<'a> {
    /// Per view: its projective camera where registered.
    pub cams: &'a [Option<Matrix3x4<f64>>],
    /// (track, projective point).
    pub points: &'a [(usize, Vector4<f64>)],
    pub tracks: &'a [crate::tracks::Track],
    /// Per view: base_from_hand as the robot reported it (mm).
    pub base_from_hand: &'a [Rigid],
    /// Per view: the observations the projective model kept.
    pub kept_observations: &'a [usize],
    pub distortion: &'a RadialDistortion,
    /// The pose direction other than the one in force, as the option names it.
    pub other_direction: &'a str,
    /// Per view: its image's name (for the messages).
    pub images: &'a [String],
    /// The motion check's thresholds, applied again to the views eq. 6 keeps.
    pub motion: &'a MotionOptions,
}

/// The accepted upgrade of a sequence.
pub struct SequenceUpgrade {
    /// The view whose hand frame is position 1 ([`hub`]: the one sharing the most points).
    pub reference: usize,
    /// The views eq. 6 kept, and those it left out with their residual.
    pub kept: Vec<usize>,
    pub outliers: Vec<(usize, f64)>,
    pub solution: super::Solution,
    pub intrinsics: Intrinsics,
    pub cam_from_hand: Rigid,
    pub points: MetricPoints,
    /// The motion check of the kept views alone, where eq. 6 left some out (`None` where it
    /// kept every registered view, whose motions the motion stage checked).
    pub kept_motion: Option<MotionReport>,
}

/// Upgrades a sequence: eq. 6 by [`solve_robust`] on the motions B_1i = hand_i_from_base
/// base_from_hand_1, judged by [`judge`] against the other reading of the pose file; then
/// the metric camera and points, refused where the scene reprojects through the robot poses
/// further off than [`MAX_METRIC_MEDIAN_SHARE`] of the image diagonal.
pub fn upgrade_sequence(
    input: &SequenceInput,
    o: &UpgradeOptions,
) -> Result<SequenceUpgrade, UpgradeError> {
    let cams = input.cams;
    let ids: Vec<usize> = (0..cams.len()).filter(|&i| cams[i].is_some()).collect();
    if ids.is_empty() {
        return Err(UpgradeError::NoSolution { starts: 0 });
    }
    let n: Vec<Matrix3x4<f64>> = ids.iter().filter_map(|&i| cams[i]).collect();
    let ties = shared_points(input.points, input.tracks, &ids);
    let at = hub(&ties);
    let reference = ids[at];
    let base_from_ref = input.base_from_hand[reference];
    let b: Vec<Rigid> = ids
        .iter()
        .map(|&i| input.base_from_hand[i].inverse() * base_from_ref)
        .collect();
    let size = (
        input.distortion.center[0] * 2.0 + 1.0,
        input.distortion.center[1] * 2.0 + 1.0,
    );
    let kept: Vec<usize> = ids.iter().map(|&i| input.kept_observations[i]).collect();
    let weights = observation_weights(&kept);
    let solve_with = |b: &[Rigid]| {
        solve_robust(
            &n,
            b,
            &weights,
            &ties,
            at,
            size.0.round() as u32,
            size.1.round() as u32,
            o,
        )
    };
    let robust = solve_with(&b).ok_or(UpgradeError::NoSolution { starts: 24 })?;
    let sol = &robust.solution;
    tracing::debug!(target: "armcal::upgrade", view_rms = ?sol.view_rms, outliers = ?robust.outliers, "eq. 6 residual per view");
    // The other reading of the pose file: each transform inverted.
    let alternative = {
        let inv_ref = base_from_ref.inverse();
        let b_alt: Vec<Rigid> = ids
            .iter()
            .map(|&i| input.base_from_hand[i] * inv_ref)
            .collect();
        solve_with(&b_alt)
            .filter(|a| a.solution.starts.iter().any(|s| s.plausible))
            .map(|a| a.solution.rms)
    };
    judge(&robust, alternative, input.other_direction)?;
    let kept: Vec<usize> = robust.kept.iter().map(|&k| ids[k]).collect();
    let kept_motion = (kept.len() < ids.len())
        .then(|| kept_views_motion(input, &kept, &ids))
        .transpose()?;
    let m = n[at] * sol.y;
    let (c, cam_from_hand, intrinsics, yinv) = metric_camera(&m, &sol.y, sol.starts.len())?;
    let points = metric_points(
        input.points,
        input.tracks,
        cams,
        input.base_from_hand,
        (&yinv, &base_from_ref),
        (&c, &cam_from_hand),
        input.distortion,
    );
    let max_median_px = MAX_METRIC_MEDIAN_SHARE * size.0.hypot(size.1);
    if points.metric_median_px > max_median_px {
        return Err(UpgradeError::Inconsistent {
            advice: String::new(),
            finding: format!(
                "the upgraded scene reprojects at a median {:.1} px through the robot poses ({} observations in front of the cameras; a consistent sequence gives a few px, limit {max_median_px:.0} px, {:.0}% of the image diagonal)",
                points.metric_median_px,
                points.count,
                100.0 * MAX_METRIC_MEDIAN_SHARE
            ),
        });
    }
    Ok(SequenceUpgrade {
        reference,
        kept,
        outliers: robust.outliers.iter().map(|&(k, r)| (ids[k], r)).collect(),
        solution: robust.solution,
        intrinsics,
        cam_from_hand,
        points,
        kept_motion,
    })
}

/// The motion check (section 4.1's conditions, [`crate::motion::check`]) of the views eq. 6
/// kept (`kept`, of the registered `ids`). The motion stage checked every view's motion, but
/// eq. 6 is solved by the kept views alone: where the views it left out held the only
/// rotations about a second axis, Y1 is not determined (the solution then found is one of a
/// family, and the metric fit ends metres away). A failed check is refused here, naming the
/// cause; a weak one is returned for a warning.
fn kept_views_motion(
    input: &SequenceInput,
    kept: &[usize],
    ids: &[usize],
) -> Result<MotionReport, UpgradeError> {
    let poses: Vec<Rigid> = kept.iter().map(|&i| input.base_from_hand[i]).collect();
    let report = crate::motion::check(&poses, input.motion);
    if report.verdict == Verdict::Fail {
        let name = |i: usize| {
            input
                .images
                .get(i)
                .cloned()
                .unwrap_or_else(|| format!("view {i}"))
        };
        let left_out: Vec<String> = ids
            .iter()
            .filter(|i| !kept.contains(i))
            .map(|&i| name(i))
            .collect();
        return Err(UpgradeError::KeptMotionDegenerate {
            kept: kept.len(),
            views: ids.len(),
            left_out: left_out.join(", "),
            reasons: report.reasons.join("; "),
        });
    }
    Ok(report)
}

/// The upgraded scene in the robot-base frame, and how it reprojects through the robot poses.
pub struct MetricPoints {
    /// track, x, y, z per point (mm).
    pub rows: Vec<f64>,
    pub metric_rms_px: f64,
    pub metric_median_px: f64,
    /// Observations in front of their cameras.
    pub count: usize,
}

/// Metric points P = Y^-1 S (hand_1 frame, eq. 7), then base_from_hand_1 P, each point's
/// observations reprojected through C X B_1i (with the projective stage's distortion
/// correction).
pub fn metric_points(
    points: &[(usize, Vector4<f64>)],
    tracks: &[crate::tracks::Track],
    cams: &[Option<Matrix3x4<f64>>],
    base_from_hand: &[Rigid],
    (yinv, base_from_ref): (&Matrix4<f64>, &Rigid),
    (c, cam_from_hand): (&nalgebra::Matrix3<f64>, &Rigid),
    distortion: &crate::projective::distortion::RadialDistortion,
) -> MetricPoints {
    let (yinv, base_from_ref, c, cam_from_hand) = (*yinv, *base_from_ref, *c, *cam_from_hand);
    let mut rows = Vec::new();
    let (mut sq, mut count) = (0.0, 0usize);
    let mut errors = Vec::new();
    for (track, s) in points {
        let p: Vector4<f64> = yinv * s;
        if p.w.abs() < 1e-12 {
            continue;
        }
        let ph = nalgebra::Point3::from(p.xyz() / p.w);
        let pb = base_from_ref * ph;
        rows.extend_from_slice(&[*track as f64, pb.x, pb.y, pb.z]);
        for o in &tracks[*track] {
            let i = o.image;
            if cams[i].is_none() {
                continue;
            }
            let pc = cam_from_hand * (base_from_hand[i].inverse() * pb);
            if pc.z <= 0.0 {
                continue;
            }
            let q = c * pc.coords;
            let u = distortion.undistort([o.x[0], o.x[1]]);
            let e2 = (q.x / q.z - u[0]).powi(2) + (q.y / q.z - u[1]).powi(2);
            sq += e2;
            errors.push(e2.sqrt());
            count += 1;
        }
    }
    let metric_rms_px = (sq / count.max(1) as f64).sqrt();
    // The median, not the RMS: a few points near a camera's plane reproject millions of
    // pixels off in a good upgrade too (the metric fit removes them).
    errors.sort_by(|a, b| a.total_cmp(b));
    let metric_median_px = errors
        .get(errors.len() / 2)
        .copied()
        .unwrap_or(f64::INFINITY);
    MetricPoints {
        rows,
        metric_rms_px,
        metric_median_px,
        count,
    }
}

/// The metric camera of M = N_1 Y_1 by RQ decomposition (C, and X as a rigid transform with
/// the nearest rotation), and Y_1^-1; `NoSolution` where either is singular.
pub fn metric_camera(
    m: &Matrix3x4<f64>,
    y: &Matrix4<f64>,
    starts: usize,
) -> Result<(nalgebra::Matrix3<f64>, Rigid, Intrinsics, Matrix4<f64>), UpgradeError> {
    let (c, r, t) = decompose(m).ok_or(UpgradeError::NoSolution { starts })?;
    let cam_from_hand = rigid(nearest_rotation(&r), t);
    let intrinsics = Intrinsics {
        alpha_u: c[(0, 0)],
        alpha_v: c[(1, 1)],
        skew: c[(0, 1)],
        u0: c[(0, 2)],
        v0: c[(1, 2)],
    };
    // Metric points: P = Y^-1 S (hand_1 frame), then base_from_hand_1 P.
    let yinv: Matrix4<f64> = y.try_inverse().ok_or(UpgradeError::NoSolution { starts })?;
    Ok((c, cam_from_hand, intrinsics, yinv))
}

/// Whether eq. 6's solution is one to go on from: some start gives a real camera, the
/// residual is within [`MAX_EQUATION_RMS`], and the other reading of the pose file (its RMS
/// `alternative`, where it gives a real camera) does not fit [`ALTERNATIVE_RATIO`] times
/// better. A refusal names every test that failed, with its figures.
pub fn judge(
    robust: &RobustSolution,
    alternative: Option<f64>,
    other_direction: &str,
) -> Result<(), UpgradeError> {
    let sol = &robust.solution;
    let plausible = sol.starts.iter().filter(|s| s.plausible).count();
    let alternative_better = alternative.filter(|a| *a * ALTERNATIVE_RATIO < sol.rms);
    if plausible == 0 || sol.rms > MAX_EQUATION_RMS || alternative_better.is_some() {
        let mut failed = Vec::new();
        if let Some(a) = alternative_better {
            failed.push(format!(
                "read as {other_direction} the motions agree better (eq. 6 RMS {a:.4} against {:.4})",
                sol.rms
            ));
        }
        if sol.rms > MAX_EQUATION_RMS {
            failed.push(format!(
                "the self-calibration equations (eq. 6) are left with an RMS residual of {:.4} over {} views (accepted up to {MAX_EQUATION_RMS}; {} views were left out as outliers, fewer than half may be)",
                sol.rms,
                robust.kept.len(),
                robust.outliers.len()
            ));
        }
        if plausible == 0 {
            failed.push(format!(
                "none of the {} starts gives a real camera (aspect below {}, skew below {} of the focal length, principal point near the image)",
                sol.starts.len(),
                MAX_ASPECT,
                MAX_SKEW_RATIO
            ));
        }
        if alternative_better.is_none() {
            failed.push(match alternative {
                Some(a) => {
                    format!("read as {other_direction} the poses do no better (eq. 6 RMS {a:.4})")
                }
                None => {
                    format!("read as {other_direction} the poses give no real camera either")
                }
            });
        }
        return Err(UpgradeError::Inconsistent {
            finding: failed.join("; "),
            advice: match alternative_better {
                Some(_) => format!("; pass --pose-direction {other_direction}"),
                None => String::new(),
            },
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tracks::{Track, TrackObs};
    use nalgebra::{Matrix3, Point3, Rotation3, Vector3};

    /// Every view's motions rotate about two axes, but the views eq. 6 keeps rotate about one:
    /// the kept views' check refuses, naming the views left out; with one of the views that
    /// rotate about the second axis kept, it passes.
    #[test]
    fn kept_views_that_rotate_about_one_axis_are_refused() {
        let pose = |axis: Vector3<f64>, deg: f64, k: f64| {
            rigid(
                Rotation3::from_scaled_axis(axis * deg.to_radians()),
                Vector3::new(100.0 * k, 40.0 * k.sin(), 500.0 + 30.0 * k),
            )
        };
        // Views 0..6 turn about z; 6 and 7 about x as well.
        let mut base_from_hand: Vec<Rigid> = (0..6)
            .map(|k| pose(Vector3::z(), 10.0 * k as f64, k as f64))
            .collect();
        base_from_hand.push(pose(Vector3::x(), 25.0, 6.0));
        base_from_hand.push(pose(Vector3::x(), -20.0, 7.0));
        let images: Vec<String> = (0..8).map(|k| format!("im_{k}.png")).collect();
        let motion = MotionOptions::default();
        assert_eq!(
            crate::motion::check(&base_from_hand, &motion).verdict,
            Verdict::Pass
        );
        let distortion = RadialDistortion::none(640, 480);
        let input = SequenceInput {
            cams: &[],
            points: &[],
            tracks: &[],
            base_from_hand: &base_from_hand,
            kept_observations: &[],
            distortion: &distortion,
            other_direction: "hand_from_base",
            images: &images,
            motion: &motion,
        };
        let ids: Vec<usize> = (0..8).collect();
        let e = kept_views_motion(&input, &[0, 1, 2, 3, 4, 5], &ids)
            .err()
            .expect("refused");
        let text = e.to_string();
        for words in [
            "only 6 of the 8 registered views agree",
            "all rotation axes are parallel",
            "Left out as disagreeing with the robot motions: im_6.png, im_7.png",
        ] {
            assert!(text.contains(words), "{text}");
        }
        let report = kept_views_motion(&input, &[0, 1, 2, 3, 4, 6], &ids).expect("passes");
        assert_eq!(report.verdict, Verdict::Pass);
    }

    /// The reference is the view sharing the most points with the others, not the first: the
    /// points of each view counted over tracks, a view's own observations not counted.
    #[test]
    fn the_reference_is_the_view_sharing_the_most_points() {
        let obs = |images: &[usize]| -> Track {
            images
                .iter()
                .map(|&image| TrackObs {
                    image,
                    feature: 0,
                    x: [0.0, 0.0],
                })
                .collect()
        };
        // View 0 shares 5 tracks with view 1 only; views 1, 2 and 3 share 20; views 2 and 3
        // 10 more; view 2 has 100 tracks of its own, which do not count. Views 2 and 3 share
        // 50 points each with the others: the lower index wins.
        let mut tracks: Vec<Track> = vec![obs(&[0, 1]); 5];
        tracks.extend(vec![obs(&[1, 2, 3]); 20]);
        tracks.extend(vec![obs(&[2]); 100]);
        tracks.extend(vec![obs(&[2, 3]); 10]);
        let points: Vec<(usize, Vector4<f64>)> = (0..tracks.len())
            .map(|t| (t, Vector4::new(0.0, 0.0, 0.0, 1.0)))
            .collect();
        let ties = shared_points(&points, &tracks, &[0, 1, 2, 3]);
        assert_eq!(ties[0], vec![5, 5, 0, 0]);
        assert_eq!(ties[2], vec![0, 20, 130, 30]);
        assert_eq!(hub(&ties), 2);
        // Views outside the registered ones are not counted.
        let ties = shared_points(&points, &tracks, &[0, 3]);
        assert_eq!(ties, vec![vec![5, 0], vec![0, 30]]);
        assert_eq!(hub(&ties), 0);
    }

    /// A camera on a hand at 10 poses looking at points near the base frame's (600, 0, 0), in a
    /// random projective frame; the upgrade recovers C and X, puts the points back in the base
    /// frame, and refuses the poses read the other way, naming the reading that fits.
    #[test]
    fn a_sequence_upgrades_to_its_camera_and_refuses_the_reversed_poses() {
        let c = Matrix3::new(800.0, 0.0, 320.0, 0.0, 790.0, 240.0, 0.0, 0.0, 1.0);
        let cam_from_hand = rigid(
            Rotation3::from_scaled_axis(Vector3::new(0.1, -0.2, 0.3)),
            Vector3::new(30.0, -50.0, 60.0),
        );
        // The camera looks along the base's x axis: hand z along base x.
        let look = Rotation3::from_scaled_axis(Vector3::new(0.0, std::f64::consts::FRAC_PI_2, 0.0));
        let base_from_hand: Vec<Rigid> = (0..10)
            .map(|i| {
                let f = i as f64;
                let wobble = Rotation3::from_scaled_axis(Vector3::new(
                    0.3 * (f * 0.9).sin(),
                    0.25 * (f * 1.3).cos(),
                    0.4 * (f * 0.5).sin(),
                ));
                rigid(
                    look * wobble,
                    Vector3::new(
                        40.0 * (f * 0.3).sin(),
                        30.0 * f.cos(),
                        20.0 * (f * 0.7).sin(),
                    ),
                )
            })
            .collect();
        let h = Matrix4::new(
            1.0, 0.2, -0.1, 30.0, 0.05, 0.9, 0.3, -20.0, -0.2, 0.1, 1.1, 10.0, 1e-4, -2e-4, 3e-4,
            1.0,
        );
        // The projective frame: N_i = M_i H, so Y_1 = H^-1 and S = Y_1 P (P in hand_1 coordinates).
        let hinv = h.try_inverse().expect("invertible");
        let metric = |i: usize| -> Matrix3x4<f64> {
            c * (cam_from_hand * base_from_hand[i].inverse() * base_from_hand[0])
                .to_homogeneous()
                .fixed_view::<3, 4>(0, 0)
                .into_owned()
        };
        let cams: Vec<Option<Matrix3x4<f64>>> = (0..10)
            .map(|i| {
                let p = metric(i) * h;
                Some(p / p.norm())
            })
            .collect();
        let scene: Vec<Point3<f64>> = (0..60)
            .map(|j| {
                let f = j as f64;
                Point3::new(
                    600.0 + 80.0 * (f * 0.37).sin(),
                    150.0 * (f * 0.61).cos(),
                    120.0 * (f * 0.83).sin(),
                )
            })
            .collect();
        let hand1_from_base = base_from_hand[0].inverse();
        let mut points = Vec::new();
        let mut tracks: Vec<Track> = Vec::new();
        for (j, pb) in scene.iter().enumerate() {
            let q = (hand1_from_base * pb).to_homogeneous();
            points.push((j, hinv * q));
            tracks.push(
                (0..10)
                    .map(|i| {
                        let x = metric(i) * q;
                        TrackObs {
                            image: i,
                            feature: j as u32,
                            x: [x.x / x.z, x.y / x.z],
                        }
                    })
                    .collect(),
            );
        }
        let up = upgrade_both_ways(&cams, &points, &tracks, &base_from_hand);
        assert_eq!((up.reference, up.kept.len()), (0, 10));
        assert!(
            (up.intrinsics.alpha_u - 800.0).abs() < 1e-3,
            "{:?}",
            up.intrinsics
        );
        assert!(
            (up.intrinsics.v0 - 240.0).abs() < 1e-3,
            "{:?}",
            up.intrinsics
        );
        let dt = (up.cam_from_hand.translation.vector - cam_from_hand.translation.vector).norm();
        assert!(dt < 1e-3, "{dt}");
        assert!(
            up.points.metric_median_px < 1e-3,
            "{}",
            up.points.metric_median_px
        );
        // The points, back in the base frame.
        let r = &up.points.rows;
        assert!((Point3::new(r[1], r[2], r[3]) - scene[0]).norm() < 1e-3);
    }

    /// Upgrades the sequence as given, and checks that the same poses read the other way
    /// round are refused with the reading that fits named.
    fn upgrade_both_ways(
        cams: &[Option<Matrix3x4<f64>>],
        points: &[(usize, Vector4<f64>)],
        tracks: &[Track],
        base_from_hand: &[Rigid],
    ) -> SequenceUpgrade {
        let distortion = RadialDistortion::none(640, 480);
        let kept = vec![60; 10];
        let run = |poses: &[Rigid], other: &'static str| {
            upgrade_sequence(
                &SequenceInput {
                    cams,
                    points,
                    tracks,
                    base_from_hand: poses,
                    kept_observations: &kept,
                    distortion: &distortion,
                    other_direction: other,
                    images: &[],
                    motion: &MotionOptions::default(),
                },
                &UpgradeOptions::default(),
            )
        };
        let up = run(base_from_hand, "hand_from_base").unwrap_or_else(|e| panic!("{e}"));
        // The same poses read the other way round.
        let reversed: Vec<Rigid> = base_from_hand.iter().map(|p| p.inverse()).collect();
        let e = run(&reversed, "hand_from_base").err().expect("refused");
        assert!(
            e.to_string()
                .contains("read as hand_from_base the motions agree better"),
            "{e}"
        );
        up
    }
}

//! Golden-file regression test of a full run on the bundled sample (images/, poses/): every
//! stage's statistics and the final calibration, hand-eye, standard deviations, the
//! comparison with the ground truth and the hold-out check, against tests/golden/sample.json
//! (tolerances in tests/integration/common/golden.rs). The tabb1 golden file is checked by the tabb1 test
//! in tests/calibrate.rs, which has the run at hand.

use crate::common;

use armcal::pipeline::RunRequest;

#[test]
fn sample_run_matches_the_golden_file() {
    let root = common::root();
    let common::SharedRun { ws, log } = common::sample_run();
    // The calibrate stage states its verdict and its self-check (the figures are golden below).
    assert!(
        log.iter().any(|l| l == "[calibrate] verdict: calibrated"),
        "{log:?}"
    );
    assert!(
        log.iter().any(|l| l.starts_with(
            "[calibrate] self-check: fitted without every 4th view, the 4 views left out are predicted from their robot poses 0.44 px off (median; "
        )),
        "{log:?}"
    );
    assert!(
        log.iter()
            .any(|l| l.starts_with("[calibrate] noise estimated from the fit (")),
        "{log:?}"
    );
    // ... and how it weighed the tracks.
    assert!(
        log.iter().any(|l| l.starts_with(
            "[calibrate] tracks weighed by how well their observations agree on one point: "
        )),
        "{log:?}"
    );
    let mut c = armcal::options::Config::default();
    c.inputs.images = root.join("images");
    c.inputs.poses = root.join("poses/poses.txt");
    let req = RunRequest {
        target: Some("compare".into()),
        ..Default::default()
    };
    armcal::pipeline::run(ws, &c, &req, &mut |_| {}).unwrap();
    let summary = common::golden::summary(
        ws,
        &[
            "poses",
            "motion",
            "features",
            "match",
            "tracks",
            "init",
            "projective",
            "upgrade",
            "calibrate",
            "compare",
        ],
        &[
            (
                "calibrate",
                "calibration.json",
                &[
                    "/intrinsics",
                    "/distortion",
                    "/hand_eye/hand_from_cam_quaternion_xyzw",
                    "/hand_eye/hand_from_cam_translation_mm",
                    "/std_dev",
                    "/fit/rms_per_view_px",
                    "/fit/removed_observations",
                    "/fit/noise",
                    "/holdout",
                    "/warnings",
                ],
            ),
            ("compare", "compare.json", &["/rows", "/holdout"]),
        ],
    );
    common::golden::check("sample", &summary);
}

//! The front end (features, match, tracks) against ground truth on the bundled sample, the
//! acceptance figures on tabb1, and bad images.

use crate::common;

use std::path::Path;

use armcal::geometry::{Camera, Rigid};
use armcal::options::Config;
use armcal::pipeline::tracks::{load_tracks, TrackStats};
use nalgebra::Point2;

/// The track's point through the true cameras (armcal's optimal triangulation, H&Z 12.5) and
/// its largest reprojection error (infinite where it cannot be triangulated in front of them).
fn worst_reprojection(obs: &[(usize, Point2<f64>)], cams: &[Rigid], camera: &Camera) -> f64 {
    let views: Vec<(Rigid, [f64; 2])> = obs.iter().map(|(i, p)| (cams[*i], [p.x, p.y])).collect();
    let Some(x) = armcal::calibrate::triangulate_optimal(camera, &views) else {
        return f64::INFINITY;
    };
    obs.iter()
        .map(|(i, p)| {
            camera
                .project(&(cams[*i] * x))
                .map_or(f64::INFINITY, |q| (q.x - p.x).hypot(q.y - p.y))
        })
        .fold(0.0, f64::max)
}

#[test]
fn sample_tracks_agree_with_the_ground_truth_cameras() {
    let ws = &common::sample_run().ws;
    let truth = common::sample_truth();
    let cams = common::true_cam_from_base(&truth);
    let tracks = load_tracks(ws).unwrap();
    let mut good = 0;
    let mut long = 0;
    for t in &tracks {
        let obs: Vec<(usize, Point2<f64>)> = t
            .iter()
            .map(|o| (o.image, Point2::new(o.x[0], o.x[1])))
            .collect();
        let worst = worst_reprojection(&obs, &cams, &truth.camera);
        if worst < 1.0 {
            good += 1;
        }
        if t.len() >= 3 {
            long += 1;
        }
    }
    let share = good as f64 / tracks.len() as f64;
    eprintln!(
        "sample: {} tracks, {long} of length >= 3, {:.2}% reproject within 1 px in every view",
        tracks.len(),
        100.0 * share
    );
    assert!(
        share >= 0.99,
        "only {:.2}% of tracks reproject within 1 px",
        100.0 * share
    );
    assert!(long >= 1000, "{long} tracks of length >= 3");
    let stats: TrackStats = ws.read(&armcal::pipeline::tracks::TRACK_STATS).unwrap();
    assert_eq!(stats.tracks, tracks.len());
    assert_eq!(stats.tracks_3_or_longer, long);
}

#[test]
fn tabb1_front_end_meets_its_acceptance_figures() {
    let Some(run) = common::tabb1_run("tabb1_front_end_meets_its_acceptance_figures") else {
        return;
    };
    let ws = &run.ws;
    let stats: TrackStats = ws.read(&armcal::pipeline::tracks::TRACK_STATS).unwrap();
    let min = *stats.tracks_per_image.iter().min().unwrap();
    eprintln!(
        "tabb1: {} tracks, {} of length >= 3, every image in >= {min} tracks",
        stats.tracks, stats.tracks_3_or_longer
    );
    assert!(
        stats.tracks_3_or_longer >= 5000,
        "{} tracks of length >= 3",
        stats.tracks_3_or_longer
    );
    assert!(min >= 200, "an image is in only {min} tracks");
}

fn features_error(images: &Path, poses: &Path, work: &Path) -> String {
    common::run_pipeline(images, poses, work, Config::default(), Some("features"))
        .map(|_| ())
        .unwrap_err()
        .to_string()
}

#[test]
fn bad_images_give_clear_errors_and_keep_the_other_images_features() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 4);
    let work = d.path().join("w");
    std::fs::write(images.join("image02.png"), b"").unwrap();
    assert_eq!(
        features_error(&images, &poses, &work),
        "image02.png cannot be decoded as an image (0 bytes); replace or remove it"
    );
    // The other images' features are on disk, and reused once the image is fixed.
    let kept = std::fs::read_dir(work.join("features"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with(".kp.npy")
        })
        .count();
    assert_eq!(kept, 3);
    std::fs::copy(
        common::root().join("images/image02.png"),
        images.join("image02.png"),
    )
    .unwrap();
    let (_, log) =
        common::run_pipeline(&images, &poses, &work, Config::default(), Some("features")).unwrap();
    assert!(
        log.iter()
            .any(|l| l == "[features] reused the features of 3 images from an interrupted run"),
        "{log:?}"
    );

    // An image of another size.
    let small = image::GrayImage::from_pixel(320, 240, image::Luma([128u8]));
    small.save(images.join("image03.png")).unwrap();
    assert_eq!(
        features_error(&images, &poses, &work),
        "image03.png is 320x240 but image00.png is 640x480; all images must come from one camera at one resolution"
    );

    // A huge image among them is refused from its header, before SIFT reads it (SIFT on it took
    // 44 s and 11 GB before the size check).
    image::GrayImage::from_pixel(8000, 6000, image::Luma([128u8]))
        .save(images.join("image03.png"))
        .unwrap();
    let before: usize = std::fs::read_dir(work.join("features"))
        .map(|d| d.count())
        .unwrap_or(0);
    assert_eq!(
        features_error(&images, &poses, &work),
        "image03.png is 8000x6000 but image00.png is 640x480; all images must come from one camera at one resolution"
    );
    let after: usize = std::fs::read_dir(work.join("features"))
        .map(|d| d.count())
        .unwrap_or(0);
    assert_eq!(before, after, "no image's features were computed");

    // A blank image: a named warning, not a failure.
    image::GrayImage::from_pixel(640, 480, image::Luma([90u8]))
        .save(images.join("image03.png"))
        .unwrap();
    let (_, log) =
        common::run_pipeline(&images, &poses, &work, Config::default(), Some("features")).unwrap();
    assert!(
        log.iter().any(|l| l == "[features] warning: image03.png: only 0 features (blank, featureless, blurred or badly exposed?)"),
        "{log:?}"
    );
}

/// A features stage while other threads run SIFT in the same process (the test harness runs
/// tests in parallel; a library user may too). OpenCV's thread count is process-global and
/// `setNumThreads` while another thread is inside SIFT's `parallel_for_` corrupts OpenCV's pool (a
/// SIGSEGV in CI): the stage must leave it alone. Forced reruns that reuse the images' features
/// enter and leave the stage hundreds of times a second, which is where a stage that set and
/// restored the thread count crashed.
#[test]
fn a_features_stage_beside_other_sift_threads_does_not_crash() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 3);
    let work = d.path().join("w");
    let (ws, _) =
        common::run_pipeline(&images, &poses, &work, Config::default(), Some("features")).unwrap();
    let total = |ws: &armcal::runner::Workspace| -> usize {
        let f: armcal::pipeline::features::FeaturesArtifact =
            ws.read(&armcal::pipeline::features::FEATURES).unwrap();
        f.images.iter().map(|e| e.count).sum()
    };
    let first = total(&ws);
    let bytes = std::fs::read(images.join("image00.png")).unwrap();
    let stop = std::sync::atomic::AtomicBool::new(false);
    // Stops the SIFT threads however the scope ends (a panic too, or the scope would wait forever).
    struct StopOnDrop<'a>(&'a std::sync::atomic::AtomicBool);
    impl Drop for StopOnDrop<'_> {
        fn drop(&mut self) {
            self.0.store(true, std::sync::atomic::Ordering::Relaxed);
        }
    }
    let mut c = Config::default();
    c.inputs.images = images.clone();
    c.inputs.poses = poses.clone();
    let req = armcal::pipeline::RunRequest {
        until: Some("features".into()),
        force: vec!["features".into()],
        ..Default::default()
    };
    let (sift_runs, reruns) = std::thread::scope(|s| {
        let _stop = StopOnDrop(&stop);
        let sift: Vec<_> = (0..2)
            .map(|_| {
                s.spawn(|| {
                    let gray = armcal::features::decode_gray("image00.png", &bytes).unwrap();
                    let options = armcal::features::FeatureOptions::default();
                    let mut runs = 0;
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        armcal::features::detect("image00.png", &gray, None, &options).unwrap();
                        runs += 1;
                    }
                    runs
                })
            })
            .collect();
        let started = std::time::Instant::now();
        let mut reruns = 0;
        while reruns < 30 || started.elapsed() < std::time::Duration::from_secs(3) {
            armcal::pipeline::run(&ws, &c, &req, &mut |_| {}).unwrap();
            assert_eq!(total(&ws), first);
            reruns += 1;
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let sift_runs: usize = sift.into_iter().map(|h| h.join().unwrap()).sum();
        (sift_runs, reruns)
    });
    assert!(first > 3000, "{first}");
    assert!(
        sift_runs > 4 && reruns > 20,
        "{sift_runs} SIFT runs, {reruns} reruns"
    );
}

//! The HTML report: self-contained (no network, no script), holding the calibration's
//! numbers, and rendered by a real headless browser (Debian's chromium; tools/test.sh
//! installs it, the test skips with a message where it is absent).

use crate::common;

use armcal::pipeline::calibrate::CalibrationArtifact;
use armcal::pipeline::report::REPORT_FILE;

#[test]
fn report_is_self_contained_and_renders_in_a_headless_browser() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 6);
    let (ws, log) = common::run_pipeline(
        &images,
        &poses,
        &d.path().join("w"),
        armcal::options::Config::default(),
        None,
    )
    .unwrap();
    assert!(
        log.iter().any(|l| l.starts_with("[report] done")),
        "{log:?}"
    );
    let path = ws.artifact_path("report", REPORT_FILE);
    let html = std::fs::read_to_string(&path).unwrap();
    let cal: CalibrationArtifact = ws.read(&armcal::pipeline::calibrate::CALIBRATION).unwrap();
    let alpha_u = format!("{:.2}", cal.intrinsics.alpha_u);
    assert!(html.contains(&alpha_u), "alpha_u {alpha_u} missing");
    assert!(
        !html.contains("<script"),
        "the report must not need scripts"
    );
    for remote in ["src=\"http", "href=\"http", "url(http", "@import"] {
        assert!(!html.contains(remote), "the report fetches {remote}");
    }
    assert_eq!(html.matches("<svg").count(), 6, "six plots");
    // The verdict comes first, before the numbers, with the self-check and the noise levels.
    let verdict = html
        .find("<h2 id=\"verdict\">Verdict</h2><p><b>calibrated")
        .expect("a verdict");
    assert!(verdict < html.find("<h2>Result</h2>").unwrap());
    assert!(html.contains("<p>Self-check: none (switched off, or too few images).</p>"));
    assert!(html.contains("<p>Noise levels the fit weighed with (estimated from the fit): image "));
    assert!(html.contains("<p>Tracks weighed by how well their observations agree on one point: "));
    // Per image by name, the output files with their purpose, and the options of the run.
    let truth = common::sample_truth();
    for name in &truth.images[..6] {
        assert!(
            html.contains(&format!("<tr><td>{name}</td>")),
            "{name} not in the per-image table"
        );
    }
    assert!(html.contains("<li><code>calibrate/calibration.json</code>: everything"));
    assert!(html.contains("<pre id=\"options\">[inputs]"));
    assert!(html.contains("[calibrate]\nskew = true"));
    // The date of the calibration, the image names on the per-view plot (with tooltips), the
    // residual plot framed to the image, the maps' legends.
    let date = armcal::util::time::utc_string(ws.manifest("calibrate").unwrap().finished_unix_s);
    assert!(html.contains(&format!("on {date}.</p>")), "no date {date}");
    for name in &truth.images[..6] {
        assert!(
            html.contains(&format!("<title>{name}: ")),
            "{name} has no bar"
        );
    }
    assert!(html.contains(&format!("image {} x {}", cal.image_width, cal.image_height)));
    assert_eq!(html.matches("camera, optical axis").count(), 2);
    renders_in_a_headless_browser(&path, &alpha_u, d.path());
}

/// The browser half: the page parses into a DOM with its tables and plots, and its
/// screenshot is a rendered page, not a blank one.
fn renders_in_a_headless_browser(path: &std::path::Path, alpha_u: &str, dir: &std::path::Path) {
    let chromium = ["chromium", "chromium-browser"].into_iter().find(|c| {
        std::process::Command::new(c)
            .arg("--version")
            .output()
            .is_ok()
    });
    let Some(chromium) = chromium else {
        eprintln!("SKIPPED the browser half: no chromium (tools/setup.sh --tests installs it)");
        return;
    };
    let url = format!("file://{}", path.display());
    let flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
    ];
    let dom = std::process::Command::new(chromium)
        .args(flags)
        .args(["--dump-dom", &url])
        .output()
        .unwrap();
    assert!(
        dom.status.success(),
        "{}",
        String::from_utf8_lossy(&dom.stderr)
    );
    let dom = String::from_utf8_lossy(&dom.stdout);
    // The browser parsed the page: the tables and plots are in its DOM with the numbers.
    assert!(dom.contains("<table id=\"result\">"), "{dom:.300}");
    assert!(dom.contains(alpha_u));
    assert!(dom.contains("Reprojection residuals") && dom.matches("<svg").count() == 6);
    let png = dir.join("report.png");
    let shot = std::process::Command::new(chromium)
        .args(flags)
        .args([
            "--window-size=1200,2400",
            &format!("--screenshot={}", png.display()),
            &url,
        ])
        .output()
        .unwrap();
    assert!(
        shot.status.success(),
        "{}",
        String::from_utf8_lossy(&shot.stderr)
    );
    // A rendered page of plots is far from blank: many distinct bytes in a large PNG.
    let bytes = std::fs::read(&png).unwrap();
    assert!(
        bytes.starts_with(b"\x89PNG") && bytes.len() > 50_000,
        "{} bytes",
        bytes.len()
    );
    let img = image::load_from_memory(&bytes).unwrap().to_luma8();
    let dark = img.pixels().filter(|p| p[0] < 128).count();
    assert!(
        dark > 10_000,
        "only {dark} dark pixels: the page did not render"
    );
}

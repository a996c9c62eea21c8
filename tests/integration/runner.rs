//! The stage runner: skip when unchanged, rerun on an option change and downstream only,
//! recover from a truncated artifact, and resume after a SIGKILL in the middle of a stage with
//! the same artifacts as an uninterrupted run.

use crate::common;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use armcal::options::Config;
use armcal::pipeline::{self, RunRequest};
use armcal::runner::{RunRecord, Status, Workspace, RUN_RECORD};

fn config(images: &Path, poses: &Path) -> Config {
    let mut c = Config::default();
    c.inputs.images = images.to_path_buf();
    c.inputs.poses = poses.to_path_buf();
    c
}

fn run(ws: &Workspace, c: &Config, req: &RunRequest) -> Vec<String> {
    let mut log = Vec::new();
    pipeline::run(ws, c, req, &mut |l| log.push(l.to_string())).unwrap();
    log
}

fn ran(log: &[String], stage: &str) -> bool {
    log.iter()
        .any(|l| l.starts_with(&format!("[{stage}] running")))
}

fn skipped(log: &[String], stage: &str) -> bool {
    log.iter()
        .any(|l| l == &format!("[{stage}] up to date, skipped"))
}

#[test]
fn skips_when_unchanged_and_reruns_only_downstream_of_a_change() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 4);
    let ws = Workspace::new(d.path().join("work"));
    let mut c = config(&images, &poses);
    let all = RunRequest::default();
    let first = run(&ws, &c, &all);
    assert!(ran(&first, "poses") && ran(&first, "motion"), "{first:?}");
    let second = run(&ws, &c, &all);
    assert!(
        skipped(&second, "poses") && skipped(&second, "motion"),
        "{second:?}"
    );

    // A motion option: only motion reruns, and status names the option.
    c.motion.weak_axis_angle_deg = 20.0;
    let st = ws.statuses(&pipeline::stages(), &c).unwrap();
    assert_eq!(st[0].1, Status::Done);
    assert_eq!(
        st[1].1,
        Status::Stale("option motion.weak_axis_angle_deg changed (10.0 -> 20.0)".into())
    );
    let third = run(&ws, &c, &all);
    assert!(
        skipped(&third, "poses") && ran(&third, "motion"),
        "{third:?}"
    );

    // A pose option upstream: both rerun; the downstream status says why before the run.
    c.poses.rotation_tolerance = 2e-3;
    let st = ws.statuses(&pipeline::stages(), &c).unwrap();
    assert!(
        matches!(&st[0].1, Status::Stale(r) if r == "option poses.rotation_tolerance changed (0.001 -> 0.002)"),
        "{:?}",
        st[0]
    );
    assert_eq!(
        st[1].1,
        Status::Stale("upstream stage `poses` is not done".into())
    );
    let fourth = run(&ws, &c, &all);
    assert!(
        ran(&fourth, "poses") && ran(&fourth, "motion"),
        "{fourth:?}"
    );

    // An input image's bytes change (a byte after the PNG's end: the picture is the same,
    // so the sequence stays consistent): poses is stale because of it.
    let mut bytes = std::fs::read(images.join("image02.png")).unwrap();
    bytes.push(0);
    std::fs::write(images.join("image02.png"), bytes).unwrap();
    let st = ws.statuses(&pipeline::stages(), &c).unwrap();
    assert_eq!(
        st[0].1,
        Status::Stale("input image:image02.png changed".into())
    );

    // --until and --force.
    let fifth = run(
        &ws,
        &c,
        &RunRequest {
            until: Some("poses".into()),
            ..Default::default()
        },
    );
    assert!(
        ran(&fifth, "poses") && !fifth.iter().any(|l| l.starts_with("[motion]")),
        "{fifth:?}"
    );
    let sixth = run(&ws, &c, &RunRequest::default());
    assert!(
        sixth
            .iter()
            .any(|l| l == "[motion] running (stale: upstream stage `poses` changed)"),
        "{sixth:?}"
    );
    let seventh = run(
        &ws,
        &c,
        &RunRequest {
            force: vec!["motion".into()],
            ..Default::default()
        },
    );
    assert!(
        skipped(&seventh, "poses") && seventh.iter().any(|l| l == "[motion] running (forced)"),
        "{seventh:?}"
    );
    let eighth = run(
        &ws,
        &c,
        &RunRequest {
            from: Some("poses".into()),
            ..Default::default()
        },
    );
    assert!(
        eighth.iter().any(|l| l == "[poses] running (forced)") && ran(&eighth, "motion"),
        "{eighth:?}"
    );
}

#[test]
fn recomputes_a_truncated_or_edited_artifact() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 4);
    let ws = Workspace::new(d.path().join("work"));
    let c = config(&images, &poses);
    run(&ws, &c, &RunRequest::default());
    let report = ws.artifact_path("motion", "motion.json");
    let original = std::fs::read(&report).unwrap();
    std::fs::write(&report, &original[..original.len() / 2]).unwrap();
    let st = ws.statuses(&pipeline::stages(), &c).unwrap();
    assert_eq!(
        st[1].1,
        Status::Stale(format!(
            "artifact {} does not match its recorded hash (truncated or edited)",
            report.display()
        ))
    );
    let log = run(&ws, &c, &RunRequest::default());
    assert!(skipped(&log, "poses") && ran(&log, "motion"), "{log:?}");
    assert!(
        log.iter()
            .any(|l| l.contains("does not match its recorded hash")),
        "{log:?}"
    );
    assert_eq!(std::fs::read(&report).unwrap(), original);
    // A downstream read of an edited upstream artifact is refused, not trusted.
    let poses_json = ws.artifact_path("poses", "poses.json");
    let mut bytes = std::fs::read(&poses_json).unwrap();
    bytes[10] ^= 1;
    std::fs::write(&poses_json, &bytes).unwrap();
    let e = ws
        .read_json::<serde_json::Value>("poses", "poses.json")
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        format!("artifact {} does not match its manifest (truncated or edited); rerun the stage `poses` (armcal poses --work ...)", poses_json.display())
    );
}

/// The stages `armcal run` runs with the default options, but the report: it shows the stage
/// timings, a record of the run rather than a result.
fn run_stages() -> Vec<&'static str> {
    let c = Config::default();
    pipeline::stage_names()
        .into_iter()
        .filter(|s| pipeline::in_whole_run(s, &c) && *s != "report")
        .collect()
}

fn artifacts(work: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for stage in run_stages() {
        let mut files: Vec<_> = Vec::new();
        let mut dirs = vec![work.join(stage)];
        while let Some(dir) = dirs.pop() {
            for e in std::fs::read_dir(dir).unwrap().flatten() {
                if e.path().is_dir() {
                    dirs.push(e.path());
                } else {
                    files.push(e.path());
                }
            }
        }
        files.sort();
        for f in files {
            let name = f
                .strip_prefix(work.join(stage))
                .unwrap()
                .to_string_lossy()
                .into_owned();
            if name == "manifest.json" {
                // Everything but the wall time and the time of day must agree.
                let mut m: serde_json::Value =
                    serde_json::from_slice(&std::fs::read(&f).unwrap()).unwrap();
                m["wall_time_s"] = serde_json::Value::Null;
                m["finished_unix_s"] = serde_json::Value::Null;
                m["notes"] = serde_json::Value::Null;
                out.push((format!("{stage}/{name}"), m.to_string().into_bytes()));
            } else {
                out.push((format!("{stage}/{name}"), std::fs::read(&f).unwrap()));
            }
        }
    }
    out
}

/// `armcal run` (the binary `bin`) on the images and poses into `work`, to be started.
fn run_command(bin: &str, images: &Path, poses: &Path, work: &Path) -> Command {
    let mut c = Command::new(bin);
    c.args(["run"])
        .arg(images)
        .arg(poses)
        .arg("--work")
        .arg(work);
    c
}

/// The lines `armcal status` prints for a work directory.
fn status_lines(bin: &str, work: &Path) -> Vec<String> {
    let out = Command::new(bin)
        .args(["status", "--work"])
        .arg(work)
        .output()
        .unwrap();
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect()
}

/// Prints where each artifact that differs between two runs first differs (to read beside
/// the failed assertion).
fn print_first_differences(got: &[(String, Vec<u8>)], want: &[(String, Vec<u8>)]) {
    for (a, b) in got.iter().zip(want).filter(|(a, b)| a.1 != b.1) {
        let (x, y) = (String::from_utf8_lossy(&a.1), String::from_utf8_lossy(&b.1));
        let first = x
            .chars()
            .zip(y.chars())
            .position(|(p, q)| p != q)
            .unwrap_or(0);
        eprintln!(
            "{}: first difference at {first}: {:?} vs {:?}",
            a.0,
            &x[first.saturating_sub(80)..(first + 80).min(x.len())],
            &y[first.saturating_sub(80)..(first + 80).min(y.len())]
        );
    }
}

#[test]
fn resumes_after_sigkill_in_the_middle_of_a_stage() {
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 6);
    let bin = env!("CARGO_BIN_EXE_armcal");
    let reference = d.path().join("reference");
    let status = run_command(bin, &images, &poses, &reference)
        .status()
        .unwrap();
    assert!(status.success());

    let work = d.path().join("work");
    let mut child = run_command(bin, &images, &poses, &work)
        .env(armcal::runner::PAUSE_ENV, "1500")
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // The motion stage writes motion.csv, pauses, then motion.json: kill it in between.
    let first_artifact = work.join("motion/motion.csv");
    let start = Instant::now();
    while !first_artifact.exists() {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the stage never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // While the stage pauses, status names it as running, with the running process's id.
    let running = status_lines(bin, &work);
    assert_eq!(running[0], "poses      done");
    assert!(
        running[1].starts_with(&format!(
            "motion     running now (pid {}, started ",
            child.id()
        )),
        "{running:?}"
    );
    let killed = child.id();
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(!work.join("motion/manifest.json").exists());
    assert!(!work.join("motion/motion.json").exists());

    let text = status_lines(bin, &work);
    assert_eq!(text[0], "poses      done");
    assert!(
        text[1].starts_with(&format!(
            "motion     interrupted: the run of pid {killed} (started "
        )) && text[1].ends_with(" s ago) stopped before it finished; rerun to resume"),
        "{text:?}"
    );
    let c = Config::default();
    let listed: Vec<&str> = pipeline::stage_names()
        .into_iter()
        .filter(|s| pipeline::in_whole_run(s, &c))
        .collect();
    let want: Vec<String> = listed[2..]
        .iter()
        .map(|name| format!("{name:<10} missing: never run"))
        .collect();
    assert_eq!(text[2..], want[..]);

    let out = run_command(bin, &images, &poses, &work).output().unwrap();
    assert!(out.status.success());
    let log = String::from_utf8(out.stderr).unwrap();
    assert!(log.contains("[poses] up to date, skipped"), "{log}");
    assert!(
        log.contains(&format!(
            "[motion] running (interrupted: the run of pid {killed} (started "
        )),
        "{log}"
    );
    let (got, want) = (artifacts(&work), artifacts(&reference));
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(&got), names(&want));
    let differ: Vec<&String> = got
        .iter()
        .zip(&want)
        .filter(|(a, b)| a.1 != b.1)
        .map(|(a, _)| &a.0)
        .collect();
    if !differ.is_empty() {
        print_first_differences(&got, &want);
    }
    assert!(
        differ.is_empty(),
        "artifacts differ from an uninterrupted run: {differ:?}"
    );
}

/// Differences between two runs' artifacts, by name.
fn differing(got: &[(String, Vec<u8>)], want: &[(String, Vec<u8>)]) -> Vec<String> {
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(got), names(want));
    got.iter()
        .zip(want)
        .filter(|(a, b)| a.1 != b.1)
        .map(|(a, _)| a.0.clone())
        .collect()
}

#[test]
fn ten_sigkills_at_seeded_random_moments_resume_to_identical_artifacts() {
    use rand::{Rng, SeedableRng};
    let d = tempfile::tempdir().unwrap();
    let (images, poses) = common::sample_subset(d.path(), 6);
    let bin = env!("CARGO_BIN_EXE_armcal");
    let run = |work: &Path| {
        let mut c = Command::new(bin);
        c.args(["run"])
            .arg(&images)
            .arg(&poses)
            .arg("--work")
            .arg(work)
            .stderr(std::process::Stdio::null());
        c
    };
    let reference = d.path().join("reference");
    let start = Instant::now();
    assert!(run(&reference).status().unwrap().success());
    let whole = start.elapsed();
    // Ten kills at seeded random moments across the stages: each picks a stage and a moment
    // inside it (a fraction of the stage's time in the reference run), in pipeline order; the
    // resumed run is killed that long after this very process has started the stage (its run
    // record names the child's pid; the next stage that runs where that one is complete), so a
    // loaded machine delays the kill rather than moving it to another stage.
    let stages = run_stages();
    let durations: Vec<f64> = stages
        .iter()
        .map(|s| Workspace::new(&reference).manifest(s).unwrap().wall_time_s)
        .collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2026);
    let mut kills: Vec<(usize, f64)> = (0..10)
        .map(|_| (rng.gen_range(0..stages.len()), rng.gen_range(0.0..1.0)))
        .collect();
    kills.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let work = d.path().join("work");
    let (mut interrupted, mut completed) = (0, 0);
    let mut stages_hit = std::collections::BTreeSet::new();
    for (stage, fraction) in kills {
        let mut child = run(&work).spawn().unwrap();
        let (started, pid) = (Instant::now(), child.id());
        // The stage this process is in, at or after the aimed one (a stage already complete
        // is skipped, so the kill lands in the next one that runs).
        let running_in = |s: usize| {
            std::fs::read(work.join(stages[s]).join(RUN_RECORD))
                .ok()
                .and_then(|b| serde_json::from_slice::<RunRecord>(&b).ok())
                .is_some_and(|r| r.pid == pid && r.state == "running")
        };
        let running = || (stage..stages.len()).find(|&s| running_in(s));
        let mut entered = None;
        while entered.is_none()
            && child.try_wait().unwrap().is_none()
            && started.elapsed() < (whole * 10).max(Duration::from_secs(60))
        {
            std::thread::sleep(Duration::from_millis(1));
            entered = running();
        }
        let aimed = entered.unwrap_or(stage);
        // The moment inside the stage, measured by the reference run. Where this run goes
        // through the stage faster (the reference run met a loaded machine), the kill comes as
        // the stage ends rather than in whichever later stage the remaining sleep reaches, or
        // after the run has finished.
        let deadline = Instant::now() + Duration::from_secs_f64(fraction * durations[aimed]);
        while Instant::now() < deadline && (entered.is_none() || running_in(aimed)) {
            std::thread::sleep(Duration::from_millis(1));
        }
        match child.try_wait().unwrap() {
            Some(status) => {
                assert!(status.success());
                completed += 1;
            }
            None => {
                child.kill().unwrap(); // SIGKILL
                child.wait().unwrap();
                interrupted += 1;
                // The stage it was in: the first of the run without a manifest.
                if let Some(s) = stages
                    .iter()
                    .find(|s| !work.join(s).join("manifest.json").exists())
                {
                    stages_hit.insert(*s);
                }
            }
        }
    }
    eprintln!("{interrupted} kills, in stages {stages_hit:?}; {completed} runs completed first");
    assert!(
        interrupted >= 5,
        "only {interrupted} of 10 runs were interrupted"
    );
    assert!(stages_hit.len() >= 3, "kills landed only in {stages_hit:?}");
    assert!(run(&work).status().unwrap().success());
    let differ = differing(&artifacts(&work), &artifacts(&reference));
    assert!(
        differ.is_empty(),
        "artifacts differ after {interrupted} kills ({completed} runs completed first): {differ:?}"
    );
}

/// Copies a work directory (its stage folders and files), so that a test can run stages in it
/// without touching the shared one.
fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &target);
        } else if let Err(err) = std::fs::copy(e.path(), &target) {
            // A temporary file another test's stage renamed meanwhile.
            assert_eq!(err.kind(), std::io::ErrorKind::NotFound, "{err}");
        }
    }
}

/// One summary per run: a stage's verify lines are printed when it runs; a run whose stages
/// are all up to date ends with the calibration's summary once, and a stage's own command
/// (here `compare`, then the report it refreshes) prints nothing of the stages before it.
#[test]
fn the_summary_is_printed_once_however_many_commands_follow() {
    let shared = common::sample_run();
    let verdict = |log: &[String]| {
        log.iter()
            .filter(|l| l.starts_with("[calibrate] verdict: "))
            .count()
    };
    // The run that calibrated printed the verdict once, before export and report.
    assert_eq!(verdict(&shared.log), 1, "{:?}", shared.log);
    let d = tempfile::tempdir().unwrap();
    copy_tree(&shared.ws.root, d.path());
    let ws = Workspace::new(d.path());
    let root = common::root();
    let c = config(&root.join("images"), &root.join("poses/poses.txt"));
    let again = run(
        &ws,
        &c,
        &RunRequest {
            summary: true,
            ..Default::default()
        },
    );
    assert!(skipped(&again, "calibrate"), "{again:?}");
    assert_eq!(verdict(&again), 1, "{again:?}");
    assert!(
        again.last().is_some_and(|l| l.starts_with("[calibrate] ")),
        "the summary ends the run: {again:?}"
    );
    assert!(
        !again
            .iter()
            .any(|l| l.starts_with("[motion] motion check:")),
        "{again:?}"
    );
    for target in ["compare", "report"] {
        let log = run(
            &ws,
            &c,
            &RunRequest {
                target: Some(target.into()),
                ..Default::default()
            },
        );
        assert_eq!(verdict(&log), 0, "{target}: {log:?}");
        assert!(
            !log.iter().any(|l| l.starts_with("[upgrade] alpha_u")),
            "{target}: {log:?}"
        );
    }
}

//! `armcal-bench corpus [DIR...]`: armcal with its defaults on every eye-in-hand data set of a
//! corpus (default: each folder of ../shared/data holding a reference.json), one table.
//!
//! Per set: `armcal run` as a user would run it (the pose options of reference.json, nothing
//! else), timed as a child process (wall time and peak resident memory from wait4), then the
//! classical stages (`armcal classical --board`, timed apart) for the board corners and the
//! joint fit's hold-out. Figures: exit code, views registered by the projective stage and
//! used by the metric fit, alpha_u against the chessboard calibration (%), the principal
//! point's distance from it (px), the hand-eye rotation (deg) and translation (mm) against the
//! published truth where there is one, else against the classical joint fit, and the
//! hold-out prediction of the board corners for both methods by one procedure: every 4th
//! view is held out (calibrate.holdout_every and compare.holdout_every), each method's fit on
//! the training views alone (armcal's self-check, the joint fit's hold-out) triangulates each
//! corner from its training detections through that fit's cameras (robot poses as reported,
//! hand-eye, intrinsics, distortion; minimising the pixel error) and predicts it in the
//! held-out views from their robot poses alone. The joint fit's own prediction through its
//! board model (the square size and the board's planarity, which armcal does not know) is
//! printed beside them. Where `pycolmap` is importable (tools/setup.sh
//! --bench), COLMAP's figures on the same images are printed beside armcal's.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, Context};
use armcal::classical::is_held_out;
use armcal::geometry::{Camera, Rigid};
use armcal::pipeline::calibrate::CalibrationArtifact;
use armcal::pipeline::chessboard::CornersArtifact;
use armcal::pipeline::classical::ClassicalArtifact;
use armcal::pipeline::poses::PosesArtifact;
use armcal::pipeline::projective::ProjectiveArtifact;
use nalgebra::{Rotation3, Vector3};
use serde_json::Value;

#[derive(clap::Args)]
pub struct CorpusArgs {
    /// Data set folders (each with reference.json); default: every one under --data.
    dirs: Vec<PathBuf>,
    #[arg(long, default_value = "../shared/data")]
    data: PathBuf,
    /// Where the work directories go (one per set, recreated).
    #[arg(long, default_value = "target/corpus")]
    work: PathBuf,
    /// Skip the classical stages (no corner hold-out).
    #[arg(long)]
    no_classical: bool,
    /// Skip COLMAP even where pycolmap is installed.
    #[arg(long)]
    no_colmap: bool,
    /// Keep the work directories of an earlier run: armcal then reruns only the stages whose
    /// inputs or options changed (the wall times then count only those).
    #[arg(long)]
    resume: bool,
    /// Further arguments for `armcal run` (after `--`), e.g. `-- --config variant.toml`.
    #[arg(last = true)]
    run_args: Vec<String>,
}

/// A child process's exit code, wall time (s), CPU time (user + system, s) and peak resident
/// memory (MB).
pub(crate) struct Timed {
    pub(crate) code: i32,
    pub(crate) seconds: f64,
    pub(crate) cpu_seconds: f64,
    pub(crate) peak_mb: f64,
}

/// User + system time of a resource usage, s.
pub(crate) fn cpu_seconds(usage: &libc::rusage) -> f64 {
    (usage.ru_utime.tv_sec + usage.ru_stime.tv_sec) as f64
        + (usage.ru_utime.tv_usec + usage.ru_stime.tv_usec) as f64 * 1e-6
}

pub(crate) fn run_timed(cmd: &mut std::process::Command, log: &Path) -> anyhow::Result<Timed> {
    let out = std::fs::File::create(log)?;
    let err = out.try_clone()?;
    let start = Instant::now();
    let child = cmd
        .stdout(out)
        .stderr(err)
        .spawn()
        .with_context(|| format!("cannot start {cmd:?}"))?;
    let pid = child.id() as libc::pid_t;
    let mut status = 0;
    // SAFETY: rusage is plain data, filled by the kernel; pid is our own child, reaped here.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    if r < 0 {
        return Err(anyhow!("wait4 failed: {}", std::io::Error::last_os_error()));
    }
    std::mem::forget(child);
    let code = if libc::WIFEXITED(status) {
        libc::WEXITSTATUS(status)
    } else {
        -1
    };
    Ok(Timed {
        code,
        seconds: start.elapsed().as_secs_f64(),
        cpu_seconds: cpu_seconds(&usage),
        peak_mb: usage.ru_maxrss as f64 / 1024.0,
    })
}

pub(crate) fn armcal_binary() -> anyhow::Result<PathBuf> {
    let me = std::env::current_exe()?;
    let p = me.with_file_name("armcal");
    if p.exists() {
        Ok(p)
    } else {
        Err(anyhow!(
            "no armcal binary beside {}; build it with cargo build --release",
            me.display()
        ))
    }
}

fn read_json<T: serde::de::DeserializeOwned>(p: &Path) -> anyhow::Result<T> {
    let s = std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?;
    serde_json::from_str(&s).with_context(|| format!("cannot parse {}", p.display()))
}

fn rotation_from_rotvec(v: &Value) -> Option<Rotation3<f64>> {
    let a: Vec<f64> = v.as_array()?.iter().filter_map(Value::as_f64).collect();
    (a.len() == 3).then(|| Rotation3::from_scaled_axis(Vector3::new(a[0], a[1], a[2])))
}

fn vec3(v: &Value) -> Option<Vector3<f64>> {
    let a: Vec<f64> = v.as_array()?.iter().filter_map(Value::as_f64).collect();
    (a.len() == 3).then(|| Vector3::new(a[0], a[1], a[2]))
}

/// The reference hand_from_cam: the published truth (4x4, mm) where there is one, else the
/// joint fit's; with its label.
fn reference_hand_eye(r: &Value) -> Option<(Rotation3<f64>, Vector3<f64>, &'static str)> {
    if let Some(m) = r["truth"]["hand_from_cam"].as_array() {
        let rows: Vec<Vec<f64>> = m
            .iter()
            .map(|row| {
                row.as_array()
                    .map(|x| x.iter().filter_map(Value::as_f64).collect())
                    .unwrap_or_default()
            })
            .collect();
        if rows.len() == 4 && rows.iter().all(|r| r.len() == 4) {
            let rot = nalgebra::Matrix3::from_fn(|i, j| rows[i][j]);
            return Some((
                Rotation3::from_matrix(&rot),
                Vector3::new(rows[0][3], rows[1][3], rows[2][3]),
                "truth",
            ));
        }
    }
    let j = &r["joint_fit"];
    Some((
        rotation_from_rotvec(&j["hand_from_cam_rotvec_rad"])?,
        vec3(&j["hand_from_cam_t_mm"])?,
        "joint fit",
    ))
}

/// The corner hold-out of one hold-out calibration (a camera and cam_from_hand fitted on the
/// training views alone): every corner triangulated (base frame, minimising its pixel error,
/// H&Z 12.5) from its detections in the training views through the cameras that calibration
/// and the robot poses as reported give, then predicted in the held-out views from their
/// robot poses alone. Both methods are judged by this one procedure on the same corners: it
/// asks of the joint fit no more than of armcal, which knows nothing of the board's geometry.
/// Returns (median, RMS, count) of the prediction errors, px.
fn corner_holdout(
    cam: &Camera,
    cam_from_hand: &Rigid,
    poses: &PosesArtifact,
    corners: &[(usize, Vec<[f64; 2]>)],
    every: usize,
) -> Option<(f64, f64, usize)> {
    let cam_from_base = armcal::pipeline::calibrate::cam_from_base(cam_from_hand, poses);
    let n_corners = corners.first()?.1.len();
    let mut errors = Vec::new();
    for k in 0..n_corners {
        let views: Vec<(Rigid, [f64; 2])> = corners
            .iter()
            .filter(|(i, _)| !is_held_out(*i, every))
            .map(|(i, c)| (cam_from_base[*i], c[k]))
            .collect();
        if views.len() < 2 {
            continue;
        }
        let Some(q) = armcal::calibrate::triangulate_optimal(cam, &views) else {
            continue;
        };
        for (i, c) in corners.iter().filter(|(i, _)| is_held_out(*i, every)) {
            let e = cam
                .project(&(cam_from_base[*i] * q))
                .map(|p| (p.x - c[k][0]).hypot(p.y - c[k][1]))
                .unwrap_or(f64::INFINITY);
            errors.push(e);
        }
    }
    if errors.is_empty() {
        return None;
    }
    errors.sort_by(|a, b| a.total_cmp(b));
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    Some((errors[errors.len() / 2], rms, errors.len()))
}

/// The Python that has pycolmap: tools/setup.sh --bench's virtual environment, else python3.
fn python() -> String {
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench-venv/bin/python");
    if venv.exists() {
        venv.to_string_lossy().into_owned()
    } else {
        "python3".into()
    }
}

/// COLMAP's figures on the same images (tools/bench/colmap_peer.py through pycolmap, two
/// threads as armcal has, exhaustive matching, one shared SIMPLE_RADIAL camera).
fn colmap(images: &Path, work: &Path) -> Option<(Timed, Value)> {
    let py = python();
    let ok = std::process::Command::new(&py)
        .args(["-c", "import pycolmap"])
        .output()
        .ok()?
        .status
        .success();
    if !ok {
        return None;
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/bench/colmap_peer.py");
    let out = work.join("colmap.json");
    let mut cmd = std::process::Command::new("sh");
    cmd.arg("-c").arg(format!(
        "exec '{}' '{}' '{}' --work '{}' --threads 2 > '{}'",
        py,
        script.display(),
        images.display(),
        work.join("colmap").display(),
        out.display()
    ));
    let t = run_timed(&mut cmd, &work.join("colmap.log")).ok()?;
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).ok()?).ok()?;
    Some((t, v))
}

struct Row {
    name: String,
    cells: Vec<String>,
}

fn f(v: Option<f64>, digits: usize) -> String {
    v.filter(|x| x.is_finite())
        .map(|x| format!("{x:.digits$}"))
        .unwrap_or_else(|| "-".into())
}

/// One data set's inputs and work directories, as its reference.json names them.
struct Set {
    name: String,
    images: PathBuf,
    poses: PathBuf,
    /// The pose options of reference.json as `armcal` flags.
    opts: Vec<String>,
    /// The set's work directory (logs, COLMAP's files).
    work: PathBuf,
    /// armcal's work directory inside it.
    wd: PathBuf,
}

/// The set's inputs from its reference.json, and its work directory made (emptied first
/// unless --resume).
fn prepare_set(dir: &Path, r: &Value, a: &CorpusArgs) -> anyhow::Result<Set> {
    let name = r["name"].as_str().unwrap_or("?").to_string();
    let images = dir.join(r["images"].as_str().unwrap_or("."));
    let poses = dir.join(r["poses"].as_str().unwrap_or("poses.txt"));
    let po = &r["pose_options"];
    let mut opts: Vec<String> = Vec::new();
    for (key, flag) in [
        ("format", "--pose-format"),
        ("length_unit", "--length-unit"),
        ("direction", "--pose-direction"),
    ] {
        if let Some(v) = po[key].as_str() {
            opts.push(flag.into());
            opts.push(v.into());
        }
    }
    let work = a.work.join(&name);
    if !a.resume {
        let _ = std::fs::remove_dir_all(&work);
    }
    std::fs::create_dir_all(&work)?;
    let wd = work.join("armcal");
    Ok(Set {
        name,
        images,
        poses,
        opts,
        work,
        wd,
    })
}

/// `armcal run` on the set as a user would run it (its pose options and `run_args`), timed.
fn run_armcal(armcal: &Path, s: &Set, run_args: &[String]) -> anyhow::Result<Timed> {
    eprintln!("[corpus] {}: armcal run", s.name);
    run_timed(
        std::process::Command::new(armcal)
            .arg("--quiet")
            .arg("run")
            .arg(&s.images)
            .arg(&s.poses)
            // The defaults, not the options a kept work directory holds (under --resume its
            // config names the board of the classical run below, which would make `run`
            // rerun the classical stages and count them).
            .arg("--defaults")
            .args(&s.opts)
            .args(run_args)
            .arg("--work")
            .arg(&s.wd),
        &s.work.join("armcal.log"),
    )
}

/// The chessboard calibration of reference.json: alpha_u, u0, v0 (px).
struct Chessboard {
    alpha_u: Option<f64>,
    u0: Option<f64>,
    v0: Option<f64>,
}

impl Chessboard {
    fn of(r: &Value) -> Self {
        let cb = &r["chessboard"];
        Chessboard {
            alpha_u: cb["alpha_u"].as_f64(),
            u0: cb["u0"].as_f64(),
            v0: cb["v0"].as_f64(),
        }
    }
}

/// armcal's own figures: views registered and used, alpha_u, its deviation from the
/// chessboard calibration (%), the principal point's distance from it (px), and the hand-eye
/// rotation (deg) and translation (mm) errors against the reference hand-eye, with its label.
struct ArmcalFigures {
    registered: Option<usize>,
    used: Option<usize>,
    alpha_u: Option<f64>,
    focal_pct: Option<f64>,
    pp: Option<f64>,
    rot_err: Option<f64>,
    t_err: Option<f64>,
    against: Option<&'static str>,
}

fn armcal_figures(
    r: &Value,
    cb: &Chessboard,
    proj: Option<&ProjectiveArtifact>,
    cal: Option<&CalibrationArtifact>,
) -> ArmcalFigures {
    let registered = proj.map(|p| p.registered.iter().filter(|b| **b).count());
    let used = cal.map(|c| c.fit.rms_per_view_px.iter().filter(|v| v.is_some()).count());
    let focal_pct = cal
        .zip(cb.alpha_u)
        .map(|(c, au)| 100.0 * (c.intrinsics.alpha_u - au) / au);
    let pp = cal.and_then(|c| Some((c.intrinsics.u0 - cb.u0?).hypot(c.intrinsics.v0 - cb.v0?)));
    let he_ref = reference_hand_eye(r);
    let (rot_err, t_err) = match (cal, &he_ref) {
        (Some(c), Some((rr, tr, _))) => {
            let h = c.hand_eye.hand_from_cam;
            let d = rr.inverse() * h.rotation.to_rotation_matrix();
            (
                Some(d.angle().to_degrees()),
                Some((h.translation.vector - tr).norm()),
            )
        }
        _ => (None, None),
    };
    ArmcalFigures {
        registered,
        used,
        alpha_u: cal.map(|c| c.intrinsics.alpha_u),
        focal_pct,
        pp,
        rot_err,
        t_err,
        against: he_ref.map(|h| h.2),
    }
}

/// A corner hold-out's (median, RMS, count) of the prediction errors, px.
type HoldoutFigures = Option<(f64, f64, usize)>;

/// The classical stages' figures: the corner hold-out triangulated through armcal's hold-out
/// fit and through the joint fit's, the joint fit's own prediction through its board model,
/// and the classical stages' wall time (s).
#[derive(Default)]
struct Holdouts {
    armcal: HoldoutFigures,
    joint_triangulated: HoldoutFigures,
    joint: HoldoutFigures,
    classical_s: Option<f64>,
}

/// The board corners of the images the joint fit used, by image index, in the order the
/// classical stage settled on (reversed where it reversed them).
fn used_corners(co: &CornersArtifact, cl: &ClassicalArtifact) -> Vec<(usize, Vec<[f64; 2]>)> {
    cl.image_indices
        .iter()
        .zip(&cl.images)
        .filter_map(|(&i, img)| {
            let c = co
                .images
                .iter()
                .find(|e| &e.image == img)?
                .corners
                .clone()?;
            let c = if cl.reversed.contains(img) {
                c.into_iter().rev().collect()
            } else {
                c
            };
            Some((i, c))
        })
        .collect()
}

/// The classical stages for the corners and the joint fit's hold-out (where reference.json
/// names the board), timed, and both methods' corner hold-outs.
fn classical_holdouts(
    armcal: &Path,
    s: &Set,
    r: &Value,
    cal: Option<&CalibrationArtifact>,
    pos: Option<&PosesArtifact>,
) -> anyhow::Result<Holdouts> {
    let mut out = Holdouts::default();
    let (Some(b), Some(sq)) = (
        r["board"]["inner_corners"].as_str(),
        r["board"]["square_mm"].as_f64(),
    ) else {
        return Ok(out);
    };
    eprintln!("[corpus] {}: armcal classical", s.name);
    let tc = run_timed(
        std::process::Command::new(armcal)
            .arg("--quiet")
            .arg("classical")
            .arg(&s.images)
            .arg(&s.poses)
            .args(&s.opts)
            .args(["--board", b, "--square", &sq.to_string()])
            .arg("--work")
            .arg(&s.wd),
        &s.work.join("classical.log"),
    )?;
    out.classical_s = Some(tc.seconds);
    let corners: Option<CornersArtifact> = read_json(&s.wd.join("chessboard/corners.json")).ok();
    let classical: Option<ClassicalArtifact> =
        read_json(&s.wd.join("classical/classical.json")).ok();
    let (Some(co), Some(cl)) = (corners, classical) else {
        return Ok(out);
    };
    let used = used_corners(&co, &cl);
    let camera = |intrinsics, distortion| Camera {
        width: cl.image_width,
        height: cl.image_height,
        intrinsics,
        distortion,
    };
    // The views the joint fit's hold-out left out (compare.holdout_every); armcal's own
    // hold-out fit (calibrate.holdout_every) counts only where it left out the same ones.
    let every = cl.holdout.as_ref().map(|h| h.every).unwrap_or(0);
    if let (Some(p), true) = (pos, every >= 2) {
        let own = cal
            .and_then(|c| c.holdout.as_ref())
            .filter(|h| h.every == every);
        // Through the hand-eye transform armcal recommends for the reported poses: the one
        // its own self-check (natural features, not these corners) found to predict better.
        let recommended = own.and_then(|h| {
            let f = h.fitted.as_ref()?;
            let cam_from_hand = match (&h.reported_poses, h.reported_poses_predict_better()) {
                (Some(r), Some(true)) => r.cam_from_hand,
                _ => f.cam_from_hand,
            };
            Some((f, cam_from_hand))
        });
        out.armcal = recommended.and_then(|(f, cam_from_hand)| {
            corner_holdout(
                &camera(f.intrinsics, f.distortion),
                &cam_from_hand,
                p,
                &used,
                every,
            )
        });
        out.joint_triangulated = cl
            .holdout
            .as_ref()
            .and_then(|h| h.model.as_ref())
            .and_then(|m| {
                corner_holdout(
                    &camera(m.intrinsics, m.distortion),
                    &m.cam_from_hand,
                    p,
                    &used,
                    every,
                )
            });
    }
    out.joint = cl.holdout.as_ref().map(|h| {
        (
            h.prediction.median_px,
            h.prediction.rms_px,
            h.prediction.count,
        )
    });
    Ok(out)
}

/// A hold-out's table cell: "median / RMS (count)", or "-".
fn hold(h: HoldoutFigures) -> String {
    h.map(|(m, r, n)| format!("{m:.2} / {r:.2} ({n})"))
        .unwrap_or_else(|| "-".into())
}

/// armcal's row of the table.
fn armcal_row(name: &str, t: &Timed, n_images: usize, g: &ArmcalFigures, h: &Holdouts) -> Row {
    Row {
        name: format!("{name} armcal"),
        cells: vec![
            t.code.to_string(),
            format!("{:.1}", t.seconds),
            format!("{:.0}", t.peak_mb),
            format!(
                "{} / {} / {}",
                f(g.registered.map(|v| v as f64), 0),
                f(g.used.map(|v| v as f64), 0),
                n_images
            ),
            f(g.alpha_u, 1),
            f(g.focal_pct, 3),
            f(g.pp, 2),
            f(g.rot_err, 3),
            f(g.t_err, 2),
            g.against.map(|a| a.to_string()).unwrap_or_default(),
            hold(h.armcal),
            hold(h.joint_triangulated),
            hold(h.joint),
            f(h.classical_s, 1),
        ],
    }
}

/// COLMAP's row of the table, from colmap_peer.py's figures `v`.
fn colmap_row(name: &str, tc: &Timed, v: &Value, n_images: usize, cb: &Chessboard) -> Row {
    let fpx = v["focal_px"].as_f64();
    Row {
        name: format!("{name} COLMAP"),
        cells: vec![
            tc.code.to_string(),
            format!("{:.1}", tc.seconds),
            format!("{:.0}", tc.peak_mb),
            format!("{} / - / {}", f(v["registered"].as_f64(), 0), n_images),
            f(fpx, 1),
            f(fpx.zip(cb.alpha_u).map(|(x, au)| 100.0 * (x - au) / au), 3),
            f(
                v["cx"]
                    .as_f64()
                    .zip(v["cy"].as_f64())
                    .zip(cb.u0.zip(cb.v0))
                    .map(|((x, y), (u, w))| (x - u).hypot(y - w)),
                2,
            ),
            "-".into(),
            "-".into(),
            String::new(),
            "-".into(),
            "-".into(),
            "-".into(),
            "-".into(),
        ],
    }
}

/// One data set's rows of the table: armcal's, and COLMAP's where pycolmap is installed.
fn one_set(dir: &Path, a: &CorpusArgs, armcal: &Path) -> anyhow::Result<Vec<Row>> {
    let r: Value = read_json(&dir.join("reference.json"))?;
    let s = prepare_set(dir, &r, a)?;
    let t = run_armcal(armcal, &s, &a.run_args)?;
    let n_images = armcal::imageio::list_images(&s.images)
        .map(|v| v.len())
        .unwrap_or(0);
    let proj: Option<ProjectiveArtifact> = read_json(&s.wd.join("projective/projective.json")).ok();
    let cal: Option<CalibrationArtifact> = read_json(&s.wd.join("calibrate/calibration.json")).ok();
    let pos: Option<PosesArtifact> = read_json(&s.wd.join("poses/poses.json")).ok();
    let cb = Chessboard::of(&r);
    let figures = armcal_figures(&r, &cb, proj.as_ref(), cal.as_ref());
    // Classical stages for the corners and the joint fit's hold-out.
    let holdouts = if a.no_classical {
        Holdouts::default()
    } else {
        classical_holdouts(armcal, &s, &r, cal.as_ref(), pos.as_ref())?
    };
    let mut rows = vec![armcal_row(&s.name, &t, n_images, &figures, &holdouts)];
    if !a.no_colmap {
        eprintln!("[corpus] {}: COLMAP (where pycolmap is installed)", s.name);
        if let Some((tc, v)) = colmap(&s.images, &s.work) {
            rows.push(colmap_row(&s.name, &tc, &v, n_images, &cb));
        }
    }
    Ok(rows)
}

pub fn corpus(a: &CorpusArgs) -> anyhow::Result<()> {
    let armcal = armcal_binary()?;
    let dirs: Vec<PathBuf> = if a.dirs.is_empty() {
        let mut v: Vec<PathBuf> = std::fs::read_dir(&a.data)
            .with_context(|| format!("cannot read {}", a.data.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("reference.json").exists())
            .collect();
        v.sort();
        v
    } else {
        a.dirs.clone()
    };
    if dirs.is_empty() {
        return Err(anyhow!(
            "no data set with a reference.json under {}",
            a.data.display()
        ));
    }
    let mut rows = Vec::new();
    for d in &dirs {
        match one_set(d, a, &armcal) {
            Ok(r) => rows.extend(r),
            Err(e) => eprintln!("[corpus] {}: {e:#}", d.display()),
        }
    }
    println!(
        "| set | exit | wall (s) | peak (MB) | views registered / used / all | alpha_u (px) | alpha_u vs chessboard (%) | principal point vs chessboard (px) | hand-eye rot (deg) | hand-eye trans (mm) | against | corner hold-out, triangulated: armcal median / RMS (n) | joint fit median / RMS (n) | joint fit through its board model | classical stages (s) |"
    );
    println!("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: |");
    for r in rows {
        println!("| {} | {} |", r.name, r.cells.join(" | "));
    }
    Ok(())
}

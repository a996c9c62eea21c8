//! `armcal-render`: renders a synthetic eye-in-hand sequence with its ground truth.
//!
//! Writes IMAGES/image00.png ..., POSES/poses.txt (or .csv: the hand poses as the robot
//! reported them, base_from_hand, mm) and POSES/ground_truth.json (intrinsics, distortion,
//! hand_from_cam, true and reported poses, the scene, the options and the seed).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use armcal::render::scene::{ChessboardSpec, SceneSpec, DEFAULT_SCENE, LAB_BOARD_JITTER_MM};
use armcal::render::trajectory::MotionKind;
use armcal::render::{render_sequence, RenderOptions};
use armcal::util::write_atomic;
use clap::{Parser, ValueEnum};

#[derive(Clone, Copy, ValueEnum)]
enum PoseOut {
    /// Count line, then four lines of four numbers a pose (base_from_hand, mm).
    Matrix,
    /// CSV: image,tx,ty,tz,qx,qy,qz,qw (mm).
    Csv,
}

#[derive(Parser)]
#[command(
    name = "armcal-render",
    about = "Render a synthetic eye-in-hand sequence with ground truth"
)]
struct Args {
    /// Folder for the images.
    #[arg(long, default_value = "images")]
    images_dir: PathBuf,
    /// Folder for the pose file and ground_truth.json.
    #[arg(long, default_value = "poses")]
    poses_dir: PathBuf,
    /// Scene file (TOML, see src/render/scene.rs) [default: tools/scenes/lab.toml, built in].
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Render options as TOML (the `options` of a ground_truth.json); flags override it.
    #[arg(long)]
    options: Option<PathBuf>,
    #[arg(long)]
    seed: Option<u64>,
    /// Number of images.
    #[arg(long)]
    count: Option<usize>,
    /// Kind of hand motion (the degenerate kinds are for testing the motion check).
    #[arg(long, value_enum)]
    motion: Option<MotionKind>,
    /// Lay an 8x6-inner-corner chessboard of 28.5 mm squares on the table, and (unless
    /// --options is given) aim the cameras at its centre.
    #[arg(long)]
    chessboard: bool,
    /// Sensor noise, grey levels.
    #[arg(long)]
    noise: Option<f64>,
    /// Optical blur, pixels.
    #[arg(long)]
    blur: Option<f64>,
    #[arg(long)]
    vignetting: Option<f64>,
    /// Rays per pixel along each axis.
    #[arg(long)]
    supersampling: Option<u32>,
    /// Robot pose noise: rotation, deg.
    #[arg(long)]
    robot_noise_deg: Option<f64>,
    /// Robot pose noise: translation, mm.
    #[arg(long)]
    robot_noise_mm: Option<f64>,
    /// Render without lens distortion.
    #[arg(long)]
    no_distortion: bool,
    #[arg(long, value_enum, default_value = "matrix")]
    pose_format: PoseOut,
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let mut scene = match &a.scene {
        Some(p) => SceneSpec::from_toml(
            &std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?,
        )
        .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?,
        None => SceneSpec::from_toml(DEFAULT_SCENE)
            .map_err(|e| anyhow::anyhow!("built-in scene: {e}"))?,
    };
    if a.chessboard {
        scene.chessboard = Some(ChessboardSpec::lab_table());
    }
    let mut o: RenderOptions = match &a.options {
        Some(p) => toml::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?,
        )
        .with_context(|| format!("{}: not render options", p.display()))?,
        None => {
            let mut o = RenderOptions::default();
            if a.chessboard {
                // Look at the board's centre, so that it is seen whole in most views.
                let c = ChessboardSpec::lab_table().centre();
                o.trajectory.target = [c[0], c[1], 0.0];
                o.trajectory.target_jitter_mm = LAB_BOARD_JITTER_MM;
            }
            o
        }
    };
    macro_rules! set {
        ($flag:expr, $field:expr) => {
            if let Some(v) = $flag {
                $field = v;
            }
        };
    }
    set!(a.seed, o.seed);
    set!(a.count, o.images);
    set!(a.motion, o.trajectory.motion);
    set!(a.noise, o.noise_sigma);
    set!(a.blur, o.blur_sigma_px);
    set!(a.vignetting, o.vignetting);
    set!(a.supersampling, o.supersampling);
    set!(a.robot_noise_deg, o.robot_noise_deg);
    set!(a.robot_noise_mm, o.robot_noise_mm);
    if a.no_distortion {
        o.camera.distortion = Default::default();
    }
    if let Err(e) = o.validate() {
        bail!("invalid render options: {e}");
    }
    let start = Instant::now();
    let seq = render_sequence(&scene, &o).map_err(|e| anyhow::anyhow!(e))?;
    let rendered = start.elapsed().as_secs_f64();
    for (img, name) in seq.images.iter().zip(&seq.truth.images) {
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
        write_atomic(&a.images_dir.join(name), &png)?;
    }
    let poses = &seq.truth.base_from_hand_reported;
    let (file, text) = match a.pose_format {
        PoseOut::Matrix => ("poses.txt", armcal::poses::format_matrix_file(poses)),
        PoseOut::Csv => {
            let mut s = String::from("image,tx,ty,tz,qx,qy,qz,qw\n");
            for (p, name) in poses.iter().zip(&seq.truth.images) {
                let (t, q) = (p.translation.vector, p.rotation);
                s.push_str(&format!(
                    "{name},{:.9},{:.9},{:.9},{:.12},{:.12},{:.12},{:.12}\n",
                    t.x, t.y, t.z, q.i, q.j, q.k, q.w
                ));
            }
            ("poses.csv", s)
        }
    };
    write_atomic(&a.poses_dir.join(file), text.as_bytes())?;
    write_atomic(
        &a.poses_dir.join("ground_truth.json"),
        &serde_json::to_vec_pretty(&seq.truth)?,
    )?;
    eprintln!(
        "rendered {} images {}x{} in {rendered:.2} s ({} threads) into {}; poses in {}",
        seq.images.len(),
        o.camera.width,
        o.camera.height,
        rayon::current_num_threads(),
        a.images_dir.display(),
        a.poses_dir.join(file).display()
    );
    Ok(())
}

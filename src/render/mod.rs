//! Synthetic eye-in-hand sequences with ground truth: the data every stage is judged against,
//! and the bundled sample of the README's demo (tools/render writes them to disk).
//!
//! A scene of textured planes and boxes (mm, robot-base frame; [`scene`]) is seen by a camera
//! with intrinsics C and OpenCV distortion ([`crate::geometry::Camera`]) rigidly fixed to the
//! hand by `hand_from_cam` (= X^-1 in the paper's eq. 4). For each hand pose `base_from_hand_i`
//! ([`trajectory`]), `base_from_cam_i = base_from_hand_i * hand_from_cam`, and each pixel
//! averages `supersampling^2` rays through its area, each traced back through the inverse lens
//! distortion (Newton) into the scene. Then optional vignetting, Gaussian blur, Gaussian sensor
//! noise, and 8-bit quantisation. Everything random comes from the seed: the same options give
//! the same bytes, whatever the thread count.

pub mod scene;
pub mod texture;
pub mod trajectory;

use image::GrayImage;
use nalgebra::{Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::rigid::{serde_rigid, serde_rigid_vec};
use crate::geometry::{Camera, Distortion, Intrinsics, Rigid};
use scene::{Scene, SceneSpec};
use texture::mix;
use trajectory::TrajectoryOptions;

/// How a sequence is rendered. The defaults mimic a real setup: focal about 800 px, principal
/// point a few pixels off centre, k1 = -0.1, hand-eye 10 cm with a rotation of about 30 deg,
/// sensor noise of 1 grey level, robot noise 0.02 deg and 0.05 mm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderOptions {
    pub seed: u64,
    pub images: usize,
    pub camera: Camera,
    #[serde(with = "serde_rigid")]
    pub hand_from_cam: Rigid,
    pub trajectory: TrajectoryOptions,
    /// Rays per pixel along each axis (n x n, stratified).
    pub supersampling: u32,
    /// Gaussian blur of the optics, pixels (0: none).
    pub blur_sigma_px: f64,
    /// Brightness loss at the image corners, 0 (none) to 1 (black corners), quadratic in radius.
    pub vignetting: f64,
    /// Gaussian sensor noise, grey levels (0: none).
    pub noise_sigma: f64,
    /// Grey levels of texture value 0 and 1.
    pub black_level: f64,
    pub white_level: f64,
    /// Noise on the reported robot poses: rotation (deg, per axis) and translation (mm, per axis).
    pub robot_noise_deg: f64,
    pub robot_noise_mm: f64,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            seed: 1,
            images: 16,
            camera: Camera {
                width: 640,
                height: 480,
                intrinsics: Intrinsics {
                    alpha_u: 800.0,
                    alpha_v: 797.0,
                    skew: 0.0,
                    u0: 323.4,
                    v0: 236.8,
                },
                distortion: Distortion {
                    k1: -0.1,
                    k2: 0.02,
                    p1: 0.0,
                    p2: 0.0,
                    k3: 0.0,
                },
            },
            hand_from_cam: default_hand_from_cam(),
            trajectory: TrajectoryOptions::default(),
            supersampling: 3,
            blur_sigma_px: 0.4,
            vignetting: 0.1,
            noise_sigma: 1.0,
            black_level: 20.0,
            white_level: 235.0,
            robot_noise_deg: 0.02,
            robot_noise_mm: 0.05,
        }
    }
}

/// The default hand-eye transform: a camera bolted 10 cm off the flange, looking roughly along
/// the hand's z axis, turned by some tens of degrees.
pub fn default_hand_from_cam() -> Rigid {
    let r = nalgebra::Rotation3::from_euler_angles(
        12f64.to_radians(),
        -18f64.to_radians(),
        20f64.to_radians(),
    );
    crate::geometry::rigid::rigid(r, Vector3::new(55.0, -40.0, 75.0))
}

impl RenderOptions {
    pub fn validate(&self) -> Result<(), String> {
        if self.images < 2 {
            return Err("a sequence needs at least 2 images".into());
        }
        if self.supersampling == 0 || self.supersampling > 16 {
            return Err("supersampling must lie in 1..=16".into());
        }
        if self.camera.width == 0 || self.camera.height == 0 {
            return Err("the image size must be positive".into());
        }
        if !(0.0..=1.0).contains(&self.vignetting)
            || self.blur_sigma_px < 0.0
            || self.noise_sigma < 0.0
        {
            return Err("vignetting lies in [0, 1]; blur and noise are not negative".into());
        }
        self.trajectory.validate()
    }
}

/// Everything true about a rendered sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    pub camera: Camera,
    /// Camera coordinates to hand coordinates (X^-1 of the paper's eq. 4), mm.
    #[serde(with = "serde_rigid")]
    pub hand_from_cam: Rigid,
    /// The paper's X: hand coordinates to camera coordinates.
    #[serde(with = "serde_rigid")]
    pub cam_from_hand: Rigid,
    pub images: Vec<String>,
    /// The poses the hand really had.
    #[serde(with = "serde_rigid_vec")]
    pub base_from_hand_true: Vec<Rigid>,
    /// The poses written to the pose file (with the robot noise).
    #[serde(with = "serde_rigid_vec")]
    pub base_from_hand_reported: Vec<Rigid>,
    /// The chessboard's inner corners in the base frame, if the scene has one.
    pub chessboard_corners: Option<Vec<[f64; 3]>>,
    pub scene: SceneSpec,
    pub options: RenderOptions,
}

/// A rendered sequence: images and their ground truth.
pub struct Sequence {
    pub images: Vec<GrayImage>,
    pub truth: GroundTruth,
}

impl Sequence {
    /// Writes the sequence into `dir` as the pipeline reads it: `images/` (PNG), `poses.txt`
    /// (the reported poses, base_from_hand, mm, a matrix file) and `ground_truth.json` beside
    /// it; returns the images folder and the pose file.
    pub fn write(
        &self,
        dir: &std::path::Path,
    ) -> std::io::Result<(std::path::PathBuf, std::path::PathBuf)> {
        let images = dir.join("images");
        std::fs::create_dir_all(&images)?;
        for (img, name) in self.images.iter().zip(&self.truth.images) {
            img.save(images.join(name)).map_err(std::io::Error::other)?;
        }
        let poses = dir.join("poses.txt");
        std::fs::write(
            &poses,
            crate::poses::format_matrix_file(&self.truth.base_from_hand_reported),
        )?;
        std::fs::write(
            dir.join("ground_truth.json"),
            serde_json::to_vec(&self.truth).map_err(std::io::Error::other)?,
        )?;
        Ok((images, poses))
    }
}

/// Ray directions (x, y, 1) in camera coordinates for every sub-sample of every pixel,
/// row-major, `n * n` per pixel; NaN where the lens model cannot be inverted.
pub fn sample_rays(camera: &Camera, n: u32) -> Vec<[f64; 2]> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let per = (n * n) as usize;
    let mut rays = vec![[f64::NAN; 2]; w * h * per];
    rays.par_chunks_mut(w * per)
        .enumerate()
        .for_each(|(y, row)| {
            for x in 0..w {
                for sy in 0..n {
                    for sx in 0..n {
                        // Pixel (x, y) covers [x - 0.5, x + 0.5] (OpenCV's centres at integers).
                        let px = x as f64 - 0.5 + (sx as f64 + 0.5) / n as f64;
                        let py = y as f64 - 0.5 + (sy as f64 + 0.5) / n as f64;
                        if let Some(r) = camera.unproject(nalgebra::Point2::new(px, py)) {
                            row[x * per + (sy * n + sx) as usize] = [r.x, r.y];
                        }
                    }
                }
            }
        });
    rays
}

/// Renders the radiance (texture values averaged over each pixel) of one view.
fn render_radiance(
    scene: &Scene,
    camera: &Camera,
    rays: &[[f64; 2]],
    per: usize,
    base_from_cam: &Rigid,
) -> Vec<f64> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let origin = Point3::from(base_from_cam.translation.vector);
    let r = base_from_cam.rotation.to_rotation_matrix();
    let mut out = vec![0.0; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, px) in row.iter_mut().enumerate() {
            let base = (y * w + x) * per;
            let mut sum = 0.0;
            for ray in &rays[base..base + per] {
                sum += if ray[0].is_nan() {
                    0.0
                } else {
                    scene.trace(&origin, &(r * Vector3::new(ray[0], ray[1], 1.0)))
                };
            }
            *px = sum / per as f64;
        }
    });
    out
}

/// Separable Gaussian blur with clamped borders.
fn blur(img: &mut [f64], w: usize, h: usize, sigma: f64) {
    if sigma <= 0.0 {
        return;
    }
    let radius = (3.0 * sigma).ceil() as i64;
    let kernel: Vec<f64> = (-radius..=radius)
        .map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let norm: f64 = kernel.iter().sum();
    let kernel: Vec<f64> = kernel.iter().map(|k| k / norm).collect();
    let mut tmp = vec![0.0; w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, out) in row.iter_mut().enumerate() {
            *out = kernel
                .iter()
                .enumerate()
                .map(|(k, kv)| {
                    kv * img[y * w + (x as i64 + k as i64 - radius).clamp(0, w as i64 - 1) as usize]
                })
                .sum();
        }
    });
    img.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, out) in row.iter_mut().enumerate() {
            *out = kernel
                .iter()
                .enumerate()
                .map(|(k, kv)| {
                    kv * tmp[(y as i64 + k as i64 - radius).clamp(0, h as i64 - 1) as usize * w + x]
                })
                .sum();
        }
    });
}

/// Renders one view from its camera pose: radiance, vignetting, blur, noise, quantisation.
pub fn render_view(
    scene: &Scene,
    options: &RenderOptions,
    rays: &[[f64; 2]],
    base_from_cam: &Rigid,
    noise_seed: u64,
) -> GrayImage {
    let cam = &options.camera;
    let (w, h) = (cam.width as usize, cam.height as usize);
    let per = (options.supersampling * options.supersampling) as usize;
    let mut img = render_radiance(scene, cam, rays, per, base_from_cam);
    if options.vignetting > 0.0 {
        let (cx, cy) = (cam.intrinsics.u0, cam.intrinsics.v0);
        let r2max = (w as f64 * 0.5).powi(2) + (h as f64 * 0.5).powi(2);
        for (k, v) in img.iter_mut().enumerate() {
            let (x, y) = ((k % w) as f64 - cx, (k / w) as f64 - cy);
            *v *= 1.0 - options.vignetting * (x * x + y * y) / r2max;
        }
    }
    blur(&mut img, w, h, options.blur_sigma_px);
    let mut rng = ChaCha8Rng::seed_from_u64(noise_seed);
    let noise = Normal::new(0.0, options.noise_sigma.max(1e-300)).ok();
    let span = options.white_level - options.black_level;
    let pixels: Vec<u8> = img
        .iter()
        .map(|v| {
            let mut g = options.black_level + span * v;
            if options.noise_sigma > 0.0 {
                if let Some(n) = &noise {
                    g += n.sample(&mut rng);
                }
            }
            g.round().clamp(0.0, 255.0) as u8
        })
        .collect();
    // The buffer has exactly w * h bytes, so this cannot fail.
    GrayImage::from_raw(cam.width, cam.height, pixels)
        .unwrap_or_else(|| GrayImage::new(cam.width, cam.height))
}

/// Renders a whole sequence.
pub fn render_sequence(spec: &SceneSpec, options: &RenderOptions) -> Result<Sequence, String> {
    options.validate()?;
    let scene = spec.build(options.seed);
    let (truth_poses, reported) = trajectory::hand_poses(options);
    let rays = sample_rays(&options.camera, options.supersampling);
    let images: Vec<GrayImage> = truth_poses
        .iter()
        .enumerate()
        .map(|(i, base_from_hand)| {
            let base_from_cam = base_from_hand * options.hand_from_cam;
            render_view(
                &scene,
                options,
                &rays,
                &base_from_cam,
                mix(mix(options.seed, 0x5EED), i as u64),
            )
        })
        .collect();
    let names = (0..options.images).map(image_name).collect();
    Ok(Sequence {
        images,
        truth: GroundTruth {
            camera: options.camera,
            hand_from_cam: options.hand_from_cam,
            cam_from_hand: options.hand_from_cam.inverse(),
            images: names,
            base_from_hand_true: truth_poses,
            base_from_hand_reported: reported,
            chessboard_corners: spec.chessboard.as_ref().map(|c| c.corners()),
            scene: spec.clone(),
            options: options.clone(),
        },
    })
}

/// The lab scene ([`scene::DEFAULT_SCENE`]) with its chessboard on the table
/// ([`scene::ChessboardSpec::lab_table`]) and the cameras aimed at the board (jittered by
/// [`scene::LAB_BOARD_JITTER_MM`]): `images` views of seed `seed`, with sensor noise
/// `sensor_noise` (grey levels) and robot noise in deg and mm. The accuracy bench's sequences.
pub fn lab_board_sequence(
    seed: u64,
    images: usize,
    sensor_noise: f64,
    robot_noise_deg: f64,
    robot_noise_mm: f64,
) -> Result<(Sequence, scene::ChessboardSpec), String> {
    lab_sequence(
        seed,
        images,
        sensor_noise,
        robot_noise_deg,
        robot_noise_mm,
        true,
    )
}

/// [`lab_board_sequence`], with the chessboard on the table or, `with_board` false, without it
/// (the table's own texture where it lay): the same views of a scene with no pattern.
pub fn lab_sequence(
    seed: u64,
    images: usize,
    sensor_noise: f64,
    robot_noise_deg: f64,
    robot_noise_mm: f64,
    with_board: bool,
) -> Result<(Sequence, scene::ChessboardSpec), String> {
    let mut spec = SceneSpec::from_toml(scene::DEFAULT_SCENE)?;
    let board = scene::ChessboardSpec::lab_table();
    let c = board.centre();
    spec.chessboard = with_board.then(|| board.clone());
    let mut o = RenderOptions {
        seed,
        images,
        noise_sigma: sensor_noise,
        robot_noise_deg,
        robot_noise_mm,
        ..Default::default()
    };
    o.trajectory.target = [c[0], c[1], 0.0];
    o.trajectory.target_jitter_mm = scene::LAB_BOARD_JITTER_MM;
    Ok((render_sequence(&spec, &o)?, board))
}

/// File name of image `i` of a rendered sequence.
pub fn image_name(i: usize) -> String {
    format!("image{i:02}.png")
}

//! Hand trajectories that keep the scene in view.
//!
//! The camera looks at a target point from a direction given by azimuth and elevation (azimuth
//! 0: from the robot's side, looking along +x), at a distance, rolled about its optical axis;
//! the hand pose follows as `base_from_hand = base_from_cam * cam_from_hand`. The default
//! sweeps the azimuth across the scene while elevation, distance, roll and the looked-at point
//! vary, so the motions rotate about many axes and translate along them (the paper's
//! uniqueness condition, section 4.1). Note that cameras at one distance all looking at one
//! point are rotations about that point, whose translations are orthogonal to their axes: the
//! `orbit` degeneracy, one of the three kinds made on purpose for the degeneracy tests.

use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::texture::mix;
use super::RenderOptions;
use crate::geometry::rigid::rigid;
use crate::geometry::Rigid;

/// What kind of motion the hand makes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum MotionKind {
    /// Rotations about many axes with translations along them: the solution is unique.
    General,
    /// Degenerate: the orientation never changes.
    Translation,
    /// Degenerate: every rotation about one vertical axis (with translation along it).
    OneAxis,
    /// Degenerate: rotations about one point, so translations are orthogonal to the axes.
    Orbit,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrajectoryOptions {
    pub motion: MotionKind,
    /// The point looked at, base frame, mm.
    pub target: [f64; 3],
    pub distance_mm: [f64; 2],
    pub elevation_deg: [f64; 2],
    pub azimuth_deg: [f64; 2],
    /// Largest roll about the optical axis, deg.
    pub roll_deg: f64,
    /// Largest offset of the looked-at point, mm, per axis.
    pub target_jitter_mm: f64,
}

impl Default for TrajectoryOptions {
    fn default() -> Self {
        TrajectoryOptions {
            motion: MotionKind::General,
            target: [760.0, 0.0, 80.0],
            distance_mm: [520.0, 800.0],
            elevation_deg: [30.0, 62.0],
            azimuth_deg: [-32.0, 32.0],
            roll_deg: 25.0,
            target_jitter_mm: 70.0,
        }
    }
}

impl TrajectoryOptions {
    pub fn validate(&self) -> Result<(), String> {
        let ordered = |r: [f64; 2]| r[0] <= r[1];
        if !(ordered(self.distance_mm) && ordered(self.elevation_deg) && ordered(self.azimuth_deg))
        {
            return Err("trajectory ranges must be [low, high]".into());
        }
        if self.distance_mm[0] <= 0.0 {
            return Err("the viewing distance must be positive".into());
        }
        Ok(())
    }
}

/// The camera pose looking from `pos` at `target`, rolled by `roll` (rad) about its optical
/// axis; OpenCV axes (x right, y down, z forward), with the image's "up" towards base +z.
pub fn look_at(pos: Point3<f64>, target: Point3<f64>, roll: f64) -> Rigid {
    let z = (target - pos).normalize();
    let x = z.cross(&Vector3::z()).normalize();
    let y = z.cross(&x);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]))
        * Rotation3::from_axis_angle(&Vector3::z_axis(), roll);
    rigid(r, pos.coords)
}

fn viewpoint(target: Point3<f64>, distance: f64, azimuth: f64, elevation: f64) -> Point3<f64> {
    let dir = Vector3::new(
        -elevation.cos() * azimuth.cos(),
        -elevation.cos() * azimuth.sin(),
        elevation.sin(),
    );
    target + dir * distance
}

/// The true and the reported (noisy) hand poses `base_from_hand` of a sequence.
pub fn hand_poses(options: &RenderOptions) -> (Vec<Rigid>, Vec<Rigid>) {
    let t = &options.trajectory;
    let n = options.images;
    let mut rng = ChaCha8Rng::seed_from_u64(mix(options.seed, 0x7EA));
    let target = Point3::from(t.target);
    let mid = |r: [f64; 2]| 0.5 * (r[0] + r[1]);
    let lerp = |r: [f64; 2], s: f64| r[0] + (r[1] - r[0]) * s;
    let frac = |i: usize| {
        if n > 1 {
            i as f64 / (n - 1) as f64
        } else {
            0.5
        }
    };
    let reference = look_at(
        viewpoint(
            target,
            mid(t.distance_mm),
            t.azimuth_deg[0].to_radians(),
            mid(t.elevation_deg).to_radians(),
        ),
        target,
        0.0,
    );
    let mut cams = Vec::with_capacity(n);
    for i in 0..n {
        let base_from_cam = match t.motion {
            MotionKind::General | MotionKind::Orbit => {
                let step = (t.azimuth_deg[1] - t.azimuth_deg[0]) / n.max(1) as f64;
                let az = lerp(t.azimuth_deg, frac(i)) + rng.gen_range(-0.3..=0.3) * step;
                // A zig-zag in elevation, as a robot sweeping rows would move.
                let zig = if i % 2 == 0 {
                    rng.gen_range(0.0..0.45)
                } else {
                    rng.gen_range(0.55..1.0)
                };
                let el = lerp(t.elevation_deg, zig);
                let roll = rng.gen_range(-1.0..=1.0) * t.roll_deg;
                if t.motion == MotionKind::Orbit {
                    look_at(
                        viewpoint(target, mid(t.distance_mm), az.to_radians(), el.to_radians()),
                        target,
                        roll.to_radians(),
                    )
                } else {
                    let d = rng.gen_range(t.distance_mm[0]..=t.distance_mm[1]);
                    let j = t.target_jitter_mm;
                    let aim = target
                        + Vector3::new(
                            rng.gen_range(-j..=j),
                            rng.gen_range(-j..=j),
                            rng.gen_range(-j..=j) * 0.5,
                        );
                    look_at(
                        viewpoint(aim, d, az.to_radians(), el.to_radians()),
                        aim,
                        roll.to_radians(),
                    )
                }
            }
            MotionKind::Translation => {
                let offset = Vector3::new(
                    rng.gen_range(-120.0..=120.0),
                    lerp([-220.0, 220.0], frac(i)),
                    rng.gen_range(-100.0..=100.0),
                );
                rigid(
                    reference.rotation.to_rotation_matrix(),
                    reference.translation.vector + offset,
                )
            }
            MotionKind::OneAxis => {
                let theta = (lerp(t.azimuth_deg, frac(i)) - t.azimuth_deg[0]).to_radians();
                let dz = rng.gen_range(-80.0..=80.0);
                let r = Rotation3::from_axis_angle(&Vector3::z_axis(), theta);
                // Screw about the vertical line through the target: rotate about it, then rise.
                let screw = rigid(
                    r,
                    target.coords - r * target.coords + Vector3::new(0.0, 0.0, dz),
                );
                screw * reference
            }
        };
        cams.push(base_from_cam);
    }
    let cam_from_hand = options.hand_from_cam.inverse();
    let truth: Vec<Rigid> = cams.iter().map(|c| c * cam_from_hand).collect();
    let mut noise_rng = ChaCha8Rng::seed_from_u64(mix(options.seed, 0xB0B));
    let rot = Normal::new(0.0, options.robot_noise_deg.to_radians().max(1e-300)).ok();
    let tra = Normal::new(0.0, options.robot_noise_mm.max(1e-300)).ok();
    let reported = truth
        .iter()
        .map(|p| match (&rot, &tra) {
            (Some(rot), Some(tra))
                if options.robot_noise_deg > 0.0 || options.robot_noise_mm > 0.0 =>
            {
                let mut draw = |d: &Normal<f64>, on: bool| {
                    let v = Vector3::new(
                        d.sample(&mut noise_rng),
                        d.sample(&mut noise_rng),
                        d.sample(&mut noise_rng),
                    );
                    if on {
                        v
                    } else {
                        Vector3::zeros()
                    }
                };
                let w = draw(rot, options.robot_noise_deg > 0.0);
                let dt = draw(tra, options.robot_noise_mm > 0.0);
                let dr = Rotation3::from_scaled_axis(w);
                p * rigid(dr, dt)
            }
            _ => *p,
        })
        .collect();
    (truth, reported)
}

//! Scene descriptions (TOML) and the surfaces they make, in the robot-base frame, mm.
//!
//! ```toml
//! [[plane]]              # a textured rectangle: corner origin, two edge directions, size
//! name = "table"
//! origin = [300, -450, 0]
//! u_axis = [1, 0, 0]
//! v_axis = [0, 1, 0]
//! size = [850, 900]
//! texture = { kind = "procedural", seed = 1 }
//!
//! [[box]]                # a box standing on z = base_z: five textured faces
//! center = [650, -120]
//! size = [160, 110, 90]
//! yaw_deg = 25
//!
//! [[disc]]               # a flat disc (the renderer's geometry test uses these)
//! center = [700, 0, 0.5]
//! normal = [0, 0, 1]
//! radius = 2
//! value = 1.0
//!
//! [chessboard]           # optional: for the classical baseline
//! origin = [520, 150, 1]
//! u_axis = [1, 0, 0]
//! v_axis = [0, 1, 0]
//! rows = 6
//! cols = 8
//! square_mm = 28.5
//! ```

use nalgebra::{Point3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use super::texture::{mix, Texture, TextureSpec};

/// Distance below which two hits count as the same depth, mm.
const HIT_EPSILON_MM: f64 = 1e-6;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlaneSpec {
    #[serde(default)]
    pub name: String,
    pub origin: [f64; 3],
    pub u_axis: [f64; 3],
    pub v_axis: [f64; 3],
    pub size: [f64; 2],
    pub texture: TextureSpec,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxSpec {
    #[serde(default)]
    pub name: String,
    /// Centre of the footprint (x, y).
    pub center: [f64; 2],
    /// Extent along its own x, y and height.
    pub size: [f64; 3],
    #[serde(default)]
    pub yaw_deg: f64,
    #[serde(default)]
    pub base_z: f64,
    #[serde(default)]
    pub seed: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiscSpec {
    pub center: [f64; 3],
    pub normal: [f64; 3],
    pub radius: f64,
    pub value: f64,
}

/// Jitter of the looked-at point when the cameras aim at the board, mm.
pub const LAB_BOARD_JITTER_MM: f64 = 30.0;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChessboardSpec {
    /// Corner of the board (outside the one-square white margin).
    pub origin: [f64; 3],
    pub u_axis: [f64; 3],
    pub v_axis: [f64; 3],
    /// Inner corners along v and along u.
    pub rows: u32,
    pub cols: u32,
    pub square_mm: f64,
}

impl ChessboardSpec {
    /// The board `armcal-render --chessboard` lays on the lab scene's table: 8x6 inner corners
    /// of 28.5 mm (tabb1's board), in the free space between the boxes.
    pub fn lab_table() -> ChessboardSpec {
        ChessboardSpec {
            origin: [510.0, -30.0, 1.0],
            u_axis: [1.0, 0.0, 0.0],
            v_axis: [0.0, 1.0, 0.0],
            rows: 6,
            cols: 8,
            square_mm: 28.5,
        }
    }

    /// The board's size along u and v, mm: its squares (one more than the inner corners each
    /// way) and a white margin of one square around them.
    pub fn extent_mm(&self) -> [f64; 2] {
        [
            (self.cols + 3) as f64 * self.square_mm,
            (self.rows + 3) as f64 * self.square_mm,
        ]
    }

    /// The board's centre, where the cameras look when it is to be seen whole (with a small
    /// jitter, [`LAB_BOARD_JITTER_MM`]).
    pub fn centre(&self) -> [f64; 3] {
        let (o, u, v) = (
            Vector3::from(self.origin),
            unit(self.u_axis),
            unit(self.v_axis),
        );
        let [w, h] = self.extent_mm();
        let c = o + u * (0.5 * w) + v * (0.5 * h);
        [c.x, c.y, c.z]
    }

    /// The inner corners in the base frame, row-major (rows along v, cols along u), the order
    /// of OpenCV's findChessboardCorners for an unrotated board.
    pub fn corners(&self) -> Vec<[f64; 3]> {
        let (o, u, v) = (
            Vector3::from(self.origin),
            unit(self.u_axis),
            unit(self.v_axis),
        );
        let mut out = Vec::new();
        for j in 0..self.rows {
            for i in 0..self.cols {
                let p = o
                    + u * ((i + 2) as f64 * self.square_mm)
                    + v * ((j + 2) as f64 * self.square_mm);
                out.push([p.x, p.y, p.z]);
            }
        }
        out
    }
}

/// A scene file.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    #[serde(default, rename = "plane")]
    pub planes: Vec<PlaneSpec>,
    #[serde(default, rename = "box")]
    pub boxes: Vec<BoxSpec>,
    #[serde(default, rename = "disc")]
    pub discs: Vec<DiscSpec>,
    #[serde(default)]
    pub chessboard: Option<ChessboardSpec>,
    /// Grey value where a ray hits nothing.
    #[serde(default = "half")]
    pub background: f64,
}

fn half() -> f64 {
    0.5
}

/// The bundled default scene: a lab corner with a table, two walls and boxes on the table.
pub const DEFAULT_SCENE: &str = include_str!("../../tools/scenes/lab.toml");

fn unit(v: [f64; 3]) -> Vector3<f64> {
    Vector3::from(v).normalize()
}

#[derive(Debug, Clone, Copy)]
enum Extent {
    /// Local coordinates in [0, w] x [0, h].
    Rect([f64; 2]),
    /// Local coordinates within radius r of the origin.
    Disc(f64),
}

/// A flat textured surface.
#[derive(Debug, Clone)]
pub struct Surface {
    origin: Vector3<f64>,
    u: Vector3<f64>,
    v: Vector3<f64>,
    normal: Vector3<f64>,
    extent: Extent,
    texture: Texture,
}

/// The surfaces of a scene, ready to intersect.
#[derive(Debug, Clone)]
pub struct Scene {
    surfaces: Vec<Surface>,
    background: f64,
}

impl SceneSpec {
    pub fn from_toml(text: &str) -> Result<SceneSpec, String> {
        toml::from_str(text).map_err(|e| e.to_string())
    }

    /// Builds the surfaces; `seed` is mixed into every texture seed.
    pub fn build(&self, seed: u64) -> Scene {
        let mut surfaces = Vec::new();
        let mut rect = |origin: Vector3<f64>,
                        u: Vector3<f64>,
                        v: Vector3<f64>,
                        size: [f64; 2],
                        spec: &TextureSpec,
                        s: u64| {
            let u = u.normalize();
            // Make v exactly orthogonal to u, so (u, v) are metric coordinates on the plane.
            let v = (v - u * u.dot(&v)).normalize();
            surfaces.push(Surface {
                origin,
                u,
                v,
                normal: u.cross(&v),
                extent: Extent::Rect(size),
                texture: Texture::build(spec, [0.0, 0.0], size, s),
            });
        };
        for (k, p) in self.planes.iter().enumerate() {
            rect(
                Vector3::from(p.origin),
                unit(p.u_axis),
                unit(p.v_axis),
                p.size,
                &p.texture,
                mix(seed, k as u64),
            );
        }
        for (k, b) in self.boxes.iter().enumerate() {
            let r = Rotation3::from_axis_angle(&Vector3::z_axis(), b.yaw_deg.to_radians());
            let (ex, ey, ez) = (r * Vector3::x(), r * Vector3::y(), Vector3::z());
            let c = Vector3::new(b.center[0], b.center[1], b.base_z);
            let (hx, hy, h) = (b.size[0] * 0.5, b.size[1] * 0.5, b.size[2]);
            let tex = |face: u64| {
                (
                    TextureSpec::Procedural {
                        seed: b.seed,
                        density: 1.0,
                    },
                    mix(mix(seed, 1000 + k as u64), face),
                )
            };
            let faces = [
                (c - ex * hx - ey * hy + ez * h, ex, ey, [2.0 * hx, 2.0 * hy]), // top
                (c - ex * hx - ey * hy, ex, ez, [2.0 * hx, h]),                 // -y side
                (c - ex * hx + ey * hy, ex, ez, [2.0 * hx, h]),                 // +y side
                (c - ex * hx - ey * hy, ey, ez, [2.0 * hy, h]),                 // -x side
                (c + ex * hx - ey * hy, ey, ez, [2.0 * hy, h]),                 // +x side
            ];
            for (f, (o, u, v, size)) in faces.into_iter().enumerate() {
                let (spec, s) = tex(f as u64);
                rect(o, u, v, size, &spec, s);
            }
        }
        if let Some(cb) = &self.chessboard {
            let size = cb.extent_mm();
            let spec = TextureSpec::Chessboard {
                rows: cb.rows,
                cols: cb.cols,
                square_mm: cb.square_mm,
            };
            rect(
                Vector3::from(cb.origin),
                unit(cb.u_axis),
                unit(cb.v_axis),
                size,
                &spec,
                0,
            );
        }
        for d in &self.discs {
            let n = unit(d.normal);
            let helper = if n.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            };
            let u = n.cross(&helper).normalize();
            let v = n.cross(&u);
            surfaces.push(Surface {
                origin: Vector3::from(d.center),
                u,
                v,
                normal: n,
                extent: Extent::Disc(d.radius),
                texture: Texture::Constant(d.value),
            });
        }
        Scene {
            surfaces,
            background: self.background,
        }
    }
}

impl Scene {
    /// Grey value seen along the ray from `origin` in direction `dir` (base frame).
    pub fn trace(&self, origin: &Point3<f64>, dir: &Vector3<f64>) -> f64 {
        let mut best = f64::INFINITY;
        let mut value = self.background;
        for s in &self.surfaces {
            let denom = s.normal.dot(dir);
            if denom.abs() < 1e-12 {
                continue;
            }
            let t = s.normal.dot(&(s.origin - origin.coords)) / denom;
            // Later surfaces win ties, so discs and the board lie on top of what they touch.
            if t <= HIT_EPSILON_MM || t > best + HIT_EPSILON_MM {
                continue;
            }
            let p = origin.coords + dir * t - s.origin;
            let (a, b) = (p.dot(&s.u), p.dot(&s.v));
            let inside = match s.extent {
                Extent::Rect([w, h]) => (0.0..=w).contains(&a) && (0.0..=h).contains(&b),
                Extent::Disc(r) => a * a + b * b <= r * r,
            };
            if inside {
                best = t;
                value = s.texture.sample(a, b);
            }
        }
        value
    }
}

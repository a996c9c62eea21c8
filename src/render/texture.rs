//! Procedural textures for the rendered scenes, evaluated in a surface's own coordinates (mm).
//!
//! SIFT needs blobs and corners at several scales and a texture that never repeats, so the
//! procedural texture layers (i) multi-octave value noise of low contrast (wavelengths 4 to
//! 64 mm) and (ii) thousands of random shapes painted over it: discs, rotated rectangles,
//! strokes and rows of small bars like printed text, with sizes log-uniform from 1.5 to 45 mm.
//! Shapes are binned in a uniform grid so a lookup visits only the few that can cover a point.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use crate::util::hash::mix;

/// Edge of the lookup grid's cells, mm.
const GRID_CELL_MM: f64 = 24.0;
/// Wavelengths of the value-noise octaves, mm, and their amplitudes.
const NOISE_OCTAVES: [(f64, f64); 5] = [
    (64.0, 0.16),
    (32.0, 0.10),
    (16.0, 0.07),
    (8.0, 0.05),
    (4.0, 0.04),
];
/// Smallest and largest shape size, mm (log-uniform in between).
const SHAPE_SIZE_MM: (f64, f64) = (1.5, 45.0);

/// What a surface looks like.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TextureSpec {
    /// Noise and random shapes; `density` scales the number of shapes (1 = the default).
    Procedural {
        #[serde(default)]
        seed: u64,
        #[serde(default = "one")]
        density: f64,
    },
    /// A uniform grey, 0 (black) to 1 (white).
    Constant { value: f64 },
    /// A chessboard of `rows` x `cols` inner corners with a one-square white margin.
    Chessboard {
        rows: u32,
        cols: u32,
        square_mm: f64,
    },
}

fn one() -> f64 {
    1.0
}

#[derive(Debug, Clone, Copy)]
enum Shape {
    Disc {
        c: [f64; 2],
        r2: f64,
    },
    Rect {
        c: [f64; 2],
        cos: f64,
        sin: f64,
        half: [f64; 2],
    },
    Stroke {
        a: [f64; 2],
        d: [f64; 2],
        len2: f64,
        half_width2: f64,
    },
}

impl Shape {
    fn covers(&self, u: f64, v: f64) -> bool {
        match *self {
            Shape::Disc { c, r2 } => (u - c[0]).powi(2) + (v - c[1]).powi(2) <= r2,
            Shape::Rect { c, cos, sin, half } => {
                let (du, dv) = (u - c[0], v - c[1]);
                let (x, y) = (cos * du + sin * dv, -sin * du + cos * dv);
                x.abs() <= half[0] && y.abs() <= half[1]
            }
            Shape::Stroke {
                a,
                d,
                len2,
                half_width2,
            } => {
                let (pu, pv) = (u - a[0], v - a[1]);
                let t = ((pu * d[0] + pv * d[1]) / len2).clamp(0.0, 1.0);
                let (eu, ev) = (pu - t * d[0], pv - t * d[1]);
                eu * eu + ev * ev <= half_width2
            }
        }
    }

    fn bbox(&self) -> [f64; 4] {
        match *self {
            Shape::Disc { c, r2 } => {
                let r = r2.sqrt();
                [c[0] - r, c[1] - r, c[0] + r, c[1] + r]
            }
            Shape::Rect { c, half, .. } => {
                let r = (half[0] * half[0] + half[1] * half[1]).sqrt();
                [c[0] - r, c[1] - r, c[0] + r, c[1] + r]
            }
            Shape::Stroke {
                a, d, half_width2, ..
            } => {
                let w = half_width2.sqrt();
                let b = [a[0] + d[0], a[1] + d[1]];
                [
                    a[0].min(b[0]) - w,
                    a[1].min(b[1]) - w,
                    a[0].max(b[0]) + w,
                    a[1].max(b[1]) + w,
                ]
            }
        }
    }
}

/// A texture ready to sample.
#[derive(Debug, Clone)]
pub enum Texture {
    Procedural(Box<Procedural>),
    Constant(f64),
    Chessboard {
        square_mm: f64,
        rows: u32,
        cols: u32,
    },
}

#[derive(Debug, Clone)]
pub struct Procedural {
    seed: u64,
    shapes: Vec<(Shape, f32)>,
    cells: Vec<Vec<u32>>,
    grid: [usize; 2],
    origin: [f64; 2],
}

impl Texture {
    /// Builds the texture of a surface of `size` (mm; the local coordinates span
    /// [min, min + size]) from its spec, mixing in the render seed.
    pub fn build(spec: &TextureSpec, min: [f64; 2], size: [f64; 2], seed: u64) -> Texture {
        match *spec {
            TextureSpec::Constant { value } => Texture::Constant(value),
            TextureSpec::Chessboard {
                rows,
                cols,
                square_mm,
            } => Texture::Chessboard {
                square_mm,
                rows,
                cols,
            },
            TextureSpec::Procedural { seed: s, density } => {
                Texture::Procedural(Box::new(Procedural::new(min, size, mix(seed, s), density)))
            }
        }
    }

    /// Grey value in [0, 1] at local coordinates (u, v), mm.
    pub fn sample(&self, u: f64, v: f64) -> f64 {
        match self {
            Texture::Constant(c) => *c,
            Texture::Procedural(p) => p.sample(u, v),
            Texture::Chessboard {
                square_mm,
                rows,
                cols,
            } => {
                // Local coordinates from the board's corner; squares start one square in.
                let (i, j) = (
                    (u / square_mm).floor() as i64 - 1,
                    (v / square_mm).floor() as i64 - 1,
                );
                let inside = i >= 0 && j >= 0 && i <= *cols as i64 && j <= *rows as i64;
                if inside && (i + j) % 2 == 0 {
                    0.04
                } else {
                    0.96
                }
            }
        }
    }
}

fn lattice(seed: u64, x: i64, y: i64) -> f64 {
    let h = mix(mix(seed, x as u64), y as u64);
    (h >> 11) as f64 / (1u64 << 53) as f64
}

fn value_noise(seed: u64, u: f64, v: f64) -> f64 {
    let (fu, fv) = (u.floor(), v.floor());
    let (x, y) = (fu as i64, fv as i64);
    let (tu, tv) = (u - fu, v - fv);
    let (su, sv) = (tu * tu * (3.0 - 2.0 * tu), tv * tv * (3.0 - 2.0 * tv));
    let a = lattice(seed, x, y);
    let b = lattice(seed, x + 1, y);
    let c = lattice(seed, x, y + 1);
    let d = lattice(seed, x + 1, y + 1);
    let top = a + (b - a) * su;
    let bottom = c + (d - c) * su;
    top + (bottom - top) * sv - 0.5
}

impl Procedural {
    fn new(min: [f64; 2], size: [f64; 2], seed: u64, density: f64) -> Procedural {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let area = size[0] * size[1];
        // About 0.9 shapes of mean area per unit of area: dense, overlapping marks.
        let (lo, hi) = (SHAPE_SIZE_MM.0.ln(), SHAPE_SIZE_MM.1.ln());
        let mean_area = ((2.0 * hi).exp() - (2.0 * lo).exp()) / (2.0 * (hi - lo)) * 0.5;
        let count = ((area / mean_area) * 0.9 * density).round() as usize;
        let mut shapes = Vec::with_capacity(count);
        for _ in 0..count {
            let s = rng.gen_range(lo..hi).exp();
            let c = [
                min[0] + rng.gen::<f64>() * size[0],
                min[1] + rng.gen::<f64>() * size[1],
            ];
            // Mostly dark or light marks: strong gradients make stable features.
            let grey = if rng.gen_bool(0.5) {
                rng.gen_range(0.02..0.35)
            } else {
                rng.gen_range(0.65..0.98)
            } as f32;
            match rng.gen_range(0..10) {
                0..=2 => shapes.push((
                    Shape::Disc {
                        c,
                        r2: (s * 0.5).powi(2),
                    },
                    grey,
                )),
                3..=5 => {
                    let a: f64 = rng.gen_range(0.0..std::f64::consts::PI);
                    let aspect = rng.gen_range(0.25..1.0);
                    shapes.push((
                        Shape::Rect {
                            c,
                            cos: a.cos(),
                            sin: a.sin(),
                            half: [s * 0.5, s * 0.5 * aspect],
                        },
                        grey,
                    ))
                }
                6..=7 => {
                    let a: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
                    let d = [a.cos() * s * 1.5, a.sin() * s * 1.5];
                    let w = (s * rng.gen_range(0.05..0.15)).max(0.5);
                    shapes.push((
                        Shape::Stroke {
                            a: c,
                            d,
                            len2: (s * 1.5).powi(2),
                            half_width2: w * w,
                        },
                        grey,
                    ))
                }
                _ => {
                    // A "word": a row of letter-like bars, dark on whatever lies below.
                    let h = s.min(12.0) * 0.5;
                    let letters = rng.gen_range(3..8);
                    let mut x = c[0];
                    let dark = rng.gen_range(0.02..0.2) as f32;
                    for _ in 0..letters {
                        let bars = rng.gen_range(1..4);
                        for b in 0..bars {
                            let bw = h * 0.18;
                            let bh = h * rng.gen_range(0.5..1.0);
                            let horizontal = b == 1 && rng.gen_bool(0.5);
                            let half = if horizontal {
                                [h * 0.35, bw * 0.5]
                            } else {
                                [bw * 0.5, bh * 0.5]
                            };
                            shapes.push((
                                Shape::Rect {
                                    c: [x + b as f64 * h * 0.3, c[1]],
                                    cos: 1.0,
                                    sin: 0.0,
                                    half,
                                },
                                dark,
                            ));
                        }
                        x += h * (0.4 + 0.3 * bars as f64);
                    }
                }
            }
        }
        let grid = [
            ((size[0] / GRID_CELL_MM).ceil() as usize).max(1),
            ((size[1] / GRID_CELL_MM).ceil() as usize).max(1),
        ];
        let mut cells = vec![Vec::new(); grid[0] * grid[1]];
        for (k, (shape, _)) in shapes.iter().enumerate() {
            let b = shape.bbox();
            let cell = |x: f64, o: f64, n: usize| {
                (((x - o) / GRID_CELL_MM).floor().max(0.0) as usize).min(n - 1)
            };
            for gy in cell(b[1], min[1], grid[1])..=cell(b[3], min[1], grid[1]) {
                for gx in cell(b[0], min[0], grid[0])..=cell(b[2], min[0], grid[0]) {
                    cells[gy * grid[0] + gx].push(k as u32);
                }
            }
        }
        Procedural {
            seed,
            shapes,
            cells,
            grid,
            origin: min,
        }
    }

    fn sample(&self, u: f64, v: f64) -> f64 {
        let gx = ((u - self.origin[0]) / GRID_CELL_MM).floor();
        let gy = ((v - self.origin[1]) / GRID_CELL_MM).floor();
        if gx >= 0.0 && gy >= 0.0 && (gx as usize) < self.grid[0] && (gy as usize) < self.grid[1] {
            // Painter's order: the last shape that covers the point is on top.
            let cell = &self.cells[gy as usize * self.grid[0] + gx as usize];
            for &k in cell.iter().rev() {
                let (shape, grey) = &self.shapes[k as usize];
                if shape.covers(u, v) {
                    return *grey as f64;
                }
            }
        }
        let mut value = 0.5;
        for (octave, &(wavelength, amplitude)) in NOISE_OCTAVES.iter().enumerate() {
            value += amplitude
                * 2.0
                * value_noise(
                    mix(self.seed, octave as u64),
                    u / wavelength,
                    v / wavelength,
                );
        }
        value.clamp(0.0, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn procedural_is_deterministic_and_varied() {
        let spec = TextureSpec::Procedural {
            seed: 3,
            density: 1.0,
        };
        let a = Texture::build(&spec, [0.0, 0.0], [300.0, 200.0], 7);
        let b = Texture::build(&spec, [0.0, 0.0], [300.0, 200.0], 7);
        let c = Texture::build(&spec, [0.0, 0.0], [300.0, 200.0], 8);
        let pts: Vec<(f64, f64)> = (0..500)
            .map(|k| ((k * 37 % 300) as f64 + 0.3, (k * 53 % 200) as f64 + 0.7))
            .collect();
        let va: Vec<f64> = pts.iter().map(|p| a.sample(p.0, p.1)).collect();
        let vb: Vec<f64> = pts.iter().map(|p| b.sample(p.0, p.1)).collect();
        let vc: Vec<f64> = pts.iter().map(|p| c.sample(p.0, p.1)).collect();
        assert_eq!(va, vb);
        assert_ne!(va, vc);
        let mean = va.iter().sum::<f64>() / va.len() as f64;
        let var = va.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / va.len() as f64;
        assert!(var.sqrt() > 0.2, "texture contrast too low: {}", var.sqrt());
    }

    #[test]
    fn chessboard_squares_alternate() {
        let t = Texture::build(
            &TextureSpec::Chessboard {
                rows: 6,
                cols: 8,
                square_mm: 10.0,
            },
            [0.0, 0.0],
            [100.0, 80.0],
            0,
        );
        assert!(t.sample(5.0, 5.0) > 0.9); // margin
        assert!(t.sample(15.0, 15.0) < 0.1); // first square
        assert!(t.sample(25.0, 15.0) > 0.9);
        assert!(t.sample(25.0, 25.0) < 0.1);
    }
}

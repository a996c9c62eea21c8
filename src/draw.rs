//! Drawing primitives for the debugging overlays (`--draw`): points, circles and lines on RGB
//! images, clipped to the image.

use image::{Rgb, RgbImage};

pub const GREEN: Rgb<u8> = Rgb([40, 220, 60]);
pub const RED: Rgb<u8> = Rgb([235, 50, 40]);
pub const YELLOW: Rgb<u8> = Rgb([250, 220, 30]);
pub const CYAN: Rgb<u8> = Rgb([40, 210, 230]);

/// A grey image as RGB, to draw on in colour.
pub fn to_rgb(gray: &[u8], width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        let v = gray[(y * width + x) as usize];
        Rgb([v, v, v])
    })
}

pub fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// A line by Bresenham's algorithm.
pub fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), c: Rgb<u8>) {
    let (mut x0, mut y0) = (a.0.round() as i64, a.1.round() as i64);
    let (x1, y1) = (b.0.round() as i64, b.1.round() as i64);
    let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
    let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
    let mut err = dx + dy;
    loop {
        put(img, x0, y0, c);
        if x0 == x1 && y0 == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x0 += sx;
        }
        if e2 <= dx {
            err += dx;
            y0 += sy;
        }
    }
}

/// A circle outline.
pub fn circle(img: &mut RgbImage, centre: (f64, f64), radius: f64, c: Rgb<u8>) {
    let steps = ((radius * 8.0).ceil() as usize).max(8);
    for k in 0..steps {
        let t = k as f64 / steps as f64 * std::f64::consts::TAU;
        put(
            img,
            (centre.0 + radius * t.cos()).round() as i64,
            (centre.1 + radius * t.sin()).round() as i64,
            c,
        );
    }
}

/// A small cross.
pub fn cross(img: &mut RgbImage, p: (f64, f64), half: i64, c: Rgb<u8>) {
    let (x, y) = (p.0.round() as i64, p.1.round() as i64);
    for d in -half..=half {
        put(img, x + d, y, c);
        put(img, x, y + d, c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_reaches_both_ends_and_clips() {
        let mut img = RgbImage::new(10, 10);
        line(&mut img, (1.0, 1.0), (8.0, 5.0), RED);
        assert_eq!(*img.get_pixel(1, 1), RED);
        assert_eq!(*img.get_pixel(8, 5), RED);
        line(&mut img, (-5.0, -5.0), (20.0, 20.0), GREEN);
        assert_eq!(*img.get_pixel(9, 9), GREEN);
    }
}

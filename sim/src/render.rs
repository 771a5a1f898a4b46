//! Push-T images: the 96 x 96 observation and larger frames for episode strips.
//!
//! gym-pusht draws a 512 x 512 pygame canvas (white; the goal T in
//! LightGreen; then Chipmunk's debug draw: the walls as 4-px LightGray lines,
//! the agent as a RoyalBlue disc of radius 15 with a lighter disc of radius 11,
//! the block's two polygons filled with (143,163,184) and outlined 2 px in
//! LightSlateGray) and shrinks it with OpenCV's `INTER_LINEAR` resize.
//!
//! This renderer draws the same scene with the same colours and integer-rounded
//! vertices, rasterising by pixel centres (pygame's own polygon and circle
//! rules differ at edge pixels), leaves out the contact markers (a few red
//! pixels while the agent touches the block), and reproduces OpenCV's
//! fixed-point bilinear resize. `tests/render.rs` measures the per-pixel
//! difference against gym-pusht's own observations.

use crate::coverage::Point;
use crate::pusht::{AGENT_RADIUS, PushT, WALLS};

pub const WHITE: [u8; 3] = [255, 255, 255];
pub const LIGHT_GREEN: [u8; 3] = [144, 238, 144];
pub const LIGHT_GRAY: [u8; 3] = [211, 211, 211];
pub const ROYAL_BLUE: [u8; 3] = [65, 105, 225];
/// `light_color(RoyalBlue)`: 1.2x, capped at 255, truncated.
pub const ROYAL_BLUE_LIGHT: [u8; 3] = [78, 126, 255];
pub const SLATE_GRAY: [u8; 3] = [119, 136, 153];
/// `light_color(LightSlateGray)`.
pub const SLATE_GRAY_LIGHT: [u8; 3] = [143, 163, 184];

/// An RGB image, row-major, 3 bytes a pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Image {
    pub fn new(width: usize, height: usize, colour: [u8; 3]) -> Self {
        let mut data = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            data.extend_from_slice(&colour);
        }
        Self {
            width,
            height,
            data,
        }
    }

    pub fn get(&self, x: usize, y: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    pub fn put(&mut self, x: i64, y: i64, colour: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.data[i..i + 3].copy_from_slice(&colour);
        }
    }

    /// Fills a convex or concave simple polygon (pixel centres inside).
    pub fn fill_polygon(&mut self, poly: &[Point], colour: [u8; 3]) {
        if poly.len() < 3 {
            return;
        }
        let ymin = poly
            .iter()
            .map(|p| p[1])
            .fold(f64::INFINITY, f64::min)
            .floor()
            .max(0.0) as i64;
        let ymax = poly
            .iter()
            .map(|p| p[1])
            .fold(f64::NEG_INFINITY, f64::max)
            .ceil()
            .min(self.height as f64) as i64;
        let n = poly.len();
        let mut xs = Vec::new();
        for y in ymin..ymax.max(ymin) {
            let cy = y as f64;
            xs.clear();
            for i in 0..n {
                let a = poly[i];
                let b = poly[(i + 1) % n];
                if (a[1] <= cy && b[1] > cy) || (b[1] <= cy && a[1] > cy) {
                    xs.push(a[0] + (cy - a[1]) / (b[1] - a[1]) * (b[0] - a[0]));
                }
            }
            xs.sort_by(f64::total_cmp);
            for pair in xs.chunks(2) {
                if let [x0, x1] = pair {
                    let start = x0.ceil() as i64;
                    let end = x1.floor() as i64;
                    for x in start..=end {
                        self.put(x, y, colour);
                    }
                }
            }
        }
    }

    /// Fills a disc of radius `r` (pixel centres within `r` of the centre).
    pub fn fill_circle(&mut self, c: Point, r: f64, colour: [u8; 3]) {
        let (x0, x1) = (
            (c[0] - r - 1.0).floor() as i64,
            (c[0] + r + 1.0).ceil() as i64,
        );
        let (y0, y1) = (
            (c[1] - r - 1.0).floor() as i64,
            (c[1] + r + 1.0).ceil() as i64,
        );
        for y in y0..=y1 {
            for x in x0..=x1 {
                let dx = x as f64 - c[0];
                let dy = y as f64 - c[1];
                if dx * dx + dy * dy <= r * r {
                    self.put(x, y, colour);
                }
            }
        }
    }

    /// A segment `width` px wide with round caps.
    pub fn draw_segment(&mut self, a: Point, b: Point, width: f64, colour: [u8; 3]) {
        let r = width / 2.0;
        let (x0, x1) = (
            (a[0].min(b[0]) - r - 1.0).floor() as i64,
            (a[0].max(b[0]) + r + 1.0).ceil() as i64,
        );
        let (y0, y1) = (
            (a[1].min(b[1]) - r - 1.0).floor() as i64,
            (a[1].max(b[1]) + r + 1.0).ceil() as i64,
        );
        let d = [b[0] - a[0], b[1] - a[1]];
        let len2 = d[0] * d[0] + d[1] * d[1];
        for y in y0..=y1 {
            for x in x0..=x1 {
                let p = [x as f64, y as f64];
                let t = if len2 > 0.0 {
                    (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let q = [a[0] + t * d[0] - p[0], a[1] + t * d[1] - p[1]];
                if q[0] * q[0] + q[1] * q[1] <= r * r {
                    self.put(x, y, colour);
                }
            }
        }
    }

    /// OpenCV's `resize(..., INTER_LINEAR)` for 8-bit images: half-pixel
    /// centres, 11-bit fixed-point weights, and its rounding.
    pub fn resize_linear(&self, width: usize, height: usize) -> Image {
        const BITS: i64 = 11;
        const ONE: i64 = 1 << BITS;
        let taps = |dst: usize, src: usize| -> Vec<(usize, usize, i64, i64)> {
            let scale = src as f64 / dst as f64;
            (0..dst)
                .map(|d| {
                    let f = (d as f64 + 0.5) * scale - 0.5;
                    let mut s = f.floor() as i64;
                    let mut frac = f - s as f64;
                    if s < 0 {
                        s = 0;
                        frac = 0.0;
                    }
                    if s >= src as i64 - 1 {
                        s = src as i64 - 1;
                        frac = 0.0;
                    }
                    let w1 = (frac * ONE as f64).round() as i64;
                    let s1 = (s + 1).min(src as i64 - 1);
                    (s as usize, s1 as usize, ONE - w1, w1)
                })
                .collect()
        };
        let xt = taps(width, self.width);
        let yt = taps(height, self.height);
        let row = |y: usize| -> Vec<i64> {
            let mut out = Vec::with_capacity(width * 3);
            for &(s0, s1, w0, w1) in &xt {
                for c in 0..3 {
                    let a = i64::from(self.data[(y * self.width + s0) * 3 + c]);
                    let b = i64::from(self.data[(y * self.width + s1) * 3 + c]);
                    out.push(a * w0 + b * w1);
                }
            }
            out
        };
        let mut data = Vec::with_capacity(width * height * 3);
        for &(s0, s1, b0, b1) in &yt {
            let (r0, r1) = (row(s0), row(s1));
            for (a, b) in r0.iter().zip(&r1) {
                let v = (((b0 * (a >> 4)) >> 16) + ((b1 * (b >> 4)) >> 16) + 2) >> 2;
                data.push(v.clamp(0, 255) as u8);
            }
        }
        Image {
            width,
            height,
            data,
        }
    }
}

/// Python's `round` (half to even), as pymunk's `to_pygame` uses.
fn py_round(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 {
        2.0 * (x / 2.0).round()
    } else {
        r
    }
}

fn to_pygame(p: Point) -> Point {
    [py_round(p[0]), py_round(p[1])]
}

/// gym-pusht's fat segment: a `2r`-wide line with round caps.
fn fat_segment(img: &mut Image, a: Point, b: Point, radius: f64, colour: [u8; 3]) {
    img.draw_segment(
        to_pygame(a),
        to_pygame(b),
        (radius * 2.0).round().max(1.0),
        colour,
    );
}

/// The 512 x 512 canvas gym-pusht draws before resizing.
pub fn canvas(env: &PushT) -> Image {
    let mut img = Image::new(512, 512, WHITE);
    for poly in env.goal_polygons() {
        let pts: Vec<Point> = poly.iter().map(|&p| to_pygame(p)).collect();
        img.fill_polygon(&pts, LIGHT_GREEN);
    }
    for [x0, y0, x1, y1] in WALLS {
        fat_segment(&mut img, [x0, y0], [x1, y1], 2.0, LIGHT_GRAY);
    }
    let agent = to_pygame(env.agent_position());
    img.fill_circle(agent, AGENT_RADIUS.round(), ROYAL_BLUE);
    img.fill_circle(agent, (AGENT_RADIUS - 4.0).round(), ROYAL_BLUE_LIGHT);
    for poly in env.block_polygons() {
        let pts: Vec<Point> = poly.iter().map(|&p| to_pygame(p)).collect();
        img.fill_polygon(&pts, SLATE_GRAY_LIGHT);
        for i in 0..poly.len() {
            fat_segment(
                &mut img,
                poly[i],
                poly[(i + 1) % poly.len()],
                2.0,
                SLATE_GRAY,
            );
        }
    }
    img
}

/// The 96 x 96 observation image (`obs_type="pixels"`).
pub fn observation(env: &PushT) -> Image {
    canvas(env).resize_linear(96, 96)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn python_rounding() {
        assert_eq!(py_round(2.5), 2.0);
        assert_eq!(py_round(3.5), 4.0);
        assert_eq!(py_round(-2.5), -2.0);
        assert_eq!(py_round(2.4), 2.0);
    }

    #[test]
    fn observation_shows_agent_block_and_goal() {
        let env = PushT::reset_to_state([100.0, 100.0, 300.0, 300.0, 0.5]).unwrap();
        let img = observation(&env);
        assert_eq!(
            (img.width, img.height, img.data.len()),
            (96, 96, 96 * 96 * 3)
        );
        // The agent's centre (100, 100) maps to pixel (18, 18) at 96 / 512.
        assert_eq!(img.get(18, 18), ROYAL_BLUE_LIGHT);
        assert!(img.data.chunks(3).any(|p| p == LIGHT_GREEN));
        assert!(img.data.chunks(3).any(|p| p == SLATE_GRAY_LIGHT));
    }

    #[test]
    fn resize_of_a_flat_image_is_flat() {
        let img = Image::new(512, 512, [10, 200, 33]).resize_linear(96, 96);
        assert!(img.data.chunks(3).all(|p| p == [10, 200, 33]));
    }
}

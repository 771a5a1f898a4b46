//! A small RGB canvas with 8x8 text, written out as PNG: the masks image,
//! the loss curve and the evaluation strips are drawn on it.

use font8x8::legacy::BASIC_LEGACY;

pub type Rgb = [u8; 3];
pub const TEXT: Rgb = [20, 20, 20];

pub struct Canvas {
    pub w: usize,
    pub h: usize,
    pub px: Vec<u8>,
}

impl Canvas {
    pub fn new(w: usize, h: usize) -> Self {
        Canvas {
            w,
            h,
            px: vec![255; w * h * 3],
        }
    }

    pub fn put(&mut self, x: usize, y: usize, c: Rgb) {
        if x < self.w && y < self.h {
            let i = (y * self.w + x) * 3;
            if let Some(p) = self.px.get_mut(i..i + 3) {
                p.copy_from_slice(&c);
            }
        }
    }

    pub fn rect(&mut self, x: usize, y: usize, w: usize, h: usize, c: Rgb) {
        for yy in y..y + h {
            for xx in x..x + w {
                self.put(xx, yy, c);
            }
        }
    }

    pub fn text(&mut self, x: usize, y: usize, s: &str) {
        self.text_in(x, y, s, TEXT);
    }

    fn text_in(&mut self, x: usize, y: usize, s: &str, c: Rgb) {
        for (k, ch) in s.chars().enumerate() {
            let glyph = BASIC_LEGACY.get(ch as usize).copied().unwrap_or([0; 8]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        self.put(x + k * 8 + col, y + row, c);
                    }
                }
            }
        }
    }

    /// A line from (x0, y0) to (x1, y1), `w` px thick (the loss curve).
    #[cfg(feature = "runtime")]
    pub fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), w: usize, c: Rgb) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
            let (x, y) = (x.round().max(0.0) as usize, y.round().max(0.0) as usize);
            self.rect(x.saturating_sub(w / 2), y.saturating_sub(w / 2), w, w, c);
        }
    }

    /// The canvas as PNG bytes.
    pub fn encode(&self) -> Result<Vec<u8>, String> {
        let mut out = Vec::new();
        let w = u32::try_from(self.w).map_err(|e| e.to_string())?;
        let h = u32::try_from(self.h).map_err(|e| e.to_string())?;
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(|e| e.to_string())?;
        writer
            .write_image_data(&self.px)
            .map_err(|e| e.to_string())?;
        writer.finish().map_err(|e| e.to_string())?;
        Ok(out)
    }
}

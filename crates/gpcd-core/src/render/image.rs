//! An RGB8 canvas: pixels, rectangles, lines, bitmap text, compositing, PNG encoding.

use crate::error::{Error, Result};
use crate::render::font::{GLYPH_H, GLYPH_W, glyph};
use std::path::Path;

/// An 8-bit RGB colour.
pub type Rgb = [u8; 3];

/// Largest width or height accepted (pixels).
pub const MAX_SIDE: u32 = 16_384;

/// An RGB8 image, row-major from the top-left pixel, 3 bytes per pixel.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    /// `width × height × 3` bytes.
    pub rgb: Vec<u8>,
}

impl Image {
    /// A `width × height` image filled with `background`; fails for a zero or over-large side.
    pub fn new(width: u32, height: u32, background: Rgb) -> Result<Self> {
        if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
            return Err(Error::invalid(
                "image size",
                format!("{width}x{height} (each side must be 1..={MAX_SIDE} pixels)"),
            ));
        }
        let n = width as usize * height as usize;
        let mut rgb = Vec::with_capacity(n * 3);
        for _ in 0..n {
            rgb.extend_from_slice(&background);
        }
        Ok(Image { width, height, rgb })
    }

    /// The colour at `(x, y)`, or `None` outside the image.
    pub fn get(&self, x: i64, y: i64) -> Option<Rgb> {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return None;
        }
        let o = (y as usize * self.width as usize + x as usize) * 3;
        Some([self.rgb[o], self.rgb[o + 1], self.rgb[o + 2]])
    }

    /// Sets `(x, y)`; coordinates outside the image are ignored (clipping).
    #[inline]
    pub fn put(&mut self, x: i64, y: i64, c: Rgb) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return;
        }
        let o = (y as usize * self.width as usize + x as usize) * 3;
        self.rgb[o..o + 3].copy_from_slice(&c);
    }

    /// Fills the rectangle with top-left `(x, y)` and size `w × h` (clipped).
    pub fn fill_rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: Rgb) {
        let (x0, y0) = (x.max(0), y.max(0));
        let (x1, y1) = (
            (x + w).min(self.width as i64),
            (y + h).min(self.height as i64),
        );
        for yy in y0..y1 {
            for xx in x0..x1 {
                self.put(xx, yy, c);
            }
        }
    }

    /// A one-pixel rectangle outline.
    pub fn stroke_rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: Rgb) {
        self.fill_rect(x, y, w, 1, c);
        self.fill_rect(x, y + h - 1, w, 1, c);
        self.fill_rect(x, y, 1, h, c);
        self.fill_rect(x + w - 1, y, 1, h, c);
    }

    /// A one-pixel line from `(x0, y0)` to `(x1, y1)` (Bresenham, clipped).
    pub fn draw_line(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        // Bounded by the line's length: no endless loop on any input.
        for _ in 0..=(dx - dy) {
            self.put(x, y, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Width in pixels of `text` drawn at `scale`.
    pub fn text_width(text: &str, scale: u32) -> u32 {
        let n = text.chars().count() as u32;
        if n == 0 {
            0
        } else {
            (n * (GLYPH_W + 1) - 1) * scale
        }
    }

    /// Height in pixels of one line of text at `scale`.
    pub fn text_height(scale: u32) -> u32 {
        GLYPH_H * scale
    }

    /// Draws `text` with its top-left corner at `(x, y)`, each font pixel a `scale × scale`
    /// block. Returns the drawn width.
    pub fn draw_text(&mut self, x: i64, y: i64, text: &str, scale: u32, c: Rgb) -> u32 {
        let s = scale.max(1) as i64;
        let mut cx = x;
        for ch in text.chars() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..GLYPH_W as i64 {
                    if bits & (1 << (GLYPH_W as i64 - 1 - col)) != 0 {
                        self.fill_rect(cx + col * s, y + row as i64 * s, s, s, c);
                    }
                }
            }
            cx += (GLYPH_W as i64 + 1) * s;
        }
        Self::text_width(text, scale.max(1))
    }

    /// Copies `src` with its top-left corner at `(x, y)` (clipped).
    pub fn blit(&mut self, src: &Image, x: i64, y: i64) {
        for sy in 0..src.height as i64 {
            for sx in 0..src.width as i64 {
                if let Some(c) = src.get(sx, sy) {
                    self.put(x + sx, y + sy, c);
                }
            }
        }
    }

    /// Images side by side (top-aligned) with `gap` pixels of `background` between them.
    pub fn hstack(images: &[Image], gap: u32, background: Rgb) -> Result<Image> {
        let w = images.iter().map(|i| i.width).sum::<u32>()
            + gap * images.len().saturating_sub(1) as u32;
        let h = images.iter().map(|i| i.height).max().unwrap_or(0);
        let mut out = Image::new(w.max(1), h.max(1), background)?;
        let mut x = 0i64;
        for i in images {
            out.blit(i, x, 0);
            x += (i.width + gap) as i64;
        }
        Ok(out)
    }

    /// Images one above the other (left-aligned) with `gap` pixels between them.
    pub fn vstack(images: &[Image], gap: u32, background: Rgb) -> Result<Image> {
        let h = images.iter().map(|i| i.height).sum::<u32>()
            + gap * images.len().saturating_sub(1) as u32;
        let w = images.iter().map(|i| i.width).max().unwrap_or(0);
        let mut out = Image::new(w.max(1), h.max(1), background)?;
        let mut y = 0i64;
        for i in images {
            out.blit(i, 0, y);
            y += (i.height + gap) as i64;
        }
        Ok(out)
    }

    /// PNG bytes (8-bit RGB, no metadata, so equal images give equal bytes).
    pub fn encode_png(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        self.write_png_to(&mut out)?;
        Ok(out)
    }

    fn write_png_to<W: std::io::Write>(&self, w: W) -> Result<()> {
        let png_err = |e: png::EncodingError| Error::Other(format!("png encoding: {e}"));
        let mut enc = png::Encoder::new(w, self.width, self.height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Balanced);
        let mut writer = enc.write_header().map_err(png_err)?;
        writer.write_image_data(&self.rgb).map_err(png_err)?;
        writer.finish().map_err(png_err)
    }

    /// Writes the image as PNG atomically (temp file + rename).
    pub fn write_png(&self, path: &Path) -> Result<()> {
        crate::io::atomic::write_atomic(path, |w| self.write_png_to(w))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drawing_is_clipped_and_text_has_the_stated_size() {
        let mut im = Image::new(40, 20, [255; 3]).unwrap();
        im.fill_rect(-5, -5, 10, 10, [0, 0, 0]);
        assert_eq!(im.get(4, 4), Some([0, 0, 0]));
        assert_eq!(im.get(5, 5), Some([255; 3]));
        assert_eq!(im.get(40, 0), None);
        im.draw_line(-10, 19, 100, 19, [1, 2, 3]);
        assert_eq!(im.get(39, 19), Some([1, 2, 3]));
        let mut t = Image::new(60, 20, [255; 3]).unwrap();
        let w = t.draw_text(0, 0, "1.5E-3", 1, [0; 3]);
        assert_eq!(w, Image::text_width("1.5E-3", 1));
        // Ink only inside the text box.
        for y in 0..20 {
            for x in 0..60 {
                let ink = t.get(x, y) != Some([255; 3]);
                assert!(!ink || (x < w as i64 && y < 7), "{x},{y}");
            }
        }
        assert!(Image::new(0, 5, [0; 3]).is_err());
        assert!(Image::new(5, MAX_SIDE + 1, [0; 3]).is_err());
    }

    #[test]
    fn png_round_trips_through_the_decoder() {
        let mut im = Image::new(7, 5, [10, 20, 30]).unwrap();
        im.put(3, 2, [200, 100, 50]);
        let bytes = im.encode_png().unwrap();
        let dec = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut reader = dec.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (7, 5));
        assert_eq!(&buf[..info.buffer_size()], &im.rgb[..]);
        let st = Image::hstack(&[im.clone(), im.clone()], 2, [0; 3]).unwrap();
        assert_eq!((st.width, st.height), (16, 5));
        assert_eq!(st.get(12, 2), Some([200, 100, 50]));
        assert_eq!(st.get(3, 2), Some([200, 100, 50]));
        assert_eq!(st.get(8, 2), Some([0, 0, 0]));
    }
}

//! `Canvas`: an RGB picture in memory with rectangles, text in the embedded font, and atomic PNG output.

use crate::error::{Error, Result};
use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

/// DejaVu Sans cut down to Latin-1 (see `fonts/LICENSE.DejaVu`), the one font of every picture.
static FONT_BYTES: &[u8] = include_bytes!("../fonts/DejaVuSans-subset.ttf");

/// The embedded font, parsed once.
pub fn font() -> Result<&'static FontRef<'static>> {
    static FONT: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    FONT.get_or_init(|| FontRef::try_from_slice(FONT_BYTES).ok())
        .as_ref()
        .ok_or_else(|| Error::draw("text", "the embedded font does not load"))
}

/// Horizontal anchor of a text: where `x` lies on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Align {
    Left,
    Center,
    Right,
}

/// An RGB8 picture, row-major, `width * height * 3` bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Canvas {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

pub const WHITE: [u8; 3] = [255, 255, 255];
pub const BLACK: [u8; 3] = [0, 0, 0];
/// Dark grey for text on white.
pub const INK: [u8; 3] = [30, 30, 30];

impl Canvas {
    /// A `width` x `height` picture filled with `background`.
    pub fn new(width: u32, height: u32, background: [u8; 3]) -> Self {
        let n = width as usize * height as usize;
        let mut data = Vec::with_capacity(n * 3);
        for _ in 0..n {
            data.extend_from_slice(&background);
        }
        Canvas { width, height, data }
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    /// The RGB bytes, row-major.
    pub fn raw(&self) -> &[u8] {
        &self.data
    }

    /// The colour at (x, y), or `None` outside the picture.
    pub fn pixel(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        (x < self.width && y < self.height).then(|| {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            [self.data[i], self.data[i + 1], self.data[i + 2]]
        })
    }

    /// Sets (x, y); a pixel outside the picture is ignored.
    pub fn put(&mut self, x: i64, y: i64, rgb: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u64) < self.width as u64 && (y as u64) < self.height as u64 {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            self.data[i..i + 3].copy_from_slice(&rgb);
        }
    }

    /// Fills the rectangle at (x, y) of `w` x `h` pixels, clipped to the picture.
    pub fn fill_rect(&mut self, x: i64, y: i64, w: u32, h: u32, rgb: [u8; 3]) {
        let (x0, y0) = (x.max(0), y.max(0));
        let x1 = (x + w as i64).min(self.width as i64);
        let y1 = (y + h as i64).min(self.height as i64);
        for yy in y0..y1 {
            for xx in x0..x1 {
                self.put(xx, yy, rgb);
            }
        }
    }

    /// A one-pixel outline of the rectangle at (x, y) of `w` x `h` pixels.
    pub fn stroke_rect(&mut self, x: i64, y: i64, w: u32, h: u32, rgb: [u8; 3]) {
        if w == 0 || h == 0 {
            return;
        }
        self.fill_rect(x, y, w, 1, rgb);
        self.fill_rect(x, y + h as i64 - 1, w, 1, rgb);
        self.fill_rect(x, y, 1, h, rgb);
        self.fill_rect(x + w as i64 - 1, y, 1, h, rgb);
    }

    /// Pixels of exactly colour `rgb`.
    pub fn count(&self, rgb: [u8; 3]) -> usize {
        self.data.chunks_exact(3).filter(|p| *p == rgb).count()
    }

    /// Pixels of exactly colour `rgb` inside the rectangle at (x, y) of `w` x `h`.
    pub fn count_in(&self, x: u32, y: u32, w: u32, h: u32, rgb: [u8; 3]) -> usize {
        let mut n = 0;
        for yy in y..(y + h).min(self.height) {
            for xx in x..(x + w).min(self.width) {
                n += usize::from(self.pixel(xx, yy) == Some(rgb));
            }
        }
        n
    }

    /// Draws `text` (`size`: pixels an em) with its top at `y` and `align` saying where `x` lies on
    /// it; `vertical` turns it to read upwards (then `x` is its left edge and `align` places `y`
    /// along it: `Left` is its bottom end). Anti-aliased onto what is there.
    pub fn text(
        &mut self,
        x: i32,
        y: i32,
        size: f64,
        rgb: [u8; 3],
        align: Align,
        vertical: bool,
        text: &str,
    ) -> Result<()> {
        let font = font()?;
        let scaled = font.as_scaled(PxScale::from(size as f32));
        let (w, _) = Canvas::text_size(size, text)?;
        let shift = match align {
            Align::Left => 0.0,
            Align::Center => w as f32 / 2.0,
            Align::Right => w as f32,
        };
        let mut caret = 0.0f32;
        let mut prev = None;
        for ch in text.chars() {
            let id = scaled.glyph_id(ch);
            if let Some(p) = prev {
                caret += scaled.kern(p, id);
            }
            prev = Some(id);
            let glyph = id.with_scale_and_position(scaled.scale(), point(caret - shift, scaled.ascent()));
            caret += scaled.h_advance(id);
            let Some(outline) = font.outline_glyph(glyph) else { continue };
            let b = outline.px_bounds();
            outline.draw(|gx, gy, coverage| {
                // (u, v): along the text and down from its top.
                let (u, v) = (b.min.x as i64 + gx as i64, b.min.y as i64 + gy as i64);
                let (px, py) = if vertical { (x as i64 + v, y as i64 - u) } else { (x as i64 + u, y as i64 + v) };
                self.blend(px, py, rgb, coverage);
            });
        }
        Ok(())
    }

    /// Mixes `rgb` into (x, y) by `alpha` in [0, 1].
    pub fn blend(&mut self, x: i64, y: i64, rgb: [u8; 3], alpha: f32) {
        if x >= 0 && y >= 0 && (x as u64) < self.width as u64 && (y as u64) < self.height as u64 {
            let a = alpha.clamp(0.0, 1.0);
            let i = (y as usize * self.width as usize + x as usize) * 3;
            for c in 0..3 {
                let old = self.data[i + c] as f32;
                self.data[i + c] = (old + (rgb[c] as f32 - old) * a).round() as u8;
            }
        }
    }

    /// Width (the advance of its glyphs) and height (ascent to descent) in pixels of `text` at `size`.
    pub fn text_size(size: f64, text: &str) -> Result<(u32, u32)> {
        let scaled = font()?.as_scaled(PxScale::from(size as f32));
        let mut w = 0.0f32;
        let mut prev = None;
        for ch in text.chars() {
            let id = scaled.glyph_id(ch);
            if let Some(p) = prev {
                w += scaled.kern(p, id);
            }
            prev = Some(id);
            w += scaled.h_advance(id);
        }
        Ok((w.ceil().max(0.0) as u32, (scaled.ascent() - scaled.descent()).ceil() as u32))
    }

    /// The whole picture as a plotters drawing area (for charts; their text is drawn with [`Canvas::text`]).
    pub fn area(&mut self) -> DrawingArea<BitMapBackend<'_>, Shift> {
        BitMapBackend::with_buffer(&mut self.data, (self.width, self.height)).into_drawing_area()
    }

    /// Copies `other` into this picture with its top-left corner at (x, y), clipped.
    pub fn blit(&mut self, other: &Canvas, x: i64, y: i64) {
        for yy in 0..other.height {
            for xx in 0..other.width {
                if let Some(c) = other.pixel(xx, yy) {
                    self.put(x + xx as i64, y + yy as i64, c);
                }
            }
        }
    }

    /// The picture encoded as PNG.
    pub fn to_png(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        self.encode(&mut out).map_err(|e| Error::draw("PNG", e))?;
        Ok(out)
    }

    fn encode<W: std::io::Write>(&self, w: W) -> std::io::Result<()> {
        use image::ImageEncoder;
        use image::codecs::png::{CompressionType, FilterType, PngEncoder};
        // Default compression: about a third smaller than the fast one for these flat-coloured
        // pictures, at a few milliseconds more a picture.
        PngEncoder::new_with_quality(w, CompressionType::Default, FilterType::Adaptive)
            .write_image(&self.data, self.width, self.height, image::ExtendedColorType::Rgb8)
            .map_err(std::io::Error::other)
    }

    /// Writes the picture as PNG atomically (a temporary sibling renamed over `path`); parent
    /// folders are created.
    pub fn save_png(&self, path: &Path) -> Result<()> {
        if self.width == 0 || self.height == 0 {
            return Err(Error::input(path, "the picture is empty"));
        }
        gidseg_io::write_atomic(path, |w| self.encode(w))?;
        Ok(())
    }

    /// Decodes a PNG (any colour type) into an RGB canvas.
    pub fn from_png(bytes: &[u8]) -> Result<Canvas> {
        let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
            .map_err(|e| Error::draw("PNG", e))?
            .to_rgb8();
        let (width, height) = img.dimensions();
        Ok(Canvas { width, height, data: img.into_raw() })
    }

    /// Reads a PNG file.
    pub fn read_png(path: &Path) -> Result<Canvas> {
        let bytes = std::fs::read(path).map_err(|e| gidseg_io::Error::io(path, e))?;
        Canvas::from_png(&bytes).map_err(|e| Error::input(path, e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rectangles_clip_and_png_round_trips() {
        let mut c = Canvas::new(20, 10, WHITE);
        c.fill_rect(-5, -5, 10, 10, [1, 2, 3]);
        c.fill_rect(15, 5, 100, 100, [4, 5, 6]);
        assert_eq!(c.count([1, 2, 3]), 25);
        assert_eq!(c.count([4, 5, 6]), 25);
        assert_eq!(c.pixel(19, 9), Some([4, 5, 6]));
        assert_eq!(c.pixel(20, 0), None);
        let back = Canvas::from_png(&c.to_png().unwrap()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn text_draws_ink_where_it_says() {
        let mut c = Canvas::new(200, 40, WHITE);
        c.text(10, 10, 20.0, BLACK, Align::Left, false, "Ground truth").unwrap();
        let (w, h) = Canvas::text_size(20.0, "Ground truth").unwrap();
        assert!(w > 80 && w < 190 && h > 8, "{w} x {h}");
        // Ink (anti-aliased, so any dark pixel) lies inside the text's box and nowhere else.
        let dark = |x: u32, y: u32| c.pixel(x, y).is_some_and(|p| p[0] < 128);
        let inside = (10..10 + w).flat_map(|x| (5..35).map(move |y| (x, y))).filter(|&(x, y)| dark(x, y)).count();
        let all = (0..200).flat_map(|x| (0..40).map(move |y| (x, y))).filter(|&(x, y)| dark(x, y)).count();
        assert!(inside > 50, "{inside}");
        assert_eq!(inside, all);
    }
}

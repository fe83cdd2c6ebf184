//! Legends: a column of colour swatches with their names, drawn where a picture says, with the
//! position of every swatch kept so that a caller (or a test) can find it again.

use crate::canvas::{Align, Canvas, INK};
use crate::error::Result;

/// One line of a legend.
#[derive(Debug, Clone, PartialEq)]
pub struct LegendEntry {
    pub label: String,
    pub rgb: [u8; 3],
    /// The swatch's rectangle in the picture: x, y, width, height.
    pub swatch: (u32, u32, u32, u32),
}

/// Pixels from one legend line to the next.
pub const LINE: u32 = 24;
const SWATCH: u32 = 16;
const TITLE: u32 = 28;
/// Text size of legend lines.
pub const TEXT: f64 = 16.0;

fn title_height(title: &str) -> u32 {
    if title.is_empty() { 0 } else { TITLE }
}

/// Height of a legend of `lines` lines under `title` (none where empty).
pub fn height(title: &str, lines: usize) -> u32 {
    title_height(title) + LINE * lines as u32
}

/// Draws `title` (none where empty) and one swatch and name a line of `items` with the top-left
/// corner at (x, y).
pub fn draw(canvas: &mut Canvas, x: u32, y: u32, title: &str, items: &[(String, [u8; 3])]) -> Result<Vec<LegendEntry>> {
    if !title.is_empty() {
        canvas.text(x as i32, y as i32, 18.0, INK, Align::Left, false, title)?;
    }
    let mut entries = Vec::with_capacity(items.len());
    for (i, (label, rgb)) in items.iter().enumerate() {
        let top = y + title_height(title) + LINE * i as u32;
        let swatch = (x, top + (LINE - SWATCH) / 2 - 2, SWATCH, SWATCH);
        canvas.fill_rect(swatch.0 as i64, swatch.1 as i64, SWATCH, SWATCH, *rgb);
        canvas.stroke_rect(swatch.0 as i64 - 1, swatch.1 as i64 - 1, SWATCH + 2, SWATCH + 2, INK);
        canvas.text((x + SWATCH + 8) as i32, top as i32, TEXT, INK, Align::Left, false, label)?;
        entries.push(LegendEntry { label: label.clone(), rgb: *rgb, swatch });
    }
    Ok(entries)
}

/// Width a legend of these labels needs (swatch, gap, the longest name), at least `min`.
pub fn width(title: &str, items: &[(String, [u8; 3])], min: u32) -> Result<u32> {
    let mut w = Canvas::text_size(18.0, title)?.0;
    for (label, _) in items {
        w = w.max(SWATCH + 8 + Canvas::text_size(TEXT, label)?.0);
    }
    Ok(w.max(min))
}

//! Confusion-matrix heatmaps from an evaluation report: rows (ground truth) normalised to 100 %,
//! class names on both axes, each cell's percentage written in it.

use crate::canvas::{Align, Canvas, INK, WHITE};
use crate::error::{Error, Result};
use gidseg_eval::EvalReport;
use std::path::Path;

/// Reads the JSON of `gidseg eval --json` (or the demo's `report.json`, which adds keys).
pub fn read_report(path: &Path) -> Result<EvalReport> {
    let text = std::fs::read_to_string(path).map_err(|e| gidseg_io::Error::io(path, e))?;
    let report: EvalReport = serde_json::from_str(&text)
        .map_err(|e| Error::input(path, format!("not an evaluation report (the JSON of gidseg eval --json): {e}")))?;
    check(&report).map_err(|m| Error::input(path, m))?;
    Ok(report)
}

fn check(report: &EvalReport) -> std::result::Result<(), String> {
    let n = report.classes.len();
    if n == 0 {
        return Err("the report names no classes".into());
    }
    if report.confusion.len() != n || report.confusion.iter().any(|r| r.len() != n) {
        return Err(format!("the confusion matrix is not {n} x {n} (one row and column a class)"));
    }
    Ok(())
}

/// Each row divided by its sum (the fraction of a true class's points predicted as each class);
/// `None` for a row without points.
pub fn row_normalised(confusion: &[Vec<u64>]) -> Vec<Option<Vec<f64>>> {
    confusion
        .iter()
        .map(|row| {
            let sum: u64 = row.iter().sum();
            (sum > 0).then(|| row.iter().map(|&v| v as f64 / sum as f64).collect())
        })
        .collect()
}

/// White at 0 to dark blue at 1.
pub fn heat_colour(f: f64) -> [u8; 3] {
    let t = f.clamp(0.0, 1.0);
    let (a, b) = ([247.0, 251.0, 255.0], [8.0, 48.0, 107.0]);
    [0, 1, 2].map(|i| (a[i] + (b[i] - a[i]) * t).round() as u8)
}

/// Colour of a row without points.
pub const EMPTY_ROW: [u8; 3] = [225, 225, 225];

/// A drawn heatmap and where its cells are.
#[derive(Debug, Clone)]
pub struct Heatmap {
    pub canvas: Canvas,
    /// `cells[t][p]`: x, y, width, height of the cell of true class t predicted as p.
    pub cells: Vec<Vec<(u32, u32, u32, u32)>>,
    pub normalised: Vec<Option<Vec<f64>>>,
}

/// Draws the row-normalised confusion matrix of `report` under `title`.
pub fn plot(report: &EvalReport, title: &str) -> Result<Heatmap> {
    check(report).map_err(Error::Invalid)?;
    let n = report.classes.len() as u32;
    let cell = (640 / n).clamp(34, 96);
    let label_size = 16.0;
    let mut name_w = 0;
    for name in &report.classes {
        name_w = name_w.max(Canvas::text_size(label_size, name)?.0);
    }
    let supports: Vec<u64> = report.confusion.iter().map(|r| r.iter().sum()).collect();
    let support_text: Vec<String> = supports.iter().map(|&s| thousands(s)).collect();
    let mut support_w = Canvas::text_size(14.0, "points")?.0;
    for s in &support_text {
        support_w = support_w.max(Canvas::text_size(14.0, s)?.0);
    }
    let subtitle = format!(
        "rows: ground truth, each summing to 100 %; columns: prediction; OA {:.1} %, mIoU {:.1} %",
        100.0 * report.oa,
        100.0 * report.miou
    );
    let (title_w, _) = Canvas::text_size(22.0, title)?;
    let (subtitle_w, _) = Canvas::text_size(15.0, &subtitle)?;
    let margin = 16;
    let axis = 26; // room for the "ground truth" / "prediction" captions
    let grid_x = margin + axis + name_w + 10;
    let grid_y = margin + 64 + axis + name_w + 10;
    let grid_w = n * cell;
    let width = (grid_x + grid_w + 12 + support_w + margin).max(margin + title_w.max(subtitle_w) + margin);
    let height = grid_y + grid_w + margin;
    let mut canvas = Canvas::new(width, height, WHITE);
    canvas.text(margin as i32, margin as i32, 22.0, INK, Align::Left, false, title)?;
    canvas.text(margin as i32, (margin + 32) as i32, 15.0, INK, Align::Left, false, &subtitle)?;
    // Axis captions: "prediction" over the columns, "ground truth" up the rows.
    canvas.text((grid_x + grid_w / 2) as i32, (margin + 64) as i32, 17.0, INK, Align::Center, false, "prediction")?;
    canvas.text(margin as i32, (grid_y + grid_w / 2) as i32, 17.0, INK, Align::Center, true, "ground truth")?;

    let normalised = row_normalised(&report.confusion);
    let mut cells = Vec::with_capacity(n as usize);
    for (t, name) in report.classes.iter().enumerate() {
        let y = grid_y + t as u32 * cell;
        let (_, th) = Canvas::text_size(label_size, name)?;
        canvas.text((grid_x - 8) as i32, (y + (cell - th) / 2) as i32, label_size, INK, Align::Right, false, name)?;
        // Column names read upwards, ending just above the grid.
        let x = grid_x + t as u32 * cell + (cell - th) / 2;
        canvas.text(x as i32, (grid_y - 8) as i32, label_size, INK, Align::Left, true, name)?;
        let mut row_cells = Vec::with_capacity(n as usize);
        for p in 0..n as usize {
            let x = grid_x + p as u32 * cell;
            let (rgb, text) = match &normalised[t] {
                Some(row) => (heat_colour(row[p]), percent(row[p], cell)),
                None => (EMPTY_ROW, "-".to_string()),
            };
            canvas.fill_rect(x as i64, y as i64, cell, cell, rgb);
            let ink = if normalised[t].as_ref().is_some_and(|r| r[p] > 0.5) { WHITE } else { INK };
            let size = if cell >= 56 { 15.0 } else { 12.0 };
            let (_, h) = Canvas::text_size(size, &text)?;
            canvas.text((x + cell / 2) as i32, (y + (cell - h) / 2) as i32, size, ink, Align::Center, false, &text)?;
            row_cells.push((x, y, cell, cell));
        }
        // The row's ground-truth points beside it.
        canvas.text(
            (grid_x + grid_w + 12) as i32,
            (y + (cell - th) / 2) as i32,
            14.0,
            INK,
            Align::Left,
            false,
            &support_text[t],
        )?;
        cells.push(row_cells);
    }
    canvas.text((grid_x + grid_w + 12) as i32, (grid_y - 22) as i32, 14.0, INK, Align::Left, false, "points")?;
    canvas.stroke_rect(grid_x as i64 - 1, grid_y as i64 - 1, grid_w + 2, grid_w + 2, INK);
    Ok(Heatmap { canvas, cells, normalised })
}

/// A cell's percentage: one decimal where the cell is wide enough.
fn percent(f: f64, cell: u32) -> String {
    if cell >= 56 { format!("{:.1}", 100.0 * f) } else { format!("{:.0}", 100.0 * f) }
}

/// 1234567 -> "1,234,567".
pub fn thousands(v: u64) -> String {
    let s = v.to_string();
    let mut out = String::with_capacity(s.len() + s.len() / 3);
    for (i, ch) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(ch);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_normalise_and_empty_rows_have_none() {
        let n = row_normalised(&[vec![3, 1], vec![0, 0]]);
        assert_eq!(n, vec![Some(vec![0.75, 0.25]), None]);
        assert_eq!(heat_colour(0.0), [247, 251, 255]);
        assert_eq!(heat_colour(1.0), [8, 48, 107]);
        assert_eq!(thousands(1234567), "1,234,567");
        assert_eq!(thousands(12), "12");
    }
}

//! Confusion-matrix heatmaps from a fixed evaluation report: row normalisation, each cell's colour,
//! an empty row, the picture's size growing with the classes, reading `gidseg eval --json` output,
//! and malformed reports as errors naming the file.

use gidseg_eval::{ConfusionMatrix, EvalReport};
use gidseg_viz::heatmap::{self, EMPTY_ROW, heat_colour};
use std::path::Path;

/// Three classes: `road` mostly right, `car` half confused with `road`, `person` never in the truth.
fn report() -> EvalReport {
    let mut cm = ConfusionMatrix::new(3);
    let mut add = |t: u16, p: u16, n: usize| {
        for _ in 0..n {
            cm.add(t, p);
        }
    };
    add(0, 0, 90);
    add(0, 1, 10);
    add(1, 0, 5);
    add(1, 1, 5);
    add(0, 2, 0);
    EvalReport::new(&cm, &["road", "car", "person"], 1)
}

#[test]
fn cells_carry_their_row_share_and_empty_rows_are_grey() {
    let r = report();
    let h = heatmap::plot(&r, "confusion").unwrap();
    assert_eq!(h.normalised[0], Some(vec![0.9, 0.1, 0.0]));
    assert_eq!(h.normalised[1], Some(vec![0.5, 0.5, 0.0]));
    assert_eq!(h.normalised[2], None);
    assert_eq!(h.cells.len(), 3);
    for (t, row) in h.cells.iter().enumerate() {
        assert_eq!(row.len(), 3);
        for (p, &(x, y, w, hgt)) in row.iter().enumerate() {
            // A corner of the cell (the text sits in the middle) has the cell's colour.
            let want = h.normalised[t].as_ref().map_or(EMPTY_ROW, |r| heat_colour(r[p]));
            assert_eq!(h.canvas.pixel(x + 2, y + 2), Some(want), "cell {t},{p}");
            assert_eq!(h.canvas.pixel(x + w - 3, y + hgt - 3), Some(want), "cell {t},{p}");
            assert!(x + w <= h.canvas.width() && y + hgt <= h.canvas.height());
        }
    }
    // Darker is more: the 90 % cell is darker than the 10 % one.
    assert!(heat_colour(0.9)[0] < heat_colour(0.1)[0]);
    // The cells are square and the grid is n cells wide.
    let (x0, y0, w, hgt) = h.cells[0][0];
    assert_eq!(w, hgt);
    assert_eq!(h.cells[2][2], (x0 + 2 * w, y0 + 2 * w, w, w));
    if let Some(keep) = std::env::var_os("GIDSEG_VIZ_SAMPLES") {
        h.canvas.save_png(&Path::new(&keep).join("confusion.png")).unwrap();
    }
}

#[test]
fn more_classes_make_a_larger_picture_with_smaller_cells() {
    let names: Vec<String> = (0..19).map(|i| format!("class-{i}")).collect();
    let refs: Vec<&str> = names.iter().map(|s| s.as_str()).collect();
    let mut cm = ConfusionMatrix::new(19);
    for t in 0..19u16 {
        cm.add(t, t);
        cm.add(t, (t + 1) % 19);
    }
    let big = heatmap::plot(&EvalReport::new(&cm, &refs, 1), "19").unwrap();
    let small = heatmap::plot(&report(), "3").unwrap();
    assert!(big.canvas.height() > small.canvas.height());
    assert!(big.cells[0][0].2 < small.cells[0][0].2);
    assert_eq!(
        big.normalised[4],
        Some({
            let mut v = vec![0.0; 19];
            v[4] = 0.5;
            v[5] = 0.5;
            v
        })
    );
}

#[test]
fn reports_are_read_from_eval_json_and_bad_ones_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("eval.json");
    // The demo's report.json adds keys to eval's: they are ignored.
    let mut value = serde_json::to_value(report()).unwrap();
    value["demo"] = serde_json::json!({"quick": true});
    std::fs::write(&path, serde_json::to_vec(&value).unwrap()).unwrap();
    assert_eq!(heatmap::read_report(&path).unwrap(), report());

    std::fs::write(&path, "{\"oa\": 1").unwrap();
    let err = heatmap::read_report(&path).unwrap_err().to_string();
    assert!(err.contains("eval.json") && err.contains("not an evaluation report"), "{err}");
    let mut bad = report();
    bad.confusion.pop();
    std::fs::write(&path, serde_json::to_vec(&bad).unwrap()).unwrap();
    let err = heatmap::read_report(&path).unwrap_err().to_string();
    assert!(err.contains("eval.json") && err.contains("3 x 3"), "{err}");
    let err = heatmap::read_report(&dir.path().join("missing.json")).unwrap_err().to_string();
    assert!(err.contains("missing.json"), "{err}");
}

//! Tables of repeated experiments, shaped like the paper's: per-class results (Table II), mIoU by
//! label ratio (Table III) and the ablation (Table IV), each entry a mean +- std over seeds.

use serde::{Deserialize, Serialize};

/// One trained and evaluated configuration of an experiment: a table row (model or variant), a
/// column (label ratio), a seed, and its test metrics (fractions in [0, 1]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    pub row: String,
    pub column: String,
    pub seed: u64,
    pub oa: f64,
    pub macc: f64,
    pub miou: f64,
    /// (class name, IoU) in the schema's order; None where the class occurs nowhere.
    pub per_class: Vec<(String, Option<f64>)>,
    /// Seconds the cell took (training, prediction and evaluation).
    #[serde(default)]
    pub seconds: f64,
    /// The best validation mIoU of the training (voxels of the validation entries), on which
    /// choices between rows are made; None where no validation ran.
    #[serde(default)]
    pub val_miou: Option<f64>,
    /// The fold (which files were the test) of a cross-validated cell; None otherwise.
    #[serde(default)]
    pub fold: Option<usize>,
}

/// One result a (row, column, seed): the mean over its folds of every metric (a class's IoU over
/// the folds where it occurs), so that tables give the mean over folds and the spread over seeds.
/// Cells without a fold pass through unchanged.
pub fn mean_over_folds(cells: &[CellResult]) -> Vec<CellResult> {
    let mut out: Vec<CellResult> = Vec::new();
    let mut groups: Vec<Vec<&CellResult>> = Vec::new();
    for c in cells {
        if c.fold.is_none() {
            out.push(c.clone());
            continue;
        }
        match groups.iter_mut().find(|g| g[0].row == c.row && g[0].column == c.column && g[0].seed == c.seed) {
            Some(g) => g.push(c),
            None => groups.push(vec![c]),
        }
    }
    let mean = |v: Vec<f64>| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    for g in groups {
        let first = g[0];
        let per_class = first
            .per_class
            .iter()
            .map(|(name, _)| {
                let ious = g.iter().filter_map(|c| c.per_class.iter().find(|(n, _)| n == name).and_then(|(_, v)| *v));
                (name.clone(), mean(ious.collect()))
            })
            .collect();
        out.push(CellResult {
            row: first.row.clone(),
            column: first.column.clone(),
            seed: first.seed,
            oa: mean(g.iter().map(|c| c.oa).collect()).unwrap_or(f64::NAN),
            macc: mean(g.iter().map(|c| c.macc).collect()).unwrap_or(f64::NAN),
            miou: mean(g.iter().map(|c| c.miou).collect()).unwrap_or(f64::NAN),
            per_class,
            seconds: g.iter().map(|c| c.seconds).sum(),
            val_miou: mean(g.iter().filter_map(|c| c.val_miou).collect()),
            fold: None,
        });
    }
    out
}

/// Mean and sample standard deviation (n - 1; 0 for a single value) of `values`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
    pub n: usize,
}

pub fn mean_std(values: &[f64]) -> Option<MeanStd> {
    let n = values.len();
    if n == 0 {
        return None;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let var = if n > 1 { values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64 } else { 0.0 };
    Some(MeanStd { mean, std: var.sqrt(), n })
}

/// A fraction as a percentage "45.8 ± 1.2" (the std only where there are several seeds), "–" for none.
fn pct(m: Option<MeanStd>) -> String {
    match m {
        None => "–".into(),
        Some(m) if m.n > 1 => format!("{:.1} ± {:.1}", 100.0 * m.mean, 100.0 * m.std),
        Some(m) => format!("{:.1}", 100.0 * m.mean),
    }
}

fn of<'a>(cells: &'a [CellResult], row: &'a str, column: &'a str) -> impl Iterator<Item = &'a CellResult> + 'a {
    cells.iter().filter(move |c| c.row == row && c.column == column)
}

fn stat(cells: &[CellResult], row: &str, column: &str, f: impl Fn(&CellResult) -> Option<f64>) -> Option<MeanStd> {
    mean_std(&of(cells, row, column).filter_map(f).collect::<Vec<_>>())
}

fn line(parts: &[String]) -> String {
    format!("| {} |\n", parts.join(" | "))
}

fn header(names: &[String], first_left: bool) -> String {
    let rule: Vec<String> =
        (0..names.len()).map(|i| if i == 0 && first_left { "---".to_string() } else { "---:".to_string() }).collect();
    line(names) + &line(&rule)
}

/// Table III: one row a model, one column a label ratio, entries mIoU.
pub fn ratio_table(cells: &[CellResult], rows: &[String], columns: &[String]) -> String {
    let mut names = vec![String::new()];
    names.extend(columns.iter().map(|c| format!("mIoU ({c})")));
    let mut out = header(&names, true);
    for r in rows {
        let mut parts = vec![r.clone()];
        parts.extend(columns.iter().map(|c| pct(stat(cells, r, c, |x| Some(x.miou)))));
        out += &line(&parts);
    }
    out
}

/// Table II: at one column (label ratio), one row a model: OA, mAcc, mIoU and each class's IoU.
pub fn class_table(cells: &[CellResult], rows: &[String], column: &str, classes: &[String]) -> String {
    let mut names: Vec<String> = ["", "OA", "mAcc", "mIoU"].iter().map(|s| s.to_string()).collect();
    names.extend(classes.iter().cloned());
    let mut out = header(&names, true);
    for r in rows {
        let mut parts = vec![
            r.clone(),
            pct(stat(cells, r, column, |x| Some(x.oa))),
            pct(stat(cells, r, column, |x| Some(x.macc))),
            pct(stat(cells, r, column, |x| Some(x.miou))),
        ];
        for class in classes {
            parts.push(pct(stat(cells, r, column, |x| {
                x.per_class.iter().find(|(n, _)| n == class).and_then(|(_, iou)| *iou)
            })));
        }
        out += &line(&parts);
    }
    out
}

/// Table IV: one row a network configuration: the validation mIoU (on which a choice is made),
/// then the test's mIoU, OA, mAcc (the paper's column order).
pub fn ablation_table(cells: &[CellResult], rows: &[String], column: &str) -> String {
    let names: Vec<String> =
        ["Network configuration", "val mIoU", "mIoU", "OA", "mAcc"].iter().map(|s| s.to_string()).collect();
    let mut out = header(&names, true);
    for r in rows {
        out += &line(&[
            r.clone(),
            pct(stat(cells, r, column, |x| x.val_miou)),
            pct(stat(cells, r, column, |x| Some(x.miou))),
            pct(stat(cells, r, column, |x| Some(x.oa))),
            pct(stat(cells, r, column, |x| Some(x.macc))),
        ]);
    }
    out
}

/// Each (row, column)'s statistics, for the experiment's JSON.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub row: String,
    pub column: String,
    pub seeds: usize,
    pub val_miou: Option<MeanStd>,
    pub miou: Option<MeanStd>,
    pub oa: Option<MeanStd>,
    pub macc: Option<MeanStd>,
}

pub fn summarise(cells: &[CellResult], rows: &[String], columns: &[String]) -> Vec<Summary> {
    let mut out = Vec::new();
    for r in rows {
        for c in columns {
            out.push(Summary {
                row: r.clone(),
                column: c.clone(),
                seeds: of(cells, r, c).count(),
                val_miou: stat(cells, r, c, |x| x.val_miou),
                miou: stat(cells, r, c, |x| Some(x.miou)),
                oa: stat(cells, r, c, |x| Some(x.oa)),
                macc: stat(cells, r, c, |x| Some(x.macc)),
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell(row: &str, column: &str, seed: u64, miou: f64, ground: Option<f64>) -> CellResult {
        CellResult {
            row: row.into(),
            column: column.into(),
            seed,
            oa: miou + 0.2,
            macc: miou + 0.1,
            miou,
            per_class: vec![("ground".into(), ground), ("human".into(), None)],
            seconds: 1.0,
            val_miou: Some(miou + 0.05),
            fold: None,
        }
    }

    fn fixed() -> Vec<CellResult> {
        vec![
            cell("GIDSeg", "1 %", 0, 0.40, Some(0.9)),
            cell("GIDSeg", "1 %", 1, 0.50, Some(0.8)),
            cell("GIDSeg", "10 %", 0, 0.60, Some(0.95)),
            cell("DGCNN", "1 %", 0, 0.30, Some(0.7)),
        ]
    }

    #[test]
    fn mean_and_sample_std() {
        let m = mean_std(&[0.4, 0.5]).unwrap();
        assert!((m.mean - 0.45).abs() < 1e-12);
        assert!((m.std - (0.005f64).sqrt()).abs() < 1e-12); // ((0.05^2) * 2 / 1)^0.5
        assert_eq!(mean_std(&[0.3]).unwrap().std, 0.0);
        assert!(mean_std(&[]).is_none());
    }

    #[test]
    fn ratio_table_on_fixed_inputs() {
        let rows = vec!["DGCNN".to_string(), "GIDSeg".to_string()];
        let cols = vec!["1 %".to_string(), "10 %".to_string()];
        let t = ratio_table(&fixed(), &rows, &cols);
        assert_eq!(
            t,
            "|  | mIoU (1 %) | mIoU (10 %) |\n| --- | ---: | ---: |\n| DGCNN | 30.0 | – |\n| GIDSeg | 45.0 ± 7.1 | 60.0 |\n"
        );
    }

    #[test]
    fn class_and_ablation_tables_on_fixed_inputs() {
        let rows = vec!["GIDSeg".to_string()];
        let t = class_table(&fixed(), &rows, "1 %", &["ground".to_string(), "human".to_string()]);
        assert_eq!(
            t,
            "|  | OA | mAcc | mIoU | ground | human |\n| --- | ---: | ---: | ---: | ---: | ---: |\n\
             | GIDSeg | 65.0 ± 7.1 | 55.0 ± 7.1 | 45.0 ± 7.1 | 85.0 ± 7.1 | – |\n"
        );
        let t = ablation_table(&fixed(), &["DGCNN".to_string()], "1 %");
        assert_eq!(
            t,
            "| Network configuration | val mIoU | mIoU | OA | mAcc |\n| --- | ---: | ---: | ---: | ---: |\n\
             | DGCNN | 35.0 | 30.0 | 50.0 | 40.0 |\n"
        );
        let s = summarise(&fixed(), &rows, &["1 %".to_string(), "10 %".to_string()]);
        assert_eq!((s[0].seeds, s[1].seeds), (2, 1));
    }

    #[test]
    fn folds_are_averaged_within_a_seed() {
        let fold = |seed: u64, f: usize, miou: f64, ground: Option<f64>| CellResult {
            fold: Some(f),
            val_miou: if f == 0 { None } else { Some(miou) },
            ..cell("GIDSeg", "5 %", seed, miou, ground)
        };
        let cells = vec![
            fold(0, 0, 0.40, Some(0.9)),
            fold(0, 1, 0.60, None),
            fold(1, 0, 0.50, Some(0.7)),
            fold(1, 1, 0.70, Some(0.9)),
            cell("DGCNN", "5 %", 0, 0.30, None),
        ];
        let m = mean_over_folds(&cells);
        assert_eq!(m.len(), 3);
        assert_eq!(m[0].row, "DGCNN");
        let (s0, s1) = (&m[1], &m[2]);
        assert_eq!((s0.seed, s1.seed, s0.fold), (0, 1, None));
        assert!((s0.miou - 0.5).abs() < 1e-12 && (s1.miou - 0.6).abs() < 1e-12);
        // A class absent from a fold is averaged over the folds where it occurs.
        assert_eq!(s0.per_class[0].1, Some(0.9));
        assert!((s1.per_class[0].1.unwrap() - 0.8).abs() < 1e-12);
        assert_eq!(s0.val_miou, Some(0.6));
        assert_eq!(s0.seconds, 2.0);
        let t = ratio_table(&m, &["GIDSeg".to_string()], &["5 %".to_string()]);
        assert!(t.contains("| GIDSeg | 55.0 ± 7.1 |"), "{t}");
    }
}

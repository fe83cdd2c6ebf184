//! `EvalReport`: the result of evaluating predictions against ground truth, as JSON and as markdown tables.
//!
//! The metrics are the official SemanticKITTI evaluator's ([`ConfusionMatrix::official_metrics`]): ground truth
//! of an ignored class and predictions of an ignored class both count nowhere. The report says how many points
//! each rule left out, so a prediction that dodges hard points by predicting "unlabeled" shows.

use crate::confusion::{ClassMetrics, ConfusionMatrix};
use serde::{Deserialize, Serialize};
use std::fmt::Write;

/// Everything `gidseg eval` prints. Fractions are in [0, 1]; the markdown shows them in percent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Overall accuracy: correct / scored points.
    pub oa: f64,
    /// Mean per-class accuracy (recall) over the classes that occur in the ground truth.
    pub macc: f64,
    /// Mean IoU over the classes that occur in the ground truth or the prediction.
    pub miou: f64,
    /// One entry a training class, in the schema's order.
    pub per_class: Vec<ClassMetrics>,
    /// The training class names, in the order of `per_class` and of the confusion matrix.
    pub classes: Vec<String>,
    /// `confusion[t][p]`: scored points of true class t predicted as class p.
    pub confusion: Vec<Vec<u64>>,
    /// Points with a scored ground truth predicted as an ignored (or unknown) class; left out of every
    /// metric, as the official evaluator does.
    pub predicted_ignored: u64,
    /// `predicted_ignored` by true class.
    pub predicted_ignored_by_class: Vec<u64>,
    /// Points whose ground truth is an ignored class (unlabeled, outlier, ...); never scored.
    pub ignored_truth: u64,
    /// Points counted in the metrics: the sum of `confusion`.
    pub scored: u64,
    /// Every point compared: `scored + predicted_ignored + ignored_truth`.
    pub points: u64,
    /// Scans (or files) evaluated.
    pub scans: usize,
    /// The label schema both sides were mapped with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub schema: Option<String>,
}

impl EvalReport {
    /// The report of `cm`, with `names[c]` naming class c, over `scans` scans.
    pub fn new(cm: &ConfusionMatrix, names: &[&str], scans: usize) -> Self {
        let metrics = cm.official_metrics(names);
        let none = cm.classes;
        let predicted_ignored = cm.predicted_none();
        EvalReport {
            oa: metrics.oa,
            macc: metrics.macc,
            miou: metrics.miou,
            classes: metrics.per_class.iter().map(|c| c.name.clone()).collect(),
            per_class: metrics.per_class,
            confusion: cm.rows(),
            predicted_ignored,
            predicted_ignored_by_class: (0..cm.classes).map(|t| cm.get(t, none)).collect(),
            ignored_truth: cm.ignored_truth(),
            scored: metrics.points,
            points: cm.total() + cm.ignored_truth(),
            scans,
            schema: None,
        }
    }

    /// The same report, naming the schema it was made with.
    pub fn with_schema(mut self, schema: &str) -> Self {
        self.schema = Some(schema.to_string());
        self
    }

    /// Three markdown tables: the paper's Table II row (OA, mAcc, mIoU, then the IoU of every class), the
    /// per-class IoU, accuracy and support, and the confusion matrix; then a footnote on what was scored.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        let header: Vec<String> = ["OA", "mAcc", "mIoU"].iter().map(|h| h.to_string()).chain(self.names()).collect();
        let values: Vec<String> = [Some(self.oa), Some(self.macc), Some(self.miou)]
            .into_iter()
            .chain(self.per_class.iter().map(|c| c.iou))
            .map(percent)
            .collect();
        table_row(&mut s, &header);
        table_rule(&mut s, header.len(), 0);
        table_row(&mut s, &values);

        s.push('\n');
        let header = ["class", "IoU", "accuracy", "support", "TP", "FP", "FN"].map(String::from);
        table_row(&mut s, &header);
        table_rule(&mut s, header.len(), 1);
        for (c, name) in self.per_class.iter().zip(self.names()) {
            let cells = [name, percent(c.iou), percent(c.acc), c.support.to_string()]
                .into_iter()
                .chain([c.tp, c.fp, c.fn_].map(|v| v.to_string()))
                .collect::<Vec<_>>();
            table_row(&mut s, &cells);
        }

        let _ = writeln!(s, "\nConfusion matrix (points; rows: ground truth, columns: prediction):\n");
        let header: Vec<String> = std::iter::once("truth \\ prediction".to_string())
            .chain(self.names())
            .chain(["(ignored)".into()])
            .collect();
        table_row(&mut s, &header);
        table_rule(&mut s, header.len(), 1);
        for ((row, name), none) in self.confusion.iter().zip(self.names()).zip(&self.predicted_ignored_by_class) {
            let cells: Vec<String> =
                std::iter::once(name).chain(row.iter().chain([none]).map(|v| v.to_string())).collect();
            table_row(&mut s, &cells);
        }

        let schema = self.schema.as_deref().map(|n| format!(", schema {n}")).unwrap_or_default();
        let _ = writeln!(
            s,
            "\nIn percent, as the official SemanticKITTI evaluator scores (mAcc: the mean per-class accuracy, recall).\n\
             Scored {} of {} in {} scan{}{schema}; not scored: {} of an ignored ground-truth class and {} \
             predicted as an ignored class (column `(ignored)`).\n\
             `-`: a class absent from both the ground truth and the predictions has no IoU and is left out \
             of the means (the official script counts it as 0).",
            self.scored,
            points(self.points),
            self.scans,
            if self.scans == 1 { "" } else { "s" },
            points(self.ignored_truth),
            points(self.predicted_ignored),
        );
        s
    }

    /// Class names escaped for a markdown table cell.
    fn names(&self) -> impl Iterator<Item = String> + '_ {
        self.classes.iter().map(|n| n.replace('|', "\\|"))
    }
}

/// A fraction in percent with one decimal, or `-` where there is none.
fn percent(v: Option<f64>) -> String {
    v.map(|v| format!("{:.1}", 100.0 * v)).unwrap_or_else(|| "-".into())
}

/// `1 point`, `3 points`.
fn points(n: u64) -> String {
    format!("{n} point{}", if n == 1 { "" } else { "s" })
}

// Writing to a String cannot fail, hence the `let _ = writeln!`.
fn table_row(s: &mut String, cells: &[String]) {
    let _ = writeln!(s, "| {} |", cells.join(" | "));
}

/// The header rule: the first `left` columns left-aligned (names), the rest right-aligned (numbers).
fn table_rule(s: &mut String, columns: usize, left: usize) {
    let rule: Vec<&str> = (0..columns).map(|c| if c < left { "---" } else { "---:" }).collect();
    let _ = writeln!(s, "|{}|", rule.join("|"));
}

#[cfg(test)]
mod tests {
    use super::*;
    use gidseg_io::schema::IGNORE;

    /// Four classes: `a` and `b` in the truth, `c` only predicted, `d` nowhere; ignored truth and one
    /// point predicted as ignored.
    fn hand_made() -> ConfusionMatrix {
        let mut cm = ConfusionMatrix::new(4);
        let mut add = |truth: u16, pred: u16, n: usize| {
            for _ in 0..n {
                cm.add(truth, pred);
            }
        };
        add(0, 0, 6);
        add(0, 1, 2);
        add(0, IGNORE, 1);
        add(1, 1, 3);
        add(1, 0, 1);
        add(1, 2, 1);
        add(IGNORE, 0, 1);
        add(IGNORE, 2, 1);
        add(IGNORE, IGNORE, 1);
        cm
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn metrics_follow_the_official_evaluator() {
        let r = EvalReport::new(&hand_made(), &["a", "b", "c", "d"], 2);
        // The point of `a` predicted as ignored counts nowhere: a has tp 6, fp 1 (from b), fn 2.
        let a = &r.per_class[0];
        assert_eq!((a.tp, a.fp, a.fn_, a.support), (6, 1, 2, 8));
        assert!(close(a.iou.unwrap(), 6.0 / 9.0) && close(a.acc.unwrap(), 0.75));
        // b: tp 3, fp 2 (from a), fn 2 (one as a, one as c).
        let b = &r.per_class[1];
        assert_eq!((b.tp, b.fp, b.fn_, b.support), (3, 2, 2, 5));
        assert!(close(b.iou.unwrap(), 3.0 / 7.0) && close(b.acc.unwrap(), 0.6));
        // c is predicted once but never true: IoU 0, no accuracy. d occurs nowhere: neither.
        assert_eq!((r.per_class[2].iou, r.per_class[2].acc), (Some(0.0), None));
        assert_eq!((r.per_class[3].iou, r.per_class[3].acc), (None, None));
        assert!(close(r.oa, 9.0 / 13.0));
        assert!(close(r.macc, (0.75 + 0.6) / 2.0));
        assert!(close(r.miou, (6.0 / 9.0 + 3.0 / 7.0 + 0.0) / 3.0));
        assert_eq!((r.scored, r.predicted_ignored, r.ignored_truth, r.points, r.scans), (13, 1, 3, 17, 2));
        assert_eq!(r.predicted_ignored_by_class, vec![1, 0, 0, 0]);
        assert_eq!(r.confusion[1], vec![1, 3, 1, 0]);
        assert_eq!(r.confusion.iter().flatten().sum::<u64>(), r.scored);
    }

    #[test]
    fn markdown_has_the_table_ii_row_per_class_rows_and_the_matrix() {
        let md = EvalReport::new(&hand_made(), &["a", "b", "c", "d"], 2).with_schema("toy").markdown();
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(lines[0], "| OA | mAcc | mIoU | a | b | c | d |");
        assert_eq!(lines[1], "|---:|---:|---:|---:|---:|---:|---:|");
        // 9/13 = 69.23 %, (0.75 + 0.6) / 2 = 67.5 %, (2/3 + 3/7 + 0) / 3 = 36.51 %.
        assert_eq!(lines[2], "| 69.2 | 67.5 | 36.5 | 66.7 | 42.9 | 0.0 | - |");
        assert!(md.contains("| a | 66.7 | 75.0 | 8 | 6 | 1 | 2 |"), "{md}");
        assert!(md.contains("| c | 0.0 | - | 0 | 0 | 1 | 0 |"), "{md}");
        assert!(md.contains("| truth \\ prediction | a | b | c | d | (ignored) |"), "{md}");
        assert!(md.contains("| a | 6 | 2 | 0 | 0 | 1 |"), "{md}");
        assert!(
            md.contains("Scored 13 of 17 points in 2 scans, schema toy; not scored: 3 points of an ignored"),
            "{md}"
        );
        assert!(md.contains("and 1 point predicted as an ignored class"), "{md}");
        assert!(md.contains("left out of the means"), "{md}");
    }

    #[test]
    fn a_perfect_prediction_scores_100_and_round_trips_through_json() {
        let mut cm = ConfusionMatrix::new(3);
        cm.add_all(&[0, 0, 1, 2, IGNORE], &[0, 0, 1, 2, 1]);
        let r = EvalReport::new(&cm, &["x", "y|z", "w"], 1);
        assert_eq!((r.oa, r.macc, r.miou), (1.0, 1.0, 1.0));
        assert!(r.markdown().starts_with("| OA | mAcc | mIoU | x | y\\|z | w |\n|"), "{}", r.markdown());
        assert!(r.markdown().contains("| 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 |"));
        let json = serde_json::to_value(&r).unwrap();
        for key in ["oa", "macc", "miou", "per_class", "confusion", "classes", "scans", "points", "predicted_ignored"] {
            assert!(json.get(key).is_some(), "{key} missing from {json}");
        }
        assert_eq!(json["per_class"][1]["name"], "y|z");
        assert_eq!(json["per_class"][1]["fn"], 0);
        assert!(json.get("schema").is_none());
        let back: EvalReport = serde_json::from_value(json).unwrap();
        assert_eq!(back, r);
    }

    #[test]
    fn an_empty_report_has_zero_metrics_and_no_nan() {
        let r = EvalReport::new(&ConfusionMatrix::new(2), &["a", "b"], 0);
        assert_eq!((r.oa, r.macc, r.miou, r.points), (0.0, 0.0, 0.0, 0));
        assert!(r.per_class.iter().all(|c| c.iou.is_none()));
        assert!(serde_json::to_string(&r).unwrap().contains("\"iou\":null"));
    }
}

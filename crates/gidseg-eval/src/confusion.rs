//! `ConfusionMatrix` over a schema's training classes and the metrics derived from it.
//!
//! Ignored points are handled as the official SemanticKITTI evaluator does: a point whose ground
//! truth is an ignored class counts nowhere (neither as a false positive nor a false negative),
//! whatever was predicted. One deliberate difference, for small test sets: a class with no point in
//! the ground truth and none predicted has no IoU (`None`) and is left out of the means, where the
//! official script would count it as 0. On a full dataset every class occurs and the two agree.
//!
//! A point *predicted* as an ignored (or unknown) class is kept in a "no class" column. [`ConfusionMatrix::metrics`]
//! scores it as a miss of its true class; [`ConfusionMatrix::official_metrics`] drops it, as the official script
//! does (it zeroes the ignored class's column as well as its row), for numbers comparable with published ones.

use gidseg_io::schema::IGNORE;
use serde::{Deserialize, Serialize};

/// Counts `[truth][prediction]` over `classes` training classes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfusionMatrix {
    pub classes: usize,
    counts: Vec<u64>,
    /// Points skipped because their ground truth is ignored (kept so reports can say how many went).
    ignored_truth: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassMetrics {
    pub name: String,
    /// Ground-truth points of the class (true positives + false negatives).
    pub support: u64,
    pub tp: u64,
    pub fp: u64,
    #[serde(rename = "fn")]
    pub fn_: u64,
    /// tp / (tp + fp + fn); `None` where the class occurs in neither truth nor prediction.
    pub iou: Option<f64>,
    /// Recall, tp / support; `None` where the class has no ground truth.
    pub acc: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Overall accuracy: correct / scored points.
    pub oa: f64,
    /// Mean of the per-class accuracies over classes with ground truth.
    pub macc: f64,
    /// Mean IoU over classes that occur in truth or prediction.
    pub miou: f64,
    pub points: u64,
    pub per_class: Vec<ClassMetrics>,
}

impl ConfusionMatrix {
    pub fn new(classes: usize) -> Self {
        ConfusionMatrix { classes, counts: vec![0; classes * (classes + 1)], ignored_truth: 0 }
    }

    /// The extra prediction column for "no class" (an ignored or unknown predicted label).
    fn none_column(&self) -> usize {
        self.classes
    }

    #[inline]
    fn slot(&self, truth: usize, pred: usize) -> usize {
        truth * (self.classes + 1) + pred
    }

    /// Adds one point. Ignored ground truth is skipped; a prediction of an ignored class (which a
    /// trained network never makes) is a miss of the true class: a false negative with no false
    /// positive anywhere (the official script drops such points instead, which would reward them).
    #[inline]
    pub fn add(&mut self, truth: u16, pred: u16) {
        if truth == IGNORE || truth as usize >= self.classes {
            self.ignored_truth += 1;
            return;
        }
        let p = if (pred as usize) < self.classes { pred as usize } else { self.none_column() };
        let s = self.slot(truth as usize, p);
        self.counts[s] += 1;
    }

    pub fn add_all(&mut self, truth: &[u16], pred: &[u16]) {
        assert_eq!(truth.len(), pred.len(), "truth and prediction must have one entry a point");
        for (&t, &p) in truth.iter().zip(pred) {
            self.add(t, p);
        }
    }

    pub fn merge(&mut self, other: &ConfusionMatrix) {
        assert_eq!(self.classes, other.classes);
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
        self.ignored_truth += other.ignored_truth;
    }

    /// Every count as one vector: the `[truth][prediction]` cells (the extra "no class" column
    /// included), then the ignored ground truth. What a data-parallel run sums over its ranks.
    pub fn raw_counts(&self) -> Vec<u64> {
        self.counts.iter().copied().chain([self.ignored_truth]).collect()
    }

    /// The matrix of [`ConfusionMatrix::raw_counts`]; `None` for a vector of another length.
    pub fn from_raw_counts(classes: usize, raw: &[u64]) -> Option<ConfusionMatrix> {
        let (&ignored_truth, counts) = raw.split_last()?;
        (counts.len() == classes * (classes + 1)).then(|| ConfusionMatrix {
            classes,
            counts: counts.to_vec(),
            ignored_truth,
        })
    }

    /// Points of class `truth` predicted as `pred` (`pred == classes`: predicted as no class).
    pub fn get(&self, truth: usize, pred: usize) -> u64 {
        self.counts[self.slot(truth, pred)]
    }

    /// The `classes x classes` matrix, truth-major (for tables and heatmaps).
    pub fn rows(&self) -> Vec<Vec<u64>> {
        (0..self.classes).map(|t| (0..self.classes).map(|p| self.get(t, p)).collect()).collect()
    }

    /// Scored points (every point whose ground truth is not ignored).
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Points that were added but not scored, their ground truth being ignored.
    pub fn ignored_truth(&self) -> u64 {
        self.ignored_truth
    }

    /// Scored points predicted as no class (an ignored or unknown predicted label).
    pub fn predicted_none(&self) -> u64 {
        (0..self.classes).map(|t| self.get(t, self.none_column())).sum()
    }

    /// The metrics, with `names[c]` naming class c; a prediction of no class is a miss of the true class.
    pub fn metrics(&self, names: &[&str]) -> Metrics {
        self.metrics_with(names, true)
    }

    /// The metrics as semantic-kitti-api's `iouEval` computes them: a point predicted as no class counts
    /// nowhere (not in OA, not as a false negative, not in `support`), so `points` is the scored points less
    /// [`Self::predicted_none`]. The one kept difference is the module's: a class absent from both the ground
    /// truth and the prediction has no IoU and is left out of the means; a class whose every true point was
    /// predicted as no class has IoU and accuracy 0.
    pub fn official_metrics(&self, names: &[&str]) -> Metrics {
        self.metrics_with(names, false)
    }

    fn metrics_with(&self, names: &[&str], none_is_a_miss: bool) -> Metrics {
        let n = self.classes;
        let mut per_class = Vec::with_capacity(n);
        let mut correct = 0;
        for c in 0..n {
            let tp = self.get(c, c);
            let in_truth: u64 = (0..=n).map(|p| self.get(c, p)).sum();
            let support = if none_is_a_miss { in_truth } else { in_truth - self.get(c, self.none_column()) };
            let predicted: u64 = (0..n).map(|t| self.get(t, c)).sum();
            let (fp, fn_) = (predicted - tp, support - tp);
            correct += tp;
            let denom = tp + fp + fn_;
            let ratio = |num: u64, den: u64| if den > 0 { num as f64 / den as f64 } else { 0.0 };
            // Whether a class has an IoU depends on the truth before dropping predictions of no class, so a
            // class whose every point was predicted as ignored scores 0 (as officially), not "absent".
            per_class.push(ClassMetrics {
                name: names.get(c).map(|s| s.to_string()).unwrap_or_else(|| format!("class {c}")),
                support,
                tp,
                fp,
                fn_,
                iou: (in_truth > 0 || predicted > 0).then(|| ratio(tp, denom)),
                acc: (in_truth > 0).then(|| ratio(tp, support)),
            });
        }
        let mean = |v: Vec<f64>| if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 };
        let total = if none_is_a_miss { self.total() } else { self.total() - self.predicted_none() };
        Metrics {
            oa: if total > 0 { correct as f64 / total as f64 } else { 0.0 },
            macc: mean(per_class.iter().filter_map(|c| c.acc).collect()),
            miou: mean(per_class.iter().filter_map(|c| c.iou).collect()),
            points: total,
            per_class,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_counts_round_trip_and_sum_like_merge() {
        let (mut a, mut b) = (ConfusionMatrix::new(3), ConfusionMatrix::new(3));
        a.add_all(&[0, 1, 2, IGNORE, 1], &[0, 2, 2, 1, IGNORE]);
        b.add_all(&[2, 2, 0], &[1, 2, 0]);
        let raw = a.raw_counts();
        assert_eq!(raw.len(), 3 * 4 + 1);
        assert_eq!(ConfusionMatrix::from_raw_counts(3, &raw), Some(a.clone()));
        assert_eq!(ConfusionMatrix::from_raw_counts(4, &raw), None);
        assert_eq!(ConfusionMatrix::from_raw_counts(3, &[]), None);
        let summed: Vec<u64> = raw.iter().zip(b.raw_counts()).map(|(x, y)| x + y).collect();
        a.merge(&b);
        assert_eq!(ConfusionMatrix::from_raw_counts(3, &summed), Some(a));
    }

    /// A hand-made case: 3 classes, class 2 absent from the truth but predicted once, ignored truth.
    #[test]
    fn metrics_on_a_hand_made_matrix() {
        let mut cm = ConfusionMatrix::new(4);
        // truth 0: 8 right, 2 as class 1.  truth 1: 5 right, 1 as class 0, 1 as class 2.
        let truth = [vec![0u16; 10], vec![1; 7], vec![IGNORE; 5]].concat();
        let pred = [vec![0u16; 8], vec![1; 2], vec![1; 5], vec![0], vec![2], vec![3, 3, 1, 0, 2]].concat();
        cm.add_all(&truth, &pred);
        let m = cm.metrics(&["a", "b", "c", "d"]);
        assert_eq!(m.points, 17, "ignored truth is not scored, whatever was predicted");
        assert!((m.oa - 13.0 / 17.0).abs() < 1e-12);
        // IoU a = 8 / (8 + 1 + 2), b = 5 / (5 + 2 + 2), c = 0 / (0 + 1 + 0), d absent everywhere.
        let iou: Vec<Option<f64>> = m.per_class.iter().map(|c| c.iou).collect();
        assert!((iou[0].unwrap() - 8.0 / 11.0).abs() < 1e-12);
        assert!((iou[1].unwrap() - 5.0 / 9.0).abs() < 1e-12);
        assert_eq!(iou[2], Some(0.0));
        assert_eq!(iou[3], None);
        assert!((m.miou - (8.0 / 11.0 + 5.0 / 9.0) / 3.0).abs() < 1e-12);
        // Accuracy over classes with ground truth only: a 0.8, b 5/7.
        assert!((m.macc - (0.8 + 5.0 / 7.0) / 2.0).abs() < 1e-12);
        assert_eq!(m.per_class[2].acc, None);
        assert_eq!(cm.rows()[1], vec![1, 5, 1, 0]);
    }

    #[test]
    fn an_ignored_prediction_is_a_miss_without_a_false_positive() {
        let mut cm = ConfusionMatrix::new(2);
        cm.add_all(&[0, 0, 1], &[0, IGNORE, 1]);
        let m = cm.metrics(&["a", "b"]);
        assert_eq!((m.per_class[0].tp, m.per_class[0].fp, m.per_class[0].fn_), (1, 0, 1));
        assert_eq!(m.per_class[1].iou, Some(1.0));
        assert!((m.oa - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn official_metrics_drop_a_prediction_of_no_class() {
        let mut cm = ConfusionMatrix::new(2);
        cm.add_all(&[0, 0, 1, IGNORE], &[0, IGNORE, 1, 0]);
        assert_eq!((cm.total(), cm.predicted_none(), cm.ignored_truth()), (3, 1, 1));
        let m = cm.official_metrics(&["a", "b"]);
        assert_eq!(m.points, 2);
        assert_eq!((m.per_class[0].tp, m.per_class[0].fp, m.per_class[0].fn_, m.per_class[0].support), (1, 0, 0, 1));
        assert_eq!((m.oa, m.macc, m.miou), (1.0, 1.0, 1.0));
        // The default metrics still count it as a miss.
        assert_eq!(cm.metrics(&["a", "b"]).per_class[0].fn_, 1);

        // A class whose every point is predicted as no class is not absent: it scores 0, not `None`.
        let mut cm = ConfusionMatrix::new(3);
        cm.add_all(&[0, 0, 1, 1], &[0, 0, IGNORE, IGNORE]);
        let m = cm.official_metrics(&["a", "b", "c"]);
        assert_eq!((m.per_class[1].support, m.per_class[1].iou, m.per_class[1].acc), (0, Some(0.0), Some(0.0)));
        assert_eq!((m.per_class[2].iou, m.per_class[2].acc), (None, None));
        assert_eq!((m.oa, m.macc, m.miou, m.points), (1.0, 0.5, 0.5, 2));
    }

    #[test]
    fn merging_equals_adding_everything_at_once() {
        let (t1, p1) = ([0u16, 1, 1], [0u16, 0, 1]);
        let (t2, p2) = ([1u16, 0], [1u16, 1]);
        let mut a = ConfusionMatrix::new(2);
        a.add_all(&t1, &p1);
        let mut b = ConfusionMatrix::new(2);
        b.add_all(&t2, &p2);
        a.merge(&b);
        let mut all = ConfusionMatrix::new(2);
        all.add_all(&[t1.as_slice(), &t2].concat(), &[p1.as_slice(), &p2].concat());
        assert_eq!(a, all);
    }
}

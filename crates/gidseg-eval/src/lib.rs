//! Evaluation: confusion matrices, the metrics of the paper's tables (OA, mAcc, mIoU, per class), and
//! `gidseg eval`'s matching of predictions with ground truth on disk and its report, and the tables of
//! repeated experiments.

pub mod confusion;
pub mod files;
pub mod report;
pub mod tables;

pub use confusion::{ClassMetrics, ConfusionMatrix, Metrics};
pub use files::{EvalError, LabelSource, ScanPair, evaluate_paths, evaluate_scans, match_scans};
pub use report::EvalReport;

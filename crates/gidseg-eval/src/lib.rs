//! Evaluation: confusion matrices and the metrics of the paper's tables (OA, mAcc, mIoU, per class).

pub mod confusion;

pub use confusion::{ClassMetrics, ConfusionMatrix, Metrics};

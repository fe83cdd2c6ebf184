//! Pictures of point clouds and of runs: range-view and bird's-eye renders of labelled scans, training
//! curves from a run's `log.jsonl`, confusion-matrix heatmaps from an evaluation report, and t-SNE
//! scatter plots of learned features.
//!
//! Everything draws into a [`Canvas`] (an RGB buffer; charts through plotters' bitmap backend) and is
//! written as PNG (the `image` crate) atomically. It is pure Rust: text is rasterised with ab_glyph from
//! an embedded DejaVu Sans (`fonts/`, its licence beside it), so no font or graphics library of the
//! system is needed. Every random choice takes a seed.

pub mod canvas;
pub mod curves;
pub mod error;
pub mod heatmap;
pub mod labels;
pub mod legend;
pub mod project;
pub mod render;
pub mod tsne;

pub use canvas::Canvas;
pub use error::{Error, Result};
pub use project::{BevView, RangeView, View};
pub use render::{Rendered, render};

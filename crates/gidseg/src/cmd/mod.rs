//! One module a subcommand.

pub mod bench;
pub mod demo;
pub mod eval;
pub mod experiment;
pub mod info;
pub mod label;
pub mod plot;
pub mod predict;
pub mod preprocess;
pub mod render;
pub mod simulate;
pub mod train;
pub mod tsne;

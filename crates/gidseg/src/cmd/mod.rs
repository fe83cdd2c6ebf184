//! One module a subcommand.

pub mod bench;
pub mod info;
pub mod preprocess;
pub mod simulate;
pub mod train;

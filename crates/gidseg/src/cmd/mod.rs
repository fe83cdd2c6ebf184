//! One module a subcommand.

pub mod info;
pub mod simulate;

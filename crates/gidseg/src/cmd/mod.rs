//! One module a subcommand.

pub mod info;

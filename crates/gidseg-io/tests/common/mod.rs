//! Helpers shared by the I/O crate's integration tests: where the real fixtures are.

use std::path::PathBuf;

/// The shared fixtures folder beside the workspace (`../shared/data`), or `None` with a printed reason
/// where it is missing.
pub fn data_dir() -> Option<PathBuf> {
    let dir = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data"));
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipped: fixture folder {} is missing", dir.display());
        None
    }
}

//! The error type of the geometry crate: every message names the file (or the input) it is about.

use std::path::{Path, PathBuf};

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Reading or writing a point cloud, label, pose or calibration file failed.
    #[error(transparent)]
    Io(#[from] gidseg_io::Error),
    /// A configuration file that cannot be used.
    #[error("config {}: {msg}", path.display())]
    Config { path: PathBuf, msg: String },
    /// Input data that the geometry cannot work with (a cloud without points, a too large extent...).
    #[error("{}: {msg}", path.display())]
    Input { path: PathBuf, msg: String },
    /// A cache entry or manifest that cannot be read or written.
    #[error("cache {}: {msg}", path.display())]
    Cache { path: PathBuf, msg: String },
}

impl Error {
    pub fn config(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Config { path: path.as_ref().to_path_buf(), msg: msg.into() }
    }
    pub fn input(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Input { path: path.as_ref().to_path_buf(), msg: msg.into() }
    }
    pub fn cache(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Cache { path: path.as_ref().to_path_buf(), msg: msg.into() }
    }
    /// The same error with the input it is about named (for errors raised by in-memory steps).
    pub fn at(self, path: impl AsRef<Path>) -> Self {
        match self {
            Error::Input { path: p, msg } if p.as_os_str().is_empty() => Error::input(path, msg),
            other => other,
        }
    }
}

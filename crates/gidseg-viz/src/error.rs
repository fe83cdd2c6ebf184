//! The error type of the pictures crate: bad input names its file, drawing failures say what failed.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Reading or writing a file (the I/O crate's errors name the file and the position).
    #[error(transparent)]
    Io(#[from] gidseg_io::Error),
    /// Input that cannot be drawn: a malformed log line, a mismatched label count, an empty matrix.
    #[error("{}: {msg}", path.display())]
    Input { path: PathBuf, msg: String },
    /// Arguments that cannot be drawn (no points, no classes, too few samples).
    #[error("{0}")]
    Invalid(String),
    /// The drawing backend failed (a font missing from the embedded one, say).
    #[error("drawing {what}: {msg}")]
    Draw { what: String, msg: String },
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn input(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Input { path: path.as_ref().to_path_buf(), msg: msg.into() }
    }

    pub fn draw(what: &str, e: impl std::fmt::Display) -> Self {
        Error::Draw { what: what.to_string(), msg: e.to_string() }
    }
}

//! The error type of the I/O crate: every message names the file and, where known, the position.

use std::path::{Path, PathBuf};

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused a read or write.
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    /// The bytes are there but do not form a valid file of the expected format.
    #[error("{}: {msg}", path.display())]
    Format { path: PathBuf, msg: String },
    /// A label id that the schema does not know, or a count that does not match its scan.
    #[error("{}: {msg}", path.display())]
    Labels { path: PathBuf, msg: String },
    /// A label schema file that cannot be used.
    #[error("schema {name}: {msg}")]
    Schema { name: String, msg: String },
}

impl Error {
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io { path: path.as_ref().to_path_buf(), source }
    }
    pub fn format(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Format { path: path.as_ref().to_path_buf(), msg: msg.into() }
    }
    pub fn labels(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Labels { path: path.as_ref().to_path_buf(), msg: msg.into() }
    }
    pub fn schema(name: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Schema { name: name.into(), msg: msg.into() }
    }

    /// The same error saying which reader found the file's content wrong (`read as PLY: ...`).
    pub(crate) fn read_as(self, reader: &str) -> Self {
        match self {
            Error::Format { path, msg } => Error::Format { path, msg: format!("read as {reader}: {msg}") },
            Error::Labels { path, msg } => Error::Labels { path, msg: format!("read as {reader}: {msg}") },
            other => other,
        }
    }
}

//! Atomic file output: write to a temporary sibling, fsync, then rename over the target.
//!
//! An interrupted run therefore never leaves a half-written label file, cache entry or checkpoint.

use crate::error::{Error, Result};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// The temporary name used while `path` is being written (same folder, so the rename is atomic).
pub fn temp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(format!(".{}.tmp", std::process::id()));
    path.with_file_name(name)
}

/// Writes `path` atomically: `fill` writes into a buffered temporary file, which replaces `path`
/// only when `fill` succeeded. Parent folders are created.
pub fn write_atomic<F>(path: &Path, fill: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
{
    try_write_atomic(path, |w| fill(w).map_err(|e| Error::io(path, e)))
}

/// [`write_atomic`] for a `fill` that can fail with the crate's own errors (a bad source file, say,
/// named with its position); `fill` maps its own write errors, to `Error::io(path, e)` as a rule.
pub fn try_write_atomic<F>(path: &Path, fill: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> Result<()>,
{
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    }
    let tmp = temp_path(path);
    let result = (|| {
        let file = File::create(&tmp).map_err(|e| Error::io(path, e))?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        fill(&mut w)?;
        let finished: std::io::Result<()> = (|| {
            w.flush()?;
            w.get_ref().sync_all()?;
            std::fs::rename(&tmp, path)
        })();
        finished.map_err(|e| Error::io(path, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_leaves_no_file_and_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.label");
        let err = write_atomic(&target, |w| {
            w.write_all(b"partial")?;
            Err(std::io::Error::other("interrupted"))
        });
        assert!(err.is_err());
        assert!(!target.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn successful_write_replaces_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("sub/out.txt");
        write_atomic(&target, |w| w.write_all(b"old")).unwrap();
        write_atomic(&target, |w| w.write_all(b"new")).unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"new");
    }

    #[test]
    fn failed_try_write_keeps_its_own_error_and_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.las");
        write_atomic(&target, |w| w.write_all(b"old")).unwrap();
        let err = try_write_atomic(&target, |w| {
            w.write_all(b"partial").map_err(|e| Error::io(&target, e))?;
            Err(Error::format("source.las", "point 7: bad"))
        })
        .unwrap_err()
        .to_string();
        assert_eq!(err, "source.las: point 7: bad");
        assert_eq!(std::fs::read(&target).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}

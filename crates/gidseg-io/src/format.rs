//! Format detection from a file's name and the one entry point that reads any supported cloud.

use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use std::path::Path;

/// Every on-disk layout gidseg reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// Raw little-endian float32 records with this many columns (KITTI `.bin`: 4; nuScenes `.pcd.bin`: 5).
    RawBin { columns: usize },
    /// SemanticKITTI `.label`: one uint32 a point.
    KittiLabel,
}

impl Format {
    /// Detects the format from the file name.
    pub fn detect(path: &Path) -> Result<Format> {
        let name = path.file_name().map(|n| n.to_string_lossy().to_lowercase()).unwrap_or_default();
        let ext = path.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default();
        if name.ends_with(".pcd.bin") {
            return Ok(Format::RawBin { columns: 5 });
        }
        match ext.as_str() {
            "bin" => Ok(Format::RawBin { columns: 4 }),
            "label" => Ok(Format::KittiLabel),
            _ => Err(Error::format(
                path,
                format!("unknown point-cloud format `.{ext}` (supported: {})", Format::SUPPORTED),
            )),
        }
    }

    pub const SUPPORTED: &'static str = ".bin (KITTI, float32 x y z remission), .pcd.bin (nuScenes, 5 columns), \
         .label (SemanticKITTI labels)";

    /// The schema a file of this format is read with when none is given.
    pub fn default_schema(&self) -> &'static str {
        match self {
            Format::RawBin { .. } | Format::KittiLabel => "semantic-kitti",
        }
    }

    pub fn name(&self) -> String {
        match self {
            Format::RawBin { columns: 4 } => "KITTI velodyne .bin (float32 x y z remission)".into(),
            Format::RawBin { columns } => format!("raw float32 .bin ({columns} columns)"),
            Format::KittiLabel => "SemanticKITTI .label".into(),
        }
    }
}

/// Reads a point cloud of any detected format. Labels carried inside the file (LAS classification,
/// a PLY label property) come with it; separate label files are read with [`read_labels`].
/// Non-finite points are kept: callers count them and drop them with a warning.
pub fn read_cloud(path: &Path) -> Result<PointCloud> {
    let cloud = match Format::detect(path)? {
        Format::RawBin { columns } => crate::rawbin::read(path, columns)?,
        Format::KittiLabel => {
            return Err(Error::format(path, "this is a label file: give it with --labels next to its scan"));
        }
    };
    if cloud.is_empty() {
        return Err(Error::format(path, "no points in file"));
    }
    Ok(cloud)
}

/// Reads a separate label file (`.label` or Semantic3D `.labels`) for a cloud of `points` points.
pub fn read_labels(path: &Path, points: usize) -> Result<Vec<u32>> {
    let labels = match Format::detect(path)? {
        Format::KittiLabel => crate::kitti::read_label_file(path)?,
        other => return Err(Error::format(path, format!("not a label file ({})", other.name()))),
    };
    crate::kitti::check_label_count(path, labels.len(), points)?;
    Ok(labels)
}

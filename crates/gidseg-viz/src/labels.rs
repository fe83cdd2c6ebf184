//! Label input for pictures: raw label ids from a label file or a labelled cloud, checked against the
//! cloud's point count and mapped to training classes by a schema, every error naming its file.

use crate::error::{Error, Result};
use gidseg_io::{Format, LabelSchema};
use std::path::Path;

/// The raw label ids of `path` for a cloud of `points` points: a `.label` / `.labels` file, or a
/// cloud that carries labels (LAS classification, a PLY label property).
pub fn read_raw(path: &Path, points: usize) -> Result<Vec<u32>> {
    let format = Format::detect(path)?;
    let labels = if format.is_labels_only() {
        gidseg_io::read_labels(path, points)?
    } else {
        let cloud = gidseg_io::read_cloud(path)?;
        let labels = cloud.labels.ok_or_else(|| {
            Error::input(
                path,
                "the cloud holds no labels (a PLY needs a label, class, scalar_Classification or scalar_Label property)",
            )
        })?;
        gidseg_io::kitti::check_label_count(path, labels.len(), points)?;
        labels
    };
    Ok(labels)
}

/// The training class of every raw id ([`gidseg_io::schema::IGNORE`] for an ignored one); an id the
/// schema does not know is an error naming `path` and the point.
pub fn classes(schema: &LabelSchema, path: &Path, raw: &[u32]) -> Result<Vec<u16>> {
    Ok(schema.map_labels(path, raw)?)
}

/// Reads and maps in one go: [`read_raw`] then [`classes`].
pub fn read_classes(schema: &LabelSchema, path: &Path, points: usize) -> Result<Vec<u16>> {
    classes(schema, path, &read_raw(path, points)?)
}

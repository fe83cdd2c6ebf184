//! Raw little-endian float32 point records (KITTI `.bin` has 4 columns, nuScenes `.pcd.bin` has 5).
//!
//! Columns 0-2 are x, y, z; column 3, where present, is intensity; further columns (nuScenes' ring
//! index) are read past.

use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use std::io::Write;
use std::path::Path;

/// Reads a file of `columns` float32 values a point.
pub fn read(path: &Path, columns: usize) -> Result<PointCloud> {
    if columns < 3 {
        return Err(Error::format(path, format!("a raw point record needs at least 3 columns, got {columns}")));
    }
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode(path, &bytes, columns)
}

/// Decodes the bytes of a raw float32 file; `path` only names the source in errors.
pub fn decode(path: &Path, bytes: &[u8], columns: usize) -> Result<PointCloud> {
    let record = 4 * columns;
    if bytes.is_empty() {
        return Err(Error::format(path, "empty file: no points"));
    }
    if !bytes.len().is_multiple_of(record) {
        let whole = bytes.len() / record;
        return Err(Error::format(
            path,
            format!(
                "file size {} bytes is not a multiple of the {record}-byte record ({columns} float32 columns): \
                 the record starting at byte offset {} (point {whole}) is cut short",
                bytes.len(),
                whole * record
            ),
        ));
    }
    let n = bytes.len() / record;
    let mut cloud = PointCloud::with_capacity(n);
    for rec in bytes.chunks_exact(record) {
        let f = |c: usize| f32::from_le_bytes(rec[4 * c..4 * c + 4].try_into().unwrap());
        cloud.xyz.push([f(0), f(1), f(2)]);
        cloud.intensity.push(if columns > 3 { f(3) } else { 0.0 });
    }
    Ok(cloud)
}

/// Writes x, y, z, intensity and then `columns - 4` zero columns a point.
pub fn write(path: &Path, cloud: &PointCloud, columns: usize) -> Result<()> {
    if columns < 4 {
        return Err(Error::format(path, format!("writing raw records needs at least 4 columns, got {columns}")));
    }
    crate::write_atomic(path, |w| {
        for (p, i) in cloud.xyz.iter().zip(&cloud.intensity) {
            for v in [p[0], p[1], p[2], *i] {
                w.write_all(&v.to_le_bytes())?;
            }
            for _ in 4..columns {
                w.write_all(&0f32.to_le_bytes())?;
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PointCloud {
        PointCloud {
            origin: [0.0; 3],
            xyz: vec![[1.0, -2.0, 3.5], [0.25, 0.5, -0.75]],
            intensity: vec![0.1, 0.9],
            rgb: None,
            nir: None,
            returns: None,
            labels: None,
        }
    }

    #[test]
    fn round_trip_four_and_five_columns() {
        let dir = tempfile::tempdir().unwrap();
        for cols in [4, 5] {
            let p = dir.path().join(format!("s{cols}.bin"));
            write(&p, &sample(), cols).unwrap();
            assert_eq!(std::fs::metadata(&p).unwrap().len(), (2 * 4 * cols) as u64);
            assert_eq!(read(&p, cols).unwrap(), sample());
        }
    }

    #[test]
    fn truncated_record_names_offset() {
        let err = decode(Path::new("x.bin"), &[0u8; 4 * 4 + 6], 4).unwrap_err().to_string();
        assert!(err.contains("x.bin") && err.contains("byte offset 16"), "{err}");
        let err = decode(Path::new("e.bin"), &[], 4).unwrap_err().to_string();
        assert!(err.contains("empty"), "{err}");
    }

    proptest::proptest! {
        #[test]
        fn decode_never_panics(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..200), cols in 3usize..7) {
            let _ = decode(Path::new("fuzz.bin"), &bytes, cols);
        }
    }
}

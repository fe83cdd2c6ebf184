//! The SemanticKITTI layout: `sequences/NN/{velodyne/*.bin, labels/*.label, predictions/*.label,
//! poses.txt, calib.txt, times.txt}`.
//!
//! Poses are in the camera-0 frame; `calib.txt`'s `Tr` maps velodyne to camera 0, so a velodyne point
//! of scan i goes to the world frame by `inv(Tr) * P_i * Tr` ([`Sequence::scan_to_world`]).

use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use crate::transform::Transform;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

/// Reads a velodyne scan: float32 x, y, z, remission a point.
pub fn read_scan(path: &Path) -> Result<PointCloud> {
    crate::rawbin::read(path, 4)
}

/// Writes a velodyne scan (x, y, z, intensity as float32).
pub fn write_scan(path: &Path, cloud: &PointCloud) -> Result<()> {
    crate::rawbin::write(path, cloud, 4)
}

/// Reads a `.label` file: one little-endian uint32 a point.
pub fn read_label_file(path: &Path) -> Result<Vec<u32>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if bytes.is_empty() {
        return Err(Error::labels(path, "empty file: no labels"));
    }
    if !bytes.len().is_multiple_of(4) {
        return Err(Error::labels(
            path,
            format!(
                "file size {} bytes is not a multiple of 4 (uint32 labels): the label at byte offset {} is cut short",
                bytes.len(),
                bytes.len() / 4 * 4
            ),
        ));
    }
    Ok(bytes.chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().unwrap())).collect())
}

/// Writes a `.label` file atomically.
pub fn write_label_file(path: &Path, labels: &[u32]) -> Result<()> {
    crate::write_atomic(path, |w| {
        for l in labels {
            w.write_all(&l.to_le_bytes())?;
        }
        Ok(())
    })
}

/// C's `%.{precision}e` (`1.000000e+00`), the number format of KITTI's text files; Rust's `{:e}`
/// writes `1.000000e0`, which strict readers of the layout reject.
pub fn format_c_exp(v: f64, precision: usize) -> String {
    let s = format!("{v:.precision$e}");
    match s.split_once('e') {
        Some((mantissa, exp)) => {
            let (sign, digits) = exp.strip_prefix('-').map_or(("+", exp), |d| ("-", d));
            format!("{mantissa}e{sign}{digits:0>2}")
        }
        None => s, // inf / NaN
    }
}

fn parse_floats(path: &Path, line_no: usize, text: &str, want: usize) -> Result<Vec<f64>> {
    let vals: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| Error::format(path, format!("line {line_no}: {e}")))?;
    if vals.len() != want {
        return Err(Error::format(path, format!("line {line_no}: expected {want} numbers, found {}", vals.len())));
    }
    Ok(vals)
}

/// Reads `poses.txt`: one 3x4 row-major matrix a line (camera-0 frame of each scan in the world).
pub fn read_poses(path: &Path) -> Result<Vec<Transform>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut poses = Vec::new();
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|e| Error::io(path, e))?;
        if line.trim().is_empty() {
            continue;
        }
        let v = parse_floats(path, i + 1, &line, 12)?;
        poses.push(Transform::from_row_major(&v.try_into().unwrap()));
    }
    if poses.is_empty() {
        return Err(Error::format(path, "no poses in file"));
    }
    Ok(poses)
}

pub fn write_poses(path: &Path, poses: &[Transform]) -> Result<()> {
    crate::write_atomic(path, |w| {
        for p in poses {
            let line: Vec<String> = p.to_row_major().iter().map(|&v| format_c_exp(v, 6)).collect();
            writeln!(w, "{}", line.join(" "))?;
        }
        Ok(())
    })
}

/// `calib.txt`: the projection matrices P0..P3 and `Tr` (velodyne -> camera 0).
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Named 3x4 matrices in file order (P0, P1, P2, P3, Tr, ...).
    pub entries: Vec<(String, [f64; 12])>,
}

impl Calibration {
    /// KITTI odometry's calibration of sequences 00-02 (the fixture's), for data made here.
    pub fn kitti_default() -> Self {
        let p0 = [718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0];
        let p1 = [718.856, 0.0, 607.1928, -386.1448, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0];
        let p2 = [718.856, 0.0, 607.1928, 45.38225, 0.0, 718.856, 185.2157, -0.1130887, 0.0, 0.0, 1.0, 0.003779761];
        let p3 = [718.856, 0.0, 607.1928, -337.2877, 0.0, 718.856, 185.2157, 2.369057, 0.0, 0.0, 1.0, 0.004915215];
        let tr = [
            4.276802385584e-04,
            -9.999672484946e-01,
            -8.084491683471e-03,
            -1.198459927713e-02,
            -7.210626507497e-03,
            8.081198471645e-03,
            -9.999413164504e-01,
            -5.403984729748e-02,
            9.999738645903e-01,
            4.859485810390e-04,
            -7.206933692422e-03,
            -2.921968648686e-01,
        ];
        Calibration {
            entries: vec![
                ("P0".into(), p0),
                ("P1".into(), p1),
                ("P2".into(), p2),
                ("P3".into(), p3),
                ("Tr".into(), tr),
            ],
        }
    }

    /// The velodyne -> camera-0 transform.
    pub fn tr(&self) -> Option<Transform> {
        self.entries.iter().find(|(k, _)| k == "Tr").map(|(_, v)| Transform::from_row_major(v))
    }
}

pub fn read_calib(path: &Path) -> Result<Calibration> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut entries = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let (key, rest) = line
            .split_once(':')
            .ok_or_else(|| Error::format(path, format!("line {}: expected `NAME: v1 ... v12`", i + 1)))?;
        let v = parse_floats(path, i + 1, rest, 12)?;
        entries.push((key.trim().to_string(), v.try_into().unwrap()));
    }
    let calib = Calibration { entries };
    if calib.tr().is_none() {
        return Err(Error::format(path, "no `Tr` entry (velodyne -> camera 0)"));
    }
    Ok(calib)
}

pub fn write_calib(path: &Path, calib: &Calibration) -> Result<()> {
    crate::write_atomic(path, |w| {
        for (k, v) in &calib.entries {
            let vals: Vec<String> = v.iter().map(|&x| format_c_exp(x, 12)).collect();
            writeln!(w, "{k}: {}", vals.join(" "))?;
        }
        Ok(())
    })
}

pub fn read_times(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| l.trim().parse::<f64>().map_err(|e| Error::format(path, format!("line {}: {e}", i + 1))))
        .collect()
}

pub fn write_times(path: &Path, times: &[f64]) -> Result<()> {
    crate::write_atomic(path, |w| {
        for t in times {
            writeln!(w, "{}", format_c_exp(*t, 6))?;
        }
        Ok(())
    })
}

/// The sequences of a SemanticKITTI root (`ROOT/sequences/NN`) that hold a `folder` (`velodyne`,
/// `labels`), by name.
pub fn sequence_ids(root: &Path, folder: &str) -> Result<Vec<String>> {
    let dir = root.join("sequences");
    let mut ids: Vec<String> = std::fs::read_dir(&dir)
        .map_err(|e| Error::io(&dir, e))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join(folder).is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    ids.sort();
    Ok(ids)
}

/// One sequence folder of a SemanticKITTI-style dataset: `ROOT/sequences/NN/`.
#[derive(Debug, Clone)]
pub struct Sequence {
    pub root: PathBuf,
    pub id: String,
}

impl Sequence {
    pub fn new(root: impl Into<PathBuf>, id: impl Into<String>) -> Self {
        Sequence { root: root.into(), id: id.into() }
    }

    pub fn dir(&self) -> PathBuf {
        self.root.join("sequences").join(&self.id)
    }
    pub fn scan_path(&self, scan: &str) -> PathBuf {
        self.dir().join("velodyne").join(format!("{scan}.bin"))
    }
    pub fn label_path(&self, scan: &str) -> PathBuf {
        self.dir().join("labels").join(format!("{scan}.label"))
    }
    /// Where predictions go so that the official `evaluate_semantics.py` finds them.
    pub fn prediction_path(&self, scan: &str) -> PathBuf {
        self.dir().join("predictions").join(format!("{scan}.label"))
    }
    pub fn poses_path(&self) -> PathBuf {
        self.dir().join("poses.txt")
    }
    pub fn calib_path(&self) -> PathBuf {
        self.dir().join("calib.txt")
    }
    pub fn times_path(&self) -> PathBuf {
        self.dir().join("times.txt")
    }

    /// Scan names (`000000`, ...) found in `velodyne/`, sorted.
    pub fn scan_names(&self) -> Result<Vec<String>> {
        let dir = self.dir().join("velodyne");
        let mut names: Vec<String> = std::fs::read_dir(&dir)
            .map_err(|e| Error::io(&dir, e))?
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                name.strip_suffix(".bin").map(str::to_string)
            })
            .collect();
        names.sort();
        Ok(names)
    }

    /// Reads a scan and, where its `.label` exists, its labels; a count mismatch is an error.
    pub fn read_scan_with_labels(&self, scan: &str) -> Result<PointCloud> {
        let mut cloud = read_scan(&self.scan_path(scan))?;
        let lp = self.label_path(scan);
        if lp.exists() {
            let labels = read_label_file(&lp)?;
            check_label_count(&lp, labels.len(), cloud.len())?;
            cloud.labels = Some(labels);
        }
        Ok(cloud)
    }

    /// The velodyne -> world transform of every scan: `inv(Tr) * P_i * Tr`.
    pub fn scan_to_world(&self) -> Result<Vec<Transform>> {
        let calib_path = self.calib_path();
        let tr = read_calib(&calib_path)?.tr().expect("read_calib checks Tr");
        let tr_inv = tr.inverse().ok_or_else(|| Error::format(&calib_path, "Tr is not invertible"))?;
        Ok(read_poses(&self.poses_path())?.iter().map(|p| tr_inv.compose(p).compose(&tr)).collect())
    }
}

/// The shared check that a label file has one label a point.
pub fn check_label_count(label_path: &Path, labels: usize, points: usize) -> Result<()> {
    if labels != points {
        return Err(Error::labels(label_path, format!("{labels} labels for a scan of {points} points")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let seq = Sequence::new(dir.path(), "07");
        let cloud = PointCloud {
            origin: [0.0; 3],
            xyz: vec![[1.0, 2.0, 3.0], [-4.0, 5.5, 0.25]],
            intensity: vec![0.5, 0.0],
            labels: Some(vec![crate::pack_label(10, 3), 40]),
            ..Default::default()
        };
        write_scan(&seq.scan_path("000000"), &cloud).unwrap();
        write_label_file(&seq.label_path("000000"), cloud.labels.as_ref().unwrap()).unwrap();
        let poses = vec![Transform::IDENTITY, Transform::from_yaw_translation(0.1, [1.0, 0.0, 0.5])];
        write_poses(&seq.poses_path(), &poses).unwrap();
        write_calib(&seq.calib_path(), &Calibration::kitti_default()).unwrap();
        write_times(&seq.times_path(), &[0.0, 0.1]).unwrap();

        assert_eq!(seq.scan_names().unwrap(), vec!["000000"]);
        assert_eq!(seq.read_scan_with_labels("000000").unwrap(), cloud);
        let back = read_poses(&seq.poses_path()).unwrap();
        for (a, b) in back.iter().zip(&poses) {
            for (x, y) in a.to_row_major().iter().zip(b.to_row_major()) {
                assert!((x - y).abs() < 1e-6);
            }
        }
        assert_eq!(read_calib(&seq.calib_path()).unwrap(), Calibration::kitti_default());
        assert_eq!(read_times(&seq.times_path()).unwrap(), vec![0.0, 0.1]);
        // With identity Tr handling, scan 0's world transform is identity.
        let w = seq.scan_to_world().unwrap();
        let p = w[0].apply([1.0, 2.0, 3.0]);
        assert!((p[0] - 1.0).abs() < 1e-9 && (p[2] - 3.0).abs() < 1e-9);
    }

    #[test]
    fn numbers_are_written_as_kitti_writes_them() {
        assert_eq!(format_c_exp(1.0, 6), "1.000000e+00");
        assert_eq!(format_c_exp(-2.0669e-3, 6), "-2.066900e-03");
        assert_eq!(format_c_exp(0.0, 6), "0.000000e+00");
        assert_eq!(format_c_exp(4.5e102, 2), "4.50e+102");
    }

    #[test]
    fn label_count_mismatch_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let seq = Sequence::new(dir.path(), "00");
        let cloud = PointCloud { xyz: vec![[0.0; 3]; 3], intensity: vec![0.0; 3], ..Default::default() };
        write_scan(&seq.scan_path("000001"), &cloud).unwrap();
        write_label_file(&seq.label_path("000001"), &[1, 2]).unwrap();
        let err = seq.read_scan_with_labels("000001").unwrap_err().to_string();
        assert!(err.contains("000001.label") && err.contains("2 labels for a scan of 3 points"), "{err}");
    }

    proptest::proptest! {
        #[test]
        fn calib_and_poses_parsers_never_panic(text in "[-0-9a-zA-Z.: e\n]{0,300}") {
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("calib.txt");
            std::fs::write(&p, &text).unwrap();
            let _ = read_calib(&p);
            let _ = read_poses(&p);
            let _ = read_times(&p);
        }
    }
}

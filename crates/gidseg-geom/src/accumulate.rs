//! Local maps: scans t-w..t+w moved into scan t's frame with the poses and cropped to a circle, or
//! sub-map tiles of a pose-less cloud.
//!
//! A SemanticKITTI scan's local map ([`accumulate_scans`]) holds scan t's own points first (so that
//! the first `center_points` points of the map are scan t, in file order) and then those of its
//! neighbours t-w..t+w (clamped to the sequence), each moved by `inv(T_t) * T_k`, with `T_k` the
//! velodyne -> world transform of scan k ([`gidseg_io::kitti::Sequence::scan_to_world`]). Poses are
//! looked up by the scan's number (`000123` -> line 123 of `poses.txt`). The crop to the xy circle
//! around scan t's sensor ([`crop_xy`]) then applies to the whole map. Datasets without poses
//! (Semantic3D, LAS, PLY) are cut into sub-map tiles instead ([`tile_submaps`]).

use crate::error::{Error, Result};
use gidseg_io::kitti::Sequence;
use gidseg_io::{PointCloud, Transform};
use std::path::PathBuf;

/// Points kept by a crop, with the index each had in its source.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Cropped {
    pub xyz: Vec<[f32; 3]>,
    pub intensity: Vec<f32>,
    pub index: Vec<u32>,
}

/// Keeps the points with `x^2 + y^2 < radius^2` (around the sensor at the origin) and finite z.
pub fn crop_xy(xyz: &[[f32; 3]], intensity: &[f32], radius: f32) -> Cropped {
    let r2 = radius * radius;
    let n = xyz.len().min(intensity.len());
    let mut out =
        Cropped { xyz: Vec::with_capacity(n), intensity: Vec::with_capacity(n), index: Vec::with_capacity(n) };
    // Every point written to the next free slot, which is taken only where the point is kept: no
    // branch on the data, and no capacity check a point (the spare capacity holds all n).
    let (ox, oi, on) =
        (out.xyz.spare_capacity_mut(), out.intensity.spare_capacity_mut(), out.index.spare_capacity_mut());
    let mut m = 0;
    for (i, (p, &v)) in xyz[..n].iter().zip(&intensity[..n]).enumerate() {
        ox[m].write(*p);
        oi[m].write(v);
        on[m].write(i as u32);
        m += (p[0] * p[0] + p[1] * p[1] < r2 && p[2].is_finite()) as usize;
    }
    // SAFETY: slots 0..m were written (m <= n = the capacity of each).
    unsafe {
        out.xyz.set_len(m);
        out.intensity.set_len(m);
        out.index.set_len(m);
    }
    out
}

/// A local map: points in the frame of its centre scan, the centre scan's own points first.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Accumulated {
    /// Raw labels (as the files store them) where the centre scan has a label file; neighbours
    /// without one contribute label 0 (unlabelled).
    pub cloud: PointCloud,
    /// The first `center_points` points are the centre scan's, in file order.
    pub center_points: usize,
    /// Names of the scans in the map, centre first, and how many points each brought (in order).
    pub scans: Vec<String>,
    pub scan_points: Vec<usize>,
    /// Every file the map was read from (scans, labels, poses, calibration).
    pub sources: Vec<PathBuf>,
}

/// The scan numbers of the window around `t` of a sequence of `n` scans.
pub fn window(t: usize, w: usize, n: usize) -> std::ops::Range<usize> {
    t.saturating_sub(w)..(t + w + 1).min(n)
}

/// The pose index of a scan name (`000123` -> 123).
fn scan_number(seq: &Sequence, name: &str) -> Result<usize> {
    name.parse::<usize>()
        .map_err(|_| Error::input(seq.scan_path(name), "scan name is not a number: cannot find its pose in poses.txt"))
}

/// Scan `names[t]` of `seq` with its neighbours within `w` moved into its frame. `to_world` holds
/// every scan's velodyne -> world transform (needed only when `w > 0`).
pub fn accumulate_scans(
    seq: &Sequence,
    names: &[String],
    t: usize,
    w: usize,
    to_world: Option<&[Transform]>,
) -> Result<Accumulated> {
    let center = &names[t];
    let mut map = Accumulated { cloud: seq.read_scan_with_labels(center)?, ..Default::default() };
    map.center_points = map.cloud.len();
    map.scans.push(center.clone());
    map.scan_points.push(map.center_points);
    map.sources.push(seq.scan_path(center));
    if map.cloud.labels.is_some() {
        map.sources.push(seq.label_path(center));
    }
    let range = window(t, w, names.len());
    if range.len() <= 1 {
        return Ok(map);
    }
    let poses = to_world.ok_or_else(|| Error::input(seq.poses_path(), "accumulating scans needs poses"))?;
    let pose = |name: &str| -> Result<Transform> {
        let i = scan_number(seq, name)?;
        poses.get(i).copied().ok_or_else(|| {
            Error::input(seq.poses_path(), format!("no pose for scan {name}: the file holds {} poses", poses.len()))
        })
    };
    let center_inv = pose(center)?
        .inverse()
        .ok_or_else(|| Error::input(seq.poses_path(), format!("the pose of scan {center} is not invertible")))?;
    map.sources.push(seq.poses_path());
    map.sources.push(seq.calib_path());
    for k in range.filter(|&k| k != t) {
        let name = &names[k];
        let scan = seq.read_scan_with_labels(name)?;
        let rel = center_inv.compose(&pose(name)?);
        map.cloud.xyz.extend(scan.xyz.iter().map(|&p| rel.apply_f32(p)));
        map.cloud.intensity.extend_from_slice(&scan.intensity);
        if let Some(labels) = &mut map.cloud.labels {
            match &scan.labels {
                Some(l) => labels.extend_from_slice(l),
                None => labels.resize(labels.len() + scan.len(), 0),
            }
        }
        map.sources.push(seq.scan_path(name));
        if scan.labels.is_some() {
            map.sources.push(seq.label_path(name));
        }
        map.scans.push(name.clone());
        map.scan_points.push(scan.len());
    }
    Ok(map)
}

/// One sub-map tile of a pose-less cloud: the indices of its points in the cloud.
#[derive(Debug, Clone, PartialEq)]
pub struct Tile {
    /// Integer tile coordinates, `floor(p / size)` per axis.
    pub key: [i32; 3],
    pub points: Vec<u32>,
}

impl Tile {
    /// A file-name-friendly id, `x_y_z` of the tile coordinates.
    pub fn id(&self) -> String {
        format!("{}_{}_{}", self.key[0], self.key[1], self.key[2])
    }

    /// The xy centre of the tile: the tile's points are moved by `-centre` (z unchanged) so that
    /// the network sees sensor-scale coordinates, as for a scan.
    pub fn center(&self, size: [f32; 3]) -> [f32; 3] {
        [(self.key[0] as f32 + 0.5) * size[0], (self.key[1] as f32 + 0.5) * size[1], 0.0]
    }
}

/// Cuts a cloud into tiles of `size` metres (the paper's 40 x 40 x 10 m for Semantic3D); every
/// finite point lies in exactly one tile, tiles come in key order, empty tiles are left out.
pub fn tile_submaps(xyz: &[[f32; 3]], size: [f32; 3]) -> Vec<Tile> {
    let mut keyed: Vec<([i32; 3], u32)> = xyz
        .iter()
        .enumerate()
        .filter(|(_, p)| p.iter().all(|c| c.is_finite()))
        .map(|(i, p)| {
            let k: [i32; 3] =
                std::array::from_fn(|a| (p[a] / size[a]).floor().clamp(i32::MIN as f32, i32::MAX as f32) as i32);
            (k, i as u32)
        })
        .collect();
    keyed.sort_unstable();
    let mut tiles: Vec<Tile> = Vec::new();
    for (k, i) in keyed {
        match tiles.last_mut() {
            Some(t) if t.key == k => t.points.push(i),
            _ => tiles.push(Tile { key: k, points: vec![i] }),
        }
    }
    tiles
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_clamp_to_the_sequence() {
        assert_eq!(window(0, 2, 3), 0..3);
        assert_eq!(window(2, 1, 3), 1..3);
        assert_eq!(window(5, 0, 10), 5..6);
    }

    #[test]
    fn crop_keeps_the_circle_and_finite_points() {
        let xyz = [[1.0, 1.0, 0.0], [30.0, 0.0, 0.0], [0.0, 29.9, 1.0], [0.0, 0.0, f32::NAN], [f32::NAN, 0.0, 0.0]];
        let c = crop_xy(&xyz, &[0.1, 0.2, 0.3, 0.4, 0.5], 30.0);
        assert_eq!(c.index, vec![0, 2]);
        assert_eq!(c.intensity, vec![0.1, 0.3]);
    }

    #[test]
    fn tiles_partition_the_finite_points() {
        let xyz = [
            [1.0, 1.0, 1.0],
            [41.0, 1.0, 1.0],
            [-1.0, 1.0, 1.0],
            [2.0, 3.0, 4.0],
            [f32::NAN, 0.0, 0.0],
            [1.0, 1.0, 12.0],
        ];
        let tiles = tile_submaps(&xyz, [40.0, 40.0, 10.0]);
        let keys: Vec<[i32; 3]> = tiles.iter().map(|t| t.key).collect();
        assert_eq!(keys, vec![[-1, 0, 0], [0, 0, 0], [0, 0, 1], [1, 0, 0]]);
        assert_eq!(tiles[1].points, vec![0, 3]);
        assert_eq!(tiles.iter().map(|t| t.points.len()).sum::<usize>(), 5);
        assert_eq!(tiles[1].id(), "0_0_0");
        assert_eq!(tiles[3].center([40.0, 40.0, 10.0]), [60.0, 20.0, 0.0]);
    }
}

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
    let n = xyz.len().min(intensity.len());
    let mut out =
        Cropped { xyz: Vec::with_capacity(n), intensity: Vec::with_capacity(n), index: Vec::with_capacity(n) };
    let m = crop_into(&xyz[..n], &intensity[..n], radius * radius, &mut out);
    // SAFETY: crop_into wrote slots 0..m of each (m <= n = the capacity of each).
    unsafe {
        out.xyz.set_len(m);
        out.intensity.set_len(m);
        out.index.set_len(m);
    }
    out
}

/// Points kept by [`crop_xy`] a block of [`CROP_BLOCK`]: a scan's points come ring by ring, and the
/// points outside the circle come in long runs (the far parts of a ring), so most blocks are kept
/// or dropped whole, and a whole block is one copy instead of a slot a point.
const CROP_BLOCK: usize = 8;

widest! {
    /// The crop's kept points written to the front of `out`'s spare capacity (which holds all of
    /// `xyz`); returns how many.
    fn crop_into(xyz: &[[f32; 3]], intensity: &[f32], r2: f32, out: &mut Cropped) -> usize {
        let n = xyz.len();
        let (ox, oi, on) =
            (out.xyz.spare_capacity_mut(), out.intensity.spare_capacity_mut(), out.index.spare_capacity_mut());
        let mut m = 0;
        let mut i = 0;
        while i + CROP_BLOCK <= n {
            let block: &[[f32; 3]; CROP_BLOCK] = xyz[i..i + CROP_BLOCK].try_into().expect("a whole block");
            let kept = block.iter().fold(0usize, |c, p| c + in_crop(p, r2) as usize);
            if kept == CROP_BLOCK {
                // m <= i, so the block's slots m..m + CROP_BLOCK lie within the spare capacity (n).
                ox[m..m + CROP_BLOCK].iter_mut().zip(block).for_each(|(o, p)| _ = o.write(*p));
                oi[m..m + CROP_BLOCK].iter_mut().zip(&intensity[i..i + CROP_BLOCK]).for_each(|(o, v)| _ = o.write(*v));
                on[m..m + CROP_BLOCK].iter_mut().zip(i as u32..).for_each(|(o, j)| _ = o.write(j));
                m += CROP_BLOCK;
            } else if kept > 0 {
                m = crop_points(block, &intensity[i..i + CROP_BLOCK], i, r2, (&mut *ox, &mut *oi, &mut *on), m);
            }
            i += CROP_BLOCK;
        }
        crop_points(&xyz[i..], &intensity[i..], i, r2, (ox, oi, on), m)
    }
}

type CropSlots<'a> = (
    &'a mut [std::mem::MaybeUninit<[f32; 3]>],
    &'a mut [std::mem::MaybeUninit<f32>],
    &'a mut [std::mem::MaybeUninit<u32>],
);

/// The kept points of `xyz` (numbered from `first`) into the slots from `m` on; returns the next
/// free slot. Every point is written to the next free slot, which is taken only where the point is
/// kept: no branch on the data.
#[inline(always)]
fn crop_points(
    xyz: &[[f32; 3]],
    intensity: &[f32],
    first: usize,
    r2: f32,
    (ox, oi, on): CropSlots,
    mut m: usize,
) -> usize {
    for (i, (p, &v)) in xyz.iter().zip(intensity).enumerate() {
        ox[m].write(*p);
        oi[m].write(v);
        on[m].write((first + i) as u32);
        m += in_crop(p, r2) as usize;
    }
    m
}

/// The crop's rule, `x^2 + y^2 < r2` and a finite z: plain compares and-ed without short circuits
/// (no branch a point).
#[inline(always)]
fn in_crop(p: &[f32; 3], r2: f32) -> bool {
    (p[0] * p[0] + p[1] * p[1] < r2) & p[2].is_finite()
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
        // An attribute stays only where every scan of the map has it.
        fn extend<T: Copy>(acc: &mut Option<Vec<T>>, more: &Option<Vec<T>>) {
            match (acc.as_mut(), more) {
                (Some(a), Some(m)) => a.extend_from_slice(m),
                _ => *acc = None,
            }
        }
        extend(&mut map.cloud.rgb, &scan.rgb);
        extend(&mut map.cloud.nir, &scan.nir);
        extend(&mut map.cloud.returns, &scan.returns);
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
    /// Integer tile coordinates, `floor(p / size)` per axis (for windows, of their xy start in
    /// half sizes).
    pub key: [i32; 3],
    pub points: Vec<u32>,
    /// The xy centre of the tile (z 0): its points are moved by minus it so that the network sees
    /// sensor-scale coordinates, as for a scan.
    pub center: [f32; 3],
}

impl Tile {
    /// A file-name-friendly id, `x_y_z` of the tile coordinates.
    pub fn id(&self) -> String {
        format!("{}_{}_{}", self.key[0], self.key[1], self.key[2])
    }
}

/// Points grouped by integer key, in key order; `center` gives a key's tile centre.
fn group(mut keyed: Vec<([i32; 3], u32)>, center: impl Fn([i32; 3]) -> [f32; 3]) -> Vec<Tile> {
    keyed.sort_unstable();
    let mut tiles: Vec<Tile> = Vec::new();
    for (k, i) in keyed {
        match tiles.last_mut() {
            Some(t) if t.key == k => t.points.push(i),
            _ => tiles.push(Tile { key: k, points: vec![i], center: center(k) }),
        }
    }
    tiles
}

fn cell(v: f32, size: f32) -> i32 {
    (v / size).floor().clamp(i32::MIN as f32, i32::MAX as f32) as i32
}

/// Windows of `size` metres at a stride of half their xy size (z cut as [`tile_submaps`] cuts it):
/// every finite point lies in four windows, and in one of them at least a quarter of the size from
/// its xy border, so that a prediction voting across them (weighted by that distance) has no seam
/// where [`tile_submaps`] has its borders. Key `k` of an axis covers `[k, k + 2) * size / 2`.
pub fn tile_windows(xyz: &[[f32; 3]], size: [f32; 3]) -> Vec<Tile> {
    let half = [size[0] / 2.0, size[1] / 2.0];
    let mut keyed = Vec::with_capacity(xyz.len() * 4);
    for (i, p) in xyz.iter().enumerate().filter(|(_, p)| p.iter().all(|c| c.is_finite())) {
        let (fx, fy, z) = (cell(p[0], half[0]), cell(p[1], half[1]), cell(p[2], size[2]));
        for kx in [fx.saturating_sub(1), fx] {
            for ky in [fy.saturating_sub(1), fy] {
                keyed.push(([kx, ky, z], i as u32));
            }
        }
    }
    group(keyed, |k| [k[0] as f32 * half[0] + half[0], k[1] as f32 * half[1] + half[1], 0.0])
}

/// Cuts a cloud into tiles of `size` metres (the paper's 40 x 40 x 10 m for Semantic3D); every
/// finite point lies in exactly one tile, tiles come in key order, empty tiles are left out.
pub fn tile_submaps(xyz: &[[f32; 3]], size: [f32; 3]) -> Vec<Tile> {
    let keyed: Vec<([i32; 3], u32)> = xyz
        .iter()
        .enumerate()
        .filter(|(_, p)| p.iter().all(|c| c.is_finite()))
        .map(|(i, p)| (std::array::from_fn(|a| cell(p[a], size[a])), i as u32))
        .collect();
    group(keyed, |k| [(k[0] as f32 + 0.5) * size[0], (k[1] as f32 + 0.5) * size[1], 0.0])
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
    fn crop_by_blocks_equals_the_point_by_point_rule() {
        // Runs kept and dropped whole, blocks cut across, and stray NaNs: every path of crop_into.
        let mut next = crate::testing::uniform(7);
        let xyz: Vec<[f32; 3]> = (0..1003)
            .map(|i| {
                let r = if (i / 37) % 3 == 0 { 45.0 * next() } else { 29.0 * next() };
                let z = if i % 211 == 5 { f32::NAN } else { next() };
                [r, 0.3 * next(), z]
            })
            .collect();
        let intensity: Vec<f32> = (0..xyz.len()).map(|i| i as f32).collect();
        let c = crop_xy(&xyz, &intensity, 30.0);
        let expect: Vec<u32> = (0..xyz.len() as u32)
            .filter(|&i| {
                let p = xyz[i as usize];
                p[0] * p[0] + p[1] * p[1] < 900.0 && p[2].is_finite()
            })
            .collect();
        assert!(expect.len() > 300 && expect.len() < 900, "{} kept", expect.len());
        assert_eq!(c.index, expect);
        assert!(c.index.iter().zip(&c.xyz).all(|(&i, p)| p == &xyz[i as usize]));
        assert!(c.index.iter().zip(&c.intensity).all(|(&i, &v)| v == i as f32));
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
        assert_eq!(tiles[3].center, [60.0, 20.0, 0.0]);
    }

    #[test]
    fn windows_hold_every_point_four_times_once_a_quarter_from_their_border() {
        let size = [40.0f32, 40.0, 10.0];
        // Points on a grid across several windows, borders of the tiles among them, and a NaN.
        let mut xyz: Vec<[f32; 3]> = Vec::new();
        for i in -50..=50 {
            for j in -30..=30 {
                xyz.push([i as f32 * 1.7 + 0.05, j as f32 * 2.3 - 0.4, (i + j) as f32 * 0.3]);
            }
        }
        xyz.push([f32::NAN, 0.0, 0.0]);
        let windows = tile_windows(&xyz, size);
        let mut seen = vec![0usize; xyz.len()];
        let mut best = vec![f32::NEG_INFINITY; xyz.len()];
        for w in &windows {
            for &i in &w.points {
                let p = xyz[i as usize];
                let margin = (20.0 - (p[0] - w.center[0]).abs()).min(20.0 - (p[1] - w.center[1]).abs());
                assert!(margin >= 0.0, "point {i} {p:?} outside window {:?} centred at {:?}", w.key, w.center);
                seen[i as usize] += 1;
                best[i as usize] = best[i as usize].max(margin);
            }
        }
        let last = xyz.len() - 1;
        assert_eq!(seen[last], 0, "a non-finite point is in no window");
        assert!(seen[..last].iter().all(|&n| n == 4), "every point in four windows");
        // Every point is at least a quarter of the window's size (10 m) from some window's border.
        let worst = best[..last].iter().copied().fold(f32::INFINITY, f32::min);
        assert!(worst >= 10.0 - 1e-3, "a point only {worst} m inside its best window");
    }
}

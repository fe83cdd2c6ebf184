//! `VoxelGrid`: points binned into cubes of one size, in linear time, with per-voxel centroids.
//!
//! The one voxel implementation, used for the dense (0.1 m) and the global (0.2 m) clouds. A point p
//! falls into voxel `floor(p * (1 / size))` per axis (f32). The integer cell coordinates are packed
//! into one key (x most significant, then y, then z). Consecutive points with the same key are first
//! merged into runs (a scan's points come ring by ring, so neighbours in the file are neighbours in
//! space and a 0.1 m voxel's points mostly arrive together), the runs are radix sorted by key
//! ([`crate::radix`]; twice as fast as a hash map, see `benches/kernels.rs`), and each group of equal keys is
//! a voxel. Voxels are therefore numbered in key order, independent of the input's point order.
//! Per voxel: the centroid of its points' xyz (summed in f64), [`VoxelGrid::mean`] of any per-point
//! value (intensity), [`VoxelGrid::majority`] of labels, and the point -> voxel map.
//!
//! A dense grid made for a global one ([`VoxelGrid::new_grouped`], [`VoxelGrid::nested`]) orders its
//! voxels by the global cell first (x-major) and by the sub-cell within it second, so that every
//! global voxel is a contiguous range of dense voxels and [`VoxelGrid::coarsen`] merges them in one
//! pass without sorting again. Every pass is free of data-dependent branches: run sums and voxel
//! sums are running sums restarted at each new key.

use crate::error::{Error, Result};
use gidseg_io::schema::IGNORE;

#[derive(Debug, Clone, Default, PartialEq)]
pub struct VoxelGrid {
    /// Edge length of a voxel, metres.
    pub size: f32,
    /// Centroid of each voxel's points.
    pub centroids: Vec<[f32; 3]>,
    /// Mean intensity of each voxel's points (empty when built without intensity).
    pub intensity: Vec<f32>,
    /// Points in each voxel.
    pub counts: Vec<u32>,
    /// `point_voxel[i]`: the voxel holding input point i.
    pub point_voxel: Vec<u32>,
    /// Integer cell of each voxel, `floor(p * (1 / size))` per axis.
    pub cells: Vec<[i32; 3]>,
    /// Voxels are ordered by their cell shifted right by this many bits (the cells of a grid
    /// `2^group_shift` times coarser) first; 0 for plain key order.
    pub group_shift: u32,
}

/// Temporaries of [`VoxelGrid::new`], kept per thread so that a run over many scans does not hand
/// megabytes back to the allocator (and take page faults for them again) for every scan.
#[derive(Default)]
struct Scratch {
    keys: Vec<u64>,
    point_run: Vec<u32>,
    run_key: Vec<u64>,
    run_count: Vec<u32>,
    run_sum: Vec<[f64; 4]>,
    run_voxel: Vec<u32>,
    voxel_sum: Vec<[f64; 4]>,
    voxel_key: Vec<u64>,
    packed: Vec<u64>,
    packed_buf: Vec<u64>,
    wide: Vec<u128>,
    wide_buf: Vec<u128>,
    coarse_sum: Vec<[f64; 5]>,
    coarse_cell: Vec<[i32; 3]>,
    fine_to_coarse: Vec<u32>,
}

/// Grows `v` to at least `n` elements without touching the ones it has: for buffers whose every
/// slot is written before it is read.
fn grow<T: Copy + Default>(v: &mut Vec<T>, n: usize) {
    if v.len() < n {
        v.resize(n, T::default());
    }
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// `floor(x)` as an integer without a libm call (x86-64's baseline has no SSE4.1 `roundps`).
///
/// # Safety
/// `x` must be finite and within the i32 range.
#[inline(always)]
unsafe fn floor_i32(x: f32) -> i32 {
    // SAFETY: the caller guarantees a finite x within the i32 range.
    let t = unsafe { x.to_int_unchecked::<i32>() };
    t - ((t as f32) > x) as i32
}

widest! {
    /// Axis-aligned bounds of points, `None` when a coordinate is not finite (then `first_bad` names
    /// it). Vectorisable: eight points (twenty-four lanes, three vectors of eight) a step; the
    /// finiteness test is one compare a lane, `|v| < inf` (false for NaN too).
    pub(crate) fn bounds(xyz: &[[f32; 3]]) -> Option<([f32; 3], [f32; 3])> {
        const W: usize = 24;
        let flat = xyz.as_flattened();
        let mut lo = [f32::INFINITY; W];
        let mut hi = [f32::NEG_INFINITY; W];
        let mut finite = [true; W];
        let chunks = flat.chunks_exact(W);
        let rest = chunks.remainder();
        for c in chunks {
            for j in 0..W {
                let v = c[j];
                lo[j] = if v < lo[j] { v } else { lo[j] };
                hi[j] = if v > hi[j] { v } else { hi[j] };
                finite[j] &= v.abs() < f32::INFINITY;
            }
        }
        for (j, &v) in rest.iter().enumerate() {
            lo[j] = if v < lo[j] { v } else { lo[j] };
            hi[j] = if v > hi[j] { v } else { hi[j] };
            finite[j] &= v.abs() < f32::INFINITY;
        }
        if !finite.iter().all(|&f| f) {
            return None;
        }
        let mut l = [f32::INFINITY; 3];
        let mut h = [f32::NEG_INFINITY; 3];
        for j in 0..W {
            l[j % 3] = l[j % 3].min(lo[j]);
            h[j % 3] = h[j % 3].max(hi[j]);
        }
        Some((l, h))
    }
}

/// The first point with a non-finite coordinate, as an error.
pub(crate) fn first_bad(xyz: &[[f32; 3]]) -> Error {
    let i = xyz.iter().position(|p| !p.iter().all(|c| c.is_finite())).unwrap_or(0);
    Error::input("", format!("point {i} has a non-finite coordinate {:?}", xyz.get(i)))
}

/// Per-axis integer bounds of the cells the points fall into, and the key layout: the lowest cell
/// (rounded down to a multiple of `2^shift`), then per axis the bits of the group cell
/// (`(cell - min) >> shift`); the key is the group cells packed x-major followed by the `shift` low
/// bits of x, y and z.
struct CellBounds {
    min: [i32; 3],
    bits: [u32; 3],
    shift: u32,
}

impl CellBounds {
    fn key_bits(&self) -> u32 {
        self.bits.iter().sum::<u32>() + 3 * self.shift
    }

    /// The key of a cell given relative to `min` (every axis non-negative).
    #[inline(always)]
    fn key(&self, c: [u32; 3]) -> u64 {
        let (s, m) = (self.shift, (1u32 << self.shift) - 1);
        let g = |a: usize| (c[a] >> s) as u64;
        let group = (((g(0) << self.bits[1]) | g(1)) << self.bits[2]) | g(2);
        let low = (((c[0] & m) as u64) << (2 * s)) | (((c[1] & m) as u64) << s) | (c[2] & m) as u64;
        (group << (3 * s)) | low
    }

    /// The absolute cell of a key.
    #[inline(always)]
    fn cell(&self, key: u64) -> [i32; 3] {
        let (s, m) = (self.shift, (1u64 << self.shift) - 1);
        let mask = |bits: u32| (1u64 << bits) - 1;
        let group = key >> (3 * s);
        let g = [
            group >> (self.bits[1] + self.bits[2]),
            (group >> self.bits[2]) & mask(self.bits[1]),
            group & mask(self.bits[2]),
        ];
        let low = [(key >> (2 * s)) & m, (key >> s) & m, key & m];
        std::array::from_fn(|a| ((g[a] << s) | low[a]) as i32 + self.min[a])
    }
}

/// The bounds and key layout for grouping by `shift`, or plain (shift 0) where a grouped key would
/// not fit 64 bits (it holds up to 3 bits more).
fn cell_bounds(xyz: &[[f32; 3]], inv: f32, shift: u32) -> Result<CellBounds> {
    let (lo, hi) = bounds(xyz).ok_or_else(|| first_bad(xyz))?;
    let mut cells = [(0f32, 0f32); 3];
    for a in 0..3 {
        // floor(p * inv) is monotonic in p, so the bounds of the cells are the cells of the bounds.
        let (c0, c1) = ((lo[a] * inv).floor(), (hi[a] * inv).floor());
        if c0 < -(2f32.powi(30)) || c1 >= 2f32.powi(30) {
            return Err(Error::input(
                "",
                format!("extent {}..{} m on axis {a} is too large for {} m voxels", lo[a], hi[a], 1.0 / inv),
            ));
        }
        cells[a] = (c0, c1);
    }
    let layout = |shift: u32| {
        let mut b = CellBounds { min: [0; 3], bits: [0; 3], shift };
        for (a, &(c0, c1)) in cells.iter().enumerate() {
            // Rounded down to a multiple of 2^shift (towards minus infinity), so that the group
            // cell of a cell is its arithmetic shift, less a constant.
            b.min[a] = (c0 as i32) & !((1i32 << shift) - 1);
            let span = ((c1 as i64 - b.min[a] as i64) as u64) >> shift;
            b.bits[a] = 64 - span.leading_zeros();
        }
        b
    };
    let b = Some(layout(shift)).filter(|b| b.key_bits() <= 64).unwrap_or_else(|| layout(0));
    if b.key_bits() > 64 {
        return Err(Error::input(
            "",
            format!("extent {lo:?}..{hi:?} m holds more than 2^64 voxels of {} m", 1.0 / inv),
        ));
    }
    Ok(b)
}

widest! {
    /// Bins the points into voxels (see the module docs): keys, runs, the radix sort and the
    /// merge, compiled for the CPU's widest vectors (the key pass and the sums vectorise).
    fn bin_points / bin_points_portable(
        xyz: &[[f32; 3]],
        intensity: Option<&[f32]>,
        size: f32,
        inv: f32,
        b: &CellBounds,
        s: &mut Scratch,
    ) -> VoxelGrid {
        let n = xyz.len();
        let key_bits = b.key_bits();
        // Keys first, in a loop of its own that the compiler vectorises.
        // SAFETY (floor_i32): cell_bounds checked every coordinate finite and p * inv within +-2^30.
        grow(&mut s.keys, n);
        for (k, p) in s.keys.iter_mut().zip(xyz) {
            *k = b.key(std::array::from_fn(|a| (unsafe { floor_i32(p[a] * inv) } - b.min[a]) as u32));
        }
        // Runs of consecutive points with one key, compacted without branches (a slot is written at
        // every point and kept only where a run starts), each with its own sums of xyz and intensity
        // (f64, restarted at each run) and its count: the merge below reads one slot of each run.
        grow(&mut s.point_run, n);
        grow(&mut s.run_key, n);
        grow(&mut s.run_count, n);
        grow(&mut s.run_sum, n);
        let mut runs = 0usize;
        let mut last = !s.keys[0];
        let mut acc = [0f64; 4];
        let mut count = 0u32;
        // Plain slices: through the scratch struct's vectors every store would make the compiler
        // reload the other vectors' pointers and lengths.
        let (keys, run_key, run_sum, run_count, point_run) =
            (&s.keys[..n], &mut s.run_key[..n], &mut s.run_sum[..n], &mut s.run_count[..n], &mut s.point_run[..n]);
        for i in 0..n {
            let k = keys[i];
            let new = k != last;
            runs += new as usize;
            last = k;
            let p = xyz[i];
            let v = [p[0] as f64, p[1] as f64, p[2] as f64, intensity.map_or(0.0, |int| int[i] as f64)];
            let keep = keep_mask(new);
            for a in 0..4 {
                acc[a] = restart(acc[a], keep) + v[a];
            }
            count = (count & keep as u32) + 1;
            let r = runs - 1;
            run_key[r] = k;
            run_sum[r] = acc;
            run_count[r] = count;
            point_run[i] = r as u32;
        }
        // Runs sorted by key, packed with their index in one u64 where that fits, else in a u128.
        let idx_bits = 64 - ((runs - 1) as u64).leading_zeros().min(63);
        let narrow = key_bits + idx_bits <= 64;
        let mask = (1u64 << idx_bits) - 1;
        if narrow {
            s.packed.clear();
            s.packed.extend(s.run_key[..runs].iter().enumerate().map(|(r, &k)| (k << idx_bits) | r as u64));
            crate::radix::sort_by_key(&mut s.packed, &mut s.packed_buf, key_bits, |x| x >> idx_bits);
        } else {
            s.wide.clear();
            s.wide.extend(s.run_key[..runs].iter().enumerate().map(|(r, &k)| ((k as u128) << 32) | r as u128));
            crate::radix::sort_by_key(&mut s.wide, &mut s.wide_buf, key_bits, |x| (x >> 32) as u64);
        }
        // Voxels in key order: each run's voxel, and running sums over the runs of a voxel,
        // restarted at each new key and stored at every run (the voxel's last store is its sum).
        grow(&mut s.run_voxel, runs);
        grow(&mut s.voxel_sum, runs);
        grow(&mut s.voxel_key, runs);
        let mut counts = vec![0u32; runs];
        let mut voxels = 0usize;
        let mut last = u64::MAX;
        let mut acc = [0f64; 4];
        let mut count = 0u32;
        let (run_sum, run_count) = (&s.run_sum[..runs], &s.run_count[..runs]);
        let (run_voxel, voxel_sum, voxel_key) =
            (&mut s.run_voxel[..runs], &mut s.voxel_sum[..runs], &mut s.voxel_key[..runs]);
        let (packed, wide) = (&s.packed[..], &s.wide[..]);
        for i in 0..runs {
            // The run sums and counts are read in key order, at random: fetch those AHEAD runs on
            // early (runs outgrow the L2 cache; without this the merge waits on memory at every run).
            #[cfg(target_arch = "x86_64")]
            if narrow && i + PREFETCH_AHEAD < runs {
                use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
                let r = (packed[i + PREFETCH_AHEAD] & mask) as usize;
                // SAFETY: a prefetch is only a hint (r < runs <= the arrays' lengths all the same).
                unsafe {
                    _mm_prefetch::<_MM_HINT_T0>(run_sum.as_ptr().add(r) as *const i8);
                    _mm_prefetch::<_MM_HINT_T0>(run_count.as_ptr().add(r) as *const i8);
                };
            }
            let (k, r) = if narrow {
                (packed[i] >> idx_bits, (packed[i] & mask) as usize)
            } else {
                ((wide[i] >> 32) as u64, wide[i] as u32 as usize)
            };
            let new = k != last;
            voxels += new as usize;
            last = k;
            let run = run_sum[r];
            let keep = keep_mask(new);
            for a in 0..4 {
                acc[a] = restart(acc[a], keep) + run[a];
            }
            count = (count & keep as u32) + run_count[r];
            let v = voxels - 1;
            run_voxel[r] = v as u32;
            voxel_sum[v] = acc;
            counts[v] = count;
            voxel_key[v] = k;
        }
        counts.truncate(voxels);
        let sums = &s.voxel_sum[..voxels];
        let centroids = sums
            .iter()
            .zip(&counts)
            .map(|(m, &c)| {
                let c = c as f64;
                [(m[0] / c) as f32, (m[1] / c) as f32, (m[2] / c) as f32]
            })
            .collect();
        let intensity = match intensity {
            Some(_) => sums.iter().zip(&counts).map(|(m, &c)| (m[3] / c as f64) as f32).collect(),
            None => Vec::new(),
        };
        let cells = s.voxel_key[..voxels].iter().map(|&k| b.cell(k)).collect();
        let point_voxel = s.point_run[..n].iter().map(|&r| s.run_voxel[r as usize]).collect();
        VoxelGrid { size, centroids, intensity, counts, point_voxel, cells, group_shift: b.shift }
    }
}

/// All ones where a running sum goes on, zero where it restarts (`new`), as a value the compiler
/// cannot see is one of the two: it turns `if new { v } else { acc + v }`, and even a mask made from
/// `new`, into a branch on `new`, which a scan's runs (two points long on average) mispredict at
/// about every other point (vox01 -6 %).
#[inline(always)]
fn keep_mask(new: bool) -> u64 {
    #[allow(unused_mut)]
    let mut mask = (new as u64).wrapping_sub(1);
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    // SAFETY: an empty assembly block that reads and writes nothing but the register holding mask.
    unsafe {
        std::arch::asm!("/* {0} */", inout(reg) mask, options(pure, nomem, nostack, preserves_flags))
    };
    mask
}

/// A running sum kept (`keep` all ones) or restarted at +0.0 (`keep` zero), by a bit mask.
#[inline(always)]
fn restart(acc: f64, keep: u64) -> f64 {
    f64::from_bits(acc.to_bits() & keep)
}

/// How many runs ahead the merge fetches run sums.
const PREFETCH_AHEAD: usize = 16;

/// The power-of-two factor (as a shift) by which `coarse` is a multiple of `fine`, where binning
/// at `coarse` is exactly binning at `fine` and shifting the cells: `1 / coarse` times the factor
/// must be `1 / fine` in f32 (as for 0.1 and 0.2 m).
fn exact_shift(fine: f32, coarse: f32) -> Option<u32> {
    let factor = (coarse / fine).round();
    ((2.0..1024.0).contains(&factor) && (factor as u32).is_power_of_two() && (1.0 / coarse) * factor == 1.0 / fine)
        .then(|| (factor as u32).trailing_zeros())
}

impl VoxelGrid {
    /// Bins `xyz` into voxels of edge `size`, averaging `intensity` too where given. Every
    /// coordinate must be finite (drop the others first).
    pub fn new(xyz: &[[f32; 3]], intensity: Option<&[f32]>, size: f32) -> Result<VoxelGrid> {
        Self::with_shift(xyz, intensity, size, 0)
    }

    /// [`VoxelGrid::new`] with the voxels ordered for a later [`VoxelGrid::coarsen`] to
    /// `group_size`: by the `group_size` cell first, then by the cell within it, so that each
    /// coarse voxel is a contiguous range of these. The same voxels as `new` gives, numbered
    /// otherwise; plain key order (`group_shift` 0) where `group_size` is not an exact power-of-two
    /// multiple of `size` or the grouped key would not fit 64 bits.
    pub fn new_grouped(xyz: &[[f32; 3]], intensity: Option<&[f32]>, size: f32, group_size: f32) -> Result<VoxelGrid> {
        Self::with_shift(xyz, intensity, size, exact_shift(size, group_size).unwrap_or(0))
    }

    fn with_shift(xyz: &[[f32; 3]], intensity: Option<&[f32]>, size: f32, shift: u32) -> Result<VoxelGrid> {
        if !(size > 0.0 && size.is_finite()) {
            return Err(Error::input("", format!("voxel size must be positive, got {size}")));
        }
        let n = xyz.len();
        if n >= u32::MAX as usize {
            return Err(Error::input("", format!("{n} points are more than a voxel grid indexes")));
        }
        if let Some(i) = intensity
            && i.len() != n
        {
            return Err(Error::input("", format!("{} intensities for {n} points", i.len())));
        }
        if n == 0 {
            return Ok(VoxelGrid { size, group_shift: shift, ..Default::default() });
        }
        let inv = 1.0 / size;
        let b = cell_bounds(xyz, inv, shift)?;
        SCRATCH.with(|s| Ok(bin_points(xyz, intensity, size, inv, &b, &mut s.borrow_mut())))
    }

    /// The dense and the global grid of the same points: the dense one [`VoxelGrid::new_grouped`] for
    /// the global size and the global one [`VoxelGrid::coarsen`]ed from it where the global size
    /// is a power-of-two multiple of the dense one (0.2 = 2 x 0.1 m), instead of binning every
    /// point again: the same voxels, each global voxel the union of a contiguous range of dense
    /// voxels, in a fraction of the time.
    pub fn nested(
        xyz: &[[f32; 3]],
        intensity: Option<&[f32]>,
        dense: f32,
        global: f32,
    ) -> Result<(VoxelGrid, VoxelGrid)> {
        let fine = VoxelGrid::new_grouped(xyz, intensity, dense, global)?;
        let coarse = fine.coarser(xyz, intensity, global)?;
        Ok((fine, coarse))
    }

    /// The grid of `size` over the points this grid was built from (`xyz`, `intensity`): coarsened
    /// from this grid where [`VoxelGrid::coarsen`] can, else binned from the points.
    pub fn coarser(&self, xyz: &[[f32; 3]], intensity: Option<&[f32]>, size: f32) -> Result<VoxelGrid> {
        match self.coarsen(size) {
            Some(g) => Ok(g),
            None => VoxelGrid::new(xyz, intensity, size),
        }
    }

    /// This grid's voxels merged into voxels of `size`, a power-of-two multiple of this grid's size
    /// whose inverse is exactly that multiple of the inverse (as for 0.1 and 0.2 m), so that
    /// `floor(p / size)` is this grid's cell halved (and so on) for every point: the result bins the
    /// points exactly as `VoxelGrid::new(.., size)` does, with the same voxel order. Centroids are
    /// count-weighted means of these centroids (equal to the direct ones within f32 rounding).
    /// One pass where this grid is [`VoxelGrid::new_grouped`] for `size`, else a sort of the coarse
    /// keys. `None` where `size` is no such multiple.
    pub fn coarsen(&self, size: f32) -> Option<VoxelGrid> {
        let shift = exact_shift(self.size, size)?;
        if self.is_empty() {
            return Some(VoxelGrid { size, ..Default::default() });
        }
        // Fine voxels in coarse-key order: as they are where this grid is grouped for `size`.
        let order = if self.group_shift == shift { None } else { Some(self.coarse_order(shift)?) };
        SCRATCH.with(|s| Some(self.coarsen_with(size, shift, order.as_deref(), &mut s.borrow_mut())))
    }

    /// [`VoxelGrid::coarsen`]'s merge pass, in the thread's scratch buffers (every slot is
    /// written before it is read, so they are neither zeroed nor freed between scans).
    fn coarsen_with(&self, size: f32, shift: u32, order: Option<&[u32]>, s: &mut Scratch) -> VoxelGrid {
        let at = |i: usize| order.map_or(i, |o| o[i] as usize);
        let fine = self.len();
        let with_intensity = !self.intensity.is_empty();
        // Running sums restarted at each new coarse cell and stored at every fine voxel (the coarse
        // voxel's last store is its sum), without data-dependent branches.
        grow(&mut s.coarse_sum, fine);
        grow(&mut s.coarse_cell, fine);
        grow(&mut s.fine_to_coarse, fine);
        // Plain slices (see `bin_points`).
        let (sums, cells, fine_to_coarse) =
            (&mut s.coarse_sum[..fine], &mut s.coarse_cell[..fine], &mut s.fine_to_coarse[..fine]);
        let (mut coarse, mut last, mut acc) = (0usize, [i32::MIN; 3], [0f64; 5]);
        for i in 0..fine {
            let v = at(i);
            let cell = self.cells[v].map(|x| x >> shift);
            let new = cell != last;
            coarse += new as usize;
            last = cell;
            let n = self.counts[v] as f64;
            let c = self.centroids[v];
            let w = [
                c[0] as f64 * n,
                c[1] as f64 * n,
                c[2] as f64 * n,
                self.intensity.get(v).map_or(0.0, |&x| x as f64 * n),
                n,
            ];
            let keep = keep_mask(new);
            for a in 0..5 {
                acc[a] = restart(acc[a], keep) + w[a];
            }
            sums[coarse - 1] = acc;
            cells[coarse - 1] = cell;
            fine_to_coarse[v] = coarse as u32 - 1;
        }
        let (sums, cells) = (&sums[..coarse], &cells[..coarse]);
        VoxelGrid {
            size,
            centroids: sums
                .iter()
                .map(|m| [(m[0] / m[4]) as f32, (m[1] / m[4]) as f32, (m[2] / m[4]) as f32])
                .collect(),
            intensity: if with_intensity { sums.iter().map(|m| (m[3] / m[4]) as f32).collect() } else { Vec::new() },
            counts: sums.iter().map(|m| m[4] as u32).collect(),
            point_voxel: self.point_voxel.iter().map(|&v| fine_to_coarse[v as usize]).collect(),
            cells: cells.to_vec(),
            group_shift: 0,
        }
    }

    /// This grid's voxels ordered by their cells shifted right by `shift` (x-major), stably;
    /// `None` where those keys and a voxel index do not fit one u64 (never for a real scan).
    fn coarse_order(&self, shift: u32) -> Option<Vec<u32>> {
        let (mut lo, mut hi) = ([i32::MAX; 3], [i32::MIN; 3]);
        for c in &self.cells {
            for a in 0..3 {
                lo[a] = lo[a].min(c[a] >> shift);
                hi[a] = hi[a].max(c[a] >> shift);
            }
        }
        let bits: [u32; 3] = std::array::from_fn(|a| 64 - ((hi[a] as i64 - lo[a] as i64) as u64).leading_zeros());
        let b = CellBounds { min: lo, bits, shift: 0 };
        let key_bits = b.key_bits();
        let idx_bits = 64 - ((self.len() - 1) as u64).leading_zeros().min(63);
        if key_bits + idx_bits > 64 {
            return None;
        }
        let mut keyed: Vec<u64> = self
            .cells
            .iter()
            .enumerate()
            .map(|(v, c)| (b.key(std::array::from_fn(|a| ((c[a] >> shift) - lo[a]) as u32)) << idx_bits) | v as u64)
            .collect();
        let mut buf = Vec::new();
        crate::radix::sort_by_key(&mut keyed, &mut buf, key_bits, |x| x >> idx_bits);
        let mask = (1u64 << idx_bits) - 1;
        Some(keyed.iter().map(|&x| (x & mask) as u32).collect())
    }

    pub fn len(&self) -> usize {
        self.centroids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.centroids.is_empty()
    }

    /// Input point indices grouped by voxel (voxel v's are `order[start[v]..start[v + 1]]`, in input
    /// order), by a counting sort of the point -> voxel map.
    pub fn grouped(&self) -> (Vec<u32>, Vec<u32>) {
        let mut start = vec![0u32; self.len() + 1];
        for (v, &c) in self.counts.iter().enumerate() {
            start[v + 1] = start[v] + c;
        }
        let mut fill = start.clone();
        let mut order = vec![0u32; self.point_voxel.len()];
        for (i, &v) in self.point_voxel.iter().enumerate() {
            order[fill[v as usize] as usize] = i as u32;
            fill[v as usize] += 1;
        }
        (order, start)
    }

    /// The mean of a per-point value over each voxel's points (mean intensity), summed in f64.
    pub fn mean(&self, values: &[f32]) -> Vec<f32> {
        assert_eq!(values.len(), self.point_voxel.len(), "one value a point");
        let mut sum = vec![0f64; self.len()];
        for (&v, &x) in self.point_voxel.iter().zip(values) {
            sum[v as usize] += x as f64;
        }
        sum.iter().zip(&self.counts).map(|(s, &c)| (s / c as f64) as f32).collect()
    }

    /// The majority label of each voxel: the most frequent label among its labelled points, ties to
    /// the lower id; [`IGNORE`] only where none of its points is labelled (`labels[i] == IGNORE`).
    pub fn majority(&self, labels: &[u16]) -> Vec<u16> {
        assert_eq!(labels.len(), self.point_voxel.len(), "one label a point");
        let top = labels.iter().filter(|&&l| l != IGNORE).max().map_or(0, |&m| m as usize + 1);
        let mut counts = vec![0u32; top];
        let (order, start) = self.grouped();
        (0..self.len())
            .map(|v| {
                let pts = &order[start[v] as usize..start[v + 1] as usize];
                let (mut best, mut best_count) = (IGNORE, 0u32);
                for &i in pts {
                    let l = labels[i as usize];
                    if l == IGNORE {
                        continue;
                    }
                    let c = &mut counts[l as usize];
                    *c += 1;
                    if *c > best_count || (*c == best_count && l < best) {
                        best = l;
                        best_count = *c;
                    }
                }
                for &i in pts {
                    let l = labels[i as usize];
                    if l != IGNORE {
                        counts[l as usize] = 0;
                    }
                }
                best
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centroids_counts_and_point_map_on_a_hand_made_cloud() {
        // Two points in voxel (0,0,0), one in (1,0,0), one in (-1,0,0) at 0.5 m.
        let xyz = [[0.1, 0.1, 0.1], [0.3, 0.2, 0.4], [0.6, 0.0, 0.0], [-0.2, 0.1, 0.1]];
        let g = VoxelGrid::new(&xyz, None, 0.5).unwrap();
        assert_eq!(g.len(), 3);
        // Key order: x cell -1, 0, 1.
        assert_eq!(g.counts, vec![1, 2, 1]);
        assert_eq!(g.point_voxel, vec![1, 1, 2, 0]);
        let c = g.centroids[1];
        for (a, e) in c.iter().zip([0.2, 0.15, 0.25]) {
            assert!((a - e).abs() < 1e-6, "{c:?}");
        }
        assert_eq!(g.centroids[0], [-0.2, 0.1, 0.1]);
        let (order, start) = g.grouped();
        assert_eq!(&order[start[1] as usize..start[2] as usize], &[0, 1]);
        let m = g.mean(&[0.2, 0.4, 0.9, 1.0]);
        assert!((m[1] - 0.3).abs() < 1e-6 && m[2] == 0.9 && m[0] == 1.0);
    }

    #[test]
    fn coarsened_grid_bins_points_as_a_direct_one() {
        // A ring-like cloud around the origin, negative coordinates and voxel borders included.
        let mut r = crate::testing::uniform(7);
        let mut xyz: Vec<[f32; 3]> =
            (0..20000).map(|_| [r() * 20.0 - 10.0, r() * 20.0 - 10.0, r() * 3.0 - 1.5]).collect();
        xyz.extend([[0.0, 0.0, 0.0], [-0.1, 0.2, -0.2], [0.1, -0.1, 0.3], [-0.2, -0.2, -0.2]]);
        let intensity: Vec<f32> = (0..xyz.len()).map(|i| (i % 13) as f32 / 13.0).collect();
        let fine = VoxelGrid::new(&xyz, Some(&intensity), 0.1).unwrap();
        // The baseline build equals the one dispatched for the CPU's vectors.
        let b = cell_bounds(&xyz, 1.0 / 0.1, 0).unwrap();
        let portable = bin_points_portable(&xyz, Some(&intensity), 0.1, 1.0 / 0.1, &b, &mut Scratch::default());
        assert_eq!(portable, fine);
        let direct = VoxelGrid::new(&xyz, Some(&intensity), 0.2).unwrap();
        let coarse = fine.coarsen(0.2).expect("0.2 m is twice 0.1 m");
        assert_eq!(
            (coarse.point_voxel.clone(), coarse.counts.clone()),
            (direct.point_voxel.clone(), direct.counts.clone())
        );
        assert_eq!(coarse.cells, direct.cells);
        for (a, b) in coarse.centroids.iter().zip(&direct.centroids) {
            assert!((0..3).all(|k| (a[k] - b[k]).abs() <= 2e-6 * (1.0 + b[k].abs())), "{a:?} {b:?}");
        }
        for (a, b) in coarse.intensity.iter().zip(&direct.intensity) {
            assert!((a - b).abs() < 1e-6);
        }
        // A dense grid grouped for 0.2 m: the same voxels as the plain one (same sums, so the same
        // centroids exactly), numbered by 0.2 m cell first; it coarsens without a sort to the same grid.
        let grouped = VoxelGrid::new_grouped(&xyz, Some(&intensity), 0.1, 0.2).unwrap();
        assert_eq!((grouped.len(), grouped.group_shift, fine.group_shift), (fine.len(), 1, 0));
        for (&a, &b) in grouped.point_voxel.iter().zip(&fine.point_voxel) {
            let (a, b) = (a as usize, b as usize);
            assert_eq!(
                (grouped.centroids[a], grouped.intensity[a], grouped.counts[a], grouped.cells[a]),
                (fine.centroids[b], fine.intensity[b], fine.counts[b], fine.cells[b])
            );
        }
        let parent = |v: usize| grouped.cells[v].map(|c| c >> 1);
        assert!((1..grouped.len()).all(|v| parent(v - 1) <= parent(v)), "ordered by the 0.2 m cell, x-major");
        assert_ne!(grouped.point_voxel, fine.point_voxel, "numbered otherwise");
        let from_grouped = grouped.coarsen(0.2).unwrap();
        assert_eq!((&from_grouped.point_voxel, &from_grouped.cells), (&direct.point_voxel, &direct.cells));
        for (a, b) in from_grouped.centroids.iter().zip(&direct.centroids) {
            assert!((0..3).all(|k| (a[k] - b[k]).abs() <= 2e-6 * (1.0 + b[k].abs())), "{a:?} {b:?}");
        }
        let (nf, ng) = VoxelGrid::nested(&xyz, Some(&intensity), 0.1, 0.2).unwrap();
        assert_eq!((nf, ng), (grouped, from_grouped));
        // Sizes that are not a power-of-two multiple are built from the points instead.
        assert!(fine.coarsen(0.3).is_none() && fine.coarsen(0.1).is_none());
        let (f2, g2) = VoxelGrid::nested(&xyz, Some(&intensity), 0.1, 0.3).unwrap();
        assert_eq!((f2, g2), (fine, VoxelGrid::new(&xyz, Some(&intensity), 0.3).unwrap()));
    }

    #[test]
    fn floor_binning_puts_boundary_points_in_the_upper_voxel() {
        let g = VoxelGrid::new(&[[0.0, 0.0, 0.0], [-1e-6, 0.0, 0.0], [0.2, 0.0, 0.0]], None, 0.2).unwrap();
        assert_eq!(g.len(), 3);
    }

    #[test]
    fn majority_ties_go_to_the_lower_id_and_ignore_only_when_unlabelled() {
        // Voxel A: labels 5,3,5,3 (tie 3/5 -> 3) and two ignored; voxel B: all ignored; voxel C: 7,IGNORE,IGNORE -> 7.
        let mut xyz = vec![[0.05f32, 0.05, 0.05]; 6];
        xyz.extend([[1.05, 0.05, 0.05]; 2]);
        xyz.extend([[2.05, 0.05, 0.05]; 3]);
        let labels = [5, IGNORE, 3, 5, IGNORE, 3, IGNORE, IGNORE, IGNORE, 7, IGNORE];
        let g = VoxelGrid::new(&xyz, None, 0.1).unwrap();
        assert_eq!(g.majority(&labels), vec![3, IGNORE, 7]);
        // A clear majority wins regardless of order; the lower id only breaks ties.
        let g2 = VoxelGrid::new(&[[0.0; 3]; 5], None, 0.1).unwrap();
        assert_eq!(g2.majority(&[9, 2, 9, 2, 9]), vec![9]);
        assert_eq!(g2.majority(&[9, 2, 9, 2, IGNORE]), vec![2]);
    }

    #[test]
    fn bounds_are_the_extremes_and_any_non_finite_coordinate_is_found() {
        // 101 points: twelve whole steps of eight and a remainder; extremes on every axis, some in
        // the remainder.
        let mut pts: Vec<[f32; 3]> =
            (0..101).map(|i| [(i % 7) as f32, -((i % 11) as f32), (i % 5) as f32 * 0.5]).collect();
        pts[42] = [-3.0, 4.0, 9.0];
        pts[100] = [8.0, -12.0, -1.0];
        assert_eq!(bounds(&pts), Some(([-3.0, -12.0, -1.0], [8.0, 4.0, 9.0])));
        for (i, bad) in [(13, f32::NAN), (57, f32::INFINITY), (99, f32::NEG_INFINITY)] {
            let mut p = pts.clone();
            p[i][i % 3] = bad;
            assert_eq!(bounds(&p), None, "point {i}");
            assert!(first_bad(&p).to_string().contains(&format!("point {i} ")), "point {i}");
        }
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        assert!(VoxelGrid::new(&[[0.0, f32::NAN, 0.0]], None, 0.1).unwrap_err().to_string().contains("point 0"));
        assert!(VoxelGrid::new(&[[0.0; 3]], None, 0.0).is_err());
        assert!(
            VoxelGrid::new(&[[0.0; 3], [1e30, 0.0, 0.0]], None, 0.1).unwrap_err().to_string().contains("too large")
        );
        assert!(VoxelGrid::new(&[[0.0; 3], [1e4, 1e4, 1e4]], None, 1e-5).unwrap_err().to_string().contains("2^64"));
        assert!(VoxelGrid::new(&[], None, 0.1).unwrap().is_empty());
    }

    #[test]
    fn wide_extents_take_the_u128_path_and_agree() {
        // 900 m at 1 mm voxels needs 20 bits an axis: 60 key bits, more than one u64 holds with the index.
        let xyz: Vec<[f32; 3]> = (0..1000)
            .map(|i| [(i % 10) as f32 * 100.0, (i / 10 % 10) as f32 * 100.0, (i / 100) as f32 * 100.0])
            .collect();
        let g = VoxelGrid::new(&xyz, None, 0.001).unwrap();
        assert_eq!(g.len(), 1000);
        for (i, &v) in g.point_voxel.iter().enumerate() {
            assert_eq!(g.centroids[v as usize], xyz[i]);
        }
        // Key order is x-major.
        assert!(g.centroids.windows(2).all(|w| w[0][0] <= w[1][0]));
        // Cells 1..=2^21 an axis: 63 key bits plain, 66 grouped (the group cells keep 21 bits, as
        // the lowest cell rounds down to even): a grouped grid falls back to plain key order.
        let far = [[1.5f32; 3], [2_097_152.5; 3]];
        let g = VoxelGrid::new_grouped(&far, None, 1.0, 2.0).unwrap();
        assert_eq!(g.group_shift, 0);
        assert_eq!(g, VoxelGrid::new(&far, None, 1.0).unwrap());
    }
}

//! Broadcasting voxel labels back to every raw point: each point takes the label of its nearest
//! labelled voxel point.
//!
//! The rule: a raw point gets the label of the nearest voxel point (exact Euclidean nearest, ties to
//! the lower voxel index) when that lies within `radius`; beyond it, [`Fallback`] decides: `Nearest`
//! (the default) still takes the nearest one's label, so that every point is labelled as the
//! evaluation needs, and `Ignore` leaves [`IGNORE`]. [`BroadcastStats`] counts the points beyond the
//! radius either way.
//!
//! Speed: a scan's points come ring by ring, so consecutive points are close. They are taken in
//! batches whose bounding box stays within 1 m. For a batch with centre c and half-diagonal h, every
//! query has a voxel point within h + d(c) (d(c): c's nearest distance), so its nearest lies within
//! that of the box. [`VoxelIndex`] keeps, per 2 m xy column, the voxel points of the 3 x 3 columns
//! around it in one contiguous list: one vectorised pass over the list of the batch's centre column
//! yields d(c) and the candidates, provably complete when the reach stays inside the list's
//! neighbourhood; otherwise a search of the [`crate::neighbors::NeighborGrid`] (a coarser one far
//! from every voxel point) gathers them. Each query of the batch then tests only the candidates,
//! sixteen queries a vector step with AVX-512 (eight with AVX2, four otherwise; the whole batch
//! loop is compiled for the CPU's vectors). Queries beyond every voxel point (a scan's raw points
//! outside its crop: 7.5 % of them, but before this a third of the time) skip the batches: they
//! test the outermost voxel points only ([`OUTER_MAX`], against which their answer is provably the
//! nearest of all, else they take a search of their own), and of those first the ones in their own
//! angular sector and two on either side (a quarter of them), whose answer is certain where it is
//! nearer than the sectors left out can be. Exact: equal to brute force, ties to the lower index.

use crate::error::Result;
use crate::neighbors::{NeighborGrid, dist2};
use gidseg_io::schema::IGNORE;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// What a point with no voxel point within the radius gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Fallback {
    /// The label of the nearest voxel point at whatever distance.
    #[default]
    Nearest,
    /// [`IGNORE`] (written as 0 = unlabelled).
    Ignore,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BroadcastStats {
    pub points: usize,
    /// Points whose nearest voxel point lies beyond the radius.
    pub beyond_radius: usize,
}

/// Cells of the two grids over the voxel points, metres (any size is exact; these suit a few
/// thousand voxel points over a 60 m crop).
const FINE_CELL: f32 = 1.5;
const COARSE_CELL: f32 = 6.0;
/// Longest side of a batch of consecutive queries, metres, and most queries a batch.
const BATCH_EXTENT: f32 = 1.0;
const BATCH_MAX: usize = 128;
/// Queries a step of the batch forming's fast path.
const BATCH_BLOCK: usize = 8;

/// Per-axis minimum and maximum of two points, by plain compares (no NaN rules: coordinates are
/// finite), which compile to one vector min or max.
#[inline(always)]
fn lower(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    std::array::from_fn(|k| if a[k] < b[k] { a[k] } else { b[k] })
}

#[inline(always)]
fn upper(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    std::array::from_fn(|k| if a[k] > b[k] { a[k] } else { b[k] })
}

/// Whether the box lo..=hi is longer than `ext` along any axis (the tests or-ed without short
/// circuits).
#[inline(always)]
fn wider_than(lo: [f32; 3], hi: [f32; 3], ext: f32) -> bool {
    (hi[0] - lo[0] > ext) | (hi[1] - lo[1] > ext) | (hi[2] - lo[2] > ext)
}

/// The bounding box of a block of queries, by pairwise min and max (three steps deep).
#[inline(always)]
fn block_box(q: &[[f32; 3]; BATCH_BLOCK]) -> ([f32; 3], [f32; 3]) {
    let (l01, l23, l45, l67) = (lower(q[0], q[1]), lower(q[2], q[3]), lower(q[4], q[5]), lower(q[6], q[7]));
    let (h01, h23, h45, h67) = (upper(q[0], q[1]), upper(q[2], q[3]), upper(q[4], q[5]), upper(q[6], q[7]));
    (lower(lower(l01, l23), lower(l45, l67)), upper(upper(h01, h23), upper(h45, h67)))
}

/// The voxel points of a broadcast, indexed for nearest-point queries: per xy column of
/// [`LIST_CELL`] metres, the points of the 3 x 3 columns around it, in one contiguous
/// structure-of-arrays list (each point in nine lists), so that a batch near the column's middle
/// finds its candidates in one scan; plus two grids for the batches the lists do not cover.
#[derive(Debug, Clone)]
pub struct VoxelIndex {
    points: Vec<[f32; 3]>,
    fine: NeighborGrid,
    coarse: NeighborGrid,
    origin: [f32; 2],
    n: [usize; 2],
    start: Vec<u32>,
    /// The neighbourhood lists, list c at `start[c]..start[c + 1]`.
    lists: PointList,
    beyond: Beyond,
}

/// Column of the neighbourhood lists, metres.
const LIST_CELL: f32 = 2.0;

/// Most voxel points in [`Beyond`]'s list.
const OUTER_MAX: usize = 256;

/// The queries beyond every voxel point (the raw points outside a scan's crop): farther from the
/// centre of the voxel points' xy bounding box than any voxel point. Their nearest is almost
/// always one of the outermost voxel points, which are few: each such query tests this list, and
/// the answer is exact when no other voxel point can be as near: its distance is below the query's
/// xy distance from the centre less the largest xy distance of a voxel point not in the list.
#[derive(Debug, Clone, Default)]
struct Beyond {
    centre: [f32; 2],
    /// Squared largest xy distance of a voxel point from the centre.
    reach2: f32,
    /// Largest xy distance from the centre of a voxel point not in the list (-inf: none).
    inner: f32,
    /// The listed (outermost) points, in increasing index order.
    list: PointList,
    /// Per angular sector around the centre ([`SECTORS`], by [`sector`]): the listed points of it
    /// and of the [`SECTOR_REACH`] sectors on either side, in increasing index order, at
    /// `sector_start[s]..sector_start[s + 1]`.
    sector_start: Vec<u32>,
    sectors: PointList,
    /// The sine of the least angle between a sector and the sectors its list leaves out (less a
    /// margin for rounding): a listed point outside a query's sector list is at least the query's
    /// xy distance from the centre times this away.
    sin_gap: f32,
}

/// Points and their indices, structure-of-arrays, as the solve kernel takes them.
#[derive(Debug, Clone, Default)]
struct PointList {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    id: Vec<u32>,
}

impl PointList {
    fn push(&mut self, p: [f32; 3], id: u32) {
        self.x.push(p[0]);
        self.y.push(p[1]);
        self.z.push(p[2]);
        self.id.push(id);
    }

    fn range(&self, a: usize, e: usize) -> Candidates<'_> {
        (&self.x[a..e], &self.y[a..e], &self.z[a..e], &self.id[a..e])
    }

    fn all(&self) -> Candidates<'_> {
        self.range(0, self.id.len())
    }
}

/// Angular sectors of [`Beyond`]'s list, and how many on either side of its own a sector's list takes.
const SECTORS: usize = 16;
const SECTOR_REACH: usize = 2;

/// The sector of the xy offset (dx, dy) from [`Beyond`]'s centre: by the "diamond angle", a
/// monotonic stand-in for the angle without a trigonometric call (0..4 around the circle).
#[inline(always)]
fn sector(dx: f32, dy: f32) -> usize {
    let (ax, ay) = (dx.abs(), dy.abs());
    let t = ay / (ax + ay).max(f32::MIN_POSITIVE);
    let t = match (dx >= 0.0, dy >= 0.0) {
        (true, true) => t,
        (false, true) => 2.0 - t,
        (false, false) => 2.0 + t,
        (true, false) => 4.0 - t,
    };
    ((t * (SECTORS as f32 / 4.0)) as usize).min(SECTORS - 1)
}

impl Beyond {
    fn new(points: &[[f32; 3]], lo: [f32; 3], hi: [f32; 3]) -> Beyond {
        let centre = [(lo[0] + hi[0]) * 0.5, (lo[1] + hi[1]) * 0.5];
        let r2 = |p: &[f32; 3]| {
            let (dx, dy) = (p[0] - centre[0], p[1] - centre[1]);
            dx * dx + dy * dy
        };
        let mut order: Vec<u32> = (0..points.len() as u32).collect();
        let take = order.len().min(OUTER_MAX);
        if order.len() > take {
            // Outermost first.
            order.select_nth_unstable_by(take, |&a, &b| r2(&points[b as usize]).total_cmp(&r2(&points[a as usize])));
        }
        let inner2 = order[take..].iter().map(|&i| r2(&points[i as usize])).fold(f32::NEG_INFINITY, f32::max);
        let mut b = Beyond {
            centre,
            // The outermost point is in the list.
            reach2: order[..take].iter().map(|&i| r2(&points[i as usize])).fold(0.0, f32::max),
            inner: if inner2 >= 0.0 { inner2.sqrt() } else { f32::NEG_INFINITY },
            ..Default::default()
        };
        // In increasing index order, as the kernel takes candidates.
        order[..take].sort_unstable();
        for &i in &order[..take] {
            let p = points[i as usize];
            b.list.push(p, i);
        }
        let sectors: Vec<usize> =
            b.list.x.iter().zip(&b.list.y).map(|(&x, &y)| sector(x - centre[0], y - centre[1])).collect();
        b.sector_start.push(0);
        for s in 0..SECTORS {
            for (j, &t) in sectors.iter().enumerate() {
                let apart = (s + SECTORS - t) % SECTORS;
                if apart.min(SECTORS - apart) <= SECTOR_REACH {
                    let l = &b.list;
                    b.sectors.push([l.x[j], l.y[j], l.z[j]], l.id[j]);
                }
            }
            b.sector_start.push(b.sectors.id.len() as u32);
        }
        // The true angles of the sector bounds: the bound at diamond angle q + f (quadrant q) lies
        // at q * 90 degrees + atan(f / (1 - f)); a sector's list leaves out what lies beyond the
        // SECTOR_REACH sectors on either side.
        let angle = |k: usize| {
            let t = k as f64 * 4.0 / SECTORS as f64;
            let (q, f) = (t.floor(), t - t.floor());
            q * std::f64::consts::FRAC_PI_2 + (f / (1.0 - f)).atan()
        };
        let width = |t: isize| {
            let t = t.rem_euclid(SECTORS as isize) as usize;
            angle(t + 1) - angle(t)
        };
        let gap = (0..SECTORS as isize)
            .map(|s| {
                let side = |dir: isize| (1..=SECTOR_REACH as isize).map(|r| width(s + dir * r)).sum::<f64>();
                side(-1).min(side(1))
            })
            .fold(f64::INFINITY, f64::min);
        // 1e-3 radians for the rounding of the diamond angles; at most 90 degrees, where the
        // distance bound stops growing.
        b.sin_gap = (gap - 1e-3).min(std::f64::consts::FRAC_PI_2).sin() as f32;
        b
    }

    /// The sector list of q's sector.
    #[inline(always)]
    fn sector_list(&self, s: usize) -> Candidates<'_> {
        let (a, e) = (self.sector_start[s] as usize, self.sector_start[s + 1] as usize);
        self.sectors.range(a, e)
    }

    #[inline(always)]
    fn sector_of(&self, q: [f32; 3]) -> usize {
        sector(q[0] - self.centre[0], q[1] - self.centre[1])
    }

    #[inline(always)]
    fn holds(&self, q: [f32; 3]) -> bool {
        let (dx, dy) = (q[0] - self.centre[0], q[1] - self.centre[1]);
        dx * dx + dy * dy > self.reach2
    }

    /// True where no point of the box lo..=hi is [`Beyond::holds`]'s: its farthest corner is not
    /// (rounding is monotonic in each coordinate, so no point of the box is farther).
    #[inline(always)]
    fn holds_none(&self, lo: [f32; 3], hi: [f32; 3]) -> bool {
        let dx = (lo[0] - self.centre[0]).abs().max((hi[0] - self.centre[0]).abs());
        let dy = (lo[1] - self.centre[1]).abs().max((hi[1] - self.centre[1]).abs());
        dx * dx + dy * dy <= self.reach2
    }

    /// Whether a nearest at squared distance `d2` among the list (`in_sector`: among q's sector
    /// list) is the nearest of all for q.
    #[inline(always)]
    fn certain(&self, q: [f32; 3], d2: f32, in_sector: bool) -> bool {
        let (dx, dy) = (q[0] - self.centre[0], q[1] - self.centre[1]);
        let rq = (dx * dx + dy * dy).sqrt();
        let slack = 1e-5 * (1.0 + rq + self.inner.max(0.0));
        let d = d2.sqrt() + slack;
        d < rq - self.inner && (!in_sector || d < rq * self.sin_gap)
    }
}

impl VoxelIndex {
    pub fn new(points: &[[f32; 3]]) -> Result<VoxelIndex> {
        let (lo, hi) = if points.is_empty() {
            ([0.0; 3], [0.0; 3])
        } else {
            crate::voxel::bounds(points).ok_or_else(|| crate::voxel::first_bad(points))?
        };
        let n = [((hi[0] - lo[0]) / LIST_CELL) as usize + 1, ((hi[1] - lo[1]) / LIST_CELL) as usize + 1];
        if n[0] * n[1] > 1 << 22 {
            return Err(crate::error::Error::input("", "voxel points spread too wide for a broadcast index"));
        }
        let col = |p: &[f32; 3]| -> [usize; 2] {
            std::array::from_fn(|a| (((p[a] - lo[a]) / LIST_CELL) as usize).min(n[a] - 1))
        };
        let mut start = vec![0u32; n[0] * n[1] + 1];
        #[inline(always)]
        fn targets(n: [usize; 2], c: [usize; 2], mut f: impl FnMut(usize)) {
            for ix in c[0].saturating_sub(1)..=(c[0] + 1).min(n[0] - 1) {
                for iy in c[1].saturating_sub(1)..=(c[1] + 1).min(n[1] - 1) {
                    f(ix * n[1] + iy);
                }
            }
        }
        let cols: Vec<[usize; 2]> = points.iter().map(col).collect();
        for &c in &cols {
            targets(n, c, |t| start[t + 1] += 1);
        }
        // Each list padded to whole blocks of sixteen with points at infinity.
        let mut acc = 0u32;
        for s in start.iter_mut() {
            acc += s.next_multiple_of(16);
            *s = acc;
        }
        let total = acc as usize;
        let mut lists = PointList {
            x: vec![f32::INFINITY; total],
            y: vec![f32::INFINITY; total],
            z: vec![f32::INFINITY; total],
            id: vec![u32::MAX; total],
        };
        let mut fill = start.clone();
        for (i, (&c, p)) in cols.iter().zip(points).enumerate() {
            targets(n, c, |t| {
                let j = fill[t] as usize;
                fill[t] += 1;
                (lists.x[j], lists.y[j], lists.z[j], lists.id[j]) = (p[0], p[1], p[2], i as u32);
            });
        }
        Ok(VoxelIndex {
            points: points.to_vec(),
            fine: NeighborGrid::new(points, FINE_CELL)?,
            coarse: NeighborGrid::new(points, COARSE_CELL)?,
            origin: [lo[0], lo[1]],
            n,
            start,
            lists,
            beyond: Beyond::new(points, lo, hi),
        })
    }

    /// The list covering the box lo..=hi, when the box's centre column's neighbourhood holds every
    /// voxel point within `reach(d)` of the box, where d is the centre's nearest distance found in
    /// the list: the list's range and the xy margin from the box to the neighbourhood's inner sides.
    #[inline(always)]
    fn list_for(&self, lo: [f32; 3], hi: [f32; 3]) -> (usize, usize, f32, f32) {
        let c = [(lo[0] + hi[0]) * 0.5, (lo[1] + hi[1]) * 0.5];
        let mut margin_box = f32::INFINITY;
        let mut margin_c = f32::INFINITY;
        let mut idx = [0usize; 2];
        for a in 0..2 {
            let f = ((c[a] - self.origin[a]) / LIST_CELL).max(0.0);
            let i = (f as usize).min(self.n[a] - 1);
            idx[a] = i;
            // The neighbourhood spans columns i-1..=i+1; a side at the grid's border is no limit.
            if i >= 1 {
                let side = self.origin[a] + (i - 1) as f32 * LIST_CELL;
                margin_box = margin_box.min(lo[a] - side);
                margin_c = margin_c.min(c[a] - side);
            }
            if i + 2 < self.n[a] {
                let side = self.origin[a] + (i + 2) as f32 * LIST_CELL;
                margin_box = margin_box.min(side - hi[a]);
                margin_c = margin_c.min(side - c[a]);
            }
        }
        let col = idx[0] * self.n[1] + idx[1];
        (self.start[col] as usize, self.start[col + 1] as usize, margin_box, margin_c)
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The exact nearest voxel point of each query, as (index, squared distance), ties to the lower
    /// index; in parallel over chunks of queries. Empty index: (0, infinity).
    pub fn nearest(&self, queries: &[[f32; 3]]) -> Vec<(u32, f32)> {
        let mut out = vec![(0u32, f32::INFINITY); queries.len()];
        if self.points.is_empty() {
            return out;
        }
        const CHUNK: usize = 8192;
        out.par_chunks_mut(CHUNK).zip(queries.par_chunks(CHUNK)).for_each(|(o, q)| {
            let mut b = Batches::new(self);
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has AVX-512F (checked just above).
                    unsafe { run_avx512(&mut b, q, o) };
                    return;
                }
                if crate::simd::avx2() {
                    // SAFETY: the CPU has AVX2 and POPCNT (checked just above).
                    unsafe { run_avx2(&mut b, q, o) };
                    return;
                }
            }
            b.run::<4>(q, o);
        });
        out
    }

    /// Labels every query point from `labels` of its nearest voxel point (see the module docs for
    /// the radius and the fallback).
    pub fn broadcast(
        &self,
        labels: &[u16],
        queries: &[[f32; 3]],
        radius: f32,
        fallback: Fallback,
    ) -> (Vec<u16>, BroadcastStats) {
        assert_eq!(self.points.len(), labels.len(), "one label a voxel point");
        let r2 = radius * radius;
        let mut stats = BroadcastStats { points: queries.len(), beyond_radius: 0 };
        if self.points.is_empty() {
            return (vec![IGNORE; queries.len()], stats);
        }
        let out = self
            .nearest(queries)
            .iter()
            .map(|&(i, d2)| {
                if d2 > r2 {
                    stats.beyond_radius += 1;
                    if fallback == Fallback::Ignore {
                        return IGNORE;
                    }
                }
                labels[i as usize]
            })
            .collect();
        (out, stats)
    }
}

/// [`Batches::run`] compiled for AVX-512 (sixteen queries a vector step).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn run_avx512(b: &mut Batches, queries: &[[f32; 3]], out: &mut [(u32, f32)]) {
    b.run::<16>(queries, out)
}

/// [`Batches::run`] compiled for AVX2 (eight queries a vector step).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,popcnt")]
fn run_avx2(b: &mut Batches, queries: &[[f32; 3]], out: &mut [(u32, f32)]) {
    b.run::<8>(queries, out)
}

/// A batch's queries and candidates, structure-of-arrays, and each query's best so far.
struct Batches<'a> {
    index: &'a VoxelIndex,
    found: Vec<(u32, f32)>,
    cx: Vec<f32>,
    cy: Vec<f32>,
    cz: Vec<f32>,
    cid: Vec<u32>,
    tmp: Vec<f32>,
    qx: [f32; BATCH_MAX],
    qy: [f32; BATCH_MAX],
    qz: [f32; BATCH_MAX],
    best_d: [f32; BATCH_MAX],
    best_i: [u32; BATCH_MAX],
    /// Queries beyond every voxel point, left for [`Batches::solve_beyond`].
    far: Vec<u32>,
}

impl<'a> Batches<'a> {
    fn new(index: &'a VoxelIndex) -> Self {
        Batches {
            index,
            found: Vec::new(),
            cx: Vec::new(),
            cy: Vec::new(),
            cz: Vec::new(),
            cid: Vec::new(),
            tmp: Vec::new(),
            qx: [0.0; BATCH_MAX],
            qy: [0.0; BATCH_MAX],
            qz: [0.0; BATCH_MAX],
            best_d: [0.0; BATCH_MAX],
            best_i: [0; BATCH_MAX],
            far: Vec::new(),
        }
    }

    /// Every voxel point that can be the nearest of some point of the box lo..=hi, as candidates
    /// (`cx`, `cy`, `cz`, `cid`); `prev`, a voxel point near the box (the previous batch's answer),
    /// bounds the search where the lists do not serve.
    #[inline(always)]
    fn gather<const L: usize>(&mut self, lo: [f32; 3], hi: [f32; 3], prev: Option<u32>) {
        let ix = self.index;
        let c = [(lo[0] + hi[0]) * 0.5, (lo[1] + hi[1]) * 0.5, (lo[2] + hi[2]) * 0.5];
        let h = 0.5 * dist2(lo, hi).sqrt();
        let slack = 1e-5 * (1.0 + c[0].abs().max(c[1].abs()).max(c[2].abs()));
        // Fast path: the centre column's neighbourhood list. Its nearest to c is c's nearest when
        // closer than the margin from c to the neighbourhood's sides; every candidate of the box is
        // in the list when the reach stays within the box's margin.
        let (s, e, margin_box, margin_c) = ix.list_for(lo, hi);
        self.tmp.clear();
        self.tmp.resize(e - s, 0.0);
        let list = ix.lists.range(s, e);
        let d2c = list_pass_kernel::<L>(c, lo, hi, (list.0, list.1, list.2), &mut self.tmp);
        let dc = d2c.sqrt();
        let u = dc + h + slack;
        self.cx.clear();
        self.cy.clear();
        self.cz.clear();
        self.cid.clear();
        if dc + slack <= margin_c && u + slack <= margin_box {
            let n = e - s;
            let src = list;
            let dst = (&mut self.cx, &mut self.cy, &mut self.cz, &mut self.cid);
            // The lane count tells the code's instruction set: 16 only in [`run_avx512`], 8 only in
            // [`run_avx2`], 4 in the portable loop.
            #[cfg(target_arch = "x86_64")]
            if L == 16 {
                // SAFETY: L = 16 only in [`run_avx512`]'s code, on a CPU with AVX-512F.
                unsafe { compact_avx512(&self.tmp[..n], u * u, src, dst) };
                return;
            } else if L == 8 {
                // SAFETY: L = 8 only in [`run_avx2`]'s code, on a CPU with AVX2 and POPCNT.
                unsafe { compact_avx2(&self.tmp[..n], u * u, src, dst) };
                return;
            }
            compact(&self.tmp[..n], u * u, src, dst);
            return;
        }
        // Slow path: a grid search bounded by the previous answer (or a coarse nearest search).
        let mut d = prev.map_or(f32::INFINITY, |p| dist2(c, ix.points[p as usize]).sqrt());
        if d > 4.0 * FINE_CELL {
            d = ix.coarse.nearest(c, f32::INFINITY).expect("not empty").1.sqrt();
        }
        let u = d + h + slack;
        let grid = if u > 4.0 * FINE_CELL { &ix.coarse } else { &ix.fine };
        grid.within_box(lo, hi, u * u, &mut self.found);
        // With the exact d(c) (c's nearest is among the candidates), keep those within the tighter
        // reach, in increasing index order, as the kernel takes them.
        let dc = self.found.iter().map(|&(i, _)| dist2(c, ix.points[i as usize])).fold(f32::INFINITY, f32::min);
        let u = dc.sqrt() + h + slack;
        let u2 = u * u;
        self.found.retain(|&(_, d2)| d2 <= u2);
        self.found.sort_unstable_by_key(|&(i, _)| i);
        for &(i, _) in &self.found {
            let p = ix.points[i as usize];
            self.cx.push(p[0]);
            self.cy.push(p[1]);
            self.cz.push(p[2]);
            self.cid.push(i);
        }
    }

    #[inline(always)]
    fn run<const L: usize>(&mut self, queries: &[[f32; 3]], out: &mut [(u32, f32)]) {
        let mut prev = None;
        let mut i = 0;
        let beyond = &self.index.beyond;
        self.far.clear();
        while i < queries.len() {
            if beyond.holds(queries[i]) {
                self.far.push(i as u32);
                i += 1;
                continue;
            }
            let (mut lo, mut hi) = (queries[i], queries[i]);
            let mut j = i + 1;
            // Batches far from every voxel point (in gaps between them) may be longer: their
            // candidates lie in a thin shell anyway.
            let ext = prev.map_or(BATCH_EXTENT, |p: u32| {
                (0.25 * dist2(queries[i], self.index.points[p as usize]).sqrt()).clamp(BATCH_EXTENT, 4.0 * BATCH_EXTENT)
            });
            let end = queries.len().min(i + BATCH_MAX);
            // Whole blocks first: a block's box (a tree of min/max, not a chain) and one test
            // stand for its queries' own tests where the batch takes all of them, which gives the
            // same batch as query by query; the query-by-query loop finds where a batch ends.
            while j + BATCH_BLOCK <= end {
                let (bl, bh) = block_box(queries[j..j + BATCH_BLOCK].try_into().expect("a whole block"));
                let (l2, h2) = (lower(bl, lo), upper(bh, hi));
                if wider_than(l2, h2, ext) || !beyond.holds_none(l2, h2) {
                    break;
                }
                (lo, hi) = (l2, h2);
                j += BATCH_BLOCK;
            }
            while j < end {
                let q = queries[j];
                // One branch a query: the stop conditions or-ed without short circuits.
                let (l2, h2) = (lower(q, lo), upper(q, hi));
                if wider_than(l2, h2, ext) | beyond.holds(q) {
                    break;
                }
                (lo, hi) = (l2, h2);
                j += 1;
            }
            self.gather::<L>(lo, hi, prev);
            self.solve::<L>(&queries[i..j], &mut out[i..j]);
            prev = Some(out[j - 1].0);
            i = j;
        }
        self.solve_beyond::<L>(queries, out);
    }

    /// The queries beyond every voxel point (in `far`): each run of consecutive ones in one sector
    /// (BATCH_MAX at most) against its sector's list, those not certain from it against
    /// [`Beyond`]'s whole list; the few whose answer is still not certain take a search of their own.
    #[inline(always)]
    fn solve_beyond<const L: usize>(&mut self, queries: &[[f32; 3]], out: &mut [(u32, f32)]) {
        let far = std::mem::take(&mut self.far);
        let b = &self.index.beyond;
        let sectors: Vec<u8> = far.iter().map(|&qi| b.sector_of(queries[qi as usize]) as u8).collect();
        let mut retry = Vec::new();
        let mut i = 0;
        while i < far.len() {
            let end = far.len().min(i + BATCH_MAX);
            let j = i + 1 + sectors[i + 1..end].iter().take_while(|&&s| s == sectors[i]).count();
            let list = b.sector_list(sectors[i] as usize);
            self.solve_far::<L>(queries, &far[i..j], list, true, out, &mut retry);
            i = j;
        }
        let mut uncertain = Vec::new();
        for block in retry.chunks(BATCH_MAX) {
            self.solve_far::<L>(queries, block, b.list.all(), false, out, &mut uncertain);
        }
        for qi in uncertain {
            let q = queries[qi as usize];
            self.gather::<L>(q, q, None);
            self.solve::<L>(&[q], std::slice::from_mut(&mut out[qi as usize]));
        }
        self.far = far;
    }

    /// The far queries `block` (BATCH_MAX at most) against `list` (of [`Beyond`]: q's sector list
    /// where `in_sector`): each certain answer into `out`, the other queries onto `rest`.
    #[inline(always)]
    fn solve_far<const L: usize>(
        &mut self,
        queries: &[[f32; 3]],
        block: &[u32],
        list: Candidates,
        in_sector: bool,
        out: &mut [(u32, f32)],
        rest: &mut Vec<u32>,
    ) {
        let padded = self.load::<L>(block.iter().map(|&qi| queries[qi as usize]));
        let q = (&self.qx[..padded], &self.qy[..padded], &self.qz[..padded]);
        solve_kernel::<L>(list, q, (&mut self.best_d[..padded], &mut self.best_i[..padded]));
        for (l, &qi) in block.iter().enumerate() {
            let (d, id) = (self.best_d[l], self.best_i[l]);
            if self.index.beyond.certain(queries[qi as usize], d, in_sector) {
                out[qi as usize] = (id, d);
            } else {
                rest.push(qi);
            }
        }
    }

    /// Up to BATCH_MAX queries into `qx`, `qy`, `qz`, padded to whole vectors of L lanes, with no
    /// best yet; returns the padded length.
    #[inline(always)]
    fn load<const L: usize>(&mut self, queries: impl Iterator<Item = [f32; 3]>) -> usize {
        let mut n = 0;
        for (j, q) in queries.enumerate() {
            (self.qx[j], self.qy[j], self.qz[j]) = (q[0], q[1], q[2]);
            n = j + 1;
        }
        let padded = n.next_multiple_of(L);
        for j in n..padded {
            (self.qx[j], self.qy[j], self.qz[j]) = (0.0, 0.0, 0.0);
        }
        self.best_d[..padded].fill(f32::INFINITY);
        self.best_i[..padded].fill(u32::MAX);
        padded
    }

    /// Each query's nearest among the candidates: candidates in the outer loop, the batch's queries
    /// (padded to whole vectors of L lanes) in the inner one; the candidates in increasing index
    /// order, so ties keep the lower index.
    #[inline(always)]
    fn solve<const L: usize>(&mut self, queries: &[[f32; 3]], out: &mut [(u32, f32)]) {
        let padded = self.load::<L>(queries.iter().copied());
        let cand = (&self.cx[..], &self.cy[..], &self.cz[..], &self.cid[..]);
        let q = (&self.qx[..padded], &self.qy[..padded], &self.qz[..padded]);
        solve_kernel::<L>(cand, q, (&mut self.best_d[..padded], &mut self.best_i[..padded]));
        for ((o, &d), &i) in out.iter_mut().zip(&self.best_d).zip(&self.best_i) {
            *o = (i, d);
        }
    }
}

type Queries<'a> = (&'a [f32], &'a [f32], &'a [f32]);
type Dest<'a> = (&'a mut Vec<f32>, &'a mut Vec<f32>, &'a mut Vec<f32>, &'a mut Vec<u32>);

/// The list entries (`src`) whose squared box distance `d` is within `u2`, in list order, into
/// the (empty) candidate vectors: every entry written, the next slot taken only where it is kept,
/// so that no branch depends on the data.
#[inline(always)]
fn compact(d: &[f32], u2: f32, (lx, ly, lz, lid): Candidates, (cx, cy, cz, cid): Dest) {
    let n = d.len();
    cx.resize(n, 0.0);
    cy.resize(n, 0.0);
    cz.resize(n, 0.0);
    cid.resize(n, 0);
    let mut m = 0;
    {
        // Plain slices, so that the stores do not make the vectors' headers reload every entry.
        let (sx, sy, sz, si) = (&mut cx[..n], &mut cy[..n], &mut cz[..n], &mut cid[..n]);
        let (lx, ly, lz, lid) = (&lx[..n], &ly[..n], &lz[..n], &lid[..n]);
        for j in 0..n {
            // m <= j < n.
            (sx[m], sy[m], sz[m], si[m]) = (lx[j], ly[j], lz[j], lid[j]);
            m += (d[j] <= u2) as usize;
        }
    }
    cx.truncate(m);
    cy.truncate(m);
    cz.truncate(m);
    cid.truncate(m);
}

/// Empties the candidate vectors, with capacity for `n` entries each.
#[cfg(target_arch = "x86_64")]
fn make_room(n: usize, (cx, cy, cz, cid): Dest) {
    for v in [cx, cy, cz] {
        v.clear();
        v.reserve(n);
    }
    cid.clear();
    cid.reserve(n);
}

/// Sets the candidate vectors' lengths to `m`.
///
/// # Safety
/// Their first m slots must have been written, within capacity.
#[cfg(target_arch = "x86_64")]
unsafe fn set_lens(m: usize, (cx, cy, cz, cid): Dest) {
    // SAFETY: as the caller guarantees.
    unsafe {
        cx.set_len(m);
        cy.set_len(m);
        cz.set_len(m);
        cid.set_len(m);
    }
}

/// [`compact`] eight entries a step: the kept lanes packed to the front by one permutation (from
/// [`crate::simd::LEFT_PACK`]) and all eight stored, the next step overwriting the ones not kept.
///
/// # Safety
/// The CPU must have AVX2 and POPCNT; the slices of `src` must be at least as long as `d`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,popcnt")]
unsafe fn compact_avx2(d: &[f32], u2: f32, (lx, ly, lz, lid): Candidates, (cx, cy, cz, cid): Dest) {
    use std::arch::x86_64::*;
    let n = d.len();
    assert!(lx.len() >= n && ly.len() >= n && lz.len() >= n && lid.len() >= n);
    make_room(n + 8, (&mut *cx, &mut *cy, &mut *cz, &mut *cid));
    let (px, py, pz, pid) = (cx.as_mut_ptr(), cy.as_mut_ptr(), cz.as_mut_ptr(), cid.as_mut_ptr());
    let reach = _mm256_set1_ps(u2);
    let (mut m, mut j) = (0usize, 0usize);
    while j + 8 <= n {
        // SAFETY: the loads read lanes j..j + 8 <= n; the stores write eight lanes from m, and
        // m <= j, so within the capacity n + 8.
        unsafe {
            let keep = _mm256_cmp_ps::<_CMP_LE_OQ>(_mm256_loadu_ps(d.as_ptr().add(j)), reach);
            let (perm, kept) = crate::simd::left_pack(keep);
            for (src, dst) in [(lx, px), (ly, py), (lz, pz)] {
                let v = _mm256_loadu_ps(src.as_ptr().add(j));
                _mm256_storeu_ps(dst.add(m), _mm256_permutevar8x32_ps(v, perm));
            }
            let id = _mm256_loadu_si256(lid.as_ptr().add(j) as *const __m256i);
            _mm256_storeu_si256(pid.add(m) as *mut __m256i, _mm256_permutevar8x32_epi32(id, perm));
            m += kept;
        }
        j += 8;
    }
    while j < n {
        // SAFETY: m <= j < n, within capacity.
        unsafe {
            (*px.add(m), *py.add(m), *pz.add(m), *pid.add(m)) = (lx[j], ly[j], lz[j], lid[j]);
        }
        m += (d[j] <= u2) as usize;
        j += 1;
    }
    // SAFETY: the first m slots of each were written above, within capacity.
    unsafe { set_lens(m, (cx, cy, cz, cid)) };
}

/// [`compact`] sixteen entries a step with compressing stores.
///
/// # Safety
/// The CPU must have AVX-512F; the slices of `src` must be at least as long as `d`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn compact_avx512(d: &[f32], u2: f32, (lx, ly, lz, lid): Candidates, (cx, cy, cz, cid): Dest) {
    use std::arch::x86_64::*;
    let n = d.len();
    debug_assert!(lx.len() >= n && ly.len() >= n && lz.len() >= n && lid.len() >= n);
    make_room(n, (&mut *cx, &mut *cy, &mut *cz, &mut *cid));
    let reach = _mm512_set1_ps(u2);
    let (mut m, mut j) = (0usize, 0usize);
    while j < n {
        let lanes: __mmask16 = if n - j >= 16 { u16::MAX } else { (1u16 << (n - j)) - 1 };
        // SAFETY: the masked loads read lanes below n only; the compressing stores write
        // keep.count_ones() lanes from m, and m + kept <= n, within the reserved capacity.
        unsafe {
            let keep =
                _mm512_mask_cmp_ps_mask::<_CMP_LE_OQ>(lanes, _mm512_maskz_loadu_ps(lanes, d.as_ptr().add(j)), reach);
            for (src, dst) in [(lx, &mut *cx), (ly, &mut *cy), (lz, &mut *cz)] {
                let v = _mm512_maskz_loadu_ps(lanes, src.as_ptr().add(j));
                _mm512_mask_compressstoreu_ps(dst.as_mut_ptr().add(m), keep, v);
            }
            let id = _mm512_maskz_loadu_epi32(lanes, lid.as_ptr().add(j) as *const i32);
            _mm512_mask_compressstoreu_epi32(cid.as_mut_ptr().add(m) as *mut i32, keep, id);
            m += keep.count_ones() as usize;
        }
        j += 16;
    }
    // SAFETY: the first m slots of each were written above, within capacity.
    unsafe { set_lens(m, (cx, cy, cz, cid)) };
}

/// One pass over a neighbourhood list (a whole number of blocks of sixteen): each entry's squared
/// distance to the box lo..=hi into `box_d2`, and the least squared distance to the point c
/// (returned). L lanes a step (compiled within [`Batches::run`] for the CPU's vectors).
#[inline(always)]
fn list_pass_kernel<const L: usize>(
    c: [f32; 3],
    lo: [f32; 3],
    hi: [f32; 3],
    (xs, ys, zs): Queries,
    box_d2: &mut [f32],
) -> f32 {
    let mut m = [f32::INFINITY; L];
    for (((x, y), z), out) in
        xs.chunks_exact(L).zip(ys.chunks_exact(L)).zip(zs.chunks_exact(L)).zip(box_d2.chunks_exact_mut(L))
    {
        let mut b = [0f32; L];
        for l in 0..L {
            let p = [x[l], y[l], z[l]];
            let d = dist2(c, p);
            m[l] = if d < m[l] { d } else { m[l] };
            let mut s = 0.0;
            for a in 0..3 {
                let t = (lo[a] - p[a]).max(p[a] - hi[a]).max(0.0);
                s += t * t;
            }
            b[l] = s;
        }
        out.copy_from_slice(&b);
    }
    m.iter().copied().fold(f32::INFINITY, |a, b| if b < a { b } else { a })
}
type Candidates<'a> = (&'a [f32], &'a [f32], &'a [f32], &'a [u32]);
type Best<'a> = (&'a mut [f32], &'a mut [u32]);

/// The inner loop of [`Batches::solve`], in plain Rust that the compiler vectorises: eight queries
/// a block, held in registers while every candidate passes. The candidates come in increasing
/// index order (every list is), so a strictly smaller distance alone replaces and ties keep the
/// lower index. Distances are [`dist2`]'s formula (no fused multiply-add, so every path rounds
/// alike).
#[inline(always)]
fn solve_kernel<const L: usize>((cx, cy, cz, cid): Candidates, (qx, qy, qz): Queries, (bd, bi): Best) {
    debug_assert!(cid.windows(2).all(|w| w[0] < w[1]), "candidates in increasing index order");
    let Some((&c0, rest)) = cid.split_first() else { return };
    let first = [cx[0], cy[0], cz[0]];
    for ((((x8, y8), z8), d8), i8) in qx
        .chunks_exact(L)
        .zip(qy.chunks_exact(L))
        .zip(qz.chunks_exact(L))
        .zip(bd.chunks_exact_mut(L))
        .zip(bi.chunks_exact_mut(L))
    {
        let x: [f32; L] = x8.try_into().expect("L lanes");
        let y: [f32; L] = y8.try_into().expect("L lanes");
        let z: [f32; L] = z8.try_into().expect("L lanes");
        let mut d = [0f32; L];
        for l in 0..L {
            let (dx, dy, dz) = (x[l] - first[0], y[l] - first[1], z[l] - first[2]);
            d[l] = dx * dx + dy * dy + dz * dz;
        }
        let mut i = [c0; L];
        for (((&px, &py), &pz), &ci) in cx[1..].iter().zip(&cy[1..]).zip(&cz[1..]).zip(rest) {
            for l in 0..L {
                let (dx, dy, dz) = (x[l] - px, y[l] - py, z[l] - pz);
                let e = dx * dx + dy * dy + dz * dz;
                // A bit blend, not `if`: that keeps d in a register (an `if` compiles to a
                // masked store to the stack, twice as slow).
                let mask = ((e < d[l]) as u32).wrapping_neg();
                d[l] = f32::from_bits((e.to_bits() & mask) | (d[l].to_bits() & !mask));
                i[l] = (ci & mask) | (i[l] & !mask);
            }
        }
        d8.copy_from_slice(&d);
        i8.copy_from_slice(&i);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::uniform;

    /// A lopsided cloud: a dense blob near the centre and the outermost points all on one side, so
    /// that queries beyond every point on the other side have an inner point as their nearest and
    /// the outer list cannot certify them (they take the search of their own).
    #[test]
    fn queries_beyond_every_point_are_exact_also_where_the_outer_list_cannot_tell() {
        let mut r = uniform(5);
        let mut pts: Vec<[f32; 3]> = (0..600).map(|_| [r() * 4.0 - 2.0, r() * 4.0 - 2.0, r()]).collect();
        pts.extend((0..400).map(|_| [18.0 + r() * 2.0, r() * 40.0 - 20.0, r()]));
        pts.push([-20.0, 0.0, 0.0]);
        let index = VoxelIndex::new(&pts).unwrap();
        let queries: Vec<[f32; 3]> = (0..400)
            .map(|i| {
                let t = i as f32 / 400.0 * std::f32::consts::TAU;
                let rad = 35.0 + (i % 7) as f32 * 9.0;
                [rad * t.cos(), rad * t.sin(), 1.5]
            })
            .collect();
        assert!(queries.iter().all(|&q| index.beyond.holds(q)));
        for (q, &(i, d2)) in queries.iter().zip(&index.nearest(&queries)) {
            let best = (0..pts.len())
                .map(|j| (dist2(*q, pts[j]), j as u32))
                .fold((f32::INFINITY, 0), |a, b| if b.0 < a.0 { b } else { a });
            assert_eq!((i, d2), (best.1, best.0), "query {q:?}");
        }
    }

    /// A disc of voxel points like a cropped scan's and rings of queries beyond it in every
    /// direction, as a scan's raw points outside its crop: most are answered from their sector's
    /// list, all exactly.
    #[test]
    fn queries_beyond_a_disc_are_exact_in_every_sector() {
        let mut r = uniform(17);
        let pts: Vec<[f32; 3]> = (0..3000)
            .map(|_| {
                let (rad, t) = (30.0 * r().sqrt(), r() * std::f32::consts::TAU);
                [rad * t.cos(), rad * t.sin(), r() * 3.0 - 1.5]
            })
            .collect();
        let index = VoxelIndex::new(&pts).unwrap();
        let queries: Vec<[f32; 3]> = (0..3000)
            .map(|i| {
                let t = (i % 1000) as f32 / 1000.0 * std::f32::consts::TAU;
                let rad = 31.0 + (i / 1000) as f32 * 20.0;
                [rad * t.cos(), rad * t.sin(), r() * 4.0 - 2.0]
            })
            .collect();
        let b = &index.beyond;
        let certain_in_sector = queries
            .iter()
            .filter(|&&q| {
                let list = b.sector_list(b.sector_of(q));
                let d = (0..list.0.len())
                    .map(|j| dist2(q, [list.0[j], list.1[j], list.2[j]]))
                    .fold(f32::INFINITY, f32::min);
                b.holds(q) && b.certain(q, d, true)
            })
            .count();
        assert!(certain_in_sector > queries.len() * 9 / 10, "{certain_in_sector} of {}", queries.len());
        // The bound behind it: a point whose sector is more than SECTOR_REACH sectors from a
        // query's lies at least the query's xy distance from the centre times sin_gap away (in xy),
        // wherever either lies.
        let mut tight = f32::INFINITY;
        for _ in 0..200_000 {
            let (rq, tq) = (30.0 + r() * 60.0, r() * std::f32::consts::TAU);
            let (rp, tp) = (40.0 * r(), r() * std::f32::consts::TAU);
            let (qx, qy) = (rq * tq.cos(), rq * tq.sin());
            let (px, py) = (rp * tp.cos(), rp * tp.sin());
            let apart = (sector(qx, qy) + SECTORS - sector(px, py)) % SECTORS;
            if apart.min(SECTORS - apart) > SECTOR_REACH {
                let d = ((qx - px).powi(2) + (qy - py).powi(2)).sqrt();
                tight = tight.min(d / (rq * b.sin_gap));
            }
        }
        // At least 1, and not loose (sin_gap is the least angle's sine, less 1e-3 radians; random
        // pairs come within a few per cent of the worst case).
        assert!((1.0..1.1).contains(&tight), "{tight}");
        for (q, &(i, d2)) in queries.iter().zip(&index.nearest(&queries)) {
            let best = (0..pts.len())
                .map(|j| (dist2(*q, pts[j]), j as u32))
                .fold((f32::INFINITY, 0), |a, b| if b.0 < a.0 { b } else { a });
            assert_eq!((i, d2), (best.1, best.0), "query {q:?}");
        }
    }

    #[test]
    fn nearest_points_equal_brute_force_along_a_ring_like_path() {
        // Voxel points scattered on a plane; queries walk circles like a scan's rings, plus far points.
        let mut r = uniform(99);
        let pts: Vec<[f32; 3]> = (0..800).map(|_| [r() * 40.0 - 20.0, r() * 40.0 - 20.0, r() * 2.0]).collect();
        let mut queries = Vec::new();
        for ring in 0..8 {
            let rad = 3.0 + ring as f32 * 4.0;
            for a in 0..2000 {
                let t = a as f32 / 2000.0 * std::f32::consts::TAU;
                queries.push([rad * t.cos(), rad * t.sin(), 0.3 * ring as f32]);
            }
        }
        queries.extend([[100.0, 0.0, 0.0], [0.0, -70.0, 5.0], [pts[5][0], pts[5][1], pts[5][2]]]);
        let index = VoxelIndex::new(&pts).unwrap();
        let got = index.nearest(&queries);
        for (q, &(i, d2)) in queries.iter().zip(&got) {
            let mut best = (f32::INFINITY, 0u32);
            for (j, p) in pts.iter().enumerate() {
                let d = dist2(*q, *p);
                if d < best.0 {
                    best = (d, j as u32);
                }
            }
            assert_eq!((i, d2), (best.1, best.0), "query {q:?}");
        }
        // The portable batch loop (four lanes, branch-free compaction) gives what the dispatched
        // one (AVX-512 or AVX2, where the CPU has it) does.
        let mut portable = vec![(0u32, f32::INFINITY); queries.len()];
        Batches::new(&index).run::<4>(&queries, &mut portable);
        assert_eq!(portable, got);
        let labels: Vec<u16> = (0..pts.len() as u16).map(|i| i % 7).collect();
        let (l, stats) = index.broadcast(&labels, &queries, 5.0, Fallback::Ignore);
        let beyond = got.iter().filter(|&&(_, d2)| d2 > 25.0).count();
        assert!(beyond > 2);
        assert_eq!(stats.beyond_radius, beyond);
        assert_eq!(l[l.len() - 3], IGNORE);
        assert_eq!(l[l.len() - 1], labels[5]);
        let (l, _) = index.broadcast(&labels, &queries, 5.0, Fallback::Nearest);
        assert_ne!(l[l.len() - 3], IGNORE);
    }
}

//! The fused kNN kernel for AVX-512 CPUs: Gram tiles computed in registers and tested against each
//! row's running threshold before anything is stored.
//!
//! Why: the sgemm-then-scan path repacks the whole feature matrix for every row block and writes
//! and rereads every Gram value; here the columns are packed once per graph into panels of 64,
//! a 6 x 64 tile of distances lives in 24 vector registers, and only the few values that can enter
//! a row's m nearest leave them.

use super::{TopM, row_norms};
use rayon::prelude::*;

/// Rows of a register tile (6 rows x 4 vectors of 16 columns: 24 accumulators of 32 registers).
const TILE_ROWS: usize = 6;
/// Columns of a packed panel.
const PANEL: usize = 64;
/// Rows a task keeps in flight: each panel (c x 64 floats, 32 KiB at c = 128) is loaded into L1
/// once and used by all of them.
const TASK_ROWS: usize = 8 * TILE_ROWS;

/// Whether this CPU runs the fused kernel.
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Columns in panels, `packed[(p * c + k) * PANEL + t] = x[p * PANEL + t][k]`, zero beyond `n`,
/// and their norms, +infinity beyond `n` so that padding never ranks.
fn pack(x: &[f32], norms: &[f32], n: usize, c: usize) -> (Vec<f32>, Vec<f32>) {
    let panels = n.div_ceil(PANEL);
    let mut packed = vec![0f32; panels * c * PANEL];
    for (j, row) in x.chunks_exact(c).enumerate() {
        let (p, t) = (j / PANEL, j % PANEL);
        for (k, &v) in row.iter().enumerate() {
            packed[(p * c + k) * PANEL + t] = v;
        }
    }
    let mut pnorms = vec![f32::INFINITY; panels * PANEL];
    pnorms[..n].copy_from_slice(norms);
    (packed, pnorms)
}

/// The ranking distance of column j for row i, as the scalar fallback and the seeds compute it.
fn dist(x: &[f32], norms: &[f32], c: usize, i: usize, j: usize) -> f32 {
    norms[j] - 2.0 * super::dot(&x[i * c..(i + 1) * c], &x[j * c..(j + 1) * c])
}

/// The graph of one batch element (`x`: `[n, c]`) into `out` (`[n, m]`, indices plus `offset`).
/// The caller has checked [`available`].
pub(super) fn element(x: &[f32], n: usize, c: usize, m: usize, offset: u32, out: &mut [u32]) {
    assert!(available(), "the fused kNN kernel needs AVX-512F");
    let norms = row_norms(x, c);
    let (packed, pnorms) = pack(x, &norms, n, c);
    out.par_chunks_mut(TASK_ROWS * m).enumerate().for_each_init(
        || Task::new(m, c),
        |task, (t, rows_out)| {
            let r0 = t * TASK_ROWS;
            let rows = rows_out.len() / m;
            task.run(x, &norms, &packed, &pnorms, n, c, m, r0, rows);
            for (r, o) in rows_out.chunks_exact_mut(m).enumerate() {
                task.tops[r].finish(|j| dist(x, &norms, c, r0 + r, j), n, o, offset);
            }
        },
    );
}

/// A task's rows in flight: their features (padded to whole tiles) and selections.
struct Task {
    xr: Vec<f32>,
    tops: Vec<TopM>,
    vals: [[f32; PANEL]; TILE_ROWS],
}

impl Task {
    fn new(m: usize, c: usize) -> Self {
        Task { xr: vec![0f32; TASK_ROWS * c], tops: vec![TopM::new(m); TASK_ROWS], vals: [[0f32; PANEL]; TILE_ROWS] }
    }

    #[allow(clippy::too_many_arguments)]
    fn run(
        &mut self,
        x: &[f32],
        norms: &[f32],
        packed: &[f32],
        pnorms: &[f32],
        n: usize,
        c: usize,
        m: usize,
        r0: usize,
        rows: usize,
    ) {
        let tiles = rows.div_ceil(TILE_ROWS);
        for r in 0..tiles * TILE_ROWS {
            // Rows past the end repeat the last one; their results are dropped.
            let src = (r0 + r).min(n - 1);
            self.xr[r * c..(r + 1) * c].copy_from_slice(&x[src * c..(src + 1) * c]);
        }
        // Start each row's threshold from its index neighbours: callers keep points in voxel order,
        // so points close in index are mostly close in space, and any m of them bound the m-th distance.
        for (r, top) in self.tops.iter_mut().enumerate().take(rows) {
            let i = r0 + r;
            let s = i.saturating_sub(m / 2).min(n - m);
            let (mut thr, mut scale) = (f32::NEG_INFINITY, norms[i]);
            for j in s..s + m {
                thr = thr.max(dist(x, norms, c, i, j));
                scale = scale.max(norms[j]);
            }
            // The kernel rounds differently (FMA, another order): a margin well above that rounding
            // keeps the m seeds themselves from falling out, which would force the whole-row fallback.
            top.start(thr + 1e-4 * (norms[i] + scale));
        }
        // The panels holding the task's own rows first (the same voxel-order argument): after
        // them, a compaction leaves each row a threshold near its final one for the other panels.
        let panels = packed.len() / (c * PANEL);
        let own = r0 / PANEL..=((r0 + rows - 1) / PANEL).min(panels - 1);
        let order = own.clone().chain((0..panels).filter(|p| !own.contains(p)));
        for (step, p) in order.enumerate() {
            if step == own.clone().count() {
                for top in self.tops.iter_mut().take(rows) {
                    top.compact();
                }
            }
            let panel = &packed[p * c * PANEL..(p + 1) * c * PANEL];
            let pn: &[f32; PANEL] = pnorms[p * PANEL..(p + 1) * PANEL].try_into().expect("panel norms");
            for tile in 0..tiles {
                let base = tile * TILE_ROWS;
                let mut thr = [f32::NEG_INFINITY; TILE_ROWS];
                for (i, t) in thr.iter_mut().enumerate() {
                    if base + i < rows {
                        *t = self.tops[base + i].thr;
                    }
                }
                let xr = &self.xr[base * c..(base + TILE_ROWS) * c];
                let masks = tile_masks(&Tile { xr, c, panel, norms: pn, thr }, &mut self.vals);
                for (i, &mask) in masks.iter().enumerate() {
                    if mask == 0 || base + i >= rows {
                        continue;
                    }
                    let top = &mut self.tops[base + i];
                    let mut mask = mask;
                    while mask != 0 {
                        let t = mask.trailing_zeros() as usize;
                        mask &= mask - 1;
                        let j = p * PANEL + t;
                        if j < n {
                            top.push(self.vals[i][t], j as u32);
                        }
                    }
                    top.compact_if_full();
                }
            }
        }
    }
}

/// One 6 x 64 tile's operands: the rows `xr` (`[6, c]`), a panel of 64 columns with their norms,
/// and the rows' thresholds.
struct Tile<'a> {
    xr: &'a [f32],
    c: usize,
    panel: &'a [f32],
    norms: &'a [f32; PANEL],
    thr: [f32; TILE_ROWS],
}

/// `vals[i][t] = |x_t|^2 - 2 <x_i, x_t>` for the tile's rows and columns; bit t of `masks[i]` says
/// `vals[i][t] <= thr[i]`. A row's values are stored only when some bit is set.
fn tile_masks(tile: &Tile, vals: &mut [[f32; PANEL]; TILE_ROWS]) -> [u64; TILE_ROWS] {
    let c = tile.c;
    assert!(tile.xr.len() >= TILE_ROWS * c && tile.panel.len() >= c * PANEL, "tile operands too short");
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: only reached through `element`, which asserts `available()` (AVX-512F); the
        // operand lengths were asserted above.
        unsafe { tile_masks_avx512(tile, vals) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = vals;
        unreachable!("the fused kernel is x86-64 only")
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn tile_masks_avx512(tile: &Tile, vals: &mut [[f32; PANEL]; TILE_ROWS]) -> [u64; TILE_ROWS] {
    let Tile { xr, c, panel, norms, thr } = *tile;
    use std::arch::x86_64::*;
    const V: usize = PANEL / 16;
    let mut acc = [[_mm512_setzero_ps(); V]; TILE_ROWS];
    let (xp, pp) = (xr.as_ptr(), panel.as_ptr());
    for k in 0..c {
        let mut b = [_mm512_setzero_ps(); V];
        for (q, bq) in b.iter_mut().enumerate() {
            // SAFETY: k * PANEL + q * 16 + 16 <= c * PANEL <= panel.len() (asserted by the caller).
            *bq = unsafe { _mm512_loadu_ps(pp.add(k * PANEL + q * 16)) };
        }
        for (i, acc_i) in acc.iter_mut().enumerate() {
            // SAFETY: i * c + k < TILE_ROWS * c <= xr.len() (asserted by the caller).
            let a = _mm512_set1_ps(unsafe { *xp.add(i * c + k) });
            for q in 0..V {
                acc_i[q] = _mm512_fmadd_ps(a, b[q], acc_i[q]);
            }
        }
    }
    let minus_two = _mm512_set1_ps(-2.0);
    let mut nv = [_mm512_setzero_ps(); V];
    for (q, nq) in nv.iter_mut().enumerate() {
        // SAFETY: q * 16 + 16 <= PANEL = norms.len().
        *nq = unsafe { _mm512_loadu_ps(norms.as_ptr().add(q * 16)) };
    }
    let mut masks = [0u64; TILE_ROWS];
    for i in 0..TILE_ROWS {
        let t = _mm512_set1_ps(thr[i]);
        let mut v = [_mm512_setzero_ps(); V];
        let mut mask = 0u64;
        for q in 0..V {
            v[q] = _mm512_fmadd_ps(acc[i][q], minus_two, nv[q]);
            mask |= (_mm512_cmp_ps_mask::<_CMP_LE_OQ>(v[q], t) as u64) << (16 * q);
        }
        if mask != 0 {
            for (q, &vq) in v.iter().enumerate() {
                // SAFETY: q * 16 + 16 <= PANEL = vals[i].len().
                unsafe { _mm512_storeu_ps(vals[i].as_mut_ptr().add(q * 16), vq) };
            }
        }
        masks[i] = mask;
    }
    masks
}

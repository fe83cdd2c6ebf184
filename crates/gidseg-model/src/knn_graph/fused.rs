//! The fused kNN kernel: Gram tiles computed in registers and tested against the running
//! thresholds before anything is stored, in three builds of the same tile ([`Isa`]): AVX-512
//! (one 6 x 48 tile in 18 zmm accumulators), AVX2 + FMA (the tile as three 6 x 16 passes in 12 ymm
//! accumulators, for the 16 registers of AVX2) and a portable one (6 x 8 passes in plain Rust that
//! the compiler vectorises for the target's baseline: SSE2 on x86-64, NEON on aarch64).
//!
//! Why: the sgemm-then-scan path repacks the whole feature matrix for every row block and writes
//! and rereads every Gram value. Here the columns are packed once per graph into panels of 48, a
//! 6 x 48 tile of dot products stays in registers, and only the few values that can enter a row's
//! m nearest leave them. Two schedules:
//! - without a seed graph, [`element_rows`]: each block of 48 rows against every panel, its own
//!   (near in voxel order, so it tightens the thresholds) first; one selection a row.
//! - with one (the previous layer's graph, whose neighbours give near-final thresholds from the
//!   start), [`element_symmetric`]: the Gram matrix is symmetric, so only the tiles on and above the
//!   diagonal are computed, and each off-diagonal tile feeds both its rows (candidates: the panel's
//!   columns) and its columns (candidates: the tile's rows): half the arithmetic. Workers take
//!   interleaved row blocks, each with its own selection for every row, merged at the end. With
//!   loose thresholds the split selections keep too many candidates, hence the first schedule.
//!
//! Both exact: every selection keeps all its candidates that can be among the row's m nearest
//! (see [`TopM`]), so the graph does not depend on the schedule, the seed, the worker count or the
//! build (up to the f32 rounding of near-ties: the portable build does not fuse its multiply-adds).

use super::{TopM, row_norms};
use rayon::prelude::*;

/// Rows of a register tile (6 rows x 3 vectors of 16 columns: 18 accumulators of 32 registers;
/// 8 rows measured the same).
const TILE_ROWS: usize = 6;
/// Columns of a packed panel, and rows of a block (so that blocks and panels pair up).
const PANEL: usize = 48;

/// The instruction set a build of the tile kernel uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Isa {
    Avx512,
    Avx2,
    Portable,
}

impl Isa {
    /// Whether this CPU runs this build.
    pub(super) fn supported(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma"),
            #[cfg(not(target_arch = "x86_64"))]
            Isa::Avx512 | Isa::Avx2 => false,
        }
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

/// Row i's starting threshold: the largest distance to its `seed` neighbours (indices plus
/// `offset`) or, without a seed, to its index neighbours (callers keep points in voxel order, so
/// points close in index are mostly close in space). Any m distinct candidates bound the m-th
/// distance; repeats in a bad seed only make the bound too tight, which `TopM::finish` detects.
#[allow(clippy::too_many_arguments)]
fn start_threshold(
    x: &[f32],
    norms: &[f32],
    n: usize,
    c: usize,
    m: usize,
    offset: u32,
    seed: Option<&[u32]>,
    i: usize,
) -> f32 {
    let (mut thr, mut scale) = (f32::NEG_INFINITY, norms[i]);
    let mut visit = |j: usize| {
        thr = thr.max(dist(x, norms, c, i, j));
        scale = scale.max(norms[j]);
    };
    match seed {
        Some(sd) => sd[i * m..(i + 1) * m].iter().for_each(|&j| visit((j - offset) as usize)),
        None => super::index_window(i, n, m).for_each(visit),
    }
    // The kernel rounds differently (FMA, another order): a margin well above that rounding
    // keeps the m seeds themselves from falling out, which would force the whole-row fallback.
    thr + 1e-4 * (norms[i] + scale)
}

/// One selection a threshold, each buffer starting with room for `cap` candidates.
fn selections(thresholds: impl Iterator<Item = f32>, m: usize, cap: usize) -> Vec<TopM> {
    thresholds
        .map(|t| {
            let mut top = TopM::with_capacity(m, cap);
            top.start(t);
            top
        })
        .collect()
}

/// The graph of one batch element (`x`: `[n, c]`) into `out` (`[n, m]`, indices plus `offset`),
/// each row block against every panel.
pub(super) fn element_rows(isa: Isa, x: &[f32], n: usize, c: usize, m: usize, offset: u32, out: &mut [u32]) {
    assert!(isa.supported(), "this CPU cannot run the {isa:?} kNN kernel");
    let norms = row_norms(x, c);
    let (packed, pnorms) = pack(x, &norms, n, c);
    let blocks = n.div_ceil(PANEL);
    out.par_chunks_mut(PANEL * m).enumerate().for_each_init(
        || (Scratch::new(c, isa), selections(std::iter::repeat_n(f32::INFINITY, PANEL), m, 4 * m + PANEL)),
        |(scratch, tops), (block, o)| {
            let r0 = block * PANEL;
            let tops = &mut tops[..o.len() / m];
            for (r, top) in tops.iter_mut().enumerate() {
                top.start(start_threshold(x, &norms, n, c, m, offset, None, r0 + r));
            }
            scratch.load_block(x, &norms, n, c, block);
            scratch.tiles(&packed, &pnorms, n, c, block, block, tops, None);
            for top in tops.iter_mut() {
                top.compact();
            }
            for p in (0..blocks).filter(|&p| p != block) {
                scratch.tiles(&packed, &pnorms, n, c, block, p, tops, None);
            }
            for (r, (o, top)) in o.chunks_exact_mut(m).zip(tops.iter_mut()).enumerate() {
                top.finish(|j| dist(x, &norms, c, r0 + r, j), n, o, offset);
            }
        },
    );
}

/// The graph of one batch element (`x`: `[n, c]`) into `out` (`[n, m]`, indices plus `offset`)
/// over the tiles on and above the diagonal, thresholds started from `seed` (`[n, m]`, indices
/// plus `offset`, checked by the caller).
#[allow(clippy::too_many_arguments)]
pub(super) fn element_symmetric(
    isa: Isa,
    x: &[f32],
    n: usize,
    c: usize,
    m: usize,
    offset: u32,
    out: &mut [u32],
    seed: &[u32],
) {
    assert!(isa.supported(), "this CPU cannot run the {isa:?} kNN kernel");
    let norms = row_norms(x, c);
    let (packed, pnorms) = pack(x, &norms, n, c);
    let blocks = n.div_ceil(PANEL);
    let seeds: Vec<f32> =
        (0..n).into_par_iter().map(|i| start_threshold(x, &norms, n, c, m, offset, Some(seed), i)).collect();
    // Phase 1, the diagonal tiles (each block against its own columns): near in space, they give
    // every row a threshold close to its final one before the long stretch.
    let mut diag = selections(seeds.into_iter(), m, 2 * m);
    diag.par_chunks_mut(PANEL).enumerate().for_each_init(
        || Scratch::new(c, isa),
        |scratch, (block, tops)| {
            scratch.load_block(x, &norms, n, c, block);
            scratch.tiles(&packed, &pnorms, n, c, block, block, tops, None);
            for top in tops.iter_mut() {
                top.compact();
            }
        },
    );
    // Phase 2, the tiles above the diagonal, each feeding its rows and (transposed) its columns.
    let workers = rayon::current_num_threads().clamp(1, blocks);
    let selections: Vec<Vec<TopM>> = (0..workers)
        .into_par_iter()
        .map(|w| {
            // A worker's selection of a row mostly holds a few candidates: buffers that grow on
            // demand keep the n selections a worker holds from costing n full buffers.
            let mut tops = selections(diag.iter().map(|d| d.thr), m, 0);
            let mut scratch = Scratch::new(c, isa);
            // Block I holds blocks - I - 1 tiles; interleaving gives the workers nearly equal shares.
            for block in (w..blocks).step_by(workers) {
                scratch.load_block(x, &norms, n, c, block);
                for p in block + 1..blocks {
                    let (lo, hi) = tops.split_at_mut(p * PANEL);
                    let rows = &mut lo[block * PANEL..(block * PANEL + PANEL).min(n)];
                    let cols = &mut hi[..PANEL.min(n - p * PANEL)];
                    scratch.tiles(&packed, &pnorms, n, c, block, p, rows, Some(cols));
                }
            }
            tops
        })
        .collect();
    out.par_chunks_mut(m).zip(diag.par_iter_mut()).enumerate().for_each(|(r, (o, top))| {
        for other in &selections {
            top.absorb(&other[r]);
        }
        top.finish(|j| dist(x, &norms, c, r, j), n, o, offset);
    });
}

/// A block's rows (features padded to whole tiles, norms) and the tile outputs.
struct Scratch {
    isa: Isa,
    xr: Vec<f32>,
    rn: [f32; PANEL],
    rows: usize,
    row_vals: [[f32; PANEL]; TILE_ROWS],
    col_vals: [[f32; PANEL]; TILE_ROWS],
}

impl Scratch {
    fn new(c: usize, isa: Isa) -> Self {
        Scratch {
            isa,
            xr: vec![0f32; PANEL * c],
            rn: [f32::INFINITY; PANEL],
            rows: 0,
            row_vals: [[0f32; PANEL]; TILE_ROWS],
            col_vals: [[0f32; PANEL]; TILE_ROWS],
        }
    }

    /// Rows of `block`; rows past the end are zero with infinite norms, so they rank nowhere.
    fn load_block(&mut self, x: &[f32], norms: &[f32], n: usize, c: usize, block: usize) {
        let r0 = block * PANEL;
        self.rows = PANEL.min(n - r0);
        self.xr.fill(0.0);
        self.xr[..self.rows * c].copy_from_slice(&x[r0 * c..(r0 + self.rows) * c]);
        self.rn = [f32::INFINITY; PANEL];
        self.rn[..self.rows].copy_from_slice(&norms[r0..r0 + self.rows]);
    }

    /// The tiles of the loaded block against panel `p`: candidates for the block's rows
    /// (`row_tops`), and with `col_tops` (off the diagonal) for the panel's columns too.
    #[allow(clippy::too_many_arguments)]
    fn tiles(
        &mut self,
        packed: &[f32],
        pnorms: &[f32],
        n: usize,
        c: usize,
        block: usize,
        p: usize,
        row_tops: &mut [TopM],
        mut col_tops: Option<&mut [TopM]>,
    ) {
        let (r0, c0, rows) = (block * PANEL, p * PANEL, self.rows);
        let cols = PANEL.min(n - c0);
        let panel = &packed[p * c * PANEL..(p + 1) * c * PANEL];
        let pn: &[f32; PANEL] = pnorms[p * PANEL..(p + 1) * PANEL].try_into().expect("panel norms");
        let mut col_thr = [f32::NEG_INFINITY; PANEL];
        if let Some(ct) = col_tops.as_deref() {
            for (t, top) in ct.iter().enumerate() {
                col_thr[t] = top.thr;
            }
        }
        for base in (0..rows).step_by(TILE_ROWS) {
            let mut row_thr = [f32::NEG_INFINITY; TILE_ROWS];
            let mut row_norms = [f32::INFINITY; TILE_ROWS];
            for i in 0..TILE_ROWS.min(rows - base) {
                row_thr[i] = row_tops[base + i].thr;
                row_norms[i] = self.rn[base + i];
            }
            let operands = Tile {
                xr: &self.xr[base * c..(base + TILE_ROWS) * c],
                c,
                panel,
                col_norms: pn,
                row_norms,
                row_thr,
                col_thr: col_tops.is_some().then_some(&col_thr),
            };
            let (row_masks, col_masks) = tile_masks(self.isa, &operands, &mut self.row_vals, &mut self.col_vals);
            for (i, &mask) in row_masks.iter().enumerate().take(rows - base) {
                if mask != 0 {
                    let top = &mut row_tops[base + i];
                    for_bits(mask, |t| {
                        if t < cols {
                            top.push(self.row_vals[i][t], (c0 + t) as u32);
                        }
                    });
                    top.compact_if_full();
                }
            }
            let Some(ct) = col_tops.as_deref_mut() else { continue };
            let touched = col_masks.iter().take(rows - base).fold(0u64, |a, &b| a | b);
            if touched == 0 {
                continue;
            }
            for (i, &mask) in col_masks.iter().enumerate().take(rows - base) {
                for_bits(mask, |t| {
                    if t < cols {
                        ct[t].push(self.col_vals[i][t], (r0 + base + i) as u32);
                    }
                });
            }
            for_bits(touched, |t| {
                if t < cols {
                    ct[t].compact_if_full();
                    col_thr[t] = ct[t].thr;
                }
            });
        }
    }
}

/// Calls `f` with the index of every set bit of `mask`, lowest first.
#[inline(always)]
fn for_bits(mut mask: u64, mut f: impl FnMut(usize)) {
    while mask != 0 {
        f(mask.trailing_zeros() as usize);
        mask &= mask - 1;
    }
}

/// One 6 x 48 tile's operands: the rows `xr` (`[6, c]`) with their norms and thresholds, and a
/// panel of 48 columns with theirs (`col_thr`: None on the diagonal, where only rows select).
struct Tile<'a> {
    xr: &'a [f32],
    c: usize,
    panel: &'a [f32],
    col_norms: &'a [f32; PANEL],
    row_norms: [f32; TILE_ROWS],
    row_thr: [f32; TILE_ROWS],
    col_thr: Option<&'a [f32; PANEL]>,
}

/// With `g = <x_i, x_t>` for the tile's rows i and columns t: `row_vals[i][t] = |x_t|^2 - 2 g`
/// (row i's distance to column t), bit t of `row_masks[i]` set where it is at most `row_thr[i]`;
/// and, off the diagonal, `col_vals[i][t] = |x_i|^2 - 2 g` (column t's distance to row i), bit t
/// of `col_masks[i]` set where it is at most `col_thr[t]`. Values are stored only under a set bit's row.
fn tile_masks(
    isa: Isa,
    tile: &Tile,
    row_vals: &mut [[f32; PANEL]; TILE_ROWS],
    col_vals: &mut [[f32; PANEL]; TILE_ROWS],
) -> ([u64; TILE_ROWS], [u64; TILE_ROWS]) {
    let c = tile.c;
    assert!(tile.xr.len() >= TILE_ROWS * c && tile.panel.len() >= c * PANEL, "tile operands too short");
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `element_rows` and `element_symmetric`, the only ways here, assert that the CPU
        // supports `isa`; the operand lengths were asserted above.
        Isa::Avx512 => unsafe { tile_masks_avx512(tile, row_vals, col_vals) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above (AVX2 and FMA detected).
        Isa::Avx2 => unsafe { tile_masks_avx2(tile, row_vals, col_vals) },
        #[cfg(not(target_arch = "x86_64"))]
        Isa::Avx512 | Isa::Avx2 => unreachable!("x86-64 kernels on another architecture"),
        Isa::Portable => tile_masks_portable(tile, row_vals, col_vals),
    }
}

/// The portable tile: six rows against eight columns at a time in fixed-size arrays (12 SSE or
/// 6 NEON accumulators), which the compiler vectorises without any target feature.
fn tile_masks_portable(
    tile: &Tile,
    row_vals: &mut [[f32; PANEL]; TILE_ROWS],
    col_vals: &mut [[f32; PANEL]; TILE_ROWS],
) -> ([u64; TILE_ROWS], [u64; TILE_ROWS]) {
    const G: usize = 8;
    let Tile { xr, c, panel, col_norms, row_norms, row_thr, col_thr } = *tile;
    let (mut row_masks, mut col_masks) = ([0u64; TILE_ROWS], [0u64; TILE_ROWS]);
    for g in (0..PANEL).step_by(G) {
        let mut acc = [[0f32; G]; TILE_ROWS];
        for k in 0..c {
            let b: &[f32; G] = panel[k * PANEL + g..k * PANEL + g + G].try_into().expect("panel group");
            for (i, acc_i) in acc.iter_mut().enumerate() {
                let a = xr[i * c + k];
                for t in 0..G {
                    acc_i[t] += a * b[t];
                }
            }
        }
        let cn: &[f32; G] = col_norms[g..g + G].try_into().expect("norm group");
        for (i, acc_i) in acc.iter().enumerate() {
            let mut v = [0f32; G];
            let mut mask = 0u64;
            for t in 0..G {
                v[t] = cn[t] - 2.0 * acc_i[t];
                mask |= ((v[t] <= row_thr[i]) as u64) << t;
            }
            if mask != 0 {
                row_vals[i][g..g + G].copy_from_slice(&v);
                row_masks[i] |= mask << g;
            }
        }
        let Some(col_thr) = col_thr else { continue };
        for (i, acc_i) in acc.iter().enumerate() {
            let mut v = [0f32; G];
            let mut mask = 0u64;
            for t in 0..G {
                v[t] = row_norms[i] - 2.0 * acc_i[t];
                mask |= ((v[t] <= col_thr[g + t]) as u64) << t;
            }
            if mask != 0 {
                col_vals[i][g..g + G].copy_from_slice(&v);
                col_masks[i] |= mask << g;
            }
        }
    }
    (row_masks, col_masks)
}

/// The AVX2 tile: the 6 x 48 tile as three passes of 6 x 16 (12 ymm accumulators, two panel
/// loads and six broadcasts per feature), each tested and stored before the next.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn tile_masks_avx2(
    tile: &Tile,
    row_vals: &mut [[f32; PANEL]; TILE_ROWS],
    col_vals: &mut [[f32; PANEL]; TILE_ROWS],
) -> ([u64; TILE_ROWS], [u64; TILE_ROWS]) {
    use std::arch::x86_64::*;
    const G: usize = 16;
    let Tile { xr, c, panel, col_norms, row_norms, row_thr, col_thr } = *tile;
    let (xp, pp) = (xr.as_ptr(), panel.as_ptr());
    let minus_two = _mm256_set1_ps(-2.0);
    // SAFETY (all loads and stores below): g + 16 <= PANEL, the length of every [f32; PANEL]
    // and of each of the c rows of the panel; i * c + k < TILE_ROWS * c <= xr.len() (asserted by
    // the caller).
    let load2 = |p: *const f32| unsafe { [_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8))] };
    let (mut row_masks, mut col_masks) = ([0u64; TILE_ROWS], [0u64; TILE_ROWS]);
    let mask2 = |a: __m256, b: __m256, ta: __m256, tb: __m256| -> u64 {
        let lo = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(a, ta)) as u32 as u64;
        let hi = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(b, tb)) as u32 as u64;
        lo | hi << 8
    };
    for g in (0..PANEL).step_by(G) {
        let mut acc = [[_mm256_setzero_ps(); 2]; TILE_ROWS];
        for k in 0..c {
            // SAFETY: see above.
            let b = load2(unsafe { pp.add(k * PANEL + g) });
            for (i, acc_i) in acc.iter_mut().enumerate() {
                // SAFETY: see above.
                let a = _mm256_set1_ps(unsafe { *xp.add(i * c + k) });
                acc_i[0] = _mm256_fmadd_ps(a, b[0], acc_i[0]);
                acc_i[1] = _mm256_fmadd_ps(a, b[1], acc_i[1]);
            }
        }
        // SAFETY: see above.
        let nv = load2(unsafe { col_norms.as_ptr().add(g) });
        for i in 0..TILE_ROWS {
            let t = _mm256_set1_ps(row_thr[i]);
            let v0 = _mm256_fmadd_ps(acc[i][0], minus_two, nv[0]);
            let v1 = _mm256_fmadd_ps(acc[i][1], minus_two, nv[1]);
            let mask = mask2(v0, v1, t, t);
            if mask != 0 {
                // SAFETY: see above.
                unsafe {
                    _mm256_storeu_ps(row_vals[i].as_mut_ptr().add(g), v0);
                    _mm256_storeu_ps(row_vals[i].as_mut_ptr().add(g + 8), v1);
                }
                row_masks[i] |= mask << g;
            }
        }
        let Some(col_thr) = col_thr else { continue };
        // SAFETY: see above.
        let ct = load2(unsafe { col_thr.as_ptr().add(g) });
        for i in 0..TILE_ROWS {
            let ni = _mm256_set1_ps(row_norms[i]);
            let v0 = _mm256_fmadd_ps(acc[i][0], minus_two, ni);
            let v1 = _mm256_fmadd_ps(acc[i][1], minus_two, ni);
            let mask = mask2(v0, v1, ct[0], ct[1]);
            if mask != 0 {
                // SAFETY: see above.
                unsafe {
                    _mm256_storeu_ps(col_vals[i].as_mut_ptr().add(g), v0);
                    _mm256_storeu_ps(col_vals[i].as_mut_ptr().add(g + 8), v1);
                }
                col_masks[i] |= mask << g;
            }
        }
    }
    (row_masks, col_masks)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn tile_masks_avx512(
    tile: &Tile,
    row_vals: &mut [[f32; PANEL]; TILE_ROWS],
    col_vals: &mut [[f32; PANEL]; TILE_ROWS],
) -> ([u64; TILE_ROWS], [u64; TILE_ROWS]) {
    use std::arch::x86_64::*;
    const V: usize = PANEL / 16;
    let Tile { xr, c, panel, col_norms, row_norms, row_thr, col_thr } = *tile;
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
    let load = |v: &[f32; PANEL]| -> [__m512; V] {
        let mut out = [_mm512_setzero_ps(); V];
        for (q, o) in out.iter_mut().enumerate() {
            // SAFETY: q * 16 + 16 <= PANEL = v.len().
            *o = unsafe { _mm512_loadu_ps(v.as_ptr().add(q * 16)) };
        }
        out
    };
    let store = |dst: &mut [f32; PANEL], v: &[__m512; V]| {
        for (q, &vq) in v.iter().enumerate() {
            // SAFETY: q * 16 + 16 <= PANEL = dst.len().
            unsafe { _mm512_storeu_ps(dst.as_mut_ptr().add(q * 16), vq) };
        }
    };
    let nv = load(col_norms);
    let mut row_masks = [0u64; TILE_ROWS];
    for i in 0..TILE_ROWS {
        let t = _mm512_set1_ps(row_thr[i]);
        let mut v = [_mm512_setzero_ps(); V];
        let mut mask = 0u64;
        for q in 0..V {
            v[q] = _mm512_fmadd_ps(acc[i][q], minus_two, nv[q]);
            mask |= (_mm512_cmp_ps_mask::<_CMP_LE_OQ>(v[q], t) as u64) << (16 * q);
        }
        if mask != 0 {
            store(&mut row_vals[i], &v);
        }
        row_masks[i] = mask;
    }
    let mut col_masks = [0u64; TILE_ROWS];
    if let Some(col_thr) = col_thr {
        let ct = load(col_thr);
        for i in 0..TILE_ROWS {
            let ni = _mm512_set1_ps(row_norms[i]);
            let mut v = [_mm512_setzero_ps(); V];
            let mut mask = 0u64;
            for q in 0..V {
                v[q] = _mm512_fmadd_ps(acc[i][q], minus_two, ni);
                mask |= (_mm512_cmp_ps_mask::<_CMP_LE_OQ>(v[q], ct[q]) as u64) << (16 * q);
            }
            if mask != 0 {
                store(&mut col_vals[i], &v);
            }
            col_masks[i] = mask;
        }
    }
    (row_masks, col_masks)
}

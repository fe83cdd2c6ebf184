//! Dynamic kNN graphs in feature space, built outside the autograd graph: plain Rust on the CPU,
//! candle's own ops on other devices.
//!
//! For each of the `n` points of a batch element, the `m` nearest points (itself included, as in
//! DGCNN) by squared Euclidean distance of their `c`-dimensional features, ranked by
//! `|x_j|^2 - 2 <x_i, x_j>` (the constant `|x_i|^2` does not change the order). The n x n matrix
//! never exists whole. [`fused`] computes register tiles of the Gram matrix and tests them against
//! each row's running threshold before they leave the registers, with AVX-512, AVX2 + FMA or
//! portable code ([`KnnKernel`]: the best the CPU runs, or `GIDSEG_KNN_KERNEL`); the other path,
//! row blocks of the Gram matrix from one sgemm each, scanned after it, remains as a choice. On a
//! GPU [`knn_graph_tensor`] builds the same graphs from tensor ops, so the features stay there.

use rayon::prelude::*;

mod fused;
mod tensor;

pub use tensor::knn_graph_tensor;

/// The path the graphs of features on `device` take, as benchmarks print it: the active
/// [`KnnKernel`] where the fused CPU kernels run, `tensor` ([`knn_graph_tensor`]) elsewhere.
pub fn path_name(device: &candle_core::Device) -> &'static str {
    if crate::device::fused_ops(device) { KnnKernel::active().name() } else { "tensor" }
}

/// Rows of the Gram matrix a task computes: enough for the sgemm to run near peak, few enough that
/// the block (`ROW_BLOCK * n` floats, 1 MiB at n = 4096) stays in L2 for the selection after it.
const ROW_BLOCK: usize = 64;

/// How the graphs of more than three features are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KnnKernel {
    /// The fused tile kernel with AVX-512F.
    FusedAvx512,
    /// The fused tile kernel with AVX2 and FMA.
    FusedAvx2,
    /// The fused tile kernel in portable Rust (vectorised for the target's baseline).
    FusedPortable,
    /// Row blocks of the Gram matrix by sgemm (the `gemm` crate), scanned after each block.
    Gemm,
}

/// The environment variable that picks a [`KnnKernel`] by its [`KnnKernel::name`].
pub const KERNEL_ENV: &str = "GIDSEG_KNN_KERNEL";

impl KnnKernel {
    pub const ALL: [KnnKernel; 4] =
        [KnnKernel::FusedAvx512, KnnKernel::FusedAvx2, KnnKernel::FusedPortable, KnnKernel::Gemm];

    /// The name benchmarks print and `GIDSEG_KNN_KERNEL` takes.
    pub fn name(self) -> &'static str {
        match self {
            KnnKernel::FusedAvx512 => "fused-avx512",
            KnnKernel::FusedAvx2 => "fused-avx2",
            KnnKernel::FusedPortable => "fused-portable",
            KnnKernel::Gemm => "gemm",
        }
    }

    pub fn from_name(name: &str) -> Option<KnnKernel> {
        KnnKernel::ALL.into_iter().find(|k| k.name() == name)
    }

    fn isa(self) -> Option<fused::Isa> {
        match self {
            KnnKernel::FusedAvx512 => Some(fused::Isa::Avx512),
            KnnKernel::FusedAvx2 => Some(fused::Isa::Avx2),
            KnnKernel::FusedPortable => Some(fused::Isa::Portable),
            KnnKernel::Gemm => None,
        }
    }

    /// Whether this CPU runs it.
    pub fn supported(self) -> bool {
        self.isa().is_none_or(fused::Isa::supported)
    }

    /// The fastest kernel this CPU runs: the fused one with the widest vectors it has.
    pub fn detect() -> KnnKernel {
        [KnnKernel::FusedAvx512, KnnKernel::FusedAvx2]
            .into_iter()
            .find(|k| k.supported())
            .unwrap_or(KnnKernel::FusedPortable)
    }

    /// The kernel every graph uses: `GIDSEG_KNN_KERNEL` where it names one this CPU runs (else a
    /// warning and [`KnnKernel::detect`]), chosen once per process.
    pub fn active() -> KnnKernel {
        static ACTIVE: std::sync::OnceLock<KnnKernel> = std::sync::OnceLock::new();
        *ACTIVE.get_or_init(|| {
            let Ok(name) = std::env::var(KERNEL_ENV) else { return KnnKernel::detect() };
            match KnnKernel::from_name(name.trim()) {
                Some(k) if k.supported() => k,
                Some(k) => {
                    tracing::warn!(
                        "{KERNEL_ENV}={name}: this CPU cannot run {}; using {}",
                        k.name(),
                        KnnKernel::detect().name()
                    );
                    KnnKernel::detect()
                }
                None => {
                    let names: Vec<&str> = KnnKernel::ALL.iter().map(|k| k.name()).collect();
                    tracing::warn!(
                        "{KERNEL_ENV}={name} is none of {}; using {}",
                        names.join(", "),
                        KnnKernel::detect().name()
                    );
                    KnnKernel::detect()
                }
            }
        })
    }
}

/// Builds the graph for `batch` elements of `n` points with `c` features each, row-major
/// `[batch, n, c]` in `x`. Returns `[batch, n, m]` neighbour indices into the flattened
/// `[batch * n]` points (element b's lie in `b*n .. (b+1)*n`), nearest first, ties to the lower index.
pub fn knn_graph(x: &[f32], batch: usize, n: usize, c: usize, m: usize) -> Vec<u32> {
    knn_graph_seeded(x, batch, n, c, m, None)
}

/// [`knn_graph`], with a hint: `seed` (`[batch, n, m]`, like the output), another graph of the same
/// points, e.g. the previous EdgeConv layer's. Its neighbours of a row are likely near in the new
/// features too, so they start the row's threshold (fewer candidates kept). The result does not
/// depend on the hint; a seed of the wrong shape or with indices out of range is ignored.
pub fn knn_graph_seeded(x: &[f32], batch: usize, n: usize, c: usize, m: usize, seed: Option<&[u32]>) -> Vec<u32> {
    let seed = seed.filter(|s| seed_fits(s, batch, n, m));
    if c == 3
        && seed.is_none()
        && let Some(g) = knn_graph_spatial(x, batch, n, m)
    {
        return g;
    }
    knn_graph_with(KnnKernel::active(), x, batch, n, c, m, seed)
}

/// Whether `seed` is a graph of `batch` elements of `n` points with `m` neighbours each, every index
/// inside its own element.
fn seed_fits(seed: &[u32], batch: usize, n: usize, m: usize) -> bool {
    seed.len() == batch * n * m
        && seed.chunks_exact(n * m).enumerate().all(|(b, e)| e.iter().all(|&j| j as usize / n == b))
}

/// The m points around point i in index order (clamped into 0..n): in voxel order mostly near in
/// space, so the largest distance to them is a good first bound on i's m-th neighbour distance.
fn index_window(i: usize, n: usize, m: usize) -> std::ops::Range<usize> {
    let s = i.saturating_sub(m / 2).min(n - m);
    s..s + m
}

/// [`knn_graph`] for three features (the first EdgeConv layer's xyz), by the geometry crate's
/// neighbour grid instead of the Gram matrix: a query then looks at the points around it, not all n.
/// Each search starts from the distance to the point's index neighbours (voxel order). Distances
/// are computed directly rather than in the Gram form, so near-ties may order differently (both are
/// exact up to f32 rounding). None where the grid refuses the points (non-finite coordinates).
pub fn knn_graph_spatial(x: &[f32], batch: usize, n: usize, m: usize) -> Option<Vec<u32>> {
    check_shapes(x, batch, n, 3, m);
    let mut out = Vec::with_capacity(batch * n * m);
    for b in 0..batch {
        let pts: Vec<[f32; 3]> = x[b * n * 3..(b + 1) * n * 3].chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
        let bounds: Vec<f32> = (0..n)
            .into_par_iter()
            .map(|i| {
                pts[index_window(i, n, m)]
                    .iter()
                    .map(|&p| gidseg_geom::neighbors::dist2(pts[i], p))
                    .fold(0f32, f32::max)
            })
            .collect();
        // Cells about twice the typical gap between consecutive points (in voxel order, mostly
        // neighbours): 0.22 m on scan 000000, where 0.1 to 2.5 m cells took 3.7 to 17.5 ms.
        let mut step: Vec<f32> = pts.windows(2).map(|w| gidseg_geom::neighbors::dist2(w[0], w[1])).collect();
        let mid = step.len() / 2;
        let typical = if step.is_empty() { 1.0 } else { *step.select_nth_unstable_by(mid, f32::total_cmp).1 };
        let cell = (2.0 * typical.sqrt()).clamp(1e-3, 1e3);
        let grid = gidseg_geom::neighbors::NeighborGrid::new(&pts, cell).ok()?;
        let offset = (b * n) as u32;
        out.extend(gidseg_geom::neighbors::knn(&grid, &pts, m, &bounds).into_iter().map(|j| j + offset));
    }
    Some(out)
}

/// [`knn_graph_seeded`] without the spatial path, by [`KnnKernel::active`].
pub fn knn_graph_fused(x: &[f32], batch: usize, n: usize, c: usize, m: usize, seed: Option<&[u32]>) -> Vec<u32> {
    knn_graph_with(KnnKernel::active(), x, batch, n, c, m, seed)
}

/// [`knn_graph_fused`] by the given kernel; one this CPU cannot run falls back to
/// [`KnnKernel::detect`].
pub fn knn_graph_with(
    kernel: KnnKernel,
    x: &[f32],
    batch: usize,
    n: usize,
    c: usize,
    m: usize,
    seed: Option<&[u32]>,
) -> Vec<u32> {
    let kernel = if kernel.supported() { kernel } else { KnnKernel::detect() };
    let seed = seed.filter(|s| seed_fits(s, batch, n, m));
    check_shapes(x, batch, n, c, m);
    let Some(isa) = kernel.isa() else { return knn_graph_gemm(x, batch, n, c, m) };
    let mut out = vec![0u32; batch * n * m];
    out.par_chunks_mut(n * m).enumerate().for_each(|(b, elem_out)| {
        let xb = &x[b * n * c..(b + 1) * n * c];
        let sb = seed.map(|s| &s[b * n * m..(b + 1) * n * m]);
        match sb {
            Some(sb) => fused::element_symmetric(isa, xb, n, c, m, (b * n) as u32, elem_out, sb),
            None => fused::element_rows(isa, xb, n, c, m, (b * n) as u32, elem_out),
        }
    });
    out
}

fn check_shapes(x: &[f32], batch: usize, n: usize, c: usize, m: usize) {
    assert_eq!(x.len(), batch * n * c, "feature buffer must be [batch, n, c]");
    assert!(m >= 1 && m <= n, "need 1 <= m <= n (m = {m}, n = {n})");
}

/// [`knn_graph`] by row blocks of the Gram matrix from the `gemm` crate, scanned after each sgemm.
pub fn knn_graph_gemm(x: &[f32], batch: usize, n: usize, c: usize, m: usize) -> Vec<u32> {
    check_shapes(x, batch, n, c, m);
    let norms = row_norms(x, c);
    let mut out = vec![0u32; batch * n * m];
    out.par_chunks_mut(n * m).enumerate().for_each(|(b, elem_out)| {
        let xb = &x[b * n * c..(b + 1) * n * c];
        let nb = &norms[b * n..(b + 1) * n];
        let offset = (b * n) as u32;
        elem_out.par_chunks_mut(ROW_BLOCK * m).enumerate().for_each_init(
            || (vec![0f32; ROW_BLOCK * n], TopM::new(m)),
            |(gram, top), (blk, rows_out)| {
                let r0 = blk * ROW_BLOCK;
                let rows = rows_out.len() / m;
                gram_rows(xb, n, c, r0, rows, gram);
                for r in 0..rows {
                    let row = &gram[r * n..(r + 1) * n];
                    let (done, rest) = rows_out.split_at_mut(r * m);
                    // Consecutive rows are usually near each other (callers keep samples in voxel
                    // order), so the previous row's neighbours are a good first guess.
                    let previous = (r > 0).then(|| &done[(r - 1) * m..]);
                    select_top_m(top, row, nb, previous, offset);
                    top.finish(|j| nb[j] - 2.0 * row[j], n, &mut rest[..m], offset);
                }
            },
        );
    });
    out
}

/// `|x_j|^2` of each row of a `[rows, c]` buffer.
fn row_norms(x: &[f32], c: usize) -> Vec<f32> {
    x.chunks_exact(c).map(|r| dot(r, r)).collect()
}

/// A dot product in eight independent lanes: a single running sum would wait one add latency an
/// element (the compiler may not reorder float sums).
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(p, q)| p * q).sum();
    for (pa, pb) in ca.zip(cb) {
        for l in 0..8 {
            lanes[l] += pa[l] * pb[l];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// `gram[r * n + j] = <x[r0 + r], x[j]>` for `r < rows`, by one single-threaded sgemm.
fn gram_rows(x: &[f32], n: usize, c: usize, r0: usize, rows: usize, gram: &mut [f32]) {
    assert!(gram.len() >= rows * n && x.len() == n * c && r0 + rows <= n);
    // SAFETY: the bounds above cover every element gemm touches: dst is rows x n row-major inside
    // `gram`, lhs is rows x c row-major inside `x` from row r0, rhs is x transposed (c x n).
    unsafe {
        gemm::gemm(
            rows,
            n,
            c,
            gram.as_mut_ptr(),
            1,
            n as isize,
            false,
            x.as_ptr().add(r0 * c),
            1,
            c as isize,
            x.as_ptr(),
            c as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

crate::simd::dispatch_avx2! {
    fn select_top_m(top: &mut TopM, gram_row: &[f32], norms: &[f32], previous: Option<&[u32]>, offset: u32) {
        top.select(gram_row, norms, previous, offset)
    }
}

/// A selection of the `m` smallest (distance, index) pairs of a row. Candidates at or below a
/// threshold are appended to a buffer; when it fills, a partial sort keeps the `m` best and
/// tightens the threshold. Appending costs a store, where a sorted insert would shift m entries
/// each time (about m ln(n/m) inserts a row when rows come in random order).
///
/// Exact whenever the starting threshold is at least the row's m-th smallest distance (then every
/// one of the m smallest is appended); [`TopM::finish`] detects the other case (fewer than m
/// candidates held) and ranks the whole row instead.
#[derive(Debug, Clone)]
struct TopM {
    m: usize,
    /// The current threshold: a candidate at or below it is appended.
    thr: f32,
    /// Candidates as [`key`]s: one integer compare orders them by (distance, index).
    buf: Vec<u64>,
}

/// Buffer capacity, in multiples of m: larger compacts less often but holds more losers.
const BUFFER_FACTOR: usize = 4;

/// A candidate as one integer ordered like (distance by `f32::total_cmp`, then index).
#[inline(always)]
fn key(d: f32, j: u32) -> u64 {
    let b = d.to_bits();
    let ordered = if b >> 31 == 1 { !b } else { b | 0x8000_0000 };
    (ordered as u64) << 32 | j as u64
}

/// The distance of a [`key`].
#[inline(always)]
fn key_distance(k: u64) -> f32 {
    let u = (k >> 32) as u32;
    f32::from_bits(if u >> 31 == 1 { u & 0x7fff_ffff } else { !u })
}

impl TopM {
    fn new(m: usize) -> Self {
        Self::with_capacity(m, BUFFER_FACTOR * m + 64)
    }

    /// A selection whose buffer starts with room for `cap` candidates (it grows when needed).
    fn with_capacity(m: usize, cap: usize) -> Self {
        TopM { m, thr: f32::INFINITY, buf: Vec::with_capacity(cap) }
    }

    /// Starts a row with the threshold `thr` (the largest distance of any m distinct candidates).
    #[inline(always)]
    fn start(&mut self, thr: f32) {
        self.thr = thr;
        self.buf.clear();
    }

    /// Appends a candidate already known to be at or below the threshold; compacts when full.
    #[inline(always)]
    fn push(&mut self, d: f32, j: u32) {
        self.buf.push(key(d, j));
    }

    /// Compacts when the buffer is full: keeps the m smallest and tightens the threshold.
    #[inline(always)]
    fn compact_if_full(&mut self) {
        if self.buf.len() >= BUFFER_FACTOR * self.m {
            self.compact();
        }
    }

    fn compact(&mut self) {
        let m = self.m;
        if self.buf.len() > m {
            self.buf.select_nth_unstable(m - 1);
            self.buf.truncate(m);
        }
        if self.buf.len() == m {
            self.thr = key_distance(*self.buf.iter().max().expect("m >= 1"));
        }
    }

    /// Takes over another selection's candidates for the same row (both exact for their columns).
    fn absorb(&mut self, other: &TopM) {
        self.buf.extend_from_slice(&other.buf);
        self.compact_if_full();
    }

    /// Ends the row: writes the m nearest, nearest first, into `out` (plus `offset`). Where fewer
    /// than m candidates were held (a starting threshold below the m-th distance by rounding, or
    /// NaN features), ranks every column by `dist` instead, NaN last.
    fn finish(&mut self, dist: impl Fn(usize) -> f32, n: usize, out: &mut [u32], offset: u32) {
        let m = self.m;
        if self.buf.len() < m {
            self.buf.clear();
            self.buf.extend((0..n).map(|j| key(dist(j), j as u32)));
        }
        self.compact();
        self.buf.sort_unstable();
        for (o, &k) in out.iter_mut().zip(&self.buf) {
            *o = k as u32 + offset;
        }
    }

    /// Scans one Gram row (inlined into the AVX2 build of [`select_top_m`]), starting from the
    /// previous row's neighbours when `seeded`, else from the first m columns.
    #[inline(always)]
    fn select(&mut self, gram_row: &[f32], norms: &[f32], previous: Option<&[u32]>, offset: u32) {
        let (m, n) = (self.m, gram_row.len());
        let dist = |j: u32| norms[j as usize] - 2.0 * gram_row[j as usize];
        // Any m distinct candidates bound the m-th smallest distance from above.
        let thr = if let Some(previous) = previous {
            previous.iter().map(|&j| dist(j - offset)).fold(f32::NEG_INFINITY, f32::max)
        } else {
            (0..m as u32).map(dist).fold(f32::NEG_INFINITY, f32::max)
        };
        self.start(thr);
        // Most candidates lose to the threshold: test a chunk lane-wise first (fixed size, so it
        // vectorises), and walk the chunk only when something in it can enter.
        const CHUNK: usize = 16;
        let mut j0 = 0;
        while j0 + CHUNK <= n {
            let g: &[f32; CHUNK] = gram_row[j0..j0 + CHUNK].try_into().expect("chunk");
            let nn: &[f32; CHUNK] = norms[j0..j0 + CHUNK].try_into().expect("chunk");
            let mut vals = [0f32; CHUNK];
            for t in 0..CHUNK {
                vals[t] = nn[t] - 2.0 * g[t];
            }
            // A lane-wise mask, not a running minimum: a serial min chain would cost a latency a lane.
            let thr = self.thr;
            let mut mask = 0u32;
            for (t, &v) in vals.iter().enumerate() {
                mask |= ((v <= thr) as u32) << t;
            }
            if mask != 0 {
                while mask != 0 {
                    let t = mask.trailing_zeros() as usize;
                    mask &= mask - 1;
                    self.push(vals[t], (j0 + t) as u32);
                }
                self.compact_if_full();
            }
            j0 += CHUNK;
        }
        for j in j0..n {
            let v = norms[j] - 2.0 * gram_row[j];
            if v <= self.thr {
                self.push(v, j as u32);
            }
        }
    }
}

/// The same graph by brute force in f64: the reference for tests and the one-element fallback.
pub fn knn_graph_brute_force(x: &[f32], batch: usize, n: usize, c: usize, m: usize) -> Vec<u32> {
    let mut out = Vec::with_capacity(batch * n * m);
    for b in 0..batch {
        let xb = &x[b * n * c..(b + 1) * n * c];
        for i in 0..n {
            let mut d: Vec<(f64, u32)> = (0..n)
                .map(|j| {
                    let s: f64 = (0..c).map(|k| (xb[i * c + k] as f64 - xb[j * c + k] as f64).powi(2)).sum();
                    (s, j as u32)
                })
                .collect();
            d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            out.extend(d[..m].iter().map(|(_, j)| j + (b * n) as u32));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_features(batch: usize, n: usize, c: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..batch * n * c).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    fn sq_dist(x: &[f32], c: usize, i: usize, j: usize) -> f64 {
        (0..c).map(|k| (x[i * c + k] as f64 - x[j * c + k] as f64).powi(2)).sum()
    }

    type GraphFn = Box<dyn Fn(&[f32], usize, usize, usize, usize) -> Vec<u32>>;

    /// Every kernel this CPU runs, each unseeded and (the symmetric schedule) seeded with the
    /// sgemm path's graph of the same features. A CPU without AVX-512 or AVX2 tests fewer.
    fn kernel_paths() -> Vec<(String, GraphFn)> {
        let mut p: Vec<(String, GraphFn)> = vec![("gemm".into(), Box::new(knn_graph_gemm))];
        for k in KnnKernel::ALL.into_iter().filter(|k| k.supported() && *k != KnnKernel::Gemm) {
            p.push((k.name().into(), Box::new(move |x, b, n, c, m| knn_graph_with(k, x, b, n, c, m, None))));
            p.push((
                format!("{}-seeded", k.name()),
                Box::new(move |x, b, n, c, m| knn_graph_with(k, x, b, n, c, m, Some(&knn_graph_gemm(x, b, n, c, m)))),
            ));
        }
        p
    }

    /// Every path, the spatial one included where there are three features.
    fn paths_for(c: usize) -> Vec<(String, GraphFn)> {
        let mut p = kernel_paths();
        if c == 3 {
            p.push((
                "spatial".into(),
                Box::new(|x, batch, n, _c, m| knn_graph_spatial(x, batch, n, m).expect("finite points")),
            ));
        }
        p
    }

    #[test]
    fn every_x86_kernel_runs_where_its_features_are_detected() {
        assert!(KnnKernel::FusedPortable.supported() && KnnKernel::Gemm.supported());
        assert!(KnnKernel::detect().supported());
        for k in KnnKernel::ALL {
            assert_eq!(KnnKernel::from_name(k.name()), Some(k));
        }
        #[cfg(target_arch = "x86_64")]
        {
            assert_eq!(
                KnnKernel::FusedAvx2.supported(),
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            );
            assert_eq!(KnnKernel::FusedAvx512.supported(), std::is_x86_feature_detected!("avx512f"));
            if std::is_x86_feature_detected!("avx512f") {
                assert_eq!(KnnKernel::detect(), KnnKernel::FusedAvx512);
            }
        }
    }

    /// The three builds of the tile give the same graph on features whose dot products are exact
    /// in f32 (small integers), where no rounding can break a tie differently.
    #[test]
    fn the_kernel_builds_agree_index_for_index_on_exact_features() {
        let (batch, n, c, m) = (2, 211, 24, 16);
        let x: Vec<f32> = (0..batch * n * c).map(|i| ((i * 7919) % 9) as f32 - 4.0).collect();
        let want = knn_graph_brute_force(&x, batch, n, c, m);
        for (name, path) in kernel_paths() {
            assert_eq!(path(&x, batch, n, c, m), want, "{name}");
        }
    }

    /// Every fast path's neighbours must be as near as brute force's, up to f32 rounding of the
    /// Gram-matrix form (an exact index match would fail on near-ties, which are legitimate). The
    /// sizes cross the fused kernel's tile (8 rows) and panel / block (48) boundaries, with one
    /// block and several; random rows defeat the index-neighbour seeds, so the buffers compact many times.
    #[test]
    fn matches_brute_force_on_random_features() {
        for ((batch, n, c, m), (name, path)) in
            [(1, 300, 3, 20), (2, 257, 64, 20), (1, 130, 128, 7), (1, 20, 5, 20), (1, 70, 1, 70)]
                .into_iter()
                .flat_map(|s| paths_for(s.2).into_iter().map(move |p| (s, p)))
        {
            println!("{name}: batch {batch}, n {n}, c {c}, m {m}");
            let x = random_features(batch, n, c, (n * c) as u64);
            let fast = path(&x, batch, n, c, m);
            let brute = knn_graph_brute_force(&x, batch, n, c, m);
            for row in 0..batch * n {
                let f = &fast[row * m..(row + 1) * m];
                let b = &brute[row * m..(row + 1) * m];
                assert_eq!(f[0], row as u32, "a point is its own nearest neighbour");
                let kth = sq_dist(&x, c, row, b[m - 1] as usize);
                for k in 0..m {
                    let df = sq_dist(&x, c, row, f[k] as usize);
                    let db = sq_dist(&x, c, row, b[k] as usize);
                    assert!((df - db).abs() <= 1e-4 * (1.0 + kth), "row {row} rank {k}: {df} vs {db}");
                    assert!(f[k] / n as u32 == (row / n) as u32, "neighbour from another batch element");
                }
                let mut sorted = f.to_vec();
                sorted.sort();
                sorted.dedup();
                assert_eq!(sorted.len(), m, "duplicate neighbours in row {row}");
            }
        }
    }

    #[test]
    fn integer_grid_matches_brute_force_exactly() {
        // Exact arithmetic (small integers): the orders, ties included, must agree index for index.
        let n = 200;
        let x: Vec<f32> = (0..n).flat_map(|i| [(i % 10) as f32, (i / 10) as f32, ((i * 7) % 3) as f32]).collect();
        for (name, path) in paths_for(3) {
            assert_eq!(path(&x, 1, n, 3, 9), knn_graph_brute_force(&x, 1, n, 3, 9), "{name}");
        }
    }

    /// The seed only starts the thresholds: a good one (the graph of nearby features), a bad one
    /// (random rows, repeated indices) and one out of range all give the unseeded graph exactly,
    /// and so do other worker counts.
    #[test]
    fn the_seed_and_the_worker_count_do_not_change_the_graph() {
        let (batch, n, c, m) = (2, 300, 16, 20);
        let x = random_features(batch, n, c, 11);
        let nearby: Vec<f32> = x.iter().enumerate().map(|(i, v)| v + 0.05 * ((i * 7919) % 13) as f32 / 13.0).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let bad: Vec<u32> = (0..batch * n * m).map(|i| (i / (n * m) * n) as u32 + rng.random_range(0..3)).collect();
        let out_of_range = vec![u32::MAX; batch * n * m];
        for k in KnnKernel::ALL.into_iter().filter(|k| k.supported() && *k != KnnKernel::Gemm) {
            let graph = |x: &[f32], seed: Option<&[u32]>| knn_graph_with(k, x, batch, n, c, m, seed);
            let plain = graph(&x, None);
            let good = graph(&nearby, None);
            for seed in [&good, &bad, &out_of_range] {
                assert_eq!(graph(&x, Some(seed)), plain, "{}", k.name());
            }
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                assert_eq!(pool.install(|| graph(&x, Some(&good))), plain, "{}, {threads} threads", k.name());
            }
        }
    }

    #[test]
    fn keys_order_like_total_cmp_then_index() {
        let ds = [f32::NEG_INFINITY, -3.5, -1e-30, -0.0, 0.0, 1e-30, 2.0, 7.25, f32::INFINITY, f32::NAN];
        for &a in &ds {
            assert!(key_distance(key(a, 9)).total_cmp(&a).is_eq(), "{a} round trip");
            for &b in &ds {
                for (i, j) in [(1u32, 2u32), (2, 1), (5, 5)] {
                    let want = a.total_cmp(&b).then(i.cmp(&j));
                    assert_eq!(key(a, i).cmp(&key(b, j)), want, "({a}, {i}) vs ({b}, {j})");
                }
            }
        }
    }

    /// A NaN feature row ranks nowhere for the others and still gets m distinct neighbours itself
    /// (the whole-row fallback), on both paths.
    #[test]
    fn nan_rows_still_get_m_distinct_neighbours() {
        let (n, c, m) = (100, 4, 10);
        let mut x = random_features(1, n, c, 3);
        x[17 * c] = f32::NAN;
        for (name, path) in kernel_paths() {
            let g = path(&x, 1, n, c, m);
            for row in 0..n {
                let mut r = g[row * m..(row + 1) * m].to_vec();
                assert!(row == 17 || !r.contains(&17), "{name}: row {row} picked the NaN point");
                r.sort();
                r.dedup();
                assert_eq!(r.len(), m, "{name}: row {row}");
            }
        }
    }
}

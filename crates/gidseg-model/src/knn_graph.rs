//! Dynamic kNN graphs in feature space, built outside the autograd graph in plain Rust.
//!
//! For each of the `n` points of a batch element, the `m` nearest points (itself included, as in
//! DGCNN) by squared Euclidean distance of their `c`-dimensional features. Distances come from row
//! blocks of the Gram matrix (one sgemm each) fused with a top-m selection, so the n x n matrix never
//! exists whole: memory stays at one block a thread, and the cores work on separate blocks.

use rayon::prelude::*;

/// Rows of the Gram matrix a task computes: enough for the sgemm to run near peak, few enough that
/// the block (`ROW_BLOCK * n` floats, 1 MiB at n = 4096) stays in L2 for the selection after it.
const ROW_BLOCK: usize = 64;

/// Builds the graph for `batch` elements of `n` points with `c` features each, row-major
/// `[batch, n, c]` in `x`. Returns `[batch, n, m]` neighbour indices into the flattened
/// `[batch * n]` points (element b's lie in `b*n .. (b+1)*n`), nearest first, ties to the lower index.
pub fn knn_graph(x: &[f32], batch: usize, n: usize, c: usize, m: usize) -> Vec<u32> {
    assert_eq!(x.len(), batch * n * c, "feature buffer must be [batch, n, c]");
    assert!(m >= 1 && m <= n, "need 1 <= m <= n (m = {m}, n = {n})");
    let norms: Vec<f32> = x.chunks_exact(c).map(|r| r.iter().map(|v| v * v).sum()).collect();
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
                    // Consecutive rows are usually near each other (callers keep samples in voxel
                    // order), so the previous row's neighbours are a good first guess.
                    top.seed_from_previous = r > 0;
                    select_top_m(top, &gram[r * n..(r + 1) * n], nb);
                    for (o, j) in rows_out[r * m..(r + 1) * m].iter_mut().zip(&top.j) {
                        *o = j + offset;
                    }
                }
            },
        );
    });
    out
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
    fn select_top_m(top: &mut TopM, gram_row: &[f32], norms: &[f32]) {
        top.select(gram_row, norms)
    }
}

/// A selection of the `m` smallest (distance, index) pairs of a row. Candidates at or below a
/// threshold are appended to a buffer; when it fills, a partial sort keeps the `m` best and
/// tightens the threshold. Appending costs a store, where a sorted insert would shift m entries
/// each time (about m ln(n/m) inserts a row when rows come in random order).
struct TopM {
    m: usize,
    /// The selected indices of the last row, nearest first, ties to the lower index.
    j: Vec<u32>,
    /// Start the threshold from the neighbours left by the previous row instead of the first m candidates.
    seed_from_previous: bool,
    buf: Vec<(f32, u32)>,
}

/// Buffer capacity, in multiples of m: larger compacts less often but holds more losers.
const BUFFER_FACTOR: usize = 4;

impl TopM {
    fn new(m: usize) -> Self {
        TopM { m, j: Vec::with_capacity(m), seed_from_previous: false, buf: Vec::with_capacity(BUFFER_FACTOR * m + 16) }
    }

    /// Keeps the m smallest of the buffer by (distance, index) and returns the new threshold.
    #[inline(always)]
    fn compact(&mut self) -> f32 {
        let m = self.m;
        let by = |a: &(f32, u32), b: &(f32, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        if self.buf.len() > m {
            self.buf.select_nth_unstable_by(m - 1, by);
            self.buf.truncate(m);
        }
        self.buf.iter().fold(f32::NEG_INFINITY, |t, e| t.max(e.0))
    }

    /// Selects over one Gram row (inlined into the AVX2 build of [`select_top_m`]): the distance to j is `|x_j|^2 - 2 <x_i, x_j>` (+ the constant
    /// `|x_i|^2`, which does not change the order).
    #[inline(always)]
    fn select(&mut self, gram_row: &[f32], norms: &[f32]) {
        let (m, n) = (self.m, gram_row.len());
        let dist = |j: u32| norms[j as usize] - 2.0 * gram_row[j as usize];
        // Any m distinct candidates bound the m-th smallest distance from above.
        let mut thr = if self.seed_from_previous && self.j.len() == m {
            self.j.iter().map(|&j| dist(j)).fold(f32::NEG_INFINITY, f32::max)
        } else {
            (0..m as u32).map(dist).fold(f32::NEG_INFINITY, f32::max)
        };
        self.buf.clear();
        let cap = BUFFER_FACTOR * m;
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
            let mut mask = 0u32;
            for (t, &v) in vals.iter().enumerate() {
                mask |= ((v <= thr) as u32) << t;
            }
            if mask != 0 {
                while mask != 0 {
                    let t = mask.trailing_zeros() as usize;
                    mask &= mask - 1;
                    self.buf.push((vals[t], (j0 + t) as u32));
                }
                if self.buf.len() >= cap {
                    thr = self.compact();
                }
            }
            j0 += CHUNK;
        }
        for j in j0..n {
            let v = norms[j] - 2.0 * gram_row[j];
            if v <= thr {
                self.buf.push((v, j as u32));
            }
        }
        self.compact();
        self.buf.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        self.j.clear();
        self.j.extend(self.buf.iter().map(|e| e.1));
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

    /// The fast graph's neighbours must be as near as brute force's, up to f32 rounding of the
    /// Gram-matrix form (an exact index match would fail on near-ties, which are legitimate).
    #[test]
    fn matches_brute_force_on_random_features() {
        for (batch, n, c, m) in [(1, 300, 3, 20), (2, 257, 64, 20), (1, 130, 128, 7), (1, 20, 5, 20)] {
            let x = random_features(batch, n, c, (n * c) as u64);
            let fast = knn_graph(&x, batch, n, c, m);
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
        assert_eq!(knn_graph(&x, 1, n, 3, 9), knn_graph_brute_force(&x, 1, n, 3, 9));
    }
}

//! `Graph`: the neighbour lists of one dynamic kNN graph, shared by the kernels that read it.

use candle_core::{Device, Result, Tensor};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

/// Nanoseconds spent in [`Graph::knn`], summed over callers, for the benchmarks' breakdown.
static KNN_NANOS: AtomicU64 = AtomicU64::new(0);

/// Time spent building kNN graphs so far in this process (summed over concurrent callers).
pub fn knn_build_time() -> std::time::Duration {
    std::time::Duration::from_nanos(KNN_NANOS.load(Ordering::Relaxed))
}

/// `m` neighbours a row, row-major `[rows * m]`, indices into the source rows.
#[derive(Debug, Clone)]
pub struct Graph {
    pub idx: Arc<Vec<u32>>,
    pub m: usize,
}

impl Graph {
    pub fn new(idx: Vec<u32>, m: usize) -> Self {
        assert!(m > 0 && idx.len().is_multiple_of(m), "graph index length must be a multiple of m");
        Graph { idx: Arc::new(idx), m }
    }

    /// The kNN graph of `x` (`[batch * n, c]`, no gradient) in its own feature space.
    pub fn knn(x: &Tensor, batch: usize, m: usize) -> Result<Graph> {
        Self::knn_seeded(x, batch, m, None)
    }

    /// [`Graph::knn`] with another graph of the same rows (the previous layer's) as a starting hint
    /// for the search; the result does not depend on it (see [`crate::knn_graph::knn_graph_seeded`]).
    pub fn knn_seeded(x: &Tensor, batch: usize, m: usize, prev: Option<&Graph>) -> Result<Graph> {
        let (rows, c) = x.dims2()?;
        let n = rows / batch;
        let data = x.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let t = std::time::Instant::now();
        // knn_graph_seeded ignores a previous graph of another shape itself.
        let seed = prev.map(|p| p.idx.as_slice());
        let idx = crate::knn_graph::knn_graph_seeded(&data, batch, n, c, m.min(n), seed);
        KNN_NANOS.fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
        Ok(Graph::new(idx, m.min(n)))
    }

    pub fn rows(&self) -> usize {
        self.idx.len() / self.m
    }

    /// The indices as a `u32` tensor of shape `[rows * m]`, for candle's own gather ops.
    pub fn index_tensor(&self, device: &Device) -> Result<Tensor> {
        Tensor::from_slice(self.idx.as_slice(), self.idx.len(), device)
    }
}

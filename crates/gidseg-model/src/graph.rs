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
    /// The same indices as a tensor on the device that built them, where that is not the CPU's fused
    /// path (a GPU), so that the gathers need not upload them again.
    on_device: Option<Tensor>,
}

impl Graph {
    pub fn new(idx: Vec<u32>, m: usize) -> Self {
        assert!(m > 0 && idx.len().is_multiple_of(m), "graph index length must be a multiple of m");
        Graph { idx: Arc::new(idx), m, on_device: None }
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
        if !crate::device::fused_ops(x.device()) {
            // The features stay on their device; the indices (4 m bytes a row) come back for the host copy.
            let t = std::time::Instant::now();
            let on_device = crate::knn_graph::knn_graph_tensor(x, batch, m)?;
            let idx = on_device.to_vec1::<u32>()?;
            KNN_NANOS.fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
            return Ok(Graph { idx: Arc::new(idx), m: m.min(n), on_device: Some(on_device) });
        }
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
        if let Some(t) = self.on_device.as_ref().filter(|t| t.device().same_device(device)) {
            return Ok(t.clone());
        }
        Tensor::from_slice(self.idx.as_slice(), self.idx.len(), device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Where the generic ops run (as on a GPU), the graph comes from the tensor path and keeps its
    /// index tensor for the gathers; on exact features it is the fused path's graph.
    #[test]
    fn the_generic_path_builds_the_same_graph_and_keeps_its_indices() {
        let (n, c, m) = (150, 12, 10);
        let v: Vec<f32> = (0..2 * n * c).map(|i| ((i * 7919) % 9) as f32 - 4.0).collect();
        let x = Tensor::from_vec(v, (2 * n, c), &Device::Cpu).unwrap();
        let fused = Graph::knn(&x, 2, m).unwrap();
        let generic = crate::device::with_generic_ops(|| Graph::knn(&x, 2, m).unwrap());
        assert!(fused.on_device.is_none());
        let kept = generic.on_device.as_ref().expect("the tensor path keeps its indices");
        assert_eq!(generic.idx, fused.idx);
        assert_eq!(kept.to_vec1::<u32>().unwrap(), *generic.idx);
        let t = generic.index_tensor(&Device::Cpu).unwrap();
        assert_eq!(t.id(), kept.id(), "index_tensor hands out the kept tensor");
    }
}

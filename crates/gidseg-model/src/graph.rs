//! `Graph`: the neighbour lists of one dynamic kNN graph, shared by the kernels that read it.

use candle_core::{Device, Result, Tensor};
use std::sync::Arc;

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
        let (rows, c) = x.dims2()?;
        let n = rows / batch;
        let data = x.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        Ok(Graph::new(crate::knn_graph::knn_graph(&data, batch, n, c, m.min(n)), m.min(n)))
    }

    pub fn rows(&self) -> usize {
        self.idx.len() / self.m
    }

    /// The indices as a `u32` tensor of shape `[rows * m]`, for candle's own gather ops.
    pub fn index_tensor(&self, device: &Device) -> Result<Tensor> {
        Tensor::from_slice(self.idx.as_slice(), self.idx.len(), device)
    }
}

//! The kNN graphs from candle's own tensor ops, on the device the features live on (a GPU).
//!
//! Block by block of rows, the ranking key `|x_j|^2 - 2 <x_i, x_j>` of the fused CPU kernels comes
//! from one matmul, and `m` rounds of argmin each take a row's nearest remaining point and mask it
//! out. Nothing leaves the device; the work is `m` passes over an `rows x n` block, which a GPU
//! does in well under the time of copying the features to the host and back.

use candle_core::{DType, Result, Tensor, bail};

/// Rows a block ranks at once: `ROWS x n` floats (16 MiB at n = 4096).
const ROWS: usize = 1024;

/// The graph of `x` (`[batch * n, c]`, any float dtype, any device): `[batch * n * m]` u32 indices
/// into the rows, a row's nearest first, on `x`'s device. The same graph as
/// [`super::knn_graph`] wherever the distances are exact; near-ties may order differently.
pub fn knn_graph_tensor(x: &Tensor, batch: usize, m: usize) -> Result<Tensor> {
    let (rows, _c) = x.dims2()?;
    if batch == 0 || !rows.is_multiple_of(batch) || rows == 0 {
        bail!("knn graph: {rows} rows do not split into {batch} batch elements");
    }
    let n = rows / batch;
    let m = m.min(n);
    let dev = x.device();
    let x = x.detach().to_dtype(DType::F32)?;
    let cols = Tensor::arange(0u32, n as u32, dev)?.unsqueeze(0)?;
    let inf = Tensor::new(f32::INFINITY, dev)?;
    let mut blocks = Vec::with_capacity(batch * n.div_ceil(ROWS));
    for b in 0..batch {
        let xb = x.narrow(0, b * n, n)?;
        let xt = xb.t()?.contiguous()?;
        let sq = xb.sqr()?.sum_keepdim(1)?.t()?;
        let offset = Tensor::new((b * n) as u32, dev)?;
        for r0 in (0..n).step_by(ROWS) {
            let h = ROWS.min(n - r0);
            let mut key = sq.broadcast_sub(&(xb.narrow(0, r0, h)?.matmul(&xt)? * 2.0)?)?;
            let masked = inf.broadcast_as((h, n))?;
            let mut picks = Vec::with_capacity(m);
            for _ in 0..m {
                let nearest = key.argmin_keepdim(1)?;
                key = cols.broadcast_eq(&nearest)?.where_cond(&masked, &key)?;
                picks.push(nearest);
            }
            blocks.push(Tensor::cat(&picks, 1)?.broadcast_add(&offset)?);
        }
    }
    Tensor::cat(&blocks, 0)?.flatten_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// On features whose dot products are exact in f32 (small integers, many ties), the tensor
    /// path gives the brute-force graph index for index, ties to the lower index, across batch
    /// elements and row blocks.
    #[test]
    fn equals_brute_force_on_exact_features() {
        for (batch, n, c, m) in [(2, 1100, 5, 16), (1, 37, 3, 40), (3, 64, 64, 20)] {
            let x: Vec<f32> = (0..batch * n * c).map(|i| ((i * 7919) % 9) as f32 - 4.0).collect();
            let t = Tensor::from_slice(&x, (batch * n, c), &Device::Cpu).unwrap();
            let ours = knn_graph_tensor(&t, batch, m).unwrap().to_vec1::<u32>().unwrap();
            let want = super::super::knn_graph_brute_force(&x, batch, n, c, m.min(n));
            assert_eq!(ours, want, "batch {batch}, n {n}, c {c}, m {m}");
        }
    }

    #[test]
    fn a_batch_that_does_not_divide_the_rows_is_refused() {
        let t = Tensor::zeros((10, 3), DType::F32, &Device::Cpu).unwrap();
        let e = knn_graph_tensor(&t, 3, 4).unwrap_err().to_string();
        assert!(e.contains("do not split into 3"), "{e}");
    }
}

//! The fused gather-then-max custom op of the decomposed EdgeConv, with its own backward.
//!
//! `out[i, c] = max_{j < m} a[idx[i*m + j], c]`: it reads each neighbour row once and never
//! materialises the `[n, m, c]` gathered tensor. Forward remembers, for every output element,
//! which source row won; backward scatters the output gradient to exactly that row.

use crate::graph::Graph;
use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor, WithDType, bail};
use rayon::prelude::*;
use std::sync::{Arc, Mutex};

struct GatherMax {
    idx: Arc<Vec<u32>>,
    m: usize,
    /// Winning source row of every output element, `[rows, c]`, filled by the forward pass.
    argmax: Mutex<Vec<u32>>,
}

/// The row kernel: maximum over one row's neighbours, with the winning source rows.
type RowKernel<T> = fn(&[T], usize, &[u32], &mut [T], &mut [u32]);

fn forward_typed<T: WithDType>(
    a: &[T],
    c: usize,
    idx: &[u32],
    m: usize,
    argmax: &mut Vec<u32>,
    max_rows: RowKernel<T>,
) -> Vec<T> {
    let rows = idx.len() / m;
    let mut out = vec![T::zero(); rows * c];
    argmax.clear();
    argmax.resize(rows * c, 0);
    out.par_chunks_mut(c).zip(argmax.par_chunks_mut(c)).enumerate().for_each(|(i, (o, am))| {
        max_rows(a, c, &idx[i * m..(i + 1) * m], o, am);
    });
    out
}

/// Branch-free so the channel loop vectorises: each channel keeps the larger value and its row.
#[inline(always)]
fn max_rows_generic<T: WithDType>(a: &[T], c: usize, nbrs: &[u32], o: &mut [T], am: &mut [u32]) {
    let first = nbrs[0] as usize;
    o.copy_from_slice(&a[first * c..(first + 1) * c]);
    am.fill(nbrs[0]);
    for &j in &nbrs[1..] {
        let row = &a[j as usize * c..(j as usize + 1) * c];
        for ((ov, av), &rv) in o.iter_mut().zip(am.iter_mut()).zip(row) {
            let better = rv > *ov;
            *ov = if better { rv } else { *ov };
            *av = if better { j } else { *av };
        }
    }
}

crate::simd::dispatch_avx2! {
    fn max_rows_f32(a: &[f32], c: usize, nbrs: &[u32], o: &mut [f32], am: &mut [u32]) {
        max_rows_generic(a, c, nbrs, o, am)
    }
}

/// The backward of a gather-max: each output element's gradient added to the source row that won
/// it (`argmax`, `[rows, c]`), into a fresh `[src_rows, c]`.
fn scatter<T: WithDType>(g: &[T], argmax: &[u32], src_rows: usize, c: usize) -> Vec<T> {
    let mut grad = vec![T::zero(); src_rows * c];
    for (gr, am) in g.chunks_exact(c).zip(argmax.chunks_exact(c)) {
        for ch in 0..c {
            grad[am[ch] as usize * c + ch] += gr[ch];
        }
    }
    grad
}

impl CustomOp1 for GatherMax {
    fn name(&self) -> &'static str {
        "gather-max"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (src_rows, c) = layout.shape().dims2()?;
        let Some((start, end)) = layout.contiguous_offsets() else { bail!("gather-max needs a contiguous input") };
        if let Some(&bad) = self.idx.iter().find(|&&j| j as usize >= src_rows) {
            bail!("gather-max: neighbour index {bad} out of range for {src_rows} rows");
        }
        let rows = self.idx.len() / self.m;
        let mut argmax = self.argmax.lock().expect("argmax lock");
        let out = match storage {
            CpuStorage::F32(v) => {
                CpuStorage::F32(forward_typed(&v[start..end], c, &self.idx, self.m, &mut argmax, max_rows_f32))
            }
            CpuStorage::F64(v) => CpuStorage::F64(forward_typed(
                &v[start..end],
                c,
                &self.idx,
                self.m,
                &mut argmax,
                max_rows_generic::<f64>,
            )),
            _ => bail!("gather-max: only f32 and f64 inputs are supported"),
        };
        Ok((out, Shape::from((rows, c))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let (src_rows, c) = arg.dims2()?;
        let argmax = self.argmax.lock().expect("argmax lock");
        let g = grad_res.contiguous()?.flatten_all()?;
        let grad = match arg.dtype() {
            DType::F32 => {
                Tensor::from_vec(scatter(&g.to_vec1::<f32>()?, &argmax, src_rows, c), (src_rows, c), arg.device())?
            }
            DType::F64 => {
                Tensor::from_vec(scatter(&g.to_vec1::<f64>()?, &argmax, src_rows, c), (src_rows, c), arg.device())?
            }
            dt => bail!("gather-max backward: unsupported dtype {dt:?}"),
        };
        Ok(Some(grad))
    }
}

/// `max_j a[graph(i, j)]` for every row i of the graph, differentiable in `a` (`[src_rows, c]`).
/// On the CPU this is the fused op; elsewhere the same function from candle's own ops.
pub fn gather_max(a: &Tensor, graph: &Graph) -> Result<Tensor> {
    if crate::device::fused_ops(a.device()) {
        a.contiguous()?.apply_op1(GatherMax { idx: graph.idx.clone(), m: graph.m, argmax: Mutex::new(Vec::new()) })
    } else {
        gather_max_unfused(a, graph)
    }
}

/// The unfused form: gather to `[rows, m, c]`, then max over m. The reference in tests, and the
/// path on devices without a fused kernel.
pub fn gather_max_unfused(a: &Tensor, graph: &Graph) -> Result<Tensor> {
    let c = a.dim(1)?;
    let idx = graph.index_tensor(a.device())?;
    a.index_select(&idx, 0)?.reshape((graph.rows(), graph.m, c))?.max(1)
}

/// EdgeConv's whole tail as one op: `out[i, c] = LeakyReLU(max_j a[graph(i, j), c] + b[i, c])`.
/// Why: as three ops (gather-max, add, LeakyReLU) it keeps two more `[rows, c]` tensors alive for
/// the backward pass and makes two more passes each way; fused, backward is one pass over the output
/// gradient (LeakyReLU with a slope >= 0 keeps the sign, so the output alone says which side each
/// element was on). Elsewhere than on the CPU, or for a negative slope, the three ops.
pub fn gather_max_add_leaky(a: &Tensor, b: &Tensor, graph: &Graph, slope: f64) -> Result<Tensor> {
    if crate::device::fused_ops(a.device()) && slope >= 0.0 {
        let op = EdgeTail { idx: graph.idx.clone(), m: graph.m, slope, argmax: Mutex::new(Vec::new()) };
        a.contiguous()?.apply_op2(&b.contiguous()?, op)
    } else {
        crate::activation::leaky_relu(&(gather_max(a, graph)? + b)?, slope)
    }
}

struct EdgeTail {
    idx: Arc<Vec<u32>>,
    m: usize,
    slope: f64,
    /// Winning source row of every output element, `[rows, c]`, filled by the forward pass.
    argmax: Mutex<Vec<u32>>,
}

fn tail_forward<T: WithDType>(
    a: &[T],
    b: &[T],
    c: usize,
    tail: &EdgeTail,
    argmax: &mut Vec<u32>,
    max_rows: RowKernel<T>,
) -> Vec<T> {
    let mut out = forward_typed(a, c, &tail.idx, tail.m, argmax, max_rows);
    let slope = T::from_f64(tail.slope);
    out.par_chunks_mut(c).zip(b.par_chunks(c)).for_each(|(o, b)| {
        for (o, &b) in o.iter_mut().zip(b) {
            let pre = *o + b;
            *o = if pre > T::zero() { pre } else { slope * pre };
        }
    });
    out
}

impl candle_core::CustomOp2 for EdgeTail {
    fn name(&self) -> &'static str {
        "gather-max-add-leaky"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (src_rows, c) = l1.shape().dims2()?;
        let rows = self.idx.len() / self.m;
        if l2.shape().dims2()? != (rows, c) {
            bail!("{}: b is {:?}, expected ({rows}, {c})", self.name(), l2.shape());
        }
        let (Some((s1a, s1b)), Some((s2a, s2b))) = (l1.contiguous_offsets(), l2.contiguous_offsets()) else {
            bail!("{} needs contiguous inputs", self.name())
        };
        if let Some(&bad) = self.idx.iter().find(|&&j| j as usize >= src_rows) {
            bail!("{}: neighbour index {bad} out of range for {src_rows} rows", self.name());
        }
        let mut argmax = self.argmax.lock().expect("argmax lock");
        let out = match (s1, s2) {
            (CpuStorage::F32(a), CpuStorage::F32(b)) => {
                CpuStorage::F32(tail_forward(&a[s1a..s1b], &b[s2a..s2b], c, self, &mut argmax, max_rows_f32))
            }
            (CpuStorage::F64(a), CpuStorage::F64(b)) => {
                CpuStorage::F64(tail_forward(&a[s1a..s1b], &b[s2a..s2b], c, self, &mut argmax, max_rows_generic::<f64>))
            }
            _ => bail!("{}: a and b must both be f32 or both f64", self.name()),
        };
        Ok((out, Shape::from((rows, c))))
    }

    fn bwd(
        &self,
        a: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (src_rows, c) = a.dims2()?;
        let argmax = self.argmax.lock().expect("argmax lock");
        fn grads<T: WithDType>(
            g: &[T],
            out: &[T],
            slope: f64,
            argmax: &[u32],
            src_rows: usize,
            c: usize,
        ) -> (Vec<T>, Vec<T>) {
            let slope = T::from_f64(slope);
            let g_pre: Vec<T> = g.iter().zip(out).map(|(&g, &o)| if o > T::zero() { g } else { slope * g }).collect();
            (scatter(&g_pre, argmax, src_rows, c), g_pre)
        }
        let g = grad_res.contiguous()?.flatten_all()?;
        let out = res.contiguous()?.flatten_all()?;
        let rows = out.dim(0)? / c;
        let (g_a, g_b) = match a.dtype() {
            DType::F32 => {
                let (ga, gb) = grads(&g.to_vec1::<f32>()?, &out.to_vec1::<f32>()?, self.slope, &argmax, src_rows, c);
                (Tensor::from_vec(ga, (src_rows, c), a.device())?, Tensor::from_vec(gb, (rows, c), a.device())?)
            }
            DType::F64 => {
                let (ga, gb) = grads(&g.to_vec1::<f64>()?, &out.to_vec1::<f64>()?, self.slope, &argmax, src_rows, c);
                (Tensor::from_vec(ga, (src_rows, c), a.device())?, Tensor::from_vec(gb, (rows, c), a.device())?)
            }
            dt => bail!("{} backward: unsupported dtype {dt:?}", self.name()),
        };
        Ok((Some(g_a), Some(g_b)))
    }
}

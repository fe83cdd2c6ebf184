//! LeakyReLU as one fused custom op, forward and backward.
//!
//! Why: candle's `leaky_relu` is `max(x, 0) + min(x, 0) * slope`, five whole-tensor ops forward (one a
//! fresh zero tensor) and about a dozen backward. The network applies it after every layer, on
//! tensors of up to 4096 x 576, so in a training step those passes cost more than the layers' matmuls.
//! Here forward is one pass, and backward one pass over (x, grad).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, WithDType, bail};
use rayon::prelude::*;

/// Elements a parallel task maps.
const CHUNK: usize = 1 << 15;

/// `x` where `x > 0`, else `slope * x`; differentiable in `x` (gradient 1 above 0, `slope` at and below).
/// On the CPU the fused op; elsewhere candle's own composite.
pub fn leaky_relu(x: &Tensor, slope: f64) -> Result<Tensor> {
    if crate::device::fused_ops(x.device()) && matches!(x.dtype(), DType::F32 | DType::F64) {
        x.contiguous()?.apply_op1(LeakyRelu { slope })
    } else {
        candle_nn::ops::leaky_relu(x, slope)
    }
}

struct LeakyRelu {
    slope: f64,
}

/// `out = f(a)` over contiguous storage, in parallel chunks.
fn map1<T: WithDType>(a: &[T], f: impl Fn(T) -> T + Sync) -> Vec<T> {
    let mut out = vec![T::zero(); a.len()];
    out.par_chunks_mut(CHUNK).zip(a.par_chunks(CHUNK)).for_each(|(o, a)| {
        for (o, &a) in o.iter_mut().zip(a) {
            *o = f(a);
        }
    });
    out
}

fn contiguous<'a, T>(v: &'a [T], layout: &Layout, op: &str) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&v[start..end]),
        None => bail!("{op} needs a contiguous input"),
    }
}

impl CustomOp1 for LeakyRelu {
    fn name(&self) -> &'static str {
        "leaky-relu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match storage {
            CpuStorage::F32(v) => {
                let s = self.slope as f32;
                CpuStorage::F32(map1(contiguous(v, layout, self.name())?, |x| if x > 0.0 { x } else { s * x }))
            }
            CpuStorage::F64(v) => {
                let s = self.slope;
                CpuStorage::F64(map1(contiguous(v, layout, self.name())?, |x| if x > 0.0 { x } else { s * x }))
            }
            _ => bail!("leaky-relu: only f32 and f64 are supported"),
        };
        Ok((out, layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let grad = grad_res.contiguous()?.apply_op2_no_bwd(&arg.contiguous()?, &LeakyReluGrad { slope: self.slope })?;
        Ok(Some(grad))
    }
}

/// The backward pass: `grad * (x > 0 ? 1 : slope)`, with `grad` first and `x` second.
struct LeakyReluGrad {
    slope: f64,
}

fn map2<T: WithDType>(g: &[T], x: &[T], f: impl Fn(T, T) -> T + Sync) -> Vec<T> {
    let mut out = vec![T::zero(); g.len()];
    out.par_chunks_mut(CHUNK).zip(g.par_chunks(CHUNK).zip(x.par_chunks(CHUNK))).for_each(|(o, (g, x))| {
        for ((o, &g), &x) in o.iter_mut().zip(g).zip(x) {
            *o = f(g, x);
        }
    });
    out
}

impl CustomOp2 for LeakyReluGrad {
    fn name(&self) -> &'static str {
        "leaky-relu-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            bail!("leaky-relu-grad: gradient {:?} and input {:?} differ in shape", l1.shape(), l2.shape());
        }
        let name = self.name();
        let out = match (s1, s2) {
            (CpuStorage::F32(g), CpuStorage::F32(x)) => {
                let s = self.slope as f32;
                let f = |g: f32, x: f32| if x > 0.0 { g } else { s * g };
                CpuStorage::F32(map2(contiguous(g, l1, name)?, contiguous(x, l2, name)?, f))
            }
            (CpuStorage::F64(g), CpuStorage::F64(x)) => {
                let s = self.slope;
                let f = |g: f64, x: f64| if x > 0.0 { g } else { s * g };
                CpuStorage::F64(map2(contiguous(g, l1, name)?, contiguous(x, l2, name)?, f))
            }
            _ => bail!("leaky-relu-grad: gradient and input must both be f32 or both f64"),
        };
        Ok((out, l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    fn random(n: usize, dtype: DType, seed: u64) -> Tensor {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f64> = (0..n).map(|_| rng.random_range(-2.0..2.0)).collect();
        Tensor::from_vec(v, n, &Device::Cpu).unwrap().to_dtype(dtype).unwrap()
    }

    /// Forward and backward equal candle's composite (away from 0, where both are smooth), across
    /// several parallel chunks, and the weighted-sum gradient matches finite differences in f64.
    #[test]
    fn equals_candle_composite_and_finite_differences() {
        for dtype in [DType::F32, DType::F64] {
            let x = Var::from_tensor(&random(3 * CHUNK + 70, dtype, 1)).unwrap();
            let w = random(3 * CHUNK + 70, dtype, 2);
            let ours = leaky_relu(&x, 0.2).unwrap();
            let theirs = candle_nn::ops::leaky_relu(&x, 0.2).unwrap();
            let diff = (&ours - &theirs).unwrap().abs().unwrap().max_all().unwrap().to_dtype(DType::F64).unwrap();
            assert!(diff.to_scalar::<f64>().unwrap() < 1e-6, "{dtype:?} forward");
            let g_ours = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let g_theirs = (theirs * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let (a, b) = (g_ours.get(&x).unwrap(), g_theirs.get(&x).unwrap());
            let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_dtype(DType::F64).unwrap();
            assert!(diff.to_scalar::<f64>().unwrap() < 1e-6, "{dtype:?} backward");
        }
        let x = random(40, DType::F64, 3);
        let w = random(40, DType::F64, 4);
        let loss = |x: &Tensor| -> f64 {
            (leaky_relu(x, 0.2).unwrap() * &w).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
        };
        let xv = Var::from_tensor(&x).unwrap();
        let g = (leaky_relu(&xv, 0.2).unwrap() * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let g: Vec<f64> = g.get(&xv).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let xs: Vec<f64> = x.flatten_all().unwrap().to_vec1().unwrap();
        let h = 1e-6;
        for i in 0..xs.len() {
            let at = |d: f64| {
                let mut v = xs.clone();
                v[i] += d;
                loss(&Tensor::from_vec(v, 40, &Device::Cpu).unwrap())
            };
            let fd = (at(h) - at(-h)) / (2.0 * h);
            assert!((fd - g[i]).abs() < 1e-6, "element {i}: finite difference {fd} vs gradient {}", g[i]);
        }
    }

    #[test]
    fn non_contiguous_input_is_handled() {
        let x = random(60, DType::F32, 5).reshape((6, 10)).unwrap().t().unwrap();
        let ours = leaky_relu(&x, 0.1).unwrap();
        let theirs = candle_nn::ops::leaky_relu(&x, 0.1).unwrap();
        let diff = (&ours - &theirs).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(ours.dims(), &[10, 6]);
        assert!(diff < 1e-7);
    }
}

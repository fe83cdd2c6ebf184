//! EdgeConv (DGCNN) in its decomposed, fused form, and the naive form it must equal.
//!
//! The paper's edge feature is `h_ij = LeakyReLU(phi (x_j - x_i) + Omega x_i)`, maximised over the
//! m neighbours j of i. LeakyReLU is monotone, so `max_j h_ij = LeakyReLU(max_j A_j + B_i)` with
//! `A = phi X` and `B = (Omega - phi) X + b` computed on the n points only: two n x c matmuls and a
//! fused gather-max replace an n*m x 2c one. No normalisation sits between the linear map and the
//! max, which keeps this identity exact.

use crate::gather_max::gather_max_add_leaky;
use crate::graph::Graph;
use crate::params::Params;
use candle_core::{Result, Tensor};

pub struct EdgeConv {
    /// `phi`: applied to the neighbour offset `x_j - x_i`, `[out, in]`.
    pub phi: Tensor,
    /// `Omega`: applied to the centre `x_i`, `[out, in]`.
    pub omega: Tensor,
    pub bias: Tensor,
    pub slope: f64,
}

impl EdgeConv {
    pub fn new(p: &mut Params, name: &str, inp: usize, out: usize, slope: f64) -> Result<Self> {
        // Bound as a linear layer on the concatenated 2*in edge feature.
        let bound = 1.0 / ((2 * inp) as f64).sqrt();
        Ok(EdgeConv {
            phi: p.uniform(&format!("{name}.phi"), &[out, inp], bound)?,
            omega: p.uniform(&format!("{name}.omega"), &[out, inp], bound)?,
            bias: p.uniform(&format!("{name}.bias"), &[out], bound)?,
            slope,
        })
    }

    /// The decomposed, fused form: `x` is `[rows, in]`, the result `[graph rows, out]`.
    pub fn forward(&self, x: &Tensor, graph: &Graph) -> Result<Tensor> {
        let a = x.matmul(&self.phi.t()?)?;
        let b = x.matmul(&(&self.omega - &self.phi)?.t()?)?.broadcast_add(&self.bias)?;
        gather_max_add_leaky(&a, &b, graph, self.slope)
    }

    /// The textbook form: gather `[rows, m, 2 in]` edge features, one linear map, max over m.
    pub fn forward_naive(&self, x: &Tensor, graph: &Graph) -> Result<Tensor> {
        let (rows, c) = x.dims2()?;
        let m = graph.m;
        let xj = x.index_select(&graph.index_tensor(x.device())?, 0)?.reshape((rows, m, c))?;
        let xi = x.unsqueeze(1)?.broadcast_as((rows, m, c))?;
        let edge = Tensor::cat(&[(&xj - &xi)?, xi.contiguous()?], 2)?.reshape((rows * m, 2 * c))?;
        let w = Tensor::cat(&[&self.phi, &self.omega], 1)?;
        let h = edge.matmul(&w.t()?)?.broadcast_add(&self.bias)?;
        let h = candle_nn::ops::leaky_relu(&h, self.slope)?;
        h.reshape((rows, m, self.phi.dim(0)?))?.max(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn setup(dtype: DType, rows: usize, c: usize, out: usize, m: usize) -> (EdgeConv, Var, Graph, Params) {
        let dev = Device::Cpu;
        let mut p = Params::new(3, &dev, dtype);
        let conv = EdgeConv::new(&mut p, "ec", c, out, 0.2).unwrap();
        let x = p.uniform("x", &[rows, c], 1.0).unwrap();
        let graph = Graph::knn(&x, 1, m).unwrap();
        (conv, Var::from_tensor(&x).unwrap(), graph, p)
    }

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    #[test]
    fn fused_forward_equals_naive() {
        let (conv, x, graph, _) = setup(DType::F32, 200, 6, 16, 10);
        let fused = conv.forward(x.as_tensor(), &graph).unwrap();
        let naive = conv.forward_naive(x.as_tensor(), &graph).unwrap();
        assert_eq!(fused.dims(), &[200, 16]);
        assert!(max_abs_diff(&fused, &naive) < 1e-5);
    }

    #[test]
    fn fused_gradients_equal_naive_autograd() {
        let (conv, x, graph, _) = setup(DType::F64, 120, 5, 8, 7);
        let w = Tensor::arange(0.0, (120 * 8) as f64, &Device::Cpu).unwrap().reshape((120, 8)).unwrap().sin().unwrap();
        let lf = (conv.forward(x.as_tensor(), &graph).unwrap() * &w).unwrap().sum_all().unwrap();
        let ln = (conv.forward_naive(x.as_tensor(), &graph).unwrap() * &w).unwrap().sum_all().unwrap();
        let gf = lf.backward().unwrap();
        let gn = ln.backward().unwrap();
        for t in [x.as_tensor(), &conv.phi, &conv.omega, &conv.bias] {
            let (a, b) = (gf.get(t).unwrap(), gn.get(t).unwrap());
            assert!(max_abs_diff(a, b) < 1e-9, "gradient mismatch");
        }
    }

    #[test]
    fn fused_gradient_matches_finite_differences() {
        let (conv, x, graph, _) = setup(DType::F64, 40, 3, 4, 5);
        let w = Tensor::arange(0.0, 160.0, &Device::Cpu).unwrap().reshape((40, 4)).unwrap().cos().unwrap();
        let loss = |conv: &EdgeConv| -> f64 {
            (conv.forward(x.as_tensor(), &graph).unwrap() * &w).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
        };
        let grads = (conv.forward(x.as_tensor(), &graph).unwrap() * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let analytic = grads.get(&conv.phi).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let phi0 = conv.phi.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let h = 1e-6;
        for k in 0..phi0.len() {
            let shifted = |delta: f64| {
                let mut v = phi0.clone();
                v[k] += delta;
                let phi = Tensor::from_vec(v, conv.phi.dims(), &Device::Cpu).unwrap();
                loss(&EdgeConv { phi, omega: conv.omega.clone(), bias: conv.bias.clone(), slope: conv.slope })
            };
            let numeric = (shifted(h) - shifted(-h)) / (2.0 * h);
            assert!(
                (numeric - analytic[k]).abs() < 1e-5 * (1.0 + numeric.abs()),
                "d/dphi[{k}]: {numeric} vs {}",
                analytic[k]
            );
        }
    }
}

//! `Params`: the network's named trainable tensors, seeded initialisation, and safetensors I/O.
//!
//! One ordered name -> `Var` map a model, so checkpoints name every tensor, the optimiser walks
//! the same order every run, and initialisation draws from one seeded stream (determinism).

use candle_core::{DType, Device, Result, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

pub struct Params {
    vars: BTreeMap<String, Var>,
    rng: ChaCha8Rng,
    pub device: Device,
    pub dtype: DType,
}

/// A fully connected layer `y = x W^T + b`, `W: [out, in]`.
#[derive(Clone)]
pub struct Linear {
    pub w: Tensor,
    pub b: Option<Tensor>,
}

impl Linear {
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.matmul(&self.w.t()?)?;
        match &self.b {
            Some(b) => y.broadcast_add(b),
            None => Ok(y),
        }
    }
}

/// The bound of Kaiming-uniform weights for a layer of `fan_in` inputs followed by a LeakyReLU of
/// `slope`: U(-b, b) with b = sqrt(6 / ((1 + slope^2) fan_in)), variance 2 / ((1 + slope^2) fan_in).
pub fn kaiming_bound(fan_in: usize, slope: f64) -> f64 {
    (6.0 / ((1.0 + slope * slope) * fan_in as f64)).sqrt()
}

impl Params {
    pub fn new(seed: u64, device: &Device, dtype: DType) -> Self {
        Params { vars: BTreeMap::new(), rng: ChaCha8Rng::seed_from_u64(seed), device: device.clone(), dtype }
    }

    /// A new variable drawn uniformly from `[-bound, bound]` (0 gives zeros).
    pub fn uniform(&mut self, name: &str, shape: &[usize], bound: f64) -> Result<Tensor> {
        assert!(!self.vars.contains_key(name), "parameter {name} defined twice");
        let count: usize = shape.iter().product();
        let data: Vec<f64> =
            (0..count).map(|_| if bound > 0.0 { self.rng.random_range(-bound..bound) } else { 0.0 }).collect();
        let t = Tensor::from_vec(data, shape, &self.device)?.to_dtype(self.dtype)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        self.vars.insert(name.to_string(), var);
        Ok(out)
    }

    /// A variable with a given value.
    pub fn constant(&mut self, name: &str, value: &Tensor) -> Result<Tensor> {
        assert!(!self.vars.contains_key(name), "parameter {name} defined twice");
        let var = Var::from_tensor(&value.to_dtype(self.dtype)?.to_device(&self.device)?)?;
        let out = var.as_tensor().clone();
        self.vars.insert(name.to_string(), var);
        Ok(out)
    }

    /// A linear layer with PyTorch's default initialisation, U(-1/sqrt(in), 1/sqrt(in)).
    pub fn linear(&mut self, name: &str, inp: usize, out: usize, bias: bool) -> Result<Linear> {
        let bound = 1.0 / (inp as f64).sqrt();
        let w = self.uniform(&format!("{name}.weight"), &[out, inp], bound)?;
        let b = if bias { Some(self.uniform(&format!("{name}.bias"), &[out], bound)?) } else { None };
        Ok(Linear { w, b })
    }

    /// A linear layer with Kaiming-uniform weights for a LeakyReLU of `slope` (variance
    /// 2 / ((1 + slope^2) in)), bias U(-1/sqrt(in), 1/sqrt(in)): deep stacks without normalisation
    /// keep their signal, where PyTorch's default shrinks it by about sqrt(6) a layer.
    pub fn linear_kaiming(&mut self, name: &str, inp: usize, out: usize, slope: f64) -> Result<Linear> {
        let w = self.uniform(&format!("{name}.weight"), &[out, inp], kaiming_bound(inp, slope))?;
        let b = self.uniform(&format!("{name}.bias"), &[out], 1.0 / (inp as f64).sqrt())?;
        Ok(Linear { w, b: Some(b) })
    }

    pub fn vars(&self) -> impl Iterator<Item = (&String, &Var)> {
        self.vars.iter()
    }

    /// The variables whose names satisfy `keep` (an optimiser's share of the model).
    pub fn vars_where(&self, keep: impl Fn(&str) -> bool) -> Vec<(String, Var)> {
        self.vars.iter().filter(|(k, _)| keep(k)).map(|(k, v)| (k.clone(), v.clone())).collect()
    }

    pub fn len(&self) -> usize {
        self.vars.len()
    }

    pub fn is_empty(&self) -> bool {
        self.vars.is_empty()
    }

    /// Number of scalar parameters.
    pub fn count(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    /// Every tensor by name, for a checkpoint.
    pub fn tensors(&self) -> BTreeMap<String, Tensor> {
        self.vars.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect()
    }

    /// Overwrites every variable from `tensors`; a missing name or a shape mismatch is an error
    /// (a checkpoint of another configuration), and so is an unexpected extra tensor.
    pub fn assign(&self, tensors: &BTreeMap<String, Tensor>) -> std::result::Result<(), String> {
        for (name, var) in &self.vars {
            let t = tensors.get(name).ok_or_else(|| format!("checkpoint lacks parameter `{name}`"))?;
            if t.dims() != var.dims() {
                return Err(format!("parameter `{name}`: checkpoint has shape {:?}, model {:?}", t.dims(), var.dims()));
            }
            let t = t.to_dtype(self.dtype).and_then(|t| t.to_device(&self.device)).map_err(|e| e.to_string())?;
            var.set(&t).map_err(|e| e.to_string())?;
        }
        if let Some(extra) = tensors.keys().find(|k| !self.vars.contains_key(*k)) {
            return Err(format!("checkpoint has parameter `{extra}`, which this model lacks"));
        }
        Ok(())
    }
}

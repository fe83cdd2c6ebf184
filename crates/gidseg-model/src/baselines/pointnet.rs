//! PointNet's segmentation network: an input T-Net on xyz, a shared MLP, a feature T-Net (with its
//! orthogonality loss), a shared MLP max-pooled into the global feature, and a head on [local, global].

use super::{Head, mlp, mlp_forward};
use crate::config::{ModelConfig, PointNetConfig};
use crate::network::{NetInput, NetOutput, global_max};
use crate::params::{Linear, Params};
use candle_core::{D, Result, Tensor};
use rand_chacha::ChaCha8Rng;

/// A T-Net: a small PointNet (shared MLP, max, fully connected layers) predicting a k x k transform per sample,
/// initialised to the identity (zero weights, identity bias) as PointNet does.
struct TNet {
    shared: Vec<Linear>,
    fc: Vec<Linear>,
    out: Linear,
    k: usize,
}

impl TNet {
    fn new(params: &mut Params, prefix: &str, k: usize, p: &PointNetConfig) -> Result<Self> {
        let (shared, c) = mlp(params, &format!("{prefix}.shared"), k, &p.tnet_shared)?;
        let (fc, c) = mlp(params, &format!("{prefix}.fc"), c, &p.tnet_fc)?;
        let eye: Vec<f32> = (0..k * k).map(|i| if i / k == i % k { 1.0 } else { 0.0 }).collect();
        let out = Linear {
            w: params.uniform(&format!("{prefix}.out.weight"), &[k * k, c], 0.0)?,
            b: Some(params.constant(&format!("{prefix}.out.bias"), &Tensor::from_vec(eye, k * k, &params.device)?)?),
        };
        Ok(TNet { shared, fc, out, k })
    }

    /// `[batch, k, k]` for `x`, `[batch * n, k]`.
    fn forward(&self, x: &Tensor, batch: usize, slope: f64) -> Result<Tensor> {
        let g = mlp_forward(&self.fc, &global_max(&mlp_forward(&self.shared, x, slope)?, batch)?, slope)?;
        self.out.forward(&g)?.reshape((batch, self.k, self.k))
    }
}

/// `x` (`[batch * n, k]`) times each sample's transform `t` (`[batch, k, k]`).
fn transform(x: &Tensor, t: &Tensor, batch: usize) -> Result<Tensor> {
    let (rows, k) = x.dims2()?;
    x.reshape((batch, rows / batch, k))?.matmul(t)?.reshape((rows, k))
}

pub struct PointNet {
    input_tnet: Option<TNet>,
    local: Vec<Linear>,
    feature_tnet: Option<TNet>,
    global: Vec<Linear>,
    head: Head,
    transform_weight: f64,
    slope: f64,
}

impl PointNet {
    pub fn new(config: &ModelConfig, classes: usize, params: &mut Params) -> Result<Self> {
        let p = &config.pointnet;
        let input_tnet = if p.input_transform { Some(TNet::new(params, "pointnet.tnet_input", 3, p)?) } else { None };
        let (local, c_local) = mlp(params, "pointnet.local", config.input_channels(), &p.local)?;
        let feature_tnet =
            if p.feature_transform { Some(TNet::new(params, "pointnet.tnet_feature", c_local, p)?) } else { None };
        let (global, c_global) = mlp(params, "pointnet.global", c_local, &p.global)?;
        let head = Head::new(params, "pointnet.head", c_local, c_global, &p.head, classes, p.dropout)?;
        Ok(PointNet {
            input_tnet,
            local,
            feature_tnet,
            global,
            head,
            transform_weight: p.transform_weight,
            slope: config.leaky_slope,
        })
    }

    pub fn forward(&self, input: &NetInput, rng: Option<&mut ChaCha8Rng>) -> Result<NetOutput> {
        let (batch, slope) = (input.batch, self.slope);
        let mut x = input.points.clone();
        if let Some(t) = &self.input_tnet {
            let xyz = input.points.narrow(1, 0, 3)?;
            let aligned = transform(&xyz, &t.forward(&xyz, batch, slope)?, batch)?;
            let rest = input.points.dim(1)? - 3;
            x = Tensor::cat(&[aligned, input.points.narrow(1, 3, rest)?], 1)?;
        }
        let mut local = mlp_forward(&self.local, &x, slope)?;
        let mut regularizer = None;
        if let Some(t) = &self.feature_tnet {
            let a = t.forward(&local, batch, slope)?;
            local = transform(&local, &a, batch)?;
            // ||I - A A^T||_F^2, averaged over the samples.
            let k = a.dim(1)?;
            let eye = Tensor::eye(k, a.dtype(), a.device())?.unsqueeze(0)?;
            let gram = a.matmul(&a.transpose(1, 2)?)?;
            let off = gram.broadcast_sub(&eye)?.sqr()?.sum(D::Minus1)?.sum(D::Minus1)?.mean_all()?;
            regularizer = Some((off * self.transform_weight)?);
        }
        let global = global_max(&mlp_forward(&self.global, &local, slope)?, batch)?;
        let (logits, seg_features) = self.head.forward(&local, Some(&global), slope, rng)?;
        Ok(NetOutput { logits, seg_features, f_pid: None, f_pid_hat: None, regularizer })
    }
}

//! One optimisation step of GIDSeg: L_seg + lambda_adv * L_adv for the network, then L_dis for D.

use crate::loss::{adversarial_loss, discriminator_loss, scalar, segmentation_loss};
use crate::network::{DISCRIMINATOR_PREFIX, GidSegNet, NetInput, identity_noise};
use crate::optim::{Adam, AdamConfig};
use crate::params::Params;
use candle_core::Result;
use rand_chacha::ChaCha8Rng;

/// The scalar losses of one step (NaN where a term is absent).
#[derive(Debug, Clone, Copy, Default, serde::Serialize, serde::Deserialize)]
pub struct StepLosses {
    pub seg: f64,
    pub adv: f64,
    pub dis: f64,
    pub total: f64,
}

/// A network with its parameters and its two optimisers (the discriminator trains on its own).
pub struct Trainer {
    pub net: GidSegNet,
    pub params: Params,
    pub opt_net: Adam,
    pub opt_disc: Option<Adam>,
    pub lambda_adv: f64,
}

impl Trainer {
    pub fn new(net: GidSegNet, params: Params, adam: AdamConfig, lambda_adv: f64) -> Result<Self> {
        let is_disc = |name: &str| name.starts_with(DISCRIMINATOR_PREFIX);
        let opt_net = Adam::new(params.vars_where(|n| !is_disc(n)), adam)?;
        let opt_disc = if net.has_discriminator() { Some(Adam::new(params.vars_where(is_disc), adam)?) } else { None };
        Ok(Trainer { net, params, opt_net, opt_disc, lambda_adv })
    }

    /// One step on one batch. `targets[row]` is the class of an annotated voxel point or IGNORE.
    /// Returns `None` (and changes nothing) when the batch holds no annotated point.
    pub fn step(
        &mut self,
        input: &NetInput,
        targets: &[u16],
        class_weights: Option<&[f32]>,
        lr: f64,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<StepLosses>> {
        let out = self.net.forward(input, Some(rng))?;
        let Some(seg) = segmentation_loss(&out.logits, targets, class_weights)? else { return Ok(None) };
        let mut losses = StepLosses { seg: scalar(&seg)?, adv: f64::NAN, dis: f64::NAN, total: 0.0 };
        let mut total = seg;
        let delta = match (&out.f_pid, &out.f_pid_hat) {
            (Some(f), Some(f_hat)) => Some((f - f_hat)?),
            _ => None,
        };
        if let Some(delta) = &delta {
            // D's parameters receive gradients here too, but only opt_net steps on this graph.
            let adv = adversarial_loss(&self.net.discriminate(delta)?)?;
            losses.adv = scalar(&adv)?;
            total = (total + (adv * self.lambda_adv)?)?;
        }
        losses.total = scalar(&total)?;
        let grads = total.backward()?;
        self.opt_net.step(&grads, lr)?;
        if let (Some(delta), Some(opt_disc)) = (delta, self.opt_disc.as_mut()) {
            let fake = delta.detach();
            let real = identity_noise(&fake, self.net.config.noise_sigma, rng)?;
            let dis = discriminator_loss(&self.net.discriminate(&real)?, &self.net.discriminate(&fake)?)?;
            losses.dis = scalar(&dis)?;
            opt_disc.step(&dis.backward()?, lr)?;
        }
        Ok(Some(losses))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::network::random_input;
    use candle_core::{DType, Device};
    use rand::SeedableRng;

    fn trainer(cfg: &ModelConfig, seed: u64) -> Trainer {
        let mut params = Params::new(seed, &Device::Cpu, DType::F32);
        let net = GidSegNet::new(cfg, 3, &[400.0, 100.0, 25.0, 6.25], &mut params).unwrap();
        let adam = AdamConfig { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0 };
        Trainer::new(net, params, adam, 0.1).unwrap()
    }

    #[test]
    fn the_discriminator_changes_the_recons_gradients() {
        let cfg = ModelConfig { edge_channels: vec![8, 8], recons: vec![16, 8], seg: vec![8], ..Default::default() };
        let t = trainer(&cfg, 1);
        let input = random_input(1, 64, 64, 16, 2, &Device::Cpu).unwrap();
        let out = t.net.forward(&input, None).unwrap();
        let targets: Vec<u16> = (0..64).map(|i| (i % 3) as u16).collect();
        let seg = segmentation_loss(&out.logits, &targets, None).unwrap().unwrap();
        let delta = (out.f_pid.unwrap() - out.f_pid_hat.unwrap()).unwrap();
        let adv = adversarial_loss(&t.net.discriminate(&delta).unwrap()).unwrap();
        let recons_w = t.params.tensors()["recons.0.weight"].clone();
        let g_seg = seg.backward().unwrap().get(&recons_w).unwrap().clone();
        let g_adv = adv.backward().unwrap();
        let g_adv = g_adv.get(&recons_w).expect("L_adv reaches the Recons MLPs");
        let norm = scalar(&g_adv.sqr().unwrap().sum_all().unwrap()).unwrap();
        assert!(norm > 0.0, "adversarial gradient on recons is zero");
        assert!(scalar(&g_seg.sqr().unwrap().sum_all().unwrap()).unwrap() > 0.0);

        let no_disc = ModelConfig { discriminator: false, ..cfg };
        let t2 = trainer(&no_disc, 1);
        let out2 = t2.net.forward(&input, None).unwrap();
        assert!(out2.f_pid_hat.is_none() && !t2.net.has_discriminator());
        assert!(!t2.params.tensors().keys().any(|k| k.starts_with("disc.") || k.starts_with("generator")));
    }

    #[test]
    fn steps_reduce_the_loss_on_a_fixed_batch() {
        let cfg = ModelConfig {
            edge_channels: vec![16, 16],
            recons: vec![32, 16],
            seg: vec![16],
            dropout: 0.0,
            ..Default::default()
        };
        let mut t = trainer(&cfg, 4);
        let input = random_input(1, 128, 64, 16, 5, &Device::Cpu).unwrap();
        // Labels from the sign of x: learnable from the points alone.
        let xs = input.points.narrow(1, 0, 1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let targets: Vec<u16> = xs
            .iter()
            .map(|&x| {
                if x > 0.3 {
                    2
                } else if x < -0.3 {
                    0
                } else {
                    1
                }
            })
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let first = t.step(&input, &targets, None, 3e-3, &mut rng).unwrap().unwrap();
        let mut last = first;
        for _ in 0..60 {
            last = t.step(&input, &targets, None, 3e-3, &mut rng).unwrap().unwrap();
        }
        assert!(last.seg < 0.5 * first.seg, "seg loss {} -> {}", first.seg, last.seg);
        assert!(last.dis.is_finite() && last.adv.is_finite());
    }
}

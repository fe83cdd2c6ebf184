//! Training inputs: one scan's global voxel points with their descriptors, and how samples of
//! N_v points are drawn from it, augmented and batched into a `NetInput`.

use crate::config::ModelConfig;
use crate::network::NetInput;
use candle_core::{Device, Result, Tensor};

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// One scan (or sub-map) as the network sees it: the geometry crate's prepared global voxels.
pub use gidseg_geom::prepare::PreparedScan as ScanData;

/// Training-time augmentation; every draw comes from the step's seeded stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Augment {
    /// Random rotation about z (LiDAR scenes have no preferred heading).
    pub rotate_z: bool,
    /// Uniform scale in [1 - scale, 1 + scale].
    pub scale: f64,
    /// Gaussian jitter sigma of xyz, metres (well under the 0.2 m voxel).
    pub jitter: f64,
    /// Mirror y with probability 0.5 (left-hand traffic looks like right-hand traffic mirrored).
    pub mirror: bool,
}

impl Default for Augment {
    fn default() -> Self {
        Augment { rotate_z: true, scale: 0.05, jitter: 0.01, mirror: true }
    }
}

/// The rows of one sample, gathered and (with `augment`) perturbed.
pub struct SampleRows {
    pub points: Vec<f32>,
    pub pim: Vec<f32>,
    pub dist2: Vec<f32>,
    pub targets: Vec<u16>,
    pub labels: Vec<u16>,
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller: two uniforms give one normal draw.
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Gathers the rows `idx` of `scan`, scaling xyz by `1 / xyz_scale` for the network.
pub fn gather_sample(
    scan: &ScanData,
    idx: &[u32],
    cfg: &ModelConfig,
    augment: Option<(&Augment, &mut ChaCha8Rng)>,
) -> SampleRows {
    let mut rows = SampleRows {
        points: Vec::with_capacity(idx.len() * 4),
        pim: Vec::with_capacity(idx.len() * scan.pim_dim()),
        dist2: Vec::with_capacity(idx.len() * scan.k),
        targets: Vec::with_capacity(idx.len()),
        labels: Vec::with_capacity(idx.len()),
    };
    let (mut rot, mut scale, mut mirror, mut jitter) = ((1.0f64, 0.0f64), 1.0f64, false, 0.0);
    let mut rng = None;
    if let Some((a, r)) = augment {
        if a.rotate_z {
            rot = r.random_range(0.0..std::f64::consts::TAU).sin_cos();
            rot = (rot.1, rot.0);
        }
        if a.scale > 0.0 {
            scale = r.random_range(1.0 - a.scale..1.0 + a.scale);
        }
        mirror = a.mirror && r.random::<bool>();
        jitter = a.jitter;
        rng = Some(r);
    }
    let inv = 1.0 / cfg.xyz_scale;
    for &i in idx {
        let i = i as usize;
        let [x, y, z] = scan.xyz[i].map(|v| v as f64);
        let y = if mirror { -y } else { y };
        let (c, s) = rot;
        let (mut px, mut py, mut pz) = ((c * x - s * y) * scale, (s * x + c * y) * scale, z * scale);
        if let Some(r) = rng.as_deref_mut().filter(|_| jitter > 0.0) {
            px += jitter * gaussian(r);
            py += jitter * gaussian(r);
            pz += jitter * gaussian(r);
        }
        rows.points.extend([(px * inv) as f32, (py * inv) as f32, (pz * inv) as f32, scan.intensity[i]]);
        let w = scan.pim_dim();
        rows.pim.extend_from_slice(&scan.pim[i * w..(i + 1) * w]);
        rows.dist2.extend_from_slice(&scan.dist2[i * scan.k..(i + 1) * scan.k]);
        rows.targets.push(scan.targets[i]);
        rows.labels.push(scan.labels[i]);
    }
    rows
}

/// Stacks samples of equal size into one network input.
pub fn to_input(samples: &[SampleRows], pim_dim: usize, k: usize, device: &Device) -> Result<NetInput> {
    let batch = samples.len();
    let rows: usize = samples.iter().map(|s| s.targets.len()).sum();
    let cat =
        |f: &dyn Fn(&SampleRows) -> &Vec<f32>| samples.iter().flat_map(|s| f(s).iter().copied()).collect::<Vec<f32>>();
    Ok(NetInput {
        batch,
        points: Tensor::from_vec(cat(&|s| &s.points), (rows, 4), device)?,
        pim: (pim_dim > 0).then(|| Tensor::from_vec(cat(&|s| &s.pim), (rows, pim_dim), device)).transpose()?,
        dist2: (k > 0).then(|| Tensor::from_vec(cat(&|s| &s.dist2), (rows, k), device)).transpose()?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use gidseg_io::schema::IGNORE;
    use rand::SeedableRng;

    #[test]
    fn augmentation_keeps_distances_up_to_scale() {
        let scan = ScanData {
            name: "t".into(),
            xyz: vec![[1.0, 0.0, 0.0], [0.0, 2.0, 1.0]],
            intensity: vec![0.1, 0.2],
            pim: vec![0.5; 4],
            dist2: vec![0.0; 2],
            j: 2,
            k: 1,
            labels: vec![0, 1],
            targets: vec![0, IGNORE],
            ..Default::default()
        };
        let cfg = ModelConfig { xyz_scale: 1.0, ..Default::default() };
        let aug = Augment { jitter: 0.0, ..Default::default() };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let rows = gather_sample(&scan, &[0, 1], &cfg, Some((&aug, &mut rng)));
        let p = &rows.points;
        let d = ((p[0] - p[4]).powi(2) + (p[1] - p[5]).powi(2) + (p[2] - p[6]).powi(2)).sqrt();
        let want = (1.0f32 + 4.0 + 1.0).sqrt();
        assert!((d / want - 1.0).abs() <= 0.051, "distance {d} vs {want}");
        assert_eq!(rows.targets, vec![0, IGNORE]);
        assert_eq!(p[3], 0.1);
    }
}

//! The network's configuration: every number of the paper a key, with the paper's defaults.

use serde::{Deserialize, Serialize};

/// Which architecture a run trains (the baselines arrive with the experiments issue).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    #[default]
    Gidseg,
}

/// How the Point Identity Module gets its RBF widths.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum GammaMode {
    /// exp(-gamma_j d^2) with the preprocessing's gammas: the features come from the cache.
    #[default]
    Fixed,
    /// The gammas are parameters (initialised to the fixed ones), learned by gradient descent as
    /// the paper selects them; the network reads the cached squared distances.
    Learned,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    pub model: ModelKind,
    /// Output channels of the four EdgeConv layers of the GSM (paper: 64, 64, 128, 256).
    pub edge_channels: Vec<usize>,
    /// Neighbours M of each dynamic graph (paper: 20).
    pub knn_m: usize,
    /// Use the Point Identity Module (false: GSM only, a DGCNN-like net; the ablation).
    pub pim: bool,
    /// RBF kernels J and dense neighbours K of the PIM (paper: 4, 16). Not config keys here: they
    /// are the preprocessing's `pim.kernels` and `neighbors.k`, copied in by `RunConfig::resolve`.
    #[serde(skip)]
    pub pim_j: usize,
    #[serde(skip)]
    pub pim_k: usize,
    pub pim_gamma: GammaMode,
    /// Recons MLPs after F_HGD (paper: 576 -> 256 -> 128).
    pub recons: Vec<usize>,
    /// Hidden widths of the Seg MLPs (paper: 128 -> 64 -> 32 -> 16 -> C_out).
    pub seg: Vec<usize>,
    /// Train the point-identity generator against the discriminator (false: the ablation).
    pub discriminator: bool,
    /// Hidden widths of the discriminator D. Not in the paper: two small layers suffice to tell
    /// U(0, 1e-3) noise from a residual.
    pub discriminator_hidden: Vec<usize>,
    /// Upper bound of the uniform noise that D sees as real (paper: 1e-3).
    pub noise_sigma: f64,
    /// Negative slope of every LeakyReLU (DGCNN's 0.2).
    pub leaky_slope: f64,
    /// Dropout before the last two Seg MLPs while training. Not in the paper; DGCNN's head uses 0.5,
    /// a lighter 0.3 suits the much smaller sparse-label training sets.
    pub dropout: f64,
    /// Divisor of the sensor-frame xyz fed to the first EdgeConv, so inputs are O(1).
    pub xyz_scale: f64,
    /// Normalisation after each EdgeConv's neighbourhood max and each Recons MLP. Not in the paper
    /// (DGCNN uses BatchNorm). "layer" is a per-point LayerNorm after the max, which keeps the
    /// decomposed EdgeConv exact; it fitted one real scan worse (80 % vs 91 % in the same steps), so
    /// the default is "none".
    pub norm: NormKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum NormKind {
    #[default]
    None,
    Layer,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            model: ModelKind::Gidseg,
            edge_channels: vec![64, 64, 128, 256],
            knn_m: 20,
            pim: true,
            pim_j: 4,
            pim_k: 16,
            pim_gamma: GammaMode::Fixed,
            recons: vec![256, 128],
            seg: vec![64, 32, 16],
            discriminator: true,
            discriminator_hidden: vec![64, 16],
            noise_sigma: 1e-3,
            leaky_slope: 0.2,
            dropout: 0.3,
            xyz_scale: 10.0,
            norm: NormKind::None,
        }
    }
}

impl ModelConfig {
    /// Input channels of the first EdgeConv: x, y, z, intensity.
    pub const INPUT_CHANNELS: usize = 4;

    pub fn pim_dim(&self) -> usize {
        if self.pim { self.pim_j * self.pim_k } else { 0 }
    }

    pub fn gsm_dim(&self) -> usize {
        self.edge_channels.iter().sum()
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.edge_channels.is_empty() || self.edge_channels.contains(&0) {
            return Err("model.edge_channels needs at least one non-zero width".into());
        }
        if self.knn_m == 0 {
            return Err("model.knn_m must be at least 1".into());
        }
        if self.pim && (self.pim_j == 0 || self.pim_k == 0) {
            return Err("model.pim_j and model.pim_k must be at least 1 when pim = true".into());
        }
        if self.recons.is_empty() {
            return Err("model.recons needs at least one layer".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err("model.dropout must lie in [0, 1)".into());
        }
        if self.discriminator && !self.pim {
            return Err("model.discriminator needs pim = true (it judges the point-identity residual)".into());
        }
        Ok(())
    }
}

//! Checkpoints: one safetensors file holding the parameters (and, for resuming, the optimiser
//! moments) with a JSON description in its metadata, plus a readable JSON sidecar beside it.
//!
//! Keeping the description inside the tensor file means one atomic rename publishes both: a
//! crash can never pair new weights with an old description.

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// The metadata key of the description.
const META_KEY: &str = "gidseg";
pub const FORMAT: &str = "gidseg-checkpoint-1";

/// What a checkpoint says about itself.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CheckpointInfo {
    pub format: String,
    /// The whole run configuration, as the run stored it (so predict reruns it exactly).
    pub config: serde_json::Value,
    pub class_names: Vec<String>,
    /// The PIM gammas the preprocessing used.
    pub gammas: Vec<f64>,
    /// Completed epochs, and steps in all; `step_in_epoch` > 0 for a checkpoint taken mid-epoch.
    pub epoch: usize,
    pub step: u64,
    pub step_in_epoch: usize,
    /// Validation metrics of the last evaluation (JSON of `gidseg_eval::Metrics`).
    pub metrics: Option<serde_json::Value>,
    pub best_miou: Option<f64>,
    /// Optimiser step counts (network, discriminator); present where moments are saved.
    pub optimizer_steps: Option<(u64, u64)>,
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{}: {msg}", path.display())]
    Invalid { path: PathBuf, msg: String },
    #[error(transparent)]
    Io(#[from] gidseg_io::Error),
}

fn invalid(path: &Path, msg: impl Into<String>) -> CheckpointError {
    CheckpointError::Invalid { path: path.to_path_buf(), msg: msg.into() }
}

/// Writes `tensors` and `info` to `path` atomically, and `path.json` beside it for people.
pub fn save(path: &Path, tensors: &BTreeMap<String, Tensor>, info: &CheckpointInfo) -> Result<(), CheckpointError> {
    let meta = serde_json::to_string(info).map_err(|e| invalid(path, e.to_string()))?;
    let mut md = HashMap::new();
    md.insert(META_KEY.to_string(), meta);
    // Contiguous CPU copies: safetensors reads the raw bytes of each tensor.
    let owned: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(k, t)| Ok((k.clone(), t.to_device(&Device::Cpu)?.contiguous()?)))
        .collect::<candle_core::Result<_>>()
        .map_err(|e| invalid(path, e.to_string()))?;
    let bytes = safetensors::serialize(owned.iter().map(|(k, t)| (k.as_str(), t)), Some(md))
        .map_err(|e| invalid(path, e.to_string()))?;
    gidseg_io::write_atomic(path, |w| std::io::Write::write_all(w, &bytes))?;
    let sidecar = serde_json::to_string_pretty(info).map_err(|e| invalid(path, e.to_string()))?;
    gidseg_io::write_atomic(&sidecar_path(path), |w| std::io::Write::write_all(w, sidecar.as_bytes()))?;
    Ok(())
}

pub fn sidecar_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_os_string();
    s.push(".json");
    PathBuf::from(s)
}

/// Reads a checkpoint; a truncated or foreign file, or one without gidseg's description, is an error.
pub fn load(path: &Path, device: &Device) -> Result<(BTreeMap<String, Tensor>, CheckpointInfo), CheckpointError> {
    let bytes = std::fs::read(path).map_err(|e| gidseg_io::Error::io(path, e))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| invalid(path, format!("not a readable safetensors checkpoint ({e})")))?;
    let text = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .ok_or_else(|| invalid(path, "a safetensors file, but not a gidseg checkpoint (no `gidseg` metadata)"))?;
    let info: CheckpointInfo =
        serde_json::from_str(text).map_err(|e| invalid(path, format!("checkpoint description unreadable: {e}")))?;
    if info.format != FORMAT {
        return Err(invalid(path, format!("checkpoint format `{}`, this gidseg reads `{FORMAT}`", info.format)));
    }
    let tensors = candle_core::safetensors::load_buffer(&bytes, device)
        .map_err(|e| invalid(path, format!("corrupt tensor data: {e}")))?;
    Ok((tensors.into_iter().collect(), info))
}

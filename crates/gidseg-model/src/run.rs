//! `RunConfig`: the one configuration file of a run (preprocessing, network, training, split),
//! loaded from TOML with the paper's defaults, and stored in every checkpoint.

use crate::config::ModelConfig;
use crate::train::TrainConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which cache entries validate the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SplitConfig {
    /// Entry names (`00/000004`, or a file stem) to train on; empty: every entry not validating.
    pub train: Vec<String>,
    /// Entry names (`00/000004`, or a file stem) held out for validation.
    pub val: Vec<String>,
    /// Where `val` is empty: every `val_every`-th entry (in name order) validates; 0 = none.
    pub val_every: usize,
}

impl Default for SplitConfig {
    fn default() -> Self {
        SplitConfig { train: Vec::new(), val: Vec::new(), val_every: 5 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    pub preprocess: gidseg_geom::config::Config,
    pub model: ModelConfig,
    pub train: TrainConfig,
    pub split: SplitConfig,
}

impl RunConfig {
    /// Reads a TOML file: missing keys take the paper's defaults, unknown keys are errors.
    pub fn load(path: &Path) -> Result<RunConfig, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::parse(path, &text)
    }

    pub fn parse(origin: &Path, text: &str) -> Result<RunConfig, String> {
        let mut cfg: RunConfig = toml::from_str(text).map_err(|e| format!("{}: {e}", origin.display()))?;
        cfg.resolve();
        cfg.validate().map_err(|e| format!("{}: {e}", origin.display()))?;
        Ok(cfg)
    }

    /// Copies what the network takes from the preprocessing (J, K) into the model section, and a
    /// baseline's own learning rate (`model.<name>.lr`) into `train.lr`, and `[split] val` into the
    /// preprocessing's label groups (a training scan's local map takes no validation scan's labels).
    pub fn resolve(&mut self) {
        self.model.pim_j = self.preprocess.pim.kernels;
        self.model.pim_k = self.preprocess.neighbors.k;
        if let Some(lr) = self.model.baseline_lr() {
            self.train.lr = lr;
        }
        self.preprocess.hold_out(&self.split.val);
    }

    pub fn validate(&self) -> Result<(), String> {
        self.preprocess.check().map_err(|m| format!("preprocess.{m}"))?;
        self.model.validate()?;
        self.train.validate()
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a config always serialises")
    }

    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("a config always serialises")
    }

    /// The configuration a checkpoint was trained with.
    pub fn from_json(v: &serde_json::Value) -> Result<RunConfig, String> {
        let mut cfg: RunConfig = serde_json::from_value(v.clone()).map_err(|e| e.to_string())?;
        cfg.resolve();
        Ok(cfg)
    }

    pub fn gammas(&self) -> Vec<f64> {
        self.preprocess.pim.gammas.iter().map(|&g| g as f64).collect()
    }

    /// What the training loop needs from this configuration, for a run into `out` on the CPU.
    pub fn train_setup(&self, class_names: &[&str], out: &Path, resume: bool) -> crate::train::TrainSetup<'_> {
        crate::train::TrainSetup {
            model: &self.model,
            train: &self.train,
            run_config: self.to_json(),
            class_names: class_names.iter().map(|s| s.to_string()).collect(),
            gammas: self.gammas(),
            n_v: self.preprocess.sample.n_v,
            sample: self.preprocess.sample.method,
            out: out.to_path_buf(),
            resume,
            device: candle_core::Device::Cpu,
            ranks: &crate::collective::Alone,
        }
    }
}

/// One row of `gidseg experiment variants`: a name and the dotted config keys it sets.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Variant {
    name: String,
    #[serde(default)]
    set: toml::Table,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct VariantsFile {
    variant: Vec<Variant>,
}

/// Sets the dotted `key` ("model.init") of `table` to `value`, making the tables on the way.
fn set_dotted(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<(), String> {
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().filter(|l| !l.is_empty()).ok_or_else(|| format!("`{key}` is not a config key"))?;
    let mut t = table;
    for p in parts {
        let entry = t.entry(p.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        t = entry.as_table_mut().ok_or_else(|| format!("`{key}`: `{p}` is a value, not a section"))?;
    }
    t.insert(last.to_string(), value);
    Ok(())
}

/// A folder name for a variant: its name in lower case, runs of other characters as one `-`.
fn slug(name: &str) -> String {
    let mut out = String::new();
    for c in name.chars() {
        if c.is_ascii_alphanumeric() {
            out.push(c.to_ascii_lowercase());
        } else if !out.ends_with('-') {
            out.push('-');
        }
    }
    out.trim_matches('-').to_string()
}

/// The variants of a variants file (`variants_text`, read from `variants_path`): `[[variant]]`
/// tables, each a `name` and a `set` table of dotted keys, applied to the base config
/// (`base_text`, read from `base_path`) and checked. Returns (row name, folder name, config).
pub fn variant_configs(
    base_path: &Path,
    base_text: &str,
    variants_path: &Path,
    variants_text: &str,
) -> Result<Vec<(String, String, RunConfig)>, String> {
    let at = variants_path.display();
    let file: VariantsFile = toml::from_str(variants_text).map_err(|e| format!("{at}: {e}"))?;
    let base: toml::Table = toml::from_str(base_text).map_err(|e| format!("{}: {e}", base_path.display()))?;
    let mut out: Vec<(String, String, RunConfig)> = Vec::new();
    for v in file.variant {
        let folder = slug(&v.name);
        if folder.is_empty() || out.iter().any(|(n, f, _)| *n == v.name || *f == folder) {
            return Err(format!("{at}: variant `{}`: every variant needs its own name", v.name));
        }
        let mut table = base.clone();
        for (key, value) in v.set {
            set_dotted(&mut table, &key, value).map_err(|e| format!("{at}: variant `{}`: {e}", v.name))?;
        }
        let text = toml::to_string(&table).map_err(|e| e.to_string())?;
        let config = RunConfig::parse(base_path, &text).map_err(|e| format!("{at}: variant `{}`: {e}", v.name))?;
        out.push((v.name, folder, config));
    }
    if out.is_empty() {
        return Err(format!("{at}: no [[variant]] tables"));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_and_take_j_k_from_preprocessing() {
        let mut cfg = RunConfig::default();
        cfg.resolve();
        assert_eq!((cfg.model.pim_j, cfg.model.pim_k), (4, 16));
        let back = RunConfig::parse(Path::new("t.toml"), &cfg.to_toml()).unwrap();
        assert_eq!(back, cfg);
        assert_eq!(RunConfig::from_json(&cfg.to_json()).unwrap(), cfg);
    }

    #[test]
    fn validation_scans_are_a_label_group_of_their_own_once() {
        let text = "[split]\ntrain = [\"00/000000\"]\nval = [\"00/000001\"]\n";
        let cfg = RunConfig::parse(Path::new("x.toml"), text).unwrap();
        assert_eq!(cfg.preprocess.accumulate.label_groups, vec![vec!["00/000001".to_string()]]);
        assert!(!cfg.preprocess.accumulate.lends_labels("00/000000", "00/000001"));
        assert!(cfg.preprocess.accumulate.lends_labels("00/000000", "00/000002"), "scans in no group share");
        // A whole validation sequence is one group: its scans share labels, and lend none to others.
        let seq = RunConfig::parse(Path::new("s.toml"), "[split]\nval = [\"08\"]\n").unwrap();
        assert!(seq.preprocess.accumulate.lends_labels("08/000001", "08/000002"));
        assert!(!seq.preprocess.accumulate.lends_labels("08/000001", "07/000002"));
        // Written out and read back (a checkpoint's config), the group is not doubled.
        let back = RunConfig::parse(Path::new("y.toml"), &cfg.to_toml()).unwrap();
        assert_eq!(back.preprocess.hash(), cfg.preprocess.hash());
        // Maps of single scans take no neighbour's labels: the split leaves the cache as it is.
        let single =
            RunConfig::parse(Path::new("z.toml"), &format!("{text}[preprocess.accumulate]\nwindow = 0\n")).unwrap();
        assert!(single.preprocess.accumulate.label_groups.is_empty());
    }

    #[test]
    fn the_shipped_configs_load() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                RunConfig::load(&p).unwrap_or_else(|e| panic!("{e}"));
                n += 1;
            }
        }
        assert!(n >= 4, "configs/ should hold the four shipped configs");
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors() {
        let e = RunConfig::parse(Path::new("x.toml"), "[model]\nedge_chanels = [64]\n").unwrap_err();
        assert!(e.contains("x.toml") && e.contains("edge_chanels"), "{e}");
        let e = RunConfig::parse(Path::new("x.toml"), "[train]\nepochs = 0\n").unwrap_err();
        assert!(e.contains("epochs"), "{e}");
    }
}

//! The training loop: seeded sampling and augmentation, the two optimisers, per-epoch validation
//! at voxel level, JSONL logs, and checkpoints (`last` for resuming, `best` by validation mIoU).
//!
//! Randomness is a pure function of the seed and the position: the epoch's sample order comes from
//! (seed, epoch) and each step's augmentation and dropout from (seed, step), so a run resumed from a
//! checkpoint continues the very same loss curve.

use crate::checkpoint::{self, CheckpointInfo};
use crate::collective::{Collective, holds};
use crate::config::ModelConfig;
use crate::dataset::{Augment, ScanData, gather_range_sample, gather_sample};
use crate::error::ModelError;
use crate::infer::{build_network, model_weights, predict_voxels, voxel_order};
use crate::model::Network;
use crate::optim::AdamConfig;
use crate::pseudo::{PseudoLabels, SelfTraining};
use crate::step::{StepLosses, Trainer};
use candle_core::Device;
use gidseg_eval::{ConfusionMatrix, Metrics};
use gidseg_geom::sample::{SampleMethod, sample_voxels};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Where the paper is silent, the choice and its reason sit beside each key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub epochs: usize,
    /// Samples of N_v points a batch (the paper trains on two GPUs; 2 fits a CPU step well).
    pub batch_size: usize,
    /// Random samples drawn from each training scan in an epoch.
    pub samples_per_scan: usize,
    /// AdamW (decoupled weight decay). Fitting one real scan in 240 steps reached 87.7 % voxel
    /// accuracy at 0.01 against 81.2 % at 0.003 and 85.9 % at 0.02.
    pub lr: f64,
    /// Cosine decay from `lr` to `lr * lr_min_ratio` over all steps.
    pub lr_min_ratio: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    /// Weight of L_adv in the network's loss. The paper gives none; at 0.1 it slowed fitting one real
    /// scan (81 % vs 91 % voxel accuracy in the same steps), 0.01 keeps L_seg in charge.
    pub lambda_adv: f64,
    /// Weight rare classes by (median count / count)^power of their annotations (0 turns it off).
    pub class_weight_power: f64,
    /// A class with at most this many annotated voxels in a scan puts all of them into every sample
    /// drawn from that scan (the rest of the sample uniform, as the paper's): at 5 % labels a scan
    /// holds a few dozen annotated person voxels, of which a uniform 10 % sample sees two or three.
    /// 0 = the paper's plain uniform samples.
    pub rare_class_max: usize,
    pub augment: Augment,
    /// Self-training on pseudo-labels of the unannotated voxels (off by default).
    pub self_training: SelfTraining,
    /// Seed of sampling, augmentation, dropout and initialisation.
    pub seed: u64,
    /// Validate every this many epochs (and after the last).
    pub validate_every: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            epochs: 40,
            batch_size: 2,
            samples_per_scan: 4,
            lr: 1e-2,
            lr_min_ratio: 0.02,
            weight_decay: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            lambda_adv: 0.01,
            class_weight_power: 0.5,
            rare_class_max: 0,
            augment: Augment::default(),
            self_training: SelfTraining::default(),
            seed: 0,
            validate_every: 1,
        }
    }
}

impl TrainConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.epochs == 0 || self.batch_size == 0 || self.samples_per_scan == 0 || self.validate_every == 0 {
            return Err("train.epochs, batch_size, samples_per_scan and validate_every must be at least 1".into());
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err("train.lr must be a positive number".into());
        }
        self.self_training.validate()
    }

    fn adam(&self) -> AdamConfig {
        AdamConfig { lr: self.lr, beta1: self.beta1, beta2: self.beta2, eps: 1e-8, weight_decay: self.weight_decay }
    }

    fn lr_at(&self, step: u64, total: u64) -> f64 {
        let t = (step as f64 / total.max(1) as f64).min(1.0);
        let lo = self.lr * self.lr_min_ratio;
        lo + 0.5 * (self.lr - lo) * (1.0 + (std::f64::consts::PI * t).cos())
    }
}

/// A seeded stream for one purpose at one position (epoch or step).
fn stream(seed: u64, purpose: u64, position: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ purpose.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    rng.set_stream(position);
    rng
}
const SHUFFLE: u64 = 1;
const STEP: u64 = 2;
const VALIDATE: u64 = 3;
const PSEUDO: u64 = 4;

/// Everything `train` needs besides the data.
pub struct TrainSetup<'a> {
    pub model: &'a ModelConfig,
    pub train: &'a TrainConfig,
    /// The run's whole configuration as JSON, stored in every checkpoint.
    pub run_config: serde_json::Value,
    pub class_names: Vec<String>,
    pub gammas: Vec<f64>,
    pub n_v: usize,
    /// How each training sample of `n_v` voxels is drawn (`preprocess.sample.method`).
    pub sample: SampleMethod,
    pub out: PathBuf,
    pub resume: bool,
    pub device: Device,
    /// The ranks training together ([`crate::collective::Alone`] for one process): each computes
    /// its share of every batch and of the validation scans; rank 0 alone writes the run folder.
    pub ranks: &'a dyn Collective,
}

/// What the loop reports as it goes (for a progress bar).
pub enum Progress<'a> {
    Start {
        total_steps: u64,
        done_steps: u64,
    },
    Step {
        step: u64,
        losses: &'a StepLosses,
        epoch: usize,
    },
    Epoch {
        epoch: usize,
        metrics: Option<&'a Metrics>,
        mean_loss: f64,
    },
    /// A round of pseudo-labels made (or read back) after `epoch` epochs.
    Pseudo {
        epoch: usize,
        stats: &'a crate::pseudo::PseudoStats,
    },
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    pub epochs: usize,
    pub steps: u64,
    pub best_miou: Option<f64>,
    pub last_metrics: Option<Metrics>,
    pub interrupted: bool,
    pub seconds: f64,
}

/// Whether every scan has a range view of one size, which the range-image networks can read (a
/// width that is a multiple of 32: five halvings); the error names the first that has not.
pub fn check_range_views<'a>(cfg: &ModelConfig, scans: impl Iterator<Item = &'a ScanData>) -> Result<(), String> {
    let mut size = None;
    for s in scans {
        let Some(v) = &s.range else {
            return Err(format!(
                "{}: model.model = \"{}\" reads range views and this scan has none; set [preprocess.range] \
                 (spinning-sensor scans only) and preprocess again",
                s.name,
                cfg.model.name()
            ));
        };
        if !v.width().is_multiple_of(32) {
            return Err(format!("{}: preprocess.range.width = {} is no multiple of 32", s.name, v.width()));
        }
        if *size.get_or_insert((v.height(), v.width())) != (v.height(), v.width()) {
            return Err(format!("{}: its range view's size differs from the other scans'", s.name));
        }
    }
    Ok(())
}

/// Voxel-level validation over `scans`, each rank of `ranks` predicting its share of them (scan i
/// with the stream of position i, whichever rank it falls to) and the counts summed over the ranks.
pub fn validate(
    net: &Network,
    scans: &[ScanData],
    n_v: usize,
    seed: u64,
    names: &[&str],
    device: &Device,
    ranks: &dyn Collective,
) -> candle_core::Result<Metrics> {
    let mut cm = ConfusionMatrix::new(net.classes);
    for (i, scan) in scans.iter().enumerate().filter(|(i, _)| holds(ranks, *i)) {
        let pred = predict_voxels(net, scan, n_v, &mut stream(seed, VALIDATE, i as u64), device)?;
        cm.add_all(&scan.labels, &pred);
    }
    if ranks.size() > 1 {
        // Counts are exact in f64 up to 2^53.
        let mut counts: Vec<f64> = cm.raw_counts().into_iter().map(|c| c as f64).collect();
        ranks.sum_f64(&mut counts);
        let counts: Vec<u64> = counts.into_iter().map(|c| c as u64).collect();
        cm = ConfusionMatrix::from_raw_counts(net.classes, &counts).expect("the same classes on every rank");
    }
    Ok(cm.metrics(names))
}

/// The annotated voxels of the classes that have at most `max` of them in `scan` (none for 0).
pub fn rare_voxels(scan: &ScanData, classes: usize, max: usize) -> Vec<u32> {
    if max == 0 {
        return Vec::new();
    }
    let mut count = vec![0usize; classes];
    for &t in &scan.targets {
        if (t as usize) < classes {
            count[t as usize] += 1;
        }
    }
    (0..scan.len() as u32)
        .filter(|&v| {
            let t = scan.targets[v as usize] as usize;
            t < classes && count[t] <= max
        })
        .collect()
}

/// A training sample of `n_v` of the voxels at `xyz`: every voxel of `rare` (at most a quarter of
/// the sample) and a draw of the others by `method` (uniform, or farthest-point from a seeded start).
pub fn training_sample(
    method: SampleMethod,
    xyz: &[[f32; 3]],
    n_v: usize,
    rare: &[u32],
    rng: &mut ChaCha8Rng,
) -> Vec<u32> {
    let n = xyz.len();
    let mut voxel = sample_voxels(method, xyz, n_v, rng).voxel;
    if rare.is_empty() {
        return voxel;
    }
    let forced = &rare[..rare.len().min(n_v / 4)];
    let mut is_forced = vec![false; n];
    for &v in forced {
        is_forced[v as usize] = true;
    }
    voxel.retain(|&v| !is_forced[v as usize]);
    voxel.truncate(n_v - forced.len());
    voxel.extend_from_slice(forced);
    voxel
}

fn class_weights(scans: &[ScanData], classes: usize, power: f64) -> Option<Vec<f32>> {
    if power <= 0.0 {
        return None;
    }
    let mut counts = vec![0u64; classes];
    for s in scans {
        for &t in &s.targets {
            if (t as usize) < classes {
                counts[t as usize] += 1;
            }
        }
    }
    Some(crate::loss::inverse_frequency_weights(&counts, power))
}

fn append_log(path: &Path, value: &serde_json::Value) -> Result<(), ModelError> {
    let mut f =
        std::fs::OpenOptions::new().create(true).append(true).open(path).map_err(|e| gidseg_io::Error::io(path, e))?;
    writeln!(f, "{value}").map_err(|e| gidseg_io::Error::io(path, e))?;
    Ok(())
}

/// Drops log lines past `step` (written after the checkpoint a resumed run starts from).
fn truncate_log(path: &Path, step: u64) -> Result<(), ModelError> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(()) };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s <= step)
        })
        .collect();
    gidseg_io::write_atomic(path, |w| kept.iter().try_for_each(|l| writeln!(w, "{l}")))?;
    Ok(())
}

/// Trains on `train_scans`, validating on `val_scans`, writing into `setup.out`.
pub fn train(
    setup: &TrainSetup,
    train_scans: &[ScanData],
    val_scans: &[ScanData],
    stop: &AtomicBool,
    progress: &mut dyn FnMut(Progress),
) -> Result<TrainSummary, ModelError> {
    let (mcfg, tcfg) = (setup.model, setup.train);
    tcfg.validate().map_err(ModelError::Config)?;
    if train_scans.iter().all(|s| s.annotated() == 0) {
        return Err(ModelError::Config("no annotated voxel in the training scans".into()));
    }
    if mcfg.model.is_range() {
        check_range_views(mcfg, train_scans.iter().chain(val_scans)).map_err(ModelError::Config)?;
        if tcfg.self_training.enabled() {
            return Err(ModelError::Config(format!(
                "train.self_training is for the voxel-sample networks, not {}",
                mcfg.model.name()
            )));
        }
    }
    let started = Instant::now();
    let classes = setup.class_names.len();
    let names: Vec<&str> = setup.class_names.iter().map(|s| s.as_str()).collect();
    let (net, params) = build_network(mcfg, classes, &setup.gammas, tcfg.seed, &setup.device)?;
    let mut trainer = Trainer::new(net, params, tcfg.adam(), tcfg.lambda_adv)?;
    let weights = class_weights(train_scans, classes, tcfg.class_weight_power);
    let ranks = setup.ranks;
    let writer = ranks.rank() == 0;
    // This rank's share of a batch's samples.
    let pools = crate::step::worker_pools(tcfg.batch_size.div_ceil(ranks.size()))
        .map_err(|e| ModelError::Config(format!("cannot start the training workers: {e}")))?;
    let rare: Vec<Vec<u32>> = train_scans.iter().map(|s| rare_voxels(s, classes, tcfg.rare_class_max)).collect();
    std::fs::create_dir_all(&setup.out).map_err(|e| gidseg_io::Error::io(&setup.out, e))?;
    let last_path = setup.out.join("last.safetensors");
    let best_path = setup.out.join("best.safetensors");
    let log_path = setup.out.join("log.jsonl");
    // Rank 0 alone writes the log.
    let log = |value: &serde_json::Value| if writer { append_log(&log_path, value) } else { Ok(()) };
    let pseudo_path = setup.out.join("pseudo.safetensors");
    let st = &tcfg.self_training;
    let pseudo_weights = st.enabled().then(|| st.weights(weights.as_deref(), classes));
    let mut pseudo: Option<PseudoLabels> = None;

    let per_scan = mcfg.samples_per_scan(tcfg.samples_per_scan);
    let steps_per_epoch = (train_scans.len() * per_scan).div_ceil(tcfg.batch_size);
    let total_steps = (steps_per_epoch * tcfg.epochs) as u64;
    let (mut epoch, mut step, mut skip_in_epoch, mut best_miou) = (0usize, 0u64, 0usize, None::<f64>);
    let mut last_metrics: Option<Metrics> = None;
    if setup.resume && last_path.exists() {
        let (tensors, info) = checkpoint::load(&last_path, &setup.device)?;
        if !same_config(&info.config, &setup.run_config) {
            return Err(ModelError::Config(format!(
                "{}: the run's configuration differs from the checkpoint's; start a new run folder",
                last_path.display()
            )));
        }
        trainer
            .params
            .assign(&model_weights(&tensors))
            .map_err(|m| ModelError::Config(format!("{}: {m}", last_path.display())))?;
        let (g_steps, d_steps) = info.optimizer_steps.unwrap_or((0, 0));
        trainer.opt_net.load_state(&tensors, "adam_net.", g_steps).map_err(ModelError::Config)?;
        if let Some(opt) = trainer.opt_disc.as_mut() {
            opt.load_state(&tensors, "adam_disc.", d_steps).map_err(ModelError::Config)?;
        }
        (epoch, step, skip_in_epoch, best_miou) = (info.epoch, info.step, info.step_in_epoch, info.best_miou);
        last_metrics = info.metrics.and_then(|m| serde_json::from_value(m).ok());
        if writer {
            truncate_log(&log_path, step)?;
        }
    } else if last_path.exists() && !setup.resume {
        return Err(ModelError::Config(format!(
            "{} already holds a run; pass --resume to continue it or choose another --out",
            setup.out.display()
        )));
    } else if writer {
        // A fresh run remakes its pseudo-labels.
        let _ = std::fs::remove_file(&pseudo_path);
    }

    let save = |trainer: &Trainer, path: &Path, with_state: bool, info: CheckpointInfo| -> Result<(), ModelError> {
        if !writer {
            return Ok(());
        }
        let mut tensors = trainer.params.tensors();
        if with_state {
            tensors.extend(trainer.opt_net.state_tensors("adam_net."));
            if let Some(opt) = &trainer.opt_disc {
                tensors.extend(opt.state_tensors("adam_disc."));
            }
        }
        checkpoint::save(path, &tensors, &info)?;
        Ok(())
    };
    let info = |epoch: usize,
                step: u64,
                step_in_epoch: usize,
                metrics: Option<&Metrics>,
                best: Option<f64>,
                trainer: &Trainer| CheckpointInfo {
        format: checkpoint::FORMAT.into(),
        config: setup.run_config.clone(),
        class_names: setup.class_names.clone(),
        gammas: setup.gammas.clone(),
        epoch,
        step,
        step_in_epoch,
        metrics: metrics.and_then(|m| serde_json::to_value(m).ok()),
        best_miou: best,
        optimizer_steps: Some((trainer.opt_net.step, trainer.opt_disc.as_ref().map_or(0, |o| o.step))),
    };

    progress(Progress::Start { total_steps, done_steps: step });
    let mut interrupted = false;
    'epochs: while epoch < tcfg.epochs {
        // The round of pseudo-labels this epoch trains on: read back where a run made it before it
        // stopped, else made now from the network as it stands at the epoch's start.
        if let Some(r) = st.refresh_for(epoch, tcfg.epochs)
            && pseudo.as_ref().map(|p| p.epoch) != Some(r)
        {
            let round = match PseudoLabels::read(&pseudo_path, r, train_scans)? {
                Some(round) => round,
                None if epoch == r && skip_in_epoch == 0 => {
                    let mut rng = stream(tcfg.seed, PSEUDO, r as u64);
                    let round =
                        crate::pseudo::make(&trainer.net, train_scans, setup.n_v, st, r, &mut rng, &setup.device)?;
                    if writer {
                        round.write(&pseudo_path, train_scans)?;
                    }
                    round
                }
                None => {
                    return Err(ModelError::Config(format!(
                        "{}: the pseudo-labels of epoch {r} are missing; start the run again in a new folder",
                        pseudo_path.display()
                    )));
                }
            };
            let s = round.stats(train_scans, classes);
            progress(Progress::Pseudo { epoch: r, stats: &s });
            if epoch == r && skip_in_epoch == 0 {
                log(&serde_json::json!({"kind": "pseudo", "epoch": r, "step": step, "stats": s}))?;
            }
            pseudo = Some(round);
        }
        let weights = if pseudo.is_some() { pseudo_weights.as_deref() } else { weights.as_deref() };
        // The epoch's sample plan: every scan `per_scan` times, shuffled.
        let mut plan: Vec<usize> = (0..train_scans.len()).flat_map(|s| std::iter::repeat_n(s, per_scan)).collect();
        plan.shuffle(&mut stream(tcfg.seed, SHUFFLE, epoch as u64));
        let mut loss_sum = 0.0;
        let mut loss_n = 0usize;
        for (b, chunk) in plan.chunks(tcfg.batch_size).enumerate() {
            if b < skip_in_epoch {
                continue;
            }
            // Every rank stops at the same step (a signal reaches the ranks at different moments).
            let mut stopping = [stop.load(Ordering::SeqCst) as u8 as f64];
            if ranks.size() > 1 {
                ranks.sum_f64(&mut stopping);
            }
            if stopping[0] > 0.0 {
                save(&trainer, &last_path, true, info(epoch, step, b, last_metrics.as_ref(), best_miou, &trainer))?;
                interrupted = true;
                break 'epochs;
            }
            let t0 = Instant::now();
            let mut rng = stream(tcfg.seed, STEP, step);
            let samples: Vec<_> = chunk
                .iter()
                .map(|&s| {
                    let scan = &train_scans[s];
                    if mcfg.model.is_range() {
                        return gather_range_sample(scan, Some((&tcfg.augment, &mut rng))).map_err(ModelError::Config);
                    }
                    let idx = voxel_order(training_sample(setup.sample, &scan.xyz, setup.n_v, &rare[s], &mut rng));
                    let mut rows = gather_sample(scan, &idx, mcfg, Some((&tcfg.augment, &mut rng)));
                    if let Some(p) = &pseudo {
                        p.fill(s, &idx, &mut rows.targets);
                    }
                    Ok(rows)
                })
                .collect::<Result<_, _>>()?;
            let lr = tcfg.lr_at(step, total_steps);
            let (pim_dim, k) = (train_scans[0].pim_dim(), train_scans[0].k);
            let losses =
                trainer.step_samples(&samples, pim_dim, k, weights, lr, &mut rng, &pools, &setup.device, ranks)?;
            step += 1;
            if let Some(l) = losses {
                loss_sum += l.total;
                loss_n += 1;
                log(&serde_json::json!({"kind": "step", "epoch": epoch, "step": step, "lr": lr, "seg": l.seg,
                        "adv": finite(l.adv), "dis": finite(l.dis), "d_acc": finite(l.d_acc), "delta_abs": finite(l.delta_abs),
                        "total": l.total, "ms": t0.elapsed().as_secs_f64() * 1e3}))?;
                progress(Progress::Step { step, losses: &l, epoch });
            }
        }
        skip_in_epoch = 0;
        epoch += 1;
        let metrics = if (epoch % tcfg.validate_every == 0 || epoch == tcfg.epochs) && !val_scans.is_empty() {
            Some(validate(&trainer.net, val_scans, setup.n_v, tcfg.seed, &names, &setup.device, ranks)?)
        } else {
            None
        };
        let mean_loss = if loss_n > 0 { loss_sum / loss_n as f64 } else { f64::NAN };
        if let Some(m) = &metrics {
            if best_miou.is_none_or(|b| m.miou > b) {
                best_miou = Some(m.miou);
                save(&trainer, &best_path, false, info(epoch, step, 0, Some(m), best_miou, &trainer))?;
            }
            last_metrics = Some(m.clone());
        }
        log(&serde_json::json!({"kind": "epoch", "epoch": epoch, "step": step, "train_loss": finite(mean_loss),
                "val": metrics.as_ref().map(|m| serde_json::json!({"oa": m.oa, "macc": m.macc, "miou": m.miou,
                    "per_class": m.per_class.iter().map(|c| (c.name.clone(), c.iou)).collect::<BTreeMap<_, _>>()}))}))?;
        save(
            &trainer,
            &last_path,
            true,
            info(epoch, step, 0, metrics.as_ref().or(last_metrics.as_ref()), best_miou, &trainer),
        )?;
        progress(Progress::Epoch { epoch, metrics: metrics.as_ref(), mean_loss });
    }
    if !best_path.exists() && !interrupted {
        // No validation split: the last weights are the best we know.
        save(&trainer, &best_path, false, info(epoch, step, 0, last_metrics.as_ref(), best_miou, &trainer))?;
    }
    Ok(TrainSummary {
        epochs: epoch,
        steps: step,
        best_miou,
        last_metrics,
        interrupted,
        seconds: started.elapsed().as_secs_f64(),
    })
}

fn finite(v: f64) -> serde_json::Value {
    if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null }
}

/// Whether a checkpoint's stored configuration is the run's: equal JSON, or equal once both are read
/// as run configs (keys added in later versions take their defaults, so older runs still resume).
fn same_config(stored: &serde_json::Value, run: &serde_json::Value) -> bool {
    stored == run
        || matches!(
            (crate::run::RunConfig::from_json(stored), crate::run::RunConfig::from_json(run)),
            (Ok(a), Ok(b)) if a == b
        )
}

#[cfg(test)]
mod tests {
    use super::*;
    use gidseg_io::schema::IGNORE;

    #[test]
    fn rare_classes_are_in_every_sample() {
        let mut scan = ScanData { targets: vec![IGNORE; 1000], ..Default::default() };
        scan.xyz = (0..1000).map(|i| [i as f32 * 0.2, 0.0, 0.0]).collect();
        for v in 0..300 {
            scan.targets[v] = 0; // common
        }
        for v in [10u32, 400, 777] {
            scan.targets[v as usize] = 1; // rare
        }
        let rare = rare_voxels(&scan, 2, 5);
        assert_eq!(rare, vec![10, 400, 777]);
        assert!(rare_voxels(&scan, 2, 0).is_empty());
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for method in [SampleMethod::Uniform, SampleMethod::Fps] {
            for _ in 0..20 {
                let s = training_sample(method, &scan.xyz, 100, &rare, &mut rng);
                assert_eq!(s.len(), 100);
                let mut sorted = s.clone();
                sorted.sort_unstable();
                sorted.dedup();
                assert_eq!(sorted.len(), 100, "no voxel twice");
                assert!(rare.iter().all(|r| s.contains(r)));
            }
        }
        // Without rare voxels the sample is the plain draw of the method.
        for method in [SampleMethod::Uniform, SampleMethod::Fps] {
            let (mut a, mut b) = (ChaCha8Rng::seed_from_u64(9), ChaCha8Rng::seed_from_u64(9));
            let plain = sample_voxels(method, &scan.xyz, 100, &mut b).voxel;
            assert_eq!(training_sample(method, &scan.xyz, 100, &[], &mut a), plain);
        }
        // Farthest-point samples of the 200 m line spread out: no gap between neighbours in the
        // sample above twice the even spacing (2 m), where a uniform draw leaves gaps of several.
        let gap = |method| {
            let mut s = training_sample(method, &scan.xyz, 100, &[], &mut ChaCha8Rng::seed_from_u64(5));
            s.sort_unstable();
            s.windows(2).map(|w| w[1] - w[0]).max().unwrap()
        };
        assert!(gap(SampleMethod::Fps) <= 20, "{}", gap(SampleMethod::Fps));
        assert!(gap(SampleMethod::Uniform) > 20, "{}", gap(SampleMethod::Uniform));
    }
}

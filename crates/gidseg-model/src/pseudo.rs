//! Self-training: pseudo-labels for the unannotated voxels of the training scans, taken from the
//! network's most confident predictions, balanced by class and by range from the sensor (the
//! class-range balancing of ScribbleKITTI, CVPR 2022), refreshed every few epochs.
//!
//! A pseudo-labelled voxel of class `c` enters the training targets as `C + c` (`C` classes), and
//! the class weights are doubled in length, the second half `weight` times the first: the
//! segmentation loss stays one weighted mean (see [`crate::loss::segmentation_loss`]).

use crate::dataset::ScanData;
use crate::error::ModelError;
use crate::infer::{argmax, voxel_votes_in_passes};
use crate::model::Network;
use candle_core::Device;
use gidseg_io::schema::IGNORE;
use rand_chacha::ChaCha8Rng;
use safetensors::Dtype;
use safetensors::tensor::TensorView;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// `[train.self_training]`: off unless `start` is set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SelfTraining {
    /// The share of the epochs trained on the annotations alone before the first pseudo-labels
    /// (rounded, at least one epoch and one left after; 0 = no self-training).
    pub start: f64,
    /// Pseudo-labels are made again from the network every this many epochs.
    pub every: usize,
    /// Of the unannotated voxels predicted as a class in one range ring, the most confident
    /// `fraction` become pseudo-labels (per class and ring, so rare classes and far rings get theirs).
    pub fraction: f64,
    /// A pseudo-labelled voxel weighs this much against an annotated one in the segmentation loss.
    pub weight: f64,
    /// Width of the range rings (xy distance from the scan's or tile's origin), metres; 0 = one ring.
    pub range_bin: f64,
}

impl Default for SelfTraining {
    fn default() -> Self {
        SelfTraining { start: 0.0, every: 5, fraction: 0.5, weight: 0.5, range_bin: 10.0 }
    }
}

impl SelfTraining {
    pub fn enabled(&self) -> bool {
        self.start > 0.0
    }

    /// The epoch of the first round in a run of `epochs` (None when off or too short to have one).
    pub fn start_epoch(&self, epochs: usize) -> Option<usize> {
        let e = ((self.start * epochs as f64).round() as usize).max(1);
        (self.enabled() && e < epochs).then_some(e)
    }

    /// The epoch whose pseudo-labels train epoch `epoch` (counted from 0) of a run of `epochs`: the
    /// last round at or before it; None before the first.
    pub fn refresh_for(&self, epoch: usize, epochs: usize) -> Option<usize> {
        let (start, every) = (self.start_epoch(epochs)?, self.every.max(1));
        (epoch >= start).then(|| start + (epoch - start) / every * every)
    }

    pub fn validate(&self) -> Result<(), String> {
        if !self.enabled() {
            return Ok(());
        }
        if self.start >= 1.0 || self.start.is_nan() {
            return Err(
                "train.self_training.start must lie in [0, 1): the share of epochs before the first round".into()
            );
        }
        if self.every == 0 {
            return Err("train.self_training.every must be at least 1".into());
        }
        if !(self.fraction > 0.0 && self.fraction <= 1.0) {
            return Err("train.self_training.fraction must lie in (0, 1]".into());
        }
        if !(self.weight > 0.0 && self.weight.is_finite() && self.range_bin >= 0.0 && self.range_bin.is_finite()) {
            return Err("train.self_training.weight must be positive and range_bin at least 0".into());
        }
        Ok(())
    }

    /// The class weights with pseudo-labels: `base` (or ones), then `base * weight`.
    pub fn weights(&self, base: Option<&[f32]>, classes: usize) -> Vec<f32> {
        let base: Vec<f32> = base.map_or_else(|| vec![1.0; classes], |w| w.to_vec());
        let pseudo = base.iter().map(|w| w * self.weight as f32);
        base.iter().copied().chain(pseudo).collect()
    }
}

/// One round of pseudo-labels: per training scan, `C + class` or IGNORE per voxel.
#[derive(Debug, Clone, PartialEq)]
pub struct PseudoLabels {
    /// The epoch (count of epochs trained) of the network that made them.
    pub epoch: usize,
    pub targets: Vec<Vec<u16>>,
}

/// How a round went: voxels labelled, and how many of those the dense labels agree with (where
/// the training scans have dense labels; a diagnostic, never used for a choice).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PseudoStats {
    pub unannotated: usize,
    pub labelled: usize,
    pub checked: usize,
    pub correct: usize,
}

/// Picks the pseudo-labels from each scan's summed softmax votes (`[voxels * classes]`).
pub fn select(scans: &[ScanData], votes: &[Vec<f32>], classes: usize, cfg: &SelfTraining) -> Vec<Vec<u16>> {
    // (confidence, scan, voxel) of every unannotated voxel, grouped by (class, ring).
    type Candidates = Vec<(f32, u32, u32)>;
    let mut groups: HashMap<(usize, usize), Candidates> = HashMap::new();
    for (s, (scan, v)) in scans.iter().zip(votes).enumerate() {
        for (i, row) in v.chunks_exact(classes).enumerate() {
            let total: f32 = row.iter().sum();
            if scan.targets[i] != IGNORE || total <= 0.0 {
                continue;
            }
            let (c, best) = argmax(row);
            let [x, y, _] = scan.xyz[i];
            let ring = if cfg.range_bin > 0.0 { (x.hypot(y) as f64 / cfg.range_bin) as usize } else { 0 };
            groups.entry((c, ring)).or_default().push((best / total, s as u32, i as u32));
        }
    }
    let mut out: Vec<Vec<u16>> = scans.iter().map(|s| vec![IGNORE; s.len()]).collect();
    for ((c, _), mut g) in groups {
        // Most confident first; ties by position, so the choice is the same on every run.
        g.sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
        let keep = (g.len() as f64 * cfg.fraction).ceil() as usize;
        for &(_, s, i) in &g[..keep.min(g.len())] {
            out[s as usize][i as usize] = (classes + c) as u16;
        }
    }
    out
}

/// Makes a round of pseudo-labels with `net` (one tiling of samples a scan, driven by `rng`).
pub fn make(
    net: &Network,
    scans: &[ScanData],
    n_v: usize,
    cfg: &SelfTraining,
    epoch: usize,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> candle_core::Result<PseudoLabels> {
    let votes = scans
        .iter()
        .map(|s| voxel_votes_in_passes(net, s, n_v, 1, rng, device))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Ok(PseudoLabels { epoch, targets: select(scans, &votes, net.classes, cfg) })
}

impl PseudoStats {
    /// One line for a person: how many voxels, and how many agree with the dense labels.
    pub fn describe(&self) -> String {
        let agree = if self.checked > 0 {
            format!(", {:.1} % of them agree with the dense labels", 100.0 * self.correct as f64 / self.checked as f64)
        } else {
            String::new()
        };
        format!("{} of {} unannotated voxels pseudo-labelled{agree}", self.labelled, self.unannotated)
    }
}

impl PseudoLabels {
    pub fn stats(&self, scans: &[ScanData], classes: usize) -> PseudoStats {
        let mut st = PseudoStats { unannotated: 0, labelled: 0, checked: 0, correct: 0 };
        for (scan, t) in scans.iter().zip(&self.targets) {
            for ((&p, &a), &l) in t.iter().zip(&scan.targets).zip(&scan.labels) {
                st.unannotated += (a == IGNORE) as usize;
                if p == IGNORE {
                    continue;
                }
                st.labelled += 1;
                if l != IGNORE {
                    st.checked += 1;
                    st.correct += (p as usize - classes == l as usize) as usize;
                }
            }
        }
        st
    }

    /// Puts the pseudo-labels of scan `scan` into a sample's targets where it has no annotation.
    pub fn fill(&self, scan: usize, idx: &[u32], targets: &mut [u16]) {
        for (t, &v) in targets.iter_mut().zip(idx) {
            if *t == IGNORE {
                *t = self.targets[scan][v as usize];
            }
        }
    }

    /// Writes the round atomically (a resumed run reads it back instead of remaking it).
    pub fn write(&self, path: &Path, scans: &[ScanData]) -> Result<(), ModelError> {
        let bytes: Vec<Vec<u8>> =
            self.targets.iter().map(|t| t.iter().flat_map(|v| v.to_le_bytes()).collect()).collect();
        let views = bytes
            .iter()
            .enumerate()
            .map(|(i, b)| {
                TensorView::new(Dtype::U16, vec![b.len() / 2], b)
                    .map(|v| (format!("scan.{i}"), v))
                    .map_err(|e| ModelError::Config(format!("{}: {e}", path.display())))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let meta = HashMap::from([
            ("epoch".to_string(), self.epoch.to_string()),
            ("scans".to_string(), scans.iter().map(|s| s.name.as_str()).collect::<Vec<_>>().join(",")),
        ]);
        let data = safetensors::serialize(views, Some(meta))
            .map_err(|e| ModelError::Config(format!("{}: {e}", path.display())))?;
        gidseg_io::write_atomic(path, |w| std::io::Write::write_all(w, &data))?;
        Ok(())
    }

    /// The round of `epoch` stored at `path` for these scans; None where the file is missing or
    /// holds another round; an error where it is unreadable or made for other scans.
    pub fn read(path: &Path, epoch: usize, scans: &[ScanData]) -> Result<Option<PseudoLabels>, ModelError> {
        let Ok(data) = std::fs::read(path) else { return Ok(None) };
        let bad =
            |m: String| ModelError::Config(format!("{}: {m}; delete it to remake the pseudo-labels", path.display()));
        let (_, md) = safetensors::SafeTensors::read_metadata(&data).map_err(|e| bad(e.to_string()))?;
        let md = md.metadata().clone().unwrap_or_default();
        if md.get("epoch").and_then(|e| e.parse::<usize>().ok()) != Some(epoch) {
            return Ok(None);
        }
        let names = scans.iter().map(|s| s.name.as_str()).collect::<Vec<_>>().join(",");
        if md.get("scans") != Some(&names) {
            return Err(bad("made for other training scans".into()));
        }
        let st = safetensors::SafeTensors::deserialize(&data).map_err(|e| bad(e.to_string()))?;
        let mut targets = Vec::with_capacity(scans.len());
        for (i, scan) in scans.iter().enumerate() {
            let t = st.tensor(&format!("scan.{i}")).map_err(|e| bad(e.to_string()))?;
            if t.dtype() != Dtype::U16 || t.shape() != [scan.len()] {
                return Err(bad(format!("scan.{i} is not U16 [{}]", scan.len())));
            }
            targets.push(t.data().chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect());
        }
        Ok(Some(PseudoLabels { epoch, targets }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(xyz: Vec<[f32; 3]>, targets: Vec<u16>, labels: Vec<u16>) -> ScanData {
        ScanData { name: "s".into(), xyz, targets, labels, ..Default::default() }
    }

    #[test]
    fn the_most_confident_fraction_of_each_class_and_ring_is_kept() {
        // Two classes; voxels 0-3 near (ring 0), 4-5 far (ring 1); voxel 6 annotated.
        let xyz = vec![
            [1.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [3.0, 0.0, 0.0],
            [4.0, 0.0, 0.0],
            [15.0, 0.0, 0.0],
            [0.0, 16.0, 0.0],
            [1.0, 1.0, 0.0],
        ];
        let s = scan(xyz, vec![IGNORE, IGNORE, IGNORE, IGNORE, IGNORE, IGNORE, 1], vec![0, 0, 1, 0, 1, 0, 1]);
        // Votes over two samples (sums of two softmaxes): class, confidence.
        let votes = vec![vec![
            1.8, 0.2, // 0: class 0, 0.9
            1.2, 0.8, // 1: class 0, 0.6
            0.6, 1.4, // 2: class 1, 0.7
            1.0, 0.0, // 3: class 0 from one sample, 1.0
            0.2, 1.8, // 4: far, class 1
            0.4, 1.6, // 5: far, class 1, less sure than 4, surer than 2
            2.0, 0.0, // 6: annotated, never pseudo-labelled
        ]];
        let cfg = SelfTraining { start: 0.5, fraction: 0.5, ..Default::default() };
        let t = select(std::slice::from_ref(&s), &votes, 2, &cfg);
        // Near class 0 (3 voxels): ceil(1.5) = 2 kept, voxels 3 and 0. Near class 1: voxel 2. Far
        // class 1 (2 voxels): voxel 4.
        assert_eq!(t[0], vec![2, IGNORE, 3, 2, 3, IGNORE, IGNORE]);
        let round = PseudoLabels { epoch: 4, targets: t };
        assert_eq!(
            round.stats(std::slice::from_ref(&s), 2),
            PseudoStats { unannotated: 6, labelled: 4, checked: 4, correct: 4 }
        );
        // One ring: class 1's three unannotated voxels give two, both far (4, then 5).
        let one = SelfTraining { range_bin: 0.0, ..cfg.clone() };
        let t1 = select(std::slice::from_ref(&s), &votes, 2, &one);
        assert_eq!(t1[0], vec![2, IGNORE, IGNORE, 2, 3, 3, IGNORE]);
        // A sample's targets take them only where it has no annotation.
        let mut targets = vec![IGNORE, 1, IGNORE];
        round.fill(0, &[0, 6, 1], &mut targets);
        assert_eq!(targets, vec![2, 1, IGNORE]);
    }

    #[test]
    fn a_round_reads_back_and_another_rounds_file_is_not_taken() {
        let s = scan(vec![[0.0; 3]; 3], vec![IGNORE; 3], vec![0; 3]);
        let scans = vec![s.clone(), ScanData { name: "t".into(), ..s }];
        let round = PseudoLabels { epoch: 10, targets: vec![vec![2, IGNORE, 3], vec![IGNORE; 3]] };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pseudo.safetensors");
        round.write(&path, &scans).unwrap();
        assert_eq!(PseudoLabels::read(&path, 10, &scans).unwrap(), Some(round));
        assert_eq!(PseudoLabels::read(&path, 15, &scans).unwrap(), None);
        let e = PseudoLabels::read(&path, 10, &scans[..1]).unwrap_err().to_string();
        assert!(e.contains("other training scans") && e.contains("pseudo.safetensors"), "{e}");
        std::fs::write(&path, b"not a file").unwrap();
        assert!(PseudoLabels::read(&path, 10, &scans).is_err());
    }

    #[test]
    fn refreshes_fall_on_start_and_every_few_epochs_after() {
        let cfg = SelfTraining { start: 0.67, every: 5, ..Default::default() };
        let r: Vec<Option<usize>> = [0, 19, 20, 24, 25, 29].iter().map(|&e| cfg.refresh_for(e, 30)).collect();
        assert_eq!(r, vec![None, None, Some(20), Some(20), Some(25), Some(25)]);
        assert_eq!(SelfTraining::default().refresh_for(30, 40), None, "off by default");
        // Short runs: at least one epoch before the first round, and none when no epoch is left.
        assert_eq!((cfg.start_epoch(4), cfg.start_epoch(2), cfg.start_epoch(1)), (Some(3), Some(1), None));
        let late = SelfTraining { start: 0.99, ..cfg.clone() };
        assert_eq!(late.start_epoch(10), None);
        assert!(SelfTraining { start: 1.0, ..cfg.clone() }.validate().unwrap_err().contains("start"));
        assert_eq!(cfg.weights(Some(&[1.0, 2.0]), 2), vec![1.0, 2.0, 0.5, 1.0]);
    }
}

//! The training loop end to end on a small hand-made scene: resume, checkpoints, corrupt files.

use candle_core::Device;
use gidseg_geom::sample::SampleMethod;
use gidseg_io::schema::IGNORE;
use gidseg_model::config::ModelConfig;
use gidseg_model::dataset::ScanData;
use gidseg_model::infer::{load_network, predict_voxels};
use gidseg_model::train::{Progress, TrainConfig, TrainSetup, train};
use rand::{Rng, SeedableRng};
use std::sync::atomic::AtomicBool;

/// A toy scene: a ground plane (class 0), a wall (class 1) and a pole (class 2), with PIM-like
/// features from the local shape; every 10th voxel annotated.
fn toy_scan(seed: u64, n: usize) -> ScanData {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (mut xyz, mut labels) = (Vec::new(), Vec::new());
    for i in 0..n {
        let c = i % 3;
        let p = match c {
            0 => [rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0), -1.7],
            1 => [5.0, rng.random_range(-10.0..10.0), rng.random_range(-1.7..3.0)],
            _ => [-3.0 + rng.random_range(-0.1..0.1), 2.0 + rng.random_range(-0.1..0.1), rng.random_range(-1.7..4.0)],
        };
        xyz.push(p);
        labels.push(c as u16);
    }
    let (j, k) = (2, 4);
    let pim = (0..n).flat_map(|i| (0..j * k).map(move |f| ((i % 3) as f32 * 0.3 + f as f32 * 0.01).min(1.0))).collect();
    let targets = labels.iter().enumerate().map(|(i, &l)| if i % 10 < 3 { l } else { IGNORE }).collect();
    ScanData {
        name: format!("toy{seed}"),
        intensity: vec![0.5; n],
        dist2: vec![0.01; n * k],
        xyz,
        pim,
        j,
        k,
        labels,
        targets,
        ..Default::default()
    }
}

fn small_model() -> ModelConfig {
    ModelConfig {
        edge_channels: vec![16, 16],
        knn_m: 8,
        pim_j: 2,
        pim_k: 4,
        recons: vec![32, 16],
        seg: vec![16],
        discriminator_hidden: vec![8],
        ..Default::default()
    }
}

fn setup<'a>(model: &'a ModelConfig, train: &'a TrainConfig, out: &std::path::Path, resume: bool) -> TrainSetup<'a> {
    TrainSetup {
        model,
        train,
        run_config: serde_json::json!({"model": model, "train": train}),
        class_names: vec!["ground".into(), "wall".into(), "pole".into()],
        gammas: vec![100.0, 25.0],
        n_v: 128,
        sample: Default::default(),
        out: out.to_path_buf(),
        resume,
        device: Device::Cpu,
        ranks: &gidseg_model::collective::Alone,
    }
}

fn losses(log: &std::path::Path) -> Vec<f64> {
    std::fs::read_to_string(log)
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "step")
        .map(|v| v["total"].as_f64().unwrap())
        .collect()
}

#[test]
fn resumed_run_continues_the_same_loss_curve_and_checkpoints_reload() {
    let model = small_model();
    let tcfg = TrainConfig { epochs: 4, batch_size: 2, samples_per_scan: 2, ..Default::default() };
    let scans = vec![toy_scan(1, 300), toy_scan(2, 300)];
    let val = vec![toy_scan(3, 200)];
    let dir = tempfile::tempdir().unwrap();
    let stop = AtomicBool::new(false);

    // One uninterrupted run.
    let full = dir.path().join("full");
    let summary = train(&setup(&model, &tcfg, &full, false), &scans, &val, &stop, &mut |_| {}).unwrap();
    assert_eq!((summary.epochs, summary.steps), (4, 8));
    let reference = losses(&full.join("log.jsonl"));
    assert_eq!(reference.len(), 8);

    // The same run, interrupted after 5 steps (mid-epoch) and resumed.
    let split = dir.path().join("split");
    let s = setup(&model, &tcfg, &split, false);
    let mut seen = 0;
    let stopping = AtomicBool::new(false);
    let first = train(&s, &scans, &val, &stopping, &mut |p| {
        if let Progress::Step { .. } = p {
            seen += 1;
            if seen == 5 {
                stopping.store(true, std::sync::atomic::Ordering::SeqCst);
            }
        }
    })
    .unwrap();
    assert!(first.interrupted && first.steps == 5);
    // A rerun without --resume refuses to overwrite.
    assert!(train(&s, &scans, &val, &stop, &mut |_| {}).is_err());
    let resumed = train(&setup(&model, &tcfg, &split, true), &scans, &val, &stop, &mut |_| {}).unwrap();
    assert_eq!(resumed.steps, 8);
    let curve = losses(&split.join("log.jsonl"));
    assert_eq!(curve.len(), 8);
    for (a, b) in curve.iter().zip(&reference) {
        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "resumed curve {curve:?} vs {reference:?}");
    }
    // A changed configuration does not resume silently.
    let other = TrainConfig { lr: tcfg.lr * 0.5, ..tcfg.clone() };
    assert!(train(&setup(&model, &other, &split, true), &scans, &val, &stop, &mut |_| {}).is_err());

    // best.safetensors reloads to identical predictions.
    let (net_a, _, info) = load_network(&full.join("best.safetensors"), &model, &Device::Cpu).unwrap();
    let (net_b, _, _) = load_network(&full.join("best.safetensors"), &model, &Device::Cpu).unwrap();
    assert_eq!(info.class_names.len(), 3);
    let mut r1 = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut r2 = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let pa = predict_voxels(&net_a, &val[0], 128, &mut r1, &Device::Cpu).unwrap();
    let pb = predict_voxels(&net_b, &val[0], 128, &mut r2, &Device::Cpu).unwrap();
    assert_eq!(pa, pb);
    assert!(full.join("best.safetensors.json").exists());
}

#[test]
fn farthest_point_samples_train_deterministically_and_differ_from_uniform() {
    let model = small_model();
    let tcfg = TrainConfig { epochs: 2, batch_size: 2, samples_per_scan: 2, ..Default::default() };
    let scans = vec![toy_scan(1, 300), toy_scan(2, 300)];
    let val = vec![toy_scan(3, 200)];
    let dir = tempfile::tempdir().unwrap();
    let stop = AtomicBool::new(false);
    let curve = |name: &str, sample| {
        let out = dir.path().join(name);
        let s = TrainSetup { sample, ..setup(&model, &tcfg, &out, false) };
        train(&s, &scans, &val, &stop, &mut |_| {}).unwrap();
        losses(&out.join("log.jsonl"))
    };
    let fps = curve("fps", SampleMethod::Fps);
    assert_eq!(fps.len(), 4);
    assert_eq!(fps, curve("fps-again", SampleMethod::Fps));
    assert_ne!(fps, curve("uniform", SampleMethod::Uniform));
}

#[test]
fn interrupt_saves_a_checkpoint_that_resumes() {
    let model = small_model();
    let tcfg = TrainConfig { epochs: 2, batch_size: 1, samples_per_scan: 2, ..Default::default() };
    let scans = vec![toy_scan(1, 200)];
    let dir = tempfile::tempdir().unwrap();
    let stop = AtomicBool::new(false);
    let mut steps = 0;
    let s = setup(&model, &tcfg, dir.path(), false);
    let summary = train(&s, &scans, &[], &stop, &mut |p| {
        if let Progress::Step { .. } = p {
            steps += 1;
            if steps == 3 {
                stop.store(true, std::sync::atomic::Ordering::SeqCst);
            }
        }
    })
    .unwrap();
    assert!(summary.interrupted);
    assert_eq!(summary.steps, 3);
    stop.store(false, std::sync::atomic::Ordering::SeqCst);
    let resumed = train(&setup(&model, &tcfg, dir.path(), true), &scans, &[], &stop, &mut |_| {}).unwrap();
    assert_eq!(resumed.steps, 4);
    assert_eq!(losses(&dir.path().join("log.jsonl")).len(), 4);
}

#[test]
fn corrupt_and_mismatched_checkpoints_are_clear_errors() {
    let model = small_model();
    let tcfg = TrainConfig { epochs: 1, batch_size: 1, samples_per_scan: 1, ..Default::default() };
    let dir = tempfile::tempdir().unwrap();
    let stop = AtomicBool::new(false);
    train(&setup(&model, &tcfg, dir.path(), false), &[toy_scan(1, 200)], &[], &stop, &mut |_| {}).unwrap();
    let best = dir.path().join("best.safetensors");
    let bytes = std::fs::read(&best).unwrap();

    let cut = dir.path().join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_network(&cut, &model, &Device::Cpu).err().unwrap().to_string();
    assert!(err.contains("cut.safetensors"), "{err}");

    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"not a checkpoint at all").unwrap();
    assert!(load_network(&junk, &model, &Device::Cpu).err().unwrap().to_string().contains("junk.safetensors"));

    let wider = ModelConfig { edge_channels: vec![32, 16], ..small_model() };
    let err = load_network(&best, &wider, &Device::Cpu).err().unwrap().to_string();
    assert!(err.contains("shape"), "{err}");
}

#[test]
fn self_training_labels_half_the_unannotated_voxels_and_resumes_on_the_same_curve() {
    let model = small_model();
    let plain = TrainConfig { epochs: 4, batch_size: 2, samples_per_scan: 2, ..Default::default() };
    let mut tcfg = plain.clone();
    tcfg.self_training = gidseg_model::pseudo::SelfTraining { start: 0.5, every: 1, ..Default::default() };
    let scans = vec![toy_scan(1, 300), toy_scan(2, 300)];
    let dir = tempfile::tempdir().unwrap();
    let stop = AtomicBool::new(false);
    let base = dir.path().join("plain");
    train(&setup(&model, &plain, &base, false), &scans, &[], &stop, &mut |_| {}).unwrap();
    let full = dir.path().join("full");
    let mut rounds = Vec::new();
    train(&setup(&model, &tcfg, &full, false), &scans, &[], &stop, &mut |p| {
        if let Progress::Pseudo { epoch, stats } = p {
            rounds.push((epoch, *stats));
        }
    })
    .unwrap();
    assert_eq!(rounds.iter().map(|r| r.0).collect::<Vec<_>>(), vec![2, 3], "a round after epochs 2 and 3");
    for (_, s) in &rounds {
        // 420 unannotated voxels; half of each (class, ring) group, rounded up.
        assert_eq!(s.unannotated, 420);
        assert!(s.labelled >= 210 && s.labelled <= 230, "{s:?}");
        assert_eq!(s.checked, s.labelled, "the toy scans are densely labelled");
    }
    let (reference, without) = (losses(&full.join("log.jsonl")), losses(&base.join("log.jsonl")));
    assert_eq!(reference[..4], without[..4], "the first two epochs train on the annotations alone");
    assert_ne!(reference[4..], without[4..], "then the pseudo-labels join the loss");
    assert!(full.join("pseudo.safetensors").is_file());

    // Interrupted in epoch 3 (after the round of epoch 2 was made) and resumed: the same curve.
    let split = dir.path().join("split");
    let stopping = AtomicBool::new(false);
    let mut seen = 0;
    train(&setup(&model, &tcfg, &split, false), &scans, &[], &stopping, &mut |p| {
        if let Progress::Step { .. } = p {
            seen += 1;
            if seen == 5 {
                stopping.store(true, std::sync::atomic::Ordering::SeqCst);
            }
        }
    })
    .unwrap();
    train(&setup(&model, &tcfg, &split, true), &scans, &[], &stop, &mut |_| {}).unwrap();
    let curve = losses(&split.join("log.jsonl"));
    assert_eq!(curve.len(), reference.len());
    for (a, b) in curve.iter().zip(&reference) {
        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "resumed curve {curve:?} vs {reference:?}");
    }
}

/// The validation mIoU of each epoch in a run's log.
fn val_mious(log: &std::path::Path) -> Vec<f64> {
    std::fs::read_to_string(log)
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "epoch")
        .filter_map(|v| v["val"]["miou"].as_f64())
        .collect()
}

/// Data parallelism: R ranks sharing each batch of B samples (B/R each) give the losses and
/// validation of one process with batch B, up to the order of float sums; only rank 0 writes. Ranks
/// are threads here (the same all-reduce semantics as MPI; `crates/gidseg/tests/mpi.rs` runs the
/// real thing). Three ranks on batches of 4 give two ranks one sample and one rank two; the odd
/// last batch of an epoch leaves a rank without a sample. The discriminator is on, as by default.
#[test]
fn ranks_sharing_each_batch_train_as_one_process() {
    use gidseg_model::collective::ThreadRanks;
    let model = small_model();
    let tcfg = TrainConfig { epochs: 2, batch_size: 4, samples_per_scan: 3, ..Default::default() };
    let scans = vec![toy_scan(1, 300), toy_scan(2, 300)];
    let val = vec![toy_scan(3, 200), toy_scan(4, 200), toy_scan(5, 200)];
    let dir = tempfile::tempdir().unwrap();
    let stop = AtomicBool::new(false);
    let one = dir.path().join("one");
    train(&setup(&model, &tcfg, &one, false), &scans, &val, &stop, &mut |_| {}).unwrap();
    let (reference, ref_val) = (losses(&one.join("log.jsonl")), val_mious(&one.join("log.jsonl")));
    assert_eq!((reference.len(), ref_val.len()), (4, 2), "6 samples an epoch in batches of 4 and 2");
    for size in [2, 3] {
        let group = ThreadRanks::group(size);
        let outs: Vec<std::path::PathBuf> = (0..size).map(|r| dir.path().join(format!("ranks{size}-{r}"))).collect();
        std::thread::scope(|s| {
            for (ranks, out) in group.iter().zip(&outs) {
                let (model, tcfg, scans, val, stop) = (&model, &tcfg, &scans, &val, &stop);
                s.spawn(move || {
                    let setup = TrainSetup { ranks, ..setup(model, tcfg, out, false) };
                    let summary = train(&setup, scans, val, stop, &mut |_| {}).unwrap();
                    assert_eq!(summary.steps, 4);
                });
            }
        });
        let log = outs[0].join("log.jsonl");
        let (curve, curve_val) = (losses(&log), val_mious(&log));
        for (a, b) in curve.iter().zip(&reference) {
            assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{size} ranks: {curve:?} vs {reference:?}");
        }
        assert_eq!(curve.len(), reference.len());
        for (a, b) in curve_val.iter().zip(&ref_val) {
            assert!((a - b).abs() <= 1e-3, "{size} ranks: validation {curve_val:?} vs {ref_val:?}");
        }
        assert!(outs[0].join("best.safetensors").is_file() && outs[0].join("last.safetensors").is_file());
        for out in &outs[1..] {
            assert!(!out.join("log.jsonl").exists() && !out.join("last.safetensors").exists(), "only rank 0 writes");
        }
    }
}

/// A stop signal that reaches one rank only stops every rank at the same step; rank 0 saves the
/// checkpoint, and a resumed run of the ranks ends on the uninterrupted run's losses.
#[test]
fn a_stop_on_one_rank_stops_every_rank_at_the_same_step() {
    use gidseg_model::collective::{Collective, ThreadRanks};
    let model = small_model();
    let tcfg = TrainConfig { epochs: 2, batch_size: 2, samples_per_scan: 3, ..Default::default() };
    let scans = vec![toy_scan(1, 300), toy_scan(2, 300)];
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole");
    train(&setup(&model, &tcfg, &whole, false), &scans, &[], &AtomicBool::new(false), &mut |_| {}).unwrap();
    let reference = losses(&whole.join("log.jsonl"));
    let run = |resume: bool, stop_rank1_at: Option<u64>| -> Vec<u64> {
        let group = ThreadRanks::group(2);
        let out = dir.path().join("ranks");
        std::thread::scope(|s| {
            let handles: Vec<_> = group
                .iter()
                .map(|ranks| {
                    let (model, tcfg, scans, out) = (&model, &tcfg, &scans, &out);
                    s.spawn(move || {
                        let stop = AtomicBool::new(false);
                        let setup = TrainSetup { ranks, ..setup(model, tcfg, out, resume) };
                        let summary = train(&setup, scans, &[], &stop, &mut |p| {
                            if let (Progress::Step { step, .. }, Some(at)) = (p, stop_rank1_at)
                                && ranks.rank() == 1
                                && step == at
                            {
                                stop.store(true, std::sync::atomic::Ordering::SeqCst);
                            }
                        })
                        .unwrap();
                        summary.steps
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        })
    };
    assert_eq!(run(false, Some(2)), vec![2, 2], "both ranks stopped after step 2");
    assert_eq!(run(true, None), vec![6, 6]);
    let curve = losses(&dir.path().join("ranks/log.jsonl"));
    assert_eq!(curve.len(), reference.len());
    for (a, b) in curve.iter().zip(&reference) {
        assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{curve:?} vs {reference:?}");
    }
}

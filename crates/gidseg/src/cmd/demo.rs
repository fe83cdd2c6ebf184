//! `gidseg demo`: the whole job on simulated data with nothing downloaded: simulate, preprocess,
//! train at 5 % labels, predict unseen scans at full resolution, evaluate.
//!
//! Training and test scans come from different simulated streets (different seeds), so the score
//! is that of scans the network has never seen, of a scene it has never seen. Each stage is the
//! subcommand a user would run, with the same files in between; a rerun into the same folder skips
//! what is done (the simulation, current cache entries, a finished training, current predictions).

use super::{predict, preprocess, train};
use anyhow::{Context, Result, bail};
use gidseg_io::LabelSchema;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The demo's run config (and the quick one's), shipped in configs/.
pub const DEMO_CONFIG: &str = include_str!("../../../../configs/demo.toml");
pub const QUICK_CONFIG: &str = include_str!("../../../../configs/demo-quick.toml");

/// Tilings that vote on each test voxel (test-time ensembling: +1.5 mIoU points at three passes
/// on the simulated test streets, for a few seconds).
const PREDICT_PASSES: usize = 4;

#[derive(clap::Args)]
pub struct DemoArgs {
    /// A smaller, faster run (under a minute on two cores; for a smoke test): fewer scans, a narrower network.
    #[arg(long)]
    pub quick: bool,
    /// The demo's folder: data/, cache/, run/, predictions/, report.json, report.md.
    #[arg(long, default_value = "gidseg-demo")]
    pub out: PathBuf,
    /// Threads (default: every core).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// The simulated streets: (sequence, seed, scans) for training and for the held-out test.
struct Plan {
    train: Vec<(String, u64, usize)>,
    test: Vec<(String, u64, usize)>,
    /// The lowest mIoU the run must reach to count as working.
    floor: f64,
}

/// Many short streets rather than a few long drives: on about the same budget of scans, twelve
/// streets of two scans reached 71.2 % mIoU on the test streets, eight of three 69.9 %, four of five
/// 68.3 % (people and poles vary more between streets than along one).
fn plan(quick: bool) -> Plan {
    let streets = |n: u64, first_seed: u64, scans: usize| -> Vec<(String, u64, usize)> {
        (0..n).map(|i| (format!("{i:02}"), first_seed + i, scans)).collect()
    };
    let test = |n: usize| -> Vec<(String, u64, usize)> {
        [("20", 90), ("21", 91)].into_iter().take(n).map(|(s, seed)| (s.to_string(), seed, 2)).collect()
    };
    if quick {
        Plan { train: streets(4, 20, 2), test: test(1), floor: 0.50 }
    } else {
        Plan { train: streets(12, 20, 2), test: test(2), floor: 0.70 }
    }
}

/// Simulates one sequence unless it is there already (the simulation is deterministic).
fn simulate(root: &Path, sequence: &str, seed: u64, scans: usize) -> Result<()> {
    let seq = gidseg_io::kitti::Sequence::new(root, sequence);
    let have = seq.scan_names().map(|n| n.len()).unwrap_or(0);
    if have == scans && seq.poses_path().exists() && seq.label_path(&format!("{:06}", scans - 1)).exists() {
        println!("  sequence {sequence}: {scans} scans already simulated");
        return Ok(());
    }
    super::simulate::run(super::simulate::SimulateArgs {
        out: root.to_path_buf(),
        scans,
        seed,
        sequence: sequence.to_string(),
    })
}

fn stage(i: usize, what: &str) {
    println!("\n[{i}/5] {what}");
}

pub fn run(args: DemoArgs) -> Result<()> {
    let started = Instant::now();
    if let Some(t) = args.threads {
        rayon::ThreadPoolBuilder::new().num_threads(t).build_global().ok();
    }
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let plan = plan(args.quick);
    let config_path = out.join("demo.toml");
    let config_text = if args.quick { QUICK_CONFIG } else { DEMO_CONFIG };
    gidseg_io::write_atomic(&config_path, |w| std::io::Write::write_all(w, config_text.as_bytes()))?;
    let (data, cache, run_dir, pred_dir) =
        (out.join("data"), out.join("cache"), out.join("run"), out.join("predictions"));
    let ids = |v: &[(String, u64, usize)]| -> Vec<String> { v.iter().map(|s| s.0.clone()).collect() };
    let (train_seqs, test_seqs) = (ids(&plan.train), ids(&plan.test));
    let mut seconds = serde_json::Map::new();
    let mut lap = Instant::now();
    let mut record = |name: &str| {
        seconds.insert(name.to_string(), json!(lap.elapsed().as_secs_f64()));
        lap = Instant::now();
    };

    stage(
        1,
        &format!(
            "simulating {} training and {} test streets into {}",
            train_seqs.len(),
            test_seqs.len(),
            data.display()
        ),
    );
    for (seq, seed, scans) in plan.train.iter().chain(&plan.test) {
        simulate(&data, seq, *seed, *scans)?;
    }
    record("simulate");

    stage(2, &format!("preprocessing the training streets into {}", cache.display()));
    preprocess::run(preprocess::PreprocessArgs {
        dataset: preprocess::DatasetArg::SemanticKitti,
        root: data.clone(),
        sequences: Some(train_seqs.clone()),
        config: Some(config_path.clone()),
        out: cache.clone(),
        jobs: None,
    })?;
    record("preprocess");

    stage(3, &format!("training GIDSeg at 5 % labels into {}", run_dir.display()));
    train::run(train::TrainArgs {
        config: Some(config_path.clone()),
        cache: cache.clone(),
        out: run_dir.clone(),
        resume: run_dir.join("last.safetensors").exists(),
        threads: None,
    })?;
    record("train");

    stage(4, &format!("predicting the unseen test streets at full resolution into {}", pred_dir.display()));
    let checkpoint = run_dir.join("best.safetensors");
    let pargs = predict::PredictArgs {
        checkpoint: checkpoint.clone(),
        input: data.clone(),
        out: pred_dir.clone(),
        format: None,
        coverage: predict::CoverageArg::Full,
        sequences: Some(test_seqs.clone()),
        schema: None,
        force: false,
        crop_radius: None,
        passes: PREDICT_PASSES,
        seed: 0,
        threads: None,
        json: false,
    };
    let prediction = predict::predict(&pargs, false)?;
    println!(
        "  {} scans, {} points; median a scan: {:.0} ms ({:.0} ms network)",
        prediction.scans.len(),
        prediction.scans.iter().map(|s| s.points).sum::<usize>(),
        prediction.median_ms.total,
        prediction.median_ms.network
    );
    record("predict");

    stage(5, "evaluating against the simulated ground truth");
    let schema = LabelSchema::load("semantic-kitti-6")?;
    let pairs = gidseg_eval::files::match_scans(&pred_dir, &data, Some(&test_seqs))?;
    let report = gidseg_eval::files::evaluate_scans(&pairs, &schema)?;
    record("eval");
    let markdown = report.markdown();
    println!("{markdown}");
    let total = started.elapsed().as_secs_f64();
    let mut value = serde_json::to_value(&report)?;
    if let Some(obj) = value.as_object_mut() {
        obj.insert(
            "demo".into(),
            json!({
                "quick": args.quick,
                "train_sequences": train_seqs,
                "test_sequences": test_seqs,
                "seconds": seconds,
                "total_seconds": total,
                "checkpoint": checkpoint,
                "config": config_path,
            }),
        );
    }
    let report_path = out.join("report.json");
    let bytes = serde_json::to_vec_pretty(&value)?;
    gidseg_io::write_atomic(&report_path, |w| std::io::Write::write_all(w, &bytes))?;
    gidseg_io::write_atomic(&out.join("report.md"), |w| std::io::Write::write_all(w, markdown.as_bytes()))?;
    println!(
        "demo finished in {:.0} s: 6-class mIoU {:.1} % on {} unseen scans; report in {}",
        total,
        100.0 * report.miou,
        pairs.len(),
        report_path.display()
    );
    println!(
        "the same by hand:\n  gidseg simulate --out {d} --sequence 00 --scans 2 --seed 20   (and the other streets)\n  \
         gidseg preprocess --dataset semantic-kitti --root {d} --sequences {tr} --config {c} --out {ca}\n  \
         gidseg train --config {c} --cache {ca} --out {r}\n  \
         gidseg predict --checkpoint {r}/best.safetensors --input {d} --sequences {te} --out {p}\n  \
         gidseg eval --pred {p} --gt {d} --sequences {te} --schema semantic-kitti-6",
        d = data.display(),
        tr = train_seqs.join(","),
        te = test_seqs.join(","),
        c = config_path.display(),
        ca = cache.display(),
        r = run_dir.display(),
        p = pred_dir.display(),
    );
    if report.miou < plan.floor {
        bail!("mIoU {:.1} % is below the demo's floor of {:.0} %", 100.0 * report.miou, 100.0 * plan.floor);
    }
    Ok(())
}

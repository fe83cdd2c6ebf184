//! `gidseg experiment`: a label-ratio run on the real fixture (tiny networks, two epochs) killed
//! mid-run resumes where it stopped, keeps the finished cell, and writes both models' tables.

mod common;
use common::{expect_clean_error, fixtures, gidseg};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const TINY: &str = r#"
[preprocess.labels]
schema = "semantic-kitti-6"
[preprocess.accumulate]
window = 0
crop_radius = 12.0
[preprocess.sample]
n_v = 512
[model]
edge_channels = [16, 16]
knn_m = 8
recons = [32, 16]
seg = [16]
[model.pointnet]
local = [16, 16]
global = [16, 32]
head = [32]
tnet_shared = [16, 32]
tnet_fc = [16]
[train]
epochs = 30
batch_size = 1
samples_per_scan = 2
validate_every = 10
[split]
train = ["00/000000"]
val = ["00/000001"]
"#;

#[test]
fn a_killed_experiment_resumes_and_keeps_finished_cells() {
    let Some(data) = fixtures() else { return };
    let root = data.join("semantickitti");
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tiny.toml");
    std::fs::write(&config, TINY).unwrap();
    let out = dir.path().join("exp");
    let args: Vec<String> = [
        "experiment",
        "label-ratio",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--root",
        root.to_str().unwrap(),
        "--train",
        "00",
        "--test",
        "00/000002",
        "--seeds",
        "1",
        "--ratios",
        "0.05",
        "--models",
        "gidseg,pointnet",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let first = out.join("runs/gidseg-r0.05-s0/result.json");
    let second_run = out.join("runs/pointnet-r0.05-s0/run/log.jsonl");
    let mut child = Command::new(env!("CARGO_BIN_EXE_gidseg"))
        .args(&args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once the first cell is done and the second one's training has begun.
    let started = Instant::now();
    while !(first.exists() && second_run.exists()) {
        assert!(child.try_wait().unwrap().is_none(), "the experiment ended before it could be killed");
        assert!(started.elapsed() < Duration::from_secs(120), "the first cell took too long");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!out.join("label_ratio.md").exists(), "the tables are written only at the end");
    assert!(!out.join("runs/pointnet-r0.05-s0/result.json").exists(), "the killed cell has no result");
    let kept = std::fs::read(&first).unwrap();

    let rerun = gidseg(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    let stdout = String::from_utf8_lossy(&rerun.stdout);
    assert!(rerun.status.success(), "rerun failed: {}", String::from_utf8_lossy(&rerun.stderr));
    assert!(stdout.contains("gidseg-r0.05-s0: done before"), "{stdout}");
    assert_eq!(std::fs::read(&first).unwrap(), kept, "a finished cell is not redone");
    let table = std::fs::read_to_string(out.join("label_ratio.md")).unwrap();
    for row in ["| GIDSeg |", "| PointNet |", "mIoU (5 %)", "| ground |"] {
        assert!(table.contains(row), "{row} missing from:\n{table}");
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("label_ratio.json")).unwrap()).unwrap();
    assert_eq!(json["cells"].as_array().unwrap().len(), 2);
    // Every cell was evaluated on the test scan's points, six classes.
    for cell in json["cells"].as_array().unwrap() {
        assert_eq!(cell["per_class"].as_array().unwrap().len(), 6);
        let miou = cell["miou"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&miou), "{cell}");
    }
}

#[test]
fn bad_experiment_arguments_are_clean_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("e");
    let o = out.to_str().unwrap();
    expect_clean_error(
        &["experiment", "label-ratio", "--out", o, "--models", "gidseg,pointnet3"],
        "unknown model `pointnet3`",
    );
    expect_clean_error(&["experiment", "label-ratio", "--out", o, "--ratios", "0.05,1.5"], "label ratio 1.5");
    expect_clean_error(&["experiment", "ablation", "--out", o, "--root", o], "--root needs --train");
}

/// The tiny networks on airborne LAS tiles: 40 m sub-maps, ASPRS classes.
const TINY_LAS: &str = r#"
[preprocess.labels]
schema = "asprs"
[preprocess.accumulate]
window = 0
submap = [40.0, 40.0, 40.0]
[preprocess.sample]
n_v = 512
[model]
edge_channels = [16, 16]
knn_m = 8
recons = [32, 16]
seg = [16]
xyz_scale = 20.0
[train]
epochs = 2
batch_size = 1
samples_per_scan = 2
validate_every = 1
[split]
val_every = 3
"#;

#[test]
fn variants_cross_validate_las_tiles_and_read_their_colour_nir_and_returns() {
    let Some(data) = fixtures() else { return };
    let root = data.join("las/ign");
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tiny.toml");
    std::fs::write(&config, TINY_LAS).unwrap();
    let variants = dir.path().join("variants.toml");
    std::fs::write(
        &variants,
        "[[variant]]\nname = \"xyz and intensity\"\n\n[[variant]]\nname = \"with colour, NIR, returns\"\n\
         [variant.set]\n\"model.features\" = [\"rgb\", \"nir\", \"returns\"]\n\"model.ccd_loss\" = \"l2\"\n",
    )
    .unwrap();
    let out = dir.path().join("exp");
    let (c, v, o, r) =
        (config.to_str().unwrap(), variants.to_str().unwrap(), out.to_str().unwrap(), root.to_str().unwrap());
    let args = ["experiment", "variants", "--config", c, "--variants", v, "--out", o, "--root", r];
    let run = gidseg(&[&args[..], &["--dataset", "las", "--folds", "2", "--seeds", "1"]].concat());
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    // Two folds of two tiles each: every fold tests the tiles the other trains on.
    for f in 0..2 {
        let test: Vec<_> = std::fs::read_dir(out.join(format!("folds/f2-{f}/test"))).unwrap().collect();
        let train: Vec<_> = std::fs::read_dir(out.join(format!("folds/f2-{f}/train"))).unwrap().collect();
        assert_eq!((test.len(), train.len()), (2, 2));
    }
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("variants.json")).unwrap()).unwrap();
    let cells = json["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 4, "two variants x two folds");
    for cell in cells {
        assert!(cell["fold"].as_u64().unwrap() < 2 && cell["val_miou"].as_f64().is_some(), "{cell}");
        assert!((0.0..=1.0).contains(&cell["miou"].as_f64().unwrap()));
    }
    // The summary is the mean over the folds, one entry a variant.
    let summary = json["summary"].as_array().unwrap();
    let mean: f64 = cells[..2].iter().map(|c| c["miou"].as_f64().unwrap()).sum::<f64>() / 2.0;
    assert_eq!(summary[0]["seeds"], 1);
    assert!((summary[0]["miou"]["mean"].as_f64().unwrap() - mean).abs() < 1e-12, "{}", summary[0]);
    let table = std::fs::read_to_string(out.join("variants.md")).unwrap();
    assert!(table.contains("| with colour, NIR, returns |") && table.contains("val mIoU"), "{table}");

    // The features' checkpoint reads 4 + 6 channels, and refuses a scan without colour.
    let ckpt = out.join("runs/with-colour-nir-returns-s0-f0/run/best.safetensors");
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ckpt.with_extension("safetensors.json")).unwrap()).unwrap();
    assert_eq!(meta["config"]["model"]["features"], serde_json::json!(["rgb", "nir", "returns"]));
    let scan = data.join("semantickitti/sequences/00/velodyne/000000.bin");
    let pred = dir.path().join("pred");
    let refused = gidseg(&[
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--input",
        scan.to_str().unwrap(),
        "--out",
        pred.to_str().unwrap(),
        "--format",
        "ply",
    ]);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success(), "a scan without colour was predicted");
    assert!(stderr.contains("no colour") && stderr.contains("model.features"), "{stderr}");
}

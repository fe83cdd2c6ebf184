//! `gidseg preprocess` then `gidseg train` on the real fixture with the quick config.

mod common;
use common::*;

#[test]
fn preprocess_then_train_writes_a_run_folder_and_resumes() {
    let Some(data) = fixtures() else { return };
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/quick.toml");
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let run = dir.path().join("run");
    let root = data.join("semantickitti");
    let pre = gidseg(&[
        "preprocess",
        "--dataset",
        "semantic-kitti",
        "--root",
        root.to_str().unwrap(),
        "--sequences",
        "00",
        "--config",
        config,
        "--out",
        cache.to_str().unwrap(),
    ]);
    assert!(pre.status.success(), "{}", String::from_utf8_lossy(&pre.stderr));
    let args = ["train", "--config", config, "--cache", cache.to_str().unwrap(), "--out", run.to_str().unwrap()];
    let out = gidseg(&args);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in ["config.toml", "log.jsonl", "last.safetensors", "best.safetensors", "best.safetensors.json"] {
        assert!(run.join(f).is_file(), "missing {f}");
    }
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("best.safetensors.json")).unwrap()).unwrap();
    assert_eq!(info["class_names"].as_array().unwrap().len(), 6);
    // A second run into the same folder must not overwrite it; --resume of a finished run is a no-op.
    expect_clean_error(&args, "--resume");
    let mut resume = args.to_vec();
    resume.push("--resume");
    assert!(gidseg(&resume).status.success());
    // split.train keeps only the named entries for training; split.val holds its own out.
    let text = std::fs::read_to_string(config)
        .unwrap()
        .replace("[split]\nval_every = 0", "[split]\nval_every = 0\ntrain = [\"00/000000\"]\nval = [\"00/000001\"]");
    assert!(text.contains("train = ["), "quick.toml's [split] changed");
    let named = dir.path().join("named.toml");
    std::fs::write(&named, text).unwrap();
    let o = gidseg(&[
        "train",
        "--config",
        named.to_str().unwrap(),
        "--cache",
        cache.to_str().unwrap(),
        "--out",
        dir.path().join("named_run").to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("training on 1 entries") && stderr.contains("validating on 1"), "{stderr}");
    // A cache made with other settings is refused.
    expect_clean_error(
        &["train", "--cache", cache.to_str().unwrap(), "--out", dir.path().join("other").to_str().unwrap()],
        "other preprocessing settings",
    );
}

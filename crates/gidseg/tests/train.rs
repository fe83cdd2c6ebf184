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
    std::fs::write(&named, &text).unwrap();
    // `gidseg train` with a config into a run folder of that name, on the cache.
    let train_args = |config: &std::path::Path, run: &str| -> Vec<String> {
        let (config, run) = (config.display(), dir.path().join(run));
        let line = format!("train --config {config} --cache {} --out {}", cache.display(), run.display());
        line.split(' ').map(String::from).collect()
    };
    let args_named = train_args(&named, "named_run");
    let o = gidseg(&args_named.iter().map(String::as_str).collect::<Vec<_>>());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("training on 1 entries") && stderr.contains("validating on 1"), "{stderr}");
    // A sequence name in split.val names each of its scans: here every entry validates.
    let whole = dir.path().join("whole.toml");
    std::fs::write(&whole, text.replace("val = [\"00/000001\"]", "val = [\"00\"]")).unwrap();
    let args_whole = train_args(&whole, "whole_run");
    expect_clean_error(
        &args_whole.iter().map(String::as_str).collect::<Vec<_>>(),
        "every entry is in the validation split",
    );
    // A cache made with other settings is refused.
    expect_clean_error(
        &["train", "--cache", cache.to_str().unwrap(), "--out", dir.path().join("other").to_str().unwrap()],
        "other preprocessing settings",
    );
}

#[test]
fn training_says_what_it_cannot_do_and_why() {
    let Some(data) = fixtures() else { return };
    let dir = tempfile::tempdir().unwrap();
    let quick = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/quick.toml")).unwrap();
    // The 19 SemanticKITTI classes, scan 000001 validating: most classes have no voxel there.
    let config = dir.path().join("nineteen.toml");
    std::fs::write(
        &config,
        quick
            .replace("schema = \"semantic-kitti-6\"", "schema = \"semantic-kitti\"")
            .replace("val_every = 0", "val = [\"00/000001\"]")
            .replace("epochs = 4", "epochs = 1"),
    )
    .unwrap();
    let (config, cache) = (config.to_str().unwrap(), dir.path().join("cache"));
    preprocess_kitti(&data.join("semantickitti"), config, &cache);
    let out =
        gidseg(&["train", "--config", config, "--cache", cache.to_str().unwrap(), "--out", s(&dir.path().join("run"))]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let line = stderr.lines().find(|l| l.starts_with("validation cannot score ")).unwrap_or_else(|| panic!("{stderr}"));
    assert!(line.contains("bicycle") && !line.contains("car,") && !line.contains("road"), "{line}");
    // A config whose [preprocess] differs from the cache's: the error names each setting that differs.
    let other = dir.path().join("other.toml");
    std::fs::write(&other, std::fs::read_to_string(config).unwrap().replace("n_v = 1024", "n_v = 2048")).unwrap();
    let e = expect_clean_error(
        &["train", "--config", s(&other), "--cache", cache.to_str().unwrap(), "--out", s(&dir.path().join("run2"))],
        "preprocess.sample.n_v: cache 1024, config 2048",
    );
    assert_eq!(e.matches(": cache ").count(), 1, "only n_v differs: {e}");
    // A config key given as a flag: the usage error points at the key.
    let o = gidseg(&["train", "--epochs", "3", "--cache", "c", "--out", "o"]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr.contains("--epochs is no flag, but `train.epochs` is a key of the run config"), "{stderr}");
}

fn s(p: &std::path::Path) -> &str {
    p.to_str().unwrap()
}

//! `mpirun -n 2 gidseg train` (the `mpi` feature) against one process on the real fixture: with the
//! same seed, two ranks sharing each batch of 2 give the one-process losses and validation, and
//! only rank 0 writes. Needs Open MPI's `mpirun` (Debian: openmpi-bin); `.ci/run` runs it with
//! `cargo test --release -p gidseg --features mpi --test mpi`. Without the feature, a rank that an
//! MPI launcher started refuses to train alone.

#[cfg(feature = "mpi")]
mod common;
#[cfg(feature = "mpi")]
use common::*;
#[cfg(feature = "mpi")]
use std::path::Path;
use std::process::Command;

#[cfg(feature = "mpi")]
fn steps_and_val(log: &Path) -> (Vec<f64>, Vec<f64>) {
    let lines: Vec<serde_json::Value> =
        std::fs::read_to_string(log).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let steps = lines.iter().filter(|v| v["kind"] == "step").map(|v| v["total"].as_f64().unwrap()).collect();
    let val = lines.iter().filter(|v| v["kind"] == "epoch").filter_map(|v| v["val"]["miou"].as_f64()).collect();
    (steps, val)
}

#[cfg(feature = "mpi")]
#[test]
fn two_ranks_train_as_one_process_of_the_whole_batch() {
    let Some(data) = fixtures() else { return };
    let dir = tempfile::tempdir().unwrap();
    // The quick config at batch 2, scans 000001 and 000002 validating (one a rank).
    let quick = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/quick.toml")).unwrap();
    let config = dir.path().join("mpi.toml");
    let text = quick
        .replace("batch_size = 1", "batch_size = 2")
        .replace("val_every = 0", "val = [\"00/000001\", \"00/000002\"]");
    assert_ne!(text, quick);
    std::fs::write(&config, text).unwrap();
    let (config, cache) = (config.to_str().unwrap(), dir.path().join("cache"));
    preprocess_kitti(&data.join("semantickitti"), config, &cache);
    let (one, two) = (dir.path().join("one"), dir.path().join("two"));
    let train = |out: &Path| {
        ["train", "--config", config, "--cache", cache.to_str().unwrap(), "--out", out.to_str().unwrap()]
            .map(String::from)
            .to_vec()
    };
    let out = gidseg(
        &[train(&one), vec!["--threads".into(), "1".into()]].concat().iter().map(String::as_str).collect::<Vec<_>>(),
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = Command::new("mpirun")
        .args(["-n", "2", "--oversubscribe", env!("CARGO_BIN_EXE_gidseg")])
        .args(train(&two))
        // CI runs as root, which Open MPI refuses without these.
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .output()
        .expect("mpirun (Debian: apt install openmpi-bin)");
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "mpirun: {stdout}\n{stderr}");
    assert!(stderr.contains("2 ranks, 1 thread(s) each"), "{stderr}");
    // Rank 0 alone reports.
    assert_eq!(stdout.matches("trained 4 epochs").count(), 1, "{stdout}");

    let (a, a_val) = steps_and_val(&one.join("log.jsonl"));
    let (b, b_val) = steps_and_val(&two.join("log.jsonl"));
    assert_eq!((a.len(), a_val.len()), (b.len(), b_val.len()));
    assert!(a.len() >= 4 && a_val.len() == 4, "{a:?} {a_val:?}");
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() <= 1e-4 * (1.0 + x.abs()), "losses {a:?} vs {b:?}");
    }
    for (x, y) in a_val.iter().zip(&b_val) {
        assert!((x - y).abs() <= 1e-3, "validation {a_val:?} vs {b_val:?}");
    }
}

#[cfg(not(feature = "mpi"))]
#[test]
fn a_rank_of_a_build_without_mpi_refuses_to_train_alone() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_gidseg"))
        .args(["train", "--cache", dir.path().to_str().unwrap(), "--out", dir.path().join("run").to_str().unwrap()])
        .env("OMPI_COMM_WORLD_SIZE", "2")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && !stderr.contains("panicked"), "{stderr}");
    assert!(stderr.contains("one of 2 MPI ranks") && stderr.contains("--features mpi"), "{stderr}");
    assert!(!dir.path().join("run").exists(), "nothing written");
}

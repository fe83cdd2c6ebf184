//! `gidseg preprocess --shard I/N` on the real fixtures: the shards together write the cache of one
//! unsharded run byte for byte, the last to finish merges the manifest, a rerun of one shard redoes
//! only its own stale units, and `--merge` says which shard it waits for.

mod common;
use common::*;
use std::collections::BTreeMap;
use std::path::Path;

/// Every file under `dir` (relative path -> bytes), manifest parts left out.
fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(base: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap().map(|e| e.unwrap()) {
            let p = e.path();
            if p.is_dir() {
                walk(base, &p, out);
            } else {
                let rel = p.strip_prefix(base).unwrap().to_string_lossy().into_owned();
                if !rel.starts_with("manifest.part-") {
                    out.insert(rel, std::fs::read(&p).unwrap());
                }
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

fn run_ok(args: &[&str]) -> String {
    let out = gidseg(args);
    assert!(out.status.success(), "gidseg {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Preprocesses `root` unsharded into `dir/whole` and in `n` shards into `dir/sharded`; checks the
/// two caches are the same files, byte for byte, and returns the shards' cache folder.
fn shards_equal_one_run(dir: &Path, dataset: &str, root: &Path, config: &str, n: usize) -> std::path::PathBuf {
    let (whole, sharded) = (dir.join("whole"), dir.join("sharded"));
    let base = ["preprocess", "--dataset", dataset, "--root", root.to_str().unwrap(), "--config", config, "--out"];
    run_ok(&[&base[..], &[whole.to_str().unwrap()]].concat());
    for i in 1..=n {
        let shard = format!("{i}/{n}");
        let stdout = run_ok(&[&base[..], &[sharded.to_str().unwrap(), "--shard", &shard]].concat());
        let manifest = sharded.join("manifest.json");
        if i < n {
            assert!(stdout.contains("the last shard to finish merges"), "{stdout}");
            assert!(!manifest.exists(), "shard {shard} of {n} wrote the manifest before the others finished");
        } else {
            assert!(stdout.contains(&format!("{n} shards' parts merged")), "{stdout}");
        }
        assert!(sharded.join(format!("manifest.part-{i}-of-{n}.json")).is_file());
    }
    let (a, b) = (files(&whole), files(&sharded));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>(), "the same files");
    for (name, bytes) in &a {
        assert!(bytes == &b[name], "{name} differs between the sharded and the unsharded cache");
    }
    sharded
}

#[test]
fn scan_shards_write_the_unsharded_cache_and_a_rerun_redoes_only_its_own_stale_scans() {
    let Some(data) = fixtures() else { return };
    let dir = tempfile::tempdir().unwrap();
    // The 21 range-view scans of sequence 00, accumulated over a window of five with the poses.
    let tmp_root = dir.path().join("data");
    let seq = tmp_root.join("sequences/00");
    std::fs::create_dir_all(seq.join("velodyne")).unwrap();
    let src = data.join("semantickitti-rangeview/sequences/00");
    for f in ["calib.txt", "poses.txt"] {
        std::fs::copy(src.join(f), seq.join(f)).unwrap();
    }
    std::os::unix::fs::symlink(src.join("labels"), seq.join("labels")).unwrap();
    for e in std::fs::read_dir(src.join("velodyne")).unwrap().map(|e| e.unwrap()) {
        // Copies, so that one scan's modification time can change below.
        std::fs::copy(e.path(), seq.join("velodyne").join(e.file_name())).unwrap();
    }
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/semantickitti-fixture.toml");
    let sharded = shards_equal_one_run(dir.path(), "semantic-kitti", &tmp_root, config, 3);
    let entries = std::fs::read_dir(sharded.join("00")).unwrap().count();
    assert_eq!(entries, 21);

    // `--merge` by hand writes the same manifest again.
    let manifest = std::fs::read(sharded.join("manifest.json")).unwrap();
    let stdout = run_ok(&["preprocess", "--merge", "--out", sharded.to_str().unwrap()]);
    assert!(stdout.contains("merged 3 shards") && stdout.contains("21 units"), "{stdout}");
    assert_eq!(std::fs::read(sharded.join("manifest.json")).unwrap(), manifest);

    // Scan 000004 lies in the windows of scans 000002-000006: shard 1/3 holds 000003 and 000006
    // (positions 0, 3, 6, ...), shard 2/3 000004, shard 3/3 000002 and 000005. Changing it makes
    // each shard redo those alone.
    let scan = seq.join("velodyne/000004.bin");
    let bytes = std::fs::read(&scan).unwrap();
    std::fs::write(&scan, &bytes).unwrap();
    let base = ["preprocess", "--dataset", "semantic-kitti", "--root", tmp_root.to_str().unwrap(), "--config", config];
    let out = ["--out", sharded.to_str().unwrap()];
    for (shard, done) in [("1/3", 2), ("2/3", 1), ("3/3", 2)] {
        let stdout = run_ok(&[&base[..], &out, &["--shard", shard]].concat());
        let want = format!("shard {shard}: 7 scans: {done} done, {} skipped", 7 - done);
        assert!(stdout.contains(&want), "{want}: {stdout}");
        assert!(stdout.contains("3 shards' parts merged"), "{stdout}");
    }
    let merged: serde_json::Value =
        serde_json::from_slice(&std::fs::read(sharded.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(merged["entries"].as_object().unwrap().len(), 21);
    let stamps = merged["entries"]["00/000004"]["sources"].as_array().unwrap();
    let stamp = stamps.iter().find(|s| s["path"].as_str().unwrap().ends_with("000004.bin")).unwrap();
    let mtime = std::fs::metadata(&scan).unwrap().modified().unwrap().duration_since(std::time::UNIX_EPOCH).unwrap();
    assert_eq!(stamp["mtime_ns"].as_u64().map(u128::from), Some(mtime.as_nanos()));

    // A part that is not complete (a shard still running, or killed) holds the merge back, naming it.
    let part = sharded.join("manifest.part-3-of-3.json");
    let mut p: serde_json::Value = serde_json::from_slice(&std::fs::read(&part).unwrap()).unwrap();
    p["complete"] = false.into();
    std::fs::write(&part, serde_json::to_vec(&p).unwrap()).unwrap();
    expect_clean_error(&["preprocess", "--merge", "--out", sharded.to_str().unwrap()], "shard 3/3 has not finished");
    std::fs::remove_file(&part).unwrap();
    expect_clean_error(
        &["preprocess", "--merge", "--out", sharded.to_str().unwrap()],
        "shard 3/3 has not written its part yet",
    );

    // An unsharded run's manifest covers everything: it removes the parts.
    let stdout = run_ok(&[&base[..], &out].concat());
    assert!(stdout.contains("21 scans: 0 done, 21 skipped"), "{stdout}");
    assert!(!sharded.join("manifest.part-1-of-3.json").exists());
    expect_clean_error(&["preprocess", "--merge", "--out", sharded.to_str().unwrap()], "no manifest parts");

    // Bad shards are refused by name.
    for bad in ["0/3", "4/3", "3", "x/y"] {
        let stderr = gidseg(&[&base[..], &out, &["--shard", bad]].concat()).stderr;
        let stderr = String::from_utf8_lossy(&stderr);
        assert!(stderr.contains(&format!("`{bad}` is no shard")) && !stderr.contains("panicked"), "{stderr}");
    }
}

#[test]
fn tile_shards_of_airborne_las_write_the_unsharded_cache() {
    let Some(data) = fixtures() else { return };
    let dir = tempfile::tempdir().unwrap();
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/ign-lidarhd.toml");
    let sharded = shards_equal_one_run(dir.path(), "las", &data.join("las/ign"), config, 2);
    // Four files, each a folder of sub-map tiles.
    let stems = std::fs::read_dir(&sharded).unwrap().filter(|e| e.as_ref().unwrap().path().is_dir()).count();
    assert_eq!(stems, 4);
}

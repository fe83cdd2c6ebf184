//! `gidseg preprocess` from the command line: what `--root` accepts and how its errors read.

mod common;
use common::{expect_clean_error, fixtures, gidseg};

/// No cause of an error line is said twice (a file error's message and its OS source).
fn said_once(stderr: &str, phrase: &str) {
    assert_eq!(stderr.matches(phrase).count(), 1, "`{phrase}` should appear once in: {stderr}");
}

#[test]
fn a_single_las_file_is_a_root_of_its_own() {
    let Some(data) = fixtures() else { return };
    let dir = tempfile::tempdir().unwrap();
    let las = data.join("las/sample_c.las");
    let out = dir.path().join("cache");
    let run =
        gidseg(&["preprocess", "--dataset", "las", "--root", las.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.starts_with("1 files: 1 done, 0 skipped (already current), 0 failed; 14408 points"), "{stdout}");
    assert!(out.join("manifest.json").is_file());
}

#[test]
fn a_root_that_cannot_be_read_says_so_once_with_a_hint() {
    let Some(data) = fixtures() else { return };
    let out = tempfile::tempdir().unwrap();
    let out = out.path().to_str().unwrap();
    let las_dir = data.join("las");
    let las_dir = las_dir.to_str().unwrap();
    // A folder of LAS files read as SemanticKITTI, or as PLY: the layout expected, and the right --dataset.
    let e = expect_clean_error(
        &["preprocess", "--dataset", "semantic-kitti", "--root", las_dir, "--out", out],
        "not a SemanticKITTI root (expected ROOT/sequences/NN/velodyne/*.bin",
    );
    assert!(e.contains("it holds las files: --dataset las"), "{e}");
    let e =
        expect_clean_error(&["preprocess", "--dataset", "ply", "--root", las_dir, "--out", out], "no ply files here");
    assert!(e.contains("--dataset las"), "{e}");
    // A missing root: one message, no OS error repeated.
    let e = expect_clean_error(
        &["preprocess", "--dataset", "semantic-kitti", "--root", "/nonexistent/kitti", "--out", out],
        "/nonexistent/kitti: no such file or folder",
    );
    said_once(&e, "no such file");
    // A file of another kind.
    let scan = data.join("semantickitti/sequences/00/velodyne/000000.bin");
    expect_clean_error(
        &["preprocess", "--dataset", "las", "--root", scan.to_str().unwrap(), "--out", out],
        "not a las file",
    );
    // A file no reader reads is skipped and reported with the reader tried.
    let notes = tempfile::tempdir().unwrap();
    std::fs::write(notes.path().join("notes.txt"), "some notes here\n").unwrap();
    let run =
        gidseg(&["preprocess", "--dataset", "semantic3d", "--root", notes.path().to_str().unwrap(), "--out", out]);
    let text = String::from_utf8_lossy(&run.stdout);
    assert!(!run.status.success());
    assert!(text.contains("notes.txt: read as Semantic3D .txt (x y z intensity r g b): line 1"), "{text}");
    // A missing config: the OS error once.
    let e = expect_clean_error(
        &["preprocess", "--dataset", "las", "--root", las_dir, "--config", "/nonexistent/run.toml", "--out", out],
        "/nonexistent/run.toml",
    );
    said_once(&e, "No such file or directory");
}

#[test]
fn a_bad_value_in_a_run_config_names_its_key_once() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "[preprocess.sparse]\nratio = 2.0\n").unwrap();
    let e = expect_clean_error(
        &["train", "--config", cfg.to_str().unwrap(), "--cache", "/nonexistent", "--out", "/nonexistent"],
        "bad.toml: preprocess.sparse.ratio must lie in (0, 1], got 2",
    );
    assert!(!e.contains("config config"), "{e}");
}

//! `gidseg simulate` from the command line: the files it writes read back; bad arguments fail cleanly.

mod common;
use common::*;

#[test]
fn simulated_scans_read_back_through_info() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let run = gidseg(&["simulate", "--out", out, "--scans", "2", "--seed", "3"]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let seq = dir.path().join("sequences/00");
    for f in ["poses.txt", "calib.txt", "times.txt", "velodyne/000001.bin", "labels/000001.label"] {
        assert!(seq.join(f).is_file(), "missing {f}");
    }
    let poses = std::fs::read_to_string(seq.join("poses.txt")).unwrap();
    assert!(poses.starts_with("1.000000e+00 "), "KITTI number format: {poses}");
    let v = gidseg_json(&[
        "info",
        seq.join("velodyne/000000.bin").to_str().unwrap(),
        "--labels",
        seq.join("labels/000000.label").to_str().unwrap(),
        "--json",
    ]);
    assert!(v["points"].as_u64().unwrap() >= 100_000);
    assert!(v["raw_labels"].as_object().unwrap().len() >= 12);
}

#[test]
fn bad_simulate_arguments_are_clean_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    expect_clean_error(&["simulate", "--out", out, "--scans", "0"], "scan");
    expect_clean_error(&["simulate", "--out", out, "--sequence", "x1"], "sequence");
}

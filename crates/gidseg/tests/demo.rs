//! `gidseg demo --quick`: the whole pipeline on simulated data, as a new user's first command runs it.

mod common;
use common::*;

#[test]
fn quick_demo_runs_end_to_end_and_reaches_its_floor() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = gidseg(&["demo", "--quick", "--out", out.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    // The command itself fails below its mIoU floor (50 % for --quick).
    assert!(o.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        stdout.contains("| OA | mAcc | mIoU | ground | structure | vehicle | nature | human | object |"),
        "{stdout}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let miou = report["miou"].as_f64().unwrap();
    assert!((0.50..=1.0).contains(&miou), "mIoU {miou}");
    for key in ["oa", "macc", "per_class"] {
        assert!(!report[key].is_null(), "report.json lacks {key}");
    }
    assert_eq!(report["per_class"].as_array().unwrap().len(), 6);
    assert_eq!(report["scans"].as_u64(), Some(2));
    for f in ["demo.toml", "run/best.safetensors", "run/log.jsonl", "report.md", "predictions/predict_report.json"] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    // Every point of a test scan is labelled: one raw id a point, none of them 0 (unlabelled).
    let pred =
        gidseg_io::kitti::read_label_file(&out.join("predictions/sequences/20/predictions/000000.label")).unwrap();
    let scan = gidseg_io::read_cloud(&out.join("data/sequences/20/velodyne/000000.bin")).unwrap();
    assert_eq!(pred.len(), scan.len());
    assert!(pred.iter().all(|&l| l != 0));

    // A rerun skips the simulation, the cache, the finished training and the current predictions.
    let again = gidseg(&["demo", "--quick", "--out", out.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&again.stdout);
    assert!(again.status.success(), "{stdout}");
    assert!(stdout.contains("already simulated") && stdout.contains("nothing to do"), "{stdout}");
    let report2: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report2["miou"], report["miou"]);
}

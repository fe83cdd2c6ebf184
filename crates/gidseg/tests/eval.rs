//! `gidseg eval` through the binary: real SemanticKITTI labels and LAS classifications scored against
//! themselves and against hand-altered copies, folder and dataset-root matching, and clean errors.

mod common;
use common::*;
use std::path::{Path, PathBuf};

const CAR: u32 = 10;
const MOVING_CAR: u32 = 252;
const ROAD: u32 = 40;
const LANE_MARKING: u32 = 60;

fn labels_dir(data: &Path) -> PathBuf {
    data.join("semantickitti/sequences/00/labels")
}

fn read_labels(path: &Path) -> Vec<u32> {
    gidseg_io::kitti::read_label_file(path).unwrap()
}

fn write_labels(path: &Path, labels: &[u32]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    gidseg_io::kitti::write_label_file(path, labels).unwrap();
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn class<'a>(report: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    report["per_class"].as_array().unwrap().iter().find(|c| c["name"] == name).unwrap()
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap()
}

#[test]
fn ground_truth_against_itself_scores_100_percent() {
    let Some(data) = fixtures() else { return };
    let gt = labels_dir(&data).join("000000.label");
    let scan = data.join("semantickitti/sequences/00/velodyne/000000.bin");
    // Ignored in the 19-class schema: unlabeled 2184, outlier 4, other-structure 1471, other-object 1227.
    // In the six-class one only unlabeled and outlier.
    for (schema, ignored) in [("semantic-kitti", 2184 + 4 + 1471 + 1227), ("semantic-kitti-6", 2184 + 4)] {
        // The scan .bin stands for its ../labels/000000.label.
        for truth in [&gt, &scan] {
            let v = gidseg_json(&["eval", "--pred", s(&gt), "--gt", s(truth), "--schema", schema, "--json"]);
            assert_eq!((f(&v["oa"]), f(&v["macc"]), f(&v["miou"])), (1.0, 1.0, 1.0), "{schema}: {v}");
            assert_eq!(v["points"], 124668);
            assert_eq!(v["ignored_truth"], ignored, "{schema}");
            assert_eq!(v["scored"], 124668 - ignored);
            assert_eq!(v["predicted_ignored"], 0);
            assert_eq!(v["scans"], 1);
            assert_eq!(v["schema"], schema);
        }
    }
    // Without --schema, a .label is read with semantic-kitti.
    let v = gidseg_json(&["eval", "--pred", s(&gt), "--gt", s(&gt), "--json"]);
    assert_eq!(v["classes"].as_array().unwrap().len(), 19);
    assert_eq!(class(&v, "bicycle")["iou"], serde_json::Value::Null, "absent from truth and prediction");
}

#[test]
fn cars_turned_into_road_give_the_counted_ious() {
    let Some(data) = fixtures() else { return };
    let gt = labels_dir(&data).join("000000.label");
    let truth = read_labels(&gt);
    let is_car = |l: u32| matches!(gidseg_io::semantic_id(l), CAR | MOVING_CAR);
    let pred: Vec<u32> = truth.iter().map(|&l| if is_car(l) { ROAD } else { l }).collect();
    let dir = tempfile::tempdir().unwrap();
    let pred_path = dir.path().join("000000.label");
    write_labels(&pred_path, &pred);

    let cars = truth.iter().filter(|&&l| is_car(l)).count() as f64;
    // Road in the 19 classes is road and lane-marking.
    let road = truth.iter().filter(|&&l| matches!(gidseg_io::semantic_id(l), ROAD | LANE_MARKING)).count() as f64;
    assert!(cars > 1000.0 && road > 10000.0);
    let v = gidseg_json(&["eval", "--pred", s(&pred_path), "--gt", s(&gt), "--json"]);
    assert_eq!(f(&class(&v, "car")["iou"]), 0.0);
    assert_eq!(f(&class(&v, "car")["acc"]), 0.0);
    let road_iou = road / (road + cars);
    assert!((f(&class(&v, "road")["iou"]) - road_iou).abs() < 1e-12);
    let present: Vec<&serde_json::Value> =
        v["per_class"].as_array().unwrap().iter().filter(|c| !c["iou"].is_null()).collect();
    for c in &present {
        if c["name"] != "car" && c["name"] != "road" {
            assert_eq!(f(&c["iou"]), 1.0, "{c}");
        }
    }
    let k = present.len() as f64;
    assert!((f(&v["miou"]) - (k - 2.0 + road_iou) / k).abs() < 1e-12);
    assert!((f(&v["macc"]) - (k - 1.0) / k).abs() < 1e-12);
    let scored = f(&v["scored"]);
    assert!((f(&v["oa"]) - (scored - cars) / scored).abs() < 1e-12);
    let (car_i, road_i) = (0, 8);
    assert_eq!(f(&v["confusion"][car_i][road_i]), cars);
    assert_eq!(f(&v["confusion"][car_i][car_i]), 0.0);

    // The markdown's Table II row: OA, mAcc, mIoU, then car (0.0) and the other classes.
    let out = gidseg(&["eval", "--pred", s(&pred_path), "--gt", s(&gt)]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    let row = text.lines().nth(2).unwrap();
    let pct = |x: f64| format!("{:.1}", 100.0 * x);
    let want = format!("| {} | {} | {} | 0.0 | - |", pct(f(&v["oa"])), pct(f(&v["macc"])), pct(f(&v["miou"])));
    assert!(row.starts_with(&want), "{row}\nwanted it to start with {want}");
    assert!(text.lines().next().unwrap().starts_with("| OA | mAcc | mIoU | car | bicycle |"), "{text}");
    assert!(text.contains(&format!("| road | {} | 100.0 |", pct(road_iou))), "{text}");
    assert!(text.contains("left out of the means"), "{text}");

    // In the paper's six classes the cars (the scan's only vehicles) become ground.
    let v = gidseg_json(&["eval", "--pred", s(&pred_path), "--gt", s(&gt), "--schema", "semantic-kitti-6", "--json"]);
    let ground = f(&class(&v, "ground")["support"]);
    assert_eq!(f(&class(&v, "vehicle")["iou"]), 0.0);
    assert!((f(&class(&v, "ground")["iou"]) - ground / (ground + cars)).abs() < 1e-12);
    assert!((f(&v["miou"]) - (4.0 + ground / (ground + cars)) / 6.0).abs() < 1e-12);
}

#[test]
fn a_prediction_of_an_ignored_class_counts_nowhere() {
    let Some(data) = fixtures() else { return };
    let gt = labels_dir(&data).join("000000.label");
    let truth = read_labels(&gt);
    // Every car predicted as unlabeled (0): dropped as the official evaluator does, not a miss.
    let pred: Vec<u32> = truth.iter().map(|&l| if gidseg_io::semantic_id(l) == CAR { 0 } else { l }).collect();
    let dir = tempfile::tempdir().unwrap();
    let pred_path = dir.path().join("p.label");
    write_labels(&pred_path, &pred);
    let cars = truth.iter().filter(|&&l| gidseg_io::semantic_id(l) == CAR).count() as u64;
    let v = gidseg_json(&["eval", "--pred", s(&pred_path), "--gt", s(&gt), "--json"]);
    assert_eq!(v["predicted_ignored"], cars);
    assert_eq!(v["predicted_ignored_by_class"][0], cars);
    // Every other point is right, so OA is 1; car, whose every point went, scores 0 and pulls the means down.
    assert_eq!(f(&v["oa"]), 1.0);
    assert_eq!((f(&class(&v, "car")["iou"]), class(&v, "car")["support"].as_u64()), (0.0, Some(0)));
    let k = v["per_class"].as_array().unwrap().iter().filter(|c| !c["iou"].is_null()).count() as f64;
    assert!((f(&v["miou"]) - (k - 1.0) / k).abs() < 1e-12 && (f(&v["macc"]) - (k - 1.0) / k).abs() < 1e-12);
    assert_eq!(v["scored"].as_u64().unwrap() + cars + v["ignored_truth"].as_u64().unwrap(), 124668);
}

#[test]
fn folders_are_matched_by_file_stem() {
    let Some(data) = fixtures() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (pred, gt) = (dir.path().join("pred"), dir.path().join("gt"));
    for name in ["000000", "000001"] {
        let labels = read_labels(&labels_dir(&data).join(format!("{name}.label")));
        write_labels(&gt.join(format!("{name}.label")), &labels);
        write_labels(&pred.join(format!("{name}.label")), &labels);
    }
    let v = gidseg_json(&["eval", "--pred", s(&pred), "--gt", s(&gt), "--json"]);
    assert_eq!(v["scans"], 2);
    assert_eq!(v["points"], 124668 + 124605);
    assert_eq!(f(&v["miou"]), 1.0);

    std::fs::remove_file(pred.join("000001.label")).unwrap();
    let err = expect_clean_error(&["eval", "--pred", s(&pred), "--gt", s(&gt)], "000001.label");
    assert!(err.contains("no prediction") && err.contains("1 of 2"), "{err}");
}

#[test]
fn dataset_roots_are_matched_sequence_by_sequence() {
    let Some(data) = fixtures() else { return };
    let real_root = data.join("semantickitti");
    let dir = tempfile::tempdir().unwrap();
    // Predictions in a root of their own, as semantic-kitti-api's --predictions.
    let preds = dir.path().join("preds");
    for name in ["000000", "000001", "000002"] {
        let labels = read_labels(&labels_dir(&data).join(format!("{name}.label")));
        write_labels(&preds.join(format!("sequences/00/predictions/{name}.label")), &labels);
    }
    let v = gidseg_json(&["eval", "--pred", s(&preds), "--gt", s(&real_root), "--json"]);
    assert_eq!(v["scans"], 3);
    assert_eq!(v["points"], 124668 + 124605 + 124478);
    assert_eq!(f(&v["miou"]), 1.0);
    let v = gidseg_json(&["eval", "--pred", s(&preds), "--gt", s(&real_root), "--sequences", "0", "--json"]);
    assert_eq!(v["scans"], 3);
    expect_clean_error(
        &["eval", "--pred", s(&preds), "--gt", s(&real_root), "--sequences", "00,05"],
        "no such sequence",
    );

    // One root holding both labels and predictions, two sequences; scan 1 of sequence 01 is all road.
    let root = dir.path().join("kitti");
    write_labels(&root.join("sequences/00/labels/000000.label"), &[CAR, ROAD, ROAD]);
    write_labels(&root.join("sequences/00/predictions/000000.label"), &[CAR, ROAD, ROAD]);
    write_labels(&root.join("sequences/01/labels/000001.label"), &[CAR, CAR, ROAD, 0]);
    write_labels(&root.join("sequences/01/predictions/000001.label"), &[ROAD, CAR, ROAD, ROAD]);
    let v = gidseg_json(&["eval", "--pred", s(&root), "--gt", s(&root), "--json"]);
    // car: tp 2, fn 1; road: tp 3, fp 1: IoU 2/3 and 3/4; OA 5/6; unlabeled truth not scored.
    assert_eq!((v["scans"].as_u64(), v["scored"].as_u64(), v["ignored_truth"].as_u64()), (Some(2), Some(6), Some(1)));
    assert!((f(&class(&v, "car")["iou"]) - 2.0 / 3.0).abs() < 1e-12);
    assert!((f(&class(&v, "road")["iou"]) - 0.75).abs() < 1e-12);
    assert!((f(&v["oa"]) - 5.0 / 6.0).abs() < 1e-12);
    let v = gidseg_json(&["eval", "--pred", s(&root), "--gt", s(&root), "--sequences", "00", "--json"]);
    assert_eq!((v["scans"].as_u64(), f(&v["miou"])), (Some(1), 1.0));

    std::fs::remove_file(root.join("sequences/01/predictions/000001.label")).unwrap();
    expect_clean_error(&["eval", "--pred", s(&root), "--gt", s(&root)], "sequences/01/predictions/000001.label");
}

#[test]
fn a_point_count_mismatch_is_a_clean_error_naming_the_files() {
    let Some(data) = fixtures() else { return };
    let (pred, gt) = (labels_dir(&data).join("000001.label"), labels_dir(&data).join("000000.label"));
    let err = expect_clean_error(&["eval", "--pred", s(&pred), "--gt", s(&gt)], "000001.label");
    assert!(
        err.contains("124605 predicted labels for the 124668 ground-truth points") && err.contains("000000.label"),
        "{err}"
    );
}

#[test]
fn missing_or_unlabelled_inputs_are_clean_errors() {
    let Some(data) = fixtures() else { return };
    let gt = labels_dir(&data).join("000000.label");
    let dir = tempfile::tempdir().unwrap();
    let nope = dir.path().join("nope.label");
    expect_clean_error(&["eval", "--pred", s(&nope), "--gt", s(&gt)], "nope.label");
    expect_clean_error(&["eval", "--pred", s(&gt), "--gt", s(&nope)], "nope.label");
    let scan = data.join("semantickitti/sequences/00/velodyne/000000.bin");
    expect_clean_error(&["eval", "--pred", s(&scan), "--gt", s(&gt)], "a scan without labels");
    // A .bin outside the SemanticKITTI layout has no labels to score against.
    let lone = dir.path().join("scan.bin");
    std::fs::copy(&scan, &lone).unwrap();
    expect_clean_error(&["eval", "--pred", s(&gt), "--gt", s(&lone)], "labels/scan.label");
    // A raw id the schema does not know, with its point index.
    let mut bad = read_labels(&gt);
    bad[7] = 7;
    let bad_path = dir.path().join("bad.label");
    write_labels(&bad_path, &bad);
    let err = expect_clean_error(&["eval", "--pred", s(&bad_path), "--gt", s(&gt)], "bad.label");
    assert!(err.contains("point 7") && err.contains("label id 7"), "{err}");
    expect_clean_error(&["eval", "--pred", s(&gt), "--gt", s(&gt), "--schema", "no-such-schema"], "no-such-schema");
}

#[test]
fn a_las_prediction_scores_against_its_source() {
    let Some(data) = fixtures() else { return };
    let source = data.join("las/sample_c.las");
    let mut cloud = gidseg_io::read_cloud(&source).unwrap();
    // The first 100 building points (class 6) predicted as ground (2).
    let labels = cloud.labels.as_mut().unwrap();
    let (mut moved, mut i) = (0, 0);
    while moved < 100 {
        if labels[i] == 6 {
            labels[i] = 2;
            moved += 1;
        }
        i += 1;
    }
    let dir = tempfile::tempdir().unwrap();
    let pred = dir.path().join("sample_c_pred.las");
    gidseg_io::write_cloud(&pred, &cloud).unwrap();

    let v = gidseg_json(&["eval", "--pred", s(&pred), "--gt", s(&source), "--json"]);
    assert_eq!(v["schema"], "asprs", "the default schema of a LAS ground truth");
    assert_eq!(v["points"], 14408);
    // Ignored in asprs: 2 points of class 11, 45 of 14, 339 of 31.
    assert_eq!(v["ignored_truth"], 2 + 45 + 339);
    assert!((f(&class(&v, "ground")["iou"]) - 1368.0 / 1468.0).abs() < 1e-12);
    assert!((f(&class(&v, "building")["iou"]) - 12425.0 / 12525.0).abs() < 1e-12);
    assert!((f(&v["oa"]) - (14022.0 - 100.0) / 14022.0).abs() < 1e-12);
    // Five classes occur: ground, low/medium/high vegetation, building; water and bridge deck do not.
    let want = (3.0 + 1368.0 / 1468.0 + 12425.0 / 12525.0) / 5.0;
    assert!((f(&v["miou"]) - want).abs() < 1e-12);
}

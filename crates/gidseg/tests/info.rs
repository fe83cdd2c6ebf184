//! `gidseg info` on the real fixtures and on broken files.

mod common;
use common::*;

#[test]
fn kitti_scan_with_labels_reports_known_counts() {
    let Some(data) = fixtures() else { return };
    let seq = data.join("semantickitti/sequences/00");
    let scan = seq.join("velodyne/000000.bin");
    let labels = seq.join("labels/000000.label");
    let (scan, labels) = (scan.to_str().unwrap(), labels.to_str().unwrap());

    let v = gidseg_json(&["info", scan, "--labels", labels, "--json"]);
    assert_eq!(v["points"], 124668);
    assert_eq!(v["non_finite"], 0);
    assert_eq!(v["labels"]["road"], 34228);
    assert_eq!(v["labels"]["moving-motorcyclist"], 88);
    // Through the official 19-class learning map, lane-marking joins road.
    assert_eq!(v["classes"]["road"], 34228 + 1053);
    assert_eq!(v["bbox_min"].as_array().unwrap().len(), 3);

    let v = gidseg_json(&["info", scan, "--labels", labels, "--json", "--schema", "semantic-kitti-6"]);
    assert_eq!(v["labels"]["ground"], 34228 + 3268 + 26360 + 1053);
    assert_eq!(v["labels"]["human"], 88);
    assert_eq!(v["ignored"], 2184 + 4);
}

#[test]
fn text_output_names_the_classes() {
    let Some(data) = fixtures() else { return };
    let seq = data.join("semantickitti/sequences/00");
    let out = gidseg(&[
        "info",
        seq.join("velodyne/000001.bin").to_str().unwrap(),
        "--labels",
        seq.join("labels/000001.label").to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("124605") && text.contains("sidewalk"), "{text}");
}

#[test]
fn truncated_scan_is_a_clean_error() {
    let Some(data) = fixtures() else { return };
    let bytes = std::fs::read(data.join("semantickitti/sequences/00/velodyne/000000.bin")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cut = dir.path().join("cut_000000.bin");
    std::fs::write(&cut, &bytes[..1_000_001]).unwrap();
    let err = expect_clean_error(&["info", cut.to_str().unwrap()], "cut_000000.bin");
    assert!(err.contains("byte offset 1000000"), "{err}");
}

#[test]
fn mismatched_label_count_is_a_clean_error() {
    let Some(data) = fixtures() else { return };
    let seq = data.join("semantickitti/sequences/00");
    // Scan 1's labels (124605) against scan 0 (124668 points).
    expect_clean_error(
        &[
            "info",
            seq.join("velodyne/000000.bin").to_str().unwrap(),
            "--labels",
            seq.join("labels/000001.label").to_str().unwrap(),
        ],
        "124605 labels for a scan of 124668 points",
    );
}

#[test]
fn empty_unknown_and_missing_files_are_clean_errors() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.bin");
    std::fs::write(&empty, b"").unwrap();
    expect_clean_error(&["info", empty.to_str().unwrap()], "empty.bin");
    let odd = dir.path().join("scan.xyz");
    std::fs::write(&odd, b"1 2 3\n").unwrap();
    expect_clean_error(&["info", odd.to_str().unwrap()], "unknown point-cloud format");
    expect_clean_error(&["info", dir.path().join("absent.bin").to_str().unwrap()], "absent.bin");
}

#[test]
fn unknown_label_id_is_a_clean_error() {
    let dir = tempfile::tempdir().unwrap();
    let scan = dir.path().join("s.bin");
    let labels = dir.path().join("s.label");
    let mut b = Vec::new();
    for v in [1.0f32, 2.0, 3.0, 0.5, 4.0, 5.0, 6.0, 0.5] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(&scan, &b).unwrap();
    let mut l = Vec::new();
    for v in [40u32, 7] {
        l.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(&labels, &l).unwrap();
    expect_clean_error(&["info", scan.to_str().unwrap(), "--labels", labels.to_str().unwrap()], "point 1: label id 7");
}

#[test]
fn non_finite_points_are_counted() {
    let dir = tempfile::tempdir().unwrap();
    let scan = dir.path().join("nan.bin");
    let mut b = Vec::new();
    for v in [1.0f32, 2.0, 3.0, 0.5, f32::NAN, 5.0, 6.0, 0.5, 7.0, f32::INFINITY, 1.0, 0.1] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(&scan, &b).unwrap();
    let out = gidseg(&["info", scan.to_str().unwrap(), "--json"]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["points"], 3);
    assert_eq!(v["non_finite"], 2);
    assert_eq!(v["bbox_max"][0], 1.0);
    assert!(String::from_utf8_lossy(&out.stderr).contains("2 points with non-finite coordinates"));
}

#[test]
fn version_and_help_work() {
    assert!(gidseg(&["--version"]).status.success());
    let help = gidseg(&["info", "--help"]);
    assert!(help.status.success() && String::from_utf8_lossy(&help.stdout).contains("--schema"));
}

#[test]
fn las_tile_is_shown_with_asprs_names() {
    let Some(data) = fixtures() else { return };
    let las = data.join("las/sample_c.las");
    let v = gidseg_json(&["info", las.to_str().unwrap(), "--json"]);
    assert_eq!(v["points"], 14408);
    assert_eq!(v["schema"], "asprs");
    assert_eq!(v["labels"]["building"], 12525);
    assert_eq!(v["labels"]["ground"], 1368);
    // User-defined code 31 is named by number and ignored for training.
    assert_eq!(v["labels"]["class 31"], 339);
}

#[test]
fn nuscenes_five_column_scan_is_detected() {
    let Some(data) = fixtures() else { return };
    let dir = data.join("unlabelled");
    let scan = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .find(|p| p.to_string_lossy().ends_with(".pcd.bin"))
        .expect("the nuScenes fixture");
    let v = gidseg_json(&["info", scan.to_str().unwrap(), "--json"]);
    assert_eq!(v["points"], 34688);
}

#[test]
fn truncated_las_is_a_clean_error() {
    let Some(data) = fixtures() else { return };
    let bytes = std::fs::read(data.join("las/sample_c.las")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cut = dir.path().join("cut.las");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    expect_clean_error(&["info", cut.to_str().unwrap()], "cut.las");
}

#[test]
fn a_las_tile_shows_its_header_crs_extra_dimensions_and_stored_intensity() {
    let Some(data) = fixtures() else { return };
    let tile = data.join("las/ign/test_data_77055_627760_LA93_IGN69.laz");
    let info = gidseg_json(&["info", tile.to_str().unwrap(), "--json"]);
    let las = &info["las"];
    assert_eq!((las["version"].as_str(), las["point_format"].as_u64()), (Some("1.4"), Some(8)));
    assert_eq!(las["compressed"], true);
    assert_eq!(las["scale"], serde_json::json!([0.01, 0.01, 0.01]));
    assert_eq!(las["crs"], "RGF93 v1 / Lambert-93");
    assert_eq!((las["intensity_raw_min"].as_u64(), las["intensity_raw_max"].as_u64()), (Some(64), Some(2562)));
    let extra =
        gidseg_json(&["info", data.join("las/las_with_several_extra_byte_bloc.laz").to_str().unwrap(), "--json"]);
    assert_eq!(extra["las"]["extra_dimensions"], serde_json::json!(["Deviation", "confidence"]));
    // The text form says the same; a scan that is no LAS file has no such lines.
    let text = gidseg(&["info", tile.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(text.contains("las         version 1.4, point format 8, LAZ"), "{text}");
    assert!(text.contains("crs         RGF93 v1 / Lambert-93"), "{text}");
    let scan =
        gidseg_json(&["info", data.join("semantickitti/sequences/00/velodyne/000000.bin").to_str().unwrap(), "--json"]);
    assert!(scan.get("las").is_none());
}

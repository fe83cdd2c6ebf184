//! Reads the real fixtures in `shared/data` (beside the workspace) and checks their known counts.
//!
//! Skipped, with a printed reason, only where that folder is missing.

mod common;
use common::data_dir;
use gidseg_io::{Format, PointCloud, read_cloud, read_labels};
use std::collections::BTreeMap;

fn histogram(cloud: &PointCloud) -> BTreeMap<u32, usize> {
    let mut h = BTreeMap::new();
    for &l in cloud.labels.as_ref().expect("labels") {
        *h.entry(l).or_default() += 1;
    }
    h
}

fn hist(pairs: &[(u32, usize)]) -> BTreeMap<u32, usize> {
    pairs.iter().copied().collect()
}

const SAMPLE_C: [(u32, usize); 8] = [(2, 1368), (3, 93), (4, 29), (5, 7), (6, 12525), (11, 2), (14, 45), (31, 339)];

#[test]
fn las_sample_c() {
    let Some(dir) = data_dir() else { return };
    let cloud = read_cloud(&dir.join("las/sample_c.las")).unwrap();
    assert_eq!(cloud.len(), 14408);
    assert_eq!(histogram(&cloud), hist(&SAMPLE_C));
    assert!(cloud.rgb.is_some(), "point format 3 has colour");
    cloud.check_consistent().unwrap();
}

#[test]
fn laz_with_extra_bytes() {
    let Some(dir) = data_dir() else { return };
    let path = dir.join("las/las_with_several_extra_byte_bloc.laz");
    let t = std::time::Instant::now();
    let cloud = read_cloud(&path).unwrap();
    eprintln!("read {} LAZ points in {:.2} s", cloud.len(), t.elapsed().as_secs_f64());
    assert_eq!(cloud.len(), 697721);
    assert_eq!(histogram(&cloud), hist(&[(1, 3262), (2, 683023), (3, 960), (4, 873), (5, 9003), (6, 590), (65, 10)]));
    cloud.check_consistent().unwrap();
}

#[test]
fn kitti_object_scan() {
    let Some(dir) = data_dir() else { return };
    let cloud = read_cloud(&dir.join("unlabelled/kitti_object_training_000008.bin")).unwrap();
    assert_eq!(cloud.len(), 17238);
}

#[test]
fn nuscenes_scan_has_five_columns() {
    let Some(dir) = data_dir() else { return };
    let path = std::fs::read_dir(dir.join("unlabelled"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.to_string_lossy().ends_with(".pcd.bin"))
        .expect("a nuScenes .pcd.bin fixture");
    assert_eq!(Format::detect(&path).unwrap(), Format::RawBin { columns: 5 });
    assert_eq!(read_cloud(&path).unwrap().len(), 34688);
}

#[test]
fn semantickitti_scan_with_labels() {
    let Some(dir) = data_dir() else { return };
    let seq = dir.join("semantickitti/sequences/00");
    let cloud = read_cloud(&seq.join("velodyne/000000.bin")).unwrap();
    assert_eq!(cloud.len(), 124668);
    let labels = read_labels(&seq.join("labels/000000.label"), cloud.len()).unwrap();
    assert_eq!(labels.len(), 124668);
    let cars = labels.iter().filter(|&&l| gidseg_io::semantic_id(l) == 10).count();
    assert_eq!(cars, 4234, "README: 10 car 4234");
}

#[test]
fn sample_c_survives_our_las_and_laz_writers() {
    let Some(dir) = data_dir() else { return };
    let cloud = read_cloud(&dir.join("las/sample_c.las")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    for name in ["sample_c.las", "sample_c.laz"] {
        let out = tmp.path().join(name);
        gidseg_io::write_cloud(&out, &cloud).unwrap();
        let back = read_cloud(&out).unwrap();
        assert_eq!(back.len(), 14408, "{name}");
        assert_eq!(histogram(&back), hist(&SAMPLE_C), "{name}");
        assert_eq!(back.rgb, cloud.rgb, "{name}");
        assert_eq!(back.intensity, cloud.intensity, "{name}");
        // f32 coordinates written at 1 mm come back within the f32 spacing of these magnitudes plus 0.5 mm.
        for i in 0..cloud.len() {
            let (a, b) = (back.position(i), cloud.position(i));
            for k in 0..3 {
                let tol = 5e-4 + 2.0 * f64::from(f32::EPSILON) * b[k].abs();
                assert!((a[k] - b[k]).abs() <= tol, "{name}: {a:?} vs {b:?}");
            }
        }
    }
}

#[test]
fn sample_c_survives_ply_and_semantic3d() {
    let Some(dir) = data_dir() else { return };
    let mut cloud = read_cloud(&dir.join("las/sample_c.las")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let ply = tmp.path().join("sample_c.ply");
    gidseg_io::write_cloud(&ply, &cloud).unwrap();
    let back = read_cloud(&ply).unwrap();
    assert_eq!((&back.intensity, &back.rgb, &back.labels), (&cloud.intensity, &cloud.rgb, &cloud.labels));
    for i in 0..cloud.len() {
        let (a, b) = (back.position(i), cloud.position(i));
        assert!((0..3).all(|k| (a[k] - b[k]).abs() < 1e-6), "point {i}: {a:?} vs {b:?}");
    }
    // Semantic3D quantises intensity to 4096 steps and keeps labels apart.
    let txt = tmp.path().join("sample_c.txt");
    let labels = tmp.path().join("sample_c.labels");
    gidseg_io::write_cloud(&txt, &cloud).unwrap();
    gidseg_io::write_cloud(&labels, &cloud).unwrap();
    let mut back = read_cloud(&txt).unwrap();
    back.labels = Some(read_labels(&labels, back.len()).unwrap());
    // Semantic3D files are read in f32 (the dataset's coordinates are local): equal up to f32 rounding.
    for i in 0..cloud.len() {
        let (a, b) = (back.position(i), cloud.position(i));
        assert!(
            (0..3).all(|k| (a[k] - b[k]).abs() <= 2.0 * f64::from(f32::EPSILON) * b[k].abs() + 1e-4),
            "{a:?} vs {b:?}"
        );
    }
    assert_eq!(back.rgb, cloud.rgb);
    assert_eq!(back.labels, cloud.labels);
    for (a, b) in back.intensity.iter().zip(&cloud.intensity) {
        assert!((a - b).abs() <= 0.5 / 4095.0 + 1e-6, "{a} vs {b}");
    }
    cloud.labels = None;
    assert!(gidseg_io::write_cloud(&tmp.path().join("x.labels"), &cloud).is_err());
}

/// Cuts each real LAS/LAZ fixture at several points: every cut must be a clear error naming the file.
#[test]
fn truncated_real_las_and_laz_are_errors() {
    let Some(dir) = data_dir() else { return };
    let tmp = tempfile::tempdir().unwrap();
    for name in ["sample_c.las", "las_with_several_extra_byte_bloc.laz"] {
        let full = std::fs::read(dir.join("las").join(name)).unwrap();
        for frac in [0.0, 0.0001, 0.001, 0.01, 0.1, 0.5, 0.9, 0.999] {
            let cut = (full.len() as f64 * frac) as usize;
            let p = tmp.path().join(name);
            std::fs::write(&p, &full[..cut]).unwrap();
            let err = read_cloud(&p).expect_err(&format!("{name} cut at {cut}")).to_string();
            eprintln!("{name} cut at {cut}: {err}");
            assert!(err.contains(name), "{name} cut at {cut}: {err}");
            if cut >= 400 {
                assert!(err.contains("cut short"), "{name} cut at {cut}: {err}");
            }
        }
    }
}

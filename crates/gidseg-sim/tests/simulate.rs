//! The simulator end to end: determinism, class balance like a real urban scan, pose consistency,
//! and files that read back through `gidseg_io`.

use gidseg_io::kitti::{self, Calibration, Sequence};
use gidseg_io::{LabelSchema, PointCloud, Transform, semantic_id};
use gidseg_sim::{SensorConfig, SimError, SimOptions, Simulation, simulate};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Every file under a folder, by path relative to it, with its bytes.
fn files_under(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let rel = path.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&path).unwrap());
            }
        }
    }
    out
}

fn options(out: &Path, scans: usize, seed: u64) -> SimOptions {
    SimOptions { scans, seed, ..SimOptions::new(out) }
}

#[test]
fn same_seed_gives_the_same_bytes_for_any_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    simulate(&options(&a, 3, 5)).unwrap();
    let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    one_thread.install(|| simulate(&options(&b, 3, 5))).unwrap();
    let (fa, fb) = (files_under(&a), files_under(&b));
    // 3 scans + 3 labels + poses, calib, times.
    assert_eq!(fa.len(), 9, "{:?}", fa.keys().collect::<Vec<_>>());
    assert!(fa == fb, "a 1-thread run differs from a run on the default pool");

    // Another seed makes another sequence; a longer run keeps the first scans of a shorter one.
    simulate(&options(&c, 4, 5)).unwrap();
    let fc = files_under(&c);
    for name in ["000000", "000001", "000002"] {
        for kind in ["velodyne", "labels"] {
            let ext = if kind == "velodyne" { "bin" } else { "label" };
            let key = format!("sequences/00/{kind}/{name}.{ext}");
            assert!(fa[&key] == fc[&key], "{key} changed with the length of the run");
        }
    }
    let other = Simulation::new(6, 1, SensorConfig::hdl64e()).unwrap().scan(0);
    let mut raw = Vec::new();
    for (p, i) in other.xyz.iter().zip(&other.intensity) {
        for v in [p[0], p[1], p[2], *i] {
            raw.extend_from_slice(&v.to_le_bytes());
        }
    }
    assert!(raw != fa["sequences/00/velodyne/000000.bin"]);
}

/// Grouped shares of a scan's raw classes, as the issue bounds them.
#[derive(Default)]
struct Groups {
    ground: usize,
    building: usize,
    vegetation: usize,
    vehicle: usize,
    human: usize,
    pole_sign: usize,
    total: usize,
}

fn groups(cloud: &PointCloud) -> Groups {
    let mut g = Groups { total: cloud.len(), ..Groups::default() };
    for &l in cloud.labels.as_ref().unwrap() {
        match semantic_id(l) {
            40 | 44 | 48 | 49 | 60 => g.ground += 1,
            50 => g.building += 1,
            70 => g.vegetation += 1,
            10 | 11 | 13 | 15 | 16 | 18 | 20 | 252 | 256..=259 => g.vehicle += 1,
            30..=32 | 253..=255 => g.human += 1,
            80 | 81 => g.pole_sign += 1,
            _ => {}
        }
    }
    g
}

#[test]
fn ten_scans_have_the_class_balance_of_a_real_urban_scan() {
    // The default seed. (Scenes vary: over seeds, each bound holds in about 3 of 4 sequences.)
    let sim = Simulation::new(0, 10, SensorConfig::hdl64e()).unwrap();
    let mut all = Groups::default();
    let mut scans_with_people_and_poles = 0;
    for i in 0..sim.scans() {
        let cloud = sim.scan(i);
        assert!((110_000..=130_000).contains(&cloud.len()), "scan {i}: {} returns", cloud.len());
        assert!(cloud.intensity.iter().all(|v| (0.0..=1.0).contains(v)));
        if i == 0 {
            let classes: BTreeSet<u32> = cloud.labels.as_ref().unwrap().iter().map(|&l| semantic_id(l)).collect();
            assert!(classes.len() >= 12, "scan 0 has only {} raw classes: {classes:?}", classes.len());
        }
        let g = groups(&cloud);
        scans_with_people_and_poles += (g.human >= 50 && g.pole_sign >= 200) as usize;
        all.ground += g.ground;
        all.building += g.building;
        all.vegetation += g.vegetation;
        all.vehicle += g.vehicle;
        all.total += g.total;
    }
    let share = |n: usize| n as f64 / all.total as f64;
    let bounds = [
        ("ground", share(all.ground), 0.40, 0.60),
        ("building", share(all.building), 0.10, 0.25),
        ("vegetation", share(all.vegetation), 0.10, 0.25),
        ("vehicle", share(all.vehicle), 0.02, 0.08),
    ];
    for (name, s, lo, hi) in bounds {
        assert!((lo..=hi).contains(&s), "{name}: {:.1} % of the points, outside {lo}..{hi}", 100.0 * s);
    }
    assert!(
        scans_with_people_and_poles >= 8,
        "only {scans_with_people_and_poles} of 10 scans have 50 human and 200 pole points"
    );
}

/// Median distance from each point of `a` to its nearest neighbour in `b` (brute force).
fn median_nearest_distance(a: &[[f32; 3]], b: &[[f32; 3]]) -> f32 {
    let mut d: Vec<f32> = a
        .iter()
        .map(|p| {
            b.iter()
                .map(|q| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2))
                .fold(f32::INFINITY, f32::min)
                .sqrt()
        })
        .collect();
    d.sort_by(f32::total_cmp);
    d[d.len() / 2]
}

/// Building points within 30 m of the sensor, in the sensor frame and through `to_world`.
fn buildings_near(cloud: &PointCloud, to_world: &Transform) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let near: Vec<[f32; 3]> = cloud
        .xyz
        .iter()
        .zip(cloud.labels.as_ref().unwrap())
        .filter(|(p, l)| semantic_id(**l) == 50 && (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]) < 30.0 * 30.0)
        .map(|(p, _)| *p)
        .collect();
    let world = near.iter().map(|p| to_world.apply_f32(*p)).collect();
    (near, world)
}

#[test]
fn written_files_read_back_and_the_poses_align_the_scans() {
    // Seed 4 starts among detached houses: facades of a closed row parallel to the drive would map
    // onto themselves without poses too, so the check needs a frontage that varies along the street.
    let dir = tempfile::tempdir().unwrap();
    let summary = simulate(&options(dir.path(), 5, 4)).unwrap();
    let seq = Sequence::new(dir.path(), "00");
    assert_eq!(summary.sequence_dir, seq.dir());
    let names = seq.scan_names().unwrap();
    assert_eq!(names, ["000000", "000001", "000002", "000003", "000004"]);
    let schema = LabelSchema::load("semantic-kitti").unwrap();
    let mut clouds = Vec::new();
    for name in &names {
        let cloud = seq.read_scan_with_labels(name).unwrap();
        let labels = cloud.labels.as_ref().expect("every scan has its labels");
        schema.map_labels(&seq.label_path(name), labels).unwrap();
        assert_eq!(cloud.count_non_finite(), 0);
        clouds.push(cloud);
    }
    assert_eq!(summary.points, clouds.iter().map(PointCloud::len).sum::<usize>());
    assert_eq!(kitti::read_calib(&seq.calib_path()).unwrap(), Calibration::kitti_default());
    let times = kitti::read_times(&seq.times_path()).unwrap();
    assert_eq!(times.len(), 5);
    assert!(times.iter().enumerate().all(|(i, t)| (t - 0.1 * i as f64).abs() < 1e-9));
    let poses = kitti::read_poses(&seq.poses_path()).unwrap();
    assert_eq!(poses.len(), 5);
    let to_world = seq.scan_to_world().unwrap();

    let (raw0, world0) = buildings_near(&clouds[0], &to_world[0]);
    let (raw4, world4) = buildings_near(&clouds[4], &to_world[4]);
    assert!(raw0.len() > 1000 && raw4.len() > 1000, "{} and {} building points", raw0.len(), raw4.len());
    let aligned = median_nearest_distance(&world4, &world0);
    let unaligned = median_nearest_distance(&raw4, &raw0);
    assert!(aligned < 0.10, "with the poses the buildings lie a median {aligned:.3} m apart");
    assert!(unaligned > 1.0, "without the poses the buildings lie only a median {unaligned:.3} m apart");
}

#[test]
fn bad_options_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let message = |opts: SimOptions| match simulate(&opts) {
        Err(SimError::InvalidOption(m)) => m,
        other => panic!("expected an invalid option, got {other:?}"),
    };
    assert!(message(options(dir.path(), 0, 0)).contains("number of scans"));
    assert!(message(options(dir.path(), gidseg_sim::MAX_SCANS + 1, 0)).contains("number of scans"));
    for bad in ["7", "007", "ab", ""] {
        let opts = SimOptions { sequence: bad.into(), ..options(dir.path(), 1, 0) };
        assert!(message(opts).contains("two digits"), "{bad}");
    }
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    assert!(message(options(&file, 1, 0)).contains("not a folder"));
    let mut sensor = SensorConfig::hdl64e();
    sensor.azimuth_steps = 0;
    assert!(message(SimOptions { sensor, ..options(dir.path(), 1, 0) }).contains("azimuth"));
    // A shorter run into a folder with more scans would leave scans without poses.
    let out = dir.path().join("seq");
    simulate(&SimOptions { sensor: SensorConfig::hdl64e().thinned(8, 16), ..options(&out, 3, 0) }).unwrap();
    let stale = message(SimOptions { sensor: SensorConfig::hdl64e().thinned(8, 16), ..options(&out, 2, 0) });
    assert!(stale.contains("1 scan(s)"), "{stale}");
}

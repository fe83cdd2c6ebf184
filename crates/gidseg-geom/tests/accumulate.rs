//! Accumulating scans 0-2 of the real SemanticKITTI fixture into scan 0's frame.

use gidseg_geom::NeighborGrid;
use gidseg_geom::accumulate::accumulate_scans;
use gidseg_io::kitti::Sequence;
use gidseg_io::semantic_id;
use std::path::PathBuf;

fn sequence() -> Option<Sequence> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/semantickitti");
    if !root.join("sequences/00/poses.txt").exists() {
        println!("skipped: real fixture {} is missing", root.display());
        return None;
    }
    Some(Sequence::new(root, "00"))
}

/// Poles (80) and trunks (71): thin static objects that show any misalignment.
fn static_points(xyz: &[[f32; 3]], labels: &[u32]) -> Vec<[f32; 3]> {
    xyz.iter().zip(labels).filter(|(_, l)| matches!(semantic_id(**l), 80 | 71)).map(|(p, _)| *p).collect()
}

fn median_gap(from: &[[f32; 3]], to: &[[f32; 3]]) -> f32 {
    let grid = NeighborGrid::new(to, 0.5).unwrap();
    let mut gaps: Vec<f32> = from.iter().map(|q| grid.nearest(*q, f32::INFINITY).unwrap().1.sqrt()).collect();
    gaps.sort_by(|a, b| a.total_cmp(b));
    gaps[gaps.len() / 2]
}

#[test]
fn poses_align_the_static_points_of_scans_0_and_2() {
    let Some(seq) = sequence() else { return };
    let names = seq.scan_names().unwrap();
    assert_eq!(names, ["000000", "000001", "000002"]);
    let to_world = seq.scan_to_world().unwrap();
    let map = accumulate_scans(&seq, &names, 0, 2, Some(&to_world)).unwrap();
    assert_eq!(map.scans, ["000000", "000001", "000002"]);
    assert_eq!(map.scan_points, [124668, 124605, 124478]);
    assert_eq!(map.center_points, 124668);
    assert_eq!(map.cloud.len(), 124668 + 124605 + 124478);
    let labels = map.cloud.labels.as_ref().unwrap();
    let s2 = 124668 + 124605;
    let scan0 = static_points(&map.cloud.xyz[..124668], &labels[..124668]);
    let scan2 = static_points(&map.cloud.xyz[s2..], &labels[s2..]);
    assert!(scan0.len() > 1000 && scan2.len() > 1000);
    let with = median_gap(&scan2, &scan0);
    // Without poses: scan 2 as recorded, in its own frame (the car moved about 1.7 m).
    let raw2 = seq.read_scan_with_labels("000002").unwrap();
    let without = median_gap(&static_points(&raw2.xyz, raw2.labels.as_ref().unwrap()), &scan0);
    println!("median pole/trunk gap scan 2 -> scan 0: {with:.3} m with poses, {without:.3} m without");
    assert!(with < 0.35, "with poses {with}");
    assert!(without > 1.0, "without poses {without}");
    // The window is centred and clamped: scan 1's map holds all three scans, centre first.
    let mid = accumulate_scans(&seq, &names, 1, 1, Some(&to_world)).unwrap();
    assert_eq!(mid.scans, ["000001", "000000", "000002"]);
    assert_eq!(accumulate_scans(&seq, &names, 2, 0, None).unwrap().cloud.len(), 124478);
}

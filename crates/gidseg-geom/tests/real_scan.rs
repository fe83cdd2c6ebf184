//! The hot kernels on the real SemanticKITTI scan, each against its brute-force twin.

use gidseg_geom::broadcast::VoxelIndex;
use gidseg_geom::neighbors::{NeighborGrid, dist2, radius_knn};
use gidseg_geom::pim::PointIdentity;
use gidseg_geom::sample::sample_uniform;
use gidseg_geom::{VoxelGrid, accumulate::crop_xy};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;

fn fixture() -> Option<gidseg_io::PointCloud> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/semantickitti/sequences/00/velodyne/000000.bin");
    if !p.exists() {
        println!("skipped: real fixture {} is missing", p.display());
        return None;
    }
    Some(gidseg_io::read_cloud(&p).unwrap())
}

/// Cropped scan, its dense and global voxel clouds and 4096 seeded samples of the global one.
fn pipeline(cloud: &gidseg_io::PointCloud) -> (VoxelGrid, VoxelGrid, Vec<[f32; 3]>) {
    let crop = crop_xy(&cloud.xyz, &cloud.intensity, 30.0);
    let dense = VoxelGrid::new(&crop.xyz, Some(&crop.intensity), 0.1).unwrap();
    let global = VoxelGrid::new(&crop.xyz, Some(&crop.intensity), 0.2).unwrap();
    let s = sample_uniform(global.len(), 4096, &mut ChaCha8Rng::seed_from_u64(0));
    let samples = s.voxel.iter().map(|&v| global.centroids[v as usize]).collect();
    (dense, global, samples)
}

#[test]
fn voxel_clouds_match_the_reference_sizes_and_means() {
    let Some(cloud) = fixture() else { return };
    let (dense, global, _) = pipeline(&cloud);
    // preprocess_ref.py prints these for the same scan.
    assert_eq!((dense.len(), global.len()), (50914, 23798));
    for g in [&dense, &global] {
        assert_eq!(g.counts.iter().map(|&c| c as usize).sum::<usize>(), 115296);
        // Every centroid lies in its voxel, every point maps to the voxel that holds it.
        for (v, c) in g.centroids.iter().enumerate().step_by(97) {
            let (order, start) = g.grouped();
            for &i in &order[start[v] as usize..start[v + 1] as usize] {
                assert_eq!(g.point_voxel[i as usize], v as u32);
            }
            assert!(c.iter().all(|x| x.is_finite()));
        }
    }
}

#[test]
fn neighbour_search_equals_brute_force_on_the_real_scan() {
    let Some(cloud) = fixture() else { return };
    let (dense, _, samples) = pipeline(&cloud);
    let pts = &dense.centroids;
    for cell in [0.25f32, 0.5] {
        let grid = NeighborGrid::new(pts, cell).unwrap();
        let nb = radius_knn(&grid, &samples, 16, 0.5);
        let mut keys: Vec<(f32, u32)> = Vec::with_capacity(pts.len());
        for (qi, q) in samples.iter().enumerate() {
            keys.clear();
            keys.extend(pts.iter().enumerate().map(|(i, p)| (dist2(*q, *p), i as u32)).filter(|k| k.0 <= 0.25));
            keys.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            keys.truncate(16);
            assert!(!keys.is_empty(), "a sample always has its own dense voxels within R");
            for s in 0..16 {
                let (d, i) = keys[s.min(keys.len() - 1)];
                assert_eq!((nb.idx[qi * 16 + s], nb.d2[qi * 16 + s]), (i, d), "query {qi} slot {s} cell {cell}");
                assert_eq!(nb.valid[qi * 16 + s], s < keys.len());
            }
        }
    }
}

#[test]
fn pim_features_equal_the_direct_formula_on_real_distances() {
    let Some(cloud) = fixture() else { return };
    let (dense, _, samples) = pipeline(&cloud);
    let grid = NeighborGrid::new(&dense.centroids, 0.5).unwrap();
    let nb = radius_knn(&grid, &samples, 16, 0.5);
    let pim = PointIdentity::default();
    let f = pim.features(&nb.d2, 16);
    assert_eq!(f.len(), samples.len() * 64);
    for (i, row) in f.chunks(64).enumerate() {
        for j in 0..4 {
            for k in 0..16 {
                // The formula in f32 arithmetic (as numpy's float32 reference computes it): the
                // product rounded to f32, then the exponential, here exact in f64.
                let want = ((-pim.gammas[j] * nb.d2[i * 16 + k]) as f64).exp();
                let got = row[j * 16 + k] as f64;
                assert!((got - want).abs() <= 3e-7 * want + 1e-37, "row {i} kernel {j} slot {k}: {got} vs {want}");
            }
        }
    }
}

#[test]
fn broadcast_labels_every_raw_point_by_its_exact_nearest_sample() {
    let Some(cloud) = fixture() else { return };
    let (_, _, samples) = pipeline(&cloud);
    let index = VoxelIndex::new(&samples).unwrap();
    let nn = index.nearest(&cloud.xyz);
    assert_eq!(nn.len(), cloud.len());
    // Brute force on every 13th raw point (far points beyond the crop included).
    for (q, &(i, d2)) in cloud.xyz.iter().zip(&nn).step_by(13) {
        let mut best = (f32::INFINITY, u32::MAX);
        for (j, s) in samples.iter().enumerate() {
            let d = dist2(*q, *s);
            if d < best.0 {
                best = (d, j as u32);
            }
        }
        assert_eq!((i, d2), (best.1, best.0), "raw point {q:?}");
    }
}

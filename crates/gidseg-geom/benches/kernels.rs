//! The comparisons behind the kernels' design choices, on the real scan (run with
//! `cargo bench -p gidseg-geom --bench kernels`): the sort-based voxel grid against a hash map, and
//! the cell grid against a `kiddo` KD-tree for the dense neighbours and the broadcast. Times are
//! the fastest of several runs, single-threaded.

use gidseg_geom::accumulate::crop_xy;
use gidseg_geom::broadcast::VoxelIndex;
use gidseg_geom::sample::sample_uniform;
use gidseg_geom::{NeighborGrid, VoxelGrid, radius_knn};
use kiddo::SquaredEuclidean;
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use rand::SeedableRng;
use std::collections::HashMap;
use std::time::Instant;

fn best<T>(runs: usize, mut f: impl FnMut() -> T) -> f64 {
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(f());
            t.elapsed().as_secs_f64() * 1e3
        })
        .fold(f64::INFINITY, f64::min)
}

/// The alternative voxel grid: a hash map from packed cell keys to running sums.
fn voxel_hash(xyz: &[[f32; 3]], intensity: &[f32], size: f32) -> (Vec<[f32; 4]>, Vec<u32>) {
    let mut map: HashMap<u64, u32> = HashMap::with_capacity(xyz.len() / 2);
    let mut sums: Vec<[f64; 5]> = Vec::new();
    let mut point_voxel = Vec::with_capacity(xyz.len());
    for (p, &i) in xyz.iter().zip(intensity) {
        let c = |a: usize| ((p[a] / size).floor() as i64 + (1 << 20)) as u64;
        let key = (c(0) << 42) | (c(1) << 21) | c(2);
        let v = *map.entry(key).or_insert_with(|| {
            sums.push([0.0; 5]);
            sums.len() as u32 - 1
        });
        let s = &mut sums[v as usize];
        for a in 0..3 {
            s[a] += p[a] as f64;
        }
        s[3] += i as f64;
        s[4] += 1.0;
        point_voxel.push(v);
    }
    let c =
        sums.iter().map(|s| [(s[0] / s[4]) as f32, (s[1] / s[4]) as f32, (s[2] / s[4]) as f32, (s[3] / s[4]) as f32]);
    (c.collect(), point_voxel)
}

fn main() {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/semantickitti/sequences/00/velodyne/000000.bin");
    let Ok(cloud) = gidseg_io::read_cloud(&path) else {
        println!("skipped: {} is missing", path.display());
        return;
    };
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    pool.install(|| {
        let crop = crop_xy(&cloud.xyz, &cloud.intensity, 30.0);
        for size in [0.1f32, 0.2] {
            let sort = best(15, || VoxelGrid::new(&crop.xyz, Some(&crop.intensity), size).unwrap());
            let hash = best(15, || voxel_hash(&crop.xyz, &crop.intensity, size));
            println!("voxels {size} m: radix sort {sort:.3} ms, std HashMap {hash:.3} ms");
        }
        let dense = VoxelGrid::new(&crop.xyz, Some(&crop.intensity), 0.1).unwrap();
        let global = VoxelGrid::new(&crop.xyz, Some(&crop.intensity), 0.2).unwrap();
        let s = sample_uniform(global.len(), 4096, &mut rand_chacha::ChaCha8Rng::seed_from_u64(0));
        let samples: Vec<[f32; 3]> = s.voxel.iter().map(|&v| global.centroids[v as usize]).collect();
        let grid_build = best(15, || NeighborGrid::new(&dense.centroids, 0.5).unwrap());
        let grid = NeighborGrid::new(&dense.centroids, 0.5).unwrap();
        let grid_knn = best(15, || radius_knn(&grid, &samples, 16, 0.5));
        let tree_build = best(15, || ImmutableKdTree::<f32, u32, 3, 32>::new_from_slice(&dense.centroids));
        let tree = ImmutableKdTree::<f32, u32, 3, 32>::new_from_slice(&dense.centroids);
        let k16 = std::num::NonZero::new(16).unwrap();
        let tree_knn = best(15, || {
            samples.iter().map(|q| tree.nearest_n_within::<SquaredEuclidean>(q, 0.25, k16, true).len()).sum::<usize>()
        });
        println!("dense neighbours: grid build {grid_build:.3} + query {grid_knn:.3} ms, kiddo build {tree_build:.3} + query {tree_knn:.3} ms");
        let ix_build = best(15, || VoxelIndex::new(&samples).unwrap());
        let ix = VoxelIndex::new(&samples).unwrap();
        let ix_query = best(15, || ix.nearest(&cloud.xyz));
        let st_build = best(15, || ImmutableKdTree::<f32, u32, 3, 32>::new_from_slice(&samples));
        let st = ImmutableKdTree::<f32, u32, 3, 32>::new_from_slice(&samples);
        let st_query = best(5, || cloud.xyz.iter().map(|q| st.nearest_one::<SquaredEuclidean>(q).item).sum::<u32>());
        println!("broadcast: batched grid build {ix_build:.3} + query {ix_query:.3} ms, kiddo build {st_build:.3} + query {st_query:.3} ms");
    });
}

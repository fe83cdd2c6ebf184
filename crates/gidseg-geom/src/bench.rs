//! The preprocessing benchmark: the yardstick's steps (`shared/bench/preprocess_ref.py`) on one scan,
//! each timed, run in the caller's rayon pool.
//!
//! Steps, as the reference does them (window 0): crop to the xy circle -> 0.1 m voxels (centroid and
//! mean intensity) -> 0.2 m voxels (merged from the 0.1 m ones) -> N_v seeded samples of the 0.2 m cloud -> the neighbour grid on
//! the 0.1 m cloud -> K neighbours within R of each sample -> PIM features -> broadcast of N_v labels
//! to every raw point by its nearest sample (grid over the samples included).

use crate::accumulate::crop_xy;
use crate::broadcast::VoxelIndex;
use crate::config::Config;
use crate::error::Result;
use crate::neighbors::{NeighborGrid, radius_knn};
use crate::pim::PointIdentity;
use crate::sample::sample_uniform;
use crate::voxel::VoxelGrid;
use gidseg_io::PointCloud;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::time::Instant;

/// Step names, in order; the reference calls them crop, vox01, vox02, sample, tree01, knn16, rbf, bcast.
pub const STEPS: [&str; 8] = ["crop", "vox01", "vox02", "sample", "tree", "knn", "pim", "bcast"];

/// Sizes of what one run produced, to check a run against the reference's printout.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
pub struct RunSizes {
    pub raw: usize,
    pub cropped: usize,
    pub dense_voxels: usize,
    pub global_voxels: usize,
    pub samples: usize,
    pub mean_valid_neighbors: f64,
    pub features: usize,
    pub labelled_points: usize,
}

/// One timed run: milliseconds a step, in [`STEPS`] order.
pub fn run_once(cloud: &PointCloud, cfg: &Config) -> Result<([f64; 8], RunSizes)> {
    let mut t = [0f64; 8];
    let mut clock = Instant::now();
    let mut lap = |i: usize, t: &mut [f64; 8], restart: bool| {
        let now = Instant::now();
        if !restart {
            t[i] = (now - clock).as_secs_f64() * 1e3;
        }
        clock = now;
    };
    let crop = crop_xy(&cloud.xyz, &cloud.intensity, cfg.accumulate.crop_radius);
    lap(0, &mut t, false);
    let dense = VoxelGrid::new_grouped(&crop.xyz, Some(&crop.intensity), cfg.voxel.dense, cfg.voxel.global)?;
    lap(1, &mut t, false);
    let global = dense.coarser(&crop.xyz, Some(&crop.intensity), cfg.voxel.global)?;
    lap(2, &mut t, false);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let s = sample_uniform(global.len(), cfg.sample.n_v, &mut rng);
    let samples: Vec<[f32; 3]> = s.voxel.iter().map(|&v| global.centroids[v as usize]).collect();
    let sample_i: Vec<f32> = s.voxel.iter().map(|&v| global.intensity[v as usize]).collect();
    lap(3, &mut t, false);
    let grid = NeighborGrid::new(&dense.centroids, cfg.neighbors.radius)?;
    lap(4, &mut t, false);
    let nb = radius_knn(&grid, &samples, cfg.neighbors.k, cfg.neighbors.radius);
    lap(5, &mut t, false);
    let f = PointIdentity::new(cfg.pim.gammas.clone()).features(&nb.d2, cfg.neighbors.k);
    lap(6, &mut t, false);
    let labels: Vec<u16> = (0..samples.len()).map(|_| rng.random_range(0..8u16)).collect();
    lap(7, &mut t, true); // the labels stand for the network's output: not timed
    let index = VoxelIndex::new(&samples)?;
    let (out, _) = index.broadcast(&labels, &cloud.xyz, cfg.broadcast.radius, cfg.broadcast.fallback);
    lap(7, &mut t, false);
    std::hint::black_box((&dense.intensity, &sample_i));
    let sizes = RunSizes {
        raw: cloud.len(),
        cropped: crop.xyz.len(),
        dense_voxels: dense.len(),
        global_voxels: global.len(),
        samples: samples.len(),
        mean_valid_neighbors: nb.mean_valid(),
        features: f.len(),
        labelled_points: out.len(),
    };
    Ok((t, sizes))
}

/// Medians over runs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchReport {
    pub threads: usize,
    pub runs: usize,
    /// Median of the per-run totals, milliseconds.
    pub total_ms: f64,
    /// Step name -> median milliseconds, in [`STEPS`] order.
    pub steps: Vec<(String, f64)>,
    /// Fastest run's total, milliseconds.
    pub min_total_ms: f64,
    pub sizes: RunSizes,
}

pub use crate::simd::widest_copy;

/// This machine's CPU as benchmarks name it: the model name and, on x86, family and model (the
/// model name alone does not tell AMD's Zen generations or Intel's server parts apart), e.g.
/// "Intel(R) Xeon(R) Processor (family 6 model 167)". From /proc/cpuinfo; "unknown CPU" elsewhere.
pub fn cpu_description() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let name = field("model name").unwrap_or_else(|| std::env::consts::ARCH.to_string());
    match (field("cpu family"), field("model")) {
        (Some(f), Some(m)) if info.contains("model name") => format!("{name} (family {f} model {m})"),
        _ if info.is_empty() => "unknown CPU".to_string(),
        _ => name,
    }
}

pub fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// One warm-up and `runs` timed runs in the current rayon pool.
pub fn bench(cloud: &PointCloud, cfg: &Config, runs: usize) -> Result<BenchReport> {
    let (_, sizes) = run_once(cloud, cfg)?;
    let mut per: Vec<Vec<f64>> = vec![Vec::new(); STEPS.len()];
    let mut totals = Vec::new();
    for _ in 0..runs.max(1) {
        let (t, _) = run_once(cloud, cfg)?;
        for (p, v) in per.iter_mut().zip(t) {
            p.push(v);
        }
        totals.push(t.iter().sum());
    }
    let min_total_ms = totals.iter().copied().fold(f64::INFINITY, f64::min);
    Ok(BenchReport {
        threads: rayon::current_num_threads(),
        runs: runs.max(1),
        total_ms: median(&mut totals),
        steps: STEPS.iter().zip(per.iter_mut()).map(|(s, v)| (s.to_string(), median(v))).collect(),
        min_total_ms,
        sizes,
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_cpu_is_named_with_its_family_and_model_on_x86_linux() {
        let cpu = super::cpu_description();
        assert!(!cpu.is_empty());
        if cfg!(all(target_os = "linux", target_arch = "x86_64")) {
            let info = std::fs::read_to_string("/proc/cpuinfo").unwrap();
            let name = info.lines().find(|l| l.starts_with("model name")).unwrap().split_once(':').unwrap().1.trim();
            assert!(cpu.starts_with(name) && cpu.contains(" (family ") && cpu.contains(" model "), "{cpu}");
        }
        assert!(["avx512", "avx2", "baseline"].contains(&super::widest_copy()));
    }
}

//! Choosing N_v global voxel points a sample: seeded uniform (the paper's), farthest-point (an
//! option), and the inference tiling that puts every voxel into at least one sample.
//!
//! Every function takes the random generator from its caller, which seeds it from the config
//! ([`crate::config::Config::seed`]), so a sample is a pure function of the seed and the cloud.
//! Where the cloud has fewer than N_v voxels every voxel is taken once and the rest are drawn with
//! replacement and flagged in [`SampleIndices::duplicate`] (for the loss and the vote to skip them).
//! A sample lists its voxels in ascending index order (voxels are numbered in space-filling key
//! order, so this keeps the neighbour searches over a sample cache-friendly); the set, not the
//! order, is what the seed decides.

use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How training samples are drawn from the global voxels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SampleMethod {
    /// Uniform without replacement (the paper's "uniformly select 4,096 points").
    #[default]
    Uniform,
    /// Farthest-point sampling from a seeded random start: even coverage, O(N_v * voxels).
    Fps,
}

/// One sample: N_v voxel indices into a global voxel cloud.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SampleIndices {
    pub voxel: Vec<u32>,
    /// True for the entries that repeat a voxel already in the sample.
    pub duplicate: Vec<bool>,
}

impl SampleIndices {
    pub fn len(&self) -> usize {
        self.voxel.len()
    }
    pub fn is_empty(&self) -> bool {
        self.voxel.is_empty()
    }
}

/// One network sample, gathered from a cache entry ([`crate::cache::Entry::sample`]): N_v rows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Sample {
    /// `[N_v]` the entry's voxel of each row, ascending, and whether the row repeats the one before.
    pub voxel: Vec<u32>,
    pub duplicate: Vec<bool>,
    pub k: usize,
    pub j: usize,
    /// `[N_v, 4]` x, y, z, intensity.
    pub points: Vec<f32>,
    /// `[N_v, K]` squared distances to the dense neighbours and their validity.
    pub nbr_d2: Vec<f32>,
    pub nbr_valid: Vec<bool>,
    /// `[N_v, J*K]` point-identity features.
    pub pim: Vec<f32>,
    /// `[N_v]` dense-majority class and sparse training target (65535 = none).
    pub labels: Vec<u16>,
    pub targets: Vec<u16>,
}

/// Fills up to `n_v` with voxels drawn with replacement, sorts, and flags every repeat of a voxel.
fn pad_with_replacement(s: &mut SampleIndices, n: usize, n_v: usize, rng: &mut ChaCha8Rng) {
    while s.voxel.len() < n_v && n > 0 {
        s.voxel.push(rng.random_range(0..n as u32));
    }
    s.voxel.sort_unstable();
    s.duplicate = (0..s.voxel.len()).map(|i| i > 0 && s.voxel[i] == s.voxel[i - 1]).collect();
}

/// `n_v` distinct voxels of `n`, uniformly (all of them, shuffled, and duplicates when n < n_v).
pub fn sample_uniform(n: usize, n_v: usize, rng: &mut ChaCha8Rng) -> SampleIndices {
    let mut s = SampleIndices::default();
    if n <= n_v {
        s.voxel = (0..n as u32).collect();
        s.voxel.shuffle(rng);
    } else if n_v * 2 <= n {
        // Rejection against a bitset: under two draws a pick on average. The picks are then read
        // off the bitset in increasing order, which is the order they are sorted into below (so
        // that sort finds them sorted already).
        let mut taken = vec![0u64; n.div_ceil(64)];
        let mut picked = 0;
        while picked < n_v {
            let i = rng.random_range(0..n as u32);
            let (w, b) = (i as usize / 64, 1u64 << (i % 64));
            picked += (taken[w] & b == 0) as usize;
            taken[w] |= b;
        }
        s.voxel.reserve(n_v);
        for (w, &word) in taken.iter().enumerate() {
            let mut bits = word;
            while bits != 0 {
                s.voxel.push((w * 64) as u32 + bits.trailing_zeros());
                bits &= bits - 1;
            }
        }
    } else {
        let mut all: Vec<u32> = (0..n as u32).collect();
        let (picked, _) = all.partial_shuffle(rng, n_v);
        s.voxel = picked.to_vec();
    }
    pad_with_replacement(&mut s, n, n_v, rng);
    s
}

/// `n_v` of `points` by `method` (the config's `sample.method`).
pub fn sample_voxels(method: SampleMethod, points: &[[f32; 3]], n_v: usize, rng: &mut ChaCha8Rng) -> SampleIndices {
    match method {
        SampleMethod::Uniform => sample_uniform(points.len(), n_v, rng),
        SampleMethod::Fps => sample_fps(points, n_v, rng),
    }
}

/// Farthest-point sampling of `n_v` of `points` from a random start (ties to the lower index).
pub fn sample_fps(points: &[[f32; 3]], n_v: usize, rng: &mut ChaCha8Rng) -> SampleIndices {
    let n = points.len();
    let mut s = SampleIndices::default();
    if n == 0 || n_v == 0 {
        return s;
    }
    // min_d2 < 0 marks a voxel already taken, so coincident points are not taken twice.
    let mut min_d2 = vec![f32::INFINITY; n];
    let mut cur = rng.random_range(0..n);
    for _ in 0..n_v.min(n) {
        s.voxel.push(cur as u32);
        min_d2[cur] = -1.0;
        let c = points[cur];
        let mut best = (f32::NEG_INFINITY, 0usize);
        for (i, (p, m)) in points.iter().zip(min_d2.iter_mut()).enumerate() {
            let d = crate::neighbors::dist2(*p, c);
            if d < *m {
                *m = d;
            }
            if *m > best.0 {
                best = (*m, i);
            }
        }
        cur = best.1;
    }
    pad_with_replacement(&mut s, n, n_v, rng);
    s
}

/// Samples of `n_v` that together hold every one of the `n` voxels at least once (for predicting a
/// whole map): a seeded permutation cut into `ceil(n / n_v)` samples, the last one completed with
/// distinct voxels of the others (flagged as duplicates). Each sample is a uniform random subset, as
/// in training.
pub fn tile_cover(n: usize, n_v: usize, rng: &mut ChaCha8Rng) -> Vec<SampleIndices> {
    if n == 0 || n_v == 0 {
        return Vec::new();
    }
    if n <= n_v {
        return vec![sample_uniform(n, n_v, rng)];
    }
    let mut perm: Vec<u32> = (0..n as u32).collect();
    perm.shuffle(rng);
    let mut tiles: Vec<SampleIndices> = perm
        .chunks(n_v)
        .map(|c| {
            let mut voxel = c.to_vec();
            voxel.sort_unstable();
            SampleIndices { duplicate: vec![false; voxel.len()], voxel }
        })
        .collect();
    let last = tiles.len() - 1;
    let missing = n_v - tiles[last].len();
    if missing > 0 {
        // Completed with distinct voxels of the other tiles, flagged (they are predicted there).
        let mut others = perm[..last * n_v].to_vec();
        let (extra, _) = others.partial_shuffle(rng, missing);
        let t = &mut tiles[last];
        let mut all: Vec<(u32, bool)> =
            t.voxel.iter().map(|&v| (v, false)).chain(extra.iter().map(|&v| (v, true))).collect();
        all.sort_unstable();
        t.voxel = all.iter().map(|a| a.0).collect();
        t.duplicate = all.iter().map(|a| a.1).collect();
    }
    tiles
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn rng(seed: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(seed)
    }

    #[test]
    fn uniform_samples_are_distinct_seeded_and_padded_when_short() {
        for (n, n_v) in [(23798, 4096), (5000, 4096), (10, 4096)] {
            let s = sample_uniform(n, n_v, &mut rng(1));
            assert_eq!(s.len(), n_v);
            assert!(s.voxel.windows(2).all(|w| w[0] <= w[1]), "sorted");
            let mut seen = vec![false; n];
            for (&v, &dup) in s.voxel.iter().zip(&s.duplicate) {
                assert!((v as usize) < n);
                assert_eq!(seen[v as usize], dup, "a voxel is a duplicate exactly when seen before");
                seen[v as usize] = true;
            }
            assert_eq!(seen.iter().filter(|&&x| x).count(), n.min(n_v));
            assert_eq!(s, sample_uniform(n, n_v, &mut rng(1)));
            assert_ne!(s.voxel, sample_uniform(n, n_v, &mut rng(2)).voxel);
        }
    }

    #[test]
    fn fps_spreads_out() {
        let pts: Vec<[f32; 3]> = (0..100).map(|i| [i as f32, 0.0, 0.0]).collect();
        let s = sample_fps(&pts, 3, &mut rng(0));
        // Whatever the start, an end of the line is picked second.
        assert!(s.voxel.contains(&0) || s.voxel.contains(&99));
        assert_eq!(s.duplicate, vec![false; 3]);
        let all = sample_fps(&pts, 120, &mut rng(0));
        assert_eq!(all.duplicate.iter().filter(|&&d| d).count(), 20);
        let firsts: Vec<u32> = all.voxel.iter().zip(&all.duplicate).filter(|(_, d)| !**d).map(|(v, _)| *v).collect();
        assert_eq!(firsts, (0..100).collect::<Vec<u32>>());
        // Coincident points are still each taken once.
        let same = sample_fps(&[[1.0, 2.0, 3.0]; 5], 5, &mut rng(3));
        assert_eq!(same.duplicate, vec![false; 5]);
        let mut v = same.voxel.clone();
        v.sort();
        assert_eq!(v, vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn tiling_covers_every_voxel() {
        for n in [1, 4095, 4096, 4097, 23798] {
            let tiles = tile_cover(n, 4096, &mut rng(5));
            assert_eq!(tiles.len(), n.div_ceil(4096));
            let mut hits = vec![0u32; n];
            for t in &tiles {
                assert_eq!(t.len(), 4096);
                for (&v, &d) in t.voxel.iter().zip(&t.duplicate) {
                    if !d {
                        hits[v as usize] += 1;
                    }
                }
                let mut distinct = t.voxel.clone();
                distinct.sort();
                distinct.dedup();
                assert_eq!(distinct.len(), n.min(4096), "voxels within a tile are distinct where possible");
            }
            assert!(hits.iter().all(|&h| h == 1), "each voxel is a non-duplicate in exactly one tile");
        }
    }
}

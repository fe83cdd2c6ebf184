//! Sparse annotations: which raw points keep their label for training, and how they label voxels.
//!
//! * **Sampling.** Every point of a scan draws one seeded random rank ([`point_ranks`], a ChaCha8
//!   stream derived from the config's seed and the scan's name). For ratio r, class c with n_c
//!   labelled points keeps its `max(1, round(r * n_c))` lowest-ranked points (ties to the lower
//!   index). The count is within half a point of r * n_c (one point for classes so small that the
//!   at-least-one rule applies), and the sets are nested: the 1 % set lies inside the 5 % set, which
//!   lies inside the 10 % set, because each is a prefix of the same rank order.
//! * **User files.** A sparse `.label` file (SemanticKITTI layout, one uint32 a point) marks
//!   annotated points with their raw label and the others with 0 = unlabelled ([`read_sparse_file`]);
//!   [`write_sparse_file`] exports a sampled set in the same form, so another tool trains on the
//!   very same split.
//! * **Voxel rule.** A global voxel is a training target when it holds at least one annotated point;
//!   its target is the majority class of its annotated points, ties to the lower class id
//!   ([`VoxelGrid::majority`] over the per-point annotations, [`IGNORE`] where not annotated).
//!   Unannotated points do not vote, so a voxel's target never comes from a hidden label.

use crate::error::{Error, Result};
use crate::voxel::VoxelGrid;
use gidseg_io::LabelSchema;
use gidseg_io::schema::IGNORE;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;

/// One random rank a point, from a generator seeded for this scan.
pub fn point_ranks(n: usize, rng: &mut ChaCha8Rng) -> Vec<u64> {
    (0..n).map(|_| rng.random::<u64>()).collect()
}

/// The per-point annotation: `classes[i]` where point i is kept, [`IGNORE`] elsewhere.
pub fn sample_sparse(classes: &[u16], ranks: &[u64], ratio: f64) -> Vec<u16> {
    assert_eq!(classes.len(), ranks.len(), "one rank a point");
    let top = classes.iter().filter(|&&c| c != IGNORE).max().map_or(0, |&m| m as usize + 1);
    let mut by_class: Vec<Vec<(u64, u32)>> = vec![Vec::new(); top];
    for (i, (&c, &r)) in classes.iter().zip(ranks).enumerate() {
        if c != IGNORE {
            by_class[c as usize].push((r, i as u32));
        }
    }
    let mut out = vec![IGNORE; classes.len()];
    for (c, pts) in by_class.iter_mut().enumerate() {
        if pts.is_empty() {
            continue;
        }
        let keep = ((ratio * pts.len() as f64).round() as usize).clamp(1, pts.len());
        if keep < pts.len() {
            pts.select_nth_unstable(keep - 1);
        }
        for &(_, i) in &pts[..keep] {
            out[i as usize] = c as u16;
        }
    }
    out
}

/// Reads a user-made sparse label file for a scan of `points` points: 0 = unlabelled, else a raw
/// label id mapped through `schema` (an id the schema ignores is unannotated too).
pub fn read_sparse_file(path: &Path, points: usize, schema: &LabelSchema) -> Result<Vec<u16>> {
    let raw = gidseg_io::read_labels(path, points)?;
    let mut out = schema.map_labels(path, &raw)?;
    for (o, &r) in out.iter_mut().zip(&raw) {
        if gidseg_io::semantic_id(r) == 0 {
            *o = IGNORE;
        }
    }
    Ok(out)
}

/// Writes the annotated points' raw labels (0 elsewhere) as a `.label` file, atomically.
pub fn write_sparse_file(path: &Path, raw_labels: &[u32], sparse: &[u16]) -> Result<()> {
    if raw_labels.len() != sparse.len() {
        return Err(Error::input(path, format!("{} raw labels for {} annotations", raw_labels.len(), sparse.len())));
    }
    let out: Vec<u32> = raw_labels.iter().zip(sparse).map(|(&r, &s)| if s == IGNORE { 0 } else { r }).collect();
    gidseg_io::kitti::write_label_file(path, &out)?;
    Ok(())
}

/// The training target of each voxel of `grid` from the per-point annotations (see the module docs).
pub fn voxel_targets(grid: &VoxelGrid, sparse: &[u16]) -> Vec<u16> {
    grid.majority(sparse)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn classes() -> Vec<u16> {
        // 5 classes of very different sizes, an absent class 5, a singleton class 6 and ignored points.
        let mut c = Vec::new();
        for (class, n) in [(0u16, 34228usize), (1, 4234), (2, 532), (3, 102), (4, 37), (6, 1)] {
            c.extend(std::iter::repeat_n(class, n));
        }
        c.extend(std::iter::repeat_n(IGNORE, 2188));
        // Interleave so that class membership is not a contiguous run.
        let mut s = 1u64;
        for i in (1..c.len()).rev() {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            c.swap(i, (s >> 33) as usize % (i + 1));
        }
        c
    }

    #[test]
    fn ratios_per_class_nesting_and_determinism() {
        let c = classes();
        let ranks = point_ranks(c.len(), &mut ChaCha8Rng::seed_from_u64(7));
        let sets: Vec<Vec<u16>> = [0.01, 0.05, 0.1, 1.0].iter().map(|&r| sample_sparse(&c, &ranks, r)).collect();
        for (s, r) in sets.iter().zip([0.01, 0.05, 0.1, 1.0]) {
            for class in 0..7u16 {
                let n = c.iter().filter(|&&x| x == class).count();
                let kept = s.iter().filter(|&&x| x == class).count();
                if n == 0 {
                    assert_eq!(kept, 0);
                    continue;
                }
                assert!(kept >= 1, "class {class} at {r}: at least one point");
                assert!((kept as f64 - r * n as f64).abs() <= 1.0, "class {class} at {r}: {kept} of {n}");
            }
            // Kept points keep their own class; ignored points are never annotated.
            for (&orig, &kept) in c.iter().zip(s) {
                assert!(kept == IGNORE || kept == orig);
            }
        }
        for w in sets.windows(2) {
            for (a, b) in w[0].iter().zip(&w[1]) {
                assert!(*a == IGNORE || a == b, "a smaller set lies inside the larger one");
            }
        }
        assert_eq!(sets[3], c, "ratio 1 keeps every labelled point");
        let again = point_ranks(c.len(), &mut ChaCha8Rng::seed_from_u64(7));
        assert_eq!(sample_sparse(&c, &again, 0.05), sets[1]);
        let other = point_ranks(c.len(), &mut ChaCha8Rng::seed_from_u64(8));
        assert_ne!(sample_sparse(&c, &other, 0.05), sets[1]);
    }

    #[test]
    fn files_round_trip_with_zero_as_unlabelled() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("000000.label");
        let schema = LabelSchema::load("semantic-kitti").unwrap();
        let raw = vec![40u32, 10, 48, 40, gidseg_io::pack_label(10, 3)];
        let classes = schema.map_labels(&p, &raw).unwrap();
        let sparse = vec![classes[0], IGNORE, classes[2], IGNORE, classes[4]];
        write_sparse_file(&p, &raw, &sparse).unwrap();
        assert_eq!(gidseg_io::kitti::read_label_file(&p).unwrap(), vec![40, 0, 48, 0, gidseg_io::pack_label(10, 3)]);
        assert_eq!(read_sparse_file(&p, 5, &schema).unwrap(), sparse);
        assert!(read_sparse_file(&p, 6, &schema).unwrap_err().to_string().contains("000000.label"));
    }

    #[test]
    fn a_voxel_is_a_target_only_through_annotated_points() {
        let xyz = [[0.05f32, 0.05, 0.05], [0.06, 0.05, 0.05], [0.07, 0.05, 0.05], [0.5, 0.5, 0.5]];
        let grid = VoxelGrid::new(&xyz, None, 0.2).unwrap();
        // Voxel 0: annotated 3, hidden 1, 1 -> target 3; voxel 1: nothing annotated -> IGNORE.
        assert_eq!(voxel_targets(&grid, &[3, IGNORE, IGNORE, IGNORE]), vec![3, IGNORE]);
    }
}

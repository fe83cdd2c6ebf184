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
//! * **Modes** ([`SparseMode`]). `uniform` is the sampling above. People draw strokes and click
//!   objects instead: `scribble` ([`sample_scribbles`]) draws connected strokes inside each class's
//!   region, `click` ([`sample_clicks`]) clicks every connected segment of a class at least once,
//!   then the larger ones more. Both label a brush's width around the stroke or click and stop at
//!   the same budget per class as `uniform`; every choice comes from the points' ranks and distances,
//!   so a scan's annotation does not depend on the frame it is seen in (its own, or a neighbour's
//!   map), and the sets at lower ratios lie inside those at higher ones.

use crate::error::{Error, Result};
use crate::voxel::VoxelGrid;
use gidseg_io::LabelSchema;
use gidseg_io::schema::IGNORE;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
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
        let keep = budget(ratio, pts.len());
        if keep < pts.len() {
            pts.select_nth_unstable(keep - 1);
        }
        for &(_, i) in &pts[..keep] {
            out[i as usize] = c as u16;
        }
    }
    out
}

/// How annotations are drawn from a labelled scan (`preprocess.sparse.mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum SparseMode {
    /// Uniformly random points, a share of each class (the paper's setting).
    #[default]
    Uniform,
    /// Connected strokes inside each class's region, a brush wide.
    Scribble,
    /// Clicks: a brush-sized blob on every connected segment of a class, then more on the larger.
    Click,
}

/// How many points of a class of `n` a ratio keeps (at least one).
fn budget(ratio: f64, n: usize) -> usize {
    ((ratio * n as f64).round() as usize).clamp(1, n)
}

/// The points of each class, by class id.
fn by_class(classes: &[u16]) -> Vec<Vec<u32>> {
    let top = classes.iter().filter(|&&c| c != IGNORE).max().map_or(0, |&m| m as usize + 1);
    let mut out = vec![Vec::new(); top];
    for (i, &c) in classes.iter().enumerate() {
        if c != IGNORE {
            out[c as usize].push(i as u32);
        }
    }
    out
}

/// A hash grid over a subset of points, for exact radius queries.
struct Grid<'a> {
    xyz: &'a [[f32; 3]],
    cell: f32,
    cells: HashMap<[i32; 3], Vec<u32>>,
}

impl<'a> Grid<'a> {
    fn new(xyz: &'a [[f32; 3]], points: &[u32], cell: f32) -> Self {
        let mut cells: HashMap<[i32; 3], Vec<u32>> = HashMap::new();
        for &i in points {
            cells.entry(Self::key(xyz[i as usize], cell)).or_default().push(i);
        }
        Grid { xyz, cell, cells }
    }

    fn key(p: [f32; 3], cell: f32) -> [i32; 3] {
        p.map(|c| (c / cell).floor() as i32)
    }

    /// Every point within `r` of `p` (any order), into `out`.
    fn within(&self, p: [f32; 3], r: f32, out: &mut Vec<u32>) {
        out.clear();
        let reach = (r / self.cell).ceil() as i32;
        let k = Self::key(p, self.cell);
        let r2 = r * r;
        for dx in -reach..=reach {
            for dy in -reach..=reach {
                for dz in -reach..=reach {
                    if let Some(pts) = self.cells.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                        out.extend(pts.iter().copied().filter(|&i| dist2(self.xyz[i as usize], p) <= r2));
                    }
                }
            }
        }
    }
}

fn dist2(a: [f32; 3], b: [f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

/// Marks, in `out`, the unmarked points of `near` as `class` while the class's count is below
/// `budget`; returns whether the budget is reached.
fn mark(near: &mut [u32], ranks: &[u64], out: &mut [u16], class: u16, count: &mut usize, budget: usize) -> bool {
    // In rank order, so that where the budget cuts a brush the kept points do not depend on the grid.
    near.sort_unstable_by_key(|&i| (ranks[i as usize], i));
    for &i in near.iter() {
        if *count >= budget {
            break;
        }
        if out[i as usize] == IGNORE {
            out[i as usize] = class;
            *count += 1;
        }
    }
    *count >= budget
}

/// Scribbles: for each class, strokes are drawn until the class's budget (as [`sample_sparse`]'s)
/// is labelled. A stroke starts at the lowest-ranked unlabelled point of the class and walks in
/// steps of about `2 * brush`: the first towards the lowest-ranked class point 1-2 steps away, each
/// next to the lowest-ranked class point 0.5-1.5 steps on within 35 degrees of the last heading;
/// it ends where none is left (the region's edge) or after 40 steps. Every class point within
/// `brush` of the walk is labelled.
pub fn sample_scribbles(classes: &[u16], xyz: &[[f32; 3]], ranks: &[u64], ratio: f64, brush: f32) -> Vec<u16> {
    assert!(classes.len() == xyz.len() && classes.len() == ranks.len(), "one class, point and rank a point");
    let mut out = vec![IGNORE; classes.len()];
    let step = 2.0 * brush;
    let cos_turn = 35f32.to_radians().cos();
    let mut near = Vec::new();
    for (c, mut pts) in by_class(classes).into_iter().enumerate() {
        if pts.is_empty() {
            continue;
        }
        let (goal, class) = (budget(ratio, pts.len()), c as u16);
        let grid = Grid::new(xyz, &pts, step);
        pts.sort_unstable_by_key(|&i| (ranks[i as usize], i));
        let mut count = 0;
        let mut starts = pts.iter();
        'strokes: while count < goal {
            let Some(&start) = starts.by_ref().find(|&&i| out[i as usize] == IGNORE) else { break };
            let mut p = start;
            let mut heading: Option<[f32; 3]> = None;
            for _ in 0..40 {
                let at = xyz[p as usize];
                grid.within(at, brush, &mut near);
                if mark(&mut near, ranks, &mut out, class, &mut count, goal) {
                    break 'strokes;
                }
                let (lo, hi) = if heading.is_none() { (step, 2.0 * step) } else { (0.5 * step, 1.5 * step) };
                grid.within(at, hi, &mut near);
                let next = near
                    .iter()
                    .copied()
                    .filter(|&q| {
                        let d = dist2(xyz[q as usize], at).sqrt();
                        d >= lo
                            && heading.is_none_or(|h| {
                                let v = xyz[q as usize];
                                let dot = (0..3).map(|a| (v[a] - at[a]) * h[a]).sum::<f32>();
                                dot >= cos_turn * d
                            })
                    })
                    .min_by_key(|&q| (ranks[q as usize], q));
                let Some(q) = next else { break };
                let (a, b) = (xyz[p as usize], xyz[q as usize]);
                let d = dist2(a, b).sqrt().max(f32::EPSILON);
                heading = Some([(b[0] - a[0]) / d, (b[1] - a[1]) / d, (b[2] - a[2]) / d]);
                p = q;
            }
        }
    }
    out
}

/// Clicks: each class's points split into connected segments (points within `2 * brush` of one
/// another); every segment is clicked once, from the largest down, then the segment with the most
/// points per click so far is clicked again, until the class's budget is labelled. A click labels
/// the class points within `brush` of the segment's lowest-ranked unlabelled point.
pub fn sample_clicks(classes: &[u16], xyz: &[[f32; 3]], ranks: &[u64], ratio: f64, brush: f32) -> Vec<u16> {
    assert!(classes.len() == xyz.len() && classes.len() == ranks.len(), "one class, point and rank a point");
    let mut out = vec![IGNORE; classes.len()];
    let link = 2.0 * brush;
    let mut near = Vec::new();
    for (c, pts) in by_class(classes).into_iter().enumerate() {
        if pts.is_empty() {
            continue;
        }
        let (goal, class) = (budget(ratio, pts.len()), c as u16);
        let grid = Grid::new(xyz, &pts, link);
        // Connected segments by union-find over the links.
        let slot: HashMap<u32, usize> = pts.iter().enumerate().map(|(s, &i)| (i, s)).collect();
        let mut parent: Vec<usize> = (0..pts.len()).collect();
        fn root(parent: &mut [usize], mut s: usize) -> usize {
            while parent[s] != s {
                parent[s] = parent[parent[s]];
                s = parent[s];
            }
            s
        }
        for (s, &i) in pts.iter().enumerate() {
            grid.within(xyz[i as usize], link, &mut near);
            for &j in &near {
                let (a, b) = (root(&mut parent, s), root(&mut parent, slot[&j]));
                if a != b {
                    parent[a.max(b)] = a.min(b);
                }
            }
        }
        let mut segments: HashMap<usize, Vec<u32>> = HashMap::new();
        for (s, &i) in pts.iter().enumerate() {
            segments.entry(root(&mut parent, s)).or_default().push(i);
        }
        let mut segments: Vec<Vec<u32>> = segments.into_values().collect();
        for seg in &mut segments {
            seg.sort_unstable_by_key(|&i| (ranks[i as usize], i));
        }
        // Largest first; ties by their lowest rank.
        segments.sort_by_key(|s| (std::cmp::Reverse(s.len()), ranks[s[0] as usize], s[0]));
        let mut clicks = vec![0usize; segments.len()];
        let mut next = vec![0usize; segments.len()];
        let mut order: Vec<usize> = (0..segments.len()).collect();
        let mut round = 0;
        let mut count = 0;
        while count < goal {
            // The first round clicks each segment; later ones the most points per click so far.
            let s = if round < order.len() {
                round += 1;
                order[round - 1]
            } else {
                order.retain(|&s| next[s] < segments[s].len());
                match order.iter().copied().max_by(|&a, &b| {
                    let (ra, rb) = (
                        segments[a].len() as f64 / (clicks[a] + 1) as f64,
                        segments[b].len() as f64 / (clicks[b] + 1) as f64,
                    );
                    ra.total_cmp(&rb).then(b.cmp(&a))
                }) {
                    Some(s) => s,
                    None => break,
                }
            };
            let seg = &segments[s];
            while next[s] < seg.len() && out[seg[next[s]] as usize] != IGNORE {
                next[s] += 1;
            }
            let Some(&at) = seg.get(next[s]) else { continue };
            clicks[s] += 1;
            grid.within(xyz[at as usize], brush, &mut near);
            if mark(&mut near, ranks, &mut out, class, &mut count, goal) {
                break;
            }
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

    /// A 20 x 20 m ground plane (class 0) every 0.1 m, with ten 1 m poles (class 1) standing on it
    /// 0.1 m apart in z, and a 4 x 4 m wall (class 2), in a rotated and shifted copy too.
    fn street(yaw: f32, shift: [f32; 3]) -> (Vec<[f32; 3]>, Vec<u16>) {
        let (mut xyz, mut c) = (Vec::new(), Vec::new());
        for i in 0..200 {
            for j in 0..200 {
                xyz.push([i as f32 * 0.1 - 10.0, j as f32 * 0.1 - 10.0, 0.0]);
                c.push(0);
            }
        }
        for p in 0..10 {
            for k in 1..=10 {
                xyz.push([-9.0 + 2.0 * p as f32, 5.0, k as f32 * 0.1]);
                c.push(1);
            }
        }
        for i in 0..40 {
            for k in 1..=40 {
                xyz.push([i as f32 * 0.1, -5.0, k as f32 * 0.1]);
                c.push(2);
            }
        }
        let (s, co) = yaw.sin_cos();
        let xyz = xyz
            .iter()
            .map(|p| [co * p[0] - s * p[1] + shift[0], s * p[0] + co * p[1] + shift[1], p[2] + shift[2]])
            .collect();
        (xyz, c)
    }

    fn count(s: &[u16], class: u16) -> usize {
        s.iter().filter(|&&x| x == class).count()
    }

    #[test]
    fn scribbles_and_clicks_keep_the_uniform_budget_nest_and_do_not_depend_on_the_frame() {
        let (xyz, c) = street(0.0, [0.0; 3]);
        let ranks = point_ranks(c.len(), &mut ChaCha8Rng::seed_from_u64(3));
        let uniform = sample_sparse(&c, &ranks, 0.05);
        for (name, f) in [
            ("scribble", sample_scribbles as fn(&[u16], &[[f32; 3]], &[u64], f64, f32) -> Vec<u16>),
            ("click", sample_clicks),
        ] {
            let s = f(&c, &xyz, &ranks, 0.05, 0.2);
            for class in 0..3 {
                assert_eq!(count(&s, class), count(&uniform, class), "{name}: class {class}'s budget");
            }
            for (&orig, &kept) in c.iter().zip(&s) {
                assert!(kept == IGNORE || kept == orig, "{name}: a point labelled with another class");
            }
            // Nested: the 1 % set lies inside the 5 % set.
            let small = f(&c, &xyz, &ranks, 0.01, 0.2);
            assert!(small.iter().zip(&s).all(|(a, b)| *a == IGNORE || a == b), "{name}: not nested");
            // The same points in another frame (turned 40 degrees, moved) get the same annotation
            // (with a brush whose reaches fall between the grid's distances: rounding cannot flip them).
            let (moved, _) = street(40f32.to_radians(), [123.0, -45.0, 2.0]);
            let (here, there) = (f(&c, &xyz, &ranks, 0.05, 0.23), f(&c, &moved, &ranks, 0.05, 0.23));
            let differ = here.iter().zip(&there).filter(|(a, b)| a != b).count();
            assert_eq!(differ, 0, "{name}: {differ} points annotated differently in another frame");
        }
    }

    #[test]
    fn scribbles_are_connected_strokes_and_clicks_reach_every_pole() {
        let (xyz, c) = street(0.0, [0.0; 3]);
        let ranks = point_ranks(c.len(), &mut ChaCha8Rng::seed_from_u64(5));
        let s = sample_scribbles(&c, &xyz, &ranks, 0.05, 0.2);
        // 2000 ground points in strokes 0.4 m wide: far fewer 1 m cells are touched than by uniform
        // sampling, which spreads its 2000 points over almost all of the 400 cells.
        let cells = |s: &[u16]| {
            let mut set = std::collections::HashSet::new();
            for (i, &k) in s.iter().enumerate() {
                if k == 0 {
                    set.insert([xyz[i][0].floor() as i32, xyz[i][1].floor() as i32]);
                }
            }
            set.len()
        };
        let uniform = sample_sparse(&c, &ranks, 0.05);
        assert!(cells(&s) * 2 < cells(&uniform), "scribbles touch {} cells, uniform {}", cells(&s), cells(&uniform));
        // Each labelled ground point lies within 0.45 m (brush + half a step) of another labelled one.
        let labelled: Vec<usize> = (0..c.len()).filter(|&i| s[i] == 0).collect();
        for &i in &labelled {
            assert!(labelled.iter().any(|&j| j != i && dist2(xyz[i], xyz[j]) < 0.45 * 0.45), "a lone point {i}");
        }
        // Clicks: 100 pole points at 5 % are 5 points, one click on each of 5 poles (the budget
        // stops at 5; a click labels the 0.2 m blob, up to 5 points of a pole) -- at least one pole
        // beyond what one click on one pole would reach.
        let k = sample_clicks(&c, &xyz, &ranks, 0.05, 0.2);
        assert_eq!(count(&k, 1), 5);
        let poles: std::collections::HashSet<i32> =
            (0..c.len()).filter(|&i| k[i] == 1).map(|i| xyz[i][0].round() as i32).collect();
        assert!(poles.len() >= 2, "clicks on {} pole(s)", poles.len());
        // At 50 % every pole is clicked.
        let k = sample_clicks(&c, &xyz, &ranks, 0.5, 0.2);
        let poles: std::collections::HashSet<i32> =
            (0..c.len()).filter(|&i| k[i] == 1).map(|i| xyz[i][0].round() as i32).collect();
        assert_eq!(poles.len(), 10);
    }
}

//! A bounding-volume hierarchy over primitive bounds: a ray tests only the shapes whose boxes it
//! crosses, nearest boxes first, so a scan costs about log(primitives) box tests a ray.
//!
//! Built top-down with the binned surface-area heuristic and stored flat, children next to their
//! parent, so traversal walks one array.

use crate::primitives::{Aabb, Ray};

/// Traversal keeps a fixed stack, so the build never goes deeper than this.
const MAX_DEPTH: usize = 48;
const BINS: usize = 12;
/// Leaves never hold more than this unless every centroid coincides.
const MAX_LEAF: usize = 4;

#[derive(Debug, Clone, Copy)]
struct Node {
    bounds: Aabb,
    /// Leaf: the first entry of `order`. Inner node: the index of the second child (the first
    /// child is the next node).
    start: u32,
    /// Primitives in the leaf; 0 for an inner node.
    count: u32,
}

#[derive(Debug, Clone, Default)]
pub struct Bvh {
    nodes: Vec<Node>,
    /// Primitive indices in leaf order.
    order: Vec<u32>,
}

impl Bvh {
    /// Builds the hierarchy over the boxes of primitives `0..bounds.len()`.
    pub fn build(bounds: &[Aabb]) -> Bvh {
        let mut bvh = Bvh { nodes: Vec::with_capacity(2 * bounds.len()), order: (0..bounds.len() as u32).collect() };
        if bounds.is_empty() {
            return bvh;
        }
        let centres: Vec<[f32; 3]> = bounds.iter().map(Aabb::centre).collect();
        let n = bounds.len();
        bvh.build_node(bounds, &centres, 0, n, 0);
        bvh
    }

    /// The number of primitives indexed.
    pub fn len(&self) -> usize {
        self.order.len()
    }

    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }

    fn build_node(&mut self, bounds: &[Aabb], centres: &[[f32; 3]], start: usize, end: usize, depth: usize) {
        let items = &self.order[start..end];
        let node_bounds = items.iter().fold(Aabb::EMPTY, |b, &i| b.union(&bounds[i as usize]));
        let node_index = self.nodes.len();
        self.nodes.push(Node { bounds: node_bounds, start: start as u32, count: (end - start) as u32 });
        let count = end - start;
        if count <= 1 || depth >= MAX_DEPTH {
            return;
        }
        let Some(mid) = self.split(bounds, centres, start, end, node_bounds.half_area()) else {
            return;
        };
        self.build_node(bounds, centres, start, mid, depth + 1);
        let second = self.nodes.len() as u32;
        self.build_node(bounds, centres, mid, end, depth + 1);
        self.nodes[node_index].start = second;
        self.nodes[node_index].count = 0;
    }

    /// Partitions `order[start..end]` where the surface-area heuristic is cheapest and returns the
    /// split point, or `None` where a leaf is cheaper.
    fn split(&mut self, bounds: &[Aabb], centres: &[[f32; 3]], start: usize, end: usize, area: f32) -> Option<usize> {
        let count = end - start;
        let mut centre_bounds = Aabb::EMPTY;
        for &i in &self.order[start..end] {
            centre_bounds.include(centres[i as usize]);
        }
        let extent: Vec<f32> = (0..3).map(|a| centre_bounds.max[a] - centre_bounds.min[a]).collect();
        let axis = (0..3).fold(0, |best, a| if extent[a] > extent[best] { a } else { best });
        if extent[axis] <= 0.0 {
            // All centroids coincide: no split separates them.
            return None;
        }
        let bin_of = |i: u32| {
            let f = (centres[i as usize][axis] - centre_bounds.min[axis]) / extent[axis];
            ((f * BINS as f32) as usize).min(BINS - 1)
        };
        let mut bin_bounds = [Aabb::EMPTY; BINS];
        let mut bin_counts = [0usize; BINS];
        for &i in &self.order[start..end] {
            let b = bin_of(i);
            bin_bounds[b] = bin_bounds[b].union(&bounds[i as usize]);
            bin_counts[b] += 1;
        }
        // Cost of splitting after bin k: area-weighted counts on each side (relative units).
        let mut best: Option<(f32, usize)> = None;
        for k in 0..BINS - 1 {
            let (mut left, mut nl) = (Aabb::EMPTY, 0);
            for b in 0..=k {
                left = left.union(&bin_bounds[b]);
                nl += bin_counts[b];
            }
            let (mut right, mut nr) = (Aabb::EMPTY, 0);
            for b in k + 1..BINS {
                right = right.union(&bin_bounds[b]);
                nr += bin_counts[b];
            }
            if nl == 0 || nr == 0 {
                continue;
            }
            let cost = left.half_area() * nl as f32 + right.half_area() * nr as f32;
            if best.is_none_or(|(c, _)| cost < c) {
                best = Some((cost, k));
            }
        }
        let (cost, k) = best?;
        // A box test costs about as much as a shape test; a leaf costs `count` shape tests.
        let split_cost = area + cost;
        if count <= MAX_LEAF && split_cost >= area * count as f32 {
            return None;
        }
        let slice = &mut self.order[start..end];
        let mut mid = 0;
        for j in 0..slice.len() {
            if bin_of(slice[j]) <= k {
                slice.swap(j, mid);
                mid += 1;
            }
        }
        Some(start + mid)
    }

    /// The closest primitive hit before `t_max`. `test(primitive, t_best)` intersects one primitive
    /// and returns its hit distance only when it is closer than `t_best`; that distance then prunes
    /// the rest of the search.
    #[inline]
    pub fn closest_hit(
        &self,
        ray: &Ray,
        t_max: f32,
        mut test: impl FnMut(u32, f32) -> Option<f32>,
    ) -> Option<(u32, f32)> {
        if self.nodes.is_empty() {
            return None;
        }
        let mut t_best = t_max;
        let mut best = None;
        self.nodes[0].bounds.entry(ray, t_best)?;
        let mut stack = [0u32; MAX_DEPTH + 2];
        let mut depth = 0;
        let mut node = 0usize;
        loop {
            let n = self.nodes[node];
            let next = if n.count > 0 {
                for &p in &self.order[n.start as usize..(n.start + n.count) as usize] {
                    if let Some(t) = test(p, t_best) {
                        t_best = t;
                        best = Some((p, t));
                    }
                }
                None
            } else {
                let (first, second) = (node + 1, n.start as usize);
                let t_first = self.nodes[first].bounds.entry(ray, t_best);
                let t_second = self.nodes[second].bounds.entry(ray, t_best);
                match (t_first, t_second) {
                    (Some(a), Some(b)) => {
                        let (near, far) = if a <= b { (first, second) } else { (second, first) };
                        stack[depth] = far as u32;
                        depth += 1;
                        Some(near)
                    }
                    (Some(_), None) => Some(first),
                    (None, Some(_)) => Some(second),
                    (None, None) => None,
                }
            };
            match next {
                Some(child) => node = child,
                None => {
                    // Pop the next box that can still hold something closer than the best hit.
                    loop {
                        if depth == 0 {
                            return best;
                        }
                        depth -= 1;
                        let candidate = stack[depth] as usize;
                        if self.nodes[candidate].bounds.entry(ray, t_best).is_some() {
                            node = candidate;
                            break;
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::primitives::{Shape, normalize};
    use crate::random::SceneRng;

    #[test]
    fn finds_the_same_hit_as_testing_everything() {
        let mut rng = SceneRng::new(11, &[]);
        let shapes: Vec<Shape> = (0..500)
            .map(|i| {
                let c = [rng.range(-50.0, 50.0), rng.range(-50.0, 50.0), rng.range(0.0, 10.0)];
                match i % 3 {
                    0 => Shape::cuboid(
                        c,
                        [rng.range(0.2, 5.0), rng.range(0.2, 5.0), rng.range(0.2, 5.0)],
                        rng.range(0.0, 3.0),
                    ),
                    1 => Shape::cylinder(c, rng.range(0.05, 0.5), rng.range(1.0, 8.0)),
                    _ => Shape::ellipsoid(c, [rng.range(0.3, 3.0), rng.range(0.3, 3.0), rng.range(0.3, 3.0)], 0.4),
                }
            })
            .collect();
        let bounds: Vec<Aabb> = shapes.iter().map(Shape::bounds).collect();
        let bvh = Bvh::build(&bounds);
        assert_eq!(bvh.len(), 500);
        for k in 0..2000 {
            let dir = normalize([rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-0.3, 0.3)]);
            let ray = Ray::new([0.0, 0.0, 2.0 + (k % 3) as f32], dir);
            let brute = shapes
                .iter()
                .enumerate()
                .filter_map(|(i, s)| s.intersect(&ray, 80.0).map(|h| (i as u32, h.t)))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let fast = bvh.closest_hit(&ray, 80.0, |p, t_best| shapes[p as usize].intersect(&ray, t_best).map(|h| h.t));
            assert_eq!(brute.map(|b| b.1), fast.map(|f| f.1), "ray {k}");
        }
    }

    #[test]
    fn empty_and_coincident_inputs() {
        let empty = Bvh::build(&[]);
        let ray = Ray::new([0.0; 3], [1.0, 0.0, 0.0]);
        assert!(empty.closest_hit(&ray, 10.0, |_, _| Some(1.0)).is_none());
        let b = Aabb { min: [1.0, -1.0, -1.0], max: [2.0, 1.0, 1.0] };
        let same = Bvh::build(&[b; 10]);
        let mut tested = 0;
        let hit = same.closest_hit(&ray, 10.0, |_, t| {
            tested += 1;
            (1.0 < t).then_some(1.0)
        });
        assert_eq!(tested, 10);
        assert_eq!(hit.map(|h| h.1), Some(1.0));
    }
}
